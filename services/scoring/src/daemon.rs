//! The `prop3d-scoring` daemon: pairs each `ProposalSet` with the `DepthFrame` of its frame id (which
//! carries the left image and the disparity map, wire v2), takes the `GroundPlane`s for RGB-HHA models
//! into a small ring keyed by frame id, and publishes a `DetectionSet` per proposal set, written into the
//! loaned sample. [`ScoringStage`] is a `prop3d_stage::Processor`: the stage runtime owns the loop.
//!
//! Model swaps: a `LOAD_MODEL` request on [`prop3d_bus::SCORING_CONTROL`] (`prop3d swap scoring --model
//! F`) or SIGHUP (re-read the config file) loads the new session on a background thread while the old one
//! keeps serving; the stage switches between two frames. A model that fails to load or breaks the contract
//! is refused (the reply and the log say why) and the old one stays.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, TryRecvError, channel};
use std::time::Duration;

use anyhow::Context;
use prop3d_bus::{
    Bus, DEPTH, DETECTIONS, GROUND, PROPOSALS, Received, SCORING_CONTROL, SCORING_CONTROL_REPLY,
    Sub, SubCounts, Topic,
};
use prop3d_config::StageArgs;
use prop3d_frames::{
    ControlHeader, ControlMsg, DepthFrame, DetectionHeader, DetectionSet, FrameHeader,
    GroundPlaneMsg, ProposalSet, StageId, now_ns,
};
use prop3d_stage::{Join, JoinSpec, Out, Setup};
use serde::Deserialize;

use crate::contract::Channels;
use crate::scorer::{FrameInput, Scorer, ScoringError, ScoringParams};

/// How long a proposal set waits for its depth frame (or the reverse) when the other topic is silent.
const JOIN_TIMEOUT: Duration = Duration::from_secs(1);
/// The shipped model file, under deploy/models.
pub const DEFAULT_MODEL: &str = "scoring-rgb-v1.backbone.onnx";

/// `[scoring]` of a pipeline TOML: the model and the stage's own keys, and the scorer's
/// [`ScoringParams`] (`upscale`, `top_n`, ... in the same section). An unknown key is an error naming it
/// (serde's `flatten` would pass it over silently, so the two parts are read one after the other).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(try_from = "toml::Table")]
pub struct ScoringSection {
    /// The ONNX model (default: deploy/models/scoring-rgb-v1.backbone.onnx of the installation, the split RGB
    /// network; the fused scoring-rgb-v1.onnx scores the same).
    pub model: Option<PathBuf>,
    /// The ONNX Runtime library (default: ORT_DYLIB_PATH, then the install locations).
    pub ort_library: Option<PathBuf>,
    /// Frames of left images (and depth) kept while their proposals are computed.
    pub ring: usize,
    pub params: ScoringParams,
}

impl TryFrom<toml::Table> for ScoringSection {
    type Error = String;

    fn try_from(mut t: toml::Table) -> Result<Self, String> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Own {
            model: Option<PathBuf>,
            ort_library: Option<PathBuf>,
            ring: Option<usize>,
        }
        let mut own = toml::Table::new();
        for key in ["model", "ort_library", "ring"] {
            if let Some(v) = t.remove(key) {
                own.insert(key.into(), v);
            }
        }
        let own: Own = toml::Value::Table(own)
            .try_into()
            .map_err(|e: toml::de::Error| e.message().to_string())?;
        let params: ScoringParams = toml::Value::Table(t)
            .try_into()
            .map_err(|e: toml::de::Error| e.message().to_string())?;
        Ok(Self {
            model: own.model,
            ort_library: own.ort_library,
            ring: own.ring.unwrap_or(Self::default().ring),
            params,
        })
    }
}

impl Default for ScoringSection {
    fn default() -> Self {
        Self {
            model: None,
            ort_library: None,
            ring: 8,
            params: ScoringParams::default(),
        }
    }
}

impl ScoringSection {
    /// The model file: `model`, else the shipped one ([`DEFAULT_MODEL`] found by the workspace's one
    /// model lookup, [`prop3d_config::models`]).
    pub fn model_path(&self) -> PathBuf {
        self.model
            .clone()
            .unwrap_or_else(|| prop3d_config::model_path(DEFAULT_MODEL))
    }
}

/// One frame's left image, copied out of shared memory.
#[derive(Debug)]
struct Ring<T> {
    slots: Vec<T>,
    next: usize,
}

impl<T: Default> Ring<T> {
    fn new(n: usize, init: impl Fn() -> T) -> Self {
        Self {
            slots: (0..n.max(1)).map(|_| init()).collect(),
            next: 0,
        }
    }

    fn put(&mut self) -> &mut T {
        let i = self.next;
        self.next = (self.next + 1) % self.slots.len();
        &mut self.slots[i]
    }
}

/// A background model load and where its answer goes.
struct PendingLoad {
    rx: Receiver<Result<Scorer, ScoringError>>,
    /// The control request to answer (None for a SIGHUP reload).
    request: Option<u64>,
    /// The settings the new scorer is built from: the stage's settings once it serves.
    section: ScoringSection,
}

/// Loads `section`'s model on a background thread.
fn start_load(section: ScoringSection, request: Option<u64>) -> PendingLoad {
    let (tx, rx) = channel();
    let (path, params, lib) = (
        section.model_path(),
        section.params.clone(),
        section.ort_library.clone(),
    );
    let spawned = std::thread::Builder::new()
        .name("scoring-load".into())
        .spawn(move || {
            let _ = tx.send(Scorer::load(&path, &params, lib.as_deref()));
        });
    // Without the thread the sender is gone: the next poll answers "the loader stopped".
    if let Err(e) = spawned {
        tracing::error!("cannot start the model loader: {e}");
    }
    PendingLoad {
        rx,
        request,
        section,
    }
}

/// Why a frame was dropped.
#[derive(Debug, thiserror::Error)]
pub enum Drop {
    #[error("depth frame: {0}")]
    Depth(#[from] prop3d_frames::WireError),
    #[error(
        "the depth frame carries no left image (LIDAR mode needs a pipeline whose source publishes it)"
    )]
    NoImage,
    #[error("{0}")]
    Score(#[from] ScoringError),
}

/// The scoring stage as the runtime runs it: the scorer, its side ports (ground planes for RGB-HHA
/// models, the control topic) and a model load in progress.
pub struct ScoringStage {
    scorer: Scorer,
    section: ScoringSection,
    config: Option<PathBuf>,
    ground_sub: Sub<GroundPlaneMsg>,
    control_sub: Sub<ControlMsg>,
    reply_pub: prop3d_bus::Pub<ControlMsg>,
    planes: Ring<(Option<u64>, [f32; 4])>,
    pending: Option<PendingLoad>,
    swaps: u64,
}

impl core::fmt::Debug for ScoringStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ScoringStage")
            .field("model", &self.scorer.path())
            .field("swaps", &self.swaps)
            .finish()
    }
}

impl ScoringStage {
    /// Loads the model and opens the side ports. `config` is the file SIGHUP re-reads (None: SIGHUP
    /// only reloads the current model file).
    pub fn new(bus: &Bus, section: &ScoringSection, config: Option<&Path>) -> anyhow::Result<Self> {
        let model = section.model_path();
        let scorer = Scorer::load(&model, &section.params, section.ort_library.as_deref())
            .with_context(|| format!("loading the scoring model {}", model.display()))?;
        Ok(Self {
            scorer,
            section: section.clone(),
            config: config.map(Path::to_path_buf),
            ground_sub: bus.subscriber(GROUND)?,
            control_sub: bus.subscriber(SCORING_CONTROL)?,
            reply_pub: bus.publisher(SCORING_CONTROL_REPLY, StageId::Scoring, 1024)?,
            planes: Ring::new(section.ring.max(2), Default::default),
            pending: None,
            swaps: 0,
        })
    }

    /// Planes that arrived, into the ring (their samples go back at once).
    fn take_planes(&mut self) {
        while let Ok(Some(r)) = self.ground_sub.receive() {
            if let Some(g) = r.payload().first() {
                *self.planes.put() = (
                    Some(r.frame().frame_id),
                    [g.normal[0], g.normal[1], g.normal[2], g.offset],
                );
            }
        }
    }

    /// A finished background load: switch between frames, answer the request.
    fn finish_load(&mut self) {
        let Some(p) = &self.pending else {
            return;
        };
        let result = match p.rx.try_recv() {
            Ok(r) => r,
            Err(TryRecvError::Empty) => return,
            Err(TryRecvError::Disconnected) => Err(ScoringError::Inference(
                "the model loader stopped without an answer".into(),
            )),
        };
        let (status, text) = match result {
            Ok(new) => {
                let msg = format!(
                    "scoring now serves {} ({}, {})",
                    new.path().display(),
                    new.info().channels.as_str(),
                    new.info().version
                );
                tracing::info!(old = %self.scorer.path().display(), "{msg}");
                self.section = p.section.clone();
                self.scorer = new;
                self.swaps += 1;
                (ControlMsg::OK, msg)
            }
            Err(e) => {
                let msg = format!(
                    "refused {}: {e}; still serving {}",
                    p.section.model_path().display(),
                    self.scorer.path().display()
                );
                tracing::error!("{msg}");
                (ControlMsg::REFUSED, msg)
            }
        };
        if let Some(id) = p.request {
            reply(&mut self.reply_pub, id, status, &text);
        }
        self.pending = None;
    }

    /// SIGHUP and control requests start a background load.
    fn take_requests(&mut self) {
        if prop3d_bus::take_reload_request() {
            match reload_section(self.config.as_deref()) {
                Ok(new) if self.pending.is_none() => {
                    tracing::info!(model = %new.model_path().display(), "SIGHUP: reloading");
                    self.pending = Some(start_load(new, None));
                }
                Ok(_) => tracing::warn!("SIGHUP ignored: a model load is in progress"),
                Err(e) => tracing::error!("SIGHUP: config not reloaded: {e:#}"),
            }
        }
        while let Ok(Some(r)) = self.control_sub.receive() {
            let h = *r.header();
            let id = h.frame.frame_id;
            if h.command != ControlMsg::LOAD_MODEL {
                continue;
            }
            if self.pending.is_some() {
                reply(
                    &mut self.reply_pub,
                    id,
                    ControlMsg::REFUSED,
                    "refused: another model load is in progress",
                );
                continue;
            }
            // Another model, the stage's other settings as they are.
            let new = ScoringSection {
                model: Some(PathBuf::from(ControlMsg::text(r.payload()))),
                ..self.section.clone()
            };
            tracing::info!(model = %new.model_path().display(), "swap requested");
            self.pending = Some(start_load(new, Some(id)));
        }
    }
}

impl prop3d_stage::Processor for ScoringStage {
    const STAGE: StageId = StageId::Scoring;
    const NAME: &'static str = "scoring";
    const TICK: Duration = Duration::from_millis(100);
    type Inputs = Join<ProposalSet, DepthFrame>;
    type Output = DetectionSet;
    type Error = Drop;

    fn output(&self) -> Topic<DetectionSet> {
        DETECTIONS
    }
    // The depth frame carries the left image and the disparity map (wire v2), so scoring pairs each
    // proposal set with the depth frame of its frame id: whatever rate the source runs at, the image is
    // the one depth chose. Depth frames come at most one depth-stage period ahead of their proposals, so
    // the join's few pending depth frames always hold it.
    fn inputs(&self) -> JoinSpec<ProposalSet, DepthFrame> {
        JoinSpec {
            a: PROPOSALS,
            b: DEPTH,
            timeout: JOIN_TIMEOUT,
        }
    }
    fn initial_len(&self) -> usize {
        self.section.params.max_detections.max(1)
    }
    fn tick(&mut self) {
        self.finish_load();
        self.take_requests();
        self.take_planes();
    }
    fn side_counts(&self) -> SubCounts {
        self.ground_sub.counts()
    }
    fn prepare(
        &mut self,
        _: &(Received<ProposalSet>, Received<DepthFrame>),
    ) -> Result<usize, Drop> {
        // The plane of this frame came before its proposals (proposals needed it).
        self.take_planes();
        // Loaned at the maximum: the count is known after NMS (wire v2, `len >= count`).
        Ok(self.scorer.max_output().max(1))
    }
    fn process(
        &mut self,
        (proposals, depth): &(Received<ProposalSet>, Received<DepthFrame>),
        out: Out<'_, DetectionSet>,
    ) -> Result<(), Drop> {
        let id = proposals.frame().frame_id;
        let view = DepthFrame::view(depth.header(), depth.payload())?;
        if view.image.is_empty() {
            return Err(Drop::NoImage);
        }
        let hha = self.scorer.info().channels == Channels::RgbHha;
        let plane = self
            .planes
            .slots
            .iter()
            .find(|p| p.0 == Some(id))
            .map(|p| p.1);
        let input = FrameInput::of_depth(&view, hha, plane);
        let s = self
            .scorer
            .score_into(&input, proposals.payload(), out.payload)?;
        tracing::debug!(
            frame = id,
            scored = s.scored,
            kept = s.kept,
            prep_ms = s.prep_ms,
            infer_ms = s.infer_ms,
            decode_ms = s.decode_ms,
            "scored"
        );
        *out.header = DetectionHeader {
            frame: out.header.frame,
            count: s.kept as u32,
            _reserved: 0,
        };
        Ok(())
    }
    fn describe(&self) -> String {
        format!(
            "model {}, {} {}, cuda {}, upscale {}, top_n {}",
            self.scorer.path().display(),
            self.scorer.info().channels.as_str(),
            self.scorer.info().version,
            self.scorer.uses_cuda(),
            self.section.params.upscale,
            self.section.params.top_n
        )
    }
    fn summary(&self) -> String {
        format!("swaps {}", self.swaps)
    }
}

impl prop3d_stage::FromConfig for ScoringStage {
    fn from_config(setup: &Setup<'_>) -> anyhow::Result<Self> {
        let section: ScoringSection = setup.file.section("scoring")?;
        Self::new(setup.bus, &section, setup.config_path)
    }
}

/// Runs the stage until SIGTERM/SIGINT.
pub fn run(args: &StageArgs) -> anyhow::Result<()> {
    prop3d_stage::run_node::<ScoringStage>(args)
}

/// The stage on an existing bus; `stop()` is polled after every wake-up (tests use it). `config` is the
/// file SIGHUP re-reads (None: SIGHUP only reloads the current model file).
pub fn run_on(
    bus: &Bus,
    section: &ScoringSection,
    instance: &str,
    config: Option<&Path>,
    stop: impl Fn() -> bool,
) -> anyhow::Result<()> {
    prop3d_stage::run(
        bus,
        ScoringStage::new(bus, section, config)?,
        instance,
        stop,
    )
}

fn reload_section(config: Option<&Path>) -> anyhow::Result<ScoringSection> {
    let Some(path) = config else {
        anyhow::bail!("the stage was started without --config");
    };
    let file = prop3d_config::ConfigFile::read(path)?;
    Ok(file.section("scoring")?)
}

fn reply(publisher: &mut prop3d_bus::Pub<ControlMsg>, id: u64, status: u32, text: &str) {
    let mut n = text.len().min(prop3d_frames::MAX_CONTROL_ARG as usize);
    while !text.is_char_boundary(n) {
        n -= 1;
    }
    let header = ControlHeader {
        frame: FrameHeader {
            frame_id: id,
            sensor_ts_ns: now_ns(),
            ..Default::default()
        },
        command: ControlMsg::REPLY,
        status,
        len: n as u32,
        _reserved: 0,
    };
    if let Err(e) = publisher.publish_copy(header, now_ns(), &text.as_bytes()[..n]) {
        tracing::error!("cannot answer control request {id}: {e}");
    }
}

/// `prop3d swap scoring --model F`: asks the running scoring stage to load `model` and waits for its
/// answer. Returns the stage's message, or an error with its reason (the old model keeps serving).
pub fn request_model_swap(bus: &Bus, model: &Path, timeout: Duration) -> anyhow::Result<String> {
    let model = model
        .canonicalize()
        .with_context(|| format!("model {}", model.display()))?;
    let text = model.to_string_lossy().into_owned();
    anyhow::ensure!(
        text.len() <= prop3d_frames::MAX_CONTROL_ARG as usize,
        "model path is longer than 4096 bytes"
    );
    let replies = bus.subscriber(SCORING_CONTROL_REPLY)?;
    let mut requests = bus.publisher(SCORING_CONTROL, StageId::Sink, 4096)?;
    let id = now_ns();
    let header = ControlHeader {
        frame: FrameHeader {
            frame_id: id,
            sensor_ts_ns: id,
            ..Default::default()
        },
        command: ControlMsg::LOAD_MODEL,
        status: ControlMsg::OK,
        len: text.len() as u32,
        _reserved: 0,
    };
    let reached = requests.publish_copy(header, id, text.as_bytes())?;
    anyhow::ensure!(reached > 0, "no scoring stage is running on this bus");
    let end = std::time::Instant::now() + timeout;
    while std::time::Instant::now() < end {
        while let Some(r) = replies.receive()? {
            if r.frame().frame_id != id {
                continue;
            }
            let msg = ControlMsg::text(r.payload()).to_string();
            return if r.header().status == ControlMsg::OK {
                Ok(msg)
            } else {
                Err(anyhow::anyhow!("{msg}"))
            };
        }
        if !prop3d_bus::sleep_unless_shutdown(Duration::from_millis(20)) {
            anyhow::bail!("interrupted");
        }
    }
    anyhow::bail!(
        "the scoring stage did not answer within {:.0} s",
        timeout.as_secs_f64()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use prop3d_config::ConfigFile;

    #[test]
    fn the_section_reads_its_own_and_the_scorer_keys_and_names_unknown_ones() {
        let path = Path::new("pipeline.toml");
        let f = ConfigFile::parse(
            path,
            "[scoring]\nmodel = \"m.onnx\"\nring = 4\nupscale = 1.5\ntop_n = 100\nbox2d = \"regressed\"\n",
        )
        .expect("parse");
        let s: ScoringSection = f.section("scoring").expect("section");
        assert_eq!(s.model.as_deref(), Some(Path::new("m.onnx")));
        assert_eq!((s.ring, s.params.top_n, s.params.upscale), (4, 100, 1.5));
        assert_eq!(s.params.box2d, crate::scorer::Box2dSource::Regressed);
        // Absent keys take the defaults.
        assert_eq!(s.params.nms_iou, ScoringParams::default().nms_iou);
        let f = ConfigFile::parse(path, "[scoring]\ntop_n = 100\nupscal = 2.0\n").expect("parse");
        let e = f
            .section::<ScoringSection>("scoring")
            .expect_err("unknown key");
        let msg = e.to_string();
        assert!(
            msg.contains("upscal") && msg.contains("pipeline.toml"),
            "{msg}"
        );
        let f = ConfigFile::parse(path, "[scoring]\ntop_n = \"many\"\n").expect("parse");
        let e = f
            .section::<ScoringSection>("scoring")
            .expect_err("bad type");
        assert!(
            e.to_string().contains("top_n") || e.to_string().contains("many"),
            "{e}"
        );
    }
}
