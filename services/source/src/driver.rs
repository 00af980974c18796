//! The driver API: a camera or LIDAR driver of your own publishes its frames into a prop3d pipeline in
//! place of the replaying source stage. The frame contract (rectified images, calibration, stamps, the
//! ledger) is `docs/driver.md`; a whole driver is `examples/camera_driver.rs`.
//!
//! A [`Driver`] owns what the source stage owns: the stereo and LIDAR publishers, the telemetry that
//! makes it ready, the frame numbering (kept in the run directory across restarts), the admission bound
//! and the ledger reports. Each frame is [`Driver::begin`] ... [`Frame::commit`]; the images and points
//! are written by the driver straight into loaned shared memory, as a camera's DMA would.
//!
//! ```no_run
//! use prop3d_config::InputMode;
//! use prop3d_frames::{Calib, PixelFormat};
//! use prop3d_source::driver::{Capture, Driver, DriverConfig, Image};
//!
//! # fn grab(_left: &mut [u8], _right: &mut [u8]) -> Result<(), std::io::Error> { Ok(()) }
//! # fn main() -> anyhow::Result<()> {
//! let bus = prop3d_bus::Bus::with_prefix("my-camera", "")?;
//! let mut driver = Driver::open(&bus, DriverConfig::new(InputMode::Stereo))?;
//! let calib = Calib::kitti_2011_09_26(); // your rig's rectified P2, P3 (docs/driver.md)
//! let image = Image { width: 1242, height: 375, format: PixelFormat::Rgb8 };
//! while !prop3d_bus::shutdown_requested() {
//!     // The exposure's CLOCK_MONOTONIC and CLOCK_REALTIME stamps; `Capture::now()` when the
//!     // camera gives none.
//!     let capture = Capture::now();
//!     // `None`: the pipeline is full and this frame is skipped (and counted as such).
//!     let Some(mut frame) = driver.begin(capture) else { continue };
//!     // Written in place; on an error the frame is rejected (and counted) when dropped.
//!     frame.stereo(image, calib, |left, right| grab(left, right))?;
//!     frame.commit()?;
//! }
//! driver.finish();
//! # Ok(())
//! # }
//! ```

use std::path::PathBuf;

use prop3d_bus::{Bus, Pub, PublishError};
use prop3d_config::InputMode;
use prop3d_frames::{
    Calib, FrameHeader, LedgerEntry, LedgerKind, LidarHeader, LidarPoint, LidarScan, PixelFormat,
    StageId, StageStats, StereoFrame, StereoHeader, now_ns,
};
use prop3d_stage::StatsReporter;

use crate::Position;
use crate::gate::Gate;

/// How a driver runs.
#[derive(Debug, Clone)]
pub struct DriverConfig {
    /// What each frame carries: stereo (a left and right image), LIDAR (a sweep), or hybrid (both).
    pub mode: InputMode,
    /// LIDAR mode: each frame also carries its left image (one view), which a scoring stage needs.
    pub left_image: bool,
    /// `StageStats::instance`, shown by `prop3d status`.
    pub instance: String,
    /// The admission bound (`[source] max_in_flight`): [`Driver::begin`] skips a frame while this many
    /// are in the pipeline, before the driver writes it. 0: no bound.
    pub max_in_flight: u64,
    /// How long [`Driver::finish`] and [`Driver::wait_accounted`] wait for the sink, in seconds. 0 for a
    /// pipeline without a sink.
    pub sink_timeout_s: f64,
    /// Where the frame numbering is kept across restarts of the driver: the pipeline's run directory
    /// (`prop3d_config::run_dir(prefix)`, that is `$PROP3D_RUN_DIR/<prefix>` or `/tmp/prop3d/<prefix>`)
    /// by default.
    pub run_dir: Option<PathBuf>,
    /// The largest image side and sweep the driver will send: the size of the first loans (they grow
    /// when a frame is larger, up to the wire's maxima).
    pub initial_image: (u32, u32),
    pub initial_points: u32,
}

impl DriverConfig {
    /// The defaults of the source stage for `mode`: bound 2, KITTI-sized first loans, 10 s for the sink.
    pub fn new(mode: InputMode) -> Self {
        Self {
            mode,
            left_image: true,
            instance: "driver".into(),
            max_in_flight: crate::DEFAULT_MAX_IN_FLIGHT,
            sink_timeout_s: 10.0,
            run_dir: None,
            initial_image: (1242, 375),
            initial_points: 130_000,
        }
    }
}

/// When a frame was captured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capture {
    /// CLOCK_MONOTONIC ns of the exposure (the stamp end-to-end latency is measured from).
    pub sensor_ts_ns: u64,
    /// CLOCK_REALTIME ns of the same instant (for consumers on other hosts and for recordings).
    pub realtime_ns: u64,
    /// The dataset sample this frame is (KITTI id), or [`FrameHeader::LIVE`]: result files are then
    /// named by arrival order.
    pub sample_id: u64,
}

impl Capture {
    /// Captured now: for a sensor that gives no stamp of its own.
    pub fn now() -> Self {
        Self {
            sensor_ts_ns: now_ns(),
            realtime_ns: prop3d_frames::realtime_ns(),
            sample_id: FrameHeader::LIVE,
        }
    }

    /// The same capture, as dataset sample `id`.
    pub fn with_sample_id(self, id: u64) -> Self {
        Self {
            sample_id: id,
            ..self
        }
    }
}

/// The size and pixel format of each camera image of a frame (rectified, row-major, no padding).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
}

impl Image {
    /// Bytes of one image.
    pub fn len(&self) -> usize {
        let c = match self.format {
            PixelFormat::Gray8 => 1,
            PixelFormat::Rgb8 => 3,
        };
        self.width as usize * self.height as usize * c
    }

    /// An image of no pixel.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Why a frame could not be sent.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    /// The frame breaks the contract (size, count, what the mode needs); nothing of it was loaned.
    #[error("frame {seq}: {reason}")]
    Contract { seq: u64, reason: String },
    /// The driver's fill function failed; nothing of it was sent on that topic.
    #[error("frame {seq}: filling the {what}: {source}")]
    Fill {
        seq: u64,
        what: &'static str,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The bus refused the loan, or the message failed its validation (for example a non-finite point).
    #[error("frame {seq}: {source}")]
    Bus {
        seq: u64,
        source: prop3d_bus::BusError,
    },
}

impl DriverError {
    /// The error of publishing frame `seq`'s `what`: the bus's, or the driver's fill function's.
    fn publishing<E>(seq: u64, what: &'static str, e: PublishError<E>) -> Self
    where
        E: Into<Box<dyn std::error::Error + Send + Sync>>,
    {
        match e {
            PublishError::Bus(source) => Self::Bus { seq, source },
            PublishError::Fill(e) => Self::Fill {
                seq,
                what,
                source: e.into(),
            },
        }
    }
}

/// A driver's ports and counters.
#[derive(Debug)]
pub struct Driver {
    mode: InputMode,
    stereo: Option<Pub<StereoFrame>>,
    /// Images per stereo message: 2, or 1 (LIDAR mode with the left image).
    views: u32,
    lidar: Option<Pub<LidarScan>>,
    stats: StatsReporter,
    gate: Gate,
    pos: Position,
    next_frame_id: u64,
    sink_timeout_s: f64,
}

impl Driver {
    /// Creates the publishers, the telemetry and the ledger ports, and announces the driver as ready
    /// (its first `StageStats`). Start it after the pipeline's stages are ready (`prop3d run` with a
    /// stage list without `source`), so that no frame is sent before its subscribers exist.
    pub fn open(bus: &Bus, cfg: DriverConfig) -> anyhow::Result<Self> {
        let (w, h) = cfg.initial_image;
        let stereo_views = match cfg.mode {
            InputMode::Stereo | InputMode::Hybrid => 2,
            InputMode::Lidar if cfg.left_image => 1,
            InputMode::Lidar => 0,
        };
        let stereo = if stereo_views > 0 {
            Some(bus.publisher(
                prop3d_bus::STEREO,
                StageId::Source,
                stereo_views * w as usize * h as usize * 3,
            )?)
        } else {
            None
        };
        let lidar = match cfg.mode {
            InputMode::Lidar | InputMode::Hybrid => Some(bus.publisher(
                prop3d_bus::LIDAR,
                StageId::Source,
                cfg.initial_points as usize,
            )?),
            InputMode::Stereo => None,
        };
        let mut stats = StatsReporter::new(bus, StageId::Source, &cfg.instance)?;
        let dir = cfg
            .run_dir
            .clone()
            .unwrap_or_else(|| prop3d_config::run_dir(bus.prefix()));
        let pos = Position::open(&dir)?;
        let gate = Gate::new(bus, true, cfg.max_in_flight, pos.seq)?;
        stats.maybe_publish(true);
        tracing::info!(mode = ?cfg.mode, next_seq = pos.seq, "driver ready");
        Ok(Self {
            mode: cfg.mode,
            stereo,
            views: stereo_views as u32,
            lidar,
            stats,
            gate,
            pos,
            next_frame_id: now_ns() / 1000,
            sink_timeout_s: cfg.sink_timeout_s,
        })
    }

    /// Numbers the next frame. `None` when the pipeline is full (the admission bound): the frame is
    /// reported skipped at once, and the driver should drop the sensor's data (newest wins).
    pub fn begin(&mut self, capture: Capture) -> Option<Frame<'_>> {
        let seq = self.pos.seq;
        if !self.gate.admit(seq) {
            self.pos.advance();
            self.stats.stats_mut().skipped += 1;
            self.report(seq, LedgerKind::Skipped);
            return None;
        }
        Some(self.start(seq, capture))
    }

    /// As [`Driver::begin`], but waits (blocked on the ledger, no polling) until the pipeline has room:
    /// for a driver that can hold its data, such as a file or bag reader. `None` on SIGTERM/SIGINT.
    pub fn begin_waiting(&mut self, capture: Capture) -> Option<Frame<'_>> {
        let seq = self.pos.seq;
        if !self.gate.wait_for_room(seq) {
            return None;
        }
        Some(self.start(seq, capture))
    }

    fn start(&mut self, seq: u64, capture: Capture) -> Frame<'_> {
        // Saved before the frame goes out: a crash in between loses this number (the sink counts it
        // lost), never sends one twice.
        self.pos.advance();
        let mut header = FrameHeader::new(self.next_frame_id, capture.sensor_ts_ns);
        self.next_frame_id += 1;
        header.capture_realtime_ns = capture.realtime_ns;
        header.source_seq = seq;
        header.sample_id = capture.sample_id;
        Frame {
            driver: self,
            header,
            started_ns: now_ns(),
            sent_stereo: false,
            sent_lidar: false,
            settled: false,
        }
    }

    /// Lockstep: waits until the sink has accounted for every frame begun so far (delivered or
    /// dropped), at most `sink_timeout_s`. `false` on SIGTERM/SIGINT.
    pub fn wait_accounted(&mut self) -> bool {
        let end = self.pos.seq;
        self.gate
            .wait_accounted(end, self.sink_timeout_s, "the driver's frames")
    }

    /// Every frame below this source sequence number is accounted for by the sink, as far as it has said.
    pub fn accounted(&mut self) -> u64 {
        self.gate.accounted_end()
    }

    /// The next frame's source sequence number.
    pub fn next_seq(&self) -> u64 {
        self.pos.seq
    }

    /// The driver's counters (`frames_out`, `skipped`, `rejected`, busy times), as telemetry shows them.
    pub fn stats(&self) -> &StageStats {
        self.stats.stats()
    }

    /// The end of the stream: tells the sink the final count, and waits (at most `sink_timeout_s`)
    /// until it has accounted for every frame, so that the last ones are not lost with the publishers.
    pub fn finish(mut self) {
        self.stats.send_ledger(&[], FrameHeader::END_OF_STREAM);
        self.wait_accounted();
        self.stats.maybe_publish(true);
    }

    /// Reports frame `seq` to the ledger: published, and dropped as `kind` unless that is `Published`.
    fn report(&mut self, seq: u64, kind: LedgerKind) {
        let entry = |kind: LedgerKind| LedgerEntry {
            first_seq: seq,
            end_seq: seq + 1,
            kind: kind as u32,
            stage: StageId::Source as u32,
        };
        let entries = [entry(LedgerKind::Published), entry(kind)];
        let n = if kind == LedgerKind::Published { 1 } else { 2 };
        self.stats.send_ledger(&entries[..n], 0);
        self.stats.maybe_publish(false);
    }
}

/// One numbered frame being written. It ends as [`Frame::commit`] (delivered downstream) or
/// [`Frame::reject`]; dropped without either, it is rejected.
#[derive(Debug)]
pub struct Frame<'a> {
    driver: &'a mut Driver,
    header: FrameHeader,
    started_ns: u64,
    sent_stereo: bool,
    sent_lidar: bool,
    settled: bool,
}

impl Frame<'_> {
    /// This frame's source sequence number (what the ledger counts).
    pub fn source_seq(&self) -> u64 {
        self.header.source_seq
    }

    /// Sends the frame's camera images: `fill(left, right)` writes every byte of each image, in place in
    /// shared memory (`right` is empty in LIDAR mode, where only the left image goes out). `calib` is
    /// the rectified calibration (docs/driver.md). Nothing is loaned for an image over
    /// `MAX_IMAGE_SIDE`; on an error nothing is sent on the stereo topic.
    pub fn stereo<E>(
        &mut self,
        image: Image,
        calib: Calib,
        fill: impl FnOnce(&mut [u8], &mut [u8]) -> Result<(), E>,
    ) -> Result<(), DriverError>
    where
        E: Into<Box<dyn std::error::Error + Send + Sync>>,
    {
        let seq = self.source_seq();
        let contract = |reason: String| DriverError::Contract { seq, reason };
        let views = self.driver.views;
        let Some(p) = self.driver.stereo.as_mut() else {
            return Err(contract(format!(
                "{:?} mode without the left image sends no camera image",
                self.driver.mode
            )));
        };
        let max = prop3d_frames::MAX_IMAGE_SIDE;
        if image.width == 0 || image.height == 0 || image.width > max || image.height > max {
            return Err(contract(format!(
                "a {}x{} image; each side must be 1..={max}",
                image.width, image.height
            )));
        }
        if self.sent_stereo {
            return Err(contract("the images were sent already".into()));
        }
        let header = StereoHeader {
            frame: self.header,
            width: image.width,
            height: image.height,
            format: image.format as u32,
            views,
            calib,
        };
        let n = image.len();
        p.publish_in_place(views as usize * n, header, self.started_ns, |_, bytes| {
            let (l, r) = bytes.split_at_mut(n);
            fill(l, r)
        })
        .map_err(|e| DriverError::publishing(seq, "images", e))?;
        self.sent_stereo = true;
        Ok(())
    }

    /// Sends the frame's LIDAR sweep of `n_points` points: `fill` writes every point (x, y, z in metres
    /// in the LIDAR's frame, reflectance in [0, 1]; finite numbers only: a message with a non-finite
    /// point is refused by the bus), in place. `calib.tr_velo_to_cam` and `r0_rect` take the points into
    /// the rectified camera frame.
    pub fn lidar<E>(
        &mut self,
        n_points: usize,
        calib: Calib,
        fill: impl FnOnce(&mut [LidarPoint]) -> Result<(), E>,
    ) -> Result<(), DriverError>
    where
        E: Into<Box<dyn std::error::Error + Send + Sync>>,
    {
        let seq = self.source_seq();
        let contract = |reason: String| DriverError::Contract { seq, reason };
        let mode = self.driver.mode;
        let Some(p) = self.driver.lidar.as_mut() else {
            return Err(contract(format!("{mode:?} mode sends no LIDAR sweep")));
        };
        let max = prop3d_frames::MAX_LIDAR_POINTS as usize;
        if n_points == 0 || n_points > max {
            return Err(contract(format!(
                "a sweep of {n_points} points; it must have 1..={max}"
            )));
        }
        if self.sent_lidar {
            return Err(contract("the sweep was sent already".into()));
        }
        let header = LidarHeader {
            frame: self.header,
            n_points: n_points as u32,
            _reserved: 0,
            calib,
        };
        p.publish_in_place(n_points, header, self.started_ns, |_, points| fill(points))
            .map_err(|e| DriverError::publishing(seq, "sweep", e))?;
        self.sent_lidar = true;
        Ok(())
    }

    /// The frame is complete: reports it published. A frame that lacks what its mode needs (both images
    /// in stereo mode, the sweep in LIDAR mode, ...) is reported rejected instead, and the error says
    /// what was missing.
    pub fn commit(mut self) -> Result<(), DriverError> {
        let mode = self.driver.mode;
        let need_stereo = self.driver.stereo.is_some();
        let need_lidar = self.driver.lidar.is_some();
        let missing = match (
            need_stereo && !self.sent_stereo,
            need_lidar && !self.sent_lidar,
        ) {
            (true, true) => Some("its images and its sweep"),
            (true, false) => Some("its images"),
            (false, true) => Some("its sweep"),
            (false, false) => None,
        };
        if let Some(what) = missing {
            let seq = self.source_seq();
            self.settle(LedgerKind::Rejected);
            return Err(DriverError::Contract {
                seq,
                reason: format!("committed without {what} ({mode:?} mode); reported rejected"),
            });
        }
        self.settle(LedgerKind::Published);
        Ok(())
    }

    /// Gives the frame up (a sensor error, a corrupt buffer): reported rejected, with `reason` logged.
    pub fn reject(mut self, reason: &str) {
        tracing::warn!(
            seq = self.source_seq(),
            "frame rejected by the driver: {reason}"
        );
        self.settle(LedgerKind::Rejected);
    }

    fn settle(&mut self, kind: LedgerKind) {
        if self.settled {
            return;
        }
        self.settled = true;
        let seq = self.source_seq();
        let d = &mut *self.driver;
        match kind {
            LedgerKind::Published => {
                let s = d.stats.stats_mut();
                s.frames_out += 1;
                d.stats
                    .record_busy(now_ns().saturating_sub(self.started_ns));
            }
            _ => d.stats.stats_mut().rejected += 1,
        }
        d.report(seq, kind);
    }
}

impl Drop for Frame<'_> {
    fn drop(&mut self) {
        if !self.settled {
            tracing::warn!(
                seq = self.source_seq(),
                "frame dropped without commit (an error while writing it?): reported rejected"
            );
            self.settle(LedgerKind::Rejected);
        }
    }
}
