//! Surface helpers of the remeshing: one-rings, dual areas, topology counts, and vertex
//! keys that merge the members of a solid and the heart surface.

use crate::background::BgNode;
use crate::dmtet::CalcSurface;
use calcmesh_mesh::quality::{cross, norm, sub};
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::topology::EdgeMap;
use calcmesh_mesh::TriSurface;
use std::collections::HashMap;

/// The normal of triangle `p`, its length twice the area.
pub(super) fn tri_normal(p: [[f64; 3]; 3]) -> [f64; 3] {
    cross(sub(p[1], p[0]), sub(p[2], p[0]))
}

/// Incident triangles per vertex (CSR: offsets, triangle indices in ascending order).
pub(super) fn vertex_triangles(nv: usize, tris: &[[u32; 3]]) -> (Vec<u32>, Vec<u32>) {
    let mut off = vec![0u32; nv + 1];
    for t in tris {
        for &v in t {
            off[v as usize + 1] += 1;
        }
    }
    for i in 0..nv {
        off[i + 1] += off[i];
    }
    let mut fill = off.clone();
    let mut inc = vec![0u32; off[nv] as usize];
    for (ti, t) in tris.iter().enumerate() {
        for &v in t {
            inc[fill[v as usize] as usize] = ti as u32;
            fill[v as usize] += 1;
        }
    }
    (off, inc)
}

/// The one-ring of `v` in cyclic order (counter-clockwise seen from outside) when the
/// triangles around it form one closed fan; `false` (and `out` unspecified) otherwise.
pub(super) fn one_ring(v: u32, inc: &[u32], tris: &[[u32; 3]], out: &mut Vec<u32>) -> bool {
    out.clear();
    if inc.is_empty() {
        return false;
    }
    // each triangle (v, b, c) gives the fan step b → c
    let mut steps: Vec<(u32, u32)> = inc
        .iter()
        .map(|&t| {
            let t = tris[t as usize];
            let k = t.iter().position(|&x| x == v).unwrap_or(0);
            (t[(k + 1) % 3], t[(k + 2) % 3])
        })
        .collect();
    steps.sort_unstable();
    if steps.windows(2).any(|w| w[0].0 == w[1].0) {
        return false;
    }
    let start = steps[0].0;
    let mut cur = steps[0];
    out.push(start);
    while cur.1 != start {
        if out.len() >= steps.len() {
            return false;
        }
        match steps.binary_search_by(|s| s.0.cmp(&cur.1)) {
            Ok(i) => {
                out.push(cur.1);
                cur = steps[i];
            }
            Err(_) => return false,
        }
    }
    out.len() == steps.len()
}

/// One-rings of every vertex (CSR) and whether each vertex is manifold (one closed fan).
pub(super) struct Rings {
    off: Vec<u32>,
    ring: Vec<u32>,
    pub(super) manifold: Vec<bool>,
}

impl Rings {
    pub(super) fn new(nv: usize, tris: &[[u32; 3]]) -> Rings {
        let (off, inc) = vertex_triangles(nv, tris);
        let mut rings = Rings { off: vec![0], ring: Vec::new(), manifold: vec![false; nv] };
        let mut buf = Vec::new();
        for v in 0..nv {
            let i = &inc[off[v] as usize..off[v + 1] as usize];
            if one_ring(v as u32, i, tris, &mut buf) {
                rings.manifold[v] = true;
                rings.ring.extend_from_slice(&buf);
            }
            rings.off.push(rings.ring.len() as u32);
        }
        rings
    }

    pub(super) fn of(&self, v: usize) -> &[u32] {
        &self.ring[self.off[v] as usize..self.off[v + 1] as usize]
    }
}

/// Dual area of each vertex: a third of the areas of its triangles.
pub(super) fn dual_areas(s: &TriSurface) -> Vec<f64> {
    let mut rho = vec![0.0; s.num_vertices()];
    for t in 0..s.num_triangles() {
        let a = norm(tri_normal(s.corners(t))) / 6.0;
        for &v in &s.triangles[t] {
            rho[v as usize] += a;
        }
    }
    rho
}

/// The Euler characteristic of `s` (its used vertices) and its edge-connected components.
pub(super) fn euler_and_components(s: &TriSurface) -> (i64, usize) {
    let em = EdgeMap::new(s);
    let mut used = vec![false; s.num_vertices()];
    for t in &s.triangles {
        for &v in t {
            used[v as usize] = true;
        }
    }
    let nv = used.iter().filter(|&&u| u).count() as i64;
    let (nc, _) = em.connected_components();
    (nv - em.num_edges() as i64 + s.num_triangles() as i64, nc)
}

/// The heart node of vertex `v` of `c`, or [`NO_NODE`].
pub(super) fn vertex_node_of(c: &CalcSurface, v: usize) -> u32 {
    c.surface.vertex_node.as_ref().and_then(|n| n.get(v).copied()).unwrap_or(NO_NODE)
}

/// The background node of vertex `v` of `c`, or [`NO_NODE`].
pub(super) fn bg_node_of(c: &CalcSurface, v: usize) -> u32 {
    c.bg_node.get(v).copied().unwrap_or(NO_NODE)
}

/// The bounding box of `points`.
pub(super) fn bbox_of(points: impl Iterator<Item = [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// Surfaces concatenated without merging vertices.
pub(super) fn combine_plain<'a>(parts: impl Iterator<Item = &'a TriSurface>) -> TriSurface {
    let mut s = TriSurface::default();
    for p in parts {
        let off = s.vertices.len() as u32;
        s.vertices.extend_from_slice(&p.vertices);
        s.triangles.extend(p.triangles.iter().map(|t| t.map(|v| v + off)));
    }
    s
}

/// What identifies a calcification-surface vertex across surfaces: its heart node, else
/// its background node. Typed so that the two index spaces cannot be swapped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(super) enum MergeKey {
    /// A heart mesh node.
    Heart(u32),
    /// A background node (a vertex DMTet put on a background node).
    Background(BgNode),
}

impl MergeKey {
    /// The key of heart node `n`, or none for [`NO_NODE`].
    pub(super) fn heart(n: u32) -> Option<MergeKey> {
        (n != NO_NODE).then_some(MergeKey::Heart(n))
    }
}

/// The merge key of vertex `v` of `c`: its heart node, else its background node, else
/// none (a vertex of its own).
pub(super) fn merge_key(c: &CalcSurface, v: usize) -> Option<MergeKey> {
    let b = bg_node_of(c, v);
    MergeKey::heart(vertex_node_of(c, v)).or((b != NO_NODE).then_some(MergeKey::Background(BgNode(b))))
}

/// The index in `s` of a vertex at `p` with merge key `key` ([`merge_key`]): the vertex
/// already added under that key, else a new one (always new without a key).
pub(super) fn merged_vertex(
    s: &mut TriSurface,
    keys: &mut HashMap<MergeKey, u32>,
    key: Option<MergeKey>,
    p: [f64; 3],
) -> u32 {
    let mut push = || {
        s.vertices.push(p);
        (s.vertices.len() - 1) as u32
    };
    match key {
        Some(k) => *keys.entry(k).or_insert_with(push),
        None => push(),
    }
}

#[cfg(test)]
pub(super) mod test_surfaces {
    //! Surfaces the remeshing's tests share.
    use super::*;

    /// An icosphere of radius `r` centred at `c`, `level` 1→4 subdivisions.
    pub(crate) fn icosphere(level: usize, r: f64, c: [f64; 3]) -> TriSurface {
        calcmesh_mesh::shapes::icosphere(level, r, c)
    }

    /// `s` as a calcification surface: no heart node, no contact face.
    pub(crate) fn calc(s: TriSurface) -> CalcSurface {
        let n = s.num_triangles();
        let nv = s.num_vertices();
        CalcSurface {
            surface: TriSurface { vertex_node: Some(vec![NO_NODE; nv]), ..s },
            contact: vec![false; n],
            ..Default::default()
        }
    }

    /// A sphere whose cap `z > cap_z` is "contact": those triangles are flagged and their
    /// vertices tagged with fake heart nodes (their index).
    pub(crate) fn capped_sphere(level: usize, cap_z: f64) -> CalcSurface {
        let mut c = calc(icosphere(level, 2.0, [0.3, 0.1, 0.2]));
        let s = &c.surface;
        let mut vn = vec![NO_NODE; s.num_vertices()];
        for (t, tri) in s.triangles.iter().enumerate() {
            if tri.iter().all(|&v| s.vertices[v as usize][2] > cap_z) {
                c.contact[t] = true;
                for &v in tri {
                    vn[v as usize] = v;
                }
            }
        }
        c.surface.vertex_node = Some(vn);
        c
    }
}

#[cfg(test)]
mod tests {
    use super::test_surfaces::*;
    use super::*;

    #[test]
    fn one_ring_tells_manifold_from_pinched_vertices() {
        let s = calc(icosphere(1, 1.0, [0.0; 3])).surface;
        let (off, inc) = vertex_triangles(s.num_vertices(), &s.triangles);
        let mut ring = Vec::new();
        assert!(one_ring(0, &inc[off[0] as usize..off[1] as usize], &s.triangles, &mut ring));
        assert_eq!(ring.len(), 5);
        // two fans glued at vertex 0
        let mut tris = s.triangles.clone();
        let n = s.num_vertices() as u32;
        let fan: Vec<[u32; 3]> =
            s.triangles.iter().filter(|t| t.contains(&0)).map(|t| t.map(|v| if v == 0 { 0 } else { v + n })).collect();
        tris.extend(fan);
        let (off, inc) = vertex_triangles(2 * s.num_vertices(), &tris);
        assert!(!one_ring(0, &inc[off[0] as usize..off[1] as usize], &tris, &mut ring));
    }
}
