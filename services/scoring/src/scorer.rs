//! The scorer: one ONNX Runtime session and the buffers of one frame.
//!
//! Per frame: pick the top N proposals, convert their projected 2D boxes (and 1.5x context boxes) to the
//! upscaled image, upscale the left image (and, for RGB-HHA models, the disparity), run the network,
//! decode the class deltas into 3D boxes and the orientation into alpha and rotation_y, and apply
//! per-class NMS. Buffers are sized in [`Scorer::load`] and reused; ONNX Runtime allocates its own
//! output tensors inside `run`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;
use prop3d_frames::{Calib, Detection, ObjectClass, Proposal};
use prop3d_geometry::{Box3d, Calibration};
use serde::Deserialize;

use crate::boxes::{KittiBox, context_box, decode, nms_per_class, select_top};
use crate::contract::{self, Channels, ContractError, ModelInfo, N_CLASSES, N_DELTAS};
use crate::image::Resampler;
use crate::roi_align::{RoiAlign, RoiAlignSpec};
use crate::runtime::{self, RuntimeError, SessionOptions};

/// The context box is the proposal box grown by this factor (segDeepM, paper Sec. 4.1).
pub const CONTEXT_FACTOR: f32 = 1.5;

/// Which 2D box a detection reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Box2dSource {
    /// The scored proposal's own projected box (the RoI): the network has no 2D regression head.
    Proposal,
    /// The projection of the regressed 3D box: depth errors of the 3D regression scale the 2D box.
    Regressed,
}

/// Scoring settings (`[scoring]` of a pipeline TOML, less the model path).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScoringParams {
    /// Bilinear upscale factor of the left image (the paper: 3.5; speed grows with its square).
    pub upscale: f32,
    /// Proposals the network scores per frame (shared equally between the class groups).
    pub top_n: usize,
    /// Detections scoring below this are dropped before NMS.
    pub score_threshold: f32,
    /// Per-class NMS threshold on the 2D boxes.
    pub nms_iou: f32,
    /// Most detections published per frame.
    pub max_detections: usize,
    /// ONNX Runtime intra-op threads.
    pub threads: usize,
    /// Use the CUDA execution provider when the library offers it.
    pub cuda: bool,
    /// Let ONNX Runtime's idle workers spin between operators (faster alone, slower beside other stages).
    pub spin: bool,
    /// The 2D box of a detection (used by per-class NMS and the KITTI 2D metrics).
    pub box2d: Box2dSource,
    /// Run the network on the band of rows the frame's boxes need, not the whole image: from the
    /// highest to the lowest box (context boxes included), grown by `row_band_margin`, its top on the
    /// backbone's stride grid so that the feature grid stays where it was. The sky above the highest
    /// box and the bonnet below the lowest cost nothing then.
    pub row_band: bool,
    /// Source pixels kept above and below the boxes in the band (the features near a cut edge see zero
    /// padding instead of the image).
    pub row_band_margin: f32,
}

impl Default for ScoringParams {
    fn default() -> Self {
        Self {
            upscale: 1.0,
            top_n: 300,
            score_threshold: 0.05,
            nms_iou: 0.5,
            max_detections: 100,
            threads: 2,
            cuda: true,
            spin: false,
            box2d: Box2dSource::Proposal,
            row_band: true,
            row_band_margin: 32.0,
        }
    }
}

impl ScoringParams {
    /// Checks the values, naming the key at fault.
    pub fn validate(&self) -> Result<(), ScoringError> {
        let bad = |key: &'static str, reason: &'static str| ScoringError::Config { key, reason };
        if !(self.upscale.is_finite() && (0.25..=4.0).contains(&self.upscale)) {
            return Err(bad("upscale", "must be in 0.25..=4.0"));
        }
        if self.top_n == 0 || self.top_n > 16384 {
            return Err(bad("top_n", "must be in 1..=16384"));
        }
        if !(0.0..=1.0).contains(&self.score_threshold) {
            return Err(bad("score_threshold", "must be in 0..=1"));
        }
        if !(0.0..=1.0).contains(&self.nms_iou) {
            return Err(bad("nms_iou", "must be in 0..=1"));
        }
        if self.max_detections == 0 || self.max_detections > 16384 {
            return Err(bad("max_detections", "must be in 1..=16384"));
        }
        if !(self.row_band_margin.is_finite() && (0.0..=4096.0).contains(&self.row_band_margin)) {
            return Err(bad(
                "row_band_margin",
                "must be in 0..=4096 (source pixels)",
            ));
        }
        Ok(())
    }
}

/// Errors of the scorer.
#[derive(Debug, thiserror::Error)]
pub enum ScoringError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("model {path}: {source}")]
    Contract {
        path: PathBuf,
        #[source]
        source: ContractError,
    },
    #[error("[scoring] {key}: {reason}")]
    Config {
        key: &'static str,
        reason: &'static str,
    },
    #[error("frame: {field}: {reason}")]
    BadFrame { field: &'static str, reason: String },
    #[error("inference: {0}")]
    Inference(String),
}

/// What one frame provides besides its proposals.
#[derive(Debug, Clone, Copy)]
pub struct FrameInput<'a> {
    /// The left image, interleaved 8-bit, `channels` (1 or 3) per pixel.
    pub pixels: &'a [u8],
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    pub calib: &'a Calib,
    /// Disparity (source pixels, 0 = none), `width * height`, for RGB-HHA models.
    pub disparity: Option<&'a [f32]>,
    /// The road plane a, b, c, d (normal up), for RGB-HHA models.
    pub plane: Option<[f32; 4]>,
    /// LIDAR points in rectified camera coordinates (x, y, z, intensity: 4 floats each). With no
    /// `disparity` (LIDAR mode), an RGB-HHA model gets their sparse disparity instead of zeros:
    /// fx * baseline / z at the pixel each projects to, the nearest point per pixel, the encoding its
    /// training saw (train/dataset.py `lidar_disparity`).
    pub lidar_points: Option<&'a [f32]>,
}

impl<'a> FrameInput<'a> {
    /// The scoring input of a depth frame as the scoring daemon and the offline pipeline build it: the
    /// frame's left image and calibration; for an RGB-HHA model (`hha`) its disparity map, or its LIDAR
    /// points when it has no map.
    pub fn of_depth(
        view: &prop3d_frames::DepthView<'a>,
        hha: bool,
        plane: Option<[f32; 4]>,
    ) -> Self {
        let h = view.header;
        let channels =
            prop3d_frames::PixelFormat::from_u32(h.image_format).map_or(0, |f| f.channels());
        let has_map = !view.disparity.is_empty();
        Self {
            pixels: view.image,
            width: h.image_width,
            height: h.image_height,
            channels,
            calib: &h.calib,
            disparity: (hha && has_map).then_some(view.disparity),
            plane,
            lidar_points: (hha && !has_map && !view.lidar_points.is_empty())
                .then_some(view.lidar_points),
        }
    }
}

/// Writes into `out` (`w * h`, zeroed first) the sparse disparity of `points` (rectified camera
/// coordinates, 4 floats each): each point in front of the camera (z > 1 m, as in training) projects
/// through `p2` (3x4, row-major) to the nearest pixel, which takes `fx_baseline / z`; where several
/// points fall on one pixel the nearest (largest disparity) wins. Allocates only when `w * h` grows.
pub fn lidar_disparity_into(
    points: &[f32],
    p2: &[f64; 12],
    fx_baseline: f32,
    w: usize,
    h: usize,
    out: &mut Vec<f32>,
) {
    out.clear();
    out.resize(w * h, 0.0);
    for p in points.chunks_exact(4) {
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        if z.is_nan() || z <= 1.0 || !x.is_finite() || !y.is_finite() {
            continue;
        }
        let pw = p2[8] * x + p2[9] * y + p2[10] * z + p2[11];
        if pw.is_nan() || pw <= 0.0 {
            continue;
        }
        let u = ((p2[0] * x + p2[1] * y + p2[2] * z + p2[3]) / pw).round();
        let v = ((p2[4] * x + p2[5] * y + p2[6] * z + p2[7]) / pw).round();
        if u.is_nan() || v.is_nan() || u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
            continue;
        }
        let d = fx_baseline / z as f32;
        let px = &mut out[v as usize * w + u as usize];
        if d > *px {
            *px = d;
        }
    }
}

/// The band of rows `(top, height)` of an `oh`-row image that holds every box (`x1 y1 x2 y2`) of
/// `rois` and `context` grown by `margin`, its top a multiple of `stride`; at least two strides high.
fn row_band(
    rois: &[f32],
    context: &[f32],
    margin: f32,
    stride: usize,
    oh: usize,
) -> (usize, usize) {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for b in rois.chunks_exact(4).chain(context.chunks_exact(4)) {
        lo = lo.min(b[1]);
        hi = hi.max(b[3]);
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return (0, oh);
    }
    let mut top = ((lo - margin).max(0.0) as usize / stride * stride).min(oh);
    let mut bottom = ((hi + margin).ceil().max(0.0) as usize).min(oh);
    let min_h = (2 * stride).min(oh);
    if bottom < top + min_h {
        bottom = (top + min_h).min(oh);
        if bottom < top + min_h {
            top = (bottom - min_h) / stride * stride;
        }
    }
    (top, bottom - top)
}

/// Loads the head a backbone names, from the backbone's directory, after checking its sha256.
fn load_head(
    env: &ort::environment::Environment,
    backbone: &Path,
    si: &contract::SplitInfo,
    opts: SessionOptions,
) -> Result<SplitHead, ScoringError> {
    use sha2::Digest;
    let path = backbone.parent().unwrap_or(Path::new(".")).join(&si.head);
    let model_err = |reason: String| {
        ScoringError::Runtime(RuntimeError::Model {
            path: path.clone(),
            reason,
        })
    };
    let bytes = std::fs::read(&path).map_err(|e| {
        model_err(format!(
            "the head that {} names (`prop3d.head`): {e}",
            backbone.display()
        ))
    })?;
    let sha = format!("{:x}", sha2::Sha256::digest(&bytes));
    if sha != si.head_sha256 {
        return Err(model_err(format!(
            "sha256 {sha}, but its backbone {} was split with the head of sha256 {} \
             (`prop3d.head_sha256`): the two files do not belong together",
            backbone.display(),
            si.head_sha256
        )));
    }
    let (session, _) = runtime::build_session_from_memory(env, &path, &bytes, opts)?;
    let order = contract::check_head(&session).map_err(|source| ScoringError::Contract {
        path: path.clone(),
        source,
    })?;
    Ok(SplitHead {
        session,
        path,
        order,
        spec: si.roi_align,
        pool: RoiAlign::default(),
        pooled: Vec::new(),
        context_pooled: Vec::new(),
    })
}

/// Timings of one frame (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ScoreStats {
    pub scored: usize,
    pub kept: usize,
    /// Rows of the network's input (the upscaled height, or the row band).
    pub rows: usize,
    pub prep_ms: f64,
    pub infer_ms: f64,
    pub decode_ms: f64,
}

/// One loaded model and its per-frame buffers.
#[derive(Debug)]
pub struct Scorer {
    session: Session,
    info: ModelInfo,
    /// Position in the session's inputs of image, rois, context_rois (and disparity, camera, plane):
    /// the inputs go in positionally, without a per-frame list of names.
    order: [usize; 6],
    /// A split model: its head session and the pooling between the two (`session` is the backbone).
    split: Option<SplitHead>,
    path: PathBuf,
    cuda: bool,
    params: ScoringParams,
    resampler: Resampler,
    /// LIDAR mode, RGB-HHA: the sparse disparity of the frame's points at source resolution.
    lidar_disp: Vec<f32>,
    selected: Vec<usize>,
    rois: Vec<f32>,
    context: Vec<f32>,
    candidates: Vec<Detection>,
    /// The network outputs of the last frame: [N, 4], [N, 4, 6], [N, 4, 2].
    probs: Vec<f32>,
    deltas: Vec<f32>,
    orient: Vec<f32>,
}

/// The second half of a split model (`MODEL_CONTRACT.md`, "Split models").
#[derive(Debug)]
struct SplitHead {
    session: Session,
    path: PathBuf,
    /// Positions of `pooled` and `context_pooled` in the head's inputs.
    order: [usize; 2],
    spec: RoiAlignSpec,
    pool: RoiAlign,
    /// [N, C, out_h, out_w] of the proposal boxes and of the context boxes.
    pooled: Vec<f32>,
    context_pooled: Vec<f32>,
}

/// The raw network outputs of the last scored frame, row r for the r-th selected proposal.
#[derive(Debug, Clone, Copy)]
pub struct RawOutputs<'a> {
    /// Indices into the frame's proposals, in row order.
    pub selected: &'a [usize],
    pub cls_prob: &'a [f32],
    pub box_deltas: &'a [f32],
    pub orientation: &'a [f32],
}

impl Scorer {
    /// Loads ONNX Runtime if needed (`ort_library`, else the default locations), builds the session and
    /// checks the model contract. Nothing of a model that fails here is kept.
    pub fn load(
        model: &Path,
        params: &ScoringParams,
        ort_library: Option<&Path>,
    ) -> Result<Self, ScoringError> {
        params.validate()?;
        let env = runtime::environment(ort_library)?;
        let opts = SessionOptions {
            threads: params.threads,
            cuda: params.cuda,
            spin: params.spin,
        };
        let (session, cuda) = runtime::build_session(env, model, opts)?;
        let info = contract::check(&session).map_err(|source| ScoringError::Contract {
            path: model.to_path_buf(),
            source,
        })?;
        let order =
            contract::input_order(&session, &info).map_err(|source| ScoringError::Contract {
                path: model.to_path_buf(),
                source,
            })?;
        let split = match &info.split {
            Some(si) => Some(load_head(env, model, si, opts)?),
            None => None,
        };
        let n = params.top_n;
        let mut scorer = Self {
            session,
            info,
            order,
            split,
            path: model.to_path_buf(),
            cuda,
            params: params.clone(),
            resampler: Resampler::default(),
            lidar_disp: Vec::new(),
            selected: Vec::with_capacity(n + 16),
            rois: Vec::with_capacity(4 * n),
            context: Vec::with_capacity(4 * n),
            candidates: Vec::with_capacity(N_CLASSES * n),
            probs: Vec::with_capacity(N_CLASSES * n),
            deltas: Vec::with_capacity(N_CLASSES * N_DELTAS * n),
            orient: Vec::with_capacity(N_CLASSES * 2 * n),
        };
        scorer.warm_up()?;
        Ok(scorer)
    }

    /// One run on a blank KITTI-sized frame with `top_n` boxes, so that ONNX Runtime sizes its arenas
    /// and kernels before the first real frame (and, on a swap, before the switch). A model that cannot
    /// run the contract's inputs is refused here.
    fn warm_up(&mut self) -> Result<(), ScoringError> {
        let (w, h) = (1242u32, 375u32);
        let pixels = vec![128u8; (w * h * 3) as usize];
        let calib = Calib {
            p2: prop3d_frames::KITTI_2011_09_26_P2,
            p3: prop3d_frames::KITTI_2011_09_26_P3,
            r0_rect: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            tr_velo_to_cam: [0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        };
        let disparity = vec![0.0f32; (w * h) as usize];
        let n = self.params.top_n.min(16384);
        let proposals: Vec<Proposal> = (0..n)
            .map(|i| {
                let x = (i % 40) as f32 * 30.0;
                Proposal {
                    location: [0.0, 1.65, 20.0],
                    size: [1.5, 1.6, 3.9],
                    bbox2d: [x, 150.0, x + 60.0, 220.0],
                    ..Default::default()
                }
            })
            .collect();
        let frame = FrameInput {
            pixels: &pixels,
            width: w,
            height: h,
            channels: 3,
            calib: &calib,
            disparity: Some(&disparity),
            plane: None,
            lidar_points: None,
        };
        let mut out = Vec::with_capacity(self.params.max_detections);
        // On the whole image, so that the buffers (features, pooled boxes) reach their full size here
        // and a frame with a taller row band than the warm-up's boxes does not grow them.
        let row_band = std::mem::replace(&mut self.params.row_band, false);
        let run = self.score(&frame, &proposals, &mut out);
        self.params.row_band = row_band;
        run.map_err(|e| ScoringError::Inference(format!("warm-up run on a blank frame: {e}")))?;
        Ok(())
    }

    /// The network outputs of the last [`Self::score`] call (for tests and tools).
    pub fn last_outputs(&self) -> RawOutputs<'_> {
        RawOutputs {
            selected: &self.selected,
            cls_prob: &self.probs,
            box_deltas: &self.deltas,
            orientation: &self.orient,
        }
    }

    /// The disparity channel the last frame's RGB-HHA input was built from (model resolution; all zero
    /// when the frame had no depth).
    pub fn hha_disparity(&self) -> &[f32] {
        &self.resampler.disparity
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The head file of a split model (`None` for a model with RoIAlign in its graph).
    pub fn head_path(&self) -> Option<&Path> {
        self.split.as_ref().map(|h| h.path.as_path())
    }

    pub fn params(&self) -> &ScoringParams {
        &self.params
    }

    /// Changes how many proposals the network scores per frame (offline sweeps; grows the buffers).
    pub fn set_top_n(&mut self, n: usize) -> Result<(), ScoringError> {
        let p = ScoringParams {
            top_n: n,
            ..self.params.clone()
        };
        p.validate()?;
        self.params = p;
        self.selected.reserve(n + 16);
        self.rois.reserve(4 * n);
        self.context.reserve(4 * n);
        self.candidates.reserve(N_CLASSES * n);
        Ok(())
    }

    /// Whether the CUDA execution provider is registered.
    pub fn uses_cuda(&self) -> bool {
        self.cuda
    }

    /// Scores one frame's proposals; writes the detections (best first after NMS) into `out`, cleared
    /// first, and returns the timings.
    pub fn score(
        &mut self,
        frame: &FrameInput<'_>,
        proposals: &[Proposal],
        out: &mut Vec<Detection>,
    ) -> Result<ScoreStats, ScoringError> {
        out.clear();
        out.resize(self.params.max_detections, Detection::default());
        let result = self.score_into(frame, proposals, out);
        let n = result.as_ref().map_or(0, |s| s.kept.min(out.len()));
        out.truncate(n);
        result
    }

    /// Most detections one frame gets (`max_detections`): the length [`Scorer::score_into`] needs.
    pub fn max_output(&self) -> usize {
        self.params.max_detections
    }

    /// As [`Scorer::score`], writing the detections into the first `stats.kept` elements of `out` (the
    /// loaned shared memory in the daemon), which must hold [`Scorer::max_output`]; a shorter `out`
    /// keeps the best that fit.
    pub fn score_into(
        &mut self,
        frame: &FrameInput<'_>,
        proposals: &[Proposal],
        out: &mut [Detection],
    ) -> Result<ScoreStats, ScoringError> {
        let t0 = Instant::now();
        // Spans for `prop3d run --trace` (disabled callsites otherwise).
        let prep = tracing::trace_span!("scoring prep").entered();
        let (w, h) = (frame.width, frame.height);
        if w == 0 || h == 0 || !(frame.channels == 1 || frame.channels == 3) {
            return Err(ScoringError::BadFrame {
                field: "image",
                reason: format!("{w}x{h} with {} channels", frame.channels),
            });
        }
        if frame.pixels.len() != w as usize * h as usize * frame.channels {
            return Err(ScoringError::BadFrame {
                field: "image",
                reason: format!(
                    "{} bytes for {w}x{h}x{}",
                    frame.pixels.len(),
                    frame.channels
                ),
            });
        }
        let calib = Calibration::from_arrays(
            &frame.calib.p2,
            &frame.calib.p3,
            &frame.calib.r0_rect,
            &frame.calib.tr_velo_to_cam,
        )
        .map_err(|e| ScoringError::BadFrame {
            field: "calib",
            reason: e.to_string(),
        })?;
        select_top(proposals, self.params.top_n, &mut self.selected);
        let mut stats = ScoreStats {
            scored: self.selected.len(),
            ..Default::default()
        };
        if self.selected.is_empty() {
            return Ok(stats);
        }
        let s = self.params.upscale;
        let (ow, oh) = self.resampler.prepare_for(w, h, s);
        self.rois.clear();
        self.context.clear();
        for &i in &self.selected {
            let b = proposals[i].bbox2d;
            let c = context_box(b, CONTEXT_FACTOR, w as f32, h as f32);
            self.rois.extend(b.iter().map(|v| v * s));
            self.context.extend(c.iter().map(|v| v * s));
        }
        let n = self.selected.len();
        // The row band: the network sees rows [band0, band0 + oh) of the upscaled image.
        let (band0, oh) = if self.params.row_band {
            let stride = self
                .info
                .split
                .as_ref()
                .map_or(16.0, |si| (1.0 / si.roi_align.spatial_scale).round());
            row_band(
                &self.rois,
                &self.context,
                self.params.row_band_margin * s,
                stride.max(1.0) as usize,
                oh,
            )
        } else {
            (0, oh)
        };
        // Only the band's rows are upscaled, straight into the network's input.
        self.resampler
            .upscale_band(frame.pixels, w, h, frame.channels, s, band0..band0 + oh);
        if band0 > 0 {
            for b in self
                .rois
                .chunks_exact_mut(4)
                .chain(self.context.chunks_exact_mut(4))
            {
                b[1] -= band0 as f32;
                b[3] -= band0 as f32;
            }
        }
        stats.rows = oh;
        let hha = self.info.channels == Channels::RgbHha;
        let (fx, fy) = (frame.calib.p2[0] as f32, frame.calib.p2[5] as f32);
        let (cx, cy) = (frame.calib.p2[2] as f32, frame.calib.p2[6] as f32);
        let baseline = calib.baseline() as f32;
        // As in training (train/dataset.py): the intrinsics scaled by s.
        let camera = [fx * s, fy * s, cx * s, cy * s - band0 as f32, baseline];
        let plane = frame.plane.unwrap_or([0.0, -1.0, 0.0, 1.65]);
        if hha {
            match frame.disparity {
                Some(d) if d.len() == w as usize * h as usize => {
                    self.resampler.resize_disparity(d, w, h, s)
                }
                Some(d) => {
                    return Err(ScoringError::BadFrame {
                        field: "disparity",
                        reason: format!("{} values for a {w}x{h} image", d.len()),
                    });
                }
                None => match frame.lidar_points {
                    Some(p) => {
                        lidar_disparity_into(
                            p,
                            &frame.calib.p2,
                            fx * baseline,
                            w as usize,
                            h as usize,
                            &mut self.lidar_disp,
                        );
                        self.resampler.resize_disparity(&self.lidar_disp, w, h, s)
                    }
                    None => self.resampler.clear_disparity(),
                },
            }
        }
        stats.prep_ms = t0.elapsed().as_secs_f64() * 1e3;

        drop(prep);
        let infer = tracing::trace_span!("inference").entered();
        let t1 = Instant::now();
        let inf = |e: ort::Error| ScoringError::Inference(e.to_string());
        let image =
            TensorRef::from_array_view(([1usize, 3, oh, ow], &self.resampler.image[..3 * oh * ow]))
                .map_err(inf)?;
        let disparity: &[f32] = if hha {
            self.resampler
                .disparity
                .get(band0 * ow..(band0 + oh) * ow)
                .ok_or_else(|| ScoringError::Inference("disparity band".into()))?
        } else {
            &[]
        };
        let outputs = if let Some(sp) = self.split.as_mut() {
            // Backbone, RoIAlign here, head.
            let feats = if hha {
                let disp =
                    TensorRef::from_array_view(([1usize, 1, oh, ow], disparity)).map_err(inf)?;
                let cam = TensorRef::from_array_view(([5usize], &camera[..])).map_err(inf)?;
                let pl = TensorRef::from_array_view(([4usize], &plane[..])).map_err(inf)?;
                let mut slots: [Option<SessionInputValue<'_>>; 4] = Default::default();
                for (k, v) in [
                    (0, image.into()),
                    (3, disp.into()),
                    (4, cam.into()),
                    (5, pl.into()),
                ] {
                    if let Some(slot) = slots.get_mut(self.order[k]) {
                        *slot = Some(v);
                    }
                }
                let [Some(a), Some(b), Some(c), Some(d)] = slots else {
                    return Err(ScoringError::Inference("backbone input order".into()));
                };
                self.session.run([a, b, c, d])
            } else {
                self.session.run([SessionInputValue::from(image)])
            }
            .map_err(inf)?;
            let (shape, data) = feats["features"]
                .try_extract_tensor::<f32>()
                .map_err(|e| ScoringError::Inference(format!("output `features`: {e}")))?;
            let dims = match shape[..] {
                [1, c, fh, fw] if c > 0 && fh > 0 && fw > 0 => {
                    (c as usize, fh as usize, fw as usize)
                }
                _ => {
                    return Err(ScoringError::Inference(format!(
                        "output `features` has shape {shape:?}, expected [1, C, H, W]"
                    )));
                }
            };
            sp.pool.set_features(data, dims.0, dims.1, dims.2);
            drop(feats);
            let len = n * dims.0 * sp.spec.bins();
            sp.pooled.resize(len, 0.0);
            sp.context_pooled.resize(len, 0.0);
            sp.pool.pool(&sp.spec, dims, &self.rois, &mut sp.pooled);
            sp.pool
                .pool(&sp.spec, dims, &self.context, &mut sp.context_pooled);
            let shape = [n, dims.0, sp.spec.out_h, sp.spec.out_w];
            let a = TensorRef::from_array_view((shape, &sp.pooled[..])).map_err(inf)?;
            let b = TensorRef::from_array_view((shape, &sp.context_pooled[..])).map_err(inf)?;
            let mut slots: [Option<SessionInputValue<'_>>; 2] = Default::default();
            slots[sp.order[0]] = Some(a.into());
            slots[sp.order[1]] = Some(b.into());
            let [Some(a), Some(b)] = slots else {
                return Err(ScoringError::Inference("head input order".into()));
            };
            sp.session.run([a, b]).map_err(inf)?
        } else if hha {
            let rois = TensorRef::from_array_view(([n, 4usize], &self.rois[..])).map_err(inf)?;
            let ctx = TensorRef::from_array_view(([n, 4usize], &self.context[..])).map_err(inf)?;
            let disp = TensorRef::from_array_view(([1usize, 1, oh, ow], disparity)).map_err(inf)?;
            let cam = TensorRef::from_array_view(([5usize], &camera[..])).map_err(inf)?;
            let pl = TensorRef::from_array_view(([4usize], &plane[..])).map_err(inf)?;
            let mut slots: [Option<SessionInputValue<'_>>; 6] = Default::default();
            for (k, v) in [
                image.into(),
                rois.into(),
                ctx.into(),
                disp.into(),
                cam.into(),
                pl.into(),
            ]
            .into_iter()
            .enumerate()
            {
                slots[self.order[k]] = Some(v);
            }
            let [Some(a), Some(b), Some(c), Some(d), Some(e), Some(f)] = slots else {
                return Err(ScoringError::Inference("input order".into()));
            };
            self.session.run([a, b, c, d, e, f]).map_err(inf)?
        } else {
            let rois = TensorRef::from_array_view(([n, 4usize], &self.rois[..])).map_err(inf)?;
            let ctx = TensorRef::from_array_view(([n, 4usize], &self.context[..])).map_err(inf)?;
            let mut slots: [Option<SessionInputValue<'_>>; 3] = Default::default();
            for (k, v) in [image.into(), rois.into(), ctx.into()]
                .into_iter()
                .enumerate()
            {
                slots[self.order[k]] = Some(v);
            }
            let [Some(a), Some(b), Some(c)] = slots else {
                return Err(ScoringError::Inference("input order".into()));
            };
            self.session.run([a, b, c]).map_err(inf)?
        };
        stats.infer_ms = t1.elapsed().as_secs_f64() * 1e3;
        drop(infer);

        let _decode = tracing::trace_span!("decode and nms").entered();
        let t2 = Instant::now();
        for (name, per, dst) in [
            ("cls_prob", N_CLASSES, &mut self.probs),
            ("box_deltas", N_CLASSES * N_DELTAS, &mut self.deltas),
            ("orientation", N_CLASSES * 2, &mut self.orient),
        ] {
            let (shape, data) = outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(|e| ScoringError::Inference(format!("output `{name}`: {e}")))?;
            if data.len() != n * per {
                return Err(ScoringError::Inference(format!(
                    "output `{name}` has shape {shape:?}, expected [{n}, ...] with {per} values each"
                )));
            }
            dst.clear();
            dst.extend_from_slice(data);
        }
        drop(outputs);
        let (probs, deltas, orient) = (&self.probs, &self.deltas, &self.orient);
        self.candidates.clear();
        for (r, &pi) in self.selected.iter().enumerate() {
            let p = KittiBox::from_proposal(&proposals[pi]);
            for (k, class) in ObjectClass::ALL.iter().enumerate() {
                let c = k + 1;
                let score = probs[r * N_CLASSES + c];
                if !(score.is_finite() && score >= self.params.score_threshold) {
                    continue;
                }
                let d: &[f32; N_DELTAS] = deltas[(r * N_CLASSES + c) * N_DELTAS..][..N_DELTAS]
                    .try_into()
                    .map_err(|_| ScoringError::Inference("box_deltas slice".into()))?;
                let b = decode(&p, d);
                let (co, si) = (
                    orient[(r * N_CLASSES + c) * 2],
                    orient[(r * N_CLASSES + c) * 2 + 1],
                );
                let alpha = if co.is_finite() && si.is_finite() && (co != 0.0 || si != 0.0) {
                    si.atan2(co)
                } else {
                    prop3d_geometry::alpha(p.rotation_y, b.location[0], b.location[2])
                };
                let rotation_y =
                    prop3d_geometry::rotation_y_from_alpha(alpha, b.location[0], b.location[2]);
                let b3 = Box3d::new(
                    [
                        b.location[0] as f64,
                        b.location[1] as f64,
                        b.location[2] as f64,
                    ],
                    b.size[0] as f64,
                    b.size[1] as f64,
                    b.size[2] as f64,
                    rotation_y as f64,
                );
                let Some(projected) = b3.project_to_image(&calib, w, h) else {
                    continue;
                };
                let bbox2d = match self.params.box2d {
                    Box2dSource::Proposal => proposals[pi].bbox2d,
                    Box2dSource::Regressed => projected.to_f32(),
                };
                self.candidates.push(Detection {
                    class: *class as u32,
                    score,
                    alpha: prop3d_geometry::alpha(rotation_y, b.location[0], b.location[2]),
                    location: b.location,
                    size: b.size,
                    rotation_y,
                    bbox2d,
                });
            }
        }
        let kept = nms_per_class(
            &mut self.candidates,
            self.params.nms_iou,
            self.params.max_detections,
        );
        let kept = kept.min(out.len());
        let out = &mut out[..kept];
        out.copy_from_slice(&self.candidates[..kept]);
        out.sort_unstable_by(|a, b| {
            b.score
                .partial_cmp(&a.score)
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        stats.kept = kept;
        stats.decode_ms = t2.elapsed().as_secs_f64() * 1e3;
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::{lidar_disparity_into, row_band};

    #[test]
    fn the_nearest_point_of_a_pixel_wins_and_points_behind_or_outside_are_dropped() {
        // fx = 100, cx = 5, cy = 5: (x, y, z) projects to (100 x / z + 5, 100 y / z + 5).
        let p2 = [
            100.0, 0.0, 5.0, 0.0, 0.0, 100.0, 5.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        let pts = [
            0.0,
            0.0,
            10.0,
            0.0, // pixel (5, 5), d = 50 / 10
            0.0,
            0.0,
            5.0,
            0.0, // same pixel, nearer: d = 10 wins
            0.0,
            0.0,
            20.0,
            0.0, // same pixel, farther: loses
            0.2,
            0.0,
            10.0,
            0.0, // pixel (7, 5)
            0.0,
            0.0,
            0.5,
            0.0, // z <= 1 m: dropped
            5.0,
            0.0,
            10.0,
            0.0, // u = 55: outside
            f32::NAN,
            0.0,
            10.0,
            0.0, // not finite: dropped
        ];
        let mut out = vec![7.0; 3];
        lidar_disparity_into(&pts, &p2, 50.0, 10, 10, &mut out);
        assert_eq!(out.len(), 100);
        assert_eq!(out[5 * 10 + 5], 10.0);
        assert_eq!(out[5 * 10 + 7], 5.0);
        assert_eq!(out.iter().filter(|d| **d > 0.0).count(), 2);
    }

    #[test]
    fn the_row_band_holds_every_box_and_starts_on_the_stride_grid() {
        // Boxes between rows 150 and 250 of a 375-row image, margin 32: rows 112 (118 floored to 16)
        // to 282.
        let rois = [10.0, 160.0, 50.0, 200.0, 300.0, 170.0, 400.0, 250.0];
        let ctx = [0.0, 150.0, 60.0, 210.0, 280.0, 150.0, 420.0, 250.0];
        assert_eq!(row_band(&rois, &ctx, 32.0, 16, 375), (112, 170));
        // The margin reaches past both edges: the whole image.
        assert_eq!(row_band(&rois, &ctx, 400.0, 16, 375), (0, 375));
        // A flat box keeps two strides of rows, also at the bottom edge.
        assert_eq!(
            row_band(&[0.0, 100.0, 9.0, 100.0], &[], 0.0, 16, 375),
            (96, 32)
        );
        assert_eq!(
            row_band(&[0.0, 374.0, 9.0, 375.0], &[], 0.0, 16, 375),
            (336, 39)
        );
        // No box: the whole image.
        assert_eq!(row_band(&[], &[], 32.0, 16, 375), (0, 375));
    }
}
