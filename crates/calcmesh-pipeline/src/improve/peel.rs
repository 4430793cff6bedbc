//! Peeling of boundary slivers from one solid's tetrahedral mesh, after
//! [`super::interior`] (issue 5: minimum dihedral angle, mean scaled Jacobian).
//!
//! Where the calcification thins out over the heart, the DMTet surface can run along a
//! heart face for a whole face width at a few hundredths of a millimetre: a free face
//! folded back over a contact face, or a free triangle of three heart nodes lying on a
//! heart face. The surface's interior angle at the edge between the two is then below a
//! degree, and no tetrahedralisation that keeps the surface can do better there: one of
//! the tetrahedra around that edge has a dihedral angle no larger than it.
//!
//! The fix removes the film instead of meshing it: a tetrahedron whose smallest dihedral
//! angle is below a bound and which has boundary faces is taken out of the solid (the
//! boundary sliver is peeled off) when the result is still a closed 2-manifold. The
//! three cases:
//!
//! * **two boundary faces** (the fold): the two others become boundary faces; allowed
//!   when the edge they share is not already a boundary edge;
//! * **three boundary faces**: the fourth becomes a boundary face and the corner the
//!   three share leaves the mesh; allowed when that corner is in no other tetrahedron;
//! * **one boundary face**: the three others become boundary faces and the opposite
//!   corner, an interior Steiner point, becomes a surface vertex; allowed when it was on
//!   no boundary face.
//!
//! Every edge of the faces involved must be on exactly two boundary faces before (no
//! edge the heart forces to be non-manifold is touched). The result is a subset of a
//! valid tetrahedralisation, so it stays positive and its boundary is embedded; nothing
//! moves. A contact face that is peeled is no longer a contact face: its heart nodes stay
//! shared where other calcification elements still use them (a heart node no element
//! uses any more is no longer a merged node), and the calcification is separated from
//! the heart there by the film's thickness.
//!
//! Candidates are taken in order of their smallest dihedral angle (then index) and the
//! sweep is repeated, since a peel exposes new boundary faces; the removed volume is
//! capped at a fraction of the solid's. Deterministic.

use calcmesh_mesh::tet::{min_dihedral_of as min_dihedral, sorted3, volume_of as volume};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// What [`peel`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PeelStats {
    /// Tetrahedra removed.
    pub peeled: usize,
    /// Of the surface's triangles, how many are no longer on the boundary.
    pub surface_faces_removed: usize,
    /// Of those, contact faces (heart faces): filled by the caller, which knows them.
    pub contact_faces_removed: usize,
    /// Interior Steiner points that became surface vertices.
    pub exposed_vertices: usize,
    /// Volume removed, mm³.
    pub volume_mm3: f64,
    /// Smallest dihedral angle before and after, degrees.
    pub min_dihedral_before_deg: f64,
    /// See `min_dihedral_before_deg`.
    pub min_dihedral_after_deg: f64,
}

/// The peeled solid: which of the input surface's triangles are left, and the faces that
/// were added (outward oriented, in the order they were exposed; a face exposed and
/// peeled again is not in it).
#[derive(Clone, Debug, Default)]
pub struct Peeled {
    /// Per input surface triangle: still a boundary face.
    pub kept: Vec<bool>,
    /// New boundary faces, point indices, outward (counter-clockwise seen from outside).
    pub added: Vec<[u32; 3]>,
    /// What was done.
    pub stats: PeelStats,
}

fn edge(a: u32, b: u32) -> [u32; 2] {
    [a.min(b), a.max(b)]
}

/// The faces of a positively oriented tetrahedron, each opposite corner `i` and oriented
/// outward.
fn outward_faces(t: [u32; 4]) -> [[u32; 3]; 4] {
    [[t[1], t[2], t[3]], [t[0], t[3], t[2]], [t[0], t[1], t[3]], [t[0], t[2], t[1]]]
}

/// Where a boundary face came from.
#[derive(Clone, Copy)]
enum Origin {
    /// Index into the input surface's triangles.
    Surface(usize),
    /// Index into [`Peeled::added`].
    Added(usize),
}

struct Work<'a> {
    tets: &'a [[u32; 4]],
    alive: Vec<bool>,
    /// Boundary faces (sorted corners) → origin.
    boundary: HashMap<[u32; 3], Origin>,
    /// Boundary faces per edge.
    edge_faces: HashMap<[u32; 2], u32>,
    /// Boundary faces per vertex.
    vertex_faces: Vec<u32>,
    /// Live tetrahedra per vertex.
    vertex_tets: Vec<u32>,
}

impl Work<'_> {
    fn add_boundary(&mut self, f: [u32; 3], origin: Origin) {
        for k in 0..3 {
            *self.edge_faces.entry(edge(f[k], f[(k + 1) % 3])).or_insert(0) += 1;
            self.vertex_faces[f[k] as usize] += 1;
        }
        self.boundary.insert(sorted3(f), origin);
    }

    fn remove_boundary(&mut self, f: [u32; 3]) -> Option<Origin> {
        let o = self.boundary.remove(&sorted3(f))?;
        for k in 0..3 {
            if let Some(c) = self.edge_faces.get_mut(&edge(f[k], f[(k + 1) % 3])) {
                *c -= 1;
            }
            self.vertex_faces[f[k] as usize] -= 1;
        }
        Some(o)
    }

    fn edge_count(&self, a: u32, b: u32) -> u32 {
        self.edge_faces.get(&edge(a, b)).copied().unwrap_or(0)
    }

    /// Whether taking tetrahedron `t` out leaves a closed 2-manifold (see the
    /// [module docs](self)).
    fn can_peel(&self, t: usize) -> bool {
        let tet = self.tets[t];
        let faces = outward_faces(tet);
        let on: Vec<bool> = faces.iter().map(|f| self.boundary.contains_key(&sorted3(*f))).collect();
        let nb = on.iter().filter(|&&b| b).count();
        // every edge of a boundary face of the tetrahedron is on exactly two boundary faces
        for (f, _) in faces.iter().zip(&on).filter(|(_, &b)| b) {
            if (0..3).any(|k| self.edge_count(f[k], f[(k + 1) % 3]) != 2) {
                return false;
            }
        }
        match nb {
            1 => {
                let i = on.iter().position(|&b| b).unwrap();
                self.vertex_faces[tet[i] as usize] == 0
            }
            2 => {
                // the boundary faces are those opposite corners p and q; the two interior
                // faces, which become boundary faces, share the edge p–q
                let mut pq = (0..4).filter(|&k| on[k]).map(|k| tet[k]);
                let (p, q) = (pq.next().unwrap(), pq.next().unwrap());
                self.edge_count(p, q) == 0
            }
            3 => {
                let i = on.iter().position(|&b| !b).unwrap();
                self.vertex_tets[tet[i] as usize] == 1
            }
            _ => false,
        }
    }

    fn peel(&mut self, t: usize, added: &mut Vec<[u32; 3]>, kept: &mut [bool]) {
        let tet = self.tets[t];
        self.alive[t] = false;
        for v in tet {
            self.vertex_tets[v as usize] -= 1;
        }
        for f in outward_faces(tet) {
            match self.remove_boundary(f) {
                Some(Origin::Surface(i)) => kept[i] = false,
                Some(Origin::Added(_)) => {}
                None => {
                    // an interior face becomes a boundary face of its other tetrahedron,
                    // outward from it: the reverse of this one's outward orientation
                    let g = [f[0], f[2], f[1]];
                    let k = added.len();
                    added.push(g);
                    self.add_boundary(g, Origin::Added(k));
                }
            }
        }
    }
}

/// Peels boundary slivers of one solid (see the [module docs](self)): tetrahedra whose
/// smallest dihedral angle is below `below_deg`, while the removed volume stays within
/// `max_volume_fraction` of the solid's. `surface` holds the solid's boundary triangles
/// (outward; those of TetGen's PLC). Tetrahedra must be positive. `tets` keeps the
/// remaining tetrahedra in their order.
pub fn peel(
    points: &[[f64; 3]],
    tets: &mut Vec<[u32; 4]>,
    surface: &[[u32; 3]],
    below_deg: f64,
    max_volume_fraction: f64,
) -> Peeled {
    let mut out = Peeled { kept: vec![true; surface.len()], ..Default::default() };
    if tets.is_empty() {
        return out;
    }
    let min_all = |ts: &[[u32; 4]], alive: Option<&[bool]>| {
        ts.iter()
            .enumerate()
            .filter(|(i, _)| alive.is_none_or(|a| a[*i]))
            .map(|(_, &t)| min_dihedral(points, t))
            .fold(f64::INFINITY, f64::min)
    };
    out.stats.min_dihedral_before_deg = min_all(tets, None);
    out.stats.min_dihedral_after_deg = out.stats.min_dihedral_before_deg;
    if below_deg.is_nan() || below_deg <= 0.0 || out.stats.min_dihedral_before_deg >= below_deg {
        return out;
    }
    let nv = points.len();
    let mut w = Work {
        tets,
        alive: vec![true; tets.len()],
        boundary: HashMap::new(),
        edge_faces: HashMap::new(),
        vertex_faces: vec![0; nv],
        vertex_tets: vec![0; nv],
    };
    let mut face_count: HashMap<[u32; 3], u32> = HashMap::new();
    for &t in tets.iter() {
        for f in outward_faces(t) {
            *face_count.entry(sorted3(f)).or_insert(0) += 1;
        }
        for v in t {
            w.vertex_tets[v as usize] += 1;
        }
    }
    let by_key: HashMap<[u32; 3], usize> = surface.iter().enumerate().map(|(i, &f)| (sorted3(f), i)).collect();
    // boundary faces in tetrahedron order; those not in `surface` (there should be none)
    // count as added so that they are reported
    let mut initial: Vec<([u32; 3], Origin)> = Vec::new();
    for &t in tets.iter() {
        for f in outward_faces(t) {
            if face_count[&sorted3(f)] == 1 {
                match by_key.get(&sorted3(f)) {
                    Some(&i) => initial.push((f, Origin::Surface(i))),
                    None => {
                        initial.push((f, Origin::Added(out.added.len())));
                        out.added.push(f);
                    }
                }
            }
        }
    }
    for (f, o) in initial {
        w.add_boundary(f, o);
    }
    let solid_volume: f64 = tets.iter().map(|&t| volume(points, t)).sum();
    let budget = max_volume_fraction.max(0.0) * solid_volume;
    let mut added = std::mem::take(&mut out.added);
    for _ in 0..8 {
        let mut cand: Vec<(f64, usize)> = (0..tets.len())
            .filter(|&i| w.alive[i])
            .map(|i| (min_dihedral(points, tets[i]), i))
            .filter(|&(d, _)| d < below_deg)
            .collect();
        cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut any = false;
        for (_, i) in cand {
            if !w.alive[i] || !w.can_peel(i) {
                continue;
            }
            let v = volume(points, tets[i]);
            if out.stats.volume_mm3 + v > budget {
                continue;
            }
            let exposed = outward_faces(tets[i]).iter().filter(|f| w.boundary.contains_key(&sorted3(**f))).count() == 1;
            w.peel(i, &mut added, &mut out.kept);
            out.stats.peeled += 1;
            out.stats.volume_mm3 += v;
            out.stats.exposed_vertices += exposed as usize;
            any = true;
        }
        if !any {
            break;
        }
    }
    // faces that were added and later peeled again are no longer boundary faces
    let live_added: Vec<[u32; 3]> = added
        .iter()
        .enumerate()
        .filter(|(k, f)| matches!(w.boundary.get(&sorted3(**f)), Some(Origin::Added(j)) if j == k))
        .map(|(_, f)| *f)
        .collect();
    out.added = live_added;
    let alive = w.alive;
    out.stats.surface_faces_removed = out.kept.iter().filter(|&&k| !k).count();
    out.stats.min_dihedral_after_deg = min_all(tets, Some(&alive));
    let mut k = 0;
    tets.retain(|_| {
        k += 1;
        alive[k - 1]
    });
    out
}

/// The solid after a [`peel`]: its points renumbered so that the new surface's vertices
/// come first (in their old order), then the interior points (points no tetrahedron uses
/// any more are dropped), `tets` renumbered in place, and the new surface of `comp` (the
/// solid's whole surface: a solid with cavities comes as one surface of all its members):
/// the kept triangles in
/// their order, then the added faces; a kept triangle keeps its contact flag, an added
/// face is not a contact face; heart-node tags and background nodes of old surface
/// vertices are kept, exposed Steiner points have none. TetGen's input points (`comp`'s
/// vertices) must come first in `points`.
pub(crate) fn rebuild(
    comp: &crate::dmtet::CalcSurface,
    points: &mut Vec<[f64; 3]>,
    tets: &mut [[u32; 4]],
    peeled: &Peeled,
) -> crate::dmtet::CalcSurface {
    use calcmesh_mesh::surface::NO_NODE;
    let n = points.len();
    let mut on_surface = vec![false; n];
    let kept_tris = comp.surface.triangles.iter().zip(&peeled.kept).filter(|(_, &k)| k).map(|(t, _)| *t);
    for t in kept_tris.clone().chain(peeled.added.iter().copied()) {
        for v in t {
            on_surface[v as usize] = true;
        }
    }
    let mut used = vec![false; n];
    for t in tets.iter() {
        for &v in t {
            used[v as usize] = true;
        }
    }
    let mut map = vec![u32::MAX; n];
    let mut order: Vec<usize> = (0..n).filter(|&i| on_surface[i]).collect();
    let n_surface = order.len();
    order.extend((0..n).filter(|&i| used[i] && !on_surface[i]));
    for (k, &i) in order.iter().enumerate() {
        map[i] = k as u32;
    }
    let vn = comp.surface.vertex_node.clone().unwrap_or_else(|| vec![NO_NODE; comp.surface.num_vertices()]);
    let old_plc = comp.surface.num_vertices();
    let tag = |i: usize, v: &[u32]| if i < old_plc { v.get(i).copied().unwrap_or(NO_NODE) } else { NO_NODE };
    let surface = calcmesh_mesh::TriSurface {
        vertices: order[..n_surface].iter().map(|&i| points[i]).collect(),
        triangles: kept_tris.clone().chain(peeled.added.iter().copied()).map(|t| t.map(|v| map[v as usize])).collect(),
        vertex_node: Some(order[..n_surface].iter().map(|&i| tag(i, &vn)).collect()),
        face_source: None,
    };
    let contact = comp
        .contact
        .iter()
        .zip(&peeled.kept)
        .filter(|(_, &k)| k)
        .map(|(c, _)| *c)
        .chain(std::iter::repeat_n(false, peeled.added.len()))
        .collect();
    let bg_node = order[..n_surface].iter().map(|&i| tag(i, &comp.bg_node)).collect();
    *points = order.iter().map(|&i| points[i]).collect();
    for t in tets.iter_mut() {
        *t = t.map(|v| map[v as usize]);
    }
    crate::dmtet::CalcSurface { surface, bg_node, contact, solid: comp.solid }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::shapes::icosphere;
    use calcmesh_mesh::{topology, TriSurface};

    /// Points, tetrahedra, surface triangles.
    type Solid = (Vec<[f64; 3]>, Vec<[u32; 4]>, Vec<[u32; 3]>);

    /// TetGen's quality mesh of a sphere: surface vertices first, Steiner points after.
    fn sphere_mesh() -> Solid {
        let s = icosphere(2, 2.0, [0.3, -0.2, 0.1]);
        let plc =
            calcmesh_tetgen::Plc { points: s.vertices.clone(), triangles: s.triangles.clone(), ..Default::default() };
        let out = calcmesh_tetgen::tetrahedralize(&plc, &calcmesh_tetgen::Options::new("pYq1.4a0.05")).unwrap();
        (out.points, out.tets, s.triangles)
    }

    fn total_volume(points: &[[f64; 3]], tets: &[[u32; 4]]) -> f64 {
        tets.iter().map(|&t| volume(points, t)).sum()
    }

    /// The boundary faces of `tets`, outward, each as its sorted corners.
    fn boundary(tets: &[[u32; 4]]) -> Vec<[u32; 3]> {
        let mut count: HashMap<[u32; 3], ([u32; 3], u32)> = HashMap::new();
        for &t in tets {
            for f in outward_faces(t) {
                count.entry(sorted3(f)).or_insert((f, 0)).1 += 1;
            }
        }
        assert!(count.values().all(|c| c.1 <= 2), "a face is in more than two tetrahedra");
        let mut b: Vec<[u32; 3]> = count.into_values().filter(|c| c.1 == 1).map(|c| c.0).collect();
        b.sort_unstable();
        b
    }

    /// The surface `kept` + `added` describe, checked closed, oriented and manifold, and
    /// equal to the boundary of `tets`.
    fn check_result(points: &[[f64; 3]], tets: &[[u32; 4]], surface: &[[u32; 3]], p: &Peeled) {
        let mut faces: Vec<[u32; 3]> =
            surface.iter().zip(&p.kept).filter(|(_, &k)| k).map(|(f, _)| *f).chain(p.added.iter().copied()).collect();
        let s = TriSurface::new(points.to_vec(), faces.clone());
        let rep = topology::check_surface(&s);
        assert!(rep.closed && rep.oriented && rep.edge_manifold && rep.vertex_manifold, "{rep:?}");
        assert!(rep.enclosed_volume > 0.0);
        let mut b = boundary(tets);
        // same faces, same orientation (compare with the smallest corner first)
        let canon = |f: [u32; 3]| {
            let k = (0..3).min_by_key(|&k| f[k]).unwrap();
            [f[k], f[(k + 1) % 3], f[(k + 2) % 3]]
        };
        faces = faces.into_iter().map(canon).collect();
        b = b.into_iter().map(canon).collect();
        faces.sort_unstable();
        b.sort_unstable();
        assert_eq!(faces, b, "the surface is not the tetrahedra's boundary");
    }

    /// Gives `t` positive orientation.
    fn positive(points: &[[f64; 3]], t: [u32; 4]) -> [u32; 4] {
        if volume(points, t) > 0.0 {
            t
        } else {
            [t[1], t[0], t[2], t[3]]
        }
    }

    fn min_of(points: &[[f64; 3]], tets: &[[u32; 4]]) -> f64 {
        tets.iter().map(|&t| min_dihedral(points, t)).fold(f64::INFINITY, f64::min)
    }

    /// TetGen's mesh of a lens whose rim is a 3.4° wedge (the two caps rise 0.012 over the
    /// outer 0.4 of its radius 1, then to ±0.4 at the centre): the rim's tetrahedra are
    /// flat ones over two boundary faces, like the calcification's folds over a heart face.
    fn lens_mesh() -> Solid {
        let n = 24u32;
        let ring = |r: f64, z: f64| {
            (0..n).map(move |i| {
                let a = std::f64::consts::TAU * i as f64 / n as f64;
                [r * a.cos(), r * a.sin(), z]
            })
        };
        let mut pts: Vec<[f64; 3]> = ring(1.0, 0.0).chain(ring(0.6, 0.012)).chain(ring(0.6, -0.012)).collect();
        pts.push([0.0, 0.0, 0.4]);
        pts.push([0.0, 0.0, -0.4]);
        let (rim, top, bot, apex_t, apex_b) = (0, n, 2 * n, 3 * n, 3 * n + 1);
        let mut tris = Vec::new();
        for i in 0..n {
            let j = (i + 1) % n;
            tris.push([rim + i, rim + j, top + j]);
            tris.push([rim + i, top + j, top + i]);
            tris.push([top + i, top + j, apex_t]);
            tris.push([rim + j, rim + i, bot + j]);
            tris.push([bot + j, rim + i, bot + i]);
            tris.push([bot + j, bot + i, apex_b]);
        }
        let plc = calcmesh_tetgen::Plc { points: pts, triangles: tris.clone(), ..Default::default() };
        let out = calcmesh_tetgen::tetrahedralize(&plc, &calcmesh_tetgen::Options::new("pYq1.4a0.01")).unwrap();
        (out.points, out.tets, tris)
    }

    #[test]
    fn the_flat_tetrahedra_of_a_sharp_rim_are_peeled_within_the_budget() {
        let (points, mut tets, surface) = lens_mesh();
        let before = tets.clone();
        let (min0, v0) = (min_of(&points, &tets), total_volume(&points, &tets));
        let rim_edge = |t: &[u32; 4]| t.iter().filter(|&&v| v < 24).count() >= 2;
        let flat_rim = |ts: &[[u32; 4]]| ts.iter().filter(|t| rim_edge(t) && min_dihedral(&points, **t) < 5.0).count();
        assert!(min0 < 5.0 && flat_rim(&tets) > 0, "the test needs flat rim tetrahedra");
        let p = peel(&points, &mut tets, &surface, 5.0, 0.1);
        assert!(p.stats.peeled > 0 && p.stats.surface_faces_removed > 0, "{:?}", p.stats);
        check_result(&points, &tets, &surface, &p);
        // what is left is a subset, in order; the volume went down by what was peeled
        let mut it = before.iter();
        assert!(tets.iter().all(|t| it.any(|u| u == t)), "not an ordered subset");
        let v1 = total_volume(&points, &tets);
        assert!((v0 - v1 - p.stats.volume_mm3).abs() < 1e-12 && p.stats.volume_mm3 <= 0.1 * v0);
        assert!(p.stats.min_dihedral_after_deg > min0, "{:?}", p.stats);
        assert!(
            flat_rim(&tets) < flat_rim(&before),
            "{} of {} flat rim tetrahedra left",
            flat_rim(&tets),
            flat_rim(&before)
        );
    }

    #[test]
    fn a_thin_cap_with_three_boundary_faces_is_peeled_and_its_apex_leaves() {
        let (mut points, mut tets, surface) = sphere_mesh();
        let sphere_min = min_of(&points, &tets);
        let f = surface[7];
        let c = [0, 1, 2].map(|k| (0..3).map(|i| points[f[i] as usize][k]).sum::<f64>() / 3.0);
        let centre = [0.3, -0.2, 0.1];
        let out = [0, 1, 2].map(|k| c[k] + 0.002 * (c[k] - centre[k]));
        points.push(out);
        let apex = (points.len() - 1) as u32;
        let cap = positive(&points, [f[0], f[1], f[2], apex]);
        tets.push(cap);
        let mut cap_surface: Vec<[u32; 3]> = surface.iter().copied().filter(|&g| g != f).collect();
        cap_surface.extend(outward_faces(cap).iter().filter(|g| g.contains(&apex)));
        let p = peel(&points, &mut tets, &cap_surface, 0.5 * (min_dihedral(&points, cap) + sphere_min), 0.02);
        assert_eq!(p.stats.peeled, 1);
        assert!(tets.iter().all(|t| !t.contains(&apex)), "the apex is still in a tetrahedron");
        check_result(&points, &tets, &cap_surface, &p);
        // the sphere's own triangle is back on the boundary, as an added face
        assert_eq!(p.added.len(), 1);
        assert_eq!(sorted3(p.added[0]), sorted3(f));
    }

    #[test]
    fn a_sliver_under_one_boundary_face_exposes_its_interior_corner() {
        let (mut points, mut tets, surface) = sphere_mesh();
        let sphere_min = min_of(&points, &tets);
        let f = surface[3];
        let (ti, &t) =
            tets.iter().enumerate().find(|(_, t)| f.iter().all(|v| t.contains(v))).expect("the face's tetrahedron");
        let x = t.iter().copied().find(|v| !f.contains(v)).unwrap();
        // a point just inside the face splits its tetrahedron into a sliver and three
        let c = [0, 1, 2].map(|k| (0..3).map(|i| points[f[i] as usize][k]).sum::<f64>() / 3.0);
        let px = points[x as usize];
        points.push([0, 1, 2].map(|k| c[k] + 0.003 * (px[k] - c[k])));
        let d = (points.len() - 1) as u32;
        let sliver = positive(&points, [f[0], f[1], f[2], d]);
        tets[ti] = sliver;
        for k in 0..3 {
            tets.push(positive(&points, [f[k], f[(k + 1) % 3], d, x]));
        }
        let v0 = total_volume(&points, &tets);
        let p = peel(&points, &mut tets, &surface, 0.5 * (min_dihedral(&points, sliver) + sphere_min), 0.02);
        assert_eq!(p.stats.peeled, 1, "{:?}", p.stats);
        assert_eq!(p.stats.exposed_vertices, 1);
        assert_eq!(p.stats.surface_faces_removed, 1);
        assert_eq!(p.added.len(), 3);
        assert!(p.added.iter().all(|g| g.contains(&d)));
        assert!(total_volume(&points, &tets) < v0);
        check_result(&points, &tets, &surface, &p);
    }

    #[test]
    fn peeling_never_pinches_or_empties_a_solid_or_exceeds_the_budget() {
        // a flat tetrahedron between two others that touch it along its free edge c–d:
        // taking it out would leave that edge on four boundary faces, so it stays while
        // the other two (three boundary faces each) go, and then it is the whole solid
        let points = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, 1.0, 0.0],
            [0.5, 1.0, 0.02],
            [-0.5, 1.0, 0.3],
            [1.5, 1.0, 0.3],
        ];
        let (a, b, c, d, e, f) = (0, 1, 2, 3, 4, 5);
        let sliver = positive(&points, [a, b, c, d]);
        let mut tets = vec![sliver, positive(&points, [a, c, d, e]), positive(&points, [b, c, d, f])];
        assert_eq!(min_of(&points, &tets), min_dihedral(&points, sliver), "the sliver is the worst");
        let surface = boundary(&tets);
        let p = peel(&points, &mut tets, &surface, 10.0, 1.0);
        assert_eq!(tets, vec![sliver], "{:?}", p.stats);
        check_result(&points, &tets, &surface, &p);
        // the lens with no volume to spend
        let (points, mut tets, surface) = lens_mesh();
        let n = tets.len();
        let p = peel(&points, &mut tets, &surface, 5.0, 0.0);
        assert_eq!((p.stats.peeled, tets.len()), (0, n));
    }

    #[test]
    fn peeling_is_deterministic_and_off_at_zero() {
        let (points, tets, surface) = lens_mesh();
        let run = |below: f64| {
            let mut t = tets.clone();
            let p = peel(&points, &mut t, &surface, below, 0.05);
            (t, p.added, p.kept, p.stats.peeled)
        };
        let a = run(5.0);
        assert!(a.3 > 0, "the test needs peeling");
        assert_eq!(a, run(5.0));
        let off = run(0.0);
        assert_eq!((&off.0, off.3), (&tets, 0));
    }
}
