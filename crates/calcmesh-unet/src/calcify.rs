//! The U-Net as the segmenter of `calcmesh_pipeline::calcify` (Algorithm 1's DLCa2Seg).

use crate::Segmenter;
use calcmesh_mesh::{Volume, VolumeMesh};
use calcmesh_pipeline::calcify::{Segmented, SegmenterError};
use calcmesh_pipeline::parts::PartMap;

/// A loaded U-Net and the name the report gives it.
pub struct UnetSegmenter {
    /// The network and its inference options.
    pub segmenter: Segmenter,
    /// The model's name (its file, or the built-in model's).
    pub model: String,
}

impl calcmesh_pipeline::calcify::Segmenter for UnetSegmenter {
    fn name(&self) -> String {
        format!("U-Net ({})", self.model)
    }

    /// y0 inside the heart mesh's box (plus a margin), 0 elsewhere.
    fn segment(&self, image: &Volume<f32>, heart: &VolumeMesh, _parts: &PartMap) -> Result<Segmented, SegmenterError> {
        let y0 = self
            .segmenter
            .segment_heart(image, heart)
            .map_err(|e| SegmenterError::Other(format!("the U-Net {}: {e}", self.model)))?;
        Ok(Segmented { y0, threshold: None })
    }
}
