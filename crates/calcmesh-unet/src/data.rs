//! Training data: image/label cases from an nnU-Net-style folder or from phantoms, intensity
//! normalisation, and crop sampling.
//!
//! # Folder layout (nnU-Net style)
//!
//! ```text
//! DIR/imagesTr/<case>_0000.nii.gz   CTA in HU (one channel; `.nii` also accepted)
//! DIR/labelsTr/<case>.nii.gz        calcification label on the same grid (> 0 = calcium)
//! ```
//!
//! Every image needs its label with the same dimensions and affine (to 1e-3 mm); cases are
//! sorted by name. An optional `DIR/roisTr/<case>.json` with `{"min": [x, y, z], "max": [x,
//! y, z]}` (world mm) restricts where background crops are drawn (e.g. the aortic root box);
//! without it the whole image is used.

use crate::augment::{random_displacement, sample_crop, AugmentConfig};
use crate::UnetError;
use calcmesh_mesh::Volume;
use calcmesh_phantom::{PhantomParams, Preset};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

/// One training or validation case.
#[derive(Clone, Debug)]
pub struct Case {
    /// Case name (file stem or `phantom-<seed>-<preset>`).
    pub name: String,
    /// Image in HU.
    pub image: Volume<f32>,
    /// Label on the image grid (1 = calcium).
    pub label: Volume<u8>,
    /// Voxel box `[lo, hi)` where background crop centres are drawn.
    pub roi: ([usize; 3], [usize; 3]),
    /// Foreground voxel indices (for foreground-centred crops).
    pub foreground: Vec<[usize; 3]>,
}

impl Case {
    /// A case; `roi_world` (min, max, margin mm) restricts background crops.
    pub fn new(
        name: String,
        image: Volume<f32>,
        label: Volume<u8>,
        roi_world: Option<([f64; 3], [f64; 3], f64)>,
    ) -> Result<Case, String> {
        if image.dims != label.dims {
            return Err(format!("{name}: image is {:?} voxels but label {:?}", image.dims, label.dims));
        }
        let (a, b) = (image.affine().0, label.affine().0);
        let worst = (0..3).flat_map(|r| (0..4).map(move |c| (a[r][c] - b[r][c]).abs())).fold(0.0, f64::max);
        if worst > 1e-3 {
            return Err(format!(
                "{name}: image and label affines differ by {worst:.4} mm; resample the label onto the image grid"
            ));
        }
        let roi = match roi_world {
            Some((lo, hi, m)) => {
                let r = image.index_box(lo, hi, m);
                if (0..3).any(|k| r.0[k] >= r.1[k]) {
                    return Err(format!("{name}: the region of interest lies outside the image"));
                }
                r
            }
            None => ([0; 3], image.dims),
        };
        let label = label.map(|v| (v != 0) as u8);
        let foreground = (0..label.len()).filter(|&n| label.data[n] != 0).map(|n| label.ijk(n)).collect();
        Ok(Case { name, image, label, roi, foreground })
    }

    /// Voxel centre of a training crop: with probability `fg_fraction` (and when the case has
    /// calcium) a random calcium voxel, else a uniform voxel of the ROI; plus a uniform
    /// translation of up to `translate` voxels per axis.
    pub fn sample_centre(&self, fg_fraction: f64, translate: f64, rng: &mut ChaCha8Rng) -> [f64; 3] {
        let base = if !self.foreground.is_empty() && rng.gen_bool(fg_fraction.clamp(0.0, 1.0)) {
            let v = self.foreground[rng.gen_range(0..self.foreground.len())];
            v.map(|x| x as f64)
        } else {
            std::array::from_fn(|a| rng.gen_range(self.roi.0[a]..self.roi.1[a]) as f64)
        };
        std::array::from_fn(|a| {
            let t = if translate > 0.0 { rng.gen_range(-translate..=translate) } else { 0.0 };
            base[a] + t.round()
        })
    }

    /// Centre of the validation crop: the foreground centroid, else the ROI centre.
    pub fn fixed_centre(&self) -> [f64; 3] {
        if self.foreground.is_empty() {
            std::array::from_fn(|a| ((self.roi.0[a] + self.roi.1[a]) / 2) as f64)
        } else {
            let n = self.foreground.len() as f64;
            std::array::from_fn(|a| (self.foreground.iter().map(|v| v[a] as f64).sum::<f64>() / n).round())
        }
    }
}

/// Clip to `window` (HU) and map linearly to `[0, 1]`; NaN → 0.
pub fn normalise(hu: f32, window: [f64; 2]) -> f32 {
    if hu.is_nan() {
        return 0.0;
    }
    let (lo, hi) = (window[0] as f32, window[1] as f32);
    (hu.clamp(lo, hi) - lo) / (hi - lo)
}

/// One crop of a batch: normalised intensities and labels, x fastest.
#[derive(Clone, Debug)]
pub struct Crop {
    /// Normalised image.
    pub x: Vec<f32>,
    /// Labels (0/1).
    pub y: Vec<u8>,
}

/// An (augmented) training crop of edge `c` around `centre`.
pub fn make_crop(
    case: &Case,
    centre: [f64; 3],
    c: usize,
    window: [f64; 2],
    aug: &AugmentConfig,
    rng: &mut ChaCha8Rng,
) -> Crop {
    let half = (c / 2) as f64;
    let corner = centre.map(|v| v - half);
    let disp = if aug.deform_prob > 0.0 && aug.deform_sigma_vox > 0.0 && rng.gen_bool(aug.deform_prob.clamp(0.0, 1.0)) {
        Some(random_displacement(c, aug.control, aug.deform_sigma_vox, rng))
    } else {
        None
    };
    let (img, y) = sample_crop(&case.image, &case.label, corner, c, disp.as_deref());
    let scale =
        if aug.intensity_scale > 0.0 { 1.0 + rng.gen_range(-aug.intensity_scale..=aug.intensity_scale) } else { 1.0 };
    let shift = if aug.intensity_shift_hu > 0.0 {
        rng.gen_range(-aug.intensity_shift_hu..=aug.intensity_shift_hu)
    } else {
        0.0
    };
    let x = img.iter().map(|&h| normalise((h as f64 * scale + shift) as f32, window)).collect();
    Crop { x, y }
}

/// Reads an nnU-Net-style folder (module docs).
pub fn load_folder(dir: &Path) -> Result<Vec<Case>, UnetError> {
    let images = dir.join("imagesTr");
    let labels = dir.join("labelsTr");
    let data_err = |path: &Path, message: String| UnetError::Data { path: path.to_path_buf(), message };
    if !images.is_dir() || !labels.is_dir() {
        return Err(data_err(
            dir,
            "expected the nnU-Net layout imagesTr/<case>_0000.nii.gz and labelsTr/<case>.nii.gz".into(),
        ));
    }
    let mut names: Vec<(String, PathBuf)> = Vec::new();
    for entry in std::fs::read_dir(&images).map_err(|e| calcmesh_io::IoError::os(&images, e))? {
        let entry = entry.map_err(|e| calcmesh_io::IoError::os(&images, e))?;
        let file = entry.file_name().to_string_lossy().to_string();
        let stem = file.strip_suffix(".nii.gz").or_else(|| file.strip_suffix(".nii"));
        match stem.and_then(|s| s.strip_suffix("_0000")) {
            Some(case) => names.push((case.to_string(), entry.path())),
            None if stem.is_some() => {
                return Err(data_err(
                    &entry.path(),
                    "image names must end in _0000.nii.gz (one channel: the CTA)".into(),
                ))
            }
            None => {}
        }
    }
    names.sort();
    if names.is_empty() {
        return Err(data_err(&images, "no <case>_0000.nii.gz images".into()));
    }
    let mut cases = Vec::with_capacity(names.len());
    for (case, image_path) in names {
        let label_path =
            [".nii.gz", ".nii"].iter().map(|e| labels.join(format!("{case}{e}"))).find(|p| p.is_file()).ok_or_else(
                || data_err(&labels.join(format!("{case}.nii.gz")), format!("case {case}: label missing")),
            )?;
        let image = calcmesh_io::nifti::read_nifti(&image_path)?.volume;
        let label = calcmesh_io::nifti::read_nifti(&label_path)?.volume.map(|v| (v > 0.5) as u8);
        let roi_path = dir.join("roisTr").join(format!("{case}.json"));
        let roi = if roi_path.is_file() {
            let text = std::fs::read_to_string(&roi_path).map_err(|e| calcmesh_io::IoError::os(&roi_path, e))?;
            #[derive(serde::Deserialize)]
            struct Roi {
                min: [f64; 3],
                max: [f64; 3],
            }
            let r: Roi = serde_json::from_str(&text).map_err(|e| {
                data_err(&roi_path, format!("line {}: {e}; expected {{\"min\": [x,y,z], \"max\": [x,y,z]}}", e.line()))
            })?;
            Some((r.min, r.max, 0.0))
        } else {
            None
        };
        cases.push(Case::new(case, image, label, roi).map_err(|m| data_err(&label_path, m))?);
    }
    Ok(cases)
}

/// Parameters of the `i`-th training phantom of a cohort starting at `seed`: presets cycle
/// through none, mild, moderate, severe, default; streak artefacts on every second phantom,
/// motion blur on every third, leaflets partly open on every fourth.
pub fn phantom_params(seed: u64, i: usize, size: usize) -> PhantomParams {
    PhantomParams {
        seed: seed + i as u64,
        preset: Preset::ALL[i % Preset::ALL.len()],
        size,
        streaks: i % 2 == 1,
        motion: i % 3 == 2,
        open_fraction: if i % 4 == 3 { 0.5 } else { 0.0 },
        ..Default::default()
    }
}

/// Margin (mm) around the heart mesh's bounding box for phantom ROIs and inference.
pub const HEART_MARGIN_MM: f64 = 10.0;

/// Bounding box (world mm) of the nodes of a heart mesh.
pub fn mesh_box(heart: &calcmesh_mesh::VolumeMesh) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &heart.nodes {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Generates phantom cases `0..n` of [`phantom_params`] (in parallel); the ROI is the heart
/// mesh's box plus [`HEART_MARGIN_MM`].
pub fn phantom_cases(seed: u64, n: usize, size: usize) -> Result<Vec<Case>, UnetError> {
    use rayon::prelude::*;
    (0..n)
        .into_par_iter()
        .map(|i| {
            let params = phantom_params(seed, i, size);
            let ph = calcmesh_phantom::generate(&params).map_err(|e| UnetError::Input(format!("phantom {i}: {e}")))?;
            let (lo, hi) = mesh_box(&ph.heart);
            let name = format!("phantom-{}-{}", params.seed, params.preset);
            Case::new(name, ph.image, ph.truth, Some((lo, hi, HEART_MARGIN_MM))).map_err(UnetError::Input)
        })
        .collect()
}

/// Splits cases into (training, validation): every case whose position `i` satisfies
/// `floor((i+1)·f) > floor(i·f)` goes to validation, so the fraction `f` is met and both
/// sides cover the presets. At least one case stays in training.
pub fn split(cases: Vec<Case>, val_fraction: f64) -> (Vec<Case>, Vec<Case>) {
    let f = val_fraction.clamp(0.0, 0.9);
    let mut train = Vec::new();
    let mut val = Vec::new();
    for (i, c) in cases.into_iter().enumerate() {
        if ((i + 1) as f64 * f).floor() > (i as f64 * f).floor() {
            val.push(c);
        } else {
            train.push(c);
        }
    }
    if train.is_empty() {
        if let Some(c) = val.pop() {
            train.push(c);
        }
    }
    (train, val)
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::Affine;

    #[test]
    fn normalise_clips_and_scales() {
        let w = [-200.0, 1500.0];
        assert_eq!(normalise(-1000.0, w), 0.0);
        assert_eq!(normalise(1500.0, w), 1.0);
        assert!((normalise(650.0, w) - 0.5).abs() < 1e-6);
        assert_eq!(normalise(f32::NAN, w), 0.0);
    }

    #[test]
    fn split_meets_the_fraction() {
        let mk = |i: usize| {
            Case::new(
                format!("c{i}"),
                Volume::filled([4, 4, 4], Affine::scaling([1.0; 3]), 0.0),
                Volume::filled([4, 4, 4], Affine::scaling([1.0; 3]), 0),
                None,
            )
            .unwrap()
        };
        let (t, v) = split((0..10).map(mk).collect(), 0.2);
        assert_eq!((t.len(), v.len()), (8, 2));
        let (t, v) = split((0..1).map(mk).collect(), 0.5);
        assert_eq!((t.len(), v.len()), (1, 0));
    }

    #[test]
    fn mismatched_grids_are_refused() {
        let img = Volume::filled([4, 4, 4], Affine::scaling([1.0; 3]), 0.0f32);
        let lab = Volume::filled([4, 4, 5], Affine::scaling([1.0; 3]), 0u8);
        assert!(Case::new("a".into(), img.clone(), lab, None).unwrap_err().contains("voxels"));
        let lab = Volume::filled([4, 4, 4], Affine::scaling([2.0; 3]), 0u8);
        assert!(Case::new("a".into(), img, lab, None).unwrap_err().contains("affines"));
    }
}
