//! Refusals the `prop3d` command itself reports: a config whose stage mode cannot serve its pipeline (at
//! `prop3d run` and at `prop3d swap`), and a reader of `prop3d status` that goes away early (not an
//! error at all). The real binary; each test has its own bus prefix and run directory.

mod common;

use std::io::Read;
use std::process::Stdio;
use std::time::{Duration, Instant};

use common::{Guard, object_sample, prefix, prop3d, status_json, wait_at_most, wait_for};

/// A `status.json` as the supervisor writes it, with `n` stages (megabytes of JSON, far more than a
/// pipe holds), claiming this test process as the supervisor so that `status` takes it for a live one.
fn fake_status(n: usize) -> String {
    let stages: Vec<serde_json::Value> = (0..n)
        .map(|k| {
            serde_json::json!({
                "name": format!("stage{k}"),
                "pid": 100_000 + k,
                "state": "running",
                "uptime_s": 12.5,
                "restarts": 0,
                "last_exit": null,
                "frames_in": k,
                "frames_out": k,
                "skipped": 0,
                "lost": 0,
                "rejected": 0,
                "duplicates": 0,
                "errors": 0,
                "busy_mean_ms": 1.0,
                "busy_max_ms": 2.0,
            })
        })
        .collect();
    let status = serde_json::json!({
        "supervisor_pid": std::process::id(),
        "pipeline": "fake",
        "bus_prefix": "fake",
        "mode": "stereo",
        "stages": stages,
    });
    serde_json::to_string_pretty(&status).expect("json")
}

#[test]
fn status_and_top_end_normally_when_the_reader_closes_stdout_early() {
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("pipe");
    let run = dir.path().join(&p);
    std::fs::create_dir_all(&run).expect("run dir");
    let text = fake_status(4000);
    assert!(text.len() > 1 << 20, "{} bytes", text.len());
    std::fs::write(run.join("status.json"), &text).expect("status.json");
    for args in [&["status", "--json"][..], &["status"][..], &["top"][..]] {
        let mut child = prop3d()
            .args(args)
            .args(["--bus-prefix", &p])
            .env("PROP3D_RUN_DIR", dir.path())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn");
        // `| head -c 16`: read a little, then close the pipe while the command is still writing.
        let mut out = child.stdout.take().expect("stdout");
        let mut head = [0u8; 16];
        out.read_exact(&mut head).expect("the first bytes");
        drop(out);
        let mut err = child.stderr.take().expect("stderr");
        let st = wait_at_most(&mut child, Duration::from_secs(30), &args.join(" "));
        let mut stderr = String::new();
        err.read_to_string(&mut stderr).expect("stderr");
        assert!(st.success(), "prop3d {}: {st}\n{stderr}", args.join(" "));
        assert!(
            !stderr.contains("panicked"),
            "prop3d {}:\n{stderr}",
            args.join(" ")
        );
    }
    // And a reader that stays gets all of it.
    let out = prop3d()
        .args(["status", "--json", "--bus-prefix", &p])
        .env("PROP3D_RUN_DIR", dir.path())
        .output()
        .expect("status");
    assert!(out.status.success());
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim_end(),
        text.trim_end()
    );
}

#[test]
fn run_refuses_a_depth_mode_its_pipeline_cannot_serve_before_starting_anything() {
    let dir = tempfile::tempdir().expect("tmp");
    // (pipeline mode, depth mode, the missing topic)
    for (pipe, depth, missing) in [
        ("stereo", "lidar", "no LIDAR scans"),
        ("stereo", "hybrid", "no LIDAR scans"),
        ("lidar", "stereo", "no stereo pairs"),
    ] {
        let p = prefix("start");
        let cfg = dir.path().join(format!("{pipe}-{depth}.toml"));
        std::fs::write(
            &cfg,
            format!(
                "[pipeline]\nmode = \"{pipe}\"\nstages = [\"source\", \"depth\", \"sink\"]\n\
                 [source]\ndataset = {}\nlayout = \"object\"\nloop = true\n\
                 [depth]\nmode = \"{depth}\"\n",
                object_sample()
            ),
        )
        .expect("config");
        let t = Instant::now();
        let mut child = Guard(
            prop3d()
                .args(["run", "--config", cfg.to_str().expect("utf8")])
                .args(["--bus-prefix", &p])
                .env("PROP3D_RUN_DIR", dir.path())
                .env("RUST_LOG", "info")
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .expect("spawn"),
        );
        let mut err = child.0.stderr.take().expect("stderr");
        let st = wait_at_most(&mut child.0, Duration::from_secs(30), "prop3d run");
        let mut stderr = String::new();
        err.read_to_string(&mut stderr).expect("stderr");
        assert!(!st.success(), "{stderr}");
        assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());
        let expected = format!(
            "error: {}: [depth] mode = \"{depth}\" cannot serve a \"{pipe}\" pipeline \
             (the source publishes {missing})",
            cfg.display()
        );
        assert!(stderr.contains(&expected), "{expected}\nnot in:\n{stderr}");
        // Nothing started: no stage became ready, no effective config or status was written.
        assert!(!stderr.contains("ready stage="), "{stderr}");
        let run = dir.path().join(&p);
        assert!(!run.join("pipeline.toml").exists());
        assert!(!run.join("status.json").exists());
    }
}

fn stage(s: &serde_json::Value, name: &str) -> (u64, u64, u64) {
    let st = s["stages"]
        .as_array()
        .and_then(|a| a.iter().find(|x| x["name"] == name))
        .expect("stage in status");
    let n = |k: &str| st[k].as_u64().unwrap_or(0);
    (n("pid"), n("restarts"), n("frames_in"))
}

#[test]
fn swap_refuses_a_depth_mode_the_running_pipeline_cannot_serve_and_the_old_stage_keeps_serving() {
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("swapmode");
    let cfg = dir.path().join("pipeline.toml");
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\nmode = \"stereo\"\nstages = [\"source\", \"depth\", \"sink\"]\n\
             [source]\ndataset = {}\nlayout = \"object\"\n",
            object_sample()
        ),
    )
    .expect("config");
    let mut sup = Guard(
        prop3d()
            .args(["run", "--config", cfg.to_str().expect("utf8")])
            .args(["--loop", "--rate", "2", "--bus-prefix", &p])
            .env("PROP3D_RUN_DIR", dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn"),
    );
    // Drain the supervisor's log so that it never blocks on a full pipe.
    let mut err = sup.0.stderr.take().expect("stderr");
    let log = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let (mut depth_pid, mut before) = (0, 0);
    wait_for("frames at the sink", Duration::from_secs(120), || {
        status_json(dir.path(), &p).is_some_and(|s| {
            depth_pid = stage(&s, "depth").0;
            before = stage(&s, "sink").2;
            depth_pid != 0 && before >= 1
        })
    });

    // A second `prop3d run` on the same bus prefix is refused, and leaves the running one's state alone.
    let second = prop3d()
        .args([
            "run",
            "--config",
            cfg.to_str().expect("utf8"),
            "--bus-prefix",
            &p,
        ])
        .env("PROP3D_RUN_DIR", dir.path())
        .output()
        .expect("second run");
    let said = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "{said}");
    assert!(said.contains("already running"), "{said}");
    assert!(
        dir.path().join(&p).join("ledger.state").exists(),
        "the running pipeline's ledger stays"
    );

    let bad = dir.path().join("lidar-depth.toml");
    std::fs::write(&bad, "[depth]\nmode = \"lidar\"\n").expect("bad config");
    let t = Instant::now();
    let out = prop3d()
        .args(["swap", "depth", "--config", bad.to_str().expect("utf8")])
        .args(["--bus-prefix", &p, "--timeout-s", "60"])
        .env("PROP3D_RUN_DIR", dir.path())
        .output()
        .expect("swap");
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{said}");
    let bad_shown = bad.canonicalize().expect("canonical");
    let expected = format!(
        "error: {}: [depth] mode = \"lidar\" cannot serve a \"stereo\" pipeline \
         (the source publishes no LIDAR scans)",
        bad_shown.display()
    );
    assert!(said.contains(&expected), "{expected}\nnot in:\n{said}");
    // Refused before a new process started (no start-up wait).
    assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());

    // The old depth process keeps serving: same pid, no restart, and frames still reach the sink.
    wait_for(
        "frames through the old depth process",
        Duration::from_secs(120),
        || {
            status_json(dir.path(), &p).is_some_and(|s| {
                let (pid, restarts, _) = stage(&s, "depth");
                assert_eq!((pid, restarts), (depth_pid, 0), "the depth stage changed");
                stage(&s, "sink").2 >= before + 2
            })
        },
    );

    // A file that fits (the pipeline's own) still swaps.
    let out = prop3d()
        .args(["swap", "depth", "--config", cfg.to_str().expect("utf8")])
        .args(["--bus-prefix", &p, "--timeout-s", "60"])
        .env("PROP3D_RUN_DIR", dir.path())
        .output()
        .expect("swap");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("swapped depth"));

    // SIGTERM: the supervisor stops the pipeline in order and exits 0.
    // SAFETY: a signal to the process this test started.
    unsafe {
        libc::kill(sup.0.id() as libc::pid_t, libc::SIGTERM);
    }
    let st = wait_at_most(&mut sup.0, Duration::from_secs(60), "the supervisor");
    let log = log.join().expect("log");
    assert!(st.success(), "{st}\n{log}");
    // One depth process was started at start-up and one by the good swap; none by the refused one.
    assert_eq!(log.matches("ready stage=depth").count(), 2, "{log}");
}

/// `[stages.<name>] threads/cpus`: bad values are refused at start, naming the key; good ones pin the
/// stage's process to its cores and size its thread pool.
#[test]
fn stage_settings_pin_cores_and_size_pools_and_bad_ones_are_refused() {
    let dir = tempfile::tempdir().expect("tmp");
    let base = format!(
        "[pipeline]\nmode = \"stereo\"\nstages = [\"source\", \"depth\", \"sink\"]\n\
         [source]\ndataset = {}\nlayout = \"object\"\nloop = true\nrate = \"2\"\n",
        object_sample()
    );
    for (extra, expected) in [
        (
            "[stages.depth]\ncpus = []\n",
            "[stages.depth] cpus: expected at least one core",
        ),
        (
            "[stages.depth]\nthreads = 0\n",
            "[stages.depth] threads: expected at least 1",
        ),
        (
            "[stages.ground]\nthreads = 1\n",
            "[stages] ground: no stage \"ground\" in this pipeline",
        ),
        ("[stages.depth]\nbogus = 1\n", "bogus"),
    ] {
        let cfg = dir.path().join("bad.toml");
        std::fs::write(&cfg, format!("{base}{extra}")).expect("config");
        let out = prop3d()
            .args(["run", "--config", cfg.to_str().expect("utf8")])
            .args(["--bus-prefix", &prefix("badstage")])
            .env("PROP3D_RUN_DIR", dir.path())
            .output()
            .expect("run");
        let said = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{extra}: {said}");
        assert!(said.contains(expected), "{expected}\nnot in:\n{said}");
    }

    let p = prefix("pinned");
    let cfg = dir.path().join("pinned.toml");
    std::fs::write(
        &cfg,
        format!("{base}[stages.depth]\ncpus = [0]\nthreads = 1\n"),
    )
    .expect("cfg");
    let mut sup = Guard(
        prop3d()
            .args([
                "run",
                "--config",
                cfg.to_str().expect("utf8"),
                "--bus-prefix",
                &p,
            ])
            .env("PROP3D_RUN_DIR", dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn"),
    );
    let mut pid = 0;
    wait_for("the depth stage", Duration::from_secs(120), || {
        status_json(dir.path(), &p).is_some_and(|s| {
            pid = stage(&s, "depth").0;
            pid != 0
        })
    });
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    let allowed = status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .map(str::trim);
    assert_eq!(allowed, Some("0"), "{status}");
    let environ = std::fs::read(format!("/proc/{pid}/environ")).expect("environ");
    assert!(
        environ
            .split(|b| *b == 0)
            .any(|v| v == b"RAYON_NUM_THREADS=1"),
        "RAYON_NUM_THREADS=1 not in the depth stage's environment"
    );
    // SAFETY: signalling the supervisor this test started.
    unsafe {
        libc::kill(sup.0.id() as libc::pid_t, libc::SIGTERM);
    }
    let st = wait_at_most(&mut sup.0, Duration::from_secs(60), "prop3d run");
    assert!(st.success());
}
