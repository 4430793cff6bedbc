//! Checks made before TetGen runs, so that malformed input gets an error that names the
//! point or triangle instead of a TetGen crash or a vague TetGen code.

use crate::Plc;

/// Largest count passed to TetGen's `int` fields (3 ints per triangle must fit too).
const MAX_COUNT: usize = (i32::MAX / 4) as usize;

fn finite(p: &[f64; 3]) -> bool {
    p.iter().all(|c| c.is_finite())
}

/// Exact: the three points are collinear iff all three coordinate-plane projections are.
fn collinear(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> bool {
    use robust::{orient2d, Coord};
    let proj = |p: [f64; 3], i: usize, j: usize| Coord { x: p[i], y: p[j] };
    [(0, 1), (1, 2), (2, 0)].iter().all(|&(i, j)| orient2d(proj(a, i, j), proj(b, i, j), proj(c, i, j)) == 0.0)
}

/// Validates `plc`; `uses_plc` tells whether the switches contain `p` (facets are used).
pub(crate) fn check(plc: &Plc, uses_plc: bool) -> Result<(), String> {
    let n = plc.points.len();
    if n < 4 {
        return Err(format!("TetGen needs at least 4 points; the PLC has {n}"));
    }
    for (what, len) in [
        ("points", n),
        ("triangles", plc.triangles.len()),
        ("holes", plc.holes.len()),
        ("regions", plc.regions.len()),
        ("extra points", plc.extra_points.len()),
    ] {
        if len > MAX_COUNT {
            return Err(format!("too many {what} for TetGen: {len} (at most {MAX_COUNT})"));
        }
    }
    if let Some(i) = plc.points.iter().position(|p| !finite(p)) {
        return Err(format!("point {i} has a non-finite coordinate {:?}", plc.points[i]));
    }
    check_extent(plc)?;
    check_duplicate_points(plc)?;

    if !plc.triangle_markers.is_empty() && plc.triangle_markers.len() != plc.triangles.len() {
        return Err(format!(
            "triangle_markers has {} entries but there are {} triangles (give one marker per triangle, or none)",
            plc.triangle_markers.len(),
            plc.triangles.len()
        ));
    }
    for (t, tri) in plc.triangles.iter().enumerate() {
        if let Some(&v) = tri.iter().find(|&&v| v as usize >= n) {
            return Err(format!("triangle {t} {tri:?}: vertex index {v} is out of range (the PLC has {n} points)"));
        }
        if tri[0] == tri[1] || tri[1] == tri[2] || tri[0] == tri[2] {
            return Err(format!("triangle {t} {tri:?} repeats a vertex"));
        }
        let [a, b, c] = tri.map(|v| plc.points[v as usize]);
        if collinear(a, b, c) {
            return Err(format!("triangle {t} {tri:?} is degenerate: its three vertices are collinear (zero area)"));
        }
    }
    check_duplicate_triangles(plc)?;

    for (what, list) in [("hole", &plc.holes), ("extra point", &plc.extra_points)] {
        if let Some(i) = list.iter().position(|p| !finite(p)) {
            return Err(format!("{what} {i} has a non-finite coordinate {:?}", list[i]));
        }
    }
    for (i, r) in plc.regions.iter().enumerate() {
        if !finite(&r.point) {
            return Err(format!("region {i} has a non-finite seed point {:?}", r.point));
        }
        if let Some(v) = r.max_volume {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("region {i} has max_volume {v}; give a positive finite volume or None"));
            }
        }
    }
    if !plc.extra_points.is_empty() && !uses_plc {
        return Err("extra_points are inserted into a PLC mesh (switch p); without p, add them to points".into());
    }
    Ok(())
}

fn check_extent(plc: &Plc) -> Result<(), String> {
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        let lo = plc.points.iter().map(|p| p[axis]).fold(f64::INFINITY, f64::min);
        let hi = plc.points.iter().map(|p| p[axis]).fold(f64::NEG_INFINITY, f64::max);
        if lo >= hi {
            return Err(format!(
                "all points lie in the plane {name} = {lo}; TetGen needs points spanning all three axes"
            ));
        }
    }
    Ok(())
}

fn check_duplicate_points(plc: &Plc) -> Result<(), String> {
    // `+ 0.0` turns -0.0 into 0.0, so equal coordinates are equal bit patterns.
    let key = |i: u32| plc.points[i as usize].map(|c| (c + 0.0).to_bits());
    let mut order: Vec<u32> = (0..plc.points.len() as u32).collect();
    order.sort_unstable_by_key(|&i| (key(i), i));
    for w in order.windows(2) {
        if key(w[0]) == key(w[1]) {
            let (a, b) = (w[0].min(w[1]), w[0].max(w[1]));
            return Err(format!(
                "points {a} and {b} are identical ({:?}); merge them and renumber the triangles",
                plc.points[a as usize]
            ));
        }
    }
    Ok(())
}

fn check_duplicate_triangles(plc: &Plc) -> Result<(), String> {
    let sorted = |t: usize| {
        let mut v = plc.triangles[t];
        v.sort_unstable();
        v
    };
    let mut order: Vec<usize> = (0..plc.triangles.len()).collect();
    order.sort_unstable_by_key(|&t| (sorted(t), t));
    for w in order.windows(2) {
        if sorted(w[0]) == sorted(w[1]) {
            let (a, b) = (w[0].min(w[1]), w[0].max(w[1]));
            return Err(format!(
                "triangles {a} {:?} and {b} {:?} have the same vertices; remove one \
                 (duplicated faces make TetGen fail or produce no tetrahedra)",
                plc.triangles[a], plc.triangles[b]
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn collinearity_is_exact() {
        assert!(collinear([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [3.0, 3.0, 3.0]));
        assert!(collinear([0.1, 0.2, 0.3], [0.2, 0.4, 0.6], [0.1, 0.2, 0.3]));
        // A sliver of height 1e-300 is not collinear.
        assert!(!collinear([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 1e-300, 0.0]));
    }
}
