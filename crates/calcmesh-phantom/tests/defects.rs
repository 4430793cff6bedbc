//! Test hearts with defects (issue 22, point 6): each class of real-world mesh defect is
//! written with the amount asked for, and the clean heart's resolution is a parameter.
//! Each test asserts the property it is named after, over a few seeds and amounts.

use calcmesh_mesh::quality::cell_min_scaled_jacobian;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::{intersect, topology, CellKind, TriSurface, VolumeMesh};
use calcmesh_phantom::defects::{cell_volume, centre_jacobian, HeartDefect};
use calcmesh_phantom::heart::{build_heart, MeshResolution};
use calcmesh_phantom::{generate_model, PhantomModel, PhantomParams};
use std::collections::HashMap;

/// A small, fast phantom (64³ image at 2.5 mm, the mesh is the full default one).
fn params(seed: u64, defects: Vec<HeartDefect>) -> PhantomParams {
    PhantomParams { seed, size: 64, spacing: 2.5, heart_defects: defects, ..Default::default() }
}

fn model(seed: u64, defects: Vec<HeartDefect>) -> PhantomModel {
    generate_model(&params(seed, defects)).unwrap_or_else(|e| panic!("seed {seed}: {e}"))
}

fn cells_of(h: &VolumeMesh, set: &str) -> Vec<bool> {
    let mut sel = vec![false; h.num_cells()];
    for &c in &h.element_set(set).unwrap().members {
        sel[c as usize] = true;
    }
    sel
}

fn leaflet_cells(h: &VolumeMesh) -> Vec<bool> {
    let sets: Vec<Vec<bool>> = (1..=3).map(|k| cells_of(h, &format!("LEAFLET{k}"))).collect();
    (0..h.num_cells()).map(|c| sets.iter().any(|s| s[c])).collect()
}

fn centroid(h: &VolumeMesh, c: usize) -> [f64; 3] {
    let cell = h.cell(c);
    let s = cell.iter().fold([0.0; 3], |s, &n| {
        let p = h.nodes[n as usize];
        [s[0] + p[0], s[1] + p[1], s[2] + p[2]]
    });
    s.map(|x| x / cell.len() as f64)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Largest depth of a leaflet node inside the wall (the AORTA solid, its closed
/// boundary), measured as the distance to the wall's luminal surface (the boundary
/// triangles on the inner node layer of the clean heart rebuilt from `phantom.json`).
fn max_penetration(m: &PhantomModel) -> f64 {
    let h = &m.heart;
    let (_, layout) = build_heart(&m.info.root, &MeshResolution::default(), true, &m.info.root_frame).unwrap();
    let n_wall = (layout.n_theta * layout.n_rows * layout.n_layers) as u32;
    let inner = |n: u32| n < n_wall && n.is_multiple_of(layout.n_layers as u32);
    let aorta = cells_of(h, "AORTA");
    let wall = topology::boundary_surface(h, |c| aorta[c]);
    let solid = TriangleBvh::new(&wall);
    let vn = wall.vertex_node.as_ref().unwrap();
    let lumen: Vec<[u32; 3]> =
        wall.triangles.iter().copied().filter(|t| t.iter().all(|&v| inner(vn[v as usize]))).collect();
    let bvh = TriangleBvh::from_slices(&wall.vertices, &lumen);
    let leaf = leaflet_cells(h);
    let mut nodes: Vec<u32> = (0..h.num_cells()).filter(|&c| leaf[c]).flat_map(|c| h.cell(c).to_vec()).collect();
    nodes.sort_unstable();
    nodes.dedup();
    nodes
        .iter()
        .map(|&n| h.nodes[n as usize])
        .filter(|&p| solid.is_inside(p))
        .map(|p| bvh.distance(p))
        .fold(0.0, f64::max)
}

/// Whether some boundary triangle of the leaflets crosses a boundary triangle of the wall
/// (exact predicates; pairs sharing a node are skipped).
fn leaflet_face_crosses_wall_face(h: &VolumeMesh) -> bool {
    let aorta = cells_of(h, "AORTA");
    let leaf = leaflet_cells(h);
    let wall = topology::boundary_surface(h, |c| aorta[c]);
    let leaflets = topology::boundary_surface(h, |c| leaf[c]);
    let bvh = TriangleBvh::new(&wall);
    let nodes = |s: &TriSurface, t: [u32; 3]| t.map(|v| s.vertex_node.as_ref().unwrap()[v as usize]);
    leaflets.triangles.iter().any(|&t| {
        let tri = t.map(|v| leaflets.vertices[v as usize]);
        let (lo, hi) = (0..3).fold(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]), |(mut lo, mut hi), k| {
            for a in 0..3 {
                lo[a] = lo[a].min(tri[k][a]);
                hi[a] = hi[a].max(tri[k][a]);
            }
            (lo, hi)
        });
        let tn = nodes(&leaflets, t);
        bvh.triangles_overlapping_box(lo, hi).into_iter().any(|w| {
            let wt = wall.triangles[w as usize];
            let wn = nodes(&wall, wt);
            !wn.iter().any(|n| tn.contains(n))
                && intersect::triangles_intersect(tri, wt.map(|v| wall.vertices[v as usize]))
        })
    })
}

#[test]
fn cut_leaflet_faces_cross_wall_faces_and_penetrate_by_the_depth() {
    for (seed, depth) in [(0, 0.1), (1, 0.5), (2, 1.0), (3, 0.3)] {
        let m = model(seed, vec![HeartDefect::Cut { depth }]);
        let clean = model(seed, vec![]);
        assert!(max_penetration(&clean) < 1e-9, "seed {seed}: the clean heart has no cut");
        assert!(
            leaflet_face_crosses_wall_face(&m.heart),
            "seed {seed} depth {depth}: no leaflet face crosses the wall"
        );
        let pen = max_penetration(&m);
        assert!((pen - depth).abs() <= 0.02 + 0.05 * depth, "seed {seed}: penetration {pen:.4} mm for depth {depth}");
        let rec = &m.info.heart_defects[0];
        assert_eq!(rec.elements.len(), 3 * 22 * 2, "seed {seed}: the leaflets' first row");
    }
}

#[test]
fn commissure_makes_coincident_faces_between_two_leaflet_sets() {
    for (seed, columns) in [(0, 1), (1, 2), (2, 3)] {
        let m = model(seed, vec![HeartDefect::Commissure { columns }]);
        let h = &m.heart;
        // every quad face of the leaflet hexahedra, keyed by its corner positions
        let mut faces: HashMap<Vec<[u64; 3]>, Vec<usize>> = HashMap::new();
        for k in 1..=3 {
            for &c in &h.element_set(&format!("LEAFLET{k}")).unwrap().members {
                let cell = h.cell(c as usize);
                for f in CellKind::Hex8.faces() {
                    let mut key: Vec<[u64; 3]> =
                        f.iter().map(|&a| h.nodes[cell[a] as usize].map(f64::to_bits)).collect();
                    key.sort_unstable();
                    faces.entry(key).or_default().push(k);
                }
            }
        }
        let coincident = faces.values().filter(|sets| sets.len() == 2 && sets[0] != sets[1]).count();
        let rows = 10usize.div_ceil(3);
        assert_eq!(coincident, 3 * columns * rows, "seed {seed} columns {columns}: coincident face pairs");
        assert_eq!(m.info.heart_defects[0].reached, Some(coincident as f64));
        let clean = model(seed, vec![]);
        assert!(clean.heart.nodes.len() == h.nodes.len());
        let worst = (0..h.num_cells()).map(|c| cell_volume(h, c)).fold(f64::INFINITY, f64::min);
        assert!(worst > 0.0, "seed {seed}: commissure contact folded an element ({worst})");
    }
}

#[test]
fn wedges_have_triangle_faces_meeting_unsplit_quad_faces() {
    for (seed, count) in [(0, 1), (1, 4), (2, 9)] {
        let m = model(seed, vec![HeartDefect::Wedges { count }]);
        let h = &m.heart;
        let n_wedges = h.kinds.iter().filter(|&&k| k == CellKind::Wedge6).count();
        assert_eq!(n_wedges, 2 * count, "seed {seed}");
        assert_eq!(h.num_cells(), 8016 + count);
        // each wedge triangle not on the boundary lies in a quad face of a hexahedron
        let mut quads: HashMap<[u32; 4], usize> = HashMap::new();
        for c in (0..h.num_cells()).filter(|&c| h.kinds[c] == CellKind::Hex8) {
            for f in CellKind::Hex8.faces() {
                let mut q: [u32; 4] = [0, 1, 2, 3].map(|a| h.cell(c)[f[a]]);
                q.sort_unstable();
                *quads.entry(q).or_default() += 1;
            }
        }
        let mut met = 0;
        for c in (0..h.num_cells()).filter(|&c| h.kinds[c] == CellKind::Wedge6) {
            for f in CellKind::Wedge6.faces().iter().filter(|f| f.len() == 3) {
                let t: Vec<u32> = f.iter().map(|&a| h.cell(c)[a]).collect();
                met += quads.keys().filter(|q| t.iter().all(|n| q.contains(n))).count();
            }
        }
        assert_eq!(met, 4 * count, "seed {seed}: two triangles on each of the two neighbour quads per split hex");
        let (surface, (wholly, half)) = topology::boundary_surface_counted(h, |_| true);
        assert_eq!((wholly, half), (2 * count, 0), "seed {seed}: quads covered by wedge triangles");
        assert!(topology::check_surface(&surface).is_closed_manifold(), "seed {seed}: boundary not closed");
        assert!((0..h.num_cells()).all(|c| cell_volume(h, c) > 0.0 && cell_min_scaled_jacobian(h, c) > 0.0));
        let aorta = &h.element_set("AORTA").unwrap().members;
        assert!(h
            .kinds
            .iter()
            .enumerate()
            .filter(|(_, &k)| k == CellKind::Wedge6)
            .all(|(c, _)| aorta.contains(&(c as u32))));
    }
}

#[test]
fn corner_gives_negative_corner_jacobians_with_positive_volumes() {
    for (seed, target) in [(0, -0.05), (1, -0.3), (2, -0.5), (4, -0.5)] {
        let m = model(seed, vec![HeartDefect::Corner { min_jacobian: target }]);
        let h = &m.heart;
        let sj = (0..h.num_cells()).map(|c| cell_min_scaled_jacobian(h, c)).fold(f64::INFINITY, f64::min);
        assert!(sj <= target + 1e-6 && sj >= target - 0.02, "seed {seed}: min corner Jacobian {sj} for {target}");
        for c in 0..h.num_cells() {
            assert!(cell_volume(h, c) > 0.0, "seed {seed}: element {} volume", h.cell_ids[c]);
            assert!(centre_jacobian(h, c) > 0.0, "seed {seed}: element {} centre Jacobian", h.cell_ids[c]);
        }
        let negative = (0..h.num_cells()).filter(|&c| cell_min_scaled_jacobian(h, c) < 0.0).count();
        assert!((1..=6).contains(&negative), "seed {seed}: {negative} elements with a negative corner");
        assert!(h.validate().is_err(), "validate refuses negative corners");
        h.validate_structure().unwrap();
    }
}

#[test]
fn lps_negates_x_and_y_of_the_clean_heart_exactly_and_keeps_the_image() {
    for seed in [0, 5] {
        let clean = model(seed, vec![]);
        let m = model(seed, vec![HeartDefect::Lps]);
        assert_eq!(m.heart.nodes.len(), clean.heart.nodes.len());
        for (p, q) in m.heart.nodes.iter().zip(&clean.heart.nodes) {
            assert!(p[0] == -q[0] && p[1] == -q[1] && p[2] == q[2], "seed {seed}: {p:?} vs {q:?}");
        }
        assert_eq!(m.heart.connectivity, clean.heart.connectivity);
        assert_eq!(m.truth.data, clean.truth.data, "seed {seed}: the truth stays RAS");
        assert_eq!(m.truth.affine(), clean.truth.affine());
        assert_eq!(m.synthesize_image().data, clean.synthesize_image().data, "seed {seed}: the image stays RAS");
    }
}

#[test]
fn inverted_gives_exactly_n_negative_volumes_far_from_the_leaflets() {
    for (seed, count, with_lv) in [(0, 1, true), (1, 3, true), (2, 7, true), (3, 3, false)] {
        let p = PhantomParams { with_lv, ..params(seed, vec![HeartDefect::Inverted { count }]) };
        let m = generate_model(&p).unwrap();
        let h = &m.heart;
        let negative: Vec<usize> = (0..h.num_cells()).filter(|&c| cell_volume(h, c) < 0.0).collect();
        assert_eq!(negative.len(), count, "seed {seed}: negative volumes");
        let ids: Vec<u64> = negative.iter().map(|&c| h.cell_ids[c]).collect();
        assert_eq!(ids, m.info.heart_defects[0].elements, "seed {seed}: recorded ids");
        let leaf = leaflet_cells(h);
        let leaf_nodes: Vec<[f64; 3]> = (0..h.num_cells())
            .filter(|&c| leaf[c])
            .flat_map(|c| h.cell(c).iter().map(|&n| h.nodes[n as usize]))
            .collect();
        for &c in &negative {
            let d = leaf_nodes.iter().map(|&q| dist(q, centroid(h, c))).fold(f64::INFINITY, f64::min);
            assert!(d > 8.0, "seed {seed}: inverted element {} only {d:.1} mm from a leaflet", h.cell_ids[c]);
        }
    }
}

#[test]
fn resolution_reaches_100k_elements_and_the_heart_stays_valid() {
    for (seed, target) in [(0, 100_000), (1, 3_000), (2, 30_000)] {
        let p = PhantomParams { heart_elements: Some(target), ..params(seed, vec![]) };
        let shape_res = p.mesh.scaled_to(target, true).unwrap();
        let m = generate_model(&p).unwrap();
        let h = &m.heart;
        let n = h.num_cells();
        assert!((n as f64 - target as f64).abs() <= 0.15 * target as f64, "seed {seed}: {n} elements for {target}");
        assert_eq!(n, shape_res.element_count(true));
        assert_eq!(m.info.mesh.resolution.as_ref(), Some(&shape_res));
        h.validate().unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        let lv = h.part_names.iter().position(|s| s == "LV").unwrap() as u32;
        let report = topology::check_surface(&topology::boundary_surface(h, |c| h.cell_part[c] != lv));
        assert!(report.is_closed_manifold(), "seed {seed} {target}: wall + leaflet boundary not closed: {report:?}");
        assert!(report.enclosed_volume > 0.0);
    }
    let default = PhantomParams::default();
    assert_eq!(default.mesh.scaled_to(8016, true).unwrap(), default.mesh, "the default count is the default mesh");
}

#[test]
fn a_target_in_a_gap_between_two_scaled_counts_is_refused_with_the_nearest_count() {
    let mesh = MeshResolution {
        columns_per_leaflet: 32,
        wall_layers: 4,
        leaflet_layers: 4,
        leaflet_rows: 4,
        rows_below: 4,
        rows_above: 12,
        lv_rows: 20,
    };
    let (lo, hi) = mesh.target_range(true);
    assert!(lo < 4000 && 4000 < hi, "{lo}..={hi}");
    let e = mesh.scaled_to(4000, true).expect_err("no count within 25 % of 4000").to_string();
    assert!(e.contains("the nearest has") && !e.contains("use "), "{e}");
}

#[test]
fn every_target_in_the_stated_range_is_met_and_the_rest_refused_with_the_range() {
    for with_lv in [true, false] {
        let mesh = PhantomParams::default().mesh;
        let (lo, hi) = mesh.target_range(with_lv);
        assert!(lo > 0 && lo < 8016 && hi > 100_000, "range {lo}..={hi}");
        // the ends and points between them: a resolution within 25 %
        let inside = [lo, lo + 1, 8016, 100_000, (hi / 4) * 3, hi - 1, hi];
        for t in inside {
            let r = mesh.scaled_to(t, with_lv).unwrap_or_else(|e| panic!("{t} in {lo}..={hi}: {e}"));
            let n = r.element_count(with_lv);
            assert!(n.abs_diff(t) * 4 <= t, "{t}: {n} elements");
        }
        for t in [lo - 1, hi + 1, 2 * hi] {
            let e = mesh.scaled_to(t, with_lv).expect_err("outside the range").to_string();
            assert!(e.contains(&format!("use {lo}..={hi}")), "{t}: {e}");
            let p = PhantomParams { heart_elements: Some(t), with_lv, ..PhantomParams::default() };
            let e = generate_model(&p).expect_err("refused").to_string();
            assert!(e.contains("heart_elements") && e.contains(&format!("use {lo}..={hi}")), "{t}: {e}");
        }
    }
}

#[test]
fn all_writes_every_class_and_keeps_image_truth_and_sets() {
    let clean = model(0, vec![]);
    let m = model(0, HeartDefect::parse_list("all").unwrap());
    let names: Vec<&str> = m.info.heart_defects.iter().map(|r| r.defect.name()).collect();
    assert_eq!(names, ["cut", "commissure", "corner", "inverted", "wedges", "lps"]);
    for r in &m.info.heart_defects {
        assert_eq!(r.elements.is_empty(), r.defect.name() == "lps", "{}", r.defect.name());
    }
    let h = &m.heart;
    h.validate_structure().unwrap();
    let negative = (0..h.num_cells()).filter(|&c| cell_volume(h, c) < 0.0).count();
    assert_eq!(negative, 3, "only the inverted elements have negative volume");
    assert_eq!(m.truth.data, clean.truth.data);
    assert_eq!(m.labels_fine.labels, clean.labels_fine.labels);
    for name in ["AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3", "LV"] {
        let (a, b) = (h.element_set(name).unwrap(), clean.heart.element_set(name).unwrap());
        let extra = if name == "AORTA" { 4 } else { 0 };
        assert_eq!(a.members.len(), b.members.len() + extra, "{name}");
        assert_eq!(a.members[..b.members.len()], b.members[..], "{name}: members keep their cells");
    }
    assert_eq!(h.cell_ids[..clean.heart.num_cells()], clean.heart.cell_ids[..], "element ids keep their meaning");
    // written and read back: kinds, ids and sets survive, no validate in the way
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("heart.inp");
    calcmesh_io::inp::write_inp(&path, h).unwrap();
    let back = calcmesh_io::inp::read_inp(&path).unwrap();
    assert_eq!(back.kind_counts(), h.kind_counts());
    assert_eq!(back.num_nodes(), h.num_nodes());
    let mut ids = back.cell_ids.clone();
    ids.sort_unstable();
    assert_eq!(ids, (1..=h.num_cells() as u64).collect::<Vec<_>>());
    assert_eq!(back.element_set("AORTA").unwrap().members.len(), h.element_set("AORTA").unwrap().members.len());
}

#[test]
fn defect_lists_parse_with_defaults_and_refuse_bad_amounts() {
    let l = HeartDefect::parse_list("cut:0.5,corner:-0.3,wedges,lps,inverted:3").unwrap();
    assert_eq!(
        l,
        [
            HeartDefect::Cut { depth: 0.5 },
            HeartDefect::Corner { min_jacobian: -0.3 },
            HeartDefect::Wedges { count: 4 },
            HeartDefect::Lps,
            HeartDefect::Inverted { count: 3 }
        ]
    );
    assert_eq!(HeartDefect::parse_list("all").unwrap(), HeartDefect::all());
    let over = HeartDefect::parse_list("all, corner:-0.5").unwrap();
    assert_eq!(over.len(), 6);
    assert!(over.contains(&HeartDefect::Corner { min_jacobian: -0.5 }), "a class after all sets its amount");
    for bad in ["cut:2", "corner:0.2", "lps:1", "wedges:0", "dents", "cut,cut", "lps,all", "all,all", "inverted:x"] {
        assert!(HeartDefect::parse_list(bad).is_err(), "{bad}");
    }
    let p = PhantomParams { heart_defects: vec![HeartDefect::Lps, HeartDefect::Lps], ..Default::default() };
    assert!(p.validate().unwrap_err().to_string().contains("heart_defects"));
    let json = serde_json::to_string(&HeartDefect::all()).unwrap();
    assert_eq!(serde_json::from_str::<Vec<HeartDefect>>(&json).unwrap(), HeartDefect::all());
    // the displayed form reads back as the same defect
    for d in HeartDefect::all().into_iter().chain([HeartDefect::Corner { min_jacobian: -0.45 }]) {
        assert_eq!(d.to_string().parse::<HeartDefect>().unwrap(), d, "{d}");
    }
}

#[test]
fn clean_phantom_json_has_no_defect_or_resolution_keys() {
    let m = model(0, vec![]);
    let json = serde_json::to_string_pretty(&m.info).unwrap();
    for key in ["heart_defects", "heart_elements", "resolution"] {
        assert!(!json.contains(key), "{key} in a clean phantom.json");
    }
}
