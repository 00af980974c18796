//! The message types of `DESIGN.md`, one section each.

use crate::{
    FrameHeader, MAX_BOXES, MAX_CLOUD_POINTS, MAX_IMAGE_SIDE, MAX_LIDAR_POINTS, Message, WireError,
    check_finite, check_finite32, check_range,
};
use iceoryx2::prelude::ZeroCopySend;

// ---------------------------------------------------------------------------------------------------------
// Calibration

/// The calibration a frame was taken with (KITTI conventions, row-major, f64), carried in every sensor
/// message so that no stage needs the dataset on disk.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("prop3d.Calib.v2")]
#[repr(C)]
pub struct Calib {
    /// Left colour camera projection (3x4), rectified.
    pub p2: [f64; 12],
    /// Right colour camera projection (3x4), rectified.
    pub p3: [f64; 12],
    /// Rectifying rotation (3x3).
    pub r0_rect: [f64; 9],
    /// Velodyne to (unrectified) camera 0 (3x4).
    pub tr_velo_to_cam: [f64; 12],
}

impl Default for Calib {
    fn default() -> Self {
        let mut r0 = [0.0; 9];
        r0[0] = 1.0;
        r0[4] = 1.0;
        r0[8] = 1.0;
        Self {
            p2: [0.0; 12],
            p3: [0.0; 12],
            r0_rect: r0,
            tr_velo_to_cam: [0.0; 12],
        }
    }
}

/// P2 of the KITTI 2011_09_26 drives (object frame 000107 and the 73 stereo-2015 object frames share it).
pub const KITTI_2011_09_26_P2: [f64; 12] = [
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
];
/// P3 of the KITTI 2011_09_26 drives.
pub const KITTI_2011_09_26_P3: [f64; 12] = [
    721.5377,
    0.0,
    609.5593,
    -339.5242,
    0.0,
    721.5377,
    172.854,
    2.199936,
    0.0,
    0.0,
    1.0,
    0.002729905,
];

impl Calib {
    /// The rectified stereo pair of the KITTI 2011_09_26 drives (identity R0_rect and Velodyne
    /// transform): a real calibration for tests and examples that build frames by hand.
    pub fn kitti_2011_09_26() -> Self {
        Self {
            p2: KITTI_2011_09_26_P2,
            p3: KITTI_2011_09_26_P3,
            ..Self::default()
        }
    }

    /// Focal length in pixels (P2[0,0]).
    pub fn focal_px(&self) -> f64 {
        self.p2[0]
    }

    /// Stereo baseline in metres, from the P2/P3 translations.
    pub fn baseline_m(&self) -> f64 {
        if self.p2[0] == 0.0 {
            return 0.0;
        }
        (self.p2[3] - self.p3[3]) / self.p2[0]
    }

    fn validate(&self, message: &'static str, need_stereo: bool) -> Result<(), WireError> {
        check_finite(message, "calib.p2", &self.p2)?;
        check_finite(message, "calib.p3", &self.p3)?;
        check_finite(message, "calib.r0_rect", &self.r0_rect)?;
        check_finite(message, "calib.tr_velo_to_cam", &self.tr_velo_to_cam)?;
        if self.p2[0] <= 0.0 {
            return Err(WireError::OutOfRange {
                message,
                field: "calib.p2[0]",
                value: 0,
                expected: "focal length > 0",
            });
        }
        // Not `<= 0.0`: a NaN or infinite baseline (finite P2/P3 whose difference overflows) is refused too.
        if need_stereo && !(self.baseline_m() > 0.0 && self.baseline_m().is_finite()) {
            return Err(WireError::OutOfRange {
                message,
                field: "calib.p3",
                value: 0,
                expected: "a positive, finite stereo baseline from P2/P3",
            });
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------------------
// StereoFrame

/// Pixel formats of [`StereoHeader::format`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    Gray8 = 1,
    Rgb8 = 3,
}

impl PixelFormat {
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Gray8),
            3 => Some(Self::Rgb8),
            _ => None,
        }
    }

    /// Bytes per pixel.
    pub fn channels(self) -> usize {
        self as usize
    }
}

/// Header of a rectified stereo pair. Payload: `[u8]`, the left image then the right image, row-major,
/// `width * height * channels` bytes each.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.StereoFrame.v2")]
#[repr(C)]
pub struct StereoHeader {
    pub frame: FrameHeader,
    pub width: u32,
    pub height: u32,
    /// A [`PixelFormat`] value.
    pub format: u32,
    /// Images in the payload: 2 (left, then right) or 1 (left only: LIDAR mode, where the image is only
    /// for the scoring stage). 0 reads as 2 (messages from before the field existed).
    pub views: u32,
    pub calib: Calib,
}

impl StereoHeader {
    /// Whether the payload holds the right image too.
    pub fn has_right(&self) -> bool {
        self.views != 1
    }

    /// Bytes of one image.
    pub fn image_bytes(&self) -> usize {
        let c = PixelFormat::from_u32(self.format).map_or(0, PixelFormat::channels);
        self.width as usize * self.height as usize * c
    }
}

/// Marker for the stereo topic.
#[derive(Debug)]
pub struct StereoFrame;

/// A validated stereo message.
#[derive(Debug, Clone, Copy)]
pub struct StereoView<'a> {
    pub header: &'a StereoHeader,
    pub left: &'a [u8],
    pub right: &'a [u8],
}

impl StereoFrame {
    /// Validates and splits a received message.
    pub fn view<'a>(h: &'a StereoHeader, payload: &'a [u8]) -> Result<StereoView<'a>, WireError> {
        Self::validate(h, payload)?;
        let (left, right) = payload.split_at(h.image_bytes().min(payload.len()));
        Ok(StereoView {
            header: h,
            left,
            right,
        })
    }
}

impl Message for StereoFrame {
    type Header = StereoHeader;
    type Elem = u8;
    const NAME: &'static str = "StereoFrame";

    fn frame(h: &StereoHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut StereoHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(h: &StereoHeader) -> Result<usize, WireError> {
        check_range(Self::NAME, "width", h.width, 1, MAX_IMAGE_SIDE, "1..=8192")?;
        check_range(
            Self::NAME,
            "height",
            h.height,
            1,
            MAX_IMAGE_SIDE,
            "1..=8192",
        )?;
        if PixelFormat::from_u32(h.format).is_none() {
            return Err(WireError::OutOfRange {
                message: Self::NAME,
                field: "format",
                value: h.format.into(),
                expected: "1 (Gray8) or 3 (Rgb8)",
            });
        }
        // A left image alone (LIDAR mode) needs no stereo baseline: a bag may have no right camera.
        h.calib.validate(Self::NAME, h.has_right())?;
        check_range(
            Self::NAME,
            "views",
            h.views,
            0,
            2,
            "1 (left) or 2 (left and right)",
        )?;
        Ok(if h.has_right() { 2 } else { 1 } * h.image_bytes())
    }
}

// ---------------------------------------------------------------------------------------------------------
// LidarScan

/// One Velodyne return, in the Velodyne frame (x forward, y left, z up; metres).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.LidarPoint.v2")]
#[repr(C)]
pub struct LidarPoint {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub reflectance: f32,
}

// SAFETY: a `#[repr(C)]` struct of integers and floats (arrays of them): every bit pattern is valid.
unsafe impl crate::Pod for LidarPoint {}

/// Header of a LIDAR sweep. Payload: `[LidarPoint]`, `n_points` long.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.LidarScan.v2")]
#[repr(C)]
pub struct LidarHeader {
    pub frame: FrameHeader,
    pub n_points: u32,
    pub _reserved: u32,
    pub calib: Calib,
}

/// Marker for the LIDAR topic.
#[derive(Debug)]
pub struct LidarScan;

impl Message for LidarScan {
    type Header = LidarHeader;
    type Elem = LidarPoint;
    const NAME: &'static str = "LidarScan";

    fn frame(h: &LidarHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut LidarHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(h: &LidarHeader) -> Result<usize, WireError> {
        check_range(
            Self::NAME,
            "n_points",
            h.n_points,
            0,
            MAX_LIDAR_POINTS,
            "<= 400000",
        )?;
        h.calib.validate(Self::NAME, false)?;
        Ok(h.n_points as usize)
    }
    fn validate_elements(_h: &LidarHeader, payload: &[LidarPoint]) -> Result<(), WireError> {
        // A NaN or infinite point would poison every accumulator downstream (voxel grids, the plane fit).
        match payload.iter().position(|p| {
            !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite() && p.reflectance.is_finite())
        }) {
            Some(index) => Err(WireError::BadElement {
                message: Self::NAME,
                index,
                reason: "non-finite point",
            }),
            None => Ok(()),
        }
    }
}

// ---------------------------------------------------------------------------------------------------------
// DepthFrame

/// Which sensor produced a depth frame ([`DepthHeader::source`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DepthSource {
    Stereo = 1,
    Lidar = 2,
    Hybrid = 3,
}

impl DepthSource {
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Stereo),
            2 => Some(Self::Lidar),
            3 => Some(Self::Hybrid),
            _ => None,
        }
    }
}

/// Header of a depth frame. Payload: `[f32]` = the disparity map (`width * height`, <= 0 means invalid),
/// then `n_stereo_points` points, then `n_lidar_points` points, each `x, y, z, intensity` in rectified
/// camera coordinates (x right, y down, z forward, metres), then the left image of the frame
/// (`image_width * image_height * channels` bytes, row-major, packed four to an element and zero-padded
/// to a whole element; absent when `image_format` is 0).
///
/// The image travels with the frame (wire v2) so that the stages after depth (ground, scoring) never
/// have to find a frame's image on another topic: at any input rate, the frame that depth chose is the
/// frame whose image they get.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.DepthFrame.v2")]
#[repr(C)]
pub struct DepthHeader {
    pub frame: FrameHeader,
    /// A [`DepthSource`] value.
    pub source: u32,
    /// Disparity map size (0 x 0 when there is none).
    pub width: u32,
    pub height: u32,
    pub n_stereo_points: u32,
    pub n_lidar_points: u32,
    /// The left image's [`PixelFormat`], or 0 when the frame carries no image.
    pub image_format: u32,
    pub image_width: u32,
    pub image_height: u32,
    pub focal_px: f64,
    pub baseline_m: f64,
    pub calib: Calib,
}

impl DepthHeader {
    /// Bytes of the left image (0 when there is none).
    pub fn image_bytes(&self) -> usize {
        let c = PixelFormat::from_u32(self.image_format).map_or(0, PixelFormat::channels);
        self.image_width as usize * self.image_height as usize * c
    }

    /// Payload elements the image occupies.
    pub fn image_elems(&self) -> usize {
        self.image_bytes().div_ceil(4)
    }
}

/// Marker for the depth topic.
#[derive(Debug)]
pub struct DepthFrame;

/// A validated depth message.
#[derive(Debug, Clone, Copy)]
pub struct DepthView<'a> {
    pub header: &'a DepthHeader,
    pub source: DepthSource,
    pub disparity: &'a [f32],
    /// Stereo points, 4 floats each.
    pub stereo_points: &'a [f32],
    /// LIDAR points, 4 floats each.
    pub lidar_points: &'a [f32],
    /// The left image (`image_width * image_height * channels` bytes), empty when absent.
    pub image: &'a [u8],
}

impl DepthFrame {
    pub fn view<'a>(h: &'a DepthHeader, payload: &'a [f32]) -> Result<DepthView<'a>, WireError> {
        Self::validate(h, payload)?;
        let n_disp = h.width as usize * h.height as usize;
        let (disparity, rest) = payload.split_at(n_disp);
        let (stereo_points, rest) = rest.split_at(4 * h.n_stereo_points as usize);
        let (lidar_points, image) = rest.split_at(4 * h.n_lidar_points as usize);
        // SAFETY: any f32 memory is valid as bytes, u8 has alignment 1, and the byte length is within the
        // validated element range.
        let image =
            unsafe { core::slice::from_raw_parts(image.as_ptr().cast::<u8>(), h.image_bytes()) };
        Ok(DepthView {
            header: h,
            source: DepthSource::from_u32(h.source).unwrap_or(DepthSource::Stereo),
            disparity,
            stereo_points,
            lidar_points,
            image,
        })
    }
}

impl DepthFrame {
    /// Appends `image` to a payload as its image section (packed four bytes to an element, the last
    /// zero-padded): for tests and tools that build a depth frame in memory. Stages write in place.
    pub fn append_image(payload: &mut Vec<f32>, image: &[u8]) {
        payload.extend(image.chunks(4).map(|c| {
            let mut b = [0u8; 4];
            b[..c.len()].copy_from_slice(c);
            f32::from_ne_bytes(b)
        }));
    }
}

impl Message for DepthFrame {
    type Header = DepthHeader;
    type Elem = f32;
    const NAME: &'static str = "DepthFrame";

    /// The stage writes its frame in place: the point counts are known only once the clouds are built,
    /// so it loans the most a frame of its size can take and says in the header how much is used.
    const LOAN_AT_MAX: bool = true;

    fn frame(h: &DepthHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut DepthHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(h: &DepthHeader) -> Result<usize, WireError> {
        let Some(source) = DepthSource::from_u32(h.source) else {
            return Err(WireError::OutOfRange {
                message: Self::NAME,
                field: "source",
                value: h.source.into(),
                expected: "1 (stereo), 2 (lidar) or 3 (hybrid)",
            });
        };
        check_range(Self::NAME, "width", h.width, 0, MAX_IMAGE_SIDE, "<= 8192")?;
        check_range(Self::NAME, "height", h.height, 0, MAX_IMAGE_SIDE, "<= 8192")?;
        if (h.width == 0) != (h.height == 0) {
            return Err(WireError::OutOfRange {
                message: Self::NAME,
                field: "width",
                value: h.width.into(),
                expected: "0 exactly when height is 0",
            });
        }
        check_range(
            Self::NAME,
            "n_stereo_points",
            h.n_stereo_points,
            0,
            MAX_CLOUD_POINTS,
            "<= 1000000",
        )?;
        check_range(
            Self::NAME,
            "n_lidar_points",
            h.n_lidar_points,
            0,
            MAX_LIDAR_POINTS,
            "<= 400000",
        )?;
        let has_stereo = h.width > 0 || h.n_stereo_points > 0;
        let has_lidar = h.n_lidar_points > 0;
        let consistent = match source {
            DepthSource::Stereo => !has_lidar,
            DepthSource::Lidar => !has_stereo,
            DepthSource::Hybrid => true,
        };
        if !consistent {
            return Err(WireError::OutOfRange {
                message: Self::NAME,
                field: "source",
                value: h.source.into(),
                expected: "stereo frames carry no lidar points and lidar frames no stereo data",
            });
        }
        check_finite(Self::NAME, "focal_px", &[h.focal_px, h.baseline_m])?;
        if h.width > 0 && (h.focal_px <= 0.0 || h.baseline_m <= 0.0) {
            return Err(WireError::OutOfRange {
                message: Self::NAME,
                field: "baseline_m",
                value: 0,
                expected: "focal_px > 0 and baseline_m > 0 with a disparity map",
            });
        }
        h.calib.validate(Self::NAME, false)?;
        if h.image_format != 0 {
            if PixelFormat::from_u32(h.image_format).is_none() {
                return Err(WireError::OutOfRange {
                    message: Self::NAME,
                    field: "image_format",
                    value: h.image_format.into(),
                    expected: "0 (no image), 1 (Gray8) or 3 (Rgb8)",
                });
            }
            check_range(
                Self::NAME,
                "image_width",
                h.image_width,
                1,
                MAX_IMAGE_SIDE,
                "1..=8192",
            )?;
            check_range(
                Self::NAME,
                "image_height",
                h.image_height,
                1,
                MAX_IMAGE_SIDE,
                "1..=8192",
            )?;
            if h.width > 0 && (h.width, h.height) != (h.image_width, h.image_height) {
                return Err(WireError::OutOfRange {
                    message: Self::NAME,
                    field: "image_width",
                    value: h.image_width.into(),
                    expected: "the disparity map's size",
                });
            }
        } else if h.image_width != 0 || h.image_height != 0 {
            return Err(WireError::OutOfRange {
                message: Self::NAME,
                field: "image_width",
                value: h.image_width.into(),
                expected: "0 without an image",
            });
        }
        Ok(h.width as usize * h.height as usize
            + 4 * (h.n_stereo_points as usize + h.n_lidar_points as usize)
            + h.image_elems())
    }
}

// ---------------------------------------------------------------------------------------------------------
// GroundPlane

/// The ground plane `normal . X + offset = 0` in rectified camera coordinates (KITTI `planes`: `a b c d`,
/// normal pointing up, about (0, -1, 0), offset about the camera height 1.65 m).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.GroundPlane.v2")]
#[repr(C)]
pub struct GroundPlane {
    pub normal: [f32; 3],
    pub offset: f32,
    /// Standard deviation of road points about the plane (m).
    pub sigma: f32,
    /// Share of candidate road points within the inlier band.
    pub inlier_fraction: f32,
    /// [`GroundPlane::VALID`] and/or [`GroundPlane::FALLBACK`].
    pub flags: u32,
    pub _reserved: u32,
}

// SAFETY: a `#[repr(C)]` struct of integers and floats (arrays of them): every bit pattern is valid.
unsafe impl crate::Pod for GroundPlane {}

impl GroundPlane {
    /// The plane passed the plausibility gate on this frame.
    pub const VALID: u32 = 1;
    /// The fit was rejected; this is the last good plane (or the default), not a fit to this frame.
    pub const FALLBACK: u32 = 2;
}

/// Header of a ground plane message: the frame header alone. Payload: `[GroundPlane]` of length 1.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.GroundPlaneHeader.v2")]
#[repr(C)]
pub struct GroundHeader {
    pub frame: FrameHeader,
}

/// Marker for the ground-plane topic.
#[derive(Debug)]
pub struct GroundPlaneMsg;

impl Message for GroundPlaneMsg {
    type Header = GroundHeader;
    type Elem = GroundPlane;
    const NAME: &'static str = "GroundPlane";

    fn frame(h: &GroundHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut GroundHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(_h: &GroundHeader) -> Result<usize, WireError> {
        Ok(1)
    }
    fn validate_elements(_h: &GroundHeader, payload: &[GroundPlane]) -> Result<(), WireError> {
        for (index, p) in payload.iter().enumerate() {
            check_finite32(Self::NAME, "normal", &p.normal)?;
            check_finite32(
                Self::NAME,
                "offset",
                &[p.offset, p.sigma, p.inlier_fraction],
            )?;
            if p.flags & !(GroundPlane::VALID | GroundPlane::FALLBACK) != 0 {
                return Err(WireError::BadElement {
                    message: Self::NAME,
                    index,
                    reason: "unknown flag bits",
                });
            }
            let norm = p.normal.iter().map(|v| v * v).sum::<f32>().sqrt();
            if p.flags != 0 && (norm - 1.0).abs() > 1e-3 {
                return Err(WireError::BadElement {
                    message: Self::NAME,
                    index,
                    reason: "normal is not a unit vector",
                });
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------------------
// ProposalSet and DetectionSet

/// Object classes on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ObjectClass {
    Car = 0,
    Pedestrian = 1,
    Cyclist = 2,
}

impl ObjectClass {
    pub const ALL: [ObjectClass; 3] = [Self::Car, Self::Pedestrian, Self::Cyclist];

    pub fn from_u32(v: u32) -> Option<Self> {
        Self::ALL.get(v as usize).copied()
    }

    /// The KITTI label name.
    pub fn kitti_name(self) -> &'static str {
        match self {
            Self::Car => "Car",
            Self::Pedestrian => "Pedestrian",
            Self::Cyclist => "Cyclist",
        }
    }
}

/// One 3D box proposal.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.Proposal.v2")]
#[repr(C)]
pub struct Proposal {
    /// An [`ObjectClass`] value.
    pub class: u32,
    /// Index of the size template within the class.
    pub template: u32,
    /// KITTI location: bottom centre in rectified camera coordinates (m).
    pub location: [f32; 3],
    /// KITTI dimensions h, w, l (m).
    pub size: [f32; 3],
    /// KITTI rotation_y (rad).
    pub yaw: f32,
    /// The 3DOP energy (lower is better).
    pub energy: f32,
    /// The projected 2D box x1, y1, x2, y2 (pixels, clipped to the image).
    pub bbox2d: [f32; 4],
}

// SAFETY: a `#[repr(C)]` struct of integers and floats (arrays of them): every bit pattern is valid.
unsafe impl crate::Pod for Proposal {}

/// Header of a proposal set. Payload: `[Proposal]`, `count` long, best first.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.ProposalSet.v2")]
#[repr(C)]
pub struct ProposalHeader {
    pub frame: FrameHeader,
    pub count: u32,
    pub _reserved: u32,
    /// The image size the 2D boxes refer to.
    pub image_width: u32,
    pub image_height: u32,
    pub calib: Calib,
}

/// Marker for the proposal topic.
#[derive(Debug)]
pub struct ProposalSet;

/// Checks element `at` = (message name, index) of a box message.
fn check_box(
    at: (&'static str, usize),
    class: u32,
    location: &[f32; 3],
    size: &[f32; 3],
    angles: &[f32],
    bbox2d: &[f32; 4],
    image: (f32, f32),
) -> Result<(), WireError> {
    let (message, index) = at;
    if ObjectClass::from_u32(class).is_none() {
        return Err(WireError::BadElement {
            message,
            index,
            reason: "unknown class",
        });
    }
    let finite = location
        .iter()
        .chain(size)
        .chain(angles)
        .chain(bbox2d)
        .all(|v| v.is_finite());
    if !finite {
        return Err(WireError::BadElement {
            message,
            index,
            reason: "non-finite value",
        });
    }
    if size.iter().any(|s| *s <= 0.0) {
        return Err(WireError::BadElement {
            message,
            index,
            reason: "non-positive box size",
        });
    }
    let [x1, y1, x2, y2] = *bbox2d;
    if x2 < x1 || y2 < y1 {
        return Err(WireError::BadElement {
            message,
            index,
            reason: "inverted 2D box (x2 < x1 or y2 < y1)",
        });
    }
    // A pixel of slack for the rounding of clipped boxes.
    let (w, h) = image;
    if x1 < -1.0 || y1 < -1.0 || x2 > w + 1.0 || y2 > h + 1.0 {
        return Err(WireError::BadElement {
            message,
            index,
            reason: "2D box outside the image",
        });
    }
    Ok(())
}

impl Message for ProposalSet {
    type Header = ProposalHeader;
    type Elem = Proposal;
    const NAME: &'static str = "ProposalSet";
    const LOAN_AT_MAX: bool = true;

    fn frame(h: &ProposalHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut ProposalHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(h: &ProposalHeader) -> Result<usize, WireError> {
        check_range(Self::NAME, "count", h.count, 0, MAX_BOXES, "<= 16384")?;
        h.calib.validate(Self::NAME, false)?;
        Ok(h.count as usize)
    }
    fn validate_elements(h: &ProposalHeader, payload: &[Proposal]) -> Result<(), WireError> {
        // The boxes are clipped to the image the header names (any image when it names none).
        let image = if h.image_width > 0 && h.image_height > 0 {
            (h.image_width as f32, h.image_height as f32)
        } else {
            (MAX_IMAGE_SIDE as f32, MAX_IMAGE_SIDE as f32)
        };
        for (i, p) in payload.iter().enumerate() {
            check_box(
                (Self::NAME, i),
                p.class,
                &p.location,
                &p.size,
                &[p.yaw, p.energy],
                &p.bbox2d,
                image,
            )?;
        }
        Ok(())
    }
}

/// One scored detection.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.Detection.v2")]
#[repr(C)]
pub struct Detection {
    /// An [`ObjectClass`] value.
    pub class: u32,
    pub score: f32,
    /// KITTI observation angle alpha (rad).
    pub alpha: f32,
    /// KITTI location: bottom centre in rectified camera coordinates (m).
    pub location: [f32; 3],
    /// KITTI dimensions h, w, l (m).
    pub size: [f32; 3],
    pub rotation_y: f32,
    /// x1, y1, x2, y2 (pixels).
    pub bbox2d: [f32; 4],
}

// SAFETY: a `#[repr(C)]` struct of integers and floats (arrays of them): every bit pattern is valid.
unsafe impl crate::Pod for Detection {}

/// Header of a detection set. Payload: `[Detection]`, `count` long.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.DetectionSet.v2")]
#[repr(C)]
pub struct DetectionHeader {
    pub frame: FrameHeader,
    pub count: u32,
    pub _reserved: u32,
}

/// Marker for the detection topic.
#[derive(Debug)]
pub struct DetectionSet;

impl Message for DetectionSet {
    type Header = DetectionHeader;
    type Elem = Detection;
    const NAME: &'static str = "DetectionSet";
    const LOAN_AT_MAX: bool = true;

    fn frame(h: &DetectionHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut DetectionHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(h: &DetectionHeader) -> Result<usize, WireError> {
        check_range(Self::NAME, "count", h.count, 0, MAX_BOXES, "<= 16384")?;
        Ok(h.count as usize)
    }
    fn validate_elements(_h: &DetectionHeader, payload: &[Detection]) -> Result<(), WireError> {
        let image = (MAX_IMAGE_SIDE as f32, MAX_IMAGE_SIDE as f32);
        for (i, d) in payload.iter().enumerate() {
            check_box(
                (Self::NAME, i),
                d.class,
                &d.location,
                &d.size,
                &[d.score, d.alpha, d.rotation_y],
                &d.bbox2d,
                image,
            )?;
            if !(0.0..=1.0).contains(&d.score) {
                return Err(WireError::BadElement {
                    message: Self::NAME,
                    index: i,
                    reason: "score outside [0, 1]",
                });
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------------------
// Ledger

/// What happened to a run of source frames, as a stage reports it on the ledger topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum LedgerKind {
    /// The source assigned these sequence numbers (published, or rejected as bad input).
    Published = 1,
    /// Dropped by policy: newest-wins, a join whose partner was skipped, the freshness bound.
    Skipped = 2,
    /// Dropped as bad input: a malformed message, a corrupt file, a frame the stage cannot process.
    Rejected = 3,
    /// The sink: every frame below `end_seq` is accounted for (delivered or dropped). Lockstep
    /// sources wait for it.
    Accounted = 4,
}

impl LedgerKind {
    pub fn from_u32(v: u32) -> Option<Self> {
        [
            Self::Published,
            Self::Skipped,
            Self::Rejected,
            Self::Accounted,
        ]
        .into_iter()
        .find(|k| *k as u32 == v)
    }
}

/// One ledger report: the source frames `first_seq..end_seq` (by [`FrameHeader::source_seq`]) had
/// `kind` at `stage`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("prop3d.LedgerEntry.v2")]
#[repr(C)]
pub struct LedgerEntry {
    pub first_seq: u64,
    pub end_seq: u64,
    /// A [`LedgerKind`] value.
    pub kind: u32,
    /// The [`crate::StageId`] that reports.
    pub stage: u32,
}

// SAFETY: a `#[repr(C)]` struct of integers and floats (arrays of them): every bit pattern is valid.
unsafe impl crate::Pod for LedgerEntry {}

/// Header of a ledger message. Payload: `count` [`LedgerEntry`]s. A source's last message carries
/// [`FrameHeader::END_OF_STREAM`].
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.LedgerHeader.v2")]
#[repr(C)]
pub struct LedgerHeader {
    pub frame: FrameHeader,
    /// The reporting [`crate::StageId`].
    pub stage: u32,
    pub count: u32,
}

/// Most entries in one ledger message.
pub const MAX_LEDGER_ENTRIES: u32 = 1024;

/// Marker for the ledger topic.
#[derive(Debug)]
pub struct LedgerMsg;

impl Message for LedgerMsg {
    type Header = LedgerHeader;
    type Elem = LedgerEntry;
    const NAME: &'static str = "Ledger";

    fn frame(h: &LedgerHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut LedgerHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(h: &LedgerHeader) -> Result<usize, WireError> {
        if crate::StageId::from_u32(h.stage).is_none() {
            return Err(WireError::OutOfRange {
                message: Self::NAME,
                field: "stage",
                value: h.stage.into(),
                expected: "a stage id 1..=6",
            });
        }
        check_range(
            Self::NAME,
            "count",
            h.count,
            0,
            MAX_LEDGER_ENTRIES,
            "<= 1024",
        )?;
        Ok(h.count as usize)
    }
    fn validate_elements(_h: &LedgerHeader, payload: &[LedgerEntry]) -> Result<(), WireError> {
        for (index, e) in payload.iter().enumerate() {
            if LedgerKind::from_u32(e.kind).is_none() {
                return Err(WireError::BadElement {
                    message: Self::NAME,
                    index,
                    reason: "unknown kind",
                });
            }
            if crate::StageId::from_u32(e.stage).is_none() {
                return Err(WireError::BadElement {
                    message: Self::NAME,
                    index,
                    reason: "unknown stage id",
                });
            }
            if e.end_seq < e.first_seq || e.end_seq - e.first_seq > 1 << 32 {
                return Err(WireError::BadElement {
                    message: Self::NAME,
                    index,
                    reason: "end_seq before first_seq, or a run over 2^32 frames",
                });
            }
        }
        Ok(())
    }
}

/// The sink's ledger counts: `published = received + skipped + lost + rejected + in_flight`, and
/// `in_flight` is 0 at the end of a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("prop3d.LedgerCounts.v2")]
#[repr(C)]
pub struct LedgerCounts {
    pub published: u64,
    pub received: u64,
    pub skipped: u64,
    pub lost: u64,
    pub rejected: u64,
    /// Published, not yet delivered nor known to be dropped.
    pub in_flight: u64,
}

impl LedgerCounts {
    /// Whether the identity holds.
    pub fn balanced(&self) -> bool {
        self.published == self.received + self.skipped + self.lost + self.rejected + self.in_flight
    }
}

// ---------------------------------------------------------------------------------------------------------
// Telemetry

/// Counters one stage process publishes about itself, about once a second, on the telemetry topic.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.StageStats.v2")]
#[repr(C)]
pub struct StageStats {
    /// A [`crate::StageId`] value.
    pub stage: u32,
    pub pid: u32,
    pub started_ns: u64,
    pub updated_ns: u64,
    /// Messages accepted from upstream (after validation and de-duplication).
    pub frames_in: u64,
    /// Messages published.
    pub frames_out: u64,
    /// Frames received but not processed because a newer one was waiting (newest wins).
    pub skipped: u64,
    /// Samples that never reached this stage (gaps in the publisher's sequence: overwritten in a full
    /// buffer).
    pub lost: u64,
    /// Malformed messages or bad input files, dropped.
    pub rejected: u64,
    /// Duplicate frame ids dropped (expected during a runtime swap).
    pub duplicates: u64,
    /// Frames a stage failed to process (error logged, frame dropped).
    pub errors: u64,
    /// Sum and max of the stage's processing time (ns) over `frames_out`.
    pub busy_ns_total: u64,
    pub busy_ns_max: u64,
    /// The sink only: its ledger (every source frame accounted for once, across restarts; see
    /// [`LedgerMsg`]). Zero in every other stage.
    pub ledger: LedgerCounts,
    /// The stage instance name (UTF-8, NUL padded), e.g. "depth" or "depth-lidar".
    pub instance: [u8; 32],
}

// SAFETY: a `#[repr(C)]` struct of integers and floats (arrays of them): every bit pattern is valid.
unsafe impl crate::Pod for StageStats {}

impl StageStats {
    /// The instance name as a string (lossy on bad UTF-8).
    pub fn instance_name(&self) -> &str {
        let n = self.instance.iter().position(|b| *b == 0).unwrap_or(32);
        core::str::from_utf8(&self.instance[..n]).unwrap_or("?")
    }

    /// Sets the instance name, truncated to 31 bytes.
    pub fn set_instance_name(&mut self, name: &str) {
        self.instance = [0; 32];
        let mut n = name.len().min(31);
        while !name.is_char_boundary(n) {
            n -= 1;
        }
        self.instance[..n].copy_from_slice(&name.as_bytes()[..n]);
    }
}

/// Header of a telemetry message. Payload: `[StageStats]` of length 1.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.StatsHeader.v2")]
#[repr(C)]
pub struct StatsHeader {
    pub frame: FrameHeader,
}

/// Marker for the telemetry topic.
#[derive(Debug)]
pub struct StatsMsg;

impl Message for StatsMsg {
    type Header = StatsHeader;
    type Elem = StageStats;
    const NAME: &'static str = "StageStats";

    fn frame(h: &StatsHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut StatsHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(_h: &StatsHeader) -> Result<usize, WireError> {
        Ok(1)
    }
    fn validate_elements(_h: &StatsHeader, payload: &[StageStats]) -> Result<(), WireError> {
        for (index, s) in payload.iter().enumerate() {
            if crate::StageId::from_u32(s.stage).is_none() {
                return Err(WireError::BadElement {
                    message: Self::NAME,
                    index,
                    reason: "unknown stage id",
                });
            }
        }
        Ok(())
    }
}

/// Longest argument a control message carries (bytes).
pub const MAX_CONTROL_ARG: u32 = 4096;

/// Header of a control message to a running stage, or of its reply. Payload: `[u8]`, `len` bytes of
/// UTF-8 (the argument of a request, e.g. a model path; the explanation of a reply). The frame id is the
/// request id; a reply carries the id of its request.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("prop3d.ControlHeader.v2")]
#[repr(C)]
pub struct ControlHeader {
    pub frame: FrameHeader,
    /// [`ControlMsg::LOAD_MODEL`] or [`ControlMsg::REPLY`].
    pub command: u32,
    /// In a reply: [`ControlMsg::OK`] or [`ControlMsg::REFUSED`].
    pub status: u32,
    pub len: u32,
    pub _reserved: u32,
}

/// Marker for the control topics.
#[derive(Debug)]
pub struct ControlMsg;

impl ControlMsg {
    /// Load the model at the path in the payload beside the serving one, and switch to it.
    pub const LOAD_MODEL: u32 = 1;
    /// The answer to a request.
    pub const REPLY: u32 = 2;
    pub const OK: u32 = 0;
    pub const REFUSED: u32 = 1;

    /// The payload as text (validated messages are UTF-8).
    pub fn text(payload: &[u8]) -> &str {
        core::str::from_utf8(payload).unwrap_or("")
    }
}

impl Message for ControlMsg {
    type Header = ControlHeader;
    type Elem = u8;
    const NAME: &'static str = "Control";

    fn frame(h: &ControlHeader) -> &FrameHeader {
        &h.frame
    }
    fn frame_mut(h: &mut ControlHeader) -> &mut FrameHeader {
        &mut h.frame
    }
    fn expected_len(h: &ControlHeader) -> Result<usize, WireError> {
        check_range(
            Self::NAME,
            "command",
            h.command,
            1,
            2,
            "1 (load model) or 2 (reply)",
        )?;
        check_range(
            Self::NAME,
            "status",
            h.status,
            0,
            1,
            "0 (ok) or 1 (refused)",
        )?;
        check_range(Self::NAME, "len", h.len, 0, MAX_CONTROL_ARG, "<= 4096")?;
        Ok(h.len as usize)
    }
    fn validate_elements(_h: &ControlHeader, payload: &[u8]) -> Result<(), WireError> {
        match core::str::from_utf8(payload) {
            Ok(_) => Ok(()),
            Err(e) => Err(WireError::BadElement {
                message: Self::NAME,
                index: e.valid_up_to(),
                reason: "not UTF-8",
            }),
        }
    }
}
