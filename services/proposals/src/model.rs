//! The learned parts of the proposal model (paper Sec. 3.3) and their files under `deploy/models/`:
//! box templates (`proposals-templates-v1.toml`), height priors and sigma_road
//! (`proposals-priors-v1.toml`), and the energy weights (`proposals-weights-v1.toml`).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::Error;
use crate::grid::HeightPrior;

/// KITTI class names in wire order (`Proposal::class`).
pub const CLASS_NAMES: [&str; 3] = ["Car", "Pedestrian", "Cyclist"];

/// The class index of a KITTI type name.
pub fn class_index(name: &str) -> Option<u32> {
    CLASS_NAMES
        .iter()
        .position(|n| *n == name)
        .map(|i| i as u32)
}

/// File names of the three artefacts (version 1).
pub const TEMPLATES_FILE: &str = "proposals-templates-v1.toml";
pub const PRIORS_FILE: &str = "proposals-priors-v1.toml";
/// Weights are learned per input mode (the potentials of a stereo and a LIDAR cloud differ):
/// `proposals-weights-stereo-v1.toml`, `proposals-weights-lidar-v1.toml` (hybrid uses the LIDAR
/// potentials, so the LIDAR weights).
pub const WEIGHTS_FILE_STEREO: &str = "proposals-weights-stereo-v1.toml";
pub const WEIGHTS_FILE_LIDAR: &str = "proposals-weights-lidar-v1.toml";

/// Which cloud the potentials come from (selects the weights file).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloudKind {
    Stereo,
    Lidar,
}

impl CloudKind {
    pub fn weights_file(self) -> &'static str {
        match self {
            CloudKind::Stereo => WEIGHTS_FILE_STEREO,
            CloudKind::Lidar => WEIGHTS_FILE_LIDAR,
        }
    }
}

/// One 3D box size template.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Template {
    /// The class the proposals from this template are labelled with (for the class-independent
    /// templates: the majority class of the template's cluster).
    pub class: u32,
    /// KITTI `h, w, l` (m).
    pub size: [f32; 3],
    /// Training boxes in the template's cluster.
    pub cluster_size: usize,
}

/// `proposals-templates-v1.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemplatesFile {
    pub version: u32,
    /// Per class (Car, Pedestrian, Cyclist): the class-dependent templates.
    pub car: Vec<Template>,
    pub pedestrian: Vec<Template>,
    pub cyclist: Vec<Template>,
    /// Templates clustered over all classes jointly ("Ours-G", Sec. 3.3.3).
    pub joint: Vec<Template>,
}

/// `proposals-priors-v1.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorsFile {
    pub version: u32,
    pub car: HeightPrior,
    pub pedestrian: HeightPrior,
    pub cyclist: HeightPrior,
    /// All classes pooled (class-independent variant).
    pub joint: HeightPrior,
    /// MLE standard deviation of the objects' distance from the road plane (m), Sec. 3.2.
    pub sigma_road_m: f32,
    /// MLE mean of that distance (m), for the record.
    pub mean_road_m: f32,
}

/// Energy weights `[w_pcd, w_fs, w_ht, w_ht_contr]`.
pub type Weights = [f32; 4];

/// `proposals-weights-v1.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightsFile {
    pub version: u32,
    pub car: Weights,
    pub pedestrian: Weights,
    pub cyclist: Weights,
    /// Class-independent weights ("Ours-G").
    pub joint: Weights,
}

/// Class-dependent (one energy per class, the paper's default) or class-independent ("Ours-G").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    #[default]
    ClassDependent,
    ClassIndependent,
}

/// A set of templates scored with one height prior and one weight vector and suppressed together:
/// a class (class-dependent) or everything (class-independent).
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    pub name: String,
    pub templates: Vec<Template>,
    pub prior: HeightPrior,
    pub weights: Weights,
}

/// Everything the stage needs.
#[derive(Debug, Clone, PartialEq)]
pub struct ProposalModel {
    pub groups: Vec<Group>,
    pub sigma_road_m: f32,
}

fn read_toml<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, Error> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    toml::from_str(&text).map_err(|e| Error::Parse {
        path: path.to_path_buf(),
        line: e
            .span()
            .map(|s| text[..s.start.min(text.len())].lines().count().max(1))
            .unwrap_or(0),
        message: e.message().to_string(),
    })
}

/// Writes `value` as TOML.
pub fn write_toml<T: Serialize>(path: &Path, value: &T) -> Result<(), Error> {
    let text = toml::to_string_pretty(value).map_err(|e| Error::Parse {
        path: path.to_path_buf(),
        line: 0,
        message: e.to_string(),
    })?;
    std::fs::write(path, text).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

impl TemplatesFile {
    pub fn load(path: &Path) -> Result<Self, Error> {
        let f: Self = read_toml(path)?;
        for (name, t) in [
            ("car", &f.car),
            ("pedestrian", &f.pedestrian),
            ("cyclist", &f.cyclist),
            ("joint", &f.joint),
        ] {
            if t.is_empty() {
                return Err(Error::BadModel {
                    path: path.to_path_buf(),
                    field: name,
                    reason: "no templates",
                });
            }
            if t.iter().any(|t| {
                t.class > 2
                    || t.size
                        .iter()
                        .any(|s| !(s.is_finite() && *s >= 0.2 && *s <= 20.0))
            }) {
                return Err(Error::BadModel {
                    path: path.to_path_buf(),
                    field: name,
                    reason: "template class must be 0..=2 and sizes 0.2..=20 m",
                });
            }
        }
        Ok(f)
    }

    /// Class-dependent templates of class `c`.
    pub fn class(&self, c: usize) -> &[Template] {
        match c {
            0 => &self.car,
            1 => &self.pedestrian,
            _ => &self.cyclist,
        }
    }
}

impl PriorsFile {
    pub fn load(path: &Path) -> Result<Self, Error> {
        let f: Self = read_toml(path)?;
        for (name, p) in [
            ("car", f.car),
            ("pedestrian", f.pedestrian),
            ("cyclist", f.cyclist),
            ("joint", f.joint),
        ] {
            if !(p.mean_m.is_finite() && p.sigma_m.is_finite() && p.sigma_m > 1e-3) {
                return Err(Error::BadModel {
                    path: path.to_path_buf(),
                    field: name,
                    reason: "height prior needs a finite mean and sigma > 1 mm",
                });
            }
        }
        if !(f.sigma_road_m.is_finite() && f.sigma_road_m >= 0.0 && f.sigma_road_m < 5.0) {
            return Err(Error::BadModel {
                path: path.to_path_buf(),
                field: "sigma_road_m",
                reason: "must be in [0, 5) m",
            });
        }
        Ok(f)
    }

    pub fn class(&self, c: usize) -> HeightPrior {
        match c {
            0 => self.car,
            1 => self.pedestrian,
            _ => self.cyclist,
        }
    }
}

impl WeightsFile {
    pub fn load(path: &Path) -> Result<Self, Error> {
        let f: Self = read_toml(path)?;
        for (name, w) in [
            ("car", f.car),
            ("pedestrian", f.pedestrian),
            ("cyclist", f.cyclist),
            ("joint", f.joint),
        ] {
            if w.iter().any(|v| !v.is_finite()) {
                return Err(Error::BadModel {
                    path: path.to_path_buf(),
                    field: name,
                    reason: "non-finite weight",
                });
            }
        }
        Ok(f)
    }

    /// The weights the model starts from before learning: every potential counts for the box with the
    /// sign the paper motivates (more points, less free space, more height prior, more contrast all
    /// lower the energy).
    pub fn initial() -> Self {
        let w = [-1.0, -1.0, -1.0, -0.1];
        Self {
            version: 1,
            car: w,
            pedestrian: w,
            cyclist: w,
            joint: w,
        }
    }

    pub fn class(&self, c: usize) -> Weights {
        match c {
            0 => self.car,
            1 => self.pedestrian,
            _ => self.cyclist,
        }
    }

    pub fn class_mut(&mut self, c: usize) -> &mut Weights {
        match c {
            0 => &mut self.car,
            1 => &mut self.pedestrian,
            _ => &mut self.cyclist,
        }
    }
}

/// Paths of the three files in a model directory.
pub fn model_paths(dir: &Path, cloud: CloudKind) -> (PathBuf, PathBuf, PathBuf) {
    (
        dir.join(TEMPLATES_FILE),
        dir.join(PRIORS_FILE),
        dir.join(cloud.weights_file()),
    )
}

impl ProposalModel {
    /// Assembles the groups of `variant` from the three files.
    pub fn from_files(
        templates: &TemplatesFile,
        priors: &PriorsFile,
        weights: &WeightsFile,
        variant: Variant,
    ) -> Self {
        let groups = match variant {
            Variant::ClassDependent => (0..3)
                .map(|c| Group {
                    name: CLASS_NAMES[c].to_string(),
                    templates: templates.class(c).to_vec(),
                    prior: priors.class(c),
                    weights: weights.class(c),
                })
                .collect(),
            Variant::ClassIndependent => vec![Group {
                name: "All".to_string(),
                templates: templates.joint.clone(),
                prior: priors.joint,
                weights: weights.joint,
            }],
        };
        Self {
            groups,
            sigma_road_m: priors.sigma_road_m,
        }
    }

    /// Loads the model from `dir` (the three v1 files; the weights of `cloud`).
    pub fn load(dir: &Path, variant: Variant, cloud: CloudKind) -> Result<Self, Error> {
        let (t, p, w) = model_paths(dir, cloud);
        Ok(Self::from_files(
            &TemplatesFile::load(&t)?,
            &PriorsFile::load(&p)?,
            &WeightsFile::load(&w)?,
            variant,
        ))
    }
}

/// The folder of the proposal model files: the `deploy/models` holding [`TEMPLATES_FILE`], found by the
/// workspace's one model lookup ([`prop3d_config::models`]).
pub fn default_model_dir() -> PathBuf {
    prop3d_config::models::model_dir_with(TEMPLATES_FILE)
}
