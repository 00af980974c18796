//! `prop3d bench`: the pipeline benchmark a user runs to judge latency and CPU on their own machine.
//!
//! For each rate it starts the real split pipeline (`prop3d run --loop --rate R`, one process per stage,
//! on a bus prefix and run directory of its own), lets it run for the duration, and stops it with
//! SIGTERM. With `--in-process` it adds one run of the same processors in one process (`prop3d run
//! --in-process`), which is sequential, so at the maximum rate. What it measures:
//! - from the sink's per-frame lines (read as they arrive): end-to-end latency, each stage's busy time
//!   (published - received stamps) and the hops between stages (transport plus queueing behind a busy
//!   stage);
//! - from the sink's last ledger line: published, received, skipped, lost, rejected;
//! - from `/proc/<pid>/stat` (utime + stime) of every stage process, sampled every second: CPU per
//!   stage, per delivered frame over the window from the first delivered frame to the stop (so that
//!   start-up, such as loading the ONNX model, is not charged to frames).
//!
//! It prints a table per run and writes `bench.json` and two plots per run, SVG and PNG (end-to-end latency over
//! time, CPU per stage over time) into `--out`. It asserts no time: the numbers are for the user to read.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use prop3d_config::InputMode;
use prop3d_kitti::eval::svg::{Plot, Series};
use serde::Serialize;

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Pipeline config (deploy/config/*.toml); the embedded sample pipeline without it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Dataset to replay (overrides `[source] dataset`).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Input mode (overrides `[pipeline] mode`).
    #[arg(long, value_enum)]
    pub mode: Option<InputMode>,
    /// Input rates of the split runs, in frames per second or `max`, comma-separated; `none` for no
    /// split run (with --in-process).
    #[arg(long, default_value = "3,5,10,max", value_delimiter = ',')]
    pub rates: Vec<String>,
    /// Seconds per run.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Also run the processors in one process (sequential, so at the maximum rate).
    #[arg(long)]
    pub in_process: bool,
    /// Directory for bench.json and the plots.
    #[arg(long, default_value = "bench-out")]
    pub out: PathBuf,
    /// The `prop3d` executable whose pipeline is measured (default: this one), to compare an older
    /// build side by side in the same minutes.
    #[arg(long)]
    pub bin: Option<PathBuf>,
    /// A name for this set of runs (in the JSON and the plot titles), e.g. the build or the machine.
    #[arg(long, default_value = "")]
    pub label: String,
}

/// Percentiles of one quantity, in milliseconds.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Stats {
    pub n: usize,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Stats {
    fn of(v: &[f64]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let q = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize];
        Self {
            n: s.len(),
            p50: q(0.5),
            p99: q(0.99),
            max: s[s.len() - 1],
        }
    }
}

/// One stage process of a run.
#[derive(Debug, Clone, Serialize)]
pub struct StageResult {
    pub name: String,
    /// Busy time per delivered frame (received -> published stamps), ms.
    pub busy_ms: Stats,
    /// CPU (utime + stime) over the window, per delivered frame, core-ms.
    pub cpu_ms_per_frame: f64,
    /// CPU over the window, core-ms.
    pub cpu_ms: f64,
}

/// The ledger's counts, from the sink's last `frames:` line.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Ledger {
    pub published: u64,
    pub received: u64,
    pub skipped: u64,
    pub lost: u64,
    pub rejected: u64,
}

/// One run.
#[derive(Debug, Clone, Serialize)]
pub struct RunResult {
    /// `split` or `in-process`.
    pub kind: String,
    /// The requested input rate (`3`, `10`, `max`).
    pub rate: String,
    pub duration_s: f64,
    /// From the first delivered frame to the stop: the window of the CPU and delivered-rate figures.
    pub window_s: f64,
    /// Published frames per second (ledger), over the whole run.
    pub rate_in_hz: f64,
    /// Delivered frames per second over the window.
    pub delivered_hz: f64,
    pub delivered_in_window: u64,
    pub ledger: Ledger,
    pub e2e_ms: Stats,
    /// Sum of the hops of a frame (transport and queueing), ms.
    pub hops_ms: Stats,
    pub hops_per_frame: usize,
    pub stages: Vec<StageResult>,
    /// All stage processes (and the supervisor), per delivered frame.
    pub cpu_ms_per_frame: f64,
    /// The same without the source (a replay decodes PNG files; a camera driver does not).
    pub cpu_ms_per_frame_without_source: f64,
    /// (seconds since start, e2e ms) of every delivered frame.
    pub e2e_timeline: Vec<(f64, f64)>,
    /// (seconds since start, CPU % of one core) per stage, per one-second sample.
    pub cpu_timeline: Vec<(String, Vec<(f64, f64)>)>,
}

/// The whole bench.
#[derive(Debug, Serialize)]
pub struct BenchReport {
    pub label: String,
    pub machine: String,
    pub nproc: usize,
    pub config: String,
    pub runs: Vec<RunResult>,
}

/// One delivered frame, as the sink (or the in-process runner) printed it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameLine {
    pub e2e_ms: f64,
    /// (stage, busy ms) in pipeline order.
    pub stages: Vec<(String, f64)>,
    pub hops_ms: Option<f64>,
}

/// Parses `frame <id>  e2e <ms> ms | <stage> <ms> ... [| ipc <ms> ms]`.
pub fn parse_frame_line(line: &str) -> Option<FrameLine> {
    let rest = line.strip_prefix("frame ")?;
    let mut parts = rest.split('|');
    let head = parts.next()?;
    let e2e_ms = head
        .split_whitespace()
        .skip_while(|w| *w != "e2e")
        .nth(1)?
        .parse()
        .ok()?;
    let mut out = FrameLine {
        e2e_ms,
        ..FrameLine::default()
    };
    if let Some(stages) = parts.next() {
        let w: Vec<&str> = stages.split_whitespace().collect();
        for pair in w.chunks(2) {
            if let [name, v] = pair {
                out.stages.push(((*name).to_string(), v.parse().ok()?));
            }
        }
    }
    if let Some(ipc) = parts.next() {
        out.hops_ms = ipc.split_whitespace().nth(1).and_then(|v| v.parse().ok());
    }
    Some(out)
}

/// Parses the ledger line `frames: published P, received R, skipped S, lost L, rejected J ...`.
pub fn parse_ledger_line(line: &str) -> Option<Ledger> {
    let rest = line.strip_prefix("frames: ")?;
    let mut l = Ledger::default();
    for item in rest.split(',') {
        let mut w = item.split_whitespace();
        let (Some(k), Some(v)) = (w.next(), w.next()) else {
            continue;
        };
        let Ok(v) = v.parse::<u64>() else {
            continue;
        };
        match k {
            "published" => l.published = v,
            "received" => l.received = v,
            "skipped" => l.skipped = v,
            "lost" => l.lost = v,
            "rejected" => l.rejected = v,
            _ => {}
        }
    }
    Some(l)
}

/// What the reader thread collects.
#[derive(Debug, Default)]
struct Collected {
    frames: Vec<(f64, FrameLine)>,
    ledger: Option<Ledger>,
    first_frame: Option<Instant>,
}

/// utime + stime of a process, in clock ticks.
fn cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may contain spaces: count from after it.
    let after = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = after.split_whitespace().collect();
    // Fields 14 and 15 of the whole line are 12 and 13 after the name (state is field 3).
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

fn parent_of(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = &stat[stat.rfind(')')? + 2..];
    after.split_whitespace().nth(1)?.parse().ok()
}

/// The stage name of a process: `prop3d stage <name> ...`, else its command name.
fn stage_name(pid: u32) -> String {
    let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
    let args: Vec<String> = cmdline
        .split(|b| *b == 0)
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect();
    if args.get(1).map(String::as_str) == Some("stage")
        && let Some(n) = args.get(2)
    {
        return n.clone();
    }
    std::fs::read_to_string(format!("/proc/{pid}/comm"))
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| format!("pid {pid}"))
}

/// The processes of a run: the child itself and its children.
fn processes(root: u32) -> Vec<(u32, String)> {
    let mut out = vec![(root, String::new())];
    if let Ok(dir) = std::fs::read_dir("/proc") {
        for e in dir.flatten() {
            let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
                continue;
            };
            if parent_of(pid) == Some(root) {
                out.push((pid, stage_name(pid)));
            }
        }
    }
    out
}

/// Cumulative CPU per process name at one instant.
#[derive(Debug, Clone)]
struct CpuSample {
    t: f64,
    ticks: Vec<(String, u64)>,
}

fn sample_cpu(root: u32, root_name: &str, t0: Instant) -> CpuSample {
    let ticks = processes(root)
        .into_iter()
        .filter_map(|(pid, name)| {
            let name = if pid == root {
                root_name.to_string()
            } else {
                name
            };
            cpu_ticks(pid).map(|t| (name, t))
        })
        .collect();
    CpuSample {
        t: t0.elapsed().as_secs_f64(),
        ticks,
    }
}

fn ticks_of(s: &CpuSample, name: &str) -> u64 {
    s.ticks
        .iter()
        .filter(|(n, _)| n == name)
        .map(|(_, t)| t)
        .sum()
}

fn clock_ticks_per_s() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if hz > 0 { hz as f64 } else { 100.0 }
}

fn spawn_run(
    a: &BenchArgs,
    rate: &str,
    in_process: bool,
    tag: &str,
    run_dir: &Path,
    log: &Path,
) -> anyhow::Result<Child> {
    let exe = match &a.bin {
        Some(b) => b.clone(),
        None => std::env::current_exe().context("locating the prop3d executable")?,
    };
    let mut cmd = Command::new(exe);
    cmd.arg("run").arg("--loop");
    if in_process {
        cmd.arg("--in-process").arg("--max-frames").arg("1000000");
    } else {
        cmd.arg("--rate").arg(rate).arg("--bus-prefix").arg(tag);
    }
    if let Some(c) = &a.config {
        cmd.arg("--config").arg(c);
    }
    if let Some(d) = &a.dataset {
        cmd.arg("--dataset").arg(d);
    }
    if let Some(m) = a.mode {
        cmd.arg("--mode").arg(
            clap::ValueEnum::to_possible_value(&m)
                .map(|v| v.get_name().to_string())
                .unwrap_or_default(),
        );
    }
    let log = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    cmd.env("PROP3D_RUN_DIR", run_dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(log);
    cmd.spawn().context("starting `prop3d run`")
}

fn run_one(a: &BenchArgs, rate: &str, in_process: bool, index: usize) -> anyhow::Result<RunResult> {
    let tag = format!("bench-{}-{index}", std::process::id());
    let run_dir = std::env::temp_dir().join(&tag);
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let t0 = Instant::now();
    let kind = if in_process { "in-process" } else { "split" };
    let log = a.out.join(format!("{kind}-{rate}.log"));
    let mut child = spawn_run(a, rate, in_process, &tag, &run_dir, &log)?;
    let stdout = child.stdout.take().context("the run's stdout")?;
    let collected = Arc::new(Mutex::new(Collected::default()));
    let reader = {
        let collected = Arc::clone(&collected);
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                let now = Instant::now();
                let mut c = collected.lock().unwrap_or_else(|e| e.into_inner());
                if let Some(f) = parse_frame_line(&line) {
                    c.first_frame.get_or_insert(now);
                    c.frames.push((now.duration_since(t0).as_secs_f64(), f));
                } else if let Some(l) = parse_ledger_line(&line) {
                    c.ledger = Some(l);
                }
            }
        })
    };
    let root = child.id();
    let root_name = if in_process {
        "in-process"
    } else {
        "supervisor"
    };
    let mut samples = Vec::new();
    let mut window_start: Option<CpuSample> = None;
    let end = t0 + Duration::from_secs_f64(a.duration);
    while Instant::now() < end {
        std::thread::sleep(
            Duration::from_millis(200).min(end.saturating_duration_since(Instant::now())),
        );
        if let Some(status) = child.try_wait()? {
            anyhow::bail!(
                "`prop3d run` ended early ({status}); its log is {}",
                log.display()
            );
        }
        let have_frame = collected
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .first_frame
            .is_some();
        if have_frame && window_start.is_none() {
            window_start = Some(sample_cpu(root, root_name, t0));
        }
        if samples
            .last()
            .is_none_or(|s: &CpuSample| t0.elapsed().as_secs_f64() - s.t >= 1.0)
        {
            samples.push(sample_cpu(root, root_name, t0));
        }
    }
    let last = sample_cpu(root, root_name, t0);
    samples.push(last.clone());
    // SAFETY: kill has no memory preconditions; the pid is our child, not yet reaped.
    unsafe { libc::kill(root as i32, libc::SIGTERM) };
    let status = child.wait()?;
    reader.join().ok();
    let _ = std::fs::remove_dir_all(&run_dir);
    if !in_process && !status.success() {
        tracing::warn!("`prop3d run` exited with {status} after SIGTERM");
    }
    let c = std::mem::take(&mut *collected.lock().unwrap_or_else(|e| e.into_inner()));
    let start = window_start.unwrap_or_else(|| last.clone());
    let window_s = (last.t - start.t).max(1e-9);
    let delivered_in_window = c
        .frames
        .iter()
        .filter(|(t, _)| *t >= start.t && *t <= last.t)
        .count() as u64;
    let per = |ms: f64| {
        if delivered_in_window > 0 {
            ms / delivered_in_window as f64
        } else {
            0.0
        }
    };
    let hz = clock_ticks_per_s();
    let mut names: Vec<String> = last.ticks.iter().map(|(n, _)| n.clone()).collect();
    names.dedup();
    let mut stages = Vec::new();
    let (mut total, mut source) = (0.0, 0.0);
    for name in &names {
        let cpu_ms =
            (ticks_of(&last, name).saturating_sub(ticks_of(&start, name))) as f64 * 1000.0 / hz;
        total += cpu_ms;
        if name == "source" {
            source = cpu_ms;
        }
        let busy: Vec<f64> = c
            .frames
            .iter()
            .filter_map(|(_, f)| f.stages.iter().find(|(n, _)| n == name).map(|(_, v)| *v))
            .collect();
        stages.push(StageResult {
            name: name.clone(),
            busy_ms: Stats::of(&busy),
            cpu_ms_per_frame: per(cpu_ms),
            cpu_ms,
        });
    }
    // In-process: one process runs every stage; its busy times come from its own per-frame line.
    if in_process && let Some((_, f)) = c.frames.first() {
        for (name, _) in &f.stages {
            let busy: Vec<f64> = c
                .frames
                .iter()
                .filter_map(|(_, f)| f.stages.iter().find(|(n, _)| n == name).map(|(_, v)| *v))
                .collect();
            stages.push(StageResult {
                name: name.clone(),
                busy_ms: Stats::of(&busy),
                cpu_ms_per_frame: f64::NAN,
                cpu_ms: f64::NAN,
            });
        }
    }
    let cpu_timeline = names
        .iter()
        .map(|name| {
            let pts = samples
                .windows(2)
                .map(|w| {
                    let dt = (w[1].t - w[0].t).max(1e-9);
                    let d = ticks_of(&w[1], name).saturating_sub(ticks_of(&w[0], name)) as f64 / hz;
                    (w[1].t, 100.0 * d / dt)
                })
                .collect();
            (name.clone(), pts)
        })
        .collect();
    let ledger = c.ledger.unwrap_or(Ledger {
        published: c.frames.len() as u64,
        received: c.frames.len() as u64,
        ..Ledger::default()
    });
    let e2e: Vec<f64> = c.frames.iter().map(|(_, f)| f.e2e_ms).collect();
    let hops: Vec<f64> = c.frames.iter().filter_map(|(_, f)| f.hops_ms).collect();
    let hops_per_frame = c.frames.first().map_or(0, |(_, f)| f.stages.len());
    Ok(RunResult {
        kind: kind.into(),
        rate: if in_process {
            "max".into()
        } else {
            rate.to_string()
        },
        duration_s: a.duration,
        window_s,
        rate_in_hz: ledger.published as f64 / a.duration,
        delivered_hz: delivered_in_window as f64 / window_s,
        delivered_in_window,
        ledger,
        e2e_ms: Stats::of(&e2e),
        hops_ms: Stats::of(&hops),
        hops_per_frame,
        stages,
        cpu_ms_per_frame: per(total),
        cpu_ms_per_frame_without_source: per(total - source),
        e2e_timeline: c.frames.iter().map(|(t, f)| (*t, f.e2e_ms)).collect(),
        cpu_timeline,
    })
}

/// The run's table, as printed.
pub fn format_run(r: &RunResult) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let l = r.ledger;
    let _ = writeln!(
        s,
        "== {} at rate {}: {:.1} s, in {:.2} Hz, delivered {:.2} Hz ({} in the {:.1} s window)",
        r.kind,
        r.rate,
        r.duration_s,
        r.rate_in_hz,
        r.delivered_hz,
        r.delivered_in_window,
        r.window_s
    );
    let _ = writeln!(
        s,
        "   ledger: published {}, received {}, skipped {}, lost {}, rejected {}",
        l.published, l.received, l.skipped, l.lost, l.rejected
    );
    let _ = writeln!(
        s,
        "   e2e ms: p50 {:.1}, p99 {:.1}, max {:.1} (n {}); hops ({} per frame, transport + queueing) p50 {:.2}, p99 {:.2} ms",
        r.e2e_ms.p50,
        r.e2e_ms.p99,
        r.e2e_ms.max,
        r.e2e_ms.n,
        r.hops_per_frame,
        r.hops_ms.p50,
        r.hops_ms.p99
    );
    let _ = writeln!(
        s,
        "   {:<12} {:>10} {:>10} {:>16}",
        "process", "busy p50", "busy p99", "core-ms/frame"
    );
    for st in &r.stages {
        let cpu = if st.cpu_ms_per_frame.is_finite() {
            format!("{:.1}", st.cpu_ms_per_frame)
        } else {
            "-".into()
        };
        let (p50, p99) = if st.busy_ms.n > 0 {
            (
                format!("{:.1}", st.busy_ms.p50),
                format!("{:.1}", st.busy_ms.p99),
            )
        } else {
            ("-".into(), "-".into())
        };
        let _ = writeln!(s, "   {:<12} {:>10} {:>10} {:>16}", st.name, p50, p99, cpu);
    }
    let _ = writeln!(
        s,
        "   CPU per delivered frame: {:.1} core-ms, {:.1} without the source (PNG decoding of the replay)",
        r.cpu_ms_per_frame, r.cpu_ms_per_frame_without_source
    );
    s
}

fn plots(r: &RunResult, label: &str) -> (Plot, Plot) {
    let title = |what: &str| {
        let l = if label.is_empty() {
            String::new()
        } else {
            format!("{label}: ")
        };
        format!("{l}{what}, {} at rate {}", r.kind, r.rate)
    };
    let t_max = r.duration_s.max(1.0);
    let y_max = r.e2e_timeline.iter().map(|(_, v)| *v).fold(10.0, f64::max) * 1.1;
    let latency = Plot {
        title: title("end-to-end latency"),
        x_label: "time since start (s)".into(),
        y_label: "e2e (ms)".into(),
        x_range: (0.0, t_max),
        y_range: (0.0, y_max),
        log_x: false,
        legend_bottom: false,
        series: vec![Series {
            name: "per delivered frame".into(),
            points: r.e2e_timeline.clone(),
        }],
    };
    let c_max = r
        .cpu_timeline
        .iter()
        .flat_map(|(_, p)| p.iter().map(|(_, v)| *v))
        .fold(10.0, f64::max)
        * 1.1;
    let cpu = Plot {
        title: title("CPU per process"),
        x_label: "time since start (s)".into(),
        y_label: "CPU (% of one core)".into(),
        x_range: (0.0, t_max),
        y_range: (0.0, c_max),
        log_x: false,
        legend_bottom: false,
        series: r
            .cpu_timeline
            .iter()
            .map(|(n, p)| Series {
                name: n.clone(),
                points: p.clone(),
            })
            .collect(),
    };
    (latency, cpu)
}

fn machine() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

pub fn run(a: &BenchArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        a.duration > 0.0,
        "--duration must be positive, got {}",
        a.duration
    );
    let rates: Vec<&str> = a
        .rates
        .iter()
        .map(|r| r.trim())
        .filter(|r| !r.is_empty() && *r != "none")
        .collect();
    for r in &rates {
        anyhow::ensure!(
            *r == "max" || r.parse::<f64>().is_ok_and(|v| v > 0.0 && v.is_finite()),
            "--rates: {r:?} is neither a positive number of frames per second nor `max`"
        );
    }
    anyhow::ensure!(
        !rates.is_empty() || a.in_process,
        "nothing to run: --rates is empty and --in-process is not given"
    );
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut runs = Vec::new();
    let plan: Vec<(&str, bool)> = rates
        .iter()
        .map(|r| (*r, false))
        .chain(a.in_process.then_some(("max", true)))
        .collect();
    for (i, (rate, in_process)) in plan.into_iter().enumerate() {
        let r = run_one(a, rate, in_process, i)?;
        print!("{}", format_run(&r));
        let (lat, cpu) = plots(&r, &a.label);
        let stem = format!("{}-{}", r.kind, r.rate);
        for (p, what) in [(lat, "latency"), (cpu, "cpu")] {
            let path = a.out.join(format!("{stem}-{what}.svg"));
            std::fs::write(&path, p.to_svg())
                .with_context(|| format!("writing {}", path.display()))?;
            p.write_png(&path.with_extension("png"))?;
        }
        runs.push(r);
    }
    let report = BenchReport {
        label: a.label.clone(),
        machine: machine(),
        nproc: std::thread::available_parallelism().map_or(1, |n| n.get()),
        config: a
            .config
            .as_ref()
            .map_or("<embedded default>".into(), |p| p.display().to_string()),
        runs,
    };
    let path = a.out.join("bench.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!("wrote {} and the plots beside it", path.display());
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_sinks_frame_line() {
        let f = parse_frame_line(
            "frame 000107  e2e  123.456 ms | source 1.500 depth 50.250 scoring 40.000 | ipc 0.750 ms",
        )
        .expect("a frame line");
        assert_eq!(f.e2e_ms, 123.456);
        assert_eq!(
            f.stages,
            vec![
                ("source".to_string(), 1.5),
                ("depth".to_string(), 50.25),
                ("scoring".to_string(), 40.0)
            ]
        );
        assert_eq!(f.hops_ms, Some(0.75));
    }

    #[test]
    fn parses_the_in_process_frame_line() {
        let f = parse_frame_line("frame 000001  e2e   90.000 ms | source 2.000 depth 30.000")
            .expect("a frame line");
        assert_eq!(f.e2e_ms, 90.0);
        assert_eq!(f.stages.len(), 2);
        assert_eq!(f.hops_ms, None);
        assert!(parse_frame_line("frames: published 3").is_none());
    }

    #[test]
    fn parses_the_ledger_line() {
        let l = parse_ledger_line(
            "frames: published 92, received 24, skipped 63, lost 0, rejected 0, in flight 5 (by source frame)",
        )
        .expect("a ledger line with frames in flight");
        assert_eq!((l.published, l.received, l.skipped), (92, 24, 63));
        let l = parse_ledger_line(
            "frames: published 10, received 7, skipped 2, lost 0, rejected 1, in flight 0 (by source frame, across restarts)",
        )
        .expect("a ledger line");
        assert_eq!(
            (l.published, l.received, l.skipped, l.lost, l.rejected),
            (10, 7, 2, 0, 1)
        );
    }

    #[test]
    fn percentiles() {
        let s = Stats::of(&[5.0, 1.0, 3.0, 2.0, 4.0]);
        assert_eq!((s.n, s.p50, s.max), (5, 3.0, 5.0));
        assert_eq!(Stats::of(&[]).n, 0);
    }
}
