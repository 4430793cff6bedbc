//! The parameters of the remeshing (`[mesh.remesh]`), its errors, and why a round or a
//! candidate is not kept.

use crate::tetrahedralize::TetError;
use serde::{Deserialize, Serialize};

/// Parameters of `remesh_and_tetrahedralize`; the `[mesh.remesh]` table of a config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RemeshParams {
    /// Run the remeshing (`--remesh/--no-remesh`). Default true.
    pub enabled: bool,
    /// n_remesh: remeshing rounds. Default 15 (the paper's).
    pub iterations: usize,
    /// Clusters per round as a fraction of the free vertices, in (0, 1]. Default 0.8 (the
    /// paper's).
    pub cluster_fraction: f64,
    /// Seed of the initial cluster seeding; same seed, same surfaces.
    pub seed: u64,
    /// Levels of midpoint subdivision of the free part before each clustering (see the
    /// module docs, step 2). Default 1; 0 clusters the surface's own vertices.
    pub subdivide: usize,
    /// Most ACVD swap sweeps per round. Default 64 (the swaps converge in a few).
    pub max_sweeps: usize,
    /// Most repair passes per round (bad clusters split back into vertices). Default 12.
    pub max_repairs: usize,
    /// Stop a solid's rounds after this many tetrahedralised rounds without a better
    /// candidate (every round is still bounded by `iterations`). Default 3.
    pub patience: usize,
    /// Tangential relaxation steps of the new vertices after each triangulation (each
    /// moves to the mean of its neighbours and is projected back onto the input). Default 0.
    pub smoothing: usize,
    /// Project cluster vertices onto the input surface (see the module docs). Default true.
    pub project: bool,
    /// Largest distance between a candidate and the input surface (either way, sampled at
    /// input vertices and at candidate triangle centroids and edge midpoints), in y_ca2
    /// voxel spacings. Default 0.75.
    pub max_distance_voxels: f64,
    /// Largest mean symmetric distance between a candidate and the input, in y_ca2 voxel
    /// spacings. Default 0.1.
    pub mean_distance_voxels: f64,
    /// Largest relative change of a solid's enclosed volume. Default 0.03.
    pub max_volume_change: f64,
    /// Minimum dihedral angle (degrees) a candidate must reach to be chosen for its mean
    /// scaled Jacobian, when some candidate reaches it. Default 5.
    pub min_dihedral_guard_deg: f64,
}

impl Default for RemeshParams {
    fn default() -> Self {
        RemeshParams {
            enabled: true,
            iterations: 15,
            cluster_fraction: 0.8,
            seed: 0,
            subdivide: 1,
            max_sweeps: 64,
            max_repairs: 12,
            smoothing: 0,
            patience: 3,
            project: true,
            max_distance_voxels: 0.75,
            mean_distance_voxels: 0.1,
            max_volume_change: 0.03,
            min_dihedral_guard_deg: 5.0,
        }
    }
}

impl RemeshParams {
    /// Checks every parameter's range.
    pub fn validate(&self) -> Result<(), RemeshError> {
        let bad = |m: String| Err(RemeshError::BadParams(m));
        if !(self.cluster_fraction > 0.0 && self.cluster_fraction <= 1.0) {
            return bad(format!("cluster_fraction {} must be in (0, 1]", self.cluster_fraction));
        }
        for (name, v) in [
            ("max_distance_voxels", self.max_distance_voxels),
            ("mean_distance_voxels", self.mean_distance_voxels),
            ("max_volume_change", self.max_volume_change),
            ("min_dihedral_guard_deg", self.min_dihedral_guard_deg),
        ] {
            if v.is_nan() || v < 0.0 {
                return bad(format!("{name} {v} must be ≥ 0"));
            }
        }
        if self.subdivide > 3 {
            return bad(format!("subdivide {} must be at most 3", self.subdivide));
        }
        if self.iterations > 1000 {
            return bad(format!("iterations {} must be at most 1000", self.iterations));
        }
        use crate::params::{at_most, in_range};
        (|| {
            at_most("max_sweeps", self.max_sweeps, 1000)?;
            at_most("max_repairs", self.max_repairs, 1000)?;
            at_most("patience", self.patience, 1000)?;
            at_most("smoothing", self.smoothing, 1000)?;
            in_range("max_distance_voxels", self.max_distance_voxels, 0.0, 100.0)?;
            in_range("mean_distance_voxels", self.mean_distance_voxels, 0.0, 100.0)?;
            in_range("min_dihedral_guard_deg", self.min_dihedral_guard_deg, 0.0, 60.0)
        })()
        .map_err(RemeshError::BadParams)
    }
}

/// Errors of `remesh_and_tetrahedralize`.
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

/// Why a remeshing round (or a candidate) was not kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Rejection {
    /// The repair passes did not remove every bad triangle.
    Repair,
    /// The Euler characteristic or the number of components changed.
    Topology,
    /// The enclosed volume changed sign or by more than [`RemeshParams::max_volume_change`].
    Volume,
    /// Farther from the input than [`RemeshParams::max_distance_voxels`] /
    /// [`RemeshParams::mean_distance_voxels`].
    Distance,
    /// TetGen failed (or made an inverted tetrahedron) on the candidate.
    Tetgen,
    /// It intersects another solid's chosen surface.
    CrossIntersection,
}

impl Rejection {
    /// Short code used in the report counts (`rejected_<code>`).
    pub fn code(self) -> &'static str {
        match self {
            Rejection::Repair => "repair",
            Rejection::Topology => "topology",
            Rejection::Volume => "volume",
            Rejection::Distance => "distance",
            Rejection::Tetgen => "tetgen",
            Rejection::CrossIntersection => "cross_intersection",
        }
    }
}
