//! Helpers shared by the supervisor's integration tests (each test binary uses some of them).
#![allow(dead_code)]

use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// The `prop3d` binary under test.
pub fn prop3d() -> Command {
    Command::new(env!("CARGO_BIN_EXE_prop3d"))
}

/// A bus prefix no other test or run uses.
pub fn prefix(tag: &str) -> String {
    format!(
        "t-{tag}-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos())
    )
}

/// Kills the child if a test fails before it ended.
pub struct Guard(pub Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Sends `sig` to a process the test started (or one of its children).
pub fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: sending a signal to a process id is sound whatever the id.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

/// Polls `f` every 100 ms until it holds; panics naming `what` after `timeout`.
pub fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if f() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("timed out waiting for {what}");
}

/// The supervisor's status file of the pipeline with `prefix` under the run root `run_dir`.
pub fn status_json(run_dir: &Path, prefix: &str) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(run_dir.join(prefix).join("status.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// The counts of the last `frames:` line: published, received, skipped, lost, rejected, in flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Counts {
    pub published: u64,
    pub received: u64,
    pub skipped: u64,
    pub lost: u64,
    pub rejected: u64,
    pub in_flight: u64,
}

pub fn last_counts(lines: &[String]) -> Counts {
    let line = lines
        .iter()
        .rev()
        .find(|l| l.starts_with("frames: published"))
        .expect("a summary line");
    let num = |key: &str| -> u64 {
        line.split(key)
            .nth(1)
            .and_then(|r| r.trim_start().split([',', ' ']).next())
            .and_then(|n| n.parse().ok())
            .unwrap_or(0)
    };
    Counts {
        published: num("published"),
        received: num("received"),
        skipped: num("skipped"),
        lost: num("lost"),
        rejected: num("rejected"),
        in_flight: num("in flight"),
    }
}

/// The shipped KITTI object sample, as a TOML string.
pub fn object_sample() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/sample/kitti/object");
    format!("{:?}", p.to_string_lossy())
}

/// Waits for the child, at most `timeout` (then kills it and fails).
pub fn wait_at_most(child: &mut Child, timeout: Duration, what: &str) -> std::process::ExitStatus {
    let end = Instant::now() + timeout;
    loop {
        if let Some(st) = child.try_wait().expect("try_wait") {
            return st;
        }
        if Instant::now() > end {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} did not end within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}
