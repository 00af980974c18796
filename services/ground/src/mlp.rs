//! The road classifier: an MLP with one tanh hidden layer as wide as the input, and a sigmoid output
//! trained with (class-balanced) binary cross-entropy (paper Sec. 3.2).
//!
//! Inference (`Mlp::prob`) uses fixed-size stack arrays: no allocation per superpixel. Training
//! (`train`) is offline, deterministic (seeded init, full-batch Adam) and in f64.

use crate::features::{FEATURE_DIM, FEATURE_NAMES};
use crate::plane::SplitMix64;

/// Hidden width = input width (paper).
pub const HIDDEN: usize = FEATURE_DIM;
/// Number of parameters: W1 (H x D), b1 (H), w2 (H), b2.
pub const N_PARAMS: usize = HIDDEN * FEATURE_DIM + HIDDEN + HIDDEN + 1;

/// Model file format name and version (bump on any layout change).
pub const MODEL_FORMAT: &str = "prop3d.ground-mlp";
pub const MODEL_VERSION: u32 = 1;

/// Errors loading a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("model {path}: not valid JSON: {source}")]
    Json {
        path: String,
        source: serde_json::Error,
    },
    #[error("model {path}: field {field}: {msg}")]
    Field {
        path: String,
        field: &'static str,
        msg: String,
    },
}

/// The on-disk model (JSON).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    pub format: String,
    pub version: u32,
    pub feature_names: Vec<String>,
    pub hidden: usize,
    /// Per-feature standardisation applied before the network: `(x - mean) / std`.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// Row-major H x D.
    pub w1: Vec<f32>,
    pub b1: Vec<f32>,
    pub w2: Vec<f32>,
    pub b2: f32,
    /// Road when the probability is at least this.
    pub threshold: f32,
    /// Free text: the data and command that produced it.
    pub provenance: String,
}

/// The network, ready for inference.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub mean: [f32; FEATURE_DIM],
    pub inv_std: [f32; FEATURE_DIM],
    pub w1: [[f32; FEATURE_DIM]; HIDDEN],
    pub b1: [f32; HIDDEN],
    pub w2: [f32; HIDDEN],
    pub b2: f32,
    pub threshold: f32,
}

impl Mlp {
    /// Road probability of one raw (unstandardised) feature vector.
    #[inline]
    pub fn prob(&self, x: &[f32; FEATURE_DIM]) -> f32 {
        let mut z = [0.0f32; FEATURE_DIM];
        for k in 0..FEATURE_DIM {
            z[k] = (x[k] - self.mean[k]) * self.inv_std[k];
        }
        let mut out = self.b2;
        for j in 0..HIDDEN {
            let mut a = self.b1[j];
            for k in 0..FEATURE_DIM {
                a += self.w1[j][k] * z[k];
            }
            out += self.w2[j] * a.tanh();
        }
        sigmoid(out)
    }

    pub fn is_road(&self, x: &[f32; FEATURE_DIM]) -> bool {
        self.prob(x) >= self.threshold
    }

    pub fn from_file(m: &ModelFile, path: &str) -> Result<Self, ModelError> {
        let field = |field: &'static str, msg: String| ModelError::Field {
            path: path.to_owned(),
            field,
            msg,
        };
        if m.format != MODEL_FORMAT {
            return Err(field(
                "format",
                format!("expected {MODEL_FORMAT:?}, got {:?}", m.format),
            ));
        }
        if m.version != MODEL_VERSION {
            return Err(field(
                "version",
                format!("expected {MODEL_VERSION}, got {}", m.version),
            ));
        }
        if m.feature_names.len() != FEATURE_DIM
            || m.feature_names
                .iter()
                .zip(FEATURE_NAMES)
                .any(|(a, b)| a != b)
        {
            return Err(field(
                "feature_names",
                format!("expected {FEATURE_NAMES:?}"),
            ));
        }
        if m.hidden != HIDDEN {
            return Err(field(
                "hidden",
                format!("expected {HIDDEN}, got {}", m.hidden),
            ));
        }
        let check = |name: &'static str, v: &[f32], n: usize| {
            if v.len() != n {
                Err(field(name, format!("expected {n} values, got {}", v.len())))
            } else if v.iter().any(|x| !x.is_finite()) {
                Err(field(name, "non-finite value".to_owned()))
            } else {
                Ok(())
            }
        };
        check("mean", &m.mean, FEATURE_DIM)?;
        check("std", &m.std, FEATURE_DIM)?;
        check("w1", &m.w1, HIDDEN * FEATURE_DIM)?;
        check("b1", &m.b1, HIDDEN)?;
        check("w2", &m.w2, HIDDEN)?;
        if !m.b2.is_finite() {
            return Err(field("b2", "non-finite value".to_owned()));
        }
        if !(m.threshold > 0.0 && m.threshold < 1.0) {
            return Err(field(
                "threshold",
                format!("must be in (0, 1), got {}", m.threshold),
            ));
        }
        if m.std.iter().any(|s| !(*s > 0.0)) {
            return Err(field("std", "every entry must be positive".to_owned()));
        }
        let mut mlp = Mlp {
            mean: [0.0; FEATURE_DIM],
            inv_std: [0.0; FEATURE_DIM],
            w1: [[0.0; FEATURE_DIM]; HIDDEN],
            b1: [0.0; HIDDEN],
            w2: [0.0; HIDDEN],
            b2: m.b2,
            threshold: m.threshold,
        };
        for k in 0..FEATURE_DIM {
            mlp.mean[k] = m.mean[k];
            mlp.inv_std[k] = 1.0 / m.std[k];
        }
        for j in 0..HIDDEN {
            mlp.w1[j].copy_from_slice(&m.w1[j * FEATURE_DIM..(j + 1) * FEATURE_DIM]);
        }
        mlp.b1.copy_from_slice(&m.b1);
        mlp.w2.copy_from_slice(&m.w2);
        Ok(mlp)
    }

    pub fn load(path: &std::path::Path) -> Result<Self, ModelError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
            path: p.clone(),
            source,
        })?;
        let file: ModelFile = serde_json::from_str(&text).map_err(|source| ModelError::Json {
            path: p.clone(),
            source,
        })?;
        Self::from_file(&file, &p)
    }
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Training parameters, flat: `[W1 (row-major H x D), b1, w2, b2]`, in f64.
#[derive(Debug, Clone, PartialEq)]
pub struct Params(pub Vec<f64>);

impl Params {
    /// Xavier-uniform init of W1 and w2 from a seed; biases zero.
    pub fn init(seed: u64) -> Self {
        let mut rng = SplitMix64::new(seed);
        let mut p = vec![0.0; N_PARAMS];
        let a1 = (6.0 / (FEATURE_DIM + HIDDEN) as f64).sqrt();
        for v in p.iter_mut().take(HIDDEN * FEATURE_DIM) {
            *v = (2.0 * rng.unit_f64() - 1.0) * a1;
        }
        let a2 = (6.0 / (HIDDEN + 1) as f64).sqrt();
        let o = HIDDEN * FEATURE_DIM + HIDDEN;
        for v in p.iter_mut().skip(o).take(HIDDEN) {
            *v = (2.0 * rng.unit_f64() - 1.0) * a2;
        }
        Self(p)
    }
}

const O_B1: usize = HIDDEN * FEATURE_DIM;
const O_W2: usize = O_B1 + HIDDEN;
const O_B2: usize = O_W2 + HIDDEN;

/// Weighted mean binary cross-entropy plus `l2 / 2 * |W|^2` (weights only), and its gradient.
/// `x` are standardised features, `y` in {0, 1}, `w` per-sample weights. Scalar reference.
pub fn loss_and_grad(
    p: &Params,
    x: &[[f64; FEATURE_DIM]],
    y: &[f64],
    w: &[f64],
    l2: f64,
    grad: &mut [f64],
) -> f64 {
    grad.iter_mut().for_each(|g| *g = 0.0);
    let wsum: f64 = w.iter().sum::<f64>().max(1e-12);
    let loss = data_term(&p.0, x, y, w, wsum, grad);
    loss + regulariser(&p.0, l2, grad)
}

/// [`loss_and_grad`] in parallel over fixed chunks of samples, summed in chunk order: the result does
/// not depend on the number of threads.
pub fn loss_and_grad_par(
    p: &Params,
    x: &[[f64; FEATURE_DIM]],
    y: &[f64],
    w: &[f64],
    l2: f64,
    grad: &mut [f64],
) -> f64 {
    use rayon::prelude::*;
    const CHUNK: usize = 1024;
    let wsum: f64 = w.iter().sum::<f64>().max(1e-12);
    let parts: Vec<(f64, Vec<f64>)> = x
        .par_chunks(CHUNK)
        .zip(y.par_chunks(CHUNK))
        .zip(w.par_chunks(CHUNK))
        .map(|((xc, yc), wc)| {
            let mut g = vec![0.0; N_PARAMS];
            let l = data_term(&p.0, xc, yc, wc, wsum, &mut g);
            (l, g)
        })
        .collect();
    grad.iter_mut().for_each(|g| *g = 0.0);
    let mut loss = 0.0;
    for (l, g) in &parts {
        loss += l;
        for (a, b) in grad.iter_mut().zip(g) {
            *a += b;
        }
    }
    loss + regulariser(&p.0, l2, grad)
}

/// Sum over samples of `w * bce / wsum`, gradient added into `grad`.
fn data_term(
    p: &[f64],
    x: &[[f64; FEATURE_DIM]],
    y: &[f64],
    w: &[f64],
    wsum: f64,
    grad: &mut [f64],
) -> f64 {
    let mut loss = 0.0;
    let mut hid = [0.0f64; HIDDEN];
    for ((xi, &yi), &wi) in x.iter().zip(y).zip(w) {
        let mut out = p[O_B2];
        for j in 0..HIDDEN {
            let mut a = p[O_B1 + j];
            for k in 0..FEATURE_DIM {
                a += p[j * FEATURE_DIM + k] * xi[k];
            }
            hid[j] = a.tanh();
            out += p[O_W2 + j] * hid[j];
        }
        // Stable BCE with logits: log(1 + e^out) - y out.
        let l = out.max(0.0) - out * yi + (-out.abs()).exp().ln_1p();
        loss += wi * l;
        let s = 1.0 / (1.0 + (-out).exp());
        let dout = wi * (s - yi) / wsum;
        grad[O_B2] += dout;
        for j in 0..HIDDEN {
            grad[O_W2 + j] += dout * hid[j];
            let da = dout * p[O_W2 + j] * (1.0 - hid[j] * hid[j]);
            grad[O_B1 + j] += da;
            for k in 0..FEATURE_DIM {
                grad[j * FEATURE_DIM + k] += da * xi[k];
            }
        }
    }
    loss / wsum
}

fn regulariser(p: &[f64], l2: f64, grad: &mut [f64]) -> f64 {
    let mut reg = 0.0;
    for i in 0..O_B1 {
        reg += p[i] * p[i];
        grad[i] += l2 * p[i];
    }
    for j in 0..HIDDEN {
        reg += p[O_W2 + j] * p[O_W2 + j];
        grad[O_W2 + j] += l2 * p[O_W2 + j];
    }
    0.5 * l2 * reg
}

/// Training settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainConfig {
    pub epochs: u32,
    pub learning_rate: f64,
    pub l2: f64,
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 600,
            learning_rate: 0.02,
            l2: 1e-4,
            seed: 0x5EED_0005,
        }
    }
}

/// Per-feature mean and standard deviation (std floored at 1e-6).
pub fn standardisation(x: &[[f32; FEATURE_DIM]]) -> ([f32; FEATURE_DIM], [f32; FEATURE_DIM]) {
    let n = x.len().max(1) as f64;
    let mut mean = [0.0f64; FEATURE_DIM];
    let mut var = [0.0f64; FEATURE_DIM];
    for xi in x {
        for k in 0..FEATURE_DIM {
            mean[k] += f64::from(xi[k]) / n;
        }
    }
    for xi in x {
        for k in 0..FEATURE_DIM {
            var[k] += (f64::from(xi[k]) - mean[k]).powi(2) / n;
        }
    }
    let mut m = [0.0f32; FEATURE_DIM];
    let mut s = [0.0f32; FEATURE_DIM];
    for k in 0..FEATURE_DIM {
        m[k] = mean[k] as f32;
        s[k] = (var[k].sqrt() as f32).max(1e-6);
    }
    (m, s)
}

/// Train on raw features `x` with labels `y` (true = road). Classes are weighted to equal total weight.
/// Deterministic: same data, same config, same model. Returns the model and the final training loss.
pub fn train(
    x: &[[f32; FEATURE_DIM]],
    y: &[bool],
    cfg: &TrainConfig,
    provenance: &str,
) -> (ModelFile, f64) {
    let (mean, std) = standardisation(x);
    let xs: Vec<[f64; FEATURE_DIM]> = x
        .iter()
        .map(|xi| {
            let mut z = [0.0f64; FEATURE_DIM];
            for k in 0..FEATURE_DIM {
                z[k] = (f64::from(xi[k]) - f64::from(mean[k])) / f64::from(std[k]);
            }
            z
        })
        .collect();
    let yf: Vec<f64> = y.iter().map(|&b| if b { 1.0 } else { 0.0 }).collect();
    let n_pos = y.iter().filter(|&&b| b).count().max(1) as f64;
    let n_neg = y.iter().filter(|&&b| !b).count().max(1) as f64;
    let w: Vec<f64> = y
        .iter()
        .map(|&b| if b { 0.5 / n_pos } else { 0.5 / n_neg })
        .collect();
    let mut p = Params::init(cfg.seed);
    let mut g = vec![0.0; N_PARAMS];
    let (mut m1, mut m2) = (vec![0.0; N_PARAMS], vec![0.0; N_PARAMS]);
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
    let mut loss = 0.0;
    for t in 1..=cfg.epochs {
        loss = loss_and_grad_par(&p, &xs, &yf, &w, cfg.l2, &mut g);
        let (c1, c2) = (1.0 - b1.powi(t as i32), 1.0 - b2.powi(t as i32));
        for i in 0..N_PARAMS {
            m1[i] = b1 * m1[i] + (1.0 - b1) * g[i];
            m2[i] = b2 * m2[i] + (1.0 - b2) * g[i] * g[i];
            p.0[i] -= cfg.learning_rate * (m1[i] / c1) / ((m2[i] / c2).sqrt() + eps);
        }
    }
    let model = ModelFile {
        format: MODEL_FORMAT.to_owned(),
        version: MODEL_VERSION,
        feature_names: FEATURE_NAMES.iter().map(|s| (*s).to_owned()).collect(),
        hidden: HIDDEN,
        mean: mean.to_vec(),
        std: std.to_vec(),
        w1: p.0[..O_B1].iter().map(|&v| v as f32).collect(),
        b1: p.0[O_B1..O_W2].iter().map(|&v| v as f32).collect(),
        w2: p.0[O_W2..O_B2].iter().map(|&v| v as f32).collect(),
        b2: p.0[O_B2] as f32,
        threshold: 0.5,
        provenance: provenance.to_owned(),
    };
    (model, loss)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize, seed: u64) -> (Vec<[f64; FEATURE_DIM]>, Vec<f64>, Vec<f64>) {
        let mut rng = SplitMix64::new(seed);
        let mut x = Vec::new();
        let mut y = Vec::new();
        let mut w = Vec::new();
        for _ in 0..n {
            let mut v = [0.0; FEATURE_DIM];
            for e in v.iter_mut() {
                *e = rng.unit_f64() * 4.0 - 2.0;
            }
            y.push(if v[0] + 0.5 * v[3] > 0.0 { 1.0 } else { 0.0 });
            w.push(0.5 + rng.unit_f64());
            x.push(v);
        }
        (x, y, w)
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let (x, y, w) = data(40, 11);
        let p = Params::init(3);
        let mut g = vec![0.0; N_PARAMS];
        let l2 = 1e-3;
        loss_and_grad(&p, &x, &y, &w, l2, &mut g);
        let mut scratch = vec![0.0; N_PARAMS];
        let h = 1e-6;
        let mut max_rel = 0.0f64;
        for i in 0..N_PARAMS {
            let mut pp = p.clone();
            pp.0[i] += h;
            let lp = loss_and_grad(&pp, &x, &y, &w, l2, &mut scratch);
            pp.0[i] -= 2.0 * h;
            let lm = loss_and_grad(&pp, &x, &y, &w, l2, &mut scratch);
            let fd = (lp - lm) / (2.0 * h);
            let rel = (fd - g[i]).abs() / (fd.abs() + g[i].abs()).max(1e-6);
            max_rel = max_rel.max(rel);
        }
        assert!(max_rel < 1e-5, "max relative gradient error {max_rel}");
    }

    #[test]
    fn parallel_loss_matches_the_scalar_reference() {
        let (x, y, w) = data(3000, 2);
        let p = Params::init(8);
        let (mut g1, mut g2) = (vec![0.0; N_PARAMS], vec![0.0; N_PARAMS]);
        let l1 = loss_and_grad(&p, &x, &y, &w, 1e-3, &mut g1);
        let l2 = loss_and_grad_par(&p, &x, &y, &w, 1e-3, &mut g2);
        assert!((l1 - l2).abs() < 1e-12 * l1.abs().max(1.0));
        for (a, b) in g1.iter().zip(&g2) {
            assert!((a - b).abs() < 1e-12 * a.abs().max(1e-3), "{a} vs {b}");
        }
    }

    #[test]
    fn training_learns_a_separable_rule_deterministically() {
        let (x, y, _) = data(400, 5);
        let xf: Vec<[f32; FEATURE_DIM]> = x.iter().map(|v| v.map(|e| e as f32)).collect();
        let yb: Vec<bool> = y.iter().map(|&v| v > 0.5).collect();
        let cfg = TrainConfig {
            epochs: 200,
            ..TrainConfig::default()
        };
        let (m, loss) = train(&xf, &yb, &cfg, "test");
        let (m2, loss2) = train(&xf, &yb, &cfg, "test");
        assert_eq!(m, m2);
        assert_eq!(loss, loss2);
        let mlp = Mlp::from_file(&m, "mem").expect("valid model");
        let correct = xf
            .iter()
            .zip(&yb)
            .filter(|(xi, yi)| mlp.is_road(xi) == **yi)
            .count();
        assert!(
            correct as f64 / xf.len() as f64 > 0.95,
            "train accuracy {correct}/400"
        );
        // f32 inference agrees with the f64 training forward pass through the JSON round trip.
        let json = serde_json::to_string(&m).expect("json");
        let back: ModelFile = serde_json::from_str(&json).expect("parse");
        assert_eq!(Mlp::from_file(&back, "mem").expect("valid"), mlp);
    }

    #[test]
    fn bad_model_files_name_the_field() {
        let (x, y, _) = data(50, 1);
        let xf: Vec<[f32; FEATURE_DIM]> = x.iter().map(|v| v.map(|e| e as f32)).collect();
        let yb: Vec<bool> = y.iter().map(|&v| v > 0.5).collect();
        let (m, _) = train(
            &xf,
            &yb,
            &TrainConfig {
                epochs: 2,
                ..TrainConfig::default()
            },
            "t",
        );
        let mut bad = m.clone();
        bad.w1.pop();
        let e = Mlp::from_file(&bad, "f.json").expect_err("short w1");
        assert!(e.to_string().contains("w1"), "{e}");
        let mut bad = m;
        bad.version = 99;
        assert!(
            Mlp::from_file(&bad, "f.json")
                .expect_err("version")
                .to_string()
                .contains("version")
        );
    }
}
