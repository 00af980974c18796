//! `prop3d run --in-process`: the same stage libraries one after another in this process, without the
//! bus. It is the baseline against which the cost of the process split is measured.
//!
//! Each stage runs the per-frame processor its daemon runs: source (decode into a reusable buffer), depth
//! (`DepthProcessor`), ground (`prop3d_ground::daemon::Processor`) and proposals
//! (`prop3d_proposals::daemon::Processor`); the depth frame is built once into a reusable buffer, as
//! the depth daemon builds it in shared memory.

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
    // Like the source: once through, or `max_frames` frames round the list with `loop`.
    let n = match (cfg.looping, cfg.max_frames) {
        (true, m) if m > 0 => m as usize,
        (_, m) if m > 0 => frames.len().min(m as usize),
        _ => frames.len(),
    };
    let pipeline: prop3d_config::PipelineSection = file.section("pipeline")?;
    let mut depth = if pipeline.stages.iter().any(|s| s == "depth") {
        let dcfg: prop3d_depth::config::DepthConfig = file.section("depth")?;
        Some(prop3d_depth::stage::DepthProcessor::new(dcfg, mode).context("[depth]")?)
    } else {
        None
    };
    let has = |name: &str| pipeline.stages.iter().any(|s| s == name);
    let mut ground = if has("ground") {
        let section: prop3d_ground::daemon::GroundSection = file.section("ground")?;
        Some(prop3d_ground::daemon::Processor::new(&section, mode).context("[ground]")?)
    } else {
        None
    };
    let mut proposals = if has("proposals") {
        let section: prop3d_proposals::daemon::ProposalsSection = file.section("proposals")?;
        Some(prop3d_proposals::daemon::Processor::new(&section, mode).context("[proposals]")?)
    } else {
        None
    };
    let mut scoring = if has("scoring") {
        let section: prop3d_scoring::daemon::ScoringSection = file.section("scoring")?;
        let model = section.model_path();
        let s =
            prop3d_scoring::Scorer::load(&model, &section.params, section.ort_library.as_deref())
                .with_context(|| format!("[scoring] model {}", model.display()))?;
        Some(s)
    } else {
        None
    };
    anyhow::ensure!(
        scoring.is_none() || proposals.is_some(),
        "scoring needs the proposal stage in [pipeline] stages"
    );
    let mut scoring_t = LatencyRecorder::new(n.max(1));
    let mut detections: Vec<prop3d_frames::Detection> = Vec::with_capacity(16384);
    anyhow::ensure!(
        depth.is_some() || (ground.is_none() && proposals.is_none()),
        "ground and proposals need the depth stage in [pipeline] stages"
    );
    anyhow::ensure!(
        proposals.is_none() || ground.is_some(),
        "proposals need the ground stage in [pipeline] stages"
    );
    let mut depth_t = LatencyRecorder::new(n.max(1));
    let mut ground_t = LatencyRecorder::new(n.max(1));
    let mut proposals_t = LatencyRecorder::new(n.max(1));
    // The depth frame's payload, as the depth daemon writes it into shared memory.
    let mut depth_payload: Vec<f32> = Vec::new();
    let mut boxes: Vec<prop3d_frames::Proposal> = Vec::new();
    let mut lidar_pts: Vec<prop3d_frames::LidarPoint> = Vec::new();
    let mut source = LatencyRecorder::new(n.max(1));
    let mut e2e = LatencyRecorder::new(n.max(1));
    // Buffers allocated once, grown only by a larger frame.
    let mut pair: Vec<u8> = Vec::new();
    let mut points: Vec<[f32; 4]> = Vec::new();
    let mut ok = 0u64;
    let mut rejected = 0u64;
    for f in frames.iter().cycle().take(n) {
        let t0 = Instant::now();
        let mut t_depth = 0u64;
        let mut t_ground = 0u64;
        let mut t_proposals = 0u64;
        let mut t_scoring = 0u64;
        let res = (|| -> anyhow::Result<()> {
            let calib = prop3d_source::read_calib(cfg.layout, &f.calib)?;
            let mut frame = prop3d_frames::FrameHeader::new(ok, 0);
            frame.sample_id = f.id.parse().unwrap_or(prop3d_frames::FrameHeader::LIVE);
            let mut stereo = None;
            if mode != InputMode::Lidar {
                let (w, h, c) = prop3d_kitti::png_info(&f.left)?;
                pair.resize(2 * (w * h * c) as usize, 0);
                prop3d_kitti::decode_stereo_pair_into(&f.left, &f.right, &mut pair)?;
                stereo = Some(prop3d_frames::StereoHeader {
                    frame,
                    width: w,
                    height: h,
                    format: if c == 3 { 3 } else { 1 },
                    views: 2,
                    calib,
                });
            } else if scoring.is_some() {
                // LIDAR mode: the left image alone, for the scoring stage (as the source publishes it).
                let (w, h, c) = prop3d_kitti::png_info(&f.left)?;
                pair.resize((w * h * c) as usize, 0);
                prop3d_kitti::decode_png_into(&f.left, &mut pair)?;
                stereo = Some(prop3d_frames::StereoHeader {
                    frame,
                    width: w,
                    height: h,
                    format: if c == 3 { 3 } else { 1 },
                    views: 1,
                    calib,
                });
            }
            let mut lidar = None;
            if mode != InputMode::Stereo {
                prop3d_kitti::read_velodyne_into(&f.velodyne, &mut points)?;
                lidar_pts.clear();
                lidar_pts.extend(points.iter().map(|p| prop3d_frames::LidarPoint {
                    x: p[0],
                    y: p[1],
                    z: p[2],
                    reflectance: p[3],
                }));
                lidar = Some(prop3d_frames::LidarHeader {
                    frame,
                    n_points: lidar_pts.len() as u32,
                    _reserved: 0,
                    calib,
                });
            }
            if let Some(d) = depth.as_mut() {
                let t = Instant::now();
                let input = prop3d_depth::stage::DepthInput {
                    stereo: stereo.as_ref().map(|h| (h, &pair[..])),
                    lidar: lidar.as_ref().map(|h| (h, &lidar_pts[..])),
                };
                // The depth frame's header and payload, exactly as the daemon writes them into its loan.
                let header = d
                    .frame_into(frame, &input, &mut depth_payload)
                    .map_err(|e| anyhow::anyhow!("depth: {e}"))?;
                t_depth = t.elapsed().as_nanos() as u64;
                let payload = &depth_payload[..];
                if let Some(g) = ground.as_mut() {
                    let t = Instant::now();
                    let out = g
                        .estimate(&header, payload)
                        .map_err(|e| anyhow::anyhow!("ground: {e}"))?;
                    let plane = prop3d_ground::daemon::to_wire(&out);
                    t_ground = t.elapsed().as_nanos() as u64;
                    if let Some(p) = proposals.as_mut() {
                        let t = Instant::now();
                        boxes.resize(p.max_output(), prop3d_frames::Proposal::default());
                        let n_props = p
                            .propose(&header, payload, &[plane], &mut boxes)
                            .map_err(|e| anyhow::anyhow!("proposals: {e}"))?;
                        t_proposals = t.elapsed().as_nanos() as u64;
                        if let Some(sc) = scoring.as_mut() {
                            let t = Instant::now();
                            // The image as the scoring daemon gets it: carried by the depth frame.
                            let view = prop3d_frames::DepthFrame::view(&header, payload)?;
                            let c = if header.image_format == 3 { 3 } else { 1 };
                            let input = prop3d_scoring::FrameInput {
                                pixels: view.image,
                                width: header.image_width,
                                height: header.image_height,
                                channels: c,
                                calib: &header.calib,
                                disparity: (!view.disparity.is_empty()).then_some(view.disparity),
                                plane: Some([
                                    plane.normal[0],
                                    plane.normal[1],
                                    plane.normal[2],
                                    plane.offset,
                                ]),
                            };
                            sc.score(&input, &boxes[..n_props], &mut detections)
                                .map_err(|e| anyhow::anyhow!("scoring: {e}"))?;
                            t_scoring = t.elapsed().as_nanos() as u64;
                        }
                    }
                }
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
                    (depth.is_some(), &mut depth_t, "depth", t_depth),
                    (ground.is_some(), &mut ground_t, "ground", t_ground),
                    (
                        proposals.is_some(),
                        &mut proposals_t,
                        "proposals",
                        t_proposals,
                    ),
                    (scoring.is_some(), &mut scoring_t, "scoring", t_scoring),
                ] {
                    if on {
                        rec.record(t);
                        line.push_str(&format!(" {name} {:.3}", t as f64 / 1e6));
                    }
                }
                println!("{line}");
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
    if depth.is_some() {
        rows.push(("stage depth", &depth_t));
    }
    if ground.is_some() {
        rows.push(("stage ground", &ground_t));
    }
    if proposals.is_some() {
        rows.push(("stage proposals", &proposals_t));
    }
    if scoring.is_some() {
        rows.push(("stage scoring", &scoring_t));
    }
    for (name, r) in rows {
        let s = r.summary();
        println!(
            "  {name:<22} {:>7} {:>10.3} {:>10.3} {:>10.3}",
            s.count, s.p50_ms, s.p99_ms, s.max_ms
        );
    }
    println!("frames: published {ok}, received {ok}, skipped 0, lost 0, rejected {rejected}");
    Ok(ExitCode::SUCCESS)
}
