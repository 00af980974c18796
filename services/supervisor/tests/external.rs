//! External stages: `[stages.<name>] exec` and `prop3d swap <stage> --exec` start a command in place of
//! the built-in stage process, with the stage's environment and limits (`memory_max` as RLIMIT_DATA),
//! and only from the operator (a file or request no other user can write). The Python depth stage
//! (services/depth-python) serves a real pipeline, swapped in and out, and every frame is accounted for.
//!
//! The Python tests (`python_stage_*`) need the venv of `scripts/setup-python-stage` (or
//! `PROP3D_PY_STAGE`); without it they print `SKIPPED external depth stage: <reason>` and pass. The
//! others need nothing beyond the repository. We run as root: `chown nobody` / `chmod g+w` make a file
//! another user could write, and `runuser -u nobody` plays another user where it exists.
//!
//! These tests check behaviour and counts, never speed. They run one at a time (each loads both cores).

mod common;

use std::io::{BufRead, BufReader, Read};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{Counts, last_counts, prefix, prop3d, signal, status_json, wait_for};

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// uid of `nobody`, the other local user of these tests.
const NOBODY: u32 = 65534;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("repository root")
}

fn sample(name: &str) -> String {
    let p = repo().join("deploy/sample/kitti").join(name);
    format!("{:?}", p.to_string_lossy())
}

fn model(name: &str) -> String {
    let p = repo().join("services/scoring/tests/data").join(name);
    format!("{:?}", p.to_string_lossy())
}

/// `s` quoted for `/bin/sh`.
fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// `s` as a TOML string.
fn toml_str(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// The Python of the external stage's venv, or why there is none.
fn python_stage() -> Result<String, String> {
    let venv = std::env::var_os("PROP3D_PY_STAGE")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join("target/py-stage"));
    let py = venv.join("bin/python");
    if !py.exists() {
        return Err(format!(
            "no {} (run scripts/setup-python-stage)",
            py.display()
        ));
    }
    let out = Command::new(&py)
        .args(["-c", "import iceoryx2, numpy, cv2"])
        .output()
        .map_err(|e| format!("{}: {e}", py.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(format!(
            "{} cannot import iceoryx2, numpy and cv2: {}",
            py.display(),
            err.lines().last().unwrap_or_default()
        ));
    }
    Ok(py.to_string_lossy().into_owned())
}

/// The command line of the Python depth stage, or `None` (after saying SKIPPED) without its venv.
fn python_command(test: &str) -> Option<String> {
    match python_stage() {
        Ok(py) => Some(format!(
            "{} {}",
            sh_quote(&py),
            sh_quote(
                &repo()
                    .join("services/depth-python/prop3d_depth.py")
                    .to_string_lossy()
            )
        )),
        Err(reason) => {
            eprintln!("SKIPPED external depth stage: {reason} ({test})");
            None
        }
    }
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
            .args(["run", "--config", cfg.to_str().expect("utf8")])
            .args(["--bus-prefix", prefix])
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

    /// The stage's entry in the status file.
    fn stage(&self, name: &str) -> Option<serde_json::Value> {
        let s = status_json(&self.dir, &self.prefix)?;
        s["stages"]
            .as_array()?
            .iter()
            .find(|x| x["name"] == name)
            .cloned()
    }

    fn pid(&self, name: &str) -> Option<u32> {
        self.stage(name)?["pid"].as_u64().map(|p| p as u32)
    }

    /// Waits until the status file shows a running process of `name` other than `not`.
    fn wait_pid(&self, name: &str, not: Option<u32>) -> u32 {
        let mut pid = 0;
        wait_for(
            &format!("a {name} process"),
            Duration::from_secs(120),
            || {
                pid = self.pid(name).unwrap_or(0);
                pid != 0 && Some(pid) != not
            },
        );
        pid
    }

    fn swap(&self, args: &[&str]) -> Output {
        prop3d()
            .arg("swap")
            .args(args)
            .args(["--bus-prefix", &self.prefix, "--timeout-s", "120"])
            .env("PROP3D_RUN_DIR", &self.dir)
            .output()
            .expect("prop3d swap")
    }

    /// The run directory of this pipeline.
    fn run_dir(&self) -> PathBuf {
        self.dir.join(&self.prefix)
    }

    /// SIGTERM to the supervisor; its exit, stdout lines and stderr.
    fn stop(mut self) -> (bool, Vec<String>, String) {
        signal(self.child.id(), libc::SIGTERM);
        let ok = self.child.wait().expect("wait").success();
        self.finish(ok)
    }

    /// Waits until the supervisor exits by itself (the end of a replay), at most `timeout`.
    fn wait_end(mut self, timeout: Duration) -> (bool, Vec<String>, String) {
        let end = Instant::now() + timeout;
        let ok = loop {
            if let Some(st) = self.child.try_wait().expect("wait") {
                break st.success();
            }
            assert!(
                Instant::now() < end,
                "the run did not end within {timeout:?}"
            );
            std::thread::sleep(Duration::from_millis(100));
        };
        self.finish(ok)
    }

    fn finish(&mut self, ok: bool) -> (bool, Vec<String>, String) {
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
        let err = self.stderr.take().map(|h| h.join().unwrap_or_default());
        let lines = std::mem::take(&mut *self.lines.lock().unwrap_or_else(|e| e.into_inner()));
        (ok, lines, err.unwrap_or_default())
    }
}

fn assert_balanced(c: Counts, context: &str) {
    assert_eq!(c.in_flight, 0, "{c:?}\n{context}");
    assert_eq!(
        c.published,
        c.received + c.skipped + c.lost + c.rejected,
        "published = received + skipped + lost + rejected: {c:?}\n{context}"
    );
    assert_eq!((c.lost, c.rejected), (0, 0), "{c:?}\n{context}");
}

fn proc_cmdline(pid: u32) -> Vec<String> {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .unwrap_or_default()
        .split(|b| *b == 0)
        .filter(|a| !a.is_empty())
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect()
}

fn proc_environ(pid: u32) -> Vec<String> {
    std::fs::read(format!("/proc/{pid}/environ"))
        .unwrap_or_default()
        .split(|b| *b == 0)
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect()
}

/// The soft and hard "Max data size" of a process (RLIMIT_DATA), as /proc shows them (`None` once the
/// process is gone).
fn data_limit(pid: u32) -> Option<(String, String)> {
    let limits = std::fs::read_to_string(format!("/proc/{pid}/limits")).ok()?;
    let line = limits.lines().find(|l| l.starts_with("Max data size"))?;
    let mut f = line["Max data size".len()..].split_whitespace();
    Some((f.next()?.to_string(), f.next()?.to_string()))
}

fn chown(path: &Path, uid: u32) {
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).expect("path");
    // SAFETY: a NUL-terminated path; -1 keeps the group.
    let rc = unsafe { libc::chown(c.as_ptr(), uid, u32::MAX) };
    assert_eq!(
        rc,
        0,
        "chown {}: {}",
        path.display(),
        std::io::Error::last_os_error()
    );
}

fn chmod(path: &Path, mode: u32) {
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).expect("chmod");
}

fn mode_of(path: &Path) -> u32 {
    std::fs::metadata(path)
        .expect("metadata")
        .permissions()
        .mode()
        & 0o7777
}

/// A LIDAR pipeline (cheap: no stereo matching) of source, depth and sink.
fn lidar_pipeline(extra: &str) -> String {
    format!(
        "[pipeline]\nmode = \"lidar\"\nstages = [\"source\", \"depth\", \"sink\"]\n\
         restart_backoff_ms = 100\n\
         [source]\ndataset = {}\nlayout = \"object\"\nrate = \"4\"\nloop = true\n\
         [sink]\nper_frame = true\nsummary_every_s = 0.0\n{extra}",
        sample("object")
    )
}

/// `prop3d stage depth` itself, started through `exec` with the variables of the stage contract.
fn builtin_through_exec() -> String {
    format!(
        "{} stage depth --config \"$PROP3D_CONFIG\" --bus-prefix \"$PROP3D_BUS_PREFIX\" --instance \
         \"$PROP3D_INSTANCE\"",
        sh_quote(env!("CARGO_BIN_EXE_prop3d"))
    )
}

/// `[stages.depth] exec` at start: the command (here the built-in depth stage itself, run through the
/// contract's environment, so that this test needs no Python) serves in place of the built-in one, with
/// the pid of the command (sh `exec`), the stage's environment and `memory_max` as RLIMIT_DATA. A plain
/// `prop3d swap depth` starts what the config says: the command again.
#[test]
fn exec_runs_a_command_in_place_of_the_built_in_stage_with_its_environment_and_limits() {
    let _one = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("exec");
    let cmd = builtin_through_exec();
    let config = lidar_pipeline(&format!(
        "[stages.depth]\nexec = {}\nmemory_max = \"3G\"\n[stages.sink]\nmemory_max = 1073741824\n",
        toml_str(&cmd)
    ));
    let pipeline = Pipeline::start(dir.path(), &p, &config, &[]);
    pipeline.wait_delivered(3, Duration::from_secs(120));
    let run = pipeline.run_dir();
    assert_eq!(
        mode_of(&run),
        0o750,
        "the run directory is its user's (and its group may read)"
    );

    let pid = pipeline.wait_pid("depth", None);
    let argv = proc_cmdline(pid);
    assert_eq!(
        argv.first().map(String::as_str),
        Some(env!("CARGO_BIN_EXE_prop3d")),
        "the stage's pid is the command's own (sh exec): {argv:?}"
    );
    assert_eq!(argv.get(1).map(String::as_str), Some("stage"), "{argv:?}");
    let env = proc_environ(pid);
    let config_path = run.join("pipeline.toml");
    for var in [
        "PROP3D_STAGE=depth".to_string(),
        "PROP3D_INSTANCE=depth".to_string(),
        format!("PROP3D_BUS_PREFIX={p}"),
        format!("PROP3D_CONFIG={}", config_path.display()),
    ] {
        assert!(env.contains(&var), "{var} not in the environment: {env:?}");
    }
    let three_g = (3u64 << 30).to_string();
    assert_eq!(
        data_limit(pid),
        Some((three_g.clone(), three_g)),
        "memory_max"
    );
    let sink = pipeline.pid("sink").expect("sink pid");
    let one_g = (1u64 << 30).to_string();
    assert_eq!(data_limit(sink), Some((one_g.clone(), one_g)), "memory_max");
    let source = pipeline.pid("source").expect("source pid");
    assert_eq!(
        data_limit(source).map(|l| l.0).as_deref(),
        Some("unlimited"),
        "no memory_max, no limit"
    );
    let st = pipeline.stage("depth").expect("depth in status");
    assert_eq!(st["exec"].as_str(), Some(cmd.as_str()), "{st}");

    // A plain swap starts what the config says: the command again, as a new process.
    let out = pipeline.swap(&["depth"]);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(said.contains("(exec: "), "{said}");
    let new = pipeline.wait_pid("depth", Some(pid));
    assert_eq!(
        proc_cmdline(new).get(1).map(String::as_str),
        Some("stage"),
        "{:?}",
        proc_cmdline(new)
    );
    let before = pipeline.delivered();
    pipeline.wait_delivered(before + 3, Duration::from_secs(120));

    let (ok, lines, err) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{err}");
    let c = last_counts(&lines);
    eprintln!("exec at start, ledger at the end: {c:?}");
    assert_balanced(c, &err);
}

/// Whether `runuser` is there to play another local user.
fn runuser() -> Option<PathBuf> {
    ["/usr/sbin/runuser", "/sbin/runuser", "/usr/bin/runuser"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

/// Waits for the supervisor's answer to a request written by hand.
fn answer(run: &Path) -> String {
    let done = run.join("swap.done");
    let mut text = String::new();
    wait_for("the answer in swap.done", Duration::from_secs(60), || {
        text = std::fs::read_to_string(&done).unwrap_or_default();
        !text.is_empty()
    });
    let _ = std::fs::remove_file(&done);
    text
}

/// Writes `control/swap.request` as `prop3d swap` would, but with `owner` and `mode`, in one rename.
fn forge_request(run: &Path, text: &str, owner: u32, mode: u32) {
    let tmp = run.join("control/forged.tmp");
    std::fs::write(&tmp, text).expect("request");
    chmod(&tmp, mode);
    chown(&tmp, owner);
    std::fs::rename(&tmp, run.join("control/swap.request")).expect("rename");
}

/// A command is run only from the operator: a config file or swap request that another user owns or
/// could write is refused, naming the file and why, before anything starts (at `prop3d run`) or while
/// the old process keeps serving (at a swap); the run directory is private, so another user cannot even
/// ask.
#[test]
fn exec_is_refused_from_files_and_requests_another_user_could_write() {
    let _one = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let marker = dir.path().join("ran");
    let touch = format!("/bin/touch {}", sh_quote(&marker.to_string_lossy()));

    // At start: the file, and the folder it is in.
    let conf = dir.path().join("conf");
    std::fs::create_dir(&conf).expect("conf dir");
    chmod(&conf, 0o755);
    let cfg = conf.join("exec.toml");
    let with_exec = lidar_pipeline(&format!("[stages.depth]\nexec = {}\n", toml_str(&touch)));
    let shown = cfg.display().to_string();
    let cases: [(&str, u32, Option<u32>, u32, String); 5] = [
        (
            "owned by nobody",
            0o644,
            Some(NOBODY),
            0o755,
            format!("the file is owned by uid {NOBODY}, not by this supervisor's uid 0 or root"),
        ),
        (
            "group-writable",
            0o664,
            None,
            0o755,
            "the file is writable by its group (mode 664)".into(),
        ),
        (
            "world-writable",
            0o646,
            None,
            0o755,
            "the file is writable by others (mode 646)".into(),
        ),
        (
            "in a world-writable folder",
            0o644,
            None,
            0o777,
            format!(
                "its folder {} is writable by others (mode 777)",
                conf.display()
            ),
        ),
        (
            "in a group-writable folder",
            0o644,
            None,
            0o775,
            format!(
                "its folder {} is writable by its group (mode 775)",
                conf.display()
            ),
        ),
    ];
    for (what, mode, owner, dir_mode, why) in cases {
        std::fs::write(&cfg, &with_exec).expect("config");
        chmod(&cfg, mode);
        chown(&cfg, owner.unwrap_or(0));
        chmod(&conf, dir_mode);
        let p = prefix("refuse");
        let out = prop3d()
            .args(["run", "--config", &shown, "--bus-prefix", &p])
            .env("PROP3D_RUN_DIR", dir.path())
            .output()
            .expect("run");
        let said = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{what}: {said}");
        let expected = format!("error: {shown}: [stages.depth] exec refused: {why}");
        assert!(
            said.contains(&expected),
            "{what}: {expected}\nnot in:\n{said}"
        );
        assert!(
            !dir.path().join(&p).join("pipeline.toml").exists(),
            "{what}: refused before anything started"
        );
        chown(&cfg, 0);
        chmod(&conf, 0o755);
    }
    // Bad values name the key.
    for (extra, expected) in [
        (
            "[stages.depth]\nmemory_max = \"lots\"\n",
            "[stages.depth] memory_max: \"lots\" is not a size",
        ),
        (
            "[stages.depth]\nmemory_max = 0\n",
            "[stages.depth] memory_max: expected more than 0 bytes",
        ),
        (
            "[stages.depth]\nexec = \"\"\n",
            "[stages.depth] exec: expected a command",
        ),
    ] {
        std::fs::write(&cfg, lidar_pipeline(extra)).expect("config");
        chmod(&cfg, 0o644);
        let out = prop3d()
            .args(["run", "--config", &shown, "--bus-prefix", &prefix("bad")])
            .env("PROP3D_RUN_DIR", dir.path())
            .output()
            .expect("run");
        let said = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{extra}: {said}");
        assert!(said.contains(expected), "{expected}\nnot in:\n{said}");
    }
    assert!(!marker.exists(), "a refused command ran");

    // A running pipeline (built-in depth): its run directory is private.
    let p = prefix("reqs");
    let pipeline = Pipeline::start(dir.path(), &p, &lidar_pipeline(""), &[]);
    pipeline.wait_delivered(2, Duration::from_secs(120));
    let run = pipeline.run_dir();
    assert_eq!(
        mode_of(&run),
        0o750,
        "the run directory is its user's (and its group may read)"
    );
    let depth = pipeline.wait_pid("depth", None);

    // Another user cannot reach it to ask (the folder above it open to all, as /tmp/prop3d would be).
    chmod(dir.path(), 0o755);
    match runuser() {
        Some(runuser) => {
            let out = Command::new(runuser)
                .args(["-u", "nobody", "--", "env"])
                .arg(format!("PROP3D_RUN_DIR={}", dir.path().display()))
                .arg(env!("CARGO_BIN_EXE_prop3d"))
                .args(["swap", "depth", "--bus-prefix", &p, "--exec", &touch])
                .args(["--timeout-s", "10"])
                .output()
                .expect("runuser");
            let said = String::from_utf8_lossy(&out.stderr);
            assert!(
                !out.status.success(),
                "another user's swap went through: {said}"
            );
            assert!(said.contains("permission denied"), "{said}");
            eprintln!("another user's prop3d swap --exec: {}", said.trim());
        }
        None => eprintln!(
            "SKIPPED the runuser part (no runuser here): another user's prop3d swap is not tried"
        ),
    }

    // A request another user owns, or could have written, is refused; the old process keeps serving.
    let request = format!("depth\n\nexec {touch}\ncwd /\n");
    for (owner, mode, why) in [
        (NOBODY, 0o600, format!("the file is owned by uid {NOBODY}")),
        (
            0,
            0o620,
            "the file is writable by its group (mode 620)".into(),
        ),
        (0, 0o602, "the file is writable by others (mode 602)".into()),
    ] {
        forge_request(&run, &request, owner, mode);
        let said = answer(&run);
        let expected = format!(
            "error {}: the request to run a command as stage depth is refused: {why}",
            run.join("control/swap.request").display()
        );
        assert!(said.starts_with(&expected), "{expected}\nnot in:\n{said}");
        assert!(said.contains("the old process keeps serving"), "{said}");
    }
    // A config file another user owns cannot name the command either.
    let theirs = conf.join("theirs.toml");
    std::fs::write(
        &theirs,
        format!(
            "[pipeline]\nmode = \"lidar\"\n[stages.depth]\nexec = {}\n",
            toml_str(&touch)
        ),
    )
    .expect("cfg");
    chown(&theirs, NOBODY);
    let out = pipeline.swap(&["depth", "--config", &theirs.to_string_lossy()]);
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{said}");
    let expected = format!(
        "{}: [stages.depth] exec refused: the file is owned by uid {NOBODY}",
        theirs.display()
    );
    assert!(said.contains(&expected), "{expected}\nnot in:\n{said}");
    // A swap's config file gets the same checks of its [stages] values as at start.
    let bad = conf.join("bad-limit.toml");
    std::fs::write(
        &bad,
        "[pipeline]\nmode = \"lidar\"\n[stages.depth]\nmemory_max = \"lots\"\n",
    )
    .expect("cfg");
    let out = pipeline.swap(&["depth", "--config", &bad.to_string_lossy()]);
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{said}");
    assert!(
        said.contains("[stages.depth] memory_max: \"lots\" is not a size"),
        "{said}"
    );

    assert!(!marker.exists(), "a refused command ran");
    let st = pipeline.stage("depth").expect("depth");
    assert_eq!(
        (st["pid"].as_u64(), st["restarts"].as_u64()),
        (Some(u64::from(depth)), Some(0)),
        "the depth stage changed: {st}"
    );
    let before = pipeline.delivered();
    pipeline.wait_delivered(before + 2, Duration::from_secs(120));
    let (ok, lines, err) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{err}");
    assert_eq!(err.matches("ready stage=depth").count(), 1, "{err}");
    assert_balanced(last_counts(&lines), &err);
}

/// The Python depth stage swapped into a running stereo pipeline (`prop3d swap depth --exec`) and back
/// to the built-in one (`prop3d swap depth`): it publishes depth frames that ground, proposals, scoring
/// and the sink accept (nothing rejected), and not one frame is lost. Lockstep: one frame in flight, so
/// each phase handles every frame (a free-running swap can lose the frame an old stage finishes after
/// the new one published a later one; see docs/runbook.md).
#[test]
fn python_stage_swapped_in_and_out_loses_no_frame() {
    let Some(py) = python_command("python_stage_swapped_in_and_out_loses_no_frame") else {
        return;
    };
    let _one = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("pyswap");
    let config = format!(
        "[pipeline]\nmode = \"stereo\"\n\
         stages = [\"source\", \"depth\", \"ground\", \"proposals\", \"scoring\", \"sink\"]\n\
         [source]\ndataset = {}\nlayout = \"odometry\"\nrate = \"4\"\nloop = true\n\
         [scoring]\nmodel = {}\nthreads = 1\ntop_n = 50\n\
         [sink]\nper_frame = true\nsummary_every_s = 0.0\n",
        sample("odometry"),
        model("tiny-rgb.onnx"),
    );
    let pipeline = Pipeline::start(dir.path(), &p, &config, &["--lockstep"]);
    pipeline.wait_delivered(3, Duration::from_secs(180));
    let builtin = pipeline.wait_pid("depth", None);

    let out = pipeline.swap(&["depth", "--exec", &py]);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "swap to Python: {said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(said.contains("(exec: "), "{said}");
    let python = pipeline.wait_pid("depth", Some(builtin));
    let argv = proc_cmdline(python);
    assert!(
        argv.iter().any(|a| a.ends_with("prop3d_depth.py")),
        "{argv:?}"
    );
    let before = pipeline.delivered();
    pipeline.wait_delivered(before + 4, Duration::from_secs(180));
    let mut by_python = 0;
    wait_for(
        "frames published by the Python stage in its telemetry",
        Duration::from_secs(30),
        || {
            let st = pipeline.stage("depth");
            by_python = st
                .as_ref()
                .filter(|s| s["pid"].as_u64() == Some(u64::from(python)))
                .and_then(|s| s["frames_out"].as_u64())
                .unwrap_or(0);
            by_python >= 3
        },
    );
    let st = pipeline.stage("depth").expect("depth");
    assert_eq!(st["rejected"].as_u64(), Some(0), "{st}");

    let out = pipeline.swap(&["depth"]);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "swap back: {said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(said.contains("(built-in)"), "{said}");
    let back = pipeline.wait_pid("depth", Some(python));
    assert_eq!(
        proc_cmdline(back).first().map(String::as_str),
        Some(env!("CARGO_BIN_EXE_prop3d"))
    );
    let before = pipeline.delivered();
    pipeline.wait_delivered(before + 3, Duration::from_secs(180));

    let (ok, lines, err) = pipeline.stop();
    assert!(ok, "the supervisor did not exit 0\n{err}");
    let c = last_counts(&lines);
    eprintln!(
        "Python depth stage (pid {python}): {by_python} frames published while it served; ledger at \
         the end: {c:?}"
    );
    assert_balanced(c, &err);
    assert_eq!(c.skipped, 0, "lockstep skips nothing: {c:?}");
    assert!(
        lines.iter().any(|l| l.contains("stage scoring")),
        "detections reached the sink"
    );
}

/// The Python depth stage from `[stages.depth] exec` at start, at `--rate max`: it takes the newest
/// frame and reports the ones it skips (newest wins, overwritten in its buffer) to the ledger, so the
/// sink accounts for every frame with none lost; `memory_max` caps it too.
#[test]
fn python_stage_at_rate_max_reports_every_frame_it_skips() {
    // The admission bound off (`max_in_flight = 0`): at rate max the source would otherwise wait for
    // room, and the stage would have nothing to skip.
    let Some(py) = python_command("python_stage_at_rate_max_reports_every_frame_it_skips") else {
        return;
    };
    let _one = serial();
    let dir = tempfile::tempdir().expect("tmp");
    let p = prefix("pymax");
    let config = format!(
        "[pipeline]\nmode = \"stereo\"\nstages = [\"source\", \"depth\", \"sink\"]\n\
         [source]\ndataset = {}\nlayout = \"odometry\"\nrate = \"max\"\nloop = true\nmax_frames = 60\n\
         max_in_flight = 0\n\
         [sink]\nper_frame = true\nsummary_every_s = 0.0\n\
         [stages.depth]\nexec = {}\nmemory_max = \"4G\"\n",
        sample("odometry"),
        toml_str(&py),
    );
    let pipeline = Pipeline::start(dir.path(), &p, &config, &[]);
    let pid = pipeline.wait_pid("depth", None);
    // (Unless the short run already ended.)
    let argv = proc_cmdline(pid);
    if let (false, Some(limit)) = (argv.is_empty(), data_limit(pid)) {
        assert!(
            argv.iter().any(|a| a.ends_with("prop3d_depth.py")),
            "{argv:?}"
        );
        let four_g = (4u64 << 30).to_string();
        assert_eq!(limit, (four_g.clone(), four_g), "memory_max");
    }
    let (ok, lines, err) = pipeline.wait_end(Duration::from_secs(300));
    assert!(ok, "the run did not exit 0\n{err}");
    let c = last_counts(&lines);
    eprintln!("Python depth stage at rate max: {c:?}");
    assert_balanced(c, &err);
    assert_eq!(c.published, 60, "{c:?}");
    assert!(c.received >= 1 && c.skipped > 0, "{c:?}\n{err}");
}
