//! `prop3d eval` through `cli::run` / `cli::evaluate` on real KITTI files, with temporary outputs.

use prop3d_kitti::cli::{EvalArgs, evaluate, run};
use prop3d_kitti::kitti_root;
use std::path::PathBuf;

fn setup() -> Option<(PathBuf, tempfile::TempDir, PathBuf)> {
    let Some(root) = kitti_root() else {
        eprintln!("skipping: shared/data/kitti not found");
        return None;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let ids = dir.path().join("ids.txt");
    let list: String = (0..10).map(|i| format!("{i:06}\n")).collect();
    std::fs::write(&ids, list).expect("ids");
    Some((root.join("object"), dir, ids))
}

#[test]
fn eval_writes_json_and_plots() {
    let Some((obj, dir, ids)) = setup() else {
        return;
    };
    let json = dir.path().join("out.json");
    let plots = dir.path().join("plots");
    let args = EvalArgs {
        labels: obj.join("training/label_2"),
        results: obj.join("sample_results_third_party"),
        ids: Some(ids),
        json: Some(json.clone()),
        plots: Some(plots.clone()),
        proposals: false,
        allow_missing: false,
        class_agnostic: false,
    };
    run(&args).expect("run");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parse");
    for class in ["car", "pedestrian", "cyclist"] {
        for m in [
            "ap2d_r11",
            "ap2d_r40",
            "aos_r11",
            "aos_r40",
            "apbev_r11",
            "apbev_r40",
            "ap3d_r11",
            "ap3d_r40",
            "ap3d025_r40",
            "alp1m_r40",
            "alp2m_r40",
        ] {
            for d in ["easy", "moderate", "hard"] {
                let x = v[class][m][d].as_f64().unwrap_or(-1.0);
                assert!((0.0..=100.0).contains(&x), "{class} {m} {d} = {x}");
            }
        }
    }
    let svg = std::fs::read_to_string(plots.join("car_detection_3d.svg")).expect("svg");
    assert!(svg.starts_with("<svg") && svg.contains("moderate"));
    assert!(plots.join("car_orientation.svg").exists());
}

#[test]
fn eval_against_all_labels_file() {
    let Some((obj, _dir, ids)) = setup() else {
        return;
    };
    let args = EvalArgs {
        labels: obj.join("labels_carpedcyc_all_training.txt"),
        results: obj.join("sample_results_third_party"),
        ids: Some(ids),
        json: None,
        plots: None,
        proposals: false,
        allow_missing: false,
        class_agnostic: false,
    };
    let out = evaluate(&args).expect("evaluate");
    // The all-labels file has the same Car rows for these frames, so the Car counts agree with label_2;
    // only Van / DontCare handling can differ.
    assert!(
        out.table.contains("(ground truth: 6 / 12 / 12)"),
        "{}",
        out.table
    );
}

#[test]
fn proposals_mode_and_missing_results() {
    let Some((obj, dir, ids)) = setup() else {
        return;
    };
    let plots = dir.path().join("p");
    let json = dir.path().join("p.json");
    let args = EvalArgs {
        labels: obj.join("training/label_2"),
        results: obj.join("sample_results_third_party"),
        ids: Some(ids.clone()),
        json: Some(json.clone()),
        plots: Some(plots.clone()),
        proposals: true,
        allow_missing: false,
        class_agnostic: false,
    };
    let out = evaluate(&args).expect("proposals");
    let car = &out.json["car"];
    let r100 = car["recall2d_at_100"].as_f64().expect("recall");
    assert!((0.0..=100.0).contains(&r100));
    // A detector's few boxes per frame: recall no longer grows past 100 candidates.
    assert_eq!(car["recall2d_at_100"], car["recall2d_at_2000"]);
    for f in [
        "recall2d_vs_candidates_moderate.svg",
        "recall3d_vs_candidates_moderate.svg",
        "recall_vs_iou_moderate.svg",
        "recall_vs_distance_moderate.svg",
    ] {
        assert!(plots.join(f).exists(), "{f}");
    }
    // An empty results folder: the devkit refuses missing files, and so do we unless asked.
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).expect("mkdir");
    let mut a = args.clone();
    a.results = empty;
    a.proposals = false;
    a.plots = None;
    a.json = None;
    let e = evaluate(&a).expect_err("missing results");
    assert!(format!("{e:#}").contains("000000.txt"), "{e:#}");
    a.allow_missing = true;
    let out = evaluate(&a).expect("allowed");
    assert!(out.table.contains("not evaluated"));
}
