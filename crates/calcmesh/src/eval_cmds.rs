//! The `eval-*` commands. The arguments and the work are calcmesh-eval's; here the
//! configuration is read as for `run` (defaults < `--config`), the U-Net segmenter is added
//! in a build with it, and this executable is named as the worker of eval-mesh's runs.

use crate::mesh_cmd::{checked_config, load_config};
use anyhow::{Context, Result};
use calcmesh_eval::{eval_mesh, eval_seg, quality, seg_study};
#[cfg(feature = "unet")]
use std::path::PathBuf;

/// Arguments of `calcmesh eval-seg`: the evaluation's, and the U-Net model in a build with it.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalSegCmd {
    /// The evaluation's arguments.
    #[command(flatten)]
    pub eval: eval_seg::EvalSegArgs,
    /// U-Net model (.safetensors) of the `unet` rows; default: the built-in phantom model.
    #[cfg(feature = "unet")]
    #[arg(long)]
    pub model: Option<PathBuf>,
}

/// `calcmesh eval-mesh`; with the hidden `--one-case SPEC`, one run of it (the child).
pub fn eval_mesh(args: &eval_mesh::EvalMeshArgs, quiet: bool) -> Result<()> {
    if let Some(spec) = &args.one_case {
        return eval_mesh::one_case(spec);
    }
    // validated by eval-mesh with DMTetOpt and remeshing on, as its rows need
    let config = load_config(args.config.as_deref())?;
    let worker = eval_mesh::Worker {
        exe: std::env::current_exe().context("locating the calcmesh executable")?,
        subcommand: vec!["eval-mesh".into()],
    };
    eval_mesh::run(args, &config, &worker, quiet)
}

/// `calcmesh eval-seg`: the threshold segmenter of `[segment]`, and the U-Net in a build
/// with it (the model loaded once, here; an unreadable model is an error).
pub fn eval_seg(args: &EvalSegCmd, quiet: bool) -> Result<()> {
    let config = checked_config(args.eval.config.as_deref(), None, None)?;
    #[allow(unused_mut)]
    let mut segs = vec![eval_seg::threshold_segmenter(config.segment.threshold.clone())];
    #[cfg(feature = "unet")]
    {
        let seg = crate::unet_cmd::load_segmenter(args.model.as_deref())?;
        segs.push(eval_seg::Segmenter {
            name: "unet",
            run: Box::new(move |p: &calcmesh_phantom::Phantom| {
                seg.segment_heart(&p.image, &p.heart).context("the U-Net")
            }),
        });
    }
    eval_seg::run(&args.eval, &config, &segs, quiet)
}

/// `calcmesh eval-seg-study`.
pub fn eval_seg_study(args: &seg_study::SegStudyArgs) -> Result<()> {
    seg_study::run(args, &checked_config(args.config.as_deref(), None, None)?)
}

/// `calcmesh eval-quality`.
pub fn eval_quality(args: &quality::QualityArgs) -> Result<()> {
    quality::run(args, &checked_config(args.config.as_deref(), None, None)?)
}

/// `calcmesh batch`: the cohort from a CSV or a folder, one child per case; true when
/// every case succeeded.
pub fn batch(args: &calcmesh_eval::batch::BatchArgs, quiet: bool) -> Result<bool> {
    use calcmesh_eval::batch;
    let config = checked_config(args.config.as_deref(), None, None)?;
    let mut cases = match (&args.csv, &args.cases) {
        (Some(csv), _) => batch::read_csv(csv)?,
        (None, Some(dir)) => batch::discover(dir)?,
        (None, None) => anyhow::bail!("give --csv FILE or --cases DIR"),
    };
    let mode = match (&args.only, args.summary_only) {
        (Some(name), _) => {
            cases.retain(|c| &c.name == name);
            anyhow::ensure!(!cases.is_empty(), "--only {name}: no such case in the cohort");
            batch::Mode::NoSummary
        }
        (None, true) => batch::Mode::SummaryOnly,
        (None, false) => batch::Mode::All,
    };
    anyhow::ensure!(
        args.timeout.is_finite() && args.timeout > 0.0,
        "--timeout {} must be a positive number of seconds",
        args.timeout
    );
    let max_bytes =
        calcmesh_pipeline::config::parse_size(&args.case_memory).map_err(|e| anyhow::anyhow!("--case-memory: {e}"))?;
    let cores = rayon::current_num_threads().max(1);
    let jobs = args.jobs.unwrap_or(cores).max(1);
    let runner = batch::Runner {
        exe: std::env::current_exe().context("locating the calcmesh executable")?,
        timeout: std::time::Duration::from_secs_f64(args.timeout),
        max_bytes,
        threads: (cores / jobs).max(1),
        quiet,
    };
    let s = batch::run(&cases, &config, &runner, jobs, &args.out, mode)?;
    let ok = s.rows.iter().filter(|r| r.status == "success").count();
    if !quiet && mode != batch::Mode::NoSummary {
        println!(
            "batch: {ok}/{} cases succeeded ({} skipped as unchanged) in {:.2} s; {} and {}",
            s.rows.len(),
            s.skipped,
            s.seconds,
            args.out.join("cohort.csv").display(),
            args.out.join("cohort.html").display()
        );
    }
    Ok(ok == s.rows.len())
}
