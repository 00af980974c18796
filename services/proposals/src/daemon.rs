//! The `prop3d-proposals` daemon: subscribes to `DepthFrame` and `GroundPlane`, pairs them by frame id,
//! runs [`ProposalStage::process`] and publishes a `ProposalSet` with every box in one loaned buffer.
//! [`Processor`] is a `prop3d_stage::Processor`: the stage runtime owns the loop.
//!
//! The cloud is the frame's stereo points in stereo mode and its LIDAR points in LIDAR and hybrid modes
//! (DESIGN.md "Input modes"). The per-frame path allocates nothing: the stage's buffers come from `new`,
//! and the boxes are written into the loaned shared memory (after NMS, once their count is known).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use prop3d_bus::{Bus, DEPTH, GROUND, PROPOSALS, Received, Topic};
use prop3d_config::{InputMode, StageArgs};
use prop3d_frames::{
    DepthFrame, DepthHeader, GroundPlaneMsg, Proposal, ProposalHeader, ProposalSet, StageId,
};
use prop3d_stage::{Join, JoinSpec, Out, Setup};
use serde::Deserialize;

use crate::grid::{Camera, GridSpec};
use crate::model::{CloudKind, ProposalModel, Variant, default_model_dir};
use crate::stage::{ProposalStage, StageConfig};

/// How long a depth frame waits for its ground plane (or the reverse).
const JOIN_TIMEOUT: Duration = Duration::from_millis(500);

/// `[proposals]` of a pipeline TOML.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProposalsSection {
    pub grid: GridSpec,
    pub k: usize,
    pub nms_delta: f32,
    pub variant: Variant,
    pub select_factor: usize,
    /// Instruction set of the hot loops: `auto` (default), `avx2` or `portable`.
    pub simd: prop3d_simd::SimdChoice,
    /// Model folder (default: deploy/models of the installation).
    pub model_dir: Option<PathBuf>,
    /// Image size the 2D boxes refer to when the depth frame carries no disparity map (LIDAR mode).
    pub image_width: u32,
    pub image_height: u32,
}

/// `[proposals.grid] beam_fill_deg` of the pipeline: the vertical beam spacing of KITTI's Velodyne
/// HDL-64E (26.9 degrees over 64 beams, 0.42). Chosen on the train split (docs/evaluation.md, "Why LIDAR
/// recall was lower"); it applies to LIDAR clouds only, stereo points are dense.
pub const DEFAULT_LIDAR_BEAM_FILL_DEG: f32 = 0.4;

impl Default for ProposalsSection {
    fn default() -> Self {
        let s = StageConfig::default();
        Self {
            grid: GridSpec {
                beam_fill_deg: DEFAULT_LIDAR_BEAM_FILL_DEG,
                ..s.grid
            },
            k: s.k,
            nms_delta: s.nms_delta,
            variant: s.variant,
            select_factor: s.select_factor,
            simd: s.simd,
            model_dir: None,
            image_width: 1242,
            image_height: 375,
        }
    }
}

impl ProposalsSection {
    /// The stage's configuration for a cloud of `cloud`: the beam fill applies to LIDAR clouds only.
    pub fn stage_config_for(&self, cloud: CloudKind) -> StageConfig {
        let mut c = self.stage_config();
        if cloud != CloudKind::Lidar {
            c.grid.beam_fill_deg = 0.0;
        }
        c
    }

    pub fn stage_config(&self) -> StageConfig {
        StageConfig {
            grid: self.grid.clone(),
            k: self.k,
            nms_delta: self.nms_delta,
            variant: self.variant,
            select_factor: self.select_factor,
            simd: self.simd,
        }
    }
}

/// Why a frame was dropped.
#[derive(Debug, thiserror::Error)]
pub enum Drop {
    #[error("depth frame: {0}")]
    Depth(#[from] prop3d_frames::WireError),
    #[error("ground plane message has no plane")]
    NoPlane,
    #[error("{0}")]
    Stage(#[from] crate::Error),
}

/// The per-frame work: everything allocated in `new`. The boxes are written into the caller's slice (the
/// loaned shared memory in the daemon).
#[derive(Debug)]
pub struct Processor {
    stage: ProposalStage,
    cloud: CloudKind,
    image: (u32, u32),
    mode: InputMode,
}

impl Processor {
    pub fn new(section: &ProposalsSection, mode: InputMode) -> anyhow::Result<Self> {
        let cloud = cloud_kind(mode);
        let dir = section.model_dir.clone().unwrap_or_else(default_model_dir);
        let model = ProposalModel::load(&dir, section.variant, cloud)
            .with_context(|| format!("loading the proposal model from {}", dir.display()))?;
        let (w, h) = (section.image_width.max(1242), section.image_height.max(376));
        let stage = ProposalStage::new(section.stage_config_for(cloud), &model, w, h)
            .context("creating the proposal stage")?;
        Ok(Self {
            stage,
            cloud,
            image: (section.image_width, section.image_height),
            mode,
        })
    }

    /// Most boxes one frame publishes.
    pub fn max_output(&self) -> usize {
        self.stage.max_output()
    }

    /// The image size the boxes of a depth frame refer to.
    pub fn image_size(&self, depth: &DepthHeader) -> (u32, u32) {
        if depth.width > 0 && depth.height > 0 {
            (depth.width, depth.height)
        } else {
            self.image
        }
    }

    /// Runs the stage on one validated frame pair, writing the boxes into `out` (at most
    /// [`Processor::max_output`]); returns how many it wrote.
    pub fn propose(
        &mut self,
        depth: &DepthHeader,
        payload: &[f32],
        plane: &[prop3d_frames::GroundPlane],
        out: &mut [Proposal],
    ) -> Result<usize, Drop> {
        let (points, cam) = frame_input(depth, payload, self.cloud, self.image)?;
        let gp = plane.first().ok_or(Drop::NoPlane)?;
        let coeffs = [gp.normal[0], gp.normal[1], gp.normal[2], gp.offset];
        let (n, stats) = self.stage.process(points, coeffs, cam, out)?;
        tracing::debug!(
            frame = depth.frame.frame_id,
            n,
            points = points.len(),
            grids_ms = stats.t_grids_s * 1e3,
            score_ms = stats.t_score_s * 1e3,
            nms_ms = stats.t_nms_s * 1e3,
            "proposals"
        );
        Ok(n)
    }
}

/// The cloud a mode scores.
pub fn cloud_kind(mode: InputMode) -> CloudKind {
    match mode {
        InputMode::Stereo => CloudKind::Stereo,
        InputMode::Lidar | InputMode::Hybrid => CloudKind::Lidar,
    }
}

/// What the stage takes from a depth frame: the cloud it scores (the stereo points, or the LIDAR points
/// in LIDAR and hybrid modes) and the camera its 2D boxes refer to (the disparity map's size, else
/// `image`, the configured `[proposals] image_width/height`). The offline commands (`prop3d-pipeline`)
/// call it too, so that training and evaluation give the stage what the daemon gives it.
pub fn frame_input<'a>(
    depth: &'a DepthHeader,
    payload: &'a [f32],
    cloud: CloudKind,
    image: (u32, u32),
) -> Result<(&'a [[f32; 4]], Camera), Drop> {
    let view = DepthFrame::view(depth, payload)?;
    let pts = match cloud {
        CloudKind::Stereo => view.stereo_points,
        CloudKind::Lidar => view.lidar_points,
    };
    let (points, _) = pts.as_chunks::<4>();
    let (w, h) = if depth.width > 0 && depth.height > 0 {
        (depth.width, depth.height)
    } else {
        image
    };
    let cam = Camera::new(&depth.calib.p2, w, h)?;
    Ok((points, cam))
}

impl prop3d_stage::Processor for Processor {
    const STAGE: StageId = StageId::Proposals;
    const NAME: &'static str = "proposals";
    type Inputs = Join<DepthFrame, GroundPlaneMsg>;
    type Output = ProposalSet;
    type Error = Drop;

    fn output(&self) -> Topic<ProposalSet> {
        PROPOSALS
    }
    fn inputs(&self) -> JoinSpec<DepthFrame, GroundPlaneMsg> {
        JoinSpec {
            a: DEPTH,
            b: GROUND,
            timeout: JOIN_TIMEOUT,
        }
    }
    fn initial_len(&self) -> usize {
        self.max_output()
    }
    fn prepare(
        &mut self,
        _: &(Received<DepthFrame>, Received<GroundPlaneMsg>),
    ) -> Result<usize, Drop> {
        // Loaned at the maximum: the count is known after NMS (wire v2, `len >= count`).
        Ok(self.max_output())
    }
    fn process(
        &mut self,
        (depth, ground): &(Received<DepthFrame>, Received<GroundPlaneMsg>),
        out: Out<'_, ProposalSet>,
    ) -> Result<(), Drop> {
        let dh = depth.header();
        let n = self.propose(dh, depth.payload(), ground.payload(), out.payload)?;
        let (w, h) = self.image_size(dh);
        // The frame header (with the ground branch's stamps merged) is the runner's.
        *out.header = ProposalHeader {
            frame: out.header.frame,
            count: n as u32,
            _reserved: 0,
            image_width: w,
            image_height: h,
            calib: dh.calib,
        };
        Ok(())
    }
    fn describe(&self) -> String {
        format!(
            "mode {:?}, k {}, isa {:?}",
            self.mode,
            self.stage.config().k,
            self.stage.isa()
        )
    }
}

impl prop3d_stage::FromConfig for Processor {
    fn from_config(setup: &Setup<'_>) -> anyhow::Result<Self> {
        let section: ProposalsSection = setup.file.section("proposals")?;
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
    section: &ProposalsSection,
    mode: InputMode,
    instance: &str,
    stop: impl Fn() -> bool,
) -> anyhow::Result<()> {
    prop3d_stage::run(bus, Processor::new(section, mode)?, instance, stop)
}
