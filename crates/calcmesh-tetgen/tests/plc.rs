//! TetGen on PLCs: volumes, orientation, preserved boundaries, regions, extra points, errors.

mod common;

use std::collections::HashSet;
use std::time::Instant;

use calcmesh_tetgen::{tetrahedralize, tetrahedralize_in_process, Options, Plc, Region, TetgenError};
use common::*;

#[test]
fn cube_quality_mesh_has_unit_volume_and_positive_tets() {
    let plc = grid_cube(0.0, 1.0, 1).plc();
    let out = tetrahedralize(&plc, &Options::new("pq1.4a0.01")).unwrap();
    assert!(out.tets.len() > 100, "a0.01 in a unit cube gives many tets: {}", out.tets.len());
    let min = out.tets.iter().map(|&t| volume(&out, t)).fold(f64::INFINITY, f64::min);
    assert!(min > 0.0, "smallest signed volume {min}");
    let max = out.tets.iter().map(|&t| volume(&out, t)).fold(0.0, f64::max);
    assert!(max <= 0.01 * (1.0 + 1e-9), "a0.01 bounds the volume: {max}");
    assert!((total_volume(&out) - 1.0).abs() < 1e-9, "total {}", total_volume(&out));
    assert_eq!(out.switches, "pq1.4a0.01QJ");
}

fn cube_in_cube() -> Plc {
    let mut s = grid_cube(0.0, 4.0, 4);
    s.append(&grid_cube(1.5, 2.5, 4));
    Plc { holes: vec![[2.0, 2.0, 2.0]], ..s.plc() }
}

#[test]
fn preserved_boundary_keeps_every_input_triangle_and_no_boundary_steiner_point() {
    let plc = cube_in_cube();
    assert_eq!(plc.triangles.len(), 384);
    let t = Instant::now();
    let out = tetrahedralize(&plc, &Options::new("pYq")).unwrap();
    eprintln!(
        "cube-in-cube pYq: {} points, {} tets in {:.3} s",
        out.points.len(),
        out.tets.len(),
        t.elapsed().as_secs_f64()
    );
    let n = plc.points.len();
    assert!(out.points.len() > n, "q adds interior points");
    for i in 0..n {
        assert_eq!(out.points[i].map(f64::to_bits), plc.points[i].map(f64::to_bits), "point {i} moved");
    }
    assert_eq!(out.boundary_triangles.len(), plc.triangles.len());
    assert_eq!(triangle_set(&out.boundary_triangles), triangle_set(&plc.triangles), "boundary re-triangulated");
    let on_boundary: HashSet<u32> = out.boundary_triangles.iter().flatten().copied().collect();
    assert!(on_boundary.iter().all(|&v| (v as usize) < n), "a Steiner point on the boundary");
    // Steiner points are strictly interior: off both cube surfaces.
    for p in &out.points[n..] {
        let outer = p.iter().all(|&c| c > 0.0 && c < 4.0);
        let not_inner = p.iter().any(|&c| !(1.5..=2.5).contains(&c));
        assert!(outer && not_inner, "Steiner point {p:?} on or outside the domain");
    }
    assert!(out.tets.iter().all(|&t| volume(&out, t) > 0.0));
    assert!((total_volume(&out) - 63.0).abs() < 1e-9, "hole removed: {}", total_volume(&out));
}

#[test]
fn boundary_triangles_face_into_an_adjacent_tet() {
    let out = tetrahedralize(&cube_in_cube(), &Options::new("pYq")).unwrap();
    for f in &out.boundary_triangles {
        let p = f.map(|v| out.points[v as usize]);
        let ok = out.tets.iter().any(|t| {
            let shared = f.iter().all(|v| t.contains(v));
            let apex = t.iter().find(|v| !f.contains(v));
            match (shared, apex) {
                (true, Some(&d)) => calcmesh_mesh::quality::tet_volume(p[0], p[1], p[2], out.points[d as usize]) > 0.0,
                _ => false,
            }
        });
        assert!(ok, "boundary triangle {f:?} does not face into a tet");
    }
}

#[test]
fn without_y_tetgen_may_split_the_boundary_but_markers_follow() {
    // The counterpart of the -Y test: quality refinement without Y adds boundary points, and
    // each boundary triangle still carries its input facet's marker.
    let mut plc = cube_in_cube();
    plc.triangle_markers = (0..plc.triangles.len()).map(|t| if t < 192 { 1 } else { 2 }).collect();
    let out = tetrahedralize(&plc, &Options::new("pq1.2a0.05")).unwrap();
    assert!(out.boundary_triangles.len() > plc.triangles.len(), "expected boundary refinement");
    assert_eq!(out.boundary_markers.len(), out.boundary_triangles.len());
    for (f, &m) in out.boundary_triangles.iter().zip(&out.boundary_markers) {
        let c = (0..3).map(|k| f.iter().map(|&v| out.points[v as usize][k]).sum::<f64>() / 3.0).collect::<Vec<_>>();
        let on_inner = c.iter().all(|&x| (1.5 - 1e-9..=2.5 + 1e-9).contains(&x));
        assert_eq!(m, if on_inner { 2 } else { 1 }, "triangle {f:?} centred at {c:?}");
    }
}

#[test]
fn sphere_in_sphere_with_20k_triangles_takes_seconds() {
    let mut s = icosphere(3, 2.0, [0.0; 3]);
    s.append(&icosphere(5, 1.0, [0.0; 3]));
    let plc = Plc { holes: vec![[0.0; 3]], ..s.plc() };
    assert!(plc.triangles.len() > 20_000);
    let t = Instant::now();
    let out = tetrahedralize(&plc, &Options::new("pYq")).unwrap();
    let secs = t.elapsed().as_secs_f64();
    eprintln!(
        "sphere-in-sphere pYq: {} triangles -> {} points, {} tets in {secs:.3} s",
        plc.triangles.len(),
        out.points.len(),
        out.tets.len()
    );
    assert_eq!(triangle_set(&out.boundary_triangles), triangle_set(&plc.triangles));
    assert!(out.tets.iter().all(|&t| volume(&out, t) > 0.0));
    assert!(secs < 30.0, "took {secs} s");
}

/// The box [0,2]×[0,1]×[0,1] split by the square x = 1 into two regions.
fn two_rooms() -> Plc {
    let mut points = Vec::new();
    for x in [0.0, 1.0, 2.0] {
        for (y, z) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)] {
            points.push([x, y, z]);
        }
    }
    let quad = |a: u32, b: u32, c: u32, d: u32| [[a, b, c], [a, c, d]];
    let mut triangles = Vec::new();
    for q in [
        quad(0, 3, 2, 1),   // x = 0
        quad(4, 5, 6, 7),   // x = 1 (interior wall)
        quad(8, 9, 10, 11), // x = 2
    ] {
        triangles.extend(q);
    }
    for (a, b) in [(0u32, 4u32), (4, 8)] {
        for k in 0..4u32 {
            let (p, q) = (k, (k + 1) % 4);
            triangles.extend(quad(a + p, a + q, b + q, b + p));
        }
    }
    Plc { points, triangles, ..Plc::default() }
}

#[test]
fn regions_carry_attributes_and_volume_bounds() {
    let mut plc = two_rooms();
    plc.regions = vec![
        Region { point: [0.5, 0.5, 0.5], attribute: 7, max_volume: Some(0.001) },
        Region { point: [1.5, 0.5, 0.5], attribute: -3, max_volume: None },
    ];
    let out = tetrahedralize(&plc, &Options::new("pqA")).unwrap();
    assert!(out.switches.ends_with('a'), "bare a added for the region bound: {}", out.switches);
    assert_eq!(out.tet_attributes.len(), out.tets.len());
    let (mut left, mut right) = (0, 0);
    for (&t, &a) in out.tets.iter().zip(&out.tet_attributes) {
        let cx = t.iter().map(|&v| out.points[v as usize][0]).sum::<f64>() / 4.0;
        if cx < 1.0 {
            assert_eq!(a, 7);
            assert!(volume(&out, t) <= 0.001 * (1.0 + 1e-9), "region bound violated: {}", volume(&out, t));
            left += 1;
        } else {
            assert_eq!(a, -3);
            right += 1;
        }
    }
    assert!(left >= 1000 && right < left / 5, "left {left}, right {right}");
    assert!((total_volume(&out) - 2.0).abs() < 1e-9);
    // The interior wall is a facet: boundary triangles on x = 1 cover its unit area.
    let wall: f64 = out
        .boundary_triangles
        .iter()
        .filter(|f| f.iter().all(|&v| out.points[v as usize][0] == 1.0))
        .map(|f| {
            let [a, b, c] = f.map(|v| out.points[v as usize]);
            ((b[1] - a[1]) * (c[2] - a[2]) - (b[2] - a[2]) * (c[1] - a[1])).abs() / 2.0
        })
        .sum();
    assert!((wall - 1.0).abs() < 1e-12, "wall area {wall}");
}

#[test]
fn without_a_switch_no_attributes_are_returned() {
    let mut plc = two_rooms();
    plc.regions = vec![Region { point: [0.5, 0.5, 0.5], attribute: 7, max_volume: None }];
    let out = tetrahedralize(&plc, &Options::new("p")).unwrap();
    assert!(out.tet_attributes.is_empty());
}

#[test]
fn extra_interior_points_are_kept() {
    let plc = Plc {
        extra_points: vec![[0.25, 0.25, 0.25], [0.5, 0.5, 0.5], [0.75, 0.3, 0.6], [0.1, 0.9, 0.2]],
        ..grid_cube(0.0, 1.0, 2).plc()
    };
    let out = tetrahedralize(&plc, &Options::new("pY")).unwrap();
    assert!(out.switches.contains('i'));
    let used: HashSet<u32> = out.tets.iter().flatten().copied().collect();
    for e in &plc.extra_points {
        let i = out.points.iter().position(|p| p.map(f64::to_bits) == e.map(f64::to_bits));
        let i = i.unwrap_or_else(|| panic!("extra point {e:?} missing"));
        assert!(i >= plc.points.len() && used.contains(&(i as u32)), "extra point {e:?} not a mesh vertex");
    }
    assert!((total_volume(&out) - 1.0).abs() < 1e-12);
}

/// Two unit cubes overlapping in [0.5, 1]³: their surfaces cross.
fn self_intersecting() -> Plc {
    let mut s = grid_cube(0.0, 1.0, 1);
    let mut other = grid_cube(0.0, 1.0, 1);
    for p in &mut other.points {
        *p = p.map(|c| c + 0.5);
    }
    s.append(&other);
    s.plc()
}

#[test]
fn self_intersection_is_an_error_with_a_message_not_an_abort() {
    let err = tetrahedralize(&self_intersecting(), &Options::new("pq")).unwrap_err();
    match &err {
        TetgenError::Failed { code, message } => {
            assert_eq!(*code, 3, "{message}");
            assert!(message.contains("intersects itself"), "{message}");
        }
        other => panic!("expected Failed, got {other:?}"),
    }
    eprintln!("{err}");
}

#[test]
fn switch_d_lists_the_intersecting_triangles() {
    let plc = self_intersecting();
    let out = tetrahedralize(&plc, &Options::new("pd")).unwrap();
    assert!(out.tets.is_empty());
    assert!(!out.boundary_triangles.is_empty());
    // Every reported face is an input triangle (or part of one); both cubes are involved.
    let first_cube = out.boundary_triangles.iter().any(|f| f.iter().all(|&v| v < 8));
    let second_cube = out.boundary_triangles.iter().any(|f| f.iter().all(|&v| (8..16).contains(&v)));
    assert!(first_cube && second_cube, "{:?}", out.boundary_triangles);
}

#[test]
fn a_hole_in_the_only_region_gives_no_tetrahedra() {
    let plc = Plc { holes: vec![[0.5; 3]], ..grid_cube(0.0, 1.0, 1).plc() };
    assert_eq!(tetrahedralize(&plc, &Options::new("p")), Err(TetgenError::NoTetrahedra));
}

fn invalid_message(plc: &Plc, switches: &str) -> String {
    match tetrahedralize(plc, &Options::new(switches)) {
        Err(TetgenError::InvalidInput { message }) => message,
        other => panic!("expected InvalidInput, got {other:?}"),
    }
}

#[test]
fn invalid_input_is_refused_naming_the_culprit() {
    let cube = grid_cube(0.0, 1.0, 1).plc();
    let mut p = cube.clone();
    p.triangles[5][1] = 99;
    let m = invalid_message(&p, "p");
    assert!(m.contains("triangle 5") && m.contains("99") && m.contains("out of range"), "{m}");

    let mut p = cube.clone();
    p.points[3][2] = f64::NAN;
    let m = invalid_message(&p, "p");
    assert!(m.contains("point 3") && m.contains("non-finite"), "{m}");

    let mut p = cube.clone();
    p.triangles[2] = [p.triangles[2][0], p.triangles[2][0], p.triangles[2][1]];
    assert!(invalid_message(&p, "p").contains("triangle 2"));

    let mut p = cube.clone();
    let (a, b) = (p.points[0], p.points[1]);
    p.points.push([(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0]);
    p.triangles.push([0, 8, 1]);
    let m = invalid_message(&p, "p");
    assert!(m.contains("triangle 12") && m.contains("collinear"), "{m}");

    let mut p = cube.clone();
    p.points.push(p.points[4]);
    let m = invalid_message(&p, "p");
    assert!(m.contains("points 4 and 8 are identical"), "{m}");

    let mut p = cube.clone();
    let t = p.triangles[0];
    p.triangles.push([t[2], t[1], t[0]]);
    assert!(invalid_message(&p, "p").contains("triangles 0"));

    let mut p = cube.clone();
    p.triangle_markers = vec![1; 3];
    assert!(invalid_message(&p, "p").contains("triangle_markers"));

    let mut p = cube.clone();
    p.regions.push(Region { point: [0.5; 3], attribute: 1, max_volume: Some(-1.0) });
    assert!(invalid_message(&p, "p").contains("region 0"));

    let mut p = cube.clone();
    p.holes.push([f64::INFINITY, 0.0, 0.0]);
    assert!(invalid_message(&p, "p").contains("hole 0"));

    let flat =
        Plc { points: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]], ..Plc::default() };
    assert!(invalid_message(&flat, "").contains("plane z = 0"));

    assert!(invalid_message(&cube, "pq1.4u").contains("unknown TetGen switch 'u'"));
    assert!(invalid_message(&cube, "pr").contains("-r"));
    let no_p = Plc { extra_points: vec![[0.5; 3]], ..cube.clone() };
    assert!(invalid_message(&no_p, "").contains("extra_points"));
}

#[test]
fn neighbours_are_mutual_and_share_the_opposite_face() {
    let out = tetrahedralize(&grid_cube(0.0, 1.0, 2).plc(), &Options::new("pqa0.01n")).unwrap();
    let nb = out.neighbors.as_ref().expect("n gives neighbours");
    assert_eq!(nb.len(), out.tets.len());
    let mut outside = 0;
    for (a, n) in nb.iter().enumerate() {
        for k in 0..4 {
            let face: Vec<u32> = (0..4).filter(|&j| j != k).map(|j| out.tets[a][j]).collect();
            if n[k] < 0 {
                outside += 1;
                continue;
            }
            let b = n[k] as usize;
            assert!(nb[b].contains(&(a as i32)), "tets {a} and {b} disagree");
            assert!(face.iter().all(|v| out.tets[b].contains(v)), "tet {b} lacks the face opposite corner {k} of {a}");
        }
    }
    assert_eq!(outside, out.boundary_triangles.len(), "one missing neighbour per boundary face");
    assert!(tetrahedralize(&grid_cube(0.0, 1.0, 1).plc(), &Options::new("p")).unwrap().neighbors.is_none());
}

#[test]
fn repeated_and_in_process_calls_give_the_same_mesh() {
    let plc = cube_in_cube();
    let opts = Options::new("pYq1.3a0.5");
    let a = tetrahedralize(&plc, &opts).unwrap();
    let b = tetrahedralize(&plc, &opts).unwrap();
    let c = tetrahedralize_in_process(&plc, &opts).unwrap();
    assert_eq!(a, b);
    assert_eq!((&a.points, &a.tets, &a.boundary_triangles), (&c.points, &c.tets, &c.boundary_triangles));
}

#[test]
fn quiet_by_default_and_verbose_on_request() {
    let plc = grid_cube(0.0, 1.0, 1).plc();
    let quiet = tetrahedralize(&plc, &Options::new("p")).unwrap();
    assert!(quiet.log.trim().is_empty(), "{}", quiet.log);
    let verbose = tetrahedralize(&plc, &Options::new("pV")).unwrap();
    assert_eq!(verbose.switches, "pVJ");
    assert!(verbose.log.contains("Statistics"), "{}", verbose.log);
}

#[test]
fn delaunay_of_points_without_p() {
    // A plain Delaunay tetrahedralization (no facets): the convex hull of the points.
    let plc = Plc { triangles: vec![], ..grid_cube(0.0, 1.0, 3).plc() };
    let out = tetrahedralize(&plc, &Options::new("")).unwrap();
    assert!((total_volume(&out) - 1.0).abs() < 1e-12);
    assert!(out.tets.iter().all(|&t| volume(&out, t) > 0.0));
}
