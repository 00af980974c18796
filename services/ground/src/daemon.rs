//! The `prop3d-ground` daemon: subscribes to the stereo frame (for the left image) and the `DepthFrame`,
//! pairs them by frame id, runs [`GroundEstimator`] and publishes one `GroundPlane` per frame.
//!
//! - stereo: road superpixels from the left image + disparity map, plane from their stereo points;
//! - hybrid: the same classification, plane from the frame's LIDAR points inside road superpixels;
//! - lidar: the `DepthFrame` alone (its LIDAR points); no image is needed.
//!
//! Every frame that arrives gets a plane: a fresh fit (`VALID`) or the last good / prior plane marked
//! `FALLBACK`. Only a malformed message is dropped (counted, rate-limited warning). The per-frame path
//! allocates nothing: the estimator is built in `new` for the configured image size (and rebuilt, with an
//! INFO log, only if the camera's image size changes).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use prop3d_bus::{Bus, DEPTH, GROUND, StatsReporter, WARN_EVERY, Wake, wait_loop};
use prop3d_config::{InputMode, StageArgs};
use prop3d_frames::{
    DepthFrame, DepthHeader, GroundHeader, GroundPlane, PixelFormat, StageId, now_ns,
};
use serde::Deserialize;

use crate::estimator::{
    GroundConfig, GroundEstimator, GroundOutput, Mode, StereoCamera, StereoInput,
};
use crate::mlp::Mlp;

/// `[ground]` of a pipeline TOML.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundSection {
    /// Road-classifier model (default: `deploy/models/ground-mlp-v1.json` found above the working
    /// directory or the installation).
    pub model: Option<PathBuf>,
    /// Image size the buffers are allocated for.
    pub image_width: u32,
    pub image_height: u32,
    /// Stage settings (`[ground.stage]`, see `GroundConfig`).
    pub stage: GroundConfig,
}

impl Default for GroundSection {
    fn default() -> Self {
        Self {
            model: None,
            image_width: 1242,
            image_height: 375,
            stage: GroundConfig::default(),
        }
    }
}

/// Why a frame was dropped.
#[derive(Debug, thiserror::Error)]
pub enum Drop {
    #[error("depth frame: {0}")]
    Depth(prop3d_frames::WireError),
    #[error("{mode:?} mode needs the left image; the depth frame carries none")]
    NoImage { mode: Mode },
    #[error("{mode:?} mode needs a disparity map; the depth frame has none")]
    NoDisparity { mode: Mode },
    #[error("calibration: {0}")]
    Calib(#[from] crate::estimator::SetupError),
    #[error("frame: {0}")]
    Frame(#[from] crate::slic::FrameError),
}

/// The per-frame work.
#[derive(Debug)]
pub struct Processor {
    cfg: GroundConfig,
    mlp: Mlp,
    mode: Mode,
    est: GroundEstimator,
}

impl Processor {
    pub fn new(section: &GroundSection, mode: Mode) -> anyhow::Result<Self> {
        let mlp = if mode == Mode::Lidar {
            crate::data::unused_mlp()
        } else {
            crate::cli::load_model(section.model.as_deref()).context("loading the road model")?
        };
        let est = GroundEstimator::new(
            section.stage,
            mlp.clone(),
            section.image_width as usize,
            section.image_height as usize,
        )
        .context("creating the ground estimator")?;
        Ok(Self {
            cfg: section.stage,
            mlp,
            mode,
            est,
        })
    }

    fn ensure_size(&mut self, w: usize, h: usize) -> Result<(), Drop> {
        if self.est.image_size() != (w, h) {
            tracing::info!(
                width = w,
                height = h,
                "image size changed: reallocating the ground estimator"
            );
            self.est = GroundEstimator::new(self.cfg, self.mlp.clone(), w, h)?;
        }
        Ok(())
    }

    /// LIDAR mode: the depth frame alone.
    pub fn process_lidar(
        &mut self,
        depth: &DepthHeader,
        payload: &[f32],
    ) -> Result<GroundOutput, Drop> {
        let view = DepthFrame::view(depth, payload).map_err(Drop::Depth)?;
        let (points, _) = view.lidar_points.as_chunks::<4>();
        Ok(self.est.process_lidar(depth.frame.frame_id, points))
    }

    /// Any mode: the depth frame, which carries the left image in stereo and hybrid modes (wire v2).
    pub fn process(&mut self, depth: &DepthHeader, payload: &[f32]) -> Result<GroundOutput, Drop> {
        if self.mode == Mode::Lidar {
            return self.process_lidar(depth, payload);
        }
        let dv = DepthFrame::view(depth, payload).map_err(Drop::Depth)?;
        if depth.width == 0 || depth.height == 0 {
            return Err(Drop::NoDisparity { mode: self.mode });
        }
        if dv.image.is_empty() {
            return Err(Drop::NoImage { mode: self.mode });
        }
        // The wire guarantees the image has the disparity map's size.
        self.ensure_size(depth.width as usize, depth.height as usize)?;
        let channels = PixelFormat::from_u32(depth.image_format).map_or(3, PixelFormat::channels);
        let cam = StereoCamera::from_projections(&depth.calib.p2, &depth.calib.p3)?;
        let input = StereoInput {
            image: dv.image,
            channels,
            disparity: Some(dv.disparity),
        };
        let id = depth.frame.frame_id;
        Ok(match self.mode {
            Mode::Hybrid => {
                let (points, _) = dv.lidar_points.as_chunks::<4>();
                self.est.process_hybrid(id, &input, &cam, points)?
            }
            _ => self.est.process_stereo(id, &input, &cam)?,
        })
    }
}

/// The wire record of one result.
pub fn to_wire(out: &GroundOutput) -> GroundPlane {
    GroundPlane {
        normal: [out.plane[0], out.plane[1], out.plane[2]],
        offset: out.plane[3],
        sigma: out.sigma,
        inlier_fraction: out.inlier_fraction,
        flags: out.flags,
        _reserved: 0,
    }
}

/// Runs the stage until SIGTERM/SIGINT.
pub fn run(args: &StageArgs) -> anyhow::Result<()> {
    let file = args.config_file()?;
    let section: GroundSection = file.section("ground")?;
    let pipeline: prop3d_config::PipelineSection = file.section("pipeline")?;
    let bus = Bus::with_prefix("prop3d-ground", &args.prefix())?;
    run_on(
        &bus,
        &section,
        pipeline.mode,
        args.instance.as_deref().unwrap_or("ground"),
        || false,
    )
}

/// The loop on an existing bus; `stop()` is polled after every wake-up (tests use it).
pub fn run_on(
    bus: &Bus,
    section: &GroundSection,
    mode: InputMode,
    instance: &str,
    stop: impl Fn() -> bool,
) -> anyhow::Result<()> {
    let mut proc_ = Processor::new(section, mode)?;
    let depth_sub = bus.subscriber(DEPTH)?;
    let mut publisher = bus.publisher(GROUND, StageId::Ground, 1)?;
    let mut stats = StatsReporter::new(bus, StageId::Ground, instance)?;
    let (mut rejected, mut fallbacks) = (0u64, 0u64);
    tracing::info!(?mode, "ground ready");
    let exit = wait_loop(
        &[depth_sub.listener()],
        Duration::from_millis(200),
        |wake| {
            if wake == Wake::Data {
                loop {
                    let rd = match depth_sub.receive_newest() {
                        Ok(Some(r)) => r,
                        Ok(None) => break,
                        Err(e) => {
                            tracing::error!("receive: {e}");
                            break;
                        }
                    };
                    // What the receive dropped goes to the ledger before the frame's work.
                    stats.flush_ledger();
                    let t0 = now_ns();
                    let frame = rd.frame();
                    match proc_.process(rd.header(), rd.payload()) {
                        Ok(out) => {
                            if out.flags & crate::FLAG_FALLBACK != 0 {
                                fallbacks += 1;
                                if fallbacks % WARN_EVERY == 1 {
                                    tracing::warn!(frame = frame.frame_id, fallbacks, reason = ?out.reject, "ground fit rejected; fallback plane");
                                }
                            }
                            let header = GroundHeader { frame: *frame };
                            if let Err(e) =
                                publisher.publish_copy(header, rd.received_ns, &[to_wire(&out)])
                            {
                                depth_sub.reject(frame);
                                tracing::error!(frame = frame.frame_id, "publish failed: {e}");
                            }
                            stats.record_busy(now_ns().saturating_sub(t0));
                        }
                        Err(e) => {
                            rejected += 1;
                            depth_sub.reject(frame);
                            if rejected % WARN_EVERY == 1 {
                                tracing::warn!(rejected, frame = frame.frame_id, "dropped: {e}");
                            }
                        }
                    }
                }
            }
            stats.update(&[depth_sub.counts()], rejected, publisher.sent());
            !stop()
        },
    )?;
    stats.maybe_publish(true);
    tracing::info!(
        ?exit,
        frames = publisher.sent(),
        rejected,
        fallbacks,
        "ground stopped"
    );
    Ok(())
}
