//! The TetGen background mesh on the lattice heart (tests/common): boundary preserved,
//! offset surface clean and at the right distance, hollowed, fake elements, node roles.

mod common;

use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{intersect, topology};
use calcmesh_pipeline::background::{background, heart_surface, BackgroundError, BackgroundParams, NodeRole};
use calcmesh_pipeline::parts::PartMap;
use common::*;

#[test]
fn background_keeps_the_heart_surface_and_is_hollow_and_faked() {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    let roles = PartMap::default().classify(&heart).unwrap();
    let image = 0.4;
    let seg = segmentation(&lat, 6, ball([6.0, 6.0, 6.0], 1.5));
    let bg = background(&heart, &roles, image, image / 3.0, Some(&seg), &BackgroundParams::default()).unwrap();
    bg.check().unwrap();
    let nh = bg.heart_surface.num_vertices();
    let vn = bg.heart_surface.vertex_node.as_ref().unwrap();
    // heart nodes first, bit-identical
    for i in 0..nh {
        assert_eq!(bg.roles[i], NodeRole::HeartBoundary);
        assert_eq!(bg.heart_node[i], vn[i]);
        assert_eq!(bg.nodes[i], heart.nodes[vn[i] as usize]);
    }
    // every heart triangle is a boundary face (from_tets checks it), and interior nodes
    // are off both surfaces, inside the domain
    let hb = TriangleBvh::new(&bg.heart_surface);
    let ob = TriangleBvh::new(&bg.offset_surface);
    for (i, r) in bg.roles.iter().enumerate() {
        if *r == NodeRole::Interior {
            let p = bg.nodes[i];
            assert!(hb.distance(p) > 0.0 && ob.distance(p) > 0.0);
            assert!(!hb.is_inside(p) && ob.is_inside(p), "interior node {i} outside the domain");
        }
    }
    // no domain tet inside the tissue
    for t in bg.domain_tets() {
        let p = t.map(|v| bg.nodes[v as usize]);
        let c = [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a] + p[3][a]) / 4.0);
        assert!(!hb.is_inside(c));
    }
    // offset: clean, encloses everything within d, never within d of the heart
    let d = 10.0 * image;
    let rep = topology::check_surface(&bg.offset_surface);
    assert!(rep.is_closed_manifold(), "{rep}");
    assert!(intersect::self_intersections(&bg.offset_surface).is_empty());
    assert!(bg.offset_surface.vertices.iter().all(|&p| hb.distance(p) > d));
    for v in bg.heart_surface.vertices.iter().step_by(7) {
        for dir in [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-0.6, 0.0, -0.8]] {
            let p = [v[0] + 0.99 * d * dir[0], v[1] + 0.99 * d * dir[1], v[2] + 0.99 * d * dir[2]];
            assert!(ob.is_inside(p), "point within d of the heart outside the offset surface");
        }
    }
    // the fake tets sit on every boundary face; heart faces among them are all heart triangles
    let heart_faces = bg.boundary_heart_triangle.iter().filter(|&&t| t != u32::MAX).count();
    assert_eq!(heart_faces, bg.heart_surface.num_triangles());
    assert_eq!(bg.tets.len(), bg.num_domain_tets + bg.boundary_faces.len());
    // refinement points landed near the calcification
    assert!(bg.report.counts["refine_points"] > 50);
    println!("{:#?}", bg.report);
}

#[test]
fn an_open_heart_surface_is_refused_with_the_elements_named() {
    let lat = LatticeHeart::standard();
    let mut heart = lat.mesh();
    // one wall hex torn off at a corner: its node replaced by a new one 0.3 mm away, so its
    // faces there no longer meet its neighbours'
    let c = heart.element_sets.iter().find(|s| s.name == "AORTA").unwrap().members[5] as usize;
    let s = heart.offsets[c] as usize;
    let old = heart.connectivity[s + 6] as usize;
    let p = heart.nodes[old];
    let id = heart.node_ids.iter().max().unwrap() + 1;
    let new = heart.push_node(id, [p[0] + 0.3, p[1] + 0.2, p[2] + 0.1]);
    heart.connectivity[s + 6] = new;
    let roles = PartMap::default().classify(&heart).unwrap();
    let err = heart_surface(&heart, &roles, true).unwrap_err();
    match &err {
        BackgroundError::BadHeartSurface { elements, .. } => {
            assert!(elements.contains(&heart.cell_ids[c]), "{err}");
        }
        e => panic!("unexpected {e}"),
    }
    let msg = err.to_string();
    assert!(msg.contains(&format!("element {}", heart.cell_ids[c])), "{msg}");
}

#[test]
fn a_mirrored_hex_faces_outwards_and_the_heart_surface_stays_closed() {
    let lat = LatticeHeart::standard();
    let clean = lat.mesh();
    let mut heart = clean.clone();
    let c = heart.element_sets.iter().find(|s| s.name == "AORTA").unwrap().members[5] as usize;
    let s = heart.offsets[c] as usize;
    heart.connectivity[s..s + 8].rotate_left(4); // top and bottom swapped: a mirrored hex
    assert!(calcmesh_mesh::quality::cell_volume_of(&heart, c) < 0.0);
    let roles = PartMap::default().classify(&heart).unwrap();
    let surface = heart_surface(&heart, &roles, true).unwrap();
    let rep = topology::check_surface(&surface);
    assert!(rep.is_closed_oriented(), "{rep}");
    let clean_rep = topology::check_surface(&heart_surface(&clean, &roles, true).unwrap());
    assert!((rep.enclosed_volume - clean_rep.enclosed_volume).abs() < 1e-9 * clean_rep.enclosed_volume);
}

#[test]
fn heart_nodes_map_through_vertex_node() {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    let roles = PartMap::default().classify(&heart).unwrap();
    let s = heart_surface(&heart, &roles, true).unwrap();
    assert!(s.vertex_node.as_ref().unwrap().iter().all(|&n| n != NO_NODE));
    // 4-triangle edges where leaflet 3 touches the wall along a line
    let rep = topology::check_surface(&s);
    assert!(rep.is_closed_oriented() && !rep.edge_manifold, "{rep}");
}
