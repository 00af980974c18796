//! `prop3d train templates | priors | weights`: the learned files of the proposal model, from the train
//! split only (`ImageSets_3DOP/train.txt`).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prop3d_config::InputMode as Mode;
use prop3d_kitti::Object;

use prop3d_geometry::{Box3d, box3d_iou};

use crate::Error;
use crate::grid::{Camera, RoadPlane};
use crate::model::{
    CLASS_NAMES, PRIORS_FILE, PriorsFile, ProposalModel, TEMPLATES_FILE, TemplatesFile, Variant,
    Weights, WeightsFile, default_model_dir, write_toml,
};
use crate::offline::FrameSource;
use crate::priors::{gaussian_mle, height_above, height_prior};
use crate::ssvm::{self, Pair, Problem, SsvmConfig};
use crate::stage::{CandidateBox, ProposalStage};
use crate::templates::{ClusterConfig, cluster_templates};

/// The shared KITTI folder (`shared/data/kitti`), found above this crate.
pub fn kitti_dir() -> Result<PathBuf> {
    prop3d_kitti::kitti_root().context("shared/data/kitti not found above the repository")
}

/// Common data arguments of the training commands.
#[derive(clap::Args, Debug, Clone)]
pub struct DataArgs {
    /// Car/Pedestrian/Cyclist labels of all training frames (default:
    /// kitti/object/labels_carpedcyc_all_training.txt).
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Training split (default: kitti/object/ImageSets_3DOP/train.txt).
    #[arg(long)]
    pub split: Option<PathBuf>,
    /// KITTI object training folder with velodyne/calib (default: kitti/object/training).
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// Output model folder (default: deploy/models).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Pipeline TOML whose `[depth]` and `[ground]` make the training frames' clouds and planes (as in
    /// `prop3d run`); absent: the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Resolved data paths.
#[derive(Debug, Clone)]
pub struct DataPaths {
    pub labels: PathBuf,
    pub split: PathBuf,
    pub frames: PathBuf,
    pub out: PathBuf,
}

impl DataArgs {
    pub fn resolve(&self) -> Result<DataPaths> {
        let k = || kitti_dir().map(|d| d.join("object"));
        Ok(DataPaths {
            labels: match &self.labels {
                Some(p) => p.clone(),
                None => k()?.join("labels_carpedcyc_all_training.txt"),
            },
            split: match &self.split {
                Some(p) => p.clone(),
                None => k()?.join("ImageSets_3DOP/train.txt"),
            },
            frames: match &self.frames {
                Some(p) => p.clone(),
                None => k()?.join("training"),
            },
            out: self.out.clone().unwrap_or_else(default_model_dir),
        })
    }
}

/// Labels of the split's frames: `id -> objects` of the three classes.
pub fn split_labels(p: &DataPaths) -> Result<BTreeMap<String, Vec<Object>>> {
    let all = prop3d_kitti::read_labels_all(&p.labels)
        .with_context(|| format!("reading {}", p.labels.display()))?;
    let ids = prop3d_kitti::read_id_list(&p.split)
        .with_context(|| format!("reading {}", p.split.display()))?;
    Ok(ids
        .into_iter()
        .filter_map(|id| all.get(&id).map(|o| (id, o.clone())))
        .collect())
}

/// Split frames that have a velodyne scan, in id order.
pub fn split_lidar_frames(p: &DataPaths) -> Result<Vec<String>> {
    let ids = prop3d_kitti::read_id_list(&p.split)
        .with_context(|| format!("reading {}", p.split.display()))?;
    let layout = prop3d_kitti::ObjectLayout::new(&p.frames);
    Ok(ids
        .into_iter()
        .filter(|id| layout.velodyne(id).is_file() && layout.calib(id).is_file())
        .collect())
}

fn git_rev() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

#[derive(clap::Args, Debug)]
pub struct TemplatesArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Templates per class (paper: 3).
    #[arg(long, default_value_t = 3)]
    pub per_class: usize,
    /// Templates of the class-independent variant, clustered over all classes.
    #[arg(long, default_value_t = 9)]
    pub joint: usize,
}

/// `prop3d train templates`.
pub fn train_templates(args: &TemplatesArgs) -> Result<()> {
    let p = args.data.resolve()?;
    let labels = split_labels(&p)?;
    let mut per: [Vec<[f32; 3]>; 3] = Default::default();
    let (mut all, mut all_c) = (Vec::new(), Vec::new());
    for o in labels.values().flatten() {
        let Some(c) = o.kind.class_index() else {
            continue;
        };
        let s = [o.box3d.h as f32, o.box3d.w as f32, o.box3d.l as f32];
        per[c as usize].push(s);
        all.push(s);
        all_c.push(c);
    }
    let cfg = ClusterConfig {
        count: args.per_class,
        ..ClusterConfig::default()
    };
    let class_t: Vec<_> = (0..3)
        .map(|c| cluster_templates(&per[c], &vec![c as u32; per[c].len()], &cfg))
        .collect();
    let joint = cluster_templates(
        &all,
        &all_c,
        &ClusterConfig {
            count: args.joint,
            ..cfg
        },
    );
    if class_t.iter().any(|t| t.is_empty()) || joint.is_empty() {
        bail!("no boxes to cluster in {}", p.labels.display());
    }
    let file = TemplatesFile {
        version: 1,
        car: class_t[0].clone(),
        pedestrian: class_t[1].clone(),
        cyclist: class_t[2].clone(),
        joint,
    };
    std::fs::create_dir_all(&p.out)?;
    let path = p.out.join(TEMPLATES_FILE);
    write_toml(&path, &file)?;
    let mut card = String::new();
    let _ = writeln!(card, "# proposals-templates-v1\n");
    let _ = writeln!(
        card,
        "3D box size templates of the 3DOP proposal stage (paper Sec. 3.3.1): histogram of (h, w, l) with \
         {:.1} m bins, cluster = boxes with IoU > {} to the mode, removed, repeated; template = cluster mean.\n",
        cfg.bin_m, cfg.iou
    );
    let _ = writeln!(
        card,
        "- Data: `{}`, frames of `{}` only ({} frames with objects, {} boxes: {} Car, {} Pedestrian, {} Cyclist).",
        p.labels.display(),
        p.split.display(),
        labels.len(),
        all.len(),
        per[0].len(),
        per[1].len(),
        per[2].len()
    );
    let _ = writeln!(
        card,
        "- Made by: `prop3d train templates` at commit {}.",
        git_rev()
    );
    let _ = writeln!(
        card,
        "\n| set | class | h | w | l | cluster size |\n|---|---|---|---|---|---|"
    );
    for (set, ts) in [
        ("Car", &file.car),
        ("Pedestrian", &file.pedestrian),
        ("Cyclist", &file.cyclist),
        ("joint", &file.joint),
    ] {
        for t in ts {
            let _ = writeln!(
                card,
                "| {set} | {} | {:.2} | {:.2} | {:.2} | {} |",
                CLASS_NAMES[t.class as usize], t.size[0], t.size[1], t.size[2], t.cluster_size
            );
        }
    }
    let _ = writeln!(
        card,
        "\nResulting recall: see docs/evaluation.md, \"Proposals\"."
    );
    std::fs::write(p.out.join("proposals-templates-v1.md"), &card)?;
    print!("{card}");
    println!("wrote {}", path.display());
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct PriorsArgs {
    #[command(flatten)]
    pub data: DataArgs,
}

/// `prop3d train priors`; `frames` gives the LIDAR-mode road planes (the pipeline's own: `prop3d-pipeline`).
pub fn train_priors(args: &PriorsArgs, frames: &mut dyn FrameSource) -> Result<()> {
    let p = args.data.resolve()?;
    let labels = split_labels(&p)?;
    let mut heights: [Vec<f64>; 3] = Default::default();
    let mut all = Vec::new();
    for o in labels.values().flatten() {
        if let Some(c) = o.kind.class_index() {
            heights[c as usize].push(o.box3d.h);
            all.push(o.box3d.h);
        }
    }
    let prior = |v: &[f64], name: &str| {
        height_prior(v).with_context(|| format!("no {name} boxes in {}", p.labels.display()))
    };
    // sigma_road: distance of the objects from the plane the ground stage estimates (LIDAR mode) on the
    // split's LIDAR frames.
    let ids = split_lidar_frames(&p)?;
    let mut dist = Vec::new();
    let mut used = 0;
    let bar = prop3d_telemetry::progress::bar(ids.len() as u64, "priors");
    for id in &ids {
        bar.inc();
        let f = frames.load(&p.frames, id, Mode::Lidar)?;
        if f.plane_flags & 1 == 0 {
            continue;
        }
        let plane = RoadPlane::new(f.plane).with_context(|| format!("frame {id}: plane"))?;
        used += 1;
        for o in labels.get(id).into_iter().flatten() {
            if o.kind.class_index().is_some() {
                dist.push(height_above(&plane, o.box3d.location));
            }
        }
    }
    let (mean_road, sigma_road) = gaussian_mle(&dist).with_context(|| {
        format!(
            "no labelled objects on the {} LIDAR frames of {}",
            ids.len(),
            p.split.display()
        )
    })?;
    let file = PriorsFile {
        version: 1,
        car: prior(&heights[0], "Car")?,
        pedestrian: prior(&heights[1], "Pedestrian")?,
        cyclist: prior(&heights[2], "Cyclist")?,
        joint: prior(&all, "any")?,
        sigma_road_m: sigma_road as f32,
        mean_road_m: mean_road as f32,
    };
    std::fs::create_dir_all(&p.out)?;
    let path = p.out.join(PRIORS_FILE);
    write_toml(&path, &file)?;
    let mut card = String::new();
    let _ = writeln!(card, "# proposals-priors-v1\n");
    let _ = writeln!(
        card,
        "Height priors of the 3DOP energy (paper Sec. 3.1: MLE mean and standard deviation of the class's \
         box height) and sigma_road (Sec. 3.2: MLE standard deviation of the objects' distance from the road \
         plane).\n"
    );
    let _ = writeln!(
        card,
        "- Heights: `{}`, frames of `{}` ({} Car, {} Pedestrian, {} Cyclist boxes).",
        p.labels.display(),
        p.split.display(),
        heights[0].len(),
        heights[1].len(),
        heights[2].len()
    );
    let _ = writeln!(
        card,
        "- sigma_road: {} objects on the {} of {} train-split LIDAR frames where the ground stage's LIDAR fit \
         was valid (plane = the pipeline's own estimate: `prop3d-pipeline` runs the depth and ground stages' \
         processors on the LIDAR cloud, as `prop3d run` does; not planes/*.txt).",
        dist.len(),
        used,
        ids.len()
    );
    let _ = writeln!(
        card,
        "- Made by: `prop3d train priors` at commit {}.\n",
        git_rev()
    );
    let _ = writeln!(card, "| prior | mean (m) | sigma (m) |\n|---|---|---|");
    for (n, h) in [
        ("Car height", file.car),
        ("Pedestrian height", file.pedestrian),
        ("Cyclist height", file.cyclist),
        ("all classes height", file.joint),
    ] {
        let _ = writeln!(card, "| {n} | {:.3} | {:.3} |", h.mean_m, h.sigma_m);
    }
    let _ = writeln!(
        card,
        "| distance from road | {:.3} | {:.3} |",
        file.mean_road_m, file.sigma_road_m
    );
    let _ = writeln!(
        card,
        "\nResulting recall: see docs/evaluation.md, \"Proposals\"."
    );
    std::fs::write(p.out.join("proposals-priors-v1.md"), &card)?;
    print!("{card}");
    println!("wrote {}", path.display());
    Ok(())
}

/// One training frame of the SSVM.
#[derive(Debug)]
struct TrainFrame {
    id: String,
    points: Vec<[f32; 4]>,
    plane: [f32; 4],
    camera: Camera,
    /// Per group: candidates overlapping a ground-truth box, `(id, max 3D IoU)`, sorted by id.
    near: Vec<Vec<(u32, f32)>>,
    /// Targets `(group, potentials of the best-overlapping candidate)`.
    targets: Vec<(usize, [f32; 4])>,
}

/// The KITTI structured-prediction problem: loss-augmented inference over every candidate of a frame,
/// `Delta(y) = 1 - max_j IoU_3D(y, y_j)` over the frame's ground-truth boxes of the group (a box on
/// another object of the class is not a mistake), targets = the candidate of best 3D IoU with each
/// ground-truth box (so that `y_i` is in the output space).
#[derive(Debug)]
pub struct KittiProblem {
    stage: ProposalStage,
    frames: Vec<TrainFrame>,
    near_mask: Vec<bool>,
    /// Most violating candidates used per frame and group (the constraints added per step).
    pub negatives: usize,
    heap: std::collections::BinaryHeap<std::cmp::Reverse<(u32, u32, u32)>>,
    /// Ground-truth boxes skipped (outside the grid, or no candidate with IoU >= `min_target_iou`).
    pub skipped: usize,
    pub used: usize,
}

/// Smallest 3D IoU of a target candidate with its ground-truth box.
pub const MIN_TARGET_IOU: f64 = 0.25;

fn cand_box3d(c: &CandidateBox) -> Box3d {
    Box3d::new(
        c.location.map(f64::from),
        c.size[0] as f64,
        c.size[1] as f64,
        c.size[2] as f64,
        c.yaw as f64,
    )
}

impl KittiProblem {
    /// Loads the frames (in `mode`, from `frames`), scores them once and precomputes the overlaps and
    /// targets.
    pub fn new(
        mut stage: ProposalStage,
        frames: &mut dyn FrameSource,
        mode: Mode,
        dir: &Path,
        ids: &[String],
        labels: &BTreeMap<String, Vec<Object>>,
        variant: Variant,
    ) -> Result<Self> {
        let mut kept = Vec::new();
        let (mut skipped, mut used) = (0, 0);
        let spec = stage.grids().spec().clone();
        let d = stage.grids().dims();
        let bar = prop3d_telemetry::progress::bar(ids.len() as u64, "frames");
        for id in ids {
            bar.inc();
            let f = frames.load(dir, id, mode)?;
            let camera = f.camera;
            stage
                .score(&f.points, f.plane, camera)
                .with_context(|| format!("frame {id}: scoring"))?;
            let mut near: Vec<Vec<(u32, f32)>> = vec![Vec::new(); stage.groups()];
            let mut targets = Vec::new();
            for o in labels.get(id).into_iter().flatten() {
                let Some(class) = o.kind.class_index() else {
                    continue;
                };
                let g = match variant {
                    Variant::ClassDependent => class as usize,
                    Variant::ClassIndependent => 0,
                };
                let gt = o.box3d;
                let bev = gt.bev_corners();
                let (mut x0, mut x1, mut z0, mut z1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
                for c in bev {
                    x0 = x0.min(c[0]);
                    x1 = x1.max(c[0]);
                    z0 = z0.min(c[1]);
                    z1 = z1.max(c[1]);
                }
                let s = spec.voxel_m as f64;
                let vx = |x: f64| ((x - spec.x_min as f64) / s).floor() as i64;
                let vz = |z: f64| ((z - spec.z_min as f64) / s).floor() as i64;
                let mut best: Option<(f64, usize)> = None;
                for slot in stage.group_slots(g) {
                    let Some(sh) = stage.slots()[slot].shape else {
                        continue;
                    };
                    let ix_lo = (vx(x0) - sh.lx as i64 + 1).max(0);
                    let ix_hi = vx(x1).min(d.nx as i64 - sh.lx as i64);
                    let iz_lo = (vz(z0) - sh.lz as i64 + 1).max(0);
                    let iz_hi = vz(z1).min(d.nz as i64 - sh.lz as i64);
                    for ix in ix_lo..=ix_hi {
                        for iz in iz_lo..=iz_hi {
                            let cid = stage.candidate_id(slot, ix as usize, iz as usize);
                            let Some(cb) = stage.candidate_box(cid) else {
                                continue;
                            };
                            let iou = box3d_iou(&cand_box3d(&cb), &gt);
                            if iou <= 0.0 {
                                continue;
                            }
                            near[g].push((cid as u32, iou as f32));
                            if stage.energy_of(cid) < f32::INFINITY
                                && best.is_none_or(|b| iou > b.0)
                            {
                                best = Some((iou, cid));
                            }
                        }
                    }
                }
                match best {
                    Some((iou, cid)) if iou >= MIN_TARGET_IOU => {
                        if let Some(phi) = stage.candidate_features(cid) {
                            targets.push((g, phi));
                            used += 1;
                        } else {
                            skipped += 1;
                        }
                    }
                    _ => skipped += 1,
                }
            }
            for n in &mut near {
                // Keep the max IoU per candidate.
                n.sort_by(|a, b| a.0.cmp(&b.0).then(b.1.total_cmp(&a.1)));
                n.dedup_by_key(|e| e.0);
            }
            if !targets.is_empty() {
                kept.push(TrainFrame {
                    id: id.clone(),
                    points: f.points,
                    plane: f.plane,
                    camera,
                    near,
                    targets,
                });
            }
        }
        let total = stage.candidate_id(0, stage.grids().dims().nx, 0);
        Ok(Self {
            stage,
            frames: kept,
            near_mask: vec![false; total],
            negatives: 1,
            heap: std::collections::BinaryHeap::new(),
            skipped,
            used,
        })
    }

    pub fn frame_ids(&self) -> Vec<String> {
        self.frames.iter().map(|f| f.id.clone()).collect()
    }
}

impl Problem for KittiProblem {
    fn examples(&self) -> usize {
        self.frames.len()
    }

    fn oracle(&mut self, i: usize, w: &[Weights], out: &mut Vec<Pair>) -> Result<(), Error> {
        let f = &self.frames[i];
        for (g, wg) in w.iter().enumerate() {
            self.stage.set_weights(g, *wg);
        }
        self.stage.score(&f.points, f.plane, f.camera)?;
        for g in 0..self.stage.groups() {
            if !f.targets.iter().any(|t| t.0 == g) {
                continue;
            }
            for &(id, _) in &f.near[g] {
                if let Some(m) = self.near_mask.get_mut(id as usize) {
                    *m = true;
                }
            }
            // The `negatives` most violating y of argmax_y [Delta(y) - E(y)] (far candidates have
            // Delta = 1): a bounded min-heap on the violation.
            let m = self.negatives.max(1);
            let heap = &mut self.heap;
            heap.clear();
            let mut offer = |v: f32, id: usize, loss: f32| {
                let key = ordered(v);
                if heap.len() < m {
                    heap.push(std::cmp::Reverse((key, id as u32, loss.to_bits())));
                } else if heap.peek().is_some_and(|r| key > r.0.0) {
                    heap.pop();
                    heap.push(std::cmp::Reverse((key, id as u32, loss.to_bits())));
                }
            };
            let mask = &self.near_mask;
            self.stage.for_each_candidate(g, |id, e| {
                if !mask[id] {
                    offer(1.0 - e, id, 1.0);
                }
            });
            for &(id, iou) in &f.near[g] {
                let e = self.stage.energy_of(id as usize);
                if e < f32::INFINITY {
                    offer(1.0 - iou - e, id as usize, 1.0 - iou);
                }
            }
            for &(id, _) in &f.near[g] {
                if let Some(m) = self.near_mask.get_mut(id as usize) {
                    *m = false;
                }
            }
            for std::cmp::Reverse((_, hat, loss)) in self.heap.drain() {
                let Some(phi_hat) = self.stage.candidate_features(hat as usize) else {
                    continue;
                };
                let loss = f32::from_bits(loss);
                for t in f.targets.iter().filter(|t| t.0 == g) {
                    out.push(Pair {
                        group: g,
                        phi_gt: t.1,
                        phi_hat,
                        loss_hat: loss,
                    });
                }
            }
        }
        Ok(())
    }
}

/// Order-preserving map of an f32 onto u32.
fn ordered(v: f32) -> u32 {
    let b = v.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

#[derive(clap::Args, Debug)]
pub struct WeightsArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Cloud of the training frames (stereo: the 58 train-split stereo frames; lidar: every train-split
    /// frame with velodyne). Hybrid shares the LIDAR weights.
    #[arg(long, value_enum, default_value = "lidar")]
    pub mode: Mode,
    /// Class-dependent weights (one vector per class) or the class-independent variant.
    #[arg(long, value_enum, default_value = "class-dependent")]
    pub variant: crate::cli::VariantArg,
    #[arg(long, default_value_t = 12)]
    pub epochs: usize,
    /// `C` of the SSVM objective.
    #[arg(long, default_value_t = 10.0)]
    pub c: f32,
    #[arg(long, default_value_t = 0.5)]
    pub eta0: f32,
    /// At most this many frames (0 = all).
    #[arg(long, default_value_t = 0)]
    pub max_frames: usize,
    /// Most violating candidates per frame and class used as constraints in each step (1 = the
    /// classic single most violated constraint).
    #[arg(long, default_value_t = 64)]
    pub negatives: usize,
}

/// `prop3d train weights`; `frames` gives the clouds and planes of `args.mode` (the pipeline's own:
/// `prop3d-pipeline`).
pub fn train_weights(args: &WeightsArgs, frames: &mut dyn FrameSource) -> Result<()> {
    let p = args.data.resolve()?;
    let labels = split_labels(&p)?;
    let variant: Variant = args.variant.into();
    let cloud = crate::daemon::cloud_kind(args.mode);
    let layout = prop3d_kitti::ObjectLayout::new(&p.frames);
    let mut ids: Vec<String> = split_lidar_frames(&p)?;
    if args.mode != Mode::Lidar {
        ids.retain(|id| layout.image_3(id).is_file());
    }
    if args.max_frames > 0 {
        ids.truncate(args.max_frames);
    }
    if ids.is_empty() {
        bail!(
            "no training frames for mode {:?} in {}",
            args.mode,
            p.frames.display()
        );
    }
    let wpath = p.out.join(cloud.weights_file());
    let mut wfile = if wpath.exists() {
        WeightsFile::load(&wpath)?
    } else {
        WeightsFile::initial()
    };
    let model = ProposalModel::from_files(
        &TemplatesFile::load(&p.out.join(TEMPLATES_FILE))?,
        &PriorsFile::load(&p.out.join(PRIORS_FILE))?,
        &WeightsFile::initial(),
        variant,
    );
    // The grid as the pipeline builds it for this mode's cloud (the LIDAR beam fill included).
    let stage = ProposalStage::new(
        crate::daemon::ProposalsSection::default().stage_config_for(cloud),
        &model,
        1242,
        376,
    )?;
    let t0 = std::time::Instant::now();
    let mut problem =
        KittiProblem::new(stage, frames, args.mode, &p.frames, &ids, &labels, variant)?;
    problem.negatives = args.negatives;
    println!(
        "{} frames ({} with targets), {} targets, {} ground-truth boxes skipped, prepared in {:.1} s",
        ids.len(),
        problem.examples(),
        problem.used,
        problem.skipped,
        t0.elapsed().as_secs_f64()
    );
    let w0: Vec<Weights> = model
        .groups
        .iter()
        .map(|_| WeightsFile::initial().car)
        .collect();
    let cfg = SsvmConfig {
        c: args.c,
        epochs: args.epochs,
        eta0: args.eta0,
        seed: 1,
    };
    let (w, hist) = ssvm::train(&mut problem, &w0, &cfg)?;
    for (e, h) in hist.iter().enumerate() {
        println!(
            "epoch {e}: objective {:.4}, mean hinge {:.4}, violated {:.1} %, {} pairs",
            h.objective,
            h.mean_hinge,
            100.0 * h.violated,
            h.pairs
        );
    }
    match variant {
        Variant::ClassDependent => {
            for (c, wc) in w.iter().enumerate().take(3) {
                *wfile.class_mut(c) = *wc;
            }
        }
        Variant::ClassIndependent => wfile.joint = w[0],
    }
    std::fs::create_dir_all(&p.out)?;
    write_toml(&wpath, &wfile)?;
    let card_path = wpath.with_extension("md");
    let mut card = if card_path.exists() {
        std::fs::read_to_string(&card_path)?
    } else {
        format!(
            "# {}\n\nEnergy weights `[w_pcd, w_fs, w_ht, w_ht_contr]` of the 3DOP proposal energy (paper \
             Sec. 3.3.2), learned by a structured SVM (stochastic subgradient) with the 3D-IoU task loss \
             `1 - max_j IoU3D(y, y_j)`; targets = the best-overlapping candidate of each ground-truth box \
             (IoU >= {MIN_TARGET_IOU}).\n",
            cloud.weights_file()
        )
    };
    let _ = writeln!(
        card,
        "\n## {:?} weights, `prop3d train weights --mode {:?} --variant {:?} --epochs {} --c {} --negatives {}` (commit {})\n",
        variant,
        args.mode,
        args.variant,
        args.epochs,
        args.c,
        args.negatives,
        git_rev()
    );
    let _ = writeln!(
        card,
        "- Data: {} train-split frames of `{}` with {} clouds ({} with targets; {} targets, {} boxes \
         skipped); labels `{}`; clouds and planes as the pipeline computes them (`prop3d-pipeline`: the \
         depth and ground stages' processors, `[depth]` and `[ground]` of {}).",
        ids.len(),
        p.split.display(),
        match cloud {
            crate::model::CloudKind::Stereo => "stereo (SGM)",
            crate::model::CloudKind::Lidar => "LIDAR",
        },
        problem.examples(),
        problem.used,
        problem.skipped,
        p.labels.display(),
        args.data
            .config
            .as_ref()
            .map_or("the defaults".to_owned(), |c| format!("`{}`", c.display()))
    );
    if let (Some(a), Some(b)) = (hist.first(), hist.last()) {
        let _ = writeln!(
            card,
            "- Objective {:.4} -> {:.4}, mean hinge {:.4} -> {:.4} over {} epochs.",
            a.objective, b.objective, a.mean_hinge, b.mean_hinge, args.epochs
        );
    }
    for (g, wg) in w.iter().enumerate() {
        let _ = writeln!(
            card,
            "- {}: [{:.4}, {:.4}, {:.4}, {:.4}]",
            model.groups[g].name, wg[0], wg[1], wg[2], wg[3]
        );
    }
    std::fs::write(&card_path, &card)?;
    println!("wrote {} and {}", wpath.display(), card_path.display());
    Ok(())
}

/// Writes the initial (untrained) weights file if none exists, so the stage can run before learning.
pub fn ensure_weights(dir: &Path) -> Result<()> {
    for cloud in [
        crate::model::CloudKind::Stereo,
        crate::model::CloudKind::Lidar,
    ] {
        let path = dir.join(cloud.weights_file());
        if !path.exists() {
            write_toml(&path, &WeightsFile::initial())?;
        }
    }
    Ok(())
}
