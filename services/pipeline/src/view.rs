//! `prop3d view`: a picture of one or more KITTI frames (`<out>/<id>.png`): the left image with the
//! 2D and projected 3D boxes and a bird's-eye view with the cloud, the boxes, the ground plane's extent
//! and a range grid (`prop3d_viz::scene`). It runs detection itself (the `prop3d detect` path: the
//! daemons' processors in [`Pipeline`]), or draws the KITTI result files of `--results`; either way the
//! cloud and the plane are those of the depth and ground stages in `--mode`. Ground truth
//! (`label_2/<id>.txt`, else `label_2_partial/<id>.txt`) is drawn dashed when the folder has it.
//!
//! [`paint`] is the same drawing for `prop3d detect --viz` and `run --in-process --viz`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use prop3d_config::InputMode as Mode;
use prop3d_viz::{Class, Cloud, FramePainter, FramePicture, Object, Options};

use crate::compose::{Pipeline, Stages};
use crate::config::Sections;
use crate::frame::{FrameReader, Images};

#[derive(clap::Args, Debug)]
pub struct ViewArgs {
    /// A KITTI object frame `DIR/ID` (e.g. ../shared/data/kitti/object/training/000360); repeat for
    /// more frames of one folder.
    #[arg(long, required = true)]
    pub frame: Vec<PathBuf>,
    /// Draw these KITTI result files (`<DIR>/<id>.txt`, 16 columns) instead of running detection.
    #[arg(long)]
    pub results: Option<PathBuf>,
    /// Output folder for `<id>.png` (created if needed).
    #[arg(long)]
    pub out: PathBuf,
    /// Input mode: which cloud is drawn and drives the detection.
    #[arg(long, value_enum, default_value = "stereo")]
    pub mode: Mode,
    /// Detections below this score are not drawn.
    #[arg(long, default_value_t = 0.3)]
    pub min_score: f32,
    /// Do not draw the ground truth even where the folder has labels.
    #[arg(long)]
    pub no_truth: bool,
    /// The bird's-eye view's range forward (m).
    #[arg(long, default_value_t = 60.0)]
    pub range: f32,
    /// Pipeline TOML (its stage sections, as `prop3d detect --config`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The ONNX scoring model (default: the config's, else deploy/models/scoring-rgb-v1.backbone.onnx).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

/// The ground truth of frame `id` in `dir` (`label_2`, else `label_2_partial`), or none.
pub fn truth(dir: &Path, id: &str) -> Result<Vec<prop3d_kitti::Object>> {
    for sub in ["label_2", "label_2_partial"] {
        let p = dir.join(sub).join(format!("{id}.txt"));
        if p.is_file() {
            return prop3d_kitti::read_labels(&p).with_context(|| "reading the ground truth");
        }
    }
    Ok(Vec::new())
}

/// Boxes to draw: a label or result file's objects (`truth`: dashed, without scores).
pub fn kitti_objects(objects: &[prop3d_kitti::Object], truth: bool, out: &mut Vec<Object>) {
    out.extend(objects.iter().map(|o| Object {
        class: Class::from_kitti(o.kind.name()),
        score: (!truth).then(|| o.score.unwrap_or(0.0) as f32),
        box3d: o.box3d,
        bbox2d: Some(o.bbox.to_array()),
        truth,
    }));
}

/// Draws the pipeline's last frame with its detections (after [`Pipeline::score`]; none before) and
/// `others` (ground truth, result-file boxes) into `path`.
pub fn paint(
    painter: &mut FramePainter,
    pipeline: &Pipeline,
    id: &str,
    others: &[Object],
    path: &Path,
) -> Result<()> {
    let frame = pipeline
        .depth_frame()
        .context("no depth frame to draw (the depth stage did not run)")?;
    let mode = pipeline.mode();
    let picture = FramePicture {
        id,
        mode: mode_name(mode),
        header: frame.header,
        payload: frame.payload,
        cloud: if mode == Mode::Stereo {
            Cloud::Stereo
        } else {
            Cloud::Lidar
        },
        plane: pipeline.plane(),
        detections: pipeline.detections(),
        others,
    };
    painter.paint(&picture, path)?;
    Ok(())
}

fn mode_name(m: Mode) -> &'static str {
    match m {
        Mode::Stereo => "stereo",
        Mode::Lidar => "lidar",
        Mode::Hybrid => "hybrid",
    }
}

pub fn run(a: &ViewArgs) -> Result<()> {
    let mut frames = Vec::with_capacity(a.frame.len());
    for f in &a.frame {
        frames.push(prop3d_kitti::split_frame_arg(f)?);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut sections = Sections::load(a.config.as_deref())?;
    if a.model.is_some() {
        sections.scoring.model.clone_from(&a.model);
    }
    // With result files there is nothing to score: depth and ground give the cloud and the plane.
    let stages = if a.results.is_some() {
        Stages::GROUND
    } else {
        Stages::ALL
    };
    let mut pipeline = Pipeline::new(&sections, a.mode, stages)?;
    let mut painter = FramePainter::new(Options {
        min_score: a.min_score,
        bev_forward_m: a.range,
        ..Options::default()
    })?;
    let mut reader = FrameReader::new();
    let mut others = Vec::new();
    for (dir, id) in &frames {
        // The left image travels with the depth frame, in every mode (as for a scoring stage).
        let input = reader.read_object(
            dir,
            id,
            Images::for_mode(a.mode, true),
            a.mode != Mode::Stereo,
        )?;
        pipeline
            .process(&input, None)
            .with_context(|| format!("frame {id}"))?;
        others.clear();
        if !a.no_truth {
            kitti_objects(
                &truth(dir, id).with_context(|| format!("frame {id}"))?,
                true,
                &mut others,
            );
        }
        match &a.results {
            Some(rdir) => {
                let rp = rdir.join(format!("{id}.txt"));
                let dets = prop3d_kitti::read_results(&rp)
                    .with_context(|| format!("frame {id}: reading the results"))?;
                kitti_objects(&dets, false, &mut others);
            }
            None => {
                pipeline
                    .score()
                    .with_context(|| format!("frame {id}: scoring"))?;
            }
        }
        let path = a.out.join(format!("{id}.png"));
        paint(&mut painter, &pipeline, id, &others, &path)?;
        println!("{}", path.display());
    }
    Ok(())
}
