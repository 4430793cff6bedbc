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
use rand::{Rng, SeedableRng};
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
    let (mut img, y) = sample_crop(&case.image, &case.label, corner, c, disp.as_deref());
    aug.blur_and_noise(&mut img, c, rng);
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

/// Refuses a folder that exists with anything in it (where [`write_folder`] would write).
pub fn ensure_new_folder(dir: &Path) -> Result<(), UnetError> {
    if dir.exists() {
        let mut entries = std::fs::read_dir(dir).map_err(|e| calcmesh_io::IoError::os(dir, e))?;
        if entries.next().is_some() {
            return Err(UnetError::Data {
                path: dir.to_path_buf(),
                message: "the folder is not empty; give a new or empty folder for the training data".into(),
            });
        }
    }
    Ok(())
}

/// Writes `cases` as the nnU-Net-style folder [`load_folder`] reads: the image (HU, float32)
/// and label NIfTI of each case and its ROI as `roisTr/<case>.json` (the world box of the ROI's
/// voxel centres, grown by 1e-4 mm so that reading it back selects the same voxels). `dir`
/// must be new or empty, and the case names distinct plain file names: nothing in it or
/// outside it is overwritten. On an error, the folders and files this call made are removed
/// again (and `dir`, if it made it; parent folders it made stay, empty): a half-written
/// folder would read back as a smaller training set.
pub fn write_folder(dir: &Path, cases: &[Case]) -> Result<(), UnetError> {
    if dir.as_os_str().is_empty() {
        return Err(UnetError::Data { path: dir.to_path_buf(), message: "an empty folder name".into() });
    }
    ensure_new_folder(dir)?;
    check_case_names(dir, cases)?;
    let made_dir = !dir.exists();
    let mut made = Vec::new();
    let result = write_folder_into(dir, cases, &mut made);
    if result.is_err() {
        for p in made.iter().rev() {
            // files first, then the (now empty) sub-folders; best effort
            let _ = std::fs::remove_file(p).or_else(|_| std::fs::remove_dir(p));
        }
        if made_dir {
            let _ = std::fs::remove_dir(dir);
        }
    }
    result
}

/// Case names must be distinct plain file names: a separator, `..` or a duplicate would
/// write outside `dir` or over another case.
fn check_case_names(dir: &Path, cases: &[Case]) -> Result<(), UnetError> {
    let mut seen = std::collections::HashSet::new();
    for c in cases {
        let plain = !c.name.is_empty()
            && c.name != "."
            && c.name != ".."
            && !c.name.contains(['/', '\\', '\0'])
            && Path::new(&c.name).components().count() == 1;
        let why = if !plain {
            "is not a plain file name"
        } else if !seen.insert(c.name.as_str()) {
            "is there twice"
        } else {
            continue;
        };
        return Err(UnetError::Data {
            path: dir.to_path_buf(),
            message: format!("case name {:?} {why}; give each case a distinct name without path separators", c.name),
        });
    }
    Ok(())
}

/// [`write_folder`]'s writing; every folder and file is pushed to `made` once this call
/// has made it (a failed write makes nothing: the writes are atomic).
fn write_folder_into(dir: &Path, cases: &[Case], made: &mut Vec<std::path::PathBuf>) -> Result<(), UnetError> {
    use calcmesh_io::nifti::{write_nifti, NiftiKind};
    std::fs::create_dir_all(dir).map_err(|e| calcmesh_io::IoError::os(dir, e))?;
    for sub in ["imagesTr", "labelsTr", "roisTr"] {
        let d = dir.join(sub);
        std::fs::create_dir(&d).map_err(|e| calcmesh_io::IoError::os(&d, e))?;
        made.push(d);
    }
    for c in cases {
        let image = dir.join("imagesTr").join(format!("{}_0000.nii.gz", c.name));
        write_nifti(&image, &c.image, NiftiKind::Image)?;
        made.push(image);
        let label = dir.join("labelsTr").join(format!("{}.nii.gz", c.name));
        write_nifti(&label, &c.label, NiftiKind::Label)?;
        made.push(label);
        let (lo, hi) = c.roi;
        let (mut min, mut max) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for corner in 0..8 {
            let v = [0, 1, 2].map(|a| if corner >> a & 1 == 0 { lo[a] } else { hi[a].max(lo[a] + 1) - 1 } as f64);
            let w = c.image.voxel_to_world(v);
            for a in 0..3 {
                min[a] = min[a].min(w[a] - 1e-4);
                max[a] = max[a].max(w[a] + 1e-4);
            }
        }
        let path = dir.join("roisTr").join(format!("{}.json", c.name));
        let text = serde_json::json!({ "min": min, "max": max }).to_string();
        calcmesh_io::atomic::write_atomic(&path, |w| w.write_all(text.as_bytes()))?;
        made.push(path);
    }
    Ok(())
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

/// Field of view of a [`randomised_params`] phantom, mm: it holds the heart mesh's box plus
/// [`HEART_MARGIN_MM`] and most of a crop's context at every spacing drawn, and keeps a
/// 0.4 mm phantom at 300³ voxels.
pub const RANDOMISED_FOV_MM: f64 = 120.0;

/// Margin (mm) around the heart mesh's box that a [`randomised_case`] keeps: the ROI's
/// margin plus the half-width of a 64³ crop at 1.25 mm, so that crops see tissue, not padding.
pub const CONTEXT_MARGIN_MM: f64 = HEART_MARGIN_MM + 40.0;

/// The `i`-th phantom of a domain-randomised training cohort starting at `seed` (issue 26):
/// presets cycled as in [`phantom_params`]; every other draw from a stream of its own:
///
/// | what | drawn |
/// |---|---|
/// | acquisition spacing | uniform 0.4–1.25 mm, isotropic, over [`RANDOMISED_FOV_MM`] |
/// | blur σ | 0.3–1.1 mm |
/// | noise σ | 5–60 HU |
/// | contrast: aortic blood | 200–650 HU |
/// | streaks, motion | probability ½, ⅓ |
/// | leaflets partly open | probability ¼, opening 0.2–0.8 |
/// | coronary stent | probability 0.3 |
///
/// HU scale and offset are drawn per crop ([`AugmentConfig::domain`]). The case is then
/// resampled to the model's spacing by [`randomised_case`], as inference resamples a scan.
pub fn randomised_params(seed: u64, i: usize) -> PhantomParams {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xd0_4a17_0005);
    rng.set_stream(i as u64);
    let spacing: f64 = rng.gen_range(0.4..=1.25);
    let size = (RANDOMISED_FOV_MM / spacing).round() as usize;
    PhantomParams {
        seed: seed + i as u64,
        preset: Preset::ALL[i % Preset::ALL.len()],
        size,
        spacing,
        blur_sigma: Some(rng.gen_range(0.3..1.1)),
        noise_sigma: Some(rng.gen_range(5.0..60.0)),
        blood_hu: Some(rng.gen_range(200.0..650.0)),
        streaks: rng.gen_bool(0.5),
        motion: rng.gen_bool(1.0 / 3.0),
        open_fraction: if rng.gen_bool(0.25) { rng.gen_range(0.2..0.8) } else { 0.0 },
        stent: rng.gen_bool(0.3),
        ..Default::default()
    }
}

/// The phantom of `params` as a case on the model's isotropic grid of `spacing` mm, over the
/// heart mesh's box plus [`CONTEXT_MARGIN_MM`] (within the image): the image by
/// [`crate::grid::to_spacing`], the label as that resampling of its indicator, ≥ ½.
pub fn randomised_case(i: usize, params: &PhantomParams, spacing: f64) -> Result<Case, UnetError> {
    let ph = calcmesh_phantom::generate(params)
        .map_err(|e| UnetError::Input(format!("phantom seed {}: {e}", params.seed)))?;
    let (lo, hi) = mesh_box(&ph.heart);
    let region = ph.image.index_box(lo, hi, CONTEXT_MARGIN_MM);
    let image = crate::grid::to_spacing(&ph.image, region, spacing, crate::augment::OUTSIDE_HU);
    let label = crate::grid::to_spacing(&ph.truth.map(|v| v as f32), region, spacing, 0.0).map(|v| u8::from(v >= 0.5));
    // the cohort index first, zero-padded: a saved folder sorts back into this order
    let name = format!("phantom-{i:05}-{}-{}-{:.2}mm", params.seed, params.preset, params.spacing);
    Case::new(name, image, label, Some((lo, hi, HEART_MARGIN_MM))).map_err(UnetError::Input)
}

/// Cases `0..n` of [`randomised_params`] at the model's `spacing`, generated in parallel.
pub fn randomised_cases(seed: u64, n: usize, spacing: f64) -> Result<Vec<Case>, UnetError> {
    use rayon::prelude::*;
    (0..n).into_par_iter().map(|i| randomised_case(i, &randomised_params(seed, i), spacing)).collect()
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
            let name = format!("phantom-{i:05}-{}-{}", params.seed, params.preset);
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
    fn randomised_params_are_deterministic_in_range_and_varied() {
        let all: Vec<PhantomParams> = (0..60).map(|i| randomised_params(7, i)).collect();
        assert_eq!(all, (0..60).map(|i| randomised_params(7, i)).collect::<Vec<_>>());
        for (i, p) in all.iter().enumerate() {
            p.validate().unwrap();
            assert_eq!(p.seed, 7 + i as u64);
            assert!((0.4..=1.25).contains(&p.spacing), "{}", p.spacing);
            let fov = p.size as f64 * p.spacing;
            assert!((fov - RANDOMISED_FOV_MM).abs() <= p.spacing, "{fov} mm");
            assert!((200.0..650.0).contains(&p.blood_hu.unwrap()));
        }
        let count = |f: &dyn Fn(&PhantomParams) -> bool| all.iter().filter(|p| f(p)).count();
        for (what, n) in [
            ("stents", count(&|p| p.stent)),
            ("streaks", count(&|p| p.streaks)),
            ("motion", count(&|p| p.motion)),
            ("open", count(&|p| p.open_fraction > 0.0)),
            ("fine", count(&|p| p.spacing < 0.7)),
            ("coarse", count(&|p| p.spacing > 1.0)),
        ] {
            assert!((5..=55).contains(&n), "{what}: {n} of 60");
        }
    }

    #[test]
    fn a_randomised_case_lies_on_the_model_grid_with_its_calcium() {
        let p = PhantomParams { size: 96, spacing: 0.8, ..randomised_params(11, 3) };
        let c = randomised_case(3, &p, 1.25).unwrap();
        assert_eq!(c.image.spacing(), [1.25; 3]);
        let truth = calcmesh_phantom::generate(&p).unwrap().truth;
        let mm3 = |n: usize, s: f64| n as f64 * s.powi(3);
        let (v_src, v_new) = (mm3(truth.data.iter().filter(|&&v| v != 0).count(), 0.8), mm3(c.foreground.len(), 1.25));
        assert!(v_src > 20.0, "the severe phantom has calcium: {v_src} mm³");
        assert!((v_new / v_src - 1.0).abs() < 0.35, "{v_src:.1} mm³ became {v_new:.1} mm³");
    }

    #[test]
    fn a_written_folder_reads_back_as_the_same_cases_and_is_never_written_over() {
        let p = PhantomParams { size: 72, spacing: 1.0, ..randomised_params(5, 3) };
        let case = randomised_case(3, &p, 1.25).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("data");
        write_folder(&out, std::slice::from_ref(&case)).unwrap();
        let back = load_folder(&out).unwrap();
        assert_eq!(back.len(), 1);
        let b = &back[0];
        assert_eq!((&b.name, b.roi, &b.foreground), (&case.name, case.roi, &case.foreground));
        assert_eq!(b.image.data, case.image.data);
        assert_eq!(b.label.data, case.label.data);
        let e = write_folder(&out, std::slice::from_ref(&case)).unwrap_err().to_string();
        assert!(e.contains("not empty") && e.contains("data"), "{e}");
    }

    #[test]
    fn a_folder_that_fails_half_written_is_removed_again() {
        let p = PhantomParams { size: 72, spacing: 1.0, ..randomised_params(5, 3) };
        let good = randomised_case(3, &p, 1.25).unwrap();
        // a label NIfTI-1 cannot hold (a side over 32767 voxels): the second case's label
        // write fails after its image was written
        let label = Volume::filled([40_000, 1, 1], Affine::scaling([1.0; 3]), 0u8);
        let bad = Case { name: "bad".into(), label, ..good.clone() };
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("data");
        let e = write_folder(&out, &[good.clone(), bad.clone()]).unwrap_err().to_string();
        assert!(e.contains("32767"), "{e}");
        assert!(!out.exists(), "the folder this call made is gone");
        // into a folder that was there and empty: it stays, empty
        std::fs::create_dir(&out).unwrap();
        assert!(write_folder(&out, &[good.clone(), bad]).is_err());
        assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "nothing written is left");
        // names that would write outside the folder or over another case: refused, nothing written
        let keep = dir.path().join("keep_0000.nii.gz");
        std::fs::write(&keep, b"a user's file").unwrap();
        for names in [vec!["../keep"], vec!["/tmp/x"], vec![""], vec!["a", "a"]] {
            let cases: Vec<Case> = names.iter().map(|n| Case { name: n.to_string(), ..good.clone() }).collect();
            let e = write_folder(&out, &cases).unwrap_err().to_string();
            assert!(e.contains("case name"), "{names:?}: {e}");
            assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "{names:?}");
        }
        assert_eq!(std::fs::read(&keep).unwrap(), b"a user's file");
        assert!(write_folder(Path::new(""), &[good]).unwrap_err().to_string().contains("empty folder name"));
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
