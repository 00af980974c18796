//! Calibration files: the object/road layout (`P0..P3`, `R0_rect`, `Tr_velo_to_cam`, ...), the odometry
//! and stereo-2012 layout (`P0..P3` only), and the raw/stereo-2015 `calib_cam_to_cam.txt` +
//! `calib_velo_to_cam.txt` pair.

use crate::error::{KittiError, Result, parse_f64, read_text};
use prop3d_geometry::Calibration;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A `KEY: v v v` calibration text file, values kept as text with their line numbers until asked for.
#[derive(Debug, Clone)]
pub struct CalibFile {
    path: PathBuf,
    entries: BTreeMap<String, (usize, String)>,
}

impl CalibFile {
    /// Reads and splits a calibration file. Blank lines are skipped; every other line must be `KEY: ...`.
    pub fn read(path: &Path) -> Result<Self> {
        let text = read_text(path)?;
        Self::parse(path, &text)
    }

    /// Splits calibration text (the path is used for error messages).
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let mut entries = BTreeMap::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let Some((key, rest)) = line.split_once(':') else {
                return Err(KittiError::Invalid {
                    path: path.to_path_buf(),
                    line: i + 1,
                    field: line.chars().take(20).collect(),
                    reason: "expected `KEY: values`".into(),
                });
            };
            entries.insert(key.trim().to_string(), (i + 1, rest.trim().to_string()));
        }
        Ok(Self {
            path: path.to_path_buf(),
            entries,
        })
    }

    /// Whether the key is present.
    pub fn has(&self, key: &str) -> bool {
        self.entries.contains_key(key)
    }

    /// The `N` numbers of a key, strictly: exactly `N` finite floats.
    pub fn get<const N: usize>(&self, key: &str) -> Result<[f64; N]> {
        let (line, text) = self
            .entries
            .get(key)
            .ok_or_else(|| KittiError::MissingKey {
                path: self.path.clone(),
                key: key.to_string(),
            })?;
        let fields: Vec<&str> = text.split_whitespace().collect();
        if fields.len() != N {
            return Err(KittiError::FieldCount {
                path: self.path.clone(),
                line: *line,
                what: key.to_string(),
                expected: N.to_string(),
                found: fields.len(),
            });
        }
        let mut out = [0.0; N];
        for (k, (o, f)) in out.iter_mut().zip(&fields).enumerate() {
            *o = parse_f64(&self.path, *line, &format!("{key}[{k}]"), f)?;
        }
        Ok(out)
    }

    /// The first of several alternative keys that is present (e.g. `R0_rect` or `R_rect`).
    pub fn get_any<const N: usize>(&self, keys: &[&str]) -> Result<[f64; N]> {
        match keys.iter().find(|k| self.has(k)) {
            Some(k) => self.get(k),
            None => Err(KittiError::MissingKey {
                path: self.path.clone(),
                key: keys.join(" or "),
            }),
        }
    }

    fn calibration(
        &self,
        p2: &[f64; 12],
        p3: &[f64; 12],
        r0: &[f64; 9],
        tr: &[f64; 12],
    ) -> Result<Calibration> {
        Calibration::from_arrays(p2, p3, r0, tr).map_err(|source| KittiError::Calibration {
            path: self.path.clone(),
            source,
        })
    }
}

/// Reads an object-layout calibration (`object/training/calib/*.txt`, also KITTI road `calib/`):
/// requires `P2`, `P3`, `R0_rect` (or `R_rect`) and `Tr_velo_to_cam` (or `Tr_velo_cam`).
pub fn read_object_calib(path: &Path) -> Result<Calibration> {
    let f = CalibFile::read(path)?;
    object_calib_from(&f)
}

/// Parses object-layout calibration text (see [`read_object_calib`]); `path` names it in errors.
pub fn parse_object_calib(path: &Path, text: &str) -> Result<Calibration> {
    object_calib_from(&CalibFile::parse(path, text)?)
}

fn object_calib_from(f: &CalibFile) -> Result<Calibration> {
    let p2 = f.get::<12>("P2")?;
    let p3 = f.get::<12>("P3")?;
    let r0 = f.get_any::<9>(&["R0_rect", "R_rect"])?;
    let tr = f.get_any::<12>(&["Tr_velo_to_cam", "Tr_velo_cam"])?;
    f.calibration(&p2, &p3, &r0, &tr)
}

/// An odometry `calib.txt` or stereo-2012 `calib/*.txt`: the four rectified projections `P0..P3`, and
/// `Tr` (Velodyne to camera 0) when the file has it.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryCalib {
    /// `P0, P1, P2, P3`, row-major 3x4 each (P0/P1 grey cameras, P2/P3 colour cameras).
    pub p: [[f64; 12]; 4],
    /// Velodyne -> rectified camera 0, row-major 3x4, if present.
    pub tr: Option<[f64; 12]>,
    path: PathBuf,
}

impl OdometryCalib {
    /// The colour pair (image_2 / image_3) as a [`Calibration`] (`R0_rect` = identity; `Tr` or identity).
    pub fn color(&self) -> Result<Calibration> {
        self.pair(2, 3)
    }

    /// The grey pair (image_0 / image_1) as a [`Calibration`]: its `p2`/`p3` fields hold `P0`/`P1`.
    /// Stereo-2012 ground-truth disparity is aligned with image_0, so use this one for it.
    pub fn gray(&self) -> Result<Calibration> {
        self.pair(0, 1)
    }

    fn pair(&self, l: usize, r: usize) -> Result<Calibration> {
        let id33 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let id34 = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        Calibration::from_arrays(&self.p[l], &self.p[r], &id33, &self.tr.unwrap_or(id34)).map_err(
            |source| KittiError::Calibration {
                path: self.path.clone(),
                source,
            },
        )
    }
}

/// Reads an odometry / stereo-2012 calibration (`P0..P3` required, `Tr` optional).
pub fn read_odometry_calib(path: &Path) -> Result<OdometryCalib> {
    odometry_calib_from(&CalibFile::read(path)?)
}

/// Parses odometry / stereo-2012 calibration text (see [`read_odometry_calib`]).
pub fn parse_odometry_calib(path: &Path, text: &str) -> Result<OdometryCalib> {
    odometry_calib_from(&CalibFile::parse(path, text)?)
}

fn odometry_calib_from(f: &CalibFile) -> Result<OdometryCalib> {
    let path = &f.path;
    let p = [
        f.get::<12>("P0")?,
        f.get::<12>("P1")?,
        f.get::<12>("P2")?,
        f.get::<12>("P3")?,
    ];
    let tr = if f.has("Tr") {
        Some(f.get::<12>("Tr")?)
    } else {
        None
    };
    Ok(OdometryCalib {
        p,
        tr,
        path: path.to_path_buf(),
    })
}

/// Reads the raw / stereo-2015 calibration pair: `calib_cam_to_cam.txt` (`P_rect_02`, `P_rect_03`,
/// `R_rect_00`) and optionally `calib_velo_to_cam.txt` (`R`, `T`; identity when `None`).
pub fn read_cam_to_cam_calib(cam_to_cam: &Path, velo_to_cam: Option<&Path>) -> Result<Calibration> {
    let f = CalibFile::read(cam_to_cam)?;
    let g = velo_to_cam.map(CalibFile::read).transpose()?;
    cam_to_cam_from(&f, g.as_ref())
}

/// Parses the raw / stereo-2015 calibration pair from text (see [`read_cam_to_cam_calib`]): each file
/// as its path (for errors) and its text.
pub fn parse_cam_to_cam_calib(
    cam_to_cam: (&Path, &str),
    velo_to_cam: Option<(&Path, &str)>,
) -> Result<Calibration> {
    let f = CalibFile::parse(cam_to_cam.0, cam_to_cam.1)?;
    let g = velo_to_cam
        .map(|(p, t)| CalibFile::parse(p, t))
        .transpose()?;
    cam_to_cam_from(&f, g.as_ref())
}

fn cam_to_cam_from(f: &CalibFile, velo_to_cam: Option<&CalibFile>) -> Result<Calibration> {
    let p2 = f.get::<12>("P_rect_02")?;
    let p3 = f.get::<12>("P_rect_03")?;
    let r0 = f.get::<9>("R_rect_00")?;
    let tr = match velo_to_cam {
        None => [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        Some(g) => {
            let r = g.get::<9>("R")?;
            let t = g.get::<3>("T")?;
            [
                r[0], r[1], r[2], t[0], r[3], r[4], r[5], t[1], r[6], r[7], r[8], t[2],
            ]
        }
    };
    f.calibration(&p2, &p3, &r0, &tr)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = "P0: 7 0 6 0 0 7 1 0 0 0 1 0\nP1: 7 0 6 0 0 7 1 0 0 0 1 0\n\
P2: 700 0 600 45 0 700 180 0 0 0 1 0\nP3: 700 0 600 -330 0 700 180 0 0 0 1 0\n\
R0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n";

    #[test]
    fn parses_and_derives() {
        let c = parse_object_calib(Path::new("x.txt"), GOOD).expect("valid");
        assert!((c.baseline() - 375.0 / 700.0).abs() < 1e-12);
    }

    #[test]
    fn missing_p2_is_named() {
        let text = GOOD.replace("P2:", "Q2:");
        let e = parse_object_calib(Path::new("c.txt"), &text).expect_err("no P2");
        assert!(
            matches!(&e, KittiError::MissingKey { key, .. } if key == "P2"),
            "{e}"
        );
        assert!(e.to_string().contains("c.txt") && e.to_string().contains("P2"));
    }

    #[test]
    fn bad_value_names_line_and_field() {
        let text = GOOD.replace("P3: 700 0 600 -330", "P3: 700 0 600 abc");
        let e = parse_object_calib(Path::new("c.txt"), &text).expect_err("bad");
        let s = e.to_string();
        assert!(
            s.contains("c.txt:4") && s.contains("P3[3]") && s.contains("abc"),
            "{s}"
        );
        let text = GOOD.replace("R0_rect: 1 0 0 0 1 0 0 0 1", "R0_rect: 1 0 0 0 1 0 0 0");
        let e = parse_object_calib(Path::new("c.txt"), &text).expect_err("short");
        assert!(
            matches!(
                e,
                KittiError::FieldCount {
                    line: 5,
                    found: 8,
                    ..
                }
            ),
            "{e}"
        );
    }
}
