//! What a round needs to know about a solid's input (round 0) and its surroundings, and
//! how far a candidate is from that input.

use super::surface::{bbox_of, bg_node_of, combine_plain, euler_and_components, vertex_node_of};
use crate::dmtet::CalcSurface;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{topology, TriSurface};
use std::collections::HashMap;

/// What a round needs to know about the solid's input (round 0) and its surroundings.
pub(super) struct SolidCtx<'a> {
    /// Index of the solid (for the seeds).
    pub(super) index: usize,
    /// The input surfaces of the members.
    pub(super) inputs: Vec<CalcSurface>,
    /// Per member: BVH of the input's free (non-contact) triangles, for the projection.
    pub(super) free_bvh: Vec<TriangleBvh>,
    /// Per member: the input triangle of each triangle of `free_bvh`.
    pub(super) free_tris: Vec<Vec<u32>>,
    /// Per member: Euler characteristic and edge-connected components of the input.
    pub(super) topo: Vec<(i64, usize)>,
    /// All members' input triangles (distances).
    pub(super) input_bvh: TriangleBvh,
    /// Sample points of the input: its vertices.
    pub(super) input_points: Vec<[f64; 3]>,
    /// Signed enclosed volume of the input, per member.
    pub(super) volumes: Vec<f64>,
    /// Background nodes shared by two members (sorted): such vertices are fixed.
    pub(super) shared_bg: Vec<u32>,
    /// The heart surface near the solid (`vertex_node` = heart nodes).
    pub(super) heart_patch: TriSurface,
    /// Its BVH.
    pub(super) heart_bvh: TriangleBvh,
    /// The whole (closed) heart surface's BVH, for inside tests.
    pub(super) tissue: &'a TriangleBvh,
    /// The y_ca2 spacing, mm.
    pub(super) spacing: f64,
}

impl<'a> SolidCtx<'a> {
    /// The context of the solid `index` (its first component) whose members' input
    /// surfaces are `inputs`: `heart_surface` with its BVH `tissue`, `spacing` the y_ca2
    /// spacing, mm.
    pub(super) fn new(
        index: usize,
        inputs: Vec<CalcSurface>,
        heart_surface: &TriSurface,
        tissue: &'a TriangleBvh,
        spacing: f64,
    ) -> SolidCtx<'a> {
        let free_tris: Vec<Vec<u32>> = inputs
            .iter()
            .map(|c| {
                (0..c.surface.num_triangles() as u32)
                    .filter(|&t| !c.contact.get(t as usize).copied().unwrap_or(false))
                    .collect()
            })
            .collect();
        let free_bvh = inputs
            .iter()
            .zip(&free_tris)
            .map(|(c, ft)| {
                let tris: Vec<[u32; 3]> = ft.iter().map(|&t| c.surface.triangles[t as usize]).collect();
                TriangleBvh::from_slices(&c.surface.vertices, &tris)
            })
            .collect();
        let topo = inputs.iter().map(|c| euler_and_components(&c.surface)).collect();
        let all = combine_plain(inputs.iter().map(|c| &c.surface));
        let input_bvh = TriangleBvh::new(&all);
        let volumes = inputs.iter().map(|c| topology::enclosed_volume(&c.surface)).collect();
        let mut bgs: Vec<(u32, usize)> = Vec::new();
        for (m, c) in inputs.iter().enumerate() {
            let mut own: Vec<u32> =
                (0..c.surface.num_vertices()).map(|v| bg_node_of(c, v)).filter(|&b| b != NO_NODE).collect();
            own.sort_unstable();
            own.dedup();
            bgs.extend(own.into_iter().map(|b| (b, m)));
        }
        bgs.sort_unstable();
        let mut shared_bg: Vec<u32> = bgs.windows(2).filter(|w| w[0].0 == w[1].0).map(|w| w[0].0).collect();
        shared_bg.dedup();
        // heart triangles whose boxes meet the solid's box (padded)
        let (mut lo, mut hi) = bbox_of(all.vertices.iter().copied());
        for k in 0..3 {
            lo[k] -= 2.0 * spacing;
            hi[k] += 2.0 * spacing;
        }
        let ids = tissue.triangles_overlapping_box(lo, hi);
        let mut heart_patch = TriSurface { vertex_node: Some(Vec::new()), ..Default::default() };
        let hvn = heart_surface.vertex_node.as_ref();
        let mut local: HashMap<u32, u32> = HashMap::new();
        for &t in &ids {
            let tri = heart_surface.triangles[t as usize].map(|v| {
                *local.entry(v).or_insert_with(|| {
                    heart_patch.vertices.push(heart_surface.vertices[v as usize]);
                    heart_patch.vertex_node.as_mut().unwrap().push(hvn.map_or(v, |n| n[v as usize]));
                    (heart_patch.vertices.len() - 1) as u32
                })
            });
            heart_patch.triangles.push(tri);
        }
        let heart_bvh = TriangleBvh::new(&heart_patch);
        SolidCtx {
            index,
            input_points: all.vertices.clone(),
            inputs,
            free_bvh,
            free_tris,
            topo,
            input_bvh,
            volumes,
            shared_bg,
            heart_patch,
            heart_bvh,
            tissue,
            spacing,
        }
    }

    /// True when `p` may not be a calcification vertex: on the heart surface (within
    /// `1e-6` spacings) or inside the tissue (exact crossing number of the whole heart
    /// surface, tested within 4 spacings of the heart, where a vertex can be inside; an
    /// undecidable test counts as inside).
    pub(super) fn on_or_in_tissue(&self, p: [f64; 3]) -> bool {
        let d = self.heart_bvh.distance(p);
        d <= 1e-6 * self.spacing || d <= 4.0 * self.spacing && self.tissue.crossing_number(p).is_none_or(|n| n != 0)
    }

    /// Which vertices of `c` are fixed (see the module docs of `remesh`, step 1;
    /// non-manifold vertices are added by the clustering).
    pub(super) fn fixed_vertices(&self, c: &CalcSurface) -> Vec<bool> {
        let mut fixed: Vec<bool> = (0..c.surface.num_vertices())
            .map(|v| {
                vertex_node_of(c, v) != NO_NODE || {
                    let b = bg_node_of(c, v);
                    b != NO_NODE && self.shared_bg.binary_search(&b).is_ok()
                }
            })
            .collect();
        for (t, tri) in c.surface.triangles.iter().enumerate() {
            if c.contact.get(t).copied().unwrap_or(false) {
                for &v in tri {
                    fixed[v as usize] = true;
                }
            }
        }
        fixed
    }
}

/// Fidelity of candidate surfaces to the solid's input: (largest distance, mean symmetric
/// distance) in mm and the relative volume change.
pub(super) fn fidelity(ctx: &SolidCtx, cand: &[CalcSurface]) -> [f64; 3] {
    let all = combine_plain(cand.iter().map(|c| &c.surface));
    let bvh = TriangleBvh::new(&all);
    let d_in: Vec<f64> = ctx.input_points.iter().map(|&p| bvh.distance(p)).collect();
    let mut d_out = Vec::with_capacity(4 * all.num_triangles());
    for t in 0..all.num_triangles() {
        let c = all.corners(t);
        let cen = [0, 1, 2].map(|a| (c[0][a] + c[1][a] + c[2][a]) / 3.0);
        d_out.push(ctx.input_bvh.distance(cen));
        for k in 0..3 {
            let m = [0, 1, 2].map(|a| 0.5 * (c[k][a] + c[(k + 1) % 3][a]));
            d_out.push(ctx.input_bvh.distance(m));
        }
    }
    let max = d_in.iter().chain(&d_out).fold(0.0f64, |a, &b| a.max(b));
    let mean = 0.5
        * (d_in.iter().sum::<f64>() / d_in.len().max(1) as f64 + d_out.iter().sum::<f64>() / d_out.len().max(1) as f64);
    let v0: f64 = ctx.volumes.iter().sum();
    let v1: f64 = cand.iter().map(|c| topology::enclosed_volume(&c.surface)).sum();
    let change = if v0.abs() > 0.0 { ((v1 - v0) / v0).abs() } else { 0.0 };
    [max, mean, change]
}
