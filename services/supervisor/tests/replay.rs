//! `prop3d run --replay BAG`: the ROS 2 bag that rosbags wrote (shared/rosbag/tests/data, three KITTI
//! object frames in mono8 with LIDAR) through the real split pipeline, one process per stage, to KITTI
//! result files named by replay order.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{last_counts, prefix, prop3d, wait_at_most};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/rosbag/tests/data/kitti_stereo_lidar")
}

/// Replays the fixture in `mode` in lockstep and returns the sink's stdout lines and the result dir.
fn replay(mode: &str, bag: &Path) -> (Vec<String>, tempfile::TempDir) {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("results");
    let p = prefix(&format!("replay-{mode}"));
    let mut child = prop3d()
        .arg("run")
        .arg("--replay")
        .arg(bag)
        .args([
            "--mode",
            mode,
            "--lockstep",
            "--rate",
            "max",
            "--bus-prefix",
            &p,
        ])
        .arg("--output")
        .arg(&out)
        .env("PROP3D_RUN_DIR", dir.path())
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn prop3d");
    let stdout = child.stdout.take().expect("stdout");
    let stderr = child.stderr.take().expect("stderr");
    let read = |r: Box<dyn std::io::Read + Send>| {
        std::thread::spawn(move || {
            use std::io::BufRead;
            std::io::BufReader::new(r)
                .lines()
                .map_while(Result::ok)
                .collect::<Vec<String>>()
        })
    };
    let (o, e) = (read(Box::new(stdout)), read(Box::new(stderr)));
    let st = wait_at_most(&mut child, Duration::from_secs(600), "the replay");
    let (lines, errs) = (o.join().expect("stdout"), e.join().expect("stderr"));
    assert!(
        st.success(),
        "{mode}: {st}\n{}\n{}",
        lines.join("\n"),
        errs.join("\n")
    );
    assert!(
        errs.iter().any(|l| l.contains("bag replayed")),
        "{}",
        errs.join("\n")
    );
    (lines, dir)
}

fn detections(dir: &Path) -> Vec<(String, usize)> {
    (0..3)
        .map(|i| {
            let name = format!("{i:06}.txt");
            let text = std::fs::read_to_string(dir.join("results").join(&name))
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            for line in text.lines() {
                let f: Vec<&str> = line.split_whitespace().collect();
                assert_eq!(f.len(), 16, "{line}");
                assert!(["Car", "Pedestrian", "Cyclist"].contains(&f[0]), "{line}");
            }
            (name, text.lines().count())
        })
        .collect()
}

#[test]
fn a_ros2_bag_replays_through_the_split_pipeline_to_detections_named_by_replay_order() {
    for mode in ["stereo", "lidar"] {
        let (lines, dir) = replay(mode, &fixture());
        let c = last_counts(&lines);
        assert_eq!(
            (c.published, c.received, c.skipped, c.lost, c.rejected),
            (3, 3, 0, 0, 0),
            "{mode}: {}",
            lines.join("\n")
        );
        let per_frame = detections(dir.path());
        // Seven cars in 000107 (frame 0), eight in 000632, six in 000712: every frame has some.
        assert!(
            per_frame.iter().all(|(_, n)| *n > 0),
            "{mode}: {per_frame:?}"
        );
    }
}

#[test]
fn a_single_mcap_file_replays_in_hybrid_mode_and_a_bag_of_the_wrong_type_is_named() {
    let (lines, dir) = replay("hybrid", &fixture().join("kitti_stereo_lidar.mcap"));
    assert_eq!(last_counts(&lines).received, 3, "{}", lines.join("\n"));
    assert!(detections(dir.path()).iter().any(|(_, n)| *n > 0));

    // A topic configured to one of another type fails the run at start-up, naming it.
    let d = tempfile::tempdir().expect("tmp");
    let cfg = d.path().join("wrong.toml");
    std::fs::write(
        &cfg,
        "[pipeline]\nmode = \"stereo\"\nstages = [\"source\", \"sink\"]\n\
         [source.mcap]\nright_image = \"/lidar/points\"\n",
    )
    .expect("cfg");
    let out = prop3d()
        .arg("run")
        .arg("--config")
        .arg(&cfg)
        .arg("--replay")
        .arg(fixture())
        .args(["--bus-prefix", &prefix("replay-wrong")])
        .env("PROP3D_RUN_DIR", d.path())
        .output()
        .expect("run");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("/lidar/points")
            && stderr.contains("sensor_msgs/msg/PointCloud2")
            && stderr.contains("expected sensor_msgs/msg/Image"),
        "{stderr}"
    );
}
