//! Exact closed-set predicates on points, segments and triangles: the geometry under the
//! self-intersection search and under the BVH's segment and inside queries.
//!
//! Every decision is the sign of Shewchuk's adaptive `orient3d` or `orient2d` (the `robust`
//! crate) on the input coordinates; nothing is constructed and there is no tolerance. The
//! case analysis and why each case is exact are written in the docs of the `intersect`
//! module, which re-exports the public predicates.

use robust::{orient2d, orient3d, Coord, Coord3D};

pub(crate) type P3 = [f64; 3];
pub(crate) type P2 = [f64; 2];

#[inline]
pub(crate) fn o3(a: P3, b: P3, c: P3, d: P3) -> f64 {
    let c3 = |p: P3| Coord3D { x: p[0], y: p[1], z: p[2] };
    orient3d(c3(a), c3(b), c3(c), c3(d))
}

#[inline]
pub(crate) fn o2(a: P2, b: P2, c: P2) -> f64 {
    let c2 = |p: P2| Coord { x: p[0], y: p[1] };
    orient2d(c2(a), c2(b), c2(c))
}

/// Sign as -1, 0, 1 (NaN counts as 0).
#[inline]
pub(crate) fn sgn(x: f64) -> i8 {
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
pub(crate) fn proj(p: P3, k: usize) -> P2 {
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
pub(crate) fn segment_triangle(p: P3, q: P3, t: &[P3; 3], op: f64, oq: f64) -> bool {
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
