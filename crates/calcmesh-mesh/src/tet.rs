//! Tetrahedron kernels, one copy each: the face table, the exact orientation predicate,
//! volume, scaled Jacobian, dihedral angles, and the tetrahedra at each point.
//!
//! ```text
//!        3          TET_FACES (outward for a positive tetrahedron, Abaqus S1..S4):
//!       /|\           S1 [0, 2, 1]   opposite 3
//!      / | \          S2 [0, 1, 3]   opposite 2
//!     2--|--0         S3 [1, 2, 3]   opposite 0
//!      \ | /          S4 [0, 3, 2]   opposite 1
//!        1
//! ```
//!
//! A tetrahedron `[a, b, c, d]` is positive when `d` sees `a, b, c` counter-clockwise:
//! [`orient`] and [`volume`] are then positive.
//!
//! ```
//! use calcmesh_mesh::tet;
//! let p = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
//! assert!(tet::orient(p[0], p[1], p[2], p[3]) > 0.0);
//! assert!((tet::volume(p[0], p[1], p[2], p[3]) - 1.0 / 6.0).abs() < 1e-15);
//! let (lo, hi) = tet::dihedral_range(p);
//! assert!((lo - 54.7356).abs() < 1e-3 && (hi - 90.0).abs() < 1e-9);
//! ```

use crate::vec3::{cross, dot, norm, sub};

/// The faces of a tetrahedron, outward when it is positive, in Abaqus order (S1..S4);
/// the same table as [`crate::CellKind::faces`] of a tet4. Face `k` is opposite vertex
/// [`FACE_OPPOSITE`]`[k]`.
pub const TET_FACES: [[usize; 3]; 4] = [[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]];

/// The vertex opposite each face of [`TET_FACES`].
pub const FACE_OPPOSITE: [usize; 4] = [3, 2, 0, 1];

/// The face opposite each vertex `i`, its corners in ascending local order (not oriented):
/// for algorithms that go from a corner to the face across from it.
pub const OPPOSITE_FACES: [[usize; 3]; 4] = [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]];

/// [`OPPOSITE_FACES`] of the tetrahedron `t`.
#[inline]
pub fn opposite_faces(t: [u32; 4]) -> [[u32; 3]; 4] {
    OPPOSITE_FACES.map(|f| f.map(|l| t[l]))
}

/// Exact orientation of `[a, b, c, d]` (Shewchuk's adaptive `orient3d`): positive for a
/// positive tetrahedron, zero when the four points are coplanar. Decides topology; use
/// [`volume`] for a size.
pub fn orient(a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]) -> f64 {
    let p = |x: [f64; 3]| robust::Coord3D { x: x[0], y: x[1], z: x[2] };
    // robust::orient3d is positive when d is below the plane of a, b, c seen
    // counter-clockwise from above, i.e. the opposite of our convention
    -robust::orient3d(p(a), p(b), p(c), p(d))
}

/// Signed volume (positive when `d` sees `a, b, c` counter-clockwise), in floating point.
#[inline]
pub fn volume(a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]) -> f64 {
    dot(sub(b, a), cross(sub(c, a), sub(d, a))) / 6.0
}

/// [`volume`] of the tetrahedron `t` of `points`.
#[inline]
pub fn volume_of(points: &[[f64; 3]], t: [u32; 4]) -> f64 {
    let p = t.map(|v| points[v as usize]);
    volume(p[0], p[1], p[2], p[3])
}

/// Corner → its three edge neighbours, ordered so that a positive tetrahedron has a
/// positive determinant at every corner.
pub(crate) const TET_CORNERS: [[usize; 4]; 4] = [[0, 1, 2, 3], [1, 2, 0, 3], [2, 0, 1, 3], [3, 0, 2, 1]];

/// The determinant of the three unit edge vectors leaving corner `c[0]` towards `c[1..]`
/// (Verdict's corner scaled Jacobian before normalisation); 0 for a degenerate corner.
pub(crate) fn corner_value(p: &[[f64; 3]], c: [usize; 4]) -> f64 {
    let e = [sub(p[c[1]], p[c[0]]), sub(p[c[2]], p[c[0]]), sub(p[c[3]], p[c[0]])];
    let l = norm(e[0]) * norm(e[1]) * norm(e[2]);
    if l == 0.0 || !l.is_finite() {
        return 0.0;
    }
    dot(e[0], cross(e[1], e[2])) / l
}

/// Scaled Jacobian of a tetrahedron: the smallest corner value, scaled so that the
/// regular tetrahedron scores 1; ≤ 0 when inverted or degenerate.
pub fn scaled_jacobian(t: [[f64; 3]; 4]) -> f64 {
    let v = TET_CORNERS.iter().map(|&c| corner_value(&t, c)).fold(f64::INFINITY, f64::min) * std::f64::consts::SQRT_2;
    v.min(1.0)
}

/// [`scaled_jacobian`] of the tetrahedron `t` of `points`.
#[inline]
pub fn scaled_jacobian_of(points: &[[f64; 3]], t: [u32; 4]) -> f64 {
    scaled_jacobian(t.map(|v| points[v as usize]))
}

/// Minimum and maximum interior dihedral angle, degrees; `(0, 180)` for a degenerate
/// tetrahedron.
pub fn dihedral_range(t: [[f64; 3]; 4]) -> (f64, f64) {
    // outward normals of the faces opposite each vertex (TET_FACES reordered)
    let mut n = [[0.0; 3]; 4];
    for (f, &opp) in TET_FACES.iter().zip(&FACE_OPPOSITE) {
        let v = cross(sub(t[f[1]], t[f[0]]), sub(t[f[2]], t[f[0]]));
        let l = norm(v);
        if l == 0.0 {
            return (0.0, 180.0);
        }
        n[opp] = v.map(|x| x / l);
    }
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..4 {
        for j in i + 1..4 {
            // interior dihedral at the edge shared by faces i and j (outward normals,
            // or all inward for an inverted tet: the angle is the same)
            let c = (-dot(n[i], n[j])).clamp(-1.0, 1.0);
            let a = c.acos().to_degrees();
            lo = lo.min(a);
            hi = hi.max(a);
        }
    }
    (lo, hi)
}

/// The smallest dihedral angle of the tetrahedron `t` of `points`, degrees.
#[inline]
pub fn min_dihedral_of(points: &[[f64; 3]], t: [u32; 4]) -> f64 {
    dihedral_range(t.map(|v| points[v as usize])).0
}

/// The tetrahedra at each of `n` points (indices into `tets`, ascending).
pub fn tets_at(n: usize, tets: &[[u32; 4]]) -> Vec<Vec<u32>> {
    let mut around = vec![Vec::new(); n];
    for (i, t) in tets.iter().enumerate() {
        for &v in t {
            around[v as usize].push(i as u32);
        }
    }
    around
}

/// A face's corners in increasing order (its key in face maps).
#[inline]
pub fn sorted3(mut f: [u32; 3]) -> [u32; 3] {
    f.sort_unstable();
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    const REF: [[f64; 3]; 4] = [[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]];

    #[test]
    fn faces_are_outward_and_opposite_their_vertex() {
        let c = [0.25; 3];
        for (f, &o) in TET_FACES.iter().zip(&FACE_OPPOSITE) {
            assert!(!f.contains(&o));
            // the centroid is behind every outward face
            assert!(orient(REF[f[0]], REF[f[1]], REF[f[2]], c) < 0.0, "face {f:?}");
        }
        assert_eq!(
            TET_FACES.map(|f| f.to_vec()).to_vec(),
            crate::CellKind::Tet4.faces().iter().map(|f| f.to_vec()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn measures_of_the_regular_and_an_inverted_tetrahedron() {
        let s = 2f64.sqrt();
        let regular = [[1.0, 0.0, -1.0 / s], [-1.0, 0.0, -1.0 / s], [0.0, 1.0, 1.0 / s], [0.0, -1.0, 1.0 / s]];
        let q = scaled_jacobian(regular);
        let flipped = [regular[1], regular[0], regular[2], regular[3]];
        assert!((q.abs() - 1.0).abs() < 1e-12, "{q}");
        assert!(scaled_jacobian(flipped) * q < 0.0, "inverting flips the sign");
        assert!((volume(REF[0], REF[1], REF[2], REF[3]) - 1.0 / 6.0).abs() < 1e-15);
        let at = tets_at(5, &[[0, 1, 2, 3], [1, 2, 3, 4]]);
        assert_eq!((at[0].clone(), at[1].clone(), at[4].clone()), (vec![0], vec![0, 1], vec![1]));
        assert_eq!(dihedral_range([REF[0], REF[0], REF[2], REF[3]]), (0.0, 180.0));
        assert_eq!(sorted3([5, 1, 3]), [1, 3, 5]);
    }
}
