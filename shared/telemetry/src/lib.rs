//! prop3d-telemetry: logging set-up and latency statistics.
//!
//! - [`init`] installs a `tracing` subscriber that writes to stderr: compact, no colours when stderr is
//!   not a terminal (journald-friendly), filtered by `RUST_LOG` (default `info`, with iceoryx2 at `error`). iceoryx2's own log goes
//!   through `tracing` too (its `tracing` feature).
//! - [`LatencyRecorder`] keeps samples in a buffer allocated once and reports p50/p99/max.
//!
//! Depends on: tracing, tracing-subscriber.

use std::io::IsTerminal;

/// Installs the process-wide subscriber. Safe to call more than once (later calls do nothing).
pub fn init(process: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,iceoryx2_bb_loggers=error,ort=warn")
    });
    let ansi = std::io::stderr().is_terminal();
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .with_target(false)
        .compact()
        .try_init();
    tracing::debug!(process, "telemetry initialised");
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
