//! The depth stage's configuration (TOML, `deploy/config/depth.toml`; every key has a default here).

use crate::cloud::CloudConfig;
use crate::sgm::SgmConfig;
use std::path::{Path, PathBuf};

/// Which clouds the stage produces (paper Sec. "Stereo vs LIDAR"): the pipeline's one input-mode type.
pub use prop3d_config::InputMode as Mode;

/// The whole depth configuration.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    /// Mode; absent: the `[pipeline]` mode (daemon) or what the inputs allow (`prop3d depth`).
    pub mode: Option<Mode>,
    pub sgm: SgmConfig,
    pub cloud: CloudConfig,
    /// The largest frame the daemon accepts: a frame of another size within these limits is adapted to
    /// (the buffers are reallocated once, when the size changes), a larger one is refused and counted.
    /// They bound the stage's memory whatever a publisher sends.
    pub width: u32,
    pub height: u32,
}

/// The size the depth stage allocates for at start when it fits the limits (KITTI's).
pub const INITIAL_SIZE: (u32, u32) = (1242, 375);

impl Default for DepthConfig {
    fn default() -> Self {
        Self {
            mode: None,
            sgm: SgmConfig::default(),
            cloud: CloudConfig::default(),
            width: 2048,
            height: 1024,
        }
    }
}

/// Why a configuration file was rejected.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config {path}: {source}")]
    Parse {
        path: PathBuf,
        source: Box<toml::de::Error>,
    },
    #[error("config {path}: {source}")]
    Invalid {
        path: PathBuf,
        source: crate::DepthError,
    },
}

impl DepthConfig {
    /// Parses TOML text; `path` names the file in errors. Unknown keys are errors naming the key.
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let cfg: DepthConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            source: Box::new(e),
        })?;
        cfg.sgm.validate().map_err(|source| ConfigError::Invalid {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(cfg)
    }

    /// Reads and parses a TOML file.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(path, &text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_partial_config_and_names_unknown_keys() {
        let p = Path::new("depth.toml");
        let cfg = DepthConfig::parse(p, "mode = \"hybrid\"\n[sgm]\np1 = 8\n").expect("valid");
        assert_eq!(cfg.mode, Some(Mode::Hybrid));
        assert_eq!(cfg.sgm.p1, 8);
        assert_eq!(cfg.sgm.p2, SgmConfig::default().p2);
        let err = DepthConfig::parse(p, "[sgm]\np3 = 1\n").expect_err("unknown key");
        assert!(err.to_string().contains("p3"), "{err}");
        let err = DepthConfig::parse(p, "[sgm]\np2 = 250\n").expect_err("bad value");
        assert!(err.to_string().contains("p2"), "{err}");
    }
}
