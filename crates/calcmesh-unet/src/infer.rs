//! Sliding-window inference with Gaussian blending.
//!
//! The region to segment (the whole image, or a world box — e.g. the heart mesh's bounding box
//! plus a margin, which saves most of the time on a 128³ CTA) is covered by cubic windows of
//! edge `crop` (the model's, or the region's extent rounded up to a multiple of
//! `2^(levels-1)` when that is smaller) placed with the given overlap; each window's
//! probabilities are weighted by a Gaussian importance map (σ = edge/8, as nnU-Net) and the
//! weighted sum is divided by the summed weights. Voxels outside the image (padding) read as
//! −1000 HU. A region that fits one window is one forward pass of the region itself, so the
//! single pass equals a direct forward pass of the network on it. Voxels outside the region
//! get probability 0.
//!
//! Test-time mirroring ([`InferOptions::mirror_axes`], on by default): the probability is
//! the mean of that pass and of passes on the region mirrored along the chosen axes, each
//! mirrored back; a window reaching past the region reads the mirror image of what the
//! single pass's reads, so the average is mirror-equivariant about the region's centre.

use crate::data::normalise;
use crate::model::{UNet, UNetConfig};
use crate::UnetError;
use burn::prelude::*;
use calcmesh_mesh::Volume;
use serde::{Deserialize, Serialize};

/// Options of [`predict`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InferOptions {
    /// Fraction of a window shared with its neighbour (0 ≤ overlap < 1; nnU-Net: 0.5).
    pub overlap: f64,
    /// Window edge in voxels; `None`: the model's crop.
    pub window: Option<usize>,
    /// Probability at or above which a voxel is calcium.
    pub threshold: f64,
    /// Gaussian blending (`false`: uniform weights).
    pub gaussian: bool,
    /// Test-time mirroring: bit `a` set mirrors voxel axis `a`; the probability is the
    /// mean over every combination of the set axes, each a pass of the network on the
    /// mirrored region mapped back (0: one pass; the default 0b011, axes i and j: 4
    /// passes; 0b111: 8; higher bits are refused). The identity pass is the single pass.
    /// The shipped model was trained without mirroring; the default was chosen on calibration
    /// phantoms (`docs/evaluation.md`, U-Net segmenter), where it gained about 0.01 of
    /// Dice in 4 passes, within the inference budget of 5 s per 128³ scan, which 8 passes
    /// would overrun.
    pub mirror_axes: u8,
}

impl Default for InferOptions {
    fn default() -> Self {
        InferOptions { overlap: 0.5, window: None, threshold: 0.5, gaussian: true, mirror_axes: 0b011 }
    }
}

/// Window starts along one axis of extent `r` for windows of edge `w`: evenly spaced from 0
/// to `r − w` with a step of at most `w·(1 − overlap)`.
pub fn window_starts(r: usize, w: usize, overlap: f64) -> Vec<usize> {
    if r <= w {
        return vec![0];
    }
    let step = ((w as f64) * (1.0 - overlap)).max(1.0);
    let n = (((r - w) as f64) / step).ceil() as usize + 1;
    (0..n).map(|t| ((t as f64) * (r - w) as f64 / (n - 1) as f64).round() as usize).collect()
}

fn gaussian_map(w: [usize; 3], gaussian: bool) -> Vec<f32> {
    let g1 = |n: usize| -> Vec<f64> {
        let c = (n as f64 - 1.0) / 2.0;
        let s = n as f64 / 8.0;
        (0..n).map(|x| if gaussian { (-0.5 * ((x as f64 - c) / s).powi(2)).exp() } else { 1.0 }).collect()
    };
    let (gx, gy, gz) = (g1(w[0]), g1(w[1]), g1(w[2]));
    let mut out = Vec::with_capacity(w[0] * w[1] * w[2]);
    for z in 0..w[2] {
        for y in 0..w[1] {
            for x in 0..w[0] {
                // floor keeps the border windows' edges from dividing by ~0
                out.push((gx[x] * gy[y] * gz[z]).max(1e-3) as f32);
            }
        }
    }
    out
}

fn round_up(v: usize, m: usize) -> usize {
    v.div_ceil(m) * m
}

/// Probability of calcium on the grid of `image`, computed inside the voxel box `region`
/// (`[lo, hi)`; `None` = whole image) and 0 elsewhere, averaged over the mirrorings of
/// [`InferOptions::mirror_axes`]. `model` must be on a plain (non-autodiff) `device`.
pub fn predict(
    model: &UNet,
    config: &UNetConfig,
    image: &Volume<f32>,
    region: Option<([usize; 3], [usize; 3])>,
    opts: &InferOptions,
    device: &Device,
) -> Result<Volume<f32>, UnetError> {
    if opts.mirror_axes > 0b111 {
        return Err(UnetError::Input(format!(
            "mirror_axes {:#b}: use bits 0-2 (voxel axes i, j, k)",
            opts.mirror_axes
        )));
    }
    // the identity: exactly the single pass
    let mut out = predict_once(model, config, image, region, opts, device)?;
    let axes = opts.mirror_axes;
    if axes == 0 {
        return Ok(out);
    }
    let (lo, r) = region_box(image, region, opts)?;
    // a region narrower than a window: the single pass's windows read past its far end,
    // up to the window's edge
    let w = window_edges(config, opts, r)?;
    let ext: [usize; 3] = std::array::from_fn(|a| r[a].max(w[a]));
    // then every other combination of the mirrored axes, added in this order. Voxel x of
    // pass f's grid is image voxel `src(f, x)`: along a mirrored axis the region reversed,
    // and what the windows read past it lies past the region's near end, the mirror image
    // of the single pass's (outside the image, air, as there)
    let src = |f: u8, x: usize, a: usize| -> i64 {
        if (f >> a) & 1 == 1 {
            (lo[a] + r[a]) as i64 - 1 - x as i64
        } else {
            (lo[a] + x) as i64
        }
    };
    let passes: Vec<u8> = (1..8u8).filter(|f| f & !axes == 0).collect();
    for &f in &passes {
        let mirrored = Volume::from_fn(ext, *image.affine(), |x, y, z| {
            image.get_checked(src(f, x, 0), src(f, y, 1), src(f, z, 2)).unwrap_or(crate::augment::OUTSIDE_HU as f32)
        });
        let p = predict_once(model, config, &mirrored, Some(([0; 3], r)), opts, device)?;
        for z in 0..r[2] {
            for y in 0..r[1] {
                for x in 0..r[0] {
                    let q = [src(f, x, 0), src(f, y, 1), src(f, z, 2)].map(|v| v as usize);
                    out.set(q[0], q[1], q[2], out.get(q[0], q[1], q[2]) + p.get(x, y, z));
                }
            }
        }
    }
    let n = (passes.len() + 1) as f32;
    for z in lo[2]..lo[2] + r[2] {
        for y in lo[1]..lo[1] + r[1] {
            for x in lo[0]..lo[0] + r[0] {
                out.set(x, y, z, out.get(x, y, z) / n);
            }
        }
    }
    Ok(out)
}

/// The edges of the windows over a region of extent `r`: the window (the model's crop
/// unless `opts` gives one), or the extent rounded up to a multiple of the network's
/// where that is smaller.
fn window_edges(config: &UNetConfig, opts: &InferOptions, r: [usize; 3]) -> Result<[usize; 3], UnetError> {
    let m = config.multiple();
    let crop = opts.window.unwrap_or(config.crop);
    if crop == 0 || !crop.is_multiple_of(m) {
        return Err(UnetError::Input(format!("window {crop}: use a multiple of {m}")));
    }
    Ok(std::array::from_fn(|a| crop.min(round_up(r[a], m))))
}

/// The region's first voxel and extent, clamped to the image, or why there is none (or
/// the overlap is out of range).
fn region_box(
    image: &Volume<f32>,
    region: Option<([usize; 3], [usize; 3])>,
    opts: &InferOptions,
) -> Result<([usize; 3], [usize; 3]), UnetError> {
    if image.is_empty() {
        return Err(UnetError::Input(format!("the image has no voxels ({:?})", image.dims)));
    }
    if !(0.0..1.0).contains(&opts.overlap) {
        return Err(UnetError::Input(format!("overlap {}: use 0 <= overlap < 1", opts.overlap)));
    }
    let (lo, hi) = region.unwrap_or(([0; 3], image.dims));
    let r: [usize; 3] = std::array::from_fn(|a| hi[a].min(image.dims[a]).saturating_sub(lo[a]));
    if r.contains(&0) {
        return Err(UnetError::Input(format!(
            "the region {lo:?}..{hi:?} holds no voxel of the {:?} image",
            image.dims
        )));
    }
    Ok((lo, r))
}

fn predict_once(
    model: &UNet,
    config: &UNetConfig,
    image: &Volume<f32>,
    region: Option<([usize; 3], [usize; 3])>,
    opts: &InferOptions,
    device: &Device,
) -> Result<Volume<f32>, UnetError> {
    let (lo, r) = region_box(image, region, opts)?;
    let w = window_edges(config, opts, r)?;
    let g = gaussian_map(w, opts.gaussian);
    let starts: [Vec<usize>; 3] = std::array::from_fn(|a| window_starts(r[a], w[a], opts.overlap));
    let mut acc = vec![0f32; r[0] * r[1] * r[2]];
    let mut wsum = vec![0f32; r[0] * r[1] * r[2]];
    let low = config.window;
    for &sz in &starts[2] {
        for &sy in &starts[1] {
            for &sx in &starts[0] {
                let mut x = Vec::with_capacity(w[0] * w[1] * w[2]);
                for z in 0..w[2] {
                    for y in 0..w[1] {
                        for xx in 0..w[0] {
                            let p = [lo[0] + sx + xx, lo[1] + sy + y, lo[2] + sz + z];
                            let v = image
                                .get_checked(p[0] as i64, p[1] as i64, p[2] as i64)
                                .unwrap_or(crate::augment::OUTSIDE_HU as f32);
                            x.push(normalise(v, low));
                        }
                    }
                }
                let t = Tensor::<5>::from_data(TensorData::new(x, [1, 1, w[2], w[1], w[0]]), device);
                let p = model
                    .forward_prob(t)
                    .into_data()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .map_err(|e| UnetError::Input(format!("reading the network output failed: {e:?}")))?;
                for z in 0..w[2] {
                    let rz = sz + z;
                    if rz >= r[2] {
                        continue;
                    }
                    for y in 0..w[1] {
                        let ry = sy + y;
                        if ry >= r[1] {
                            continue;
                        }
                        for xx in 0..w[0] {
                            let rx = sx + xx;
                            if rx >= r[0] {
                                continue;
                            }
                            let q = xx + w[0] * (y + w[1] * z);
                            let n = rx + r[0] * (ry + r[1] * rz);
                            acc[n] += p[q] * g[q];
                            wsum[n] += g[q];
                        }
                    }
                }
            }
        }
    }
    let mut out = Volume::filled(image.dims, *image.affine(), 0f32);
    for z in 0..r[2] {
        for y in 0..r[1] {
            for x in 0..r[0] {
                let n = x + r[0] * (y + r[1] * z);
                out.set(lo[0] + x, lo[1] + y, lo[2] + z, acc[n] / wsum[n]);
            }
        }
    }
    Ok(out)
}

/// Binary mask (1 = calcium) of [`predict`] at `opts.threshold`.
pub fn segment(
    model: &UNet,
    config: &UNetConfig,
    image: &Volume<f32>,
    region: Option<([usize; 3], [usize; 3])>,
    opts: &InferOptions,
    device: &Device,
) -> Result<Volume<u8>, UnetError> {
    let p = predict(model, config, image, region, opts, device)?;
    Ok(p.map(|v| (v as f64 >= opts.threshold) as u8))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_cover_the_axis_with_the_overlap() {
        assert_eq!(window_starts(50, 64, 0.5), vec![0]);
        assert_eq!(window_starts(64, 64, 0.5), vec![0]);
        let s = window_starts(128, 64, 0.5);
        assert_eq!(s, vec![0, 32, 64]);
        let s = window_starts(100, 64, 0.5);
        assert_eq!(*s.last().unwrap(), 36);
        assert!(s.windows(2).all(|p| p[1] - p[0] <= 32));
    }
}
