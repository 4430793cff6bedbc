//! 4×4 homogeneous voxel→world transforms (millimetres).

use serde::{Deserialize, Serialize};

/// A voxel→world affine transform: `world = M · [i, j, k, 1]ᵀ`, row-major, millimetres.
///
/// Voxel centres sit at integer indices. The last row is always `[0, 0, 0, 1]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Affine(pub [[f64; 4]; 4]);

impl Affine {
    /// The identity transform (1 mm voxels at the origin).
    pub const IDENTITY: Affine =
        Affine([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]);

    /// Axis-aligned voxels of the given spacing with voxel (0,0,0) at the origin.
    pub fn scaling(spacing: [f64; 3]) -> Affine {
        Affine::from_parts([[spacing[0], 0.0, 0.0], [0.0, spacing[1], 0.0], [0.0, 0.0, spacing[2]]], [0.0; 3])
    }

    /// Builds an affine from a 3×3 linear part (row-major) and a translation.
    pub fn from_parts(linear: [[f64; 3]; 3], translation: [f64; 3]) -> Affine {
        let mut m = Affine::IDENTITY.0;
        for r in 0..3 {
            m[r][..3].copy_from_slice(&linear[r]);
            m[r][3] = translation[r];
        }
        Affine(m)
    }

    /// The 3×3 linear part.
    pub fn linear(&self) -> [[f64; 3]; 3] {
        let m = &self.0;
        [[m[0][0], m[0][1], m[0][2]], [m[1][0], m[1][1], m[1][2]], [m[2][0], m[2][1], m[2][2]]]
    }

    /// The translation: world position of voxel (0,0,0).
    pub fn translation(&self) -> [f64; 3] {
        [self.0[0][3], self.0[1][3], self.0[2][3]]
    }

    /// Maps a (fractional) voxel index to world coordinates.
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let m = &self.0;
        [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + m[0][3],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + m[1][3],
            m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3],
        ]
    }

    /// Applies the linear part only (directions, not points).
    #[inline]
    pub fn apply_vector(&self, v: [f64; 3]) -> [f64; 3] {
        let m = &self.0;
        [
            m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
            m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
        ]
    }

    /// Composition `self ∘ other` (apply `other` first).
    pub fn compose(&self, other: &Affine) -> Affine {
        let mut r = [[0.0; 4]; 4];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = (0..4).map(|k| self.0[i][k] * other.0[k][j]).sum();
            }
        }
        Affine(r)
    }

    /// Determinant of the linear part (voxel volume in mm³, signed).
    pub fn determinant(&self) -> f64 {
        let a = self.linear();
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    }

    /// The inverse transform (world→voxel), or `None` when singular or non-finite.
    pub fn inverse(&self) -> Option<Affine> {
        if !self.is_finite() {
            return None;
        }
        let a = self.linear();
        let det = self.determinant();
        let scale = (0..3).map(|c| (0..3).map(|r| a[r][c] * a[r][c]).sum::<f64>().sqrt()).product::<f64>();
        if det == 0.0 || !det.is_finite() || det.abs() <= 1e-12 * scale {
            return None;
        }
        let inv_det = 1.0 / det;
        let mut inv = [[0.0; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                // cofactor transpose
                let (r1, r2) = ((c + 1) % 3, (c + 2) % 3);
                let (c1, c2) = ((r + 1) % 3, (r + 2) % 3);
                inv[r][c] = (a[r1][c1] * a[r2][c2] - a[r1][c2] * a[r2][c1]) * inv_det;
            }
        }
        let t = self.translation();
        let mut it = [0.0; 3];
        for r in 0..3 {
            it[r] = -(inv[r][0] * t[0] + inv[r][1] * t[1] + inv[r][2] * t[2]);
        }
        Some(Affine::from_parts(inv, it))
    }

    /// Voxel spacing along each index axis: the lengths of the linear part's columns.
    pub fn spacing(&self) -> [f64; 3] {
        let a = self.linear();
        let mut s = [0.0; 3];
        for c in 0..3 {
            s[c] = (0..3).map(|r| a[r][c] * a[r][c]).sum::<f64>().sqrt();
        }
        s
    }

    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.0.iter().flatten().all(|x| x.is_finite())
    }

    /// The affine of a grid refined `k` times along every axis, covering the same
    /// physical extent: fine voxel `f` has its centre at coarse index `(f - (k-1)/2) / k`.
    ///
    /// With `k = 3`, coarse voxel `c` is covered by fine voxels `3c, 3c+1, 3c+2`, and
    /// fine voxel `3c+1` has the same centre as coarse voxel `c`.
    pub fn refined(&self, k: usize) -> Affine {
        let k = k as f64;
        let off = -(k - 1.0) / (2.0 * k);
        let scale =
            Affine::from_parts([[1.0 / k, 0.0, 0.0], [0.0, 1.0 / k, 0.0], [0.0, 0.0, 1.0 / k]], [off, off, off]);
        self.compose(&scale)
    }

    /// The affine of a sub-grid whose voxel (0,0,0) is this grid's voxel `offset`.
    pub fn shifted(&self, offset: [i64; 3]) -> Affine {
        let t = self.apply([offset[0] as f64, offset[1] as f64, offset[2] as f64]);
        let mut m = *self;
        for r in 0..3 {
            m.0[r][3] = t[r];
        }
        m
    }
}

impl Default for Affine {
    fn default() -> Self {
        Affine::IDENTITY
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_round_trips_an_oblique_affine() {
        let a = Affine::from_parts([[0.0, -1.2, 0.1], [0.9, 0.0, 0.0], [0.05, 0.0, 2.0]], [10.0, -20.0, 5.0]);
        let inv = a.inverse().unwrap();
        let p = [3.0, -4.5, 7.25];
        let q = inv.apply(a.apply(p));
        for i in 0..3 {
            assert!((p[i] - q[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn singular_and_nan_affines_have_no_inverse() {
        assert!(Affine::scaling([1.0, 0.0, 1.0]).inverse().is_none());
        let mut a = Affine::IDENTITY;
        a.0[0][3] = f64::NAN;
        assert!(a.inverse().is_none());
    }

    #[test]
    fn refined_grid_centres_nest_in_coarse_voxels() {
        let a = Affine::from_parts([[1.25, 0.0, 0.0], [0.0, 1.25, 0.0], [0.0, 0.0, 1.25]], [1.0, 2.0, 3.0]);
        let f = a.refined(3);
        assert_eq!(f.spacing().map(|s| (s * 1e9).round()), [1.25e9 / 3.0; 3].map(|s: f64| s.round()));
        let c = a.apply([2.0, 2.0, 2.0]);
        let m = f.apply([7.0, 7.0, 7.0]);
        for i in 0..3 {
            assert!((c[i] - m[i]).abs() < 1e-12);
        }
    }
}
