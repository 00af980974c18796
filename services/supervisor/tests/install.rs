//! `deploy/install.sh` stages a whole installation under a temporary DESTDIR (`--no-build`, with the
//! `prop3d` this test was built with and the ONNX Runtime of `scripts/setup-ort`), and the staged tree
//! runs on its own: `D/usr/bin/prop3d run --config D/etc/prop3d/pipeline.toml` replays the installed
//! sample through every stage process and delivers detections, with no path into the source tree (no
//! `ORT_DYLIB_PATH`, run from a folder outside the repository). Then `--uninstall` removes exactly what
//! the manifest lists, and the staged units pass `systemd-analyze` where it is installed.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::prefix;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("the repository")
}

fn install(args: &[&str]) -> Output {
    Command::new("bash")
        .arg(repo().join("deploy/install.sh"))
        .args(args)
        // A root build would run cargo as root: the installer refuses that unless told whom to build as.
        .env_remove("SUDO_USER")
        .output()
        .expect("bash deploy/install.sh")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Every file under `dir`, relative to it.
fn files(dir: &Path) -> Vec<String> {
    let mut all = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).expect("read_dir").flatten() {
            let p = e.path();
            if p.is_dir() && !p.is_symlink() {
                todo.push(p);
            } else {
                all.push(p.strip_prefix(dir).expect("under").display().to_string());
            }
        }
    }
    all.sort();
    all
}

#[test]
fn install_stages_a_tree_that_runs_end_to_end_and_uninstalls_to_nothing() {
    let ort = repo().join("target/onnxruntime");
    if !ort.join("LICENSE").is_file() || !ort.join("libonnxruntime.so.1.31.1").is_file() {
        eprintln!(
            "SKIPPED install test: {} has no ONNX Runtime with its licence (run scripts/setup-ort)",
            ort.display()
        );
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let dest = tmp.path().join("stage");
    let dest_s = dest.to_string_lossy().into_owned();
    let bin = env!("CARGO_BIN_EXE_prop3d");

    // --- stage it
    let out = install(&[
        "--no-build",
        "--bin",
        bin,
        "--destdir",
        &dest_s,
        "--prefix",
        "/usr",
    ]);
    let said = text(&out);
    assert!(out.status.success(), "install.sh failed:\n{said}");
    // Nothing outside DESTDIR: the system steps are printed, not run.
    for step in [
        "useradd --system",
        "systemctl daemon-reload",
        "chown root:prop3d",
    ] {
        assert!(said.contains(step), "{step:?} not printed:\n{said}");
    }
    for f in [
        "usr/bin/prop3d",
        "usr/lib/prop3d/libonnxruntime.so.1.31.1",
        "usr/lib/prop3d/libonnxruntime_providers_shared.so",
        "usr/share/doc/prop3d/LICENSE",
        "usr/share/doc/prop3d/THIRD_PARTY_NOTICES",
        "usr/share/doc/prop3d/dejavu/LICENSE",
        "usr/share/doc/prop3d/onnxruntime/LICENSE",
        "usr/share/doc/prop3d/onnxruntime/ThirdPartyNotices.txt",
        "usr/share/prop3d/models/scoring-rgb-v1.onnx",
        "usr/share/prop3d/models/ground-mlp-v1.json",
        "usr/share/prop3d/config/default.toml",
        "usr/share/prop3d/sample/kitti/LICENSE",
        "usr/share/prop3d/sample/kitti/README.md",
        "usr/share/prop3d/sample/kitti/odometry/sequences/00/calib.txt",
        "usr/share/prop3d/install-manifest",
        // /usr's config goes to /etc/prop3d.
        "etc/prop3d/pipeline.toml",
        "usr/lib/systemd/system/prop3d.service",
        "usr/lib/systemd/system/prop3d-depth.service",
        "usr/lib/systemd/system/prop3d-stages.target",
    ] {
        assert!(dest.join(f).is_file(), "{f} not installed:\n{said}");
    }
    let unit =
        std::fs::read_to_string(dest.join("usr/lib/systemd/system/prop3d.service")).expect("unit");
    assert!(
        unit.contains("ExecStart=/usr/bin/prop3d run --config /etc/prop3d/pipeline.toml"),
        "{unit}"
    );
    let scoring =
        std::fs::read_to_string(dest.join("usr/lib/systemd/system/prop3d-scoring.service"))
            .expect("unit");
    assert!(
        scoring.contains("ORT_DYLIB_PATH=/usr/lib/prop3d/libonnxruntime.so.1.31.1"),
        "{scoring}"
    );
    let manifest =
        std::fs::read_to_string(dest.join("usr/share/prop3d/install-manifest")).expect("manifest");
    let listed = manifest.lines().filter(|l| l.starts_with("f ")).count();
    // Every staged file is in the manifest, but the manifest itself.
    assert_eq!(listed + 1, files(&dest).len(), "{manifest}");
    let pipeline = dest.join("etc/prop3d/pipeline.toml");
    let mode = std::os::unix::fs::PermissionsExt::mode(
        &std::fs::metadata(&pipeline).expect("meta").permissions(),
    );
    assert_eq!(mode & 0o777, 0o640, "the config is not for everyone");

    // A second install over it is refused (the manifest says what is there).
    let again = install(&[
        "--no-build",
        "--bin",
        bin,
        "--destdir",
        &dest_s,
        "--prefix",
        "/usr",
    ]);
    assert!(!again.status.success(), "{}", text(&again));
    assert!(
        text(&again).contains("--uninstall first"),
        "{}",
        text(&again)
    );

    // --- run the staged tree, away from the repository, with nothing pointing into it
    let run_root = tmp.path().join("run");
    let results = tmp.path().join("results");
    let p = prefix("installed");
    let out = Command::new(dest.join("usr/bin/prop3d"))
        .args(["run", "--config"])
        .arg(&pipeline)
        .args(["--bus-prefix", &p, "--lockstep", "--rate", "max"])
        .args(["--max-frames", "2", "--output"])
        .arg(&results)
        .env("PROP3D_RUN_DIR", &run_root)
        .env("RUST_LOG", "info")
        .env_remove("ORT_DYLIB_PATH")
        .env_remove("PROP3D_IPC_DIR")
        .current_dir(tmp.path())
        .output()
        .expect("the installed prop3d");
    let said = text(&out);
    assert!(out.status.success(), "the staged pipeline failed:\n{said}");
    assert!(
        said.contains("frames: published 2, received 2"),
        "not every frame was delivered:\n{said}"
    );
    // Detections, as KITTI result files (the sample's cars score well above the threshold).
    let rows: usize = std::fs::read_dir(&results)
        .expect("result files")
        .flatten()
        .map(|e| {
            std::fs::read_to_string(e.path())
                .unwrap_or_default()
                .lines()
                .count()
        })
        .sum();
    assert!(rows > 0, "no detection in {}:\n{said}", results.display());
    // The stages read the installed files, not the repository's: the effective config names the staged
    // tree for every path, and the scoring stage loaded the staged ONNX Runtime.
    let effective =
        std::fs::read_to_string(run_root.join(&p).join("pipeline.toml")).expect("effective");
    let staged = dest.canonicalize().expect("staged");
    for key in ["dataset", "model"] {
        let line = effective
            .lines()
            .find(|l| l.starts_with(&format!("{key} =")))
            .unwrap_or_else(|| panic!("no {key} in\n{effective}"));
        assert!(
            line.contains(&*staged.to_string_lossy()),
            "{line} is not in the staged tree"
        );
    }
    assert!(
        !effective.contains(&*repo().to_string_lossy()),
        "the installed pipeline reads the source tree:\n{effective}"
    );
    assert!(
        said.contains(&*staged.join("usr/lib/prop3d").to_string_lossy()),
        "the scoring stage did not load the staged ONNX Runtime:\n{said}"
    );

    // --- the staged units, where systemd-analyze is installed (PID 1 need not be systemd)
    if let Ok(o) = Command::new("systemd-analyze").arg("--version").output()
        && o.status.success()
    {
        let runbook =
            std::fs::read_to_string(repo().join("docs/runbook.md")).expect("docs/runbook.md");
        for u in [
            "prop3d.service",
            "prop3d-source.service",
            "prop3d-depth.service",
            "prop3d-ground.service",
            "prop3d-proposals.service",
            "prop3d-scoring.service",
            "prop3d-sink.service",
        ] {
            let path = dest.join("usr/lib/systemd/system").join(u);
            let o = Command::new("systemd-analyze")
                .args(["security", "--offline=true", "--threshold=45"])
                .arg(&path)
                .output()
                .expect("systemd-analyze");
            let said = text(&o);
            assert!(o.status.success(), "{u}: exposure over 4.5:\n{said}");
            // The runbook's table says what this unit scores (it had drifted once: keep it true).
            let exposure = said
                .lines()
                .find_map(|l| l.split_once(&format!("Overall exposure level for {u}: ")))
                .and_then(|(_, r)| r.split_whitespace().next())
                .unwrap_or_else(|| panic!("{u}: no overall exposure in:\n{said}"))
                .to_string();
            let stem = u.trim_start_matches("prop3d").trim_end_matches(".service");
            let row = runbook
                .lines()
                .find(|l| {
                    l.starts_with("| `prop3d")
                        && (l.starts_with(&format!("| `{u}`"))
                            || (!stem.is_empty() && l.contains(&stem[1..]) && l.contains("/")))
                })
                .unwrap_or_else(|| panic!("docs/runbook.md has no exposure row for {u}"));
            assert!(
                row.contains(&format!("| {exposure} ")),
                "{u} scores {exposure}, docs/runbook.md says: {row}"
            );
            // verify checks that ExecStart's binary exists: point it at the staged one (--root= would
            // need a whole system's units in the staged tree).
            let unit = std::fs::read_to_string(&path).expect("unit").replace(
                "/usr/bin/prop3d",
                &dest.join("usr/bin/prop3d").to_string_lossy(),
            );
            let checked = tmp.path().join(u);
            std::fs::write(&checked, unit).expect("unit copy");
            let o = Command::new("systemd-analyze")
                .arg("verify")
                .arg(&checked)
                .output()
                .expect("systemd-analyze");
            let said = text(&o);
            assert!(o.status.success(), "{u}: systemd-analyze verify:\n{said}");
        }
    } else {
        eprintln!("SKIPPED systemd-analyze of the staged units: not installed");
    }

    // --- uninstall: exactly what the manifest lists, and a changed config stays
    let before = files(&dest);
    std::fs::write(
        dest.join("usr/share/prop3d/config/lidar.toml"),
        "# an operator's edit\n",
    )
    .expect("edit");
    let out = install(&["--uninstall", "--destdir", &dest_s, "--prefix", "/usr"]);
    let said = text(&out);
    assert!(out.status.success(), "uninstall failed:\n{said}");
    assert!(
        said.contains("kept (changed since it was installed): /usr/share/prop3d/config/lidar.toml"),
        "{said}"
    );
    assert_eq!(
        files(&dest),
        vec!["usr/share/prop3d/config/lidar.toml".to_string()],
        "left behind of {} files:\n{said}",
        before.len()
    );
}
