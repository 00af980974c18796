//! prop3d-sink: the end of the pipeline.
//!
//! It subscribes to the last topic of the configured pipeline, writes KITTI-format result files for
//! proposals and detections when given an output directory, and prints a latency report: one line per
//! frame, and a summary table (end-to-end and per stage: p50, p99, max; frames published, received,
//! skipped, lost) every `summary_every_s` and at exit. The counters of the other stages come from the
//! telemetry topic.
//!
//! The report is the sink's product, written to stdout; logs go to stderr through `tracing`.
//!
//! Depends on: prop3d-frames, prop3d-bus, prop3d-config, prop3d-telemetry.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use prop3d_bus::{Bus, Received, Sub, Topic};
use prop3d_config::{ConfigFile, InputMode, PipelineSection, StageArgs};
use prop3d_frames::{
    Detection, DetectionSet, FrameHeader, Message, ObjectClass, Proposal, ProposalSet, StageId,
    StageStats, StatsMsg, now_ns,
};
use prop3d_frames::{LedgerCounts, LedgerEntry, LedgerKind, LedgerMsg};
use prop3d_stage::StatsReporter;
use prop3d_telemetry::{LatencyRecorder, Summary};

pub mod ledger;
pub mod viz;
pub use ledger::Ledger;

/// `[sink]` of a pipeline file.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SinkConfig {
    /// Directory for KITTI result files (`<sample id>.txt`); none when absent.
    pub output: Option<PathBuf>,
    /// The topic to end on: `auto` (the output of the last stage in `[pipeline] stages`) or a stage
    /// name: source, depth, ground, proposals, scoring.
    pub input: String,
    /// Print one line per frame.
    pub per_frame: bool,
    /// Print the summary table this often (seconds; 0 = only at exit).
    pub summary_every_s: f64,
    /// Pictures: the sink writes `latency.png` (latency over time) here at the end of the run, and
    /// `prop3d run` starts the painter (`viz`), which draws every frame it gets as `<id>.png`.
    pub viz: Option<PathBuf>,
}

impl Default for SinkConfig {
    fn default() -> Self {
        Self {
            output: None,
            input: "auto".into(),
            per_frame: true,
            summary_every_s: 10.0,
            viz: None,
        }
    }
}

/// Command-line overrides.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Overrides {
    /// Write KITTI result files here.
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Topic to end on (auto, source, depth, ground, proposals, scoring).
    #[arg(long)]
    pub input: Option<String>,
    /// Exit after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
}

/// Which topic the sink ends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    Stereo,
    Lidar,
    Depth,
    Ground,
    Proposals,
    Detections,
}

impl Input {
    /// Resolves `input` against the pipeline.
    pub fn resolve(input: &str, pipeline: &PipelineSection) -> Option<Self> {
        let stage = if input == "auto" {
            pipeline
                .stages
                .iter()
                .rev()
                .find(|s| s.as_str() != "sink")
                .map(String::as_str)
                .unwrap_or("source")
        } else {
            input
        };
        Some(match stage {
            "source" if pipeline.mode == InputMode::Lidar => Input::Lidar,
            "source" => Input::Stereo,
            "depth" => Input::Depth,
            "ground" => Input::Ground,
            "proposals" => Input::Proposals,
            "scoring" => Input::Detections,
            _ => return None,
        })
    }
}

const SLOTS: usize = 16;
const WINDOW: usize = 1 << 16;

/// Latency and counters, allocated once.
#[derive(Debug)]
pub struct Report {
    e2e: LatencyRecorder,
    hops: LatencyRecorder,
    stages: [LatencyRecorder; 6],
    stage_seen: [bool; 6],
    /// Latest telemetry per (stage, pid).
    telemetry: [Option<StageStats>; SLOTS],
    received: u64,
    line: String,
    /// Every source frame's fate.
    pub ledger: Ledger,
    /// Per frame, when `[sink] viz` asks for the latency plot: sensor time, end-to-end and each stage's
    /// busy time (ns), in arrival order; allocated once, bounded.
    timeline: Option<Vec<TimelineRow>>,
}

/// One frame of the latency timeline: sensor time, end-to-end, busy time per stage (ns; 0: not seen).
type TimelineRow = (u64, u64, [u64; 6]);

/// Frames the latency timeline keeps (a longer run plots its first ones).
pub const TIMELINE_FRAMES: usize = 1 << 16;

impl Default for Report {
    fn default() -> Self {
        Self::new()
    }
}

impl Report {
    pub fn new() -> Self {
        Self {
            e2e: LatencyRecorder::new(WINDOW),
            hops: LatencyRecorder::new(WINDOW),
            stages: std::array::from_fn(|_| LatencyRecorder::new(WINDOW)),
            stage_seen: [false; 6],
            telemetry: [None; SLOTS],
            received: 0,
            line: String::with_capacity(512),
            ledger: Ledger::in_memory(),
            timeline: None,
        }
    }

    /// Keeps each frame's latencies from now on, for [`Report::latency_chart`].
    pub fn keep_timeline(&mut self) {
        self.timeline = Some(Vec::with_capacity(TIMELINE_FRAMES));
    }

    /// Latency over time (end-to-end and each stage seen), from [`Report::keep_timeline`] on.
    pub fn latency_chart(&self, title: &str) -> Option<prop3d_viz::Chart> {
        let rows = self.timeline.as_ref().filter(|t| !t.is_empty())?;
        let t0 = rows.iter().map(|r| r.0).min().unwrap_or(0);
        let secs = |t: u64| t.saturating_sub(t0) as f64 / 1e9;
        let ms = |ns: u64| ns as f64 / 1e6;
        let mut series = vec![prop3d_viz::ChartSeries {
            name: "end-to-end".into(),
            points: rows.iter().map(|r| (secs(r.0), ms(r.1))).collect(),
        }];
        for (k, stage) in StageId::ALL.iter().enumerate() {
            if self.stage_seen[k] {
                series.push(prop3d_viz::ChartSeries {
                    name: stage.name().into(),
                    points: rows
                        .iter()
                        .filter(|r| r.2[k] > 0)
                        .map(|r| (secs(r.0), ms(r.2[k])))
                        .collect(),
                });
            }
        }
        Some(prop3d_viz::latency_chart(title, series))
    }

    /// Frames received.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Records a frame and returns its one-line report.
    pub fn record(&mut self, frame: &FrameHeader, received_ns: u64) -> &str {
        self.received += 1;
        let e2e = received_ns.saturating_sub(frame.sensor_ts_ns);
        self.e2e.record(e2e);
        let stamps = frame.stamps();
        let mut hops = 0u64;
        let mut busy_by_stage = [0u64; 6];
        self.line.clear();
        let id = if frame.sample_id == FrameHeader::LIVE {
            frame.frame_id
        } else {
            frame.sample_id
        };
        let _ = write!(
            self.line,
            "frame {id:06}  e2e {:8.3} ms |",
            e2e as f64 / 1e6
        );
        for (i, s) in stamps.iter().enumerate() {
            let busy = s.published_ns.saturating_sub(s.received_ns);
            if let Some(stage) = StageId::from_u32(s.stage) {
                let k = stage as usize - 1;
                self.stages[k].record(busy);
                self.stage_seen[k] = true;
                busy_by_stage[k] = busy.max(1);
                let _ = write!(self.line, " {} {:.3}", stage.name(), busy as f64 / 1e6);
            }
            let next_received = stamps.get(i + 1).map_or(received_ns, |n| n.received_ns);
            hops += next_received.saturating_sub(s.published_ns);
        }
        self.hops.record(hops);
        if let Some(t) = self.timeline.as_mut()
            && t.len() < t.capacity()
        {
            t.push((frame.sensor_ts_ns, e2e, busy_by_stage));
        }
        let _ = write!(self.line, " | ipc {:.3} ms", hops as f64 / 1e6);
        &self.line
    }

    /// Keeps the newest telemetry of each stage process.
    pub fn absorb_telemetry(&mut self, s: &StageStats) {
        let slot = self
            .telemetry
            .iter()
            .position(|t| t.is_some_and(|t| t.stage == s.stage && t.pid == s.pid))
            .or_else(|| self.telemetry.iter().position(Option::is_none))
            .or_else(|| {
                // Full: replace the stalest entry.
                self.telemetry
                    .iter()
                    .enumerate()
                    .min_by_key(|(_, t)| t.map_or(0, |t| t.updated_ns))
                    .map(|(i, _)| i)
            });
        if let Some(i) = slot {
            self.telemetry[i] = Some(*s);
        }
    }

    /// The summary table, ending in the ledger's line
    /// `frames: published P, received R, skipped S, lost L, rejected J` (scripts read it).
    pub fn summary(&self, ledger: &LedgerCounts) -> String {
        let mut out = String::with_capacity(2048);
        let row = |out: &mut String, name: &str, s: Summary| {
            let _ = writeln!(
                out,
                "  {name:<22} {:>7} {:>10.3} {:>10.3} {:>10.3}",
                s.count, s.p50_ms, s.p99_ms, s.max_ms
            );
        };
        let _ = writeln!(out, "latency summary (ms)");
        let _ = writeln!(
            out,
            "  {:<22} {:>7} {:>10} {:>10} {:>10}",
            "", "frames", "p50", "p99", "max"
        );
        row(&mut out, "end-to-end", self.e2e.summary());
        for (k, r) in self.stages.iter().enumerate() {
            if self.stage_seen[k] {
                let name = StageId::ALL[k].name();
                row(&mut out, &format!("stage {name}"), r.summary());
            }
        }
        row(&mut out, "ipc hops (sum)", self.hops.summary());
        let l = ledger;
        let _ = write!(
            out,
            "frames: published {}, received {}, skipped {}, lost {}, rejected {}",
            l.published, l.received, l.skipped, l.lost, l.rejected
        );
        if l.in_flight > 0 {
            let _ = write!(out, ", in flight {}", l.in_flight);
        }
        let _ = writeln!(out, " (by source frame, across restarts)");
        out
    }
}

/// Formats a message's boxes as KITTI result lines.
type RowWriter<M> = fn(&[<M as Message>::Elem], &mut String);

/// Writes KITTI result lines for a set of boxes.
trait ResultRows: Message {
    fn write_rows(payload: &[Self::Elem], out: &mut String);
}

/// One box as a KITTI result row.
struct Row<'a> {
    class: u32,
    bbox: &'a [f32; 4],
    size: &'a [f32; 3],
    loc: &'a [f32; 3],
    ry: f32,
    alpha: f32,
    score: f32,
}

fn kitti_row(out: &mut String, r: Row<'_>) {
    let name = ObjectClass::from_u32(r.class).map_or("DontCare", ObjectClass::kitti_name);
    let (b, s, l) = (r.bbox, r.size, r.loc);
    let _ = writeln!(
        out,
        "{name} -1 -1 {:.4} {:.2} {:.2} {:.2} {:.2} {:.3} {:.3} {:.3} {:.3} {:.3} {:.3} {:.4} {:.6}",
        r.alpha, b[0], b[1], b[2], b[3], s[0], s[1], s[2], l[0], l[1], l[2], r.ry, r.score
    );
}

impl ResultRows for ProposalSet {
    fn write_rows(payload: &[Proposal], out: &mut String) {
        for p in payload {
            let row = Row {
                class: p.class,
                bbox: &p.bbox2d,
                size: &p.size,
                loc: &p.location,
                ry: p.yaw,
                alpha: prop3d_geometry::alpha(p.yaw, p.location[0], p.location[2]),
                score: -p.energy,
            };
            kitti_row(out, row);
        }
    }
}

impl ResultRows for DetectionSet {
    fn write_rows(payload: &[Detection], out: &mut String) {
        for d in payload {
            let row = Row {
                class: d.class,
                bbox: &d.bbox2d,
                size: &d.size,
                loc: &d.location,
                ry: d.rotation_y,
                alpha: d.alpha,
                score: d.score,
            };
            kitti_row(out, row);
        }
    }
}

/// KITTI result lines for detections, exactly as the sink writes them (`prop3d detect` uses it too).
pub fn detection_rows(payload: &[Detection], out: &mut String) {
    DetectionSet::write_rows(payload, out);
}

/// KITTI result lines for proposals (score = -energy), exactly as the sink writes them.
pub fn proposal_rows(payload: &[Proposal], out: &mut String) {
    ProposalSet::write_rows(payload, out);
}

fn handle<M: Message>(
    r: &Received<M>,
    cfg: &SinkConfig,
    report: &mut Report,
    stats: &mut StatsReporter,
    rows: Option<RowWriter<M>>,
    text: &mut String,
) {
    report.ledger.delivered(r.frame().source_seq, r.received_ns);
    let line = report.record(r.frame(), r.received_ns);
    if cfg.per_frame {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{line}");
    }
    if let (Some(dir), Some(rows)) = (&cfg.output, rows) {
        text.clear();
        rows(r.payload(), text);
        let f = r.frame();
        let id = if f.sample_id == FrameHeader::LIVE {
            f.frame_id
        } else {
            f.sample_id
        };
        let path = dir.join(format!("{id:06}.txt"));
        if let Err(e) = std::fs::write(&path, text.as_bytes()) {
            stats.stats_mut().errors += 1;
            tracing::error!(path = %path.display(), "cannot write results: {e}");
        }
    }
    // The sink's slice of the frame in the trace (`prop3d run --trace`): received to handled.
    let f = r.frame();
    prop3d_telemetry::trace::frame(
        StageId::Sink as u32,
        "sink",
        f.frame_id,
        f.source_seq,
        r.received_ns,
        now_ns(),
    );
}

fn absorb_all(telemetry: &Sub<StatsMsg>, report: &mut Report) {
    while let Ok(Some(t)) = telemetry.receive() {
        if let Some(s) = t.payload().first() {
            report.absorb_telemetry(s);
        }
    }
}

/// Takes in every ledger report waiting; returns whether the source ended its stream.
fn absorb_ledger(sub: &Sub<LedgerMsg>, ledger: &mut Ledger) -> bool {
    let mut ended = false;
    while let Ok(Some(r)) = sub.receive() {
        if r.header().stage == StageId::Sink as u32 {
            continue;
        }
        let eos = r.frame().is_end_of_stream() && r.header().stage == StageId::Source as u32;
        ledger.report(r.payload(), eos, now_ns());
        ended |= eos;
    }
    ended
}

fn run_typed<M: Message>(
    bus: &Bus,
    topic: Topic<M>,
    cfg: &SinkConfig,
    max_frames: Option<u64>,
    rows: Option<RowWriter<M>>,
    instance: &str,
) -> anyhow::Result<()> {
    let mut sub = bus.subscriber(topic)?;
    // A frame that reaches the sink is delivered, in whatever order: during a swap the old process may
    // finish a frame after the new one published a later one.
    sub.accept_late_frames();
    let telemetry = bus.subscriber(prop3d_bus::TELEMETRY)?;
    let ledger_sub = bus.subscriber(prop3d_bus::LEDGER)?;
    let mut stats = StatsReporter::new(bus, StageId::Sink, instance)?;
    let mut report = Report::new();
    if let Some(v) = &cfg.viz {
        std::fs::create_dir_all(v)
            .with_context(|| format!("creating the picture directory {}", v.display()))?;
        report.keep_timeline();
    }
    let dir = prop3d_config::run_dir(bus.prefix());
    // Created 0750, or checked to be this user's alone (a systemd stage unit makes it itself).
    prop3d_config::rundir::ensure(&dir)?;
    let ledger_path = dir.join("ledger.state");
    report.ledger = Ledger::open(&ledger_path)
        .with_context(|| format!("opening the ledger {}", ledger_path.display()))?;
    let mut accounted = 0u64;
    let mut text = String::with_capacity(1 << 18);
    if let Some(dir) = &cfg.output {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the output directory {}", dir.display()))?;
    }
    // The first telemetry (readiness) already carries the ledger a restarted sink carries on.
    stats.stats_mut().ledger = report.ledger.counts();
    stats.maybe_publish(true);
    tracing::info!(topic = sub.topic(), "sink ready");
    let every_ns = (cfg.summary_every_s * 1e9) as u64;
    let mut last_summary = now_ns();
    let mut done = false;
    prop3d_bus::wait_loop(
        &[sub.listener(), telemetry.listener(), ledger_sub.listener()],
        Duration::from_millis(200),
        |_| {
            absorb_all(&telemetry, &mut report);
            absorb_ledger(&ledger_sub, &mut report.ledger);
            loop {
                match sub.receive() {
                    Ok(Some(r)) => handle(&r, cfg, &mut report, &mut stats, rows, &mut text),
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!("receive failed: {e}");
                        break;
                    }
                }
                if max_frames.is_some_and(|m| report.received() >= m) {
                    done = true;
                    break;
                }
            }
            absorb_ledger(&ledger_sub, &mut report.ledger);
            report.ledger.settle(now_ns());
            let end = report.ledger.accounted_end();
            if end > accounted {
                accounted = end;
                stats.send_ledger(
                    &[LedgerEntry {
                        first_seq: 0,
                        end_seq: end,
                        kind: LedgerKind::Accounted as u32,
                        stage: StageId::Sink as u32,
                    }],
                    0,
                );
            }
            stats.absorb(&[sub.counts()]);
            stats.stats_mut().frames_out = report.received();
            let counts = report.ledger.counts();
            // Tell the supervisor at once when the last frame in flight is accounted for (it waits for
            // that before it stops the stages at the end of a run).
            let drained = counts.in_flight == 0 && stats.stats().ledger.in_flight > 0;
            stats.stats_mut().ledger = counts;
            stats.maybe_publish(done || drained);
            if every_ns > 0 && now_ns() - last_summary >= every_ns {
                last_summary = now_ns();
                let mut out = std::io::stdout().lock();
                let _ = write!(out, "{}", report.summary(&report.ledger.counts()));
            }
            !done
        },
    )?;
    // Let the last reports arrive, so the counters in the summary are final.
    std::thread::sleep(Duration::from_millis(50));
    absorb_all(&telemetry, &mut report);
    absorb_ledger(&ledger_sub, &mut report.ledger);
    // The run ends with the sink: whatever is still in flight now is lost.
    report.ledger.finish(now_ns());
    stats.absorb(&[sub.counts()]);
    stats.stats_mut().frames_out = report.received();
    stats.stats_mut().ledger = report.ledger.counts();
    stats.maybe_publish(true);
    let mut out = std::io::stdout().lock();
    let _ = write!(out, "{}", report.summary(&report.ledger.counts()));
    let _ = out.flush();
    if let Some(v) = &cfg.viz
        && let Some(chart) = report.latency_chart(&format!(
            "latency per frame at the sink, {} frames",
            report.received()
        ))
    {
        let path = v.join("latency.png");
        match chart.write_png(&path) {
            Ok(()) => tracing::info!(path = %path.display(), "latency plot written"),
            Err(e) => tracing::error!("latency plot: {e}"),
        }
    }
    tracing::info!(received = report.received(), "sink finished");
    Ok(())
}

/// Resolves `[sink]` and overrides.
pub fn resolve_config(file: &ConfigFile, o: &Overrides) -> anyhow::Result<(SinkConfig, Input)> {
    let mut cfg: SinkConfig = file.section("sink")?;
    let pipeline: PipelineSection = file.section("pipeline")?;
    if let Some(dir) = &cfg.output
        && dir.is_relative()
        && let Some(base) = file.path().parent()
    {
        cfg.output = Some(base.join(dir));
    }
    if let Some(dir) = &cfg.viz
        && dir.is_relative()
        && let Some(base) = file.path().parent()
    {
        cfg.viz = Some(base.join(dir));
    }
    if let Some(d) = &o.output {
        cfg.output = Some(d.clone());
    }
    if let Some(i) = &o.input {
        cfg.input = i.clone();
    }
    let input = Input::resolve(&cfg.input, &pipeline).ok_or_else(|| {
        file.bad_value(
            "sink",
            "input",
            format!(
                "{:?}: expected auto, source, depth, ground, proposals or scoring",
                cfg.input
            ),
        )
    })?;
    if !(cfg.summary_every_s >= 0.0 && cfg.summary_every_s.is_finite()) {
        return Err(file
            .bad_value(
                "sink",
                "summary_every_s",
                "expected a number of seconds >= 0",
            )
            .into());
    }
    Ok((cfg, input))
}

/// The stage's entry point.
pub fn main(args: &StageArgs, o: &Overrides) -> anyhow::Result<()> {
    let file = args.config_file()?;
    let (cfg, input) = resolve_config(&file, o)?;
    let instance = args.instance.clone().unwrap_or_else(|| "sink".into());
    let bus = Bus::with_prefix(&instance, &args.prefix())?;
    let n = o.frames;
    match input {
        Input::Stereo => run_typed(&bus, prop3d_bus::STEREO, &cfg, n, None, &instance),
        Input::Lidar => run_typed(&bus, prop3d_bus::LIDAR, &cfg, n, None, &instance),
        Input::Depth => run_typed(&bus, prop3d_bus::DEPTH, &cfg, n, None, &instance),
        Input::Ground => run_typed(&bus, prop3d_bus::GROUND, &cfg, n, None, &instance),
        Input::Proposals => run_typed(
            &bus,
            prop3d_bus::PROPOSALS,
            &cfg,
            n,
            Some(<ProposalSet as ResultRows>::write_rows),
            &instance,
        ),
        Input::Detections => run_typed(
            &bus,
            prop3d_bus::DETECTIONS,
            &cfg,
            n,
            Some(<DetectionSet as ResultRows>::write_rows),
            &instance,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_computes_stage_and_hop_latency_from_stamps() {
        let mut f = FrameHeader::new(1, 1_000_000);
        f.sample_id = 7;
        f.push_stamp(StageId::Source, 1_000_000, 3_000_000); // 2 ms decode
        f.push_stamp(StageId::Depth, 3_100_000, 8_100_000); // 0.1 ms hop, 5 ms
        let mut r = Report::new();
        let line = r.record(&f, 8_300_000).to_string(); // 0.2 ms hop
        assert!(line.starts_with("frame 000007"), "{line}");
        assert_eq!(r.e2e.summary().max_ms, 7.3);
        assert_eq!(r.stages[0].summary().max_ms, 2.0);
        assert_eq!(r.stages[1].summary().max_ms, 5.0);
        assert!((r.hops.summary().max_ms - 0.3).abs() < 1e-9);
        r.ledger.delivered(0, 8_300_000);
        let s = r.summary(&r.ledger.counts());
        assert!(s.contains("stage depth") && s.contains("received 1"), "{s}");
    }

    #[test]
    fn input_resolves_from_the_pipeline() {
        let mut p = PipelineSection::default();
        assert_eq!(Input::resolve("auto", &p), Some(Input::Stereo));
        p.mode = InputMode::Lidar;
        assert_eq!(Input::resolve("auto", &p), Some(Input::Lidar));
        p.stages = vec![
            "source".into(),
            "depth".into(),
            "proposals".into(),
            "sink".into(),
        ];
        assert_eq!(Input::resolve("auto", &p), Some(Input::Proposals));
        assert_eq!(Input::resolve("bogus", &p), None);
    }

    #[test]
    fn result_rows_are_kitti_lines() {
        let mut s = String::new();
        let p = Proposal {
            class: 0,
            template: 1,
            location: [1.0, 1.6, 10.0],
            size: [1.5, 1.6, 3.9],
            yaw: 0.0,
            energy: -2.5,
            bbox2d: [1.0, 2.0, 3.0, 4.0],
        };
        <ProposalSet as ResultRows>::write_rows(&[p], &mut s);
        let fields: Vec<&str> = s.split_whitespace().collect();
        assert_eq!(fields.len(), 16);
        assert_eq!(fields[0], "Car");
        assert_eq!(fields[15], "2.500000");
        let alpha: f32 = fields[3].parse().expect("alpha");
        assert!((alpha - -(1.0f32).atan2(10.0)).abs() < 1e-3);
    }
}
