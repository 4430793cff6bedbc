//! Sliding-window inference with Gaussian blending.
//!
//! The region to segment (the whole image, or a world box — e.g. the heart mesh's bounding box
//! plus a margin, which saves most of the time on a 128³ CTA) is covered by cubic windows of
//! edge `crop` (the model's, or the region's extent rounded up to a multiple of
//! `2^(levels-1)` when that is smaller) placed with the given overlap; each window's
//! probabilities are weighted by a Gaussian importance map (σ = edge/8, as nnU-Net) and the
//! weighted sum is divided by the summed weights. Voxels outside the image (padding) read as
//! −1000 HU. A region that fits one window is one forward pass of the region itself, so the
//! result equals a direct forward pass of the network on it. Voxels outside the region get
//! probability 0.
//!
//! Test-time mirroring ([`InferOptions::mirror_axes`], on by default): the probability is
//! the mean of that pass and of passes on the region mirrored along the chosen axes, each
//! mirrored back.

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
    /// passes; 0b111: 8). The identity pass is the single pass; a mirrored one sees the
    /// region alone, padded like the image's edges where a window overhangs it. The
    /// shipped model was trained without mirroring; the default was chosen on calibration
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
    // the identity: exactly the single pass
    let mut out = predict_once(model, config, image, region, opts, device)?;
    let axes = opts.mirror_axes & 0b111;
    if axes == 0 {
        return Ok(out);
    }
    let (lo, r) = region_box(image, region, opts)?;
    let sub = image.crop(lo, std::array::from_fn(|a| lo[a] + r[a]));
    let mut acc: Vec<f32> = (0..sub.len())
        .map(|k| {
            let q = sub.ijk(k);
            out.get(lo[0] + q[0], lo[1] + q[1], lo[2] + q[2])
        })
        .collect();
    // then every other combination of the mirrored axes, summed in this order; a
    // mirrored pass sees the region alone (mirroring is its own inverse)
    let passes: Vec<u8> = (1..8u8).filter(|f| f & !axes == 0).collect();
    for &f in &passes {
        let p = predict_once(model, config, &mirror(&sub, f), None, opts, device)?;
        acc.iter_mut().zip(&mirror(&p, f).data).for_each(|(a, b)| *a += b);
    }
    let n = (passes.len() + 1) as f32;
    for (k, v) in acc.iter().enumerate() {
        let q = sub.ijk(k);
        out.set(lo[0] + q[0], lo[1] + q[1], lo[2] + q[2], v / n);
    }
    Ok(out)
}

/// `v` with the voxel axes of bitmask `axes` reversed.
fn mirror(v: &Volume<f32>, axes: u8) -> Volume<f32> {
    let d = v.dims;
    let m = |i: usize, a: usize| if axes >> a & 1 == 1 { d[a] - 1 - i } else { i };
    Volume::from_fn(d, *v.affine(), |x, y, z| v.get(m(x, 0), m(y, 1), m(z, 2)))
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
    let m = config.multiple();
    let crop = opts.window.unwrap_or(config.crop);
    if crop == 0 || !crop.is_multiple_of(m) {
        return Err(UnetError::Input(format!("window {crop}: use a multiple of {m}")));
    }
    let w: [usize; 3] = std::array::from_fn(|a| crop.min(round_up(r[a], m)));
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
