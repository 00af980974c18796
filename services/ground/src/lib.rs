//! prop3d-ground: the ground-plane stage of 3DOP (paper Sec. 3.2, "Ground Plane Estimation").
//!
//! SLIC superpixels with a disparity cue ([`slic`]), a 19-dimensional feature vector per superpixel
//! ([`features`]), a one-hidden-layer tanh MLP road classifier ([`mlp`]), RANSAC + total least squares
//! with a plausibility gate ([`plane`]), and the stateful stage with its fallback ([`estimator`]). The
//! library knows nothing about iceoryx2: it works on slices, and the daemon wraps it.

pub mod cli;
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
