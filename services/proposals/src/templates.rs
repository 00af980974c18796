//! 3D box size templates by the paper's clustering (Sec. 3.3.1): "we first compute a histogram for the
//! object sizes, and choose a cluster of boxes that have IoU overlaps with the mode of the histogram above
//! 0.6, then remove those boxes and iterate. The representative size templates are computed by averaging
//! the box sizes in each cluster."
//!
//! Sizes are `(h, w, l)`; the IoU between two sizes is that of two boxes with the same centre and
//! orientation. The histogram has cubic bins of `bin_m`; the mode is the centre of the fullest bin (ties:
//! the lowest bin index, for determinism).

use std::collections::HashMap;

use crate::model::Template;

/// Clustering parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClusterConfig {
    /// Histogram bin (m).
    pub bin_m: f32,
    /// IoU with the mode to join its cluster. Paper: 0.6.
    pub iou: f32,
    /// Templates to extract. Paper: 3 per class.
    pub count: usize,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        Self {
            bin_m: 0.1,
            iou: 0.6,
            count: 3,
        }
    }
}

/// IoU of two boxes of sizes `a`, `b` (`h, w, l`) sharing centre and orientation.
pub fn size_iou(a: [f32; 3], b: [f32; 3]) -> f32 {
    let inter: f32 = (0..3).map(|i| a[i].min(b[i])).product();
    let va: f32 = a.iter().product();
    let vb: f32 = b.iter().product();
    let u = va + vb - inter;
    if u > 0.0 { inter / u } else { 0.0 }
}

/// Clusters `sizes` (with their classes) into up to `cfg.count` templates, largest cluster first.
pub fn cluster_templates(
    sizes: &[[f32; 3]],
    classes: &[u32],
    cfg: &ClusterConfig,
) -> Vec<Template> {
    let mut alive: Vec<usize> = (0..sizes.len())
        .filter(|&i| sizes[i].iter().all(|v| v.is_finite() && *v > 0.0))
        .collect();
    let mut out = Vec::new();
    let bin = |v: f32| (v / cfg.bin_m).floor() as i32;
    while out.len() < cfg.count && !alive.is_empty() {
        let mut hist: HashMap<[i32; 3], usize> = HashMap::new();
        for &i in &alive {
            *hist.entry(sizes[i].map(bin)).or_default() += 1;
        }
        let Some((mode_bin, _)) = hist
            .iter()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
            .map(|(k, v)| (*k, *v))
        else {
            break;
        };
        let mode = mode_bin.map(|b| (b as f32 + 0.5) * cfg.bin_m);
        let (mut members, rest): (Vec<usize>, Vec<usize>) = alive
            .iter()
            .partition(|&&i| size_iou(sizes[i], mode) > cfg.iou);
        if members.is_empty() {
            // Only possible for sizes smaller than a bin: take the mode bin itself.
            members = alive
                .iter()
                .copied()
                .filter(|&i| sizes[i].map(bin) == mode_bin)
                .collect();
            alive.retain(|i| !members.contains(i));
        } else {
            alive = rest;
        }
        let n = members.len() as f32;
        let mut mean = [0f32; 3];
        let mut votes = [0usize; 3];
        for &i in &members {
            for k in 0..3 {
                mean[k] += sizes[i][k] / n;
            }
            if let Some(v) = votes.get_mut(classes.get(i).copied().unwrap_or(0) as usize) {
                *v += 1;
            }
        }
        let class = (0..3).max_by_key(|&c| (votes[c], 3 - c)).unwrap_or(0) as u32;
        out.push(Template {
            class,
            size: mean,
            cluster_size: members.len(),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_iou_hand_example() {
        // 1x1x2 vs 1x1x1: intersection 1, union 2.
        assert!((size_iou([1.0, 1.0, 2.0], [1.0, 1.0, 1.0]) - 0.5).abs() < 1e-6);
        assert!((size_iou([1.5, 1.6, 3.9], [1.5, 1.6, 3.9]) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn clustering_recovers_planted_size_modes() {
        // Three planted modes with different populations and +-4 cm uniform noise, plus outliers.
        let modes = [
            ([1.52f32, 1.63, 3.88], 600usize),
            ([1.75, 0.62, 0.85], 300),
            ([2.1, 1.9, 5.2], 120),
        ];
        let mut s = 12345u64;
        let mut r = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f32 / (1u64 << 53) as f32 - 0.5
        };
        let mut sizes = Vec::new();
        let mut classes = Vec::new();
        for (c, (m, n)) in modes.iter().enumerate() {
            for _ in 0..*n {
                sizes.push([m[0] + 0.08 * r(), m[1] + 0.08 * r(), m[2] + 0.08 * r()]);
                classes.push(c as u32);
            }
        }
        for _ in 0..30 {
            sizes.push([3.0 + r(), 2.5 + r(), 12.0 + 2.0 * r()]);
            classes.push(0);
        }
        let t = cluster_templates(&sizes, &classes, &ClusterConfig::default());
        assert_eq!(t.len(), 3);
        for (tpl, (m, n)) in t.iter().zip(modes.iter()) {
            for k in 0..3 {
                assert!((tpl.size[k] - m[k]).abs() < 0.03, "{tpl:?} vs {m:?}");
            }
            assert_eq!(tpl.cluster_size, *n, "{tpl:?}");
        }
        assert_eq!(t.iter().map(|t| t.class).collect::<Vec<_>>(), vec![0, 1, 2]);
    }
}
