//! Segmentation + heart mesh → calcified heart mesh: background, DMTet (no
//! optimisation), TetGen + stitching, assembly and metrics, with one report.
//!
//! The segmentation may be on any grid: voxels with value ≥ ½ are calcification (a 0/1
//! mask, a 0/255 mask, a label map with calcification 1, or a probability). It is cropped
//! to the heart's bounding box plus a margin and resampled onto the grid
//! [`MeshParams::resample_factor`] times finer than its own (default 3, the paper's y_ca2
//! grid) by trilinear interpolation of the mask, thresholded at ½. All distances, the
//! offset included, are in millimetres of the world frame of the segmentation's affine;
//! the heart mesh must be in the same frame.
//!
//! An empty segmentation (nothing ≥ ½ around the heart) returns the heart mesh unchanged
//! and a report saying so; that is not an error.

use crate::assemble::{assemble, AssembleError, AssembleParams, AssembleSummary};
use crate::background::{background, BackgroundError, BackgroundParams};
use crate::dmtet::{dmtet, grid_isosurface, DmtetError, DmtetParams};
use crate::metrics::{check_calc_surface, dice, surface_distances, tet_quality, HeartIndex, SurfaceCheck, TetQuality};
use crate::parts::{PartMap, PartsError};
use crate::report::{StageReport, Warning};
use crate::tetrahedralize::{tetrahedralize, ComponentInfo, TetError, TetParams};
use calcmesh_mesh::volume::Scalar;
use calcmesh_mesh::{voxelize, MeshError, TriSurface, Volume, VolumeMesh};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Parameters of [`mesh`]; serde, so the `[mesh]` table of a config file is this struct.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MeshParams {
    /// Which element sets are wall, leaflets, LV.
    pub parts: PartMap,
    /// The y_ca2 grid is this many times finer than the segmentation's. Default 3 (use 1
    /// when the segmentation already is y_ca2).
    pub resample_factor: usize,
    /// Background mesh.
    pub background: BackgroundParams,
    /// DMTet.
    pub dmtet: DmtetParams,
    /// TetGen + stitching.
    pub tetrahedralize: TetParams,
    /// Output names.
    pub assemble: AssembleParams,
    /// Skip the metrics against the segmentation (Dice, HD95, CD). Default false.
    pub skip_metrics: bool,
}

impl Default for MeshParams {
    fn default() -> Self {
        MeshParams {
            parts: PartMap::default(),
            resample_factor: 3,
            background: BackgroundParams::default(),
            dmtet: DmtetParams::default(),
            tetrahedralize: TetParams::default(),
            assemble: AssembleParams::default(),
            skip_metrics: false,
        }
    }
}

/// Errors of [`mesh`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MeshStageError {
    /// The heart mesh fails validation.
    #[error("the heart mesh is invalid: {0}")]
    Heart(#[from] MeshError),
    /// Wall or leaflets not found.
    #[error(transparent)]
    Parts(#[from] PartsError),
    /// Background mesh.
    #[error(transparent)]
    Background(#[from] BackgroundError),
    /// DMTet.
    #[error(transparent)]
    Dmtet(#[from] DmtetError),
    /// TetGen + stitching.
    #[error(transparent)]
    Tetrahedralize(#[from] TetError),
    /// Assembly.
    #[error(transparent)]
    Assemble(#[from] AssembleError),
    /// The segmentation does not overlap the heart or is unusable.
    #[error("segmentation: {0}")]
    Segmentation(String),
    /// Parameters out of range.
    #[error("invalid mesh parameter: {0}")]
    BadParams(String),
}

/// The metrics of DESIGN.md's table for one run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MeshMetrics {
    /// TetGen meshed every component, no tetrahedron is inverted, every contact node
    /// coincides with its heart node, every surface is closed and free of
    /// self-intersection (and no other required property failed).
    pub success: bool,
    /// Why not, when not.
    pub failure: Vec<String>,
    /// Dice of the voxelised calcification surface against the y_ca2 mask.
    pub dice: Option<f64>,
    /// HD95 between the calcification surface and the mask's isosurface, mm.
    pub hd95_mm: Option<f64>,
    /// Mean symmetric chamfer distance, mm.
    pub cd_mm: Option<f64>,
    /// Distinct heart nodes shared with calcification.
    pub merged_nodes: usize,
    /// Quality of the calcification tetrahedra.
    pub quality: TetQuality,
    /// Per DMTet component: the surface checks.
    pub surface_checks: Vec<SurfaceCheck>,
}

/// Everything [`mesh`] reports (`report.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MeshReport {
    /// True when the segmentation had no calcification near the heart (the heart mesh is
    /// returned unchanged).
    pub empty_segmentation: bool,
    /// Total wall time, seconds.
    pub seconds: f64,
    /// The y_ca2 grid: dims and spacing (mm).
    pub grid_dims: [usize; 3],
    /// Spacing of the y_ca2 grid, mm.
    pub grid_spacing_mm: [f64; 3],
    /// Calcified voxels on the y_ca2 grid.
    pub calcified_voxels: usize,
    /// Per stage: timings, counts, warnings (`prepare`, `background`, `dmtet`,
    /// `tetrahedralize`, `assemble`, `metrics`).
    pub stages: Vec<StageReport>,
    /// Per DMTet component: leaflet, TetGen outcome, merged nodes.
    pub components: Vec<ComponentInfo>,
    /// What was appended to the heart mesh.
    pub assembled: AssembleSummary,
    /// Metrics and success.
    pub metrics: MeshMetrics,
    /// All stages' warnings.
    pub warnings: Vec<Warning>,
}

impl MeshReport {
    /// Seconds of a stage, when it ran.
    pub fn stage_seconds(&self, stage: &str) -> Option<f64> {
        self.stages.iter().find(|s| s.stage == stage).map(|s| s.seconds)
    }
}

/// Output of [`mesh`].
#[derive(Clone, Debug, Default)]
pub struct MeshOutput {
    /// The calcified heart mesh (the heart unchanged + calcification).
    pub mesh: VolumeMesh,
    /// The calcification surface (all components; `vertex_node` = heart node index or
    /// `NO_NODE`).
    pub calc_surface: TriSurface,
    /// The y_ca2 mask the surface was extracted from.
    pub y_ca2: Option<Volume<u8>>,
    /// The report.
    pub report: MeshReport,
}

/// The y_ca2 mask: `seg ≥ ½` cropped to the heart's bounding box plus `margin` mm and
/// resampled onto the grid `factor` times finer (trilinear, thresholded at ½).
pub fn prepare_segmentation<T: Scalar>(
    seg: &Volume<T>,
    heart: &VolumeMesh,
    margin: f64,
    factor: usize,
) -> Result<Volume<u8>, MeshStageError> {
    let Some((lo, hi)) = heart.bounding_box() else {
        return Err(MeshStageError::Segmentation("the heart mesh has no nodes".into()));
    };
    let (a, b) = seg.index_box(lo, hi, margin);
    if (0..3).any(|k| b[k] <= a[k]) {
        return Err(MeshStageError::Segmentation(format!(
            "the segmentation grid (dims {:?}) does not overlap the heart's bounding box {lo:?}–{hi:?} mm; \
             are the mesh and the image in the same frame (RAS vs LPS)?",
            seg.dims
        )));
    }
    // one voxel of padding on each side so the mask's border stays empty
    let a = a.map(|x| x.saturating_sub(1));
    let b = [0, 1, 2].map(|k| (b[k] + 1).min(seg.dims[k]));
    let crop = seg.crop(a, b).map(|v: T| if v.to_f64() >= 0.5 { 1.0f32 } else { 0.0 });
    if factor == 1 {
        return Ok(crop.map(|v| (v >= 0.5) as u8));
    }
    let (dims, aff) = crop.refined_grid(factor);
    let fine = crop.resample_linear(dims, aff, 0.0);
    Ok(fine.map(|v| (v >= 0.5) as u8))
}

/// Segmentation + heart mesh → calcified heart mesh (see the [module docs](self)).
pub fn mesh<T: Scalar>(seg: &Volume<T>, heart: &VolumeMesh, params: &MeshParams) -> Result<MeshOutput, MeshStageError> {
    let _span = tracing::info_span!("mesh").entered();
    let t0 = Instant::now();
    if params.resample_factor == 0 || params.resample_factor > 8 {
        return Err(MeshStageError::BadParams(format!("resample_factor {} must be 1–8", params.resample_factor)));
    }
    let mut report = MeshReport::default();
    let mut prep = StageReport::new("prepare");
    let t = Instant::now();
    heart.validate()?;
    let roles = params.parts.classify(heart)?;
    prep.count("wall_cells", roles.histogram()[0]);
    prep.count("leaflet_cells", roles.histogram()[1..4].iter().sum());
    if roles.conflicts > 0 {
        prep.warn("part_conflicts", format!("{} cell(s) are in sets of two roles", roles.conflicts));
    }
    let sp = seg.spacing();
    let image_spacing = sp[0].min(sp[1]).min(sp[2]);
    let offset = params.background.offset_voxels * image_spacing;
    let y = prepare_segmentation(seg, heart, offset + 3.0 * image_spacing, params.resample_factor)?;
    let calcified = y.data.iter().filter(|&&v| v != 0).count();
    report.grid_dims = y.dims;
    report.grid_spacing_mm = y.spacing();
    report.calcified_voxels = calcified;
    prep.count("calcified_voxels", calcified);
    prep.step("resample", t);
    prep.finish(t);
    report.stages.push(prep);
    if calcified == 0 {
        report.empty_segmentation = true;
        report.metrics.success = true;
        let mut w = StageReport::new("mesh");
        w.warn(
            "empty_segmentation",
            "the segmentation has no calcification near the heart; the heart mesh is unchanged",
        );
        report.warnings = w.warnings.clone();
        report.stages.push(w);
        report.seconds = t0.elapsed().as_secs_f64();
        return Ok(MeshOutput { mesh: heart.clone(), calc_surface: TriSurface::default(), y_ca2: Some(y), report });
    }
    let fine = report.grid_spacing_mm.iter().cloned().fold(f64::INFINITY, f64::min);
    let bg = background(heart, &roles, image_spacing, fine, Some(&y), &params.background)?;
    report.stages.push(bg.report.clone());
    let dm = dmtet(&bg, &y, &params.dmtet)?;
    report.stages.push(dm.report.clone());
    let calc = tetrahedralize(&dm.components, heart, &roles, &params.tetrahedralize)?;
    report.stages.push(calc.report.clone());
    report.components = calc.components.clone();
    let t = Instant::now();
    let index = HeartIndex::new(heart, &bg.heart_surface);
    let (out_mesh, summary) = assemble(heart, &calc, &index, &params.assemble)?;
    let mut asm = StageReport::new("assemble");
    asm.count("new_nodes", summary.new_nodes);
    asm.count("new_elements", summary.new_elements);
    asm.count("contact_nodes", summary.contact_nodes);
    asm.count("contact_faces", summary.contact_faces);
    asm.finish(t);
    report.stages.push(asm);
    report.assembled = summary;

    // metrics
    let t = Instant::now();
    let mut mstage = StageReport::new("metrics");
    let calc_surface = dm.combined();
    let mut m = MeshMetrics::default();
    for c in &dm.components {
        m.surface_checks.push(check_calc_surface(&c.surface, &index, 1e-9));
    }
    m.merged_nodes = calc.merged_nodes();
    m.quality = tet_quality(&calc.nodes, &calc.tets);
    if !params.skip_metrics {
        let vox = voxelize::voxelize_surface(&calc_surface, y.dims, *y.affine());
        m.dice = dice(&vox, &y);
        let target = grid_isosurface(&y, 0.5);
        m.hd95_mm = None;
        if let Some((hd, cd)) = surface_distances(&calc_surface, &target, 20_000) {
            m.hd95_mm = Some(hd);
            m.cd_mm = Some(cd);
        }
    }
    for (i, c) in m.surface_checks.iter().enumerate() {
        if !c.ok() {
            m.failure.push(format!("surface component {i}: {}", c.problems()));
        }
    }
    if calc.any_tetgen_failure() {
        m.failure.push(format!(
            "TetGen failed on {} component(s)",
            calc.components.iter().filter(|c| c.tetgen_error.is_some()).count()
        ));
    }
    if m.quality.inverted > 0 {
        m.failure.push(format!("{} inverted tetrahedra", m.quality.inverted));
    }
    m.success = m.failure.is_empty();
    mstage.finish(t);
    report.stages.push(mstage);
    report.metrics = m;
    report.warnings = report.stages.iter().flat_map(|s| s.warnings.clone()).collect();
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(MeshOutput { mesh: out_mesh, calc_surface, y_ca2: Some(y), report })
}
