//! Training crops with augmentation: random translation and a smooth random deformation
//! (cubic B-spline free-form deformation), plus an optional small intensity jitter.
//!
//! A crop of edge `c` is sampled at voxel positions `x + o + u(x)` of the source image, where
//! `o` is the crop's corner (the caller places it around a centre drawn by the data module's
//! `Case::sample_centre`, whose random part is the translation) and `u` is the B-spline
//! displacement: control points on a `control³` lattice spanning the crop carry
//! displacements drawn from N(0, σ²) voxels, and
//! `u(x) = Σ B(a) B(b) B(c) g[...]` with the uniform cubic B-spline basis. The image is
//! resampled trilinearly (outside the image: −1000 HU, air), the label trilinearly then
//! thresholded at ½ (so it deforms with the image).

use calcmesh_mesh::Volume;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Augmentation parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    /// Maximum translation of the crop centre, voxels (uniform in `±max` per axis).
    pub translate_vox: f64,
    /// Probability that a crop is deformed.
    pub deform_prob: f64,
    /// Standard deviation of the control-point displacements, voxels.
    pub deform_sigma_vox: f64,
    /// Control points per axis of the B-spline lattice (≥ 4).
    pub control: usize,
    /// Intensity scale jitter (uniform in `1 ± scale`), applied to HU before windowing.
    pub intensity_scale: f64,
    /// Intensity shift jitter, HU (uniform in `±shift`).
    pub intensity_shift_hu: f64,
    /// Extra white noise: σ uniform in `0..noise_hu` HU per crop (0: none).
    pub noise_hu: f64,
    /// Probability that a crop is blurred further.
    pub blur_prob: f64,
    /// Largest σ of that blur, voxels (σ uniform in `0.3..blur_sigma_vox`).
    pub blur_sigma_vox: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig {
            translate_vox: 8.0,
            deform_prob: 0.7,
            deform_sigma_vox: 1.5,
            control: 5,
            intensity_scale: 0.05,
            intensity_shift_hu: 30.0,
            noise_hu: 0.0,
            blur_prob: 0.0,
            blur_sigma_vox: 0.0,
        }
    }
}

impl AugmentConfig {
    /// No augmentation (validation crops).
    pub fn none() -> AugmentConfig {
        AugmentConfig {
            translate_vox: 0.0,
            deform_prob: 0.0,
            deform_sigma_vox: 0.0,
            control: 5,
            intensity_scale: 0.0,
            intensity_shift_hu: 0.0,
            noise_hu: 0.0,
            blur_prob: 0.0,
            blur_sigma_vox: 0.0,
        }
    }

    /// The domain randomisation of issue 26 on top of the default deformation: HU scale
    /// ±15 % and offset ±80 HU (scanners, kernels, calibration), extra noise up to σ 25 HU,
    /// and an extra blur (σ 0.3–1 voxel) on a third of the crops.
    pub fn domain() -> AugmentConfig {
        AugmentConfig {
            intensity_scale: 0.15,
            intensity_shift_hu: 80.0,
            noise_hu: 25.0,
            blur_prob: 1.0 / 3.0,
            blur_sigma_vox: 1.0,
            ..AugmentConfig::default()
        }
    }

    /// Applies the extra blur and noise (in that order) to a crop of edge `c`, in HU; draws
    /// nothing when both are off, so that the other draws stay as they were.
    pub fn blur_and_noise(&self, img: &mut [f32], c: usize, rng: &mut ChaCha8Rng) {
        if self.blur_prob > 0.0 && self.blur_sigma_vox > 0.3 && rng.gen_bool(self.blur_prob.clamp(0.0, 1.0)) {
            let s = rng.gen_range(0.3..self.blur_sigma_vox);
            calcmesh_phantom::cta::gaussian_blur(img, [c, c, c], [s; 3]);
        }
        if self.noise_hu > 0.0 {
            let sigma = rng.gen_range(0.0..self.noise_hu);
            for v in img.iter_mut() {
                // Box–Muller: one normal draw from two uniforms
                let (u1, u2): (f64, f64) = (rng.gen_range(f64::MIN_POSITIVE..1.0), rng.gen());
                *v += (sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32;
            }
        }
    }
}

/// Uniform cubic B-spline basis at fraction `t ∈ [0, 1)` (weights of the control points at
/// offsets −1, 0, 1, 2).
pub fn bspline_weights(t: f64) -> [f64; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    [(1.0 - t).powi(3) / 6.0, (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0, (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0, t3 / 6.0]
}

/// A random displacement field for a crop of edge `c`: `[c³ × 3]` voxels (x fastest).
pub fn random_displacement(c: usize, control: usize, sigma: f64, rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
    let n = control.max(4);
    let normal = |rng: &mut ChaCha8Rng| -> f64 {
        // Box–Muller
        let u1: f64 = rng.gen_range(1e-12..1.0);
        let u2: f64 = rng.gen_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    };
    let grid: Vec<[f64; 3]> =
        (0..n * n * n).map(|_| [normal(rng) * sigma, normal(rng) * sigma, normal(rng) * sigma]).collect();
    // voxel x ∈ [0, c-1] ↦ control coordinate s ∈ [0, n-1]
    let scale = if c > 1 { (n - 1) as f64 / (c - 1) as f64 } else { 0.0 };
    let axis: Vec<([usize; 4], [f64; 4])> = (0..c)
        .map(|x| {
            let s = x as f64 * scale;
            let f = s.floor().min((n - 1) as f64);
            let w = bspline_weights(s - f);
            let base = f as i64;
            let ids = [0, 1, 2, 3].map(|a| (base - 1 + a).clamp(0, n as i64 - 1) as usize);
            (ids, w)
        })
        .collect();
    let mut out = vec![[0f32; 3]; c * c * c];
    for z in 0..c {
        let (iz, wz) = axis[z];
        for y in 0..c {
            let (iy, wy) = axis[y];
            for x in 0..c {
                let (ix, wx) = axis[x];
                let mut u = [0.0f64; 3];
                for (c3, &gz) in iz.iter().enumerate() {
                    for (b, &gy) in iy.iter().enumerate() {
                        let wyz = wz[c3] * wy[b];
                        for (a, &gx) in ix.iter().enumerate() {
                            let w = wyz * wx[a];
                            let g = grid[gx + n * (gy + n * gz)];
                            u[0] += w * g[0];
                            u[1] += w * g[1];
                            u[2] += w * g[2];
                        }
                    }
                }
                out[x + c * (y + c * z)] = [u[0] as f32, u[1] as f32, u[2] as f32];
            }
        }
    }
    out
}

/// Air, HU: the value outside the image.
pub const OUTSIDE_HU: f64 = -1000.0;

/// A crop of edge `c` whose voxel `(0,0,0)` sits at source voxel `corner` (may lie partly
/// outside), deformed by `disp` when given; returns (HU values, labels), x fastest.
pub fn sample_crop(
    image: &Volume<f32>,
    label: &Volume<u8>,
    corner: [f64; 3],
    c: usize,
    disp: Option<&[[f32; 3]]>,
) -> (Vec<f32>, Vec<u8>) {
    let n = c * c * c;
    let mut img = vec![0f32; n];
    let mut lab = vec![0u8; n];
    let integer = disp.is_none() && corner.iter().all(|v| v.fract() == 0.0);
    for z in 0..c {
        for y in 0..c {
            for x in 0..c {
                let m = x + c * (y + c * z);
                let mut p = [corner[0] + x as f64, corner[1] + y as f64, corner[2] + z as f64];
                if let Some(d) = disp {
                    for a in 0..3 {
                        p[a] += d[m][a] as f64;
                    }
                }
                if integer {
                    let q = [p[0] as i64, p[1] as i64, p[2] as i64];
                    img[m] = image.get_checked(q[0], q[1], q[2]).unwrap_or(OUTSIDE_HU as f32);
                    lab[m] = label.get_checked(q[0], q[1], q[2]).unwrap_or(0).min(1);
                } else {
                    img[m] = image.sample_voxel_trilinear(p, OUTSIDE_HU) as f32;
                    lab[m] = (label.sample_voxel_trilinear(p, 0.0) >= 0.5) as u8;
                }
            }
        }
    }
    (img, lab)
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::Affine;
    use rand::SeedableRng;

    #[test]
    fn bspline_weights_partition_unity() {
        for t in [0.0, 0.3, 0.77, 0.999] {
            let w = bspline_weights(t);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(w.iter().all(|&v| v >= 0.0));
        }
    }

    #[test]
    fn displacement_is_smooth_and_bounded() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let c = 16;
        let d = random_displacement(c, 5, 2.0, &mut rng);
        let max_step = (1..c)
            .map(|x| {
                let a = d[x - 1 + c * (5 + c * 5)];
                let b = d[x + c * (5 + c * 5)];
                (0..3).map(|k| (a[k] - b[k]).abs()).fold(0.0f32, f32::max)
            })
            .fold(0.0f32, f32::max);
        assert!(max_step < 1.5, "neighbouring voxels move together: {max_step}");
        assert!(d.iter().any(|u| u[0].abs() > 0.05), "it does move");
    }

    #[test]
    fn integer_crop_without_deformation_copies_voxels() {
        let v = Volume::from_fn([6, 6, 6], Affine::scaling([1.0; 3]), |i, j, k| (i + 10 * j + 100 * k) as f32);
        let l = Volume::from_fn([6, 6, 6], Affine::scaling([1.0; 3]), |i, _, _| (i == 3) as u8);
        let (img, lab) = sample_crop(&v, &l, [2.0, 1.0, 0.0], 4, None);
        assert_eq!(img[0], 12.0);
        assert_eq!(img[1 + 4 * (2 + 4 * 3)], (3 + 30 + 300) as f32);
        assert_eq!(lab[1], 1);
        assert_eq!(img[3 + 4 * (3 + 4 * 3)], 345.0);
        let (img, lab) = sample_crop(&v, &l, [4.0, 0.0, 0.0], 4, None);
        assert_eq!(img[2], OUTSIDE_HU as f32, "source i = 6 is outside");
        assert_eq!(lab[2], 0);
    }
}
