//! `calcmesh eval-mesh`: the ablation of the paper's Table 2 over a cohort.
//!
//! CONTRACT SKELETON — being written (issue 5).

use anyhow::Result;
use std::path::PathBuf;

/// Arguments of `calcmesh eval-mesh`.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalMeshArgs {
    /// Folder of cases (each a subfolder with a segmentation and a heart mesh).
    #[arg(long, conflicts_with = "phantoms")]
    pub cases: Option<PathBuf>,
    /// Number of generated phantoms (seeds seed-base .. seed-base + N).
    #[arg(long)]
    pub phantoms: Option<usize>,
    /// First phantom seed.
    #[arg(long, default_value_t = 0)]
    pub seed_base: u64,
    /// Random initialisations per case.
    #[arg(long, default_value_t = 1)]
    pub trials: usize,
    /// Output folder for the CSV/JSON tables.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs the evaluation.
pub fn run(args: &EvalMeshArgs, quiet: bool) -> Result<()> {
    let _ = (args, quiet);
    anyhow::bail!("eval-mesh is not built yet")
}
