//! A small hand-made aortic root for the segmentation tests: a hexahedral tube (wall,
//! element set `AORTA`), three flat leaflet sectors across the lumen (`LEAFLET1..3`),
//! and an LV ring below (`LV`), plus helpers to draw masks and a synthetic CTA on an
//! image grid. The z axis is the aortic axis; the leaflets' aortic side faces +z.
#![allow(dead_code)]

use calcmesh_mesh::{Affine, CellKind, NamedSet, Volume, VolumeMesh};

/// Geometry of the test root (mm).
pub const R_IN: f64 = 10.0;
/// Outer wall radius.
pub const R_OUT: f64 = 12.0;
/// Wall z range.
pub const Z_WALL: (f64, f64) = (-15.0, 15.0);
/// Leaflet plates: z range (the aortic side is z = 0.8).
pub const Z_LEAFLET: (f64, f64) = (-0.4, 0.8);
/// Inner radius of the leaflet plates (a small central orifice).
pub const R_LEAFLET_MIN: f64 = 0.8;
/// Angular gap between neighbouring leaflets, degrees (at each commissure).
pub const GAP_DEG: f64 = 2.0;

/// Image grid: 56³ voxels of 1.25 mm, centred on the root (voxel centres at
/// ±0.625 + 1.25·n mm).
pub fn grid() -> ([usize; 3], Affine) {
    let n = 56;
    let s = 1.25;
    let o = -(n as f64 - 1.0) * s / 2.0;
    ([n; 3], Affine::from_parts([[s, 0.0, 0.0], [0.0, s, 0.0], [0.0, 0.0, s]], [o, o, o]))
}

struct Builder {
    mesh: VolumeMesh,
    next_cell: u64,
}

impl Builder {
    /// A structured block of hexes over (r, θ, z) parameters mapped to the world by
    /// cylindrical coordinates; θ periodic when `periodic`.
    fn block(&mut self, set: &str, r: (f64, f64, usize), th: (f64, f64, usize), z: (f64, f64, usize), periodic: bool) {
        let part = self.mesh.part_index(set);
        let (nr, nt, nz) = (r.2, th.2, z.2);
        let nt_nodes = if periodic { nt } else { nt + 1 };
        let base = self.mesh.num_nodes() as u32;
        for k in 0..=nz {
            for t in 0..nt_nodes {
                for i in 0..=nr {
                    let rr = r.0 + (r.1 - r.0) * i as f64 / nr as f64;
                    let tt = th.0 + (th.1 - th.0) * t as f64 / nt as f64;
                    let zz = z.0 + (z.1 - z.0) * k as f64 / nz as f64;
                    let id = self.mesh.num_nodes() as u64 + 1;
                    self.mesh.push_node(id, [rr * tt.cos(), rr * tt.sin(), zz]);
                }
            }
        }
        let node = |i: usize, t: usize, k: usize| base + (i + (nr + 1) * ((t % nt_nodes) + nt_nodes * k)) as u32;
        let mut members = Vec::new();
        for k in 0..nz {
            for t in 0..nt {
                for i in 0..nr {
                    let c = [
                        node(i, t, k),
                        node(i + 1, t, k),
                        node(i + 1, t + 1, k),
                        node(i, t + 1, k),
                        node(i, t, k + 1),
                        node(i + 1, t, k + 1),
                        node(i + 1, t + 1, k + 1),
                        node(i, t + 1, k + 1),
                    ];
                    let id = self.next_cell;
                    self.next_cell += 1;
                    members.push(self.mesh.push_cell(CellKind::Hex8, id, &c, part));
                }
            }
        }
        self.mesh.element_sets.push(NamedSet { name: set.to_string(), members });
    }
}

/// The test heart: wall tube, three leaflet sectors, LV ring (when `lv`).
pub fn heart(lv: bool) -> VolumeMesh {
    let mut b = Builder { mesh: VolumeMesh::new(), next_cell: 1 };
    let tau = std::f64::consts::TAU;
    b.block("AORTA", (R_IN, R_OUT, 2), (0.0, tau, 72), (Z_WALL.0, Z_WALL.1, 24), true);
    let gap = GAP_DEG.to_radians() / 2.0;
    for l in 0..3 {
        let t0 = l as f64 * tau / 3.0 + gap;
        let t1 = (l + 1) as f64 * tau / 3.0 - gap;
        b.block(
            &format!("LEAFLET{}", l + 1),
            (R_LEAFLET_MIN, R_IN, 12),
            (t0, t1, 24),
            (Z_LEAFLET.0, Z_LEAFLET.1, 2),
            false,
        );
    }
    if lv {
        b.block("LV", (8.0, 13.0, 3), (0.0, tau, 48), (-20.0, Z_WALL.0, 3), true);
    }
    b.mesh.validate().expect("test heart is valid");
    b.mesh
}

/// Cylindrical point (r, θ degrees, z) in world mm.
pub fn cyl(r: f64, theta_deg: f64, z: f64) -> [f64; 3] {
    let t = theta_deg.to_radians();
    [r * t.cos(), r * t.sin(), z]
}

/// The voxel centre of the image grid nearest to `p`.
pub fn snap(p: [f64; 3]) -> [f64; 3] {
    p.map(|x| ((x - 0.625) / 1.25).round() * 1.25 + 0.625)
}

/// A mask on the image grid with the voxels whose centres lie within `radius` of `c`.
pub fn ball(dims: [usize; 3], affine: Affine, centres: &[([f64; 3], f64)]) -> Volume<u8> {
    Volume::from_fn(dims, affine, |i, j, k| {
        let p = affine.apply([i as f64, j as f64, k as f64]);
        centres.iter().any(|(c, r)| {
            let d2 = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2);
            d2 <= r * r
        }) as u8
    })
}

/// Inside the open lumen (inside the wall's inner radius and between its ends).
pub fn in_lumen(p: [f64; 3]) -> bool {
    (p[0] * p[0] + p[1] * p[1]).sqrt() < R_IN && p[2] > Z_WALL.0 && p[2] < Z_WALL.1
}

/// A synthetic CTA of the test root (HU): contrast blood `blood` in the lumen and the
/// LV cavity, tissue 80 in the wall, leaflets and LV, fat −60 around, calcification
/// `calc_hu` in the `calc` world balls, plus deterministic pseudo-noise of amplitude
/// `noise` HU. Values are sampled at the voxel centre (no partial volume).
pub fn cta(
    dims: [usize; 3],
    affine: Affine,
    blood: f32,
    calc: &[([f64; 3], f64)],
    calc_hu: f32,
    noise: f32,
) -> Volume<f32> {
    Volume::from_fn(dims, affine, |i, j, k| {
        let p = affine.apply([i as f64, j as f64, k as f64]);
        let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
        let mut hu = -60.0f32;
        if in_lumen(p) {
            hu = blood;
        }
        if (R_IN..=R_OUT).contains(&r) && (Z_WALL.0..=Z_WALL.1).contains(&p[2]) {
            hu = 80.0;
        }
        if (Z_LEAFLET.0..=Z_LEAFLET.1).contains(&p[2]) && (R_LEAFLET_MIN..R_IN).contains(&r) {
            hu = 80.0;
        }
        if p[2] < Z_WALL.0 && p[2] > -20.0 {
            if (8.0..=13.0).contains(&r) {
                hu = 80.0;
            } else if r < 8.0 {
                hu = blood;
            }
        }
        for (c, rad) in calc {
            let d2 = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2);
            if d2 <= rad * rad {
                hu = calc_hu;
            }
        }
        // hash noise in [−1, 1]
        let h = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
            ^ (k as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
        let h = (h ^ (h >> 29)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        let u = ((h >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0;
        hu + noise * u as f32
    })
}

/// Number of nonzero voxels.
pub fn count(v: &Volume<u8>) -> usize {
    v.data.iter().filter(|&&x| x != 0).count()
}
