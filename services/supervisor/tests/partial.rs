//! Pipelines that do not start at the source or end at the sink (a bridge half is a pipeline too): the
//! stage list is checked, and two such halves on one bus make a whole pipeline whose sink accounts for
//! every frame of the other half's source. The real binary, real processes, real iceoryx2 services.

mod common;

use std::io::Read;
use std::process::Stdio;
use std::time::Duration;

use common::{Guard, object_sample, prefix, prop3d, status_json, wait_at_most, wait_for};

#[test]
fn stage_lists_are_known_stages_once_each_in_pipeline_order() {
    let dir = tempfile::tempdir().expect("tmp");
    for (stages, why) in [
        ("[]", "names no stage"),
        (
            "[\"depth\", \"source\"]",
            r#""source" is out of order or repeated"#,
        ),
        (
            "[\"sink\", \"sink\"]",
            r#""sink" is out of order or repeated"#,
        ),
        ("[\"depth\", \"lidar\"]", r#"unknown stage "lidar""#),
    ] {
        let cfg = dir.path().join("p.toml");
        std::fs::write(
            &cfg,
            format!(
                "[pipeline]\nstages = {stages}\n[source]\ndataset = {}\nlayout = \"object\"\n",
                object_sample()
            ),
        )
        .expect("config");
        let out = prop3d()
            .args(["run", "--config", cfg.to_str().expect("utf8")])
            .args(["--bus-prefix", &prefix("list")])
            .env("PROP3D_RUN_DIR", dir.path())
            .output()
            .expect("run");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{stages}: {err}");
        assert!(
            err.contains("[pipeline] stages") && err.contains(why),
            "{stages}: expected {why:?} in:\n{err}"
        );
    }
}

#[test]
fn two_halves_on_one_bus_account_for_every_frame() {
    let p = prefix("halves");
    // Each half is its own `prop3d run` with its own run directory, on one bus prefix.
    let (run_a, run_b) = (
        tempfile::tempdir().expect("tmp"),
        tempfile::tempdir().expect("tmp"),
    );
    let cfg_a = run_a.path().join("a.toml");
    let cfg_b = run_b.path().join("b.toml");
    std::fs::write(
        &cfg_a,
        format!(
            "[pipeline]\nmode = \"lidar\"\nstages = [\"source\", \"depth\"]\n\
             [source]\ndataset = {}\nlayout = \"object\"\nloop = true\nmax_frames = 6\nlockstep = true\n",
            object_sample()
        ),
    )
    .expect("config a");
    std::fs::write(
        &cfg_b,
        "[pipeline]\nmode = \"lidar\"\nstages = [\"sink\"]\n[sink]\ninput = \"depth\"\n",
    )
    .expect("config b");
    // Downstream first: the sink's half, until its sink is ready.
    let mut b = Guard(
        prop3d()
            .args(["run", "--config", cfg_b.to_str().expect("utf8")])
            .args(["--bus-prefix", &p])
            .env("PROP3D_RUN_DIR", run_b.path())
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn b"),
    );
    wait_for("the sink half to be ready", Duration::from_secs(60), || {
        status_json(run_b.path(), &p).is_some()
    });
    let mut a = Guard(
        prop3d()
            .args(["run", "--config", cfg_a.to_str().expect("utf8")])
            .args(["--bus-prefix", &p])
            .env("PROP3D_RUN_DIR", run_a.path())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn a"),
    );
    let st_a = wait_at_most(&mut a.0, Duration::from_secs(120), "the source half");
    // The sink's half serves until it is stopped (its input could come back); its status shows the
    // other half's frames accounted for.
    wait_for("the sink half's ledger", Duration::from_secs(30), || {
        status_json(run_b.path(), &p).is_some_and(|s| s["ledger"]["received"] == 6)
    });
    common::signal(b.0.id(), libc::SIGTERM);
    let st_b = wait_at_most(&mut b.0, Duration::from_secs(60), "the sink half");
    let mut out_b = String::new();
    b.0.stdout
        .take()
        .expect("stdout")
        .read_to_string(&mut out_b)
        .expect("read");
    let mut err = String::new();
    for c in [&mut a.0, &mut b.0] {
        let _ = c.stderr.take().expect("stderr").read_to_string(&mut err);
    }
    assert!(
        st_a.success() && st_b.success(),
        "{st_a} {st_b}\n{out_b}\n{err}"
    );
    // The source half's lockstep waited for the other half's sink each frame: nothing skipped.
    assert!(
        out_b.contains("frames: published 6, received 6, skipped 0, lost 0, rejected 0"),
        "{out_b}\n{err}"
    );
    assert!(err.contains("no sink in this pipeline"), "{err}");
    assert!(err.contains("no source in this pipeline"), "{err}");
}
