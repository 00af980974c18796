//! Offline commands: `prop3d ground` (one frame -> KITTI plane file), `prop3d train ground` (the road
//! MLP) and the ground-plane evaluation (`eval`, used for docs/evaluation.md).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use crate::data::{self, Frame, StereoDepth};
use crate::estimator::{GroundConfig, GroundEstimator, GroundOutput, Mode, StereoInput};
use crate::features::FEATURE_DIM;
use crate::mlp::{self, Mlp, TrainConfig};

/// The model shipped in `deploy/models/` (found by walking up from the current directory).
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
    /// Road-classifier model (default: `deploy/models/ground-mlp-v1.json`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Stage configuration (TOML, `GroundConfig`; unknown keys are errors).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Use this disparity map (KITTI uint16 PNG, value/256) instead of running SGM on image_2/image_3.
    #[arg(long)]
    pub disparity: Option<PathBuf>,
}

/// Load a `GroundConfig` from TOML, or the defaults.
pub fn load_config(path: Option<&Path>) -> Result<GroundConfig> {
    let Some(path) = path else {
        return Ok(GroundConfig::default());
    };
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Load the road model given on the command line, or the shipped one.
pub fn load_model(path: Option<&Path>) -> Result<Mlp> {
    let path = match path {
        Some(p) => p.to_path_buf(),
        None => data::find_upwards(DEFAULT_MODEL).with_context(|| {
            format!("no --model given and {DEFAULT_MODEL} not found above the current directory")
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

/// Run one mode on a loaded frame. `disparity` is needed by stereo and hybrid.
pub fn estimate(
    est: &mut GroundEstimator,
    frame: &Frame,
    mode: Mode,
    disparity: Option<&[f32]>,
) -> Result<GroundOutput> {
    let cam = frame.camera()?;
    let input = StereoInput {
        image: &frame.left_rgb,
        channels: 3,
        disparity,
    };
    let out = match mode {
        Mode::Lidar => {
            let lidar = frame
                .lidar_rect
                .as_ref()
                .with_context(|| format!("frame {}: no velodyne scan", frame.id))?;
            est.process_lidar(0, lidar)
        }
        Mode::Stereo => est.process_stereo(0, &input, &cam)?,
        Mode::Hybrid => {
            let lidar = frame
                .lidar_rect
                .as_ref()
                .with_context(|| format!("frame {}: no velodyne scan", frame.id))?;
            est.process_hybrid(0, &input, &cam, lidar)?
        }
    };
    Ok(out)
}

/// `prop3d ground --frame DIR/ID [--mode ..] --out plane.txt`.
pub fn run(args: &Args) -> Result<()> {
    let (dir, id) = data::split_frame_arg(&args.frame)?;
    let cfg = load_config(args.config.as_deref())?;
    let needs_image = args.mode != Mode::Lidar;
    let needs_right = needs_image && args.disparity.is_none();
    let frame = data::load_frame(&dir, &id, needs_right, args.mode != Mode::Stereo)?;
    let mlp = if needs_image {
        load_model(args.model.as_deref())?
    } else {
        data::unused_mlp()
    };
    let mut est = data::estimator_for(cfg, mlp, &frame)?;
    let mut sgm: Option<StereoDepth> = None;
    let loaded;
    let disparity: Option<&[f32]> = match (&args.disparity, needs_image) {
        (_, false) => None,
        (Some(p), true) => {
            let d = prop3d_kitti::read_disparity_png(p)?;
            if (d.width as usize, d.height as usize) != (frame.width, frame.height) {
                bail!(
                    "{}: {}x{} does not match image_2 {}x{}",
                    p.display(),
                    d.width,
                    d.height,
                    frame.width,
                    frame.height
                );
            }
            loaded = d.data;
            Some(&loaded)
        }
        (None, true) => Some(data::stereo_disparity(&frame, &mut sgm)?),
    };
    let out = estimate(&mut est, &frame, args.mode, disparity)?;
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
    /// Stage configuration (TOML) whose SLIC settings define the superpixels.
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

/// Superpixel samples of the road frames (labels from the road masks) and of the object frames of
/// `stereo2015_to_object.txt` in `split` (labels from the LIDAR ground plane).
pub fn collect_samples(
    kitti: &Path,
    cfg: &GroundConfig,
    road_frames: bool,
    split: &str,
    limit: Option<usize>,
) -> Result<Samples> {
    let mut s = Samples::default();
    let mut sgm: Option<StereoDepth> = None;
    let mut labels = Vec::new();
    if road_frames {
        let road = kitti.join("road/training");
        for id in ["um_000000", "umm_000000", "uu_000000", "uu_000093"] {
            let frame = data::load_frame(&road, id, true, false)?;
            let (cat, num) = id
                .split_once('_')
                .with_context(|| format!("road id {id}"))?;
            let mask_path = road
                .join("gt_image_2")
                .join(format!("{cat}_road_{num}.png"));
            let mask = prop3d_kitti::read_road_mask(&mask_path)?;
            let mut est = data::estimator_for(*cfg, data::unused_mlp(), &frame)?;
            let disp = data::stereo_disparity(&frame, &mut sgm)?;
            let input = StereoInput {
                image: &frame.left_rgb,
                channels: 3,
                disparity: Some(disp),
            };
            est.compute_features(&input, &frame.camera()?)?;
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
    for id in ids {
        let frame = data::load_frame(&obj, &id, true, true)?;
        let cam = frame.camera()?;
        let mut est = data::estimator_for(*cfg, data::unused_mlp(), &frame)?;
        let disp = data::stereo_disparity(&frame, &mut sgm)?;
        let input = StereoInput {
            image: &frame.left_rgb,
            channels: 3,
            disparity: Some(disp),
        };
        est.compute_features(&input, &cam)?;
        if data::lidar_labels(&mut est, &frame, &cam, &mut labels).is_none() {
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

/// `prop3d train ground`. Deterministic: the same data and seed give the same file.
pub fn train(args: &TrainArgs) -> Result<TrainReport> {
    let kitti = kitti_root(args.kitti.as_deref())?;
    let cfg = load_config(args.config.as_deref())?;
    let t0 = std::time::Instant::now();
    let train = collect_samples(&kitti, &cfg, true, "train", args.limit)?;
    let held_out = collect_samples(&kitti, &cfg, false, "val", args.limit)?;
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
         with LIDAR-derived ground labels); depth = prop3d-depth SGM (default config)",
        args.epochs,
        args.seed,
        args.limit
            .map(|l| format!(" --limit {l}"))
            .unwrap_or_default(),
        train.y.len(),
        train.positives(),
        train.frames.len(),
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
        "- Depth: `prop3d-depth` SGM (default config) on image_2/image_3, the same depth the stage sees at run time."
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
         the LIDAR scan: the LIDAR-mode ground fit of the stage, LIDAR points projected into the image; a \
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

/// Run the evaluation; prints the table and returns the rows.
pub fn eval(args: &EvalArgs) -> Result<Vec<EvalRow>> {
    let kitti = kitti_root(args.kitti.as_deref())?;
    let cfg = load_config(args.config.as_deref())?;
    let obj = kitti.join("object/training");
    let mut rows = Vec::new();
    // LIDAR on 000000-000009: against planes/ and the oracle.
    let mut vs_planes = EvalRow::new("000000-000009", Mode::Lidar, "planes/");
    let mut vs_oracle = EvalRow::new("000000-000009", Mode::Lidar, "oracle");
    for i in 0..10 {
        let id = format!("{i:06}");
        let frame = data::load_frame(&obj, &id, false, true)?;
        let mut est = data::estimator_for(cfg, data::unused_mlp(), &frame)?;
        let out = estimate(&mut est, &frame, Mode::Lidar, None)?;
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
        let mlp = load_model(args.model.as_deref())?;
        let set = format!("stereo2015 {}", args.split);
        let mut r = Vec::new();
        for mode in [Mode::Stereo, Mode::Hybrid, Mode::Lidar] {
            r.push(EvalRow::new(&set, mode, "oracle"));
            if mode != Mode::Lidar {
                r.push(EvalRow::new(&set, mode, "lidar fit"));
            }
        }
        let mut sgm: Option<StereoDepth> = None;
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
            let frame = data::load_frame(&obj, &id, true, true)?;
            let oracle = data::oracle_plane(&label_path(&obj, &id), args.min_objects)?;
            let mut lidar_est = data::estimator_for(cfg, data::unused_mlp(), &frame)?;
            let lidar_out = estimate(&mut lidar_est, &frame, Mode::Lidar, None)?;
            let disp = data::stereo_disparity(&frame, &mut sgm)?.to_vec();
            let mut k = 0;
            for mode in [Mode::Stereo, Mode::Hybrid, Mode::Lidar] {
                let out = if mode == Mode::Lidar {
                    lidar_out
                } else {
                    let mut est = data::estimator_for(cfg, mlp.clone(), &frame)?;
                    estimate(&mut est, &frame, mode, Some(&disp))?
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
