//! Per-superpixel features for road classification (paper Sec. 3.2).
//!
//! The layout ([`FEATURE_NAMES`], `FEATURE_DIM = 19`):
//!
//! | index | feature | unit |
//! |---|---|---|
//! | 0-2 | mean R, G, B | /255 |
//! | 3-5 | standard deviation of R, G, B | /255 |
//! | 6-7 | mean 2D position u/W, v/H (full-resolution pixel coordinates) | 0..1 |
//! | 8-10 | mean 3D position X, Y, Z of the pixels with valid depth | m, rect. camera |
//! | 11-13 | standard deviation of X, Y, Z | m |
//! | 14 | pitch of the superpixel's total-least-squares plane, normal relative to the camera's -y | rad |
//! | 15 | roll of that plane | rad |
//! | 16 | 1 if the mean 2D position lies above the horizon line, else 0 | - |
//! | 17 | fraction of the superpixel's pixels with valid depth | 0..1 |
//! | 18 | RMS orthogonal residual of the superpixel plane fit | m |
//!
//! Indices 0-16 are the paper's list (mean/std colour, 2D position, mean/std 3D position, pitch and roll,
//! horizon flag: 17 numbers; the paper counts 22 without giving the split). 17 and 18 are ours: they
//! tell the classifier how much to trust the depth features (no depth: 3D, pitch, roll, residual are 0).
//! Superpixels with fewer than [`MIN_DEPTH_POINTS`] depth pixels get zeros there too.

use rayon::prelude::*;

use crate::plane::Moments;
use crate::slic::Slic;

pub const FEATURE_DIM: usize = 19;

pub const FEATURE_NAMES: [&str; FEATURE_DIM] = [
    "mean_r",
    "mean_g",
    "mean_b",
    "std_r",
    "std_g",
    "std_b",
    "mean_u_norm",
    "mean_v_norm",
    "mean_x_m",
    "mean_y_m",
    "mean_z_m",
    "std_x_m",
    "std_y_m",
    "std_z_m",
    "plane_pitch_rad",
    "plane_roll_rad",
    "above_horizon",
    "depth_valid_fraction",
    "plane_rms_residual_m",
];

/// Fewest depth pixels for the 3D features of a superpixel.
pub const MIN_DEPTH_POINTS: f64 = 5.0;

const N_CHUNKS: usize = 8;

/// Running sums of one superpixel.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SpAcc {
    pub n: f64,
    pub c: [f64; 3],
    pub cc: [f64; 3],
    pub u: f64,
    pub v: f64,
    pub m: Moments,
}

impl SpAcc {
    /// Add one pixel: colour, full-resolution position, and its 3D point if it has depth.
    #[inline]
    pub fn add(&mut self, rgb: [u8; 3], u: f64, v: f64, xyz: Option<[f32; 3]>) {
        self.n += 1.0;
        for k in 0..3 {
            let c = f64::from(rgb[k]);
            self.c[k] += c;
            self.cc[k] += c * c;
        }
        self.u += u;
        self.v += v;
        if let Some(p) = xyz {
            self.m
                .add(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        }
    }

    pub fn merge(&mut self, o: &SpAcc) {
        self.n += o.n;
        for k in 0..3 {
            self.c[k] += o.c[k];
            self.cc[k] += o.cc[k];
        }
        self.u += o.u;
        self.v += o.v;
        self.m.merge(&o.m);
    }

    /// The feature vector; `width`, `height` are the full image size, `horizon_v` the horizon row.
    pub fn features(&self, width: f64, height: f64, horizon_v: f64) -> [f32; FEATURE_DIM] {
        let mut f = [0.0f32; FEATURE_DIM];
        if self.n <= 0.0 {
            return f;
        }
        let n = self.n;
        for k in 0..3 {
            let mean = self.c[k] / n;
            f[k] = (mean / 255.0) as f32;
            f[3 + k] = ((self.cc[k] / n - mean * mean).max(0.0).sqrt() / 255.0) as f32;
        }
        let (mu, mv) = (self.u / n, self.v / n);
        f[6] = (mu / width) as f32;
        f[7] = (mv / height) as f32;
        f[16] = if mv < horizon_v { 1.0 } else { 0.0 };
        f[17] = (self.m.n / n) as f32;
        if self.m.n >= MIN_DEPTH_POINTS {
            let mean = self.m.mean();
            let std = self.m.std();
            for k in 0..3 {
                f[8 + k] = mean[k] as f32;
                f[11 + k] = std[k] as f32;
            }
            if let Some((p, rms)) = self.m.plane() {
                f[14] = crate::plane::pitch_deg(&p).to_radians();
                f[15] = crate::plane::roll_deg(&p).to_radians();
                f[18] = rms as f32;
            }
        }
        f
    }
}

/// Computes the features of every superpixel of a [`Slic`] segmentation. Buffers allocated in `new`.
#[derive(Debug)]
pub struct FeatureExtractor {
    acc: Vec<SpAcc>,
    chunk_acc: Vec<Vec<SpAcc>>,
    features: Vec<[f32; FEATURE_DIM]>,
}

impl FeatureExtractor {
    pub fn new(n_superpixels: usize) -> Self {
        Self {
            acc: vec![SpAcc::default(); n_superpixels],
            chunk_acc: vec![vec![SpAcc::default(); n_superpixels]; N_CHUNKS],
            features: vec![[0.0; FEATURE_DIM]; n_superpixels],
        }
    }

    pub fn features(&self) -> &[[f32; FEATURE_DIM]] {
        &self.features
    }

    /// Pixel count of each superpixel (in downsampled pixels).
    pub fn accumulators(&self) -> &[SpAcc] {
        &self.acc
    }

    /// `xyz[i]` is the 3D point of downsampled pixel `i` with `xyz[i][3] > 0` when valid.
    pub fn compute(&mut self, slic: &Slic, xyz: &[[f32; 4]], horizon_v: f32, parallel: bool) {
        let (w, h) = (slic.width(), slic.height());
        let (fw, fh) = slic.full_size();
        let ds = f64::from(slic.config().downsample);
        let labels = slic.labels();
        let rgb = slic.rgb();
        let rows_per_chunk = h.div_ceil(N_CHUNKS);
        let work = |(k, acc): (usize, &mut Vec<SpAcc>)| {
            acc.iter_mut().for_each(|a| *a = SpAcc::default());
            let y0 = (k * rows_per_chunk).min(h);
            let y1 = ((k + 1) * rows_per_chunk).min(h);
            for y in y0..y1 {
                let v = (y as f64 + 0.5) * ds - 0.5;
                for x in 0..w {
                    let i = y * w + x;
                    let u = (x as f64 + 0.5) * ds - 0.5;
                    let p = xyz[i];
                    let pt = if p[3] > 0.0 {
                        Some([p[0], p[1], p[2]])
                    } else {
                        None
                    };
                    acc[labels[i] as usize].add(
                        [rgb[i * 3], rgb[i * 3 + 1], rgb[i * 3 + 2]],
                        u,
                        v,
                        pt,
                    );
                }
            }
        };
        if parallel {
            self.chunk_acc.par_iter_mut().enumerate().for_each(work);
        } else {
            self.chunk_acc.iter_mut().enumerate().for_each(work);
        }
        self.acc.iter_mut().for_each(|a| *a = SpAcc::default());
        for chunk in &self.chunk_acc {
            for (t, o) in self.acc.iter_mut().zip(chunk.iter()) {
                t.merge(o);
            }
        }
        let (fw, fh, hv) = (fw as f64, fh as f64, f64::from(horizon_v));
        let acc = &self.acc;
        if parallel {
            self.features
                .par_iter_mut()
                .zip(acc.par_iter())
                .for_each(|(f, a)| *f = a.features(fw, fh, hv));
        } else {
            self.features
                .iter_mut()
                .zip(acc.iter())
                .for_each(|(f, a)| *f = a.features(fw, fh, hv));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 9-pixel superpixel with known colours, positions, and 8 depth points on the tilted plane
    /// y = 1.6 + 0.1 z; every expected value is computed independently below.
    #[test]
    fn hand_built_superpixel_has_the_expected_features() {
        let mut a = SpAcc::default();
        let px = [
            ([10u8, 100, 0], 100.0, 300.0),
            ([30, 100, 0], 102.0, 300.0),
            ([10, 100, 0], 100.0, 302.0),
            ([30, 100, 200], 102.0, 302.0),
        ];
        let mut i = 0;
        for gx in 0..3 {
            for gz in 0..3 {
                let (c, u, v) = px[i % 4];
                let (x, z) = (gx as f32 - 1.0, 10.0 + gz as f32);
                // The ninth pixel has no depth.
                let pt = if i < 8 {
                    Some([x, 1.6 + 0.1 * z, z])
                } else {
                    None
                };
                a.add(c, u, v, pt);
                i += 1;
            }
        }
        // 9 pixels: colours 0,1,2,3,0,1,2,3,0 of `px`.
        let n = 9.0f64;
        let r = [10.0, 30.0, 10.0, 30.0, 10.0, 30.0, 10.0, 30.0, 10.0];
        let b = [0.0, 0.0, 0.0, 200.0, 0.0, 0.0, 0.0, 200.0, 0.0];
        let mean = |v: &[f64]| v.iter().sum::<f64>() / n;
        let std = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / n - mean(v).powi(2)).sqrt();
        let f = a.features(1242.0, 375.0, 180.0);
        let close = |x: f32, y: f64, tol: f64| (f64::from(x) - y).abs() < tol;
        assert!(close(f[0], mean(&r) / 255.0, 1e-6));
        assert!(close(f[1], 100.0 / 255.0, 1e-6));
        assert!(close(f[2], mean(&b) / 255.0, 1e-6));
        assert!(close(f[3], std(&r) / 255.0, 1e-6));
        assert!(close(f[4], 0.0, 1e-6));
        assert!(close(f[5], std(&b) / 255.0, 1e-6));
        let us = [
            100.0, 102.0, 100.0, 102.0, 100.0, 102.0, 100.0, 102.0, 100.0,
        ];
        let vs = [
            300.0, 300.0, 302.0, 302.0, 300.0, 300.0, 302.0, 302.0, 300.0,
        ];
        assert!(close(f[6], mean(&us) / 1242.0, 1e-6));
        assert!(close(f[7], mean(&vs) / 375.0, 1e-6));
        // 8 depth points: x = -1 (3), 0 (3), 1 (2); z = 10, 11, 12, 10, 11, 12, 10, 11.
        let xs = [-1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 1.0];
        let zs = [10.0, 11.0, 12.0, 10.0, 11.0, 12.0, 10.0, 11.0];
        let m8 = |v: &[f64]| v.iter().sum::<f64>() / 8.0;
        let s8 = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / 8.0 - m8(v).powi(2)).sqrt();
        let ys: Vec<f64> = zs.iter().map(|z| 1.6 + 0.1 * z).collect();
        assert!(close(f[8], m8(&xs), 1e-5));
        assert!(close(f[9], m8(&ys), 1e-5));
        assert!(close(f[10], m8(&zs), 1e-5));
        assert!(close(f[11], s8(&xs), 1e-5));
        assert!(close(f[12], s8(&ys), 1e-5));
        assert!(close(f[13], s8(&zs), 1e-5));
        // Plane y = 1.6 + 0.1 z: normal (0, -1, 0.1) up to scale, so pitch = atan(0.1), roll = 0.
        assert!(close(f[14], 0.1f64.atan(), 1e-4), "pitch {}", f[14]);
        assert!(close(f[15], 0.0, 1e-4), "roll {}", f[15]);
        // Mean v = 300.9 is below the horizon row 180.
        assert_eq!(f[16], 0.0);
        assert!(close(f[17], 8.0 / 9.0, 1e-6));
        assert!(close(f[18], 0.0, 1e-4), "residual {}", f[18]);
        // Above the horizon when the horizon is lower in the image than the superpixel.
        assert_eq!(a.features(1242.0, 375.0, 350.0)[16], 1.0);
    }

    #[test]
    fn superpixel_without_depth_has_zero_depth_features() {
        let mut a = SpAcc::default();
        for k in 0..10 {
            a.add([k as u8; 3], 5.0, 6.0, None);
        }
        let f = a.features(100.0, 100.0, 50.0);
        assert!(f[8..16].iter().all(|&v| v == 0.0));
        assert_eq!(f[17], 0.0);
        assert_eq!(f[18], 0.0);
    }
}
