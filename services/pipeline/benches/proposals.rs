//! Criterion benches of the proposal stage on a real KITTI frame (000001, the depth stage's LIDAR cloud,
//! plane from planes/000001.txt so that the bench measures this stage alone):
//! grids + accumulators, + scoring, and the whole stage (grids, scoring, ranking, NMS; K = 2000 per class).
//!
//! `cargo bench -p prop3d-pipeline --bench proposals`

use criterion::{Criterion, criterion_group, criterion_main};
use prop3d_config::InputMode;
use prop3d_frames::Proposal;
use prop3d_pipeline::{OfflineFrames, PlaneSource, Sections};
use prop3d_proposals::model::CloudKind;
use prop3d_proposals::offline::{FrameSource, LoadedFrame};
use prop3d_proposals::{ProposalModel, ProposalStage, StageConfig, Variant};

fn load(id: &str) -> Option<LoadedFrame> {
    let root = prop3d_kitti::kitti_root()?.join("object/training");
    OfflineFrames::new(Sections::default(), PlaneSource::File)
        .load(&root, id, InputMode::Lidar)
        .ok()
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
