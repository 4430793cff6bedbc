//! 3-D U-Net calcification segmentation (the paper's DLCa2Seg) on [burn](https://burn.dev)
//! 0.22 with its pure-Rust CPU backend `flex` (and autodiff for training).
//!
//! * [`model`]: the network ([`UNet`], [`UNetConfig`]).
//! * [`loss`]: DiceCE, GDL (ε₀ = −100, ε₁ = 100), GDL + boundary and GDL + chamfer
//!   ([`chamfer`]: marching-tetrahedra surfaces, differentiable) with their λ schedule.
//! * [`augment`], [`data`]: crops with random translation and B-spline deformation; cases
//!   from an nnU-Net-style folder or from phantoms.
//! * [`train`]: Adam, validation, checkpoints and resume, loss curve CSV/PNG.
//! * [`infer`]: sliding-window inference with Gaussian blending.
//! * [`weights`]: the model format (safetensors state dict + JSON) and PyTorch import.
//!
//! The shipped model `models/phantom-unet.safetensors` (see the crate README) was trained on
//! synthetic phantoms only; it is for the demo and the tests, **not for patients**.
//!
//! Device: [`cpu_device`] (`flex`). There is no GPU feature: burn's `cuda` feature does not
//! compile offline (its build downloads LLVM) and would add ~570 packages to `Cargo.lock`;
//! a GPU build would add `cuda = ["burn/cuda"]` and pick `Device::cuda(0)`.

pub mod augment;
pub mod calcify;
pub mod chamfer;
pub mod data;
pub mod grid;
pub mod infer;
pub mod loss;
pub mod model;
pub mod plot;
pub mod safetensors;
pub mod sdf;
mod target;
pub mod train;
pub mod weights;

pub use infer::InferOptions;
pub use model::{UNet, UNetConfig};
pub use weights::{load_model, save_model, ModelInfo};

use burn::prelude::Device;
use calcmesh_mesh::{Volume, VolumeMesh};
use std::path::{Path, PathBuf};

/// Errors of this crate; each names the file or option and what to do.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum UnetError {
    /// Reading or writing a file failed.
    #[error(transparent)]
    Io(#[from] calcmesh_io::IoError),
    /// A model file is malformed or does not fit the architecture.
    #[error("{path}: {message}")]
    Model {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A training data file or folder is malformed.
    #[error("{path}: {message}")]
    Data {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// An option is out of range.
    #[error("invalid option: {0}")]
    Config(String),
    /// The input cannot be processed.
    #[error("{0}")]
    Input(String),
}

/// The CPU device (burn's `flex` backend, multi-threaded with rayon).
pub fn cpu_device() -> Device {
    Device::flex()
}

/// Path of the model shipped with the crate in its source tree (trained on phantoms; demo
/// and tests only). Installed binaries have no source tree: use [`SHIPPED_MODEL`] /
/// [`Segmenter::shipped`], which are embedded.
pub fn shipped_model_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models").join("phantom-unet.safetensors")
}

/// The bytes of the shipped model `models/phantom-unet.safetensors`, embedded in the binary
/// (345 KB; its [`ModelInfo`] is in the file's metadata).
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../models/phantom-unet.safetensors");

/// The name [`Segmenter::shipped`] gives the embedded model in messages and reports.
pub const SHIPPED_MODEL_NAME: &str = "phantom-unet.safetensors (built in)";

/// Voxel box of `image` covering the bounding box of `heart`'s nodes plus `margin_mm`
/// (where the U-Net is run; calcification of the aortic root lies inside it).
pub fn heart_region(
    image: &Volume<f32>,
    heart: &VolumeMesh,
    margin_mm: f64,
) -> Result<([usize; 3], [usize; 3]), UnetError> {
    if heart.nodes.is_empty() {
        return Err(UnetError::Input("the heart mesh has no nodes".into()));
    }
    let (lo, hi) = data::mesh_box(heart);
    let (a, b) = image.index_box(lo, hi, margin_mm);
    if (0..3).any(|k| a[k] >= b[k]) {
        return Err(UnetError::Input(format!(
            "the heart mesh (box {lo:.1?}..{hi:.1?} mm) does not overlap the image; are both in the same world frame (RAS, mm)?"
        )));
    }
    Ok((a, b))
}

/// A loaded model ready for inference.
pub struct Segmenter {
    /// The network (plain CPU device).
    pub model: UNet,
    /// Its description.
    pub info: ModelInfo,
    /// Inference options.
    pub options: InferOptions,
    device: Device,
}

impl Segmenter {
    /// Loads `path` (see [`weights`]) on the CPU.
    pub fn load(path: &Path) -> Result<Segmenter, UnetError> {
        let device = cpu_device();
        let (model, info) = load_model(path, None, &device)?;
        Ok(Segmenter { model, info, options: InferOptions::default(), device })
    }

    /// The shipped phantom model ([`SHIPPED_MODEL`], embedded in the binary) on the CPU.
    pub fn shipped() -> Result<Segmenter, UnetError> {
        let device = cpu_device();
        let (model, info) = weights::load_model_bytes(SHIPPED_MODEL, Path::new(SHIPPED_MODEL_NAME), &device)?;
        Ok(Segmenter { model, info, options: InferOptions::default(), device })
    }

    /// Wraps an in-memory model.
    pub fn new(model: UNet, info: ModelInfo) -> Segmenter {
        Segmenter { model, info, options: InferOptions::default(), device: cpu_device() }
    }

    /// Calcium probability on the image grid, computed inside `region` (0 elsewhere).
    pub fn probability(
        &self,
        image: &Volume<f32>,
        region: Option<([usize; 3], [usize; 3])>,
    ) -> Result<Volume<f32>, UnetError> {
        infer::predict(&self.model, &self.info.config, image, region, &self.options, &self.device)
    }

    /// Binary calcification mask of `image` inside `region`.
    pub fn segment(
        &self,
        image: &Volume<f32>,
        region: Option<([usize; 3], [usize; 3])>,
    ) -> Result<Volume<u8>, UnetError> {
        infer::segment(&self.model, &self.info.config, image, region, &self.options, &self.device)
    }

    /// Binary mask of `image` inside the heart mesh's box plus [`data::HEART_MARGIN_MM`].
    /// An image whose spacing differs from the model's by more than 25 % on some axis (a
    /// clinical 0.4 mm scan, say) is segmented on that region resampled to the model's
    /// spacing ([`grid::to_spacing`]), and the probabilities are mapped back onto the
    /// image's grid ([`grid::back_to`]) before the threshold.
    pub fn segment_heart(&self, image: &Volume<f32>, heart: &VolumeMesh) -> Result<Volume<u8>, UnetError> {
        let region = heart_region(image, heart, data::HEART_MARGIN_MM)?;
        let t = self.info.config.spacing_mm;
        let sp = image.spacing();
        let ratio = sp.iter().map(|s| s / t).fold(1.0f64, |a, r| a.max(r).max(1.0 / r));
        if ratio <= 1.25 {
            return self.segment(image, Some(region));
        }
        // a finer (or coarser) scan: the network sees the region at its own spacing
        tracing::info!("image spacing {sp:.2?} mm: the U-Net runs on the heart's region resampled to {t} mm");
        let model_image = grid::to_spacing(image, region, t, augment::OUTSIDE_HU);
        let p = self.probability(&model_image, None)?;
        let back = grid::back_to(&p, image.dims, *image.affine(), region);
        let th = self.options.threshold as f32;
        Ok(back.map(|v| u8::from(v >= th)))
    }
}
