//! Fuzz entry points for every wire message's `validate()` (prop3d-frames), shared by the cargo-fuzz
//! targets (`fuzz/fuzz_targets/frames_*.rs`) and the stable smoke test that runs in the normal test suite
//! (`shared/frames/tests/fuzz_smoke.rs`), both of which include this file by path: one harness, so the
//! short CI run exercises exactly what the long local runs did.
//!
//! An input is the message as it lies in shared memory: the first `size_of::<Header>()` bytes are the
//! user header (zero-padded when the input is shorter), the rest is the payload, as many whole elements
//! as it holds. Every entry point validates it the way a subscriber does, and when `validate()` accepts
//! it, checks what acceptance promises (every slice a view hands out lies inside the payload and has the
//! length the header says, every value the checks name is in range) and reads every byte a reader would
//! read. A panic here is a bug: either `validate()` let something through, or it panicked itself.

#![allow(dead_code)]

use prop3d_frames::{
    ControlHeader, ControlMsg, DepthFrame, DepthHeader, DepthSource, DetectionHeader, DetectionSet,
    FrameHeader, GroundHeader, GroundPlane, GroundPlaneMsg, LedgerHeader, LedgerKind, LedgerMsg,
    LidarHeader, LidarScan, MAX_BOXES, MAX_CONTROL_ARG, MAX_IMAGE_SIDE, MAX_LEDGER_ENTRIES,
    MAX_STAMPS, Message, ObjectClass, PixelFormat, ProposalHeader, ProposalSet, StageId,
    StatsHeader, StatsMsg, StereoFrame, StereoHeader,
};

/// A wire header whose every bit pattern is a valid value.
///
/// # Safety
/// Only for `#[repr(C)]` structs made of integers and floats (and arrays and structs of them).
unsafe trait RawHeader: Copy {}
// SAFETY: each is a `#[repr(C)]` struct of u32/u64/f64 fields, arrays of them and `FrameHeader`/`Calib`
// (themselves only such fields): see shared/frames/src/types.rs.
unsafe impl RawHeader for StereoHeader {}
// SAFETY: as above.
unsafe impl RawHeader for LidarHeader {}
// SAFETY: as above.
unsafe impl RawHeader for DepthHeader {}
// SAFETY: as above.
unsafe impl RawHeader for GroundHeader {}
// SAFETY: as above.
unsafe impl RawHeader for ProposalHeader {}
// SAFETY: as above.
unsafe impl RawHeader for DetectionHeader {}
// SAFETY: as above.
unsafe impl RawHeader for LedgerHeader {}
// SAFETY: as above.
unsafe impl RawHeader for StatsHeader {}
// SAFETY: as above.
unsafe impl RawHeader for ControlHeader {}

/// Splits an input into a header and a payload of whole elements (copied, so that both are aligned as
/// in shared memory).
fn split<M: Message>(data: &[u8]) -> (M::Header, Vec<M::Elem>)
where
    M::Header: RawHeader,
{
    let hs = size_of::<M::Header>();
    let mut h = core::mem::MaybeUninit::<M::Header>::zeroed();
    let n = data.len().min(hs);
    // SAFETY: at most `size_of::<Header>()` bytes are copied into the zeroed header, and every bit
    // pattern of a `RawHeader` is a valid value.
    let header = unsafe {
        core::ptr::copy_nonoverlapping(data.as_ptr(), h.as_mut_ptr().cast::<u8>(), n);
        h.assume_init()
    };
    let rest = &data[n..];
    let es = size_of::<M::Elem>();
    let count = rest.len() / es;
    let mut payload = Vec::<M::Elem>::with_capacity(count);
    // SAFETY: `count * es <= rest.len()` bytes go into the vector's spare capacity of `count`
    // elements, and `Elem: Pod` accepts every bit pattern.
    unsafe {
        core::ptr::copy_nonoverlapping(
            rest.as_ptr(),
            payload.as_mut_ptr().cast::<u8>(),
            count * es,
        );
        payload.set_len(count);
    }
    (header, payload)
}

/// The input's bytes for a header and payload: the inverse of [`split`] (for seeds and tests).
pub fn join<H: Copy, E: Copy>(header: &H, payload: &[E]) -> Vec<u8> {
    let mut out = Vec::with_capacity(size_of::<H>() + size_of_val(payload));
    // SAFETY: reading the bytes of initialised `Copy` values of plain data (padding, if any, is read
    // as whatever it holds: the wire headers have none).
    unsafe {
        out.extend_from_slice(core::slice::from_raw_parts(
            (header as *const H).cast::<u8>(),
            size_of::<H>(),
        ));
        out.extend_from_slice(core::slice::from_raw_parts(
            payload.as_ptr().cast::<u8>(),
            size_of_val(payload),
        ));
    }
    out
}

/// Validates and, when accepted, checks the generic promises; returns the header and payload when
/// accepted.
fn accepted<M: Message>(data: &[u8]) -> Option<(M::Header, Vec<M::Elem>)>
where
    M::Header: RawHeader,
{
    let (h, payload) = split::<M>(data);
    match M::validate(&h, &payload) {
        Ok(()) => {
            let expected =
                M::expected_len(&h).expect("validate accepted what expected_len refuses");
            let used = M::used(&h, &payload);
            assert_eq!(
                used.len(),
                expected,
                "{}: used() is not the header's length",
                M::NAME
            );
            if !M::LOAN_AT_MAX {
                assert_eq!(
                    payload.len(),
                    expected,
                    "{}: a payload of another length",
                    M::NAME
                );
            }
            frame_promises(M::frame(&h));
            Some((h, payload))
        }
        Err(e) => {
            // Every error names its message.
            let text = e.to_string();
            assert!(
                text.starts_with(M::NAME),
                "{text:?} does not name {}",
                M::NAME
            );
            None
        }
    }
}

fn frame_promises(f: &FrameHeader) {
    assert!(f.n_stamps as usize <= MAX_STAMPS);
    assert_eq!(f.flags & !FrameHeader::KNOWN_FLAGS, 0);
    for s in f.stamps() {
        assert!(StageId::from_u32(s.stage).is_some());
        assert!(s.published_ns >= s.received_ns);
    }
    // What a stage does with an accepted header: derive its own and merge a join partner's.
    let mut d = f.derive(StageId::Sink, 1, 2);
    d.merge_stamps(f);
    assert!(d.validate("derived").is_ok());
}

fn sum(bytes: &[u8]) -> u64 {
    bytes.iter().map(|b| u64::from(*b)).sum()
}

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

pub fn stereo(data: &[u8]) {
    let Some((h, payload)) = accepted::<StereoFrame>(data) else {
        return;
    };
    let v = StereoFrame::view(&h, &payload).expect("validated");
    let format = PixelFormat::from_u32(h.format).expect("format");
    assert!((1..=MAX_IMAGE_SIDE).contains(&h.width) && (1..=MAX_IMAGE_SIDE).contains(&h.height));
    let n = h.width as usize * h.height as usize * format.channels();
    assert_eq!(v.left.len(), n);
    assert_eq!(v.right.len(), if h.has_right() { n } else { 0 });
    assert!(h.calib.focal_px() > 0.0);
    // A left image alone (LIDAR mode) needs no stereo baseline; a pair does.
    if h.has_right() {
        assert!(h.calib.baseline_m() > 0.0 && h.calib.baseline_m().is_finite());
    }
    let _ = sum(v.left) + sum(v.right);
}

pub fn lidar(data: &[u8]) {
    let Some((h, payload)) = accepted::<LidarScan>(data) else {
        return;
    };
    assert_eq!(payload.len(), h.n_points as usize);
    for p in &payload {
        assert!(
            finite(&[p.x, p.y, p.z, p.reflectance]),
            "a non-finite point accepted"
        );
    }
}

pub fn depth(data: &[u8]) {
    let Some((h, payload)) = accepted::<DepthFrame>(data) else {
        return;
    };
    let v = DepthFrame::view(&h, &payload).expect("validated");
    assert_eq!(v.disparity.len(), h.width as usize * h.height as usize);
    assert_eq!(v.stereo_points.len(), 4 * h.n_stereo_points as usize);
    assert_eq!(v.lidar_points.len(), 4 * h.n_lidar_points as usize);
    assert_eq!(v.image.len(), h.image_bytes());
    match v.source {
        DepthSource::Stereo => assert!(v.lidar_points.is_empty()),
        DepthSource::Lidar => assert!(v.disparity.is_empty() && v.stereo_points.is_empty()),
        DepthSource::Hybrid => {}
    }
    // The image lies inside the payload (a view that reached past it is what a sanitizer reports).
    let end = payload.as_ptr_range().end.cast::<u8>();
    assert!(v.image.as_ptr_range().end <= end);
    let _ = sum(v.image);
    let _ = v
        .disparity
        .iter()
        .chain(v.stereo_points)
        .chain(v.lidar_points)
        .fold(0u32, |a, x| a ^ x.to_bits());
}

pub fn ground(data: &[u8]) {
    let Some((_, payload)) = accepted::<GroundPlaneMsg>(data) else {
        return;
    };
    for p in &payload {
        assert!(finite(&p.normal) && finite(&[p.offset, p.sigma, p.inlier_fraction]));
        assert_eq!(p.flags & !(GroundPlane::VALID | GroundPlane::FALLBACK), 0);
    }
}

fn box_promises(class: u32, values: &[f32], size: &[f32; 3], bbox: &[f32; 4], image: (f32, f32)) {
    assert!(
        ObjectClass::from_u32(class).is_some(),
        "an unknown class accepted"
    );
    assert!(
        finite(values) && finite(size) && finite(bbox),
        "a non-finite box accepted"
    );
    assert!(size.iter().all(|s| *s > 0.0));
    let [x1, y1, x2, y2] = *bbox;
    assert!(x1 <= x2 && y1 <= y2, "an inverted box accepted");
    assert!(x1 >= -1.0 && y1 >= -1.0 && x2 <= image.0 + 1.0 && y2 <= image.1 + 1.0);
}

pub fn proposals(data: &[u8]) {
    let Some((h, payload)) = accepted::<ProposalSet>(data) else {
        return;
    };
    assert!(h.count <= MAX_BOXES);
    let image = if h.image_width > 0 && h.image_height > 0 {
        (h.image_width as f32, h.image_height as f32)
    } else {
        (MAX_IMAGE_SIDE as f32, MAX_IMAGE_SIDE as f32)
    };
    for p in ProposalSet::used(&h, &payload) {
        let mut v = p.location.to_vec();
        v.extend([p.yaw, p.energy]);
        box_promises(p.class, &v, &p.size, &p.bbox2d, image);
    }
}

pub fn detections(data: &[u8]) {
    let Some((h, payload)) = accepted::<DetectionSet>(data) else {
        return;
    };
    assert!(h.count <= MAX_BOXES);
    let image = (MAX_IMAGE_SIDE as f32, MAX_IMAGE_SIDE as f32);
    for d in DetectionSet::used(&h, &payload) {
        let mut v = d.location.to_vec();
        v.extend([d.score, d.alpha, d.rotation_y]);
        box_promises(d.class, &v, &d.size, &d.bbox2d, image);
        assert!(
            (0.0..=1.0).contains(&d.score),
            "a score outside [0, 1] accepted"
        );
    }
}

pub fn ledger(data: &[u8]) {
    let Some((h, payload)) = accepted::<LedgerMsg>(data) else {
        return;
    };
    assert!(StageId::from_u32(h.stage).is_some() && h.count <= MAX_LEDGER_ENTRIES);
    for e in &payload {
        assert!(LedgerKind::from_u32(e.kind).is_some() && StageId::from_u32(e.stage).is_some());
        assert!(e.first_seq <= e.end_seq && e.end_seq - e.first_seq <= 1 << 32);
    }
}

pub fn stats(data: &[u8]) {
    let Some((_, payload)) = accepted::<StatsMsg>(data) else {
        return;
    };
    assert_eq!(payload.len(), 1);
    assert!(StageId::from_u32(payload[0].stage).is_some());
    // The instance name is read as text whatever its bytes.
    let _ = payload[0].instance_name().len();
}

pub fn control(data: &[u8]) {
    let Some((h, payload)) = accepted::<ControlMsg>(data) else {
        return;
    };
    assert!(h.len <= MAX_CONTROL_ARG && payload.len() == h.len as usize);
    assert!(core::str::from_utf8(&payload).is_ok());
    assert_eq!(ControlMsg::text(&payload).len(), payload.len());
}

/// Every message's entry point, by target name.
/// One fuzz entry point: its target name and the function that checks one input.
pub type Target = (&'static str, fn(&[u8]));

pub const TARGETS: [Target; 9] = [
    ("frames_stereo", stereo),
    ("frames_lidar", lidar),
    ("frames_depth", depth),
    ("frames_ground", ground),
    ("frames_proposals", proposals),
    ("frames_detections", detections),
    ("frames_ledger", ledger),
    ("frames_stats", stats),
    ("frames_control", control),
];

fn frame() -> FrameHeader {
    let mut f = FrameHeader::new(7, 100);
    f.source_seq = 3;
    f.push_stamp(StageId::Source, 100, 120);
    f.push_stamp(StageId::Depth, 130, 180);
    f
}

/// One or two valid messages per target (the fuzzers' seeds; `fuzz_smoke.rs` checks they are
/// accepted, so that mutating them reaches the element checks).
pub fn seeds() -> Vec<(&'static str, Vec<u8>)> {
    use prop3d_frames::{Calib, Detection, LedgerEntry, LidarPoint, Proposal, StageStats};
    let calib = Calib::kitti_2011_09_26();
    let mut out = Vec::new();
    for (format, views) in [(PixelFormat::Rgb8, 2), (PixelFormat::Gray8, 1)] {
        let h = StereoHeader {
            frame: frame(),
            width: 4,
            height: 2,
            format: format as u32,
            views,
            calib,
        };
        let payload: Vec<u8> = (0..h.image_bytes() * views as usize)
            .map(|i| i as u8)
            .collect();
        out.push(("frames_stereo", join(&h, &payload)));
    }
    let h = LidarHeader {
        frame: frame(),
        n_points: 3,
        _reserved: 0,
        calib,
    };
    let pts: Vec<LidarPoint> = (0..3)
        .map(|i| LidarPoint {
            x: 10.0 + i as f32,
            y: -1.0,
            z: -1.6,
            reflectance: 0.3,
        })
        .collect();
    out.push(("frames_lidar", join(&h, &pts)));
    let h = DepthHeader {
        frame: frame(),
        source: DepthSource::Stereo as u32,
        width: 4,
        height: 2,
        n_stereo_points: 2,
        n_lidar_points: 0,
        image_format: PixelFormat::Rgb8 as u32,
        image_width: 4,
        image_height: 2,
        focal_px: 721.5377,
        baseline_m: 0.5327,
        calib,
    };
    let mut payload = vec![12.5f32; 8];
    payload.extend([1.0, -0.5, 9.0, 0.2, -2.0, 1.6, 20.0, 0.4]);
    DepthFrame::append_image(&mut payload, &[90u8; 24]);
    out.push(("frames_depth", join(&h, &payload)));
    let h = DepthHeader {
        source: DepthSource::Lidar as u32,
        width: 0,
        height: 0,
        n_stereo_points: 0,
        n_lidar_points: 2,
        image_format: 0,
        image_width: 0,
        image_height: 0,
        ..h
    };
    out.push((
        "frames_depth",
        join(&h, &[1.0f32, 1.5, 9.0, 0.2, -2.0, 1.6, 20.0, 0.4]),
    ));
    let plane = GroundPlane {
        normal: [0.0, -1.0, 0.0],
        offset: 1.65,
        sigma: 0.05,
        inlier_fraction: 0.8,
        flags: GroundPlane::VALID,
        _reserved: 0,
    };
    out.push((
        "frames_ground",
        join(&GroundHeader { frame: frame() }, &[plane]),
    ));
    let p = Proposal {
        class: ObjectClass::Car as u32,
        template: 1,
        location: [2.0, 1.6, 15.0],
        size: [1.5, 1.6, 3.9],
        yaw: 0.1,
        energy: -3.0,
        bbox2d: [600.0, 170.0, 700.0, 230.0],
    };
    let h = ProposalHeader {
        frame: frame(),
        count: 2,
        _reserved: 0,
        image_width: 1242,
        image_height: 375,
        calib,
    };
    // Loaned at more than the count (LOAN_AT_MAX): the tail is not read.
    out.push(("frames_proposals", join(&h, &[p, p, Proposal::default()])));
    let d = Detection {
        class: ObjectClass::Pedestrian as u32,
        score: 0.9,
        alpha: -0.2,
        location: [1.8, 1.5, 8.4],
        size: [1.9, 0.5, 1.2],
        rotation_y: 0.01,
        bbox2d: [712.4, 143.0, 810.7, 307.9],
    };
    let h = DetectionHeader {
        frame: frame(),
        count: 2,
        _reserved: 0,
    };
    out.push(("frames_detections", join(&h, &[d, d])));
    let h = LedgerHeader {
        frame: frame(),
        stage: StageId::Sink as u32,
        count: 2,
    };
    let e = [
        LedgerEntry {
            first_seq: 0,
            end_seq: 5,
            kind: LedgerKind::Published as u32,
            stage: StageId::Source as u32,
        },
        LedgerEntry {
            first_seq: 5,
            end_seq: 6,
            kind: LedgerKind::Rejected as u32,
            stage: StageId::Depth as u32,
        },
    ];
    out.push(("frames_ledger", join(&h, &e)));
    let mut s = StageStats {
        stage: StageId::Depth as u32,
        frames_in: 10,
        frames_out: 9,
        ..StageStats::default()
    };
    s.set_instance_name("depth-lidar");
    out.push(("frames_stats", join(&StatsHeader { frame: frame() }, &[s])));
    let arg = b"deploy/models/scoring-rgb-v1.onnx";
    let h = ControlHeader {
        frame: frame(),
        command: ControlMsg::LOAD_MODEL,
        status: ControlMsg::OK,
        len: arg.len() as u32,
        _reserved: 0,
    };
    out.push(("frames_control", join(&h, arg)));
    out
}

/// Whether `validate()` of the target's message accepts the input (for the seeds' own check).
pub fn validates(target: &str, data: &[u8]) -> bool {
    fn ok<M: Message>(data: &[u8]) -> bool
    where
        M::Header: RawHeader,
    {
        let (h, payload) = split::<M>(data);
        M::validate(&h, &payload).is_ok()
    }
    match target {
        "frames_stereo" => ok::<StereoFrame>(data),
        "frames_lidar" => ok::<LidarScan>(data),
        "frames_depth" => ok::<DepthFrame>(data),
        "frames_ground" => ok::<GroundPlaneMsg>(data),
        "frames_proposals" => ok::<ProposalSet>(data),
        "frames_detections" => ok::<DetectionSet>(data),
        "frames_ledger" => ok::<LedgerMsg>(data),
        "frames_stats" => ok::<StatsMsg>(data),
        "frames_control" => ok::<ControlMsg>(data),
        _ => false,
    }
}
