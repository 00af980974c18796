//! The `prop3d-scoring` daemon: subscribes to `StereoFrame` (the left image), `ProposalSet` and, for
//! RGB-HHA models, `DepthFrame` and `GroundPlane`; publishes a `DetectionSet` per proposal set.
//!
//! The left image arrives long before the proposals of its frame (depth, ground and proposals run in
//! between), so it is copied into a small ring of preallocated slots keyed by frame id and the sample
//! goes back at once (a subscriber may hold only a few samples). Disparity and planes are kept the same
//! way when the model needs them.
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
    Bus, DEPTH, DETECTIONS, GROUND, Join2, PROPOSALS, SCORING_CONTROL, SCORING_CONTROL_REPLY,
    StatsReporter, Wake, wait_loop,
};
use prop3d_config::StageArgs;
use prop3d_frames::{
    ControlHeader, ControlMsg, DepthFrame, Detection, DetectionHeader, FrameHeader, PixelFormat,
    ProposalSet, StageId, now_ns,
};
use serde::Deserialize;

use crate::contract::Channels;
use crate::scorer::{FrameInput, Scorer, ScoringError, ScoringParams};

/// At most one warning per this many dropped frames.
use prop3d_bus::WARN_EVERY;
/// How long a proposal set waits for its depth frame (or the reverse) when the other topic is silent.
const JOIN_TIMEOUT_NS: u64 = 1_000_000_000;
/// The shipped model file, under deploy/models.
pub const DEFAULT_MODEL: &str = "scoring-rgb-v1.onnx";

/// `[scoring]` of a pipeline TOML: the model and the stage's own keys, and the scorer's
/// [`ScoringParams`] (`upscale`, `top_n`, ... in the same section). An unknown key is an error naming it
/// (serde's `flatten` would pass it over silently, so the two parts are read one after the other).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(try_from = "toml::Table")]
pub struct ScoringSection {
    /// The ONNX model (default: deploy/models/scoring-rgb-v1.onnx of the installation).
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

/// Runs the stage until SIGTERM/SIGINT.
pub fn run(args: &StageArgs) -> anyhow::Result<()> {
    let file = args.config_file()?;
    let section: ScoringSection = file.section("scoring")?;
    let bus = Bus::with_prefix("prop3d-scoring", &args.prefix())?;
    let config_path = args.config.clone();
    run_on(
        &bus,
        &section,
        args.instance.as_deref().unwrap_or("scoring"),
        config_path.as_deref(),
        || false,
    )
}

/// The loop on an existing bus; `stop()` is polled after every wake-up (tests use it). `config` is the
/// file SIGHUP re-reads (None: SIGHUP only reloads the current model file).
pub fn run_on(
    bus: &Bus,
    section: &ScoringSection,
    instance: &str,
    config: Option<&Path>,
    stop: impl Fn() -> bool,
) -> anyhow::Result<()> {
    prop3d_bus::install_signal_handlers();
    let model = section.model_path();
    let mut scorer = Scorer::load(
        &model,
        &section.params.clone(),
        section.ort_library.as_deref(),
    )
    .with_context(|| format!("loading the scoring model {}", model.display()))?;
    let mut section = section.clone();
    // The depth frame carries the left image and the disparity map (wire v2), so scoring pairs each
    // proposal set with the depth frame of its frame id: whatever rate the source runs at, the image is
    // the one depth chose. Depth frames come at most one depth-stage period ahead of their proposals, so
    // the join's few pending depth frames always hold it.
    let proposals_sub = bus.subscriber(PROPOSALS)?;
    let depth_sub = bus.subscriber(DEPTH)?;
    let ground_sub = bus.subscriber(GROUND)?;
    let control_sub = bus.subscriber(SCORING_CONTROL)?;
    let mut reply_pub = bus.publisher(SCORING_CONTROL_REPLY, StageId::Scoring, 1024)?;
    let max_out = section.params.max_detections.max(1);
    let mut publisher = bus.publisher(DETECTIONS, StageId::Scoring, max_out)?;
    let mut stats = StatsReporter::new(bus, StageId::Scoring, instance)?;
    let ring = section.ring.max(2);
    let mut join =
        Join2::<DepthFrame, ProposalSet>::new(prop3d_bus::qos::JOIN_MAX_PENDING, JOIN_TIMEOUT_NS);
    let mut planes: Ring<(Option<u64>, [f32; 4])> = Ring::new(ring, Default::default);
    let mut dets: Vec<Detection> = Vec::with_capacity(16384);
    let mut pending: Option<PendingLoad> = None;
    let mut rejected = 0u64;
    let mut swaps = 0u64;
    tracing::info!(
        model = %scorer.path().display(),
        channels = scorer.info().channels.as_str(),
        version = %scorer.info().version,
        cuda = scorer.uses_cuda(),
        upscale = section.params.upscale,
        top_n = section.params.top_n,
        "scoring ready"
    );
    let listeners = [
        proposals_sub.listener(),
        depth_sub.listener(),
        ground_sub.listener(),
        control_sub.listener(),
    ];
    let exit = wait_loop(&listeners, Duration::from_millis(100), |wake| {
        // A finished background load: switch between frames, answer the request.
        if let Some(p) = &pending {
            let done = match p.rx.try_recv() {
                Ok(r) => Some(r),
                Err(TryRecvError::Empty) => None,
                Err(TryRecvError::Disconnected) => Some(Err(ScoringError::Inference(
                    "the model loader stopped without an answer".into(),
                ))),
            };
            if let Some(result) = done {
                let (status, text) = match result {
                    Ok(new) => {
                        let msg = format!(
                            "scoring now serves {} ({}, {})",
                            new.path().display(),
                            new.info().channels.as_str(),
                            new.info().version
                        );
                        tracing::info!(old = %scorer.path().display(), "{msg}");
                        section = p.section.clone();
                        scorer = new;
                        swaps += 1;
                        (ControlMsg::OK, msg)
                    }
                    Err(e) => {
                        let msg = format!(
                            "refused {}: {e}; still serving {}",
                            p.section.model_path().display(),
                            scorer.path().display()
                        );
                        tracing::error!("{msg}");
                        (ControlMsg::REFUSED, msg)
                    }
                };
                if let Some(id) = p.request {
                    reply(&mut reply_pub, id, status, &text);
                }
                pending = None;
            }
        }
        if prop3d_bus::take_reload_request() {
            match reload_section(config) {
                Ok(new) if pending.is_none() => {
                    tracing::info!(model = %new.model_path().display(), "SIGHUP: reloading");
                    pending = Some(start_load(new, None));
                }
                Ok(_) => tracing::warn!("SIGHUP ignored: a model load is in progress"),
                Err(e) => tracing::error!("SIGHUP: config not reloaded: {e:#}"),
            }
        }
        if wake == Wake::Data {
            while let Ok(Some(r)) = control_sub.receive() {
                let h = *r.header();
                let id = h.frame.frame_id;
                if h.command != ControlMsg::LOAD_MODEL {
                    continue;
                }
                if pending.is_some() {
                    reply(
                        &mut reply_pub,
                        id,
                        ControlMsg::REFUSED,
                        "refused: another model load is in progress",
                    );
                    continue;
                }
                // Another model, the stage's other settings as they are.
                let new = ScoringSection {
                    model: Some(PathBuf::from(ControlMsg::text(r.payload()))),
                    ..section.clone()
                };
                tracing::info!(model = %new.model_path().display(), "swap requested");
                pending = Some(start_load(new, Some(id)));
            }
            // Left images: copy into the ring, release the sample.
            while let Ok(Some(r)) = ground_sub.receive() {
                if let Some(g) = r.payload().first() {
                    *planes.put() = (
                        Some(r.frame().frame_id),
                        [g.normal[0], g.normal[1], g.normal[2], g.offset],
                    );
                }
            }
            loop {
                let (rd, r) = match join.poll(&depth_sub, &proposals_sub) {
                    Ok(Some(pair)) => pair,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::error!("receive: {e}");
                        break;
                    }
                };
                // What the join dropped goes to the ledger before the frame's work.
                stats.flush_ledger();
                let t0 = now_ns();
                let mut frame = *r.frame();
                let id = frame.frame_id;
                let depth = match DepthFrame::view(rd.header(), rd.payload()) {
                    Ok(v) if !v.image.is_empty() => v,
                    Ok(_) => {
                        rejected += 1;
                        proposals_sub.reject(&frame);
                        if rejected % WARN_EVERY == 1 {
                            tracing::warn!(
                                rejected,
                                frame = id,
                                "dropped: the depth frame carries no left image (LIDAR mode needs \
                                 a pipeline whose source publishes it)"
                            );
                        }
                        continue;
                    }
                    Err(e) => {
                        rejected += 1;
                        proposals_sub.reject(&frame);
                        if rejected % WARN_EVERY == 1 {
                            tracing::warn!(rejected, frame = id, "dropped: {e}");
                        }
                        continue;
                    }
                };
                let hha = scorer.info().channels == Channels::RgbHha;
                let h = depth.header;
                let channels =
                    PixelFormat::from_u32(h.image_format).map_or(0, PixelFormat::channels);
                let plane = planes.slots.iter().find(|p| p.0 == Some(id)).map(|p| p.1);
                let input = FrameInput {
                    pixels: depth.image,
                    width: h.image_width,
                    height: h.image_height,
                    channels,
                    calib: &h.calib,
                    disparity: (hha && !depth.disparity.is_empty()).then_some(depth.disparity),
                    plane,
                };
                match scorer.score(&input, r.payload(), &mut dets) {
                    Ok(s) => {
                        tracing::debug!(
                            frame = id,
                            scored = s.scored,
                            kept = s.kept,
                            prep_ms = s.prep_ms,
                            infer_ms = s.infer_ms,
                            decode_ms = s.decode_ms,
                            "scored"
                        );
                        frame.merge_stamps(rd.frame());
                        publish(&mut publisher, frame, r.received_ns, &dets);
                        stats.record_busy(now_ns().saturating_sub(t0));
                    }
                    Err(e) => {
                        rejected += 1;
                        proposals_sub.reject(&frame);
                        if rejected % WARN_EVERY == 1 {
                            tracing::warn!(rejected, frame = id, "dropped: {e}");
                        }
                    }
                }
            }
        }
        let counts = [
            proposals_sub.counts(),
            depth_sub.counts(),
            ground_sub.counts(),
        ];
        stats.update(&counts, rejected, publisher.sent());
        !stop()
    })?;
    stats.maybe_publish(true);
    tracing::info!(
        ?exit,
        frames = publisher.sent(),
        rejected,
        swaps,
        "scoring stopped"
    );
    Ok(())
}

fn reload_section(config: Option<&Path>) -> anyhow::Result<ScoringSection> {
    let Some(path) = config else {
        anyhow::bail!("the stage was started without --config");
    };
    let file = prop3d_config::ConfigFile::read(path)?;
    Ok(file.section("scoring")?)
}

fn publish(
    publisher: &mut prop3d_bus::Pub<prop3d_frames::DetectionSet>,
    frame: FrameHeader,
    received_ns: u64,
    dets: &[Detection],
) {
    let header = DetectionHeader {
        frame,
        count: dets.len() as u32,
        _reserved: 0,
    };
    // One copy, from the scorer's buffer into the loaned shared memory.
    if let Err(e) = publisher.publish_copy(header, received_ns, dets) {
        prop3d_bus::ledger::report_rejected(&frame);
        tracing::error!(frame = frame.frame_id, "publish failed: {e}");
    }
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
