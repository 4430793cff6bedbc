//! The choice among a solid's candidates (see the module docs of `remesh`, "Keeping the
//! best"), and the solids whose chosen surfaces cross.

use super::surface::{merge_key, merged_vertex, MergeKey};
use crate::dmtet::CalcSurface;
use crate::metrics::{tet_quality, TetQuality};
use crate::tetrahedralize::TetRun;
use calcmesh_mesh::{intersect, TriSurface};
use std::collections::HashMap;

/// Quality of a TetGen run; `None` when it failed or made an inverted tetrahedron.
pub(super) fn run_quality(run: &TetRun) -> Option<TetQuality> {
    let (out, _) = run.as_ref().ok()?;
    let q = tet_quality(&out.points, &out.tets);
    (q.inverted == 0 && q.count > 0).then_some(q)
}

/// The candidate to keep among `quality` (by round, 0 = the input; `None` = invalid): the
/// highest mean scaled Jacobian among the candidates whose minimum dihedral angle reaches
/// `guard_deg` when any does, else among those whose minimum dihedral is at least the
/// input's; ties go to the larger minimum dihedral, then to the earlier round. The input,
/// when valid, is therefore never beaten by a candidate with a lower |J| unless that one
/// reaches the guard, nor by one with a smaller minimum dihedral below the guard.
pub(super) fn choose(quality: &[Option<TetQuality>], guard_deg: f64) -> Option<usize> {
    let valid = || quality.iter().enumerate().filter_map(|(r, q)| q.as_ref().map(|q| (r, q)));
    let bar = if valid().any(|(_, q)| q.min_dihedral_deg >= guard_deg) {
        guard_deg
    } else {
        quality.first().copied().flatten().map_or(f64::NEG_INFINITY, |q| q.min_dihedral_deg)
    };
    let mut best: Option<(usize, &TetQuality)> = None;
    for (r, q) in valid().filter(|(_, q)| q.min_dihedral_deg >= bar) {
        let better = match best {
            None => true,
            Some((_, b)) => {
                q.mean_scaled_jacobian > b.mean_scaled_jacobian
                    || (q.mean_scaled_jacobian == b.mean_scaled_jacobian && q.min_dihedral_deg > b.min_dihedral_deg)
            }
        };
        if better {
            best = Some((r, q));
        }
    }
    best.map(|(r, _)| r)
}

/// Pairs of solids whose chosen surfaces intersect (away from shared heart or background
/// nodes), as solid indices.
pub(super) fn crossing_solids(chosen: &[&[CalcSurface]]) -> Vec<[usize; 2]> {
    let mut s = TriSurface::default();
    let mut keys: HashMap<MergeKey, u32> = HashMap::new();
    let mut owner = Vec::new();
    for (si, members) in chosen.iter().enumerate() {
        for c in members.iter() {
            let map: Vec<u32> = (0..c.surface.num_vertices())
                .map(|v| {
                    let key = merge_key(c, v);
                    merged_vertex(&mut s, &mut keys, key, c.surface.vertices[v])
                })
                .collect();
            for tri in &c.surface.triangles {
                s.triangles.push(tri.map(|v| map[v as usize]));
                owner.push(si);
            }
        }
    }
    let mut out: Vec<[usize; 2]> = intersect::self_intersections(&s)
        .into_iter()
        .map(|[a, b]| (owner[a as usize], owner[b as usize]))
        .filter(|(a, b)| a != b)
        .map(|(a, b)| [a.min(b), a.max(b)])
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_choice_prefers_quality_among_candidates_that_pass_the_dihedral_guard() {
        let q = |sj: f64, dih: f64| {
            Some(TetQuality { count: 10, mean_scaled_jacobian: sj, min_dihedral_deg: dih, ..Default::default() })
        };
        // round 2 has the best |J| but misses the guard that round 1 reaches
        assert_eq!(choose(&[q(0.5, 3.0), q(0.55, 6.0), q(0.6, 2.0)], 5.0), Some(1));
        // nobody reaches the guard: the input's dihedral is the bar, then |J|
        assert_eq!(choose(&[q(0.5, 3.0), q(0.55, 2.0), q(0.6, 3.5)], 5.0), Some(2));
        assert_eq!(choose(&[q(0.5, 3.0), q(0.45, 4.0), q(0.6, 2.0)], 5.0), Some(0));
        assert_eq!(choose(&[None, None], 5.0), None);
        // an invalid input: any valid candidate
        assert_eq!(choose(&[None, q(0.3, 1.0)], 5.0), Some(1));
        // ties: larger dihedral, then earlier round
        assert_eq!(choose(&[q(0.5, 6.0), None, q(0.5, 7.0)], 5.0), Some(2));
        assert_eq!(choose(&[q(0.5, 6.0), q(0.5, 6.0)], 5.0), Some(0));
    }
}
