//! The flip machinery of `interior` and `sliver_flips`: a working mesh
//! with a dead flag per tetrahedron and vertex → tetrahedra lists, 2–3 flips and edge
//! removal (3–2 flips are edge removals on rings of three).
//!
//! A face that is a PLC face is never flipped away and an edge of a PLC face is never
//! removed, so the boundary stays exactly as it was; a flip is taken only when every new
//! tetrahedron is positive and the cavity's smallest `measure` rises. Flips run in a fixed
//! order (tetrahedron and face indices): the result is deterministic.

use calcmesh_mesh::tet::{
    opposite_faces as faces, scaled_jacobian_of as q, sorted3, tets_at, volume_of as tet_volume_of,
};
use std::collections::{HashMap, HashSet};

/// The working mesh: tetrahedra with a dead flag and vertex → tetrahedra lists.
pub(super) struct Work<'a> {
    pub(super) points: &'a mut [[f64; 3]],
    pub(super) tets: Vec<[u32; 4]>,
    pub(super) alive: Vec<bool>,
    /// Scaled Jacobian of each tetrahedron at the current positions.
    pub(super) qual: Vec<f64>,
    /// The live tetrahedra around each vertex.
    pub(super) around: Vec<Vec<u32>>,
    pub(super) fixed: Vec<bool>,
    /// PLC triangles (sorted corners) and PLC edges (sorted pair).
    plc_faces: HashSet<[u32; 3]>,
    plc_edges: HashSet<[u32; 2]>,
    /// What the flips raise: the scaled Jacobian (`interior`) or the smallest dihedral
    /// angle (`sliver_flips`); `qual` holds it.
    measure: fn(&[[f64; 3]], [u32; 4]) -> f64,
    /// Flips are tried around tetrahedra whose `measure` is below this.
    below: f64,
    /// When set, a flip must also keep the cavity's smallest scaled Jacobian at least this
    /// fraction of what it was.
    j_keep: Option<f64>,
}

/// How many tetrahedra each face (sorted corners) is in.
pub(super) fn face_counts(tets: &[[u32; 4]]) -> HashMap<[u32; 3], u32> {
    let mut count: HashMap<[u32; 3], u32> = HashMap::new();
    for &t in tets {
        for f in faces(t) {
            *count.entry(sorted3(f)).or_insert(0) += 1;
        }
    }
    count
}

impl<'a> Work<'a> {
    /// The working mesh of `tets`, whose faces `plc_faces` (and their edges) never change.
    pub(super) fn new(
        points: &'a mut [[f64; 3]],
        tets: Vec<[u32; 4]>,
        fixed: Vec<bool>,
        plc_faces: HashSet<[u32; 3]>,
        measure: fn(&[[f64; 3]], [u32; 4]) -> f64,
        below: f64,
        j_keep: Option<f64>,
    ) -> Work<'a> {
        let plc_edges = plc_faces.iter().flat_map(|f| [[f[0], f[1]], [f[0], f[2]], [f[1], f[2]]]).collect();
        let around = tets_at(points.len(), &tets);
        let alive = vec![true; tets.len()];
        let qual = tets.iter().map(|&t| measure(points, t)).collect();
        Work { points, tets, alive, qual, around, fixed, plc_faces, plc_edges, measure, below, j_keep }
    }

    /// The live tetrahedra, in order.
    pub(super) fn live(&self) -> Vec<[u32; 4]> {
        self.tets.iter().zip(&self.alive).filter(|(_, &a)| a).map(|(t, _)| *t).collect()
    }

    /// Whether replacing the tetrahedra `old` by `new` keeps the scaled-Jacobian guard.
    fn keeps_j(&self, old: &[[u32; 4]], new: &[[u32; 4]]) -> bool {
        let Some(k) = self.j_keep else { return true };
        let mn = |ts: &[[u32; 4]]| ts.iter().map(|&t| q(self.points, t)).fold(f64::INFINITY, f64::min);
        mn(new) >= k * mn(old)
    }

    pub(super) fn star(&self, v: u32) -> Vec<u32> {
        self.around[v as usize].iter().copied().filter(|&t| self.alive[t as usize]).collect()
    }

    fn add(&mut self, t: [u32; 4]) -> u32 {
        let id = self.tets.len() as u32;
        self.tets.push(t);
        self.alive.push(true);
        self.qual.push((self.measure)(self.points, t));
        for v in t {
            self.around[v as usize].push(id);
        }
        id
    }

    fn kill(&mut self, id: u32) {
        self.alive[id as usize] = false;
        for v in self.tets[id as usize] {
            self.around[v as usize].retain(|&x| x != id);
        }
    }

    /// Live tetrahedra with face `f` (any order of its corners).
    fn with_face(&self, f: [u32; 3]) -> Vec<u32> {
        self.around[f[0] as usize]
            .iter()
            .copied()
            .filter(|&t| {
                self.alive[t as usize] && self.tets[t as usize].contains(&f[1]) && self.tets[t as usize].contains(&f[2])
            })
            .collect()
    }

    /// Flips `flip` tries at each live tetrahedron below `self.below` (index order, new
    /// tetrahedra included); returns the flips taken.
    pub(super) fn flips(&mut self, flip: fn(&mut Self, usize) -> bool) -> usize {
        let (mut count, mut t) = (0, 0);
        while t < self.tets.len() {
            if self.alive[t] && self.qual[t] < self.below && flip(self, t) {
                count += 1;
            }
            t += 1;
        }
        count
    }

    /// A 2–3 flip at one of tetrahedron `t`'s faces, if one raises the minimum.
    pub(super) fn flip23(&mut self, t: usize) -> bool {
        for (i, f) in faces(self.tets[t]).into_iter().enumerate() {
            let key = sorted3(f);
            if self.plc_faces.contains(&key) {
                continue;
            }
            let other: Vec<u32> = self.with_face(f).into_iter().filter(|&o| o as usize != t).collect();
            let [o] = other[..] else { continue };
            let d = self.tets[t][i];
            let ot = self.tets[o as usize];
            let Some(&e) = ot.iter().find(|u| !key.contains(u)) else { continue };
            // the three new tets around edge d–e, one per edge of f: valid when the segment
            // d–e crosses the inside of f, i.e. when the three have one orientation
            let old_min = self.qual[t].min(self.qual[o as usize]);
            let mut new = [0, 1, 2].map(|j| [f[j], f[(j + 1) % 3], d, e]);
            let vols = new.map(|n| tet_volume_of(self.points, n));
            if vols.iter().all(|&x| x < 0.0) {
                new = new.map(|n| [n[0], n[1], n[3], n[2]]);
            } else if !vols.iter().all(|&x| x > 0.0) {
                continue;
            }
            let new_min = new.iter().map(|&n| (self.measure)(self.points, n)).fold(f64::INFINITY, f64::min);
            if new_min > old_min + 1e-9 && new_min > 0.0 && self.keeps_j(&[self.tets[t], ot], &new) {
                self.kill(t as u32);
                self.kill(o);
                for n in new {
                    self.add(n);
                }
                return true;
            }
        }
        false
    }

    /// A 3–2 flip at one of tetrahedron `t`'s interior edges with three tetrahedra, if one
    /// raises the minimum: [`Work::remove_edge`] on rings of three.
    pub(super) fn flip32(&mut self, t: usize) -> bool {
        self.remove_edge_within(t, 3)
    }

    /// Edge removal at one of tetrahedron `t`'s interior edges whose ring has 3 to
    /// [`MAX_RING`] tetrahedra: the ring is replaced by the triangulation of its polygon,
    /// joined to both ends of the edge, that maximises the smallest `measure` (dynamic
    /// programming over the polygon's triangulations; Shewchuk, "Two discrete optimization
    /// algorithms for the topological improvement of tetrahedral meshes", 2002). Taken when
    /// that minimum rises. The ring's outer faces are faces of the new tetrahedra, so no
    /// face outside the cavity changes.
    pub(super) fn remove_edge(&mut self, t: usize) -> bool {
        self.remove_edge_within(t, MAX_RING)
    }

    /// [`Work::remove_edge`] on rings of 3 to `max_ring` tetrahedra.
    fn remove_edge_within(&mut self, t: usize, max_ring: usize) -> bool {
        let tt = self.tets[t];
        for (i, j) in [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)] {
            let (a, b) = (tt[i], tt[j]);
            if self.plc_edges.contains(&[a.min(b), a.max(b)]) {
                continue;
            }
            let ring: Vec<u32> = self.around[a as usize]
                .iter()
                .copied()
                .filter(|&o| self.alive[o as usize] && self.tets[o as usize].contains(&b))
                .collect();
            if !(3..=max_ring).contains(&ring.len()) {
                continue;
            }
            let Some(poly) = self.ring_polygon(&ring, a, b) else { continue };
            let Some(new) = self.best_ring_triangulation(&ring, &poly, a, b) else { continue };
            let old_tets: Vec<[u32; 4]> = ring.iter().map(|&o| self.tets[o as usize]).collect();
            if !self.keeps_j(&old_tets, &new) {
                continue;
            }
            for &o in &ring {
                self.kill(o);
            }
            for x in new {
                self.add(x);
            }
            return true;
        }
        false
    }

    /// The polygon around edge a–b, in ring order: the corners other than `a` and `b` of
    /// the tetrahedra of `ring`, each joined to the next. `None` when they do not form one
    /// simple cycle.
    fn ring_polygon(&self, ring: &[u32], a: u32, b: u32) -> Option<Vec<u32>> {
        let n = ring.len();
        let mut pairs: Vec<[u32; 2]> = Vec::with_capacity(n);
        for &o in ring {
            let p: Vec<u32> = self.tets[o as usize].into_iter().filter(|&u| u != a && u != b).collect();
            let [x, y] = p[..] else { return None };
            pairs.push([x, y]);
        }
        let mut poly = vec![pairs[0][0], pairs[0][1]];
        let mut used = vec![false; n];
        used[0] = true;
        for step in 1..n {
            let last = *poly.last().expect("non-empty");
            let k = (0..n).find(|&k| !used[k] && pairs[k].contains(&last))?;
            used[k] = true;
            let other = if pairs[k][0] == last { pairs[k][1] } else { pairs[k][0] };
            if step < n - 1 {
                if poly.contains(&other) {
                    return None;
                }
                poly.push(other);
            } else if other != poly[0] {
                return None;
            }
        }
        Some(poly)
    }

    /// The tetrahedra that replace `ring` around edge a–b: the triangulation of its
    /// polygon `p`, joined to both ends of the edge, that maximises the smallest `measure`
    /// (a dynamic programme over the polygon's triangulations). `None` when the ring does
    /// not wind one way round the edge, or that minimum does not rise above the ring's.
    fn best_ring_triangulation(&self, ring: &[u32], p: &[u32], a: u32, b: u32) -> Option<Vec<[u32; 4]>> {
        let n = ring.len();
        let vol = |x: [u32; 4]| tet_volume_of(self.points, x);
        let sigma = vol([a, b, p[0], p[1]]).signum();
        if (0..n).any(|k| vol([a, b, p[k], p[(k + 1) % n]]).signum() != sigma) {
            return None;
        }
        // the two new tetrahedra on polygon triangle (i, k, j), i < k < j, positively
        // oriented, or None when either is not positive
        let pair = |i: usize, k: usize, j: usize| -> Option<[[u32; 4]; 2]> {
            let (ta, tb) = if sigma < 0.0 {
                ([p[i], p[k], p[j], a], [p[i], p[j], p[k], b])
            } else {
                ([p[i], p[j], p[k], a], [p[i], p[k], p[j], b])
            };
            (vol(ta) > 0.0 && vol(tb) > 0.0).then_some([ta, tb])
        };
        // best[i][j]: the best smallest measure over the triangulations of p[i..=j]
        let mut best = vec![vec![f64::INFINITY; n]; n];
        let mut split = vec![vec![usize::MAX; n]; n];
        for len in 2..n {
            for i in 0..n - len {
                let j = i + len;
                best[i][j] = f64::NEG_INFINITY;
                for k in i + 1..j {
                    let Some([ta, tb]) = pair(i, k, j) else { continue };
                    let m = best[i][k]
                        .min(best[k][j])
                        .min((self.measure)(self.points, ta))
                        .min((self.measure)(self.points, tb));
                    if m > best[i][j] {
                        best[i][j] = m;
                        split[i][j] = k;
                    }
                }
            }
        }
        let old_min = ring.iter().map(|&o| self.qual[o as usize]).fold(f64::INFINITY, f64::min);
        if !(best[0][n - 1] > old_min + 1e-9 && best[0][n - 1] > 0.0) {
            return None;
        }
        let mut new = Vec::with_capacity(2 * (n - 2));
        let mut stack = vec![(0, n - 1)];
        while let Some((i, j)) = stack.pop() {
            if j < i + 2 {
                continue;
            }
            let k = split[i][j];
            let pr = pair(i, k, j)?;
            new.extend(pr);
            stack.push((i, k));
            stack.push((k, j));
        }
        Some(new)
    }
}

/// The largest ring [`Work::remove_edge`] replaces (its dynamic programme is cubic in it).
pub(super) const MAX_RING: usize = 7;

#[cfg(test)]
pub(super) mod test_meshes {
    //! Meshes the tests of the flip passes share.
    use super::*;
    use calcmesh_mesh::shapes::icosphere;

    pub(crate) fn volume(points: &[[f64; 3]], tets: &[[u32; 4]]) -> f64 {
        tets.iter().map(|&t| tet_volume_of(points, t)).sum()
    }

    /// Boundary faces (one tetrahedron), sorted corners, sorted.
    pub(crate) fn boundary(tets: &[[u32; 4]]) -> Vec<[u32; 3]> {
        let count = face_counts(tets);
        assert!(count.values().all(|&c| c <= 2), "a face is in more than two tetrahedra");
        let mut b: Vec<[u32; 3]> = count.into_iter().filter(|(_, c)| *c == 1).map(|(f, _)| f).collect();
        b.sort_unstable();
        b
    }

    /// TetGen's quality mesh of a sphere: surface vertices first, Steiner points after.
    pub(crate) fn sphere_mesh() -> (calcmesh_tetgen::TetOutput, calcmesh_mesh::TriSurface) {
        let s = icosphere(2, 2.0, [0.3, -0.2, 0.1]);
        let plc =
            calcmesh_tetgen::Plc { points: s.vertices.clone(), triangles: s.triangles.clone(), ..Default::default() };
        let out = calcmesh_tetgen::tetrahedralize(&plc, &calcmesh_tetgen::Options::new("pYq1.4a0.05")).unwrap();
        assert!(out.points.len() > s.num_vertices() + 20, "the test needs Steiner points");
        (out, s)
    }

    pub(crate) fn positive(points: &[[f64; 3]], t: [u32; 4]) -> [u32; 4] {
        if tet_volume_of(points, t) < 0.0 {
            [t[0], t[2], t[1], t[3]]
        } else {
            t
        }
    }
}
