//! prop3d-kitti
