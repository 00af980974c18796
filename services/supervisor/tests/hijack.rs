//! Another local user cannot steer a pipeline (issue 16's hijack cases): a run directory made in
//! advance by someone else, or open to others, is refused before anything is written; a symbolic link
//! planted in the run directory is never followed; a control request cannot bring in code (`[scoring]
//! ort_library`, `[stages.<name>] exec`), and one from a member of the operators' group may swap a stage
//! but not name a command. `runuser -u nobody` plays the other user (these tests run as root in CI);
//! without root or runuser the parts that need them say SKIPPED.

mod common;

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

use common::{prefix, prop3d, status_json, wait_for};

const NOBODY: u32 = 65534;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("repo")
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

fn chown(path: &Path, uid: u32) {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).expect("path");
    // SAFETY: lchown reads the NUL-terminated path only.
    let rc = unsafe { libc::lchown(c.as_ptr(), uid, uid) };
    assert_eq!(rc, 0, "chown {}", path.display());
}

fn chmod(path: &Path, mode: u32) {
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).expect("chmod");
}

fn runuser() -> Option<PathBuf> {
    ["/usr/sbin/runuser", "/sbin/runuser", "/usr/bin/runuser"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

/// A quick pipeline: the object sample's LIDAR frames, source and sink only.
fn small_pipeline() -> String {
    format!(
        "[pipeline]\nmode = \"lidar\"\nstages = [\"source\", \"sink\"]\n\
         [source]\ndataset = \"{}\"\nlayout = \"object\"\nrate = \"max\"\nmax_frames = 2\n",
        repo().join("deploy/sample/kitti/object").display()
    )
}

fn run_once(root: &Path, config: &Path, p: &str) -> Output {
    prop3d()
        .args(["run", "--config"])
        .arg(config)
        .args(["--bus-prefix", p])
        .env("PROP3D_RUN_DIR", root)
        .output()
        .expect("prop3d run")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_run_directory_another_user_made_in_advance_or_others_may_write_is_refused() {
    if !is_root() {
        eprintln!("SKIPPED: needs root to make a folder of another user's");
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path().join("runs");
    std::fs::create_dir(&root).expect("root");
    chmod(&root, 0o755);
    let cfg = tmp.path().join("p.toml");
    std::fs::write(&cfg, small_pipeline()).expect("config");

    // World-writable and another user's: as after a reboot, when /tmp/prop3d/<prefix> is free to take.
    let p = prefix("theirs");
    let dir = root.join(&p);
    std::fs::create_dir(&dir).expect("dir");
    chmod(&dir, 0o777);
    chown(&dir, NOBODY);
    let out = run_once(&root, &cfg, &p);
    let said = stderr(&out);
    assert!(!out.status.success(), "{said}");
    let expected = format!(
        "the run directory {} is refused: it belongs to uid {NOBODY}, not to this user (uid 0)",
        dir.display()
    );
    assert!(said.contains(&expected), "{expected}\nnot in:\n{said}");
    assert_eq!(
        std::fs::read_dir(&dir).expect("dir").count(),
        0,
        "nothing was written in it"
    );

    // Ours, but open to others: someone may already have left a request in it.
    chown(&dir, 0);
    for (mode, why) in [
        (0o777, "others may write in it (mode 777)"),
        (0o775, "its group may write in it (mode 775)"),
    ] {
        chmod(&dir, mode);
        let out = run_once(&root, &cfg, &p);
        let said = stderr(&out);
        assert!(!out.status.success(), "{said}");
        assert!(said.contains(why), "{why}\nnot in:\n{said}");
    }
    assert_eq!(std::fs::read_dir(&dir).expect("dir").count(), 0);

    // A symbolic link in its place (to a folder of the attacker's).
    let p2 = prefix("link");
    std::os::unix::fs::symlink(&dir, root.join(&p2)).expect("link");
    let out = run_once(&root, &cfg, &p2);
    assert!(
        !out.status.success() && stderr(&out).contains("symbolic link"),
        "{}",
        stderr(&out)
    );

    // A run root of another user's, open to all and not sticky: they could swap run directories.
    let their_root = tmp.path().join("their-root");
    std::fs::create_dir(&their_root).expect("root");
    chmod(&their_root, 0o777);
    chown(&their_root, NOBODY);
    let out = run_once(&their_root, &cfg, &prefix("root"));
    let said = stderr(&out);
    assert!(!out.status.success(), "{said}");
    assert!(
        said.contains(&format!(
            "the run root {} is refused: it belongs to uid {NOBODY}",
            their_root.display()
        )),
        "{said}"
    );

    // The same folder made properly works, and is created 0750.
    chmod(&dir, 0o750);
    let out = run_once(&root, &cfg, &p);
    assert!(out.status.success(), "{}", stderr(&out));
    let fresh = prefix("fresh");
    let out = run_once(&root, &cfg, &fresh);
    assert!(out.status.success(), "{}", stderr(&out));
    let mode = std::fs::metadata(root.join(&fresh))
        .expect("made")
        .permissions()
        .mode();
    assert_eq!(mode & 0o7777 & !0o2000, 0o750, "mode {mode:o}");
}

#[test]
fn symbolic_links_planted_in_the_run_directory_are_not_followed() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path().join("runs");
    let p = prefix("links");
    let dir = root.join(&p);
    std::fs::create_dir_all(&dir).expect("dir");
    chmod(&dir, 0o750);
    let victim = tmp.path().join("victim");
    std::fs::write(&victim, "precious\n").expect("victim");
    for name in [
        "status.json",
        "pipeline.toml",
        "ledger.state",
        "source.state",
        "swap.done",
    ] {
        std::os::unix::fs::symlink(&victim, dir.join(name)).expect("link");
    }
    let cfg = tmp.path().join("p.toml");
    std::fs::write(&cfg, small_pipeline()).expect("config");
    let out = run_once(&root, &cfg, &p);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(
        std::fs::read_to_string(&victim).expect("victim"),
        "precious\n",
        "a link was written through"
    );
    let meta = std::fs::symlink_metadata(dir.join("pipeline.toml")).expect("config");
    assert!(
        meta.is_file(),
        "the effective config replaced the link, not its target"
    );
    for state in ["ledger.state", "source.state"] {
        let meta = std::fs::symlink_metadata(dir.join(state)).expect("state");
        assert!(meta.is_file(), "{state} is a file of its own now");
    }
}

/// A running pipeline with a scoring stage, stopped (SIGTERM) when dropped.
struct Running {
    child: Child,
    root: PathBuf,
    prefix: String,
}

impl Drop for Running {
    fn drop(&mut self) {
        common::signal(self.child.id(), libc::SIGTERM);
        let end = std::time::Instant::now() + Duration::from_secs(30);
        while std::time::Instant::now() < end {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Running {
    fn swap(&self, args: &[&str]) -> Output {
        prop3d()
            .arg("swap")
            .args(args)
            .args(["--bus-prefix", &self.prefix, "--timeout-s", "120"])
            .env("PROP3D_RUN_DIR", &self.root)
            .output()
            .expect("prop3d swap")
    }

    fn pid(&self, stage: &str) -> Option<u64> {
        let s = status_json(&self.root, &self.prefix)?;
        s["stages"]
            .as_array()?
            .iter()
            .find(|st| st["name"] == stage)?["pid"]
            .as_u64()
    }
}

#[test]
fn a_control_request_cannot_change_ort_library_or_exec() {
    let tmp = tempfile::tempdir().expect("tmp");
    chmod(tmp.path(), 0o755);
    let root = tmp.path().join("runs");
    std::fs::create_dir(&root).expect("root");
    chmod(&root, 0o755);
    let marker = tmp.path().join("ran");
    let conf = tmp.path().join("conf");
    std::fs::create_dir(&conf).expect("conf");
    chmod(&conf, 0o755);
    let base = format!(
        "[pipeline]\nmode = \"lidar\"\n\
         stages = [\"source\", \"depth\", \"ground\", \"proposals\", \"scoring\", \"sink\"]\n\
         [source]\ndataset = \"{}\"\nlayout = \"object\"\nrate = \"2\"\nloop = true\n\
         [sink]\nper_frame = false\n",
        repo().join("deploy/sample/kitti/object").display()
    );
    let cfg = conf.join("p.toml");
    std::fs::write(&cfg, &base).expect("config");
    let p = prefix("code");
    // `nogroup` plays the operators' group: nobody (65534) is its member, root is not.
    let child = prop3d()
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--bus-prefix", &p])
        .env("PROP3D_RUN_DIR", &root)
        .env("PROP3D_GROUP", "nogroup")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("prop3d run");
    let running = Running {
        child,
        root: root.clone(),
        prefix: p.clone(),
    };
    wait_for("a delivered frame", Duration::from_secs(180), || {
        status_json(&root, &p)
            .and_then(|s| s["ledger"]["received"].as_u64())
            .is_some_and(|n| n >= 1)
    });
    let scoring = running.pid("scoring").expect("scoring pid");
    let depth = running.pid("depth").expect("depth pid");

    // A swap's config file that loads another ONNX Runtime: refused, the scoring stage keeps serving.
    let evil = conf.join("evil.toml");
    std::fs::write(&evil, format!("{base}[scoring]\nort_library = \"evil.so\"\n")).expect("cfg");
    let out = running.swap(&["scoring", "--config", &evil.to_string_lossy()]);
    let said = stderr(&out);
    assert!(!out.status.success(), "{said}");
    let expected = format!(
        "{}: [scoring] ort_library refused: it names {}, the running pipeline loads the installed \
         ONNX Runtime",
        evil.display(),
        conf.join("evil.so").display()
    );
    assert!(said.contains(&expected), "{expected}\nnot in:\n{said}");

    // One that names a command for depth, private to the operator as it is: refused all the same.
    let touch = format!("/bin/touch {}", marker.display());
    let with_exec = conf.join("exec.toml");
    std::fs::write(
        &with_exec,
        format!("{base}[stages.depth]\nexec = \"{touch}\"\n"),
    )
    .expect("cfg");
    let out = running.swap(&["depth", "--config", &with_exec.to_string_lossy()]);
    let said = stderr(&out);
    assert!(!out.status.success(), "{said}");
    assert!(
        said.contains(&format!(
            "{}: [stages.depth] exec refused: it names {touch:?}, the running pipeline runs the \
             built-in stage",
            with_exec.display()
        )),
        "{said}"
    );
    assert_eq!(running.pid("scoring"), Some(scoring), "scoring was replaced");
    assert_eq!(running.pid("depth"), Some(depth), "depth was replaced");

    // A member of the operators' group may swap a stage, but not name a command to run.
    match runuser() {
        Some(runuser) if is_root() => {
            let as_nobody = |args: &[&str]| {
                Command::new(&runuser)
                    .args(["-u", "nobody", "--", "env"])
                    .arg(format!("PROP3D_RUN_DIR={}", root.display()))
                    .arg(env!("CARGO_BIN_EXE_prop3d"))
                    .arg("swap")
                    .args(args)
                    .args(["--bus-prefix", &p, "--timeout-s", "120"])
                    .output()
                    .expect("runuser")
            };
            let out = as_nobody(&["depth", "--exec", &touch]);
            let said = stderr(&out);
            assert!(!out.status.success(), "{said}");
            assert!(
                said.contains("it comes from uid 65534, a member of the operators' group"),
                "{said}"
            );
            let out = as_nobody(&["depth"]);
            assert!(
                out.status.success(),
                "a group member's plain swap: {}{}",
                String::from_utf8_lossy(&out.stdout),
                stderr(&out)
            );
            assert!(String::from_utf8_lossy(&out.stdout).contains("swapped depth"));
            assert_ne!(running.pid("depth"), Some(depth), "depth was swapped");
        }
        _ => eprintln!("SKIPPED the operators' group part: needs root and runuser"),
    }
    assert!(!marker.exists(), "a refused command ran");
    drop(running);
}
