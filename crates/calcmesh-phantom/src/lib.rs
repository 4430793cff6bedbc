//! Synthetic aortic-root phantoms: the calcmesh demo case, test data and training data.
//!
//! [`generate`] draws, from a seed, a parametric aortic root (annulus, three sinuses of
//! Valsalva, sinotubular junction, ascending aorta) with three leaflets and an optional
//! LV myocardium ring, meshes it with hexahedra like a template-based heart mesh
//! (element sets `AORTA`, `LEAFLET1..3`, `LV`; leaflets share a strip of faces with the
//! wall, so the union's boundary is one closed 2-manifold), places calcification nodules
//! where calcific aortic stenosis puts them, and synthesises a cardiac CTA in HU with
//! partial volume, blur, blooming and noise, plus the ground truth on the image grid, on
//! the 3× grid of the paper's post-processing, and as a closed surface.
//!
//! Same [`PhantomParams`] → identical output, whatever the thread count. The anatomy
//! depends only on the seed (and `open_fraction`), not on the preset, so the presets of one
//! seed are the same heart with more or less calcium.
//!
//! ```
//! use calcmesh_phantom::{generate_model, PhantomParams, Preset};
//! let params = PhantomParams { seed: 7, preset: Preset::Mild, size: 64, spacing: 2.5, ..Default::default() };
//! let model = generate_model(&params).unwrap();
//! model.heart.validate().unwrap();
//! assert!(model.heart.element_set("LEAFLET2").is_some());
//! assert!(model.info.nodules.iter().all(|n| n.stats.touches_wall || !n.stats.touches_leaflets.is_empty()));
//! ```
//!
//! Module map: [`shape`] (the parametric root), [`heart`] (the hex mesh), [`nodules`]
//! (calcification), [`raster`] (fine labels and truth), [`march`] (truth surface),
//! [`cta`] (the image), [`preview`] (PNG pictures), [`defects`] (real-world mesh defects
//! written into the heart on request).

pub mod cta;
pub mod defects;
pub mod heart;
pub mod march;
pub mod nodules;
pub mod preview;
pub mod raster;
pub mod shape;

use calcmesh_mesh::{quality, Affine, TriSurface, Volume, VolumeMesh};
use cta::{Anatomy, Densities, Imaging};
use defects::{DefectRecord, HeartDefect};
use heart::{build_heart, HeartError, MeshResolution};
use nodules::{Nodule, PresetRule, Site};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use raster::{label, FineRoi, NoduleStats};
use serde::{Deserialize, Serialize};
use shape::{Frame, RootShape};
use std::path::{Path, PathBuf};

/// How much calcification.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// No calcification: an empty target (for false-positive counts).
    None,
    /// 1–3 small nodules, 0.5–3.5 mm.
    Mild,
    /// 3–6 nodules, 1.5–6 mm.
    Moderate,
    /// 6–12 nodules, 3–8 mm, many bridging leaflet and wall.
    Severe,
    /// 4–7 nodules, 2–6.5 mm, at every kind of site: the demo case.
    #[default]
    Default,
}

impl Preset {
    /// Every preset.
    pub const ALL: [Preset; 5] = [Preset::None, Preset::Mild, Preset::Moderate, Preset::Severe, Preset::Default];

    /// The lowercase name used on the command line and in `phantom.json`.
    pub fn name(self) -> &'static str {
        match self {
            Preset::None => "none",
            Preset::Mild => "mild",
            Preset::Moderate => "moderate",
            Preset::Severe => "severe",
            Preset::Default => "default",
        }
    }

    // site weights: base, attachment, belly, coaptation, commissure, annular, wall plaque
    fn rule(self) -> PresetRule {
        match self {
            Preset::None => PresetRule { count: (0, 0), size: (1.0, 1.0), weights: [1.0; 7] },
            Preset::Mild => {
                PresetRule { count: (1, 3), size: (0.5, 3.5), weights: [3.0, 2.0, 2.0, 1.0, 1.0, 1.5, 0.5] }
            }
            Preset::Moderate => {
                PresetRule { count: (3, 6), size: (1.5, 6.0), weights: [3.0, 2.5, 2.0, 1.5, 1.0, 1.5, 0.7] }
            }
            Preset::Severe => {
                PresetRule { count: (6, 12), size: (3.0, 8.0), weights: [3.0, 3.5, 2.0, 2.0, 1.5, 1.5, 1.0] }
            }
            Preset::Default => {
                PresetRule { count: (4, 7), size: (2.5, 7.0), weights: [2.0, 2.0, 1.5, 1.5, 1.0, 1.0, 0.7] }
            }
        }
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Preset {
    type Err = PhantomError;
    fn from_str(s: &str) -> Result<Preset, PhantomError> {
        Preset::ALL.iter().copied().find(|p| p.name().eq_ignore_ascii_case(s)).ok_or_else(|| {
            PhantomError::InvalidParams {
                field: "preset",
                message: format!("unknown preset {s:?}; use one of none, mild, moderate, severe, default"),
            }
        })
    }
}

/// Everything that defines a phantom. `serde` with defaults, so a config file may give
/// only the fields it changes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhantomParams {
    /// Seed of every random draw; same seed and parameters, identical phantom.
    pub seed: u64,
    /// Amount of calcification.
    pub preset: Preset,
    /// Image voxels along each axis (cube). Default 128 (the paper's preprocessing).
    pub size: usize,
    /// Isotropic voxel spacing, mm. Default 1.25.
    pub spacing: f64,
    /// Voxels per axis of an anisotropic grid (e.g. a clinical CTA's 512 × 512 × 400);
    /// overrides `size`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dims: Option<[usize; 3]>,
    /// Voxel spacing per axis, mm (e.g. 0.4 × 0.4 × 0.5); overrides `spacing`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub spacings: Option<[f64; 3]>,
    /// Leaflet opening: 0 closed (diastole, coapting with a small gap) … 1 partly open
    /// (free edge half-way to the sinus wall, see [`heart::OPEN_REACH`]).
    pub open_fraction: f64,
    /// Mesh the LV myocardium ring below the LVOT (set `LV`). The image has the LV anyway.
    pub with_lv: bool,
    /// Streak artefacts from dense calcium.
    pub streaks: bool,
    /// Motion blur of the heart.
    pub motion: bool,
    /// Gaussian blur σ in mm; drawn in 0.5–0.8 when absent.
    pub blur_sigma: Option<f64>,
    /// Noise σ in HU; drawn in 10–40 when absent.
    pub noise_sigma: Option<f64>,
    /// Contrast: the aortic blood's density at the annulus, HU; drawn in 300–500 when absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blood_hu: Option<f64>,
    /// A coronary stent (metal struts, not calcium) in the proximal segment of one coronary
    /// artery, starting 10–24 mm along it ([`cta::Stent`]).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub stent: bool,
    /// Element counts of the heart mesh.
    pub mesh: MeshResolution,
    /// Approximate element count of the heart mesh: when set, every count of `mesh` is
    /// scaled by one factor to come closest ([`MeshResolution::scaled_to`]), within
    /// [`MeshResolution::target_range`] (260 to 365 824 by default). Absent: `mesh` as
    /// given (8016 elements by default).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heart_elements: Option<usize>,
    /// Defects of real-world meshes written into the heart ([`defects`]); empty: a clean
    /// heart. The image and truth are those of the clean heart either way.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub heart_defects: Vec<HeartDefect>,
}

impl Default for PhantomParams {
    fn default() -> Self {
        PhantomParams {
            seed: 0,
            preset: Preset::Default,
            size: 128,
            spacing: 1.25,
            dims: None,
            spacings: None,
            open_fraction: 0.0,
            with_lv: true,
            streaks: false,
            motion: false,
            blur_sigma: None,
            noise_sigma: None,
            blood_hu: None,
            stent: false,
            mesh: MeshResolution::default(),
            heart_elements: None,
            heart_defects: Vec::new(),
        }
    }
}

/// Largest image accepted, voxels (1024 × 1024 × 512).
pub const MAX_IMAGE_VOXELS: usize = 1 << 29;

/// Largest 3× grid whose truth is written whole (a 256³ image's); above it the fine truth
/// is the crop of the 3× grid around the valve (its affine says where).
pub const MAX_FULL_FINE_VOXELS: usize = 768 * 768 * 768;

impl PhantomParams {
    /// Voxels per axis: `dims`, else `size` on every axis.
    pub fn grid_dims(&self) -> [usize; 3] {
        self.dims.unwrap_or([self.size; 3])
    }

    /// Spacing per axis, mm: `spacings`, else `spacing` on every axis.
    pub fn grid_spacing(&self) -> [f64; 3] {
        self.spacings.unwrap_or([self.spacing; 3])
    }

    /// Checks ranges; the error names the field and what to use instead.
    pub fn validate(&self) -> Result<(), PhantomError> {
        let bad = |field: &'static str, message: String| Err(PhantomError::InvalidParams { field, message });
        let (dims, spacing) = (self.grid_dims(), self.grid_spacing());
        if let Some(d) = dims.iter().find(|d| !(16..=1024).contains(*d)) {
            return bad("size", format!("{d} voxels; use 16..=1024"));
        }
        if let Some(s) = spacing.iter().find(|s| !(s.is_finite() && (0.1..=5.0).contains(*s))) {
            return bad("spacing", format!("{s} mm; use 0.1..=5"));
        }
        let fov = (0..3).map(|a| dims[a] as f64 * spacing[a]).fold(f64::INFINITY, f64::min);
        if fov < 40.0 {
            return bad(
                "size",
                format!("field of view {fov:.1} mm (size × spacing) cannot hold the valve; use at least 40 mm"),
            );
        }
        let image_voxels: usize = dims.iter().product();
        if image_voxels > MAX_IMAGE_VOXELS {
            return bad(
                "size",
                format!(
                    "a {}×{}×{} image has {image_voxels} voxels; use at most {MAX_IMAGE_VOXELS} (1024 × 1024 × 512)",
                    dims[0], dims[1], dims[2]
                ),
            );
        }
        if !(self.open_fraction.is_finite() && (0.0..=1.0).contains(&self.open_fraction)) {
            return bad("open_fraction", format!("{}; use 0..=1", self.open_fraction));
        }
        if let Some(b) = self.blur_sigma {
            if !(b.is_finite() && (0.0..=5.0).contains(&b)) {
                return bad("blur_sigma", format!("{b} mm; use 0..=5"));
            }
        }
        if let Some(b) = self.blood_hu {
            if !(b.is_finite() && (100.0..=1000.0).contains(&b)) {
                return bad("blood_hu", format!("{b} HU; use 100..=1000"));
            }
        }
        if let Some(n) = self.noise_sigma {
            if !(n.is_finite() && (0.0..=500.0).contains(&n)) {
                return bad("noise_sigma", format!("{n} HU; use 0..=500"));
            }
        }
        if let Some(n) = self.heart_elements {
            let (lo, hi) = self.mesh.target_range(self.with_lv);
            if !(lo..=hi).contains(&n) {
                return bad("heart_elements", format!("{n}; use {lo}..={hi}"));
            }
        }
        for (k, d) in self.heart_defects.iter().enumerate() {
            d.check().or_else(|m| bad("heart_defects", m))?;
            if self.heart_defects[..k].iter().any(|e| e.name() == d.name()) {
                return bad("heart_defects", format!("{} given twice", d.name()));
            }
        }
        Ok(())
    }
}

/// Errors of the phantom generator.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PhantomError {
    /// A parameter is out of range.
    #[error("phantom parameter {field}: {message}")]
    InvalidParams {
        /// The field.
        field: &'static str,
        /// What is wrong and what to use.
        message: String,
    },
    /// The mesh resolution cannot give a valid mesh.
    #[error(transparent)]
    Mesh(#[from] HeartError),
    /// Writing an output failed.
    #[error(transparent)]
    Io(#[from] calcmesh_io::IoError),
    /// Rendering or writing a preview picture failed.
    #[error(transparent)]
    Preview(#[from] calcmesh_viz::VizError),
    /// `phantom.json` could not be serialised.
    #[error("phantom.json: {0}")]
    Json(String),
}

/// The image grid.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageInfo {
    /// Voxels per axis.
    pub dims: [usize; 3],
    /// Spacing, mm.
    pub spacing: [f64; 3],
    /// Voxel → world (RAS+, mm), row-major 4×4.
    pub affine: [[f64; 4]; 4],
    /// Dims of the 3× truth grid.
    pub fine_dims: [usize; 3],
    /// Its affine.
    pub fine_affine: [[f64; 4]; 4],
    /// Whether every heart-mesh node lies inside the image.
    pub mesh_inside_image: bool,
}

/// Derived sizes of the root, mm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Derived {
    /// Annulus diameter (mean).
    pub annulus_diameter: f64,
    /// Largest sinus diameter (sinus-to-opposite-commissure × 2 would be the imaging
    /// "cusp-commissure" measure; this is twice the largest sinus radius).
    pub sinus_diameter: f64,
    /// STJ diameter.
    pub stj_diameter: f64,
    /// Ascending aorta diameter.
    pub ascending_diameter: f64,
    /// Commissure heights above the annulus.
    pub commissure_heights: [f64; 3],
    /// Leaflet names by coronary sinus (`left`, `right`, `non`), per leaflet.
    pub leaflet_names: [String; 3],
}

/// Counts and quality of the heart mesh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeshInfo {
    /// Nodes.
    pub nodes: usize,
    /// Elements.
    pub elements: usize,
    /// `(set, elements)`.
    pub sets: Vec<(String, usize)>,
    /// Smallest scaled Jacobian of any element.
    pub min_scaled_jacobian: f64,
    /// Mean scaled Jacobian.
    pub mean_scaled_jacobian: f64,
    /// The element counts used, when [`PhantomParams::heart_elements`] chose them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resolution: Option<MeshResolution>,
}

/// One nodule as placed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoduleInfo {
    /// Index (its fine label is `16 + index`).
    pub index: usize,
    /// Site.
    pub site: Site,
    /// Leaflet it was placed on (1-based), if any.
    pub leaflet: Option<usize>,
    /// Largest diameter drawn, mm.
    pub size: f64,
    /// Depth pressed into the tissue, mm.
    pub penetration: f64,
    /// Density, HU.
    pub hu: f64,
    /// Centre of the main lobe, world, mm.
    pub centre: [f64; 3],
    /// What it became on the fine grid.
    pub stats: NoduleStats,
}

/// Size of the ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TruthInfo {
    /// Calcification voxels on the fine grid.
    pub fine_voxels: usize,
    /// Their volume, mm³.
    pub volume_mm3: f64,
    /// Calcification voxels on the image grid (≥ 50 % of a voxel).
    pub voxels: usize,
    /// Triangles of the truth surface.
    pub surface_triangles: usize,
    /// Vertices of the truth surface.
    pub surface_vertices: usize,
}

/// Every parameter and derived quantity of a phantom (`phantom.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PhantomInfo {
    /// `calcmesh-phantom <version>`.
    pub generator: String,
    /// The parameters.
    pub params: PhantomParams,
    /// The image grid.
    pub image: ImageInfo,
    /// Local frame of the root in the world.
    pub root_frame: Frame,
    /// The drawn root.
    pub root: RootShape,
    /// Derived sizes.
    pub derived: Derived,
    /// Densities.
    pub densities: Densities,
    /// Image formation.
    pub imaging: Imaging,
    /// Mesh counts and quality.
    pub mesh: MeshInfo,
    /// Nodules.
    pub nodules: Vec<NoduleInfo>,
    /// Nodules given up after [`raster::MAX_REDRAWS`] draws.
    pub nodules_dropped: usize,
    /// Truth size.
    pub truth: TruthInfo,
    /// The defects written into the heart and the elements each changed (absent for a
    /// clean heart).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub heart_defects: Vec<DefectRecord>,
}

/// A phantom without its CTA (see [`generate_model`]).
#[derive(Clone, Debug)]
pub struct PhantomModel {
    /// The volumetric heart mesh, world frame.
    pub heart: VolumeMesh,
    /// Binary calcification truth on the image grid.
    pub truth: Volume<u8>,
    /// Binary calcification truth on the 3× grid (`Volume::refined_grid(3)` of the image);
    /// above [`MAX_FULL_FINE_VOXELS`] only the grid's box around the valve, whose affine
    /// is the 3× grid's shifted to it.
    pub truth_fine: Volume<u8>,
    /// Closed surface of the fine truth (marching tetrahedra), world frame.
    pub truth_surface: TriSurface,
    /// The nodules (local frame of the root).
    pub nodules: Vec<Nodule>,
    /// Fine labels around the valve (tissue parts and nodules, see [`raster::label`]).
    pub labels_fine: FineRoi,
    /// Everything drawn and derived.
    pub info: PhantomInfo,
    anatomy: Anatomy,
    frame: Frame,
    dims: [usize; 3],
    affine: Affine,
    noise_seed: u64,
}

/// A complete phantom.
#[derive(Clone, Debug)]
pub struct Phantom {
    /// The CTA, HU (integer values).
    pub image: Volume<f32>,
    /// The volumetric heart mesh, world frame.
    pub heart: VolumeMesh,
    /// Binary calcification truth on the image grid.
    pub truth: Volume<u8>,
    /// Binary calcification truth on the 3× grid (its valve box for large images, see
    /// [`PhantomModel::truth_fine`]).
    pub truth_fine: Volume<u8>,
    /// Closed surface of the fine truth, world frame.
    pub truth_surface: TriSurface,
    /// The nodules (local frame of the root; [`PhantomInfo::root_frame`] places them).
    pub nodules: Vec<Nodule>,
    /// Fine labels around the valve.
    pub labels_fine: FineRoi,
    /// Everything drawn and derived.
    pub info: PhantomInfo,
}

fn draw_frame(rng: &mut impl Rng) -> Frame {
    let ez = {
        let d: [f64; 3] =
            [0.3 + rng.gen_range(-0.2..0.2), 0.25 + rng.gen_range(-0.2..0.2), 0.92 + rng.gen_range(-0.1..0.1)];
        let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        d.map(|x| x / l)
    };
    let spin: f64 = rng.gen_range(0.0..2.0 * std::f64::consts::PI);
    let r: [f64; 3] = [1.0, 0.0, 0.0];
    let ex0 = {
        let d = ez[0] * r[0] + ez[1] * r[1] + ez[2] * r[2];
        let v: [f64; 3] = [r[0] - d * ez[0], r[1] - d * ez[1], r[2] - d * ez[2]];
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        v.map(|x| x / l)
    };
    let ey0 = [ez[1] * ex0[2] - ez[2] * ex0[1], ez[2] * ex0[0] - ez[0] * ex0[2], ez[0] * ex0[1] - ez[1] * ex0[0]];
    let (c, s) = (spin.cos(), spin.sin());
    let ex = [0, 1, 2].map(|a| c * ex0[a] + s * ey0[a]);
    let ey = [0, 1, 2].map(|a| -s * ex0[a] + c * ey0[a]);
    let origin = [rng.gen_range(-6.0..6.0), rng.gen_range(-6.0..6.0), rng.gen_range(-6.0..6.0)];
    Frame { origin, axes: [ex, ey, ez] }
}

fn image_grid(params: &PhantomParams, frame: &Frame, shape: &RootShape) -> ([usize; 3], Affine) {
    let (n, s) = (params.grid_dims(), params.grid_spacing());
    let valve = frame.to_world([0.0, 0.0, 0.4 * shape.z_stj]);
    // a wide field of view is centred off the valve, as a cardiac scan is
    let shift = [-14.0, 14.0, -14.0];
    let origin = [0, 1, 2].map(|a| {
        let w = ((n[a] as f64 * s[a] - 70.0) / 70.0).clamp(0.0, 1.0);
        let half = s[a] * (n[a] as f64 - 1.0) / 2.0;
        valve[a] + shift[a] * w - half
    });
    let affine = Affine::from_parts([[s[0], 0.0, 0.0], [0.0, s[1], 0.0], [0.0, 0.0, s[2]]], origin);
    (n, affine)
}

/// The field whose zero level is the truth surface, on a box of fine samples
/// (positive in calcification, negative elsewhere), and the box's affine.
fn truth_field(roi: &FineRoi, nodules: &[Nodule], frame: &Frame) -> Option<(Vec<f32>, [usize; 3], Affine)> {
    let [nx, ny, _] = roi.dims;
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    for (n, &l) in roi.labels.iter().enumerate() {
        if l >= label::NODULE {
            let ijk = [n % nx, (n / nx) % ny, n / (nx * ny)];
            for a in 0..3 {
                lo[a] = lo[a].min(ijk[a]);
                hi[a] = hi[a].max(ijk[a]);
            }
        }
    }
    if lo[0] == usize::MAX {
        return None;
    }
    let pad = 2i64;
    let start = [0, 1, 2].map(|a| lo[a] as i64 - pad);
    let dims = [0, 1, 2].map(|a| (hi[a] - lo[a]) + 1 + 2 * pad as usize);
    let h = roi.affine.spacing()[0];
    let boxes: Vec<([f64; 3], [f64; 3])> = nodules
        .iter()
        .map(|nod| {
            let (a, b) = nod.bbox();
            let (mut l, mut u) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for c in 0..8 {
                let q = [
                    if c & 1 == 0 { a[0] } else { b[0] },
                    if c & 2 == 0 { a[1] } else { b[1] },
                    if c & 4 == 0 { a[2] } else { b[2] },
                ];
                let w = frame.to_world(q);
                for k in 0..3 {
                    l[k] = l[k].min(w[k] - h);
                    u[k] = u[k].max(w[k] + h);
                }
            }
            (l, u)
        })
        .collect();
    let plane = dims[0] * dims[1];
    let mut field = vec![0f32; plane * dims[2]];
    use rayon::prelude::*;
    field.par_chunks_mut(plane).enumerate().for_each(|(k, out)| {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let g = [start[0] + i as i64, start[1] + j as i64, start[2] + k as i64];
                let inside_roi = (0..3).all(|a| g[a] >= 0 && (g[a] as usize) < roi.dims[a]);
                let v = if !inside_roi {
                    -h
                } else {
                    let (a, b, c) = (g[0] as usize, g[1] as usize, g[2] as usize);
                    let l = roi.labels[roi.index(a, b, c)];
                    let p = roi.world(a, b, c);
                    if l >= label::NODULE {
                        let q = frame.to_local(p);
                        nodules[(l - label::NODULE) as usize].sdf(q).clamp(1e-3 * h, h)
                    } else if l != label::NONE {
                        -0.5 * h
                    } else {
                        let q = frame.to_local(p);
                        let mut best = -h;
                        for (nod, (bl, bu)) in nodules.iter().zip(&boxes) {
                            if (0..3).all(|a| p[a] >= bl[a] && p[a] <= bu[a]) {
                                best = best.max(nod.sdf(q));
                            }
                        }
                        best.clamp(-h, -1e-3 * h)
                    }
                };
                out[i + dims[0] * j] = v as f32;
            }
        }
    });
    let affine =
        roi.affine.shifted([roi.lo[0] as i64 + start[0], roi.lo[1] as i64 + start[1], roi.lo[2] as i64 + start[2]]);
    Some((field, dims, affine))
}

/// Generates the heart mesh, nodules and truth, without the CTA (fast: for tests and
/// for sweeps over many seeds).
pub fn generate_model(params: &PhantomParams) -> Result<PhantomModel, PhantomError> {
    params.validate()?;
    let _span = tracing::info_span!("phantom", seed = params.seed, preset = params.preset.name()).entered();
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    rng.set_stream(0);
    let shape = RootShape::draw(&mut rng, params.open_fraction);
    let frame = draw_frame(&mut rng);
    let mut anatomy = Anatomy::draw(&mut rng, &shape, &frame);
    if let Some(b) = params.blood_hu {
        anatomy.hu.blood = b;
    }
    let mut imaging = draw_imaging(&mut rng, params);
    let noise_seed = rng.gen::<u64>();
    if params.stent {
        // its own stream, so that a stent leaves every other draw as it was
        let mut srng = ChaCha8Rng::seed_from_u64(params.seed);
        srng.set_stream(97);
        imaging.stent = Some(cta::Stent::draw(&mut srng));
    }

    let resolution = match params.heart_elements {
        Some(n) => Some(params.mesh.scaled_to(n, params.with_lv)?),
        None => None,
    };
    let (mut heart, layout) = build_heart(&shape, resolution.as_ref().unwrap_or(&params.mesh), params.with_lv, &frame)?;
    let (dims, affine) = image_grid(params, &frame, &shape);
    let (fine_dims, fine_affine) = (dims.map(|d| 3 * d), affine.refined(3));

    let mut roi = raster::valve_roi(dims, &affine, &heart, &layout, &shape, 10.0);
    raster::rasterize_mesh(&mut roi, &heart);
    let mut nrng = ChaCha8Rng::seed_from_u64(params.seed);
    nrng.set_stream(1 + params.preset as u64);
    let (nodules, stats, dropped) =
        raster::place_nodules(&mut nrng, &params.preset.rule(), &shape, &layout, &frame, &mut roi, (600.0, 1600.0));
    let truth_fine = if fine_dims.iter().product::<usize>() <= MAX_FULL_FINE_VOXELS {
        raster::truth_fine(&roi, fine_dims)
    } else {
        raster::truth_fine_roi(&roi)
    };
    let frac = raster::coarse_fraction(&roi, dims, affine);
    let truth = frac.map(|f| u8::from(f >= 0.5));
    let truth_surface = match truth_field(&roi, &nodules, &frame) {
        Some((field, fdims, faff)) => march::march(&field, fdims, &faff),
        None => TriSurface::default(),
    };
    // after the image's labels and the truth, so that those stay the clean heart's
    let heart_defects = defects::apply_defects(&mut heart, &layout, &params.heart_defects)?;

    let derived = derived_dimensions(&shape, &anatomy);
    let info = PhantomInfo {
        generator: format!("calcmesh-phantom {}", env!("CARGO_PKG_VERSION")),
        params: params.clone(),
        image: ImageInfo {
            dims,
            spacing: affine.spacing(),
            affine: affine.0,
            fine_dims,
            fine_affine: fine_affine.0,
            mesh_inside_image: mesh_inside_image(&heart, &affine, dims),
        },
        root_frame: frame,
        root: shape,
        derived,
        densities: anatomy.hu.clone(),
        imaging,
        mesh: MeshInfo { resolution, ..mesh_info(&heart) },
        nodules: nodule_info(&nodules, stats, &frame),
        nodules_dropped: dropped,
        truth: truth_info(&truth, &truth_fine, &fine_affine, &truth_surface),
        heart_defects,
    };
    Ok(PhantomModel {
        heart,
        truth,
        truth_fine,
        truth_surface,
        nodules,
        labels_fine: roi,
        info,
        anatomy,
        frame,
        dims,
        affine,
        noise_seed,
    })
}

/// Draws the image formation settings; `params` may fix the blur and the noise.
fn draw_imaging(rng: &mut impl Rng, params: &PhantomParams) -> Imaging {
    let mut imaging = Imaging {
        blur_sigma: rng.gen_range(0.5..0.8),
        bloom_sigma: rng.gen_range(0.3..0.7),
        noise_sigma: rng.gen_range(10.0..40.0),
        noise_correlation: rng.gen_range(0.5..0.9),
        streaks: params.streaks,
        motion: params.motion,
        motion_vector: {
            let l = rng.gen_range(1.5..3.0);
            let d: [f64; 3] = [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-0.3..0.3)];
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-6);
            d.map(|x: f64| l * x / n)
        },
        stent: None,
    };
    if let Some(b) = params.blur_sigma {
        imaging.blur_sigma = b;
    }
    if let Some(n) = params.noise_sigma {
        imaging.noise_sigma = n;
    }
    imaging
}

/// Every node of `heart` lies in the image (voxel centres ± ½ voxel).
fn mesh_inside_image(heart: &VolumeMesh, affine: &Affine, dims: [usize; 3]) -> bool {
    let inv = affine.inverse().expect("image affine is invertible");
    heart.nodes.iter().all(|p| {
        let v = inv.apply(*p);
        (0..3).all(|a| v[a] >= -0.5 && v[a] <= dims[a] as f64 - 0.5)
    })
}

/// Counts and element quality of the heart mesh.
fn mesh_info(heart: &VolumeMesh) -> MeshInfo {
    let sj: Vec<f64> = (0..heart.num_cells()).map(|c| quality::cell_min_scaled_jacobian(heart, c)).collect();
    MeshInfo {
        nodes: heart.num_nodes(),
        elements: heart.num_cells(),
        sets: heart.element_sets.iter().map(|s| (s.name.clone(), s.members.len())).collect(),
        min_scaled_jacobian: sj.iter().cloned().fold(f64::INFINITY, f64::min),
        mean_scaled_jacobian: sj.iter().sum::<f64>() / sj.len().max(1) as f64,
        resolution: None,
    }
}

/// The root's clinical diameters and the leaflets' names after the coronary sinuses.
fn derived_dimensions(shape: &RootShape, anatomy: &Anatomy) -> Derived {
    let mut names = [String::from("non"), String::from("non"), String::from("non")];
    names[anatomy.coronary_sinus[0]] = "left".into();
    names[anatomy.coronary_sinus[1]] = "right".into();
    let sinus_max = (0..3)
        .map(|k| {
            let t = shape.commissure(k) + 0.5 * shape.span(k);
            (0..=40).map(|i| shape.r_inner(t, shape.z_stj * i as f64 / 40.0)).fold(0.0, f64::max)
        })
        .fold(0.0, f64::max);
    Derived {
        annulus_diameter: 2.0 * shape.r_ann,
        sinus_diameter: 2.0 * sinus_max,
        stj_diameter: 2.0 * shape.r_stj,
        ascending_diameter: 2.0 * shape.r_asc,
        commissure_heights: shape.commissure_z,
        leaflet_names: names,
    }
}

/// Voxel counts, volume and surface size of the ground truth.
fn truth_info(truth: &Volume<u8>, truth_fine: &Volume<u8>, fine_affine: &Affine, surface: &TriSurface) -> TruthInfo {
    let fine_voxel = fine_affine.determinant().abs();
    let fine_count = truth_fine.data.iter().filter(|&&v| v != 0).count();
    TruthInfo {
        fine_voxels: fine_count,
        volume_mm3: fine_count as f64 * fine_voxel,
        voxels: truth.data.iter().filter(|&&v| v != 0).count(),
        surface_triangles: surface.num_triangles(),
        surface_vertices: surface.num_vertices(),
    }
}

/// What `phantom.json` says of each nodule (leaflets 1-based, centre in world mm).
fn nodule_info(nodules: &[Nodule], stats: Vec<NoduleStats>, frame: &Frame) -> Vec<NoduleInfo> {
    nodules
        .iter()
        .zip(stats)
        .enumerate()
        .map(|(i, (n, s))| NoduleInfo {
            index: i,
            site: n.site,
            leaflet: n.leaflet.map(|k| k + 1),
            size: n.size,
            penetration: n.penetration,
            hu: n.hu,
            centre: frame.to_world(n.lobes[0].centre),
            stats: s,
        })
        .collect()
}

impl PhantomModel {
    /// Synthesises the CTA of this model.
    pub fn synthesize_image(&self) -> Volume<f32> {
        let _span = tracing::info_span!("phantom_cta").entered();
        cta::synthesize(&cta::CtaInput {
            anatomy: &self.anatomy,
            imaging: &self.info.imaging,
            roi: &self.labels_fine,
            nodules: &self.nodules,
            frame: &self.frame,
            dims: self.dims,
            affine: self.affine,
            noise_seed: self.noise_seed,
            shortcuts: true,
        })
    }
}

/// Generates a complete phantom: heart mesh, nodules, truth and CTA.
pub fn generate(params: &PhantomParams) -> Result<Phantom, PhantomError> {
    let t0 = std::time::Instant::now();
    let model = generate_model(params)?;
    tracing::debug!(seconds = t0.elapsed().as_secs_f64(), "phantom model");
    let image = model.synthesize_image();
    Ok(Phantom {
        image,
        heart: model.heart,
        truth: model.truth,
        truth_fine: model.truth_fine,
        truth_surface: model.truth_surface,
        nodules: model.nodules,
        labels_fine: model.labels_fine,
        info: model.info,
    })
}

/// File names written by [`Phantom::write`].
pub mod files {
    /// The CTA (int16 HU).
    pub const IMAGE: &str = "image.nii.gz";
    /// The heart mesh, Abaqus.
    pub const HEART_INP: &str = "heart.inp";
    /// The heart mesh, VTK XML.
    pub const HEART_VTU: &str = "heart.vtu";
    /// Truth on the image grid (uint8 label).
    pub const TRUTH: &str = "calcification_truth.nii.gz";
    /// Truth on the 3× grid.
    pub const TRUTH_FINE: &str = "calcification_truth_fine.nii.gz";
    /// Truth surface.
    pub const TRUTH_SURFACE: &str = "truth_surface.stl";
    /// Every parameter and derived quantity.
    pub const INFO: &str = "phantom.json";
}

impl Phantom {
    /// Writes the phantom's files into `dir` (created if missing) and, with `preview`,
    /// the PNG pictures; returns the paths written, in order. Every file is written
    /// atomically.
    pub fn write(&self, dir: &Path, preview: bool) -> Result<Vec<PathBuf>, PhantomError> {
        use calcmesh_io::nifti::{write_nifti, NiftiKind};
        std::fs::create_dir_all(dir).map_err(|e| calcmesh_io::IoError::os(dir, e))?;
        let mut out = Vec::new();
        let mut t0 = std::time::Instant::now();
        let mut lap = |out: &mut Vec<PathBuf>, p: PathBuf| {
            tracing::debug!(file = %p.display(), seconds = t0.elapsed().as_secs_f64(), "phantom file written");
            out.push(p);
            t0 = std::time::Instant::now();
        };
        let p = dir.join(files::IMAGE);
        write_nifti(&p, &self.image.map(|v| v as i16), NiftiKind::Image)?;
        lap(&mut out, p);
        let p = dir.join(files::HEART_INP);
        calcmesh_io::inp::write_inp(&p, &self.heart)?;
        lap(&mut out, p);
        let p = dir.join(files::HEART_VTU);
        calcmesh_io::vtu::write_vtu(&p, &self.heart)?;
        lap(&mut out, p);
        let p = dir.join(files::TRUTH);
        write_nifti(&p, &self.truth, NiftiKind::Label)?;
        lap(&mut out, p);
        let p = dir.join(files::TRUTH_FINE);
        write_nifti(&p, &self.truth_fine, NiftiKind::Label)?;
        lap(&mut out, p);
        let p = dir.join(files::TRUTH_SURFACE);
        calcmesh_io::surface_io::write_stl(&p, &self.truth_surface, true)?;
        lap(&mut out, p);
        let p = dir.join(files::INFO);
        let json = serde_json::to_string_pretty(&self.info).map_err(|e| PhantomError::Json(e.to_string()))?;
        calcmesh_io::atomic::write_atomic(&p, |w| {
            w.write_all(json.as_bytes())?;
            w.write_all(b"\n")
        })?;
        lap(&mut out, p);
        if preview {
            out.extend(preview::write_previews(self, dir)?);
        }
        Ok(out)
    }
}
