//! Liveness and accounting of the real split pipeline (one process per stage over iceoryx2): frames keep
//! reaching the sink at any input rate, and every frame the source numbered ends as received, skipped,
//! rejected or lost, across kill -9 and restarts of any stage (the sink and the source included).
//!
//! These tests check liveness and counts, never speed. They run one at a time (each loads both cores).

mod common;

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{Counts, last_counts, prefix, prop3d, signal};

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn sample(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../deploy/sample/kitti")
        .join(name)
}

fn model(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scoring/tests/data")
        .join(name)
}

/// A supervised pipeline; its stdout is collected line by line as it comes.
struct Pipeline {
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
    reader: Option<std::thread::JoinHandle<()>>,
    stderr: Option<std::thread::JoinHandle<String>>,
    dir: PathBuf,
    prefix: String,
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Pipeline {
    fn start(dir: &Path, prefix: &str, config: &str, extra: &[&str]) -> Self {
        let cfg = dir.join("pipeline.toml");
        std::fs::write(&cfg, config).expect("config");
        let mut child = prop3d()
            .args([
                "run",
                "--config",
                cfg.to_str().expect("utf8"),
                "--bus-prefix",
                prefix,
            ])
            .args(extra)
            .env("PROP3D_RUN_DIR", dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn prop3d run");
        let out = child.stdout.take().expect("stdout");
        let mut err = child.stderr.take().expect("stderr");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                sink.lock().unwrap_or_else(|e| e.into_inner()).push(line);
            }
        });
        let stderr = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = err.read_to_string(&mut s);
            s
        });
        Self {
            child,
            lines,
            reader: Some(reader),
            stderr: Some(stderr),
            dir: dir.to_path_buf(),
            prefix: prefix.to_string(),
        }
    }

    /// Frame lines the sink printed so far.
    fn delivered(&self) -> usize {
        self.lines
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .filter(|l| l.starts_with("frame "))
            .count()
    }

    fn status(&self) -> Option<serde_json::Value> {
        common::status_json(&self.dir, &self.prefix)
    }

    fn pid(&self, stage: &str) -> Option<u32> {
        let s = self.status()?;
        s["stages"]
            .as_array()?
            .iter()
            .find(|x| x["name"] == stage)?["pid"]
            .as_u64()
            .map(|p| p as u32)
    }

    fn wait_delivered(&self, n: usize, timeout: Duration) {
        let end = Instant::now() + timeout;
        while self.delivered() < n {
            assert!(
                Instant::now() < end,
                "only {} frames reached the sink within {timeout:?}",
                self.delivered()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// SIGTERM to the supervisor; its exit, stdout lines and stderr.
    fn stop(mut self) -> (bool, Vec<String>, String) {
        signal(self.child.id(), libc::SIGTERM);
        let ok = self.child.wait().expect("wait").success();
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
        let err = self.stderr.take().map(|h| h.join().unwrap_or_default());
        let lines = std::mem::take(&mut *self.lines.lock().unwrap_or_else(|e| e.into_inner()));
        (ok, lines, err.unwrap_or_default())
    }
}

fn assert_identity(c: Counts, context: &str) {
    assert_eq!(c.in_flight, 0, "{c:?}\n{context}");
    assert_eq!(
        c.published,
        c.received + c.skipped + c.lost + c.rejected,
        "published = received + skipped + lost + rejected: {c:?}\n{context}"
    );
}

fn full_stereo(rate: &str) -> String {
    format!(
        "[pipeline]\nmode = \"stereo\"\n\
         stages = [\"source\", \"depth\", \"ground\", \"proposals\", \"scoring\", \"sink\"]\n\
         restart_backoff_ms = 100\n\
         [source]\ndataset = {:?}\nlayout = \"odometry\"\nrate = \"{rate}\"\nloop = true\n\
         [depth]\nwidth = 1241\nheight = 376\n\
         [scoring]\nmodel = {:?}\nthreads = 1\ntop_n = 50\n\
         [sink]\nper_frame = true\nsummary_every_s = 0.0\n",
        sample("odometry").to_string_lossy(),
        model("tiny-rgb.onnx").to_string_lossy(),
    )
}

/// The liveness test of the stage runtime: at `--rate max` for 20 s, frames keep reaching the sink in
/// every 5 s window, the newest winning, and the ledger balances at the end.
#[test]
fn at_rate_max_frames_keep_reaching_the_sink_and_every_frame_is_accounted_for() {
    let _one = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("max");
    // Without the admission bound, so that the stages' newest-wins and joins are what keeps it live.
    let config = full_stereo("max").replace("loop = true\n", "loop = true\nmax_in_flight = 0\n");
    let pipeline = Pipeline::start(dir.path(), &p, &config, &[]);
    pipeline.wait_delivered(1, Duration::from_secs(120));
    let mut windows = Vec::new();
    for _ in 0..4 {
        let before = pipeline.delivered();
        std::thread::sleep(Duration::from_secs(5));
        windows.push(pipeline.delivered() - before);
    }
    let (ok, lines, err) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{err}");
    assert!(
        windows.iter().all(|&n| n > 0),
        "frames stopped reaching the sink: {windows:?} per 5 s\n{err}"
    );
    assert!(
        !err.contains("ExceedsMaxBorrows"),
        "a join held too many samples\n{err}"
    );
    let c = last_counts(&lines);
    eprintln!("ledger at the end: {c:?}");
    assert_identity(c, &err);
    assert_eq!(
        c.received as usize,
        lines.iter().filter(|l| l.starts_with("frame ")).count()
    );
    assert!(c.skipped > 0, "at max rate newest-wins must skip: {c:?}");
    assert_eq!(c.rejected, 0, "{c:?}\n{err}");
    // The join carries both branches' stamps: the ground stage is in the sink's table.
    assert!(
        lines.iter().any(|l| l.contains("stage ground")),
        "{lines:?}"
    );
}

/// The admission bound (`[source] max_in_flight`): at 20 Hz (faster than this pipeline) with one frame in
/// flight, the frames
/// that arrive while the pipeline is busy are skipped at the source, so the stages downstream skip
/// (almost) nothing: no work is spent on a frame that would be dropped later. Frames keep flowing and the
/// ledger balances, the source's skips included. With the bound off (`max_in_flight = 0`) the same
/// pipeline skips downstream, which shows that the test tells the two apart.
#[test]
fn the_admission_bound_skips_at_the_source_not_downstream() {
    let _one = serial();
    let skips = |w: u64| {
        let dir = tempfile::tempdir().expect("tmp");
        let p = prefix(&format!("admit{w}"));
        let config = full_stereo("20").replace(
            "loop = true\n",
            &format!("loop = true\nmax_in_flight = {w}\n"),
        );
        let pipeline = Pipeline::start(dir.path(), &p, &config, &[]);
        pipeline.wait_delivered(3, Duration::from_secs(120));
        let before = pipeline.delivered();
        std::thread::sleep(Duration::from_secs(8));
        assert!(
            pipeline.delivered() > before,
            "frames stopped reaching the sink (max_in_flight {w})"
        );
        let status = pipeline.status().expect("status.json");
        let (ok, lines, err) = pipeline.stop();
        assert!(ok, "the supervisor did not exit 0\n{err}");
        let c = last_counts(&lines);
        eprintln!("max_in_flight {w}: ledger at the end: {c:?}");
        assert_identity(c, &err);
        let skipped = |stage: &str| {
            status["stages"]
                .as_array()
                .and_then(|a| a.iter().find(|x| x["name"] == stage))
                .and_then(|x| x["skipped"].as_u64())
                .unwrap_or_else(|| panic!("no {stage} in {status}"))
        };
        let downstream: u64 = ["depth", "ground", "proposals", "scoring"]
            .iter()
            .map(|s| skipped(s))
            .sum();
        (skipped("source"), downstream)
    };
    let (source, downstream) = skips(1);
    eprintln!("max_in_flight 1: skipped at the source {source}, downstream {downstream}");
    assert!(
        source > 0,
        "faster than the pipeline, the bound must skip at the source"
    );
    // A frame let in when the sink was silent for 2 s (a slow first frame) may still meet a busy stage.
    assert!(
        downstream * 4 <= source,
        "with one frame in flight the stages must not skip: source {source}, downstream {downstream}"
    );
    let (source, downstream) = skips(0);
    eprintln!("max_in_flight 0: skipped at the source {source}, downstream {downstream}");
    assert_eq!(source, 0, "without the bound the source skips nothing");
    assert!(
        downstream > 0,
        "without the bound newest-wins skips downstream"
    );
}

/// kill -9 of the source, a middle stage and the sink, one after another, at a steady rate: each is
/// restarted, the source goes on with the next sample and number, the sink keeps its ledger, and the
/// identity holds with the frames that went missing counted as lost.
#[test]
fn kill_minus_9_of_any_stage_keeps_the_ledger_balanced() {
    let _one = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("kill");
    let config = format!(
        "[pipeline]\nmode = \"lidar\"\n\
         stages = [\"source\", \"depth\", \"ground\", \"proposals\", \"sink\"]\n\
         restart_backoff_ms = 500\n\
         [source]\ndataset = {:?}\nlayout = \"object\"\nrate = \"5\"\nloop = true\n\
         [sink]\nper_frame = true\nsummary_every_s = 0.0\n",
        sample("object").to_string_lossy(),
    );
    let pipeline = Pipeline::start(dir.path(), &p, &config, &[]);
    pipeline.wait_delivered(3, Duration::from_secs(120));
    for stage in ["proposals", "source", "depth", "sink"] {
        let pid = pipeline.pid(stage).expect("pid in status");
        let before = pipeline.delivered();
        signal(pid, libc::SIGKILL);
        let end = Instant::now() + Duration::from_secs(120);
        loop {
            let restarted = pipeline.pid(stage).is_some_and(|p| p != pid);
            if restarted && pipeline.delivered() >= before + 3 {
                break;
            }
            assert!(Instant::now() < end, "no frames after killing {stage}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    // `prop3d status` shows the ledger too, in the same form.
    let st = prop3d()
        .args(["status", "--bus-prefix", &p])
        .env("PROP3D_RUN_DIR", dir.path())
        .output()
        .expect("status");
    let shown = String::from_utf8_lossy(&st.stdout).into_owned();
    let counts = last_counts(&[shown.lines().last().unwrap_or_default().to_string()]);
    assert!(counts.published > 0 && counts.received > 0, "{shown}");
    let (ok, lines, err) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{err}");
    let c = last_counts(&lines);
    eprintln!("ledger at the end: {c:?}");
    assert_identity(c, &err);
    // Four processes died with frames on their way: some went missing, and they are counted as lost
    // (at 5 Hz nothing is skipped by policy, and nothing here is bad input).
    assert!(c.lost >= 1, "{c:?}\n{err}");
    assert_eq!(c.rejected, 0, "{c:?}");
    // The sink's count spans its restart: it is every frame line printed, by the old and the new sink
    // (a frame the old one printed after its last ledger write would be missing here: none is).
    let printed = lines.iter().filter(|l| l.starts_with("frame ")).count() as u64;
    assert_eq!(c.received, printed, "{c:?}");
    // The source went on numbering after its kill: more numbers than one process published.
    assert!(c.published > c.received, "{c:?}");
}

/// Lockstep: the source waits for the sink, so at `--rate max` nothing is skipped or lost.
#[test]
fn lockstep_skips_nothing_at_rate_max() {
    let _one = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("lockstep");
    let config = format!(
        "[pipeline]\nmode = \"lidar\"\n\
         stages = [\"source\", \"depth\", \"ground\", \"proposals\", \"sink\"]\n\
         [source]\ndataset = {:?}\nlayout = \"object\"\nrate = \"max\"\nloop = true\nmax_frames = 12\n\
         [sink]\nper_frame = true\nsummary_every_s = 0.0\n",
        sample("object").to_string_lossy(),
    );
    let mut pipeline = Pipeline::start(dir.path(), &p, &config, &["--lockstep"]);
    // The replay ends by itself after 12 frames; the supervisor drains and exits.
    let end = Instant::now() + Duration::from_secs(300);
    let ok = loop {
        if let Some(st) = pipeline.child.try_wait().expect("wait") {
            break st.success();
        }
        assert!(Instant::now() < end, "the lockstep run did not end");
        std::thread::sleep(Duration::from_millis(100));
    };
    let (_, lines, err) = pipeline.stop();
    assert!(ok, "{err}");
    let c = last_counts(&lines);
    eprintln!("ledger at the end: {c:?}");
    assert_identity(c, &err);
    assert_eq!(
        (c.published, c.received, c.skipped, c.lost),
        (12, 12, 0, 0),
        "{c:?}\n{err}"
    );
}

/// `prop3d swap` of every stage in turn, frames flowing at a steady rate: no frame is lost, and the
/// source goes on with the next sample.
#[test]
fn swapping_any_stage_loses_no_frame() {
    let _one = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("swap");
    let config = format!(
        "[pipeline]\nmode = \"lidar\"\n\
         stages = [\"source\", \"depth\", \"ground\", \"proposals\", \"scoring\", \"sink\"]\n\
         [source]\ndataset = {:?}\nlayout = \"object\"\nrate = \"4\"\nloop = true\n\
         [scoring]\nmodel = {:?}\nthreads = 1\ntop_n = 50\n\
         [sink]\nper_frame = true\nsummary_every_s = 0.0\n",
        sample("object").to_string_lossy(),
        model("tiny-rgb.onnx").to_string_lossy(),
    );
    let pipeline = Pipeline::start(dir.path(), &p, &config, &[]);
    pipeline.wait_delivered(3, Duration::from_secs(180));
    for stage in ["depth", "ground", "proposals", "scoring", "sink", "source"] {
        let old = pipeline.pid(stage).expect("pid");
        let out = prop3d()
            .args(["swap", stage, "--bus-prefix", &p])
            .env("PROP3D_RUN_DIR", dir.path())
            .output()
            .expect("swap");
        assert!(
            out.status.success(),
            "swap {stage}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let before = pipeline.delivered();
        let end = Instant::now() + Duration::from_secs(120);
        while pipeline.delivered() < before + 3 {
            assert!(Instant::now() < end, "no frames after swapping {stage}");
            std::thread::sleep(Duration::from_millis(100));
        }
        assert_ne!(pipeline.pid(stage), Some(old), "{stage} was not replaced");
    }
    let (ok, lines, err) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{err}");
    let c = last_counts(&lines);
    eprintln!("ledger at the end: {c:?}");
    assert_identity(c, &err);
    assert_eq!((c.lost, c.rejected), (0, 0), "{c:?}\n{err}");
}
