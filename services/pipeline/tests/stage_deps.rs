//! The architecture rule (docs/ARCHITECTURE.md): no stage crate depends on another stage crate; only
//! `prop3d-pipeline` (the offline composition) and `prop3d-supervisor` (the CLI) may. A stage crate is
//! a package under `services/`; this test reads every `services/*/Cargo.toml` and fails on a
//! `[dependencies]`, `[dev-dependencies]` or `[build-dependencies]` entry (or a target-specific one) of a
//! stage crate that names another.

use std::path::{Path, PathBuf};

/// The crates allowed to depend on stage crates.
const COMPOSERS: &[&str] = &["prop3d-pipeline", "prop3d-supervisor"];

fn services() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn manifest(dir: &Path) -> toml::Table {
    let path = dir.join("Cargo.toml");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn package_name(m: &toml::Table) -> String {
    m.get("package")
        .and_then(|p| p.get("name"))
        .and_then(|n| n.as_str())
        .unwrap_or_default()
        .to_owned()
}

/// Every dependency table of a manifest: `[dependencies]`, `[dev-dependencies]`, `[build-dependencies]`
/// and their `[target.'cfg(..)'.*]` forms.
fn dependency_names(m: &toml::Table) -> Vec<(String, String)> {
    const KINDS: &[&str] = &["dependencies", "dev-dependencies", "build-dependencies"];
    let mut out = Vec::new();
    let mut add = |t: &toml::Table, kind: &str| {
        if let Some(deps) = t.get(kind).and_then(|d| d.as_table()) {
            for (key, v) in deps {
                // `x = { package = "prop3d-y", .. }` renames; the package is what counts.
                let name = v
                    .get("package")
                    .and_then(|p| p.as_str())
                    .unwrap_or(key)
                    .to_owned();
                out.push((kind.to_owned(), name));
            }
        }
    };
    for kind in KINDS {
        add(m, kind);
    }
    if let Some(targets) = m.get("target").and_then(|t| t.as_table()) {
        for t in targets.values().filter_map(|t| t.as_table()) {
            for kind in KINDS {
                add(t, kind);
            }
        }
    }
    out
}

#[test]
fn no_stage_crate_depends_on_another_stage_crate() {
    let mut crates = Vec::new();
    for e in std::fs::read_dir(services()).expect("services/") {
        let dir = e.expect("entry").path();
        if dir.join("Cargo.toml").is_file() {
            let m = manifest(&dir);
            crates.push((package_name(&m), m));
        }
    }
    let names: Vec<&str> = crates.iter().map(|(n, _)| n.as_str()).collect();
    for stage in [
        "prop3d-depth",
        "prop3d-ground",
        "prop3d-proposals",
        "prop3d-scoring",
    ] {
        assert!(names.contains(&stage), "{stage} not found under services/");
    }
    let mut broken = Vec::new();
    for (name, m) in &crates {
        if COMPOSERS.contains(&name.as_str()) {
            continue;
        }
        for (kind, dep) in dependency_names(m) {
            if dep != *name && names.contains(&dep.as_str()) {
                broken.push(format!("{name} [{kind}] -> {dep}"));
            }
        }
    }
    assert!(
        broken.is_empty(),
        "stage crates depend on stage crates (only {COMPOSERS:?} may; move the code that needs two \
         stages into prop3d-pipeline): {broken:?}"
    );
}

#[test]
fn the_rule_sees_a_violation() {
    let m: toml::Table = toml::from_str(
        "[package]\nname = \"prop3d-x\"\n[dev-dependencies]\nprop3d-depth.workspace = true\n\
         [target.'cfg(unix)'.dependencies]\ny = { package = \"prop3d-ground\", path = \"..\" }\n",
    )
    .expect("toml");
    let deps = dependency_names(&m);
    assert!(deps.contains(&("dev-dependencies".into(), "prop3d-depth".into())));
    assert!(deps.contains(&("dependencies".into(), "prop3d-ground".into())));
}
