//! prop3d-pipeline: the offline composition of the stages. `prop3d depth|ground|proposals|detect|train`
//! and `prop3d run --in-process` run KITTI frames through the processors the daemons run, on the
//! messages the daemons exchange, so that training, evaluation and the running pipeline see the same
//! clouds, planes and proposals (docs/DESIGN: "Offline = online").
//!
//! - [`config`]: the stage sections of a pipeline TOML (`[depth]`, `[ground]`, `[proposals]`,
//!   `[scoring]`), defaults as `deploy/config/default.toml`.
//! - [`frame`]: a KITTI frame read as the source publishes it (`StereoFrame`, `LidarScan`).
//! - [`compose`]: [`Pipeline`], the depth stage's `DepthProcessor` -> the ground stage's `Processor` ->
//!   the proposal stage's `Processor` -> the scoring stage's `Scorer`, on the `DepthFrame` payload as the
//!   depth daemon publishes it. The only place the stage processors are composed.
//! - [`offline`]: the frames the stages' learning and evaluation code asks for
//!   (`prop3d_ground::data::DepthFrames`, `prop3d_proposals::offline::FrameSource`), made by [`Pipeline`].
//! - The commands that need more than one stage: [`proposals`] (`prop3d proposals`), [`detect`]
//!   (`prop3d detect`), [`view`] (`prop3d view`, and the pictures of `detect --viz`), [`commands`] (`prop3d ground`, `ground-eval`, `train ground|priors|weights`).
//!
//! This crate and `prop3d-supervisor` are the only ones that may depend on stage crates
//! (docs/ARCHITECTURE.md; `tests/stage_deps.rs` enforces it).

pub mod commands;
pub mod compose;
pub mod config;
pub mod detect;
pub mod frame;
pub mod offline;
pub mod proposals;
pub mod view;

pub use compose::{Pipeline, StageTimes, Stages};
pub use config::Sections;
pub use frame::{FrameReader, Input};
pub use offline::{OfflineFrames, PlaneSource};
