//! Nudging free-surface vertices out of slivers (issue 5: minimum dihedral angle), after
//! [`crate::tet_improve`] and [`crate::peel`], and smoothing them along the surface for the
//! scaled Jacobian at the end.
//!
//! What is left below 5° after TetGen and `tet_improve` lies on the surface: tetrahedra
//! whose four corners are all surface vertices, most of them with heart nodes among them
//! (`examples/diag_quality.rs`). `tet_improve` may not move a surface vertex, and peeling
//! can only take a sliver with boundary faces whose removal keeps the surface a manifold.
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
//! (TetGen's Steiner points, which `tet_improve` smooths for the scaled Jacobian, not for
//! the angle) try the ideal-apex direction, the six axis directions and the eight cube
//! diagonals, at 0.05, 0.1, ¼, ½ and 1 of half their mean edge length: they are not on
//! the surface. (On 12 phantoms, `examples/diag_quality.rs`, the per-case minimum
//! averaged 6.63° with the ideal apex alone at ¼, ½ and 1, 6.71° with the axes, 6.83° once
//! solids with cavities were nudged too, 7.18° with the two shorter steps and 7.28° with
//! the diagonals, which leaves one tetrahedron below 5°.) The position that gives the
//! star the largest smallest dihedral angle is taken when that angle rises and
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
//!
//! # Smoothing for the scaled Jacobian
//! Once the slivers are dealt with, [`smooth`] moves every free-surface vertex *along* the
//! surface (towards each surface neighbour in its tangent plane, at ¼, ½ and 1 of
//! `max_move_fraction` × its mean surface edge, then back onto the surface as it was
//! before smoothing, its closest point there) and every interior point along the six
//! axes (at ¼, ½ and 1 of a quarter of its mean edge), and takes the position with the
//! largest mean scaled Jacobian of its star when that mean rises, the star's smallest
//! scaled Jacobian does not fall, its smallest dihedral angle stays at least the smaller of
//! what it was and `keep_deg` (the sliver bound: smoothing never undoes a nudge), and the
//! surface guards above hold, with surface triangles turning by at most 26°. A sweep visits
//! every movable vertex, the next only those whose star a move changed. `tet_improve`
//! smooths TetGen's interior points before peeling for the star's *smallest* scaled
//! Jacobian and may not move a surface vertex; the free-surface vertices are DMTet's, and a
//! thin calcification's tetrahedra lean on them: on 12 phantoms
//! (`examples/diag_quality.rs`, four sweeps) the mean scaled Jacobian per case went
//! 0.579 → 0.608 (a first version without the interior points reached about 0.600), Dice
//! 0.925 as it was, HD95 0.621 → 0.624 mm. Without the way back onto the surface a tangent
//! step at a rim lifts the vertex off it, and sweep after sweep a thin slab thickens (the
//! grid slab of the unit tests, 0.5 thick, had top vertices at up to 0.93 after four
//! sweeps without it).

use calcmesh_mesh::intersect;
use calcmesh_mesh::quality::{cross, dot, norm, sub};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::tet::{min_dihedral_of as min_dih, orient, scaled_jacobian_of as sj, tets_at};
use serde::{Deserialize, Serialize};

/// Sweeps over the slivers' corners (on 12 phantoms, `examples/diag_quality.rs`: 3 gave a
/// mean per-case minimum dihedral of 4.18°, 6 gave 4.27°, 12 gave 4.29°).
pub const PASSES: usize = 6;

/// A move may lower the star's smallest scaled Jacobian to this fraction of what it was,
/// no further: both measure how flat the worst tetrahedron is, and a move that trades a
/// little of one for more of the other gets more slivers out (on 12 phantoms,
/// `examples/diag_quality.rs` with the default 10° bound: a per-case minimum dihedral of
/// 5.87° on average with 1, 6.71° with 0.9; the per-case minimum scaled Jacobian 0.0212
/// and 0.0188 on average, 0.0052 at worst with both).
pub const J_KEEP: f64 = 0.9;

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
/// stage, when the moved surface intersects itself).
pub trait PassStats {
    /// Vertex moves taken.
    fn moves(&self) -> usize;
    /// Marks every move undone: `reverted`, no move, the figures after equal to those
    /// before.
    fn revert(&mut self);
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

fn positive(points: &[[f64; 3]], t: [u32; 4]) -> bool {
    let p = t.map(|v| points[v as usize]);
    orient(p[0], p[1], p[2], p[3]) > 0.0
}

fn tri_normal(points: &[[f64; 3]], f: [u32; 3]) -> [f64; 3] {
    let p = f.map(|v| points[v as usize]);
    cross(sub(p[1], p[0]), sub(p[2], p[0]))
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

/// What the sweeps of [`nudge`] and [`smooth`] share: the tetrahedra at each point, the
/// surface triangles at each surface vertex (the first `ns` points), the starting
/// positions, and the surface for the intersection test of every move: its BVH is built
/// once, and a query box is widened by the farthest any surface vertex has moved since.
struct Sweeps<'a> {
    plc: &'a [[u32; 3]],
    around: Vec<Vec<u32>>,
    tris_at: Vec<Vec<u32>>,
    start: Vec<[f64; 3]>,
    ns: usize,
    bvh: TriangleBvh,
    drift: f64,
}

impl<'a> Sweeps<'a> {
    fn new(points: &[[f64; 3]], tets: &[[u32; 4]], plc: &'a [[u32; 3]], surface_vertices: usize) -> Self {
        let n = points.len();
        let ns = surface_vertices.min(n);
        let around = tets_at(n, tets);
        let mut tris_at: Vec<Vec<u32>> = vec![Vec::new(); surface_vertices];
        for (i, f) in plc.iter().enumerate() {
            for &v in f {
                if let Some(l) = tris_at.get_mut(v as usize) {
                    l.push(i as u32);
                }
            }
        }
        let bvh = TriangleBvh::from_slices(&points[..ns], plc);
        Sweeps { plc, around, tris_at, start: points.to_vec(), ns, bvh, drift: 0.0 }
    }

    /// Offers vertex `v` to `try_move(points, star, surface triangles, surface)`; whether
    /// it moved.
    fn visit(
        &mut self,
        points: &mut [[f64; 3]],
        v: u32,
        try_move: impl FnOnce(&mut [[f64; 3]], &[u32], &[u32], &SurfaceCtx<'_>) -> bool,
    ) -> bool {
        let tris = self.tris_at.get(v as usize).map_or(&[][..], |l| &l[..]);
        let ctx = SurfaceCtx { plc: self.plc, bvh: &self.bvh, drift: self.drift };
        let moved = try_move(points, &self.around[v as usize], tris, &ctx);
        if moved && (v as usize) < self.ns {
            self.drift = self.drift.max(norm(sub(points[v as usize], self.start[v as usize])));
        }
        moved
    }

    /// The largest distance a surface vertex is from where it started.
    fn max_move(&self, points: &[[f64; 3]]) -> f64 {
        (0..self.ns).map(|i| norm(sub(points[i], self.start[i]))).fold(0.0, f64::max)
    }
}

/// Where a vertex may go: its unit area-weighted surface normal (zero for an interior
/// point) and the lengths of its surface edges (of its star's edges for an interior
/// point).
struct Frame {
    normal: [f64; 3],
    edge_sum: f64,
    edges: usize,
}

impl Frame {
    /// `before`: the normals of the surface triangles `tris` at `v`. `None` when the vertex
    /// has no edge, or a surface vertex no normal.
    fn of(
        points: &[[f64; 3]],
        tets: &[[u32; 4]],
        star: &[u32],
        plc: &[[u32; 3]],
        tris: &[u32],
        before: &[[f64; 3]],
        v: u32,
    ) -> Option<Frame> {
        let x = points[v as usize];
        let (mut edge_sum, mut edges) = (0.0, 0);
        let corners: Vec<u32> = if tris.is_empty() {
            star.iter().flat_map(|&t| tets[t as usize]).collect()
        } else {
            tris.iter().flat_map(|&f| plc[f as usize]).collect()
        };
        for u in corners.into_iter().filter(|&u| u != v) {
            edge_sum += norm(sub(points[u as usize], x));
            edges += 1;
        }
        let mut normal = [0.0; 3];
        if !tris.is_empty() {
            for nb in before {
                normal = [0, 1, 2].map(|k| normal[k] + nb[k]);
            }
            let l = norm(normal);
            if l == 0.0 {
                return None;
            }
            normal = normal.map(|c| c / l);
        }
        (edges > 0).then_some(Frame { normal, edge_sum, edges })
    }

    /// `fraction` of the mean edge length.
    fn step(&self, fraction: f64) -> f64 {
        fraction * self.edge_sum / self.edges as f64
    }
}

/// Unit directions from surface vertex `v` towards each of its surface neighbours, in the
/// tangent plane of `normal`.
fn tangent_dirs(points: &[[f64; 3]], plc: &[[u32; 3]], tris: &[u32], v: u32, normal: [f64; 3]) -> Vec<[f64; 3]> {
    let x = points[v as usize];
    let mut nb: Vec<u32> = tris.iter().flat_map(|&f| plc[f as usize]).filter(|&u| u != v).collect();
    nb.sort_unstable();
    nb.dedup();
    nb.into_iter()
        .filter_map(|u| {
            let d = sub(points[u as usize], x);
            let d = sub(d, normal.map(|c| c * dot(d, normal)));
            let l = norm(d);
            (l > 0.0).then(|| d.map(|c| c / l))
        })
        .collect()
}

/// The six axis directions.
fn axes() -> Vec<[f64; 3]> {
    let ax = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    ax.iter().flat_map(|a| [*a, a.map(|c: f64| -c)]).collect()
}

/// Whether every surface triangle `tris` (normals `before`) keeps at least half its area
/// and turns by no more than the angle whose cosine is `cos_min`.
fn tris_kept(points: &[[f64; 3]], plc: &[[u32; 3]], tris: &[u32], before: &[[f64; 3]], cos_min: f64) -> bool {
    tris.iter().zip(before).all(|(&f, nb)| {
        let na = tri_normal(points, plc[f as usize]);
        let (la, lb) = (norm(na), norm(*nb));
        la >= 0.5 * lb && dot(na, *nb) >= cos_min * la * lb
    })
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

/// What [`smooth`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SmoothStats {
    /// Vertex moves taken (a vertex moved in two sweeps counts twice).
    pub moves: usize,
    /// The largest distance a surface vertex ended up from where it started, mm.
    pub max_move_mm: f64,
    /// Mean scaled Jacobian of the solid's tetrahedra before and after.
    pub mean_sj_before: f64,
    /// See [`SmoothStats::mean_sj_before`].
    pub mean_sj_after: f64,
    /// The moved surface intersected itself, so every move was undone (set by the caller).
    pub reverted: bool,
}

impl PassStats for SmoothStats {
    fn moves(&self) -> usize {
        self.moves
    }
    fn revert(&mut self) {
        self.reverted = true;
        self.mean_sj_after = self.mean_sj_before;
        self.max_move_mm = 0.0;
    }
}

/// Scaled Jacobian of tetrahedron `t` when it is positive (6V·√2 over the largest product
/// of the three edge lengths at a corner: every corner has the same determinant, so this is
/// [`sj`] with one determinant instead of four); the determinant (≤ 0) when it is not.
fn positive_sj(points: &[[f64; 3]], t: [u32; 4]) -> f64 {
    let p = t.map(|v| points[v as usize]);
    let (e01, e02, e03) = (sub(p[1], p[0]), sub(p[2], p[0]), sub(p[3], p[0]));
    let det = dot(e01, cross(e02, e03));
    if det <= 0.0 {
        return det;
    }
    let (l01, l02, l03) = (norm(e01), norm(e02), norm(e03));
    let (l12, l13, l23) = (norm(sub(p[2], p[1])), norm(sub(p[3], p[1])), norm(sub(p[3], p[2])));
    let l = (l01 * l02 * l03).max(l01 * l12 * l13).max(l02 * l12 * l23).max(l03 * l13 * l23);
    (det * std::f64::consts::SQRT_2 / l).min(1.0)
}

/// Smooths the free-surface and interior vertices of `points` for the scaled Jacobian (see
/// the [module docs](self)): `sweeps` sweeps, surface steps of ¼, ½ and 1 of
/// `max_move_fraction` × the vertex's mean surface edge, a star's smallest dihedral angle
/// never brought below the smaller of its value and `keep_deg`. Arguments as for
/// [`nudge`].
#[allow(clippy::too_many_arguments)]
pub fn smooth(
    points: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    plc: &[[u32; 3]],
    movable: &[bool],
    sweeps: usize,
    max_move_fraction: f64,
    keep_deg: f64,
    clear: &dyn Fn([f64; 3], [f64; 3]) -> bool,
) -> SmoothStats {
    let mean = |points: &[[f64; 3]]| tets.iter().map(|&t| sj(points, t)).sum::<f64>() / tets.len().max(1) as f64;
    let before = mean(points);
    let mut st = SmoothStats { mean_sj_before: before, mean_sj_after: before, ..Default::default() };
    if tets.is_empty() || sweeps == 0 || max_move_fraction <= 0.0 {
        return st;
    }
    let n = points.len();
    let mut sw = Sweeps::new(points, tets, plc, movable.len());
    let ns = sw.ns;
    let may_move = |v: usize| v >= ns || movable[v];
    // every vertex in the first sweep, then those whose star a move changed
    let mut active: Vec<bool> = (0..n).map(may_move).collect();
    for _ in 0..sweeps {
        let mut next = vec![false; n];
        let mut moved = 0;
        for v in (0..n as u32).filter(|&v| active[v as usize]) {
            if sw.visit(points, v, |points, star, tris, ctx| {
                smooth_vertex(points, tets, star, tris, v, max_move_fraction, keep_deg, clear, ctx)
            }) {
                moved += 1;
                for &t in &sw.around[v as usize] {
                    for u in tets[t as usize] {
                        next[u as usize] = may_move(u as usize);
                    }
                }
            }
        }
        st.moves += moved;
        active = next;
        if moved == 0 {
            break;
        }
    }
    st.max_move_mm = sw.max_move(points);
    st.mean_sj_after = mean(points);
    st
}

/// One vertex's best smoothing move (see the [module docs](self)); whether it moved.
#[allow(clippy::too_many_arguments)]
fn smooth_vertex(
    points: &mut [[f64; 3]],
    tets: &[[u32; 4]],
    star: &[u32],
    tris: &[u32],
    v: u32,
    max_move_fraction: f64,
    keep_deg: f64,
    clear: &dyn Fn([f64; 3], [f64; 3]) -> bool,
    ctx: &SurfaceCtx<'_>,
) -> bool {
    if star.is_empty() {
        return false;
    }
    let plc = ctx.plc;
    let x = points[v as usize];
    // the star's smallest and mean scaled Jacobian, or None when a tetrahedron is not positive
    let score = |points: &[[f64; 3]]| -> Option<(f64, f64)> {
        let (mut j, mut m) = (f64::INFINITY, 0.0);
        for &t in star {
            let q = positive_sj(points, tets[t as usize]);
            if q <= 0.0 {
                return None;
            }
            j = j.min(q);
            m += q;
        }
        Some((j, m / star.len() as f64))
    };
    let min_dihedral =
        |points: &[[f64; 3]]| star.iter().map(|&t| min_dih(points, tets[t as usize])).fold(f64::INFINITY, f64::min);
    let Some((j0, m0)) = score(points) else { return false };
    let floor = min_dihedral(points).min(keep_deg);
    let before: Vec<[f64; 3]> = tris.iter().map(|&f| tri_normal(points, plc[f as usize])).collect();
    let inner = tris.is_empty();
    let Some(frame) = Frame::of(points, tets, star, plc, tris, &before, v) else { return false };
    let (step, dirs) = if inner {
        (frame.step(0.25), axes())
    } else {
        (frame.step(max_move_fraction), tangent_dirs(points, plc, tris, v, frame.normal))
    };
    let mut best: Option<([f64; 3], f64)> = None;
    for dir in &dirs {
        for s in [0.25, 0.5, 1.0] {
            let mut p = [0, 1, 2].map(|k| x[k] + s * step * dir[k]);
            if !inner {
                // back onto the surface as it was before smoothing: a vertex slides on it
                // (a tangent step at a ridge or a rim would otherwise lift it off)
                match ctx.bvh.closest_point(p) {
                    Some((_, _, c)) => p = c,
                    None => continue,
                }
            }
            points[v as usize] = p;
            let Some((j, m)) = score(points) else { continue };
            if j < j0 || m <= m0 + 1e-6 || best.is_some_and(|b| m <= b.1) {
                continue;
            }
            if min_dihedral(points) >= floor
                && star.iter().all(|&t| positive(points, tets[t as usize]))
                && tris_kept(points, plc, tris, &before, SMOOTH_TURN_COS)
                && (inner || (clear(x, p) && ctx.untangled(points, tris)))
            {
                best = Some((p, m));
            }
        }
    }
    points[v as usize] = best.map_or(x, |b| b.0);
    best.is_some()
}

/// A smoothing move may turn a surface triangle by at most acos(0.9) ≈ 26° (a tangential
/// move that turns it more is leaving the surface, not sliding along it).
const SMOOTH_TURN_COS: f64 = 0.9;

/// The solid's surface triangles, their BVH at the starting positions, and the farthest a
/// surface vertex has moved since.
struct SurfaceCtx<'a> {
    plc: &'a [[u32; 3]],
    bvh: &'a TriangleBvh,
    drift: f64,
}

impl SurfaceCtx<'_> {
    /// Whether the surface triangles `tris` are free of intersections with the rest of the
    /// surface, at the current `points`.
    fn untangled(&self, points: &[[f64; 3]], tris: &[u32]) -> bool {
        let pad = self.drift + 1e-9;
        let mut ok = true;
        for &t in tris {
            let (lo, hi) = intersect::triangle_box(&self.plc[t as usize].map(|v| points[v as usize]));
            let (lo, hi) = (lo.map(|c| c - pad), hi.map(|c| c + pad));
            self.bvh.for_each_overlapping_box(lo, hi, |o| {
                if ok && o != t && intersect::triangles_intersect_in(points, self.plc, t as usize, o as usize) {
                    ok = false;
                }
            });
            if !ok {
                break;
            }
        }
        ok
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    /// A slab z ∈ [0, ½] over an n × n grid of unit squares, each cube split into the six
    /// tetrahedra of [`slab`] (they match across cubes): the bottom layer is fixed (heart
    /// nodes), the top layer free; every point is a surface vertex.
    fn grid_slab(n: u32) -> Solid {
        let m = n + 1;
        let id = |i: u32, j: u32, k: u32| k * m * m + j * m + i;
        let p: Vec<[f64; 3]> = (0..2)
            .flat_map(|k| (0..m).flat_map(move |j| (0..m).map(move |i| [i as f64, j as f64, 0.5 * k as f64])))
            .collect();
        let local = [[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]];
        let corner = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)];
        let mut tets = Vec::new();
        for j in 0..n {
            for i in 0..n {
                for l in local {
                    let mut t = l.map(|c: usize| {
                        let (di, dj, k) = corner[c];
                        id(i + di, j + dj, k)
                    });
                    if !positive(&p, t) {
                        t.swap(0, 1);
                    }
                    tets.push(t);
                }
            }
        }
        // the boundary faces, oriented outwards
        let mut faces = std::collections::BTreeMap::new();
        for t in &tets {
            for k in 0..4 {
                let mut f = [0, 1, 2, 3].map(|j| t[j]);
                f.swap(k, 3);
                let (tri, o) = ([f[0], f[1], f[2]], f[3]);
                let n = tri_normal(&p, tri);
                let tri =
                    if dot(n, sub(p[o as usize], p[tri[0] as usize])) > 0.0 { [tri[0], tri[2], tri[1]] } else { tri };
                let mut key = tri;
                key.sort_unstable();
                faces.entry(key).or_insert((tri, 0)).1 += 1;
            }
        }
        let plc: Vec<[u32; 3]> = faces.into_values().filter(|&(_, c)| c == 1).map(|(f, _)| f).collect();
        let movable = (0..p.len()).map(|v| v >= (m * m) as usize).collect();
        (p, tets, plc, movable)
    }

    fn mean_min(p: &[[f64; 3]], tets: &[[u32; 4]]) -> (f64, f64, f64) {
        let mean = tets.iter().map(|&t| sj(p, t)).sum::<f64>() / tets.len() as f64;
        let j = tets.iter().map(|&t| sj(p, t)).fold(f64::INFINITY, f64::min);
        let d = tets.iter().map(|&t| min_dih(p, t)).fold(f64::INFINITY, f64::min);
        (mean, j, d)
    }

    #[test]
    fn smoothing_slides_free_vertices_along_the_surface_and_raises_the_mean_scaled_jacobian() {
        let (mut p, tets, plc, movable) = grid_slab(2);
        // the top layer's middle vertex pushed sideways: its tetrahedra are distorted
        let mid = 9 + 4;
        p[mid] = [1.35, 0.7, 0.5];
        let orig = p.clone();
        let (mean0, j0, d0) = mean_min(&p, &tets);
        let st = smooth(&mut p, &tets, &plc, &movable, 4, 0.2, 10.0, &|_, _| true);
        let (mean1, j1, d1) = mean_min(&p, &tets);
        assert!(st.moves > 0 && mean1 > mean0 + 0.01, "{st:?}: mean |J| {mean0} → {mean1}");
        assert_eq!((st.mean_sj_before, st.mean_sj_after), (mean0, mean1));
        assert!(j1 >= j0, "the smallest |J| fell: {j0} → {j1}");
        assert!(d1 >= d0.min(10.0), "the smallest dihedral fell below the bound: {d0} → {d1}");
        assert!(tets.iter().all(|&t| positive(&p, t)), "a tetrahedron flipped");
        assert_eq!(&p[..9], &orig[..9], "a fixed vertex moved");
        // every vertex stays on the surface it started on (the slab with the middle vertex
        // pushed), the middle one in its flat top, bit for bit, nearer the centre
        let surface = TriangleBvh::from_slices(&orig, &plc);
        for (v, q) in p.iter().enumerate() {
            assert!(surface.distance(*q) < 1e-12, "vertex {v} left the surface: {:?} → {q:?}", orig[v]);
        }
        assert_eq!(p[mid][2].to_bits(), 0.5f64.to_bits(), "the middle vertex left the surface");
        let off = |q: [f64; 3]| ((q[0] - 1.0).powi(2) + (q[1] - 1.0).powi(2)).sqrt();
        assert!(off(p[mid]) < off(orig[mid]), "{:?} → {:?}", orig[mid], p[mid]);
        // a refusing guard keeps every surface vertex; 0 sweeps do nothing
        for (sweeps, guard) in [(4, false), (0, true)] {
            let mut q = orig.clone();
            let st = smooth(&mut q, &tets, &plc, &movable, sweeps, 0.2, 10.0, &|_, _| guard);
            assert_eq!((st.moves, q), (0, orig.clone()));
        }
    }

    #[test]
    fn smoothing_moves_an_interior_point_and_keeps_the_surface() {
        let p0 = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, 3f64.sqrt() / 2.0, 0.0],
            [0.5, 3f64.sqrt() / 6.0, (2.0f64 / 3.0).sqrt()],
            [0.45, 0.3, 0.15],
        ];
        let mut tets = vec![[0, 1, 2, 4], [0, 1, 4, 3], [1, 2, 4, 3], [2, 0, 4, 3]];
        for t in tets.iter_mut() {
            if !positive(&p0, *t) {
                t.swap(0, 1);
            }
        }
        let plc = vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]];
        let mut p = p0.clone();
        let (mean0, j0, _) = mean_min(&p, &tets);
        let st = smooth(&mut p, &tets, &plc, &[false; 4], 4, 0.1, 10.0, &|_, _| false);
        let (mean1, j1, _) = mean_min(&p, &tets);
        assert!(st.moves > 0 && mean1 > mean0 && j1 >= j0, "{st:?}: {mean0} → {mean1}, min {j0} → {j1}");
        assert_eq!(&p[..4], &p0[..4], "a surface vertex moved");
        assert_eq!(st.max_move_mm, 0.0, "max_move_mm counts surface vertices only");
        assert!(tets.iter().all(|&t| positive(&p, t)));
    }

    #[test]
    fn positive_sj_is_the_scaled_jacobian_of_a_positive_tetrahedron() {
        let (p, tets, _, _) = grid_slab(2);
        let mut p = p;
        p[13] = [1.35, 0.7, 0.45];
        for &t in &tets {
            let (a, b) = (positive_sj(&p, t), sj(&p, t));
            assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{t:?}: {a} against {b}");
            let flipped = [t[1], t[0], t[2], t[3]];
            assert!(positive_sj(&p, flipped) <= 0.0);
        }
    }

    #[test]
    fn smoothing_is_deterministic() {
        let (mut a, tets, plc, movable) = grid_slab(3);
        a[16 + 5] = [1.2, 1.3, 0.5];
        a[16 + 10] = [1.8, 2.3, 0.5];
        let mut b = a.clone();
        let sa = smooth(&mut a, &tets, &plc, &movable, 4, 0.2, 10.0, &|_, _| true);
        let sb = smooth(&mut b, &tets, &plc, &movable, 4, 0.2, 10.0, &|_, _| true);
        assert!(sa.moves > 0);
        assert_eq!(sa, sb);
        assert!(a.iter().zip(&b).all(|(x, y)| x.map(f64::to_bits) == y.map(f64::to_bits)));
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
