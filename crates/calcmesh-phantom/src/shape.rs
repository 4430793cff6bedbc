//! The parametric aortic root: radius profile, sinus lobes, leaflet attachment curve and
//! the rigid frame that places the root in the world.
//!
//! Local frame: the root axis is `+z` (towards the ascending aorta), the origin is the
//! centre of the annulus (the virtual basal ring through the three nadirs), `θ` is
//! measured from the local `+x` axis. The LV outflow tract is at `z < 0`.
//!
//! ```text
//!   z_top ─┐                  ┌─   ascending aorta  (radius r_asc)
//!   z_stj ─┤\                /├─   sinotubular junction (r_stj)
//!          │ )  sinus lobe  ( │     three lobes, max bulge at mid height
//!   0     ─┤/  nadir  ...    \├─   annulus (r_ann, slightly elliptic)
//!   z_bot ─┘                  └─   LVOT (mesh starts here)
//! ```

use rand::Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// A rigid frame: `world = origin + x·axes[0] + y·axes[1] + z·axes[2]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// World position of the local origin, mm.
    pub origin: [f64; 3],
    /// World directions of the local x, y, z axes (orthonormal, right-handed).
    pub axes: [[f64; 3]; 3],
}

impl Frame {
    /// Local → world.
    #[inline]
    pub fn to_world(&self, p: [f64; 3]) -> [f64; 3] {
        let a = &self.axes;
        [0, 1, 2].map(|r| self.origin[r] + p[0] * a[0][r] + p[1] * a[1][r] + p[2] * a[2][r])
    }

    /// World → local.
    #[inline]
    pub fn to_local(&self, p: [f64; 3]) -> [f64; 3] {
        let d = [p[0] - self.origin[0], p[1] - self.origin[1], p[2] - self.origin[2]];
        self.axes.map(|a| a[0] * d[0] + a[1] * d[1] + a[2] * d[2])
    }

    /// Local direction → world direction.
    #[inline]
    pub fn dir_to_world(&self, v: [f64; 3]) -> [f64; 3] {
        let a = &self.axes;
        [0, 1, 2].map(|r| v[0] * a[0][r] + v[1] * a[1][r] + v[2] * a[2][r])
    }
}

/// Every drawn dimension of the aortic root, in the local frame (mm, radians).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RootShape {
    /// Annulus radius (mean), mm; the issue's diameter range 19–27 mm.
    pub r_ann: f64,
    /// Annulus ellipticity: radius × (1 + e·cos 2(θ − phase)).
    pub ellipticity: f64,
    /// Phase of the ellipticity, rad.
    pub ellipticity_phase: f64,
    /// Sinotubular-junction radius, mm.
    pub r_stj: f64,
    /// Ascending-aorta radius, mm.
    pub r_asc: f64,
    /// Height of the STJ above the annulus, mm.
    pub z_stj: f64,
    /// Height where the meshed wall ends, mm.
    pub z_top: f64,
    /// Height where the meshed wall starts (LVOT, negative), mm.
    pub z_bot: f64,
    /// Maximal outward bulge of the sinuses beyond the annulus–STJ blend, mm.
    pub sinus_bulge: f64,
    /// Per-sinus scale of the bulge (asymmetry), sinus `k` lies behind leaflet `k`.
    pub sinus_scale: [f64; 3],
    /// Commissure angles, rad, increasing; leaflet `k` spans `[c[k], c[k+1]]`
    /// (`c[3] = c[0] + 2π`).
    pub commissure_theta: [f64; 3],
    /// Commissure heights, mm.
    pub commissure_z: [f64; 3],
    /// Nadir height of each leaflet's attachment, mm.
    pub nadir_z: [f64; 3],
    /// Wall thickness, mm (issue: 1.5–2.5).
    pub wall_thickness: f64,
    /// Leaflet thickness, mm (issue: 0.6–1.5).
    pub leaflet_thickness: f64,
    /// Coaptation gap between neighbouring closed leaflets, mm.
    pub coaptation_gap: f64,
    /// Height of the coaptation zone below the free edge of a closed leaflet, mm.
    pub coaptation_height: f64,
    /// Height of the free edge at the valve centre above the nadirs, as a fraction of
    /// the commissure height.
    pub free_edge_centre_fraction: f64,
    /// Downward sag of the leaflet belly where it leaves the wall (closed), rad.
    pub belly_sag: f64,
    /// Opening of the leaflets: 0 closed (diastole), 1 partly open (the heart mesh scales
    /// it by its `OPEN_REACH`: the free edge moves at most half-way to the sinus wall).
    pub open_fraction: f64,
    /// LV myocardium below the LVOT: length of the meshed segment, mm.
    pub lv_length: f64,
    /// Outward flare of the LV ring's inner surface at its bottom, mm.
    pub lv_flare: f64,
    /// Myocardium thickness at the bottom of the LV ring, mm.
    pub lv_thickness: f64,
}

/// Transition of the attachment curve from its quadratic bottom to its straight sides
/// (fraction of the half-width).
const ATTACH_KNEE: f64 = 0.55;

/// `3t² − 2t³` clamped to [0, 1].
#[inline]
pub fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// U-shaped attachment profile on `x ∈ [0, 1]`: quadratic bottom, straight sides,
/// `f(0) = 0`, `f'(0) = 0`, `f(1) = 1`, C¹; maximal slope `1 / (1 − knee/2)`.
#[inline]
fn attach_profile(x: f64) -> f64 {
    let c = ATTACH_KNEE;
    let x = x.clamp(0.0, 1.0);
    if x < c {
        x * x / (2.0 * c * (1.0 - c / 2.0))
    } else {
        (x - c / 2.0) / (1.0 - c / 2.0)
    }
}

impl RootShape {
    /// Draws a root inside the physiological ranges of the phantom issue.
    pub fn draw(rng: &mut impl Rng, open_fraction: f64) -> RootShape {
        let r_ann = rng.gen_range(9.5..13.5);
        let r_stj = r_ann * rng.gen_range(1.05..1.2);
        let r_asc = r_stj * rng.gen_range(1.0..1.1);
        let z_stj = r_ann * rng.gen_range(1.45..1.7);
        let theta0 = rng.gen_range(-0.3..0.3);
        let mut commissure_theta = [0.0; 3];
        for (k, c) in commissure_theta.iter_mut().enumerate() {
            *c = theta0 + k as f64 * 2.0 * PI / 3.0 + rng.gen_range(-0.07..0.07);
        }
        let h_com = rng.gen_range(0.84..0.92);
        let commissure_z = [0; 3].map(|_| z_stj * (h_com + rng.gen_range(-0.03..0.03)));
        let nadir_z = [0; 3].map(|_| rng.gen_range(-0.4..0.4));
        RootShape {
            r_ann,
            ellipticity: rng.gen_range(0.02..0.07),
            ellipticity_phase: rng.gen_range(0.0..PI),
            r_stj,
            r_asc,
            z_stj,
            z_top: z_stj + rng.gen_range(12.0..16.0),
            z_bot: -rng.gen_range(4.5..6.5),
            sinus_bulge: r_ann * rng.gen_range(0.28..0.42),
            sinus_scale: [0; 3].map(|_| rng.gen_range(0.85..1.15)),
            commissure_theta,
            commissure_z,
            nadir_z,
            wall_thickness: rng.gen_range(1.5..2.5),
            leaflet_thickness: rng.gen_range(0.6..1.5),
            coaptation_gap: rng.gen_range(0.3..1.0),
            coaptation_height: rng.gen_range(2.0..4.0),
            free_edge_centre_fraction: rng.gen_range(0.5..0.62),
            belly_sag: rng.gen_range(0.12..0.35),
            open_fraction: open_fraction.clamp(0.0, 1.0),
            lv_length: rng.gen_range(8.0..12.0),
            lv_flare: rng.gen_range(2.5..5.0),
            lv_thickness: rng.gen_range(7.0..10.0),
        }
    }

    /// Commissure angle `k` (any integer; wraps with +2π per turn).
    pub fn commissure(&self, k: usize) -> f64 {
        self.commissure_theta[k % 3] + (k / 3) as f64 * 2.0 * PI
    }

    /// Angular span of leaflet `k`, rad.
    pub fn span(&self, k: usize) -> f64 {
        self.commissure(k + 1) - self.commissure(k)
    }

    /// `(leaflet k, φ ∈ [−1, 1])` of an angle: φ = −1 at commissure k, +1 at k+1.
    pub fn leaflet_of(&self, theta: f64) -> (usize, f64) {
        let c0 = self.commissure_theta[0];
        let t = c0 + (theta - c0).rem_euclid(2.0 * PI);
        for k in 0..3 {
            let (a, b) = (self.commissure(k), self.commissure(k + 1));
            if t >= a && t <= b {
                return (k, 2.0 * (t - a) / (b - a) - 1.0);
            }
        }
        (2, 1.0)
    }

    /// Inner (luminal) radius of the wall at `(θ, z)`, mm.
    pub fn r_inner(&self, theta: f64, z: f64) -> f64 {
        let ell = self.r_ann * self.ellipticity * (2.0 * (theta - self.ellipticity_phase)).cos();
        if z <= 0.0 {
            return self.r_ann + ell;
        }
        if z >= self.z_stj {
            let flare = smoothstep((z - self.z_stj) / 12.0);
            return self.r_stj + (self.r_asc - self.r_stj) * flare;
        }
        let zeta = z / self.z_stj;
        let s = smoothstep(zeta);
        let (k, phi) = self.leaflet_of(theta);
        let lobe = self.sinus_scale[k] * (0.5 * PI * phi).cos().powi(2);
        let bump = (PI * zeta).sin().powi(2);
        self.r_ann + ell * (1.0 - s) + (self.r_stj - self.r_ann) * s + self.sinus_bulge * lobe * bump
    }

    /// Partial derivatives `(∂R/∂θ, ∂R/∂z)` of [`RootShape::r_inner`] (central differences).
    pub fn r_inner_grad(&self, theta: f64, z: f64) -> (f64, f64) {
        let h = 1e-5;
        let dt = (self.r_inner(theta + h, z) - self.r_inner(theta - h, z)) / (2.0 * h);
        let dz = (self.r_inner(theta, z + h) - self.r_inner(theta, z - h)) / (2.0 * h);
        (dt, dz)
    }

    /// Point on the inner wall surface, local coordinates.
    pub fn inner_point(&self, theta: f64, z: f64) -> [f64; 3] {
        let r = self.r_inner(theta, z);
        [r * theta.cos(), r * theta.sin(), z]
    }

    /// Unit normal of the inner wall surface pointing into the wall (away from the lumen).
    pub fn inner_normal(&self, theta: f64, z: f64) -> [f64; 3] {
        let r = self.r_inner(theta, z);
        let (dt, dz) = self.r_inner_grad(theta, z);
        // gradient of f = ρ − R(θ, z) in cylindrical coordinates: e_ρ − (R_θ/ρ) e_θ − R_z e_z
        let (c, s) = (theta.cos(), theta.sin());
        let g_t = -dt / r;
        let n = [c - g_t * s, s + g_t * c, -dz];
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        n.map(|x| x / l)
    }

    /// Height of the leaflet attachment line at angle `θ`, mm: the U-shaped curve
    /// commissure → nadir → commissure.
    pub fn attachment_z(&self, theta: f64) -> f64 {
        let (k, phi) = self.leaflet_of(theta);
        let zn = self.nadir_z[k];
        let zc = if phi < 0.0 { self.commissure_z[k] } else { self.commissure_z[(k + 1) % 3] };
        zn + (zc - zn) * attach_profile(phi.abs())
    }

    /// Slope of the attachment line along the wall, |dz/ds| (s = arc length at the wall),
    /// the larger one-sided value at a kink.
    pub fn attachment_slope(&self, theta: f64) -> f64 {
        let h = 1e-5;
        let z = self.attachment_z(theta);
        let r = self.r_inner(theta, z);
        let up = (self.attachment_z(theta + h) - z) / h;
        let dn = (z - self.attachment_z(theta - h)) / h;
        up.abs().max(dn.abs()) / r
    }

    /// Vertical extent of the attachment strip at `θ`: `t·√(1 + s²)`, so that the strip's
    /// width measured across the (sloped) attachment line is the leaflet thickness.
    pub fn attachment_strip(&self, theta: f64) -> f64 {
        let s = self.attachment_slope(theta);
        self.leaflet_thickness * (1.0 + s * s).sqrt()
    }

    /// Inner radius of the LV ring below the LVOT at `(θ, z)`, `z ≤ z_bot`.
    pub fn lv_r_inner(&self, theta: f64, z: f64) -> f64 {
        let zeta = ((self.z_bot - z) / self.lv_length).clamp(0.0, 1.0);
        self.r_inner(theta, self.z_bot) + self.lv_flare * zeta * zeta
    }

    /// Myocardium thickness of the LV ring at height `z ≤ z_bot`.
    pub fn lv_wall(&self, z: f64) -> f64 {
        let zeta = ((self.z_bot - z) / self.lv_length).clamp(0.0, 1.0);
        self.wall_thickness + (self.lv_thickness - self.wall_thickness) * smoothstep(zeta)
    }

    /// Lowest height of the LV ring.
    pub fn z_lv_bot(&self) -> f64 {
        self.z_bot - self.lv_length
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn attachment_runs_from_nadir_to_commissure() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let s = RootShape::draw(&mut rng, 0.0);
        for k in 0..3 {
            let c = s.commissure(k);
            assert!((s.attachment_z(c + 1e-9) - s.commissure_z[k]).abs() < 1e-6);
            let mid = c + s.span(k) / 2.0;
            assert!((s.attachment_z(mid) - s.nadir_z[k]).abs() < 1e-9);
        }
    }

    #[test]
    fn radius_profile_is_continuous_and_bulges_at_the_sinus() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let s = RootShape::draw(&mut rng, 0.0);
        for &z in &[0.0, s.z_stj] {
            for i in 0..36 {
                let t = i as f64 * 0.17;
                assert!((s.r_inner(t, z - 1e-7) - s.r_inner(t, z + 1e-7)).abs() < 1e-5);
            }
        }
        let mid = s.commissure(0) + s.span(0) / 2.0;
        let at_sinus = s.r_inner(mid, 0.5 * s.z_stj);
        let at_comm = s.r_inner(s.commissure(0), 0.5 * s.z_stj);
        assert!(at_sinus > at_comm + 0.2 * s.r_ann, "{at_sinus} vs {at_comm}");
    }

    #[test]
    fn inner_normal_is_perpendicular_to_the_surface_and_points_outward() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let s = RootShape::draw(&mut rng, 0.0);
        for &(t, z) in &[(0.4, 6.0), (1.9, 11.0), (3.3, -2.0), (5.0, 17.0)] {
            let n = s.inner_normal(t, z);
            let h = 1e-5;
            let d = |a: [f64; 3], b: [f64; 3]| [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let tz = d(s.inner_point(t, z - h), s.inner_point(t, z + h));
            let tt = d(s.inner_point(t - h, z), s.inner_point(t + h, z));
            let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
            assert!(dot(n, tz).abs() < 1e-6 * (dot(tz, tz).sqrt() / h));
            assert!(dot(n, tt).abs() < 1e-6 * (dot(tt, tt).sqrt() / h));
            assert!(n[0] * t.cos() + n[1] * t.sin() > 0.5);
        }
    }
}
