//! Evaluation: the KITTI object-detection benchmark ([`detection`]), the paper's proposal recall
//! ([`proposals`]), loading of label/result folders, the JSON report and hand-written SVG plots.

pub mod detection;
pub mod proposals;
pub mod svg;

use crate::error::{KittiError, Result};
use crate::label::{Object, read_labels, read_labels_all, read_results};
use crate::lists::read_id_list;
use detection::{Class, DetectionReport, Difficulty, Frame, Metric};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Where the ground truth comes from: a `label_2` folder or a `labels_carpedcyc_all_training.txt` file.
#[derive(Debug, Clone)]
pub enum GroundTruth {
    /// A folder of `ID.txt` label files.
    Dir(PathBuf),
    /// One file of `ID <label>` lines (only Car/Pedestrian/Cyclist rows: no Van, Person_sitting or
    /// DontCare, so neighbour classes and DontCare regions cannot be ignored).
    AllFile(BTreeMap<String, Vec<Object>>),
}

impl GroundTruth {
    /// Opens a label folder, or reads an all-frames label file.
    pub fn open(path: &Path) -> Result<Self> {
        if path.is_dir() {
            Ok(Self::Dir(path.to_path_buf()))
        } else {
            Ok(Self::AllFile(read_labels_all(path)?))
        }
    }

    /// Every frame id available: the `*.txt` stems of the folder, or the ids of the file.
    pub fn ids(&self) -> Result<Vec<String>> {
        match self {
            Self::Dir(d) => txt_stems(d),
            Self::AllFile(m) => Ok(m.keys().cloned().collect()),
        }
    }

    /// The ground truth of one frame. A frame absent from an all-frames file has no objects; a missing
    /// file in a folder is an error.
    pub fn frame(&self, id: &str) -> Result<Vec<Object>> {
        match self {
            Self::Dir(d) => read_labels(&d.join(format!("{id}.txt"))),
            Self::AllFile(m) => Ok(m.get(id).cloned().unwrap_or_default()),
        }
    }
}

fn txt_stems(dir: &Path) -> Result<Vec<String>> {
    let rd = std::fs::read_dir(dir).map_err(crate::error::io_err(dir))?;
    let mut ids = Vec::new();
    for e in rd {
        let e = e.map_err(crate::error::io_err(dir))?;
        let p = e.path();
        if p.extension().is_some_and(|x| x == "txt")
            && let Some(s) = p.file_stem().and_then(|s| s.to_str())
        {
            ids.push(s.to_string());
        }
    }
    ids.sort();
    Ok(ids)
}

/// Loads ground truth and results for `ids` (all ground-truth ids when `None`). A missing result file is
/// an error (as in the devkit) unless `allow_missing`, which reads it as "no detections".
pub fn load_frames(
    gt: &GroundTruth,
    results: &Path,
    ids: Option<&Path>,
    allow_missing: bool,
) -> Result<(Vec<String>, Vec<Frame>)> {
    let list = match ids {
        Some(p) => read_id_list(p)?,
        None => gt.ids()?,
    };
    if list.is_empty() {
        return Err(KittiError::Invalid {
            path: ids.unwrap_or(results).to_path_buf(),
            line: 0,
            field: "ids".into(),
            reason: "no frames to evaluate".into(),
        });
    }
    let mut frames = Vec::with_capacity(list.len());
    let bar = prop3d_telemetry::progress::bar(list.len() as u64, "eval read");
    for id in &list {
        bar.inc();
        let g = gt.frame(id)?;
        let rp = results.join(format!("{id}.txt"));
        let det = if allow_missing && !rp.exists() {
            Vec::new()
        } else {
            read_results(&rp)?
        };
        frames.push(Frame { gt: g, det });
    }
    Ok((list, frames))
}

/// The JSON of a detection report: `{class: {metric: {"easy": x, "moderate": y, "hard": z}}}` in percent,
/// with the metric keys `ap2d_r11 ap2d_r40 aos_r11 aos_r40 apbev_r11 apbev_r40 ap3d_r11 ap3d_r40
/// ap3d025_r11 ap3d025_r40 alp1m_r11 alp1m_r40 alp2m_r11 alp2m_r40` (the paper's tables use 11 recall
/// points, the KITTI server 40). A metric the detections do not allow (e.g. no 3D boxes, or AOS with
/// `alpha = -10`) is `null`.
pub fn detection_json(r: &DetectionReport) -> serde_json::Value {
    use serde_json::{Map, Value, json};
    let triple = |v: Option<[f64; 3]>| match v {
        Some([e, m, h]) => json!({"easy": e, "moderate": m, "hard": h}),
        None => Value::Null,
    };
    let mut root = Map::new();
    for class in Class::ALL {
        let mut m = Map::new();
        let ap = |metric: Metric, r40: bool| {
            r.get(class, metric)
                .map(|c| [0, 1, 2].map(|i| if r40 { c[i].ap_r40() } else { c[i].ap_r11() }))
        };
        let aos = |r40: bool| {
            r.get(class, Metric::Image).and_then(|c| {
                let v = [0, 1, 2].map(|i| if r40 { c[i].aos_r40() } else { c[i].aos_r11() });
                match v {
                    [Some(a), Some(b), Some(c)] => Some([a, b, c]),
                    _ => None,
                }
            })
        };
        m.insert("ap2d_r11".into(), triple(ap(Metric::Image, false)));
        m.insert("ap2d_r40".into(), triple(ap(Metric::Image, true)));
        m.insert("aos_r11".into(), triple(aos(false)));
        m.insert("aos_r40".into(), triple(aos(true)));
        m.insert("apbev_r11".into(), triple(ap(Metric::Bev, false)));
        m.insert("apbev_r40".into(), triple(ap(Metric::Bev, true)));
        m.insert("ap3d_r11".into(), triple(ap(Metric::Box3d, false)));
        m.insert("ap3d_r40".into(), triple(ap(Metric::Box3d, true)));
        m.insert("ap3d025_r11".into(), triple(ap(Metric::Box3d025, false)));
        m.insert("ap3d025_r40".into(), triple(ap(Metric::Box3d025, true)));
        m.insert("alp1m_r11".into(), triple(ap(Metric::Alp1m, false)));
        m.insert("alp1m_r40".into(), triple(ap(Metric::Alp1m, true)));
        m.insert("alp2m_r11".into(), triple(ap(Metric::Alp2m, false)));
        m.insert("alp2m_r40".into(), triple(ap(Metric::Alp2m, true)));
        root.insert(class.key().into(), Value::Object(m));
    }
    Value::Object(root)
}

/// The printed table of a detection report: one block per class, one row per metric and interpolation,
/// columns Easy / Moderate / Hard, in percent.
pub fn detection_table(r: &DetectionReport, n_frames: usize) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "KITTI object evaluation over {n_frames} frames (percent; '-' = not evaluable)"
    );
    for class in Class::ALL {
        let n_gt = r
            .get(class, Metric::Image)
            .or_else(|| {
                r.curves
                    .iter()
                    .find(|(c, _, _)| *c == class)
                    .map(|(_, _, v)| v)
            })
            .map(|c| [c[0].n_gt, c[1].n_gt, c[2].n_gt]);
        let _ = write!(
            s,
            "\n{:<15} {:>9} {:>9} {:>9}",
            class.object_type().name(),
            "Easy",
            "Moderate",
            "Hard"
        );
        match n_gt {
            Some([e, m, h]) => {
                let _ = writeln!(s, "   (ground truth: {e} / {m} / {h})");
            }
            None => {
                let _ = writeln!(s, "   (no detections of this class: not evaluated)");
                continue;
            }
        }
        let row = |s: &mut String, name: &str, v: Option<[f64; 3]>| {
            let _ = match v {
                Some([a, b, c]) => writeln!(s, "  {name:<13} {a:>9.2} {b:>9.2} {c:>9.2}"),
                None => writeln!(s, "  {name:<13} {:>9} {:>9} {:>9}", "-", "-", "-"),
            };
        };
        for metric in Metric::ALL {
            let c = r.get(class, metric);
            // Every metric at both interpolations: R11 as in the paper's tables, R40 as the KITTI server.
            for r40 in [false, true] {
                let name = format!("{} {}", metric.label(), if r40 { "R40" } else { "R11" });
                let v =
                    c.map(|c| [0, 1, 2].map(|i| if r40 { c[i].ap_r40() } else { c[i].ap_r11() }));
                row(&mut s, &name, v);
                if metric == Metric::Image {
                    let a = c.and_then(|c| {
                        match [0, 1, 2].map(|i| if r40 { c[i].aos_r40() } else { c[i].aos_r11() }) {
                            [Some(a), Some(b), Some(c)] => Some([a, b, c]),
                            _ => None,
                        }
                    });
                    row(
                        &mut s,
                        &format!("AOS {}", if r40 { "R40" } else { "R11" }),
                        a,
                    );
                }
            }
        }
    }
    s
}

/// The difficulty levels, re-exported for callers that index report arrays.
pub const DIFFICULTIES: [Difficulty; 3] = Difficulty::ALL;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::label::ObjectType;
    use detection::evaluate_detections;
    use prop3d_geometry::{Box2d, Box3d};

    #[test]
    fn every_metric_is_reported_at_11_and_at_40_recall_points() {
        // One car detected once: the devkit sets a single precision sample, so AP_R11 = 100/11 and
        // AP_R40 = 0 for every metric, which tells the two interpolations apart.
        let car = |score| Object {
            kind: ObjectType::Car,
            truncated: 0.0,
            occluded: 0,
            alpha: 0.3,
            bbox: Box2d::new(100.0, 100.0, 160.0, 160.0),
            box3d: Box3d::new([0.0, 1.6, 20.0], 1.5, 1.6, 4.0, 0.2),
            score,
        };
        let frames = vec![Frame {
            gt: vec![car(None)],
            det: vec![car(Some(0.9))],
        }];
        let r = evaluate_detections(&frames);
        let j = detection_json(&r);
        for key in ["ap2d", "apbev", "ap3d", "ap3d025", "alp1m", "alp2m"] {
            let v = |interp: &str| j["car"][format!("{key}_{interp}")]["easy"].as_f64();
            let (r11, r40) = (v("r11").expect(key), v("r40").expect(key));
            assert!((r11 - 100.0 / 11.0).abs() < 1e-9, "{key}: R11 {r11}");
            assert_eq!(r40, 0.0, "{key}: R40");
        }
        let t = detection_table(&r, 1);
        for row in ["AP3D@0.25 R11", "ALP<1m R11", "ALP<2m R11", "ALP<2m R40"] {
            assert!(t.contains(row), "{row} in\n{t}");
        }
    }
}
