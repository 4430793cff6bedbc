//! Midpoint subdivision of a member's free part before its clustering (see the
//! module docs of `remesh`, "Subdivision before clustering").

use super::context::SolidCtx;
use super::surface::{bg_node_of, vertex_node_of};
use crate::dmtet::CalcSurface;
use calcmesh_mesh::quality::{dot, sub};
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::topology::{self, EdgeMap};

/// Conforming midpoint subdivision: every edge between two free triangles is split at its
/// midpoint (a new free vertex, no heart or background node) — unless both its ends are
/// fixed and one is shared with another surface of the solid (which has the edge too),
/// or the midpoint lies on the heart — and each triangle is split by the pattern of its
/// split edges (1 → 2, 3 or 4; a quad left by two split edges is cut along its shorter
/// diagonal). Contact triangles and their edges stay whole; the geometry is the same
/// surface. Splitting the free edges between two heart nodes matters: a free triangle
/// with three heart-node corners at the contact rim can then change, and a heart node
/// of valence 3 (two contact triangles and one such triangle, whose cap tetrahedron
/// TetGen `-Y` cannot avoid) gets more neighbours.
pub(super) fn subdivide(
    ctx: &SolidCtx,
    c: &CalcSurface,
    fixed: &[bool],
    home: &[[u32; 3]],
) -> (CalcSurface, Vec<[u32; 3]>) {
    let s = &c.surface;
    let shared = |v: u32| {
        let b = bg_node_of(c, v as usize);
        b != NO_NODE && ctx.shared_bg.binary_search(&b).is_ok()
    };
    let tol = 1e-6 * ctx.spacing;
    let mut homes = home.to_vec();
    let em = EdgeMap::new(s);
    let nv = s.num_vertices();
    let mut out = CalcSurface { solid: c.solid, ..Default::default() };
    out.surface.vertices = s.vertices.clone();
    let mut vn: Vec<u32> = (0..nv).map(|v| vertex_node_of(c, v)).collect();
    out.bg_node = (0..nv).map(|v| bg_node_of(c, v)).collect();
    let mut mid = vec![u32::MAX; em.num_edges()];
    for (e, m) in mid.iter_mut().enumerate() {
        let [a, b] = em.edge(e);
        let contact = em.triangles(e).iter().any(|&t| c.contact.get(t as usize).copied().unwrap_or(false));
        if em.count(e) != 2 || contact || (fixed[a as usize] && fixed[b as usize] && (shared(a) || shared(b))) {
            continue;
        }
        let (pa, pb) = (s.vertices[a as usize], s.vertices[b as usize]);
        let q = [0, 1, 2].map(|k| 0.5 * (pa[k] + pb[k]));
        if fixed[a as usize] && fixed[b as usize] && ctx.heart_bvh.distance(q) <= tol {
            continue;
        }
        out.surface.vertices.push(q);
        homes.push(union_home(home[a as usize], home[b as usize]));
        vn.push(NO_NODE);
        out.bg_node.push(NO_NODE);
        *m = (out.surface.vertices.len() - 1) as u32;
    }
    let p = |v: u32| out.surface.vertices[v as usize];
    let d2 = |a: [f64; 3], b: [f64; 3]| dot(sub(a, b), sub(a, b));
    let mut tris = Vec::with_capacity(4 * s.num_triangles());
    let mut contact = Vec::with_capacity(4 * s.num_triangles());
    for (t, tri) in s.triangles.iter().enumerate() {
        let te = em.triangle_edges(t);
        let m: [u32; 3] = te.map(|e| if e == topology::NO_EDGE { u32::MAX } else { mid[e as usize] });
        let split = m.iter().filter(|&&x| x != u32::MAX).count();
        let before = tris.len();
        match split {
            3 => {
                let [a, b, cc] = *tri;
                let [mab, mbc, mca] = m;
                tris.extend([[a, mab, mca], [mab, b, mbc], [mca, mbc, cc], [mab, mbc, mca]]);
            }
            1 => {
                let k = (0..3).find(|&k| m[k] != u32::MAX).unwrap();
                let (a, b, cc) = (tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]);
                tris.extend([[a, m[k], cc], [m[k], b, cc]]);
            }
            2 => {
                let k = (0..3).find(|&k| m[k] == u32::MAX).unwrap();
                let (a, b, cc) = (tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]);
                let (m1, m2) = (m[(k + 1) % 3], m[(k + 2) % 3]);
                tris.push([m2, m1, cc]);
                if d2(p(a), p(m1)) <= d2(p(b), p(m2)) {
                    tris.extend([[a, b, m1], [a, m1, m2]]);
                } else {
                    tris.extend([[a, b, m2], [b, m1, m2]]);
                }
            }
            _ => tris.push(*tri),
        }
        let ct = c.contact.get(t).copied().unwrap_or(false);
        contact.extend(std::iter::repeat_n(ct, tris.len() - before));
    }
    out.surface.triangles = tris;
    out.surface.vertex_node = Some(vn);
    out.contact = contact;
    (out, homes)
}

/// The union of two homes (sorted, `u32::MAX` padded; at most three vertices, as both lie
/// in one previous-round triangle).
fn union_home(a: [u32; 3], b: [u32; 3]) -> [u32; 3] {
    let mut all: Vec<u32> = a.iter().chain(&b).copied().filter(|&x| x != u32::MAX).collect();
    all.sort_unstable();
    all.dedup();
    let mut h = [u32::MAX; 3];
    for (k, x) in all.into_iter().take(3).enumerate() {
        h[k] = x;
    }
    h
}

#[cfg(test)]
mod tests {
    use super::super::surface::test_surfaces::*;
    use super::*;
    use calcmesh_mesh::spatial::TriangleBvh;
    use calcmesh_mesh::TriSurface;

    #[test]
    fn subdivision_keeps_the_surface_and_the_contact_triangles() {
        let c = capped_sphere(2, 1.2);
        let tissue = TriangleBvh::default();
        let ctx = SolidCtx::new(0, vec![c.clone()], &TriSurface::default(), &tissue, 0.4);
        let fixed = ctx.fixed_vertices(&c);
        let home: Vec<[u32; 3]> = (0..c.surface.num_vertices() as u32).map(|v| [v, u32::MAX, u32::MAX]).collect();
        let (d, h) = subdivide(&ctx, &c, &fixed, &home);
        assert_eq!(h.len(), d.surface.num_vertices());
        assert_eq!(&d.surface.vertices[..c.surface.num_vertices()], &c.surface.vertices[..]);
        assert!((topology::area(&d.surface) - topology::area(&c.surface)).abs() < 1e-9);
        assert!((topology::enclosed_volume(&d.surface) - topology::enclosed_volume(&c.surface)).abs() < 1e-9);
        assert!(topology::check_surface(&d.surface).is_closed_manifold());
        let key = |t: &[u32; 3]| {
            let mut k = *t;
            k.sort_unstable();
            k
        };
        let mut before: Vec<[u32; 3]> =
            c.surface.triangles.iter().zip(&c.contact).filter(|(_, &x)| x).map(|(t, _)| key(t)).collect();
        let mut after: Vec<[u32; 3]> =
            d.surface.triangles.iter().zip(&d.contact).filter(|(_, &x)| x).map(|(t, _)| key(t)).collect();
        before.sort_unstable();
        after.sort_unstable();
        assert!(!before.is_empty());
        assert_eq!(before, after);
    }
}
