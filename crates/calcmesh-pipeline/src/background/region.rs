//! The working region of the background, and the heart defects inside it (DESIGN.md,
//! "Working region" and "Imperfect heart meshes").
//!
//! # Region
//! With [`Region::Calcification`] (the default) the background is built on the wall and
//! leaflet cells whose box, grown by the region margin `r` on every side, holds a voxel
//! centre of y_ca2's foreground: a band around each calcification component. The tissue
//! surface is the boundary of those cells, so where the band ends it runs through the
//! tissue along faces shared with the cells left out ("cut faces"). Nothing is lost by
//! that near the calcification:
//!
//! * a point within `r` of a calcification voxel lies in no left-out cell (a left-out
//!   cell's grown box holds no voxel), so the domain there is outside the tissue exactly
//!   as with the whole heart;
//! * the heart surface a calcification voxel touches is a face of a selected cell, so the
//!   offset `d` around it is covered;
//! * the cut faces are farther than `r` from every voxel; the domain beyond them (inside
//!   left-out tissue) holds no calcification (y_ca2 has the tissue subtracted) and makes
//!   no surface.
//!
//! `r` is at least the reach of the refinement lattice and the small-component nodes
//! (`refine_margin · refine_spacing + 2` y_ca2 voxels), so every background node placed
//! for the calcification is in the band. The cost then grows with the calcification,
//! not with the heart mesh; [`Region::WholeHeart`] keeps the paper's background.
//!
//! # Defects
//! Where the region's tissue surface intersects itself (leaflets cutting into the wall,
//! cusps crossing at a commissure), the cells that own the crossing faces are left out of
//! the surface: of a leaflet face crossing a wall face, the leaflet cell (the wall stays
//! closed); otherwise both. That repeats (the cells behind may cross too) until the
//! surface is clean, at most [`MAX_DEFECT_ROUNDS`] times. The left-out cells are still
//! tissue: the calcification keeps a clearance `c` from them and from the tissue faces
//! touching them, the defective faces (y_ca2 is cleared within `c` of both,
//! [`clear_defects`]), and DMTet takes the defective faces' nodes as strictly outside and
//! their inside neighbours as on the level (`dmtet::modify_edge_cases`), so that no
//! surface vertex snaps onto them. So the calcification never overlaps a left-out cell and
//! never makes contact on a defective face; every other heart face keeps exact
//! node-to-node contact. Each connected group of left-out cells is a [`DefectRegion`] in
//! the report, with its elements, its distance to each calcification component and the
//! voxels given up.

use super::BackgroundError;
use crate::heart_check::cell_meets;
use crate::parts::{CellRoles, Role};
use calcmesh_mesh::spatial::{PointBuckets, TriangleBvh};
use calcmesh_mesh::union_find::UnionFind;
use calcmesh_mesh::{intersect, topology, TriSurface, Volume, VolumeMesh};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Rounds of leaving out crossing cells before the surface is refused.
pub const MAX_DEFECT_ROUNDS: usize = 16;

/// Which tissue the background is built around.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Region {
    /// The wall and leaflet cells within the region margin of the calcification.
    #[default]
    Calcification,
    /// Every wall and leaflet cell (the paper's background).
    WholeHeart,
}

/// A group of heart cells left out of the tissue surface because their faces cross other
/// tissue faces (see the [module docs](self)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DefectRegion {
    /// Element ids of the cells left out, ascending.
    pub elements: Vec<u64>,
    /// Crossing triangle pairs found on these cells' faces.
    pub crossing_pairs: usize,
    /// Smallest distance, mm, from the cells to each calcification component (26-connected
    /// components of y_ca2, numbered in raster order of their first voxel).
    pub component_distance_mm: Vec<f64>,
    /// y_ca2 voxels cleared within the clearance of the cells: calcification, and contact,
    /// given up here.
    pub given_up_voxels: usize,
    /// The cleared voxels by calcification component (as `component_distance_mm`).
    pub component_given_up_voxels: Vec<usize>,
}

/// The tissue the background is built on.
#[derive(Clone, Debug)]
pub struct Selection {
    /// Per heart cell: its faces bound the background.
    pub cells: Vec<bool>,
    /// The checked tissue surface of `cells` (closed, oriented, free of crossings).
    pub surface: TriSurface,
    /// Wall and leaflet cells in the heart.
    pub tissue_cells: usize,
    /// Cells left out for crossing faces, by defect region (cell indices, ascending).
    pub defects: Vec<(Vec<u32>, usize)>,
}

/// The region margin `r`, mm: `region_margin_voxels` image voxels, and at least the reach
/// of the refinement lattice and the small-component nodes plus two y_ca2 voxels.
pub fn region_margin(image_spacing: f64, fine_spacing: f64, params: &super::BackgroundParams) -> f64 {
    let lattice = params.refine_margin * params.refine_spacing * fine_spacing;
    (params.region_margin_voxels * image_spacing).max(lattice + 2.0 * fine_spacing)
}

/// The world positions of the foreground voxel centres of `y`.
pub fn foreground_points(y: &Volume<u8>) -> Vec<[f64; 3]> {
    let at = |i: usize| {
        let [a, b, c] = y.ijk(i);
        y.voxel_to_world([a as f64, b as f64, c as f64])
    };
    y.data.iter().enumerate().filter(|(_, &v)| v != 0).map(|(i, _)| at(i)).collect()
}

/// The wall and leaflet cells of `heart` in the working region: all of them for
/// [`Region::WholeHeart`] or when `points` is `None`, else those whose box grown by
/// `margin` mm holds one of the `points`.
pub fn region_cells(
    heart: &VolumeMesh,
    roles: &CellRoles,
    region: Region,
    points: Option<&[[f64; 3]]>,
    margin: f64,
) -> Vec<bool> {
    let tissue = |c: usize| heart.kinds[c].is_volume() && roles.roles.get(c).is_some_and(|r| r.is_valve_tissue());
    match (region, points) {
        (Region::Calcification, Some(p)) => {
            let buckets = PointBuckets::new(p, margin.max(1e-3));
            (0..heart.num_cells())
                .into_par_iter()
                .map(|c| tissue(c) && cell_meets(heart, c, &buckets, margin))
                .collect()
        }
        _ => (0..heart.num_cells()).map(tissue).collect(),
    }
}

/// The tissue surface of the `cells`, with the cells whose faces cross left out round by
/// round (see the [module docs](self)); without `check_crossings` it is only checked for
/// topology.
pub fn select_surface(
    heart: &VolumeMesh,
    roles: &CellRoles,
    mut cells: Vec<bool>,
    check_crossings: bool,
) -> Result<Selection, BackgroundError> {
    let tissue_cells =
        (0..heart.num_cells()).filter(|&c| roles.roles.get(c).is_some_and(|r| r.is_valve_tissue())).count();
    let mut left_out: Vec<(u32, usize)> = Vec::new();
    let mut round = 0;
    loop {
        let s = topology::boundary_surface(heart, |c| cells[c]);
        super::check_heart_topology(heart, &s)?;
        let pairs = if check_crossings { intersect::self_intersections(&s) } else { Vec::new() };
        if pairs.is_empty() {
            let defects = group_defects(heart, left_out);
            return Ok(Selection { cells, surface: s, tissue_cells, defects });
        }
        if round == MAX_DEFECT_ROUNDS {
            return Err(super::intersection_error(heart, &s, &pairs));
        }
        let Some(fs) = s.face_source.as_ref() else {
            return Err(super::intersection_error(heart, &s, &pairs));
        };
        for p in &pairs {
            let [ca, cb] = p.map(|t| fs[t as usize].0);
            for c in crossing_cells_to_leave_out(roles, ca, cb) {
                if cells[c as usize] {
                    cells[c as usize] = false;
                    left_out.push((c, 1));
                } else if let Some(e) = left_out.iter_mut().find(|e| e.0 == c) {
                    e.1 += 1;
                }
            }
        }
        round += 1;
    }
}

/// Of two cells whose faces cross: the leaflet one when the other is wall, else both.
fn crossing_cells_to_leave_out(roles: &CellRoles, a: u32, b: u32) -> Vec<u32> {
    let role = |c: u32| roles.roles.get(c as usize).copied().unwrap_or(Role::Other);
    match (role(a), role(b)) {
        (Role::Leaflet(_), Role::Wall) => vec![a],
        (Role::Wall, Role::Leaflet(_)) => vec![b],
        _ if a == b => vec![a],
        _ => vec![a, b],
    }
}

/// The left-out cells grouped by shared nodes: each group's cells (ascending) and its
/// crossing pair count; groups ordered by their first cell.
fn group_defects(heart: &VolumeMesh, mut left_out: Vec<(u32, usize)>) -> Vec<(Vec<u32>, usize)> {
    if left_out.is_empty() {
        return Vec::new();
    }
    left_out.sort_unstable();
    let mut sets = UnionFind::new(heart.num_nodes());
    for &(c, _) in &left_out {
        let cell = heart.cell(c as usize);
        for &v in &cell[1..] {
            let (r0, r) = (sets.find(cell[0]), sets.find(v));
            if r != r0 {
                sets.link(r, r0);
            }
        }
    }
    let mut groups: std::collections::BTreeMap<u32, (Vec<u32>, usize)> = Default::default();
    for &(c, n) in &left_out {
        let root = sets.find(heart.cell(c as usize)[0]);
        let g = groups.entry(root).or_default();
        g.0.push(c);
        g.1 += n;
    }
    let mut out: Vec<(Vec<u32>, usize)> = groups.into_values().collect();
    out.sort_by_key(|g| g.0[0]);
    out
}

/// [`clear_defects`] for the background's defect regions: y is cleared near them, the
/// heart nodes of the faces next to them become [`super::BackgroundMesh::defect_nodes`],
/// and each region is a warning. A component left with contact only on defective faces is
/// given up (`give_up_stranded`: it would float free; its voxels are counted with the
/// first region). A component of more than `small_voxels` voxels that loses more than nine
/// tenths of them to one region has the defect inside it and is refused
/// ([`BackgroundError::DefectInCalcification`]).
pub fn apply_defect_clearance(
    y: &mut Volume<u8>,
    heart: &VolumeMesh,
    bg: &mut super::BackgroundMesh,
    clearance: f64,
    small_voxels: usize,
) -> Result<Vec<DefectRegion>, BackgroundError> {
    if bg.defects.is_empty() {
        return Ok(Vec::new());
    }
    let labels = crate::morphology::label_components(y);
    let (mut regions, nodes) = clear_defects(y, &labels, heart, &bg.heart_surface, &bg.defects, clearance);
    let sizes = labels.sizes;
    bg.defect_nodes = nodes;
    let stranded = give_up_stranded(y, &bg.heart_surface, &bg.defect_nodes, clearance);
    if let Some(r) = regions.first_mut() {
        r.given_up_voxels += stranded;
    }
    if stranded > 0 {
        bg.report.warn(
            "defect_stranded_calcification",
            format!(
                "{stranded} voxel(s) of calcification whose only contact with the tissue was on faces next to \
                 crossing heart elements are given up: they would float free of the heart"
            ),
        );
    }
    for r in &regions {
        for (k, (&lost, &size)) in r.component_given_up_voxels.iter().zip(&sizes).enumerate() {
            if 10 * lost > 9 * size as usize && size as usize > small_voxels {
                return Err(BackgroundError::DefectInCalcification {
                    component: k + 1,
                    elements: r.elements.iter().take(12).copied().collect(),
                    given_up: lost,
                    voxels: size as usize,
                });
            }
        }
        let near: Vec<String> = r
            .component_distance_mm
            .iter()
            .enumerate()
            .filter(|(_, &d)| d <= 5.0)
            .map(|(k, d)| format!("component {} at {d:.2} mm", k + 1))
            .collect();
        let shown: Vec<String> = r.elements.iter().take(8).map(|e| e.to_string()).collect();
        bg.report.warn(
            "heart_defect_region",
            format!(
                "{} heart element(s) ({}{}) have faces crossing other tissue ({} pair(s)); the \
                 calcification keeps {clearance:.3} mm from them instead of contact, {} voxel(s) \
                 given up{}",
                r.elements.len(),
                shown.join(", "),
                if r.elements.len() > 8 { ", …" } else { "" },
                r.crossing_pairs,
                r.given_up_voxels,
                if near.is_empty() { String::new() } else { format!(" ({})", near.join(", ")) }
            ),
        );
    }
    bg.report.count("defect_regions", regions.len());
    bg.report.count("defect_given_up_voxels", regions.iter().map(|r| r.given_up_voxels).sum());
    Ok(regions)
}

/// Clears the components of `y` (after [`clear_defects`]) that no longer reach the
/// tissue: no voxel within two voxels (the largest spacing) of a `tissue` triangle that is
/// not a defective face (one with every corner among `defect_nodes`), while some voxel is
/// within the clearance plus two voxels of a defective face, so the defect took their
/// contact. Returns the voxels cleared.
fn give_up_stranded(y: &mut Volume<u8>, tissue: &TriSurface, defect_nodes: &[u32], clearance: f64) -> usize {
    let (good, bad) = split_defective(tissue, defect_nodes);
    let reach = 2.0 * y.spacing().iter().cloned().fold(0.0, f64::max);
    let labels = crate::morphology::label_components(y);
    let mut touches = vec![false; labels.count()];
    let mut by_defect = vec![false; labels.count()];
    let centre = |i: usize| {
        let [a, b, c] = y.ijk(i);
        y.voxel_to_world([a as f64, b as f64, c as f64])
    };
    for (i, &l) in labels.labels.iter().enumerate() {
        if l == 0 || touches[l as usize - 1] {
            continue;
        }
        let p = centre(i);
        let k = l as usize - 1;
        touches[k] = good.closest_point_within(p, reach).is_some();
        by_defect[k] |= bad.closest_point_within(p, clearance + reach).is_some();
    }
    clear_components(y, &labels, |k| !touches[k] && by_defect[k])
}

/// Clears the voxels of `y` in the components `k` (0-based, of `labels`) with `clear(k)`;
/// returns how many.
fn clear_components(
    y: &mut Volume<u8>,
    labels: &crate::morphology::Components,
    clear: impl Fn(usize) -> bool,
) -> usize {
    let mut cleared = 0;
    for (i, &l) in labels.labels.iter().enumerate() {
        if l != 0 && clear(l as usize - 1) {
            y.data[i] = 0;
            cleared += 1;
        }
    }
    cleared
}

/// BVHs of the `tissue` triangles that are not defective faces and of those that are (every
/// corner among `defect_nodes`).
fn split_defective(tissue: &TriSurface, defect_nodes: &[u32]) -> (TriangleBvh, TriangleBvh) {
    let is_defect = |v: u32| defect_nodes.binary_search(&v).is_ok();
    let (good, bad): (Vec<[u32; 3]>, Vec<[u32; 3]>) =
        tissue.triangles.iter().partition(|t| !t.iter().all(|&v| is_defect(v)));
    let bvh_of = |tris: Vec<[u32; 3]>| TriangleBvh::from_slices(&tissue.vertices, &tris);
    (bvh_of(good), bvh_of(bad))
}

/// After meshing: clears the components of `y` that have no voxel in the mesh (`meshed`,
/// its voxelization on `y`'s grid) and lie within the clearance plus two voxels of a
/// defective face of the background's tissue surface: the stitching dropped them as free
/// (they could not reach the tissue past the defect), so they are calcification given up
/// at the defect, not lost. Returns the voxels cleared.
pub fn give_up_unattached(
    y: &mut Volume<u8>,
    meshed: &Volume<u8>,
    bg: &super::BackgroundMesh,
    clearance: f64,
) -> usize {
    if bg.defects.is_empty() {
        return 0;
    }
    let (_, bad) = split_defective(&bg.heart_surface, &bg.defect_nodes);
    let reach = 2.0 * y.spacing().iter().cloned().fold(0.0, f64::max);
    let labels = crate::morphology::label_components(y);
    let (mut in_mesh, mut near) = (vec![false; labels.count()], vec![false; labels.count()]);
    for (i, &l) in labels.labels.iter().enumerate() {
        if l == 0 {
            continue;
        }
        let k = l as usize - 1;
        in_mesh[k] |= meshed.data[i] != 0;
        if !near[k] {
            let [a, b, c] = y.ijk(i);
            let p = y.voxel_to_world([a as f64, b as f64, c as f64]);
            near[k] = bad.closest_point_within(p, clearance + reach).is_some();
        }
    }
    clear_components(y, &labels, |k| !in_mesh[k] && near[k])
}

/// The triangles of the `tissue` surface that touch or cross the left-out cells (`cells`,
/// their boundary's BVH): the defective faces, which may not be contact. A triangle is
/// taken when its centroid is within its farthest corner's distance from the centroid of
/// them, plus a thousandth of the clearance (a superset of the touching ones).
fn defective_faces(tissue: &TriSurface, cells: &TriangleBvh, clearance: f64) -> TriSurface {
    let mut out = TriSurface { vertices: tissue.vertices.clone(), ..Default::default() };
    out.triangles = tissue
        .triangles
        .par_iter()
        .filter(|t| {
            let p = t.map(|v| tissue.vertices[v as usize]);
            let c = [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a]) / 3.0);
            let r = p.iter().map(|q| calcmesh_mesh::vec3::norm(calcmesh_mesh::vec3::sub(*q, c))).fold(0.0, f64::max);
            cells.closest_point_within(c, 1e-3 * clearance + r).is_some()
        })
        .copied()
        .collect();
    out
}

/// Clears `y` within `clearance` mm of each defect group's cells (and inside them) and of
/// the `tissue` faces next to them (`defective_faces`: no contact is made there; `labels`
/// are `y`'s components as given), and
/// describes each group: its elements, distance to each component of `y` (as given) and
/// the voxels cleared; also returns the heart-surface vertices (background nodes) of the
/// defective faces.
pub fn clear_defects(
    y: &mut Volume<u8>,
    labels: &crate::morphology::Components,
    heart: &VolumeMesh,
    tissue: &TriSurface,
    defects: &[(Vec<u32>, usize)],
    clearance: f64,
) -> (Vec<DefectRegion>, Vec<u32>) {
    if defects.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let mut nodes: Vec<u32> = Vec::new();
    let mut out = Vec::new();
    let mut cleared: Vec<usize> = Vec::new();
    for (cells, pairs) in defects {
        let mut sel = vec![false; heart.num_cells()];
        for &c in cells {
            sel[c as usize] = true;
        }
        let s = topology::boundary_surface(heart, |c| sel[c]);
        let bvh = TriangleBvh::new(&s);
        let near = defective_faces(tissue, &bvh, clearance);
        nodes.extend(near.triangles.iter().flatten());
        let faces = TriangleBvh::new(&near);
        let mut dist = vec![f64::INFINITY; labels.count()];
        let mut by_component = vec![0usize; labels.count()];
        for (i, &v) in y.data.iter().enumerate() {
            if v == 0 {
                continue;
            }
            let [a, b, c] = y.ijk(i);
            let p = y.voxel_to_world([a as f64, b as f64, c as f64]);
            let d = bvh.distance(p);
            let l = labels.labels[i] as usize - 1;
            dist[l] = dist[l].min(d);
            let near_face = || faces.closest_point_within(p, clearance).is_some_and(|c| c.0 < clearance);
            if d < clearance || near_face() || bvh.crossing_number(p).is_some_and(|n| n != 0) {
                cleared.push(i);
                by_component[l] += 1;
            }
        }
        let mut elements: Vec<u64> = cells.iter().map(|&c| heart.cell_ids[c as usize]).collect();
        elements.sort_unstable();
        out.push(DefectRegion {
            elements,
            crossing_pairs: *pairs,
            component_distance_mm: dist,
            given_up_voxels: by_component.iter().sum(),
            component_given_up_voxels: by_component,
        });
    }
    for i in cleared {
        y.data[i] = 0;
    }
    nodes.sort_unstable();
    nodes.dedup();
    (out, nodes)
}
