//! The ground stage's offline commands without the `prop3d` binary (for development and docs):
//! `cargo run --release -p prop3d-ground --example ground_cli -- {ground|train|eval} ...`.

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// `prop3d ground`.
    Ground(prop3d_ground::cli::Args),
    /// `prop3d train ground`.
    Train(prop3d_ground::cli::TrainArgs),
    /// The ground-plane evaluation.
    Eval(prop3d_ground::cli::EvalArgs),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Ground(a) => prop3d_ground::cli::run(&a),
        Cmd::Train(a) => prop3d_ground::cli::train(&a).map(|_| ()),
        Cmd::Eval(a) => prop3d_ground::cli::eval(&a)
            .map(|rows| print!("{}", prop3d_ground::cli::eval_table(&rows))),
    }
}
