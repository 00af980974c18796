//! Inner loops of the fast SGM, written over plain slices so that LLVM vectorises them (u8 lanes for the
//! path costs, u64 lanes for the census and the popcount), and compiled once per instruction set by
//! [`multiversion!`]: the portable build is what every target (aarch64 included) gets, the AVX2 /
//! AVX-512 builds are picked at run time on x86_64 only after `is_x86_feature_detected!` said yes.
// Lane loops index several fixed-size arrays at once; that is what LLVM vectorises.
#![allow(clippy::needless_range_loop)]

use super::{CENSUS_BITS, CENSUS_RX, CENSUS_RY, COST_OUT_OF_VIEW, census_offsets};

pub use prop3d_simd::Isa;
pub(crate) use prop3d_simd::multiversion;

/// One census row: `out[x]` for `x in 0..w` from the border-replicated padded image (`pw` wide, the
/// image at offset `(CENSUS_RX, CENSUS_RY)`).
///
/// Blocks of [`CENSUS_BLOCK`] pixels build the 62-bit words as 8 byte planes in u8 lanes (one compare,
/// shift and or per neighbour for the whole block), then interleave the planes into the u64 words;
/// the tail shorter than a block runs per pixel in u64 lanes. Both give the same bits.
#[inline(always)]
pub(crate) fn census_row(pad: &[u8], pw: usize, y: usize, out: &mut [u64]) {
    let w = out.len();
    let cy = y + CENSUS_RY;
    let centre_row = &pad[cy * pw + CENSUS_RX..][..w];
    let full = w / CENSUS_BLOCK * CENSUS_BLOCK;
    for x0 in (0..full).step_by(CENSUS_BLOCK) {
        let mut c = [0u8; CENSUS_BLOCK];
        c.copy_from_slice(&centre_row[x0..x0 + CENSUS_BLOCK]);
        let mut planes = [[0u8; CENSUS_BLOCK]; 8];
        for (k, (dx, dy)) in census_offsets().enumerate() {
            // Bit `61 - k` of the word (most significant first): byte `(61 - k) / 8`.
            let plane = &mut planes[(CENSUS_BITS as usize - 1 - k) / 8];
            let row = cy.wrapping_add_signed(dy);
            let col = CENSUS_RX.wrapping_add_signed(dx);
            let mut nb = [0u8; CENSUS_BLOCK];
            nb.copy_from_slice(&pad[row * pw + col + x0..][..CENSUS_BLOCK]);
            for i in 0..CENSUS_BLOCK {
                plane[i] = (plane[i] << 1) | u8::from(nb[i] < c[i]);
            }
        }
        let o = &mut out[x0..x0 + CENSUS_BLOCK];
        for i in 0..CENSUS_BLOCK {
            let lo = u32::from(planes[0][i])
                | u32::from(planes[1][i]) << 8
                | u32::from(planes[2][i]) << 16
                | u32::from(planes[3][i]) << 24;
            let hi = u32::from(planes[4][i])
                | u32::from(planes[5][i]) << 8
                | u32::from(planes[6][i]) << 16
                | u32::from(planes[7][i]) << 24;
            o[i] = u64::from(lo) | u64::from(hi) << 32;
        }
    }
    let tail = &mut out[full..];
    tail.fill(0);
    let centre = &centre_row[full..];
    for (dx, dy) in census_offsets() {
        let row = cy.wrapping_add_signed(dy);
        let col = CENSUS_RX.wrapping_add_signed(dx);
        let nb = &pad[row * pw + col + full..][..tail.len()];
        for ((o, &n), &c) in tail.iter_mut().zip(nb).zip(centre) {
            *o = (*o << 1) | u64::from(n < c);
        }
    }
}

/// Pixels per block of [`census_row`].
const CENSUS_BLOCK: usize = 64;

/// Lane count of the fixed-width blocks the kernels work in: disparities come in blocks of `LANES`
/// (a multiple is required by [`super::SgmConfig::validate`]), so every inner loop is a fixed-size array
/// operation that LLVM turns into vector instructions (one AVX2 register of u8, two NEON registers).
pub const LANES: usize = 32;

/// `LANES` u8 from `s[o..]`.
#[inline(always)]
pub(crate) fn ld8(s: &[u8], o: usize) -> [u8; LANES] {
    let mut v = [0u8; LANES];
    v.copy_from_slice(&s[o..o + LANES]);
    v
}

/// `LANES` u16 from `s[o..]`.
#[inline(always)]
pub(crate) fn ld16(s: &[u16], o: usize) -> [u16; LANES] {
    let mut v = [0u16; LANES];
    v.copy_from_slice(&s[o..o + LANES]);
    v
}

/// Smallest element of a u8 slice whose length is a multiple of `LANES`.
#[inline(always)]
pub(crate) fn min_u8(s: &[u8]) -> u8 {
    let mut m = [u8::MAX; LANES];
    for k in 0..s.len() / LANES {
        let c = ld8(s, k * LANES);
        for i in 0..LANES {
            m[i] = m[i].min(c[i]);
        }
    }
    m.iter().fold(u8::MAX, |a, &b| a.min(b))
}

/// Matching costs of left pixel `x` for every disparity: `crr_row` is the right census row reversed
/// (`crr_row[w - 1 - x'] = census_r(x')`), padded by `out.len()` entries.
#[inline(always)]
pub(crate) fn cost_pixel(cl: u64, crr_row: &[u64], x: usize, w: usize, out: &mut [u8]) {
    let nd = out.len();
    let src = &crr_row[w - 1 - x..][..nd];
    for k in 0..nd / LANES {
        let o = k * LANES;
        let mut s = [0u64; LANES];
        s.copy_from_slice(&src[o..o + LANES]);
        let mut r = [0u8; LANES];
        for i in 0..LANES {
            r[i] = (cl ^ s[i]).count_ones() as u8;
        }
        out[o..o + LANES].copy_from_slice(&r);
    }
    if x + 1 < nd {
        out[x + 1..].fill(COST_OUT_OF_VIEW);
    }
}

/// One SGM path step in u8 lanes: `out[d] = cost[d] + min(prev[d], prev[d±1] + p1, mn + p2) - mn` with
/// `mn = min(prev)` given by the caller; returns `min(out)`. Exact for the bounds in the module docs
/// (saturation never changes a minimum).
///
/// The interior `1..n-1` runs in `LANES`-wide blocks whose three loads (`d-1`, `d`, `d+1`) all stay
/// inside the slice (the last block is moved back to end at `n-1` and overlaps the one before: it
/// recomputes the same values); the two edges, which have one neighbour, are scalar.
#[inline(always)]
pub(crate) fn path_step(prev: &[u8], mn: u8, cost: &[u8], out: &mut [u8], p1: u8, p2: u8) -> u8 {
    let n = cost.len();
    let prev = &prev[..n];
    let out = &mut out[..n];
    let big = mn.saturating_add(p2);
    let f = |c: u8, l: u8, r: u8, co: u8| {
        co.wrapping_add(c.min(l.min(r).saturating_add(p1)).min(big).wrapping_sub(mn))
    };
    out[0] = f(prev[0], u8::MAX, prev[1], cost[0]);
    out[n - 1] = f(prev[n - 1], prev[n - 2], u8::MAX, cost[n - 1]);
    let mut m = out[0].min(out[n - 1]);
    if n < LANES + 2 {
        for d in 1..n - 1 {
            out[d] = f(prev[d], prev[d - 1], prev[d + 1], cost[d]);
            m = m.min(out[d]);
        }
        return m;
    }
    let mut acc = [u8::MAX; LANES];
    for k in 0..(n - 2).div_ceil(LANES) {
        let o = (1 + k * LANES).min(n - 1 - LANES);
        let (c, l, r, co) = (
            ld8(prev, o),
            ld8(prev, o - 1),
            ld8(prev, o + 1),
            ld8(cost, o),
        );
        let mut res = [0u8; LANES];
        for i in 0..LANES {
            res[i] = f(c[i], l[i], r[i], co[i]);
            acc[i] = acc[i].min(res[i]);
        }
        out[o..o + LANES].copy_from_slice(&res);
    }
    acc.iter().fold(m, |a, &b| a.min(b))
}
