//! `prop3d depth-eval` as a standalone example (same code):
//! `cargo run --release -p prop3d-depth --example depth_eval -- --split val`

use clap::Parser;

#[derive(Parser, Debug)]
struct Cli {
    #[command(flatten)]
    args: prop3d_depth::cli::EvalArgs,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    prop3d_depth::cli::run_eval(&cli.args)
}
