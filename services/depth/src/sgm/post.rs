//! Disparity post-processing shared by the fast and the reference SGM: speckle filter, median 3x3 over
//! valid pixels, and the KITTI devkit's background interpolation for hole filling.
//!
//! [`PostProcessor::new`] allocates every buffer; [`PostProcessor::run`] allocates nothing.

use super::{INVALID_DISP, MIN_VALID_DISP, SgmConfig};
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
        // A winner at d = 0 means "farther than one quantum can tell": keep it valid under the
        // `<= 0 is invalid` convention of the wire and of KITTI PNGs.
        for d in disp.iter_mut() {
            if *d >= 0.0 {
                *d = d.max(MIN_VALID_DISP);
            }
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

    /// Median 3x3 of each valid pixel, where invalid neighbours count as the centre's value (so they
    /// neither pull the median nor spread); invalid pixels stay invalid, borders are replicated.
    /// A branch-free 19-exchange network (Devillard's `opt_med9`), vectorised along the row.
    pub fn median(&mut self, disp: &mut [f32]) {
        let (w, h) = (self.w, self.h);
        self.tmp.copy_from_slice(disp);
        let src = &self.tmp;
        disp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let r0 = &src[y.saturating_sub(1) * w..][..w];
            let r1 = &src[y * w..][..w];
            let r2 = &src[(y + 1).min(h - 1) * w..][..w];
            for (x, out) in row.iter_mut().enumerate() {
                let c = r1[x];
                if c < 0.0 {
                    continue;
                }
                let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let pick = |v: f32| if v < 0.0 { c } else { v };
                let mut p = [
                    pick(r0[xl]),
                    pick(r0[x]),
                    pick(r0[xr]),
                    pick(r1[xl]),
                    c,
                    pick(r1[xr]),
                    pick(r2[xl]),
                    pick(r2[x]),
                    pick(r2[xr]),
                ];
                *out = med9(&mut p);
            }
        });
    }
}

/// Median of 9 by Devillard's exchange network (unrolled, branch-free min/max).
#[inline(always)]
fn med9(p: &mut [f32; 9]) -> f32 {
    macro_rules! s2 {
        ($a:literal, $b:literal) => {{
            let (x, y) = (p[$a], p[$b]);
            p[$a] = if x < y { x } else { y };
            p[$b] = if x < y { y } else { x };
        }};
    }
    s2!(1, 2);
    s2!(4, 5);
    s2!(7, 8);
    s2!(0, 1);
    s2!(3, 4);
    s2!(6, 7);
    s2!(1, 2);
    s2!(4, 5);
    s2!(7, 8);
    s2!(0, 3);
    s2!(5, 8);
    s2!(4, 7);
    s2!(3, 6);
    s2!(1, 4);
    s2!(2, 5);
    s2!(4, 7);
    s2!(4, 2);
    s2!(6, 4);
    s2!(4, 2);
    p[4]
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

#[cfg(test)]
mod tests {
    use super::*;

    const I: f32 = INVALID_DISP;

    #[test]
    fn speckle_removes_small_islands_and_keeps_large_regions() {
        let (w, h) = (8, 4);
        // A 2-pixel island at disparity 30 inside a 30-pixel region at disparity 10 (steps <= 1).
        let mut d = vec![10.0f32; w * h];
        for (i, v) in d.iter_mut().enumerate() {
            *v += (i % 2) as f32 * 0.5;
        }
        d[9] = 30.0;
        d[10] = 30.5;
        let mut p = PostProcessor::new(w, h);
        p.speckle(&mut d, 5, 1.0);
        assert_eq!((d[9], d[10]), (I, I), "island removed");
        assert_eq!(
            d.iter().filter(|&&v| v >= 0.0).count(),
            w * h - 2,
            "region kept"
        );
        p.speckle(&mut d, 31, 1.0);
        assert!(
            d.iter().all(|&v| v == I),
            "a 30-pixel region is below a 31-pixel limit"
        );
    }

    #[test]
    fn fill_holes_takes_the_background_and_extrapolates() {
        let (w, h) = (6, 2);
        let mut d = vec![I, 20.0, I, I, 8.0, I, I, I, I, I, I, I];
        fill_holes(&mut d, w, h);
        // Row 0: the gap between 20 and 8 takes 8; the ends copy their neighbour. Row 1 (empty) copies
        // the column above.
        assert_eq!(&d[..6], &[20.0, 20.0, 8.0, 8.0, 8.0, 8.0]);
        assert_eq!(&d[6..], &d[..6].to_vec()[..]);
    }

    #[test]
    fn median_ignores_invalid_neighbours_and_keeps_invalid_pixels() {
        let (w, h) = (3, 3);
        let mut d = vec![1.0, 1.0, 1.0, 1.0, 9.0, I, 1.0, 1.0, I];
        let mut p = PostProcessor::new(w, h);
        p.median(&mut d);
        assert_eq!(d[4], 1.0, "outlier replaced by the median");
        assert_eq!((d[5], d[8]), (I, I), "invalid stays invalid");
    }
}
