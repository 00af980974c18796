//! Disparity accuracy as the KITTI stereo 2015 devkit counts it.
//!
//! A ground-truth pixel (`gt > 0`) is *bad* when the estimate is missing (`<= 0`) or when its error is
//! both > 3 px and > 5 % of the true disparity. D1 = bad / ground-truth pixels. Density = share of all
//! image pixels that have an estimate.

/// Error counts of one disparity map against ground truth.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct D1Counts {
    /// Pixels with ground truth.
    pub gt: u64,
    /// Ground-truth pixels that are bad (missing estimate counts as bad).
    pub bad: u64,
    /// Ground-truth pixels without an estimate.
    pub missing: u64,
    /// Ground-truth pixels with an estimate whose error is bad (`bad - missing`).
    pub bad_estimated: u64,
    /// Pixels with an estimate, and all pixels.
    pub estimated: u64,
    pub pixels: u64,
    /// Sum of absolute errors over estimated ground-truth pixels (for the mean end-point error).
    pub abs_err_sum: f64,
}

impl D1Counts {
    /// D1 in percent.
    pub fn d1(&self) -> f64 {
        100.0 * self.bad as f64 / self.gt.max(1) as f64
    }

    /// D1 over the ground-truth pixels that have an estimate, percent.
    pub fn d1_estimated(&self) -> f64 {
        100.0 * self.bad_estimated as f64 / (self.gt - self.missing).max(1) as f64
    }

    /// Density in percent.
    pub fn density(&self) -> f64 {
        100.0 * self.estimated as f64 / self.pixels.max(1) as f64
    }

    /// Mean absolute error over estimated ground-truth pixels, px.
    pub fn epe(&self) -> f64 {
        self.abs_err_sum / (self.gt - self.missing).max(1) as f64
    }

    /// Adds another frame's counts.
    pub fn add(&mut self, o: &D1Counts) {
        self.gt += o.gt;
        self.bad += o.bad;
        self.missing += o.missing;
        self.bad_estimated += o.bad_estimated;
        self.estimated += o.estimated;
        self.pixels += o.pixels;
        self.abs_err_sum += o.abs_err_sum;
    }
}

/// Counts for one map; `est` and `gt` have the same length (the caller checked the sizes).
pub fn d1_counts(est: &[f32], gt: &[f32]) -> D1Counts {
    let mut c = D1Counts {
        pixels: est.len() as u64,
        ..D1Counts::default()
    };
    for (&e, &g) in est.iter().zip(gt) {
        let has = e > 0.0 && e.is_finite();
        c.estimated += u64::from(has);
        if g <= 0.0 {
            continue;
        }
        c.gt += 1;
        if !has {
            c.missing += 1;
            c.bad += 1;
            continue;
        }
        let err = (e - g).abs();
        c.abs_err_sum += f64::from(err);
        if err > 3.0 && err > 0.05 * g {
            c.bad += 1;
            c.bad_estimated += 1;
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn d1_follows_the_devkit_definition() {
        // gt: 4 valid pixels; est: exact, 3.5 px off at d=100 (3.5 % -> good), 4 px off at d=20 (bad),
        // missing (bad); one estimate where there is no ground truth.
        let gt = [10.0, 100.0, 20.0, 30.0, 0.0];
        let est = [10.0, 103.5, 24.0, -1.0, 5.0];
        let c = d1_counts(&est, &gt);
        assert_eq!((c.gt, c.bad, c.missing, c.bad_estimated), (4, 2, 1, 1));
        assert_eq!((c.estimated, c.pixels), (4, 5));
        assert!((c.d1() - 50.0).abs() < 1e-9);
        assert!((c.density() - 80.0).abs() < 1e-9);
        assert!((c.epe() - 7.5 / 3.0).abs() < 1e-9);
    }
}
