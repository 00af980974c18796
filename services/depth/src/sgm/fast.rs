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
    /// Per-stripe cost scratch (`nd` each).
    cost_tmp: Vec<u8>,
    /// Row states of the vertical path and the two diagonals, previous and current (`w * nd` each).
    st: [Vec<u8>; 6],
    cost_row: Vec<u8>,
    rowsum: Vec<u16>,
    lr: Vec<u8>,
    rl_tmp: Vec<u8>,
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
            cost_tmp: vec![0; n_stripes * nd],
            st,
            cost_row: vec![0; w * nd],
            rowsum: vec![0; w * nd],
            lr: vec![0; w * nd],
            rl_tmp: vec![0; 2 * nd],
            best: vec![-1; w],
            bcost: vec![0; w],
            claim_d: vec![0; w],
            claim_c: vec![0; w],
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
        self.post.run(disp, &self.cfg);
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
        self.census(left, right);
        if self.cfg.paths == Paths::Eight {
            self.pass1_eight();
        } else {
            self.pass1_four();
        }
        self.pass2(disp);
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
            .enumerate()
            .for_each(|(s, (blk, cost))| {
                let geo = Geo { w, h, nd, pw };
                pass1_stripe(isa, geo, s * sw, blk, cost, cl, crr, img, p1, lut);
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

    fn pass2(&mut self, disp: &mut [f32]) {
        let (w, h, nd, sw, pw, isa) = (self.w, self.h, self.nd, self.sw, self.pw, self.isa);
        let (p1, lut, uniq) = (self.cfg.p1, &self.lut, self.cfg.uniqueness);
        let (cl, crr, img) = (&self.census_l, &self.crr, &self.pad_l);
        let geo = Geo { w, h, nd, pw };
        let eight = self.cfg.paths == Paths::Eight;
        for y in (0..h).rev() {
            let [a0, a1, b0, b1, c0, c1] = &mut self.st;
            let flip = (h - 1 - y) % 2 == 0;
            let (v_p, v_c) = if flip { (&*a1, a0) } else { (&*a0, a1) };
            // Diagonal states exist only with 8 paths (empty vectors otherwise).
            let (da_p, da_c, db_p, db_c) = if flip {
                (&*b1, b0, &*c1, c0)
            } else {
                (&*b0, b1, &*c0, c1)
            };
            let prev = Prev3 {
                v: v_p,
                a: da_p,
                b: db_p,
            };
            let stored = Stored {
                s8: &self.store8,
                s16: &self.store16,
                sw,
            };
            let chunk = sw * nd;
            // (a) costs, bottom-up path(s), partial sums, in stripes.
            let da_len = if eight { chunk } else { 1 };
            self.cost_row
                .par_chunks_mut(chunk)
                .zip(v_c.par_chunks_mut(chunk))
                .zip(self.rowsum.par_chunks_mut(chunk))
                .zip(da_c.par_chunks_mut(da_len))
                .zip(db_c.par_chunks_mut(da_len))
                .enumerate()
                .for_each(|(s, ((((cost, v), sum), da), db))| {
                    pass2_row_a(
                        isa,
                        geo,
                        y,
                        s * sw,
                        eight,
                        cost,
                        v,
                        da,
                        db,
                        sum,
                        prev,
                        stored,
                        cl,
                        crr,
                        img,
                        p1,
                        lut,
                    );
                });
            // (b) left-right and right-left at the same time.
            let (cost_row, lr, rowsum, rl_tmp) = (
                &self.cost_row,
                &mut self.lr,
                &mut self.rowsum,
                &mut self.rl_tmp,
            );
            rayon::join(
                || horizontal_lr(isa, geo, y, cost_row, lr, img, p1, lut),
                || horizontal_rl(isa, geo, y, cost_row, rowsum, rl_tmp, img, p1, lut),
            );
            // (c) winner-take-all in stripes.
            let drow = &mut disp[y * w..(y + 1) * w];
            let lr = &self.lr;
            self.rowsum
                .par_chunks_mut(chunk)
                .zip(lr.par_chunks(chunk))
                .zip(self.best.par_chunks_mut(sw))
                .zip(self.bcost.par_chunks_mut(sw))
                .zip(drow.par_chunks_mut(sw))
                .for_each(|((((sum, lr), best), bcost), d)| {
                    wta_stripe(isa, nd, uniq, sum, lr, best, bcost, d);
                });
            // (d) left-right check of the row.
            lr_check_row(
                &self.best,
                &self.bcost,
                drow,
                &mut self.claim_d,
                &mut self.claim_c,
                self.cfg.lr_max_diff,
            );
        }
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

/// `dst[i] += src[i]` (u16 += u8) over a length that is a multiple of `LANES`.
#[inline(always)]
fn add_u8(dst: &mut [u16], src: &[u8]) {
    for k in 0..src.len() / LANES {
        let o = k * LANES;
        let (a, b) = (ld16(dst, o), ld8(src, o));
        let r: [u16; LANES] = std::array::from_fn(|i| a[i] + u16::from(b[i]));
        dst[o..o + LANES].copy_from_slice(&r);
    }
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
                } else {
                    cost_pixel(cl[y * w + x], crow, x, w, cost);
                    let prev = &before[((y - 1) * ws + xl) * nd..((y - 1) * ws + xl + 1) * nd];
                    let di = (pixel(img, pw, x, y) - pixel(img, pw, x, y - 1)).unsigned_abs();
                    path_step(prev, min_u8(prev), cost, out, p1, lut[di as usize]);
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
                let v: [u16; LANES] =
                    std::array::from_fn(|i| u16::from(a[i]) + u16::from(b[i]) + u16::from(c[i]));
                o[q..q + LANES].copy_from_slice(&v);
            }
        }
        let _ = h;
    }
}

multiversion! {
    fn pass2_row_a(
        geo: Geo,
        y: usize,
        x0: usize,
        eight: bool,
        cost: &mut [u8],
        v: &mut [u8],
        da: &mut [u8],
        db: &mut [u8],
        sum: &mut [u16],
        prev: Prev3<'_>,
        stored: Stored<'_>,
        cl: &[u64],
        crr: &[u64],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, h, nd, pw } = geo;
        let ws = v.len() / nd;
        let crow = &crr[y * (w + nd)..(y + 1) * (w + nd)];
        let s = x0 / stored.sw;
        for xl in 0..ws {
            let x = x0 + xl;
            let r = xl * nd..(xl + 1) * nd;
            let c = &mut cost[r.clone()];
            cost_pixel(cl[y * w + x], crow, x, w, c);
            let c = &cost[r.clone()];
            let i0 = pixel(img, pw, x, y);
            if y + 1 == h {
                v[r.clone()].copy_from_slice(c);
            } else {
                let di = (i0 - pixel(img, pw, x, y + 1)).unsigned_abs() as usize;
                let p = &prev.v[x * nd..(x + 1) * nd];
                path_step(p, min_u8(p), c, &mut v[r.clone()], p1, lut[di]);
            }
            let srow = &mut sum[r.clone()];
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
                let base = s * stored.sw * h * nd + (y * ws + xl) * nd;
                let st = &stored.s16[base..base + nd];
                for k in 0..nd / LANES {
                    let q = k * LANES;
                    let (a, b, c) = (ld8(&v[r.clone()], q), ld8(&da[r.clone()], q), ld8(&db[r.clone()], q));
                    let t = ld16(st, q);
                    let o: [u16; LANES] = std::array::from_fn(|i| {
                        t[i] + u16::from(a[i]) + u16::from(b[i]) + u16::from(c[i])
                    });
                    srow[q..q + LANES].copy_from_slice(&o);
                }
            } else {
                let base = s * stored.sw * h * nd + (y * ws + xl) * nd;
                let st = &stored.s8[base..base + nd];
                for k in 0..nd / LANES {
                    let q = k * LANES;
                    let (a, t) = (ld8(&v[r.clone()], q), ld8(st, q));
                    let o: [u16; LANES] = std::array::from_fn(|i| u16::from(t[i]) + u16::from(a[i]));
                    srow[q..q + LANES].copy_from_slice(&o);
                }
            }
        }
    }
}

multiversion! {
    fn horizontal_lr(
        geo: Geo,
        y: usize,
        cost_row: &[u8],
        lr: &mut [u8],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, nd, pw, .. } = geo;
        lr[..nd].copy_from_slice(&cost_row[..nd]);
        let mut mn = min_u8(&lr[..nd]);
        for x in 1..w {
            let (done, rest) = lr.split_at_mut(x * nd);
            let prev = &done[(x - 1) * nd..];
            let di = (pixel(img, pw, x, y) - pixel(img, pw, x - 1, y)).unsigned_abs() as usize;
            mn = path_step(prev, mn, &cost_row[x * nd..(x + 1) * nd], &mut rest[..nd], p1, lut[di]);
        }
    }
}

multiversion! {
    fn horizontal_rl(
        geo: Geo,
        y: usize,
        cost_row: &[u8],
        rowsum: &mut [u16],
        tmp: &mut [u8],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, nd, pw, .. } = geo;
        let (mut a, mut b) = tmp.split_at_mut(nd);
        a.copy_from_slice(&cost_row[(w - 1) * nd..]);
        add_u8(&mut rowsum[(w - 1) * nd..], a);
        let mut mn = min_u8(a);
        for x in (0..w - 1).rev() {
            let di = (pixel(img, pw, x, y) - pixel(img, pw, x + 1, y)).unsigned_abs() as usize;
            mn = path_step(a, mn, &cost_row[x * nd..(x + 1) * nd], b, p1, lut[di]);
            add_u8(&mut rowsum[x * nd..(x + 1) * nd], b);
            std::mem::swap(&mut a, &mut b);
        }
    }
}

multiversion! {
    fn wta_stripe(
        nd: usize,
        uniq: u8,
        sum: &mut [u16],
        lr: &[u8],
        best: &mut [i32],
        bcost: &mut [u32],
        disp: &mut [f32],
    ) {
        for (xl, ((b, bc), out)) in best.iter_mut().zip(bcost.iter_mut()).zip(disp.iter_mut()).enumerate() {
            let s = &mut sum[xl * nd..(xl + 1) * nd];
            let l = &lr[xl * nd..(xl + 1) * nd];
            add_u8(s, l);
            // Argmin with the lowest index on ties: minimum of (cost << 16 | d).
            let mut acc = [u32::MAX; LANES];
            for k in 0..nd / LANES {
                let v = ld16(s, k * LANES);
                for i in 0..LANES {
                    acc[i] = acc[i].min((u32::from(v[i]) << 16) | (k * LANES + i) as u32);
                }
            }
            let packed = acc.iter().fold(u32::MAX, |a, &b| a.min(b));
            let (mn, bd) = ((packed >> 16) as u16, (packed & 0xffff) as usize);
            if uniq > 0 {
                let mut acc = [u16::MAX; LANES];
                let bd16 = bd as u16;
                for k in 0..nd / LANES {
                    let v = ld16(s, k * LANES);
                    for i in 0..LANES {
                        let d = (k * LANES + i) as u16;
                        let near = d.abs_diff(bd16) <= 1;
                        acc[i] = acc[i].min(if near { u16::MAX } else { v[i] });
                    }
                }
                let second = acc.iter().fold(u16::MAX, |a, &b| a.min(b));
                if u32::from(second) * (100 - u32::from(uniq)) < u32::from(mn) * 100 {
                    *b = -1;
                    *bc = u32::MAX;
                    *out = INVALID_DISP;
                    continue;
                }
            }
            *b = bd as i32;
            *bc = u32::from(mn);
            *out = if bd > 0 && bd + 1 < nd {
                subpixel(bd, u32::from(s[bd - 1]), u32::from(mn), u32::from(s[bd + 1]))
            } else {
                bd as f32
            };
        }
    }
}
