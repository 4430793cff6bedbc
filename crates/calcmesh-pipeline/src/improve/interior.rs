//! Flips and smoothing of TetGen's interior, the schedule's first pass (issue 5: mean
//! scaled Jacobian).
//!
//! TetGen's Delaunay refinement bounds the radius–edge ratio and its own optimisation
//! (`O2/7`) only touches tetrahedra whose dihedral angles are out of its bounds, so most of
//! its tetrahedra are left as they were inserted. The interior is free to change — the
//! stitching, the contact and the heart mesh only see the surface — so two local
//! operations improve it (Freitag & Ollivier-Gooch 1997; Klingner & Shewchuk 2007,
//! "Aggressive tetrahedral mesh improvement"):
//!
//! * **Smoothing.** Each free vertex in turn (index order) tries three positions: the
//!   mean of the *ideal apexes* of its star (for every tetrahedron around it, the apex of
//!   the regular tetrahedron on the opposite face), half-way there, and the centroid of
//!   its star's other corners. The best is taken when it raises the star's objective
//!   (below), leaves every tetrahedron of the star positive and does not lower the star's
//!   smallest scaled Jacobian below `min(before, 0.3)`.
//! * **Flips.** Around every tetrahedron with a scaled Jacobian below 0.4: a 2–3 flip
//!   replaces two tetrahedra sharing an interior face by three around the edge joining
//!   their apexes; a 3–2 flip does the reverse for an interior edge with exactly three
//!   tetrahedra. A flip is taken when all new tetrahedra are positive and the smallest
//!   scaled Jacobian of the cavity rises.
//!
//! The objective of a star is `min + mean` of its scaled Jacobians: the minimum keeps
//! slivers from being made, the mean is what the mesh is judged by.
//!
//! # What never changes
//! A vertex is *fixed* when it is one of the PLC's vertices (the calcification surface:
//! heart nodes, contact faces, free surface) or lies on a boundary face of the mesh;
//! fixed vertices keep their coordinates bit for bit. A face that is a boundary face (one
//! tetrahedron) or a PLC triangle is never flipped away and an edge of a PLC triangle is
//! never removed, so the boundary triangles are exactly the ones TetGen produced and the
//! stitching sees the same surface. Operations run in a fixed order (vertex, tetrahedron
//! and face indices) with no randomness: the result is deterministic.

use super::flips::{face_counts, Work};
use calcmesh_mesh::tet::{opposite_faces as faces, scaled_jacobian_of as q, sorted3};
use calcmesh_mesh::vec3::{cross, dot, norm, sub};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;

/// Flips are tried around tetrahedra whose scaled Jacobian is below this (a flip is
/// taken only when it raises the cavity's minimum, so good tetrahedra gain nothing from
/// being tried and trying every face costs more than the rest of the pass).
const FLIP_BELOW: f64 = 0.4;

/// A vertex move may lower the smallest scaled Jacobian of its star only while it stays
/// at least this: the mean may buy a worse tetrahedron, never a sliver.
const MIN_KEEP: f64 = 0.3;

/// What [`improve_interior`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct InteriorStats {
    /// Mean scaled Jacobian before.
    pub mean_before: f64,
    /// Mean scaled Jacobian after.
    pub mean_after: f64,
    /// Smallest scaled Jacobian before.
    pub min_before: f64,
    /// Smallest scaled Jacobian after.
    pub min_after: f64,
    /// Vertex moves taken (a vertex may move in several passes).
    pub moves: usize,
    /// 2–3 flips taken.
    pub flips23: usize,
    /// 3–2 flips taken.
    pub flips32: usize,
    /// Time taken, seconds.
    pub seconds: f64,
}

impl Work<'_> {
    /// Objective of a star at the current positions: (min, sum) of its scaled Jacobians.
    fn score(&self, star: &[u32]) -> (f64, f64) {
        let (mut mn, mut sum) = (f64::INFINITY, 0.0);
        for &t in star {
            let s = q(self.points, self.tets[t as usize]);
            mn = mn.min(s);
            sum += s;
        }
        (mn, sum)
    }

    /// One smoothing sweep over the free vertices; returns the moves taken.
    fn smooth(&mut self) -> usize {
        let mut moves = 0;
        for v in 0..self.points.len() as u32 {
            if self.fixed[v as usize] {
                continue;
            }
            let star = self.star(v);
            if star.is_empty() {
                continue;
            }
            let x = self.points[v as usize];
            let n = star.len() as f64;
            let mn0 = star.iter().map(|&t| self.qual[t as usize]).fold(f64::INFINITY, f64::min);
            let sum0: f64 = star.iter().map(|&t| self.qual[t as usize]).sum();
            let f0 = mn0 + sum0 / n;
            // candidate targets: the centroid of the star's other corners (each counted once
            // per tetrahedron: the Laplacian weighted by the tetrahedra an edge is in) and
            // the mean ideal apex
            let mut lap = [0.0; 3];
            for &t in &star {
                for u in self.tets[t as usize] {
                    if u != v {
                        let p = self.points[u as usize];
                        for k in 0..3 {
                            lap[k] += p[k] / (3.0 * n);
                        }
                    }
                }
            }
            let mut ideal = [0.0; 3];
            for &t in &star {
                let tet = self.tets[t as usize];
                let i = tet.iter().position(|&u| u == v).unwrap_or(0);
                let f = faces(tet)[i];
                let (a, b, c) = (self.points[f[0] as usize], self.points[f[1] as usize], self.points[f[2] as usize]);
                let mut nrm = cross(sub(b, a), sub(c, a));
                // towards the side of the face where the (positive) tet has its corner v
                if dot(nrm, sub(x, a)) < 0.0 {
                    nrm = nrm.map(|x| -x);
                }
                let l = norm(nrm);
                let e = (norm(sub(b, a)) + norm(sub(c, b)) + norm(sub(a, c))) / 3.0;
                let h = if l > 0.0 { e * (2.0f64 / 3.0).sqrt() / l } else { 0.0 };
                for k in 0..3 {
                    ideal[k] += ((a[k] + b[k] + c[k]) / 3.0 + nrm[k] * h) / n;
                }
            }
            let mut best = (f0, x);
            for (target, s) in [(ideal, 1.0), (ideal, 0.5), (lap, 1.0)] {
                let p = [0, 1, 2].map(|k| x[k] + s * (target[k] - x[k]));
                self.points[v as usize] = p;
                let (mn, sum) = self.score(&star);
                let f = mn + sum / n;
                if mn > 0.0 && mn >= mn0.min(MIN_KEEP) && f > best.0 + 1e-12 {
                    best = (f, p);
                }
            }
            self.points[v as usize] = best.1;
            if best.1 != x {
                moves += 1;
                for &t in &star {
                    self.qual[t as usize] = q(self.points, self.tets[t as usize]);
                }
            }
        }
        moves
    }
}

fn stats(points: &[[f64; 3]], tets: &[[u32; 4]]) -> (f64, f64) {
    let (mut mn, mut sum) = (f64::INFINITY, 0.0);
    for &t in tets {
        let s = q(points, t);
        mn = mn.min(s);
        sum += s;
    }
    (mn, if tets.is_empty() { 0.0 } else { sum / tets.len() as f64 })
}

/// Improves the tetrahedra of one solid in place (see the [module docs](self)):
/// `passes` rounds of flips and smoothing. `plc` holds the solid's surface triangles; the
/// first `plc_vertices` points are its vertices. Tetrahedra must be positive; they stay
/// positive.
pub fn improve_interior(
    points: &mut [[f64; 3]],
    tets: &mut Vec<[u32; 4]>,
    plc: &[[u32; 3]],
    plc_vertices: usize,
    passes: usize,
) -> InteriorStats {
    let t0 = std::time::Instant::now();
    let (min_before, mean_before) = stats(points, tets);
    let mut st =
        InteriorStats { mean_before, min_before, mean_after: mean_before, min_after: min_before, ..Default::default() };
    if tets.is_empty() || passes == 0 {
        return st;
    }
    let nv = points.len();
    let mut fixed = vec![false; nv];
    fixed[..plc_vertices.min(nv)].iter_mut().for_each(|f| *f = true);
    let face_count = face_counts(tets);
    for (f, &c) in &face_count {
        if c == 1 {
            for v in f {
                fixed[*v as usize] = true;
            }
        }
    }
    let mut plc_faces: HashSet<[u32; 3]> = plc.iter().map(|&f| sorted3(f)).collect();
    plc_faces.extend(face_count.iter().filter(|(_, &c)| c == 1).map(|(f, _)| *f));
    let mut w = Work::new(points, std::mem::take(tets), fixed, plc_faces, q, FLIP_BELOW, None);
    for _ in 0..passes {
        let f23 = w.flips(Work::flip23);
        let f32 = w.flips(Work::flip32);
        let m = w.smooth();
        st.flips23 += f23;
        st.flips32 += f32;
        st.moves += m;
        if f23 + f32 + m == 0 {
            break;
        }
    }
    *tets = w.live();
    let (min_after, mean_after) = stats(w.points, tets);
    st.min_after = min_after;
    st.mean_after = mean_after;
    st.seconds = t0.elapsed().as_secs_f64();
    st
}

#[cfg(test)]
mod tests {
    use super::super::flips::test_meshes::{boundary, sphere_mesh, volume};
    use super::*;
    use calcmesh_mesh::tet::volume_of as tet_volume_of;

    #[test]
    fn improvement_keeps_the_surface_and_volume_and_raises_the_mean() {
        let (out, s) = sphere_mesh();
        let (mut points, mut tets) = (out.points.clone(), out.tets.clone());
        let before_boundary = boundary(&tets);
        let st = improve_interior(&mut points, &mut tets, &s.triangles, s.num_vertices(), 2);
        // the surface: vertices bit for bit, the same boundary triangles
        assert_eq!(points[..s.num_vertices()], out.points[..s.num_vertices()]);
        assert_eq!(boundary(&tets), before_boundary);
        for (i, (a, b)) in points.iter().zip(&out.points).enumerate() {
            if before_boundary.iter().any(|f| f.contains(&(i as u32))) {
                assert_eq!(a, b, "boundary vertex {i} moved");
            }
        }
        // a valid positive tetrahedralisation of the same solid
        assert!(tets.iter().all(|&t| tet_volume_of(&points, t) > 0.0));
        let (v0, v1) = (volume(&out.points, &out.tets), volume(&points, &tets));
        assert!((v0 - v1).abs() < 1e-9 * v0, "volume {v0} became {v1}");
        // quality
        assert!(st.moves > 0, "{st:?}");
        assert!(st.mean_after > st.mean_before + 0.01, "{st:?}");
        assert!(st.min_after >= st.min_before.min(MIN_KEEP), "{st:?}");
        let (mn, mean) = stats(&points, &tets);
        assert_eq!((mn, mean), (st.min_after, st.mean_after));
    }

    #[test]
    fn improvement_is_deterministic_and_zero_passes_change_nothing() {
        let (out, s) = sphere_mesh();
        let run = |passes| {
            let (mut p, mut t) = (out.points.clone(), out.tets.clone());
            improve_interior(&mut p, &mut t, &s.triangles, s.num_vertices(), passes);
            (p, t)
        };
        assert_eq!(run(2), run(2));
        assert_eq!(run(0), (out.points.clone(), out.tets.clone()));
    }

    /// Equilateral triangle x, y, z of circumradius 1 in z = 0 and apexes d = (0, 0, a),
    /// e = (0, 0, −b).
    fn bipyramid(a: f64, b: f64) -> Vec<[f64; 3]> {
        let mut p: Vec<[f64; 3]> = (0..3)
            .map(|k| {
                let a = k as f64 * 2.0 * std::f64::consts::PI / 3.0;
                [a.cos(), a.sin(), 0.0]
            })
            .collect();
        p.push([0.0, 0.0, a]);
        p.push([0.0, 0.0, -b]);
        p
    }

    fn positive(points: &[[f64; 3]], t: [u32; 4]) -> [u32; 4] {
        if tet_volume_of(points, t) < 0.0 {
            [t[0], t[2], t[1], t[3]]
        } else {
            t
        }
    }

    fn two_tets(p: &[[f64; 3]]) -> Vec<[u32; 4]> {
        vec![positive(p, [0, 1, 2, 3]), positive(p, [0, 1, 2, 4])]
    }

    fn three_tets(p: &[[f64; 3]]) -> Vec<[u32; 4]> {
        vec![positive(p, [0, 1, 3, 4]), positive(p, [1, 2, 3, 4]), positive(p, [2, 0, 3, 4])]
    }

    fn min_q(p: &[[f64; 3]], t: &[[u32; 4]]) -> f64 {
        stats(p, t).0
    }

    #[test]
    fn three_two_flip_removes_a_long_interior_edge() {
        // tall apexes: two near-regular tets beat three needles around d–e
        let mut p = bipyramid(2.0, 2.0);
        let mut t = three_tets(&p);
        assert!(min_q(&p, &two_tets(&p)) > min_q(&p, &t) + 0.1, "set-up");
        let v0 = volume(&p, &t);
        let st = improve_interior(&mut p, &mut t, &[], 5, 1);
        assert_eq!((st.flips32, st.flips23, t.len()), (1, 0, 2), "{st:?}");
        assert!((volume(&p, &t) - v0).abs() < 1e-12);
        assert!(st.min_after > st.min_before);
    }

    #[test]
    fn two_three_flip_splits_a_flat_pair() {
        // one apex just above a wide face: three tets around d–e beat the flat one
        let mut p = bipyramid(0.1, 1.0);
        let mut t = two_tets(&p);
        assert!(min_q(&p, &three_tets(&p)) > min_q(&p, &t) + 0.1, "set-up");
        let st = improve_interior(&mut p, &mut t, &[], 5, 1);
        assert_eq!((st.flips23, t.len()), (1, 3), "{st:?}");
        assert!(st.min_after > st.min_before);
    }

    #[test]
    fn plc_faces_and_edges_are_never_flipped_away() {
        // the same flat pair, but its shared face is a PLC triangle: it must stay
        let mut p = bipyramid(0.1, 1.0);
        let mut t = two_tets(&p);
        let st = improve_interior(&mut p, &mut t, &[[0, 1, 2]], 5, 1);
        assert_eq!((st.flips23, t.len()), (0, 2), "{st:?}");
        // three needles whose edge d–e is a PLC edge
        let mut p = bipyramid(2.0, 2.0);
        let mut t = three_tets(&p);
        let st = improve_interior(&mut p, &mut t, &[[3, 4, 0]], 5, 1);
        assert_eq!((st.flips32, t.len()), (0, 3), "{st:?}");
    }

    #[test]
    fn a_free_vertex_moves_to_a_better_place_and_fixed_ones_stay() {
        // a cube's corners (fixed) and one free centre vertex pushed near a face: the
        // smoothing brings it back towards the centre
        let mut p: Vec<[f64; 3]> =
            (0..8).map(|i| [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64]).collect();
        p.push([0.5, 0.5, 0.12]);
        let c = 8u32;
        // the cube's 12 boundary triangles, each coned to the centre
        let quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]];
        let mut t = Vec::new();
        for q in quads {
            for tri in [[q[0], q[1], q[2]], [q[0], q[2], q[3]]] {
                t.push(positive(&p, [tri[0], tri[1], tri[2], c]));
            }
        }
        assert!(t.iter().all(|&x| tet_volume_of(&p, x) > 0.0));
        let corners = p[..8].to_vec();
        let st = improve_interior(&mut p, &mut t, &[], 8, 2);
        assert_eq!(p[..8], corners[..]);
        assert!(st.moves > 0 && p[8][2] > 0.3, "centre at {:?}, {st:?}", p[8]);
        assert!(st.min_after > st.min_before);
    }
}
