//! Criterion benches of the scoring stage on the bundled KITTI frame (000107, 1242x375): the whole
//! `Scorer::score` (image upscale, network, decode, NMS) against the number of proposals N and the
//! upscale factor, with the shipped model (deploy/models/scoring-rgb-v1.onnx; the tiny test model when
//! it is absent, which measures only the plumbing).
//!
//! `cargo bench -p prop3d-scoring --bench scoring` (ONNX Runtime from scripts/setup-ort)

use std::path::{Path, PathBuf};

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use prop3d_frames::{Calib, Proposal};
use prop3d_geometry::Box3d;
use prop3d_scoring::{FrameInput, Scorer, ScoringParams};

struct Frame {
    pixels: Vec<u8>,
    width: u32,
    height: u32,
    calib: Calib,
    proposals: Vec<Proposal>,
}

/// `n` car-sized boxes on the road plane (y = 1.65 m), spread over 5-60 m and the field of view, in
/// three class groups like the proposal stage's output.
fn frame(n: usize) -> Frame {
    let dir =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/sample/kitti/object/training");
    let img = prop3d_kitti::read_png(&dir.join("image_2/000107.png")).expect("image");
    let cal = prop3d_kitti::read_object_calib(&dir.join("calib/000107.txt")).expect("calib");
    let (p2, p3, r0_rect, tr_velo_to_cam) = cal.to_arrays();
    let sizes = [[1.5, 1.6, 3.9], [1.75, 0.6, 0.8], [1.7, 0.6, 1.75]];
    let mut proposals = Vec::with_capacity(n);
    let mut i = 0usize;
    while proposals.len() < n {
        let class = (proposals.len() * 3 / n) as u32;
        let z = 5.0 + (i % 56) as f64;
        let x = ((i / 56) % 21) as f64 - 10.0;
        let yaw = if i.is_multiple_of(2) {
            0.0
        } else {
            std::f64::consts::FRAC_PI_2
        };
        i += 1;
        let s = sizes[class as usize];
        let b = Box3d::new([x * z / 20.0, 1.65, z], s[0], s[1], s[2], yaw);
        let Some(bb) = b.project_to_image(&cal, img.width, img.height) else {
            continue;
        };
        proposals.push(Proposal {
            class,
            template: 0,
            location: b.location.map(|v| v as f32),
            size: s.map(|v| v as f32),
            yaw: yaw as f32,
            energy: -(i as f32),
            bbox2d: bb.to_f32(),
        });
    }
    Frame {
        pixels: img.data,
        width: img.width,
        height: img.height,
        calib: Calib {
            p2,
            p3,
            r0_rect,
            tr_velo_to_cam,
        },
        proposals,
    }
}

fn model() -> PathBuf {
    match prop3d_config::find_model(prop3d_scoring::daemon::DEFAULT_MODEL) {
        Some(shipped) => shipped,
        None => {
            eprintln!(
                "deploy/models/scoring-rgb-v1.onnx is absent: benchmarking the tiny test model"
            );
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/tiny-rgb.onnx")
        }
    }
}

fn bench(c: &mut Criterion) {
    let model = model();
    let mut g = c.benchmark_group("scoring");
    g.sample_size(10);
    for (n, scale) in [
        (100, 1.5),
        (300, 1.5),
        (1000, 1.5),
        (2000, 1.5),
        (300, 1.0),
        (300, 2.0),
    ] {
        let f = frame(n);
        let params = ScoringParams {
            top_n: n,
            upscale: scale,
            ..ScoringParams::default()
        };
        let mut s = Scorer::load(&model, &params, None).expect("model");
        let input = FrameInput {
            pixels: &f.pixels,
            width: f.width,
            height: f.height,
            channels: 3,
            calib: &f.calib,
            disparity: None,
            plane: None,
            lidar_points: None,
        };
        let mut out = Vec::new();
        g.bench_with_input(
            BenchmarkId::new(format!("score_x{scale}"), n),
            &n,
            |b, _| b.iter(|| s.score(&input, &f.proposals, &mut out).expect("score")),
        );
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
