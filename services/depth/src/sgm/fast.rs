//! The fast SGM: same arithmetic as [`super::reference`], reorganised for memory traffic and cores.
//!
//! - The cost volume is never stored: census costs are recomputed per pixel in each pass (62-bit XOR +
//!   popcount, vectorised), which is cheaper than writing and re-reading 60 MB.
//! - Pass 1 (top to bottom) runs the top-down path (and, with 8 paths, the two top diagonals) and stores
//!   it: one byte per `(x, y, d)` for 4 paths (a single path fits a byte), u16 sums for 8 paths. With 4
//!   paths the columns split into independent stripes, one rayon task each, with no synchronisation.
//! - Pass 2 (bottom to top) runs, per row, the bottom-up path(s) in column stripes, then left-right and
//!   right-left at the same time (`rayon::join`), then the WTA in stripes, then the row's left-right check.
//! - Every buffer is allocated in [`Sgm::new`]; [`Sgm::compute`] allocates nothing.
// Lane loops index several fixed-size arrays at once; that is what LLVM vectorises.
#![allow(clippy::needless_range_loop)]

use super::kernels::{
    Isa, LANES, census_row, cost_pixel, ld8, ld16, min_u8, multiversion, path_step,
};
use super::post::PostProcessor;
use super::{
    CENSUS_RX, CENSUS_RY, INVALID_DISP, Paths, SgmConfig, check_len, lr_check_row, p2_lut, subpixel,
};
use crate::DepthError;
use rayon::prelude::*;

/// Semi-global matcher for one image size, with all scratch allocated.
#[derive(Debug)]
pub struct Sgm {
    w: usize,
    h: usize,
    nd: usize,
    cfg: SgmConfig,
    isa: Isa,
    lut: [u8; 256],
    /// Stripe width in columns (the number of stripes is the rayon thread count).
    sw: usize,
    pw: usize,
    pad_l: Vec<u8>,
    pad_r: Vec<u8>,
    census_l: Vec<u64>,
    census_r: Vec<u64>,
    /// Right census, each row reversed and padded by `nd`: row stride `w + nd`.
    crr: Vec<u64>,
    /// Pass-1 result, stripe-major `[stripe][y][x - x0][d]`: u8 with 4 paths, u16 with 8.
    store8: Vec<u8>,
    store16: Vec<u16>,
    /// Per-column minimum of the vertical path state: pass 1 (`w`), pass 2 (two row slots of `w`).
    vmin1: Vec<u8>,
    vmin2: Vec<u8>,
    /// Per-stripe cost scratch (`nd` each).
    cost_tmp: Vec<u8>,
    /// Row states of the vertical path and the two diagonals, previous and current (`w * nd` each).
    st: [Vec<u8>; 6],
    cost_row: Vec<u8>,
    lr: Vec<u8>,
    /// Stage A's partial path sums (all but right-left), two row slots.
    psum: Vec<u16>,
    rl: Vec<u8>,
    /// WTA scratch (`nd`).
    wta_tmp: Vec<u16>,
    best: Vec<i32>,
    bcost: Vec<u32>,
    claim_d: Vec<i32>,
    claim_c: Vec<u32>,
    post: PostProcessor,
}

impl Sgm {
    /// Validates `cfg` and allocates every buffer for `width x height` pairs.
    pub fn new(width: usize, height: usize, cfg: SgmConfig) -> Result<Self, DepthError> {
        cfg.validate()?;
        if width < 2 || height < 2 || width > 16384 || height > 16384 {
            return Err(DepthError::BadConfig {
                field: "width/height",
                value: width.min(height) as i64,
                expected: "2..=16384 pixels each",
            });
        }
        let (w, h, nd) = (width, height, cfg.num_disparities);
        let n_stripes = rayon::current_num_threads().clamp(1, w);
        let sw = w.div_ceil(n_stripes);
        let n_stripes = w.div_ceil(sw);
        let pw = w + 2 * CENSUS_RX;
        let ph = h + 2 * CENSUS_RY;
        let eight = cfg.paths == Paths::Eight;
        // With 4 paths the diagonal states are one dummy byte per stripe (never read).
        let st = std::array::from_fn(|i| {
            if i < 2 || eight {
                vec![0u8; w * nd]
            } else {
                vec![0u8; n_stripes]
            }
        });
        Ok(Self {
            w,
            h,
            nd,
            isa: Isa::detect(cfg.simd),
            lut: p2_lut(&cfg),
            sw,
            pw,
            pad_l: vec![0; pw * ph],
            pad_r: vec![0; pw * ph],
            census_l: vec![0; w * h],
            census_r: vec![0; w * h],
            crr: vec![0; (w + nd) * h],
            store8: if eight {
                Vec::new()
            } else {
                vec![0; w * h * nd]
            },
            store16: if eight {
                vec![0; w * h * nd]
            } else {
                Vec::new()
            },
            vmin1: vec![0; w],
            vmin2: vec![0; 2 * w],
            cost_tmp: vec![0; n_stripes * nd],
            st,
            cost_row: vec![0; 2 * w * nd],
            lr: vec![0; 2 * w * nd],
            psum: vec![0; 2 * w * nd],
            rl: vec![0; 2 * nd],
            wta_tmp: vec![0; nd],
            best: vec![-1; w * h],
            bcost: vec![0; w * h],
            claim_d: vec![0; w * h],
            claim_c: vec![0; w * h],
            post: PostProcessor::new(w, h),
            cfg,
        })
    }

    /// Image width this matcher was built for.
    pub fn width(&self) -> usize {
        self.w
    }

    /// Image height this matcher was built for.
    pub fn height(&self) -> usize {
        self.h
    }

    /// The configuration in use.
    pub fn config(&self) -> &SgmConfig {
        &self.cfg
    }

    /// The instruction set the kernels run with.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Disparity of the left image of a rectified grey pair (row-major, `width * height` bytes each)
    /// into `disp` (`width * height`, [`INVALID_DISP`] where there is none), post-processing included.
    pub fn compute(
        &mut self,
        left: &[u8],
        right: &[u8],
        disp: &mut [f32],
    ) -> Result<(), DepthError> {
        self.compute_raw(left, right, disp)?;
        let (post, cfg) = (&mut self.post, &self.cfg);
        rayon::scope(|_| post.run(disp, cfg));
        Ok(())
    }

    /// As [`Sgm::compute`] without the post-processing (speckle, median, hole filling).
    pub fn compute_raw(
        &mut self,
        left: &[u8],
        right: &[u8],
        disp: &mut [f32],
    ) -> Result<(), DepthError> {
        check_len("left image", left.len(), self.w, self.h)?;
        check_len("right image", right.len(), self.w, self.h)?;
        check_len("disparity map", disp.len(), self.w, self.h)?;
        // Run everything on a pool thread: a `rayon::join` from outside the pool is injected and the
        // caller sleeps on a latch, which costs two thread wake-ups for each of pass 2's row joins.
        rayon::scope(|_| {
            self.census(left, right);
            if self.cfg.paths == Paths::Eight {
                self.pass1_eight();
            } else {
                self.pass1_four();
            }
            self.pass2(disp);
        });
        Ok(())
    }

    fn census(&mut self, left: &[u8], right: &[u8]) {
        let (w, h, pw, nd, isa) = (self.w, self.h, self.pw, self.nd, self.isa);
        pad_image(left, w, h, &mut self.pad_l);
        pad_image(right, w, h, &mut self.pad_r);
        let (pad_l, pad_r) = (&self.pad_l, &self.pad_r);
        self.census_l
            .par_chunks_mut(w)
            .zip(self.census_r.par_chunks_mut(w))
            .zip(self.crr.par_chunks_mut(w + nd))
            .enumerate()
            .for_each(|(y, ((cl, cr), crr))| {
                census_rows(isa, pad_l, pad_r, pw, y, cl, cr, crr);
            });
    }

    fn pass1_four(&mut self) {
        let (w, h, nd, sw, pw, isa) = (self.w, self.h, self.nd, self.sw, self.pw, self.isa);
        let (p1, lut) = (self.cfg.p1, &self.lut);
        let (cl, crr, img) = (&self.census_l, &self.crr, &self.pad_l);
        self.store8
            .par_chunks_mut(sw * h * nd)
            .zip(self.cost_tmp.par_chunks_mut(nd))
            .zip(self.vmin1.par_chunks_mut(sw))
            .enumerate()
            .for_each(|(s, ((blk, cost), vmin))| {
                let geo = Geo { w, h, nd, pw };
                pass1_stripe(isa, geo, s * sw, blk, cost, vmin, cl, crr, img, p1, lut);
            });
    }

    fn pass1_eight(&mut self) {
        let (w, h, nd, sw, pw, isa) = (self.w, self.h, self.nd, self.sw, self.pw, self.isa);
        let (p1, lut) = (self.cfg.p1, &self.lut);
        let (cl, crr, img) = (&self.census_l, &self.crr, &self.pad_l);
        let geo = Geo { w, h, nd, pw };
        for y in 0..h {
            let [a0, a1, b0, b1, c0, c1] = &mut self.st;
            // Even rows write the odd buffers' partners: prev = row y-1, cur = row y.
            let (tb_p, tb_c, d1_p, d1_c, d2_p, d2_c) = if y % 2 == 0 {
                (&*a1, a0, &*b1, b0, &*c1, c0)
            } else {
                (&*a0, a1, &*b0, b1, &*c0, c1)
            };
            let prev = Prev3 {
                v: tb_p,
                a: d1_p,
                b: d2_p,
            };
            self.store16
                .par_chunks_mut(sw * h * nd)
                .zip(self.cost_tmp.par_chunks_mut(nd))
                .zip(tb_c.par_chunks_mut(sw * nd))
                .zip(d1_c.par_chunks_mut(sw * nd))
                .zip(d2_c.par_chunks_mut(sw * nd))
                .enumerate()
                .for_each(|(s, ((((blk, cost), tb), d1), d2))| {
                    pass1_eight_row(
                        isa,
                        geo,
                        y,
                        s * sw,
                        blk,
                        cost,
                        tb,
                        d1,
                        d2,
                        prev,
                        cl,
                        crr,
                        img,
                        p1,
                        lut,
                    );
                });
        }
    }

    /// Bottom-to-top pass as a two-stage row pipeline: iteration `i` runs, at the same time, stage A on
    /// row `h-1-i` (costs, bottom-up path(s), left-right path) and stage B on the row below it, which A
    /// finished in the previous iteration (right-left path fused with the sum and the WTA). One
    /// `rayon::join` per row; the row buffers A writes and B reads are double-buffered by row parity.
    fn pass2(&mut self, disp: &mut [f32]) {
        let (w, h, nd, sw, pw, isa) = (self.w, self.h, self.nd, self.sw, self.pw, self.isa);
        let (p1, lut, uniq) = (self.cfg.p1, &self.lut, self.cfg.uniqueness);
        let (cl, crr, img) = (&self.census_l, &self.crr, &self.pad_l);
        let geo = Geo { w, h, nd, pw };
        let eight = self.cfg.paths == Paths::Eight;
        let stored = Stored {
            s8: &self.store8,
            s16: &self.store16,
            sw,
        };
        for it in 0..=h {
            let ya = (it < h).then(|| h - 1 - it);
            let yb = (it > 0).then(|| h - it);
            // Row-parity halves: `x0` belongs to rows with slot 0, `x1` to slot 1.
            let [a0, a1, b0, b1, c0, c1] = &mut self.st;
            let (cost0, cost1) = self.cost_row.split_at_mut(w * nd);
            let (lr0, lr1) = self.lr.split_at_mut(w * nd);
            let (ps0, ps1) = self.psum.split_at_mut(w * nd);
            let (vm0, vm1) = self.vmin2.split_at_mut(w);
            // A writes the halves of its row's slot; B reads the other slot (row ya + 1).
            // slot(ya) = it % 2, and B's row ya + 1 is in the other one (also when there is no ya).
            let a_slot = it % 2;
            let (v_c, v_p, da_c, da_p, db_c, db_p, cost_a, cost_b, lr_a, ps_a, ps_b, vm_c, vm_p) =
                if a_slot == 0 {
                    (
                        a0, &*a1, b0, &*b1, c0, &*c1, cost0, &*cost1, lr0, ps0, &*ps1, vm0, &*vm1,
                    )
                } else {
                    (
                        a1, &*a0, b1, &*b0, c1, &*c0, cost1, &*cost0, lr1, ps1, &*ps0, vm1, &*vm0,
                    )
                };
            let prev = Prev3 {
                v: v_p,
                a: da_p,
                b: db_p,
            };
            let (rl, scratch) = (&mut self.rl, &mut self.wta_tmp);
            let b_rows = yb.map(|y| {
                (
                    &mut disp[y * w..(y + 1) * w],
                    &mut self.best[y * w..(y + 1) * w],
                    &mut self.bcost[y * w..(y + 1) * w],
                )
            });
            rayon::join(
                || {
                    if let Some(y) = ya {
                        row_a(
                            isa, geo, y, eight, cost_a, v_c, da_c, db_c, lr_a, ps_a, vm_c, vm_p,
                            stored, prev, cl, crr, img, p1, lut,
                        );
                    }
                },
                || {
                    if let (Some(y), Some((d, best, bcost))) = (yb, b_rows) {
                        row_b(
                            isa, geo, y, uniq, cost_b, ps_b, rl, scratch, best, bcost, d, img, p1,
                            lut,
                        );
                    }
                },
            );
        }
        // Left-right check, rows in parallel.
        let max_diff = self.cfg.lr_max_diff;
        disp.par_chunks_mut(w)
            .zip(self.best.par_chunks(w))
            .zip(self.bcost.par_chunks(w))
            .zip(self.claim_d.par_chunks_mut(w))
            .zip(self.claim_c.par_chunks_mut(w))
            .for_each(|((((d, b), c), cd), cc)| lr_check_row(b, c, d, cd, cc, max_diff));
    }
}

/// Image geometry passed to the kernels.
#[derive(Debug, Clone, Copy)]
struct Geo {
    w: usize,
    h: usize,
    nd: usize,
    /// Padded image row stride.
    pw: usize,
}

/// Previous-row states of the vertical path and two diagonals (diagonals empty with 4 paths).
#[derive(Debug, Clone, Copy)]
struct Prev3<'a> {
    v: &'a [u8],
    a: &'a [u8],
    b: &'a [u8],
}

/// Read access to the pass-1 store.
#[derive(Debug, Clone, Copy)]
struct Stored<'a> {
    s8: &'a [u8],
    s16: &'a [u16],
    sw: usize,
}

/// How far ahead (pixels) stage A prefetches the stored top-down path.
const PREFETCH_PX: usize = 6;

/// Hints the CPU to fetch the cache line of `s[i]` (no effect on other targets or out of range).
#[inline(always)]
fn prefetch(s: &[u8], i: usize) {
    #[cfg(target_arch = "x86_64")]
    if let Some(p) = s.get(i) {
        // SAFETY: a prefetch has no architectural effect and never faults; `p` is a valid reference.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                (p as *const u8).cast::<i8>(),
            );
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (s, i);
}

#[inline(always)]
fn pixel(img: &[u8], pw: usize, x: usize, y: usize) -> i32 {
    i32::from(img[(y + CENSUS_RY) * pw + x + CENSUS_RX])
}

/// Copies `src` into `dst` with `CENSUS_RX` / `CENSUS_RY` replicated border pixels.
fn pad_image(src: &[u8], w: usize, h: usize, dst: &mut [u8]) {
    let pw = w + 2 * CENSUS_RX;
    for py in 0..h + 2 * CENSUS_RY {
        let y = py.saturating_sub(CENSUS_RY).min(h - 1);
        let s = &src[y * w..(y + 1) * w];
        let d = &mut dst[py * pw..(py + 1) * pw];
        d[..CENSUS_RX].fill(s[0]);
        d[CENSUS_RX..CENSUS_RX + w].copy_from_slice(s);
        d[CENSUS_RX + w..].fill(s[w - 1]);
    }
}

multiversion! {
    fn census_rows(
        pad_l: &[u8],
        pad_r: &[u8],
        pw: usize,
        y: usize,
        cl: &mut [u64],
        cr: &mut [u64],
        crr: &mut [u64],
    ) {
        census_row(pad_l, pw, y, cl);
        census_row(pad_r, pw, y, cr);
        let w = cl.len();
        for (o, &c) in crr[..w].iter_mut().zip(cr.iter().rev()) {
            *o = c;
        }
        crr[w..].fill(0);
    }
}

multiversion! {
    fn pass1_stripe(
        geo: Geo,
        x0: usize,
        blk: &mut [u8],
        cost: &mut [u8],
        vmin: &mut [u8],
        cl: &[u64],
        crr: &[u64],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, h, nd, pw } = geo;
        let ws = blk.len() / (h * nd);
        for y in 0..h {
            let crow = &crr[y * (w + nd)..(y + 1) * (w + nd)];
            let (before, rest) = blk.split_at_mut(y * ws * nd);
            let cur_row = &mut rest[..ws * nd];
            for xl in 0..ws {
                let x = x0 + xl;
                let out = &mut cur_row[xl * nd..(xl + 1) * nd];
                if y == 0 {
                    cost_pixel(cl[y * w + x], crow, x, w, out);
                    vmin[xl] = min_u8(out);
                } else {
                    cost_pixel(cl[y * w + x], crow, x, w, cost);
                    let prev = &before[((y - 1) * ws + xl) * nd..((y - 1) * ws + xl + 1) * nd];
                    let di = (pixel(img, pw, x, y) - pixel(img, pw, x, y - 1)).unsigned_abs();
                    vmin[xl] = path_step(prev, vmin[xl], cost, out, p1, lut[di as usize]);
                }
            }
        }
    }
}

multiversion! {
    fn pass1_eight_row(
        geo: Geo,
        y: usize,
        x0: usize,
        blk: &mut [u16],
        cost: &mut [u8],
        tb: &mut [u8],
        d1: &mut [u8],
        d2: &mut [u8],
        prev: Prev3<'_>,
        cl: &[u64],
        crr: &[u64],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, h, nd, pw } = geo;
        let ws = tb.len() / nd;
        let crow = &crr[y * (w + nd)..(y + 1) * (w + nd)];
        for xl in 0..ws {
            let x = x0 + xl;
            let r = xl * nd..(xl + 1) * nd;
            cost_pixel(cl[y * w + x], crow, x, w, cost);
            let i0 = pixel(img, pw, x, y);
            if y == 0 {
                tb[r.clone()].copy_from_slice(cost);
                d1[r.clone()].copy_from_slice(cost);
                d2[r.clone()].copy_from_slice(cost);
            } else {
                let di = (i0 - pixel(img, pw, x, y - 1)).unsigned_abs() as usize;
                let p = &prev.v[x * nd..(x + 1) * nd];
                path_step(p, min_u8(p), cost, &mut tb[r.clone()], p1, lut[di]);
                if x == 0 {
                    d1[r.clone()].copy_from_slice(cost);
                } else {
                    let di = (i0 - pixel(img, pw, x - 1, y - 1)).unsigned_abs() as usize;
                    let p = &prev.a[(x - 1) * nd..x * nd];
                    path_step(p, min_u8(p), cost, &mut d1[r.clone()], p1, lut[di]);
                }
                if x + 1 == w {
                    d2[r.clone()].copy_from_slice(cost);
                } else {
                    let di = (i0 - pixel(img, pw, x + 1, y - 1)).unsigned_abs() as usize;
                    let p = &prev.b[(x + 1) * nd..(x + 2) * nd];
                    path_step(p, min_u8(p), cost, &mut d2[r.clone()], p1, lut[di]);
                }
            }
            let o = &mut blk[(y * ws + xl) * nd..(y * ws + xl + 1) * nd];
            for k in 0..nd / LANES {
                let q = k * LANES;
                let (a, b, c) = (ld8(&tb[r.clone()], q), ld8(&d1[r.clone()], q), ld8(&d2[r.clone()], q));
                let mut v = [0u16; LANES];
                for i in 0..LANES {
                    v[i] = u16::from(a[i]) + u16::from(b[i]) + u16::from(c[i]);
                }
                o[q..q + LANES].copy_from_slice(&v);
            }
        }
        let _ = h;
    }
}

multiversion! {
    fn row_a(
        geo: Geo,
        y: usize,
        eight: bool,
        cost: &mut [u8],
        v: &mut [u8],
        da: &mut [u8],
        db: &mut [u8],
        lr: &mut [u8],
        psum: &mut [u16],
        vmin_c: &mut [u8],
        vmin_p: &[u8],
        stored: Stored<'_>,
        prev: Prev3<'_>,
        cl: &[u64],
        crr: &[u64],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, h, nd, pw } = geo;
        let crow = &crr[y * (w + nd)..(y + 1) * (w + nd)];
        let mut mn_lr = 0u8;
        for x in 0..w {
            let r = x * nd..(x + 1) * nd;
            cost_pixel(cl[y * w + x], crow, x, w, &mut cost[r.clone()]);
            let c = &cost[r.clone()];
            let i0 = pixel(img, pw, x, y);
            // Bottom-up (and, with 8 paths, the two bottom diagonals).
            if y + 1 == h {
                v[r.clone()].copy_from_slice(c);
                vmin_c[x] = min_u8(c);
            } else {
                let di = (i0 - pixel(img, pw, x, y + 1)).unsigned_abs() as usize;
                let p = &prev.v[r.clone()];
                vmin_c[x] = path_step(p, vmin_p[x], c, &mut v[r.clone()], p1, lut[di]);
            }
            if eight {
                if y + 1 == h || x == 0 {
                    da[r.clone()].copy_from_slice(c);
                } else {
                    let di = (i0 - pixel(img, pw, x - 1, y + 1)).unsigned_abs() as usize;
                    let p = &prev.a[(x - 1) * nd..x * nd];
                    path_step(p, min_u8(p), c, &mut da[r.clone()], p1, lut[di]);
                }
                if y + 1 == h || x + 1 == w {
                    db[r.clone()].copy_from_slice(c);
                } else {
                    let di = (i0 - pixel(img, pw, x + 1, y + 1)).unsigned_abs() as usize;
                    let p = &prev.b[(x + 1) * nd..(x + 2) * nd];
                    path_step(p, min_u8(p), c, &mut db[r.clone()], p1, lut[di]);
                }
            }
            // Left-right.
            if x == 0 {
                lr[..nd].copy_from_slice(c);
                mn_lr = min_u8(c);
            } else {
                let (done, rest) = lr.split_at_mut(x * nd);
                let p = &done[(x - 1) * nd..];
                let di = (i0 - pixel(img, pw, x - 1, y)).unsigned_abs() as usize;
                mn_lr = path_step(p, mn_lr, c, &mut rest[..nd], p1, lut[di]);
            }
            // Partial sum of every path but right-left, for stage B.
            let sw = stored.sw;
            let (s, xl) = (x / sw, x % sw);
            let ws = sw.min(w - s * sw);
            let base = s * sw * h * nd + (y * ws + xl) * nd;
            // The stored rows come from DRAM (60 MB): ask for the one PREFETCH_PX pixels ahead.
            if !eight && xl + PREFETCH_PX < ws {
                for line in (0..nd).step_by(64) {
                    prefetch(stored.s8, base + PREFETCH_PX * nd + line);
                }
            }
            let (l, vv) = (&lr[r.clone()], &v[r.clone()]);
            for k in 0..nd / LANES {
                let o = k * LANES;
                let (lv, vv) = (ld8(l, o), ld8(vv, o));
                let mut t = if eight {
                    let (av, bv) = (ld8(&da[r.clone()], o), ld8(&db[r.clone()], o));
                    let mut t = ld16(stored.s16, base + o);
                    for i in 0..LANES {
                        t[i] += u16::from(av[i]) + u16::from(bv[i]);
                    }
                    t
                } else {
                    let sv = ld8(stored.s8, base + o);
                    let mut t = [0u16; LANES];
                    for i in 0..LANES {
                        t[i] = u16::from(sv[i]);
                    }
                    t
                };
                for i in 0..LANES {
                    t[i] += u16::from(lv[i]) + u16::from(vv[i]);
                }
                psum[x * nd + o..x * nd + o + LANES].copy_from_slice(&t);
            }
        }
    }
}

multiversion! {
    fn row_b(
        geo: Geo,
        y: usize,
        uniq: u8,
        cost: &[u8],
        psum: &[u16],
        rl: &mut [u8],
        scratch: &mut [u16],
        best: &mut [i32],
        bcost: &mut [u32],
        disp: &mut [f32],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, nd, pw, .. } = geo;
        let (mut ra, mut rb) = rl.split_at_mut(nd);
        let mut mn = 0u8;
        let sc = &mut scratch[..nd];
        for x in (0..w).rev() {
            let r = x * nd..(x + 1) * nd;
            let c = &cost[r.clone()];
            // Right-left, into `rb` (its predecessor is in `ra`).
            if x + 1 == w {
                rb[..nd].copy_from_slice(c);
                mn = min_u8(c);
            } else {
                let di = (pixel(img, pw, x, y) - pixel(img, pw, x + 1, y)).unsigned_abs() as usize;
                mn = path_step(&ra[..nd], mn, c, &mut rb[..nd], p1, lut[di]);
            }
            // S(x, d) = every path, and its minimum.
            let q = &rb[..nd];
            let mut macc = [u16::MAX; LANES];
            for k in 0..nd / LANES {
                let o = k * LANES;
                let (qv, mut t) = (ld8(q, o), ld16(psum, x * nd + o));
                for i in 0..LANES {
                    t[i] += u16::from(qv[i]);
                    macc[i] = macc[i].min(t[i]);
                }
                sc[o..o + LANES].copy_from_slice(&t);
            }
            std::mem::swap(&mut ra, &mut rb);
            let mn_s = macc.iter().fold(u16::MAX, |a, &b| a.min(b));
            // The lowest disparity reaching it (ties go to the smaller disparity).
            let mut bd = 0;
            for k in 0..nd / LANES {
                let t = ld16(sc, k * LANES);
                let mut mask = 0u32;
                for i in 0..LANES {
                    mask |= u32::from(t[i] == mn_s) << i;
                }
                if mask != 0 {
                    bd = k * LANES + mask.trailing_zeros() as usize;
                    break;
                }
            }
            if uniq > 0 {
                let mut acc = [u16::MAX; LANES];
                let bd16 = bd as u16;
                for k in 0..nd / LANES {
                    let t = ld16(sc, k * LANES);
                    for i in 0..LANES {
                        let d = (k * LANES + i) as u16;
                        let near = d.abs_diff(bd16) <= 1;
                        acc[i] = acc[i].min(if near { u16::MAX } else { t[i] });
                    }
                }
                let second = acc.iter().fold(u16::MAX, |a, &b| a.min(b));
                if u32::from(second) * (100 - u32::from(uniq)) < u32::from(mn_s) * 100 {
                    best[x] = -1;
                    bcost[x] = u32::MAX;
                    disp[x] = INVALID_DISP;
                    continue;
                }
            }
            best[x] = bd as i32;
            bcost[x] = u32::from(mn_s);
            disp[x] = if bd > 0 && bd + 1 < nd {
                subpixel(bd, u32::from(sc[bd - 1]), u32::from(mn_s), u32::from(sc[bd + 1]))
            } else {
                bd as f32
            };
        }
    }
}
