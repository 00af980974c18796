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
    /// Log lines as `text` (default) or `json` (one object per line); else `PROP3D_LOG_FORMAT`.
    #[arg(long, value_name = "text|json", value_parser = prop3d_telemetry::LogFormat::parse_arg)]
    log_format: Option<prop3d_telemetry::LogFormat>,
    #[command(flatten)]
    overrides: prop3d_sink::Overrides,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init_with("prop3d-sink", cli.log_format);
    let code = match prop3d_sink::main(&cli.stage, &cli.overrides) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{}", prop3d_telemetry::chain_message(e.chain()));
            ExitCode::FAILURE
        }
    };
    prop3d_telemetry::trace::finish();
    code
}
