//! Marching tetrahedra: the case table of a positive tetrahedron, the Kuhn subdivision of
//! a grid cube, and the isosurface of a grid (the surface DMTet marches on its own mesh,
//! and that the background stage's offset surface and the pipeline's metrics take of a
//! voxel grid).

use crate::vec3::{dot, sub};
use crate::volume::Scalar;
use crate::{TriSurface, Volume};
use rayon::prelude::*;
use std::collections::HashMap;

/// Marching-tetrahedra case table for a positively oriented tetrahedron `(v0, v1, v2, v3)`.
///
/// Index: the inside mask, bit `i` set when `SDF(v_i) > 0`. Entry: the crossed edges as
/// `[outside, inside]` local vertex pairs, in cyclic order around the polygon (a triangle
/// for 1 or 3 inside vertices, a quad for 2), oriented so that the polygon's right-hand
/// normal points from the inside vertices to the outside ones. A quad is split along its
/// shorter diagonal at run time.
pub const TET_CASES: [&[[u8; 2]]; 16] = [
    &[],                               // 0000
    &[[1, 0], [2, 0], [3, 0]],         // 0001
    &[[3, 1], [2, 1], [0, 1]],         // 0010
    &[[3, 0], [3, 1], [2, 1], [2, 0]], // 0011
    &[[0, 2], [1, 2], [3, 2]],         // 0100
    &[[1, 0], [1, 2], [3, 2], [3, 0]], // 0101
    &[[3, 1], [3, 2], [0, 2], [0, 1]], // 0110
    &[[3, 0], [3, 1], [3, 2]],         // 0111
    &[[2, 3], [1, 3], [0, 3]],         // 1000
    &[[2, 0], [2, 3], [1, 3], [1, 0]], // 1001
    &[[0, 1], [0, 3], [2, 3], [2, 1]], // 1010
    &[[2, 3], [2, 1], [2, 0]],         // 1011
    &[[1, 2], [1, 3], [0, 3], [0, 2]], // 1100
    &[[1, 0], [1, 2], [1, 3]],         // 1101
    &[[0, 3], [0, 2], [0, 1]],         // 1110
    &[],                               // 1111
];

/// The six tetrahedra of the Kuhn (Freudenthal) subdivision of a grid cube, positively
/// oriented in index space. Corner code `c = dx + 2·dy + 4·dz`; every tetrahedron runs
/// from corner 0 to corner 7 along one monotone path, so neighbouring cubes split their
/// shared faces along the same diagonal (from the face's lowest corner).
pub const KUHN_TETS: [[u8; 4]; 6] =
    [[0, 1, 3, 7], [0, 5, 1, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 6, 4, 7]];

/// The 14 lattice neighbours of a node in the Kuhn subdivision (the edges of
/// [`KUHN_TETS`] through it).
pub const KUHN_NEIGHBOURS: [[i64; 3]; 14] = [
    [1, 0, 0],
    [-1, 0, 0],
    [0, 1, 0],
    [0, -1, 0],
    [0, 0, 1],
    [0, 0, -1],
    [1, 1, 0],
    [-1, -1, 0],
    [1, 0, 1],
    [-1, 0, -1],
    [0, 1, 1],
    [0, -1, -1],
    [1, 1, 1],
    [-1, -1, -1],
];

/// Marching tetrahedra on a regular grid (Kuhn subdivision, [`KUHN_TETS`]): the closed
/// surface `{ value = level }` of `v`, oriented outward from `{ value > level }`, in world
/// coordinates. Grid nodes outside the volume do not exist, so a region touching the grid
/// border is open there: callers pad the grid. Values equal to `level` count as outside.
pub fn grid_isosurface<T: Scalar>(v: &Volume<T>, level: f64) -> TriSurface {
    let d = v.dims;
    let mut s = TriSurface::default();
    if d.iter().any(|&x| x < 2) {
        return s;
    }
    let inside: Vec<bool> = v.data.par_iter().map(|x| x.to_f64() > level).collect();
    // only cubes around inside nodes can be crossed
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    for (i, &b) in inside.iter().enumerate() {
        if b {
            let p = v.ijk(i);
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
    }
    if lo[0] == usize::MAX {
        return s;
    }
    let lo = lo.map(|x| x.saturating_sub(1));
    let hi = [0, 1, 2].map(|a| (hi[a] + 1).min(d[a] - 2));
    let mut map: HashMap<u64, u32> = HashMap::new();
    let mirrored = v.affine().determinant() < 0.0;
    let corner = |i: usize, j: usize, k: usize, c: u8| -> usize {
        v.index(i + (c & 1) as usize, j + ((c >> 1) & 1) as usize, k + ((c >> 2) & 1) as usize)
    };
    for k in lo[2]..=hi[2] {
        for j in lo[1]..=hi[1] {
            for i in lo[0]..=hi[0] {
                let idx: [usize; 8] = std::array::from_fn(|c| corner(i, j, k, c as u8));
                let n_in = idx.iter().filter(|&&x| inside[x]).count();
                if n_in == 0 || n_in == 8 {
                    continue;
                }
                for kt in &KUHN_TETS {
                    let t = kt.map(|c| idx[c as usize]);
                    let mut mask = 0usize;
                    for (a, &g) in t.iter().enumerate() {
                        if inside[g] {
                            mask |= 1 << a;
                        }
                    }
                    let case = TET_CASES[mask];
                    if case.is_empty() {
                        continue;
                    }
                    let mut poly = [0u32; 4];
                    for (e, pe) in case.iter().zip(poly.iter_mut()) {
                        let (o, inn) = (t[e[0] as usize], t[e[1] as usize]);
                        let key = ((o.min(inn) as u64) << 32) | o.max(inn) as u64;
                        *pe = *map.entry(key).or_insert_with(|| {
                            let (vo, vi) = (v.data[o].to_f64(), v.data[inn].to_f64());
                            let f = ((level - vo) / (vi - vo)).clamp(0.0, 1.0);
                            let po = v.ijk(o).map(|x| x as f64);
                            let pi = v.ijk(inn).map(|x| x as f64);
                            let q = [0, 1, 2].map(|a| po[a] + f * (pi[a] - po[a]));
                            s.vertices.push(v.voxel_to_world(q));
                            (s.vertices.len() - 1) as u32
                        });
                    }
                    if case.len() == 3 {
                        s.triangles.push([poly[0], poly[1], poly[2]]);
                    } else {
                        let dd = |a: u32, b: u32| {
                            let x = sub(s.vertices[a as usize], s.vertices[b as usize]);
                            dot(x, x)
                        };
                        if dd(poly[0], poly[2]) <= dd(poly[1], poly[3]) {
                            s.triangles.push([poly[0], poly[1], poly[2]]);
                            s.triangles.push([poly[0], poly[2], poly[3]]);
                        } else {
                            s.triangles.push([poly[0], poly[1], poly[3]]);
                            s.triangles.push([poly[1], poly[2], poly[3]]);
                        }
                    }
                }
            }
        }
    }
    if mirrored {
        for t in s.triangles.iter_mut() {
            t.swap(1, 2);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vec3::{cross, norm};
    use crate::{topology, Affine};

    fn reference_tet() -> [[f64; 3]; 4] {
        [[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]]
    }

    #[test]
    fn case_table_polygons_are_cycles_pointing_from_inside_to_outside() {
        let v = reference_tet();
        for (mask, case) in TET_CASES.iter().enumerate() {
            let n_in = (0..4).filter(|k| mask >> k & 1 == 1).count();
            let expected = match n_in {
                0 | 4 => 0,
                2 => 4,
                _ => 3,
            };
            assert_eq!(case.len(), expected, "case {mask:04b}");
            if case.is_empty() {
                continue;
            }
            // every edge crosses from outside to inside, each crossed edge once
            let mut crossed = 0;
            for o in 0..4u8 {
                for i in 0..4u8 {
                    if mask >> o & 1 == 0 && mask >> i & 1 == 1 {
                        crossed += 1;
                        assert!(case.contains(&[o, i]), "case {mask:04b} misses edge {o}-{i}");
                    }
                }
            }
            assert_eq!(crossed, case.len());
            // consecutive edges share a node (a cycle around the polygon)
            for k in 0..case.len() {
                let (a, b) = (case[k], case[(k + 1) % case.len()]);
                assert!(a[0] == b[0] || a[1] == b[1], "case {mask:04b} not cyclic");
            }
            // the normal (area vector of the polygon through the edge midpoints) points
            // from the inside vertices' centroid to the outside ones'
            let mid = |e: [u8; 2]| [0, 1, 2].map(|a| 0.5 * (v[e[0] as usize][a] + v[e[1] as usize][a]));
            let mut nrm = [0.0; 3];
            for k in 0..case.len() {
                let c = cross(mid(case[k]), mid(case[(k + 1) % case.len()]));
                for a in 0..3 {
                    nrm[a] += c[a];
                }
            }
            let cen = |inside: bool| {
                let sel: Vec<usize> = (0..4).filter(|&k| (mask >> k & 1 == 1) == inside).collect();
                [0, 1, 2].map(|a| sel.iter().map(|&k| v[k][a]).sum::<f64>() / sel.len() as f64)
            };
            assert!(dot(nrm, sub(cen(false), cen(true))) > 0.0, "case {mask:04b} points inward");
        }
    }

    #[test]
    fn kuhn_tets_are_positive_and_tile_the_cube() {
        let pos = |c: u8| [(c & 1) as f64, ((c >> 1) & 1) as f64, ((c >> 2) & 1) as f64];
        let mut vol = 0.0;
        for t in &KUHN_TETS {
            let v = crate::tet::volume(pos(t[0]), pos(t[1]), pos(t[2]), pos(t[3]));
            assert!(v > 0.0, "{t:?}");
            vol += v;
        }
        assert!((vol - 1.0).abs() < 1e-12);
    }

    #[test]
    fn grid_isosurface_of_a_ball_is_a_closed_manifold_of_the_right_volume() {
        let aff = Affine::scaling([0.5, 0.5, 0.5]);
        let v = Volume::from_fn([24, 24, 24], aff, |i, j, k| {
            let p = [i as f64 * 0.5 - 5.75, j as f64 * 0.5 - 5.75, k as f64 * 0.5 - 5.75];
            (4.0 - norm(p)) as f32
        });
        let s = grid_isosurface(&v, 0.0);
        let r = topology::check_surface(&s);
        assert!(r.is_closed_manifold(), "{r}");
        let vol = topology::enclosed_volume(&s);
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 64.0;
        assert!((vol - exact).abs() / exact < 0.03, "{vol} vs {exact}");
        // mirrored affine keeps the orientation outward
        let m = Affine::from_parts([[-0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5]], [0.0; 3]);
        let vm = Volume::from_data(v.dims, m, v.data.clone()).unwrap();
        assert!(topology::enclosed_volume(&grid_isosurface(&vm, 0.0)) > 0.0);
    }
}
