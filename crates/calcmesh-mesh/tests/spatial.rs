//! BVH closest points, box queries and inside tests (issue 2).

mod common;

use calcmesh_mesh::quality::{dot, sub};
use calcmesh_mesh::spatial::{closest_point_on_triangle, triangle_overlaps_box, TriangleBvh};
use calcmesh_mesh::{topology, TriSurface};
use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn brute_closest(s: &TriSurface, p: [f64; 3]) -> (f64, u32) {
    let mut best = (f64::INFINITY, u32::MAX);
    for t in 0..s.num_triangles() {
        let [a, b, c] = s.corners(t);
        let q = closest_point_on_triangle(p, a, b, c);
        let d2 = dot(sub(p, q), sub(p, q));
        if d2 < best.0 {
            best = (d2, t as u32);
        }
    }
    (best.0.sqrt(), best.1)
}

#[test]
fn closest_point_matches_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for s in [icosphere(3), torus(2.0, 0.6, 40, 20), random_soup(9, 500, 0.1, 1e9)] {
        let bvh = TriangleBvh::new(&s);
        assert_eq!(bvh.num_triangles(), s.num_triangles());
        for _ in 0..500 {
            let p = [rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0)];
            let (d, t, q) = bvh.closest_point(p).unwrap();
            let (bd, _) = brute_closest(&s, p);
            assert_eq!(d, bd, "at {p:?}");
            // the point is on the triangle named, at the distance given
            let [a, b, c] = s.corners(t as usize);
            assert_eq!(closest_point_on_triangle(p, a, b, c), q);
            assert_eq!(bvh.distance(p), d);
            // a bound below the distance finds nothing, one above finds the same
            assert!(bvh.closest_point_within(p, d * 0.999 - 1e-12).is_none());
            assert_eq!(bvh.closest_point_within(p, d * 1.001 + 1e-12).unwrap().0, d);
        }
    }
    assert!(TriangleBvh::new(&TriSurface::default()).closest_point([0.0; 3]).is_none());
}

#[test]
fn closest_point_is_exact_on_a_cube() {
    let s = topology::boundary_surface(&hex_grid(2, 2, 2, 0.5), |_| true);
    let bvh = TriangleBvh::new(&s);
    let (d, _, q) = bvh.closest_point([0.3, 0.6, 2.0]).unwrap();
    assert!((d - 1.0).abs() < 1e-15 && (q[0] - 0.3).abs() < 1e-15 && q[2] == 1.0);
    let (d, _, q) = bvh.closest_point([2.0, 2.0, 2.0]).unwrap();
    assert_eq!(q, [1.0, 1.0, 1.0]);
    assert!((d - 3f64.sqrt()).abs() < 1e-15);
    assert_eq!(bvh.distance([0.5, 0.5, 0.5]), 0.5);
}

#[test]
fn box_queries_match_brute_force() {
    let s = random_soup(4, 400, 0.1, 1e9);
    let bvh = TriangleBvh::new(&s);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (mut some, mut none) = (0, 0);
    for _ in 0..300 {
        let c: [f64; 3] = [rng.gen_range(0.0..1.0), rng.gen_range(0.0..1.0), rng.gen_range(0.0..1.0)];
        let h = rng.gen_range(0.0..0.05);
        let (lo, hi) = (c.map(|x| x - h), c.map(|x| x + h));
        let expect: Vec<u32> = (0..s.num_triangles() as u32)
            .filter(|&t| {
                let p = s.corners(t as usize);
                (0..3).all(|k| {
                    p.iter().map(|q| q[k]).fold(f64::INFINITY, f64::min) <= hi[k]
                        && p.iter().map(|q| q[k]).fold(f64::NEG_INFINITY, f64::max) >= lo[k]
                })
            })
            .collect();
        assert_eq!(bvh.triangles_overlapping_box(lo, hi), expect);
        let exact = (0..s.num_triangles()).any(|t| triangle_overlaps_box(&s.corners(t), lo, hi));
        assert_eq!(bvh.intersects_box(lo, hi), exact);
        if exact {
            some += 1;
        } else {
            none += 1;
        }
    }
    assert!(some > 20 && none > 20, "{some} {none}");
}

#[test]
fn inside_test_on_a_sphere() {
    let s = icosphere(4);
    let bvh = TriangleBvh::new(&s);
    // the polyhedron lies between radius cos(max edge angle / 2) and 1
    let r_in = 0.995;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut inside = 0;
    for _ in 0..3000 {
        let p = [rng.gen_range(-1.5..1.5), rng.gen_range(-1.5..1.5), rng.gen_range(-1.5..1.5)];
        let r = dot(p, p).sqrt();
        if r > r_in && r < 1.0 {
            continue;
        }
        let expect = r <= r_in;
        inside += expect as usize;
        assert_eq!(bvh.is_inside(p), expect, "{p:?} r = {r}");
        assert_eq!(bvh.crossing_number(p), Some(expect as i64));
        let w = bvh.winding_number(p);
        assert!((w - expect as u8 as f64).abs() < 0.02, "winding {w} at r = {r}");
    }
    assert!(inside > 300, "{inside}");
    // a vertex of the surface is on it
    assert_eq!(bvh.crossing_number(s.vertices[7]), None);
    assert!(bvh.is_inside(s.vertices[7]));
    // inside out: winding -1 inside, still "inside"
    let mut inv = s.clone();
    for t in &mut inv.triangles {
        t.swap(1, 2);
    }
    let bvh = TriangleBvh::new(&inv);
    assert_eq!(bvh.crossing_number([0.1, 0.2, 0.3]), Some(-1));
    assert!(bvh.is_inside([0.1, 0.2, 0.3]) && !bvh.is_inside([2.0, 0.0, 0.0]));
}

#[test]
fn inside_test_on_a_torus() {
    let (rmaj, rmin) = (2.0, 0.6);
    let s = torus(rmaj, rmin, 64, 32);
    let bvh = TriangleBvh::new(&s);
    // the polygonal torus lies within rmin·(1 ± 1 %) of the smooth one, roughly
    let band = 0.03;
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let (mut inside, mut hole) = (0, 0);
    for _ in 0..4000 {
        let p: [f64; 3] = [rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0), rng.gen_range(-1.0..1.0)];
        let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
        let d = ((rho - rmaj).powi(2) + p[2] * p[2]).sqrt() - rmin;
        if d.abs() < band {
            continue;
        }
        let expect = d < 0.0;
        inside += expect as usize;
        hole += (rho < rmaj - rmin - band) as usize;
        assert_eq!(bvh.is_inside(p), expect, "{p:?} d = {d}");
        let w = bvh.winding_number(p);
        assert!((w - expect as u8 as f64).abs() < 0.05, "winding {w} at d = {d}");
    }
    assert!(inside > 200 && hole > 200, "{inside} {hole}");
    assert!(!bvh.is_inside([0.0, 0.0, 0.0]), "the hole is outside");
}

#[test]
fn inside_test_survives_grid_aligned_rays_and_non_manifold_surfaces() {
    // hex-grid boundaries: every query below sits on grid planes, lines or points
    let s = topology::boundary_surface(&hex_grid(3, 3, 3, 1.0), |_| true);
    let bvh = TriangleBvh::new(&s);
    for i in 0..=6 {
        for j in 0..=6 {
            for k in 0..=6 {
                let p = [i as f64 * 0.5, j as f64 * 0.5, k as f64 * 0.5];
                let on_boundary = p.iter().any(|&x| x == 0.0 || x == 3.0);
                let n = bvh.crossing_number(p);
                if on_boundary {
                    assert_eq!(n, None, "{p:?}");
                } else {
                    assert_eq!(n, Some(1), "{p:?}");
                }
                let outside = [p[0] + 3.5, p[1], p[2]];
                assert_eq!(bvh.crossing_number(outside), Some(0));
            }
        }
    }
    // two cubes sharing an edge: closed, not edge-manifold
    let mut m = calcmesh_mesh::VolumeMesh::new();
    add_hex(&mut m, [0.0, 0.0, 0.0]);
    add_hex(&mut m, [1.0, 1.0, 0.0]);
    let s = topology::boundary_surface(&m, |_| true);
    let bvh = TriangleBvh::new(&s);
    assert!(bvh.is_inside([0.5, 0.5, 0.5]) && bvh.is_inside([1.5, 1.5, 0.5]));
    assert!(!bvh.is_inside([1.5, 0.5, 0.5]) && !bvh.is_inside([0.5, 1.5, 0.5]));
    // segment queries
    assert!(bvh.intersects_segment([0.5, 0.5, 0.5], [0.5, 0.5, 5.0]));
    assert!(!bvh.intersects_segment([0.5, 0.5, 1.5], [0.5, 0.5, 5.0]));
}

#[test]
fn hierarchical_winding_number_is_close_to_the_exact_sum() {
    let s = torus(2.0, 0.6, 48, 24);
    let bvh = TriangleBvh::new(&s);
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let mut worst: f64 = 0.0;
    for _ in 0..500 {
        let p: [f64; 3] = [rng.gen_range(-3.0..3.0), rng.gen_range(-3.0..3.0), rng.gen_range(-1.0..1.0)];
        if bvh.distance(p) < 0.05 {
            continue;
        }
        worst = worst.max((bvh.winding_number(p) - bvh.winding_number_exact(p)).abs());
    }
    println!("worst {worst}");
    assert!(worst < 0.01, "worst {worst}");
}

/// `cargo test -p calcmesh-mesh --test spatial -- --ignored --nocapture bench_`
#[test]
#[ignore]
fn bench_bvh_queries() {
    let s = icosphere(6);
    let bvh = timed("TriangleBvh::new over 81 920 triangles", || TriangleBvh::new(&s));
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let pts: Vec<[f64; 3]> = (0..100_000).map(|_| [0, 1, 2].map(|_| rng.gen_range(-1.5..1.5))).collect();
    // realistic: points within 0.1 of the surface (chamfer / HD95 between nearby surfaces)
    let near: Vec<[f64; 3]> = (0..100_000)
        .map(|_| {
            let p: [f64; 3] = [0, 1, 2].map(|_| rng.gen_range(-1.0..1.0));
            let l = dot(p, p).sqrt().max(1e-9);
            let r = rng.gen_range(0.9..1.1);
            p.map(|x| x / l * r)
        })
        .collect();
    timed("100k closest points within 0.1 of the surface (1 thread)", || {
        near.iter().map(|&p| bvh.distance(p)).sum::<f64>()
    });
    // worst case for box bounds: points deep inside a sphere are nearly equidistant
    // from every triangle
    timed("10k closest points uniform in [-1.5, 1.5]^3 (1 thread)", || {
        pts.iter().take(10_000).map(|&p| bvh.distance(p)).sum::<f64>()
    });
    let n = timed("100k exact inside tests (1 thread)", || pts.iter().filter(|&&p| bvh.is_inside(p)).count());
    let w = timed("100k hierarchical winding numbers (1 thread)", || {
        pts.iter().filter(|&&p| bvh.winding_number(p) > 0.5).count()
    });
    assert_eq!(n, w);
}
