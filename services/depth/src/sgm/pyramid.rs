//! Coarse-to-fine SGM (`search = "coarse-to-fine"`): a full SGM on the 4x4-averaged pair with a quarter of
//! the disparities (2x2 and half where the disparity count is not a multiple of 128), then, at full
//! resolution, SGM over a window of [`WIN`] disparities per pixel placed around the scaled coarse
//! estimate (in the spirit of tSGM, Rothermel et al. 2012).
//!
//! The fine pass keeps the SGM recurrence of [`super::reference`] exactly, with disparities outside a
//! pixel's window treated as infinitely expensive: `L_r(p, d) = C(p, d) + min(L'(q, d), L'(q, d±1) + P1,
//! P2)`, where `q = p - r` and `L'(q, .) = L_r(q, .) - min L_r(q, .)` is the previous pixel's normalised
//! path cost, read at the disparities of `p`'s window (a lane of `q`'s window shifted by the difference
//! of the two windows' starts; lanes outside `q`'s window read as 255, which no minimum with `P2 <= 192`
//! can pick). With a window of every disparity (start 0, `WIN = num_disparities`) this is the textbook
//! recurrence term for term, which the tests check against the reference bit for bit; with moving
//! windows it is checked against [`reference_windowed`].
//!
//! Layout: the vertical pass runs per column stripe (one per thread): costs of each pixel's window into
//! a stripe-major cost store, the top-down path into a stripe-major u8 store, then the bottom-up path,
//! writing the two vertical paths' u16 sum. The horizontal pass runs per row: the left-right path into a
//! row buffer, then right-left fused with the sum of the four paths, the WTA and the sub-pixel parabola.
//! Every buffer is allocated in [`Pyramid::new`].
// Lane loops index several fixed-size arrays at once; that is what LLVM vectorises.
#![allow(clippy::needless_range_loop)]

use super::kernels::{Isa, multiversion};
use super::{
    CENSUS_RX, CENSUS_RY, COST_OUT_OF_VIEW, INVALID_DISP, Search, SgmConfig, p2_lut, subpixel,
};
use crate::DepthError;
use rayon::prelude::*;

/// Disparities searched per pixel at full resolution.
pub const WIN: usize = 32;
/// Margin (full-resolution pixels) added on each side of the coarse neighbourhood's disparity range.
const MARGIN: f32 = 3.0;
/// Rows the horizontal pass interleaves.
const ROWS: usize = 4;
/// One path state slot: `[255; WIN + 2]`, the `WIN` normalised costs, `[255; WIN + 2]`, so that the
/// previous pixel's window can be read shifted by up to `WIN + 1` lanes either way.
const SLOT: usize = 3 * WIN + 4;
const OFF: usize = WIN + 2;

/// Scratch and the coarse matcher of the coarse-to-fine search for one image size.
#[derive(Debug)]
pub(crate) struct Pyramid {
    w: usize,
    h: usize,
    nd: usize,
    /// Downsampling factor of the coarse level (2 or 4).
    f: usize,
    wc: usize,
    hc: usize,
    coarse: Box<super::Sgm>,
    half_l: Vec<u8>,
    half_r: Vec<u8>,
    coarse_disp: Vec<f32>,
    /// Window start per coarse pixel (from its 3x3 neighbourhood), then per full pixel.
    cstart: Vec<u16>,
    start: Vec<u16>,
    /// Column stripes of the vertical pass: width `sw`, stripe-major stores `[stripe][y][x - x0][WIN]`.
    sw: usize,
    cost: Vec<u8>,
    td: Vec<u8>,
    vsum: Vec<u16>,
    /// Per stripe: two row slots of path states (`2 * sw * SLOT`).
    vstate: Vec<Vec<u8>>,
    /// Per row task: the left-right path of the row (`w * WIN`) and two path state slots.
    hrows: Vec<HScratch>,
    rows_per_task: usize,
}

#[derive(Debug)]
struct HScratch {
    lr: Vec<u8>,
    state: Vec<u8>,
}

/// A fresh state buffer of `n` slots: every byte 255 (the in-window part is overwritten before use).
fn slots(n: usize) -> Vec<u8> {
    vec![u8::MAX; n * SLOT]
}

impl Pyramid {
    /// Validates that `cfg` allows a coarse level and builds it.
    pub(crate) fn new(w: usize, h: usize, cfg: &SgmConfig) -> Result<Self, DepthError> {
        let nd = cfg.num_disparities;
        if !nd.is_multiple_of(2 * super::LANES) || nd < WIN {
            return Err(DepthError::BadConfig {
                field: "num_disparities",
                value: nd as i64,
                expected: "a multiple of 64 with search = \"coarse-to-fine\"",
            });
        }
        if w < 4 || h < 4 {
            return Err(DepthError::BadConfig {
                field: "width/height",
                value: w.min(h) as i64,
                expected: "at least 4 pixels each with search = \"coarse-to-fine\"",
            });
        }
        // The coarse level: 4x4 averaged with a quarter of the disparities where they come in whole
        // blocks (128, 256, ...), else 2x2 with half (chosen on train: D1 5.37 % at 4x4, 5.36 % at
        // 2x2, for 40 % less time).
        let f = if nd.is_multiple_of(4 * super::LANES) && w >= 16 && h >= 16 {
            4
        } else {
            2
        };
        let (wc, hc) = (w / f, h / f);
        let coarse_cfg = SgmConfig {
            num_disparities: nd / f,
            search: Search::Full,
            // A quarter of the speckle size (chosen on train: D1 5.37 % against 5.42 % with the size
            // scaled by the `F * F` fewer pixels); holes filled so that every pixel gets a guess.
            speckle_size: cfg.speckle_size / 4,
            fill_holes: true,
            median: true,
            ..cfg.clone()
        };
        let threads = rayon::current_num_threads().max(1);
        let n_stripes = threads.clamp(1, w);
        let sw = w.div_ceil(n_stripes);
        let n_stripes = w.div_ceil(sw);
        let rows_per_task = h.div_ceil(threads.clamp(1, h));
        let n_tasks = h.div_ceil(rows_per_task);
        Ok(Self {
            w,
            h,
            nd,
            f,
            wc,
            hc,
            coarse: Box::new(super::Sgm::new(wc, hc, coarse_cfg)?),
            half_l: vec![0; wc * hc],
            half_r: vec![0; wc * hc],
            coarse_disp: vec![0.0; wc * hc],
            cstart: vec![0; wc * hc],
            start: vec![0; w * h],
            sw,
            cost: vec![0; w * h * WIN],
            td: vec![0; w * h * WIN],
            vsum: vec![0; w * h * WIN],
            vstate: (0..n_stripes).map(|_| slots(2 * sw)).collect(),
            hrows: (0..n_tasks)
                .map(|_| HScratch {
                    lr: vec![0; ROWS * w * WIN],
                    state: slots(2 * ROWS),
                })
                .collect(),
            rows_per_task,
        })
    }

    /// The coarse level: both images averaged `f x f`, matched with the full search, post-processed; the
    /// window start of every full-resolution pixel.
    pub(crate) fn guide(&mut self, left: &[u8], right: &[u8]) -> Result<(), DepthError> {
        let (w, wc, hc, f) = (self.w, self.wc, self.hc, self.f);
        for (src, dst) in [(left, &mut self.half_l), (right, &mut self.half_r)] {
            dst.par_chunks_mut(wc).enumerate().for_each(|(yc, row)| {
                for (xc, o) in row.iter_mut().enumerate() {
                    let mut s = 0u32;
                    for dy in 0..f {
                        let r = &src[(f * yc + dy) * w + f * xc..][..f];
                        s += r.iter().map(|&v| u32::from(v)).sum::<u32>();
                    }
                    *o = ((s + (f * f / 2) as u32) / (f * f) as u32) as u8;
                }
            });
        }
        self.coarse
            .compute(&self.half_l, &self.half_r, &mut self.coarse_disp)?;
        let (nd, cd) = (self.nd, &self.coarse_disp);
        self.cstart
            .par_chunks_mut(wc)
            .enumerate()
            .for_each(|(yc, row)| {
                for (xc, o) in row.iter_mut().enumerate() {
                    *o = window_start(cd, wc, hc, xc, yc, nd, f);
                }
            });
        let cs = &self.cstart;
        self.start
            .par_chunks_mut(w)
            .enumerate()
            .for_each(|(y, row)| {
                let yc = (y / f).min(hc - 1);
                for (x, o) in row.iter_mut().enumerate() {
                    *o = cs[yc * wc + (x / f).min(wc - 1)];
                }
            });
        Ok(())
    }

    /// The window starts of the last [`Pyramid::guide`] (tests).
    pub(crate) fn starts(&self) -> &[u16] {
        &self.start
    }

    /// Overrides the window starts (tests: windows chosen by the caller).
    pub(crate) fn set_starts(&mut self, s: &[u16]) {
        self.start.copy_from_slice(s);
    }

    /// The fine pass: four paths over each pixel's window, WTA and sub-pixel into `best`, `bcost` and
    /// `disp` (the left-right check is the caller's).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn fine(
        &mut self,
        isa: Isa,
        p1: u8,
        lut: &[u8; 256],
        census_l: &[u64],
        crr: &[u64],
        pad_l: &[u8],
        best: &mut [i32],
        bcost: &mut [u32],
        disp: &mut [f32],
    ) {
        let (w, h, nd, sw) = (self.w, self.h, self.nd, self.sw);
        let pw = w + 2 * CENSUS_RX;
        let geo = Geo { w, h, nd, pw, sw };
        let start = &self.start;
        let stripe = h * sw * WIN;
        self.cost
            .par_chunks_mut(stripe)
            .zip(self.td.par_chunks_mut(stripe))
            .zip(self.vsum.par_chunks_mut(stripe))
            .zip(self.vstate.par_iter_mut())
            .enumerate()
            .for_each(|(k, (((cost, td), vsum), state))| {
                vertical(
                    isa, geo, k, cost, td, vsum, state, start, census_l, crr, pad_l, p1, lut,
                );
            });
        let rpt = self.rows_per_task;
        let (cost, vsum) = (&self.cost, &self.vsum);
        disp.par_chunks_mut(rpt * w)
            .zip(best.par_chunks_mut(rpt * w))
            .zip(bcost.par_chunks_mut(rpt * w))
            .zip(self.hrows.par_iter_mut())
            .enumerate()
            .for_each(|(t, (((d, b), c), sc))| {
                let rows = d.len() / w;
                for i in (0..rows).step_by(ROWS) {
                    let n = ROWS.min(rows - i);
                    let r = i * w..(i + n) * w;
                    horizontal(
                        isa,
                        geo,
                        t * rpt + i,
                        n,
                        cost,
                        vsum,
                        start,
                        pad_l,
                        p1,
                        lut,
                        &mut sc.lr,
                        &mut sc.state,
                        &mut b[r.clone()],
                        &mut c[r.clone()],
                        &mut d[r],
                    );
                }
            });
    }
}

/// Window start of coarse pixel `(xc, yc)`: the window is centred on the range of `f` times the valid
/// coarse disparities of its 3x3 neighbourhood (plus [`MARGIN`]) when that range fits, else on `f` times
/// its own disparity; 0 when the neighbourhood has no valid disparity.
fn window_start(
    cd: &[f32],
    wc: usize,
    hc: usize,
    xc: usize,
    yc: usize,
    nd: usize,
    f: usize,
) -> u16 {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for y in yc.saturating_sub(1)..(yc + 2).min(hc) {
        for x in xc.saturating_sub(1)..(xc + 2).min(wc) {
            let d = cd[y * wc + x];
            if d > 0.0 {
                lo = lo.min(d);
                hi = hi.max(d);
            }
        }
    }
    if lo > hi {
        return 0;
    }
    let f = f as f32;
    let (lo, hi) = (f * lo - MARGIN, f * hi + MARGIN);
    let own = cd[yc * wc + xc];
    let centre = if hi - lo <= (WIN - 1) as f32 || own <= 0.0 {
        0.5 * (lo + hi)
    } else {
        f * own
    };
    let s = (centre - 0.5 * (WIN - 1) as f32).round();
    s.clamp(0.0, (nd - WIN) as f32) as u16
}

/// Image geometry for the kernels.
#[derive(Debug, Clone, Copy)]
struct Geo {
    w: usize,
    h: usize,
    nd: usize,
    pw: usize,
    sw: usize,
}

impl Geo {
    /// Index of pixel `(x, y)`'s window in the stripe-major stores.
    #[inline(always)]
    fn at(&self, x: usize, y: usize) -> usize {
        let k = x / self.sw;
        let x0 = k * self.sw;
        let ws = self.sw.min(self.w - x0);
        (k * self.h * self.sw + y * ws + (x - x0)) * WIN
    }
}

#[inline(always)]
fn pixel(img: &[u8], pw: usize, x: usize, y: usize) -> i32 {
    i32::from(img[(y + CENSUS_RY) * pw + x + CENSUS_RX])
}

/// The two state slots of a path as (previous, current) at step `i`: they swap every step.
#[inline(always)]
fn prev_cur<'a>(slots: &'a mut [&mut [u8]; 2], i: usize) -> (&'a [u8], &'a mut [u8]) {
    let [a, b] = slots;
    if i.is_multiple_of(2) {
        (&**b, &mut **a)
    } else {
        (&**a, &mut **b)
    }
}

/// What a horizontal path step reads.
#[derive(Clone, Copy)]
struct HPath<'a> {
    geo: Geo,
    cost: &'a [u8],
    start: &'a [u16],
    img: &'a [u8],
    p1: u8,
    lut: &'a [u8; 256],
}

impl HPath<'_> {
    /// Row slot `r` of the interleaved rows: pixel `p` from column `from` of the same row (None: the
    /// path starts at `p`).
    #[inline(always)]
    fn step(
        &self,
        prev: &[u8],
        cur: &mut [u8],
        r: usize,
        p: (usize, usize),
        from: Option<usize>,
    ) -> [u8; WIN] {
        let q = from.map(|x| (x, p.1));
        let (delta, p2) = link(self.geo, self.start, self.img, self.lut, p, q);
        let o = self.geo.at(p.0, p.1);
        step(
            &prev[r * SLOT..(r + 1) * SLOT],
            delta,
            &self.cost[o..o + WIN],
            self.p1,
            p2,
            &mut cur[r * SLOT..(r + 1) * SLOT],
        )
    }
}

/// How pixel `p` continues a path from `q` (None: `p` starts it): the start of `p`'s window minus
/// `q`'s, and the gradient-adapted P2 of their intensity step.
#[inline(always)]
fn link(
    geo: Geo,
    start: &[u16],
    img: &[u8],
    lut: &[u8; 256],
    p: (usize, usize),
    q: Option<(usize, usize)>,
) -> (Option<isize>, u8) {
    let Some(q) = q else {
        return (None, 0);
    };
    let (w, pw) = (geo.w, geo.pw);
    let di = (pixel(img, pw, p.0, p.1) - pixel(img, pw, q.0, q.1)).unsigned_abs();
    let d = start[p.1 * w + p.0] as isize - start[q.1 * w + q.0] as isize;
    (Some(d), lut[di as usize])
}

/// Costs of left pixel `x` for the window `s..s + WIN` (`crr_row`: the right census row reversed and
/// padded, as in [`super::kernels::cost_pixel`]).
#[inline(always)]
fn cost_win(cl: u64, crr_row: &[u64], x: usize, w: usize, s: usize, out: &mut [u8]) {
    let src = &crr_row[w - 1 - x + s..][..WIN];
    let mut r = [0u8; WIN];
    for i in 0..WIN {
        r[i] = (cl ^ src[i]).count_ones() as u8;
    }
    // Lanes with `s + i > x` look outside the right image.
    let first_out = (x + 1).saturating_sub(s).min(WIN);
    for v in &mut r[first_out..] {
        *v = COST_OUT_OF_VIEW;
    }
    out[..WIN].copy_from_slice(&r);
}

/// One path step over a window: `prev` is the previous pixel's state slot (normalised costs at lanes
/// `OFF..OFF + WIN`, 255 around), `delta` the start of this window minus the previous one's (`None` for
/// a path's first pixel). Writes the normalised result into `cur`'s slot and returns `L_r(p, .)`.
#[inline(always)]
fn step(
    prev: &[u8],
    delta: Option<isize>,
    cost: &[u8],
    p1: u8,
    p2: u8,
    cur: &mut [u8],
) -> [u8; WIN] {
    let mut c = [0u8; WIN];
    c.copy_from_slice(&cost[..WIN]);
    let mut l = [0u8; WIN];
    match delta {
        None => l = c,
        Some(dl) if dl.unsigned_abs() <= WIN + 1 => {
            let o = (OFF as isize + dl) as usize;
            let (mut a, mut lm, mut rp) = ([0u8; WIN], [0u8; WIN], [0u8; WIN]);
            a.copy_from_slice(&prev[o..o + WIN]);
            lm.copy_from_slice(&prev[o - 1..o - 1 + WIN]);
            rp.copy_from_slice(&prev[o + 1..o + 1 + WIN]);
            for i in 0..WIN {
                let t = a[i].min(lm[i].min(rp[i]).saturating_add(p1)).min(p2);
                l[i] = c[i].wrapping_add(t);
            }
        }
        // No lane of the previous window is within one disparity of this one.
        Some(_) => {
            for i in 0..WIN {
                l[i] = c[i].wrapping_add(p2);
            }
        }
    }
    let m = l.iter().fold(u8::MAX, |a, &b| a.min(b));
    let out = &mut cur[OFF..OFF + WIN];
    for i in 0..WIN {
        out[i] = l[i] - m;
    }
    l
}

/// Smallest of `WIN` u16, by halving (LLVM keeps each step in vector registers; a fold extracted
/// every lane).
#[inline(always)]
fn hmin16(t: &[u16; WIN]) -> u16 {
    let mut a = [0u16; WIN / 2];
    for i in 0..WIN / 2 {
        a[i] = t[i].min(t[i + WIN / 2]);
    }
    let mut b = [0u16; WIN / 4];
    for i in 0..WIN / 4 {
        b[i] = a[i].min(a[i + WIN / 4]);
    }
    let mut c = [0u16; WIN / 8];
    for i in 0..WIN / 8 {
        c[i] = b[i].min(b[i + WIN / 8]);
    }
    c.iter().fold(u16::MAX, |m, &v| m.min(v))
}

multiversion! {
    /// The vertical pass of column stripe `k`: costs, top-down (stored), then bottom-up with the sum of
    /// both into `vsum`.
    fn vertical(
        geo: Geo,
        k: usize,
        cost: &mut [u8],
        td: &mut [u8],
        vsum: &mut [u16],
        state: &mut [u8],
        start: &[u16],
        cl: &[u64],
        crr: &[u64],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, h, nd, sw, .. } = geo;
        let x0 = k * sw;
        let ws = sw.min(w - x0);
        let (s0, s1) = state.split_at_mut(sw * SLOT);
        let mut slots = [s0, s1];
        for y in 0..h {
            let crow = &crr[y * (w + nd)..(y + 1) * (w + nd)];
            let (prev, cur) = prev_cur(&mut slots, y);
            for xl in 0..ws {
                let x = x0 + xl;
                let s = usize::from(start[y * w + x]);
                let o = (y * ws + xl) * WIN;
                cost_win(cl[y * w + x], crow, x, w, s, &mut cost[o..o + WIN]);
                let (delta, p2) = link(geo, start, img, lut, (x, y), (y > 0).then(|| (x, y - 1)));
                let l = step(
                    &prev[xl * SLOT..(xl + 1) * SLOT],
                    delta,
                    &cost[o..o + WIN],
                    p1,
                    p2,
                    &mut cur[xl * SLOT..(xl + 1) * SLOT],
                );
                td[o..o + WIN].copy_from_slice(&l);
            }
        }
        for y in (0..h).rev() {
            let (prev, cur) = prev_cur(&mut slots, y);
            for xl in 0..ws {
                let x = x0 + xl;
                let o = (y * ws + xl) * WIN;
                let (delta, p2) = link(geo, start, img, lut, (x, y), (y + 1 < h).then(|| (x, y + 1)));
                let l = step(
                    &prev[xl * SLOT..(xl + 1) * SLOT],
                    delta,
                    &cost[o..o + WIN],
                    p1,
                    p2,
                    &mut cur[xl * SLOT..(xl + 1) * SLOT],
                );
                let t = &td[o..o + WIN];
                let v = &mut vsum[o..o + WIN];
                for i in 0..WIN {
                    v[i] = u16::from(t[i]) + u16::from(l[i]);
                }
            }
        }
    }
}

multiversion! {
    /// Rows `y0..y0 + n` (`n <= ROWS`) of the horizontal pass, interleaved pixel by pixel (each row's
    /// path is a chain of dependent steps; several rows at once keep the core busy): left-right into
    /// `lr`, then right-left with the sum of the four paths, the WTA (lowest disparity on ties) and the
    /// sub-pixel parabola.
    fn horizontal(
        geo: Geo,
        y0: usize,
        n: usize,
        cost: &[u8],
        vsum: &[u16],
        start: &[u16],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
        lr: &mut [u8],
        state: &mut [u8],
        best: &mut [i32],
        bcost: &mut [u32],
        disp: &mut [f32],
    ) {
        let Geo { w, nd, .. } = geo;
        let (s0, s1) = state.split_at_mut(ROWS * SLOT);
        let mut slots = [s0, s1];
        for x in 0..w {
            let (prev, cur) = prev_cur(&mut slots, x);
            for r in 0..n {
                let hp = HPath { geo, cost, start, img, p1, lut };
                let l = hp.step(prev, cur, r, (x, y0 + r), (x > 0).then(|| x - 1));
                let q = (r * w + x) * WIN;
                lr[q..q + WIN].copy_from_slice(&l);
            }
        }
        for x in (0..w).rev() {
            let (prev, cur) = prev_cur(&mut slots, x);
            for r in 0..n {
                let y = y0 + r;
                let hp = HPath { geo, cost, start, img, p1, lut };
                let l = hp.step(prev, cur, r, (x, y), (x + 1 < w).then(|| x + 1));
                let o = geo.at(x, y);
                let q = (r * w + x) * WIN;
                let (v, hl) = (&vsum[o..o + WIN], &lr[q..q + WIN]);
                let mut tot = [0u16; WIN];
                for i in 0..WIN {
                    tot[i] = v[i] + u16::from(hl[i]) + u16::from(l[i]);
                }
                let mn = hmin16(&tot);
                let mut mask = 0u32;
                for i in 0..WIN {
                    mask |= u32::from(tot[i] == mn) << i;
                }
                let bd = mask.trailing_zeros() as usize;
                let s = usize::from(start[y * w + x]);
                let px = r * w + x;
                // A winner on an edge of its window that is not an edge of the range: the minimum
                // probably lies outside the window.
                if (bd == 0 && s > 0) || (bd + 1 == WIN && s + WIN < nd) {
                    best[px] = -1;
                    bcost[px] = u32::MAX;
                    disp[px] = INVALID_DISP;
                    continue;
                }
                best[px] = (s + bd) as i32;
                bcost[px] = u32::from(mn);
                disp[px] = if bd > 0 && bd + 1 < WIN {
                    subpixel(s + bd, u32::from(tot[bd - 1]), u32::from(mn), u32::from(tot[bd + 1]))
                } else {
                    (s + bd) as f32
                };
            }
        }
    }
}

/// The windowed recurrence written the textbook way (u32, explicit infinity outside each window, full
/// cost volume), for the tests: the raw disparity (WTA, sub-pixel, no left-right check) of `left`
/// given every pixel's window start.
pub fn reference_windowed(
    left: &[u8],
    right: &[u8],
    w: usize,
    h: usize,
    cfg: &SgmConfig,
    start: &[u16],
) -> Vec<f32> {
    use super::reference::{census, cost_volume, path_order};
    let nd = cfg.num_disparities;
    let cl = census(left, w, h);
    let cr = census(right, w, h);
    let cost = cost_volume(&cl, &cr, w, h, nd);
    let lut = p2_lut(cfg);
    let p1 = u32::from(cfg.p1);
    const INF: u32 = u32::MAX / 4;
    let mut sum = vec![0u32; w * h * WIN];
    let mut lr = vec![0u32; w * h * WIN];
    for (dx, dy) in [(1isize, 0isize), (-1, 0), (0, 1), (0, -1)] {
        let (ys, xs) = (path_order(h, dy), path_order(w, dx));
        for &y in &ys {
            for &x in &xs {
                let p = y * w + x;
                let s = usize::from(start[p]);
                let (px, py) = (x as isize - dx, y as isize - dy);
                let inside = px >= 0 && py >= 0 && (px as usize) < w && (py as usize) < h;
                if !inside {
                    for i in 0..WIN {
                        lr[p * WIN + i] = u32::from(cost[p * nd + s + i]);
                    }
                    continue;
                }
                let q = py as usize * w + px as usize;
                let sq = usize::from(start[q]);
                let di = (i32::from(left[p]) - i32::from(left[q])).unsigned_abs() as usize;
                let p2 = u32::from(lut[di]);
                let pv: Vec<u32> = lr[q * WIN..(q + 1) * WIN].to_vec();
                let min_prev = pv.iter().copied().min().unwrap_or(0);
                // The previous path cost at disparity `d`, infinite outside `q`'s window.
                let prev = |d: isize| -> u32 {
                    if d >= sq as isize && d < (sq + WIN) as isize {
                        pv[d as usize - sq]
                    } else {
                        INF
                    }
                };
                for i in 0..WIN {
                    let d = (s + i) as isize;
                    let m = prev(d)
                        .min(prev(d - 1) + p1)
                        .min(prev(d + 1) + p1)
                        .min(min_prev + p2);
                    lr[p * WIN + i] = u32::from(cost[p * nd + s + i]) + m - min_prev;
                }
            }
        }
        for (a, b) in sum.iter_mut().zip(&lr) {
            *a += *b;
        }
    }
    let mut disp = vec![INVALID_DISP; w * h];
    for p in 0..w * h {
        let t = &sum[p * WIN..(p + 1) * WIN];
        let mut bd = 0;
        for i in 1..WIN {
            if t[i] < t[bd] {
                bd = i;
            }
        }
        let s = usize::from(start[p]);
        if (bd == 0 && s > 0) || (bd + 1 == WIN && s + WIN < nd) {
            continue;
        }
        disp[p] = if bd > 0 && bd + 1 < WIN {
            subpixel(s + bd, t[bd - 1], t[bd], t[bd + 1])
        } else {
            (s + bd) as f32
        };
    }
    disp
}
