//! Restart, runtime swap and clean shutdown, in a test binary of its own: it compares /dev/shm before and after, so no
//! other test of this process may create segments meanwhile (cargo test runs test binaries one by one).

mod common;

use std::io::{BufReader, Read};
use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use common::{Guard, prefix, prop3d, signal, status_json, wait_for};

/// The tests of this binary run one at a time: the shared-memory check must not see another test's segments.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A supervised pipeline started by a test, its stdout and stderr drained by threads (so the sink never
/// blocks on a full pipe) and handed back when it ends.
struct Pipeline {
    sup: Guard,
    stdout: std::thread::JoinHandle<String>,
    stderr: std::thread::JoinHandle<String>,
}

impl Pipeline {
    /// `prop3d run` on a config holding `config` (with `{dataset}` replaced by the shipped sample
    /// folder `sample`), with its own bus prefix and run directory.
    fn start(dir: &Path, prefix: &str, sample: &str, config: &str) -> Self {
        let dataset = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../deploy/sample/kitti")
            .join(sample);
        let cfg = dir.join("pipeline.toml");
        let text = config.replace("{dataset}", &format!("{:?}", dataset.to_string_lossy()));
        std::fs::write(&cfg, text).expect("config");
        let mut child = prop3d()
            .args([
                "run",
                "--config",
                cfg.to_str().expect("utf8"),
                "--bus-prefix",
                prefix,
            ])
            .env("PROP3D_RUN_DIR", dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn");
        let out = child.stdout.take().expect("stdout");
        let err = child.stderr.take().expect("stderr");
        let read_all = |mut r: Box<dyn Read + Send>| {
            std::thread::spawn(move || {
                let mut s = String::new();
                let _ = r.read_to_string(&mut s);
                s
            })
        };
        Self {
            sup: Guard(child),
            stdout: read_all(Box::new(BufReader::new(out))),
            stderr: read_all(Box::new(BufReader::new(err))),
        }
    }

    /// SIGTERM to the supervisor; returns whether it exited 0, and its stdout and stderr.
    fn stop(mut self) -> (bool, String, String) {
        signal(self.sup.0.id(), libc::SIGTERM);
        let ok = self.sup.0.wait().expect("wait").success();
        let out = self.stdout.join().expect("stdout");
        let err = self.stderr.join().expect("stderr");
        (ok, out, err)
    }
}

fn shm_entries() -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("iox2_"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Nothing in /dev/shm that was not there `before`.
fn assert_no_new_shm(before: &[String], stderr: &str) {
    let leaked: Vec<_> = shm_entries()
        .into_iter()
        .filter(|e| !before.contains(e))
        .collect();
    assert!(leaked.is_empty(), "left in /dev/shm: {leaked:?}\n{stderr}");
}

fn stage<'a>(s: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    s["stages"]
        .as_array()
        .and_then(|a| a.iter().find(|x| x["name"] == name))
        .expect("stage in status")
}

/// `prop3d swap ARGS --bus-prefix P` against the pipeline whose run directory is `dir`.
fn swap(dir: &Path, prefix: &str, args: &[&std::ffi::OsStr]) -> std::process::Output {
    prop3d()
        .arg("swap")
        .args(args)
        .args(["--bus-prefix", prefix])
        .env("PROP3D_RUN_DIR", dir)
        .output()
        .expect("swap")
}

/// The swap succeeded; its stdout.
fn swapped(out: &std::process::Output) -> String {
    let said = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    said
}

/// The sink's summary line says no frame was lost.
fn assert_nothing_lost(stdout: &str) {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with("frames: published"))
        .expect("summary");
    assert!(line.contains(" lost 0,"), "{line}");
}

#[test]
fn a_stage_killed_with_sigkill_is_restarted_and_sigterm_leaves_no_shared_memory() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("restart");
    let before = shm_entries();
    let pipeline = Pipeline::start(
        dir.path(),
        &p,
        "odometry",
        "[pipeline]\nstages = [\"source\", \"sink\"]\nrestart_backoff_ms = 100\n\
         [source]\ndataset = {dataset}\nrate = \"20\"\nloop = true\n",
    );

    let mut sink_pid = 0u64;
    wait_for("frames at the sink", Duration::from_secs(60), || {
        status_json(dir.path(), &p).is_some_and(|s| {
            let k = stage(&s, "sink");
            sink_pid = k["pid"].as_u64().unwrap_or(0);
            k["frames_in"].as_u64().unwrap_or(0) >= 3
        })
    });
    signal(sink_pid as u32, libc::SIGKILL);
    wait_for(
        "the sink to be restarted and receive again",
        Duration::from_secs(60),
        || {
            status_json(dir.path(), &p).is_some_and(|s| {
                let k = stage(&s, "sink");
                k["restarts"].as_u64() == Some(1)
                    && k["pid"].as_u64().is_some_and(|pid| pid != sink_pid)
                    && k["frames_in"].as_u64().unwrap_or(0) >= 3
            })
        },
    );
    // `prop3d status` sees the same.
    let st = prop3d()
        .args(["status", "--bus-prefix", &p])
        .env("PROP3D_RUN_DIR", dir.path())
        .output()
        .expect("status");
    let st_out = String::from_utf8_lossy(&st.stdout);
    assert!(st.status.success(), "{st_out}");
    assert!(
        st_out.contains("sink") && st_out.contains("source") && st_out.contains("restarts"),
        "{st_out}"
    );

    let (ok, stdout, stderr) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{stderr}");
    assert!(stderr.contains("stage died; restarting"), "{stderr}");
    // Every segment this run created is gone (the supervisor removed the dead sink's too).
    assert_no_new_shm(&before, &stderr);
    assert!(stdout.contains("latency summary"), "{stdout}");
}

#[test]
fn a_runtime_swap_replaces_a_stage_while_frames_keep_flowing() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = format!("{}-swap", prefix("swap"));
    let pipeline = Pipeline::start(
        dir.path(),
        &p,
        "object",
        "[pipeline]\nmode = \"lidar\"\nstages = [\"source\", \"depth\", \"sink\"]\n\
         [source]\ndataset = {dataset}\nlayout = \"object\"\nrate = \"20\"\nloop = true\n",
    );
    let mut old_pid = 0u64;
    let mut before = 0u64;
    wait_for("frames at the sink", Duration::from_secs(60), || {
        status_json(dir.path(), &p).is_some_and(|s| {
            old_pid = stage(&s, "depth")["pid"].as_u64().unwrap_or(0);
            before = stage(&s, "sink")["frames_in"].as_u64().unwrap_or(0);
            before >= 5
        })
    });
    let said = swapped(&swap(dir.path(), &p, &["depth".as_ref()]));
    assert!(said.contains("swapped depth"), "{said}");
    wait_for(
        "frames through the new depth process",
        Duration::from_secs(60),
        || {
            status_json(dir.path(), &p).is_some_and(|s| {
                let d = stage(&s, "depth");
                let k = stage(&s, "sink");
                d["pid"].as_u64().is_some_and(|pid| pid != old_pid)
                    && d["restarts"].as_u64() == Some(0)
                    && k["frames_in"].as_u64().unwrap_or(0) >= before + 10
            })
        },
    );
    // A bad swap is refused and the running process keeps serving.
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[depth]\nno_such_key = 1\n").expect("bad config");
    let out = swap(
        dir.path(),
        &p,
        &["depth".as_ref(), "--config".as_ref(), bad.as_os_str()],
    );
    assert!(!out.status.success());
    let (ok, stdout, stderr) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{stderr}");
    // Nothing was lost at the sink across the swap.
    assert_nothing_lost(&stdout);
}

#[test]
fn the_scoring_model_is_swapped_inside_the_running_stage() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = format!("{}-model", prefix("model"));
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scoring/tests/data");
    let model = |name: &str| format!("{:?}", models.join(name).to_string_lossy());
    // LIDAR mode (cheap depth) through every stage, ending in detections at the sink.
    let pipeline = Pipeline::start(
        dir.path(),
        &p,
        "object",
        &format!(
            "[pipeline]\nmode = \"lidar\"\n\
             stages = [\"source\", \"depth\", \"ground\", \"proposals\", \"scoring\", \"sink\"]\n\
             [source]\ndataset = {{dataset}}\nlayout = \"object\"\nrate = \"4\"\nloop = true\n\
             [scoring]\nmodel = {}\nthreads = 1\ntop_n = 100\n",
            model("tiny-rgb.onnx")
        ),
    );
    let mut pid = 0u64;
    let mut before = 0u64;
    wait_for("detections at the sink", Duration::from_secs(120), || {
        status_json(dir.path(), &p).is_some_and(|s| {
            pid = stage(&s, "scoring")["pid"].as_u64().unwrap_or(0);
            before = stage(&s, "sink")["frames_in"].as_u64().unwrap_or(0);
            before >= 2
        })
    });
    let swap_model = |name: &str| {
        let model = models.join(name);
        swap(
            dir.path(),
            &p,
            &["scoring".as_ref(), "--model".as_ref(), model.as_os_str()],
        )
    };
    // A model that breaks the contract is refused, naming the output; the stage keeps serving.
    let out = swap_model("bad-contract.onnx");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("cls_prob") && err.contains("still serving"),
        "{err}"
    );
    // A good one: same process, new model, frames keep coming.
    let said = swapped(&swap_model("tiny-rgbhha.onnx"));
    assert!(said.contains("tiny-rgbhha"), "{said}");
    wait_for(
        "detections after the swap",
        Duration::from_secs(120),
        || {
            status_json(dir.path(), &p).is_some_and(|s| {
                let sc = stage(&s, "scoring");
                sc["pid"].as_u64() == Some(pid)
                    && stage(&s, "sink")["frames_in"].as_u64().unwrap_or(0) >= before + 2
            })
        },
    );
    let (ok, stdout, stderr) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{stderr}");
    assert!(stderr.contains("scoring now serves"), "{stderr}");
    assert_nothing_lost(&stdout);
}

/// SIGTERM while the stages are still starting (`systemctl stop` right after start, Ctrl-C at once) is a
/// stop, not a failure: exit 0, the stages that were up stopped, nothing left in /dev/shm. The depth
/// stage here is a command that never becomes ready, so the stop is sure to come during start-up.
#[test]
fn a_stop_during_start_up_exits_0_and_leaves_no_shared_memory() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("early-stop");
    let before = shm_entries();
    let pipeline = Pipeline::start(
        dir.path(),
        &p,
        "odometry",
        "[pipeline]\nstages = [\"source\", \"depth\", \"sink\"]\n[stages.depth]\nexec = \"sleep 60\"\n",
    );
    // The depth command never becomes ready (the supervisor would wait `ready_timeout_s`, 30 s): any
    // moment after the supervisor's first steps is during start-up.
    std::thread::sleep(Duration::from_secs(3));
    let (ok, _, stderr) = pipeline.stop();
    assert!(ok, "{stderr}");
    assert!(stderr.contains("stopped during start-up"), "{stderr}");
    assert_no_new_shm(&before, &stderr);
}
