//! Boundary extraction, surface checks, components and orientation (issue 2).

mod common;

use calcmesh_mesh::mesh::split_quad;
use calcmesh_mesh::topology::{self, check_surface, EdgeMap};
use calcmesh_mesh::{CellKind, MeshError, TriSurface, VolumeMesh};
use common::*;

fn sorted_edges(list: &[topology::EdgeIssue]) -> Vec<[u32; 2]> {
    let mut v: Vec<[u32; 2]> = list.iter().map(|e| e.vertices).collect();
    v.sort();
    v
}

#[test]
fn unit_cube_boundary_is_12_triangles_closed_manifold_volume_1() {
    let m = hex_grid(1, 1, 1, 1.0);
    let s = topology::boundary_surface(&m, |_| true);
    assert_eq!(s.num_triangles(), 12);
    assert_eq!(s.num_vertices(), 8);
    assert_eq!(s.vertex_node.as_deref(), Some(&[0, 1, 2, 3, 4, 5, 6, 7][..]));
    let fs = s.face_source.as_ref().unwrap();
    let expected: Vec<(u32, u8)> = (0..6u8).flat_map(|f| [(0, f), (0, f)]).collect();
    assert_eq!(fs, &expected);
    // every quad is split by the shared rule, in the face's outward order
    let cell = m.cell(0);
    for (f, face) in CellKind::Hex8.faces().iter().enumerate() {
        let q = [cell[face[0]], cell[face[1]], cell[face[2]], cell[face[3]]];
        assert_eq!(&s.triangles[2 * f..2 * f + 2], &split_quad(q));
    }
    let r = check_surface(&s);
    assert!(r.is_closed_manifold(), "{r}");
    assert_eq!((r.num_edges, r.num_components), (18, 1));
    assert!((topology::enclosed_volume(&s) - 1.0).abs() < 1e-14);
    assert!((topology::area(&s) - 6.0).abs() < 1e-14);
    assert!(s.validate().is_ok());
    // vertex normals point away from the centre
    for (p, n) in s.vertices.iter().zip(topology::vertex_normals(&s)) {
        let d: f64 = (0..3).map(|k| (p[k] - 0.5) * n[k]).sum();
        assert!(d > 0.0);
    }
}

/// A unit hex with tetrahedra on its face x = 1 (apex at x = 1.5), on the face's two
/// halves along diagonal `diag` (0: the diagonal of `split_quad`, 1: the other), or on
/// its first half only.
fn hex_with_tets_on_a_face(diag: usize, both: bool) -> VolumeMesh {
    let mut m = hex_grid(1, 1, 1, 1.0);
    let apex = m.num_nodes() as u32;
    m.push_node(100, [1.5, 0.5, 0.5]);
    let cell = m.cell(0).to_vec();
    let face = CellKind::Hex8
        .faces()
        .iter()
        .find(|f| f.iter().all(|&l| m.nodes[cell[l] as usize][0] == 1.0))
        .expect("the face x = 1");
    let q: [u32; 4] = std::array::from_fn(|i| cell[face[i]]);
    let [t0, t1] = if diag == 0 {
        split_quad(q)
    } else {
        let r = [q[1], q[2], q[3], q[0]];
        let s = split_quad(r);
        // split_quad of the rotated quad may pick the same diagonal: take the other one
        if s == split_quad(q) {
            [[r[0], r[1], r[2]], [r[0], r[2], r[3]]]
        } else {
            s
        }
    };
    let part = m.part_index("CALC");
    for (i, t) in [t0, t1].iter().enumerate().take(if both { 2 } else { 1 }) {
        m.push_cell(CellKind::Tet4, 10 + i as u64, &[t[0], t[1], t[2], apex], part);
        assert!(calcmesh_mesh::quality::cell_min_scaled_jacobian(&m, m.num_cells() - 1) > 0.0, "positive tet");
    }
    m
}

#[test]
fn a_quad_covered_by_triangles_of_either_diagonal_is_interior_where_covered() {
    for diag in [0, 1] {
        for both in [true, false] {
            let case = format!("diagonal {diag}, {}", if both { "both halves" } else { "one half" });
            let m = hex_with_tets_on_a_face(diag, both);
            let (s, counts) = topology::boundary_surface_counted(&m, |_| true);
            assert_eq!(counts, if both { (1, 0) } else { (0, 1) }, "{case}");
            // 5 hex faces (10 triangles) + 4 free faces of the two tetrahedra, or + 3 of one
            // tetrahedron and the quad's free half: 14 either way
            assert_eq!(s.num_triangles(), 14, "{case}");
            let r = check_surface(&s);
            assert!(r.is_closed_manifold(), "{case}: {r}");
            let v = 1.0 + if both { 0.5 / 3.0 } else { 0.25 / 3.0 };
            assert!((topology::enclosed_volume(&s) - v).abs() < 1e-12, "{case}");
            // each part alone keeps its own faces on the contact
            assert_eq!(topology::boundary_surface(&m, |c| c == 0).num_triangles(), 12);
        }
    }
}

#[test]
fn two_hexes_sharing_a_face_give_20_triangles() {
    let m = hex_grid(2, 1, 1, 1.0);
    let s = topology::boundary_surface(&m, |_| true);
    assert_eq!(s.num_triangles(), 20);
    assert_eq!(s.num_vertices(), 12);
    let r = check_surface(&s);
    assert!(r.is_closed_manifold(), "{r}");
    assert!((topology::enclosed_volume(&s) - 2.0).abs() < 1e-14);
    // the shared face x = 1 is not on the boundary
    assert!(s.triangles.iter().all(|t| !t.iter().all(|&v| s.vertices[v as usize][0] == 1.0)));
    // selecting one cell gives its own cube back, with the other cell's faces absent
    let one = topology::boundary_surface(&m, |c| c == 1);
    assert_eq!(one.num_triangles(), 12);
    assert!(one.face_source.unwrap().iter().all(|&(c, _)| c == 1));
}

/// Issue 22: two parts meshed apart that touch face to face (cusps at a commissure, nodes
/// of their own at the same positions) are in contact there: the touching faces are not
/// boundary, and the surface closes around them through the welded nodes.
#[test]
fn two_hexes_touching_with_nodes_of_their_own_are_one_closed_box() {
    let shared = hex_grid(2, 1, 1, 1.0);
    let mut m = VolumeMesh::new();
    let part = m.part_index("P");
    for (c, x0) in [(0usize, 0.0), (1, 1.0)] {
        let base = m.num_nodes() as u32;
        for k in 0..8u32 {
            let p = [x0 + (k.div_ceil(2) % 2) as f64, ((k / 2) % 2) as f64, (k / 4) as f64];
            m.push_node((base + k + 1) as u64, p);
        }
        let ids: Vec<u32> = (0..8).map(|k| base + k).collect();
        m.push_cell(CellKind::Hex8, c as u64 + 1, &ids, part);
    }
    m.validate().unwrap();
    let s = topology::boundary_surface(&m, |_| true);
    let r = check_surface(&s);
    assert!(r.is_closed_manifold(), "{r}");
    assert_eq!(s.num_triangles(), 20, "the touching faces are contact, not boundary");
    assert_eq!(s.num_vertices(), 12, "the four touching nodes of one cube are welded to the other's");
    assert!((topology::enclosed_volume(&s) - 2.0).abs() < 1e-14);
    assert!(s.triangles.iter().all(|t| !t.iter().all(|&v| s.vertices[v as usize][0] == 1.0)));
    // the same box as the mesh whose cubes share their nodes
    let reference = topology::boundary_surface(&shared, |_| true);
    assert!((topology::enclosed_volume(&reference) - topology::enclosed_volume(&s)).abs() < 1e-14);
    // cubes a hair apart keep all their faces: only exact contact is contact
    let mut apart = m.clone();
    for p in apart.nodes.iter_mut().skip(8) {
        p[0] += 1e-9;
    }
    assert_eq!(topology::boundary_surface(&apart, |_| true).num_triangles(), 24);
}

#[test]
fn grid_boundary_is_deterministic_and_ordered() {
    let m = hex_grid(4, 3, 2, 0.5);
    let s = topology::boundary_surface(&m, |_| true);
    // 2 × (4·3 + 4·2 + 3·2) quads
    assert_eq!(s.num_triangles(), 2 * 2 * (12 + 8 + 6));
    let vn = s.vertex_node.as_ref().unwrap();
    assert!(vn.windows(2).all(|w| w[0] < w[1]), "vertices in ascending node order");
    for (v, &n) in vn.iter().enumerate() {
        assert_eq!(s.vertices[v], m.nodes[n as usize]);
    }
    let fs = s.face_source.as_ref().unwrap();
    assert!(fs.windows(2).all(|w| w[0] <= w[1]), "ordered by cell, then face");
    let r = check_surface(&s);
    assert!(r.is_closed_manifold(), "{r}");
    assert!((topology::enclosed_volume(&s) - 24.0 * 0.125).abs() < 1e-12);
    assert_eq!(s, topology::boundary_surface(&m, |_| true));
}

#[test]
fn shells_are_not_selected_and_mixed_solids_match_faces() {
    // a unit cube as two wedges (sharing a quad) plus a shell quad on the bottom
    let mut m = VolumeMesh::new();
    let p = m.part_index("p");
    for (i, q) in
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]].iter().enumerate()
    {
        m.push_node(i as u64 + 1, q.map(|x| x as f64));
    }
    m.push_cell(CellKind::Wedge6, 1, &[0, 1, 2, 4, 5, 6], p);
    m.push_cell(CellKind::Wedge6, 2, &[0, 2, 3, 4, 6, 7], p);
    m.push_cell(CellKind::Quad4, 3, &[0, 3, 2, 1], p);
    assert!(m.validate().is_ok());
    let s = topology::boundary_surface(&m, |_| true);
    assert_eq!(s.num_triangles(), 12);
    assert!(s.face_source.as_ref().unwrap().iter().all(|&(c, _)| c < 2));
    let r = check_surface(&s);
    assert!(r.is_closed_manifold(), "{r}");
    assert!((topology::enclosed_volume(&s) - 1.0).abs() < 1e-14);
}

#[test]
fn cube_of_six_tets_is_closed_with_volume_one() {
    let mut m = VolumeMesh::new();
    let p = m.part_index("p");
    let c = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]];
    for (i, q) in c.iter().enumerate() {
        m.push_node(i as u64 + 1, q.map(|x| x as f64));
    }
    // Kuhn split along the 0-6 diagonal
    for (k, path) in [[1, 2], [2, 3], [3, 7], [7, 4], [4, 5], [5, 1]].iter().enumerate() {
        let mut t = [0u32, path[0], path[1], 6];
        let pts = t.map(|v| m.nodes[v as usize]);
        if calcmesh_mesh::quality::tet_volume(pts[0], pts[1], pts[2], pts[3]) < 0.0 {
            t.swap(1, 2);
        }
        m.push_cell(CellKind::Tet4, k as u64 + 1, &t, p);
    }
    assert!(m.validate().is_ok());
    let s = topology::boundary_surface(&m, |_| true);
    assert_eq!(s.num_triangles(), 12);
    let r = check_surface(&s);
    assert!(r.is_closed_manifold(), "{r}");
    assert!((topology::enclosed_volume(&s) - 1.0).abs() < 1e-14);
}

#[test]
fn a_missing_face_leaves_a_hole_with_its_edges_named() {
    let m = hex_grid(1, 1, 1, 1.0);
    let mut s = topology::boundary_surface(&m, |_| true);
    // drop the top face (local face 1 = nodes 4 5 6 7)
    let keep: Vec<usize> = (0..12).filter(|&t| s.face_source.as_ref().unwrap()[t].1 != 1).collect();
    s.triangles = keep.iter().map(|&t| s.triangles[t]).collect();
    s.face_source = Some(keep.iter().map(|&t| s.face_source.as_ref().unwrap()[t]).collect());
    let r = check_surface(&s);
    assert!(!r.closed && !r.is_closed_oriented());
    assert!(r.oriented, "an open but consistent surface is oriented");
    assert_eq!(r.num_open_edges, 4);
    // the top face's nodes are cell nodes 4 5 6 7 = vertices 4 5 7 6 (x-fastest grid)
    let top: Vec<u32> = [4, 5, 6, 7].iter().map(|&l| m.cell(0)[l]).collect();
    assert_eq!(top, vec![4, 5, 7, 6]);
    assert_eq!(sorted_edges(&r.open_edges), vec![[4, 5], [4, 6], [5, 7], [6, 7]]);
    assert!(r.open_edges.iter().all(|e| e.triangles.len() == 1));
    let text = r.to_string();
    assert!(text.contains("open edges") && text.contains("4-5"), "{text}");
}

#[test]
fn a_flipped_triangle_is_not_oriented_and_orient_consistently_fixes_it() {
    let m = hex_grid(2, 2, 2, 1.0);
    let good = topology::boundary_surface(&m, |_| true);
    let mut s = good.clone();
    s.triangles[5].swap(0, 1);
    let r = check_surface(&s);
    assert!(r.closed && !r.oriented && r.edge_manifold);
    assert_eq!(r.num_misoriented_edges, 3);
    let t = s.triangles[5];
    let mut expect: Vec<[u32; 2]> = (0..3).map(|k| [t[k].min(t[(k + 1) % 3]), t[k].max(t[(k + 1) % 3])]).collect();
    expect.sort();
    assert_eq!(sorted_edges(&r.misoriented_edges), expect);
    assert!(r.misoriented_edges.iter().all(|e| e.triangles.contains(&5)));
    assert_eq!(topology::orient_consistently(&mut s), Ok(1));
    assert!(check_surface(&s).is_closed_manifold());
    // back to the original cyclic order
    let g = good.triangles[5];
    let rotations = [g, [g[1], g[2], g[0]], [g[2], g[0], g[1]]];
    assert!(rotations.contains(&s.triangles[5]));
    assert!((topology::enclosed_volume(&s) - 8.0).abs() < 1e-12);
    // a fully inverted surface is turned outward
    let mut inv = good.clone();
    for t in &mut inv.triangles {
        t.swap(1, 2);
    }
    assert!(topology::enclosed_volume(&inv) < 0.0);
    assert_eq!(topology::orient_consistently(&mut inv), Ok(inv.num_triangles()));
    assert_eq!(inv, good);
}

#[test]
fn orientation_handles_several_components_and_open_ones() {
    let cube = topology::boundary_surface(&hex_grid(1, 1, 1, 1.0), |_| true);
    let mut s = TriSurface::new(vec![], vec![]);
    append_translated(&mut s, &cube, [0.0; 3]);
    append_translated(&mut s, &cube, [3.0, 0.0, 0.0]);
    // the second cube inside out, one triangle of the first flipped
    for t in &mut s.triangles[12..] {
        t.swap(1, 2);
    }
    s.triangles[0].swap(1, 2);
    let flipped = topology::orient_consistently(&mut s).unwrap();
    assert_eq!(flipped, 13);
    let r = check_surface(&s);
    assert!(r.is_closed_manifold() && r.num_components == 2, "{r}");
    for part in s.split_components() {
        assert!((topology::enclosed_volume(&part) - 1.0).abs() < 1e-12);
    }
    // an open strip keeps its first triangle's orientation
    let mut strip = TriSurface::new(
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]],
        vec![[0, 1, 2], [1, 2, 3]],
    );
    assert_eq!(topology::orient_consistently(&mut strip), Ok(1));
    assert_eq!(strip.triangles, vec![[0, 1, 2], [1, 3, 2]]);
}

#[test]
fn two_cubes_sharing_an_edge_are_closed_oriented_not_edge_manifold() {
    let mut m = VolumeMesh::new();
    add_hex(&mut m, [0.0, 0.0, 0.0]);
    add_hex(&mut m, [1.0, 1.0, 0.0]);
    assert_eq!(m.num_nodes(), 14);
    assert!(m.validate().is_ok());
    let s = topology::boundary_surface(&m, |_| true);
    assert_eq!(s.num_triangles(), 24);
    let r = check_surface(&s);
    assert!(r.closed && r.oriented && !r.edge_manifold, "{r}");
    assert!(r.is_closed_oriented() && !r.is_closed_manifold());
    assert_eq!(r.edge_counts.last(), Some(&(4, 1)));
    assert_eq!(r.num_non_manifold_edges, 1);
    let e = &r.non_manifold_edges[0];
    let ends = e.vertices.map(|v| s.vertices[v as usize]);
    assert_eq!(ends, [[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]]);
    assert_eq!(e.triangles.len(), 4);
    assert_eq!(r.num_components, 1);
    assert!((topology::enclosed_volume(&s) - 2.0).abs() < 1e-14);
    let mut s2 = s.clone();
    assert!(matches!(topology::orient_consistently(&mut s2), Err(MeshError::NonManifoldEdge { .. })));
}

#[test]
fn three_sheets_on_one_edge_give_six_triangles() {
    // three separate tetrahedra around the z axis share the edge (0,0,0)-(0,0,1), like
    // leaflets meeting the wall along a line of shared nodes
    let mut m = VolumeMesh::new();
    let p = m.part_index("p");
    m.push_node(1, [0.0, 0.0, 0.0]);
    m.push_node(2, [0.0, 0.0, 1.0]);
    for k in 0..6 {
        let a = std::f64::consts::PI / 3.0 * k as f64;
        m.push_node(k + 3, [a.cos(), a.sin(), 0.5]);
    }
    for k in 0..3u32 {
        let mut t = [0, 1, 2 + 2 * k, 3 + 2 * k];
        let q = t.map(|v| m.nodes[v as usize]);
        if calcmesh_mesh::quality::tet_volume(q[0], q[1], q[2], q[3]) < 0.0 {
            t.swap(0, 1);
        }
        m.push_cell(CellKind::Tet4, k as u64 + 1, &t, p);
    }
    let s = topology::boundary_surface(&m, |_| true);
    let r = check_surface(&s);
    assert!(r.is_closed_oriented() && !r.edge_manifold, "{r}");
    assert_eq!(r.edge_counts.last(), Some(&(6, 1)));
    let em = EdgeMap::new(&s);
    let e = em.find(0, 1).unwrap();
    assert_eq!(em.count(e), 6);
    assert_eq!(em.directed_counts(e), (3, 3));
}

#[test]
fn components_split_and_keep_provenance() {
    let mut m = hex_grid(1, 1, 1, 1.0);
    add_hex(&mut m, [3.0, 0.0, 0.0]);
    add_hex(&mut m, [3.0, 0.0, 1.0]);
    let s = topology::boundary_surface(&m, |_| true);
    let (n, labels) = topology::connected_components(&s);
    assert_eq!(n, 2);
    assert_eq!(labels[0], 0);
    assert_eq!(labels.iter().filter(|&&l| l == 1).count(), 20);
    let parts = s.split_components();
    assert_eq!(parts.len(), 2);
    for (part, vol) in parts.iter().zip([1.0, 2.0]) {
        assert!(check_surface(part).is_closed_manifold());
        assert!((topology::enclosed_volume(part) - vol).abs() < 1e-12);
        let vn = part.vertex_node.as_ref().unwrap();
        for (v, &node) in vn.iter().enumerate() {
            assert_eq!(part.vertices[v], m.nodes[node as usize]);
        }
        let fs = part.face_source.as_ref().unwrap();
        assert_eq!(fs.len(), part.num_triangles());
    }
    assert!(parts[1].face_source.as_ref().unwrap().iter().all(|&(c, _)| c >= 1));
    assert_eq!(topology::vertex_components(&s).0, 2);
}

#[test]
fn sphere_and_torus_checks() {
    let s = icosphere(3);
    let r = check_surface(&s);
    assert!(r.is_closed_manifold(), "{r}");
    // Euler characteristic 2 for the sphere, 0 for the torus
    assert_eq!(r.num_vertices as i64 - r.num_edges as i64 + r.num_triangles as i64, 2);
    assert!(r.enclosed_volume > 0.95 * 4.0 / 3.0 * std::f64::consts::PI);
    let t = torus(2.0, 0.5, 32, 16);
    let r = check_surface(&t);
    assert!(r.is_closed_manifold(), "{r}");
    assert_eq!(r.num_vertices as i64 - r.num_edges as i64 + r.num_triangles as i64, 0);
    let exact = 2.0 * std::f64::consts::PI.powi(2) * 2.0 * 0.25;
    assert!((r.enclosed_volume - exact).abs() < 0.05 * exact, "{}", r.enclosed_volume);
}

/// Timing of the boundary extraction and checks on a 100³ hex block (1M cells).
/// `cargo test -p calcmesh-mesh --test topology -- --ignored --nocapture bench_`
#[test]
#[ignore]
fn bench_boundary_of_a_million_hexes() {
    let n = 100;
    let m = timed("build a 100^3 hex grid", || hex_grid(n, n, n, 0.1));
    let s = timed("boundary_surface of 1M hex8 cells", || topology::boundary_surface(&m, |_| true));
    assert_eq!(s.num_triangles(), 12 * n * n);
    let r = timed("check_surface of its 120k triangles", || check_surface(&s));
    assert!(r.is_closed_manifold());
    let big = icosphere(7);
    let r = timed("check_surface of a 327 680-triangle sphere", || check_surface(&big));
    assert!(r.is_closed_manifold());
    let mut b = big.clone();
    timed("orient_consistently of the sphere", || topology::orient_consistently(&mut b).unwrap());
    timed("split_components of the sphere", || b.split_components());
}

/// A mesh with every kind of face the boundary treats apart: interior faces, a quad
/// covered by two triangles of tetrahedra (a collapsed neighbour), a cube with nodes of its
/// own lying on the block (contact), a mirror-image hex and a shell cell.
fn mesh_with_every_kind_of_face() -> VolumeMesh {
    let mut m = hex_with_tets_on_a_face(0, true);
    for o in [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 1.0]] {
        add_hex(&mut m, o);
    }
    let part = m.part_index("P");
    let base = m.num_nodes() as u32;
    for k in 0..8u32 {
        let p = [-1.0 + (k.div_ceil(2) % 2) as f64, ((k / 2) % 2) as f64, (k / 4) as f64];
        m.push_node((base + k + 1) as u64, p);
    }
    // the cube at x in [-1, 0] touches the block's face x = 0, mirrored (bottom and top swapped)
    let ids: Vec<u32> = [4, 5, 6, 7, 0, 1, 2, 3].iter().map(|&k| base + k).collect();
    m.push_cell(CellKind::Hex8, 500, &ids, part);
    assert!(calcmesh_mesh::quality::cell_is_mirror_image(&m, m.num_cells() - 1));
    m.push_cell(CellKind::Tri3, 501, &[0, 1, 2], part);
    m
}

#[test]
fn boundaries_with_the_face_index_are_those_without_it() {
    type Selection = Box<dyn Fn(usize) -> bool>;
    let selections: Vec<(&str, Selection)> = vec![
        ("all", Box::new(|_| true)),
        ("none", Box::new(|_| false)),
        ("even cells", Box::new(|c| c % 2 == 0)),
        ("odd cells", Box::new(|c| c % 2 == 1)),
        ("the first hex and the tetrahedra", Box::new(|c| c == 0 || (1..=2).contains(&c))),
        ("the block without the tetrahedra", Box::new(|c| !(1..=2).contains(&c))),
    ];
    let indexed = mesh_with_every_kind_of_face();
    topology::index_faces(&indexed);
    let plain = mesh_with_every_kind_of_face();
    for (what, select) in &selections {
        let a = topology::boundary_surface_counted(&indexed, select);
        let b = topology::boundary_surface_counted(&plain, select);
        assert_eq!(a, b, "{what}");
        assert_eq!(topology::face_defects(&indexed, select), topology::face_defects(&plain, select), "{what}");
    }
    let all = topology::face_defects(&indexed, |_| true);
    assert!(!all.contact.is_empty() && !all.covered.is_empty(), "the mesh has contact and covered quads");
    assert!(check_surface(&topology::boundary_surface(&indexed, |_| true)).is_closed_oriented());
}

#[test]
fn a_mesh_changed_after_indexing_is_matched_afresh() {
    let mut m = mesh_with_every_kind_of_face();
    topology::index_faces(&m);
    let before = topology::boundary_surface(&m, |_| true);
    // the touching cube moved a hair away: its contact faces are boundary again
    let n = m.num_nodes();
    for p in &mut m.nodes[n - 8..] {
        p[0] -= 1e-9;
    }
    assert!(format!("{m:?}").contains("FaceIndexCache(kept)"));
    let moved = topology::boundary_surface(&m, |_| true);
    assert_eq!(moved.num_triangles(), before.num_triangles() + 4, "the two touching quads are boundary");
    assert!(format!("{m:?}").contains("FaceIndexCache(none)"), "the stale index is dropped");
    // a cell's nodes renumbered: the first hex and the tetrahedra no longer share a face
    let mut fresh = m.clone();
    let apex = m.cell(1)[3];
    let far = m.push_node(900, [3.0, 3.0, 3.0]);
    let s = m.offsets[1] as usize;
    m.connectivity[s] = far;
    let plain = {
        let mut p = mesh_with_every_kind_of_face();
        for q in &mut p.nodes[n - 8..] {
            q[0] -= 1e-9;
        }
        p.push_node(900, [3.0, 3.0, 3.0]);
        p.connectivity[s] = far;
        p
    };
    assert_eq!(topology::boundary_surface(&m, |_| true), topology::boundary_surface(&plain, |_| true));
    assert_eq!(topology::face_defects(&m, |_| true), topology::face_defects(&plain, |_| true));
    // a clone indexed after a change of its own leaves the original's matching alone
    fresh.nodes[apex as usize][0] += 0.25;
    topology::index_faces(&fresh);
    assert_eq!(topology::boundary_surface(&m, |_| true), topology::boundary_surface(&plain, |_| true));
}
