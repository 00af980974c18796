//! Offline commands: `prop3d ground` (one frame -> KITTI plane file), `prop3d train ground` (the road
//! MLP) and the ground-plane evaluation (`eval`, used for docs/evaluation.md).
//!
//! They work on depth frames as the depth stage publishes them ([`DepthFrames`]), which `prop3d-pipeline`
//! makes with the depth stage's processor (the supervisor's `prop3d` wires the two), and they run the
//! daemon's own [`Processor`]: a plane here is the plane the running pipeline computes.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use crate::daemon::{GroundSection, Processor};
use crate::data::{self, DepthFrames};
use crate::estimator::{GroundConfig, GroundEstimator, Mode};
use crate::features::FEATURE_DIM;
use crate::mlp::{self, Mlp, TrainConfig};

/// The road model's file name under `deploy/models/`.
pub const MODEL_FILE: &str = "ground-mlp-v1.json";
/// Where `prop3d train ground` writes by default (relative to the working directory).
pub const DEFAULT_MODEL: &str = "deploy/models/ground-mlp-v1.json";

/// `prop3d ground`: estimate the ground plane of one KITTI frame.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The frame as DIR/ID, DIR in the KITTI object layout (image_2, image_3, velodyne, calib), e.g.
    /// `../shared/data/kitti/object/training/000107`.
    #[arg(long)]
    pub frame: PathBuf,
    /// Which cloud classifies and which is fitted.
    #[arg(long, value_enum, default_value = "stereo")]
    pub mode: Mode,
    /// Output plane file (KITTI `planes` format: `a b c d`).
    #[arg(long)]
    pub out: PathBuf,
    /// Road-classifier model (default: `[ground] model`, else `deploy/models/ground-mlp-v1.json`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Pipeline TOML (`deploy/config/*.toml`): its `[depth]` and `[ground]` sections configure the two
    /// stages as in `prop3d run` (unknown keys are errors); absent: the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Use this disparity map (KITTI uint16 PNG, value/256) instead of the depth stage's SGM on
    /// image_2/image_3.
    #[arg(long)]
    pub disparity: Option<PathBuf>,
}

/// Load the road model given on the command line, or the shipped one.
pub fn load_model(path: Option<&Path>) -> Result<Mlp> {
    let path = match path {
        Some(p) => p.to_path_buf(),
        None => prop3d_config::find_model(MODEL_FILE).with_context(|| {
            format!(
                "no model given and {}/{MODEL_FILE} found neither above the current directory nor above the source tree",
                prop3d_config::models::MODEL_DIR
            )
        })?,
    };
    Ok(Mlp::load(&path)?)
}

/// Write a plane in the KITTI `planes/*.txt` format.
pub fn write_plane(path: &Path, p: &[f32; 4]) -> Result<()> {
    let text = format!(
        "# Matrix\nWIDTH 4\nHEIGHT 1\n{:e} {:e} {:e} {:e} \n",
        p[0], p[1], p[2], p[3]
    );
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// `prop3d ground --frame DIR/ID [--mode ..] --out plane.txt`: the daemon's [`Processor`] (configured by
/// `section`, the `[ground]` of `args.config`) on the frame's depth frame.
pub fn run(args: &Args, section: &GroundSection, depth: &mut dyn DepthFrames) -> Result<()> {
    let (dir, id) = prop3d_kitti::split_frame_arg(&args.frame)?;
    let mut section = section.clone();
    if args.model.is_some() {
        section.model.clone_from(&args.model);
    }
    let mut proc_ = Processor::new(&section, args.mode)?;
    let frame = depth.depth_frame(&dir, &id, args.mode, args.disparity.as_deref())?;
    let out = proc_
        .estimate(frame.header, frame.payload)
        .with_context(|| format!("frame {id}: ground plane"))?;
    write_plane(&args.out, &out.plane)?;
    let status = if out.flags & crate::FLAG_VALID != 0 {
        "valid".to_owned()
    } else {
        format!("FALLBACK ({:?})", out.fallback)
    };
    println!(
        "{id}: mode {:?}: plane {:.6} {:.6} {:.6} {:.4}  sigma {:.3} m  inliers {:.2}  {status}{}  road superpixels {}  points {}",
        args.mode,
        out.plane[0],
        out.plane[1],
        out.plane[2],
        out.plane[3],
        out.sigma,
        out.inlier_fraction,
        out.reject.map(|r| format!(": {r}")).unwrap_or_default(),
        out.n_road_superpixels,
        out.n_candidate_points,
    );
    Ok(())
}

/// `prop3d train ground`: train the road-superpixel MLP.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// KITTI root (`shared/data/kitti`); found by walking up from the current directory when omitted.
    #[arg(long)]
    pub kitti: Option<PathBuf>,
    /// Output model file.
    #[arg(long, default_value = DEFAULT_MODEL)]
    pub out: PathBuf,
    /// Also write a model card (markdown) here.
    #[arg(long)]
    pub card: Option<PathBuf>,
    #[arg(long, default_value_t = TrainConfig::default().epochs)]
    pub epochs: u32,
    #[arg(long, default_value_t = TrainConfig::default().seed)]
    pub seed: u64,
    /// Use at most this many object frames per split (smoke tests); all when omitted.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Pipeline TOML: `[depth]` makes the depth, `[ground.stage]` (its SLIC settings) the superpixels;
    /// absent: the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Labelled superpixels of a set of frames.
#[derive(Default)]
pub struct Samples {
    pub x: Vec<[f32; FEATURE_DIM]>,
    pub y: Vec<bool>,
    pub frames: Vec<String>,
}

impl std::fmt::Debug for Samples {
    /// Counts only: the feature vectors are tens of thousands of rows.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Samples")
            .field("superpixels", &self.y.len())
            .field("road", &self.positives())
            .field("frames", &self.frames.len())
            .finish()
    }
}

impl Samples {
    fn push_frame(&mut self, name: &str, est: &GroundEstimator, labels: &[Option<bool>]) {
        for ((f, a), l) in est
            .features()
            .features()
            .iter()
            .zip(est.features().accumulators())
            .zip(labels)
        {
            if let (Some(l), true) = (l, a.n > 0.0) {
                self.x.push(*f);
                self.y.push(*l);
            }
        }
        self.frames.push(name.to_owned());
    }

    pub fn positives(&self) -> usize {
        self.y.iter().filter(|&&b| b).count()
    }
}

/// Result of a training run.
pub struct TrainReport {
    pub model: mlp::ModelFile,
    pub train: Samples,
    pub held_out: Samples,
    pub train_accuracy: f64,
    pub held_out_accuracy: f64,
    pub held_out_road_recall: f64,
    pub held_out_road_precision: f64,
    pub final_loss: f64,
}

impl std::fmt::Debug for TrainReport {
    /// The summary, not the weights (they are in the model file).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainReport")
            .field("train", &self.train)
            .field("held_out", &self.held_out)
            .field("train_accuracy", &self.train_accuracy)
            .field("held_out_accuracy", &self.held_out_accuracy)
            .field("held_out_road_recall", &self.held_out_road_recall)
            .field("held_out_road_precision", &self.held_out_road_precision)
            .field("final_loss", &self.final_loss)
            .finish()
    }
}

fn kitti_root(arg: Option<&Path>) -> Result<PathBuf> {
    match arg {
        Some(p) => Ok(p.to_path_buf()),
        None => std::env::current_dir()
            .ok()
            .and_then(|d| prop3d_kitti::find_kitti_root(&d))
            .or_else(prop3d_kitti::kitti_root)
            .context(
                "no --kitti given and shared/data/kitti not found above the current directory",
            ),
    }
}

/// An estimator for a frame of `size` with a model that is never used (label derivation).
fn label_estimator(cfg: &GroundConfig, size: (usize, usize), id: &str) -> Result<GroundEstimator> {
    GroundEstimator::new(*cfg, data::unused_mlp(), size.0, size.1)
        .with_context(|| format!("frame {id}: creating the estimator"))
}

/// Superpixel samples of the road frames (labels from the road masks) and of the object frames of
/// `stereo2015_to_object.txt` in `split` (labels from the LIDAR ground plane), on the depth frames of
/// `depth` (stereo mode for the road frames, hybrid for the object frames: disparity, image and LIDAR).
pub fn collect_samples(
    kitti: &Path,
    cfg: &GroundConfig,
    road_frames: bool,
    split: &str,
    limit: Option<usize>,
    depth: &mut dyn DepthFrames,
) -> Result<Samples> {
    let mut s = Samples::default();
    let mut labels = Vec::new();
    if road_frames {
        let road = kitti.join("road/training");
        for id in ["um_000000", "umm_000000", "uu_000000", "uu_000093"] {
            let frame = depth.depth_frame(&road, id, Mode::Stereo, None)?;
            let (cat, num) = id
                .split_once('_')
                .with_context(|| format!("road id {id}"))?;
            let mask_path = road
                .join("gt_image_2")
                .join(format!("{cat}_road_{num}.png"));
            let mask = prop3d_kitti::read_road_mask(&mask_path)?;
            let mut est = label_estimator(cfg, frame.size(), id)?;
            est.compute_features(&frame.stereo_input()?, &frame.camera()?)?;
            data::mask_labels(&est, &mask, &mut labels);
            s.push_frame(&format!("road/{id}"), &est, &labels);
        }
    }
    let obj = kitti.join("object/training");
    let ids: Vec<String> = data::stereo_frames(kitti)?
        .into_iter()
        .filter(|(_, sp)| sp == split)
        .map(|(id, _)| id)
        .take(limit.unwrap_or(usize::MAX))
        .collect();
    let bar = prop3d_telemetry::progress::bar(ids.len() as u64, "frames");
    for id in ids {
        bar.inc();
        let frame = depth.depth_frame(&obj, &id, Mode::Hybrid, None)?;
        let cam = frame.camera()?;
        let mut est = label_estimator(cfg, frame.size(), &id)?;
        est.compute_features(&frame.stereo_input()?, &cam)?;
        if data::lidar_labels(&mut est, frame.lidar_points()?, &cam, &mut labels).is_none() {
            tracing::warn!(frame = %id, "LIDAR ground fit failed the gate; frame skipped for training");
            continue;
        }
        s.push_frame(&format!("object/{id}"), &est, &labels);
    }
    Ok(s)
}

fn accuracy(mlp: &Mlp, s: &Samples) -> (f64, f64, f64) {
    let (mut ok, mut tp, mut fp, mut fnn) = (0usize, 0usize, 0usize, 0usize);
    for (x, &y) in s.x.iter().zip(&s.y) {
        let p = mlp.is_road(x);
        ok += usize::from(p == y);
        tp += usize::from(p && y);
        fp += usize::from(p && !y);
        fnn += usize::from(!p && y);
    }
    let n = s.x.len().max(1) as f64;
    (
        ok as f64 / n,
        tp as f64 / (tp + fnn).max(1) as f64,
        tp as f64 / (tp + fp).max(1) as f64,
    )
}

/// `prop3d train ground` on the depth frames of `depth`, with the superpixels of `cfg` (the `[ground.stage]`
/// of `args.config`). Deterministic: the same data and seed give the same file.
pub fn train(
    args: &TrainArgs,
    cfg: &GroundConfig,
    depth: &mut dyn DepthFrames,
) -> Result<TrainReport> {
    let kitti = kitti_root(args.kitti.as_deref())?;
    let t0 = std::time::Instant::now();
    let train = collect_samples(&kitti, cfg, true, "train", args.limit, depth)?;
    let held_out = collect_samples(&kitti, cfg, false, "val", args.limit, depth)?;
    if train.positives() == 0 || train.positives() == train.y.len() {
        bail!(
            "training data has one class only ({} superpixels, {} road)",
            train.y.len(),
            train.positives()
        );
    }
    let t_collect = t0.elapsed().as_secs_f64();
    let tcfg = TrainConfig {
        epochs: args.epochs,
        seed: args.seed,
        ..TrainConfig::default()
    };
    let provenance = format!(
        "prop3d train ground --epochs {} --seed {}{}: {} road + LIDAR-labelled superpixels ({} road) from {} frames \
         (KITTI road um/umm/uu_000000, uu_000093 with road masks; stereo2015_to_object train-split object frames \
         with LIDAR-derived ground labels); depth = the depth stage's processor ([depth] of {}), LIDAR cloud \
         cropped as the depth stage crops it",
        args.epochs,
        args.seed,
        args.limit
            .map(|l| format!(" --limit {l}"))
            .unwrap_or_default(),
        train.y.len(),
        train.positives(),
        train.frames.len(),
        args.config
            .as_ref()
            .map_or("the defaults".to_owned(), |p| p.display().to_string()),
    );
    let (model, final_loss) = mlp::train(&train.x, &train.y, &tcfg, &provenance);
    let mlp = Mlp::from_file(&model, "trained model")?;
    let (train_accuracy, _, _) = accuracy(&mlp, &train);
    let (held_out_accuracy, held_out_road_recall, held_out_road_precision) =
        accuracy(&mlp, &held_out);
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let json = serde_json::to_string_pretty(&model).context("serialising the model")?;
    std::fs::write(&args.out, json + "\n")
        .with_context(|| format!("writing {}", args.out.display()))?;
    let report = TrainReport {
        model,
        train,
        held_out,
        train_accuracy,
        held_out_accuracy,
        held_out_road_recall,
        held_out_road_precision,
        final_loss,
    };
    println!(
        "trained on {} superpixels ({} road) from {} frames in {:.1} s ({t_collect:.1} s SGM + features): loss {:.4}, train accuracy {:.3}; \
         held out {} superpixels ({} road) from {} val frames: accuracy {:.3}, road recall {:.3}, precision {:.3}",
        report.train.y.len(),
        report.train.positives(),
        report.train.frames.len(),
        t0.elapsed().as_secs_f64(),
        report.final_loss,
        report.train_accuracy,
        report.held_out.y.len(),
        report.held_out.positives(),
        report.held_out.frames.len(),
        report.held_out_accuracy,
        report.held_out_road_recall,
        report.held_out_road_precision,
    );
    if let Some(card) = &args.card {
        std::fs::write(card, model_card(args, &report))
            .with_context(|| format!("writing {}", card.display()))?;
    }
    Ok(report)
}

fn model_card(args: &TrainArgs, r: &TrainReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Model card: {} (road-superpixel MLP, ground stage)\n",
        args.out.display()
    );
    let _ = writeln!(
        s,
        "Generated by the training command itself; the numbers below are from that run.\n"
    );
    let _ = writeln!(
        s,
        "- Command: `prop3d train ground --out {} --epochs {} --seed {}{}`",
        args.out.display(),
        args.epochs,
        args.seed,
        args.limit
            .map(|l| format!(" --limit {l}"))
            .unwrap_or_default()
    );
    let _ = writeln!(
        s,
        "- Network: {FEATURE_DIM} standardised features -> {FEATURE_DIM} tanh -> 1 sigmoid; class-balanced binary \
         cross-entropy + L2 1e-4, full-batch Adam (lr 0.02), seeded init: deterministic."
    );
    let _ = writeln!(
        s,
        "- Features: see `services/ground/src/features.rs` (layout table)."
    );
    let _ = writeln!(
        s,
        "- Superpixels: SLIC on the 2x downsampled image with the SGM disparity as a cue (`SlicConfig` defaults)."
    );
    let _ = writeln!(
        s,
        "- Depth: the depth stage's processor (`prop3d_depth::stage::DepthProcessor`, run by `prop3d-pipeline` with \
         the `[depth]` of {}) on image_2/image_3 and the Velodyne scan: the disparity map and the LIDAR cloud \
         (cropped to the image and the `[depth.cloud]` box) the stage sees at run time.",
        args.config
            .as_ref()
            .map_or("the default config".to_owned(), |p| format!(
                "`{}`",
                p.display()
            ))
    );
    let _ = writeln!(s, "\n## Data\n");
    let _ = writeln!(
        s,
        "- KITTI road training frames um_000000, umm_000000, uu_000000, uu_000093 (`road/training`, stereo + \
         `gt_image_2` road masks): a superpixel is road when >= 70 % of its evaluated pixels are road, not road \
         when <= 30 %, else unused. (um_000001 has no right image and is not used.)"
    );
    let _ = writeln!(
        s,
        "- KITTI object frames of `stereo2015_to_object.txt` (train split of ImageSets_3DOP): labels derived from \
         the LIDAR scan: the LIDAR-mode ground fit of the stage on the depth stage's LIDAR cloud, those points projected into the image; a \
         superpixel with >= {} LIDAR points is ground when >= 80 % of them lie within {} m of the plane, not \
         ground when <= 20 %, else unused. This labels drivable ground (road, also flat sidewalk), which is what \
         the plane fit needs.",
        data::MIN_LIDAR_HITS,
        data::GROUND_BAND_M
    );
    let _ = writeln!(
        s,
        "- Training: {} superpixels ({} road) from {} frames.",
        r.train.y.len(),
        r.train.positives(),
        r.train.frames.len()
    );
    let _ = writeln!(
        s,
        "- Held out: {} superpixels ({} road) from the {} val-split frames of `stereo2015_to_object.txt` (never used \
         for training or tuning), labelled the same way.",
        r.held_out.y.len(),
        r.held_out.positives(),
        r.held_out.frames.len()
    );
    let _ = writeln!(s, "\n## Accuracy\n");
    let _ = writeln!(
        s,
        "| set | accuracy | road recall | road precision |\n|---|---|---|---|"
    );
    let _ = writeln!(s, "| train | {:.3} | | |", r.train_accuracy);
    let _ = writeln!(
        s,
        "| held out (val) | {:.3} | {:.3} | {:.3} |",
        r.held_out_accuracy, r.held_out_road_recall, r.held_out_road_precision
    );
    let _ = writeln!(s, "\nFinal training loss: {:.4}.", r.final_loss);
    let _ = writeln!(
        s,
        "\nData: KITTI Vision Benchmark Suite (Geiger, Lenz, Urtasun), CC BY-NC-SA 3.0, non-commercial use only."
    );
    s
}

/// Ground-plane evaluation (docs/evaluation.md).
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[arg(long)]
    pub kitti: Option<PathBuf>,
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Pipeline TOML: its `[depth]` and `[ground]` sections (absent: the defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Split of `stereo2015_to_object.txt` for the stereo/hybrid rows: val, train or all.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Fewest labelled objects for an oracle plane.
    #[arg(long, default_value_t = 3)]
    pub min_objects: usize,
    /// Only the LIDAR rows on 000000-000009 (no SGM).
    #[arg(long)]
    pub lidar_only: bool,
    /// Print every frame's errors.
    #[arg(long)]
    pub verbose: bool,
}

/// Errors of one (set, mode, reference) combination over its frames.
#[derive(Debug, Clone, Default)]
pub struct EvalRow {
    pub set: String,
    pub mode: String,
    pub reference: String,
    pub angle_deg: Vec<f32>,
    pub height20_m: Vec<f32>,
    pub fallbacks: usize,
    pub frames: usize,
}

impl EvalRow {
    fn new(set: &str, mode: Mode, reference: &str) -> Self {
        Self {
            set: set.to_owned(),
            mode: format!("{mode:?}").to_lowercase(),
            reference: reference.to_owned(),
            ..Default::default()
        }
    }
    fn add(&mut self, est: &[f32; 4], reference: &[f32; 4]) {
        let (a, h) = data::errors(est, reference);
        self.angle_deg.push(a);
        self.height20_m.push(h);
    }
    pub fn mean_angle(&self) -> f32 {
        mean(&self.angle_deg)
    }
    pub fn mean_height20(&self) -> f32 {
        mean(&self.height20_m)
    }
}

fn mean(v: &[f32]) -> f32 {
    if v.is_empty() {
        f32::NAN
    } else {
        v.iter().sum::<f32>() / v.len() as f32
    }
}

fn median(v: &[f32]) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f32::total_cmp);
    if s.len() % 2 == 1 {
        s[s.len() / 2]
    } else {
        0.5 * (s[s.len() / 2 - 1] + s[s.len() / 2])
    }
}

fn max(v: &[f32]) -> f32 {
    v.iter().copied().fold(f32::NAN, f32::max)
}

/// Markdown table of rows.
pub fn eval_table(rows: &[EvalRow]) -> String {
    let mut s = String::from(
        "| frames | mode | vs | n | fallbacks | angle mean / median / max (deg) | height@20m mean / median / max (m) |\n|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {:.2} / {:.2} / {:.2} | {:.3} / {:.3} / {:.3} |",
            r.set,
            r.mode,
            r.reference,
            r.angle_deg.len(),
            r.fallbacks,
            r.mean_angle(),
            median(&r.angle_deg),
            max(&r.angle_deg),
            r.mean_height20(),
            median(&r.height20_m),
            max(&r.height20_m)
        );
    }
    s
}

fn label_path(obj: &Path, id: &str) -> PathBuf {
    let full = obj.join("label_2").join(format!("{id}.txt"));
    if full.exists() {
        full
    } else {
        obj.join("label_2_partial").join(format!("{id}.txt"))
    }
}

/// The plane of one depth frame by a fresh [`Processor`] of `mode` (fresh: no frame falls back on the
/// last good plane of another).
fn plane_of(
    section: &GroundSection,
    mode: Mode,
    frame: data::DepthFrameRef<'_>,
    id: &str,
) -> Result<crate::GroundOutput> {
    Processor::new(section, mode)?
        .estimate(frame.header, frame.payload)
        .with_context(|| format!("frame {id}: {mode:?} ground plane"))
}

/// Run the evaluation on the depth frames of `depth`, with the stage configured by `section` (the
/// `[ground]` of `args.config`); returns the rows.
pub fn eval(
    args: &EvalArgs,
    section: &GroundSection,
    depth: &mut dyn DepthFrames,
) -> Result<Vec<EvalRow>> {
    let kitti = kitti_root(args.kitti.as_deref())?;
    let mut section = section.clone();
    if args.model.is_some() {
        section.model.clone_from(&args.model);
    }
    let obj = kitti.join("object/training");
    let mut rows = Vec::new();
    // LIDAR on 000000-000009: against planes/ and the oracle.
    let mut vs_planes = EvalRow::new("000000-000009", Mode::Lidar, "planes/");
    let mut vs_oracle = EvalRow::new("000000-000009", Mode::Lidar, "oracle");
    for i in 0..10 {
        let id = format!("{i:06}");
        let frame = depth.depth_frame(&obj, &id, Mode::Lidar, None)?;
        let out = plane_of(&section, Mode::Lidar, frame, &id)?;
        vs_planes.frames += 1;
        vs_planes.fallbacks += usize::from(out.flags & crate::FLAG_FALLBACK != 0);
        let reference = prop3d_kitti::read_plane(&obj.join("planes").join(format!("{id}.txt")))?;
        let reference = crate::plane::normalise(reference).context("degenerate reference plane")?;
        vs_planes.add(&out.plane, &reference);
        if args.verbose {
            let (a, h) = data::errors(&out.plane, &reference);
            println!(
                "{id} lidar vs planes/: {a:.2} deg {h:.3} m  fit {:?} ref {reference:?}",
                out.plane
            );
        }
        if let Some((oracle, _)) = data::oracle_plane(&label_path(&obj, &id), args.min_objects)? {
            vs_oracle.add(&out.plane, &oracle);
        }
        vs_oracle.frames += 1;
        vs_oracle.fallbacks = vs_planes.fallbacks;
    }
    rows.push(vs_planes);
    rows.push(vs_oracle);
    if !args.lidar_only {
        let set = format!("stereo2015 {}", args.split);
        let mut r = Vec::new();
        for mode in [Mode::Stereo, Mode::Hybrid, Mode::Lidar] {
            r.push(EvalRow::new(&set, mode, "oracle"));
            if mode != Mode::Lidar {
                r.push(EvalRow::new(&set, mode, "lidar fit"));
            }
        }
        let ids: Vec<String> = data::stereo_frames(&kitti)?
            .into_iter()
            .filter(|(_, sp)| args.split == "all" || *sp == args.split)
            .map(|(id, _)| id)
            .collect();
        if ids.is_empty() {
            bail!(
                "--split {}: no frames (expected val, train or all)",
                args.split
            );
        }
        for id in ids {
            let oracle = data::oracle_plane(&label_path(&obj, &id), args.min_objects)?;
            let lidar_out = plane_of(
                &section,
                Mode::Lidar,
                depth.depth_frame(&obj, &id, Mode::Lidar, None)?,
                &id,
            )?;
            // Stereo and hybrid read the same depth frame (disparity, image and LIDAR points).
            let frame = depth.depth_frame(&obj, &id, Mode::Hybrid, None)?;
            let mut k = 0;
            for mode in [Mode::Stereo, Mode::Hybrid, Mode::Lidar] {
                let out = if mode == Mode::Lidar {
                    lidar_out
                } else {
                    plane_of(&section, mode, frame, &id)?
                };
                let fb = usize::from(out.flags & crate::FLAG_FALLBACK != 0);
                let row = &mut r[k];
                row.frames += 1;
                row.fallbacks += fb;
                if let Some((o, _)) = &oracle {
                    row.add(&out.plane, o);
                    if args.verbose {
                        let (a, h) = data::errors(&out.plane, o);
                        println!("{id} {mode:?} vs oracle: {a:.2} deg {h:.3} m");
                    }
                }
                k += 1;
                if mode != Mode::Lidar {
                    let row = &mut r[k];
                    row.frames += 1;
                    row.fallbacks += fb;
                    if lidar_out.flags & crate::FLAG_VALID != 0 {
                        row.add(&out.plane, &lidar_out.plane);
                        if args.verbose {
                            let (a, h) = data::errors(&out.plane, &lidar_out.plane);
                            println!(
                                "{id} {mode:?} vs lidar: {a:.2} deg {h:.3} m  road sp {}",
                                out.n_road_superpixels
                            );
                        }
                    }
                    k += 1;
                }
            }
        }
        rows.extend(r);
    }
    Ok(rows)
}
