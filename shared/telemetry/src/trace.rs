//! The trace recorder of `prop3d run --trace FILE`: what one process did, in Chrome trace events.
//!
//! Off unless the process starts with [`TRACE_DIR_ENV`] set (the supervisor sets it for the stages it
//! starts); then [`crate::init`] calls [`enable`], which allocates one ring of [`CAPACITY`] records, and
//! installs [`SpanLayer`], which records every `tracing` span of a prop3d crate (SGM phases, the proposal
//! grids, NMS, inference) as a slice. The bus records a slice for every frame it publishes (the stage's own
//! stamp: received to published), the sink one for every frame it receives, and the drop log and the
//! sink's ledger record skipped, rejected and lost frames as instants. At exit [`flush`] writes
//! `<dir>/<process>-<pid>.json`; the supervisor merges these files into the one trace.
//!
//! Nothing here allocates per frame: a record is a fixed struct of numbers and `&'static str`s written
//! into the ring under an uncontended mutex; names and arguments are formatted only at [`flush`]. When
//! tracing is off every entry point is one relaxed atomic load, and the spans are disabled callsites
//! (`trace_span!` with no interested layer costs a level comparison).

use std::cell::{Cell, RefCell};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

use tracing::span::{Attributes, Id};
use tracing::{Metadata, Subscriber};
use tracing_subscriber::layer::{Context, Filter, Layer};
use tracing_subscriber::registry::LookupSpan;

/// The folder a traced process writes its events to (set by `prop3d run --trace`).
pub const TRACE_DIR_ENV: &str = "PROP3D_TRACE_DIR";
/// Records kept per process; when full the oldest are overwritten (the file says how many).
pub const CAPACITY: usize = 1 << 17;
/// The pseudo thread id of the sink's ledger track (frames' verdicts).
pub const LEDGER_TID: u32 = 0;

/// Slice categories in the trace (`cat`).
pub const CAT_FRAME: &str = "frame";
pub const CAT_SPAN: &str = "span";
pub const CAT_DROP: &str = "drop";
pub const CAT_LEDGER: &str = "ledger";

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// A frame handled by this process's stage (from its stamp).
    Frame,
    /// A `tracing` span.
    Span,
    /// A frame this process dropped (skipped or rejected), at the moment it did.
    Drop,
    /// The sink ledger's verdict on a frame (skipped, rejected, lost).
    Verdict,
}

#[derive(Debug, Clone, Copy)]
struct Rec {
    kind: Kind,
    name: &'static str,
    tid: u32,
    /// The stage id of a frame slice.
    stage: u32,
    begin_ns: u64,
    end_ns: u64,
    frame_id: u64,
    source_seq: u64,
}

const EMPTY: Rec = Rec {
    kind: Kind::Span,
    name: "",
    tid: 0,
    stage: 0,
    begin_ns: 0,
    end_ns: 0,
    frame_id: 0,
    source_seq: 0,
};

/// Threads whose last frame slice's end is remembered (frame slices on one thread never overlap).
const FRAME_THREADS: usize = 8;

#[derive(Debug)]
struct Ring {
    recs: Vec<Rec>,
    next: usize,
    total: u64,
    /// (tid, end of its last frame slice).
    frame_end: [(u32, u64); FRAME_THREADS],
}

impl Ring {
    fn push(&mut self, r: Rec) {
        if self.recs.is_empty() {
            return;
        }
        let i = self.next;
        self.recs[i] = r;
        self.next = (i + 1) % self.recs.len();
        self.total += 1;
    }

    fn ordered(&self) -> impl Iterator<Item = &Rec> {
        let n = self.recs.len();
        let kept = (self.total as usize).min(n);
        let start = if self.total as usize > n {
            self.next
        } else {
            0
        };
        (0..kept).map(move |k| &self.recs[(start + k) % n])
    }
}

static ENABLED: AtomicBool = AtomicBool::new(false);
static RING: Mutex<Ring> = Mutex::new(Ring {
    recs: Vec::new(),
    next: 0,
    total: 0,
    frame_end: [(0, 0); FRAME_THREADS],
});
static TARGET: Mutex<Option<(PathBuf, String)>> = Mutex::new(None);

thread_local! {
    static TID: Cell<u32> = const { Cell::new(0) };
    /// Entered spans of this thread: (span id, entered at). Reserved once per thread.
    static STACK: RefCell<Vec<(u64, u64)>> = const { RefCell::new(Vec::new()) };
}

fn tid() -> u32 {
    TID.with(|t| {
        if t.get() == 0 {
            // SAFETY: gettid has no preconditions.
            t.set(unsafe { libc::gettid() } as u32);
        }
        t.get()
    })
}

fn push(r: Rec) {
    if let Ok(mut ring) = RING.lock() {
        ring.push(r);
    }
}

/// Whether this process records a trace.
#[inline]
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// Starts recording: allocates the ring; [`flush`] writes `<dir>/<process>-<pid>.json`.
pub fn enable(dir: &Path, process: &str) {
    if let Ok(mut ring) = RING.lock()
        && ring.recs.is_empty()
    {
        ring.recs = vec![EMPTY; CAPACITY];
    }
    if let Ok(mut t) = TARGET.lock() {
        *t = Some((dir.to_path_buf(), process.to_string()));
    }
    ENABLED.store(true, Ordering::Relaxed);
}

/// The trace folder from the environment, if this process is traced.
pub fn dir_from_env() -> Option<PathBuf> {
    std::env::var_os(TRACE_DIR_ENV)
        .filter(|d| !d.is_empty())
        .map(PathBuf::from)
}

/// A frame this process handled: `stage`'s stamp (`received_ns` to `published_ns`, CLOCK_MONOTONIC), on
/// the calling thread. `what` names the output (the topic). A slice that would overlap the thread's
/// previous frame slice (a joined input received while the previous frame was in work) starts where
/// that one ended, so slices nest.
#[inline]
pub fn frame(
    stage: u32,
    what: &'static str,
    frame_id: u64,
    source_seq: u64,
    received_ns: u64,
    published_ns: u64,
) {
    if !enabled() {
        return;
    }
    let tid = tid();
    if let Ok(mut ring) = RING.lock() {
        let slot = ring
            .frame_end
            .iter()
            .position(|(t, _)| *t == tid)
            .or_else(|| ring.frame_end.iter().position(|(t, _)| *t == 0))
            .unwrap_or(0);
        let begin = received_ns.max(ring.frame_end[slot].1).min(published_ns);
        ring.frame_end[slot] = (tid, published_ns);
        ring.push(Rec {
            kind: Kind::Frame,
            name: what,
            tid,
            stage,
            begin_ns: begin,
            end_ns: published_ns,
            frame_id,
            source_seq,
        });
    }
}

/// A frame this process dropped (`why`: "skipped", "rejected"), as an instant on the calling thread.
#[inline]
pub fn dropped(why: &'static str, frame_id: u64, source_seq: u64) {
    if !enabled() {
        return;
    }
    let now = now_ns();
    push(Rec {
        kind: Kind::Drop,
        name: why,
        tid: tid(),
        stage: 0,
        begin_ns: now,
        end_ns: now,
        frame_id,
        source_seq,
    });
}

/// The ledger's final verdict on a source frame ("skipped", "rejected", "lost"), on the ledger track.
#[inline]
pub fn verdict(what: &'static str, source_seq: u64) {
    if !enabled() {
        return;
    }
    let now = now_ns();
    push(Rec {
        kind: Kind::Verdict,
        name: what,
        tid: LEDGER_TID,
        stage: 0,
        begin_ns: now,
        end_ns: now,
        frame_id: 0,
        source_seq,
    });
}

fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes into the valid, exclusively borrowed timespec.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn thread_name(tid: u32) -> String {
    if tid == LEDGER_TID {
        return "ledger".into();
    }
    std::fs::read_to_string(format!("/proc/self/task/{tid}/comm"))
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| format!("thread {tid}"))
}

/// The events recorded so far, as Chrome trace events of this process (`pid`), with the process's and
/// threads' names. Allocates (exit time only).
pub fn events(process: &str) -> serde_json::Value {
    use serde_json::json;
    let pid = std::process::id();
    let Ok(ring) = RING.lock() else {
        return json!({});
    };
    let mut out = Vec::new();
    let mut tids: Vec<u32> = Vec::new();
    for r in ring.ordered() {
        if !tids.contains(&r.tid) {
            tids.push(r.tid);
        }
        let ev = match r.kind {
            Kind::Frame => json!({
                "ph": "X", "cat": CAT_FRAME, "name": format!("frame {}", r.source_seq),
                "pid": pid, "tid": r.tid, "ts": us(r.begin_ns),
                "dur": us(r.end_ns.saturating_sub(r.begin_ns)),
                "args": {"frame_id": r.frame_id, "source_seq": r.source_seq, "stage": r.stage,
                         "output": r.name},
            }),
            Kind::Span => json!({
                "ph": "X", "cat": CAT_SPAN, "name": r.name, "pid": pid, "tid": r.tid,
                "ts": us(r.begin_ns), "dur": us(r.end_ns.saturating_sub(r.begin_ns)),
            }),
            Kind::Drop => json!({
                "ph": "i", "s": "t", "cat": CAT_DROP, "name": format!("{} frame {}", r.name, r.source_seq),
                "pid": pid, "tid": r.tid, "ts": us(r.begin_ns),
                "args": {"frame_id": r.frame_id, "source_seq": r.source_seq},
            }),
            Kind::Verdict => json!({
                "ph": "i", "s": "t", "cat": CAT_LEDGER, "name": format!("{} frame {}", r.name, r.source_seq),
                "pid": pid, "tid": r.tid, "ts": us(r.begin_ns),
                "args": {"source_seq": r.source_seq, "verdict": r.name},
            }),
        };
        out.push(ev);
    }
    let threads: serde_json::Map<String, serde_json::Value> = tids
        .iter()
        .map(|t| (t.to_string(), json!(thread_name(*t))))
        .collect();
    json!({
        "process": process,
        "pid": pid,
        "recorded": ring.total,
        "overwritten": ring.total.saturating_sub(ring.recs.len() as u64),
        "threads": threads,
        "events": out,
    })
}

/// Writes this process's events to `<dir>/<process>-<pid>.json` (temporary name, then renamed) and
/// returns the path; nothing when tracing is off.
pub fn flush() -> std::io::Result<Option<PathBuf>> {
    if !enabled() {
        return Ok(None);
    }
    let Some((dir, process)) = TARGET.lock().ok().and_then(|t| t.clone()) else {
        return Ok(None);
    };
    let value = events(&process);
    let name: String = process
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let path = dir.join(format!("{name}-{}.json", std::process::id()));
    let tmp = dir.join(format!(".{name}-{}.json.tmp", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        serde_json::to_writer(&mut f, &value).map_err(std::io::Error::other)?;
        f.flush()?;
    }
    std::fs::rename(&tmp, &path)?;
    Ok(Some(path))
}

/// [`flush`] at the end of `main`: a file that cannot be written is logged, not fatal.
pub fn finish() {
    match flush() {
        Ok(Some(path)) => tracing::debug!(path = %path.display(), "trace events written"),
        Ok(None) => {}
        Err(e) => tracing::warn!("cannot write this process's trace events: {e}"),
    }
}

/// The layer that records spans: on enter the time goes on the thread's stack, on exit the slice is
/// written to the ring (nested spans nest by time on their thread).
#[derive(Debug, Clone, Copy, Default)]
pub struct SpanLayer;

impl<S: Subscriber + for<'a> LookupSpan<'a>> Layer<S> for SpanLayer {
    fn on_new_span(&self, _attrs: &Attributes<'_>, _id: &Id, _ctx: Context<'_, S>) {}

    fn on_enter(&self, id: &Id, _ctx: Context<'_, S>) {
        let now = now_ns();
        STACK.with(|s| {
            let mut s = s.borrow_mut();
            if s.capacity() == 0 {
                s.reserve(32);
            }
            s.push((id.into_u64(), now));
        });
    }

    fn on_exit(&self, id: &Id, ctx: Context<'_, S>) {
        let now = now_ns();
        let key = id.into_u64();
        let Some(begin) = STACK.with(|s| {
            let mut s = s.borrow_mut();
            let at = s.iter().rposition(|(k, _)| *k == key)?;
            let (_, begin) = s.remove(at);
            Some(begin)
        }) else {
            return;
        };
        let Some(meta) = ctx.metadata(id) else {
            return;
        };
        push(Rec {
            kind: Kind::Span,
            name: meta.name(),
            tid: tid(),
            stage: 0,
            begin_ns: begin,
            end_ns: now,
            frame_id: 0,
            source_seq: 0,
        });
    }
}

/// Which callsites [`SpanLayer`] sees: the spans of prop3d's own crates, at any level.
#[derive(Debug, Clone, Copy, Default)]
pub struct SpanFilter;

impl SpanFilter {
    fn wants(meta: &Metadata<'_>) -> bool {
        meta.is_span() && meta.target().starts_with("prop3d")
    }
}

impl<S> Filter<S> for SpanFilter {
    fn enabled(&self, meta: &Metadata<'_>, _cx: &Context<'_, S>) -> bool {
        Self::wants(meta)
    }

    fn callsite_enabled(&self, meta: &'static Metadata<'static>) -> tracing::subscriber::Interest {
        if Self::wants(meta) {
            tracing::subscriber::Interest::always()
        } else {
            tracing::subscriber::Interest::never()
        }
    }

    fn max_level_hint(&self) -> Option<tracing::level_filters::LevelFilter> {
        Some(tracing::level_filters::LevelFilter::TRACE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With recording on, frames, drops, verdicts and spans come out as Chrome events: slices with a
    /// duration, instants, thread names; a joined frame's slice starts after the previous one ended.
    #[test]
    fn records_become_chrome_events() {
        let dir = tempfile::tempdir().expect("tmp");
        enable(dir.path(), "unit");
        frame(2, "depth/frame", 7, 3, 1_000_000, 5_000_000);
        // Received (joined) before the previous frame ended: starts at its end.
        frame(2, "depth/frame", 8, 4, 2_000_000, 9_000_000);
        dropped("skipped", 9, 5);
        verdict("lost", 6);
        let subscriber = tracing_subscriber::registry().with(SpanLayer.with_filter(SpanFilter));
        tracing::subscriber::with_default(subscriber, || {
            let _outer = tracing::trace_span!("outer").entered();
            let _inner = tracing::trace_span!("inner").entered();
        });
        let path = flush().expect("flush").expect("a file");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("read")).expect("json");
        let events = v["events"].as_array().expect("events");
        let frames: Vec<_> = events.iter().filter(|e| e["cat"] == CAT_FRAME).collect();
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0]["ts"], 1000.0);
        assert_eq!(frames[0]["dur"], 4000.0);
        assert_eq!(
            frames[1]["ts"], 5000.0,
            "clamped to the previous slice's end"
        );
        assert_eq!(frames[1]["args"]["source_seq"], 4);
        assert!(
            events
                .iter()
                .any(|e| e["cat"] == CAT_DROP && e["ph"] == "i")
        );
        assert!(
            events
                .iter()
                .any(|e| e["cat"] == CAT_LEDGER && e["tid"] == LEDGER_TID)
        );
        let spans: Vec<_> = events.iter().filter(|e| e["cat"] == CAT_SPAN).collect();
        let names: Vec<_> = spans
            .iter()
            .map(|e| e["name"].as_str().expect("name"))
            .collect();
        assert_eq!(names, ["inner", "outer"], "the inner span closes first");
        let (o, i) = (spans[1], spans[0]);
        let f = |e: &serde_json::Value, k: &str| e[k].as_f64().expect(k);
        assert!(f(o, "ts") <= f(i, "ts") && f(i, "ts") + f(i, "dur") <= f(o, "ts") + f(o, "dur"));
        assert_eq!(v["threads"]["0"], "ledger");
    }

    use tracing_subscriber::layer::SubscriberExt;
}
