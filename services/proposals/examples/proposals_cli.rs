//! Development entry point for the offline commands until `prop3d` wires them:
//! `cargo run --release -p prop3d-proposals --example proposals_cli -- proposals --frame .. --out ..`.

use clap::{Parser, Subcommand};
use prop3d_proposals::{cli, train};

#[derive(Parser, Debug)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    Proposals(cli::Args),
    TrainTemplates(train::TemplatesArgs),
    TrainPriors(train::PriorsArgs),
    TrainWeights(train::WeightsArgs),
    Eval(prop3d_kitti::cli::EvalArgs),
}

fn main() -> std::process::ExitCode {
    let args = Cli::parse();
    let r = match &args.cmd {
        Cmd::Proposals(a) => cli::run(a),
        Cmd::TrainTemplates(a) => train::train_templates(a),
        Cmd::TrainPriors(a) => train::train_priors(a),
        Cmd::TrainWeights(a) => train::train_weights(a),
        Cmd::Eval(a) => prop3d_kitti::cli::run(a),
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
