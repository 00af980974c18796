//! The KITTI object-detection evaluation, reproducing the devkit's `evaluate_object.cpp` step by step:
//! `cleanData` (classes, neighbour classes, difficulty, minimum height), `computeStatistics` (assignment,
//! TP/FP/FN, DontCare, orientation similarity), `getThresholds` (41 recall sample points) and `eval_class`
//! (precision / AOS curves with the running-max filter), then AP over 11 points (0, 0.1, .., 1) and over
//! 40 points (1/40, .., 1).
//!
//! Besides the devkit's 2D / bird's-eye-view / 3D overlaps, the same machinery computes the 3DOP paper's
//! AP3D at IoU 0.25 and ALP (a detection is correct when its 3D centre is within 1 m or 2 m of the ground
//! truth's).

use crate::label::{Object, ObjectType};
use prop3d_geometry::{bev_iou, box2d_intersection, box3d_iou};
use rayon::prelude::*;

/// The three evaluated classes, in devkit order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Class {
    /// Car (neighbour class: Van).
    Car,
    /// Pedestrian (neighbour class: Person_sitting).
    Pedestrian,
    /// Cyclist.
    Cyclist,
}

impl Class {
    /// All classes, in devkit order.
    pub const ALL: [Class; 3] = [Class::Car, Class::Pedestrian, Class::Cyclist];

    /// Lower-case name, as in the devkit's output files and our JSON.
    pub fn key(self) -> &'static str {
        match self {
            Class::Car => "car",
            Class::Pedestrian => "pedestrian",
            Class::Cyclist => "cyclist",
        }
    }

    /// The label type of this class.
    pub fn object_type(self) -> ObjectType {
        match self {
            Class::Car => ObjectType::Car,
            Class::Pedestrian => ObjectType::Pedestrian,
            Class::Cyclist => ObjectType::Cyclist,
        }
    }

    /// The neighbour class whose ground truth is ignored (neither TP nor FN) for this class.
    pub fn neighbour(self) -> Option<ObjectType> {
        match self {
            Class::Car => Some(ObjectType::Van),
            Class::Pedestrian => Some(ObjectType::PersonSitting),
            Class::Cyclist => None,
        }
    }

    /// The KITTI minimum overlap for 2D, BEV and 3D: 0.7 for Car, 0.5 otherwise.
    pub fn min_overlap(self) -> f64 {
        match self {
            Class::Car => 0.7,
            _ => 0.5,
        }
    }
}

/// Difficulty levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Difficulty {
    /// Min height 40 px, fully visible, truncation <= 0.15.
    Easy,
    /// Min height 25 px, occlusion <= 1, truncation <= 0.3.
    Moderate,
    /// Min height 25 px, occlusion <= 2, truncation <= 0.5.
    Hard,
}

impl Difficulty {
    /// All levels.
    pub const ALL: [Difficulty; 3] = [Difficulty::Easy, Difficulty::Moderate, Difficulty::Hard];

    /// Lower-case name.
    pub fn key(self) -> &'static str {
        match self {
            Difficulty::Easy => "easy",
            Difficulty::Moderate => "moderate",
            Difficulty::Hard => "hard",
        }
    }

    fn index(self) -> usize {
        self as usize
    }

    /// Minimum 2D box height in pixels (devkit `MIN_HEIGHT`).
    pub fn min_height(self) -> f64 {
        [40.0, 25.0, 25.0][self.index()]
    }

    /// Maximum occlusion level (devkit `MAX_OCCLUSION`).
    pub fn max_occlusion(self) -> i32 {
        [0, 1, 2][self.index()]
    }

    /// Maximum truncation (devkit `MAX_TRUNCATION`).
    pub fn max_truncation(self) -> f64 {
        [0.15, 0.3, 0.5][self.index()]
    }
}

/// How a detection is compared with a ground-truth box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Overlap {
    /// Image-box IoU (devkit `imageBoxOverlap`).
    Image,
    /// Bird's-eye-view IoU of the rotated footprints (devkit `groundBoxOverlap`).
    Bev,
    /// 3D IoU: BEV intersection times the overlap of `[y - h, y]` (devkit `box3DOverlap`).
    Box3d,
    /// 3D centre distance below this many metres (the paper's ALP).
    CentreDistance(f64),
}

impl Overlap {
    /// Similarity of a detection with a ground truth box (higher is better), in the devkit's "union"
    /// criterion. For [`Overlap::CentreDistance`] it is `1 / (1 + distance)`, a monotone map under which
    /// "overlap above threshold" means "distance below threshold" and "largest overlap" means "nearest".
    fn similarity(self, det: &Object, gt: &Object) -> f64 {
        match self {
            Overlap::Image => {
                let inter = box2d_intersection(&det.bbox, &gt.bbox);
                if inter <= 0.0 {
                    return 0.0;
                }
                inter / (det.bbox.area() + gt.bbox.area() - inter)
            }
            Overlap::Bev => bev_iou(&det.box3d, &gt.box3d),
            Overlap::Box3d => box3d_iou(&det.box3d, &gt.box3d),
            Overlap::CentreDistance(_) => {
                let a = det.box3d.center();
                let b = gt.box3d.center();
                let d =
                    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
                1.0 / (1.0 + d)
            }
        }
    }

    /// Overlap of a detection with a DontCare region, devkit criterion 0 (intersection over the detection's
    /// area). DontCare regions have no 3D box (location -1000, size -1), so this is 0 for every metric
    /// but the image one, as in the devkit.
    fn dontcare(self, det: &Object, dc: &Object) -> f64 {
        match self {
            Overlap::Image => {
                let inter = box2d_intersection(&det.bbox, &dc.bbox);
                if inter <= 0.0 {
                    return 0.0;
                }
                inter / det.bbox.area()
            }
            _ => 0.0,
        }
    }

    /// The minimum "overlap" for a class: the KITTI IoU, or `1 / (1 + d)` for a distance `d`.
    fn threshold(self, class: Class, iou_override: Option<f64>) -> f64 {
        match self {
            Overlap::CentreDistance(d) => 1.0 / (1.0 + d),
            _ => iou_override.unwrap_or(class.min_overlap()),
        }
    }
}

/// Number of recall sample points of the precision curves (devkit `N_SAMPLE_PTS`).
pub const N_SAMPLE_PTS: usize = 41;

const NO_DETECTION: f64 = -10_000_000.0;

/// One evaluated frame: its ground truth (all label rows, DontCare included) and its detections.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// Ground-truth objects.
    pub gt: Vec<Object>,
    /// Detections (with scores; a missing score counts as 0).
    pub det: Vec<Object>,
}

/// Per-frame, per-(class, difficulty) ignore flags: devkit `cleanData`.
#[derive(Debug, Clone, Default)]
struct Cleaned {
    /// 0 valid, 1 ignored (neighbour class or too hard), -1 other class.
    ignored_gt: Vec<i8>,
    /// 0 valid, 1 ignored (too small), -1 other class.
    ignored_det: Vec<i8>,
    /// Indices of DontCare ground truth.
    dc: Vec<usize>,
    n_gt: usize,
}

/// The devkit's ground-truth flag: 0 counted (this class, within the difficulty), 1 ignored (neighbour
/// class, or this class but too hard), -1 other class.
pub fn gt_flag(g: &Object, class: Class, diff: Difficulty) -> i8 {
    let height = g.bbox.y2 - g.bbox.y1;
    let valid_class = if g.kind == class.object_type() {
        1
    } else if Some(g.kind) == class.neighbour() {
        0
    } else {
        -1
    };
    let ignore = g.occluded > diff.max_occlusion()
        || g.truncated > diff.max_truncation()
        || height <= diff.min_height();
    if valid_class == 1 && !ignore {
        0
    } else if valid_class == 0 || (ignore && valid_class == 1) {
        1
    } else {
        -1
    }
}

fn clean_data(frame: &Frame, class: Class, diff: Difficulty) -> Cleaned {
    let mut c = Cleaned::default();
    for g in &frame.gt {
        let flag = gt_flag(g, class, diff);
        if flag == 0 {
            c.n_gt += 1;
        }
        c.ignored_gt.push(flag);
    }
    c.dc = frame
        .gt
        .iter()
        .enumerate()
        .filter(|(_, g)| g.kind == ObjectType::DontCare)
        .map(|(i, _)| i)
        .collect();
    for d in &frame.det {
        // The devkit stores the detection height in an int32_t: it truncates towards zero.
        let height = (d.bbox.y1 - d.bbox.y2).abs().trunc();
        let flag = if height < diff.min_height() {
            1
        } else if d.kind == class.object_type() {
            0
        } else {
            -1
        };
        c.ignored_det.push(flag);
    }
    c
}

/// Overlaps of one frame, computed once: `det x gt` and `det x dontcare`.
#[derive(Debug, Clone, Default)]
struct Overlaps {
    n_gt: usize,
    /// Row-major `det x gt`, NaN where not needed (other class on either side).
    det_gt: Vec<f64>,
    /// Row-major `det x dc`.
    det_dc: Vec<f64>,
}

fn frame_overlaps(frame: &Frame, class: Class, overlap: Overlap, dc: &[usize]) -> Overlaps {
    let ng = frame.gt.len();
    let mut o = Overlaps {
        n_gt: ng,
        det_gt: vec![f64::NAN; frame.det.len() * ng],
        det_dc: vec![0.0; frame.det.len() * dc.len()],
    };
    let gt_relevant: Vec<bool> = frame
        .gt
        .iter()
        .map(|g| g.kind == class.object_type() || Some(g.kind) == class.neighbour())
        .collect();
    for (j, d) in frame.det.iter().enumerate() {
        // Detections of another class are only ever looked at when they are too small (ignored_det == 1),
        // which depends on the difficulty: compute for every detection, skip only irrelevant gt.
        for (i, g) in frame.gt.iter().enumerate() {
            if gt_relevant[i] {
                o.det_gt[j * ng + i] = overlap.similarity(d, g);
            }
        }
        for (k, &i) in dc.iter().enumerate() {
            o.det_dc[j * dc.len() + k] = overlap.dontcare(d, &frame.gt[i]);
        }
    }
    o
}

#[derive(Debug, Clone, Copy, Default)]
struct PrData {
    similarity: f64,
    tp: usize,
    fp: usize,
    fn_: usize,
}

/// Devkit `computeStatistics`. With `compute_fp == false` it returns the scores of the true positives
/// (for the recall thresholds) in `scores`.
#[allow(clippy::too_many_arguments)]
fn compute_statistics(
    frame: &Frame,
    cl: &Cleaned,
    ov: &Overlaps,
    min_overlap: f64,
    compute_fp: bool,
    compute_aos: bool,
    thresh: f64,
    scores: &mut Vec<f64>,
) -> PrData {
    let det = &frame.det;
    let gt = &frame.gt;
    let mut stat = PrData::default();
    let mut assigned = vec![false; det.len()];
    let score = |j: usize| det[j].score.unwrap_or(0.0);
    let ignored_threshold: Vec<bool> = (0..det.len())
        .map(|j| compute_fp && score(j) < thresh)
        .collect();
    let mut delta_sum = 0.0;
    let mut n_delta = 0usize;

    for (i, g) in gt.iter().enumerate() {
        if cl.ignored_gt[i] == -1 {
            continue;
        }
        let mut det_idx: Option<usize> = None;
        let mut valid_detection = NO_DETECTION;
        let mut max_overlap = 0.0;
        let mut assigned_ignored_det = false;
        for j in 0..det.len() {
            if cl.ignored_det[j] == -1 || assigned[j] || ignored_threshold[j] {
                continue;
            }
            let overlap = ov.det_gt[j * ov.n_gt + i];
            if !compute_fp && overlap > min_overlap && score(j) > valid_detection {
                det_idx = Some(j);
                valid_detection = score(j);
            } else if compute_fp
                && overlap > min_overlap
                && (overlap > max_overlap || assigned_ignored_det)
                && cl.ignored_det[j] == 0
            {
                max_overlap = overlap;
                det_idx = Some(j);
                valid_detection = 1.0;
                assigned_ignored_det = false;
            } else if compute_fp
                && overlap > min_overlap
                && valid_detection == NO_DETECTION
                && cl.ignored_det[j] == 1
            {
                det_idx = Some(j);
                valid_detection = 1.0;
                assigned_ignored_det = true;
            }
        }
        match det_idx {
            Some(j) if valid_detection != NO_DETECTION => {
                if cl.ignored_gt[i] == 1 || cl.ignored_det[j] == 1 {
                    assigned[j] = true;
                } else {
                    stat.tp += 1;
                    if !compute_fp {
                        scores.push(score(j));
                    }
                    if compute_aos {
                        delta_sum += (1.0 + (g.alpha - det[j].alpha).cos()) / 2.0;
                        n_delta += 1;
                    }
                    assigned[j] = true;
                }
            }
            _ => {
                if cl.ignored_gt[i] == 0 {
                    stat.fn_ += 1;
                }
            }
        }
    }

    if compute_fp {
        for j in 0..det.len() {
            if !(assigned[j]
                || cl.ignored_det[j] == -1
                || cl.ignored_det[j] == 1
                || ignored_threshold[j])
            {
                stat.fp += 1;
            }
        }
        let mut nstuff = 0usize;
        for k in 0..cl.dc.len() {
            for j in 0..det.len() {
                if assigned[j]
                    || cl.ignored_det[j] == -1
                    || cl.ignored_det[j] == 1
                    || ignored_threshold[j]
                {
                    continue;
                }
                if ov.det_dc[j * cl.dc.len() + k] > min_overlap {
                    assigned[j] = true;
                    nstuff += 1;
                }
            }
        }
        stat.fp = stat.fp.saturating_sub(nstuff);
        if compute_aos {
            debug_assert_eq!(n_delta, stat.tp);
            stat.similarity = if stat.tp > 0 || stat.fp > 0 {
                delta_sum
            } else {
                -1.0
            };
        }
    }
    stat
}

/// Devkit `getThresholds`: the scores at which recall crosses the 41 sample points 0, 1/40, .., 1.
pub fn get_thresholds(scores: &mut [f64], n_groundtruth: usize) -> Vec<f64> {
    scores.sort_by(|a, b| b.total_cmp(a));
    let n_gt = n_groundtruth as f64;
    let mut t = Vec::new();
    let mut current_recall = 0.0;
    for i in 0..scores.len() {
        let l_recall = (i + 1) as f64 / n_gt;
        let r_recall = if i + 1 < scores.len() {
            (i + 2) as f64 / n_gt
        } else {
            l_recall
        };
        if (r_recall - current_recall) < (current_recall - l_recall) && i + 1 < scores.len() {
            continue;
        }
        t.push(scores[i]);
        current_recall += 1.0 / (N_SAMPLE_PTS as f64 - 1.0);
    }
    t
}

/// The precision (and orientation-similarity) curve of one class / difficulty / metric.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    /// Precision at the 41 recall sample points (after the running-max filter), 0 beyond the reached recall.
    pub precision: [f64; N_SAMPLE_PTS],
    /// Recall actually reached at each used threshold.
    pub recall: Vec<f64>,
    /// Orientation similarity at the sample points, when computed.
    pub aos: Option<[f64; N_SAMPLE_PTS]>,
    /// Number of valid (non-ignored) ground-truth objects.
    pub n_gt: usize,
}

impl Curve {
    /// AP over 11 recall points `0, 0.1, .., 1` (devkit sample points 0, 4, .., 40), percent.
    pub fn ap_r11(&self) -> f64 {
        r11(&self.precision)
    }
    /// AP over 40 recall points `1/40, .., 1` (sample points 1..=40), percent.
    pub fn ap_r40(&self) -> f64 {
        r40(&self.precision)
    }
    /// AOS over 11 points, percent.
    pub fn aos_r11(&self) -> Option<f64> {
        self.aos.as_ref().map(r11)
    }
    /// AOS over 40 points, percent.
    pub fn aos_r40(&self) -> Option<f64> {
        self.aos.as_ref().map(r40)
    }
}

fn r11(p: &[f64; N_SAMPLE_PTS]) -> f64 {
    p.iter().step_by(4).sum::<f64>() / 11.0 * 100.0
}

fn r40(p: &[f64; N_SAMPLE_PTS]) -> f64 {
    p[1..].iter().sum::<f64>() / 40.0 * 100.0
}

/// Devkit `eval_class`: evaluates one class at one difficulty with one overlap measure.
/// `iou_override` replaces the KITTI minimum overlap (e.g. 0.25 for the paper's AP3D).
pub fn eval_class(
    frames: &[Frame],
    class: Class,
    diff: Difficulty,
    overlap: Overlap,
    iou_override: Option<f64>,
    compute_aos: bool,
) -> Curve {
    let min_overlap = overlap.threshold(class, iou_override);
    let prepared: Vec<(Cleaned, Overlaps)> = frames
        .par_iter()
        .map(|f| {
            let cl = clean_data(f, class, diff);
            let ov = frame_overlaps(f, class, overlap, &cl.dc);
            (cl, ov)
        })
        .collect();
    let n_gt: usize = prepared.iter().map(|(c, _)| c.n_gt).sum();
    let mut v = Vec::new();
    for (f, (cl, ov)) in frames.iter().zip(&prepared) {
        compute_statistics(f, cl, ov, min_overlap, false, false, 0.0, &mut v);
    }
    let mut thresholds = get_thresholds(&mut v, n_gt);
    thresholds.truncate(N_SAMPLE_PTS);
    let per_frame: Vec<Vec<PrData>> = frames
        .par_iter()
        .zip(&prepared)
        .map(|(f, (cl, ov))| {
            let mut scratch = Vec::new();
            thresholds
                .iter()
                .map(|&t| {
                    compute_statistics(f, cl, ov, min_overlap, true, compute_aos, t, &mut scratch)
                })
                .collect()
        })
        .collect();
    let mut pr = vec![PrData::default(); thresholds.len()];
    for frame_stats in &per_frame {
        for (acc, s) in pr.iter_mut().zip(frame_stats) {
            acc.tp += s.tp;
            acc.fp += s.fp;
            acc.fn_ += s.fn_;
            if s.similarity != -1.0 {
                acc.similarity += s.similarity;
            }
        }
    }
    let mut precision = [0.0; N_SAMPLE_PTS];
    let mut aos = [0.0; N_SAMPLE_PTS];
    let mut recall = Vec::with_capacity(thresholds.len());
    let ratio = |a: f64, b: usize| if b > 0 { a / b as f64 } else { 0.0 };
    for (i, p) in pr.iter().enumerate() {
        recall.push(ratio(p.tp as f64, p.tp + p.fn_));
        precision[i] = ratio(p.tp as f64, p.tp + p.fp);
        if compute_aos {
            aos[i] = ratio(p.similarity, p.tp + p.fp);
        }
    }
    for i in 0..thresholds.len() {
        precision[i] = precision[i..]
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        if compute_aos {
            aos[i] = aos[i..].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        }
    }
    Curve {
        precision,
        recall,
        aos: compute_aos.then_some(aos),
        n_gt,
    }
}

/// Which metrics a set of detections allows, as the devkit's `loadDetections` decides: a class is
/// evaluated in 2D if it has a detection with `x1 >= 0`, in BEV if one has a location and `w, l > 0`, in 3D
/// if one also has `y` and `h > 0`; AOS is computed unless some detection has `alpha == -10`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Evaluable {
    /// Per class (devkit order): 2D.
    pub image: [bool; 3],
    /// Per class: bird's-eye view.
    pub ground: [bool; 3],
    /// Per class: 3D.
    pub box3d: [bool; 3],
    /// AOS.
    pub aos: bool,
}

/// Scans the detections like the devkit's `loadDetections`.
pub fn evaluable(frames: &[Frame]) -> Evaluable {
    let mut e = Evaluable {
        aos: true,
        ..Default::default()
    };
    for d in frames.iter().flat_map(|f| &f.det) {
        if d.alpha == -10.0 {
            e.aos = false;
        }
        let Some(c) = Class::ALL.iter().position(|c| c.object_type() == d.kind) else {
            continue;
        };
        let b = &d.box3d;
        let [t1, t2, t3] = b.location;
        if d.bbox.x1 >= 0.0 {
            e.image[c] = true;
        }
        if t1 != -1000.0 && t3 != -1000.0 && b.w > 0.0 && b.l > 0.0 {
            e.ground[c] = true;
        }
        if t1 != -1000.0 && t2 != -1000.0 && t3 != -1000.0 && b.h > 0.0 && b.w > 0.0 && b.l > 0.0 {
            e.box3d[c] = true;
        }
    }
    e
}

/// The metrics of the report, in table order: (JSON key stem, overlap, IoU override, needs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Metric {
    /// 2D AP (and AOS).
    Image,
    /// BEV AP.
    Bev,
    /// 3D AP at the KITTI IoU.
    Box3d,
    /// 3D AP at IoU 0.25 (the paper's setting).
    Box3d025,
    /// ALP with a 1 m centre distance.
    Alp1m,
    /// ALP with a 2 m centre distance.
    Alp2m,
}

impl Metric {
    /// All metrics, in table order.
    pub const ALL: [Metric; 6] = [
        Metric::Image,
        Metric::Bev,
        Metric::Box3d,
        Metric::Box3d025,
        Metric::Alp1m,
        Metric::Alp2m,
    ];

    /// The overlap measure and IoU override of this metric.
    pub fn overlap(self) -> (Overlap, Option<f64>) {
        match self {
            Metric::Image => (Overlap::Image, None),
            Metric::Bev => (Overlap::Bev, None),
            Metric::Box3d => (Overlap::Box3d, None),
            Metric::Box3d025 => (Overlap::Box3d, Some(0.25)),
            Metric::Alp1m => (Overlap::CentreDistance(1.0), None),
            Metric::Alp2m => (Overlap::CentreDistance(2.0), None),
        }
    }

    /// Short name for tables.
    pub fn label(self) -> &'static str {
        match self {
            Metric::Image => "AP2D",
            Metric::Bev => "APBEV",
            Metric::Box3d => "AP3D",
            Metric::Box3d025 => "AP3D@0.25",
            Metric::Alp1m => "ALP<1m",
            Metric::Alp2m => "ALP<2m",
        }
    }

    fn allowed(self, e: &Evaluable, c: usize) -> bool {
        match self {
            Metric::Image => e.image[c],
            Metric::Bev => e.ground[c],
            _ => e.box3d[c],
        }
    }
}

/// Curves of every evaluated (class, metric, difficulty).
#[derive(Debug, Clone)]
pub struct DetectionReport {
    /// What the detections allowed.
    pub evaluable: Evaluable,
    /// `(class, metric, [easy, moderate, hard])` for each evaluated pair, in class then metric order.
    pub curves: Vec<(Class, Metric, [Curve; 3])>,
}

impl DetectionReport {
    /// The curves of one class and metric, if evaluated.
    pub fn get(&self, class: Class, metric: Metric) -> Option<&[Curve; 3]> {
        self.curves
            .iter()
            .find(|(c, m, _)| *c == class && *m == metric)
            .map(|(_, _, v)| v)
    }
}

/// Runs the whole detection evaluation over frames: the devkit's 2D (with AOS), BEV and 3D, plus AP3D at
/// 0.25 and ALP 1 m / 2 m, for each class the detections contain.
pub fn evaluate_detections(frames: &[Frame]) -> DetectionReport {
    let ev = evaluable(frames);
    let mut curves = Vec::new();
    let bar =
        prop3d_telemetry::progress::bar((Class::ALL.len() * Metric::ALL.len()) as u64, "eval");
    for (ci, &class) in Class::ALL.iter().enumerate() {
        for metric in Metric::ALL {
            bar.inc();
            if !metric.allowed(&ev, ci) {
                continue;
            }
            let (ov, iou) = metric.overlap();
            let aos = metric == Metric::Image && ev.aos;
            let c = Difficulty::ALL.map(|d| eval_class(frames, class, d, ov, iou, aos));
            curves.push((class, metric, c));
        }
    }
    DetectionReport {
        evaluable: ev,
        curves,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prop3d_geometry::{Box2d, Box3d};

    /// A fully visible object with a 2D box of height 60 px; its 3D box sits at `x` metres lateral.
    fn obj(kind: ObjectType, x: f64, score: Option<f64>) -> Object {
        let u = 100.0 + 10.0 * x;
        Object {
            kind,
            truncated: 0.0,
            occluded: 0,
            alpha: 0.3,
            bbox: Box2d::new(u, 100.0, u + 60.0, 160.0),
            box3d: Box3d::new([x, 1.6, 20.0], 1.5, 1.6, 4.0, 0.2),
            score,
        }
    }

    fn car(x: f64) -> Object {
        obj(ObjectType::Car, x, None)
    }

    fn det(x: f64, score: f64) -> Object {
        obj(ObjectType::Car, x, Some(score))
    }

    /// TP / FP / FN of one frame at score threshold `thresh`, as the devkit's second pass counts them.
    fn stats(
        f: &Frame,
        class: Class,
        diff: Difficulty,
        ov: Overlap,
        thresh: f64,
    ) -> (usize, usize, usize, f64) {
        let cl = clean_data(f, class, diff);
        let o = frame_overlaps(f, class, ov, &cl.dc);
        let s = compute_statistics(
            f,
            &cl,
            &o,
            ov.threshold(class, None),
            true,
            true,
            thresh,
            &mut Vec::new(),
        );
        (s.tp, s.fp, s.fn_, s.similarity)
    }

    /// `n` frames with two cars each, detected perfectly with distinct scores.
    fn perfect(n: usize) -> Vec<Frame> {
        (0..n)
            .map(|i| Frame {
                gt: vec![car(0.0), car(20.0)],
                det: vec![
                    det(0.0, 1.0 - i as f64 * 0.001),
                    det(20.0, 0.5 - i as f64 * 0.001),
                ],
            })
            .collect()
    }

    #[test]
    fn perfect_detections_give_100() {
        let frames = perfect(50);
        for ov in [
            Overlap::Image,
            Overlap::Bev,
            Overlap::Box3d,
            Overlap::CentreDistance(1.0),
        ] {
            let c = eval_class(&frames, Class::Car, Difficulty::Moderate, ov, None, true);
            assert_eq!(c.n_gt, 100);
            assert!((c.ap_r11() - 100.0).abs() < 1e-9, "{ov:?} {}", c.ap_r11());
            assert!((c.ap_r40() - 100.0).abs() < 1e-9, "{ov:?} {}", c.ap_r40());
            assert!((c.aos_r40().unwrap_or(0.0) - 100.0).abs() < 1e-9);
            assert!((c.aos_r11().unwrap_or(0.0) - 100.0).abs() < 1e-9);
        }
        let r = evaluate_detections(&frames);
        assert!(
            r.get(Class::Pedestrian, Metric::Image).is_none(),
            "no pedestrian detections: not evaluated"
        );
        let c = r.get(Class::Car, Metric::Box3d025).expect("3D evaluated");
        assert!((c[2].ap_r40() - 100.0).abs() < 1e-9);
    }

    #[test]
    fn devkit_sampling_with_few_objects() {
        // One perfectly detected car: getThresholds yields a single threshold, so only the first of the 41
        // precision samples is set. The devkit then reports AP_R11 = 1/11 and AP_R40 = 0.
        let frames = vec![Frame {
            gt: vec![car(0.0)],
            det: vec![det(0.0, 0.9)],
        }];
        let c = eval_class(
            &frames,
            Class::Car,
            Difficulty::Easy,
            Overlap::Image,
            None,
            false,
        );
        assert!((c.ap_r11() - 100.0 / 11.0).abs() < 1e-9);
        assert_eq!(c.ap_r40(), 0.0);
    }

    #[test]
    fn thresholds_sample_41_recall_points() {
        let mut s: Vec<f64> = (0..100).map(|i| i as f64).collect();
        let t = get_thresholds(&mut s, 100);
        assert_eq!(t.len(), 41);
        assert_eq!(t[0], 99.0);
        assert_eq!(*t.last().unwrap_or(&-1.0), 0.0);
        // Recall 0.5 is reached after 50 detections: the 21st threshold is the 50th best score.
        assert_eq!(t[20], 50.0);
    }

    #[test]
    fn shifted_box_is_fp_and_miss() {
        // 2D boxes 60 px wide shifted by 20 px: IoU = 40*60 / (2*3600 - 2400) = 0.5 < 0.7.
        let mut d = det(0.0, 0.9);
        d.bbox.x1 += 20.0;
        d.bbox.x2 += 20.0;
        let f = Frame {
            gt: vec![car(0.0)],
            det: vec![d.clone()],
        };
        assert_eq!(
            stats(&f, Class::Car, Difficulty::Easy, Overlap::Image, 0.0).0,
            0
        );
        let (tp, fp, fn_, _) = stats(&f, Class::Car, Difficulty::Easy, Overlap::Image, 0.0);
        assert_eq!((tp, fp, fn_), (0, 1, 1));
        // Shifted by 5 px: IoU = 55/65 = 0.846 > 0.7: a true positive.
        let mut d = det(0.0, 0.9);
        d.bbox.x1 += 5.0;
        d.bbox.x2 += 5.0;
        let f = Frame {
            gt: vec![car(0.0)],
            det: vec![d],
        };
        assert_eq!(
            stats(&f, Class::Car, Difficulty::Easy, Overlap::Image, 0.0).0,
            1
        );
        // 3D: shifted by 1.0 m along x, a 1.6 m wide car: BEV IoU = 0.6*4 / (2*6.4 - 2.4) = 0.23 < 0.7.
        let f = Frame {
            gt: vec![car(0.0)],
            det: vec![obj(ObjectType::Car, 1.0, Some(0.9))],
        };
        let mut f3 = f.clone();
        f3.det[0].bbox = f.gt[0].bbox;
        assert_eq!(
            stats(&f3, Class::Car, Difficulty::Easy, Overlap::Box3d, 0.0).0,
            0
        );
        assert_eq!(
            stats(&f3, Class::Car, Difficulty::Easy, Overlap::Image, 0.0).0,
            1
        );
        // ... but its centre is within 2 m (ALP 2 m: TP) and not within 1 m (exactly 1 m: not below).
        assert_eq!(
            stats(
                &f3,
                Class::Car,
                Difficulty::Easy,
                Overlap::CentreDistance(2.0),
                0.0
            )
            .0,
            1
        );
        assert_eq!(
            stats(
                &f3,
                Class::Car,
                Difficulty::Easy,
                Overlap::CentreDistance(1.0),
                0.0
            )
            .0,
            0
        );
    }

    #[test]
    fn dontcare_and_van_are_ignored() {
        let mut dc = obj(ObjectType::DontCare, 30.0, None);
        dc.box3d = Box3d::new([-1000.0, -1000.0, -1000.0], -1.0, -1.0, -1.0, -10.0);
        let van = obj(ObjectType::Van, 0.0, None);
        let f = Frame {
            gt: vec![van, dc],
            det: vec![det(0.0, 0.9), det(30.0, 0.8), det(60.0, 0.7)],
        };
        // The detection on the Van is assigned to ignored ground truth, the one on DontCare is "stuff",
        // only the third one is a false positive.
        assert_eq!(
            stats(&f, Class::Car, Difficulty::Moderate, Overlap::Image, 0.0).1,
            1
        );
        let (tp, fp, fn_, _) = stats(&f, Class::Car, Difficulty::Moderate, Overlap::Image, 0.0);
        assert_eq!((tp, fp, fn_), (0, 1, 0));
        // DontCare regions have no 3D box: in 3D the detection on it is a false positive.
        let (_, fp3, _, _) = stats(&f, Class::Car, Difficulty::Moderate, Overlap::Box3d, 0.0);
        assert_eq!(fp3, 2);
        // A detection below the minimum height is ignored (neither TP nor FP).
        let mut small = det(90.0, 0.9);
        small.bbox.y2 = small.bbox.y1 + 24.9;
        let f = Frame {
            gt: vec![],
            det: vec![small],
        };
        assert_eq!(
            stats(&f, Class::Car, Difficulty::Moderate, Overlap::Image, 0.0).1,
            0
        );
        // Person_sitting is the neighbour of Pedestrian.
        let f = Frame {
            gt: vec![obj(ObjectType::PersonSitting, 0.0, None)],
            det: vec![obj(ObjectType::Pedestrian, 0.0, Some(0.5))],
        };
        assert_eq!(
            stats(&f, Class::Pedestrian, Difficulty::Hard, Overlap::Image, 0.0),
            (0, 0, 0, -1.0)
        );
        // A low-scored detection is ignored at a higher threshold.
        let f = Frame {
            gt: vec![],
            det: vec![det(0.0, 0.1)],
        };
        assert_eq!(
            stats(&f, Class::Car, Difficulty::Hard, Overlap::Image, 0.5).1,
            0
        );
        assert_eq!(
            stats(&f, Class::Car, Difficulty::Hard, Overlap::Image, 0.05).1,
            1
        );
    }

    #[test]
    fn difficulty_filtering() {
        let mut short = car(0.0); // 30 px: Moderate/Hard, not Easy
        short.bbox.y2 = short.bbox.y1 + 30.0;
        let mut occluded = car(10.0); // occlusion 1: Moderate/Hard
        occluded.occluded = 1;
        let mut truncated = car(20.0); // truncation 0.4: Hard only
        truncated.truncated = 0.4;
        let mut tiny = car(30.0); // exactly 25 px: never (height must exceed the minimum)
        tiny.bbox.y2 = tiny.bbox.y1 + 25.0;
        let mut heavy = car(40.0); // occlusion 3 (unknown): never
        heavy.occluded = 3;
        let f = Frame {
            gt: vec![short, occluded, truncated, tiny, heavy, car(50.0)],
            det: vec![],
        };
        let n = |d| clean_data(&f, Class::Car, d).n_gt;
        assert_eq!(n(Difficulty::Easy), 1);
        assert_eq!(n(Difficulty::Moderate), 3);
        assert_eq!(n(Difficulty::Hard), 4);
        // Missed objects count as false negatives only when counted at that difficulty.
        assert_eq!(
            stats(&f, Class::Car, Difficulty::Easy, Overlap::Image, 0.0).2,
            1
        );
        assert_eq!(
            stats(&f, Class::Car, Difficulty::Hard, Overlap::Image, 0.0).2,
            4
        );
    }

    #[test]
    fn orientation_off_by_pi_gives_aos_zero() {
        let mut frames = perfect(50);
        for f in &mut frames {
            for d in &mut f.det {
                d.alpha += std::f64::consts::PI;
            }
        }
        let c = eval_class(
            &frames,
            Class::Car,
            Difficulty::Moderate,
            Overlap::Image,
            None,
            true,
        );
        assert!((c.ap_r40() - 100.0).abs() < 1e-9);
        assert!(c.aos_r40().unwrap_or(1.0).abs() < 1e-9);
        assert!(c.aos_r11().unwrap_or(1.0).abs() < 1e-9);
        // One frame, two TPs, one of them flipped: similarity 1 + 0.
        let mut f = perfect(1).remove(0);
        f.det[1].alpha += std::f64::consts::PI;
        let (tp, _, _, sim) = stats(&f, Class::Car, Difficulty::Moderate, Overlap::Image, 0.0);
        assert_eq!(tp, 2);
        assert!((sim - 1.0).abs() < 1e-12);
        // And AOS of a half-flipped set: detections sorted by score, the flipped ones are the lower half.
        let mut frames = perfect(50);
        for f in &mut frames {
            f.det[1].alpha += std::f64::consts::PI;
        }
        let c = eval_class(
            &frames,
            Class::Car,
            Difficulty::Moderate,
            Overlap::Image,
            None,
            true,
        );
        let aos = c.aos.expect("aos");
        // Up to recall 0.5 only unflipped detections: similarity 1; at recall 1, mean similarity 0.5.
        assert!(
            (aos[20] - 1.0).abs() < 1e-9 && (aos[40] - 0.5).abs() < 1e-9,
            "{aos:?}"
        );
    }

    #[test]
    fn evaluable_follows_load_detections() {
        let mut d = det(0.0, 0.9);
        d.alpha = -10.0;
        d.box3d.location = [-1000.0, -1000.0, -1000.0];
        let e = evaluable(&[Frame {
            gt: vec![],
            det: vec![d],
        }]);
        assert!(e.image[0] && !e.ground[0] && !e.box3d[0] && !e.aos);
        assert!(!e.image[1]);
    }
}
