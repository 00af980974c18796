//! The KITTI 3D box (bottom-centre location, h/w/l, rotation about the camera y axis) and 2D boxes.

use crate::calib::Calibration;
use crate::scalar::Real;

/// Near plane (metres of camera-2 depth) against which boxes partly behind the camera are clipped before
/// projection.
pub const NEAR_PLANE_M: f64 = 0.1;

/// Wraps an angle into `(-pi, pi]`, in f32 or f64: the one definition every stage and the evaluation
/// use. An angle already in range comes back unchanged, bit for bit (`a % 2pi` is exact there, and no
/// `+ pi ... - pi` round trip rounds it); a non-finite angle comes back as it is.
#[inline]
pub fn wrap_angle<T: Real>(a: T) -> T {
    if !a.is_finite() {
        return a;
    }
    let x = a % T::TAU;
    if x <= T::ZERO - T::PI {
        x + T::TAU
    } else if x > T::PI {
        x - T::TAU
    } else {
        x
    }
}

/// The KITTI observation angle (label column 4) of a box with yaw `rotation_y` at `(x, _, z)`:
/// `alpha = rotation_y - atan2(x, z)`, wrapped into `(-pi, pi]`. The one definition (the sink's result
/// rows, the scoring stage, `prop3d proposals` and [`Box3d::alpha`] all call it).
#[inline]
pub fn alpha<T: Real>(rotation_y: T, x: T, z: T) -> T {
    wrap_angle(rotation_y - x.atan2(z))
}

/// The inverse of [`alpha`]: `rotation_y = alpha + atan2(x, z)`, wrapped.
#[inline]
pub fn rotation_y_from_alpha<T: Real>(alpha: T, x: T, z: T) -> T {
    wrap_angle(alpha + x.atan2(z))
}

/// An axis-aligned image box `(x1, y1, x2, y2)` in pixels, KITTI `bbox` convention (no +1 on sizes).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Box2d {
    /// Left.
    pub x1: f64,
    /// Top.
    pub y1: f64,
    /// Right.
    pub x2: f64,
    /// Bottom.
    pub y2: f64,
}

impl Box2d {
    /// Builds a box from its corners.
    pub fn new(x1: f64, y1: f64, x2: f64, y2: f64) -> Self {
        Self { x1, y1, x2, y2 }
    }

    /// Width `x2 - x1` (may be negative for an invalid box).
    pub fn width(&self) -> f64 {
        self.x2 - self.x1
    }

    /// Height `y2 - y1`, the quantity of the KITTI minimum-height rule.
    pub fn height(&self) -> f64 {
        self.y2 - self.y1
    }

    /// Area, 0 for an empty or inverted box.
    pub fn area(&self) -> f64 {
        crate::iou::area2d(&self.to_array())
    }

    /// As `[x1, y1, x2, y2]`.
    pub fn to_array(&self) -> [f64; 4] {
        [self.x1, self.y1, self.x2, self.y2]
    }

    /// As `[x1, y1, x2, y2]` in f32 (the wire `bbox2d`).
    pub fn to_f32(&self) -> [f32; 4] {
        [
            self.x1 as f32,
            self.y1 as f32,
            self.x2 as f32,
            self.y2 as f32,
        ]
    }
}

/// A KITTI 3D box in the rectified camera frame.
///
/// `location` is the centre of the bottom face (KITTI label columns 12-14), `h/w/l` the height (along -y),
/// width (along the box's local z) and length (along the box's local x, the heading), and `rotation_y` the
/// yaw about the camera y axis (KITTI `rotation_y`, 0 = heading along camera +x).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Box3d {
    /// Bottom-centre `[x, y, z]`, metres.
    pub location: [f64; 3],
    /// Height, metres.
    pub h: f64,
    /// Width, metres.
    pub w: f64,
    /// Length, metres.
    pub l: f64,
    /// Yaw about camera y, radians.
    pub rotation_y: f64,
}

impl Box3d {
    /// Builds a box from the KITTI label quantities.
    pub fn new(location: [f64; 3], h: f64, w: f64, l: f64, rotation_y: f64) -> Self {
        Self {
            location,
            h,
            w,
            l,
            rotation_y,
        }
    }

    /// Observation angle `alpha = rotation_y - atan2(x, z)` wrapped into `(-pi, pi]` (KITTI label column 4).
    pub fn alpha(&self) -> f64 {
        alpha(self.rotation_y, self.location[0], self.location[2])
    }

    /// `rotation_y` from an observation angle and a location (inverse of [`Self::alpha`]).
    pub fn rotation_y_from_alpha(alpha: f64, location: [f64; 3]) -> f64 {
        rotation_y_from_alpha(alpha, location[0], location[2])
    }

    /// Geometric centre `[x, y - h/2, z]`.
    pub fn center(&self) -> [f64; 3] {
        [
            self.location[0],
            self.location[1] - self.h / 2.0,
            self.location[2],
        ]
    }

    /// Volume `h * w * l`.
    pub fn volume(&self) -> f64 {
        self.h * self.w * self.l
    }

    /// The eight corners in the rectified camera frame, in the KITTI devkit order (`computeBox3D`):
    /// corners 0-3 on the bottom face (y = location.y), 4-7 above them on the top face, with local
    /// `x = [l/2, l/2, -l/2, -l/2]`, `z = [w/2, -w/2, -w/2, w/2]`.
    pub fn corners(&self) -> [[f64; 3]; 8] {
        let (s, c) = self.rotation_y.sin_cos();
        let hl = self.l / 2.0;
        let hw = self.w / 2.0;
        let xs = [hl, hl, -hl, -hl];
        let zs = [hw, -hw, -hw, hw];
        let mut out = [[0.0; 3]; 8];
        for i in 0..4 {
            let x = c * xs[i] + s * zs[i] + self.location[0];
            let z = -s * xs[i] + c * zs[i] + self.location[2];
            out[i] = [x, self.location[1], z];
            out[i + 4] = [x, self.location[1] - self.h, z];
        }
        out
    }

    /// The footprint in bird's-eye view: corners 0-3 as `(x, z)`.
    pub fn bev_corners(&self) -> [[f64; 2]; 4] {
        let c = self.corners();
        [
            [c[0][0], c[0][2]],
            [c[1][0], c[1][2]],
            [c[2][0], c[2][2]],
            [c[3][0], c[3][2]],
        ]
    }

    /// Recovers a box from eight corners in the order of [`Self::corners`] (inverse of it up to the usual
    /// angle wrap: `rotation_y` is returned in `(-pi, pi]`). Returns `None` for degenerate corners.
    pub fn from_corners(c: &[[f64; 3]; 8]) -> Option<Self> {
        let mut bottom = [0.0f64; 3];
        for p in &c[..4] {
            for k in 0..3 {
                bottom[k] += p[k] / 4.0;
            }
        }
        let h = c[0][1] - c[4][1];
        // Corner 0 is local (l/2, w/2) and corner 3 is (-l/2, w/2): the edge 3 -> 0 is the heading.
        let dx = c[0][0] - c[3][0];
        let dz = c[0][2] - c[3][2];
        let l = (dx * dx + dz * dz).sqrt();
        let ex = c[0][0] - c[1][0];
        let ez = c[0][2] - c[1][2];
        let w = (ex * ex + ez * ez).sqrt();
        if !(l > 0.0 && w > 0.0 && h.is_finite()) {
            return None;
        }
        // The local x axis maps to (cos, -sin) in (x, z).
        let rotation_y = wrap_angle((-dz).atan2(dx));
        Some(Self::new(bottom, h, w, l, rotation_y))
    }

    /// The 2D box of the projection of this box into image_2, clipped to a `width x height` image
    /// (`[0, width-1] x [0, height-1]`, as KITTI label boxes). A box partly behind the camera is first
    /// clipped against the near plane [`NEAR_PLANE_M`], so the result is the exact extent of its visible
    /// part. Returns `None` when the box is entirely behind the camera or outside the image.
    pub fn project_to_image(&self, calib: &Calibration, width: u32, height: u32) -> Option<Box2d> {
        const EDGES: [(usize, usize); 12] = [
            (0, 1),
            (1, 2),
            (2, 3),
            (3, 0),
            (4, 5),
            (5, 6),
            (6, 7),
            (7, 4),
            (0, 4),
            (1, 5),
            (2, 6),
            (3, 7),
        ];
        let corners = self.corners();
        let p2 = &calib.p2;
        let mut hom = [[0.0f64; 3]; 8];
        for (h, c) in hom.iter_mut().zip(&corners) {
            for (r, hr) in h.iter_mut().enumerate() {
                *hr = p2[(r, 0)] * c[0] + p2[(r, 1)] * c[1] + p2[(r, 2)] * c[2] + p2[(r, 3)];
            }
        }
        let mut x1 = f64::INFINITY;
        let mut y1 = f64::INFINITY;
        let mut x2 = f64::NEG_INFINITY;
        let mut y2 = f64::NEG_INFINITY;
        let mut any = false;
        let mut add = |h: [f64; 3]| {
            let u = h[0] / h[2];
            let v = h[1] / h[2];
            x1 = x1.min(u);
            x2 = x2.max(u);
            y1 = y1.min(v);
            y2 = y2.max(v);
            any = true;
        };
        for h in &hom {
            if h[2] >= NEAR_PLANE_M {
                add(*h);
            }
        }
        for &(a, b) in &EDGES {
            let (ha, hb) = (hom[a], hom[b]);
            let (da, db) = (ha[2] - NEAR_PLANE_M, hb[2] - NEAR_PLANE_M);
            if (da < 0.0) != (db < 0.0) {
                let t = da / (da - db);
                add([
                    ha[0] + t * (hb[0] - ha[0]),
                    ha[1] + t * (hb[1] - ha[1]),
                    NEAR_PLANE_M,
                ]);
            }
        }
        if !any {
            return None;
        }
        let maxu = f64::from(width.max(1) - 1);
        let maxv = f64::from(height.max(1) - 1);
        let b = Box2d::new(
            x1.clamp(0.0, maxu),
            y1.clamp(0.0, maxv),
            x2.clamp(0.0, maxu),
            y2.clamp(0.0, maxv),
        );
        (b.width() > 0.0 && b.height() > 0.0).then_some(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::calib_000000;
    use std::f64::consts::PI;

    #[test]
    fn alpha_matches_label() {
        // 000000 Pedestrian: alpha -0.20, location (1.84, 1.47, 8.41), rotation_y 0.01.
        let b = Box3d::new([1.84, 1.47, 8.41], 1.89, 0.48, 1.2, 0.01);
        assert!((b.alpha() - -0.20).abs() < 0.01);
        let ry = Box3d::rotation_y_from_alpha(b.alpha(), b.location);
        assert!((ry - 0.01).abs() < 1e-12);
    }

    #[test]
    fn wrap() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert_eq!(wrap_angle(-PI), PI);
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(0.5), 0.5);
        assert!((wrap_angle(-0.5 - 2.0 * PI) + 0.5).abs() < 1e-12);
        assert!(wrap_angle(f64::NAN).is_nan());
        // f32 as the stages use it: in range, unchanged bit for bit.
        for a in [-3.1f32, -1.0, 0.0, 0.123_456_7, 2.5, std::f32::consts::PI] {
            assert_eq!(wrap_angle(a).to_bits(), a.to_bits(), "{a}");
        }
        assert!((wrap_angle(3.0 * std::f32::consts::PI) - std::f32::consts::PI).abs() < 1e-5);
    }

    #[test]
    fn alpha_f32_and_f64_agree_and_invert() {
        for (ry, x, z) in [
            (0.5, 0.0, 10.0),
            (0.0, 10.0, 10.0),
            (3.0, -10.0, 10.0),
            (-3.0, 5.0, 2.0),
        ] {
            let a64 = alpha(ry, x, z);
            let a32 = alpha(ry as f32, x as f32, z as f32);
            assert!((a64 - f64::from(a32)).abs() < 1e-6, "{ry} {x} {z}");
            assert!(a64 > -PI && a64 <= PI);
            let back = rotation_y_from_alpha(a64, x, z);
            assert!(wrap_angle(back - ry).abs() < 1e-12);
        }
        assert!((alpha(0.0f32, 10.0, 10.0) + std::f32::consts::FRAC_PI_4).abs() < 1e-6);
    }

    #[test]
    fn corners_axis_aligned() {
        let b = Box3d::new([1.0, 2.0, 10.0], 1.5, 2.0, 4.0, 0.0);
        let c = b.corners();
        assert_eq!(c[0], [3.0, 2.0, 11.0]);
        assert_eq!(c[2], [-1.0, 2.0, 9.0]);
        assert_eq!(c[4], [3.0, 0.5, 11.0]);
        // rotation_y = pi/2: heading along -z.
        let b = Box3d::new([0.0, 0.0, 0.0], 1.0, 2.0, 4.0, PI / 2.0);
        let c = b.corners();
        assert!((c[0][0] - 1.0).abs() < 1e-12 && (c[0][2] + 2.0).abs() < 1e-12);
    }

    #[test]
    fn projection_reproduces_label_box() {
        // 000000 Pedestrian, label bbox 712.40 143.00 810.73 307.92. The 2D boxes were annotated
        // separately from the 3D boxes, so they agree only to a few pixels (here 10 px on the right).
        let b = Box3d::new([1.84, 1.47, 8.41], 1.89, 0.48, 1.2, 0.01);
        let bb = b
            .project_to_image(&calib_000000(), 1224, 370)
            .expect("visible");
        let label = Box2d::new(712.40, 143.00, 810.73, 307.92);
        assert!(crate::box2d_iou(&bb, &label) > 0.85, "{bb:?}");
    }

    #[test]
    fn projection_behind_camera() {
        let c = calib_000000();
        // Entirely behind.
        let b = Box3d::new([0.0, 1.5, -10.0], 1.5, 1.6, 4.0, 0.0);
        assert!(b.project_to_image(&c, 1224, 370).is_none());
        // Straddling the camera: visible part spans the whole lower image.
        let b = Box3d::new([0.0, 1.5, 1.0], 1.5, 1.6, 4.0, PI / 2.0);
        let bb = b.project_to_image(&c, 1224, 370).expect("partly visible");
        assert_eq!(bb.x1, 0.0);
        assert_eq!(bb.x2, 1223.0);
        assert_eq!(bb.y2, 369.0);
        // Naively projecting the corners behind the camera would flip them; the clipped result must
        // still contain the projection of a visible point of the box.
        let (u, v, _) = c.rect_to_image([0.0, 0.2, 2.5]);
        assert!(u >= bb.x1 && u <= bb.x2 && v >= bb.y1 && v <= bb.y2);
    }
}
