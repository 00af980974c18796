//! Run-time instruction-set dispatch shared by the stages' hot loops.
//!
//! The release build targets the x86-64 baseline (SSE2), so that one binary runs on any x86_64 CPU;
//! [`multiversion!`] compiles a function body a further time for AVX2 (and AVX-512) and picks the
//! build at run time from an [`Isa`] that [`Isa::detect`] only returns after `is_x86_feature_detected!`
//! said yes. The bodies are plain Rust over slices that LLVM vectorises; no build uses fused
//! multiply-add contraction (Rust never contracts `a * b + c`), so every build computes the same bits,
//! which the stages' tests check against the portable build.

/// Instruction set a [`multiversion!`] function runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// Target baseline only (SSE2 on x86_64, NEON on aarch64).
    Portable,
    /// x86_64 AVX2 + BMI1/2 + POPCNT + LZCNT + FMA.
    Avx2,
    /// x86_64 AVX-512 F/BW/VL/DQ + VPOPCNTDQ (and everything of [`Isa::Avx2`]).
    Avx512,
}

/// Which instruction set a stage may use (`simd = "auto" | "avx2" | "portable"` in its config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SimdChoice {
    /// Best the CPU supports (AVX-512BW+VPOPCNTDQ, then AVX2, then portable).
    #[default]
    Auto,
    /// Portable code only (what aarch64 and other targets get; autovectorised for the target baseline).
    Portable,
    /// AVX2 at most.
    Avx2,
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

    /// Every instruction set this CPU can run (the portable one first), for tests that compare builds.
    pub fn available() -> Vec<Isa> {
        let mut v = vec![Isa::Portable];
        for c in [SimdChoice::Avx2, SimdChoice::Auto] {
            let i = Isa::detect(c);
            if !v.contains(&i) {
                v.push(i);
            }
        }
        v
    }
}

/// Defines `fn name(isa: Isa, args..) -> R` that runs `body` compiled for the instruction set `isa`
/// names. The body and every `#[inline(always)]` helper it calls are compiled three times; helpers
/// LLVM does not inline run the baseline build.
#[macro_export]
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident ( $($arg:ident : $ty:ty),* $(,)? ) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(isa: $crate::Isa, $($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn generic($($arg: $ty),*) $(-> $ret)? $body

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,bmi1,bmi2,popcnt,lzcnt,fma")]
            #[allow(clippy::too_many_arguments)]
            fn avx2($($arg: $ty),*) $(-> $ret)? {
                generic($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            #[target_feature(
                enable = "avx512f,avx512bw,avx512vl,avx512dq,avx512vpopcntdq,avx2,bmi1,bmi2,popcnt,lzcnt,fma"
            )]
            #[allow(clippy::too_many_arguments)]
            fn avx512($($arg: $ty),*) $(-> $ret)? {
                generic($($arg),*)
            }

            match isa {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `Isa::Avx2` is only produced by `Isa::detect` after runtime detection of
                // every feature enabled above.
                $crate::Isa::Avx2 => unsafe { avx2($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above, for `Isa::Avx512`.
                $crate::Isa::Avx512 => unsafe { avx512($($arg),*) },
                _ => generic($($arg),*),
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    multiversion! {
        fn dot(a: &[f32], b: &[f32]) -> f32 {
            let mut lanes = [0f32; 8];
            for (ca, cb) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
                for j in 0..8 {
                    lanes[j] += ca[j] * cb[j];
                }
            }
            lanes.iter().sum()
        }
    }

    #[test]
    fn every_build_gives_the_same_bits() {
        let a: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.11).cos()).collect();
        let want = dot(Isa::Portable, &a, &b);
        for isa in Isa::available() {
            assert_eq!(dot(isa, &a, &b).to_bits(), want.to_bits(), "{isa:?}");
        }
    }

    #[test]
    fn portable_choice_is_always_portable() {
        assert_eq!(Isa::detect(SimdChoice::Portable), Isa::Portable);
        assert_ne!(Isa::detect(SimdChoice::Avx2), Isa::Avx512);
    }
}
