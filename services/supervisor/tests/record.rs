//! `prop3d record` and `prop3d run --output-mcap` on the real split pipeline, then `prop3d run --replay`
//! of the recording in lockstep: the same detections, frame for frame. The inputs are the ROS 2 bag that
//! rosbags wrote (three KITTI object frames, mono8, LIDAR, calibration from camera infos and /tf_static)
//! and the shipped KITTI object frame 000107 (rgb8, P2 with Tx != 0, R0_rect, Tr_velo_to_cam).

mod common;

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use common::{Guard, last_counts, object_sample, prefix, prop3d, signal, wait_at_most};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/rosbag/tests/data/kitti_stereo_lidar")
}

/// Runs `prop3d run ARGS` in lockstep to the end in its own run directory; returns its stdout lines.
fn run(args: &[&str], run_dir: &Path) -> Vec<String> {
    let out = prop3d()
        .arg("run")
        .args(args)
        .args(["--lockstep", "--rate", "max"])
        .env("PROP3D_RUN_DIR", run_dir)
        .env("RUST_LOG", "info")
        .output()
        .expect("run prop3d");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{args:?}: {}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout.lines().map(str::to_string).collect()
}

/// The result files of a directory, in name order (replay order for a bag).
fn results(dir: &Path) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| {
            let p = e.expect("entry").path();
            let text = std::fs::read_to_string(&p).expect("result");
            (p.file_name().expect("name").to_string_lossy().into(), text)
        })
        .collect();
    v.sort();
    v
}

/// Messages per topic in a bag, read with prop3d's reader (which checks every schema it is asked for).
fn topic_counts(bag: &Path) -> BTreeMap<String, u64> {
    assert!(
        prop3d_rosbag::bag::read_summary(bag)
            .expect("readable")
            .is_some(),
        "{}: no summary section: the recording was not finalised",
        bag.display()
    );
    let mut r = prop3d_rosbag::BagReader::open(bag, 64 << 20).expect("open");
    let mut buf = Vec::new();
    let mut counts = BTreeMap::new();
    while let Some(m) = r.next_into(&mut buf).expect("message") {
        *counts.entry(r.topic(m.topic).name.clone()).or_insert(0) += 1;
    }
    counts
}

fn assert_same_detections(a: &[(String, String)], b: &[(String, String)]) {
    assert_eq!(a.len(), b.len(), "{a:?}\n{b:?}");
    for ((na, ta), (nb, tb)) in a.iter().zip(b) {
        assert!(!ta.is_empty(), "{na}: no detections to compare");
        assert_eq!(ta, tb, "{na} (original) vs {nb} (replay of the recording)");
    }
}

#[test]
fn a_recording_beside_a_bag_replay_replays_in_lockstep_to_the_same_detections() {
    let dir = tempfile::tempdir().expect("tmp");
    let rec = dir.path().join("rec.mcap");
    let p = prefix("record");
    let mut recorder = Guard(
        prop3d()
            .args(["record", "--bus-prefix", &p, "--out"])
            .arg(&rec)
            .env("RUST_LOG", "info")
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn prop3d record"),
    );
    let stderr = recorder.0.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    let log = std::thread::spawn(move || {
        let mut lines = Vec::new();
        for l in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if l.contains("recording") {
                let _ = tx.send(());
            }
            lines.push(l);
        }
        lines
    });
    rx.recv_timeout(Duration::from_secs(60))
        .expect("the recorder subscribed");

    let a = dir.path().join("a");
    let a_run = dir.path().join("run-a");
    let lines = run(
        &[
            "--replay",
            fixture().to_str().expect("utf8"),
            "--mode",
            "hybrid",
            "--bus-prefix",
            &p,
            "--output",
            a.to_str().expect("utf8"),
        ],
        &a_run,
    );
    assert_eq!(last_counts(&lines).received, 3, "{}", lines.join("\n"));
    signal(recorder.0.id(), libc::SIGINT);
    let st = wait_at_most(&mut recorder.0, Duration::from_secs(60), "the recorder");
    let log = log.join().expect("log").join("\n");
    assert!(st.success(), "{st}\n{log}");
    assert!(log.contains("recording finalised"), "{log}");

    let counts = topic_counts(&rec);
    for topic in [
        "/camera/left/image_rect",
        "/camera/right/image_rect",
        "/camera/left/camera_info",
        "/camera/right/camera_info",
        "/lidar/points",
        "/prop3d/calibration",
        "/prop3d/ground_plane",
        "/prop3d/detections",
        "/prop3d/markers",
        "/prop3d/annotations",
        "/prop3d/latency",
    ] {
        assert_eq!(counts.get(topic), Some(&3), "{topic}: {counts:?}");
    }
    assert_eq!(counts.get("/tf_static"), Some(&1), "{counts:?}");

    let b = dir.path().join("b");
    let lines = run(
        &[
            "--replay",
            rec.to_str().expect("utf8"),
            "--mode",
            "hybrid",
            "--bus-prefix",
            &prefix("record-b"),
            "--output",
            b.to_str().expect("utf8"),
        ],
        &dir.path().join("run-b"),
    );
    assert_eq!(last_counts(&lines).received, 3, "{}", lines.join("\n"));
    assert_same_detections(&results(&a), &results(&b));
}

#[test]
fn run_output_mcap_of_a_kitti_frame_replays_in_lockstep_to_the_same_detections() {
    let dir = tempfile::tempdir().expect("tmp");
    let cfg = dir.path().join("hybrid.toml");
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\nmode = \"hybrid\"\nstages = [\"source\", \"depth\", \"ground\", \"proposals\", \"scoring\", \"sink\"]\n[source]\ndataset = {}\nlayout = \"object\"\n",
            object_sample()
        ),
    )
    .expect("config");
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let rec = dir.path().join("000107.mcap");
    run(
        &[
            "--config",
            cfg.to_str().expect("utf8"),
            "--bus-prefix",
            &prefix("out-mcap"),
            "--output",
            a.to_str().expect("utf8"),
            "--output-mcap",
            rec.to_str().expect("utf8"),
        ],
        &dir.path().join("run-a"),
    );
    let counts = topic_counts(&rec);
    assert_eq!(counts.get("/prop3d/detections"), Some(&1), "{counts:?}");
    assert_eq!(
        counts.get("/camera/left/image_rect"),
        Some(&1),
        "{counts:?}"
    );
    run(
        &[
            "--replay",
            rec.to_str().expect("utf8"),
            "--mode",
            "hybrid",
            "--bus-prefix",
            &prefix("out-mcap-b"),
            "--output",
            b.to_str().expect("utf8"),
        ],
        &dir.path().join("run-b"),
    );
    let (ra, rb) = (results(&a), results(&b));
    assert_eq!(ra[0].0, "000107.txt");
    assert_eq!(rb[0].0, "000000.txt");
    assert_same_detections(&ra, &rb);
}

#[test]
fn record_stops_at_its_duration_with_a_finalised_file_and_refuses_unknown_topics() {
    let dir = tempfile::tempdir().expect("tmp");
    let rec = dir.path().join("empty.mcap");
    let mut child = prop3d()
        .args([
            "record",
            "--duration",
            "0.5",
            "--bus-prefix",
            &prefix("dur"),
        ])
        .arg("--out")
        .arg(&rec)
        .spawn()
        .expect("spawn");
    let st = wait_at_most(&mut child, Duration::from_secs(30), "record --duration");
    assert!(st.success(), "{st}");
    assert!(topic_counts(&rec).is_empty());

    let out = prop3d()
        .args([
            "record",
            "--duration",
            "1",
            "--topics",
            "/prop3d/detections,/camera/left",
        ])
        .arg("--out")
        .arg(dir.path().join("x.mcap"))
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unknown topic \"/camera/left\"") && err.contains("/prop3d/markers"),
        "{err}"
    );
}
