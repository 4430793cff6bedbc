//! Calcification nodules: unions of randomly oriented ellipsoids and smooth blobs, placed
//! where calcific aortic stenosis puts them.
//!
//! Every nodule is anchored at a point of the tissue surface with the outward normal `n`
//! (into the lumen or the aortic side of a leaflet). Its main lobe's centre sits at
//! `anchor + n·(a_n − p)`, where `a_n` is the lobe's extent along `n` and `p > 0` the
//! depth it presses into the tissue, so the nodule touches the tissue; the truth is the
//! nodule minus the tissue, so it never sits inside the leaflet core.

use crate::heart::HeartLayout;
use crate::shape::RootShape;
use calcmesh_mesh::vec3::cross;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Where a nodule sits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Site {
    /// Aortic side of a leaflet near its base (close to the annulus).
    LeafletBase,
    /// On the attachment line, bridging the leaflet and the wall.
    Attachment,
    /// Aortic side of the leaflet belly.
    Belly,
    /// Near the free edge, in the coaptation region.
    Coaptation,
    /// At a commissure, touching the wall and both leaflet ends.
    Commissure,
    /// Annular plaque on the wall just above or below the attachment near a nadir.
    Annular,
    /// Plaque on the sinus or STJ wall.
    WallPlaque,
}

/// Shape of one lobe of a nodule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LobeShape {
    /// An ellipsoid with semi-axes along the columns of `rotation`.
    Ellipsoid {
        /// Semi-axes, mm.
        semi: [f64; 3],
        /// Columns: the axis directions (local frame).
        rotation: [[f64; 3]; 3],
    },
    /// A sphere of radius `radius` whose surface is modulated by a few smooth waves:
    /// `r(d) = radius·(1 + Σ a_m cos(f_m (d·w_m) + φ_m))`.
    Blob {
        /// Mean radius, mm.
        radius: f64,
        /// `(a_m, f_m, φ_m, w_m)` per wave.
        waves: Vec<(f64, f64, f64, [f64; 3])>,
    },
}

/// One lobe: a shape at a centre (local frame of the root).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lobe {
    /// Centre, mm, local frame.
    pub centre: [f64; 3],
    /// The shape.
    pub shape: LobeShape,
}

impl Lobe {
    /// Approximate signed distance, positive inside, mm.
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        let d = [p[0] - self.centre[0], p[1] - self.centre[1], p[2] - self.centre[2]];
        match &self.shape {
            LobeShape::Ellipsoid { semi, rotation } => {
                let mut q2 = 0.0;
                for a in 0..3 {
                    let x = (rotation[0][a] * d[0] + rotation[1][a] * d[1] + rotation[2][a] * d[2]) / semi[a];
                    q2 += x * x;
                }
                let m = semi[0].min(semi[1]).min(semi[2]);
                (1.0 - q2.sqrt()) * m
            }
            LobeShape::Blob { radius, waves } => {
                let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let u = if l > 0.0 { [d[0] / l, d[1] / l, d[2] / l] } else { [0.0, 0.0, 1.0] };
                let mut r = 1.0;
                for (a, f, ph, w) in waves {
                    r += a * (f * (u[0] * w[0] + u[1] * w[1] + u[2] * w[2]) + ph).cos();
                }
                radius * r - l
            }
        }
    }

    /// Half extents of an axis-aligned box around the lobe (local frame), mm.
    pub fn half_extent(&self) -> [f64; 3] {
        match &self.shape {
            LobeShape::Ellipsoid { semi, rotation } => {
                [0, 1, 2].map(|r| (0..3).map(|a| (semi[a] * rotation[r][a]).powi(2)).sum::<f64>().sqrt())
            }
            LobeShape::Blob { radius, waves } => {
                let amp: f64 = waves.iter().map(|w| w.0.abs()).sum();
                [radius * (1.0 + amp); 3]
            }
        }
    }

    /// Extent of the lobe along the unit direction `n`, mm.
    pub fn extent_along(&self, n: [f64; 3]) -> f64 {
        match &self.shape {
            LobeShape::Ellipsoid { semi, rotation } => (0..3)
                .map(|a| (semi[a] * (rotation[0][a] * n[0] + rotation[1][a] * n[1] + rotation[2][a] * n[2])).powi(2))
                .sum::<f64>()
                .sqrt(),
            LobeShape::Blob { radius, waves } => {
                let mut r = 1.0;
                for (a, f, ph, w) in waves {
                    r += a * (f * (n[0] * w[0] + n[1] * w[1] + n[2] * w[2]) + ph).cos();
                }
                radius * r
            }
        }
    }
}

/// One calcification nodule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Nodule {
    /// Where it sits.
    pub site: Site,
    /// The leaflet it was placed on (0-based), if any.
    pub leaflet: Option<usize>,
    /// Anchor on the tissue surface, local frame, mm.
    pub anchor: [f64; 3],
    /// Outward surface normal at the anchor, local frame.
    pub normal: [f64; 3],
    /// Largest diameter drawn, mm.
    pub size: f64,
    /// Depth the main lobe presses into the tissue, mm.
    pub penetration: f64,
    /// Density in the CTA, HU.
    pub hu: f64,
    /// The lobes (smooth union).
    pub lobes: Vec<Lobe>,
    /// Smoothing radius of the union, mm.
    pub blend: f64,
}

/// Polynomial smooth maximum.
#[inline]
fn smax(a: f64, b: f64, k: f64) -> f64 {
    if k <= 0.0 {
        return a.max(b);
    }
    let h = (0.5 + 0.5 * (a - b) / k).clamp(0.0, 1.0);
    b + (a - b) * h + k * h * (1.0 - h)
}

impl Nodule {
    /// Approximate signed distance, positive inside (local frame), mm.
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        let mut v = f64::NEG_INFINITY;
        for l in &self.lobes {
            let s = l.sdf(p);
            v = if v == f64::NEG_INFINITY { s } else { smax(v, s, self.blend) };
        }
        v
    }

    /// Axis-aligned box `(min, max)` around the nodule, local frame.
    pub fn bbox(&self) -> ([f64; 3], [f64; 3]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for l in &self.lobes {
            let e = l.half_extent();
            for a in 0..3 {
                lo[a] = lo[a].min(l.centre[a] - e[a] - self.blend);
                hi[a] = hi[a].max(l.centre[a] + e[a] + self.blend);
            }
        }
        (lo, hi)
    }
}

/// Count and size ranges of a preset (see [`crate::Preset`]).
#[derive(Clone, Copy, Debug)]
pub(crate) struct PresetRule {
    pub count: (usize, usize),
    pub size: (f64, f64),
    /// Relative weights of the sites, in [`SITES`] order.
    pub weights: [f64; 7],
}

/// All sites, in the order of [`PresetRule::weights`].
pub(crate) const SITES: [Site; 7] = [
    Site::LeafletBase,
    Site::Attachment,
    Site::Belly,
    Site::Coaptation,
    Site::Commissure,
    Site::Annular,
    Site::WallPlaque,
];

fn unit_random(rng: &mut impl Rng) -> [f64; 3] {
    let z: f64 = rng.gen_range(-1.0..1.0);
    let t: f64 = rng.gen_range(0.0..2.0 * PI);
    let r = (1.0 - z * z).sqrt();
    [r * t.cos(), r * t.sin(), z]
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let l = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    a.map(|x| x / l)
}
fn axpy(p: [f64; 3], s: f64, d: [f64; 3]) -> [f64; 3] {
    [p[0] + s * d[0], p[1] + s * d[1], p[2] + s * d[2]]
}

/// A random rotation whose third column is `n` when `align` is given, else random.
fn rotation(rng: &mut impl Rng, align: Option<[f64; 3]>) -> [[f64; 3]; 3] {
    let c = align.unwrap_or_else(|| unit_random(rng));
    let mut a = unit_random(rng);
    while cross(a, c).iter().map(|x| x * x).sum::<f64>() < 1e-3 {
        a = unit_random(rng);
    }
    let b = normalize(cross(c, a));
    let a = cross(b, c);
    // columns a, b, c
    [[a[0], b[0], c[0]], [a[1], b[1], c[1]], [a[2], b[2], c[2]]]
}

/// A point and aortic-side normal on the top surface of leaflet `k` at fractional
/// `(u, v) ∈ [0,1]²`, bilinear in the node grid (local frame).
pub(crate) fn leaflet_top_point(layout: &HeartLayout, k: usize, u: f64, v: f64) -> ([f64; 3], [f64; 3]) {
    let g = &layout.leaflets[k];
    let x = (u * g.nu as f64).clamp(0.0, g.nu as f64 - 1e-9);
    let y = (v * g.nv as f64).clamp(0.0, g.nv as f64 - 1e-9);
    let (j, kk) = (x.floor() as usize, y.floor() as usize);
    let (fx, fy) = (x - j as f64, y - kk as f64);
    let normals = &layout.leaflet_top_normals[k];
    let mut p = [0.0; 3];
    let mut n = [0.0; 3];
    for (dj, dk, w) in
        [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)]
    {
        let q = layout.local_nodes[g.node(j + dj, kk + dk, g.nt) as usize];
        let m = normals[(kk + dk) * (g.nu + 1) + j + dj];
        p = axpy(p, w, q);
        n = axpy(n, w, m);
    }
    (p, normalize(n))
}

/// Draws one nodule at `site` (local frame). `hu_range` is the CTA density range.
pub(crate) fn draw_nodule(
    rng: &mut impl Rng,
    site: Site,
    size: f64,
    shape: &RootShape,
    layout: &HeartLayout,
    hu_range: (f64, f64),
) -> Nodule {
    let t_leaf = shape.leaflet_thickness;
    let t_wall = shape.wall_thickness;
    let k = rng.gen_range(0..3usize);
    let (anchor, normal, leaflet, max_pen, flat) = match site {
        Site::LeafletBase | Site::Belly | Site::Coaptation => {
            let (u, v) = match site {
                Site::LeafletBase => (rng.gen_range(0.15..0.85), rng.gen_range(0.08..0.3)),
                Site::Belly => (rng.gen_range(0.2..0.8), rng.gen_range(0.35..0.7)),
                _ => (rng.gen_range(0.25..0.75), rng.gen_range(0.8..0.95)),
            };
            let (p, n) = leaflet_top_point(layout, k, u, v);
            (p, n, Some(k), 0.7 * t_leaf, false)
        }
        Site::Attachment => {
            let g = &layout.leaflets[k];
            let j = rng.gen_range(1..g.nu);
            let p = layout.local_nodes[g.node(j, 0, g.nt) as usize];
            let nl = layout.leaflet_top_normals[k][j];
            let t = layout.theta[g.first_column + j];
            let nw = shape.inner_normal(t, p[2]).map(|x| -x);
            (p, normalize([nl[0] + nw[0], nl[1] + nw[1], nl[2] + nw[2]]), Some(k), 0.6 * t_leaf, false)
        }
        Site::Commissure => {
            let t = shape.commissure(k);
            let z = shape.attachment_z(t + 1e-9) - rng.gen_range(0.5..2.5);
            let p = shape.inner_point(t, z);
            (p, shape.inner_normal(t, z).map(|x| -x), None, 0.6 * t_wall, false)
        }
        Site::Annular | Site::WallPlaque => {
            let (t, z) = if site == Site::Annular {
                let t = shape.commissure(k) + shape.span(k) * rng.gen_range(0.3..0.7);
                let a = shape.attachment_z(t);
                let z = if rng.gen_bool(0.5) {
                    a + shape.attachment_strip(t) + rng.gen_range(0.5..2.5)
                } else {
                    (a - rng.gen_range(0.7..3.0)).max(shape.z_bot + 1.0)
                };
                (t, z)
            } else {
                let t = shape.commissure(k) + shape.span(k) * rng.gen_range(0.25..0.75);
                let z = rng.gen_range(0.45..1.1) * shape.z_stj;
                (t, z.max(shape.attachment_z(t) + shape.attachment_strip(t) + 1.0))
            };
            let p = shape.inner_point(t, z);
            (p, shape.inner_normal(t, z).map(|x| -x), None, 0.6 * t_wall, true)
        }
    };
    // main lobe
    let semi_major = 0.5 * size;
    let use_blob = rng.gen_bool(0.35);
    let main = if use_blob {
        let n_waves = rng.gen_range(2..=4);
        let waves = (0..n_waves)
            .map(|_| {
                (rng.gen_range(0.04..0.12), rng.gen_range(1.5..3.5), rng.gen_range(0.0..2.0 * PI), unit_random(rng))
            })
            .collect();
        let radius = semi_major * if flat { 0.6 } else { rng.gen_range(0.65..0.9) };
        LobeShape::Blob { radius, waves }
    } else {
        let b = semi_major * rng.gen_range(0.6..0.95);
        let c = semi_major * if flat { rng.gen_range(0.3..0.5) } else { rng.gen_range(0.45..0.8) };
        let rot = if flat { rotation(rng, Some(normal)) } else { rotation(rng, None) };
        LobeShape::Ellipsoid { semi: [semi_major, b, c.max(0.2)], rotation: rot }
    };
    let mut lobe = Lobe { centre: anchor, shape: main };
    let a_n = lobe.extent_along(normal);
    let pen = (rng.gen_range(0.25..0.6) * a_n).clamp(0.12_f64.min(0.5 * a_n), max_pen.max(0.12));
    lobe.centre = axpy(anchor, a_n - pen, normal);
    let mut lobes = vec![lobe];
    // satellites along the surface
    let n_extra = if size > 1.5 { rng.gen_range(0..=3usize) } else { 0 };
    for _ in 0..n_extra {
        let t = normalize(cross(normal, unit_random(rng)));
        let dist = semi_major * rng.gen_range(0.4..0.9);
        let s = semi_major * rng.gen_range(0.35..0.7);
        let shape = LobeShape::Ellipsoid {
            semi: [s, s * rng.gen_range(0.6..1.0), s * rng.gen_range(0.5..0.9)],
            rotation: rotation(rng, None),
        };
        let mut l = Lobe { centre: anchor, shape };
        let e = l.extent_along(normal);
        let base = axpy(anchor, dist, t);
        l.centre = axpy(base, e - pen.min(0.6 * e), normal);
        lobes.push(l);
    }
    let hu = rng.gen_range(hu_range.0..hu_range.1);
    Nodule { site, leaflet, anchor, normal, size, penetration: pen, hu, lobes, blend: 0.15 * semi_major }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipsoid_sdf_is_positive_inside_and_zero_on_the_surface() {
        let l = Lobe {
            centre: [1.0, 2.0, 3.0],
            shape: LobeShape::Ellipsoid {
                semi: [2.0, 1.0, 0.5],
                rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            },
        };
        assert!(l.sdf([1.0, 2.0, 3.0]) > 0.0);
        assert!(l.sdf([3.0, 2.0, 3.0]).abs() < 1e-12);
        assert!(l.sdf([1.0, 2.0, 3.6]) < 0.0);
        assert_eq!(l.extent_along([0.0, 0.0, 1.0]), 0.5);
        assert_eq!(l.half_extent(), [2.0, 1.0, 0.5]);
    }

    #[test]
    fn smooth_union_contains_both_lobes() {
        for (a, b) in [(0.3, -0.2), (-1.0, 0.5), (0.1, 0.1)] {
            assert!(smax(a, b, 0.2) >= a.max(b));
        }
    }
}
