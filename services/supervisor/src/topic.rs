//! `prop3d topic list|echo|hz`: look at the topics of a running pipeline, like `ros2 topic`.
//!
//! The tools join the pipeline's bus (the bus prefix from `--bus-prefix`, `PROP3D_BUS_PREFIX`, else the
//! default pipeline's, which is what a systemd-run pipeline uses: its iceoryx2 folder is found as every
//! stage finds it) as one more subscriber. They never create a service: a topic that does not exist is
//! reported, not made. A subscriber of a topic costs its publisher nothing (newest-wins buffers, no
//! back-pressure) and reports nothing to the ledger, so watching a pipeline does not change it.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Subcommand};
use prop3d_bus::{Bus, Received, Topic, TopicInfo};
use prop3d_frames::{
    ControlMsg, DepthFrame, DepthSource, DetectionSet, FrameHeader, GroundPlaneMsg, LedgerKind,
    LedgerMsg, LidarScan, Message, ObjectClass, PixelFormat, ProposalSet, StageId, StatsMsg,
    StereoFrame, now_ns,
};

#[derive(Debug, Subcommand)]
pub enum TopicCmd {
    /// The topics of the running pipeline: name, message type, publishers and subscribers.
    List(ListArgs),
    /// Print the messages of a topic: frame header, stamps, sizes, the first boxes.
    Echo(EchoArgs),
    /// Rate, jitter and delay since the sensor stamp of a topic's messages, once a second.
    Hz(HzArgs),
}

#[derive(Debug, Clone, Args)]
pub struct BusArgs {
    /// The bus prefix of the pipeline (default: `PROP3D_BUS_PREFIX`, else the default pipeline's).
    #[arg(long)]
    pub bus_prefix: Option<String>,
}

impl BusArgs {
    fn prefix(&self) -> String {
        self.bus_prefix
            .clone()
            .or_else(|| std::env::var(prop3d_bus::PREFIX_ENV).ok())
            .unwrap_or_default()
    }

    fn bus(&self, tool: &str) -> anyhow::Result<Bus> {
        Ok(Bus::with_prefix(tool, &self.prefix())?)
    }
}

#[derive(Debug, Args)]
pub struct ListArgs {
    #[command(flatten)]
    pub bus: BusArgs,
}

#[derive(Debug, Args)]
pub struct EchoArgs {
    /// The topic: `depth/frame`, `prop3d/v1/depth/frame`, or a stage's name for its output (`depth`).
    pub topic: String,
    #[command(flatten)]
    pub bus: BusArgs,
    /// Print one message, then exit.
    #[arg(long)]
    pub once: bool,
    /// Boxes (or entries) shown per message.
    #[arg(long, default_value_t = 5)]
    pub boxes: usize,
    /// Give up when nothing came for this long (seconds; exit 1). Default: wait until Ctrl-C.
    #[arg(long)]
    pub timeout_s: Option<f64>,
}

#[derive(Debug, Args)]
pub struct HzArgs {
    /// The topic, as for `echo`.
    pub topic: String,
    #[command(flatten)]
    pub bus: BusArgs,
    /// Messages the statistics are over (the newest).
    #[arg(long, default_value_t = 1000)]
    pub window: usize,
    /// Stop after this many seconds (default: at Ctrl-C), with a last report.
    #[arg(long)]
    pub duration_s: Option<f64>,
}

/// Runs `$body` with `$t` the typed topic named by `$arg`.
macro_rules! dispatch {
    ($arg:expr, |$t:ident| $body:expr) => {{
        let name = resolve($arg)?;
        match name {
            n if n == prop3d_bus::STEREO.name => {
                let $t = prop3d_bus::STEREO;
                $body
            }
            n if n == prop3d_bus::LIDAR.name => {
                let $t = prop3d_bus::LIDAR;
                $body
            }
            n if n == prop3d_bus::DEPTH.name => {
                let $t = prop3d_bus::DEPTH;
                $body
            }
            n if n == prop3d_bus::GROUND.name => {
                let $t = prop3d_bus::GROUND;
                $body
            }
            n if n == prop3d_bus::PROPOSALS.name => {
                let $t = prop3d_bus::PROPOSALS;
                $body
            }
            n if n == prop3d_bus::DETECTIONS.name => {
                let $t = prop3d_bus::DETECTIONS;
                $body
            }
            n if n == prop3d_bus::SCORING_CONTROL.name => {
                let $t = prop3d_bus::SCORING_CONTROL;
                $body
            }
            n if n == prop3d_bus::SCORING_CONTROL_REPLY.name => {
                let $t = prop3d_bus::SCORING_CONTROL_REPLY;
                $body
            }
            n if n == prop3d_bus::TELEMETRY.name => {
                let $t = prop3d_bus::TELEMETRY;
                $body
            }
            _ => {
                let $t = prop3d_bus::LEDGER;
                $body
            }
        }
    }};
}

pub fn run(cmd: &TopicCmd) -> anyhow::Result<ExitCode> {
    prop3d_bus::install_signal_handlers();
    match cmd {
        TopicCmd::List(a) => list(a),
        TopicCmd::Echo(a) => dispatch!(&a.topic, |t| echo(t, a)),
        TopicCmd::Hz(a) => dispatch!(&a.topic, |t| hz(t, a)),
    }
}

/// Every topic of a pipeline: (name, stage alias).
const TOPICS: &[(&str, &str)] = &[
    (prop3d_bus::STEREO.name, "source"),
    (prop3d_bus::LIDAR.name, "lidar"),
    (prop3d_bus::DEPTH.name, "depth"),
    (prop3d_bus::GROUND.name, "ground"),
    (prop3d_bus::PROPOSALS.name, "proposals"),
    (prop3d_bus::DETECTIONS.name, "scoring"),
    (prop3d_bus::SCORING_CONTROL.name, ""),
    (prop3d_bus::SCORING_CONTROL_REPLY.name, ""),
    (prop3d_bus::TELEMETRY.name, "telemetry"),
    (prop3d_bus::LEDGER.name, "ledger"),
];

/// The full name (without the bus prefix) of what the user typed.
fn resolve(arg: &str) -> anyhow::Result<&'static str> {
    let a = arg.trim().trim_start_matches('/');
    let a = a.strip_prefix("prop3d/v1/").unwrap_or(a);
    TOPICS
        .iter()
        .find(|(name, alias)| {
            name.strip_prefix("prop3d/v1/") == Some(a) || (!alias.is_empty() && *alias == a)
        })
        .map(|(name, _)| *name)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "unknown topic {arg:?}; the topics are: {}",
                TOPICS
                    .iter()
                    .map(|(n, _)| n.trim_start_matches("prop3d/v1/"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
}

/// The exit status of a tool that found no pipeline (as `prop3d status`).
fn no_pipeline(prefix: &str, what: &str) -> ExitCode {
    eprintln!(
        "{what}: no such topic with bus prefix {prefix:?}: no pipeline is running with that prefix \
         (`prop3d status --bus-prefix {prefix:?}`)"
    );
    ExitCode::from(3)
}

fn probe<M: Message>(bus: &Bus, t: Topic<M>) -> anyhow::Result<Option<TopicInfo>> {
    Ok(bus.probe(t)?)
}

fn list(a: &ListArgs) -> anyhow::Result<ExitCode> {
    let bus = a.bus.bus("prop3d-topic-list")?;
    let mut rows = Vec::new();
    macro_rules! row {
        ($t:expr, $m:ty) => {
            match probe(&bus, $t) {
                Ok(Some(i)) => rows.push((bus.service_name($t), <$m>::NAME.to_string(), Some(i))),
                Ok(None) => {}
                Err(e) => rows.push((bus.service_name($t), format!("{e}"), None)),
            }
        };
    }
    row!(prop3d_bus::STEREO, StereoFrame);
    row!(prop3d_bus::LIDAR, LidarScan);
    row!(prop3d_bus::DEPTH, DepthFrame);
    row!(prop3d_bus::GROUND, GroundPlaneMsg);
    row!(prop3d_bus::PROPOSALS, ProposalSet);
    row!(prop3d_bus::DETECTIONS, DetectionSet);
    row!(prop3d_bus::SCORING_CONTROL, ControlMsg);
    row!(prop3d_bus::SCORING_CONTROL_REPLY, ControlMsg);
    row!(prop3d_bus::TELEMETRY, StatsMsg);
    row!(prop3d_bus::LEDGER, LedgerMsg);
    if rows.is_empty() {
        return Ok(no_pipeline(bus.prefix(), "topic list"));
    }
    let width = rows.iter().map(|r| r.0.len()).max().unwrap_or(0);
    println!(
        "{:<width$}  {:<15} {:>10} {:>11}",
        "topic", "type", "publishers", "subscribers"
    );
    for (name, ty, info) in rows {
        match info {
            Some(i) => println!(
                "{name:<width$}  {ty:<15} {:>10} {:>11}",
                i.publishers, i.subscribers
            ),
            None => println!("{name:<width$}  error: {ty}"),
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn subscribe<M: Message>(
    bus: &Bus,
    t: Topic<M>,
    what: &str,
) -> anyhow::Result<Option<prop3d_bus::Sub<M>>> {
    if probe(bus, t)?.is_none() {
        return Ok(None);
    }
    Ok(Some(bus.subscriber(t).with_context(|| {
        format!("{what}: subscribing to {}", bus.service_name(t))
    })?))
}

fn echo<M: Show>(t: Topic<M>, a: &EchoArgs) -> anyhow::Result<ExitCode> {
    let bus = a.bus.bus("prop3d-topic-echo")?;
    let Some(sub) = subscribe(&bus, t, "topic echo")? else {
        return Ok(no_pipeline(bus.prefix(), "topic echo"));
    };
    let start = now_ns();
    let timeout_ns = a.timeout_s.map(|s| (s.max(0.0) * 1e9) as u64);
    let mut last = start;
    let mut failed = None;
    let mut out = std::io::stdout().lock();
    prop3d_bus::wait_loop(&[sub.listener()], Duration::from_millis(100), |_| {
        loop {
            match sub.receive() {
                Ok(Some(r)) => {
                    last = now_ns();
                    let text = show(sub.topic(), &r, a.boxes);
                    use std::io::Write;
                    if writeln!(out, "{text}---")
                        .and_then(|()| out.flush())
                        .is_err()
                    {
                        // The reader went away (`| head`).
                        return false;
                    }
                    if a.once {
                        return false;
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    failed = Some(anyhow::Error::from(e));
                    return false;
                }
            }
        }
        if let Some(limit) = timeout_ns
            && now_ns() - last > limit
        {
            failed = Some(anyhow::anyhow!(
                "topic echo: nothing on {} for {:.1} s",
                sub.topic(),
                limit as f64 / 1e9
            ));
            return false;
        }
        true
    })?;
    match failed {
        Some(e) => Err(e),
        None => Ok(ExitCode::SUCCESS),
    }
}

/// Rate and delay statistics of the newest `window` messages.
#[derive(Debug)]
struct Window {
    /// (publish time, receive - sensor time), ns, a ring.
    samples: Vec<(u64, u64)>,
    cap: usize,
    next: usize,
    total: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Rates {
    n: usize,
    hz: f64,
    min_s: f64,
    max_s: f64,
    std_s: f64,
    delay_mean_ms: f64,
    delay_min_ms: f64,
    delay_max_ms: f64,
}

impl Window {
    fn new(window: usize) -> Self {
        Self {
            samples: Vec::with_capacity(window.max(2)),
            cap: window.max(2),
            next: 0,
            total: 0,
        }
    }

    fn push(&mut self, published_ns: u64, delay_ns: u64) {
        self.total += 1;
        if self.samples.len() < self.cap {
            self.samples.push((published_ns, delay_ns));
            return;
        }
        self.samples[self.next] = (published_ns, delay_ns);
        self.next = (self.next + 1) % self.samples.len();
    }

    /// The statistics, as `ros2 topic hz` prints them (intervals between publish stamps), with the delay.
    fn rates(&self) -> Option<Rates> {
        let mut v: Vec<(u64, u64)> = self.samples.clone();
        v.sort_unstable();
        if v.len() < 2 {
            return None;
        }
        let dt: Vec<f64> = v
            .windows(2)
            .map(|w| w[1].0.saturating_sub(w[0].0) as f64 / 1e9)
            .collect();
        let mean = dt.iter().sum::<f64>() / dt.len() as f64;
        let var = dt.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / dt.len() as f64;
        let delays: Vec<f64> = v.iter().map(|s| s.1 as f64 / 1e6).collect();
        Some(Rates {
            n: v.len(),
            hz: if mean > 0.0 { 1.0 / mean } else { 0.0 },
            min_s: dt.iter().copied().fold(f64::INFINITY, f64::min),
            max_s: dt.iter().copied().fold(0.0, f64::max),
            std_s: var.sqrt(),
            delay_mean_ms: delays.iter().sum::<f64>() / delays.len() as f64,
            delay_min_ms: delays.iter().copied().fold(f64::INFINITY, f64::min),
            delay_max_ms: delays.iter().copied().fold(0.0, f64::max),
        })
    }
}

fn report(topic: &str, w: &Window, lost: u64) -> String {
    match w.rates() {
        None => format!("{topic}: {} message(s), not enough for a rate yet", w.total),
        Some(r) => format!(
            "{topic}: average rate: {:.3} Hz\n\tmin: {:.3}s max: {:.3}s std dev: {:.5}s window: {}\n\t\
             delay since the sensor stamp: mean {:.1} ms, min {:.1} ms, max {:.1} ms\n\t\
             messages: {} received, {lost} overwritten before they were read",
            r.hz,
            r.min_s,
            r.max_s,
            r.std_s,
            r.n,
            r.delay_mean_ms,
            r.delay_min_ms,
            r.delay_max_ms,
            w.total
        ),
    }
}

fn hz<M: Message>(t: Topic<M>, a: &HzArgs) -> anyhow::Result<ExitCode> {
    let bus = a.bus.bus("prop3d-topic-hz")?;
    let Some(sub) = subscribe(&bus, t, "topic hz")? else {
        return Ok(no_pipeline(bus.prefix(), "topic hz"));
    };
    let mut w = Window::new(a.window);
    let start = now_ns();
    let end = a.duration_s.map(|s| start + (s.max(0.0) * 1e9) as u64);
    let mut last_report = start;
    let mut failed = None;
    let name = sub.topic().to_string();
    prop3d_bus::wait_loop(&[sub.listener()], Duration::from_millis(100), |_| {
        loop {
            match sub.receive() {
                Ok(Some(r)) => {
                    let f = r.frame();
                    // The publisher's own stamp (the last one) times the message; a message without
                    // stamps (telemetry, the ledger) is timed by its arrival.
                    let published = f.stamps().last().map_or(r.received_ns, |s| s.published_ns);
                    w.push(published, r.received_ns.saturating_sub(f.sensor_ts_ns));
                }
                Ok(None) => break,
                Err(e) => {
                    failed = Some(anyhow::Error::from(e));
                    return false;
                }
            }
        }
        let now = now_ns();
        if now - last_report >= 1_000_000_000 {
            last_report = now;
            println!("{}", report(&name, &w, sub.counts().lost));
        }
        end.is_none_or(|e| now < e)
    })?;
    if let Some(e) = failed {
        return Err(e);
    }
    println!("{}", report(&name, &w, sub.counts().lost));
    Ok(ExitCode::SUCCESS)
}

/// How `echo` prints a message type: one line for its own header fields, and its elements.
pub trait Show: Message {
    fn header_line(h: &Self::Header) -> String;
    fn element_lines(_h: &Self::Header, _payload: &[Self::Elem], _n: usize) -> Vec<String> {
        Vec::new()
    }
}

fn class(c: u32) -> &'static str {
    ObjectClass::from_u32(c).map_or("?", ObjectClass::kitti_name)
}

fn format_name(f: u32) -> &'static str {
    match PixelFormat::from_u32(f) {
        Some(PixelFormat::Gray8) => "mono8",
        Some(PixelFormat::Rgb8) => "rgb8",
        None => "none",
    }
}

fn v3(v: [f32; 3]) -> String {
    format!("[{:.2}, {:.2}, {:.2}]", v[0], v[1], v[2])
}

fn bbox(b: [f32; 4]) -> String {
    format!("[{:.0}, {:.0}, {:.0}, {:.0}]", b[0], b[1], b[2], b[3])
}

impl Show for StereoFrame {
    fn header_line(h: &Self::Header) -> String {
        format!(
            "stereo: {}x{} {}, views {}, focal {:.1} px, baseline {:.3} m",
            h.width,
            h.height,
            format_name(h.format),
            if h.has_right() { 2 } else { 1 },
            h.calib.focal_px(),
            h.calib.baseline_m()
        )
    }
}

impl Show for LidarScan {
    fn header_line(h: &Self::Header) -> String {
        format!("lidar: {} points", h.n_points)
    }
    fn element_lines(_h: &Self::Header, p: &[Self::Elem], n: usize) -> Vec<String> {
        p.iter()
            .take(n)
            .map(|p| {
                format!(
                    "point x {:.2} y {:.2} z {:.2} reflectance {:.2}",
                    p.x, p.y, p.z, p.reflectance
                )
            })
            .collect()
    }
}

impl Show for DepthFrame {
    fn header_line(h: &Self::Header) -> String {
        let source = match DepthSource::from_u32(h.source) {
            Some(DepthSource::Stereo) => "stereo",
            Some(DepthSource::Lidar) => "lidar",
            Some(DepthSource::Hybrid) => "hybrid",
            None => "?",
        };
        format!(
            "depth: {source}, disparity {}x{}, stereo points {}, lidar points {}, image {}x{} {}, \
             focal {:.1} px, baseline {:.3} m",
            h.width,
            h.height,
            h.n_stereo_points,
            h.n_lidar_points,
            h.image_width,
            h.image_height,
            format_name(h.image_format),
            h.focal_px,
            h.baseline_m
        )
    }
}

impl Show for GroundPlaneMsg {
    fn header_line(_h: &Self::Header) -> String {
        "ground plane".into()
    }
    fn element_lines(_h: &Self::Header, p: &[Self::Elem], _n: usize) -> Vec<String> {
        p.iter()
            .map(|g| {
                format!(
                    "plane normal {} offset {:.3} m, sigma {:.3}, inliers {:.0}%, {}",
                    v3(g.normal),
                    g.offset,
                    g.sigma,
                    g.inlier_fraction * 100.0,
                    if g.flags & prop3d_frames::GroundPlane::FALLBACK != 0 {
                        "fallback"
                    } else if g.flags & prop3d_frames::GroundPlane::VALID != 0 {
                        "valid"
                    } else {
                        "invalid"
                    }
                )
            })
            .collect()
    }
}

impl Show for ProposalSet {
    fn header_line(h: &Self::Header) -> String {
        format!(
            "proposals: {} boxes, image {}x{}",
            h.count, h.image_width, h.image_height
        )
    }
    fn element_lines(_h: &Self::Header, p: &[Self::Elem], n: usize) -> Vec<String> {
        p.iter()
            .take(n)
            .map(|b| {
                format!(
                    "{:<10} energy {:8.3} location {} size {} yaw {:.2} bbox {}",
                    class(b.class),
                    b.energy,
                    v3(b.location),
                    v3(b.size),
                    b.yaw,
                    bbox(b.bbox2d)
                )
            })
            .collect()
    }
}

impl Show for DetectionSet {
    fn header_line(h: &Self::Header) -> String {
        format!("detections: {}", h.count)
    }
    fn element_lines(_h: &Self::Header, p: &[Self::Elem], n: usize) -> Vec<String> {
        p.iter()
            .take(n)
            .map(|d| {
                format!(
                    "{:<10} score {:.3} location {} size {} rotation_y {:.2} bbox {}",
                    class(d.class),
                    d.score,
                    v3(d.location),
                    v3(d.size),
                    d.rotation_y,
                    bbox(d.bbox2d)
                )
            })
            .collect()
    }
}

impl Show for ControlMsg {
    fn header_line(h: &Self::Header) -> String {
        format!(
            "control: command {}, status {}, {} bytes",
            h.command, h.status, h.len
        )
    }
    fn element_lines(_h: &Self::Header, p: &[Self::Elem], _n: usize) -> Vec<String> {
        vec![format!("text {:?}", ControlMsg::text(p))]
    }
}

impl Show for StatsMsg {
    fn header_line(_h: &Self::Header) -> String {
        "telemetry".into()
    }
    fn element_lines(_h: &Self::Header, p: &[Self::Elem], _n: usize) -> Vec<String> {
        p.iter()
            .map(|s| {
                let stage = StageId::from_u32(s.stage).map_or("?", StageId::name);
                let busy = if s.frames_out > 0 {
                    s.busy_ns_total as f64 / s.frames_out as f64 / 1e6
                } else {
                    0.0
                };
                format!(
                    "stage {stage} ({}) pid {}: in {}, out {}, skipped {}, lost {}, rejected {}, \
                     busy {busy:.1} ms mean",
                    s.instance_name(),
                    s.pid,
                    s.frames_in,
                    s.frames_out,
                    s.skipped,
                    s.lost,
                    s.rejected
                )
            })
            .collect()
    }
}

impl Show for LedgerMsg {
    fn header_line(h: &Self::Header) -> String {
        let stage = StageId::from_u32(h.stage).map_or("?", StageId::name);
        format!("ledger: from {stage}, {} entries", h.count)
    }
    fn element_lines(_h: &Self::Header, p: &[Self::Elem], n: usize) -> Vec<String> {
        p.iter()
            .take(n)
            .map(|e| {
                let kind = match LedgerKind::from_u32(e.kind) {
                    Some(LedgerKind::Published) => "published",
                    Some(LedgerKind::Skipped) => "skipped",
                    Some(LedgerKind::Rejected) => "rejected",
                    Some(LedgerKind::Accounted) => "accounted",
                    None => "?",
                };
                format!("frames {}..{} {kind}", e.first_seq, e.end_seq)
            })
            .collect()
    }
}

/// One message as `echo` prints it.
fn show<M: Show>(topic: &str, r: &Received<M>, boxes: usize) -> String {
    use std::fmt::Write;
    let f: &FrameHeader = r.frame();
    let mut s = String::new();
    let _ = writeln!(s, "topic: {topic}");
    let sample = if f.sample_id == FrameHeader::LIVE {
        "live".to_string()
    } else {
        format!("{:06}", f.sample_id)
    };
    let _ = writeln!(
        s,
        "frame: id {} sample {sample} source_seq {} seq {}{}",
        f.frame_id,
        f.source_seq,
        f.seq,
        if f.is_end_of_stream() {
            " end-of-stream"
        } else {
            ""
        }
    );
    if f.sensor_ts_ns > 0 {
        let _ = writeln!(
            s,
            "sensor stamp: {:.6} s (CLOCK_MONOTONIC), {:.1} ms ago",
            f.sensor_ts_ns as f64 / 1e9,
            r.received_ns.saturating_sub(f.sensor_ts_ns) as f64 / 1e6
        );
    }
    if !f.stamps().is_empty() {
        let _ = write!(s, "stamps (ms since the sensor stamp):");
        for st in f.stamps() {
            let name = StageId::from_u32(st.stage).map_or("?", StageId::name);
            let rel = |t: u64| t.saturating_sub(f.sensor_ts_ns) as f64 / 1e6;
            let _ = write!(
                s,
                " {name} {:.1}-{:.1}",
                rel(st.received_ns),
                rel(st.published_ns)
            );
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(s, "{}", M::header_line(r.header()));
    let payload = r.payload();
    let _ = writeln!(
        s,
        "payload: {} {} ({} bytes)",
        payload.len(),
        if payload.len() == 1 {
            "element"
        } else {
            "elements"
        },
        std::mem::size_of_val(payload)
    );
    let lines = M::element_lines(r.header(), payload, boxes);
    let shown = lines.len();
    for l in lines {
        let _ = writeln!(s, "  - {l}");
    }
    if shown > 0 && shown < payload.len() {
        let _ = writeln!(s, "  ({} more)", payload.len() - shown);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_resolve_by_full_or_short_name_or_stage() {
        assert_eq!(resolve("depth/frame").ok(), Some(prop3d_bus::DEPTH.name));
        assert_eq!(
            resolve("/prop3d/v1/scoring/detections").ok(),
            Some(prop3d_bus::DETECTIONS.name)
        );
        assert_eq!(resolve("scoring").ok(), Some(prop3d_bus::DETECTIONS.name));
        let e = resolve("depth/frames").expect_err("unknown");
        assert!(e.to_string().contains("depth/frame"), "{e}");
    }

    /// 10 Hz with one late message: the rate, the extremes and the delay come out as computed by hand.
    #[test]
    fn the_window_gives_rate_jitter_and_delay() {
        let mut w = Window::new(100);
        for (k, t) in [0u64, 100, 200, 300, 450].iter().enumerate() {
            w.push(t * 1_000_000, (10 + k as u64) * 1_000_000);
        }
        let r = w.rates().expect("rates");
        assert_eq!(r.n, 5);
        assert!((r.hz - 1.0 / 0.1125).abs() < 1e-9, "{r:?}");
        assert!((r.min_s - 0.1).abs() < 1e-12 && (r.max_s - 0.15).abs() < 1e-12);
        assert!((r.delay_mean_ms - 12.0).abs() < 1e-9 && r.delay_max_ms == 14.0);
        // A full window keeps the newest.
        let mut w = Window::new(2);
        for t in [0u64, 1, 5] {
            w.push(t * 1_000_000_000, 0);
        }
        assert_eq!(w.rates().expect("rates").hz, 0.25);
    }
}
