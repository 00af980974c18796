//! `prop3d train templates | priors | weights`: the learned files of the proposal model, from the train
//! split only (`ImageSets_3DOP/train.txt`).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prop3d_ground::estimator::Mode;
use prop3d_kitti::Object;

use crate::grid::RoadPlane;
use crate::model::{
    CLASS_NAMES, PRIORS_FILE, PriorsFile, TEMPLATES_FILE, TemplatesFile, default_model_dir,
    write_toml,
};
use crate::offline::{FrameLoader, PlaneSource};
use crate::priors::{gaussian_mle, height_above, height_prior};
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
    let _ = writeln!(card, "- Made by: `prop3d train templates` at commit {}.", git_rev());
    let _ = writeln!(card, "\n| set | class | h | w | l | cluster size |\n|---|---|---|---|---|---|");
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
    let _ = writeln!(card, "\nResulting recall: see docs/evaluation.md, \"Proposals\".");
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

/// `prop3d train priors`.
pub fn train_priors(args: &PriorsArgs) -> Result<()> {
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
    let mut loader = FrameLoader::new(Mode::Lidar, PlaneSource::Estimate, None);
    let mut dist = Vec::new();
    let mut used = 0;
    for id in &ids {
        let f = loader.load(&p.frames, id)?;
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
         was valid (plane = the pipeline's own estimate, not planes/*.txt).",
        dist.len(),
        used,
        ids.len()
    );
    let _ = writeln!(card, "- Made by: `prop3d train priors` at commit {}.\n", git_rev());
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
    let _ = writeln!(card, "\nResulting recall: see docs/evaluation.md, \"Proposals\".");
    std::fs::write(p.out.join("proposals-priors-v1.md"), &card)?;
    print!("{card}");
    println!("wrote {}", path.display());
    Ok(())
}

/// Writes the initial (untrained) weights file if none exists, so the stage can run before learning.
pub fn ensure_weights(dir: &Path) -> Result<()> {
    let path = dir.join(crate::model::WEIGHTS_FILE);
    if !path.exists() {
        write_toml(&path, &crate::model::WeightsFile::initial())?;
    }
    Ok(())
}
