//! Looking at a running pipeline: `prop3d run --trace` (a Chrome trace of a real ~10 s run, loaded and
//! checked), `prop3d topic list|echo|hz` against a real running pipeline, `--log-format json`, and the
//! progress bars' silence off a terminal. Real processes, real iceoryx2 services, the embedded sample.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::{Output, Stdio};
use std::time::Duration;

use common::{Guard, prefix, prop3d, wait_for};
use serde_json::Value;

fn topic(run_dir: &Path, args: &[&str]) -> Output {
    prop3d()
        .arg("topic")
        .args(args)
        .env("PROP3D_RUN_DIR", run_dir)
        .env_remove("PROP3D_BUS_PREFIX")
        .output()
        .expect("prop3d topic")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn f(e: &Value, k: &str) -> f64 {
    e[k].as_f64().unwrap_or_else(|| panic!("{k} in {e}"))
}

/// A ~10 s run (10 frames at 1 Hz, the sample looped) with `--trace` and `--log-format json`: the trace
/// is one valid JSON with a named process per stage, a slice per frame in each stage, stamps that
/// follow the data from stage to stage, frame slices that never overlap on a thread, flows whose ends
/// sit inside slices, and the stages' internal spans. Every log line of the supervisor and the stages
/// is a JSON object.
#[test]
fn a_traced_run_is_one_chrome_trace_with_slices_flows_and_spans() {
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("trace");
    let out_file = dir.path().join("run.trace.json");
    let out = prop3d()
        .args([
            "run",
            "--bus-prefix",
            &p,
            "--rate",
            "1",
            "--loop",
            "--max-frames",
            "10",
        ])
        .arg("--trace")
        .arg(&out_file)
        .args(["--log-format", "json"])
        .env("PROP3D_RUN_DIR", dir.path())
        .env("RUST_LOG", "info")
        .output()
        .expect("run");
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    // --log-format json reaches the stages: every line on stderr is an object with a level.
    let mut lines = 0;
    for line in stderr.lines().filter(|l| !l.trim().is_empty()) {
        let v: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"));
        assert!(v["level"].is_string() && v["fields"].is_object(), "{line}");
        lines += 1;
    }
    assert!(
        stderr.contains("\"sink ready\"") && stderr.contains("trace "),
        "{stderr}"
    );
    assert!(lines > 10, "{stderr}");

    let trace: Value =
        serde_json::from_str(&std::fs::read_to_string(&out_file).expect("trace file"))
            .expect("the trace is valid JSON");
    let ev = trace["traceEvents"].as_array().expect("traceEvents");
    // One named process per stage.
    let mut pid_of: BTreeMap<String, u64> = BTreeMap::new();
    for e in ev
        .iter()
        .filter(|e| e["ph"] == "M" && e["name"] == "process_name")
    {
        let name = e["args"]["name"].as_str().expect("name");
        let stage = name.split(' ').next().expect("stage").to_string();
        assert!(
            pid_of
                .insert(stage, e["pid"].as_u64().expect("pid"))
                .is_none(),
            "{name}"
        );
    }
    let stages = ["source", "depth", "ground", "proposals", "scoring", "sink"];
    assert_eq!(
        pid_of.keys().map(String::as_str).collect::<BTreeSet<_>>(),
        stages.into_iter().collect::<BTreeSet<_>>(),
        "one process per stage"
    );
    assert_eq!(
        pid_of.values().collect::<BTreeSet<_>>().len(),
        6,
        "six distinct pids"
    );
    // Frame slices: each stage process has them; every one has a duration >= 0.
    let frames: Vec<&Value> = ev.iter().filter(|e| e["cat"] == "frame").collect();
    for e in &frames {
        assert_eq!(e["ph"], "X");
        assert!(f(e, "dur") >= 0.0 && f(e, "ts") > 0.0, "{e}");
    }
    let count = |stage: &str| frames.iter().filter(|e| e["pid"] == pid_of[stage]).count();
    let published: usize = stdout
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("frames: published "))
        .and_then(|r| r.split(',').next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("{stdout}"));
    // The source's admission bound may hold a frame back (counted, never published): a slice for each
    // frame it published, at most one per number it attempted.
    assert!(count("source") <= published, "{published} attempted");
    for s in stages {
        assert!(count(s) >= 1, "no frame slice in {s}");
    }
    let delivered = count("sink");
    assert!(
        stdout.contains(&format!("received {delivered},")),
        "the sink's slices are its deliveries: {delivered}\n{stdout}"
    );
    assert!(count("source") >= delivered, "{delivered} delivered");
    // Stamps follow the data: a consumer's slice of a frame starts after its producer's ended.
    let mut by_frame: BTreeMap<u64, BTreeMap<&str, (f64, f64)>> = BTreeMap::new();
    for e in &frames {
        let stage = pid_of
            .iter()
            .find(|(_, p)| e["pid"] == **p)
            .map(|(s, _)| s.as_str())
            .expect("known pid");
        let id = e["args"]["frame_id"].as_u64().expect("frame_id");
        by_frame
            .entry(id)
            .or_default()
            .insert(stage, (f(e, "ts"), f(e, "ts") + f(e, "dur")));
    }
    let hops = [
        ("source", "depth"),
        ("depth", "ground"),
        ("depth", "proposals"),
        ("proposals", "scoring"),
        ("scoring", "sink"),
    ];
    let mut checked = 0;
    for (id, s) in &by_frame {
        for (a, b) in hops {
            if let (Some(pa), Some(pb)) = (s.get(a), s.get(b)) {
                assert!(
                    pb.0 + 0.001 >= pa.1,
                    "frame {id}: {b} starts before {a} ended: {s:?}"
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 5, "{checked} hops checked");
    // On each thread, frame slices are in order and never overlap (so spans nest in them).
    let mut per_thread: BTreeMap<(u64, u64), Vec<(f64, f64)>> = BTreeMap::new();
    for e in &frames {
        per_thread
            .entry((
                e["pid"].as_u64().expect("pid"),
                e["tid"].as_u64().expect("tid"),
            ))
            .or_default()
            .push((f(e, "ts"), f(e, "ts") + f(e, "dur")));
    }
    for (k, v) in &per_thread {
        for w in v.windows(2) {
            assert!(
                w[1].0 + 0.001 >= w[0].1,
                "{k:?}: overlapping frame slices {w:?}"
            );
        }
    }
    // Flows: as many starts as ends, paired by id, each inside a slice of its thread.
    let inside = |e: &Value| {
        ev.iter().any(|x| {
            x["ph"] == "X"
                && x["pid"] == e["pid"]
                && x["tid"] == e["tid"]
                && f(x, "ts") <= f(e, "ts") + 0.001
                && f(e, "ts") <= f(x, "ts") + f(x, "dur") + 0.001
        })
    };
    let starts: Vec<&Value> = ev.iter().filter(|e| e["ph"] == "s").collect();
    let ends: Vec<&Value> = ev.iter().filter(|e| e["ph"] == "f").collect();
    assert_eq!(starts.len(), ends.len());
    assert!(
        starts.len() >= 5 * delivered,
        "{} flows for {delivered} frames",
        starts.len()
    );
    let ids: BTreeSet<_> = starts.iter().map(|e| e["id"].as_u64()).collect();
    assert_eq!(ids.len(), starts.len(), "flow ids are unique");
    for e in starts.iter().chain(&ends) {
        assert!(inside(e), "a flow end outside any slice: {e}");
    }
    // Stage internals as nested spans.
    let spans: BTreeSet<&str> = ev
        .iter()
        .filter(|e| e["cat"] == "span")
        .filter_map(|e| e["name"].as_str())
        .collect();
    for s in [
        "sgm",
        "sgm census",
        "stereo cloud",
        "ground plane",
        "voxel grids",
        "nms",
        "inference",
    ] {
        assert!(spans.contains(s), "no {s:?} span in {spans:?}");
    }
    // The per-process files are under the run directory.
    let files = std::fs::read_dir(dir.path().join(&p).join("trace"))
        .expect("trace dir")
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "json"))
        })
        .count();
    assert_eq!(files, 6, "one file per stage process");
}

/// `prop3d topic list|echo|hz` on a real pipeline running with its own bus prefix: the list shows the
/// topics with their publishers; `echo --once` prints a detection set and a depth frame; `hz` measures
/// the source's 2 Hz and a delay since the sensor stamp. The prefix may come from the environment, and a
/// prefix with no pipeline is exit status 3.
#[test]
fn topic_tools_watch_a_running_pipeline() {
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("topic");
    let run = prop3d()
        .args(["run", "--bus-prefix", &p, "--rate", "2", "--loop"])
        .env("PROP3D_RUN_DIR", dir.path())
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("run");
    let mut run = Guard(run);
    wait_for("the pipeline to be ready", Duration::from_secs(60), || {
        // Every stage is up once the sink delivered a frame.
        common::status_json(dir.path(), &p)
            .is_some_and(|s| s["ledger"]["received"].as_u64() > Some(0))
    });

    let list = topic(dir.path(), &["list", "--bus-prefix", &p]);
    let listed = text(&list.stdout);
    assert!(list.status.success(), "{listed}{}", text(&list.stderr));
    for t in [
        "source/stereo",
        "depth/frame",
        "ground/plane",
        "proposals/boxes",
        "scoring/detections",
    ] {
        let line = listed
            .lines()
            .find(|l| l.starts_with(&format!("{p}prop3d/v1/{t} ")))
            .unwrap_or_else(|| panic!("{t} not listed:\n{listed}"));
        let cols: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(cols[2], "1", "one publisher on {t}: {line}");
    }

    let echo = topic(
        dir.path(),
        &[
            "echo",
            "scoring/detections",
            "--once",
            "--bus-prefix",
            &p,
            "--timeout-s",
            "30",
        ],
    );
    let shown = text(&echo.stdout);
    assert!(echo.status.success(), "{shown}{}", text(&echo.stderr));
    assert!(
        shown.contains(&format!("topic: {p}prop3d/v1/scoring/detections")),
        "{shown}"
    );
    assert!(
        shown.contains("frame: id ")
            && shown.contains("stamps (ms since the sensor stamp): source"),
        "{shown}"
    );
    let n: usize = shown
        .lines()
        .find_map(|l| l.strip_prefix("detections: "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("{shown}"));
    let boxes = shown.lines().filter(|l| l.starts_with("  - ")).count();
    assert_eq!(boxes, n.min(5), "the first boxes: {shown}");
    assert_eq!(shown.matches("---").count(), 1, "--once: {shown}");

    // The prefix from the environment, a stage's name for its topic.
    let depth = prop3d()
        .args(["topic", "echo", "depth", "--once", "--timeout-s", "30"])
        .env("PROP3D_RUN_DIR", dir.path())
        .env("PROP3D_BUS_PREFIX", &p)
        .output()
        .expect("echo depth");
    let shown = text(&depth.stdout);
    assert!(depth.status.success(), "{shown}{}", text(&depth.stderr));
    assert!(
        shown.contains("depth: stereo, disparity 1242x375"),
        "{shown}"
    );

    // Telemetry: every stage publishes about once a second, whatever the frame rate (which the source's
    // admission bound holds down while the debug-built stages are busy).
    let hz = topic(
        dir.path(),
        &["hz", "telemetry", "--bus-prefix", &p, "--duration-s", "5"],
    );
    let report = text(&hz.stdout);
    assert!(hz.status.success(), "{report}{}", text(&hz.stderr));
    let last = report
        .rsplit(&format!("{p}prop3d/v1/telemetry/stats: "))
        .next()
        .expect("report");
    let rate: f64 = last
        .strip_prefix("average rate: ")
        .and_then(|r| r.split(' ').next())
        .and_then(|r| r.parse().ok())
        .unwrap_or_else(|| panic!("{report}"));
    assert!(
        (2.0..=15.0).contains(&rate),
        "six stages at ~1 Hz each: {report}"
    );
    let seen: u64 = last
        .split("messages: ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{report}"));
    assert!(seen >= 10, "{report}");
    // A frame topic: the delay since the sensor stamp is measured.
    let hz = topic(
        dir.path(),
        &["hz", "depth/frame", "--bus-prefix", &p, "--duration-s", "4"],
    );
    let report = text(&hz.stdout);
    assert!(hz.status.success(), "{report}{}", text(&hz.stderr));
    assert!(report.contains("prop3d/v1/depth/frame: "), "{report}");

    let none = topic(dir.path(), &["list", "--bus-prefix", "t-no-such-pipeline"]);
    assert_eq!(none.status.code(), Some(3), "{}", text(&none.stderr));
    let bad = topic(dir.path(), &["echo", "depth/frames", "--bus-prefix", &p]);
    assert!(!bad.status.success() && text(&bad.stderr).contains("depth/frame"));

    common::signal(run.0.id(), libc::SIGINT);
    let st = common::wait_at_most(&mut run.0, Duration::from_secs(60), "the pipeline");
    assert!(
        st.success(),
        "the pipeline was not disturbed by the tools: {st:?}"
    );
}

/// Off a terminal (a pipe, CI) the progress bars write nothing: `prop3d eval`'s stderr is empty.
#[test]
fn progress_bars_are_quiet_off_a_terminal() {
    let d = tempfile::tempdir().expect("tmp");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let labels = root.join("deploy/sample/kitti/object/training/label_2_partial");
    // The labels, scored, as results.
    for e in std::fs::read_dir(&labels).expect("labels") {
        let path = e.expect("entry").path();
        let rows: String = std::fs::read_to_string(&path)
            .expect("label")
            .lines()
            .map(|l| format!("{l} 0.9\n"))
            .collect();
        std::fs::write(d.path().join(path.file_name().expect("name")), rows).expect("write");
    }
    let out = prop3d()
        .arg("eval")
        .arg("--labels")
        .arg(&labels)
        .arg("--results")
        .arg(d.path())
        .env("RUST_LOG", "warn")
        .output()
        .expect("eval");
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("Car"), "{}", text(&out.stdout));
    assert_eq!(text(&out.stderr), "", "nothing on stderr");
}
