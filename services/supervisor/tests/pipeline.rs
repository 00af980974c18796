//! The real `prop3d` binary, real stage processes, real iceoryx2 services, the embedded KITTI sample.
//! Each test uses its own bus prefix and run directory.

mod common;

use std::path::Path;
use std::process::Output;

use common::{prefix, prop3d};

fn run_to_end(args: &[&str], run_dir: &Path) -> Output {
    prop3d()
        .args(args)
        .env("PROP3D_RUN_DIR", run_dir)
        .env("RUST_LOG", "info")
        .output()
        .expect("run prop3d")
}

fn summary_counts(stdout: &str) -> (u64, u64, u64, u64) {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with("frames: published"))
        .unwrap_or_else(|| panic!("no summary in:\n{stdout}"));
    let num = |key: &str| -> u64 {
        let rest = &line[line.find(key).expect(key) + key.len()..];
        rest.trim_start()
            .split(|c: char| !c.is_ascii_digit())
            .next()
            .and_then(|d| d.parse().ok())
            .expect("number")
    };
    (
        num("published"),
        num("received"),
        num("skipped"),
        num("lost"),
    )
}

#[test]
fn the_default_pipeline_runs_the_embedded_sample_as_separate_processes() {
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("default");
    // The test binary is unoptimised (dev profile): replay slowly so the depth stage keeps up more often.
    let out = run_to_end(&["run", "--bus-prefix", &p, "--rate", "1"], dir.path());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    let (published, received, skipped, lost) = summary_counts(&stdout);
    assert_eq!(published, 4, "{stdout}");
    assert_eq!(lost, 0, "{stdout}");
    // Frames are delivered or skipped by a stage that fell behind (newest wins; with two consumers of the
    // depth frame, one frame can be skipped twice, so the counts need not add up to 4).
    assert!((1..=4).contains(&received), "{stdout}");
    assert!(
        received == 4 || skipped > 0,
        "frames vanished without a count:\n{stdout}"
    );
    assert!(
        stdout.contains("end-to-end") && stdout.contains("stage depth"),
        "{stdout}"
    );
    let frame_lines = stdout.lines().filter(|l| l.starts_with("frame 00")).count();
    assert_eq!(frame_lines as u64, received, "{stdout}");
    // Separate processes: the supervisor reported a distinct pid for each stage.
    assert!(
        stderr.contains("ready stage=sink pid=") && stderr.contains("ready stage=source pid="),
        "{stderr}"
    );
}

#[test]
fn the_in_process_baseline_runs_the_same_sample() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = run_to_end(&["run", "--in-process"], dir.path());
    // (the same per-frame processors as the daemons: source, depth, ground, proposals)
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    let (published, received, _, _) = summary_counts(&stdout);
    assert_eq!((published, received), (4, 4));
}

/// The bundled sample carries stereo and LIDAR for every frame: each mode of the embedded default
/// delivers detections out of the box (issue 17, part 7), written as KITTI result files.
#[test]
fn every_mode_of_the_embedded_default_delivers_detections() {
    for mode in ["lidar", "hybrid"] {
        let dir = tempfile::tempdir().expect("tmp");
        let results = dir.path().join("results");
        let p = prefix(mode);
        let out = run_to_end(
            &[
                "run",
                "--bus-prefix",
                &p,
                "--mode",
                mode,
                "--lockstep",
                "--max-frames",
                "2",
                "--output",
                results.to_str().expect("utf8"),
            ],
            dir.path(),
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{mode}:\n{stdout}\n{stderr}");
        assert_eq!(
            summary_counts(&stdout),
            (2, 2, 0, 0),
            "{mode}: every frame delivered:\n{stdout}"
        );
        // The first two frames of the sample, each with at least one car found.
        for id in ["000035", "000360"] {
            let text = std::fs::read_to_string(results.join(format!("{id}.txt")))
                .unwrap_or_else(|e| panic!("{mode}: {id}.txt: {e}\n{stderr}"));
            assert!(
                text.lines().any(|l| l.starts_with("Car ")),
                "{mode}: no car in {id}.txt:\n{text}"
            );
        }
    }
}

fn write(path: &Path, bytes: &[u8]) {
    std::fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
    std::fs::write(path, bytes).expect("write");
}

#[test]
fn corrupt_input_files_are_named_skipped_and_counted_while_the_source_goes_on() {
    let sample =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/sample/kitti/object/training");
    let data = tempfile::tempdir().expect("tmp");
    let t = data.path().join("training");
    let png = std::fs::read(sample.join("image_2/000107.png")).expect("png");
    let png3 = std::fs::read(sample.join("image_3/000107.png")).expect("png");
    let calib = std::fs::read_to_string(sample.join("calib/000107.txt")).expect("calib");
    let velo = std::fs::read(sample.join("velodyne/000107.bin")).expect("bin");
    // 000001: good. 000002: truncated left PNG. 000003: calib without P2. 000004: .bin of 15 bytes extra.
    // 000005: good.
    for id in ["000001", "000002", "000003", "000004", "000005"] {
        write(&t.join(format!("image_2/{id}.png")), &png);
        write(&t.join(format!("image_3/{id}.png")), &png3);
        write(&t.join(format!("calib/{id}.txt")), calib.as_bytes());
        write(&t.join(format!("velodyne/{id}.bin")), &velo);
    }
    write(&t.join("image_2/000002.png"), &png[..png.len() / 3]);
    let no_p2: String = calib
        .lines()
        .filter(|l| !l.starts_with("P2:"))
        .map(|l| format!("{l}\n"))
        .collect();
    write(&t.join("calib/000003.txt"), no_p2.as_bytes());
    let mut bad = velo.clone();
    bad.extend_from_slice(&[0u8; 15]);
    write(&t.join("velodyne/000004.bin"), &bad);

    let cfg = data.path().join("pipeline.toml");
    std::fs::write(
        &cfg,
        "[pipeline]\nmode = \"hybrid\"\n[source]\ndataset = \".\"\nlayout = \"object\"\nrate = \"max\"\n",
    )
    .expect("cfg");
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("corrupt");
    let out = run_to_end(
        &[
            "run",
            "--config",
            cfg.to_str().expect("utf8"),
            "--bus-prefix",
            &p,
        ],
        dir.path(),
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stderr.contains("image_2/000002.png"), "{stderr}");
    assert!(
        stderr.contains("calib/000003.txt") && stderr.contains("P2"),
        "{stderr}"
    );
    assert!(stderr.contains("velodyne/000004.bin"), "{stderr}");
    let (published, received, _, lost) = summary_counts(&stdout);
    // Every frame the source numbered is published, the bad ones as rejected: 5 = 2 + 3.
    assert_eq!((published, received, lost), (5, 2, 0), "{stdout}");
    assert!(stdout.contains("rejected 3"), "{stdout}");
}

#[test]
fn an_unknown_config_key_is_an_error_that_names_it() {
    let d = tempfile::tempdir().expect("tmp");
    let cfg = d.path().join("bad.toml");
    std::fs::write(&cfg, "[source]\nrate = \"10\"\nframerate = 5\n").expect("cfg");
    let out = run_to_end(&["run", "--config", cfg.to_str().expect("utf8")], d.path());
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("framerate") && stderr.contains("bad.toml") && stderr.contains("[source]"),
        "{stderr}"
    );

    std::fs::write(&cfg, "[sorce]\nrate = \"10\"\n").expect("cfg");
    let out = run_to_end(&["run", "--config", cfg.to_str().expect("utf8")], d.path());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("sorce"));
}

#[test]
fn detect_writes_kitti_results_for_a_frame_and_names_what_is_missing() {
    let d = tempfile::tempdir().expect("tmp");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let frame = root.join("deploy/sample/kitti/object/training/000107");
    let model = root.join("services/scoring/tests/data/tiny-rgb.onnx");
    let out_dir = d.path().join("det");
    let props_dir = d.path().join("props");
    let out = prop3d()
        .arg("detect")
        .arg("--frame")
        .arg(&frame)
        .args(["--mode", "lidar", "--k", "200", "--score-threshold", "0"])
        .arg("--model")
        .arg(&model)
        .arg("--out")
        .arg(&out_dir)
        .arg("--proposals-out")
        .arg(&props_dir)
        .output()
        .expect("detect");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // KITTI result lines: 16 fields, a known class, a score.
    for dir in [&out_dir, &props_dir] {
        let text = std::fs::read_to_string(dir.join("000107.txt")).expect("result file");
        assert!(!text.is_empty(), "{}", dir.display());
        for line in text.lines() {
            let f: Vec<&str> = line.split_whitespace().collect();
            assert_eq!(f.len(), 16, "{line}");
            assert!(["Car", "Pedestrian", "Cyclist"].contains(&f[0]), "{line}");
            assert!(f[15].parse::<f64>().is_ok(), "{line}");
        }
    }
    // The evaluation reads them back.
    let labels = root.join("deploy/sample/kitti/object/training/label_2_partial");
    let ev = prop3d()
        .arg("eval")
        .arg("--labels")
        .arg(&labels)
        .arg("--results")
        .arg(&out_dir)
        .output()
        .expect("eval");
    assert!(
        ev.status.success(),
        "{}",
        String::from_utf8_lossy(&ev.stderr)
    );
    // A model file that does not exist is named.
    let out = prop3d()
        .arg("detect")
        .arg("--frame")
        .arg(&frame)
        .arg("--model")
        .arg(d.path().join("nope.onnx"))
        .arg("--out")
        .arg(&out_dir)
        .output()
        .expect("detect");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.onnx"));
}

/// The class-independent variant ("Ours-G") through `prop3d detect`, and its proposals evaluated as the
/// paper does: class-agnostic recall, where a proposal of any class may recall an object of any class.
#[test]
fn detect_runs_the_class_independent_variant_and_eval_scores_it_class_agnostic() {
    let d = tempfile::tempdir().expect("tmp");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let sample = root.join("deploy/sample/kitti/object-val/training");
    let ids = d.path().join("ids.txt");
    std::fs::write(&ids, "000035\n").expect("ids");
    let detect = |variant: &str| {
        let props = d.path().join(format!("props-{variant}"));
        let out = prop3d()
            .arg("detect")
            .arg("--frame")
            .arg(sample.join("000035"))
            .args(["--mode", "lidar", "--k", "500", "--variant", variant])
            .arg("--out")
            .arg(d.path().join(format!("det-{variant}")))
            .arg("--proposals-out")
            .arg(&props)
            .output()
            .expect("detect");
        assert!(
            out.status.success(),
            "{variant}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = std::fs::read_to_string(props.join("000035.txt")).expect("proposals");
        (props, text.lines().count())
    };
    let (dependent, n_dep) = detect("class-dependent");
    let (independent, n_ind) = detect("class-independent");
    // K per group: three groups against one.
    assert!(n_dep > n_ind && n_ind > 0, "{n_dep} {n_ind}");
    let recall = |results: &Path, agnostic: bool| {
        let json = d.path().join("r.json");
        let mut c = prop3d();
        c.arg("eval")
            .arg("--labels")
            .arg(sample.join("label_2_partial"))
            .arg("--results")
            .arg(results)
            .arg("--ids")
            .arg(&ids)
            .arg("--proposals")
            .arg("--json")
            .arg(&json);
        if agnostic {
            c.arg("--class-agnostic");
        }
        let out = c.output().expect("eval");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parse");
        assert_eq!(v["class_agnostic"], agnostic);
        v["car"]["recall3d025_at_2000"]
            .as_f64()
            .expect("car recall")
    };
    // With every proposal counted (3 x 500 < 2000), agnostic recall can only be higher: each proposal
    // that counted for its class still counts. (At a smaller N it can be lower: the other classes'
    // proposals take places in the one list.)
    let by_class = recall(&dependent, false);
    let agnostic = recall(&dependent, true);
    assert!(agnostic >= by_class, "{agnostic} < {by_class}");
    let ours_g = recall(&independent, true);
    assert!((0.0..=100.0).contains(&ours_g), "{ours_g}");
    // --class-agnostic belongs to --proposals.
    let out = prop3d()
        .arg("eval")
        .arg("--labels")
        .arg(sample.join("label_2_partial"))
        .arg("--results")
        .arg(&dependent)
        .arg("--class-agnostic")
        .output()
        .expect("eval");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--proposals"));
}

/// `prop3d bench`: one split run and the in-process run on the embedded sample, short. The JSON has both
/// runs with their ledger (balanced), latency and the CPU of each stage process, and the plots are SVG.
/// No time is asserted: only that the benchmark measured something and wrote it down.
#[test]
fn bench_measures_the_split_and_the_in_process_pipeline_and_writes_json_and_plots() {
    let run_dir = tempfile::tempdir().expect("tmp");
    let out = run_dir.path().join("bench");
    let o = run_to_end(
        &[
            "bench",
            "--rates",
            "5",
            "--duration",
            "12",
            "--in-process",
            "--out",
            out.to_str().expect("utf8"),
            "--label",
            "test",
        ],
        run_dir.path(),
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).expect("bench.json"))
            .expect("valid JSON");
    let runs = json["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 2, "{json}");
    let split = &runs[0];
    assert_eq!(split["kind"], "split");
    let l = &split["ledger"];
    let n = |v: &serde_json::Value| v.as_u64().expect("count");
    assert!(n(&l["received"]) > 0, "nothing delivered: {stdout}");
    assert_eq!(
        n(&l["published"]),
        n(&l["received"]) + n(&l["skipped"]) + n(&l["lost"]) + n(&l["rejected"]),
        "{l}"
    );
    let stages = split["stages"].as_array().expect("stages");
    for name in ["source", "depth", "ground", "proposals", "scoring", "sink"] {
        let s = stages
            .iter()
            .find(|s| s["name"] == name)
            .unwrap_or_else(|| panic!("no {name} in {stages:?}"));
        assert!(s["cpu_ms"].as_f64().expect("cpu") >= 0.0);
        if name == "depth" {
            assert!(s["cpu_ms_per_frame"].as_f64().expect("cpu") > 0.0, "{s}");
            assert!(s["busy_ms"]["n"].as_u64().expect("n") > 0, "{s}");
        }
    }
    assert!(split["e2e_ms"]["p50"].as_f64().expect("p50") > 0.0);
    assert_eq!(runs[1]["kind"], "in-process");
    assert!(n(&runs[1]["ledger"]["received"]) > 0, "{}", runs[1]);
    for f in [
        "split-5-latency.svg",
        "split-5-cpu.svg",
        "in-process-max-latency.svg",
    ] {
        let svg = std::fs::read_to_string(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(
            svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"),
            "{f}"
        );
    }
    assert!(stdout.contains("CPU per delivered frame"), "{stdout}");
}

#[test]
fn bench_refuses_a_bad_rate_by_name() {
    let run_dir = tempfile::tempdir().expect("tmp");
    let o = run_to_end(
        &["bench", "--rates", "3,fast", "--duration", "1"],
        run_dir.path(),
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("\"fast\""), "{err}");
}
