//! The bad-input corpus of issue 16 (`tests/data/bad/`, written by its `make.py`): every file gets its
//! named error from the reader that meets it, and the error names the file (and the line and field
//! where there is one). `cases.tsv` lists each file, its reader and what the error must say; every
//! file of the corpus has a case. The pipeline side (a replaying pipeline rejects and counts them and
//! keeps serving) is services/supervisor/tests/bad_inputs.rs.

use std::path::{Path, PathBuf};

fn corpus() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/bad")
}

fn read(reader: &str, file: &Path) -> Result<String, prop3d_kitti::KittiError> {
    Ok(match reader {
        "png" => format!(
            "{:?}",
            prop3d_kitti::read_png(file).map(|i| (i.width, i.height))?
        ),
        "disparity" => format!(
            "{:?}",
            prop3d_kitti::read_disparity_png(file).map(|i| i.width)?
        ),
        "velodyne" => format!("{} points", prop3d_kitti::read_velodyne(file)?.len()),
        "labels" => format!("{} objects", prop3d_kitti::read_labels(file)?.len()),
        "results" => format!("{} objects", prop3d_kitti::read_results(file)?.len()),
        "object_calib" => format!("{:?}", prop3d_kitti::read_object_calib(file)?.baseline()),
        "odometry_calib" => format!(
            "{:?}",
            prop3d_kitti::read_odometry_calib(file)?.color()?.baseline()
        ),
        r => match r.strip_prefix("pair:") {
            Some(right) => {
                let (l, _) = prop3d_kitti::read_stereo_pair(file, &corpus().join(right))?;
                format!("{}x{}", l.width, l.height)
            }
            None => panic!("cases.tsv: unknown reader {r}"),
        },
    })
}

#[test]
fn every_bad_file_gets_its_named_error() {
    let cases = std::fs::read_to_string(corpus().join("cases.tsv")).expect("cases.tsv");
    let mut covered = std::collections::BTreeSet::new();
    let mut failures = Vec::new();
    for line in cases
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
    {
        let cols: Vec<&str> = line.split('\t').collect();
        let [file, reader, expected @ ..] = cols.as_slice() else {
            panic!("cases.tsv: {line:?}");
        };
        covered.insert(file.to_string());
        let path = corpus().join(file);
        assert!(path.is_file(), "{file} is missing: run make.py");
        match read(reader, &path) {
            Ok(v) => failures.push(format!("{file} ({reader}): accepted as {v}")),
            Err(e) => {
                let text = e.to_string();
                for want in std::iter::once(&path.to_string_lossy().as_ref()).chain(expected) {
                    if !text.contains(want) {
                        failures.push(format!("{file} ({reader}): {text:?} does not say {want:?}"));
                    }
                }
            }
        }
    }
    // Every file of the corpus is a case (a new file without one is a test that cannot fail).
    for e in std::fs::read_dir(corpus()).expect("corpus").flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if !["make.py", "cases.tsv", "README.md"].contains(&name.as_str())
            && !covered.contains(&name)
            && !cases.contains(&format!("pair:{name}"))
        {
            failures.push(format!("{name} has no case in cases.tsv"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
