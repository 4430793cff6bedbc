//! The structured hexahedral heart mesh: aortic wall, three leaflets, LV ring.
//!
//! # Construction
//!
//! The wall is one structured grid over `(θ column i, node row m, layer l)`; node
//! `(i, m, l)` lies on the inner surface moved `l·T/N_r` along the surface normal. Its
//! rows are warped so that rows `m_a … m_a + N_t` trace the attachment curve `z = a(θ)`
//! and `a(θ) + δ(θ)` (`δ = t·√(1+s²)`, the leaflet thickness measured across the sloped
//! curve); rows below run evenly from the LVOT (`z_bot`) to `a(θ)`, rows above from
//! `a(θ) + δ` to `z_top`. Optional LV rows continue below `z_bot` with radial layers of a
//! thickening, flaring myocardium ring (set `LV`); they share the bottom row of nodes
//! with the wall.
//!
//! A leaflet is a structured sheet over `(u along the attachment j, v towards the free
//! edge k, thickness layer w)`. Its `v = 0` nodes ARE the wall nodes
//! `(i_j, m_a + w, 0)`, so the leaflet shares a strip of faces with the wall and the
//! union of wall and leaflets has one closed 2-manifold boundary. Each leaflet stops one
//! wall column short of each commissure, so neighbouring leaflets share nothing.
//! Its mid-surface along `v` is a cubic Bézier from the attachment, leaving the wall
//! inwards with a downward belly sag, to a vertical coaptation zone under the free edge.
//! The free edge of a closed leaflet lies on the two planes through the root axis and
//! its commissures, moved into the leaflet's sector by `gap/2 + t/2`; every control
//! point lies in that shrunken sector, so (convex hull) the leaflet surfaces of two
//! neighbours stay at least `gap` apart.
//!
//! Orientation: the wall's `(θ, z, l)` and the leaflet's `(u, v, w)` axes are
//! right-handed, so every hex `(0,0,0) (1,0,0) (1,1,0) (0,1,0)` + top is positive.

use crate::shape::{Frame, RootShape};
use calcmesh_mesh::vec3::{add, cross, normalize, scale, sub};
use calcmesh_mesh::{CellKind, NamedSet, VolumeMesh};
use serde::{Deserialize, Serialize};

/// Element counts of the structured heart mesh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MeshResolution {
    /// Wall columns per leaflet (even, ≥ 8): 24 gives ≈ 1.1 mm circumferential size.
    pub columns_per_leaflet: usize,
    /// Hexahedra through the wall thickness (≥ 2, the minimum).
    pub wall_layers: usize,
    /// Hexahedra through the leaflet thickness (1 or 2).
    pub leaflet_layers: usize,
    /// Hexahedra from the attachment to the free edge.
    pub leaflet_rows: usize,
    /// Wall rows between the LVOT and the attachment line.
    pub rows_below: usize,
    /// Wall rows between the attachment strip and the top of the mesh.
    pub rows_above: usize,
    /// Rows of the LV ring.
    pub lv_rows: usize,
}

impl Default for MeshResolution {
    fn default() -> Self {
        MeshResolution {
            columns_per_leaflet: 24,
            wall_layers: 3,
            leaflet_layers: 2,
            leaflet_rows: 10,
            rows_below: 8,
            rows_above: 16,
            lv_rows: 5,
        }
    }
}

/// Node indices of one leaflet's structured sheet.
#[derive(Clone, Debug, PartialEq)]
pub struct LeafletGrid {
    /// Elements along the attachment.
    pub nu: usize,
    /// Elements from attachment to free edge.
    pub nv: usize,
    /// Elements through the thickness.
    pub nt: usize,
    /// Wall column of the sheet's `j = 0` edge.
    pub first_column: usize,
    /// Node index of `(j, k, w)` at `(w·(nv+1) + k)·(nu+1) + j`.
    pub nodes: Vec<u32>,
}

impl LeafletGrid {
    /// Node index of `(j, k, w)`.
    #[inline]
    pub fn node(&self, j: usize, k: usize, w: usize) -> u32 {
        self.nodes[(w * (self.nv + 1) + k) * (self.nu + 1) + j]
    }
}

/// Where everything sits in the structured heart mesh.
#[derive(Clone, Debug, PartialEq)]
pub struct HeartLayout {
    /// Wall columns (all three leaflets).
    pub n_theta: usize,
    /// Node rows of the wall grid (LV rows included).
    pub n_rows: usize,
    /// Node layers through the wall.
    pub n_layers: usize,
    /// First node row of the aortic wall (rows below belong to the LV ring).
    pub row_wall: usize,
    /// Node row of the attachment line (the leaflets' ventricular side).
    pub row_attach: usize,
    /// Column angles, rad.
    pub theta: Vec<f64>,
    /// The leaflet sheets.
    pub leaflets: Vec<LeafletGrid>,
    /// Node positions in the local frame of the root.
    pub local_nodes: Vec<[f64; 3]>,
    /// Unit normal of the aortic surface of each leaflet node (local frame), per leaflet,
    /// same indexing as [`LeafletGrid::nodes`] restricted to the top layer `(j, k)`.
    pub leaflet_top_normals: Vec<Vec<[f64; 3]>>,
}

impl HeartLayout {
    /// Node index of wall node `(i, m, l)`; `i` wraps around.
    #[inline]
    pub fn wall_node(&self, i: usize, m: usize, l: usize) -> u32 {
        ((m * self.n_theta + i % self.n_theta) * self.n_layers + l) as u32
    }
}

/// Leaflet rows, of the default 10, over which the thickness direction turns from the
/// attachment strip's to the sheet normal: a fixed fraction of the sheet (3/10), so that a
/// finer sheet turns over the same length and its first rows are not sheared.
const BLEND_ROWS: f64 = 3.0;

/// How far towards the fully open position `open_fraction = 1` moves the free edge: the
/// leaflets of this structured sheet fold near the commissures beyond about 0.55, so the
/// phantom's most open state is "partly open" (the phantom issue asks for closed or
/// partly open).
pub const OPEN_REACH: f64 = 0.5;

/// Most wall columns per leaflet [`MeshResolution::scaled_to`] gives (unless the base
/// resolution has more): 28 keeps every leaflet element's scaled Jacobian above 0.2 over
/// 40 seeds, 32 does not.
pub const MAX_SCALED_COLUMNS: usize = 28;

/// Most leaflet rows [`MeshResolution::scaled_to`] gives (unless the base resolution has
/// more): beyond 20 a partly open leaflet folds near the commissures.
pub const MAX_SCALED_LEAFLET_ROWS: usize = 20;

/// Element-set names in part order.
pub const PART_NAMES: [&str; 5] = ["AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3", "LV"];

/// Errors building the heart mesh (parameters that cannot give a valid mesh).
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum HeartError {
    /// A resolution field is out of its range.
    #[error("mesh resolution: {0}")]
    Resolution(String),
    /// A heart defect cannot be written into this heart (the `defects` module).
    #[error("heart defect: {0}")]
    Defect(String),
}

fn lerp(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    add(a, scale(sub(b, a), t))
}
fn norm2(a: [f64; 2]) -> f64 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}

/// Half-thickness offset of the free edge from the coaptation planes.
pub(crate) fn coaptation_offset(shape: &RootShape) -> f64 {
    0.5 * shape.coaptation_gap + 0.5 * shape.leaflet_thickness
}

/// Column angles: per leaflet, node 0 at the commissure, nodes 1 and `n−1` pushed away
/// from the commissures far enough that the leaflet ends clear the coaptation planes,
/// the rest evenly spaced.
fn column_angles(shape: &RootShape, n: usize) -> Vec<f64> {
    let h = coaptation_offset(shape);
    let mut theta = Vec::with_capacity(3 * n);
    for k in 0..3 {
        let a = shape.commissure(k);
        let span = shape.span(k);
        let r_end = [k, k + 1]
            .iter()
            .map(|&c| {
                let t = shape.commissure(c);
                shape.r_inner(t, shape.commissure_z[c % 3] - 2.0).min(shape.r_inner(t, shape.commissure_z[c % 3]))
            })
            .fold(f64::INFINITY, f64::min);
        let d_min = ((h + 0.35) / r_end).min(0.9).asin();
        let d_end = d_min.max(1.15 * span / n as f64);
        for j in 0..n {
            let t = match j {
                0 => 0.0,
                _ => d_end + (span - 2.0 * d_end) * (j - 1) as f64 / (n - 2) as f64,
            };
            theta.push(a + t);
        }
    }
    theta
}

/// Builds the heart mesh in world coordinates (`frame` places the root) and its layout.
pub fn build_heart(
    shape: &RootShape,
    res: &MeshResolution,
    with_lv: bool,
    frame: &Frame,
) -> Result<(VolumeMesh, HeartLayout), HeartError> {
    res.check(with_lv)?;
    let mut layout = HeartLayout::new(shape, res, with_lv);
    place_wall_nodes(&mut layout, shape, res);
    for k in 0..3 {
        add_leaflet(&mut layout, shape, res, k);
    }
    let mut mesh = assemble_cells(&layout, res, frame);
    add_node_sets(&mut mesh, &layout, with_lv);
    Ok((mesh, layout))
}

impl MeshResolution {
    /// Number of hexahedra this resolution gives (`with_lv`: the LV ring included), the
    /// count [`build_heart`] makes.
    pub fn element_count(&self, with_lv: bool) -> usize {
        let n_theta = 3 * self.columns_per_leaflet;
        let wall = n_theta * (self.rows_below + self.leaflet_layers + self.rows_above) * self.wall_layers;
        let leaflets = 3 * self.columns_per_leaflet.saturating_sub(2) * self.leaflet_rows * self.leaflet_layers;
        let lv = if with_lv { n_theta * self.lv_rows * self.wall_layers } else { 0 };
        wall + leaflets + lv
    }

    /// This resolution refined (or coarsened) by one factor in every direction, the
    /// factor chosen so that the element count comes closest to `target`.
    ///
    /// The rule: every count is multiplied by the same factor `s` (columns kept even,
    /// layers clamped to their ranges) and `s` is searched in steps of 0.005, because one
    /// factor keeps the elements' shapes, so the refined heart is as good as the default
    /// one. Factor 1 is a candidate, so the default count gives the default resolution.
    /// Exceptions: the columns grow to at most [`MAX_SCALED_COLUMNS`] per leaflet and the
    /// leaflet rows to [`MAX_SCALED_LEAFLET_ROWS`] (the other counts make up the rest),
    /// because the leaflet's thickness offset folds where the sheet bends sharply (the
    /// free edge's kink at the valve's centre, the partly open free edge near the
    /// commissures) once the elements there are smaller than the leaflet is thick. Refused
    /// when no candidate is within 25 % of `target`: outside [`Self::target_range`].
    pub fn scaled_to(&self, target: usize, with_lv: bool) -> Result<MeshResolution, HeartError> {
        let best = self.scaled_candidates(with_lv).min_by_key(|r| r.element_count(with_lv).abs_diff(target));
        if let Some(r) =
            best.as_ref().filter(|r| r.element_count(with_lv).abs_diff(target) as f64 <= 0.25 * target as f64)
        {
            return Ok(r.clone());
        }
        let (lo, hi) = self.target_range(with_lv);
        match best {
            Some(r) if (lo..=hi).contains(&target) => {
                // a gap between the counts of two neighbouring factors (not in the default
                // resolution's range)
                Err(HeartError::Resolution(format!(
                    "no resolution gives about {target} elements; the nearest has {}",
                    r.element_count(with_lv)
                )))
            }
            _ => Err(HeartError::Resolution(format!(
                "no resolution gives about {target} elements; use {lo}..={hi} (the wall and LV rows and \
                     layers stop at their largest counts, the columns at {MAX_SCALED_COLUMNS} per leaflet and the \
                     leaflet rows at {MAX_SCALED_LEAFLET_ROWS})"
            ))),
        }
    }

    /// The element-count targets [`Self::scaled_to`] can meet, as `(lo, hi)`, inclusive:
    /// those within 25 % of the smallest and the largest count a scaled resolution has (260
    /// to 365 824 for the default resolution with the LV, whose largest scaled heart has
    /// 274 368 elements, and which has no gap inside; another resolution may have one,
    /// where `scaled_to` refuses with the nearest count).
    pub fn target_range(&self, with_lv: bool) -> (usize, usize) {
        let counts = self.scaled_candidates(with_lv).map(|r| r.element_count(with_lv));
        let (lo, hi) = counts.fold((usize::MAX, 0), |(lo, hi), n| (lo.min(n), hi.max(n)));
        if hi == 0 {
            return (0, 0);
        }
        // |n - t| <= t / 4  <=>  4n / 5 <= t <= 4n / 3
        ((4 * lo).div_ceil(5), 4 * hi / 3)
    }

    /// Every resolution [`Self::scaled_to`] chooses from: this one scaled by 0.005,
    /// 0.010, …, 15, clamped, and valid.
    fn scaled_candidates(&self, with_lv: bool) -> impl Iterator<Item = MeshResolution> + '_ {
        let max_columns = MAX_SCALED_COLUMNS.max(self.columns_per_leaflet);
        let max_rows = MAX_SCALED_LEAFLET_ROWS.max(self.leaflet_rows);
        let scaled = move |s: f64| {
            let r = |n: usize, lo: usize, hi: usize| ((n as f64 * s).round() as usize).clamp(lo, hi);
            MeshResolution {
                columns_per_leaflet: 2 * r(self.columns_per_leaflet, 8, max_columns).div_ceil(2),
                wall_layers: r(self.wall_layers, 2, 8),
                leaflet_layers: r(self.leaflet_layers, 1, 4),
                leaflet_rows: r(self.leaflet_rows, 2, max_rows),
                rows_below: r(self.rows_below, 2, 200),
                rows_above: r(self.rows_above, 2, 200),
                lv_rows: r(self.lv_rows, 1, 100),
            }
        };
        (1..=3000).map(move |i| scaled(i as f64 * 0.005)).filter(move |r| r.check(with_lv).is_ok())
    }
}

impl MeshResolution {
    /// Every count in its range (`lv_rows` only `with_lv`), else the first field out of it.
    fn check(&self, with_lv: bool) -> Result<(), HeartError> {
        let res = self;
        let nl_col = res.columns_per_leaflet;
        if nl_col < 8 || !nl_col.is_multiple_of(2) || nl_col > 200 {
            return Err(HeartError::Resolution(format!(
                "columns_per_leaflet = {nl_col}; use an even number in 8..=200"
            )));
        }
        if !(2..=8).contains(&res.wall_layers) {
            return Err(HeartError::Resolution(format!("wall_layers = {}; use 2..=8", res.wall_layers)));
        }
        if !(1..=4).contains(&res.leaflet_layers) {
            return Err(HeartError::Resolution(format!("leaflet_layers = {}; use 1..=4", res.leaflet_layers)));
        }
        for (name, v) in
            [("leaflet_rows", res.leaflet_rows), ("rows_below", res.rows_below), ("rows_above", res.rows_above)]
        {
            if !(2..=200).contains(&v) {
                return Err(HeartError::Resolution(format!("{name} = {v}; use 2..=200")));
            }
        }
        if with_lv && !(1..=100).contains(&res.lv_rows) {
            return Err(HeartError::Resolution(format!("lv_rows = {}; use 1..=100", res.lv_rows)));
        }
        Ok(())
    }
}

impl HeartLayout {
    /// The row and column structure of the wall grid, its nodes all at the origin and no
    /// leaflets yet.
    fn new(shape: &RootShape, res: &MeshResolution, with_lv: bool) -> HeartLayout {
        let nl_col = res.columns_per_leaflet;
        let nt = res.leaflet_layers;
        let n_theta = 3 * nl_col;
        let n_layers = res.wall_layers + 1;
        let lv_rows = if with_lv { res.lv_rows } else { 0 };
        let row_wall = lv_rows;
        let row_attach = row_wall + res.rows_below;
        let row_strip_top = row_attach + nt;
        let n_rows = row_strip_top + res.rows_above + 1;
        HeartLayout {
            n_theta,
            n_rows,
            n_layers,
            row_wall,
            row_attach,
            theta: column_angles(shape, nl_col),
            leaflets: Vec::new(),
            local_nodes: vec![[0.0; 3]; n_theta * n_rows * n_layers],
            leaflet_top_normals: Vec::new(),
        }
    }
}

/// Places the wall and LV nodes: LV rows flat with radial layers; wall rows evenly from the
/// LVOT to the attachment curve, through the attachment strip, then to the top, each row's
/// layers along the inner surface normal.
fn place_wall_nodes(layout: &mut HeartLayout, shape: &RootShape, res: &MeshResolution) {
    let nt = res.leaflet_layers;
    let (n_rows, n_layers) = (layout.n_rows, layout.n_layers);
    let (row_wall, row_attach) = (layout.row_wall, layout.row_attach);
    let lv_rows = row_wall;
    let row_strip_top = row_attach + nt;
    for i in 0..layout.theta.len() {
        let t = layout.theta[i];
        let a = shape.attachment_z(t);
        let delta = shape.attachment_strip(t);
        let (c, s) = (t.cos(), t.sin());
        for m in 0..n_rows {
            if m < row_wall {
                // LV ring: flat rows, radial layers
                let z = shape.z_lv_bot() + (shape.z_bot - shape.z_lv_bot()) * m as f64 / lv_rows as f64;
                let r0 = shape.lv_r_inner(t, z);
                let w = shape.lv_wall(z);
                for l in 0..n_layers {
                    let r = r0 + w * l as f64 / res.wall_layers as f64;
                    let idx = layout.wall_node(i, m, l) as usize;
                    layout.local_nodes[idx] = [r * c, r * s, z];
                }
                continue;
            }
            let q = m - row_wall;
            let z = if m <= row_attach {
                shape.z_bot + (a - shape.z_bot) * q as f64 / res.rows_below as f64
            } else if m <= row_strip_top {
                a + delta * (m - row_attach) as f64 / nt as f64
            } else {
                let top0 = a + delta;
                top0 + (shape.z_top - top0) * (m - row_strip_top) as f64 / res.rows_above as f64
            };
            let p = shape.inner_point(t, z);
            let n = shape.inner_normal(t, z);
            for l in 0..n_layers {
                let idx = layout.wall_node(i, m, l) as usize;
                layout.local_nodes[idx] = add(p, scale(n, shape.wall_thickness * l as f64 / res.wall_layers as f64));
            }
        }
    }
}

/// Adds leaflet `k` to the layout: its sheet nodes (the attachment row is the wall's), its
/// grid and its top-surface normals.
fn add_leaflet(layout: &mut HeartLayout, shape: &RootShape, res: &MeshResolution, k: usize) {
    let nu = res.columns_per_leaflet - 2;
    let nv = res.leaflet_rows;
    let mid = leaflet_mid_surface(layout, shape, res, k);
    let normals = grid_normals(&mid, nu, nv);
    let grid = leaflet_sheet(layout, shape, res, k, &mid, &normals);
    // top-surface normals: the mid-surface normals, with the attachment row's taken
    // from the next row (the strip there is vertical)
    let mut top = normals.clone();
    for j in 0..=nu {
        top[j] = normals[(nu + 1) + j];
    }
    layout.leaflet_top_normals.push(top);
    layout.leaflets.push(grid);
}

/// The mid-surface of leaflet `k` on its `(j, kk)` grid (`kk·(nu+1) + j`): per column a
/// cubic Bézier from the attachment, leaving the wall inwards with the belly sag, to the
/// free edge on the shrunken sector's coaptation lines (moved towards the sinus wall when
/// partly open).
fn leaflet_mid_surface(layout: &HeartLayout, shape: &RootShape, res: &MeshResolution, k: usize) -> Vec<[f64; 3]> {
    let nl_col = res.columns_per_leaflet;
    let (row_attach, row_strip_top) = (layout.row_attach, layout.row_attach + res.leaflet_layers);
    let theta = &layout.theta;
    let h = coaptation_offset(shape);
    let nu = nl_col - 2;
    let nv = res.leaflet_rows;
    let first_column = k * nl_col + 1;
    let ta = shape.commissure(k);
    let tb = shape.commissure(k + 1);
    let ca = [ta.cos(), ta.sin()];
    let cb = [tb.cos(), tb.sin()];
    let alpha = tb - ta;
    let bis = {
        let b = [ca[0] + cb[0], ca[1] + cb[1]];
        let l = norm2(b);
        [b[0] / l, b[1] / l]
    };
    // the apex of the shrunken sector (both coaptation planes moved in by h)
    let apex = [bis[0] * h / (alpha / 2.0).sin(), bis[1] * h / (alpha / 2.0).sin()];
    let z_low = shape.nadir_z[k];
    let z_com = 0.5 * (shape.commissure_z[k] + shape.commissure_z[(k + 1) % 3]);
    let z_fc = z_low + shape.free_edge_centre_fraction * (z_com - z_low);
    let attach_mid = |j: usize| -> [f64; 3] {
        let i = first_column + j;
        let lo = layout.local_nodes[layout.wall_node(i, row_attach, 0) as usize];
        let hi = layout.local_nodes[layout.wall_node(i, row_strip_top, 0) as usize];
        lerp(lo, hi, 0.5)
    };
    let inset = 2.0 + 0.1 * shape.r_ann;
    let end_point = |j: usize, c: [f64; 2]| -> [f64; 3] {
        // the closed free edge's end: on the offset coaptation line, `inset` from the wall
        let m = attach_mid(j);
        let along = (m[0] * c[0] + m[1] * c[1] - inset).max(apex[0] * c[0] + apex[1] * c[1] + 1.0);
        let rho = along - (apex[0] * c[0] + apex[1] * c[1]);
        [apex[0] + rho * c[0], apex[1] + rho * c[1], m[2]]
    };
    let end_a = end_point(0, ca);
    let end_b = end_point(nu, cb);
    let open = shape.open_fraction;
    let mut mid = vec![[0.0; 3]; (nu + 1) * (nv + 1)];
    for j in 0..=nu {
        let u = j as f64 / nu as f64;
        let p0 = attach_mid(j);
        // closed free edge
        let (end, s) = if u <= 0.5 { (end_a, 1.0 - 2.0 * u) } else { (end_b, 2.0 * u - 1.0) };
        let fz = z_fc + (end[2] - z_fc) * s * s;
        let mut f = [apex[0] + (end[0] - apex[0]) * s, apex[1] + (end[1] - apex[1]) * s, fz];
        // partly open: the free edge moves towards the wall of the leaflet's own sinus,
        // at most half-way (`OPEN_REACH`), fading to the fixed ends
        if open > 0.0 {
            let t = theta[first_column + j];
            let r_open = 0.72 * shape.r_inner(t, z_com);
            let fo = [r_open * t.cos(), r_open * t.sin(), z_com - 0.5];
            let w = OPEN_REACH * open * (std::f64::consts::PI * u).sin();
            f = lerp(f, fo, w);
        }
        let dh = [f[0] - p0[0], f[1] - p0[1]];
        let lh = norm2(dh);
        let to_apex = {
            let d = [apex[0] - p0[0], apex[1] - p0[1]];
            let l = norm2(d).max(1e-9);
            [d[0] / l, d[1] / l]
        };
        let len = (lh * lh + (f[2] - p0[2]).powi(2)).sqrt();
        let belly = (std::f64::consts::PI * u).sin().sqrt();
        let sag = shape.belly_sag * belly * (1.0 - open) - 0.5 * open * belly;
        let l1 = 0.35 * lh.max(0.3 * len);
        let p1 = [p0[0] + l1 * sag.cos() * to_apex[0], p0[1] + l1 * sag.cos() * to_apex[1], p0[2] - l1 * sag.sin()];
        let hc = shape.coaptation_height.min(0.4 * len) * (1.0 - open);
        let p2 = [f[0], f[1], f[2] - hc.max(0.25 * len * (1.0 - open).max(0.3))];
        for kk in 0..=nv {
            let t = kk as f64 / nv as f64;
            let b = [(1.0 - t).powi(3), 3.0 * t * (1.0 - t).powi(2), 3.0 * t * t * (1.0 - t), t.powi(3)];
            mid[kk * (nu + 1) + j] = [0, 1, 2].map(|a| b[0] * p0[a] + b[1] * p1[a] + b[2] * p2[a] + b[3] * f[a]);
        }
    }
    mid
}

/// Unit normals of a surface sampled on a `(nu+1) × (nv+1)` grid (`kk·(nu+1) + j`), by
/// central differences (one-sided at the edges).
fn grid_normals(mid: &[[f64; 3]], nu: usize, nv: usize) -> Vec<[f64; 3]> {
    let at = |j: usize, kk: usize| mid[kk * (nu + 1) + j];
    let mut normals = vec![[0.0; 3]; (nu + 1) * (nv + 1)];
    for kk in 0..=nv {
        for j in 0..=nu {
            let du = sub(at((j + 1).min(nu), kk), at(j.saturating_sub(1), kk));
            let dv = sub(at(j, (kk + 1).min(nv)), at(j, kk.saturating_sub(1)));
            normals[kk * (nu + 1) + j] = normalize(cross(du, dv));
        }
    }
    normals
}

/// The nodes of leaflet `k`'s sheet: row `kk = 0` is the wall's attachment strip, the
/// other rows are new nodes (appended to `layout.local_nodes`) spread through the
/// thickness about the mid-surface.
fn leaflet_sheet(
    layout: &mut HeartLayout,
    shape: &RootShape,
    res: &MeshResolution,
    k: usize,
    mid: &[[f64; 3]],
    normals: &[[f64; 3]],
) -> LeafletGrid {
    let nl_col = res.columns_per_leaflet;
    let nt = res.leaflet_layers;
    let (row_attach, row_strip_top) = (layout.row_attach, layout.row_attach + nt);
    let nu = nl_col - 2;
    let nv = res.leaflet_rows;
    let first_column = k * nl_col + 1;
    let at = |j: usize, kk: usize| mid[kk * (nu + 1) + j];
    let mut grid = LeafletGrid { nu, nv, nt, first_column, nodes: vec![0; (nu + 1) * (nv + 1) * (nt + 1)] };
    for w in 0..=nt {
        for kk in 0..=nv {
            for j in 0..=nu {
                let slot = (w * (nv + 1) + kk) * (nu + 1) + j;
                if kk == 0 {
                    grid.nodes[slot] = layout.wall_node(first_column + j, row_attach + w, 0);
                } else {
                    // thickness direction: from the attachment strip's (vertical) to the
                    // sheet normal over the first rows, so the first elements are not sheared
                    let i = first_column + j;
                    let lo = layout.local_nodes[layout.wall_node(i, row_attach, 0) as usize];
                    let hi = layout.local_nodes[layout.wall_node(i, row_strip_top, 0) as usize];
                    let strip = sub(hi, lo);
                    let blend = crate::shape::smoothstep(kk as f64 / (BLEND_ROWS * nv as f64 / 10.0));
                    let dir = lerp(strip, scale(normals[kk * (nu + 1) + j], shape.leaflet_thickness), blend);
                    let p = add(at(j, kk), scale(dir, w as f64 / nt as f64 - 0.5));
                    grid.nodes[slot] = layout.local_nodes.len() as u32;
                    layout.local_nodes.push(p);
                }
            }
        }
    }
    grid
}

/// The nodes in world coordinates (ids 1..) and the hexahedra with their element sets;
/// element ids run AORTA, LEAFLET1..3, LV.
fn assemble_cells(layout: &HeartLayout, res: &MeshResolution, frame: &Frame) -> VolumeMesh {
    let (n_theta, n_rows, row_wall) = (layout.n_theta, layout.n_rows, layout.row_wall);
    let (nt, nv, nu) = (res.leaflet_layers, res.leaflet_rows, res.columns_per_leaflet - 2);
    let mut mesh = VolumeMesh::new();
    for (i, p) in layout.local_nodes.iter().enumerate() {
        mesh.push_node(i as u64 + 1, frame.to_world(*p));
    }
    let parts: Vec<u32> = PART_NAMES.iter().map(|n| mesh.part_index(n)).collect();
    let mut sets: Vec<Vec<u32>> = vec![Vec::new(); PART_NAMES.len()];
    let mut next_id = 1u64;
    let mut push = |mesh: &mut VolumeMesh, sets: &mut Vec<Vec<u32>>, part: usize, nodes: [u32; 8]| {
        let c = mesh.push_cell(CellKind::Hex8, next_id, &nodes, parts[part]);
        next_id += 1;
        sets[part].push(c);
    };
    let wall_hex = |i: usize, m: usize, l: usize| -> [u32; 8] {
        let n = |di: usize, dm: usize, dl: usize| layout.wall_node(i + di, m + dm, l + dl);
        [n(0, 0, 0), n(1, 0, 0), n(1, 1, 0), n(0, 1, 0), n(0, 0, 1), n(1, 0, 1), n(1, 1, 1), n(0, 1, 1)]
    };
    for m in row_wall..n_rows - 1 {
        for i in 0..n_theta {
            for l in 0..res.wall_layers {
                push(&mut mesh, &mut sets, 0, wall_hex(i, m, l));
            }
        }
    }
    for (k, g) in layout.leaflets.iter().enumerate() {
        for w in 0..nt {
            for kk in 0..nv {
                for j in 0..nu {
                    let n = |dj: usize, dk: usize, dw: usize| g.node(j + dj, kk + dk, w + dw);
                    let hex = [
                        n(0, 0, 0),
                        n(1, 0, 0),
                        n(1, 1, 0),
                        n(0, 1, 0),
                        n(0, 0, 1),
                        n(1, 0, 1),
                        n(1, 1, 1),
                        n(0, 1, 1),
                    ];
                    push(&mut mesh, &mut sets, 1 + k, hex);
                }
            }
        }
    }
    for m in 0..row_wall {
        for i in 0..n_theta {
            for l in 0..res.wall_layers {
                push(&mut mesh, &mut sets, 4, wall_hex(i, m, l));
            }
        }
    }
    for (name, members) in PART_NAMES.iter().zip(sets) {
        mesh.element_sets.push(NamedSet { name: name.to_string(), members });
    }
    mesh
}

/// The node sets for boundary conditions: the outlet and inlet rings, the LV base (only
/// `with_lv`) and the leaflets' attachment nodes, each sorted.
fn add_node_sets(mesh: &mut VolumeMesh, layout: &HeartLayout, with_lv: bool) {
    let (n_theta, n_rows, n_layers, row_wall) = (layout.n_theta, layout.n_rows, layout.n_layers, layout.row_wall);
    let ring = |m: usize| -> Vec<u32> {
        let mut v: Vec<u32> = (0..n_theta)
            .flat_map(|i| (0..n_layers).map(move |l| (i, l)))
            .map(|(i, l)| layout.wall_node(i, m, l))
            .collect();
        v.sort_unstable();
        v
    };
    mesh.node_sets.push(NamedSet { name: "AORTA_OUTLET".into(), members: ring(n_rows - 1) });
    mesh.node_sets.push(NamedSet { name: "LVOT_INLET".into(), members: ring(row_wall) });
    if with_lv {
        mesh.node_sets.push(NamedSet { name: "LV_BASE".into(), members: ring(0) });
    }
    let mut attach: Vec<u32> = layout
        .leaflets
        .iter()
        .flat_map(|g| (0..=g.nt).flat_map(move |w| (0..=g.nu).map(move |j| g.node(j, 0, w))))
        .collect();
    attach.sort_unstable();
    mesh.node_sets.push(NamedSet { name: "ATTACHMENT".into(), members: attach });
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::quality::cell_min_scaled_jacobian;
    use rand::SeedableRng;

    fn identity() -> Frame {
        Frame { origin: [0.0; 3], axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }
    }

    #[test]
    fn default_heart_is_valid_with_good_elements() {
        for seed in 0..6 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let shape = RootShape::draw(&mut rng, 0.0);
            let (mesh, _) = build_heart(&shape, &MeshResolution::default(), true, &identity()).unwrap();
            mesh.validate().unwrap();
            let worst = (0..mesh.num_cells()).map(|c| cell_min_scaled_jacobian(&mesh, c)).fold(1.0, f64::min);
            assert!(worst > 0.2, "seed {seed}: worst scaled Jacobian {worst}");
        }
    }

    #[test]
    fn leaflets_share_their_attachment_nodes_with_the_wall() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let shape = RootShape::draw(&mut rng, 0.0);
        let (_, layout) = build_heart(&shape, &MeshResolution::default(), false, &identity()).unwrap();
        let n_wall = (layout.n_theta * layout.n_rows * layout.n_layers) as u32;
        for g in &layout.leaflets {
            for w in 0..=g.nt {
                for j in 0..=g.nu {
                    assert!(g.node(j, 0, w) < n_wall);
                    assert!(g.node(j, 1, w) >= n_wall);
                }
            }
        }
    }

    #[test]
    fn bad_resolution_is_refused_with_the_field_named() {
        let shape = RootShape::draw(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1), 0.0);
        let res = MeshResolution { wall_layers: 1, ..Default::default() };
        let err = build_heart(&shape, &res, true, &identity()).unwrap_err();
        assert!(err.to_string().contains("wall_layers"));
    }
}
