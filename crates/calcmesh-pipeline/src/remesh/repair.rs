//! The repair of a round (see the module docs of `remesh`, step 5): the clusters of bad
//! new triangles found (topology, geometry, intersections) and reverted to the previous
//! round's vertices.

use super::build::{Tri, Work};
use super::context::SolidCtx;
use super::surface::{merge_key, merged_vertex, one_ring, tri_normal, vertex_triangles, MergeKey};
use calcmesh_mesh::quality::{dot, norm, sub};
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::topology::EdgeMap;
use calcmesh_mesh::{intersect, TriSurface};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Repair statistics of rounds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoundStats {
    /// Repair passes (beyond the first triangulation of each round).
    pub passes: usize,
    /// Bad triangles (or clusters) found, by `FLAG_NAMES`.
    pub flags: [usize; 7],
}

impl Work {
    /// Flags the clusters of bad triangles (topology and geometry of this member).
    pub(super) fn check(&self, t: &mut Tri) {
        let nc = self.num_clusters;
        let s = &self.prev.surface;
        // edges: two triangles, or more between fixed vertices only (the input had them)
        let em = EdgeMap::from_triangles(nc, &t.tris);
        for e in 0..em.num_edges() {
            let [a, b] = em.edge(e);
            let ok2 = em.count(e) == 2 && em.directed_counts(e) == (1, 1);
            if !(ok2 || self.locked[a as usize] && self.locked[b as usize]) {
                t.why[2] += 1;
                for &k in em.triangles(e) {
                    t.flag(k as usize);
                }
            }
        }
        // fans and lost clusters
        let (off, inc) = vertex_triangles(nc, &t.tris);
        let mut buf = Vec::new();
        let mut members: Vec<Vec<u32>> = vec![Vec::new(); nc];
        for v in 0..s.num_vertices() {
            members[self.cluster[v] as usize].push(v as u32);
        }
        for c in 0..nc {
            if members[c].is_empty() {
                continue;
            }
            let i = &inc[off[c] as usize..off[c + 1] as usize];
            if i.is_empty() {
                // lost: flag it and its neighbours' clusters
                t.bad[c] = true;
                t.why[3] += 1;
                for &v in &members[c] {
                    self.flag_neighbours(v as usize, &mut t.bad);
                }
                continue;
            }
            let exempt = t.rep[c] != u32::MAX && self.nonmanifold[t.rep[c] as usize];
            if !exempt && !one_ring(c as u32, i, &t.tris, &mut buf) {
                t.why[4] += 1;
                for &k in i {
                    t.flag(k as usize);
                }
            }
        }
        // geometry of new triangles: not degenerate, not flipped against the source
        let h2 = {
            let mut m = 0.0;
            for tri in &s.triangles {
                let d = sub(s.vertices[tri[0] as usize], s.vertices[tri[1] as usize]);
                m += dot(d, d);
            }
            m / s.num_triangles().max(1) as f64
        };
        for k in 0..t.tris.len() {
            if !t.is_new(k) {
                continue;
            }
            let n = tri_normal(t.tris[k].map(|c| t.pos[c as usize]));
            let ns = tri_normal(s.corners(t.src[k] as usize));
            if norm(n) <= 1e-9 * h2 || dot(n, ns) <= 0.0 {
                t.why[5] += 1;
                t.flag(k);
            }
        }
    }

    fn flag_neighbours(&self, v: usize, bad: &mut [bool]) {
        for tri in &self.prev.surface.triangles {
            if tri.contains(&(v as u32)) {
                for &w in tri {
                    bad[self.cluster[w as usize] as usize] = true;
                }
            }
        }
    }

    /// Reverts the flagged clusters that are not exact: each previous-round vertex in one
    /// becomes a pinned cluster of its own, each subdivision point joins the cluster of
    /// one of its home vertices (one from the same cluster when it can). Within a
    /// previous triangle whose corners are all pinned this is a Sperner labelling, so the
    /// triangulation there is the previous triangle again. Returns how many clusters.
    pub(super) fn revert(&mut self, bad: &[bool], rep: &[u32]) -> usize {
        let old: Vec<u32> = self.cluster.clone();
        let is_reverted = |c: u32| bad[c as usize] && rep[c as usize] == u32::MAX;
        let mut n = 0;
        let mut seen = vec![false; self.num_clusters];
        for v in 0..self.cluster.len() {
            let c = old[v];
            if !is_reverted(c) {
                continue;
            }
            if !seen[c as usize] {
                seen[c as usize] = true;
                n += 1;
            }
            if self.home[v][0] == v as u32 {
                self.cluster[v] = self.num_clusters as u32;
                self.num_clusters += 1;
                self.locked.push(false);
                self.pinned.push(v as u32);
            }
        }
        for v in 0..self.cluster.len() {
            let c = old[v];
            if !is_reverted(c) || self.home[v][0] == v as u32 {
                continue;
            }
            let h = self.home[v];
            let pick = h.iter().copied().filter(|&x| x != u32::MAX).find(|&x| old[x as usize] == c).unwrap_or(h[0]);
            self.cluster[v] = self.cluster[pick as usize];
        }
        n
    }
}

/// Flags clusters of new triangles that meet another triangle of the solid or the heart
/// surface away from the vertices they share (pairs of unchanged triangles are left
/// alone: they were there before).
pub(super) fn intersection_flags(work: &[Work], tris: &mut [Tri], ctx: &SolidCtx) {
    let mut s = TriSurface::default();
    let mut keys: HashMap<MergeKey, u32> = HashMap::new();
    // owner of each combined triangle: (member, triangle) or heart (member = MAX)
    let mut owner: Vec<(u32, u32)> = Vec::new();
    for (m, (w, t)) in work.iter().zip(tris.iter()).enumerate() {
        let map: Vec<u32> = (0..w.num_clusters)
            .map(|c| {
                let key = if t.rep[c] != u32::MAX {
                    let v = t.rep[c] as usize;
                    merge_key(&w.prev, v)
                } else {
                    None
                };
                merged_vertex(&mut s, &mut keys, key, t.pos[c])
            })
            .collect();
        for (k, tri) in t.tris.iter().enumerate() {
            if w.prev.contact.get(t.src[k] as usize).copied().unwrap_or(false) {
                continue; // the heart triangle it coincides with stands in for it
            }
            s.triangles.push(tri.map(|c| map[c as usize]));
            owner.push((m as u32, k as u32));
        }
    }
    let hvn = ctx.heart_patch.vertex_node.as_ref();
    let hmap: Vec<u32> = (0..ctx.heart_patch.num_vertices())
        .map(|v| {
            let n = hvn.map_or(NO_NODE, |n| n[v]);
            match MergeKey::heart(n).and_then(|k| keys.get(&k).copied()) {
                Some(i) => i,
                None => {
                    s.vertices.push(ctx.heart_patch.vertices[v]);
                    (s.vertices.len() - 1) as u32
                }
            }
        })
        .collect();
    for tri in &ctx.heart_patch.triangles {
        s.triangles.push(tri.map(|v| hmap[v as usize]));
        owner.push((u32::MAX, 0));
    }
    for [a, b] in intersect::self_intersections(&s) {
        for o in [owner[a as usize], owner[b as usize]] {
            if o.0 != u32::MAX && tris[o.0 as usize].is_new(o.1 as usize) {
                let t = &mut tris[o.0 as usize];
                t.why[6] += 1;
                t.flag(o.1 as usize);
            }
        }
    }
}
