//! The `prop3d-proposals` daemon: subscribes to `DepthFrame` and `GroundPlane`, pairs them by frame id,
//! runs [`ProposalStage::process`] and publishes a `ProposalSet` with every box in one loaned buffer.
//!
//! The cloud is the frame's stereo points in stereo mode and its LIDAR points in LIDAR and hybrid modes
//! (DESIGN.md "Input modes"). The per-frame path allocates nothing: the stage's buffers come from `new`,
//! and the boxes are written into the loaned shared memory (after NMS, once their count is known).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use prop3d_bus::{
    Bus, DEPTH, GROUND, Join2, PROPOSALS, PublishError, StatsReporter, Wake, wait_loop,
};
use prop3d_config::{InputMode, PipelineSection, StageArgs};
use prop3d_frames::{
    DepthFrame, DepthHeader, GroundPlaneMsg, Proposal, ProposalHeader, StageId, now_ns,
};
use serde::Deserialize;

use crate::grid::{Camera, GridSpec};
use crate::model::{CloudKind, ProposalModel, Variant, default_model_dir};
use crate::stage::{ProposalStage, StageConfig};

use prop3d_bus::WARN_EVERY;
/// Frames waiting for their partner message, and how long (ns).
const JOIN_CAP: usize = prop3d_bus::qos::JOIN_MAX_PENDING;
const JOIN_TIMEOUT_NS: u64 = 500_000_000;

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

impl Default for ProposalsSection {
    fn default() -> Self {
        let s = StageConfig::default();
        Self {
            grid: s.grid,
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

/// The per-frame work: everything allocated in `new`.
#[derive(Debug)]
pub struct Processor {
    stage: ProposalStage,
    cloud: CloudKind,
    out: Vec<Proposal>,
    image: (u32, u32),
}

impl Processor {
    pub fn new(section: &ProposalsSection, mode: InputMode) -> anyhow::Result<Self> {
        let cloud = cloud_kind(mode);
        let dir = section.model_dir.clone().unwrap_or_else(default_model_dir);
        let model = ProposalModel::load(&dir, section.variant, cloud)
            .with_context(|| format!("loading the proposal model from {}", dir.display()))?;
        let (w, h) = (section.image_width.max(1242), section.image_height.max(376));
        let stage = ProposalStage::new(section.stage_config(), &model, w, h)
            .context("creating the proposal stage")?;
        let out = vec![Proposal::default(); stage.max_output()];
        Ok(Self {
            stage,
            cloud,
            out,
            image: (section.image_width, section.image_height),
        })
    }

    /// The proposals of the last `process` call (the first `n` it returned are valid).
    pub fn output(&self) -> &[Proposal] {
        &self.out
    }

    /// Most boxes one frame publishes.
    pub fn max_output(&self) -> usize {
        self.out.len()
    }

    /// Runs the stage on one validated frame pair; returns the number of proposals in `self.out`.
    pub fn process(
        &mut self,
        depth: &DepthHeader,
        payload: &[f32],
        plane: &[prop3d_frames::GroundPlane],
    ) -> Result<usize, Drop> {
        let (points, cam) = frame_input(depth, payload, self.cloud, self.image)?;
        let gp = plane.first().ok_or(Drop::NoPlane)?;
        let coeffs = [gp.normal[0], gp.normal[1], gp.normal[2], gp.offset];
        let (n, stats) = self.stage.process(points, coeffs, cam, &mut self.out)?;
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

/// Runs the stage until SIGTERM/SIGINT.
pub fn run(args: &StageArgs) -> anyhow::Result<()> {
    let file = args.config_file()?;
    let section: ProposalsSection = file.section("proposals")?;
    let pipeline: PipelineSection = file.section("pipeline")?;
    let bus = Bus::with_prefix("prop3d-proposals", &args.prefix())?;
    run_on(
        &bus,
        &section,
        pipeline.mode,
        args.instance.as_deref().unwrap_or("proposals"),
        || false,
    )
}

/// The loop on an existing bus; `stop()` is polled after every wake-up (tests use it).
pub fn run_on(
    bus: &Bus,
    section: &ProposalsSection,
    mode: InputMode,
    instance: &str,
    stop: impl Fn() -> bool,
) -> anyhow::Result<()> {
    let mut proc_ = Processor::new(section, mode)?;
    let depth_sub = bus.subscriber(DEPTH)?;
    let ground_sub = bus.subscriber(GROUND)?;
    let mut publisher = bus.publisher(PROPOSALS, StageId::Proposals, proc_.max_output())?;
    let mut stats = StatsReporter::new(bus, StageId::Proposals, instance)?;
    let mut join = Join2::<DepthFrame, GroundPlaneMsg>::new(JOIN_CAP, JOIN_TIMEOUT_NS);
    let mut rejected = 0u64;
    // The stage's own time per frame (from both inputs in hand to published), for the p50 / p99 in the
    // stop line: the sink's "stage proposals" runs from the depth frame's arrival, so it also holds
    // the wait for the ground plane. A ring of the latest `BUSY_RING`, allocated here.
    let mut busy = BusyRing::new();
    tracing::info!(
        ?mode,
        k = section.k,
        variant = ?section.variant,
        isa = ?proc_.stage.isa(),
        "proposals ready"
    );
    let listeners = [depth_sub.listener(), ground_sub.listener()];
    let exit = wait_loop(&listeners, Duration::from_millis(200), |wake| {
        if wake == Wake::Data {
            loop {
                let pair = match join.poll(&depth_sub, &ground_sub) {
                    Ok(Some(p)) => p,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::error!("receive: {e}");
                        break;
                    }
                };
                let (rd, rg) = pair;
                // What the join dropped goes to the ledger before the frame's work.
                stats.flush_ledger();
                let t0 = now_ns();
                match proc_.process(rd.header(), rd.payload(), rg.payload()) {
                    Ok(n) => {
                        let dh = rd.header();
                        let (w, h) = if dh.width > 0 {
                            (dh.width, dh.height)
                        } else {
                            proc_.image
                        };
                        // The ground branch's stamps travel on, so the sink shows the ground stage.
                        let mut frame = *rd.frame();
                        frame.merge_stamps(rg.frame());
                        let header = ProposalHeader {
                            frame,
                            count: n as u32,
                            _reserved: 0,
                            image_width: w,
                            image_height: h,
                            calib: dh.calib,
                        };
                        let src = &proc_.out[..n];
                        let res = publisher.publish(n, header, rd.received_ns, |_, dst| {
                            for (d, s) in dst.iter_mut().zip(src) {
                                d.write(*s);
                            }
                            Ok::<(), std::convert::Infallible>(())
                        });
                        if let Err(e) = res {
                            depth_sub.reject(rd.frame());
                            match e {
                                PublishError::Bus(b) => {
                                    tracing::error!(
                                        frame = header.frame.frame_id,
                                        "publish failed: {b}"
                                    )
                                }
                                PublishError::Fill(never) => match never {},
                            }
                        }
                        let ns = now_ns().saturating_sub(t0);
                        stats.record_busy(ns);
                        busy.push(ns);
                    }
                    Err(e) => {
                        rejected += 1;
                        depth_sub.reject(rd.frame());
                        if rejected % WARN_EVERY == 1 {
                            tracing::warn!(rejected, frame = rd.frame().frame_id, "dropped: {e}");
                        }
                    }
                }
            }
        }
        stats.update(
            &[depth_sub.counts(), ground_sub.counts()],
            rejected,
            publisher.sent(),
        );
        !stop()
    })?;
    stats.maybe_publish(true);
    let (p50, p99, max) = busy.summary_ms();
    tracing::info!(
        ?exit,
        frames = publisher.sent(),
        rejected,
        busy_p50_ms = format!("{p50:.1}"),
        busy_p99_ms = format!("{p99:.1}"),
        busy_max_ms = format!("{max:.1}"),
        "proposals stopped"
    );
    Ok(())
}

/// Busy times kept for the stop line's percentiles.
const BUSY_RING: usize = 4096;

/// The latest [`BUSY_RING`] busy times (ns), allocation-free after `new`.
struct BusyRing {
    v: Vec<u64>,
    next: usize,
}

impl BusyRing {
    fn new() -> Self {
        Self {
            v: Vec::with_capacity(BUSY_RING),
            next: 0,
        }
    }

    fn push(&mut self, ns: u64) {
        if self.v.len() < BUSY_RING {
            self.v.push(ns);
        } else {
            self.v[self.next] = ns;
        }
        self.next = (self.next + 1) % BUSY_RING;
    }

    /// `(p50, p99, max)` in ms (zeros when empty). Sorts a copy: called once, at the stop.
    fn summary_ms(&self) -> (f64, f64, f64) {
        let mut s = self.v.clone();
        s.sort_unstable();
        let at = |q: f64| {
            s.get(((s.len() as f64 - 1.0) * q).round() as usize)
                .map_or(0.0, |&v| v as f64 / 1e6)
        };
        (at(0.5), at(0.99), at(1.0))
    }
}

#[cfg(test)]
mod busy_tests {
    use super::*;

    #[test]
    fn busy_ring_keeps_the_latest_and_gives_percentiles() {
        let mut r = BusyRing::new();
        assert_eq!(r.summary_ms(), (0.0, 0.0, 0.0));
        // 1..=100 ms, then the ring wraps: the oldest values are overwritten by 1000 ms ones.
        for ms in 1..=100u64 {
            r.push(ms * 1_000_000);
        }
        assert_eq!(r.summary_ms(), (51.0, 99.0, 100.0));
        for _ in 0..BUSY_RING {
            r.push(1_000_000_000);
        }
        assert_eq!(r.summary_ms(), (1000.0, 1000.0, 1000.0));
    }
}
