//! ConstrainedRemesh (paper Algorithm 5; DESIGN.md "remesh"): ACVD clustering of the
//! free (non-contact) part of each calcification surface, contact faces and every heart
//! node untouched; every intermediate is tetrahedralised and the best valid one is kept.
//!
//! CONTRACT SKELETON — the remeshing itself is being written (issue 5); until then
//! [`remesh_and_tetrahedralize`] tetrahedralises the input once and says so.

use crate::dmtet::CalcSurface;
use crate::parts::CellRoles;
use crate::report::StageReport;
use crate::tetrahedralize::{tetrahedralize, CalcMesh, TetError, TetParams};
use calcmesh_mesh::VolumeMesh;
use serde::{Deserialize, Serialize};

/// Parameters of [`remesh_and_tetrahedralize`]; the `[mesh.remesh]` table of a config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RemeshParams {
    /// Run the remeshing (`--remesh/--no-remesh`).
    pub enabled: bool,
    /// n_remesh: remeshing rounds. Default 15.
    pub iterations: usize,
    /// Clusters per round as a fraction of the free vertices. Default 0.8.
    pub cluster_fraction: f64,
    /// Seed of the initial cluster seeding.
    pub seed: u64,
}

impl Default for RemeshParams {
    fn default() -> Self {
        RemeshParams { enabled: false, iterations: 15, cluster_fraction: 0.8, seed: 0 }
    }
}

/// Errors of [`remesh_and_tetrahedralize`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RemeshError {
    /// Parameters out of range.
    #[error("invalid remesh parameter: {0}")]
    BadParams(String),
    /// The final tetrahedralisation failed.
    #[error(transparent)]
    Tetrahedralize(#[from] TetError),
}

/// Output of [`remesh_and_tetrahedralize`].
#[derive(Clone, Debug, Default)]
pub struct RemeshOutput {
    /// The chosen surfaces (same order and `solid` structure as the input components).
    pub components: Vec<CalcSurface>,
    /// Their tetrahedralisation, stitched to the heart.
    pub calc: CalcMesh,
    /// Rounds tried, rounds chosen, why candidates were rejected, timings.
    pub report: StageReport,
}

/// Remeshes the DMTet components, tetrahedralises every intermediate and keeps the best
/// valid one (the unremeshed input is always a candidate, so remeshing never makes
/// things worse). `spacing_mm` is the y_ca2 voxel size (the scale of every tolerance).
pub fn remesh_and_tetrahedralize(
    components: &[CalcSurface],
    spacing_mm: f64,
    heart: &VolumeMesh,
    roles: &CellRoles,
    tet: &TetParams,
    params: &RemeshParams,
) -> Result<RemeshOutput, RemeshError> {
    let _ = (params, spacing_mm);
    let mut report = StageReport::new("remesh");
    report.warn("remesh_not_built", "ConstrainedRemesh is not built yet; the DMTet surface is used");
    let calc = tetrahedralize(components, heart, roles, tet)?;
    Ok(RemeshOutput { components: components.to_vec(), calc, report })
}
