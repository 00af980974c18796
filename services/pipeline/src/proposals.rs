//! `prop3d proposals`: the proposal stage on KITTI frames, written as KITTI result files (`<id>.txt`, one
//! box per line, score = -energy) for `prop3d eval --proposals`. The frames go through the depth and
//! ground stages' processors first ([`Pipeline`]), as in the running pipeline.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use prop3d_config::InputMode;
use prop3d_proposals::cli::{VariantArg, write_result};

use crate::compose::{Pipeline, Stages};
use crate::config::Sections;
use crate::frame::{FrameReader, Images};
use crate::offline::PlaneSource;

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
    pub mode: InputMode,
    /// Proposals per class (overrides `[proposals] k`).
    #[arg(long, default_value_t = 2000)]
    pub k: usize,
    /// Output folder for `<id>.txt`.
    #[arg(long)]
    pub out: PathBuf,
    /// Model folder with the proposals-*-v1.toml files (default: `[proposals] model_dir`, else
    /// deploy/models).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Class-dependent energies (the paper's default) or the class-independent "Ours-G".
    #[arg(long, value_enum, default_value = "class-dependent")]
    pub variant: VariantArg,
    /// Road plane: the ground stage's estimate, or planes/ID.txt (development only).
    #[arg(long, value_enum, default_value = "estimate")]
    pub plane: PlaneSource,
    /// Pipeline TOML (`deploy/config/*.toml`): its `[depth]`, `[ground]` and `[proposals]` sections
    /// configure the stages as in `prop3d run` (unknown keys are errors); absent: the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Road classifier of the ground stage (stereo / hybrid planes; overrides `[ground] model`).
    #[arg(long)]
    pub ground_model: Option<PathBuf>,
}

/// Frame ids of a run: `--ids` or the single `--frame DIR/ID`.
pub fn frames_of(
    frame: &std::path::Path,
    ids: Option<&std::path::Path>,
) -> Result<(PathBuf, Vec<String>)> {
    match ids {
        Some(list) => Ok((
            frame.to_path_buf(),
            prop3d_kitti::read_id_list(list)
                .with_context(|| format!("reading id list {}", list.display()))?,
        )),
        None => {
            let (dir, id) = prop3d_kitti::split_frame_arg(frame)?;
            Ok((dir, vec![id]))
        }
    }
}

/// `prop3d proposals`.
pub fn run(args: &Args) -> Result<()> {
    let mut sections = Sections::load(args.config.as_deref())?;
    sections.proposals.k = args.k;
    sections.proposals.variant = args.variant.into();
    if args.model.is_some() {
        sections.proposals.model_dir.clone_from(&args.model);
    }
    if args.ground_model.is_some() {
        sections.ground.model.clone_from(&args.ground_model);
    }
    let (dir, ids) = frames_of(&args.frame, args.ids.as_deref())?;
    if ids.is_empty() {
        bail!("no frames to process");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let stages = Stages {
        ground: args.plane == PlaneSource::Estimate,
        ..Stages::PROPOSALS
    };
    let mut pipeline = Pipeline::new(&sections, args.mode, stages)?;
    let mut reader = FrameReader::new();
    let cloud = prop3d_proposals::daemon::cloud_kind(args.mode);
    let mut times = Vec::new();
    for id in &ids {
        let input = reader.read_object(
            &dir,
            id,
            Images::for_mode(args.mode, false),
            args.mode != InputMode::Stereo,
        )?;
        let plane = args.plane.fixed(&dir, id)?;
        let t = pipeline
            .process(&input, plane)
            .with_context(|| format!("frame {id}"))?;
        let dt = t.proposals_ns as f64 * 1e-9;
        times.push(dt);
        let path = args.out.join(format!("{id}.txt"));
        let props = pipeline.proposals();
        write_result(&path, props)?;
        let depth = pipeline.depth_frame().context("no depth frame")?;
        let points = match cloud {
            prop3d_proposals::model::CloudKind::Stereo => depth.header.n_stereo_points,
            prop3d_proposals::model::CloudKind::Lidar => depth.header.n_lidar_points,
        };
        let flags = pipeline
            .ground()
            .map_or(prop3d_frames::GroundPlane::VALID, |g| g.flags);
        println!(
            "{id}: {} proposals, {points} points, plane flags {flags}, {:.1} ms (depth {:.1}, ground {:.1}) -> {}",
            props.len(),
            dt * 1e3,
            t.depth_ns as f64 * 1e-6,
            t.ground_ns as f64 * 1e-6,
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
