//! Ground stage per-frame cost at 1242x375 (KITTI object 000107... the first stereo2015 val frame):
//! superpixels + features + MLP + RANSAC fit together (`process_stereo`), and its parts.
//!
//! `cargo bench -p prop3d-ground --bench ground`

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use prop3d_ground::cli::load_model;
use prop3d_ground::data::{self, StereoDepth};
use prop3d_ground::{GroundConfig, StereoInput};

fn bench(c: &mut Criterion) {
    let Some(kitti) = prop3d_kitti::kitti_root() else {
        eprintln!("shared/data/kitti not found: skipping the ground benches");
        return;
    };
    let obj = kitti.join("object/training");
    let (id, _) = match data::stereo_frames(&kitti)
        .ok()
        .and_then(|f| f.into_iter().find(|(_, s)| s == "val"))
    {
        Some(f) => f,
        None => return,
    };
    let frame = match data::load_frame(&obj, &id, true, true) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("frame {id}: {e:#}");
            return;
        }
    };
    let (Ok(mlp), Ok(cam)) = (load_model(None), frame.camera()) else {
        eprintln!("no model or camera: skipping");
        return;
    };
    let mut sgm: Option<StereoDepth> = None;
    let Ok(disp) = data::stereo_disparity(&frame, &mut sgm).map(<[f32]>::to_vec) else {
        return;
    };
    let lidar = frame.lidar_rect.clone().unwrap_or_default();
    let Ok(mut est) = data::estimator_for(GroundConfig::default(), mlp, &frame) else {
        return;
    };
    let input = StereoInput {
        image: &frame.left_rgb,
        channels: 3,
        disparity: Some(&disp),
    };
    let mut g = c.benchmark_group(format!("ground_{}x{}", frame.width, frame.height));
    g.throughput(Throughput::Elements((frame.width * frame.height) as u64));
    g.bench_function("stereo_total", |b| {
        b.iter(|| est.process_stereo(1, &input, &cam))
    });
    g.bench_function("superpixels_features", |b| {
        b.iter(|| est.compute_features(&input, &cam))
    });
    g.bench_function("hybrid_total", |b| {
        b.iter(|| est.process_hybrid(1, &input, &cam, &lidar))
    });
    g.bench_function("lidar_total", |b| b.iter(|| est.process_lidar(1, &lidar)));
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = bench
}
criterion_main!(benches);
