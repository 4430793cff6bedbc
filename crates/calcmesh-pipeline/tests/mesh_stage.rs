//! `mesh_stage::mesh` end to end on the lattice heart (tests/common): the heart is kept
//! exactly, calcification is appended with fresh ids, every calcification tetrahedron is
//! positive and outside the tissue, contact faces are heart faces, and an empty
//! segmentation returns the heart unchanged.

mod common;

use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::{topology, CellKind, Volume, VolumeMesh};
use calcmesh_pipeline::mesh_stage::{mesh, MeshOutput, MeshParams};
use calcmesh_pipeline::parts::PartMap;
use common::*;

fn assert_heart_untouched(heart: &VolumeMesh, out: &VolumeMesh) {
    let nn = heart.num_nodes();
    let nc = heart.num_cells();
    assert_eq!(&out.nodes[..nn], &heart.nodes[..], "a heart node moved");
    assert_eq!(&out.node_ids[..nn], &heart.node_ids[..]);
    assert_eq!(&out.kinds[..nc], &heart.kinds[..]);
    assert_eq!(&out.cell_ids[..nc], &heart.cell_ids[..]);
    assert_eq!(&out.offsets[..=nc], &heart.offsets[..]);
    assert_eq!(&out.connectivity[..heart.connectivity.len()], &heart.connectivity[..]);
    assert_eq!(&out.cell_part[..nc], &heart.cell_part[..]);
    for s in &heart.element_sets {
        assert_eq!(out.element_set(&s.name), Some(s));
    }
    for s in &heart.node_sets {
        assert_eq!(out.node_set(&s.name), Some(s));
    }
    for s in &heart.surfaces {
        assert!(out.surfaces.contains(s));
    }
}

fn check_output(lat: &LatticeHeart, heart: &VolumeMesh, out: &MeshOutput) {
    check_output_any(Some(lat), heart, out)
}

fn check_output_any(lat: Option<&LatticeHeart>, heart: &VolumeMesh, out: &MeshOutput) {
    out.mesh.validate().unwrap();
    assert_heart_untouched(heart, &out.mesh);
    let r = &out.report;
    assert!(r.metrics.success, "{:?}", r.metrics.failure);
    let calc = out.mesh.element_set("CALCIFICATION").unwrap();
    assert_eq!(calc.members.len(), out.mesh.num_cells() - heart.num_cells());
    let max_node = heart.max_node_id();
    let max_cell = heart.max_cell_id();
    assert!(out.mesh.node_ids[heart.num_nodes()..].iter().all(|&id| id > max_node));
    // tissue surface for the inside test
    let roles = PartMap::default().classify(heart).unwrap();
    let hs = topology::boundary_surface(heart, |c| roles.roles[c].is_valve_tissue());
    let bvh = TriangleBvh::new(&hs);
    for &c in &calc.members {
        let c = c as usize;
        assert_eq!(out.mesh.kinds[c], CellKind::Tet4);
        assert!(out.mesh.cell_ids[c] > max_cell);
        let p: Vec<[f64; 3]> = out.mesh.cell(c).iter().map(|&v| out.mesh.nodes[v as usize]).collect();
        let vol = calcmesh_mesh::quality::tet_volume(p[0], p[1], p[2], p[3]);
        assert!(vol > 0.0, "calcification element {} has volume {vol}", out.mesh.cell_ids[c]);
        let cen = [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a] + p[3][a]) / 4.0);
        assert!(!bvh.is_inside(cen), "calcification element {} inside tissue", out.mesh.cell_ids[c]);
        if let Some(lat) = lat {
            let cube = [cen[0] as usize, cen[1] as usize, cen[2] as usize];
            assert!(!lat.cubes.contains_key(&cube));
        }
    }
    // per-component sets partition CALCIFICATION
    let mut n = 0;
    for i in 1.. {
        match out.mesh.element_set(&format!("CALC_{i}")) {
            Some(s) => n += s.members.len(),
            None => break,
        }
    }
    assert_eq!(n, calc.members.len());
    // contact faces: faces of calcification cells whose nodes form a heart triangle; the
    // contact node set is exactly the heart nodes used by calcification cells
    let surf = out.mesh.surfaces.iter().find(|s| s.name == "CALC_CONTACT").unwrap();
    let mut heart_tris: Vec<[u32; 3]> = hs
        .triangles
        .iter()
        .map(|t| {
            let vn = hs.vertex_node.as_ref().unwrap();
            let mut k = t.map(|v| vn[v as usize]);
            k.sort_unstable();
            k
        })
        .collect();
    heart_tris.sort_unstable();
    assert!(!surf.faces.is_empty());
    for &(c, f) in &surf.faces {
        let cell = out.mesh.cell(c as usize);
        let lf = CellKind::Tet4.faces()[f as usize];
        let mut k = [cell[lf[0]], cell[lf[1]], cell[lf[2]]];
        k.sort_unstable();
        assert!(heart_tris.binary_search(&k).is_ok());
    }
    let contact = out.mesh.node_set("CALC_CONTACT_NODES").unwrap();
    let mut used: Vec<u32> = calc
        .members
        .iter()
        .flat_map(|&c| out.mesh.cell(c as usize).to_vec())
        .filter(|&v| (v as usize) < heart.num_nodes())
        .collect();
    used.sort_unstable();
    used.dedup();
    assert_eq!(contact.members, used);
    assert_eq!(r.metrics.merged_nodes, used.len());
    // the sliver set holds exactly the calcification tetrahedra below the bound, and the
    // report lists the worst of them by element id, smallest dihedral first
    let sl = &r.metrics.slivers;
    let below: Vec<u32> = calc
        .members
        .iter()
        .copied()
        .filter(|&c| {
            let p: Vec<[f64; 3]> = out.mesh.cell(c as usize).iter().map(|&v| out.mesh.nodes[v as usize]).collect();
            calcmesh_mesh::quality::tet_dihedral_range([p[0], p[1], p[2], p[3]]).0 < sl.below_deg
        })
        .collect();
    assert_eq!(sl.count, below.len());
    match out.mesh.element_set("CALC_SLIVERS") {
        Some(set) => {
            assert_eq!(set.members, below);
            assert_eq!(sl.element_set.as_deref(), Some("CALC_SLIVERS"));
        }
        None => assert!(below.is_empty() && sl.element_set.is_none(), "{} slivers but no set", below.len()),
    }
    assert_eq!(sl.worst.len(), below.len().min(calcmesh_pipeline::metrics::SLIVERS_LISTED));
    for (i, w) in sl.worst.iter().enumerate() {
        let c = out.mesh.cell_ids.iter().position(|&id| id == w.element_id).expect("listed element id exists");
        assert!(below.contains(&(c as u32)), "listed element {} is not a sliver", w.element_id);
        let heart_corners = out.mesh.cell(c).iter().filter(|&&v| (v as usize) < heart.num_nodes()).count();
        assert_eq!(w.heart_corners as usize, heart_corners, "element {}", w.element_id);
        if i == 0 {
            assert_eq!(w.min_dihedral_deg, r.metrics.quality.min_dihedral_deg);
        } else {
            assert!(w.min_dihedral_deg >= sl.worst[i - 1].min_dihedral_deg);
        }
    }
    // the calcification surface (the output, and what the metrics measure) is the boundary
    // of the calcification elements, also where slivers were peeled off
    let key = |f: [[f64; 3]; 3]| {
        let mut k = f.map(|p| p.map(f64::to_bits));
        k.sort_unstable();
        k
    };
    let mut count: std::collections::HashMap<[[u64; 3]; 3], usize> = Default::default();
    for &c in &calc.members {
        let cell = out.mesh.cell(c as usize);
        for lf in CellKind::Tet4.faces() {
            *count.entry(key([lf[0], lf[1], lf[2]].map(|i| out.mesh.nodes[cell[i] as usize]))).or_default() += 1;
        }
    }
    let mut boundary: Vec<[[u64; 3]; 3]> = count.into_iter().filter(|(_, n)| *n == 1).map(|(k, _)| k).collect();
    let s = &out.calc_surface;
    let mut surface: Vec<[[u64; 3]; 3]> = s.triangles.iter().map(|t| key(t.map(|v| s.vertices[v as usize]))).collect();
    boundary.sort_unstable();
    surface.sort_unstable();
    let only_surface = surface.iter().filter(|f| boundary.binary_search(f).is_err()).count();
    let only_boundary = boundary.iter().filter(|f| surface.binary_search(f).is_err()).count();
    assert!(
        only_surface == 0 && only_boundary == 0 && surface.len() == boundary.len(),
        "calc_surface is not the boundary of the calcification elements: {only_surface} of its {} triangles are \
         not boundary faces, {only_boundary} of the {} boundary faces are not in it",
        surface.len(),
        boundary.len()
    );
}

fn image_seg(lat: &LatticeHeart, inside: impl Fn([f64; 3]) -> bool + Sync) -> Volume<u8> {
    segmentation(lat, 2, inside)
}

#[test]
fn mesh_appends_calcification_and_keeps_the_heart() {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    let seg = image_seg(&lat, |p| ball([6.0, 6.0, 6.0], 2.0)(p) || ball([9.5, 10.0, 5.5], 1.2)(p));
    let out = mesh(&seg, &heart, &MeshParams::default()).unwrap();
    check_output(&lat, &heart, &out);
    let r = &out.report;
    assert!(!r.empty_segmentation);
    assert!(r.metrics.dice.unwrap() > 0.6, "{:?}", r.metrics.dice);
    assert!(r.metrics.hd95_mm.unwrap() < 1.0);
    assert!(r.metrics.quality.mean_scaled_jacobian > 0.2);
    // the report serialises
    let json = serde_json::to_string_pretty(r).unwrap();
    assert!(json.contains("\"background\"") && json.contains("\"dice\""));
}

#[test]
fn empty_segmentation_returns_the_heart_unchanged() {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    let seg = image_seg(&lat, |_| false);
    let out = mesh(&seg, &heart, &MeshParams::default()).unwrap();
    assert_eq!(out.mesh, heart);
    assert!(out.report.empty_segmentation);
    assert!(out.report.metrics.success);
    assert!(out.report.warnings.iter().any(|w| w.code == "empty_segmentation"));
    // the report says the slivers were counted (none), not that counting was off
    assert_eq!((out.report.metrics.slivers.below_deg, out.report.metrics.slivers.count), (5.0, 0));
}

#[test]
fn a_calcification_away_from_the_heart_is_dropped() {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    // a free ball above the wall touching nothing
    let seg = image_seg(&lat, |p| ball([8.0, 4.0, 9.5], 1.5)(p) || ball([6.0, 6.0, 6.0], 2.0)(p));
    let out = mesh(&seg, &heart, &MeshParams::default()).unwrap();
    check_output(&lat, &heart, &out);
    let dropped = out.report.components.iter().filter(|c| c.dropped).count();
    assert_eq!(dropped, 1, "{:?}", out.report.components);
    assert!(out.report.warnings.iter().any(|w| w.code == "dropped_free_components"));
    // the output surface (and the metrics taken on it) is what the mesh holds: nothing of
    // the dropped ball, all of the kept component
    let near_free_ball = |p: &[f64; 3]| (0..3).map(|k| (p[k] - [8.0, 4.0, 9.5][k]).powi(2)).sum::<f64>() < 2.0 * 2.0;
    assert!(!out.calc_surface.vertices.is_empty());
    let bad: Vec<_> = out.calc_surface.vertices.iter().filter(|p| near_free_ball(p)).collect();
    assert!(
        bad.is_empty(),
        "the dropped component is in calc_surface: {:?} {:?}",
        &bad[..bad.len().min(5)],
        out.report.components
    );
}

#[test]
fn calcification_inside_the_tissue_does_not_count_against_the_metrics() {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    let on_wall = ball([6.0, 6.0, 6.0], 2.0);
    // a block well inside the wall slab (z 3–5): no mesh sharing the heart's nodes holds it
    let in_wall =
        |p: [f64; 3]| (9.0..12.0).contains(&p[0]) && (9.0..12.0).contains(&p[1]) && (3.6..4.4).contains(&p[2]);
    let a = mesh(&image_seg(&lat, &on_wall), &heart, &MeshParams::default()).unwrap();
    // (the fixture's segmentations leave the heart's cubes out; set the block's voxels here)
    let mut seg = image_seg(&lat, &on_wall);
    for i in 0..seg.len() {
        let c = seg.ijk(i);
        if in_wall(seg.voxel_to_world(c.map(|x| x as f64))) {
            seg.data[i] = 1;
        }
    }
    let b = mesh(&seg, &heart, &MeshParams::default()).unwrap();
    check_output(&lat, &heart, &b);
    let (da, db) = (a.report.metrics.dice.unwrap(), b.report.metrics.dice.unwrap());
    assert!(
        b.report.calcified_voxels > a.report.calcified_voxels + 50,
        "the block is in the input: {} vs {}",
        b.report.calcified_voxels,
        a.report.calcified_voxels
    );
    assert!((da - db).abs() < 0.01, "Dice {da} without the block, {db} with it");
    // against the whole input (block included) the same mesh would score far lower
    let y = b.y_ca2.as_ref().unwrap();
    let vox = calcmesh_mesh::voxelize::voxelize_surface(&b.calc_surface, y.dims, *y.affine());
    let whole = calcmesh_pipeline::metrics::dice(&vox, y).unwrap();
    assert!(whole < db - 0.1, "Dice against the whole input {whole}, outside the tissue {db}");
    let (ha, hb) = (a.report.metrics.hd95_mm.unwrap(), b.report.metrics.hd95_mm.unwrap());
    assert!((ha - hb).abs() < 0.1, "HD95 {ha} without the block, {hb} with it");
}

#[test]
fn a_segmentation_in_another_frame_is_a_clear_error() {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    let seg = image_seg(&lat, |_| true);
    let far = Volume::from_data(
        seg.dims,
        calcmesh_mesh::Affine::from_parts([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5]], [500.0, 0.0, 0.0]),
        seg.data.clone(),
    )
    .unwrap();
    let err = mesh(&far, &heart, &MeshParams::default()).unwrap_err();
    assert!(err.to_string().contains("does not overlap"), "{err}");
}

#[test]
fn a_calcification_shell_around_a_void_is_one_solid_without_tets_in_the_void() {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    let c = [6.0, 4.0, 7.5];
    let seg = segmentation(&lat, 6, move |p| dist(p, c) <= 2.6 && dist(p, c) >= 1.3);
    let p = MeshParams { resample_factor: 1, image_spacing_mm: Some(0.5), ..Default::default() };
    let out = mesh(&seg, &heart, &p).unwrap();
    check_output(&lat, &heart, &out);
    let solids: Vec<_> = out.report.components.iter().filter(|c| !c.dropped).collect();
    assert_eq!(solids.len(), 1, "{:?}", out.report.components);
    assert_eq!(solids[0].cavities, 1);
    let calc = out.mesh.element_set("CALCIFICATION").unwrap();
    for &e in &calc.members {
        let cell = out.mesh.cell(e as usize);
        let cen = [0, 1, 2].map(|a| cell.iter().map(|&v| out.mesh.nodes[v as usize][a]).sum::<f64>() / 4.0);
        assert!(dist(cen, c) > 1.0, "a calcification tetrahedron in the void");
    }
}

/// Phantoms of every preset (one seed each; calcmesh-eval's `tests/studies.rs` runs 20): success, the
/// heart kept exactly, positive calcification tetrahedra outside the tissue, contact
/// faces on heart faces, every DMTet surface passing every check.
#[test]
fn phantoms_of_every_preset_mesh_with_every_property() {
    use calcmesh_phantom::{generate_model, PhantomParams, Preset};
    let (mut peeled, mut listed, mut nudged, mut cavity_solids_changed) = (0, 0, 0, 0);
    // severe seed 12 has a solid with a cavity (calcification around a piece of tissue)
    for (preset, seed) in [(Preset::Mild, 1), (Preset::Moderate, 2), (Preset::Severe, 3), (Preset::Severe, 12)] {
        let ph = generate_model(&PhantomParams { seed, preset, ..Default::default() }).unwrap();
        let p = MeshParams { resample_factor: 1, ..Default::default() };
        let out = mesh(&ph.truth_fine, &ph.heart, &p).unwrap();
        assert!(out.report.metrics.surface_checks.iter().all(|c| c.ok()), "{preset:?}");
        check_output_any(None, &ph.heart, &out);
        assert!(out.report.metrics.dice.unwrap() > 0.5, "{preset:?}: {:?}", out.report.metrics.dice);
        peeled += out.report.components.iter().map(|c| c.peel.peeled).sum::<usize>();
        listed += out.report.metrics.slivers.worst.len();
        nudged += out.report.components.iter().map(|c| c.nudge.moves).sum::<usize>();
        cavity_solids_changed += out
            .report
            .components
            .iter()
            .filter(|c| !c.dropped && c.cavities > 0 && (c.peel.peeled > 0 || c.nudge.moves > 0))
            .count();
    }
    assert!(cavity_solids_changed > 0, "no solid with a cavity was peeled or nudged: the checks above did not see one");
    assert!(nudged > 0, "no vertex was nudged: the checks above did not see a nudged solid");
    assert!(peeled > 0, "no sliver was peeled: the surface check above did not see a peeled solid");
    assert!(listed > 0, "no tetrahedron below 5°: the sliver-set check above saw only empty sets");
}

/// The sliver set never takes the name of a heart set, can be turned off, and its bound
/// is checked.
#[test]
fn the_sliver_set_keeps_clear_of_heart_sets_and_can_be_turned_off() {
    use calcmesh_pipeline::mesh_stage::MeshStageError;
    let lat = LatticeHeart::standard();
    let mut heart = lat.mesh();
    heart.element_sets.push(calcmesh_mesh::NamedSet { name: "calc_slivers".into(), members: vec![0] });
    let seg = image_seg(&lat, ball([6.0, 6.0, 6.0], 2.0));
    let err = mesh(&seg, &heart, &MeshParams::default()).unwrap_err();
    assert!(err.to_string().contains("CALC_SLIVERS"), "{err}");
    let mut p = MeshParams::default();
    p.assemble.sliver_below_deg = 0.0;
    let out = mesh(&seg, &heart, &p).unwrap();
    assert_eq!(out.mesh.element_set("calc_slivers").map(|s| &s.members), Some(&vec![0]), "the heart's set changed");
    assert_eq!(out.report.metrics.slivers.count, 0);
    assert!(out.report.metrics.slivers.element_set.is_none());
    p.assemble.sliver_below_deg = 70.0;
    match mesh(&seg, &heart, &p) {
        Err(e @ MeshStageError::BadParams(_)) => assert!(e.to_string().contains("sliver_below_deg"), "{e}"),
        other => panic!("expected BadParams, got {:?}", other.map(|o| o.report.metrics.slivers)),
    }
}

/// Issue 22: hearts with the defects of real meshes that cannot hurt the result are meshed,
/// with the heart untouched and the defect reported: negative corner Jacobians (down to
/// −0.5), cusps touching at the commissures with nodes of their own, collapsed hexes written
/// as wedges, inverted elements away from the valve, and an LPS export given with its frame.
#[test]
fn hearts_with_harmless_defects_are_meshed_and_the_defects_reported() {
    use calcmesh_phantom::defects::HeartDefect;
    use calcmesh_phantom::{generate, PhantomParams};
    use calcmesh_pipeline::calcify::{calcify, Input, Mask};
    use calcmesh_pipeline::config::Config;
    use calcmesh_pipeline::heart_check::HeartFrame;
    let cases: [(HeartDefect, Option<&str>); 6] = [
        (HeartDefect::Commissure { columns: 2 }, Some("tissue_contact_faces")),
        (HeartDefect::Corner { min_jacobian: -0.5 }, Some("negative_corner_jacobian")),
        (HeartDefect::Corner { min_jacobian: -0.2 }, Some("negative_corner_jacobian")),
        (HeartDefect::Wedges { count: 9 }, None),
        (HeartDefect::Inverted { count: 3 }, Some("inverted_far_elements")),
        (HeartDefect::Lps, None),
    ];
    for (defect, warning) in cases {
        let p =
            generate(&PhantomParams { size: 96, heart_defects: vec![defect.clone()], ..Default::default() }).unwrap();
        let mut cfg = Config::default();
        if defect == HeartDefect::Lps {
            cfg.heart.frame = HeartFrame::Lps;
        }
        let out =
            calcify(Input::Fine(Mask::U8(&p.truth_fine)), &p.heart, &cfg).unwrap_or_else(|e| panic!("{defect:?}: {e}"));
        assert!(out.report.success, "{defect:?}: {:?}", out.report.failed_checks);
        assert_heart_untouched(&p.heart, &out.mesh);
        let codes: Vec<&str> = out.report.warnings.iter().map(|w| w.code.as_str()).collect();
        if let Some(w) = warning {
            assert!(codes.contains(&w), "{defect:?}: warnings {codes:?}");
        }
        // under strict_heart every warned defect is refused, naming an element
        if warning.is_some() {
            cfg.heart.strict_heart = true;
            let e = calcify(Input::Fine(Mask::U8(&p.truth_fine)), &p.heart, &cfg).unwrap_err();
            assert_eq!(e.stage, "check_inputs", "{defect:?}");
            assert!(e.to_string().contains("element "), "{defect:?}: {e}");
        }
    }
}

/// The post-processing's metrics, computed beside the meshing core (`side`), are in the
/// report as when they ran in turn: the summary with CD_heart before and after, and their
/// time listed right after the post-processing's; the heart context built beside the
/// background leaves the mesh as it was (the same mesh with `--threads 1` and 2).
#[test]
fn metrics_made_beside_the_meshing_core_are_reported_in_order() {
    use calcmesh_phantom::{generate, PhantomParams};
    use calcmesh_pipeline::calcify::{calcify, Input, Mask};
    use calcmesh_pipeline::config::Config;
    let p = generate(&PhantomParams { size: 96, ..Default::default() }).unwrap();
    let cfg = Config::default();
    let seg = p.truth.map(f32::from);
    let run = || calcify(Input::Segmentation(Mask::F32(&seg)), &p.heart, &cfg).expect("meshed");
    let out = run();
    let post = out.report.postprocess.as_ref().expect("the post-processing's summary");
    assert!(post.before.cd_heart_mm.is_some() && post.after.cd_heart_mm.is_some(), "{post:?}");
    let stages: Vec<&str> = out.report.timings.iter().map(|t| t.stage.as_str()).collect();
    let at = stages.iter().position(|s| *s == "postprocess").expect("postprocess timed");
    assert_eq!(stages.get(at + 1), Some(&"postprocess_metrics"), "{stages:?}");
    assert!(out.y_ca2.is_some(), "y_ca2 kept");
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
    assert!(one.mesh.nodes == out.mesh.nodes && one.mesh.connectivity == out.mesh.connectivity, "threads changed it");
}
