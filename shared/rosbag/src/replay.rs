//! Frames out of a bag: stereo images paired by header stamp, a LIDAR sweep matched to them, and the
//! calibration from the camera infos and the LIDAR -> camera transform.
//!
//! A frame is anchored on the left image (or on the cloud when no image is wanted). The other streams
//! a frame needs are matched to the anchor's header stamp within a tolerance (stereo pairs: a few ms;
//! a sweep: most of a LIDAR period). An anchor that cannot be matched any more (the other stream is
//! past it, or the bag ended) is dropped and counted as unmatched, as is anything a stream holds for
//! longer than [`MAX_PENDING`] messages. Only the message bytes wait (in reused buffers); each image or
//! cloud is checked in full (type, encoding, sizes against the limits and the data length) when it
//! arrives, and converted only when its frame goes out ([`Image::convert_into`],
//! [`PointCloud::finite_points`]).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use crate::bag::{BagError, BagReader};
use crate::msgs::{
    Calibration, CameraInfo, ContentError, Image, Limits, PointCloud, StereoCalib, Transform,
};
use crate::schema::MsgType;

/// The topics a replay reads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    pub left: String,
    pub right: String,
    pub left_info: String,
    pub right_info: String,
    pub lidar: String,
    /// `tf2_msgs/msg/TFMessage` (as `/tf_static`) or `geometry_msgs/msg/TransformStamped`.
    pub transform: String,
    /// `prop3d_msgs/msg/Calibration` (prop3d's recordings): when present, the frame's calibration is
    /// taken from it exactly, instead of from the camera infos and the transform.
    pub calibration: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            left: "/camera/left/image_rect".into(),
            right: "/camera/right/image_rect".into(),
            left_info: "/camera/left/camera_info".into(),
            right_info: "/camera/right/camera_info".into(),
            lidar: "/lidar/points".into(),
            transform: "/tf_static".into(),
            calibration: "/prop3d/calibration".into(),
        }
    }
}

/// What a replay reads and how it matches.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayConfig {
    pub topics: Topics,
    /// Streams a frame needs.
    pub left: bool,
    pub right: bool,
    pub lidar: bool,
    /// Largest stamp difference between a left and a right image of one pair.
    pub stereo_tolerance_ns: u64,
    /// Largest stamp difference between the left image and the sweep of one frame.
    pub lidar_tolerance_ns: u64,
    pub limits: Limits,
    /// LIDAR -> camera (3x4, row-major), overriding the bag's transforms.
    pub lidar_to_camera: Option<[f64; 12]>,
    /// The longest MCAP record (message or decompressed chunk) read at once.
    pub max_record_bytes: usize,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            topics: Topics::default(),
            left: true,
            right: true,
            lidar: false,
            stereo_tolerance_ns: 10_000_000,
            lidar_tolerance_ns: 60_000_000,
            limits: Limits::default(),
            lidar_to_camera: None,
            max_record_bytes: 256 << 20,
        }
    }
}

/// Messages a stream holds while waiting for the others.
pub const MAX_PENDING: usize = 8;

/// Why a replay step failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The bag cannot be read on: the replay ends.
    #[error(transparent)]
    Bag(#[from] BagError),
    /// One message was refused: its frame is lost, the replay goes on.
    #[error("{path}: topic {topic}: message {index} ({ty}): {source}")]
    Message {
        path: PathBuf,
        topic: String,
        index: u64,
        ty: &'static str,
        source: ContentError,
    },
    /// The two images of a pair differ in size or format: the frame is lost.
    #[error("{path}: stereo pair at {stamp_ns} ns: left {left}, right {right}")]
    Pair {
        path: PathBuf,
        stamp_ns: u64,
        left: String,
        right: String,
    },
    /// The bag ended before it gave what every frame needs (camera info, a LIDAR -> camera transform).
    #[error("{path}: no frame: {what}")]
    Calibration { path: PathBuf, what: String },
}

impl ReplayError {
    /// Whether the replay can go on after it (one frame lost) or must end.
    pub fn is_fatal(&self) -> bool {
        matches!(self, Self::Bag(_) | Self::Calibration { .. })
    }
}

/// Counters of a replay.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReplayStats {
    pub frames: u64,
    /// Left images, right images and sweeps dropped without a partner.
    pub unmatched: [u64; 3],
    /// Messages refused (each one lost frame, reported as an error of `next_frame`).
    pub rejected: u64,
    /// Points with a non-finite coordinate, dropped from the sweeps handed out.
    pub non_finite_points: u64,
}

/// The calibration of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameCalib {
    pub stereo: StereoCalib,
    /// LIDAR -> left camera (the camera info's frame), 3x4: identity without a cloud.
    pub lidar_to_camera: [f64; 12],
    /// The left camera info's image size.
    pub width: u32,
    pub height: u32,
}

/// One frame, borrowing the replay's buffers until the next call.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Replay order (0 first; again 0 after [`Replay::rewind`]).
    pub index: u64,
    /// The anchor's header stamp (ns).
    pub stamp_ns: u64,
    pub left: Option<Image<'a>>,
    pub right: Option<Image<'a>>,
    pub cloud: Option<PointCloud<'a>>,
    pub calib: FrameCalib,
}

impl Frame<'_> {
    /// Points of the sweep with finite coordinates.
    pub fn finite_points(&self) -> usize {
        self.cloud.map_or(0, |c| c.finite_points().count())
    }
}

/// What a message's topic is to a replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    LeftInfo,
    RightInfo,
    Calibration,
    Transform,
    Stream(usize),
}

const LEFT: usize = 0;
const RIGHT: usize = 1;
const LIDAR: usize = 2;

#[derive(Debug)]
struct Slot {
    stamp: u64,
    buf: Vec<u8>,
}

#[derive(Debug)]
struct Stream {
    topic: String,
    ty: MsgType,
    needed: bool,
    pending: VecDeque<Slot>,
}

/// Reads frames out of a bag.
#[derive(Debug)]
pub struct Replay {
    reader: BagReader,
    cfg: ReplayConfig,
    streams: [Stream; 3],
    /// The slots of the frame handed out last.
    out: [Option<Slot>; 3],
    pool: Vec<Vec<u8>>,
    scratch: Vec<u8>,
    left_info: Option<CameraInfo>,
    right_info: Option<CameraInfo>,
    transforms: Vec<Transform>,
    /// The last `prop3d_msgs/msg/Calibration`, if the bag has that topic.
    exact: Option<Calibration>,
    /// What the last frame that could not go out lacked.
    missing: Option<String>,
    /// The index and calibration of the frame in `out`.
    last: Option<(u64, FrameCalib)>,
    ended: bool,
    next_index: u64,
    stats: ReplayStats,
}

impl Replay {
    pub fn open(path: &Path, cfg: ReplayConfig) -> Result<Self, ReplayError> {
        let mut reader = BagReader::open(path, cfg.max_record_bytes)?;
        let t = &cfg.topics;
        let mut wanted = vec![
            t.left_info.as_str(),
            t.transform.as_str(),
            t.calibration.as_str(),
        ];
        if cfg.left {
            wanted.push(&t.left);
        }
        if cfg.right {
            wanted.extend([t.right.as_str(), t.right_info.as_str()]);
        }
        if cfg.lidar {
            wanted.push(&t.lidar);
        }
        reader.set_wanted(&wanted);
        let stream = |topic: &str, ty, needed| Stream {
            topic: topic.to_string(),
            ty,
            needed,
            pending: VecDeque::with_capacity(MAX_PENDING + 1),
        };
        let streams = [
            stream(&t.left, MsgType::Image, cfg.left),
            stream(&t.right, MsgType::Image, cfg.right),
            stream(&t.lidar, MsgType::PointCloud2, cfg.lidar),
        ];
        let replay = Self {
            reader,
            streams,
            out: [None, None, None],
            pool: Vec::new(),
            scratch: Vec::new(),
            left_info: None,
            right_info: None,
            transforms: Vec::new(),
            exact: None,
            missing: None,
            last: None,
            ended: false,
            next_index: 0,
            stats: ReplayStats::default(),
            cfg,
        };
        replay.check_summaries()?;
        Ok(replay)
    }

    /// Checks the wanted topics' types in the files' summaries, so that a wrong type is an error at
    /// the start rather than at its first message (files without a summary are checked as they play).
    fn check_summaries(&self) -> Result<(), ReplayError> {
        let t = &self.cfg.topics;
        let mut expect: Vec<(&str, &[MsgType])> =
            vec![(t.left_info.as_str(), &[MsgType::CameraInfo])];
        expect.push((
            t.transform.as_str(),
            &[MsgType::TfMessage, MsgType::TransformStamped],
        ));
        expect.push((t.calibration.as_str(), &[MsgType::Calibration]));
        if self.cfg.left {
            expect.push((t.left.as_str(), &[MsgType::Image]));
        }
        if self.cfg.right {
            expect.push((t.right.as_str(), &[MsgType::Image]));
            expect.push((t.right_info.as_str(), &[MsgType::CameraInfo]));
        }
        if self.cfg.lidar {
            expect.push((t.lidar.as_str(), &[MsgType::PointCloud2]));
        }
        for file in self.reader.files() {
            let Some(topics) = crate::bag::read_summary(file)? else {
                continue;
            };
            for s in &topics {
                let Some((_, types)) = expect.iter().find(|(n, _)| *n == s.name) else {
                    continue;
                };
                if !types.iter().any(|ty| ty.is_named(&s.schema_name)) {
                    return Err(BagError::WrongType {
                        path: file.clone(),
                        topic: s.name.clone(),
                        index: 0,
                        found: s.schema_name.clone(),
                        encoding: s.schema_encoding.clone(),
                        expected: types[0].name(),
                    }
                    .into());
                }
            }
        }
        Ok(())
    }

    pub fn stats(&self) -> ReplayStats {
        self.stats
    }

    pub fn config(&self) -> &ReplayConfig {
        &self.cfg
    }

    /// The bag's `.mcap` files.
    pub fn files(&self) -> &[PathBuf] {
        self.reader.files()
    }

    /// Starts again at the first frame (calibration kept: it is the same bag).
    pub fn rewind(&mut self) -> Result<(), ReplayError> {
        self.reader.rewind()?;
        for s in &mut self.streams {
            while let Some(slot) = s.pending.pop_front() {
                self.pool.push(slot.buf);
            }
        }
        self.ended = false;
        self.next_index = 0;
        Ok(())
    }

    /// The next frame; `Ok(None)` at the end of the bag. A [`ReplayError::Message`] or `Pair` error
    /// is one lost frame (call again); a fatal one ([`ReplayError::is_fatal`]) ends the replay.
    pub fn next_frame(&mut self) -> Result<Option<Frame<'_>>, ReplayError> {
        self.last = None;
        loop {
            if self.try_match()? {
                return match self.check_out() {
                    Ok(calib) => Ok(Some(self.frame(calib))),
                    Err(e) => {
                        self.stats.rejected += 1;
                        Err(e)
                    }
                };
            }
            if self.ended {
                for k in 0..3 {
                    while let Some(slot) = self.streams[k].pending.pop_front() {
                        self.stats.unmatched[k] += 1;
                        self.pool.push(slot.buf);
                    }
                }
                if self.stats.frames == 0
                    && let Some(what) = self.missing.take()
                {
                    return Err(ReplayError::Calibration {
                        path: self.reader.path().to_path_buf(),
                        what,
                    });
                }
                return Ok(None);
            }
            let mut buf = std::mem::take(&mut self.scratch);
            let got = self.reader.next_into(&mut buf);
            let result = match got {
                Ok(None) => {
                    self.ended = true;
                    Ok(())
                }
                Ok(Some(meta)) => self.take_message(meta, &mut buf),
                Err(e) => Err(e.into()),
            };
            self.scratch = buf;
            if let Err(e) = result {
                if !e.is_fatal() {
                    self.stats.rejected += 1;
                }
                return Err(e);
            }
        }
    }

    /// Files one message: an image or cloud into its stream, a camera info or transform into the
    /// calibration. `buf` is the message; it is swapped into a stream's slot when kept.
    fn take_message(
        &mut self,
        meta: crate::bag::MessageMeta,
        buf: &mut Vec<u8>,
    ) -> Result<(), ReplayError> {
        // What the topic is, without copying its name (this runs for every message).
        let role = {
            let name = &self.reader.topic(meta.topic).name;
            let t = &self.cfg.topics;
            if *name == t.left_info {
                Role::LeftInfo
            } else if *name == t.right_info {
                Role::RightInfo
            } else if *name == t.calibration {
                Role::Calibration
            } else if *name == t.transform {
                Role::Transform
            } else if let Some(k) =
                (0..3).find(|&k| self.streams[k].needed && self.streams[k].topic == *name)
            {
                Role::Stream(k)
            } else {
                return Ok(());
            }
        };
        // Only on error: the file, topic and message it names.
        let reader = &self.reader;
        let ty_err = |ty: MsgType, e: ContentError| ReplayError::Message {
            path: reader.current_file().to_path_buf(),
            topic: reader.topic(meta.topic).name.clone(),
            index: meta.index,
            ty: ty.name(),
            source: e,
        };
        let k = match role {
            Role::LeftInfo | Role::RightInfo => {
                self.reader
                    .check_topic(meta.topic, MsgType::CameraInfo, meta.index)?;
                let reader = &self.reader;
                let info = CameraInfo::decode(buf).map_err(|e| ReplayError::Message {
                    path: reader.current_file().to_path_buf(),
                    topic: reader.topic(meta.topic).name.clone(),
                    index: meta.index,
                    ty: MsgType::CameraInfo.name(),
                    source: e,
                })?;
                if role == Role::LeftInfo {
                    self.left_info = Some(info);
                } else {
                    self.right_info = Some(info);
                }
                return Ok(());
            }
            Role::Calibration => {
                let c = Calibration::decode(buf).map_err(|e| ty_err(MsgType::Calibration, e));
                self.reader
                    .check_topic(meta.topic, MsgType::Calibration, meta.index)?;
                self.exact = Some(c?);
                return Ok(());
            }
            Role::Transform => {
                let stamped =
                    MsgType::TransformStamped.is_named(&self.reader.topic(meta.topic).schema_name);
                let list = if stamped {
                    Transform::decode(buf).map(|t| vec![t])
                } else {
                    Transform::decode_tf(buf)
                }
                .map_err(|e| ty_err(MsgType::TfMessage, ContentError::Cdr(e)));
                let ty = if stamped {
                    MsgType::TransformStamped
                } else {
                    MsgType::TfMessage
                };
                self.reader.check_topic(meta.topic, ty, meta.index)?;
                for tf in list? {
                    self.transforms.retain(|o| {
                        !(o.frame_id == tf.frame_id && o.child_frame_id == tf.child_frame_id)
                    });
                    self.transforms.push(tf);
                }
                return Ok(());
            }
            Role::Stream(k) => k,
        };
        let ty = self.streams[k].ty;
        let limits = self.cfg.limits;
        let stamp = match ty {
            MsgType::PointCloud2 => PointCloud::decode(buf, &limits)
                .map(|c| c.header.stamp.ns())
                .map_err(|e| ty_err(ty, e)),
            _ => Image::decode(buf, &limits)
                .map(|i| i.header.stamp.ns())
                .map_err(|e| ty_err(ty, e)),
        };
        // The topic's type first: a message of the wrong type is that error, not a decoding one.
        self.reader.check_topic(meta.topic, ty, meta.index)?;
        let stamp = stamp?;
        let s = &mut self.streams[k];
        if s.pending.len() >= MAX_PENDING
            && let Some(old) = s.pending.pop_front()
        {
            self.stats.unmatched[k] += 1;
            self.pool.push(old.buf);
        }
        let mut slot_buf = self.pool.pop().unwrap_or_default();
        std::mem::swap(&mut slot_buf, buf);
        s.pending.push_back(Slot {
            stamp,
            buf: slot_buf,
        });
        Ok(())
    }

    fn drop_front(&mut self, k: usize) {
        if let Some(slot) = self.streams[k].pending.pop_front() {
            self.stats.unmatched[k] += 1;
            self.pool.push(slot.buf);
        }
    }

    /// Matches the oldest anchor with the other streams; on success moves the slots to `out`.
    fn try_match(&mut self) -> Result<bool, ReplayError> {
        let anchor = if self.cfg.left { LEFT } else { LIDAR };
        'anchor: loop {
            let Some(a) = self.streams[anchor].pending.front().map(|s| s.stamp) else {
                return Ok(false);
            };
            let mut pick = [None; 3];
            pick[anchor] = Some(0);
            for k in [RIGHT, LIDAR] {
                if k == anchor || !self.streams[k].needed {
                    continue;
                }
                let tol = if k == RIGHT {
                    self.cfg.stereo_tolerance_ns
                } else {
                    self.cfg.lidar_tolerance_ns
                };
                let p = &self.streams[k].pending;
                let best = p
                    .iter()
                    .enumerate()
                    .filter(|(_, s)| s.stamp.abs_diff(a) <= tol)
                    .min_by_key(|(_, s)| s.stamp.abs_diff(a))
                    .map(|(i, _)| i);
                match best {
                    // A nearer one may still come while the stream is not past the anchor.
                    Some(i) if p.back().is_some_and(|b| b.stamp >= a) || self.ended => {
                        pick[k] = Some(i)
                    }
                    Some(_) => return Ok(false),
                    None if self.ended || p.back().is_some_and(|b| b.stamp > a + tol) => {
                        // The anchor can never be matched; messages of this stream older than it
                        // cannot match a later anchor either.
                        self.drop_front(anchor);
                        while self.streams[k]
                            .pending
                            .front()
                            .is_some_and(|s| s.stamp + tol < a)
                        {
                            self.drop_front(k);
                        }
                        continue 'anchor;
                    }
                    None => return Ok(false),
                }
            }
            if let Some(what) = self.calibration_gap() {
                self.missing = Some(what);
                if self.ended || self.streams[anchor].pending.len() >= MAX_PENDING {
                    self.drop_front(anchor);
                    continue 'anchor;
                }
                return Ok(false);
            }
            for (k, p) in pick.iter().enumerate() {
                let Some(i) = *p else {
                    if let Some(old) = self.out[k].take() {
                        self.pool.push(old.buf);
                    }
                    continue;
                };
                for _ in 0..i {
                    self.drop_front(k);
                }
                let slot = self.streams[k].pending.pop_front();
                if let Some(old) = std::mem::replace(&mut self.out[k], slot) {
                    self.pool.push(old.buf);
                }
            }
            return Ok(true);
        }
    }

    /// What the next frame still lacks to be calibrated, if anything.
    fn calibration_gap(&self) -> Option<String> {
        let t = &self.cfg.topics;
        if self.exact.is_some() {
            // A prop3d recording: its own calibration is complete.
            return None;
        }
        if self.left_info.is_none() {
            return Some(format!("no CameraInfo on {}", t.left_info));
        }
        if self.cfg.right && self.right_info.is_none() {
            return Some(format!("no CameraInfo on {}", t.right_info));
        }
        if self.cfg.lidar && self.cfg.lidar_to_camera.is_none() && self.exact.is_none() {
            let cloud = self.streams[LIDAR].pending.front()?;
            if let Err(e) = self.lidar_transform(&cloud.buf) {
                return Some(e);
            }
        }
        None
    }

    /// LIDAR -> camera for a cloud message: the configured matrix, or the bag's transform between the
    /// cloud's frame and the left camera info's frame (either direction), or the identity when the
    /// two frames are one.
    fn lidar_transform(&self, cloud: &[u8]) -> Result<[f64; 12], String> {
        if let Some(m) = self
            .cfg
            .lidar_to_camera
            .or(self.exact.map(|c| c.lidar_to_camera))
        {
            return Ok(m);
        }
        let lidar = PointCloud::decode(cloud, &self.cfg.limits)
            .map(|c| c.header.frame_id.to_string())
            .unwrap_or_default();
        let camera = self
            .left_info
            .as_ref()
            .map(|i| i.frame_id.clone())
            .unwrap_or_default();
        if lidar == camera {
            return Ok(IDENTITY_3X4);
        }
        for tf in &self.transforms {
            if tf.frame_id == camera && tf.child_frame_id == lidar {
                return Ok(tf.matrix());
            }
            if tf.frame_id == lidar && tf.child_frame_id == camera {
                return Ok(crate::msgs::invert_rigid(&tf.matrix()));
            }
        }
        let have: Vec<String> = self
            .transforms
            .iter()
            .map(|t| format!("{} -> {}", t.child_frame_id, t.frame_id))
            .collect();
        Err(format!(
            "no transform from the LIDAR frame {lidar:?} to the camera frame {camera:?} on {} \
             (it has: {}); give [source.mcap] lidar_to_camera",
            self.cfg.topics.transform,
            if have.is_empty() {
                "none".to_string()
            } else {
                have.join(", ")
            }
        ))
    }

    /// Checks the frame in `out` (its calibration, the pair's sizes) and counts its non-finite points.
    fn check_out(&mut self) -> Result<FrameCalib, ReplayError> {
        let limits = self.cfg.limits;
        // Only for an error (this runs for every frame).
        let path = || self.reader.current_file().to_path_buf();
        // A prop3d recording of a pipeline without images has its exact calibration and no camera info.
        let left_info = self.left_info.as_ref();
        if left_info.is_none() && self.exact.is_none() {
            return Err(ReplayError::Calibration {
                path: path(),
                what: "no left camera info".into(),
            });
        }
        let right_info = self.right_info.as_ref().filter(|_| self.cfg.right);
        let stereo = match self.exact {
            // A prop3d recording: its calibration exactly (KITTI's P3 even without a right image).
            Some(c) => StereoCalib {
                p_left: c.p_left,
                p_right: c.p_right,
                r_left: c.r_rect,
            },
            None => {
                let left_info = left_info.ok_or_else(|| ReplayError::Calibration {
                    path: path(),
                    what: "no left camera info".into(),
                })?;
                StereoCalib::new(left_info, right_info).map_err(|source| ReplayError::Message {
                    path: path(),
                    topic: self.cfg.topics.right_info.clone(),
                    index: self.reader.topic_count(&self.cfg.topics.right_info),
                    ty: MsgType::CameraInfo.name(),
                    source,
                })?
            }
        };
        let lidar_to_camera = match (&self.out[LIDAR], self.exact) {
            (Some(s), _) => self
                .lidar_transform(&s.buf)
                .map_err(|what| ReplayError::Calibration { path: path(), what })?,
            (None, Some(c)) => self.cfg.lidar_to_camera.unwrap_or(c.lidar_to_camera),
            (None, None) => IDENTITY_3X4,
        };
        let image = |k: usize| {
            self.out[k]
                .as_ref()
                .and_then(|s| Image::decode(&s.buf, &limits).ok())
        };
        if let (Some(l), Some(r)) = (image(LEFT), image(RIGHT))
            && (l.width, l.height, l.out_channels()) != (r.width, r.height, r.out_channels())
        {
            let d = |i: &Image<'_>| format!("{}x{} {}", i.width, i.height, i.encoding.as_str());
            return Err(ReplayError::Pair {
                path: path(),
                stamp_ns: l.header.stamp.ns(),
                left: d(&l),
                right: d(&r),
            });
        }
        let (width, height) = left_info.map_or((0, 0), |i| (i.width, i.height));
        if let Some(c) = self.out[LIDAR]
            .as_ref()
            .and_then(|s| PointCloud::decode(&s.buf, &limits).ok())
        {
            self.stats.non_finite_points += (c.len() - c.finite_points().count()) as u64;
        }
        Ok(FrameCalib {
            stereo,
            lidar_to_camera,
            width,
            height,
        })
    }

    /// Hands out the frame in `out`, checked by `take_message` and [`Replay::check_out`].
    fn frame(&mut self, calib: FrameCalib) -> Frame<'_> {
        let index = self.next_index;
        self.next_index += 1;
        self.stats.frames += 1;
        self.last = Some((index, calib));
        self.views(index, calib)
    }

    /// The frame the last successful [`Replay::next_frame`] returned, again (`None` before the first, or
    /// after an error or the end).
    pub fn current(&self) -> Option<Frame<'_>> {
        self.last.map(|(index, calib)| self.views(index, calib))
    }

    fn views(&self, index: u64, calib: FrameCalib) -> Frame<'_> {
        let limits = self.cfg.limits;
        let image = |k: usize| {
            self.out[k]
                .as_ref()
                .and_then(|s| Image::decode(&s.buf, &limits).ok())
        };
        let (left, right) = (image(LEFT), image(RIGHT));
        let cloud = self.out[LIDAR]
            .as_ref()
            .and_then(|s| PointCloud::decode(&s.buf, &limits).ok());
        let stamp_ns = left
            .map(|l| l.header.stamp.ns())
            .or(cloud.map(|c| c.header.stamp.ns()))
            .unwrap_or_default();
        Frame {
            index,
            stamp_ns,
            left,
            right,
            cloud,
            calib,
        }
    }
}

/// `[I | 0]`.
pub const IDENTITY_3X4: [f64; 12] = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];

/// The first camera info on `topic` (for the image size of a bag before it plays).
pub fn first_camera_info(
    path: &Path,
    topic: &str,
    max_record_bytes: usize,
) -> Result<Option<CameraInfo>, ReplayError> {
    let mut reader = BagReader::open(path, max_record_bytes)?;
    reader.set_wanted(&[topic]);
    let mut buf = Vec::new();
    let Some(meta) = reader.next_into(&mut buf)? else {
        return Ok(None);
    };
    let file = reader.current_file().to_path_buf();
    reader
        .topic_mut(meta.topic)
        .check(MsgType::CameraInfo, &file, meta.index)?;
    CameraInfo::decode(&buf)
        .map(Some)
        .map_err(|source| ReplayError::Message {
            path: file,
            topic: topic.to_string(),
            index: meta.index,
            ty: MsgType::CameraInfo.name(),
            source,
        })
}
