//! Structured SVM for the energy weights (paper Sec. 3.3.2), solved by stochastic subgradient descent.
//!
//! `min_w 1/2 |w|^2 + C/N sum_i xi_i` s.t. `w . (phi(x_i, y) - phi(x_i, y_i)) >= Delta(y_i, y) - xi_i`
//! for all `y`, i.e. `xi_i = max(0, max_y [Delta(y) - E(y)] + E(y_i))` with `E = w . phi` (lower is
//! better). The loss-augmented inference `argmax_y [Delta(y) - E(y)]` is the problem's job
//! ([`Problem::oracle`]); for KITTI it is an exhaustive pass over every candidate of the frame with
//! `Delta = 1 - 3D IoU` (see [`crate::train`]). Each training pair `i` is one ground-truth object;
//! several pairs share a frame and one inference. Weights are per group (class-dependent: one vector per
//! class; class-independent: one for all).
//!
//! Update (per frame, for each group): the subgradient of the frame's share of the objective,
//! `g = w / (C N) + (1/N) mean_pairs dxi` (scaled by C) with `dxi = phi(y_i) - phi(y_hat)` for violated
//! pairs, applied with AdaGrad step sizes; the result is the average of the later iterates.

use crate::Error;
use crate::model::Weights;

/// One training pair after loss-augmented inference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    /// Weight group.
    pub group: usize,
    /// Potentials of the target `y_i`.
    pub phi_gt: [f32; 4],
    /// Potentials of the most violating `y_hat`.
    pub phi_hat: [f32; 4],
    /// `Delta(y_i, y_hat)`.
    pub loss_hat: f32,
}

/// A structured-prediction training set.
pub trait Problem {
    /// Number of examples (frames).
    fn examples(&self) -> usize;
    /// Loss-augmented inference on example `i` under the weights of every group; appends one pair per
    /// ground-truth object to `out`.
    fn oracle(&mut self, i: usize, w: &[Weights], out: &mut Vec<Pair>) -> Result<(), Error>;
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SsvmConfig {
    /// `C` of the objective.
    pub c: f32,
    pub epochs: usize,
    /// Initial step.
    pub eta0: f32,
    /// Seed of the example order.
    pub seed: u64,
}

impl Default for SsvmConfig {
    fn default() -> Self {
        Self {
            c: 10.0,
            epochs: 10,
            eta0: 0.5,
            seed: 1,
        }
    }
}

/// Per-epoch record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochStats {
    /// `1/2 |w|^2 + C * mean hinge`, hinge measured during the epoch (before each update).
    pub objective: f64,
    /// Mean structured hinge `xi` over the pairs.
    pub mean_hinge: f64,
    /// Fraction of pairs with a violated margin.
    pub violated: f64,
    pub pairs: usize,
}

#[inline]
fn dot(w: &Weights, p: &[f32; 4]) -> f32 {
    w[0] * p[0] + w[1] * p[1] + w[2] * p[2] + w[3] * p[3]
}

/// The structured hinge of a pair under `w`.
pub fn hinge(w: &Weights, p: &Pair) -> f32 {
    (p.loss_hat - dot(w, &p.phi_hat) + dot(w, &p.phi_gt)).max(0.0)
}

/// Trains the weights of every group from `w0`; returns the weights and the per-epoch statistics.
///
/// Steps are AdaGrad-scaled per coordinate (the potentials have different ranges: three fractions in
/// [0, 1] and the unbounded contrast ratio), and the returned weights are the average of the iterates of
/// the second half of the epochs (Polyak averaging), which removes the subgradient noise.
pub fn train<P: Problem>(
    problem: &mut P,
    w0: &[Weights],
    cfg: &SsvmConfig,
) -> Result<(Vec<Weights>, Vec<EpochStats>), Error> {
    let mut w = w0.to_vec();
    let n = problem.examples();
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = cfg.seed.max(1);
    let mut pairs = Vec::new();
    let mut history = Vec::with_capacity(cfg.epochs);
    let lambda = 1.0 / cfg.c;
    let mut g2 = vec![[1e-8f32; 4]; w.len()];
    let mut avg = vec![[0f64; 4]; w.len()];
    let mut n_avg = 0usize;
    let bar = prop3d_telemetry::progress::bar(cfg.epochs as u64, "epochs");
    for epoch in 0..cfg.epochs {
        bar.inc();
        // Fisher-Yates with xorshift.
        for i in (1..n).rev() {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            order.swap(i, (rng % (i as u64 + 1)) as usize);
        }
        let (mut sum_h, mut n_pairs, mut n_viol) = (0f64, 0usize, 0usize);
        for &i in &order {
            pairs.clear();
            problem.oracle(i, &w, &mut pairs)?;
            for (g, wg) in w.iter_mut().enumerate() {
                let mut grad = [0f32; 4];
                let mut m = 0usize;
                for p in pairs.iter().filter(|p| p.group == g) {
                    m += 1;
                    let h = hinge(wg, p);
                    sum_h += h as f64;
                    if h > 0.0 {
                        n_viol += 1;
                        for ((gk, a), b) in grad.iter_mut().zip(&p.phi_gt).zip(&p.phi_hat) {
                            *gk += a - b;
                        }
                    }
                }
                n_pairs += m;
                if m == 0 {
                    continue;
                }
                for k in 0..4 {
                    let gk =
                        lambda * wg[k] / n.max(1) as f32 + cfg.c * grad[k] / (m * n.max(1)) as f32;
                    g2[g][k] += gk * gk;
                    wg[k] -= cfg.eta0 * gk / g2[g][k].sqrt();
                }
            }
            if epoch >= cfg.epochs / 2 {
                for (a, wg) in avg.iter_mut().zip(&w) {
                    for k in 0..4 {
                        a[k] += wg[k] as f64;
                    }
                }
                n_avg += 1;
            }
        }
        let reg: f64 = w
            .iter()
            .map(|wg| wg.iter().map(|v| (*v as f64).powi(2)).sum::<f64>())
            .sum::<f64>()
            * 0.5;
        let mean_h = sum_h / n_pairs.max(1) as f64;
        history.push(EpochStats {
            objective: reg + cfg.c as f64 * mean_h,
            mean_hinge: mean_h,
            violated: n_viol as f64 / n_pairs.max(1) as f64,
            pairs: n_pairs,
        });
    }
    if n_avg > 0 {
        for (wg, a) in w.iter_mut().zip(&avg) {
            for k in 0..4 {
                wg[k] = (a[k] / n_avg as f64) as f32;
            }
        }
    }
    Ok((w, history))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A toy structured problem: each example has candidates with random potentials; the task loss of a
    /// candidate is 1 - its quality, and good candidates have potentials shifted along a hidden
    /// direction. Loss-augmented inference is exhaustive.
    struct Toy {
        /// Per example: (potentials, loss) of each candidate; candidate 0 is the target.
        ex: Vec<Vec<([f32; 4], f32)>>,
    }

    impl Toy {
        fn new(n: usize, m: usize, seed: u64) -> Self {
            let mut s = seed;
            let mut r = move || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 11) as f32 / (1u64 << 53) as f32
            };
            let hidden = [0.8f32, 0.5, -0.3, 0.2];
            let ex = (0..n)
                .map(|_| {
                    (0..m)
                        .map(|j| {
                            let q = if j == 0 { 1.0 } else { r() * 0.9 };
                            let phi = [0, 1, 2, 3].map(|k| r() * 0.6 + q * hidden[k]);
                            (phi, 1.0 - q)
                        })
                        .collect()
                })
                .collect();
            Self { ex }
        }

        /// Mean task loss of the minimum-energy candidate.
        fn task_loss(&self, w: &Weights) -> f32 {
            self.ex
                .iter()
                .map(|c| {
                    c.iter()
                        .min_by(|a, b| dot(w, &a.0).total_cmp(&dot(w, &b.0)))
                        .map(|b| b.1)
                        .unwrap_or(1.0)
                })
                .sum::<f32>()
                / self.ex.len() as f32
        }
    }

    impl Problem for Toy {
        fn examples(&self) -> usize {
            self.ex.len()
        }
        fn oracle(&mut self, i: usize, w: &[Weights], out: &mut Vec<Pair>) -> Result<(), Error> {
            let c = &self.ex[i];
            let best = c
                .iter()
                .max_by(|a, b| (a.1 - dot(&w[0], &a.0)).total_cmp(&(b.1 - dot(&w[0], &b.0))))
                .copied()
                .unwrap_or(c[0]);
            out.push(Pair {
                group: 0,
                phi_gt: c[0].0,
                phi_hat: best.0,
                loss_hat: best.1,
            });
            Ok(())
        }
    }

    #[test]
    fn training_loss_drops_on_a_toy_problem() {
        let mut toy = Toy::new(60, 200, 7);
        // Start from weights that rank the candidates backwards.
        let w0 = [[0.5f32, 0.5, -0.3, 0.2]];
        let before = toy.task_loss(&w0[0]);
        let cfg = SsvmConfig {
            c: 10.0,
            epochs: 15,
            eta0: 0.5,
            seed: 3,
        };
        let (w, hist) = train(&mut toy, &w0, &cfg).expect("train");
        let first = hist.first().expect("epochs").mean_hinge;
        let last = hist.last().expect("epochs").mean_hinge;
        assert!(last < 0.85 * first, "hinge {first} -> {last}");
        let after = toy.task_loss(&w[0]);
        assert!(after < before - 0.2, "task loss {before} -> {after}");
        // The learned direction lowers the energy of good candidates: negative along `hidden`.
        assert!(w[0][0] < 0.0 && w[0][1] < 0.0, "{w:?}");
    }
}
