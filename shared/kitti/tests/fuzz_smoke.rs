//! The stable smoke version of the cargo-fuzz targets for the KITTI readers (fuzz/, nightly): the same
//! harness (`fuzz/harness/kitti.rs`, included by path) fed by proptest for a few seconds per reader.
//! Inputs: random bytes, the seed files (real KITTI label/calibration text from deploy/sample, a
//! piece of a real scan, small PNGs) with random bytes overwritten, and every file the fuzzers keep
//! under `fuzz/seeds/` and `fuzz/regressions/`. A panic is a bug.

#[path = "../../../fuzz/harness/kitti.rs"]
mod harness;

use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn target(name: &str) -> fn(&[u8]) {
    harness::TARGETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, f)| *f)
        .unwrap_or_else(|| panic!("no target {name}"))
}

fn kept(kind: &str, name: &str) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(repo().join("fuzz").join(kind).join(name))
        .map(|d| d.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    out.sort();
    out
}

fn png(w: u32, h: u32, color: image::ExtendedColorType, bytes_per_px: u32) -> Vec<u8> {
    let data: Vec<u8> = (0..w * h * bytes_per_px).map(|i| (i * 37) as u8).collect();
    let mut out = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut out),
        &data,
        w,
        h,
        color,
    )
    .expect("encode");
    out
}

/// The seeds: real files from the shipped sample (text whole, the scan's first 64 points) and small
/// PNGs of every kind a reader meets (grey, RGB, 16-bit grey, RGBA).
fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let sample = repo().join("deploy/sample/kitti");
    let read = |p: &str| std::fs::read(sample.join(p)).expect("sample file");
    let mut scan = read("object/training/velodyne/000107.bin");
    scan.truncate(64 * 16);
    vec![
        (
            "kitti_labels",
            "label-000107.txt".into(),
            read("object/training/label_2_partial/000107.txt"),
        ),
        (
            "kitti_calib",
            "object-000107.txt".into(),
            read("object/training/calib/000107.txt"),
        ),
        (
            "kitti_calib",
            "odometry-00.txt".into(),
            read("odometry/sequences/00/calib.txt"),
        ),
        ("kitti_velodyne", "scan-000107-64.bin".into(), scan),
        (
            "kitti_png",
            "gray-8x4.png".into(),
            png(8, 4, image::ExtendedColorType::L8, 1),
        ),
        (
            "kitti_png",
            "rgb-8x4.png".into(),
            png(8, 4, image::ExtendedColorType::Rgb8, 3),
        ),
        (
            "kitti_png",
            "l16-8x4.png".into(),
            png(8, 4, image::ExtendedColorType::L16, 2),
        ),
        (
            "kitti_png",
            "rgba-4x4.png".into(),
            png(4, 4, image::ExtendedColorType::Rgba8, 4),
        ),
    ]
}

#[test]
fn the_committed_seeds_are_the_real_files_and_replay_without_a_panic() {
    for (name, file, bytes) in seeds() {
        let path = repo().join("fuzz/seeds").join(name).join(&file);
        let committed = std::fs::read(&path).unwrap_or_default();
        assert!(
            committed == bytes,
            "{} differs (run `cargo test -p prop3d-kitti --test fuzz_smoke -- --ignored write_seeds`)",
            path.display()
        );
    }
    for (name, _) in harness::TARGETS {
        let files: Vec<_> = kept("seeds", name)
            .into_iter()
            .chain(kept("regressions", name))
            .collect();
        assert!(!files.is_empty(), "{name} has no seed");
        for f in files {
            target(name)(&std::fs::read(&f).expect("read"));
        }
    }
}

/// The real seeds are accepted by their readers (so mutating them reaches past the first line).
#[test]
fn the_seeds_parse() {
    let p = Path::new("seed");
    for (name, _, bytes) in seeds() {
        match name {
            "kitti_labels" => {
                let t = std::str::from_utf8(&bytes).expect("utf-8");
                assert!(!prop3d_kitti::parse_labels(p, t).expect("labels").is_empty());
            }
            "kitti_velodyne" => {
                let mut v = Vec::new();
                assert_eq!(
                    prop3d_kitti::parse_velodyne_into(p, &bytes, &mut v).expect("scan"),
                    64
                );
            }
            "kitti_png" => {
                let ok = prop3d_kitti::parse_png(p, &bytes).is_ok()
                    || prop3d_kitti::parse_disparity_png(p, &bytes).is_ok();
                let rgba = prop3d_kitti::png_info_bytes(p, &bytes).is_err();
                assert!(ok || rgba);
            }
            _ => {}
        }
    }
    let odo = std::str::from_utf8(&seeds()[2].2)
        .expect("utf-8")
        .to_string();
    prop3d_kitti::parse_odometry_calib(p, &odo)
        .expect("odometry")
        .color()
        .expect("colour");
    let obj = std::str::from_utf8(&seeds()[1].2)
        .expect("utf-8")
        .to_string();
    prop3d_kitti::parse_object_calib(p, &obj).expect("object calib");
}

#[test]
#[ignore = "writes fuzz/seeds; run by hand when the sample or the readers change"]
fn write_seeds() {
    for (name, file, bytes) in seeds() {
        let dir = repo().join("fuzz/seeds").join(name);
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::write(dir.join(file), bytes).expect("write");
    }
}

/// A seed with up to 8 bytes overwritten and up to 64 bytes cut off or appended.
fn mutated(name: &'static str) -> impl Strategy<Value = Vec<u8>> {
    let seeds: Vec<Vec<u8>> = seeds()
        .into_iter()
        .filter(|(n, ..)| *n == name)
        .map(|(.., b)| b)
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

/// Text made of the tokens these files are made of, so that random lines get past the tokenizer.
fn texty() -> impl Strategy<Value = Vec<u8>> {
    let token = prop::sample::select(vec![
        "P0:",
        "P2:",
        "P3:",
        "R0_rect:",
        "Tr_velo_to_cam:",
        "Tr:",
        "R:",
        "T:",
        "P_rect_02:",
        "P_rect_03:",
        "R_rect_00:",
        "Car",
        "Pedestrian",
        "DontCare",
        "0",
        "1",
        "-1",
        "0.5",
        "721.5",
        "1e308",
        "-1e308",
        "nan",
        "inf",
        "x",
        "#",
        "WIDTH",
        "000107",
        " ",
        " ",
        " ",
        "\n",
        "\n",
        ":",
    ]);
    prop::collection::vec(token, 0..120).prop_map(|t| t.concat().into_bytes())
}

fn smoke(name: &'static str, cases: u32) {
    let f = target(name);
    let config = ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    };
    proptest!(config, |(data in prop::collection::vec(any::<u8>(), 0..1024))| f(&data));
    proptest!(config, |(data in mutated(name))| f(&data));
    proptest!(config, |(data in texty())| f(&data));
}

#[test]
fn labels() {
    smoke("kitti_labels", 2000);
}
#[test]
fn calib() {
    smoke("kitti_calib", 2000);
}
#[test]
fn velodyne() {
    smoke("kitti_velodyne", 2000);
}
#[test]
fn png_header_path() {
    smoke("kitti_png", 1000);
}
