//! Plane fitting: RANSAC hypotheses, a total-least-squares refinement, the plausibility gate, and the
//! error measures used by the evaluation (paper Sec. 3.2, "Ground Plane Estimation").
//!
//! A plane is `[a, b, c, d]` with `a x + b y + c z + d = 0` in the rectified camera frame (x right, y down,
//! z forward, metres), unit normal pointing up (`b < 0`), so `d` is the camera height above the plane.
//! This is the KITTI `planes/*.txt` convention.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// KITTI camera mounting height above the road (metres, KITTI setup page): the prior plane.
pub const NOMINAL_CAMERA_HEIGHT_M: f32 = 1.65;

/// The plane used when no fit has ever passed the gate: flat road, camera 1.65 m above it.
pub const PRIOR_PLANE: [f32; 4] = [0.0, -1.0, 0.0, NOMINAL_CAMERA_HEIGHT_M];

/// A deterministic, allocation-free random generator (SplitMix64) for RANSAC sampling.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n > 0`); the modulo bias is below 2^-32 for the sizes used here.
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() >> 11) % n as u64) as usize
    }

    /// Uniform in `[0, 1)`.
    pub fn unit_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RansacConfig {
    /// Number of 3-point hypotheses.
    pub iterations: u32,
    /// A point is an inlier when its distance to the plane is below this (metres).
    pub inlier_threshold_m: f32,
    /// Hypotheses are scored on at most this many points (evenly strided); the final inlier set and the
    /// least-squares refinement use all points.
    pub max_score_points: u32,
    /// Hypotheses whose normal is further than this from the vertical are skipped (walls, cars' sides).
    pub max_hypothesis_tilt_deg: f32,
    /// Hypotheses with a camera height outside this range are skipped (car roofs, kerbs far below).
    pub min_hypothesis_height_m: f32,
    pub max_hypothesis_height_m: f32,
    /// Random seed; each call mixes in the caller's frame id, so runs are reproducible.
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            iterations: 200,
            inlier_threshold_m: 0.10,
            max_score_points: 3000,
            max_hypothesis_tilt_deg: 20.0,
            min_hypothesis_height_m: 1.0,
            max_hypothesis_height_m: 2.5,
            seed: 0x3D0F_5EED,
        }
    }
}

/// Plausibility gate (paper: the road is a plane about 1.65 m below the camera, nearly level).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GateConfig {
    /// Accepted camera height above the plane (metres).
    pub min_height_m: f32,
    pub max_height_m: f32,
    /// Largest accepted |pitch| and |roll| of the plane normal relative to the camera (degrees).
    pub max_pitch_deg: f32,
    pub max_roll_deg: f32,
    /// Fewest inliers, and smallest inlier fraction of the candidate points.
    pub min_inliers: u32,
    pub min_inlier_fraction: f32,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            min_height_m: 1.30,
            max_height_m: 2.00,
            max_pitch_deg: 10.0,
            max_roll_deg: 10.0,
            min_inliers: 100,
            min_inlier_fraction: 0.25,
        }
    }
}

/// A fitted plane with its statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneFit {
    pub plane: [f32; 4],
    /// Standard deviation of the inliers' signed distances to the refined plane (metres): sigma_road.
    pub sigma: f32,
    pub n_points: u32,
    pub n_inliers: u32,
    pub inlier_fraction: f32,
}

/// Why a fit was rejected.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum GateReject {
    #[error("too few candidate points: {n} < 3")]
    TooFewPoints { n: u32 },
    #[error("no RANSAC hypothesis was near-level")]
    NoHypothesis,
    #[error("camera height {height_m:.2} m outside [{min:.2}, {max:.2}]")]
    Height { height_m: f32, min: f32, max: f32 },
    #[error("pitch {pitch_deg:.1} deg beyond +-{max:.1}")]
    Pitch { pitch_deg: f32, max: f32 },
    #[error("roll {roll_deg:.1} deg beyond +-{max:.1}")]
    Roll { roll_deg: f32, max: f32 },
    #[error(
        "{n_inliers} inliers ({fraction:.2} of points) below {min_inliers} / {min_fraction:.2}"
    )]
    Inliers {
        n_inliers: u32,
        fraction: f32,
        min_inliers: u32,
        min_fraction: f32,
    },
}

/// Pitch of the plane normal relative to the camera (degrees): positive when the road rises ahead.
pub fn pitch_deg(p: &[f32; 4]) -> f32 {
    p[2].atan2(-p[1]).to_degrees()
}

/// Roll of the plane normal relative to the camera (degrees).
pub fn roll_deg(p: &[f32; 4]) -> f32 {
    p[0].atan2(-p[1]).to_degrees()
}

/// Angle between two planes' normals (degrees), sign-insensitive.
pub fn normal_angle_deg(p: &[f32; 4], q: &[f32; 4]) -> f32 {
    let dot = f64::from(p[0]) * f64::from(q[0])
        + f64::from(p[1]) * f64::from(q[1])
        + f64::from(p[2]) * f64::from(q[2]);
    let np = (f64::from(p[0]).powi(2) + f64::from(p[1]).powi(2) + f64::from(p[2]).powi(2)).sqrt();
    let nq = (f64::from(q[0]).powi(2) + f64::from(q[1]).powi(2) + f64::from(q[2]).powi(2)).sqrt();
    (dot.abs() / (np * nq)).clamp(0.0, 1.0).acos().to_degrees() as f32
}

/// The plane's y (height coordinate, down) straight ahead at depth `z` (x = 0).
pub fn y_at(p: &[f32; 4], z: f32) -> f32 {
    -(p[3] + p[2] * z) / p[1]
}

/// Height error between two planes at `z` metres ahead of the camera (metres, absolute).
pub fn height_error_at(p: &[f32; 4], q: &[f32; 4], z: f32) -> f32 {
    (y_at(p, z) - y_at(q, z)).abs()
}

/// Normalise a plane to a unit normal pointing up (`b < 0`).
pub fn normalise(p: [f64; 4]) -> Option<[f32; 4]> {
    let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
    if !n.is_finite() || n < 1e-12 {
        return None;
    }
    let s = if p[1] > 0.0 { -1.0 / n } else { 1.0 / n };
    Some([
        (p[0] * s) as f32,
        (p[1] * s) as f32,
        (p[2] * s) as f32,
        (p[3] * s) as f32,
    ])
}

fn plane_from_3(a: &[f32; 4], b: &[f32; 4], c: &[f32; 4]) -> Option<[f32; 4]> {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let n = [
        f64::from(u[1] * v[2] - u[2] * v[1]),
        f64::from(u[2] * v[0] - u[0] * v[2]),
        f64::from(u[0] * v[1] - u[1] * v[0]),
    ];
    let d = -(n[0] * f64::from(a[0]) + n[1] * f64::from(a[1]) + n[2] * f64::from(a[2]));
    normalise([n[0], n[1], n[2], d])
}

#[inline]
fn dist(p: &[f32; 4], x: &[f32; 4]) -> f32 {
    p[0] * x[0] + p[1] * x[1] + p[2] * x[2] + p[3]
}

/// First and second moments of a point set, for total least squares.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Moments {
    pub n: f64,
    pub s: [f64; 3],
    /// xx, xy, xz, yy, yz, zz
    pub ss: [f64; 6],
}

impl Moments {
    #[inline]
    pub fn add(&mut self, x: f64, y: f64, z: f64) {
        self.n += 1.0;
        self.s[0] += x;
        self.s[1] += y;
        self.s[2] += z;
        self.ss[0] += x * x;
        self.ss[1] += x * y;
        self.ss[2] += x * z;
        self.ss[3] += y * y;
        self.ss[4] += y * z;
        self.ss[5] += z * z;
    }

    pub fn merge(&mut self, o: &Moments) {
        self.n += o.n;
        for k in 0..3 {
            self.s[k] += o.s[k];
        }
        for k in 0..6 {
            self.ss[k] += o.ss[k];
        }
    }

    pub fn mean(&self) -> [f64; 3] {
        if self.n <= 0.0 {
            return [0.0; 3];
        }
        [self.s[0] / self.n, self.s[1] / self.n, self.s[2] / self.n]
    }

    /// Population covariance.
    pub fn covariance(&self) -> Matrix3<f64> {
        let m = self.mean();
        if self.n <= 0.0 {
            return Matrix3::zeros();
        }
        let c = |k: usize, i: usize, j: usize| self.ss[k] / self.n - m[i] * m[j];
        let (xx, xy, xz, yy, yz, zz) = (
            c(0, 0, 0),
            c(1, 0, 1),
            c(2, 0, 2),
            c(3, 1, 1),
            c(4, 1, 2),
            c(5, 2, 2),
        );
        Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz)
    }

    /// Standard deviations of x, y, z.
    pub fn std(&self) -> [f64; 3] {
        let c = self.covariance();
        [
            c[(0, 0)].max(0.0).sqrt(),
            c[(1, 1)].max(0.0).sqrt(),
            c[(2, 2)].max(0.0).sqrt(),
        ]
    }

    /// Total-least-squares plane (normal = eigenvector of the smallest covariance eigenvalue), and the
    /// RMS orthogonal residual. `None` with fewer than 3 points or a degenerate set.
    pub fn plane(&self) -> Option<([f32; 4], f64)> {
        if self.n < 3.0 {
            return None;
        }
        let cov = self.covariance();
        if !cov.iter().all(|v| v.is_finite()) {
            return None;
        }
        let eig = SymmetricEigen::new(cov);
        let mut k = 0;
        for i in 1..3 {
            if eig.eigenvalues[i] < eig.eigenvalues[k] {
                k = i;
            }
        }
        let n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
        let m = self.mean();
        let d = -(n[0] * m[0] + n[1] * m[1] + n[2] * m[2]);
        let plane = normalise([n[0], n[1], n[2], d])?;
        Some((plane, eig.eigenvalues[k].max(0.0).sqrt()))
    }
}

/// RANSAC plane fit over `points` (`[x, y, z, _]`), refined by total least squares on the inliers.
/// Scalar, allocation-free. `Err` when no near-level hypothesis exists or there are too few points.
pub fn ransac_plane(
    points: &[[f32; 4]],
    cfg: &RansacConfig,
    seed: u64,
) -> Result<PlaneFit, GateReject> {
    let n = points.len();
    if n < 3 {
        return Err(GateReject::TooFewPoints { n: n as u32 });
    }
    let mut rng = SplitMix64::new(cfg.seed ^ seed.wrapping_mul(0xA24B_AED4_963E_E407));
    let stride = n.div_ceil(cfg.max_score_points.max(1) as usize).max(1);
    let min_up = cfg.max_hypothesis_tilt_deg.to_radians().cos();
    let thr = cfg.inlier_threshold_m;
    // MSAC: each hypothesis costs sum(min(e^2, t^2)) over the scoring points (lower is better); less
    // sensitive to the threshold than counting inliers, so the chosen plane varies less between seeds.
    let thr2 = thr * thr;
    let mut best: Option<([f32; 4], f32)> = None;
    for _ in 0..cfg.iterations {
        let (i, j, k) = (rng.below(n), rng.below(n), rng.below(n));
        if i == j || j == k || i == k {
            continue;
        }
        let Some(h) = plane_from_3(&points[i], &points[j], &points[k]) else {
            continue;
        };
        if -h[1] < min_up
            || h[3] < cfg.min_hypothesis_height_m
            || h[3] > cfg.max_hypothesis_height_m
        {
            continue;
        }
        let mut cost = 0.0f32;
        let mut idx = 0;
        while idx < n {
            let e = dist(&h, &points[idx]);
            cost += (e * e).min(thr2);
            idx += stride;
        }
        if best.is_none_or(|(_, c)| cost < c) {
            best = Some((h, cost));
        }
    }
    let (hyp, _) = best.ok_or(GateReject::NoHypothesis)?;
    // Two refinement rounds: inliers of the hypothesis, then inliers of the first refinement.
    let mut plane = hyp;
    let mut fit = None;
    for _ in 0..2 {
        let mut m = Moments::default();
        for p in points {
            if dist(&plane, p).abs() < thr {
                m.add(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            }
        }
        match m.plane() {
            Some((refined, _)) => {
                plane = refined;
                fit = Some(m.n as u32);
            }
            None => break,
        }
    }
    let Some(_) = fit else {
        return Err(GateReject::NoHypothesis);
    };
    // Final statistics against the refined plane.
    let (mut cnt, mut s, mut ss) = (0u32, 0.0f64, 0.0f64);
    for p in points {
        let e = dist(&plane, p);
        if e.abs() < thr {
            cnt += 1;
            s += f64::from(e);
            ss += f64::from(e) * f64::from(e);
        }
    }
    let sigma = if cnt > 1 {
        let mean = s / f64::from(cnt);
        (ss / f64::from(cnt) - mean * mean).max(0.0).sqrt() as f32
    } else {
        0.0
    };
    Ok(PlaneFit {
        plane,
        sigma,
        n_points: n as u32,
        n_inliers: cnt,
        inlier_fraction: cnt as f32 / n as f32,
    })
}

/// Apply the plausibility gate to a fit.
pub fn check_gate(fit: &PlaneFit, gate: &GateConfig) -> Result<(), GateReject> {
    let h = fit.plane[3];
    if !(h >= gate.min_height_m && h <= gate.max_height_m) {
        return Err(GateReject::Height {
            height_m: h,
            min: gate.min_height_m,
            max: gate.max_height_m,
        });
    }
    let pitch = pitch_deg(&fit.plane);
    if pitch.abs() > gate.max_pitch_deg || !pitch.is_finite() {
        return Err(GateReject::Pitch {
            pitch_deg: pitch,
            max: gate.max_pitch_deg,
        });
    }
    let roll = roll_deg(&fit.plane);
    if roll.abs() > gate.max_roll_deg || !roll.is_finite() {
        return Err(GateReject::Roll {
            roll_deg: roll,
            max: gate.max_roll_deg,
        });
    }
    if fit.n_inliers < gate.min_inliers || fit.inlier_fraction < gate.min_inlier_fraction {
        return Err(GateReject::Inliers {
            n_inliers: fit.n_inliers,
            fraction: fit.inlier_fraction,
            min_inliers: gate.min_inliers,
            min_fraction: gate.min_inlier_fraction,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn synthetic(
        plane: [f32; 4],
        n: usize,
        outlier_frac: f64,
        noise: f32,
        seed: u64,
    ) -> Vec<[f32; 4]> {
        let mut rng = SplitMix64::new(seed);
        let mut pts = Vec::with_capacity(n);
        for _ in 0..n {
            let x = (rng.unit_f64() * 20.0 - 10.0) as f32;
            let z = (rng.unit_f64() * 35.0 + 3.0) as f32;
            if rng.unit_f64() < outlier_frac {
                // Outliers: anywhere in a box above and below the road (cars, poles, noise).
                let y = (rng.unit_f64() * 4.0 - 2.0) as f32;
                pts.push([x, y, z, 1.0]);
            } else {
                let e = (rng.unit_f64() as f32 * 2.0 - 1.0) * noise;
                let y = -(plane[0] * x + plane[2] * z + plane[3]) / plane[1] + e;
                pts.push([x, y, z, 1.0]);
            }
        }
        pts
    }

    #[test]
    fn recovers_plane_with_40_percent_outliers() {
        let truth = normalise([0.02, -1.0, 0.035, 1.62]).expect("plane");
        let pts = synthetic(truth, 5000, 0.4, 0.03, 7);
        let fit = ransac_plane(&pts, &RansacConfig::default(), 1).expect("fit");
        assert!(
            normal_angle_deg(&fit.plane, &truth) < 0.3,
            "angle {}",
            normal_angle_deg(&fit.plane, &truth)
        );
        assert!(height_error_at(&fit.plane, &truth, 20.0) < 0.03);
        assert!((fit.plane[3] - truth[3]).abs() < 0.03);
        // Uniform noise in +-3 cm: the inliers' std is about 3/sqrt(3) cm.
        assert!(fit.sigma > 0.01 && fit.sigma < 0.03, "sigma {}", fit.sigma);
        // Outliers near the plane also count; about 60 % + a few.
        assert!(
            fit.inlier_fraction > 0.58 && fit.inlier_fraction < 0.7,
            "{}",
            fit.inlier_fraction
        );
        check_gate(&fit, &GateConfig::default()).expect("gate");
    }

    #[test]
    fn same_seed_same_fit() {
        let truth = normalise([0.0, -1.0, 0.0, 1.7]).expect("plane");
        let pts = synthetic(truth, 2000, 0.3, 0.05, 3);
        let a = ransac_plane(&pts, &RansacConfig::default(), 9).expect("fit");
        let b = ransac_plane(&pts, &RansacConfig::default(), 9).expect("fit");
        assert_eq!(a, b);
    }

    #[test]
    fn gate_rejects_implausible_planes() {
        let g = GateConfig::default();
        let mk = |p: [f64; 4]| PlaneFit {
            plane: normalise(p).expect("plane"),
            sigma: 0.05,
            n_points: 1000,
            n_inliers: 800,
            inlier_fraction: 0.8,
        };
        assert!(check_gate(&mk([0.0, -1.0, 0.0, 1.65]), &g).is_ok());
        assert!(matches!(
            check_gate(&mk([0.0, -1.0, 0.0, 0.4]), &g),
            Err(GateReject::Height { .. })
        ));
        assert!(matches!(
            check_gate(&mk([0.0, -1.0, 0.3, 1.65]), &g),
            Err(GateReject::Pitch { .. })
        ));
        assert!(matches!(
            check_gate(&mk([0.3, -1.0, 0.0, 1.65]), &g),
            Err(GateReject::Roll { .. })
        ));
        let few = PlaneFit {
            n_inliers: 10,
            inlier_fraction: 0.01,
            ..mk([0.0, -1.0, 0.0, 1.65])
        };
        assert!(matches!(
            check_gate(&few, &g),
            Err(GateReject::Inliers { .. })
        ));
    }

    #[test]
    fn metrics_on_hand_examples() {
        let a = [0.0, -1.0, 0.0, 1.65];
        // Tilted by atan(0.01): at 20 m the plane is 0.2 m lower/higher.
        let b = normalise([0.0, -1.0, 0.01, 1.65]).expect("plane");
        assert!((normal_angle_deg(&a, &b) - 0.01f32.atan().to_degrees()).abs() < 1e-3);
        assert!((height_error_at(&a, &b, 20.0) - 0.2).abs() < 1e-3);
        assert!((y_at(&a, 20.0) - 1.65).abs() < 1e-6);
        assert!(pitch_deg(&b) > 0.0 && roll_deg(&b).abs() < 1e-6);
    }

    proptest::proptest! {
        /// Any near-level plane in the gate's range is recovered from noise-free points with 30 %
        /// outliers, and the angle metric is symmetric and zero on itself.
        #[test]
        fn recovers_random_level_planes(
            a in -0.1f64..0.1, c in -0.1f64..0.1, d in 1.4f64..1.9, seed in 0u64..1000,
        ) {
            let truth = normalise([a, -1.0, c, d]).expect("plane");
            let pts = synthetic(truth, 1500, 0.3, 0.0, seed);
            let fit = ransac_plane(&pts, &RansacConfig::default(), seed).expect("fit");
            proptest::prop_assert!(normal_angle_deg(&fit.plane, &truth) < 0.05);
            proptest::prop_assert!(height_error_at(&fit.plane, &truth, 20.0) < 0.01);
            proptest::prop_assert!((normal_angle_deg(&fit.plane, &truth) - normal_angle_deg(&truth, &fit.plane)).abs() < 1e-4);
            proptest::prop_assert!(normal_angle_deg(&truth, &truth) < 0.02);
        }
    }

    #[test]
    fn too_few_points_is_an_error_not_a_panic() {
        assert!(matches!(
            ransac_plane(&[[0.0, 1.6, 5.0, 1.0]], &RansacConfig::default(), 0),
            Err(GateReject::TooFewPoints { n: 1 })
        ));
        let same = vec![[0.0, 1.6, 5.0, 1.0]; 50];
        assert!(ransac_plane(&same, &RansacConfig::default(), 0).is_err());
    }
}
