//! prop3d-source: replays a KITTI-layout directory as a sensor would.
//!
//! It publishes [`StereoFrame`]s and/or [`LidarScan`]s (by input mode) at a set rate (10 Hz by default,
//! `max` for benchmarks), once or in a loop. Images are decoded straight into loaned shared memory, and
//! LIDAR points are converted straight into it: no frame is built in a `Vec` and copied.
//!
//! Layouts:
//! - `object`: `<dataset>/<split>/{image_2,image_3,velodyne,calib}/<id>.*`, ids from an ImageSets list
//!   (`ids`) or every `image_2/*.png`;
//! - `odometry`: `<dataset>/sequences/<seq>/{image_2,image_3}/<n>.png`, `calib.txt`, `velodyne/` if any;
//! - `mcap`: `<dataset>` is a ROS 2 bag (a `.mcap` file or a `ros2 bag record` directory), topics and
//!   matching in `[source.mcap]` (module [`mcap`]); `rate = "bag"` keeps the bag's own pace.
//!
//! A missing or corrupt file (truncated PNG, a `.bin` whose length is not a multiple of 16, a calib
//! without P2) is logged with its path; that frame is skipped and counted, and the source goes on.
//!
//! Depends on: prop3d-frames, prop3d-bus, prop3d-kitti, prop3d-geometry, prop3d-config, prop3d-rosbag.

pub mod driver;
mod gate;
pub mod mcap;

use gate::Gate;

use std::io::Read;
use std::mem::MaybeUninit;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use prop3d_bus::{Bus, Pub, PublishError};
use prop3d_config::{ConfigFile, InputMode, PipelineSection, StageArgs};
use prop3d_frames::{
    Calib, FrameHeader, LedgerEntry, LedgerKind, LidarHeader, LidarPoint, LidarScan, PixelFormat,
    StageId, StereoFrame, StereoHeader, now_ns,
};
use prop3d_kitti::KittiError;
use prop3d_stage::StatsReporter;

/// The sample that ships with prop3d (four complete KITTI object val frames in `object-val`, the
/// default; object frame 000107; odometry sequence 00, first 5 frames): `sample/kitti` of the data
/// folder (`<prefix>/share/prop3d` when installed, the repository's `deploy/` otherwise; see
/// [`prop3d_config::models`]).
pub fn embedded_sample() -> PathBuf {
    prop3d_config::models::data_path("sample/kitti")
}

/// Dataset layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    Object,
    #[default]
    Odometry,
    /// A ROS 2 bag in MCAP storage.
    Mcap,
}

/// `[source] max_in_flight` by default: two frames in flight let the stages work on two frames at once
/// (pipelining across the two cores of the reference machine) while no frame is started that would be
/// dropped later (docs/benchmarks.md, "Admission at the source").
pub const DEFAULT_MAX_IN_FLIGHT: u64 = 2;

/// `[source]` of a pipeline file.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    /// Root of the KITTI-layout directory (relative paths are relative to the config file).
    pub dataset: PathBuf,
    pub layout: Layout,
    /// Object layout: `training` or `testing`.
    pub split: String,
    /// Odometry layout: the sequence.
    pub sequence: String,
    /// Object layout: an ImageSets list of ids (relative to the config file); all images when absent.
    pub ids: Option<PathBuf>,
    /// Frames per second, or "max": a string, or a TOML number (`rate = 2`, `rate = 2.5`).
    #[serde(deserialize_with = "rate_text")]
    pub rate: String,
    /// Replay forever.
    #[serde(rename = "loop")]
    pub looping: bool,
    /// Stop after this many frames (0 = no limit).
    pub max_frames: u64,
    /// Publish the next frame only once the sink has the previous one or has accounted for it (nothing
    /// is skipped: frame-by-frame comparisons, evaluation through the pipeline, record and replay).
    pub lockstep: bool,
    /// Lockstep: the longest wait for the sink before the source goes on (a frame lost in a crash).
    pub lockstep_timeout_s: f64,
    /// Admission bound: a frame enters the pipeline only while fewer than this many earlier frames are
    /// still in flight (published, not yet accounted for by the sink); a frame that arrives while the
    /// pipeline is full is skipped at the source, before it is decoded, and counted (at `rate = "max"`
    /// the source waits for room instead: nothing is skipped). So no stage works on
    /// a frame that a slower stage downstream would drop, and the CPU goes to frames that are delivered.
    /// 0: no bound (every frame enters; stages skip by newest-wins). Off without a sink in
    /// `[pipeline] stages` (half a pipeline: nobody accounts for frames here).
    pub max_in_flight: u64,
    /// The largest image accepted, from the PNG header, before anything is loaned or decoded (default
    /// 2048 x 1024, the depth stage's default limits): a larger frame is rejected and counted, so a tiny
    /// file with a huge header cannot make the source reserve shared memory for it.
    pub max_width: u32,
    pub max_height: u32,
    /// The most LIDAR points accepted (from the file's length, before it is read); at most the wire's
    /// `MAX_LIDAR_POINTS`.
    pub max_lidar_points: u32,
    /// Whether `[pipeline] stages` has a sink (set from the pipeline, not a key): the source then waits
    /// at the end of its replay until the sink has accounted for every frame, because a publisher that
    /// exits at once can take its last samples with it (a subscriber that had not yet connected to it
    /// never sees them: a one-frame replay lost its frame about half the time on a loaded machine).
    #[serde(skip)]
    pub has_sink: bool,
    /// `layout = "mcap"`: the bag's topics, matching and limits.
    pub mcap: mcap::McapSection,
}

impl Default for SourceConfig {
    fn default() -> Self {
        Self {
            dataset: embedded_sample().join("odometry"),
            layout: Layout::Odometry,
            split: "training".into(),
            sequence: "00".into(),
            ids: None,
            rate: "10".into(),
            looping: false,
            max_frames: 0,
            lockstep: false,
            lockstep_timeout_s: 30.0,
            max_in_flight: DEFAULT_MAX_IN_FLIGHT,
            max_width: 2048,
            max_height: 1024,
            max_lidar_points: prop3d_frames::MAX_LIDAR_POINTS,
            has_sink: true,
            mcap: mcap::McapSection::default(),
        }
    }
}

/// `[source] rate` as text: a string as it is, a number (integer or float) in its decimal form, so that
/// `rate = 2` means what `rate = "2"` does.
fn rate_text<'de, D: serde::Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    struct Visitor;
    impl serde::de::Visitor<'_> for Visitor {
        type Value = String;
        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("frames per second (a number) or \"max\"")
        }
        fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<String, E> {
            Ok(v.to_string())
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<String, E> {
            Ok(v.to_string())
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<String, E> {
            Ok(v.to_string())
        }
        fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<String, E> {
            Ok(v.to_string())
        }
    }
    d.deserialize_any(Visitor)
}

/// Command-line overrides of `[source]`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Overrides {
    /// Dataset root (overrides `[source] dataset`).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[arg(long, value_enum)]
    pub layout: Option<Layout>,
    /// Frames per second, or `max`.
    #[arg(long)]
    pub rate: Option<String>,
    /// Replay in a loop.
    #[arg(long = "loop")]
    pub looping: bool,
    /// ImageSets list of object ids.
    #[arg(long)]
    pub ids: Option<PathBuf>,
    /// Odometry sequence.
    #[arg(long)]
    pub sequence: Option<String>,
    /// Stop after N frames.
    #[arg(long)]
    pub max_frames: Option<u64>,
    /// Input mode (overrides `[pipeline] mode`).
    #[arg(long, value_enum)]
    pub mode: Option<InputMode>,
    /// Publish a frame only once the sink accounted for the previous one.
    #[arg(long)]
    pub lockstep: bool,
    /// Replay this ROS 2 bag (`.mcap` file or bag directory): sets the dataset and `layout = "mcap"`.
    #[arg(long)]
    pub replay: Option<PathBuf>,
}

/// Replay rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    Hz(f64),
    Max,
    /// A bag at its own pace (the header stamps of its frames).
    Bag,
}

impl Rate {
    pub fn parse(s: &str) -> Option<Self> {
        if s.eq_ignore_ascii_case("max") {
            return Some(Rate::Max);
        }
        if s.eq_ignore_ascii_case("bag") {
            return Some(Rate::Bag);
        }
        let hz: f64 = s.parse().ok()?;
        (hz.is_finite() && hz > 0.0 && hz <= 10_000.0).then_some(Rate::Hz(hz))
    }
}

/// One frame of the replay: paths of its files.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFiles {
    /// The dataset id (`000107`).
    pub id: String,
    pub left: PathBuf,
    pub right: PathBuf,
    pub velodyne: PathBuf,
    /// Object layout: per-frame calib; odometry: the sequence's calib.txt.
    pub calib: PathBuf,
}

/// Errors of one frame; the frame is skipped.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error(transparent)]
    Kitti(#[from] KittiError),
    #[error("{path}: {reason}")]
    Bad { path: PathBuf, reason: String },
    #[error("publishing: {0}")]
    Bus(#[from] prop3d_bus::BusError),
    /// Boxed: the bag's error is large, and every frame's `Result` carries this type.
    #[error(transparent)]
    Bag(Box<prop3d_rosbag::ReplayError>),
}

impl From<prop3d_rosbag::ReplayError> for FrameError {
    fn from(e: prop3d_rosbag::ReplayError) -> Self {
        Self::Bag(Box::new(e))
    }
}

/// Lists the frames of a dataset.
pub fn list_frames(cfg: &SourceConfig) -> anyhow::Result<Vec<FrameFiles>> {
    match cfg.layout {
        Layout::Mcap => anyhow::bail!(
            "{}: a ROS 2 bag has no list of frame files; it is streamed by the source stage \
             (`prop3d run --replay`, not `--in-process` or the offline commands)",
            cfg.dataset.display()
        ),
        Layout::Object => {
            let root = cfg.dataset.join(&cfg.split);
            let ids: Vec<String> = match &cfg.ids {
                Some(list) => prop3d_kitti::read_id_list(list)
                    .with_context(|| format!("reading the id list {}", list.display()))?,
                None => list_stems(&root.join("image_2"))?,
            };
            Ok(ids
                .into_iter()
                .map(|id| FrameFiles {
                    left: root.join("image_2").join(format!("{id}.png")),
                    right: root.join("image_3").join(format!("{id}.png")),
                    velodyne: root.join("velodyne").join(format!("{id}.bin")),
                    calib: root.join("calib").join(format!("{id}.txt")),
                    id,
                })
                .collect())
        }
        Layout::Odometry => {
            let root = cfg.dataset.join("sequences").join(&cfg.sequence);
            let ids = list_stems(&root.join("image_2"))?;
            Ok(ids
                .into_iter()
                .map(|id| FrameFiles {
                    left: root.join("image_2").join(format!("{id}.png")),
                    right: root.join("image_3").join(format!("{id}.png")),
                    velodyne: root.join("velodyne").join(format!("{id}.bin")),
                    calib: root.join("calib.txt"),
                    id,
                })
                .collect())
        }
    }
}

fn list_stems(dir: &Path) -> anyhow::Result<Vec<String>> {
    let mut ids = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let p = e
            .with_context(|| format!("listing {}", dir.display()))?
            .path();
        if p.extension().is_some_and(|x| x == "png")
            && let Some(stem) = p.file_stem().and_then(|s| s.to_str())
        {
            ids.push(stem.to_string());
        }
    }
    ids.sort();
    if ids.is_empty() {
        anyhow::bail!("{}: no PNG images", dir.display());
    }
    Ok(ids)
}

/// Reads the calibration of a frame into the wire form.
pub fn read_calib(layout: Layout, path: &Path) -> Result<Calib, KittiError> {
    let c = match layout {
        // A bag's calibration travels in its messages; it has no frame files (`list_frames`).
        Layout::Object | Layout::Mcap => prop3d_kitti::read_object_calib(path)?,
        Layout::Odometry => prop3d_kitti::read_odometry_calib(path)?.color()?,
    };
    let (p2, p3, r0_rect, tr_velo_to_cam) = c.to_arrays();
    Ok(Calib {
        p2,
        p3,
        r0_rect,
        tr_velo_to_cam,
    })
}

/// The source: its ports, counters and reusable buffers.
#[derive(Debug)]
pub struct Source {
    cfg: SourceConfig,
    mode: InputMode,
    frames: Vec<FrameFiles>,
    stereo: Option<Pub<StereoFrame>>,
    /// Images per stereo message: 2, or 1 (the left image only, LIDAR mode with a scoring stage).
    views: u32,
    lidar: Option<Pub<LidarScan>>,
    stats: StatsReporter,
    scratch: Vec<u8>,
    next_frame_id: u64,
    /// Where the replay stands, kept across restarts of the source.
    pos: Position,
    /// Lockstep and the admission bound: the sink's answers.
    gate: Gate,
    /// Calibration cache for the odometry layout (one file for the whole sequence).
    calib_cache: Option<(PathBuf, Calib)>,
    /// `layout = "mcap"`: the bag (then `frames` is empty).
    bag: Option<mcap::BagInput>,
}

impl Source {
    /// Lists the dataset and creates the ports.
    pub fn new(
        bus: &Bus,
        cfg: SourceConfig,
        mode: InputMode,
        instance: &str,
    ) -> anyhow::Result<Self> {
        let (frames, bag) = match cfg.layout {
            Layout::Mcap => (
                Vec::new(),
                Some(mcap::BagInput::open(
                    cfg.dataset.clone(),
                    &cfg.mcap,
                    mode,
                    false,
                    mcap::limits(&cfg),
                )?),
            ),
            _ => (list_frames(&cfg)?, None),
        };
        let stereo = match mode {
            InputMode::Stereo | InputMode::Hybrid => Some(
                bus.publisher(prop3d_bus::STEREO, StageId::Source, 2 * 1242 * 375 * 3)
                    .context("creating the stereo publisher")?,
            ),
            InputMode::Lidar => None,
        };
        let lidar = match mode {
            InputMode::Lidar | InputMode::Hybrid => Some(
                bus.publisher(prop3d_bus::LIDAR, StageId::Source, 130_000)
                    .context("creating the LIDAR publisher")?,
            ),
            InputMode::Stereo => None,
        };
        let stats = StatsReporter::new(bus, StageId::Source, instance)?;
        let pos = Position::open(&prop3d_config::run_dir(bus.prefix()))?;
        let gate = Gate::new(
            bus,
            cfg.lockstep || cfg.max_in_flight > 0 || cfg.has_sink,
            cfg.max_in_flight,
            pos.seq,
        )?;
        Ok(Self {
            cfg,
            mode,
            frames,
            stereo,
            views: 2,
            lidar,
            stats,
            scratch: Vec::with_capacity(130_000 * 16),
            next_frame_id: now_ns() / 1000,
            calib_cache: None,
            pos,
            gate,
            bag,
        })
    }

    /// LIDAR mode: also publish each frame's left image (a one-view `StereoFrame`), which the scoring
    /// stage needs. No effect in the other modes, which publish the pair anyway.
    pub fn with_left_image(mut self, bus: &Bus) -> anyhow::Result<Self> {
        if self.stereo.is_none() {
            self.stereo = Some(
                bus.publisher(prop3d_bus::STEREO, StageId::Source, 1242 * 375 * 3)
                    .context("creating the left-image publisher")?,
            );
            self.views = 1;
            if let Some(b) = &mut self.bag {
                *b = mcap::BagInput::open(
                    b.path.clone(),
                    &self.cfg.mcap,
                    self.mode,
                    true,
                    mcap::limits(&self.cfg),
                )?;
            }
        }
        Ok(self)
    }

    /// The frames it will replay.
    pub fn frames(&self) -> &[FrameFiles] {
        &self.frames
    }

    /// Publishes one frame as source frame `source_seq`. On error nothing of it is published on the
    /// failing topic.
    pub fn publish_frame(&mut self, index: usize, source_seq: u64) -> Result<(), FrameError> {
        let f = &self.frames[index];
        let captured = now_ns();
        let calib = cached_calib(&mut self.calib_cache, self.cfg.layout, f)?;
        let mut frame = FrameHeader::new(self.next_frame_id, captured);
        frame.capture_realtime_ns = prop3d_frames::realtime_ns();
        frame.source_seq = source_seq;
        frame.sample_id = f.id.parse().unwrap_or(FrameHeader::LIVE);
        // Read and check every file before publishing anything, so a bad frame is skipped whole.
        // Sizes come from the headers (the file's length, the PNG's IHDR) and are checked against the
        // configured maxima before anything is read, loaned or decoded.
        let lidar_points = match self.lidar {
            Some(_) => {
                let n = prop3d_kitti::velodyne_point_count(&f.velodyne)?;
                let max = self
                    .cfg
                    .max_lidar_points
                    .min(prop3d_frames::MAX_LIDAR_POINTS);
                if n == 0 {
                    return Err(FrameError::Bad {
                        path: f.velodyne.clone(),
                        reason: "an empty velodyne scan (no point)".into(),
                    });
                }
                if n > max as usize {
                    return Err(FrameError::Bad {
                        path: f.velodyne.clone(),
                        reason: format!("{n} points, over [source] max_lidar_points {max}"),
                    });
                }
                Some(n)
            }
            None => None,
        };
        let image = match self.stereo {
            Some(_) if self.views == 1 => Some(self.checked_png(&f.left)?),
            Some(_) => {
                let a = self.checked_png(&f.left)?;
                let b = self.checked_png(&f.right)?;
                prop3d_kitti::check_pair(&f.left, &f.right, a, b)?;
                Some(a)
            }
            None => None,
        };
        if let (Some(n), Some(p)) = (lidar_points, self.lidar.as_mut()) {
            self.scratch.clear();
            std::fs::File::open(&f.velodyne)
                .and_then(|mut file| file.read_to_end(&mut self.scratch))
                .map_err(|e| FrameError::Bad {
                    path: f.velodyne.clone(),
                    reason: e.to_string(),
                })?;
            if self.scratch.len() != n * 16 {
                return Err(FrameError::Bad {
                    path: f.velodyne.clone(),
                    reason: "file changed while reading".into(),
                });
            }
            // LidarScan's validate() refuses a non-finite point, and the publisher checks what it built:
            // say so here, naming the file, rather than as a malformed message on the topic.
            if let Some(k) = self.scratch.chunks_exact(16).position(|rec| {
                rec.chunks_exact(4)
                    .any(|b| !f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite())
            }) {
                return Err(FrameError::Bad {
                    path: f.velodyne.clone(),
                    reason: format!(
                        "point {k} is not finite (NaN or infinite); the scan is refused"
                    ),
                });
            }
            let header = LidarHeader {
                frame,
                n_points: n as u32,
                _reserved: 0,
                calib,
            };
            let bytes = &self.scratch;
            p.publish(
                n,
                header,
                captured,
                |_, dst: &mut [MaybeUninit<LidarPoint>]| {
                    for (d, rec) in dst.iter_mut().zip(bytes.chunks_exact(16)) {
                        let g = |i: usize| {
                            f32::from_le_bytes([rec[i], rec[i + 1], rec[i + 2], rec[i + 3]])
                        };
                        d.write(LidarPoint {
                            x: g(0),
                            y: g(4),
                            z: g(8),
                            reflectance: g(12),
                        });
                    }
                    Ok::<(), FrameError>(())
                },
            )
            .map_err(publish_err)?;
        }
        if let (Some((w, h, c)), Some(p)) = (image, self.stereo.as_mut()) {
            let format = if c == 3 {
                PixelFormat::Rgb8
            } else {
                PixelFormat::Gray8
            };
            let header = StereoHeader {
                frame,
                width: w,
                height: h,
                format: format as u32,
                views: self.views,
                calib,
            };
            let n = w as usize * h as usize * c as usize;
            let (left, right) = (&f.left, &f.right);
            let views = self.views as usize;
            // Decoded straight into the loan, which is not cleared first: the decoder writes every byte
            // or fails (and then nothing is sent). The loan is shared memory that iceoryx2 created
            // zero-filled and only image bytes were written to since (`publish_in_place`).
            p.publish_in_place(views * n, header, captured, |_, bytes: &mut [u8]| {
                let (l, r) = bytes.split_at_mut(n);
                prop3d_kitti::decode_png_into(left, l)?;
                if views == 2 {
                    prop3d_kitti::decode_png_into(right, r)?;
                }
                Ok::<(), FrameError>(())
            })
            .map_err(publish_err)?;
        }
        self.next_frame_id += 1;
        Ok(())
    }

    /// Publishes the bag's current frame as source frame `source_seq`, converted straight into the
    /// loans; on error nothing of it is published on the failing topic.
    fn publish_bag_frame(&mut self, source_seq: u64) -> Result<(), FrameError> {
        let captured = now_ns();
        let missing = |what: &str| FrameError::Bad {
            path: self.cfg.dataset.clone(),
            reason: format!("the bag's frame has no {what}"),
        };
        let Some(f) = self.bag.as_ref().and_then(|b| b.replay.current()) else {
            return Err(missing("data"));
        };
        let calib = mcap::wire_calib(&f.calib);
        let mut frame = FrameHeader::new(self.next_frame_id, captured);
        frame.capture_realtime_ns = prop3d_frames::realtime_ns();
        frame.source_seq = source_seq;
        // Replay order: result files 000000.txt, 000001.txt, ...
        frame.sample_id = f.index;
        let views = self.views as usize;
        let image = match self.stereo {
            Some(_) if views == 2 && f.right.is_none() => return Err(missing("right image")),
            Some(_) => Some(f.left.ok_or_else(|| missing("left image"))?),
            None => None,
        };
        let cloud = match self.lidar {
            Some(_) => Some(f.cloud.ok_or_else(|| missing("LIDAR sweep"))?),
            None => None,
        };
        if let (Some(c), Some(p)) = (cloud, self.lidar.as_mut()) {
            let n = c.finite_points().count();
            let header = LidarHeader {
                frame,
                n_points: n as u32,
                _reserved: 0,
                calib,
            };
            p.publish(
                n,
                header,
                captured,
                |_, dst: &mut [MaybeUninit<LidarPoint>]| {
                    for (d, q) in dst.iter_mut().zip(c.finite_points()) {
                        d.write(LidarPoint {
                            x: q[0],
                            y: q[1],
                            z: q[2],
                            reflectance: q[3],
                        });
                    }
                    Ok::<(), FrameError>(())
                },
            )
            .map_err(publish_err)?;
        }
        if let (Some(left), Some(p)) = (image, self.stereo.as_mut()) {
            let format = if left.out_channels() == 3 {
                PixelFormat::Rgb8
            } else {
                PixelFormat::Gray8
            };
            let header = StereoHeader {
                frame,
                width: left.width,
                height: left.height,
                format: format as u32,
                views: self.views,
                calib,
            };
            let n = left.out_len();
            let right = f.right;
            // Converted straight into the loan, not cleared first: `convert_into` writes every byte of
            // an image (as the PNG decoder does for the KITTI layouts).
            p.publish_in_place(views * n, header, captured, |_, bytes: &mut [u8]| {
                let (l, r) = bytes.split_at_mut(n);
                left.convert_into(l);
                if let (2, Some(right)) = (views, right) {
                    right.convert_into(r);
                }
                Ok::<(), FrameError>(())
            })
            .map_err(publish_err)?;
        }
        self.next_frame_id += 1;
        Ok(())
    }

    /// The PNG's size and channels from its header, refused when over `[source] max_width x
    /// max_height`.
    fn checked_png(&self, path: &Path) -> Result<(u32, u32, u32), FrameError> {
        let (w, h, c) = prop3d_kitti::png_info(path)?;
        let (mw, mh) = (
            self.cfg.max_width.min(prop3d_frames::MAX_IMAGE_SIDE),
            self.cfg.max_height.min(prop3d_frames::MAX_IMAGE_SIDE),
        );
        if w > mw || h > mh {
            return Err(FrameError::Bad {
                path: path.to_path_buf(),
                reason: format!(
                    "{w}x{h} image, over [source] max_width x max_height {mw}x{mh}; not loaned or decoded"
                ),
            });
        }
        Ok((w, h, c))
    }

    /// Replays until done (or forever with `loop`), or until SIGTERM/SIGINT. Returns the number of frames
    /// published.
    pub fn run(&mut self) -> anyhow::Result<u64> {
        let rate = Rate::parse(&self.cfg.rate).with_context(|| {
            format!(
                "[source] rate: {:?} is neither a positive number of frames per second, \"max\" nor \"bag\"",
                self.cfg.rate
            )
        })?;
        self.stats.maybe_publish(true);
        tracing::info!(
            frames = self.frames.len(),
            bag = ?self.bag.as_ref().map(|b| &b.path),
            mode = ?self.mode,
            rate = %self.cfg.rate,
            looping = self.cfg.looping,
            "source ready"
        );
        let period_ns = match rate {
            Rate::Hz(hz) => (1e9 / hz) as u64,
            Rate::Max | Rate::Bag => 0,
        };
        if self.pos.index > 0 {
            tracing::info!(
                next_seq = self.pos.seq,
                next_sample = self.pos.index,
                "continuing the replay where the previous source process stopped"
            );
            if let Some(b) = &mut self.bag {
                b.skip(self.pos.index, self.cfg.looping);
            }
        }
        let mut published = 0u64;
        let mut next_ns = now_ns();
        let n = self.frames.len() as u64;
        let mut finished = false;
        loop {
            if (self.bag.is_none() && !self.cfg.looping && self.pos.index >= n)
                || (self.cfg.max_frames > 0 && self.pos.index >= self.cfg.max_frames)
            {
                finished = true;
                break;
            }
            // A bag is read up to its next frame before the frame gets a number: only then is its
            // end known.
            let bag_next = match &mut self.bag {
                Some(b) => match b.advance(self.cfg.looping) {
                    mcap::Next::End => {
                        finished = true;
                        break;
                    }
                    next => Some(next),
                },
                None => None,
            };
            if let (Rate::Bag, Some(b)) = (rate, &mut self.bag) {
                let wait = b.wait_ns(now_ns());
                if wait > 0 && !prop3d_bus::sleep_unless_shutdown(Duration::from_nanos(wait)) {
                    break;
                }
            } else if period_ns > 0 {
                let now = now_ns();
                if next_ns > now
                    && !prop3d_bus::sleep_unless_shutdown(Duration::from_nanos(next_ns - now))
                {
                    break;
                }
                // Never burst to catch up: schedule from now when we fell behind.
                next_ns = next_ns.max(now) + period_ns;
            } else if prop3d_bus::shutdown_requested() {
                break;
            }
            let i = (self.pos.index % n.max(1)) as usize;
            let seq = self.pos.seq;
            if period_ns == 0 && !self.cfg.lockstep && !self.gate.wait_for_room(seq) {
                break;
            }
            // Saved before the frame goes out: a kill in between loses this number (the sink counts it
            // lost) but never publishes one twice.
            self.pos.advance();
            if period_ns > 0 && !self.cfg.lockstep && !self.gate.admit(seq) {
                // The pipeline is full: this frame is skipped here, not decoded.
                self.stats.stats_mut().skipped += 1;
                let entries = [
                    LedgerEntry {
                        first_seq: seq,
                        end_seq: seq + 1,
                        kind: LedgerKind::Published as u32,
                        stage: StageId::Source as u32,
                    },
                    LedgerEntry {
                        first_seq: seq,
                        end_seq: seq + 1,
                        kind: LedgerKind::Skipped as u32,
                        stage: StageId::Source as u32,
                    },
                ];
                self.stats.send_ledger(&entries, 0);
                self.stats.maybe_publish(false);
                continue;
            }
            let started = now_ns();
            let result = match bag_next {
                None => self.publish_frame(i, seq),
                Some(mcap::Next::Rejected(e)) => Err(FrameError::from(e)),
                Some(_) => self.publish_bag_frame(seq),
            };
            let mut entries = [LedgerEntry {
                first_seq: seq,
                end_seq: seq + 1,
                kind: LedgerKind::Published as u32,
                stage: StageId::Source as u32,
            }; 2];
            let ok = result.is_ok();
            let n_entries = match result {
                Ok(()) => {
                    published += 1;
                    let s = self.stats.stats_mut();
                    s.frames_out = published;
                    self.stats.record_busy(now_ns() - started);
                    1
                }
                Err(e) => {
                    self.stats.stats_mut().rejected += 1;
                    let frame = self.frames.get(i).map_or("(bag)", |f| f.id.as_str());
                    tracing::warn!(frame, "skipped: {e}");
                    entries[1].kind = LedgerKind::Rejected as u32;
                    2
                }
            };
            self.stats.send_ledger(&entries[..n_entries], 0);
            self.stats.maybe_publish(false);
            if ok && !self.wait_for_sink(seq) {
                break;
            }
        }
        if finished {
            // End of stream: the sink then knows the final published count.
            self.stats.send_ledger(&[], FrameHeader::END_OF_STREAM);
            self.wait_until_accounted();
        }
        self.stats.maybe_publish(true);
        let s = self.stats.stats();
        tracing::info!(published, rejected = s.rejected, "source finished");
        if let Some(b) = &self.bag {
            let r = b.replay.stats();
            tracing::info!(
                frames = r.frames,
                unmatched_left = r.unmatched[0],
                unmatched_right = r.unmatched[1],
                unmatched_lidar = r.unmatched[2],
                non_finite_points = r.non_finite_points,
                "bag replayed"
            );
        }
        Ok(published)
    }

    /// End of the replay with a sink in the pipeline: stays (its publishers alive) until the sink has
    /// accounted for every frame this source numbered.
    fn wait_until_accounted(&mut self) {
        if self.cfg.has_sink {
            let end = self.pos.seq;
            self.gate.wait_accounted(
                end,
                self.cfg.lockstep_timeout_s,
                "every frame at the end of the replay",
            );
        }
    }

    /// Lockstep: waits until the sink has accounted for source frame `seq` (delivered or dropped).
    /// Returns `false` on shutdown. Without lockstep: returns at once.
    fn wait_for_sink(&mut self, seq: u64) -> bool {
        if !self.cfg.lockstep {
            return true;
        }
        self.gate
            .wait_accounted(seq + 1, self.cfg.lockstep_timeout_s, "the frame (lockstep)")
    }
}

/// The replay's place: the next source sequence number and the next sample (counting loops), kept in
/// `<run dir>/source.state` so that a restarted source continues with the next sample and numbers its
/// frames on without a gap.
#[derive(Debug)]
pub(crate) struct Position {
    seq: u64,
    index: u64,
    file: std::fs::File,
}

impl Position {
    pub(crate) fn open(dir: &Path) -> anyhow::Result<Self> {
        use std::os::unix::fs::FileExt;
        // Created 0750, or checked to be this user's alone (a systemd stage unit makes it itself).
        prop3d_config::rundir::ensure(dir)?;
        let path = dir.join("source.state");
        // Never through a symbolic link, and only a file of this user's.
        let file = prop3d_config::rundir::open_state(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let mut buf = [0u8; 24];
        let (mut seq, mut index) = (0, 0);
        if file.read_exact_at(&mut buf, 0).is_ok() {
            let word = |i: usize| {
                let mut b = [0u8; 8];
                b.copy_from_slice(&buf[i * 8..i * 8 + 8]);
                u64::from_le_bytes(b)
            };
            if word(0) == POSITION_MAGIC {
                (seq, index) = (word(1), word(2));
            } else {
                tracing::warn!(path = %path.display(), "not a source state file; starting at 0");
            }
        }
        Ok(Self { seq, index, file })
    }

    pub(crate) fn advance(&mut self) {
        use std::os::unix::fs::FileExt;
        self.seq += 1;
        self.index += 1;
        let mut buf = [0u8; 24];
        for (i, w) in [POSITION_MAGIC, self.seq, self.index].iter().enumerate() {
            buf[i * 8..i * 8 + 8].copy_from_slice(&w.to_le_bytes());
        }
        if let Err(e) = self.file.write_all_at(&buf, 0) {
            tracing::warn!("cannot save the replay position: {e}");
        }
    }
}

const POSITION_MAGIC: u64 = 0x7072_6f70_3364_5332; // "prop3dS2"

/// The calibration of a frame. The odometry layout has one file for the whole sequence: it is read once
/// and cached (no per-frame I/O or allocation); object frames each have their own file.
fn cached_calib(
    cache: &mut Option<(PathBuf, Calib)>,
    layout: Layout,
    f: &FrameFiles,
) -> Result<Calib, KittiError> {
    if layout == Layout::Odometry {
        if let Some((p, c)) = cache
            && *p == f.calib
        {
            return Ok(*c);
        }
        let c = read_calib(layout, &f.calib)?;
        *cache = Some((f.calib.clone(), c));
        return Ok(c);
    }
    read_calib(layout, &f.calib)
}

fn publish_err(e: PublishError<FrameError>) -> FrameError {
    match e {
        PublishError::Bus(b) => FrameError::Bus(b),
        PublishError::Fill(f) => f,
    }
}

/// Resolves the `[source]` section, command-line overrides and paths relative to the config file.
pub fn resolve_config(
    file: &ConfigFile,
    o: &Overrides,
) -> anyhow::Result<(SourceConfig, InputMode)> {
    let mut cfg: SourceConfig = file.section("source")?;
    let pipeline: PipelineSection = file.section("pipeline")?;
    let base = file
        .path()
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    if file.has("source") {
        if cfg.dataset.is_relative() {
            cfg.dataset = base.join(&cfg.dataset);
        }
        if let Some(ids) = &cfg.ids
            && ids.is_relative()
        {
            cfg.ids = Some(base.join(ids));
        }
    }
    if let Some(d) = &o.dataset {
        cfg.dataset = d.clone();
    }
    if let Some(l) = o.layout {
        cfg.layout = l;
    }
    if let Some(r) = &o.rate {
        cfg.rate = r.clone();
    }
    if o.looping {
        cfg.looping = true;
    }
    if let Some(i) = &o.ids {
        cfg.ids = Some(i.clone());
    }
    if let Some(s) = &o.sequence {
        cfg.sequence = s.clone();
    }
    if let Some(m) = o.max_frames {
        cfg.max_frames = m;
    }
    if o.lockstep {
        cfg.lockstep = true;
    }
    cfg.has_sink = pipeline.stages.iter().any(|s| s == "sink");
    if !cfg.has_sink {
        // Half a pipeline: no sink here accounts for frames, so there is nothing to bound by.
        cfg.max_in_flight = 0;
    }
    if let Some(bag) = &o.replay {
        cfg.dataset = bag.clone();
        cfg.layout = Layout::Mcap;
    }
    cfg.mcap.check(file)?;
    if Rate::parse(&cfg.rate) == Some(Rate::Bag) && cfg.layout != Layout::Mcap {
        return Err(file
            .bad_value(
                "source",
                "rate",
                "\"bag\" (the bag's own pace) needs layout = \"mcap\"",
            )
            .into());
    }
    if !(cfg.lockstep_timeout_s > 0.0 && cfg.lockstep_timeout_s.is_finite()) {
        return Err(file
            .bad_value("source", "lockstep_timeout_s", "expected seconds > 0")
            .into());
    }
    if Rate::parse(&cfg.rate).is_none() {
        return Err(file
            .bad_value(
                "source",
                "rate",
                format!(
                    "{:?}: expected frames per second, \"max\" or \"bag\"",
                    cfg.rate
                ),
            )
            .into());
    }
    Ok((cfg, o.mode.unwrap_or(pipeline.mode)))
}

/// The stage's entry point: config, bus, replay.
pub fn main(args: &StageArgs, o: &Overrides) -> anyhow::Result<()> {
    let file = args.config_file()?;
    let (cfg, mode) = resolve_config(&file, o)?;
    let instance = args.instance.clone().unwrap_or_else(|| "source".into());
    let bus = Bus::with_prefix(&instance, &args.prefix())?;
    let pipeline: PipelineSection = file.section("pipeline")?;
    let mut source = Source::new(&bus, cfg, mode, &instance)?;
    if pipeline.stages.iter().any(|s| s == "scoring") {
        source = source.with_left_image(&bus)?;
    }
    source.run()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source(text: &str) -> Result<SourceConfig, String> {
        ConfigFile::parse(Path::new("p.toml"), text)
            .map_err(|e| e.to_string())?
            .section::<SourceConfig>("source")
            .map_err(|e| e.to_string())
    }

    #[test]
    fn a_rate_may_be_a_toml_number_or_text() {
        for (text, rate) in [
            ("rate = 2", "2"),
            ("rate = 2.5", "2.5"),
            ("rate = \"3\"", "3"),
            ("rate = \"max\"", "max"),
        ] {
            let cfg = source(&format!("[source]\n{text}\n")).expect(text);
            assert_eq!(cfg.rate, rate, "{text}");
            assert!(Rate::parse(&cfg.rate).is_some(), "{text}");
        }
        let e = source("[source]\nrate = true\n").expect_err("a boolean");
        assert!(
            e.contains("p.toml") && e.contains("frames per second"),
            "{e}"
        );
        // The limits have their defaults, and can be set.
        let cfg = source("[source]\nmax_width = 640\nmax_height = 480\n").expect("limits");
        assert_eq!((cfg.max_width, cfg.max_height), (640, 480));
        assert_eq!(
            SourceConfig::default().max_lidar_points,
            prop3d_frames::MAX_LIDAR_POINTS
        );
    }
}
