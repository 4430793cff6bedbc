//! The 3-D U-Net (a "modified 3D U-net", paper: DLCa2Seg).
//!
//! ```text
//! level 0   enc.0: block(1 → b)                                  dec.0: block(2b → b) → head (1×1×1 conv → 1 logit)
//!              │ stride-2 conv                                       ▲ concat(up.0(x), enc.0)
//! level 1   enc.1: block(b → 2b, first conv stride 2)            dec.1: block(4b → 2b)
//!              │                                                     ▲ concat(up.1(x), enc.1)
//! level 2   enc.2: block(2b → 4b, first conv stride 2) → dropout ────┘ up.1: ConvTranspose3d(4b → 2b, k 2, s 2)
//! ```
//!
//! A *block* is `conv 3³ → InstanceNorm → LeakyReLU(0.01) → conv 3³ → InstanceNorm → LeakyReLU`
//! (padding 1). Downsampling is the strided first convolution of each deeper block (nnU-Net
//! style; burn 0.22 has no MaxPool3d), upsampling a transposed convolution with kernel and
//! stride 2, and every decoder level concatenates the encoder's features of the same level
//! (skip connection; `[up, skip]` in that channel order). Dropout acts on the bottleneck's
//! output while training. The output is one logit per voxel; [`UNet::forward_prob`] applies the
//! sigmoid.
//!
//! Spatial sizes must be multiples of `2^(levels-1)` ([`UNetConfig::multiple`]); the
//! sliding-window inference pads to that.
//!
//! # Tensor layout
//!
//! Tensors are `[batch, channel, k, j, i]`: a [`calcmesh_mesh::Volume`]'s data (i fastest) is
//! a C-order array of shape `[nk, nj, ni]`. The weights module imports models trained on
//! `(i, j, k)` arrays (nibabel/MONAI order).

use burn::module::Module;
use burn::nn::conv::{Conv3d, Conv3dConfig, ConvTranspose3d, ConvTranspose3dConfig};
use burn::nn::{Dropout, DropoutConfig, InstanceNorm, InstanceNormConfig, PaddingConfig3d};
use burn::prelude::*;
use burn::tensor::activation::{leaky_relu, sigmoid};
use serde::{Deserialize, Serialize};

/// Negative slope of the LeakyReLU activations.
pub const LEAKY_SLOPE: f64 = 0.01;

/// Architecture and preprocessing of a model; stored as JSON next to the weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UNetConfig {
    /// Filters of the first level; level `l` has `base · 2^l` (paper: 16).
    pub base: usize,
    /// Resolution levels including the bottleneck (paper's U-Net: 3).
    pub levels: usize,
    /// Dropout probability on the bottleneck while training.
    pub dropout: f64,
    /// Intensity window in HU: the image is clipped to it and mapped linearly to `[0, 1]`
    /// (paper's best: `[-200, 1500]`).
    pub window: [f64; 2],
    /// Edge of the cubic crop (voxels) used for training and sliding-window inference
    /// (paper: 128 at 1.25 mm).
    pub crop: usize,
    /// Voxel spacing (mm) the model was trained at; informational, inference runs at the
    /// image's own spacing and warns when it differs by more than 25 %.
    pub spacing_mm: f64,
}

impl Default for UNetConfig {
    fn default() -> Self {
        UNetConfig { base: 16, levels: 3, dropout: 0.1, window: [-200.0, 1500.0], crop: 128, spacing_mm: 1.25 }
    }
}

impl UNetConfig {
    /// Spatial sizes must be multiples of this (`2^(levels-1)`).
    pub fn multiple(&self) -> usize {
        1 << (self.levels - 1)
    }

    /// Checks ranges; the message names the field and what to use.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=256).contains(&self.base) {
            return Err(format!("base = {}: use 1..=256 filters", self.base));
        }
        if !(2..=6).contains(&self.levels) {
            return Err(format!("levels = {}: use 2..=6", self.levels));
        }
        if !(self.dropout.is_finite() && (0.0..1.0).contains(&self.dropout)) {
            return Err(format!("dropout = {}: use 0 <= p < 1", self.dropout));
        }
        if !(self.window[0].is_finite() && self.window[1].is_finite() && self.window[0] < self.window[1]) {
            return Err(format!("window = {:?}: use [low, high] HU with low < high", self.window));
        }
        let m = self.multiple();
        if self.crop < m || !self.crop.is_multiple_of(m) || self.crop > 512 {
            return Err(format!("crop = {}: use a multiple of {m} (2^(levels-1)) up to 512", self.crop));
        }
        if !(self.spacing_mm.is_finite() && self.spacing_mm > 0.0) {
            return Err(format!("spacing_mm = {}: use a positive spacing", self.spacing_mm));
        }
        Ok(())
    }

    /// A freshly initialised network (weights from the device's seeded RNG).
    pub fn init(&self, device: &Device) -> UNet {
        let b = self.base;
        let ch = |l: usize| b << l;
        let enc = (0..self.levels)
            .map(|l| Block::new(if l == 0 { 1 } else { ch(l - 1) }, ch(l), if l == 0 { 1 } else { 2 }, device))
            .collect();
        let up = (0..self.levels - 1)
            .map(|l| ConvTranspose3dConfig::new([ch(l + 1), ch(l)], [2, 2, 2]).with_stride([2, 2, 2]).init(device))
            .collect();
        let dec = (0..self.levels - 1).map(|l| Block::new(2 * ch(l), ch(l), 1, device)).collect();
        let head = Conv3dConfig::new([b, 1], [1, 1, 1]).init(device);
        UNet { enc, up, dec, head, dropout: DropoutConfig::new(self.dropout).init() }
    }
}

/// Two 3³ convolutions, each followed by InstanceNorm and LeakyReLU.
#[derive(Module, Debug)]
pub struct Block {
    /// First convolution (stride 2 in the encoder's deeper levels).
    pub conv1: Conv3d,
    /// Its normalisation.
    pub norm1: InstanceNorm,
    /// Second convolution.
    pub conv2: Conv3d,
    /// Its normalisation.
    pub norm2: InstanceNorm,
}

impl Block {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Block {
        let conv = |a: usize, s: usize| {
            Conv3dConfig::new([a, cout], [3, 3, 3])
                .with_stride([s, s, s])
                .with_padding(PaddingConfig3d::Explicit(1, 1, 1))
                .init(device)
        };
        Block {
            conv1: conv(cin, stride),
            norm1: InstanceNormConfig::new(cout).init(device),
            conv2: conv(cout, 1),
            norm2: InstanceNormConfig::new(cout).init(device),
        }
    }

    fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let x = leaky_relu(self.norm1.forward(self.conv1.forward(x)), LEAKY_SLOPE);
        leaky_relu(self.norm2.forward(self.conv2.forward(x)), LEAKY_SLOPE)
    }
}

/// The network; build it with [`UNetConfig::init`] or load it with `load_model` (weights
/// module).
#[derive(Module, Debug)]
pub struct UNet {
    /// Encoder blocks, one per level (level 0 first).
    pub enc: Vec<Block>,
    /// Transposed convolutions: `up[l]` brings level `l+1` to level `l`.
    pub up: Vec<ConvTranspose3d>,
    /// Decoder blocks: `dec[l]` at level `l`.
    pub dec: Vec<Block>,
    /// 1×1×1 convolution to one logit.
    pub head: Conv3d,
    /// Bottleneck dropout.
    pub dropout: Dropout,
}

impl UNet {
    /// Number of levels.
    pub fn levels(&self) -> usize {
        self.enc.len()
    }

    /// Logits `[n, 1, d, h, w]` of a normalised input `[n, 1, d, h, w]` (sizes multiples of
    /// `2^(levels-1)`).
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let levels = self.levels();
        let mut skips = Vec::with_capacity(levels);
        let mut x = x;
        for (l, block) in self.enc.iter().enumerate() {
            x = block.forward(x);
            if l + 1 < levels {
                skips.push(x.clone());
            }
        }
        x = self.dropout.forward(x);
        for l in (0..levels - 1).rev() {
            let up = self.up[l].forward(x);
            let skip = skips.pop().expect("one skip per level");
            x = self.dec[l].forward(Tensor::cat(vec![up, skip], 1));
        }
        self.head.forward(x)
    }

    /// Probabilities (sigmoid of [`UNet::forward`]).
    pub fn forward_prob(&self, x: Tensor<5>) -> Tensor<5> {
        sigmoid(self.forward(x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_validation_names_the_field() {
        assert!(UNetConfig::default().validate().is_ok());
        let bad = UNetConfig { crop: 30, ..Default::default() };
        assert!(bad.validate().unwrap_err().contains("crop"));
        let bad = UNetConfig { window: [100.0, 0.0], ..Default::default() };
        assert!(bad.validate().unwrap_err().contains("window"));
        assert_eq!(UNetConfig { levels: 4, ..Default::default() }.multiple(), 8);
    }
}
