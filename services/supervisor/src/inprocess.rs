//! `prop3d run --in-process`: the same stage libraries one after another in this process, without the
//! bus. It is the baseline against which the cost of the process split is measured.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use prop3d_config::{ConfigFile, InputMode};
use prop3d_telemetry::LatencyRecorder;

use crate::cli::RunArgs;

pub fn run(a: &RunArgs) -> anyhow::Result<ExitCode> {
    let (table, _) = crate::supervise::effective_config(a)?;
    let text = toml::to_string(&table).context("serialising the effective config")?;
    let shown = a
        .config
        .clone()
        .unwrap_or_else(|| "<embedded default>".into());
    let file = ConfigFile::parse(&shown, &text)?;
    let (cfg, mode) = prop3d_source::resolve_config(&file, &prop3d_source::Overrides::default())?;
    let frames = prop3d_source::list_frames(&cfg)?;
    let n = if cfg.max_frames > 0 {
        frames.len().min(cfg.max_frames as usize)
    } else {
        frames.len()
    };
    let mut source = LatencyRecorder::new(n.max(1));
    let mut e2e = LatencyRecorder::new(n.max(1));
    // Buffers allocated once, grown only by a larger frame.
    let mut pair: Vec<u8> = Vec::new();
    let mut points: Vec<[f32; 4]> = Vec::new();
    let mut ok = 0u64;
    let mut rejected = 0u64;
    for f in frames.iter().take(n) {
        let t0 = Instant::now();
        let res = (|| -> anyhow::Result<()> {
            prop3d_source::read_calib(cfg.layout, &f.calib)?;
            if mode != InputMode::Lidar {
                let (w, h, c) = prop3d_kitti::png_info(&f.left)?;
                pair.resize(2 * (w * h * c) as usize, 0);
                prop3d_kitti::decode_stereo_pair_into(&f.left, &f.right, &mut pair)?;
            }
            if mode != InputMode::Stereo {
                prop3d_kitti::read_velodyne_into(&f.velodyne, &mut points)?;
            }
            Ok(())
        })();
        let dt = t0.elapsed().as_nanos() as u64;
        match res {
            Ok(()) => {
                ok += 1;
                source.record(dt);
                e2e.record(dt);
                println!(
                    "frame {}  e2e {:8.3} ms | source {:.3}",
                    f.id,
                    dt as f64 / 1e6,
                    dt as f64 / 1e6
                );
            }
            Err(e) => {
                rejected += 1;
                tracing::warn!(frame = %f.id, "skipped: {e:#}");
            }
        }
    }
    println!("latency summary (ms), in-process");
    println!(
        "  {:<22} {:>7} {:>10} {:>10} {:>10}",
        "", "frames", "p50", "p99", "max"
    );
    for (name, r) in [("end-to-end", &e2e), ("stage source", &source)] {
        let s = r.summary();
        println!(
            "  {name:<22} {:>7} {:>10.3} {:>10.3} {:>10.3}",
            s.count, s.p50_ms, s.p99_ms, s.max_ms
        );
    }
    println!("frames: published {ok}, received {ok}, skipped 0, lost 0, rejected {rejected}");
    Ok(ExitCode::SUCCESS)
}
