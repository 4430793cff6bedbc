//! Small calcification components touching the tissue are kept by the default pipeline:
//! thin caps of 8–9 y_ca2 voxels on the lattice heart's wall (below the background
//! lattice's resolution) are in the mesh, and most are lost without the small-component
//! nodes ([`calcmesh_pipeline::background::BackgroundParams::small_component_voxels`]).

mod common;

use calcmesh_pipeline::mesh_stage::{mesh, MeshParams};
use common::*;

/// Thin caps on the top of the wall slab (z = 5): one y_ca2 voxel thick (1/3 mm, the
/// y_ca2 grid given directly, factor 1, for a 1 mm CTA: heart edges are 3 voxels as in
/// the phantoms), 3 × 3 or 2 × 4 voxels, at five places away from the leaflets.
fn caps() -> Vec<([f64; 3], [f64; 3])> {
    let h = 1.0 / 3.0;
    let mut v = Vec::new();
    for (ox, oy) in [(3.0, 11.0), (3.5, 11.5), (5.2, 3.3), (10.0, 4.0), (12.5, 12.5)] {
        for (nx, ny) in [(3.0, 3.0), (2.0, 4.0)] {
            v.push(([ox, oy, 5.0], [ox + nx * h - 0.01, oy + ny * h - 0.01, 5.0 + h - 0.01]));
        }
    }
    v
}

/// Meshes every cap alone with the default parameters except `small_component_voxels`.
fn mesh_caps(small_component_voxels: usize) -> Vec<(usize, calcmesh_pipeline::mesh_stage::MeshMetrics)> {
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    caps()
        .into_iter()
        .map(|(lo, hi)| {
            let seg = segmentation(&lat, 3, cuboid(lo, hi));
            let n = seg.data.iter().filter(|&&v| v != 0).count();
            let mut p = MeshParams { resample_factor: 1, image_spacing_mm: Some(1.0), ..Default::default() };
            p.background.small_component_voxels = small_component_voxels;
            (n, mesh(&seg, &heart, &p).unwrap().report.metrics)
        })
        .collect()
}

#[test]
fn thin_caps_of_eight_or_nine_voxels_on_the_wall_are_in_the_mesh() {
    let d = calcmesh_pipeline::background::BackgroundParams::default();
    for (k, (n, m)) in mesh_caps(d.small_component_voxels).iter().enumerate() {
        assert!(*n == 8 || *n == 9, "cap {k}: {n} voxels");
        assert!(m.success, "cap {k}: {:?}", m.failure);
        assert_eq!(m.lost_components, 0, "cap {k}");
        assert!(m.merged_nodes > 0, "cap {k}: not joined to the heart");
        assert!(m.dice.unwrap() >= 0.9, "cap {k}: Dice {:?}", m.dice);
        assert!(m.hd95_mm.unwrap() < 0.6, "cap {k}: HD95 {:?}", m.hd95_mm);
        let r = m.volume_retained.unwrap();
        assert!((0.8..1.6).contains(&r), "cap {k}: volume retained {r}");
    }
}

#[test]
fn without_the_small_component_nodes_most_thin_caps_are_lost() {
    let runs = mesh_caps(0);
    let failed = runs.iter().filter(|(_, m)| !m.success).count();
    let lost = runs.iter().filter(|(_, m)| m.lost_components > 0).count();
    assert!(failed >= 5 && lost >= 3, "{failed} of {} caps failed, {lost} lost", runs.len());
}
