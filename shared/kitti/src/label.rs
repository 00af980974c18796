//! `label_2` files (ground truth, 15 fields) and result files (16 fields: the same plus a score), and the
//! one-file-for-all-frames `labels_carpedcyc_all_training.txt` (frame id + 15 fields).

use crate::error::{KittiError, Result, io_err, parse_f64, read_text};
use prop3d_geometry::{Box2d, Box3d};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// A KITTI object type (label column 1), parsed case-insensitively as the devkit does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ObjectType {
    /// `Car`.
    Car,
    /// `Van` (neighbour class of Car in the evaluation).
    Van,
    /// `Truck`.
    Truck,
    /// `Pedestrian`.
    Pedestrian,
    /// `Person_sitting` (neighbour class of Pedestrian).
    PersonSitting,
    /// `Cyclist`.
    Cyclist,
    /// `Tram`.
    Tram,
    /// `Misc`.
    Misc,
    /// `DontCare`: an unlabelled region; detections inside it are ignored.
    DontCare,
}

impl ObjectType {
    /// All types, in KITTI order.
    pub const ALL: [ObjectType; 9] = [
        Self::Car,
        Self::Van,
        Self::Truck,
        Self::Pedestrian,
        Self::PersonSitting,
        Self::Cyclist,
        Self::Tram,
        Self::Misc,
        Self::DontCare,
    ];

    /// The KITTI spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Car => "Car",
            Self::Van => "Van",
            Self::Truck => "Truck",
            Self::Pedestrian => "Pedestrian",
            Self::PersonSitting => "Person_sitting",
            Self::Cyclist => "Cyclist",
            Self::Tram => "Tram",
            Self::Misc => "Misc",
            Self::DontCare => "DontCare",
        }
    }

    /// Parses a KITTI type name, case-insensitively. `None` for an unknown name.
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL
            .iter()
            .copied()
            .find(|t| t.name().eq_ignore_ascii_case(s))
    }

    /// The wire class index (0 Car, 1 Pedestrian, 2 Cyclist), `None` for other types.
    pub fn class_index(self) -> Option<u32> {
        match self {
            Self::Car => Some(0),
            Self::Pedestrian => Some(1),
            Self::Cyclist => Some(2),
            _ => None,
        }
    }

    /// The type of a wire class index (0 Car, 1 Pedestrian, 2 Cyclist).
    pub fn from_class_index(i: u32) -> Option<Self> {
        match i {
            0 => Some(Self::Car),
            1 => Some(Self::Pedestrian),
            2 => Some(Self::Cyclist),
            _ => None,
        }
    }
}

/// One object of a label or result file.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// Type (column 1).
    pub kind: ObjectType,
    /// Truncation in [0, 1] (column 2; -1 in result files).
    pub truncated: f64,
    /// Occlusion 0 (visible), 1 (partly), 2 (largely), 3 (unknown) (column 3; -1 in result files).
    pub occluded: i32,
    /// Observation angle (column 4).
    pub alpha: f64,
    /// 2D box in image_2 (columns 5-8).
    pub bbox: Box2d,
    /// 3D box: dimensions h w l (columns 9-11), location (12-14), rotation_y (15).
    pub box3d: Box3d,
    /// Detection score (column 16), only in result files.
    pub score: Option<f64>,
}

impl Object {
    /// Parses one label line: 15 fields, or 16 with a score. `line` is 1-based, for errors.
    pub fn parse(path: &Path, line: usize, text: &str) -> Result<Self> {
        let f: Vec<&str> = text.split_whitespace().collect();
        Self::parse_fields(path, line, &f)
    }

    fn parse_fields(path: &Path, line: usize, f: &[&str]) -> Result<Self> {
        const NAMES: [&str; 16] = [
            "type",
            "truncated",
            "occluded",
            "alpha",
            "bbox_left",
            "bbox_top",
            "bbox_right",
            "bbox_bottom",
            "height",
            "width",
            "length",
            "x",
            "y",
            "z",
            "rotation_y",
            "score",
        ];
        if f.len() != 15 && f.len() != 16 {
            return Err(KittiError::FieldCount {
                path: path.to_path_buf(),
                line,
                what: "label".into(),
                expected: "15 (or 16 with score)".into(),
                found: f.len(),
            });
        }
        let kind = ObjectType::parse(f[0]).ok_or_else(|| KittiError::Invalid {
            path: path.to_path_buf(),
            line,
            field: "type".into(),
            reason: format!("unknown object type {:?}", f[0]),
        })?;
        let mut v = [0.0f64; 16];
        for k in 1..f.len() {
            v[k] = parse_f64(path, line, NAMES[k], f[k])?;
        }
        if v[2].fract() != 0.0 {
            return Err(KittiError::Parse {
                path: path.to_path_buf(),
                line,
                field: "occluded".into(),
                value: f[2].into(),
                reason: "not an integer".into(),
            });
        }
        Ok(Self {
            kind,
            truncated: v[1],
            occluded: v[2] as i32,
            alpha: v[3],
            bbox: Box2d::new(v[4], v[5], v[6], v[7]),
            box3d: Box3d::new([v[11], v[12], v[13]], v[8], v[9], v[10], v[14]),
            score: (f.len() == 16).then_some(v[15]),
        })
    }

    /// Formats the object as a KITTI line (no newline): 15 fields, plus the score when present.
    pub fn to_line(&self) -> String {
        let mut s = String::with_capacity(128);
        let b = &self.box3d;
        // Writing to a String cannot fail.
        let _ = write!(
            s,
            "{} {:.2} {} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4}",
            self.kind.name(),
            self.truncated,
            self.occluded,
            self.alpha,
            self.bbox.x1,
            self.bbox.y1,
            self.bbox.x2,
            self.bbox.y2,
            b.h,
            b.w,
            b.l,
            b.location[0],
            b.location[1],
            b.location[2],
            b.rotation_y
        );
        if let Some(score) = self.score {
            let _ = write!(s, " {score:.6}");
        }
        s
    }
}

impl Object {
    /// A detection or proposal row from a 3D box: `alpha` derived from `rotation_y` and the location,
    /// truncation and occlusion -1 (unknown), as result files have them.
    pub fn detection(kind: ObjectType, box3d: Box3d, bbox: Box2d, score: f64) -> Self {
        Self {
            kind,
            truncated: -1.0,
            occluded: -1,
            alpha: box3d.alpha(),
            bbox,
            box3d,
            score: Some(score),
        }
    }
}

/// Parses the text of a label/result file; blank lines are skipped.
pub fn parse_labels(path: &Path, text: &str) -> Result<Vec<Object>> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| Object::parse(path, i + 1, l))
        .collect()
}

/// Reads a `label_2` or result file. A missing result file is an error here; the evaluator treats a
/// missing result file as "no detections" itself.
pub fn read_labels(path: &Path) -> Result<Vec<Object>> {
    parse_labels(path, &read_text(path)?)
}

/// Reads a result file: like [`read_labels`], but every line must have the 16th column (the score),
/// without which the devkit would not read the line.
pub fn read_results(path: &Path) -> Result<Vec<Object>> {
    parse_results(path, &read_text(path)?)
}

/// Parses the text of a result file (see [`read_results`]); `path` names it in errors.
pub fn parse_results(path: &Path, text: &str) -> Result<Vec<Object>> {
    let mut out = Vec::new();
    for (i, l) in text.lines().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() != 16 {
            return Err(KittiError::FieldCount {
                path: path.to_path_buf(),
                line: i + 1,
                what: "result (label + score)".into(),
                expected: "16".into(),
                found: f.len(),
            });
        }
        out.push(Object::parse_fields(path, i + 1, &f)?);
    }
    Ok(out)
}

/// Writes objects as a KITTI label/result file (one line each, score written when present).
pub fn write_labels(path: &Path, objects: &[Object]) -> Result<()> {
    let mut s = String::with_capacity(objects.len() * 128);
    for o in objects {
        s.push_str(&o.to_line());
        s.push('\n');
    }
    std::fs::write(path, s).map_err(io_err(path))
}

/// Reads `labels_carpedcyc_all_training.txt`: each line is a frame id followed by a 15-field label.
/// Returns the objects per frame id (frames without objects are absent).
pub fn read_labels_all(path: &Path) -> Result<BTreeMap<String, Vec<Object>>> {
    parse_labels_all(path, &read_text(path)?)
}

/// Parses the text of a `labels_carpedcyc_all_training.txt` (see [`read_labels_all`]).
pub fn parse_labels_all(path: &Path, text: &str) -> Result<BTreeMap<String, Vec<Object>>> {
    let mut out: BTreeMap<String, Vec<Object>> = BTreeMap::new();
    for (i, l) in text.lines().enumerate() {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.is_empty() {
            continue;
        }
        if f.len() != 16 && f.len() != 17 {
            return Err(KittiError::FieldCount {
                path: path.to_path_buf(),
                line: i + 1,
                what: "frame id + label".into(),
                expected: "16 (or 17 with score)".into(),
                found: f.len(),
            });
        }
        if !f[0].bytes().all(|b| b.is_ascii_digit()) {
            return Err(KittiError::Invalid {
                path: path.to_path_buf(),
                line: i + 1,
                field: "frame_id".into(),
                reason: format!("{:?} is not a frame id", f[0]),
            });
        }
        let o = Object::parse_fields(path, i + 1, &f[1..])?;
        out.entry(f[0].to_string()).or_default().push(o);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINE: &str =
        "Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01";

    #[test]
    fn parses_line() {
        let o = Object::parse(Path::new("l.txt"), 1, LINE).expect("valid");
        assert_eq!(o.kind, ObjectType::Pedestrian);
        assert_eq!(o.occluded, 0);
        assert_eq!(o.bbox.x2, 810.73);
        assert_eq!(o.box3d.h, 1.89);
        assert_eq!(o.box3d.l, 1.20);
        assert_eq!(o.box3d.location, [1.84, 1.47, 8.41]);
        assert!(o.score.is_none());
        let r = Object::parse(Path::new("r.txt"), 1, &format!("{LINE} 0.75")).expect("with score");
        assert_eq!(r.score, Some(0.75));
        let again = Object::parse(Path::new("r.txt"), 1, &r.to_line()).expect("round trip");
        assert_eq!(again.score, Some(0.75));
        assert!((again.box3d.location[2] - 8.41).abs() < 1e-9);
    }

    #[test]
    fn strict_errors() {
        let short: String = LINE
            .rsplit_once(' ')
            .map(|(a, _)| a.to_string())
            .unwrap_or_default();
        let e =
            parse_labels(Path::new("l.txt"), &format!("{LINE}\n{short}\n")).expect_err("14 fields");
        assert!(
            matches!(
                e,
                KittiError::FieldCount {
                    line: 2,
                    found: 14,
                    ..
                }
            ),
            "{e}"
        );
        let bad = LINE.replace("8.41", "8.4x1");
        let e = parse_labels(Path::new("l.txt"), &bad).expect_err("non-numeric");
        assert!(
            e.to_string().contains("l.txt:1") && e.to_string().contains("field z"),
            "{e}"
        );
        let e =
            parse_labels(Path::new("l.txt"), &LINE.replace("Pedestrian", "Dog")).expect_err("type");
        assert!(e.to_string().contains("Dog"));
        let e = parse_labels(Path::new("l.txt"), &LINE.replace(" 0 -0.20", " 0.5 -0.20"))
            .expect_err("occ");
        assert!(e.to_string().contains("occluded"));
    }

    #[test]
    fn results_need_a_score() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("r.txt");
        std::fs::write(&p, format!("{LINE} 0.5\n\n{LINE}\n")).expect("write");
        let e = read_results(&p).expect_err("15 fields");
        assert!(
            matches!(
                e,
                KittiError::FieldCount {
                    line: 3,
                    found: 15,
                    ..
                }
            ),
            "{e}"
        );
        let d = Object::detection(
            ObjectType::Car,
            Box3d::new([1.84, 1.47, 8.41], 1.5, 1.6, 3.9, 0.01),
            Box2d::new(1.0, 2.0, 3.0, 4.0),
            0.7,
        );
        write_labels(&p, std::slice::from_ref(&d)).expect("write");
        let back = read_results(&p).expect("read");
        assert!((back[0].alpha - d.alpha).abs() < 1e-4 && back[0].score == Some(0.7));
    }

    #[test]
    fn case_insensitive_type() {
        assert_eq!(ObjectType::parse("car"), Some(ObjectType::Car));
        assert_eq!(
            ObjectType::parse("person_sitting"),
            Some(ObjectType::PersonSitting)
        );
    }
}
