//! The model's grid: a region of an image resampled to the isotropic spacing the U-Net was
//! trained at, and the network's probabilities mapped back onto the image's own grid.
//!
//! Clinical CTA comes at 0.3–0.8 mm; the shipped model sees calcium at 1.25 mm (the paper
//! resamples every scan to 128³ first). [`to_spacing`] is what both the training data
//! (phantoms acquired at 0.4–1.25 mm, see the data module's `randomised_params`) and the
//! inference of a finer image go through, so the network sees the same resampling in both.
//!
//! Resampling keeps the image's axis directions and the region's extent: the new grid's
//! `n_a = max(1, round(m_a · s_a / t))` voxels of edge `t` span the region's `m_a` source
//! voxels of edge `s_a` (from the first voxel's outer face), and each new voxel is the
//! trilinear sample of the source after an anti-aliasing Gaussian of σ = (t/s_a − 1)/2
//! source voxels along axis `a` (none where the source is already as coarse).

use calcmesh_mesh::{Affine, Volume};

/// The voxels `[lo, hi)` of `image` on an isotropic grid of spacing `t` mm (module docs);
/// samples that reach outside the image read `outside`.
pub fn to_spacing(image: &Volume<f32>, region: ([usize; 3], [usize; 3]), t: f64, outside: f64) -> Volume<f32> {
    let (lo, hi) = region;
    let s = image.spacing();
    let sigma = s.map(|sa| ((t / sa - 1.0) / 2.0).max(0.0));
    let reach = sigma.map(|g| if g > 0.0 { (3.0 * g).ceil() as usize + 1 } else { 1 });
    let blo = [0, 1, 2].map(|a| lo[a].saturating_sub(reach[a]));
    let bhi = [0, 1, 2].map(|a| (hi[a] + reach[a]).min(image.dims[a]));
    let mut src = image.crop(blo, bhi);
    if sigma.iter().any(|&g| g > 0.0) {
        calcmesh_phantom::cta::gaussian_blur(&mut src.data, src.dims, sigma);
    }
    let (dims, affine) = model_grid(image.affine(), region, s, t);
    src.resample_linear(dims, affine, outside)
}

/// The grid of [`to_spacing`]: dims and affine of the isotropic `t` mm grid over the
/// voxels `[lo, hi)` of an image with affine `affine` and spacing `s`.
pub fn model_grid(affine: &Affine, region: ([usize; 3], [usize; 3]), s: [f64; 3], t: f64) -> ([usize; 3], Affine) {
    let (lo, hi) = region;
    let dims = [0, 1, 2].map(|a| (((hi[a] - lo[a]) as f64 * s[a] / t).round() as usize).max(1));
    let m = affine.linear();
    let f = s.map(|sa| t / sa);
    let linear = [0, 1, 2].map(|r| [0, 1, 2].map(|c| m[r][c] * f[c]));
    // voxel 0's centre: half a new voxel inside the region's outer face
    let corner = [0, 1, 2].map(|a| lo[a] as f64 - 0.5 + 0.5 * f[a]);
    (dims, Affine::from_parts(linear, affine.apply(corner)))
}

/// `values` (on any grid) sampled trilinearly at the voxel centres `[lo, hi)` of the grid
/// `(dims, affine)`, positions clamped to `values`' outer voxel centres; 0 outside `[lo, hi)`.
pub fn back_to(
    values: &Volume<f32>,
    dims: [usize; 3],
    affine: Affine,
    region: ([usize; 3], [usize; 3]),
) -> Volume<f32> {
    let (lo, hi) = region;
    Volume::from_fn(dims, affine, |i, j, k| {
        let v = [i, j, k];
        if (0..3).any(|a| v[a] < lo[a] || v[a] >= hi[a]) {
            return 0.0;
        }
        let w = affine.apply([i as f64, j as f64, k as f64]);
        // clamped to the outer voxel centres: a region's first and last voxels lie up to
        // half a model voxel beyond them
        let v = values.world_to_voxel(w);
        let c = [0, 1, 2].map(|a| v[a].clamp(0.0, (values.dims[a] - 1) as f64));
        values.sample_voxel_trilinear(c, 0.0) as f32
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_model_grid_spans_the_region_and_keeps_the_axes() {
        let affine = Affine::from_parts([[-0.4, 0.0, 0.0], [0.0, -0.4, 0.0], [0.0, 0.0, 0.5]], [10.0, 20.0, -30.0]);
        let (dims, a) = model_grid(&affine, ([10, 0, 4], [110, 50, 54]), [0.4, 0.4, 0.5], 1.25);
        assert_eq!(dims, [32, 16, 20]);
        assert_eq!(a.spacing(), [1.25, 1.25, 1.25]);
        // the first new voxel's outer face is the region's first voxel's outer face
        let face_src = affine.apply([9.5, -0.5, 3.5]);
        let face_new = a.apply([-0.5, -0.5, -0.5]);
        for k in 0..3 {
            assert!((face_src[k] - face_new[k]).abs() < 1e-9, "{face_src:?} vs {face_new:?}");
        }
        // and the directions are the source's (x and y flipped)
        assert!(a.linear()[0][0] < 0.0 && a.linear()[1][1] < 0.0 && a.linear()[2][2] > 0.0);
    }

    #[test]
    fn resampling_a_linear_ramp_is_exact_inside_and_back_mapping_restores_it() {
        // a ramp is kept by the Gaussian (symmetric) and by trilinear sampling, away from
        // the edges where the blur clamps
        let affine = Affine::scaling([0.5, 0.5, 0.5]);
        let ramp = |p: [f64; 3]| (3.0 * p[0] - 2.0 * p[1] + p[2]) as f32;
        let img = Volume::from_fn([60, 60, 60], affine, |i, j, k| ramp(affine.apply([i as f64, j as f64, k as f64])));
        let region = ([10, 10, 10], [50, 50, 50]);
        let r = to_spacing(&img, region, 1.25, -1000.0);
        assert_eq!(r.dims, [16, 16, 16]);
        for (n, &v) in r.data.iter().enumerate() {
            let w = r.voxel_to_world(r.ijk(n).map(|x| x as f64));
            assert!((v - ramp(w)).abs() < 1e-3, "{v} vs {} at {w:?}", ramp(w));
        }
        let back = back_to(&r, img.dims, affine, ([14, 14, 14], [46, 46, 46]));
        assert_eq!(back.get(0, 0, 0), 0.0);
        for k in 14..46 {
            let (i, j) = (20, 30);
            let w = affine.apply([i as f64, j as f64, k as f64]);
            assert!((back.get(i, j, k) - ramp(w)).abs() < 1e-3);
        }
    }

    #[test]
    fn downsampling_keeps_a_blob_s_volume_and_smooths_it() {
        let affine = Affine::scaling([0.4, 0.4, 0.4]);
        let c = [16.0, 16.0, 16.0];
        let img = Volume::from_fn([80, 80, 80], affine, |i, j, k| {
            let p = affine.apply([i as f64, j as f64, k as f64]);
            let d2 = (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f64>();
            if d2 < 9.0 {
                1.0f32
            } else {
                0.0
            }
        });
        let r = to_spacing(&img, ([0; 3], [80; 3]), 1.25, 0.0);
        let vol_src: f64 = img.data.iter().map(|&v| v as f64).sum::<f64>() * 0.064;
        let vol_new: f64 = r.data.iter().map(|&v| v as f64).sum::<f64>() * 1.25f64.powi(3);
        assert!((vol_new / vol_src - 1.0).abs() < 0.05, "{vol_src} mm³ became {vol_new} mm³");
        assert!(r.data.iter().any(|&v| v > 0.05 && v < 0.95), "no partial-volume voxels");
    }
}
