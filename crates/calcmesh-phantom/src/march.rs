//! Marching tetrahedra on a regular grid: the closed, consistently oriented isosurface
//! `f = 0` of a sampled field (positive inside).
//!
//! Each grid cube is split into the six tetrahedra of the Kuhn (Freudenthal)
//! decomposition around its main diagonal, which every neighbouring cube splits the same
//! way on their common face, so the piecewise-linear level set is a closed 2-manifold
//! wherever the field is negative on the box border and never exactly zero at a sample.
//! Triangle orientation comes from the parity of the tetrahedron's vertex order, not from
//! geometry, so it is consistent even for degenerate triangles.

use calcmesh_mesh::{Affine, TriSurface};
use std::collections::HashMap;

/// Cube corner `c` (bits x=1, y=2, z=4) offset.
#[inline]
fn corner(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// The six Kuhn tetrahedra of a cube as corner indices, each positively oriented.
fn kuhn_tets() -> [[usize; 4]; 6] {
    let perms = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
    let mut out = [[0; 4]; 6];
    for (t, p) in perms.iter().enumerate() {
        let a = 1 << p[0];
        let b = a | (1 << p[1]);
        let mut tet = [0, a, b, 7];
        let pos = |c: usize| corner(c).map(|x| x as f64);
        let (v0, v1, v2, v3) = (pos(tet[0]), pos(tet[1]), pos(tet[2]), pos(tet[3]));
        let u = [v1[0] - v0[0], v1[1] - v0[1], v1[2] - v0[2]];
        let v = [v2[0] - v0[0], v2[1] - v0[1], v2[2] - v0[2]];
        let w = [v3[0] - v0[0], v3[1] - v0[1], v3[2] - v0[2]];
        let det = u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
            + u[2] * (v[0] * w[1] - v[1] * w[0]);
        if det < 0.0 {
            tet.swap(2, 3);
        }
        out[t] = tet;
    }
    out
}

/// Parity of a permutation of 0..4 (true = even).
fn even(p: [usize; 4]) -> bool {
    let mut inv = 0;
    for i in 0..4 {
        for j in i + 1..4 {
            if p[i] > p[j] {
                inv += 1;
            }
        }
    }
    inv % 2 == 0
}

/// Extracts the isosurface `f = 0` (inside `f > 0`) of samples on a grid of `dims`
/// points, x fastest; `affine` maps a sample index to world. Samples on the border
/// should be negative for a closed result. Zero samples are treated as outside.
pub fn march(field: &[f32], dims: [usize; 3], affine: &Affine) -> TriSurface {
    let [nx, ny, nz] = dims;
    assert_eq!(field.len(), nx * ny * nz, "march: field length does not match dims");
    let tets = kuhn_tets();
    let idx = |i: usize, j: usize, k: usize| i + nx * (j + ny * k);
    let mut verts: Vec<[f64; 3]> = Vec::new();
    let mut tris: Vec<[u32; 3]> = Vec::new();
    let mut edge_vertex: HashMap<(u32, u32), u32> = HashMap::new();
    let mut vertex_on = |a: usize, b: usize, verts: &mut Vec<[f64; 3]>| -> u32 {
        let key = if a < b { (a as u32, b as u32) } else { (b as u32, a as u32) };
        *edge_vertex.entry(key).or_insert_with(|| {
            let (fa, fb) = (field[a] as f64, field[b] as f64);
            let t = (fa / (fa - fb)).clamp(0.0, 1.0);
            let pa = [(a % nx) as f64, ((a / nx) % ny) as f64, (a / (nx * ny)) as f64];
            let pb = [(b % nx) as f64, ((b / nx) % ny) as f64, (b / (nx * ny)) as f64];
            let p = [0, 1, 2].map(|c| pa[c] + t * (pb[c] - pa[c]));
            verts.push(affine.apply(p));
            (verts.len() - 1) as u32
        })
    };
    if nx < 2 || ny < 2 || nz < 2 {
        return TriSurface::new(verts, tris);
    }
    for k in 0..nz - 1 {
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let ids: [usize; 8] = std::array::from_fn(|c| {
                    let o = corner(c);
                    idx(i + o[0], j + o[1], k + o[2])
                });
                let inside: [bool; 8] = ids.map(|n| field[n] > 0.0);
                if inside.iter().all(|&b| b) || inside.iter().all(|&b| !b) {
                    continue;
                }
                for tet in &tets {
                    let g = tet.map(|c| ids[c]);
                    let ins = tet.map(|c| inside[c]);
                    let n_in = ins.iter().filter(|&&b| b).count();
                    match n_in {
                        1 | 3 => {
                            // the lone vertex and an even permutation starting with it
                            let lone = (0..4).find(|&q| ins[q] == (n_in == 1)).unwrap();
                            let mut rest: Vec<usize> = (0..4).filter(|&q| q != lone).collect();
                            if !even([lone, rest[0], rest[1], rest[2]]) {
                                rest.swap(1, 2);
                            }
                            let (a, b, c, d) = (g[lone], g[rest[0]], g[rest[1]], g[rest[2]]);
                            let (p, q, r) =
                                (vertex_on(a, b, &mut verts), vertex_on(a, c, &mut verts), vertex_on(a, d, &mut verts));
                            // (e_ab, e_ac, e_ad) faces away from a
                            if n_in == 1 {
                                tris.push([p, q, r]);
                            } else {
                                tris.push([p, r, q]);
                            }
                        }
                        2 => {
                            let mut inn: Vec<usize> = (0..4).filter(|&q| ins[q]).collect();
                            let out: Vec<usize> = (0..4).filter(|&q| !ins[q]).collect();
                            if !even([inn[0], inn[1], out[0], out[1]]) {
                                inn.swap(0, 1);
                            }
                            let (a, b, c, d) = (g[inn[0]], g[inn[1]], g[out[0]], g[out[1]]);
                            let ac = vertex_on(a, c, &mut verts);
                            let ad = vertex_on(a, d, &mut verts);
                            let bd = vertex_on(b, d, &mut verts);
                            let bc = vertex_on(b, c, &mut verts);
                            tris.push([ac, ad, bd]);
                            tris.push([ac, bd, bc]);
                        }
                        _ => {}
                    }
                }
            }
        }
    }
    // drop triangles that collapsed onto a repeated vertex (cannot happen: distinct edges
    // give distinct vertices), keep the arrays as built
    TriSurface::new(verts, tris)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere_field(n: usize, r: f64) -> Vec<f32> {
        let c = (n as f64 - 1.0) / 2.0;
        let mut f = vec![0f32; n * n * n];
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    let d = ((i as f64 - c).powi(2) + (j as f64 - c).powi(2) + (k as f64 - c).powi(2)).sqrt();
                    f[i + n * (j + n * k)] = (r - d) as f32 + 1e-4;
                }
            }
        }
        f
    }

    fn signed_volume(s: &TriSurface) -> f64 {
        s.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|v| s.vertices[v as usize]);
                (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                    + a[2] * (b[0] * c[1] - b[1] * c[0]))
                    / 6.0
            })
            .sum()
    }

    #[test]
    fn sphere_is_closed_manifold_and_outward() {
        let s = march(&sphere_field(16, 5.3), [16, 16, 16], &Affine::IDENTITY);
        // every directed edge appears once and its reverse once
        let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
        for t in &s.triangles {
            for e in 0..3 {
                *directed.entry((t[e], t[(e + 1) % 3])).or_default() += 1;
            }
        }
        for (&(a, b), &n) in &directed {
            assert_eq!(n, 1, "edge {a}-{b} used {n} times in one direction");
            assert_eq!(directed.get(&(b, a)), Some(&1), "edge {a}-{b} has no twin");
        }
        let vol = signed_volume(&s);
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 5.3f64.powi(3);
        assert!(vol > 0.0 && (vol - exact).abs() / exact < 0.05, "volume {vol} vs {exact}");
    }

    #[test]
    fn kuhn_tets_fill_the_cube() {
        let vol: f64 = kuhn_tets()
            .iter()
            .map(|t| {
                let p = t.map(|c| corner(c).map(|x| x as f64));
                let u = [p[1][0] - p[0][0], p[1][1] - p[0][1], p[1][2] - p[0][2]];
                let v = [p[2][0] - p[0][0], p[2][1] - p[0][1], p[2][2] - p[0][2]];
                let w = [p[3][0] - p[0][0], p[3][1] - p[0][1], p[3][2] - p[0][2]];
                (u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
                    + u[2] * (v[0] * w[1] - v[1] * w[0]))
                    / 6.0
            })
            .sum();
        assert!((vol - 1.0).abs() < 1e-12);
    }
}
