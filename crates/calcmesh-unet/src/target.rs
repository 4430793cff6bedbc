//! The target of a training batch: what the losses and their chamfer term compare the
//! network's prediction with.

use burn::prelude::*;

/// The target of a batch.
#[derive(Clone, Debug)]
pub struct Target {
    /// Labels in {0, 1}, `[n, 1, d, h, w]`.
    pub y: Tensor<5>,
    /// Foreground voxels of each sample.
    pub fg_counts: Vec<f64>,
    /// Voxels per sample.
    pub voxels: usize,
    /// Clipped SDF of the labels (for the boundary loss).
    pub sdf: Option<Tensor<5>>,
}
