//! The proposal stage: grids + accumulators, exhaustive scoring of every candidate, ranking and greedy 2D
//! NMS (paper Sec. 3.2 "Inference"). `new` allocates every buffer; `process` allocates nothing in the
//! normal case and never panics on its inputs.
//!
//! Ranking without sorting everything: the sweep records each row's energy range; one pass builds a
//! histogram per group of the energies over the group's range, and the candidates of the lowest bins (a
//! band holding about `select_factor * k` of them) are collected, sorted and fed to NMS. Only if NMS runs
//! out of candidates before keeping `k` boxes is the next band collected. The histogram and the first
//! band's collection run over [`RANK_CHUNKS`] blocks of `x` for all groups at once (so both cores share
//! them whatever the number of groups); each block counting-sorts its part of the band into its own
//! region, and NMS gathers a bin from the regions when it reaches it. The proposals do not depend on the
//! binning: bins are monotone in the energy and each bin is sorted by `(energy, id)`, so NMS always sees
//! the candidates in `(energy, id)` order.

use prop3d_frames::Proposal;
use prop3d_simd::{Isa, SimdChoice, multiversion};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::grid::{BuildStats, Camera, GridSpec, RoadPlane, VoxelGrids};
use crate::model::{ProposalModel, Template, Variant, Weights};
use crate::nms::{Nms, NmsBins, NmsLists, Query};
use crate::sweep::{self, BoxShape, ORIENTATIONS, PLANES, RowJob};

/// Histogram bins of the ranking.
const BINS: usize = 4096;

/// Stage configuration (`[proposals]` in a pipeline TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    pub grid: GridSpec,
    /// Proposals kept per group (per class for the class-dependent variant). Paper: 2000.
    pub k: usize,
    /// NMS threshold on the 2D IoU. Paper: 0.75.
    pub nms_delta: f32,
    pub variant: Variant,
    /// The first ranking band holds about `select_factor * k` candidates.
    pub select_factor: usize,
    /// Instruction set of the hot loops (`auto`, `avx2` or `portable`; every one gives the same bits).
    pub simd: SimdChoice,
}

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            grid: GridSpec::default(),
            k: 2000,
            nms_delta: 0.75,
            variant: Variant::ClassDependent,
            select_factor: 64,
            simd: SimdChoice::Auto,
        }
    }
}

/// Counts and timings of one `process` call.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ProcessStats {
    pub build: BuildStats,
    /// Candidates scored (non-empty boxes).
    pub scored: usize,
    /// Candidates offered to NMS.
    pub offered: usize,
    /// Proposals written.
    pub written: usize,
    /// Seconds in grids + accumulators, scoring, ranking + NMS.
    pub t_grids_s: f64,
    pub t_score_s: f64,
    pub t_nms_s: f64,
    /// Summed over groups (which run in parallel): histogram and band collection passes.
    pub t_hist_s: f64,
    pub t_collect_s: f64,
    pub t_sort_s: f64,
    /// The greedy NMS offers (projection excluded): summed over groups, and of the slowest group
    /// (the critical path of the NMS phase).
    pub t_offer_s: f64,
    pub t_offer_max_s: f64,
}

/// A candidate slot: a group's template at an orientation on a plane.
#[derive(Debug, Clone, Copy)]
pub struct Slot {
    pub group: usize,
    pub template: usize,
    pub orient: usize,
    /// `None` when the template does not fit the grid.
    pub shape: Option<BoxShape>,
}

#[derive(Debug)]
struct GroupState {
    templates: Vec<Template>,
    weights: Weights,
    /// Height-prior volume of the group.
    prior: usize,
    /// The group's slots `slots[s0..s1]`.
    s0: usize,
    s1: usize,
    hist: Vec<u32>,
    /// Write offsets of the counting sort, per bin.
    offs: Vec<u32>,
    cand: Vec<(f32, u32)>,
    /// One bin of the first band, gathered from the blocks' regions of `cand`.
    bin_buf: Vec<(f32, u32)>,
    /// Decoded and projected candidates of one batch (`PROJECT_BATCH`), computed in parallel (`None`:
    /// no 2D box); two of them, so that the next batch is prepared while this one is offered.
    boxes: Vec<Option<Projected>>,
    boxes2: Vec<Option<Projected>>,
    /// The candidates of those two batches (`PROJECT_BATCH` each).
    batch: Vec<(f32, u32)>,
    batch2: Vec<(f32, u32)>,
    nms: Nms,
}

/// A decoded candidate, its 2D box and that box's NMS query.
type Projected = (CandidateBox, [f32; 4], Query);

/// Candidates decoded and projected in parallel before the sequential greedy NMS takes them in order.
/// NMS stops at `k` kept, so up to one batch is projected for nothing; small enough for that, large
/// enough to split into [`PROJECT_CHUNK`] tasks that keep the other core busy while the largest group
/// (cars: 105-158 k offers against 20-32 k for the others on LIDAR frames 000001-000005) runs alone.
const PROJECT_BATCH: usize = 4096;
const PROJECT_CHUNK: usize = 512;

/// The proposal stage.
#[derive(Debug)]
pub struct ProposalStage {
    cfg: StageConfig,
    grids: VoxelGrids,
    groups: Vec<GroupState>,
    slots: Vec<Slot>,
    /// Energies `[x][slot][z]`: one row per (x, slot); candidate id = row * nz + z.
    energies: Vec<f32>,
    row_range: Vec<(f32, f32)>,
    /// Per row: its finite energies lie in `[first, end)` (see [`sweep::finite_span`]), so that the
    /// ranking passes read ~40 % of the rows that have any (`(0, 0)` for the others).
    row_span: Vec<(u32, u32)>,
    grow: usize,
    /// Per block of `x` and group: histogram (`[block][group][bin]`).
    block_hist: Vec<u32>,
    /// Per block of `x` and group: write cursors of the first band's counting sort, region-relative.
    block_offs: Vec<u32>,
}

/// One decoded candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CandidateBox {
    pub class: u32,
    pub template: u32,
    /// KITTI bottom centre.
    pub location: [f32; 3],
    /// KITTI h, w, l.
    pub size: [f32; 3],
    pub yaw: f32,
}

impl ProposalStage {
    /// Allocates everything for images up to `max_width x max_height`.
    pub fn new(
        cfg: StageConfig,
        model: &ProposalModel,
        max_width: u32,
        max_height: u32,
    ) -> Result<Self, Error> {
        if cfg.k == 0 || cfg.k > 16_384 {
            return Err(Error::BadConfig {
                field: "proposals.k",
                reason: "must be 1..=16384",
            });
        }
        if !(cfg.nms_delta > 0.0 && cfg.nms_delta <= 1.0) {
            return Err(Error::BadConfig {
                field: "proposals.nms_delta",
                reason: "must be in (0, 1]",
            });
        }
        if cfg.select_factor == 0 {
            return Err(Error::BadConfig {
                field: "proposals.select_factor",
                reason: "must be >= 1",
            });
        }
        if model.groups.is_empty() || model.groups.len() > MAX_GROUPS {
            return Err(Error::BadConfig {
                field: "model",
                reason: "1 to 8 template groups",
            });
        }
        let priors: Vec<_> = model.groups.iter().map(|g| g.prior).collect();
        let grids = VoxelGrids::new(cfg.grid.clone(), &priors, max_width, max_height)?;
        let d = grids.dims();
        let sigma_layers = sigma_layers(model.sigma_road_m, cfg.grid.voxel_m);
        let mut groups = Vec::with_capacity(model.groups.len());
        let mut slots = Vec::new();
        for (gi, g) in model.groups.iter().enumerate() {
            let s0 = slots.len();
            for (ti, t) in g.templates.iter().enumerate() {
                for orient in 0..ORIENTATIONS.len() {
                    for plane in 0..PLANES {
                        slots.push(Slot {
                            group: gi,
                            template: ti,
                            orient,
                            shape: sweep::box_shape(&grids, t, orient, plane, sigma_layers),
                        });
                    }
                }
            }
            groups.push(GroupState {
                templates: g.templates.clone(),
                weights: g.weights,
                prior: gi,
                s0,
                s1: slots.len(),
                hist: vec![0; BINS],
                offs: vec![0; BINS],
                // Room for the first two bands (the second is twice the first), so that the normal
                // path does not allocate; a third band (rare) may grow it.
                cand: Vec::with_capacity(cfg.k * cfg.select_factor * 4),
                bin_buf: Vec::with_capacity(cfg.k * cfg.select_factor * 4),
                boxes: vec![None; PROJECT_BATCH],
                boxes2: vec![None; PROJECT_BATCH],
                batch: Vec::with_capacity(PROJECT_BATCH),
                batch2: Vec::with_capacity(PROJECT_BATCH),
                nms: Nms::new(cfg.nms_delta, cfg.k, max_width, max_height),
            });
        }
        if let Some(big) = slots
            .iter()
            .filter_map(|s| s.shape)
            .find(|s| s.voxels() > crate::grid::MAX_PACKED_BOX_VOXELS)
        {
            let _ = big;
            return Err(Error::BadConfig {
                field: "templates",
                reason: "a template box exceeds 65535 voxels (the packed occupancy sums)",
            });
        }
        let rows = d.nx * slots.len();
        if rows * d.nz > u32::MAX as usize || rows > 1 << (32 - RANK_ID_Z_BITS) {
            return Err(Error::BadConfig {
                field: "grid",
                reason: "more than 2^32 candidates or 2^21 rows (x voxels times slots)",
            });
        }
        let grow = sweep::grow_voxels(cfg.grid.voxel_m);
        let block_bins = RANK_CHUNKS * groups.len() * BINS;
        let mut grids = grids;
        grids.set_isa(Isa::detect(cfg.simd));
        Ok(Self {
            block_hist: vec![0; block_bins],
            block_offs: vec![0; block_bins],
            energies: vec![f32::INFINITY; rows * d.nz],
            row_range: vec![(f32::INFINITY, f32::NEG_INFINITY); rows],
            row_span: vec![(0, 0); rows],
            grids,
            groups,
            slots,
            grow,
            cfg,
        })
    }

    pub fn config(&self) -> &StageConfig {
        &self.cfg
    }

    /// Instruction set of the hot loops (from `simd` in the config and the CPU).
    pub fn isa(&self) -> Isa {
        self.grids.isa()
    }

    /// The grids of the last frame.
    pub fn grids(&self) -> &VoxelGrids {
        &self.grids
    }

    /// Most proposals one `process` writes (`k` per group).
    pub fn max_output(&self) -> usize {
        self.cfg.k * self.groups.len()
    }

    /// Number of groups (3 class-dependent, 1 class-independent).
    pub fn groups(&self) -> usize {
        self.groups.len()
    }

    /// All candidate slots; group `g` owns `group_slots(g)`.
    pub fn slots(&self) -> &[Slot] {
        &self.slots
    }

    /// The slot range of group `g`.
    pub fn group_slots(&self, g: usize) -> std::ops::Range<usize> {
        self.groups.get(g).map(|s| s.s0..s.s1).unwrap_or(0..0)
    }

    /// Replaces the weights of group `g` (learning).
    pub fn set_weights(&mut self, g: usize, w: Weights) {
        if let Some(gs) = self.groups.get_mut(g) {
            gs.weights = w;
        }
    }

    /// Candidate id of `(slot, ix, iz)`.
    pub fn candidate_id(&self, slot: usize, ix: usize, iz: usize) -> usize {
        (ix * self.slots.len() + slot) * self.grids.dims().nz + iz
    }

    /// `(slot, ix, iz)` of a candidate id.
    pub fn candidate_position(&self, id: usize) -> (usize, usize, usize) {
        let nz = self.grids.dims().nz;
        let r = id / nz;
        (r % self.slots.len(), r / self.slots.len(), id % nz)
    }

    /// Energy of candidate `id` in the last scored frame (`+inf` = not sampled).
    pub fn energy_of(&self, id: usize) -> f32 {
        self.energies.get(id).copied().unwrap_or(f32::INFINITY)
    }

    /// Calls `f(id, energy)` for every sampled candidate of group `g` in the last scored frame.
    pub fn for_each_candidate(&self, g: usize, mut f: impl FnMut(usize, f32)) {
        let nz = self.grids.dims().nz;
        let ns = self.slots.len();
        for s in self.group_slots(g) {
            for ix in 0..self.grids.dims().nx {
                let r = ix * ns + s;
                if self.row_range[r].0 == f32::INFINITY {
                    continue;
                }
                let (a, b) = span(self.row_span[r], nz);
                for (iz, &e) in self.energies[r * nz + a..r * nz + b].iter().enumerate() {
                    if e < f32::INFINITY {
                        f(r * nz + a + iz, e);
                    }
                }
            }
        }
    }

    /// The potentials of candidate `id` (scalar reference path); `None` for an empty box.
    pub fn candidate_features(&self, id: usize) -> Option<[f32; 4]> {
        let (s, ix, iz) = self.candidate_position(id);
        let sl = self.slots.get(s)?;
        let sh = sl.shape?;
        let d = self.grids.dims();
        if ix + sh.lx > d.nx || iz + sh.lz > d.nz {
            return None;
        }
        sweep::features(
            &self.grids,
            self.groups[sl.group].prior,
            &sh,
            ix,
            iz,
            self.grow,
        )
    }

    /// The KITTI box of candidate `id` (needs a scored frame).
    pub fn candidate_box(&self, id: usize) -> Option<CandidateBox> {
        let (s, ix, iz) = self.candidate_position(id);
        let sl = self.slots.get(s)?;
        let sh = sl.shape?;
        let (plane, _) = self.grids.frame_geometry()?;
        let g = &self.groups[sl.group];
        Some(decode(
            self.grids.spec(),
            plane,
            &g.templates[sl.template],
            sl.template,
            sl.orient,
            &sh,
            ix,
            iz,
        ))
    }

    /// Builds the grids of a frame and scores every candidate (no ranking).
    pub fn score(
        &mut self,
        points: &[[f32; 4]],
        plane: [f32; 4],
        camera: Camera,
    ) -> Result<ProcessStats, Error> {
        let t0 = std::time::Instant::now();
        let plane = RoadPlane::new(plane)?;
        let build = tracing::trace_span!("voxel grids")
            .in_scope(|| self.grids.build(points, plane, camera))?;
        let t1 = std::time::Instant::now();
        let _energy = tracing::trace_span!("3d box energies").entered();
        let d = self.grids.dims();
        let ns = self.slots.len();
        let grids = &self.grids;
        let groups = &self.groups;
        let slots = &self.slots;
        let grow = self.grow;
        let isa = self.grids.isa();
        // One task per x: all slots of all groups, so the accumulator slabs a task reads are shared by
        // every slot and stay in cache.
        self.energies
            .par_chunks_mut(ns * d.nz)
            .zip(self.row_range.par_chunks_mut(ns))
            .zip(self.row_span.par_chunks_mut(ns))
            .enumerate()
            .for_each(|(ix, ((rows, ranges), spans))| {
                score_x(
                    isa, ix, rows, ranges, spans, grids, groups, slots, grow, &camera,
                )
            });
        let t2 = std::time::Instant::now();
        Ok(ProcessStats {
            build,
            t_grids_s: (t1 - t0).as_secs_f64(),
            t_score_s: (t2 - t1).as_secs_f64(),
            ..Default::default()
        })
    }

    /// The whole stage for one frame: grids, scoring, ranking and NMS. Writes up to `k` proposals per
    /// group into `out` (group after group, best first within a group) and returns how many, with stats.
    pub fn process(
        &mut self,
        points: &[[f32; 4]],
        plane: [f32; 4],
        camera: Camera,
        out: &mut [Proposal],
    ) -> Result<(usize, ProcessStats), Error> {
        // Spans for `prop3d run --trace` (disabled callsites otherwise).
        let mut stats = tracing::trace_span!("proposal energies")
            .in_scope(|| self.score(points, plane, camera))?;
        let _select = tracing::trace_span!("proposal selection").entered();
        let t2 = std::time::Instant::now();
        let Some((plane, camera)) = self.grids.frame_geometry() else {
            return Err(Error::BadInput {
                field: "frame",
                reason: "grids not built",
            });
        };
        let d = self.grids.dims();
        let n_groups = self.groups.len();
        let chunk = (out.len() / n_groups).min(self.cfg.k);
        if chunk == 0 {
            return Ok((0, stats));
        }
        let isa = self.grids.isa();
        let ctx = RankCtx {
            isa,
            energies: &self.energies,
            row_range: &self.row_range,
            row_span: &self.row_span,
            slots: &self.slots,
            spec: self.grids.spec(),
            plane,
            cam: camera,
            nx: d.nx,
            nz: d.nz,
            k: chunk,
            factor: self.cfg.select_factor,
        };
        let mut counts = [RankCounts::default(); MAX_GROUPS];
        let mut outs: [&mut [Proposal]; MAX_GROUPS] = Default::default();
        let mut rest = &mut out[..];
        for o in outs.iter_mut().take(n_groups) {
            let (a, b) = rest.split_at_mut(chunk);
            *o = a;
            rest = b;
        }
        // Binning of each group: its energy range from the row ranges.
        let mut binning = [Binning::EMPTY; MAX_GROUPS];
        for (gi, g) in self.groups.iter().enumerate() {
            let (lo, hi) = (0..d.nx)
                .flat_map(|ix| (g.s0..g.s1).map(move |s| ix * ctx.slots.len() + s))
                .map(|r| ctx.row_range[r])
                .fold((f32::INFINITY, f32::NEG_INFINITY), |a, r| {
                    (a.0.min(r.0), a.1.max(r.1))
                });
            binning[gi] = Binning::new(lo, hi);
        }
        // Histograms: blocks of x in parallel, all groups at once.
        let gb = n_groups * BINS;
        let nxb = d.nx.div_ceil(RANK_CHUNKS);
        let th = std::time::Instant::now();
        self.block_hist
            .par_chunks_mut(gb)
            .enumerate()
            .for_each(|(c, h)| {
                hist_block(isa, c * nxb..((c + 1) * nxb).min(d.nx), h, &ctx, &binning)
            });
        // Merge, and choose each group's first band [0, b1).
        let target = (ctx.factor * ctx.k).max(1);
        let mut band_end = [0usize; MAX_GROUPS];
        let mut region_start = [[0usize; MAX_GROUPS]; RANK_CHUNKS];
        for (gi, g) in self.groups.iter_mut().enumerate() {
            g.hist.iter_mut().for_each(|v| *v = 0);
            for c in 0..RANK_CHUNKS {
                let h = &self.block_hist[c * gb + gi * BINS..c * gb + (gi + 1) * BINS];
                for (a, &v) in g.hist.iter_mut().zip(h) {
                    *a += v;
                }
            }
            let mut b1 = 0usize;
            let mut n = 0usize;
            while b1 < BINS && n < target {
                n += g.hist[b1] as usize;
                b1 += 1;
            }
            if n == 0 {
                b1 = 0;
            }
            band_end[gi] = b1;
            // Block regions of the band in `cand`, and each block's cursors per bin.
            let mut at = 0usize;
            for (c, starts) in region_start.iter_mut().enumerate() {
                starts[gi] = at;
                let base = c * gb + gi * BINS;
                let mut local = 0u32;
                for b in 0..b1 {
                    self.block_offs[base + b] = local;
                    local += self.block_hist[base + b];
                }
                at += local as usize;
            }
            g.cand.clear();
            g.cand.resize(at, (0.0, 0));
        }
        let t_hist = th.elapsed().as_secs_f64();
        // Collection of the first band: blocks in parallel, each into its own regions.
        let tc = std::time::Instant::now();
        {
            let mut regions: [[&mut [(f32, u32)]; MAX_GROUPS]; RANK_CHUNKS] = Default::default();
            for (gi, g) in self.groups.iter_mut().enumerate() {
                let mut rest = &mut g.cand[..];
                for c in 0..RANK_CHUNKS {
                    let len = region_start
                        .get(c + 1)
                        .map_or(rest.len(), |n| n[gi] - region_start[c][gi]);
                    let (a, b) = rest.split_at_mut(len.min(rest.len()));
                    regions[c][gi] = a;
                    rest = b;
                }
            }
            self.block_offs
                .par_chunks_mut(gb)
                .zip(regions.par_iter_mut())
                .enumerate()
                .for_each(|(c, (offs, regs))| {
                    let xs = c * nxb..((c + 1) * nxb).min(d.nx);
                    collect_block(isa, xs, offs, regs, &ctx, &binning, &band_end)
                });
        }
        let t_collect = tc.elapsed().as_secs_f64();
        let first = FirstBands {
            block_hist: &self.block_hist,
            block_offs: &self.block_offs,
            region_start: &region_start,
            band_end: &band_end,
            binning: &binning,
            groups: n_groups,
        };
        // NMS: groups in parallel, each into its own chunk of `out`.
        let _nms = tracing::trace_span!("nms").entered();
        self.groups
            .par_iter_mut()
            .enumerate()
            .zip(outs.par_iter_mut())
            .zip(counts.par_iter_mut())
            .for_each(|(((gi, g), o), c)| *c = rank_and_suppress(g, gi, &ctx, &first, o));
        stats.t_hist_s = t_hist;
        stats.t_collect_s = t_collect;
        let mut written = 0;
        for (gi, c) in counts.iter().enumerate().take(n_groups) {
            stats.scored += c.scored;
            stats.offered += c.offered;
            stats.t_collect_s += c.t_collect_s;
            stats.t_sort_s += c.t_sort_s;
            stats.t_offer_s += c.t_offer_s;
            stats.t_offer_max_s = stats.t_offer_max_s.max(c.t_offer_s);
            if gi * chunk != written {
                out.copy_within(gi * chunk..gi * chunk + c.written, written);
            }
            written += c.written;
        }
        stats.written = written;
        stats.t_nms_s = t2.elapsed().as_secs_f64();
        Ok((written, stats))
    }
}

multiversion! {
    /// Scores every slot of row `ix` (see [`ProposalStage::score`]).
    fn score_x(
        ix: usize,
        rows: &mut [f32],
        ranges: &mut [(f32, f32)],
        spans: &mut [(u32, u32)],
        grids: &VoxelGrids,
        groups: &[GroupState],
        slots: &[Slot],
        grow: usize,
        camera: &Camera,
    ) {
        let nz = grids.dims().nz;
        for (((sl, out), range), sp) in slots
            .iter()
            .zip(rows.chunks_mut(nz))
            .zip(ranges)
            .zip(spans)
        {
            let Some(shape) = sl.shape else {
                out.iter_mut().for_each(|e| *e = f32::INFINITY);
                *range = (f32::INFINITY, f32::NEG_INFINITY);
                *sp = (0, 0);
                continue;
            };
            let g = &groups[sl.group];
            let far = if shape.plane == 0 {
                0
            } else {
                sweep::far_start(grids, &shape, ix)
            };
            let first_iz = far.max(sweep::view_start(grids, &shape, ix, camera));
            let job = RowJob {
                grids,
                prior: g.prior,
                shape,
                ix,
                grow,
                weights: g.weights,
                first_iz,
            };
            *range = sweep::sweep_row(&job, out);
            *sp = if range.0 < f32::INFINITY {
                let (a, b) = sweep::finite_span(out);
                (a as u32, b as u32)
            } else {
                (0, 0)
            };
        }
    }
}

multiversion! {
    /// Histogram of one block of `x` (all groups, `h[group * BINS + bin]`).
    fn hist_block(
        xs: std::ops::Range<usize>,
        h: &mut [u32],
        ctx: &RankCtx<'_>,
        binning: &[Binning; MAX_GROUPS],
    ) {
        h.iter_mut().for_each(|v| *v = 0);
        let ns = ctx.slots.len();
        for ix in xs {
            for (s, sl) in ctx.slots.iter().enumerate() {
                let r = ix * ns + s;
                if ctx.row_range[r].0 == f32::INFINITY {
                    continue;
                }
                let bn = binning[sl.group];
                let hg = &mut h[sl.group * BINS..(sl.group + 1) * BINS];
                let (a, b) = span(ctx.row_span[r], ctx.nz);
                for &e in &ctx.energies[r * ctx.nz + a..r * ctx.nz + b] {
                    if e < f32::INFINITY {
                        hg[bn.bin(e)] += 1;
                    }
                }
            }
        }
    }
}

multiversion! {
    /// The first band's candidates of one block of `x`, counting-sorted into the block's regions.
    fn collect_block(
        xs: std::ops::Range<usize>,
        offs: &mut [u32],
        regs: &mut [&mut [(f32, u32)]; MAX_GROUPS],
        ctx: &RankCtx<'_>,
        binning: &[Binning; MAX_GROUPS],
        band_end: &[usize; MAX_GROUPS],
    ) {
        let (ns, nz) = (ctx.slots.len(), ctx.nz);
        for ix in xs {
            for (s, sl) in ctx.slots.iter().enumerate() {
                let (gi, r) = (sl.group, ix * ns + s);
                let (bn, b1) = (binning[gi], band_end[gi]);
                let rr = ctx.row_range[r];
                if rr.0 == f32::INFINITY || bn.bin(rr.0) >= b1 {
                    continue;
                }
                let (o, reg) = (&mut offs[gi * BINS..(gi + 1) * BINS], &mut regs[gi]);
                let (a, b) = span(ctx.row_span[r], nz);
                let row = &ctx.energies[r * nz + a..r * nz + b];
                for (i, &e) in row.iter().enumerate() {
                    if e < f32::INFINITY {
                        let b = bn.bin(e);
                        if b < b1 {
                            let at = &mut o[b];
                            if let Some(slot) = reg.get_mut(*at as usize) {
                                *slot = (e, rank_id(r, a + i));
                            }
                            *at += 1;
                        }
                    }
                }
            }
        }
    }
}

/// Most groups a stage supports.
pub const MAX_GROUPS: usize = 8;

#[derive(Debug, Clone, Copy, Default)]
struct RankCounts {
    scored: usize,
    offered: usize,
    written: usize,
    t_collect_s: f64,
    t_sort_s: f64,
    t_offer_s: f64,
}

#[derive(Debug, Clone, Copy)]
struct RankCtx<'a> {
    isa: Isa,
    energies: &'a [f32],
    row_range: &'a [(f32, f32)],
    row_span: &'a [(u32, u32)],
    slots: &'a [Slot],
    spec: &'a GridSpec,
    plane: RoadPlane,
    cam: Camera,
    nx: usize,
    nz: usize,
    k: usize,
    factor: usize,
}

/// Bits of `iz` in a ranking id (`row << RANK_ID_Z_BITS | iz`; `nz <= MAX_NZ`). The ranking sorts by
/// `(energy, id)`, and this id orders candidates as the public one (`row * nz + iz`) does, so the
/// proposals are the same; it is decoded with a shift instead of a division.
const RANK_ID_Z_BITS: u32 = 11;
const RANK_ID_Z_MASK: u32 = (1 << RANK_ID_Z_BITS) - 1;
const _: () = assert!(sweep::MAX_NZ <= 1 << RANK_ID_Z_BITS);

/// The ranking id of position `iz` of row `r` (see [`RANK_ID_Z_BITS`]; rows < 2^21, checked by
/// [`ProposalStage::new`]).
#[inline(always)]
fn rank_id(r: usize, iz: usize) -> u32 {
    ((r as u32) << RANK_ID_Z_BITS) | iz as u32
}

/// A row's span as a valid range of `0..nz` (empty if the stored span is not one).
#[inline]
fn span((a, b): (u32, u32), nz: usize) -> (usize, usize) {
    let b = (b as usize).min(nz);
    ((a as usize).min(b), b)
}

/// sigma_road in layers, at least one (the far planes must differ from the road plane).
pub fn sigma_layers(sigma_road_m: f32, voxel_m: f32) -> usize {
    ((sigma_road_m / voxel_m).round() as usize).max(1)
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn decode(
    spec: &GridSpec,
    plane: RoadPlane,
    t: &Template,
    ti: usize,
    orient: usize,
    sh: &BoxShape,
    ix: usize,
    iz: usize,
) -> CandidateBox {
    let s = spec.voxel_m;
    let x = spec.x_min + (ix as f32 + sh.lx as f32 * 0.5) * s;
    let z = spec.z_min + (iz as f32 + sh.lz as f32 * 0.5) * s;
    let y = plane.y_at(x, z) - sh.bottom_m;
    CandidateBox {
        class: t.class,
        template: ti as u32,
        location: [x, y, z],
        size: t.size,
        yaw: ORIENTATIONS[orient],
    }
}

/// The clipped 2D box of an axis-aligned (yaw 0 / 90 deg) candidate, `None` if it crosses the camera
/// plane or misses the image. The extremes of the projection are at the box's corners; for a rectified
/// `P2` (`p1 = p8 = p9 = 0`) `u` depends on `(x, z)` only and `v` on `(y, z)` only, so 4 + 4 corner
/// projections with one division per face depth suffice. Other cameras take all 8 corners.
#[inline(always)]
pub fn project_box(c: &CandidateBox, cam: &Camera) -> Option<[f32; 4]> {
    let [h, w, l] = c.size;
    let (dx, dz) = if c.yaw == 0.0 { (l, w) } else { (w, l) };
    let [x, y, z] = c.location;
    let p = &cam.p2;
    let (xa, xb) = (x - 0.5 * dx, x + 0.5 * dx);
    let (za, zb) = (z - 0.5 * dz, z + 0.5 * dz);
    let (ya, yb) = (y - h, y);
    let b = if p[1] == 0.0 && p[8] == 0.0 && p[9] == 0.0 {
        let (wa, wb) = (p[10] * za + p[11], p[10] * zb + p[11]);
        if wa < 0.5 || wb < 0.5 {
            return None;
        }
        let (ia, ib) = (1.0 / wa, 1.0 / wb);
        let u = |x: f32, z: f32, iw: f32| (p[0] * x + p[2] * z + p[3]) * iw;
        let v = |y: f32, z: f32, iw: f32| (p[5] * y + p[6] * z + p[7]) * iw;
        let us = [u(xa, za, ia), u(xb, za, ia), u(xa, zb, ib), u(xb, zb, ib)];
        let vs = [v(ya, za, ia), v(yb, za, ia), v(ya, zb, ib), v(yb, zb, ib)];
        let fold = |a: [f32; 4]| {
            (
                a[0].min(a[1]).min(a[2].min(a[3])),
                a[0].max(a[1]).max(a[2].max(a[3])),
            )
        };
        let ((u0, u1), (v0, v1)) = (fold(us), fold(vs));
        [u0, v0, u1, v1]
    } else {
        let mut b = [
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        ];
        for cx in [xa, xb] {
            for cy in [ya, yb] {
                for cz in [za, zb] {
                    let (u, v, ww) = cam.project(cx, cy, cz);
                    if ww < 0.5 {
                        return None;
                    }
                    b = [b[0].min(u), b[1].min(v), b[2].max(u), b[3].max(v)];
                }
            }
        }
        b
    };
    let (wm, hm) = (cam.width as f32 - 1.0, cam.height as f32 - 1.0);
    let b = [
        b[0].clamp(0.0, wm),
        b[1].clamp(0.0, hm),
        b[2].clamp(0.0, wm),
        b[3].clamp(0.0, hm),
    ];
    (b[2] > b[0] && b[3] > b[1]).then_some(b)
}

/// Blocks of `x` of the histogram and the first band's collection.
pub const RANK_CHUNKS: usize = 16;

/// Monotone binning of one group's energies over its range.
#[derive(Debug, Clone, Copy)]
struct Binning {
    lo: f32,
    scale: f32,
    /// Whether the group has any candidate.
    any: bool,
}

impl Binning {
    const EMPTY: Self = Self {
        lo: f32::INFINITY,
        scale: 0.0,
        any: false,
    };

    fn new(lo: f32, hi: f32) -> Self {
        if lo == f32::INFINITY {
            return Self::EMPTY;
        }
        let scale = if hi > lo {
            (BINS as f32 - 0.5) / (hi - lo)
        } else {
            0.0
        };
        Self {
            lo,
            scale,
            any: true,
        }
    }

    #[inline(always)]
    fn bin(&self, e: f32) -> usize {
        (((e - self.lo) * self.scale) as usize).min(BINS - 1)
    }
}

/// The first bands of all groups, counting-sorted by block (see the module docs).
struct FirstBands<'a> {
    block_hist: &'a [u32],
    block_offs: &'a [u32],
    region_start: &'a [[usize; MAX_GROUPS]; RANK_CHUNKS],
    band_end: &'a [usize; MAX_GROUPS],
    binning: &'a [Binning; MAX_GROUPS],
    groups: usize,
}

/// Sorts one bin's candidates by `(energy, id)` (bins are in energy order, so a run of sorted bins is in
/// that order too); returns the seconds it took.
fn sort_bin(bin_c: &mut [(f32, u32)]) -> f64 {
    let ts = std::time::Instant::now();
    bin_c.sort_unstable_by_key(|&(e, id)| sort_key(e, id));
    ts.elapsed().as_secs_f64()
}

/// `(energy, id)` as one integer in the order of `energy.total_cmp` then `id`: IEEE total order of the
/// bits (negative values flipped, positive ones above them), the id below. One integer compare per
/// comparison instead of a float compare and a tie test.
#[inline(always)]
pub(crate) fn sort_key(e: f32, id: u32) -> u64 {
    let b = e.to_bits();
    let ord = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
    (u64::from(ord) << 32) | u64::from(id)
}

/// Decodes and projects `batch` into `boxes` (same length), in parallel chunks.
fn project_batch(
    batch: &[(f32, u32)],
    boxes: &mut [Option<Projected>],
    templates: &[Template],
    bins: &NmsBins,
    c: &RankCtx<'_>,
) {
    boxes
        .par_chunks_mut(PROJECT_CHUNK)
        .zip(batch.par_chunks(PROJECT_CHUNK))
        .for_each(|(bx, cs)| project_chunk(c.isa, cs, bx, templates, bins, c));
}

multiversion! {
    /// Decodes and projects one chunk of a batch.
    fn project_chunk(
        cs: &[(f32, u32)],
        bx: &mut [Option<Projected>],
        templates: &[Template],
        bins: &NmsBins,
        c: &RankCtx<'_>,
    ) {
        let ns = c.slots.len() as u32;
        for (b, &(_, id)) in bx.iter_mut().zip(cs) {
            let (r, iz) = (id >> RANK_ID_Z_BITS, (id & RANK_ID_Z_MASK) as usize);
            let ix = (r / ns) as usize;
            *b = None;
            let Some(sl) = c.slots.get((r % ns) as usize) else {
                continue;
            };
            let (Some(sh), Some(t)) = (sl.shape, templates.get(sl.template)) else {
                continue;
            };
            let cb = decode(c.spec, c.plane, t, sl.template, sl.orient, &sh, ix, iz);
            let Some(b2) = project_box(&cb, &c.cam) else {
                continue;
            };
            *b = Some((cb, b2, bins.query(&b2)));
        }
    }
}

/// Offers sorted candidates to NMS in order: each batch decoded and projected in parallel first, then
/// offered one by one. Returns whether `limit` proposals are written.
fn offer_sorted(
    g: &mut GroupState,
    cands: &[(f32, u32)],
    c: &RankCtx<'_>,
    out: &mut [Proposal],
    limit: usize,
    counts: &mut RankCounts,
) -> bool {
    for batch in cands.chunks(PROJECT_BATCH) {
        let boxes = &mut g.boxes[..batch.len()];
        let (bins, lists) = g.nms.split();
        project_batch(batch, boxes, &g.templates, bins, c);
        let t_offer = std::time::Instant::now();
        let full = offer_batch(lists, bins, batch, boxes, out, limit, counts);
        counts.t_offer_s += t_offer.elapsed().as_secs_f64();
        if full {
            return true;
        }
    }
    false
}

/// The sequential half of NMS: one projected batch (`boxes[i]` of `batch[i]`) offered in order;
/// true when `limit` proposals are written.
fn offer_batch(
    lists: &mut NmsLists,
    bins: &NmsBins,
    batch: &[(f32, u32)],
    boxes: &[Option<Projected>],
    out: &mut [Proposal],
    limit: usize,
    counts: &mut RankCounts,
) -> bool {
    for (&(e, _), b) in batch.iter().zip(boxes) {
        let Some((cb, b2, q)) = *b else { continue };
        counts.offered += 1;
        if lists.offer_query(bins, b2, q) {
            out[counts.written] = Proposal {
                class: cb.class,
                template: cb.template,
                location: cb.location,
                size: cb.size,
                yaw: cb.yaw,
                energy: e,
                bbox2d: b2,
            };
            counts.written += 1;
            if counts.written >= limit {
                return true;
            }
        }
    }
    false
}

/// The first band of one group as a stream of sorted batches: bins gathered from the blocks'
/// regions of `cand` in order, each sorted, into `pending`; a batch is the first `PROJECT_BATCH`
/// pending candidates (the band is sorted across bins since bins are energy ranges).
struct FirstBandFeed<'a> {
    pending: &'a mut Vec<(f32, u32)>,
    /// Pending candidates already handed out as a batch.
    head: usize,
    /// Next bin to gather.
    next: usize,
    b1: usize,
    gi: usize,
    hist: &'a [u32],
    cand: &'a [(f32, u32)],
    first: &'a FirstBands<'a>,
}

impl FirstBandFeed<'_> {
    /// Fills `batch` (empty at the band's end) with the next candidates and `boxes` with their
    /// projections; returns the seconds spent sorting.
    fn next_batch(
        &mut self,
        batch: &mut Vec<(f32, u32)>,
        boxes: &mut [Option<Projected>],
        templates: &[Template],
        bins: &NmsBins,
        c: &RankCtx<'_>,
    ) -> f64 {
        let mut t_sort = 0.0;
        self.pending.drain(..self.head);
        self.head = 0;
        let gb = self.first.groups * BINS;
        while self.next < self.b1 && self.pending.len() < PROJECT_BATCH {
            let b = self.next;
            self.next += 1;
            if self.hist[b] == 0 {
                continue;
            }
            let s = self.pending.len();
            for (blk, starts) in self.first.region_start.iter().enumerate() {
                let k = blk * gb + self.gi * BINS + b;
                let (n, end) = (
                    self.first.block_hist[k] as usize,
                    self.first.block_offs[k] as usize,
                );
                let at = starts[self.gi] + end - n;
                if let Some(seg) = self.cand.get(at..at + n) {
                    self.pending.extend_from_slice(seg);
                }
            }
            t_sort += sort_bin(&mut self.pending[s..]);
        }
        let n = self.pending.len().min(PROJECT_BATCH).min(boxes.len());
        batch.clear();
        batch.extend_from_slice(&self.pending[..n]);
        self.head = n;
        project_batch(batch, &mut boxes[..n], templates, bins, c);
        t_sort
    }
}

/// Band collection (after the first) + greedy NMS for one group.
fn rank_and_suppress(
    g: &mut GroupState,
    gi: usize,
    c: &RankCtx<'_>,
    first: &FirstBands<'_>,
    out: &mut [Proposal],
) -> RankCounts {
    let mut counts = RankCounts::default();
    g.nms.clear();
    let ns = c.slots.len();
    let nz = c.nz;
    let bn = first.binning[gi];
    if !bn.any {
        return counts;
    }
    counts.scored = g.hist.iter().map(|&v| v as usize).sum();
    let limit = c.k.min(out.len());
    // The first band: bins gathered from the blocks' regions (and sorted) when NMS gets near them;
    // while one batch is offered (sequential), the next is gathered, sorted and projected on the
    // other core, so that only the offers stay on the group's critical path.
    let b1 = first.band_end[gi];
    let mut pending = std::mem::take(&mut g.bin_buf);
    pending.clear();
    let (mut batch_a, mut batch_b) = (std::mem::take(&mut g.batch), std::mem::take(&mut g.batch2));
    let (mut boxes_a, mut boxes_b) = (std::mem::take(&mut g.boxes), std::mem::take(&mut g.boxes2));
    let mut done = false;
    {
        let mut feed = FirstBandFeed {
            pending: &mut pending,
            head: 0,
            next: 0,
            b1,
            gi,
            hist: &g.hist,
            cand: &g.cand,
            first,
        };
        let templates = &g.templates;
        let (bins, lists) = g.nms.split();
        counts.t_sort_s += feed.next_batch(&mut batch_a, &mut boxes_a, templates, bins, c);
        while !batch_a.is_empty() {
            let n = batch_a.len();
            let ((full, t_offer), t_sort) = rayon::join(
                || {
                    let t = std::time::Instant::now();
                    let full = offer_batch(
                        lists,
                        bins,
                        &batch_a,
                        &boxes_a[..n],
                        out,
                        limit,
                        &mut counts,
                    );
                    (full, t.elapsed().as_secs_f64())
                },
                || feed.next_batch(&mut batch_b, &mut boxes_b, templates, bins, c),
            );
            counts.t_offer_s += t_offer;
            counts.t_sort_s += t_sort;
            if full {
                done = true;
                break;
            }
            std::mem::swap(&mut batch_a, &mut batch_b);
            std::mem::swap(&mut boxes_a, &mut boxes_b);
        }
    }
    g.bin_buf = pending;
    (g.batch, g.batch2) = (batch_a, batch_b);
    (g.boxes, g.boxes2) = (boxes_a, boxes_b);
    // Later bands (rare): collected over the group's rows here.
    let (s0, s1, nx) = (g.s0, g.s1, c.nx);
    let group_rows = move || (0..nx).flat_map(move |ix| (s0..s1).map(move |s| ix * ns + s));
    let mut b0 = b1;
    let mut target = (c.factor * c.k).max(1).saturating_mul(2);
    while !done && counts.written < limit && b0 < BINS {
        let tc = std::time::Instant::now();
        // The band [b0, b1): the lowest bins holding at least `target` candidates.
        let mut b1 = b0;
        let mut n = 0usize;
        while b1 < BINS && n < target {
            g.offs[b1] = n as u32;
            n += g.hist[b1] as usize;
            b1 += 1;
        }
        if n == 0 {
            break;
        }
        // Counting sort of the band by bin (rows whose energy range misses the band are skipped).
        g.cand.clear();
        g.cand.resize(n, (0.0, 0));
        for r in group_rows() {
            let rr = c.row_range[r];
            if rr.0 == f32::INFINITY || bn.bin(rr.0) >= b1 || bn.bin(rr.1) < b0 {
                continue;
            }
            let (a, z1) = span(c.row_span[r], nz);
            for (i, &e) in c.energies[r * nz + a..r * nz + z1].iter().enumerate() {
                if e < f32::INFINITY {
                    let b = bn.bin(e);
                    if b >= b0 && b < b1 {
                        let o = &mut g.offs[b];
                        g.cand[*o as usize] = (e, rank_id(r, a + i));
                        *o += 1;
                    }
                }
            }
        }
        counts.t_collect_s += tc.elapsed().as_secs_f64();
        // Bins in order, each sorted only when NMS gets near it, offered a batch of bins at a time.
        let mut cand = std::mem::take(&mut g.cand);
        let (mut start, mut offered_to) = (0usize, 0usize);
        for b in b0..b1 {
            let end = (start + g.hist[b] as usize).min(cand.len());
            counts.t_sort_s += sort_bin(&mut cand[start..end]);
            start = end;
            if start - offered_to >= PROJECT_BATCH {
                if offer_sorted(g, &cand[offered_to..start], c, out, limit, &mut counts) {
                    done = true;
                    break;
                }
                offered_to = start;
            }
        }
        if !done && start > offered_to {
            done = offer_sorted(g, &cand[offered_to..start], c, out, limit, &mut counts);
        }
        g.cand = cand;
        b0 = b1;
        target = target.saturating_mul(2);
    }
    counts
}
