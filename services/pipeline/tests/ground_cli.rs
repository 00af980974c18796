//! The ground stage's offline commands on real KITTI files, with the depth stage's processor making their
//! depth frames (skipped with a message when the data is absent).

use std::path::PathBuf;

use prop3d_ground::cli::{Args, TrainArgs};
use prop3d_ground::{Mode, plane};
use prop3d_pipeline::commands as cli;

fn kitti() -> Option<PathBuf> {
    let k = prop3d_kitti::kitti_root();
    if k.is_none() {
        eprintln!("shared/data/kitti not found: skipping");
    }
    k
}

fn args(frame: PathBuf, mode: Mode, out: PathBuf) -> Args {
    Args {
        frame,
        mode,
        out,
        model: None,
        config: None,
        disparity: None,
    }
}

fn to_f32(p: [f64; 4]) -> [f32; 4] {
    plane::normalise(p).expect("plane")
}

#[test]
fn lidar_mode_writes_a_kitti_plane_close_to_the_reference() {
    let Some(k) = kitti() else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let obj = k.join("object/training");
    // 000000 is a train-split frame (the regions were tuned on it; the val frames are in docs/evaluation.md).
    let out = dir.path().join("plane.txt");
    cli::ground(&args(obj.join("000000"), Mode::Lidar, out.clone())).expect("run");
    let got = to_f32(prop3d_kitti::read_plane(&out).expect("our file parses as a KITTI plane"));
    let reference =
        to_f32(prop3d_kitti::read_plane(&obj.join("planes/000000.txt")).expect("reference"));
    assert!(plane::normal_angle_deg(&got, &reference) < 1.0);
    assert!(plane::height_error_at(&got, &reference, 20.0) < 0.15);
}

#[test]
fn stereo_and_hybrid_modes_agree_with_the_lidar_fit() {
    let Some(k) = kitti() else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let frame = k.join("object/training/000107");
    let mut planes = Vec::new();
    for mode in [Mode::Lidar, Mode::Stereo, Mode::Hybrid] {
        let out = dir.path().join(format!("{mode:?}.txt"));
        cli::ground(&args(frame.clone(), mode, out.clone())).expect("run");
        planes.push(to_f32(prop3d_kitti::read_plane(&out).expect("plane file")));
    }
    for p in &planes[1..] {
        assert!(
            plane::normal_angle_deg(p, &planes[0]) < 2.0,
            "{p:?} vs {:?}",
            planes[0]
        );
        assert!(plane::height_error_at(p, &planes[0], 20.0) < 0.25);
    }
}

#[test]
fn missing_frame_is_an_error_naming_the_file() {
    let Some(k) = kitti() else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let e = cli::ground(&args(
        k.join("object/training/999999"),
        Mode::Lidar,
        dir.path().join("p.txt"),
    ))
    .expect_err("no such frame");
    assert!(format!("{e:#}").contains("999999"), "{e:#}");
}

#[test]
fn training_smoke_run_writes_a_loadable_model_and_card() {
    let Some(k) = kitti() else { return };
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("m.json");
    let card = dir.path().join("m.md");
    let a = TrainArgs {
        kitti: Some(k),
        out: out.clone(),
        card: Some(card.clone()),
        epochs: 60,
        seed: 1,
        limit: Some(1),
        config: None,
    };
    let report = cli::train_ground(&a).expect("train");
    assert!(report.train.y.len() > 1000 && report.held_out.y.len() > 100);
    assert!(
        report.held_out_accuracy > 0.7,
        "held-out accuracy {}",
        report.held_out_accuracy
    );
    prop3d_ground::mlp::Mlp::load(&out).expect("model loads");
    let text = std::fs::read_to_string(&card).expect("card");
    assert!(text.contains("held out"));
}
