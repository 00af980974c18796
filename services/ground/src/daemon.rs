//! The `prop3d-ground` daemon: subscribes to the `DepthFrame` (which carries the left image, wire v2),
//! runs [`GroundEstimator`] and publishes one `GroundPlane` per frame.
//!
//! - stereo: road superpixels from the left image + disparity map, plane from their stereo points;
//! - hybrid: the same classification, plane from the frame's LIDAR points inside road superpixels;
//! - lidar: the `DepthFrame` alone (its LIDAR points); no image is needed.
//!
//! Every frame that arrives gets a plane: a fresh fit (`VALID`) or the last good / prior plane marked
//! `FALLBACK`. Only a malformed message is dropped (counted, rate-limited warning). The per-frame path
//! allocates nothing: the estimator is built in `new` for the configured image size (and rebuilt, with an
//! INFO log, only if the camera's image size changes). [`Processor`] is a `prop3d_stage::Processor`: the
//! stage runtime owns the loop, and the plane is written into the loaned sample.

use std::path::PathBuf;

use anyhow::Context;
use prop3d_bus::{Bus, DEPTH, GROUND, Received, Topic, WARN_EVERY};
use prop3d_config::{InputMode, StageArgs};
use prop3d_frames::{DepthFrame, DepthHeader, GroundPlane, GroundPlaneMsg, PixelFormat, StageId};
use prop3d_stage::{One, Out, Setup};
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
    #[error("the output loan holds no plane")]
    NoOutput,
}

/// The per-frame work.
#[derive(Debug)]
pub struct Processor {
    cfg: GroundConfig,
    mlp: Mlp,
    mode: Mode,
    est: GroundEstimator,
    /// Frames that got the fallback plane.
    fallbacks: u64,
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
            fallbacks: 0,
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
        Ok(self.est.process_lidar(RANSAC_SEED, points))
    }

    /// Any mode: the depth frame, which carries the left image in stereo and hybrid modes (wire v2).
    pub fn estimate(&mut self, depth: &DepthHeader, payload: &[f32]) -> Result<GroundOutput, Drop> {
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
        Ok(match self.mode {
            Mode::Hybrid => {
                let (points, _) = dv.lidar_points.as_chunks::<4>();
                self.est.process_hybrid(RANSAC_SEED, &input, &cam, points)?
            }
            _ => self.est.process_stereo(RANSAC_SEED, &input, &cam)?,
        })
    }
}

/// The RANSAC seed of every frame: one constant, as the offline commands have always used (their frames have
/// frame id 0), so that a frame gives the same plane in the running pipeline, in a replay and in `prop3d
/// ground` / training. The frame id the daemon used before comes from the clock at the source's start,
/// which made no two replays alike. The sample points differ from frame to frame anyway.
pub const RANSAC_SEED: u64 = 0;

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

impl prop3d_stage::Processor for Processor {
    const STAGE: StageId = StageId::Ground;
    const NAME: &'static str = "ground";
    type Inputs = One<DepthFrame>;
    type Output = GroundPlaneMsg;
    type Error = Drop;

    fn output(&self) -> Topic<GroundPlaneMsg> {
        GROUND
    }
    fn inputs(&self) -> Topic<DepthFrame> {
        DEPTH
    }
    fn initial_len(&self) -> usize {
        1
    }
    fn prepare(&mut self, _: &Received<DepthFrame>) -> Result<usize, Drop> {
        Ok(1)
    }
    fn process(
        &mut self,
        depth: &Received<DepthFrame>,
        out: Out<'_, GroundPlaneMsg>,
    ) -> Result<(), Drop> {
        let result = tracing::trace_span!("ground plane")
            .in_scope(|| self.estimate(depth.header(), depth.payload()))?;
        if result.flags & crate::FLAG_FALLBACK != 0 {
            self.fallbacks += 1;
            if self.fallbacks % WARN_EVERY == 1 {
                tracing::warn!(
                    frame = depth.frame().frame_id,
                    fallbacks = self.fallbacks,
                    reason = ?result.reject,
                    "ground fit rejected; fallback plane"
                );
            }
        }
        // The header is the input's frame header, which the runner set.
        let Some(plane) = out.payload.first_mut() else {
            return Err(Drop::NoOutput);
        };
        *plane = to_wire(&result);
        Ok(())
    }
    fn describe(&self) -> String {
        format!("mode {:?}", self.mode)
    }
    fn summary(&self) -> String {
        format!("fallbacks {}", self.fallbacks)
    }
}

impl prop3d_stage::FromConfig for Processor {
    fn from_config(setup: &Setup<'_>) -> anyhow::Result<Self> {
        let section: GroundSection = setup.file.section("ground")?;
        Self::new(&section, setup.pipeline.mode)
    }
}

/// Runs the stage until SIGTERM/SIGINT.
pub fn run(args: &StageArgs) -> anyhow::Result<()> {
    prop3d_stage::run_node::<Processor>(args)
}

/// The stage on an existing bus; `stop()` is polled after every wake-up (tests use it).
pub fn run_on(
    bus: &Bus,
    section: &GroundSection,
    mode: InputMode,
    instance: &str,
    stop: impl Fn() -> bool,
) -> anyhow::Result<()> {
    prop3d_stage::run(bus, Processor::new(section, mode)?, instance, stop)
}
