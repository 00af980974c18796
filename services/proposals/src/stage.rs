//! The proposal stage: grids + accumulators, exhaustive scoring of every candidate, ranking and greedy 2D
//! NMS (paper Sec. 3.2 "Inference"). `new` allocates every buffer; `process` allocates nothing in the
//! normal case and never panics on its inputs.
//!
//! Ranking without sorting everything: the sweep records each row's energy range; per group, one pass
//! builds a histogram of the energies over that range, and the candidates of the lowest bins (a band
//! holding about `select_factor * k` of them) are collected, sorted and fed to NMS. Only if NMS runs out
//! of candidates before keeping `k` boxes is the next band collected.

use prop3d_frames::Proposal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::grid::{BuildStats, Camera, GridSpec, RoadPlane, VoxelGrids};
use crate::model::{ProposalModel, Template, Variant, Weights};
use crate::nms::Nms;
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
}

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            grid: GridSpec::default(),
            k: 2000,
            nms_delta: 0.75,
            variant: Variant::ClassDependent,
            select_factor: 12,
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
}

/// A candidate slot: template at an orientation on a plane.
#[derive(Debug, Clone, Copy)]
struct Slot {
    template: usize,
    orient: usize,
    shape: Option<BoxShape>,
}

#[derive(Debug)]
struct GroupState {
    templates: Vec<Template>,
    weights: Weights,
    prior: usize,
    slots: Vec<Slot>,
    /// First energy row of the group in the stage's energy buffer.
    row0: usize,
    hist: Vec<u32>,
    cand: Vec<(f32, u32)>,
    nms: Nms,
}

/// The proposal stage.
#[derive(Debug)]
pub struct ProposalStage {
    cfg: StageConfig,
    grids: VoxelGrids,
    groups: Vec<GroupState>,
    sigma_road_m: f32,
    energies: Vec<f32>,
    row_range: Vec<(f32, f32)>,
    grow: usize,
}

/// One decoded candidate of a group.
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
        if model.groups.is_empty() {
            return Err(Error::BadConfig {
                field: "model",
                reason: "no template groups",
            });
        }
        let priors: Vec<_> = model.groups.iter().map(|g| g.prior).collect();
        let grids = VoxelGrids::new(cfg.grid.clone(), &priors, max_width, max_height)?;
        let d = grids.dims();
        if d.nz > sweep::MAX_NZ {
            return Err(Error::BadConfig {
                field: "grid.z_max",
                reason: "at most 2048 voxels along z",
            });
        }
        let sigma_layers = sigma_layers(model.sigma_road_m, cfg.grid.voxel_m);
        let mut groups = Vec::with_capacity(model.groups.len());
        let mut rows = 0;
        for (gi, g) in model.groups.iter().enumerate() {
            let mut slots = Vec::new();
            for (ti, t) in g.templates.iter().enumerate() {
                for orient in 0..ORIENTATIONS.len() {
                    for plane in 0..PLANES {
                        let shape = sweep::box_shape(&grids, t, orient, plane, sigma_layers);
                        slots.push(Slot {
                            template: ti,
                            orient,
                            shape,
                        });
                    }
                }
            }
            let row0 = rows;
            rows += slots.len() * d.nx;
            groups.push(GroupState {
                templates: g.templates.clone(),
                weights: g.weights,
                prior: gi,
                slots,
                row0,
                hist: vec![0; BINS],
                cand: Vec::with_capacity(cfg.k * cfg.select_factor * 2),
                nms: Nms::new(cfg.nms_delta, cfg.k, max_width, max_height),
            });
        }
        let grow = sweep::grow_voxels(cfg.grid.voxel_m);
        Ok(Self {
            energies: vec![f32::INFINITY; rows * d.nz],
            row_range: vec![(f32::INFINITY, f32::NEG_INFINITY); rows],
            grids,
            groups,
            sigma_road_m: model.sigma_road_m,
            grow,
            cfg,
        })
    }

    pub fn config(&self) -> &StageConfig {
        &self.cfg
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

    /// Replaces the weights of group `g` (learning).
    pub fn set_weights(&mut self, g: usize, w: Weights) {
        if let Some(gs) = self.groups.get_mut(g) {
            gs.weights = w;
        }
    }

    /// Energies of the last frame of group `g`, indexed by candidate id (`+inf` = not sampled).
    pub fn energies(&self, g: usize) -> &[f32] {
        let gs = &self.groups[g];
        let nx = self.grids.dims().nx;
        let nz = self.grids.dims().nz;
        &self.energies[gs.row0 * nz..(gs.row0 + gs.slots.len() * nx) * nz]
    }

    /// Shape and position `(shape, ix, iz)` of candidate `id` of group `g`.
    pub fn candidate_shape(&self, g: usize, id: usize) -> Option<(BoxShape, usize, usize, usize)> {
        let d = self.grids.dims();
        let gs = self.groups.get(g)?;
        let slot = id / (d.nx * d.nz);
        let rem = id % (d.nx * d.nz);
        let sl = gs.slots.get(slot)?;
        Some((sl.shape?, sl.template, rem / d.nz, rem % d.nz))
    }

    /// The potentials of candidate `id` of group `g` (scalar reference path).
    pub fn candidate_features(&self, g: usize, id: usize) -> Option<[f32; 4]> {
        let (sh, _, ix, iz) = self.candidate_shape(g, id)?;
        sweep::features(&self.grids, self.groups[g].prior, &sh, ix, iz, self.grow)
    }

    /// The potentials of an arbitrary voxel box (training targets), `None` if empty or out of the grid.
    pub fn shape_features(&self, g: usize, sh: &BoxShape, ix: usize, iz: usize) -> Option<[f32; 4]> {
        let d = self.grids.dims();
        if ix + sh.lx > d.nx || iz + sh.lz > d.nz || sh.l0 + sh.lh > d.nl {
            return None;
        }
        sweep::features(&self.grids, self.groups.get(g)?.prior, sh, ix, iz, self.grow)
    }

    /// The KITTI box of candidate `id` of group `g` (needs a processed frame).
    pub fn candidate_box(&self, g: usize, id: usize) -> Option<CandidateBox> {
        let (sh, t, ix, iz) = self.candidate_shape(g, id)?;
        let gs = &self.groups[g];
        let orient = gs.slots[id / (self.grids.dims().nx * self.grids.dims().nz)].orient;
        let (plane, _) = self.grids.frame_geometry()?;
        Some(decode(
            self.grids.spec(),
            plane,
            &gs.templates[t],
            t,
            orient,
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
        let build = self.grids.build(points, plane, camera)?;
        let t1 = std::time::Instant::now();
        let d = self.grids.dims();
        let grids = &self.grids;
        let groups = &self.groups;
        let grow = self.grow;
        // Row -> (group, slot, ix): groups are contiguous and in order.
        self.energies
            .par_chunks_mut(d.nz)
            .zip(self.row_range.par_iter_mut())
            .enumerate()
            .for_each(|(r, (out, range))| {
                let gi = groups
                    .iter()
                    .rposition(|g| g.row0 <= r)
                    .unwrap_or_default();
                let g = &groups[gi];
                let local = r - g.row0;
                let (slot, ix) = (local / d.nx, local % d.nx);
                let Some(shape) = g.slots.get(slot).and_then(|s| s.shape) else {
                    out.iter_mut().for_each(|e| *e = f32::INFINITY);
                    *range = (f32::INFINITY, f32::NEG_INFINITY);
                    return;
                };
                let first_iz = if shape.plane == 0 {
                    0
                } else {
                    sweep::far_start(grids, &shape, ix)
                };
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
        let mut stats = self.score(points, plane, camera)?;
        let t2 = std::time::Instant::now();
        let Some((plane, camera)) = self.grids.frame_geometry() else {
            return Err(Error::BadInput {
                field: "frame",
                reason: "grids not built",
            });
        };
        let d = self.grids.dims();
        let k = self.cfg.k;
        let factor = self.cfg.select_factor;
        let energies = &self.energies;
        let row_range = &self.row_range;
        let spec = self.grids.spec();
        let n_groups = self.groups.len();
        let per_group = out.len() / n_groups.max(1);
        let results: Vec<(usize, usize, usize)> = Vec::new();
        let _ = results;
        let mut counts = [(0usize, 0usize, 0usize); 8];
        let chunk = per_group.min(k);
        if chunk == 0 {
            return Ok((0, stats));
        }
        // Groups in parallel; each writes its own chunk of `out`.
        let mut outs: [&mut [Proposal]; 8] = Default::default();
        let mut rest = &mut out[..];
        for o in outs.iter_mut().take(n_groups.min(8)) {
            let (a, b) = rest.split_at_mut(chunk.min(rest.len()));
            *o = a;
            rest = b;
        }
        self.groups
            .par_iter_mut()
            .zip(outs.par_iter_mut())
            .zip(counts.par_iter_mut())
            .for_each(|((g, o), c)| {
                let rows = g.slots.len() * d.nx;
                let e = &energies[g.row0 * d.nz..(g.row0 + rows) * d.nz];
                let rr = &row_range[g.row0..g.row0 + rows];
                *c = rank_and_suppress(g, e, rr, spec, plane, camera, d.nx * d.nz, k, factor, o);
            });
        let mut written = 0;
        for (gi, c) in counts.iter().enumerate().take(n_groups.min(8)) {
            stats.scored += c.0;
            stats.offered += c.1;
            stats.written += c.2;
            // Compact: group gi's proposals start at gi * chunk.
            if gi * chunk != written {
                out.copy_within(gi * chunk..gi * chunk + c.2, written);
            }
            written += c.2;
        }
        stats.t_nms_s = t2.elapsed().as_secs_f64();
        Ok((written, stats))
    }
}

/// sigma_road in layers, at least one (the far planes must differ from the road plane).
pub fn sigma_layers(sigma_road_m: f32, voxel_m: f32) -> usize {
    ((sigma_road_m / voxel_m).round() as usize).max(1)
}

#[allow(clippy::too_many_arguments)]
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
/// plane or misses the image.
pub fn project_box(c: &CandidateBox, cam: &Camera) -> Option<[f32; 4]> {
    let [h, w, l] = c.size;
    let (dx, dz) = if c.yaw == 0.0 { (l, w) } else { (w, l) };
    let [x, y, z] = c.location;
    let mut b = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    for cx in [x - 0.5 * dx, x + 0.5 * dx] {
        for cy in [y, y - h] {
            for cz in [z - 0.5 * dz, z + 0.5 * dz] {
                let (u, v, ww) = cam.project(cx, cy, cz);
                if ww < 0.5 {
                    return None;
                }
                b = [b[0].min(u), b[1].min(v), b[2].max(u), b[3].max(v)];
            }
        }
    }
    let (wm, hm) = (cam.width as f32 - 1.0, cam.height as f32 - 1.0);
    let b = [
        b[0].clamp(0.0, wm),
        b[1].clamp(0.0, hm),
        b[2].clamp(0.0, wm),
        b[3].clamp(0.0, hm),
    ];
    (b[2] > b[0] && b[3] > b[1]).then_some(b)
}

/// Histogram ranking + band collection + greedy NMS for one group. Returns (scored, offered, written).
#[allow(clippy::too_many_arguments)]
fn rank_and_suppress(
    g: &mut GroupState,
    energies: &[f32],
    row_range: &[(f32, f32)],
    spec: &GridSpec,
    plane: RoadPlane,
    cam: Camera,
    slot_len: usize,
    k: usize,
    factor: usize,
    out: &mut [Proposal],
) -> (usize, usize, usize) {
    g.nms.clear();
    let (lo, hi) = row_range
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |a, r| {
            (a.0.min(r.0), a.1.max(r.1))
        });
    if lo == f32::INFINITY {
        return (0, 0, 0);
    }
    let scale = if hi > lo {
        (BINS as f32 - 0.5) / (hi - lo)
    } else {
        0.0
    };
    let bin = |e: f32| (((e - lo) * scale) as usize).min(BINS - 1);
    g.hist.iter_mut().for_each(|h| *h = 0);
    let mut scored = 0usize;
    for &e in energies {
        if e < f32::INFINITY {
            g.hist[bin(e)] += 1;
            scored += 1;
        }
    }
    let nz = energies.len() / row_range.len().max(1);
    let _ = nz;
    let limit = k.min(out.len());
    let mut offered = 0usize;
    let mut written = 0usize;
    let mut b0 = 0usize;
    let target = (factor * k).max(1);
    while written < limit && b0 < BINS {
        let mut b1 = b0;
        let mut n = 0usize;
        while b1 < BINS && (n < target || n == 0) {
            n += g.hist[b1] as usize;
            b1 += 1;
        }
        if n == 0 {
            break;
        }
        g.cand.clear();
        // Rows whose range misses the band are skipped whole.
        let row_len = energies.len() / row_range.len();
        let band_lo = lo + b0 as f32 / scale.max(f32::MIN_POSITIVE);
        let _ = band_lo;
        for (r, (row, rr)) in energies.chunks(row_len).zip(row_range).enumerate() {
            if rr.0 == f32::INFINITY || bin(rr.0) >= b1 || bin(rr.1) < b0 {
                continue;
            }
            for (i, &e) in row.iter().enumerate() {
                if e < f32::INFINITY {
                    let b = bin(e);
                    if b >= b0 && b < b1 {
                        g.cand.push((e, (r * row_len + i) as u32));
                    }
                }
            }
        }
        g.cand
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for &(e, id) in &g.cand {
            let id = id as usize;
            let slot = id / slot_len;
            let rem = id % slot_len;
            let row_len_z = row_len;
            let (ix, iz) = (rem / row_len_z, rem % row_len_z);
            let sl = g.slots[slot];
            let Some(sh) = sl.shape else { continue };
            let c = decode(spec, plane, &g.templates[sl.template], sl.template, sl.orient, &sh, ix, iz);
            let Some(b2) = project_box(&c, &cam) else {
                continue;
            };
            offered += 1;
            if g.nms.offer(b2) {
                out[written] = Proposal {
                    class: c.class,
                    template: c.template,
                    location: c.location,
                    size: c.size,
                    yaw: c.yaw,
                    energy: e,
                    bbox2d: b2,
                };
                written += 1;
                if written >= limit {
                    break;
                }
            }
        }
        b0 = b1;
    }
    (scored, offered, written)
}
