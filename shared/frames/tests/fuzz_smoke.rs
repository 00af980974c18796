//! The stable smoke version of the cargo-fuzz targets (fuzz/, nightly): the same harness
//! (`fuzz/harness/frames.rs`, included by path) over every wire message's `validate()`, fed by proptest
//! for a few seconds per target instead of libFuzzer for millions of inputs. Inputs: random bytes,
//! the valid seed messages with random bytes overwritten (which reaches the element checks), and every
//! file the fuzzers keep under `fuzz/seeds/` and `fuzz/regressions/` (crash inputs, once fixed).
//! A panic is a bug: `validate()` panicked, or accepted what it promises to refuse.

#[path = "../../../fuzz/harness/frames.rs"]
mod harness;

use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz")
}

fn target(name: &str) -> fn(&[u8]) {
    harness::TARGETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, f)| *f)
        .unwrap_or_else(|| panic!("no target {name}"))
}

/// Files under `fuzz/<kind>/<target>/` for the frames targets.
fn kept(kind: &str) -> Vec<(String, PathBuf)> {
    let mut out = Vec::new();
    for (name, _) in harness::TARGETS {
        let Ok(dir) = std::fs::read_dir(fuzz_dir().join(kind).join(name)) else {
            continue;
        };
        for e in dir.flatten() {
            out.push((name.to_string(), e.path()));
        }
    }
    out
}

#[test]
fn the_seed_messages_are_valid_and_match_the_committed_seeds() {
    let seeds = harness::seeds();
    for (i, (name, bytes)) in seeds.iter().enumerate() {
        assert!(
            harness::validates(name, bytes),
            "seed {i} of {name} is refused"
        );
        target(name)(bytes);
        let file = fuzz_dir()
            .join("seeds")
            .join(name)
            .join(format!("valid-{i}"));
        let committed = std::fs::read(&file).unwrap_or_default();
        assert!(
            committed == *bytes,
            "{} differs from the harness's seed (run `cargo test -p prop3d-frames --test fuzz_smoke \
             -- --ignored write_seeds`)",
            file.display()
        );
    }
    // Every target has a seed.
    for (name, _) in harness::TARGETS {
        assert!(seeds.iter().any(|(n, _)| *n == name), "{name} has no seed");
    }
}

#[test]
fn kept_seeds_and_regressions_replay_without_a_panic() {
    let files: Vec<_> = kept("seeds")
        .into_iter()
        .chain(kept("regressions"))
        .collect();
    assert!(!files.is_empty());
    for (name, path) in files {
        let data = std::fs::read(&path).expect("read");
        target(&name)(&data);
    }
}

/// Writes the harness's seeds to `fuzz/seeds/<target>/valid-N` (run by hand after a wire change).
#[test]
#[ignore = "writes fuzz/seeds; run by hand after a change of the wire types"]
fn write_seeds() {
    for (i, (name, bytes)) in harness::seeds().iter().enumerate() {
        let dir = fuzz_dir().join("seeds").join(name);
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::write(dir.join(format!("valid-{i}")), bytes).expect("write");
    }
}

/// A seed with up to 8 bytes overwritten and its length changed by up to +-64 bytes.
fn mutated(name: &'static str) -> impl Strategy<Value = Vec<u8>> {
    let seeds: Vec<Vec<u8>> = harness::seeds()
        .into_iter()
        .filter(|(n, _)| *n == name)
        .map(|(_, b)| b)
        .collect();
    (
        0..seeds.len(),
        prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..8),
        -64i32..64,
        any::<u8>(),
    )
        .prop_map(move |(s, edits, resize, fill)| {
            let mut b = seeds[s].clone();
            for (at, v) in edits {
                let i = at.index(b.len());
                b[i] = v;
            }
            let len = (b.len() as i32 + resize).max(0) as usize;
            b.resize(len, fill);
            b
        })
}

fn smoke(name: &'static str) {
    let f = target(name);
    let config = ProptestConfig {
        cases: 3000,
        failure_persistence: None,
        ..ProptestConfig::default()
    };
    proptest!(config, |(data in prop::collection::vec(any::<u8>(), 0..2048))| f(&data));
    proptest!(config, |(data in mutated(name))| f(&data));
}

#[test]
fn stereo() {
    smoke("frames_stereo");
}
#[test]
fn lidar() {
    smoke("frames_lidar");
}
#[test]
fn depth() {
    smoke("frames_depth");
}
#[test]
fn ground() {
    smoke("frames_ground");
}
#[test]
fn proposals() {
    smoke("frames_proposals");
}
#[test]
fn detections() {
    smoke("frames_detections");
}
#[test]
fn ledger() {
    smoke("frames_ledger");
}
#[test]
fn stats() {
    smoke("frames_stats");
}
#[test]
fn control() {
    smoke("frames_control");
}
