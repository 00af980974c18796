//! Offline data plumbing shared by the commands: loading KITTI frames, stereo depth by the depth stage's
//! SGM, LIDAR-derived ground labels, and the oracle plane from ground-truth boxes.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use prop3d_kitti::{Calibration, ObjectLayout, ObjectType};

use crate::estimator::{GroundConfig, GroundEstimator, StereoCamera};
use crate::mlp::Mlp;
use crate::plane::{self, Moments};

/// One loaded frame.
#[derive(Debug)]
pub struct Frame {
    pub id: String,
    pub width: usize,
    pub height: usize,
    pub left_rgb: Vec<u8>,
    pub right_rgb: Option<Vec<u8>>,
    pub calib: Calibration,
    /// LIDAR points in the rectified camera frame.
    pub lidar_rect: Option<Vec<[f32; 4]>>,
}

impl Frame {
    pub fn camera(&self) -> Result<StereoCamera> {
        let (p2, p3, _, _) = self.calib.to_arrays();
        StereoCamera::from_projections(&p2, &p3)
            .with_context(|| format!("frame {}: calibration", self.id))
    }
}

/// Split `DIR/ID` into the dataset folder and the frame id.
pub fn split_frame_arg(frame: &Path) -> Result<(PathBuf, String)> {
    let id = frame
        .file_name()
        .and_then(|s| s.to_str())
        .with_context(|| format!("--frame {}: expected DIR/ID", frame.display()))?
        .to_owned();
    let dir = frame
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .to_path_buf();
    Ok((dir, id))
}

/// Load a frame of a KITTI object- or road-layout folder. `need_right` / `need_lidar` make the
/// corresponding file mandatory; otherwise it is loaded when present.
pub fn load_frame(dir: &Path, id: &str, need_right: bool, need_lidar: bool) -> Result<Frame> {
    let layout = ObjectLayout::new(dir);
    let left_path = layout.image_2(id);
    let left = prop3d_kitti::read_png(&left_path)?;
    if left.channels != 3 {
        bail!(
            "{}: expected an RGB image, got {} channels",
            left_path.display(),
            left.channels
        );
    }
    let (width, height) = (left.width as usize, left.height as usize);
    let right_path = layout.image_3(id);
    let right_rgb = if need_right || right_path.exists() {
        let right = prop3d_kitti::read_png(&right_path)?;
        if right.width != left.width || right.height != left.height || right.channels != 3 {
            bail!(
                "{}: {}x{}x{} does not match the left image {}x{}x3",
                right_path.display(),
                right.width,
                right.height,
                right.channels,
                width,
                height
            );
        }
        Some(right.data)
    } else {
        None
    };
    let calib = prop3d_kitti::read_object_calib(&layout.calib(id))?;
    let velo_path = layout.velodyne(id);
    let lidar_rect = if need_lidar || velo_path.exists() {
        let velo = prop3d_kitti::read_velodyne(&velo_path)?;
        let mut rect = vec![[0.0f32; 4]; velo.len()];
        calib.velo_points_to_rect(&velo, &mut rect);
        Some(rect)
    } else {
        None
    };
    Ok(Frame {
        id: id.to_owned(),
        width,
        height,
        left_rgb: left.data,
        right_rgb,
        calib,
        lidar_rect,
    })
}

/// Stereo disparity of the left image with the depth stage's SGM (default configuration).
#[derive(Debug)]
pub struct StereoDepth {
    sgm: prop3d_depth::sgm::Sgm,
    gl: Vec<u8>,
    gr: Vec<u8>,
    pub disparity: Vec<f32>,
}

impl StereoDepth {
    pub fn new(width: usize, height: usize) -> Result<Self> {
        let sgm =
            prop3d_depth::sgm::Sgm::new(width, height, prop3d_depth::sgm::SgmConfig::default())
                .context("creating the SGM matcher")?;
        Ok(Self {
            sgm,
            gl: vec![0; width * height],
            gr: vec![0; width * height],
            disparity: vec![0.0; width * height],
        })
    }

    pub fn compute(&mut self, left_rgb: &[u8], right_rgb: &[u8]) -> Result<&[f32]> {
        prop3d_depth::sgm::rgb_to_gray(left_rgb, &mut self.gl).context("left image to grey")?;
        prop3d_depth::sgm::rgb_to_gray(right_rgb, &mut self.gr).context("right image to grey")?;
        self.sgm
            .compute(&self.gl, &self.gr, &mut self.disparity)
            .context("SGM")?;
        Ok(&self.disparity)
    }

    pub fn size(&self) -> (usize, usize) {
        (self.sgm.width(), self.sgm.height())
    }
}

/// Disparity for a frame: SGM, reusing `cache` when the size matches.
pub fn stereo_disparity<'a>(
    frame: &Frame,
    cache: &'a mut Option<StereoDepth>,
) -> Result<&'a [f32]> {
    let right = frame
        .right_rgb
        .as_ref()
        .with_context(|| format!("frame {}: no right image (image_3)", frame.id))?;
    if cache
        .as_ref()
        .is_none_or(|c| c.size() != (frame.width, frame.height))
    {
        *cache = Some(StereoDepth::new(frame.width, frame.height)?);
    }
    let Some(sd) = cache.as_mut() else {
        bail!("SGM cache")
    };
    sd.compute(&frame.left_rgb, right)
}

/// A ground-truth plane: total least squares through the footprints (4 bottom corners) of the labelled
/// boxes (the paper's "oracle", Sec. 5). `None` with fewer than `min_objects` objects.
pub fn oracle_plane(label_path: &Path, min_objects: usize) -> Result<Option<([f32; 4], usize)>> {
    let objects = prop3d_kitti::read_labels(label_path)?;
    let mut m = Moments::default();
    let mut n = 0;
    for o in objects.iter().filter(|o| o.kind != ObjectType::DontCare) {
        // Corners 0-3 are the bottom face (KITTI location is the bottom centre).
        for p in &o.box3d.corners()[..4] {
            m.add(p[0], p[1], p[2]);
        }
        n += 1;
    }
    if n < min_objects {
        return Ok(None);
    }
    Ok(m.plane().map(|(p, _)| (p, n)))
}

/// LIDAR-derived superpixel labels for an object frame: fit the LIDAR ground plane (LIDAR mode of the
/// stage), project the LIDAR points into the image, and call a superpixel ground when at least
/// `MIN_LIDAR_HITS` of its points are within `GROUND_BAND_M` of the plane for >= 80 % of them, non-ground
/// when <= 20 %, unlabelled otherwise. Returns `None` when the LIDAR fit fails the gate.
pub const MIN_LIDAR_HITS: u32 = 3;
pub const GROUND_BAND_M: f32 = 0.15;

pub fn lidar_labels(
    est: &mut GroundEstimator,
    frame: &Frame,
    cam: &StereoCamera,
    out: &mut Vec<Option<bool>>,
) -> Option<[f32; 4]> {
    let lidar = frame.lidar_rect.as_ref()?;
    let res = est.process_lidar(0, lidar);
    if res.flags != crate::FLAG_VALID {
        return None;
    }
    let pl = res.plane;
    let slic = est.slic();
    let (w, h) = (slic.width(), slic.height());
    let ds = f64::from(slic.config().downsample);
    let n = slic.count();
    let mut hits = vec![0u32; n];
    let mut near = vec![0u32; n];
    for p in lidar {
        if p[2] < 1.0 {
            continue;
        }
        let Some((u, v)) = cam.project(p) else {
            continue;
        };
        let (x, y) = ((u + 0.5) / ds, (v + 0.5) / ds);
        if !(x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64) {
            continue;
        }
        let l = slic.labels()[y as usize * w + x as usize] as usize;
        hits[l] += 1;
        let d = pl[0] * p[0] + pl[1] * p[1] + pl[2] * p[2] + pl[3];
        if d.abs() < GROUND_BAND_M {
            near[l] += 1;
        }
    }
    out.clear();
    out.extend(hits.iter().zip(&near).map(|(&hn, &nn)| {
        if hn < MIN_LIDAR_HITS {
            return None;
        }
        let f = nn as f32 / hn as f32;
        if f >= 0.8 {
            Some(true)
        } else if f <= 0.2 {
            Some(false)
        } else {
            None
        }
    }));
    Some(pl)
}

/// Road-mask superpixel labels: road when >= 70 % of the evaluated pixels are road, non-road when
/// <= 30 %, unlabelled otherwise (or when fewer than half its pixels are evaluated).
pub fn mask_labels(
    est: &GroundEstimator,
    mask: &prop3d_kitti::Image<u8>,
    out: &mut Vec<Option<bool>>,
) {
    let slic = est.slic();
    let (w, h) = (slic.width(), slic.height());
    let ds = slic.config().downsample as usize;
    let n = slic.count();
    let mut road = vec![0u32; n];
    let mut eval = vec![0u32; n];
    let mut total = vec![0u32; n];
    for y in 0..h {
        for x in 0..w {
            let l = slic.labels()[y * w + x] as usize;
            total[l] += 1;
            let (mx, my) = ((x * ds + ds / 2) as u32, (y * ds + ds / 2) as u32);
            match mask.get(mx, my, 0) {
                Some(prop3d_kitti::ROAD_YES) => {
                    road[l] += 1;
                    eval[l] += 1;
                }
                Some(prop3d_kitti::ROAD_NO) => eval[l] += 1,
                _ => {}
            }
        }
    }
    out.clear();
    out.extend((0..n).map(|l| {
        if eval[l] == 0 || eval[l] * 2 < total[l] {
            return None;
        }
        let f = road[l] as f32 / eval[l] as f32;
        if f >= 0.7 {
            Some(true)
        } else if f <= 0.3 {
            Some(false)
        } else {
            None
        }
    }));
}

/// An estimator with a model that is never used (LIDAR mode and label derivation).
pub fn estimator_for(cfg: GroundConfig, mlp: Mlp, frame: &Frame) -> Result<GroundEstimator> {
    GroundEstimator::new(cfg, mlp, frame.width, frame.height)
        .with_context(|| format!("frame {}: creating the estimator", frame.id))
}

/// A placeholder network for label derivation and LIDAR mode, where no classification happens.
pub fn unused_mlp() -> Mlp {
    use crate::features::FEATURE_DIM;
    Mlp {
        mean: [0.0; FEATURE_DIM],
        inv_std: [1.0; FEATURE_DIM],
        w1: [[0.0; FEATURE_DIM]; FEATURE_DIM],
        b1: [0.0; FEATURE_DIM],
        w2: [0.0; FEATURE_DIM],
        b2: 0.0,
        threshold: 0.5,
    }
}

/// Find `rel` (e.g. `deploy/models/ground-mlp-v1.json`) in the current directory or an ancestor, then
/// next to this crate's workspace.
pub fn find_upwards(rel: &str) -> Option<PathBuf> {
    let from_cwd = std::env::current_dir()
        .ok()
        .and_then(|d| d.ancestors().map(|a| a.join(rel)).find(|p| p.exists()));
    from_cwd.or_else(|| {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .ancestors()
            .map(|a| a.join(rel))
            .find(|p| p.exists())
    })
}

/// The frames of `stereo2015_to_object.txt` with their split (`train` / `val`).
pub fn stereo_frames(kitti: &Path) -> Result<Vec<(String, String)>> {
    let path = kitti.join("object/stereo2015_to_object.txt");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = l.split_whitespace().collect();
        let [_, id, split] = f.as_slice() else {
            bail!(
                "{}:{}: expected `stereo_id object_id split`, got {l:?}",
                path.display(),
                i + 1
            );
        };
        out.push(((*id).to_owned(), (*split).to_owned()));
    }
    Ok(out)
}

/// Angle / height-at-20-m errors of `p` against `q`.
pub fn errors(p: &[f32; 4], q: &[f32; 4]) -> (f32, f32) {
    (
        plane::normal_angle_deg(p, q),
        plane::height_error_at(p, q, 20.0),
    )
}
