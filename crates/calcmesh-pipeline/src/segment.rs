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
//! That rule decides *where there is calcium*; *where its boundary is* is decided by the
//! partial-volume rule of CT densitometry: a voxel is calcium when at least half of it is,
//! i.e. where the calcium excess over the local background reaches half of the lesion's
//! own maximum (the full-width-at-half-maximum boundary of a blurred object).
//!
//! # Rule
//!
//! Everything happens in the *working box*: the valve tissue's (wall + leaflets) bounding
//! box plus [`ThresholdParams::root_margin_mm`].
//!
//! 1. **Lumen statistics.** The lumen sample is every voxel that is not tissue (exact
//!    voxelisation of the heart mesh), lies at least [`ThresholdParams::lumen_margin_mm`]
//!    from all tissue, within [`ThresholdParams::lumen_reach_mm`] of a leaflet, and closer
//!    to a leaflet than to the wall: blood inside the root next to the cusps, never the fat
//!    outside the wall. LA is the sample's median and SD its robust standard deviation
//!    (1.4826 × median absolute deviation), so calcium in the sample does not move them.
//! 2. **Expected image without calcium.** After a light Gaussian smoothing (σ =
//!    [`ThresholdParams::smoothing_mm`]) the blood pool Ω is the region connected to the
//!    lumen sample through voxels brighter than halfway between LA and the tissue; it
//!    follows the aorta, the LV cavity and the coronary ostia and stops at the wall. The
//!    *local* luminal attenuation `LA(x)` is a normalised Gaussian average (σ =
//!    [`ThresholdParams::lumen_scale_mm`]) of the clean blood voxels, so the contrast
//!    gradient along the aorta and the LV–aorta difference are followed. With `f(x)` the
//!    fraction of voxel `x` inside heart tissue (the mesh voxelised on the 3× grid: the
//!    tissue's partial volume), the expected image is
//!    `B = G_σ * ((1 − f)·N(x) + f·T)`, where `N` is the non-tissue content (LA(x) on the
//!    lumen side of the tissue, the local average of the surroundings on the other), `T`
//!    the tissue attenuation and `σ` the image blur, both fitted by least squares to the
//!    voxels along the tissue (σ from a few candidates, or [`ThresholdParams::blur_mm`]).
//!    The calcium excess `E = I − B` is evaluated on the *domain*: Ω grown by one voxel,
//!    minus the voxels next to anything the model does not explain (non-tissue voxels
//!    outside Ω: fat, or tissue the mesh does not have); calcium of the aortic root lies
//!    on the lumen side of the tissue.
//! 3. **Lesions.** `E` smoothed like the image is `Ẽ`, with robust SD `SD_E` over the
//!    domain. A watershed of `Ẽ` (flooding from its maxima in descending order over the
//!    domain voxels with `E` above the floor of step 4) splits the candidates into
//!    basins; where two basins meet, the lower one joins the higher unless its peak stands
//!    more than `h = max(Δ/2, split_sd·SD_E)` above the meeting level (its *dynamics*), so
//!    noise maxima inside a nodule merge and touching nodules of different density stay
//!    apart. A basin is a lesion when its smoothed peak exceeds `k·SD_E`
//!    ([`ThresholdParams::k_sd`]: noise alone does not make one) and its brightest voxel
//!    exceeds the local background by `Δ` = [`ThresholdParams::min_margin_hu`] (100 HU)
//!    and the local luminal attenuation by `Δ` too: Bettinger's LA + 100 HU.
//! 4. **Delineation.** A lesion of density `H` (its brightest voxel, HU) is the set of
//!    voxels of its basin connected to a peak whose excess is at least half-way between
//!    the density and the voxel's *own* expected background: `E(x) ≥ ½·(H − B(x))`, i.e.
//!    `I(x) ≥ ½·(H + B(x))` ([`ThresholdParams::delineation_fraction`],
//!    [`ThresholdParams::local_background`]). This is the partial-volume rule itself: a
//!    voxel that is half calcium and half something else has the mean of the two, and the
//!    something else is what `B` models at that voxel — blood on the lumen side, tissue
//!    where the nodule is pressed into a leaflet or the wall, their mixture in between —
//!    and for an edge blurred by a symmetric PSF the half-calcium point sits at half the
//!    plateau. The background is taken per voxel, not at the peak: a nodule straddling a
//!    leaflet has excess `H − T` over the tissue but only `H − LA` over the blood, and half
//!    of the former (`½·P`, the rule before) lies above the whole blood part when
//!    `H < 2·LA − T` (about 700 HU), while a peak in the blood sets a level too low for the
//!    tissue side; measured on the phantom cohort, `½·P` put a third of its false-positive
//!    voxels inside heart tissue. The density is taken at the *nearest* peak: `H_loc(x)`,
//!    the brightest voxel within [`ThresholdParams::peak_reach_mm`] of `x`, where the
//!    local maximum must pass the lesion tests of step 3 itself (noise, Δ, LA + Δ), and
//!    never above the lesion's own `H`; the level never goes below `max(Δ/2, floor_sd·SD)`
//!    (SD of the raw excess). So a dim nodule touching a dense one (the watershed merges
//!    them when the dim one's own maximum is swallowed by the dense one's slope) is cut at
//!    half *its* density instead of vanishing under half of the dense one's. The local
//!    maxima of the basin that clear their level seed it along with the lesion's peak.
//!
//!    **Size-adaptive cut** ([`ThresholdParams::size_adaptive`], off by default). Half the
//!    peak is where a *flat* edge blurred by a symmetric PSF is half calcium. Blur moves
//!    the half maximum of a convex nodule inside its boundary (the edge of a ball of
//!    radius 2–4 σ blurred by a Gaussian of σ sits at 0.38–0.42 of its peak), and puts
//!    that of a nodule no bigger than the blur outside it (its half-maximum contour is the
//!    blur's own). With the option each lesion is first cut at `delineation_fraction`
//!    (½); its volume `V` there gives its own fraction `f(V)`:
//!    [`ThresholdParams::small_fraction`] (0.65) up to
//!    [`ThresholdParams::small_lesion_mm3`], then falling as
//!    `large + (small − large)·exp(−(V − V_small)/V_scale)` towards
//!    [`ThresholdParams::large_fraction`] (0.4); and it is cut again at `f(V)`, every
//!    other rule of this step unchanged, except that a lesion cut lower than ½ grows by
//!    at most one voxel beyond its first cut (the voxels its half maximum missed are its
//!    boundary shell; a lower flood follows streaks out of it). The law is calibrated, not derived: on the
//!    noise-free calcium field of 60 phantoms (seeds 2001–3030, none of the evaluation
//!    cohort's 1001–1030), the cut the truth finds best for each lesion falls from ≈ 0.63
//!    (lesions of ≤ 10 voxels at ½) through ≈ 0.52 (11–20) to 0.41 (≥ 50), with a spread
//!    of ±0.1 for small lesions (`examples/eval_seg.rs`, `ORACLE_DUMP`); the parameters
//!    were then chosen on the real images of those 60. The closed-form blurred-ball model
//!    shows the same trend but cuts lower than the best (nodules are blobs, flattened,
//!    and pressed into tissue): on that noise-free field it scored a Dice of 0.786
//!    against 0.801 for ½ everywhere, so the measured law is used. Measured Dice on
//!    non-empty targets, ½ → size-adaptive, artefacts off / on: calibration cohorts
//!    0.648 → 0.698 / 0.548 → 0.559 and 0.739 → 0.767 / 0.606 → 0.602; evaluation cohort
//!    (1001–1030) 0.690 → 0.701 / 0.602 → 0.605 (without the one-voxel limit the lower
//!    cut let streaks in: 0.552, 0.593 and 0.595 with artefacts on). ½ stays the default:
//!    the gain is small next to the 0.75 aimed at, and a small lesion whose brightest
//!    voxel is a dense core loses its partial-volume voxels to the higher cut (one
//!    phantom lesion of the unit tests: Dice 0.75 → 0.18). No rule that picks one cut
//!    per lesion can do much better on that cohort: with the cut of every lesion chosen
//!    by the truth among 0.15–0.85 the Dice is 0.755 / 0.691 (`eval_seg --oracle-real`).
//! 5. **Region and size.** Components with no voxel within
//!    [`ThresholdParams::root_distance_mm`] of the wall or a leaflet are removed (stents,
//!    contrast in other vessels, bone, mitral calcium: everything away from the aortic
//!    root), and so are components below [`ThresholdParams::min_component_mm3`].
//!
//! NaN voxels never count as calcium.

use crate::morphology::{edt, label_components, neighbours};
use crate::parts::{valve_box, PartMap, PartsError, Role};
use calcmesh_mesh::union_find::UnionFind;
use calcmesh_mesh::voxelize::voxelize_cells;
use calcmesh_mesh::{Volume, VolumeMesh};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::time::Instant;

/// Parameters of [`threshold`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ThresholdParams {
    /// Δ: minimum calcium excess over the local background, HU (Bettinger et al. 2017:
    /// LA + 100).
    pub min_margin_hu: f64,
    /// Noise factor: a lesion's smoothed peak excess exceeds `k_sd × SD` of the smoothed
    /// excess (5: noise alone almost never does, correlated noise included).
    pub k_sd: f64,
    /// σ of the light Gaussian smoothing before detection, mm (0 = none).
    pub smoothing_mm: f64,
    /// Fraction of a lesion's peak excess at which it is delineated (½ = half maximum).
    pub delineation_fraction: f64,
    /// Radius (mm) within which a voxel's delineation peak is sought: each voxel is cut at
    /// `delineation_fraction` of the largest excess within this reach (when that maximum
    /// passes the lesion tests itself), never above the fraction of its lesion's peak;
    /// 0 = the lesion's peak for every voxel. About twice the calcium blur σ, so the
    /// half-maximum boundary of a large nodule still sees its plateau.
    pub peak_reach_mm: f64,
    /// Image blur σ, mm, for the expected image; `None` = fitted to the tissue edges.
    pub blur_mm: Option<f64>,
    /// Delineate each voxel half-way between the lesion's density and the voxel's *own*
    /// expected background (true: `E ≥ ½·(H − B(x))`), not at half of the excess the peak
    /// has over the background *at the peak* (false: `E ≥ ½·P`, which erodes the lumen
    /// side and overgrows into tissue of a nodule whose peak sits in tissue, and the other
    /// way round).
    pub local_background: bool,
    /// σ of the Gaussian average that gives the local luminal attenuation, mm.
    pub lumen_scale_mm: f64,
    /// Lumen sample: minimum distance from any tissue, mm.
    pub lumen_margin_mm: f64,
    /// Lumen sample: maximum distance from a leaflet, mm.
    pub lumen_reach_mm: f64,
    /// Components with no voxel this close (mm) to the wall or a leaflet are removed.
    pub root_distance_mm: f64,
    /// Components smaller than this (mm³) are removed (default ≈ 1 voxel of 1.25 mm).
    pub min_component_mm3: f64,
    /// Margin of the working box around the valve tissue, mm.
    pub root_margin_mm: f64,
    /// Delineation never goes below `floor_sd × SD` of the raw excess (so it does not
    /// follow the noise).
    pub floor_sd: f64,
    /// Two touching basins stay separate lesions when the lower one's peak stands more
    /// than `max(Δ/2, split_sd × SD_E)` above the level where they meet.
    pub split_sd: f64,
    /// Cut each lesion at a fraction of its peak that depends on its size (module docs,
    /// step 4), instead of at `delineation_fraction` for every lesion: blur moves the
    /// half maximum of a convex nodule inside it, and that of a nodule smaller than the
    /// blur outside it. Off by default: it helps on artefact-free images and costs a
    /// little with streaks and motion (measured in the module docs).
    pub size_adaptive: bool,
    /// Size-adaptive cut of the lesions up to `small_lesion_mm3` (at the half maximum).
    pub small_fraction: f64,
    /// Size-adaptive cut that large lesions tend to.
    pub large_fraction: f64,
    /// Volume at the half maximum (mm³) up to which a lesion is cut at `small_fraction`.
    pub small_lesion_mm3: f64,
    /// Volume scale (mm³) over which the cut falls from `small_fraction` to
    /// `large_fraction` above `small_lesion_mm3`.
    pub size_scale_mm3: f64,
}

impl Default for ThresholdParams {
    fn default() -> Self {
        ThresholdParams {
            min_margin_hu: 100.0,
            k_sd: 5.0,
            smoothing_mm: 0.6,
            delineation_fraction: 0.5,
            peak_reach_mm: 2.5,
            blur_mm: None,
            local_background: true,
            lumen_scale_mm: 8.0,
            lumen_margin_mm: 2.0,
            lumen_reach_mm: 8.0,
            root_distance_mm: 3.0,
            min_component_mm3: 1.5,
            root_margin_mm: 10.0,
            floor_sd: 2.0,
            split_sd: 3.0,
            size_adaptive: false,
            small_fraction: 0.65,
            large_fraction: 0.4,
            // 7 and 4 voxels of 1.25 mm
            small_lesion_mm3: 13.7,
            size_scale_mm3: 7.8,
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
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SegmentReport {
    /// Voxels in the lumen sample.
    pub lumen_voxels: usize,
    /// Luminal attenuation (median of the sample), HU.
    pub lumen_mean_hu: f64,
    /// Robust SD of the sample, HU.
    pub lumen_sd_hu: f64,
    /// Fitted tissue attenuation `T`, HU.
    pub tissue_hu: f64,
    /// Image blur σ used for the expected image, mm.
    pub blur_mm: f64,
    /// Robust SD of the smoothed excess over the blood pool, HU.
    pub excess_sd_hu: f64,
    /// The detection threshold in the open lumen, `LA + max(Δ, k·SD_E)`, HU.
    pub threshold_hu: f64,
    /// The lowest delineation level used (excess over the local background, HU; `None`
    /// without seeds).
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

/// Candidate image blurs σ (mm) tried when [`ThresholdParams::blur_mm`] is `None`.
const BLUR_CANDIDATES_MM: [f64; 8] = [0.3, 0.45, 0.6, 0.75, 0.9, 1.1, 1.4, 1.8];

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
    let n_vox = img.len();
    let (masks, fine) = rayon::join(
        || -> Vec<Volume<u8>> {
            (0..3).into_par_iter().map(|s| voxelize_cells(heart, |c| slot(c) == Some(s), dims, affine)).collect()
        },
        || voxelize_cells(heart, |c| slot(c).is_some(), dims.map(|d| 3 * d), affine.refined(3)),
    );
    let (wall, leaflets, lv) = (&masks[0], &masks[1], &masks[2]);
    let frac = tissue_fraction(&fine, dims);
    let valve: Vec<u8> = (0..n_vox).map(|n| wall.data[n] | leaflets.data[n]).collect();
    let tissue = Volume::from_fn(dims, affine, |i, j, k| {
        let n = i + dims[0] * (j + dims[1] * k);
        valve[n] | lv.data[n]
    });
    let valve = Volume::from_data(dims, affine, valve).expect("same grid");
    let d_tissue = edt(&tissue, spacing);
    let d_leaflet = edt(leaflets, spacing);
    let d_wall = edt(wall, spacing);
    let d_valve = edt(&valve, spacing);

    // 1. lumen statistics
    let lumen: Vec<usize> = (0..n_vox)
        .into_par_iter()
        .filter(|&n| {
            tissue.data[n] == 0
                && d_tissue[n] >= params.lumen_margin_mm
                && d_leaflet[n] <= params.lumen_reach_mm
                && d_leaflet[n] < d_wall[n]
                && img.data[n].is_finite()
        })
        .collect();
    const MIN_LUMEN: usize = 50;
    if lumen.len() < MIN_LUMEN {
        return Err(SegmentError::NoLumen { found: lumen.len(), needed: MIN_LUMEN });
    }
    let mut sample: Vec<f64> = lumen.iter().map(|&n| img.data[n] as f64).collect();
    let la = median(&mut sample);
    let mut dev: Vec<f64> = sample.iter().map(|v| (v - la).abs()).collect();
    let sd = (1.4826 * median(&mut dev)).max(1e-6);
    // NaN voxels read as the luminal attenuation in every filter (and never as calcium)
    let hu: Vec<f64> = img.data.iter().map(|&v| if v.is_finite() { v as f64 } else { la }).collect();
    let valid: Vec<bool> = img.data.iter().map(|v| v.is_finite()).collect();
    let mut deep: Vec<f64> = (0..n_vox).filter(|&n| frac[n] >= 1.0 && valid[n]).map(|n| hu[n]).collect();
    let tissue0 = if deep.len() >= 10 { median(&mut deep) } else { la.min(80.0) };

    // 2. blood pool, local LA, expected image
    let sigma_s = [0, 1, 2].map(|a| params.smoothing_mm / spacing[a]);
    let hu_s = blur(&hu, dims, sigma_s);
    let mid = 0.5 * (la + tissue0);
    let pool = flood(dims, &lumen, |n| hu_s[n] > mid);
    let pool_grown = grow_once(dims, &pool);
    // where the image is explained by blood and mesh tissue alone: the pool and the mesh
    // tissue next to it, away from anything else (tissue the mesh does not have, fat)
    let unexplained: Vec<bool> = (0..n_vox).map(|n| !pool[n] && frac[n] == 0.0).collect();
    let near_unexplained = grow_once(dims, &unexplained);
    let domain: Vec<bool> = (0..n_vox).map(|n| pool_grown[n] && !near_unexplained[n] && valid[n]).collect();
    let clean: Vec<f64> = (0..n_vox)
        .map(|n| {
            let ok = pool[n]
                && valid[n]
                && frac[n] == 0.0
                && d_tissue[n] >= params.lumen_margin_mm
                && (hu[n] - la).abs() < 3.0 * sd;
            ok as u8 as f64
        })
        .collect();
    let local_la = {
        let sig = [0, 1, 2].map(|a| params.lumen_scale_mm / spacing[a]);
        let w: Vec<f64> = (0..n_vox).map(|n| clean[n] * hu[n]).collect();
        let num = blur(&w, dims, sig);
        let den = blur(&clean, dims, sig);
        (0..n_vox).map(|n| if den[n] > 1e-3 { num[n] / den[n] } else { la }).collect::<Vec<f64>>()
    };
    // voxels near something bright are left out of the tissue fit
    let bright: Vec<bool> = (0..n_vox).map(|n| hu_s[n] > local_la[n] + params.min_margin_hu).collect();
    let near_bright = grow_n(dims, &bright, 2);
    let band: Vec<usize> = (0..n_vox)
        .filter(|&n| {
            pool_grown[n]
                && !near_bright[n]
                && valid[n]
                && d_tissue[n] <= 2.0 * spacing[0].max(spacing[1]).max(spacing[2])
        })
        .collect();
    // what fills the non-tissue part of a voxel: blood on the lumen side of the tissue,
    // the local average of the surroundings (fat, mostly) outside it
    let local_out = {
        let sig = [0, 1, 2].map(|a| 2.0 / spacing[a]);
        let w: Vec<f64> = (0..n_vox).map(|n| (!pool_grown[n] && frac[n] == 0.0 && valid[n]) as u8 as f64).collect();
        let wh: Vec<f64> = (0..n_vox).map(|n| w[n] * hu[n]).collect();
        let num = blur(&wh, dims, sig);
        let den = blur(&w, dims, sig);
        (0..n_vox).map(|n| if den[n] > 1e-3 { num[n] / den[n] } else { tissue0 }).collect::<Vec<f64>>()
    };
    let share = {
        let sig = [0, 1, 2].map(|a| 1.0_f64.max(0.5 * params.smoothing_mm / spacing[a]));
        let sb: Vec<f64> = (0..n_vox).map(|n| if pool[n] { 1.0 - frac[n] } else { 0.0 }).collect();
        let so: Vec<f64> = (0..n_vox).map(|n| if pool[n] { 0.0 } else { 1.0 - frac[n] }).collect();
        let (gb, go) = (blur(&sb, dims, sig), blur(&so, dims, sig));
        (0..n_vox)
            .map(|n| if gb[n] + go[n] > 1e-9 { gb[n] / (gb[n] + go[n]) } else { pool[n] as u8 as f64 })
            .collect::<Vec<f64>>()
    };
    let blood_part: Vec<f64> =
        (0..n_vox).map(|n| (1.0 - frac[n]) * (share[n] * local_la[n] + (1.0 - share[n]) * local_out[n])).collect();
    let tissue_part: Vec<f64> = frac.clone();
    let outside = vec![0.0; n_vox];
    let fit = |s_mm: f64| -> (f64, f64, Vec<f64>) {
        let sig = [0, 1, 2].map(|a| s_mm / spacing[a]);
        let gb = blur(&blood_part, dims, sig);
        let gt = blur(&tissue_part, dims, sig);
        let go = blur(&outside, dims, sig);
        let (mut num, mut den) = (0.0, 0.0);
        for &n in &band {
            let r = hu[n] - gb[n] - go[n];
            num += r * gt[n];
            den += gt[n] * gt[n];
        }
        let t = if den > 1e-9 { num / den } else { tissue0 };
        let b: Vec<f64> = (0..n_vox).map(|n| gb[n] + go[n] + t * gt[n]).collect();
        let res: f64 = band.iter().map(|&n| (hu[n] - b[n]).powi(2)).sum();
        (t, res, b)
    };
    let (blur_mm, t_hu, expected) = match params.blur_mm {
        Some(s) => {
            let (t, _, b) = fit(s);
            (s, t, b)
        }
        None => {
            let mut best: Option<(f64, f64, f64, Vec<f64>)> = None;
            for s in BLUR_CANDIDATES_MM {
                let (t, res, b) = fit(s);
                if best.as_ref().is_none_or(|x| res < x.2) {
                    best = Some((s, t, res, b));
                }
            }
            let (s, t, _, b) = best.expect("candidates");
            (s, t, b)
        }
    };
    let excess: Vec<f64> = (0..n_vox).map(|n| if domain[n] { hu[n] - expected[n] } else { 0.0 }).collect();

    // 3. detection
    let excess_s = blur(&excess, dims, sigma_s);
    // noise of the excess, measured inside the domain (away from its edge, where the
    // smoothing mixes in the zeros outside it)
    let outside_domain: Vec<bool> = domain.iter().map(|&d| !d).collect();
    let near_edge = grow_once(dims, &outside_domain);
    let inner: Vec<usize> = (0..n_vox).filter(|&n| !near_edge[n]).collect();
    let mut pool_vals: Vec<f64> = inner.iter().map(|&n| excess_s[n]).collect();
    let med_e = median(&mut pool_vals);
    let mut dev_e: Vec<f64> = pool_vals.iter().map(|v| (v - med_e).abs()).collect();
    let sd_e = 1.4826 * median(&mut dev_e);
    let mut raw_vals: Vec<f64> = inner.iter().map(|&n| excess[n]).collect();
    let med_r = median(&mut raw_vals);
    let mut dev_r: Vec<f64> = raw_vals.iter().map(|v| (v - med_r).abs()).collect();
    let sd_raw = 1.4826 * median(&mut dev_r);
    let noise_margin = params.k_sd * sd_e;
    let floor = (0.5 * params.min_margin_hu).max(params.floor_sd * sd_raw);
    let mut report = SegmentReport {
        lumen_voxels: lumen.len(),
        lumen_mean_hu: la,
        lumen_sd_hu: sd,
        tissue_hu: t_hu,
        blur_mm,
        excess_sd_hu: sd_e,
        threshold_hu: la + params.min_margin_hu.max(noise_margin),
        min_delineation_hu: None,
        ..Default::default()
    };

    // 4. lesions: a watershed of Ẽ over the candidate voxels (domain, E ≥ floor), flooded
    // from the maxima in descending order (ties by index); when two basins meet, the one
    // with the lower peak joins the other unless its peak stands more than `h` above the
    // meeting level (its dynamics), so noise maxima inside a nodule merge and touching
    // nodules of different density stay apart
    let h = (0.5 * params.min_margin_hu).max(params.split_sd * sd_e);
    let mut cand: Vec<usize> =
        (0..n_vox).filter(|&n| domain[n] && (excess[n] >= floor || excess_s[n] > noise_margin)).collect();
    cand.sort_by(|&a, &b| excess_s[b].total_cmp(&excess_s[a]).then(a.cmp(&b)));
    let mut basin = vec![u32::MAX; n_vox];
    let mut sets = UnionFind::new(0);
    let mut peak_s: Vec<f64> = Vec::new();
    let mut peak_raw: Vec<(f64, usize)> = Vec::new();
    let better = |x: (f64, usize), y: (f64, usize)| if y.0 > x.0 || (y.0 == x.0 && y.1 < x.1) { y } else { x };
    for &v in &cand {
        let mut roots: Vec<u32> = Vec::new();
        for m in neighbours(dims, v) {
            if basin[m] != u32::MAX {
                let r = sets.find(basin[m]);
                if !roots.contains(&r) {
                    roots.push(r);
                }
            }
        }
        let main = match roots
            .iter()
            .copied()
            .max_by(|&a, &b| peak_s[a as usize].total_cmp(&peak_s[b as usize]).then(b.cmp(&a)))
        {
            None => {
                let b = sets.push();
                peak_s.push(excess_s[v]);
                peak_raw.push((excess[v], v));
                b
            }
            Some(main) => {
                for &r in &roots {
                    if r != main && peak_s[r as usize] - excess_s[v] < h {
                        sets.link(r, main);
                        peak_raw[main as usize] = better(peak_raw[main as usize], peak_raw[r as usize]);
                    }
                }
                main
            }
        };
        basin[v] = main;
        peak_raw[main as usize] = better(peak_raw[main as usize], (excess[v], v));
    }
    let roots: Vec<u32> =
        (0..n_vox).map(|n| if basin[n] == u32::MAX { u32::MAX } else { sets.find(basin[n]) }).collect();
    // a lesion: a basin whose smoothed peak clears the noise and whose raw peak clears Δ;
    // delineated at half of the nearest peak (never above half its own), connected to a
    // peak within its basin
    // the peak each voxel is delineated against: the largest excess within
    // `peak_reach_mm` (the nearest maximum, so touching nodules of different density are
    // each cut at half their own peak), where that maximum itself is a lesion's peak
    let use_local = params.peak_reach_mm > 0.0;
    let reach = |v: &[f64]| max_filter_ball(v, dims, spacing, params.peak_reach_mm);
    let in_domain = |v: &dyn Fn(usize) -> f64| -> Vec<f64> {
        (0..n_vox).map(|n| if domain[n] { v(n) } else { f64::NEG_INFINITY }).collect()
    };
    let (loc_raw, loc_s, loc_abs, loc_hu) = if use_local {
        let over_la = in_domain(&|n| hu[n] - local_la[n]);
        let abs = in_domain(&|n| hu[n]);
        (reach(&excess), reach(&excess_s), reach(&over_la), reach(&abs))
    } else {
        (Vec::new(), Vec::new(), Vec::new(), Vec::new())
    };
    // each lesion's density H: its brightest voxel (HU)
    let mut density = vec![f64::NEG_INFINITY; sets.len()];
    for &m in &cand {
        let r = roots[m] as usize;
        density[r] = density[r].max(hu[m]);
    }
    let f0 = params.delineation_fraction;
    // one delineation pass at a fraction per lesion; returns each voxel's lesion
    let delineate = |fracs: &[f64], min_level: &mut Option<f64>, shell: Option<&[bool]>| -> Vec<u32> {
        let mut owner = vec![u32::MAX; n_vox];
        let mut queue: VecDeque<usize> = VecDeque::new();
        for b in 0..sets.len() {
            if !sets.is_root(b as u32) || peak_s[b] <= noise_margin || peak_raw[b].0 <= params.min_margin_hu {
                continue;
            }
            // Bettinger's rule on the image itself: the brightest voxel above LA + Δ
            let at = peak_raw[b].1;
            if hu[at] <= local_la[at] + params.min_margin_hu {
                continue;
            }
            let f = fracs[b];
            let (p, at) = peak_raw[b];
            let level = (f * p).max(floor);
            *min_level = Some(min_level.map_or(level, |m: f64| m.min(level)));
            // the half-maximum level of voxel m against a peak: between the peak's density and
            // m's own expected background (`local_background`), or a fraction of the peak's
            // excess over the background at the peak
            let h = density[b];
            let own = |m: usize| if params.local_background { (f * (h - expected[m])).max(floor) } else { level };
            let lev = |m: usize| {
                if !use_local {
                    own(m)
                } else if loc_s[m] > noise_margin
                    && loc_raw[m] > params.min_margin_hu
                    && loc_abs[m] > params.min_margin_hu
                {
                    let near = if params.local_background { loc_hu[m] - expected[m] } else { loc_raw[m] };
                    (f * near).max(floor).min(own(m))
                } else {
                    f64::INFINITY
                }
            };
            owner[at] = b as u32;
            queue.push_back(at);
            if use_local {
                // every local maximum of the basin that clears its own level seeds it too (a
                // dimmer nodule merged into a brighter one's basin)
                for &m in &cand {
                    if roots[m] == b as u32
                        && owner[m] == u32::MAX
                        && excess[m] >= loc_raw[m]
                        && excess[m] >= lev(m)
                        && (f >= f0 || shell.is_none_or(|s| s[m]))
                    {
                        owner[m] = b as u32;
                        queue.push_back(m);
                    }
                }
            }
            while let Some(n) = queue.pop_front() {
                for m in neighbours(dims, n) {
                    if owner[m] == u32::MAX
                        && roots[m] == b as u32
                        && excess[m] >= lev(m)
                        && (f >= f0 || shell.is_none_or(|s| s[m]))
                    {
                        owner[m] = b as u32;
                        queue.push_back(m);
                    }
                }
            }
        }
        owner
    };
    let mut min_level = None;
    let mut owner = delineate(&vec![f0; sets.len()], &mut min_level, None);
    if params.size_adaptive {
        // each lesion again, at the fraction its volume at the first cut gives
        let mut size = vec![0usize; sets.len()];
        for &o in &owner {
            if o != u32::MAX {
                size[o as usize] += 1;
            }
        }
        let voxel_mm3 = spacing[0] * spacing[1] * spacing[2];
        let fracs: Vec<f64> = size.iter().map(|&n| size_adaptive_fraction(params, n as f64 * voxel_mm3)).collect();
        min_level = None;
        // a lesion cut lower than at first grows by at most one voxel: the half-calcium
        // voxels its half maximum missed are its boundary shell, and a lower flood would
        // follow streaks out of it
        let first: Vec<bool> = owner.iter().map(|&o| o != u32::MAX).collect();
        let shell = grow_once(dims, &first);
        owner = delineate(&fracs, &mut min_level, Some(&shell));
    }
    report.min_delineation_hu = min_level;
    let grown =
        Volume::from_data(dims, affine, owner.iter().map(|&o| (o != u32::MAX) as u8).collect()).expect("same grid");

    // 5. region and size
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
        tissue_hu = t_hu,
        blur_mm,
        threshold = report.threshold_hu,
        components = report.components_kept,
        voxels = report.voxels,
        "threshold segmentation"
    );
    Ok(SegmentOutput { y0, report })
}

impl ThresholdParams {
    /// Checks every parameter's range (what [`threshold`] checks first), so a caller can
    /// refuse a bad configuration before any work.
    pub fn validate(&self) -> Result<(), SegmentError> {
        check_params(self)
    }
}

fn check_params(p: &ThresholdParams) -> Result<(), SegmentError> {
    let vals = [
        ("min_margin_hu", p.min_margin_hu),
        ("k_sd", p.k_sd),
        ("smoothing_mm", p.smoothing_mm),
        ("lumen_margin_mm", p.lumen_margin_mm),
        ("lumen_reach_mm", p.lumen_reach_mm),
        ("root_distance_mm", p.root_distance_mm),
        ("min_component_mm3", p.min_component_mm3),
        ("root_margin_mm", p.root_margin_mm),
        ("floor_sd", p.floor_sd),
        ("peak_reach_mm", p.peak_reach_mm),
        ("split_sd", p.split_sd),
        ("small_lesion_mm3", p.small_lesion_mm3),
    ];
    for (name, v) in vals {
        if !(v.is_finite() && v >= 0.0) {
            return Err(SegmentError::BadParams(format!("{name} = {v} (must be a non-negative number)")));
        }
    }
    if !(p.lumen_scale_mm.is_finite() && p.lumen_scale_mm > 0.0) {
        return Err(SegmentError::BadParams(format!(
            "lumen_scale_mm = {} (must be a positive number)",
            p.lumen_scale_mm
        )));
    }
    if let Some(b) = p.blur_mm {
        if !(b.is_finite() && (0.0..=5.0).contains(&b)) {
            return Err(SegmentError::BadParams(format!("blur_mm = {b} (use 0–5 mm, or leave it out to fit it)")));
        }
    }
    for (name, v) in [
        ("delineation_fraction", p.delineation_fraction),
        ("small_fraction", p.small_fraction),
        ("large_fraction", p.large_fraction),
    ] {
        if !(v > 0.0 && v <= 1.0) {
            return Err(SegmentError::BadParams(format!("{name} = {v} (must be in (0, 1]; 0.5 is the half maximum)")));
        }
    }
    if !(p.size_scale_mm3.is_finite() && p.size_scale_mm3 > 0.0) {
        return Err(SegmentError::BadParams(format!(
            "size_scale_mm3 = {} (must be a positive number)",
            p.size_scale_mm3
        )));
    }
    // sizes that set a kernel's or a search's extent: bounded, so a typo cannot make the
    // segmentation run for hours
    use crate::params::in_range;
    (|| {
        in_range("smoothing_mm", p.smoothing_mm, 0.0, 10.0)?;
        in_range("peak_reach_mm", p.peak_reach_mm, 0.0, 50.0)?;
        in_range("lumen_scale_mm", p.lumen_scale_mm, 0.0, 100.0)?;
        in_range("lumen_margin_mm", p.lumen_margin_mm, 0.0, 100.0)?;
        in_range("lumen_reach_mm", p.lumen_reach_mm, 0.0, 100.0)?;
        in_range("root_distance_mm", p.root_distance_mm, 0.0, 100.0)?;
        in_range("root_margin_mm", p.root_margin_mm, 0.0, 200.0)?;
        in_range("min_margin_hu", p.min_margin_hu, 0.0, 5000.0)?;
        in_range("k_sd", p.k_sd, 0.0, 100.0)
    })()
    .map_err(SegmentError::BadParams)
}

/// The size-adaptive cut (module docs, step 4) of a lesion of volume `v_mm3` at the first
/// cut: `small_fraction` up to `small_lesion_mm3`, then falling exponentially towards
/// `large_fraction` over `size_scale_mm3`.
pub fn size_adaptive_fraction(p: &ThresholdParams, v_mm3: f64) -> f64 {
    let over = (v_mm3 - p.small_lesion_mm3).max(0.0);
    p.large_fraction + (p.small_fraction - p.large_fraction) * (-over / p.size_scale_mm3).exp()
}

/// Fraction (of 27) of each coarse voxel's 3×3×3 fine voxels that are set.
fn tissue_fraction(fine: &Volume<u8>, dims: [usize; 3]) -> Vec<f64> {
    let plane = dims[0] * dims[1];
    let mut out = vec![0.0; plane * dims[2]];
    out.par_chunks_mut(plane.max(1)).enumerate().for_each(|(k, row)| {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let mut c = 0u32;
                for dk in 0..3 {
                    for dj in 0..3 {
                        for di in 0..3 {
                            c += (fine.get(3 * i + di, 3 * j + dj, 3 * k + dk) != 0) as u32;
                        }
                    }
                }
                row[i + dims[0] * j] = c as f64 / 27.0;
            }
        }
    });
    out
}

/// Separable Gaussian blur with σ in voxels per axis (σ ≤ 0.05 skips the axis); edges
/// clamped (the nearest voxel repeats).
fn blur(data: &[f64], dims: [usize; 3], sigma: [f64; 3]) -> Vec<f64> {
    let mut cur = data.to_vec();
    let strides = [1, dims[0], dims[0] * dims[1]];
    for axis in 0..3 {
        let s = sigma[axis];
        if s <= 0.05 || dims[axis] < 2 {
            continue;
        }
        let rad = (3.0 * s).ceil() as i64;
        let kernel: Vec<f64> = {
            let k: Vec<f64> = (-rad..=rad).map(|x| (-(x as f64).powi(2) / (2.0 * s * s)).exp()).collect();
            let sum: f64 = k.iter().sum();
            k.iter().map(|v| v / sum).collect()
        };
        let src = cur.clone();
        let len = dims[axis] as i64;
        let stride = strides[axis];
        cur.par_iter_mut().enumerate().for_each(|(n, out)| {
            let pos = ((n / stride) % dims[axis]) as i64;
            let base = n - pos as usize * stride;
            let mut acc = 0.0;
            for (q, w) in kernel.iter().enumerate() {
                let t = (pos + q as i64 - rad).clamp(0, len - 1) as usize;
                acc += w * src[base + t * stride];
            }
            *out = acc;
        });
    }
    cur
}

/// Maximum of `data` over the ball of radius `radius_mm` around each voxel (clipped to
/// the grid).
fn max_filter_ball(data: &[f64], dims: [usize; 3], spacing: [f64; 3], radius_mm: f64) -> Vec<f64> {
    let reach = [0, 1, 2].map(|a| (radius_mm / spacing[a]).floor() as i64);
    let mut offsets: Vec<[i64; 3]> = Vec::new();
    for dz in -reach[2]..=reach[2] {
        for dy in -reach[1]..=reach[1] {
            for dx in -reach[0]..=reach[0] {
                let d2 = (dx as f64 * spacing[0]).powi(2)
                    + (dy as f64 * spacing[1]).powi(2)
                    + (dz as f64 * spacing[2]).powi(2);
                if d2 <= radius_mm * radius_mm + 1e-9 {
                    offsets.push([dx, dy, dz]);
                }
            }
        }
    }
    (0..data.len())
        .into_par_iter()
        .map(|n| {
            let p = [n % dims[0], (n / dims[0]) % dims[1], n / (dims[0] * dims[1])].map(|x| x as i64);
            let mut m = f64::NEG_INFINITY;
            for o in &offsets {
                let q = [p[0] + o[0], p[1] + o[1], p[2] + o[2]];
                if (0..3).all(|a| q[a] >= 0 && q[a] < dims[a] as i64) {
                    m = m.max(data[q[0] as usize + dims[0] * (q[1] as usize + dims[1] * q[2] as usize)]);
                }
            }
            m
        })
        .collect()
}

/// The 26-connected region reached from `seeds` through voxels where `pass` holds (the
/// seeds themselves included).
fn flood(dims: [usize; 3], seeds: &[usize], pass: impl Fn(usize) -> bool) -> Vec<bool> {
    let mut inside = vec![false; dims[0] * dims[1] * dims[2]];
    let mut queue: VecDeque<usize> = seeds.iter().copied().collect();
    for &n in seeds {
        inside[n] = true;
    }
    while let Some(n) = queue.pop_front() {
        for m in neighbours(dims, n) {
            if !inside[m] && pass(m) {
                inside[m] = true;
                queue.push_back(m);
            }
        }
    }
    inside
}

/// `mask` dilated by the 3×3×3 cube.
fn grow_once(dims: [usize; 3], mask: &[bool]) -> Vec<bool> {
    (0..mask.len()).into_par_iter().map(|n| mask[n] || neighbours(dims, n).any(|m| mask[m])).collect()
}

/// `mask` dilated `times` times by the 3×3×3 cube.
fn grow_n(dims: [usize; 3], mask: &[bool], times: usize) -> Vec<bool> {
    let mut m = mask.to_vec();
    for _ in 0..times {
        m = grow_once(dims, &m);
    }
    m
}

/// Median (the lower middle for an even count); reorders `v`; NaN for an empty slice.
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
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
