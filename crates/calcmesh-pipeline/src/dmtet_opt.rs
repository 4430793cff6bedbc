//! DMTetOpt (paper Algorithm 4, Eq. 6; DESIGN.md "dmtet optimisation"): per-case Adam
//! optimisation of background-node displacements ΔV and SDF offsets ΔSDF so that the
//! DMTet surface gets well-shaped triangles while staying on the segmentation.
//!
//! CONTRACT SKELETON — the optimisation itself is being written (issue 5); until then
//! [`dmtet_opt`] runs plain [`dmtet`] and says so in its report.

use crate::background::BackgroundMesh;
use crate::dmtet::{dmtet, DmtetError, DmtetOutput, DmtetParams};
use calcmesh_mesh::volume::Scalar;
use calcmesh_mesh::Volume;
use serde::{Deserialize, Serialize};

/// Parameters of [`dmtet_opt`]; the `[mesh.opt]` table of a config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OptParams {
    /// Run the optimisation (`--opt/--no-opt`).
    pub enabled: bool,
    /// Adam iterations. Default 100.
    pub iterations: usize,
    /// Adam learning rate, in y_ca2 voxel spacings per step.
    pub learning_rate: f64,
    /// Eq. 6 weights `[laplacian, edge length, edge angle, deformation]`. Default [10, 1, 1, 0.5].
    pub lambda: [f64; 4],
    /// Desired edge angle α, degrees. Default 60.
    pub alpha_deg: f64,
    /// Desired edge length ε, in y_ca2 voxel spacings.
    pub epsilon_voxels: f64,
    /// Half-width of the uniform random initialisation of δ, in y_ca2 voxel spacings
    /// (paper: U(−1e−3, 1e−3) in its units).
    pub init_scale: f64,
    /// Seed of the random initialisation.
    pub seed: u64,
}

impl Default for OptParams {
    fn default() -> Self {
        OptParams {
            enabled: false,
            iterations: 100,
            learning_rate: 0.05,
            lambda: [10.0, 1.0, 1.0, 0.5],
            alpha_deg: 60.0,
            epsilon_voxels: 1.0,
            init_scale: 1e-3,
            seed: 0,
        }
    }
}

/// DMTet with optimisation: the same structure as [`dmtet`]'s output (components,
/// contact flags, heart-node tags), vertex positions optimised.
pub fn dmtet_opt<T: Scalar>(
    bg: &BackgroundMesh,
    y: &Volume<T>,
    params: &DmtetParams,
    opt: &OptParams,
) -> Result<DmtetOutput, DmtetError> {
    let _ = opt;
    let mut out = dmtet(bg, y, params)?;
    out.report.warn("opt_not_built", "DMTetOpt is not built yet; plain DMTet output");
    Ok(out)
}
