//! Config errors name the operator's file and line, for the stage sections too (before, a stage's
//! error named the re-serialised effective config in the run directory), and a TOML integer is taken
//! where a number is meant (`rate = 2`).

mod common;

use std::path::{Path, PathBuf};

use common::{prefix, prop3d};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("repo")
}

fn lidar(extra: &str) -> String {
    format!(
        "[pipeline]\nmode = \"lidar\"\nstages = [\"source\", \"depth\", \"sink\"]\n\
         [source]\ndataset = \"{}\"\nlayout = \"object\"\nrate = 20\nmax_frames = 2\n{extra}",
        repo().join("deploy/sample/kitti/object").display()
    )
}

#[test]
fn a_bad_key_of_a_stage_section_names_the_users_file_and_line() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg = tmp.path().join("mine.toml");
    // The stage section starts on line 9 (after the 8 lines of `lidar`); its bad key is on line 10.
    for (extra, line, said) in [
        ("[depth]\nwidht = 640\n", 10, "[depth]: unknown field `widht`"),
        (
            "[depth.sgm]\np1 = \"eight\"\n",
            10,
            "[depth]: invalid type: string \"eight\"",
        ),
        ("[ground]\nransac = 3\n", 10, "[ground]: unknown field `ransac`"),
        (
            "[proposals]\nk = -1\n",
            10,
            "[proposals]: invalid value: integer `-1`",
        ),
    ] {
        std::fs::write(&cfg, lidar(extra)).expect("config");
        let run = tmp.path().join("run");
        let out = prop3d()
            .args(["run", "--config"])
            .arg(&cfg)
            .args(["--bus-prefix", &prefix("line")])
            .env("PROP3D_RUN_DIR", &run)
            .output()
            .expect("run");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{extra}: {err}");
        let expected = format!("error: {}:{line}: {said}", cfg.display());
        assert!(err.contains(&expected), "{expected}\nnot in:\n{err}");
        assert!(
            !err.contains("pipeline.toml"),
            "names the effective config: {err}"
        );
    }
}

#[test]
fn a_toml_integer_rate_is_a_rate() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg = tmp.path().join("p.toml");
    std::fs::write(&cfg, lidar("")).expect("config");
    let out = prop3d()
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--bus-prefix", &prefix("rate")])
        .env("PROP3D_RUN_DIR", tmp.path().join("run"))
        .output()
        .expect("run");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("frames: published 2, received 2"),
        "{stdout}"
    );
}
