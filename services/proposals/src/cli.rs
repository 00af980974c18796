//! `prop3d proposals`: the proposal stage on KITTI frames, written as KITTI result files (`<id>.txt`, one
//! box per line, score = -energy) for `prop3d eval --proposals`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prop3d_frames::Proposal;
use prop3d_ground::estimator::Mode;

use crate::grid::Camera;
use crate::model::{CLASS_NAMES, CloudKind, ProposalModel, Variant, default_model_dir};
use crate::offline::{FrameLoader, PlaneSource};
use crate::stage::{ProposalStage, StageConfig};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A KITTI object frame `DIR/ID` (e.g. ../shared/data/kitti/object/training/000001), or with `--ids`
    /// the folder `DIR`.
    #[arg(long)]
    pub frame: PathBuf,
    /// Process every id listed in this file (one per line) of the folder given by `--frame`.
    #[arg(long)]
    pub ids: Option<PathBuf>,
    /// Which cloud drives the potentials (hybrid: LIDAR potentials, stereo-classified road).
    #[arg(long, value_enum, default_value = "stereo")]
    pub mode: Mode,
    /// Proposals per class.
    #[arg(long, default_value_t = 2000)]
    pub k: usize,
    /// Output folder for `<id>.txt`.
    #[arg(long)]
    pub out: PathBuf,
    /// Model folder with the proposals-*-v1.toml files (default: deploy/models).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Class-dependent energies (the paper's default) or the class-independent "Ours-G".
    #[arg(long, value_enum, default_value = "class-dependent")]
    pub variant: VariantArg,
    /// Road plane: the ground stage's estimate, or planes/ID.txt (development only).
    #[arg(long, value_enum, default_value = "estimate")]
    pub plane: PlaneSource,
    /// Stage configuration TOML (`StageConfig`; unknown keys are errors).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Road classifier of the ground stage (stereo / hybrid planes).
    #[arg(long)]
    pub ground_model: Option<PathBuf>,
}

/// `--variant`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum VariantArg {
    ClassDependent,
    ClassIndependent,
}

impl From<VariantArg> for Variant {
    fn from(v: VariantArg) -> Self {
        match v {
            VariantArg::ClassDependent => Variant::ClassDependent,
            VariantArg::ClassIndependent => Variant::ClassIndependent,
        }
    }
}

/// The cloud whose potentials a mode scores (hybrid: the LIDAR cloud).
pub fn cloud_kind(mode: Mode) -> CloudKind {
    match mode {
        Mode::Stereo => CloudKind::Stereo,
        Mode::Lidar | Mode::Hybrid => CloudKind::Lidar,
    }
}

/// Loads a `StageConfig` TOML, or the defaults.
pub fn load_config(path: Option<&Path>) -> Result<StageConfig> {
    let Some(path) = path else {
        return Ok(StageConfig::default());
    };
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// One proposal as a KITTI result line (truncation/occlusion -1, score = -energy).
pub fn kitti_line(p: &Proposal) -> String {
    let name = CLASS_NAMES.get(p.class as usize).copied().unwrap_or("Car");
    let alpha = p.yaw - p.location[0].atan2(p.location[2]);
    let alpha = (alpha + std::f32::consts::PI).rem_euclid(2.0 * std::f32::consts::PI)
        - std::f32::consts::PI;
    format!(
        "{name} -1 -1 {alpha:.4} {:.2} {:.2} {:.2} {:.2} {:.3} {:.3} {:.3} {:.3} {:.3} {:.3} {:.4} {:.5}",
        p.bbox2d[0],
        p.bbox2d[1],
        p.bbox2d[2],
        p.bbox2d[3],
        p.size[0],
        p.size[1],
        p.size[2],
        p.location[0],
        p.location[1],
        p.location[2],
        p.yaw,
        -p.energy
    )
}

/// Writes proposals as a KITTI result file.
pub fn write_result(path: &Path, props: &[Proposal]) -> Result<()> {
    let mut text = String::with_capacity(props.len() * 96);
    for p in props {
        let _ = writeln!(text, "{}", kitti_line(p));
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Frame ids of a run: `--ids` or the single `--frame DIR/ID`.
pub fn frames_of(frame: &Path, ids: Option<&Path>) -> Result<(PathBuf, Vec<String>)> {
    match ids {
        Some(list) => Ok((
            frame.to_path_buf(),
            prop3d_kitti::read_id_list(list)
                .with_context(|| format!("reading id list {}", list.display()))?,
        )),
        None => {
            let (dir, id) = prop3d_ground::data::split_frame_arg(frame)?;
            Ok((dir, vec![id]))
        }
    }
}

/// `prop3d proposals`.
pub fn run(args: &Args) -> Result<()> {
    let mut cfg = load_config(args.config.as_deref())?;
    cfg.k = args.k;
    cfg.variant = args.variant.into();
    let model_dir = args.model.clone().unwrap_or_else(default_model_dir);
    let model = ProposalModel::load(&model_dir, cfg.variant, cloud_kind(args.mode))
        .with_context(|| format!("loading the proposal model from {}", model_dir.display()))?;
    let (dir, ids) = frames_of(&args.frame, args.ids.as_deref())?;
    if ids.is_empty() {
        bail!("no frames to process");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut loader = FrameLoader::new(args.mode, args.plane, args.ground_model.clone());
    let mut stage: Option<ProposalStage> = None;
    let mut out = Vec::new();
    let mut times = Vec::new();
    for id in &ids {
        let f = loader.load(&dir, id)?;
        if stage.is_none() {
            // Room for the largest KITTI image (1242 x 375 and a few variants up to 1242 x 376).
            let s = ProposalStage::new(cfg.clone(), &model, f.width.max(1242), f.height.max(376))
                .context("creating the proposal stage")?;
            out = vec![Proposal::default(); s.max_output()];
            stage = Some(s);
        }
        let Some(st) = stage.as_mut() else {
            bail!("stage not created")
        };
        let cam = Camera::new(&f.p2(), f.width, f.height)
            .with_context(|| format!("frame {id}: camera"))?;
        let t = std::time::Instant::now();
        let (n, stats) = st
            .process(&f.points, f.plane, cam, &mut out)
            .with_context(|| format!("frame {id}: proposals"))?;
        let dt = t.elapsed().as_secs_f64();
        times.push(dt);
        let path = args.out.join(format!("{id}.txt"));
        write_result(&path, &out[..n])?;
        println!(
            "{id}: {n} proposals, {} points, plane flags {}, {:.1} ms (grids {:.1}, scoring {:.1}, rank+nms {:.1} [hist {:.1} collect {:.1} summed]), {} scored, {} offered -> {}",
            f.points.len(),
            f.plane_flags,
            dt * 1e3,
            stats.t_grids_s * 1e3,
            stats.t_score_s * 1e3,
            stats.t_nms_s * 1e3,
            stats.t_hist_s * 1e3,
            stats.t_collect_s * 1e3,
            stats.scored,
            stats.offered,
            path.display()
        );
    }
    if times.len() > 1 {
        times.sort_by(f64::total_cmp);
        println!(
            "{} frames: stage p50 {:.1} ms, max {:.1} ms",
            times.len(),
            times[times.len() / 2] * 1e3,
            times[times.len() - 1] * 1e3
        );
    }
    Ok(())
}
