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
    /// Log lines as `text` (default) or `json` (one object per line); else `PROP3D_LOG_FORMAT`.
    #[arg(long, value_name = "text|json", value_parser = prop3d_telemetry::LogFormat::parse_arg)]
    log_format: Option<prop3d_telemetry::LogFormat>,
    #[command(flatten)]
    overrides: prop3d_source::Overrides,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    prop3d_telemetry::init_with("prop3d-source", cli.log_format);
    let code = match prop3d_source::main(&cli.stage, &cli.overrides) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{}", prop3d_telemetry::chain_message(e.chain()));
            ExitCode::FAILURE
        }
    };
    prop3d_telemetry::trace::finish();
    code
}
