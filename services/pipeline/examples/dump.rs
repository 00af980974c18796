//! Regression dump of the proposal stage's exact output: every proposal of every frame with its floats as
//! bit patterns, so that two builds can be compared with `cmp` (the KITTI text files round the floats).
//! The clouds, planes and cameras (the pipeline's: depth and ground stages' processors) are cached on
//! first use (`CACHE/ID.<mode>.bin`), so that a change in another stage (stereo depth, ground) does not
//! show up as a change here; an empty CACHE shows the whole pipeline's change.
//!
//! `cargo run --release -p prop3d-pipeline --example dump -- MODE IDS CACHE OUT [class-independent]`
//! (MODE: lidar or stereo; IDS: a file of frame ids; OUT: `OUT/ID.txt`, one proposal per line).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use prop3d_config::InputMode as Mode;
use prop3d_frames::Proposal;
use prop3d_pipeline::{OfflineFrames, PlaneSource, Sections};
use prop3d_proposals::daemon::cloud_kind;
use prop3d_proposals::offline::FrameSource;
use prop3d_proposals::{Camera, ProposalModel, ProposalStage, StageConfig, Variant};

struct Cached {
    p2: [f64; 12],
    width: u32,
    height: u32,
    plane: [f32; 4],
    points: Vec<[f32; 4]>,
}

fn load_cached(path: &Path) -> Option<Cached> {
    let b = std::fs::read(path).ok()?;
    let f64_at = |o: usize| f64::from_le_bytes(b[o..o + 8].try_into().unwrap_or([0; 8]));
    let f32_at = |o: usize| f32::from_le_bytes(b[o..o + 4].try_into().unwrap_or([0; 4]));
    let u32_at = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().unwrap_or([0; 4]));
    if b.len() < 96 + 8 + 16 + 4 {
        return None;
    }
    let mut p2 = [0f64; 12];
    for (i, v) in p2.iter_mut().enumerate() {
        *v = f64_at(i * 8);
    }
    let (width, height) = (u32_at(96), u32_at(100));
    let mut plane = [0f32; 4];
    for (i, v) in plane.iter_mut().enumerate() {
        *v = f32_at(104 + i * 4);
    }
    let n = u32_at(120) as usize;
    if b.len() != 124 + n * 16 {
        return None;
    }
    let points = (0..n)
        .map(|i| {
            let o = 124 + i * 16;
            [f32_at(o), f32_at(o + 4), f32_at(o + 8), f32_at(o + 12)]
        })
        .collect();
    Some(Cached {
        p2,
        width,
        height,
        plane,
        points,
    })
}

fn save_cached(path: &Path, c: &Cached) -> Result<()> {
    let mut b = Vec::with_capacity(124 + c.points.len() * 16);
    c.p2.iter().for_each(|v| b.extend(v.to_le_bytes()));
    b.extend(c.width.to_le_bytes());
    b.extend(c.height.to_le_bytes());
    c.plane.iter().for_each(|v| b.extend(v.to_le_bytes()));
    b.extend((c.points.len() as u32).to_le_bytes());
    c.points
        .iter()
        .for_each(|p| p.iter().for_each(|v| b.extend(v.to_le_bytes())));
    std::fs::write(path, b).with_context(|| format!("writing {}", path.display()))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() >= 5,
        "usage: dump MODE IDS CACHE OUT [class-independent]"
    );
    let mode = match args[1].as_str() {
        "lidar" => Mode::Lidar,
        "stereo" => Mode::Stereo,
        m => anyhow::bail!("mode {m}: lidar or stereo"),
    };
    let ids = prop3d_kitti::read_id_list(Path::new(&args[2]))?;
    let (cache, out_dir) = (Path::new(&args[3]), Path::new(&args[4]));
    let variant = if args.get(5).map(String::as_str) == Some("class-independent") {
        Variant::ClassIndependent
    } else {
        Variant::ClassDependent
    };
    std::fs::create_dir_all(cache)?;
    std::fs::create_dir_all(out_dir)?;
    let root = prop3d_kitti::kitti_root()
        .context("no kitti")?
        .join("object/training");
    let model = ProposalModel::load(
        &prop3d_proposals::model::default_model_dir(),
        variant,
        cloud_kind(mode),
    )?;
    let cfg = StageConfig {
        variant,
        ..StageConfig::default()
    };
    let mut stage = ProposalStage::new(cfg, &model, 1242, 376)?;
    let mut out = vec![Proposal::default(); stage.max_output()];
    let mut frames = OfflineFrames::new(Sections::default(), PlaneSource::Estimate);
    for id in &ids {
        let path = cache.join(format!("{id}.{}.bin", args[1]));
        let c = match load_cached(&path) {
            Some(c) => c,
            None => {
                let f = frames.load(&root, id, mode)?;
                let c = Cached {
                    p2: f.camera.p2.map(f64::from),
                    width: f.camera.width,
                    height: f.camera.height,
                    plane: f.plane,
                    points: f.points,
                };
                save_cached(&path, &c)?;
                c
            }
        };
        let cam = Camera::new(&c.p2, c.width, c.height)?;
        let (n, _) = stage.process(&c.points, c.plane, cam, &mut out)?;
        let mut text = String::new();
        for p in &out[..n] {
            let _ = write!(
                text,
                "{} {} {:08x}",
                p.class,
                p.template,
                p.energy.to_bits()
            );
            for v in p.location.iter().chain(&p.size).chain(&p.bbox2d) {
                let _ = write!(text, " {:08x}", v.to_bits());
            }
            let _ = writeln!(text, " {:08x}", p.yaw.to_bits());
        }
        std::fs::write(out_dir.join(format!("{id}.txt")), text)?;
    }
    println!("{} frames -> {}", ids.len(), out_dir.display());
    Ok(())
}
