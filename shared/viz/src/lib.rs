//! prop3d-viz: pictures of prop3d results, as PNG.
//!
//! - [`scene`]: one frame: the left image with the 2D boxes and the projected 3D boxes (the eight corners
//!   through `P2` in the rectified camera frame), coloured by class, with scores; beside it a bird's-eye
//!   view with the point cloud, the same boxes, the ground plane's visible extent and a range grid.
//! - [`plot`]: line plots (precision-recall and recall curves beside the SVGs of `prop3d eval`,
//!   latency over time from a run).
//! - [`frame`]: a pipeline frame (depth frame, plane, detections) as a [`scene::Scene`].
//! - [`canvas`]: the drawing surface (tiny-skia paths, text in the shipped DejaVu Sans Mono).
//!
//! Depends on: prop3d-geometry, prop3d-frames (the wire types it draws), image, tiny-skia, ab_glyph. Nothing here runs on a stage's frame path:
//! `prop3d view`, `detect --viz` and `run --viz` draw after a frame's work, or in another process.

pub mod canvas;
pub mod frame;
pub mod plot;
pub mod scene;

pub use canvas::{Canvas, Pen, Rgba};
pub use frame::{Cloud, FramePainter, FramePicture, detection_object};
pub use plot::{Chart, ChartSeries, latency_chart};
pub use scene::{Class, ImageRef, Layout, Object, Options, Renderer, Scene};

/// What can go wrong when drawing.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// A canvas of zero or absurd size.
    #[error("cannot make a {width}x{height} picture")]
    CanvasSize { width: u32, height: u32 },
    /// The compiled-in font does not parse (a build problem).
    #[error("the compiled-in font does not parse")]
    Font,
    /// An image buffer that does not match its size.
    #[error(
        "image of {width}x{height}x{channels} needs {} bytes, got {bytes} (channels must be 1 or 3)",
        *width as usize * *height as usize * *channels as usize
    )]
    Image {
        width: u32,
        height: u32,
        channels: u32,
        bytes: usize,
    },
    /// A point cloud whose length is not a multiple of 4 floats.
    #[error("point cloud of {len} floats is not x, y, z, w quadruples")]
    Cloud { len: usize },
    /// A plot with an empty or non-finite axis range.
    #[error("plot {title:?}: bad {axis} range {range:?}")]
    Range {
        title: String,
        axis: &'static str,
        range: (f64, f64),
    },
    /// A frame that cannot be drawn (a bad depth frame, no image, a bad calibration).
    #[error("frame {id}: {reason}")]
    Frame { id: String, reason: String },
    /// The PNG could not be written.
    #[error("writing {path}: {source}")]
    Write {
        path: std::path::PathBuf,
        #[source]
        source: image::ImageError,
    },
}
