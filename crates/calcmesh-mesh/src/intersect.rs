//! Robust triangle–triangle intersection and surface self-intersection tests.
//!
//! Every decision is a sign of an exact predicate: Shewchuk's adaptive `orient3d` and
//! `orient2d` from the `robust` crate, evaluated on the input coordinates (no
//! constructed points, no tolerance). Triangles are closed sets: touching counts as
//! intersecting.
//!
//! # Method
//!
//! Two closed triangles (or segments, for degenerate ones) meet iff an edge of one meets
//! the other: the intersection is convex, and any of its extreme points lies on the
//! boundary of one of the two. A segment `pq` meets triangle `abc`:
//!
//! * when `p` and `q` are strictly on the same side of the plane of `abc` — never;
//! * when the segment crosses or touches the plane at one point — iff the three
//!   orientations `orient3d(p, q, ·, ·)` over the edges of `abc` do not have strictly
//!   opposite signs (the line passes through the closed triangle);
//! * when everything is coplanar — iff the 2-D test succeeds in each of the three
//!   coordinate projections. Projecting loses nothing where it is one-to-one on the common
//!   plane (one projection always is) and can only add contacts where it is not, so the
//!   conjunction is exact.
//!
//! A degenerate triangle (collinear corners, found exactly) is the union of its edges.
//!
//! # Shared topology
//!
//! [`self_intersections`] does not count contact that the mesh connectivity implies.
//! Triangles with a common edge meet beyond it only when they are coplanar and on the
//! same side of it (a fold-over). Triangles with one common vertex `v` meet elsewhere
//! iff the edge of either opposite `v` meets the other triangle (the far end of their
//! intersection lies on such an edge). Triangles with the same three vertices are
//! duplicates and always intersect. A triangle with a repeated vertex index is tested by
//! geometry alone. Zero-area triangles whose opposite edge passes through the shared
//! vertex are reported with their neighbours, which is what a PLC check wants.
//!
//! # Cost
//!
//! Candidates come from a [`TriangleBvh`] over the triangles' bounding boxes (closed box
//! overlap); each triangle queries the tree in parallel (rayon) and keeps partners with a
//! larger index. O(F log F + K) for K candidate pairs, no O(F²) step. Measured (process
//! CPU time, shared 2-core machine): 82k-triangle sphere 0.12 s, 328k-triangle sphere
//! 0.62 s; `cargo test -p calcmesh-mesh --test intersect -- --ignored --nocapture bench_`.

use crate::spatial::TriangleBvh;
use crate::TriSurface;
use rayon::prelude::*;
use robust::{orient2d, orient3d, Coord, Coord3D};

type P3 = [f64; 3];
type P2 = [f64; 2];

#[inline]
fn o3(a: P3, b: P3, c: P3, d: P3) -> f64 {
    let c3 = |p: P3| Coord3D { x: p[0], y: p[1], z: p[2] };
    orient3d(c3(a), c3(b), c3(c), c3(d))
}

#[inline]
fn o2(a: P2, b: P2, c: P2) -> f64 {
    let c2 = |p: P2| Coord { x: p[0], y: p[1] };
    orient2d(c2(a), c2(b), c2(c))
}

/// Sign as -1, 0, 1 (NaN counts as 0).
#[inline]
fn sgn(x: f64) -> i8 {
    if x > 0.0 {
        1
    } else if x < 0.0 {
        -1
    } else {
        0
    }
}

/// Drops coordinate `k`.
#[inline]
fn proj(p: P3, k: usize) -> P2 {
    match k {
        0 => [p[1], p[2]],
        1 => [p[0], p[2]],
        _ => [p[0], p[1]],
    }
}

// ----- 2-D predicates on closed sets ---------------------------------------------------

/// `p` on the closed segment `ab` (a point when `a == b`).
#[inline]
fn on_segment_2d(p: P2, a: P2, b: P2) -> bool {
    o2(a, b, p) == 0.0
        && p[0] >= a[0].min(b[0])
        && p[0] <= a[0].max(b[0])
        && p[1] >= a[1].min(b[1])
        && p[1] <= a[1].max(b[1])
}

/// Closed segments `pq` and `ab` meet.
fn segments_meet_2d(p: P2, q: P2, a: P2, b: P2) -> bool {
    let (d1, d2) = (sgn(o2(a, b, p)), sgn(o2(a, b, q)));
    let (d3, d4) = (sgn(o2(p, q, a)), sgn(o2(p, q, b)));
    if d1 * d2 < 0 && d3 * d4 < 0 {
        return true;
    }
    (d1 == 0 && on_segment_2d(p, a, b))
        || (d2 == 0 && on_segment_2d(q, a, b))
        || (d3 == 0 && on_segment_2d(a, p, q))
        || (d4 == 0 && on_segment_2d(b, p, q))
}

/// `p` in the closed triangle `abc` (any orientation, possibly degenerate).
fn point_in_triangle_2d(p: P2, a: P2, b: P2, c: P2) -> bool {
    let d = sgn(o2(a, b, c));
    if d == 0 {
        return on_segment_2d(p, a, b) || on_segment_2d(p, b, c) || on_segment_2d(p, c, a);
    }
    let s = [sgn(o2(a, b, p)), sgn(o2(b, c, p)), sgn(o2(c, a, p))];
    s.iter().all(|&x| x * d >= 0)
}

/// Closed segment `pq` meets closed triangle `abc` in 2-D.
fn segment_triangle_2d(p: P2, q: P2, a: P2, b: P2, c: P2) -> bool {
    point_in_triangle_2d(p, a, b, c)
        || point_in_triangle_2d(q, a, b, c)
        || segments_meet_2d(p, q, a, b)
        || segments_meet_2d(p, q, b, c)
        || segments_meet_2d(p, q, c, a)
}

// ----- 3-D predicates -------------------------------------------------------------------

/// The corners are collinear (or coincide), exactly.
#[inline]
fn collinear(a: P3, b: P3, c: P3) -> bool {
    (0..3).all(|k| o2(proj(a, k), proj(b, k), proj(c, k)) == 0.0)
}

/// Closed segments `pq`, `ab` in 3-D meet.
fn segments_meet_3d(p: P3, q: P3, a: P3, b: P3) -> bool {
    o3(p, q, a, b) == 0.0 && (0..3).all(|k| segments_meet_2d(proj(p, k), proj(q, k), proj(a, k), proj(b, k)))
}

/// Closed segment `pq` meets closed triangle `t`; `op`, `oq` are `orient3d(t, p)`,
/// `orient3d(t, q)` (exactly 0 for a degenerate triangle, whose collinearity is only
/// checked when both are 0).
fn segment_triangle(p: P3, q: P3, t: &[P3; 3], op: f64, oq: f64) -> bool {
    let [a, b, c] = *t;
    let (sp, sq) = (sgn(op), sgn(oq));
    if sp * sq > 0 {
        return false;
    }
    if sp == 0 && sq == 0 {
        if collinear(a, b, c) {
            return segments_meet_3d(p, q, a, b) || segments_meet_3d(p, q, b, c) || segments_meet_3d(p, q, c, a);
        }
        return (0..3).all(|k| segment_triangle_2d(proj(p, k), proj(q, k), proj(a, k), proj(b, k), proj(c, k)));
    }
    let s = [sgn(o3(p, q, a, b)), sgn(o3(p, q, b, c)), sgn(o3(p, q, c, a))];
    s.iter().all(|&x| x >= 0) || s.iter().all(|&x| x <= 0)
}

/// Closed segment `pq` meets the closed triangle `t` (exact).
pub fn segment_intersects_triangle(p: [f64; 3], q: [f64; 3], t: [[f64; 3]; 3]) -> bool {
    segment_triangle(p, q, &t, o3(t[0], t[1], t[2], p), o3(t[0], t[1], t[2], q))
}

/// Whether two closed triangles intersect (exact; touching at a point counts).
///
/// ```
/// use calcmesh_mesh::intersect::triangles_intersect;
/// let a = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
/// // touches a's edge at one point from above
/// let b = [[0.5, 0.0, 0.0], [0.5, 0.0, 1.0], [0.5, 1.0, 1.0]];
/// assert!(triangles_intersect(a, b));
/// let c = [[0.0, 0.0, 1e-300], [1.0, 0.0, 1e-300], [0.0, 1.0, 1e-300]];
/// assert!(!triangles_intersect(a, c));
/// ```
pub fn triangles_intersect(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> bool {
    // orientations of each triangle's corners against the other's plane
    let ob = b.map(|p| o3(a[0], a[1], a[2], p));
    let oa = a.map(|p| o3(b[0], b[1], b[2], p));
    let strictly_one_side = |o: &[f64; 3]| o.iter().all(|&x| x > 0.0) || o.iter().all(|&x| x < 0.0);
    if strictly_one_side(&ob) || strictly_one_side(&oa) {
        return false;
    }
    (0..3).any(|k| {
        let l = (k + 1) % 3;
        segment_triangle(a[k], a[l], &b, oa[k], oa[l]) || segment_triangle(b[k], b[l], &a, ob[k], ob[l])
    })
}

/// Triangles `i` and `j` of `s` intersect other than in the connectivity they share.
fn pair_intersects(s: &TriSurface, i: usize, j: usize) -> bool {
    triangles_intersect_in(&s.vertices, &s.triangles, i, j)
}

/// Triangles `i` and `j` of the surface (`vertices`, `triangles`) intersect other than in
/// the connectivity they share (the pair test of [`self_intersections`], on slices, for a
/// caller whose vertices live elsewhere).
pub fn triangles_intersect_in(vertices: &[P3], triangles: &[[u32; 3]], i: usize, j: usize) -> bool {
    let (ti, tj) = (triangles[i], triangles[j]);
    let corners = |t: [u32; 3]| t.map(|v| vertices[v as usize]);
    let (a, b) = (corners(ti), corners(tj));
    let distinct = |t: [u32; 3]| t[0] != t[1] && t[1] != t[2] && t[0] != t[2];
    if !distinct(ti) || !distinct(tj) {
        return triangles_intersect(a, b);
    }
    // shared[k]: corner k of i is corner shared[k] of j
    let shared: [Option<usize>; 3] = ti.map(|v| tj.iter().position(|&w| w == v));
    match shared.iter().filter(|x| x.is_some()).count() {
        0 => triangles_intersect(a, b),
        1 => {
            let ka = shared.iter().position(|x| x.is_some()).unwrap();
            let kb = shared[ka].unwrap();
            let (a1, a2) = (a[(ka + 1) % 3], a[(ka + 2) % 3]);
            let (b1, b2) = (b[(kb + 1) % 3], b[(kb + 2) % 3]);
            let orient = |t: &[P3; 3], p: P3| o3(t[0], t[1], t[2], p);
            segment_triangle(a1, a2, &b, orient(&b, a1), orient(&b, a2))
                || segment_triangle(b1, b2, &a, orient(&a, b1), orient(&a, b2))
        }
        2 => {
            let ka = shared.iter().position(|x| x.is_none()).unwrap();
            let u = a[(ka + 1) % 3];
            let w = a[(ka + 2) % 3];
            let pa = a[ka];
            let kb = (0..3).find(|&k| !ti.contains(&tj[k])).unwrap();
            let pb = b[kb];
            if o3(u, w, pa, pb) != 0.0 {
                return false; // two planes through the edge meet only in it
            }
            // coplanar: a fold-over iff both apexes are strictly on the same side of uw,
            // decided in a projection where one of the triangles keeps its area
            for k in 0..3 {
                let (su, sw) = (proj(u, k), proj(w, k));
                let (sa, sb) = (sgn(o2(su, sw, proj(pa, k))), sgn(o2(su, sw, proj(pb, k))));
                if sa != 0 || sb != 0 {
                    return sa * sb > 0;
                }
            }
            false
        }
        _ => true,
    }
}

/// Pairs `[i, j]` (`i < j`, sorted, no repeats) of triangles of `s` that intersect other
/// than in their shared connectivity (see the [module docs](self)); empty for a clean
/// surface. Geometrically coincident vertices with different indices count as contact.
///
/// Triangles with a vertex index out of range are ignored (check
/// [`TriSurface::validate`] first). O(F log F + K), parallel.
pub fn self_intersections(s: &TriSurface) -> Vec<[u32; 2]> {
    let bvh = TriangleBvh::new(s);
    self_intersections_with(s, &bvh)
}

/// [`self_intersections`] reusing a [`TriangleBvh`] built over `s`.
pub fn self_intersections_with(s: &TriSurface, bvh: &TriangleBvh) -> Vec<[u32; 2]> {
    let nv = s.num_vertices();
    let n = s.num_triangles();
    let valid = |t: usize| s.triangles[t].iter().all(|&v| (v as usize) < nv);
    let mut pairs: Vec<[u32; 2]> = (0..n)
        .into_par_iter()
        .with_min_len(64)
        .fold(Vec::new, |mut acc, i| {
            if !valid(i) {
                return acc;
            }
            let (lo, hi) = triangle_box(&s.corners(i));
            bvh.for_each_overlapping_box(lo, hi, |j| {
                let j = j as usize;
                if j > i && pair_intersects(s, i, j) {
                    acc.push([i as u32, j as u32]);
                }
            });
            acc
        })
        .reduce(Vec::new, |mut a, mut b| {
            a.append(&mut b);
            a
        });
    pairs.par_sort_unstable();
    pairs.dedup();
    pairs
}

/// Bounding box of three points.
#[inline]
pub fn triangle_box(t: &[P3; 3]) -> (P3, P3) {
    let mut lo = t[0];
    let mut hi = t[0];
    for p in &t[1..] {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// Brute-force O(F²) reference of [`self_intersections`], for tests on small inputs.
#[doc(hidden)]
pub fn self_intersections_brute_force(s: &TriSurface) -> Vec<[u32; 2]> {
    let n = s.num_triangles();
    let mut out = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            if pair_intersects(s, i, j) {
                out.push([i as u32, j as u32]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: [[f64; 3]; 3] = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];

    #[test]
    fn piercing_and_separated_triangles() {
        let pierce = [[0.2, 0.2, -1.0], [0.3, 0.2, 1.0], [0.2, 0.3, 1.0]];
        assert!(triangles_intersect(A, pierce));
        assert!(triangles_intersect(pierce, A));
        let above = pierce.map(|p| [p[0], p[1], p[2] + 2.5]);
        assert!(!triangles_intersect(A, above));
        // plane crossing but beside the triangle
        let beside = pierce.map(|p| [p[0] + 2.0, p[1], p[2]]);
        assert!(!triangles_intersect(A, beside));
    }

    #[test]
    fn touching_at_a_vertex_counts() {
        let b = [[1.0, 0.0, 0.0], [2.0, 0.0, 1.0], [2.0, 1.0, 1.0]];
        assert!(triangles_intersect(A, b));
        let b_off = b.map(|p| [p[0] + 1e-12, p[1], p[2]]);
        assert!(!triangles_intersect(A, b_off));
    }

    #[test]
    fn coplanar_cases() {
        // overlapping
        let b = [[0.25, 0.25, 0.0], [2.0, 0.25, 0.0], [0.25, 2.0, 0.0]];
        assert!(triangles_intersect(A, b));
        // one inside the other, no edge crossing
        let inner = [[0.1, 0.1, 0.0], [0.2, 0.1, 0.0], [0.1, 0.2, 0.0]];
        assert!(triangles_intersect(A, inner));
        assert!(triangles_intersect(inner, A));
        // disjoint, beyond the hypotenuse
        let far = [[0.6, 0.6, 0.0], [1.0, 0.6, 0.0], [0.6, 1.0, 0.0]];
        assert!(!triangles_intersect(A, far));
        // exactly touching the hypotenuse at its midpoint
        let touch = [[0.5, 0.5, 0.0], [1.0, 0.5, 0.0], [0.5, 1.0, 0.0]];
        assert!(triangles_intersect(A, touch));
    }

    #[test]
    fn degenerate_triangles_are_segments() {
        // a vertical needle through A's interior, on its hypotenuse, and beside it
        let needle = |x: f64, y: f64| [[x, y, -1.0], [x, y, 0.5], [x, y, 1.0]];
        assert!(triangles_intersect(A, needle(0.25, 0.25)));
        assert!(triangles_intersect(needle(0.5, 0.5), A));
        assert!(!triangles_intersect(A, needle(0.75, 0.75)));
        // a needle lying in A's plane, crossing its edge
        let flat = [[-0.5, 0.25, 0.0], [0.0, 0.25, 0.0], [0.5, 0.25, 0.0]];
        assert!(triangles_intersect(A, flat));
        let flat_out = flat.map(|p| [p[0], p[1] + 1.0, 0.0]);
        assert!(!triangles_intersect(flat_out, A));
    }

    #[test]
    fn skew_segment_against_a_collinear_triangle() {
        // collinear "triangle" along x; a segment passing above it, skew
        let t = [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]];
        assert!(!segment_intersects_triangle([0.5, -1.0, 1.0], [0.5, 1.0, 1.0], t));
        assert!(segment_intersects_triangle([0.5, -1.0, 0.0], [0.5, 1.0, 0.0], t));
    }
}
