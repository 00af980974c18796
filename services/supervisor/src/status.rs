//! The status file the supervisor writes every second, and `prop3d status`, which reads it.

use std::io::Write;
use std::path::Path;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use prop3d_frames::StageStats;

use crate::cli::StatusArgs;

pub use prop3d_config::run_dir;

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StageStatus {
    pub name: String,
    pub pid: Option<u32>,
    pub state: String,
    pub uptime_s: f64,
    pub restarts: u32,
    pub last_exit: Option<String>,
    pub frames_in: u64,
    pub frames_out: u64,
    pub skipped: u64,
    pub lost: u64,
    pub rejected: u64,
    pub duplicates: u64,
    pub errors: u64,
    pub busy_mean_ms: f64,
    pub busy_max_ms: f64,
    /// The command of an external stage (`[stages.<name>] exec`, `prop3d swap --exec`); absent for a
    /// built-in stage.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exec: Option<String>,
}

impl StageStatus {
    pub fn new(
        name: String,
        pid: Option<u32>,
        uptime: Duration,
        restarts: u32,
        last_exit: Option<String>,
        t: Option<&StageStats>,
    ) -> Self {
        let d = StageStats::default();
        let t = t.unwrap_or(&d);
        let busy_mean_ms = if t.frames_out > 0 {
            t.busy_ns_total as f64 / t.frames_out as f64 / 1e6
        } else {
            0.0
        };
        Self {
            state: if pid.is_some() { "running" } else { "stopped" }.into(),
            name,
            pid,
            uptime_s: if pid.is_some() {
                uptime.as_secs_f64()
            } else {
                0.0
            },
            restarts,
            last_exit,
            frames_in: t.frames_in,
            frames_out: t.frames_out,
            skipped: t.skipped,
            lost: t.lost,
            rejected: t.rejected,
            duplicates: t.duplicates,
            errors: t.errors,
            busy_mean_ms,
            busy_max_ms: t.busy_ns_max as f64 / 1e6,
            exec: None,
        }
    }
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Status {
    pub supervisor_pid: u32,
    pub pipeline: String,
    pub bus_prefix: String,
    pub mode: String,
    pub stages: Vec<StageStatus>,
    /// The sink's ledger: every source frame as received, skipped, lost, rejected or in flight (the same
    /// counts as the sink's `frames:` line). Absent in status files of older versions.
    #[serde(default)]
    pub ledger: Option<Ledger>,
}

/// The counts of `frames: published P, received R, skipped S, lost L, rejected J`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Ledger {
    pub published: u64,
    pub received: u64,
    pub skipped: u64,
    pub lost: u64,
    pub rejected: u64,
    pub in_flight: u64,
}

impl From<prop3d_frames::LedgerCounts> for Ledger {
    fn from(c: prop3d_frames::LedgerCounts) -> Self {
        Self {
            published: c.published,
            received: c.received,
            skipped: c.skipped,
            lost: c.lost,
            rejected: c.rejected,
            in_flight: c.in_flight,
        }
    }
}

impl Status {
    /// Writes `status.json` atomically (a temporary file that no symbolic link can redirect, then a
    /// rename), 0640: the operators' group may read it.
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        let json = serde_json::to_vec_pretty(self).map_err(std::io::Error::other)?;
        prop3d_config::rundir::write_file(dir, "status.json", &json, 0o640)
    }
}

pub fn remove(dir: &Path) {
    let _ = std::fs::remove_file(dir.join("status.json"));
}

/// The pid of a live supervisor whose status file is in `dir`, if any (a stale file of a supervisor that
/// died is not one).
pub fn running_supervisor(dir: &Path) -> Option<u32> {
    let text = std::fs::read_to_string(dir.join("status.json")).ok()?;
    let status: Status = serde_json::from_str(&text).ok()?;
    let pid = status.supervisor_pid;
    (pid != std::process::id() && alive(pid)).then_some(pid)
}

fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    unsafe { libc::kill(pid as libc::pid_t, 0) == 0 }
}

pub fn render(s: &Status) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "pipeline {} (mode {}, bus prefix {:?}, supervisor pid {})",
        s.pipeline, s.mode, s.bus_prefix, s.supervisor_pid
    );
    let _ = writeln!(
        out,
        "{:<10} {:>8} {:>8} {:>9} {:>8} {:>9} {:>9} {:>8} {:>6} {:>8} {:>9}",
        "stage",
        "pid",
        "state",
        "uptime_s",
        "restarts",
        "frames_in",
        "frames_out",
        "skipped",
        "lost",
        "rejected",
        "busy_ms"
    );
    for st in &s.stages {
        let _ = writeln!(
            out,
            "{:<10} {:>8} {:>8} {:>9.1} {:>8} {:>9} {:>9} {:>8} {:>6} {:>8} {:>9.2}",
            st.name,
            st.pid.map_or("-".to_string(), |p| p.to_string()),
            st.state,
            st.uptime_s,
            st.restarts,
            st.frames_in,
            st.frames_out,
            st.skipped,
            st.lost,
            st.rejected,
            st.busy_mean_ms
        );
    }
    for st in s.stages.iter().filter(|st| st.exec.is_some()) {
        let _ = writeln!(
            out,
            "{}: external stage: {}",
            st.name,
            st.exec.as_deref().unwrap_or_default()
        );
    }
    if let Some(l) = &s.ledger {
        let _ = writeln!(
            out,
            "frames: published {}, received {}, skipped {}, lost {}, rejected {}, in flight {}",
            l.published, l.received, l.skipped, l.lost, l.rejected, l.in_flight
        );
    }
    out
}

pub fn run(a: &StatusArgs) -> anyhow::Result<ExitCode> {
    ended_by_reader(show(a, &mut std::io::stdout().lock()))
}

/// A reader that closed stdout early (`prop3d status --json | head -1`) ends the command normally.
fn ended_by_reader(r: anyhow::Result<ExitCode>) -> anyhow::Result<ExitCode> {
    match r {
        Err(e) if is_broken_pipe(&e) => Ok(ExitCode::SUCCESS),
        r => r,
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.downcast_ref::<std::io::Error>()
        .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
}

/// One look at the status file, written to `out` (flushed, so a closed reader shows up here).
fn show(a: &StatusArgs, out: &mut impl Write) -> anyhow::Result<ExitCode> {
    let prefix = a
        .bus_prefix
        .clone()
        .or_else(|| std::env::var(prop3d_bus::PREFIX_ENV).ok())
        .unwrap_or_default();
    let path = run_dir(&prefix).join("status.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(_) => {
            writeln!(out, "no pipeline running (no {})", path.display())?;
            out.flush()?;
            return Ok(ExitCode::from(3));
        }
    };
    let status: Status =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if !alive(status.supervisor_pid) {
        writeln!(
            out,
            "no pipeline running (the supervisor {} of {} is gone)",
            status.supervisor_pid,
            path.display()
        )?;
        out.flush()?;
        return Ok(ExitCode::from(3));
    }
    if a.json {
        writeln!(out, "{text}")?;
    } else {
        write!(out, "{}", render(&status))?;
    }
    out.flush()?;
    Ok(ExitCode::SUCCESS)
}

/// `prop3d top`: the status table, refreshed every second, until SIGINT/SIGTERM, the pipeline stops or
/// the reader of stdout goes away.
pub fn top(a: &StatusArgs) -> anyhow::Result<ExitCode> {
    prop3d_bus::install_signal_handlers();
    let mut out = std::io::stdout().lock();
    loop {
        // Clear the screen and home the cursor, then draw.
        let drawn = write!(out, "\x1b[2J\x1b[H")
            .map_err(anyhow::Error::from)
            .and_then(|()| show(a, &mut out));
        let code = match drawn {
            Err(e) if is_broken_pipe(&e) => return Ok(ExitCode::SUCCESS),
            r => r?,
        };
        if code != ExitCode::SUCCESS {
            return Ok(code);
        }
        if !prop3d_bus::sleep_unless_shutdown(Duration::from_secs(1)) {
            return Ok(ExitCode::SUCCESS);
        }
    }
}
