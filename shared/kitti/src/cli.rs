//! `prop3d eval`: the KITTI object evaluation (and, with `--proposals`, the paper's proposal recall) as a
//! command: a table on stdout, a JSON file and plots (SVG and PNG).

use crate::eval::detection::{Difficulty, Metric, N_SAMPLE_PTS, evaluate_detections};
use crate::eval::proposals::{
    ProposalFrame, evaluate_proposals, evaluate_proposals_agnostic, proposal_json, proposal_table,
};
use crate::eval::svg::{Plot, Series};
use crate::eval::{GroundTruth, detection_json, detection_table, load_frames};
use anyhow::Context as _;
use std::path::{Path, PathBuf};

/// Arguments of `prop3d eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct EvalArgs {
    /// Ground truth: a `label_2` folder, or `labels_carpedcyc_all_training.txt`.
    #[arg(long)]
    pub labels: PathBuf,
    /// Folder of KITTI-format result files (`ID.txt`, 16 columns with score).
    #[arg(long)]
    pub results: PathBuf,
    /// Frame-id list (one id per line, e.g. `ImageSets_3DOP/val.txt`); default: every ground-truth frame.
    #[arg(long)]
    pub ids: Option<PathBuf>,
    /// Write the metrics as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the plots into this folder (created if needed), each as SVG and PNG.
    #[arg(long)]
    pub plots: Option<PathBuf>,
    /// Evaluate the results as 3D object proposals (oracle recall, AR) instead of detections.
    #[arg(long)]
    pub proposals: bool,
    /// With --proposals: one ranked list of all proposals, whatever their class, recalls every class's
    /// objects (the paper's evaluation of the class-independent variant, "Ours-G").
    #[arg(long, requires = "proposals")]
    pub class_agnostic: bool,
    /// Read a missing result file as "no detections" (the devkit refuses it).
    #[arg(long)]
    pub allow_missing: bool,
}

/// The generic name of a command's arguments in this workspace (`cli::Args`).
pub type Args = EvalArgs;

/// What an evaluation produced.
#[derive(Debug, Clone)]
pub struct EvalOutput {
    /// The table printed on stdout.
    pub table: String,
    /// The JSON report.
    pub json: serde_json::Value,
    /// Plot files written.
    pub plots: Vec<PathBuf>,
}

/// Runs the evaluation and returns its outputs (writes the JSON and plots when asked, prints nothing).
pub fn evaluate(args: &EvalArgs) -> anyhow::Result<EvalOutput> {
    let gt = GroundTruth::open(&args.labels)
        .with_context(|| format!("reading ground truth {}", args.labels.display()))?;
    let (ids, frames) = load_frames(&gt, &args.results, args.ids.as_deref(), args.allow_missing)
        .context("loading ground truth and results")?;
    let (table, json, plots) = if args.proposals {
        let pf: Vec<ProposalFrame> = frames
            .into_iter()
            .map(|f| ProposalFrame {
                gt: f.gt,
                proposals: f.det,
            })
            .collect();
        let r = if args.class_agnostic {
            evaluate_proposals_agnostic(&pf)
        } else {
            evaluate_proposals(&pf)
        };
        let plots = match &args.plots {
            Some(dir) => write_plots(dir, proposal_plots(&r))?,
            None => Vec::new(),
        };
        let mut table = proposal_table(&r, ids.len());
        let mut json = proposal_json(&r);
        if args.class_agnostic {
            table.insert_str(
                0,
                "Class-agnostic: every proposal counts for every class.\n",
            );
        }
        if let Some(m) = json.as_object_mut() {
            m.insert("class_agnostic".into(), args.class_agnostic.into());
        }
        (table, json, plots)
    } else {
        let r = evaluate_detections(&frames);
        let plots = match &args.plots {
            Some(dir) => write_plots(dir, detection_plots(&r))?,
            None => Vec::new(),
        };
        (detection_table(&r, ids.len()), detection_json(&r), plots)
    };
    if let Some(p) = &args.json {
        let text = serde_json::to_string_pretty(&json).context("serialising the report")?;
        std::fs::write(p, text + "\n").with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(EvalOutput { table, json, plots })
}

/// `prop3d eval`: evaluates and prints the table on stdout.
pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let out = evaluate(args)?;
    print!("{}", out.table);
    if let Some(p) = &args.json {
        println!("JSON written to {}", p.display());
    }
    if !out.plots.is_empty()
        && let Some(d) = &args.plots
    {
        println!(
            "{} plots written to {} (SVG and PNG)",
            out.plots.len() / 2,
            d.display()
        );
    }
    Ok(())
}

fn write_plots(dir: &Path, plots: Vec<(String, Plot)>) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut out = Vec::new();
    for (name, p) in plots {
        let path = dir.join(format!("{name}.svg"));
        std::fs::write(&path, p.to_svg()).with_context(|| format!("writing {}", path.display()))?;
        out.push(path);
        // The same figure as PNG, for viewers without SVG.
        let png = dir.join(format!("{name}.png"));
        p.write_png(&png)?;
        out.push(png);
    }
    Ok(out)
}

fn detection_plots(r: &crate::eval::detection::DetectionReport) -> Vec<(String, Plot)> {
    let mut out = Vec::new();
    let recall_x = |i: usize| i as f64 / (N_SAMPLE_PTS - 1) as f64;
    for (class, metric, curves) in &r.curves {
        let name = class.object_type().name();
        let mk = |title: String, y_label: &str, series: Vec<Series>| Plot {
            title,
            x_label: "Recall".into(),
            y_label: y_label.into(),
            x_range: (0.0, 1.0),
            y_range: (0.0, 1.0),
            log_x: false,
            legend_bottom: false,
            series,
        };
        let series = Difficulty::ALL
            .iter()
            .zip(curves.iter())
            .map(|(d, c)| Series {
                name: format!("{} {:.2}", d.key(), c.ap_r40()),
                points: (0..N_SAMPLE_PTS)
                    .map(|i| (recall_x(i), c.precision[i]))
                    .collect(),
            })
            .collect();
        let key = metric_file_key(*metric);
        out.push((
            format!("{}_{key}", class.key()),
            mk(
                format!("{name} {} (AP R40 in legend)", metric.label()),
                "Precision",
                series,
            ),
        ));
        if *metric == Metric::Image && curves[0].aos.is_some() {
            let series = Difficulty::ALL
                .iter()
                .zip(curves.iter())
                .filter_map(|(d, c)| {
                    c.aos.map(|a| Series {
                        name: format!("{} {:.2}", d.key(), c.aos_r40().unwrap_or(0.0)),
                        points: (0..N_SAMPLE_PTS).map(|i| (recall_x(i), a[i])).collect(),
                    })
                })
                .collect();
            out.push((
                format!("{}_orientation", class.key()),
                mk(
                    format!("{name} AOS (R40 in legend)"),
                    "Orientation similarity",
                    series,
                ),
            ));
        }
    }
    out
}

fn metric_file_key(m: Metric) -> &'static str {
    match m {
        Metric::Image => "detection",
        Metric::Bev => "detection_ground",
        Metric::Box3d => "detection_3d",
        Metric::Box3d025 => "detection_3d025",
        Metric::Alp1m => "alp1m",
        Metric::Alp2m => "alp2m",
    }
}

fn proposal_plots(r: &[crate::eval::proposals::ClassRecall]) -> Vec<(String, Plot)> {
    use crate::eval::proposals::{DISTANCE_BIN_M, DISTANCE_CURVE_COUNT, IOU_CURVE_COUNT};
    let mut out = Vec::new();
    let max_n = r
        .iter()
        .flat_map(|c| c.counts.last().copied())
        .max()
        .unwrap_or(1) as f64;
    let vs_n =
        |title: String, pick: &dyn Fn(&crate::eval::proposals::ClassRecall) -> &Vec<f64>| Plot {
            title,
            x_label: "# candidates".into(),
            y_label: "Recall".into(),
            x_range: (1.0, max_n),
            y_range: (0.0, 1.0),
            log_x: true,
            legend_bottom: true,
            series: r
                .iter()
                .map(|c| Series {
                    name: c.class.object_type().name().into(),
                    points: c
                        .counts
                        .iter()
                        .map(|&n| n as f64)
                        .zip(pick(c).iter().copied())
                        .collect(),
                })
                .collect(),
        };
    for (d, diff) in Difficulty::ALL.iter().enumerate() {
        out.push((
            format!("recall2d_vs_candidates_{}", diff.key()),
            vs_n(
                format!(
                    "2D recall vs #candidates, {} (IoU 0.7 Car, 0.5 Ped/Cyc)",
                    diff.key()
                ),
                &|c| &c.recall2d[d],
            ),
        ));
    }
    out.push((
        "recall3d_vs_candidates_moderate".into(),
        vs_n(
            "3D recall vs #candidates, moderate (3D IoU 0.25)".into(),
            &|c| &c.recall3d[1],
        ),
    ));
    let ar_at = |c: &crate::eval::proposals::ClassRecall| {
        c.count_index(IOU_CURVE_COUNT)
            .map(|k| c.ar2d[k])
            .unwrap_or(0.0)
    };
    out.push((
        "recall_vs_iou_moderate".into(),
        Plot {
            title: format!(
                "2D recall vs IoU, {IOU_CURVE_COUNT} proposals, moderate (AR in legend)"
            ),
            x_label: "IoU overlap threshold".into(),
            y_label: "Recall".into(),
            x_range: (0.5, 1.0),
            y_range: (0.0, 1.0),
            log_x: false,
            legend_bottom: false,
            series: r
                .iter()
                .map(|c| Series {
                    name: format!("{} {:.2}", c.class.object_type().name(), ar_at(c)),
                    points: c
                        .ious
                        .iter()
                        .copied()
                        .zip(c.recall_vs_iou2d.iter().copied())
                        .collect(),
                })
                .collect(),
        },
    ));
    let n_bins = r.first().map(|c| c.distance_n_gt.len()).unwrap_or(1);
    out.push((
        "recall_vs_distance_moderate".into(),
        Plot {
            title: format!("2D recall vs distance, {DISTANCE_CURVE_COUNT} proposals, moderate"),
            x_label: "Distance from the camera (m), bin centres".into(),
            y_label: "Recall".into(),
            x_range: (0.0, DISTANCE_BIN_M * n_bins as f64),
            y_range: (0.0, 1.0),
            log_x: false,
            legend_bottom: false,
            series: r
                .iter()
                .map(|c| Series {
                    name: c.class.object_type().name().into(),
                    points: c
                        .recall_vs_distance2d
                        .iter()
                        .enumerate()
                        .map(|(i, &v)| ((i as f64 + 0.5) * DISTANCE_BIN_M, v))
                        .collect(),
                })
                .collect(),
        },
    ));
    out
}
