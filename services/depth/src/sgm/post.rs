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
    /// Speckle: per band, one row of horizontal and one of vertical join flags (`4 * w`).
    joins: Vec<u8>,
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
            joins: vec![0; 4 * w],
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
        {
            let (lt, lb) = self.labels.split_at_mut(m * w);
            let (rt, rb) = self.region.split_at_mut(m * w);
            let (st, sb) = self.size.split_at_mut(m * w);
            let (pt, pb) = self.parent.split_at_mut(m * w);
            let (dt, db) = disp.split_at(m * w);
            let (jt, jb) = self.joins.split_at_mut(2 * w);
            rayon::join(
                || label_band(dt, w, 0, lt, rt, st, pt, jt, range),
                || label_band(db, w, m * w, lb, rb, sb, pb, jb, range),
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
            // Neighbours mostly share a label: resolve each run of equal labels once.
            let (mut prev, mut small) = (u32::MAX, false);
            for (d, &l) in row.iter_mut().zip(&labels[y * w..][..w]) {
                if l == u32::MAX {
                    continue;
                }
                if l != prev {
                    prev = l;
                    let mut r = l;
                    while parent[r as usize] != r {
                        r = parent[r as usize];
                    }
                    small = size[r as usize] < max;
                }
                if small {
                    *d = INVALID_DISP;
                }
            }
        });
    }

    /// Median 3x3 of each valid pixel, where invalid neighbours count as the centre's value (so they
    /// neither pull the median nor spread); invalid pixels stay invalid, borders are replicated.
    /// A branch-free 19-exchange network (Devillard's `opt_med9`) over blocks of [`MED_LANES`] pixels
    /// in fixed-size arrays, which LLVM turns into vector min/max (the last block of a row is moved
    /// back to end at the last interior column and recomputes a few outputs, from the same input).
    pub fn median(&mut self, disp: &mut [f32]) {
        let (w, h) = (self.w, self.h);
        self.tmp.copy_from_slice(disp);
        let src = &self.tmp;
        disp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let r0 = &src[y.saturating_sub(1) * w..][..w];
            let r1 = &src[y * w..][..w];
            let r2 = &src[(y + 1).min(h - 1) * w..][..w];
            // One output per column `x`, from columns `xl` and `xr` either side (replicated at a border).
            let at = |x: usize, xl: usize, xr: usize| {
                let c = r1[x];
                let mut p = [
                    [r0[xl]],
                    [r0[x]],
                    [r0[xr]],
                    [r1[xl]],
                    [c],
                    [r1[xr]],
                    [r2[xl]],
                    [r2[x]],
                    [r2[xr]],
                ];
                med9(&mut p, [c])[0]
            };
            if w >= MED_LANES + 2 {
                for k in 0..(w - 2).div_ceil(MED_LANES) {
                    let x0 = (1 + k * MED_LANES).min(w - 1 - MED_LANES);
                    let ld = |r: &[f32], o: usize| -> [f32; MED_LANES] {
                        let mut v = [0.0; MED_LANES];
                        v.copy_from_slice(&r[o..o + MED_LANES]);
                        v
                    };
                    let c = ld(r1, x0);
                    let mut p = [
                        ld(r0, x0 - 1),
                        ld(r0, x0),
                        ld(r0, x0 + 1),
                        ld(r1, x0 - 1),
                        c,
                        ld(r1, x0 + 1),
                        ld(r2, x0 - 1),
                        ld(r2, x0),
                        ld(r2, x0 + 1),
                    ];
                    row[x0..x0 + MED_LANES].copy_from_slice(&med9(&mut p, c));
                }
            } else if w >= 3 {
                for (x, o) in row.iter_mut().enumerate().take(w - 1).skip(1) {
                    *o = at(x, x - 1, x + 1);
                }
            }
            row[0] = at(0, 0, 1.min(w - 1));
            if w > 1 {
                row[w - 1] = at(w - 1, w - 2, w - 1);
            }
        });
    }
}

/// Pixels per block of the median.
const MED_LANES: usize = 4;

/// Lane-wise median 3x3 for [`PostProcessor::median`]: `p` holds the nine neighbourhoods (row-major),
/// `c` the centres. An invalid neighbour is replaced by the centre, then Devillard's exchange network
/// (unrolled, branch-free min/max) runs; an invalid centre is returned as it is.
#[inline(always)]
fn med9<const L: usize>(p: &mut [[f32; L]; 9], c: [f32; L]) -> [f32; L] {
    for v in p.iter_mut() {
        for i in 0..L {
            if v[i] < 0.0 {
                v[i] = c[i];
            }
        }
    }
    macro_rules! s2 {
        ($a:literal, $b:literal) => {{
            for i in 0..L {
                let (x, y) = (p[$a][i], p[$b][i]);
                p[$a][i] = if x < y { x } else { y };
                p[$b][i] = if x < y { y } else { x };
            }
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
    let mut out = p[4];
    for i in 0..L {
        if c[i] < 0.0 {
            out[i] = c[i];
        }
    }
    out
}

/// Connected-component labelling of one band of rows (`disp`, starting at global pixel `offset`):
/// every valid pixel gets, in `labels`, the global index of its region's root (`u32::MAX` for an
/// invalid one); `size[root]` is the region's size within the band and `parent[root] = root` (both
/// indexed by band pixel).
///
/// Run-based union-find: each row is first cut into runs (consecutive valid pixels whose steps are
/// within `range`), each run a node named by its first pixel, with its length as size; then every
/// pixel that joins the pixel above unites the two runs (skipped when the pair of runs is the one
/// just united, the common case along a boundary), the smaller root winning and the sizes added;
/// path halving. A last pass writes every pixel's root. `labels` holds run names until then; `tree`
/// and `size` are only read at run names, so neither needs clearing. `joins` is scratch for one row
/// of horizontal and one of vertical join flags (`2 * w`), computed in vectorised loops first, so
/// the run pass has no data-dependent branch. Sequential memory access only, and one find per run
/// pair instead of one per pixel.
#[allow(clippy::too_many_arguments)]
fn label_band(
    disp: &[f32],
    w: usize,
    offset: usize,
    labels: &mut [u32],
    tree: &mut [u32],
    size: &mut [u32],
    parent: &mut [u32],
    joins: &mut [u8],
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
    let (hj, vj) = joins.split_at_mut(w);
    // `a` and `b` both valid and within `range`; non-short-circuit, so the flag loops vectorise.
    let join = |a: f32, b: f32| u8::from((a >= 0.0) & (b >= 0.0) & ((a - b).abs() <= range));
    for (y, row) in disp.chunks_exact(w).enumerate() {
        let base = y * w;
        hj[0] = 0;
        for x in 1..w {
            hj[x] = join(row[x], row[x - 1]);
        }
        // Runs, branch-free: a valid pixel that does not join its left neighbour starts a run (its
        // own index); a run's size is its length. `tree` and `size` written at other pixels are
        // never read.
        let (mut run, mut end) = (base, base);
        for (x, &d) in row.iter().enumerate() {
            let i = base + x;
            let valid = d >= 0.0;
            run = if valid & (hj[x] == 0) { i } else { run };
            end = if valid { i } else { end };
            tree[i] = i as u32;
            size[run] = (end + 1 - run) as u32;
            labels[i] = if valid { run as u32 } else { u32::MAX };
        }
        if y == 0 {
            continue;
        }
        let above = &disp[base - w..base];
        for x in 0..w {
            vj[x] = join(row[x], above[x]);
        }
        let mut last = (u32::MAX, u32::MAX);
        for x in 0..w {
            if vj[x] == 0 {
                continue;
            }
            let pair = (labels[base - w + x], labels[base + x]);
            if pair == last {
                continue;
            }
            last = pair;
            let a = find(tree, pair.0);
            let b = find(tree, pair.1);
            if a != b {
                let (lo, hi) = (a.min(b), a.max(b));
                tree[hi as usize] = lo;
                size[lo as usize] += size[hi as usize];
            }
        }
    }
    let (mut prev, mut root) = (u32::MAX, 0u32);
    for i in 0..n {
        if disp[i] < 0.0 {
            continue;
        }
        let l = labels[i];
        if l != prev {
            prev = l;
            root = find(tree, l);
            parent[root as usize] = (offset as u32) + root;
        }
        labels[i] = (offset as u32) + root;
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
            let (w, h) = (5 + (rnd() % 60) as usize, 1 + (rnd() % 25) as usize);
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
        for case in 0..40 {
            let (w, h) = (1 + (rnd() % 70) as usize, 1 + (rnd() % 9) as usize);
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
