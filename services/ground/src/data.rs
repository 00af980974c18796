//! Offline data plumbing shared by the commands: the depth frames they work on ([`DepthFrames`], made by
//! the depth stage's processor in `prop3d-pipeline`), LIDAR-derived ground labels, road-mask labels, and
//! the oracle plane from ground-truth boxes.

use std::path::Path;

use anyhow::{Context, Result, bail};
use prop3d_frames::{DepthFrame, DepthHeader, PixelFormat};
use prop3d_kitti::ObjectType;

use crate::estimator::{GroundEstimator, Mode, StereoCamera, StereoInput};
use crate::mlp::Mlp;
use crate::plane::{self, Moments};

/// One KITTI frame as the depth stage publishes it: the `DepthFrame` header and payload (disparity,
/// stereo points, LIDAR points in the rectified camera frame, and the left image).
#[derive(Debug, Clone, Copy)]
pub struct DepthFrameRef<'a> {
    pub header: &'a DepthHeader,
    pub payload: &'a [f32],
}

impl<'a> DepthFrameRef<'a> {
    /// The validated view of the payload.
    pub fn view(&self) -> Result<prop3d_frames::DepthView<'a>> {
        DepthFrame::view(self.header, self.payload).context("depth frame")
    }

    /// The left camera pair of the frame's calibration.
    pub fn camera(&self) -> Result<StereoCamera> {
        StereoCamera::from_projections(&self.header.calib.p2, &self.header.calib.p3)
            .context("calibration")
    }

    /// The classifier's input: the left image and the disparity map.
    pub fn stereo_input(&self) -> Result<StereoInput<'a>> {
        let view = self.view()?;
        if self.header.width == 0 || view.image.is_empty() {
            bail!("the depth frame has no disparity map or no left image");
        }
        Ok(StereoInput {
            image: view.image,
            channels: PixelFormat::from_u32(self.header.image_format)
                .map_or(3, PixelFormat::channels),
            disparity: Some(view.disparity),
        })
    }

    /// The frame's LIDAR points (rectified camera frame, cropped as the depth stage crops them).
    pub fn lidar_points(&self) -> Result<&'a [[f32; 4]]> {
        Ok(self.view()?.lidar_points.as_chunks::<4>().0)
    }

    /// The disparity map's (= the image's) size.
    pub fn size(&self) -> (usize, usize) {
        (self.header.width as usize, self.header.height as usize)
    }
}

/// Where the offline commands get depth: the depth stage's own output for a KITTI frame. This crate
/// does not run the depth stage (no stage crate depends on another); `prop3d-pipeline` implements this
/// with the depth stage's processor and the pipeline's `[depth]` config, so that the road classifier is
/// trained and evaluated on the depth frames the daemon gets.
pub trait DepthFrames {
    /// The depth frame of frame `id` of the KITTI object- or road-layout folder `dir`, in `mode`, carrying
    /// the left image. With `disparity` (a KITTI disparity PNG, value / 256) that map takes the place of
    /// the depth stage's stereo matching (development: ground-truth disparity).
    fn depth_frame(
        &mut self,
        dir: &Path,
        id: &str,
        mode: Mode,
        disparity: Option<&Path>,
    ) -> Result<DepthFrameRef<'_>>;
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
    lidar: &[[f32; 4]],
    cam: &StereoCamera,
    out: &mut Vec<Option<bool>>,
) -> Option<[f32; 4]> {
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
