//! Test geometry: subdivided cubes, icospheres, and checks on TetGen output.
#![allow(dead_code)]

use std::collections::{BTreeSet, HashMap};

use calcmesh_tetgen::{Plc, TetOutput};

/// A closed triangle surface.
#[derive(Clone, Debug, Default)]
pub struct Surface {
    pub points: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

impl Surface {
    /// Appends `other`, renumbering its vertices.
    pub fn append(&mut self, other: &Surface) {
        let off = self.points.len() as u32;
        self.points.extend_from_slice(&other.points);
        self.triangles.extend(other.triangles.iter().map(|t| t.map(|v| v + off)));
    }

    pub fn plc(&self) -> Plc {
        Plc { points: self.points.clone(), triangles: self.triangles.clone(), ..Plc::default() }
    }
}

/// The surface of the box `[lo, hi]^3`, each face split into `n × n` squares (two triangles
/// each), oriented outward.
pub fn grid_cube(lo: f64, hi: f64, n: usize) -> Surface {
    let mut s = Surface::default();
    let mut index: HashMap<[usize; 3], u32> = HashMap::new();
    let coord = |i: usize| lo + (hi - lo) * i as f64 / n as f64;
    let mut vertex = |s: &mut Surface, g: [usize; 3]| {
        *index.entry(g).or_insert_with(|| {
            s.points.push(g.map(coord));
            (s.points.len() - 1) as u32
        })
    };
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        for side in [0, n] {
            for a in 0..n {
                for b in 0..n {
                    let g = |da: usize, db: usize| {
                        let mut g = [0; 3];
                        g[axis] = side;
                        g[u] = a + da;
                        g[v] = b + db;
                        g
                    };
                    let q = [
                        vertex(&mut s, g(0, 0)),
                        vertex(&mut s, g(1, 0)),
                        vertex(&mut s, g(1, 1)),
                        vertex(&mut s, g(0, 1)),
                    ];
                    // (u, v, axis) is right-handed: counter-clockwise in (u, v) faces +axis.
                    if side == n {
                        s.triangles.push([q[0], q[1], q[2]]);
                        s.triangles.push([q[0], q[2], q[3]]);
                    } else {
                        s.triangles.push([q[0], q[2], q[1]]);
                        s.triangles.push([q[0], q[3], q[2]]);
                    }
                }
            }
        }
    }
    s
}

/// An icosphere: the icosahedron subdivided `level` times, on the sphere
/// ([`calcmesh_mesh::shapes::icosphere`]).
pub fn icosphere(level: usize, radius: f64, center: [f64; 3]) -> Surface {
    let s = calcmesh_mesh::shapes::icosphere(level, radius, center);
    Surface { points: s.vertices, triangles: s.triangles }
}

/// Signed volume, calcmesh's convention.
pub fn volume(out: &TetOutput, t: [u32; 4]) -> f64 {
    let p = t.map(|v| out.points[v as usize]);
    calcmesh_mesh::quality::tet_volume(p[0], p[1], p[2], p[3])
}

pub fn total_volume(out: &TetOutput) -> f64 {
    out.tets.iter().map(|&t| volume(out, t)).sum()
}

pub fn sorted(t: [u32; 3]) -> [u32; 3] {
    let mut t = t;
    t.sort_unstable();
    t
}

pub fn triangle_set(tris: &[[u32; 3]]) -> BTreeSet<[u32; 3]> {
    tris.iter().map(|&t| sorted(t)).collect()
}
