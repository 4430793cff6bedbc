//! Spatial queries on triangle surfaces: a bounding-volume hierarchy ([`TriangleBvh`])
//! for closest points, distances, box queries and inside tests.
//!
//! # Structure
//!
//! A binary tree of axis-aligned boxes over the triangles, split at the median centroid
//! along the longest axis of the centroids' box, at most [`LEAF_SIZE`] triangles per
//! leaf. Build O(F log F); a query visits O(log F) nodes plus those near the answer. The
//! tree owns a copy of the triangle corners (in leaf order), so it does not borrow the
//! surface and can be shared between threads.
//!
//! # Inside tests
//!
//! * [`TriangleBvh::crossing_number`] — exact: the signed number of crossings of a ray
//!   from `p` through the triangles, decided with `orient3d` (no tolerance). A ray that
//!   would graze an edge or a vertex exactly is replaced by the next of a fixed list of
//!   directions. For a closed surface (manifold or not) this is the winding number of
//!   `p`: +1 inside an outward-oriented surface, 0 outside.
//! * [`TriangleBvh::is_inside`] — `crossing_number != 0`; points on the surface count as
//!   inside.
//! * [`TriangleBvh::winding_number`] — the generalized winding number (sum of solid
//!   angles / 4π; Jacobson et al. 2013), evaluated hierarchically (Barill et al. 2018):
//!   a node far from `p` relative to its size contributes a second-order expansion of
//!   its solid angle. Close to 1
//!   inside and 0 outside a closed surface, meaningful for slightly open ones too; not
//!   exact on or very near the surface.

use crate::predicates::{o3, segment_intersects_triangle, triangle_box};
use crate::quality::{cross, dot, norm, sub};
use crate::vec3::{add, scale};
use crate::TriSurface;

/// Most triangles in a leaf.
pub const LEAF_SIZE: usize = 4;

/// A far node contributes its second-order far field to [`TriangleBvh::winding_number`]
/// when `p` is farther than `WINDING_BETA × radius` from its area-weighted centre.
pub const WINDING_BETA: f64 = 2.0;

#[derive(Clone, Copy, Debug)]
struct Node {
    lo: [f64; 3],
    hi: [f64; 3],
    /// Leaf: first slot in `tris`; interior: index of the left child (right = +1).
    first: u32,
    /// Leaf: number of triangles (> 0); interior: 0.
    count: u32,
}

/// Far-field data of a node, about its area-weighted centre `c` (Barill et al. 2018):
/// `normal` `N = Σ Nₜ` (area normals), `moment` `Mᵢⱼ = Σ δₜᵢ Nₜⱼ` with `δₜ = gₜ − c` (gₜ the
/// centroids), `second` `Sᵢⱼₖ = Σ Qₜᵢⱼ Nₜₖ` with `Qₜ = δₜδₜᵀ + Cₜ` (Cₜ the triangle's own
/// covariance), and the radius of a ball around `c` holding the node's triangles.
#[derive(Clone, Copy, Debug, Default)]
struct Dipole {
    normal: [f64; 3],
    centre: [f64; 3],
    moment: [[f64; 3]; 3],
    second: [[[f64; 3]; 3]; 3],
    radius: f64,
}

impl Dipole {
    /// Second-order far-field solid angle seen from `p`: with `s = c − p` and
    /// `f(s) = s/|s|³`, `Σ Nₜ·f(gₜ − p) ≈ N·f + J : M + ½ H ⋮ S`, where
    /// `J = I/|s|³ − 3 s sᵀ/|s|⁵` and
    /// `Hₖᵢⱼ = −3 (δₖᵢ sⱼ + δₖⱼ sᵢ + δᵢⱼ sₖ)/|s|⁵ + 15 sᵢ sⱼ sₖ/|s|⁷` are its derivatives.
    #[inline]
    fn solid_angle(&self, p: [f64; 3]) -> f64 {
        let r = sub(self.centre, p);
        let d2 = dot(r, r);
        let d = d2.sqrt();
        let inv3 = 1.0 / (d2 * d);
        let inv5 = inv3 / d2;
        let inv7 = inv5 / d2;
        let m = &self.moment;
        let sm = &self.second;
        let trace = m[0][0] + m[1][1] + m[2][2];
        let (mut rmr, mut t1, mut t3, mut t4) = (0.0, 0.0, 0.0, 0.0);
        for i in 0..3 {
            for j in 0..3 {
                rmr += r[i] * m[i][j] * r[j];
                t1 += sm[i][j][i] * r[j];
                t3 += sm[i][i][j] * r[j];
                for k in 0..3 {
                    t4 += r[i] * r[j] * r[k] * sm[i][j][k];
                }
            }
        }
        let zeroth = dot(self.normal, r) * inv3;
        let first = trace * inv3 - 3.0 * rmr * inv5;
        let second = 0.5 * (-3.0 * inv5 * (2.0 * t1 + t3) + 15.0 * inv7 * t4);
        zeroth + first + second
    }
}

/// A bounding-volume hierarchy over the triangles of a surface.
///
/// Triangle ids in answers are indices into the surface's `triangles`. Triangles with a
/// vertex index out of range are left out.
///
/// ```
/// use calcmesh_mesh::{TriSurface, spatial::TriangleBvh};
/// let s = TriSurface::new(
///     vec![[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]],
///     vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]],
/// );
/// let bvh = TriangleBvh::new(&s);
/// let (d, tri, q) = bvh.closest_point([0.2, 0.2, -1.0]).unwrap();
/// assert_eq!((d, tri), (1.0, 0));
/// assert!((q[0] - 0.2).abs() < 1e-12 && (q[1] - 0.2).abs() < 1e-12 && q[2] == 0.0);
/// assert!(bvh.is_inside([0.1, 0.1, 0.1]) && !bvh.is_inside([1.0, 1.0, 1.0]));
/// ```
#[derive(Clone, Debug, Default)]
pub struct TriangleBvh {
    nodes: Vec<Node>,
    /// Far-field data per node, built on the first winding-number query.
    dipoles: std::sync::OnceLock<Vec<Dipole>>,
    tris: Vec<[[f64; 3]; 3]>,
    ids: Vec<u32>,
}

#[inline]
fn box_dist2(lo: &[f64; 3], hi: &[f64; 3], p: [f64; 3]) -> f64 {
    let mut d = 0.0;
    for k in 0..3 {
        let e = if p[k] < lo[k] {
            lo[k] - p[k]
        } else if p[k] > hi[k] {
            p[k] - hi[k]
        } else {
            0.0
        };
        d += e * e;
    }
    d
}

#[inline]
fn boxes_overlap(alo: &[f64; 3], ahi: &[f64; 3], blo: &[f64; 3], bhi: &[f64; 3]) -> bool {
    (0..3).all(|k| alo[k] <= bhi[k] && blo[k] <= ahi[k])
}

/// The point of the closed triangle `abc` closest to `p` (Ericson, *Real-Time Collision
/// Detection*, §5.1.5: Voronoi regions of the vertices, edges and face). Degenerate
/// triangles are handled as their edges.
pub fn closest_point_on_triangle(p: [f64; 3], a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> [f64; 3] {
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = sub(p, b);
    let d3 = dot(ab, bp);
    let d4 = dot(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let den = d1 - d3;
        if den > 0.0 {
            return add(a, scale(ab, d1 / den));
        }
    }
    let cp = sub(p, c);
    let d5 = dot(ab, cp);
    let d6 = dot(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let den = d2 - d6;
        if den > 0.0 {
            return add(a, scale(ac, d2 / den));
        }
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let den = (d4 - d3) + (d5 - d6);
        if den > 0.0 {
            return add(b, scale(sub(c, b), (d4 - d3) / den));
        }
    }
    let den = va + vb + vc;
    if den > 0.0 && den.is_finite() {
        let v = vb / den;
        let w = vc / den;
        return add(a, add(scale(ab, v), scale(ac, w)));
    }
    // degenerate (zero area): the nearest of the three edges
    let mut best = a;
    let mut bd = f64::INFINITY;
    for (s, e) in [(a, b), (b, c), (c, a)] {
        let q = closest_point_on_segment(p, s, e);
        let d = dot(sub(p, q), sub(p, q));
        if d < bd {
            bd = d;
            best = q;
        }
    }
    best
}

/// The point of segment `ab` closest to `p`.
pub fn closest_point_on_segment(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    let ab = sub(b, a);
    let l2 = dot(ab, ab);
    if l2.is_nan() || l2 <= 0.0 {
        return a;
    }
    let t = (dot(sub(p, a), ab) / l2).clamp(0.0, 1.0);
    add(a, scale(ab, t))
}

/// Whether the closed triangle `t` overlaps the closed box `[lo, hi]` (separating-axis
/// test of Akenine-Möller 2001, in floating point: exact up to rounding at contact).
pub fn triangle_overlaps_box(t: &[[f64; 3]; 3], lo: [f64; 3], hi: [f64; 3]) -> bool {
    let c = scale(add(lo, hi), 0.5);
    let h = scale(sub(hi, lo), 0.5);
    let v = t.map(|p| sub(p, c));
    // box face normals
    for k in 0..3 {
        let mn = v[0][k].min(v[1][k]).min(v[2][k]);
        let mx = v[0][k].max(v[1][k]).max(v[2][k]);
        if mn > h[k] || mx < -h[k] {
            return false;
        }
    }
    let e = [sub(v[1], v[0]), sub(v[2], v[1]), sub(v[0], v[2])];
    // triangle plane
    let n = cross(e[0], e[1]);
    let r = h[0] * n[0].abs() + h[1] * n[1].abs() + h[2] * n[2].abs();
    if dot(n, v[0]).abs() > r {
        return false;
    }
    // edge × axis
    for ek in &e {
        for k in 0..3 {
            let mut axis = [0.0; 3];
            axis[k] = 1.0;
            let a = cross(axis, *ek);
            let p = v.map(|q| dot(a, q));
            let r = h[0] * a[0].abs() + h[1] * a[1].abs() + h[2] * a[2].abs();
            let mn = p[0].min(p[1]).min(p[2]);
            let mx = p[0].max(p[1]).max(p[2]);
            if mn > r || mx < -r {
                return false;
            }
        }
    }
    true
}

/// Solid angle of triangle `abc` seen from `p` (Van Oosterom & Strackee 1983), signed:
/// positive when `p` is behind the triangle (on the side opposite its right-hand normal).
pub fn solid_angle(p: [f64; 3], t: &[[f64; 3]; 3]) -> f64 {
    let a = sub(t[0], p);
    let b = sub(t[1], p);
    let c = sub(t[2], p);
    let (la, lb, lc) = (norm(a), norm(b), norm(c));
    let det = dot(a, cross(b, c));
    let den = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la;
    2.0 * det.atan2(den)
}

/// Fixed ray directions for [`TriangleBvh::crossing_number`]; generic (no axis or
/// diagonal alignment) so that grid-aligned meshes rarely make a ray graze an edge.
const RAY_DIRECTIONS: [[f64; 3]; 8] = [
    [0.5413, 0.6279, 0.5592],
    [-0.3971, 0.7213, 0.5673],
    [0.8147, -0.3317, 0.4758],
    [-0.2719, -0.6318, 0.7259],
    [0.4518, 0.3107, -0.8363],
    [-0.7036, -0.1853, -0.6861],
    [0.1487, -0.9498, -0.2752],
    [0.9171, 0.2669, -0.2961],
];

enum Ray {
    Count(i64),
    OnSurface,
    Degenerate,
}

impl TriangleBvh {
    /// The tree over the triangles of `s`.
    pub fn new(s: &TriSurface) -> TriangleBvh {
        TriangleBvh::from_slices(&s.vertices, &s.triangles)
    }

    /// The tree over `triangles` (indices into `vertices`).
    pub fn from_slices(vertices: &[[f64; 3]], triangles: &[[u32; 3]]) -> TriangleBvh {
        let nv = vertices.len();
        let mut ids: Vec<u32> =
            (0..triangles.len() as u32).filter(|&t| triangles[t as usize].iter().all(|&v| (v as usize) < nv)).collect();
        let corners = |t: u32| triangles[t as usize].map(|v| vertices[v as usize]);
        let centroid: Vec<[f64; 3]> = (0..triangles.len() as u32)
            .map(|t| {
                if triangles[t as usize].iter().all(|&v| (v as usize) < nv) {
                    let [a, b, c] = corners(t);
                    scale(add(add(a, b), c), 1.0 / 3.0)
                } else {
                    [0.0; 3]
                }
            })
            .collect();
        let mut nodes: Vec<Node> = Vec::with_capacity(2 * ids.len() / LEAF_SIZE + 1);
        if !ids.is_empty() {
            nodes.push(Node { lo: [0.0; 3], hi: [0.0; 3], first: 0, count: 0 });
            let mut stack = vec![(0usize, 0usize, ids.len())];
            while let Some((ni, s, e)) = stack.pop() {
                let range = &mut ids[s..e];
                let (mut lo, mut hi) = (corners(range[0])[0], corners(range[0])[0]);
                let (mut clo, mut chi) = (centroid[range[0] as usize], centroid[range[0] as usize]);
                for &t in range.iter() {
                    let (tl, th) = triangle_box(&corners(t));
                    let c = centroid[t as usize];
                    for k in 0..3 {
                        lo[k] = lo[k].min(tl[k]);
                        hi[k] = hi[k].max(th[k]);
                        clo[k] = clo[k].min(c[k]);
                        chi[k] = chi[k].max(c[k]);
                    }
                }
                nodes[ni].lo = lo;
                nodes[ni].hi = hi;
                if e - s <= LEAF_SIZE {
                    nodes[ni].first = s as u32;
                    nodes[ni].count = (e - s) as u32;
                    continue;
                }
                let ext = sub(chi, clo);
                let axis = if ext[0] >= ext[1] && ext[0] >= ext[2] {
                    0
                } else if ext[1] >= ext[2] {
                    1
                } else {
                    2
                };
                let mid = (e - s) / 2;
                range.select_nth_unstable_by(mid, |&x, &y| {
                    centroid[x as usize][axis].total_cmp(&centroid[y as usize][axis]).then(x.cmp(&y))
                });
                let l = nodes.len();
                nodes.push(Node { lo: [0.0; 3], hi: [0.0; 3], first: 0, count: 0 });
                nodes.push(Node { lo: [0.0; 3], hi: [0.0; 3], first: 0, count: 0 });
                nodes[ni].first = l as u32;
                stack.push((l + 1, s + mid, e));
                stack.push((l, s, s + mid));
            }
        }
        let tris: Vec<[[f64; 3]; 3]> = ids.iter().map(|&t| corners(t)).collect();
        TriangleBvh { nodes, dipoles: Default::default(), tris, ids }
    }

    /// Far-field data of every node, bottom-up (children have larger indices than
    /// their parent). O(F).
    fn build_dipoles(&self) -> Vec<Dipole> {
        let (nodes, tris) = (&self.nodes, &self.tris);
        let mut dipoles = vec![Dipole::default(); nodes.len()];
        let mut area = vec![0.0f64; nodes.len()];
        for ni in (0..nodes.len()).rev() {
            let nd = nodes[ni];
            // elements: triangles (as point masses with their own covariance) or children
            let mut elems: Vec<Dipole> = Vec::with_capacity(LEAF_SIZE);
            let mut areas: Vec<f64> = Vec::with_capacity(LEAF_SIZE);
            if nd.count > 0 {
                for t in &tris[nd.first as usize..(nd.first + nd.count) as usize] {
                    let n = scale(cross(sub(t[1], t[0]), sub(t[2], t[0])), 0.5);
                    let g = scale(add(add(t[0], t[1]), t[2]), 1.0 / 3.0);
                    // ∫(x − g)(x − g)ᵀ dA / A = Σ (vₖ − g)(vₖ − g)ᵀ / 12
                    let mut second = [[[0.0; 3]; 3]; 3];
                    for v in t {
                        let e = sub(*v, g);
                        for i in 0..3 {
                            for j in 0..3 {
                                for k in 0..3 {
                                    second[i][j][k] += e[i] * e[j] / 12.0 * n[k];
                                }
                            }
                        }
                    }
                    elems.push(Dipole { normal: n, centre: g, moment: [[0.0; 3]; 3], second, radius: 0.0 });
                    areas.push(norm(n));
                }
            } else {
                for ch in [nd.first as usize, nd.first as usize + 1] {
                    elems.push(dipoles[ch]);
                    areas.push(area[ch]);
                }
            }
            let (mut nsum, mut csum, mut asum) = ([0.0; 3], [0.0; 3], 0.0);
            for (e, a) in elems.iter().zip(&areas) {
                nsum = add(nsum, e.normal);
                csum = add(csum, scale(e.centre, *a));
                asum += a;
            }
            let centre = if asum > 0.0 { scale(csum, 1.0 / asum) } else { scale(add(nd.lo, nd.hi), 0.5) };
            let mut moment = [[0.0; 3]; 3];
            let mut second = [[[0.0; 3]; 3]; 3];
            for e in &elems {
                let dc = sub(e.centre, centre);
                for i in 0..3 {
                    for j in 0..3 {
                        moment[i][j] += e.moment[i][j] + dc[i] * e.normal[j];
                        for k in 0..3 {
                            second[i][j][k] += e.second[i][j][k]
                                + e.moment[i][k] * dc[j]
                                + dc[i] * e.moment[j][k]
                                + dc[i] * dc[j] * e.normal[k];
                        }
                    }
                }
            }
            // ball around the centre containing the node's box
            let mut r2: f64 = 0.0;
            for k in 0..3 {
                let d = (centre[k] - nd.lo[k]).abs().max((nd.hi[k] - centre[k]).abs());
                r2 += d * d;
            }
            dipoles[ni] = Dipole { normal: nsum, centre, moment, second, radius: r2.sqrt() };
            area[ni] = asum;
        }
        dipoles
    }

    /// Number of triangles in the tree.
    pub fn num_triangles(&self) -> usize {
        self.ids.len()
    }

    /// Bounding box of all triangles, `None` when empty.
    pub fn bounding_box(&self) -> Option<([f64; 3], [f64; 3])> {
        self.nodes.first().map(|n| (n.lo, n.hi))
    }

    /// Corners of the triangle in leaf slot `i` and its id.
    #[inline]
    fn slot(&self, i: usize) -> (&[[f64; 3]; 3], u32) {
        (&self.tris[i], self.ids[i])
    }

    /// The closest point of the surface to `p`: `(distance, triangle id, point)`, `None`
    /// for an empty tree. Ties go to the lowest triangle id.
    pub fn closest_point(&self, p: [f64; 3]) -> Option<(f64, u32, [f64; 3])> {
        self.closest_point_within(p, f64::INFINITY)
    }

    /// [`TriangleBvh::closest_point`] restricted to distances `<= max_dist` (faster when
    /// the bound is tight); `None` when nothing is that close.
    pub fn closest_point_within(&self, p: [f64; 3], max_dist: f64) -> Option<(f64, u32, [f64; 3])> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut best_d2 = if max_dist.is_finite() { max_dist * max_dist } else { f64::INFINITY };
        let mut best: Option<(u32, [f64; 3])> = None;
        let mut stack: Vec<(usize, f64)> = Vec::with_capacity(64);
        stack.push((0, box_dist2(&self.nodes[0].lo, &self.nodes[0].hi, p)));
        while let Some((ni, d2)) = stack.pop() {
            if d2 > best_d2 {
                continue;
            }
            let nd = &self.nodes[ni];
            if nd.count > 0 {
                for i in nd.first as usize..(nd.first + nd.count) as usize {
                    let (t, id) = self.slot(i);
                    let q = closest_point_on_triangle(p, t[0], t[1], t[2]);
                    let dq = dot(sub(p, q), sub(p, q));
                    let better = match best {
                        None => dq <= best_d2,
                        Some((bid, _)) => dq < best_d2 || (dq == best_d2 && id < bid),
                    };
                    if better {
                        best_d2 = dq;
                        best = Some((id, q));
                    }
                }
            } else {
                let (l, r) = (nd.first as usize, nd.first as usize + 1);
                let dl = box_dist2(&self.nodes[l].lo, &self.nodes[l].hi, p);
                let dr = box_dist2(&self.nodes[r].lo, &self.nodes[r].hi, p);
                // nearer child popped first
                if dl <= dr {
                    stack.push((r, dr));
                    stack.push((l, dl));
                } else {
                    stack.push((l, dl));
                    stack.push((r, dr));
                }
            }
        }
        best.map(|(id, q)| (best_d2.sqrt(), id, q))
    }

    /// Unsigned distance from `p` to the surface (`INFINITY` when empty).
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        self.closest_point(p).map_or(f64::INFINITY, |(d, _, _)| d)
    }

    /// Calls `f(triangle id)` for each triangle whose bounding box overlaps the closed box
    /// `[lo, hi]`, in tree order.
    pub fn for_each_overlapping_box(&self, lo: [f64; 3], hi: [f64; 3], mut f: impl FnMut(u32)) {
        if self.nodes.is_empty() {
            return;
        }
        let mut stack = Vec::with_capacity(64);
        stack.push(0usize);
        while let Some(ni) = stack.pop() {
            let nd = &self.nodes[ni];
            if !boxes_overlap(&nd.lo, &nd.hi, &lo, &hi) {
                continue;
            }
            if nd.count > 0 {
                for i in nd.first as usize..(nd.first + nd.count) as usize {
                    let (t, id) = self.slot(i);
                    let (tl, th) = triangle_box(t);
                    if boxes_overlap(&tl, &th, &lo, &hi) {
                        f(id);
                    }
                }
            } else {
                stack.push(nd.first as usize + 1);
                stack.push(nd.first as usize);
            }
        }
    }

    /// Ids of the triangles whose bounding boxes overlap `[lo, hi]`, ascending.
    pub fn triangles_overlapping_box(&self, lo: [f64; 3], hi: [f64; 3]) -> Vec<u32> {
        let mut out = Vec::new();
        self.for_each_overlapping_box(lo, hi, |t| out.push(t));
        out.sort_unstable();
        out
    }

    /// Whether some triangle overlaps the closed box `[lo, hi]` (the triangle itself, not
    /// just its bounding box; see [`triangle_overlaps_box`]).
    pub fn intersects_box(&self, lo: [f64; 3], hi: [f64; 3]) -> bool {
        if self.nodes.is_empty() {
            return false;
        }
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let nd = &self.nodes[ni];
            if !boxes_overlap(&nd.lo, &nd.hi, &lo, &hi) {
                continue;
            }
            if nd.count > 0 {
                for i in nd.first as usize..(nd.first + nd.count) as usize {
                    if triangle_overlaps_box(&self.tris[i], lo, hi) {
                        return true;
                    }
                }
            } else {
                stack.push(nd.first as usize + 1);
                stack.push(nd.first as usize);
            }
        }
        false
    }

    /// Whether the closed segment `pq` meets some triangle (exact predicates).
    pub fn intersects_segment(&self, p: [f64; 3], q: [f64; 3]) -> bool {
        let mut hit = false;
        self.walk_segment(p, q, |t, _| {
            hit = segment_intersects_triangle(p, q, *t);
            !hit
        });
        hit
    }

    /// Number of triangles the segment `pq` crosses, through their interiors, with both
    /// ends off their planes (exact predicates); `None` when it meets some triangle in any
    /// other way (through an edge or a vertex, or with an end on it), where a count could
    /// be off by one. For a closed surface its parity says whether `p` and `q` lie on the
    /// same side.
    pub fn segment_crossings(&self, p: [f64; 3], q: [f64; 3]) -> Option<usize> {
        let mut count = 0usize;
        let mut degenerate = false;
        self.walk_segment(p, q, |t, _| {
            let [a, b, c] = *t;
            let (sp, sq) = (o3(a, b, c, p), o3(a, b, c, q));
            if (sp > 0.0 && sq > 0.0) || (sp < 0.0 && sq < 0.0) {
                return true;
            }
            if sp == 0.0 || sq == 0.0 {
                degenerate = segment_intersects_triangle(p, q, *t);
                return !degenerate;
            }
            let s = [o3(p, q, a, b), o3(p, q, b, c), o3(p, q, c, a)];
            if s.iter().all(|&x| x > 0.0) || s.iter().all(|&x| x < 0.0) {
                count += 1;
            } else if s.iter().all(|&x| x >= 0.0) || s.iter().all(|&x| x <= 0.0) {
                degenerate = true;
                return false;
            }
            true
        });
        (!degenerate).then_some(count)
    }

    /// Visits leaf triangles whose node boxes the segment may cross; `f` returns false to
    /// stop. The box test is conservative (boxes are widened by a relative 1e-9).
    fn walk_segment(&self, p: [f64; 3], q: [f64; 3], mut f: impl FnMut(&[[f64; 3]; 3], u32) -> bool) {
        if self.nodes.is_empty() {
            return;
        }
        let d = sub(q, p);
        let (rlo, rhi) = self.nodes[0]
            .lo
            .iter()
            .zip(&self.nodes[0].hi)
            .fold((0.0f64, 0.0f64), |acc, (l, h)| (acc.0.max(l.abs()), acc.1.max(h.abs())));
        let pad = 1e-9 * (rlo.max(rhi) + norm(d)) + f64::MIN_POSITIVE;
        let crosses = |nd: &Node| {
            let (mut t0, mut t1) = (0.0f64, 1.0f64);
            for k in 0..3 {
                let (lo, hi) = (nd.lo[k] - pad, nd.hi[k] + pad);
                if d[k] == 0.0 {
                    if p[k] < lo || p[k] > hi {
                        return false;
                    }
                } else {
                    let inv = 1.0 / d[k];
                    let (mut a, mut b) = ((lo - p[k]) * inv, (hi - p[k]) * inv);
                    if a > b {
                        std::mem::swap(&mut a, &mut b);
                    }
                    t0 = t0.max(a);
                    t1 = t1.min(b);
                    if t0 > t1 + 1e-12 {
                        return false;
                    }
                }
            }
            true
        };
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let nd = &self.nodes[ni];
            if !crosses(nd) {
                continue;
            }
            if nd.count > 0 {
                for i in nd.first as usize..(nd.first + nd.count) as usize {
                    let (t, id) = self.slot(i);
                    if !f(t, id) {
                        return;
                    }
                }
            } else {
                stack.push(nd.first as usize + 1);
                stack.push(nd.first as usize);
            }
        }
    }

    fn ray_count(&self, p: [f64; 3], dir: [f64; 3]) -> Ray {
        let (lo, hi) = self.bounding_box().unwrap();
        // far end beyond the bounding box: it lies on no triangle
        let diag = norm(sub(hi, lo));
        let off = norm(sub(p, scale(add(lo, hi), 0.5)));
        let q = add(p, scale(dir, (2.0 * (diag + off) + 1.0) / norm(dir)));
        let mut count = 0i64;
        let mut state: Option<Ray> = None;
        self.walk_segment(p, q, |t, _| {
            let [a, b, c] = *t;
            let sp = o3(a, b, c, p);
            let sq = o3(a, b, c, q);
            if sp == 0.0 {
                // p in the plane (or a degenerate triangle): on it, or the segment
                // leaves the plane at once
                if segment_intersects_triangle(p, p, *t) {
                    state = Some(Ray::OnSurface);
                    return false;
                }
                return true;
            }
            if sq == 0.0 || (sp > 0.0) == (sq > 0.0) {
                return true; // q is off every triangle; same side: no crossing
            }
            let s = [o3(p, q, a, b), o3(p, q, b, c), o3(p, q, c, a)];
            let pos = s.iter().all(|&x| x > 0.0);
            let neg = s.iter().all(|&x| x < 0.0);
            if pos || neg {
                count += if sp > 0.0 { 1 } else { -1 };
                return true;
            }
            let weak = s.iter().all(|&x| x >= 0.0) || s.iter().all(|&x| x <= 0.0);
            if weak {
                state = Some(Ray::Degenerate); // through an edge or vertex
                return false;
            }
            true
        });
        state.unwrap_or(Ray::Count(count))
    }

    /// Signed number of crossings of a ray from `p` with the triangles (+1 leaving
    /// through a triangle's front, i.e. from behind it), exact; `None` when `p` lies on
    /// the surface. For a closed surface it is the winding number of `p` (+1 inside
    /// an outward-oriented surface, −1 inside an inward one, 0 outside) whichever ray
    /// is used. O(log F + hits).
    pub fn crossing_number(&self, p: [f64; 3]) -> Option<i64> {
        if self.nodes.is_empty() {
            return Some(0);
        }
        for dir in RAY_DIRECTIONS {
            match self.ray_count(p, dir) {
                Ray::Count(n) => return Some(n),
                Ray::OnSurface => return None,
                Ray::Degenerate => continue,
            }
        }
        // every fixed ray grazed an edge: fall back to the generalized winding number
        Some(self.winding_number(p).round() as i64)
    }

    /// Whether `p` is inside the closed surface (or on it): [`TriangleBvh::crossing_number`]
    /// is non-zero or `None`. Exact; either orientation.
    pub fn is_inside(&self, p: [f64; 3]) -> bool {
        self.crossing_number(p) != Some(0)
    }

    /// Generalized winding number of `p` (Σ solid angles / 4π), hierarchical: nodes
    /// farther than [`WINDING_BETA`] × their radius contribute a second-order expansion
    /// of their solid angle (area-weighted normal and its first moment about the
    /// node's centre), nearer leaves their exact solid angles. About 1 inside and 0
    /// outside a closed outward surface; not reliable on or very near it.
    pub fn winding_number(&self, p: [f64; 3]) -> f64 {
        if self.nodes.is_empty() {
            return 0.0;
        }
        let dipoles = self.dipoles.get_or_init(|| self.build_dipoles());
        let mut sum = 0.0;
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let nd = &self.nodes[ni];
            let dp = &dipoles[ni];
            let d = norm(sub(dp.centre, p));
            if d > WINDING_BETA * dp.radius {
                sum += dp.solid_angle(p);
            } else if nd.count > 0 {
                for t in &self.tris[nd.first as usize..(nd.first + nd.count) as usize] {
                    sum += solid_angle(p, t);
                }
            } else {
                stack.push(nd.first as usize + 1);
                stack.push(nd.first as usize);
            }
        }
        sum / (4.0 * std::f64::consts::PI)
    }

    /// Exact generalized winding number, O(F) per query (reference for tests).
    pub fn winding_number_exact(&self, p: [f64; 3]) -> f64 {
        self.tris.iter().map(|t| solid_angle(p, t)).sum::<f64>() / (4.0 * std::f64::consts::PI)
    }
}

/// Points bucketed on a uniform grid of cells of side `cell`, for "is there a point in
/// this box" queries over many boxes (heart elements against calcification voxels).
#[derive(Clone, Debug)]
pub struct PointBuckets {
    cell: f64,
    buckets: std::collections::HashMap<[i64; 3], Vec<[f64; 3]>>,
    points: Vec<[f64; 3]>,
    /// The box of the points' coordinates (empty for no points; NaN coordinates are left
    /// out where another point has a number, and such a point is in no box anyway).
    bounds: ([f64; 3], [f64; 3]),
}

impl PointBuckets {
    /// Buckets `points` in cells of side `cell` (a non-positive or non-finite side is
    /// taken as 1 mm).
    pub fn new(points: &[[f64; 3]], cell: f64) -> PointBuckets {
        let cell = if cell > 0.0 && cell.is_finite() { cell } else { 1.0 };
        let bounds = crate::mesh::bounding_box(points).unwrap_or(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]));
        let mut b = PointBuckets { cell, buckets: Default::default(), points: points.to_vec(), bounds };
        for &p in points {
            b.buckets.entry(b.key(p)).or_default().push(p);
        }
        b
    }

    fn key(&self, p: [f64; 3]) -> [i64; 3] {
        p.map(|x| (x / self.cell).floor() as i64)
    }

    /// True when some point lies in the closed box `[lo, hi]`. A box spanning more than
    /// 64 cells along an axis scans every point instead of its cells.
    /// Only the part of the box within the points' bounds is searched (every point lies
    /// there): a box far from all points costs six comparisons.
    pub fn any_in_box(&self, lo: [f64; 3], hi: [f64; 3]) -> bool {
        let inside = |p: &[f64; 3]| (0..3).all(|d| p[d] >= lo[d] && p[d] <= hi[d]);
        if (0..3).any(|d| lo[d].partial_cmp(&hi[d]).is_none_or(|o| o.is_gt())) {
            return false;
        }
        let (lo, hi) = (
            std::array::from_fn(|d| lo[d].max(self.bounds.0[d])),
            std::array::from_fn(|d| hi[d].min(self.bounds.1[d])),
        );
        if (0..3).any(|d: usize| lo[d] > hi[d]) {
            return false;
        }
        let (ka, kb) = (self.key(lo), self.key(hi));
        if (0..3).any(|d| kb[d].saturating_sub(ka[d]) > 64) {
            return self.points.iter().any(inside);
        }
        (ka[0]..=kb[0]).any(|i| {
            (ka[1]..=kb[1])
                .any(|j| (ka[2]..=kb[2]).any(|k| self.buckets.get(&[i, j, k]).is_some_and(|v| v.iter().any(inside))))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_crossings_count_the_faces_a_segment_passes_and_flag_grazes() {
        // a unit cube of 12 triangles
        let v = vec![
            [0., 0., 0.],
            [1., 0., 0.],
            [1., 1., 0.],
            [0., 1., 0.],
            [0., 0., 1.],
            [1., 0., 1.],
            [1., 1., 1.],
            [0., 1., 1.],
        ];
        let quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]];
        let t: Vec<[u32; 3]> = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        let bvh = TriangleBvh::from_slices(&v, &t);
        let inside = [0.3, 0.4, 0.45];
        assert_eq!(bvh.segment_crossings(inside, [0.6, 0.7, 0.55]), Some(0));
        assert_eq!(bvh.segment_crossings(inside, [2.1, 0.35, 0.6]), Some(1));
        assert_eq!(bvh.segment_crossings([-1.0, 0.3, 0.4], [2.1, 0.35, 0.6]), Some(2));
        assert_eq!(bvh.segment_crossings([-1.0, 0.3, 0.4], [-0.5, 3.0, 0.6]), Some(0));
        // through the diagonal edge the two triangles of a face share: not counted twice
        assert_eq!(bvh.segment_crossings([0.5, 0.5, -1.0], [0.5, 0.5, 0.5]), None);
        // an end on a face
        assert_eq!(bvh.segment_crossings([0.25, 0.5, 0.0], inside), None);
    }

    #[test]
    fn any_in_box_agrees_with_testing_every_point() {
        let mut s = 7u64;
        let mut r = |lo: f64, hi: f64| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((s >> 11) as f64 / (1u64 << 53) as f64)
        };
        // a small cluster with a NaN point (in no box), boxes near it and far from it
        let mut points: Vec<[f64; 3]> = (0..200).map(|_| [r(10.0, 14.0), r(-3.0, 1.0), r(5.0, 6.0)]).collect();
        points.push([f64::NAN, 0.0, 5.5]);
        let b = PointBuckets::new(&points, 0.5);
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..5000 {
            let c = [r(0.0, 25.0), r(-12.0, 10.0), r(-5.0, 15.0)];
            let e = [r(0.0, 3.0), r(0.0, 3.0), r(0.0, 3.0)];
            let (lo, hi) = ([c[0] - e[0], c[1] - e[1], c[2] - e[2]], [c[0] + e[0], c[1] + e[1], c[2] + e[2]]);
            let want = points.iter().any(|p| (0..3).all(|d| p[d] >= lo[d] && p[d] <= hi[d]));
            assert_eq!(b.any_in_box(lo, hi), want, "{lo:?} {hi:?}");
            if want {
                hits += 1;
            } else {
                misses += 1;
            }
        }
        assert!(hits > 50 && misses > 50, "{hits} / {misses}");
        assert!(!PointBuckets::new(&[], 1.0).any_in_box([-1e9; 3], [1e9; 3]));
    }

    #[test]
    fn closest_point_regions() {
        let (a, b, c) = ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        assert_eq!(closest_point_on_triangle([-1.0, -1.0, 3.0], a, b, c), a);
        assert_eq!(closest_point_on_triangle([2.0, -0.5, 1.0], a, b, c), b);
        assert_eq!(closest_point_on_triangle([0.5, -2.0, 1.0], a, b, c), [0.5, 0.0, 0.0]);
        assert_eq!(closest_point_on_triangle([1.0, 1.0, 0.0], a, b, c), [0.5, 0.5, 0.0]);
        assert_eq!(closest_point_on_triangle([0.25, 0.25, -4.0], a, b, c), [0.25, 0.25, 0.0]);
        // degenerate: collinear corners
        let q = closest_point_on_triangle([0.5, 1.0, 0.0], a, b, [2.0, 0.0, 0.0]);
        assert_eq!(q, [0.5, 0.0, 0.0]);
    }

    #[test]
    fn box_overlap_test() {
        let t = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(triangle_overlaps_box(&t, [0.1, 0.1, -0.1], [0.2, 0.2, 0.1]));
        // inside the triangle's bounding box but beyond the hypotenuse
        assert!(!triangle_overlaps_box(&t, [0.8, 0.8, -0.1], [0.9, 0.9, 0.1]));
        // box above the plane
        assert!(!triangle_overlaps_box(&t, [0.1, 0.1, 0.1], [0.2, 0.2, 0.2]));
    }

    #[test]
    fn far_field_expansion_of_a_curved_patch() {
        // a curved patch: part of the unit sphere, seen from the centre
        let mut tris = Vec::new();
        let n = 8;
        let f = |i: usize, j: usize| {
            let (u, v) = (0.4 * i as f64 / n as f64 - 0.2, 0.4 * j as f64 / n as f64 - 0.2);
            let l = (1.0 + u * u + v * v).sqrt();
            [1.0 / l, u / l, v / l]
        };
        for i in 0..n {
            for j in 0..n {
                tris.push([f(i, j), f(i + 1, j), f(i + 1, j + 1)]);
                tris.push([f(i, j), f(i + 1, j + 1), f(i, j + 1)]);
            }
        }
        let verts: Vec<[f64; 3]> = tris.iter().flatten().copied().collect();
        let t: Vec<[u32; 3]> = (0..tris.len() as u32).map(|k| [3 * k, 3 * k + 1, 3 * k + 2]).collect();
        let bvh = TriangleBvh::from_slices(&verts, &t);
        let p = [0.0; 3];
        let d = &bvh.build_dipoles()[0];
        let exact: f64 = bvh.tris.iter().map(|t| solid_angle(p, t)).sum();
        let first = dot(d.normal, sub(d.centre, p)) / norm(sub(d.centre, p)).powi(3);
        let second = d.solid_angle(p);
        // the patch spans ±0.2 rad at distance 1: the dipole alone is off by ~1 %, the
        // second-order expansion by ~0.05 %
        assert!((first - exact).abs() < 0.02 * exact);
        assert!((second - exact).abs() < 0.001 * exact, "{second} vs {exact}");
        assert!((second - exact).abs() < 0.05 * (first - exact).abs());
    }

    #[test]
    fn solid_angle_of_an_octant() {
        // the triangle (1,0,0),(0,1,0),(0,0,1) seen from the origin covers 1/8 sphere
        let t = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let w = solid_angle([0.0; 3], &t);
        assert!((w - std::f64::consts::PI / 2.0).abs() < 1e-12, "{w}");
    }
}
