//! `calcmesh`: the command-line tool. Thin glue over the library crates: it parses
//! arguments, calls the library, prints and maps errors to exit codes. No geometry here.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

mod convert;
mod demo;
mod eval_mesh;
mod eval_seg;
mod inspect;
mod logging;
mod mesh_cmd;
mod pictures;
mod progress;
mod report_html;
mod run_cmd;
mod signals;
#[cfg(feature = "unet")]
mod unet_cmd;
mod unet_gate;

/// Calcified heart meshes from cardiac CTA (the C-MAC method).
#[derive(Parser, Debug)]
#[command(name = "calcmesh", version, about, long_about = None, after_help = EXAMPLES)]
struct Cli {
    /// More log output (default: warnings; -v: info, -vv: debug, -vvv: trace).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Only errors.
    #[arg(short, long, global = true)]
    quiet: bool,
    /// Worker threads (default: one per core). Outputs do not depend on it.
    #[arg(long, global = true, value_name = "N")]
    threads: Option<usize>,
    /// Memory budget of each file read (e.g. 8G, 512M; default 4 GiB, or `[limits]
    /// max_memory` of --config): a file whose header claims more is refused before
    /// anything is allocated.
    #[arg(long, global = true, value_name = "SIZE")]
    max_memory: Option<String>,
    #[command(subcommand)]
    command: Command,
}

const EXAMPLES: &str = "Examples:
  calcmesh demo                              # built-in phantom through the whole pipeline
  calcmesh run --image cta.nii.gz --heart heart.inp --out case1   # a case, report in case1/report.html
  calcmesh inspect heart.inp                 # counts, sets, surface checks, quality
  calcmesh convert heart.inp heart.vtu       # any mesh format to any";

#[derive(Subcommand, Debug)]
enum Command {
    /// Describe an image (dims, spacing, affine, orientation, value range), a mesh
    /// (counts, cell kinds, sets, bounding box, boundary-surface checks, quality) or a
    /// surface.
    Inspect {
        /// .nii/.nii.gz/.nrrd/.mha image, .inp/.vtu/.vtk/.msh mesh or .stl/.obj/.ply surface.
        file: PathBuf,
    },
    /// Convert a mesh between .inp, .vtu, .vtk and .msh (ids and sets kept), or a mesh or
    /// surface to .stl/.obj/.ply (a volume mesh becomes the outer boundary of its solid
    /// elements, contact faces between parts being interior).
    Convert {
        /// Input file.
        input: PathBuf,
        /// Output file; the format follows its extension.
        output: PathBuf,
        /// Surface output: one file per part (OUTPUT_PART.stl), each its part's own closed
        /// boundary.
        #[arg(long)]
        per_part: bool,
    },
    /// CTA + heart mesh → calcified heart mesh, the whole pipeline (Algorithm 1): segment
    /// (adaptive threshold; skipped with --seg) → post-process (PostProcessCa2Seg) →
    /// background mesh → DMTet (+ optimisation) → remesh → TetGen + stitching → assembly.
    /// Writes calcified.{inp,vtu,msh}, calcification_surface.ply, y0.nii.gz, y_ca2.nii.gz,
    /// config.toml (the effective configuration), report.json and report.html into OUT.
    /// Exit status: 0 success, 1 a stage failed (the reports name it; no mesh is
    /// written), 2 the mesh was written but failed a check.
    #[command(after_help = CONFIG_HELP)]
    Run(run_cmd::RunArgs),
    /// Segmentation + heart mesh → calcified heart mesh. An image-resolution segmentation
    /// (y0, the default reading) is post-processed first (PostProcessCa2Seg; skip with
    /// --no-postprocess, which resamples it 3× instead); a y_ca2 that is already on the 3×
    /// grid (e.g. the y_ca2.nii.gz of an earlier run) is meshed as it is with --fine.
    /// Writes the outputs of `run` except y0 when --fine.
    #[command(after_help = CONFIG_HELP)]
    Mesh(mesh_cmd::MeshArgs),
    /// Calcification segmentation of a CTA (DLCa2Seg): y0 on the image grid.
    Segment {
        /// CTA image in HU (NIfTI/NRRD/MetaImage).
        #[arg(long)]
        image: PathBuf,
        /// Heart mesh in the image's world frame (finds the aortic lumen).
        #[arg(long)]
        heart: PathBuf,
        /// Output mask (.nii or .nii.gz).
        #[arg(long)]
        out: PathBuf,
        /// `threshold` (adaptive to the luminal attenuation) or `unet` (the 3-D U-Net; needs a
        /// build with `--features unet`). Default: the configuration's `[segment] method`,
        /// else `threshold`.
        #[arg(long)]
        method: Option<String>,
        /// U-Net model (.safetensors; see calcmesh-unet's model format). Default: the built-in
        /// model trained on phantoms (demo and tests only, not for patients).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Configuration file, as for `run`: its `[segment]` table (method, model, threshold
        /// parameters) and `[mesh.parts]` are used, the rest is checked and ignored.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Segmentation post-processing (PostProcessCa2Seg, Alg. 2): y0 → y_ca2 on the 3x grid,
    /// attached to the heart, outliers removed.
    Postprocess {
        /// Image-resolution calcification mask.
        #[arg(long)]
        seg: PathBuf,
        /// Heart mesh in the image's world frame.
        #[arg(long)]
        heart: PathBuf,
        /// Output mask on the 3x grid (.nii or .nii.gz).
        #[arg(long)]
        out: PathBuf,
        /// Configuration file, as for `run`: its `[postprocess]` parameters and
        /// `[mesh.parts]` are used, the rest is checked and ignored.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Generate a synthetic aortic-root phantom: CTA (HU), hexahedral heart mesh with sets
    /// AORTA, LEAFLET1-3, LV, calcification truth on the image and 3x grids, truth surface.
    Phantom {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Seed of every random draw.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Calcification: none, mild, moderate, severe, default.
        #[arg(long, default_value = "default")]
        preset: calcmesh_phantom::Preset,
        /// Image voxels along each axis.
        #[arg(long, default_value_t = 128)]
        size: usize,
        /// Isotropic voxel spacing, mm.
        #[arg(long, default_value_t = 1.25)]
        spacing: f64,
        /// Leaflet opening, 0 (closed) to 1 (partly open).
        #[arg(long, default_value_t = 0.0)]
        open: f64,
        /// Streak artefacts from dense calcium.
        #[arg(long)]
        streaks: bool,
        /// Motion blur.
        #[arg(long)]
        motion: bool,
        /// Also write preview PNGs (slices with the truth outlined, 3-D render of the mesh).
        #[arg(long)]
        preview: bool,
    },
    /// Generate the built-in phantom, write it to OUT/phantom, and run `calcmesh run` on it;
    /// prints where the outputs and report.html are.
    Demo {
        /// Output folder.
        #[arg(long, default_value = "calcmesh-demo")]
        out: PathBuf,
        /// Phantom preset.
        #[arg(long, default_value = "default")]
        preset: calcmesh_phantom::Preset,
        /// Phantom seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Overrides of the default configuration.
        #[command(flatten)]
        flags: mesh_cmd::StageFlags,
    },
    /// The ablation of the paper's Table 2 (no opt / remesh / opt / opt → remesh) over a
    /// cohort of cases or phantoms: success, Dice, HD95, CD, merged nodes, quality, time.
    EvalMesh(eval_mesh::EvalMeshArgs),
    /// The paper's Table 1 columns (Dice, HD95, CD, CD_heart, false positives) for the
    /// segmenters, with and without post-processing, over a phantom cohort.
    EvalSeg(eval_seg::EvalSegArgs),
    /// Train the 3-D U-Net (DLCa2Seg) on an nnU-Net-style folder or on phantoms; writes the
    /// model, its loss curve (CSV, PNG) and checkpoints (resume with --resume).
    #[cfg(feature = "unet")]
    Train(unet_cmd::TrainArgs),
    /// Train the 3-D U-Net (not in this build: rebuild with `--features unet`).
    #[cfg(not(feature = "unet"))]
    Train {
        /// The options of a build with the U-Net.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        args: Vec<String>,
    },
}

const CONFIG_HELP: &str = "Configuration (--config FILE, TOML; defaults < file < flags; unknown keys are refused):
  [segment]      method = \"threshold\" and the threshold segmenter's fields (k_sd, min_margin_hu, ...)
  [postprocess]  enabled = true and PostProcessCa2Seg's fields (min_island_mm3, max_iterations, ...)
  [mesh]         the meshing core: resample_factor, [mesh.parts], [mesh.background] (offset_voxels),
                 [mesh.dmtet], [mesh.opt] (enabled, iterations, ...), [mesh.remesh] (enabled, ...),
                 [mesh.tetrahedralize], [mesh.assemble]
Every run writes its effective configuration, every key with its value, to OUT/config.toml;
`--config OUT/config.toml` reruns the same case.";

/// Exit status of a run: 0 success, 2 the mesh was written but failed a check.
fn outcome_code(outcome: &run_cmd::Outcome) -> ExitCode {
    if outcome.success {
        ExitCode::SUCCESS
    } else {
        eprintln!(
            "warning: the mesh did not pass every check: {}; see {}",
            outcome.report.result.failed_checks.join("; "),
            outcome.html.display()
        );
        ExitCode::from(2)
    }
}

fn main() -> ExitCode {
    // first, before any other thread starts (they inherit the blocked signals)
    signals::install();
    let cli = Cli::parse();
    logging::init(cli.verbose, cli.quiet);
    if let Some(n) = cli.threads {
        if n == 0 {
            eprintln!("error: --threads must be at least 1");
            return ExitCode::FAILURE;
        }
        if let Err(e) = rayon::ThreadPoolBuilder::new().num_threads(n).build_global() {
            eprintln!("error: --threads {n}: {e}");
            return ExitCode::FAILURE;
        }
    }
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The configuration file (or the defaults) with `flags` applied on top, checked: a bad
/// value is refused, naming the file, before any work.
fn checked_config(
    path: Option<&std::path::Path>,
    flags: Option<&mesh_cmd::StageFlags>,
    max_memory: Option<&str>,
) -> anyhow::Result<mesh_cmd::Config> {
    let mut config = mesh_cmd::load_config(path)?;
    if let Some(f) = flags {
        f.apply(&mut config);
    }
    if let Some(m) = max_memory {
        // refused here naming the flag, not the table it overrides
        config.limits.max_bytes(Some(m)).map_err(anyhow::Error::msg)?;
        config.limits.max_memory = m.to_string();
    }
    let what = path.map_or("the defaults and flags".to_string(), |p| p.display().to_string());
    anyhow::Context::with_context(config.validate(), || format!("{what}: invalid configuration"))?;
    Ok(config)
}

/// The read budget of a command without a configuration file.
fn limits_of(max_memory: Option<&str>) -> anyhow::Result<calcmesh_io::limits::Limits> {
    mesh_cmd::read_limits(&mesh_cmd::LimitsConfig::default(), max_memory)
}

/// The `run` / `mesh` job: the configuration file (or the defaults) with the stage flags
/// applied on top.
#[allow(clippy::too_many_arguments)]
fn pipeline_job(
    command: &'static str,
    image: Option<PathBuf>,
    heart: PathBuf,
    seg: Option<PathBuf>,
    seg_fine: bool,
    out: PathBuf,
    config_file: Option<PathBuf>,
    flags: &mesh_cmd::StageFlags,
    max_memory: Option<&str>,
    quiet: bool,
) -> anyhow::Result<run_cmd::Job> {
    let mut job = run_cmd::Job {
        command,
        image,
        heart,
        seg,
        seg_fine,
        out,
        config: mesh_cmd::Config::default(),
        config_file,
        limits: calcmesh_io::limits::Limits::default(),
        quiet,
    };
    // before anything is read or written: no output may be an input
    job.check_outputs()?;
    job.config = checked_config(job.config_file.as_deref(), Some(flags), max_memory)?;
    job.limits = mesh_cmd::read_limits(&job.config.limits, None)?;
    Ok(job)
}

/// Refuses `out` when it resolves to one of `inputs` (`(role, path)`), before anything is
/// read or written.
fn check_output(out: &std::path::Path, inputs: &[(&str, Option<&std::path::Path>)]) -> anyhow::Result<()> {
    let mut files = calcmesh_io::outputs::InputFiles::new();
    for (role, p) in inputs {
        files.add_opt(role, *p);
    }
    Ok(files.check(out)?)
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let quiet = cli.quiet;
    let max_memory = cli.max_memory.as_deref();
    match cli.command {
        Command::Inspect { file } => inspect::inspect(&file, &limits_of(max_memory)?)?,
        Command::Convert { input, output, per_part } => {
            check_output(&output, &[("input", Some(&input))])?;
            convert::convert(&input, &output, per_part, &limits_of(max_memory)?)?
        }
        Command::Run(a) => {
            let job = pipeline_job(
                "run",
                Some(a.image),
                a.heart,
                a.seg,
                a.fine,
                a.out,
                a.config,
                &a.flags,
                max_memory,
                quiet,
            )?;
            let outcome = run_cmd::run(&job)?;
            if !quiet {
                println!("report: {}", outcome.html.display());
            }
            return Ok(outcome_code(&outcome));
        }
        Command::Mesh(a) => {
            let job =
                pipeline_job("mesh", None, a.heart, Some(a.seg), a.fine, a.out, a.config, &a.flags, max_memory, quiet)?;
            let outcome = run_cmd::run(&job)?;
            if !quiet {
                println!("calcified mesh and report in {}", job.out.display());
            }
            return Ok(outcome_code(&outcome));
        }
        Command::Segment { image, heart, out, method, model, config } => {
            check_output(
                &out,
                &[
                    ("image", Some(&image)),
                    ("heart mesh", Some(&heart)),
                    ("configuration", config.as_deref()),
                    ("model", model.as_deref()),
                ],
            )?;
            let cfg = checked_config(config.as_deref(), None, max_memory)?;
            let limits = mesh_cmd::read_limits(&cfg.limits, None)?;
            let method = method.unwrap_or_else(|| match cfg.segment.method {
                mesh_cmd::SegmentMethod::Threshold => "threshold".into(),
                mesh_cmd::SegmentMethod::Unet => "unet".into(),
            });
            let model = model.or(cfg.segment.model.clone());
            if method == "unet" {
                unet_gate::segment_file(&image, &heart, model.as_deref(), &out)?;
                return Ok(ExitCode::SUCCESS);
            }
            anyhow::ensure!(method == "threshold", "--method {method}: use `threshold` (default) or `unet`");
            anyhow::ensure!(model.is_none(), "--model is for --method unet; the threshold segmenter has no model");
            // checked here too: Config::validate skips it when the file names the U-Net
            anyhow::Context::context(cfg.segment.threshold.validate(), "[segment]")?;
            let img = calcmesh_io::image::read_image_with(&image, &limits)?;
            run_cmd::warn_image(&img, "image");
            let heart_mesh = calcmesh_io::mesh_io::read_mesh_with(&heart, &limits)?;
            let seg = calcmesh_pipeline::segment::threshold(
                &img.volume,
                &heart_mesh,
                &cfg.mesh.parts,
                &cfg.segment.threshold,
            )?;
            calcmesh_io::nifti::write_nifti(&out, &seg.y0, calcmesh_io::nifti::NiftiKind::Label)?;
            println!(
                "{}: {} calcified voxels (threshold {:.0} HU, lumen {:.0} ± {:.0} HU)",
                out.display(),
                seg.report.voxels,
                seg.report.threshold_hu,
                seg.report.lumen_mean_hu,
                seg.report.lumen_sd_hu
            );
        }
        Command::Postprocess { seg, heart, out, config } => {
            check_output(
                &out,
                &[("segmentation", Some(&seg)), ("heart mesh", Some(&heart)), ("configuration", config.as_deref())],
            )?;
            let cfg = checked_config(config.as_deref(), None, max_memory)?;
            let limits = mesh_cmd::read_limits(&cfg.limits, None)?;
            // checked here too: Config::validate skips it when the file disables the stage
            anyhow::Context::context(cfg.postprocess.params.validate(), "[postprocess]")?;
            let y0 = calcmesh_io::image::read_image_with(&seg, &limits)?;
            run_cmd::warn_image(&y0, "segmentation");
            let y0 = y0.volume.map(|v| (v >= 0.5) as u8);
            let heart_mesh = calcmesh_io::mesh_io::read_mesh_with(&heart, &limits)?;
            let post = calcmesh_pipeline::postprocess::postprocess(
                &y0,
                &heart_mesh,
                &cfg.mesh.parts,
                &cfg.postprocess.params,
            )?;
            calcmesh_io::nifti::write_nifti(&out, &post.y_ca2, calcmesh_io::nifti::NiftiKind::Label)?;
            println!(
                "{}: {} voxels on the 3x grid ({} in)",
                out.display(),
                post.y_ca2.data.iter().filter(|&&v| v != 0).count(),
                post.report.input_voxels
            );
        }
        Command::Phantom { out, seed, preset, size, spacing, open, streaks, motion, preview } => {
            let params = calcmesh_phantom::PhantomParams {
                seed,
                preset,
                size,
                spacing,
                open_fraction: open,
                streaks,
                motion,
                ..Default::default()
            };
            let t = std::time::Instant::now();
            let stages = progress::Stages::new(&["generate", "write"], quiet);
            stages.start("generate");
            let p = calcmesh_phantom::generate(&params)?;
            stages.start("write");
            let files = p.write(&out, preview)?;
            drop(stages);
            if !quiet {
                println!("phantom written in {:.2} s:", t.elapsed().as_secs_f64());
                for f in files {
                    println!("  {}", f.display());
                }
            }
        }
        Command::Demo { out, preset, seed, flags } => {
            let outcome = demo::run(&out, preset, seed, &flags, quiet)?;
            return Ok(outcome_code(&outcome));
        }
        Command::EvalMesh(args) => eval_mesh::run(&args, quiet)?,
        Command::EvalSeg(args) => eval_seg::run(&args, quiet)?,
        #[cfg(feature = "unet")]
        Command::Train(args) => unet_cmd::train(&args, quiet)?,
        #[cfg(not(feature = "unet"))]
        Command::Train { .. } => anyhow::bail!("train: {}", unet_gate::NOT_BUILT),
    }
    Ok(ExitCode::SUCCESS)
}
