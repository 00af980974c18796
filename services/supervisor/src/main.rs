//! `prop3d`: the supervisor of the pipeline processes, and the offline tools. See `cli.rs`.

use std::process::ExitCode;

use clap::Parser;

mod bench;
mod cli;
mod compat;
mod inprocess;
mod record;
mod replay;
mod status;
mod supervise;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    prop3d_telemetry::init("prop3d");
    match cli::dispatch(args) {
        Ok(code) => code,
        Err(e) => {
            // The whole chain, so that a config error names file, section and key.
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
