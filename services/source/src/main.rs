//! `prop3d-source`: replays a KITTI-layout directory onto the bus (see the library docs).

use std::process::ExitCode;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(
    name = "prop3d-source",
    about = "Replay KITTI stereo/LIDAR frames onto the prop3d bus"
)]
struct Cli {
    #[command(flatten)]
    stage: prop3d_config::StageArgs,
    #[command(flatten)]
    overrides: prop3d_source::Overrides,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init("prop3d-source");
    match prop3d_source::main(&cli.stage, &cli.overrides) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
