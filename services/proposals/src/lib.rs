//! prop3d-proposals: the 3DOP proposal stage (paper Sec. 3, "3D Object Proposals").
//!
//! - [`grid`]: the 0.2 m voxel grids (occupancy `P`, free space `F`, height priors `H_c`) over
//!   road-following columns, built into 3D integral accumulators ([`integral`]).
//! - [`sweep`]: candidate boxes (templates x 2 orientations x road plane, plus `+-sigma_road` beyond 20 m)
//!   and the energy `w_pcd phi_pcd + w_fs phi_fs + w_ht phi_ht + w_htc phi_ht-contr`.
//! - [`nms`]: greedy 2D NMS (delta = 0.75); [`stage`]: the per-frame stage (`new` allocates, `process`
//!   does not).
//! - Learning (Sec. 3.3): [`templates`] (size clustering), [`priors`] (MLE), [`ssvm`] (structured SVM
//!   with the 3D-IoU loss); [`model`]: the artefact files under `deploy/models/`. The training frames
//!   come through [`offline::FrameSource`], which `prop3d-pipeline` implements with the depth and ground
//!   stages' processors: this crate depends on no other stage crate.
//!
//! The library knows nothing about iceoryx2: points are `&[[f32; 4]]` in rectified camera coordinates, the
//! plane is `[f32; 4]`, outputs go to caller-provided slices.

use std::path::PathBuf;

pub mod cli;
pub mod daemon;
pub mod grid;
pub mod integral;
pub mod model;
pub mod nms;
pub mod offline;
pub mod priors;
pub mod ssvm;
pub mod stage;
pub mod sweep;
pub mod templates;
pub mod train;

pub use grid::{Camera, GridSpec, HeightPrior, RoadPlane, VoxelGrids};
pub use model::{ProposalModel, Variant};
pub use stage::{ProcessStats, ProposalStage, StageConfig};

/// Errors of the proposal library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("config {field}: {reason}")]
    BadConfig {
        field: &'static str,
        reason: &'static str,
    },
    #[error("input {field}: {reason}")]
    BadInput {
        field: &'static str,
        reason: &'static str,
    },
    #[error("model {path}: {field}: {reason}")]
    BadModel {
        path: PathBuf,
        field: &'static str,
        reason: &'static str,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

#[cfg(test)]
mod tests;
