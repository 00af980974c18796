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
    /// Speckle: region label (index of its root pixel, `u32::MAX` = none), the bands' union-find
    /// trees, region sizes and the cross-band union-find parents, all indexed by pixel.
    labels: Vec<u32>,
    region: Vec<u32>,
    size: Vec<u32>,
    parent: Vec<u32>,
    tmp: Vec<f32>,
}

impl PostProcessor {
    /// Allocates the scratch for `w x h` maps.
    pub fn new(w: usize, h: usize) -> Self {
        Self {
            w,
            h,
            labels: vec![u32::MAX; w * h],
            region: vec![0; w * h],
            size: vec![0; w * h],
            parent: vec![0; w * h],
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
    ///
    /// The top and bottom halves are labelled at the same time (scanline union-find within each half), then
    /// the regions that touch across the middle row are merged (union-find, sizes added), so the
    /// regions and their sizes are exactly those of a whole-image labelling.
    pub fn speckle(&mut self, disp: &mut [f32], max_size: usize, range: f32) {
        let (w, h) = (self.w, self.h);
        let m = h / 2;
        self.labels.fill(u32::MAX);
        {
            let (lt, lb) = self.labels.split_at_mut(m * w);
            let (rt, rb) = self.region.split_at_mut(m * w);
            let (st, sb) = self.size.split_at_mut(m * w);
            let (pt, pb) = self.parent.split_at_mut(m * w);
            let (dt, db) = disp.split_at(m * w);
            rayon::join(
                || label_band(dt, w, 0, lt, rt, st, pt, range),
                || label_band(db, w, m * w, lb, rb, sb, pb, range),
            );
        }
        if m > 0 {
            let find = |parent: &[u32], mut l: u32| {
                while parent[l as usize] != l {
                    l = parent[l as usize];
                }
                l
            };
            for x in 0..w {
                let (p, q) = ((m - 1) * w + x, m * w + x);
                let (lp, lq) = (self.labels[p], self.labels[q]);
                if lp == u32::MAX || lq == u32::MAX || (disp[p] - disp[q]).abs() > range {
                    continue;
                }
                let (a, b) = (find(&self.parent, lp), find(&self.parent, lq));
                if a != b {
                    self.parent[b as usize] = a;
                    self.size[a as usize] += self.size[b as usize];
                }
            }
        }
        let (labels, parent, size) = (&self.labels, &self.parent, &self.size);
        let max = max_size.min(u32::MAX as usize) as u32;
        disp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, d) in row.iter_mut().enumerate() {
                let mut l = labels[y * w + x];
                if l == u32::MAX {
                    continue;
                }
                while parent[l as usize] != l {
                    l = parent[l as usize];
                }
                if size[l as usize] < max {
                    *d = INVALID_DISP;
                }
            }
        });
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
            let at = |x: usize, xl: usize, xr: usize| {
                let c = r1[x];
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
                let m = med9(&mut p);
                if c < 0.0 { c } else { m }
            };
            // Interior columns select-only (no branch), so the row vectorises; the two border
            // columns replicate.
            if w >= 3 {
                let out = &mut row[1..w - 1];
                for (i, o) in out.iter_mut().enumerate() {
                    *o = at(i + 1, i, i + 2);
                }
            }
            row[0] = at(0, 0, 1.min(w - 1));
            if w > 1 {
                row[w - 1] = at(w - 1, w - 2, w - 1);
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

/// Connected-component labelling of one band of rows (`disp`, starting at global pixel `offset`):
/// every valid pixel gets, in `labels`, the global index of its region's root; `size[root]` is the
/// region's size within the band and `parent[root] = root` (both indexed by band pixel).
///
/// One scanline pass of union-find (each pixel joins its left and upper neighbours when the step is
/// within `range`, roots being the smaller index; path halving), then one pass that resolves every
/// pixel to its root and counts. `tree` is scratch of the band's size. Sequential memory access
/// only: 3-4x faster than the breadth-first flood fill it replaced, with the same regions.
#[allow(clippy::too_many_arguments)]
fn label_band(
    disp: &[f32],
    w: usize,
    offset: usize,
    labels: &mut [u32],
    tree: &mut [u32],
    size: &mut [u32],
    parent: &mut [u32],
    range: f32,
) {
    let n = disp.len();
    if n == 0 || w == 0 {
        return;
    }
    let find = |tree: &mut [u32], mut a: u32| -> u32 {
        while tree[a as usize] != a {
            let up = tree[tree[a as usize] as usize];
            tree[a as usize] = up;
            a = up;
        }
        a
    };
    let joins = |a: f32, b: f32| b >= 0.0 && (a - b).abs() <= range;
    for (y, row) in disp.chunks_exact(w).enumerate() {
        for (x, &d) in row.iter().enumerate() {
            let i = y * w + x;
            if d < 0.0 {
                continue;
            }
            // Joining the left neighbour: `i` is still alone, so it simply takes the left root.
            tree[i] = if x > 0 && joins(d, row[x - 1]) {
                find(tree, (i - 1) as u32)
            } else {
                i as u32
            };
            if y > 0 && joins(d, disp[i - w]) {
                let a = find(tree, (i - w) as u32);
                let b = find(tree, i as u32);
                if a != b {
                    let (lo, hi) = (a.min(b), a.max(b));
                    tree[hi as usize] = lo;
                }
            }
        }
    }
    size.fill(0);
    for i in 0..n {
        if disp[i] < 0.0 {
            continue;
        }
        let r = find(tree, i as u32);
        labels[i] = (offset as u32) + r;
        size[r as usize] += 1;
        parent[r as usize] = (offset as u32) + r;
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

    /// The whole-image flood fill the banded version must reproduce.
    fn speckle_serial(d: &mut [f32], w: usize, h: usize, max: usize, range: f32) {
        let mut seen = vec![false; w * h];
        for s in 0..w * h {
            if seen[s] || d[s] < 0.0 {
                continue;
            }
            seen[s] = true;
            let mut region = vec![s];
            let mut i = 0;
            while i < region.len() {
                let p = region[i];
                i += 1;
                let (x, y) = (p % w, p / w);
                let mut nb = Vec::new();
                if x > 0 {
                    nb.push(p - 1);
                }
                if x + 1 < w {
                    nb.push(p + 1);
                }
                if y > 0 {
                    nb.push(p - w);
                }
                if y + 1 < h {
                    nb.push(p + w);
                }
                for q in nb {
                    if !seen[q] && d[q] >= 0.0 && (d[q] - d[p]).abs() <= range {
                        seen[q] = true;
                        region.push(q);
                    }
                }
            }
            if region.len() < max {
                for q in region {
                    d[q] = I;
                }
            }
        }
    }

    #[test]
    fn banded_speckle_equals_whole_image_flood_fill() {
        let mut s = 12345u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for case in 0..40 {
            let (w, h) = (5 + (rnd() % 30) as usize, 1 + (rnd() % 25) as usize);
            // Few disparity levels and holes, so regions snake across the middle row.
            let d: Vec<f32> = (0..w * h)
                .map(|_| match rnd() % 5 {
                    0 => I,
                    k => (k as f32) * 1.5,
                })
                .collect();
            let max = 1 + (rnd() % 12) as usize;
            let mut a = d.clone();
            let mut b = d.clone();
            PostProcessor::new(w, h).speckle(&mut a, max, 1.6);
            speckle_serial(&mut b, w, h, max, 1.6);
            assert_eq!(a, b, "case {case}: {w}x{h}, max {max}");
        }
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

    /// The median against a sort of the nine values, on random maps with holes (borders included).
    #[test]
    fn median_equals_a_sorted_window() {
        let mut s = 777u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for case in 0..20 {
            let (w, h) = (1 + (rnd() % 40) as usize, 1 + (rnd() % 9) as usize);
            let d: Vec<f32> = (0..w * h)
                .map(|_| match rnd() % 4 {
                    0 => I,
                    _ => (rnd() % 1000) as f32 / 8.0,
                })
                .collect();
            let mut got = d.clone();
            PostProcessor::new(w, h).median(&mut got);
            for y in 0..h {
                for x in 0..w {
                    let c = d[y * w + x];
                    if c < 0.0 {
                        assert_eq!(got[y * w + x], c, "case {case}: invalid pixel changed");
                        continue;
                    }
                    let mut v = Vec::new();
                    for dy in [-1i64, 0, 1] {
                        for dx in [-1i64, 0, 1] {
                            let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
                            let xx = (x as i64 + dx).clamp(0, w as i64 - 1) as usize;
                            let n = d[yy * w + xx];
                            v.push(if n < 0.0 { c } else { n });
                        }
                    }
                    v.sort_by(f32::total_cmp);
                    assert_eq!(got[y * w + x], v[4], "case {case}: {w}x{h} at ({x}, {y})");
                }
            }
        }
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
