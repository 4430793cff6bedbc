//! Reference shapes for tests, examples and benchmarks, whose properties are known
//! exactly: closed, outward-oriented triangle surfaces ([`icosphere`]) and structured
//! hexahedral blocks ([`hex_grid`]).

use crate::{CellKind, TriSurface, VolumeMesh};
use std::collections::HashMap;

/// The part name of every cell of [`hex_grid`].
pub const HEX_GRID_PART: &str = "block";

/// A block of `nx × ny × nz` cubic hex8 cells of edge `h`, from the origin along +x, +y, +z:
/// one part ([`HEX_GRID_PART`]), no sets, every cell positively oriented.
///
/// Numbering, `i` fastest (the order of a C array `[k][j][i]`):
///
/// * node `(i, j, k)`, `i ≤ nx`, `j ≤ ny`, `k ≤ nz`, at `(i·h, j·h, k·h)`, has index
///   `i + (nx+1)·(j + (ny+1)·k)` and id index + 1;
/// * cell `(i, j, k)` has index `i + nx·(j + ny·k)` and id index + 1; its nodes are the
///   corners `(i, j, k) + d` in the hex8 order below, `d` one of
///
/// ```text
///        7 ─────── 6        d: 0 (0,0,0)  1 (1,0,0)  2 (1,1,0)  3 (0,1,0)
///       ╱│        ╱│           4 (0,0,1)  5 (1,0,1)  6 (1,1,1)  7 (0,1,1)
///      4 ─────── 5 │
///      │ 3 ──────│─ 2     z
///      │╱        │╱      │ y
///      0 ─────── 1       │╱
///                        └── x
/// ```
///
/// ```
/// use calcmesh_mesh::shapes;
/// let m = shapes::hex_grid(3, 2, 1, 0.5);
/// assert_eq!((m.num_nodes(), m.num_cells()), (4 * 3 * 2, 3 * 2));
/// assert_eq!(m.nodes[4 + 4 * 3], [0.0, 0.5, 0.5]); // node (0, 1, 1)
/// assert_eq!(m.cell(1), [1, 2, 6, 5, 13, 14, 18, 17]);
/// m.validate().unwrap();
/// ```
pub fn hex_grid(nx: usize, ny: usize, nz: usize, h: f64) -> VolumeMesh {
    let mut m = VolumeMesh::new();
    let part = m.part_index(HEX_GRID_PART);
    let nid = |i: usize, j: usize, k: usize| (i + (nx + 1) * (j + (ny + 1) * k)) as u32;
    for k in 0..=nz {
        for j in 0..=ny {
            for i in 0..=nx {
                m.push_node(nid(i, j, k) as u64 + 1, [i as f64 * h, j as f64 * h, k as f64 * h]);
            }
        }
    }
    let mut id = 1;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let c = [
                    nid(i, j, k),
                    nid(i + 1, j, k),
                    nid(i + 1, j + 1, k),
                    nid(i, j + 1, k),
                    nid(i, j, k + 1),
                    nid(i + 1, j, k + 1),
                    nid(i + 1, j + 1, k + 1),
                    nid(i, j + 1, k + 1),
                ];
                m.push_cell(CellKind::Hex8, id, &c, part);
                id += 1;
            }
        }
    }
    m
}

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
    use crate::{quality, topology};

    #[test]
    fn hex_grid_is_numbered_i_fastest_with_positive_unit_cells() {
        let (nx, ny, nz, h) = (4, 3, 2, 0.25);
        let m = hex_grid(nx, ny, nz, h);
        m.validate().unwrap();
        assert_eq!(m.num_nodes(), (nx + 1) * (ny + 1) * (nz + 1));
        assert_eq!(m.num_cells(), nx * ny * nz);
        assert_eq!(m.part_names, [HEX_GRID_PART]);
        assert!(m.element_sets.is_empty() && m.node_sets.is_empty() && m.surfaces.is_empty());
        assert_eq!(m.node_ids, (1..=m.num_nodes() as u64).collect::<Vec<_>>());
        assert_eq!(m.cell_ids, (1..=m.num_cells() as u64).collect::<Vec<_>>());
        let mut n = 0;
        for k in 0..=nz {
            for j in 0..=ny {
                for i in 0..=nx {
                    assert_eq!(m.nodes[n], [i as f64 * h, j as f64 * h, k as f64 * h], "node {n}");
                    n += 1;
                }
            }
        }
        for c in 0..m.num_cells() {
            assert_eq!(m.kinds[c], CellKind::Hex8);
            assert!((quality::cell_min_scaled_jacobian(&m, c) - 1.0).abs() < 1e-12, "cell {c}");
            // its first corner is node (i, j, k) of cell (i, j, k)
            let (i, j, k) = (c % nx, c / nx % ny, c / (nx * ny));
            assert_eq!(m.nodes[m.cell(c)[0] as usize], [i as f64 * h, j as f64 * h, k as f64 * h]);
        }
        let s = topology::boundary_surface(&m, |_| true);
        let v = topology::enclosed_volume(&s);
        assert!((v - (nx * ny * nz) as f64 * h.powi(3)).abs() < 1e-12, "volume {v}");
    }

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
