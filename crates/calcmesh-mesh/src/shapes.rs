//! Reference shapes for tests, examples and benchmarks: closed, outward-oriented triangle
//! surfaces whose properties are known exactly.

use crate::TriSurface;
use std::collections::HashMap;

/// The icosahedron subdivided `level` times (each triangle into four by its edge
/// midpoints, every new point projected onto the sphere), of radius `radius` around
/// `center`: `10·4^level + 2` vertices, `20·4^level` triangles, closed, edge-manifold and
/// oriented outward. Deterministic: vertices are numbered in creation order.
///
/// ```
/// use calcmesh_mesh::{shapes, topology};
/// let s = shapes::icosphere(2, 1.5, [1.0, 0.0, 0.0]);
/// assert_eq!((s.num_vertices(), s.num_triangles()), (162, 320));
/// let v = topology::enclosed_volume(&s);
/// assert!(v > 0.0 && v < 4.0 / 3.0 * std::f64::consts::PI * 1.5f64.powi(3));
/// ```
pub fn icosphere(level: usize, radius: f64, center: [f64; 3]) -> TriSurface {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let unit = |p: [f64; 3]| {
        let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        p.map(|x| x / l)
    };
    let mut v: Vec<[f64; 3]> = [
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ]
    .into_iter()
    .map(unit)
    .collect();
    let mut f: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..level {
        let mut mid: HashMap<(u32, u32), u32> = HashMap::new();
        let mut nf = Vec::with_capacity(f.len() * 4);
        for tri in &f {
            let mut m = [0u32; 3];
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                m[k] = *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                    let (pa, pb) = (v[a as usize], v[b as usize]);
                    v.push(unit([0, 1, 2].map(|i| 0.5 * (pa[i] + pb[i]))));
                    (v.len() - 1) as u32
                });
            }
            nf.extend([[tri[0], m[0], m[2]], [tri[1], m[1], m[0]], [tri[2], m[2], m[1]], [m[0], m[1], m[2]]]);
        }
        f = nf;
    }
    let v = v.into_iter().map(|p| [0, 1, 2].map(|i| center[i] + radius * p[i])).collect();
    TriSurface::new(v, f)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::topology;

    #[test]
    fn icosphere_is_closed_oriented_and_on_its_sphere() {
        for level in 0..4 {
            let (r, c) = (2.5, [1.0, -2.0, 0.5]);
            let s = icosphere(level, r, c);
            assert_eq!(s.num_vertices(), 10 * 4usize.pow(level as u32) + 2);
            assert_eq!(s.num_triangles(), 20 * 4usize.pow(level as u32));
            let rep = topology::check_surface(&s);
            assert!(rep.closed && rep.oriented && rep.edge_manifold, "level {level}: {rep:?}");
            assert!(rep.enclosed_volume > 0.0, "level {level}: inward");
            for p in &s.vertices {
                let d = ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt();
                assert!((d - r).abs() < 1e-12, "level {level}: a vertex off the sphere ({d})");
            }
        }
    }
}
