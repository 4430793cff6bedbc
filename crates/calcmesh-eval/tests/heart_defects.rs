//! Imperfect hearts meshed end to end (issue 22): a leaflet cutting into the wall is left
//! out of the tissue surface and reported, and the calcification stays out of every heart
//! element, as this crate's own point-in-element test sees it; the working region holds
//! the tissue near the calcification only.

use calcmesh_eval::checks::{calc_tets_in_tissue, heart_changed};
use calcmesh_eval::eval_mesh::calcify_case;
use calcmesh_phantom::defects::HeartDefect;
use calcmesh_phantom::{generate_model, PhantomParams, Preset};
use calcmesh_pipeline::background::Region;
use calcmesh_pipeline::calcify::Mask;
use calcmesh_pipeline::mesh_stage::{MeshParams, MeshReport};
use calcmesh_pipeline::parts::{PartMap, Role};

/// y_ca2 meshing as `eval-mesh` does it, plain DMTet (the defect handling comes before it).
fn params() -> MeshParams {
    let mut p = MeshParams { resample_factor: 1, ..Default::default() };
    p.opt.enabled = false;
    p.remesh.enabled = false;
    p
}

fn background_count(r: &MeshReport, key: &str) -> u64 {
    r.stages.iter().find(|s| s.stage == "background").and_then(|s| s.counts.get(key).copied()).unwrap()
}

#[test]
fn a_leaflet_cut_into_the_wall_is_reported_and_no_calcification_enters_tissue() {
    // severe seed 6: calcification along the attachment of a leaflet cut 1 mm into the wall
    let ph = generate_model(&PhantomParams {
        seed: 6,
        preset: Preset::Severe,
        heart_defects: vec![HeartDefect::Cut { depth: 1.0 }],
        ..Default::default()
    })
    .unwrap();
    let out = calcify_case(Mask::U8(&ph.truth_fine), &ph.heart, &params()).unwrap();
    let r = out.report.mesh.clone().unwrap();
    assert!(r.metrics.success, "{:?}", r.metrics.failure);
    assert_eq!(heart_changed(&ph.heart, &out.mesh), None);
    let (inside, hosts, depth) = calc_tets_in_tissue(&out.mesh, ph.heart.num_cells());
    assert!(inside.is_empty(), "{} tets in {hosts:?}, {depth} mm deep", inside.len());
    // the left-out cells are leaflet cells of the cut, each named in the report
    assert!(!r.heart_defects.is_empty());
    let cut: Vec<u64> = ph.info.heart_defects[0].elements.clone();
    let roles = PartMap::default().classify(&ph.heart).unwrap();
    for d in &r.heart_defects {
        for e in &d.elements {
            let c = ph.heart.cell_ids.iter().position(|x| x == e).unwrap();
            assert!(matches!(roles.roles[c], Role::Leaflet(_)), "element {e} is not a leaflet element");
        }
        assert!(d.elements.iter().any(|e| cut.contains(e)), "region {:?} has no cut element", d.elements);
        assert_eq!(d.component_distance_mm.len(), d.component_given_up_voxels.len());
    }
    assert!(r.warnings.iter().any(|w| w.code == "heart_defect_region"));
}

#[test]
fn the_working_region_holds_the_tissue_near_the_calcification_and_whole_heart_all_of_it() {
    let ph = generate_model(&PhantomParams { seed: 1, preset: Preset::Moderate, ..Default::default() }).unwrap();
    let local = calcify_case(Mask::U8(&ph.truth_fine), &ph.heart, &params()).unwrap().report.mesh.unwrap();
    let (region, tissue) = (background_count(&local, "region_cells"), background_count(&local, "tissue_cells"));
    assert!(region > 0 && 2 * region < tissue, "{region} of {tissue} tissue cells in the region");
    let mut whole = params();
    whole.background.region = Region::WholeHeart;
    let all = calcify_case(Mask::U8(&ph.truth_fine), &ph.heart, &whole).unwrap().report.mesh.unwrap();
    assert_eq!(background_count(&all, "region_cells"), background_count(&all, "tissue_cells"));
    assert!(local.metrics.success && all.metrics.success);
    // the same calcification either way: the same voxels meshed, contact on the same tissue
    let dice = |r: &MeshReport| r.metrics.dice.unwrap();
    assert!((dice(&local) - dice(&all)).abs() < 0.02, "{} vs {}", dice(&local), dice(&all));
}
