//! The proposal stage's part of the offline commands: `--variant`, and proposals as KITTI result rows
//! (`<id>.txt`, one box per line, score = -energy) for `prop3d eval --proposals`. The commands that need
//! a frame's cloud and plane (`prop3d proposals`, `prop3d detect`) live in `prop3d-pipeline`, which runs
//! the depth and ground stages' processors before this one.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use prop3d_frames::Proposal;

use crate::model::{CLASS_NAMES, Variant};

/// `--variant`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum VariantArg {
    ClassDependent,
    ClassIndependent,
}

impl From<VariantArg> for Variant {
    fn from(v: VariantArg) -> Self {
        match v {
            VariantArg::ClassDependent => Variant::ClassDependent,
            VariantArg::ClassIndependent => Variant::ClassIndependent,
        }
    }
}

/// One proposal as a KITTI result line (truncation/occlusion -1, score = -energy).
pub fn kitti_line(p: &Proposal) -> String {
    let name = CLASS_NAMES.get(p.class as usize).copied().unwrap_or("Car");
    let alpha = prop3d_geometry::alpha(p.yaw, p.location[0], p.location[2]);
    format!(
        "{name} -1 -1 {alpha:.4} {:.2} {:.2} {:.2} {:.2} {:.3} {:.3} {:.3} {:.3} {:.3} {:.3} {:.4} {:.5}",
        p.bbox2d[0],
        p.bbox2d[1],
        p.bbox2d[2],
        p.bbox2d[3],
        p.size[0],
        p.size[1],
        p.size[2],
        p.location[0],
        p.location[1],
        p.location[2],
        p.yaw,
        -p.energy
    )
}

/// Writes proposals as a KITTI result file.
pub fn write_result(path: &Path, props: &[Proposal]) -> Result<()> {
    let mut text = String::with_capacity(props.len() * 96);
    for p in props {
        let _ = writeln!(text, "{}", kitti_line(p));
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}
