//! `calcmesh eval-seg`: the paper's Table 1 columns over a phantom cohort.
//!
//! CONTRACT SKELETON — being written (issue 7).

use anyhow::Result;
use std::path::PathBuf;

/// Arguments of `calcmesh eval-seg`.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalSegArgs {
    /// Number of generated phantoms.
    #[arg(long, default_value_t = 30)]
    pub phantoms: usize,
    /// First phantom seed.
    #[arg(long, default_value_t = 1000)]
    pub seed_base: u64,
    /// Output folder for the CSV/JSON tables.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs the evaluation.
pub fn run(args: &EvalSegArgs, quiet: bool) -> Result<()> {
    let _ = (args, quiet);
    anyhow::bail!("eval-seg is not built yet")
}
