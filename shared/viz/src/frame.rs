//! A pipeline frame as a picture: the depth frame (its image, calibration and cloud, as the depth stage
//! publishes it), the ground stage's plane and the scoring stage's detections, drawn by a [`Renderer`].
//! `prop3d view`, `detect --viz` and the `run --viz` painter all go through [`FramePainter`].

use std::fmt::Write as _;
use std::path::Path;

use prop3d_frames::{DepthFrame, DepthHeader, Detection, GroundPlane, PixelFormat};
use prop3d_geometry::{Box3d, Calibration, Plane};

use crate::VizError;
use crate::scene::{Class, ImageRef, Object, Options, Renderer, Scene};

/// Which of the depth frame's clouds to draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cloud {
    Stereo,
    Lidar,
}

/// One frame to draw.
#[derive(Debug, Clone, Copy)]
pub struct FramePicture<'a> {
    /// The frame's name in the title and the file (`000360`).
    pub id: &'a str,
    /// The input mode, for the title (`stereo`, `lidar`, `hybrid`).
    pub mode: &'a str,
    pub header: &'a DepthHeader,
    pub payload: &'a [f32],
    pub cloud: Cloud,
    pub plane: Option<GroundPlane>,
    /// The scoring stage's detections.
    pub detections: &'a [Detection],
    /// More boxes: ground truth, or detections read from result files.
    pub others: &'a [Object],
}

/// A [`Detection`] as a box to draw.
pub fn detection_object(d: &Detection) -> Object {
    Object {
        class: Class::from_index(d.class),
        score: Some(d.score),
        box3d: Box3d::new(
            d.location.map(f64::from),
            f64::from(d.size[0]),
            f64::from(d.size[1]),
            f64::from(d.size[2]),
            f64::from(d.rotation_y),
        ),
        bbox2d: Some(d.bbox2d.map(f64::from)),
        truth: false,
    }
}

/// Draws frames, reusing its buffers.
#[derive(Debug)]
pub struct FramePainter {
    renderer: Renderer,
    objects: Vec<Object>,
    title: String,
}

impl FramePainter {
    pub fn new(opts: Options) -> Result<Self, VizError> {
        Ok(Self {
            renderer: Renderer::new(opts)?,
            objects: Vec::with_capacity(256),
            title: String::with_capacity(128),
        })
    }

    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }

    /// Draws `f` into the renderer's canvas.
    pub fn render(&mut self, f: &FramePicture<'_>) -> Result<(), VizError> {
        let view = DepthFrame::view(f.header, f.payload).map_err(|e| VizError::Frame {
            id: f.id.to_string(),
            reason: e.to_string(),
        })?;
        let h = view.header;
        let channels =
            PixelFormat::from_u32(h.image_format).map_or(0, PixelFormat::channels) as u32;
        if view.image.is_empty() || channels == 0 {
            return Err(VizError::Frame {
                id: f.id.to_string(),
                reason: "the depth frame carries no image to draw on".into(),
            });
        }
        let c = &h.calib;
        let calib =
            Calibration::from_arrays(&c.p2, &c.p3, &c.r0_rect, &c.tr_velo_to_cam).map_err(|e| {
                VizError::Frame {
                    id: f.id.to_string(),
                    reason: format!("calibration: {e}"),
                }
            })?;
        let (points, cloud) = match f.cloud {
            Cloud::Stereo => (view.stereo_points, "stereo"),
            Cloud::Lidar => (view.lidar_points, "LIDAR"),
        };
        let plane = f.plane.and_then(|p| {
            Plane::from_coeffs([
                f64::from(p.normal[0]),
                f64::from(p.normal[1]),
                f64::from(p.normal[2]),
                f64::from(p.offset),
            ])
        });
        self.objects.clear();
        self.objects.extend_from_slice(f.others);
        self.objects
            .extend(f.detections.iter().map(detection_object));
        let n_truth = f.others.iter().filter(|o| o.truth).count();
        let n_det = self.objects.len() - n_truth;
        self.title.clear();
        let _ = write!(
            self.title,
            "frame {}   {} mode   {n_det} detections   {n_truth} ground-truth boxes",
            f.id, f.mode
        );
        let scene = Scene {
            title: &self.title,
            image: ImageRef {
                width: h.image_width,
                height: h.image_height,
                channels,
                pixels: view.image,
            },
            calib: &calib,
            points,
            cloud,
            plane,
            objects: &self.objects,
        };
        self.renderer.render(&scene)
    }

    /// Draws `f` and writes the PNG `path`.
    pub fn paint(&mut self, f: &FramePicture<'_>, path: &Path) -> Result<(), VizError> {
        self.render(f)?;
        self.renderer.canvas().write_png(path)
    }
}
