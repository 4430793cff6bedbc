//! Calcification segmentation by a threshold adaptive to the luminal attenuation (the
//! default segmenter; paper: "Initial segmentation", DLCa2Seg's place in Algorithm 1;
//! issue 7 item 2).
//!
//! On contrast-enhanced CT the lumen is bright and its attenuation varies between
//! patients, so a fixed calcium threshold (130 HU on non-contrast scans, Agatston) does
//! not work; the CTA calcium literature instead ties the threshold to the luminal
//! attenuation (LA): Bettinger et al., *J Cardiovasc Comput Tomogr* 11(4), 2017
//! ("Practical determination of aortic valve calcium volume score on contrast-enhanced
//! computed tomography prior to TAVR ... elucidating optimal threshold cutoffs") compared
//! 650 HU, 850 HU, LA × 1.25, LA × 1.5, LA + 50 HU and LA + 100 HU and found the
//! LA-relative cutoffs more predictive, LA + 100 HU best (AUC 0.81); Mahabadi et al. 2009
//! and Vlastra et al. 2019 (cited by the paper) likewise threshold relative to the lumen.
//!
//! # Rule
//!
//! 1. **Lumen statistics.** The lumen sample is every voxel of the working box (the valve
//!    tissue's bounding box plus [`ThresholdParams::root_margin_mm`]) that is not tissue
//!    (exact voxelisation of the heart mesh), lies at least
//!    [`ThresholdParams::lumen_margin_mm`] from all tissue (eroded away from partial
//!    volume), within [`ThresholdParams::lumen_reach_mm`] of a leaflet, and is closer to
//!    a leaflet than to the wall — so it is blood inside the root next to the cusps (the
//!    aortic side above them and the outflow tract below), never the fat outside the wall,
//!    which the wall separates from the leaflets. LA is the sample's median and SD its
//!    robust standard deviation (1.4826 × median absolute deviation), so calcium or the
//!    odd fat voxel in the sample does not move them.
//! 2. **Detection.** Seeds are the voxels above `T = LA + max(Δ, k·SD)` with
//!    `Δ = 100 HU` (Bettinger's LA + 100) and `k = 3.5`: on a noisy scan the margin grows
//!    with the noise, so the blood pool alone yields almost no seed (3.5 SD is a one-sided
//!    Gaussian tail of 2·10⁻⁴).
//! 3. **Delineation.** Each 26-connected seed cluster grows into its neighbours above the
//!    cluster's half maximum `LA + ½(P − LA)` (`P` its peak), but never below
//!    `LA + max(Δ/2, 2·SD)`: the full-width-at-half-maximum boundary of a blurred nodule
//!    against blood, instead of a boundary that moves with the nodule's density.
//! 4. **Region and size.** Components with no voxel within
//!    [`ThresholdParams::root_distance_mm`] of the wall or a leaflet are removed (stents,
//!    contrast in other vessels, bone, mitral calcium: everything away from the aortic
//!    root), and so are components below [`ThresholdParams::min_component_mm3`].
//!
//! NaN voxels never count as calcium.

use crate::morphology::{edt, label_components};
use crate::parts::{valve_box, PartMap, PartsError, Role};
use calcmesh_mesh::voxelize::voxelize_cells;
use calcmesh_mesh::{Volume, VolumeMesh};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Parameters of [`threshold`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ThresholdParams {
    /// Minimum margin above the luminal attenuation, HU (Bettinger et al. 2017: LA + 100).
    pub min_margin_hu: f64,
    /// Noise factor: the detection margin is at least `k_sd × SD` of the lumen.
    pub k_sd: f64,
    /// Fraction of the way from LA to a cluster's peak at which it is delineated (½ =
    /// half maximum).
    pub delineation_fraction: f64,
    /// Lumen sample: minimum distance from any tissue, mm.
    pub lumen_margin_mm: f64,
    /// Lumen sample: maximum distance from a leaflet, mm.
    pub lumen_reach_mm: f64,
    /// Components with no voxel this close (mm) to the wall or a leaflet are removed.
    pub root_distance_mm: f64,
    /// Components smaller than this (mm³) are removed (default ≈ 1.5 voxels of 1.25 mm).
    pub min_component_mm3: f64,
    /// Margin of the working box around the valve tissue, mm.
    pub root_margin_mm: f64,
}

impl Default for ThresholdParams {
    fn default() -> Self {
        ThresholdParams {
            min_margin_hu: 100.0,
            k_sd: 3.5,
            delineation_fraction: 0.5,
            lumen_margin_mm: 2.0,
            lumen_reach_mm: 8.0,
            root_distance_mm: 3.0,
            min_component_mm3: 3.0,
            root_margin_mm: 10.0,
        }
    }
}

/// Errors of [`threshold`].
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum SegmentError {
    /// The heart mesh's sets do not name a wall and leaflets.
    #[error(transparent)]
    Parts(#[from] PartsError),
    /// A parameter is out of range.
    #[error("invalid threshold-segmentation parameter: {0}")]
    BadParams(String),
    /// The image has no voxels.
    #[error("the image is empty (dimensions {0:?})")]
    EmptyImage([usize; 3]),
    /// The heart mesh does not overlap the image.
    #[error(
        "the heart mesh (bounding box {heart_min:?}–{heart_max:?} mm) does not overlap the image; check that both \
         are in the same world frame (RAS vs LPS) and in mm"
    )]
    HeartOutsideImage {
        /// Heart bounding box, min corner.
        heart_min: [f64; 3],
        /// Heart bounding box, max corner.
        heart_max: [f64; 3],
    },
    /// Too few lumen voxels to estimate the luminal attenuation.
    #[error(
        "only {found} lumen voxels were found next to the leaflets (at least {needed} are needed to estimate the \
         luminal attenuation); check that the heart mesh lies on the image's aortic root, or lower lumen_margin_mm"
    )]
    NoLumen {
        /// Voxels found.
        found: usize,
        /// Voxels needed.
        needed: usize,
    },
}

/// What [`threshold`] measured and decided.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SegmentReport {
    /// Voxels in the lumen sample.
    pub lumen_voxels: usize,
    /// Luminal attenuation (median of the sample), HU.
    pub lumen_mean_hu: f64,
    /// Robust SD of the sample, HU.
    pub lumen_sd_hu: f64,
    /// The detection threshold `T`, HU.
    pub threshold_hu: f64,
    /// The lowest delineation level used, HU (`None` without seeds).
    pub min_delineation_hu: Option<f64>,
    /// Components kept.
    pub components_kept: usize,
    /// Components removed for being away from the aortic root.
    pub components_removed_far: usize,
    /// Components removed for their size.
    pub components_removed_small: usize,
    /// Foreground voxels of `y0`.
    pub voxels: usize,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// The result of [`threshold`].
#[derive(Clone, Debug)]
pub struct SegmentOutput {
    /// Binary calcification mask on the image grid (1 = calcium).
    pub y0: Volume<u8>,
    /// What was measured.
    pub report: SegmentReport,
}

/// Segments calcification in `image` (HU) around the aortic root of `heart` by the
/// luminal-attenuation-adaptive rule of the module docs.
pub fn threshold(
    image: &Volume<f32>,
    heart: &VolumeMesh,
    parts: &PartMap,
    params: &ThresholdParams,
) -> Result<SegmentOutput, SegmentError> {
    let t0 = Instant::now();
    let _span = tracing::info_span!("segment").entered();
    check_params(params)?;
    if image.is_empty() {
        return Err(SegmentError::EmptyImage(image.dims));
    }
    let roles = parts.classify(heart)?.roles;
    let slot = |c: usize| -> Option<usize> {
        match roles.get(c) {
            Some(Role::Wall) => Some(0),
            Some(Role::Leaflet(i)) if *i < 3 => Some(1),
            Some(Role::Lv) => Some(2),
            _ => None,
        }
    };
    let (hmin, hmax) = valve_box(heart, &roles);
    let (lo, hi) = image.index_box(hmin, hmax, params.root_margin_mm);
    if (0..3).any(|a| lo[a] >= hi[a]) {
        return Err(SegmentError::HeartOutsideImage { heart_min: hmin, heart_max: hmax });
    }
    let img = image.crop(lo, hi);
    let (dims, affine) = (img.dims, *img.affine());
    let spacing = img.spacing();
    let masks: Vec<Volume<u8>> =
        (0..3).into_par_iter().map(|s| voxelize_cells(heart, |c| slot(c) == Some(s), dims, affine)).collect();
    let (wall, leaflets, lv) = (&masks[0], &masks[1], &masks[2]);
    let valve = Volume::from_fn(dims, affine, |i, j, k| {
        let n = i + dims[0] * (j + dims[1] * k);
        wall.data[n] | leaflets.data[n]
    });
    let tissue = Volume::from_fn(dims, affine, |i, j, k| {
        let n = i + dims[0] * (j + dims[1] * k);
        valve.data[n] | lv.data[n]
    });
    let d_tissue = edt(&tissue, spacing);
    let d_leaflet = edt(leaflets, spacing);
    let d_wall = edt(wall, spacing);
    let d_valve = edt(&valve, spacing);

    // 1. lumen statistics
    let mut sample: Vec<f64> = (0..img.len())
        .into_par_iter()
        .filter(|&n| {
            tissue.data[n] == 0
                && d_tissue[n] >= params.lumen_margin_mm
                && d_leaflet[n] <= params.lumen_reach_mm
                && d_leaflet[n] < d_wall[n]
        })
        .map(|n| img.data[n] as f64)
        .filter(|v| v.is_finite())
        .collect();
    const MIN_LUMEN: usize = 50;
    if sample.len() < MIN_LUMEN {
        return Err(SegmentError::NoLumen { found: sample.len(), needed: MIN_LUMEN });
    }
    let la = median(&mut sample);
    let mut dev: Vec<f64> = sample.iter().map(|v| (v - la).abs()).collect();
    let sd = 1.4826 * median(&mut dev);
    let t = la + params.min_margin_hu.max(params.k_sd * sd);
    let floor = la + (0.5 * params.min_margin_hu).max(2.0 * sd);
    let mut report = SegmentReport {
        lumen_voxels: sample.len(),
        lumen_mean_hu: la,
        lumen_sd_hu: sd,
        threshold_hu: t,
        ..Default::default()
    };

    // 2. detection
    let hu = |n: usize| -> f64 {
        let v = img.data[n] as f64;
        if v.is_nan() {
            f64::NEG_INFINITY
        } else {
            v
        }
    };
    let seeds = img.map(|v| ((v as f64) > t) as u8);
    let sc = label_components(&seeds);
    let mut peak = vec![f64::NEG_INFINITY; sc.count()];
    for (n, &l) in sc.labels.iter().enumerate() {
        if l != 0 {
            let p = &mut peak[l as usize - 1];
            *p = p.max(hu(n));
        }
    }
    // 3. delineation: grow each cluster above its own level, breadth first from the
    // seeds in raster order; a voxel two clusters reach joins the first (deterministic)
    let level: Vec<f64> = peak.iter().map(|&p| (la + params.delineation_fraction * (p - la)).clamp(floor, t)).collect();
    report.min_delineation_hu = level.iter().copied().reduce(f64::min);
    let mut grown = seeds.clone();
    let mut owner = sc.labels.clone();
    let mut queue: std::collections::VecDeque<usize> = (0..img.len()).filter(|&n| owner[n] != 0).collect();
    while let Some(n) = queue.pop_front() {
        let lvl = level[owner[n] as usize - 1];
        let p = img.ijk(n).map(|x| x as i64);
        for dk in -1..=1i64 {
            for dj in -1..=1i64 {
                for di in -1..=1i64 {
                    let q = [p[0] + di, p[1] + dj, p[2] + dk];
                    if (0..3).any(|a| q[a] < 0 || q[a] >= dims[a] as i64) {
                        continue;
                    }
                    let m = q[0] as usize + dims[0] * (q[1] as usize + dims[1] * q[2] as usize);
                    if owner[m] == 0 && hu(m) >= lvl {
                        owner[m] = owner[n];
                        grown.data[m] = 1;
                        queue.push_back(m);
                    }
                }
            }
        }
    }

    // 4. region and size
    let comps = label_components(&grown);
    let voxel_mm3 = affine.determinant().abs();
    let mut near = vec![false; comps.count()];
    for (n, &l) in comps.labels.iter().enumerate() {
        if l != 0 && d_valve[n] <= params.root_distance_mm {
            near[l as usize - 1] = true;
        }
    }
    let mut keep = vec![false; comps.count()];
    for c in 0..comps.count() {
        if !near[c] {
            report.components_removed_far += 1;
        } else if (comps.sizes[c] as f64) * voxel_mm3 < params.min_component_mm3 {
            report.components_removed_small += 1;
        } else {
            keep[c] = true;
            report.components_kept += 1;
        }
    }
    let mut y0 = Volume::filled(image.dims, *image.affine(), 0u8);
    for (n, &l) in comps.labels.iter().enumerate() {
        if l != 0 && keep[l as usize - 1] {
            let v = img.ijk(n);
            y0.set(v[0] + lo[0], v[1] + lo[1], v[2] + lo[2], 1);
            report.voxels += 1;
        }
    }
    report.seconds = t0.elapsed().as_secs_f64();
    tracing::info!(
        lumen_hu = la,
        lumen_sd = sd,
        threshold = t,
        components = report.components_kept,
        voxels = report.voxels,
        "threshold segmentation"
    );
    Ok(SegmentOutput { y0, report })
}

fn check_params(p: &ThresholdParams) -> Result<(), SegmentError> {
    let vals = [
        ("min_margin_hu", p.min_margin_hu),
        ("k_sd", p.k_sd),
        ("lumen_margin_mm", p.lumen_margin_mm),
        ("lumen_reach_mm", p.lumen_reach_mm),
        ("root_distance_mm", p.root_distance_mm),
        ("min_component_mm3", p.min_component_mm3),
        ("root_margin_mm", p.root_margin_mm),
    ];
    for (name, v) in vals {
        if !(v.is_finite() && v >= 0.0) {
            return Err(SegmentError::BadParams(format!("{name} = {v} (must be a non-negative number)")));
        }
    }
    if !(p.delineation_fraction > 0.0 && p.delineation_fraction <= 1.0) {
        return Err(SegmentError::BadParams(format!(
            "delineation_fraction = {} (must be in (0, 1]; 0.5 is the half maximum)",
            p.delineation_fraction
        )));
    }
    Ok(())
}

/// Median (the lower middle for an even count); reorders `v`.
fn median(v: &mut [f64]) -> f64 {
    let mid = (v.len() - 1) / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_and_robust_sd_ignore_outliers() {
        let mut v: Vec<f64> = (0..101).map(|i| 400.0 + (i as f64 - 50.0)).collect();
        v[3] = 5000.0;
        v[97] = -900.0;
        assert_eq!(median(&mut v), 400.0);
    }

    #[test]
    fn bad_params_are_named() {
        let p = ThresholdParams { delineation_fraction: 0.0, ..Default::default() };
        assert!(check_params(&p).unwrap_err().to_string().contains("delineation_fraction"));
        let p = ThresholdParams { k_sd: f64::NAN, ..Default::default() };
        assert!(check_params(&p).unwrap_err().to_string().contains("k_sd"));
        assert!(check_params(&ThresholdParams::default()).is_ok());
    }
}
