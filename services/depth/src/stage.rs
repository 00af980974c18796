//! The `prop3d-depth` daemon: subscribes to `StereoFrame` and/or `LidarScan` (by mode) and publishes a
//! `DepthFrame` per input frame (per frame-id pair in hybrid mode).
//!
//! [`DepthProcessor`] is the per-frame work, without iceoryx2: it owns every buffer (allocated in
//! [`DepthProcessor::new`]), rejects frames of the wrong size with a named [`FrameError`], and writes the
//! wire payload in place. [`daemon::DepthStage`] is the `prop3d_stage::Processor` the runtime runs.

use crate::DepthError;
use crate::cloud::{LidarProjector, StereoProjector};
use crate::config::{DepthConfig, Mode};
use crate::sgm::{Sgm, rgb_to_gray};
use prop3d_frames::{
    Calib, DepthHeader, DepthSource, FrameHeader, LidarHeader, LidarPoint, LidarScan,
    MAX_LIDAR_POINTS, PixelFormat, StageId, StereoFrame, StereoHeader, WireError,
};
use prop3d_geometry::Calibration;

/// Why one frame was dropped. Each variant names the frame and the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error(
        "frame {frame_id}: {width}x{height} pair, larger than this stage's limit [depth] width x height = {expected_w}x{expected_h}"
    )]
    WrongSize {
        frame_id: u64,
        width: u32,
        height: u32,
        expected_w: u32,
        expected_h: u32,
    },
    #[error("frame {frame_id}: {n} LIDAR points, at most {max}")]
    TooManyPoints { frame_id: u64, n: usize, max: usize },
    #[error("frame {frame_id}: calibration: {reason}")]
    Calibration { frame_id: u64, reason: String },
    #[error("frame {frame_id}: {source}")]
    Wire { frame_id: u64, source: WireError },
    #[error("frame {frame_id}: {source}")]
    Depth { frame_id: u64, source: DepthError },
}

/// Projectors of the last calibration seen (rebuilt only when it changes).
#[derive(Debug)]
struct CalibCache {
    calib: Calib,
    stereo: StereoProjector,
    lidar: LidarProjector,
}

/// One frame's inputs: the stereo pair (or, in LIDAR mode, the left image alone) and the LIDAR sweep.
#[derive(Debug, Clone, Copy, Default)]
pub struct DepthInput<'a> {
    pub stereo: Option<(&'a StereoHeader, &'a [u8])>,
    pub lidar: Option<(&'a LidarHeader, &'a [LidarPoint])>,
}

impl DepthInput<'_> {
    /// The frame's id, for errors.
    pub fn frame_id(&self) -> u64 {
        self.stereo
            .map(|s| s.0.frame.frame_id)
            .or(self.lidar.map(|l| l.0.frame.frame_id))
            .unwrap_or(0)
    }

    /// The calibration the frame carries (the stereo message's when both come).
    pub fn calib(&self) -> Calib {
        self.stereo
            .map(|s| s.0.calib)
            .or(self.lidar.map(|l| l.0.calib))
            .unwrap_or_default()
    }
}

/// Per-frame depth work with all buffers allocated once. It writes the depth frame in place: SGM's
/// disparity, the stereo points, the LIDAR points and the left image go straight into the output
/// slice (the loaned shared memory in the daemon), in the wire layout.
#[derive(Debug)]
pub struct DepthProcessor {
    cfg: DepthConfig,
    mode: Mode,
    w: usize,
    h: usize,
    sgm: Option<Sgm>,
    gray_l: Vec<u8>,
    gray_r: Vec<u8>,
    lidar_in: Vec<[f32; 4]>,
    calib: Option<CalibCache>,
}

impl DepthProcessor {
    /// Allocates everything in `mode` for KITTI-sized frames, or for `cfg.width x cfg.height` if that
    /// limit is smaller. A frame of another size within the limit reallocates once (see
    /// [`DepthProcessor::ensure_size`]).
    pub fn new(cfg: DepthConfig, mode: Mode) -> Result<Self, DepthError> {
        let w = cfg.width.min(crate::config::INITIAL_SIZE.0) as usize;
        let h = cfg.height.min(crate::config::INITIAL_SIZE.1) as usize;
        Self::with_size(cfg, mode, w, h)
    }

    fn with_size(cfg: DepthConfig, mode: Mode, w: usize, h: usize) -> Result<Self, DepthError> {
        let stereo = mode != Mode::Lidar;
        let lidar = mode != Mode::Stereo;
        let n = if stereo { w * h } else { 0 };
        let sgm = if stereo {
            Some(Sgm::new(w, h, cfg.sgm.clone())?)
        } else {
            None
        };
        let nl = if lidar { MAX_LIDAR_POINTS as usize } else { 0 };
        Ok(Self {
            mode,
            w,
            h,
            sgm,
            gray_l: vec![0; n],
            gray_r: vec![0; n],
            lidar_in: vec![[0.0; 4]; nl],
            calib: None,
            cfg,
        })
    }

    /// The mode this processor runs in.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The frame size the buffers are allocated for.
    pub fn size(&self) -> (usize, usize) {
        (self.w, self.h)
    }

    /// The instruction set SGM runs on (None in LIDAR mode).
    pub fn isa(&self) -> Option<prop3d_simd::Isa> {
        self.sgm.as_ref().map(Sgm::isa)
    }

    /// The most payload elements a frame of the current size takes, with an image of `image_bytes`.
    pub fn max_len(&self, image_bytes: usize) -> usize {
        let stereo = if self.mode != Mode::Lidar {
            self.w * self.h * (1 + 4)
        } else {
            0
        };
        let lidar = if self.mode != Mode::Stereo {
            4 * self.lidar_in.len()
        } else {
            0
        };
        stereo + lidar + image_bytes.div_ceil(4)
    }

    /// Adapts to a frame of `width x height`: within the configured limit, the buffers are reallocated
    /// when the size changes (once per change, logged; not on the per-frame path of a steady stream);
    /// beyond it the frame is refused, so a publisher cannot make the stage allocate without bound.
    pub fn ensure_size(
        &mut self,
        frame_id: u64,
        width: u32,
        height: u32,
    ) -> Result<(), FrameError> {
        if (width as usize, height as usize) == (self.w, self.h) {
            return Ok(());
        }
        if width > self.cfg.width || height > self.cfg.height || width == 0 || height == 0 {
            return Err(FrameError::WrongSize {
                frame_id,
                width,
                height,
                expected_w: self.cfg.width,
                expected_h: self.cfg.height,
            });
        }
        tracing::info!(
            frame = frame_id,
            from = format!("{}x{}", self.w, self.h),
            to = format!("{width}x{height}"),
            "frame size changed: reallocating the depth buffers"
        );
        let mut next =
            Self::with_size(self.cfg.clone(), self.mode, width as usize, height as usize)
                .map_err(|source| FrameError::Depth { frame_id, source })?;
        next.lidar_in = std::mem::take(&mut self.lidar_in);
        *self = next;
        Ok(())
    }

    fn projectors(&mut self, frame_id: u64, c: &Calib) -> Result<&CalibCache, FrameError> {
        if self.calib.as_ref().is_none_or(|k| k.calib != *c) {
            let calib = Calibration::from_arrays(&c.p2, &c.p3, &c.r0_rect, &c.tr_velo_to_cam)
                .map_err(|e| FrameError::Calibration {
                    frame_id,
                    reason: e.to_string(),
                })?;
            self.calib = Some(CalibCache {
                calib: *c,
                stereo: StereoProjector::new(&calib),
                lidar: LidarProjector::new(&calib),
            });
        }
        self.calib.as_ref().ok_or(FrameError::Calibration {
            frame_id,
            reason: "no calibration".into(),
        })
    }

    /// Checks a frame's inputs against the mode and the limits, adapts to its size, and returns the
    /// payload length to give [`DepthProcessor::write`] (the most this frame can take).
    pub fn prepare(&mut self, input: &DepthInput<'_>) -> Result<usize, FrameError> {
        let frame_id = input.frame_id();
        let needs_pair = self.mode != Mode::Lidar;
        let wire = |source| FrameError::Wire { frame_id, source };
        if needs_pair && input.stereo.is_none() {
            return Err(wire(WireError::OutOfRange {
                message: "StereoFrame",
                field: "views",
                value: 0,
                expected: "a stereo pair in stereo and hybrid modes",
            }));
        }
        if self.mode != Mode::Stereo && input.lidar.is_none() {
            return Err(wire(WireError::OutOfRange {
                message: "LidarScan",
                field: "n_points",
                value: 0,
                expected: "a LIDAR sweep in LIDAR and hybrid modes",
            }));
        }
        let mut image_bytes = 0;
        if let Some((h, payload)) = input.stereo {
            StereoFrame::view(h, payload).map_err(wire)?;
            if needs_pair {
                if !h.has_right() {
                    return Err(wire(WireError::OutOfRange {
                        message: "StereoFrame",
                        field: "views",
                        value: h.views.into(),
                        expected: "2: stereo matching needs the right image",
                    }));
                }
                self.ensure_size(frame_id, h.width, h.height)?;
            }
            image_bytes = h.image_bytes();
        }
        if let Some((h, pts)) = input.lidar {
            <LidarScan as prop3d_frames::Message>::validate(h, pts).map_err(wire)?;
            if pts.len() > self.lidar_in.len() {
                return Err(FrameError::TooManyPoints {
                    frame_id,
                    n: pts.len(),
                    max: self.lidar_in.len(),
                });
            }
        }
        Ok(self.max_len(image_bytes))
    }

    /// Builds the depth frame of `input` into `out` (at least [`DepthProcessor::prepare`]'s length):
    /// disparity and stereo cloud (stereo, hybrid), LIDAR cloud (LIDAR, hybrid), then the left image;
    /// fills every field of `header` but its frame header. Returns the elements used.
    pub fn write(
        &mut self,
        input: &DepthInput<'_>,
        header: &mut DepthHeader,
        out: &mut [f32],
    ) -> Result<usize, FrameError> {
        let frame_id = input.frame_id();
        let calib = input.calib();
        let depth = |source| FrameError::Depth { frame_id, source };
        let image = input.stereo.map(|(h, _)| h);
        let needed = self.max_len(image.map_or(0, StereoHeader::image_bytes));
        if out.len() < needed {
            return Err(depth(DepthError::BadConfig {
                field: "output",
                value: out.len() as i64,
                expected: "at least the length prepare() returned",
            }));
        }
        let (mut n_disp, mut n_stereo, mut n_lidar) = (0, 0, 0);
        let (w, h) = (self.w, self.h);
        if self.mode != Mode::Lidar
            && let Some((sh, payload)) = input.stereo
        {
            let view = StereoFrame::view(sh, payload)
                .map_err(|source| FrameError::Wire { frame_id, source })?;
            match PixelFormat::from_u32(sh.format) {
                Some(PixelFormat::Rgb8) => {
                    rgb_to_gray(view.left, &mut self.gray_l).map_err(depth)?;
                    rgb_to_gray(view.right, &mut self.gray_r).map_err(depth)?;
                }
                _ => {
                    self.gray_l.copy_from_slice(view.left);
                    self.gray_r.copy_from_slice(view.right);
                }
            }
            let (disp, rest) = out.split_at_mut(w * h);
            let Some(sgm) = self.sgm.as_mut() else {
                return Err(depth(DepthError::BadConfig {
                    field: "mode",
                    value: 0,
                    expected: "stereo or hybrid for stereo frames",
                }));
            };
            sgm.compute(&self.gray_l, &self.gray_r, disp)
                .map_err(depth)?;
            let stereo = self.projectors(frame_id, &calib)?.stereo;
            let (points, _) = rest.as_chunks_mut::<4>();
            n_stereo = tracing::trace_span!("stereo cloud")
                .in_scope(|| stereo.project(disp, w, Some(&self.gray_l), &self.cfg.cloud, points));
            n_disp = w * h;
        }
        let mut at = n_disp + 4 * n_stereo;
        if self.mode != Mode::Stereo
            && let Some((lh, pts)) = input.lidar
        {
            for (d, p) in self.lidar_in.iter_mut().zip(pts) {
                *d = [p.x, p.y, p.z, p.reflectance];
            }
            let lidar = self.projectors(frame_id, &lh.calib)?.lidar;
            let (points, _) = out[at..].as_chunks_mut::<4>();
            n_lidar = tracing::trace_span!("lidar cloud").in_scope(|| {
                lidar.project(&self.lidar_in[..pts.len()], w, h, &self.cfg.cloud, points)
            });
            at += 4 * n_lidar;
        }
        if let Some((sh, payload)) = input.stereo {
            let bytes = &payload[..sh.image_bytes().min(payload.len())];
            let dst = &mut out[at..at + bytes.len().div_ceil(4)];
            for (o, c) in dst.iter_mut().zip(bytes.chunks(4)) {
                let mut b = [0u8; 4];
                b[..c.len()].copy_from_slice(c);
                *o = f32::from_ne_bytes(b);
            }
            at += dst.len();
        }
        let source = match self.mode {
            Mode::Stereo => DepthSource::Stereo,
            Mode::Lidar => DepthSource::Lidar,
            Mode::Hybrid => DepthSource::Hybrid,
        };
        let stereo = n_disp > 0;
        *header = DepthHeader {
            frame: header.frame,
            source: source as u32,
            width: if stereo { w as u32 } else { 0 },
            height: if stereo { h as u32 } else { 0 },
            n_stereo_points: n_stereo as u32,
            n_lidar_points: n_lidar as u32,
            image_format: image.map_or(0, |i| i.format),
            image_width: image.map_or(0, |i| i.width),
            image_height: image.map_or(0, |i| i.height),
            focal_px: calib.focal_px(),
            baseline_m: calib.baseline_m(),
            calib,
        };
        Ok(at)
    }

    /// A whole depth frame in memory, for tools and tests without the bus: the header (with `frame`)
    /// and the payload exactly as the daemon publishes it. `out` is reused (grown once).
    pub fn frame_into(
        &mut self,
        frame: FrameHeader,
        input: &DepthInput<'_>,
        out: &mut Vec<f32>,
    ) -> Result<DepthHeader, FrameError> {
        let len = self.prepare(input)?;
        out.resize(len, 0.0);
        let mut header = DepthHeader {
            frame,
            ..DepthHeader::default()
        };
        let used = self.write(input, &mut header, out)?;
        out.truncate(used);
        Ok(header)
    }
}

/// The daemon: `prop3d-depth --config pipeline.toml` (section `[depth]`), a `prop3d_stage::Processor`.
pub mod daemon {
    use super::*;
    use anyhow::Context;
    use prop3d_bus::{Bus, DEPTH, LIDAR, STEREO, Topic};
    use prop3d_config::StageArgs;
    use prop3d_stage::{Either, EitherItem, EitherSpec, JoinSpec, Out, Setup};
    use std::time::Duration;

    /// How long a stereo frame waits for its LIDAR sweep (or the reverse).
    const JOIN_TIMEOUT: Duration = Duration::from_millis(500);

    /// The depth stage as the runtime runs it.
    #[derive(Debug)]
    pub struct DepthStage {
        proc_: DepthProcessor,
        /// In LIDAR mode, also take the left image the source publishes and carry it on.
        lidar_image: bool,
    }

    impl DepthStage {
        pub fn new(cfg: DepthConfig, mode: Mode, lidar_image: bool) -> anyhow::Result<Self> {
            Ok(Self {
                proc_: DepthProcessor::new(cfg, mode).context("depth configuration")?,
                lidar_image,
            })
        }
    }

    fn input_of(item: &EitherItem<StereoFrame, LidarScan>) -> DepthInput<'_> {
        DepthInput {
            stereo: item.a.as_ref().map(|r| (r.header(), r.payload())),
            lidar: item.b.as_ref().map(|r| (r.header(), r.payload())),
        }
    }

    impl prop3d_stage::Processor for DepthStage {
        const STAGE: StageId = StageId::Depth;
        const NAME: &'static str = "depth";
        type Inputs = Either<StereoFrame, LidarScan>;
        type Output = prop3d_frames::DepthFrame;
        type Error = FrameError;

        fn output(&self) -> Topic<prop3d_frames::DepthFrame> {
            DEPTH
        }
        fn inputs(&self) -> EitherSpec<StereoFrame, LidarScan> {
            let both = JoinSpec {
                a: STEREO,
                b: LIDAR,
                timeout: JOIN_TIMEOUT,
            };
            match self.proc_.mode() {
                Mode::Stereo => EitherSpec::First(STEREO),
                Mode::Lidar if !self.lidar_image => EitherSpec::Second(LIDAR),
                Mode::Lidar | Mode::Hybrid => EitherSpec::Both(both),
            }
        }
        fn initial_len(&self) -> usize {
            // The shared memory grows if larger frames come.
            let (w, h) = self.proc_.size();
            self.proc_.max_len(3 * w * h)
        }
        fn prepare(
            &mut self,
            item: &EitherItem<StereoFrame, LidarScan>,
        ) -> Result<usize, FrameError> {
            self.proc_.prepare(&input_of(item))
        }
        fn process(
            &mut self,
            item: &EitherItem<StereoFrame, LidarScan>,
            out: Out<'_, prop3d_frames::DepthFrame>,
        ) -> Result<(), FrameError> {
            self.proc_
                .write(&input_of(item), out.header, out.payload)
                .map(|_| ())
        }
        fn describe(&self) -> String {
            let (w, h) = self.proc_.size();
            format!(
                "mode {:?}, {w}x{h}, isa {:?}",
                self.proc_.mode(),
                self.proc_.isa()
            )
        }
    }

    impl prop3d_stage::FromConfig for DepthStage {
        fn from_config(setup: &Setup<'_>) -> anyhow::Result<Self> {
            let cfg: DepthConfig = setup.file.section("depth")?;
            let mode = cfg.mode.unwrap_or(setup.pipeline.mode);
            // The source publishes a left image in LIDAR mode only for a pipeline with a scoring stage;
            // depth carries it on in the depth frame.
            let lidar_image = setup.pipeline.stages.iter().any(|s| s == "scoring");
            Self::new(cfg, mode, lidar_image)
        }
    }

    /// Runs the stage until SIGTERM/SIGINT; `mode_override` (the binary's `--mode`) wins over the
    /// config.
    pub fn run(args: &StageArgs, mode_override: Option<Mode>) -> anyhow::Result<()> {
        let Some(mode) = mode_override else {
            return prop3d_stage::run_node::<DepthStage>(args);
        };
        let file = args.config_file()?;
        let cfg: DepthConfig = file.section("depth")?;
        let pipeline: prop3d_config::PipelineSection = file.section("pipeline")?;
        let bus = Bus::with_prefix("prop3d-depth", &args.prefix())?;
        let lidar_image = pipeline.stages.iter().any(|s| s == "scoring");
        let stage = DepthStage::new(cfg, mode, lidar_image)?;
        let options = prop3d_stage::RunOptions {
            instance: args.instance.as_deref(),
            max_age: pipeline.max_age_ms.map(Duration::from_millis),
        };
        prop3d_stage::run_with(&bus, stage, &options, || false)
    }

    /// The stage on an existing bus; `stop()` is polled after every wake-up (tests use it).
    /// `lidar_image`: in LIDAR mode, also take the left image the source publishes and carry it on.
    pub fn run_on(
        bus: &Bus,
        cfg: DepthConfig,
        mode: Mode,
        lidar_image: bool,
        instance: &str,
        stop: impl Fn() -> bool,
    ) -> anyhow::Result<()> {
        prop3d_stage::run(
            bus,
            DepthStage::new(cfg, mode, lidar_image)?,
            instance,
            stop,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn calib() -> Calib {
        Calib {
            p2: [
                700.0, 0.0, 32.0, 0.0, 0.0, 700.0, 16.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            p3: [
                700.0, 0.0, 32.0, -350.0, 0.0, 700.0, 16.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            tr_velo_to_cam: [0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            ..Calib::default()
        }
    }

    fn processor(mode: Mode) -> DepthProcessor {
        let mut cfg = DepthConfig {
            width: 64,
            height: 32,
            ..DepthConfig::default()
        };
        cfg.sgm.num_disparities = 64;
        DepthProcessor::new(cfg, mode).expect("processor")
    }

    fn stereo<'a>(h: &'a StereoHeader, payload: &'a [u8]) -> DepthInput<'a> {
        DepthInput {
            stereo: Some((h, payload)),
            lidar: None,
        }
    }

    #[test]
    fn wrong_size_and_malformed_frames_give_named_errors() {
        let mut p = processor(Mode::Stereo);
        let h = StereoHeader {
            frame: FrameHeader::new(7, 0),
            width: 80,
            height: 32,
            format: PixelFormat::Gray8 as u32,
            views: 2,
            calib: calib(),
        };
        let err = p
            .prepare(&stereo(&h, &vec![0u8; 2 * 80 * 32]))
            .expect_err("over the limit");
        assert!(matches!(
            err,
            FrameError::WrongSize {
                frame_id: 7,
                width: 80,
                expected_w: 64,
                ..
            }
        ));
        assert!(err.to_string().contains("frame 7"), "{err}");
        assert_eq!(p.size(), (64, 32), "a refused frame changes nothing");
        // A smaller frame within the limit is adapted to.
        let small = StereoHeader { width: 48, ..h };
        let len = p
            .prepare(&stereo(&small, &vec![0u8; 2 * 48 * 32]))
            .expect("adapted");
        assert_eq!(p.size(), (48, 32));
        assert_eq!(len, 48 * 32 * 5 + (48 * 32usize).div_ceil(4));
        // A payload shorter than the header says is caught by the wire validation.
        let h = StereoHeader { width: 64, ..h };
        let err = p
            .prepare(&stereo(&h, &[0u8; 10]))
            .expect_err("short payload");
        assert!(matches!(err, FrameError::Wire { frame_id: 7, .. }), "{err}");
        // A left-only frame (LIDAR mode's image for scoring) cannot be matched.
        let left_only = StereoHeader { views: 1, ..h };
        let err = p
            .prepare(&stereo(&left_only, &vec![0u8; 64 * 32]))
            .expect_err("left only");
        assert!(err.to_string().contains("views"), "{err}");
        // Hybrid mode needs both inputs; a LIDAR header whose point count disagrees with the payload.
        let mut p = processor(Mode::Hybrid);
        let pair = vec![0u8; 2 * 64 * 32];
        let err = p.prepare(&stereo(&h, &pair)).expect_err("no sweep");
        assert!(err.to_string().contains("LIDAR"), "{err}");
        let lh = LidarHeader {
            frame: FrameHeader::new(8, 0),
            n_points: 3,
            _reserved: 0,
            calib: calib(),
        };
        let input = DepthInput {
            lidar: Some((&lh, &[LidarPoint::default()])),
            ..stereo(&h, &pair)
        };
        let err = p.prepare(&input).expect_err("count mismatch");
        assert!(matches!(err, FrameError::Wire { .. }), "{err}");
    }

    #[test]
    fn hybrid_frame_carries_both_clouds_in_their_segments() {
        let mut p = processor(Mode::Hybrid);
        let lh = LidarHeader {
            frame: FrameHeader::new(9, 0),
            n_points: 2,
            _reserved: 0,
            calib: calib(),
        };
        // One point 10 m ahead (in view), one behind the camera.
        let pts = [
            LidarPoint {
                x: 10.0,
                y: 0.0,
                z: 0.0,
                reflectance: 0.5,
            },
            LidarPoint {
                x: -10.0,
                y: 0.0,
                z: 0.0,
                reflectance: 0.5,
            },
        ];
        let h = StereoHeader {
            frame: FrameHeader::new(9, 0),
            width: 64,
            height: 32,
            format: PixelFormat::Gray8 as u32,
            views: 2,
            calib: calib(),
        };
        let img: Vec<u8> = (0..2 * 64 * 32).map(|i| ((i * 7919) % 251) as u8).collect();
        let input = DepthInput {
            stereo: Some((&h, &img)),
            lidar: Some((&lh, &pts)),
        };
        // Written into a longer, dirty buffer, as into a reused loan: only the used part counts.
        let len = p.prepare(&input).expect("prepare");
        let mut buf = vec![f32::NAN; len + 7];
        let mut hdr = DepthHeader {
            frame: h.frame,
            ..DepthHeader::default()
        };
        let used = p.write(&input, &mut hdr, &mut buf).expect("write");
        assert_eq!(hdr.source, DepthSource::Hybrid as u32);
        assert_eq!((hdr.width, hdr.height, hdr.n_lidar_points), (64, 32, 1));
        // The frame carries the left image on (wire v2).
        assert_eq!((hdr.image_width, hdr.image_height), (64, 32));
        let view = prop3d_frames::DepthFrame::view(&hdr, &buf).expect("valid depth frame");
        assert_eq!(
            used,
            <prop3d_frames::DepthFrame as prop3d_frames::Message>::used(&hdr, &buf).len()
        );
        assert_eq!(view.lidar_points, &[0.0, 0.0, 10.0, 0.5]);
        assert_eq!(view.stereo_points.len(), 4 * hdr.n_stereo_points as usize);
        let left = &img[..h.image_bytes()];
        assert_eq!(view.image, left, "the image comes back byte for byte");
        // The in-memory form is the same frame, exactly as long as it needs to be.
        let mut v = Vec::new();
        let again = p.frame_into(h.frame, &input, &mut v).expect("frame");
        assert_eq!(again, hdr);
        assert_eq!(v.len(), used);
        assert_eq!(
            v.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            buf[..used].iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
    }
}
