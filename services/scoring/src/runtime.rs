//! Loading ONNX Runtime (once per process) and building sessions.
//!
//! The library is loaded from a file at start-up (`ort`'s `load-dynamic`), so a machine without it gets
//! a clear error naming where it looked, not a crash. Where it looks, in order: the `ort_library` config
//! key, `ORT_DYLIB_PATH` (set by `.cargo/config.toml` for `cargo run`/`cargo test`, and by the systemd
//! units), then `libonnxruntime.so.1.31.1` beside the executable, in `target/onnxruntime/` above it
//! (where `scripts/setup-ort` puts it) and in `lib/prop3d/` above it (where `deploy/install.sh` puts it).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;

/// The ONNX Runtime release the stage is built against (ort 2.0.0-rc.15, API 31).
pub const ORT_LIBRARY_NAME: &str = "libonnxruntime.so.1.31.1";
/// Environment variable naming the library file.
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";

/// Errors of the runtime. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(
        "ONNX Runtime library not found (looked at: {looked}); run scripts/setup-ort, or set \
         ORT_DYLIB_PATH / [scoring] ort_library to {ORT_LIBRARY_NAME}"
    )]
    NotFound { looked: String },
    #[error("loading ONNX Runtime from {path}: {reason}")]
    Load { path: PathBuf, reason: String },
    #[error("ONNX Runtime was already loaded from {loaded}; cannot switch to {wanted}")]
    Conflict { loaded: PathBuf, wanted: PathBuf },
    #[error("model {path}: {reason}")]
    Model { path: PathBuf, reason: String },
}

static RUNTIME: OnceLock<(PathBuf, Environment)> = OnceLock::new();
static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The library file to load: `explicit`, else `ORT_DYLIB_PATH`, else the install locations.
pub fn resolve_library(explicit: Option<&Path>) -> Result<PathBuf, RuntimeError> {
    let mut looked = Vec::new();
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(p) = explicit {
        candidates.push(p.to_path_buf());
    } else {
        if let Some(p) = std::env::var_os(ORT_DYLIB_ENV).filter(|p| !p.is_empty()) {
            candidates.push(PathBuf::from(p));
        }
        if let Ok(exe) = std::env::current_exe()
            && let Some(dir) = exe.parent()
        {
            candidates.push(dir.join(ORT_LIBRARY_NAME));
            for up in dir.ancestors().take(4) {
                candidates.push(up.join("onnxruntime").join(ORT_LIBRARY_NAME));
                candidates.push(up.join("target/onnxruntime").join(ORT_LIBRARY_NAME));
                candidates.push(up.join("lib/prop3d").join(ORT_LIBRARY_NAME));
            }
        }
    }
    for c in candidates {
        if c.is_file() {
            return Ok(c);
        }
        looked.push(c.display().to_string());
    }
    Err(RuntimeError::NotFound {
        looked: looked.join(", "),
    })
}

/// Loads ONNX Runtime once per process and returns its environment. Later calls return the same one
/// (asking for a different file than the loaded one is an error).
pub fn environment(explicit: Option<&Path>) -> Result<&'static Environment, RuntimeError> {
    if let Some((loaded, env)) = RUNTIME.get() {
        if let Some(p) = explicit
            && p != loaded
        {
            return Err(RuntimeError::Conflict {
                loaded: loaded.clone(),
                wanted: p.to_path_buf(),
            });
        }
        return Ok(env);
    }
    let _guard = INIT
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some((_, env)) = RUNTIME.get() {
        return Ok(env);
    }
    let path = resolve_library(explicit)?;
    let load_err = |reason: String| RuntimeError::Load {
        path: path.clone(),
        reason,
    };
    let env = ort::init_from(&path)
        .map_err(|e| load_err(e.to_string()))?
        .with_name("prop3d")
        .build()
        .map_err(|e| load_err(e.to_string()))?;
    tracing::info!(library = %path.display(), "ONNX Runtime loaded");
    let _ = RUNTIME.set((path.clone(), env));
    RUNTIME
        .get()
        .map(|(_, env)| env)
        .ok_or_else(|| load_err("not initialised".into()))
}

/// Session options of the stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionOptions {
    /// Intra-op threads (0: ONNX Runtime's default, one per core).
    pub threads: usize,
    /// Register the CUDA execution provider when the library offers it (silently CPU otherwise).
    pub cuda: bool,
    /// Let idle intra-op workers spin (lower latency, but they burn the cores other stages need).
    pub spin: bool,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            threads: 2,
            cuda: true,
            spin: false,
        }
    }
}

/// Builds a session for `model` (the model file must exist and parse; the contract is checked by the
/// caller). Returns the session and whether CUDA is in use.
pub fn build_session(
    env: &Environment,
    model: &Path,
    opts: SessionOptions,
) -> Result<(Session, bool), RuntimeError> {
    if !model.is_file() {
        return Err(RuntimeError::Model {
            path: model.to_path_buf(),
            reason: "no such file".into(),
        });
    }
    build(env, model, opts, None)
}

/// As [`build_session`], from the bytes of `model` already read (and checked) by the caller: what
/// runs is what was checked, whatever happens to the file afterwards.
pub fn build_session_from_memory(
    env: &Environment,
    model: &Path,
    bytes: &[u8],
    opts: SessionOptions,
) -> Result<(Session, bool), RuntimeError> {
    build(env, model, opts, Some(bytes))
}

fn build(
    env: &Environment,
    model: &Path,
    opts: SessionOptions,
    bytes: Option<&[u8]>,
) -> Result<(Session, bool), RuntimeError> {
    let err = |reason: String| RuntimeError::Model {
        path: model.to_path_buf(),
        reason,
    };
    let mut builder = Session::builder(env)
        .map_err(|e| err(e.to_string()))?
        .with_optimization_level(GraphOptimizationLevel::All)
        .map_err(|e| err(e.to_string()))?;
    if opts.threads > 0 {
        builder = builder
            .with_intra_threads(opts.threads)
            .map_err(|e| err(e.to_string()))?;
    }
    // In the pipeline the stage shares the cores with the depth and proposal processes. Spinning idle
    // workers take CPU from them, sleeping ones add wake-up latency to each operator: measured at 10 Hz
    // on the 2-core VM (`prop3d bench`), spinning cost 220-226 core-ms per delivered frame against
    // 146-170 without, at no gain in delivered frames (docs/benchmarks.md, "Threads and spinning"), so
    // it is off by default; `spin = true` turns it on (a dedicated core, or `detect` alone).
    builder = builder
        .with_intra_op_spinning(opts.spin)
        .map_err(|e| err(e.to_string()))?
        .with_inter_op_spinning(opts.spin)
        .map_err(|e| err(e.to_string()))?;
    let mut cuda = false;
    if opts.cuda {
        use ort::ep::ExecutionProvider;
        let available = ort::ep::CUDA::is_available().unwrap_or(false);
        if available {
            builder = builder
                .with_execution_providers([ort::ep::CUDA::default().build()])
                .map_err(|e| err(e.to_string()))?;
            cuda = true;
        }
    }
    let session = match bytes {
        Some(b) => builder.commit_from_memory(b),
        None => builder.commit_from_file(model),
    }
    .map_err(|e| err(e.to_string()))?;
    Ok((session, cuda))
}
