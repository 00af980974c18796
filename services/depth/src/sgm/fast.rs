//! The fast SGM: same arithmetic as [`super::reference`], reorganised for memory traffic and cores.
//!
//! - The cost volume is never stored: census costs are recomputed per pixel in each pass (62-bit XOR +
//!   popcount, vectorised), which is cheaper than writing and re-reading 60 MB.
//! - 4 paths: the rows are split into blocks, one per thread, the upper half of the blocks and the
//!   lower half. Phase 1 runs, per column stripe and with no synchronisation, the top-down path over
//!   the upper part and the bottom-up path over the lower part at the same time, each stored one byte
//!   per `(x, y, d)` (a single path fits a byte), each leaving the other part's blocks their entering
//!   state. Phase 2 sweeps each block away from the middle: upper blocks bottom-up, lower blocks
//!   top-down, computing the other vertical path on the fly; per row the left-right path, then
//!   right-left fused with the sum of the four paths and the WTA, then the row's left-right check.
//!   With two threads every path is computed exactly once per pixel.
//! - 8 paths: pass 1 (top to bottom) runs the top-down path and the two top diagonals and stores
//!   their u16 sums; pass 2 (bottom to top) runs, per row, the bottom-up path(s) in column stripes,
//!   then left-right and right-left at the same time (`rayon::join`), then the WTA in stripes.
//! - Every buffer is allocated in [`Sgm::new`]; [`Sgm::compute`] allocates nothing.
// Lane loops index several fixed-size arrays at once; that is what LLVM vectorises.
#![allow(clippy::needless_range_loop)]

use super::kernels::{
    Isa, LANES, census_row, cost_pixel, ld8, ld16, min_u8, multiversion, path_step,
};
use super::post::PostProcessor;
use super::pyramid::Pyramid;
use super::{
    CENSUS_RX, CENSUS_RY, INVALID_DISP, Paths, Search, SgmConfig, check_len, lr_check_row, p2_lut,
};
use crate::DepthError;
use rayon::prelude::*;
use std::time::{Duration, Instant};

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
    /// Pass-1 result, stripe-major `[stripe][y][x - x0][d]`: u8 with 4 paths (top-down), u16 with 8.
    store8: Vec<u8>,
    store16: Vec<u16>,
    /// 4 paths only: the entering state of every phase-2 row block. Upper blocks (`t < t_top`,
    /// swept bottom-up) start from the bottom-up path at their row `(t + 1) * rpt`: `bnd_a`,
    /// stripe-major `[stripe][t][x - x0][d]`. Lower blocks (swept top-down) start from the top-down
    /// path at row `t * rpt - 1`: `bnd_b`, `[stripe][t - t_top][x - x0][d]`. `*_min` hold the per-column
    /// minima, `[stripe][slot][x - x0]`.
    bnd_a: Vec<u8>,
    bnd_a_min: Vec<u8>,
    bnd_b: Vec<u8>,
    bnd_b_min: Vec<u8>,
    /// 4 paths only: phase-2 row blocks in the upper part (the rest are in the lower part).
    t_top: usize,
    /// 4 paths only: phase 1's row states, two row slots (`2 * sw * nd`) per sweep, two sweeps
    /// (upper top-down, lower bottom-up) per stripe.
    v_bu: Vec<u8>,
    /// 4 paths only: phase 2's scratch, one per row block (separate allocations: no cache line is
    /// written by two threads).
    rows: Vec<RowScratch>,
    /// Rows per block of phase 2 (one block per thread).
    rows_per_task: usize,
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
    /// 8 paths: the costs either side of each winner of a row (`2 * w`), for the sub-pixel pass.
    b_sub: Vec<u16>,
    best: Vec<i32>,
    bcost: Vec<u32>,
    claim_d: Vec<i32>,
    claim_c: Vec<u32>,
    post: PostProcessor,
    /// The coarse level and fine-pass scratch with `search = "coarse-to-fine"` (then the full-search
    /// buffers above are empty).
    pyr: Option<Box<Pyramid>>,
    timings: SgmTimings,
}

/// Wall time of each phase of one frame (see [`Sgm::timings`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SgmTimings {
    /// Census transform of both images.
    pub census: Duration,
    /// Phase 1 (4 paths: top-down stored, bottom-up block boundaries; 8 paths: the three downward
    /// paths).
    pub vertical: Duration,
    /// Phase 2 (4 paths: the other three paths, the sum and the WTA; 8 paths: the upward and
    /// horizontal paths, the sum and the WTA).
    pub horizontal: Duration,
    /// Left-right consistency check.
    pub lr_check: Duration,
    /// Speckle filter, median and hole filling (zero after [`Sgm::compute_raw`]).
    pub post: Duration,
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
        let eight = cfg.paths == Paths::Eight;
        let threads = rayon::current_num_threads().max(1);
        // With 4 paths, phase 1 runs two sweeps per stripe (the upper part top-down, the lower part
        // bottom-up), so half as many stripes keep every thread busy.
        let n_stripes = if eight { threads } else { threads.div_ceil(2) }.clamp(1, w);
        let sw = w.div_ceil(n_stripes);
        let n_stripes = w.div_ceil(sw);
        let pw = w + 2 * CENSUS_RX;
        let ph = h + 2 * CENSUS_RY;
        // Horizontal pass (4 paths): contiguous row blocks, one per thread, the upper half of them
        // swept bottom-up and the lower half top-down.
        let rows_per_task = h.div_ceil(threads.clamp(1, h));
        let n_tasks = h.div_ceil(rows_per_task);
        let t_top = n_tasks.div_ceil(2);
        let full = cfg.search == Search::Full;
        let pyr = if full {
            None
        } else {
            Some(Box::new(Pyramid::new(w, h, &cfg)?))
        };
        // The full search's 4-path buffers (none with coarse-to-fine).
        let four = usize::from(!eight && full);
        // With 4 paths the diagonal states are one dummy byte per stripe (never read).
        let st = std::array::from_fn(|i| {
            if (i < 2 && full) || eight {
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
            store8: if eight || !full {
                Vec::new()
            } else {
                vec![0; w * h * nd]
            },
            store16: if eight {
                vec![0; w * h * nd]
            } else {
                Vec::new()
            },
            // At least one element per stripe, so that phase 1 zips one chunk per stripe.
            bnd_a: vec![0; four * n_stripes * (t_top * sw * nd).max(1)],
            bnd_a_min: vec![0; four * n_stripes * (t_top * sw).max(1)],
            bnd_b: vec![0; four * n_stripes * ((n_tasks - t_top) * sw * nd).max(1)],
            bnd_b_min: vec![0; four * n_stripes * ((n_tasks - t_top) * sw).max(1)],
            t_top,
            v_bu: vec![0; four * n_stripes * 2 * (2 * sw * nd + GAP)],
            rows: (0..four * n_tasks)
                .map(|_| RowScratch::new(w, nd))
                .collect(),
            rows_per_task,
            vmin1: vec![0; 2 * n_stripes * (sw + GAP)],
            vmin2: vec![0; 2 * w],
            cost_tmp: vec![0; 2 * n_stripes * (nd + GAP)],
            st,
            cost_row: vec![0; if eight { 2 * w * nd } else { 0 }],
            lr: vec![0; if eight { 2 * w * nd } else { 0 }],
            psum: vec![0; if eight { 2 * w * nd } else { 0 }],
            rl: vec![0; 2 * nd],
            wta_tmp: vec![0; nd],
            b_sub: vec![0; if eight { 2 * w } else { 0 }],
            best: vec![-1; w * h],
            bcost: vec![0; w * h],
            claim_d: vec![0; w * h],
            claim_c: vec![0; w * h],
            post: PostProcessor::new(w, h),
            pyr,
            timings: SgmTimings::default(),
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

    /// How long each phase of the last [`Sgm::compute`] / [`Sgm::compute_raw`] took.
    pub fn timings(&self) -> SgmTimings {
        self.timings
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
        let _sgm = tracing::trace_span!("sgm").entered();
        self.compute_raw(left, right, disp)?;
        let t = Instant::now();
        let (post, cfg) = (&mut self.post, &self.cfg);
        rayon::scope(|_| {
            let _s = tracing::trace_span!("sgm post").entered();
            post.run(disp, cfg)
        });
        self.timings.post = t.elapsed();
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
        self.timings.post = Duration::ZERO;
        // Run everything on a pool thread: a `rayon::join` from outside the pool is injected and the
        // caller sleeps on a latch, which costs two thread wake-ups for each of pass 2's row joins.
        rayon::scope(|_| {
            // Spans for `prop3d run --trace` (disabled callsites otherwise): the phases on this pool
            // thread's track.
            let _raw = tracing::trace_span!("sgm raw").entered();
            let t0 = Instant::now();
            tracing::trace_span!("sgm census").in_scope(|| self.census(left, right));
            let t1 = Instant::now();
            if let Some(pyr) = self.pyr.as_mut() {
                // Coarse level (its own census, paths and post-processing) counts as "vertical",
                // the fine pass as "horizontal".
                tracing::trace_span!("sgm coarse").in_scope(|| pyr.guide(left, right))?;
                let t2 = Instant::now();
                tracing::trace_span!("sgm fine").in_scope(|| self.fine(disp));
                self.timings.vertical = t2 - t1;
                self.timings.horizontal = t2.elapsed();
            } else if self.cfg.paths == Paths::Eight {
                tracing::trace_span!("sgm paths 1").in_scope(|| self.pass1_eight());
                let t2 = Instant::now();
                tracing::trace_span!("sgm paths 2").in_scope(|| self.pass2(disp));
                self.timings.vertical = t2 - t1;
                self.timings.horizontal = t2.elapsed();
            } else {
                tracing::trace_span!("sgm vertical").in_scope(|| self.vertical_four());
                let t2 = Instant::now();
                tracing::trace_span!("sgm horizontal").in_scope(|| self.horizontal_four(disp));
                self.timings.vertical = t2 - t1;
                self.timings.horizontal = t2.elapsed();
            }
            let t3 = Instant::now();
            tracing::trace_span!("sgm lr check").in_scope(|| self.lr_check(disp));
            self.timings.census = t1 - t0;
            self.timings.lr_check = t3.elapsed();
            Ok(())
        })
    }

    /// With `search = "coarse-to-fine"`: the window start of every pixel in the last frame (None
    /// with the full search).
    pub fn window_starts(&self) -> Option<&[u16]> {
        self.pyr.as_ref().map(|p| p.starts())
    }

    /// With `search = "coarse-to-fine"`: the fine pass alone over windows given by the caller (one
    /// start per pixel, each `<= num_disparities - pyramid::WIN`), raw (no post-processing), for tests
    /// against [`super::pyramid::reference_windowed`].
    pub fn compute_fine_raw(
        &mut self,
        left: &[u8],
        right: &[u8],
        starts: &[u16],
        disp: &mut [f32],
    ) -> Result<(), DepthError> {
        check_len("left image", left.len(), self.w, self.h)?;
        check_len("right image", right.len(), self.w, self.h)?;
        check_len("disparity map", disp.len(), self.w, self.h)?;
        check_len("window starts", starts.len(), self.w, self.h)?;
        let limit = self.nd - super::pyramid::WIN;
        let Some(pyr) = self.pyr.as_mut() else {
            return Err(DepthError::BadConfig {
                field: "search",
                value: 0,
                expected: "\"coarse-to-fine\" for compute_fine_raw",
            });
        };
        if let Some(&s) = starts.iter().find(|&&s| usize::from(s) > limit) {
            return Err(DepthError::BadConfig {
                field: "window start",
                value: i64::from(s),
                expected: "<= num_disparities - 32",
            });
        }
        pyr.set_starts(starts);
        rayon::scope(|_| {
            self.census(left, right);
            self.fine(disp);
        });
        Ok(())
    }

    /// The coarse-to-fine search's fine pass over the current census and window starts (nothing with
    /// the full search).
    fn fine(&mut self, disp: &mut [f32]) {
        if let Some(pyr) = self.pyr.as_mut() {
            pyr.fine(
                self.isa,
                self.cfg.p1,
                &self.lut,
                &self.census_l,
                &self.crr,
                &self.pad_l,
                &mut self.best,
                &mut self.bcost,
                disp,
            );
        }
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

    /// 4 paths, phase 1: per column stripe, two independent sweeps (no synchronisation): the top-down
    /// path over the upper part (rows `0..m`, `m = t_top * rpt`) and the bottom-up path over the lower
    /// part (`m..h`), each stored one byte per `(x, y, d)`. Each also leaves the entering state of
    /// the phase-2 blocks on the other side: the bottom-up sweep at row `m` (and, with more than one
    /// upper block, continued unstored up to the block boundaries above), the top-down sweep at row
    /// `m - 1` (and on down to the lower blocks' boundaries). With two threads every path is computed
    /// once: half a path per pixel in each sweep, against one and a half when phase 1 ran the
    /// top-down path everywhere and the bottom-up path over the lower block for its boundary.
    fn vertical_four(&mut self) {
        let (w, h, nd, sw, pw, isa) = (self.w, self.h, self.nd, self.sw, self.pw, self.isa);
        let (p1, lut, rpt, t_top) = (self.cfg.p1, &self.lut, self.rows_per_task, self.t_top);
        let (cl, crr, img) = (&self.census_l, &self.crr, &self.pad_l);
        let nblk = h.div_ceil(rpt);
        let t_bot = nblk - t_top;
        let m = (t_top * rpt).min(h);
        let sched = Sched {
            rpt,
            t_top,
            nblk,
            m,
        };
        let slot = 2 * sw * nd + GAP;
        self.store8
            .par_chunks_mut(sw * h * nd)
            .zip(self.bnd_a.par_chunks_mut((t_top * sw * nd).max(1)))
            .zip(self.bnd_a_min.par_chunks_mut((t_top * sw).max(1)))
            .zip(self.bnd_b.par_chunks_mut((t_bot * sw * nd).max(1)))
            .zip(self.bnd_b_min.par_chunks_mut((t_bot * sw).max(1)))
            .zip(self.v_bu.par_chunks_mut(2 * slot))
            .zip(self.cost_tmp.par_chunks_mut(2 * (nd + GAP)))
            .zip(self.vmin1.par_chunks_mut(2 * (sw + GAP)))
            .enumerate()
            .for_each(
                |(s, (((((((blk, ba), bam), bb), bbm), state), cost), vmin))| {
                    let geo = Geo { w, h, nd, pw };
                    let ws = blk.len() / (h * nd);
                    let (upper, lower) = blk.split_at_mut(m * ws * nd);
                    let (st_u, st_l) = state.split_at_mut(slot);
                    let (co_u, co_l) = cost.split_at_mut(nd + GAP);
                    let (vm_u, vm_l) = vmin.split_at_mut(sw + GAP);
                    let x0 = s * sw;
                    // One sweep: direction, its stored rows, row states, cost and minimum scratch,
                    // and the entering-state slots it fills (the other part's blocks).
                    let sweep = move |down: bool,
                                      blk: &mut [u8],
                                      st: &mut [u8],
                                      co: &mut [u8],
                                      vm: &mut [u8],
                                      (bnd, bnd_min, slots): (&mut [u8], &mut [u8], usize)| {
                        sweep_stripe(
                            isa,
                            geo,
                            sched,
                            down,
                            x0,
                            blk,
                            &mut st[..2 * ws * nd],
                            &mut co[..nd],
                            &mut vm[..ws],
                            &mut bnd[..slots * ws * nd],
                            &mut bnd_min[..slots * ws],
                            cl,
                            crr,
                            img,
                            p1,
                            lut,
                        )
                    };
                    let mut down = move || sweep(true, upper, st_u, co_u, vm_u, (bb, bbm, t_bot));
                    let up = move || sweep(false, lower, st_l, co_l, vm_l, (ba, bam, t_top));
                    if t_bot > 0 {
                        rayon::join(down, up);
                    } else {
                        down();
                    }
                },
            );
    }

    /// 4 paths, phase 2: row blocks, one task each. Upper blocks are swept bottom-up, computing the
    /// bottom-up path on the fly and reading the stored top-down one; lower blocks top-down, the
    /// other way round. Per row: costs, the on-the-fly vertical and left-right paths, then
    /// right-left fused with the sum of all four paths and the WTA.
    fn horizontal_four(&mut self, disp: &mut [f32]) {
        let (w, h, nd, sw, pw, isa) = (self.w, self.h, self.nd, self.sw, self.pw, self.isa);
        let (p1, lut, uniq) = (self.cfg.p1, &self.lut, self.cfg.uniqueness);
        let (cl, crr, img) = (&self.census_l, &self.crr, &self.pad_l);
        let geo = Geo { w, h, nd, pw };
        let (rpt, t_top) = (self.rows_per_task, self.t_top);
        let t_bot = h.div_ceil(rpt) - t_top;
        let td = &self.store8;
        let (bnd_a, bnd_a_min) = (&self.bnd_a, &self.bnd_a_min);
        let (bnd_b, bnd_b_min) = (&self.bnd_b, &self.bnd_b_min);
        disp.par_chunks_mut(rpt * w)
            .zip(self.best.par_chunks_mut(rpt * w))
            .zip(self.bcost.par_chunks_mut(rpt * w))
            .zip(self.rows.par_iter_mut())
            .enumerate()
            .for_each(|(t, (((d, best), bcost), sc))| {
                let RowScratch {
                    cost,
                    lr,
                    bu,
                    bumin,
                    rl,
                    sum: sc,
                    sub,
                } = sc;
                let (cost, lr) = (&mut cost[..w * nd], &mut lr[..w * nd]);
                let (bu, bumin) = (&mut bu[..2 * w * nd], &mut bumin[..w]);
                let (rl, sc, sub) = (&mut rl[..2 * nd], &mut sc[..nd], &mut sub[..2 * w]);
                let y0 = t * rpt;
                let rows = d.len() / w;
                let down = t >= t_top;
                // The vertical path's state entering this block (none for a block that starts at
                // the image's bottom row), into the slot its first row reads.
                let entering = if down {
                    Some((bnd_b, bnd_b_min, t_bot, t - t_top))
                } else if y0 + rows < h {
                    Some((bnd_a, bnd_a_min, t_top, t))
                } else {
                    None
                };
                if let Some((bnd, bnd_min, nslots, k)) = entering {
                    let (prev, _) = bu.split_at_mut(w * nd);
                    for x in 0..w {
                        let (s, xl) = (x / sw, x % sw);
                        let ws = sw.min(w - s * sw);
                        let o = s * sw * nslots + k * ws + xl;
                        prev[x * nd..(x + 1) * nd].copy_from_slice(&bnd[o * nd..(o + 1) * nd]);
                        bumin[x] = bnd_min[o];
                    }
                }
                let mut slot = 0;
                for n in 0..rows {
                    let i = if down { n } else { rows - 1 - n };
                    let y = y0 + i;
                    let (s0, s1) = bu.split_at_mut(w * nd);
                    let (prev, cur) = if slot == 0 { (&*s0, s1) } else { (&*s1, s0) };
                    let r = i * w..(i + 1) * w;
                    row_h(
                        isa,
                        geo,
                        y,
                        down,
                        uniq,
                        cost,
                        lr,
                        prev,
                        cur,
                        bumin,
                        rl,
                        sc,
                        sub,
                        Stored4 { td, sw },
                        &mut best[r.clone()],
                        &mut bcost[r.clone()],
                        &mut d[r],
                        cl,
                        crr,
                        img,
                        p1,
                        lut,
                    );
                    slot ^= 1;
                }
            });
    }

    /// Left-right check, rows in parallel.
    fn lr_check(&mut self, disp: &mut [f32]) {
        let (w, max_diff) = (self.w, self.cfg.lr_max_diff);
        disp.par_chunks_mut(w)
            .zip(self.best.par_chunks(w))
            .zip(self.bcost.par_chunks(w))
            .zip(self.claim_d.par_chunks_mut(w))
            .zip(self.claim_c.par_chunks_mut(w))
            .for_each(|((((d, b), c), cd), cc)| lr_check_row(b, c, d, cd, cc, max_diff));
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
                .zip(self.cost_tmp.par_chunks_mut(nd + GAP))
                .zip(tb_c.par_chunks_mut(sw * nd))
                .zip(d1_c.par_chunks_mut(sw * nd))
                .zip(d2_c.par_chunks_mut(sw * nd))
                .enumerate()
                .for_each(|(s, ((((blk, cost), tb), d1), d2))| {
                    let cost = &mut cost[..nd];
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
            let (rl, scratch, sub) = (&mut self.rl, &mut self.wta_tmp, &mut self.b_sub);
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
                            isa, geo, y, uniq, cost_b, ps_b, rl, scratch, sub, best, bcost, d, img,
                            p1, lut,
                        );
                    }
                },
            );
        }
    }
}

/// Elements between two tasks' scratch regions, so that no cache line is written by two threads
/// (false sharing cost the parallel passes up to half their speed). Two lines, as the adjacent-line
/// prefetcher pairs them.
const GAP: usize = 128;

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

/// Phase 2 scratch of one row block (4 paths).
#[derive(Debug)]
struct RowScratch {
    /// Costs and the left-right path of the row (`w * nd` each).
    cost: Vec<u8>,
    lr: Vec<u8>,
    /// The bottom-up state, two row slots (`2 * w * nd`), and its per-column minimum (`w`).
    bu: Vec<u8>,
    bumin: Vec<u8>,
    /// Right-left double buffer (`2 * nd`) and the sums of one pixel (`nd`).
    rl: Vec<u8>,
    sum: Vec<u16>,
    /// The costs either side of each winner of the row (`2 * w`).
    sub: Vec<u16>,
}

impl RowScratch {
    /// Every buffer has [`GAP`] spare elements at its end, so that two blocks' buffers never share
    /// a cache line however the allocator places them.
    fn new(w: usize, nd: usize) -> Self {
        Self {
            cost: vec![0; w * nd + GAP],
            lr: vec![0; w * nd + GAP],
            bu: vec![0; 2 * w * nd + GAP],
            bumin: vec![0; w + GAP],
            rl: vec![0; 2 * nd + GAP],
            sum: vec![0; nd + GAP],
            sub: vec![0; 2 * w + GAP],
        }
    }
}

/// Read access to the 4-path top-down store.
#[derive(Debug, Clone, Copy)]
struct Stored4<'a> {
    td: &'a [u8],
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

/// `dst.copy_from_slice(src)` with non-temporal stores where the target has them (x86_64: SSE2,
/// 16-byte aligned `dst`): the store is read back by another pass much later, so writing it through
/// the cache would only cost a read-for-ownership per line and evict what the pass needs.
#[inline(always)]
fn stream_copy(dst: &mut [u8], src: &[u8]) {
    #[cfg(target_arch = "x86_64")]
    if dst.len() == src.len()
        && dst.len().is_multiple_of(16)
        && (dst.as_ptr() as usize).is_multiple_of(16)
    {
        use std::arch::x86_64::{__m128i, _mm_loadu_si128, _mm_stream_si128};
        for (d, s) in dst.chunks_exact_mut(16).zip(src.chunks_exact(16)) {
            // SAFETY: SSE2 is part of the x86_64 baseline; `s` and `d` are 16 valid bytes each, and
            // `d` is 16-byte aligned (checked above: the start is, and every chunk is 16 bytes).
            unsafe {
                let v = _mm_loadu_si128(s.as_ptr().cast::<__m128i>());
                _mm_stream_si128(d.as_mut_ptr().cast::<__m128i>(), v);
            }
        }
        return;
    }
    dst.copy_from_slice(src);
}

/// Orders the non-temporal stores of [`stream_copy`] before anything that follows.
#[inline(always)]
fn stream_fence() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE (baseline on x86_64); a fence has no other effect.
    unsafe {
        std::arch::x86_64::_mm_sfence();
    }
}

/// The 4-path row-block schedule phase 1 works to: blocks of `rpt` rows, the first `t_top` of them
/// (rows `0..m`) upper, the rest lower, `nblk` in all.
#[derive(Debug, Clone, Copy)]
struct Sched {
    rpt: usize,
    t_top: usize,
    nblk: usize,
    m: usize,
}

multiversion! {
    /// One vertical path over a column stripe (`vmin.len()` columns from `x0`), for 4-path phase 1.
    /// `down`: top-down from row 0, stored for rows `0..m` (`blk` row `y`), then continued unstored
    /// to the last lower block's entering row; the state after row `t * rpt - 1` (lower block `t`)
    /// goes to slot `t - t_top` of `bnd` / `bnd_min`. Otherwise bottom-up from row `h - 1`, stored
    /// for rows `m..h` (`blk` row `y - m`), continued up to row `rpt`; the state at row
    /// `(t + 1) * rpt` (upper block `t`) goes to slot `t`. The path runs in `state` (two row slots
    /// of the stripe, in cache); stored rows are streamed past the cache.
    fn sweep_stripe(
        geo: Geo,
        sched: Sched,
        down: bool,
        x0: usize,
        blk: &mut [u8],
        state: &mut [u8],
        cost: &mut [u8],
        vmin: &mut [u8],
        bnd: &mut [u8],
        bnd_min: &mut [u8],
        cl: &[u64],
        crr: &[u64],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, h, nd, pw } = geo;
        let Sched { rpt, t_top, nblk, m } = sched;
        let ws = vmin.len();
        let row = ws * nd;
        // Rows swept, in sweep order: `down` covers `0..end`, otherwise `start..h` from the bottom.
        let (n_rows, n_stored) = if down {
            let end = if nblk > t_top { ((nblk - 1) * rpt).max(m) } else { m };
            (end, m)
        } else {
            (h.saturating_sub(rpt), h - m)
        };
        for n in 0..n_rows {
            let y = if down { n } else { h - 1 - n };
            let crow = &crr[y * (w + nd)..(y + 1) * (w + nd)];
            let (s0, s1) = state.split_at_mut(row);
            let (prev, cur) = if n % 2 == 0 { (&*s1, s0) } else { (&*s0, s1) };
            let first = if down { y == 0 } else { y + 1 == h };
            for xl in 0..ws {
                let x = x0 + xl;
                let out = &mut cur[xl * nd..(xl + 1) * nd];
                if first {
                    cost_pixel(cl[y * w + x], crow, x, w, out);
                    vmin[xl] = min_u8(out);
                } else {
                    cost_pixel(cl[y * w + x], crow, x, w, cost);
                    let p = &prev[xl * nd..(xl + 1) * nd];
                    let yn = if down { y - 1 } else { y + 1 };
                    let di = (pixel(img, pw, x, y) - pixel(img, pw, x, yn)).unsigned_abs();
                    vmin[xl] = path_step(p, vmin[xl], cost, out, p1, lut[di as usize]);
                }
            }
            if n < n_stored {
                let at = if down { y } else { y - m };
                stream_copy(&mut blk[at * row..(at + 1) * row], cur);
            }
            let k = if down {
                let t = (y + 1) / rpt;
                ((y + 1) % rpt == 0 && t >= t_top && t < nblk).then(|| t - t_top)
            } else {
                (y % rpt == 0 && y >= rpt && y / rpt <= t_top).then(|| y / rpt - 1)
            };
            if let Some(k) = k {
                bnd[k * row..(k + 1) * row].copy_from_slice(cur);
                bnd_min[k * ws..(k + 1) * ws].copy_from_slice(vmin);
            }
        }
        stream_fence();
    }
}

multiversion! {
    /// 4 paths, one row of phase 2: costs, the on-the-fly vertical path (from `bu_prev`, the row
    /// above when `down`, else below, into `bu_cur`, with the per-column minimum `bumin` updated in
    /// place) and left-right forward, then right-left backward with the sum of all four paths (the
    /// other vertical path read from the store) and the WTA.
    fn row_h(
        geo: Geo,
        y: usize,
        down: bool,
        uniq: u8,
        cost: &mut [u8],
        lr: &mut [u8],
        bu_prev: &[u8],
        bu_cur: &mut [u8],
        bumin: &mut [u8],
        rl: &mut [u8],
        sc: &mut [u16],
        sub: &mut [u16],
        stored: Stored4<'_>,
        best: &mut [i32],
        bcost: &mut [u32],
        disp: &mut [f32],
        cl: &[u64],
        crr: &[u64],
        img: &[u8],
        p1: u8,
        lut: &[u8; 256],
    ) {
        let Geo { w, h, nd, pw } = geo;
        let crow = &crr[y * (w + nd)..(y + 1) * (w + nd)];
        let mut mn = 0u8;
        for x in 0..w {
            let r = x * nd..(x + 1) * nd;
            cost_pixel(cl[y * w + x], crow, x, w, &mut cost[r.clone()]);
            let c = &cost[r.clone()];
            let i0 = pixel(img, pw, x, y);
            if (down && y == 0) || (!down && y + 1 == h) {
                bu_cur[r.clone()].copy_from_slice(c);
                bumin[x] = min_u8(c);
            } else {
                let yn = if down { y - 1 } else { y + 1 };
                let di = (i0 - pixel(img, pw, x, yn)).unsigned_abs() as usize;
                let p = &bu_prev[r.clone()];
                bumin[x] = path_step(p, bumin[x], c, &mut bu_cur[r.clone()], p1, lut[di]);
            }
            if x == 0 {
                lr[..nd].copy_from_slice(c);
                mn = min_u8(c);
            } else {
                let (done, rest) = lr.split_at_mut(x * nd);
                let p = &done[(x - 1) * nd..];
                let di = (i0 - pixel(img, pw, x - 1, y)).unsigned_abs() as usize;
                mn = path_step(p, mn, c, &mut rest[..nd], p1, lut[di]);
            }
        }
        let (mut ra, mut rb) = rl.split_at_mut(nd);
        let sw = stored.sw;
        for x in (0..w).rev() {
            let r = x * nd..(x + 1) * nd;
            let c = &cost[r.clone()];
            if x + 1 == w {
                rb[..nd].copy_from_slice(c);
                mn = min_u8(c);
            } else {
                let di = (pixel(img, pw, x, y) - pixel(img, pw, x + 1, y)).unsigned_abs() as usize;
                mn = path_step(&ra[..nd], mn, c, &mut rb[..nd], p1, lut[di]);
            }
            let (s, xl) = (x / sw, x % sw);
            let ws = sw.min(w - s * sw);
            let base = s * sw * h * nd + (y * ws + xl) * nd;
            // The stored path comes from DRAM: ask for the pixel PREFETCH_PX to the left.
            if xl >= PREFETCH_PX {
                for line in (0..nd).step_by(64) {
                    prefetch(stored.td, base - PREFETCH_PX * nd + line);
                }
            }
            let (q, l, b) = (&rb[..nd], &lr[r.clone()], &bu_cur[r]);
            let mut macc = [u16::MAX; LANES];
            for k in 0..nd / LANES {
                let o = k * LANES;
                let (qv, lv, bv, tv) = (ld8(q, o), ld8(l, o), ld8(b, o), ld8(stored.td, base + o));
                let mut t = [0u16; LANES];
                for i in 0..LANES {
                    t[i] = u16::from(qv[i]) + u16::from(lv[i]) + u16::from(tv[i]) + u16::from(bv[i]);
                    macc[i] = macc[i].min(t[i]);
                }
                sc[o..o + LANES].copy_from_slice(&t);
            }
            std::mem::swap(&mut ra, &mut rb);
            let mn_s = macc.iter().fold(u16::MAX, |a, &b| a.min(b));
            let (cm, cp) = sub.split_at_mut(w);
            wta_pixel(sc, mn_s, uniq, &mut best[x], &mut bcost[x], &mut cm[x], &mut cp[x]);
        }
        let (cm, cp) = sub.split_at(w);
        subpixel_row(best, bcost, cm, cp, disp, nd);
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
        sub: &mut [u16],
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
            let (cm, cp) = sub.split_at_mut(w);
            wta_pixel(sc, mn_s, uniq, &mut best[x], &mut bcost[x], &mut cm[x], &mut cp[x]);
        }
        let (cm, cp) = sub.split_at(w);
        subpixel_row(best, bcost, cm, cp, disp, nd);
    }
}

/// Winner-take-all of one pixel over its aggregated costs `sc` (minimum `mn_s`): the lowest disparity
/// reaching the minimum (ties go to the smaller disparity) and the optional uniqueness test. Writes
/// the winner (`-1` when rejected), its cost, and the costs either side of it (`cm`, `cp`, 0 past
/// the range) for [`subpixel_row`].
#[inline(always)]
fn wta_pixel(
    sc: &[u16],
    mn_s: u16,
    uniq: u8,
    best: &mut i32,
    bcost: &mut u32,
    cm: &mut u16,
    cp: &mut u16,
) {
    let nd = sc.len();
    // Branch-free: every block is tested and the lowest matching one is kept (a data-dependent
    // early exit mispredicted about once a pixel).
    let mut bd = 0;
    for k in (0..nd / LANES).rev() {
        let t = ld16(sc, k * LANES);
        let mut mask = 0u32;
        for i in 0..LANES {
            mask |= u32::from(t[i] == mn_s) << i;
        }
        if mask != 0 {
            bd = k * LANES + mask.trailing_zeros() as usize;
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
            *best = -1;
            *bcost = u32::MAX;
            return;
        }
    }
    *best = bd as i32;
    *bcost = u32::from(mn_s);
    *cm = if bd > 0 { sc[bd - 1] } else { 0 };
    *cp = if bd + 1 < nd { sc[bd + 1] } else { 0 };
}

/// The disparities of one row from its WTA results ([`wta_pixel`]): [`INVALID_DISP`] where rejected,
/// else the parabola sub-pixel refinement, the same arithmetic as [`subpixel`] (so bit-identical),
/// written select-only so that the row vectorises.
#[inline(always)]
fn subpixel_row(best: &[i32], bcost: &[u32], cm: &[u16], cp: &[u16], disp: &mut [f32], nd: usize) {
    let n = disp.len();
    let (best, bcost, cm, cp) = (&best[..n], &bcost[..n], &cm[..n], &cp[..n]);
    for x in 0..n {
        let d = best[x];
        let (m, c0, p) = (i32::from(cm[x]), bcost[x] as i32, i32::from(cp[x]));
        let denom = m + p - 2 * c0;
        // Only used where `denom > 0`; elsewhere it may be inf or NaN and is discarded.
        let off = (m - p) as f32 / (2 * denom) as f32;
        let sub = d as f32 + off.clamp(-0.5, 0.5);
        let refine = d > 0 && d + 1 < nd as i32 && denom > 0;
        disp[x] = if d < 0 {
            INVALID_DISP
        } else if refine {
            sub
        } else {
            d as f32
        };
    }
}
