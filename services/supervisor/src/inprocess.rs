//! `prop3d run --in-process`: the same stage libraries one after another in this process, without the
//! bus. It is the baseline against which the cost of the process split is measured.
//!
//! The stages are `prop3d_pipeline::Pipeline`, the composition the offline commands use too: source
//! (`FrameReader`, decoding into reusable buffers as the source does), depth (`DepthProcessor`), ground
//! (`prop3d_ground::daemon::Processor`), proposals (`prop3d_proposals::daemon::Processor`) and scoring
//! (`Scorer`); the depth frame is built once into a reusable buffer, as the depth daemon builds it in
//! shared memory.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use prop3d_config::{ConfigFile, InputMode};
use prop3d_pipeline::frame::Images;
use prop3d_pipeline::{FrameReader, Pipeline, Sections, Stages};
use prop3d_telemetry::LatencyRecorder;

use crate::cli::RunArgs;

pub fn run(a: &RunArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        a.output_mcap.is_none(),
        "--output-mcap records the bus, which --in-process does not use"
    );
    let (table, _) = crate::supervise::effective_config(a)?;
    let text = toml::to_string(&table).context("serialising the effective config")?;
    let shown = a
        .config
        .clone()
        .unwrap_or_else(|| "<embedded default>".into());
    let file = ConfigFile::parse(&shown, &text)?;
    let (cfg, mode) = prop3d_source::resolve_config(&file, &prop3d_source::Overrides::default())?;
    let frames = prop3d_source::list_frames(&cfg)?;
    // Like the source: once through, or `max_frames` frames round the list with `loop`.
    let n = match (cfg.looping, cfg.max_frames) {
        (true, m) if m > 0 => m as usize,
        (_, m) if m > 0 => frames.len().min(m as usize),
        _ => frames.len(),
    };
    let pipeline_section: prop3d_config::PipelineSection = file.section("pipeline")?;
    let stages = Stages::from_names(&pipeline_section.stages);
    anyhow::ensure!(
        !stages.scoring || stages.proposals,
        "scoring needs the proposal stage in [pipeline] stages"
    );
    anyhow::ensure!(
        stages.depth || !(stages.ground || stages.proposals),
        "ground and proposals need the depth stage in [pipeline] stages"
    );
    anyhow::ensure!(
        !stages.proposals || stages.ground,
        "proposals need the ground stage in [pipeline] stages"
    );
    // The sections as the daemons read them from the effective config (its paths already resolved).
    let sections = Sections::from_file(&file, None)?;
    let mut pipeline = Pipeline::new(&sections, mode, stages)?;
    let mut reader = FrameReader::new();
    let images = Images::for_mode(mode, stages.image_after_depth());
    let mut depth_t = LatencyRecorder::new(n.max(1));
    let mut ground_t = LatencyRecorder::new(n.max(1));
    let mut proposals_t = LatencyRecorder::new(n.max(1));
    let mut scoring_t = LatencyRecorder::new(n.max(1));
    let mut source = LatencyRecorder::new(n.max(1));
    let mut e2e = LatencyRecorder::new(n.max(1));
    let mut ok = 0u64;
    let mut rejected = 0u64;
    // `--viz` / `[sink] viz`: a picture after each frame (outside the timed stages), latency.png at the end.
    let (sink_cfg, _) = prop3d_sink::resolve_config(&file, &prop3d_sink::Overrides::default())?;
    let mut viz = match &sink_cfg.viz {
        Some(dir) if stages.scoring => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            Some((
                dir.clone(),
                prop3d_viz::FramePainter::new(prop3d_viz::Options::default())?,
            ))
        }
        _ => None,
    };
    let mut timeline: Vec<(f64, [u64; 5])> =
        Vec::with_capacity(if sink_cfg.viz.is_some() { n } else { 0 });
    let t_start = Instant::now();
    for f in frames.iter().cycle().take(n) {
        let t0 = Instant::now();
        let mut t_depth = 0u64;
        let mut t_ground = 0u64;
        let mut t_proposals = 0u64;
        let mut t_scoring = 0u64;
        let res = (|| -> anyhow::Result<()> {
            let mut frame = prop3d_frames::FrameHeader::new(ok, 0);
            frame.sample_id = f.id.parse().unwrap_or(prop3d_frames::FrameHeader::LIVE);
            let input = reader.read(f, cfg.layout, images, mode != InputMode::Stereo, frame)?;
            let t = pipeline.process(&input, None)?;
            (t_depth, t_ground, t_proposals) = (t.depth_ns, t.ground_ns, t.proposals_ns);
            if stages.scoring {
                let t = Instant::now();
                pipeline.score()?;
                t_scoring = t.elapsed().as_nanos() as u64;
            }
            Ok(())
        })();
        let dt = t0.elapsed().as_nanos() as u64;
        match res {
            Ok(()) => {
                ok += 1;
                let t_source = dt - t_depth - t_ground - t_proposals - t_scoring;
                source.record(t_source);
                e2e.record(dt);
                let mut line = format!(
                    "frame {}  e2e {:8.3} ms | source {:.3}",
                    f.id,
                    dt as f64 / 1e6,
                    t_source as f64 / 1e6
                );
                for (on, rec, name, t) in [
                    (stages.depth, &mut depth_t, "depth", t_depth),
                    (stages.ground, &mut ground_t, "ground", t_ground),
                    (stages.proposals, &mut proposals_t, "proposals", t_proposals),
                    (stages.scoring, &mut scoring_t, "scoring", t_scoring),
                ] {
                    if on {
                        rec.record(t);
                        line.push_str(&format!(" {name} {:.3}", t as f64 / 1e6));
                    }
                }
                println!("{line}");
                if sink_cfg.viz.is_some() {
                    timeline.push((
                        t0.duration_since(t_start).as_secs_f64(),
                        [dt, t_depth, t_ground, t_proposals, t_scoring],
                    ));
                }
                if let Some((dir, painter)) = viz.as_mut() {
                    let path = dir.join(format!("{}.png", f.id));
                    if let Err(e) =
                        prop3d_pipeline::view::paint(painter, &pipeline, &f.id, &[], &path)
                    {
                        tracing::warn!(frame = %f.id, "no picture: {e:#}");
                    }
                }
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
    let mut rows = vec![("end-to-end", &e2e), ("stage source", &source)];
    for (on, name, r) in [
        (stages.depth, "stage depth", &depth_t),
        (stages.ground, "stage ground", &ground_t),
        (stages.proposals, "stage proposals", &proposals_t),
        (stages.scoring, "stage scoring", &scoring_t),
    ] {
        if on {
            rows.push((name, r));
        }
    }
    for (name, r) in rows {
        let s = r.summary();
        println!(
            "  {name:<22} {:>7} {:>10.3} {:>10.3} {:>10.3}",
            s.count, s.p50_ms, s.p99_ms, s.max_ms
        );
    }
    println!("frames: published {ok}, received {ok}, skipped 0, lost 0, rejected {rejected}");
    if let Some(dir) = &sink_cfg.viz
        && !timeline.is_empty()
    {
        let names = ["end-to-end", "depth", "ground", "proposals", "scoring"];
        let on = [
            true,
            stages.depth,
            stages.ground,
            stages.proposals,
            stages.scoring,
        ];
        let series = (0..5)
            .filter(|&k| on[k])
            .map(|k| prop3d_viz::ChartSeries {
                name: names[k].into(),
                points: timeline
                    .iter()
                    .map(|(t, v)| (*t, v[k] as f64 / 1e6))
                    .collect(),
            })
            .collect();
        let chart = prop3d_viz::latency_chart(
            &format!("latency per frame, in-process, {ok} frames"),
            series,
        );
        let path = dir.join("latency.png");
        chart.write_png(&path)?;
        println!("pictures in {}", dir.display());
    }
    Ok(ExitCode::SUCCESS)
}
