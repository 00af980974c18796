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
mod topic;
mod trace;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    if let Some(format) = args.log_format {
        // The stages this process starts log the same way. SAFETY: no other thread exists yet.
        unsafe { std::env::set_var(prop3d_telemetry::LOG_FORMAT_ENV, format.name()) };
    }
    prop3d_telemetry::init_with("prop3d", args.log_format);
    let code = match cli::dispatch(args) {
        Ok(code) => code,
        Err(e) => {
            // The whole chain, so that a config error names file, section and key.
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    };
    // A stage started by `prop3d run --trace` leaves its events for the supervisor's merge.
    prop3d_telemetry::trace::finish();
    code
}
