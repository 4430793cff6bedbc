//! The segmenter of Algorithm 1's first step (DLCa2Seg): anything that turns a CTA into
//! y0 on its grid. The adaptive threshold ([`ThresholdSegmenter`]) is built in; the U-Net
//! crate implements the trait too, and a user can bring their own.

use crate::parts::PartMap;
use crate::segment::{self, SegmentReport, ThresholdParams};
use calcmesh_mesh::{Volume, VolumeMesh};

/// What a segmenter returns.
#[derive(Clone, Debug)]
pub struct Segmented {
    /// y0: 1 for calcium, on the image's grid (same dims and affine).
    pub y0: Volume<u8>,
    /// The threshold segmenter's measurements (`None` for other segmenters).
    pub threshold: Option<SegmentReport>,
}

/// A calcification segmenter: y0 of a CTA (HU), on its grid, around the valve of `heart`
/// (whose element sets `parts` names).
pub trait Segmenter {
    /// What the report calls it: `adaptive threshold`, `U-Net (model.safetensors)`.
    fn name(&self) -> String;
    /// y0 of `image`. The error is for a person: what went wrong and what to do.
    fn segment(&self, image: &Volume<f32>, heart: &VolumeMesh, parts: &PartMap) -> Result<Segmented, SegmenterError>;
}

/// A segmenter's failure.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SegmenterError {
    /// The adaptive threshold's own error.
    #[error(transparent)]
    Threshold(#[from] segment::SegmentError),
    /// Any other segmenter's, as it says it.
    #[error("{0}")]
    Other(String),
}

/// The adaptive threshold relative to the luminal attenuation ([`crate::segment`]).
#[derive(Clone, Copy, Debug)]
pub struct ThresholdSegmenter<'a>(pub &'a ThresholdParams);

impl Segmenter for ThresholdSegmenter<'_> {
    fn name(&self) -> String {
        "adaptive threshold".into()
    }

    fn segment(&self, image: &Volume<f32>, heart: &VolumeMesh, parts: &PartMap) -> Result<Segmented, SegmenterError> {
        let out = segment::threshold(image, heart, parts, self.0)?;
        Ok(Segmented { y0: out.y0, threshold: Some(out.report) })
    }
}
