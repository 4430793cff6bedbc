//! A member's new triangulation from its clusters (see the module docs of `remesh`,
//! steps 3 and 4): the clusters' vertices placed, the triangles of three distinct clusters counted
//! with their sign, and the finished member surface.

use super::context::SolidCtx;
use super::surface::{bg_node_of, vertex_node_of};
use crate::dmtet::CalcSurface;
use calcmesh_mesh::surface::NO_NODE;
use std::collections::HashMap;

/// Per member of a round in progress: the previous surface (subdivided) and its clustering.
pub(super) struct Work {
    /// The previous round's surface, subdivided; its first `num_prev` vertices are the
    /// previous round's vertices, in order.
    pub(super) prev: CalcSurface,
    /// Per vertex of `prev`: the previous-round vertices of the smallest previous-round
    /// simplex it lies in (itself; an edge's two ends; a triangle's corners), `u32::MAX`
    /// padded.
    pub(super) home: Vec<[u32; 3]>,
    pub(super) cluster: Vec<u32>,
    pub(super) num_clusters: usize,
    /// Per cluster: it is a fixed vertex's (never merged with anything by ACVD).
    pub(super) locked: Vec<bool>,
    /// Per cluster: the previous-round vertex it stands for exactly (a fixed vertex, or a
    /// cluster reverted by the repair), else `u32::MAX`.
    pub(super) pinned: Vec<u32>,
    pub(super) rho: Vec<f64>,
    /// Vertices that are non-manifold in `prev` (exempt from the fan check).
    pub(super) nonmanifold: Vec<bool>,
}

/// The triangulation of one member from its clusters.
pub(super) struct Tri {
    pub(super) tris: Vec<[u32; 3]>,
    /// The `prev` triangle each came from (same orientation).
    pub(super) src: Vec<u32>,
    /// Cluster positions.
    pub(super) pos: Vec<[f64; 3]>,
    /// Per cluster: the `prev` vertex it is exactly (single-vertex or pinned cluster), else
    /// `u32::MAX`. Triangles of exact clusters only are pieces of the previous surface.
    pub(super) rep: Vec<u32>,
    /// Clusters flagged bad.
    pub(super) bad: Vec<bool>,
    /// Bad-triangle counts by [`FLAG_NAMES`].
    pub(super) why: [usize; 7],
}

impl Tri {
    pub(super) fn is_new(&self, t: usize) -> bool {
        self.tris[t].iter().any(|&c| self.rep[c as usize] == u32::MAX)
    }

    pub(super) fn flag(&mut self, t: usize) {
        for c in self.tris[t] {
            self.bad[c as usize] = true;
        }
    }
}

/// What the repair counts, in `RoundStats::flags` order.
pub const FLAG_NAMES: [&str; 7] = [
    "vertex_on_heart",
    "double_triangle",
    "non_manifold_edge",
    "lost_cluster",
    "non_manifold_vertex",
    "flipped",
    "intersection",
];

/// Per cluster of a [`Work`]: vertex count, area (mass), area-weighted moment, and its
/// smallest vertex.
struct ClusterSums {
    size: Vec<u32>,
    mass: Vec<f64>,
    moment: Vec<[f64; 3]>,
    first: Vec<u32>,
}

/// `(sorted triple, net signed multiplicity, first source triangle of each orientation)`
/// of the triangles of three distinct clusters.
type SignedTriangle = ([u32; 3], i32, [u32; 2]);

impl Work {
    /// The triangulation of this member from its clusters, with the clusters that a vertex
    /// on the heart or a doubled triangle makes bad.
    pub(super) fn triangulate(&self, ctx: &SolidCtx, member: usize, project: bool) -> Tri {
        let nc = self.num_clusters;
        let sums = self.cluster_sums();
        let rep = self.exact_vertices(&sums);
        let mut bad = vec![false; nc];
        let mut why = [0usize; 7];
        let pos = self.positions(ctx, member, project, &sums, &rep, &mut bad, &mut why);
        let entries = self.signed_triangles();
        let mut tris = Vec::with_capacity(entries.len());
        let mut src = Vec::with_capacity(entries.len());
        for (k, net, first) in entries {
            match net {
                0 => {}
                1 => {
                    tris.push(k);
                    src.push(first[0]);
                }
                -1 => {
                    tris.push([k[0], k[2], k[1]]);
                    src.push(first[1]);
                }
                _ => {
                    // the same triangle twice: clusters meeting at two places
                    why[1] += 1;
                    for c in k {
                        bad[c as usize] = true;
                    }
                }
            }
        }
        Tri { tris, src, pos, rep, bad, why }
    }

    /// The sums of every cluster over `prev`'s vertices.
    fn cluster_sums(&self) -> ClusterSums {
        let nc = self.num_clusters;
        let s = &self.prev.surface;
        let mut size = vec![0u32; nc];
        let mut mass = vec![0.0; nc];
        let mut moment = vec![[0.0; 3]; nc];
        let mut first = vec![u32::MAX; nc];
        for v in 0..s.num_vertices() {
            let c = self.cluster[v] as usize;
            size[c] += 1;
            mass[c] += self.rho[v];
            for k in 0..3 {
                moment[c][k] += self.rho[v] * s.vertices[v][k];
            }
            if first[c] == u32::MAX {
                first[c] = v as u32;
            }
        }
        ClusterSums { size, mass, moment, first }
    }

    /// Per cluster: the `prev` vertex it is exactly (a pinned cluster's, a single-vertex
    /// cluster's), else `u32::MAX`.
    fn exact_vertices(&self, sums: &ClusterSums) -> Vec<u32> {
        let (size, first) = (&sums.size, &sums.first);
        (0..self.num_clusters)
            .map(|c| {
                if self.pinned[c] != u32::MAX {
                    self.pinned[c]
                } else if size[c] == 1 {
                    first[c]
                } else {
                    u32::MAX
                }
            })
            .collect()
    }

    /// Per cluster: its vertex (see the module docs of `remesh`, step 4), the cluster
    /// marked bad (`why[0]`) when it lies on the heart.
    #[allow(clippy::too_many_arguments)]
    fn positions(
        &self,
        ctx: &SolidCtx,
        member: usize,
        project: bool,
        sums: &ClusterSums,
        rep: &[u32],
        bad: &mut [bool],
        why: &mut [usize; 7],
    ) -> Vec<[f64; 3]> {
        let s = &self.prev.surface;
        let (size, mass, moment) = (&sums.size, &sums.mass, &sums.moment);
        (0..self.num_clusters)
            .map(|c| {
                if rep[c] != u32::MAX {
                    return s.vertices[rep[c] as usize];
                }
                if size[c] == 0 {
                    return [0.0; 3];
                }
                let g = moment[c].map(|x| x / mass[c]);
                let mut p = g;
                if project {
                    if let Some((_, t, q)) = ctx.free_bvh[member].closest_point(g) {
                        let inp = &ctx.inputs[member].surface;
                        let corner = inp.corners(ctx.free_tris[member][t as usize] as usize).contains(&q);
                        if !corner && !ctx.on_or_in_tissue(q) {
                            p = q;
                        }
                    }
                }
                if ctx.on_or_in_tissue(p) {
                    bad[c] = true;
                    why[0] += 1;
                }
                p
            })
            .collect()
    }

    /// The triangles of `prev` whose corners lie in three distinct clusters, accumulated by
    /// sorted triple with their signed multiplicity (a 2-chain: a wiggly cluster boundary
    /// gives pairs that cancel), in order of first appearance.
    fn signed_triangles(&self) -> Vec<SignedTriangle> {
        let s = &self.prev.surface;
        let mut index: HashMap<[u32; 3], usize> = HashMap::new();
        // (sorted triple, net multiplicity, first source of each orientation)
        let mut entries: Vec<SignedTriangle> = Vec::new();
        for (t, tri) in s.triangles.iter().enumerate() {
            let c = tri.map(|v| self.cluster[v as usize]);
            if c[0] == c[1] || c[1] == c[2] || c[0] == c[2] {
                continue;
            }
            let mut k = c;
            k.sort_unstable();
            // orientation: +1 when c is an even permutation of k
            let even =
                (c[0] == k[0] && c[1] == k[1]) || (c[0] == k[1] && c[1] == k[2]) || (c[0] == k[2] && c[1] == k[0]);
            let i = *index.entry(k).or_insert_with(|| {
                entries.push((k, 0, [u32::MAX; 2]));
                entries.len() - 1
            });
            let e = &mut entries[i];
            e.1 += if even { 1 } else { -1 };
            let slot = &mut e.2[if even { 0 } else { 1 }];
            if *slot == u32::MAX {
                *slot = t as u32;
            }
        }
        entries
    }
}

/// Tangential relaxation of the non-exact cluster vertices of `t` (Jacobi steps: the mean
/// of the neighbours, projected onto the member's input free triangles; a step that would
/// put a vertex on the heart is not taken).
pub(super) fn relax(t: &mut Tri, ctx: &SolidCtx, member: usize, steps: usize) {
    if steps == 0 {
        return;
    }
    let nc = t.pos.len();
    let mut nb: Vec<Vec<u32>> = vec![Vec::new(); nc];
    for tri in &t.tris {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            nb[a as usize].push(b);
            nb[b as usize].push(a);
        }
    }
    for l in nb.iter_mut() {
        l.sort_unstable();
        l.dedup();
    }
    for _ in 0..steps {
        let next: Vec<[f64; 3]> = (0..nc)
            .map(|c| {
                if t.rep[c] != u32::MAX || nb[c].is_empty() {
                    return t.pos[c];
                }
                let mut g = [0.0; 3];
                for &d in &nb[c] {
                    for k in 0..3 {
                        g[k] += t.pos[d as usize][k];
                    }
                }
                let g = g.map(|x| x / nb[c].len() as f64);
                match ctx.free_bvh[member].closest_point(g) {
                    Some((_, _, q)) if !ctx.on_or_in_tissue(q) => q,
                    _ => t.pos[c],
                }
            })
            .collect();
        t.pos = next;
    }
}

/// The member surface of a finished round: used clusters in order of their smallest vertex.
pub(super) fn build_member(w: &Work, t: &Tri) -> CalcSurface {
    let nc = w.num_clusters;
    let s = &w.prev.surface;
    let mut first = vec![u32::MAX; nc];
    for v in (0..s.num_vertices()).rev() {
        first[w.cluster[v] as usize] = v as u32;
    }
    let mut used = vec![false; nc];
    for tri in &t.tris {
        for &c in tri {
            used[c as usize] = true;
        }
    }
    let mut order: Vec<usize> = (0..nc).filter(|&c| used[c]).collect();
    order.sort_by_key(|&c| first[c]);
    let mut new_index = vec![u32::MAX; nc];
    for (i, &c) in order.iter().enumerate() {
        new_index[c] = i as u32;
    }
    let mut out = CalcSurface { solid: w.prev.solid, ..Default::default() };
    let mut vn = Vec::with_capacity(order.len());
    for &c in &order {
        out.surface.vertices.push(t.pos[c]);
        if t.rep[c] != u32::MAX {
            let v = t.rep[c] as usize;
            vn.push(vertex_node_of(&w.prev, v));
            out.bg_node.push(bg_node_of(&w.prev, v));
        } else {
            vn.push(NO_NODE);
            out.bg_node.push(NO_NODE);
        }
    }
    out.surface.vertex_node = Some(vn);
    for (k, tri) in t.tris.iter().enumerate() {
        out.surface.triangles.push(tri.map(|c| new_index[c as usize]));
        out.contact.push(w.prev.contact.get(t.src[k] as usize).copied().unwrap_or(false));
    }
    out
}
