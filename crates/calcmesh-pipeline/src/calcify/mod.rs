//! Algorithm 1 end to end: the library's one door.
//!
//! ```text
//! Input::Image ─► segment (Segmenter) ─► y0 ─┐
//! Input::Segmentation (y0) ──────────────────┴► postprocess (or resample) ─► y_ca2 ─┐
//! Input::Fine (y_ca2) ─────────────────────────────────────────────────────────────┴►
//!   mesh_stage::mesh: prepare, background, dmtet (+opt), remesh, tetrahedralize
//!   (+ improve), assemble, metrics ─► Calcified
//! ```
//!
//! [`calcify`] takes a CTA, a segmentation on the image grid or a y_ca2 on the fine grid,
//! the heart mesh, and a [`Config`]; it returns the calcified heart mesh, the masks and
//! one report, or a [`CalcifyError`] naming the stage that failed with what it computed
//! before the failure. It does no I/O. Each stage opens a `tracing` span named after it
//! (`check_inputs`, `segment`, `postprocess`, `background`, ...), so a caller can follow
//! progress through a subscriber.
//!
//! ```
//! use calcmesh_pipeline::calcify::{calcify, Input};
//! use calcmesh_pipeline::config::Config;
//! let p = calcmesh_phantom::generate(&calcmesh_phantom::PhantomParams {
//!     size: 48,
//!     seed: 2,
//!     ..Default::default()
//! })
//! .unwrap();
//! let out = calcify(Input::Image(&p.image), &p.heart, &Config::default()).unwrap();
//! // the heart is kept node for node, id for id; the calcification is appended
//! assert_eq!(&out.mesh.node_ids[..p.heart.num_nodes()], &p.heart.node_ids[..]);
//! assert!(out.mesh.num_cells() > p.heart.num_cells());
//! assert!(out.report.success, "{:?}", out.report.failed_checks);
//! ```

mod roi;
pub mod run_report;
mod segmenter;
mod summary;

pub use roi::RoiReport;
pub use segmenter::{Segmented, Segmenter, SegmenterError, ThresholdSegmenter};
pub use summary::{
    dice_on_fine_grid, fine_grid, postprocess_summary, segment_summary, FineGrid, MaskStats, PostprocessSummary,
    SegmentSummary,
};

use crate::config::{fine_factor, Config, ConfigError, SegmentMethod};
use crate::heart_check::{check_heart, overlap_problem, HeartCheck, HeartError, HeartFrame};
use crate::mesh_stage::{self, MeshOutput, MeshReport, MeshStageError};
use crate::parts::{PartsError, Role};
use crate::postprocess::{self, PostprocessError};
use crate::report::Warning;
use crate::side;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::{MeshError, TriSurface, Volume, VolumeMesh};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// What [`calcify`] starts from.
#[derive(Clone, Copy, Debug)]
pub enum Input<'a> {
    /// A CTA in HU: segmented (the `[segment]` table's method), then post-processed.
    Image(&'a Volume<f32>),
    /// A calcification segmentation on the image grid, y0 (≥ ½ is calcium: a 0/1 mask,
    /// a probability): post-processed, or with `[postprocess] enabled = false` resampled
    /// `mesh.resample_factor` times finer.
    Segmentation(Mask<'a>),
    /// A y_ca2 on the fine grid already (the `y_ca2.nii.gz` of an earlier run): meshed as
    /// it is.
    Fine(Mask<'a>),
}

/// A segmentation as read (`f32`) or as made (`u8`); voxels ≥ ½ are calcium.
#[derive(Clone, Copy, Debug)]
pub enum Mask<'a> {
    /// Values as a file held them.
    F32(&'a Volume<f32>),
    /// A 0/1 mask.
    U8(&'a Volume<u8>),
}

impl<'a> From<&'a Volume<f32>> for Mask<'a> {
    fn from(v: &'a Volume<f32>) -> Self {
        Mask::F32(v)
    }
}

impl<'a> From<&'a Volume<u8>> for Mask<'a> {
    fn from(v: &'a Volume<u8>) -> Self {
        Mask::U8(v)
    }
}

impl Mask<'_> {
    /// The 0/1 mask of voxels ≥ ½.
    fn binary(self) -> Volume<u8> {
        match self {
            Mask::F32(v) => v.map(|x| u8::from(x >= 0.5)),
            Mask::U8(v) => v.map(|x| u8::from(x >= 1)),
        }
    }

    fn grid(self) -> ([usize; 3], calcmesh_mesh::Affine) {
        match self {
            Mask::F32(v) => (v.dims, *v.affine()),
            Mask::U8(v) => (v.dims, *v.affine()),
        }
    }

    fn affine(self) -> calcmesh_mesh::Affine {
        match self {
            Mask::F32(v) => *v.affine(),
            Mask::U8(v) => *v.affine(),
        }
    }
}

/// The segmenter and other parts a caller supplies (see [`calcify_with`]).
#[derive(Clone, Copy, Default)]
pub struct Hooks<'a> {
    /// The segmenter of an [`Input::Image`]; `None`: the `[segment]` table's, which must
    /// then be the built-in adaptive threshold (`method = "unet"` needs the U-Net crate's
    /// segmenter here).
    pub segmenter: Option<&'a dyn Segmenter>,
    /// The caller's work that needs nothing of the run (it must not wait for it), done
    /// once beside the meshing core on the low-priority helper thread of [`crate::side`],
    /// after the post-processing's metrics; not at all when an earlier stage failed. The
    /// CLI draws the pictures' heart part there.
    pub beside_meshing: Option<&'a (dyn Fn() + Sync)>,
}

/// Seconds of one stage.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct StageTime {
    /// Stage name.
    pub stage: String,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// Everything [`calcify`] did: every stage's report, in the order they ran.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CalcifyReport {
    /// Every stage ran and the mesh passed every check.
    pub success: bool,
    /// The checks that failed (empty on success).
    pub failed_checks: Vec<String>,
    /// How y0 was made (`null` when a segmentation was given).
    pub segment: Option<SegmentSummary>,
    /// Post-processing (`null` when it did not run).
    pub postprocess: Option<PostprocessSummary>,
    /// The meshing core.
    pub mesh: Option<MeshReport>,
    /// Where the y_ca2 that was meshed lies.
    pub y_ca2_grid: Option<FineGrid>,
    /// The crop of the image the stages worked on, y0's grid (`null`: the whole grid, a
    /// given segmentation or a fine input).
    #[serde(default)]
    pub roi: Option<RoiReport>,
    /// Per-stage wall time, in the order they ran.
    pub timings: Vec<StageTime>,
    /// Every stage's warnings.
    pub warnings: Vec<Warning>,
}

/// The calcified heart mesh and what it was made from.
#[derive(Clone, Debug, Default)]
pub struct Calcified {
    /// The heart mesh, unchanged, with the calcification appended (nodes and elements with
    /// ids above the heart's, its element sets, the contact node set and surface).
    pub mesh: VolumeMesh,
    /// The calcification surface of the kept solids (`vertex_node`: heart node or
    /// `NO_NODE`).
    pub calc_surface: TriSurface,
    /// y0 on the crop of the image grid the stages worked on ([`CalcifyReport::roi`];
    /// the whole grid when that is `None`; `None` for an [`Input::Fine`]). See
    /// [`Calcified::y0_full_grid`].
    pub y0: Option<Volume<u8>>,
    /// The y_ca2 that was meshed: post-processed, resampled or given; a crop of the fine
    /// grid around the heart ([`CalcifyReport::y_ca2_grid`]).
    pub y_ca2: Option<Volume<u8>>,
    /// The report.
    pub report: CalcifyReport,
}

impl Calcified {
    /// y0 on the input's whole grid: the crop placed where [`CalcifyReport::roi`] says,
    /// zero elsewhere.
    pub fn y0_full_grid(&self) -> Option<Volume<u8>> {
        let y0 = self.y0.as_ref()?;
        Some(match &self.report.roi {
            Some(roi) => roi.to_full_grid(y0),
            None => y0.clone(),
        })
    }
}

/// Why a stage failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StageError {
    /// The configuration is out of range.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The heart mesh is structurally invalid (the source names the element).
    #[error("the heart mesh is invalid")]
    Heart(#[from] MeshError),
    /// The heart mesh's element sets do not name wall and leaflets (the source says
    /// which sets there are).
    #[error("the heart mesh's element sets must name the aortic wall and the three leaflets")]
    Parts(#[from] PartsError),
    /// The segmenter failed.
    #[error(transparent)]
    Segmenter(#[from] SegmenterError),
    /// Post-processing failed.
    #[error(transparent)]
    Postprocess(#[from] PostprocessError),
    /// The meshing core failed.
    #[error(transparent)]
    Mesh(#[from] MeshStageError),
    /// The heart mesh does not overlap the input's grid (the message gives both boxes and
    /// whether the LPS↔RAS flip would help).
    #[error("{0}")]
    Frame(String),
}

/// What was computed before a stage failed (for a caller that writes it out for
/// diagnosis).
#[derive(Clone, Debug, Default)]
pub struct Partial {
    /// y0, when it was made.
    pub y0: Option<Volume<u8>>,
    /// y_ca2, when post-processing ran.
    pub y_ca2: Option<Volume<u8>>,
    /// The report up to the failure.
    pub report: CalcifyReport,
}

/// A failed [`calcify`]: the stage, the error (which names what and where), and what was
/// computed before.
#[derive(Debug, thiserror::Error)]
#[error("{error}")]
pub struct CalcifyError {
    /// The stage that failed: `check_inputs`, `segment`, `postprocess`, `prepare`,
    /// `background`, `dmtet`, `remesh`, `tetrahedralize`, `assemble`.
    pub stage: &'static str,
    /// Why.
    pub error: Box<StageError>,
    /// What was computed before.
    pub partial: Box<Partial>,
}

/// [`calcify_with`] with the built-in segmenter.
pub fn calcify(input: Input<'_>, heart: &VolumeMesh, config: &Config) -> Result<Calcified, CalcifyError> {
    calcify_with(input, heart, config, Hooks::default())
}

/// Algorithm 1 on `input` and `heart` with `config` (see the [module docs](self)).
pub fn calcify_with(
    input: Input<'_>,
    heart: &VolumeMesh,
    config: &Config,
    hooks: Hooks<'_>,
) -> Result<Calcified, CalcifyError> {
    // a heart in LPS is meshed in the image's frame and given back in its own
    let frame = config.heart.frame;
    let flipped;
    let heart = if frame == HeartFrame::Ras {
        heart
    } else {
        let mut h = heart.clone();
        h.nodes.iter_mut().for_each(|p| *p = frame.to_ras(*p));
        flipped = h;
        &flipped
    };
    let mut out = calcify_in_image_frame(input, heart, config, hooks)?;
    if frame != HeartFrame::Ras {
        out.mesh.nodes.iter_mut().for_each(|p| *p = frame.to_ras(*p));
        out.calc_surface.vertices.iter_mut().for_each(|p| *p = frame.to_ras(*p));
        // the report's positions are in the heart's frame too (message texts stay in the
        // image's, which they name)
        if let Some(m) = out.report.mesh.as_mut() {
            m.metrics.slivers.worst.iter_mut().for_each(|t| t.centroid_mm = frame.to_ras(t.centroid_mm));
        }
    }
    Ok(out)
}

/// [`calcify_with`] on a heart in the image's frame.
fn calcify_in_image_frame(
    input: Input<'_>,
    heart: &VolumeMesh,
    config: &Config,
    hooks: Hooks<'_>,
) -> Result<Calcified, CalcifyError> {
    let mut run = Run { partial: Partial::default() };
    let check = run.stage("check_inputs", || check_inputs(input, heart, config))?;
    let roles = check.roles.roles.clone();
    // ---- the valve's region of interest: every later stage works on this crop
    let t = Instant::now();
    // (a given segmentation is kept whole: post-processing reports what lies outside its
    // own box, and a mask costs little)
    let roi = match input {
        Input::Image(v) => roi::valve_roi(v.dims, v.affine(), heart, &roles, config),
        Input::Segmentation(_) | Input::Fine(_) => None,
    };
    let cropped_image = match (input, &roi) {
        (Input::Image(v), Some(r)) => Some(roi::crop(v, r)),
        _ => None,
    };
    run.time("roi", t);
    run.partial.report.roi = roi.clone();
    // ---- y0
    let y0 = match input {
        Input::Image(img) => Some(run.segment(cropped_image.as_ref().unwrap_or(img), heart, config, hooks)?),
        Input::Segmentation(s) => Some(s.binary()),
        Input::Fine(_) => None,
    };
    drop(cropped_image);
    run.partial.y0 = y0.clone();
    // ---- y_ca2
    let mut post_report = None;
    if let (Some(y0), true) = (&y0, config.postprocess.enabled) {
        let mut params = config.postprocess.params.clone();
        params.upsample = fine_factor(y0.spacing(), params.upsample, config.postprocess.fine_spacing_mm);
        let post =
            run.stage("postprocess", || Ok(postprocess::postprocess(y0, heart, &config.mesh.parts, &params)?))?;
        run.partial.report.warnings.extend(post.report.warnings.iter().cloned());
        run.partial.y_ca2 = Some(post.y_ca2);
        post_report = Some(post.report);
    }
    // ---- the meshing core, and beside it the post-processing's metrics (they read only
    // y0, y_ca2 and the heart: `side`) and the caller's work
    let y_ca2 = run.partial.y_ca2.take();
    let beside_meshing = || {
        let metrics = || {
            let (y0, y_ca2, report) = (y0.as_ref()?, y_ca2.as_ref()?, post_report?);
            let t = Instant::now();
            let tissue = boundary_surface(heart, |c| roles.get(c).is_some_and(|r| *r != Role::Other));
            let summary = postprocess_summary(y0, y_ca2, report, &TriangleBvh::new(&tissue));
            Some((summary, t.elapsed().as_secs_f64()))
        };
        let summary = metrics();
        if let Some(work) = hooks.beside_meshing {
            work();
        }
        summary
    };
    let (summary, out) =
        side::beside(beside_meshing, || run.mesh(input, y0.as_ref(), y_ca2.as_ref(), heart, check, config));
    let out = match out {
        Ok(out) => {
            add_postprocess_summary(&mut run.partial, y_ca2, summary);
            out
        }
        Err(mut e) => {
            // the failed meshing core's partial results keep y_ca2 and the metrics
            add_postprocess_summary(&mut e.partial, y_ca2, summary);
            return Err(e);
        }
    };
    let mut report = run.partial.report;
    report.warnings.extend(out.report.warnings.iter().cloned());
    report.failed_checks = out.report.metrics.failure.clone();
    report.success = out.report.metrics.success;
    let meshed = run.partial.y_ca2.or(out.y_ca2);
    let reference = match input {
        Input::Image(v) => Some(*v.affine()),
        Input::Segmentation(m) => Some(m.affine()),
        Input::Fine(_) => None,
    };
    report.y_ca2_grid = meshed.as_ref().map(|y| fine_grid(y, reference));
    report.mesh = Some(out.report);
    Ok(Calcified { mesh: out.mesh, calc_surface: out.calc_surface, y0, y_ca2: meshed, report })
}

/// `y_ca2` and the post-processing's metrics (with their time, listed after the
/// post-processing's) into `partial`.
fn add_postprocess_summary(
    partial: &mut Partial,
    y_ca2: Option<Volume<u8>>,
    summary: Option<(PostprocessSummary, f64)>,
) {
    partial.y_ca2 = y_ca2;
    if let Some((summary, seconds)) = summary {
        let timings = &mut partial.report.timings;
        let at = timings.iter().position(|t| t.stage == "postprocess").map_or(timings.len(), |i| i + 1);
        timings.insert(at, StageTime { stage: "postprocess_metrics".into(), seconds });
        partial.report.postprocess = Some(summary);
    }
}

/// The configuration is in range, the heart mesh is sound where it matters and its sets
/// name the tissue ([`check_heart`]), and it overlaps the input's grid (else the error
/// gives both boxes and whether the LPS↔RAS flip would help).
fn check_inputs(input: Input<'_>, heart: &VolumeMesh, config: &Config) -> Result<HeartCheck, StageError> {
    let _span = tracing::info_span!("check_inputs").entered();
    config.validate()?;
    // every stage takes boundaries of the heart's parts: match its faces once
    calcmesh_mesh::topology::index_faces(heart);
    let check = check_heart(heart, &config.mesh.parts, &config.heart).map_err(|e| match e {
        HeartError::Structure(m) => StageError::Heart(m),
        HeartError::Parts(p) => StageError::Parts(p),
        e => StageError::Mesh(e.into()),
    })?;
    let (dims, affine) = match input {
        Input::Image(v) => (v.dims, *v.affine()),
        Input::Segmentation(m) | Input::Fine(m) => m.grid(),
    };
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for corner in 0..8 {
        let pick = |d: usize| if corner >> d & 1 == 0 { -0.5 } else { dims[d] as f64 - 0.5 };
        let p = affine.apply([pick(0), pick(1), pick(2)]);
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    if let Some(problem) = overlap_problem(heart, (lo, hi), config.heart.frame) {
        return Err(StageError::Frame(problem));
    }
    Ok(check)
}

/// One calcify run's bookkeeping: timings and what was computed so far.
struct Run {
    partial: Partial,
}

impl Run {
    fn time(&mut self, stage: &str, since: Instant) {
        self.partial.report.timings.push(StageTime { stage: stage.into(), seconds: since.elapsed().as_secs_f64() });
    }

    fn fail(&mut self, stage: &'static str, error: StageError) -> CalcifyError {
        CalcifyError { stage, error: Box::new(error), partial: Box::new(std::mem::take(&mut self.partial)) }
    }

    /// Runs a stage, timed; its error is tagged with the stage. (The stage opens its own
    /// span, named after it.)
    fn stage<T>(&mut self, name: &'static str, f: impl FnOnce() -> Result<T, StageError>) -> Result<T, CalcifyError> {
        let t = Instant::now();
        let r = f();
        self.time(name, t);
        r.map_err(|e| self.fail(name, e))
    }

    /// y0 of `img` by the hooks' segmenter, else the configured one.
    fn segment(
        &mut self,
        img: &Volume<f32>,
        heart: &VolumeMesh,
        config: &Config,
        hooks: Hooks<'_>,
    ) -> Result<Volume<u8>, CalcifyError> {
        let threshold = ThresholdSegmenter(&config.segment.threshold);
        let segmenter: &dyn Segmenter = match (hooks.segmenter, config.segment.method) {
            (Some(s), _) => s,
            (None, SegmentMethod::Threshold) => &threshold,
            (None, SegmentMethod::Unet) => {
                let e = SegmenterError::Other(
                    "[segment] method = \"unet\": the U-Net segmenter is not built in; pass it to calcify_with \
                     (calcmesh_unet), or use method = \"threshold\""
                        .into(),
                );
                return Err(self.fail("segment", e.into()));
            }
        };
        let t = Instant::now();
        let seg = self.stage("segment", || {
            let _span = tracing::info_span!("segment").entered();
            Ok(segmenter.segment(img, heart, &config.mesh.parts)?)
        })?;
        let summary = segment_summary(&seg.y0, segmenter.name(), t.elapsed().as_secs_f64(), seg.threshold);
        self.partial.report.segment = Some(summary);
        Ok(seg.y0)
    }

    /// The meshing core on y_ca2 (post-processed), the fine input, or y0 resampled.
    fn mesh(
        &mut self,
        input: Input<'_>,
        y0: Option<&Volume<u8>>,
        y_ca2: Option<&Volume<u8>>,
        heart: &VolumeMesh,
        check: HeartCheck,
        config: &Config,
    ) -> Result<MeshOutput, CalcifyError> {
        let mut params = config.mesh.clone();
        let t = Instant::now();
        let result = match (y_ca2, input) {
            (Some(y), _) => {
                // y_ca2 is on the fine grid; the offset counts in image voxels
                params.resample_factor = 1;
                if params.image_spacing_mm.is_none() {
                    let sp = y0.map_or([1.0; 3], |v| v.spacing());
                    params.image_spacing_mm = Some(sp[0].min(sp[1]).min(sp[2]));
                }
                mesh_stage::mesh_checked(y, heart, check, &params)
            }
            (None, Input::Fine(f)) => {
                params.resample_factor = 1;
                match f {
                    Mask::F32(v) => mesh_stage::mesh_checked(v, heart, check, &params),
                    Mask::U8(v) => mesh_stage::mesh_checked(v, heart, check, &params),
                }
            }
            (None, _) => {
                let y0 = y0.expect("y0 without a fine input");
                let k = fine_factor(y0.spacing(), params.resample_factor, config.postprocess.fine_spacing_mm);
                if k < params.resample_factor && params.image_spacing_mm.is_none() {
                    // the mesher's default (3 × the input's spacing / factor) takes a factor
                    // below 3 for a finer input; this input is y0, on the image grid
                    let sp = y0.spacing();
                    params.image_spacing_mm = Some(sp[0].min(sp[1]).min(sp[2]));
                }
                params.resample_factor = k;
                mesh_stage::mesh_checked(y0, heart, check, &params)
            }
        };
        match result {
            Ok(out) => {
                for s in &out.report.stages {
                    self.partial.report.timings.push(StageTime { stage: s.stage.clone(), seconds: s.seconds });
                }
                Ok(out)
            }
            Err(e) => {
                let stage = e.stage();
                let seconds = t.elapsed().as_secs_f64();
                self.partial.report.timings.push(StageTime { stage: format!("mesh (failed in {stage})"), seconds });
                Err(self.fail(stage, e.into()))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_unet_configuration_without_its_segmenter_says_what_to_do() {
        let p =
            calcmesh_phantom::generate(&calcmesh_phantom::PhantomParams { size: 32, ..Default::default() }).unwrap();
        let mut c = Config::default();
        c.segment.method = SegmentMethod::Unet;
        let e = calcify(Input::Image(&p.image), &p.heart, &c).unwrap_err();
        assert_eq!(e.stage, "segment");
        assert!(e.to_string().contains("calcify_with"), "{e}");
    }

    #[test]
    fn an_lps_heart_gives_the_ras_result_in_lps_and_without_the_flag_is_told_to_flip() {
        let p =
            calcmesh_phantom::generate(&calcmesh_phantom::PhantomParams { size: 48, ..Default::default() }).unwrap();
        // the case moved away from the origin, as scanners place images: the flip then misses
        let shift = [120.0, 90.0, 0.0];
        let mut heart = p.heart.clone();
        heart.nodes.iter_mut().for_each(|q| *q = [q[0] + shift[0], q[1] + shift[1], q[2]]);
        let a = p.truth_fine.affine();
        let t = a.translation();
        let moved = calcmesh_mesh::Affine::from_parts(a.linear(), [t[0] + shift[0], t[1] + shift[1], t[2]]);
        let fine = Volume::from_data(p.truth_fine.dims, moved, p.truth_fine.data.clone()).unwrap();
        let mut lps = heart.clone();
        lps.nodes.iter_mut().for_each(|q| *q = HeartFrame::Lps.to_ras(*q));
        let input = Input::Fine(Mask::U8(&fine));
        let ras = calcify(input, &heart, &Config::default()).unwrap();
        let mut c = Config::default();
        c.heart.frame = HeartFrame::Lps;
        let out = calcify(input, &lps, &c).unwrap();
        // the heart's nodes come back bit for bit, and the calcification is the RAS run's, flipped
        assert_eq!(out.mesh.nodes[..lps.num_nodes()], lps.nodes[..]);
        assert_eq!(out.mesh.num_nodes(), ras.mesh.num_nodes());
        for (a, b) in out.mesh.nodes.iter().zip(&ras.mesh.nodes) {
            assert_eq!(*a, HeartFrame::Lps.to_ras(*b));
        }
        assert_eq!(out.mesh.connectivity, ras.mesh.connectivity);
        // the same heart without the flag: the error gives the boxes and the fix
        let e = calcify(input, &lps, &Config::default()).unwrap_err();
        assert_eq!(e.stage, "check_inputs");
        let t = e.to_string();
        assert!(t.contains("--heart-frame lps") && t.contains("bounding box"), "{t}");
    }

    #[test]
    fn the_crop_around_the_valve_gives_what_the_whole_image_gives() {
        // a 120 mm field of view: the valve's crop is a fraction of it
        let params = calcmesh_phantom::PhantomParams { size: 80, spacing: 1.5, seed: 5, ..Default::default() };
        let p = calcmesh_phantom::generate(&params).unwrap();
        let crop = calcify(Input::Image(&p.image), &p.heart, &Config::default()).unwrap();
        let mut whole_cfg = Config::default();
        whole_cfg.roi.enabled = false;
        let whole = calcify(Input::Image(&p.image), &p.heart, &whole_cfg).unwrap();
        let roi = crop.report.roi.clone().expect("a crop");
        assert!(roi.fraction() < 0.6, "{roi:?}");
        assert!(whole.report.roi.is_none());
        // y0 is the crop, with the affine that places it; on the whole grid it is the whole run's
        let y0 = crop.y0.as_ref().unwrap();
        assert_eq!(y0.dims, roi.dims);
        assert_eq!(y0.voxel_to_world([0.0; 3]), p.image.voxel_to_world(roi.lo.map(|x| x as f64)));
        assert!(crop.y0_full_grid().unwrap().data == whole.y0.as_ref().unwrap().data);
        assert!(whole.y0.as_ref().unwrap().data.iter().any(|&v| v != 0));
        // the same y_ca2 and the same mesh, node for node
        assert_eq!(crop.y_ca2.as_ref().unwrap().data, whole.y_ca2.as_ref().unwrap().data);
        assert_eq!(crop.report.y_ca2_grid, whole.report.y_ca2_grid);
        assert_eq!(crop.mesh.nodes, whole.mesh.nodes);
        assert_eq!(crop.mesh.connectivity, whole.mesh.connectivity);
    }

    #[test]
    fn a_lowered_fine_factor_still_counts_the_offset_in_image_voxels() {
        let p =
            calcmesh_phantom::generate(&calcmesh_phantom::PhantomParams { size: 48, seed: 2, ..Default::default() })
                .unwrap();
        let mut c = Config::default();
        c.postprocess.enabled = false;
        // a target of the image's own spacing: y0 is meshed on its own grid (factor 1)
        c.postprocess.fine_spacing_mm = 1.25;
        let out = calcify(Input::Segmentation(Mask::U8(&p.truth)), &p.heart, &c).unwrap();
        assert_eq!(out.report.y_ca2_grid.as_ref().unwrap().factor, Some(1));
        let mesh = out.report.mesh.as_ref().unwrap();
        let bg = mesh.stages.iter().find(|s| s.stage == "background").unwrap();
        let offset = bg.values["offset_mm"];
        assert!((offset - 10.0 * 1.25).abs() < 1e-6, "offset {offset} mm: 10 image voxels of 1.25 mm");
    }

    #[test]
    fn an_invalid_configuration_fails_in_check_inputs_before_any_work() {
        let p =
            calcmesh_phantom::generate(&calcmesh_phantom::PhantomParams { size: 32, ..Default::default() }).unwrap();
        let mut c = Config::default();
        c.mesh.opt.iterations = 1_000_000_000;
        let e = calcify(Input::Image(&p.image), &p.heart, &c).unwrap_err();
        assert_eq!(e.stage, "check_inputs");
        assert!(e.to_string().contains("iterations") && e.partial.y0.is_none(), "{e}");
    }
}
