//! Small calcification components touching the tissue are kept by the default pipeline:
//! thin caps of 8–9 y_ca2 voxels on the lattice heart's wall (below the background
//! lattice's resolution) are in the mesh, and most are lost without the small-component
//! nodes ([`calcmesh_pipeline::background::BackgroundParams::small_component_voxels`]).

mod common;

use calcmesh_mesh::isosurface::grid_isosurface;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::voxelize::voxelize_surface;
use calcmesh_phantom::{generate_model, PhantomParams, Preset};
use calcmesh_pipeline::background::{background, NodeRole};
use calcmesh_pipeline::dmtet::{boundary_probe, sample_sdf};
use calcmesh_pipeline::dmtet_opt::dmtet_opt;
use calcmesh_pipeline::mesh_stage::{mesh, prepare_segmentation, MeshParams};
use calcmesh_pipeline::morphology::label_components;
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

/// Per case (DIAG_CASES = `preset:seed,...`, default the cohort's worst): every y_ca2
/// component outside the tissue, what the background saw in it, and where the HD95 comes
/// from. Prints; asserts nothing beyond the pipeline running.
#[test]
#[ignore = "diagnosis; prints numbers (release: seconds per case)"]
fn small_component_diagnosis() {
    let cases = std::env::var("DIAG_CASES").unwrap_or_else(|_| "severe:6,mild:0,mild:4,mild:16,mild:24".into());
    let mut mp = MeshParams { resample_factor: 1, ..Default::default() };
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(v) = env("DIAG_RS") {
        mp.background.refine_spacing = v;
    }
    if let Some(v) = env("DIAG_RC") {
        mp.background.refine_clearance = v;
    }
    if let Some(v) = env("DIAG_SMALL") {
        mp.background.small_component_voxels = v as usize;
    }
    if let Some(v) = env("DIAG_SHELL") {
        mp.background.small_component_shell = v != 0.0;
    }
    for case in cases.split(',') {
        let (p, s) = case.split_once(':').unwrap();
        let preset = match p {
            "mild" => Preset::Mild,
            "moderate" => Preset::Moderate,
            "severe" => Preset::Severe,
            _ => Preset::Default,
        };
        let seed: u64 = s.parse().unwrap();
        let ph = generate_model(&PhantomParams { seed, preset, ..Default::default() }).unwrap();
        let t0 = std::time::Instant::now();
        let out = mesh(&ph.truth_fine, &ph.heart, &mp).unwrap();
        let secs = t0.elapsed().as_secs_f64();
        let m = &out.report.metrics;
        println!(
            "== {p}-{seed}: {secs:.2} s success {} dice {:?} hd95 {:?} cd {:?} retained {:?} lost {} (+{} small) {:?}",
            m.success,
            m.dice,
            m.hd95_mm,
            m.cd_mm,
            m.volume_retained,
            m.lost_components,
            m.lost_small_components,
            m.failure
        );
        let roles = mp.parts.classify(&ph.heart).unwrap();
        let y = prepare_segmentation(&ph.truth_fine, &ph.heart, 10.0 * 1.25 + 3.0 * 1.25, 1).unwrap();
        let h = y.spacing()[0];
        let bg = background(&ph.heart, &roles, 1.25, h, Some(&y), &mp.background).unwrap();
        let dm = dmtet_opt(&bg, &y, &mp.dmtet, &mp.opt).unwrap();
        let count = |k: &str| bg.report.counts.get(k).copied();
        println!(
            "   background: {:?} small-component nodes, {:?} refinement nodes in all, {:?} interior nodes",
            count("small_component_points"),
            count("refine_points"),
            count("interior_nodes")
        );
        let tissue = voxelize_surface(&bg.heart_surface, y.dims, *y.affine());
        let mut y_out = y.clone();
        for (v, &t) in y_out.data.iter_mut().zip(&tissue.data) {
            if t != 0 {
                *v = 0;
            }
        }
        let hb = TriangleBvh::new(&bg.heart_surface);
        let raw = sample_sdf(&bg, &y);
        let probe = boundary_probe(&bg, &y, mp.dmtet.probe_voxels);
        let kept = voxelize_surface(&out.calc_surface, y.dims, *y.affine());
        let lab = label_components(&y_out);
        for c in 0..lab.count() {
            let vox: Vec<usize> = (0..y.len()).filter(|&i| lab.labels[i] == c as u32 + 1).collect();
            let pts: Vec<[f64; 3]> = vox
                .iter()
                .map(|&i| {
                    let q = y.ijk(i);
                    y.voxel_to_world([q[0] as f64, q[1] as f64, q[2] as f64])
                })
                .collect();
            let centre = [0, 1, 2].map(|a| pts.iter().map(|p| p[a]).sum::<f64>() / pts.len() as f64);
            let thick = pts.iter().map(|&p| hb.distance(p)).fold(0.0f64, f64::max);
            let covered = vox.iter().filter(|&&i| kept.data[i] != 0).count();
            let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for p in &pts {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a] - h);
                    hi[a] = hi[a].max(p[a] + h);
                }
            }
            let (mut ni, mut ni_in, mut nh, mut nh_in) = (0, 0, 0, 0);
            for (k, p) in bg.nodes.iter().enumerate() {
                if !(0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]) {
                    continue;
                }
                match bg.roles[k] {
                    NodeRole::Interior => {
                        ni += 1;
                        ni_in += (raw[k] > 0.0) as usize;
                    }
                    NodeRole::HeartBoundary => {
                        nh += 1;
                        nh_in += (probe[k] > 0.5) as usize;
                    }
                    _ => {}
                }
            }
            let dm_hits = dm
                .components
                .iter()
                .filter(|s| s.surface.vertices.iter().any(|p| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a])))
                .count();
            println!(
                "   y_out comp {c}: {} vox at ({:.1}, {:.1}, {:.1}), max dist from tissue {thick:.2} mm, {covered} covered by mesh; \
                 box: interior {ni} ({ni_in} inside), heart {nh} ({nh_in} probe > ½); DMTet comps in box {dm_hits}",
                vox.len(),
                centre[0],
                centre[1],
                centre[2]
            );
        }
        // where the HD95 comes from: samples of either surface far from the other
        let target = grid_isosurface(&y_out, 0.5);
        if !out.calc_surface.triangles.is_empty() && !target.triangles.is_empty() {
            let (bc, bt) = (TriangleBvh::new(&out.calc_surface), TriangleBvh::new(&target));
            let far = |s: &calcmesh_mesh::TriSurface, other: &TriangleBvh| {
                let mut v: Vec<(f64, [f64; 3])> = s
                    .triangles
                    .iter()
                    .map(|t| {
                        let c = [0, 1, 2].map(|a| t.iter().map(|&i| s.vertices[i as usize][a]).sum::<f64>() / 3.0);
                        (other.distance(c), c)
                    })
                    .collect();
                v.sort_by(|a, b| b.0.total_cmp(&a.0));
                let n_far = v.iter().filter(|x| x.0 > 2.0).count();
                (n_far, v.len(), v.first().copied())
            };
            println!(
                "   mesh→target: far (> 2 mm) {:?}; target→mesh: far {:?}",
                far(&out.calc_surface, &bt),
                far(&target, &bc)
            );
        }
    }
}
