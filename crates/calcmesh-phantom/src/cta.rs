//! The synthetic cardiac CTA, in Hounsfield units.
//!
//! The chest is a list of analytic solids tested in priority order (first hit wins):
//! aortic root lumen and wall (the same parametric surfaces the mesh nodes lie on), LV
//! cavity and myocardium, left and right atria, right ventricle, pulmonary trunk,
//! descending aorta, coronary arteries, epicardial fat, lungs, chest wall, air. Around
//! the valve the fine (3×) labels of the mesh and the nodules take precedence, so the
//! leaflets and the calcification in the image are exactly the mesh's and the truth's.
//!
//! Partial volume: a voxel whose centre is closer to an interface than its half
//! diagonal is the mean of 3×3×3 sub-samples (the fine grid's samples inside the ROI).
//! Then: Gaussian blur σ (0.5–0.8 mm), a wider blur of the calcium excess (blooming),
//! optional motion blur and streaks, correlated Gaussian noise, rounding to integer HU.

use crate::nodules::Nodule;
use crate::raster::{label, FineRoi};
use crate::shape::{Frame, RootShape};
use calcmesh_mesh::vec3::{add, cross, dot, normalize, scale};
use calcmesh_mesh::{Affine, Volume};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
mod plan;

/// Densities of one case, HU.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Densities {
    /// Contrast blood in the aorta and LV at the annulus.
    pub blood: f64,
    /// Relative change of the blood density per 100 mm along the root axis.
    pub blood_gradient: f64,
    /// LV blood relative to the aortic.
    pub lv_blood_factor: f64,
    /// Left atrial blood relative to the aortic.
    pub la_blood_factor: f64,
    /// Right-heart blood relative to the aortic (less opacified).
    pub right_blood_factor: f64,
    /// Aortic wall.
    pub wall: f64,
    /// Leaflets.
    pub leaflet: f64,
    /// Myocardium.
    pub myocardium: f64,
    /// Fat.
    pub fat: f64,
    /// Soft tissue (mediastinum, chest wall, vessel walls).
    pub soft: f64,
    /// Lung.
    pub lung: f64,
}

/// Image formation settings of one case.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Imaging {
    /// Gaussian blur σ, mm.
    pub blur_sigma: f64,
    /// Extra blur of the calcium (blooming), σ in mm.
    pub bloom_sigma: f64,
    /// Noise σ, HU.
    pub noise_sigma: f64,
    /// Correlation length of the noise (σ of its in-plane kernel), voxels.
    pub noise_correlation: f64,
    /// Streaks from dense calcium.
    pub streaks: bool,
    /// Motion blur of the heart.
    pub motion: bool,
    /// Motion blur displacement (world, mm), when `motion`.
    pub motion_vector: [f64; 3],
    /// A coronary stent, when the phantom has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stent: Option<Stent>,
}

/// A coronary stent: struts of metal (not calcium: the truth never holds them) expanded
/// against the lumen of one coronary artery, drawn as `crowns` pairs of counter-wound
/// helices of pitch `pitch_mm` (the diamond cells of a slotted-tube stent) between arc
/// lengths `start_mm` and `start_mm + length_mm` of the artery's centreline from its
/// ostium. Its appearance model: each strut adds `peak_hu · exp(−d² / 2w²)` to the blurred
/// image, `d` the distance to the strut's centre line and `w = √(blur² + 0.2²)` mm (a
/// 0.1 mm steel strut's blooming, as a cardiac CT shows it: a bright line ~1 mm wide).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stent {
    /// Artery: 0 LAD, 1 LCx, 2 RCA.
    pub artery: usize,
    /// Arc length of the stent's proximal end from the ostium, mm.
    pub start_mm: f64,
    /// Stent length, mm.
    pub length_mm: f64,
    /// Helix pairs around the circumference.
    pub crowns: usize,
    /// Pitch of each helix, mm.
    pub pitch_mm: f64,
    /// Peak HU a strut adds.
    pub peak_hu: f64,
}

impl Stent {
    /// Draws a stent: which coronary (LAD, LCx or RCA), its start 10–24 mm along the
    /// artery's centreline and its length 12–20 mm, crowns, pitch and brightness.
    pub fn draw(rng: &mut impl Rng) -> Stent {
        let length_mm = rng.gen_range(12.0..20.0);
        Stent {
            artery: rng.gen_range(0..3),
            start_mm: rng.gen_range(10.0..(30.0 - 0.5 * length_mm)),
            length_mm,
            crowns: rng.gen_range(5..9),
            pitch_mm: rng.gen_range(6.0..10.0),
            peak_hu: rng.gen_range(800.0..2000.0),
        }
    }

    /// Sample points of the struts' centre lines (world, mm), every ≤ 0.15 mm along them.
    fn strut_points(&self, tube: &Tube) -> Vec<[f64; 3]> {
        let mut out = Vec::new();
        let r = 0.95 * tube.radius;
        let mut walked = 0.0;
        for w in tube.points.windows(2) {
            let (a, b) = (w[0], w[1]);
            let seg = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let len = dot(seg, seg).sqrt();
            if len <= 0.0 {
                continue;
            }
            let t = scale(seg, 1.0 / len);
            let helper = if t[2].abs() < 0.9 { [0.0, 0.0, 1.0] } else { [1.0, 0.0, 0.0] };
            let n = normalize(cross(t, helper));
            let bn = cross(t, n);
            let (u0, u1) = ((self.start_mm - walked).max(0.0), (self.start_mm + self.length_mm - walked).min(len));
            // the helices' step: 0.15 mm along the wire, whose slope is 2πr per pitch
            let wire_per_mm = (1.0 + (std::f64::consts::TAU * r / self.pitch_mm).powi(2)).sqrt();
            let steps = (((u1 - u0) * wire_per_mm) / 0.15).ceil().max(0.0) as usize;
            for s in 0..=steps.max(1) {
                if u1 <= u0 {
                    break;
                }
                let u = u0 + (u1 - u0) * s as f64 / steps.max(1) as f64;
                let along = walked + u - self.start_mm;
                let c = add(a, scale(t, u));
                for k in 0..self.crowns {
                    let phase = std::f64::consts::TAU * k as f64 / self.crowns as f64;
                    for sign in [1.0, -1.0] {
                        let th = phase + sign * std::f64::consts::TAU * along / self.pitch_mm;
                        out.push(add(c, add(scale(n, r * th.cos()), scale(bn, r * th.sin()))));
                    }
                }
            }
            walked += len;
        }
        out
    }

    /// Adds the struts to `img` (after the blur, before the noise).
    fn render(&self, img: &mut Volume<f32>, anatomy: &Anatomy, blur_sigma: f64) {
        let Some(tube) = anatomy.coronaries.get(self.artery) else { return };
        let pts = self.strut_points(tube);
        if pts.is_empty() {
            return;
        }
        let w = (blur_sigma * blur_sigma + 0.04).sqrt();
        let reach = 3.5 * w;
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in &pts {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let (vlo, vhi) = img.index_box(lo, hi, reach);
        let dims = img.dims;
        let affine = *img.affine();
        for k in vlo[2]..vhi[2] {
            for j in vlo[1]..vhi[1] {
                for i in vlo[0]..vhi[0] {
                    let c = affine.apply([i as f64, j as f64, k as f64]);
                    let mut d2 = reach * reach;
                    for p in &pts {
                        let e = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
                        d2 = d2.min(dot(e, e));
                    }
                    if d2 < reach * reach {
                        img.data[i + dims[0] * (j + dims[1] * k)] +=
                            (self.peak_hu * (-0.5 * d2 / (w * w)).exp()) as f32;
                    }
                }
            }
        }
    }
}

/// An ellipsoid `((p − c)ᵀ A)ᵢ / sᵢ`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Ellipsoid {
    centre: [f64; 3],
    /// Unit axes (rows).
    axes: [[f64; 3]; 3],
    semi: [f64; 3],
}

/// `Some(lower bound of the distance)` when `p` is farther than `cutoff` outside the
/// sphere `(c, r)`.
#[inline]
fn far(p: [f64; 3], b: &([f64; 3], f64), cutoff: f64) -> Option<f64> {
    let d = [p[0] - b.0[0], p[1] - b.0[1], p[2] - b.0[2]];
    let l2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
    let lim = b.1 + cutoff;
    if l2 > lim * lim {
        Some(l2.sqrt() - b.1)
    } else {
        None
    }
}

impl Ellipsoid {
    /// Centre and radius of a sphere holding the ellipsoid grown by `grow`.
    fn bounds(&self, grow: f64) -> ([f64; 3], f64) {
        (self.centre, self.semi.iter().fold(0.0f64, |a, &b| a.max(b)) + grow)
    }

    fn aligned(centre: [f64; 3], semi: [f64; 3]) -> Ellipsoid {
        Ellipsoid { centre, axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], semi }
    }
    /// Approximate signed distance (negative inside) of the ellipsoid grown by `grow` mm.
    #[inline]
    fn sdf(&self, p: [f64; 3], grow: f64) -> f64 {
        // first-order distance (|q| − 1) / |∇|q||, q the point in unit-sphere coordinates;
        // never more than the distance along the smallest semi-axis's scaling
        let d = [p[0] - self.centre[0], p[1] - self.centre[1], p[2] - self.centre[2]];
        let mut q2 = 0.0;
        let mut g2 = 0.0;
        let mut m = f64::INFINITY;
        for a in 0..3 {
            let s = self.semi[a] + grow;
            let x = (self.axes[a][0] * d[0] + self.axes[a][1] * d[1] + self.axes[a][2] * d[2]) / s;
            q2 += x * x;
            g2 += (x / s) * (x / s);
            m = m.min(s);
        }
        let q = q2.sqrt();
        if q < 1e-9 {
            return -m;
        }
        let g = g2.sqrt() / q;
        let first = (q - 1.0) / g;
        // the true distance lies between the scalings by the smallest and largest semi-axis
        let big = self.semi.iter().fold(0.0f64, |a, &b| a.max(b + grow));
        let (a, b) = ((q - 1.0) * m, (q - 1.0) * big);
        first.clamp(a.min(b), a.max(b))
    }
}

/// A capsule chain (tube through points).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Tube {
    points: Vec<[f64; 3]>,
    radius: f64,
}

impl Tube {
    /// Centre and radius of a sphere holding the tube grown by `grow`.
    fn bounds(&self, grow: f64) -> ([f64; 3], f64) {
        let n = self.points.len() as f64;
        let mut c = [0.0; 3];
        for p in &self.points {
            for a in 0..3 {
                c[a] += p[a] / n;
            }
        }
        let r = self
            .points
            .iter()
            .map(|p| dot([p[0] - c[0], p[1] - c[1], p[2] - c[2]], [p[0] - c[0], p[1] - c[1], p[2] - c[2]]).sqrt())
            .fold(0.0, f64::max);
        (c, r + self.radius + grow)
    }

    #[inline]
    fn sdf(&self, p: [f64; 3], grow: f64) -> f64 {
        let mut best = f64::INFINITY;
        for w in self.points.windows(2) {
            let (a, b) = (w[0], w[1]);
            let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
            let l2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
            let t = if l2 > 0.0 { ((ap[0] * ab[0] + ap[1] * ab[1] + ap[2] * ab[2]) / l2).clamp(0.0, 1.0) } else { 0.0 };
            let d = [ap[0] - t * ab[0], ap[1] - t * ab[1], ap[2] - t * ab[2]];
            best = best.min(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        }
        best.sqrt() - self.radius - grow
    }
}

/// The analytic chest of one case (world frame, mm).
#[derive(Clone, Debug, PartialEq)]
pub struct Anatomy {
    /// Densities.
    pub hu: Densities,
    frame: Frame,
    shape: RootShape,
    lv_base: [f64; 3],
    lv_axis: [f64; 3],
    lv_cavity: Ellipsoid,
    lv_myo_grow: f64,
    la: Ellipsoid,
    ra: Ellipsoid,
    rv: Ellipsoid,
    pa: Tube,
    desc_aorta: Tube,
    coronaries: Vec<Tube>,
    envelope: Ellipsoid,
    lungs: [Ellipsoid; 2],
    body_centre: [f64; 2],
    body_semi: [f64; 2],
    /// Leaflet (0-based) whose sinus gives the left and the right coronary artery.
    pub coronary_sinus: [usize; 2],
    /// Radius beyond which no point belongs to the root or the LV ring, mm.
    root_bound: f64,
    /// Bounding spheres: LV myocardium, LA, RA, RV (with walls), PA, descending aorta,
    /// coronaries.
    spheres: Vec<([f64; 3], f64)>,
}

/// What a point of the chest is.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Tissue {
    AortaBlood,
    Wall,
    LvBlood,
    Myocardium,
    LaBlood,
    RightBlood,
    Soft,
    Fat,
    Lung,
    Air,
}

impl Densities {
    /// Draws the densities of one case.
    fn draw(rng: &mut impl Rng) -> Densities {
        Densities {
            blood: rng.gen_range(300.0..500.0),
            blood_gradient: rng.gen_range(-0.12..0.12),
            lv_blood_factor: rng.gen_range(0.95..1.05),
            la_blood_factor: rng.gen_range(0.88..1.0),
            right_blood_factor: rng.gen_range(0.45..0.8),
            wall: rng.gen_range(60.0..120.0),
            leaflet: rng.gen_range(40.0..100.0),
            myocardium: rng.gen_range(60.0..115.0),
            fat: rng.gen_range(-110.0..-75.0),
            soft: rng.gen_range(20.0..60.0),
            lung: rng.gen_range(-880.0..-820.0),
        }
    }
}

/// Uniform in `±s`.
fn jitter(rng: &mut dyn rand::RngCore, s: f64) -> f64 {
    rng.gen_range(-s..s)
}

/// The LV cavity below the root: `(base, long axis, cavity)`, the base at the bottom of the
/// LV ring, the axis pointing left, anterior and down.
fn draw_lv_cavity(rng: &mut impl Rng, shape: &RootShape, frame: &Frame) -> ([f64; 3], [f64; 3], Ellipsoid) {
    let j = jitter;
    let lv_base = frame.to_world([0.0, 0.0, shape.z_lv_bot()]);
    let lv_axis = normalize([-0.55 + j(rng, 0.1), 0.45 + j(rng, 0.1), -0.7 + j(rng, 0.1)]);
    let lc = rng.gen_range(36.0..46.0);
    let rc = rng.gen_range(19.0..25.0);
    let lv_centre = add(lv_base, scale(lv_axis, 0.8 * lc));
    let u = normalize(cross(lv_axis, [0.0, 0.0, 1.0]));
    let v = cross(lv_axis, u);
    let lv_cavity =
        Ellipsoid { centre: lv_centre, axes: [lv_axis, u, v], semi: [lc, rc, rc * rng.gen_range(0.9..1.0)] };
    (lv_base, lv_axis, lv_cavity)
}

/// The left atrium, right atrium and right ventricle around the annulus centre `a`.
fn draw_chambers(rng: &mut impl Rng, a: [f64; 3]) -> [Ellipsoid; 3] {
    let j = jitter;
    let off = |x: f64, y: f64, z: f64| add(a, [x, y, z]);
    let la = Ellipsoid::aligned(off(-6.0 + j(rng, 3.0), -40.0 + j(rng, 3.0), -4.0), [27.0, 19.0, 21.0]);
    let ra = Ellipsoid::aligned(off(40.0 + j(rng, 3.0), -8.0, -18.0 + j(rng, 3.0)), [19.0, 21.0, 25.0]);
    let rv = Ellipsoid::aligned(off(10.0 + j(rng, 4.0), 36.0 + j(rng, 3.0), -40.0 + j(rng, 4.0)), [34.0, 17.0, 26.0]);
    [la, ra, rv]
}

/// The pulmonary artery and the descending aorta around the annulus centre `a`.
fn draw_great_vessels(rng: &mut impl Rng, shape: &RootShape, a: [f64; 3]) -> (Tube, Tube) {
    let off = |x: f64, y: f64, z: f64| add(a, [x, y, z]);
    let pa = Tube {
        points: vec![off(2.0, 40.0, -22.0), off(-6.0, 38.0, 2.0), off(-16.0, 26.0, 30.0), off(-22.0, 8.0, 55.0)],
        radius: rng.gen_range(10.0..13.0),
    };
    let desc_aorta = Tube {
        points: vec![off(-24.0, -60.0, -200.0), off(-24.0, -60.0, 200.0)],
        radius: shape.r_ann * rng.gen_range(0.85..1.0),
    };
    (pa, desc_aorta)
}

/// The coronaries from the sinuses facing left (LCA: LAD and LCx) and anterior-right (RCA):
/// `([left sinus, right sinus], [LAD, LCx, RCA])`.
fn coronary_arteries(shape: &RootShape, frame: &Frame) -> ([usize; 2], Vec<Tube>) {
    let sinus_dir = |k: usize| {
        let t = shape.commissure(k) + 0.5 * shape.span(k);
        frame.dir_to_world([t.cos(), t.sin(), 0.0])
    };
    let left = (0..3).min_by(|&x, &y| sinus_dir(x)[0].partial_cmp(&sinus_dir(y)[0]).unwrap()).unwrap();
    let right = (0..3)
        .filter(|&k| k != left)
        .max_by(|&x, &y| {
            let s = |k: usize| sinus_dir(k)[1] + 0.5 * sinus_dir(k)[0];
            s(x).partial_cmp(&s(y)).unwrap()
        })
        .unwrap();
    let ostium = |k: usize| {
        let t = shape.commissure(k) + 0.5 * shape.span(k);
        let z = 0.5 * shape.z_stj;
        let r = shape.r_inner(t, z) - 0.5;
        frame.to_world([r * t.cos(), r * t.sin(), z])
    };
    let lo = ostium(left);
    let ld = sinus_dir(left);
    let l1 = add(lo, scale(ld, shape.wall_thickness + 10.0));
    let lad = Tube {
        points: vec![
            lo,
            l1,
            add(l1, [-8.0, 18.0, -14.0]),
            add(l1, [-18.0, 32.0, -40.0]),
            add(l1, [-30.0, 40.0, -75.0]),
        ],
        radius: 1.8,
    };
    let lcx = Tube {
        points: vec![l1, add(l1, [-14.0, -8.0, -8.0]), add(l1, [-28.0, -14.0, -22.0]), add(l1, [-40.0, -12.0, -45.0])],
        radius: 1.5,
    };
    let ro = ostium(right);
    let rd = sinus_dir(right);
    let r1 = add(ro, scale(rd, shape.wall_thickness + 10.0));
    let rca = Tube {
        points: vec![ro, r1, add(r1, [12.0, 6.0, -14.0]), add(r1, [20.0, 2.0, -38.0]), add(r1, [16.0, -8.0, -65.0])],
        radius: 1.7,
    };
    ([left, right], vec![lad, lcx, rca])
}

/// Radius beyond which no point belongs to the root or the LV ring, mm.
fn root_bound(shape: &RootShape) -> f64 {
    let r_max = (shape.r_ann * (1.0 + shape.ellipticity) + shape.sinus_bulge * 1.2)
        .max(shape.r_stj)
        .max(shape.r_asc)
        .max(shape.r_ann * (1.0 + shape.ellipticity) + shape.lv_flare);
    r_max + shape.wall_thickness.max(shape.lv_thickness) + 2.0
}

impl Anatomy {
    /// Draws the chest around a placed root.
    pub fn draw(rng: &mut impl Rng, shape: &RootShape, frame: &Frame) -> Anatomy {
        let hu = Densities::draw(rng);
        let a = frame.origin;
        let (lv_base, lv_axis, lv_cavity) = draw_lv_cavity(rng, shape, frame);
        let [la, ra, rv] = draw_chambers(rng, a);
        let (pa, desc_aorta) = draw_great_vessels(rng, shape, a);
        let (coronary_sinus, coronaries) = coronary_arteries(shape, frame);
        let off = |x: f64, y: f64, z: f64| add(a, [x, y, z]);
        let envelope = Ellipsoid::aligned(off(-4.0, 10.0, -28.0), [72.0, 64.0, 62.0]);
        let lungs = [
            Ellipsoid::aligned(off(-78.0, -12.0, 5.0), [46.0, 75.0, 110.0]),
            Ellipsoid::aligned(off(80.0, -12.0, 12.0), [46.0, 75.0, 110.0]),
        ];
        let mut anatomy = Anatomy {
            hu,
            frame: *frame,
            shape: shape.clone(),
            lv_base,
            lv_axis,
            lv_cavity,
            lv_myo_grow: rng.gen_range(9.0..12.0),
            la,
            ra,
            rv,
            pa,
            desc_aorta,
            coronaries,
            envelope,
            lungs,
            body_centre: [a[0], a[1] - 22.0],
            body_semi: [155.0, 118.0],
            coronary_sinus,
            spheres: Vec::new(),
            root_bound: root_bound(shape),
        };
        anatomy.prepare();
        anatomy
    }

    /// Fills the bounding spheres (after drawing or deserialising).
    fn prepare(&mut self) {
        let mut s = vec![
            self.lv_cavity.bounds(self.lv_myo_grow),
            self.la.bounds(2.0),
            self.ra.bounds(2.0),
            self.rv.bounds(3.5),
        ];
        s.push(self.pa.bounds(1.5));
        s.push(self.desc_aorta.bounds(1.5));
        for t in &self.coronaries {
            s.push(t.bounds(0.0));
        }
        self.spheres = s;
    }

    fn density(&self, t: Tissue, p: [f64; 3]) -> f64 {
        let h = &self.hu;
        let along = dot(
            [p[0] - self.frame.origin[0], p[1] - self.frame.origin[1], p[2] - self.frame.origin[2]],
            self.frame.axes[2],
        );
        let blood = h.blood * (1.0 + h.blood_gradient * along / 100.0);
        match t {
            Tissue::AortaBlood => blood,
            Tissue::LvBlood => blood * h.lv_blood_factor,
            Tissue::LaBlood => blood * h.la_blood_factor,
            Tissue::RightBlood => h.blood * h.right_blood_factor,
            Tissue::Wall => h.wall,
            Tissue::Myocardium => h.myocardium,
            Tissue::Soft => h.soft,
            Tissue::Fat => h.fat,
            Tissue::Lung => h.lung,
            Tissue::Air => -1000.0,
        }
    }

    /// The root lumen and wall in the local frame: `Some((tissue, distance to the nearest
    /// interface))` when `q` is in the lumen or the wall, `None` outside (with the distance
    /// to the wall's outer surface).
    fn root(&self, q: [f64; 3]) -> (Option<Tissue>, f64) {
        let s = &self.shape;
        let z = q[2];
        let lumen_bottom = s.z_lv_bot() - 18.0;
        if z < lumen_bottom - 30.0 {
            return (None, f64::INFINITY);
        }
        let r = (q[0] * q[0] + q[1] * q[1]).sqrt();
        if r > self.root_bound {
            return (None, r - self.root_bound);
        }
        let t = q[1].atan2(q[0]);
        if z < s.z_bot {
            // LV ring (radial thickness) and the LVOT tube below it
            let zz = z.max(s.z_lv_bot());
            let ri = s.lv_r_inner(t, zz);
            let dz_end = lumen_bottom - z;
            if z < s.z_lv_bot() {
                // tube into the LV cavity, no wall
                let d = (r - ri).max(dz_end);
                return if d < 0.0 { (Some(Tissue::AortaBlood), -d) } else { (None, d) };
            }
            let w = s.lv_wall(z);
            if r < ri {
                return (Some(Tissue::AortaBlood), (ri - r).min(z - s.z_lv_bot() + 0.1).max(0.0));
            }
            let d_out = r - ri - w;
            return if d_out <= 0.0 {
                (Some(Tissue::Myocardium), (r - ri).min(-d_out))
            } else {
                (None, d_out.min((s.z_lv_bot() - z).abs()))
            };
        }
        let ri = s.r_inner(t, z);
        let w = s.wall_thickness;
        if r < ri - 2.0 {
            return (Some(Tissue::AortaBlood), 0.6 * (ri - r));
        }
        if r > ri + 2.0 * w + 2.0 {
            return (None, 0.6 * (r - ri - w));
        }
        let (dt, dz) = s.r_inner_grad(t, z);
        let g = (1.0 + (dt / r.max(1.0)).powi(2) + dz * dz).sqrt();
        let nd = (r - ri) / g;
        let near_bottom = (z - s.z_bot).abs();
        if nd < 0.0 {
            (Some(Tissue::AortaBlood), -nd)
        } else if nd <= w {
            let tissue = if z < 0.0 { Tissue::Myocardium } else { Tissue::Wall };
            (Some(tissue), nd.min(w - nd).min(near_bottom))
        } else {
            (None, nd - w)
        }
    }

    /// Density at a world point and the distance (mm, a lower bound up to the accuracy of
    /// the approximate SDFs) to the nearest interface of the solids tested.
    /// Distances beyond `cutoff` are reported only as "at least `cutoff`", which lets
    /// far solids be skipped by their bounding spheres.
    pub fn sample(&self, p: [f64; 3], cutoff: f64) -> (f64, f64) {
        self.sample_with(p, cutoff, None)
    }

    /// [`Anatomy::sample`] with the plan of a ball holding `p` made for a cutoff of at
    /// least `cutoff` (see [`plan::Plan`]; `None`: plainly). The same density; the
    /// distance is at least `cutoff` exactly when `sample`'s is.
    #[inline]
    fn sample_with(&self, p: [f64; 3], cutoff: f64, plan: Option<&plan::Plan>) -> (f64, f64) {
        let (t, d) = self.classify_with(p, cutoff, plan);
        (self.density(t, p), d)
    }

    /// The tissue at every point within `reach` mm of `p`, when no interface is nearer
    /// than `reach` (up to the SDFs' accuracy, which the caller's margin covers).
    fn uniform_within(&self, p: [f64; 3], reach: f64) -> Option<Tissue> {
        let (t, d) = self.classify(p, reach);
        (d >= reach).then_some(t)
    }

    fn classify(&self, p: [f64; 3], cutoff: f64) -> (Tissue, f64) {
        self.classify_with(p, cutoff, None)
    }

    /// The solids in the order they are tested: the root, the LV, the LA, RA and RV, the
    /// pulmonary artery and the descending aorta, the coronaries, the envelope, the lungs,
    /// and last the body (which always answers).
    fn steps(&self) -> usize {
        plan::FIXED_STEPS + self.coronaries.len()
    }

    /// [`Anatomy::classify`], walking the steps of a [`plan::Plan`] when given one (of a
    /// ball holding `p`, made for a cutoff of at least `cutoff`): a step the plan settles
    /// for the whole ball is not evaluated. The tissue is the plain walk's; the distance
    /// is at least `cutoff` exactly when the plain walk's is (it is the plain walk's
    /// without a plan).
    fn classify_with(&self, p: [f64; 3], cutoff: f64, plan: Option<&plan::Plan>) -> (Tissue, f64) {
        let mut dmin = f64::INFINITY;
        let mut walk = |k: usize| match self.step(k, p, cutoff) {
            Hit::Is(t, d) => Some((t, dmin.min(d))),
            Hit::Pass(d) => {
                dmin = dmin.min(d);
                None
            }
        };
        match plan {
            Some(pl) => {
                if let Some(hit) = pl.eval().find_map(&mut walk) {
                    return hit;
                }
                (pl.answer().expect("a plan's walk ends with an answer or the body's step"), dmin)
            }
            None => (0..self.steps()).find_map(walk).expect("the body's step always answers"),
        }
    }

    /// Step `k` of the classification at `p` (see [`Anatomy::steps`]).
    fn step(&self, k: usize, p: [f64; 3], cutoff: f64) -> Hit {
        let sph = &self.spheres;
        let nc = self.coronaries.len();
        match k {
            0 => match self.root(self.frame.to_local(p)) {
                (Some(t), d) => Hit::Is(t, d),
                (None, d) => Hit::Pass(d),
            },
            1 => {
                if let Some(d) = far(p, &sph[0], cutoff) {
                    return Hit::Pass(d);
                }
                // LV: below its base plane
                let h = dot([p[0] - self.lv_base[0], p[1] - self.lv_base[1], p[2] - self.lv_base[2]], self.lv_axis);
                let base = h + 4.0;
                let c = self.lv_cavity.sdf(p, 0.0);
                if base > 0.0 {
                    if c < 0.0 {
                        return Hit::Is(Tissue::LvBlood, (-c).min(base));
                    }
                    let m = self.lv_cavity.sdf(p, self.lv_myo_grow);
                    if m < 0.0 {
                        return Hit::Is(Tissue::Myocardium, c.min(-m).min(base));
                    }
                    Hit::Pass(m)
                } else {
                    Hit::Pass(-base.max(-(c.abs())))
                }
            }
            2..=4 => {
                let n = k - 2;
                if let Some(d) = far(p, &sph[1 + n], cutoff) {
                    return Hit::Pass(d);
                }
                let (e, blood, wall, wt) = self.chamber(n);
                let s_in = e.sdf(p, 0.0);
                if s_in < 0.0 {
                    return Hit::Is(blood, -s_in);
                }
                let s_out = e.sdf(p, wall);
                if s_out < 0.0 {
                    return Hit::Is(wt, s_in.min(-s_out));
                }
                Hit::Pass(s_out)
            }
            5 | 6 => {
                let n = k - 5;
                if let Some(d) = far(p, &sph[4 + n], cutoff) {
                    return Hit::Pass(d);
                }
                let (tube, blood, wall) = self.great_vessel(n);
                let s_in = tube.sdf(p, 0.0);
                if s_in < 0.0 {
                    return Hit::Is(blood, -s_in);
                }
                let s_out = s_in - wall;
                if s_out < 0.0 {
                    return Hit::Is(Tissue::Soft, s_in.min(-s_out));
                }
                Hit::Pass(s_out)
            }
            k if k < 7 + nc => {
                let n = k - 7;
                if let Some(d) = far(p, &sph[6 + n], cutoff) {
                    return Hit::Pass(d);
                }
                let s = self.coronaries[n].sdf(p, 0.0);
                if s < 0.0 {
                    Hit::Is(Tissue::AortaBlood, -s)
                } else {
                    Hit::Pass(s)
                }
            }
            k if k == 7 + nc => {
                let env = self.envelope.sdf(p, 0.0);
                if env < 0.0 {
                    Hit::Is(Tissue::Fat, -env)
                } else {
                    Hit::Pass(env)
                }
            }
            k if k < 10 + nc => {
                let s = self.lungs[k - 8 - nc].sdf(p, 0.0);
                if s < 0.0 {
                    Hit::Is(Tissue::Lung, -s)
                } else {
                    Hit::Pass(s)
                }
            }
            _ => {
                let bx = (p[0] - self.body_centre[0]) / self.body_semi[0];
                let by = (p[1] - self.body_centre[1]) / self.body_semi[1];
                let rb = (bx * bx + by * by).sqrt();
                let d_body = (rb - 1.0) * self.body_semi[1];
                if d_body < 0.0 {
                    let fat_band = d_body + 12.0;
                    if fat_band > 0.0 {
                        Hit::Is(Tissue::Fat, (-d_body).min(fat_band))
                    } else {
                        Hit::Is(Tissue::Soft, -fat_band)
                    }
                } else {
                    Hit::Is(Tissue::Air, d_body)
                }
            }
        }
    }

    /// Chamber `n` (LA, RA, RV): its cavity, the blood in it, its wall's thickness and
    /// the wall's tissue.
    fn chamber(&self, n: usize) -> (&Ellipsoid, Tissue, f64, Tissue) {
        match n {
            0 => (&self.la, Tissue::LaBlood, 2.0, Tissue::Soft),
            1 => (&self.ra, Tissue::RightBlood, 2.0, Tissue::Soft),
            _ => (&self.rv, Tissue::RightBlood, 3.5, Tissue::Myocardium),
        }
    }

    /// Great vessel `n` (pulmonary artery, descending aorta): its tube, blood and wall.
    fn great_vessel(&self, n: usize) -> (&Tube, Tissue, f64) {
        match n {
            0 => (&self.pa, Tissue::RightBlood, 1.5),
            _ => (&self.desc_aorta, Tissue::AortaBlood, 1.5),
        }
    }
}

/// One step's answer at a point: the point is this tissue, at this distance from the
/// tissue's nearest interface; or the step passes it on, with a lower bound of the
/// distance to the step's solids.
enum Hit {
    Is(Tissue, f64),
    Pass(f64),
}

/// Separable Gaussian blur, σ in voxels per axis, edges clamped.
pub fn gaussian_blur(data: &mut [f32], dims: [usize; 3], sigma: [f64; 3]) {
    for axis in 0..3 {
        let s = sigma[axis];
        if s <= 0.05 || dims[axis] < 2 {
            continue;
        }
        let rad = (3.0 * s).ceil() as i64;
        let kernel: Vec<f32> = {
            let k: Vec<f64> = (-rad..=rad).map(|x| (-(x as f64).powi(2) / (2.0 * s * s)).exp()).collect();
            let sum: f64 = k.iter().sum();
            k.iter().map(|v| (v / sum) as f32).collect()
        };
        blur_axis(data, dims, axis, &kernel, rad);
    }
}

/// One pass of a 1-D kernel along `axis`: rows convolved in place for x, whole rows
/// (y) or planes (z) accumulated for the others, so memory is read contiguously.
fn blur_axis(data: &mut [f32], dims: [usize; 3], axis: usize, kernel: &[f32], rad: i64) {
    let [nx, ny, nz] = dims;
    let plane = nx * ny;
    let clampi = |t: i64, n: usize| t.clamp(0, n as i64 - 1) as usize;
    match axis {
        // the row padded with its edge values, then summed tap by tap (each voxel's sum in
        // the taps' order from 0.0, as a per-voxel loop would)
        0 => data.par_chunks_mut(nx).for_each_init(Vec::new, |padded, row| {
            padded.clear();
            padded.extend((0..nx + 2 * rad as usize).map(|x| row[clampi(x as i64 - rad, nx)]));
            row.fill(0.0);
            for (q, w) in kernel.iter().enumerate() {
                for (o, x) in row.iter_mut().zip(&padded[q..q + nx]) {
                    *o += w * x;
                }
            }
        }),
        1 => data.par_chunks_mut(plane).for_each(|slab| {
            let src = slab.to_vec();
            for j in 0..ny {
                let out = &mut slab[j * nx..(j + 1) * nx];
                out.iter_mut().for_each(|v| *v = 0.0);
                for (q, w) in kernel.iter().enumerate() {
                    let jj = clampi(j as i64 + q as i64 - rad, ny);
                    for (o, x) in out.iter_mut().zip(&src[jj * nx..(jj + 1) * nx]) {
                        *o += w * x;
                    }
                }
            }
        }),
        _ => {
            let src = data.to_vec();
            data.par_chunks_mut(plane).enumerate().for_each(|(k, out)| {
                out.iter_mut().for_each(|v| *v = 0.0);
                for (q, w) in kernel.iter().enumerate() {
                    let kk = clampi(k as i64 + q as i64 - rad, nz);
                    for (o, x) in out.iter_mut().zip(&src[kk * plane..(kk + 1) * plane]) {
                        *o += w * x;
                    }
                }
            });
        }
    }
}

/// Everything the image synthesis needs.
pub(crate) struct CtaInput<'a> {
    pub anatomy: &'a Anatomy,
    pub imaging: &'a Imaging,
    pub roi: &'a FineRoi,
    pub nodules: &'a [Nodule],
    pub frame: &'a Frame,
    pub dims: [usize; 3],
    pub affine: Affine,
    pub noise_seed: u64,
    /// Take the voxels of [`UniformBlocks`] from their block, and classify a voxel's
    /// supersamples with the voxel's [`plan::Plan`] (false: classify every voxel and
    /// every sample plainly; the test that both give the same image).
    pub shortcuts: bool,
}

/// Blocks of [`UniformBlocks::EDGE`]³ voxels that lie wholly in one tissue, farther than
/// a voxel's half diagonal plus [`UniformBlocks::MARGIN_MM`] from every interface: their
/// voxels need neither a classification of their own nor supersampling. (Most of a wide
/// field of view is such blocks; the voxels come out as the per-voxel sampling gives them.)
/// Every other block has a [`plan::Plan`] for its voxels and their supersamples.
struct UniformBlocks {
    /// Blocks per axis.
    n: [usize; 3],
    /// The tissue of each uniform block, x fastest.
    tissue: Vec<Option<Tissue>>,
    /// The plan of each other block.
    plans: Vec<Option<plan::Plan>>,
}

impl UniformBlocks {
    /// Voxels along a block's edge.
    const EDGE: usize = 8;
    /// Slack for the approximate SDFs, mm.
    const MARGIN_MM: f64 = 1.5;

    /// No block uniform and no plan: every voxel sampled plainly.
    fn none() -> UniformBlocks {
        UniformBlocks { n: [0; 3], tissue: Vec::new(), plans: Vec::new() }
    }

    fn classify(anatomy: &Anatomy, dims: [usize; 3], affine: &Affine, half_diag: f64) -> UniformBlocks {
        let e = Self::EDGE;
        let n = dims.map(|d| d.div_ceil(e));
        // the farthest voxel centre of a block from the block's centre
        let block_half = 0.5 * (e - 1) as f64;
        let radius = offset_radius(affine, block_half);
        let reach = radius + half_diag + Self::MARGIN_MM;
        let centre = |b: usize| {
            let ijk = [b % n[0], (b / n[0]) % n[1], b / (n[0] * n[1])];
            (ijk, [0, 1, 2].map(|a| (ijk[a] * e) as f64 + block_half))
        };
        let tissue: Vec<Option<Tissue>> = (0..n[0] * n[1] * n[2])
            .into_par_iter()
            .map(|b| {
                let (ijk, centre) = centre(b);
                let t = anatomy.uniform_within(affine.apply(centre), reach)?;
                // the corners must agree too, each far from interfaces: an SDF that
                // overestimates at the centre rarely does so at all nine points
                let corner_reach = half_diag + Self::MARGIN_MM;
                for c in 0..8 {
                    let v = [0, 1, 2].map(|a| (ijk[a] * e + if c >> a & 1 == 0 { 0 } else { e - 1 }) as f64);
                    if anatomy.uniform_within(affine.apply(v), corner_reach) != Some(t) {
                        return None;
                    }
                }
                Some(t)
            })
            .collect();
        // the voxels' centres, sampled with the cutoff `half_diag`, and their supersamples
        let ball = radius + supersample_radius(affine);
        let plans = tissue
            .par_iter()
            .enumerate()
            .map(|(b, t)| match t {
                Some(_) => None,
                None => anatomy.plan(affine.apply(centre(b).1), ball, half_diag),
            })
            .collect();
        UniformBlocks { n, tissue, plans }
    }

    /// The index of the block holding voxel `v`.
    fn block(&self, v: [usize; 3]) -> usize {
        let b = v.map(|x| x / Self::EDGE);
        b[0] + self.n[0] * (b[1] + self.n[1] * b[2])
    }

    /// The tissue of the block holding voxel `v`, when the block is uniform.
    fn at(&self, v: [usize; 3]) -> Option<Tissue> {
        *self.tissue.get(self.block(v))?
    }

    /// The plan of the block holding voxel `v`, when it has one.
    fn plan(&self, v: [usize; 3]) -> Option<&plan::Plan> {
        self.plans.get(self.block(v))?.as_ref()
    }
}

/// Synthesises the CTA (HU, rounded to integers).
pub(crate) fn synthesize(input: &CtaInput) -> Volume<f32> {
    let CtaInput { anatomy, imaging, roi, nodules, frame, dims, affine, noise_seed, shortcuts } = *input;
    let [nx, ny, nz] = dims;
    let spacing = affine.spacing();
    let half_diag = 0.5 * (spacing[0].powi(2) + spacing[1].powi(2) + spacing[2].powi(2)).sqrt();
    let plane = nx * ny;
    let mut base = vec![0f32; plane * nz];
    let mut excess = vec![0f32; plane * nz];
    let sub: [f64; 3] = [-1.0 / 3.0, 0.0, 1.0 / 3.0];
    let roi_c = [roi.lo[0] / 3, roi.lo[1] / 3, roi.lo[2] / 3];
    let roi_n = [roi.dims[0] / 3, roi.dims[1] / 3, roi.dims[2] / 3];
    let t0 = std::time::Instant::now();
    let supers = std::sync::atomic::AtomicUsize::new(0);
    let tissue_hu = |l: u8| -> f64 {
        match l {
            label::AORTA => anatomy.hu.wall,
            label::LV => anatomy.hu.myocardium,
            _ => anatomy.hu.leaflet,
        }
    };
    let blocks =
        if shortcuts { UniformBlocks::classify(anatomy, dims, &affine, half_diag) } else { UniformBlocks::none() };
    base.par_chunks_mut(plane).zip(excess.par_chunks_mut(plane)).enumerate().for_each(|(k, (bs, ex))| {
        for j in 0..ny {
            for i in 0..nx {
                let c = affine.apply([i as f64, j as f64, k as f64]);
                let in_roi = (0..3).all(|a| {
                    let v = [i, j, k][a];
                    v >= roi_c[a] && v < roi_c[a] + roi_n[a]
                });
                let n = i + nx * j;
                if !in_roi {
                    if let Some(t) = blocks.at([i, j, k]) {
                        // what `sample` gives: that tissue, far from every interface
                        bs[n] = anatomy.density(t, c) as f32;
                        continue;
                    }
                }
                let plan = blocks.plan([i, j, k]);
                let (hu_c, d) = anatomy.sample_with(c, half_diag, plan);
                if !in_roi {
                    if d >= half_diag {
                        bs[n] = hu_c as f32;
                    } else {
                        supers.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let mut acc = 0.0;
                        for dz in sub {
                            for dy in sub {
                                for dx in sub {
                                    let p = affine.apply([i as f64 + dx, j as f64 + dy, k as f64 + dz]);
                                    acc += anatomy.sample_with(p, 0.0, plan).0;
                                }
                            }
                        }
                        bs[n] = (acc / 27.0) as f32;
                    }
                    continue;
                }
                let (fi, fj, fk) = (3 * (i - roi_c[0]), 3 * (j - roi_c[1]), 3 * (k - roi_c[2]));
                let (mut acc, mut acc_ex) = (0.0, 0.0);
                for dz in 0..3 {
                    for dy in 0..3 {
                        for dx in 0..3 {
                            let l = roi.labels[roi.index(fi + dx, fj + dy, fk + dz)];
                            let under = |w: &dyn Fn() -> [f64; 3]| {
                                if d >= half_diag {
                                    hu_c
                                } else {
                                    anatomy.sample_with(w(), 0.0, plan).0
                                }
                            };
                            let pos = || affine.apply([i as f64 + sub[dx], j as f64 + sub[dy], k as f64 + sub[dz]]);
                            if l == label::NONE {
                                acc += under(&pos);
                            } else if l >= label::NODULE {
                                let h = under(&pos);
                                acc += h;
                                acc_ex += nodules[(l - label::NODULE) as usize].hu - h;
                            } else {
                                acc += tissue_hu(l);
                            }
                        }
                    }
                }
                bs[n] = (acc / 27.0) as f32;
                ex[n] = (acc_ex / 27.0) as f32;
            }
        }
    });
    tracing::debug!(
        seconds = t0.elapsed().as_secs_f64(),
        supersampled = supers.into_inner(),
        roi_voxels = roi_n[0] * roi_n[1] * roi_n[2],
        "cta sampling"
    );
    let t0 = std::time::Instant::now();
    let sig = |s: f64| [s / spacing[0], s / spacing[1], s / spacing[2]];
    gaussian_blur(&mut base, dims, sig(imaging.blur_sigma));
    let bloom = (imaging.blur_sigma.powi(2) + imaging.bloom_sigma.powi(2)).sqrt();
    add_blurred_excess(&mut base, excess, dims, (roi_c, roi_n), sig(bloom));
    let mut img = Volume::from_data(dims, affine, base).expect("image dims and affine are consistent");
    if imaging.motion {
        motion_blur(&mut img, anatomy, imaging.motion_vector);
    }
    if imaging.streaks {
        add_streaks(&mut img, nodules, frame, noise_seed);
    }
    if let Some(stent) = &imaging.stent {
        stent.render(&mut img, anatomy, imaging.blur_sigma);
    }
    tracing::debug!(seconds = t0.elapsed().as_secs_f64(), "cta blur, motion, streaks");
    let t0 = std::time::Instant::now();
    add_noise(&mut img, imaging, noise_seed);
    tracing::debug!(seconds = t0.elapsed().as_secs_f64(), "cta noise");
    for v in img.data.iter_mut() {
        *v = v.round().clamp(-1024.0, 3071.0);
    }
    img
}

/// The largest length, mm, of a voxel offset within ±`h` voxels per axis: the offset of a
/// corner of that box, mapped by the affine's linear part (any affine, oblique included).
fn offset_radius(affine: &Affine, h: f64) -> f64 {
    let m = affine.linear();
    let mut r2 = 0.0f64;
    for c in 0..8 {
        let v = [0, 1, 2].map(|a| if c >> a & 1 == 0 { -h } else { h });
        r2 = r2.max((0..3).map(|r| (m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2]).powi(2)).sum());
    }
    r2.sqrt()
}

/// The largest distance of a voxel's supersamples (offsets of 0 and ±⅓ voxel per axis)
/// from its centre, mm.
fn supersample_radius(affine: &Affine) -> f64 {
    offset_radius(affine, 1.0 / 3.0)
}

/// `base += G_σ * excess`, where `excess` is zero outside the ROI's box (`roi`: its first
/// voxel and size). The excess is blurred on that box grown by the kernel's reach plus a
/// voxel, where clamping at the box's faces repeats zeros as the whole grid would (each
/// pass moves values along its own axis only), so the sums are the whole grid's; outside
/// the box they are zero.
fn add_blurred_excess(
    base: &mut [f32],
    excess: Vec<f32>,
    dims: [usize; 3],
    roi: ([usize; 3], [usize; 3]),
    sigma: [f64; 3],
) {
    let (roi_c, roi_n) = roi;
    let [nx, ny, _] = dims;
    let reach = sigma.map(|s| if s <= 0.05 { 0 } else { (3.0 * s).ceil() as usize + 1 });
    let lo = [0, 1, 2].map(|a| roi_c[a].saturating_sub(reach[a]));
    let hi = [0, 1, 2].map(|a| (roi_c[a] + roi_n[a] + reach[a]).min(dims[a]));
    let bdims = [0, 1, 2].map(|a| hi[a] - lo[a]);
    let mut ex_box = vec![0f32; bdims[0] * bdims[1] * bdims[2]];
    for k in 0..bdims[2] {
        for j in 0..bdims[1] {
            let src = lo[0] + nx * (lo[1] + j + ny * (lo[2] + k));
            let dst = bdims[0] * (j + bdims[1] * k);
            ex_box[dst..dst + bdims[0]].copy_from_slice(&excess[src..src + bdims[0]]);
        }
    }
    drop(excess);
    gaussian_blur(&mut ex_box, bdims, sigma);
    for k in 0..bdims[2] {
        for j in 0..bdims[1] {
            let dst = lo[0] + nx * (lo[1] + j + ny * (lo[2] + k));
            let src = bdims[0] * (j + bdims[1] * k);
            for (b, e) in base[dst..dst + bdims[0]].iter_mut().zip(&ex_box[src..src + bdims[0]]) {
                *b += *e;
            }
        }
    }
}

/// Blurs the heart along `m` (mm): the mean of 9 samples over `[−m/2, m/2]`, blended in
/// over the epicardial envelope.
fn motion_blur(img: &mut Volume<f32>, anatomy: &Anatomy, m: [f64; 3]) {
    let src = img.clone();
    let [nx, ny, _] = img.dims;
    let plane = nx * ny;
    let inv = src.affine().inverse().expect("invertible");
    let mv = inv.apply_vector(m);
    img.data.par_chunks_mut(plane).enumerate().for_each(|(k, out)| {
        for j in 0..ny {
            for i in 0..nx {
                let p = src.voxel_to_world([i as f64, j as f64, k as f64]);
                let w = crate::shape::smoothstep(-anatomy.envelope.sdf(p, 0.0) / 15.0);
                if w <= 0.0 {
                    continue;
                }
                let mut acc = 0.0;
                for s in 0..9 {
                    let t = s as f64 / 8.0 - 0.5;
                    let v = [i as f64 + t * mv[0], j as f64 + t * mv[1], k as f64 + t * mv[2]];
                    acc += src.sample_voxel_trilinear(v, src.get(i, j, k) as f64);
                }
                let n = i + nx * j;
                out[n] = ((1.0 - w) * out[n] as f64 + w * acc / 9.0) as f32;
            }
        }
    });
}

/// Bright and dark streaks through dense nodules, in the axial planes they occupy.
fn add_streaks(img: &mut Volume<f32>, nodules: &[Nodule], frame: &Frame, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(7);
    let [nx, ny, nz] = img.dims;
    let spacing = img.spacing();
    for nod in nodules {
        if nod.hu < 800.0 || nod.size < 1.5 {
            continue;
        }
        let c = frame.to_world(nod.lobes[0].centre);
        let v = img.world_to_voxel(c);
        let n_lines = rng.gen_range(3..=6);
        let phi0: f64 = rng.gen_range(0.0..std::f64::consts::PI);
        let amp = (nod.hu - 600.0) * 0.1 * (nod.size / 4.0).min(2.0);
        let zr = 0.5 * nod.size / spacing[2] + 1.0;
        let width = 0.7;
        for line in 0..n_lines {
            let phi = phi0 + line as f64 * std::f64::consts::PI / n_lines as f64;
            let (dx, dy) = (phi.cos(), phi.sin());
            let sign = if line % 2 == 0 { 1.0 } else { -1.0 };
            let a = amp * sign * rng.gen_range(0.6..1.0);
            let k0 = (v[2] - zr).floor().max(0.0) as usize;
            let k1 = ((v[2] + zr).ceil() as usize).min(nz.saturating_sub(1));
            for k in k0..=k1 {
                let wz = (-((k as f64 - v[2]) / zr).powi(2) * 2.0).exp();
                for j in 0..ny {
                    for i in 0..nx {
                        let (px, py) = (i as f64 - v[0], j as f64 - v[1]);
                        let along = px * dx + py * dy;
                        let perp = -px * dy + py * dx;
                        let r = along.abs() * spacing[0];
                        if r < 0.5 * nod.size {
                            continue;
                        }
                        let w = (-(perp * perp) / (2.0 * width * width)).exp() * (-r / 45.0).exp();
                        if w > 1e-3 {
                            let n = img.index(i, j, k);
                            img.data[n] += (a * w * wz) as f32;
                        }
                    }
                }
            }
        }
    }
}

/// Adds Gaussian noise of σ `noise_sigma`, correlated in-plane over `noise_correlation`
/// voxels; one RNG stream per slice, so the result does not depend on the thread count.
fn add_noise(img: &mut Volume<f32>, imaging: &Imaging, seed: u64) {
    let [nx, ny, _] = img.dims;
    let plane = nx * ny;
    let s = imaging.noise_correlation;
    let rad = (3.0 * s).ceil() as i64;
    let kernel: Vec<f64> = (-rad..=rad).map(|x| (-(x as f64).powi(2) / (2.0 * s * s).max(1e-9)).exp()).collect();
    // each 1-D factor with unit L2 norm: the 2-D kernel has unit L2 norm and keeps σ
    let l2: f64 = kernel.iter().map(|w| w * w).sum::<f64>();
    let kernel: Vec<f64> = kernel.iter().map(|w| w / l2.sqrt()).collect();
    let sigma = imaging.noise_sigma;
    img.data.par_chunks_mut(plane).enumerate().for_each(|(k, out)| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1000 + k as u64);
        let mut white = vec![0f64; plane];
        let mut i = 0;
        while i < plane {
            let u1: f64 = rng.gen_range(f64::MIN_POSITIVE..1.0);
            let u2: f64 = rng.gen_range(0.0..1.0);
            let r = (-2.0 * u1.ln()).sqrt();
            white[i] = r * (2.0 * std::f64::consts::PI * u2).cos();
            if i + 1 < plane {
                white[i + 1] = r * (2.0 * std::f64::consts::PI * u2).sin();
            }
            i += 2;
        }
        // the periodic convolutions, each sum over the taps in their order from 0.0 (the
        // loops run tap by tap over whole rows, which the compiler vectorises)
        let mut tmp = vec![0f64; plane];
        let mut padded = vec![0f64; nx + 2 * rad as usize];
        for (row, dst) in white.chunks_exact(nx).zip(tmp.chunks_exact_mut(nx)) {
            for (x, v) in padded.iter_mut().enumerate() {
                *v = row[(x as i64 - rad).rem_euclid(nx as i64) as usize];
            }
            for (q, w) in kernel.iter().enumerate() {
                for (d, v) in dst.iter_mut().zip(&padded[q..q + nx]) {
                    *d += w * v;
                }
            }
        }
        let mut acc = vec![0f64; nx];
        for (j, dst) in out.chunks_exact_mut(nx).enumerate() {
            acc.fill(0.0);
            for (q, w) in kernel.iter().enumerate() {
                let y = (j as i64 + q as i64 - rad).rem_euclid(ny as i64) as usize;
                for (a, v) in acc.iter_mut().zip(&tmp[nx * y..nx * (y + 1)]) {
                    *a += w * v;
                }
            }
            for (d, a) in dst.iter_mut().zip(&acc) {
                *d += (sigma * a) as f32;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_blocks_give_the_voxels_of_per_voxel_sampling() {
        // a coarse and a fine grid, a wide and a tight field of view
        for (size, spacing, seed) in [(96, 1.25, 3), (112, 0.6, 8)] {
            let params = crate::PhantomParams { size, spacing, seed, ..Default::default() };
            let m = crate::generate_model(&params).unwrap();
            let input = |shortcuts| CtaInput {
                anatomy: &m.anatomy,
                imaging: &m.info.imaging,
                roi: &m.labels_fine,
                nodules: &m.nodules,
                frame: &m.frame,
                dims: m.dims,
                affine: m.affine,
                noise_seed: m.noise_seed,
                shortcuts,
            };
            let blocks = UniformBlocks::classify(&m.anatomy, m.dims, &m.affine, 0.5);
            let uniform = blocks.tissue.iter().filter(|t| t.is_some()).count();
            assert!(uniform * 20 > blocks.tissue.len(), "{uniform} of {} blocks uniform", blocks.tissue.len());
            let (a, b) = (synthesize(&input(true)), synthesize(&input(false)));
            assert!(a.data == b.data, "{size} voxels at {spacing} mm");
        }
    }

    #[test]
    fn blur_keeps_the_mean_and_spreads_a_spike() {
        let dims = [9, 9, 9];
        let mut d = vec![0f32; 729];
        d[4 + 9 * (4 + 9 * 4)] = 27.0;
        gaussian_blur(&mut d, dims, [1.0; 3]);
        let sum: f32 = d.iter().sum();
        assert!((sum - 27.0).abs() < 1e-3, "{sum}");
        assert!(d[4 + 9 * (4 + 9 * 4)] < 2.0 && d[3 + 9 * (4 + 9 * 4)] > 0.5);
    }

    #[test]
    fn noise_has_the_requested_sigma_and_is_deterministic() {
        let affine = Affine::scaling([1.0; 3]);
        let imaging = Imaging {
            blur_sigma: 0.6,
            bloom_sigma: 0.4,
            noise_sigma: 25.0,
            noise_correlation: 0.6,
            streaks: false,
            motion: false,
            motion_vector: [0.0; 3],
            stent: None,
        };
        let mut a = Volume::filled([64, 64, 8], affine, 0f32);
        add_noise(&mut a, &imaging, 42);
        let n = a.data.len() as f64;
        let mean = a.data.iter().map(|&v| v as f64).sum::<f64>() / n;
        let sd = (a.data.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!((sd - 25.0).abs() < 1.5, "σ = {sd}");
        let mut b = Volume::filled([64, 64, 8], affine, 0f32);
        add_noise(&mut b, &imaging, 42);
        assert_eq!(a.data, b.data);
    }
}
