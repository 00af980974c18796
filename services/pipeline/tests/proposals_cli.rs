//! `prop3d proposals` on a real KITTI frame (LIDAR mode, the ground stage's own plane), written to a
//! temporary folder and read back with the KITTI reader: one box per line, best first, each a valid
//! KITTI result row, and the frame's car found by the proposals. Skipped (with a message) when
//! shared/data/kitti is absent.

use std::path::PathBuf;

use prop3d_config::InputMode as Mode;
use prop3d_pipeline::PlaneSource;
use prop3d_pipeline::proposals::{Args, run};
use prop3d_proposals::cli::VariantArg;

fn kitti() -> Option<PathBuf> {
    let k = prop3d_kitti::kitti_root();
    if k.is_none() {
        eprintln!("shared/data/kitti not found: skipping");
    }
    k
}

#[test]
fn offline_command_writes_kitti_result_files() {
    let Some(root) = kitti() else { return };
    let training = root.join("object/training");
    let out = tempfile::tempdir().expect("tempdir");
    let args = Args {
        frame: training.join("000008"),
        ids: None,
        mode: Mode::Lidar,
        k: 300,
        out: out.path().to_path_buf(),
        model: None,
        variant: VariantArg::ClassDependent,
        plane: PlaneSource::Estimate,
        config: None,
        ground_model: None,
    };
    run(&args).expect("prop3d proposals");
    let path = out.path().join("000008.txt");
    let props = prop3d_kitti::read_results(&path).expect("a valid KITTI result file");
    assert!(
        props.len() > 300 && props.len() <= 900,
        "{} boxes",
        props.len()
    );
    // Best first within each class: scores (= -energy) never increase.
    for class in ["Car", "Pedestrian", "Cyclist"] {
        let s: Vec<f64> = props
            .iter()
            .filter(|p| p.kind.name() == class)
            .map(|p| p.score.unwrap_or(f64::NAN))
            .collect();
        assert!(!s.is_empty(), "no {class} proposals");
        assert!(s.windows(2).all(|w| w[0] >= w[1]), "{class} not ranked");
    }
    // The labelled cars of the frame are covered at 3D IoU 0.25 by some proposal.
    let gt = prop3d_kitti::read_labels(&training.join("label_2/000008.txt")).expect("labels");
    let cars: Vec<_> = gt
        .iter()
        .filter(|o| o.kind.name() == "Car" && o.box3d.location[2] < 40.0 && o.occluded <= 1)
        .collect();
    assert!(!cars.is_empty());
    let recalled = cars
        .iter()
        .filter(|g| {
            props
                .iter()
                .any(|p| prop3d_geometry::box3d_iou(&p.box3d, &g.box3d) >= 0.25)
        })
        .count();
    assert!(
        recalled * 2 >= cars.len(),
        "only {recalled} of {} near cars recalled",
        cars.len()
    );
}

#[test]
fn missing_frame_is_a_clear_error() {
    let Some(root) = kitti() else { return };
    let out = tempfile::tempdir().expect("tempdir");
    let args = Args {
        frame: root.join("object/training/999999"),
        ids: None,
        mode: Mode::Lidar,
        k: 10,
        out: out.path().to_path_buf(),
        model: None,
        variant: VariantArg::ClassDependent,
        plane: PlaneSource::Estimate,
        config: None,
        ground_model: None,
    };
    let e = run(&args).expect_err("no such frame");
    assert!(format!("{e:#}").contains("999999"), "{e:#}");
}
