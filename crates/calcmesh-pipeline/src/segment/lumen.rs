//! Step 1: the lumen sample and the luminal attenuation LA with its robust SD.

use super::filters::{median, robust_sd};
use super::tissue::Tissue;
use super::{SegmentError, ThresholdParams};
use calcmesh_mesh::Volume;
use rayon::prelude::*;

/// Fewest lumen voxels LA is estimated from.
pub(super) const MIN_LUMEN: usize = 50;

/// The lumen sample and its statistics.
pub(super) struct Lumen {
    /// Voxel indices of the sample, ascending.
    pub(super) voxels: Vec<usize>,
    /// Luminal attenuation: the sample's median, HU.
    pub(super) la: f64,
    /// The sample's robust SD, HU (at least 10⁻⁶).
    pub(super) sd: f64,
}

impl Lumen {
    /// The sample of the module docs (step 1) and its median and robust SD; an error when
    /// it has fewer than [`MIN_LUMEN`] voxels.
    pub(super) fn measure(img: &Volume<f32>, tissue: &Tissue, params: &ThresholdParams) -> Result<Lumen, SegmentError> {
        let voxels = lumen_sample(img, tissue, params);
        if voxels.len() < MIN_LUMEN {
            return Err(SegmentError::NoLumen { found: voxels.len(), needed: MIN_LUMEN });
        }
        let mut sample: Vec<f64> = voxels.iter().map(|&n| img.data[n] as f64).collect();
        let la = median(&mut sample);
        let sd = robust_sd(&sample, la).max(1e-6);
        Ok(Lumen { voxels, la, sd })
    }
}

/// Finite non-tissue voxels at least `lumen_margin_mm` from all tissue, within
/// `lumen_reach_mm` of a leaflet and closer to a leaflet than to the wall.
fn lumen_sample(img: &Volume<f32>, t: &Tissue, params: &ThresholdParams) -> Vec<usize> {
    (0..img.len())
        .into_par_iter()
        .filter(|&n| {
            t.mask.data[n] == 0
                && t.d_tissue[n] >= params.lumen_margin_mm
                && t.d_leaflet[n] <= params.lumen_reach_mm
                && t.d_leaflet[n] < t.d_wall[n]
                && img.data[n].is_finite()
        })
        .collect()
}
