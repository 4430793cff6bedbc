//! Flips of the slivers nudging left (issue 5: minimum dihedral angle), run in rounds
//! with [`super::nudge`].
//!
//! The same two flips as [`super::interior`], with edge removal for rings of up to
//! seven tetrahedra, around the tetrahedra whose smallest *dihedral angle* is still
//! below a bound once peeling and nudging are done ([`super::nudge`] can move only a
//! sliver's free corners; a sliver whose four corners are heart nodes it cannot touch). A
//! flip is taken when it raises the cavity's smallest dihedral angle and keeps its
//! smallest scaled Jacobian within [`J_KEEP`] of what it was. Only interior faces and
//! edges change: the boundary triangles (faces of one tetrahedron) and every vertex stay
//! as they are. Deterministic (index order).

use super::common::J_KEEP;
use super::flips::{face_counts, Work};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;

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

impl SliverFlipStats {
    /// Adds a later round's flips to these: the figures after are the later round's.
    pub(crate) fn add_round(&mut self, later: &SliverFlipStats) {
        self.flips23 += later.flips23;
        self.edge_removals += later.edge_removals;
        self.below_after = later.below_after;
        self.min_dihedral_after_deg = later.min_dihedral_after_deg;
    }
}

/// Flips away what nudging left: around every tetrahedron whose smallest dihedral angle is
/// below `below_deg`, 2–3 flips at its interior faces and edge removals at its interior
/// edges (rings of up to seven tetrahedra), each taken when it raises the cavity's smallest
/// dihedral angle and keeps its smallest scaled Jacobian within [`J_KEEP`]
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
    let keep = Some(J_KEEP);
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

#[cfg(test)]
mod tests {
    use super::super::flips::test_meshes::{boundary, positive, sphere_mesh, volume};
    use super::super::flips::MAX_RING;
    use super::*;
    use calcmesh_mesh::tet::volume_of as tet_volume_of;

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
