//! Element quality: scaled Jacobians, dihedral angles, triangle angles and aspect ratios.
//!
//! Definitions follow the Verdict library's conventions (Stimpson et al., "The Verdict
//! geometric quality library", 2007): the scaled Jacobian at a corner is the determinant
//! of the three unit edge vectors leaving it, normalised so that the regular element
//! scores 1; a cell's value is the minimum over its corners.

use crate::tet::{corner_value, TET_CORNERS};
use crate::{CellKind, VolumeMesh};

pub use crate::tet::{
    dihedral_range as tet_dihedral_range, scaled_jacobian as tet_scaled_jacobian, volume as tet_volume,
};
pub use crate::vec3::{cross, dot, norm, sub};

const HEX_CORNERS: [[usize; 4]; 8] =
    [[0, 1, 3, 4], [1, 2, 0, 5], [2, 3, 1, 6], [3, 0, 2, 7], [4, 7, 5, 0], [5, 4, 6, 1], [6, 5, 7, 2], [7, 6, 4, 3]];
const WEDGE_CORNERS: [[usize; 4]; 6] =
    [[0, 1, 2, 3], [1, 2, 0, 4], [2, 0, 1, 5], [3, 5, 4, 0], [4, 3, 5, 1], [5, 4, 3, 2]];
const PYRAMID_CORNERS: [[usize; 4]; 4] = [[0, 1, 3, 4], [1, 2, 0, 4], [2, 3, 1, 4], [3, 0, 2, 4]];

/// Minimum corner scaled Jacobian of a solid cell given its node positions in cell order
/// (1 for the regular element, ≤ 0 when inverted or degenerate). Shells score 1.
pub fn scaled_jacobian(kind: CellKind, p: &[[f64; 3]]) -> f64 {
    let (corners, scale): (&[[usize; 4]], f64) = match kind {
        CellKind::Tet4 => (&TET_CORNERS, std::f64::consts::SQRT_2),
        CellKind::Hex8 => (&HEX_CORNERS, 1.0),
        CellKind::Wedge6 => (&WEDGE_CORNERS, 2.0 / 3f64.sqrt()),
        CellKind::Pyramid5 => (&PYRAMID_CORNERS, 1.0),
        CellKind::Tri3 | CellKind::Quad4 => return 1.0,
    };
    let v = corners.iter().map(|&c| corner_value(p, c)).fold(f64::INFINITY, f64::min) * scale;
    v.min(1.0)
}

/// [`scaled_jacobian`] of cell `c` of a mesh.
pub fn cell_min_scaled_jacobian(mesh: &VolumeMesh, c: usize) -> f64 {
    let cell = mesh.cell(c);
    let mut p = [[0.0; 3]; 8];
    for (k, &n) in cell.iter().enumerate().take(8) {
        p[k] = mesh.nodes[n as usize];
    }
    scaled_jacobian(mesh.kinds[c], &p[..cell.len()])
}

/// Smallest interior angle of a triangle, degrees (0 for a degenerate one).
pub fn triangle_min_angle(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    let p = [a, b, c];
    let mut m = 180.0f64;
    for i in 0..3 {
        let u = sub(p[(i + 1) % 3], p[i]);
        let v = sub(p[(i + 2) % 3], p[i]);
        let l = norm(u) * norm(v);
        if l == 0.0 {
            return 0.0;
        }
        m = m.min((dot(u, v) / l).clamp(-1.0, 1.0).acos().to_degrees());
    }
    m
}

/// Aspect ratio of a triangle: longest edge over the altitude-based ideal,
/// `L_max · (sum of edges) / (4√3 · area)`; 1 for equilateral, ∞ when degenerate.
pub fn triangle_aspect_ratio(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    let e = [norm(sub(b, a)), norm(sub(c, b)), norm(sub(a, c))];
    let area = 0.5 * norm(cross(sub(b, a), sub(c, a)));
    if area == 0.0 {
        return f64::INFINITY;
    }
    let lmax = e.iter().cloned().fold(0.0, f64::max);
    lmax * (e[0] + e[1] + e[2]) / (4.0 * 3f64.sqrt() * area)
}

/// Summary statistics of a list of values.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Stats {
    /// Number of values.
    pub count: usize,
    /// Minimum (NaN when empty).
    pub min: f64,
    /// Maximum (NaN when empty).
    pub max: f64,
    /// Mean (NaN when empty).
    pub mean: f64,
}

impl Stats {
    /// Statistics of `values`.
    pub fn of(values: impl IntoIterator<Item = f64>) -> Stats {
        let (mut n, mut lo, mut hi, mut sum) = (0usize, f64::INFINITY, f64::NEG_INFINITY, 0.0);
        for v in values {
            n += 1;
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v;
        }
        if n == 0 {
            return Stats { count: 0, min: f64::NAN, max: f64::NAN, mean: f64::NAN };
        }
        Stats { count: n, min: lo, max: hi, mean: sum / n as f64 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn regular_tet() -> [[f64; 3]; 4] {
        [[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]]
    }

    #[test]
    fn regular_elements_score_one() {
        let mut t = regular_tet();
        if tet_volume(t[0], t[1], t[2], t[3]) < 0.0 {
            t.swap(2, 3);
        }
        assert!((tet_scaled_jacobian(t) - 1.0).abs() < 1e-12);
        let cube: Vec<[f64; 3]> =
            [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]
                .iter()
                .map(|v| v.map(|x| x as f64))
                .collect();
        assert!((scaled_jacobian(CellKind::Hex8, &cube) - 1.0).abs() < 1e-12);
        let h = 3f64.sqrt() / 2.0;
        let wedge = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, h, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.5, h, 1.0]];
        assert!((scaled_jacobian(CellKind::Wedge6, &wedge) - 1.0).abs() < 1e-12);
        let (lo, hi) = tet_dihedral_range(t);
        assert!((lo - 70.528779).abs() < 1e-5 && (hi - 70.528779).abs() < 1e-5);
    }

    #[test]
    fn inverted_elements_score_negative() {
        let mut t = regular_tet();
        if tet_volume(t[0], t[1], t[2], t[3]) > 0.0 {
            t.swap(2, 3);
        }
        assert!(tet_scaled_jacobian(t) < 0.0);
    }

    #[test]
    fn triangle_measures() {
        let h = 3f64.sqrt() / 2.0;
        let (a, b, c) = ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, h, 0.0]);
        assert!((triangle_min_angle(a, b, c) - 60.0).abs() < 1e-9);
        assert!((triangle_aspect_ratio(a, b, c) - 1.0).abs() < 1e-12);
        assert_eq!(triangle_min_angle(a, b, [2.0, 0.0, 0.0]), 0.0);
    }
}
