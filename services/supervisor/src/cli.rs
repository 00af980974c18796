//! The `prop3d` command line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use prop3d_config::{InputMode, StageArgs};

/// The exit statuses of every command (docs/runbook.md, "Exit codes").
pub const EXIT_CODES: &str = "\
Exit codes:
  0  success (`run`: the source's frames were accounted for and at least one reached the sink)
  1  an error, printed with its whole chain on stderr: a config error naming file and key, a refused run
     directory or swap, a stage that failed to start, a bad input file of an offline command; and
     `run` when no frame reached the sink (every frame rejected or lost)
  2  bad command-line arguments (usage)
  3  `status` / `top` / `topic`: no pipeline is running with that bus prefix";

#[derive(Debug, Parser)]
#[command(
    name = "prop3d",
    version,
    about = "3DOP 3D object detection as a streaming service over shared memory",
    after_help = EXIT_CODES
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Log lines as `text` (default) or `json`, one object per line (tracing-subscriber's format); the
    /// stages a pipeline starts log the same way. `PROP3D_LOG_FORMAT` does the same.
    #[arg(long, global = true, value_name = "text|json", value_parser = prop3d_telemetry::LogFormat::parse_arg)]
    pub log_format: Option<prop3d_telemetry::LogFormat>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the pipeline: one process per stage, supervised (or all in one process with --in-process).
    Run(RunArgs),
    /// List the stages of a running pipeline: pids, uptime, restarts, frames.
    Status(StatusArgs),
    /// `status`, refreshed every second until Ctrl-C.
    Top(StatusArgs),
    /// Replace a running stage by a new process (same or another config) without stopping the rest:
    /// the new one starts on the same topics, and the old one stops after its in-flight frame once the
    /// new one is ready. Downstream drops the duplicate frame ids meanwhile. `swap scoring --model F`
    /// instead loads a new ONNX model inside the running scoring stage, beside the serving one.
    Swap(SwapArgs),
    /// Record a running pipeline (any --bus-prefix) into a ROS 2 bag: one .mcap file with the images,
    /// camera infos, clouds, exact calibration, ground planes, detections (vision_msgs), markers
    /// (visualization_msgs), 2D boxes (foxglove_msgs) and per-frame latencies, until SIGINT / SIGTERM
    /// or --duration; the file is finalised either way. `prop3d run --replay FILE` plays it back.
    Record(crate::record::RecordArgs),
    /// Benchmark the pipeline on this machine: the split pipeline at each of `--rates` (and the processors
    /// in one process with `--in-process`) for `--duration` seconds each; prints latency, the ledger and
    /// CPU per stage per delivered frame, and writes bench.json and plots (SVG, PNG) into `--out`.
    Bench(crate::bench::BenchArgs),
    /// Run one stage process (what `prop3d run` spawns; systemd units may use it too).
    #[command(hide = true)]
    Stage(StageCmd),
    /// KITTI detection / proposal evaluation (the official devkit's protocol).
    Eval(prop3d_kitti::cli::EvalArgs),
    /// Stereo depth on one pair (and a LIDAR cloud): KITTI disparity PNG and point cloud.
    Depth(prop3d_depth::cli::Args),
    /// Disparity accuracy (D1, density) against KITTI ground truth.
    DepthEval(prop3d_depth::cli::EvalArgs),
    /// Ground plane of one frame, in the KITTI `planes` format.
    Ground(prop3d_ground::cli::Args),
    /// Ground-plane accuracy against reference planes and the box-bottom oracle.
    GroundEval(prop3d_ground::cli::EvalArgs),
    /// 3D object proposals of a frame (or a list of frames) as KITTI result files.
    Proposals(prop3d_pipeline::proposals::Args),
    /// Detections of a frame (or a split): depth, ground, proposals and CNN scoring in one process,
    /// written as KITTI result files.
    Detect(prop3d_pipeline::detect::DetectArgs),
    /// Look at the topics of a running pipeline: `list`, `echo <topic>`, `hz <topic>` (as `ros2 topic`).
    #[command(subcommand)]
    Topic(crate::topic::TopicCmd),
    /// Pictures of frames (`<out>/<id>.png`): boxes on the left image and a bird's-eye view with the
    /// cloud, the ground plane and a range grid; detections run here, or given as KITTI result files.
    View(prop3d_pipeline::view::ViewArgs),
    /// Learn a model file under deploy/models/.
    #[command(subcommand)]
    Train(TrainCmd),
}

#[derive(Debug, Subcommand)]
pub enum TrainCmd {
    /// The road-superpixel MLP.
    Ground(prop3d_ground::cli::TrainArgs),
    /// Box templates per class (the paper's clustering).
    Templates(prop3d_proposals::train::TemplatesArgs),
    /// Height priors per class (MLE).
    Priors(prop3d_proposals::train::PriorsArgs),
    /// Energy weights by structured SVM with the 3D-IoU loss.
    Weights(prop3d_proposals::train::WeightsArgs),
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Pipeline config (deploy/config/*.toml); the embedded sample pipeline without it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run the stage libraries one after another in this process (the baseline for the IPC cost).
    #[arg(long)]
    pub in_process: bool,
    /// Prefix for every iceoryx2 service name (several pipelines on one machine).
    #[arg(long)]
    pub bus_prefix: Option<String>,
    /// Input mode (overrides `[pipeline] mode`).
    #[arg(long, value_enum)]
    pub mode: Option<InputMode>,
    /// Replay rate in frames per second, or `max` (overrides `[source] rate`).
    #[arg(long)]
    pub rate: Option<String>,
    /// Replay in a loop until stopped.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Dataset to replay (overrides `[source] dataset`).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Replay a ROS 2 bag: a `.mcap` file or a `ros2 bag record` directory (overrides `[source]`
    /// dataset and layout, and the image size of `[ground]` and `[proposals]` with the bag's camera
    /// info). Topics: `[source.mcap]`, by default /camera/{left,right}/image_rect, .../camera_info and
    /// /lidar/points. `--rate bag` keeps the bag's own pace.
    #[arg(long, conflicts_with = "dataset")]
    pub replay: Option<PathBuf>,
    /// Stop after this many frames (overrides `[source] max_frames`).
    #[arg(long)]
    pub max_frames: Option<u64>,
    /// Write KITTI result files here (overrides `[sink] output`).
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// The source publishes a frame only once the sink has the previous one or accounted for it:
    /// nothing is skipped (frame-by-frame comparisons, evaluation through the pipeline).
    #[arg(long)]
    pub lockstep: bool,
    /// Also record the run into this ROS 2 bag (.mcap), as `prop3d record` would, from a thread of
    /// the supervisor that subscribes before the first stage starts.
    #[arg(long)]
    pub output_mcap: Option<PathBuf>,
    /// Write a Chrome trace JSON of the run here at the end (open it in ui.perfetto.dev): a slice per
    /// frame per stage process, flows from source to sink, dropped and lost frames, stage internals.
    #[arg(long, value_name = "FILE", conflicts_with = "in_process")]
    pub trace: Option<PathBuf>,
    /// Pictures into DIR (overrides `[sink] viz`): `<id>.png` per frame (boxes on the image and a
    /// bird's-eye view, drawn by a painter process beside the pipeline, or after each frame with
    /// --in-process) and `latency.png` at the end.
    #[arg(long, value_name = "DIR")]
    pub viz: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct StatusArgs {
    /// The bus prefix of the pipeline to show.
    #[arg(long)]
    pub bus_prefix: Option<String>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct SwapArgs {
    /// The stage to replace (source, depth, ground, proposals, scoring, sink).
    pub stage: String,
    /// Config file the new process reads (default: the running pipeline's). Its `[stages.<stage>] exec`,
    /// if any, says what the new process is (else the built-in stage).
    #[arg(long, conflicts_with = "model")]
    pub config: Option<PathBuf>,
    /// Run this command as the new process instead of the built-in stage (an external stage,
    /// docs/wire.md): `/bin/sh -c "exec CMD"` in the current directory, with the stage's environment
    /// and `[stages.<stage>]` limits. With --config, the command reads that file. Without --exec the
    /// stage goes back to the built-in one (or to its config file's `exec`).
    #[arg(long, conflicts_with = "model")]
    pub exec: Option<String>,
    /// Scoring only: the ONNX model the running stage loads and switches to (the process stays; a
    /// model that fails to load or breaks the contract is refused and the old one keeps serving).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// The bus prefix of the running pipeline.
    #[arg(long)]
    pub bus_prefix: Option<String>,
    /// How long to wait for the swap (seconds).
    #[arg(long, default_value_t = 60.0)]
    pub timeout_s: f64,
}

#[derive(Debug, Args)]
pub struct StageCmd {
    /// source, depth, ground, proposals, scoring or sink.
    pub name: String,
    #[command(flatten)]
    pub stage: StageArgs,
}

/// The stages `prop3d stage` can run, in pipeline order.
pub const STAGES: &[&str] = &["source", "depth", "ground", "proposals", "scoring", "sink"];

/// Runs one stage in this process.
pub fn run_stage(name: &str, args: &StageArgs) -> anyhow::Result<()> {
    match name {
        "source" => prop3d_source::main(args, &prop3d_source::Overrides::default()),
        "depth" => prop3d_depth::stage::daemon::run(args, None),
        "ground" => prop3d_ground::daemon::run(args),
        "proposals" => prop3d_proposals::daemon::run(args),
        "scoring" => prop3d_scoring::daemon::run(args),
        "sink" => prop3d_sink::main(args, &prop3d_sink::Overrides::default()),
        // Not a pipeline stage: the picture painter `run --viz` starts beside the stages.
        "viz" => prop3d_sink::viz::run(args),
        other => anyhow::bail!("unknown stage {other:?} (known: {})", STAGES.join(", ")),
    }
}

pub fn dispatch(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Run(a) if a.in_process => crate::inprocess::run(&a),
        Command::Run(a) => crate::supervise::run(&a),
        Command::Bench(a) => crate::bench::run(&a),
        Command::Status(a) => crate::status::run(&a),
        Command::Top(a) => crate::status::top(&a),
        Command::Swap(a) => crate::supervise::request_swap(&a),
        Command::Record(a) => crate::record::run(&a),
        Command::Topic(t) => crate::topic::run(&t),
        Command::Stage(s) => run_stage(&s.name, &s.stage).map(|()| ExitCode::SUCCESS),
        Command::Eval(a) => prop3d_kitti::cli::run(&a).map(|()| ExitCode::SUCCESS),
        Command::Depth(a) => prop3d_depth::cli::run(&a).map(|()| ExitCode::SUCCESS),
        Command::DepthEval(a) => prop3d_depth::cli::run_eval(&a).map(|()| ExitCode::SUCCESS),
        // The offline commands that need more than one stage run through prop3d-pipeline, which composes
        // the daemons' own processors.
        Command::Ground(a) => prop3d_pipeline::commands::ground(&a).map(|()| ExitCode::SUCCESS),
        Command::GroundEval(a) => {
            print!("{}", prop3d_pipeline::commands::ground_eval(&a)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Proposals(a) => prop3d_pipeline::proposals::run(&a).map(|()| ExitCode::SUCCESS),
        Command::Detect(a) => prop3d_pipeline::detect::run(&a).map(|()| ExitCode::SUCCESS),
        Command::View(a) => prop3d_pipeline::view::run(&a).map(|()| ExitCode::SUCCESS),
        Command::Train(t) => {
            match t {
                TrainCmd::Ground(a) => {
                    let report = prop3d_pipeline::commands::train_ground(&a)?;
                    println!("{report:?}");
                }
                TrainCmd::Templates(a) => prop3d_proposals::train::train_templates(&a)?,
                TrainCmd::Priors(a) => prop3d_pipeline::commands::train_priors(&a)?,
                TrainCmd::Weights(a) => prop3d_pipeline::commands::train_weights(&a)?,
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
