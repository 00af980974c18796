//! Point clouds in the rectified camera frame (x right, y down, z forward, metres), each point
//! `[x, y, z, intensity]`:
//!
//! - [`StereoProjector`]: disparity map -> points, `z = fx * b / d`, back-projected through `P2` exactly
//!   (including its principal point and the camera-2 offset), with depth / height cropping and optional
//!   subsampling; intensity is the grey value / 255.
//! - [`LidarProjector`]: Velodyne points -> `R0_rect * Tr_velo_to_cam` -> cropped to the left camera's
//!   field of view (in front of it and projecting inside the image) and to the same depth / height box;
//!   intensity is the reflectance.
//!
//! The hybrid mode of the paper ("Stereo vs LIDAR") keeps both clouds, each in its own segment of the
//! depth frame: the stereo cloud (and the disparity map) for road classification, the LIDAR cloud for the
//! plane fit and the proposal potentials. Outputs are caller-allocated; nothing here allocates.

use prop3d_geometry::Calibration;

/// Cropping and subsampling of a cloud.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CloudConfig {
    /// Keep points with `min_depth_m <= z <= max_depth_m`.
    pub min_depth_m: f32,
    pub max_depth_m: f32,
    /// Keep points with `min_y_m <= y <= max_y_m` (y points down; the camera is ~1.65 m above the road,
    /// so the defaults keep from 0.85 m below the road to 4.65 m above it).
    pub min_y_m: f32,
    pub max_y_m: f32,
    /// Stereo only: keep every `subsample`-th pixel in x and in y (1 = all).
    pub subsample: usize,
}

impl Default for CloudConfig {
    fn default() -> Self {
        Self {
            min_depth_m: 0.5,
            max_depth_m: 80.0,
            min_y_m: -3.0,
            max_y_m: 2.5,
            subsample: 1,
        }
    }
}

impl CloudConfig {
    #[inline]
    fn keep(&self, p: [f32; 3]) -> bool {
        p[2] >= self.min_depth_m
            && p[2] <= self.max_depth_m
            && p[1] >= self.min_y_m
            && p[1] <= self.max_y_m
            && p[0].is_finite()
    }
}

/// Disparity -> rectified camera points for one calibration.
///
/// `P2 = [M | p4]` maps `X` to `w * (u, v, 1) = M X + p4`, so `X = w * M^-1 (u, v, 1) - M^-1 p4`, linear
/// in `u` and `v` for a given depth `w`: the constants are taken once from the calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoProjector {
    /// `fx * baseline`: depth = `fb / disparity`.
    pub fb: f32,
    a_u: [f32; 3],
    a_v: [f32; 3],
    a_1: [f32; 3],
    c: [f32; 3],
}

impl StereoProjector {
    /// Constants of `calib`'s left camera.
    pub fn new(calib: &Calibration) -> Self {
        let f = |p: [f64; 3]| p.map(|v| v as f32);
        let o0 = calib.image_to_rect(0.0, 0.0, 0.0);
        let o1 = calib.image_to_rect(0.0, 0.0, 1.0);
        let ou = calib.image_to_rect(1.0, 0.0, 1.0);
        let ov = calib.image_to_rect(0.0, 1.0, 1.0);
        let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
        Self {
            fb: (calib.fx() * calib.baseline()) as f32,
            a_u: f(sub(ou, o1)),
            a_v: f(sub(ov, o1)),
            a_1: f(sub(o1, o0)),
            c: f(o0),
        }
    }

    /// The rectified point of pixel `(u, v)` with disparity `d > 0`.
    #[inline]
    pub fn point(&self, u: f32, v: f32, d: f32) -> [f32; 3] {
        let w = self.fb / d;
        std::array::from_fn(|i| w * (self.a_u[i] * u + self.a_v[i] * v + self.a_1[i]) + self.c[i])
    }

    /// Points of the valid pixels of `disp` (`width x height`) that pass `cfg`, into `out`; intensity from
    /// `gray` (same size) or 0. Returns how many were written (at most `out.len()`).
    pub fn project(
        &self,
        disp: &[f32],
        width: usize,
        gray: Option<&[u8]>,
        cfg: &CloudConfig,
        out: &mut [[f32; 4]],
    ) -> usize {
        if width == 0 || self.fb <= 0.0 || !self.fb.is_finite() {
            return 0;
        }
        let step = cfg.subsample.max(1);
        let height = disp.len() / width;
        let mut n = 0;
        for y in (0..height).step_by(step) {
            for x in (0..width).step_by(step) {
                let d = disp[y * width + x];
                if d <= 0.0 || !d.is_finite() {
                    continue;
                }
                let p = self.point(x as f32, y as f32, d);
                if !cfg.keep(p) {
                    continue;
                }
                if n == out.len() {
                    return n;
                }
                let i = gray
                    .and_then(|g| g.get(y * width + x))
                    .map_or(0.0, |&g| f32::from(g) / 255.0);
                out[n] = [p[0], p[1], p[2], i];
                n += 1;
            }
        }
        n
    }
}

/// Velodyne -> rectified camera, cropped to the left camera's view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LidarProjector {
    /// `R0_rect * Tr_velo_to_cam`, row-major 3x4.
    pub m: [[f32; 4]; 3],
    /// `P2`, row-major 3x4.
    pub p2: [[f32; 4]; 3],
}

impl LidarProjector {
    /// Constants of `calib`.
    pub fn new(calib: &Calibration) -> Self {
        let m = calib.velo_to_rect_matrix();
        let (p2, _, _, _) = calib.to_arrays();
        Self {
            m: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)] as f32)),
            p2: std::array::from_fn(|r| std::array::from_fn(|c| p2[r * 4 + c] as f32)),
        }
    }

    /// One Velodyne point in the rectified camera frame.
    #[inline]
    pub fn to_rect(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|r| {
            self.m[r][0] * p[0] + self.m[r][1] * p[1] + self.m[r][2] * p[2] + self.m[r][3]
        })
    }

    /// Transforms `scan` (Velodyne `[x, y, z, reflectance]`), keeps the points in front of the camera that
    /// project inside a `width x height` image and pass `cfg`, into `out`. Returns how many were written.
    pub fn project(
        &self,
        scan: &[[f32; 4]],
        width: usize,
        height: usize,
        cfg: &CloudConfig,
        out: &mut [[f32; 4]],
    ) -> usize {
        let mut n = 0;
        for q in scan {
            let p = self.to_rect([q[0], q[1], q[2]]);
            if !cfg.keep(p) {
                continue;
            }
            let h: [f32; 3] = std::array::from_fn(|r| {
                self.p2[r][0] * p[0] + self.p2[r][1] * p[1] + self.p2[r][2] * p[2] + self.p2[r][3]
            });
            if h[2] <= 0.0 {
                continue;
            }
            let (u, v) = (h[0] / h[2], h[1] / h[2]);
            if !(u >= 0.0 && v >= 0.0 && u < width as f32 && v < height as f32) {
                continue;
            }
            if n == out.len() {
                return n;
            }
            out[n] = [p[0], p[1], p[2], q[3]];
            n += 1;
        }
        n
    }
}
