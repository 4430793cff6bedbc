//! `calcmesh eval-mesh`: the ablation of the paper's Table 2 over a cohort.
//!
//! ```text
//! calcmesh eval-mesh (--cases DIR | --phantoms N [--seed-base S] [--presets P,..] [--size V])
//!                    --trials K [--out DIR] [--jobs J] [--timeout SECONDS] [--config FILE]
//! ```
//!
//! # Configurations
//! The four rows of Table 2, set through [`MeshParams::opt`]`.enabled` and
//! [`MeshParams::remesh`]`.enabled` on top of the base configuration (`--config`, the
//! `[mesh]` table of `calcmesh mesh --config`; defaults otherwise): `no opt`,
//! `no opt → remesh`, `opt`, `opt → remesh`.
//!
//! # Trials
//! Trial `t` (0-based) of a configuration sets `opt.seed` and `remesh.seed` to the base
//! configuration's seeds plus `t`: K random initialisations. `no opt` has no random stage:
//! it runs once per case and that run counts for all K trials (weight K in every
//! statistic), which the table marks.
//!
//! # Cases
//! * `--phantoms N`: phantoms with seeds `S .. S+N`; phantom `i` has preset
//!   `presets[i mod len]` (default mild, moderate, severe, default) and `--size` image
//!   voxels per axis (default 128; small sizes make quick tests). The input segmentation
//!   is the phantom's truth on the 3× grid (`truth_fine`, resample factor 1).
//! * `--cases DIR`: every non-hidden subfolder of `DIR` (in name order) is a case with
//!   exactly one segmentation and one heart mesh:
//!
//!   ```text
//!   DIR/<case>/seg.{nii.gz,nii,nrrd,nhdr,mha,mhd}     segmentation on the image grid (resampled 3×), or
//!   DIR/<case>/y_ca2.{nii.gz,nii,nrrd,nhdr,mha,mhd}   segmentation already on the 3× (y_ca2) grid
//!   DIR/<case>/heart.{inp,vtu,vtk,msh}                 heart mesh in the same world frame
//!   ```
//!
//!   A folder that does not follow the layout stops the command before anything runs; a
//!   case whose files cannot be read or meshed is a failed run.
//!
//! # Isolation
//! Every run (case × configuration × trial) is a child process (`calcmesh eval-mesh
//! --one-case SPEC`, the same executable) that prints its result as one JSON object. A
//! child that panics, dies on a signal or exceeds `--timeout` (its whole process group is
//! killed) is a failed run and the evaluation goes on. `--jobs` children run at once
//! (default: the thread budget, i.e. the global `--threads`, `RAYON_NUM_THREADS` or one
//! per core), each with `--threads budget / jobs`.
//!
//! # Statistics (one row per configuration)
//! * success %: successful runs / runs (case × trial);
//! * Dice, HD95, CD, merged nodes, mean |J|, volume retained: mean ± sample sd over the
//!   successful runs with the value defined;
//! * min dihedral: the worst (smallest) over successful runs and the mean of the per-run
//!   minima; min |J|: the worst over successful runs;
//! * time: mean wall time of the meshing core (`mesh`, phantom generation and file reading
//!   excluded) over the runs that produced a report.
//!
//! # Outputs
//! The Markdown table on stdout; with `--out DIR`: `table.md`, `table.csv` (one row per
//! configuration), `table.json` (the same with the arguments and base configuration) and
//! `results.csv` (one row per run, in case, configuration, trial order). Every output is
//! in a deterministic order; only the timings vary between identical runs.

use crate::child::{describe_status, run_limited, tail};
use anyhow::{bail, Context, Result};
use calcmesh_io::{image, mesh_io};
use calcmesh_phantom::defects::{DefectRecord, HeartDefect};
use calcmesh_phantom::{PhantomParams, Preset};
use calcmesh_pipeline::calcify::{calcify, Calcified, Input, Mask};
use calcmesh_pipeline::config::{Config, PostprocessConfig};
use calcmesh_pipeline::heart_check::{HeartFrame, HeartParams};
use calcmesh_pipeline::mesh_stage::{MeshParams, MeshReport};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Arguments of `calcmesh eval-mesh`.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalMeshArgs {
    /// Folder of cases: DIR/<case>/{seg.* (image grid) | y_ca2.* (3x grid)} and
    /// DIR/<case>/heart.{inp,vtu,vtk,msh}.
    #[arg(long, conflicts_with = "phantoms")]
    pub cases: Option<PathBuf>,
    /// Number of generated phantoms (seeds seed-base .. seed-base + N).
    #[arg(long)]
    pub phantoms: Option<usize>,
    /// First phantom seed.
    #[arg(long, default_value_t = 0)]
    pub seed_base: u64,
    /// Phantom presets, cycled over the seeds.
    #[arg(long, value_delimiter = ',', default_value = "mild,moderate,severe,default")]
    pub presets: Vec<Preset>,
    /// Phantom image voxels per axis (the 3x truth grid is 3 times finer).
    #[arg(long, default_value_t = 128)]
    pub size: usize,
    /// Heart defects of real meshes, one per phantom, cycled (with --phantoms): the
    /// classes of `calcmesh phantom --heart-defects`, e.g.
    /// `cut:0.5,commissure,wedges,corner:-0.5,lps,inverted:3`; a class may repeat with
    /// other amounts (`cut:0.1,cut:1`).
    #[arg(long, value_name = "LIST")]
    pub heart_defects: Option<String>,
    /// Random initialisations per case (seeds of DMTetOpt and ConstrainedRemesh).
    #[arg(long, default_value_t = 1)]
    pub trials: usize,
    /// Output folder for table.md, table.csv, table.json and results.csv.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Runs at once (child processes). Default: the thread budget (--threads or one per core).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Time limit of one run (case × configuration × trial), seconds; a run over it is
    /// killed and counts as a failure.
    #[arg(long, default_value_t = 600.0)]
    pub timeout: f64,
    /// Base configuration (TOML with a `[mesh]` table, as for `calcmesh mesh --config`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Internal: run one case in this process and print its result as JSON.
    #[arg(long, hide = true)]
    pub one_case: Option<String>,
}

/// One row of Table 2.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// DMTet, TetGen.
    NoOpt,
    /// DMTet, ConstrainedRemesh, TetGen.
    NoOptRemesh,
    /// DMTetOpt, TetGen.
    Opt,
    /// DMTetOpt, ConstrainedRemesh, TetGen (the full method).
    OptRemesh,
}

impl Ablation {
    /// The four configurations in table order.
    pub const ALL: [Ablation; 4] = [Ablation::NoOpt, Ablation::NoOptRemesh, Ablation::Opt, Ablation::OptRemesh];

    /// The row label.
    pub fn label(self) -> &'static str {
        match self {
            Ablation::NoOpt => "no opt",
            Ablation::NoOptRemesh => "no opt → remesh",
            Ablation::Opt => "opt",
            Ablation::OptRemesh => "opt → remesh",
        }
    }

    /// A short machine name (CSV).
    pub fn key(self) -> &'static str {
        match self {
            Ablation::NoOpt => "no-opt",
            Ablation::NoOptRemesh => "no-opt-remesh",
            Ablation::Opt => "opt",
            Ablation::OptRemesh => "opt-remesh",
        }
    }

    /// DMTetOpt on.
    pub fn opt(self) -> bool {
        matches!(self, Ablation::Opt | Ablation::OptRemesh)
    }

    /// ConstrainedRemesh on.
    pub fn remesh(self) -> bool {
        matches!(self, Ablation::NoOptRemesh | Ablation::OptRemesh)
    }

    /// Has a random stage (else one run stands for every trial).
    pub fn randomised(self) -> bool {
        self.opt() || self.remesh()
    }

    /// `base` with this configuration's switches and the seeds of trial `trial`.
    pub fn params(self, base: &MeshParams, trial: usize) -> MeshParams {
        let mut p = base.clone();
        p.opt.enabled = self.opt();
        p.remesh.enabled = self.remesh();
        p.opt.seed = base.opt.seed.wrapping_add(trial as u64);
        p.remesh.seed = base.remesh.seed.wrapping_add(trial as u64);
        p
    }
}

/// One case of the cohort.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Case {
    /// A generated phantom; input = its truth on the 3× grid.
    Phantom {
        /// Phantom seed.
        seed: u64,
        /// Preset.
        preset: Preset,
        /// Image voxels per axis.
        size: usize,
        /// Defects written into the phantom's heart (`--heart-defects`).
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        defects: Vec<HeartDefect>,
    },
    /// Files of a `--cases` folder.
    Files {
        /// Folder name.
        name: String,
        /// Segmentation.
        seg: PathBuf,
        /// Heart mesh.
        heart: PathBuf,
        /// The segmentation is on the 3× grid already (`y_ca2.*`).
        fine: bool,
    },
}

impl Case {
    /// The name in tables: `<preset>-<seed>` or the folder name.
    pub fn name(&self) -> String {
        match self {
            Case::Phantom { seed, preset, defects, .. } if !defects.is_empty() => {
                let d: Vec<String> = defects.iter().map(|d| d.to_string()).collect();
                format!("{preset}-{seed}-{}", d.join("+"))
            }
            Case::Phantom { seed, preset, .. } => format!("{preset}-{seed}"),
            Case::Files { name, .. } => name.clone(),
        }
    }
}

/// What a child runs.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct RunSpec {
    case: Case,
    ablation: Ablation,
    trial: usize,
    params: MeshParams,
}

/// How a run ended.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// Meshed and every check passed.
    Success,
    /// Meshed, some check failed (see `failure`).
    #[default]
    Failed,
    /// The inputs could not be read or the meshing core returned an error.
    Error,
    /// The child panicked or died on a signal.
    Crash,
    /// The child exceeded `--timeout` and was killed.
    Timeout,
}

impl Outcome {
    fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Failed => "failed",
            Outcome::Error => "error",
            Outcome::Crash => "crash",
            Outcome::Timeout => "timeout",
        }
    }
}

/// The result of one run (what a child prints).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// How it ended.
    pub outcome: Outcome,
    /// Why not a success (failed checks, the error, the crash).
    pub failure: Vec<String>,
    /// Dice against the y_ca2 mask.
    pub dice: Option<f64>,
    /// HD95, mm.
    pub hd95_mm: Option<f64>,
    /// Chamfer distance, mm.
    pub cd_mm: Option<f64>,
    /// Heart nodes shared with the calcification.
    pub merged_nodes: usize,
    /// Calcification tetrahedra.
    pub tets: usize,
    /// Mean scaled Jacobian (`None` without tetrahedra).
    pub mean_scaled_jacobian: Option<f64>,
    /// Minimum scaled Jacobian.
    pub min_scaled_jacobian: Option<f64>,
    /// Minimum dihedral angle, degrees.
    pub min_dihedral_deg: Option<f64>,
    /// Maximum dihedral angle, degrees.
    pub max_dihedral_deg: Option<f64>,
    /// Mesh volume / calcified volume outside the tissue.
    pub volume_retained: Option<f64>,
    /// Input components touching the tissue that are not in the mesh.
    pub lost_components: usize,
    /// Calcified voxels of y_ca2.
    pub calcified_voxels: usize,
    /// DMTet components.
    pub components: usize,
    /// Components dropped (free or TetGen failure).
    pub components_dropped: usize,
    /// Wall time of the meshing core, s (`None` when it did not finish).
    pub seconds: Option<f64>,
    /// Seconds per stage.
    pub stage_seconds: BTreeMap<String, f64>,
    /// Warning codes of every stage, sorted, deduplicated.
    pub warnings: Vec<String>,
    /// Calcification tetrahedra with a probe point inside a heart element, by this
    /// crate's own point-in-element test ([`crate::checks`]).
    #[serde(default)]
    pub calc_tets_in_tissue: usize,
    /// Heart element groups left out of the tissue surface for crossing faces (each a
    /// `heart_defects` entry of the report).
    #[serde(default)]
    pub defect_regions: usize,
    /// Wall time of the child process, s (set by the parent).
    pub wall_seconds: f64,
}

impl RunResult {
    fn from_report(r: &MeshReport) -> RunResult {
        let m = &r.metrics;
        let q = &m.quality;
        let has_tets = q.count > 0;
        let mut warnings: Vec<String> = r.warnings.iter().map(|w| w.code.clone()).collect();
        warnings.sort();
        warnings.dedup();
        RunResult {
            outcome: if m.success { Outcome::Success } else { Outcome::Failed },
            failure: m.failure.clone(),
            dice: m.dice,
            hd95_mm: m.hd95_mm,
            cd_mm: m.cd_mm,
            merged_nodes: m.merged_nodes,
            tets: q.count,
            mean_scaled_jacobian: has_tets.then_some(q.mean_scaled_jacobian),
            min_scaled_jacobian: has_tets.then_some(q.min_scaled_jacobian),
            min_dihedral_deg: has_tets.then_some(q.min_dihedral_deg),
            max_dihedral_deg: has_tets.then_some(q.max_dihedral_deg),
            volume_retained: m.volume_retained,
            lost_components: m.lost_components,
            calcified_voxels: r.calcified_voxels,
            components: r.components.len(),
            components_dropped: r.components.iter().filter(|c| c.dropped).count(),
            seconds: Some(r.seconds),
            stage_seconds: r.stages.iter().map(|s| (s.stage.clone(), s.seconds)).collect(),
            warnings,
            calc_tets_in_tissue: 0,
            defect_regions: r.heart_defects.len(),
            wall_seconds: 0.0,
        }
    }

    fn failed(outcome: Outcome, reason: String) -> RunResult {
        RunResult { outcome, failure: vec![reason], ..Default::default() }
    }
}

/// One run of the evaluation.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Run {
    /// Index of the case in the cohort.
    pub case: usize,
    /// Configuration.
    pub ablation: Ablation,
    /// Trial (0-based).
    pub trial: usize,
    /// Trials this run stands for (K for a configuration without a random stage, else 1).
    pub weight: usize,
    /// The result.
    pub result: RunResult,
}

/// Mean and sample standard deviation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanSd {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (0 for one value).
    pub sd: f64,
    /// Number of (weighted) values.
    pub n: usize,
}

/// Weighted mean ± sample sd (frequency weights); `None` for no values.
fn mean_sd(values: &[(f64, usize)]) -> Option<MeanSd> {
    let n: usize = values.iter().map(|v| v.1).sum();
    if n == 0 {
        return None;
    }
    let mean = values.iter().map(|&(x, w)| x * w as f64).sum::<f64>() / n as f64;
    let ss = values.iter().map(|&(x, w)| (x - mean).powi(2) * w as f64).sum::<f64>();
    let sd = if n > 1 { (ss / (n - 1) as f64).sqrt() } else { 0.0 };
    Some(MeanSd { mean, sd, n })
}

/// One row of the table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Configuration.
    pub ablation: Ablation,
    /// Label.
    pub label: String,
    /// DMTetOpt on.
    pub opt: bool,
    /// ConstrainedRemesh on.
    pub remesh: bool,
    /// Runs counted (cases × trials).
    pub runs: usize,
    /// Child processes actually run.
    pub distinct_runs: usize,
    /// Successful runs (weighted).
    pub successes: usize,
    /// Success, percent.
    pub success_pct: f64,
    /// Dice.
    pub dice: Option<MeanSd>,
    /// HD95, mm.
    pub hd95_mm: Option<MeanSd>,
    /// CD, mm.
    pub cd_mm: Option<MeanSd>,
    /// Merged nodes.
    pub merged_nodes: Option<MeanSd>,
    /// Mean scaled Jacobian.
    pub mean_scaled_jacobian: Option<MeanSd>,
    /// Per-run minimum dihedral: mean ± sd.
    pub min_dihedral_deg: Option<MeanSd>,
    /// Worst minimum dihedral, degrees.
    pub worst_min_dihedral_deg: Option<f64>,
    /// Worst minimum scaled Jacobian.
    pub worst_min_scaled_jacobian: Option<f64>,
    /// Volume retained.
    pub volume_retained: Option<MeanSd>,
    /// Meshing-core seconds per run.
    pub seconds: Option<MeanSd>,
    /// Failed runs by outcome (weighted): failed, error, crash, timeout.
    pub failures: BTreeMap<String, usize>,
}

fn row(ablation: Ablation, runs: &[&Run]) -> Row {
    let ok: Vec<&&Run> = runs.iter().filter(|r| r.result.outcome == Outcome::Success).collect();
    let vals = |f: &dyn Fn(&RunResult) -> Option<f64>| -> Vec<(f64, usize)> {
        ok.iter().filter_map(|r| f(&r.result).map(|x| (x, r.weight))).collect()
    };
    let worst = |f: &dyn Fn(&RunResult) -> Option<f64>| -> Option<f64> {
        ok.iter().filter_map(|r| f(&r.result)).min_by(f64::total_cmp)
    };
    let n: usize = runs.iter().map(|r| r.weight).sum();
    let successes: usize = ok.iter().map(|r| r.weight).sum();
    let mut failures = BTreeMap::new();
    for r in runs.iter().filter(|r| r.result.outcome != Outcome::Success) {
        *failures.entry(r.result.outcome.name().to_string()).or_insert(0) += r.weight;
    }
    let times: Vec<(f64, usize)> = runs.iter().filter_map(|r| r.result.seconds.map(|s| (s, r.weight))).collect();
    Row {
        ablation,
        label: ablation.label().to_string(),
        opt: ablation.opt(),
        remesh: ablation.remesh(),
        runs: n,
        distinct_runs: runs.len(),
        successes,
        success_pct: if n > 0 { 100.0 * successes as f64 / n as f64 } else { 0.0 },
        dice: mean_sd(&vals(&|r| r.dice)),
        hd95_mm: mean_sd(&vals(&|r| r.hd95_mm)),
        cd_mm: mean_sd(&vals(&|r| r.cd_mm)),
        merged_nodes: mean_sd(&vals(&|r| Some(r.merged_nodes as f64))),
        mean_scaled_jacobian: mean_sd(&vals(&|r| r.mean_scaled_jacobian)),
        min_dihedral_deg: mean_sd(&vals(&|r| r.min_dihedral_deg)),
        worst_min_dihedral_deg: worst(&|r| r.min_dihedral_deg),
        worst_min_scaled_jacobian: worst(&|r| r.min_scaled_jacobian),
        volume_retained: mean_sd(&vals(&|r| r.volume_retained)),
        seconds: mean_sd(&times),
        failures,
    }
}

/// The whole evaluation (`table.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Evaluation {
    /// calcmesh version.
    pub version: String,
    /// What the cohort is.
    pub cohort: String,
    /// Case names, in order.
    pub cases: Vec<String>,
    /// Trials per case.
    pub trials: usize,
    /// The base configuration.
    pub base: MeshParams,
    /// One row per configuration.
    pub rows: Vec<Row>,
    /// Phantom cohorts: per preset (in `--presets` order), per configuration (table
    /// order), `[successful runs, runs]` (weighted).
    pub success_by_preset: Vec<(String, Vec<[usize; 2]>)>,
}

/// The program a run is a child process of: `exe -q --threads N <subcommand…> --one-case
/// SPEC` must call [`one_case`] with SPEC. The CLI passes its own executable, so every run
/// is isolated from the evaluation (a crash or a timeout costs that run only).
#[derive(Clone, Debug)]
pub struct Worker {
    /// The executable (the CLI's `current_exe`).
    pub exe: PathBuf,
    /// The subcommand that takes `--one-case` (`["eval-mesh"]`).
    pub subcommand: Vec<String>,
}

/// A planned run: the case index, what the child runs and the trials it stands for.
struct Planned {
    case: usize,
    spec: RunSpec,
    weight: usize,
}

/// Runs the evaluation over the cohort of `args` with `config` (`--config`, read by the
/// caller) as the base configuration; every run is a child process of `worker`.
pub fn run(args: &EvalMeshArgs, config: &Config, worker: &Worker, quiet: bool) -> Result<()> {
    let base = checked_base(args, config)?;
    let (cases, cohort) = cohort(args)?;
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    }
    let plan = plan(&cases, &base, args.trials);
    let results = run_all(&plan, worker, args, quiet);
    let runs: Vec<Run> = plan
        .iter()
        .zip(results)
        .map(|(p, r)| Run {
            case: p.case,
            ablation: p.spec.ablation,
            trial: p.spec.trial,
            weight: p.weight,
            result: r.unwrap_or_else(|| RunResult::failed(Outcome::Crash, "the run did not report".into())),
        })
        .collect();
    let eval = Evaluation {
        version: env!("CARGO_PKG_VERSION").to_string(),
        cohort,
        cases: cases.iter().map(Case::name).collect(),
        trials: args.trials,
        rows: Ablation::ALL
            .iter()
            .map(|&ab| row(ab, &runs.iter().filter(|r| r.ablation == ab).collect::<Vec<_>>()))
            .collect(),
        success_by_preset: success_by_preset(&cases, &runs),
        base,
    };
    report(&eval, &cases, &runs, args.out.as_deref())
}

/// The base `[mesh]` table, checked with DMTetOpt and remeshing on: the ablation turns
/// them on in some rows, so a bad value there must stop the command before any run.
fn checked_base(args: &EvalMeshArgs, config: &Config) -> Result<MeshParams> {
    if args.trials == 0 {
        bail!("--trials must be at least 1");
    }
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        bail!("--timeout {} must be a positive number of seconds", args.timeout);
    }
    let base = config.mesh.clone();
    let mut all = base.clone();
    all.opt.enabled = true;
    all.remesh.enabled = true;
    all.validate().map_err(anyhow::Error::from).context("[mesh]").with_context(|| {
        format!(
            "{}: invalid configuration",
            args.config.as_deref().map_or("defaults".into(), |p| p.display().to_string())
        )
    })?;
    Ok(base)
}

/// The cases of `--cases` or `--phantoms` and the cohort's description.
fn cohort(args: &EvalMeshArgs) -> Result<(Vec<Case>, String)> {
    match (&args.cases, args.phantoms) {
        (Some(dir), None) => {
            let c = discover_cases(dir)?;
            let d = format!("{} case(s) from {}", c.len(), dir.display());
            Ok((c, d))
        }
        (None, Some(n)) => {
            if n == 0 {
                bail!("--phantoms must be at least 1");
            }
            if args.presets.is_empty() {
                bail!("--presets is empty");
            }
            PhantomParams { size: args.size, ..Default::default() }
                .validate()
                .context("--size: the phantom cannot be generated")?;
            let defects = match &args.heart_defects {
                // one class per phantom: a class may come back with another amount
                Some(list) => list
                    .split(',')
                    .map(|item| HeartDefect::parse_list(item.trim()).map_err(anyhow::Error::msg))
                    .collect::<Result<Vec<Vec<HeartDefect>>>>()
                    .context("--heart-defects")?
                    .into_iter()
                    .flatten()
                    .collect(),
                None => Vec::new(),
            };
            let c: Vec<Case> = (0..n)
                .map(|i| Case::Phantom {
                    seed: args.seed_base + i as u64,
                    preset: args.presets[i % args.presets.len()],
                    size: args.size,
                    defects: defects.get(i % defects.len().max(1)).cloned().into_iter().collect(),
                })
                .collect();
            let presets: Vec<&str> = args.presets.iter().map(|p| p.name()).collect();
            let mut d = format!(
                "{n} phantom(s), seeds {}–{}, presets {} (cycled), size {}, truth segmentation on the 3× grid",
                args.seed_base,
                args.seed_base + n as u64 - 1,
                presets.join(", "),
                args.size
            );
            if !defects.is_empty() {
                let names: Vec<String> = defects.iter().map(|x| x.to_string()).collect();
                d.push_str(&format!(", heart defects {} (one per case, cycled)", names.join(", ")));
            }
            Ok((c, d))
        }
        (None, None) => bail!("give --cases DIR or --phantoms N"),
        (Some(_), Some(_)) => bail!("give either --cases or --phantoms, not both"),
    }
}

/// The runs, in case, configuration, trial order (see the module docs' *Trials*).
fn plan(cases: &[Case], base: &MeshParams, trials: usize) -> Vec<Planned> {
    let mut plan = Vec::new();
    for (ci, case) in cases.iter().enumerate() {
        for ab in Ablation::ALL {
            let (n, weight) = if ab.randomised() { (trials, 1) } else { (1, trials) };
            for trial in 0..n {
                let mut params = ab.params(base, trial);
                // phantoms and y_ca2.* files are on the 3× grid already
                if !matches!(case, Case::Files { fine: false, .. }) {
                    params.resample_factor = 1;
                }
                plan.push(Planned {
                    case: ci,
                    spec: RunSpec { case: case.clone(), ablation: ab, trial, params },
                    weight,
                });
            }
        }
    }
    plan
}

/// Runs every planned run, `--jobs` child processes at once, with a progress bar (a line
/// every tenth of the runs off a terminal); the results in plan order.
fn run_all(plan: &[Planned], worker: &Worker, args: &EvalMeshArgs, quiet: bool) -> Vec<Option<RunResult>> {
    // the thread budget: --threads, RAYON_NUM_THREADS or one per core
    let cores = rayon::current_num_threads().max(1);
    let jobs = args.jobs.unwrap_or(cores).clamp(1, plan.len().max(1));
    let threads = (cores / jobs).max(1);
    let timeout = Duration::from_secs_f64(args.timeout);
    let target = if quiet { ProgressDrawTarget::hidden() } else { ProgressDrawTarget::stderr() };
    let bar = ProgressBar::with_draw_target(Some(plan.len() as u64), target);
    bar.set_style(
        ProgressStyle::with_template("{spinner} eval-mesh [{bar:30}] {pos}/{len} runs ({elapsed}, eta {eta}) {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    let note = |line: String| {
        if quiet {
        } else if bar.is_hidden() {
            eprintln!("{line}");
        } else {
            bar.println(line);
        }
    };
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<RunResult>>> = Mutex::new(vec![None; plan.len()]);
    let failed = AtomicUsize::new(0);
    let finished = AtomicUsize::new(0);
    let t_start = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(Planned { spec, .. }) = plan.get(i) else { break };
                let r = run_child(worker, spec, timeout, threads);
                if r.outcome != Outcome::Success {
                    let nf = failed.fetch_add(1, Ordering::SeqCst) + 1;
                    bar.set_message(format!("{nf} failed"));
                    note(format!(
                        "{} / {} / trial {}: {} — {}",
                        spec.case.name(),
                        spec.ablation.label(),
                        spec.trial,
                        r.outcome.name(),
                        r.failure.join("; ")
                    ));
                }
                if let Ok(mut v) = results.lock() {
                    v[i] = Some(r);
                }
                bar.inc(1);
                let done = finished.fetch_add(1, Ordering::SeqCst) + 1;
                let step = plan.len().div_ceil(10);
                if bar.is_hidden() && !quiet && (done.is_multiple_of(step) || done == plan.len()) {
                    eprintln!(
                        "eval-mesh: {done}/{} runs done ({} failed), {:.0} s",
                        plan.len(),
                        failed.load(Ordering::SeqCst),
                        t_start.elapsed().as_secs_f64()
                    );
                }
            });
        }
    });
    bar.finish_and_clear();
    results.into_inner().unwrap_or_else(|e| e.into_inner())
}

/// Phantom cohorts: per preset (first-seen order), per configuration, `[successes, runs]`.
fn success_by_preset(cases: &[Case], runs: &[Run]) -> Vec<(String, Vec<[usize; 2]>)> {
    let mut by: Vec<(String, Vec<[usize; 2]>)> = Vec::new();
    for r in runs {
        let Case::Phantom { preset, .. } = &cases[r.case] else { continue };
        let k = match by.iter().position(|(p, _)| p == preset.name()) {
            Some(k) => k,
            None => {
                by.push((preset.name().to_string(), vec![[0, 0]; Ablation::ALL.len()]));
                by.len() - 1
            }
        };
        let a = Ablation::ALL.iter().position(|&a| a == r.ablation).unwrap_or(0);
        let cell = &mut by[k].1[a];
        cell[0] += r.weight * (r.result.outcome == Outcome::Success) as usize;
        cell[1] += r.weight;
    }
    by
}

/// Prints the table and the failed runs; writes the four tables into `out`.
fn report(eval: &Evaluation, cases: &[Case], runs: &[Run], out: Option<&Path>) -> Result<()> {
    let md = markdown(eval);
    print!("{md}");
    let nfail = runs.iter().filter(|r| r.result.outcome != Outcome::Success).count();
    if nfail > 0 {
        println!("\n{nfail} of {} run(s) failed:", runs.len());
        for r in runs.iter().filter(|r| r.result.outcome != Outcome::Success) {
            println!(
                "- {} / {} / trial {}: {}: {}",
                eval.cases[r.case],
                r.ablation.label(),
                r.trial,
                r.result.outcome.name(),
                r.result.failure.join("; ")
            );
        }
    }
    if let Some(out) = out {
        write_text(&out.join("table.md"), &md)?;
        write_text(&out.join("table.csv"), &table_csv(eval))?;
        write_text(&out.join("table.json"), &serde_json::to_string_pretty(eval)?)?;
        write_text(&out.join("results.csv"), &results_csv(eval, cases, runs))?;
        println!("\ntables in {}", out.display());
    }
    Ok(())
}

/// The cases of a `--cases` folder (see the [module docs](self)).
pub fn discover_cases(dir: &Path) -> Result<Vec<Case>> {
    const SEG_EXT: [&str; 6] = ["nii.gz", "nii", "nrrd", "nhdr", "mha", "mhd"];
    const MESH_EXT: [&str; 4] = ["inp", "vtu", "vtk", "msh"];
    let entries = std::fs::read_dir(dir).with_context(|| format!("reading the cases folder {}", dir.display()))?;
    let mut folders: Vec<(String, PathBuf)> = Vec::new();
    for e in entries {
        let e = e.with_context(|| format!("reading {}", dir.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || !e.path().is_dir() {
            continue;
        }
        folders.push((name, e.path()));
    }
    folders.sort();
    let find = |d: &Path, stem: &str, exts: &[&str]| -> Vec<PathBuf> {
        exts.iter().map(|x| d.join(format!("{stem}.{x}"))).filter(|p| p.is_file()).collect()
    };
    let mut cases = Vec::new();
    let mut problems = Vec::new();
    for (name, d) in folders {
        let seg = find(&d, "seg", &SEG_EXT);
        let fine = find(&d, "y_ca2", &SEG_EXT);
        let heart = find(&d, "heart", &MESH_EXT);
        let (seg, fine) = match (seg.len(), fine.len()) {
            (1, 0) => (seg[0].clone(), false),
            (0, 1) => (fine[0].clone(), true),
            (0, 0) => {
                problems.push(format!("{}: no seg.* (image grid) or y_ca2.* (3× grid) segmentation", d.display()));
                continue;
            }
            _ => {
                problems.push(format!("{}: more than one segmentation (seg.*, y_ca2.*); keep one", d.display()));
                continue;
            }
        };
        if heart.len() != 1 {
            problems.push(format!(
                "{}: {} heart mesh(es) heart.{{inp,vtu,vtk,msh}}; exactly one is needed",
                d.display(),
                heart.len()
            ));
            continue;
        }
        cases.push(Case::Files { name, seg, heart: heart[0].clone(), fine });
    }
    if !problems.is_empty() {
        bail!(
            "the cases folder does not follow the layout DIR/<case>/{{seg.*|y_ca2.*}} + DIR/<case>/heart.*:\n  {}",
            problems.join("\n  ")
        );
    }
    if cases.is_empty() {
        bail!("{}: no case folders (DIR/<case>/seg.nii.gz + DIR/<case>/heart.inp)", dir.display());
    }
    Ok(cases)
}

/// Runs one spec in a child process with a time limit; never fails (a problem is a
/// failed [`RunResult`]).
fn run_child(worker: &Worker, spec: &RunSpec, timeout: Duration, threads: usize) -> RunResult {
    let json = match serde_json::to_string(spec) {
        Ok(j) => j,
        Err(e) => return RunResult::failed(Outcome::Error, format!("serialising the run: {e}")),
    };
    let exe = &worker.exe;
    let mut cmd = Command::new(exe);
    cmd.args(["-q", "--threads", &threads.to_string()]).args(&worker.subcommand).args(["--one-case", &json]);
    let f = match run_limited(&mut cmd, timeout, None) {
        Ok(f) => f,
        Err(e) => return RunResult::failed(Outcome::Crash, format!("running {}: {e}", exe.display())),
    };
    let mut r = match f.status {
        None => {
            RunResult::failed(Outcome::Timeout, format!("killed after the {:.0} s time limit", timeout.as_secs_f64()))
        }
        Some(s) if s.success() => match serde_json::from_slice::<RunResult>(&f.stdout) {
            Ok(r) => r,
            Err(e) => RunResult::failed(Outcome::Crash, format!("unreadable result ({e}): {}", tail(&f.stderr))),
        },
        Some(s) => RunResult::failed(Outcome::Crash, format!("{}: {}", describe_status(s), tail(&f.stderr))),
    };
    r.wall_seconds = f.seconds;
    r
}

/// The child (`--one-case SPEC`): runs one spec and prints its [`RunResult`] as JSON on
/// stdout; a meshing error is a result, not an error, so the parent can count it.
pub fn one_case(spec: &str) -> Result<()> {
    let spec: RunSpec = serde_json::from_str(spec).context("--one-case: not a run specification")?;
    let r = match mesh_case(&spec) {
        Ok(r) => r,
        Err(e) => RunResult::failed(Outcome::Error, format!("{e:#}")),
    };
    println!("{}", serde_json::to_string(&r)?);
    Ok(())
}

/// The meshing core on one case through [`calcify`]: the segmentation is y_ca2 when the
/// run's resample factor is 1 (the phantoms' 3× truth, `y_ca2.*` files), else it is
/// resampled that many times (`seg.*` files); it is not post-processed.
fn mesh_case(spec: &RunSpec) -> Result<RunResult> {
    let report = |out: &Calcified| out.report.mesh.clone().context("no mesh report");
    match &spec.case {
        Case::Phantom { seed, preset, size, defects } => {
            let ph = calcmesh_phantom::generate_model(&PhantomParams {
                seed: *seed,
                preset: *preset,
                size: *size,
                heart_defects: defects.clone(),
                ..Default::default()
            })
            .context("generating the phantom")?;
            // an LPS export is meshed as a user would: with its frame named
            let frame = if defects.contains(&HeartDefect::Lps) { HeartFrame::Lps } else { HeartFrame::Ras };
            let heart = HeartParams { frame, ..Default::default() };
            let out = calcify_case_in(Mask::U8(&ph.truth_fine), &ph.heart, &spec.params, heart)?;
            Ok(checked(&ph.heart, &out, &ph.info.heart_defects, report(&out)?))
        }
        Case::Files { seg, heart, .. } => {
            let s = image::read_image(seg)?.volume;
            let h = mesh_io::read_mesh(heart)?;
            let out = calcify_case(Mask::F32(&s), &h, &spec.params)?;
            Ok(checked(&h, &out, &[], report(&out)?))
        }
    }
}

/// The report's result with this crate's own checks of the output ([`crate::checks`]):
/// the heart unchanged, no calcification tetrahedron in tissue, and every injected
/// `defects` record with elements in the working region named in the report. Each
/// failing check is a failure of the run.
fn checked(heart: &calcmesh_mesh::VolumeMesh, out: &Calcified, defects: &[DefectRecord], r: MeshReport) -> RunResult {
    let mut res = RunResult::from_report(&r);
    if let Some(why) = crate::checks::heart_changed(heart, &out.mesh) {
        res.failure.push(format!("the heart changed: {why}"));
    }
    let (inside, hosts, depth) = crate::checks::calc_tets_in_tissue(&out.mesh, heart.num_cells());
    res.calc_tets_in_tissue = inside.len();
    if !inside.is_empty() {
        res.failure.push(format!(
            "{} calcification tetrahedra lie inside heart elements, up to {depth:.4} mm deep (e.g. {:?} in {:?}; heart nodes of each: {:?})",
            inside.len(),
            &inside[..inside.len().min(5)],
            &hosts[..hosts.len().min(5)],
            inside
                .iter()
                .take(5)
                .map(|id| {
                    let c = out.mesh.cell_ids.iter().position(|x| x == id).unwrap_or(0);
                    out.mesh.cell(c).iter().filter(|&&n| (n as usize) < heart.num_nodes()).count()
                })
                .collect::<Vec<_>>()
        ));
    }
    let named = crate::checks::numbers_in(&serde_json::to_string(&(&r.warnings, &r.heart_defects)).unwrap_or_default());
    let reach = r
        .stages
        .iter()
        .find(|s| s.stage == "background")
        .and_then(|s| s.values.get("region_margin_mm").copied())
        .unwrap_or(0.0);
    let points = out.y_ca2.as_ref().map(calcmesh_pipeline::background::region::foreground_points).unwrap_or_default();
    let region = crate::checks::cells_within(&out.mesh, &points, reach);
    // a commissure defect moves many elements; the defective ones own a face lying on
    // another element's face (found here by the data model's face matching)
    let touching: std::collections::BTreeSet<u64> = calcmesh_mesh::topology::contact_faces(heart, |_| true)
        .iter()
        .map(|&(c, _)| heart.cell_ids[c as usize])
        .collect();
    for d in defects {
        let defective = |e: &u64| !matches!(d.defect, HeartDefect::Commissure { .. }) || touching.contains(e);
        let inside: Vec<u64> = d.elements.iter().copied().filter(|e| region.contains(e) && defective(e)).collect();
        if !inside.is_empty() && !inside.iter().any(|e| named.contains(e)) {
            res.failure.push(format!(
                "the report names none of the {} elements of the {} defect in the working region (e.g. {})",
                inside.len(),
                d.defect.name(),
                inside[0]
            ));
        }
    }
    if res.outcome == Outcome::Success && !res.failure.is_empty() {
        res.outcome = Outcome::Failed;
    }
    res
}

/// A segmentation meshed with `params` through [`calcify`], without post-processing: as
/// y_ca2 when `params.resample_factor` is 1, else resampled that many times. The one way
/// the evaluations mesh, so they measure what `calcmesh mesh --no-postprocess` does.
pub fn calcify_case(seg: Mask<'_>, heart: &calcmesh_mesh::VolumeMesh, params: &MeshParams) -> Result<Calcified> {
    calcify_case_in(seg, heart, params, HeartParams::default())
}

/// [`calcify_case`] with the heart's frame and strictness.
fn calcify_case_in(
    seg: Mask<'_>,
    heart: &calcmesh_mesh::VolumeMesh,
    params: &MeshParams,
    heart_params: HeartParams,
) -> Result<Calcified> {
    let config = Config {
        heart: heart_params,
        mesh: params.clone(),
        postprocess: PostprocessConfig { enabled: false, ..Default::default() },
        ..Default::default()
    };
    let input = if params.resample_factor == 1 { Input::Fine(seg) } else { Input::Segmentation(seg) };
    calcify(input, heart, &config).map_err(|e| anyhow::anyhow!("stage {}: {e}", e.stage))
}

fn write_text(path: &Path, text: &str) -> Result<()> {
    calcmesh_io::atomic::write_atomic(path, |w| w.write_all(text.as_bytes()))?;
    Ok(())
}

fn fmt_ms(v: &Option<MeanSd>, digits: usize) -> String {
    match v {
        Some(m) => format!("{:.d$} ± {:.d$}", m.mean, m.sd, d = digits),
        None => "–".into(),
    }
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |x| format!("{x:.digits$}"))
}

/// The Markdown table.
pub fn markdown(e: &Evaluation) -> String {
    let mut s = String::new();
    s.push_str(&format!("eval-mesh: {}; {} trial(s) per case\n\n", e.cohort, e.trials));
    s.push_str(
        "| configuration | runs | success | Dice | HD95 (mm) | CD (mm) | merged nodes | mean \\|J\\| \
         | min dihedral (°) worst / mean | min \\|J\\| | vol. retained | time / case (s) |\n",
    );
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in &e.rows {
        let mark = if r.ablation.randomised() { "" } else { " ¹" };
        s.push_str(&format!(
            "| {}{} | {} | {:.1} % | {} | {} | {} | {} | {} | {} / {} | {} | {} | {} |\n",
            r.label,
            mark,
            r.runs,
            r.success_pct,
            fmt_ms(&r.dice, 3),
            fmt_ms(&r.hd95_mm, 3),
            fmt_ms(&r.cd_mm, 3),
            fmt_ms(&r.merged_nodes, 0),
            fmt_ms(&r.mean_scaled_jacobian, 3),
            fmt_opt(r.worst_min_dihedral_deg, 2),
            fmt_opt(r.min_dihedral_deg.map(|m| m.mean), 2),
            fmt_opt(r.worst_min_scaled_jacobian, 4),
            fmt_ms(&r.volume_retained, 3),
            fmt_opt(r.seconds.map(|m| m.mean), 2),
        ));
    }
    s.push_str(&format!(
        "\n¹ no random stage: run once per case and counted for all {} trial(s).\n\
         Dice, HD95, CD (against the input segmentation outside the valve tissue), merged nodes, |J| and volume retained: \
         mean ± sd over successful runs; min dihedral: worst run / mean of the per-run minima; \
         min |J|: worst run; time: meshing core only, mean over runs that finished.\n",
        e.trials
    ));
    if !e.success_by_preset.is_empty() {
        s.push_str("\nSuccessful runs by preset:\n\n| configuration |");
        for (p, _) in &e.success_by_preset {
            s.push_str(&format!(" {p} |"));
        }
        s.push_str(&format!("\n|---|{}\n", "---|".repeat(e.success_by_preset.len())));
        for (a, r) in e.rows.iter().enumerate() {
            s.push_str(&format!("| {} |", r.label));
            for (_, cells) in &e.success_by_preset {
                s.push_str(&format!(" {}/{} |", cells[a][0], cells[a][1]));
            }
            s.push('\n');
        }
    }
    s
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn num(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x}"))
}

fn table_csv(e: &Evaluation) -> String {
    let mut s = String::from(
        "configuration,opt,remesh,runs,distinct_runs,successes,success_pct,dice_mean,dice_sd,hd95_mm_mean,hd95_mm_sd,\
         cd_mm_mean,cd_mm_sd,merged_nodes_mean,merged_nodes_sd,mean_sj_mean,mean_sj_sd,min_dihedral_deg_mean,\
         min_dihedral_deg_worst,min_sj_worst,volume_retained_mean,volume_retained_sd,seconds_mean,seconds_sd\n",
    );
    for r in &e.rows {
        let ms = |v: &Option<MeanSd>| (num(v.map(|m| m.mean)), num(v.map(|m| m.sd)));
        let cols = [
            r.ablation.key().to_string(),
            r.opt.to_string(),
            r.remesh.to_string(),
            r.runs.to_string(),
            r.distinct_runs.to_string(),
            r.successes.to_string(),
            format!("{}", r.success_pct),
            ms(&r.dice).0,
            ms(&r.dice).1,
            ms(&r.hd95_mm).0,
            ms(&r.hd95_mm).1,
            ms(&r.cd_mm).0,
            ms(&r.cd_mm).1,
            ms(&r.merged_nodes).0,
            ms(&r.merged_nodes).1,
            ms(&r.mean_scaled_jacobian).0,
            ms(&r.mean_scaled_jacobian).1,
            ms(&r.min_dihedral_deg).0,
            num(r.worst_min_dihedral_deg),
            num(r.worst_min_scaled_jacobian),
            ms(&r.volume_retained).0,
            ms(&r.volume_retained).1,
            ms(&r.seconds).0,
            ms(&r.seconds).1,
        ];
        s.push_str(&cols.join(","));
        s.push('\n');
    }
    s
}

fn results_csv(e: &Evaluation, cases: &[Case], runs: &[Run]) -> String {
    let mut s = String::from(
        "case,preset,seed,configuration,trial,weight,outcome,dice,hd95_mm,cd_mm,merged_nodes,tets,mean_sj,min_sj,\
         min_dihedral_deg,max_dihedral_deg,volume_retained,lost_components,calcified_voxels,components,\
         components_dropped,seconds,wall_seconds,stage_seconds,warnings,failure\n",
    );
    for r in runs {
        let x = &r.result;
        let (preset, seed) = match &cases[r.case] {
            Case::Phantom { seed, preset, .. } => (preset.name().to_string(), seed.to_string()),
            Case::Files { .. } => (String::new(), String::new()),
        };
        let stages: Vec<String> = x.stage_seconds.iter().map(|(k, v)| format!("{k}={v:.3}")).collect();
        let cols = [
            csv_field(&e.cases[r.case]),
            preset,
            seed,
            r.ablation.key().to_string(),
            r.trial.to_string(),
            r.weight.to_string(),
            x.outcome.name().to_string(),
            num(x.dice),
            num(x.hd95_mm),
            num(x.cd_mm),
            x.merged_nodes.to_string(),
            x.tets.to_string(),
            num(x.mean_scaled_jacobian),
            num(x.min_scaled_jacobian),
            num(x.min_dihedral_deg),
            num(x.max_dihedral_deg),
            num(x.volume_retained),
            x.lost_components.to_string(),
            x.calcified_voxels.to_string(),
            x.components.to_string(),
            x.components_dropped.to_string(),
            num(x.seconds),
            format!("{:.3}", x.wall_seconds),
            csv_field(&stages.join(" ")),
            csv_field(&x.warnings.join(" ")),
            csv_field(&x.failure.join("; ")),
        ];
        s.push_str(&cols.join(","));
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_mean_sd_counts_a_deterministic_run_for_every_trial() {
        let m = mean_sd(&[(1.0, 3), (3.0, 1)]).unwrap();
        assert_eq!(m.n, 4);
        assert!((m.mean - 1.5).abs() < 1e-12);
        // values 1, 1, 1, 3: sample variance = (3·0.25 + 2.25)/3 = 1
        assert!((m.sd - 1.0).abs() < 1e-12);
        assert!(mean_sd(&[]).is_none());
        assert_eq!(mean_sd(&[(2.0, 1)]).unwrap().sd, 0.0);
    }

    #[test]
    fn trial_seeds_differ_and_switches_follow_the_configuration() {
        let base = MeshParams::default();
        for ab in Ablation::ALL {
            let p0 = ab.params(&base, 0);
            let p1 = ab.params(&base, 1);
            assert_eq!(p0.opt.enabled, ab.opt());
            assert_eq!(p0.remesh.enabled, ab.remesh());
            assert_ne!(p0.opt.seed, p1.opt.seed);
            assert_ne!(p0.remesh.seed, p1.remesh.seed);
        }
        assert!(!Ablation::NoOpt.randomised() && Ablation::OptRemesh.randomised());
    }

    #[test]
    fn rows_count_failures_by_outcome_and_average_successes_only() {
        let ok = |dice: f64| RunResult { outcome: Outcome::Success, dice: Some(dice), ..Default::default() };
        let runs = [
            Run { case: 0, ablation: Ablation::Opt, trial: 0, weight: 1, result: ok(0.8) },
            Run { case: 0, ablation: Ablation::Opt, trial: 1, weight: 1, result: ok(0.9) },
            Run {
                case: 1,
                ablation: Ablation::Opt,
                trial: 0,
                weight: 1,
                result: RunResult { dice: Some(0.0), ..RunResult::failed(Outcome::Timeout, "t".into()) },
            },
            Run {
                case: 1,
                ablation: Ablation::Opt,
                trial: 1,
                weight: 1,
                result: RunResult::failed(Outcome::Crash, "c".into()),
            },
        ];
        let r = row(Ablation::Opt, &runs.iter().collect::<Vec<_>>());
        assert_eq!((r.runs, r.successes), (4, 2));
        assert!((r.success_pct - 50.0).abs() < 1e-12);
        assert!((r.dice.unwrap().mean - 0.85).abs() < 1e-12);
        assert_eq!(r.failures.get("timeout"), Some(&1));
        assert_eq!(r.failures.get("crash"), Some(&1));
    }

    #[test]
    fn csv_fields_with_commas_and_quotes_are_quoted() {
        assert_eq!(csv_field("plain"), "plain");
        assert_eq!(csv_field("a, b"), "\"a, b\"");
        assert_eq!(csv_field("say \"x\""), "\"say \"\"x\"\"\"");
    }
}
