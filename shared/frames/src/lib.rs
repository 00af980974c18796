//! prop3d-frames: the wire format, the only contract between prop3d processes.
//!
//! Every topic is an iceoryx2 publish-subscribe service whose samples are a `#[repr(C)]` user header `H`
//! and a slice payload `[E]`. Both types carry a versioned iceoryx2 type name (`prop3d.StereoFrame.v1`), so a
//! process built against another layout fails to open the service with an "incompatible types" error
//! instead of misreading memory. Bump the `vN` on any layout change.
//!
//! Every header starts with a [`FrameHeader`]: frame id, sensor timestamp, publisher sequence number and a
//! list of [`StageStamp`]s, from which end-to-end and per-stage latency follow without a clock service.
//!
//! A reader must call [`Message::validate`] before it touches the payload: it checks every length, size,
//! count and enum value of the header against the actual slice, so one buggy publisher cannot crash a
//! subscriber. [`Message::view`]-style accessors on each type do this for you.
//!
//! Depends on: iceoryx2 (for `ZeroCopySend` only), thiserror.

use core::fmt::Debug;
use iceoryx2::prelude::ZeroCopySend;

mod types;
pub use types::*;

/// Maximum number of stage stamps one message carries: source, depth, ground (merged in by the join at
/// proposals), proposals, scoring, sink, a bridge's two halves, and spares for stages from outside the repo.
pub const MAX_STAMPS: usize = 16;
/// Largest image side any stage accepts.
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// Largest LIDAR scan (an HDL-64E sweep has ~120k points).
pub const MAX_LIDAR_POINTS: u32 = 400_000;
/// Largest point cloud in a depth frame (a full-resolution stereo cloud is 1242*375 = 466k points).
pub const MAX_CLOUD_POINTS: u32 = 1_000_000;
/// Largest proposal or detection set.
pub const MAX_BOXES: u32 = 16_384;

/// Why a message was rejected. Every variant names the field that failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("{message}: field `{field}` = {value} is out of range ({expected})")]
    OutOfRange {
        message: &'static str,
        field: &'static str,
        value: u64,
        expected: &'static str,
    },
    #[error("{message}: payload has {actual} elements but the header implies {expected}")]
    LengthMismatch {
        message: &'static str,
        expected: usize,
        actual: usize,
    },
    #[error("{message}: field `{field}` is not finite")]
    NotFinite {
        message: &'static str,
        field: &'static str,
    },
    #[error("{message}: element {index}: {reason}")]
    BadElement {
        message: &'static str,
        index: usize,
        reason: &'static str,
    },
}

/// Stage identifiers used in [`StageStamp::stage`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u32)]
pub enum StageId {
    Source = 1,
    Depth = 2,
    Ground = 3,
    Proposals = 4,
    Scoring = 5,
    Sink = 6,
}

impl StageId {
    /// All stages in pipeline order.
    pub const ALL: [StageId; 6] = [
        StageId::Source,
        StageId::Depth,
        StageId::Ground,
        StageId::Proposals,
        StageId::Scoring,
        StageId::Sink,
    ];

    /// Parses the wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|s| *s as u32 == v)
    }

    /// Lower-case name, as used in configs and reports.
    pub fn name(self) -> &'static str {
        match self {
            StageId::Source => "source",
            StageId::Depth => "depth",
            StageId::Ground => "ground",
            StageId::Proposals => "proposals",
            StageId::Scoring => "scoring",
            StageId::Sink => "sink",
        }
    }
}

/// When one stage received a frame and when it published its result (CLOCK_MONOTONIC, ns).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("prop3d.StageStamp.v2")]
#[repr(C)]
pub struct StageStamp {
    pub stage: u32,
    pub _reserved: u32,
    pub received_ns: u64,
    pub published_ns: u64,
}

/// The header every message starts with (wire v2).
///
/// v2 over v1: the source's sequence number travels end to end (`source_seq`, so the sink's ledger can
/// account for every frame), a `CLOCK_REALTIME` capture stamp sits beside the monotonic one, `flags`
/// carries the end-of-stream marker, and there is room for 16 stamps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("prop3d.FrameHeader.v2")]
#[repr(C)]
pub struct FrameHeader {
    /// Identity of the sensor frame, strictly increasing per source, also across source restarts (the
    /// source starts counting at its start time in microseconds of CLOCK_MONOTONIC). Every stage's output
    /// for a frame carries the same id; downstream drops ids it has already seen.
    pub frame_id: u64,
    /// The dataset sample this frame was read from (the KITTI index, e.g. 107 for `000107`), or
    /// [`FrameHeader::LIVE`] for a live sensor. Used to name result files.
    pub sample_id: u64,
    /// When the sensor captured the frame (CLOCK_MONOTONIC ns; the source's publish time on replay).
    pub sensor_ts_ns: u64,
    /// The same instant on CLOCK_REALTIME (ns since the Unix epoch), for hosts whose clocks are
    /// disciplined by PTP or chrony; 0 when unknown.
    pub capture_realtime_ns: u64,
    /// The source's frame sequence number: consecutive over every frame the source attempted (published
    /// or rejected), kept across source restarts, and copied unchanged by every stage. The sink's ledger
    /// is keyed by it.
    pub source_seq: u64,
    /// Sequence number of this message on its topic, per publisher, consecutive: a gap is a lost sample.
    pub seq: u64,
    /// [`FrameHeader::END_OF_STREAM`] and future bits; unknown bits are rejected.
    pub flags: u32,
    /// Number of valid entries in `stamps`.
    pub n_stamps: u32,
    pub stamps: [StageStamp; MAX_STAMPS],
}

impl FrameHeader {
    /// `sample_id` of a frame that does not come from a dataset.
    pub const LIVE: u64 = u64::MAX;
    /// `flags` bit: the publisher's stream ends with this message (the source's last ledger report).
    pub const END_OF_STREAM: u32 = 1;
    /// Every `flags` bit this version knows.
    pub const KNOWN_FLAGS: u32 = Self::END_OF_STREAM;

    /// A fresh header as a source creates it.
    pub fn new(frame_id: u64, sensor_ts_ns: u64) -> Self {
        Self {
            frame_id,
            sample_id: Self::LIVE,
            sensor_ts_ns,
            ..Self::default()
        }
    }

    /// Whether this message ends its publisher's stream.
    pub fn is_end_of_stream(&self) -> bool {
        self.flags & Self::END_OF_STREAM != 0
    }

    /// The valid stamps.
    pub fn stamps(&self) -> &[StageStamp] {
        let n = (self.n_stamps as usize).min(MAX_STAMPS);
        &self.stamps[..n]
    }

    /// Appends a stamp. When the list is full the last entry is overwritten, so the newest stage is never
    /// lost (a message with more than `MAX_STAMPS` hops is a configuration error reported elsewhere).
    pub fn push_stamp(&mut self, stage: StageId, received_ns: u64, published_ns: u64) {
        let i = (self.n_stamps as usize).min(MAX_STAMPS - 1);
        self.stamps[i] = StageStamp {
            stage: stage as u32,
            _reserved: 0,
            received_ns,
            published_ns,
        };
        self.n_stamps = (i + 1) as u32;
    }

    /// Appends the stamps of `other` (the same frame, seen on another branch of a join) that this header
    /// does not have yet, so that the sink's latency table shows both branches.
    pub fn merge_stamps(&mut self, other: &FrameHeader) {
        for s in other.stamps() {
            if !self.stamps().iter().any(|t| t.stage == s.stage)
                && (self.n_stamps as usize) < MAX_STAMPS
            {
                self.stamps[self.n_stamps as usize] = *s;
                self.n_stamps += 1;
            }
        }
    }

    /// The stamp of a stage, if present.
    pub fn stamp(&self, stage: StageId) -> Option<&StageStamp> {
        self.stamps().iter().find(|s| s.stage == stage as u32)
    }

    /// The header a stage publishes for its output: the input's identity and stamps, its own stamp added,
    /// and `seq` left for the publisher to set.
    pub fn derive(&self, stage: StageId, received_ns: u64, published_ns: u64) -> Self {
        let mut h = *self;
        h.seq = 0;
        h.push_stamp(stage, received_ns, published_ns);
        h
    }

    /// Checks the stamp list.
    pub fn validate(&self, message: &'static str) -> Result<(), WireError> {
        if self.n_stamps as usize > MAX_STAMPS {
            return Err(WireError::OutOfRange {
                message,
                field: "frame.n_stamps",
                value: self.n_stamps.into(),
                expected: "<= 16",
            });
        }
        if self.flags & !Self::KNOWN_FLAGS != 0 {
            return Err(WireError::OutOfRange {
                message,
                field: "frame.flags",
                value: self.flags.into(),
                expected: "only bit 0 (end of stream)",
            });
        }
        for (i, s) in self.stamps().iter().enumerate() {
            if StageId::from_u32(s.stage).is_none() {
                return Err(WireError::BadElement {
                    message,
                    index: i,
                    reason: "stamp has an unknown stage id",
                });
            }
            if s.published_ns < s.received_ns {
                return Err(WireError::BadElement {
                    message,
                    index: i,
                    reason: "stamp published before received",
                });
            }
        }
        Ok(())
    }
}

/// The current CLOCK_MONOTONIC time in nanoseconds (the clock of every stamp).
pub fn now_ns() -> u64 {
    clock_ns(libc::CLOCK_MONOTONIC)
}

/// The current CLOCK_REALTIME time in nanoseconds since the Unix epoch (for
/// [`FrameHeader::capture_realtime_ns`]).
pub fn realtime_ns() -> u64 {
    clock_ns(libc::CLOCK_REALTIME)
}

fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes into the valid, exclusively borrowed timespec.
    unsafe {
        libc::clock_gettime(clock, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Plain old data: `Copy`, no padding-dependent invariants, and every bit pattern of its size is a valid
/// value (integers, floats and `#[repr(C)]` structs of them). A writer may view loaned shared memory as
/// initialised values of such a type and write its output in place (see `prop3d_bus::Pub::publish_in_place`).
///
/// # Safety
/// Implement it only for types whose every bit pattern is valid: no `bool`, no enums, no references.
pub unsafe trait Pod: Copy {}

// SAFETY: integers and floats accept every bit pattern.
unsafe impl Pod for u8 {}
// SAFETY: as above.
unsafe impl Pod for f32 {}

/// A message type: its header, its payload element, and its validation.
pub trait Message: 'static {
    /// The iceoryx2 user header.
    type Header: ZeroCopySend + Copy + Debug + Default + Send + Sync + 'static;
    /// The element of the slice payload.
    type Elem: ZeroCopySend + Pod + Debug + Send + Sync + 'static;
    /// Name used in errors and reports, e.g. "StereoFrame".
    const NAME: &'static str;

    fn frame(h: &Self::Header) -> &FrameHeader;
    fn frame_mut(h: &mut Self::Header) -> &mut FrameHeader;

    /// The payload length the header implies, after checking the header's own fields.
    fn expected_len(h: &Self::Header) -> Result<usize, WireError>;

    /// Element-level checks (indices, enums, finiteness of small records). Default: none.
    fn validate_elements(_h: &Self::Header, _payload: &[Self::Elem]) -> Result<(), WireError> {
        Ok(())
    }

    /// Whether a writer may loan the payload at its maximum and say in the header how much of it is used
    /// (wire v2: box sets are written in place, the count known only at the end). Then a payload longer
    /// than [`Message::expected_len`] is valid and readers use [`Message::used`].
    const LOAN_AT_MAX: bool = false;

    /// The part of a validated payload the header describes.
    fn used<'a>(h: &Self::Header, payload: &'a [Self::Elem]) -> &'a [Self::Elem] {
        if Self::LOAN_AT_MAX {
            let n = Self::expected_len(h).unwrap_or(0).min(payload.len());
            &payload[..n]
        } else {
            payload
        }
    }

    /// Checks the whole message against the actual payload slice. Call before reading the payload.
    fn validate(h: &Self::Header, payload: &[Self::Elem]) -> Result<(), WireError> {
        Self::frame(h).validate(Self::NAME)?;
        let expected = Self::expected_len(h)?;
        let fits = if Self::LOAN_AT_MAX {
            expected <= payload.len()
        } else {
            expected == payload.len()
        };
        if !fits {
            return Err(WireError::LengthMismatch {
                message: Self::NAME,
                expected,
                actual: payload.len(),
            });
        }
        Self::validate_elements(h, &payload[..expected])
    }
}

pub(crate) fn check_range(
    message: &'static str,
    field: &'static str,
    value: u32,
    lo: u32,
    hi: u32,
    expected: &'static str,
) -> Result<(), WireError> {
    if value < lo || value > hi {
        return Err(WireError::OutOfRange {
            message,
            field,
            value: value.into(),
            expected,
        });
    }
    Ok(())
}

pub(crate) fn check_finite(
    message: &'static str,
    field: &'static str,
    values: &[f64],
) -> Result<(), WireError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(WireError::NotFinite { message, field })
    }
}

pub(crate) fn check_finite32(
    message: &'static str,
    field: &'static str,
    values: &[f32],
) -> Result<(), WireError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(WireError::NotFinite { message, field })
    }
}

#[cfg(test)]
mod tests;
