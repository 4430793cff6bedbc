//! Mesh metrics of the paper's Table 2 (DESIGN.md, "Metrics") and the validity checks
//! behind the success flag.
//!
//! * **Dice**: overlap of two masks on the same grid; a closed surface is voxelised on the
//!   y_ca2 grid first (voxel centre inside, exact scanline winding:
//!   [`calcmesh_mesh::voxelize::voxelize_surface`]).
//! * **HD95**, **CD** between two surfaces, from deterministic area-uniform samples
//!   ([`sample_surface`]: stratified over the cumulative area, barycentric coordinates
//!   from a Halton sequence, no random state) and exact point–triangle distances
//!   ([`TriangleBvh`]). HD95: 95th percentile (nearest rank) of the pooled distances
//!   `{d(a, B)} ∪ {d(b, A)}`, as for the segmentation metrics; CD: `½ (mean_a d(a, B) +
//!   mean_b d(b, A))`.
//! * **Surface checks** ([`check_calc_surface`]): closed, oriented, edge-manifold (edges
//!   with more than two triangles are tolerated only where the heart surface has them),
//!   free of self-intersection, every heart-tagged vertex bit-identical to its heart node,
//!   no untagged vertex on the heart surface, every triangle lying on the heart surface a
//!   heart triangle.
//! * **Element quality**: scaled Jacobian (1 for a regular tetrahedron) and dihedral
//!   angles of the calcification tetrahedra.

use calcmesh_mesh::quality::{cross, norm, sub, tet_dihedral_range, tet_scaled_jacobian};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{intersect, topology, TriSurface, Volume, VolumeMesh};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Dice coefficient of two masks on the same grid (`None` when the grids differ or both
/// are empty).
pub fn dice(a: &Volume<u8>, b: &Volume<u8>) -> Option<f64> {
    if a.dims != b.dims || a.affine() != b.affine() {
        return None;
    }
    let (mut inter, mut na, mut nb) = (0u64, 0u64, 0u64);
    for (&x, &y) in a.data.iter().zip(&b.data) {
        let (x, y) = (x != 0, y != 0);
        na += x as u64;
        nb += y as u64;
        inter += (x && y) as u64;
    }
    if na + nb == 0 {
        return None;
    }
    Some(2.0 * inter as f64 / (na + nb) as f64)
}

fn halton(mut i: u64, base: u64) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while i > 0 {
        f /= base as f64;
        r += f * (i % base) as f64;
        i /= base;
    }
    r
}

/// `n` area-uniform points on `s`, deterministic: sample `i` falls in the triangle that
/// covers cumulative area `(i + ½)/n`, at barycentric coordinates from the Halton pair
/// (bases 2, 3) of `i`.
pub fn sample_surface(s: &TriSurface, n: usize) -> Vec<[f64; 3]> {
    let areas: Vec<f64> = (0..s.num_triangles())
        .map(|t| {
            let c = s.corners(t);
            0.5 * norm(cross(sub(c[1], c[0]), sub(c[2], c[0])))
        })
        .collect();
    let mut cum = Vec::with_capacity(areas.len());
    let mut acc = 0.0;
    for a in &areas {
        acc += a;
        cum.push(acc);
    }
    if n == 0 || acc.is_nan() || acc <= 0.0 {
        return Vec::new();
    }
    (0..n)
        .map(|i| {
            let u = (i as f64 + 0.5) / n as f64 * acc;
            let t = cum.partition_point(|&c| c < u).min(cum.len() - 1);
            let c = s.corners(t);
            let r1 = halton(i as u64 + 1, 2).sqrt();
            let r2 = halton(i as u64 + 1, 3);
            let (w0, w1, w2) = (1.0 - r1, r1 * (1.0 - r2), r1 * r2);
            [0, 1, 2].map(|a| w0 * c[0][a] + w1 * c[1][a] + w2 * c[2][a])
        })
        .collect()
}

/// Number of samples for a surface of `area` mm² at `density` samples per mm², between
/// `min` and `max`.
pub fn sample_count(area: f64, density: f64, min: usize, max: usize) -> usize {
    ((area * density).ceil() as usize).clamp(min, max)
}

/// HD95 and CD between two surfaces (see the [module docs](self)), from `n` samples on
/// each; `None` when either is empty.
pub fn surface_distances(a: &TriSurface, b: &TriSurface, n: usize) -> Option<(f64, f64)> {
    let sa = sample_surface(a, n);
    let sb = sample_surface(b, n);
    if sa.is_empty() || sb.is_empty() {
        return None;
    }
    let (ba, bb) = (TriangleBvh::new(a), TriangleBvh::new(b));
    let dab: Vec<f64> = sa.par_iter().map(|&p| bb.distance(p)).collect();
    let dba: Vec<f64> = sb.par_iter().map(|&p| ba.distance(p)).collect();
    let cd = 0.5 * (dab.iter().sum::<f64>() / dab.len() as f64 + dba.iter().sum::<f64>() / dba.len() as f64);
    let mut all: Vec<f64> = dab.into_iter().chain(dba).collect();
    all.sort_by(f64::total_cmp);
    let rank = ((0.95 * all.len() as f64).ceil() as usize).clamp(1, all.len());
    Some((all[rank - 1], cd))
}

/// The result of [`check_calc_surface`] on one closed calcification surface.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SurfaceCheck {
    /// Every edge used equally often in both directions (closed and oriented).
    pub closed_oriented: bool,
    /// Every edge carried by exactly two triangles.
    pub edge_manifold: bool,
    /// Edges with more than two triangles whose two vertices are heart nodes joined by an
    /// edge the heart surface itself carries more than twice (tolerated).
    pub heart_forced_edges: usize,
    /// Other edges with more than two triangles (not tolerated).
    pub bad_non_manifold_edges: usize,
    /// Intersecting triangle pairs.
    pub self_intersections: usize,
    /// Vertices tagged with a heart node whose coordinates differ from the node's.
    pub moved_heart_vertices: usize,
    /// Untagged vertices within `tolerance` of the heart surface.
    pub untagged_vertices_on_heart: usize,
    /// Triangles that are heart-surface triangles.
    pub contact_triangles: usize,
    /// Triangles lying on the heart surface (three heart nodes, centroid on the surface)
    /// that are not heart triangles.
    pub non_heart_contact_triangles: usize,
    /// Signed enclosed volume, mm³ (positive: outward orientation).
    pub enclosed_volume_mm3: f64,
    /// The surface is a cavity of another component (a negative volume is then right);
    /// set by the caller.
    pub cavity: bool,
}

impl SurfaceCheck {
    /// Every required property holds.
    pub fn ok(&self) -> bool {
        self.closed_oriented
            && self.bad_non_manifold_edges == 0
            && self.self_intersections == 0
            && self.moved_heart_vertices == 0
            && self.untagged_vertices_on_heart == 0
            && self.non_heart_contact_triangles == 0
            && (self.enclosed_volume_mm3 > 0.0 || (self.cavity && self.enclosed_volume_mm3 < 0.0))
    }

    /// A one-line description of what failed (empty when [`SurfaceCheck::ok`]).
    pub fn problems(&self) -> String {
        let mut p = Vec::new();
        if !self.closed_oriented {
            p.push("not closed/oriented".to_string());
        }
        if self.bad_non_manifold_edges > 0 {
            p.push(format!("{} non-manifold edge(s)", self.bad_non_manifold_edges));
        }
        if self.self_intersections > 0 {
            p.push(format!("{} self-intersecting pair(s)", self.self_intersections));
        }
        if self.moved_heart_vertices > 0 {
            p.push(format!("{} moved heart vertices", self.moved_heart_vertices));
        }
        if self.untagged_vertices_on_heart > 0 {
            p.push(format!("{} new vertices on the heart surface", self.untagged_vertices_on_heart));
        }
        if self.non_heart_contact_triangles > 0 {
            p.push(format!("{} contact triangles that are not heart faces", self.non_heart_contact_triangles));
        }
        if !(self.enclosed_volume_mm3 > 0.0 || (self.cavity && self.enclosed_volume_mm3 < 0.0)) {
            p.push(format!("enclosed volume {:.3e}", self.enclosed_volume_mm3));
        }
        p.join(", ")
    }
}

/// What [`check_calc_surface`] needs to know about the heart, built once.
pub struct HeartIndex<'a> {
    heart: &'a VolumeMesh,
    /// Heart surface triangles as sorted heart-node triples.
    triangles: Vec<[u32; 3]>,
    /// Heart surface edges (sorted heart-node pairs) with their triangle counts.
    edge_count: HashMap<[u32; 2], u32>,
    /// BVH of the heart surface.
    pub bvh: TriangleBvh,
}

impl<'a> HeartIndex<'a> {
    /// Indexes `heart_surface` (whose `vertex_node` maps vertices to `heart` nodes).
    pub fn new(heart: &'a VolumeMesh, heart_surface: &TriSurface) -> HeartIndex<'a> {
        let vn: Vec<u32> =
            heart_surface.vertex_node.clone().unwrap_or_else(|| (0..heart_surface.num_vertices() as u32).collect());
        let mut triangles: Vec<[u32; 3]> = heart_surface
            .triangles
            .iter()
            .map(|t| {
                let mut k = t.map(|v| vn[v as usize]);
                k.sort_unstable();
                k
            })
            .collect();
        triangles.sort_unstable();
        let mut edge_count = HashMap::new();
        for t in &triangles {
            for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[0], t[2])] {
                *edge_count.entry([a, b]).or_insert(0) += 1;
            }
        }
        HeartIndex { heart, triangles, edge_count, bvh: TriangleBvh::new(heart_surface) }
    }

    /// True when the sorted heart-node triple is a heart surface triangle.
    pub fn is_heart_triangle(&self, mut nodes: [u32; 3]) -> bool {
        nodes.sort_unstable();
        self.triangles.binary_search(&nodes).is_ok()
    }
}

/// Checks one closed calcification surface against the heart (see [`SurfaceCheck`]).
/// `tolerance` (mm) is the distance below which an untagged vertex counts as lying on the
/// heart surface.
pub fn check_calc_surface(s: &TriSurface, heart: &HeartIndex<'_>, tolerance: f64) -> SurfaceCheck {
    let mut c = SurfaceCheck::default();
    let rep = topology::check_surface(s);
    c.closed_oriented = rep.closed && rep.oriented && rep.num_invalid_triangles == 0 && rep.num_triangles > 0;
    c.edge_manifold = rep.edge_manifold;
    c.enclosed_volume_mm3 = rep.enclosed_volume;
    let vn: Vec<u32> = s.vertex_node.clone().unwrap_or_else(|| vec![NO_NODE; s.num_vertices()]);
    if !rep.edge_manifold {
        let em = topology::EdgeMap::new(s);
        for e in 0..em.num_edges() {
            if em.count(e) <= 2 {
                continue;
            }
            let [a, b] = em.edge(e);
            let (ha, hb) = (vn[a as usize], vn[b as usize]);
            let forced = ha != NO_NODE
                && hb != NO_NODE
                && heart.edge_count.get(&[ha.min(hb), ha.max(hb)]).is_some_and(|&n| n > 2);
            if forced {
                c.heart_forced_edges += 1;
            } else {
                c.bad_non_manifold_edges += 1;
            }
        }
    }
    c.self_intersections = intersect::self_intersections(s).len();
    for (v, p) in s.vertices.iter().enumerate() {
        let n = vn[v];
        if n != NO_NODE {
            if heart.heart.nodes.get(n as usize) != Some(p) {
                c.moved_heart_vertices += 1;
            }
        } else if heart.bvh.distance(*p) <= tolerance {
            c.untagged_vertices_on_heart += 1;
        }
    }
    for t in &s.triangles {
        let h = t.map(|v| vn[v as usize]);
        if h.contains(&NO_NODE) {
            continue;
        }
        if heart.is_heart_triangle(h) {
            c.contact_triangles += 1;
            continue;
        }
        let p = t.map(|v| s.vertices[v as usize]);
        let cen = [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a]) / 3.0);
        if heart.bvh.distance(cen) <= tolerance {
            c.non_heart_contact_triangles += 1;
        }
    }
    c
}

/// Quality of a set of tetrahedra.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct TetQuality {
    /// Number of tetrahedra.
    pub count: usize,
    /// Mean scaled Jacobian.
    pub mean_scaled_jacobian: f64,
    /// Minimum scaled Jacobian.
    pub min_scaled_jacobian: f64,
    /// Minimum dihedral angle, degrees.
    pub min_dihedral_deg: f64,
    /// Maximum dihedral angle, degrees.
    pub max_dihedral_deg: f64,
    /// Tetrahedra with non-positive volume.
    pub inverted: usize,
}

/// Quality of `tets` over `nodes`.
pub fn tet_quality(nodes: &[[f64; 3]], tets: &[[u32; 4]]) -> TetQuality {
    if tets.is_empty() {
        return TetQuality::default();
    }
    let q: Vec<(f64, f64, f64, bool)> = tets
        .par_iter()
        .map(|t| {
            let p = t.map(|v| nodes[v as usize]);
            let sj = tet_scaled_jacobian(p);
            let (lo, hi) = tet_dihedral_range(p);
            let vol = calcmesh_mesh::tet::orient(p[0], p[1], p[2], p[3]);
            (sj, lo, hi, vol <= 0.0)
        })
        .collect();
    TetQuality {
        count: tets.len(),
        mean_scaled_jacobian: q.iter().map(|x| x.0).sum::<f64>() / q.len() as f64,
        min_scaled_jacobian: q.iter().map(|x| x.0).fold(f64::INFINITY, f64::min),
        min_dihedral_deg: q.iter().map(|x| x.1).fold(f64::INFINITY, f64::min),
        max_dihedral_deg: q.iter().map(|x| x.2).fold(f64::NEG_INFINITY, f64::max),
        inverted: q.iter().filter(|x| x.3).count(),
    }
}

/// How many sliver tetrahedra [`slivers`] lists.
pub const SLIVERS_LISTED: usize = 10;

/// One calcification tetrahedron with a small dihedral angle, as the report lists it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SliverTet {
    /// Its element id in the output mesh.
    pub element_id: u64,
    /// Smallest dihedral angle, degrees.
    pub min_dihedral_deg: f64,
    /// Largest dihedral angle, degrees.
    pub max_dihedral_deg: f64,
    /// Scaled Jacobian.
    pub scaled_jacobian: f64,
    /// Centroid, mm, in the heart mesh's frame.
    pub centroid_mm: [f64; 3],
    /// Corners that are heart nodes (0–4). With three or four, the heart's faces fix most
    /// of its shape.
    pub heart_corners: u8,
}

/// The calcification tetrahedra whose smallest dihedral angle is below a bound.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Slivers {
    /// The bound, degrees (0: none counted).
    pub below_deg: f64,
    /// How many there are.
    pub count: usize,
    /// The element set that holds them in the output mesh, when one was written.
    pub element_set: Option<String>,
    /// The worst [`SLIVERS_LISTED`], smallest dihedral angle first (ties: element id).
    pub worst: Vec<SliverTet>,
}

/// Indices of the tetrahedra whose smallest dihedral angle is below `below_deg`, in index
/// order (none when `below_deg` ≤ 0).
pub fn sliver_tets(nodes: &[[f64; 3]], tets: &[[u32; 4]], below_deg: f64) -> Vec<usize> {
    if below_deg <= 0.0 {
        return Vec::new();
    }
    (0..tets.len())
        .into_par_iter()
        .filter(|&i| tet_dihedral_range(tets[i].map(|v| nodes[v as usize])).0 < below_deg)
        .collect()
}

/// The [`Slivers`] of `tets` (tetrahedron `i` is element `first_element_id + i`; a corner
/// `v` is a heart node when `heart_node[v] != NO_NODE`).
pub fn slivers(
    nodes: &[[f64; 3]],
    tets: &[[u32; 4]],
    heart_node: &[u32],
    first_element_id: u64,
    below_deg: f64,
    element_set: Option<String>,
) -> Slivers {
    let idx = sliver_tets(nodes, tets, below_deg);
    let mut worst: Vec<SliverTet> = idx
        .iter()
        .map(|&i| {
            let t = tets[i];
            let p = t.map(|v| nodes[v as usize]);
            let (lo, hi) = tet_dihedral_range(p);
            SliverTet {
                element_id: first_element_id + i as u64,
                min_dihedral_deg: lo,
                max_dihedral_deg: hi,
                scaled_jacobian: tet_scaled_jacobian(p),
                centroid_mm: [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a] + p[3][a]) / 4.0),
                heart_corners: t.iter().filter(|&&v| heart_node.get(v as usize).is_some_and(|&h| h != NO_NODE)).count()
                    as u8,
            }
        })
        .collect();
    worst.sort_by(|a, b| a.min_dihedral_deg.total_cmp(&b.min_dihedral_deg).then(a.element_id.cmp(&b.element_id)));
    worst.truncate(SLIVERS_LISTED);
    Slivers {
        below_deg: below_deg.max(0.0),
        count: idx.len(),
        element_set: element_set.filter(|_| !idx.is_empty()),
        worst,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::Affine;

    fn cube(lo: f64, hi: f64) -> TriSurface {
        let v = (0..8)
            .map(|c| {
                [if c & 1 == 0 { lo } else { hi }, if c & 2 == 0 { lo } else { hi }, if c & 4 == 0 { lo } else { hi }]
            })
            .collect();
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let mut t = Vec::new();
        for q in quads {
            t.push([q[0], q[1], q[2]]);
            t.push([q[0], q[2], q[3]]);
        }
        TriSurface::new(v, t)
    }

    #[test]
    fn samples_are_deterministic_area_uniform_and_on_the_surface() {
        let c = cube(0.0, 2.0);
        let a = sample_surface(&c, 6000);
        assert_eq!(a, sample_surface(&c, 6000));
        // each face gets about a sixth
        let on_x0 = a.iter().filter(|p| p[0] == 0.0).count();
        assert!((on_x0 as f64 - 1000.0).abs() < 30.0, "{on_x0}");
        let bvh = TriangleBvh::new(&c);
        assert!(a.iter().all(|&p| bvh.distance(p) < 1e-12));
    }

    #[test]
    fn distances_between_nested_cubes_are_their_gap() {
        let (hd, cd) = surface_distances(&cube(0.0, 2.0), &cube(0.0, 2.0), 2000).unwrap();
        assert!(hd < 1e-12 && cd < 1e-12);
        let (hd, cd) = surface_distances(&cube(0.0, 4.0), &cube(1.0, 3.0), 4000).unwrap();
        // inner → outer: exactly 1; outer → inner: ≥ 1 (corners farther)
        assert!((1.0..1.8).contains(&hd), "{hd}");
        assert!(cd > 1.0 && cd < 1.4, "{cd}");
    }

    #[test]
    fn dice_of_a_mask_with_itself_is_one_and_disjoint_is_zero() {
        let a = Volume::from_fn([4, 4, 4], Affine::IDENTITY, |i, _, _| (i < 2) as u8);
        let b = Volume::from_fn([4, 4, 4], Affine::IDENTITY, |i, _, _| (i >= 2) as u8);
        assert_eq!(dice(&a, &a), Some(1.0));
        assert_eq!(dice(&a, &b), Some(0.0));
        let c = Volume::from_fn([4, 4, 5], Affine::IDENTITY, |_, _, _| 1u8);
        assert_eq!(dice(&a, &c), None);
    }

    #[test]
    fn quality_of_a_regular_tet_is_perfect() {
        let s = 1.0 / 2f64.sqrt();
        let nodes = vec![[1.0, 0.0, -s], [-1.0, 0.0, -s], [0.0, 1.0, s], [0.0, -1.0, s]];
        let mut t = [0u32, 1, 2, 3];
        if calcmesh_mesh::tet::orient(nodes[0], nodes[1], nodes[2], nodes[3]) < 0.0 {
            t.swap(1, 2);
        }
        let q = tet_quality(&nodes, &[t]);
        assert!((q.mean_scaled_jacobian - 1.0).abs() < 1e-9);
        assert!((q.min_dihedral_deg - 70.528_779).abs() < 1e-4);
        assert_eq!(q.inverted, 0);
    }
}
