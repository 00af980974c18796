//! `prop3d eval` without the supervisor binary: `cargo run -p prop3d-kitti --example eval -- --labels ..`.

use clap::Parser;

#[derive(Parser, Debug)]
struct Cli {
    #[command(flatten)]
    args: prop3d_kitti::cli::EvalArgs,
}

fn main() -> std::process::ExitCode {
    match prop3d_kitti::cli::run(&Cli::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
