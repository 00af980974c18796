//! The KITTI calibration: projection matrices of the two colour cameras, the rectifying rotation and the
//! Velodyne-to-camera transform, with the stereo quantities derived from them.

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3, Vector4};

/// Errors of the geometry crate (invalid calibrations).
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum GeometryError {
    /// A projection matrix whose left 3x3 block cannot be inverted, or whose focal length is not positive.
    #[error("calibration: matrix {matrix} is degenerate ({reason})")]
    Degenerate {
        /// Which matrix (`P2`, `P3`, `R0_rect`, `Tr_velo_to_cam`).
        matrix: &'static str,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A value that is not finite.
    #[error("calibration: matrix {matrix} entry {index} is not finite ({value})")]
    NotFinite {
        /// Which matrix.
        matrix: &'static str,
        /// Row-major index of the entry.
        index: usize,
        /// The value.
        value: f64,
    },
}

/// A KITTI object/raw calibration, everything in f64.
///
/// `P2`/`P3` project points in the rectified camera-0 frame to pixels of the left (image_2) and right
/// (image_3) colour cameras. `R0_rect` rotates the unrectified camera-0 frame into the rectified one, and
/// `Tr_velo_to_cam` maps Velodyne points into the unrectified camera-0 frame, so
/// `x_rect = R0_rect * Tr_velo_to_cam * x_velo` and `pixel ~ P2 * x_rect`.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Left colour camera projection (image_2), 3x4.
    pub p2: Matrix3x4<f64>,
    /// Right colour camera projection (image_3), 3x4.
    pub p3: Matrix3x4<f64>,
    /// Rectifying rotation of camera 0.
    pub r0_rect: Matrix3<f64>,
    /// Velodyne to (unrectified) camera 0, rigid 3x4.
    pub tr_velo_to_cam: Matrix3x4<f64>,
    // Derived, cached at construction.
    velo_to_rect: Matrix3x4<f64>,
    rect_to_velo: Matrix3x4<f64>,
    p2_left_inv: Matrix3<f64>,
}

/// `values` is nalgebra's column-major storage of a matrix with `rows` rows; the error reports the
/// row-major index, as in the calibration files.
fn check_finite(matrix: &'static str, values: &[f64], rows: usize) -> Result<(), GeometryError> {
    let cols = values.len() / rows;
    match values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((i, &value)) => Err(GeometryError::NotFinite {
            matrix,
            index: (i % rows) * cols + i / rows,
            value,
        }),
        None => Ok(()),
    }
}

impl Calibration {
    /// Builds a calibration from nalgebra matrices, checking that `P2` is invertible with a positive focal
    /// length and that every entry is finite.
    pub fn new(
        p2: Matrix3x4<f64>,
        p3: Matrix3x4<f64>,
        r0_rect: Matrix3<f64>,
        tr_velo_to_cam: Matrix3x4<f64>,
    ) -> Result<Self, GeometryError> {
        check_finite("P2", p2.as_slice(), 3)?;
        check_finite("P3", p3.as_slice(), 3)?;
        check_finite("R0_rect", r0_rect.as_slice(), 3)?;
        check_finite("Tr_velo_to_cam", tr_velo_to_cam.as_slice(), 3)?;
        if p2[(0, 0)] <= 0.0 || p2[(1, 1)] <= 0.0 {
            return Err(GeometryError::Degenerate {
                matrix: "P2",
                reason: "focal length must be positive",
            });
        }
        let p2_left: Matrix3<f64> = p2.fixed_view::<3, 3>(0, 0).into_owned();
        let p2_left_inv = p2_left.try_inverse().ok_or(GeometryError::Degenerate {
            matrix: "P2",
            reason: "left 3x3 block is singular",
        })?;
        let mut velo4 = Matrix4::<f64>::identity();
        velo4
            .fixed_view_mut::<3, 4>(0, 0)
            .copy_from(&tr_velo_to_cam);
        let mut r4 = Matrix4::<f64>::identity();
        r4.fixed_view_mut::<3, 3>(0, 0).copy_from(&r0_rect);
        let v2r4 = r4 * velo4;
        let r2v4 = v2r4.try_inverse().ok_or(GeometryError::Degenerate {
            matrix: "Tr_velo_to_cam",
            reason: "R0_rect * Tr_velo_to_cam is singular",
        })?;
        let c = Self {
            p2,
            p3,
            r0_rect,
            tr_velo_to_cam,
            velo_to_rect: v2r4.fixed_view::<3, 4>(0, 0).into_owned(),
            rect_to_velo: r2v4.fixed_view::<3, 4>(0, 0).into_owned(),
            p2_left_inv,
        };
        // Finite entries can still derive infinite ones (P2[3] = 1e308 and P3[3] = -1e308 make an
        // infinite baseline, so depth = f * B / d is infinite for every pixel): refuse those too.
        if !c.baseline().is_finite() {
            return Err(GeometryError::Degenerate {
                matrix: "P3",
                reason: "the stereo baseline from P2/P3 is not finite",
            });
        }
        for (matrix, values) in [
            ("P2", c.p2_left_inv.as_slice()),
            ("Tr_velo_to_cam", c.velo_to_rect.as_slice()),
            ("Tr_velo_to_cam", c.rect_to_velo.as_slice()),
        ] {
            if !values.iter().all(|v| v.is_finite()) {
                return Err(GeometryError::Degenerate {
                    matrix,
                    reason: "a derived transform (inverse or product) is not finite",
                });
            }
        }
        Ok(c)
    }

    /// Builds a calibration from row-major arrays, as in the KITTI text files and the wire `Calib` record.
    pub fn from_arrays(
        p2: &[f64; 12],
        p3: &[f64; 12],
        r0_rect: &[f64; 9],
        tr_velo_to_cam: &[f64; 12],
    ) -> Result<Self, GeometryError> {
        Self::new(
            Matrix3x4::from_row_slice(p2),
            Matrix3x4::from_row_slice(p3),
            Matrix3::from_row_slice(r0_rect),
            Matrix3x4::from_row_slice(tr_velo_to_cam),
        )
    }

    /// A stereo-only calibration (no LIDAR): `R0_rect` and `Tr_velo_to_cam` are identity. Used for the
    /// odometry and stereo benchmarks, whose calibration has only P0..P3.
    pub fn from_projections(p2: &[f64; 12], p3: &[f64; 12]) -> Result<Self, GeometryError> {
        let id34 = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let id33 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        Self::from_arrays(p2, p3, &id33, &id34)
    }

    /// Row-major copies `(P2, P3, R0_rect, Tr_velo_to_cam)`, the layout of the wire `Calib` record.
    pub fn to_arrays(&self) -> ([f64; 12], [f64; 12], [f64; 9], [f64; 12]) {
        fn rm34(m: &Matrix3x4<f64>) -> [f64; 12] {
            let mut out = [0.0; 12];
            for r in 0..3 {
                for c in 0..4 {
                    out[r * 4 + c] = m[(r, c)];
                }
            }
            out
        }
        let mut r0 = [0.0; 9];
        for r in 0..3 {
            for c in 0..3 {
                r0[r * 3 + c] = self.r0_rect[(r, c)];
            }
        }
        (
            rm34(&self.p2),
            rm34(&self.p3),
            r0,
            rm34(&self.tr_velo_to_cam),
        )
    }

    /// Horizontal focal length `fx` of the left colour camera, pixels (`P2[0,0]`).
    pub fn fx(&self) -> f64 {
        self.p2[(0, 0)]
    }

    /// Vertical focal length `fy` of the left colour camera, pixels (`P2[1,1]`).
    pub fn fy(&self) -> f64 {
        self.p2[(1, 1)]
    }

    /// Principal point `(cx, cy)` of the left colour camera, pixels.
    pub fn principal_point(&self) -> (f64, f64) {
        (self.p2[(0, 2)], self.p2[(1, 2)])
    }

    /// Stereo baseline between image_2 and image_3, metres, positive:
    /// `(P2[0,3] - P3[0,3]) / fx` (P2 and P3 hold `fx * t_x` with camera 3 to the right of camera 2).
    pub fn baseline(&self) -> f64 {
        (self.p2[(0, 3)] - self.p3[(0, 3)]) / self.fx()
    }

    /// Depth (metres, along the optical axis of camera 2) of a disparity in pixels: `fx * b / d`.
    /// Returns `None` for a non-positive or non-finite disparity.
    pub fn disparity_to_depth(&self, disparity: f64) -> Option<f64> {
        (disparity > 0.0 && disparity.is_finite()).then(|| self.fx() * self.baseline() / disparity)
    }

    /// Disparity (pixels) of a depth in metres: `fx * b / z`. Returns `None` for a non-positive depth.
    pub fn depth_to_disparity(&self, depth: f64) -> Option<f64> {
        (depth > 0.0 && depth.is_finite()).then(|| self.fx() * self.baseline() / depth)
    }

    /// The 3x4 rigid transform Velodyne -> rectified camera (`R0_rect * Tr_velo_to_cam`).
    pub fn velo_to_rect_matrix(&self) -> &Matrix3x4<f64> {
        &self.velo_to_rect
    }

    /// Maps a Velodyne point into the rectified camera frame.
    pub fn velo_to_rect(&self, p: [f64; 3]) -> [f64; 3] {
        let v = self.velo_to_rect * Vector4::new(p[0], p[1], p[2], 1.0);
        [v.x, v.y, v.z]
    }

    /// Maps a rectified-camera point back into the Velodyne frame.
    pub fn rect_to_velo(&self, p: [f64; 3]) -> [f64; 3] {
        let v = self.rect_to_velo * Vector4::new(p[0], p[1], p[2], 1.0);
        [v.x, v.y, v.z]
    }

    /// Projects a rectified-camera point to image_2 pixels. Returns `(u, v, w)` where `w` is the depth along
    /// the optical axis of camera 2 (`w <= 0`: behind the camera, pixel meaningless).
    pub fn rect_to_image(&self, p: [f64; 3]) -> (f64, f64, f64) {
        let h = self.p2 * Vector4::new(p[0], p[1], p[2], 1.0);
        (h.x / h.z, h.y / h.z, h.z)
    }

    /// Projects a rectified-camera point with `P3` (image_3 pixels); same convention as [`Self::rect_to_image`].
    pub fn rect_to_image_right(&self, p: [f64; 3]) -> (f64, f64, f64) {
        let h = self.p3 * Vector4::new(p[0], p[1], p[2], 1.0);
        (h.x / h.z, h.y / h.z, h.z)
    }

    /// Back-projects pixel `(u, v)` of image_2 at depth `w` (camera-2 optical-axis depth, as returned by
    /// [`Self::rect_to_image`] and by [`Self::disparity_to_depth`]) into the rectified camera frame. This is
    /// the exact inverse of [`Self::rect_to_image`].
    pub fn image_to_rect(&self, u: f64, v: f64, w: f64) -> [f64; 3] {
        let rhs = Vector3::new(u * w, v * w, w) - self.p2.column(3);
        let x = self.p2_left_inv * rhs;
        [x.x, x.y, x.z]
    }

    /// Back-projects a disparity-map pixel into the rectified camera frame; `None` where the disparity is
    /// invalid (`<= 0`).
    pub fn disparity_to_rect(&self, u: f64, v: f64, disparity: f64) -> Option<[f64; 3]> {
        self.disparity_to_depth(disparity)
            .map(|w| self.image_to_rect(u, v, w))
    }

    /// Transforms Velodyne points `[x, y, z, reflectance]` into rectified camera points
    /// `[x, y, z, reflectance]` (f32 batch, caller-allocated output of the same length; extra elements of
    /// the longer slice are left untouched). Returns the number of points written.
    pub fn velo_points_to_rect(&self, src: &[[f32; 4]], dst: &mut [[f32; 4]]) -> usize {
        let m = &self.velo_to_rect;
        let mf = [
            [
                m[(0, 0)] as f32,
                m[(0, 1)] as f32,
                m[(0, 2)] as f32,
                m[(0, 3)] as f32,
            ],
            [
                m[(1, 0)] as f32,
                m[(1, 1)] as f32,
                m[(1, 2)] as f32,
                m[(1, 3)] as f32,
            ],
            [
                m[(2, 0)] as f32,
                m[(2, 1)] as f32,
                m[(2, 2)] as f32,
                m[(2, 3)] as f32,
            ],
        ];
        let n = src.len().min(dst.len());
        for (s, d) in src[..n].iter().zip(dst[..n].iter_mut()) {
            for (r, row) in mf.iter().enumerate() {
                d[r] = row[0] * s[0] + row[1] * s[1] + row[2] * s[2] + row[3];
            }
            d[3] = s[3];
        }
        n
    }

    /// Projects rectified-camera points `[x, y, z, _]` into image_2, writing `[u, v, w]` (`w` = camera-2
    /// depth; `u, v` are meaningless where `w <= 0`). f32 batch with caller-allocated output; returns the
    /// number of points written (the shorter length).
    pub fn rect_points_to_image(&self, src: &[[f32; 4]], dst: &mut [[f32; 3]]) -> usize {
        let m = &self.p2;
        let mf = [
            [
                m[(0, 0)] as f32,
                m[(0, 1)] as f32,
                m[(0, 2)] as f32,
                m[(0, 3)] as f32,
            ],
            [
                m[(1, 0)] as f32,
                m[(1, 1)] as f32,
                m[(1, 2)] as f32,
                m[(1, 3)] as f32,
            ],
            [
                m[(2, 0)] as f32,
                m[(2, 1)] as f32,
                m[(2, 2)] as f32,
                m[(2, 3)] as f32,
            ],
        ];
        let n = src.len().min(dst.len());
        for (s, d) in src[..n].iter().zip(dst[..n].iter_mut()) {
            let mut h = [0.0f32; 3];
            for (hr, row) in h.iter_mut().zip(&mf) {
                *hr = row[0] * s[0] + row[1] * s[1] + row[2] * s[2] + row[3];
            }
            let inv = if h[2] != 0.0 { 1.0 / h[2] } else { 0.0 };
            *d = [h[0] * inv, h[1] * inv, h[2]];
        }
        n
    }
}

/// KITTI object training 000000 calibration.
#[cfg(test)]
pub(crate) fn calib_000000() -> Calibration {
    Calibration::from_arrays(
        &[
            707.0493,
            0.0,
            604.0814,
            45.75831,
            0.0,
            707.0493,
            180.5066,
            -0.3454157,
            0.0,
            0.0,
            1.0,
            0.004981016,
        ],
        &[
            707.0493,
            0.0,
            604.0814,
            -334.1081,
            0.0,
            707.0493,
            180.5066,
            2.33066,
            0.0,
            0.0,
            1.0,
            0.003201153,
        ],
        &[
            0.9999128,
            0.01009263,
            -0.008511932,
            -0.01012729,
            0.9999406,
            -0.004037671,
            0.008470675,
            0.004123522,
            0.9999556,
        ],
        &[
            0.006927964,
            -0.9999722,
            -0.002757829,
            -0.02457729,
            -0.001162982,
            0.002749836,
            -0.9999955,
            -0.06127237,
            0.9999753,
            0.006931141,
            -0.001143899,
            -0.3321029,
        ],
    )
    .expect("valid calibration")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn baseline_and_focal() {
        let c = calib_000000();
        assert!((c.fx() - 707.0493).abs() < 1e-9);
        // (45.75831 + 334.1081) / 707.0493 = 0.537254...
        assert!((c.baseline() - (45.75831 + 334.1081) / 707.0493).abs() < 1e-12);
        assert!(c.baseline() > 0.5 && c.baseline() < 0.55);
        let z = c.disparity_to_depth(38.0).expect("valid");
        assert!((c.depth_to_disparity(z).expect("valid") - 38.0).abs() < 1e-9);
        assert!(c.disparity_to_depth(0.0).is_none());
        assert!(c.disparity_to_depth(-1.0).is_none());
    }

    #[test]
    fn velo_round_trip_and_axes() {
        let c = calib_000000();
        let p = [10.0, 2.0, -1.0];
        let r = c.velo_to_rect(p);
        // Velodyne forward (x) is camera z, left (y) is camera -x, up (z) is camera -y.
        assert!((r[2] - 10.0).abs() < 0.5 && (r[0] + 2.0).abs() < 0.5 && (r[1] - 1.0).abs() < 0.5);
        let b = c.rect_to_velo(r);
        for i in 0..3 {
            assert!((b[i] - p[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn projection_matches_label_2d_box() {
        // Pedestrian of 000000: bottom centre (1.84, 1.47, 8.41), h 1.89; 2D box x 712.40..810.73.
        let c = calib_000000();
        let (u, _, _) = c.rect_to_image([1.84, 1.47 - 1.89 / 2.0, 8.41]);
        assert!(u > 712.4 && u < 810.73, "u = {u}");
    }

    #[test]
    fn disparity_back_projection_consistent() {
        let c = calib_000000();
        let p = [3.0, 1.2, 20.0];
        let (ul, vl, w) = c.rect_to_image(p);
        let (ur, vr, _) = c.rect_to_image_right(p);
        // P3 has a 2.7 px vertical offset term, i.e. 0.13 px at 20 m.
        assert!((vl - vr).abs() < 0.2);
        let d = ul - ur;
        let q = c.disparity_to_rect(ul, vl, d).expect("positive disparity");
        // P3 has small vertical/depth offsets besides the baseline, so stereo depth is exact to ~0.5%.
        assert!((q[2] - p[2]).abs() < 0.1, "{q:?}");
        let q = c.image_to_rect(ul, vl, w);
        for i in 0..3 {
            assert!((q[i] - p[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn rejects_bad_matrices() {
        let z = [0.0; 12];
        assert!(Calibration::from_projections(&z, &z).is_err());
        let mut p = [
            700.0, 0.0, 600.0, 0.0, 0.0, 700.0, 180.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        assert!(Calibration::from_projections(&p, &p).is_ok());
        p[3] = f64::NAN;
        assert!(matches!(
            Calibration::from_projections(&p, &p),
            Err(GeometryError::NotFinite { index: 3, .. })
        ));
    }

    /// Found by the KITTI calibration fuzz harness's property (fuzz/regressions/kitti_calib/
    /// infinite-baseline.txt): finite entries whose difference overflows gave an infinite baseline,
    /// accepted, and so infinite depth for every disparity.
    #[test]
    fn rejects_finite_matrices_with_an_infinite_baseline() {
        let mut p2 = [
            700.0, 0.0, 600.0, 1e308, 0.0, 700.0, 180.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        let mut p3 = p2;
        p3[3] = -1e308;
        let e = Calibration::from_projections(&p2, &p3).expect_err("infinite baseline");
        assert!(e.to_string().contains("baseline"), "{e}");
        // A tiny focal length against a large offset overflows the same way.
        p2[3] = 1e300;
        p3[3] = 0.0;
        p2[0] = 1e-300;
        p3[0] = 1e-300;
        assert!(Calibration::from_projections(&p2, &p3).is_err());
    }

    #[test]
    fn arrays_round_trip() {
        let c = calib_000000();
        let (a, b, r, t) = c.to_arrays();
        let d = Calibration::from_arrays(&a, &b, &r, &t).expect("valid");
        assert_eq!(c, d);
        assert!((a[3] - 45.75831).abs() < 1e-12);
    }

    #[test]
    fn batch_projection_matches_scalar() {
        let c = calib_000000();
        let src = [
            [3.0f32, 1.2, 20.0, 0.0],
            [-5.0, 0.5, 7.5, 1.0],
            [0.0, 0.0, -3.0, 0.0],
        ];
        let mut dst = [[0.0f32; 3]; 3];
        assert_eq!(c.rect_points_to_image(&src, &mut dst), 3);
        for (s, d) in src.iter().zip(&dst) {
            let (u, v, w) = c.rect_to_image([s[0] as f64, s[1] as f64, s[2] as f64]);
            assert!((u as f32 - d[0]).abs() < 1e-2 && (v as f32 - d[1]).abs() < 1e-2);
            assert!((w as f32 - d[2]).abs() < 1e-4);
        }
        assert!(dst[2][2] < 0.0, "behind the camera");
    }

    #[test]
    fn batch_velo_matches_scalar() {
        let c = calib_000000();
        let src = [[10.0f32, 2.0, -1.0, 0.5], [5.0, -3.0, 0.2, 0.1]];
        let mut dst = [[0.0f32; 4]; 2];
        assert_eq!(c.velo_points_to_rect(&src, &mut dst), 2);
        for (s, d) in src.iter().zip(&dst) {
            let r = c.velo_to_rect([s[0] as f64, s[1] as f64, s[2] as f64]);
            for i in 0..3 {
                assert!((r[i] as f32 - d[i]).abs() < 1e-4);
            }
            assert_eq!(d[3], s[3]);
        }
    }
}
