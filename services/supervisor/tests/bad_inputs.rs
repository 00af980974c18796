//! The bad-input corpus of issue 16 (shared/kitti/tests/data/bad/, written by its make.py) through a
//! replaying pipeline: real `prop3d run` processes over iceoryx2, a KITTI dataset whose frames
//! alternate between the shipped sample's real frame and the corpus's bad files. Every bad frame is
//! refused with its file and reason in the log and counted as rejected in the sink's ledger, and the
//! good frames after each one are still delivered (lockstep, so nothing is skipped and the counts are
//! exact). The stereo run meets the image and calibration cases at the source; the LIDAR run (source,
//! depth, sink) meets the scans: every one is refused at the source, naming the file, the non-finite
//! ones too (they would otherwise be malformed `LidarScan` messages).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{last_counts, prefix};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .expect("repo")
}

fn bad(name: &str) -> PathBuf {
    repo().join("shared/kitti/tests/data/bad").join(name)
}

fn sample(sub: &str) -> PathBuf {
    repo().join("deploy/sample/kitti/object/training").join(sub)
}

/// One frame of the dataset: its files, each the sample's own unless named.
struct Frame {
    left: PathBuf,
    right: PathBuf,
    calib: PathBuf,
    velodyne: PathBuf,
}

fn good() -> Frame {
    Frame {
        left: sample("image_2/000107.png"),
        right: sample("image_3/000107.png"),
        calib: sample("calib/000107.txt"),
        velodyne: sample("velodyne/000107.bin"),
    }
}

/// Writes `frames` as an object-layout dataset `root/training/...` with ids 000000, 000001, ...
fn dataset(root: &Path, frames: &[Frame]) {
    let split = root.join("training");
    for d in ["image_2", "image_3", "calib", "velodyne"] {
        std::fs::create_dir_all(split.join(d)).expect("dir");
    }
    for (i, f) in frames.iter().enumerate() {
        let id = format!("{i:06}");
        for (from, dir, ext) in [
            (&f.left, "image_2", "png"),
            (&f.right, "image_3", "png"),
            (&f.calib, "calib", "txt"),
            (&f.velodyne, "velodyne", "bin"),
        ] {
            std::fs::copy(from, split.join(dir).join(format!("{id}.{ext}"))).expect("copy");
        }
    }
}

/// Runs the pipeline to its end; returns the log (stdout and stderr) and the sink's last counts.
fn run(tmp: &Path, tag: &str, mode: &str, stages: &str, n: usize) -> (String, common::Counts) {
    let cfg = tmp.join(format!("{tag}.toml"));
    std::fs::write(
        &cfg,
        format!(
            "[pipeline]\nmode = \"{mode}\"\nstages = {stages}\n\
             [source]\ndataset = \"{}\"\nlayout = \"object\"\nmax_frames = {n}\n\
             [sink]\nper_frame = false\n",
            tmp.join(tag).display()
        ),
    )
    .expect("config");
    let p = prefix(tag);
    let out = Command::new(env!("CARGO_BIN_EXE_prop3d"))
        .args(["run", "--config"])
        .arg(&cfg)
        .args(["--bus-prefix", &p, "--lockstep", "--rate", "max"])
        .env("PROP3D_RUN_DIR", tmp.join("run"))
        .env("RUST_LOG", "info")
        .output()
        .expect("prop3d run");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let log = format!("{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "prop3d run failed:\n{log}");
    let lines: Vec<String> = stdout.lines().map(str::to_string).collect();
    (log, last_counts(&lines))
}

/// Every `(frame id, file, reason)` is in a warning of the log.
fn refused(log: &str, cases: &[(usize, &str, &str)]) {
    let missing: Vec<String> = cases
        .iter()
        .filter(|(i, file, reason)| {
            !log.lines()
                .any(|l| l.contains(&format!("{i:06}")) && l.contains(file) && l.contains(reason))
        })
        .map(|(i, file, reason)| format!("frame {i:06}: {file}: {reason}"))
        .collect();
    assert!(
        missing.is_empty(),
        "not refused as expected:\n{}\n\nlog:\n{log}",
        missing.join("\n")
    );
}

#[test]
fn a_replaying_pipeline_rejects_and_counts_every_bad_file_and_keeps_serving() {
    let tmp = tempfile::tempdir().expect("tmp");

    // --- stereo: images and calibrations, refused at the source
    let frames = vec![
        good(),
        Frame {
            left: bad("huge-20000x20000.png"),
            right: bad("huge-20000x20000.png"),
            ..good()
        },
        good(),
        Frame {
            left: bad("gray-64x32.png"),
            right: bad("rgb-64x32.png"),
            ..good()
        },
        Frame {
            left: bad("rgb-64x32.png"),
            right: bad("rgb-32x32.png"),
            ..good()
        },
        Frame {
            left: bad("short-idat.png"),
            right: bad("rgb-64x32.png"),
            ..good()
        },
        good(),
        Frame {
            right: bad("not-a-png.png"),
            ..good()
        },
        Frame {
            left: bad("rgba-64x32.png"),
            right: bad("rgba-64x32.png"),
            ..good()
        },
        Frame {
            calib: bad("calib-missing-p2.txt"),
            ..good()
        },
        Frame {
            calib: bad("calib-zero-focal.txt"),
            ..good()
        },
        Frame {
            calib: bad("calib-not-a-number.txt"),
            ..good()
        },
        good(),
    ];
    let n = frames.len();
    dataset(&tmp.path().join("stereo"), &frames);
    let (log, c) = run(tmp.path(), "stereo", "stereo", "[\"source\", \"sink\"]", n);
    refused(
        &log,
        &[
            (
                1,
                "image_2/000001.png",
                "20000x20000 image, over [source] max_width x max_height",
            ),
            (3, "image_3/000003.png", "stereo pair size mismatch"),
            (4, "image_3/000004.png", "(32, 32, 3)"),
            (5, "image_2/000005.png", "skipped"),
            (7, "image_3/000007.png", "skipped"),
            (8, "image_2/000008.png", "Rgba8"),
            (9, "calib/000009.txt", "missing key P2"),
            (10, "calib/000010.txt", "focal length must be positive"),
            (11, "calib/000011.txt", "field P3[3]: cannot parse"),
        ],
    );
    assert_eq!(
        (
            c.published,
            c.received,
            c.rejected,
            c.skipped,
            c.lost,
            c.in_flight
        ),
        (n as u64, 4, 9, 0, 0, 0),
        "{c:?}\n{log}"
    );

    // --- LIDAR: scans, refused at the source with their file
    let frames = vec![
        good(),
        Frame {
            velodyne: bad("all-nan.bin"),
            ..good()
        },
        good(),
        Frame {
            velodyne: bad("empty.bin"),
            ..good()
        },
        Frame {
            velodyne: bad("length-20.bin"),
            ..good()
        },
        Frame {
            velodyne: bad("all-inf.bin"),
            ..good()
        },
        Frame {
            calib: bad("calib-singular-tr.txt"),
            ..good()
        },
        good(),
    ];
    let n = frames.len();
    dataset(&tmp.path().join("lidar"), &frames);
    let (log, c) = run(
        tmp.path(),
        "lidar",
        "lidar",
        "[\"source\", \"depth\", \"sink\"]",
        n,
    );
    refused(
        &log,
        &[
            (3, "velodyne/000003.bin", "an empty velodyne scan"),
            (4, "velodyne/000004.bin", "not a multiple of 16 bytes"),
            (
                1,
                "velodyne/000001.bin",
                "point 0 is not finite (NaN or infinite)",
            ),
            (
                5,
                "velodyne/000005.bin",
                "point 0 is not finite (NaN or infinite)",
            ),
            (6, "calib/000006.txt", "Tr_velo_to_cam is degenerate"),
        ],
    );
    assert_eq!(
        (
            c.published,
            c.received,
            c.rejected,
            c.skipped,
            c.lost,
            c.in_flight
        ),
        (n as u64, 3, 5, 0, 0, 0),
        "{c:?}\n{log}"
    );
}
