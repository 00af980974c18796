//! Pictures from the real `prop3d` binary: `prop3d view` running detection on the sample's object
//! frame, and `prop3d run --viz` (the painter process beside the split pipeline, and the in-process
//! run) writing a picture per frame and the latency plot. Real stage processes, real iceoryx2 services,
//! each test with its own bus prefix and run directory.

mod common;

use std::path::Path;

use common::{prefix, prop3d};

fn png_size(path: &Path) -> (u32, u32) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    (img.width(), img.height())
}

#[test]
fn view_runs_detection_on_a_frame_and_names_a_missing_one() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let frame = root.join("deploy/sample/kitti/object/training/000107");
    let d = tempfile::tempdir().expect("tmp");
    let out = prop3d()
        .arg("view")
        .arg("--frame")
        .arg(&frame)
        .args(["--mode", "lidar"])
        .arg("--out")
        .arg(d.path())
        .output()
        .expect("view");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let (w, h) = png_size(&d.path().join("000107.png"));
    assert!(w > 1242 && h > 375, "{w}x{h}");
    let out = prop3d()
        .arg("view")
        .arg("--frame")
        .arg(d.path().join("000999"))
        .arg("--out")
        .arg(d.path())
        .output()
        .expect("view");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("000999"), "{stderr}");
}

#[test]
fn run_viz_paints_frames_beside_the_split_pipeline_and_plots_latency() {
    let run_dir = tempfile::tempdir().expect("tmp");
    let viz = run_dir.path().join("viz");
    let p = prefix("viz");
    let out = prop3d()
        .args(["run", "--bus-prefix", &p, "--lockstep", "--max-frames", "2"])
        .arg("--viz")
        .arg(&viz)
        .env("PROP3D_RUN_DIR", run_dir.path())
        .env("RUST_LOG", "info")
        .output()
        .expect("run");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stderr.contains("picture painter started"), "{stderr}");
    let (w, h) = png_size(&viz.join("latency.png"));
    assert_eq!((w, h), (960, 680));
    // The embedded frames are 000035, 000360, ...: in lockstep the painter sees both.
    let frames: Vec<_> = std::fs::read_dir(&viz)
        .expect("viz dir")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("0000") && n.ends_with(".png"))
        .collect();
    assert!(
        !frames.is_empty(),
        "no frame pictures: {frames:?}\n{stderr}"
    );
    for f in &frames {
        let (w, h) = png_size(&viz.join(f));
        assert!(w > 1000 && h > 300, "{f}: {w}x{h}");
    }
}

#[test]
fn run_in_process_viz_paints_every_frame() {
    let run_dir = tempfile::tempdir().expect("tmp");
    let viz = run_dir.path().join("viz");
    let out = prop3d()
        .args(["run", "--in-process", "--max-frames", "2"])
        .arg("--viz")
        .arg(&viz)
        .env("PROP3D_RUN_DIR", run_dir.path())
        .output()
        .expect("run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    for f in ["000035.png", "000360.png", "latency.png"] {
        assert!(viz.join(f).is_file(), "{f} missing");
    }
}
