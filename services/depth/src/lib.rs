//! prop3d-depth: the depth stage of 3DOP (paper Sec. 3.1, "depth-informed features"): semi-global
//! matching on rectified stereo pairs, and the stereo / LIDAR / hybrid point clouds the ground and
//! proposal stages consume.
//!
//! The algorithm library has a plain API over slices with caller-allocated outputs; the daemon
//! (`src/main.rs`) is a thin wrapper around it.
//!
//! - [`sgm`]: census 9x7 + Hamming cost, 4 or 8 path SGM with gradient-adapted P2, WTA, parabola
//!   sub-pixel, left-right check, speckle filter, median 3x3 and optional hole filling. [`sgm::Sgm`] is
//!   the fast version (rayon + autovectorised u8 lanes, scratch allocated once in `new`);
//!   [`sgm::reference`] is the plain scalar oracle.
//! - [`cloud`]: disparity -> stereo points, Velodyne -> camera-frame LIDAR points, both cropped.
//!
//! Depends on: prop3d-frames, prop3d-geometry, rayon, thiserror, tracing (no iceoryx2 in the library).

pub mod cli;
pub mod cloud;
pub mod config;
pub mod eval;
pub mod sgm;
pub mod stage;

/// Everything that can go wrong in the depth library. Every variant names what was wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DepthError {
    #[error("sgm config: field `{field}` = {value} is invalid ({expected})")]
    BadConfig {
        field: &'static str,
        value: i64,
        expected: &'static str,
    },
    #[error("{what}: buffer has {actual} elements but {width}x{height} needs {expected}")]
    BadSize {
        what: &'static str,
        width: usize,
        height: usize,
        expected: usize,
        actual: usize,
    },
}
