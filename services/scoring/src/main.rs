//! `prop3d-scoring`: the CNN scoring stage daemon (see `prop3d_scoring::daemon`).

use std::process::ExitCode;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(
    name = "prop3d-scoring",
    about = "CNN scoring stage: StereoFrame + ProposalSet -> DetectionSet"
)]
struct Cli {
    #[command(flatten)]
    stage: prop3d_config::StageArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init("prop3d-scoring");
    match prop3d_scoring::daemon::run(&cli.stage) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
