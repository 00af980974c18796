//! `prop3d run --trace FILE`: one Chrome trace JSON of the whole run, for ui.perfetto.dev.
//!
//! The supervisor gives every stage it starts `PROP3D_TRACE_DIR=<run dir>/trace`; each stage process then
//! records its frames (one slice per frame from its stamp), the frames it dropped, and its `tracing`
//! spans (prop3d_telemetry::trace), and writes `<instance>-<pid>.json` there when it stops. After the
//! stages stopped, [`Trace::finish`] merges these files into FILE:
//!
//! - one `pid` per stage process (a restarted or swapped stage is a second process of the same name),
//!   named and sorted in pipeline order, its threads named from `/proc`;
//! - `ts` in µs on CLOCK_MONOTONIC, the clock of every stamp, so processes line up without conversion;
//! - flow events (`ph` `s`/`f`, bound to the enclosing slices) from each stage's slice of a frame to the
//!   next stage's slice of the same frame id: source -> depth -> ground -> proposals -> scoring -> sink;
//! - skipped and rejected frames as instants where they were dropped, and the ledger's verdicts (skipped,
//!   rejected, lost) as instants on the sink's `ledger` track.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::Context;
use serde_json::{Value, json};

/// The folder the stages of this run write their events to, once `--trace` asked for it.
static STAGE_DIR: OnceLock<PathBuf> = OnceLock::new();

/// The trace folder a stage is started with (`PROP3D_TRACE_DIR`), if this run is traced.
pub fn stage_dir() -> Option<&'static Path> {
    STAGE_DIR.get().map(PathBuf::as_path)
}

/// A traced run: where the stages write, and the file the merge goes to.
#[derive(Debug)]
pub struct Trace {
    dir: PathBuf,
    out: PathBuf,
}

impl Trace {
    /// Prepares `<run dir>/trace` (emptied of an earlier run's files) and checks that `out` can be
    /// written, before any stage starts.
    pub fn start(run_dir: &Path, out: &Path) -> anyhow::Result<Self> {
        let out = if out.is_relative() {
            std::env::current_dir()
                .context("--trace: the current directory")?
                .join(out)
        } else {
            out.to_path_buf()
        };
        let parent = out.parent().unwrap_or(Path::new("/"));
        anyhow::ensure!(
            parent.is_dir(),
            "--trace {}: the folder {} does not exist",
            out.display(),
            parent.display()
        );
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&out)
            .with_context(|| format!("--trace {}: cannot write it", out.display()))?;
        let dir = run_dir.join("trace");
        prop3d_config::rundir::ensure(&dir)?;
        for entry in std::fs::read_dir(&dir).with_context(|| format!("{}", dir.display()))? {
            let path = entry?.path();
            if path.extension().is_some_and(|e| e == "json" || e == "tmp") {
                std::fs::remove_file(&path)
                    .with_context(|| format!("removing the old trace file {}", path.display()))?;
            }
        }
        let _ = STAGE_DIR.set(dir.clone());
        Ok(Self { dir, out })
    }

    /// Merges the stages' files into the trace file; returns a line for the log.
    pub fn finish(&self) -> anyhow::Result<String> {
        let (trace, summary) = merge(&self.dir)?;
        let text = serde_json::to_vec(&trace).context("writing the trace")?;
        std::fs::write(&self.out, text)
            .with_context(|| format!("writing the trace {}", self.out.display()))?;
        Ok(format!(
            "trace {}: {summary}; open it in https://ui.perfetto.dev",
            self.out.display()
        ))
    }
}

/// The order of the stages' processes in the trace.
fn sort_index(process: &str) -> u64 {
    crate::cli::STAGES
        .iter()
        .position(|s| *s == process)
        .map_or(100, |k| k as u64 + 1)
}

/// Merges every `*.json` of `dir` (one per process) into one Chrome trace, with names, order and flows.
/// Returns the trace and a summary (processes, slices, flows, instants).
pub fn merge(dir: &Path) -> anyhow::Result<(Value, String)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    files.sort();
    let mut events: Vec<Value> = Vec::new();
    let mut overwritten = 0u64;
    let mut processes = Vec::new();
    for path in &files {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut v: Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let pid = v["pid"].as_u64().unwrap_or(0);
        let process = v["process"].as_str().unwrap_or("process").to_string();
        overwritten += v["overwritten"].as_u64().unwrap_or(0);
        events.push(json!({"ph": "M", "name": "process_name", "pid": pid,
                           "args": {"name": format!("{process} ({pid})")}}));
        events.push(json!({"ph": "M", "name": "process_sort_index", "pid": pid,
                           "args": {"sort_index": sort_index(&process)}}));
        if let Some(threads) = v["threads"].as_object() {
            for (tid, name) in threads {
                let tid: u64 = tid.parse().unwrap_or(0);
                events.push(
                    json!({"ph": "M", "name": "thread_name", "pid": pid, "tid": tid,
                                   "args": {"name": name}}),
                );
            }
        }
        if let Some(list) = v.get_mut("events").and_then(Value::as_array_mut) {
            events.append(list);
        }
        processes.push(process);
    }
    // Flows: each frame's slices in pipeline order (stage, then time), an arrow from each to the next.
    // Per frame id: (stage rank, ts, dur, pid, tid) of each of its slices.
    type Slice = (u64, f64, f64, u64, u64);
    let mut by_frame: BTreeMap<u64, Vec<Slice>> = BTreeMap::new();
    for e in &events {
        if e["cat"] != prop3d_telemetry::trace::CAT_FRAME {
            continue;
        }
        let (Some(frame), Some(ts), Some(dur)) = (
            e["args"]["frame_id"].as_u64(),
            e["ts"].as_f64(),
            e["dur"].as_f64(),
        ) else {
            continue;
        };
        let stage = e["args"]["stage"].as_u64().unwrap_or(0);
        let (pid, tid) = (
            e["pid"].as_u64().unwrap_or(0),
            e["tid"].as_u64().unwrap_or(0),
        );
        by_frame
            .entry(frame)
            .or_default()
            .push((stage, ts, dur, pid, tid));
    }
    let slices = by_frame.values().map(Vec::len).sum::<usize>();
    let mut flow_id = 0u64;
    for hops in by_frame.values_mut() {
        hops.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        for pair in hops.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            flow_id += 1;
            // Out of the end of one slice, into the start of the next (both inside their slices).
            events.push(
                json!({"ph": "s", "cat": "flow", "name": "frame", "id": flow_id,
                               "pid": a.3, "tid": a.4, "ts": a.1 + a.2 * 0.999, "bp": "e"}),
            );
            events.push(
                json!({"ph": "f", "cat": "flow", "name": "frame", "id": flow_id,
                               "pid": b.3, "tid": b.4, "ts": b.1, "bp": "e"}),
            );
        }
    }
    let instants = events.iter().filter(|e| e["ph"] == "i").count();
    let spans = events
        .iter()
        .filter(|e| e["cat"] == prop3d_telemetry::trace::CAT_SPAN)
        .count();
    let mut summary = format!(
        "{} processes ({}), {slices} frame slices, {flow_id} flows, {spans} spans, {instants} \
         dropped or lost frames",
        files.len(),
        processes.join(", ")
    );
    if overwritten > 0 {
        summary.push_str(&format!(
            ", {overwritten} oldest events overwritten (ring full)"
        ));
    }
    let trace = json!({
        "traceEvents": events,
        "displayTimeUnit": "ms",
        "otherData": {"producer": "prop3d run --trace", "clock": "CLOCK_MONOTONIC"},
    });
    Ok((trace, summary))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, v: Value) {
        std::fs::write(dir.join(name), v.to_string()).expect("write");
    }

    fn slice(pid: u64, stage: u64, frame: u64, ts: f64, dur: f64) -> Value {
        json!({"ph": "X", "cat": "frame", "name": format!("frame {frame}"), "pid": pid, "tid": pid,
               "ts": ts, "dur": dur, "args": {"frame_id": frame, "source_seq": frame, "stage": stage}})
    }

    /// Two processes' files become one trace: named processes in pipeline order, and a flow from the
    /// source's slice of a frame into the depth stage's slice of the same frame, inside both.
    #[test]
    fn files_merge_with_names_order_and_flows() {
        let dir = tempfile::tempdir().expect("tmp");
        write(
            dir.path(),
            "depth-20.json",
            json!({"process": "depth", "pid": 20, "threads": {"20": "prop3d"},
                   "events": [slice(20, 2, 7, 150.0, 100.0)]}),
        );
        write(
            dir.path(),
            "source-10.json",
            json!({"process": "source", "pid": 10, "threads": {"10": "prop3d"},
                   "events": [slice(10, 1, 7, 100.0, 20.0), slice(10, 1, 8, 200.0, 20.0)]}),
        );
        let (trace, summary) = merge(dir.path()).expect("merge");
        let ev = trace["traceEvents"].as_array().expect("events");
        let name = |pid: u64| {
            ev.iter()
                .find(|e| e["name"] == "process_name" && e["pid"] == pid)
                .map(|e| e["args"]["name"].clone())
        };
        assert_eq!(name(10), Some(json!("source (10)")));
        assert_eq!(name(20), Some(json!("depth (20)")));
        let s: Vec<_> = ev.iter().filter(|e| e["ph"] == "s").collect();
        let f: Vec<_> = ev.iter().filter(|e| e["ph"] == "f").collect();
        assert_eq!(
            (s.len(), f.len()),
            (1, 1),
            "frame 8 has one slice only: no flow"
        );
        assert_eq!(s[0]["pid"], 10);
        assert_eq!(f[0]["pid"], 20);
        assert_eq!(s[0]["id"], f[0]["id"]);
        let ts = |e: &Value| e["ts"].as_f64().expect("ts");
        assert!(ts(s[0]) > 100.0 && ts(s[0]) < 120.0);
        assert_eq!(ts(f[0]), 150.0);
        assert!(summary.contains("2 processes") && summary.contains("3 frame slices"));
    }
}
