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
    CalibFile, OdometryCalib, parse_cam_to_cam_calib, parse_object_calib, parse_odometry_calib,
    read_cam_to_cam_calib, read_object_calib, read_odometry_calib,
};
pub use dataset::{ObjectLayout, find_kitti_root, kitti_root, split_frame_arg};
pub use error::{KittiError, Result};
pub use image::{
    Image, MAX_IMAGE_SIDE, ROAD_DONT_CARE, ROAD_NO, ROAD_YES, check_pair, decode_png_bytes_into,
    decode_png_into, decode_stereo_pair_into, parse_disparity_png, parse_png, png_info,
    png_info_bytes, read_disparity_png, read_png, read_road_mask, read_stereo_pair,
    write_disparity_png,
};
pub use label::{
    Object, ObjectType, parse_labels, parse_labels_all, parse_results, read_labels,
    read_labels_all, read_results, write_labels,
};
pub use lists::{parse_id_list, parse_plane, read_id_list, read_plane};
pub use velodyne::{
    parse_velodyne_into, read_velodyne, read_velodyne_into, velodyne_point_count, write_velodyne,
};

pub use prop3d_geometry::{Box2d, Box3d, Calibration};
