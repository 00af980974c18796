//! Semi-global matching (Hirschmüller 2008) with a census 9x7 / Hamming data term.
//!
//! Pipeline, shared by the fast [`Sgm`] and the scalar [`reference`]:
//! 1. census 9x7 of both images (62 bits: neighbour < centre, image borders replicated);
//! 2. matching cost `C(p, d) = popcount(census_l(x, y) ^ census_r(x - d, y))` in `0..=62`, and
//!    [`COST_OUT_OF_VIEW`] where `x - d < 0`;
//! 3. path costs `L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d±1) + P1, min_k L_r(p-r, k) + P2(p, r))
//!    - min_k L_r(p-r, k)` along 4 (horizontal + vertical) or 8 (plus diagonals) directions, where
//!    `P2(p, r)` shrinks with the intensity step `|I(p) - I(p-r)|` ([`p2_lut`]);
//! 4. winner-take-all over `S(p, d) = sum_r L_r(p, d)` (lowest `d` wins ties), an optional uniqueness
//!    test, parabola sub-pixel refinement;
//! 5. left-right check: the right view's disparity is taken from the left winners (as OpenCV's
//!    StereoSGBM does: each right pixel keeps the cheapest left pixel that matched it), and a left pixel
//!    whose right pixel disagrees by more than `lr_max_diff` is invalid (occluded or mismatched);
//! 6. post-processing ([`post`]): speckle filter, median 3x3 over valid pixels, optional hole filling.
//!
//! Bounds that make the u8 arithmetic of the fast version exact: `C <= 63` and `P2 <= 192` give
//! `0 <= L_r <= C + P2 <= 255`, and `min_k L_r <= 63` (the minimum is reached at the previous winner), so
//! saturating u8 adds never change a minimum. Hence one path fits a byte and a sum of 8 fits a u16.

pub mod post;
pub mod pyramid;
pub mod reference;

mod fast;
mod kernels;

pub use fast::{Sgm, SgmTimings};
pub use kernels::{Isa, LANES};

use crate::DepthError;

/// Census window width (paper-independent choice: 9x7 fits 62 bits into a u64).
pub const CENSUS_W: usize = 9;
/// Census window height.
pub const CENSUS_H: usize = 7;
/// Half window sizes.
pub const CENSUS_RX: usize = CENSUS_W / 2;
pub const CENSUS_RY: usize = CENSUS_H / 2;
/// Number of census bits (window minus centre).
pub const CENSUS_BITS: u32 = (CENSUS_W * CENSUS_H - 1) as u32;
/// Cost of a disparity that looks outside the right image (`x - d < 0`): one more than any real cost.
pub const COST_OUT_OF_VIEW: u8 = CENSUS_BITS as u8 + 1;
/// Largest P2 for which one path cost fits in a u8 (`COST_OUT_OF_VIEW + P2 <= 255`).
pub const P2_MAX: u8 = 255 - COST_OUT_OF_VIEW;
/// Invalid disparity marker in every disparity map this crate writes (the wire says `<= 0` is invalid).
pub const INVALID_DISP: f32 = -1.0;

/// Smallest valid disparity after post-processing (one KITTI PNG quantum): a winner at 0 is raised to
/// it so that `<= 0` keeps meaning "no estimate".
pub const MIN_VALID_DISP: f32 = 1.0 / 256.0;

/// Which aggregation directions to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Paths {
    /// Left-right, right-left, top-bottom, bottom-top.
    Four,
    /// The four above plus the four diagonals.
    Eight,
}

/// How the disparities of each pixel are searched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Search {
    /// Every disparity `0..num_disparities` at every pixel.
    Full,
    /// SGM on the 4x4-averaged pair with a quarter of the disparities (2x2 and half unless
    /// `num_disparities` is a multiple of 128), then at full resolution a window of [`pyramid::WIN`]
    /// disparities per pixel around the scaled coarse estimate ([`pyramid`]). The default: D1 5.57 %
    /// instead of 5.13 % on val for about half the time (docs/benchmarks.md, "Depth").
    #[default]
    CoarseToFine,
}

/// Which instruction set the fast kernels use.
pub use prop3d_simd::SimdChoice;

/// SGM parameters. Defaults are tuned on the train-split frames of `stereo2015_to_object.txt`
/// (see `docs/evaluation.md`).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SgmConfig {
    /// Number of disparities searched, `0..num_disparities` (a multiple of [`LANES`]).
    pub num_disparities: usize,
    /// Coarse-to-fine (the default; 4 paths, no uniqueness test, `num_disparities` a multiple of 64)
    /// or the full search.
    pub search: Search,
    /// Aggregation directions.
    pub paths: Paths,
    /// Penalty for a disparity change of one pixel.
    pub p1: u8,
    /// Penalty for a larger disparity jump, before gradient adaptation (at most [`P2_MAX`]).
    pub p2: u8,
    /// Gradient adaptation: `P2(dI) = max(P1, P2 * gamma / (gamma + |dI|))`; 0 disables it.
    pub p2_gamma: u16,
    /// Uniqueness margin in percent (0 disables): the best cost must beat every disparity that is not
    /// a neighbour of the winner by this margin.
    pub uniqueness: u8,
    /// Left-right check tolerance in pixels; negative disables the check.
    pub lr_max_diff: i32,
    /// Speckle filter: connected regions (4-neighbour, disparity steps <= `speckle_range`) smaller than
    /// this many pixels are invalidated; 0 disables.
    pub speckle_size: usize,
    /// Speckle filter disparity step, pixels.
    pub speckle_range: f32,
    /// Median 3x3 over valid pixels.
    pub median: bool,
    /// Fill invalid pixels along each row with the smaller (background) of the two neighbouring valid
    /// disparities (the KITTI devkit's background interpolation).
    pub fill_holes: bool,
    /// Instruction set of the fast kernels.
    pub simd: SimdChoice,
}

impl Default for SgmConfig {
    fn default() -> Self {
        Self {
            num_disparities: 128,
            search: Search::CoarseToFine,
            paths: Paths::Four,
            p1: 18,
            p2: 120,
            p2_gamma: 32,
            uniqueness: 0,
            lr_max_diff: 1,
            speckle_size: 400,
            speckle_range: 2.0,
            median: true,
            fill_holes: true,
            simd: SimdChoice::Auto,
        }
    }
}

impl SgmConfig {
    /// Checks every field; the error names the field.
    pub fn validate(&self) -> Result<(), DepthError> {
        let bad = |field, value: i64, expected| {
            Err(DepthError::BadConfig {
                field,
                value,
                expected,
            })
        };
        if !(kernels::LANES..=1024).contains(&self.num_disparities)
            || !self.num_disparities.is_multiple_of(kernels::LANES)
        {
            return bad(
                "num_disparities",
                self.num_disparities as i64,
                "a multiple of 32 in 32..=1024",
            );
        }
        if self.search == Search::CoarseToFine {
            if !self.num_disparities.is_multiple_of(2 * kernels::LANES) {
                return bad(
                    "num_disparities",
                    self.num_disparities as i64,
                    "a multiple of 64 with search = \"coarse-to-fine\"",
                );
            }
            if self.uniqueness > 0 {
                return bad(
                    "uniqueness",
                    self.uniqueness as i64,
                    "0 with search = \"coarse-to-fine\" (set search = \"full\" for a uniqueness test)",
                );
            }
            if self.paths != Paths::Four {
                return bad("paths", 8, "\"four\" with search = \"coarse-to-fine\"");
            }
        }
        if self.p1 == 0 || self.p1 >= self.p2 {
            return bad("p1", self.p1 as i64, "1..p2");
        }
        if self.p2 > P2_MAX {
            return bad(
                "p2",
                self.p2 as i64,
                "p1+1..=192 (one path cost must fit a byte)",
            );
        }
        if self.uniqueness >= 100 {
            return bad("uniqueness", self.uniqueness as i64, "0..100 percent");
        }
        if !(self.speckle_range.is_finite() && self.speckle_range >= 0.0) {
            return bad("speckle_range", self.speckle_range as i64, "finite, >= 0");
        }
        Ok(())
    }
}

/// Gradient-adapted P2 for every intensity step `|I(p) - I(p - r)|` in `0..=255`.
pub fn p2_lut(cfg: &SgmConfig) -> [u8; 256] {
    let mut lut = [cfg.p2; 256];
    if cfg.p2_gamma > 0 {
        let g = u32::from(cfg.p2_gamma);
        for (di, v) in lut.iter_mut().enumerate() {
            let p2 = (u32::from(cfg.p2) * g + (g + di as u32) / 2) / (g + di as u32);
            *v = p2.max(u32::from(cfg.p1)) as u8;
        }
    }
    lut
}

/// Census offsets in bit order (most significant first): rows top to bottom, columns left to right,
/// centre skipped.
pub(crate) fn census_offsets() -> impl Iterator<Item = (isize, isize)> {
    let (rx, ry) = (CENSUS_RX as isize, CENSUS_RY as isize);
    (-ry..=ry)
        .flat_map(move |dy| (-rx..=rx).map(move |dx| (dx, dy)))
        .filter(|&(dx, dy)| dx != 0 || dy != 0)
}

/// Parabola through `(d-1, cm)`, `(d, c0)`, `(d+1, cp)`: the sub-pixel disparity. Shared by both
/// implementations so that they agree bit for bit.
#[inline]
pub(crate) fn subpixel(d: usize, cm: u32, c0: u32, cp: u32) -> f32 {
    let denom = cm as i64 + cp as i64 - 2 * c0 as i64;
    if denom <= 0 {
        return d as f32;
    }
    let off = (cm as i64 - cp as i64) as f32 / (2 * denom) as f32;
    d as f32 + off.clamp(-0.5, 0.5)
}

/// Left-right check of one row, shared by both implementations.
///
/// `best[x]` is the integer winner (or -1), `cost[x]` its aggregated cost; `claim_d`/`claim_c` are
/// scratch of the row width. Pixels failing the check get [`INVALID_DISP`] in `disp`.
pub(crate) fn lr_check_row(
    best: &[i32],
    cost: &[u32],
    disp: &mut [f32],
    claim_d: &mut [i32],
    claim_c: &mut [u32],
    max_diff: i32,
) {
    if max_diff < 0 {
        return;
    }
    let w = best.len();
    claim_d.fill(-1);
    claim_c.fill(u32::MAX);
    for x in 0..w {
        let d = best[x];
        if d < 0 {
            continue;
        }
        let xr = x as i64 - d as i64;
        if xr >= 0 && (xr as usize) < w && cost[x] < claim_c[xr as usize] {
            claim_c[xr as usize] = cost[x];
            claim_d[xr as usize] = d;
        }
    }
    // A pixel fails when the right-view disparity disagrees both for floor and ceil of its sub-pixel
    // disparity (so a sub-pixel value between two claims is not punished).
    let disagrees = |x: usize, d: i64| -> bool {
        let xr = x as i64 - d;
        if xr < 0 || xr >= w as i64 {
            return false;
        }
        let c = claim_d[xr as usize];
        c >= 0 && (i64::from(c) - d).abs() > i64::from(max_diff)
    };
    for (x, d) in disp.iter_mut().enumerate() {
        let v = *d;
        if v < 0.0 {
            continue;
        }
        let lo = v.floor() as i64;
        let hi = v.ceil() as i64;
        if disagrees(x, lo) && disagrees(x, hi) {
            *d = INVALID_DISP;
        }
    }
}

/// Luma of an RGB8 image (ITU-R BT.601 integer weights), into a caller-allocated buffer.
pub fn rgb_to_gray(rgb: &[u8], gray: &mut [u8]) -> Result<(), DepthError> {
    if rgb.len() != gray.len() * 3 {
        return Err(DepthError::BadSize {
            what: "rgb image",
            width: gray.len(),
            height: 1,
            expected: gray.len() * 3,
            actual: rgb.len(),
        });
    }
    for (g, px) in gray.iter_mut().zip(rgb.chunks_exact(3)) {
        let v = 77 * u32::from(px[0]) + 150 * u32::from(px[1]) + 29 * u32::from(px[2]);
        *g = ((v + 128) >> 8) as u8;
    }
    Ok(())
}

pub(crate) fn check_len(
    what: &'static str,
    len: usize,
    width: usize,
    height: usize,
) -> Result<(), DepthError> {
    if len != width * height {
        return Err(DepthError::BadSize {
            what,
            width,
            height,
            expected: width * height,
            actual: len,
        });
    }
    Ok(())
}
