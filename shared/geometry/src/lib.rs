//! prop3d-geometry: the KITTI camera model, the KITTI 3D box, IoU in 2D / bird's-eye view / 3D, and
//! ground-plane helpers.
//!
//! Coordinate frames follow KITTI:
//! - *Velodyne*: x forward, y left, z up (metres).
//! - *Rectified camera* (camera 0 after `R0_rect`): x right, y down, z forward (metres). Labels, the
//!   ground plane and every point cloud on the wire are in this frame.
//! - *Image*: pixel coordinates of the left colour camera (image_2), obtained with `P2`.
//!
//! Everything here is plain data and plain functions over slices; nothing allocates on the per-frame path
//! except where a `Vec` is returned explicitly.

mod box3d;
mod calib;
mod iou;
mod plane;
mod scalar;

pub use box3d::{Box2d, Box3d, alpha, rotation_y_from_alpha, wrap_angle};
pub use calib::{Calibration, GeometryError};
pub use iou::{
    area2d, bev_intersection, bev_iou, bev_iou_one_to_many, box2d_intersection, box2d_iou,
    box3d_intersection, box3d_iou, box3d_iou_one_to_many, convex_polygon_area,
    convex_polygon_intersection, intersection2d, iou2d, vertical_overlap,
};
pub use plane::{Plane, fit_plane, fit_plane_weighted};
pub use scalar::Real;

/// Re-export of the nalgebra version the public types use.
pub use nalgebra;
