//! `calcmesh run`: the paper's Algorithm 1 end to end, and the code path `mesh` and
//! `demo` share.
//!
//! ```text
//! read_inputs ─► segment (threshold; skipped with --seg) ─► y0
//!   ─► postprocess (PostProcessCa2Seg; skipped with --no-postprocess or a --fine seg) ─► y_ca2
//!   ─► mesh_stage::mesh: prepare, background, dmtet (+opt), remesh, tetrahedralize, assemble, metrics
//!   ─► write_outputs ─► report (pictures, report.html, report.json)
//! ```
//!
//! Every stage is timed; the breakdown, the peak memory, every stage report and every
//! warning go into `report.json` and `report.html`. A failing stage ends the run with
//! both reports naming the stage and the reason, a non-zero exit, and no mesh file in the
//! output folder (files of an earlier run there are removed when the run starts; the
//! masks y0/y_ca2 that were computed before the failure are kept for diagnosis). Every
//! file is written atomically (temporary file + rename).
//!
//! The user's files are never touched: before anything is read or written,
//! [`Job::check_outputs`] refuses a run whose output names resolve to one of its inputs
//! (the same path, a symlink, a hard link), so the clean-up of an earlier run's outputs
//! can never remove an input. The one exception is `config.toml` when it *is* the
//! `--config` file (a rerun with `--config OUT/config.toml --out OUT`): it is then left as
//! it is, comments and all, and not written. Temporary files that an interrupted run left
//! in the folder (`.NAME.tmp-PID` of a process that no longer runs) are removed.

use crate::mesh_cmd::{failed_stage, Config, SegmentMethod, StageFlags};
use crate::progress::Stages;
use anyhow::{Context, Result};
use calcmesh_io::{image, mesh_io, nifti, surface_io};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::{TriSurface, Volume, VolumeMesh};
use calcmesh_pipeline::mesh_stage::{self, MeshOutput, MeshReport};
use calcmesh_pipeline::parts::Role;
use calcmesh_pipeline::postprocess::{self, PostprocessReport};
use calcmesh_pipeline::report::Warning;
use calcmesh_pipeline::seg_metrics;
use calcmesh_pipeline::segment::{self, SegmentReport};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The calcified mesh files.
pub const MESH_FILES: [&str; 3] = ["calcified.inp", "calcified.vtu", "calcified.msh"];
/// The calcification surface.
pub const SURFACE_FILE: &str = "calcification_surface.ply";
/// y0, the segmentation at image resolution.
pub const Y0_FILE: &str = "y0.nii.gz";
/// y_ca2, the post-processed segmentation on the fine grid.
pub const YCA2_FILE: &str = "y_ca2.nii.gz";
/// The effective configuration.
pub const CONFIG_FILE: &str = "config.toml";
/// The machine-readable report.
pub const REPORT_JSON: &str = "report.json";
/// The report for people.
pub const REPORT_HTML: &str = "report.html";

/// Every file a run may write into its output folder.
pub const OUTPUT_FILES: [&str; 9] = [
    MESH_FILES[0],
    MESH_FILES[1],
    MESH_FILES[2],
    SURFACE_FILE,
    Y0_FILE,
    YCA2_FILE,
    CONFIG_FILE,
    REPORT_JSON,
    REPORT_HTML,
];

/// Arguments of `calcmesh run`.
#[derive(Clone, Debug, clap::Args)]
pub struct RunArgs {
    /// CTA image in HU (NIfTI/NRRD/MetaImage).
    #[arg(long)]
    pub image: PathBuf,
    /// Heart mesh (.inp, .vtu, .vtk, .msh) in the image's world frame (RAS, mm), with
    /// element sets naming the aortic wall and the three leaflets (see [mesh.parts]).
    #[arg(long)]
    pub heart: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Use this calcification segmentation instead of segmenting the image (image
    /// resolution, ≥ 0.5 is calcium; with --fine: a y_ca2 on the 3× grid).
    #[arg(long)]
    pub seg: Option<PathBuf>,
    /// The --seg segmentation is y_ca2 already (3× grid): no post-processing, no
    /// resampling.
    #[arg(long, requires = "seg")]
    pub fine: bool,
    /// Configuration file (TOML; tables [segment], [postprocess], [mesh]; see
    /// config.toml in any output folder for every key).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Overrides of the configuration.
    #[command(flatten)]
    pub flags: StageFlags,
}

/// One run: inputs, configuration, output folder.
#[derive(Clone, Debug)]
pub struct Job {
    /// The command, for the report (`run`, `mesh`, `demo`).
    pub command: &'static str,
    /// The CTA (required to segment; otherwise only drawn).
    pub image: Option<PathBuf>,
    /// The heart mesh.
    pub heart: PathBuf,
    /// A segmentation to use instead of segmenting.
    pub seg: Option<PathBuf>,
    /// The segmentation is y_ca2 already.
    pub seg_fine: bool,
    /// Output folder.
    pub out: PathBuf,
    /// Effective configuration.
    pub config: Config,
    /// Where the configuration file came from, if any.
    pub config_file: Option<PathBuf>,
    /// The memory budget of each read.
    pub limits: calcmesh_io::limits::Limits,
    /// No progress bars, no summary.
    pub quiet: bool,
}

impl Job {
    /// The inputs, by role.
    fn inputs(&self) -> calcmesh_io::outputs::InputFiles {
        let mut f = calcmesh_io::outputs::InputFiles::new();
        f.add_opt("image", self.image.as_deref())
            .add("heart mesh", &self.heart)
            .add_opt("segmentation", self.seg.as_deref())
            .add_opt("configuration", self.config_file.as_deref());
        if let Some(m) = &self.config.segment.model {
            f.add("U-Net model", m);
        }
        f
    }

    /// Refuses the run when any file it may write into the output folder is one of its
    /// inputs (through symlinks and hard links too), before anything is read or written;
    /// `config.toml` may be the `--config` file, which is then kept and not written.
    pub fn check_outputs(&self) -> Result<()> {
        let inputs = self.inputs();
        for name in OUTPUT_FILES {
            let p = self.out.join(name);
            if name == CONFIG_FILE && self.config_is_output() {
                continue;
            }
            inputs.check(&p).with_context(|| format!("--out {}", self.out.display()))?;
        }
        Ok(())
    }

    /// True when `OUT/config.toml` is the `--config` file itself.
    fn config_is_output(&self) -> bool {
        let Some(cf) = &self.config_file else { return false };
        let mut f = calcmesh_io::outputs::InputFiles::new();
        f.add("configuration", cf);
        f.find(&self.out.join(CONFIG_FILE)).is_some()
    }
}

/// Prints an image reader's warnings (a guessed affine, a negative voxel size, ...) once,
/// on stderr; `run` also puts them in the report.
pub fn warn_image(img: &calcmesh_io::image::Image, role: &str) {
    for w in &img.header.warnings {
        tracing::warn!("the {role}: {w}");
    }
}

/// What a successful run produced.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// Every check passed.
    pub success: bool,
    /// The report for people.
    pub html: PathBuf,
    /// The report.
    pub report: RunReport,
}

/// Seconds of one stage.
#[derive(Clone, Debug, Serialize, schemars::JsonSchema)]
pub struct StageTime {
    /// Stage name.
    pub stage: String,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// A mask's size and its distance to the heart.
#[derive(Clone, Debug, Default, Serialize, schemars::JsonSchema)]
pub struct MaskStats {
    /// Foreground voxels.
    pub voxels: usize,
    /// Volume, mm³.
    pub volume_mm3: f64,
    /// 26-connected components (inside the working box for y0).
    pub components: usize,
    /// CD_heart (mm): mean distance of the mask's surface to the heart surface.
    pub cd_heart_mm: Option<f64>,
}

/// Post-processing before and after (the numbers the paper's Table 1 bottom compares,
/// without a ground truth).
#[derive(Clone, Debug, Serialize, schemars::JsonSchema)]
pub struct PostprocessSummary {
    /// y0.
    pub before: MaskStats,
    /// y_ca2.
    pub after: MaskStats,
    /// Dice of y_ca2 with y0 sampled onto y_ca2's grid (how much post-processing
    /// changed the segmentation).
    pub dice_with_input: Option<f64>,
    /// Islands removed for their volume.
    pub islands_removed: usize,
    /// Components removed for their distance to the heart.
    pub far_components_removed: usize,
    /// The stage's full report.
    pub report: PostprocessReport,
}

/// What the U-Net segmentation did.
#[derive(Clone, Debug, Default, Serialize, schemars::JsonSchema)]
pub struct UnetSegmentReport {
    /// The model (a file, or the built-in phantom model).
    pub model: String,
    /// Foreground voxels of y0.
    pub voxels: usize,
    /// Connected components of y0 (26-connectivity).
    pub components: usize,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// Where the inputs came from.
#[derive(Clone, Debug, Default, Serialize, schemars::JsonSchema)]
pub struct Inputs {
    /// CTA image.
    pub image: Option<String>,
    /// Heart mesh.
    pub heart: String,
    /// Given segmentation.
    pub segmentation: Option<String>,
    /// `image` (y0), `fine` (y_ca2) or `none` (segmented here).
    pub segmentation_grid: String,
    /// How y0 was made when it was segmented here: `adaptive threshold` or `U-Net (MODEL)`;
    /// `None` with a given segmentation.
    pub segmenter: Option<String>,
    /// Configuration file.
    pub config: Option<String>,
}

/// The version of `report.json`'s layout ([`RunReport::schema_version`]): raised whenever
/// a field is renamed, removed or changes meaning. Its JSON Schema is
/// `docs/report.schema.json`.
pub const REPORT_SCHEMA_VERSION: u32 = 1;

/// `report.json`: what a `run`, `mesh` or `demo` did. Every length is in mm, volume in
/// mm³, time in seconds. The metrics of the meshing core (`mesh.metrics`) compare the
/// calcification mesh with y_ca2, the post-processed segmentation on the 3× grid, not
/// with a ground truth.
#[derive(Clone, Debug, Default, Serialize, schemars::JsonSchema)]
pub struct RunReport {
    /// The layout's version ([`REPORT_SCHEMA_VERSION`]; JSON Schema in
    /// `docs/report.schema.json`).
    pub schema_version: u32,
    /// calcmesh version.
    pub calcmesh_version: String,
    /// `run`, `mesh` or `demo`.
    pub command: String,
    /// Every stage ran and the mesh passed every check.
    pub success: bool,
    /// The stage that failed, if one did.
    pub failed_stage: Option<String>,
    /// Why it failed.
    pub error: Option<String>,
    /// Inputs.
    pub inputs: Inputs,
    /// Files written into the output folder.
    pub outputs: Vec<String>,
    /// Rayon threads.
    pub threads: usize,
    /// Per-stage wall time, in the order they ran.
    pub timings: Vec<StageTime>,
    /// Whole run, seconds.
    pub total_seconds: f64,
    /// Peak resident memory (Linux VmHWM), MiB; `null` where it cannot be read.
    pub peak_memory_mib: Option<f64>,
    /// The checks that failed (empty on success).
    pub failed_checks: Vec<String>,
    /// Segmentation by the threshold.
    pub segment: Option<SegmentReport>,
    /// Segmentation by the U-Net.
    pub segment_unet: Option<UnetSegmentReport>,
    /// Post-processing.
    pub postprocess: Option<PostprocessSummary>,
    /// The meshing core.
    pub mesh: Option<MeshReport>,
    /// The grid of the y_ca2.nii.gz written (a crop of the 3× grid), when one was.
    pub y_ca2_grid: Option<FineGrid>,
    /// The pictures of report.html.
    pub pictures: Vec<PictureInfo>,
    /// Every stage's warnings.
    pub warnings: Vec<Warning>,
}

/// Where `y_ca2.nii.gz` lies: it is a crop of the 3× grid of the image (of y0 with
/// `--seg`), around the heart, not that whole grid.
#[derive(Clone, Debug, Default, Serialize, schemars::JsonSchema)]
pub struct FineGrid {
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Its voxel → world (RAS, mm) affine, row-major 4 × 4 (also in the file's header).
    pub affine: [[f64; 4]; 4],
    /// The voxel of the image's 3× grid that is its voxel (0, 0, 0): crop index
    /// `[i, j, k]`, so fine voxel `v` is voxel `v + offset` of the full 3× grid. `null`
    /// when the two grids are not aligned (a `--fine` segmentation on its own grid).
    pub offset_in_3x_grid: Option<[i64; 3]>,
}

/// One picture of report.html.
#[derive(Clone, Debug, Serialize, schemars::JsonSchema)]
pub struct PictureInfo {
    /// Its anchor in report.html.
    pub id: String,
    /// Width × height, pixels.
    pub size: [usize; 2],
    /// PNG size, bytes.
    pub png_bytes: usize,
    /// Wall time to draw and encode it, seconds (slices and 3-D are drawn in parallel).
    pub seconds: f64,
}

struct Failed {
    stage: String,
    error: anyhow::Error,
}

fn fail(stage: &str) -> impl FnOnce(anyhow::Error) -> Failed + '_ {
    move |error| Failed { stage: stage.to_string(), error }
}

/// Everything computed so far (what the pictures and the failure report can use).
#[derive(Default)]
pub struct State {
    /// The CTA.
    pub image: Option<Volume<f32>>,
    /// The heart.
    pub heart: Option<VolumeMesh>,
    /// Role per heart cell.
    pub roles: Option<Vec<Role>>,
    /// Boundary surface of the heart (valve tissue and LV), with provenance.
    pub heart_surface: Option<TriSurface>,
    /// The segmentation read from --seg.
    pub seg_input: Option<Volume<f32>>,
    /// y0.
    pub y0: Option<Volume<u8>>,
    /// y_ca2 from post-processing.
    pub y_ca2: Option<Volume<u8>>,
    /// The meshing core's output.
    pub mesh: Option<MeshOutput>,
}

/// Files written by this run, removed again if a later write fails or the run fails.
struct Outputs {
    written: Vec<PathBuf>,
    done: bool,
}

impl Outputs {
    fn write(&mut self, p: PathBuf, r: impl FnOnce(&Path) -> Result<(), calcmesh_io::IoError>) -> Result<()> {
        r(&p)?;
        self.written.push(p);
        Ok(())
    }
}

impl Drop for Outputs {
    fn drop(&mut self) {
        if !self.done {
            for p in &self.written {
                let _ = std::fs::remove_file(p);
            }
        }
    }
}

struct Ctx<'a> {
    job: &'a Job,
    stages: &'a Stages,
    times: Vec<StageTime>,
}

impl Ctx<'_> {
    /// Runs a stage: progress, timing, error tagged with the stage.
    fn stage<T>(&mut self, name: &'static str, f: impl FnOnce() -> Result<T>) -> Result<T, Failed> {
        self.stages.start(name);
        let t = Instant::now();
        let r = f();
        self.times.push(StageTime { stage: name.to_string(), seconds: t.elapsed().as_secs_f64() });
        r.map_err(fail(name))
    }
}

/// The stages `job` runs, in order (the progress lines).
fn stage_names(job: &Job) -> Vec<&'static str> {
    let mut names = vec!["read_inputs"];
    if job.seg.is_none() {
        names.push("segment");
    }
    if postprocess_runs(job) {
        names.push("postprocess");
    }
    names.extend(["prepare", "background", "dmtet"]);
    if job.config.mesh.remesh.enabled {
        names.push("remesh");
    }
    names.extend(["tetrahedralize", "write_outputs", "report"]);
    names
}

fn postprocess_runs(job: &Job) -> bool {
    job.config.postprocess.enabled && !job.seg_fine
}

/// Peak resident set size of this process (Linux `VmHWM`), MiB.
pub fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Removes what an earlier run left in `out`: its outputs (so a failed run leaves no
/// mesh that looks like its own) and the temporary files of an interrupted write. Only
/// after [`Job::check_outputs`]: none of these names is an input.
fn remove_stale_outputs(out: &Path) -> Vec<PathBuf> {
    let names = MESH_FILES.iter().chain(&[SURFACE_FILE, Y0_FILE, YCA2_FILE, REPORT_JSON, REPORT_HTML]);
    for n in names {
        let p = out.join(n);
        if p.is_file() {
            let _ = std::fs::remove_file(&p);
        }
    }
    calcmesh_io::atomic::remove_stale_temps(out, &OUTPUT_FILES)
}

fn path_string(p: &Path) -> String {
    p.display().to_string()
}

/// Runs `job`; on a stage failure writes the reports and returns an error naming the
/// stage.
pub fn run(job: &Job) -> Result<Outcome> {
    let t0 = Instant::now();
    let names = stage_names(job);
    let stages = Stages::new(&names, job.quiet);
    let out = &job.out;
    job.check_outputs()?;
    std::fs::create_dir_all(out).with_context(|| format!("creating the output folder {}", out.display()))?;
    let stale_temps = remove_stale_outputs(out);
    let config_text = job.config.to_toml(job.command)?;
    let write_config = !job.config_is_output();
    if write_config {
        calcmesh_io::atomic::write_atomic(&out.join(CONFIG_FILE), |w| w.write_all(config_text.as_bytes()))
            .with_context(|| format!("writing {}", out.join(CONFIG_FILE).display()))?;
    }

    let mut report = RunReport {
        schema_version: REPORT_SCHEMA_VERSION,
        calcmesh_version: env!("CARGO_PKG_VERSION").to_string(),
        command: job.command.to_string(),
        inputs: Inputs {
            image: job.image.as_deref().map(path_string),
            heart: path_string(&job.heart),
            segmentation: job.seg.as_deref().map(path_string),
            segmentation_grid: match (&job.seg, job.seg_fine) {
                (None, _) => "none".into(),
                (Some(_), false) => "image".into(),
                (Some(_), true) => "fine".into(),
            },
            segmenter: job.seg.is_none().then(|| match job.config.segment.method {
                SegmentMethod::Unet => {
                    format!("U-Net ({})", crate::unet_gate::model_name(job.config.segment.model.as_deref()))
                }
                SegmentMethod::Threshold => "adaptive threshold".into(),
            }),
            config: job.config_file.as_deref().map(path_string),
        },
        threads: rayon::current_num_threads(),
        ..Default::default()
    };
    if !write_config {
        report.warnings.push(Warning {
            stage: "read_inputs".into(),
            code: "config_kept".into(),
            message: format!(
                "{} is the --config file: it is kept as it is and the effective configuration is not written over \
                 it (it is in report.html)",
                out.join(CONFIG_FILE).display()
            ),
        });
    }
    if !stale_temps.is_empty() {
        report.warnings.push(Warning {
            stage: "read_inputs".into(),
            code: "stale_temporary_files".into(),
            message: format!(
                "removed {} temporary file(s) an interrupted run had left: {}",
                stale_temps.len(),
                stale_temps.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
            ),
        });
    }
    let mut ctx = Ctx { job, stages: &stages, times: Vec::new() };
    let mut state = State::default();
    let mut outputs = Outputs { written: Vec::new(), done: false };
    let result = pipeline(&mut ctx, &mut state, &mut report)
        .and_then(|()| ctx.stage("write_outputs", || write_outputs(out, &state, &mut outputs)));
    if let Err(f) = &result {
        // no mesh from a failed run (the guard removes what this run wrote); the masks
        // computed before the failure are written for diagnosis
        drop(outputs);
        outputs = Outputs { written: Vec::new(), done: true };
        let _ = write_masks(out, &state, &mut outputs);
        report.failed_stage = Some(f.stage.clone());
        report.error = Some(format!("{:#}", f.error));
        report.success = false;
    } else {
        outputs.done = true;
    }
    report.outputs = write_config
        .then(|| CONFIG_FILE.to_string())
        .into_iter()
        .chain(outputs.written.iter().filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned())))
        .chain([REPORT_JSON.to_string(), REPORT_HTML.to_string()])
        .collect();

    // pictures and the reports (also for a failed run: what exists is drawn)
    stages.start("report");
    let t = Instant::now();
    let pictures = crate::pictures::render(&state, job, &ctx.times, t0.elapsed().as_secs_f64());
    ctx.times.push(StageTime { stage: "pictures".into(), seconds: t.elapsed().as_secs_f64() });
    let (pictures, picture_errors) = pictures;
    report.pictures = pictures
        .iter()
        .map(|p| PictureInfo { id: p.id.into(), size: [p.width, p.height], png_bytes: p.png.len(), seconds: p.seconds })
        .collect();
    for e in picture_errors {
        report.warnings.push(Warning { stage: "report".into(), code: "picture_failed".into(), message: e });
    }
    report.timings = ctx.times.clone();
    report.total_seconds = t0.elapsed().as_secs_f64();
    report.peak_memory_mib = peak_memory_mib().map(|m| (m * 10.0).round() / 10.0);
    let html = crate::report_html::html(&report, &pictures, &config_text);
    let html_path = out.join(REPORT_HTML);
    calcmesh_io::atomic::write_atomic(&html_path, |w| w.write_all(html.as_bytes()))
        .with_context(|| format!("writing {}", html_path.display()))?;
    write_json(&out.join(REPORT_JSON), &report)?;
    stages.finish();
    drop(stages);
    if !job.quiet {
        print_summary(&report);
    }
    match result {
        Ok(()) => Ok(Outcome { success: report.success, html: html_path, report }),
        Err(f) => Err(f.error).with_context(|| {
            format!("stage {} failed; see {} and {}", f.stage, out.join(REPORT_JSON).display(), html_path.display())
        }),
    }
}

/// Algorithm 1 up to the meshing core's output.
fn pipeline(ctx: &mut Ctx<'_>, st: &mut State, report: &mut RunReport) -> Result<(), Failed> {
    let job = ctx.job;
    let cfg = &job.config;
    let parts = &cfg.mesh.parts;
    // ---- read and check inputs
    let mut image_warnings: Vec<(&str, Vec<String>)> = Vec::new();
    let read = ctx.stage("read_inputs", || {
        // the readers' errors name the file: the context names its role
        let heart = mesh_io::read_mesh_with(&job.heart, &job.limits).context("reading the heart mesh")?;
        heart.validate().with_context(|| format!("the heart mesh {} is invalid", job.heart.display()))?;
        let roles = parts.classify(&heart).with_context(|| {
            format!(
                "the heart mesh {}: its element sets must name the aortic wall and the three leaflets \
                 (patterns in [mesh.parts])",
                job.heart.display()
            )
        })?;
        st.heart_surface = Some(boundary_surface(&heart, |c| roles.roles.get(c).is_some_and(|r| *r != Role::Other)));
        st.roles = Some(roles.roles);
        st.heart = Some(heart);
        if let Some(p) = &job.image {
            let img = image::read_image_with(p, &job.limits).context("reading the image")?;
            image_warnings.push(("image", img.header.warnings.clone()));
            st.image = Some(img.volume);
        }
        if let Some(p) = &job.seg {
            let seg = image::read_image_with(p, &job.limits).context("reading the segmentation")?;
            image_warnings.push(("segmentation", seg.header.warnings.clone()));
            st.seg_input = Some(seg.volume);
        }
        Ok(())
    });
    for (role, ws) in image_warnings {
        for w in ws {
            tracing::warn!("the {role}: {w}");
            report.warnings.push(Warning { stage: "read_inputs".into(), code: format!("{role}_header"), message: w });
        }
    }
    read?;
    let heart = st.heart.clone().expect("read above");

    // ---- y0
    if job.seg.is_none() && cfg.segment.method == SegmentMethod::Unet {
        let model = cfg.segment.model.as_deref();
        let t = Instant::now();
        let y0 = ctx.stage("segment", || {
            let img = st.image.as_ref().context("segmenting needs --image")?;
            crate::unet_gate::segment_volume(img, &heart, model)
        })?;
        let unet = UnetSegmentReport {
            model: crate::unet_gate::model_name(model),
            voxels: y0.data.iter().filter(|&&v| v != 0).count(),
            components: calcmesh_pipeline::morphology::label_components(&y0).count(),
            seconds: t.elapsed().as_secs_f64(),
        };
        ctx.stages.println(format!("segment: U-Net {}, {} voxels", unet.model, unet.voxels));
        report.segment_unet = Some(unet);
        st.y0 = Some(y0);
    } else if job.seg.is_none() {
        let seg = ctx.stage("segment", || {
            let img = st.image.as_ref().context("segmenting needs --image")?;
            Ok(segment::threshold(img, &heart, parts, &cfg.segment.threshold)?)
        })?;
        ctx.stages.println(format!(
            "segment: adaptive threshold {:.0} HU (lumen {:.0} ± {:.0} HU), {} voxels",
            seg.report.threshold_hu, seg.report.lumen_mean_hu, seg.report.lumen_sd_hu, seg.report.voxels
        ));
        report.segment = Some(seg.report);
        st.y0 = Some(seg.y0);
    } else if !job.seg_fine {
        st.y0 = st.seg_input.as_ref().map(|s| s.map(|v| u8::from(v >= 0.5)));
    }

    // ---- y_ca2
    if postprocess_runs(job) {
        let y0 = st.y0.as_ref().expect("y0 exists without --fine");
        let post =
            ctx.stage("postprocess", || Ok(postprocess::postprocess(y0, &heart, parts, &cfg.postprocess.params)?))?;
        let t = Instant::now();
        let bvh = TriangleBvh::new(st.heart_surface.as_ref().expect("read above"));
        let summary = postprocess_summary(y0, &post.y_ca2, post.report.clone(), &bvh);
        ctx.times.push(StageTime { stage: "postprocess_metrics".into(), seconds: t.elapsed().as_secs_f64() });
        ctx.stages.println(format!(
            "postprocess: {} → {} voxels on the {}× grid; CD_heart {} → {} mm",
            summary.before.voxels,
            summary.after.voxels,
            cfg.postprocess.params.upsample,
            fmt_opt(summary.before.cd_heart_mm),
            fmt_opt(summary.after.cd_heart_mm)
        ));
        for w in &post.report.warnings {
            report.warnings.push(Warning {
                stage: "postprocess".into(),
                code: "postprocess".into(),
                message: w.clone(),
            });
        }
        report.postprocess = Some(summary);
        st.y_ca2 = Some(post.y_ca2);
    }

    // ---- the meshing core
    let mut params = cfg.mesh.clone();
    ctx.stages.start("prepare");
    let t = Instant::now();
    let result = if let Some(y) = &st.y_ca2 {
        params.resample_factor = 1;
        if params.image_spacing_mm.is_none() {
            let sp = st.y0.as_ref().map_or([1.0; 3], |v| v.spacing());
            params.image_spacing_mm = Some(sp[0].min(sp[1]).min(sp[2]));
        }
        mesh_stage::mesh(y, &heart, &params)
    } else if job.seg_fine {
        params.resample_factor = 1;
        mesh_stage::mesh(st.seg_input.as_ref().expect("--fine needs --seg"), &heart, &params)
    } else {
        mesh_stage::mesh(st.y0.as_ref().expect("y0 exists"), &heart, &params)
    };
    let output = match result {
        Ok(o) => o,
        Err(e) => {
            let stage = failed_stage(&e);
            ctx.times
                .push(StageTime { stage: format!("mesh (failed in {stage})"), seconds: t.elapsed().as_secs_f64() });
            return Err(Failed { stage: stage.to_string(), error: anyhow::Error::new(e) });
        }
    };
    for s in &output.report.stages {
        ctx.times.push(StageTime { stage: s.stage.clone(), seconds: s.seconds });
    }
    report.warnings.extend(output.report.warnings.iter().cloned());
    report.failed_checks = output.report.metrics.failure.clone();
    report.success = output.report.metrics.success;
    report.mesh = Some(output.report.clone());
    let written = st.y_ca2.as_ref().or(output.y_ca2.as_ref());
    let reference = st.y0.as_ref().map(|v| *v.affine()).or(st.image.as_ref().map(|v| *v.affine()));
    report.y_ca2_grid = written.map(|y| fine_grid(y, reference));
    st.mesh = Some(output);
    Ok(())
}

/// [`FineGrid`] of `y`, its offset taken in the 3× grid of `reference`.
fn fine_grid(y: &Volume<u8>, reference: Option<calcmesh_mesh::Affine>) -> FineGrid {
    let offset = reference.and_then(|r| {
        let f = r.refined(3).inverse()?.apply(y.affine().apply([0.0; 3]));
        let o = f.map(|x| x.round());
        // aligned: the same voxel size and no fractional shift
        let same_size = (0..3).all(|a| (y.spacing()[a] - r.refined(3).spacing()[a]).abs() < 1e-6);
        (same_size && (0..3).all(|a| (f[a] - o[a]).abs() < 1e-3)).then(|| o.map(|x| x as i64))
    });
    FineGrid { dims: y.dims, affine: y.affine().0, offset_in_3x_grid: offset }
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |x| format!("{x:.3}"))
}

fn voxel_volume(v: &Volume<u8>) -> f64 {
    let l = v.affine().linear();
    calcmesh_mesh::Affine::from_parts(l, [0.0; 3]).determinant().abs()
}

/// Before/after numbers of post-processing.
pub fn postprocess_summary(
    y0: &Volume<u8>,
    y_ca2: &Volume<u8>,
    report: PostprocessReport,
    heart: &TriangleBvh,
) -> PostprocessSummary {
    let count = |v: &Volume<u8>| v.data.iter().filter(|&&x| x != 0).count();
    let (n0, n1) = (count(y0), count(y_ca2));
    let t = Instant::now();
    let (cd0, cd1) = rayon::join(|| seg_metrics::cd_heart(y0, heart), || seg_metrics::cd_heart(y_ca2, heart));
    tracing::debug!("CD_heart before/after in {:.3} s", t.elapsed().as_secs_f64());
    PostprocessSummary {
        before: MaskStats {
            voxels: n0,
            volume_mm3: n0 as f64 * voxel_volume(y0),
            components: report.input_components,
            cd_heart_mm: cd0,
        },
        after: MaskStats {
            voxels: n1,
            volume_mm3: n1 as f64 * voxel_volume(y_ca2),
            components: report.output_components,
            cd_heart_mm: cd1,
        },
        dice_with_input: dice_on_fine_grid(y0, y_ca2),
        islands_removed: report.small_islands_removed.components,
        far_components_removed: report.far_components_removed.components,
        report,
    }
}

/// Dice of `fine` with `coarse` sampled (nearest voxel) onto `fine`'s grid, visiting only
/// the fine voxels inside set coarse voxels; `None` when the grids are unusable.
pub fn dice_on_fine_grid(coarse: &Volume<u8>, fine: &Volume<u8>) -> Option<f64> {
    let inv = fine.affine().inverse()?;
    let (mut a, mut inter) = (0usize, 0usize);
    for (n, &v) in coarse.data.iter().enumerate() {
        if v == 0 {
            continue;
        }
        let c = coarse.ijk(n);
        // fine-index bounding box of the coarse voxel's extent (centre ± ½ voxel)
        let (mut lo, mut hi) = ([i64::MAX; 3], [i64::MIN; 3]);
        for corner in 0..8 {
            let q = [0, 1, 2].map(|a| c[a] as f64 + if corner >> a & 1 == 1 { 0.5 } else { -0.5 });
            let f = inv.apply(coarse.voxel_to_world(q));
            for a in 0..3 {
                lo[a] = lo[a].min(f[a].floor() as i64);
                hi[a] = hi[a].max(f[a].ceil() as i64);
            }
        }
        let clamp = |a: usize, x: i64| x.clamp(0, fine.dims[a] as i64 - 1) as usize;
        for k in clamp(2, lo[2])..=clamp(2, hi[2]) {
            for j in clamp(1, lo[1])..=clamp(1, hi[1]) {
                for i in clamp(0, lo[0])..=clamp(0, hi[0]) {
                    let w = coarse.world_to_voxel(fine.voxel_to_world([i as f64, j as f64, k as f64]));
                    if (0..3).all(|a| w[a].round() == c[a] as f64) {
                        a += 1;
                        inter += usize::from(fine.get(i, j, k) != 0);
                    }
                }
            }
        }
    }
    let b = fine.data.iter().filter(|&&x| x != 0).count();
    Some(if a + b == 0 { 1.0 } else { 2.0 * inter as f64 / (a + b) as f64 })
}

fn write_masks(out: &Path, st: &State, outputs: &mut Outputs) -> Result<()> {
    if let Some(y0) = &st.y0 {
        outputs.write(out.join(Y0_FILE), |p| nifti::write_nifti(p, y0, nifti::NiftiKind::Label))?;
    }
    let y = st.y_ca2.as_ref().or(st.mesh.as_ref().and_then(|m| m.y_ca2.as_ref()));
    if let Some(y) = y {
        outputs.write(out.join(YCA2_FILE), |p| nifti::write_nifti(p, y, nifti::NiftiKind::Label))?;
    }
    Ok(())
}

fn write_outputs(out: &Path, st: &State, outputs: &mut Outputs) -> Result<()> {
    let m = st.mesh.as_ref().expect("meshed");
    for name in MESH_FILES {
        outputs.write(out.join(name), |p| mesh_io::write_mesh(p, &m.mesh))?;
    }
    outputs.write(out.join(SURFACE_FILE), |p| surface_io::write_ply(p, &m.calc_surface))?;
    write_masks(out, st, outputs)
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    calcmesh_io::atomic::write_atomic(path, |w| w.write_all(text.as_bytes()))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn print_summary(r: &RunReport) {
    let status = match (&r.failed_stage, r.success) {
        (Some(s), _) => format!("FAILED in stage {s}"),
        (None, true) => "success: every check passed".to_string(),
        (None, false) => format!("mesh written, but {} check(s) failed", r.failed_checks.len()),
    };
    let mem = match r.peak_memory_mib {
        Some(m) => format!("{m:.0} MiB"),
        None => "unknown".into(),
    };
    println!("calcmesh {}: {status} in {:.2} s (peak memory {mem}, {} threads)", r.command, r.total_seconds, r.threads);
    for t in &r.timings {
        println!("  {:<22} {:>7.3} s", t.stage, t.seconds);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::Affine;

    #[test]
    fn sparse_fine_grid_dice_equals_dense_resampling() {
        let coarse = Volume::from_fn([9, 8, 7], Affine::scaling([1.2, 1.2, 1.5]), |i, j, k| {
            u8::from((i * 7 + j * 3 + k * 5) % 11 < 3 && i > 0)
        });
        let (dims, aff) = coarse.refined_grid(3);
        // a fine mask overlapping part of the upsampled coarse one
        let fine = Volume::from_fn(dims, aff, |i, j, k| u8::from((i + 2 * j + k) % 5 < 2));
        let dense = Volume::from_fn(dims, aff, |i, j, k| {
            coarse.sample_nearest(fine.voxel_to_world([i as f64, j as f64, k as f64])).unwrap_or(0)
        });
        let want = seg_metrics::dice(&dense, &fine).unwrap();
        let got = dice_on_fine_grid(&coarse, &fine).unwrap();
        assert!((want - got).abs() < 1e-12, "{want} {got}");
        assert!(want > 0.0 && want < 1.0);
    }

    /// `docs/report.schema.json` is the schema the report types generate (their doc
    /// comments are its descriptions). After an intended change of the report, rerun
    /// with `CALCMESH_UPDATE_SCHEMA=1` and raise [`REPORT_SCHEMA_VERSION`] when a field was
    /// renamed, removed or changed meaning.
    #[test]
    fn the_committed_report_schema_is_what_the_report_types_generate() {
        let schema = serde_json::to_string_pretty(&schemars::schema_for!(RunReport)).unwrap() + "\n";
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/report.schema.json");
        if std::env::var_os("CALCMESH_UPDATE_SCHEMA").is_some() {
            std::fs::write(&path, &schema).unwrap();
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == schema,
            "docs/report.schema.json is out of date: rerun this test with CALCMESH_UPDATE_SCHEMA=1"
        );
        let v: serde_json::Value = serde_json::from_str(&schema).unwrap();
        assert_eq!(v["properties"]["schema_version"]["type"], "integer");
        // the fields the issue asked to be named clearly are described
        let text = schema.to_lowercase();
        for needle in ["chamfer", "y_ca2", "enclosed_volume_mm3", "stop_reason"] {
            assert!(text.contains(needle), "the schema describes {needle}");
        }
    }

    #[test]
    fn peak_memory_is_read_on_linux() {
        if cfg!(target_os = "linux") {
            let m = peak_memory_mib().expect("VmHWM on Linux");
            assert!(m > 0.5 && m < 1e6, "{m}");
        }
    }

    #[test]
    fn stage_list_follows_the_configuration() {
        let mut job = Job {
            command: "run",
            image: None,
            heart: "h.inp".into(),
            seg: None,
            seg_fine: false,
            out: "o".into(),
            config: Config::default(),
            config_file: None,
            limits: calcmesh_io::limits::Limits::default(),
            quiet: true,
        };
        assert!(stage_names(&job).contains(&"segment") && stage_names(&job).contains(&"postprocess"));
        job.seg = Some("s.nii".into());
        job.seg_fine = true;
        let n = stage_names(&job);
        assert!(!n.contains(&"segment") && !n.contains(&"postprocess"));
        job.config.mesh.remesh.enabled = true;
        assert!(stage_names(&job).contains(&"remesh"));
    }
}
