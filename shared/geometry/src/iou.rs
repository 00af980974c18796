//! Intersection-over-union in the image, in bird's-eye view (exact convex polygon clipping of rotated
//! rectangles) and in 3D (BEV intersection times the vertical overlap of `[y - h, y]`, as the KITTI devkit).
//!
//! Nothing here allocates: polygons are clipped in fixed-size stack buffers.

use crate::box3d::{Box2d, Box3d};
use crate::scalar::Real;

/// Most vertices a clipped polygon may have (inputs are limited to [`MAX_POLY`] vertices each).
const CAP: usize = 2 * MAX_POLY;
/// Most vertices accepted per input polygon by [`convex_polygon_intersection`].
pub const MAX_POLY: usize = 16;

/// Intersection area of two `[x1, y1, x2, y2]` image boxes; 0 when they do not overlap.
#[inline]
pub fn intersection2d<T: Real>(a: &[T; 4], b: &[T; 4]) -> T {
    let iw = a[2].min(b[2]) - a[0].max(b[0]);
    let ih = a[3].min(b[3]) - a[1].max(b[1]);
    if iw <= T::ZERO || ih <= T::ZERO {
        T::ZERO
    } else {
        iw * ih
    }
}

/// Area `(x2 - x1)(y2 - y1)` of an `[x1, y1, x2, y2]` box, 0 for an empty or inverted one.
#[inline]
pub fn area2d<T: Real>(b: &[T; 4]) -> T {
    (b[2] - b[0]).max(T::ZERO) * (b[3] - b[1]).max(T::ZERO)
}

/// IoU of two `[x1, y1, x2, y2]` image boxes (KITTI's continuous convention, no +1 on sizes; the devkit's
/// `boxoverlap` with the union criterion), in f32 (the wire's `bbox2d`: proposals' NMS, the scoring
/// stage's NMS) or f64 (the evaluation): the one definition of the 2D IoU. 0 if the union is empty.
#[inline]
pub fn iou2d<T: Real>(a: &[T; 4], b: &[T; 4]) -> T {
    let inter = intersection2d(a, b);
    let union = area2d(a) + area2d(b) - inter;
    if union > T::ZERO {
        inter / union
    } else {
        T::ZERO
    }
}

/// Intersection area of two image boxes.
pub fn box2d_intersection(a: &Box2d, b: &Box2d) -> f64 {
    intersection2d(&a.to_array(), &b.to_array())
}

/// IoU of two image boxes ([`iou2d`] in f64).
pub fn box2d_iou(a: &Box2d, b: &Box2d) -> f64 {
    iou2d(&a.to_array(), &b.to_array())
}

/// Signed area of a polygon (positive when counter-clockwise in the (x, z) plane as drawn with x right and
/// z up).
fn signed_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    let mut s = 0.0;
    for i in 0..n {
        let a = p[i];
        let b = p[(i + 1) % n];
        s += a[0] * b[1] - a[1] * b[0];
    }
    s / 2.0
}

/// Area of a simple polygon given by its vertices in order (either orientation).
pub fn convex_polygon_area(p: &[[f64; 2]]) -> f64 {
    signed_area(p).abs()
}

/// Intersection area of two convex polygons (any orientation, at most [`MAX_POLY`] vertices each; extra
/// vertices are ignored), by Sutherland-Hodgman clipping. Exact up to floating-point rounding.
pub fn convex_polygon_intersection(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    let a = &a[..a.len().min(MAX_POLY)];
    let b = &b[..b.len().min(MAX_POLY)];
    clip_area::<CAP>(a, b)
}

/// Sutherland-Hodgman clipping of convex `subject` by convex `clip` in two ping-pong stack buffers of
/// `N` vertices (`N >= subject.len() + clip.len()` suffices for convex inputs); returns the area.
fn clip_area<const N: usize>(subject: &[[f64; 2]], clip: &[[f64; 2]]) -> f64 {
    if subject.len() < 3 || clip.len() < 3 || subject.len() > N {
        return 0.0;
    }
    let mut buf = [[[0.0f64; 2]; N]; 2];
    let mut n = subject.len();
    buf[0][..n].copy_from_slice(subject);
    // Clip polygon must be counter-clockwise so that "inside" is to the left of each edge.
    let orient = if signed_area(clip) >= 0.0 { 1.0 } else { -1.0 };
    let m = clip.len();
    let mut cur = 0;
    for i in 0..m {
        let e0 = clip[i];
        let e1 = clip[(i + 1) % m];
        let ex = orient * (e1[0] - e0[0]);
        let ey = orient * (e1[1] - e0[1]);
        let (src, dst) = if cur == 0 {
            let (x, y) = buf.split_at_mut(1);
            (&x[0], &mut y[0])
        } else {
            let (x, y) = buf.split_at_mut(1);
            (&y[0], &mut x[0])
        };
        let side = |p: [f64; 2]| ex * (p[1] - e0[1]) - ey * (p[0] - e0[0]);
        let mut k = 0;
        let mut p = src[n - 1];
        let mut sp = side(p);
        for &q in &src[..n] {
            let sq = side(q);
            if (sp >= 0.0) != (sq >= 0.0) && k < N {
                let t = sp / (sp - sq);
                dst[k] = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])];
                k += 1;
            }
            if sq >= 0.0 && k < N {
                dst[k] = q;
                k += 1;
            }
            p = q;
            sp = sq;
        }
        n = k;
        if n < 3 {
            return 0.0;
        }
        cur ^= 1;
    }
    convex_polygon_area(&buf[cur][..n])
}

/// Intersection area of the bird's-eye-view footprints (rotated rectangles in the x-z plane).
pub fn bev_intersection(a: &Box3d, b: &Box3d) -> f64 {
    // A quadrilateral clipped by four half-planes has at most 8 vertices.
    clip_area::<8>(&a.bev_corners(), &b.bev_corners())
}

/// Bird's-eye-view IoU of two boxes. 0 if the union is empty.
pub fn bev_iou(a: &Box3d, b: &Box3d) -> f64 {
    let inter = bev_intersection(a, b);
    let union = a.l * a.w + b.l * b.w - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// Overlap of the vertical extents `[y - h, y]` (camera y points down, `y` is the bottom), metres.
pub fn vertical_overlap(a: &Box3d, b: &Box3d) -> f64 {
    let top = (a.location[1] - a.h).max(b.location[1] - b.h);
    let bottom = a.location[1].min(b.location[1]);
    (bottom - top).max(0.0)
}

/// 3D intersection volume: BEV intersection area times vertical overlap.
pub fn box3d_intersection(a: &Box3d, b: &Box3d) -> f64 {
    let v = vertical_overlap(a, b);
    if v <= 0.0 {
        return 0.0;
    }
    bev_intersection(a, b) * v
}

/// 3D IoU of two boxes. 0 if the union is empty.
pub fn box3d_iou(a: &Box3d, b: &Box3d) -> f64 {
    let inter = box3d_intersection(a, b);
    let union = a.volume() + b.volume() - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// Radius of the circle around a box's footprint (half its BEV diagonal).
fn bev_radius(b: &Box3d) -> f64 {
    0.5 * (b.l * b.l + b.w * b.w).sqrt()
}

/// 3D IoU of `a` with each of `others`, written to `out` (`out.len()` must be at least `others.len()`;
/// extra entries are untouched). Pairs whose footprint circles or vertical extents do not meet are 0
/// without clipping, which makes the common case (a box against many far-away boxes) cheap. Agrees
/// exactly with [`box3d_iou`].
pub fn box3d_iou_one_to_many(a: &Box3d, others: &[Box3d], out: &mut [f64]) {
    let ra = bev_radius(a);
    let ca = a.bev_corners();
    for (b, o) in others.iter().zip(out.iter_mut()) {
        let dx = a.location[0] - b.location[0];
        let dz = a.location[2] - b.location[2];
        let reach = ra + bev_radius(b);
        let v = vertical_overlap(a, b);
        *o = if dx * dx + dz * dz >= reach * reach || v <= 0.0 {
            0.0
        } else {
            // Same arithmetic as `box3d_iou`, with the corners of `a` computed once.
            let inter = clip_area::<8>(&ca, &b.bev_corners()) * v;
            let union = a.volume() + b.volume() - inter;
            if union > 0.0 { inter / union } else { 0.0 }
        };
    }
}

/// Bird's-eye-view IoU of `a` with each of `others`, with the same early rejection as
/// [`box3d_iou_one_to_many`]. Agrees exactly with [`bev_iou`].
pub fn bev_iou_one_to_many(a: &Box3d, others: &[Box3d], out: &mut [f64]) {
    let ra = bev_radius(a);
    let ca = a.bev_corners();
    for (b, o) in others.iter().zip(out.iter_mut()) {
        let dx = a.location[0] - b.location[0];
        let dz = a.location[2] - b.location[2];
        let reach = ra + bev_radius(b);
        *o = if dx * dx + dz * dz >= reach * reach {
            0.0
        } else {
            let inter = clip_area::<8>(&ca, &b.bev_corners());
            let union = a.l * a.w + b.l * b.w - inter;
            if union > 0.0 { inter / union } else { 0.0 }
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    #[test]
    fn iou2d_hand() {
        let a = Box2d::new(0.0, 0.0, 10.0, 10.0);
        let b = Box2d::new(5.0, 0.0, 15.0, 10.0);
        assert!((box2d_iou(&a, &b) - 50.0 / 150.0).abs() < 1e-12);
        assert_eq!(box2d_iou(&a, &Box2d::new(20.0, 20.0, 30.0, 30.0)), 0.0);
        assert!((box2d_iou(&a, &a) - 1.0).abs() < 1e-12);
        // The f32 form of the wire boxes: the same value, and 0 for inverted boxes.
        let (p, q) = ([0.0f32, 0.0, 10.0, 10.0], [5.0f32, 0.0, 15.0, 10.0]);
        assert!((iou2d(&p, &q) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(iou2d(&p, &[20.0, 20.0, 30.0, 30.0]), 0.0);
        assert_eq!(iou2d(&p, &[10.0, 10.0, 0.0, 0.0]), 0.0);
    }

    #[test]
    fn bev_axis_aligned_hand() {
        // Two 4 x 2 footprints shifted by 1 m along x: intersection 3 x 2 = 6, union 8 + 8 - 6 = 10.
        let a = Box3d::new([0.0, 0.0, 10.0], 1.5, 2.0, 4.0, 0.0);
        let b = Box3d::new([1.0, 0.0, 10.0], 1.5, 2.0, 4.0, 0.0);
        assert!((bev_iou(&a, &b) - 0.6).abs() < 1e-12);
        // Rotating both by pi is the same footprint.
        let c = Box3d::new([0.0, 0.0, 10.0], 1.5, 2.0, 4.0, PI);
        assert!((bev_iou(&a, &c) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn iou3d_rotated_hand() {
        // Two 2 x 2 squares (l = w = 2) centred at the same point, one rotated by 45 degrees: the
        // intersection is a regular octagon of inradius 1, area 8 (sqrt 2 - 1) = 3.313708..., union
        // 4 + 4 - 3.3137 = 4.6863. Heights: a spans y in [-2, 0], b spans [-2.5, -0.5]: overlap 1.5 m.
        // Volumes 8 and 8, intersection 1.5 * 3.3137 = 4.97056, IoU = 4.97056 / (16 - 4.97056).
        let a = Box3d::new([3.0, 0.0, 20.0], 2.0, 2.0, 2.0, 0.0);
        let b = Box3d::new([3.0, -0.5, 20.0], 2.0, 2.0, 2.0, PI / 4.0);
        let oct = 8.0 * (2f64.sqrt() - 1.0);
        assert!((bev_intersection(&a, &b) - oct).abs() < 1e-9);
        assert!((bev_iou(&a, &b) - oct / (8.0 - oct)).abs() < 1e-9);
        let want = 1.5 * oct / (16.0 - 1.5 * oct);
        assert!(
            (box3d_iou(&a, &b) - want).abs() < 1e-6,
            "{}",
            box3d_iou(&a, &b)
        );
        assert!((want - 0.450_663_314_467).abs() < 1e-9);
    }

    #[test]
    fn iou3d_no_vertical_overlap() {
        let a = Box3d::new([0.0, 0.0, 10.0], 1.0, 2.0, 4.0, 0.3);
        let b = Box3d::new([0.0, -1.0, 10.0], 1.0, 2.0, 4.0, 0.3);
        assert_eq!(box3d_iou(&a, &b), 0.0);
    }

    fn arb_box() -> impl Strategy<Value = Box3d> {
        (
            -10.0..10.0f64,
            0.0..3.0f64,
            0.0..40.0f64,
            0.3..3.0f64,
            0.3..3.0f64,
            0.3..6.0f64,
            -PI..PI,
        )
            .prop_map(|(x, y, z, h, w, l, r)| Box3d::new([x, y, z], h, w, l, r))
    }

    fn near(a: &Box3d, dx: f64, dz: f64, dr: f64) -> Box3d {
        let mut b = *a;
        b.location[0] += dx;
        b.location[2] += dz;
        b.rotation_y += dr;
        b
    }

    proptest! {
        #[test]
        fn iou_symmetric_and_bounded(a in arb_box(), b in arb_box(), dx in -2.0..2.0f64, dz in -2.0..2.0f64, dr in -1.0..1.0f64) {
            // Random pairs rarely overlap; also test a perturbed copy.
            for b in [b, near(&a, dx, dz, dr)] {
                for (f, name) in [(bev_iou as fn(&Box3d, &Box3d) -> f64, "bev"), (box3d_iou, "3d")] {
                    let ab = f(&a, &b);
                    let ba = f(&b, &a);
                    prop_assert!((0.0..=1.0 + 1e-12).contains(&ab), "{name} {ab}");
                    prop_assert!((ab - ba).abs() < 1e-9, "{name} {ab} {ba}");
                }
                let a2 = a.project_box();
                let b2 = b.project_box();
                let i = box2d_iou(&a2, &b2);
                prop_assert!((0.0..=1.0).contains(&i));
                prop_assert!((i - box2d_iou(&b2, &a2)).abs() < 1e-12);
            }
        }

        #[test]
        fn one_to_many_matches_scalar(a in arb_box(), bs in proptest::collection::vec(arb_box(), 1..20), dx in -2.0..2.0f64, dr in -1.0..1.0f64) {
            let mut bs = bs;
            bs.push(near(&a, dx, 0.5, dr));
            let mut o3 = vec![-1.0; bs.len()];
            let mut ob = vec![-1.0; bs.len()];
            box3d_iou_one_to_many(&a, &bs, &mut o3);
            bev_iou_one_to_many(&a, &bs, &mut ob);
            for (i, b) in bs.iter().enumerate() {
                prop_assert_eq!(o3[i], box3d_iou(&a, b));
                prop_assert_eq!(ob[i], bev_iou(&a, b));
            }
        }

        #[test]
        fn iou_self_is_one(a in arb_box()) {
            prop_assert!((bev_iou(&a, &a) - 1.0).abs() < 1e-9);
            prop_assert!((box3d_iou(&a, &a) - 1.0).abs() < 1e-9);
        }

        #[test]
        fn intersection_not_above_min_area(a in arb_box(), dx in -2.0..2.0f64, dz in -2.0..2.0f64, dr in -1.0..1.0f64) {
            let b = near(&a, dx, dz, dr);
            let i = bev_intersection(&a, &b);
            prop_assert!(i <= a.l * a.w + 1e-9 && i <= b.l * b.w + 1e-9 && i >= 0.0);
        }

        #[test]
        fn corners_round_trip(a in arb_box()) {
            let b = Box3d::from_corners(&a.corners()).expect("non-degenerate");
            for k in 0..3 {
                prop_assert!((a.location[k] - b.location[k]).abs() < 1e-9);
            }
            prop_assert!((a.h - b.h).abs() < 1e-9 && (a.w - b.w).abs() < 1e-9 && (a.l - b.l).abs() < 1e-9);
            prop_assert!(crate::wrap_angle(a.rotation_y - b.rotation_y).abs() < 1e-9);
            let c = a.corners();
            let d = b.corners();
            for i in 0..8 {
                for k in 0..3 {
                    prop_assert!((c[i][k] - d[i][k]).abs() < 1e-9);
                }
            }
        }

        #[test]
        fn project_back_project_identity(x in -20.0..20.0f64, y in -3.0..3.0f64, z in 1.0..80.0f64) {
            let c = crate::calib::calib_000000();
            let (u, v, w) = c.rect_to_image([x, y, z]);
            let p = c.image_to_rect(u, v, w);
            prop_assert!((p[0] - x).abs() < 1e-9 && (p[1] - y).abs() < 1e-9 && (p[2] - z).abs() < 1e-9);
            let d = c.depth_to_disparity(w).expect("positive");
            let q = c.disparity_to_rect(u, v, d).expect("positive");
            prop_assert!((q[0] - x).abs() < 1e-9 && (q[1] - y).abs() < 1e-9 && (q[2] - z).abs() < 1e-9);
        }
    }

    trait ProjectBox {
        fn project_box(&self) -> Box2d;
    }
    impl ProjectBox for Box3d {
        /// A cheap stand-in 2D box for the symmetry test.
        fn project_box(&self) -> Box2d {
            Box2d::new(
                self.location[0] * 10.0,
                self.location[2],
                self.location[0] * 10.0 + self.l * 10.0,
                self.location[2] + self.h * 10.0,
            )
        }
    }
}
