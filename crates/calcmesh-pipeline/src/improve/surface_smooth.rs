//! Smoothing for the scaled Jacobian, the schedule's last pass (issue 5: mean scaled
//! Jacobian).
//!
//! Once the slivers are dealt with, [`smooth`] moves every free-surface vertex *along* the
//! surface (towards each surface neighbour in its tangent plane, at ¼, ½ and 1 of
//! `max_move_fraction` × its mean surface edge, then back onto the surface as it was
//! before smoothing, its closest point there) and every interior point along the six
//! axes (at ¼, ½ and 1 of a quarter of its mean edge), and takes the position with the
//! largest mean scaled Jacobian of its star when that mean rises, the star's smallest
//! scaled Jacobian does not fall, its smallest dihedral angle stays at least the smaller of
//! what it was and `keep_deg` (the sliver bound: smoothing never undoes a nudge), and the
//! surface guards of [`super::nudge`] hold, with surface triangles turning by at most 26°.
//! A sweep visits every movable vertex, the next only those whose star a move changed.
//!
//! [`super::interior`] smooths TetGen's interior points before peeling for the star's
//! *smallest* scaled Jacobian and may not move a surface vertex; the free-surface vertices
//! are DMTet's, and a thin calcification's tetrahedra lean on them. Without the way back
//! onto the surface a tangent step at a rim lifts the vertex off it, and sweep after sweep
//! a thin slab thickens.

use super::common::PassStats;
use super::moves::{axes, positive, tangent_dirs, tri_normal, tris_kept, Frame, SurfaceCtx, Sweeps};
use calcmesh_mesh::quality::{cross, dot, norm, sub};
use calcmesh_mesh::tet::{min_dihedral_of as min_dih, scaled_jacobian_of as sj};
use serde::{Deserialize, Serialize};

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
/// [`super::nudge::nudge`].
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

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::spatial::TriangleBvh;

    /// Points, tetrahedra, surface triangles, movable surface vertices.
    type Solid = (Vec<[f64; 3]>, Vec<[u32; 4]>, Vec<[u32; 3]>, Vec<bool>);

    /// A slab z ∈ [0, ½] over an n × n grid of unit squares, each cube split into the six
    /// tetrahedra around its diagonal 0–6 (they match across cubes): the bottom layer is fixed (heart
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
}
