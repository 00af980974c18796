//! `prop3d-depth`: the depth stage daemon (see the library docs, `prop3d_depth::stage`).

use std::process::ExitCode;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(
    name = "prop3d-depth",
    about = "SGM stereo / LIDAR / hybrid depth stage"
)]
struct Cli {
    #[command(flatten)]
    stage: prop3d_config::StageArgs,
    /// Log lines as `text` (default) or `json` (one object per line); else `PROP3D_LOG_FORMAT`.
    #[arg(long, value_name = "text|json", value_parser = prop3d_telemetry::LogFormat::parse_arg)]
    log_format: Option<prop3d_telemetry::LogFormat>,
    /// Overrides the mode of the config file.
    #[arg(long, value_enum)]
    mode: Option<prop3d_depth::config::Mode>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init_with("prop3d-depth", cli.log_format);
    let code = match prop3d_depth::stage::daemon::run(&cli.stage, cli.mode) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{}", prop3d_telemetry::chain_message(e.chain()));
            ExitCode::FAILURE
        }
    };
    prop3d_telemetry::trace::finish();
    code
}
