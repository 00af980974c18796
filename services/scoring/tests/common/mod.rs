//! Shared by the scoring tests: the bundled KITTI frame and proposals made from its labels.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use prop3d_frames::{Calib, ObjectClass, Proposal};
use prop3d_kitti::ObjectType;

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
