//! The ground-plane stage as a plain library: superpixels -> features -> MLP -> RANSAC -> gate -> fallback.
//!
//! [`GroundEstimator::new`] allocates every buffer; the `process_*` calls allocate nothing and never
//! panic. Every output carries a plane: a fresh fit that passed the gate (`FLAG_VALID`), or the last good
//! plane / the prior plane marked `FLAG_FALLBACK` with the reason.

use crate::features::FeatureExtractor;
use crate::mlp::Mlp;
use crate::plane::{self, GateConfig, GateReject, PRIOR_PLANE, PlaneFit, RansacConfig};
use crate::slic::{FrameError, Slic, SlicConfig, SlicError};

/// The fit passed the gate (wire `GroundPlane::flags`).
pub const FLAG_VALID: u32 = 1;
/// The fit was rejected (or impossible); the plane is the last good one or the prior.
pub const FLAG_FALLBACK: u32 = 2;

/// Which cloud is classified and which is fitted (DESIGN.md "Input modes"): the pipeline's one
/// input-mode type.
pub use prop3d_config::InputMode as Mode;

/// Rectified stereo camera (left = KITTI camera 2), from the 3x4 projection matrices P2, P3.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoCamera {
    pub f: f64,
    pub cx: f64,
    pub cy: f64,
    pub baseline_m: f64,
    /// Camera 2 centre offset relative to the rectified reference camera (K^-1 P2[:, 3]).
    pub t: [f64; 3],
    pub p2: [f64; 12],
}

/// Errors in calibration or configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SetupError {
    #[error("calibration: {field}: {msg}")]
    Calib { field: &'static str, msg: String },
    #[error(transparent)]
    Slic(#[from] SlicError),
    #[error("config: {field}: {msg}")]
    Config { field: &'static str, msg: String },
}

impl StereoCamera {
    pub fn from_projections(p2: &[f64; 12], p3: &[f64; 12]) -> Result<Self, SetupError> {
        let f = p2[0];
        if !(f > 0.0) || !(p2[5] > 0.0) {
            return Err(SetupError::Calib {
                field: "P2",
                msg: format!("focal length {f} not positive"),
            });
        }
        let (cx, cy) = (p2[2], p2[6]);
        let t = |p: &[f64; 12]| {
            let tz = p[11];
            let ty = (p[7] - cy * tz) / p[5];
            let tx = (p[3] - cx * tz) / f;
            [tx, ty, tz]
        };
        let t2 = t(p2);
        let t3 = t(p3);
        let baseline_m = t2[0] - t3[0];
        if !(baseline_m > 0.0) || !baseline_m.is_finite() {
            return Err(SetupError::Calib {
                field: "P3",
                msg: format!(
                    "stereo baseline {baseline_m} m not positive (P2[3]={}, P3[3]={})",
                    p2[3], p3[3]
                ),
            });
        }
        Ok(Self {
            f,
            cx,
            cy,
            baseline_m,
            t: t2,
            p2: *p2,
        })
    }

    /// 3D point (rectified reference camera frame) of left-image pixel `(u, v)` with disparity `d > 0`.
    #[inline]
    pub fn point(&self, u: f64, v: f64, d: f64) -> [f32; 3] {
        let z = self.f * self.baseline_m / d;
        let x = (u - self.cx) * z / self.f;
        let y = (v - self.cy) * z / self.f;
        [
            (x - self.t[0]) as f32,
            (y - self.t[1]) as f32,
            (z - self.t[2]) as f32,
        ]
    }

    /// Project a rectified-frame point into the left image; `None` behind the camera.
    #[inline]
    pub fn project(&self, p: &[f32; 4]) -> Option<(f64, f64)> {
        let m = &self.p2;
        let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let w = m[8] * x + m[9] * y + m[10] * z + m[11];
        if w <= 0.1 {
            return None;
        }
        Some((
            (m[0] * x + m[1] * y + m[2] * z + m[3]) / w,
            (m[4] * x + m[5] * y + m[6] * z + m[7]) / w,
        ))
    }

    /// Horizon row of the prior (level) road plane: rays with zero vertical component.
    pub fn horizon_v(&self) -> f64 {
        self.cy
    }
}

/// Candidate-point region, per cloud type.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Region {
    pub min_z_m: f32,
    pub max_z_m: f32,
    pub max_abs_x_m: f32,
}

/// All stage settings. Defaults are the documented, tuned-on-train values.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundConfig {
    pub slic: SlicConfig,
    pub stereo_ransac: RansacConfig,
    pub lidar_ransac: RansacConfig,
    pub gate: GateConfig,
    /// Stereo points used for the fit (stereo depth noise grows with z^2).
    pub stereo_region: Region,
    pub lidar_region: Region,
    /// Largest LIDAR cloud accepted per frame; larger clouds are strided down to this.
    pub max_lidar_points: usize,
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            slic: SlicConfig::default(),
            // Stereo threshold and region tuned on the 58 train-split stereo2015 frames against the
            // LIDAR fit (docs/evaluation.md).
            stereo_ransac: RansacConfig {
                inlier_threshold_m: 0.08,
                ..RansacConfig::default()
            },
            lidar_ransac: RansacConfig {
                inlier_threshold_m: 0.08,
                ..RansacConfig::default()
            },
            gate: GateConfig::default(),
            stereo_region: Region {
                min_z_m: 3.0,
                max_z_m: 30.0,
                max_abs_x_m: 12.0,
            },
            // Tuned on the train-split frames 000000/3/7/9 against planes/ (docs/evaluation.md): a
            // corridor 8 m either side keeps kerbs, pavements and banks out of the fit.
            lidar_region: Region {
                min_z_m: 3.0,
                max_z_m: 40.0,
                max_abs_x_m: 8.0,
            },
            max_lidar_points: 160_000,
        }
    }
}

/// Where a fallback plane came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FallbackSource {
    LastGood,
    Prior,
}

/// One frame's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundOutput {
    pub plane: [f32; 4],
    pub sigma: f32,
    pub inlier_fraction: f32,
    pub flags: u32,
    /// The fit that was attempted (also when rejected).
    pub fit: Option<PlaneFit>,
    pub reject: Option<GateReject>,
    pub fallback: Option<FallbackSource>,
    pub n_road_superpixels: u32,
    pub n_candidate_points: u32,
}

/// Per-frame inputs from the stereo side.
#[derive(Debug, Clone, Copy)]
pub struct StereoInput<'a> {
    /// Left image, `channels` interleaved (1 = grey, 3 = RGB).
    pub image: &'a [u8],
    pub channels: usize,
    /// Full-size disparity map of the left image (<= 0 invalid), or `None` (image-only classification).
    pub disparity: Option<&'a [f32]>,
}

/// The ground-plane estimator.
#[derive(Debug)]
pub struct GroundEstimator {
    cfg: GroundConfig,
    mlp: Mlp,
    width: usize,
    height: usize,
    slic: Slic,
    feats: FeatureExtractor,
    /// 3D point per downsampled pixel (`[3] = 1` valid).
    xyz: Vec<[f32; 4]>,
    road: Vec<bool>,
    candidates: Vec<[f32; 4]>,
    last_good: Option<PlaneFit>,
    /// Sigma used with the prior plane (paper: sigma_road, the MLE over KITTI; see docs/evaluation.md).
    prior_sigma: f32,
}

impl GroundEstimator {
    pub fn new(
        cfg: GroundConfig,
        mlp: Mlp,
        width: usize,
        height: usize,
    ) -> Result<Self, SetupError> {
        let slic = Slic::new(cfg.slic, width, height)?;
        let n_ds = slic.width() * slic.height();
        let feats = FeatureExtractor::new(slic.count());
        if cfg.max_lidar_points == 0 {
            return Err(SetupError::Config {
                field: "max_lidar_points",
                msg: "must be positive".to_owned(),
            });
        }
        Ok(Self {
            road: vec![false; slic.count()],
            slic,
            feats,
            xyz: vec![[0.0; 4]; n_ds],
            candidates: Vec::with_capacity(n_ds.max(cfg.max_lidar_points)),
            last_good: None,
            prior_sigma: 0.1,
            cfg,
            mlp,
            width,
            height,
        })
    }

    pub fn config(&self) -> &GroundConfig {
        &self.cfg
    }
    pub fn slic(&self) -> &Slic {
        &self.slic
    }
    pub fn features(&self) -> &FeatureExtractor {
        &self.feats
    }
    /// Road decision per superpixel of the last stereo/hybrid frame.
    pub fn road(&self) -> &[bool] {
        &self.road
    }
    pub fn last_good(&self) -> Option<&PlaneFit> {
        self.last_good.as_ref()
    }
    pub fn image_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Superpixels + features only (no classification); used by training and `classify`.
    pub fn compute_features(
        &mut self,
        input: &StereoInput<'_>,
        cam: &StereoCamera,
    ) -> Result<(), FrameError> {
        self.slic
            .segment(input.image, input.channels, input.disparity)?;
        let (w, h) = (self.slic.width(), self.slic.height());
        let ds = f64::from(self.cfg.slic.downsample);
        let disp = self.slic.disparity();
        for y in 0..h {
            let v = (y as f64 + 0.5) * ds - 0.5;
            for x in 0..w {
                let i = y * w + x;
                let d = disp[i];
                self.xyz[i] = if d > 0.0 {
                    let u = (x as f64 + 0.5) * ds - 0.5;
                    let p = cam.point(u, v, f64::from(d));
                    [p[0], p[1], p[2], 1.0]
                } else {
                    [0.0; 4]
                };
            }
        }
        self.feats
            .compute(&self.slic, &self.xyz, cam.horizon_v() as f32, true);
        Ok(())
    }

    fn classify(&mut self) -> u32 {
        let mut n = 0;
        for (r, (f, a)) in self
            .road
            .iter_mut()
            .zip(self.feats.features().iter().zip(self.feats.accumulators()))
        {
            *r = a.n > 0.0 && self.mlp.is_road(f);
            n += u32::from(*r);
        }
        n
    }

    /// Stereo mode: classify road superpixels, fit their stereo points.
    pub fn process_stereo(
        &mut self,
        frame_id: u64,
        input: &StereoInput<'_>,
        cam: &StereoCamera,
    ) -> Result<GroundOutput, FrameError> {
        self.compute_features(input, cam)?;
        let n_road = self.classify();
        self.candidates.clear();
        let r = self.cfg.stereo_region;
        for (p, &l) in self.xyz.iter().zip(self.slic.labels()) {
            if p[3] > 0.0 && self.road[l as usize] && in_region(p, &r) {
                self.candidates.push(*p);
            }
        }
        let cfg = self.cfg.stereo_ransac;
        Ok(self.fit_and_gate(frame_id, &cfg, n_road))
    }

    /// LIDAR mode: RANSAC on the LIDAR points (rectified camera frame).
    pub fn process_lidar(&mut self, frame_id: u64, lidar: &[[f32; 4]]) -> GroundOutput {
        self.road.iter_mut().for_each(|r| *r = false);
        self.candidates.clear();
        let r = self.cfg.lidar_region;
        let stride = lidar.len().div_ceil(self.cfg.max_lidar_points).max(1);
        for p in lidar.iter().step_by(stride) {
            if p[0].is_finite() && p[1].is_finite() && in_region(p, &r) {
                self.candidates.push(*p);
            }
        }
        let cfg = self.cfg.lidar_ransac;
        self.fit_and_gate(frame_id, &cfg, 0)
    }

    /// Hybrid mode: road superpixels from image + stereo, plane from the LIDAR points inside them.
    pub fn process_hybrid(
        &mut self,
        frame_id: u64,
        input: &StereoInput<'_>,
        cam: &StereoCamera,
        lidar: &[[f32; 4]],
    ) -> Result<GroundOutput, FrameError> {
        self.compute_features(input, cam)?;
        let n_road = self.classify();
        self.candidates.clear();
        let r = self.cfg.lidar_region;
        let (w, h) = (self.slic.width(), self.slic.height());
        let ds = f64::from(self.cfg.slic.downsample);
        let stride = lidar.len().div_ceil(self.cfg.max_lidar_points).max(1);
        for p in lidar.iter().step_by(stride) {
            if !(p[0].is_finite() && p[1].is_finite() && in_region(p, &r)) {
                continue;
            }
            let Some((u, v)) = cam.project(p) else {
                continue;
            };
            let (x, y) = ((u + 0.5) / ds, (v + 0.5) / ds);
            if !(x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64) {
                continue;
            }
            let l = self.slic.labels()[y as usize * w + x as usize];
            if self.road[l as usize] {
                self.candidates.push(*p);
            }
        }
        let cfg = self.cfg.lidar_ransac;
        Ok(self.fit_and_gate(frame_id, &cfg, n_road))
    }

    /// Fit a plane to `candidates` and apply the gate; fall back when rejected.
    fn fit_and_gate(&mut self, frame_id: u64, cfg: &RansacConfig, n_road: u32) -> GroundOutput {
        let n_cand = self.candidates.len() as u32;
        let gate = self.cfg.gate;
        let cfg = RansacConfig {
            min_hypothesis_height_m: gate.min_height_m,
            max_hypothesis_height_m: gate.max_height_m,
            ..*cfg
        };
        let fit = plane::ransac_plane(&self.candidates, &cfg, frame_id);
        let checked = fit.and_then(|f| plane::check_gate(&f, &gate).map(|()| f));
        match checked {
            Ok(f) => {
                self.last_good = Some(f);
                GroundOutput {
                    plane: f.plane,
                    sigma: f.sigma,
                    inlier_fraction: f.inlier_fraction,
                    flags: FLAG_VALID,
                    fit: Some(f),
                    reject: None,
                    fallback: None,
                    n_road_superpixels: n_road,
                    n_candidate_points: n_cand,
                }
            }
            Err(reject) => {
                let (plane, sigma, source) = match &self.last_good {
                    Some(g) => (g.plane, g.sigma, FallbackSource::LastGood),
                    None => (PRIOR_PLANE, self.prior_sigma, FallbackSource::Prior),
                };
                GroundOutput {
                    plane,
                    sigma,
                    inlier_fraction: 0.0,
                    flags: FLAG_FALLBACK,
                    fit: fit.ok(),
                    reject: Some(reject),
                    fallback: Some(source),
                    n_road_superpixels: n_road,
                    n_candidate_points: n_cand,
                }
            }
        }
    }
}

#[inline]
fn in_region(p: &[f32; 4], r: &Region) -> bool {
    p[2] >= r.min_z_m && p[2] <= r.max_z_m && p[0].abs() <= r.max_abs_x_m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::FEATURE_DIM;
    use crate::plane::SplitMix64;

    /// An MLP that calls every superpixel road (b2 large): isolates the fit and gate logic.
    fn all_road() -> Mlp {
        Mlp {
            mean: [0.0; FEATURE_DIM],
            inv_std: [1.0; FEATURE_DIM],
            w1: [[0.0; FEATURE_DIM]; FEATURE_DIM],
            b1: [0.0; FEATURE_DIM],
            w2: [0.0; FEATURE_DIM],
            b2: 10.0,
            threshold: 0.5,
        }
    }

    fn ground_cloud(n: usize, seed: u64) -> Vec<[f32; 4]> {
        let mut rng = SplitMix64::new(seed);
        (0..n)
            .map(|_| {
                let x = (rng.unit_f64() * 20.0 - 10.0) as f32;
                let z = (rng.unit_f64() * 35.0 + 4.0) as f32;
                [
                    x,
                    1.7 + 0.01 * z + (rng.unit_f64() as f32 - 0.5) * 0.04,
                    z,
                    0.5,
                ]
            })
            .collect()
    }

    /// A cloud with no ground: a building facade and a car roof height slab.
    fn no_ground_cloud(n: usize, seed: u64) -> Vec<[f32; 4]> {
        let mut rng = SplitMix64::new(seed);
        (0..n)
            .map(|i| {
                let x = (rng.unit_f64() * 20.0 - 10.0) as f32;
                let z = (rng.unit_f64() * 35.0 + 4.0) as f32;
                if i % 2 == 0 {
                    [
                        6.0 + (rng.unit_f64() as f32) * 0.05,
                        (rng.unit_f64() * 3.0 - 1.5) as f32,
                        z,
                        0.5,
                    ]
                } else {
                    [x, (rng.unit_f64() * 0.6 - 0.2) as f32, z, 0.5]
                }
            })
            .collect()
    }

    #[test]
    fn fallback_on_a_cloud_with_no_ground() {
        let mut est =
            GroundEstimator::new(GroundConfig::default(), all_road(), 1242, 375).expect("new");
        // No good plane yet: the prior, marked fallback.
        let out = est.process_lidar(0, &no_ground_cloud(20_000, 1));
        assert_eq!(out.flags, FLAG_FALLBACK);
        assert_eq!(out.fallback, Some(FallbackSource::Prior));
        assert_eq!(out.plane, PRIOR_PLANE);
        assert!(out.reject.is_some());
        // A good frame.
        let good = est.process_lidar(1, &ground_cloud(20_000, 2));
        assert_eq!(good.flags, FLAG_VALID, "{:?}", good.reject);
        assert!((good.plane[3] - 1.7).abs() < 0.02);
        // No ground again: the last good plane, marked fallback, never the bad fit.
        let out = est.process_lidar(2, &no_ground_cloud(20_000, 3));
        assert_eq!(out.flags, FLAG_FALLBACK);
        assert_eq!(out.fallback, Some(FallbackSource::LastGood));
        assert_eq!(out.plane, good.plane);
        // And an empty cloud.
        let out = est.process_lidar(3, &[]);
        assert_eq!(out.flags, FLAG_FALLBACK);
        assert_eq!(out.plane, good.plane);
    }

    #[test]
    fn stereo_mode_fits_a_synthetic_road_from_disparity() {
        let (p2, p3) = (
            prop3d_frames::KITTI_2011_09_26_P2,
            prop3d_frames::KITTI_2011_09_26_P3,
        );
        let cam = StereoCamera::from_projections(&p2, &p3).expect("cam");
        assert!((cam.baseline_m - 0.5327).abs() < 1e-3);
        let (w, h) = (1242usize, 375usize);
        // Level road 1.65 m below camera 2: rows below the horizon have d = b (v - cy) / 1.65.
        let disp: Vec<f32> = (0..w * h)
            .map(|i| {
                let v = (i / w) as f64;
                if v > cam.cy + 5.0 {
                    (cam.baseline_m * (v - cam.cy) / 1.65) as f32
                } else {
                    0.0
                }
            })
            .collect();
        let img: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
        let mut est = GroundEstimator::new(GroundConfig::default(), all_road(), w, h).expect("new");
        let input = StereoInput {
            image: &img,
            channels: 3,
            disparity: Some(&disp),
        };
        let out = est.process_stereo(5, &input, &cam).expect("frame");
        assert_eq!(out.flags, FLAG_VALID, "{:?}", out.reject);
        // The points are in the rectified reference frame, camera 2 sits t[1] lower.
        let expect = 1.65 - cam.t[1] as f32;
        assert!((out.plane[3] - expect).abs() < 0.02, "{:?}", out.plane);
        assert!(crate::plane::normal_angle_deg(&out.plane, &PRIOR_PLANE) < 0.2);
        assert!(out.n_road_superpixels > 0);
        // Hybrid with a LIDAR cloud on the same road plane.
        let lidar = ground_cloud(30_000, 4);
        let out = est.process_hybrid(6, &input, &cam, &lidar).expect("frame");
        assert_eq!(out.flags, FLAG_VALID, "{:?}", out.reject);
        assert!(out.n_candidate_points > 1000);
    }
}
