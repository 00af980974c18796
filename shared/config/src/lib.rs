//! prop3d-config: pipeline TOML files and the arguments every stage process takes.
//!
//! A pipeline file (`deploy/config/*.toml`) has one table per section: `[pipeline]` for the supervisor
//! and one per stage (`[source]`, `[depth]`, ...). Each stage reads only its own table, deserialised with
//! `#[serde(deny_unknown_fields)]`, so an unknown key is an error that names the file, the section and
//! the key. A section that is absent takes the stage's defaults. An unknown section is an error too.
//!
//! Depends on: serde, toml, thiserror, clap.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

pub mod models;
pub use models::{find_model, model_path};

/// The sections a pipeline file may contain.
pub const SECTIONS: &[&str] = &[
    "pipeline",
    "stages",
    "source",
    "depth",
    "ground",
    "proposals",
    "scoring",
    "sink",
];

/// A config error; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Toml {
        path: PathBuf,
        source: Box<toml::de::Error>,
    },
    #[error("{path}: unknown section [{section}] (known: {known})")]
    UnknownSection {
        path: PathBuf,
        section: String,
        known: String,
    },
    #[error("{path}: section [{section}] is not a table")]
    NotATable { path: PathBuf, section: String },
    #[error("{path}: [{section}]: {message}")]
    Section {
        path: PathBuf,
        section: String,
        message: String,
    },
    #[error("{path}: [{section}] {key}: {message}")]
    BadValue {
        path: PathBuf,
        section: String,
        key: String,
        message: String,
    },
}

/// A parsed pipeline file.
#[derive(Debug, Clone)]
pub struct ConfigFile {
    path: PathBuf,
    table: toml::Table,
}

impl ConfigFile {
    /// Reads and checks the section names.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(path, &text)
    }

    /// Parses text that came from `path` (used in errors).
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let table: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Toml {
            path: path.to_path_buf(),
            source: Box::new(e),
        })?;
        for (k, v) in &table {
            if !SECTIONS.contains(&k.as_str()) {
                return Err(ConfigError::UnknownSection {
                    path: path.to_path_buf(),
                    section: k.clone(),
                    known: SECTIONS.join(", "),
                });
            }
            if !v.is_table() {
                return Err(ConfigError::NotATable {
                    path: path.to_path_buf(),
                    section: k.clone(),
                });
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            table,
        })
    }

    /// An empty file (all defaults).
    pub fn empty() -> Self {
        Self {
            path: PathBuf::from("<defaults>"),
            table: toml::Table::new(),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the file has `[section]`.
    pub fn has(&self, section: &str) -> bool {
        self.table.contains_key(section)
    }

    /// Deserialises `[section]`, or `T::default()` when it is absent. Unknown keys are errors naming the
    /// key (the type must use `#[serde(deny_unknown_fields)]`).
    pub fn section<T: DeserializeOwned + Default>(&self, section: &str) -> Result<T, ConfigError> {
        match self.table.get(section) {
            None => Ok(T::default()),
            Some(v) => v
                .clone()
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Section {
                    path: self.path.clone(),
                    section: section.to_string(),
                    message: e.message().to_string(),
                }),
        }
    }

    /// A value error for `[section] key`.
    pub fn bad_value(&self, section: &str, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError::BadValue {
            path: self.path.clone(),
            section: section.to_string(),
            key: key.to_string(),
            message: message.into(),
        }
    }
}

/// Where a pipeline with this bus prefix keeps its effective config, status and the state that outlives
/// a process (the source's position, the sink's ledger): `$PROP3D_RUN_DIR`, else `/tmp/prop3d`, then the
/// prefix or `default`.
pub fn run_dir(prefix: &str) -> PathBuf {
    let root = std::env::var_os("PROP3D_RUN_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/tmp/prop3d"));
    let name: String = prefix
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    root.join(if name.is_empty() {
        "default".into()
    } else {
        name
    })
}

/// `[stages.<name>]`: how the supervisor runs one stage's process (the same keys for every stage).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageRun {
    /// Worker threads of the process's rayon pool (set as `RAYON_NUM_THREADS`); absent: one per core.
    pub threads: Option<usize>,
    /// The CPU cores the process may run on (`sched_setaffinity` before it starts); absent: all.
    pub cpus: Option<Vec<usize>>,
}

/// `[stages]`: a [`StageRun`] per stage name.
pub type StagesSection = std::collections::BTreeMap<String, StageRun>;

/// Largest CPU index `cpus` may name (the kernel's `CPU_SETSIZE`).
pub const MAX_CPU: usize = 1023;

impl StageRun {
    /// Checks the values; `stage` names the table in errors.
    pub fn check(&self, file: &ConfigFile, stage: &str) -> Result<(), ConfigError> {
        let section = format!("stages.{stage}");
        if self.threads == Some(0) {
            return Err(file.bad_value(&section, "threads", "expected at least 1"));
        }
        if let Some(cpus) = &self.cpus {
            if cpus.is_empty() {
                return Err(file.bad_value(&section, "cpus", "expected at least one core"));
            }
            if let Some(c) = cpus.iter().find(|c| **c > MAX_CPU) {
                return Err(file.bad_value(
                    &section,
                    "cpus",
                    format!("core {c} is over {MAX_CPU}"),
                ));
            }
        }
        Ok(())
    }
}

/// Files in the run directory that carry a run's state across restarts of its processes. A new run
/// (`prop3d run`) removes them first.
pub const RUN_STATE_FILES: &[&str] = &["source.state", "ledger.state"];

/// Arguments every stage process takes.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct StageArgs {
    /// Pipeline config file; without it the stage uses its defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Prefix for every iceoryx2 service name (isolates pipelines; overrides PROP3D_BUS_PREFIX).
    #[arg(long)]
    pub bus_prefix: Option<String>,
    /// Instance name shown by `prop3d status` (defaults to the stage name).
    #[arg(long)]
    pub instance: Option<String>,
}

impl StageArgs {
    /// Reads the config file, or an empty one.
    pub fn config_file(&self) -> Result<ConfigFile, ConfigError> {
        match &self.config {
            Some(p) => ConfigFile::read(p),
            None => Ok(ConfigFile::empty()),
        }
    }

    /// The bus prefix: the flag, else `[pipeline] bus_prefix` of the config file, else the environment,
    /// else empty. (A config file that cannot be read has no say here; the stage reports it when it
    /// reads its own section.)
    pub fn prefix(&self) -> String {
        self.bus_prefix
            .clone()
            .or_else(|| {
                self.config_file()
                    .ok()?
                    .section::<PipelineSection>("pipeline")
                    .ok()?
                    .bus_prefix
            })
            .or_else(|| std::env::var("PROP3D_BUS_PREFIX").ok())
            .unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Default, serde::Deserialize, PartialEq)]
    #[serde(deny_unknown_fields, default)]
    struct S {
        rate_hz: f64,
        name: String,
    }

    #[test]
    fn unknown_keys_and_sections_are_named() {
        let p = Path::new("x.toml");
        let f = ConfigFile::parse(p, "[source]\nrate_hz = 5.0\n").expect("parse");
        assert_eq!(f.section::<S>("source").expect("s").rate_hz, 5.0);
        assert_eq!(f.section::<S>("sink").expect("default"), S::default());

        let f = ConfigFile::parse(p, "[source]\nrate_hx = 5.0\n").expect("parse");
        let e = f
            .section::<S>("source")
            .expect_err("unknown key")
            .to_string();
        assert!(
            e.contains("x.toml") && e.contains("[source]") && e.contains("rate_hx"),
            "{e}"
        );

        let e = ConfigFile::parse(p, "[sauce]\n")
            .expect_err("unknown section")
            .to_string();
        assert!(e.contains("sauce"), "{e}");
        // A pipeline file names its own bus prefix; the flag still wins.
        let dir = std::env::temp_dir().join(format!("prop3d-config-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let cfg = dir.join("p.toml");
        std::fs::write(&cfg, "[pipeline]\nbus_prefix = \"car7/\"\n").expect("write");
        let mut args = StageArgs {
            config: Some(cfg),
            ..StageArgs::default()
        };
        assert_eq!(args.prefix(), "car7/");
        args.bus_prefix = Some("flag/".into());
        assert_eq!(args.prefix(), "flag/");
        let _ = std::fs::remove_dir_all(&dir);

        let e = ConfigFile::parse(p, "[source]\nrate_hz = \"fast\"\n")
            .expect("parse")
            .section::<S>("source")
            .expect_err("bad type")
            .to_string();
        assert!(e.contains("[source]"), "{e}");
    }
}

/// Input modes (the paper's "Stereo vs LIDAR").
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Deserialize,
    serde::Serialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum InputMode {
    /// The stereo cloud drives everything.
    #[default]
    Stereo,
    /// The Velodyne cloud drives everything.
    Lidar,
    /// Stereo for road classification, LIDAR for the plane fit and the potentials.
    Hybrid,
}

/// `[pipeline]`: what the supervisor runs.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineSection {
    /// A name for logs and status.
    pub name: String,
    /// The bus prefix of this pipeline (and so its run directory), unless `--bus-prefix` says otherwise;
    /// before `PROP3D_BUS_PREFIX`.
    pub bus_prefix: Option<String>,
    pub mode: InputMode,
    /// Stage processes, in pipeline order. `source` first, `sink` last.
    pub stages: Vec<String>,
    /// First restart delay after a crash; doubles on each crash in a row, up to the max.
    pub restart_backoff_ms: u64,
    pub restart_max_backoff_ms: u64,
    /// How long a stage may take to become ready.
    pub ready_timeout_s: f64,
    /// After the source finishes a replay, the longest wait for the sink to drain (it ends earlier when the
    /// sink has every frame, or when no stage made progress for a while).
    pub drain_timeout_s: f64,
}

impl Default for PipelineSection {
    fn default() -> Self {
        Self {
            name: "default".into(),
            bus_prefix: None,
            mode: InputMode::Stereo,
            stages: vec!["source".into(), "sink".into()],
            restart_backoff_ms: 200,
            restart_max_backoff_ms: 10_000,
            ready_timeout_s: 30.0,
            drain_timeout_s: 60.0,
        }
    }
}
