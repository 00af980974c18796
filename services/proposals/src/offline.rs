//! Offline frame plumbing for the commands (`prop3d proposals`, `prop3d train ...`): loading a KITTI frame,
//! its point cloud for a mode (stereo: the depth stage's SGM; LIDAR: Velodyne in the rectified camera
//! frame, cropped to the image; hybrid: the LIDAR cloud drives the potentials), and the road plane as the
//! pipeline itself estimates it (the ground stage's library), or `planes/ID.txt` for development.

use std::path::Path;

use anyhow::{Context, Result, bail};
use prop3d_ground::data::{self, Frame, StereoDepth};
use prop3d_ground::estimator::{GroundEstimator, Mode};
use prop3d_kitti::Calibration;

/// Where the road plane comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlaneSource {
    /// The ground stage's estimate for the mode (what the running pipeline uses).
    Estimate,
    /// `planes/ID.txt` of the dataset (development only; 000000-000009 have them).
    File,
}

/// A frame ready for the proposal stage.
#[derive(Debug)]
pub struct LoadedFrame {
    pub id: String,
    pub calib: Calibration,
    pub width: u32,
    pub height: u32,
    /// The cloud driving the potentials, rectified camera frame.
    pub points: Vec<[f32; 4]>,
    pub plane: [f32; 4],
    /// Ground-stage flags (1 valid, 2 fallback); 1 for planes from files.
    pub plane_flags: u32,
    /// The SGM disparity (stereo and hybrid modes), `width * height`, 0 = none.
    pub disparity: Option<Vec<f32>>,
}

impl LoadedFrame {
    /// P2 as a row-major f64 array.
    pub fn p2(&self) -> [f64; 12] {
        self.calib.to_arrays().0
    }
}

/// LIDAR points (rectified frame) in front of the camera that project inside the image.
pub fn crop_to_image(
    calib: &Calibration,
    pts: &[[f32; 4]],
    width: u32,
    height: u32,
) -> Vec<[f32; 4]> {
    pts.iter()
        .filter(|p| {
            if !(p[2] > 0.5 && p.iter().all(|v| v.is_finite())) {
                return false;
            }
            let (u, v, w) = calib.rect_to_image([p[0] as f64, p[1] as f64, p[2] as f64]);
            w > 0.0 && u >= 0.0 && u < width as f64 && v >= 0.0 && v < height as f64
        })
        .copied()
        .collect()
}

/// Back-projects every valid disparity (`> 0`) into the rectified camera frame (intensity = 0).
pub fn disparity_to_points(calib: &Calibration, disp: &[f32], width: u32) -> Vec<[f32; 4]> {
    let w = width as usize;
    let mut out = Vec::with_capacity(disp.len());
    for (i, &d) in disp.iter().enumerate() {
        if d > 0.0 && d.is_finite() {
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            if let Some(p) = calib.disparity_to_rect(u, v, d as f64) {
                out.push([p[0] as f32, p[1] as f32, p[2] as f32, 0.0]);
            }
        }
    }
    out
}

/// Loads frames of one mode, keeping the SGM matcher and the ground estimator between frames.
#[derive(Debug)]
pub struct FrameLoader {
    pub mode: Mode,
    pub plane_source: PlaneSource,
    ground_model: Option<std::path::PathBuf>,
    sgm: Option<StereoDepth>,
    ground: Option<(usize, usize, GroundEstimator)>,
}

impl FrameLoader {
    /// `ground_model`: the road classifier for stereo/hybrid planes (default: the shipped one).
    pub fn new(
        mode: Mode,
        plane_source: PlaneSource,
        ground_model: Option<std::path::PathBuf>,
    ) -> Self {
        Self {
            mode,
            plane_source,
            ground_model,
            sgm: None,
            ground: None,
        }
    }

    /// Loads frame `id` of the KITTI object folder `dir`.
    pub fn load(&mut self, dir: &Path, id: &str) -> Result<LoadedFrame> {
        let need_right = self.mode != Mode::Lidar;
        let need_lidar = self.mode != Mode::Stereo;
        let frame = data::load_frame(dir, id, need_right, need_lidar)
            .with_context(|| format!("loading frame {id} from {}", dir.display()))?;
        let (width, height) = (frame.width as u32, frame.height as u32);
        let disparity = if self.mode == Mode::Lidar {
            None
        } else {
            Some(data::stereo_disparity(&frame, &mut self.sgm)?.to_vec())
        };
        let points = match self.mode {
            Mode::Stereo => {
                let disp = disparity.as_deref().context("stereo disparity")?;
                disparity_to_points(&frame.calib, disp, width)
            }
            Mode::Lidar | Mode::Hybrid => {
                let lidar = frame
                    .lidar_rect
                    .as_ref()
                    .with_context(|| format!("frame {id}: no velodyne scan"))?;
                crop_to_image(&frame.calib, lidar, width, height)
            }
        };
        let (plane, plane_flags) = match self.plane_source {
            PlaneSource::File => {
                let path = prop3d_kitti::ObjectLayout::new(dir).planes(id);
                let p = prop3d_kitti::read_plane(&path)?;
                ([p[0] as f32, p[1] as f32, p[2] as f32, p[3] as f32], 1)
            }
            PlaneSource::Estimate => self.estimate_plane(&frame, disparity.as_deref())?,
        };
        Ok(LoadedFrame {
            id: id.to_string(),
            calib: frame.calib,
            width,
            height,
            points,
            plane,
            plane_flags,
            disparity,
        })
    }

    fn estimate_plane(
        &mut self,
        frame: &Frame,
        disparity: Option<&[f32]>,
    ) -> Result<([f32; 4], u32)> {
        let size = (frame.width, frame.height);
        if self.ground.as_ref().is_none_or(|g| (g.0, g.1) != size) {
            let mlp = if self.mode == Mode::Lidar {
                data::unused_mlp()
            } else {
                prop3d_ground::cli::load_model(self.ground_model.as_deref())?
            };
            let est = data::estimator_for(Default::default(), mlp, frame)?;
            self.ground = Some((size.0, size.1, est));
        }
        let Some((_, _, est)) = self.ground.as_mut() else {
            bail!("ground estimator")
        };
        let out = prop3d_ground::cli::estimate(est, frame, self.mode, disparity)
            .with_context(|| format!("frame {}: ground plane", frame.id))?;
        Ok((out.plane, out.flags))
    }
}
