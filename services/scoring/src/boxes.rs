//! The box arithmetic of the scoring stage: the paper's 3D delta parametrisation (Sec. 4.2), context
//! boxes, top-N selection and per-class NMS. The 2D IoU and the alpha / rotation_y conversion are
//! `prop3d_geometry`'s (`iou2d`, `alpha`, `rotation_y_from_alpha`), shared with the other stages.
//!
//! Everything here works on caller-owned buffers: no allocation.

use prop3d_frames::{Detection, Proposal};
use prop3d_geometry::iou2d;

/// Deltas that would make a size grow by more than e^4 (55x) are clamped (as Fast R-CNN clamps at
/// ln(1000/16)): a wild regression output must not overflow into an infinite box.
pub const MAX_LOG_SIZE_DELTA: f32 = 4.0;

/// A KITTI box: bottom-centre location, dimensions (h, w, l), rotation_y.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KittiBox {
    pub location: [f32; 3],
    /// h, w, l (m).
    pub size: [f32; 3],
    pub rotation_y: f32,
}

impl KittiBox {
    pub fn from_proposal(p: &Proposal) -> Self {
        Self {
            location: p.location,
            size: p.size,
            rotation_y: p.yaw,
        }
    }

    /// Geometric centre (x, y - h/2, z).
    pub fn centre(&self) -> [f32; 3] {
        [
            self.location[0],
            self.location[1] - self.size[0] / 2.0,
            self.location[2],
        ]
    }

    /// Axis-aligned extents in the camera frame: (l|cos| + w|sin|, h, l|sin| + w|cos|).
    pub fn extents(&self) -> [f32; 3] {
        let [h, w, l] = self.size;
        let (s, c) = self.rotation_y.sin_cos();
        let (s, c) = (s.abs(), c.abs());
        [l * c + w * s, h, l * s + w * c]
    }
}

/// Regression targets of box `g` relative to proposal `p`: (tx, ty, tz, th, tw, tl).
pub fn encode(p: &KittiBox, g: &KittiBox) -> [f32; 6] {
    let (pc, gc, e) = (p.centre(), g.centre(), p.extents());
    [
        (gc[0] - pc[0]) / e[0],
        (gc[1] - pc[1]) / e[1],
        (gc[2] - pc[2]) / e[2],
        (g.size[0] / p.size[0]).ln(),
        (g.size[1] / p.size[1]).ln(),
        (g.size[2] / p.size[2]).ln(),
    ]
}

/// Applies deltas to proposal `p` (inverse of [`encode`]); the rotation stays the proposal's (the
/// orientation head sets it). Size deltas are clamped to +-[`MAX_LOG_SIZE_DELTA`].
pub fn decode(p: &KittiBox, d: &[f32; 6]) -> KittiBox {
    let (pc, e) = (p.centre(), p.extents());
    let clamp = |v: f32| {
        if v.is_finite() {
            v.clamp(-MAX_LOG_SIZE_DELTA, MAX_LOG_SIZE_DELTA)
        } else {
            0.0
        }
    };
    let finite = |v: f32| if v.is_finite() { v } else { 0.0 };
    let c = [
        pc[0] + finite(d[0]) * e[0],
        pc[1] + finite(d[1]) * e[1],
        pc[2] + finite(d[2]) * e[2],
    ];
    let size = [
        p.size[0] * clamp(d[3]).exp(),
        p.size[1] * clamp(d[4]).exp(),
        p.size[2] * clamp(d[5]).exp(),
    ];
    KittiBox {
        location: [c[0], c[1] + size[0] / 2.0, c[2]],
        size,
        rotation_y: p.rotation_y,
    }
}

/// A box grown by `factor` about its centre (width and height), clipped to a `width x height` image.
pub fn context_box(b: [f32; 4], factor: f32, width: f32, height: f32) -> [f32; 4] {
    let (cx, cy) = ((b[0] + b[2]) * 0.5, (b[1] + b[3]) * 0.5);
    let (hw, hh) = ((b[2] - b[0]) * 0.5 * factor, (b[3] - b[1]) * 0.5 * factor);
    [
        (cx - hw).clamp(0.0, width - 1.0),
        (cy - hh).clamp(0.0, height - 1.0),
        (cx + hw).clamp(0.0, width - 1.0),
        (cy + hh).clamp(0.0, height - 1.0),
    ]
}

/// Picks the proposals the network scores: at most `n` in all, the best of each class group in turn
/// (the proposal stage writes group after group, best first), so every class gets an equal share.
/// Writes their indices into `out` (cleared first; its capacity should be `n`).
pub fn select_top(proposals: &[Proposal], n: usize, out: &mut Vec<usize>) {
    out.clear();
    if proposals.is_empty() || n == 0 {
        return;
    }
    let groups = 1 + proposals
        .windows(2)
        .filter(|w| w[0].class != w[1].class)
        .count();
    if proposals.len() <= n {
        out.extend(0..proposals.len());
        return;
    }
    let mut quota = n.div_ceil(groups);
    // Groups smaller than their share leave room for the others: widen the quota until n are taken.
    loop {
        out.clear();
        let mut start = 0;
        while start < proposals.len() {
            let class = proposals[start].class;
            let mut end = start;
            while end < proposals.len() && proposals[end].class == class {
                end += 1;
            }
            out.extend(start..end.min(start + quota));
            start = end;
        }
        if out.len() >= n || quota >= proposals.len() {
            break;
        }
        quota += (n - out.len()).div_ceil(groups);
    }
    out.truncate(n);
}

/// Greedy NMS per class on the 2D boxes: sorts `dets` by class then descending score, drops every box
/// whose IoU with a kept box of its class exceeds `iou`, keeps at most `max_keep` in all (the best
/// scores), and returns how many remain at the front of `dets`.
pub fn nms_per_class(dets: &mut [Detection], iou: f32, max_keep: usize) -> usize {
    dets.sort_unstable_by(|a, b| {
        a.class.cmp(&b.class).then(
            b.score
                .partial_cmp(&a.score)
                .unwrap_or(std::cmp::Ordering::Equal),
        )
    });
    let mut kept = 0;
    for i in 0..dets.len() {
        let d = dets[i];
        let suppressed = dets[..kept]
            .iter()
            .any(|k| k.class == d.class && iou2d(&k.bbox2d, &d.bbox2d) > iou);
        if !suppressed {
            dets[kept] = d;
            kept += 1;
        }
    }
    if kept > max_keep {
        dets[..kept].sort_unstable_by(|a, b| {
            b.score
                .partial_cmp(&a.score)
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        kept = max_keep;
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::PI;

    fn car() -> KittiBox {
        KittiBox {
            location: [2.0, 1.6, 20.0],
            size: [1.5, 1.6, 4.0],
            rotation_y: 0.0,
        }
    }

    #[test]
    fn encode_matches_hand_computed_values() {
        // Proposal at yaw 0: extents (l, h, w) = (4.0, 1.5, 1.6); centre (2.0, 0.85, 20.0).
        let p = car();
        let g = KittiBox {
            location: [2.4, 1.7, 21.6],
            size: [1.5 * 1.2, 1.6, 4.0 / 2.0],
            rotation_y: 0.3,
        };
        // g centre: (2.4, 1.7 - 0.9 = 0.8, 21.6).
        let t = encode(&p, &g);
        let want = [
            0.4 / 4.0,
            (0.8 - 0.85) / 1.5,
            1.6 / 1.6,
            1.2f32.ln(),
            0.0,
            0.5f32.ln(),
        ];
        for (a, b) in t.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{t:?} vs {want:?}");
        }
        // At yaw 90 degrees the x and z extents swap: (w, h, l) = (1.6, 1.5, 4.0).
        let p90 = KittiBox {
            rotation_y: PI / 2.0,
            ..p
        };
        let t90 = encode(&p90, &g);
        assert!((t90[0] - 0.4 / 1.6).abs() < 1e-5, "{t90:?}");
        assert!((t90[2] - 1.6 / 4.0).abs() < 1e-5, "{t90:?}");
    }

    #[test]
    fn decode_inverts_encode() {
        let p = car();
        for (i, ry) in [0.0f32, PI / 2.0, 0.7].into_iter().enumerate() {
            let p = KittiBox {
                rotation_y: ry,
                ..p
            };
            let g = KittiBox {
                location: [1.0 + i as f32, 1.8, 25.0],
                size: [1.4, 1.7, 3.6],
                rotation_y: ry,
            };
            let d = decode(&p, &encode(&p, &g));
            for k in 0..3 {
                assert!(
                    (d.location[k] - g.location[k]).abs() < 1e-4,
                    "{d:?} vs {g:?}"
                );
                assert!((d.size[k] - g.size[k]).abs() < 1e-4, "{d:?} vs {g:?}");
            }
        }
    }

    #[test]
    fn decode_clamps_wild_deltas() {
        let d = decode(
            &car(),
            &[f32::NAN, 0.0, f32::INFINITY, 100.0, -100.0, f32::NAN],
        );
        assert!(d.location.iter().all(|v| v.is_finite()));
        assert!((d.size[0] - 1.5 * 4f32.exp()).abs() < 1e-3);
        assert!((d.size[1] - 1.6 * (-4f32).exp()).abs() < 1e-5);
        assert_eq!(d.size[2], 4.0);
    }

    #[test]
    fn alpha_and_rotation_y_convert_both_ways() {
        use prop3d_geometry::{alpha, rotation_y_from_alpha, wrap_angle};
        // Straight ahead (x = 0): alpha = rotation_y.
        assert!((alpha(0.5f32, 0.0, 10.0) - 0.5).abs() < 1e-6);
        // 45 degrees to the right (x = z): alpha = ry - pi/4.
        let a = alpha(0.0f32, 10.0, 10.0);
        assert!((a + PI / 4.0).abs() < 1e-6, "{a}");
        // Wrapping: ry = 3.0 rad at x = -z gives 3.0 + pi/4 -> wrapped below -pi/2.
        let a = alpha(3.0f32, -10.0, 10.0);
        assert!((a - (3.0 + PI / 4.0 - 2.0 * PI)).abs() < 1e-5, "{a}");
        for &(ry, x, z) in &[
            (0.3f32, 4.0f32, 12.0f32),
            (-2.9, -7.0, 30.0),
            (3.1, 1.0, 5.0),
        ] {
            let back = rotation_y_from_alpha(alpha(ry, x, z), x, z);
            assert!((wrap_angle(back - ry)).abs() < 1e-5, "{ry} -> {back}");
        }
        assert!((wrap_angle(-PI) - PI).abs() < 1e-6);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
    }

    #[test]
    fn context_box_grows_and_clips() {
        let c = context_box([100.0, 100.0, 200.0, 140.0], 1.5, 1242.0, 375.0);
        assert_eq!(c, [75.0, 90.0, 225.0, 150.0]);
        let c = context_box([0.0, 300.0, 50.0, 374.0], 1.5, 1242.0, 375.0);
        assert_eq!(c, [0.0, 281.5, 62.5, 374.0]);
    }

    fn det(class: u32, score: f32, x: f32) -> Detection {
        Detection {
            class,
            score,
            bbox2d: [x, 100.0, x + 50.0, 150.0],
            ..Default::default()
        }
    }

    #[test]
    fn nms_is_per_class_and_keeps_no_overlapping_pair() {
        let mut d = [
            det(0, 0.9, 100.0),
            det(0, 0.8, 105.0), // overlaps the first: IoU 45/55 > 0.5
            det(1, 0.7, 105.0), // another class: kept
            det(0, 0.6, 300.0),
        ];
        let n = nms_per_class(&mut d, 0.5, 10);
        assert_eq!(n, 3);
        let scores: Vec<f32> = d[..n].iter().map(|d| d.score).collect();
        assert_eq!(scores, [0.9, 0.6, 0.7]);
        for a in &d[..n] {
            for b in &d[..n] {
                if !std::ptr::eq(a, b) && a.class == b.class {
                    assert!(iou2d(&a.bbox2d, &b.bbox2d) <= 0.5);
                }
            }
        }
        let mut d = [det(0, 0.1, 0.0), det(1, 0.9, 0.0), det(2, 0.5, 0.0)];
        assert_eq!(nms_per_class(&mut d, 0.5, 2), 2);
        assert_eq!([d[0].score, d[1].score], [0.9, 0.5]);
    }

    #[test]
    fn top_n_shares_between_class_groups() {
        let mk = |class| Proposal {
            class,
            ..Default::default()
        };
        let props: Vec<Proposal> = (0..10)
            .map(|_| mk(0))
            .chain((0..2).map(|_| mk(1)))
            .chain((0..10).map(|_| mk(2)))
            .collect();
        let mut out = Vec::with_capacity(9);
        select_top(&props, 9, &mut out);
        assert_eq!(out.len(), 9);
        let per = |c| out.iter().filter(|&&i| props[i].class == c).count();
        // Quota 3 each; the Pedestrian group has 2, so the others share the spare one.
        assert_eq!(per(1), 2);
        assert_eq!(per(0) + per(2), 7);
        assert!(per(0) >= 3 && per(2) >= 3);
        select_top(&props, 100, &mut out);
        assert_eq!(out.len(), 22);
        select_top(&props, 0, &mut out);
        assert!(out.is_empty());
    }
}
