//! Why an object is or is not recalled by the 3D proposals, object by object and mode by mode (issue
//! "fidelity", part 1: LIDAR and hybrid recall below stereo). For each ground-truth object of the given
//! frames it runs the pipeline's own depth, ground and proposal processors (as `prop3d proposals`) and
//! writes one TSV row:
//!
//! - `range_m`, `points`: bird's-eye distance, and the cloud's points inside the ground-truth box (the
//!   stage's input cloud: stereo points, or the LIDAR sweep in LIDAR and hybrid modes);
//! - `best_out_iou`: the best 3D IoU among the stage's output (top K per class after NMS); recalled when
//!   >= 0.25;
//! - `oracle_iou`: the best 3D IoU among every candidate the stage scored (the grid's reach), its
//!   `oracle_rank` (how many candidates of the class have a lower energy) and its four potentials
//!   `phi0..phi3` (point density, free space, height prior, height contrast);
//! - `gap0..gap3`: `w_i * (phi_i(oracle) - mean phi_i(top K))`: the terms that push the oracle candidate
//!   behind the candidates the stage kept (the largest positive gap is the term that fails).
//!
//! `cargo run --release -p prop3d-pipeline --example proposal_diagnostics -- --ids LIST
//! [--modes stereo,lidar,hybrid] [--data DIR] [--out FILE.tsv] [--beam-fill-deg D]` (D replaces `[proposals.grid]
//! beam_fill_deg`, 0.4 by default, for the LIDAR cloud of LIDAR and hybrid modes; 0 turns it off), then a summary per mode and range bin on
//! stdout. Use train-split frames (`ImageSets_3DOP/train.txt`): choices are made there.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use prop3d_config::InputMode;
use prop3d_frames::Proposal;
use prop3d_geometry::{Box3d, box3d_iou};
use prop3d_kitti::eval::detection::{Class, Difficulty, gt_flag};
use prop3d_pipeline::{OfflineFrames, PlaneSource, Sections};
use prop3d_proposals::daemon::ProposalsSection;
use prop3d_proposals::offline::FrameSource;
use prop3d_proposals::{ProposalModel, ProposalStage, Variant};

struct Row {
    mode: InputMode,
    class: Class,
    range: f64,
    points: usize,
    best_out: f64,
    oracle: f64,
    rank: usize,
    gap: [f32; 4],
}

fn parse_mode(s: &str) -> anyhow::Result<InputMode> {
    Ok(match s {
        "stereo" => InputMode::Stereo,
        "lidar" => InputMode::Lidar,
        "hybrid" => InputMode::Hybrid,
        m => anyhow::bail!("--modes: {m} is not stereo, lidar or hybrid"),
    })
}

/// Points of `cloud` (rectified camera frame) inside KITTI box `b` (bottom centre, y down).
fn points_in(cloud: &[[f32; 4]], b: &Box3d) -> usize {
    let (c, s) = (b.rotation_y.cos(), b.rotation_y.sin());
    cloud
        .iter()
        .filter(|p| {
            let (dx, dy, dz) = (
                p[0] as f64 - b.location[0],
                p[1] as f64 - b.location[1],
                p[2] as f64 - b.location[2],
            );
            // Into the box's frame: x along its length.
            let u = c * dx - s * dz;
            let v = s * dx + c * dz;
            u.abs() <= b.l / 2.0 && v.abs() <= b.w / 2.0 && dy <= 0.0 && dy >= -b.h
        })
        .count()
}

fn to_box(location: [f32; 3], size: [f32; 3], yaw: f32) -> Box3d {
    Box3d::new(
        [location[0] as f64, location[1] as f64, location[2] as f64],
        size[0] as f64,
        size[1] as f64,
        size[2] as f64,
        yaw as f64,
    )
}

fn main() -> anyhow::Result<()> {
    let mut ids_path = None;
    let mut modes = vec![InputMode::Stereo, InputMode::Lidar, InputMode::Hybrid];
    let mut data: Option<PathBuf> = None;
    let mut out: Option<PathBuf> = None;
    let mut beam_fill: Option<f32> = None;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--ids" => ids_path = Some(PathBuf::from(value()?)),
            "--modes" => {
                modes = value()?
                    .split(',')
                    .map(parse_mode)
                    .collect::<anyhow::Result<_>>()?
            }
            "--data" => data = Some(value()?.into()),
            "--out" => out = Some(value()?.into()),
            "--beam-fill-deg" => beam_fill = Some(value()?.parse().context("--beam-fill-deg")?),
            f => anyhow::bail!("unknown option {f}"),
        }
    }
    let ids_path = ids_path.context("--ids LIST is needed")?;
    let ids = prop3d_kitti::read_id_list(&ids_path)?;
    let kitti = prop3d_kitti::kitti_root().context("no ../shared/data/kitti")?;
    let root = data.unwrap_or_else(|| kitti.join("object/training"));
    let labels =
        prop3d_kitti::read_labels_all(&kitti.join("object/labels_carpedcyc_all_training.txt"))?;
    let mut rows = Vec::new();
    for &mode in &modes {
        let cloud = prop3d_proposals::daemon::cloud_kind(mode);
        let model = ProposalModel::load(
            &prop3d_proposals::model::default_model_dir(),
            Variant::ClassDependent,
            cloud,
        )?;
        // The stage as the pipeline configures it for this mode's cloud, unless --beam-fill-deg says.
        let mut cfg = ProposalsSection::default().stage_config_for(cloud);
        if let (Some(b), true) = (beam_fill, mode != InputMode::Stereo) {
            cfg.grid.beam_fill_deg = b;
        }
        let k = cfg.k;
        let mut stage = ProposalStage::new(cfg, &model, 1242, 376)?;
        let mut frames = OfflineFrames::new(Sections::default(), PlaneSource::Estimate);
        let mut props = vec![Proposal::default(); stage.max_output()];
        for id in &ids {
            let f = frames
                .load(&root, id, mode)
                .with_context(|| format!("{id} ({mode:?})"))?;
            let (n, _) = stage.process(&f.points, f.plane, f.camera, &mut props)?;
            let out_boxes: Vec<(u32, Box3d)> = props[..n]
                .iter()
                .map(|p| (p.class, to_box(p.location, p.size, p.yaw)))
                .collect();
            // Every scored candidate of each class: energies (sorted, for ranks), boxes near objects.
            let gts: Vec<(usize, Class, Box3d)> = labels
                .get(id)
                .into_iter()
                .flatten()
                .filter_map(|o| {
                    let class = o.kind.class_index()?;
                    let c = Class::ALL[class as usize];
                    (gt_flag(o, c, Difficulty::Moderate) == 0).then_some((
                        class as usize,
                        c,
                        o.box3d,
                    ))
                })
                .collect();
            for g in 0..stage.groups() {
                let mine: Vec<&(usize, Class, Box3d)> = gts.iter().filter(|t| t.0 == g).collect();
                if mine.is_empty() {
                    continue;
                }
                let mut energies = Vec::new();
                let mut best = vec![(0.0f64, usize::MAX, f32::INFINITY); mine.len()];
                stage.for_each_candidate(g, |cid, e| {
                    energies.push(e);
                    let Some(cb) = stage.candidate_box(cid) else {
                        return;
                    };
                    for (t, gt) in mine.iter().enumerate() {
                        let (dx, dz) = (
                            cb.location[0] as f64 - gt.2.location[0],
                            cb.location[2] as f64 - gt.2.location[2],
                        );
                        if dx * dx + dz * dz > 4.0 {
                            continue;
                        }
                        let iou = box3d_iou(&to_box(cb.location, cb.size, cb.yaw), &gt.2);
                        if iou > best[t].0 {
                            best[t] = (iou, cid, e);
                        }
                    }
                });
                energies.sort_by(f32::total_cmp);
                // Mean potentials of the K lowest-energy candidates (what the stage ranks first).
                let cut = energies
                    .get(k.min(energies.len()).saturating_sub(1))
                    .copied();
                let mut mean = [0.0f64; 4];
                let mut n_top = 0usize;
                if let Some(cut) = cut {
                    stage.for_each_candidate(g, |cid, e| {
                        if e <= cut
                            && let Some(phi) = stage.candidate_features(cid)
                        {
                            for (m, p) in mean.iter_mut().zip(phi) {
                                *m += p as f64;
                            }
                            n_top += 1;
                        }
                    });
                }
                let w = model.groups[g].weights;
                for (t, gt) in mine.iter().enumerate() {
                    let (oracle, cid, e) = best[t];
                    let phi = if cid == usize::MAX {
                        None
                    } else {
                        stage.candidate_features(cid)
                    };
                    let gap = match phi {
                        Some(phi) if n_top > 0 => {
                            [0, 1, 2, 3].map(|i| w[i] * (phi[i] - (mean[i] / n_top as f64) as f32))
                        }
                        _ => [f32::NAN; 4],
                    };
                    let best_out = out_boxes
                        .iter()
                        .filter(|(c, _)| *c as usize == g)
                        .map(|(_, b)| box3d_iou(b, &gt.2))
                        .fold(0.0, f64::max);
                    let b = &gt.2;
                    rows.push(Row {
                        mode,
                        class: gt.1,
                        range: (b.location[0].powi(2) + b.location[2].powi(2)).sqrt(),
                        points: points_in(&f.points, b),
                        best_out,
                        oracle,
                        rank: energies.partition_point(|&x| x < e),
                        gap,
                    });
                }
            }
        }
    }
    let mut tsv = String::from(
        "mode\tclass\trange_m\tpoints\tbest_out_iou\toracle_iou\toracle_rank\tgap0\tgap1\tgap2\tgap3\n",
    );
    for r in &rows {
        let _ = writeln!(
            tsv,
            "{:?}\t{}\t{:.1}\t{}\t{:.3}\t{:.3}\t{}\t{:.4}\t{:.4}\t{:.4}\t{:.4}",
            r.mode,
            r.class.key(),
            r.range,
            r.points,
            r.best_out,
            r.oracle,
            r.rank,
            r.gap[0],
            r.gap[1],
            r.gap[2],
            r.gap[3]
        );
    }
    if let Some(p) = &out {
        std::fs::write(p, &tsv).with_context(|| format!("writing {}", p.display()))?;
    }
    // Summary: Cars, Moderate, per mode and range bin.
    println!(
        "Car, Moderate, K = 2000 per class: recalled (IoU >= 0.25 in the output) / reachable (some scored candidate has IoU >= 0.25) / n; median points in the box; median rank of the best candidate; mean gaps of the missed but reachable"
    );
    for &mode in &modes {
        for (lo, hi) in [
            (0.0, 20.0),
            (20.0, 30.0),
            (30.0, 40.0),
            (40.0, 1e9),
            (0.0, 1e9),
        ] {
            let sel: Vec<&Row> = rows
                .iter()
                .filter(|r| {
                    r.mode == mode && r.class == Class::Car && r.range >= lo && r.range < hi
                })
                .collect();
            if sel.is_empty() {
                continue;
            }
            let median = |mut v: Vec<usize>| {
                v.sort_unstable();
                v[v.len() / 2]
            };
            let recalled = sel.iter().filter(|r| r.best_out >= 0.25).count();
            let reach = sel.iter().filter(|r| r.oracle >= 0.25).count();
            let missed: Vec<&&Row> = sel
                .iter()
                .filter(|r| r.best_out < 0.25 && r.oracle >= 0.25 && r.gap[0].is_finite())
                .collect();
            let mut gaps = [0.0f32; 4];
            for r in &missed {
                for (g, v) in gaps.iter_mut().zip(r.gap) {
                    *g += v / missed.len() as f32;
                }
            }
            println!(
                "{mode:?}\t{lo:>3.0}-{}\trecalled {recalled} / reachable {reach} / n {}\tpoints {}\trank {}\tgaps of {} missed: {:.3} {:.3} {:.3} {:.3}",
                if hi > 1e8 {
                    "inf".to_string()
                } else {
                    format!("{hi:.0} m")
                },
                sel.len(),
                median(sel.iter().map(|r| r.points).collect()),
                median(sel.iter().map(|r| r.rank).collect()),
                missed.len(),
                gaps[0],
                gaps[1],
                gaps[2],
                gaps[3]
            );
        }
    }
    Ok(())
}
