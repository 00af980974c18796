//! The ROS 2 messages this crate reads (borrowing views, checked before use) and writes (CDR encoders
//! into a caller's reused buffer). Field layouts: `schema.rs`.

use crate::cdr::{CdrError, CdrReader, CdrWriter};

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

impl Stamp {
    /// Nanoseconds since the epoch of the stamp's clock (a negative stamp reads as 0).
    pub fn ns(self) -> u64 {
        (self.sec.max(0) as u64) * 1_000_000_000 + u64::from(self.nanosec)
    }

    pub fn from_ns(ns: u64) -> Self {
        Self {
            sec: (ns / 1_000_000_000).min(i32::MAX as u64) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let sec = r.i32("header.stamp.sec")?;
        let nanosec = r.u32("header.stamp.nanosec")?;
        Ok(Self { sec, nanosec })
    }

    fn write(self, w: &mut CdrWriter<'_>) {
        w.i32(self.sec).u32(self.nanosec);
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Header<'a> {
    pub stamp: Stamp,
    pub frame_id: &'a str,
}

impl<'a> Header<'a> {
    fn read(r: &mut CdrReader<'a>) -> Result<Self, CdrError> {
        let stamp = Stamp::read(r)?;
        let frame_id = r.string("header.frame_id")?;
        Ok(Self { stamp, frame_id })
    }

    fn write(&self, w: &mut CdrWriter<'_>) {
        self.stamp.write(w);
        w.string(self.frame_id);
    }
}

/// Pixel encodings of `sensor_msgs/msg/Image` this crate converts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Mono8,
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
}

impl Encoding {
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "mono8" | "8UC1" => Self::Mono8,
            "rgb8" => Self::Rgb8,
            "bgr8" => Self::Bgr8,
            "rgba8" => Self::Rgba8,
            "bgra8" => Self::Bgra8,
            _ => return None,
        })
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Mono8 => "mono8",
            Self::Rgb8 => "rgb8",
            Self::Bgr8 => "bgr8",
            Self::Rgba8 => "rgba8",
            Self::Bgra8 => "bgra8",
        }
    }

    /// Bytes per pixel in the message.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Mono8 => 1,
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Rgba8 | Self::Bgra8 => 4,
        }
    }

    /// Channels of the converted image: 1 (grey) or 3 (RGB).
    pub fn out_channels(self) -> usize {
        if self == Self::Mono8 { 1 } else { 3 }
    }
}

/// Why an image, cloud or camera info was refused (after it decoded as CDR).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ContentError {
    #[error("CDR: {0}")]
    Cdr(#[from] CdrError),
    #[error("image encoding {0:?}: expected mono8, rgb8, bgr8, rgba8 or bgra8")]
    Encoding(String),
    #[error("image {width}x{height}: larger than the limit {max_width}x{max_height}")]
    TooLarge {
        width: u32,
        height: u32,
        max_width: u32,
        max_height: u32,
    },
    #[error("image {width}x{height}: empty")]
    Empty { width: u32, height: u32 },
    #[error("image {width}x{height} {encoding}: step {step} is shorter than a row ({row} bytes)")]
    Step {
        width: u32,
        height: u32,
        encoding: &'static str,
        step: u32,
        row: usize,
    },
    #[error("image {width}x{height}, step {step}: {len} data bytes, expected {need}")]
    DataLength {
        width: u32,
        height: u32,
        step: u32,
        len: usize,
        need: usize,
    },
    #[error("point cloud: {0}")]
    Cloud(String),
    #[error("point cloud of {points} points: more than the limit {max}")]
    TooManyPoints { points: usize, max: usize },
    #[error("camera info: {0}")]
    CameraInfo(String),
}

/// Size limits checked before anything is allocated or copied for a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    pub max_width: u32,
    pub max_height: u32,
    pub max_points: usize,
}

impl Default for Limits {
    fn default() -> Self {
        // The depth stage's default frame limit, and four times a 64-beam sweep.
        Self {
            max_width: 2048,
            max_height: 1024,
            max_points: 500_000,
        }
    }
}

/// A decoded `sensor_msgs/msg/Image`, its pixels borrowed from the message.
#[derive(Debug, Clone, Copy)]
pub struct Image<'a> {
    pub header: Header<'a>,
    pub width: u32,
    pub height: u32,
    pub encoding: Encoding,
    pub step: u32,
    pub data: &'a [u8],
}

impl<'a> Image<'a> {
    /// Decodes and checks an image: a known encoding, within `limits`, step and data length consistent.
    pub fn decode(message: &'a [u8], limits: &Limits) -> Result<Self, ContentError> {
        let mut r = CdrReader::new(message)?;
        let header = Header::read(&mut r)?;
        let height = r.u32("height")?;
        let width = r.u32("width")?;
        let encoding_name = r.string("encoding")?;
        let _is_bigendian = r.u8("is_bigendian")?; // no 8-bit encoding depends on it
        let step = r.u32("step")?;
        let encoding = Encoding::parse(encoding_name)
            .ok_or_else(|| ContentError::Encoding(encoding_name.to_string()))?;
        if width == 0 || height == 0 {
            return Err(ContentError::Empty { width, height });
        }
        if width > limits.max_width || height > limits.max_height {
            return Err(ContentError::TooLarge {
                width,
                height,
                max_width: limits.max_width,
                max_height: limits.max_height,
            });
        }
        let row = width as usize * encoding.bytes_per_pixel();
        if (step as usize) < row {
            return Err(ContentError::Step {
                width,
                height,
                encoding: encoding.as_str(),
                step,
                row,
            });
        }
        let data = r.bytes("data")?;
        let need = step as usize * height as usize;
        if data.len() < need {
            return Err(ContentError::DataLength {
                width,
                height,
                step,
                len: data.len(),
                need,
            });
        }
        Ok(Self {
            header,
            width,
            height,
            encoding,
            step,
            data,
        })
    }

    /// Channels of the converted image (1 grey, 3 RGB).
    pub fn out_channels(&self) -> usize {
        self.encoding.out_channels()
    }

    /// Bytes of the converted image.
    pub fn out_len(&self) -> usize {
        self.width as usize * self.height as usize * self.out_channels()
    }

    /// Writes the image packed row-major into `dst` (`out_len` bytes): grey stays grey, colour becomes
    /// RGB (BGR swapped, alpha dropped), row padding (`step`) removed.
    pub fn convert_into(&self, dst: &mut [u8]) {
        let (w, c) = (self.width as usize, self.out_channels());
        let bpp = self.encoding.bytes_per_pixel();
        for (y, out) in dst
            .chunks_exact_mut(w * c)
            .take(self.height as usize)
            .enumerate()
        {
            let src = &self.data[y * self.step as usize..][..w * bpp];
            match self.encoding {
                Encoding::Mono8 | Encoding::Rgb8 => out.copy_from_slice(src),
                Encoding::Bgr8 => {
                    for (o, s) in out.chunks_exact_mut(3).zip(src.chunks_exact(3)) {
                        o.copy_from_slice(&[s[2], s[1], s[0]]);
                    }
                }
                Encoding::Rgba8 => {
                    for (o, s) in out.chunks_exact_mut(3).zip(src.chunks_exact(4)) {
                        o.copy_from_slice(&s[..3]);
                    }
                }
                Encoding::Bgra8 => {
                    for (o, s) in out.chunks_exact_mut(3).zip(src.chunks_exact(4)) {
                        o.copy_from_slice(&[s[2], s[1], s[0]]);
                    }
                }
            }
        }
    }
}

/// A decoded `sensor_msgs/msg/CameraInfo` (what the pipeline needs of it).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    pub stamp: Stamp,
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    /// Rectification rotation (3x3, row-major).
    pub r: [f64; 9],
    /// Projection of the rectified image (3x4, row-major): `fx 0 cx Tx; 0 fy cy Ty; 0 0 1 0`.
    pub p: [f64; 12],
}

impl CameraInfo {
    pub fn decode(message: &[u8]) -> Result<Self, ContentError> {
        let mut r = CdrReader::new(message)?;
        let header = Header::read(&mut r)?;
        let height = r.u32("height")?;
        let width = r.u32("width")?;
        let _model = r.string("distortion_model")?;
        r.skip_f64_seq("d")?;
        let _k = r.f64s::<9>("k")?;
        let rot = r.f64s::<9>("r")?;
        let p = r.f64s::<12>("p")?;
        let _bx = r.u32("binning_x")?;
        let _by = r.u32("binning_y")?;
        for f in ["roi.x_offset", "roi.y_offset", "roi.height", "roi.width"] {
            r.u32(f)?;
        }
        r.bool("roi.do_rectify")?;
        let info = Self {
            stamp: header.stamp,
            frame_id: header.frame_id.to_string(),
            width,
            height,
            r: rot,
            p,
        };
        info.check()?;
        Ok(info)
    }

    fn check(&self) -> Result<(), ContentError> {
        if !self.p.iter().chain(&self.r).all(|v| v.is_finite()) {
            return Err(ContentError::CameraInfo(
                "P or R has a non-finite entry".into(),
            ));
        }
        if !(self.fx() > 0.0 && self.p[5] > 0.0) {
            return Err(ContentError::CameraInfo(format!(
                "P has no focal length (fx {}, fy {}): the camera is not calibrated",
                self.p[0], self.p[5]
            )));
        }
        if self.r.iter().all(|&v| v == 0.0) {
            return Err(ContentError::CameraInfo("R is all zeros".into()));
        }
        Ok(())
    }

    pub fn fx(&self) -> f64 {
        self.p[0]
    }

    pub fn fy(&self) -> f64 {
        self.p[5]
    }

    pub fn cx(&self) -> f64 {
        self.p[2]
    }

    pub fn cy(&self) -> f64 {
        self.p[6]
    }

    /// `Tx` of P (`-fx * baseline` for a right camera in the ROS convention, 0 for the left).
    pub fn tx(&self) -> f64 {
        self.p[3]
    }

    /// Encodes rectified camera info (no distortion: `plumb_bob` with zero coefficients, K = P's left 3x3).
    pub fn encode(&self, buf: &mut Vec<u8>) {
        let mut w = CdrWriter::new(buf);
        Header {
            stamp: self.stamp,
            frame_id: &self.frame_id,
        }
        .write(&mut w);
        w.u32(self.height).u32(self.width).string("plumb_bob");
        w.seq_len(5).f64s(&[0.0; 5]);
        let p = &self.p;
        w.f64s(&[p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]]);
        w.f64s(&self.r).f64s(&self.p);
        w.u32(0).u32(0);
        w.u32(0).u32(0).u32(0).u32(0).bool(false);
    }
}

/// Stereo calibration from the two rectified camera infos.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoCalib {
    /// Left projection (3x4), the pipeline's P2.
    pub p_left: [f64; 12],
    /// Right projection (3x4), the pipeline's P3.
    pub p_right: [f64; 12],
    /// Left rectification rotation (3x3), the pipeline's R0_rect.
    pub r_left: [f64; 9],
}

impl StereoCalib {
    /// From the left and right camera infos; `None` for the right gives a monocular calibration (the
    /// right projection is the left one: baseline 0).
    pub fn new(left: &CameraInfo, right: Option<&CameraInfo>) -> Result<Self, ContentError> {
        let p_right = right.map_or(left.p, |r| r.p);
        let c = Self {
            p_left: left.p,
            p_right,
            r_left: left.r,
        };
        if right.is_some() && c.baseline().partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return Err(ContentError::CameraInfo(format!(
                "baseline {} m from the right P's Tx ({}) and the left's ({}): expected > 0 \
                 (the right camera's Tx is -fx * baseline)",
                c.baseline(),
                p_right[3],
                left.p[3]
            )));
        }
        Ok(c)
    }

    pub fn fx(&self) -> f64 {
        self.p_left[0]
    }

    pub fn fy(&self) -> f64 {
        self.p_left[5]
    }

    /// Principal point (cx, cy) of the left rectified image.
    pub fn principal_point(&self) -> (f64, f64) {
        (self.p_left[2], self.p_left[6])
    }

    /// Baseline in metres: `(Tx_left - Tx_right) / fx`.
    pub fn baseline(&self) -> f64 {
        (self.p_left[3] - self.p_right[3]) / self.fx()
    }
}

/// `prop3d_msgs/msg/Calibration`: a frame's calibration as prop3d's wire carries it (KITTI's P2, P3,
/// R0_rect and Tr_velo_to_cam), written beside the standard camera infos and transforms so that a
/// replay of a prop3d recording gets every bit back. (A `TransformStamped` carries a quaternion, which
/// cannot hold KITTI's not quite orthonormal Tr_velo_to_cam exactly.)
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub stamp: Stamp,
    pub p_left: [f64; 12],
    pub p_right: [f64; 12],
    pub r_rect: [f64; 9],
    pub lidar_to_camera: [f64; 12],
}

impl Calibration {
    pub fn decode(message: &[u8]) -> Result<Self, ContentError> {
        let mut r = CdrReader::new(message)?;
        let header = Header::read(&mut r)?;
        let c = Self {
            stamp: header.stamp,
            p_left: r.f64s::<12>("p_left")?,
            p_right: r.f64s::<12>("p_right")?,
            r_rect: r.f64s::<9>("r_rect")?,
            lidar_to_camera: r.f64s::<12>("lidar_to_camera")?,
        };
        let all = c
            .p_left
            .iter()
            .chain(&c.p_right)
            .chain(&c.r_rect)
            .chain(&c.lidar_to_camera);
        if !all.clone().all(|v| v.is_finite())
            || c.p_left[0].partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
        {
            return Err(ContentError::CameraInfo(
                "prop3d calibration: a non-finite entry or no focal length".into(),
            ));
        }
        Ok(c)
    }

    pub fn encode(&self, buf: &mut Vec<u8>, frame_id: &str) {
        let mut w = CdrWriter::new(buf);
        Header {
            stamp: self.stamp,
            frame_id,
        }
        .write(&mut w);
        w.f64s(&self.p_left)
            .f64s(&self.p_right)
            .f64s(&self.r_rect)
            .f64s(&self.lidar_to_camera);
    }
}

/// Datatype codes of `sensor_msgs/msg/PointField`.
pub mod datatype {
    pub const UINT8: u8 = 2;
    pub const UINT16: u8 = 4;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FieldAt {
    offset: usize,
    datatype: u8,
}

impl FieldAt {
    fn size(self) -> usize {
        match self.datatype {
            datatype::UINT8 => 1,
            datatype::UINT16 => 2,
            datatype::FLOAT64 => 8,
            _ => 4,
        }
    }
}

/// A decoded `sensor_msgs/msg/PointCloud2` with float x, y, z and an optional intensity.
#[derive(Debug, Clone, Copy)]
pub struct PointCloud<'a> {
    pub header: Header<'a>,
    pub width: u32,
    pub height: u32,
    pub point_step: u32,
    pub row_step: u32,
    big_endian: bool,
    xyz: [FieldAt; 3],
    intensity: Option<FieldAt>,
    data: &'a [u8],
}

impl<'a> PointCloud<'a> {
    /// Decodes and checks a cloud: `x`, `y`, `z` float32 (or float64) in any order among any other fields,
    /// an optional `intensity` (or `reflectance`, `i`; float32, uint8 or uint16), each inside
    /// `point_step`, rows inside `row_step`, and the data long enough.
    pub fn decode(message: &'a [u8], limits: &Limits) -> Result<Self, ContentError> {
        let mut r = CdrReader::new(message)?;
        let header = Header::read(&mut r)?;
        let height = r.u32("height")?;
        let width = r.u32("width")?;
        // A PointField is at least 4 (name) + 4 + 1 + 4 bytes.
        let n_fields = r.seq_len("fields", 13)?;
        let mut xyz: [Option<FieldAt>; 3] = [None; 3];
        let mut intensity = None;
        for _ in 0..n_fields {
            let name = r.string("fields.name")?;
            let offset = r.u32("fields.offset")? as usize;
            let dt = r.u8("fields.datatype")?;
            let count = r.u32("fields.count")?;
            let f = FieldAt {
                offset,
                datatype: dt,
            };
            let slot = match name {
                "x" => &mut xyz[0],
                "y" => &mut xyz[1],
                "z" => &mut xyz[2],
                "intensity" | "reflectance" | "i" if intensity.is_none() => &mut intensity,
                _ => continue,
            };
            let ok = match name {
                "x" | "y" | "z" => matches!(dt, datatype::FLOAT32 | datatype::FLOAT64),
                _ => matches!(dt, datatype::FLOAT32 | datatype::UINT8 | datatype::UINT16),
            };
            if !ok || count != 1 {
                return Err(ContentError::Cloud(format!(
                    "field {name}: datatype {dt}, count {count}; expected one float32 or float64 \
                     (intensity: float32, uint8 or uint16)"
                )));
            }
            *slot = Some(f);
        }
        let big_endian = r.bool("is_bigendian")?;
        let point_step = r.u32("point_step")?;
        let row_step = r.u32("row_step")?;
        let data = r.bytes("data")?;
        let _dense = r.bool("is_dense")?;
        let [Some(x), Some(y), Some(z)] = xyz else {
            return Err(ContentError::Cloud("no x, y and z fields".into()));
        };
        let xyz = [x, y, z];
        let bad = |s: String| Err(ContentError::Cloud(s));
        for f in xyz.iter().chain(intensity.iter()) {
            if f.offset + f.size() > point_step as usize {
                return bad(format!(
                    "a field at offset {} ({} bytes) ends past point_step {point_step}",
                    f.offset,
                    f.size()
                ));
            }
        }
        let points = width as usize * height as usize;
        if points > limits.max_points {
            return Err(ContentError::TooManyPoints {
                points,
                max: limits.max_points,
            });
        }
        if (row_step as usize) < width as usize * point_step as usize {
            return bad(format!(
                "row_step {row_step} is shorter than width {width} x point_step {point_step}"
            ));
        }
        // The last row needs only its points, not the whole row_step.
        let need = match height {
            0 => 0,
            h => (h as usize - 1) * row_step as usize + width as usize * point_step as usize,
        };
        if data.len() < need {
            return bad(format!(
                "{} data bytes, expected {need} ({width}x{height}, row_step {row_step})",
                data.len()
            ));
        }
        Ok(Self {
            header,
            width,
            height,
            point_step,
            row_step,
            big_endian,
            xyz,
            intensity,
            data,
        })
    }

    /// Points in the message (finite or not).
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn read(&self, rec: &[u8], f: FieldAt) -> f32 {
        let b = &rec[f.offset..f.offset + f.size()];
        let mut a4 = [0u8; 4];
        let mut a8 = [0u8; 8];
        match f.datatype {
            datatype::UINT8 => f32::from(b[0]) / 255.0,
            datatype::UINT16 => {
                let v = if self.big_endian {
                    u16::from_be_bytes([b[0], b[1]])
                } else {
                    u16::from_le_bytes([b[0], b[1]])
                };
                f32::from(v) / 65535.0
            }
            datatype::FLOAT64 => {
                a8.copy_from_slice(b);
                (if self.big_endian {
                    f64::from_be_bytes(a8)
                } else {
                    f64::from_le_bytes(a8)
                }) as f32
            }
            _ => {
                a4.copy_from_slice(b);
                if self.big_endian {
                    f32::from_be_bytes(a4)
                } else {
                    f32::from_le_bytes(a4)
                }
            }
        }
    }

    /// Every point as `[x, y, z, intensity]` (intensity 0 when the cloud has none), finite or not.
    pub fn points(&self) -> impl Iterator<Item = [f32; 4]> + '_ {
        let (w, ps, rs) = (
            self.width as usize,
            self.point_step as usize,
            self.row_step as usize,
        );
        (0..self.height as usize).flat_map(move |row| {
            (0..w).map(move |col| {
                let rec = &self.data[row * rs + col * ps..][..ps];
                [
                    self.read(rec, self.xyz[0]),
                    self.read(rec, self.xyz[1]),
                    self.read(rec, self.xyz[2]),
                    self.intensity.map_or(0.0, |f| self.read(rec, f)),
                ]
            })
        })
    }

    /// The points whose x, y and z are finite (what the pipeline takes).
    pub fn finite_points(&self) -> impl Iterator<Item = [f32; 4]> + '_ {
        self.points()
            .filter(|p| p[0].is_finite() && p[1].is_finite() && p[2].is_finite())
    }
}

/// Encodes a `sensor_msgs/msg/PointCloud2` of `[x, y, z, intensity]` float32 points (one row, dense).
pub fn encode_point_cloud(buf: &mut Vec<u8>, header: Header<'_>, points: &[[f32; 4]]) {
    let mut w = CdrWriter::new(buf);
    header.write(&mut w);
    w.u32(1).u32(points.len() as u32);
    w.seq_len(4);
    for (i, name) in ["x", "y", "z", "intensity"].iter().enumerate() {
        w.string(name)
            .u32(4 * i as u32)
            .u8(datatype::FLOAT32)
            .u32(1);
    }
    w.bool(false).u32(16).u32(16 * points.len() as u32);
    w.bytes_with(points.len() * 16, |dst| {
        for (d, p) in dst.chunks_exact_mut(16).zip(points) {
            for (k, v) in p.iter().enumerate() {
                d[4 * k..4 * k + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
    });
    w.bool(true);
}

/// Encodes a `sensor_msgs/msg/Image` of packed rows (`step = width * bytes per pixel`).
pub fn encode_image(
    buf: &mut Vec<u8>,
    header: Header<'_>,
    width: u32,
    height: u32,
    encoding: Encoding,
    pixels: &[u8],
) {
    let mut w = CdrWriter::new(buf);
    header.write(&mut w);
    w.u32(height).u32(width).string(encoding.as_str()).u8(0);
    w.u32(width * encoding.bytes_per_pixel() as u32);
    w.bytes(pixels);
}

/// A rigid transform: a point `p` in the child frame is `R(q) p + t` in the parent frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Transform {
    pub stamp: Stamp,
    /// The parent frame (the header's `frame_id`).
    pub frame_id: String,
    pub child_frame_id: String,
    pub translation: [f64; 3],
    /// Quaternion `x, y, z, w`.
    pub rotation: [f64; 4],
}

impl Transform {
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let header = Header::read(r)?;
        let child = r.string("child_frame_id")?;
        let translation = r.f64s::<3>("transform.translation")?;
        let rotation = r.f64s::<4>("transform.rotation")?;
        Ok(Self {
            stamp: header.stamp,
            frame_id: header.frame_id.to_string(),
            child_frame_id: child.to_string(),
            translation,
            rotation,
        })
    }

    /// Decodes a `geometry_msgs/msg/TransformStamped`.
    pub fn decode(message: &[u8]) -> Result<Self, CdrError> {
        Self::read(&mut CdrReader::new(message)?)
    }

    /// Decodes the transforms of a `tf2_msgs/msg/TFMessage`.
    pub fn decode_tf(message: &[u8]) -> Result<Vec<Self>, CdrError> {
        let mut r = CdrReader::new(message)?;
        // A TransformStamped is at least 8 + 4 + 4 + 56 bytes.
        let n = r.seq_len("transforms", 72)?;
        (0..n).map(|_| Self::read(&mut r)).collect()
    }

    fn write(&self, w: &mut CdrWriter<'_>) {
        Header {
            stamp: self.stamp,
            frame_id: &self.frame_id,
        }
        .write(w);
        w.string(&self.child_frame_id)
            .f64s(&self.translation)
            .f64s(&self.rotation);
    }

    /// Encodes a `tf2_msgs/msg/TFMessage`.
    pub fn encode_tf(buf: &mut Vec<u8>, transforms: &[Transform]) {
        let mut w = CdrWriter::new(buf);
        w.seq_len(transforms.len());
        for t in transforms {
            t.write(&mut w);
        }
    }

    /// Encodes a `geometry_msgs/msg/TransformStamped`.
    pub fn encode(&self, buf: &mut Vec<u8>) {
        self.write(&mut CdrWriter::new(buf));
    }

    /// The 3x4 matrix `[R | t]` (row-major) that maps child-frame points into the parent frame.
    pub fn matrix(&self) -> [f64; 12] {
        let [x, y, z, w] = self.rotation;
        let n = (x * x + y * y + z * z + w * w).sqrt();
        let (x, y, z, w) = if n > 0.0 {
            (x / n, y / n, z / n, w / n)
        } else {
            (0.0, 0.0, 0.0, 1.0)
        };
        let t = self.translation;
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
            t[0],
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
            t[1],
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
            t[2],
        ]
    }

    /// The transform of a 3x4 `[R | t]` (R orthonormal), as a quaternion and translation.
    pub fn from_matrix(m: &[f64; 12], frame_id: &str, child_frame_id: &str, stamp: Stamp) -> Self {
        let (r00, r01, r02) = (m[0], m[1], m[2]);
        let (r10, r11, r12) = (m[4], m[5], m[6]);
        let (r20, r21, r22) = (m[8], m[9], m[10]);
        let trace = r00 + r11 + r22;
        let (x, y, z, w) = if trace > 0.0 {
            let s = (trace + 1.0).sqrt() * 2.0;
            ((r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s)
        } else if r00 > r11 && r00 > r22 {
            let s = (1.0 + r00 - r11 - r22).sqrt() * 2.0;
            (0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s)
        } else if r11 > r22 {
            let s = (1.0 + r11 - r00 - r22).sqrt() * 2.0;
            ((r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s)
        } else {
            let s = (1.0 + r22 - r00 - r11).sqrt() * 2.0;
            ((r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s)
        };
        Self {
            stamp,
            frame_id: frame_id.into(),
            child_frame_id: child_frame_id.into(),
            translation: [m[3], m[7], m[11]],
            rotation: [x, y, z, w],
        }
    }
}

/// Inverts a rigid 3x4 `[R | t]`: `[R^T | -R^T t]`.
pub fn invert_rigid(m: &[f64; 12]) -> [f64; 12] {
    let r = |i: usize, j: usize| m[i * 4 + j];
    let t = [m[3], m[7], m[11]];
    let mut out = [0.0; 12];
    for i in 0..3 {
        for j in 0..3 {
            out[i * 4 + j] = r(j, i);
        }
        out[i * 4 + 3] = -(0..3).map(|k| r(k, i) * t[k]).sum::<f64>();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image_msg(w: u32, h: u32, enc: &str, step: u32, data: &[u8]) -> Vec<u8> {
        let mut buf = Vec::new();
        let mut c = CdrWriter::new(&mut buf);
        c.i32(5).u32(7).string("cam");
        c.u32(h).u32(w).string(enc).u8(0).u32(step).bytes(data);
        buf
    }

    #[test]
    fn bgr_with_row_padding_becomes_packed_rgb() {
        // 2x2 bgr8, step 8 (2 bytes of padding per row).
        let data = [
            1, 2, 3, 4, 5, 6, 0, 0, //
            7, 8, 9, 10, 11, 12, 0, 0,
        ];
        let msg = image_msg(2, 2, "bgr8", 8, &data);
        let img = Image::decode(&msg, &Limits::default()).expect("image");
        assert_eq!(img.header.stamp.ns(), 5_000_000_007);
        assert_eq!(img.header.frame_id, "cam");
        let mut out = vec![0u8; img.out_len()];
        img.convert_into(&mut out);
        assert_eq!(out, [3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10]);
    }

    #[test]
    fn bad_images_are_named_errors_before_any_copy() {
        let lim = Limits::default();
        let e = Image::decode(&image_msg(4, 2, "yuv422", 8, &[0; 16]), &lim).expect_err("enc");
        assert_eq!(e, ContentError::Encoding("yuv422".into()));
        let e = Image::decode(&image_msg(4, 2, "mono8", 3, &[0; 16]), &lim).expect_err("step");
        assert!(
            matches!(
                e,
                ContentError::Step {
                    step: 3,
                    row: 4,
                    ..
                }
            ),
            "{e}"
        );
        let e = Image::decode(&image_msg(4, 2, "mono8", 4, &[0; 7]), &lim).expect_err("short");
        assert!(
            matches!(
                e,
                ContentError::DataLength {
                    len: 7,
                    need: 8,
                    ..
                }
            ),
            "{e}"
        );
        // Huge dimensions with no data behind them: refused by the limit, nothing allocated.
        let e = Image::decode(&image_msg(100_000, 100_000, "rgb8", 300_000, &[]), &lim)
            .expect_err("huge");
        assert!(matches!(e, ContentError::TooLarge { .. }), "{e}");
        let mut msg = image_msg(4, 2, "mono8", 4, &[0; 8]);
        msg.truncate(msg.len() - 3);
        let e = Image::decode(&msg, &lim).expect_err("truncated");
        assert!(
            matches!(e, ContentError::Cdr(CdrError::Truncated { .. })),
            "{e}"
        );
    }

    fn cloud_msg(fields: &[(&str, u32, u8)], step: u32, points: &[Vec<u8>]) -> Vec<u8> {
        let mut buf = Vec::new();
        let mut c = CdrWriter::new(&mut buf);
        c.i32(1).u32(0).string("lidar");
        c.u32(1).u32(points.len() as u32);
        c.seq_len(fields.len());
        for (n, off, dt) in fields {
            c.string(n).u32(*off).u8(*dt).u32(1);
        }
        c.bool(false).u32(step).u32(step * points.len() as u32);
        let data: Vec<u8> = points.concat();
        c.bytes(&data).bool(false);
        buf
    }

    #[test]
    fn clouds_in_any_field_order_with_extra_fields_and_nan() {
        // Fields: ring (u16) at 0, intensity at 4, z at 8, y at 12, x at 16, t at 20; point_step 32.
        let f = datatype::FLOAT32;
        let fields = [
            ("ring", 0, datatype::UINT16),
            ("intensity", 4, f),
            ("z", 8, f),
            ("y", 12, f),
            ("x", 16, f),
            ("t", 20, f),
        ];
        let pt = |x: f32, y: f32, z: f32, i: f32| {
            let mut v = vec![0u8; 32];
            for (o, val) in [(4, i), (8, z), (12, y), (16, x)] {
                v[o..o + 4].copy_from_slice(&val.to_le_bytes());
            }
            v
        };
        let msg = cloud_msg(
            &fields,
            32,
            &[
                pt(1.0, 2.0, 3.0, 0.5),
                pt(f32::NAN, 0.0, 0.0, 0.0),
                pt(4.0, 5.0, 6.0, 0.25),
            ],
        );
        let c = PointCloud::decode(&msg, &Limits::default()).expect("cloud");
        assert_eq!(c.len(), 3);
        let pts: Vec<[f32; 4]> = c.finite_points().collect();
        assert_eq!(pts, vec![[1.0, 2.0, 3.0, 0.5], [4.0, 5.0, 6.0, 0.25]]);
        // A field past point_step, a missing z, and too many points are named.
        let e = PointCloud::decode(&cloud_msg(&fields, 16, &[vec![0; 16]]), &Limits::default())
            .expect_err("step");
        assert!(e.to_string().contains("point_step"), "{e}");
        let e = PointCloud::decode(
            &cloud_msg(&fields[3..], 32, &[vec![0; 32]]),
            &Limits::default(),
        )
        .expect_err("no z");
        assert!(e.to_string().contains("x, y and z"), "{e}");
        let lim = Limits {
            max_points: 2,
            ..Limits::default()
        };
        assert!(matches!(
            PointCloud::decode(&msg, &lim),
            Err(ContentError::TooManyPoints { points: 3, max: 2 })
        ));
    }

    #[test]
    fn encoded_clouds_decode_to_the_same_points() {
        let pts = [[1.0, -2.0, 3.5, 0.1], [0.0, 0.0, 1.0, 1.0]];
        let mut buf = Vec::new();
        encode_point_cloud(
            &mut buf,
            Header {
                stamp: Stamp::from_ns(42),
                frame_id: "velodyne",
            },
            &pts,
        );
        let c = PointCloud::decode(&buf, &Limits::default()).expect("cloud");
        assert_eq!(c.header.stamp.ns(), 42);
        assert_eq!(c.points().collect::<Vec<_>>(), pts.to_vec());
    }

    #[test]
    fn camera_info_round_trip_gives_focal_principal_point_and_baseline() {
        let left = CameraInfo {
            stamp: Stamp::from_ns(1),
            frame_id: "camera_left".into(),
            width: 1242,
            height: 375,
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                721.5377,
                0.0,
                609.5593,
                44.85728,
                0.0,
                721.5377,
                172.854,
                0.2163791,
                0.0,
                0.0,
                1.0,
                0.002745884,
            ],
        };
        let mut right = left.clone();
        right.p[3] = -339.5242;
        let mut buf = Vec::new();
        left.encode(&mut buf);
        let l = CameraInfo::decode(&buf).expect("left");
        assert_eq!(l, left);
        right.encode(&mut buf);
        let r = CameraInfo::decode(&buf).expect("right");
        let s = StereoCalib::new(&l, Some(&r)).expect("stereo");
        assert_eq!(s.fx(), 721.5377);
        assert_eq!(s.principal_point(), (609.5593, 172.854));
        assert!((s.baseline() - (44.85728 + 339.5242) / 721.5377).abs() < 1e-12);
        // A right camera whose Tx has the wrong sign is refused.
        let mut swapped = left.clone();
        swapped.p[3] = 500.0;
        assert!(StereoCalib::new(&l, Some(&swapped)).is_err());
        let mut uncal = left.clone();
        uncal.p = [0.0; 12];
        uncal.encode(&mut buf);
        assert!(CameraInfo::decode(&buf).is_err());
    }

    #[test]
    fn transforms_round_trip_through_quaternions() {
        // KITTI's Tr_velo_to_cam of the 2011_09_26 drives.
        let m = [
            7.533745e-03,
            -9.999714e-01,
            -6.166020e-04,
            -4.069766e-03,
            1.480249e-02,
            7.280733e-04,
            -9.998902e-01,
            -7.631618e-02,
            9.998621e-01,
            7.523790e-03,
            1.480755e-02,
            -2.717806e-01,
        ];
        let t = Transform::from_matrix(&m, "camera_left", "velodyne", Stamp::default());
        let back = t.matrix();
        for (a, b) in m.iter().zip(back) {
            assert!((a - b).abs() < 2e-4, "{a} vs {b}");
        }
        let mut buf = Vec::new();
        Transform::encode_tf(&mut buf, std::slice::from_ref(&t));
        assert_eq!(Transform::decode_tf(&buf).expect("tf"), vec![t.clone()]);
        let inv = invert_rigid(&back);
        // inv * (m * p) = p for p = (1, 2, 3).
        let apply = |m: &[f64; 12], p: [f64; 3]| {
            [0, 1, 2]
                .map(|i| m[i * 4] * p[0] + m[i * 4 + 1] * p[1] + m[i * 4 + 2] * p[2] + m[i * 4 + 3])
        };
        let p = apply(&inv, apply(&back, [1.0, 2.0, 3.0]));
        assert!((p[0] - 1.0).abs() < 1e-9 && (p[2] - 3.0).abs() < 1e-9);
    }
}
