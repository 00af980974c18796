//! Where the learned files are: the one lookup of `deploy/models/<file>` for every stage and command
//! (the proposal model, the road classifier, the ONNX scoring networks).
//!
//! It lives here, beside the pipeline files, because it answers the same question as they do: where is
//! this installation's data. (`prop3d-geometry` is maths only and depends on nothing but nalgebra.)

use std::path::{Path, PathBuf};

/// The models folder, relative to a repository or installation root.
pub const MODEL_DIR: &str = "deploy/models";

/// `deploy/models/<name>` (a file, or a folder with `name` empty): the first that exists in the working
/// directory or one of its ancestors (a deployment run from its root, the repository), else in the
/// source tree this binary was built from or one of its ancestors (tests and `cargo run` from any
/// folder). `None` when neither has it.
pub fn find_model(name: &str) -> Option<PathBuf> {
    let rel = Path::new(MODEL_DIR).join(name);
    let in_tree = |start: &Path| start.ancestors().map(|a| a.join(&rel)).find(|p| p.exists());
    std::env::current_dir()
        .ok()
        .and_then(|d| in_tree(&d))
        .or_else(|| in_tree(Path::new(env!("CARGO_MANIFEST_DIR"))))
}

/// [`find_model`], or the relative `deploy/models/<name>` when nothing has it, so that the error of the
/// caller that opens it names the path it expected.
pub fn model_path(name: &str) -> PathBuf {
    find_model(name).unwrap_or_else(|| Path::new(MODEL_DIR).join(name))
}

/// The folder holding `name` (see [`find_model`]), else the relative `deploy/models`.
pub fn model_dir_with(name: &str) -> PathBuf {
    find_model(name)
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from(MODEL_DIR))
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
        assert_eq!(
            model_path("no-such-model.onnx"),
            Path::new("deploy/models/no-such-model.onnx")
        );
    }
}
