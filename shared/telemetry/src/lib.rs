//! prop3d-telemetry: logging set-up, traces, progress bars and latency statistics.
//!
//! - [`init`] installs a `tracing` subscriber that writes to stderr: compact, no colours when stderr is
//!   not a terminal (journald-friendly), filtered by `RUST_LOG` (default `info`, with iceoryx2 at `error`). iceoryx2's own log goes
//!   through `tracing` too (its `tracing` feature). [`init_with`] picks the format: text, or one JSON
//!   object per line (`--log-format json`, or `PROP3D_LOG_FORMAT=json`).
//! - [`trace`]: with `PROP3D_TRACE_DIR` set (`prop3d run --trace`), the process records its frames, drops
//!   and spans for the Chrome trace.
//! - [`progress`] (feature `progress`): a progress bar on stderr, quiet when stderr is not a terminal;
//!   log lines go through it, so they do not tear the bar.
//! - [`LatencyRecorder`] keeps samples in a buffer allocated once and reports p50/p99/max.
//!
//! Depends on: tracing, tracing-subscriber, serde_json, libc (and indicatif with `progress`).

use std::io::IsTerminal;

use tracing_subscriber::Layer;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

#[cfg(feature = "progress")]
pub mod progress;
pub mod trace;

/// The environment variable that picks the log format when no flag does (`text` or `json`); the
/// supervisor's `--log-format` sets it for the stages it starts.
pub const LOG_FORMAT_ENV: &str = "PROP3D_LOG_FORMAT";

/// How log lines look.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum LogFormat {
    /// Compact text (`2026-.. INFO stage ready ...`).
    #[default]
    Text,
    /// One JSON object per line (tracing-subscriber's `json`): timestamp, level, fields, span.
    Json,
}

impl LogFormat {
    /// `text` or `json`.
    pub fn parse(s: &str) -> Option<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "text" => Some(Self::Text),
            "json" => Some(Self::Json),
            _ => None,
        }
    }

    /// The name [`LogFormat::parse`] reads.
    pub fn name(self) -> &'static str {
        match self {
            Self::Text => "text",
            Self::Json => "json",
        }
    }

    /// For a command-line parser (`--log-format text|json`).
    pub fn parse_arg(s: &str) -> Result<Self, String> {
        Self::parse(s).ok_or_else(|| format!("{s:?}: expected text or json"))
    }

    /// The format [`LOG_FORMAT_ENV`] names (text when unset or unknown).
    pub fn from_env() -> Self {
        std::env::var(LOG_FORMAT_ENV)
            .ok()
            .and_then(|s| Self::parse(&s))
            .unwrap_or_default()
    }
}

/// Installs the process-wide subscriber, in the format of [`LOG_FORMAT_ENV`]. Safe to call more than
/// once (later calls do nothing).
pub fn init(process: &str) {
    init_with(process, None);
}

/// [`init`] with the log format given (`None`: the environment's). With [`trace::TRACE_DIR_ENV`] set,
/// the process records a trace (flushed by [`trace::flush`] at exit).
pub fn init_with(process: &str, format: Option<LogFormat>) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,iceoryx2_bb_loggers=error,ort=warn")
    });
    let format = format.unwrap_or_else(LogFormat::from_env);
    let ansi = std::io::stderr().is_terminal();
    let fmt = match format {
        LogFormat::Text => tracing_subscriber::fmt::layer()
            .with_writer(writer::Stderr)
            .with_ansi(ansi)
            .with_target(false)
            .compact()
            .boxed(),
        LogFormat::Json => tracing_subscriber::fmt::layer()
            .json()
            .with_writer(writer::Stderr)
            .with_current_span(false)
            .with_span_list(false)
            .boxed(),
    }
    .with_filter(filter);
    let traced = trace::dir_from_env().map(|dir| {
        // The process's name in the trace: the stage instance the supervisor started.
        let name = std::env::var("PROP3D_INSTANCE")
            .or_else(|_| std::env::var("PROP3D_STAGE"))
            .unwrap_or_else(|_| process.to_string());
        trace::enable(&dir, &name);
        trace::SpanLayer.with_filter(trace::SpanFilter)
    });
    let _ = tracing_subscriber::registry()
        .with(fmt)
        .with(traced)
        .try_init();
    tracing::debug!(process, format = format.name(), "telemetry initialised");
}

mod writer {
    /// stderr, written around a progress bar that is on screen (it is hidden for the line, then drawn
    /// again), so log lines and the bar do not tear each other.
    #[derive(Debug, Clone, Copy)]
    pub struct Stderr;

    impl std::io::Write for Stderr {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            #[cfg(feature = "progress")]
            {
                crate::progress::suspend(|| std::io::stderr().write(buf))
            }
            #[cfg(not(feature = "progress"))]
            {
                std::io::stderr().write(buf)
            }
        }
        fn flush(&mut self) -> std::io::Result<()> {
            std::io::stderr().flush()
        }
    }

    impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for Stderr {
        type Writer = Stderr;
        fn make_writer(&'a self) -> Self::Writer {
            Stderr
        }
    }
}

/// Summary of a latency series, in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Summary {
    pub count: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
}

/// Latency samples in nanoseconds, in a buffer allocated once. When it is full, the oldest sample is
/// overwritten (a ring), so a long-running daemon reports its recent window.
#[derive(Debug, Clone)]
pub struct LatencyRecorder {
    samples: Vec<u64>,
    next: usize,
    filled: bool,
    total: u64,
}

impl LatencyRecorder {
    /// A recorder holding at most `capacity` samples.
    pub fn new(capacity: usize) -> Self {
        Self {
            samples: vec![0; capacity.max(1)],
            next: 0,
            filled: false,
            total: 0,
        }
    }

    /// Records one sample (no allocation).
    pub fn record(&mut self, ns: u64) {
        self.samples[self.next] = ns;
        self.next += 1;
        self.total += 1;
        if self.next == self.samples.len() {
            self.next = 0;
            self.filled = true;
        }
    }

    /// Samples recorded since creation (including overwritten ones).
    pub fn total(&self) -> u64 {
        self.total
    }

    fn window(&self) -> &[u64] {
        if self.filled {
            &self.samples
        } else {
            &self.samples[..self.next]
        }
    }

    /// p50 / p99 / max / mean over the window. Allocates a sorted copy (report time, not per frame).
    pub fn summary(&self) -> Summary {
        let mut v = self.window().to_vec();
        if v.is_empty() {
            return Summary::default();
        }
        v.sort_unstable();
        let q = |p: f64| {
            // Nearest-rank percentile.
            let rank = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len());
            v[rank - 1] as f64 / 1e6
        };
        Summary {
            count: v.len(),
            p50_ms: q(0.50),
            p99_ms: q(0.99),
            max_ms: *v.last().unwrap_or(&0) as f64 / 1e6,
            mean_ms: v.iter().sum::<u64>() as f64 / v.len() as f64 / 1e6,
        }
    }
}

/// An error's whole chain, `a: b: c`, each cause once: what every prop3d executable prints when it
/// fails. Many errors display as `{path}: {source}` and also give that source as their cause, so
/// anyhow's `{e:#}` would print the cause twice ("No such file or directory (os error 2): No such file
/// or directory (os error 2)"). Call it with `anyhow::Error::chain()`.
pub fn chain_message<'a>(
    causes: impl IntoIterator<Item = &'a (dyn std::error::Error + 'static)>,
) -> String {
    let mut out = String::new();
    for cause in causes {
        let msg = cause.to_string();
        if out.ends_with(&msg) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&msg);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_by_nearest_rank() {
        let mut r = LatencyRecorder::new(1000);
        for i in 1..=100u64 {
            r.record(i * 1_000_000);
        }
        let s = r.summary();
        assert_eq!(s.count, 100);
        assert_eq!(s.p50_ms, 50.0);
        assert_eq!(s.p99_ms, 99.0);
        assert_eq!(s.max_ms, 100.0);
        assert!((s.mean_ms - 50.5).abs() < 1e-9);
    }

    #[test]
    fn ring_keeps_the_recent_window() {
        let mut r = LatencyRecorder::new(4);
        for i in 1..=10u64 {
            r.record(i);
        }
        assert_eq!(r.total(), 10);
        assert_eq!(r.summary().count, 4);
        assert_eq!(r.summary().max_ms, 10.0 / 1e6);
        assert_eq!(LatencyRecorder::new(3).summary(), Summary::default());
    }
}
