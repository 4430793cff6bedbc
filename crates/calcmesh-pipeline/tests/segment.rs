//! The luminal-attenuation-adaptive threshold segmenter (issue 7 item 2) on the
//! hand-made aortic root of tests/seg_common with a synthetic CTA.

mod seg_common;

use calcmesh_mesh::Volume;
use calcmesh_pipeline::parts::PartMap;
use calcmesh_pipeline::seg_metrics::dice;
use calcmesh_pipeline::segment::{threshold, SegmentError, ThresholdParams};
use seg_common::*;

/// Nodules on the leaflets' aortic side, one bridging leaflet 2 and the wall.
fn nodules() -> Vec<([f64; 3], f64)> {
    vec![
        (cyl(5.0, 60.0, 2.6), 1.8),
        (cyl(4.0, 190.0, 2.2), 1.4),
        (cyl(8.6, 150.0, 2.4), 1.6),
        (cyl(6.0, 300.0, -1.6), 1.2),
    ]
}

fn truth(dims: [usize; 3], a: calcmesh_mesh::Affine, balls: &[([f64; 3], f64)]) -> Volume<u8> {
    // calcification as drawn into the CTA (the CTA writes calcium over tissue too)
    ball(dims, a, balls)
}

#[test]
fn nodules_are_found_with_high_dice() {
    let (dims, a) = grid();
    let heart = heart(true);
    let n = nodules();
    for (blood, noise) in [(300.0, 10.0), (450.0, 25.0), (500.0, 40.0)] {
        let img = cta(dims, a, blood, &n, 900.0, noise);
        let out = threshold(&img, &heart, &PartMap::default(), &ThresholdParams::default()).unwrap();
        let r = &out.report;
        assert!((r.lumen_mean_hu - blood as f64).abs() < 0.2 * noise as f64 + 2.0, "{r:?}");
        assert!(r.threshold_hu >= r.lumen_mean_hu + 100.0);
        let d = dice(&out.y0, &truth(dims, a, &n)).unwrap();
        assert!(d > 0.9, "blood {blood}, noise {noise}: Dice {d:.3} ({r:?})");
        assert_eq!(r.components_kept, 4, "{r:?}");
    }
}

#[test]
fn a_dim_nodule_touching_a_dense_one_is_cut_at_half_its_own_peak() {
    // a 1500 HU nodule and a touching 560 HU one on leaflet 1 in 300 HU blood: the dim
    // one's excess (260 HU) is below half the dense one's (600 HU), and the watershed
    // merges them (the dim one's maximum lies on the dense one's slope); delineated
    // against the nearest peak it is found, against the lesion's single peak it vanishes
    let (dims, a) = grid();
    let heart = heart(true);
    let dense = (cyl(5.0, 25.0, 2.6), 1.8);
    let dim = (cyl(5.0, 80.0, 3.6), 3.0);
    let mut img = cta(dims, a, 300.0, &[dense], 1500.0, 10.0);
    let dense_mask = ball(dims, a, &[dense]);
    let dim_mask = ball(dims, a, &[dim]);
    for n in 0..img.len() {
        if dim_mask.data[n] != 0 && dense_mask.data[n] == 0 {
            img.data[n] += 560.0 - 300.0;
        }
    }
    let dim_only = Volume::from_fn(dims, a, |i, j, k| {
        let n = img.index(i, j, k);
        (dim_mask.data[n] != 0 && dense_mask.data[n] == 0) as u8
    });
    let recall = |y: &Volume<u8>, t: &Volume<u8>| {
        let hit = y.data.iter().zip(&t.data).filter(|(&p, &q)| p != 0 && q != 0).count();
        hit as f64 / count(t) as f64
    };
    let local = threshold(&img, &heart, &PartMap::default(), &ThresholdParams::default()).unwrap();
    let single = ThresholdParams { peak_reach_mm: 0.0, ..Default::default() };
    let global = threshold(&img, &heart, &PartMap::default(), &single).unwrap();
    let (rl, rg) = (recall(&local.y0, &dim_only), recall(&global.y0, &dim_only));
    println!("dim nodule recall: nearest peak {rl:.2}, single peak {rg:.2}; {:?}", local.report);
    // (the part within the reach of the dense one is cut at half the dense peak)
    assert!(rl > 0.6, "nearest-peak delineation finds {:.0} % of the dim nodule ({:?})", 100.0 * rl, local.report);
    assert!(rg < 0.3, "single-peak delineation was expected to lose the dim nodule, found {:.0} %", 100.0 * rg);
    // the dense one is delineated the same way by both, and nothing spills into the blood
    assert!(recall(&local.y0, &dense_mask) > 0.9 && recall(&global.y0, &dense_mask) > 0.9);
    let both = ball(dims, a, &[dense, dim]);
    let d = dice(&local.y0, &both).unwrap();
    assert!(d > 0.8, "Dice {d:.3} against both nodules ({:?})", local.report);
}

#[test]
fn no_calcium_with_bright_objects_away_from_the_root_gives_an_empty_mask() {
    let (dims, a) = grid();
    let heart = heart(true);
    // a "rib" 9 mm outside the wall, a "stent strut" beyond the mesh's top and one in
    // the middle of the lumen 10 mm from wall and leaflets, all as bright as dense
    // calcium; a contrast-filled "coronary" 6 mm outside the wall
    let bright =
        vec![(cyl(R_OUT + 9.0 + 2.0, 30.0, 0.0), 2.0), ([0.0, 0.0, Z_WALL.1 + 6.0], 2.0), ([0.0, 0.0, 11.0], 1.5)];
    for noise in [10.0, 40.0] {
        let mut img = cta(dims, a, 420.0, &bright, 1500.0, noise);
        let vessel =
            ball(dims, a, &[(cyl(R_OUT + 6.0 + 1.2, 200.0, 3.0), 1.2), (cyl(R_OUT + 6.0 + 1.2, 200.0, 4.5), 1.2)]);
        for (v, &m) in img.data.iter_mut().zip(&vessel.data) {
            if m != 0 {
                *v = 700.0;
            }
        }
        let out = threshold(&img, &heart, &PartMap::default(), &ThresholdParams::default()).unwrap();
        let fp = out.y0.data.iter().filter(|&&v| v != 0).count();
        assert!(fp <= 5, "noise {noise}: {fp} false-positive voxels ({:?})", out.report);
        assert_eq!(out.report.components_kept, 0, "{:?}", out.report);
        // the strut in the lumen is found bright, and removed for being away from the root
        assert!(out.report.components_removed_far >= 1, "{:?}", out.report);
    }
}

#[test]
fn the_threshold_follows_the_luminal_attenuation() {
    let (dims, a) = grid();
    let heart = heart(false);
    let lo =
        threshold(&cta(dims, a, 250.0, &[], 900.0, 15.0), &heart, &PartMap::default(), &ThresholdParams::default())
            .unwrap();
    let hi =
        threshold(&cta(dims, a, 550.0, &[], 900.0, 15.0), &heart, &PartMap::default(), &ThresholdParams::default())
            .unwrap();
    assert!((hi.report.threshold_hu - lo.report.threshold_hu - 300.0).abs() < 10.0, "{:?} {:?}", lo.report, hi.report);
    // a 700 HU nodule is calcium next to 250 HU blood but not next to 650 HU blood
    let n = vec![(cyl(5.0, 60.0, 2.6), 1.8)];
    let a1 = threshold(&cta(dims, a, 250.0, &n, 700.0, 10.0), &heart, &PartMap::default(), &ThresholdParams::default())
        .unwrap();
    let a2 = threshold(&cta(dims, a, 650.0, &n, 700.0, 10.0), &heart, &PartMap::default(), &ThresholdParams::default())
        .unwrap();
    assert_eq!(a1.report.components_kept, 1);
    assert_eq!(a2.report.components_kept, 0);
}

#[test]
fn a_heart_away_from_the_image_is_a_clear_error() {
    let (dims, a) = grid();
    let mut heart = heart(false);
    for p in &mut heart.nodes {
        p[2] += 400.0;
    }
    let img = cta(dims, a, 400.0, &[], 900.0, 10.0);
    let e = threshold(&img, &heart, &PartMap::default(), &ThresholdParams::default()).unwrap_err();
    assert!(matches!(e, SegmentError::HeartOutsideImage { .. }), "{e}");
}

// ---- on synthetic CTA phantoms (calcmesh-phantom: partial volume, blur, blooming,
// correlated noise; streaks and motion when asked), at a small size so the tests stay fast

use calcmesh_phantom::{generate, Phantom, PhantomParams, Preset};

fn phantom(seed: u64, preset: Preset, artefacts: bool) -> Phantom {
    let p = PhantomParams { seed, preset, size: 72, streaks: artefacts, motion: artefacts, ..Default::default() };
    generate(&p).expect("phantom")
}

/// Paints a bright ball (HU) into the image.
fn paint(img: &mut Volume<f32>, centre: [f64; 3], radius: f64, hu: f32) {
    let a = *img.affine();
    for n in 0..img.len() {
        let v = img.ijk(n);
        let p = a.apply([v[0] as f64, v[1] as f64, v[2] as f64]);
        if (0..3).map(|k| (p[k] - centre[k]).powi(2)).sum::<f64>() <= radius * radius {
            img.data[n] = hu;
        }
    }
}

#[test]
fn a_phantom_without_calcium_gives_an_empty_mask_with_and_without_artefacts() {
    for (seed, art) in [(3, false), (4, true), (5, false)] {
        let p = phantom(seed, Preset::None, art);
        let out = threshold(&p.image, &p.heart, &PartMap::default(), &ThresholdParams::default()).unwrap();
        assert_eq!(out.report.voxels, 0, "seed {seed} artefacts {art}: {:?}", out.report);
    }
}

#[test]
fn a_phantom_without_calcium_stays_empty_with_stent_bone_and_contrast_away_from_the_root() {
    let mut p = phantom(6, Preset::None, false);
    let (lo, hi) = p.heart.bounding_box().unwrap();
    let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let half = [0, 1, 2].map(|a| 0.5 * (hi[a] - lo[a]));
    // "bone" 15 mm beyond the heart's box, a "stent" ring of struts 12 mm beyond its top,
    // dense "contrast" in a vessel 10 mm beside it: all brighter than any lumen
    paint(&mut p.image, [c[0] + half[0] + 15.0, c[1], c[2]], 4.0, 1400.0);
    for t in 0..8 {
        let th = t as f64 * std::f64::consts::TAU / 8.0;
        paint(&mut p.image, [c[0] + 6.0 * th.cos(), c[1] + 6.0 * th.sin(), hi[2] + 12.0], 0.9, 2500.0);
    }
    for z in -10..=10 {
        paint(&mut p.image, [c[0], c[1] - half[1] - 10.0, c[2] + z as f64], 2.0, 900.0);
    }
    let out = threshold(&p.image, &p.heart, &PartMap::default(), &ThresholdParams::default()).unwrap();
    assert_eq!(out.report.voxels, 0, "{:?}", out.report);
}

#[test]
fn phantom_nodules_are_delineated_at_half_maximum() {
    // the half-maximum rule against the local background follows the truth's ≥ 50 %
    // partial-volume boundary: neither the LA + 100 HU isocontour (too wide around dense
    // calcium) nor eroded next to tissue
    let mut dices = Vec::new();
    let (mut pred_total, mut truth_total) = (0usize, 0usize);
    for (seed, preset) in [(11, Preset::Default), (12, Preset::Severe), (13, Preset::Moderate)] {
        let p = phantom(seed, preset, false);
        let out = threshold(&p.image, &p.heart, &PartMap::default(), &ThresholdParams::default()).unwrap();
        let truth = count(&p.truth);
        let pred = out.report.voxels;
        let d = dice(&out.y0, &p.truth).unwrap();
        assert!(truth > 0);
        pred_total += pred;
        truth_total += truth;
        dices.push(d);
    }
    // neither grossly over- nor under-segmented, and overlapping well
    let ratio = pred_total as f64 / truth_total as f64;
    assert!((0.7..1.4).contains(&ratio), "{pred_total} predicted vs {truth_total} truth voxels");
    let mean = dices.iter().sum::<f64>() / dices.len() as f64;
    println!("Dice {dices:.3?}, {pred_total} predicted vs {truth_total} truth voxels");
    assert!(mean > 0.65, "Dice {dices:?}");
}

#[test]
fn the_size_adaptive_cut_comes_closer_to_the_truth_on_severe_phantoms() {
    // half maximum under-segments the larger lesions of these phantoms (blur moves the
    // half maximum of a convex nodule inside it); the size-adaptive cut (opt-in) cuts them
    // lower and must come closer to the truth's volume and overlap it better. Phantoms
    // outside the calibration (2001–3030) and evaluation (1001–1030) cohorts.
    let half = ThresholdParams::default();
    assert!(!half.size_adaptive, "half maximum is the default");
    let adaptive = ThresholdParams { size_adaptive: true, ..Default::default() };
    let (mut tp, mut pred, mut truth) = ([0usize; 2], [0usize; 2], 0usize);
    for (seed, preset) in [(21, Preset::Severe), (22, Preset::Default), (23, Preset::Severe), (24, Preset::Default)] {
        let p = phantom(seed, preset, false);
        truth += count(&p.truth);
        for (i, params) in [&half, &adaptive].into_iter().enumerate() {
            let out = threshold(&p.image, &p.heart, &PartMap::default(), params).unwrap();
            pred[i] += count(&out.y0);
            tp[i] += out.y0.data.iter().zip(&p.truth.data).filter(|(&a, &b)| a != 0 && b != 0).count();
        }
    }
    let d = |i: usize| 2.0 * tp[i] as f64 / (pred[i] + truth) as f64;
    println!(
        "pooled Dice ½ {:.3} ({} voxels), adaptive {:.3} ({} voxels), truth {truth}",
        d(0),
        pred[0],
        d(1),
        pred[1]
    );
    assert!(truth > 100, "the test phantoms have {truth} truth voxels");
    assert!(pred[0] < truth, "half maximum was expected to under-segment: {} of {truth}", pred[0]);
    let err = |i: usize| (pred[i] as f64 - truth as f64).abs();
    assert!(err(1) < err(0), "{} / {} predicted voxels against {truth}", pred[0], pred[1]);
    assert!(d(1) > d(0), "size-adaptive Dice {:.3} against {:.3} at ½", d(1), d(0));
}

#[test]
fn the_size_adaptive_fraction_falls_from_small_to_large_lesions() {
    use calcmesh_pipeline::segment::size_adaptive_fraction;
    let p = ThresholdParams::default();
    assert_eq!(size_adaptive_fraction(&p, 0.0), p.small_fraction);
    assert_eq!(size_adaptive_fraction(&p, p.small_lesion_mm3), p.small_fraction);
    let mut last = p.small_fraction;
    for v in 1..400 {
        let f = size_adaptive_fraction(&p, p.small_lesion_mm3 + v as f64 * 0.5);
        assert!(f < last && f > p.large_fraction, "f({v}) = {f}");
        last = f;
    }
    assert!((size_adaptive_fraction(&p, 1e6) - p.large_fraction).abs() < 1e-12);
}

#[test]
fn bad_size_adaptive_parameters_are_refused_by_name() {
    let (dims, a) = grid();
    let img = cta(dims, a, 400.0, &nodules(), 900.0, 10.0);
    let heart = heart(true);
    for (p, name) in [
        (ThresholdParams { small_fraction: 0.0, ..Default::default() }, "small_fraction"),
        (ThresholdParams { large_fraction: 1.5, ..Default::default() }, "large_fraction"),
        (ThresholdParams { size_scale_mm3: 0.0, ..Default::default() }, "size_scale_mm3"),
        (ThresholdParams { small_lesion_mm3: f64::NAN, ..Default::default() }, "small_lesion_mm3"),
    ] {
        let e = threshold(&img, &heart, &PartMap::default(), &p).unwrap_err();
        assert!(matches!(e, SegmentError::BadParams(_)) && e.to_string().contains(name), "{name}: {e}");
    }
}
