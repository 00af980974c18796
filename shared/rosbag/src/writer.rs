//! Writing a ROS 2 bag as one `.mcap` file (profile `ros2`, message encoding `cdr`, `ros2msg` schemas
//! with every dependency), chunked and zstd-compressed, which `ros2 bag play`, Foxglove and the
//! third-party Python readers open.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;

use crate::cdr::CdrWriter;
use crate::msgs::{
    Calibration, CameraInfo, Encoding, Header, Stamp, Transform, encode_image, encode_point_cloud,
};
use crate::schema::MsgType;

/// Why a bag could not be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{path}: topic {topic} was added as {first}, not {second}")]
    TopicType {
        path: PathBuf,
        topic: String,
        first: &'static str,
        second: &'static str,
    },
}

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Compression {
    None,
    #[default]
    Zstd,
    Lz4,
}

/// A topic of the bag being written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicId {
    channel: u16,
    ty: MsgType,
}

/// A 3D box in the frame of its header: centre, orientation (quaternion `x, y, z, w`) and full extents
/// along the box's own axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3<'a> {
    pub class_id: &'a str,
    pub score: f64,
    pub center: [f64; 3],
    pub orientation: [f64; 4],
    pub size: [f64; 3],
}

impl<'a> Box3<'a> {
    /// A KITTI box (`h w l` dimensions, `x y z` the bottom centre in the rectified camera frame, `ry`
    /// about the camera's y axis, which points down) in that same camera frame.
    #[allow(clippy::too_many_arguments)]
    pub fn from_kitti(
        class_id: &'a str,
        score: f64,
        h: f64,
        w: f64,
        l: f64,
        x: f64,
        y: f64,
        z: f64,
        ry: f64,
    ) -> Self {
        Self {
            class_id,
            score,
            center: [x, y - h / 2.0, z],
            orientation: [0.0, (ry / 2.0).sin(), 0.0, (ry / 2.0).cos()],
            size: [l, h, w],
        }
    }

    /// The 8 corners: bit 0 of the index picks +x, bit 1 +y, bit 2 +z (box axes).
    pub fn corners(&self) -> [[f64; 3]; 8] {
        let m = Transform {
            stamp: Stamp::default(),
            frame_id: String::new(),
            child_frame_id: String::new(),
            translation: self.center,
            rotation: self.orientation,
        }
        .matrix();
        std::array::from_fn(|i| {
            let s = |bit: usize, k: usize| {
                if i >> bit & 1 == 1 {
                    self.size[k] / 2.0
                } else {
                    -self.size[k] / 2.0
                }
            };
            let p = [s(0, 0), s(1, 1), s(2, 2)];
            std::array::from_fn(|r| {
                m[r * 4] * p[0] + m[r * 4 + 1] * p[1] + m[r * 4 + 2] * p[2] + m[r * 4 + 3]
            })
        })
    }
}

/// The 12 edges of a box as corner index pairs.
const EDGES: [(usize, usize); 12] = [
    (0, 1),
    (2, 3),
    (4, 5),
    (6, 7),
    (0, 2),
    (1, 3),
    (4, 6),
    (5, 7),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];

/// The stage stamps of one frame, for [`BagWriter::latency`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameLatency<'a> {
    pub frame_id: u64,
    pub source_seq: u64,
    pub sample_id: u64,
    pub sensor_ts_ns: u64,
    /// From the sensor stamp to the recorder's receipt of the detections.
    pub end_to_end_ms: f64,
    /// Per stage: its name, when it received the frame and when it published (CLOCK_MONOTONIC ns).
    pub stamps: &'a [(&'a str, u64, u64)],
}

/// A 2D box in image pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box2<'a> {
    pub class_id: &'a str,
    pub score: f64,
    pub left: f64,
    pub top: f64,
    pub right: f64,
    pub bottom: f64,
}

/// How a box is drawn as markers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MarkerStyle {
    /// Its 12 edges (`LINE_LIST`).
    #[default]
    Edges,
    /// A translucent solid (`CUBE`).
    Cube,
}

/// RGBA colour of a class (KITTI's three, then one for the rest).
pub fn class_color(class_id: &str) -> [f32; 4] {
    match class_id {
        "Car" => [1.0, 0.25, 0.2, 1.0],
        "Pedestrian" => [0.2, 0.9, 0.3, 1.0],
        "Cyclist" => [0.25, 0.5, 1.0, 1.0],
        _ => [1.0, 0.9, 0.2, 1.0],
    }
}

/// `visualization_msgs/msg/Marker` type and action codes used here.
mod marker {
    pub const CUBE: i32 = 1;
    pub const LINE_LIST: i32 = 5;
    pub const TEXT_VIEW_FACING: i32 = 9;
    pub const ADD: i32 = 0;
    pub const DELETEALL: i32 = 3;
}

/// A ROS 2 MCAP bag being written. Call [`BagWriter::finish`] to write the summary (a file dropped
/// without it still holds every complete chunk, which readers recover).
pub struct BagWriter {
    path: PathBuf,
    w: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<MsgType, u16>,
    topics: HashMap<String, TopicId>,
    sequences: HashMap<u16, u32>,
    buf: Vec<u8>,
}

impl std::fmt::Debug for BagWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BagWriter")
            .field("path", &self.path)
            .field("topics", &self.topics)
            .finish_non_exhaustive()
    }
}

impl BagWriter {
    pub fn create(path: &Path, compression: Compression) -> Result<Self, WriteError> {
        let file = File::create(path).map_err(|source| WriteError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let compression = match compression {
            Compression::None => None,
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
        };
        let w = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("prop3d-rosbag/", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .chunk_size(Some(4 << 20))
            .create(BufWriter::new(file))
            .map_err(|source| WriteError::Mcap {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            w,
            schemas: HashMap::new(),
            topics: HashMap::new(),
            sequences: HashMap::new(),
            buf: Vec::new(),
        })
    }

    fn mcap_err(&self, source: mcap::McapError) -> WriteError {
        WriteError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// Adds (once) a topic of type `ty`.
    pub fn topic(&mut self, name: &str, ty: MsgType) -> Result<TopicId, WriteError> {
        if let Some(t) = self.topics.get(name) {
            if t.ty != ty {
                return Err(WriteError::TopicType {
                    path: self.path.clone(),
                    topic: name.into(),
                    first: t.ty.name(),
                    second: ty.name(),
                });
            }
            return Ok(*t);
        }
        let schema = match self.schemas.get(&ty) {
            Some(&id) => id,
            None => {
                let id = self
                    .w
                    .add_schema(ty.name(), "ros2msg", ty.definition().as_bytes())
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(ty, id);
                id
            }
        };
        // rosbag2 reads the publishers' QoS from this key; an empty list means the defaults.
        let metadata = [("offered_qos_profiles".to_string(), String::new())].into();
        let channel = self
            .w
            .add_channel(schema, name, "cdr", &metadata)
            .map_err(|e| self.mcap_err(e))?;
        let t = TopicId { channel, ty };
        self.topics.insert(name.into(), t);
        Ok(t)
    }

    /// Writes a message already encoded as CDR.
    pub fn write_raw(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<(), WriteError> {
        let seq = self.sequences.entry(topic.channel).or_insert(0);
        let header = MessageHeader {
            channel_id: topic.channel,
            sequence: *seq,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        *seq = seq.wrapping_add(1);
        self.w
            .write_to_known_channel(&header, data)
            .map_err(|source| WriteError::Mcap {
                path: self.path.clone(),
                source,
            })
    }

    /// Encodes with `f` into the reused buffer and writes it at `log_time_ns`.
    fn write_with(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        publish_time_ns: u64,
        f: impl FnOnce(&mut Vec<u8>),
    ) -> Result<(), WriteError> {
        let mut buf = std::mem::take(&mut self.buf);
        f(&mut buf);
        let r = self.write_raw(topic, log_time_ns, publish_time_ns, &buf);
        self.buf = buf;
        r
    }

    #[allow(clippy::too_many_arguments)]
    pub fn image(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        header: Header<'_>,
        width: u32,
        height: u32,
        encoding: Encoding,
        pixels: &[u8],
    ) -> Result<(), WriteError> {
        let publish = header.stamp.ns();
        self.write_with(topic, log_time_ns, publish, |b| {
            encode_image(b, header, width, height, encoding, pixels)
        })
    }

    pub fn camera_info(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        info: &CameraInfo,
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, info.stamp.ns(), |b| info.encode(b))
    }

    pub fn point_cloud(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        header: Header<'_>,
        points: &[[f32; 4]],
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, header.stamp.ns(), |b| {
            encode_point_cloud(b, header, points)
        })
    }

    /// A `tf2_msgs/msg/TFMessage` (as on `/tf_static`).
    pub fn transforms(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        transforms: &[Transform],
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, log_time_ns, |b| {
            Transform::encode_tf(b, transforms)
        })
    }

    /// A `vision_msgs/msg/Detection3DArray`.
    pub fn detections(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        header: Header<'_>,
        boxes: &[Box3<'_>],
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, header.stamp.ns(), |b| {
            encode_detections(b, header, boxes)
        })
    }

    /// A `visualization_msgs/msg/MarkerArray`: a DELETEALL, then per box its shape and a label.
    pub fn markers(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        header: Header<'_>,
        boxes: &[Box3<'_>],
        style: MarkerStyle,
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, header.stamp.ns(), |b| {
            encode_markers(b, header, boxes, style)
        })
    }

    /// A `foxglove_msgs/msg/ImageAnnotations`: per box its outline and a label.
    pub fn annotations(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        stamp: Stamp,
        boxes: &[Box2<'_>],
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, stamp.ns(), |b| {
            encode_annotations(b, stamp, boxes)
        })
    }

    /// A `prop3d_msgs/msg/GroundPlane`: `normal . p + offset = 0` in the camera frame.
    #[allow(clippy::too_many_arguments)]
    pub fn ground_plane(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        header: Header<'_>,
        normal: [f64; 3],
        offset: f64,
        sigma: f64,
        inlier_fraction: f64,
        flags: u32,
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, header.stamp.ns(), |b| {
            let mut w = CdrWriter::new(b);
            write_header(&mut w, header);
            w.f64s(&normal)
                .f64(offset)
                .f64(sigma)
                .f64(inlier_fraction)
                .u32(flags);
        })
    }

    /// A `prop3d_msgs/msg/Calibration`: the frame's calibration exactly.
    pub fn calibration(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        calib: &Calibration,
        frame_id: &str,
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, calib.stamp.ns(), |b| {
            calib.encode(b, frame_id)
        })
    }

    /// A `prop3d_msgs/msg/FrameLatency`: a frame's identity and its stage stamps (CLOCK_MONOTONIC ns).
    pub fn latency(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        header: Header<'_>,
        l: &FrameLatency<'_>,
    ) -> Result<(), WriteError> {
        self.write_with(topic, log_time_ns, header.stamp.ns(), |b| {
            let mut w = CdrWriter::new(b);
            write_header(&mut w, header);
            w.u64(l.frame_id)
                .u64(l.source_seq)
                .u64(l.sample_id)
                .u64(l.sensor_ts_ns)
                .f64(l.end_to_end_ms);
            w.seq_len(l.stamps.len());
            for s in l.stamps {
                w.string(s.0);
            }
            w.seq_len(l.stamps.len());
            for s in l.stamps {
                w.u64(s.1);
            }
            w.seq_len(l.stamps.len());
            for s in l.stamps {
                w.u64(s.2);
            }
        })
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<(), WriteError> {
        self.w.finish().map_err(|source| WriteError::Mcap {
            path: self.path.clone(),
            source,
        })?;
        Ok(())
    }
}

fn write_header(w: &mut CdrWriter<'_>, h: Header<'_>) {
    w.i32(h.stamp.sec).u32(h.stamp.nanosec).string(h.frame_id);
}

fn write_pose(w: &mut CdrWriter<'_>, position: [f64; 3], orientation: [f64; 4]) {
    w.f64s(&position).f64s(&orientation);
}

fn encode_detections(buf: &mut Vec<u8>, header: Header<'_>, boxes: &[Box3<'_>]) {
    let mut w = CdrWriter::new(buf);
    write_header(&mut w, header);
    w.seq_len(boxes.len());
    for (i, b) in boxes.iter().enumerate() {
        write_header(&mut w, header);
        // results: one hypothesis, at the box's pose, no covariance.
        w.seq_len(1).string(b.class_id).f64(b.score);
        write_pose(&mut w, b.center, b.orientation);
        w.f64s(&[0.0; 36]);
        // bbox
        write_pose(&mut w, b.center, b.orientation);
        w.f64s(&b.size);
        w.string(&i.to_string());
    }
}

#[allow(clippy::too_many_arguments)]
fn write_marker(
    w: &mut CdrWriter<'_>,
    header: Header<'_>,
    ns: &str,
    id: i32,
    kind: i32,
    action: i32,
    position: [f64; 3],
    orientation: [f64; 4],
    scale: [f64; 3],
    color: [f32; 4],
    points: &[[f64; 3]],
    text: &str,
) {
    write_header(w, header);
    w.string(ns).i32(id).i32(kind).i32(action);
    write_pose(w, position, orientation);
    w.f64s(&scale);
    for c in color {
        w.f32(c);
    }
    // lifetime 0 (forever: the next array's DELETEALL removes it), frame_locked false
    w.i32(0).u32(0).bool(false);
    w.seq_len(points.len());
    for p in points {
        w.f64s(p);
    }
    w.seq_len(0); // colors
    w.string(""); // texture_resource
    write_header(w, Header::default()); // texture: CompressedImage
    w.string("").seq_len(0);
    w.seq_len(0); // uv_coordinates
    w.string(text);
    w.string(""); // mesh_resource
    w.string("").seq_len(0); // mesh_file
    w.bool(false);
}

fn encode_markers(buf: &mut Vec<u8>, header: Header<'_>, boxes: &[Box3<'_>], style: MarkerStyle) {
    const IDENTITY: [f64; 4] = [0.0, 0.0, 0.0, 1.0];
    let mut w = CdrWriter::new(buf);
    w.seq_len(1 + 2 * boxes.len());
    write_marker(
        &mut w,
        header,
        "",
        0,
        0,
        marker::DELETEALL,
        [0.0; 3],
        IDENTITY,
        [0.0; 3],
        [0.0; 4],
        &[],
        "",
    );
    for (i, b) in boxes.iter().enumerate() {
        let color = class_color(b.class_id);
        match style {
            MarkerStyle::Edges => {
                let c = b.corners();
                let points: Vec<[f64; 3]> = EDGES.iter().flat_map(|&(p, q)| [c[p], c[q]]).collect();
                write_marker(
                    &mut w,
                    header,
                    "boxes",
                    i as i32,
                    marker::LINE_LIST,
                    marker::ADD,
                    [0.0; 3],
                    IDENTITY,
                    [0.05, 0.0, 0.0],
                    color,
                    &points,
                    "",
                );
            }
            MarkerStyle::Cube => write_marker(
                &mut w,
                header,
                "boxes",
                i as i32,
                marker::CUBE,
                marker::ADD,
                b.center,
                b.orientation,
                b.size,
                [color[0], color[1], color[2], 0.4],
                &[],
                "",
            ),
        }
        // The label sits at the box's centre: the writer does not know which way is up in the
        // header's frame (-y in a camera frame, +z in a vehicle frame).
        let top = b.center;
        write_marker(
            &mut w,
            header,
            "labels",
            i as i32,
            marker::TEXT_VIEW_FACING,
            marker::ADD,
            top,
            IDENTITY,
            [0.0, 0.0, 0.5],
            [1.0, 1.0, 1.0, 1.0],
            &[],
            &format!("{} {:.2}", b.class_id, b.score),
        );
    }
}

fn encode_annotations(buf: &mut Vec<u8>, stamp: Stamp, boxes: &[Box2<'_>]) {
    const LINE_LOOP: u8 = 2;
    let mut w = CdrWriter::new(buf);
    w.seq_len(0); // circles
    w.seq_len(boxes.len());
    for b in boxes {
        let c = class_color(b.class_id);
        w.i32(stamp.sec).u32(stamp.nanosec).u8(LINE_LOOP);
        w.seq_len(4);
        for (x, y) in [
            (b.left, b.top),
            (b.right, b.top),
            (b.right, b.bottom),
            (b.left, b.bottom),
        ] {
            w.f64(x).f64(y);
        }
        w.f64s(&c.map(f64::from)); // outline_color
        w.seq_len(0); // outline_colors
        w.f64s(&[0.0; 4]); // fill_color: none
        w.f64(2.0); // thickness
    }
    w.seq_len(boxes.len());
    for b in boxes {
        let c = class_color(b.class_id);
        w.i32(stamp.sec).u32(stamp.nanosec);
        w.f64(b.left).f64((b.top - 4.0).max(0.0));
        w.string(&format!("{} {:.2}", b.class_id, b.score));
        w.f64(14.0);
        w.f64s(&[1.0; 4]);
        w.f64s(&[f64::from(c[0]), f64::from(c[1]), f64::from(c[2]), 0.6]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_boxes_have_their_bottom_at_y_and_their_length_along_x() {
        let b = Box3::from_kitti("Car", 0.9, 1.5, 1.6, 4.0, 1.0, 1.7, 20.0, 0.0);
        let c = b.corners();
        let ys: Vec<f64> = c.iter().map(|p| p[1]).collect();
        let max_y = ys.iter().cloned().fold(f64::MIN, f64::max);
        assert!(
            (max_y - 1.7).abs() < 1e-12,
            "bottom at y = 1.7 (y points down)"
        );
        let xs: Vec<f64> = c.iter().map(|p| p[0]).collect();
        let span = xs.iter().cloned().fold(f64::MIN, f64::max)
            - xs.iter().cloned().fold(f64::MAX, f64::min);
        assert!((span - 4.0).abs() < 1e-12);
        // Rotated by 90 degrees the length runs along z.
        let r = Box3::from_kitti(
            "Car",
            0.9,
            1.5,
            1.6,
            4.0,
            1.0,
            1.7,
            20.0,
            std::f64::consts::FRAC_PI_2,
        );
        let zs: Vec<f64> = r.corners().iter().map(|p| p[2]).collect();
        let span = zs.iter().cloned().fold(f64::MIN, f64::max)
            - zs.iter().cloned().fold(f64::MAX, f64::min);
        assert!((span - 4.0).abs() < 1e-9);
    }
}
