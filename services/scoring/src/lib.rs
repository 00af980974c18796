//! prop3d-scoring: the paper's Sec. 4 detection network (Fast R-CNN with a context branch, 3D box and
//! orientation regression) run through ONNX Runtime over the 3DOP proposals.
//!
//! - [`runtime`]: loading ONNX Runtime once per process, building sessions (CPU; CUDA when offered).
//! - [`contract`]: the model contract (`MODEL_CONTRACT.md`), checked at load.
//! - [`image`]: the left image upscaled into the network input.
//! - [`roi_align`]: RoIAlign on the host, between the backbone and the head of a split model.
//! - [`boxes`]: delta encode/decode, alpha/rotation_y, context boxes, top-N selection, per-class NMS.
//! - [`scorer`]: one session and the per-frame work.
//! - [`daemon`]: the stage process, with runtime model swaps.

pub mod boxes;
pub mod contract;
pub mod daemon;
pub mod image;
pub mod roi_align;
pub mod runtime;
pub mod scorer;

pub use scorer::{FrameInput, RawOutputs, ScoreStats, Scorer, ScoringError, ScoringParams};
