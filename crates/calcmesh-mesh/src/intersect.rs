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

use crate::predicates::{o2, o3, proj, segment_triangle, sgn, P3};
pub use crate::predicates::{segment_intersects_triangle, triangle_box, triangles_intersect};
use crate::spatial::TriangleBvh;
use crate::TriSurface;
use rayon::prelude::*;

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
