//! Criterion benches of the scoring stage on the bundled KITTI frame (000107, 1242x375): the whole
//! `Scorer::score` (image upscale, network, decode, NMS) against the number of proposals N and the
//! upscale factor, with the shipped model (deploy/models/scoring-rgb-v1.backbone.onnx; the tiny test model when
//! it is absent, which measures only the plumbing).
//!
//! `cargo bench -p prop3d-scoring --bench scoring` (ONNX Runtime from scripts/setup-ort)

use std::path::{Path, PathBuf};

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use prop3d_scoring::{Scorer, ScoringParams};

#[path = "support/frame.rs"]
mod frame;
use frame::frame;

fn model() -> PathBuf {
    match prop3d_config::find_model(prop3d_scoring::daemon::DEFAULT_MODEL) {
        Some(shipped) => shipped,
        None => {
            eprintln!(
                "deploy/models/scoring-rgb-v1.backbone.onnx is absent: benchmarking the tiny test model"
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
        let input = f.input();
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
