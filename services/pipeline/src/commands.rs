//! The stages' offline commands that need another stage's output, wired to [`OfflineFrames`]: the ground
//! stage's (`prop3d ground`, `ground-eval`, `train ground`) get their depth frames from the depth stage's
//! processor, the proposal stage's learning commands (`train priors|weights`) their clouds and planes from
//! the depth and ground stages' processors. Each command's `--config` (a pipeline TOML) is read once,
//! here, into [`Sections`].

use std::path::Path;

use crate::config::Sections;
use crate::offline::{OfflineFrames, PlaneSource};

fn frames(sections: &Sections) -> OfflineFrames {
    OfflineFrames::new(sections.clone(), PlaneSource::Estimate)
}

/// `prop3d ground`.
pub fn ground(a: &prop3d_ground::cli::Args) -> anyhow::Result<()> {
    let s = Sections::load(a.config.as_deref())?;
    prop3d_ground::cli::run(a, &s.ground, &mut frames(&s))
}

/// `prop3d ground-eval`: the table (markdown).
pub fn ground_eval(a: &prop3d_ground::cli::EvalArgs) -> anyhow::Result<String> {
    let s = Sections::load(a.config.as_deref())?;
    let rows = prop3d_ground::cli::eval(a, &s.ground, &mut frames(&s))?;
    Ok(prop3d_ground::cli::eval_table(&rows))
}

/// `prop3d train ground`.
pub fn train_ground(
    a: &prop3d_ground::cli::TrainArgs,
) -> anyhow::Result<prop3d_ground::cli::TrainReport> {
    let s = Sections::load(a.config.as_deref())?;
    prop3d_ground::cli::train(a, &s.ground.stage, &mut frames(&s))
}

fn proposal_frames(config: Option<&Path>) -> anyhow::Result<OfflineFrames> {
    Ok(frames(&Sections::load(config)?))
}

/// `prop3d train priors` (sigma_road from the pipeline's LIDAR-mode planes).
pub fn train_priors(a: &prop3d_proposals::train::PriorsArgs) -> anyhow::Result<()> {
    prop3d_proposals::train::train_priors(a, &mut proposal_frames(a.data.config.as_deref())?)
}

/// `prop3d train weights` (the clouds and planes of `--mode`).
pub fn train_weights(a: &prop3d_proposals::train::WeightsArgs) -> anyhow::Result<()> {
    prop3d_proposals::train::train_weights(a, &mut proposal_frames(a.data.config.as_deref())?)
}
