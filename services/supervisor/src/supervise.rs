//! `prop3d run`: start the configured stage processes, watch them, restart the ones that die, stop them
//! in order.
//!
//! - The effective config (the file plus command-line overrides, with paths made absolute) is written
//!   to the run directory, and every stage reads that one file: a restarted stage gets exactly the
//!   config its predecessor had.
//! - Stages start downstream first (sink ... source), each only after the previous one is ready (its
//!   first telemetry message arrived), so no frame is published before its subscribers exist.
//! - A stage that dies is restarted after a back-off that doubles while it keeps dying young, and the
//!   shared-memory resources of the dead process are cleaned up.
//! - When the source finishes a replay, or on SIGTERM/SIGINT, the source is stopped first; the others
//!   stop once the sink has received what was published (bounded by `drain_timeout_s`), so nothing
//!   already accepted is lost.
//! - Each stage runs in its own process group (Ctrl-C reaches the supervisor only, which then stops the
//!   stages in order) and gets SIGTERM if the supervisor dies.
//! - A stage may be an external program (`[stages.<name>] exec`, `prop3d swap <stage> --exec`): it is
//!   started the same way, with the same environment and limits, as `/bin/sh -c "exec CMD"`. Such a
//!   command is taken only from the operator: the command line, or a file no other user can write
//!   ([`check_private`]); the run directory is private to the supervisor's user (0700).

use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, ExitStatus};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use prop3d_bus::{Bus, Sub, TELEMETRY};
use prop3d_config::{ConfigFile, PipelineSection};
use prop3d_frames::{StageId, StageStats, StatsMsg};

use crate::cli::{RunArgs, STAGES};
use crate::status::{StageStatus, Status, run_dir};

/// The pipeline `prop3d run` runs without `--config` (deploy/config/default.toml, built in).
pub const EMBEDDED_CONFIG: &str = include_str!("../../../deploy/config/default.toml");
/// Where its relative paths point from: the `config/` folder of the data folder (`<prefix>/share/prop3d`
/// when installed, the repository's `deploy/` otherwise), where the same file is.
pub fn embedded_config_dir() -> PathBuf {
    prop3d_config::models::data_path("config")
}

/// How a stage's process is started: the config file it reads and, for an external stage, the command
/// that runs in place of the built-in one. A restart starts the same again.
#[derive(Debug, Clone)]
struct Launch {
    config: PathBuf,
    exec: Option<Exec>,
}

/// An external stage's command (`[stages.<name>] exec`, `prop3d swap --exec`).
#[derive(Debug, Clone)]
struct Exec {
    command: String,
    /// Where it runs: the folder of the config file that names it, or where `prop3d swap` was run.
    dir: PathBuf,
}

impl Launch {
    /// The process `config` describes for `stage`: its `[stages.<stage>] exec` if it has one (run in
    /// `dir`), else the built-in stage. A file that names a command must be private to the operator.
    fn from_file(config: &Path, stage: &str, dir: &Path) -> anyhow::Result<Self> {
        let exec = match stage_run(config, stage).exec {
            Some(command) => {
                check_private(config, &format!("[stages.{stage}] exec"))?;
                Some(Exec {
                    command,
                    dir: dir.to_path_buf(),
                })
            }
            None => None,
        };
        Ok(Self {
            config: config.to_path_buf(),
            exec,
        })
    }

    /// How `prop3d swap` and `prop3d status` show it.
    fn describe(&self) -> String {
        match &self.exec {
            Some(e) => format!("exec: {}", e.command),
            None => "built-in".into(),
        }
    }
}

/// Refuses `path` as the origin of a command to run unless only the operator can have written it: the
/// file (after symbolic links) and the folder it is in must be owned by this process's user or root,
/// and be writable by neither their group nor others. `what` names what the file asks for.
fn check_private(path: &Path, what: &str) -> anyhow::Result<()> {
    let file = path
        .canonicalize()
        .with_context(|| format!("{}", path.display()))?;
    let meta = std::fs::metadata(&file).with_context(|| format!("{}", file.display()))?;
    let refuse = |why: String| -> anyhow::Error {
        anyhow::anyhow!(
            "{}: {what} refused: {why}; a command to run is taken only from a file that no other user \
             can write",
            path.display()
        )
    };
    if let Some(why) = not_private(&meta, "the file") {
        return Err(refuse(why));
    }
    let dir = file.parent().unwrap_or(Path::new("/"));
    let dmeta = std::fs::metadata(dir).with_context(|| format!("{}", dir.display()))?;
    if let Some(why) = not_private(&dmeta, &format!("its folder {}", dir.display())) {
        return Err(refuse(why));
    }
    Ok(())
}

/// Why a file or folder another user could write is not private, or `None`.
fn not_private(meta: &std::fs::Metadata, what: &str) -> Option<String> {
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    let mode = meta.mode() & 0o7777;
    if meta.uid() != me && meta.uid() != 0 {
        Some(format!(
            "{what} is owned by uid {}, not by this supervisor's uid {me} or root",
            meta.uid()
        ))
    } else if mode & 0o002 != 0 {
        Some(format!("{what} is writable by others (mode {mode:o})"))
    } else if mode & 0o020 != 0 {
        Some(format!("{what} is writable by its group (mode {mode:o})"))
    } else {
        None
    }
}

/// One supervised stage.
#[derive(Debug)]
struct Stage {
    name: String,
    launch: Launch,
    child: Option<Child>,
    started: Instant,
    restarts: u32,
    backoff: Duration,
    restart_at: Option<Instant>,
    /// The source finished its replay (exit 0).
    finished: bool,
    last_exit: Option<String>,
    stats: Option<StageStats>,
}

/// The effective configuration: the file with overrides applied and relative paths resolved.
pub fn effective_config(a: &RunArgs) -> anyhow::Result<(toml::Table, PathBuf)> {
    let (mut table, base) = match &a.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let table: toml::Table =
                toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
            let base = match path.parent() {
                Some(p) if !p.as_os_str().is_empty() => p,
                _ => Path::new("."),
            };
            let base = base.canonicalize().unwrap_or_else(|_| base.to_path_buf());
            (table, base)
        }
        None => {
            let table: toml::Table =
                toml::from_str(EMBEDDED_CONFIG).context("parsing the embedded default config")?;
            (table, embedded_config_dir())
        }
    };
    let section = |t: &mut toml::Table, name: &str| -> anyhow::Result<toml::Table> {
        match t.remove(name) {
            None => Ok(toml::Table::new()),
            Some(toml::Value::Table(s)) => Ok(s),
            Some(_) => bail!("[{name}] is not a table"),
        }
    };
    // Data the pipeline reads (the dataset, the model files): next to the config file, else in the data
    // folder (`<prefix>/share/prop3d` when installed), so that an installed `etc/prop3d/pipeline.toml`
    // can name `models/...` and `sample/...`. What it writes, and the library it loads (code), only
    // against the config file's folder.
    prop3d_config::resolve_paths(&mut table, &base);
    let mut source = section(&mut table, "source")?;
    let mut sink = section(&mut table, "sink")?;
    let mut pipeline = section(&mut table, "pipeline")?;
    let scoring = section(&mut table, "scoring")?;
    let mut ground = section(&mut table, "ground")?;
    let mut proposals = section(&mut table, "proposals")?;
    let path_value = |p: &Path| {
        let p = if p.is_relative() {
            std::env::current_dir().unwrap_or_default().join(p)
        } else {
            p.to_path_buf()
        };
        toml::Value::String(p.to_string_lossy().into_owned())
    };
    if let Some(m) = a.mode {
        let name = match m {
            prop3d_config::InputMode::Stereo => "stereo",
            prop3d_config::InputMode::Lidar => "lidar",
            prop3d_config::InputMode::Hybrid => "hybrid",
        };
        pipeline.insert("mode".into(), toml::Value::String(name.into()));
    }
    if let Some(r) = &a.rate {
        source.insert("rate".into(), toml::Value::String(r.clone()));
    }
    if a.looping {
        source.insert("loop".into(), toml::Value::Boolean(true));
    }
    if let Some(d) = &a.dataset {
        source.insert("dataset".into(), path_value(d));
    }
    if let Some(n) = a.max_frames {
        source.insert("max_frames".into(), toml::Value::Integer(n as i64));
    }
    if a.lockstep {
        source.insert("lockstep".into(), toml::Value::Boolean(true));
    }
    if let Some(o) = &a.output {
        sink.insert("output".into(), path_value(o));
    }
    if let Some(bag) = &a.replay {
        crate::replay::apply(
            bag,
            &path_value(bag),
            &mut source,
            &mut ground,
            &mut proposals,
        )?;
    }
    if let Some(v) = &a.viz {
        sink.insert("viz".into(), path_value(v));
    }
    table.insert("pipeline".into(), toml::Value::Table(pipeline));
    table.insert("source".into(), toml::Value::Table(source));
    table.insert("sink".into(), toml::Value::Table(sink));
    for (name, t) in [
        ("scoring", scoring),
        ("ground", ground),
        ("proposals", proposals),
    ] {
        if !t.is_empty() {
            table.insert(name.into(), toml::Value::Table(t));
        }
    }
    Ok((table, base))
}

/// `[pipeline] stages`: known stages, each once, in pipeline order. A list need not start with the
/// source or end with the sink: a bridge half is a pipeline too (its first stage's input comes from
/// another pipeline or a bridge on the same bus; without a sink, nothing is accounted for here).
fn check_stage_list(file: &ConfigFile, stages: &[String]) -> anyhow::Result<()> {
    let bad = |why: String| -> anyhow::Error { file.bad_value("pipeline", "stages", why).into() };
    if stages.is_empty() {
        return Err(bad("names no stage".into()));
    }
    let mut last: Option<usize> = None;
    for s in stages {
        let Some(k) = STAGES.iter().position(|k| *k == s.as_str()) else {
            return Err(bad(format!(
                "unknown stage {s:?} (known: {})",
                STAGES.join(", ")
            )));
        };
        if last.is_some_and(|l| k <= l) {
            return Err(bad(format!(
                "{s:?} is out of order or repeated: stages run in the order {}",
                STAGES.join(", ")
            )));
        }
        last = Some(k);
    }
    Ok(())
}

/// What a pipeline that does not start at the source or end at the sink relies on, for the log.
fn describe_partial(stages: &[String], prefix: &str) {
    if let Some(first) = stages.first().filter(|f| f.as_str() != "source") {
        tracing::info!(
            first = %first,
            bus_prefix = prefix,
            "no source in this pipeline: {first}'s input comes from another pipeline or a bridge on this bus"
        );
    }
    if stages.last().is_some_and(|l| l != "sink") {
        tracing::info!(
            "no sink in this pipeline: its frames are accounted for where they are received"
        );
    }
}

/// Checks every section the supervisor can check before anything starts.
fn validate(file: &ConfigFile) -> anyhow::Result<PipelineSection> {
    let pipeline: PipelineSection = file.section("pipeline")?;
    check_stage_list(file, &pipeline.stages)?;
    crate::compat::check(file, &pipeline)?;
    let runs: prop3d_config::StagesSection = file.section("stages")?;
    for (name, run) in &runs {
        if !pipeline.stages.contains(name) {
            return Err(file
                .bad_value(
                    "stages",
                    name,
                    format!(
                        "no stage {name:?} in this pipeline (its stages: {})",
                        pipeline.stages.join(", ")
                    ),
                )
                .into());
        }
        run.check(file, name)?;
    }
    prop3d_source::resolve_config(file, &prop3d_source::Overrides::default())?;
    prop3d_sink::resolve_config(file, &prop3d_sink::Overrides::default())?;
    if pipeline.stages.iter().any(|s| s == "scoring") {
        let scoring: prop3d_scoring::daemon::ScoringSection = file.section("scoring")?;
        scoring.params.validate()?;
        let model = scoring.model_path();
        anyhow::ensure!(
            model.is_file(),
            "{}: [scoring] model: {} does not exist",
            file.path().display(),
            model.display()
        );
    }
    Ok(pipeline)
}

/// The `[stages.<name>]` settings of the running pipeline's config file (none when it has none or
/// cannot be read: it was validated at start).
fn stage_run(config: &Path, name: &str) -> prop3d_config::StageRun {
    ConfigFile::read(config)
        .ok()
        .and_then(|f| f.section::<prop3d_config::StagesSection>("stages").ok())
        .and_then(|mut m| m.remove(name))
        .unwrap_or_default()
}

/// Starts `name` as `launch` says: the built-in stage (`prop3d stage NAME`) or the external command
/// (`/bin/sh -c "exec CMD"`, so that the pid is the command's own). Either gets the stage's environment
/// (`PROP3D_BUS_PREFIX`, `PROP3D_CONFIG`, `PROP3D_INSTANCE`, `PROP3D_STAGE`) and its `[stages.<name>]`
/// settings, and runs in its own process group with SIGTERM as its parent-death signal.
fn spawn(name: &str, launch: &Launch, prefix: &str) -> anyhow::Result<Child> {
    let config = &launch.config;
    let run = stage_run(config, name);
    let mut cmd = match &launch.exec {
        None => {
            let exe = std::env::current_exe().context("locating the prop3d executable")?;
            let mut cmd = Command::new(exe);
            cmd.arg("stage")
                .arg(name)
                .arg("--config")
                .arg(config)
                .arg("--bus-prefix")
                .arg(prefix)
                .arg("--instance")
                .arg(name);
            cmd
        }
        Some(e) => {
            let mut cmd = Command::new("/bin/sh");
            cmd.arg("-c")
                .arg(format!("exec {}", e.command))
                .current_dir(&e.dir);
            cmd
        }
    };
    // The unit's readiness is the supervisor's to declare (NotifyAccess=main would ignore a stage's).
    cmd.env_remove(prop3d_stage::systemd::NOTIFY_SOCKET_ENV)
        .env(prop3d_bus::PREFIX_ENV, prefix)
        .env("PROP3D_CONFIG", config)
        .env("PROP3D_INSTANCE", name)
        .env("PROP3D_STAGE", name);
    if let Some(dir) = crate::trace::stage_dir() {
        // `prop3d run --trace`: the stage records its frames and spans there (crate::trace).
        cmd.env(prop3d_telemetry::trace::TRACE_DIR_ENV, dir);
    }
    if let Some(n) = run.threads {
        cmd.env("RAYON_NUM_THREADS", n.to_string());
    }
    // SAFETY: an all-zero cpu_set_t is the empty set; CPU_SET writes within it for indices checked to be
    // below CPU_SETSIZE at validation.
    let cpus = run.cpus.as_ref().map(|cpus| unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for &c in cpus.iter().filter(|c| **c <= prop3d_config::MAX_CPU) {
            libc::CPU_SET(c, &mut set);
        }
        set
    });
    let data = run.memory_max_bytes().map(|n| libc::rlimit {
        rlim_cur: n as libc::rlim_t,
        rlim_max: n as libc::rlim_t,
    });
    cmd.process_group(0);
    // SAFETY: prctl is async-signal-safe; it only asks the kernel to send SIGTERM to this child when
    // the supervisor dies, so stages never outlive it.
    // sched_setaffinity is a plain system call too: `[stages.<name>] cpus` pins the process (and every
    // thread it starts) before it runs any of its own code.
    // setrlimit likewise: `[stages.<name>] memory_max` caps the private memory (RLIMIT_DATA) of the
    // process before it runs, soft and hard limit alike. iceoryx2's shared memory is MAP_SHARED and does
    // not count; heap, private mappings and thread stacks do.
    unsafe {
        cmd.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            if let Some(set) = &cpus
                && libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), set) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            if let Some(limit) = &data
                && libc::setrlimit(libc::RLIMIT_DATA, limit) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn().with_context(|| match &launch.exec {
        Some(e) => format!("starting stage {name} as `{}`", e.command),
        None => format!("starting stage {name}"),
    })
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(s)) => format!("killed by signal {s}"),
        _ => "unknown exit".into(),
    }
}

fn absorb(telemetry: &Sub<StatsMsg>, latest: &mut BTreeMap<u32, StageStats>) {
    while let Ok(Some(t)) = telemetry.receive() {
        if let Some(s) = t.payload().first() {
            latest.insert(s.pid, *s);
        }
    }
}

/// After the source stopped: waits until the sink's ledger has nothing in flight (every frame the source
/// numbered is delivered or reported dropped), so that stopping the other stages loses nothing. Bounded by
/// `timeout` and 10 s; without a running sink, returns at once.
fn drain_in_flight(
    telemetry: &Sub<StatsMsg>,
    latest: &mut BTreeMap<u32, StageStats>,
    stages: &[Stage],
    timeout: Duration,
) {
    let Some(sink_pid) = stages
        .iter()
        .find(|s| s.name == "sink")
        .and_then(|s| s.child.as_ref())
        .map(Child::id)
    else {
        return;
    };
    let since = prop3d_frames::now_ns();
    let end = Instant::now() + timeout.min(Duration::from_secs(10));
    while Instant::now() < end {
        absorb(telemetry, latest);
        if latest
            .get(&sink_pid)
            .is_some_and(|t| t.updated_ns > since && t.ledger.in_flight == 0)
        {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    tracing::warn!("stopping with frames still in flight");
}

fn signal(child: &Child, sig: libc::c_int) {
    // SAFETY: kill on a pid we spawned and have not reaped yet.
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

/// Sends SIGTERM, waits up to `grace`, then SIGKILL.
fn stop(stage: &mut Stage, grace: Duration) {
    let Some(mut child) = stage.child.take() else {
        return;
    };
    signal(&child, libc::SIGTERM);
    let end = Instant::now() + grace;
    loop {
        match child.try_wait() {
            Ok(Some(st)) => {
                stage.last_exit = Some(describe(st));
                tracing::info!(stage = %stage.name, status = %describe(st), "stopped");
                return;
            }
            Ok(None) if Instant::now() < end => std::thread::sleep(Duration::from_millis(10)),
            _ => {
                tracing::warn!(stage = %stage.name, "did not stop in time; killing");
                let _ = child.kill();
                let _ = child.wait();
                return;
            }
        }
    }
}

fn wait_ready(
    stage: &mut Stage,
    telemetry: &Sub<StatsMsg>,
    latest: &mut BTreeMap<u32, StageStats>,
    timeout: Duration,
) -> anyhow::Result<()> {
    let Some(child) = stage.child.as_mut() else {
        bail!("stage {} has no process", stage.name);
    };
    let pid = child.id();
    let end = Instant::now() + timeout;
    loop {
        absorb(telemetry, latest);
        if latest.contains_key(&pid) {
            tracing::info!(stage = %stage.name, pid, "ready");
            return Ok(());
        }
        if let Some(st) = child.try_wait()? {
            if stage.name == "source" && st.success() {
                // A replay shorter than the start-up: done already.
                return Ok(());
            }
            bail!(
                "stage {} exited during start-up ({})",
                stage.name,
                describe(st)
            );
        }
        if Instant::now() > end {
            bail!("stage {} was not ready within {:?}", stage.name, timeout);
        }
        if prop3d_bus::shutdown_requested() {
            bail!("interrupted during start-up");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn write_status(
    dir: &Path,
    pipeline: &PipelineSection,
    prefix: &str,
    stages: &[Stage],
    latest: &BTreeMap<u32, StageStats>,
) {
    let status = Status {
        supervisor_pid: std::process::id(),
        pipeline: pipeline.name.clone(),
        bus_prefix: prefix.to_string(),
        mode: format!("{:?}", pipeline.mode).to_lowercase(),
        stages: stages
            .iter()
            .map(|s| {
                let pid = s.child.as_ref().map(Child::id);
                let t = pid.and_then(|p| latest.get(&p)).or(s.stats.as_ref());
                let mut st = StageStatus::new(
                    s.name.clone(),
                    pid,
                    s.started.elapsed(),
                    s.restarts,
                    s.last_exit.clone(),
                    t,
                );
                st.exec = s.launch.exec.as_ref().map(|e| e.command.clone());
                st
            })
            .collect(),
        // The newest word of the sink (across its restarts).
        ledger: latest
            .values()
            .filter(|t| t.stage == StageId::Sink as u32)
            .max_by_key(|t| t.updated_ns)
            .map(|t| t.ledger.into()),
    };
    if let Err(e) = status.write(dir) {
        tracing::debug!("cannot write the status file: {e}");
    }
}

/// A swap asked for by `prop3d swap`, in `control/swap.request`: `<stage>\n<config path or empty>\n`,
/// then optionally `exec <command>\n`, `cwd <folder>\n` and `id <request id>\n` (a supervisor from
/// before `--exec` reads the first two lines only).
#[derive(Debug)]
struct SwapRequest {
    stage: String,
    config: Option<PathBuf>,
    /// `--exec`: the command to run in place of the built-in stage.
    exec: Option<String>,
    /// Where `prop3d swap` ran (the command's working directory).
    cwd: Option<PathBuf>,
    /// Echoed as the first line of the answer, so that a requester knows the answer is its own.
    id: Option<String>,
    /// Who wrote it (the owner of the file that was read), or why it is refused as a whole.
    from: Result<prop3d_config::rundir::Requester, String>,
    /// The path it was read from, for errors.
    path: PathBuf,
}

/// The largest request read (a few paths and a command line).
const MAX_REQUEST_BYTES: u64 = 64 << 10;

fn take_swap_request(dir: &Path) -> Option<SwapRequest> {
    use std::io::Read;
    let path = dir
        .join(prop3d_config::rundir::CONTROL_DIR)
        .join("swap.request");
    // No symbolic link is followed and a FIFO does not block; the request is judged by the file that
    // was read (fstat), not by whatever has the name afterwards.
    let file = match prop3d_config::rundir::open_request(&path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
        Err(e) => {
            let _ = std::fs::remove_file(&path);
            tracing::warn!(path = %path.display(), "swap request not read: {e}");
            return None;
        }
    };
    let meta = file.metadata();
    let from = meta
        .as_ref()
        .map_err(|e| e.to_string())
        .and_then(prop3d_config::rundir::requester);
    // Read (bounded) even when refused, so that the answer names the stage it asked for; never from
    // anything but a regular file.
    let mut text = String::new();
    let read = if meta.as_ref().is_ok_and(std::fs::Metadata::is_file) {
        file.take(MAX_REQUEST_BYTES).read_to_string(&mut text)
    } else {
        Ok(0)
    };
    let _ = std::fs::remove_file(&path);
    read.ok()?;
    let mut lines = text.lines();
    let stage = lines.next().unwrap_or_default().trim().to_string();
    let config = lines
        .next()
        .map(str::trim)
        .filter(|c| !c.is_empty())
        .map(PathBuf::from);
    let (mut exec, mut cwd, mut id) = (None, None, None);
    for line in lines {
        if let Some(c) = line.strip_prefix("exec ") {
            exec = Some(c.to_string());
        } else if let Some(d) = line.strip_prefix("cwd ") {
            cwd = Some(PathBuf::from(d));
        } else if let Some(i) = line.strip_prefix("id ") {
            id = Some(i.trim().to_string());
        }
    }
    Some(SwapRequest {
        stage,
        config,
        exec,
        cwd,
        id,
        from,
        path,
    })
}

/// The text of `swap.done`: the request's id (when it had one), then `ok ...` or `error ...`.
fn answer_text(req: &SwapRequest, result: &anyhow::Result<String>) -> String {
    let answer = match result {
        Ok(msg) => format!("ok {msg}"),
        Err(e) => format!("error {e:#}"),
    };
    match &req.id {
        Some(id) => format!("id {id}\n{answer}"),
        None => answer,
    }
}

/// What a swap's config file may not change: the code a process loads. `[stages.<stage>] exec` and
/// `[scoring] ort_library` come only from the operator's config file (the one `prop3d run` started
/// with) or the operator's own command line; a swap's file that names other ones is refused.
fn check_no_new_code(
    file: &ConfigFile,
    running: &Path,
    stage: &str,
    running_exec: Option<&str>,
) -> anyhow::Result<()> {
    let refuse = |what: &str, why: String| -> anyhow::Error {
        anyhow::anyhow!(
            "{}: {what} refused: {why}; code to load comes only from the config file the pipeline \
             was started with or the operator's command line, never from a swap's config",
            file.path().display()
        )
    };
    let mut runs: prop3d_config::StagesSection = file.section("stages")?;
    if let Some(exec) = runs.remove(stage).and_then(|r| r.exec)
        && Some(exec.as_str()) != running_exec
    {
        return Err(refuse(
            &format!("[stages.{stage}] exec"),
            format!(
                "it names {exec:?}, the running pipeline {}",
                match running_exec {
                    Some(r) => format!("runs {r:?}"),
                    None => "runs the built-in stage".into(),
                }
            ),
        ));
    }
    if stage == "scoring" {
        let lib = |f: &ConfigFile| -> anyhow::Result<Option<PathBuf>> {
            Ok(
                f.section::<prop3d_scoring::daemon::ScoringSection>("scoring")?
                    .ort_library,
            )
        };
        let theirs = lib(file)?;
        let ours = lib(&ConfigFile::read(running)?)?;
        if let Some(t) = &theirs
            && Some(t) != ours.as_ref()
        {
            return Err(refuse(
                "[scoring] ort_library",
                format!(
                    "it names {}, the running pipeline {}",
                    t.display(),
                    match &ours {
                        Some(o) => format!("loads {}", o.display()),
                        None => "loads the installed ONNX Runtime".into(),
                    }
                ),
            ));
        }
    }
    Ok(())
}

/// Starts the replacement, waits until it is ready, then stops the old process (SIGTERM: it finishes
/// its in-flight frame first). Both run on the same topics meanwhile; downstream drops the duplicate
/// frame ids, so no frame is lost or delivered twice.
#[allow(clippy::too_many_arguments)] // the supervisor loop's state, borrowed
fn swap(
    req: &SwapRequest,
    running: &PipelineSection,
    stages: &mut [Stage],
    config_path: &Path,
    base: &Path,
    prefix: &str,
    telemetry: &Sub<StatsMsg>,
    latest: &mut BTreeMap<u32, StageStats>,
    ready_timeout: Duration,
) -> anyhow::Result<String> {
    use prop3d_config::rundir::Requester;
    let from = match &req.from {
        Ok(from) => *from,
        Err(why) if req.exec.is_some() => bail!(
            "{}: the request to run a command as stage {} is refused: {why}; only a request that no \
             other user can have written may name a command; the old process keeps serving",
            req.path.display(),
            req.stage
        ),
        Err(why) => bail!(
            "{}: the swap request for stage {} is refused: {why}; the old process keeps serving",
            req.path.display(),
            req.stage
        ),
    };
    let Some(k) = stages.iter().position(|s| s.name == req.stage) else {
        bail!("no stage {:?} in this pipeline", req.stage);
    };
    if let Some(c) = &req.config {
        // Check the new file before touching the running stage.
        let file = ConfigFile::read(c)?;
        crate::compat::check_stage(&file, running, &req.stage)?;
        let mut runs: prop3d_config::StagesSection = file.section("stages")?;
        if let Some(run) = runs.remove(&req.stage) {
            run.check(&file, &req.stage)?;
            if run.exec.is_some() {
                // Another user's file is refused as such first (it says who could have written it).
                check_private(c, &format!("[stages.{}] exec", req.stage))?;
            }
        }
        let running_exec = stages[k].launch.exec.as_ref().map(|e| e.command.as_str());
        check_no_new_code(&file, config_path, &req.stage, running_exec)?;
    }
    // What the new process is: the command of `--exec`, else what its config file says (the built-in
    // stage unless the file has `[stages.<stage>] exec`).
    let launch = match &req.exec {
        Some(command) => {
            if let Requester::Group(uid) = from {
                bail!(
                    "{}: the request to run a command as stage {} is refused: it comes from uid \
                     {uid}, a member of the operators' group; a command is taken only from the user \
                     who runs the pipeline (or root); the old process keeps serving",
                    req.path.display(),
                    req.stage
                );
            }
            if command.trim().is_empty() {
                bail!("--exec: expected a command");
            }
            Launch {
                config: req
                    .config
                    .clone()
                    .unwrap_or_else(|| config_path.to_path_buf()),
                exec: Some(Exec {
                    command: command.clone(),
                    dir: req.cwd.clone().unwrap_or_else(|| base.to_path_buf()),
                }),
            }
        }
        None => match &req.config {
            // The command (if any) is the running one (check_no_new_code); so is the folder it runs
            // in: a relative path in it must not resolve in the swap file's folder instead.
            Some(c) => {
                let running_dir = stages[k].launch.exec.as_ref().map(|e| e.dir.clone());
                let mut launch = Launch::from_file(c, &req.stage, base)?;
                if let (Some(e), Some(dir)) = (launch.exec.as_mut(), running_dir) {
                    e.dir = dir;
                }
                launch
            }
            None => Launch::from_file(config_path, &req.stage, base)?,
        },
    };
    let fresh = |launch: &Launch, stage: &Stage| -> anyhow::Result<Stage> {
        Ok(Stage {
            name: req.stage.clone(),
            launch: launch.clone(),
            child: Some(spawn(&req.stage, launch, prefix)?),
            started: Instant::now(),
            restarts: stage.restarts,
            backoff: stage.backoff,
            restart_at: None,
            finished: false,
            last_exit: None,
            stats: None,
        })
    };
    if req.stage == "source" {
        // Two sources would number the same frames twice: the old one stops first (after its frame,
        // saving its place), then the new one continues with the next sample and number. Nothing is lost;
        // the stream pauses for the start-up.
        let old_pid = stages[k].child.as_ref().map_or(0, Child::id);
        let old_launch = stages[k].launch.clone();
        stop(&mut stages[k], Duration::from_secs(10));
        let mut new = fresh(&launch, &stages[k])?;
        if let Err(e) = wait_ready(&mut new, telemetry, latest, ready_timeout) {
            stop(&mut new, Duration::from_secs(2));
            // Back to the running pipeline's source.
            let mut again = fresh(&old_launch, &stages[k])?;
            wait_ready(&mut again, telemetry, latest, ready_timeout)?;
            stages[k] = again;
            return Err(
                e.context("the replacement did not start; the old source config serves again")
            );
        }
        let new_pid = new.child.as_ref().map_or(0, Child::id);
        stages[k] = new;
        tracing::info!(stage = %req.stage, old_pid, new_pid, process = %launch.describe(), "swapped");
        return Ok(format!(
            "{} {old_pid} -> {new_pid} ({})",
            req.stage,
            launch.describe()
        ));
    }
    let mut new = fresh(&launch, &stages[k])?;
    if let Err(e) = wait_ready(&mut new, telemetry, latest, ready_timeout) {
        stop(&mut new, Duration::from_secs(2));
        return Err(e.context("the replacement did not start; the old process keeps serving"));
    }
    // Both run on the same topics until the new one has published: from then on it handles every frame
    // the old one would (or reports it skipped), so stopping the old one loses nothing. A pipeline with
    // nothing flowing does not hold the swap up past the ready timeout.
    wait_output(&new, telemetry, latest, ready_timeout);
    let new_pid = new.child.as_ref().map_or(0, Child::id);
    let mut old = std::mem::replace(&mut stages[k], new);
    let old_pid = old.child.as_ref().map_or(0, Child::id);
    stop(&mut old, Duration::from_secs(10));
    tracing::info!(stage = %req.stage, old_pid, new_pid, process = %launch.describe(), "swapped");
    Ok(format!(
        "{} {old_pid} -> {new_pid} ({})",
        req.stage,
        launch.describe()
    ))
}

/// Waits until `stage`'s process reports a published message in its telemetry, up to `timeout`.
fn wait_output(
    stage: &Stage,
    telemetry: &Sub<StatsMsg>,
    latest: &mut BTreeMap<u32, StageStats>,
    timeout: Duration,
) {
    let Some(pid) = stage.child.as_ref().map(Child::id) else {
        return;
    };
    let end = Instant::now() + timeout;
    while Instant::now() < end && !prop3d_bus::shutdown_requested() {
        absorb(telemetry, latest);
        if latest.get(&pid).is_some_and(|t| t.frames_out > 0) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    tracing::warn!(stage = %stage.name, pid, "the replacement published nothing yet; swapping anyway");
}

/// `prop3d swap`: hands the request to the running supervisor through its run directory and waits.
pub fn request_swap(a: &crate::cli::SwapArgs) -> anyhow::Result<ExitCode> {
    let prefix = a
        .bus_prefix
        .clone()
        .or_else(|| std::env::var(prop3d_bus::PREFIX_ENV).ok())
        .unwrap_or_default();
    if let Some(model) = &a.model {
        if a.stage != "scoring" {
            bail!(
                "--model swaps the scoring stage's model; {:?} has none",
                a.stage
            );
        }
        let bus = prop3d_bus::Bus::with_prefix("prop3d-swap", &prefix)?;
        let timeout = Duration::from_secs_f64(a.timeout_s.max(1.0));
        let msg = prop3d_scoring::daemon::request_model_swap(&bus, model, timeout)?;
        println!("{msg}");
        return Ok(ExitCode::SUCCESS);
    }
    let dir = run_dir(&prefix);
    match std::fs::metadata(dir.join("status.json")) {
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => bail!(
            "{}: permission denied: the pipeline with bus prefix {prefix:?} belongs to another user \
             (its run directory is private to the user who started it)",
            dir.display()
        ),
        Err(_) => bail!(
            "no pipeline running with bus prefix {prefix:?} ({} has no status.json)",
            dir.display()
        ),
    }
    let mut extra = String::new();
    if let Some(command) = &a.exec {
        anyhow::ensure!(!command.trim().is_empty(), "--exec: expected a command");
        anyhow::ensure!(
            !command.contains(['\n', '\r', '\0']),
            "--exec: expected one line (no line breaks or NUL)"
        );
        let cwd = std::env::current_dir().context("--exec: the current directory")?;
        let cwd = cwd.to_string_lossy();
        anyhow::ensure!(
            !cwd.contains(['\n', '\r']),
            "--exec: the current directory {cwd:?} has a line break in its name"
        );
        extra = format!("exec {command}\ncwd {cwd}\n");
    }
    let config = match &a.config {
        Some(c) => c
            .canonicalize()
            .with_context(|| format!("{}", c.display()))?
            .to_string_lossy()
            .into_owned(),
        None => String::new(),
    };
    // The request goes to `control/` (the supervisor's user and the operators' group may write there),
    // written privately under a temporary name and renamed: the supervisor judges it by its owner.
    let control = dir.join(prop3d_config::rundir::CONTROL_DIR);
    let id = format!("{}-{}", std::process::id(), prop3d_frames::now_ns());
    let request = format!("{}\n{config}\n{extra}id {id}\n", a.stage);
    prop3d_config::rundir::write_file(&control, "swap.request", request.as_bytes(), 0o640).map_err(
        |e| {
            if e.kind() == std::io::ErrorKind::PermissionDenied {
                anyhow::anyhow!(
                    "{}: permission denied: the pipeline with bus prefix {prefix:?} belongs to another \
                     user; only that user, root and members of its operators' group may ask it to swap",
                    control.display()
                )
            } else {
                anyhow::Error::new(e).context(format!("writing {}", control.join("swap.request").display()))
            }
        },
    )?;
    let end = Instant::now() + Duration::from_secs_f64(a.timeout_s.max(1.0));
    let mine = format!("id {id}\n");
    while Instant::now() < end {
        if let Some(answer) = std::fs::read_to_string(dir.join("swap.done"))
            .ok()
            .and_then(|t| t.strip_prefix(&mine).map(str::to_string))
        {
            // Only the supervisor's own user may remove it (the run directory is 0750); an answer
            // left behind names its request's id, so it is never taken for another one.
            let _ = std::fs::remove_file(dir.join("swap.done"));
            return match answer.strip_prefix("ok ") {
                Some(msg) if a.exec.is_some() && !msg.contains("(exec: ") => bail!(
                    "the running supervisor swapped {msg} but ignored --exec: it is older than this \
                     prop3d; restart the pipeline with this version"
                ),
                Some(msg) => {
                    println!("swapped {msg}");
                    Ok(ExitCode::SUCCESS)
                }
                None => bail!("{}", answer.trim_start_matches("error ")),
            };
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    bail!("the supervisor did not answer within {} s", a.timeout_s)
}

/// Deserialises every section of the operator's own file, so that a key or value a stage would refuse is
/// reported with that file and its line (the stages read the re-serialised effective config, whose
/// lines are not the operator's). Only each section on its own: the checks across sections run on the
/// effective config, with the command line's overrides.
fn check_sections(file: &ConfigFile) -> anyhow::Result<()> {
    file.section::<PipelineSection>("pipeline")?;
    file.section::<prop3d_config::StagesSection>("stages")?;
    file.section::<prop3d_source::SourceConfig>("source")?;
    file.section::<prop3d_sink::SinkConfig>("sink")?;
    prop3d_pipeline::config::Sections::from_file(file, None)?;
    Ok(())
}

pub fn run(a: &RunArgs) -> anyhow::Result<ExitCode> {
    if let Some(path) = &a.config {
        check_sections(&ConfigFile::read(path)?)?;
    }
    let (table, base) = effective_config(a)?;
    let text = toml::to_string(&table).context("writing the effective config")?;
    let shown = a
        .config
        .clone()
        .unwrap_or_else(|| PathBuf::from("<embedded default>"));
    // Validate against the user's file name, so errors name it, before anything in a run directory is
    // touched.
    let user_view = ConfigFile::parse(&shown, &text)?;
    let pipeline = validate(&user_view)?;
    let runs: prop3d_config::StagesSection = user_view.section("stages")?;
    if let (Some((name, _)), Some(path)) = (runs.iter().find(|(_, r)| r.exec.is_some()), &a.config)
    {
        // The file names a command to run: only if no other user can have written it.
        check_private(path, &format!("[stages.{name}] exec"))?;
    }
    if let Some(path) = &a.config
        && pipeline.stages.iter().any(|s| s == "scoring")
        && user_view
            .section::<prop3d_scoring::daemon::ScoringSection>("scoring")?
            .ort_library
            .is_some()
    {
        // The library is code the scoring stage loads: the same rule as for a command.
        check_private(path, "[scoring] ort_library")?;
    }
    let prefix = a
        .bus_prefix
        .clone()
        .or_else(|| pipeline.bus_prefix.clone())
        .or_else(|| std::env::var(prop3d_bus::PREFIX_ENV).ok())
        .unwrap_or_default();
    let dir = run_dir(&prefix);
    prop3d_config::rundir::ensure(&dir)?;
    if let Some(pid) = crate::status::running_supervisor(&dir) {
        bail!(
            "a pipeline with bus prefix {prefix:?} is already running (supervisor pid {pid}, {}); stop \
             it or choose another --bus-prefix",
            dir.join("status.json").display()
        );
    }
    // A new run: the source starts at its first sample and the ledger is empty. (Restarts of stages
    // within this run keep these files, so nothing is replayed twice or counted twice.)
    for f in prop3d_config::RUN_STATE_FILES {
        match std::fs::remove_file(dir.join(f)) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => bail!("{}: cannot reset the run state: {e}", dir.join(f).display()),
        }
    }
    let trace = a
        .trace
        .as_deref()
        .map(|out| crate::trace::Trace::start(&dir, out))
        .transpose()?;
    let config_path = dir.join("pipeline.toml");
    prop3d_config::rundir::write_file(&dir, "pipeline.toml", text.as_bytes(), 0o640)
        .with_context(|| format!("writing {}", config_path.display()))?;

    let bus = Bus::with_prefix("prop3d-supervisor", &prefix)?;
    let cleaned = bus.cleanup_dead_nodes();
    if cleaned > 0 {
        tracing::info!(
            cleaned,
            "removed the resources of dead processes from an earlier run"
        );
    }
    let telemetry = bus.subscriber(TELEMETRY)?;
    let mut latest: BTreeMap<u32, StageStats> = BTreeMap::new();
    let backoff0 = Duration::from_millis(pipeline.restart_backoff_ms.max(10));
    let backoff_max = Duration::from_millis(pipeline.restart_max_backoff_ms.max(10));
    let ready_timeout = Duration::from_secs_f64(pipeline.ready_timeout_s.max(0.1));
    let mut stages: Vec<Stage> = pipeline
        .stages
        .iter()
        .map(|name| Stage {
            name: name.clone(),
            launch: Launch {
                config: config_path.clone(),
                exec: runs
                    .get(name)
                    .and_then(|r| r.exec.clone())
                    .map(|command| Exec {
                        command,
                        dir: base.clone(),
                    }),
            },
            child: None,
            started: Instant::now(),
            restarts: 0,
            backoff: backoff0,
            restart_at: None,
            finished: false,
            last_exit: None,
            stats: None,
        })
        .collect();
    tracing::info!(
        pipeline = %pipeline.name,
        mode = ?pipeline.mode,
        stages = ?pipeline.stages,
        config = %config_path.display(),
        "starting"
    );

    describe_partial(&pipeline.stages, &prefix);
    // Subscribed before any stage publishes, stopped after the last one stopped.
    let recorder = a
        .output_mcap
        .as_deref()
        .map(|out| crate::record::Background::start(out, &prefix))
        .transpose()?;
    // `[sink] viz`: the painter, started before the stages so that it subscribes before any frame.
    let mut painter = start_painter(&user_view, &pipeline, &config_path, &prefix)?;
    // Downstream first.
    let start_result = (|| -> anyhow::Result<()> {
        for k in (0..stages.len()).rev() {
            let child = spawn(&stages[k].name, &stages[k].launch, &prefix)?;
            stages[k].child = Some(child);
            stages[k].started = Instant::now();
            wait_ready(&mut stages[k], &telemetry, &mut latest, ready_timeout)?;
        }
        Ok(())
    })();
    if let Err(e) = start_result {
        for s in stages.iter_mut() {
            stop(s, Duration::from_secs(2));
        }
        if let Some(p) = painter.as_mut() {
            stop(p, Duration::from_secs(2));
        }
        bus.cleanup_dead_nodes();
        if let Some(r) = recorder {
            let _ = r.finish();
        }
        if prop3d_bus::shutdown_requested() {
            // A stop asked for while starting (Ctrl-C, `systemctl stop`) is a stop, not a failure: the
            // stages that were up are stopped, and nothing had been published yet.
            tracing::info!("stopped during start-up: {e:#}");
            return Ok(ExitCode::SUCCESS);
        }
        return Err(e);
    }
    tracing::info!("all stages ready");
    // A `Type=notify` unit (prop3d.service) is ready when the whole pipeline is.
    prop3d_stage::systemd::notify_ready();
    prop3d_stage::systemd::notify_status(&format!(
        "{} stages ready: {}",
        stages.len(),
        pipeline.stages.join(", ")
    ));

    let mut draining_since: Option<Instant> = None;
    let mut last_status = Instant::now() - Duration::from_secs(10);
    let drain_timeout = Duration::from_secs_f64(pipeline.drain_timeout_s.max(0.0));
    let mut last_progress = (0u64, Instant::now());
    let exit = prop3d_bus::wait_loop(&[telemetry.listener()], Duration::from_millis(100), |_| {
        absorb(&telemetry, &mut latest);
        let now = Instant::now();
        for s in stages.iter_mut() {
            if let Some(child) = s.child.as_mut() {
                if let Some(t) = latest.get(&child.id()) {
                    s.stats = Some(*t);
                }
                match child.try_wait() {
                    Ok(None) => {}
                    Ok(Some(st)) => {
                        s.child = None;
                        s.last_exit = Some(describe(st));
                        if s.name == "source" && st.success() {
                            tracing::info!("the source finished its replay; draining");
                            s.finished = true;
                            draining_since.get_or_insert(now);
                        } else if s.name == "sink" && st.success() {
                            tracing::info!("the sink finished");
                            draining_since.get_or_insert(now - drain_timeout);
                        } else {
                            let ran = s.started.elapsed();
                            s.backoff = if ran > Duration::from_secs(10) {
                                backoff0
                            } else {
                                (s.backoff * 2).min(backoff_max)
                            };
                            tracing::error!(
                                stage = %s.name,
                                status = %describe(st),
                                restart_in = ?s.backoff,
                                "stage died; restarting"
                            );
                            s.restart_at = Some(now + s.backoff);
                        }
                    }
                    Err(e) => tracing::warn!(stage = %s.name, "cannot poll the process: {e}"),
                }
            }
            if let Some(at) = s.restart_at
                && now >= at
                && draining_since.is_none()
            {
                bus.cleanup_dead_nodes();
                match spawn(&s.name, &s.launch, &prefix) {
                    Ok(child) => {
                        tracing::info!(stage = %s.name, pid = child.id(), "restarted");
                        s.child = Some(child);
                        s.started = now;
                        s.restarts += 1;
                        s.restart_at = None;
                    }
                    Err(e) => {
                        tracing::error!(stage = %s.name, "restart failed: {e:#}");
                        s.restart_at = Some(now + s.backoff);
                    }
                }
            }
        }
        if let Some(req) = take_swap_request(&dir) {
            let result = swap(
                &req,
                &pipeline,
                &mut stages,
                &config_path,
                &base,
                &prefix,
                &telemetry,
                &mut latest,
                ready_timeout,
            );
            let text = answer_text(&req, &result);
            if let Err(e) =
                prop3d_config::rundir::write_file(&dir, "swap.done", text.as_bytes(), 0o640)
            {
                tracing::warn!("cannot answer the swap request: {e}");
            }
        }
        if now - last_status > Duration::from_secs(1) {
            last_status = now;
            write_status(&dir, &pipeline, &prefix, &stages, &latest);
        }
        if let Some(since) = draining_since {
            // Done when the sink's ledger has accounted for every frame the source numbered (delivered
            // or reported dropped), or when nothing moved for a while (a frame lost in a crash is only
            // known lost when the sink stops).
            let ledger = stages
                .iter()
                .find(|s| s.name == "sink")
                .and_then(|s| s.stats)
                .map(|t| t.ledger)
                .unwrap_or_default();
            let attempted = stages
                .iter()
                .find(|s| s.name == "source")
                .and_then(|s| s.stats)
                .map_or(0, |t| t.frames_out + t.rejected);
            let published = attempted.max(ledger.published);
            let received = if ledger.in_flight == 0 && ledger.published >= attempted {
                published
            } else {
                ledger.published - ledger.in_flight
            };
            let progress: u64 = stages
                .iter()
                .filter_map(|s| s.stats)
                .map(|t| t.frames_in + t.frames_out + t.skipped + t.lost + t.rejected + t.errors)
                .sum();
            if progress != last_progress.0 {
                last_progress = (progress, now);
            }
            let slowest = stages
                .iter()
                .filter_map(|s| s.stats)
                .map(|t| Duration::from_nanos(t.busy_ns_max))
                .max()
                .unwrap_or_default();
            // Telemetry comes about once a second and not while a stage is inside a frame, which may take
            // `slowest` (or longer for a first frame, before any busy time was reported).
            // Without a sink here (a bridge half), the frames are accounted for elsewhere: done once
            // the stages are quiet.
            let has_sink = stages.iter().any(|s| s.name == "sink");
            let quiet = if has_sink {
                Duration::from_secs(10) + slowest * 3
            } else {
                Duration::from_secs(2) + slowest * 3
            };
            let idle = now - last_progress.1 >= quiet;
            if received >= published || idle || now - since >= drain_timeout {
                if received < published && !idle && has_sink {
                    tracing::warn!(published, received, "drain timed out");
                }
                return false;
            }
        }
        true
    })?;
    if exit == prop3d_bus::LoopExit::Signal {
        tracing::info!("stop requested");
    }
    prop3d_stage::systemd::notify_stopping();
    // Stop in pipeline order: the source first, then the rest once in-flight frames are through.
    if let Some(src) = stages.iter_mut().find(|s| s.name == "source") {
        stop(src, Duration::from_secs(5));
    }
    drain_in_flight(&telemetry, &mut latest, &stages, drain_timeout);
    for s in stages.iter_mut().filter(|s| s.name != "source") {
        stop(s, Duration::from_secs(5));
    }
    if let Some(p) = painter.as_mut() {
        stop(p, Duration::from_secs(5));
    }
    absorb(&telemetry, &mut latest);
    write_status(&dir, &pipeline, &prefix, &stages, &latest);
    let recorded = recorder.map(crate::record::Background::finish);
    bus.cleanup_dead_nodes();
    tracing::info!("pipeline stopped");
    crate::status::remove(&dir);
    if let Some(trace) = &trace {
        // Every stage has stopped and written its events: one file for Perfetto.
        tracing::info!("{}", trace.finish()?);
    }
    if let Some(Err(e)) = recorded {
        return Err(e);
    }
    if !stages.iter().any(|s| s.name == "sink") {
        return Ok(ExitCode::SUCCESS);
    }
    // The sink's last word (after its final accounting at stop), across its restarts.
    let ledger = latest
        .values()
        .filter(|t| t.stage == StageId::Sink as u32)
        .max_by_key(|t| t.updated_ns)
        .map(|t| t.ledger)
        .unwrap_or_default();
    Ok(run_exit_code(&ledger, exit == prop3d_bus::LoopExit::Signal))
}

/// The picture painter (`prop3d stage viz`, prop3d_sink::viz) when `[sink] viz` is set and the pipeline
/// has depth frames and detections to draw; it is no stage (not watched, not restarted, not in the
/// ledger), and stops after the stages.
fn start_painter(
    file: &ConfigFile,
    pipeline: &PipelineSection,
    config: &Path,
    prefix: &str,
) -> anyhow::Result<Option<Stage>> {
    let (sink, _) = prop3d_sink::resolve_config(file, &prop3d_sink::Overrides::default())?;
    let Some(dir) = sink.viz else {
        return Ok(None);
    };
    let has = |n: &str| pipeline.stages.iter().any(|s| s == n);
    if !(has("depth") && has("scoring")) {
        tracing::warn!(
            dir = %dir.display(),
            "[sink] viz: no per-frame pictures without depth and scoring stages (latency.png only)"
        );
        return Ok(None);
    }
    let launch = Launch {
        config: config.to_path_buf(),
        exec: None,
    };
    let child = spawn("viz", &launch, prefix)?;
    tracing::info!(pid = child.id(), dir = %dir.display(), "picture painter started");
    Ok(Some(Stage {
        name: "viz".into(),
        launch,
        child: Some(child),
        started: Instant::now(),
        restarts: 0,
        backoff: Duration::ZERO,
        restart_at: None,
        finished: false,
        last_exit: None,
        stats: None,
    }))
}

/// `prop3d run` fails when the run delivered nothing, or rejected every frame: a pipeline that cannot
/// work must not look like one that did.
fn run_exit_code(ledger: &prop3d_frames::LedgerCounts, interrupted: bool) -> ExitCode {
    if ledger.published > 0 && ledger.received == 0 {
        let why = if ledger.rejected == ledger.published {
            "every frame was rejected"
        } else {
            "no frame reached the sink"
        };
        tracing::error!(
            published = ledger.published,
            rejected = ledger.rejected,
            lost = ledger.lost,
            skipped = ledger.skipped,
            "{why}"
        );
        return ExitCode::FAILURE;
    }
    if ledger.published == 0 && !interrupted {
        tracing::error!("the source published no frame");
        return ExitCode::FAILURE;
    }
    ExitCode::SUCCESS
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        run: RunArgs,
    }

    /// Every path a stage reads is made absolute against the config file's folder in the effective
    /// config that the stages get (they run with another working directory's view of the file).
    #[test]
    fn the_effective_config_resolves_model_paths_against_the_config_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let cfg = dir.path().join("p.toml");
        std::fs::write(
            &cfg,
            "[pipeline]\nstages = [\"source\", \"sink\"]\n[source]\ndataset = \"data\"\n\
             [ground]\nmodel = \"m/road.json\"\n[proposals]\nmodel_dir = \"m\"\n\
             [scoring]\nmodel = \"/abs/s.onnx\"\n",
        )
        .expect("config");
        let cli = Cli::parse_from(["prop3d", "--config", cfg.to_str().expect("utf8")]);
        let (t, _) = effective_config(&cli.run).expect("effective");
        let get = |s: &str, k: &str| t[s][k].as_str().expect("string").to_string();
        let base = dir
            .path()
            .canonicalize()
            .unwrap_or(dir.path().to_path_buf());
        for (s, k, rel) in [
            ("source", "dataset", "data"),
            ("ground", "model", "m/road.json"),
            ("proposals", "model_dir", "m"),
        ] {
            let v = get(s, k);
            assert!(
                Path::new(&v).is_absolute() && v.ends_with(rel),
                "[{s}] {k} = {v}"
            );
            assert!(
                v.starts_with(&*base.to_string_lossy())
                    || v.starts_with(&*dir.path().to_string_lossy()),
                "{v}"
            );
        }
        assert_eq!(
            get("scoring", "model"),
            "/abs/s.onnx",
            "absolute paths stay"
        );
    }
}
