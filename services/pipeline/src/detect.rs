//! `prop3d detect`: depth -> ground -> proposals -> scoring on KITTI frames in one process, written as
//! KITTI result files for `prop3d eval`.
//!
//! It runs the processors the stage daemons run, composed by [`Pipeline`]: the depth stage's
//! `DepthProcessor` (SGM depth or the LIDAR cloud, with the `[depth]` config), the ground stage's
//! `Processor` (the road plane), the proposal stage's `Processor`, and the scoring stage's `Scorer` on the
//! image and disparity the depth frame carries.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prop3d_config::InputMode as Mode;
use prop3d_telemetry::LatencyRecorder;

use crate::compose::{Pipeline, Stages};
use crate::config::Sections;
use crate::frame::{FrameReader, Images};
use crate::offline::PlaneSource;

#[derive(clap::Args, Debug)]
pub struct DetectArgs {
    /// One KITTI object frame `DIR/ID` (e.g. ../shared/data/kitti/object/training/000001).
    #[arg(long, conflicts_with_all = ["split", "data"])]
    pub frame: Option<PathBuf>,
    /// A list of frame ids (e.g. ImageSets_3DOP/val.txt); needs `--data`.
    #[arg(long, requires = "data")]
    pub split: Option<PathBuf>,
    /// The KITTI object folder the `--split` ids are in (e.g. .../object/training).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Skip the listed frames that lack the files the mode needs (instead of failing).
    #[arg(long)]
    pub skip_missing: bool,
    /// Input mode: which cloud drives the proposals, as in the pipeline.
    #[arg(long, value_enum, default_value = "stereo")]
    pub mode: Mode,
    /// Output folder for `<id>.txt` (KITTI result files).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the proposals (score = -energy) here, for the proposals-only baseline.
    #[arg(long)]
    pub proposals_out: Option<PathBuf>,
    /// Also draw each frame as `<id>.png` here (as `prop3d view`: boxes on the image, bird's-eye view;
    /// detections with score >= 0.3, ground truth dashed where the folder has labels).
    #[arg(long)]
    pub viz: Option<PathBuf>,
    /// The ONNX scoring model (default: deploy/models/scoring-rgb-v1.backbone.onnx, the split RGB network).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Proposals per class from the proposal stage.
    #[arg(long, default_value_t = 2000)]
    pub k: usize,
    /// The proposal stage's energies: class-dependent (the paper's default) or the class-independent
    /// "Ours-G" (one group for all classes; the network still scores every class).
    #[arg(long, value_enum, default_value = "class-dependent")]
    pub variant: prop3d_proposals::cli::VariantArg,
    /// Proposals the network scores per frame (shared between the classes).
    #[arg(long, conflicts_with = "top_n_sweep")]
    pub top_n: Option<usize>,
    /// Score each frame once per N in this list (e.g. 100,300,1000,2000), writing `OUT/n<N>/<id>.txt`,
    /// and print the scoring time for each N: AP and time against N in one pass over the frames.
    #[arg(long, value_delimiter = ',')]
    pub top_n_sweep: Vec<usize>,
    /// Upscale factor of the left image.
    #[arg(long)]
    pub upscale: Option<f32>,
    /// Detections below this score are dropped.
    #[arg(long)]
    pub score_threshold: Option<f32>,
    /// Road plane: the ground stage's estimate, or planes/ID.txt (development only).
    #[arg(long, value_enum, default_value = "estimate")]
    pub plane: PlaneSource,
    /// The detections' 2D boxes: the scored proposal's (default) or the regressed 3D box's projection.
    #[arg(long, value_parser = ["proposal", "regressed"])]
    pub box2d: Option<String>,
    /// Let ONNX Runtime's idle workers spin (this command runs the stages one after another, so
    /// spinning takes nothing from them).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub spin: bool,
    /// ONNX Runtime intra-op threads.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Pipeline TOML: its `[depth]`, `[ground]`, `[proposals]` and `[scoring]` sections configure the
    /// stages as in `prop3d run`, and the flags above override them; absent: the defaults (with the
    /// shipped RGB model).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

fn frames(a: &DetectArgs) -> Result<(PathBuf, Vec<String>)> {
    match (&a.frame, &a.split, &a.data) {
        (Some(f), None, None) => {
            let (dir, id) = prop3d_kitti::split_frame_arg(f)?;
            Ok((dir, vec![id]))
        }
        (None, Some(split), Some(data)) => Ok((
            data.clone(),
            prop3d_kitti::read_id_list(split)
                .with_context(|| format!("reading the split {}", split.display()))?,
        )),
        _ => bail!("give --frame DIR/ID, or --split LIST --data DIR"),
    }
}

/// Whether the frame has the files the mode needs.
fn has_inputs(dir: &Path, id: &str, mode: Mode) -> bool {
    let l = prop3d_kitti::ObjectLayout::new(dir);
    let img = l.image_2(id).is_file() && l.calib(id).is_file();
    match mode {
        Mode::Stereo => img && l.image_3(id).is_file(),
        Mode::Lidar => img && l.velodyne(id).is_file(),
        Mode::Hybrid => img && l.image_3(id).is_file() && l.velodyne(id).is_file(),
    }
}

pub fn run(a: &DetectArgs) -> Result<()> {
    let (dir, all_ids) = frames(a)?;
    let ids: Vec<String> = if a.skip_missing {
        all_ids
            .into_iter()
            .filter(|id| has_inputs(&dir, id, a.mode))
            .collect()
    } else {
        all_ids
    };
    if ids.is_empty() {
        bail!("no frames to process in {}", dir.display());
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    if let Some(p) = &a.proposals_out {
        std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
    }
    let mut painter = match &a.viz {
        Some(p) => {
            std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
            Some(prop3d_viz::FramePainter::new(
                prop3d_viz::Options::default(),
            )?)
        }
        None => None,
    };
    // Without a file: the scorer's own defaults (not the demo's `[scoring]` of default.toml).
    let mut sections = Sections::load(a.config.as_deref())?;
    let params = &mut sections.scoring.params;
    if let Some(n) = a.top_n {
        params.top_n = n;
    }
    if let Some(s) = a.upscale {
        params.upscale = s;
    }
    if let Some(t) = a.score_threshold {
        params.score_threshold = t;
    }
    if let Some(t) = a.threads {
        params.threads = t;
    }
    params.spin = a.spin;
    if let Some(b) = &a.box2d {
        params.box2d = if b == "regressed" {
            prop3d_scoring::scorer::Box2dSource::Regressed
        } else {
            prop3d_scoring::scorer::Box2dSource::Proposal
        };
    }
    if a.model.is_some() {
        sections.scoring.model.clone_from(&a.model);
    }
    sections.proposals.k = a.k;
    sections.proposals.variant = a.variant.into();
    let model_path = sections.scoring.model_path();
    let (upscale, top_n) = (
        sections.scoring.params.upscale,
        sections.scoring.params.top_n,
    );
    let stages = Stages {
        ground: a.plane == PlaneSource::Estimate,
        ..Stages::ALL
    };
    let mut pipeline = Pipeline::new(&sections, a.mode, stages)?;
    {
        let scorer = pipeline.scorer_mut().context("scoring stage")?;
        println!(
            "model {} ({}, {}), upscale {upscale}, top {top_n} proposals",
            model_path.display(),
            scorer.info().channels.as_str(),
            scorer.info().version,
        );
    }
    let mut reader = FrameReader::new();
    let sweep: Vec<Option<usize>> = if a.top_n_sweep.is_empty() {
        vec![None]
    } else {
        a.top_n_sweep.iter().map(|&n| Some(n)).collect()
    };
    for n in sweep.iter().flatten() {
        let d = a.out.join(format!("n{n}"));
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    }
    let mut t_prop = LatencyRecorder::new(ids.len());
    let mut t_score: Vec<LatencyRecorder> = sweep
        .iter()
        .map(|_| LatencyRecorder::new(ids.len()))
        .collect();
    let mut t_infer: Vec<LatencyRecorder> = sweep
        .iter()
        .map(|_| LatencyRecorder::new(ids.len()))
        .collect();
    let mut text = String::new();
    let bar = prop3d_telemetry::progress::bar(ids.len() as u64, "detect");
    for id in &ids {
        bar.message(id.clone());
        let input = reader.read_object(
            &dir,
            id,
            Images::for_mode(a.mode, stages.image_after_depth()),
            a.mode != Mode::Stereo,
        )?;
        let plane = a.plane.fixed(&dir, id)?;
        let t = pipeline
            .process(&input, plane)
            .with_context(|| format!("frame {id}"))?;
        t_prop.record(t.proposals_ns);
        let n = pipeline.proposals().len();
        for (k, top) in sweep.iter().enumerate() {
            if let Some(topn) = top {
                pipeline
                    .scorer_mut()
                    .context("scoring stage")?
                    .set_top_n(*topn)?;
            }
            let t1 = std::time::Instant::now();
            let s = pipeline
                .score()
                .with_context(|| format!("frame {id}: scoring"))?;
            t_score[k].record(t1.elapsed().as_nanos() as u64);
            t_infer[k].record((s.infer_ms * 1e6) as u64);
            let dets = pipeline.detections();
            text.clear();
            prop3d_sink::detection_rows(dets, &mut text);
            let dir = match top {
                Some(topn) => a.out.join(format!("n{topn}")),
                None => a.out.clone(),
            };
            let path = dir.join(format!("{id}.txt"));
            std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
            prop3d_telemetry::progress::suspend(|| {
                println!(
                    "{id}: {n} proposals, {} scored, {} detections; scoring {:.1} ms (prep {:.1}, network {:.1}, decode+nms {:.1})",
                    s.scored,
                    dets.len(),
                    s.prep_ms + s.infer_ms + s.decode_ms,
                    s.prep_ms,
                    s.infer_ms,
                    s.decode_ms
                )
            });
        }
        // The picture of the last scoring pass (the last N of a sweep).
        if let (Some(p), Some(vdir)) = (painter.as_mut(), &a.viz) {
            let mut truth = Vec::new();
            crate::view::kitti_objects(
                &crate::view::truth(&dir, id).with_context(|| format!("frame {id}"))?,
                true,
                &mut truth,
            );
            crate::view::paint(p, &pipeline, id, &truth, &vdir.join(format!("{id}.png")))?;
        }
        if let Some(pdir) = &a.proposals_out {
            text.clear();
            prop3d_sink::proposal_rows(pipeline.proposals(), &mut text);
            let p = pdir.join(format!("{id}.txt"));
            std::fs::write(&p, &text).with_context(|| format!("writing {}", p.display()))?;
        }
        bar.inc();
    }
    drop(bar);
    println!(
        "{} frames (ms)            p50        p99        max",
        ids.len()
    );
    let mut rows = vec![("proposals".to_string(), &t_prop)];
    for (k, top) in sweep.iter().enumerate() {
        let label = top.map_or(String::new(), |topn| format!(" N={topn}"));
        rows.push((format!("scoring{label}"), &t_score[k]));
        rows.push((format!("  network{label}"), &t_infer[k]));
    }
    for (name, r) in rows {
        let s = r.summary();
        println!(
            "  {name:<20} {:>10.1} {:>10.1} {:>10.1}",
            s.p50_ms, s.p99_ms, s.max_ms
        );
    }
    Ok(())
}
