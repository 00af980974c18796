//! The `prop3d-depth` daemon: subscribes to `StereoFrame` and/or `LidarScan` (by mode) and publishes a
//! `DepthFrame` per input frame (per frame-id pair in hybrid mode).
//!
//! [`DepthProcessor`] is the per-frame work, without iceoryx2: it owns every buffer (allocated in
//! [`DepthProcessor::new`]), rejects frames of the wrong size with a named [`FrameError`], and fills the
//! wire payload. [`run`] is the thin bus loop around it.

use crate::DepthError;
use crate::cloud::{LidarProjector, StereoProjector};
use crate::config::{DepthConfig, Mode};
use crate::sgm::{INVALID_DISP, Sgm, rgb_to_gray};
use prop3d_frames::{
    Calib, DepthHeader, DepthSource, FrameHeader, LidarHeader, LidarPoint, LidarScan,
    MAX_LIDAR_POINTS, PixelFormat, StageId, StereoFrame, StereoHeader, WireError,
};
use prop3d_geometry::Calibration;
use std::mem::MaybeUninit;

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

/// Per-frame depth work with all buffers allocated once.
#[derive(Debug)]
pub struct DepthProcessor {
    cfg: DepthConfig,
    mode: Mode,
    w: usize,
    h: usize,
    sgm: Option<Sgm>,
    gray_l: Vec<u8>,
    gray_r: Vec<u8>,
    disp: Vec<f32>,
    stereo_pts: Vec<[f32; 4]>,
    n_stereo: usize,
    lidar_in: Vec<[f32; 4]>,
    lidar_pts: Vec<[f32; 4]>,
    n_lidar: usize,
    has_disp: bool,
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
            disp: vec![INVALID_DISP; n],
            stereo_pts: vec![[0.0; 4]; n],
            n_stereo: 0,
            lidar_in: vec![[0.0; 4]; nl],
            lidar_pts: vec![[0.0; 4]; nl],
            n_lidar: 0,
            has_disp: false,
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
        next.n_lidar = self.n_lidar;
        next.lidar_pts = std::mem::take(&mut self.lidar_pts);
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

    /// Matches a validated stereo pair and back-projects it. The previous LIDAR cloud is kept (hybrid).
    pub fn process_stereo(&mut self, h: &StereoHeader, payload: &[u8]) -> Result<(), FrameError> {
        let frame_id = h.frame.frame_id;
        let view = StereoFrame::view(h, payload)
            .map_err(|source| FrameError::Wire { frame_id, source })?;
        if !h.has_right() {
            return Err(FrameError::Wire {
                frame_id,
                source: prop3d_frames::WireError::OutOfRange {
                    message: "StereoFrame",
                    field: "views",
                    value: h.views.into(),
                    expected: "2: stereo matching needs the right image",
                },
            });
        }
        self.ensure_size(frame_id, h.width, h.height)?;
        let depth = |source| FrameError::Depth { frame_id, source };
        match PixelFormat::from_u32(h.format) {
            Some(PixelFormat::Rgb8) => {
                rgb_to_gray(view.left, &mut self.gray_l).map_err(depth)?;
                rgb_to_gray(view.right, &mut self.gray_r).map_err(depth)?;
            }
            _ => {
                self.gray_l.copy_from_slice(view.left);
                self.gray_r.copy_from_slice(view.right);
            }
        }
        let Some(sgm) = self.sgm.as_mut() else {
            return Err(depth(DepthError::BadConfig {
                field: "mode",
                value: 0,
                expected: "stereo or hybrid for stereo frames",
            }));
        };
        sgm.compute(&self.gray_l, &self.gray_r, &mut self.disp)
            .map_err(depth)?;
        let stereo = self.projectors(frame_id, &h.calib)?.stereo;
        self.n_stereo = stereo.project(
            &self.disp,
            self.w,
            Some(&self.gray_l),
            &self.cfg.cloud,
            &mut self.stereo_pts,
        );
        self.has_disp = true;
        Ok(())
    }

    /// Transforms and crops a validated LIDAR sweep.
    pub fn process_lidar(&mut self, h: &LidarHeader, pts: &[LidarPoint]) -> Result<(), FrameError> {
        let frame_id = h.frame.frame_id;
        <LidarScan as prop3d_frames::Message>::validate(h, pts)
            .map_err(|source| FrameError::Wire { frame_id, source })?;
        if pts.len() > self.lidar_in.len() {
            return Err(FrameError::TooManyPoints {
                frame_id,
                n: pts.len(),
                max: self.lidar_in.len(),
            });
        }
        for (d, p) in self.lidar_in.iter_mut().zip(pts) {
            *d = [p.x, p.y, p.z, p.reflectance];
        }
        let lidar = self.projectors(frame_id, &h.calib)?.lidar;
        let n = pts.len();
        self.n_lidar = lidar.project(
            &self.lidar_in[..n],
            self.w,
            self.h,
            &self.cfg.cloud,
            &mut self.lidar_pts,
        );
        Ok(())
    }

    /// The header of the depth frame for `frame` (after the process calls of this frame). `image`: the
    /// stereo message whose left image the frame carries on (wire v2), if any.
    pub fn header(
        &self,
        frame: FrameHeader,
        calib: Calib,
        image: Option<&StereoHeader>,
    ) -> DepthHeader {
        let source = match self.mode {
            Mode::Stereo => DepthSource::Stereo,
            Mode::Lidar => DepthSource::Lidar,
            Mode::Hybrid => DepthSource::Hybrid,
        };
        let stereo = self.mode != Mode::Lidar && self.has_disp;
        let lidar = self.mode != Mode::Stereo;
        let proj = self.calib.as_ref().map(|c| c.stereo);
        DepthHeader {
            frame,
            source: source as u32,
            width: if stereo { self.w as u32 } else { 0 },
            height: if stereo { self.h as u32 } else { 0 },
            n_stereo_points: if stereo { self.n_stereo as u32 } else { 0 },
            n_lidar_points: if lidar { self.n_lidar as u32 } else { 0 },
            image_format: image.map_or(0, |i| i.format),
            image_width: image.map_or(0, |i| i.width),
            image_height: image.map_or(0, |i| i.height),
            focal_px: calib.focal_px(),
            baseline_m: if stereo {
                calib.baseline_m()
            } else {
                proj.map_or(0.0, |_| calib.baseline_m())
            },
            calib,
        }
    }

    /// Payload length for `header`.
    pub fn payload_len(header: &DepthHeader) -> usize {
        header.width as usize * header.height as usize
            + 4 * (header.n_stereo_points as usize + header.n_lidar_points as usize)
            + header.image_elems()
    }

    /// Writes the payload `header` describes into `dst` (`payload_len(header)` elements); `image` is the
    /// left image the header announces (`header.image_bytes()` bytes, empty without one).
    pub fn fill(&self, header: &DepthHeader, image: &[u8], dst: &mut [MaybeUninit<f32>]) {
        let nd = header.width as usize * header.height as usize;
        let ns = header.n_stereo_points as usize;
        let nl = header.n_lidar_points as usize;
        let (d_disp, rest) = dst.split_at_mut(nd.min(dst.len()));
        for (o, &v) in d_disp.iter_mut().zip(&self.disp) {
            o.write(v);
        }
        let (d_st, rest) = rest.split_at_mut((4 * ns).min(rest.len()));
        for (o, v) in d_st.iter_mut().zip(self.stereo_pts[..ns].iter().flatten()) {
            o.write(*v);
        }
        let (d_li, d_img) = rest.split_at_mut((4 * nl).min(rest.len()));
        for (o, v) in d_li.iter_mut().zip(self.lidar_pts[..nl].iter().flatten()) {
            o.write(*v);
        }
        let n_img = d_img.len() * 4;
        // SAFETY: MaybeUninit<u8> has alignment 1 and the byte view covers exactly the element range.
        let bytes: &mut [MaybeUninit<u8>] =
            unsafe { core::slice::from_raw_parts_mut(d_img.as_mut_ptr().cast(), n_img) };
        let n = image.len().min(n_img);
        for (o, &b) in bytes[..n].iter_mut().zip(image) {
            o.write(b);
        }
        for o in &mut bytes[n..] {
            o.write(0);
        }
    }
}

/// The daemon loop: `prop3d-depth --config pipeline.toml` (section `[depth]`).
pub mod daemon {
    use super::*;
    use anyhow::Context;
    use prop3d_bus::{
        Bus, DEPTH, Join2, LIDAR, PublishError, STEREO, StatsReporter, Wake, wait_loop,
    };
    use prop3d_config::StageArgs;
    use std::time::Duration;

    /// The value of a receive, with its error logged.
    fn received<T>(r: Result<Option<T>, prop3d_bus::BusError>) -> Option<T> {
        r.unwrap_or_else(|e| {
            tracing::error!("receive: {e}");
            None
        })
    }

    /// The left image a depth frame carries on: its stereo header and bytes.
    type Image<'a> = Option<(&'a StereoHeader, &'a [u8])>;

    fn publish(
        p: &mut prop3d_bus::Pub<prop3d_frames::DepthFrame>,
        proc_: &DepthProcessor,
        frame: FrameHeader,
        calib: Calib,
        received_ns: u64,
        image: Image<'_>,
    ) -> anyhow::Result<()> {
        let header = proc_.header(frame, calib, image.map(|i| i.0));
        let len = DepthProcessor::payload_len(&header);
        let bytes = image.map_or(&[][..], |(h, b)| &b[..h.image_bytes().min(b.len())]);
        p.publish(len, header, received_ns, |h, dst| {
            proc_.fill(h, bytes, dst);
            Ok::<(), std::convert::Infallible>(())
        })
        .map_err(|e| match e {
            PublishError::Bus(b) => anyhow::Error::from(b),
            PublishError::Fill(never) => match never {},
        })?;
        Ok(())
    }

    /// Runs the stage until SIGTERM/SIGINT.
    pub fn run(args: &StageArgs, mode_override: Option<Mode>) -> anyhow::Result<()> {
        let file = args.config_file()?;
        let cfg: DepthConfig = file.section("depth")?;
        let pipeline: prop3d_config::PipelineSection = file.section("pipeline")?;
        let mode = mode_override.or(cfg.mode).unwrap_or(pipeline.mode);
        let bus = Bus::with_prefix("prop3d-depth", &args.prefix())?;
        // The source publishes a left image in LIDAR mode only for a pipeline with a scoring stage;
        // depth carries it on in the depth frame.
        let lidar_image = pipeline.stages.iter().any(|s| s == "scoring");
        run_on(
            &bus,
            cfg,
            mode,
            lidar_image,
            args.instance.as_deref().unwrap_or("depth"),
            || false,
        )
    }

    /// The loop on an existing bus; `stop()` is polled after every wake-up (tests use it).
    /// `lidar_image`: in LIDAR mode, also take the left image the source publishes and carry it on.
    pub fn run_on(
        bus: &Bus,
        cfg: DepthConfig,
        mode: Mode,
        lidar_image: bool,
        instance: &str,
        stop: impl Fn() -> bool,
    ) -> anyhow::Result<()> {
        let mut proc_ = DepthProcessor::new(cfg, mode).context("depth configuration")?;
        // Sized for the initial frame size; the shared memory grows if larger frames come.
        let (w, h) = proc_.size();
        let stereo_sub = if mode != Mode::Lidar || lidar_image {
            Some(bus.subscriber(STEREO)?)
        } else {
            None
        };
        let lidar_sub = if mode != Mode::Stereo {
            Some(bus.subscriber(LIDAR)?)
        } else {
            None
        };
        let mut publisher = bus.publisher(DEPTH, StageId::Depth, w * h * 6 + 4 * 120_000)?;
        let mut stats = StatsReporter::new(bus, StageId::Depth, instance)?;
        let mut join = Join2::<StereoFrame, LidarScan>::new(3, 500_000_000);
        let mut rejected = 0u64;
        let mut listeners = Vec::new();
        if let Some(s) = &stereo_sub {
            listeners.push(s.listener());
        }
        if let Some(s) = &lidar_sub {
            listeners.push(s.listener());
        }
        tracing::info!(?mode, width = w, height = h, isa = ?proc_.sgm.as_ref().map(|s| s.isa()), "depth ready");
        let exit = wait_loop(&listeners, Duration::from_millis(200), |wake| {
            if wake == Wake::Data {
                let t0 = prop3d_frames::now_ns();
                let mut finish = |proc_: &DepthProcessor,
                                  stats: &mut StatsReporter,
                                  res: Result<(), FrameError>,
                                  frame: &FrameHeader,
                                  calib: Calib,
                                  received: u64,
                                  image: Image<'_>| {
                    match res {
                        Ok(()) => {
                            if let Err(e) =
                                publish(&mut publisher, proc_, *frame, calib, received, image)
                            {
                                prop3d_bus::ledger::report_rejected(frame);
                                tracing::error!(frame = frame.frame_id, "publish failed: {e:#}");
                            }
                            stats.record_busy(prop3d_frames::now_ns().saturating_sub(t0));
                        }
                        Err(e) => {
                            rejected += 1;
                            prop3d_bus::ledger::report_rejected(frame);
                            if rejected % prop3d_bus::WARN_EVERY == 1 {
                                tracing::warn!(rejected, "dropped: {e}");
                            }
                        }
                    }
                };
                match (mode, &stereo_sub, &lidar_sub) {
                    (Mode::Hybrid | Mode::Lidar, Some(s), Some(l)) => {
                        if let Some((rs, rl)) = received(join.poll(s, l)) {
                            // What the receive dropped goes to the ledger before the frame's work.
                            stats.flush_ledger();
                            let res = if mode == Mode::Hybrid {
                                proc_.process_stereo(rs.header(), rs.payload())
                            } else {
                                Ok(())
                            }
                            .and_then(|()| proc_.process_lidar(rl.header(), rl.payload()));
                            let image = Some((rs.header(), rs.payload()));
                            finish(
                                &proc_,
                                &mut stats,
                                res,
                                rs.frame(),
                                rs.header().calib,
                                rs.received_ns,
                                image,
                            );
                        }
                    }
                    (_, Some(s), None) => {
                        if let Some(r) = received(s.receive_newest()) {
                            stats.flush_ledger();
                            let res = proc_.process_stereo(r.header(), r.payload());
                            let image = Some((r.header(), r.payload()));
                            finish(
                                &proc_,
                                &mut stats,
                                res,
                                r.frame(),
                                r.header().calib,
                                r.received_ns,
                                image,
                            );
                        }
                    }
                    (_, None, Some(l)) => {
                        if let Some(r) = received(l.receive_newest()) {
                            stats.flush_ledger();
                            let res = proc_.process_lidar(r.header(), r.payload());
                            finish(
                                &proc_,
                                &mut stats,
                                res,
                                r.frame(),
                                r.header().calib,
                                r.received_ns,
                                None,
                            );
                        }
                    }
                    _ => {}
                }
            }
            let counts = [
                stereo_sub.as_ref().map(|s| s.counts()).unwrap_or_default(),
                lidar_sub.as_ref().map(|s| s.counts()).unwrap_or_default(),
            ];
            stats.update(&counts, rejected, publisher.sent());
            !stop()
        })?;
        stats.maybe_publish(true);
        tracing::info!(?exit, frames = publisher.sent(), rejected, "depth stopped");
        Ok(())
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
        cfg.sgm.num_disparities = 32;
        DepthProcessor::new(cfg, mode).expect("processor")
    }

    #[test]
    fn wrong_size_and_malformed_frames_give_named_errors() {
        let mut p = processor(Mode::Hybrid);
        let h = StereoHeader {
            frame: FrameHeader::new(7, 0),
            width: 80,
            height: 32,
            format: PixelFormat::Gray8 as u32,
            views: 2,
            calib: calib(),
        };
        let err = p
            .process_stereo(&h, &vec![0u8; 2 * 80 * 32])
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
        p.process_stereo(&small, &vec![0u8; 2 * 48 * 32])
            .expect("adapted");
        assert_eq!(p.size(), (48, 32));
        // A payload shorter than the header says is caught by the wire validation.
        let h = StereoHeader { width: 64, ..h };
        let err = p.process_stereo(&h, &[0u8; 10]).expect_err("short payload");
        assert!(matches!(err, FrameError::Wire { frame_id: 7, .. }), "{err}");
        // A left-only frame (LIDAR mode's image for scoring) cannot be matched.
        let left_only = StereoHeader { views: 1, ..h };
        let err = p
            .process_stereo(&left_only, &vec![0u8; 64 * 32])
            .expect_err("left only");
        assert!(err.to_string().contains("views"), "{err}");
        // A LIDAR header whose point count disagrees with the payload.
        let lh = LidarHeader {
            frame: FrameHeader::new(8, 0),
            n_points: 3,
            _reserved: 0,
            calib: calib(),
        };
        let err = p
            .process_lidar(&lh, &[LidarPoint::default()])
            .expect_err("count mismatch");
        assert!(matches!(err, FrameError::Wire { frame_id: 8, .. }), "{err}");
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
        p.process_lidar(&lh, &pts).expect("lidar");
        let h = StereoHeader {
            frame: FrameHeader::new(9, 0),
            width: 64,
            height: 32,
            format: PixelFormat::Gray8 as u32,
            views: 2,
            calib: calib(),
        };
        let img: Vec<u8> = (0..2 * 64 * 32).map(|i| ((i * 7919) % 251) as u8).collect();
        p.process_stereo(&h, &img).expect("stereo");
        // The frame carries the left image on (wire v2).
        let left = &img[..h.image_bytes()];
        let hdr = p.header(h.frame, h.calib, Some(&h));
        assert_eq!(hdr.source, DepthSource::Hybrid as u32);
        assert_eq!((hdr.width, hdr.height, hdr.n_lidar_points), (64, 32, 1));
        assert_eq!((hdr.image_width, hdr.image_height), (64, 32));
        let mut buf = vec![MaybeUninit::new(0f32); DepthProcessor::payload_len(&hdr)];
        p.fill(&hdr, left, &mut buf);
        // SAFETY: every element was initialised above.
        let data: Vec<f32> = buf.iter().map(|v| unsafe { v.assume_init() }).collect();
        let view = prop3d_frames::DepthFrame::view(&hdr, &data).expect("valid depth frame");
        assert_eq!(view.lidar_points, &[0.0, 0.0, 10.0, 0.5]);
        assert_eq!(view.stereo_points.len(), 4 * hdr.n_stereo_points as usize);
        assert_eq!(view.image, left, "the image comes back byte for byte");
    }
}
