//! Properties of the segmentation post-processing (issue 6): on a hand-made aortic root
//! (tests/seg_common) with nodules drawn at known places.

mod seg_common;

use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::voxelize::voxelize_cells;
use calcmesh_mesh::{Volume, VolumeMesh};
use calcmesh_pipeline::morphology::label_components;
use calcmesh_pipeline::parts::PartMap;
use calcmesh_pipeline::postprocess::{postprocess, PostprocessOutput, PostprocessParams};
use calcmesh_pipeline::seg_metrics::cd_heart;
use seg_common::*;

fn run(y0: &Volume<u8>, heart: &VolumeMesh, params: &PostprocessParams) -> PostprocessOutput {
    postprocess(y0, heart, &PartMap::default(), params).expect("postprocess")
}

/// Fine tissue mask of every heart cell on the output grid.
fn fine_tissue(heart: &VolumeMesh, out: &PostprocessOutput) -> Volume<u8> {
    voxelize_cells(heart, |_| true, out.y_ca2.dims, *out.y_ca2.affine())
}

fn heart_bvh(heart: &VolumeMesh) -> TriangleBvh {
    TriangleBvh::new(&boundary_surface(heart, |_| true))
}

/// True when fine voxel `n` of `mask`'s grid shares a face with a voxel of `tissue`.
fn on_tissue(mask: &Volume<u8>, tissue: &Volume<u8>, n: usize) -> bool {
    let p = mask.ijk(n).map(|x| x as i64);
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
        .iter()
        .any(|d| tissue.get_checked(p[0] + d[0], p[1] + d[1], p[2] + d[2]) == Some(1))
}

/// True when some output voxel is 6-adjacent to a tissue voxel.
fn touches(mask: &Volume<u8>, tissue: &Volume<u8>) -> bool {
    (0..mask.len()).any(|n| mask.data[n] != 0 && on_tissue(mask, tissue, n))
}

#[test]
fn empty_in_gives_empty_out() {
    let (dims, a) = grid();
    let heart = heart(true);
    let out = run(&Volume::filled(dims, a, 0u8), &heart, &PostprocessParams::default());
    assert_eq!(count(&out.y_ca2), 0);
    assert_eq!(out.report.output_components, 0);
    // the output is on the 3× grid of the image around the heart
    assert_eq!(out.y_ca2.spacing().map(|s| (s * 1e6).round()), [1.25e6 / 3.0; 3].map(|s: f64| s.round()));
    assert!(out.y_ca2.dims.iter().all(|&d| d < 3 * 56));
}

#[test]
fn a_nodule_two_to_three_voxels_above_a_leaflet_ends_up_attached() {
    let (dims, a) = grid();
    let heart = heart(false);
    // leaflet 1 spans 1°–119°; its aortic side is z = 0.8 (coarse tissue layer at
    // z = 0.625); the nodule's voxels start at z = 4.375: a gap of 2 voxels, 2.95 mm
    let c = snap(cyl(5.0, 60.0, 5.625));
    let y0 = ball(dims, a, &[(c, 1.3)]);
    assert_eq!(count(&y0), 7);
    let bvh = heart_bvh(&heart);
    let before = cd_heart(&y0, &bvh).unwrap();
    let out = run(&y0, &heart, &PostprocessParams::default());
    assert_eq!(out.report.groups.each_ref().map(|g| g.components), [0, 1, 0, 0]);
    let tissue = fine_tissue(&heart, &out);
    assert_eq!(out.report.output_components, 1);
    assert!(touches(&out.y_ca2, &tissue), "the nodule must touch the leaflet");
    let after = cd_heart(&out.y_ca2, &bvh).unwrap();
    // the nodule keeps its own extent (≈ 2.6 mm), so the mean distance cannot be 0, but
    // the gap (≈ 3 mm) must be gone
    assert!(after < before - 1.5, "CD_heart {before:.3} -> {after:.3}");
    // the closest calcification surface sample is on the heart
    let pts = calcmesh_pipeline::seg_metrics::surface_points(&out.y_ca2);
    let dmin = pts.iter().map(|&p| bvh.distance(p)).fold(f64::INFINITY, f64::min);
    assert!(dmin < 0.25, "closest surface sample {dmin:.3} mm from the heart");
}

#[test]
fn the_gap_under_an_eroded_nodule_is_filled_like_the_truth() {
    // truth: a nodule of radius 2.5 mm standing on leaflet 2 (aortic side z = 0.8) on a
    // foot as wide as itself (what a closing along the normal can recover: the gap under
    // the nodule's silhouette); the "segmentation" lost the 2 voxel layers next to the
    // tissue, as a real segmenter does
    let (dims, a) = grid();
    let heart = heart(false);
    let c = snap(cyl(3.5, 180.0, 4.0));
    let r = 2.5;
    let in_truth = |p: [f64; 3]| {
        let d2 = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2);
        let ball = d2 + (p[2] - c[2]).powi(2) <= r * r;
        let foot = d2 <= r * r && p[2] >= Z_LEAFLET.1 && p[2] <= c[2];
        ball || foot
    };
    let y0 = Volume::from_fn(dims, a, |i, j, k| {
        let p = a.apply([i as f64, j as f64, k as f64]);
        (in_truth(p) && p[2] > Z_LEAFLET.1 + 2.0 * 1.25 + 0.1) as u8
    });
    let out = run(&y0, &heart, &PostprocessParams::default());
    let tissue = fine_tissue(&heart, &out);
    let y = &out.y_ca2;
    let truth = Volume::from_fn(y.dims, *y.affine(), |i, j, k| {
        let n = i + y.dims[0] * (j + y.dims[1] * k);
        (in_truth(y.affine().apply([i as f64, j as f64, k as f64])) && tissue.data[n] == 0) as u8
    });
    // references on the fine grid: the input and the coarse truth, upsampled, minus tissue
    let on_fine = |v: &Volume<u8>| {
        let mut f = v.resample_nearest(y.dims, *y.affine());
        for (x, &t) in f.data.iter_mut().zip(&tissue.data) {
            if t != 0 {
                *x = 0;
            }
        }
        f
    };
    let coarse_truth = Volume::from_fn(dims, a, |i, j, k| in_truth(a.apply([i as f64, j as f64, k as f64])) as u8);
    let dice = |v: &Volume<u8>| calcmesh_pipeline::seg_metrics::dice(v, &truth).unwrap();
    let before = dice(&on_fine(&y0));
    let ceiling = dice(&on_fine(&coarse_truth));
    let after = dice(y);
    assert!(touches(y, &tissue));
    assert!(after > before + 0.1, "Dice {before:.3} -> {after:.3}");
    eprintln!("Dice before {before:.3}, after {after:.3}, coarse truth {ceiling:.3}");
    assert!(after > ceiling - 0.1, "Dice {after:.3}, the coarse truth reaches {ceiling:.3}");
    // volume: no more overestimation than the coarse truth itself has, plus 25 %
    let ratio = count(y) as f64 / count(&truth) as f64;
    let ceiling_ratio = count(&on_fine(&coarse_truth)) as f64 / count(&truth) as f64;
    eprintln!("volume ratio {ratio:.2} (coarse truth {ceiling_ratio:.2})");
    assert!(ratio > 0.8 && ratio < ceiling_ratio + 0.25, "volume ratio {ratio:.2}, coarse truth {ceiling_ratio:.2}");
}

#[test]
fn two_nodules_three_voxels_apart_on_different_leaflets_are_not_fused() {
    let (dims, a) = grid();
    let heart = heart(false);
    // both rest on the leaflets' aortic side (z 0.8) either side of the commissure at
    // 0° between leaflet 3 (y < 0) and leaflet 1 (y > 0): voxel rows y = ±1.875 …
    // ±4.375, so the nearest voxel centres are 3 voxels (3.75 mm) apart
    let y0 = Volume::from_fn(dims, a, |i, j, k| {
        let p = a.apply([i as f64, j as f64, k as f64]);
        let row = (1.8..4.5).contains(&p[1].abs());
        (row && (5.0..8.2).contains(&p[0]) && (1.8..3.2).contains(&p[2])) as u8
    });
    let comps = label_components(&y0);
    assert_eq!(comps.count(), 2, "two input nodules");
    assert_eq!(count(&y0), 2 * 3 * 3 * 2);
    let out = run(&y0, &heart, &PostprocessParams::default());
    assert_eq!(out.report.groups.each_ref().map(|g| g.components), [0, 1, 0, 1]);
    let fc = label_components(&out.y_ca2);
    assert_eq!(fc.count(), 2, "the two nodules must stay apart");
    let tissue = fine_tissue(&heart, &out);
    assert!(touches(&out.y_ca2, &tissue));
}

#[test]
fn output_never_overlaps_heart_voxels() {
    let (dims, a) = grid();
    let heart = heart(true);
    // nodules pressed into the leaflets and the wall, a bridge leaflet–wall, a plaque
    // deep in the wall and one in the LV
    let y0 = ball(
        dims,
        a,
        &[
            (cyl(4.0, 200.0, 0.8), 2.0),
            (cyl(9.5, 300.0, 1.5), 2.0),
            (cyl(11.0, 20.0, 8.0), 1.5),
            (cyl(10.0, 90.0, -14.0), 2.5),
        ],
    );
    let out = run(&y0, &heart, &PostprocessParams::default());
    let tissue = fine_tissue(&heart, &out);
    assert!(count(&out.y_ca2) > 0);
    for n in 0..tissue.len() {
        assert!(!(tissue.data[n] != 0 && out.y_ca2.data[n] != 0), "output voxel {:?} is tissue", out.y_ca2.ijk(n));
    }
}

#[test]
fn input_voxels_outside_tissue_are_kept() {
    let (dims, a) = grid();
    let heart = heart(false);
    // a nodule resting on leaflet 3 plus part of it inside the leaflet
    let y0 = ball(dims, a, &[(cyl(5.0, 300.0, 1.9), 1.9)]);
    let out = run(&y0, &heart, &PostprocessParams::default());
    let tissue = fine_tissue(&heart, &out);
    let lo = out.report.coarse_box.lo;
    let y = &out.y_ca2;
    let mut checked = 0;
    for n in 0..y.len() {
        let f = y.ijk(n);
        let c = [0, 1, 2].map(|d| f[d] / 3 + lo[d]);
        if y0.get(c[0], c[1], c[2]) != 0 && tissue.data[n] == 0 {
            assert_eq!(y.data[n], 1, "fine voxel {f:?} of input voxel {c:?} was dropped");
            checked += 1;
        }
    }
    assert!(checked > 27 * 10, "{checked}");
}

#[test]
fn a_bright_blob_outside_the_aorta_far_from_the_heart_is_removed() {
    let (dims, a) = grid();
    let heart = heart(true);
    // a real nodule on leaflet 2, a blob 6 mm outside the wall (inside the offset
    // distance of 12.5 mm, so only the distance rule can remove it), one beyond it
    let y0 = ball(
        dims,
        a,
        &[(cyl(5.0, 180.0, 1.9), 1.5), (cyl(R_OUT + 6.0 + 1.5, 45.0, 5.0), 1.5), (cyl(R_OUT + 14.0, 250.0, 5.0), 1.5)],
    );
    assert_eq!(label_components(&y0).count(), 3);
    // (the outside-the-root rule would remove both blobs first)
    let out = run(&y0, &heart, &PostprocessParams { remove_outside_root: false, ..Default::default() });
    assert_eq!(out.report.output_components, 1);
    let kept = label_components(&out.y_ca2);
    assert_eq!(kept.count(), 1);
    // what is left is the leaflet nodule
    let n = (0..out.y_ca2.len()).find(|&n| out.y_ca2.data[n] != 0).unwrap();
    let p = out.y_ca2.voxel_to_world(out.y_ca2.ijk(n).map(|x| x as f64));
    assert!(in_lumen(p), "{p:?}");
    assert!(out.report.far_components_removed.components >= 1, "{:?}", out.report);
}

#[test]
fn a_blob_just_outside_the_root_wall_is_removed_and_calcium_in_the_lumen_is_kept() {
    let (dims, a) = grid();
    let heart = heart(true);
    // a nodule on leaflet 2, a plaque in the lumen on the wall's inner face, and a blob
    // 1 mm outside the wall's outer face (within the 3 mm of the distance rule)
    let outside = cyl(R_OUT + 2.5, 45.0, 6.0);
    let y0 = ball(dims, a, &[(cyl(5.0, 180.0, 1.9), 1.5), (cyl(R_IN - 1.5, 300.0, 7.0), 1.5), (outside, 1.5)]);
    assert_eq!(label_components(&y0).count(), 3);
    let near = |out: &PostprocessOutput| {
        (0..out.y_ca2.len()).filter(|&n| out.y_ca2.data[n] != 0).any(|n| {
            let p = out.y_ca2.voxel_to_world(out.y_ca2.ijk(n).map(|x| x as f64));
            (0..3).map(|k| (p[k] - outside[k]).powi(2)).sum::<f64>() < 9.0
        })
    };
    let out = run(&y0, &heart, &PostprocessParams::default());
    assert_eq!(out.report.outside_root_removed.components, 1, "{:?}", out.report);
    assert_eq!(out.report.output_components, 2, "{:?}", out.report);
    assert!(!near(&out), "the blob outside the root survived");
    // the rule is what removed it: without it the blob stays (and is attached to the wall)
    let kept = run(&y0, &heart, &PostprocessParams { remove_outside_root: false, ..Default::default() });
    assert_eq!(kept.report.outside_root_removed.components, 0);
    assert!(near(&kept), "the blob outside the root is gone even without the rule");
}

#[test]
fn islands_below_the_volume_threshold_are_removed() {
    let (dims, a) = grid();
    let heart = heart(false);
    // single voxels near a leaflet; with the closing off (max_iterations 0) they stay
    // single coarse voxels (1.95 mm³) and fall under the default 2 mm³
    let y0 = ball(dims, a, &[(snap(cyl(5.0, 60.0, 1.875)), 0.2), (snap(cyl(5.0, 180.0, 3.0)), 1.5)]);
    let params = PostprocessParams { max_iterations: 0, ..Default::default() };
    let out = run(&y0, &heart, &params);
    assert_eq!(out.report.small_islands_removed.components, 1);
    assert_eq!(label_components(&out.y_ca2).count(), 1);
    let params = PostprocessParams { max_iterations: 0, min_island_mm3: 0.5, ..Default::default() };
    let out = run(&y0, &heart, &params);
    assert_eq!(label_components(&out.y_ca2).count(), 2);
}

#[test]
fn output_is_the_same_whatever_the_thread_count() {
    let (dims, a) = grid();
    let heart = heart(true);
    let y0 = ball(dims, a, &[(cyl(4.0, 200.0, 2.5), 1.6), (cyl(9.0, 30.0, 3.0), 1.4), (cyl(6.0, 330.0, -2.0), 1.2)]);
    let p = PostprocessParams::default();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| run(&y0, &heart, &p));
    let many = rayon::ThreadPoolBuilder::new().num_threads(4).build().unwrap().install(|| run(&y0, &heart, &p));
    assert_eq!(one.y_ca2, many.y_ca2);
    assert_eq!(one.report.groups, many.report.groups);
}

#[test]
fn a_heart_outside_the_image_is_a_clear_error() {
    let (dims, a) = grid();
    let mut heart = heart(false);
    for p in &mut heart.nodes {
        p[0] += 500.0;
    }
    let y0 = ball(dims, a, &[([0.0, 0.0, 5.0], 2.0)]);
    let e = postprocess(&y0, &heart, &PartMap::default(), &PostprocessParams::default()).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("does not overlap"), "{msg}");
}

#[test]
fn a_plaque_near_the_wall_far_from_the_cusps_forms_the_wall_group_and_attaches_to_the_wall() {
    let (dims, a) = grid();
    let heart = heart(false);
    // 8 mm above the leaflets, its voxels 2 voxels inside the wall's inner surface
    let c = snap(cyl(6.6, 0.0, 8.0));
    let y0 = ball(dims, a, &[(c, 1.3)]);
    let out = run(&y0, &heart, &PostprocessParams::default());
    assert_eq!(out.report.groups.each_ref().map(|g| g.components), [1, 0, 0, 0]);
    let wall = voxelize_cells(
        &heart,
        |cell| heart.element_set("AORTA").unwrap().members.contains(&(cell as u32)),
        out.y_ca2.dims,
        *out.y_ca2.affine(),
    );
    assert!(touches(&out.y_ca2, &wall), "the plaque must touch the wall");
    assert_eq!(label_components(&out.y_ca2).count(), 1);
}

/// The fine voxels of `y` (on the output grid) that are not in `y0` upsampled.
fn added_to_input(y0: &Volume<u8>, out: &PostprocessOutput) -> Vec<usize> {
    let up = y0.resample_nearest(out.y_ca2.dims, *out.y_ca2.affine());
    (0..out.y_ca2.len()).filter(|&n| out.y_ca2.data[n] != 0 && up.data[n] == 0).collect()
}

// issue 26: a component that already touches the tissue is not grown away from it
#[test]
fn a_nodule_resting_on_a_leaflet_gains_only_a_layer_on_the_tissue() {
    let (dims, a) = grid();
    let heart = heart(false);
    // voxel rows from z = 1.875 (the first voxel above the leaflet's coarse layer)
    let c = snap(cyl(5.0, 60.0, 3.0));
    let y0 = ball(dims, a, &[(c, 1.9)]);
    let out = run(&y0, &heart, &PostprocessParams::default());
    assert_eq!(out.report.closing_added_voxels, 0, "{:?}", out.report);
    let tissue = fine_tissue(&heart, &out);
    let added = added_to_input(&y0, &out);
    assert!(!added.is_empty(), "the contact fill carries the nodule down to the leaflet's surface");
    for &n in &added {
        assert!(on_tissue(&out.y_ca2, &tissue, n), "added voxel {:?} is not on the tissue", out.y_ca2.ijk(n));
    }
    let (input, output) = (27 * count(&y0), count(&out.y_ca2));
    assert!((output as f64) < 1.3 * input as f64, "{input} fine voxels in, {output} out");
    assert!(touches(&out.y_ca2, &tissue));
}

// issue 26: the closing fills the gap between a nodule and the tissue and nothing else
#[test]
fn the_bridge_to_the_leaflet_stays_between_the_nodule_and_the_leaflet() {
    let (dims, a) = grid();
    let heart = heart(false);
    // the nodule of the attachment test, nearer the valve's centre (out of the kernel's
    // reach of the wall): voxels from z = 4.375, two empty voxel layers above the
    // leaflet's coarse layer (z = 0.625)
    let c = snap(cyl(3.0, 60.0, 5.625));
    let y0 = ball(dims, a, &[(c, 1.3)]);
    let out = run(&y0, &heart, &PostprocessParams::default());
    assert!(out.report.closing_added_voxels > 0, "{:?}", out.report);
    let y = &out.y_ca2;
    let bottom = (0..y0.len())
        .filter(|&n| y0.data[n] != 0)
        .map(|n| y0.voxel_to_world(y0.ijk(n).map(|x| x as f64))[2])
        .fold(f64::INFINITY, f64::min);
    // lateral reach of the input: its voxel centres' distance from the nodule's axis
    let radial = |p: [f64; 3]| ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt();
    let reach = (0..y0.len())
        .filter(|&n| y0.data[n] != 0)
        .map(|n| radial(y0.voxel_to_world(y0.ijk(n).map(|x| x as f64))))
        .fold(0.0, f64::max);
    for n in added_to_input(&y0, &out) {
        let p = y.voxel_to_world(y.ijk(n).map(|x| x as f64));
        // below the nodule's lowest voxel row (whose voxels reach ½ voxel further down)
        assert!(p[2] < bottom - 0.625 + 1e-6, "added voxel at {p:?} is not below the nodule (bottom row {bottom})");
        // within one image voxel of the nodule's silhouette
        assert!(radial(p) <= reach + 1.25 + 0.625, "added voxel at {p:?} strays sideways (input reach {reach})");
    }
    assert!(touches(y, &fine_tissue(&heart, &out)));
}

/// Phantom truths of a few presets for the issue-26 properties.
fn phantom_truths() -> Vec<calcmesh_phantom::PhantomModel> {
    use calcmesh_phantom::{generate_model, PhantomParams, Preset};
    [(9601, Preset::Moderate), (9602, Preset::Severe), (9603, Preset::Default)]
        .into_iter()
        .map(|(seed, preset)| generate_model(&PhantomParams { seed, preset, ..Default::default() }).unwrap())
        .collect()
}

// issue 26: fed the truth at image resolution, post-processing made 2,792 fine voxels
// against a 3× truth of 961 (seed 9601) and cost 0.26 of Dice against plain upsampling
#[test]
fn postprocess_of_the_truth_stays_within_1_3x_its_volume_and_its_dice() {
    for m in phantom_truths() {
        let out = run(&m.truth, &m.heart, &PostprocessParams::default());
        let y = &out.y_ca2;
        let fine_truth = count(&m.truth_fine);
        assert!(fine_truth > 0);
        let ratio = count(y) as f64 / fine_truth as f64;
        let seed = m.info.params.seed;
        assert!(ratio <= 1.3, "seed {seed}: {} fine voxels against a 3× truth of {fine_truth}", count(y));
        let dice = |v: &Volume<u8>| calcmesh_pipeline::seg_metrics::dice(v, &m.truth_fine).unwrap();
        let plain = dice(&m.truth.resample_nearest(y.dims, *y.affine()));
        let post = dice(y);
        assert!(post >= plain - 0.06, "seed {seed}: Dice {post:.3} against plain 3× upsampling {plain:.3}");
    }
}

// issue 26: node-to-node contact is the product; the truth's lesions sit on the tissue,
// so every component post-processing returns must touch it
#[test]
fn postprocessed_calcium_touches_the_tissue() {
    for m in phantom_truths() {
        let out = run(&m.truth, &m.heart, &PostprocessParams::default());
        let y = &out.y_ca2;
        let tissue = voxelize_cells(&m.heart, |_| true, y.dims, *y.affine());
        let comps = label_components(y);
        assert!(comps.count() > 0);
        let mut touching = vec![false; comps.count()];
        for n in 0..y.len() {
            let l = comps.labels[n];
            if l != 0 && on_tissue(y, &tissue, n) {
                touching[l as usize - 1] = true;
            }
        }
        let seed = m.info.params.seed;
        assert!(touching.iter().all(|&t| t), "seed {seed}: components touching the tissue {touching:?}");
    }
}
