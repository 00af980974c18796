//! Inner loops of the fast SGM, written over plain slices so that LLVM vectorises them (u8 lanes for the
//! path costs, u64 lanes for the census and the popcount), and compiled once per instruction set by
//! [`multiversion!`]: the portable build is what every target (aarch64 included) gets, the AVX2 /
//! AVX-512 builds are picked at run time on x86_64 only after `is_x86_feature_detected!` said yes.

use super::{CENSUS_RX, CENSUS_RY, COST_OUT_OF_VIEW, SimdChoice, census_offsets};

/// Instruction set the fast kernels were dispatched to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// Target baseline only (SSE2 on x86_64, NEON on aarch64).
    Portable,
    /// x86_64 AVX2 + BMI2 + POPCNT.
    Avx2,
    /// x86_64 AVX-512 F/BW/VL + VPOPCNTDQ.
    Avx512,
}

impl Isa {
    /// The best instruction set this CPU supports, capped by `choice`.
    pub fn detect(choice: SimdChoice) -> Isa {
        if choice == SimdChoice::Portable {
            return Isa::Portable;
        }
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("bmi1")
                && std::arch::is_x86_feature_detected!("bmi2")
                && std::arch::is_x86_feature_detected!("popcnt")
                && std::arch::is_x86_feature_detected!("lzcnt")
                && std::arch::is_x86_feature_detected!("fma");
            let avx512 = avx2
                && std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512vl")
                && std::arch::is_x86_feature_detected!("avx512dq")
                && std::arch::is_x86_feature_detected!("avx512vpopcntdq");
            if avx512 && choice == SimdChoice::Auto {
                return Isa::Avx512;
            }
            if avx2 {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }
}

/// Defines `fn name(isa: Isa, args..)` that runs `body` compiled for the instruction set `isa` names.
/// The body and every `#[inline(always)]` helper it calls are compiled three times.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident ( $($arg:ident : $ty:ty),* $(,)? ) $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(isa: $crate::sgm::Isa, $($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn generic($($arg: $ty),*) $body

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,bmi1,bmi2,popcnt,lzcnt,fma")]
            #[allow(clippy::too_many_arguments)]
            fn avx2($($arg: $ty),*) {
                generic($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            #[target_feature(
                enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vpopcntdq,avx2,bmi1,bmi2,popcnt,lzcnt,fma"
            )]
            #[allow(clippy::too_many_arguments)]
            fn avx512($($arg: $ty),*) {
                generic($($arg),*)
            }

            match isa {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `Isa::Avx2` is only produced by `Isa::detect` after runtime detection of
                // every feature enabled above.
                $crate::sgm::Isa::Avx2 => unsafe { avx2($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above, for `Isa::Avx512`.
                $crate::sgm::Isa::Avx512 => unsafe { avx512($($arg),*) },
                _ => generic($($arg),*),
            }
        }
    };
}
pub(crate) use multiversion;

/// One census row: `out[x]` for `x in 0..w` from the border-replicated padded image (`pw` wide, the
/// image at offset `(CENSUS_RX, CENSUS_RY)`).
#[inline(always)]
pub(crate) fn census_row(pad: &[u8], pw: usize, y: usize, out: &mut [u64]) {
    let w = out.len();
    out.fill(0);
    let centre = &pad[(y + CENSUS_RY) * pw + CENSUS_RX..][..w];
    for (dx, dy) in census_offsets() {
        let row = (y + CENSUS_RY).wrapping_add_signed(dy);
        let col = CENSUS_RX.wrapping_add_signed(dx);
        let nb = &pad[row * pw + col..][..w];
        for ((o, &n), &c) in out.iter_mut().zip(nb).zip(centre) {
            *o = (*o << 1) | u64::from(n < c);
        }
    }
}

/// Matching costs of left pixel `x` for every disparity: `crr_row` is the right census row reversed
/// (`crr_row[w - 1 - x'] = census_r(x')`), padded by `out.len()` entries.
#[inline(always)]
pub(crate) fn cost_pixel(cl: u64, crr_row: &[u64], x: usize, w: usize, out: &mut [u8]) {
    let nd = out.len();
    let src = &crr_row[w - 1 - x..][..nd];
    for (o, &c) in out.iter_mut().zip(src) {
        *o = (cl ^ c).count_ones() as u8;
    }
    if x + 1 < nd {
        out[x + 1..].fill(COST_OUT_OF_VIEW);
    }
}

/// One SGM path step in u8 lanes: `out[d] = cost[d] + min(prev[d], prev[d±1] + p1, min(prev) + p2)
/// - min(prev)`. Exact for the bounds in the module docs (saturation never changes a minimum).
#[inline(always)]
pub(crate) fn path_step(prev: &[u8], cost: &[u8], out: &mut [u8], p1: u8, p2: u8) {
    let n = cost.len();
    let prev = &prev[..n];
    let out = &mut out[..n];
    let mut mn = u8::MAX;
    for &v in prev {
        mn = mn.min(v);
    }
    let big = mn.saturating_add(p2);
    let step = |m: u8, c: u8| c.wrapping_add(m.wrapping_sub(mn));
    out[0] = step(prev[0].min(prev[1].saturating_add(p1)).min(big), cost[0]);
    out[n - 1] = step(
        prev[n - 1].min(prev[n - 2].saturating_add(p1)).min(big),
        cost[n - 1],
    );
    if n > 2 {
        let l = &prev[..n - 2];
        let c = &prev[1..n - 1];
        let r = &prev[2..];
        let co = &cost[1..n - 1];
        let oo = &mut out[1..n - 1];
        for i in 0..n - 2 {
            let m = c[i].min(l[i].min(r[i]).saturating_add(p1)).min(big);
            oo[i] = step(m, co[i]);
        }
    }
}
