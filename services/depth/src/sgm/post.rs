//! Disparity post-processing shared by the fast and the reference SGM: speckle filter, median 3x3 over
//! valid pixels, and the KITTI devkit's background interpolation for hole filling.
//!
//! [`PostProcessor::new`] allocates every buffer; [`PostProcessor::run`] allocates nothing.

use super::{INVALID_DISP, SgmConfig};
use rayon::prelude::*;

/// Scratch for post-processing one `width x height` disparity map.
#[derive(Debug)]
pub struct PostProcessor {
    w: usize,
    h: usize,
    visited: Vec<bool>,
    region: Vec<u32>,
    tmp: Vec<f32>,
}

impl PostProcessor {
    /// Allocates the scratch for `w x h` maps.
    pub fn new(w: usize, h: usize) -> Self {
        Self {
            w,
            h,
            visited: vec![false; w * h],
            region: vec![0; w * h],
            tmp: vec![0.0; w * h],
        }
    }

    /// Applies the filters `cfg` enables, in place. `disp.len()` must be `w * h` (the caller checked).
    pub fn run(&mut self, disp: &mut [f32], cfg: &SgmConfig) {
        if disp.len() != self.w * self.h {
            return;
        }
        if cfg.speckle_size > 0 {
            self.speckle(disp, cfg.speckle_size, cfg.speckle_range);
        }
        if cfg.median {
            self.median(disp);
        }
        if cfg.fill_holes {
            fill_holes(disp, self.w, self.h);
        }
    }

    /// Invalidates 4-connected regions (neighbour steps <= `range`) of fewer than `max_size` pixels.
    pub fn speckle(&mut self, disp: &mut [f32], max_size: usize, range: f32) {
        let (w, h) = (self.w, self.h);
        self.visited.fill(false);
        for start in 0..w * h {
            if self.visited[start] || disp[start] < 0.0 {
                continue;
            }
            self.visited[start] = true;
            self.region[0] = start as u32;
            let (mut head, mut len) = (0usize, 1usize);
            while head < len {
                let p = self.region[head] as usize;
                head += 1;
                let dp = disp[p];
                let (x, y) = (p % w, p / w);
                let mut visit = |q: usize| {
                    if !self.visited[q] && disp[q] >= 0.0 && (disp[q] - dp).abs() <= range {
                        self.visited[q] = true;
                        self.region[len] = q as u32;
                        len += 1;
                    }
                };
                if x > 0 {
                    visit(p - 1);
                }
                if x + 1 < w {
                    visit(p + 1);
                }
                if y > 0 {
                    visit(p - w);
                }
                if y + 1 < h {
                    visit(p + w);
                }
            }
            if len < max_size {
                for &q in &self.region[..len] {
                    disp[q as usize] = INVALID_DISP;
                }
            }
        }
    }

    /// Median of the valid pixels of each 3x3 window whose centre is valid (invalid stays invalid).
    pub fn median(&mut self, disp: &mut [f32]) {
        let (w, h) = (self.w, self.h);
        self.tmp.copy_from_slice(disp);
        let src = &self.tmp;
        disp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, out) in row.iter_mut().enumerate() {
                if src[y * w + x] < 0.0 {
                    continue;
                }
                let mut v = [0f32; 9];
                let mut n = 0;
                for yy in y.saturating_sub(1)..(y + 2).min(h) {
                    for xx in x.saturating_sub(1)..(x + 2).min(w) {
                        let s = src[yy * w + xx];
                        if s >= 0.0 {
                            // insertion sort while gathering
                            let mut i = n;
                            while i > 0 && v[i - 1] > s {
                                v[i] = v[i - 1];
                                i -= 1;
                            }
                            v[i] = s;
                            n += 1;
                        }
                    }
                }
                *out = v[n / 2];
            }
        });
    }
}

/// KITTI devkit `interpolateBackground`: along each row, an invalid run between two valid pixels takes
/// the smaller of the two (background) disparities; runs touching a row end take the nearest valid value;
/// then columns are extrapolated to the top and bottom. Leaves a map with no valid pixel unchanged.
pub fn fill_holes(disp: &mut [f32], w: usize, h: usize) {
    if disp.len() != w * h || w == 0 {
        return;
    }
    disp.par_chunks_mut(w).for_each(|row| {
        let mut count = 0usize;
        for u in 0..w {
            if row[u] >= 0.0 {
                if count >= 1 {
                    let (u1, u2) = (u - count, u - 1);
                    if u1 > 0 && u2 < w - 1 {
                        let v = row[u1 - 1].min(row[u2 + 1]);
                        row[u1..=u2].fill(v);
                    }
                }
                count = 0;
            } else {
                count += 1;
            }
        }
        if let Some(first) = row.iter().position(|&d| d >= 0.0) {
            let v = row[first];
            row[..first].fill(v);
        }
        if let Some(last) = row.iter().rposition(|&d| d >= 0.0) {
            let v = row[last];
            row[last + 1..].fill(v);
        }
    });
    for u in 0..w {
        if let Some(top) = (0..h).find(|&v| disp[v * w + u] >= 0.0) {
            let d = disp[top * w + u];
            for v in 0..top {
                disp[v * w + u] = d;
            }
        }
        if let Some(bottom) = (0..h).rev().find(|&v| disp[v * w + u] >= 0.0) {
            let d = disp[bottom * w + u];
            for v in bottom + 1..h {
                disp[v * w + u] = d;
            }
        }
    }
}
