//! Candidate boxes and the 3DOP energy (paper Sec. 3.1, 3.2 "Bounding Boxes Sampling and Scoring").
//!
//! A candidate is a template (size `h, w, l`) at one of two orientations (`theta in {0, 90 deg}`), placed
//! with its bottom on the road plane (or, beyond [`FAR_SAMPLING_M`], also on the planes
//! `y_road +- sigma_road`), at every voxel position of the grid. Its energy is
//!
//! `E = w_pcd phi_pcd + w_fs phi_fs + w_ht phi_ht + w_htc phi_htc`
//!
//! - `phi_pcd = sum_{v in box} P(v) / |box|` (fraction of occupied voxels),
//! - `phi_fs  = sum_{v in box} (1 - F(v)) / |box|` (fraction of non-free voxels),
//! - `phi_ht  = sum_{v in box} H_c(v) / |box|`,
//! - `phi_htc = S(y) / (S(y+) - S(y) + eps)`, with `S` the sum of `H_c` over a box and `y+` the box grown
//!   by [`GROW_M`] = 0.6 m on every face. The paper writes `phi_ht(y) / (phi_ht(y+) - phi_ht(y))`; read with
//!   the box-normalised `phi_ht`, that denominator changes sign wherever the shell's mean equals the
//!   box's mean, a pole inside the search space. We read it, as the text motivates ("the point cloud
//!   surrounding the box should have lower values of the height prior relative to the box"), as the
//!   ratio of the prior mass in the box to the prior mass in the surrounding shell `y+ \ y`, with
//!   `eps` = one voxel of full prior ([`HTC_EPS_VOXELS`]) against empty shells.
//!
//! Boxes with no occupied voxel are skipped (`E = +inf`). A sweep computes the energies of one row of
//! candidates (fixed template, orientation, plane and `x`) for all `z` positions from 4 accumulator rows
//! per box sum, in loops the compiler vectorises; [`features`] is the scalar reference.

use crate::grid::{HEIGHT_PRIOR_SCALE, NF_SHIFT, VOL_HEIGHT, VOL_OCC_NF, VoxelGrids};
use crate::model::{Template, Weights};

/// Growth of the height-contrast box on every face (m), Sec. 3.1.
pub const GROW_M: f32 = 0.6;
/// Candidates farther than this from the camera are also sampled on `y_road +- sigma_road` (m), Sec. 3.2.
pub const FAR_SAMPLING_M: f32 = 20.0;
/// `eps` of the height-contrast ratio, in voxels of full height prior.
pub const HTC_EPS_VOXELS: f32 = 1.0;
/// The two orientations (KITTI `rotation_y`, rad): 0 and 90 degrees.
pub const ORIENTATIONS: [f32; 2] = [0.0, std::f32::consts::FRAC_PI_2];
/// Planes sampled: the road, then (far only) road - sigma and road + sigma in height.
pub const PLANES: usize = 3;
/// Largest `nz` a sweep supports (stack scratch).
pub const MAX_NZ: usize = 2048;

/// A template at one orientation and plane, in voxels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxShape {
    /// Extent along x, z and height (voxels).
    pub lx: usize,
    pub lz: usize,
    pub lh: usize,
    /// First layer of the box.
    pub l0: usize,
    /// Plane index (0 = road, 1 = road - sigma, 2 = road + sigma).
    pub plane: usize,
    /// Height of the box bottom above the road (m, after quantisation to layers).
    pub bottom_m: f32,
}

impl BoxShape {
    /// Voxel count `|box|`.
    pub fn voxels(&self) -> usize {
        self.lx * self.lz * self.lh
    }
}

/// The voxel shape of `template` at orientation `orient` on plane `plane`, or `None` if it does not fit
/// the grid's layers. `sigma_layers` is sigma_road in layers (>= 1).
pub fn box_shape(
    grids: &VoxelGrids,
    template: &Template,
    orient: usize,
    plane: usize,
    sigma_layers: usize,
) -> Option<BoxShape> {
    let spec = grids.spec();
    let s = spec.voxel_m;
    let vox = |m: f32| ((m / s).round() as usize).max(1);
    let [h, w, l] = template.size;
    // KITTI: rotation_y = 0 puts the length along camera x.
    let (lx, lz) = if orient == 0 {
        (vox(l), vox(w))
    } else {
        (vox(w), vox(l))
    };
    let lh = vox(h);
    let off: isize = match plane {
        0 => 0,
        1 => -(sigma_layers as isize),
        _ => sigma_layers as isize,
    };
    let l0 = spec.below_road_layers as isize + off;
    let d = grids.dims();
    if l0 < 0 || l0 as usize + lh > d.nl || lx > d.nx || lz > d.nz {
        return None;
    }
    Some(BoxShape {
        lx,
        lz,
        lh,
        l0: l0 as usize,
        plane,
        bottom_m: off as f32 * s,
    })
}

/// Grown-box half-open ranges of a candidate (clamped to the grid), `grow` voxels on every face.
#[inline]
fn grown(grids: &VoxelGrids, sh: &BoxShape, ix: usize, iz: usize, grow: usize) -> [usize; 6] {
    let d = grids.dims();
    [
        ix.saturating_sub(grow),
        (ix + sh.lx + grow).min(d.nx),
        sh.l0.saturating_sub(grow),
        (sh.l0 + sh.lh + grow).min(d.nl),
        iz.saturating_sub(grow),
        (iz + sh.lz + grow).min(d.nz),
    ]
}

/// Raw box sums of one candidate: `(P, 1-F, H, H over the grown box)`.
pub fn box_sums(
    grids: &VoxelGrids,
    prior: usize,
    sh: &BoxShape,
    ix: usize,
    iz: usize,
    grow: usize,
) -> [u32; 4] {
    let (x1, l1, z1) = (ix + sh.lx, sh.l0 + sh.lh, iz + sh.lz);
    let vh = VOL_HEIGHT + prior;
    let g = grown(grids, sh, ix, iz, grow);
    let (p, nf) = grids.occ_nf_sums(ix, x1, sh.l0, l1, iz, z1);
    [
        p,
        nf,
        grids.box_sum(vh, ix, x1, sh.l0, l1, iz, z1),
        grids.box_sum(vh, g[0], g[1], g[2], g[3], g[4], g[5]),
    ]
}

/// The four potentials from raw sums and the box volume.
#[inline]
pub fn potentials(sums: [u32; 4], voxels: usize) -> [f32; 4] {
    let inv = 1.0 / voxels as f32;
    let h = sums[2] as f32;
    let shell = sums[3].wrapping_sub(sums[2]) as f32;
    [
        sums[0] as f32 * inv,
        sums[1] as f32 * inv,
        h * inv / HEIGHT_PRIOR_SCALE,
        h / (shell + HTC_EPS_VOXELS * HEIGHT_PRIOR_SCALE),
    ]
}

/// Scalar reference: the potentials of one candidate, `None` for an empty box (no occupied voxel).
pub fn features(
    grids: &VoxelGrids,
    prior: usize,
    sh: &BoxShape,
    ix: usize,
    iz: usize,
    grow: usize,
) -> Option<[f32; 4]> {
    let s = box_sums(grids, prior, sh, ix, iz, grow);
    (s[0] > 0).then(|| potentials(s, sh.voxels()))
}

/// `w . phi`.
#[inline]
pub fn energy(w: &Weights, phi: &[f32; 4]) -> f32 {
    w[0] * phi[0] + w[1] * phi[1] + w[2] * phi[2] + w[3] * phi[3]
}

/// Growth in voxels.
pub fn grow_voxels(voxel_m: f32) -> usize {
    (GROW_M / voxel_m).round() as usize
}

/// One row of candidates to sweep.
#[derive(Debug, Clone, Copy)]
pub struct RowJob<'a> {
    pub grids: &'a VoxelGrids,
    pub prior: usize,
    pub shape: BoxShape,
    pub ix: usize,
    pub grow: usize,
    pub weights: Weights,
    /// Positions `iz < first_iz` are not sampled (far-only planes).
    pub first_iz: usize,
}

/// The energy of one candidate from its raw sums: packed `P | (1-F) << 16`, `H` over the box and `H`
/// over the grown box. `w` holds the weights pre-divided by the box volume (and the prior scale).
/// `+inf` for an empty box. One expression shared by the vector and the edge paths, so both round alike.
#[inline(always)]
fn energy_of_sums(sp: u32, shi: u32, shg: u32, w: [f32; 4], eps: f32) -> f32 {
    let h = shi as f32;
    let shell = shg.wrapping_sub(shi) as f32;
    let (p, nf) = (sp & 0xFFFF, sp >> NF_SHIFT);
    let e = w[0] * p as f32 + w[1] * nf as f32 + w[2] * h + w[3] * h / (shell + eps);
    if p == 0 { f32::INFINITY } else { e }
}

/// `C(z) = r[0][z] - r[1][z] - r[2][z] + r[3][z]`, the box sum over `(x, l)` of the prefix up to `z`.
#[inline(always)]
fn corner(r: &[&[u32]; 4], z: usize) -> u32 {
    r[0][z]
        .wrapping_sub(r[1][z])
        .wrapping_sub(r[2][z])
        .wrapping_add(r[3][z])
}

/// The four accumulator rows of a box's `(x, l)` corners, each cut to `len` values from `start`.
#[inline(always)]
fn cut<'a>(r: &[&'a [u32]; 4], start: usize, len: usize) -> [&'a [u32]; 4] {
    [
        &r[0][start..start + len],
        &r[1][start..start + len],
        &r[2][start..start + len],
        &r[3][start..start + len],
    ]
}

/// Energies of all candidates of a row, `out[iz]` for `iz in 0..nz` (`+inf` where skipped). Returns the
/// minimum and maximum finite energy (`(inf, -inf)` if none).
///
/// Positions whose grown box is not clamped by the grid (all but `grow` at each end) go through one
/// branch-free loop over `z` that reads the 24 accumulator rows and computes the energy directly (it
/// vectorises); the few edge positions take the clamped scalar path. Both give the same bits: the box sums
/// are exact integers either way and the energy is one shared expression.
#[inline(always)]
pub fn sweep_row(job: &RowJob<'_>, out: &mut [f32]) -> (f32, f32) {
    let g = job.grids;
    let d = g.dims();
    let sh = &job.shape;
    let nz = d.nz;
    if job.ix + sh.lx > d.nx || sh.lz > nz || nz > MAX_NZ || out.len() < nz {
        out.iter_mut().for_each(|e| *e = f32::INFINITY);
        return (f32::INFINITY, f32::NEG_INFINITY);
    }
    let lz = sh.lz;
    let n = nz + 1 - lz;
    let (x0, x1, l0, l1) = (job.ix, job.ix + sh.lx, sh.l0, sh.l0 + sh.lh);
    let vh = VOL_HEIGHT + job.prior;
    debug_assert!(vh < g.volumes());
    let rows = |vol: usize, x0: usize, x1: usize, l0: usize, l1: usize| {
        [
            g.row(vol, x1, l1),
            g.row(vol, x0, l1),
            g.row(vol, x1, l0),
            g.row(vol, x0, l0),
        ]
    };
    let gw = job.grow;
    let (gx0, gx1) = (x0.saturating_sub(gw), (x1 + gw).min(d.nx));
    let (gl0, gl1) = (l0.saturating_sub(gw), (l1 + gw).min(d.nl));
    let r_occ = rows(VOL_OCC_NF, x0, x1, l0, l1);
    let r_h = rows(vh, x0, x1, l0, l1);
    let r_hg = rows(vh, gx0, gx1, gl0, gl1);
    let inv = 1.0 / sh.voxels() as f32;
    let w = job.weights;
    let wv = [
        w[0] * inv,
        w[1] * inv,
        w[2] * inv / HEIGHT_PRIOR_SCALE,
        w[3],
    ];
    let eps = HTC_EPS_VOXELS * HEIGHT_PRIOR_SCALE;
    let start = job.first_iz.min(n);
    out[..start].iter_mut().for_each(|e| *e = f32::INFINITY);
    out[n..].iter_mut().for_each(|e| *e = f32::INFINITY);
    // The clamped scalar path (the grown window cut by the grid's ends).
    let edge = |i: usize| {
        let sp = corner(&r_occ, i + lz).wrapping_sub(corner(&r_occ, i));
        let shi = corner(&r_h, i + lz).wrapping_sub(corner(&r_h, i));
        let shg =
            corner(&r_hg, (i + lz + gw).min(nz)).wrapping_sub(corner(&r_hg, i.saturating_sub(gw)));
        energy_of_sums(sp, shi, shg, wv, eps)
    };
    let lo_i = gw.max(start).min(n);
    let hi_i = n.saturating_sub(gw).max(lo_i);
    for (i, o) in out.iter_mut().enumerate().take(lo_i).skip(start) {
        *o = edge(i);
    }
    for (i, o) in out.iter_mut().enumerate().take(n).skip(hi_i) {
        *o = edge(i);
    }
    let len = hi_i - lo_i;
    if len > 0 {
        let (of, on) = (cut(&r_occ, lo_i + lz, len), cut(&r_occ, lo_i, len));
        let (hf, hn) = (cut(&r_h, lo_i + lz, len), cut(&r_h, lo_i, len));
        let (gf, gn) = (cut(&r_hg, lo_i + lz + gw, len), cut(&r_hg, lo_i - gw, len));
        let o = &mut out[lo_i..hi_i];
        for k in 0..len {
            let c = |r: &[&[u32]; 4]| {
                r[0][k]
                    .wrapping_sub(r[1][k])
                    .wrapping_sub(r[2][k])
                    .wrapping_add(r[3][k])
            };
            let sp = c(&of).wrapping_sub(c(&on));
            let shi = c(&hf).wrapping_sub(c(&hn));
            let shg = c(&gf).wrapping_sub(c(&gn));
            o[k] = energy_of_sums(sp, shi, shg, wv, eps);
        }
    }
    min_max_finite(&out[start..n])
}

/// `(first, end)`: the finite values of `v` all lie in `v[first..end]` (`(0, 0)` if there are none), so
/// that the ranking passes read only that span of a row. Found 16 values (one cache line) at a time.
#[inline(always)]
pub fn finite_span(v: &[f32]) -> (usize, usize) {
    const L: usize = 16;
    let any = |c: &[f32]| c.iter().fold(f32::INFINITY, |a, &e| a.min(e)) < f32::INFINITY;
    let Some(c0) = v.chunks(L).position(any) else {
        return (0, 0);
    };
    let first = c0 * L
        + v[c0 * L..]
            .iter()
            .position(|&e| e < f32::INFINITY)
            .unwrap_or(0);
    let c1 = v.len().div_ceil(L) - 1 - v.chunks(L).rev().position(any).unwrap_or(0);
    let end = v[..((c1 + 1) * L).min(v.len())]
        .iter()
        .rposition(|&e| e < f32::INFINITY)
        .map_or(first, |i| i + 1);
    (first, end)
}

/// Minimum and maximum of the finite values (`(inf, -inf)` if none), in 8 independent lanes so that it
/// vectorises (min and max are exact, so the lane order does not matter).
#[inline(always)]
pub fn min_max_finite(v: &[f32]) -> (f32, f32) {
    const L: usize = 8;
    let mut lo = [f32::INFINITY; L];
    let mut hi = [f32::NEG_INFINITY; L];
    let chunks = v.chunks_exact(L);
    let tail = chunks.remainder();
    for c in chunks {
        for j in 0..L {
            let e = c[j];
            lo[j] = if e < lo[j] { e } else { lo[j] };
            let f = if e < f32::INFINITY {
                e
            } else {
                f32::NEG_INFINITY
            };
            hi[j] = if f > hi[j] { f } else { hi[j] };
        }
    }
    for (j, &e) in tail.iter().enumerate() {
        lo[j] = if e < lo[j] { e } else { lo[j] };
        let f = if e < f32::INFINITY {
            e
        } else {
            f32::NEG_INFINITY
        };
        hi[j] = if f > hi[j] { f } else { hi[j] };
    }
    (
        lo.iter().fold(f32::INFINITY, |a, &b| a.min(b)),
        hi.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)),
    )
}

/// The first `iz` whose candidate centre is farther than `FAR_SAMPLING_M` from the camera, for a row at
/// lateral voxel `ix` (the far-only planes start there).
#[inline(always)]
pub fn far_start(grids: &VoxelGrids, sh: &BoxShape, ix: usize) -> usize {
    let spec = grids.spec();
    let s = spec.voxel_m;
    let xc = spec.x_min + (ix as f32 + sh.lx as f32 * 0.5) * s;
    let r2 = FAR_SAMPLING_M * FAR_SAMPLING_M - xc * xc;
    if r2 <= 0.0 {
        return 0;
    }
    // centre z = z_min + (iz + lz/2) s > sqrt(r2)
    let zc = r2.sqrt();
    let iz = ((zc - spec.z_min) / s - sh.lz as f32 * 0.5).floor() + 1.0;
    iz.max(0.0) as usize
}

/// Lateral margin of [`view_start`] (m): more than the offset of camera 2 from the rectified frame's
/// origin (6 cm in KITTI) and the rounding of the frustum test.
pub const VIEW_MARGIN_M: f32 = 0.5;

/// The first `iz` at which a candidate of row `ix` can overlap the camera's horizontal field of view.
/// Before it the box lies entirely beside the view, where no in-image point can fall (the clouds are
/// cropped to the image), so it is empty and is not evaluated. Uses the rectified `P2` (`u = fx x/z +
/// cx`).
#[inline(always)]
pub fn view_start(
    grids: &VoxelGrids,
    sh: &BoxShape,
    ix: usize,
    cam: &crate::grid::Camera,
) -> usize {
    let spec = grids.spec();
    let s = spec.voxel_m;
    let (fx, cx, w) = (cam.p2[0], cam.p2[2], cam.width as f32);
    if !(fx > 0.0 && cx > 0.0 && w > cx) {
        return 0;
    }
    let x_left = spec.x_min + ix as f32 * s;
    let x_right = x_left + sh.lx as f32 * s;
    // The box can be in view once its far face is deep enough: x_left < z (w - cx)/fx on the right,
    // -x_right < z cx / fx on the left.
    let z_need = if x_left > VIEW_MARGIN_M {
        (x_left - VIEW_MARGIN_M) * fx / (w - cx)
    } else if x_right < -VIEW_MARGIN_M {
        (-x_right - VIEW_MARGIN_M) * fx / cx
    } else {
        return 0;
    };
    // far face z = z_min + (iz + lz) s >= z_need
    let iz = ((z_need - spec.z_min) / s).floor() - sh.lz as f32;
    iz.max(0.0) as usize
}
