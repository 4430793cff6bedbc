//! Segmentation post-processing: anatomical consistency of the calcification with the
//! heart mesh (paper: PostProcessCa2Seg, Algorithm 2 and "Segmentation post-processing
//! details"; DESIGN.md stage note "postprocess").
//!
//! A raw segmentation `y0` leaves 2–3-voxel gaps between the calcification and the heart
//! mesh and has false positives away from the valve. This stage closes the gaps along the
//! heart's surface normals, removes outliers, and returns `y_ca2` on a grid 3× finer
//! than the image, cropped to the heart's bounding box plus a margin, ready for DMTet.
//!
//! # Steps (Algorithm 2)
//!
//! All work happens inside the *working box*: the bounding box of the valve tissue (the
//! wall and the leaflets) grown by the background-mesh offset distance plus a small
//! margin, on the image grid ("coarse") and on its 3× refinement ("fine"); never on the
//! whole 3× image.
//!
//! 1. **GroupSegByLeaflets.** 26-connected components of `y0`; each goes to the leaflet
//!    with the smallest mean symmetric chamfer distance `½(mean_a d(a, S_i) + mean_b d(b, C))`
//!    between its voxel centres `a` and the leaflet's boundary surface `S_i` (exact
//!    point–triangle distances one way, the leaflet's surface nodes `b` to the component
//!    the other way). **Wall group:** a component whose mean distance to the wall is
//!    smaller, by more than [`PostprocessParams::wall_group_margin_mm`], than its mean
//!    distance to the nearest leaflet (a plaque on the sinus or ascending-aorta wall, an
//!    annular nodule away from the cusps) forms group 0, the *wall group*. It is
//!    processed exactly like a leaflet group, with the wall (and LV) as its heart, so
//!    wall plaques are attached to the wall and never pulled towards a cusp. Anything
//!    not clearly on the wall goes to a leaflet, as in the paper; no component is
//!    dropped by grouping. Before it, a component **every voxel of which lies outside
//!    the root** is removed (calcium beyond the root's wall and the LV ring is not the
//!    valve's, and closing it towards the tissue would only grow it; reported as
//!    [`PostprocessReport::outside_root_removed`] and a warning). A voxel centre is
//!    outside when the segment from it to its foot on the root's axis (through the
//!    leaflet nodes' centroid, along their direction of least variance) crosses the
//!    boundaries of the wall and the LV an even, non-zero number of times, and the axis
//!    itself runs from the centroid to that foot without crossing them (exact crossings,
//!    [`TriangleBvh::segment_crossings`]; a face the two parts share is crossed in both
//!    and keeps the parity). No crossing is the lumen, an odd number the tissue itself; a
//!    segment that grazes an edge, or an axis that leaves the lumen (a curved aorta),
//!    keeps the voxel's component. The test assumes the lumen's cross-section is
//!    star-shaped about the axis at the voxel's level, as a root's is.
//! 2. **FilterHeartSeg**, per component `c` of a group that does not touch the group's
//!    heart `H_g` (its leaflet ∪ wall ∪ LV; the wall group: wall ∪ LV; the other leaflets
//!    are left out so that calcification on neighbouring cusps is never bridged),
//!    voxelised on the coarse grid (exact inside test, [`calcmesh_mesh::voxelize`]).
//!    The component's *gap* `d_c` is the distance from its voxel centres to the nearest
//!    heart voxel centre; it touches when `d_c ≤ s` (it shares a face with a heart voxel,
//!    `s` the spacing; an edge or a corner can leave a fine voxel of blood in between),
//!    and its *bridge length* is the fewest voxel steps `L` with `L·s ≥ d_c`. The kernel
//!    `K_L` is sized to that gap: an ellipsoid reaching `L` voxels along the
//!    surface normal of the heart node nearest to the stamping voxel (semi-major
//!    `min(L + ½, kernel_semi_major)` voxel spacings, clipped to the `(2L+1)³` box;
//!    `L ≤ kernel_half_extent`, so the longest is the paper's 7×7×7) and
//!    `kernel_semi_minor` across it. Normals are quantised into 256 directions with one
//!    precomputed kernel each, and kernels are stamped on foreground voxels only. The
//!    filtered heart `Ĥ = H_g ∩ δ_K(c)`, grown by one voxel (3×3×3 cube) within `H_g`
//!    (a kernel tip reaches a single heart voxel, and a bridge one voxel wide would not
//!    survive the closing's erosion).
//! 3. **AdaptiveClose.** `C = φ_B(φ_K(c ∪ Ĥ))`: a closing with the same adaptive kernel
//!    (dilation stamps `K(x)` at each voxel `x`, the adjoint erosion tests `K(x)` at `x`,
//!    so the closing is extensive), then a closing with the 7-voxel 3×3×3 ball `B`. The
//!    component gains the voxels of `C` outside `H_g` that lie *between it and the
//!    tissue*, strictly closer than `d_c` both to the heart and to the component: the
//!    bridge across the gap and its fillet on the tissue, never growth away from the
//!    tissue, a cap over the component or a skirt wider than the gap. A component
//!    that touches, or that no kernel reaches (`L > kernel_half_extent`), is left as it
//!    is. Components are closed one at a time: a closing never fills the space between
//!    two nodules of a group, only that between a nodule and the tissue.
//! 4. **"While not satisfied".** Steps 2–3 repeat on the grown components until every
//!    one that a kernel can reach touches (`"attached"`), or a round adds nothing
//!    (`"converged"`), or [`PostprocessParams::max_iterations`] is reached. The report
//!    says which.
//! 5. **SubtractAndFilterSeg** on the fine grid: the coarse calcification is upsampled
//!    (each coarse voxel → its 3×3×3 fine voxels) and the fine heart voxelisation (wall,
//!    leaflets, LV) is subtracted. The *contact fill* then carries the contact down to the
//!    true tissue surface: a fine voxel is added when it is not tissue, shares a face
//!    with a tissue voxel, lies in a coarse voxel 26-adjacent to the group's coarse
//!    calcification and within [`PostprocessParams::contact_fill_voxels`] of its fine
//!    calcification — one fine layer on the tissue, at most that far from the input (the
//!    sub-voxel gap an image-resolution mask leaves where the tissue surface cuts a
//!    voxel). Then, in order: voxels farther than the background-mesh offset distance from
//!    the valve tissue are removed (they lie outside the region DMTet meshes); 26-connected
//!    islands below [`PostprocessParams::min_island_mm3`] are removed; components none of
//!    whose voxels is within [`PostprocessParams::max_heart_distance_mm`] of the valve
//!    tissue are removed. Distances are exact Euclidean distance transforms of the fine
//!    tissue mask.
//!
//! What it preserves: away from the tissue the output is the input upsampled (a
//! component that touches gains only the contact fill), so the truth at image resolution
//! comes out with about its own volume; what it changes: every component within a
//! kernel's reach of its heart touches it, node to node once meshed.
//!
//! Everything is deterministic (component numbering in raster order, sorted outputs)
//! and parallel (rayon) inside each step.

use crate::morphology::{
    close, dilate, dilate_adaptive, edt, erode_adaptive, foreground_indices, label_components, mask_where,
    AdaptiveKernels, StructuringElement,
};
use crate::parts::{valve_box, PartMap, PartsError, Role};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::topology::{boundary_surface, vertex_normals};
use calcmesh_mesh::vec3::{dot, principal_axes, sub};
use calcmesh_mesh::voxelize::voxelize_cells;
use calcmesh_mesh::{Affine, TriSurface, Volume, VolumeMesh};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Parameters of [`postprocess`]. Lengths in "voxels" are multiples of the mean image
/// voxel spacing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PostprocessParams {
    /// Refinement of the output grid. The paper uses 3 ("we tripled the segmentation
    /// resolution to make sure that we can capture the thin leaflet geometries").
    pub upsample: usize,
    /// Background-mesh offset distance in image voxel spacings (paper: 10). Voxels
    /// farther than this from the wall + leaflets are removed.
    pub offset_voxels: f64,
    /// Extra margin of the working box beyond the offset distance, voxel spacings.
    pub margin_voxels: f64,
    /// Longest bridge, voxels: the half extent of the largest adaptive kernel's box (3
    /// gives the paper's 7×7×7). A component whose voxel centres are all farther than
    /// this many spacings from its heart's is not closed.
    pub kernel_half_extent: i32,
    /// Largest semi-major axis of the adaptive ellipsoids (along the surface normal),
    /// voxels; the kernel of bridge length `L` has `min(L + ½, kernel_semi_major)`,
    /// clipped to its `(2L+1)³` box, so 3.5 with half extent 3 reaches 3 voxels along any
    /// normal within ≈ 30° of a grid axis.
    pub kernel_semi_major: f64,
    /// Semi-minor axes of the adaptive ellipsoid, voxels.
    pub kernel_semi_minor: f64,
    /// Number of quantised normal directions (one kernel each); "a few hundred".
    pub kernel_directions: usize,
    /// Radius (index units) of the second, isotropic closing: 1 gives the 7-voxel
    /// "spherical 3×3×3" element.
    pub sphere_radius: f64,
    /// Most FilterHeartSeg + AdaptiveClose rounds per group (0 skips the closing and the
    /// contact fill: only the fine-grid subtraction and filters run).
    pub max_iterations: usize,
    /// A component whose mean distance to the wall is smaller than its mean distance to
    /// the nearest leaflet by more than this (mm) joins the wall group.
    pub wall_group_margin_mm: f64,
    /// Reach (image voxels) of the contact fill on the fine grid (step 5 of the module
    /// docs): one fine layer on the tissue at most this far from the calcification. The
    /// tissue surface cuts a coarse voxel at most ½ voxel from its centre; the default,
    /// 0.67 (2 fine voxels at 3×), covers that with a spread of at most 2 fine voxels.
    pub contact_fill_voxels: f64,
    /// Islands of the fine result smaller than this volume (mm³) are removed. The
    /// default, 2 mm³, is about one 1.25 mm image voxel.
    pub min_island_mm3: f64,
    /// Components with no voxel within this distance (mm) of the valve tissue are
    /// removed.
    pub max_heart_distance_mm: f64,
    /// Remove the components of `y0` that lie wholly outside the root before the
    /// grouping (step 1 of the module docs); `false` keeps them (to study calcium beyond
    /// the root's wall, such as the mitral annulus's).
    pub remove_outside_root: bool,
}

impl Default for PostprocessParams {
    fn default() -> Self {
        PostprocessParams {
            upsample: 3,
            offset_voxels: 10.0,
            margin_voxels: 2.0,
            kernel_half_extent: 3,
            kernel_semi_major: 3.5,
            kernel_semi_minor: 1.5,
            kernel_directions: 256,
            sphere_radius: 1.0,
            max_iterations: 3,
            wall_group_margin_mm: 3.0,
            contact_fill_voxels: 0.67,
            min_island_mm3: 2.0,
            max_heart_distance_mm: 3.0,
            remove_outside_root: true,
        }
    }
}

/// Errors of [`postprocess`].
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum PostprocessError {
    /// The heart mesh's element sets do not name a wall and leaflets.
    #[error(transparent)]
    Parts(#[from] PartsError),
    /// A parameter is out of range.
    #[error("invalid post-processing parameter: {0}")]
    BadParams(String),
    /// The segmentation has no voxels.
    #[error("the segmentation is empty (dimensions {0:?}); give a label image with at least one voxel")]
    EmptyGrid([usize; 3]),
    /// The mask covers most of the valve's region: not a calcification segmentation
    /// (see [`crate::parts::MAX_CALCIUM_FRACTION`]).
    #[error("{0}")]
    NotASegmentation(String),
    /// The heart mesh does not overlap the segmentation's grid.
    #[error(
        "the heart mesh (bounding box {heart_min:?}–{heart_max:?} mm) does not overlap the segmentation grid \
         (voxel centres span {grid_min:?}–{grid_max:?} mm); check that both are in the same world frame \
         (RAS vs LPS) and units (mm)"
    )]
    HeartOutsideImage {
        /// Heart bounding box, min corner.
        heart_min: [f64; 3],
        /// Heart bounding box, max corner.
        heart_max: [f64; 3],
        /// Grid bounding box, min corner.
        grid_min: [f64; 3],
        /// Grid bounding box, max corner.
        grid_max: [f64; 3],
    },
}

/// One group of GroupSegByLeaflets: the components assigned to it and how its closing
/// loop ended.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct GroupReport {
    /// `"wall"`, `"leaflet 1"`, `"leaflet 2"` or `"leaflet 3"`.
    pub group: String,
    /// 26-connected components of `y0` assigned to the group.
    pub components: usize,
    /// Rounds of FilterHeartSeg + AdaptiveClose.
    pub iterations: usize,
    /// Why the loop stopped: `"empty"`, `"converged"`, `"attached"`, `"max_iterations"`.
    pub stop_reason: String,
}

/// Components removed by a filter, and their voxels on the fine grid.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Removed {
    /// Components removed.
    pub components: usize,
    /// Their voxels on the fine (y_ca2) grid.
    pub voxels: usize,
}

/// A box of voxel indices, `lo` inclusive, `hi` exclusive.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct IndexBox {
    /// First voxel index on each axis.
    pub lo: [usize; 3],
    /// One past the last voxel index on each axis.
    pub hi: [usize; 3],
}

/// What [`postprocess`] did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PostprocessReport {
    /// Foreground voxels of `y0`.
    pub input_voxels: usize,
    /// Of those, outside the working box (dropped; they are beyond the offset distance).
    pub outside_box_voxels: usize,
    /// 26-connected components of `y0` inside the box.
    pub input_components: usize,
    /// GroupSegByLeaflets and the closing loop, per group, in the order wall, leaflet 1,
    /// leaflet 2, leaflet 3.
    pub groups: [GroupReport; 4],
    /// Coarse voxels the closings added outside tissue.
    pub closing_added_voxels: usize,
    /// Fine voxels added by the contact fill.
    pub contact_fill_voxels: usize,
    /// Fine voxels removed as tissue.
    pub tissue_voxels_removed: usize,
    /// Fine voxels removed beyond the offset distance.
    pub outside_offset_voxels: usize,
    /// Islands removed for their volume (SubtractAndFilterSeg).
    pub small_islands_removed: Removed,
    /// Components removed for their distance to the heart.
    pub far_components_removed: Removed,
    /// Components of `y0` removed before the grouping because every voxel of them lies
    /// outside the root (module docs, step 1; their voxels counted on the fine grid:
    /// `upsample³` per image voxel).
    #[serde(default)]
    pub outside_root_removed: Removed,
    /// Foreground voxels of `y_ca2`.
    pub output_voxels: usize,
    /// 26-connected components of `y_ca2`.
    pub output_components: usize,
    /// Working box on the image grid: voxel indices `lo` (inclusive) to `hi` (exclusive).
    pub coarse_box: IndexBox,
    /// Dimensions of `y_ca2`.
    pub fine_dims: [usize; 3],
    /// Wall time, seconds.
    pub seconds: f64,
    /// Wall time of the sub-steps.
    pub steps: Vec<crate::report::Step>,
    /// Degraded-but-valid conditions worth a look.
    pub warnings: Vec<crate::report::Warning>,
}

/// The result of [`postprocess`].
#[derive(Clone, Debug)]
pub struct PostprocessOutput {
    /// Calcification mask on the `upsample`× grid of the image, cropped to the working
    /// box (its affine places it in the image's world frame).
    pub y_ca2: Volume<u8>,
    /// What happened.
    pub report: PostprocessReport,
}

/// Group index of the wall group in [`PostprocessReport`] arrays.
pub const WALL_GROUP: usize = 0;

/// Runs PostProcessCa2Seg (module docs) on the segmentation `y0` (nonzero =
/// calcification, on the image grid) against the heart mesh `heart`, whose parts are
/// found with `parts`.
pub fn postprocess(
    y0: &Volume<u8>,
    heart: &VolumeMesh,
    parts: &PartMap,
    params: &PostprocessParams,
) -> Result<PostprocessOutput, PostprocessError> {
    let t0 = Instant::now();
    let _span = tracing::info_span!("postprocess").entered();
    check_params(params)?;
    if y0.is_empty() {
        return Err(PostprocessError::EmptyGrid(y0.dims));
    }
    let mut report = PostprocessReport::default();
    let roles = parts.classify(heart)?.roles;
    crate::parts::check_calcium_fraction(y0, heart, &roles).map_err(PostprocessError::NotASegmentation)?;
    let mut t = Instant::now();

    // ---- heart geometry, working box
    let tissue = HeartGeometry::new(heart, &roles);
    let s_mean = y0.spacing().iter().sum::<f64>() / 3.0;
    let offset_mm = params.offset_voxels * s_mean;
    let margin = offset_mm + params.margin_voxels * s_mean;
    let (lo, hi) = working_box(y0, tissue.valve_box, margin)?;
    let (yc, inside_count) = crop_input(y0, lo, hi, margin, &mut report);
    let k = params.upsample;
    let fine_dims = yc.dims.map(|d| d * k);
    let fine_affine = yc.affine().refined(k);
    report.fine_dims = fine_dims;
    report.groups = std::array::from_fn(|g| GroupReport {
        group: if g == WALL_GROUP { "wall".into() } else { format!("leaflet {g}") },
        stop_reason: "empty".into(),
        ..Default::default()
    });
    step(&mut report, "setup", &mut t);
    if inside_count == 0 {
        report.seconds = t0.elapsed().as_secs_f64();
        return Ok(PostprocessOutput { y_ca2: Volume::filled(fine_dims, fine_affine, 0u8), report });
    }

    // ---- coarse voxelisation of each part
    let coarse = tissue.voxelize(heart, &roles, yc.dims, *yc.affine());
    step(&mut report, "voxelize_coarse", &mut t);

    // ---- GroupSegByLeaflets
    let groups = group_seg_by_leaflets(&yc, &tissue, params, &mut report);
    step(&mut report, "group", &mut t);

    // ---- FilterHeartSeg + AdaptiveClose, per group, until satisfied
    let (label, contact) = close_groups(&yc, &groups, &coarse, &tissue, params, s_mean, &mut report);
    step(&mut report, "close", &mut t);

    // ---- SubtractAndFilterSeg on the fine grid
    let fine_tissue = tissue.voxelize_fine(heart, &roles, fine_dims, fine_affine);
    step(&mut report, "voxelize_fine", &mut t);
    let mut flabel = upsample(&label, k, fine_affine);
    report.tissue_voxels_removed = subtract_tissue(&mut flabel, &fine_tissue.all);
    let fill = contact_fill(
        &flabel,
        &upsample(&contact, k, fine_affine),
        &fine_tissue.all,
        params.contact_fill_voxels * k as f64,
    );
    report.contact_fill_voxels = fill.len();
    for (n, g) in fill {
        flabel.data[n] = g;
    }
    let mut y = flabel.map(|v| (v != 0) as u8);
    step(&mut report, "subtract", &mut t);
    let dist = edt(&fine_tissue.valve, fine_affine.spacing());
    step(&mut report, "distance", &mut t);
    report.outside_offset_voxels = remove_beyond(&mut y, &dist, offset_mm);
    filter_components(&mut y, &dist, fine_affine.determinant().abs(), params, &mut report);
    step(&mut report, "filter", &mut t);
    report.seconds = t0.elapsed().as_secs_f64();
    tracing::info!(
        input = report.input_voxels,
        output = report.output_voxels,
        components = report.output_components,
        seconds = report.seconds,
        "post-processed the segmentation"
    );
    Ok(PostprocessOutput { y_ca2: y, report })
}

/// The working box on `y0`'s grid: the valve's bounding box `valve_box` grown by
/// `margin` mm; an error when the heart does not overlap the grid.
fn working_box(
    y0: &Volume<u8>,
    valve_box: ([f64; 3], [f64; 3]),
    margin: f64,
) -> Result<([usize; 3], [usize; 3]), PostprocessError> {
    let (hmin, hmax) = valve_box;
    let (lo, hi) = y0.index_box(hmin, hmax, margin);
    if (0..3).any(|a| lo[a] >= hi[a]) {
        let g1 = y0.voxel_to_world(y0.dims.map(|d| d as f64 - 1.0));
        let g0 = y0.voxel_to_world([0.0; 3]);
        return Err(PostprocessError::HeartOutsideImage {
            heart_min: hmin,
            heart_max: hmax,
            grid_min: [0, 1, 2].map(|a| g0[a].min(g1[a])),
            grid_max: [0, 1, 2].map(|a| g0[a].max(g1[a])),
        });
    }
    Ok((lo, hi))
}

/// `y0` cropped to the working box as a 0/1 mask, and its foreground voxel count; the
/// box, the input count and the voxels dropped outside the box go to `report`.
fn crop_input(
    y0: &Volume<u8>,
    lo: [usize; 3],
    hi: [usize; 3],
    margin: f64,
    report: &mut PostprocessReport,
) -> (Volume<u8>, usize) {
    report.coarse_box = IndexBox { lo, hi };
    let yc = y0.crop(lo, hi).map(|v| (v != 0) as u8);
    report.input_voxels = y0.data.par_iter().filter(|&&v| v != 0).count();
    let inside_count = yc.data.iter().filter(|&&v| v != 0).count();
    report.outside_box_voxels = report.input_voxels - inside_count;
    if report.outside_box_voxels > 0 {
        report.warnings.push(crate::report::Warning {
            stage: "postprocess".into(),
            code: "outside_working_box".into(),
            message: format!(
                "{} segmentation voxels lie outside the working box (farther than {:.1} mm from the valve's \
                 bounding box) and were dropped",
                report.outside_box_voxels, margin
            ),
        });
    }
    (yc, inside_count)
}

/// GroupSegByLeaflets: the input mask of each group (wall, leaflets 1–3), with the
/// component counts in `report`.
fn group_seg_by_leaflets(
    yc: &Volume<u8>,
    tissue: &HeartGeometry,
    params: &PostprocessParams,
    report: &mut PostprocessReport,
) -> Vec<Volume<u8>> {
    let comps = label_components(yc);
    report.input_components = comps.count();
    let mut members: Vec<Vec<[f64; 3]>> = vec![Vec::new(); comps.count()];
    for (n, &l) in comps.labels.iter().enumerate() {
        if l != 0 {
            members[l as usize - 1].push(yc.voxel_to_world(yc.ijk(n).map(|x| x as f64)));
        }
    }
    let outside: Vec<bool> = members
        .par_iter()
        .map(|pts| params.remove_outside_root && pts.iter().all(|&p| tissue.outside_root(p)))
        .collect();
    let group_of = group_components(&members, tissue, params);
    let mut groups: Vec<Volume<u8>> = (0..4).map(|_| Volume::filled(yc.dims, *yc.affine(), 0u8)).collect();
    for (n, &l) in comps.labels.iter().enumerate() {
        if l != 0 && !outside[l as usize - 1] {
            groups[group_of[l as usize - 1]].data[n] = 1;
        }
    }
    let fine_per_voxel = params.upsample.pow(3);
    for (c, g) in group_of.iter().enumerate() {
        if outside[c] {
            report.outside_root_removed.components += 1;
            report.outside_root_removed.voxels += members[c].len() * fine_per_voxel;
        } else {
            report.groups[*g].components += 1;
        }
    }
    let removed = report.outside_root_removed;
    if removed.components > 0 {
        report.warnings.push(crate::report::Warning {
            stage: "postprocess".into(),
            code: "outside_root".into(),
            message: format!(
                "{} segmentation component(s) ({} image voxels) lie wholly outside the aortic root's wall and \
                 the LV ring and were removed; set [postprocess] remove_outside_root = false to keep them",
                removed.components,
                removed.voxels / fine_per_voxel
            ),
        });
    }
    groups
}

/// FilterHeartSeg + AdaptiveClose for every non-empty group: the coarse label map (group
/// + 1 per voxel, 0 for none) and the contact candidates' group bits outside it.
fn close_groups(
    yc: &Volume<u8>,
    groups: &[Volume<u8>],
    coarse: &PartMasks,
    tissue: &HeartGeometry,
    params: &PostprocessParams,
    s_mean: f64,
    report: &mut PostprocessReport,
) -> (Volume<u8>, Volume<u8>) {
    let kernels = BridgeKernels::new(params, s_mean, yc.affine().linear());
    let ball = StructuringElement::ball(params.sphere_radius);
    // owner bits per coarse voxel (bit g: group g's input or closing result) and the
    // contact candidates' bits
    let mut owners = Volume::filled(yc.dims, *yc.affine(), 0u8);
    let mut contact = Volume::filled(yc.dims, *yc.affine(), 0u8);
    let mut closed: Vec<Option<Volume<u8>>> = vec![None; 4];
    for g in 0..4 {
        if report.groups[g].components == 0 {
            continue;
        }
        let heart_g = coarse.group_heart(g);
        let dirs = NormalField::new(tissue, g, kernels.directions(), yc);
        let out = close_group(&groups[g], &heart_g, &dirs, &kernels, &ball, params, s_mean);
        report.groups[g].iterations = out.iterations;
        report.groups[g].stop_reason = out.stop.to_string();
        for n in 0..owners.len() {
            owners.data[n] |= out.calc.data[n] << g;
            contact.data[n] |= out.contact.data[n] << g;
        }
        closed[g] = Some(out.calc);
    }
    let label = separate_groups(yc, &closed, groups, &owners, report);
    for n in 0..contact.len() {
        if label.data[n] != 0 {
            contact.data[n] = 0;
        }
    }
    (label, contact)
}

/// The label map of the closed groups, which never merge: a voxel the closing added to
/// group g is dropped when it is, or is 26-adjacent to, a voxel of another group (both
/// sides of a conflict yield, so at least one empty voxel stays between different
/// groups). Counts the voxels the closings added in `report`.
fn separate_groups(
    yc: &Volume<u8>,
    closed: &[Option<Volume<u8>>],
    groups: &[Volume<u8>],
    owners: &Volume<u8>,
    report: &mut PostprocessReport,
) -> Volume<u8> {
    let mut label = Volume::filled(yc.dims, *yc.affine(), 0u8);
    for (g, c) in closed.iter().enumerate() {
        let Some(c) = c else { continue };
        let dropped: Vec<bool> = (0..c.len())
            .into_par_iter()
            .map(|n| c.data[n] != 0 && groups[g].data[n] == 0 && other_group_near(owners, n, g, 1))
            .collect();
        for n in 0..c.len() {
            if c.data[n] != 0 && !dropped[n] {
                label.data[n] = g as u8 + 1;
                if groups[g].data[n] == 0 {
                    report.closing_added_voxels += 1;
                }
            }
        }
    }
    label
}

/// Clears the tissue voxels of the fine label map; returns how many were labelled.
fn subtract_tissue(flabel: &mut Volume<u8>, tissue: &Volume<u8>) -> usize {
    flabel
        .data
        .par_iter_mut()
        .zip(tissue.data.par_iter())
        .map(|(v, &h)| {
            let r = (*v != 0 && h != 0) as usize;
            if h != 0 {
                *v = 0;
            }
            r
        })
        .sum()
}

/// Clears the voxels of `y` farther than `offset_mm` from the valve tissue (`dist`);
/// returns how many.
fn remove_beyond(y: &mut Volume<u8>, dist: &[f64], offset_mm: f64) -> usize {
    let mut outside = 0usize;
    for (v, &d) in y.data.iter_mut().zip(dist) {
        if *v != 0 && d > offset_mm {
            *v = 0;
            outside += 1;
        }
    }
    outside
}

/// Removes the islands below `min_island_mm3` and the components with no voxel within
/// `max_heart_distance_mm` of the valve tissue (`dist`) from `y`; the removals and what
/// is left go to `report`.
fn filter_components(
    y: &mut Volume<u8>,
    dist: &[f64],
    fine_voxel_mm3: f64,
    params: &PostprocessParams,
    report: &mut PostprocessReport,
) {
    let fc = label_components(y);
    let mut min_dist = vec![f64::INFINITY; fc.count()];
    for (n, &l) in fc.labels.iter().enumerate() {
        if l != 0 {
            let m = &mut min_dist[l as usize - 1];
            *m = m.min(dist[n]);
        }
    }
    let mut drop = vec![false; fc.count()];
    for c in 0..fc.count() {
        let size = fc.sizes[c] as usize;
        if (size as f64) * fine_voxel_mm3 < params.min_island_mm3 {
            drop[c] = true;
            report.small_islands_removed.components += 1;
            report.small_islands_removed.voxels += size;
        } else if min_dist[c] > params.max_heart_distance_mm {
            drop[c] = true;
            report.far_components_removed.components += 1;
            report.far_components_removed.voxels += size;
        }
    }
    for (v, &l) in y.data.iter_mut().zip(&fc.labels) {
        if l != 0 && drop[l as usize - 1] {
            *v = 0;
        }
    }
    report.output_voxels = y.data.iter().filter(|&&v| v != 0).count();
    report.output_components = drop.iter().filter(|d| !**d).count();
}

fn step(report: &mut PostprocessReport, name: &str, t: &mut Instant) {
    report.steps.push(crate::report::Step { name: name.to_string(), seconds: t.elapsed().as_secs_f64() });
    *t = Instant::now();
}

impl PostprocessParams {
    /// Checks every parameter's range (what [`postprocess`] checks first), so a caller
    /// can refuse a bad configuration before any work.
    pub fn validate(&self) -> Result<(), PostprocessError> {
        check_params(self)
    }
}

fn check_params(p: &PostprocessParams) -> Result<(), PostprocessError> {
    let bad = |m: String| Err(PostprocessError::BadParams(m));
    if p.upsample == 0 || p.upsample > 8 {
        return bad(format!("upsample = {} (use 1–8; the paper uses 3)", p.upsample));
    }
    if !(1..=7).contains(&p.kernel_half_extent) {
        return bad(format!("kernel_half_extent = {} (use 1–7; 3 gives 7×7×7)", p.kernel_half_extent));
    }
    if p.kernel_directions == 0 || p.kernel_directions > 4096 {
        return bad(format!("kernel_directions = {} (use 1–4096)", p.kernel_directions));
    }
    let pos = [
        ("offset_voxels", p.offset_voxels),
        ("kernel_semi_major", p.kernel_semi_major),
        ("kernel_semi_minor", p.kernel_semi_minor),
    ];
    for (name, v) in pos {
        if !(v.is_finite() && v > 0.0) {
            return bad(format!("{name} = {v} (must be a positive number)"));
        }
    }
    let nonneg = [
        ("margin_voxels", p.margin_voxels),
        ("sphere_radius", p.sphere_radius),
        ("wall_group_margin_mm", p.wall_group_margin_mm),
        ("contact_fill_voxels", p.contact_fill_voxels),
        ("min_island_mm3", p.min_island_mm3),
        ("max_heart_distance_mm", p.max_heart_distance_mm),
    ];
    for (name, v) in nonneg {
        if !(v.is_finite() && v >= 0.0) {
            return bad(format!("{name} = {v} (must be a non-negative number)"));
        }
    }
    if p.sphere_radius > 5.0 {
        return bad(format!("sphere_radius = {} (use at most 5)", p.sphere_radius));
    }
    use crate::params::{at_most, in_range};
    (|| {
        at_most("max_iterations", p.max_iterations, 100)?;
        in_range("offset_voxels", p.offset_voxels, 0.0, 50.0)?;
        in_range("margin_voxels", p.margin_voxels, 0.0, 100.0)
    })()
    .map_err(PostprocessError::BadParams)
}

/// Surfaces, search structures and cell selections of the heart parts.
struct HeartGeometry {
    /// Boundary surfaces: wall, leaflets 1–3, LV.
    surfaces: [TriSurface; 5],
    /// BVHs of the same.
    bvh: Vec<TriangleBvh>,
    /// Bounding box of the wall + leaflet nodes.
    valve_box: ([f64; 3], [f64; 3]),
    /// The root's axis, from the leaflets; `None` without leaflet nodes.
    axis: Option<RootAxis>,
}

/// The root's long axis: a point and a unit direction.
#[derive(Clone, Copy, Debug)]
struct RootAxis {
    centre: [f64; 3],
    dir: [f64; 3],
}

impl RootAxis {
    /// Through the centroid of `points` (the leaflets' nodes), along their direction of
    /// least variance (a valve's cusps spread over its plane); `None` for fewer than 4.
    fn of_leaflets(points: &[[f64; 3]]) -> Option<RootAxis> {
        if points.len() < 4 {
            return None;
        }
        let (centre, vecs) = principal_axes(points);
        let dir = vecs[0];
        (dot(dir, dir) > 0.5 && dir.iter().all(|v| v.is_finite())).then_some(RootAxis { centre, dir })
    }

    /// The point of the axis nearest `p`.
    fn foot(&self, p: [f64; 3]) -> [f64; 3] {
        let t = dot(sub(p, self.centre), self.dir);
        [0, 1, 2].map(|a| self.centre[a] + t * self.dir[a])
    }
}

/// Part slot of a role: 0 wall, 1–3 leaflets, 4 LV.
fn slot(r: Role) -> Option<usize> {
    match r {
        Role::Wall => Some(0),
        Role::Leaflet(i) if i < 3 => Some(1 + i as usize),
        Role::Lv => Some(4),
        _ => None,
    }
}

/// Coarse masks of each part.
struct PartMasks {
    parts: Vec<Volume<u8>>,
}

impl PartMasks {
    /// The heart of group `g`: wall ∪ LV, plus leaflet `g` for `g ≥ 1`.
    fn group_heart(&self, g: usize) -> Volume<u8> {
        let mut h = self.parts[0].clone();
        let mut add = |m: &Volume<u8>| {
            for (a, &b) in h.data.iter_mut().zip(&m.data) {
                *a |= b;
            }
        };
        add(&self.parts[4]);
        if g >= 1 {
            add(&self.parts[g]);
        }
        h
    }
}

/// Fine masks: all tissue (subtracted) and valve tissue (distances).
struct FineTissue {
    all: Volume<u8>,
    valve: Volume<u8>,
}

impl HeartGeometry {
    fn new(heart: &VolumeMesh, roles: &[Role]) -> HeartGeometry {
        let surfaces: Vec<TriSurface> = (0..5)
            .into_par_iter()
            .map(|s| boundary_surface(heart, |c| roles.get(c).and_then(|&r| slot(r)) == Some(s)))
            .collect();
        let surfaces: [TriSurface; 5] = surfaces.try_into().expect("one surface per slot");
        let bvh = surfaces.par_iter().map(TriangleBvh::new).collect();
        let leaflet_nodes: Vec<[f64; 3]> = surfaces[1..4].iter().flat_map(used_vertices).collect();
        let axis = RootAxis::of_leaflets(&leaflet_nodes);
        HeartGeometry { surfaces, bvh, valve_box: valve_box(heart, roles), axis }
    }

    /// Crossings of the segment `pq` with the wall's and the LV's boundaries together;
    /// `None` when it grazes either.
    fn crossings(&self, p: [f64; 3], q: [f64; 3]) -> Option<usize> {
        Some(self.bvh[0].segment_crossings(p, q)? + self.bvh[4].segment_crossings(p, q)?)
    }

    /// Whether `p` lies outside the root (module docs, step 1): the axis runs in the
    /// lumen from the leaflets' centroid to `p`'s foot (no crossing), and the segment from
    /// `p` to that foot crosses the wall and LV boundaries an even, non-zero number of times.
    fn outside_root(&self, p: [f64; 3]) -> bool {
        let Some(axis) = self.axis else { return false };
        let a = axis.foot(p);
        self.crossings(axis.centre, a) == Some(0) && self.crossings(p, a).is_some_and(|n| n > 0 && n % 2 == 0)
    }

    fn voxelize(&self, heart: &VolumeMesh, roles: &[Role], dims: [usize; 3], affine: Affine) -> PartMasks {
        let parts = (0..5)
            .into_par_iter()
            .map(|s| voxelize_cells(heart, |c| roles.get(c).and_then(|&r| slot(r)) == Some(s), dims, affine))
            .collect();
        PartMasks { parts }
    }

    fn voxelize_fine(&self, heart: &VolumeMesh, roles: &[Role], dims: [usize; 3], affine: Affine) -> FineTissue {
        let (valve, lv) = rayon::join(
            || voxelize_cells(heart, |c| matches!(roles.get(c).and_then(|&r| slot(r)), Some(0..=3)), dims, affine),
            || voxelize_cells(heart, |c| roles.get(c).and_then(|&r| slot(r)) == Some(4), dims, affine),
        );
        let mut all = valve.clone();
        all.data.par_iter_mut().zip(lv.data.par_iter()).for_each(|(a, &b)| *a |= b);
        FineTissue { all, valve }
    }
}

/// GroupSegByLeaflets: the group (0 wall, 1–3 leaflets) of each component, given its
/// voxel centres (world mm).
fn group_components(members: &[Vec<[f64; 3]>], tissue: &HeartGeometry, params: &PostprocessParams) -> Vec<usize> {
    members
        .par_iter()
        .map(|pts| {
            let mean_to = |b: &TriangleBvh| -> f64 {
                if b.num_triangles() == 0 {
                    return f64::INFINITY;
                }
                pts.iter().map(|&p| b.distance(p)).sum::<f64>() / pts.len() as f64
            };
            let one_sided: [f64; 3] = std::array::from_fn(|i| mean_to(&tissue.bvh[1 + i]));
            let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(pts).expect("finite voxel centres");
            let chamfer: [f64; 3] = std::array::from_fn(|i| {
                let verts = used_vertices(&tissue.surfaces[1 + i]);
                if verts.is_empty() {
                    return f64::INFINITY;
                }
                let back = verts
                    .iter()
                    .map(|q| tree.query(q).nearest_one::<SquaredEuclidean<f64>>().execute().distance.sqrt())
                    .sum::<f64>()
                    / verts.len() as f64;
                0.5 * (one_sided[i] + back)
            });
            let nearest_leaflet = one_sided.iter().copied().fold(f64::INFINITY, f64::min);
            let wall = mean_to(&tissue.bvh[0]);
            if nearest_leaflet - wall > params.wall_group_margin_mm {
                return WALL_GROUP;
            }
            let mut best = 0;
            for i in 1..3 {
                if chamfer[i] < chamfer[best] {
                    best = i;
                }
            }
            1 + best
        })
        .collect()
}

/// Vertices referenced by a surface's triangles (the part's surface nodes).
fn used_vertices(s: &TriSurface) -> Vec<[f64; 3]> {
    let mut used = vec![false; s.vertices.len()];
    for t in &s.triangles {
        for &v in t {
            if let Some(u) = used.get_mut(v as usize) {
                *u = true;
            }
        }
    }
    s.vertices.iter().zip(&used).filter(|(_, &u)| u).map(|(p, _)| *p).collect()
}

/// Kernel direction per coarse voxel from the normal of the nearest heart node of a
/// group's heart (computed lazily, only where a kernel is stamped or tested).
struct NormalField<'a> {
    tree: Option<ImmutableKdTree<f64, 3>>,
    dirs_of_point: Vec<u16>,
    grid: &'a Volume<u8>,
}

impl<'a> NormalField<'a> {
    fn new(tissue: &HeartGeometry, g: usize, kernels: &AdaptiveKernels, grid: &'a Volume<u8>) -> NormalField<'a> {
        let mut slots = vec![0usize, 4];
        if g >= 1 {
            slots.push(g);
        }
        let mut pts = Vec::new();
        let mut dirs = Vec::new();
        for s in slots {
            let surf = &tissue.surfaces[s];
            let normals = vertex_normals(surf);
            let mut used = vec![false; surf.vertices.len()];
            for t in &surf.triangles {
                for &v in t {
                    if let Some(u) = used.get_mut(v as usize) {
                        *u = true;
                    }
                }
            }
            for (v, p) in surf.vertices.iter().enumerate() {
                if used[v] {
                    pts.push(*p);
                    dirs.push(kernels.quantise(normals[v]));
                }
            }
        }
        let tree = (!pts.is_empty()).then(|| ImmutableKdTree::new_from_slice(&pts).expect("finite heart nodes"));
        NormalField { tree, dirs_of_point: dirs, grid }
    }

    /// Fills `dir[n]` for the given voxels where still unset (`u16::MAX`).
    fn ensure(&self, dir: &mut [u16], voxels: &[usize]) {
        let Some(tree) = &self.tree else {
            for &n in voxels {
                if dir[n] == u16::MAX {
                    dir[n] = 0;
                }
            }
            return;
        };
        let todo: Vec<usize> = voxels.iter().copied().filter(|&n| dir[n] == u16::MAX).collect();
        let found: Vec<u16> = todo
            .par_iter()
            .map(|&n| {
                let p = self.grid.voxel_to_world(self.grid.ijk(n).map(|x| x as f64));
                let r = tree.query(&p).nearest_one::<SquaredEuclidean<f64>>().execute();
                self.dirs_of_point[r.item as usize]
            })
            .collect();
        for (n, d) in todo.into_iter().zip(found) {
            dir[n] = d;
        }
    }
}

struct GroupClosing {
    calc: Volume<u8>,
    contact: Volume<u8>,
    iterations: usize,
    stop: &'static str,
}

/// The adaptive kernels of every bridge length `L = 1..=h` (`h` the half extent): kernel
/// `L` reaches `L` voxels along the normal (semi-major `min(L + ½, kernel_semi_major)`
/// voxels, clipped to the `(2L+1)³` box) and `kernel_semi_minor` across it.
struct BridgeKernels {
    by_length: Vec<AdaptiveKernels>,
}

impl BridgeKernels {
    fn new(params: &PostprocessParams, s_mean: f64, linear: [[f64; 3]; 3]) -> BridgeKernels {
        let by_length = (1..=params.kernel_half_extent)
            .map(|l| {
                let major = (l as f64 + 0.5).min(params.kernel_semi_major);
                let minor = params.kernel_semi_minor.min(major);
                AdaptiveKernels::new(params.kernel_directions, major * s_mean, minor * s_mean, linear, l)
            })
            .collect();
        BridgeKernels { by_length }
    }

    /// The longest bridge, voxels.
    fn max_length(&self) -> usize {
        self.by_length.len()
    }

    fn get(&self, length: usize) -> &AdaptiveKernels {
        &self.by_length[length - 1]
    }

    /// Any of them: they share the quantised directions.
    fn directions(&self) -> &AdaptiveKernels {
        &self.by_length[0]
    }
}

/// The bridge length (voxels) a component at distance `gap` (mm, voxel centre to heart
/// voxel centre) from its heart needs: 0 when it touches (`gap ≤ touch`: a shared face),
/// else the fewest voxel steps `L` with `L·s ≥ gap`, so that the kernel stamped on the
/// component reaches the heart voxel (FilterHeartSeg finds it) and the closing spans the
/// gap between them.
fn bridge_length(gap: f64, touch: f64, s: f64) -> usize {
    if gap <= touch {
        0
    } else {
        (gap / s - 1e-9).ceil().max(1.0) as usize
    }
}

/// One component of a group and what it needs.
struct Needs {
    voxels: Vec<usize>,
    gap: f64,
    length: usize,
}

/// The components of `y` with their distance to the heart (`heart_dist`) and bridge
/// length.
fn component_needs(y: &Volume<u8>, heart_dist: &[f64], touch: f64, s: f64) -> Vec<Needs> {
    let c = label_components(y);
    let mut out: Vec<Needs> =
        (0..c.count()).map(|_| Needs { voxels: Vec::new(), gap: f64::INFINITY, length: 0 }).collect();
    for (n, &l) in c.labels.iter().enumerate() {
        if l != 0 {
            let e = &mut out[l as usize - 1];
            e.voxels.push(n);
            e.gap = e.gap.min(heart_dist[n]);
        }
    }
    for e in &mut out {
        e.length = bridge_length(e.gap, touch, s);
    }
    out
}

/// FilterHeartSeg + AdaptiveClose until satisfied, for one group (module docs, steps
/// 2–4): every component that does not touch the group's heart but can reach it gets a
/// closing with the kernel sized to its own gap, and keeps only what that closing adds
/// between it and the tissue.
#[allow(clippy::too_many_arguments)]
fn close_group(
    input: &Volume<u8>,
    heart_g: &Volume<u8>,
    field: &NormalField,
    kernels: &BridgeKernels,
    ball: &StructuringElement,
    params: &PostprocessParams,
    s_mean: f64,
) -> GroupClosing {
    let mut dir = vec![u16::MAX; input.len()];
    let mut y = input.clone();
    let heart_dist = edt(heart_g, input.spacing());
    // touching is sharing a face: a voxel meeting the heart only at an edge or a corner
    // may be a fine voxel or more from the tissue surface, too far for the contact fill
    let touch = input.spacing().iter().copied().fold(0.0, f64::max) + 1e-9;
    let mut stop = "attached";
    let mut iterations = 0;
    for round in 0..params.max_iterations {
        let needs = component_needs(&y, &heart_dist, touch, s_mean);
        let open: Vec<&Needs> = needs.iter().filter(|e| (1..=kernels.max_length()).contains(&e.length)).collect();
        if open.is_empty() {
            stop = "attached";
            break;
        }
        iterations += 1;
        let added: Vec<Vec<usize>> =
            open.iter().map(|e| bridge(e, &y, heart_g, &heart_dist, field, kernels, ball, &mut dir)).collect();
        let mut changed = false;
        for n in added.into_iter().flatten() {
            changed |= y.data[n] == 0;
            y.data[n] = 1;
        }
        if !changed {
            stop = "converged";
            break;
        }
        if round + 1 == params.max_iterations {
            stop = "max_iterations";
        }
    }
    // no closing at all (max_iterations 0): no contact fill either
    let contact =
        if params.max_iterations == 0 { Volume::filled(y.dims, *y.affine(), 0u8) } else { contact_candidates(&y) };
    GroupClosing { calc: y, contact, iterations, stop }
}

/// The voxels the closing of one component `e` adds (FilterHeartSeg + AdaptiveClose with
/// the kernel of its bridge length): those of `φ_B(φ_K(y_c ∪ Ĥ))` outside the heart and
/// outside `y` that lie between the component and the tissue — strictly closer than the
/// gap `e.gap` both to the heart and to the component — so the closing fills the gap and
/// never grows the calcification away from the tissue or along it beyond the gap's
/// width. `dir` caches the kernel direction per voxel.
#[allow(clippy::too_many_arguments)]
fn bridge(
    e: &Needs,
    y: &Volume<u8>,
    heart_g: &Volume<u8>,
    heart_dist: &[f64],
    field: &NormalField,
    kernels: &BridgeKernels,
    ball: &StructuringElement,
    dir: &mut [u16],
) -> Vec<usize> {
    let k = kernels.get(e.length);
    let mut yc = Volume::filled(y.dims, *y.affine(), 0u8);
    for &n in &e.voxels {
        yc.data[n] = 1;
    }
    // FilterHeartSeg: the heart voxels the dilated component reaches, grown by one voxel
    // within the heart (a kernel tip reaches a single heart voxel; a bridge one voxel
    // wide would not survive the erosion)
    field.ensure(dir, &e.voxels);
    let reached = dilate_adaptive(&yc, k, dir, None);
    let h_f = mask_where(y.dims, *y.affine(), |n| reached.data[n] != 0 && heart_g.data[n] != 0);
    let grown = dilate(&h_f, &StructuringElement::cube(1), None);
    let mut u = yc.clone();
    for n in foreground_indices(&grown) {
        if heart_g.data[n] != 0 {
            u.data[n] = 1;
        }
    }
    // AdaptiveClose
    field.ensure(dir, &foreground_indices(&u));
    let d = dilate_adaptive(&u, k, dir, None);
    field.ensure(dir, &foreground_indices(&d));
    let c1 = erode_adaptive(&d, k, dir, None);
    let c2 = close(&c1, ball, None);
    let limit = e.gap - 1e-9;
    let centre = |n: usize| y.voxel_to_world(y.ijk(n).map(|x| x as f64));
    let own: Vec<[f64; 3]> = e.voxels.iter().map(|&n| centre(n)).collect();
    let near_component = |n: usize| {
        let p = centre(n);
        own.iter().any(|q| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>() < limit * limit)
    };
    foreground_indices(&c2)
        .into_par_iter()
        .filter(|&n| heart_g.data[n] == 0 && y.data[n] == 0 && heart_dist[n] < limit && near_component(n))
        .collect()
}

/// The contact candidates of a group: the coarse voxels 26-adjacent to its calcification
/// `y` (step 5 fills the part of them that lies on the tissue).
fn contact_candidates(y: &Volume<u8>) -> Volume<u8> {
    let near = dilate(y, &StructuringElement::cube(1), None);
    mask_where(y.dims, *y.affine(), |n| near.data[n] != 0 && y.data[n] == 0)
}

/// Nearest-neighbour upsampling by `k`: fine voxel `f` takes coarse voxel `f / k`.
fn upsample(coarse: &Volume<u8>, k: usize, fine_affine: Affine) -> Volume<u8> {
    let dims = coarse.dims.map(|d| d * k);
    Volume::from_fn(dims, fine_affine, |i, j, l| coarse.get(i / k, j / k, l / k))
}

/// True when a voxel within Chebyshev distance `r` of voxel `n` (itself included) is
/// owned by a group other than `g` (bit masks in `owners`).
fn other_group_near(owners: &Volume<u8>, n: usize, g: usize, r: i64) -> bool {
    let p = owners.ijk(n).map(|x| x as i64);
    let others = !(1u8 << g);
    for dk in -r..=r {
        for dj in -r..=r {
            for di in -r..=r {
                if let Some(o) = owners.get_checked(p[0] + di, p[1] + dj, p[2] + dk) {
                    if o & others != 0 {
                        return true;
                    }
                }
            }
        }
    }
    false
}

/// Offsets of the six face neighbours of a voxel.
const FACE_NEIGHBOURS: [[i64; 3]; 6] = [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]];

/// The contact fill on the fine grid: fine voxels of the contact candidates (bit g of
/// `candidates`: a coarse voxel next to group g's calcification) that are not tissue, not
/// yet calcification, share a face with a tissue voxel, and lie within `radius` (fine
/// index units) of group g's fine calcification (`label` = g + 1). Returns `(voxel, g +
/// 1)`, ascending; a fill voxel 26-adjacent to another group's voxel or fill is left out,
/// so groups stay apart.
fn contact_fill(label: &Volume<u8>, candidates: &Volume<u8>, tissue: &Volume<u8>, radius: f64) -> Vec<(usize, u8)> {
    let ball = StructuringElement::ball(radius);
    let found: Vec<(usize, u8)> = foreground_indices(candidates)
        .into_par_iter()
        .filter_map(|n| {
            if tissue.data[n] != 0 || label.data[n] != 0 {
                return None;
            }
            let p = label.ijk(n).map(|x| x as i64);
            let on_tissue = FACE_NEIGHBOURS
                .iter()
                .any(|o| tissue.get_checked(p[0] + o[0], p[1] + o[1], p[2] + o[2]).is_some_and(|t| t != 0));
            if !on_tissue {
                return None;
            }
            let bits = candidates.data[n];
            (0..4u8).filter(|g| bits & (1 << g) != 0).find_map(|g| {
                let near = ball.offsets().iter().any(|o| {
                    label.get_checked(p[0] + o[0] as i64, p[1] + o[1] as i64, p[2] + o[2] as i64) == Some(g + 1)
                });
                near.then_some((n, g + 1))
            })
        })
        .collect();
    // owners on the fine grid: calcification and fill, as group bits
    let mut owners = label.map(|v| if v == 0 { 0u8 } else { 1u8 << (v - 1) });
    for &(n, g) in &found {
        owners.data[n] |= 1 << (g - 1);
    }
    found.into_par_iter().filter(|&(n, g)| !other_group_near(&owners, n, g as usize - 1, 1)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_params_are_valid_and_bad_ones_are_named() {
        assert!(check_params(&PostprocessParams::default()).is_ok());
        let p = PostprocessParams { min_island_mm3: f64::NAN, ..Default::default() };
        let e = check_params(&p).unwrap_err().to_string();
        assert!(e.contains("min_island_mm3"), "{e}");
        let p = PostprocessParams { upsample: 0, ..Default::default() };
        assert!(check_params(&p).is_err());
    }

    #[test]
    fn upsampling_by_three_nests_fine_voxels_in_their_coarse_voxel() {
        let c =
            Volume::from_fn([4, 3, 2], Affine::scaling([1.5, 1.5, 1.5]), |i, j, k| (i == 1 && j == 2 && k == 0) as u8);
        let f = upsample(&c, 3, c.affine().refined(3));
        assert_eq!(f.data.iter().filter(|&&v| v != 0).count(), 27);
        // fine voxel 3c+1 has the coarse centre
        let w = f.voxel_to_world([4.0, 7.0, 1.0]);
        assert_eq!(c.sample_nearest(w), Some(1));
        assert_eq!(f.get(4, 7, 1), 1);
        assert_eq!(f.get(6, 7, 1), 0);
    }

    #[test]
    fn the_bridge_length_is_the_fewest_steps_that_make_a_component_touch() {
        let s = 1.25;
        let touch = s + 1e-9;
        // overlapping or sharing a face: no bridge
        for d in [0.0, s] {
            assert_eq!(bridge_length(d, touch, s), 0, "gap {d}");
        }
        // meeting at an edge or a corner: the kernel must reach the heart voxel, 2 steps
        assert_eq!(bridge_length(2f64.sqrt() * s, touch, s), 2);
        assert_eq!(bridge_length(3f64.sqrt() * s, touch, s), 2);
        // one empty voxel between (centres 2 apart, or a knight's move): the kernel must
        // reach the heart voxel, 2 (3) steps away
        assert_eq!(bridge_length(2.0 * s, touch, s), 2);
        assert_eq!(bridge_length(5f64.sqrt() * s, touch, s), 3);
        // two empty voxels: three steps, the paper's 7×7×7 kernel; three: out of its reach
        assert_eq!(bridge_length(3.0 * s, touch, s), 3);
        assert_eq!(bridge_length(4.0 * s, touch, s), 4);
    }

    #[test]
    fn bridge_kernels_reach_their_length_along_the_normal_and_no_further() {
        let p = PostprocessParams::default();
        let k = BridgeKernels::new(&p, 1.25, Affine::scaling([1.25; 3]).linear());
        assert_eq!(k.max_length(), 3);
        for l in 1..=3 {
            // direction 0 is the z axis
            let e = k.get(l).kernel(0);
            assert_eq!(e.extent()[2], l as i32, "kernel {l} along its axis");
            assert!(e.extent()[0] <= 1 && e.extent()[1] <= 1, "kernel {l} across: {:?}", e.extent());
        }
    }
}
