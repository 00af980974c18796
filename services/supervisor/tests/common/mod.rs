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
