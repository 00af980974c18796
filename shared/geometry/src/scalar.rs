//! The two float types the pipeline computes in (f32 on the wire and in the stages' hot loops, f64 in
//! the camera model and the evaluation), so that a formula used with both is written once.

use std::ops::{Add, Div, Mul, Rem, Sub};

/// `f32` or `f64`: the operations the shared formulas ([`crate::iou2d`], [`crate::alpha`],
/// [`crate::wrap_angle`]) need. Each method is the type's own (`f32::atan2`, ...), so a generic
/// formula gives the same bits as the same expression written for the concrete type.
pub trait Real:
    Copy
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Rem<Output = Self>
{
    const ZERO: Self;
    const PI: Self;
    /// `2 pi` (equal to `2.0 * PI`: doubling is exact).
    const TAU: Self;
    /// Four-quadrant `atan2(self, x)`.
    fn atan2(self, x: Self) -> Self;
    fn is_finite(self) -> bool;
    /// The type's `min` (NaN-ignoring).
    fn min(self, other: Self) -> Self;
    /// The type's `max` (NaN-ignoring).
    fn max(self, other: Self) -> Self;
}

macro_rules! real {
    ($t:ident) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const PI: Self = std::$t::consts::PI;
            const TAU: Self = std::$t::consts::TAU;
            #[inline]
            fn atan2(self, x: Self) -> Self {
                $t::atan2(self, x)
            }
            #[inline]
            fn is_finite(self) -> bool {
                $t::is_finite(self)
            }
            #[inline]
            fn min(self, other: Self) -> Self {
                $t::min(self, other)
            }
            #[inline]
            fn max(self, other: Self) -> Self {
                $t::max(self, other)
            }
        }
    };
}

real!(f32);
real!(f64);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tau_is_twice_pi() {
        assert_eq!(<f32 as Real>::TAU, 2.0 * std::f32::consts::PI);
        assert_eq!(<f64 as Real>::TAU, 2.0 * std::f64::consts::PI);
    }
}
