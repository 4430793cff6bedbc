//! Quality improvement of one solid's TetGen mesh, after TetGen and before stitching
//! (issue 5: mean scaled Jacobian, minimum dihedral angle).
//!
//! TetGen's Delaunay refinement bounds the radius–edge ratio and its own optimisation
//! (`O2/7`) only touches tetrahedra whose dihedral angles are out of its bounds, so
//! most of its tetrahedra are left as they were inserted: on 12 phantoms those whose four
//! corners are Steiner points have a mean scaled Jacobian of 0.60, those with a heart
//! node and three Steiner points 0.35 (`examples/diag_quality.rs`). The interior is
//! free to change — the stitching, the contact and the heart mesh only see the surface —
//! so two local operations improve it (Freitag & Ollivier-Gooch 1997; Klingner &
//! Shewchuk 2007, "Aggressive tetrahedral mesh improvement"):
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
//! Measured on 6 phantoms (`examples/diag_quality.rs`, `DIAG_IMP`): the mean scaled
//! Jacobian per case rose from 0.496 to 0.544, and that of the tetrahedra whose corners
//! are all Steiner points from 0.60 to 0.68; 4 or 8 rounds gave the same, and five
//! candidate positions with flips up to 0.6 added 0.003 on 9 phantoms for 15 % more time.
//! Tetrahedra with a corner on the heart gain little: their
//! fixed corners decide their shape.
//!
//! The objective of a star is `min + mean` of its scaled Jacobians: the minimum keeps
//! slivers from being made, the mean is what the mesh is judged by.
//!
//! # After nudging
//! [`flip_slivers`] runs the same two flips, with edge removal for rings of up to
//! [`MAX_RING`] tetrahedra, around the tetrahedra whose smallest *dihedral angle* is
//! still below a bound once peeling and nudging are done ([`crate::nudge`] can move only
//! a sliver's free corners; a sliver whose four corners are heart nodes it cannot touch).
//! A flip is taken when it raises the cavity's smallest dihedral angle and keeps its
//! smallest scaled Jacobian within [`crate::nudge::J_KEEP`] of what it was. On the
//! eval-mesh phantom mild-20 this took the worst tetrahedron, 3.03° with four heart-node
//! corners, out by an edge removal (a ring of four); a second nudging round then took the
//! solid's minimum to 9.7°.
//!
//! # What never changes
//! A vertex is *fixed* when it is one of the PLC's vertices (the calcification surface:
//! heart nodes, contact faces, free surface) or lies on a boundary face of the mesh;
//! fixed vertices keep their coordinates bit for bit. A face that is a boundary face (one
//! tetrahedron) or a PLC triangle is never flipped away and an edge of a PLC triangle is
//! never removed, so the boundary triangles are exactly the ones TetGen produced and the
//! stitching sees the same surface. Operations run in a fixed order (vertex, tetrahedron
//! and face indices) with no randomness: the result is deterministic.

use calcmesh_mesh::tet::{
    opposite_faces as faces, scaled_jacobian_of as q, sorted3, tets_at, volume_of as tet_volume_of,
};
use calcmesh_mesh::vec3::{cross, dot, norm, sub};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};

/// Flips are tried around tetrahedra whose scaled Jacobian is below this (a flip is
/// taken only when it raises the cavity's minimum, so good tetrahedra gain nothing from
/// being tried and trying every face costs more than the rest of the pass).
const FLIP_BELOW: f64 = 0.4;

/// A vertex move may lower the smallest scaled Jacobian of its star only while it stays
/// at least this: the mean may buy a worse tetrahedron, never a sliver.
const MIN_KEEP: f64 = 0.3;

/// What [`improve`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ImproveStats {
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

/// The working mesh: tetrahedra with a dead flag and vertex → tetrahedra lists.
struct Work<'a> {
    points: &'a mut [[f64; 3]],
    tets: Vec<[u32; 4]>,
    alive: Vec<bool>,
    /// Scaled Jacobian of each tetrahedron at the current positions.
    qual: Vec<f64>,
    /// The live tetrahedra around each vertex.
    around: Vec<Vec<u32>>,
    fixed: Vec<bool>,
    /// PLC triangles (sorted corners) and PLC edges (sorted pair).
    plc_faces: HashSet<[u32; 3]>,
    plc_edges: HashSet<[u32; 2]>,
    /// What the flips raise: the scaled Jacobian ([`improve`]) or the smallest dihedral
    /// angle ([`flip_slivers`]); `qual` holds it.
    measure: fn(&[[f64; 3]], [u32; 4]) -> f64,
    /// Flips are tried around tetrahedra whose `measure` is below this.
    below: f64,
    /// When set, a flip must also keep the cavity's smallest scaled Jacobian at least this
    /// fraction of what it was.
    j_keep: Option<f64>,
}

/// How many tetrahedra each face (sorted corners) is in.
fn face_counts(tets: &[[u32; 4]]) -> HashMap<[u32; 3], u32> {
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
    fn new(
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
    fn live(&self) -> Vec<[u32; 4]> {
        self.tets.iter().zip(&self.alive).filter(|(_, &a)| a).map(|(t, _)| *t).collect()
    }

    /// Whether replacing the tetrahedra `old` by `new` keeps the scaled-Jacobian guard.
    fn keeps_j(&self, old: &[[u32; 4]], new: &[[u32; 4]]) -> bool {
        let Some(k) = self.j_keep else { return true };
        let mn = |ts: &[[u32; 4]]| ts.iter().map(|&t| q(self.points, t)).fold(f64::INFINITY, f64::min);
        mn(new) >= k * mn(old)
    }

    fn star(&self, v: u32) -> Vec<u32> {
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

    /// Flips `flip` tries at each live tetrahedron below `self.below` (index order, new
    /// tetrahedra included); returns the flips taken.
    fn flips(&mut self, flip: fn(&mut Self, usize) -> bool) -> usize {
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
    fn flip23(&mut self, t: usize) -> bool {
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
    fn flip32(&mut self, t: usize) -> bool {
        self.remove_edge_within(t, 3)
    }

    /// Edge removal at one of tetrahedron `t`'s interior edges whose ring has 3 to
    /// [`MAX_RING`] tetrahedra: the ring is replaced by the triangulation of its polygon,
    /// joined to both ends of the edge, that maximises the smallest `measure` (dynamic
    /// programming over the polygon's triangulations; Shewchuk, "Two discrete optimization
    /// algorithms for the topological improvement of tetrahedral meshes", 2002). Taken when
    /// that minimum rises. The ring's outer faces are faces of the new tetrahedra, so no
    /// face outside the cavity changes.
    fn remove_edge(&mut self, t: usize) -> bool {
        self.remove_edge_within(t, MAX_RING)
    }

    /// [`Work::remove_edge`] on rings of 3 to `max_ring` tetrahedra.
    fn remove_edge_within(&mut self, t: usize, max_ring: usize) -> bool {
        let tt = self.tets[t];
        'edges: for (i, j) in [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)] {
            let (a, b) = (tt[i], tt[j]);
            if self.plc_edges.contains(&[a.min(b), a.max(b)]) {
                continue;
            }
            let ring: Vec<u32> = self.around[a as usize]
                .iter()
                .copied()
                .filter(|&o| self.alive[o as usize] && self.tets[o as usize].contains(&b))
                .collect();
            let n = ring.len();
            if !(3..=max_ring).contains(&n) {
                continue;
            }
            let mut pairs: Vec<[u32; 2]> = Vec::with_capacity(n);
            for &o in &ring {
                let p: Vec<u32> = self.tets[o as usize].into_iter().filter(|&u| u != a && u != b).collect();
                let [x, y] = p[..] else { continue 'edges };
                pairs.push([x, y]);
            }
            // the polygon around a–b, in ring order
            let mut poly = vec![pairs[0][0], pairs[0][1]];
            let mut used = vec![false; n];
            used[0] = true;
            for step in 1..n {
                let last = *poly.last().expect("non-empty");
                let Some(k) = (0..n).find(|&k| !used[k] && pairs[k].contains(&last)) else { continue 'edges };
                used[k] = true;
                let other = if pairs[k][0] == last { pairs[k][1] } else { pairs[k][0] };
                if step < n - 1 {
                    if poly.contains(&other) {
                        continue 'edges;
                    }
                    poly.push(other);
                } else if other != poly[0] {
                    continue 'edges;
                }
            }
            let p = &poly;
            let vol = |x: [u32; 4]| tet_volume_of(self.points, x);
            let sigma = vol([a, b, p[0], p[1]]).signum();
            if (0..n).any(|k| vol([a, b, p[k], p[(k + 1) % n]]).signum() != sigma) {
                continue;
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
                continue;
            }
            let mut new = Vec::with_capacity(2 * (n - 2));
            let mut stack = vec![(0, n - 1)];
            while let Some((i, j)) = stack.pop() {
                if j < i + 2 {
                    continue;
                }
                let k = split[i][j];
                let Some(pr) = pair(i, k, j) else { continue 'edges };
                new.extend(pr);
                stack.push((i, k));
                stack.push((k, j));
            }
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
}

/// The largest ring [`Work::remove_edge`] replaces (its dynamic programme is cubic in it).
const MAX_RING: usize = 7;

/// What [`flip_slivers`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SliverFlipStats {
    /// Tetrahedra below the bound before.
    pub below_before: usize,
    /// Tetrahedra below the bound after.
    pub below_after: usize,
    /// 2–3 flips taken.
    pub flips23: usize,
    /// Edge removals taken (3–2 flips included).
    pub edge_removals: usize,
    /// Smallest dihedral angle before, degrees.
    pub min_dihedral_before_deg: f64,
    /// Smallest dihedral angle after, degrees.
    pub min_dihedral_after_deg: f64,
}

/// Flips away what nudging left: around every tetrahedron whose smallest dihedral angle is
/// below `below_deg`, 2–3 flips at its interior faces and edge removals at its interior
/// edges ([`Work::remove_edge`]), each taken when it raises the cavity's smallest
/// dihedral angle and keeps its smallest scaled Jacobian within [`crate::nudge::J_KEEP`]
/// of what it was. Only interior faces and edges change: the boundary triangles (faces of
/// one tetrahedron) and every vertex stay as they are. Deterministic (index order).
pub fn flip_slivers(points: &mut [[f64; 3]], tets: &mut Vec<[u32; 4]>, below_deg: f64) -> SliverFlipStats {
    let dih = calcmesh_mesh::tet::min_dihedral_of;
    // how many angles are below the bound, and the smallest
    let tally = |angles: &mut dyn Iterator<Item = f64>| {
        angles.fold((0, f64::INFINITY), |(n, m), a| (n + (a < below_deg) as usize, m.min(a)))
    };
    let (below_before, min_before) = tally(&mut tets.iter().map(|&t| dih(points, t)));
    let mut st = SliverFlipStats {
        below_before,
        below_after: below_before,
        min_dihedral_before_deg: min_before,
        min_dihedral_after_deg: min_before,
        ..Default::default()
    };
    if st.below_before == 0 || below_deg <= 0.0 {
        return st;
    }
    let nv = points.len();
    let plc_faces: HashSet<[u32; 3]> = face_counts(tets).into_iter().filter(|&(_, c)| c == 1).map(|(f, _)| f).collect();
    let keep = Some(crate::nudge::J_KEEP);
    let mut w = Work::new(points, std::mem::take(tets), vec![true; nv], plc_faces, dih, below_deg, keep);
    for _ in 0..SLIVER_FLIP_SWEEPS {
        let f23 = w.flips(Work::flip23);
        let er = w.flips(Work::remove_edge);
        st.flips23 += f23;
        st.edge_removals += er;
        if f23 + er == 0 {
            break;
        }
    }
    // no vertex moves, so the live tetrahedra's stored angles are their angles
    (st.below_after, st.min_dihedral_after_deg) =
        tally(&mut w.qual.iter().zip(&w.alive).filter(|(_, &a)| a).map(|(&q, _)| q));
    *tets = w.live();
    st
}

/// Sweeps of [`flip_slivers`] (each flip raises a cavity's minimum, so they end; this
/// bounds the time).
const SLIVER_FLIP_SWEEPS: usize = 4;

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
pub fn improve(
    points: &mut [[f64; 3]],
    tets: &mut Vec<[u32; 4]>,
    plc: &[[u32; 3]],
    plc_vertices: usize,
    passes: usize,
) -> ImproveStats {
    let t0 = std::time::Instant::now();
    let (min_before, mean_before) = stats(points, tets);
    let mut st =
        ImproveStats { mean_before, min_before, mean_after: mean_before, min_after: min_before, ..Default::default() };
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
    use super::*;
    use calcmesh_mesh::shapes::icosphere;

    fn volume(points: &[[f64; 3]], tets: &[[u32; 4]]) -> f64 {
        tets.iter().map(|&t| tet_volume_of(points, t)).sum()
    }

    /// Boundary faces (one tetrahedron), sorted corners, sorted.
    fn boundary(tets: &[[u32; 4]]) -> Vec<[u32; 3]> {
        let count = face_counts(tets);
        assert!(count.values().all(|&c| c <= 2), "a face is in more than two tetrahedra");
        let mut b: Vec<[u32; 3]> = count.into_iter().filter(|(_, c)| *c == 1).map(|(f, _)| f).collect();
        b.sort_unstable();
        b
    }

    /// TetGen's quality mesh of a sphere: surface vertices first, Steiner points after.
    fn sphere_mesh() -> (calcmesh_tetgen::TetOutput, calcmesh_mesh::TriSurface) {
        let s = icosphere(2, 2.0, [0.3, -0.2, 0.1]);
        let plc =
            calcmesh_tetgen::Plc { points: s.vertices.clone(), triangles: s.triangles.clone(), ..Default::default() };
        let out = calcmesh_tetgen::tetrahedralize(&plc, &calcmesh_tetgen::Options::new("pYq1.4a0.05")).unwrap();
        assert!(out.points.len() > s.num_vertices() + 20, "the test needs Steiner points");
        (out, s)
    }

    #[test]
    fn improvement_keeps_the_surface_and_volume_and_raises_the_mean() {
        let (out, s) = sphere_mesh();
        let (mut points, mut tets) = (out.points.clone(), out.tets.clone());
        let before_boundary = boundary(&tets);
        let st = improve(&mut points, &mut tets, &s.triangles, s.num_vertices(), 2);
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
            improve(&mut p, &mut t, &s.triangles, s.num_vertices(), passes);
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
        let st = improve(&mut p, &mut t, &[], 5, 1);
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
        let st = improve(&mut p, &mut t, &[], 5, 1);
        assert_eq!((st.flips23, t.len()), (1, 3), "{st:?}");
        assert!(st.min_after > st.min_before);
    }

    #[test]
    fn plc_faces_and_edges_are_never_flipped_away() {
        // the same flat pair, but its shared face is a PLC triangle: it must stay
        let mut p = bipyramid(0.1, 1.0);
        let mut t = two_tets(&p);
        let st = improve(&mut p, &mut t, &[[0, 1, 2]], 5, 1);
        assert_eq!((st.flips23, t.len()), (0, 2), "{st:?}");
        // three needles whose edge d–e is a PLC edge
        let mut p = bipyramid(2.0, 2.0);
        let mut t = three_tets(&p);
        let st = improve(&mut p, &mut t, &[[3, 4, 0]], 5, 1);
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
        let st = improve(&mut p, &mut t, &[], 8, 2);
        assert_eq!(p[..8], corners[..]);
        assert!(st.moves > 0 && p[8][2] > 0.3, "centre at {:?}, {st:?}", p[8]);
        assert!(st.min_after > st.min_before);
    }

    /// `n` tetrahedra around the edge a = (0, −1, 0) – b = (0, 1, 0); the ring's polygon
    /// lies in y = 0, with p0, p1 just below the edge (so tetrahedron a b p0 p1 is a flat
    /// sliver) and the others on an arc above it.
    fn ring_of(n: usize) -> (Vec<[f64; 3]>, Vec<[u32; 4]>) {
        let mut p = vec![[0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [-0.5, 0.0, -0.02], [0.5, 0.0, -0.02]];
        for j in 0..n - 2 {
            let phi = std::f64::consts::PI * (j + 1) as f64 / (n - 1) as f64;
            p.push([0.6 * phi.cos(), 0.0, 0.6 * phi.sin()]);
        }
        let tets = (0..n).map(|k| positive(&p, [0, 1, 2 + k as u32, 2 + ((k + 1) % n) as u32])).collect();
        (p, tets)
    }

    #[test]
    fn edge_removal_takes_a_sliver_off_an_interior_edge_and_keeps_the_boundary() {
        let worst = |p: &[[f64; 3]], t: &[[u32; 4]]| {
            t.iter().map(|&x| calcmesh_mesh::tet::min_dihedral_of(p, x)).fold(f64::INFINITY, f64::min)
        };
        for n in 3..=MAX_RING {
            let (mut p, mut tets) = ring_of(n);
            let before = (boundary(&tets), volume(&p, &tets), p.clone());
            let min0 = worst(&p, &tets);
            assert!(min0 < 5.0, "ring {n} must hold a sliver: {min0}");
            let st = flip_slivers(&mut p, &mut tets, 10.0);
            assert!(st.edge_removals >= 1, "ring {n}: {st:?}");
            // the edge a–b is gone, the same solid is filled by positive tetrahedra
            assert!(tets.iter().all(|t| !(t.contains(&0) && t.contains(&1))), "ring {n}: {tets:?}");
            assert!(tets.iter().all(|&t| tet_volume_of(&p, t) > 0.0), "ring {n}");
            assert_eq!(boundary(&tets), before.0, "ring {n}");
            assert!((volume(&p, &tets) - before.1).abs() < 1e-12, "ring {n}: volume changed");
            assert_eq!(p, before.2, "ring {n}: a vertex moved");
            let min1 = worst(&p, &tets);
            assert!(min1 > min0 + 5.0, "ring {n}: {min0} -> {min1}");
            assert_eq!((st.min_dihedral_before_deg, st.min_dihedral_after_deg), (min0, min1));
        }
    }

    #[test]
    fn flips_never_remove_a_boundary_edge_or_face() {
        // the same ring, open: without the tetrahedron a b p2 p3, a–b is a boundary edge, and
        // the sliver's faces p0 p1 a, p0 p1 b are boundary faces, so nothing may change
        let (mut p, mut tets) = ring_of(4);
        tets.remove(2);
        let before = tets.clone();
        let st = flip_slivers(&mut p, &mut tets, 10.0);
        assert_eq!((st.flips23, st.edge_removals), (0, 0), "{st:?}");
        assert_eq!(tets, before);
    }

    #[test]
    fn sliver_flips_keep_a_tetgen_mesh_valid_and_never_lower_its_minimum() {
        let (out, _) = sphere_mesh();
        let (mut p, mut tets) = (out.points.clone(), out.tets.clone());
        let before = (boundary(&tets), volume(&p, &tets));
        // a bound above most of TetGen's tetrahedra, so that many flips are tried
        let st = flip_slivers(&mut p, &mut tets, 30.0);
        assert!(st.flips23 + st.edge_removals > 0, "the test should flip: {st:?}");
        assert_eq!(p, out.points);
        assert_eq!(boundary(&tets), before.0);
        assert!(tets.iter().all(|&t| tet_volume_of(&p, t) > 0.0));
        assert!((volume(&p, &tets) - before.1).abs() < 1e-9 * before.1);
        assert!(st.min_dihedral_after_deg >= st.min_dihedral_before_deg, "{st:?}");
        let again = {
            let (mut p2, mut t2) = (out.points.clone(), out.tets.clone());
            flip_slivers(&mut p2, &mut t2, 30.0);
            t2
        };
        assert_eq!(again, tets, "not deterministic");
    }
}
