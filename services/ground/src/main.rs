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
    /// Log lines as `text` (default) or `json` (one object per line); else `PROP3D_LOG_FORMAT`.
    #[arg(long, value_name = "text|json", value_parser = prop3d_telemetry::LogFormat::parse_arg)]
    log_format: Option<prop3d_telemetry::LogFormat>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init_with("prop3d-ground", cli.log_format);
    let code = match prop3d_ground::daemon::run(&cli.stage) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{}", prop3d_telemetry::chain_message(e.chain()));
            ExitCode::FAILURE
        }
    };
    prop3d_telemetry::trace::finish();
    code
}
