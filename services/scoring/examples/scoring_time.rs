//! Wall time and CPU of `Scorer::score` for one or more models, alternating run by run in the same
//! minutes (these VMs swing 1.5x), on the bench frame (KITTI 000107, 1242x375, N synthetic proposals).
//!
//! `cargo run --release -p prop3d-scoring --example scoring_time -- [--n 300] [--iters 30]
//!  [--threads 2] [--upscale 1.0] MODEL.onnx [[--row-band MARGIN] MODEL.onnx ...]`
//!
//! `--row-band MARGIN` turns `row_band` on (with that margin, source pixels) for the models after it, so
//! `M --row-band 32 M` compares one model on the whole image and on the row band.
//! Per model: wall p50 / p99 / max, CPU core-ms p50 (getrusage of the whole process: ONNX Runtime's
//! workers included) and the scorer's own split (prep / inference / decode). The models' detections on
//! the frame are compared too ("same detections: yes/no").

use std::path::PathBuf;
use std::time::Instant;

use prop3d_frames::Detection;
use prop3d_scoring::{Scorer, ScoringParams};

#[path = "../benches/support/frame.rs"]
mod frame;

fn cpu_s() -> f64 {
    // SAFETY: getrusage writes the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let mut n = 300usize;
    let mut iters = 30usize;
    let mut threads = 2usize;
    let mut upscale = 1.0f32;
    let mut models: Vec<(PathBuf, Option<f32>)> = Vec::new();
    let mut band = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = |name: &str| {
            args.next()
                .unwrap_or_else(|| panic!("{name} needs a value"))
        };
        match a.as_str() {
            "--n" => n = val("--n").parse().expect("--n"),
            "--iters" => iters = val("--iters").parse().expect("--iters"),
            "--threads" => threads = val("--threads").parse().expect("--threads"),
            "--upscale" => upscale = val("--upscale").parse().expect("--upscale"),
            "--row-band" => band = Some(val("--row-band").parse().expect("--row-band")),
            _ => models.push((PathBuf::from(a), band)),
        }
    }
    assert!(!models.is_empty(), "give at least one model file");
    let f = frame::frame(n);
    let params = ScoringParams {
        top_n: n,
        upscale,
        threads,
        // Every class's boxes kept (up to `max_detections`), so that the comparison sees them.
        score_threshold: 0.0,
        ..ScoringParams::default()
    };
    let mut scorers: Vec<Scorer> = models
        .iter()
        .map(|(m, band)| {
            let p = ScoringParams {
                row_band: band.is_some(),
                row_band_margin: band.unwrap_or(32.0),
                ..params.clone()
            };
            Scorer::load(m, &p, None).unwrap_or_else(|e| panic!("{e:#}"))
        })
        .collect();
    let input = f.input();
    let k = scorers.len();
    let mut wall = vec![Vec::with_capacity(iters); k];
    let mut cpu = vec![Vec::with_capacity(iters); k];
    let mut split = vec![[0.0f64; 3]; k];
    let mut rows = vec![0usize; k];
    let mut outs: Vec<Vec<Detection>> = vec![Vec::new(); k];
    for it in 0..iters + 2 {
        for (j, s) in scorers.iter_mut().enumerate() {
            let (t, c) = (Instant::now(), cpu_s());
            let st = s.score(&input, &f.proposals, &mut outs[j]).expect("score");
            let (dt, dc) = (t.elapsed().as_secs_f64(), cpu_s() - c);
            rows[j] = st.rows;
            if it >= 2 {
                wall[j].push(dt * 1e3);
                cpu[j].push(dc * 1e3);
                split[j][0] += st.prep_ms / iters as f64;
                split[j][1] += st.infer_ms / iters as f64;
                split[j][2] += st.decode_ms / iters as f64;
            }
        }
    }
    println!(
        "N {n}, upscale {upscale}, {threads} ONNX Runtime threads, {iters} runs each, alternating"
    );
    for j in 0..k {
        println!(
            "{}{}: {} rows, wall p50 {:.1} p99 {:.1} max {:.1} ms, CPU p50 {:.1} core-ms; mean prep \
             {:.1} / inference {:.1} / decode {:.1} ms; {} detections",
            models[j].0.display(),
            models[j]
                .1
                .map_or(String::new(), |m| format!(" (row band, margin {m})")),
            rows[j],
            pct(&mut wall[j], 0.5),
            pct(&mut wall[j], 0.99),
            pct(&mut wall[j], 1.0),
            pct(&mut cpu[j], 0.5),
            split[j][0],
            split[j][1],
            split[j][2],
            outs[j].len()
        );
    }
    for j in 1..k {
        println!(
            "same detections as the first: {} ({}{})",
            if outs[j] == outs[0] { "yes" } else { "no" },
            models[j].0.display(),
            models[j]
                .1
                .map_or(String::new(), |m| format!(", row band {m}"))
        );
    }
}
