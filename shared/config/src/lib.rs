//! prop3d-config: pipeline TOML files and the arguments every stage process takes.
//!
//! A pipeline file (`deploy/config/*.toml`) has one table per section: `[pipeline]` for the supervisor
//! and one per stage (`[source]`, `[depth]`, ...). Each stage reads only its own table, deserialised with
//! `#[serde(deny_unknown_fields)]`, so an unknown key is an error that names the file, the section and
//! the key. A section that is absent takes the stage's defaults. An unknown section is an error too.
//!
//! Depends on: serde, toml, thiserror, clap, libc.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

pub mod models;
pub mod rundir;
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
    #[error("{path}{}: [{section}]: {message}", line.map(|l| format!(":{l}")).unwrap_or_default())]
    Section {
        path: PathBuf,
        /// The line (1-based) of the file the error points at, when the file's text is at hand.
        line: Option<usize>,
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
    /// The text it was parsed from, for the line numbers of errors.
    text: Option<String>,
}

impl ConfigFile {
    /// Reads and checks the section names, and resolves its relative paths ([`resolve_paths`]) against
    /// the file's folder: a stage started on the operator's file (a systemd unit) reads the same files as
    /// one started by `prop3d run` on its effective config.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut file = Self::parse(path, &text)?;
        let base = path.parent().unwrap_or(Path::new(""));
        let base = if base.as_os_str().is_empty() {
            Path::new(".")
        } else {
            base
        };
        resolve_paths(&mut file.table, base);
        Ok(file)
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
            text: Some(text.to_string()),
        })
    }

    /// An empty file (all defaults).
    pub fn empty() -> Self {
        Self {
            path: PathBuf::from("<defaults>"),
            table: toml::Table::new(),
            text: None,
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
                    line: self.line_of_error::<T>(section),
                    section: section.to_string(),
                    message: e.message().to_string(),
                }),
        }
    }

    /// The line of the file that `[section]`'s error points at: the section is deserialised again from
    /// the file's text, which keeps the positions (the table does not).
    fn line_of_error<T: DeserializeOwned>(&self, section: &str) -> Option<usize> {
        let text = self.text.as_deref()?;
        let doc = toml::de::DeTable::parse(text).ok()?;
        let value = doc.get_ref().get(section)?.clone();
        let span = T::deserialize(toml::de::ValueDeserializer::from(value))
            .err()?
            .span()?;
        Some(text.get(..span.start)?.matches('\n').count() + 1)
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

/// How a path key of a pipeline file is resolved when it is relative.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathKind {
    /// Data the pipeline reads: next to the config file, else in the data folder
    /// ([`models::resolve_data_path`]).
    Data,
    /// What it writes, and code it loads: next to the config file only.
    Near,
}

/// The keys of a pipeline file that are paths: `(section, key, kind)`.
pub const PATH_KEYS: &[(&str, &str, PathKind)] = &[
    ("source", "dataset", PathKind::Data),
    ("source", "ids", PathKind::Data),
    ("sink", "output", PathKind::Near),
    ("sink", "viz", PathKind::Near),
    ("scoring", "model", PathKind::Data),
    ("scoring", "ort_library", PathKind::Near),
    ("ground", "model", PathKind::Data),
    ("proposals", "model_dir", PathKind::Data),
];

/// Makes the relative paths of [`PATH_KEYS`] in `table` absolute against `base` (the config file's
/// folder), data paths falling back to the data folder (`<prefix>/share/prop3d` when installed).
/// Values that are not strings are left for the section's own check to refuse.
pub fn resolve_paths(table: &mut toml::Table, base: &Path) {
    let base = base.canonicalize().unwrap_or_else(|_| base.to_path_buf());
    for (section, key, kind) in PATH_KEYS {
        let Some(toml::Value::Table(t)) = table.get_mut(*section) else {
            continue;
        };
        let Some(toml::Value::String(v)) = t.get(*key) else {
            continue;
        };
        let p = Path::new(v);
        if p.is_absolute() {
            continue;
        }
        let resolved = match kind {
            PathKind::Data => models::resolve_data_path(&base, p),
            PathKind::Near => base.join(p),
        };
        t.insert(
            (*key).to_string(),
            toml::Value::String(resolved.to_string_lossy().into_owned()),
        );
    }
}

/// The run root of the systemd units (`RuntimeDirectory=prop3d`, 0750 for the prop3d group).
pub const SERVICE_RUN_ROOT: &str = "/run/prop3d";

/// The run root without `PROP3D_RUN_DIR` and without a usable [`SERVICE_RUN_ROOT`].
pub const USER_RUN_ROOT: &str = "/tmp/prop3d";

/// The folder that holds the run directories: `$PROP3D_RUN_DIR`, else [`SERVICE_RUN_ROOT`] when it
/// exists and this user may use it (an installed pipeline under systemd: `prop3d status`, `top` and
/// `swap` find it without flags), else [`USER_RUN_ROOT`].
pub fn run_root() -> PathBuf {
    if let Some(d) = std::env::var_os("PROP3D_RUN_DIR").filter(|d| !d.is_empty()) {
        return PathBuf::from(d);
    }
    let usable = std::ffi::CString::new(SERVICE_RUN_ROOT).is_ok_and(|c| {
        // SAFETY: access only reads the NUL-terminated path.
        unsafe { libc::access(c.as_ptr(), libc::R_OK | libc::X_OK) == 0 }
    });
    if usable && Path::new(SERVICE_RUN_ROOT).is_dir() {
        PathBuf::from(SERVICE_RUN_ROOT)
    } else {
        PathBuf::from(USER_RUN_ROOT)
    }
}

/// Where a pipeline with this bus prefix keeps its effective config, status and the state that outlives
/// a process (the source's position, the sink's ledger): [`run_root`], then the prefix or `default`.
pub fn run_dir(prefix: &str) -> PathBuf {
    let root = run_root();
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
    /// A command to run in place of the built-in stage process (an external stage, docs/wire.md): the
    /// supervisor starts `/bin/sh -c "exec CMD"` with the stage's environment. One line; it is run only
    /// from a file that no other user can write (the supervisor checks).
    pub exec: Option<String>,
    /// The most private memory the process may map (`setrlimit(RLIMIT_DATA)` before it starts): bytes,
    /// or a string with a K, M, G or T suffix (powers of 1024), e.g. `"512M"`.
    pub memory_max: Option<ByteSize>,
}

/// A size in bytes as a config file gives it: an integer, or a string such as `"512M"`. [`StageRun::check`]
/// refuses what is not one; [`ByteSize::bytes`] reads it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ByteSize {
    Bytes(i64),
    Text(String),
}

impl ByteSize {
    /// The number of bytes, or why the value is not a size.
    pub fn bytes(&self) -> Result<u64, String> {
        let n = match self {
            Self::Bytes(n) => u64::try_from(*n).map_err(|_| format!("{n} is negative"))?,
            Self::Text(t) => {
                let t = t.trim();
                let (digits, unit) = match t.char_indices().find(|(_, c)| !c.is_ascii_digit()) {
                    Some((i, _)) => t.split_at(i),
                    None => (t, ""),
                };
                let shift = match unit.trim_start() {
                    "" => 0,
                    "K" | "k" => 10,
                    "M" | "m" => 20,
                    "G" | "g" => 30,
                    "T" | "t" => 40,
                    _ => {
                        return Err(format!(
                            "{t:?} is not a size (bytes, or a number with a K, M, G or T suffix, e.g. \"512M\")"
                        ));
                    }
                };
                let n: u64 = digits.parse().map_err(|_| {
                    format!("{t:?} is not a size (bytes, or a number with a K, M, G or T suffix, e.g. \"512M\")")
                })?;
                n.checked_mul(1 << shift)
                    .ok_or_else(|| format!("{t:?} is more than 2^64 bytes"))?
            }
        };
        if n == 0 {
            return Err("expected more than 0 bytes".into());
        }
        Ok(n)
    }
}

impl<'de> serde::Deserialize<'de> for ByteSize {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = ByteSize;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("memory_max: bytes (an integer) or a string such as \"512M\"")
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<ByteSize, E> {
                Ok(ByteSize::Bytes(v))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<ByteSize, E> {
                Ok(ByteSize::Bytes(i64::try_from(v).unwrap_or(i64::MAX)))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<ByteSize, E> {
                Ok(ByteSize::Text(v.to_string()))
            }
        }
        d.deserialize_any(Visitor)
    }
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
        if let Some(cmd) = &self.exec {
            if cmd.trim().is_empty() {
                return Err(file.bad_value(&section, "exec", "expected a command"));
            }
            if cmd.contains(['\n', '\r', '\0']) {
                return Err(file.bad_value(
                    &section,
                    "exec",
                    "expected one line (no line breaks or NUL)",
                ));
            }
        }
        if let Some(m) = &self.memory_max {
            m.bytes()
                .map_err(|e| file.bad_value(&section, "memory_max", e))?;
        }
        Ok(())
    }

    /// `memory_max` in bytes (`None` when absent or not a size: [`StageRun::check`] refuses that).
    pub fn memory_max_bytes(&self) -> Option<u64> {
        self.memory_max.as_ref().and_then(|m| m.bytes().ok())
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
        // The line of the user's file is named.
        let f = ConfigFile::parse(
            p,
            "# a comment\n[sink]\n\n[source]\nrate_hz = 5.0\nname = 7\n",
        )
        .expect("parse");
        let e = f.section::<S>("source").expect_err("bad type").to_string();
        assert!(e.starts_with("x.toml:6: [source]: "), "{e}");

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

#[cfg(test)]
mod stage_run_tests {
    use super::*;

    fn stages(text: &str) -> Result<StagesSection, ConfigError> {
        ConfigFile::parse(Path::new("p.toml"), text)?.section("stages")
    }

    fn checked(text: &str) -> Result<StageRun, String> {
        let f = ConfigFile::parse(Path::new("p.toml"), text).map_err(|e| e.to_string())?;
        let mut m: StagesSection = f.section("stages").map_err(|e| e.to_string())?;
        let run = m.remove("depth").unwrap_or_default();
        run.check(&f, "depth").map_err(|e| e.to_string())?;
        Ok(run)
    }

    #[test]
    fn exec_and_memory_max_are_read_and_bad_values_name_the_key() {
        let run = checked(
            "[stages.depth]\nexec = \"python3 d.py --x 1\"\nmemory_max = \"512M\"\nthreads = 2\n",
        )
        .expect("valid");
        assert_eq!(run.exec.as_deref(), Some("python3 d.py --x 1"));
        assert_eq!(run.memory_max_bytes(), Some(512 << 20));
        for (text, bytes) in [
            ("4096", 4096u64),
            ("\"1G\"", 1 << 30),
            ("\"64 k\"", 64 << 10),
            ("\"2T\"", 2 << 40),
            ("\"100\"", 100),
        ] {
            let run = checked(&format!("[stages.depth]\nmemory_max = {text}\n")).expect(text);
            assert_eq!(run.memory_max_bytes(), Some(bytes), "{text}");
        }
        for (text, said) in [
            (
                "memory_max = 0",
                "[stages.depth] memory_max: expected more than 0 bytes",
            ),
            (
                "memory_max = \"0M\"",
                "[stages.depth] memory_max: expected more than 0 bytes",
            ),
            (
                "memory_max = -5",
                "[stages.depth] memory_max: -5 is negative",
            ),
            (
                "memory_max = \"lots\"",
                "[stages.depth] memory_max: \"lots\" is not a size",
            ),
            (
                "memory_max = \"512MB\"",
                "[stages.depth] memory_max: \"512MB\" is not a size",
            ),
            ("memory_max = \"99999999999T\"", "more than 2^64 bytes"),
            (
                "memory_max = 1.5",
                "memory_max: bytes (an integer) or a string",
            ),
            ("exec = \"\"", "[stages.depth] exec: expected a command"),
            ("exec = \"  \"", "[stages.depth] exec: expected a command"),
            ("exec = \"a\\nb\"", "[stages.depth] exec: expected one line"),
            ("exec = 3", "invalid type"),
            ("exe = \"x\"", "unknown field `exe`"),
        ] {
            let e = checked(&format!("[stages.depth]\n{text}\n")).expect_err(text);
            assert!(e.contains(said) && e.contains("p.toml"), "{text}: {e}");
        }
        // Absent keys stay absent.
        let m = stages("[stages.depth]\nthreads = 1\n").expect("valid");
        assert_eq!(m["depth"].exec, None);
        assert_eq!(m["depth"].memory_max_bytes(), None);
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
    /// Stage processes, in pipeline order (source, depth, ground, proposals, scoring, sink): any of them,
    /// each once; a list without the source or the sink is half a pipeline (a bridge's side).
    pub stages: Vec<String>,
    /// Freshness bound: a stage drops a frame that is already older than this (from its capture) when it
    /// would start on it, counted as skipped, so that a backlog never builds latency. None: no bound.
    pub max_age_ms: Option<u64>,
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
            max_age_ms: None,
            restart_backoff_ms: 200,
            restart_max_backoff_ms: 10_000,
            ready_timeout_s: 30.0,
            drain_timeout_s: 60.0,
        }
    }
}
