//! The threshold segmenter's half-maximum delineation against each voxel's *own*
//! expected background (`ThresholdParams::local_background`): a nodule that straddles a
//! leaflet has a larger excess where it displaced tissue (density − tissue) than where it
//! displaced blood (density − LA). Half of the peak excess (the peak sits in the tissue)
//! lies above the excess of the blood part, so that part, which is all calcium, was lost;
//! half-way between the density and the voxel's own background keeps it.

mod seg_common;

use calcmesh_mesh::Volume;
use calcmesh_pipeline::parts::PartMap;
use calcmesh_pipeline::seg_metrics::dice;
use calcmesh_pipeline::segment::{threshold, ThresholdParams};
use seg_common::*;

#[test]
fn a_nodule_straddling_a_leaflet_keeps_its_blood_side() {
    let (dims, a) = grid();
    let heart = heart(true);
    // 800 HU calcium centred on leaflet 1's aortic surface (z = 0.8), 2.5 mm radius, in
    // 550 HU blood: the leaflet layer's excess is ≈ 800 − 80 (half of it, 360, exceeds the
    // blood part's 250), the blood part's own half-maximum is ½ (800 − 550) = 125 (the blood
    // voxels farther than peak_reach_mm from the leaflet layer keep their own peak either way)
    let nodule = (cyl(5.0, 60.0, 0.8), 2.5);
    let img = cta(dims, a, 550.0, &[nodule], 800.0, 10.0);
    let truth = ball(dims, a, &[nodule]);
    let blood_side = Volume::from_fn(dims, a, |i, j, k| {
        let p = a.apply([i as f64, j as f64, k as f64]);
        (truth.get(i, j, k) != 0 && !(Z_LEAFLET.0..=Z_LEAFLET.1).contains(&p[2])) as u8
    });
    assert!(count(&blood_side) >= 10, "the test nodule has {} voxels in the blood", count(&blood_side));
    let recall = |y: &Volume<u8>| {
        let hit = y.data.iter().zip(&blood_side.data).filter(|(&p, &q)| p != 0 && q != 0).count();
        hit as f64 / count(&blood_side) as f64
    };
    let local = threshold(&img, &heart, &PartMap::default(), &ThresholdParams::default()).unwrap();
    let at_peak = ThresholdParams { local_background: false, ..Default::default() };
    let peak = threshold(&img, &heart, &PartMap::default(), &at_peak).unwrap();
    let (rl, rp) = (recall(&local.y0), recall(&peak.y0));
    println!("blood-side recall: own background {rl:.2}, background at the peak {rp:.2}; {:?}", local.report);
    assert!(rl > 0.85, "own-background delineation keeps {:.0} % of the blood side ({:?})", 100.0 * rl, local.report);
    assert!(
        rp < 0.6,
        "peak-background delineation was expected to lose much of the blood side, kept {:.0} %",
        100.0 * rp
    );
    let d = dice(&local.y0, &truth).unwrap();
    assert!(d > 0.85, "Dice {d:.3} ({:?})", local.report);
    // and nothing grows into the leaflet beside the nodule
    let tissue_fp = local
        .y0
        .data
        .iter()
        .zip(&truth.data)
        .enumerate()
        .filter(|(n, (&p, &t))| {
            let v = img.ijk(*n);
            let z = a.apply([v[0] as f64, v[1] as f64, v[2] as f64])[2];
            p != 0 && t == 0 && (Z_LEAFLET.0..=Z_LEAFLET.1).contains(&z)
        })
        .count();
    assert!(tissue_fp <= 2, "{tissue_fp} false-positive voxels in the leaflet");
}
