//! IoU and projection throughput: `cargo bench -p prop3d-geometry --bench iou`.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use prop3d_geometry::{
    Box2d, Box3d, Calibration, bev_iou, box2d_iou, box3d_iou, box3d_iou_one_to_many,
};
use std::hint::black_box;

/// Deterministic pseudo-random boxes around a car-sized box at 20 m (half of them overlapping it).
fn boxes(n: usize) -> (Box3d, Vec<Box3d>) {
    let mut s = 12345u64;
    let mut r = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let a = Box3d::new([0.0, 1.6, 20.0], 1.5, 1.6, 3.9, 0.3);
    let v = (0..n)
        .map(|i| {
            let spread = if i % 2 == 0 { 2.0 } else { 30.0 };
            Box3d::new(
                [
                    spread * (r() - 0.5),
                    1.6 + 0.2 * (r() - 0.5),
                    20.0 + spread * (r() - 0.5),
                ],
                1.5,
                1.6,
                3.9,
                std::f64::consts::TAU * r(),
            )
        })
        .collect();
    (a, v)
}

fn bench(c: &mut Criterion) {
    let (a, bs) = boxes(2000);
    let mut g = c.benchmark_group("iou");
    g.throughput(Throughput::Elements(bs.len() as u64));
    g.bench_function("box3d_iou x2000", |b| {
        b.iter(|| bs.iter().map(|x| box3d_iou(black_box(&a), x)).sum::<f64>())
    });
    g.bench_function("bev_iou x2000", |b| {
        b.iter(|| bs.iter().map(|x| bev_iou(black_box(&a), x)).sum::<f64>())
    });
    let mut out = vec![0.0; bs.len()];
    g.bench_function("box3d_iou_one_to_many x2000", |b| {
        b.iter(|| {
            box3d_iou_one_to_many(black_box(&a), &bs, &mut out);
            out[0]
        })
    });
    let a2 = Box2d::new(100.0, 100.0, 200.0, 180.0);
    let b2: Vec<Box2d> = bs
        .iter()
        .map(|b| {
            Box2d::new(
                100.0 + b.location[0] * 10.0,
                100.0,
                200.0 + b.location[0] * 10.0,
                180.0,
            )
        })
        .collect();
    g.bench_function("box2d_iou x2000", |b| {
        b.iter(|| b2.iter().map(|x| box2d_iou(black_box(&a2), x)).sum::<f64>())
    });
    let p = [
        707.0493,
        0.0,
        604.0814,
        45.75831,
        0.0,
        707.0493,
        180.5066,
        -0.3454157,
        0.0,
        0.0,
        1.0,
        0.004981016,
    ];
    let q = [
        707.0493,
        0.0,
        604.0814,
        -334.1081,
        0.0,
        707.0493,
        180.5066,
        2.33066,
        0.0,
        0.0,
        1.0,
        0.003201153,
    ];
    let calib = Calibration::from_projections(&p, &q).expect("valid calibration");
    g.bench_function("project_to_image x2000", |b| {
        b.iter(|| {
            bs.iter()
                .filter_map(|x| x.project_to_image(black_box(&calib), 1242, 375))
                .count()
        })
    });
    g.finish();
    let pts: Vec<[f32; 4]> = (0..120_000)
        .map(|i| {
            let f = i as f32;
            [f.sin() * 40.0, f.cos() * 40.0, (f * 0.01).sin(), 0.5]
        })
        .collect();
    let mut dst = vec![[0.0f32; 4]; pts.len()];
    let mut g = c.benchmark_group("transform");
    g.throughput(Throughput::Elements(pts.len() as u64));
    g.bench_function("velo_points_to_rect 120k", |b| {
        b.iter(|| calib.velo_points_to_rect(black_box(&pts), &mut dst))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
