//! Ground-plane helpers: a plane `n . X + d = 0` in the rectified camera frame (KITTI `planes` convention,
//! normal pointing up, i.e. about `(0, -1, 0)`, `d` about the camera height 1.65 m).

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// A plane `normal . X + offset = 0` with a unit normal pointing up (negative camera y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// Unit normal, oriented so that `normal[1] <= 0` (up in camera coordinates).
    pub normal: [f64; 3],
    /// Offset `d`.
    pub offset: f64,
}

impl Plane {
    /// Builds a plane from `a b c d` coefficients (any scale, any orientation): normalises the normal and
    /// flips it to point up. Returns `None` for a zero or non-finite normal.
    pub fn from_coeffs(c: [f64; 4]) -> Option<Self> {
        let n = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
        if !(n > 0.0 && n.is_finite() && c[3].is_finite()) {
            return None;
        }
        let s = if c[1] > 0.0 { -1.0 / n } else { 1.0 / n };
        Some(Self {
            normal: [c[0] * s, c[1] * s, c[2] * s],
            offset: c[3] * s,
        })
    }

    /// As `[a, b, c, d]` in f32 (the wire/algorithm form).
    pub fn to_f32(&self) -> [f32; 4] {
        [
            self.normal[0] as f32,
            self.normal[1] as f32,
            self.normal[2] as f32,
            self.offset as f32,
        ]
    }

    /// Signed distance of a point: positive above the plane (on the side the normal points to).
    pub fn signed_distance(&self, p: [f64; 3]) -> f64 {
        self.normal[0] * p[0] + self.normal[1] * p[1] + self.normal[2] * p[2] + self.offset
    }

    /// Unsigned distance of a point to the plane.
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        self.signed_distance(p).abs()
    }

    /// Height of a point above the ground along gravity (the plane normal), metres; negative below.
    pub fn height(&self, p: [f64; 3]) -> f64 {
        self.signed_distance(p)
    }

    /// The camera y of the ground at `(x, z)`, or `None` for a vertical plane.
    pub fn y_at(&self, x: f64, z: f64) -> Option<f64> {
        let ny = self.normal[1];
        (ny.abs() > 1e-9).then(|| -(self.normal[0] * x + self.normal[2] * z + self.offset) / ny)
    }
}

/// Least-squares (total least squares, orthogonal distances) plane through points `[x, y, z, _]`.
/// Returns `None` with fewer than 3 points or collinear points.
pub fn fit_plane(points: &[[f32; 4]]) -> Option<Plane> {
    fit_plane_weighted(points.iter().map(|p| (p, 1.0)))
}

/// Weighted total-least-squares plane: the normal is the eigenvector of the smallest eigenvalue of the
/// weighted covariance. Points with non-positive or non-finite weight are skipped.
pub fn fit_plane_weighted<'a>(
    points: impl Iterator<Item = (&'a [f32; 4], f64)> + Clone,
) -> Option<Plane> {
    let mut sw = 0.0;
    let mut mean = Vector3::<f64>::zeros();
    let mut count = 0usize;
    for (p, w) in points.clone() {
        if w > 0.0 && w.is_finite() {
            sw += w;
            mean += w * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            count += 1;
        }
    }
    if count < 3 || sw <= 0.0 {
        return None;
    }
    mean /= sw;
    let mut cov = Matrix3::<f64>::zeros();
    for (p, w) in points {
        if w > 0.0 && w.is_finite() {
            let d = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - mean;
            cov += w * d * d.transpose();
        }
    }
    let eig = SymmetricEigen::new(cov);
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    // Collinear points: two eigenvalues are ~0.
    let mut ev = [eig.eigenvalues[0], eig.eigenvalues[1], eig.eigenvalues[2]];
    ev.sort_by(f64::total_cmp);
    if ev[1] <= 1e-12 * ev[2].max(1e-300) {
        return None;
    }
    let n = eig.eigenvectors.column(imin);
    Plane::from_coeffs([n[0], n[1], n[2], -n.dot(&mean)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_plane_000000() {
        // planes/000000.txt: -7.051729e-03 -9.997791e-01 -1.980151e-02 1.680367e+00
        let p = Plane::from_coeffs([-7.051729e-03, -9.997791e-01, -1.980151e-02, 1.680367])
            .expect("valid");
        assert!(p.normal[1] < -0.99);
        // The camera is ~1.68 m above the ground.
        assert!((p.height([0.0, 0.0, 0.0]) - 1.680367 / 0.99999).abs() < 1e-3);
        let y = p.y_at(0.0, 10.0).expect("not vertical");
        assert!(p.distance([0.0, y, 10.0]) < 1e-12);
        // Flipped coefficients give the same plane.
        let q = Plane::from_coeffs([7.051729e-03, 9.997791e-01, 1.980151e-02, -1.680367])
            .expect("valid");
        assert!((p.offset - q.offset).abs() < 1e-12);
    }

    #[test]
    fn fit_recovers_plane() {
        let truth = Plane::from_coeffs([0.02, -1.0, 0.03, 1.65]).expect("valid");
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let x = -10.0 + i as f64;
                let z = 5.0 + 2.0 * j as f64;
                let y = truth.y_at(x, z).expect("not vertical");
                pts.push([x as f32, y as f32, z as f32, 0.0]);
            }
        }
        let f = fit_plane(&pts).expect("fit");
        for k in 0..3 {
            assert!((f.normal[k] - truth.normal[k]).abs() < 1e-5);
        }
        assert!((f.offset - truth.offset).abs() < 1e-4);
        assert!(fit_plane(&pts[..2]).is_none());
        let line: Vec<[f32; 4]> = (0..10)
            .map(|i| [i as f32, 1.0, 2.0 * i as f32, 0.0])
            .collect();
        assert!(fit_plane(&line).is_none());
    }
}
