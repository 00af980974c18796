//! prop3d-kitti: KITTI dataset I/O (object, odometry, stereo 2012/2015 and road layouts) and the
//! official object-detection evaluation (`prop3d eval`).
//!
//! Every reader is strict: a malformed file is a [`KittiError`] naming the file, the line and the field.

mod calib;
pub mod cli;
mod dataset;
mod error;
pub mod eval;
mod image;
mod label;
mod lists;
mod velodyne;

pub use calib::{
    CalibFile, OdometryCalib, parse_object_calib, read_cam_to_cam_calib, read_object_calib,
    read_odometry_calib,
};
pub use dataset::{ObjectLayout, find_kitti_root, kitti_root, split_frame_arg};
pub use error::{KittiError, Result};
pub use image::{
    Image, ROAD_DONT_CARE, ROAD_NO, ROAD_YES, check_pair, decode_png_into, decode_stereo_pair_into,
    png_info, read_disparity_png, read_png, read_road_mask, read_stereo_pair, write_disparity_png,
};
pub use label::{
    Object, ObjectType, parse_labels, read_labels, read_labels_all, read_results, write_labels,
};
pub use lists::{parse_plane, read_id_list, read_plane};
pub use velodyne::{read_velodyne, read_velodyne_into, velodyne_point_count, write_velodyne};

pub use prop3d_geometry::{Box2d, Box3d, Calibration};
