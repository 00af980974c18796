//! The voxel grids of paper Sec. 3.1-3.2: occupancy `P(v)`, free space `F(v)` and the per-class height
//! prior `H_c(v)`, each with its 3D integral accumulator.
//!
//! # Grid geometry: road-following columns
//! Voxels are 0.2 m cubes of the rectified camera frame (x right, y down, z forward). The grid covers
//! `x_min..x_max` x `z_min..z_max` in columns of `voxel_m x voxel_m`; the cubes of a column are stacked
//! along the camera's y axis (gravity) starting `below_road_layers` voxels below the road plane *at the
//! column centre*. So layer `l` of every column holds heights `[(l - below) s, (l - below + 1) s)` above
//! the road, and "candidates stand on the ground plane" (Sec. 3.2) means the box starts at layer
//! `below` everywhere, whatever the road's pitch and roll. A camera-aligned grid would need the road's
//! layer per column anyway; with this layout every candidate row of a sweep has the same layer range,
//! which is what lets [`crate::sweep`] vectorise over positions. The voxel-to-road distance `d_v` of the
//! height prior is then exactly the layer centre height.
//!
//! # Free space
//! `F(v) = 1` iff the ray from the camera to the centre of `v` is not intercepted by an occupied voxel
//! (Sec. 3.1). Method: a z-buffer. Every occupied voxel is rasterised into a depth image (image_2
//! geometry, downsampled by `depth_downsample`) as the bounding rectangle of its 8 projected corners,
//! with the depth of its nearest corner; a pixel keeps the minimum. A voxel is free iff it is not
//! occupied, its centre projects inside the image, and its centre is nearer than the depth stored at
//! that pixel. This is exact for the ray through each depth-pixel centre; the approximations are the
//! pixel quantisation (2 px = 0.2 m at 70 m for the default `depth_downsample = 2`) and the rectangle
//! around the projected cube (a slight over-coverage at the cube's silhouette corners). Voxels outside
//! the camera's view are *not* free (they are unobserved), and an occupied voxel is not free. Cost: one
//! rectangle per occupied voxel plus one projection and lookup per voxel, fused into the accumulator
//! build.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use prop3d_simd::{Isa, SimdChoice, multiversion};

use crate::Error;
use crate::integral::{add_block_carries, add_plane, build_slab_prefix};
use crate::sweep::MAX_NZ;

/// Fixed-point scale of the height prior in its accumulator (`H = q / HEIGHT_PRIOR_SCALE`).
pub const HEIGHT_PRIOR_SCALE: f32 = 4096.0;

/// Region and resolution of the voxel grids.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridSpec {
    /// Voxel edge (m). Paper Sec. 3.2: 0.2 m.
    pub voxel_m: f32,
    /// Lateral extent (m, rectified camera x).
    pub x_min: f32,
    pub x_max: f32,
    /// Depth extent (m, rectified camera z).
    pub z_min: f32,
    pub z_max: f32,
    /// Layers below the road plane (room for the +-sigma_road planes and the 0.6 m grown box).
    pub below_road_layers: usize,
    /// Total layers per column.
    pub layers: usize,
    /// Downsampling of the free-space depth image relative to image_2.
    pub depth_downsample: u32,
    /// A scanning LIDAR's vertical beam spacing (degrees): each point fills the voxel layers within
    /// `range * tan(beam_fill_deg / 2)` above and below it, the gap to the neighbouring beams, so that a
    /// far object's rings fill its box as a near one's do. 0 (the default): a point fills its own voxel.
    pub beam_fill_deg: f32,
}

impl Default for GridSpec {
    fn default() -> Self {
        // x: +-40 m holds all but 3 of the 34 856 labelled Car/Ped/Cyc boxes of the KITTI training set
        // (their |x| exceeds 40 m only beyond z = 46 m); z: 0..70.4 m (352 voxels).
        // Layers: -0.8 m .. +2.8 m around the road: room for the tallest template (2.07 m), the
        // +-sigma_road planes (one layer) and the 0.6 m growth of the contrast box.
        Self {
            voxel_m: 0.2,
            x_min: -40.0,
            x_max: 40.0,
            z_min: 0.0,
            z_max: 70.4,
            below_road_layers: 4,
            layers: 18,
            depth_downsample: 2,
            beam_fill_deg: 0.0,
        }
    }
}

/// Voxel counts of a grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub nx: usize,
    pub nl: usize,
    pub nz: usize,
}

impl Dims {
    /// Number of voxels.
    pub fn voxels(&self) -> usize {
        self.nx * self.nl * self.nz
    }
}

impl GridSpec {
    /// Voxel counts, validating the spec.
    pub fn dims(&self) -> Result<Dims, Error> {
        let bad = |field: &'static str, reason: &'static str| Error::BadConfig { field, reason };
        if !(self.voxel_m.is_finite() && self.voxel_m >= 0.01) {
            return Err(bad("grid.voxel_m", "must be >= 0.01 m"));
        }
        if !(self.x_max > self.x_min && self.x_min.is_finite() && self.x_max.is_finite()) {
            return Err(bad("grid.x_min/x_max", "need x_min < x_max"));
        }
        if !(self.z_max > self.z_min && self.z_min >= 0.0 && self.z_max.is_finite()) {
            return Err(bad("grid.z_min/z_max", "need 0 <= z_min < z_max"));
        }
        if self.below_road_layers >= self.layers {
            return Err(bad("grid.below_road_layers", "must be below grid.layers"));
        }
        if self.depth_downsample == 0 || self.depth_downsample > 16 {
            return Err(bad("grid.depth_downsample", "must be 1..=16"));
        }
        let nx = ((self.x_max - self.x_min) / self.voxel_m).round() as usize;
        let nz = ((self.z_max - self.z_min) / self.voxel_m).round() as usize;
        let d = Dims {
            nx,
            nl: self.layers,
            nz,
        };
        if nx == 0 || nz == 0 || d.voxels() > 64 << 20 {
            return Err(bad("grid", "between 1 and 64 Mi voxels"));
        }
        if nz > MAX_NZ {
            return Err(bad("grid.z_max", "at most 2048 voxels along z"));
        }
        Ok(d)
    }

    /// Height above the road of the centre of layer `l` (m).
    #[inline(always)]
    pub fn layer_center_height(&self, l: usize) -> f32 {
        (l as f32 - self.below_road_layers as f32 + 0.5) * self.voxel_m
    }
}

/// The left colour camera (image_2): `P2` (3x4, row-major, rectified camera frame -> pixels) and the image
/// size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub p2: [f32; 12],
    pub width: u32,
    pub height: u32,
}

impl Camera {
    /// From a row-major f64 `P2`.
    pub fn new(p2: &[f64; 12], width: u32, height: u32) -> Result<Self, Error> {
        let mut p = [0f32; 12];
        for (d, s) in p.iter_mut().zip(p2) {
            *d = *s as f32;
        }
        let cam = Self {
            p2: p,
            width,
            height,
        };
        cam.validate()?;
        Ok(cam)
    }

    pub(crate) fn validate(&self) -> Result<(), Error> {
        if self.width == 0 || self.height == 0 || self.width > 8192 || self.height > 8192 {
            return Err(Error::BadInput {
                field: "camera.width/height",
                reason: "image side must be 1..=8192",
            });
        }
        if self.p2.iter().any(|v| !v.is_finite()) || self.p2[0] <= 0.0 || self.p2[5] <= 0.0 {
            return Err(Error::BadInput {
                field: "camera.p2",
                reason: "P2 must be finite with positive focal lengths",
            });
        }
        Ok(())
    }

    /// Projects a rectified-camera point: `(u, v, w)` with `w` the homogeneous depth (~ z).
    #[inline(always)]
    pub fn project(&self, x: f32, y: f32, z: f32) -> (f32, f32, f32) {
        let p = &self.p2;
        let w = p[8] * x + p[9] * y + p[10] * z + p[11];
        let iw = 1.0 / w;
        (
            (p[0] * x + p[1] * y + p[2] * z + p[3]) * iw,
            (p[4] * x + p[5] * y + p[6] * z + p[7]) * iw,
            w,
        )
    }
}

/// A road plane `a x + b y + c z + d = 0` in rectified camera coordinates with the normal pointing up
/// (`b < 0`), validated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadPlane {
    pub coeffs: [f32; 4],
}

impl RoadPlane {
    /// Minimum `|b|` (cosine of the tilt against the camera's y axis): a plane tilted more than 60
    /// degrees is not a road.
    pub const MIN_ABS_B: f32 = 0.5;

    pub fn new(coeffs: [f32; 4]) -> Result<Self, Error> {
        if coeffs.iter().any(|v| !v.is_finite()) {
            return Err(Error::BadInput {
                field: "plane",
                reason: "non-finite coefficient",
            });
        }
        let n = (coeffs[0] * coeffs[0] + coeffs[1] * coeffs[1] + coeffs[2] * coeffs[2]).sqrt();
        if n < 1e-6 || coeffs[1] / n > -Self::MIN_ABS_B {
            return Err(Error::BadInput {
                field: "plane",
                reason: "normal must point up (b < 0) within 60 degrees of -y",
            });
        }
        Ok(Self {
            coeffs: [coeffs[0] / n, coeffs[1] / n, coeffs[2] / n, coeffs[3] / n],
        })
    }

    /// Road height `y` under `(x, z)`.
    #[inline(always)]
    pub fn y_at(&self, x: f32, z: f32) -> f32 {
        let [a, b, c, d] = self.coeffs;
        -(a * x + c * z + d) / b
    }
}

/// Gaussian height prior of one class: `H(v) = exp(-0.5 ((d_v - mean) / sigma)^2)` where `P(v) = 1`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeightPrior {
    pub mean_m: f32,
    pub sigma_m: f32,
}

impl HeightPrior {
    /// The prior at height `d` above the road.
    #[inline]
    pub fn eval(&self, d: f32) -> f32 {
        let t = (d - self.mean_m) / self.sigma_m;
        (-0.5 * t * t).exp()
    }
}

/// Counts from one build.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BuildStats {
    /// Points binned into the grid.
    pub points_in_grid: usize,
    /// Points outside the grid region or non-finite.
    pub points_outside: usize,
    /// Occupied voxels.
    pub occupied_voxels: usize,
}

/// Index of the packed occupancy / not-free volume: each voxel holds `P + (1 - F) << 16`. Box sums of
/// both fit their 16 bits for boxes under 65 536 voxels (checked by the stage for its templates), and the
/// wrapping inclusion-exclusion keeps each half exact, so one accumulator serves both potentials.
pub const VOL_OCC_NF: usize = 0;
/// Shift of the not-free count in [`VOL_OCC_NF`].
pub const NF_SHIFT: u32 = 16;
/// Largest box (voxels) whose packed sums are exact.
pub const MAX_PACKED_BOX_VOXELS: usize = 65_535;
/// Index of the first height-prior volume (one per prior, in the order given to [`VoxelGrids::new`]).
pub const VOL_HEIGHT: usize = 1;

/// Blocks of x the occupancy / free-space volume is built in, in parallel: its free-space test makes it
/// ~7x the work of a height-prior volume, so one task per volume left one core idle for most of the
/// build.
const VOL0_PARTS: usize = 8;

/// Most build tasks (the occupancy / free-space volume's blocks plus one per height prior).
const MAX_BUILD_TASKS: usize = 16;

/// Marks a column whose centre is not in the camera's view (free-space build).
const NOT_IN_VIEW: u32 = u32::MAX;

/// Splits a packed [`VOL_OCC_NF`] box sum into `(sum P, sum (1 - F))`.
#[inline]
pub fn unpack_occ_nf(v: u32) -> (u32, u32) {
    (v & 0xFFFF, v >> NF_SHIFT)
}

/// All grids of one frame and their accumulators, allocated once.
#[derive(Debug)]
pub struct VoxelGrids {
    spec: GridSpec,
    dims: Dims,
    priors: Vec<HeightPrior>,
    /// Fixed-point prior per (prior, layer).
    prior_q: Vec<u32>,
    nv: usize,
    occ: Vec<u8>,
    occupied: Vec<u32>,
    depth: Vec<f32>,
    depth_w: usize,
    depth_h: usize,
    /// Accumulators, `[volume: nv][x: nx+1][l: nl+1][z: nz+1]`.
    integral: Vec<u32>,
    /// Carry planes of the blocked scan along x of the occupancy / free-space volume.
    carry: Vec<u32>,
    camera: Option<Camera>,
    plane: Option<RoadPlane>,
    /// Instruction set of the build's loops (every one gives the same bits).
    isa: Isa,
}

/// What every build task reads (see [`VoxelGrids::build_accumulators`]).
#[derive(Clone, Copy)]
struct BuildCtx<'a> {
    spec: &'a GridSpec,
    dims: Dims,
    occ: &'a [u8],
    prior_q: &'a [u32],
    depth: &'a [f32],
    dw: usize,
    dh: usize,
    plane: RoadPlane,
    cam: Camera,
    rectified: bool,
}

impl VoxelGrids {
    /// Allocates every buffer for `spec`, one height-prior volume per entry of `priors`, and a
    /// `max_width x max_height` image.
    pub fn new(
        spec: GridSpec,
        priors: &[HeightPrior],
        max_width: u32,
        max_height: u32,
    ) -> Result<Self, Error> {
        let dims = spec.dims()?;
        for p in priors {
            if !(p.sigma_m.is_finite() && p.sigma_m > 1e-3 && p.mean_m.is_finite()) {
                return Err(Error::BadConfig {
                    field: "priors.height",
                    reason: "sigma must be > 1 mm and mean finite",
                });
            }
        }
        if VOL0_PARTS + priors.len() > MAX_BUILD_TASKS {
            return Err(Error::BadConfig {
                field: "priors",
                reason: "too many height priors (at most 8)",
            });
        }
        let nv = VOL_HEIGHT + priors.len();
        let mut prior_q = Vec::with_capacity(priors.len() * dims.nl);
        for p in priors {
            for l in 0..dims.nl {
                let h = p.eval(spec.layer_center_height(l));
                prior_q.push((h * HEIGHT_PRIOR_SCALE).round() as u32);
            }
        }
        let ds = spec.depth_downsample as usize;
        let depth_w = (max_width as usize).div_ceil(ds);
        let depth_h = (max_height as usize).div_ceil(ds);
        let slab = nv * (dims.nl + 1) * (dims.nz + 1);
        Ok(Self {
            occ: vec![0; dims.voxels()],
            occupied: Vec::with_capacity(dims.voxels().min(1 << 20)),
            // One slot past the image: the `-inf` sentinel that no voxel depth is below.
            depth: vec![f32::INFINITY; depth_w * depth_h + 1],
            depth_w,
            depth_h,
            integral: vec![0; (dims.nx + 1) * slab],
            carry: vec![0; VOL0_PARTS * (dims.nl + 1) * (dims.nz + 1)],
            spec,
            dims,
            priors: priors.to_vec(),
            prior_q,
            nv,
            camera: None,
            plane: None,
            isa: Isa::detect(SimdChoice::Auto),
        })
    }

    /// Instruction set of the build's loops (and of the stage's, which reads it from here).
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Chooses the instruction set of the build's loops (every one gives the same bits).
    pub fn set_isa(&mut self, isa: Isa) {
        self.isa = isa;
    }

    pub fn spec(&self) -> &GridSpec {
        &self.spec
    }

    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// Number of volumes (1 packed occupancy / free-space + number of height priors).
    pub fn volumes(&self) -> usize {
        self.nv
    }

    pub fn priors(&self) -> &[HeightPrior] {
        &self.priors
    }

    /// The plane and camera of the last successful build.
    pub fn frame_geometry(&self) -> Option<(RoadPlane, Camera)> {
        Some((self.plane?, self.camera?))
    }

    /// Occupancy of voxel `(x, l, z)`.
    #[inline]
    pub fn occupied(&self, x: usize, l: usize, z: usize) -> bool {
        self.occ[(x * self.dims.nl + l) * self.dims.nz + z] != 0
    }

    /// Indices `(x*nl + l)*nz + z` of the occupied voxels.
    pub fn occupied_list(&self) -> &[u32] {
        &self.occupied
    }

    /// Centre of voxel `(x, l, z)` in rectified camera coordinates (needs a built frame).
    pub fn voxel_center(&self, x: usize, l: usize, z: usize) -> Option<[f32; 3]> {
        let plane = self.plane?;
        let s = self.spec.voxel_m;
        let xc = self.spec.x_min + (x as f32 + 0.5) * s;
        let zc = self.spec.z_min + (z as f32 + 0.5) * s;
        Some([
            xc,
            plane.y_at(xc, zc) - self.spec.layer_center_height(l),
            zc,
        ])
    }

    /// One accumulator row: `I_vol[x][l][0..=nz]`.
    #[inline(always)]
    pub fn row(&self, vol: usize, x: usize, l: usize) -> &[u32] {
        let nz1 = self.dims.nz + 1;
        let start = ((vol * (self.dims.nx + 1) + x) * (self.dims.nl + 1) + l) * nz1;
        &self.integral[start..start + nz1]
    }

    /// `(sum P, sum (1 - F))` over a box of fewer than 65 536 voxels.
    #[inline]
    pub fn occ_nf_sums(
        &self,
        x0: usize,
        x1: usize,
        l0: usize,
        l1: usize,
        z0: usize,
        z1: usize,
    ) -> (u32, u32) {
        unpack_occ_nf(self.box_sum(VOL_OCC_NF, x0, x1, l0, l1, z0, z1))
    }

    /// Sum of volume `vol` over the half-open voxel box `[x0,x1) x [l0,l1) x [z0,z1)`.
    #[inline]
    #[allow(clippy::too_many_arguments)] // a volume and the six box bounds
    pub fn box_sum(
        &self,
        vol: usize,
        x0: usize,
        x1: usize,
        l0: usize,
        l1: usize,
        z0: usize,
        z1: usize,
    ) -> u32 {
        let a = |x: usize, l: usize, z: usize| self.row(vol, x, l)[z];
        let far = a(x1, l1, z1)
            .wrapping_sub(a(x0, l1, z1))
            .wrapping_sub(a(x1, l0, z1))
            .wrapping_add(a(x0, l0, z1));
        let near = a(x1, l1, z0)
            .wrapping_sub(a(x0, l1, z0))
            .wrapping_sub(a(x1, l0, z0))
            .wrapping_add(a(x0, l0, z0));
        far.wrapping_sub(near)
    }

    /// Builds occupancy, free space, height priors and all accumulators for one frame. `points` are
    /// `[x, y, z, intensity]` in rectified camera coordinates. Allocation-free.
    pub fn build(
        &mut self,
        points: &[[f32; 4]],
        plane: RoadPlane,
        camera: Camera,
    ) -> Result<BuildStats, Error> {
        camera.validate()?;
        let ds = self.spec.depth_downsample as usize;
        if (camera.width as usize).div_ceil(ds) > self.depth_w
            || (camera.height as usize).div_ceil(ds) > self.depth_h
        {
            return Err(Error::BadInput {
                field: "camera.width/height",
                reason: "image larger than the size the stage was created for",
            });
        }
        self.camera = None;
        self.plane = None;
        let stats = self.bin_points(points, plane);
        self.build_accumulators(plane, camera);
        self.camera = Some(camera);
        self.plane = Some(plane);
        Ok(stats)
    }

    fn bin_points(&mut self, points: &[[f32; 4]], plane: RoadPlane) -> BuildStats {
        for &i in &self.occupied {
            self.occ[i as usize] = 0;
        }
        self.occupied.clear();
        let Dims { nx, nl, nz } = self.dims;
        let s = self.spec.voxel_m;
        let inv = 1.0 / s;
        let below = self.spec.below_road_layers as f32;
        let fill_tan = (self.spec.beam_fill_deg.max(0.0).to_radians() / 2.0).tan();
        let mut stats = BuildStats::default();
        for p in points {
            let fx = ((p[0] - self.spec.x_min) * inv).floor();
            let fz = ((p[2] - self.spec.z_min) * inv).floor();
            // NaN fails every comparison, so non-finite points are rejected here too.
            if !(fx >= 0.0 && fx < nx as f32 && fz >= 0.0 && fz < nz as f32 && p[1].is_finite()) {
                stats.points_outside += 1;
                continue;
            }
            let (ix, iz) = (fx as usize, fz as usize);
            let xc = self.spec.x_min + (ix as f32 + 0.5) * s;
            let zc = self.spec.z_min + (iz as f32 + 0.5) * s;
            let h = plane.y_at(xc, zc) - p[1];
            let fl = (h * inv).floor() + below;
            if !(fl >= 0.0 && fl < nl as f32) {
                stats.points_outside += 1;
                continue;
            }
            stats.points_in_grid += 1;
            let (lo, hi) = if fill_tan > 0.0 {
                let e = (p[0] * p[0] + p[2] * p[2]).sqrt() * fill_tan;
                let lo = (((h - e) * inv).floor() + below).max(0.0) as usize;
                let hi = (((h + e) * inv).floor() + below).min(nl as f32 - 1.0) as usize;
                (lo, hi)
            } else {
                (fl as usize, fl as usize)
            };
            for l in lo..=hi {
                let idx = (ix * nl + l) * nz + iz;
                if self.occ[idx] == 0 {
                    self.occ[idx] = 1;
                    self.occupied.push(idx as u32);
                }
            }
        }
        stats.occupied_voxels = self.occupied.len();
        stats
    }

    /// Rasterises every occupied voxel into the z-buffer `depth` (see the module docs).
    fn render_depth(
        depth: &mut [f32],
        occupied: &[u32],
        spec: &GridSpec,
        dims: Dims,
        plane: RoadPlane,
        cam: Camera,
    ) {
        let w = (cam.width as usize).div_ceil(spec.depth_downsample as usize);
        let h = (cam.height as usize).div_ceil(spec.depth_downsample as usize);
        depth[..w * h].iter_mut().for_each(|d| *d = f32::INFINITY);
        depth[w * h] = f32::NEG_INFINITY;
        for &idx in occupied {
            let Some((i0, i1, j0, j1, wmin)) =
                Self::voxel_footprint(spec, dims, plane, cam, idx as usize)
            else {
                continue;
            };
            let (i0, i1) = (i0.max(0), i1.min(w as i64 - 1));
            let (j0, j1) = (j0.max(0), j1.min(h as i64 - 1));
            if i0 > i1 || j0 > j1 {
                continue;
            }
            let (i0, i1, j0, j1) = (i0 as usize, i1 as usize, j0 as usize, j1 as usize);
            for j in j0..=j1 {
                for d in &mut depth[j * w + i0..=j * w + i1] {
                    *d = d.min(wmin);
                }
            }
        }
    }

    /// Depth-pixel footprint `(i0, i1, j0, j1, w_near)` (inclusive, unclipped) of occupied voxel `idx`:
    /// the depth pixels whose centres lie in the bounding rectangle of the voxel's 8 projected corners;
    /// along an axis where no pixel centre does, the pixel of the voxel centre. `None` for a voxel
    /// straddling the camera plane (only points within 0.1 m of the camera could create one).
    fn voxel_footprint(
        spec: &GridSpec,
        dims: Dims,
        plane: RoadPlane,
        cam: Camera,
        idx: usize,
    ) -> Option<(i64, i64, i64, i64, f32)> {
        let Dims { nl, nz, .. } = dims;
        let s = spec.voxel_m;
        let ds = spec.depth_downsample as f32;
        let iz = idx % nz;
        let l = (idx / nz) % nl;
        let ix = idx / (nz * nl);
        let x0 = spec.x_min + ix as f32 * s;
        let z0 = spec.z_min + iz as f32 * s;
        let yr = plane.y_at(x0 + 0.5 * s, z0 + 0.5 * s);
        let hl = spec.layer_center_height(l);
        let (y_top, y_bot) = (yr - hl - 0.5 * s, yr - hl + 0.5 * s);
        let mut umin = f32::INFINITY;
        let mut umax = f32::NEG_INFINITY;
        let mut vmin = f32::INFINITY;
        let mut vmax = f32::NEG_INFINITY;
        let mut wmin = f32::INFINITY;
        for cx in [x0, x0 + s] {
            for cy in [y_top, y_bot] {
                for cz in [z0, z0 + s] {
                    let (u, v, ww) = cam.project(cx, cy, cz);
                    umin = umin.min(u);
                    umax = umax.max(u);
                    vmin = vmin.min(v);
                    vmax = vmax.max(v);
                    wmin = wmin.min(ww);
                }
            }
        }
        if wmin < 0.1 {
            return None;
        }
        let (uc, vc, _) = cam.project(x0 + 0.5 * s, yr - hl, z0 + 0.5 * s);
        let range = |lo: f32, hi: f32, c: f32| {
            let a = (lo / ds - 0.5).ceil();
            let b = (hi / ds - 0.5).floor();
            if a <= b {
                (a as i64, b as i64)
            } else {
                let c = (c / ds).floor() as i64;
                (c, c)
            }
        };
        let (i0, i1) = range(umin, umax, uc);
        let (j0, j1) = range(vmin, vmax, vc);
        Some((i0, i1, j0, j1, wmin))
    }

    /// Fills every volume and builds its accumulator, slab by slab along x (2D prefix of the slab, then
    /// the previous slab added while it is still in cache). Tasks run in parallel: each height-prior
    /// volume whole, the occupancy / free-space volume in [`VOL0_PARTS`] blocks of x, each scanned
    /// locally, then every block but the first gets the total of the blocks before it
    /// ([`add_block_carries`]; wrapping sums, so the result is the same as one sequential scan).
    fn build_accumulators(&mut self, plane: RoadPlane, cam: Camera) {
        let Dims { nx, nl, nz } = self.dims;
        let vplane = (nl + 1) * (nz + 1);
        let vol_len = (nx + 1) * vplane;
        let spec = &self.spec;
        let occ = &self.occ;
        let prior_q = &self.prior_q;
        let dw = (cam.width as usize).div_ceil(spec.depth_downsample as usize);
        let dh = (cam.height as usize).div_ceil(spec.depth_downsample as usize);
        let rectified = cam.p2[1] == 0.0 && cam.p2[8] == 0.0 && cam.p2[9] == 0.0;
        let per0 = nx.div_ceil(VOL0_PARTS.min(nx).max(1)).max(1);
        let mut tasks: [(usize, usize, &mut [u32]); MAX_BUILD_TASKS] = Default::default();
        let mut nt = 0;
        for (vol, data) in self.integral.chunks_mut(vol_len).enumerate() {
            let (zero, mut slabs) = data.split_at_mut(vplane);
            zero.fill(0);
            let per = if vol == VOL_OCC_NF { per0 } else { nx.max(1) };
            let mut x0 = 0;
            while x0 < nx && nt < MAX_BUILD_TASKS {
                let x1 = (x0 + per).min(nx);
                let (a, b) = std::mem::take(&mut slabs).split_at_mut((x1 - x0) * vplane);
                tasks[nt] = (vol, x0, a);
                nt += 1;
                slabs = b;
                x0 = x1;
            }
        }
        // The occupancy / free-space tasks come first (VOL_OCC_NF = 0): they need the z-buffer,
        // the height-prior ones do not. So the z-buffer (serial) is rendered on one core while the
        // other starts on the priors, and then both take the free-space blocks.
        let n_occ = tasks[..nt].iter().filter(|t| t.0 == VOL_OCC_NF).count();
        let (occ_tasks, prior_tasks) = tasks[..nt].split_at_mut(n_occ);
        let ctx = BuildCtx {
            spec,
            dims: self.dims,
            occ,
            prior_q,
            depth: &[],
            dw,
            dh,
            plane,
            cam,
            rectified,
        };
        let isa = self.isa;
        let (depth, occupied, dims) = (&mut self.depth, &self.occupied, self.dims);
        rayon::join(
            || {
                Self::render_depth(depth, occupied, spec, dims, plane, cam);
                let ctx = BuildCtx {
                    depth: &depth[..dw * dh + 1],
                    ..ctx
                };
                occ_tasks
                    .par_iter_mut()
                    .for_each(|(vol, x0, region)| build_task(isa, *vol, *x0, region, &ctx));
            },
            || {
                prior_tasks
                    .par_iter_mut()
                    .for_each(|(vol, x0, region)| build_task(isa, *vol, *x0, region, &ctx));
            },
        );
        if let Some(slabs) = self
            .integral
            .get_mut(VOL_OCC_NF * vol_len + vplane..vol_len)
        {
            add_block_carries(slabs, vplane, per0, &mut self.carry);
        }
    }

    /// Scalar reference of the voxel values (for tests): `(P, 1-F, H_k...)` of voxel `(x, l, z)` after a
    /// build, recomputed from scratch by explicit ray marching against the occupied voxels' footprints.
    pub fn reference_values(&self, x: usize, l: usize, z: usize) -> Option<Vec<u32>> {
        let plane = self.plane?;
        let cam = self.camera?;
        let c = self.voxel_center(x, l, z)?;
        let occupied = self.occupied(x, l, z);
        let (u, v, w) = cam.project(c[0], c[1], c[2]);
        let inside =
            w > 0.1 && u >= 0.0 && u < cam.width as f32 && v >= 0.0 && v < cam.height as f32;
        let ds = self.spec.depth_downsample as f32;
        // The ray through the centre of the depth pixel holding the voxel centre, tested against every
        // occupied voxel's footprint.
        let (pi, pj) = ((u / ds).floor() as i64, (v / ds).floor() as i64);
        let blocked = inside
            && self.occupied.iter().any(|&idx| {
                Self::voxel_footprint(&self.spec, self.dims, plane, cam, idx as usize).is_some_and(
                    |(i0, i1, j0, j1, wmin)| {
                        (i0..=i1).contains(&pi) && (j0..=j1).contains(&pj) && wmin <= w
                    },
                )
            });
        let free = !occupied && inside && !blocked;
        let mut out = vec![occupied as u32, (!free) as u32];
        for p in 0..self.priors.len() {
            out.push(self.prior_q[p * self.dims.nl + l] * occupied as u32);
        }
        Some(out)
    }
}

multiversion! {
    /// One build task: slabs `x0..` of volume `vol` into `region` (their values, each slab's 2D
    /// prefix, and the previous slab of the task added).
    fn build_task(vol: usize, x0: usize, region: &mut [u32], c: &BuildCtx<'_>) {
        let BuildCtx {
            spec,
            dims: Dims { nx: _, nl, nz },
            occ,
            prior_q,
            depth,
            dw,
            dh,
            plane,
            cam,
            rectified,
        } = *c;
        let vplane = (nl + 1) * (nz + 1);
        let ds = spec.depth_downsample as f32;
        let (img_w, img_h) = (cam.width as f32, cam.height as f32);
        let s = spec.voxel_m;
        // Per-column road height and projection (free-space volume only).
        let mut col_y = [0f32; MAX_NZ];
        let mut col_zc = [0f32; MAX_NZ];
        let mut col_w = [0f32; MAX_NZ];
        let mut col_iw = [0f32; MAX_NZ];
        // Depth pixel column of the column centre, or `NOT_IN_VIEW` (behind the camera or
        // beside the image).
        let mut col_pu = [0u32; MAX_NZ];
        let mut pix = [0u32; MAX_NZ];
        for j in 0..region.len() / vplane {
            let ix = x0 + j;
            let (done, todo) = region.split_at_mut(j * vplane);
            let slab = &mut todo[..vplane];
            let xc = spec.x_min + (ix as f32 + 0.5) * s;
            if vol == VOL_OCC_NF {
                for iz in 0..nz {
                    let zc = spec.z_min + (iz as f32 + 0.5) * s;
                    col_zc[iz] = zc;
                    col_y[iz] = plane.y_at(xc, zc);
                    let (u, _, w) = cam.project(xc, col_y[iz], zc);
                    col_w[iz] = w;
                    col_iw[iz] = 1.0 / w;
                    col_pu[iz] = if w > 0.1 && u >= 0.0 && u < img_w {
                        ((u / ds) as usize).min(dw - 1) as u32
                    } else {
                        NOT_IN_VIEW
                    };
                }
            }
            for l in 0..nl {
                let orow = &occ[(ix * nl + l) * nz..(ix * nl + l + 1) * nz];
                let dst = &mut slab[(l + 1) * (nz + 1) + 1..(l + 2) * (nz + 1)];
                match vol {
                    VOL_OCC_NF if rectified => {
                        // u and w do not depend on y for a rectified P2: they come from the
                        // column; v is `Camera::project`'s expression. First the depth pixel
                        // of every voxel centre (the sentinel past the image where the centre
                        // is not in view), in a loop that vectorises; then one lookup each.
                        let hl = spec.layer_center_height(l);
                        let p = &cam.p2;
                        let a = p[4] * xc;
                        let sentinel = (dw * dh) as u32;
                        let (dw32, dh1) = (dw as u32, (dh as i32 - 1).max(0));
                        // Zipped slices and `&` instead of `&&` and `clamp`: no bounds checks,
                        // branches or assertions, so both loops vectorise (the second as a gather).
                        let cols = col_y[..nz]
                            .iter()
                            .zip(&col_zc[..nz])
                            .zip(&col_iw[..nz])
                            .zip(&col_pu[..nz]);
                        for (px, (((&cy, &cz), &ciw), &pu)) in pix[..nz].iter_mut().zip(cols) {
                            let yc = cy - hl;
                            let v = (a + p[5] * yc + p[6] * cz + p[7]) * ciw;
                            let inside = (pu != NOT_IN_VIEW) & (v >= 0.0) & (v < img_h);
                            // `v / ds` is in [0, 8192) where used, so i32 truncates as usize.
                            let pv = ((v / ds) as i32).max(0).min(dh1) as u32;
                            *px = if inside { pv * dw32 + pu } else { sentinel };
                        }
                        let last = depth.len() - 1;
                        for (((d, &o), &w), &px) in dst
                            .iter_mut()
                            .zip(orow)
                            .zip(&col_w[..nz])
                            .zip(&pix[..nz])
                        {
                            let free = (o == 0) & (w < depth[(px as usize).min(last)]);
                            *d = o as u32 | (((!free) as u32) << NF_SHIFT);
                        }
                    }
                    VOL_OCC_NF => {
                        let hl = spec.layer_center_height(l);
                        for iz in 0..nz {
                            let zc = col_zc[iz];
                            let (u, v, w) = cam.project(xc, col_y[iz] - hl, zc);
                            let inside =
                                w > 0.1 && u >= 0.0 && u < img_w && v >= 0.0 && v < img_h;
                            let free = orow[iz] == 0 && inside && {
                                let pi = ((v / ds) as usize).min(dh - 1) * dw
                                    + ((u / ds) as usize).min(dw - 1);
                                w < depth[pi]
                            };
                            dst[iz] = orow[iz] as u32 | (((!free) as u32) << NF_SHIFT);
                        }
                    }
                    _ => {
                        let q = prior_q[(vol - VOL_HEIGHT) * nl + l];
                        for (d, &o) in dst.iter_mut().zip(orow) {
                            *d = q * o as u32;
                        }
                    }
                }
            }
            build_slab_prefix(slab, nl, nz);
            if j > 0 {
                add_plane(slab, &done[(j - 1) * vplane..]);
            }
        }
    }
}
