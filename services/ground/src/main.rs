//! `prop3d-ground`: the ground-plane stage daemon (see `prop3d_ground::daemon`).

use std::process::ExitCode;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(
    name = "prop3d-ground",
    about = "3DOP ground-plane stage: left image + DepthFrame -> GroundPlane"
)]
struct Cli {
    #[command(flatten)]
    stage: prop3d_config::StageArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init("prop3d-ground");
    match prop3d_ground::daemon::run(&cli.stage) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
