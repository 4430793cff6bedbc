//! Segmentation + heart mesh → calcified heart mesh: background, DMTet (with the
//! optional DMTetOpt), ConstrainedRemesh (optional), TetGen + stitching, assembly and
//! metrics, with one report.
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
use crate::background::{background, region, BackgroundError, BackgroundParams, DefectRegion, Region};
use crate::dmtet::{combine, dmtet, CalcSurface, DmtetError, DmtetParams};
use crate::dmtet_opt::{dmtet_opt, OptParams};
use crate::heart_check::{check_heart, HeartCheck, HeartError, HeartParams};
use crate::improve::ImproveParams;
use crate::metrics::{
    check_calc_surface, dice, slivers, surface_distances, tet_quality, HeartIndex, Slivers, SurfaceCheck, TetQuality,
};
use crate::parts::{PartMap, PartsError};
use crate::remesh::{remesh_and_tetrahedralize_in, RemeshError, RemeshParams};
use crate::report::{StageReport, Warning};
use crate::side;
use crate::tetrahedralize::{tetrahedralize_with, CalcMesh, ComponentInfo, HeartContext, TetError, TetgenParams};
use calcmesh_mesh::isosurface::grid_isosurface;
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
    /// DMTetOpt (`[mesh.opt]`).
    pub opt: OptParams,
    /// ConstrainedRemesh (`[mesh.remesh]`).
    pub remesh: RemeshParams,
    /// TetGen + stitching.
    pub tetrahedralize: TetgenParams,
    /// Quality improvement of each solid's tetrahedra (`[mesh.improve]`).
    pub improve: ImproveParams,
    /// Output names.
    pub assemble: AssembleParams,
    /// Skip the metrics against the segmentation (Dice, HD95, CD). Default false.
    pub skip_metrics: bool,
    /// The CTA voxel spacing (mm) the offset distance is counted in. Default: 3 × the
    /// y_ca2 spacing (the image spacing when `resample_factor` is 3; with factor 1 the
    /// segmentation is taken to be y_ca2 already).
    pub image_spacing_mm: Option<f64>,
}

impl MeshParams {
    /// Checks the parameters of every stage [`mesh`] will run (DMTetOpt and remeshing only
    /// when enabled), so a bad configuration is refused before any work.
    pub fn validate(&self) -> Result<(), MeshStageError> {
        if self.resample_factor == 0 || self.resample_factor > 8 {
            return Err(MeshStageError::BadParams(format!("resample_factor {} must be 1–8", self.resample_factor)));
        }
        if !(0.0..=60.0).contains(&self.assemble.sliver_below_deg) {
            return Err(MeshStageError::BadParams(format!(
                "assemble.sliver_below_deg {} must be in 0–60 degrees (0: no sliver set)",
                self.assemble.sliver_below_deg
            )));
        }
        if let Some(s) = self.image_spacing_mm {
            crate::params::above("image_spacing_mm", s, 0.0, 100.0).map_err(MeshStageError::BadParams)?;
        }
        self.background.validate()?;
        self.dmtet.validate()?;
        if self.opt.enabled {
            self.opt.validate(&self.dmtet)?;
        }
        if self.remesh.enabled {
            self.remesh.validate()?;
        }
        self.tetrahedralize.validate()?;
        self.improve.validate().map_err(TetError::from)?;
        Ok(())
    }
}

impl Default for MeshParams {
    fn default() -> Self {
        MeshParams {
            parts: PartMap::default(),
            resample_factor: 3,
            background: BackgroundParams::default(),
            dmtet: DmtetParams::default(),
            opt: OptParams::default(),
            remesh: RemeshParams::default(),
            tetrahedralize: TetgenParams::default(),
            improve: ImproveParams::default(),
            assemble: AssembleParams::default(),
            skip_metrics: false,
            image_spacing_mm: None,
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
    /// Heart elements that cannot be used (named).
    #[error(transparent)]
    HeartElements(#[from] HeartError),
    /// Background mesh.
    #[error(transparent)]
    Background(#[from] BackgroundError),
    /// DMTet.
    #[error(transparent)]
    Dmtet(#[from] DmtetError),
    /// TetGen + stitching.
    #[error(transparent)]
    Tetrahedralize(#[from] TetError),
    /// ConstrainedRemesh.
    #[error(transparent)]
    Remesh(#[from] RemeshError),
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

impl MeshStageError {
    /// The stage the error comes from (for a report): `check_inputs`, `prepare`,
    /// `background`, `dmtet`, `remesh`, `tetrahedralize` or `assemble`.
    pub fn stage(&self) -> &'static str {
        match self {
            MeshStageError::Heart(_) | MeshStageError::Parts(_) | MeshStageError::HeartElements(_) => "check_inputs",
            MeshStageError::Segmentation(_) | MeshStageError::BadParams(_) => "prepare",
            MeshStageError::Background(_) => "background",
            MeshStageError::Dmtet(_) => "dmtet",
            MeshStageError::Remesh(_) => "remesh",
            MeshStageError::Tetrahedralize(_) => "tetrahedralize",
            MeshStageError::Assemble(_) => "assemble",
        }
    }
}

/// The metrics of DESIGN.md's table for one run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct MeshMetrics {
    /// TetGen meshed every component, no tetrahedron is inverted, every contact node
    /// coincides with its heart node, every surface is closed and free of
    /// self-intersection (and no other required property failed).
    pub success: bool,
    /// Why not, when not.
    pub failure: Vec<String>,
    /// Dice of the calcification mesh against y_ca2 (the segmentation it was made from, on
    /// the 3× grid; not a ground truth): the kept solids voxelised on the y_ca2 grid, both
    /// outside the valve tissue (voxel centres inside the wall + leaflet surface removed, as
    /// the paper's heart-subtracted y_ca2). HD95 and CD use the same target.
    pub dice: Option<f64>,
    /// HD95 against y_ca2, mm: the 95th percentile of the symmetric distances between the
    /// calcification surface and y_ca2's isosurface (area-uniform samples).
    pub hd95_mm: Option<f64>,
    /// Chamfer distance against y_ca2, mm: the mean symmetric distance between the
    /// calcification surface and y_ca2's isosurface, ½ (mean d(a, B) + mean d(b, A)).
    pub cd_mm: Option<f64>,
    /// Distinct heart nodes shared with calcification.
    pub merged_nodes: usize,
    /// Quality of the calcification tetrahedra.
    pub quality: TetQuality,
    /// The calcification tetrahedra with a dihedral angle below
    /// [`crate::assemble::AssembleParams::sliver_below_deg`]: how many, the element set
    /// that holds them and the worst ones (element id, angles, centroid).
    pub slivers: Slivers,
    /// Per DMTet component: the surface checks.
    pub surface_checks: Vec<SurfaceCheck>,
    /// Calcified volume of y_ca2 outside the valve tissue (voxel centres outside the wall
    /// + leaflet surface), mm³: the part of the input a mesh can represent.
    pub input_volume_mm3: f64,
    /// Volume of the calcification tetrahedra in the mesh (= the enclosed volume of the
    /// kept calcification surfaces, cavities subtracted, as TetGen keeps the boundary), mm³.
    pub mesh_volume_mm3: f64,
    /// "Volume retained": `mesh_volume_mm3 / input_volume_mm3`; `None` when nothing of the
    /// input lies outside the tissue. Below [`MIN_VOLUME_RETAINED`] the run fails.
    pub volume_retained: Option<f64>,
    /// Input calcification lost: 26-connected components of y_ca2 with at least
    /// [`MIN_LOST_VOXELS`] voxels outside the tissue that touch the tissue (a voxel outside
    /// it with a tissue voxel among its 26 neighbours) but have no voxel of the kept
    /// calcification within one y_ca2 voxel. Any such component fails the run.
    pub lost_components: usize,
    /// Smaller components of that kind that were lost (reported, counted only through
    /// [`MeshMetrics::volume_retained`]).
    pub lost_small_components: usize,
}

/// Input components with fewer y_ca2 voxels outside the tissue than this (one 2×2×2
/// block, the cell of the background's default refinement lattice) are below the
/// background mesh's resolution: losing one does not fail the run by itself.
pub const MIN_LOST_VOXELS: usize = 8;

/// The smallest [`MeshMetrics::volume_retained`] of a successful run: a mesh that keeps
/// less than half of the calcified volume outside the tissue has lost calcification
/// (nodules vanished in DMTet or dropped at stitching), whatever its quality.
pub const MIN_VOLUME_RETAINED: f64 = 0.5;

/// Everything [`mesh`] reports (`report.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
    /// Heart cells left out of the tissue surface because their faces cross other
    /// tissue in the working region, by region (see `background::region`): the
    /// calcification keeps a clearance from them instead of contact.
    pub heart_defects: Vec<DefectRegion>,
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
    /// The calcification surface of the kept solids (components dropped at stitching or by
    /// TetGen are not in the mesh and not here; `vertex_node` = heart node index or
    /// `NO_NODE`).
    pub calc_surface: TriSurface,
    /// The y_ca2 mask the surface was extracted from.
    pub y_ca2: Option<Volume<u8>>,
    /// The report.
    pub report: MeshReport,
}

/// The y_ca2 mask: `seg ≥ ½` cropped to the heart's bounding box plus `margin` mm and
/// resampled onto the grid `factor` times finer (trilinear interpolation of the 0/1 mask,
/// thresholded at ½; only fine voxels next to a calcified voxel are evaluated).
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
    let crop = seg.crop(a, b).map(|v: T| (v.to_f64() >= 0.5) as u8);
    if factor == 1 {
        return Ok(crop);
    }
    Ok(upsample_mask(&crop, factor))
}

/// Trilinear upsampling of a 0/1 mask onto its grid refined `k` times
/// ([`Volume::refined_grid`]), thresholded at ½ (voxels outside count as 0). Sparse: only
/// fine voxels whose interpolation stencil contains a set voxel are evaluated.
pub fn upsample_mask(m: &Volume<u8>, k: usize) -> Volume<u8> {
    let (dims, aff) = m.refined_grid(k);
    let mut out = Volume::filled(dims, aff, 0u8);
    let kf = k as f64;
    let off = (kf - 1.0) / 2.0;
    for (idx, &v) in m.data.iter().enumerate() {
        if v == 0 {
            continue;
        }
        let c = m.ijk(idx);
        // fine voxels f with coarse coordinate (f - off)/k in (c - 1, c + 1)
        let range = |a: usize| {
            let lo = ((kf * (c[a] as f64 - 1.0) + off).floor() + 1.0).max(0.0) as usize;
            let hi = ((kf * (c[a] as f64 + 1.0) + off).ceil() as usize).min(dims[a]);
            lo..hi
        };
        for fz in range(2) {
            for fy in range(1) {
                for fx in range(0) {
                    let i = out.index(fx, fy, fz);
                    if out.data[i] != 0 {
                        continue;
                    }
                    let q = [fx, fy, fz].map(|f| (f as f64 - off) / kf);
                    if m.sample_voxel_trilinear(q, 0.0) >= 0.5 {
                        out.data[i] = 1;
                    }
                }
            }
        }
    }
    out
}

/// Segmentation + heart mesh → calcified heart mesh (see the [module docs](self)). The
/// heart is checked first ([`check_heart`], not strict).
pub fn mesh<T: Scalar>(seg: &Volume<T>, heart: &VolumeMesh, params: &MeshParams) -> Result<MeshOutput, MeshStageError> {
    params.validate()?;
    let check = check_heart(heart, &params.parts, &HeartParams::default())?;
    mesh_checked(seg, heart, check, params)
}

/// [`mesh`] on a heart [`check_heart`] has passed (the caller validated `params`).
pub fn mesh_checked<T: Scalar>(
    seg: &Volume<T>,
    heart: &VolumeMesh,
    mut check: HeartCheck,
    params: &MeshParams,
) -> Result<MeshOutput, MeshStageError> {
    let _span = tracing::info_span!("mesh").entered();
    let t0 = Instant::now();
    let mut report = MeshReport::default();
    let prep = prepare(seg, heart, &mut check, params, &mut report)?;
    if prep.calcified == 0 {
        return Ok(empty_output(heart, prep.y, report, params, t0));
    }
    let Prepared { mut y, image_spacing, .. } = prep;
    let roles = check.roles;
    let fine = fine_spacing(&y);
    let clearance = params.background.defect_clearance_voxels * fine;
    // the heart's surfaces for the later stages (HeartContext) are built beside the
    // background and DMTet: the background's TetGen run leaves cores idle (`side`)
    let ctx = HeartContext::new(heart, &roles, params.tetrahedralize.merge_tolerance_mm);
    let ((), early) = side::beside(
        || ctx.prebuild(params.remesh.enabled),
        || -> Result<_, MeshStageError> {
            let mut bg = background(heart, &roles, image_spacing, fine, Some(&y), &params.background)?;
            let small = params.background.small_component_voxels;
            report.heart_defects = region::apply_defect_clearance(&mut y, heart, &mut bg, clearance, small)?;
            report.stages.push(bg.report.clone());
            let dm = if params.opt.enabled {
                dmtet_opt(&bg, &y, &params.dmtet, &params.opt)?
            } else {
                dmtet(&bg, &y, &params.dmtet)?
            };
            report.stages.push(dm.report.clone());
            Ok((bg, dm))
        },
    );
    let (bg, dm) = early?;
    let (components, calc) = if params.remesh.enabled {
        let r = remesh_and_tetrahedralize_in(
            &dm.components,
            fine,
            &ctx,
            &params.tetrahedralize,
            &params.improve,
            &params.remesh,
        )?;
        report.stages.push(r.report);
        (r.components, r.calc)
    } else {
        (
            dm.components.clone(),
            tetrahedralize_with(&dm.components, &ctx, &params.tetrahedralize, &params.improve, None)?,
        )
    };
    // the surfaces the tetrahedra bound: improved solids (crate::improve) have new ones
    let components = calc.final_components(&components);
    report.stages.push(calc.report.clone());
    report.components = calc.components.clone();
    give_up_unattached(&mut y, &components, &calc, &bg, clearance, &mut report);
    let index = HeartIndex::new(heart, &bg.heart_surface);
    let out_mesh = assemble_stage(heart, &calc, &index, params, &mut report)?;
    let calc_surface = metrics_stage(&components, &calc, &index, &bg.heart_surface, &y, params, &mut report);
    report.warnings = report.stages.iter().flat_map(|s| s.warnings.clone()).collect();
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(MeshOutput { mesh: out_mesh, calc_surface, y_ca2: Some(y), report })
}

/// [`region::give_up_unattached`] on the kept solids, counted with the first defect region
/// and warned about in the background stage's report.
fn give_up_unattached(
    y: &mut Volume<u8>,
    components: &[CalcSurface],
    calc: &CalcMesh,
    bg: &crate::background::BackgroundMesh,
    clearance: f64,
    report: &mut MeshReport,
) {
    if bg.defects.is_empty() {
        return;
    }
    let kept = combine(&kept_components(components, calc));
    let meshed = voxelize::voxelize_surface(&kept, y.dims, *y.affine());
    let n = region::give_up_unattached(y, &meshed, bg, clearance);
    if n == 0 {
        return;
    }
    if let Some(r) = report.heart_defects.first_mut() {
        r.given_up_voxels += n;
    }
    if let Some(s) = report.stages.iter_mut().find(|s| s.stage == "background") {
        s.warn(
            "defect_unattached_calcification",
            format!(
                "{n} voxel(s) of calcification next to crossing heart elements could not reach the tissue past \
                 them and are given up (not in the mesh)"
            ),
        );
    }
}

/// What [`prepare`] made: y_ca2 on the meshing grid and the image spacing the offsets
/// count in.
struct Prepared {
    y: Volume<u8>,
    image_spacing: f64,
    calcified: usize,
}

/// The `prepare` stage: the heart's roles reported, y_ca2 resampled and cropped, the
/// calcium fraction checked, the inverted heart elements next to the calcification
/// refused.
fn prepare<T: Scalar>(
    seg: &Volume<T>,
    heart: &VolumeMesh,
    check: &mut HeartCheck,
    params: &MeshParams,
    report: &mut MeshReport,
) -> Result<Prepared, MeshStageError> {
    let mut prep = StageReport::new("prepare");
    let t = Instant::now();
    let roles = &check.roles;
    prep.count("wall_cells", roles.histogram()[0]);
    prep.count("leaflet_cells", roles.histogram()[1..4].iter().sum());
    if roles.conflicts > 0 {
        prep.warn("part_conflicts", format!("{} cell(s) are in sets of two roles", roles.conflicts));
    }
    let sp = seg.spacing();
    let seg_spacing = sp[0].min(sp[1]).min(sp[2]);
    let image_spacing = match params.image_spacing_mm {
        Some(s) if s > 0.0 && s.is_finite() => s,
        Some(s) => return Err(MeshStageError::BadParams(format!("image_spacing_mm {s} must be positive"))),
        None => 3.0 * seg_spacing / params.resample_factor as f64,
    };
    let offset = params.background.offset_voxels * image_spacing;
    let margin = offset + 3.0 * image_spacing;
    let y = prepare_segmentation(seg, heart, margin, params.resample_factor)?;
    let calcified = y.data.iter().filter(|&&v| v != 0).count();
    crate::parts::check_calcium_fraction(&y, heart, &roles.roles).map_err(MeshStageError::Segmentation)?;
    // inverted elements matter where the background is built: the working region, or the
    // offset band of the whole heart
    let reach = match params.background.region {
        Region::Calcification => region::region_margin(image_spacing, fine_spacing(&y), &params.background),
        Region::WholeHeart => offset,
    };
    check.refuse_inverted_near(heart, &region::foreground_points(&y), reach)?;
    for w in check.warnings.drain(..) {
        prep.warnings.push(w);
    }
    prep.count("heart_corner_negative_elements", check.corner_negative.len());
    prep.count("heart_inverted_elements", check.inverted.len());
    report.grid_dims = y.dims;
    report.grid_spacing_mm = y.spacing();
    report.calcified_voxels = calcified;
    prep.count("calcified_voxels", calcified);
    prep.step("resample", t);
    prep.finish(t);
    report.stages.push(prep);
    Ok(Prepared { y, image_spacing, calcified })
}

/// The smallest spacing of `y`'s grid, mm.
fn fine_spacing(y: &Volume<u8>) -> f64 {
    y.spacing().iter().cloned().fold(f64::INFINITY, f64::min)
}

/// The output when y_ca2 has no calcification near the heart: the heart unchanged.
fn empty_output(
    heart: &VolumeMesh,
    y: Volume<u8>,
    mut report: MeshReport,
    params: &MeshParams,
    t0: Instant,
) -> MeshOutput {
    report.empty_segmentation = true;
    report.metrics.success = true;
    report.metrics.slivers.below_deg = params.assemble.sliver_below_deg;
    let mut w = StageReport::new("mesh");
    w.warn("empty_segmentation", "the segmentation has no calcification near the heart; the heart mesh is unchanged");
    report.stages.push(w);
    report.warnings = report.stages.iter().flat_map(|s| s.warnings.clone()).collect();
    report.seconds = t0.elapsed().as_secs_f64();
    MeshOutput { mesh: heart.clone(), calc_surface: TriSurface::default(), y_ca2: Some(y), report }
}

/// The `assemble` stage: heart + calcification tetrahedra → one mesh.
fn assemble_stage(
    heart: &VolumeMesh,
    calc: &CalcMesh,
    index: &HeartIndex,
    params: &MeshParams,
    report: &mut MeshReport,
) -> Result<VolumeMesh, MeshStageError> {
    let t = Instant::now();
    let (out_mesh, summary) = assemble(heart, calc, index, &params.assemble)?;
    let mut asm = StageReport::new("assemble");
    asm.count("new_nodes", summary.new_nodes);
    asm.count("new_elements", summary.new_elements);
    asm.count("contact_nodes", summary.contact_nodes);
    asm.count("contact_faces", summary.contact_faces);
    asm.count("sliver_elements", summary.sliver_elements);
    asm.finish(t);
    report.stages.push(asm);
    report.assembled = summary;
    Ok(out_mesh)
}

/// The `metrics` stage: quality, surface checks and agreement with y_ca2 of what the mesh
/// holds (components dropped at stitching or by TetGen are left out); returns the output
/// calcification surface.
fn metrics_stage(
    components: &[CalcSurface],
    calc: &CalcMesh,
    index: &HeartIndex,
    heart_surface: &TriSurface,
    y: &Volume<u8>,
    params: &MeshParams,
    report: &mut MeshReport,
) -> TriSurface {
    let t = Instant::now();
    let mut mstage = StageReport::new("metrics");
    let calc_surface = combine(&kept_components(components, calc));
    let mut m = MeshMetrics::default();
    for (i, c) in components.iter().enumerate() {
        let mut chk = check_calc_surface(&c.surface, index, 1e-9);
        chk.cavity = c.solid as usize != i;
        m.surface_checks.push(chk);
    }
    m.merged_nodes = calc.merged_nodes();
    m.quality = tet_quality(&calc.nodes, &calc.tets);
    m.slivers = slivers(
        &calc.nodes,
        &calc.tets,
        &calc.heart_node,
        report.assembled.first_element_id,
        params.assemble.sliver_below_deg,
        Some(params.assemble.sliver_set.clone()),
    );
    let tissue = voxelize::voxelize_surface(heart_surface, y.dims, *y.affine());
    let vox = voxelize::voxelize_surface(&calc_surface, y.dims, *y.affine());
    let lost = input_retention(y, &tissue, &vox, calc, &mut m);
    if !params.skip_metrics {
        // against the part of y_ca2 outside the valve tissue: the paper's y_ca2 has the heart
        // subtracted (SubtractAndFilterSeg), and calcification inside the tissue is not
        // something a mesh that shares the heart's nodes can hold
        let mut y_out = y.clone();
        for (v, &t) in y_out.data.iter_mut().zip(&tissue.data) {
            if t != 0 {
                *v = 0;
            }
        }
        m.dice = dice(&vox, &y_out);
        let target = grid_isosurface(&y_out, 0.5);
        m.hd95_mm = None;
        if let Some((hd, cd)) = surface_distances(&calc_surface, &target, 20_000) {
            m.hd95_mm = Some(hd);
            m.cd_mm = Some(cd);
        }
    }
    record_failures(&mut m, calc, &lost);
    m.success = m.failure.is_empty();
    mstage.finish(t);
    report.stages.push(mstage);
    report.metrics = m;
    calc_surface
}

/// The checks a calcified mesh must pass, as failures of `m`.
fn record_failures(m: &mut MeshMetrics, calc: &CalcMesh, lost: &[String]) {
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
    if let Some(r) = m.volume_retained.filter(|&r| r < MIN_VOLUME_RETAINED) {
        m.failure.push(format!(
            "calcification lost: the mesh holds {:.1} % of the {:.2} mm³ calcified outside the tissue (at least {:.0} % required)",
            100.0 * r,
            m.input_volume_mm3,
            100.0 * MIN_VOLUME_RETAINED
        ));
    }
    if m.lost_components > 0 {
        m.failure.push(format!(
            "calcification lost: {} input component(s) of at least {MIN_LOST_VOXELS} y_ca2 voxels touching the tissue are not in the mesh ({})",
            m.lost_components,
            lost.join("; ")
        ));
    }
}

/// Fills the input-retention metrics of `m` (see [`MeshMetrics::volume_retained`] and
/// [`MeshMetrics::lost_components`]); returns a description of the first lost components
/// (voxels, centre in mm). `tissue`: the valve tissue voxelised on y's grid; `kept_vox`:
/// the surfaces of the solids `calc` kept, voxelised the same way.
fn input_retention(
    y: &Volume<u8>,
    tissue: &Volume<u8>,
    kept_vox: &Volume<u8>,
    calc: &crate::tetrahedralize::CalcMesh,
    m: &mut MeshMetrics,
) -> Vec<String> {
    let aff = *y.affine();
    let voxel_mm3 = aff.determinant().abs();
    let outside = |i: usize| y.data[i] != 0 && tissue.data[i] == 0;
    let input = (0..y.len()).filter(|&i| outside(i)).count();
    m.input_volume_mm3 = input as f64 * voxel_mm3;
    m.mesh_volume_mm3 = calc
        .tets
        .iter()
        .map(|t| {
            let p = t.map(|v| calc.nodes[v as usize]);
            calcmesh_mesh::quality::tet_volume(p[0], p[1], p[2], p[3])
        })
        .fold(0.0, |a, v| a + v);
    m.volume_retained = (input > 0).then(|| m.mesh_volume_mm3 / m.input_volume_mm3);
    let labels = crate::morphology::label_components(y);
    let n = labels.count();
    let (mut touches, mut found) = (vec![false; n], vec![false; n]);
    let (mut sum, mut cnt) = (vec![[0.0f64; 3]; n], vec![0usize; n]);
    let d = y.dims;
    for (i, &l) in labels.labels.iter().enumerate() {
        if l == 0 || !outside(i) {
            continue;
        }
        let c = (l - 1) as usize;
        let p = y.ijk(i);
        for a in 0..3 {
            sum[c][a] += p[a] as f64;
        }
        cnt[c] += 1;
        for dz in -1i64..=1 {
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let q = [p[0] as i64 + dx, p[1] as i64 + dy, p[2] as i64 + dz];
                    if (0..3).any(|a| q[a] < 0 || q[a] >= d[a] as i64) {
                        continue;
                    }
                    let j = y.index(q[0] as usize, q[1] as usize, q[2] as usize);
                    touches[c] |= tissue.data[j] != 0;
                    found[c] |= kept_vox.data[j] != 0;
                }
            }
        }
    }
    let lost: Vec<usize> = (0..n).filter(|&c| touches[c] && !found[c] && cnt[c] >= MIN_LOST_VOXELS).collect();
    m.lost_components = lost.len();
    m.lost_small_components = (0..n).filter(|&c| touches[c] && !found[c] && cnt[c] < MIN_LOST_VOXELS).count();
    lost.iter()
        .take(5)
        .map(|&c| {
            let centre = y.voxel_to_world(sum[c].map(|s| s / cnt[c] as f64));
            format!(
                "{} voxels outside the tissue at ({:.1}, {:.1}, {:.1}) mm in the image frame",
                cnt[c], centre[0], centre[1], centre[2]
            )
        })
        .collect()
}

/// The surfaces of the solids `calc` kept (outer surfaces with their cavities; solids
/// dropped at stitching or by TetGen left out), in component order.
pub fn kept_components(components: &[CalcSurface], calc: &crate::tetrahedralize::CalcMesh) -> Vec<CalcSurface> {
    // solids in `calc.components` order: outer components in index order
    let solid_rank: std::collections::HashMap<u32, usize> = (0..components.len())
        .filter(|&i| components[i].solid as usize == i)
        .enumerate()
        .map(|(k, i)| (i as u32, k))
        .collect();
    components
        .iter()
        .filter(|c| solid_rank.get(&c.solid).and_then(|&k| calc.components.get(k)).is_some_and(|ci| !ci.dropped))
        .cloned()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::Affine;

    #[test]
    fn sparse_upsampling_equals_dense_trilinear_resampling() {
        let aff = Affine::from_parts([[1.25, 0.0, 0.0], [0.0, 1.1, 0.1], [0.0, 0.0, 1.3]], [3.0, -2.0, 7.0]);
        let m = Volume::from_fn([9, 8, 7], aff, |i, j, k| ((i * 7 + j * 3 + k * 5) % 11 < 3 && i > 0) as u8);
        for k in [2, 3] {
            let sparse = upsample_mask(&m, k);
            let (dims, a) = m.refined_grid(k);
            let dense = m.resample_linear(dims, a, 0.0).map(|v| (v >= 0.5) as u8);
            assert_eq!(sparse.data, dense.data, "factor {k}");
            assert_eq!(sparse.affine(), dense.affine());
        }
    }
}
