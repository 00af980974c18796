//! `prop3d-sink`: the end of the pipeline (see the library docs).

use std::process::ExitCode;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(
    name = "prop3d-sink",
    about = "Receive the pipeline's output, write results, report latency"
)]
struct Cli {
    #[command(flatten)]
    stage: prop3d_config::StageArgs,
    #[command(flatten)]
    overrides: prop3d_sink::Overrides,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init("prop3d-sink");
    match prop3d_sink::main(&cli.stage, &cli.overrides) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
