//! `calcmesh run`: the paper's Algorithm 1 end to end, and the code path `mesh` and
//! `demo` share.
//!
//! ```text
//! read_inputs (files) ─► calcify (Algorithm 1: check_inputs, segment, postprocess, the
//!   meshing core; calcmesh_pipeline::calcify) ─► write_outputs ─► report (pictures,
//!   report.html, report.json)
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

use crate::job::{
    Job, State, CONFIG_FILE, DECK_FILE, MESH_FILES, OUTPUT_FILES, REPORT_HTML, REPORT_JSON, SURFACE_FILE, Y0_FILE,
    YCA2_FILE,
};
use crate::mesh_cmd::{SegmentMethod, StageFlags};
use crate::progress::Stages;
use crate::run_report::{Inputs, PictureInfo, RunReport, REPORT_SCHEMA_VERSION};
use anyhow::{Context, Result};
use calcmesh_io::{image, mesh_io, nifti, surface_io};
use calcmesh_pipeline::calcify::{calcify_with, CalcifyError, CalcifyReport, Hooks, Input, StageTime};
use calcmesh_pipeline::report::Warning;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `calcmesh run`.
#[derive(Clone, Debug, clap::Args)]
pub struct RunArgs {
    /// CTA image in HU: NIfTI/NRRD/MetaImage, or a DICOM series (its folder or DICOMDIR).
    #[arg(long)]
    pub image: PathBuf,
    /// With a DICOM folder: the SeriesInstanceUID to read (default: the CT series with the
    /// most slices; `calcmesh inspect DIR` lists them).
    #[arg(long, value_name = "UID")]
    pub series: Option<String>,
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

/// A failed stage: its name and why.
struct Failed {
    stage: String,
    error: anyhow::Error,
}

/// The stages `job` runs, in order (the progress lines).
fn stage_names(job: &Job) -> Vec<&'static str> {
    let mut names = vec!["read_inputs", "check_inputs"];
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
    let names = MESH_FILES.iter().chain(&[SURFACE_FILE, Y0_FILE, YCA2_FILE, REPORT_JSON, REPORT_HTML, DECK_FILE]);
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

fn warning(stage: &str, code: &str, message: String) -> Warning {
    Warning { stage: stage.into(), code: code.into(), message }
}

/// The report before anything ran: the inputs and the command.
fn new_report(job: &Job) -> RunReport {
    RunReport {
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
            ..Default::default()
        },
        threads: rayon::current_num_threads(),
        ..Default::default()
    }
}

/// Prepares the output folder: the outputs resolve to no input, an earlier run's are
/// removed, and the effective configuration is written (unless it is the `--config`
/// file). Returns the configuration text and the warnings to report.
fn prepare_out(job: &Job) -> Result<(String, Vec<Warning>)> {
    let out = &job.out;
    job.check_outputs()?;
    std::fs::create_dir_all(out).with_context(|| format!("creating the output folder {}", out.display()))?;
    let stale_temps = remove_stale_outputs(out);
    let config_text = job.config.to_toml(job.command)?;
    let mut warnings = Vec::new();
    if job.config_is_output() {
        let message = format!(
            "{} is the --config file: it is kept as it is and the effective configuration is not written over it \
             (it is in report.html)",
            out.join(CONFIG_FILE).display()
        );
        warnings.push(warning("read_inputs", "config_kept", message));
    } else {
        calcmesh_io::atomic::write_atomic(&out.join(CONFIG_FILE), |w| w.write_all(config_text.as_bytes()))
            .with_context(|| format!("writing {}", out.join(CONFIG_FILE).display()))?;
    }
    if !stale_temps.is_empty() {
        let list = stale_temps.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ");
        let message = format!("removed {} temporary file(s) an interrupted run had left: {list}", stale_temps.len());
        warnings.push(warning("read_inputs", "stale_temporary_files", message));
    }
    Ok((config_text, warnings))
}

/// Runs `job`; on a stage failure writes the reports and returns an error naming the
/// stage.
pub fn run(job: &Job) -> Result<Outcome> {
    let t0 = Instant::now();
    let names = stage_names(job);
    let stages = Stages::new(&names, job.quiet);
    let out = &job.out;
    let (config_text, warnings) = prepare_out(job)?;
    let mut report = new_report(job);
    report.result.warnings = warnings;
    let mut state = State::default();
    let mut outputs = Outputs { written: Vec::new(), done: false };
    let mut drawn = None;
    let result = read_inputs(job, &stages, &mut state, &mut report)
        .and_then(|()| algorithm(job, &stages, &mut state, &mut report))
        .and_then(|()| {
            stages.start("write_outputs");
            let t = Instant::now();
            // the pictures are drawn while the outputs are written
            let (r, figures) = rayon::join(
                || {
                    let r = write_outputs(out, &state, &mut outputs)
                        .and_then(|()| write_deck(job, &state, &stages, &mut outputs))
                        .map_err(|error| Failed { stage: "write_outputs".into(), error });
                    (r, t.elapsed().as_secs_f64(), t0.elapsed().as_secs_f64())
                },
                || timed_figures(&state, job),
            );
            // the timing chart's total: the run until the outputs were written
            drawn = Some((figures.0, figures.1, r.2));
            report.result.timings.push(StageTime { stage: "write_outputs".into(), seconds: r.1 });
            r.0
        });
    if let Err(f) = &result {
        // no mesh from a failed run (the guard removes what this run wrote); the masks
        // computed before the failure are written for diagnosis
        drop(outputs);
        outputs = Outputs { written: Vec::new(), done: true };
        let _ = write_masks(out, &state, &mut outputs);
        report.failed_stage = Some(f.stage.clone());
        report.error = Some(format!("{:#}", f.error));
        report.result.success = false;
    } else {
        outputs.done = true;
    }
    report.outputs = (!job.config_is_output())
        .then(|| CONFIG_FILE.to_string())
        .into_iter()
        .chain(outputs.written.iter().filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned())))
        .chain([REPORT_JSON.to_string(), REPORT_HTML.to_string()])
        .collect();
    let html_path = write_reports(job, &stages, &state, &mut report, drawn, &config_text, t0)?;
    stages.finish();
    drop(stages);
    if !job.quiet {
        print_summary(&report);
    }
    match result {
        Ok(()) => Ok(Outcome { success: report.result.success, html: html_path, report }),
        Err(f) => Err(f.error).with_context(|| {
            format!("stage {} failed; see {} and {}", f.stage, out.join(REPORT_JSON).display(), html_path.display())
        }),
    }
}

/// [`crate::pictures::figures`] of the state and their wall time. A figure that panics
/// (a bug) costs the pictures, reported as a picture error, not the run: the outputs
/// written beside it stay.
fn timed_figures(state: &State, job: &Job) -> (crate::pictures::Drawn, f64) {
    let t = Instant::now();
    let drawn = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| crate::pictures::figures(state, job)))
        .unwrap_or_else(|panic| {
            let why = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic".into());
            (Vec::new(), vec![format!("drawing the pictures failed ({why}); please report it")])
        });
    (drawn, t.elapsed().as_secs_f64())
}

/// The pictures, report.html and report.json (also for a failed run: what exists is
/// drawn); returns report.html's path. `drawn`: the figures, their wall time and the
/// run's time until the outputs were written, when they were drawn beside the writing;
/// else they are drawn here. The `pictures` time is theirs and the timing chart's; the
/// chart's total is the run's time before the pictures (or beside them, the writing).
fn write_reports(
    job: &Job,
    stages: &Stages,
    state: &State,
    report: &mut RunReport,
    drawn: Option<(crate::pictures::Drawn, f64, f64)>,
    config_text: &str,
    t0: Instant,
) -> Result<PathBuf> {
    stages.start("report");
    let (figures, seconds, before) = drawn.unwrap_or_else(|| {
        let before = t0.elapsed().as_secs_f64();
        let (figures, seconds) = timed_figures(state, job);
        (figures, seconds, before)
    });
    let t = Instant::now();
    let (pictures, picture_errors) = crate::pictures::with_timing_chart(figures, &report.result.timings, before);
    report.result.timings.push(StageTime { stage: "pictures".into(), seconds: seconds + t.elapsed().as_secs_f64() });
    report.pictures = pictures
        .iter()
        .map(|p| PictureInfo { id: p.id.into(), size: [p.width, p.height], png_bytes: p.png.len(), seconds: p.seconds })
        .collect();
    for e in picture_errors {
        report.result.warnings.push(warning("report", "picture_failed", e));
    }
    report.total_seconds = t0.elapsed().as_secs_f64();
    report.peak_memory_mib = peak_memory_mib().map(|m| (m * 10.0).round() / 10.0);
    let html = crate::report_html::html(report, &pictures, config_text);
    let html_path = job.out.join(REPORT_HTML);
    calcmesh_io::atomic::write_atomic(&html_path, |w| w.write_all(html.as_bytes()))
        .with_context(|| format!("writing {}", html_path.display()))?;
    write_json(&job.out.join(REPORT_JSON), report)?;
    Ok(html_path)
}

/// Reads the input files (the readers' errors name the file); the image header warnings
/// are printed once and reported.
fn read_inputs(job: &Job, stages: &Stages, st: &mut State, report: &mut RunReport) -> Result<(), Failed> {
    stages.start("read_inputs");
    let t = Instant::now();
    let mut image_warnings: Vec<(&str, Vec<String>)> = Vec::new();
    let read = (|| -> Result<()> {
        st.heart = Some(mesh_io::read_mesh_with(&job.heart, &job.limits).context("reading the heart mesh")?);
        if let Some(p) = &job.image {
            let input = crate::image_input::read(p, job.series.as_deref(), &job.limits).context("reading the image")?;
            let img = input.image;
            report.inputs.image_format = Some(img.header.format.to_string());
            report.inputs.dicom_series_uid = input.dicom_series_uid;
            image_warnings.push(("image", img.header.warnings.clone()));
            st.image = Some(img.volume);
        }
        if let Some(p) = &job.seg {
            let seg = image::read_image_with(p, &job.limits).context("reading the segmentation")?;
            image_warnings.push(("segmentation", seg.header.warnings.clone()));
            st.seg_input = Some(seg.volume);
        }
        Ok(())
    })();
    report.result.timings.push(StageTime { stage: "read_inputs".into(), seconds: t.elapsed().as_secs_f64() });
    for (role, ws) in image_warnings {
        for w in ws {
            tracing::warn!("the {role}: {w}");
            report.result.warnings.push(warning("read_inputs", &format!("{role}_header"), w));
        }
    }
    read.map_err(|error| Failed { stage: "read_inputs".into(), error })
}

/// Algorithm 1 by [`calcify_with`], with the U-Net when the configuration names it.
fn algorithm(job: &Job, stages: &Stages, st: &mut State, report: &mut RunReport) -> Result<(), Failed> {
    let heart = st.heart.as_ref().expect("read_inputs read it");
    let input = match (&job.seg, job.seg_fine, &st.image, &st.seg_input) {
        (Some(_), true, _, Some(s)) => Input::Fine(s.into()),
        (Some(_), false, _, Some(s)) => Input::Segmentation(s.into()),
        (None, _, Some(img), _) => Input::Image(img),
        _ => return Err(Failed { stage: "check_inputs".into(), error: anyhow::anyhow!("segmenting needs --image") }),
    };
    let unet = match (&input, job.config.segment.method) {
        (Input::Image(_), SegmentMethod::Unet) => Some(
            crate::unet_gate::segmenter(job.config.segment.model.as_deref())
                .map_err(|error| Failed { stage: "segment".into(), error })?,
        ),
        _ => None,
    };
    // the pictures' heart part, drawn beside the meshing core (else after the run)
    let prepared = std::sync::OnceLock::new();
    let prepare = || {
        let _ = prepared.set(crate::pictures::prepare(heart, job, true));
    };
    let hooks = Hooks { segmenter: unet.as_deref(), beside_meshing: Some(&prepare) };
    stages.start("check_inputs");
    let prior_timings = std::mem::take(&mut report.result.timings);
    let prior_warnings = std::mem::take(&mut report.result.warnings);
    let result = calcify_with(input, heart, &job.config, hooks);
    let (calc_report, failed) = match result {
        Ok(c) => {
            st.y0 = if job.config.roi.full_grid { c.y0_full_grid() } else { c.y0 };
            st.postprocessed = c.report.postprocess.is_some();
            st.y_ca2 = c.y_ca2;
            st.calcified = Some((c.mesh, c.calc_surface));
            (c.report, None)
        }
        Err(CalcifyError { stage, error, partial }) => {
            st.y0 = match (&partial.report.roi, partial.y0) {
                (Some(roi), Some(y0)) if job.config.roi.full_grid => Some(roi.to_full_grid(&y0)),
                (_, y0) => y0,
            };
            st.postprocessed = partial.y_ca2.is_some();
            st.y_ca2 = partial.y_ca2;
            (partial.report, Some(Failed { stage: stage.to_string(), error: anyhow::Error::new(*error) }))
        }
    };
    report.result = calc_report;
    report.result.timings.splice(0..0, prior_timings);
    report.result.warnings.splice(0..0, prior_warnings);
    print_stage_lines(stages, &report.result, job);
    // (the hook did not run: a stage before the meshing core failed, so no valve figure)
    let prepared = prepared.into_inner().unwrap_or_else(|| crate::pictures::prepare(heart, job, false));
    crate::pictures::keep(st, prepared);
    failed.map_or(Ok(()), Err)
}

/// The one-line summaries of the segmentation and the post-processing.
fn print_stage_lines(stages: &Stages, r: &CalcifyReport, job: &Job) {
    if let Some(s) = &r.segment {
        match &s.threshold {
            Some(t) => stages.println(format!(
                "segment: adaptive threshold {:.0} HU (lumen {:.0} ± {:.0} HU), {} voxels",
                t.threshold_hu, t.lumen_mean_hu, t.lumen_sd_hu, t.voxels
            )),
            None => stages.println(format!("segment: {}, {} voxels", s.segmenter, s.voxels)),
        }
    }
    if let Some(p) = &r.postprocess {
        stages.println(format!(
            "postprocess: {} → {} voxels on the {}× grid; CD_heart {} → {} mm",
            p.before.voxels,
            p.after.voxels,
            job.config.postprocess.params.upsample,
            fmt_opt(p.before.cd_heart_mm),
            fmt_opt(p.after.cd_heart_mm)
        ));
    }
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |x| format!("{x:.3}"))
}

fn write_masks(out: &Path, st: &State, outputs: &mut Outputs) -> Result<()> {
    if let Some(y0) = &st.y0 {
        outputs.write(out.join(Y0_FILE), |p| nifti::write_nifti(p, y0, nifti::NiftiKind::Label))?;
    }
    if let Some(y) = &st.y_ca2 {
        outputs.write(out.join(YCA2_FILE), |p| nifti::write_nifti(p, y, nifti::NiftiKind::Label))?;
    }
    Ok(())
}

fn write_outputs(out: &Path, st: &State, outputs: &mut Outputs) -> Result<()> {
    use rayon::prelude::*;
    let (mesh, surface) = st.calcified.as_ref().expect("meshed");
    // the three mesh files and the surface at once, each atomically; every file written is
    // recorded (so a failure removes them all), and the first failure in this order returned
    let paths: Vec<PathBuf> = MESH_FILES.iter().chain([&SURFACE_FILE]).map(|name| out.join(name)).collect();
    let results: Vec<Result<(), calcmesh_io::IoError>> = paths
        .par_iter()
        .enumerate()
        .map(
            |(i, p)| {
                if i < MESH_FILES.len() {
                    mesh_io::write_mesh(p, mesh)
                } else {
                    surface_io::write_ply(p, surface)
                }
            },
        )
        .collect();
    let mut first_error = None;
    for (p, r) in paths.into_iter().zip(results) {
        match r {
            Ok(()) => outputs.written.push(p),
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    if let Some(e) = first_error {
        return Err(e.into());
    }
    write_masks(out, st, outputs)
}

/// `simulation.inp` when the configuration asks for a deck (`--deck`).
fn write_deck(job: &Job, st: &State, stages: &Stages, outputs: &mut Outputs) -> Result<()> {
    let format = job.config.deck.format;
    if format == calcmesh_pipeline::deck::DeckFormat::None {
        return Ok(());
    }
    let (mesh, _) = st.calcified.as_ref().expect("meshed");
    let deck = crate::deck_cmd::deck_for(mesh, MESH_FILES[0], format, &job.config)?;
    let path = job.out.join(DECK_FILE);
    calcmesh_io::atomic::write_atomic(&path, |w| w.write_all(deck.text.as_bytes()))
        .with_context(|| format!("writing {}", path.display()))?;
    outputs.written.push(path);
    stages.println(crate::deck_cmd::summary_line(&deck.summary));
    Ok(())
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    calcmesh_io::atomic::write_atomic(path, |w| w.write_all(text.as_bytes()))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn print_summary(r: &RunReport) {
    let status = match (&r.failed_stage, r.result.success) {
        (Some(s), _) => format!("FAILED in stage {s}"),
        (None, true) => "success: every check passed".to_string(),
        (None, false) => format!("mesh written, but {} check(s) failed", r.result.failed_checks.len()),
    };
    let mem = match r.peak_memory_mib {
        Some(m) => format!("{m:.0} MiB"),
        None => "unknown".into(),
    };
    println!("calcmesh {}: {status} in {:.2} s (peak memory {mem}, {} threads)", r.command, r.total_seconds, r.threads);
    for t in &r.result.timings {
        println!("  {:<22} {:>7.3} s", t.stage, t.seconds);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh_cmd::Config;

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
            series: None,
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
