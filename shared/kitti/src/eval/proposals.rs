//! Proposal evaluation of the 3DOP paper (Sec. 5.1): oracle recall against the number of proposals (2D at
//! the KITTI IoU 0.7 Car / 0.5 Pedestrian and Cyclist, 3D at IoU 0.25), recall against IoU, average recall
//! (AR) over IoU 0.5..1, and recall against distance.
//!
//! A ground-truth object is recalled by the top `N` proposals when at least one of them, of the same class,
//! overlaps it with IoU `>=` the threshold. Class-agnostic ([`evaluate_proposals_agnostic`]; the paper's
//! evaluation of the class-independent "Ours-G"): one ranked list of every proposal, whatever its class,
//! recalls the objects of each class. Proposals are ranked by score, highest first (ties keep file
//! order). Ground truth is counted as in the detection evaluation: objects of the class that pass the
//! difficulty filter; neighbour classes, too-hard objects and DontCare are not counted.

use super::detection::{Class, Difficulty, gt_flag};
use crate::label::Object;
use prop3d_geometry::box2d_iou;
use rayon::prelude::*;

/// Proposal counts at which recall is reported in the JSON.
pub const REPORT_COUNTS: [usize; 4] = [100, 500, 1000, 2000];
/// Proposal count of the recall-vs-IoU curve (the paper's Fig. "Recall vs IoU for 500 proposals").
pub const IOU_CURVE_COUNT: usize = 500;
/// Proposal count of the recall-vs-distance curve (the paper uses 2000 on Moderate).
pub const DISTANCE_CURVE_COUNT: usize = 2000;
/// 3D IoU threshold of the 3D recall (the paper's 0.25).
pub const IOU_3D: f64 = 0.25;
/// Width of the distance bins, metres; the last bin is open-ended.
pub const DISTANCE_BIN_M: f64 = 10.0;
/// Number of distance bins (0-10, .., 50-60, 60+).
pub const N_DISTANCE_BINS: usize = 7;

/// One frame: ground truth (label rows) and proposals (label rows with scores).
#[derive(Debug, Clone, Default)]
pub struct ProposalFrame {
    /// Ground truth.
    pub gt: Vec<Object>,
    /// Proposals, any order (ranked by score here).
    pub proposals: Vec<Object>,
}

/// The candidate counts of the recall curves: a 1-2-5 grid up to `max`, `max` itself, and always
/// [`REPORT_COUNTS`].
pub fn candidate_grid(max: usize) -> Vec<usize> {
    let mut g: Vec<usize> = [
        1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000,
    ]
    .into_iter()
    .filter(|&n| n <= max.max(1))
    .chain(REPORT_COUNTS)
    .chain((max > 0).then_some(max))
    .collect();
    g.sort_unstable();
    g.dedup();
    g
}

/// The IoU grid of the recall-vs-IoU curve: 0.50, 0.55, .., 1.00.
pub fn iou_grid() -> Vec<f64> {
    (0..=10).map(|i| f64::from(50 + 5 * i) / 100.0).collect()
}

/// Best overlaps of one ground-truth object with the top-N proposals, at each N of a grid.
#[derive(Debug, Clone)]
struct GtBest {
    /// Best 2D IoU within the top `grid[k]` proposals.
    best2d: Vec<f64>,
    /// Best 3D IoU within the top `grid[k]` proposals.
    best3d: Vec<f64>,
    /// Distance from the camera in bird's-eye view, metres.
    distance: f64,
}

/// Recall results of one class.
#[derive(Debug, Clone)]
pub struct ClassRecall {
    /// The class.
    pub class: Class,
    /// Counted ground truth per difficulty.
    pub n_gt: [usize; 3],
    /// Candidate counts of the recall-vs-#candidates curves.
    pub counts: Vec<usize>,
    /// 2D recall (class IoU) at each count, per difficulty, fraction.
    pub recall2d: [Vec<f64>; 3],
    /// 3D recall (IoU 0.25) at each count, per difficulty, fraction.
    pub recall3d: [Vec<f64>; 3],
    /// 2D average recall over IoU 0.5..1 at each count, Moderate, fraction.
    pub ar2d: Vec<f64>,
    /// IoU grid of the recall-vs-IoU curves.
    pub ious: Vec<f64>,
    /// Moderate 2D recall at each IoU with [`IOU_CURVE_COUNT`] proposals.
    pub recall_vs_iou2d: Vec<f64>,
    /// Moderate 3D recall at each IoU with [`IOU_CURVE_COUNT`] proposals.
    pub recall_vs_iou3d: Vec<f64>,
    /// Moderate ground truth per distance bin.
    pub distance_n_gt: Vec<usize>,
    /// Moderate 2D recall per distance bin with [`DISTANCE_CURVE_COUNT`] proposals (NaN for an empty bin).
    pub recall_vs_distance2d: Vec<f64>,
}

impl ClassRecall {
    /// Index of a count in [`Self::counts`].
    pub fn count_index(&self, n: usize) -> Option<usize> {
        self.counts.iter().position(|&c| c == n)
    }
}

/// `2 * integral_{0.5}^{1} recall(o) do` from the best IoUs: exactly `2 * mean(max(0, best - 0.5))`.
pub fn average_recall(best: &[f64]) -> f64 {
    if best.is_empty() {
        return 0.0;
    }
    2.0 * best
        .iter()
        .map(|b| (b.min(1.0) - 0.5).max(0.0))
        .sum::<f64>()
        / best.len() as f64
}

/// Best overlaps of every ground-truth object of `class` counted at some difficulty, with the mask of the
/// difficulties that count it (bit `d` for `Difficulty::ALL[d]`).
fn frame_bests(
    f: &ProposalFrame,
    class: Class,
    grid: &[usize],
    agnostic: bool,
) -> Vec<(u8, GtBest)> {
    let mut props: Vec<&Object> = f
        .proposals
        .iter()
        .filter(|p| agnostic || p.kind == class.object_type())
        .collect();
    // Stable sort: ties keep file order.
    props.sort_by(|a, b| b.score.unwrap_or(0.0).total_cmp(&a.score.unwrap_or(0.0)));
    let max_n = grid.last().copied().unwrap_or(0).min(props.len());
    let props = &props[..max_n];
    let boxes: Vec<prop3d_geometry::Box3d> = props.iter().map(|p| p.box3d).collect();
    let mut iou3 = vec![0.0; boxes.len()];
    let mut out = Vec::new();
    for g in &f.gt {
        let mut mask = 0u8;
        for (d, diff) in Difficulty::ALL.iter().enumerate() {
            if gt_flag(g, class, *diff) == 0 {
                mask |= 1 << d;
            }
        }
        if mask == 0 {
            continue;
        }
        prop3d_geometry::box3d_iou_one_to_many(&g.box3d, &boxes, &mut iou3);
        let mut b2 = 0.0f64;
        let mut b3 = 0.0f64;
        let mut best2d = Vec::with_capacity(grid.len());
        let mut best3d = Vec::with_capacity(grid.len());
        let mut k = 0;
        for (rank, (p, &i3)) in props.iter().zip(&iou3).enumerate() {
            b2 = b2.max(box2d_iou(&p.bbox, &g.bbox));
            b3 = b3.max(i3);
            while k < grid.len() && grid[k] == rank + 1 {
                best2d.push(b2);
                best3d.push(b3);
                k += 1;
            }
        }
        // Counts beyond the number of proposals see all of them.
        while k < grid.len() {
            best2d.push(b2);
            best3d.push(b3);
            k += 1;
        }
        let gb = &g.box3d;
        let distance = (gb.location[0].powi(2) + gb.location[2].powi(2)).sqrt();
        out.push((
            mask,
            GtBest {
                best2d,
                best3d,
                distance,
            },
        ));
    }
    out
}

fn frac(hits: usize, n: usize) -> f64 {
    if n == 0 { 0.0 } else { hits as f64 / n as f64 }
}

/// Evaluates the proposals of every class: an object is recalled by proposals of its own class.
pub fn evaluate_proposals(frames: &[ProposalFrame]) -> Vec<ClassRecall> {
    evaluate(frames, false)
}

/// Evaluates proposals class-agnostically: the top `N` of all proposals of a frame, whatever class they
/// carry, recall the objects of every class (the paper's recall of the class-independent variant).
pub fn evaluate_proposals_agnostic(frames: &[ProposalFrame]) -> Vec<ClassRecall> {
    evaluate(frames, true)
}

fn evaluate(frames: &[ProposalFrame], agnostic: bool) -> Vec<ClassRecall> {
    let max_props = frames.iter().map(|f| f.proposals.len()).max().unwrap_or(0);
    let grid = candidate_grid(max_props);
    let ious = iou_grid();
    Class::ALL
        .iter()
        .map(|&class| {
            let all: Vec<(u8, GtBest)> = frames
                .par_iter()
                .flat_map_iter(|f| frame_bests(f, class, &grid, agnostic))
                .collect();
            let bests: [Vec<GtBest>; 3] = [0, 1, 2].map(|d| {
                all.iter()
                    .filter(|(m, _)| m & (1 << d) != 0)
                    .map(|(_, b)| b.clone())
                    .collect()
            });
            let thr2d = class.min_overlap();
            let n_gt = [bests[0].len(), bests[1].len(), bests[2].len()];
            let recall_at = |b: &[GtBest], k: usize, three_d: bool, thr: f64| {
                let hits = b
                    .iter()
                    .filter(|g| (if three_d { g.best3d[k] } else { g.best2d[k] }) >= thr)
                    .count();
                frac(hits, b.len())
            };
            let recall2d = [0, 1, 2].map(|d| {
                (0..grid.len())
                    .map(|k| recall_at(&bests[d], k, false, thr2d))
                    .collect()
            });
            let recall3d = [0, 1, 2].map(|d| {
                (0..grid.len())
                    .map(|k| recall_at(&bests[d], k, true, IOU_3D))
                    .collect()
            });
            let moderate = &bests[1];
            let ar2d = (0..grid.len())
                .map(|k| {
                    let v: Vec<f64> = moderate.iter().map(|g| g.best2d[k]).collect();
                    average_recall(&v)
                })
                .collect();
            let ki = grid.iter().position(|&n| n == IOU_CURVE_COUNT).unwrap_or(0);
            let recall_vs_iou2d = ious
                .iter()
                .map(|&t| recall_at(moderate, ki, false, t))
                .collect();
            let recall_vs_iou3d = ious
                .iter()
                .map(|&t| recall_at(moderate, ki, true, t))
                .collect();
            let kd = grid
                .iter()
                .position(|&n| n == DISTANCE_CURVE_COUNT)
                .unwrap_or(0);
            let mut distance_n_gt = vec![0usize; N_DISTANCE_BINS];
            let mut distance_hits = vec![0usize; N_DISTANCE_BINS];
            for g in moderate {
                let bin = ((g.distance / DISTANCE_BIN_M).floor().max(0.0) as usize)
                    .min(N_DISTANCE_BINS - 1);
                distance_n_gt[bin] += 1;
                if g.best2d[kd] >= thr2d {
                    distance_hits[bin] += 1;
                }
            }
            let recall_vs_distance2d = distance_n_gt
                .iter()
                .zip(&distance_hits)
                .map(|(&n, &h)| {
                    if n == 0 {
                        f64::NAN
                    } else {
                        h as f64 / n as f64
                    }
                })
                .collect();
            ClassRecall {
                class,
                n_gt,
                counts: grid.clone(),
                recall2d,
                recall3d,
                ar2d,
                ious: ious.clone(),
                recall_vs_iou2d,
                recall_vs_iou3d,
                distance_n_gt,
                recall_vs_distance2d,
            }
        })
        .collect()
}

/// The JSON of a proposal report: per class, `recall3d025_at_N`, `recall2d_at_N` and `ar_at_N` for N in
/// [`REPORT_COUNTS`] (Moderate, percent), plus the curves under `"curves"`.
pub fn proposal_json(r: &[ClassRecall]) -> serde_json::Value {
    use serde_json::{Map, Value, json};
    let pct = |v: &[f64]| -> Vec<Value> {
        v.iter()
            .map(|x| {
                if x.is_finite() {
                    json!(x * 100.0)
                } else {
                    Value::Null
                }
            })
            .collect()
    };
    let mut root = Map::new();
    for c in r {
        let mut m = Map::new();
        for n in REPORT_COUNTS {
            if let Some(k) = c.count_index(n) {
                m.insert(
                    format!("recall3d025_at_{n}"),
                    json!(c.recall3d[1][k] * 100.0),
                );
                m.insert(format!("recall2d_at_{n}"), json!(c.recall2d[1][k] * 100.0));
                m.insert(format!("ar_at_{n}"), json!(c.ar2d[k] * 100.0));
            }
        }
        m.insert(
            "n_gt".into(),
            json!({"easy": c.n_gt[0], "moderate": c.n_gt[1], "hard": c.n_gt[2]}),
        );
        let curves = json!({
            "counts": c.counts,
            "recall2d": {"easy": pct(&c.recall2d[0]), "moderate": pct(&c.recall2d[1]), "hard": pct(&c.recall2d[2])},
            "recall3d025": {"easy": pct(&c.recall3d[0]), "moderate": pct(&c.recall3d[1]), "hard": pct(&c.recall3d[2])},
            "ar2d_moderate": pct(&c.ar2d),
            "ious": c.ious,
            "recall_vs_iou2d_moderate_at_500": pct(&c.recall_vs_iou2d),
            "recall_vs_iou3d_moderate_at_500": pct(&c.recall_vs_iou3d),
            "distance_bin_m": DISTANCE_BIN_M,
            "distance_n_gt": c.distance_n_gt,
            "recall_vs_distance2d_moderate_at_2000": pct(&c.recall_vs_distance2d),
        });
        m.insert("curves".into(), curves);
        root.insert(c.class.key().into(), Value::Object(m));
    }
    Value::Object(root)
}

/// The printed table of a proposal report (Moderate, percent).
pub fn proposal_table(r: &[ClassRecall], n_frames: usize) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Proposal recall over {n_frames} frames, Moderate (percent; 2D IoU 0.7 Car / 0.5 Ped, Cyc; 3D IoU 0.25)"
    );
    let _ = writeln!(
        s,
        "{:<12} {:>6} {:<13}{:>9}{:>9}{:>9}{:>9}",
        "class", "n_gt", " measure", "N=100", "N=500", "N=1000", "N=2000"
    );
    for c in r {
        for (name, get) in [("recall2d", 0usize), ("recall3d@.25", 1), ("AR(0.5..1)", 2)] {
            let _ = write!(
                s,
                "{:<12} {:>6}",
                if get == 0 {
                    c.class.object_type().name()
                } else {
                    ""
                },
                if get == 0 {
                    c.n_gt[1].to_string()
                } else {
                    String::new()
                }
            );
            let _ = write!(s, " {name:<13}");
            for n in REPORT_COUNTS {
                let v = c.count_index(n).map(|k| match get {
                    0 => c.recall2d[1][k],
                    1 => c.recall3d[1][k],
                    _ => c.ar2d[k],
                });
                let _ = match v {
                    Some(v) => write!(s, " {:>8.2}", v * 100.0),
                    None => write!(s, " {:>8}", "-"),
                };
            }
            let _ = writeln!(s);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::label::ObjectType;
    use prop3d_geometry::{Box2d, Box3d};

    fn obj(kind: ObjectType, bbox: Box2d, loc: [f64; 3], score: Option<f64>) -> Object {
        Object {
            kind,
            truncated: 0.0,
            occluded: 0,
            alpha: 0.0,
            bbox,
            box3d: Box3d::new(loc, 1.5, 1.6, 4.0, 0.0),
            score,
        }
    }

    #[test]
    fn class_agnostic_recall_counts_every_proposal_for_every_class() {
        // A car and a pedestrian, each covered exactly by a proposal of the other class, and one
        // car proposal elsewhere.
        let car_box = Box2d::new(100.0, 100.0, 200.0, 200.0);
        let ped_box = Box2d::new(400.0, 100.0, 440.0, 200.0);
        let car = obj(ObjectType::Car, car_box, [0.0, 1.6, 20.0], None);
        let ped = obj(ObjectType::Pedestrian, ped_box, [8.0, 1.6, 20.0], None);
        let frames = vec![ProposalFrame {
            gt: vec![car, ped],
            proposals: vec![
                obj(ObjectType::Pedestrian, car_box, [0.0, 1.6, 20.0], Some(0.9)),
                obj(ObjectType::Car, ped_box, [8.0, 1.6, 20.0], Some(0.8)),
                obj(
                    ObjectType::Car,
                    Box2d::new(700.0, 100.0, 800.0, 200.0),
                    [16.0, 1.6, 20.0],
                    Some(0.7),
                ),
            ],
        }];
        let at = |c: &ClassRecall, n: usize| c.recall2d[1][c.count_index(n).expect("in grid")];
        let by_class = evaluate_proposals(&frames);
        assert_eq!(
            at(&by_class[0], 100),
            0.0,
            "a pedestrian proposal is no car"
        );
        assert_eq!(
            at(&by_class[1], 100),
            0.0,
            "a car proposal is no pedestrian"
        );
        let agnostic = evaluate_proposals_agnostic(&frames);
        // One list for both classes, ranked by score: the car is covered by the first proposal, the
        // pedestrian by the second.
        assert_eq!(at(&agnostic[0], 1), 1.0);
        assert_eq!(at(&agnostic[1], 1), 0.0);
        assert_eq!(at(&agnostic[1], 2), 1.0);
        assert_eq!(agnostic[0].n_gt, by_class[0].n_gt);
    }

    #[test]
    fn recall_curve_of_a_known_list() {
        let gt_box = Box2d::new(100.0, 100.0, 200.0, 200.0);
        let gt = obj(ObjectType::Car, gt_box, [0.0, 1.6, 20.0], None);
        // Ranked by score: #1 IoU 0 (elsewhere), #2 2D IoU 0.6 (x shifted by 25 px: 75/125), 3D far off,
        // #3 2D IoU 90/110 = 0.818 (shifted by 10 px) and 3D IoU 0.6 (shifted 1.0 m along the 4 m length).
        let s2 = 25.0;
        let s3 = 10.0;
        let props = vec![
            obj(
                ObjectType::Car,
                Box2d::new(300.0, 100.0, 400.0, 200.0),
                [10.0, 1.6, 20.0],
                Some(0.9),
            ),
            obj(
                ObjectType::Car,
                Box2d::new(100.0 + s2, 100.0, 200.0 + s2, 200.0),
                [5.0, 1.6, 20.0],
                Some(0.8),
            ),
            obj(
                ObjectType::Car,
                Box2d::new(100.0 + s3, 100.0, 200.0 + s3, 200.0),
                [1.0, 1.6, 20.0],
                Some(0.7),
            ),
            // A pedestrian proposal on top of the car does not count for Car.
            obj(ObjectType::Pedestrian, gt_box, [0.0, 1.6, 20.0], Some(1.0)),
        ];
        let frames = vec![ProposalFrame {
            gt: vec![gt],
            proposals: props,
        }];
        let r = evaluate_proposals(&frames);
        let car = &r[0];
        assert_eq!(car.n_gt, [1, 1, 1]);
        let at = |v: &Vec<f64>, n: usize| v[car.count_index(n).expect("in grid")];
        // Car needs IoU 0.7 in 2D: recalled from the third proposal on.
        assert_eq!(at(&car.recall2d[1], 1), 0.0);
        assert_eq!(at(&car.recall2d[1], 2), 0.0);
        assert_eq!(at(&car.recall2d[1], 4), 1.0);
        assert_eq!(at(&car.recall2d[1], 100), 1.0);
        // 3D at 0.25: the third proposal has BEV IoU 3/5 and full height overlap.
        assert_eq!(at(&car.recall3d[1], 2), 0.0);
        assert_eq!(at(&car.recall3d[1], 4), 1.0);
        // AR: best IoU 0 at N = 1, 0.6 at N = 2, 0.818 from N = 3: AR = 2 (best - 0.5)^+.
        assert_eq!(at(&car.ar2d, 1), 0.0);
        assert!((at(&car.ar2d, 2) - 0.2).abs() < 1e-12);
        assert!((at(&car.ar2d, 4) - 2.0 * (90.0 / 110.0 - 0.5)).abs() < 1e-12);
        // Recall vs IoU at 500 proposals: recalled up to IoU 0.8, not at 0.85.
        for (iou, rec) in car.ious.iter().zip(&car.recall_vs_iou2d) {
            assert_eq!(
                *rec,
                if *iou <= 0.8 + 1e-9 { 1.0 } else { 0.0 },
                "iou {iou}"
            );
        }
        // The object is 20 m away: bin 20-30 m.
        assert_eq!(car.distance_n_gt[2], 1);
        assert_eq!(car.recall_vs_distance2d[2], 1.0);
        assert!(car.recall_vs_distance2d[0].is_nan());
        // No pedestrian ground truth: recall 0 of 0.
        assert_eq!(r[1].n_gt, [0, 0, 0]);
        let j = proposal_json(&r);
        assert_eq!(j["car"]["recall2d_at_100"], serde_json::json!(100.0));
        assert!(
            (j["car"]["ar_at_500"].as_f64().unwrap_or(0.0) - 200.0 * (90.0 / 110.0 - 0.5)).abs()
                < 1e-9
        );
    }

    #[test]
    fn average_recall_is_the_integral() {
        // recall(o) for best IoUs {0.6, 0.9}: 1 on [0.5, 0.6], 0.5 on (0.6, 0.9], 0 after:
        // integral 0.1 + 0.15 = 0.25, AR = 2 * 0.25 = 0.5.
        assert!((average_recall(&[0.6, 0.9]) - 0.5).abs() < 1e-12);
        assert_eq!(average_recall(&[]), 0.0);
        assert!((average_recall(&[1.0]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn grid_contains_report_counts() {
        let g = candidate_grid(30);
        assert_eq!(g, vec![1, 2, 5, 10, 20, 30, 100, 500, 1000, 2000]);
    }
}
