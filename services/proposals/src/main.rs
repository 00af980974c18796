//! `prop3d-proposals`: the proposal stage daemon (see `prop3d_proposals::daemon`).

use std::process::ExitCode;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(
    name = "prop3d-proposals",
    about = "3DOP proposal stage: DepthFrame + GroundPlane -> ProposalSet"
)]
struct Cli {
    #[command(flatten)]
    stage: prop3d_config::StageArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init("prop3d-proposals");
    match prop3d_proposals::daemon::run(&cli.stage) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
