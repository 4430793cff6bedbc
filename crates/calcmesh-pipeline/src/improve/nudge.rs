//! Nudging the free-surface and interior corners of slivers off them (issue 5: minimum
//! dihedral angle), after [`super::interior`] and [`super::peel`].
//!
//! The slivers left then lie on the surface, where [`super::interior`] may not move a
//! vertex and peeling can take only a sliver whose removal keeps the surface a manifold.
//! But a free-surface vertex (one that is not a heart node) is ours: DMTet put it on the
//! segmentation's boundary to within a fraction of a voxel, so moving it by a few
//! hundredths of a millimetre changes nothing the metrics can see and can turn a
//! 0.5° sliver — a free vertex lying almost in the plane of a heart face — into a
//! tetrahedron of several degrees.
//!
//! # Rule
//! For every tetrahedron whose smallest dihedral angle is below `below_deg`, each of its
//! free-surface corners (index order, [`PASSES`] sweeps) tries positions along the surface
//! normal at the vertex (area-weighted), its opposite, towards the ideal apex of the worst
//! tetrahedron of its star (the apex of the regular tetrahedron on the opposite face) and
//! towards each of its surface neighbours in the tangent plane, at ¼, ½ and 1 of
//! `max_move_fraction` × the mean length of its surface edges. Its interior corners
//! (TetGen's Steiner points, which [`super::interior`] smooths for the scaled Jacobian, not
//! for the angle) try the ideal-apex direction, the six axis directions and the eight cube
//! diagonals, at 0.05, 0.1, ¼, ½ and 1 of half their mean edge length: they are not on
//! the surface. The position that gives the star the largest smallest dihedral angle is
//! taken when that angle rises and
//!
//!
//! * every tetrahedron of the star stays positive and the star's smallest scaled
//!   Jacobian stays at least [`J_KEEP`] of what it was;
//! * no surface triangle at the vertex turns by more than 60°, loses more than half its
//!   area or intersects another surface triangle (tested against a BVH of the starting
//!   surface, its query boxes widened by the farthest a vertex has moved since);
//! * the caller's `clear(from, to)` accepts the move (the tissue guard: the mesh stage
//!   refuses a move towards the heart surface that could reach it).
//!
//! Heart nodes, contact faces and every vertex that is not a free-surface vertex never
//! move, the tetrahedra and triangles keep their corners, and the result is deterministic.

use super::common::{PassStats, J_KEEP};
use super::moves::{axes, positive, tangent_dirs, tri_normal, tris_kept, Frame, SurfaceCtx, Sweeps};
use calcmesh_mesh::quality::{cross, dot, norm, sub};
use calcmesh_mesh::tet::{min_dihedral_of as min_dih, scaled_jacobian_of as sj};
use serde::{Deserialize, Serialize};

/// Sweeps over the slivers' corners.
pub const PASSES: usize = 6;

/// What [`nudge`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct NudgeStats {
    /// Vertex moves taken (a vertex moved in two sweeps counts twice).
    pub moves: usize,
    /// The largest distance a surface vertex ended up from where it started, mm.
    pub max_move_mm: f64,
    /// Smallest dihedral angle before and after, degrees.
    pub min_dihedral_before_deg: f64,
    /// See [`NudgeStats::min_dihedral_before_deg`].
    pub min_dihedral_after_deg: f64,
    /// The moved surface intersected itself, so every move was undone (set by the caller).
    pub reverted: bool,
}

/// What a pass's statistics give the caller that may undo the pass (the tetrahedralize
impl NudgeStats {
    /// Adds a later round's moves to these: the figures after are the later round's.
    pub(crate) fn add_round(&mut self, later: &NudgeStats) {
        self.moves += later.moves;
        self.min_dihedral_after_deg = later.min_dihedral_after_deg;
        self.reverted |= later.reverted;
    }
}

impl PassStats for NudgeStats {
    fn moves(&self) -> usize {
        self.moves
    }
    fn revert(&mut self) {
        self.reverted = true;
        self.min_dihedral_after_deg = self.min_dihedral_before_deg;
        self.max_move_mm = 0.0;
    }
}

/// Moves free-surface and interior vertices of `points` (see the [module docs](self)).
/// `plc`: the solid's surface triangles; `movable[v]`: surface vertex `v` is a free-surface
/// vertex (shorter than `points`: the points after it are interior). Tetrahedra must be
/// positive; they stay positive.
pub fn nudge(
    points: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    plc: &[[u32; 3]],
    movable: &[bool],
    below_deg: f64,
    max_move_fraction: f64,
    clear: &dyn Fn([f64; 3], [f64; 3]) -> bool,
) -> NudgeStats {
    let min_all = |points: &[[f64; 3]]| tets.iter().map(|&t| min_dih(points, t)).fold(f64::INFINITY, f64::min);
    let before = min_all(points);
    let mut st = NudgeStats { min_dihedral_before_deg: before, min_dihedral_after_deg: before, ..Default::default() };
    if tets.is_empty() || below_deg <= 0.0 || max_move_fraction <= 0.0 || before >= below_deg {
        return st;
    }
    let mut sw = Sweeps::new(points, tets, plc, movable.len());
    for _ in 0..PASSES {
        let mut cand: Vec<u32> = tets
            .iter()
            .filter(|&&t| min_dih(points, t) < below_deg)
            .flat_map(|t| t.iter().copied().filter(|&v| movable.get(v as usize).copied().unwrap_or(true)))
            .collect();
        cand.sort_unstable();
        cand.dedup();
        let moved = cand
            .into_iter()
            .filter(|&v| {
                sw.visit(points, v, |points, star, tris, ctx| {
                    try_vertex(points, tets, star, tris, v, max_move_fraction, clear, ctx)
                })
            })
            .count();
        st.moves += moved;
        if moved == 0 {
            break;
        }
    }
    st.max_move_mm = sw.max_move(points);
    st.min_dihedral_after_deg = min_all(points);
    st
}

/// One vertex's best move (see the [module docs](self)); whether it moved.
#[allow(clippy::too_many_arguments)]
fn try_vertex(
    points: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    star: &[u32],
    tris: &[u32],
    v: u32,
    max_move_fraction: f64,
    clear: &dyn Fn([f64; 3], [f64; 3]) -> bool,
    ctx: &SurfaceCtx<'_>,
) -> bool {
    let plc = ctx.plc;
    let x = points[v as usize];
    let score = |points: &[[f64; 3]]| -> (f64, f64, bool) {
        let (mut d, mut j, mut pos) = (f64::INFINITY, f64::INFINITY, true);
        for &t in star {
            let t = tets[t as usize];
            pos &= positive(points, t);
            d = d.min(min_dih(points, t));
            j = j.min(sj(points, t));
        }
        (d, j, pos)
    };
    let (d0, j0, _) = score(points);
    // surface normal, edge length, triangle normals before
    let before: Vec<[f64; 3]> = tris.iter().map(|&f| tri_normal(points, plc[f as usize])).collect();
    let inner = tris.is_empty();
    let Some(frame) = Frame::of(points, tets, star, plc, tris, &before, v) else { return false };
    let step = frame.step(if inner { 0.5 } else { max_move_fraction });
    let nrm = frame.normal;
    // towards the ideal apex of the worst tetrahedron of the star
    let worst = star.iter().copied().min_by(|&a, &b| {
        min_dih(points, tets[a as usize]).total_cmp(&min_dih(points, tets[b as usize])).then(a.cmp(&b))
    });
    let mut dirs = if inner {
        // an interior point may go anywhere its star stays valid: along the axes and the
        // cube's diagonals too
        let mut d = axes();
        let r = 1.0 / 3f64.sqrt();
        d.extend((0..8).map(|i| [0, 1, 2].map(|k| if i >> k & 1 == 1 { r } else { -r })));
        d
    } else {
        // along the normal, and along the surface: towards each surface neighbour, in the
        // tangent plane
        let mut d = vec![nrm, nrm.map(|c| -c)];
        d.extend(tangent_dirs(points, plc, tris, v, nrm));
        d
    };
    if let Some(w) = worst {
        let t = tets[w as usize];
        let f: Vec<[f64; 3]> = t.iter().filter(|&&u| u != v).map(|&u| points[u as usize]).collect();
        let mut fn_ = cross(sub(f[1], f[0]), sub(f[2], f[0]));
        if dot(fn_, sub(x, f[0])) < 0.0 {
            fn_ = fn_.map(|c| -c);
        }
        let l = norm(fn_);
        let e = (norm(sub(f[1], f[0])) + norm(sub(f[2], f[1])) + norm(sub(f[0], f[2]))) / 3.0;
        if l > 0.0 {
            let apex = [0, 1, 2].map(|k| (f[0][k] + f[1][k] + f[2][k]) / 3.0 + fn_[k] / l * e * (2.0f64 / 3.0).sqrt());
            let d = sub(apex, x);
            let ld = norm(d);
            if ld > 0.0 {
                dirs.push(d.map(|c| c / ld));
            }
        }
    }
    let mut best: Option<([f64; 3], f64)> = None;
    for dir in &dirs {
        for s in if inner { &[0.05, 0.1, 0.25, 0.5, 1.0][..] } else { &[0.25, 0.5, 1.0][..] } {
            let s = *s;
            let p = [0, 1, 2].map(|k| x[k] + s * step * dir[k]);
            points[v as usize] = p;
            let (d, j, pos) = score(points);
            if pos
                && tris_kept(points, plc, tris, &before, 0.5)
                && j >= J_KEEP * j0
                && d > d0 + 1e-9
                && best.is_none_or(|b| d > b.1)
                && (inner || (clear(x, p) && ctx.untangled(points, tris)))
            {
                best = Some((p, d));
            }
        }
    }
    points[v as usize] = best.map_or(x, |b| b.0);
    best.is_some()
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::spatial::TriangleBvh;
    use calcmesh_mesh::tet::orient;

    /// Points, tetrahedra, surface triangles, movable surface vertices.
    type Solid = (Vec<[f64; 3]>, Vec<[u32; 4]>, Vec<[u32; 3]>, Vec<bool>);

    /// A slab z ∈ [0, ½] over the unit square, six tetrahedra around the diagonal 0–6: the
    /// bottom corners are fixed (heart nodes), the top four free; top corner 6 is pushed
    /// down to `dip`, almost into the bottom plane, so the tetrahedra at it are slivers.
    fn slab(dip: f64) -> Solid {
        let h = 0.5;
        let mut p = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, h],
            [1.0, 0.0, h],
            [1.0, 1.0, h],
            [0.0, 1.0, h],
        ];
        p[6][2] = dip;
        // a cube split into 6 positive tetrahedra around the diagonal 0–6
        let mut tets = vec![[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]];
        for t in tets.iter_mut() {
            let q = t.map(|v| p[v as usize]);
            if orient(q[0], q[1], q[2], q[3]) < 0.0 {
                t.swap(0, 1);
            }
        }
        let mut count = std::collections::BTreeMap::new();
        for t in &tets {
            for k in 0..4 {
                let mut f: Vec<u32> = (0..4).filter(|&j| j != k).map(|j| t[j]).collect();
                f.sort_unstable();
                *count.entry([f[0], f[1], f[2]]).or_insert(0) += 1;
            }
        }
        let plc: Vec<[u32; 3]> = count.into_iter().filter(|(_, c)| *c == 1).map(|(f, _)| f).collect();
        let movable = (0..8).map(|v| v >= 4).collect();
        (p, tets, plc, movable)
    }

    #[test]
    fn a_free_corner_near_the_heart_plane_is_lifted_and_fixed_vertices_stay() {
        let (mut p, tets, plc, movable) = slab(0.01);
        let orig = p.clone();
        let st = nudge(&mut p, &tets, &plc, &movable, 5.0, 0.3, &|_, _| true);
        assert!(st.moves > 0, "{st:?}");
        assert!(st.min_dihedral_after_deg > st.min_dihedral_before_deg + 1.0, "{st:?}");
        assert!(st.max_move_mm <= 0.3 * 1.5 + 1e-12, "{st:?}");
        assert_eq!(&p[..4], &orig[..4], "a fixed vertex moved");
        assert!(tets.iter().all(|&t| positive(&p, t)));
        // the guard is obeyed: a refusing guard means nothing moves
        let mut q = orig.clone();
        let st = nudge(&mut q, &tets, &plc, &movable, 5.0, 0.3, &|_, _| false);
        assert_eq!((st.moves, q), (0, orig.clone()));
        // nothing to do above the bound, and 0 turns it off
        let mut q = orig.clone();
        assert_eq!(nudge(&mut q, &tets, &plc, &movable, 0.0, 0.3, &|_, _| true).moves, 0);
        assert_eq!(q, orig);
    }

    #[test]
    fn an_interior_point_next_to_a_face_moves_and_the_surface_stays() {
        // a regular tetrahedron split at an interior point just above its bottom face
        let p0 = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, 3f64.sqrt() / 2.0, 0.0],
            [0.5, 3f64.sqrt() / 6.0, (2.0f64 / 3.0).sqrt()],
            [0.5, 3f64.sqrt() / 6.0, 0.004],
        ];
        let mut tets = vec![[0, 1, 2, 4], [0, 1, 4, 3], [1, 2, 4, 3], [2, 0, 4, 3]];
        for t in tets.iter_mut() {
            let q = t.map(|v| p0[v as usize]);
            if orient(q[0], q[1], q[2], q[3]) < 0.0 {
                t.swap(0, 1);
            }
        }
        let plc = vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]];
        let mut p = p0.clone();
        // every surface vertex is a heart node here: only the interior point may move
        let st = nudge(&mut p, &tets, &plc, &[false; 4], 5.0, 0.1, &|_, _| false);
        assert!(st.moves > 0 && st.min_dihedral_after_deg > st.min_dihedral_before_deg + 1.0, "{st:?}");
        assert_eq!(&p[..4], &p0[..4], "a surface vertex moved");
        assert_eq!(st.max_move_mm, 0.0, "max_move_mm counts surface vertices only");
        assert!(tets.iter().all(|&t| positive(&p, t)));
    }

    #[test]
    fn a_move_keeps_the_star_positive_and_its_smallest_scaled_jacobian_within_j_keep() {
        // an interior point inside a jittered octahedron (its star: 8 tetrahedra), moved off
        // the centre: stars of many shapes, from a fixed LCG
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = move || {
            state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let dirs =
            [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];
        let faces: [[u32; 3]; 8] =
            [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]];
        let (mut moves, mut bound) = (0, 0);
        for case in 0..400 {
            let mut p: Vec<[f64; 3]> =
                dirs.iter().map(|d| d.map(|c: f64| c * (1.0 + 0.8 * rnd()) + 0.3 * rnd())).collect();
            p.push([0.6 * rnd(), 0.6 * rnd(), 0.6 * rnd()]);
            let v = 6u32;
            let mut tets: Vec<[u32; 4]> = faces.iter().map(|f| [f[0], f[1], f[2], v]).collect();
            for t in tets.iter_mut() {
                if !positive(&p, *t) {
                    t.swap(0, 1);
                }
            }
            // a star (the point inside the link) only when all faces see it the same way
            let same = faces.iter().zip(&tets).filter(|(f, t)| t[..3] == f[..]).count();
            if same != 0 && same != 8 {
                continue;
            }
            let star: Vec<u32> = (0..8).collect();
            let star_min = |p: &[[f64; 3]], f: fn(&[[f64; 3]], [u32; 4]) -> f64| {
                star.iter().map(|&t| f(p, tets[t as usize])).fold(f64::INFINITY, f64::min)
            };
            let (d0, j0) = (star_min(&p, min_dih), star_min(&p, sj));
            let plc: Vec<[u32; 3]> = faces.to_vec();
            let bvh = TriangleBvh::from_slices(&p[..6], &plc);
            let ctx = SurfaceCtx { plc: &plc, bvh: &bvh, drift: 0.0 };
            let before = p.clone();
            if !try_vertex(&mut p, &tets, &star, &[], v, 0.1, &|_, _| true, &ctx) {
                assert_eq!(p, before, "case {case}: no move, but the points changed");
                continue;
            }
            moves += 1;
            let j = star_min(&p, sj);
            bound += (j < j0) as usize;
            assert!(star_min(&p, min_dih) > d0, "case {case}: the star's smallest angle did not rise");
            assert!(j >= J_KEEP * j0, "case {case}: |J| {j} < {J_KEEP} × {j0}");
            assert!(star.iter().all(|&t| positive(&p, tets[t as usize])), "case {case}: a tetrahedron flipped");
            assert_eq!(&p[..6], &before[..6], "case {case}: a link vertex moved");
        }
        // the rule is exercised: some moves trade |J| for the angle
        assert!(moves >= 50 && bound >= 5, "{moves} moves, {bound} of them lowering |J|");
    }

    #[test]
    fn nudging_is_deterministic() {
        let (mut a, tets, plc, movable) = slab(0.02);
        let mut b = a.clone();
        let sa = nudge(&mut a, &tets, &plc, &movable, 10.0, 0.2, &|_, _| true);
        let sb = nudge(&mut b, &tets, &plc, &movable, 10.0, 0.2, &|_, _| true);
        assert_eq!(sa, sb);
        assert!(a.iter().zip(&b).all(|(x, y)| x.map(f64::to_bits) == y.map(f64::to_bits)));
    }
}
