//! What the vertex moves of `nudge` and `surface_smooth` share: the
//! sweeps over a solid's points, where a vertex may go (its frame, the tangent and axis
//! directions), and the surface guards (no surface triangle turned too far or halved, no
//! surface intersection).

use calcmesh_mesh::intersect;
use calcmesh_mesh::quality::{cross, dot, norm, sub};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::tet::{orient, tets_at};

pub(super) fn positive(points: &[[f64; 3]], t: [u32; 4]) -> bool {
    let p = t.map(|v| points[v as usize]);
    orient(p[0], p[1], p[2], p[3]) > 0.0
}

pub(super) fn tri_normal(points: &[[f64; 3]], f: [u32; 3]) -> [f64; 3] {
    let p = f.map(|v| points[v as usize]);
    cross(sub(p[1], p[0]), sub(p[2], p[0]))
}

/// What the sweeps of `nudge` and `surface_smooth` share: the tetrahedra at each point,
/// the surface triangles at each surface vertex (the first `ns` points), the starting
/// positions, and the surface for the intersection test of every move: its BVH is built
/// once, and a query box is widened by the farthest any surface vertex has moved since.
pub(super) struct Sweeps<'a> {
    plc: &'a [[u32; 3]],
    pub(super) around: Vec<Vec<u32>>,
    tris_at: Vec<Vec<u32>>,
    start: Vec<[f64; 3]>,
    pub(super) ns: usize,
    bvh: TriangleBvh,
    drift: f64,
}

impl<'a> Sweeps<'a> {
    pub(super) fn new(points: &[[f64; 3]], tets: &[[u32; 4]], plc: &'a [[u32; 3]], surface_vertices: usize) -> Self {
        let n = points.len();
        let ns = surface_vertices.min(n);
        let around = tets_at(n, tets);
        let mut tris_at: Vec<Vec<u32>> = vec![Vec::new(); surface_vertices];
        for (i, f) in plc.iter().enumerate() {
            for &v in f {
                if let Some(l) = tris_at.get_mut(v as usize) {
                    l.push(i as u32);
                }
            }
        }
        let bvh = TriangleBvh::from_slices(&points[..ns], plc);
        Sweeps { plc, around, tris_at, start: points.to_vec(), ns, bvh, drift: 0.0 }
    }

    /// Offers vertex `v` to `try_move(points, star, surface triangles, surface)`; whether
    /// it moved.
    pub(super) fn visit(
        &mut self,
        points: &mut [[f64; 3]],
        v: u32,
        try_move: impl FnOnce(&mut [[f64; 3]], &[u32], &[u32], &SurfaceCtx<'_>) -> bool,
    ) -> bool {
        let tris = self.tris_at.get(v as usize).map_or(&[][..], |l| &l[..]);
        let ctx = SurfaceCtx { plc: self.plc, bvh: &self.bvh, drift: self.drift };
        let moved = try_move(points, &self.around[v as usize], tris, &ctx);
        if moved && (v as usize) < self.ns {
            self.drift = self.drift.max(norm(sub(points[v as usize], self.start[v as usize])));
        }
        moved
    }

    /// The largest distance a surface vertex is from where it started.
    pub(super) fn max_move(&self, points: &[[f64; 3]]) -> f64 {
        (0..self.ns).map(|i| norm(sub(points[i], self.start[i]))).fold(0.0, f64::max)
    }
}

/// Where a vertex may go: its unit area-weighted surface normal (zero for an interior
/// point) and the lengths of its surface edges (of its star's edges for an interior
/// point).
pub(super) struct Frame {
    pub(super) normal: [f64; 3],
    edge_sum: f64,
    edges: usize,
}

impl Frame {
    /// `before`: the normals of the surface triangles `tris` at `v`. `None` when the vertex
    /// has no edge, or a surface vertex no normal.
    pub(super) fn of(
        points: &[[f64; 3]],
        tets: &[[u32; 4]],
        star: &[u32],
        plc: &[[u32; 3]],
        tris: &[u32],
        before: &[[f64; 3]],
        v: u32,
    ) -> Option<Frame> {
        let x = points[v as usize];
        let (mut edge_sum, mut edges) = (0.0, 0);
        let corners: Vec<u32> = if tris.is_empty() {
            star.iter().flat_map(|&t| tets[t as usize]).collect()
        } else {
            tris.iter().flat_map(|&f| plc[f as usize]).collect()
        };
        for u in corners.into_iter().filter(|&u| u != v) {
            edge_sum += norm(sub(points[u as usize], x));
            edges += 1;
        }
        let mut normal = [0.0; 3];
        if !tris.is_empty() {
            for nb in before {
                normal = [0, 1, 2].map(|k| normal[k] + nb[k]);
            }
            let l = norm(normal);
            if l == 0.0 {
                return None;
            }
            normal = normal.map(|c| c / l);
        }
        (edges > 0).then_some(Frame { normal, edge_sum, edges })
    }

    /// `fraction` of the mean edge length.
    pub(super) fn step(&self, fraction: f64) -> f64 {
        fraction * self.edge_sum / self.edges as f64
    }
}

/// Unit directions from surface vertex `v` towards each of its surface neighbours, in the
/// tangent plane of `normal`.
pub(super) fn tangent_dirs(
    points: &[[f64; 3]],
    plc: &[[u32; 3]],
    tris: &[u32],
    v: u32,
    normal: [f64; 3],
) -> Vec<[f64; 3]> {
    let x = points[v as usize];
    let mut nb: Vec<u32> = tris.iter().flat_map(|&f| plc[f as usize]).filter(|&u| u != v).collect();
    nb.sort_unstable();
    nb.dedup();
    nb.into_iter()
        .filter_map(|u| {
            let d = sub(points[u as usize], x);
            let d = sub(d, normal.map(|c| c * dot(d, normal)));
            let l = norm(d);
            (l > 0.0).then(|| d.map(|c| c / l))
        })
        .collect()
}

/// The six axis directions.
pub(super) fn axes() -> Vec<[f64; 3]> {
    let ax = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    ax.iter().flat_map(|a| [*a, a.map(|c: f64| -c)]).collect()
}

/// Whether every surface triangle `tris` (normals `before`) keeps at least half its area
/// and turns by no more than the angle whose cosine is `cos_min`.
pub(super) fn tris_kept(
    points: &[[f64; 3]],
    plc: &[[u32; 3]],
    tris: &[u32],
    before: &[[f64; 3]],
    cos_min: f64,
) -> bool {
    tris.iter().zip(before).all(|(&f, nb)| {
        let na = tri_normal(points, plc[f as usize]);
        let (la, lb) = (norm(na), norm(*nb));
        la >= 0.5 * lb && dot(na, *nb) >= cos_min * la * lb
    })
}

/// The solid's surface triangles, their BVH at the starting positions, and the farthest a
/// surface vertex has moved since.
pub(super) struct SurfaceCtx<'a> {
    pub(super) plc: &'a [[u32; 3]],
    pub(super) bvh: &'a TriangleBvh,
    pub(super) drift: f64,
}

impl SurfaceCtx<'_> {
    /// Whether the surface triangles `tris` are free of intersections with the rest of the
    /// surface, at the current `points`.
    pub(super) fn untangled(&self, points: &[[f64; 3]], tris: &[u32]) -> bool {
        let pad = self.drift + 1e-9;
        let mut ok = true;
        for &t in tris {
            let (lo, hi) = intersect::triangle_box(&self.plc[t as usize].map(|v| points[v as usize]));
            let (lo, hi) = (lo.map(|c| c - pad), hi.map(|c| c + pad));
            self.bvh.for_each_overlapping_box(lo, hi, |o| {
                if ok && o != t && intersect::triangles_intersect_in(points, self.plc, t as usize, o as usize) {
                    ok = false;
                }
            });
            if !ok {
                break;
            }
        }
        ok
    }
}
