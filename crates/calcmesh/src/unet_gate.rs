//! The switch between a build with the U-Net (cargo feature `unet`: module `unet_cmd`) and
//! one without it, where `segment --method unet`, `[segment] method = "unet"` and `train`
//! fail with a message saying how to rebuild (never a panic).

use std::path::Path;

/// The error of a U-Net request in a build without the `unet` feature.
#[cfg(not(feature = "unet"))]
pub const NOT_BUILT: &str = "this calcmesh was built without the U-Net segmenter (cargo feature `unet`, \
     off by default because burn takes ~15 min to compile); rebuild with \
     `cargo build --release --features unet` (or `cargo install --path crates/calcmesh --features unet`), \
     or use --method threshold";

/// `calcmesh segment --method unet`: writes the U-Net's y0 of `image` to `out`.
pub fn segment_file(image: &Path, heart: &Path, model: Option<&Path>, out: &Path) -> anyhow::Result<()> {
    #[cfg(feature = "unet")]
    return crate::unet_cmd::segment_unet(image, heart, model, out);
    #[cfg(not(feature = "unet"))]
    {
        let _ = (image, heart, model, out);
        anyhow::bail!("--method unet: {NOT_BUILT}")
    }
}

/// The U-Net as Algorithm 1's segmenter (`run` with `[segment] method = "unet"`).
pub fn segmenter(model: Option<&Path>) -> anyhow::Result<Box<dyn calcmesh_pipeline::calcify::Segmenter>> {
    #[cfg(feature = "unet")]
    return crate::unet_cmd::segmenter(model);
    #[cfg(not(feature = "unet"))]
    {
        let _ = model;
        anyhow::bail!("segment.method = \"unet\": {NOT_BUILT}")
    }
}

/// The model's name in messages (`None`: the built-in phantom model).
pub fn model_name(model: Option<&Path>) -> String {
    #[cfg(feature = "unet")]
    return crate::unet_cmd::model_name(model);
    #[cfg(not(feature = "unet"))]
    model.map(|p| p.display().to_string()).unwrap_or_else(|| "the built-in model".into())
}
