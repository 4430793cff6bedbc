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
//! # Layout
//!
//! One file per step of the rule below, [`threshold`] here calling them in order:
//!
//! | file | step |
//! |---|---|
//! | `tissue.rs` | the working box; the heart's tissue on its grid: masks, tissue fraction `f`, distances |
//! | `lumen.rs` | 1. lumen sample, LA and SD |
//! | `expected.rs` | 2. blood pool, local LA, expected image `B`, domain |
//! | `basins.rs` | 3. noise of the excess, candidates, watershed into basins |
//! | `delineate.rs` | 4. lesion tests, nearest-peak density, the half-maximum flood |
//! | `size_adaptive.rs` | 4. the size-adaptive cut (off by default) |
//! | `region.rs` | 5. region and size filters, the mask on the image grid |
//! | `filters.rs` | Gaussian blur, ball maximum, flood, dilation, median and robust SD |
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
//!    where the nodule is pressed into a leaflet or the wall, their mixture in between.
//!    The background is taken per voxel, not at the peak, because a nodule straddling a
//!    leaflet has excess `H − T` over the tissue but only `H − LA` over the blood: half of
//!    the former lies above the whole blood part when `H < 2·LA − T` (about 700 HU).
//!    The density is taken at the *nearest* peak: `H_loc(x)`, the brightest voxel within
//!    [`ThresholdParams::peak_reach_mm`] of `x`, where the local maximum must pass the
//!    lesion tests of step 3 itself (noise, Δ, LA + Δ), and never above the lesion's own
//!    `H`; the level never goes below `max(Δ/2, floor_sd·SD)` (SD of the raw excess). So
//!    a dim nodule touching a dense one (the watershed merges them when the dim one's own
//!    maximum is swallowed by the dense one's slope) is cut at half *its* density instead
//!    of vanishing under half of the dense one's. The local maxima of the basin that clear
//!    their level seed it along with the lesion's peak.
//!
//!    **Size-adaptive cut** ([`ThresholdParams::size_adaptive`], off by default). Each
//!    lesion is first cut at `delineation_fraction` (½); its volume `V` there gives its own
//!    fraction `f(V)` ([`size_adaptive_fraction`]): [`ThresholdParams::small_fraction`]
//!    (0.65) up to [`ThresholdParams::small_lesion_mm3`], then falling as
//!    `large + (small − large)·exp(−(V − V_small)/V_scale)` towards
//!    [`ThresholdParams::large_fraction`] (0.4); and it is cut again at `f(V)`, every
//!    other rule of this step unchanged, except that a lesion cut lower than ½ grows by
//!    at most one voxel beyond its first cut (the voxels its half maximum missed are its
//!    boundary shell; a lower flood follows streaks out of it). Why: blur moves the half
//!    maximum of a convex nodule inside its boundary and puts that of a nodule no bigger
//!    than the blur outside it. The law is calibrated on phantoms, not derived; the
//!    calibration and what it buys are in `docs/evaluation.md (stage notes)`.
//! 5. **Region and size.** Components with no voxel within
//!    [`ThresholdParams::root_distance_mm`] of the wall or a leaflet are removed (stents,
//!    contrast in other vessels, bone, mitral calcium: everything away from the aortic
//!    root), and so are components below [`ThresholdParams::min_component_mm3`].
//!
//! NaN voxels never count as calcium.

mod basins;
mod delineate;
mod expected;
mod filters;
mod lumen;
mod region;
mod size_adaptive;
mod tissue;

pub use size_adaptive::size_adaptive_fraction;

use crate::parts::{PartMap, PartsError};
use basins::ExcessNoise;
use calcmesh_mesh::{Volume, VolumeMesh};
use delineate::Delineation;
use expected::ExpectedImage;
use filters::blur;
use lumen::Lumen;
use serde::{Deserialize, Serialize};
use std::time::Instant;
use tissue::Tissue;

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
    /// little with streaks and motion (measured in `docs/evaluation.md (stage notes)`).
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
    let (lo, hi) = tissue::working_box(image, heart, &roles, params.root_margin_mm)?;
    let img = image.crop(lo, hi);
    let tissue = Tissue::voxelize(heart, &roles, &img);

    // 1. lumen statistics
    let lumen = Lumen::measure(&img, &tissue, params)?;
    let w = WorkImage::new(&img, lumen.la);
    let tissue0 = expected::initial_tissue_hu(&w, &tissue.frac, lumen.la);

    // 2. blood pool, local LA, expected image
    let model = ExpectedImage::fit(&w, &tissue, &lumen, tissue0, params);
    let excess = model.excess(&w);

    // 3. detection
    let excess_s = blur(&excess, w.dims, w.sigma_voxels(params.smoothing_mm));
    let noise = ExcessNoise::measure(w.dims, &model.domain, &excess, &excess_s, params);
    let mut report = SegmentReport {
        lumen_voxels: lumen.voxels.len(),
        lumen_mean_hu: lumen.la,
        lumen_sd_hu: lumen.sd,
        tissue_hu: model.tissue_hu,
        blur_mm: model.blur_mm,
        excess_sd_hu: noise.sd_e,
        threshold_hu: lumen.la + params.min_margin_hu.max(noise.noise_margin),
        min_delineation_hu: None,
        ..Default::default()
    };

    // 4. lesions: watershed into basins, then each lesion's half-maximum flood
    let h = basins::merge_height(params, noise.sd_e);
    let cand = basins::candidates(&model.domain, &excess, &excess_s, &noise);
    let basins = basins::watershed(w.dims, cand, &excess, &excess_s, h);
    let lesions = Delineation::new(&w, &model, &excess, &excess_s, &basins, &noise, params);
    let (owner, min_level) = lesions.delineate_all();
    report.min_delineation_hu = min_level;

    // 5. region and size
    let y0 = region::keep_near_root(image, &img, lo, &owner, &tissue.d_valve, params, &mut report);
    report.seconds = t0.elapsed().as_secs_f64();
    tracing::info!(
        lumen_hu = lumen.la,
        lumen_sd = lumen.sd,
        tissue_hu = model.tissue_hu,
        blur_mm = model.blur_mm,
        threshold = report.threshold_hu,
        components = report.components_kept,
        voxels = report.voxels,
        "threshold segmentation"
    );
    Ok(SegmentOutput { y0, report })
}

/// The cropped image in HU as `f64`, NaN voxels read as the luminal attenuation (in every
/// filter, and never as calcium: `valid` marks the finite ones).
struct WorkImage {
    dims: [usize; 3],
    spacing: [f64; 3],
    /// HU per voxel, NaN replaced by LA.
    hu: Vec<f64>,
    /// The voxel's HU is finite.
    valid: Vec<bool>,
}

impl WorkImage {
    fn new(img: &Volume<f32>, la: f64) -> WorkImage {
        let hu: Vec<f64> = img.data.iter().map(|&v| if v.is_finite() { v as f64 } else { la }).collect();
        let valid: Vec<bool> = img.data.iter().map(|v| v.is_finite()).collect();
        WorkImage { dims: img.dims, spacing: img.spacing(), hu, valid }
    }

    fn len(&self) -> usize {
        self.hu.len()
    }

    /// A Gaussian σ of `mm` in voxels per axis.
    fn sigma_voxels(&self, mm: f64) -> [f64; 3] {
        [0, 1, 2].map(|a| mm / self.spacing[a])
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_params_are_named() {
        let p = ThresholdParams { delineation_fraction: 0.0, ..Default::default() };
        assert!(check_params(&p).unwrap_err().to_string().contains("delineation_fraction"));
        let p = ThresholdParams { k_sd: f64::NAN, ..Default::default() };
        assert!(check_params(&p).unwrap_err().to_string().contains("k_sd"));
        assert!(check_params(&ThresholdParams::default()).is_ok());
    }
}
