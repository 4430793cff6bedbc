//! DMTetOpt (paper Algorithm 4, Eq. 6; DESIGN.md "dmtet optimisation"): per-case Adam
//! optimisation of background-node displacements ΔV and SDF offsets ΔSDF so that the
//! DMTet surface gets well-shaped triangles while staying on the segmentation.
//!
//! # What is optimised
//! [`dmtet`](crate::dmtet::dmtet) runs once and fixes the *topology*: the sign of every
//! background node, the triangles, the components, the contact faces. During the
//! optimisation every node keeps its sign; zero-valued nodes (Eq. 4: outside heart and
//! offset boundary nodes) stay exactly 0; the fake node stays −10¹²; heart nodes, offset
//! nodes and the fake node never move. So every output vertex is either a background node
//! (fixed, bit-identical: contact vertices stay heart nodes) or lies on a fixed crossed
//! edge `(o, i)`, `SDF(o) < 0 < SDF(i)`, at Eq. 1
//! `v = (v_o·s_i − v_i·s_o) / (s_i − s_o)`, and the triangle list never changes: closure,
//! orientation, components and contact faces carry over from DMTet. Re-running the
//! marching on the moved mesh would give exactly these triangles (same signs, same tets);
//! only the vertex positions change.
//!
//! Variables (one per background node on a crossed edge):
//! * **ΔV** (3-vector, in y_ca2 voxel spacings `h`) for interior nodes;
//! * **ΔSDF** (scalar) for every node on a crossed edge with a nonzero SDF: interior nodes
//!   and inside heart (or repaired offset) nodes — those change the magnitude of their
//!   SDF, never their position.
//!
//! Each evaluation (Algorithm 4, inner loop): the SDF at a moved interior node is
//! `2·y(V + ΔV) − 1 + ΔSDF` (`y` sampled trilinearly at the moved position, with its
//! gradient); at an inside boundary node it is DMTet's value `+ ΔSDF`. Then the sign
//! clamp: the value keeps the node's original sign and its magnitude is clamped to
//! `[m, OptParams::max_abs_sdf]` (`m` = [`DmtetParams::min_abs_sdf`] for interior nodes,
//! [`DmtetParams::min_boundary_sdf`] for boundary nodes, the bounds DMTet itself uses; the
//! gradient is zero where a bound is active). Eq. 4 is implicit: zero and fake values are
//! not variables. The vertex fraction along its edge therefore stays in
//! `[m/(m+M), M/(m+M)]` (defaults: [0.14, 0.86]): strictly inside the edge, and never
//! within a stitching tolerance of a heart node.
//!
//! # Loss (Eq. 6), units, normalisation
//! Positions are measured in units of `h`, so the paper's weights λ = [10, 1, 1, 0.5] and
//! a learning rate in voxels per step are meaningful for any image spacing. Over the
//! output vertices `V` (all components; fixed vertices take part as neighbours) and the
//! mesh edges `E`:
//! * Laplacian: `λ0 · mean_i ‖v_i − mean_{j∈N(i)} v_j‖_δ`,
//! * edge length: `λ1 · sqrt(mean_e (‖e‖ − ε)²)`,
//! * edge angle: `λ2 · sqrt(mean_a (a − α)² σ(a))` over the three corner angles of every
//!   triangle, `a` and `α` in degrees, `σ(a) = (1 − sigmoid(a − 10)) + sigmoid(a − 150)`
//!   (DESIGN.md: the paper's `sigmoid(150)` is a typo): only angles below ≈ 10° or above ≈
//!   150° are penalised,
//! * deformation: `λ3 · mean_{v∈movable} ‖ΔV_v‖_δ`,
//!
//! with the smoothed norm `‖x‖_δ = sqrt(‖x‖² + δ²) − δ` (δ = [`SMOOTH_NORM`] voxels; the
//! plain norm is not differentiable at 0, where the deformation term starts). The paper
//! writes sums; here each sum is a mean (the square-root terms become root mean squares).
//! Under Adam a global factor does not matter, but the sums would tie the balance of the
//! terms to the vertex count (the square-root terms grow like √n, the others like n), so
//! the paper's λ could not be right for both a 1-nodule and a 12-nodule case; the means
//! keep every term's gradient per vertex of the same order for any case size.
//!
//! Two terms that are *not* in Eq. 6 (both off with weight 0, which gives the paper's
//! loss):
//! * **fidelity** `w_f · mean_v (2·y(v) − 1)²` over the interpolated vertices, `y`
//!   trilinear at the vertex ([`OptParams::fidelity_weight`], default 10): the vertices are
//!   pulled onto the ½-isosurface of the segmentation, because ΔSDF slides vertices along
//!   their edges at no cost and the Laplacian alone shrinks small nodules;
//! * a ΔSDF penalty `w_q · mean ‖ΔSDF‖_δ` ([`OptParams::sdf_penalty`], default 0).
//!
//! Gradients are derived by hand (chain rule through the loss terms, Eq. 1, the sign clamp
//! and the trilinear sampler) and checked term by term and end to end against central
//! finite differences in the tests. [`OptProblem`] exposes the loss and its gradient.
//!
//! # Steps that would invert a background tetrahedron
//! After each Adam step, every domain tetrahedron incident to a moved node is checked: it
//! must stay positively oriented (exact `orient3d`) and keep at least
//! [`OptParams::min_volume_fraction`] of its original volume. The nodes of a failing
//! tetrahedron get their step halved, up to [`OptParams::max_step_halvings`] times, then
//! reverted to their previous position; the check repeats until no tetrahedron fails
//! (reverting is monotone and the previous state was valid, so this terminates with a
//! valid state). ΔSDF steps need no check.
//!
//! **Why the surface stays free of self-intersection.** Boundary nodes never move, so the
//! boundary of the moved background mesh is the original embedded boundary. A simplicial
//! map of the domain that keeps the boundary and every tetrahedron positively oriented is
//! an embedding: the image 3-chain has the same boundary as the original domain, so (the
//! third homology of R³ being trivial) it is the same chain, i.e. every point of the
//! domain is covered with total multiplicity 1, and since every tetrahedron counts +1,
//! exactly once; no two tetrahedra overlap. The DMTet surface is the zero set of the
//! piecewise-linear interpolant of the nodal SDF on that mesh (Eq. 1 is the zero of the
//! linear interpolant on an edge; inside a tetrahedron the interpolant is linear, so its
//! polygon — triangle or planar quad — lies in the tetrahedron), with the zero-valued
//! nodes as the limit DMTet already takes. Vertices lie strictly inside their edges, and
//! the polygons of two tetrahedra can only meet on their common face, where they share the
//! segment cut by the same linear function on that face. So the surface is embedded
//! exactly as DMTet's own output is; the tests check it with the exact
//! `calcmesh_mesh::intersect` predicates. The cavity/outer structure (`solid`) carries over
//! because the moved mesh is the same complex with the same signs on the same domain.
//!
//! # Quads
//! A tetrahedron with two inside nodes yields a planar quad that DMTet splits along its
//! shorter diagonal at the unoptimised positions. With [`OptParams::resplit_quads`] the
//! split is re-chosen after the optimisation (the diagonal that maximises the smaller
//! minimum angle); both splits are the same planar polygon inside one tetrahedron, and the
//! new diagonal joins two crossed edges without a common node, so it is no other
//! triangle's edge: closure, orientation and embedding are unaffected.
//!
//! # Defaults
//! `ε = 1 h` asks for uniform edges of the size the marching already makes (the
//! background lattice spacing is 2 h and Eq. 1 cuts edges at ⅓–⅔). Learning rate
//! 0.05 h/step for ΔV (Adam moves every variable by about the learning rate per step
//! whatever its gradient's size: at most ~5 h over 100 steps, the scale of one background
//! cell) and 0.05/step for ΔSDF (magnitudes live in [0.5, 3]). The optimisation is on by
//! default, as in the paper's C-MAC row; `--no-opt` turns it off. It buys fidelity to the
//! segmentation and better surface triangles, not better tetrahedra (the worst ones touch
//! the fixed contact faces, which the loss does not see). The sweeps behind these
//! defaults and what the optimisation buys are in `docs/evaluation.md (stage notes)`.
//!
//! Deterministic: the random initialisation comes from a seeded SplitMix64 in variable
//! order; every parallel loop computes per element and gathers per vertex/node in a fixed
//! order (no atomics, no order-dependent float reductions), so the result is bit-identical
//! for any thread count.

use crate::background::{BackgroundMesh, BgNode, NodeRole};
use crate::dmtet::{dmtet_keyed, DmtetError, DmtetOutput, DmtetParams, Provenance, VertexKey};
use calcmesh_mesh::rng::SplitMix64;
use calcmesh_mesh::tet::{orient, volume as signed_volume};
use calcmesh_mesh::vec3::{add, cross, dot, norm, scale, sub};
use calcmesh_mesh::volume::Scalar;
use calcmesh_mesh::Volume;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Smoothing δ of the norms in the Laplacian and deformation terms, in voxels.
pub const SMOOTH_NORM: f64 = 1e-2;

/// Added under the square roots of the edge-length and angle terms (keeps their gradient
/// finite when every residual vanishes).
const SQRT_EPS: f64 = 1e-18;

/// Parallel loops below this length run sequentially (rayon overhead).
const PAR_MIN: usize = 512;

/// Tolerance of the SDF bounds (see `OptProblem::project`).
const CLAMP_TOL: f64 = 1e-9;

/// Parameters of [`dmtet_opt`]; the `[mesh.opt]` table of a config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OptParams {
    /// Run the optimisation (`--opt/--no-opt`). Default true.
    pub enabled: bool,
    /// Adam iterations. Default 100.
    pub iterations: usize,
    /// Adam learning rate of ΔV, in y_ca2 voxel spacings per step. Default 0.05.
    pub learning_rate: f64,
    /// Adam learning rate of ΔSDF, SDF units per step. Default 0.05.
    pub sdf_learning_rate: f64,
    /// Eq. 6 weights `[laplacian, edge length, edge angle, deformation]`. Default [10, 1, 1, 0.5].
    pub lambda: [f64; 4],
    /// Desired edge angle α, degrees. Default 60.
    pub alpha_deg: f64,
    /// Desired edge length ε, in y_ca2 voxel spacings. Default 1.0 (see the module docs).
    pub epsilon_voxels: f64,
    /// Half-width of the uniform random initialisation of δ: ΔV in y_ca2 voxel spacings,
    /// ΔSDF in SDF units (paper: U(−1e−3, 1e−3) in its units). Default 1e−3.
    pub init_scale: f64,
    /// Seed of the random initialisation.
    pub seed: u64,
    /// Upper bound of `|SDF|` at a node during the optimisation (the lower bound is DMTet's
    /// `min_abs_sdf` / `min_boundary_sdf`): keeps each vertex within
    /// `[m/(m+M), M/(m+M)]` of its edge. Default 3.
    pub max_abs_sdf: f64,
    /// A step may not shrink a background tetrahedron below this fraction of its original
    /// volume (nor invert it). Default 0.1.
    pub min_volume_fraction: f64,
    /// Halvings of a step that fails the tetrahedron check before the nodes involved are
    /// reverted to their previous position. Default 4.
    pub max_step_halvings: usize,
    /// Weight of the fidelity term `mean_v (2·y(v) − 1)²` over the interpolated vertices
    /// (not in Eq. 6; see the module docs). Default 10.
    pub fidelity_weight: f64,
    /// Weight of the ΔSDF penalty `mean ‖ΔSDF‖_δ` (not in Eq. 6). Default 0.
    pub sdf_penalty: f64,
    /// Re-split every quad of the marching along its better diagonal after the
    /// optimisation. Default true.
    pub resplit_quads: bool,
}

impl Default for OptParams {
    fn default() -> Self {
        OptParams {
            enabled: true,
            iterations: 100,
            learning_rate: 0.05,
            sdf_learning_rate: 0.05,
            lambda: [10.0, 1.0, 1.0, 0.5],
            alpha_deg: 60.0,
            epsilon_voxels: 1.0,
            init_scale: 1e-3,
            seed: 0,
            max_abs_sdf: 3.0,
            min_volume_fraction: 0.1,
            max_step_halvings: 4,
            fidelity_weight: 10.0,
            sdf_penalty: 0.0,
            resplit_quads: true,
        }
    }
}

impl OptParams {
    /// Checks ranges against the DMTet parameters.
    pub fn validate(&self, dm: &DmtetParams) -> Result<(), DmtetError> {
        let bad = |m: String| Err(DmtetError::BadParams(m));
        let rate_ok = |r: f64| r >= 0.0 && r.is_finite();
        if !rate_ok(self.learning_rate) || !rate_ok(self.sdf_learning_rate) {
            return bad(format!(
                "opt learning rates must be finite and ≥ 0 (got {}, {})",
                self.learning_rate, self.sdf_learning_rate
            ));
        }
        if self.lambda.iter().any(|l| !(*l >= 0.0 && l.is_finite())) {
            return bad(format!("opt lambda {:?} must be finite and ≥ 0", self.lambda));
        }
        if !(self.epsilon_voxels >= 0.0 && self.epsilon_voxels.is_finite()) {
            return bad(format!("opt epsilon_voxels {} must be finite and ≥ 0", self.epsilon_voxels));
        }
        if !(self.alpha_deg > 0.0 && self.alpha_deg < 180.0) {
            return bad(format!("opt alpha_deg {} must be in (0, 180)", self.alpha_deg));
        }
        if !(self.init_scale >= 0.0 && self.init_scale < 1.0) {
            return bad(format!("opt init_scale {} must be in [0, 1)", self.init_scale));
        }
        let m = dm.min_abs_sdf.max(dm.min_boundary_sdf);
        if !(self.max_abs_sdf >= m && self.max_abs_sdf.is_finite()) {
            return bad(format!(
                "opt max_abs_sdf {} must be finite and ≥ min_abs_sdf/min_boundary_sdf ({m})",
                self.max_abs_sdf
            ));
        }
        if !(self.min_volume_fraction > 0.0 && self.min_volume_fraction < 1.0) {
            return bad(format!("opt min_volume_fraction {} must be in (0, 1)", self.min_volume_fraction));
        }
        use crate::params::{at_most, in_range};
        (|| {
            at_most("opt iterations", self.iterations, 10_000)?;
            at_most("opt max_step_halvings", self.max_step_halvings, 60)?;
            in_range("opt fidelity_weight", self.fidelity_weight, 0.0, 1e6)?;
            in_range("opt sdf_penalty", self.sdf_penalty, 0.0, 1e6)
        })()
        .map_err(DmtetError::BadParams)
    }
}

/// `y` and its gradient (per mm, world frame) at the world point `p`, trilinear, voxels
/// outside the grid counting as 0. The value is bit-identical to
/// [`Volume::sample_trilinear`]; the gradient is the derivative of the trilinear
/// interpolant of the cell containing `p` (cells are half-open: `floor` of the voxel
/// coordinate). `inv` is the linear part of the world→voxel map.
pub fn sample_trilinear_grad<T: Scalar>(y: &Volume<T>, inv: &[[f64; 3]; 3], p: [f64; 3]) -> (f64, [f64; 3]) {
    let v = y.world_to_voxel(p);
    let f = v.map(f64::floor);
    if !f.iter().all(|x| x.is_finite()) {
        return (0.0, [0.0; 3]);
    }
    let t = [v[0] - f[0], v[1] - f[1], v[2] - f[2]];
    let (i0, j0, k0) = (f[0] as i64, f[1] as i64, f[2] as i64);
    let mut acc = 0.0;
    let mut gu = [0.0; 3];
    for c in 0..8 {
        let (di, dj, dk) = ((c & 1) as i64, ((c >> 1) & 1) as i64, ((c >> 2) & 1) as i64);
        let wx = if di == 1 { t[0] } else { 1.0 - t[0] };
        let wy = if dj == 1 { t[1] } else { 1.0 - t[1] };
        let wz = if dk == 1 { t[2] } else { 1.0 - t[2] };
        let val = y.get_checked(i0 + di, j0 + dj, k0 + dk).map_or(0.0, T::to_f64);
        if val == 0.0 {
            continue;
        }
        let w = wx * wy * wz;
        if w != 0.0 {
            acc += w * val;
        }
        let (sx, sy, sz) =
            (if di == 1 { 1.0 } else { -1.0 }, if dj == 1 { 1.0 } else { -1.0 }, if dk == 1 { 1.0 } else { -1.0 });
        gu[0] += sx * wy * wz * val;
        gu[1] += wx * sy * wz * val;
        gu[2] += wx * wy * sz * val;
    }
    // ∇_p y = Aᵀ ∇_u y with u = A p + b
    let g = [0, 1, 2].map(|a| inv[0][a] * gu[0] + inv[1][a] * gu[1] + inv[2][a] * gu[2]);
    (acc, g)
}

/// Compressed rows: row `i` is `idx[off[i]..off[i + 1]]`.
#[derive(Clone, Debug, Default)]
struct Csr {
    off: Vec<u32>,
    idx: Vec<u32>,
}

impl Csr {
    /// Rows from `(row, entry)` pairs; entries of a row sorted (deterministic).
    fn from_pairs(rows: usize, mut pairs: Vec<(u32, u32)>) -> Csr {
        pairs.sort_unstable();
        let mut off = vec![0u32; rows + 1];
        for &(r, _) in &pairs {
            off[r as usize + 1] += 1;
        }
        for i in 0..rows {
            off[i + 1] += off[i];
        }
        Csr { off, idx: pairs.into_iter().map(|p| p.1).collect() }
    }

    #[inline]
    fn row(&self, i: usize) -> &[u32] {
        &self.idx[self.off[i] as usize..self.off[i + 1] as usize]
    }
}

/// Sequential sum in index order (deterministic; the terms are computed in parallel).
fn ordered_sum(xs: &[f64]) -> f64 {
    xs.iter().sum()
}

/// The surface graph the loss terms need: triangles, unique edges and incidences, over
/// positions in voxel units.
#[derive(Clone, Debug, Default)]
pub(crate) struct SurfaceGraph {
    /// Triangles (global vertex indices).
    triangles: Vec<[u32; 3]>,
    /// Unique undirected edges, smaller index first, sorted.
    edges: Vec<[u32; 2]>,
    /// Vertex → neighbour vertices.
    nbr: Csr,
    /// Vertex → `2·edge + (0 if the vertex is the edge's first end else 1)`.
    vert_edges: Csr,
    /// Vertex → `3·triangle + corner`.
    vert_tris: Csr,
}

impl SurfaceGraph {
    pub(crate) fn new(num_vertices: usize, triangles: Vec<[u32; 3]>) -> SurfaceGraph {
        let mut edges: Vec<[u32; 2]> = triangles
            .iter()
            .flat_map(|t| (0..3).map(move |k| [t[k].min(t[(k + 1) % 3]), t[k].max(t[(k + 1) % 3])]))
            .collect();
        edges.par_sort_unstable();
        edges.dedup();
        let mut nb = Vec::with_capacity(edges.len() * 2);
        let mut ve = Vec::with_capacity(edges.len() * 2);
        for (e, &[a, b]) in edges.iter().enumerate() {
            nb.push((a, b));
            nb.push((b, a));
            ve.push((a, 2 * e as u32));
            ve.push((b, 2 * e as u32 + 1));
        }
        let vt: Vec<(u32, u32)> = triangles
            .iter()
            .enumerate()
            .flat_map(|(t, tri)| (0..3).map(move |k| (tri[k], 3 * t as u32 + k as u32)))
            .collect();
        SurfaceGraph {
            nbr: Csr::from_pairs(num_vertices, nb),
            vert_edges: Csr::from_pairs(num_vertices, ve),
            vert_tris: Csr::from_pairs(num_vertices, vt),
            edges,
            triangles,
        }
    }
}

/// Laplacian term `mean_i ‖p_i − mean_{j∈N(i)} p_j‖_δ` (vertices with neighbours) and its
/// gradient per vertex.
pub(crate) fn laplacian_term(p: &[[f64; 3]], g: &SurfaceGraph, delta: f64) -> (f64, Vec<[f64; 3]>) {
    let n = p.len();
    // per vertex: (value, unit-ish direction u_i = lap_i / sqrt(|lap_i|² + δ²), 1/|N_i|)
    let per: Vec<(f64, [f64; 3], f64)> = (0..n)
        .into_par_iter()
        .with_min_len(PAR_MIN)
        .map(|i| {
            let nb = g.nbr.row(i);
            if nb.is_empty() {
                return (0.0, [0.0; 3], 0.0);
            }
            let inv = 1.0 / nb.len() as f64;
            let mut m = [0.0; 3];
            for &j in nb {
                m = add(m, p[j as usize]);
            }
            let lap = sub(p[i], scale(m, inv));
            let r = (dot(lap, lap) + delta * delta).sqrt();
            (r - delta, scale(lap, 1.0 / r), inv)
        })
        .collect();
    let count = (0..n).filter(|&i| !g.nbr.row(i).is_empty()).count().max(1) as f64;
    let vals: Vec<f64> = per.iter().map(|x| x.0).collect();
    let value = ordered_sum(&vals) / count;
    let grad: Vec<[f64; 3]> = (0..n)
        .into_par_iter()
        .with_min_len(PAR_MIN)
        .map(|k| {
            let mut gk = per[k].1;
            for &i in g.nbr.row(k) {
                let (_, u, inv) = per[i as usize];
                gk = sub(gk, scale(u, inv));
            }
            scale(gk, 1.0 / count)
        })
        .collect();
    (value, grad)
}

/// Edge-length term `sqrt(mean_e (‖e‖ − ε)²)` and its gradient per vertex.
pub(crate) fn edge_term(p: &[[f64; 3]], g: &SurfaceGraph, eps: f64) -> (f64, Vec<[f64; 3]>) {
    let ne = g.edges.len();
    if ne == 0 {
        return (0.0, vec![[0.0; 3]; p.len()]);
    }
    // per edge: (residual², d/dp_a of the residual² / 2 = r·(p_a − p_b)/l)
    let per: Vec<(f64, [f64; 3])> = g
        .edges
        .par_iter()
        .with_min_len(PAR_MIN)
        .map(|&[a, b]| {
            let d = sub(p[a as usize], p[b as usize]);
            let l = norm(d);
            let r = l - eps;
            (r * r, if l > 0.0 { scale(d, r / l) } else { [0.0; 3] })
        })
        .collect();
    let sq: Vec<f64> = per.iter().map(|x| x.0).collect();
    let mean = ordered_sum(&sq) / ne as f64;
    let value = (mean + SQRT_EPS).sqrt();
    // d value / d r² = 1 / (2 value ne); d r²/dp_a = 2 r (p_a − p_b)/l
    let c = 1.0 / (value * ne as f64);
    let grad = (0..p.len())
        .into_par_iter()
        .with_min_len(PAR_MIN)
        .map(|k| {
            let mut gk = [0.0; 3];
            for &code in g.vert_edges.row(k) {
                let d = per[(code / 2) as usize].1;
                gk = if code % 2 == 0 { add(gk, d) } else { sub(gk, d) };
            }
            scale(gk, c)
        })
        .collect();
    (value, grad)
}

#[inline]
fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The angle filter σ(a) (degrees) and its derivative.
#[inline]
fn angle_filter(a: f64) -> (f64, f64) {
    let (s1, s2) = (sigmoid(a - 10.0), sigmoid(a - 150.0));
    (1.0 - s1 + s2, -s1 * (1.0 - s1) + s2 * (1.0 - s2))
}

/// The corner angle at `a` of the triangle `(a, b, c)` (radians) and its gradient with
/// respect to `b − a` and `c − a`.
#[inline]
fn corner_angle(u: [f64; 3], v: [f64; 3]) -> (f64, [f64; 3], [f64; 3]) {
    let n = cross(u, v);
    let s = norm(n);
    let c = dot(u, v);
    let th = s.atan2(c);
    let (uu, vv) = (dot(u, u), dot(v, v));
    if s <= 1e-300 || uu == 0.0 || vv == 0.0 {
        return (th, [0.0; 3], [0.0; 3]);
    }
    let nh = scale(n, 1.0 / s);
    let den = uu * vv; // = s² + c²
    let du = scale(sub(scale(cross(v, nh), c), scale(v, s)), 1.0 / den);
    let dv = scale(sub(scale(cross(nh, u), c), scale(u, s)), 1.0 / den);
    (th, du, dv)
}

/// Angle term `sqrt(mean_a (a − α)² σ(a))` over every triangle corner (degrees) and its
/// gradient per vertex.
pub(crate) fn angle_term(p: &[[f64; 3]], g: &SurfaceGraph, alpha_deg: f64) -> (f64, Vec<[f64; 3]>) {
    let nt = g.triangles.len();
    if nt == 0 {
        return (0.0, vec![[0.0; 3]; p.len()]);
    }
    let deg = 180.0 / std::f64::consts::PI;
    // per triangle: sum of f over its corners and df/dp for its three vertices
    let per: Vec<(f64, [[f64; 3]; 3])> = g
        .triangles
        .par_iter()
        .with_min_len(PAR_MIN)
        .map(|t| {
            let q = t.map(|v| p[v as usize]);
            let mut f = 0.0;
            let mut gr = [[0.0; 3]; 3];
            for k in 0..3 {
                let (a, b, c) = (k, (k + 1) % 3, (k + 2) % 3);
                let (th, du, dv) = corner_angle(sub(q[b], q[a]), sub(q[c], q[a]));
                let ad = th * deg;
                let (sg, dsg) = angle_filter(ad);
                let r = ad - alpha_deg;
                f += r * r * sg;
                let df = (2.0 * r * sg + r * r * dsg) * deg; // per radian
                gr[b] = add(gr[b], scale(du, df));
                gr[c] = add(gr[c], scale(dv, df));
                gr[a] = sub(gr[a], scale(add(du, dv), df));
            }
            (f, gr)
        })
        .collect();
    let fs: Vec<f64> = per.iter().map(|x| x.0).collect();
    let na = 3.0 * nt as f64;
    let value = (ordered_sum(&fs) / na + SQRT_EPS).sqrt();
    let c = 1.0 / (2.0 * value * na);
    let grad = (0..p.len())
        .into_par_iter()
        .with_min_len(PAR_MIN)
        .map(|k| {
            let mut gk = [0.0; 3];
            for &code in g.vert_tris.row(k) {
                gk = add(gk, per[(code / 3) as usize].1[(code % 3) as usize]);
            }
            scale(gk, c)
        })
        .collect();
    (value, grad)
}

/// Deformation term `mean_v ‖d_v‖_δ` over the given displacements and its gradient.
pub(crate) fn deformation_term(d: &[[f64; 3]], delta: f64) -> (f64, Vec<[f64; 3]>) {
    if d.is_empty() {
        return (0.0, Vec::new());
    }
    let n = d.len() as f64;
    let per: Vec<(f64, [f64; 3])> = d
        .par_iter()
        .with_min_len(PAR_MIN)
        .map(|&x| {
            let r = (dot(x, x) + delta * delta).sqrt();
            (r - delta, scale(x, 1.0 / (r * n)))
        })
        .collect();
    let vals: Vec<f64> = per.iter().map(|x| x.0).collect();
    (ordered_sum(&vals) / n, per.into_iter().map(|x| x.1).collect())
}

/// An output vertex: a fixed node or a point on a crossed edge between two variables.
#[derive(Clone, Copy, Debug)]
enum Vert {
    Fixed([f64; 3]),
    /// `(outside variable, inside variable)`.
    Edge(u32, u32),
}

/// An output vertex before the variables are numbered: a fixed node or a point on a
/// crossed edge `(outside node, inside node)`.
#[derive(Clone, Copy, Debug)]
enum NodeVert {
    Fixed([f64; 3]),
    Edge(BgNode, BgNode),
}

impl NodeVert {
    /// The vertex over variable indices (`var_of`: background node → variable).
    fn in_variables(self, var_of: &[u32]) -> Vert {
        match self {
            NodeVert::Fixed(p) => Vert::Fixed(p),
            NodeVert::Edge(o, i) => Vert::Edge(var_of[o.index()], var_of[i.index()]),
        }
    }
}

/// What DMTet's output fixes for the optimisation: every component's vertices in one
/// list, its triangles over that list, and the quads.
struct FixedTopology {
    verts: Vec<NodeVert>,
    /// Start of each component's vertices in `verts` (one more entry than components).
    comp_offset: Vec<usize>,
    /// All triangles over `verts`.
    tris: Vec<[u32; 3]>,
    /// Start of each component's triangles in `tris`.
    tri_offset: Vec<usize>,
    /// Pairs of free triangles cut from one domain tetrahedron.
    quads: Vec<[u32; 2]>,
}

impl FixedTopology {
    fn of(bg: &BackgroundMesh, base: &DmtetOutput, prov: &Provenance) -> FixedTopology {
        let sdf = &base.sdf;
        let mut verts = Vec::new();
        let mut comp_offset = vec![0usize];
        let mut tris: Vec<[u32; 3]> = Vec::new();
        let mut quads: Vec<[u32; 2]> = Vec::new();
        let mut tri_offset = vec![0usize];
        for (c, cs) in base.components.iter().enumerate() {
            let off = verts.len();
            for (v, k) in prov.keys[c].iter().enumerate() {
                let fixed = NodeVert::Fixed(cs.surface.vertices[v]);
                verts.push(match *k {
                    VertexKey::Edge(a, b) => crossing(sdf, a, b).map_or(fixed, |(o, i)| NodeVert::Edge(o, i)),
                    VertexKey::Node(_) => fixed,
                });
            }
            // quads: two free triangles of one domain tetrahedron
            let mut by_tet: Vec<(u32, u32)> = (0..cs.surface.triangles.len())
                .filter(|&t| !cs.contact[t] && (prov.source_tet[c][t] as usize) < bg.num_domain_tets)
                .map(|t| (prov.source_tet[c][t], (tris.len() + t) as u32))
                .collect();
            by_tet.sort_unstable();
            for w in by_tet.windows(2) {
                if w[0].0 == w[1].0 {
                    quads.push([w[0].1, w[1].1]);
                }
            }
            tris.extend(cs.surface.triangles.iter().map(|t| t.map(|x| x + off as u32)));
            comp_offset.push(verts.len());
            tri_offset.push(tris.len());
        }
        FixedTopology { verts, comp_offset, tris, tri_offset, quads }
    }
}

/// The ends `(outside, inside)` of the edge `a–b` when it is a proper crossing
/// (`SDF < 0 < SDF`); `None` otherwise (cannot happen with DMTet's rules; the vertex then
/// stays fixed).
fn crossing(sdf: &[f64], a: BgNode, b: BgNode) -> Option<(BgNode, BgNode)> {
    let (sa, sb) = (sdf[a.index()], sdf[b.index()]);
    if sa < 0.0 && sb > 0.0 {
        Some((a, b))
    } else if sb < 0.0 && sa > 0.0 {
        Some((b, a))
    } else {
        None
    }
}

/// The variables: the nodes at the ends of the crossed edges of `verts`, numbered in node
/// order. Returns the node of each variable and the variable of each of the `num_nodes`
/// nodes (`u32::MAX` for none).
fn number_variables(num_nodes: usize, verts: &[NodeVert]) -> (Vec<u32>, Vec<u32>) {
    let mut var_of = vec![u32::MAX; num_nodes];
    for v in verts {
        if let NodeVert::Edge(o, i) = *v {
            var_of[o.index()] = 0;
            var_of[i.index()] = 0;
        }
    }
    let mut var_node = Vec::new();
    for (n, slot) in var_of.iter_mut().enumerate() {
        if *slot == 0 {
            *slot = var_node.len() as u32;
            var_node.push(n as u32);
        }
    }
    (var_node, var_of)
}

/// The index of each movable variable among the movable ones, `u32::MAX` for the others.
fn movable_index(var_movable: &[bool]) -> Vec<u32> {
    let mut movable = vec![u32::MAX; var_movable.len()];
    let mut nm = 0u32;
    for v in 0..var_movable.len() {
        if var_movable[v] {
            movable[v] = nm;
            nm += 1;
        }
    }
    movable
}

/// Variable → `2·vertex + (0 outside end, 1 inside end)` over the edge vertices.
fn variable_vertices(num_vars: usize, verts: &[Vert]) -> Csr {
    let mut vv = Vec::new();
    for (k, v) in verts.iter().enumerate() {
        if let Vert::Edge(o, i) = *v {
            vv.push((o, 2 * k as u32));
            vv.push((i, 2 * k as u32 + 1));
        }
    }
    Csr::from_pairs(num_vars, vv)
}

/// The domain tetrahedra incident to a movable node, their original volumes, and
/// movable variable → indices into them.
fn movable_tets(bg: &BackgroundMesh, var_of: &[u32], var_movable: &[bool]) -> (Vec<[u32; 4]>, Vec<f64>, Csr) {
    let is_mov = |n: u32| var_of[n as usize] != u32::MAX && var_movable[var_of[n as usize] as usize];
    let tet_ids: Vec<usize> =
        (0..bg.num_domain_tets).into_par_iter().filter(|&t| bg.tets[t].iter().any(|&n| is_mov(n))).collect();
    let tets: Vec<[u32; 4]> = tet_ids.iter().map(|&t| bg.tets[t]).collect();
    let tet_vol0: Vec<f64> = tets
        .iter()
        .map(|t| {
            let p = t.map(|n| bg.nodes[n as usize]);
            signed_volume(p[0], p[1], p[2], p[3])
        })
        .collect();
    let mut vt = Vec::new();
    for (k, t) in tets.iter().enumerate() {
        for &n in t {
            if is_mov(n) {
                vt.push((var_of[n as usize], k as u32));
            }
        }
    }
    (tets, tet_vol0, Csr::from_pairs(var_movable.len(), vt))
}

/// Optimisation variables: ΔV (voxels; zero and unused for nodes that do not move) and
/// ΔSDF, one entry per variable node (see [`OptProblem::var_nodes`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OptState {
    /// ΔV per variable node, in y_ca2 voxel spacings.
    pub dv: Vec<[f64; 3]>,
    /// ΔSDF per variable node.
    pub dsdf: Vec<f64>,
}

/// The Eq. 6 loss at a state and its gradient.
#[derive(Clone, Debug, Default)]
pub struct LossEval {
    /// Unweighted terms `[laplacian, edge length, edge angle, deformation, fidelity, ΔSDF]`.
    pub terms: [f64; 6],
    /// `Σ λ_k · terms[k]`.
    pub total: f64,
    /// d total / d state.
    pub grad: OptState,
    /// Output vertex positions (mm), all components concatenated.
    pub positions: Vec<[f64; 3]>,
    /// SDF per variable node after the sign clamp.
    pub sdf: Vec<f64>,
}

/// Per-variable SDF evaluation: value, d/dx (per mm), d/dΔSDF.
#[derive(Clone, Copy, Debug, Default)]
struct NodeEval {
    s: f64,
    ds_dx: [f64; 3],
    ds_dq: f64,
}

/// One DMTetOpt problem: the fixed DMTet topology, the variables and the loss.
pub struct OptProblem<'a, T: Scalar> {
    bg: &'a BackgroundMesh,
    y: &'a Volume<T>,
    opt: OptParams,
    /// DMTet's output (the topology; positions of the unoptimised surface).
    base: DmtetOutput,
    /// y_ca2 voxel size (mm), the length unit of the loss.
    h: f64,
    inv: [[f64; 3]; 3],
    var_node: Vec<u32>,
    var_movable: Vec<bool>,
    var_sign: Vec<f64>,
    var_min: Vec<f64>,
    var_base: Vec<f64>,
    /// Index of each movable variable among the movable ones (deformation term), or MAX.
    movable: Vec<u32>,
    verts: Vec<Vert>,
    /// Start of each component's vertices in `verts`.
    comp_offset: Vec<usize>,
    /// Start of each component's triangles in the global triangle list.
    tri_offset: Vec<usize>,
    /// Pairs of free triangles cut from one domain tetrahedron (a planar quad split along
    /// one diagonal).
    quads: Vec<[u32; 2]>,
    graph: SurfaceGraph,
    /// Variable → `2·vertex + (0 outside end, 1 inside end)`.
    var_verts: Csr,
    /// Domain tetrahedra incident to a movable node (background node indices) and their
    /// original volumes.
    tets: Vec<[u32; 4]>,
    tet_vol0: Vec<f64>,
    /// Movable variable → indices into `tets`.
    var_tets: Csr,
    /// Background node → variable, or MAX.
    var_of: Vec<u32>,
}

impl<'a, T: Scalar> OptProblem<'a, T> {
    /// Runs DMTet on `bg`/`y` and sets up the optimisation over its output.
    pub fn new(
        bg: &'a BackgroundMesh,
        y: &'a Volume<T>,
        params: &DmtetParams,
        opt: &OptParams,
    ) -> Result<OptProblem<'a, T>, DmtetError> {
        opt.validate(params)?;
        let (base, prov) = dmtet_keyed(bg, y, params)?;
        let sp = y.spacing();
        let h = sp[0].min(sp[1]).min(sp[2]);
        let inv = y
            .affine()
            .inverse()
            .map(|a| a.linear())
            .ok_or_else(|| DmtetError::BadParams("the segmentation's affine is singular".into()))?;
        let topo = FixedTopology::of(bg, &base, &prov);
        let (var_node, var_of) = number_variables(bg.num_nodes(), &topo.verts);
        let verts: Vec<Vert> = topo.verts.iter().map(|v| v.in_variables(&var_of)).collect();
        let nv = var_node.len();
        let sdf = &base.sdf;
        let var_movable: Vec<bool> = var_node.iter().map(|&n| bg.roles[n as usize] == NodeRole::Interior).collect();
        let var_sign: Vec<f64> = var_node.iter().map(|&n| if sdf[n as usize] > 0.0 { 1.0 } else { -1.0 }).collect();
        let var_min: Vec<f64> =
            var_node
                .iter()
                .map(|&n| {
                    if bg.roles[n as usize] == NodeRole::Interior {
                        params.min_abs_sdf
                    } else {
                        params.min_boundary_sdf
                    }
                })
                .collect();
        let var_base: Vec<f64> = var_node.iter().map(|&n| sdf[n as usize]).collect();
        let movable = movable_index(&var_movable);
        let var_verts = variable_vertices(nv, &verts);
        let (tets, tet_vol0, var_tets) = movable_tets(bg, &var_of, &var_movable);
        let graph = SurfaceGraph::new(verts.len(), topo.tris);
        Ok(OptProblem {
            bg,
            y,
            opt: opt.clone(),
            base,
            h,
            inv,
            var_node,
            var_movable,
            var_sign,
            var_min,
            var_base,
            movable,
            verts,
            comp_offset: topo.comp_offset,
            tri_offset: topo.tri_offset,
            quads: topo.quads,
            graph,
            var_verts,
            tets,
            tet_vol0,
            var_tets,
            var_of,
        })
    }

    /// The background node of every variable (the order of [`OptState`]'s entries).
    pub fn var_nodes(&self) -> &[u32] {
        &self.var_node
    }

    /// Whether variable `v` moves (an interior node); the others only have ΔSDF.
    pub fn is_movable(&self, v: usize) -> bool {
        self.var_movable[v]
    }

    /// DMTet's unoptimised output (the topology every state shares).
    pub fn base(&self) -> &DmtetOutput {
        &self.base
    }

    /// The y_ca2 voxel size `h` (mm), the length unit of ΔV and of the loss.
    pub fn voxel_size(&self) -> f64 {
        self.h
    }

    /// Positions (mm) of every background node at state `st` (only interior variable
    /// nodes move).
    pub fn node_positions(&self, st: &OptState) -> Vec<[f64; 3]> {
        (0..self.bg.num_nodes() as u32).map(|n| self.node_pos(n, &st.dv)).collect()
    }

    /// The all-zero state (DMTet's own surface).
    pub fn zero_state(&self) -> OptState {
        let n = self.var_node.len();
        OptState { dv: vec![[0.0; 3]; n], dsdf: vec![0.0; n] }
    }

    /// The paper's random initialisation `U(−init_scale, init_scale)` (SplitMix64 from
    /// `seed`, in variable order), with steps that fail the tetrahedron check removed.
    pub fn initial_state(&self) -> OptState {
        let mut rng = SplitMix64(self.opt.seed ^ 0x9e37_79b9_7f4a_7c15);
        let s = self.opt.init_scale;
        let mut st = self.zero_state();
        for v in 0..self.var_node.len() {
            let r = [rng.uniform(), rng.uniform(), rng.uniform(), rng.uniform()];
            if self.var_movable[v] {
                st.dv[v] = [0, 1, 2].map(|a| s * (2.0 * r[a] - 1.0));
            }
            st.dsdf[v] = s * (2.0 * r[3] - 1.0);
        }
        let zero = self.zero_state().dv;
        self.accept_step(&zero, &mut st.dv);
        self.project(&mut st);
        st
    }

    /// World position (mm) of variable `v` at displacement `d` (voxels).
    #[inline]
    fn var_pos(&self, v: usize, d: &[[f64; 3]]) -> [f64; 3] {
        let x0 = self.bg.nodes[self.var_node[v] as usize];
        if self.var_movable[v] {
            [x0[0] + self.h * d[v][0], x0[1] + self.h * d[v][1], x0[2] + self.h * d[v][2]]
        } else {
            x0
        }
    }

    /// World position (mm) of background node `n` at displacement `d`.
    #[inline]
    fn node_pos(&self, n: u32, d: &[[f64; 3]]) -> [f64; 3] {
        let v = self.var_of[n as usize];
        if v != u32::MAX {
            self.var_pos(v as usize, d)
        } else {
            self.bg.nodes[n as usize]
        }
    }

    fn eval_nodes(&self, st: &OptState) -> Vec<NodeEval> {
        let hi = self.opt.max_abs_sdf;
        (0..self.var_node.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|v| {
                let (raw, g) = if self.var_movable[v] {
                    let (yv, gy) = sample_trilinear_grad(self.y, &self.inv, self.var_pos(v, &st.dv));
                    (2.0 * yv - 1.0 + st.dsdf[v], scale(gy, 2.0))
                } else {
                    (self.var_base[v] + st.dsdf[v], [0.0; 3])
                };
                let sign = self.var_sign[v];
                let lo = self.var_min[v];
                let a = sign * raw;
                // within CLAMP_TOL of a bound (where the projection puts it) the value is
                // the bound and the gradient still flows
                if a < lo - CLAMP_TOL {
                    NodeEval { s: sign * lo, ds_dx: [0.0; 3], ds_dq: 0.0 }
                } else if a > hi + CLAMP_TOL {
                    NodeEval { s: sign * hi, ds_dx: [0.0; 3], ds_dq: 0.0 }
                } else {
                    NodeEval { s: sign * a.clamp(lo, hi), ds_dx: g, ds_dq: 1.0 }
                }
            })
            .collect()
    }

    /// Projects ΔSDF so that every node's unclamped SDF lies within its bounds at the
    /// current positions (a node pushed past a bound stays at the bound, with a gradient,
    /// and can come back).
    fn project(&self, st: &mut OptState) {
        let hi = self.opt.max_abs_sdf;
        let q: Vec<f64> = (0..self.var_node.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|v| {
                let base = if self.var_movable[v] {
                    2.0 * self.y.sample_trilinear(self.var_pos(v, &st.dv)) - 1.0
                } else {
                    self.var_base[v]
                };
                let sign = self.var_sign[v];
                let a = sign * (base + st.dsdf[v]);
                let lo = self.var_min[v];
                if a < lo {
                    sign * lo - base
                } else if a > hi {
                    sign * hi - base
                } else {
                    st.dsdf[v]
                }
            })
            .collect();
        st.dsdf = q;
    }

    /// Output vertex positions (mm) for the node evaluation.
    fn positions(&self, st: &OptState, ne: &[NodeEval]) -> Vec<[f64; 3]> {
        self.verts
            .par_iter()
            .with_min_len(PAR_MIN)
            .map(|vt| match *vt {
                Vert::Fixed(p) => p,
                Vert::Edge(o, i) => {
                    let (po, pi) = (self.var_pos(o as usize, &st.dv), self.var_pos(i as usize, &st.dv));
                    let (so, si) = (ne[o as usize].s, ne[i as usize].s);
                    [0, 1, 2].map(|a| (po[a] * si - pi[a] * so) / (si - so))
                }
            })
            .collect()
    }

    /// The loss of Eq. 6 at `st` and its gradient.
    pub fn evaluate(&self, st: &OptState) -> LossEval {
        let h = self.h;
        let lam = self.opt.lambda;
        let ne = self.eval_nodes(st);
        let pos = self.positions(st, &ne);
        let ph: Vec<[f64; 3]> = pos.par_iter().with_min_len(PAR_MIN).map(|p| scale(*p, 1.0 / h)).collect();
        let (l0, g0) = laplacian_term(&ph, &self.graph, SMOOTH_NORM);
        let (l1, g1) = edge_term(&ph, &self.graph, self.opt.epsilon_voxels);
        let (l2, g2) = angle_term(&ph, &self.graph, self.opt.alpha_deg);
        let dm: Vec<[f64; 3]> = (0..self.var_node.len()).filter(|&v| self.var_movable[v]).map(|v| st.dv[v]).collect();
        let (l3, g3) = deformation_term(&dm, SMOOTH_NORM);
        let wf = self.opt.fidelity_weight;
        let (l4, g4) = if wf > 0.0 { self.fidelity_term(&pos) } else { (0.0, Vec::new()) };
        let wq = self.opt.sdf_penalty;
        let (l5, g5) = if wq > 0.0 {
            let qs: Vec<[f64; 3]> = st.dsdf.iter().map(|&q| [q, 0.0, 0.0]).collect();
            deformation_term(&qs, SMOOTH_NORM)
        } else {
            (0.0, Vec::new())
        };
        // d loss / d position (mm) per vertex
        let gp: Vec<[f64; 3]> = (0..pos.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|k| {
                let g = add(add(scale(g0[k], lam[0]), scale(g1[k], lam[1])), scale(g2[k], lam[2]));
                let g = scale(g, 1.0 / h);
                if wf > 0.0 {
                    add(g, scale(g4[k], wf))
                } else {
                    g
                }
            })
            .collect();
        let grads: Vec<([f64; 3], f64)> = (0..self.var_node.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|v| {
                let mut gx = [0.0; 3];
                let mut gs = 0.0;
                for &code in self.var_verts.row(v) {
                    let k = (code / 2) as usize;
                    let Vert::Edge(o, i) = self.verts[k] else { continue };
                    let (o, i) = (o as usize, i as usize);
                    let (po, pi) = (self.var_pos(o, &st.dv), self.var_pos(i, &st.dv));
                    let (so, si) = (ne[o].s, ne[i].s);
                    let dd = si - so;
                    let g = gp[k];
                    if code % 2 == 0 {
                        // v = o: dp/dx_o = s_i/D, dp/ds_o = s_i (x_o − x_i)/D²
                        gx = add(gx, scale(g, si / dd));
                        gs += dot(g, sub(po, pi)) * si / (dd * dd);
                    } else {
                        // v = i: dp/dx_i = −s_o/D, dp/ds_i = s_o (x_i − x_o)/D²
                        gx = add(gx, scale(g, -so / dd));
                        gs += dot(g, sub(pi, po)) * so / (dd * dd);
                    }
                }
                let n = ne[v];
                let mut gq = gs * n.ds_dq;
                if wq > 0.0 {
                    gq += wq * g5[v][0];
                }
                let gd = if self.var_movable[v] {
                    let mut gd = scale(add(gx, scale(n.ds_dx, gs)), h);
                    let m = self.movable[v];
                    gd = add(gd, scale(g3[m as usize], lam[3]));
                    gd
                } else {
                    [0.0; 3]
                };
                (gd, gq)
            })
            .collect();
        let terms = [l0, l1, l2, l3, l4, l5];
        let total = (0..4).map(|k| lam[k] * terms[k]).sum::<f64>() + wf * l4 + wq * l5;
        LossEval {
            terms,
            total,
            grad: OptState { dv: grads.iter().map(|g| g.0).collect(), dsdf: grads.iter().map(|g| g.1).collect() },
            positions: pos,
            sdf: ne.iter().map(|n| n.s).collect(),
        }
    }

    /// Re-splits every quad along the diagonal that maximises the smaller of the two
    /// triangles' minimum angles (the quad is planar: the zero set of a linear function in
    /// one tetrahedron, so both splits are the same surface and neither can touch another
    /// triangle; its diagonals join crossed edges with no node in common, so the new
    /// diagonal is no other triangle's edge). Returns the number of flips.
    pub(crate) fn resplit(&self, tris: &mut [[u32; 3]], pos: &[[f64; 3]]) -> usize {
        let min_angle = |t: [u32; 3]| {
            let p = t.map(|v| pos[v as usize]);
            calcmesh_mesh::quality::triangle_min_angle(p[0], p[1], p[2])
        };
        let mut flips = 0;
        for &[a, b] in &self.quads {
            let (t1, t2) = (tris[a as usize], tris[b as usize]);
            let Some((u, x, v, y)) = quad_cycle(t1, t2) else { continue };
            let now = min_angle(t1).min(min_angle(t2));
            let (n1, n2) = ([x, v, y], [y, u, x]);
            if min_angle(n1).min(min_angle(n2)) > now + 1e-9 {
                tris[a as usize] = n1;
                tris[b as usize] = n2;
                flips += 1;
            }
        }
        flips
    }

    /// Fidelity `mean_v (2·y(v) − 1)²` over the interpolated vertices and its gradient per
    /// vertex (per mm).
    fn fidelity_term(&self, pos: &[[f64; 3]]) -> (f64, Vec<[f64; 3]>) {
        let n = self.verts.iter().filter(|v| matches!(v, Vert::Edge(..))).count().max(1) as f64;
        let per: Vec<(f64, [f64; 3])> = (0..pos.len())
            .into_par_iter()
            .with_min_len(PAR_MIN)
            .map(|k| match self.verts[k] {
                Vert::Fixed(_) => (0.0, [0.0; 3]),
                Vert::Edge(..) => {
                    let (yv, gy) = sample_trilinear_grad(self.y, &self.inv, pos[k]);
                    let r = 2.0 * yv - 1.0;
                    (r * r, scale(gy, 4.0 * r / n))
                }
            })
            .collect();
        let vals: Vec<f64> = per.iter().map(|x| x.0).collect();
        (ordered_sum(&vals) / n, per.into_iter().map(|x| x.1).collect())
    }

    /// True when tetrahedron `k` (of `self.tets`) is acceptable at displacement `d`.
    fn tet_ok(&self, k: usize, d: &[[f64; 3]]) -> bool {
        let p = self.tets[k].map(|n| self.node_pos(n, d));
        let lim = self.opt.min_volume_fraction * self.tet_vol0[k];
        let v = signed_volume(p[0], p[1], p[2], p[3]);
        // the exact predicate only where the float volume is not far above the limit
        v >= lim && (v > 8.0 * lim || orient(p[0], p[1], p[2], p[3]) > 0.0)
    }

    /// Damps `next` (from the valid `prev`) until every tetrahedron incident to a moved
    /// node passes the check: the nodes of failing tetrahedra get their step halved up to
    /// `max_step_halvings` times, then are reverted. Returns the number of nodes whose
    /// step was changed.
    fn accept_step(&self, prev: &[[f64; 3]], next: &mut [[f64; 3]]) -> usize {
        let nv = self.var_node.len();
        let mut halvings = vec![0usize; nv];
        let mut touched = vec![false; nv];
        // tets to check: those incident to a node that moved
        // first round: every candidate tet (all are incident to a movable node)
        let mut check: Vec<u32> = (0..self.tets.len() as u32).collect();
        while !check.is_empty() {
            let bad: Vec<u32> =
                check.par_iter().with_min_len(PAR_MIN).filter(|&&k| !self.tet_ok(k as usize, next)).copied().collect();
            if bad.is_empty() {
                break;
            }
            let mut nodes: Vec<usize> = bad
                .iter()
                .flat_map(|&k| self.tets[k as usize])
                .map(|n| self.var_of[n as usize])
                .filter(|&v| v != u32::MAX && self.var_movable[v as usize])
                .map(|v| v as usize)
                .filter(|&v| next[v] != prev[v])
                .collect();
            nodes.sort_unstable();
            nodes.dedup();
            if nodes.is_empty() {
                // a failing tet whose nodes are all at their previous positions: cannot
                // happen when `prev` is valid; nothing more to undo
                break;
            }
            for &v in &nodes {
                touched[v] = true;
                if halvings[v] < self.opt.max_step_halvings {
                    halvings[v] += 1;
                    next[v] = [0, 1, 2].map(|a| 0.5 * (prev[v][a] + next[v][a]));
                } else {
                    next[v] = prev[v];
                }
            }
            let mut c: Vec<u32> = nodes.iter().flat_map(|&v| self.var_tets.row(v).to_vec()).collect();
            c.sort_unstable();
            c.dedup();
            check = c;
        }
        touched.iter().filter(|&&t| t).count()
    }

    /// The DMTet output at state `st` (same structure as [`OptProblem::base`], edge
    /// vertices moved; `sdf` updated at the variable nodes).
    pub fn surface(&self, st: &OptState) -> DmtetOutput {
        let ne = self.eval_nodes(st);
        let pos = self.positions(st, &ne);
        let mut tris = self.graph.triangles.clone();
        if self.opt.resplit_quads {
            self.resplit(&mut tris, &pos);
        }
        self.output_from(&pos, &ne, &tris)
    }

    fn output_from(&self, pos: &[[f64; 3]], ne: &[NodeEval], tris: &[[u32; 3]]) -> DmtetOutput {
        let mut out = self.base.clone();
        for (c, cs) in out.components.iter_mut().enumerate() {
            let off = self.comp_offset[c];
            for (t, tri) in cs.surface.triangles.iter_mut().enumerate() {
                *tri = tris[self.tri_offset[c] + t].map(|v| v - off as u32);
            }
            for (v, p) in cs.surface.vertices.iter_mut().enumerate() {
                if let Vert::Edge(..) = self.verts[off + v] {
                    *p = pos[off + v];
                }
            }
        }
        for (v, &n) in self.var_node.iter().enumerate() {
            out.sdf[n as usize] = ne[v].s;
        }
        out
    }

    /// Adam over `iterations` steps from `st`; returns the final state and statistics.
    pub fn optimise(&self, mut st: OptState) -> (OptState, OptStats) {
        let nv = self.var_node.len();
        let (b1, b2, eps) = (0.9, 0.999, 1e-8);
        let mut m_d = vec![[0.0; 3]; nv];
        let mut v_d = vec![[0.0; 3]; nv];
        let mut m_q = vec![0.0; nv];
        let mut v_q = vec![0.0; nv];
        let mut stats = OptStats::default();
        let (lr_d, lr_q) = (self.opt.learning_rate, self.opt.sdf_learning_rate);
        for it in 0..self.opt.iterations {
            self.project(&mut st);
            let ev = self.evaluate(&st);
            if it == 0 {
                stats.start = ev.terms;
                stats.start_total = ev.total;
            }
            stats.history.push(ev.total);
            let t = (it + 1) as i32;
            let (c1, c2) = (1.0 - f64::powi(b1, t), 1.0 - f64::powi(b2, t));
            let prev = st.dv.clone();
            type Update = ([f64; 3], [f64; 3], [f64; 3], f64, f64, f64);
            let upd: Vec<Update> = (0..nv)
                .into_par_iter()
                .with_min_len(PAR_MIN)
                .map(|v| {
                    let (mut md, mut vd, mut d) = (m_d[v], v_d[v], st.dv[v]);
                    if self.var_movable[v] {
                        for a in 0..3 {
                            let g = ev.grad.dv[v][a];
                            md[a] = b1 * md[a] + (1.0 - b1) * g;
                            vd[a] = b2 * vd[a] + (1.0 - b2) * g * g;
                            d[a] -= lr_d * (md[a] / c1) / ((vd[a] / c2).sqrt() + eps);
                        }
                    }
                    let g = ev.grad.dsdf[v];
                    let mq = b1 * m_q[v] + (1.0 - b1) * g;
                    let vq = b2 * v_q[v] + (1.0 - b2) * g * g;
                    let q = st.dsdf[v] - lr_q * (mq / c1) / ((vq / c2).sqrt() + eps);
                    (md, vd, d, mq, vq, q)
                })
                .collect();
            for (v, u) in upd.into_iter().enumerate() {
                m_d[v] = u.0;
                v_d[v] = u.1;
                st.dv[v] = u.2;
                m_q[v] = u.3;
                v_q[v] = u.4;
                st.dsdf[v] = u.5;
            }
            stats.rejected_steps += self.accept_step(&prev, &mut st.dv);
            stats.iterations += 1;
        }
        self.project(&mut st);
        let ev = self.evaluate(&st);
        if self.opt.iterations == 0 {
            stats.start = ev.terms;
            stats.start_total = ev.total;
        }
        stats.end = ev.terms;
        stats.end_total = ev.total;
        stats.history.push(ev.total);
        (st, stats)
    }
}

/// What an optimisation run did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OptStats {
    /// Adam steps taken.
    pub iterations: usize,
    /// Unweighted terms at the first evaluation (see [`LossEval::terms`]).
    pub start: [f64; 6],
    /// Unweighted terms at the end.
    pub end: [f64; 6],
    /// Weighted total at the start.
    pub start_total: f64,
    /// Weighted total at the end.
    pub end_total: f64,
    /// Weighted total per evaluation (iterations + 1 entries).
    pub history: Vec<f64>,
    /// Node steps damped or reverted by the tetrahedron check (summed over iterations).
    pub rejected_steps: usize,
}

/// The cycle `u → x → v → y` of the quad made of `t1` and `t2` (oriented triangles sharing
/// the edge `u–v`, `t1 = (u, x, v)` and `t2 = (v, y, u)` up to rotation).
fn quad_cycle(t1: [u32; 3], t2: [u32; 3]) -> Option<(u32, u32, u32, u32)> {
    for r in 0..3 {
        let (u, x, v) = (t1[r], t1[(r + 1) % 3], t1[(r + 2) % 3]);
        for q in 0..3 {
            if t2[q] == v && t2[(q + 2) % 3] == u {
                let y = t2[(q + 1) % 3];
                if y != x {
                    return Some((u, x, v, y));
                }
            }
        }
    }
    None
}

/// DMTet with optimisation: the same structure as [`dmtet`](crate::dmtet::dmtet)'s output
/// (components, contact flags, heart-node tags, triangles), edge vertices moved to their
/// optimised positions (see the [module docs](self)). The report is DMTet's (same counts
/// and steps) under the stage name `"dmtet_opt"`, plus the step `optimise`, the counts
/// `opt_iterations`, `opt_variables`, `opt_movable_nodes`, `opt_rejected_steps`, and the
/// values `loss_{laplacian,edge,angle,deformation}_{start,end}`, `loss_total_{start,end}`,
/// `max_vertex_displacement_mm`, `max_node_displacement_mm`.
pub fn dmtet_opt<T: Scalar>(
    bg: &BackgroundMesh,
    y: &Volume<T>,
    params: &DmtetParams,
    opt: &OptParams,
) -> Result<DmtetOutput, DmtetError> {
    let _span = tracing::info_span!("dmtet_opt").entered();
    let t0 = Instant::now();
    let problem = OptProblem::new(bg, y, params, opt)?;
    let t = Instant::now();
    let init = problem.initial_state();
    let (st, stats) = problem.optimise(init);
    let mut out = problem.surface(&st);
    let mut report = std::mem::take(&mut out.report);
    report.stage = "dmtet_opt".into();
    report.step("optimise", t);
    report.count("opt_iterations", stats.iterations);
    report.count("opt_variables", problem.var_node.len());
    report.count("opt_movable_nodes", problem.var_movable.iter().filter(|&&m| m).count());
    report.count("opt_rejected_steps", stats.rejected_steps);
    for (k, name) in ["laplacian", "edge", "angle", "deformation", "fidelity", "sdf_offset"].iter().enumerate() {
        report.value(&format!("loss_{name}_start"), stats.start[k]);
        report.value(&format!("loss_{name}_end"), stats.end[k]);
    }
    report.value("loss_total_start", stats.start_total);
    report.value("loss_total_end", stats.end_total);
    let mut max_v: f64 = 0.0;
    for (a, b) in out.components.iter().zip(&problem.base.components) {
        for (p, q) in a.surface.vertices.iter().zip(&b.surface.vertices) {
            max_v = max_v.max(norm(sub(*p, *q)));
        }
    }
    let max_n = (0..problem.var_node.len())
        .filter(|&v| problem.var_movable[v])
        .map(|v| norm(st.dv[v]) * problem.h)
        .fold(0.0, f64::max);
    report.value("max_vertex_displacement_mm", max_v);
    report.value("max_node_displacement_mm", max_n);
    if stats.end_total > stats.start_total {
        report.warn(
            "opt_loss_increased",
            format!(
                "the DMTetOpt loss rose from {:.4} to {:.4}; lower the learning rate",
                stats.start_total, stats.end_total
            ),
        );
    }
    report.finish(t0);
    out.report = report;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A jittered closed surface: an octahedron subdivided once, radius 2 (voxel units).
    fn test_surface(seed: u64) -> (Vec<[f64; 3]>, SurfaceGraph) {
        let mut v: Vec<[f64; 3]> =
            vec![[2., 0., 0.], [-2., 0., 0.], [0., 2., 0.], [0., -2., 0.], [0., 0., 2.], [0., 0., -2.]];
        let base = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]];
        let mut tris = Vec::new();
        let mut mid = std::collections::BTreeMap::new();
        let mut m = |a: u32, b: u32, v: &mut Vec<[f64; 3]>| -> u32 {
            *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                let p = scale(add(v[a as usize], v[b as usize]), 0.5);
                v.push(scale(p, 2.0 / norm(p)));
                (v.len() - 1) as u32
            })
        };
        for t in base {
            let (a, b, c) = (t[0], t[1], t[2]);
            let (ab, bc, ca) = (m(a, b, &mut v), m(b, c, &mut v), m(c, a, &mut v));
            tris.extend([[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]);
        }
        let mut rng = SplitMix64(seed);
        for p in v.iter_mut() {
            for a in 0..3 {
                p[a] += 0.3 * (rng.uniform() - 0.5);
            }
        }
        // a short edge 0–6 makes small angles opposite it, so the angle filter is active
        v[6] = add(v[0], scale(sub(v[6], v[0]), 0.08));
        let n = v.len();
        (v, SurfaceGraph::new(n, tris))
    }

    type Term<'a> = &'a dyn Fn(&[[f64; 3]]) -> (f64, Vec<[f64; 3]>);

    fn fd_check(name: &str, p: &[[f64; 3]], f: Term<'_>) {
        let (_, g) = f(p);
        let h = 1e-6;
        let mut worst: f64 = 0.0;
        let gmax = g.iter().flat_map(|x| x.iter()).fold(0.0f64, |m, x| m.max(x.abs()));
        assert!(gmax > 0.0, "{name}: zero gradient");
        for k in 0..p.len() {
            for a in 0..3 {
                let mut q = p.to_vec();
                q[k][a] += h;
                let fp = f(&q).0;
                q[k][a] -= 2.0 * h;
                let fm = f(&q).0;
                let fd = (fp - fm) / (2.0 * h);
                worst = worst.max((fd - g[k][a]).abs() / (gmax * 1e-3 + fd.abs().max(g[k][a].abs())));
            }
        }
        assert!(worst < 1e-4, "{name}: relative gradient error {worst}");
    }

    #[test]
    fn laplacian_gradient_matches_finite_differences() {
        let (p, g) = test_surface(1);
        fd_check("laplacian", &p, &|q| laplacian_term(q, &g, SMOOTH_NORM));
    }

    #[test]
    fn edge_gradient_matches_finite_differences() {
        let (p, g) = test_surface(2);
        fd_check("edge", &p, &|q| edge_term(q, &g, 0.8));
    }

    #[test]
    fn angle_gradient_matches_finite_differences() {
        let (p, g) = test_surface(3);
        let (v, _) = angle_term(&p, &g, 60.0);
        assert!(v > 1.0, "the test surface has a bad angle: {v}");
        fd_check("angle", &p, &|q| angle_term(q, &g, 60.0));
    }

    #[test]
    fn deformation_gradient_matches_finite_differences() {
        let (p, _) = test_surface(4);
        let d: Vec<[f64; 3]> = p.iter().map(|x| scale(*x, 0.01)).collect();
        fd_check("deformation", &d, &|q| deformation_term(q, SMOOTH_NORM));
    }

    #[test]
    fn angle_filter_is_one_outside_ten_to_150_degrees_and_its_derivative_is_right() {
        assert!(angle_filter(2.0).0 > 0.99 && angle_filter(175.0).0 > 0.99);
        assert!(angle_filter(60.0).0 < 1e-10 && angle_filter(120.0).0 < 1e-10);
        for a in [5.0, 9.5, 10.0, 12.0, 60.0, 149.0, 151.0] {
            let fd = (angle_filter(a + 1e-6).0 - angle_filter(a - 1e-6).0) / 2e-6;
            assert!((fd - angle_filter(a).1).abs() < 1e-7, "{a}");
        }
    }

    #[test]
    fn trilinear_gradient_sampler_matches_the_volume_sampler_and_its_derivative() {
        use calcmesh_mesh::Affine;
        let aff = Affine::from_parts([[0.4, 0.05, 0.0], [0.0, 0.45, 0.02], [0.01, 0.0, 0.5]], [1.0, -2.0, 0.5]);
        let y = Volume::from_fn([7, 6, 5], aff, |i, j, k| ((i * 3 + j * 5 + k * 7) % 4) as f32 / 3.0);
        let inv = y.affine().inverse().unwrap().linear();
        let mut rng = SplitMix64(7);
        for _ in 0..200 {
            let u = [rng.uniform() * 8.0 - 1.0, rng.uniform() * 7.0 - 1.0, rng.uniform() * 6.0 - 1.0];
            let p = y.voxel_to_world(u);
            let (v, g) = sample_trilinear_grad(&y, &inv, p);
            assert_eq!(v.to_bits(), y.sample_trilinear(p).to_bits(), "value bits at {u:?}");
            for a in 0..3 {
                let mut q = p;
                q[a] += 1e-7;
                let fp = y.sample_trilinear(q);
                q[a] -= 2e-7;
                let fm = y.sample_trilinear(q);
                assert!(((fp - fm) / 2e-7 - g[a]).abs() < 1e-5, "gradient at {u:?} axis {a}");
            }
        }
    }

    #[test]
    fn splitmix_is_uniform_enough_and_deterministic() {
        let mut a = SplitMix64(5);
        let mut b = SplitMix64(5);
        let xs: Vec<f64> = (0..10000).map(|_| a.uniform()).collect();
        assert!(xs.iter().all(|&x| (0.0..1.0).contains(&x)));
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        assert!((mean - 0.5).abs() < 0.02);
        assert_eq!(xs[17], (0..18).map(|_| b.uniform()).last().unwrap());
    }
}
