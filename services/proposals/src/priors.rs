//! Maximum-likelihood Gaussian priors (paper Sec. 3.1 "Height Prior" and Sec. 3.2 sigma_road).
//!
//! - Height prior of class `c`: `mu_c, sigma_c` = the MLE mean and standard deviation of the class's box
//!   heights `h` in the training labels.
//! - `sigma_road`: the MLE standard deviation of the objects' distance from the road plane (the height of
//!   the box's bottom centre above the plane, along gravity), the plane being the one the pipeline
//!   estimates for the frame.

use crate::grid::{HeightPrior, RoadPlane};

/// MLE mean and standard deviation (`1/N`) of `values`; `None` when empty.
pub fn gaussian_mle(values: &[f64]) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    Some((mean, var.sqrt()))
}

/// The height prior of a set of box heights (m). `None` when empty or degenerate.
pub fn height_prior(heights: &[f64]) -> Option<HeightPrior> {
    let (m, s) = gaussian_mle(heights)?;
    (s > 1e-3).then_some(HeightPrior {
        mean_m: m as f32,
        sigma_m: s as f32,
    })
}

/// Height of a KITTI bottom centre `[x, y, z]` above `plane`, along the camera's y axis (gravity).
pub fn height_above(plane: &RoadPlane, location: [f64; 3]) -> f64 {
    plane.y_at(location[0] as f32, location[2] as f32) as f64 - location[1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mle_of_a_known_sample() {
        let (m, s) = gaussian_mle(&[1.0, 2.0, 3.0, 4.0]).expect("non-empty");
        assert!((m - 2.5).abs() < 1e-12);
        assert!((s - 1.25f64.sqrt()).abs() < 1e-12);
        assert!(gaussian_mle(&[]).is_none());
        assert!(height_prior(&[1.5, 1.5]).is_none());
    }

    #[test]
    fn height_above_a_flat_road() {
        let p = RoadPlane::new([0.0, -1.0, 0.0, 1.65]).expect("plane");
        assert!((height_above(&p, [3.0, 1.65, 20.0])).abs() < 1e-6);
        assert!((height_above(&p, [3.0, 1.45, 20.0]) - 0.2).abs() < 1e-6);
    }
}
