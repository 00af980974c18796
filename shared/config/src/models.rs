//! Where this installation's data is: the one lookup of the shipped files (the learned models under
//! `models/`, the pipeline files under `config/`, the KITTI sample under `sample/`) for every stage and
//! command.
//!
//! Two kinds of build find them in two places:
//! - **installed** (`deploy/install.sh`): the data is in `<dir of the executable>/../share/prop3d`
//!   (`/usr/local/bin/prop3d` -> `/usr/local/share/prop3d`; a staged `D/usr/bin/prop3d` ->
//!   `D/usr/share/prop3d`). When that folder exists, it is the only place looked at: an installed binary
//!   never reads a source tree, even one that happens to be on the machine or above the working directory.
//! - **in the source tree** (`cargo run`, `cargo test`, `target/release/prop3d`): the `deploy/` folder of
//!   the repository the executable sits in (found above the executable), else above the working directory,
//!   else the source tree this binary was compiled from (a `CARGO_TARGET_DIR` elsewhere).
//!
//! Relative paths in a pipeline file are resolved against the file's folder first, then against this data
//! folder (`prop3d run`'s effective config, [`resolve_data_path`]), so that an installed
//! `etc/prop3d/pipeline.toml` can say `model = "models/scoring-rgb-v1.onnx"`.
//!
//! It lives here, beside the pipeline files, because it answers the same question as they do.

use std::path::{Path, PathBuf};

/// The models folder, relative to a repository root (in the data folder it is `models/`).
pub const MODEL_DIR: &str = "deploy/models";

/// The installed data folder, relative to the folder of the executable.
pub const SHARE_DIR: &str = "../share/prop3d";

/// `<dir of the executable>/../share/prop3d` when it exists: this is an installed build.
pub fn installed_data_dir() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let dir = exe.parent()?.join(SHARE_DIR);
    dir.is_dir()
        .then(|| dir.canonicalize().unwrap_or(dir))
        .filter(|d| d.join("models").is_dir())
}

/// The data folder (holding `models/`, `config/`, `sample/`): the installed one, else the `deploy/`
/// folder of the source tree (above the executable, else above the working directory, else where this
/// crate was compiled). `None` when there is none.
pub fn data_dir() -> Option<PathBuf> {
    if let Some(d) = installed_data_dir() {
        return Some(d);
    }
    let in_tree = |start: &Path| {
        start
            .ancestors()
            .map(|a| a.join("deploy"))
            .find(|p| p.join("models").is_dir())
    };
    std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().and_then(in_tree))
        .or_else(|| std::env::current_dir().ok().and_then(|d| in_tree(&d)))
        .or_else(|| in_tree(Path::new(env!("CARGO_MANIFEST_DIR"))))
}

/// `<data folder>/<rel>` (e.g. `sample/kitti`), or the relative `deploy/<rel>` when there is no data
/// folder, so that the error of the caller that opens it names the path it expected.
pub fn data_path(rel: &str) -> PathBuf {
    match data_dir() {
        Some(d) => d.join(rel),
        None => Path::new("deploy").join(rel),
    }
}

/// A relative path of a pipeline file: `<config dir>/<p>` when that exists, else `<data folder>/<p>`
/// when that exists, else `<config dir>/<p>` (what the error names). Absolute paths are returned as
/// they are.
pub fn resolve_data_path(config_dir: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        return p.to_path_buf();
    }
    let near = config_dir.join(p);
    if near.exists() {
        return near;
    }
    match data_dir().map(|d| d.join(p)) {
        Some(shipped) if shipped.exists() => shipped,
        _ => near,
    }
}

/// `models/<name>` of the data folder (a file, or the folder itself with `name` empty) when it exists.
pub fn find_model(name: &str) -> Option<PathBuf> {
    data_dir()
        .map(|d| d.join("models").join(name))
        .filter(|p| p.exists())
}

/// [`find_model`], or the path where it was expected (`<data folder>/models/<name>`, or the relative
/// `deploy/models/<name>` without a data folder), so that the error of the caller that opens it names it.
pub fn model_path(name: &str) -> PathBuf {
    find_model(name).unwrap_or_else(|| match data_dir() {
        Some(d) => d.join("models").join(name),
        None => Path::new(MODEL_DIR).join(name),
    })
}

/// The folder holding `name` (see [`find_model`]), else the models folder where it was expected.
pub fn model_dir_with(name: &str) -> PathBuf {
    find_model(name)
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| match data_dir() {
            Some(d) => d.join("models"),
            None => PathBuf::from(MODEL_DIR),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_shipped_models_and_names_a_missing_one() {
        let m = find_model("ground-mlp-v1.json").expect("the shipped road model");
        assert!(m.is_file() && m.ends_with("deploy/models/ground-mlp-v1.json"));
        let d = model_dir_with("proposals-templates-v1.toml");
        assert!(d.join("proposals-weights-lidar-v1.toml").is_file());
        assert_eq!(find_model("no-such-model.onnx"), None);
        assert!(
            model_path("no-such-model.onnx").ends_with("deploy/models/no-such-model.onnx"),
            "{}",
            model_path("no-such-model.onnx").display()
        );
        // A test binary is not an installed one: the source tree's deploy/ is the data folder, found
        // above the executable (target/.../deps/).
        assert_eq!(installed_data_dir(), None);
        let data = data_dir().expect("the source tree's deploy/");
        assert!(data.join("config/default.toml").is_file(), "{}", data.display());
        assert!(data_path("sample/kitti/odometry").is_dir());
    }

    #[test]
    fn relative_paths_resolve_against_the_config_file_then_the_data_folder() {
        let dir = std::env::temp_dir().join(format!("prop3d-models-test-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("models")).expect("dir");
        std::fs::write(dir.join("models/ground-mlp-v1.json"), "{}").expect("file");
        // Next to the config file wins.
        assert_eq!(
            resolve_data_path(&dir, Path::new("models/ground-mlp-v1.json")),
            dir.join("models/ground-mlp-v1.json")
        );
        // Not there: the shipped one.
        let shipped = resolve_data_path(&dir, Path::new("models/scoring-rgb-v1.onnx"));
        assert!(
            shipped.is_file() && shipped.ends_with("deploy/models/scoring-rgb-v1.onnx"),
            "{}",
            shipped.display()
        );
        // Neither: the config file's folder, which the error names.
        assert_eq!(
            resolve_data_path(&dir, Path::new("models/none.onnx")),
            dir.join("models/none.onnx")
        );
        assert_eq!(
            resolve_data_path(&dir, Path::new("/abs/x")),
            Path::new("/abs/x")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
