//! Criterion benches of the proposal stage on a real KITTI frame (000001, LIDAR cloud cropped to the
//! image, plane from planes/000001.txt so that the bench measures this stage alone):
//! grids + accumulators, + scoring, and the whole stage (grids, scoring, ranking, NMS; K = 2000 per class).
//!
//! `cargo bench -p prop3d-proposals --bench stage`

use std::path::PathBuf;

use criterion::{Criterion, criterion_group, criterion_main};
use prop3d_frames::Proposal;
use prop3d_proposals::model::CloudKind;
use prop3d_proposals::offline::crop_to_image;
use prop3d_proposals::{Camera, ProposalModel, ProposalStage, StageConfig, Variant};

struct Frame {
    points: Vec<[f32; 4]>,
    plane: [f32; 4],
    camera: Camera,
}

fn load(id: &str) -> Option<Frame> {
    let root: PathBuf = prop3d_kitti::kitti_root()?.join("object/training");
    let layout = prop3d_kitti::ObjectLayout::new(&root);
    let calib = prop3d_kitti::read_object_calib(&layout.calib(id)).ok()?;
    let velo = prop3d_kitti::read_velodyne(&layout.velodyne(id)).ok()?;
    let mut rect = vec![[0f32; 4]; velo.len()];
    calib.velo_points_to_rect(&velo, &mut rect);
    let (w, h) = (1242, 375);
    let points = crop_to_image(&calib, &rect, w, h);
    let p = prop3d_kitti::read_plane(&layout.planes(id)).ok()?;
    let camera = Camera::new(&calib.to_arrays().0, w, h).ok()?;
    Some(Frame {
        points,
        plane: p.map(|v| v as f32),
        camera,
    })
}

fn bench(c: &mut Criterion) {
    let Some(f) = load("000001") else {
        eprintln!("shared/data/kitti not found: skipping the proposal benches");
        return;
    };
    let dir = prop3d_proposals::model::default_model_dir();
    for variant in [Variant::ClassDependent, Variant::ClassIndependent] {
        let Ok(model) = ProposalModel::load(&dir, variant, CloudKind::Lidar) else {
            eprintln!("no model in {}: skipping", dir.display());
            return;
        };
        let cfg = StageConfig {
            variant,
            ..StageConfig::default()
        };
        let Ok(mut stage) = ProposalStage::new(cfg, &model, 1242, 376) else {
            return;
        };
        let mut out = vec![Proposal::default(); stage.max_output()];
        let name = match variant {
            Variant::ClassDependent => "class-dependent",
            Variant::ClassIndependent => "class-independent",
        };
        let mut g = c.benchmark_group(format!("proposals/{name}"));
        g.sample_size(20);
        g.bench_function("score (grids + accumulators + energies)", |b| {
            b.iter(|| stage.score(&f.points, f.plane, f.camera).map(|s| s.scored))
        });
        g.bench_function("stage (grids + scoring + ranking + NMS, K=2000)", |b| {
            b.iter(|| {
                stage
                    .process(&f.points, f.plane, f.camera, &mut out)
                    .map(|r| r.0)
            })
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
