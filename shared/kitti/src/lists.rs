//! Small text files: `planes/*.txt` ground planes and `ImageSets/*.txt` frame lists.

use crate::error::{KittiError, Result, parse_f64, read_text};
use std::path::Path;

/// Reads a KITTI `planes/*.txt` file (`# Matrix`, `WIDTH 4`, `HEIGHT 1`, then `a b c d`): the plane
/// `a x + b y + c z + d = 0` in rectified camera coordinates, as written (normal about (0, -1, 0)).
pub fn read_plane(path: &Path) -> Result<[f64; 4]> {
    let text = read_text(path)?;
    parse_plane(path, &text)
}

/// Parses plane-file text (see [`read_plane`]).
pub fn parse_plane(path: &Path, text: &str) -> Result<[f64; 4]> {
    let mut found = None;
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') || l.starts_with("WIDTH") || l.starts_with("HEIGHT") {
            continue;
        }
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() != 4 || found.is_some() {
            return Err(KittiError::FieldCount {
                path: path.to_path_buf(),
                line: i + 1,
                what: "plane".into(),
                expected: "one line of 4".into(),
                found: f.len(),
            });
        }
        let mut v = [0.0; 4];
        for (k, (o, s)) in v.iter_mut().zip(&f).enumerate() {
            *o = parse_f64(path, i + 1, ["a", "b", "c", "d"][k], s)?;
        }
        found = Some(v);
    }
    found.ok_or_else(|| KittiError::Invalid {
        path: path.to_path_buf(),
        line: 0,
        field: "plane".into(),
        reason: "no coefficients in file".into(),
    })
}

/// Reads an ImageSets list (`train.txt`, `val.txt`, ...): one frame id per line, blank lines skipped.
pub fn read_id_list(path: &Path) -> Result<Vec<String>> {
    parse_id_list(path, &read_text(path)?)
}

/// Parses an ImageSets list (see [`read_id_list`]); `path` names it in errors.
pub fn parse_id_list(path: &Path, text: &str) -> Result<Vec<String>> {
    let mut ids = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            [] => {}
            [id] => ids.push((*id).to_string()),
            _ => {
                return Err(KittiError::FieldCount {
                    path: path.to_path_buf(),
                    line: i + 1,
                    what: "frame id".into(),
                    expected: "1".into(),
                    found: f.len(),
                });
            }
        }
    }
    Ok(ids)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_text() {
        let t = "# Matrix\nWIDTH 4\nHEIGHT 1\n-7.051729e-03 -9.997791e-01 -1.980151e-02 1.680367e+00 \n";
        let p = parse_plane(Path::new("p.txt"), t).expect("valid");
        assert_eq!(p[3], 1.680367);
        assert!(parse_plane(Path::new("p.txt"), "# Matrix\n1 2 3\n").is_err());
        assert!(parse_plane(Path::new("p.txt"), "# Matrix\n").is_err());
        let e = parse_plane(Path::new("p.txt"), "1 2 x 4\n").expect_err("bad");
        assert!(e.to_string().contains("field c"));
    }
}
