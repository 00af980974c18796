//! The painter of `prop3d run --viz DIR` (`prop3d stage viz`): a process of its own beside the
//! pipeline, so that drawing (tens of ms a frame) is on no stage's path. It joins the scoring stage's
//! detections with the depth frames by frame id (as the scoring stage joins proposals with them), takes
//! the ground plane of the same frame when it has it, and writes `<DIR>/<id>.png` (`prop3d view`'s
//! picture).
//!
//! It is an observer: it reports nothing to the ledger (it has no `StatsReporter`, so what its join
//! drops stays in its own process), and it takes the newest frame when it falls behind, so a slow
//! disk costs pictures, never pipeline frames. The sink writes the run's `latency.png` beside them.

use std::time::Duration;

use anyhow::Context;
use prop3d_bus::{Bus, Join2};
use prop3d_config::{InputMode, PipelineSection, StageArgs};
use prop3d_frames::{DepthFrame, FrameHeader, GroundPlane};
use prop3d_viz::{Cloud, FramePainter, FramePicture, Options};

/// Ground planes kept for the join (the plane of a frame comes before its detections).
const PLANES: usize = 8;

/// The painter's entry point (`prop3d stage viz`).
pub fn run(args: &StageArgs) -> anyhow::Result<()> {
    let file = args.config_file()?;
    let (cfg, _) = crate::resolve_config(&file, &crate::Overrides::default())?;
    let dir = cfg
        .viz
        .with_context(|| format!("{}: [sink] viz is not set", file.path().display()))?;
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("creating the picture directory {}", dir.display()))?;
    let pipeline: PipelineSection = file.section("pipeline")?;
    let (mode, cloud) = match pipeline.mode {
        InputMode::Stereo => ("stereo", Cloud::Stereo),
        InputMode::Lidar => ("lidar", Cloud::Lidar),
        InputMode::Hybrid => ("hybrid", Cloud::Lidar),
    };
    let bus = Bus::with_prefix("viz", &args.prefix())?;
    let detections = bus.subscriber(prop3d_bus::DETECTIONS)?;
    let depth = bus.subscriber(prop3d_bus::DEPTH)?;
    let ground = bus.subscriber(prop3d_bus::GROUND)?;
    let mut join: Join2<prop3d_frames::DetectionSet, DepthFrame> =
        Join2::new(2, Duration::from_secs(5).as_nanos() as u64);
    let mut painter = FramePainter::new(Options::default()).context("setting up the painter")?;
    let mut planes = [(u64::MAX, GroundPlane::default()); PLANES];
    let mut next_plane = 0usize;
    let mut id = String::with_capacity(24);
    let mut path = dir.clone();
    let mut written = 0u64;
    tracing::info!(dir = %dir.display(), "painter ready");
    prop3d_bus::wait_loop(
        &[detections.listener(), depth.listener(), ground.listener()],
        Duration::from_millis(200),
        |_| {
            while let Ok(Some(g)) = ground.receive() {
                if let Some(p) = g.payload().first() {
                    planes[next_plane] = (g.frame().frame_id, *p);
                    next_plane = (next_plane + 1) % PLANES;
                }
            }
            loop {
                let pair = match join.poll(&detections, &depth) {
                    Ok(Some(p)) => p,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!("receive failed: {e}");
                        break;
                    }
                };
                let (dets, frame) = pair;
                let f = frame.frame();
                id.clear();
                use std::fmt::Write as _;
                let n = if f.sample_id == FrameHeader::LIVE {
                    f.frame_id
                } else {
                    f.sample_id
                };
                let _ = write!(id, "{n:06}");
                let plane = planes
                    .iter()
                    .find(|(fid, _)| *fid == f.frame_id)
                    .map(|(_, p)| *p);
                let picture = FramePicture {
                    id: &id,
                    mode,
                    header: frame.header(),
                    payload: frame.payload(),
                    cloud,
                    plane,
                    detections: dets.payload(),
                    others: &[],
                };
                path.push(format!("{id}.png"));
                match painter.paint(&picture, &path) {
                    Ok(()) => written += 1,
                    Err(e) => tracing::warn!(frame = %id, "no picture: {e}"),
                }
                path.pop();
            }
            true
        },
    )?;
    tracing::info!(written, "painter finished");
    Ok(())
}
