//! prop3d-ground: the ground-plane stage of 3DOP (paper Sec. 3.2, "Ground Plane Estimation").
//!
//! SLIC superpixels with a disparity cue ([`slic`]), a 19-dimensional feature vector per superpixel
//! ([`features`]), a one-hidden-layer tanh MLP road classifier ([`mlp`]), RANSAC + total least squares
//! with a plausibility gate ([`plane`]), and the stateful stage with its fallback ([`estimator`]). The
//! library knows nothing about iceoryx2: it works on slices, and the daemon wraps it.

// `!(x > 0.0)` is deliberate: it rejects NaN together with non-positive values, which `x <= 0.0` would
// let through. Index loops over fixed-size feature/colour arrays mirror the formulas they implement.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod cli;
pub mod daemon;
pub mod data;
pub mod estimator;
pub mod features;
pub mod mlp;
pub mod plane;
pub mod slic;

pub use estimator::{
    FLAG_FALLBACK, FLAG_VALID, FallbackSource, GroundConfig, GroundEstimator, GroundOutput, Mode,
    StereoCamera, StereoInput,
};
