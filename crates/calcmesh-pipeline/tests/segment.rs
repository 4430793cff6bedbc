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
fn no_calcium_with_bright_objects_away_from_the_root_gives_an_empty_mask() {
    let (dims, a) = grid();
    let heart = heart(true);
    // a "rib" 9 mm outside the wall and a "stent strut" high in the ascending aorta
    // beyond the mesh, both as bright as dense calcium; a contrast-filled "coronary"
    // 6 mm outside the wall
    let bright = vec![(cyl(R_OUT + 9.0 + 2.0, 30.0, 0.0), 2.0), ([0.0, 0.0, Z_WALL.1 + 6.0], 2.0)];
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
