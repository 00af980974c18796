#![no_main]
//! The KITTI reader behind `kitti_velodyne` (see fuzz/harness/kitti.rs).

#[path = "../harness/kitti.rs"]
mod harness;

libfuzzer_sys::fuzz_target!(|data: &[u8]| harness::velodyne(data));
