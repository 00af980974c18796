//! Shared by the scoring tests: the bundled KITTI frame and proposals made from its labels.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use prop3d_frames::{Calib, ObjectClass, Proposal};
use prop3d_kitti::ObjectType;
use prop3d_scoring::{FrameInput, Scorer};

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

pub fn model(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// deploy/sample/kitti/object/training frame 000107: image, calib, labels.
pub struct Frame {
    pub pixels: Vec<u8>,
    pub width: u32,
    pub height: u32,
    pub calib: Calib,
    pub proposals: Vec<Proposal>,
}

pub fn frame() -> Frame {
    let dir = repo().join("deploy/sample/kitti/object/training");
    let img = prop3d_kitti::read_png(&dir.join("image_2/000107.png")).expect("image");
    assert_eq!(img.channels, 3);
    let cal = prop3d_kitti::read_object_calib(&dir.join("calib/000107.txt")).expect("calib");
    let (p2, p3, r0_rect, tr_velo_to_cam) = cal.to_arrays();
    let calib = Calib {
        p2,
        p3,
        r0_rect,
        tr_velo_to_cam,
    };
    let labels =
        prop3d_kitti::read_labels(&dir.join("label_2_partial/000107.txt")).expect("labels");
    let mut proposals = Vec::new();
    // Each labelled box, and the box shifted 1 m sideways, as 3DOP-like proposals (yaw 0).
    for o in &labels {
        let class = match o.kind {
            ObjectType::Car => ObjectClass::Car,
            ObjectType::Pedestrian => ObjectClass::Pedestrian,
            ObjectType::Cyclist => ObjectClass::Cyclist,
            _ => continue,
        };
        for dx in [0.0, 1.0] {
            let b = &o.box3d;
            let mut shifted = *b;
            shifted.location[0] += dx;
            shifted.rotation_y = 0.0;
            let Some(bb) = shifted.project_to_image(&cal, img.width, img.height) else {
                continue;
            };
            proposals.push(Proposal {
                class: class as u32,
                template: 0,
                location: shifted.location.map(|v| v as f32),
                size: [b.h as f32, b.w as f32, b.l as f32],
                yaw: 0.0,
                energy: -1.0,
                bbox2d: bb.to_f32(),
            });
        }
    }
    proposals.sort_by_key(|p| p.class);
    assert!(!proposals.is_empty());
    Frame {
        pixels: img.data,
        width: img.width,
        height: img.height,
        calib,
        proposals,
    }
}

/// The frame as the scorer's input, with the flat road plane (and `disparity` for RGB-HHA models).
pub fn input<'a>(f: &'a Frame, disparity: Option<&'a [f32]>) -> FrameInput<'a> {
    FrameInput {
        pixels: &f.pixels,
        width: f.width,
        height: f.height,
        channels: 3,
        calib: &f.calib,
        disparity,
        plane: Some([0.0, -1.0, 0.0, 1.65]),
        lidar_points: None,
    }
}

/// Asserts that two scorers' last raw outputs are within `tol` of each other, output by output.
pub fn assert_outputs_close(a: &Scorer, b: &Scorer, tol: f32, what: &str) {
    let (ra, rb) = (a.last_outputs(), b.last_outputs());
    assert_eq!(ra.selected, rb.selected, "{what}");
    for (name, x, y) in [
        ("cls_prob", ra.cls_prob, rb.cls_prob),
        ("box_deltas", ra.box_deltas, rb.box_deltas),
        ("orientation", ra.orientation, rb.orientation),
    ] {
        assert_eq!(x.len(), y.len(), "{what} {name}");
        let worst = x
            .iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= tol, "{what} {name}: max diff {worst}");
    }
}
