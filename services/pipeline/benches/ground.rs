//! Ground stage per-frame cost at 1242x375 (the first stereo2015 val frame, its depth frame by the depth
//! stage's processor): superpixels + features + MLP + RANSAC fit together (`process_stereo`), and its
//! parts.
//!
//! `cargo bench -p prop3d-pipeline --bench ground`

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use prop3d_config::InputMode;
use prop3d_ground::cli::load_model;
use prop3d_ground::data::{self, DepthFrames};
use prop3d_ground::{GroundConfig, GroundEstimator};
use prop3d_pipeline::{OfflineFrames, PlaneSource, Sections};

fn bench(c: &mut Criterion) {
    let Some(kitti) = prop3d_kitti::kitti_root() else {
        eprintln!("shared/data/kitti not found: skipping the ground benches");
        return;
    };
    let obj = kitti.join("object/training");
    let Some((id, _)) = data::stereo_frames(&kitti)
        .ok()
        .and_then(|f| f.into_iter().find(|(_, s)| s == "val"))
    else {
        return;
    };
    let mut frames = OfflineFrames::new(Sections::default(), PlaneSource::Estimate);
    let frame = match frames.depth_frame(&obj, &id, InputMode::Hybrid, None) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("frame {id}: {e:#}");
            return;
        }
    };
    let (Ok(mlp), Ok(cam), Ok(input), Ok(lidar)) = (
        load_model(None),
        frame.camera(),
        frame.stereo_input(),
        frame.lidar_points(),
    ) else {
        eprintln!("no model, camera or depth frame: skipping");
        return;
    };
    let (w, h) = frame.size();
    let Ok(mut est) = GroundEstimator::new(GroundConfig::default(), mlp, w, h) else {
        return;
    };
    let mut g = c.benchmark_group(format!("ground_{w}x{h}"));
    g.throughput(Throughput::Elements((w * h) as u64));
    g.bench_function("stereo_total", |b| {
        b.iter(|| est.process_stereo(1, &input, &cam))
    });
    g.bench_function("superpixels_features", |b| {
        b.iter(|| est.compute_features(&input, &cam))
    });
    g.bench_function("hybrid_total", |b| {
        b.iter(|| est.process_hybrid(1, &input, &cam, lidar))
    });
    g.bench_function("lidar_total", |b| b.iter(|| est.process_lidar(1, lidar)));
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = bench
}
criterion_main!(benches);
