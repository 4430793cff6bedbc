//! Exact triangle–triangle intersection and surface self-intersection (issue 2).

mod common;

use calcmesh_mesh::intersect::{self, self_intersections, triangles_intersect};
use calcmesh_mesh::topology;
use calcmesh_mesh::TriSurface;
use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn closed_smooth_surfaces_have_no_self_intersections() {
    assert!(self_intersections(&icosphere(3)).is_empty());
    assert!(self_intersections(&torus(2.0, 0.5, 48, 24)).is_empty());
    // a hex-grid boundary: many coplanar neighbours sharing edges and vertices
    let s = topology::boundary_surface(&hex_grid(5, 4, 3, 1.0), |_| true);
    assert!(self_intersections(&s).is_empty());
}

#[test]
fn two_interpenetrating_cubes_intersect_and_only_across_cubes() {
    let cube = topology::boundary_surface(&hex_grid(2, 2, 2, 0.5), |_| true);
    let mut s = TriSurface::new(vec![], vec![]);
    append_translated(&mut s, &cube, [0.0; 3]);
    let n0 = s.num_triangles() as u32;
    append_translated(&mut s, &cube, [0.3, 0.4, 0.45]);
    let pairs = self_intersections(&s);
    assert!(pairs.len() > 10, "{}", pairs.len());
    assert!(pairs.iter().all(|p| p[0] < n0 && p[1] >= n0), "pairs are across the two cubes");
    assert!(pairs.windows(2).all(|w| w[0] < w[1]), "sorted, no repeats");
    assert_eq!(pairs, intersect::self_intersections_brute_force(&s));
    // pulled apart, nothing
    let mut apart = TriSurface::new(vec![], vec![]);
    append_translated(&mut apart, &cube, [0.0; 3]);
    append_translated(&mut apart, &cube, [1.0 + 1e-9, 0.0, 0.0]);
    assert!(self_intersections(&apart).is_empty());
    // touching face to face, separate vertices: contact counts
    let mut touch = TriSurface::new(vec![], vec![]);
    append_translated(&mut touch, &cube, [0.0; 3]);
    append_translated(&mut touch, &cube, [1.0, 0.0, 0.0]);
    assert!(!self_intersections(&touch).is_empty());
}

#[test]
fn neighbours_sharing_an_edge_or_vertex_do_not_count_but_fold_overs_do() {
    let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.2, 0.0]];
    // a flat quad: two coplanar triangles on either side of their edge 0-2
    let flat = TriSurface::new(v.clone(), vec![[0, 1, 2], [0, 2, 3]]);
    assert!(self_intersections(&flat).is_empty());
    // a bent one
    let mut bent = flat.clone();
    bent.vertices[3] = [0.0, 1.0, 0.7];
    assert!(self_intersections(&bent).is_empty());
    // fold-over: second triangle on the same side of the shared edge, coplanar
    let fold = TriSurface::new(v.clone(), vec![[0, 1, 2], [0, 2, 4]]);
    assert_eq!(self_intersections(&fold), vec![[0, 1]]);
    // sharing one vertex, touching only there
    let fan = TriSurface::new(
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.3], [0.0, -1.0, 0.3]],
        vec![[0, 1, 2], [0, 3, 4]],
    );
    assert!(self_intersections(&fan).is_empty());
    // sharing one vertex, the second piercing the first elsewhere
    let pierce = TriSurface::new(
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.5, 1.0], [0.5, 0.1, -1.0]],
        vec![[0, 1, 2], [0, 3, 4]],
    );
    assert_eq!(self_intersections(&pierce), vec![[0, 1]]);
    // sharing one vertex, coplanar, overlapping sectors
    let sectors = TriSurface::new(
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.5, 0.0], [1.0, 2.0, 0.0]],
        vec![[0, 1, 2], [0, 3, 4]],
    );
    assert_eq!(self_intersections(&sectors), vec![[0, 1]]);
    // sharing one vertex, coplanar, an edge running along the other's edge
    let along = TriSurface::new(
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0], [2.0, -1.0, 0.0]],
        vec![[0, 1, 2], [0, 3, 4]],
    );
    assert_eq!(self_intersections(&along), vec![[0, 1]]);
}

#[test]
fn coplanar_overlap_and_duplicates_are_detected() {
    let v = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.2, 0.2, 0.0], [1.2, 0.2, 0.0], [0.2, 1.2, 0.0]];
    let overlap = TriSurface::new(v.clone(), vec![[0, 1, 2], [3, 4, 5]]);
    assert_eq!(self_intersections(&overlap), vec![[0, 1]]);
    // the same vertices twice, either orientation
    let dup = TriSurface::new(v.clone(), vec![[0, 1, 2], [3, 4, 5], [2, 1, 0]]);
    assert_eq!(self_intersections(&dup), vec![[0, 1], [0, 2], [1, 2]]);
    // coincident geometry with separate vertices
    let mut twin = TriSurface::new(v[..3].to_vec(), vec![[0, 1, 2]]);
    let one = twin.clone();
    append_translated(&mut twin, &one, [0.0; 3]);
    assert_eq!(self_intersections(&twin), vec![[0, 1]]);
}

/// A floating-point reference for generic (non-degenerate) configurations: the segment
/// of each triangle's plane crossing, tested with barycentric margins; `None` when a
/// margin is too small to decide without exact arithmetic.
fn float_reference(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> Option<bool> {
    use calcmesh_mesh::quality::{cross, dot, sub};
    const EPS: f64 = 1e-7;
    // points where the edges of x cross the plane of y, and whether they are in y
    let crossings = |x: [[f64; 3]; 3], y: [[f64; 3]; 3]| -> Option<Vec<bool>> {
        let n = cross(sub(y[1], y[0]), sub(y[2], y[0]));
        let ln = dot(n, n).sqrt();
        let d: Vec<f64> = x.iter().map(|p| dot(n, sub(*p, y[0])) / ln).collect();
        if d.iter().any(|v| v.abs() < EPS) {
            return None;
        }
        let mut out = Vec::new();
        for k in 0..3 {
            let (p, q) = (x[k], x[(k + 1) % 3]);
            let (dp, dq) = (d[k], d[(k + 1) % 3]);
            if (dp > 0.0) == (dq > 0.0) {
                continue;
            }
            let t = dp / (dp - dq);
            let c = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), p[2] + t * (q[2] - p[2])];
            // signed sub-areas relative to the full one
            let full = dot(n, n);
            let w: Vec<f64> = (0..3).map(|i| dot(n, cross(sub(y[(i + 1) % 3], y[i]), sub(c, y[i]))) / full).collect();
            if w.iter().any(|v| v.abs() < EPS) {
                return None;
            }
            out.push(w.iter().all(|&v| v > 0.0));
        }
        Some(out)
    };
    let ca = crossings(a, b)?;
    let cb = crossings(b, a)?;
    if ca.iter().any(|&x| x) || cb.iter().any(|&x| x) {
        return Some(true);
    }
    Some(false)
}

#[test]
fn triangles_intersect_agrees_with_a_float_reference_on_generic_triangles() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut decided, mut hits) = (0, 0);
    for _ in 0..20000 {
        let mut tri = |c: f64| -> [[f64; 3]; 3] {
            let o: [f64; 3] = [rng.gen_range(-c..c), rng.gen_range(-c..c), rng.gen_range(-c..c)];
            [0, 1, 2].map(|_| [0, 1, 2].map(|k| o[k] + rng.gen_range(-1.0..1.0)))
        };
        let (a, b) = (tri(0.6), tri(0.6));
        if let Some(expect) = float_reference(a, b) {
            decided += 1;
            hits += expect as usize;
            assert_eq!(triangles_intersect(a, b), expect, "{a:?} {b:?}");
        }
    }
    assert!(decided > 19000 && hits > 1500 && hits < decided - 1500, "{decided} decided, {hits} intersecting");
}

#[test]
fn triangles_intersect_is_symmetric_and_permutation_invariant_on_degenerate_soups() {
    // lattice-snapped corners: coplanarity, collinearity and touching are common
    for seed in 0..4 {
        let s = random_soup(seed, 300, 0.25, 4.0);
        let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
        let mut yes = 0;
        for _ in 0..3000 {
            let (i, j) = (rng.gen_range(0..s.num_triangles()), rng.gen_range(0..s.num_triangles()));
            let (a, b) = (s.corners(i), s.corners(j));
            let r = triangles_intersect(a, b);
            yes += r as usize;
            assert_eq!(triangles_intersect(b, a), r);
            assert_eq!(triangles_intersect([a[1], a[2], a[0]], b), r);
            assert_eq!(triangles_intersect([a[0], a[2], a[1]], [b[2], b[1], b[0]]), r);
            // translating by a lattice vector changes nothing (exact)
            let t = |p: [f64; 3]| [p[0] + 0.25, p[1] - 0.5, p[2] + 1.0];
            assert_eq!(triangles_intersect(a.map(t), b.map(t)), r);
        }
        assert!(yes > 50, "the soup must produce contacts ({yes})");
    }
}

#[test]
fn self_intersections_match_brute_force_on_random_soups() {
    for seed in 0..6 {
        // alternate between lattice-snapped (degenerate-rich) and fine coordinates
        let grid = if seed % 2 == 0 { 8.0 } else { 1e9 };
        let s = random_soup(seed, 400, 0.08, grid);
        let fast = self_intersections(&s);
        let slow = intersect::self_intersections_brute_force(&s);
        assert!(!slow.is_empty());
        assert_eq!(fast, slow, "seed {seed}");
    }
}

#[test]
fn an_82k_triangle_sphere_is_checked_quickly() {
    let s = icosphere(6); // 81 920 triangles
    let t = std::time::Instant::now();
    assert!(self_intersections(&s).is_empty());
    // generous bound for a loaded 2-core CI machine; see the bench for the number
    assert!(t.elapsed().as_secs_f64() < 20.0);
}

/// `cargo test -p calcmesh-mesh --test intersect -- --ignored --nocapture bench_`
#[test]
#[ignore]
fn bench_self_intersections() {
    for level in [6, 7] {
        let s = icosphere(level);
        let label = format!("self_intersections of a {}-triangle sphere", s.num_triangles());
        let pairs = timed(&label, || self_intersections(&s));
        assert!(pairs.is_empty());
    }
    let mut s = icosphere(6);
    let other = s.clone();
    append_translated(&mut s, &other, [0.5, 0.0, 0.0]);
    let pairs = timed("self_intersections of two overlapping 81 920-triangle spheres", || self_intersections(&s));
    println!("  {} pairs", pairs.len());
}
