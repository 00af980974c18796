//! The bench frame of `benches/scoring.rs` and `examples/scoring_time.rs`: the bundled KITTI frame
//! (000107, 1242x375) with `n` synthetic car-, pedestrian- and cyclist-sized proposals.

use std::path::Path;

use prop3d_frames::{Calib, Proposal};
use prop3d_geometry::Box3d;
use prop3d_scoring::FrameInput;

pub struct Frame {
    pub pixels: Vec<u8>,
    pub width: u32,
    pub height: u32,
    pub calib: Calib,
    pub proposals: Vec<Proposal>,
}

/// `n` car-sized boxes on the road plane (y = 1.65 m), spread over 5-60 m and the field of view, in
/// three class groups like the proposal stage's output.
pub fn frame(n: usize) -> Frame {
    let dir =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/sample/kitti/object/training");
    let img = prop3d_kitti::read_png(&dir.join("image_2/000107.png")).expect("image");
    let cal = prop3d_kitti::read_object_calib(&dir.join("calib/000107.txt")).expect("calib");
    let (p2, p3, r0_rect, tr_velo_to_cam) = cal.to_arrays();
    let sizes = [[1.5, 1.6, 3.9], [1.75, 0.6, 0.8], [1.7, 0.6, 1.75]];
    let mut proposals = Vec::with_capacity(n);
    let mut i = 0usize;
    while proposals.len() < n {
        let class = (proposals.len() * 3 / n) as u32;
        let z = 5.0 + (i % 56) as f64;
        let x = ((i / 56) % 21) as f64 - 10.0;
        let yaw = if i.is_multiple_of(2) {
            0.0
        } else {
            std::f64::consts::FRAC_PI_2
        };
        i += 1;
        let s = sizes[class as usize];
        let b = Box3d::new([x * z / 20.0, 1.65, z], s[0], s[1], s[2], yaw);
        let Some(bb) = b.project_to_image(&cal, img.width, img.height) else {
            continue;
        };
        proposals.push(Proposal {
            class,
            template: 0,
            location: b.location.map(|v| v as f32),
            size: s.map(|v| v as f32),
            yaw: yaw as f32,
            energy: -(i as f32),
            bbox2d: bb.to_f32(),
        });
    }
    Frame {
        pixels: img.data,
        width: img.width,
        height: img.height,
        calib: Calib {
            p2,
            p3,
            r0_rect,
            tr_velo_to_cam,
        },
        proposals,
    }
}

impl Frame {
    /// The scorer's input: the left image and calibration (no disparity, plane or points).
    pub fn input(&self) -> FrameInput<'_> {
        FrameInput {
            pixels: &self.pixels,
            width: self.width,
            height: self.height,
            channels: 3,
            calib: &self.calib,
            disparity: None,
            plane: None,
            lidar_points: None,
        }
    }
}
