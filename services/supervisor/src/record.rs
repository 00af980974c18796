//! `prop3d record` and `prop3d run --output-mcap`: a tap on a running pipeline that writes a ROS 2 bag
//! (one `.mcap` file: profile `ros2`, `cdr`, `ros2msg` schemas, zstd chunks) that RViz, Foxglove and
//! `ros2 bag play` open, and that `prop3d run --replay` plays back bit for bit.
//!
//! | topic | type | from |
//! |---|---|---|
//! | `/camera/left/image_rect`, `/camera/right/image_rect` | `sensor_msgs/msg/Image` (mono8 / rgb8) | the source's stereo frames |
//! | `/camera/left/camera_info`, `/camera/right/camera_info` | `sensor_msgs/msg/CameraInfo` (P = P2 / P3, R = R0_rect) | their calibration |
//! | `/lidar/points` | `sensor_msgs/msg/PointCloud2` (x, y, z, intensity) | the source's sweeps (Velodyne frame) |
//! | `/tf_static` | `tf2_msgs/msg/TFMessage`: `cam0` -> `velodyne` (Tr_velo_to_cam), `cam0` -> `cam0_rect` (R0_rect) | the calibration, when it changes |
//! | `/prop3d/calibration` | `prop3d_msgs/msg/Calibration`: P2, P3, R0_rect, Tr_velo_to_cam exactly | every frame |
//! | `/prop3d/ground_plane` | `prop3d_msgs/msg/GroundPlane` (frame `cam0_rect`) | the ground stage |
//! | `/prop3d/detections` | `vision_msgs/msg/Detection3DArray` (frame `cam0_rect`) | the scoring stage |
//! | `/prop3d/markers` | `visualization_msgs/msg/MarkerArray`: box edges and labels | the scoring stage |
//! | `/prop3d/annotations` | `foxglove_msgs/msg/ImageAnnotations`: the 2D boxes on the left image | the scoring stage |
//! | `/prop3d/latency` | `prop3d_msgs/msg/FrameLatency`: every stage's stamps, end to end | the detections' header |
//!
//! Header stamps are the frame's capture time on CLOCK_REALTIME (its monotonic stamp when the source has
//! none), the same for every message of a frame, so a replay pairs them exactly; log times are when the
//! recorder wrote them. The tap is an extra subscriber: it never slows the pipeline, and a sample it
//! was too slow for is overwritten in its buffer and counted (`lost` in the summary line).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use prop3d_bus::{Bus, Listener, Received, Sub};
use prop3d_frames::{
    Calib, DetectionSet, FrameHeader, GroundPlaneMsg, LidarScan, ObjectClass, PixelFormat, StageId,
    StereoFrame, now_ns, realtime_ns,
};
use prop3d_rosbag::msgs::{CameraInfo, Encoding, Header, Stamp, Transform};
use prop3d_rosbag::{
    BagWriter, Box2, Box3, Calibration, Compression, FrameLatency, MarkerStyle, MsgType, TopicId,
    Topics, WriteError,
};

/// `prop3d record`.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// The `.mcap` file to write (replaced if it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// The bus prefix of the pipeline to tap.
    #[arg(long)]
    pub bus_prefix: Option<String>,
    /// Only these topics (comma-separated ROS names; default all): /camera/left/image_rect,
    /// /camera/right/image_rect, /camera/left/camera_info, /camera/right/camera_info, /lidar/points,
    /// /tf_static, /prop3d/calibration, /prop3d/ground_plane, /prop3d/detections, /prop3d/markers,
    /// /prop3d/annotations, /prop3d/latency.
    #[arg(long, value_delimiter = ',')]
    pub topics: Vec<String>,
    /// Stop after this many seconds (else at SIGINT / SIGTERM). The file is finalised either way.
    #[arg(long)]
    pub duration: Option<f64>,
}

/// prop3d's own output topics.
pub const CALIBRATION: &str = "/prop3d/calibration";
pub const GROUND_PLANE: &str = "/prop3d/ground_plane";
pub const DETECTIONS: &str = "/prop3d/detections";
pub const MARKERS: &str = "/prop3d/markers";
pub const ANNOTATIONS: &str = "/prop3d/annotations";
pub const LATENCY: &str = "/prop3d/latency";

/// TF frame names: the (unrectified) left camera 0, its rectified frame (where boxes and planes are),
/// and the LIDAR.
const CAMERA_FRAME: &str = "cam0";
const RECT_FRAME: &str = "cam0_rect";
const LIDAR_FRAME: &str = "velodyne";

/// Topic ids of what is recorded (`None`: not selected).
#[derive(Debug, Default)]
struct Ids {
    left: Option<TopicId>,
    right: Option<TopicId>,
    left_info: Option<TopicId>,
    right_info: Option<TopicId>,
    lidar: Option<TopicId>,
    tf: Option<TopicId>,
    calibration: Option<TopicId>,
    ground: Option<TopicId>,
    detections: Option<TopicId>,
    markers: Option<TopicId>,
    annotations: Option<TopicId>,
    latency: Option<TopicId>,
}

/// What a recording wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Summary {
    pub stereo: u64,
    pub lidar: u64,
    pub ground: u64,
    pub detections: u64,
    /// Samples overwritten in the recorder's buffers before it read them.
    pub lost: u64,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "stereo frames {}, sweeps {}, ground planes {}, detection sets {}, lost {}",
            self.stereo, self.lidar, self.ground, self.detections, self.lost
        )
    }
}

/// The subscriptions of a recorder (apart from the writer, so a wait loop can hold their listeners).
struct Taps {
    _bus: Bus,
    stereo: Option<Sub<StereoFrame>>,
    lidar: Option<Sub<LidarScan>>,
    ground: Option<Sub<GroundPlaneMsg>>,
    detections: Option<Sub<DetectionSet>>,
}

impl Taps {
    fn listeners(&self) -> Vec<&Listener> {
        let mut v = Vec::new();
        if let Some(s) = &self.stereo {
            v.push(s.listener());
        }
        if let Some(s) = &self.lidar {
            v.push(s.listener());
        }
        if let Some(s) = &self.ground {
            v.push(s.listener());
        }
        if let Some(s) = &self.detections {
            v.push(s.listener());
        }
        v
    }

    fn lost(&self) -> u64 {
        let l = |c: prop3d_bus::SubCounts| c.lost;
        self.stereo.as_ref().map_or(0, |s| l(s.counts()))
            + self.lidar.as_ref().map_or(0, |s| l(s.counts()))
            + self.ground.as_ref().map_or(0, |s| l(s.counts()))
            + self.detections.as_ref().map_or(0, |s| l(s.counts()))
    }
}

/// The bag being written and what the next messages need (buffers reused across frames).
struct Writer {
    path: PathBuf,
    w: BagWriter,
    ids: Ids,
    /// The frame whose calibration was written last, and the transforms written last.
    calib_frame: Option<u64>,
    tf_written: Option<([f64; 12], [f64; 9])>,
    image_size: (u32, u32),
    left_info: CameraInfo,
    right_info: CameraInfo,
    boxes3: Vec<Box3<'static>>,
    boxes2: Vec<Box2<'static>>,
    stamps: Vec<(&'static str, u64, u64)>,
    summary: Summary,
}

/// The header stamp of a frame's messages.
fn stamp_of(f: &FrameHeader) -> Stamp {
    Stamp::from_ns(if f.capture_realtime_ns != 0 {
        f.capture_realtime_ns
    } else {
        f.sensor_ts_ns
    })
}

fn info(frame: &str) -> CameraInfo {
    CameraInfo {
        stamp: Stamp::default(),
        frame_id: frame.to_string(),
        width: 0,
        height: 0,
        r: [0.0; 9],
        p: [0.0; 12],
    }
}

impl Writer {
    fn create(path: &Path, topics: &[String]) -> anyhow::Result<Self> {
        let t = Topics::default();
        let known: [(&str, MsgType); 12] = [
            (t.left.as_str(), MsgType::Image),
            (t.right.as_str(), MsgType::Image),
            (t.left_info.as_str(), MsgType::CameraInfo),
            (t.right_info.as_str(), MsgType::CameraInfo),
            (t.lidar.as_str(), MsgType::PointCloud2),
            (t.transform.as_str(), MsgType::TfMessage),
            (CALIBRATION, MsgType::Calibration),
            (GROUND_PLANE, MsgType::GroundPlane),
            (DETECTIONS, MsgType::Detection3DArray),
            (MARKERS, MsgType::MarkerArray),
            (ANNOTATIONS, MsgType::ImageAnnotations),
            (LATENCY, MsgType::FrameLatency),
        ];
        if let Some(bad) = topics.iter().find(|n| !known.iter().any(|(k, _)| k == n)) {
            let names: Vec<&str> = known.iter().map(|(k, _)| *k).collect();
            anyhow::bail!(
                "--topics: unknown topic {bad:?} (known: {})",
                names.join(", ")
            );
        }
        let mut w = BagWriter::create(path, Compression::Zstd)?;
        let mut ids = [None; 12];
        for (i, (name, ty)) in known.iter().enumerate() {
            if topics.is_empty() || topics.iter().any(|n| n == name) {
                ids[i] = Some(w.topic(name, *ty)?);
            }
        }
        let [
            left,
            right,
            left_info,
            right_info,
            lidar,
            tf,
            calibration,
            ground,
            detections,
            markers,
            annotations,
            latency,
        ] = ids;
        Ok(Self {
            path: path.to_path_buf(),
            w,
            ids: Ids {
                left,
                right,
                left_info,
                right_info,
                lidar,
                tf,
                calibration,
                ground,
                detections,
                markers,
                annotations,
                latency,
            },
            calib_frame: None,
            tf_written: None,
            image_size: (0, 0),
            left_info: info(CAMERA_FRAME),
            right_info: info(CAMERA_FRAME),
            boxes3: Vec::with_capacity(256),
            boxes2: Vec::with_capacity(256),
            stamps: Vec::with_capacity(prop3d_frames::MAX_STAMPS),
            summary: Summary::default(),
        })
    }

    /// The subscriptions the selected topics need.
    fn taps(&self, prefix: &str) -> anyhow::Result<Taps> {
        let bus = Bus::with_prefix("prop3d-recorder", prefix)?;
        let i = &self.ids;
        let sensor = i.calibration.is_some()
            || i.tf.is_some()
            || i.left_info.is_some()
            || i.right_info.is_some();
        let stereo = (i.left.is_some() || i.right.is_some() || sensor)
            .then(|| bus.subscriber(prop3d_bus::STEREO))
            .transpose()?;
        let lidar = (i.lidar.is_some() || sensor)
            .then(|| bus.subscriber(prop3d_bus::LIDAR))
            .transpose()?;
        let ground = i
            .ground
            .is_some()
            .then(|| bus.subscriber(prop3d_bus::GROUND))
            .transpose()?;
        let dets = i.detections.is_some()
            || i.markers.is_some()
            || i.annotations.is_some()
            || i.latency.is_some();
        let detections = dets
            .then(|| bus.subscriber(prop3d_bus::DETECTIONS))
            .transpose()?;
        Ok(Taps {
            _bus: bus,
            stereo,
            lidar,
            ground,
            detections,
        })
    }

    /// Everything waiting on the taps.
    fn drain(&mut self, taps: &Taps) -> anyhow::Result<()> {
        // Sensor data before results: a frame's calibration and images precede its detections.
        if let Some(s) = &taps.stereo {
            while let Some(r) = s.receive()? {
                self.stereo(&r)?;
            }
        }
        if let Some(s) = &taps.lidar {
            while let Some(r) = s.receive()? {
                self.lidar(&r)?;
            }
        }
        if let Some(s) = &taps.ground {
            while let Some(r) = s.receive()? {
                self.ground(&r)?;
            }
        }
        if let Some(s) = &taps.detections {
            while let Some(r) = s.receive()? {
                self.detections(&r)?;
            }
        }
        Ok(())
    }

    /// The camera infos of an image's frame (they describe the image: its size).
    fn camera_infos(&mut self, f: &FrameHeader, c: &Calib) -> Result<(), WriteError> {
        let stamp = stamp_of(f);
        let now = realtime_ns();
        let (width, height) = self.image_size;
        for (info, p, id) in [
            (&mut self.left_info, c.p2, self.ids.left_info),
            (&mut self.right_info, c.p3, self.ids.right_info),
        ] {
            info.stamp = stamp;
            info.width = width;
            info.height = height;
            info.r = c.r0_rect;
            info.p = p;
            if let Some(t) = id {
                self.w.camera_info(t, now, info)?;
            }
        }
        Ok(())
    }

    /// The exact calibration and (when it changed) the transforms, once per frame, with the frame's
    /// first message (the source publishes the sweep before the images).
    fn calibration(&mut self, f: &FrameHeader, c: &Calib) -> Result<(), WriteError> {
        if self.calib_frame == Some(f.frame_id) {
            return Ok(());
        }
        self.calib_frame = Some(f.frame_id);
        let stamp = stamp_of(f);
        let now = realtime_ns();
        if let Some(t) = self.ids.calibration {
            let exact = Calibration {
                stamp,
                p_left: c.p2,
                p_right: c.p3,
                r_rect: c.r0_rect,
                lidar_to_camera: c.tr_velo_to_cam,
            };
            self.w.calibration(t, now, &exact, CAMERA_FRAME)?;
        }
        if let Some(t) = self.ids.tf
            && self.tf_written != Some((c.tr_velo_to_cam, c.r0_rect))
        {
            self.tf_written = Some((c.tr_velo_to_cam, c.r0_rect));
            // p_cam0 = R0^T p_rect: the pose of the rectified frame in cam0.
            let r = &c.r0_rect;
            let rect = [
                r[0], r[3], r[6], 0.0, r[1], r[4], r[7], 0.0, r[2], r[5], r[8], 0.0,
            ];
            let list = [
                Transform::from_matrix(&c.tr_velo_to_cam, CAMERA_FRAME, LIDAR_FRAME, stamp),
                Transform::from_matrix(&rect, CAMERA_FRAME, RECT_FRAME, stamp),
            ];
            self.w.transforms(t, now, &list)?;
        }
        Ok(())
    }

    fn stereo(&mut self, r: &Received<StereoFrame>) -> Result<(), WriteError> {
        let h = r.header();
        self.summary.stereo += 1;
        self.image_size = (h.width, h.height);
        self.calibration(&h.frame, &h.calib)?;
        self.camera_infos(&h.frame, &h.calib)?;
        let encoding = match PixelFormat::from_u32(h.format) {
            Some(PixelFormat::Gray8) => Encoding::Mono8,
            Some(PixelFormat::Rgb8) => Encoding::Rgb8,
            None => return Ok(()),
        };
        let header = Header {
            stamp: stamp_of(&h.frame),
            frame_id: CAMERA_FRAME,
        };
        let n = h.image_bytes();
        let p = r.payload();
        let now = realtime_ns();
        if let (Some(t), Some(px)) = (self.ids.left, p.get(..n)) {
            self.w
                .image(t, now, header, h.width, h.height, encoding, px)?;
        }
        if let (Some(t), true, Some(px)) = (self.ids.right, h.has_right(), p.get(n..2 * n)) {
            self.w
                .image(t, now, header, h.width, h.height, encoding, px)?;
        }
        Ok(())
    }

    fn lidar(&mut self, r: &Received<LidarScan>) -> Result<(), WriteError> {
        let h = r.header();
        self.summary.lidar += 1;
        self.calibration(&h.frame, &h.calib)?;
        let Some(t) = self.ids.lidar else {
            return Ok(());
        };
        let pts = r.payload();
        // SAFETY: `LidarPoint` is `#[repr(C)]` of four f32 (x, y, z, reflectance): the layout of
        // `[f32; 4]`, and every bit pattern is a valid f32.
        let points: &[[f32; 4]] =
            unsafe { std::slice::from_raw_parts(pts.as_ptr().cast::<[f32; 4]>(), pts.len()) };
        let header = Header {
            stamp: stamp_of(&h.frame),
            frame_id: LIDAR_FRAME,
        };
        self.w.point_cloud(t, realtime_ns(), header, points)
    }

    fn ground(&mut self, r: &Received<GroundPlaneMsg>) -> Result<(), WriteError> {
        let f = r.frame();
        self.summary.ground += 1;
        let (Some(t), Some(g)) = (self.ids.ground, r.payload().first()) else {
            return Ok(());
        };
        let header = Header {
            stamp: stamp_of(f),
            frame_id: RECT_FRAME,
        };
        self.w.ground_plane(
            t,
            realtime_ns(),
            header,
            g.normal.map(f64::from),
            f64::from(g.offset),
            f64::from(g.sigma),
            f64::from(g.inlier_fraction),
            g.flags,
        )
    }

    fn detections(&mut self, r: &Received<DetectionSet>) -> Result<(), WriteError> {
        let received = now_ns();
        let f = *r.frame();
        self.summary.detections += 1;
        self.boxes3.clear();
        self.boxes2.clear();
        for d in r.payload() {
            let class = ObjectClass::from_u32(d.class).map_or("Unknown", ObjectClass::kitti_name);
            let [h, w, l] = d.size.map(f64::from);
            let [x, y, z] = d.location.map(f64::from);
            let score = f64::from(d.score);
            self.boxes3.push(Box3::from_kitti(
                class,
                score,
                h,
                w,
                l,
                x,
                y,
                z,
                f64::from(d.rotation_y),
            ));
            let [left, top, right, bottom] = d.bbox2d.map(f64::from);
            self.boxes2.push(Box2 {
                class_id: class,
                score,
                left,
                top,
                right,
                bottom,
            });
        }
        let stamp = stamp_of(&f);
        let header = Header {
            stamp,
            frame_id: RECT_FRAME,
        };
        let now = realtime_ns();
        if let Some(t) = self.ids.detections {
            self.w.detections(t, now, header, &self.boxes3)?;
        }
        if let Some(t) = self.ids.markers {
            self.w
                .markers(t, now, header, &self.boxes3, MarkerStyle::Edges)?;
        }
        if let Some(t) = self.ids.annotations {
            self.w.annotations(t, now, stamp, &self.boxes2)?;
        }
        if let Some(t) = self.ids.latency {
            self.stamps.clear();
            for s in f.stamps() {
                let name = StageId::from_u32(s.stage).map_or("unknown", StageId::name);
                self.stamps.push((name, s.received_ns, s.published_ns));
            }
            let l = FrameLatency {
                frame_id: f.frame_id,
                source_seq: f.source_seq,
                sample_id: f.sample_id,
                sensor_ts_ns: f.sensor_ts_ns,
                end_to_end_ms: received.saturating_sub(f.sensor_ts_ns) as f64 / 1e6,
                stamps: &self.stamps,
            };
            self.w.latency(t, now, header, &l)?;
        }
        Ok(())
    }

    /// Writes the summary section and closes the file.
    fn finish(self, taps: &Taps) -> anyhow::Result<Summary> {
        let mut summary = self.summary;
        summary.lost = taps.lost();
        let path = self.path.clone();
        self.w
            .finish()
            .with_context(|| format!("finalising {}", path.display()))?;
        Ok(summary)
    }
}

/// Records until `stop` says so (checked at every wake-up, at least every 100 ms) or a termination
/// signal arrives; with `past_signal`, a signal does not end it (the supervisor stops it after the
/// pipeline drained). The file is finalised on every path, errors included.
fn record(
    out: &Path,
    prefix: &str,
    topics: &[String],
    stop: impl Fn() -> bool,
    past_signal: bool,
    ready: impl FnOnce(),
) -> anyhow::Result<Summary> {
    let mut w = Writer::create(out, topics)?;
    let taps = w.taps(prefix)?;
    tracing::info!(out = %out.display(), prefix, "recording");
    ready();
    let listeners = taps.listeners();
    let mut failed = None;
    let exit = prop3d_bus::wait_loop(&listeners, Duration::from_millis(100), |_| {
        if let Err(e) = w.drain(&taps) {
            failed = Some(e);
            return false;
        }
        !stop()
    });
    if failed.is_none() && past_signal && matches!(exit, Ok(prop3d_bus::LoopExit::Signal)) {
        while !stop() {
            if let Err(e) = w.drain(&taps) {
                failed = Some(e);
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    if failed.is_none()
        && let Err(e) = w.drain(&taps)
    {
        failed = Some(e);
    }
    let summary = w.finish(&taps);
    if let Some(e) = failed {
        return Err(e.context(format!("recording {}", out.display())));
    }
    exit?;
    summary
}

/// `prop3d record`.
pub fn run(a: &RecordArgs) -> anyhow::Result<ExitCode> {
    let prefix = a
        .bus_prefix
        .clone()
        .or_else(|| std::env::var(prop3d_bus::PREFIX_ENV).ok())
        .unwrap_or_default();
    if let Some(d) = a.duration
        && !(d.is_finite() && d > 0.0)
    {
        anyhow::bail!("--duration {d}: expected seconds > 0");
    }
    let end = a
        .duration
        .map(|d| Instant::now() + Duration::from_secs_f64(d));
    let summary = record(
        &a.out,
        &prefix,
        &a.topics,
        || end.is_some_and(|e| Instant::now() >= e),
        false,
        || {},
    )?;
    tracing::info!(out = %a.out.display(), %summary, "recording finalised");
    Ok(ExitCode::SUCCESS)
}

/// The recorder of `prop3d run --output-mcap`: a thread of the supervisor, subscribed before the first
/// stage starts and stopped after the last one stopped.
#[derive(Debug)]
pub struct Background {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<anyhow::Result<Summary>>,
    out: PathBuf,
}

impl Background {
    /// Starts recording everything on the bus `prefix` into `out`; returns once subscribed.
    pub fn start(out: &Path, prefix: &str) -> anyhow::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let (o, p, s) = (out.to_path_buf(), prefix.to_string(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                let ready = tx.clone();
                let r = record(
                    &o,
                    &p,
                    &[],
                    || s.load(Ordering::SeqCst),
                    true,
                    move || {
                        let _ = ready.send(());
                    },
                );
                drop(tx);
                r
            })
            .context("starting the recorder thread")?;
        let b = Self {
            stop,
            thread,
            out: out.to_path_buf(),
        };
        if rx.recv().is_err() {
            // The thread ended before it was subscribed: its error says why.
            return Err(b.finish().err().unwrap_or_else(|| {
                anyhow::anyhow!("--output-mcap {}: the recorder stopped", out.display())
            }));
        }
        Ok(b)
    }

    /// Stops the recorder, finalises the file and returns what it wrote.
    pub fn finish(self) -> anyhow::Result<Summary> {
        self.stop.store(true, Ordering::SeqCst);
        let summary = self
            .thread
            .join()
            .map_err(|_| anyhow::anyhow!("the recorder thread panicked"))??;
        tracing::info!(out = %self.out.display(), %summary, "recording finalised");
        Ok(summary)
    }
}
