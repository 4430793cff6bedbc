//! ConstrainedRemesh (paper Algorithm 5, "Constrained surface remeshing details";
//! DESIGN.md "remesh"): ACVD clustering of the free (non-contact) part of each
//! calcification surface, contact faces and every heart node untouched; every
//! intermediate is tetrahedralised and the best valid one is kept.
//!
//! # One round (SeparateContactSurf → ConstrainedClustering → Merge)
//! Per component surface `S`:
//!
//! 1. **Fixed vertices.** A vertex is *fixed* — a cluster of its own, never moved, its
//!    coordinates, heart node and background node carried over bit for bit — when it is a
//!    heart node (`vertex_node != NO_NODE`), a vertex of a contact triangle
//!    ([`CalcSurface::contact`]), a vertex another surface of the same solid shares
//!    (through its background node, see [`CalcSurface::solid`]), or a non-manifold
//!    vertex. Every other vertex is *free*. Contact triangles have three fixed vertices,
//!    so they map onto themselves: the contact part is never touched.
//! 2. **ACVD** (Valette, Chassery & Prost 2008; [`cluster_vertices`]): each vertex `v`
//!    carries its dual area `ρ_v` (a third of its triangles' areas); a clustering `C`
//!    has the discrete Voronoi energy `E = Σ_c Σ_{v∈c} ρ_v |x_v − γ_c|²`, `γ_c` the
//!    area-weighted centroid of cluster `c`. `round(f·n_free)` seeds (`f` =
//!    [`RemeshParams::cluster_fraction`], the paper's 80 %) are drawn from the free
//!    vertices by a seeded shuffle, the other free vertices join a neighbouring cluster by
//!    breadth-first growth, and greedy boundary swaps follow: along every edge between two
//!    clusters, the vertex that lowers `E` most moves to the other cluster (exact
//!    incremental change, Hartigan's formula), provided its old cluster stays non-empty
//!    and connected (its neighbours in the old cluster form one arc of its one-ring, which
//!    implies global connectivity) and the new cluster is not a fixed vertex's. Sweeps
//!    repeat until no swap lowers `E` (every accepted swap lowers it, so this ends).
//! 3. **Triangulation** from cluster adjacency: each triangle whose three vertices lie in
//!    three distinct clusters gives the triangle of those clusters, oriented like it,
//!    counted with its sign (a simplicial map of a closed surface: the signed counts form
//!    a closed, oriented 2-chain; a wiggly cluster boundary gives pairs that cancel, a
//!    count of ±1 is a triangle, ±2 or more is a non-manifold spot).
//! 4. **Placement.** A single-vertex cluster keeps its vertex. A larger cluster's vertex
//!    is its area-weighted centroid projected onto the *input* (round 0) surface's free
//!    triangles by the BVH closest point. The centroid alone lies on the chord, inside a
//!    convex patch, so rounds would shrink the calcification; projecting keeps every vertex
//!    on the DMTet surface (fidelity is then only the chord error) and off the contact
//!    faces. A projection that lands on a corner or on the heart surface falls back to
//!    the centroid.
//! 5. **Repair.** A new triangle is bad when it lies on an edge with more than two
//!    triangles (except edges between fixed vertices, which the input already had), at a
//!    non-manifold vertex, is duplicated or cancels another, is degenerate or flipped
//!    against the triangle it came from, intersects another triangle of its solid or the
//!    heart surface (exact predicates, `calcmesh_mesh::intersect`), or a cluster lost all
//!    its triangles. The clusters of bad triangles are reverted: each previous-round
//!    vertex in one becomes a cluster of its own pinned at its position, each subdivision
//!    point joins the cluster of a vertex of the previous-round simplex it lies in (a
//!    Sperner labelling, so the previous triangles come back exactly there); the
//!    remaining multiple triangles of a reverted region (a triple counted twice, signed
//!    counts |n| ≥ 2) are flagged like the rest. Then 3–5 repeat, up to
//!    [`RemeshParams::max_repairs`] times. The round is then checked as a whole: same Euler
//!    characteristic and component count as the input, same enclosed-volume sign, and
//!    fidelity to the input within [`RemeshParams::max_distance_voxels`],
//!    [`RemeshParams::mean_distance_voxels`] and [`RemeshParams::max_volume_change`]. A
//!    rejected round ends the chain (the next ones would simplify further).
//!
//! Rounds repeat up to [`RemeshParams::iterations`] (n_remesh = 15) times, each on the
//! previous round's result (fixed vertices stay fixed, so the share of vertices clustered
//! falls from round to round, as the paper notes).
//!
//! # Keeping the best
//! Every candidate of a solid (round 0 = the unremeshed input, then each accepted round)
//! is tetrahedralised as soon as it exists, with the same TetGen switches as the final
//! mesh ([`crate::tetrahedralize`]); solids run in parallel (each TetGen call is its own
//! process). A candidate is valid when TetGen succeeded with no inverted tetrahedron (the
//! surface checks hold by construction and are asserted in the tests). Among valid
//! candidates the one with the highest mean scaled Jacobian wins among those whose minimum
//! dihedral angle reaches [`RemeshParams::min_dihedral_guard_deg`] when any does, else
//! among those whose minimum dihedral is at least the input's; ties go to the larger
//! minimum dihedral, then to the earlier round. A solid
//! stops after [`RemeshParams::patience`] rounds without a better candidate. Round 0 is
//! always a candidate, so remeshing never makes a solid worse by that measure. Solids are
//! remeshed independently; if two chosen solids intersect each other, the later-indexed
//! remeshed one goes back to its input until none do. When every round of a solid was
//! rejected the input is used and the report says so (warning `remesh_fallback` and the
//! counts). The chosen TetGen outputs are stitched without running TetGen again.
//!
//! # Subdivision before clustering
//! With 80 % as many clusters as vertices most clusters would be single vertices and a
//! round would only collapse a fifth of the edges. ACVD needs several vertices per cluster
//! for its Voronoi regions to mean anything, so (like pyacvd's `subdivide`) the free part
//! is subdivided once ([`RemeshParams::subdivide`]) before the clustering, and the cluster
//! count stays 80 % of the *unsubdivided* free vertices: about five subdivision vertices
//! per cluster. Repairs revert a cluster exactly (see step 5), so subdivision points never
//! accumulate.
//!
//! # What it buys (measured, see `examples/bench_remesh.rs`)
//! On the phantoms the DMTet surfaces already have a mean minimum triangle angle of about
//! 41°; ACVD rounds keep it (about 42°, 44° with [`RemeshParams::smoothing`]) while
//! coarsening, and the TetGen quality of the coarser candidates is mostly *lower* than the
//! input's, so round 0 or an early round usually wins. Most of the quality comes from the
//! TetGen settings ([`TetgenParams`]).
//!
//! # Determinism
//! The seed of each round is derived from [`RemeshParams::seed`], the solid's first
//! component index, the member and the round; every loop runs in index order and parallel
//! maps collect in order, so the output does not depend on the thread count.

use crate::dmtet::CalcSurface;
use crate::improve::ImproveParams;
use crate::metrics::{tet_quality, TetQuality};
use crate::parts::CellRoles;
use crate::report::StageReport;
use crate::rng::SplitMix64;
use crate::tetrahedralize::{
    run_tetgen, solid_plc, solids, tetrahedralize_with, CalcMesh, TetError, TetRun, TetgenParams,
};
use calcmesh_mesh::quality::{cross, dot, norm, sub};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::topology::EdgeMap;
use calcmesh_mesh::{intersect, topology, TriSurface, VolumeMesh};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, VecDeque};
use std::time::Instant;

/// Parameters of [`remesh_and_tetrahedralize`]; the `[mesh.remesh]` table of a config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RemeshParams {
    /// Run the remeshing (`--remesh/--no-remesh`). Default true.
    pub enabled: bool,
    /// n_remesh: remeshing rounds. Default 15 (the paper's).
    pub iterations: usize,
    /// Clusters per round as a fraction of the free vertices, in (0, 1]. Default 0.8 (the
    /// paper's).
    pub cluster_fraction: f64,
    /// Seed of the initial cluster seeding; same seed, same surfaces.
    pub seed: u64,
    /// Levels of midpoint subdivision of the free part before each clustering (see the
    /// module docs, step 2). Default 1; 0 clusters the surface's own vertices.
    pub subdivide: usize,
    /// Most ACVD swap sweeps per round. Default 64 (the swaps converge in a few).
    pub max_sweeps: usize,
    /// Most repair passes per round (bad clusters split back into vertices). Default 12.
    pub max_repairs: usize,
    /// Stop a solid's rounds after this many tetrahedralised rounds without a better
    /// candidate (every round is still bounded by `iterations`). Default 3.
    pub patience: usize,
    /// Tangential relaxation steps of the new vertices after each triangulation (each
    /// moves to the mean of its neighbours and is projected back onto the input). Default 0.
    pub smoothing: usize,
    /// Project cluster vertices onto the input surface (see the module docs). Default true.
    pub project: bool,
    /// Largest distance between a candidate and the input surface (either way, sampled at
    /// input vertices and at candidate triangle centroids and edge midpoints), in y_ca2
    /// voxel spacings. Default 0.75.
    pub max_distance_voxels: f64,
    /// Largest mean symmetric distance between a candidate and the input, in y_ca2 voxel
    /// spacings. Default 0.1.
    pub mean_distance_voxels: f64,
    /// Largest relative change of a solid's enclosed volume. Default 0.03.
    pub max_volume_change: f64,
    /// Minimum dihedral angle (degrees) a candidate must reach to be chosen for its mean
    /// scaled Jacobian, when some candidate reaches it. Default 5.
    pub min_dihedral_guard_deg: f64,
}

impl Default for RemeshParams {
    fn default() -> Self {
        RemeshParams {
            enabled: true,
            iterations: 15,
            cluster_fraction: 0.8,
            seed: 0,
            subdivide: 1,
            max_sweeps: 64,
            max_repairs: 12,
            smoothing: 0,
            patience: 3,
            project: true,
            max_distance_voxels: 0.75,
            mean_distance_voxels: 0.1,
            max_volume_change: 0.03,
            min_dihedral_guard_deg: 5.0,
        }
    }
}

impl RemeshParams {
    /// Checks every parameter's range.
    pub fn validate(&self) -> Result<(), RemeshError> {
        let bad = |m: String| Err(RemeshError::BadParams(m));
        if !(self.cluster_fraction > 0.0 && self.cluster_fraction <= 1.0) {
            return bad(format!("cluster_fraction {} must be in (0, 1]", self.cluster_fraction));
        }
        for (name, v) in [
            ("max_distance_voxels", self.max_distance_voxels),
            ("mean_distance_voxels", self.mean_distance_voxels),
            ("max_volume_change", self.max_volume_change),
            ("min_dihedral_guard_deg", self.min_dihedral_guard_deg),
        ] {
            if v.is_nan() || v < 0.0 {
                return bad(format!("{name} {v} must be ≥ 0"));
            }
        }
        if self.subdivide > 3 {
            return bad(format!("subdivide {} must be at most 3", self.subdivide));
        }
        if self.iterations > 1000 {
            return bad(format!("iterations {} must be at most 1000", self.iterations));
        }
        use crate::params::{at_most, in_range};
        (|| {
            at_most("max_sweeps", self.max_sweeps, 1000)?;
            at_most("max_repairs", self.max_repairs, 1000)?;
            at_most("patience", self.patience, 1000)?;
            at_most("smoothing", self.smoothing, 1000)?;
            in_range("max_distance_voxels", self.max_distance_voxels, 0.0, 100.0)?;
            in_range("mean_distance_voxels", self.mean_distance_voxels, 0.0, 100.0)?;
            in_range("min_dihedral_guard_deg", self.min_dihedral_guard_deg, 0.0, 60.0)
        })()
        .map_err(RemeshError::BadParams)
    }
}

/// Errors of [`remesh_and_tetrahedralize`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RemeshError {
    /// Parameters out of range.
    #[error("invalid remesh parameter: {0}")]
    BadParams(String),
    /// The final tetrahedralisation failed.
    #[error(transparent)]
    Tetrahedralize(#[from] TetError),
}

/// Why a remeshing round (or a candidate) was not kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[non_exhaustive]
pub enum Rejection {
    /// The repair passes did not remove every bad triangle.
    Repair,
    /// The Euler characteristic or the number of components changed.
    Topology,
    /// The enclosed volume changed sign or by more than [`RemeshParams::max_volume_change`].
    Volume,
    /// Farther from the input than [`RemeshParams::max_distance_voxels`] /
    /// [`RemeshParams::mean_distance_voxels`].
    Distance,
    /// TetGen failed (or made an inverted tetrahedron) on the candidate.
    Tetgen,
    /// It intersects another solid's chosen surface.
    CrossIntersection,
}

impl Rejection {
    /// Short code used in the report counts (`rejected_<code>`).
    pub fn code(self) -> &'static str {
        match self {
            Rejection::Repair => "repair",
            Rejection::Topology => "topology",
            Rejection::Volume => "volume",
            Rejection::Distance => "distance",
            Rejection::Tetgen => "tetgen",
            Rejection::CrossIntersection => "cross_intersection",
        }
    }
}

/// What happened to one solid (an outer component with its cavities).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SolidRemesh {
    /// Component indices: the outer surface, then its cavities.
    pub members: Vec<usize>,
    /// Remeshing rounds tried (accepted or not).
    pub rounds_tried: usize,
    /// Rounds accepted (candidates besides the input).
    pub rounds_accepted: usize,
    /// The candidate kept: 0 = the input.
    pub round_chosen: usize,
    /// Why rounds or candidates were not kept.
    pub rejections: Vec<(usize, Rejection)>,
    /// Vertices and triangles of the chosen surfaces.
    pub vertices: usize,
    /// Triangles of the chosen surfaces.
    pub triangles: usize,
    /// Quality of each candidate's tetrahedra (`None`: TetGen failed), by round.
    pub quality: Vec<Option<TetQuality>>,
    /// Per candidate: (largest, mean) distance to the input (mm) and relative volume change.
    pub fidelity: Vec<[f64; 3]>,
    /// Seconds spent on the rounds (clustering, repair, checks).
    pub seconds_rounds: f64,
    /// Triangles of each candidate.
    pub candidate_triangles: Vec<usize>,
    /// Repair statistics over the rounds.
    pub repairs: RoundStats,
}

/// Output of [`remesh_and_tetrahedralize`].
#[derive(Clone, Debug, Default)]
pub struct RemeshOutput {
    /// The chosen surfaces (same order and `solid` structure as the input components).
    /// Solids that [`crate::improve`] changed are bounded by
    /// [`CalcMesh::final_components`] instead.
    pub components: Vec<CalcSurface>,
    /// Their tetrahedralisation, stitched to the heart.
    pub calc: CalcMesh,
    /// Rounds tried, rounds chosen, why candidates were rejected, timings.
    pub report: StageReport,
    /// Per solid ([`crate::tetrahedralize`]'s order): rounds, choice, rejections.
    pub solids: Vec<SolidRemesh>,
}

// ---------------------------------------------------------------------------------------
// Small helpers
// ---------------------------------------------------------------------------------------

/// Seed of one round of one member of one solid.
fn round_seed(seed: u64, solid: usize, member: usize, round: usize) -> u64 {
    let mut g = SplitMix64(seed ^ 0x5eed_ac5d);
    let a = g.next_u64() ^ (solid as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut g = SplitMix64(a);
    let b = g.next_u64() ^ ((member as u64) << 32 | round as u64);
    SplitMix64(b).next_u64()
}

fn tri_normal(p: [[f64; 3]; 3]) -> [f64; 3] {
    cross(sub(p[1], p[0]), sub(p[2], p[0]))
}

/// Incident triangles per vertex (CSR: offsets, triangle indices in ascending order).
fn vertex_triangles(nv: usize, tris: &[[u32; 3]]) -> (Vec<u32>, Vec<u32>) {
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
fn one_ring(v: u32, inc: &[u32], tris: &[[u32; 3]], out: &mut Vec<u32>) -> bool {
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
struct Rings {
    off: Vec<u32>,
    ring: Vec<u32>,
    manifold: Vec<bool>,
}

impl Rings {
    fn new(nv: usize, tris: &[[u32; 3]]) -> Rings {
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

    fn of(&self, v: usize) -> &[u32] {
        &self.ring[self.off[v] as usize..self.off[v + 1] as usize]
    }
}

/// Dual area of each vertex: a third of the areas of its triangles.
fn dual_areas(s: &TriSurface) -> Vec<f64> {
    let mut rho = vec![0.0; s.num_vertices()];
    for t in 0..s.num_triangles() {
        let a = norm(tri_normal(s.corners(t))) / 6.0;
        for &v in &s.triangles[t] {
            rho[v as usize] += a;
        }
    }
    rho
}

// ---------------------------------------------------------------------------------------
// ACVD clustering
// ---------------------------------------------------------------------------------------

/// The result of [`cluster_vertices`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Clustering {
    /// Cluster of each vertex, numbered in order of each cluster's smallest vertex.
    pub cluster: Vec<u32>,
    /// Number of clusters.
    pub num_clusters: usize,
    /// Vertices that were free (not fixed, manifold, used by a triangle).
    pub free_vertices: usize,
    /// Seeds drawn: `num_seeds` clamped to `1..=free_vertices` (0 when none is free).
    pub seeds: usize,
    /// Energy `E` after the seeding and after every sweep, mm⁴.
    pub energy: Vec<f64>,
    /// Swaps made.
    pub swaps: usize,
    /// Effective fixed flags (the given ones, plus non-manifold and unused vertices).
    pub fixed: Vec<bool>,
}

/// Per-cluster running sums of the ACVD energy, in coordinates relative to `origin`.
struct Sums {
    mass: Vec<f64>,
    moment: Vec<[f64; 3]>,
    size: Vec<u32>,
}

impl Sums {
    fn centroid(&self, c: usize) -> [f64; 3] {
        let m = self.mass[c];
        self.moment[c].map(|x| x / m)
    }

    fn add(&mut self, c: usize, rho: f64, x: [f64; 3], sign: f64) {
        self.mass[c] += sign * rho;
        for k in 0..3 {
            self.moment[c][k] += sign * rho * x[k];
        }
        if sign > 0.0 {
            self.size[c] += 1;
        } else {
            self.size[c] -= 1;
        }
    }
}

fn cluster_energy(x: &[[f64; 3]], rho: &[f64], cluster: &[u32], sums: &Sums) -> f64 {
    let mut e = 0.0;
    for v in 0..x.len() {
        let d = sub(x[v], sums.centroid(cluster[v] as usize));
        e += rho[v] * dot(d, d);
    }
    e
}

/// ACVD clustering of the vertices of `s` (see the [module docs](self), step 2): fixed
/// vertices (`fixed[v]`, plus non-manifold and unused ones) are clusters of their own;
/// `num_seeds` clusters (at most the number of free vertices, at least one when any is
/// free) are seeded among the free ones (seeded shuffle of `seed`), grown breadth-first, then improved by greedy boundary swaps (at most
/// `max_sweeps` sweeps) that each lower the energy. Free vertices that no seed reaches
/// (free islands between fixed vertices) become clusters of their own.
pub fn cluster_vertices(s: &TriSurface, fixed: &[bool], num_seeds: usize, seed: u64, max_sweeps: usize) -> Clustering {
    let nv = s.num_vertices();
    let rings = Rings::new(nv, &s.triangles);
    let fixed: Vec<bool> = (0..nv).map(|v| fixed.get(v).copied().unwrap_or(false) || !rings.manifold[v]).collect();
    let free: Vec<u32> = (0..nv as u32).filter(|&v| !fixed[v as usize]).collect();
    let k = if free.is_empty() { 0 } else { num_seeds.clamp(1, free.len()) };
    // seeded shuffle (Fisher–Yates), the first k are seeds
    let mut order = free.clone();
    let mut g = SplitMix64(seed);
    for i in (1..order.len()).rev() {
        let j = g.below(i + 1);
        order.swap(i, j);
    }
    let mut cluster = vec![u32::MAX; nv];
    let mut queue = VecDeque::with_capacity(free.len());
    for (c, &v) in order[..k].iter().enumerate() {
        cluster[v as usize] = c as u32;
        queue.push_back(v);
    }
    while let Some(v) = queue.pop_front() {
        for &w in rings.of(v as usize) {
            if !fixed[w as usize] && cluster[w as usize] == u32::MAX {
                cluster[w as usize] = cluster[v as usize];
                queue.push_back(w);
            }
        }
    }
    let mut next = k as u32;
    for v in 0..nv {
        if cluster[v] == u32::MAX {
            cluster[v] = next;
            next += 1;
        }
    }
    let nc = next as usize;
    let locked: Vec<bool> = {
        let mut l = vec![false; nc];
        for v in 0..nv {
            if fixed[v] {
                l[cluster[v] as usize] = true;
            }
        }
        l
    };
    // energy sums in local coordinates (the differences stay exact-ish far from the origin)
    let origin = s.vertices.first().copied().unwrap_or([0.0; 3]);
    let x: Vec<[f64; 3]> = s.vertices.iter().map(|&p| sub(p, origin)).collect();
    let mut rho = dual_areas(s);
    let mean_rho = rho.iter().sum::<f64>() / nv.max(1) as f64;
    for r in rho.iter_mut() {
        *r = r.max(1e-12 * mean_rho).max(f64::MIN_POSITIVE);
    }
    let mut sums = Sums { mass: vec![0.0; nc], moment: vec![[0.0; 3]; nc], size: vec![0; nc] };
    for v in 0..nv {
        sums.add(cluster[v] as usize, rho[v], x[v], 1.0);
    }
    let em = EdgeMap::new(s);
    let mean_len2 = if em.num_edges() > 0 {
        em.edges()
            .iter()
            .map(|e| {
                let d = sub(x[e[0] as usize], x[e[1] as usize]);
                dot(d, d)
            })
            .sum::<f64>()
            / em.num_edges() as f64
    } else {
        0.0
    };
    let eps = 1e-12 * mean_rho * mean_len2;
    let mut energy = vec![cluster_energy(&x, &rho, &cluster, &sums)];
    // ΔE of moving v from its cluster a to b (Hartigan): ρ m_b/(m_b+ρ)|x−γ_b|² − ρ m_a/(m_a−ρ)|x−γ_a|²
    let delta = |sums: &Sums, v: usize, a: usize, b: usize| -> f64 {
        let r = rho[v];
        let (ma, mb) = (sums.mass[a], sums.mass[b]);
        let da = sub(x[v], sums.centroid(a));
        let db = sub(x[v], sums.centroid(b));
        r * mb / (mb + r) * dot(db, db) - r * ma / (ma - r) * dot(da, da)
    };
    // v's neighbours in cluster a form one arc of its ring (or there are none)
    let contiguous = |cluster: &[u32], v: usize, a: u32| -> bool {
        let ring = rings.of(v);
        let n = ring.len();
        let inside = |i: usize| cluster[ring[i % n] as usize] == a;
        (0..n).filter(|&i| inside(i + 1) && !inside(i)).count() <= 1
    };
    let mut swaps = 0;
    for _ in 0..max_sweeps {
        let mut moved = 0;
        for e in em.edges() {
            let (u, v) = (e[0] as usize, e[1] as usize);
            let (cu, cv) = (cluster[u] as usize, cluster[v] as usize);
            if cu == cv {
                continue;
            }
            let mut best: Option<(f64, usize, usize, usize)> = None;
            for (w, from, to) in [(u, cu, cv), (v, cv, cu)] {
                if fixed[w] || locked[to] || sums.size[from] < 2 {
                    continue;
                }
                let d = delta(&sums, w, from, to);
                if d < -eps && best.is_none_or(|b| d < b.0) && contiguous(&cluster, w, from as u32) {
                    best = Some((d, w, from, to));
                }
            }
            if let Some((_, w, from, to)) = best {
                sums.add(from, rho[w], x[w], -1.0);
                sums.add(to, rho[w], x[w], 1.0);
                cluster[w] = to as u32;
                moved += 1;
            }
        }
        swaps += moved;
        if moved == 0 {
            break;
        }
        // recompute the sums exactly (no drift), then the energy
        sums.mass.iter_mut().for_each(|m| *m = 0.0);
        sums.moment.iter_mut().for_each(|m| *m = [0.0; 3]);
        sums.size.iter_mut().for_each(|m| *m = 0);
        for v in 0..nv {
            sums.add(cluster[v] as usize, rho[v], x[v], 1.0);
        }
        energy.push(cluster_energy(&x, &rho, &cluster, &sums));
    }
    let (cluster, num_clusters) = renumber(&cluster);
    Clustering { cluster, num_clusters, free_vertices: free.len(), seeds: k, energy, swaps, fixed }
}

/// Renumbers cluster ids in order of each cluster's smallest vertex, dropping empty ones.
fn renumber(cluster: &[u32]) -> (Vec<u32>, usize) {
    let mut map: HashMap<u32, u32> = HashMap::new();
    let out = cluster
        .iter()
        .map(|&c| {
            let n = map.len() as u32;
            *map.entry(c).or_insert(n)
        })
        .collect();
    (out, map.len())
}

// ---------------------------------------------------------------------------------------
// One round on one solid
// ---------------------------------------------------------------------------------------

/// What a round needs to know about the solid's input (round 0) and its surroundings.
struct SolidCtx {
    /// Index of the solid (for the seeds).
    index: usize,
    /// The input surfaces of the members.
    inputs: Vec<CalcSurface>,
    /// Per member: BVH of the input's free (non-contact) triangles, for the projection.
    free_bvh: Vec<TriangleBvh>,
    /// Per member: the input triangle of each triangle of `free_bvh`.
    free_tris: Vec<Vec<u32>>,
    /// Per member: Euler characteristic and edge-connected components of the input.
    topo: Vec<(i64, usize)>,
    /// All members' input triangles (distances).
    input_bvh: TriangleBvh,
    /// Sample points of the input: its vertices.
    input_points: Vec<[f64; 3]>,
    /// Signed enclosed volume of the input, per member.
    volumes: Vec<f64>,
    /// Background nodes shared by two members (sorted): such vertices are fixed.
    shared_bg: Vec<u32>,
    /// The heart surface near the solid (`vertex_node` = heart nodes).
    heart_patch: TriSurface,
    /// Its BVH.
    heart_bvh: TriangleBvh,
    /// The y_ca2 spacing, mm.
    spacing: f64,
}

fn euler_and_components(s: &TriSurface) -> (i64, usize) {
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

fn vertex_node_of(c: &CalcSurface, v: usize) -> u32 {
    c.surface.vertex_node.as_ref().and_then(|n| n.get(v).copied()).unwrap_or(NO_NODE)
}

fn bg_node_of(c: &CalcSurface, v: usize) -> u32 {
    c.bg_node.get(v).copied().unwrap_or(NO_NODE)
}

fn bbox_of(points: impl Iterator<Item = [f64; 3]>) -> ([f64; 3], [f64; 3]) {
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

impl SolidCtx {
    fn new(
        index: usize,
        inputs: Vec<CalcSurface>,
        heart_surface: &TriSurface,
        heart_bvh: &TriangleBvh,
        spacing: f64,
    ) -> SolidCtx {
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
        let ids = heart_bvh.triangles_overlapping_box(lo, hi);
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
            spacing,
        }
    }

    fn fixed_vertices(&self, c: &CalcSurface) -> Vec<bool> {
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

/// Surfaces concatenated without merging vertices.
fn combine_plain<'a>(parts: impl Iterator<Item = &'a TriSurface>) -> TriSurface {
    let mut s = TriSurface::default();
    for p in parts {
        let off = s.vertices.len() as u32;
        s.vertices.extend_from_slice(&p.vertices);
        s.triangles.extend(p.triangles.iter().map(|t| t.map(|v| v + off)));
    }
    s
}

/// Key that identifies a vertex across surfaces: its heart node, else its background
/// node, else nothing (a vertex of its own).
fn merge_key(vertex_node: u32, bg_node: u32) -> Option<u64> {
    if vertex_node != NO_NODE {
        Some(vertex_node as u64)
    } else if bg_node != NO_NODE {
        Some((1u64 << 32) | bg_node as u64)
    } else {
        None
    }
}

/// The index in `s` of a vertex at `p` with merge key `key` ([`merge_key`]): the vertex
/// already added under that key, else a new one (always new without a key).
fn merged_vertex(s: &mut TriSurface, keys: &mut HashMap<u64, u32>, key: Option<u64>, p: [f64; 3]) -> u32 {
    let mut push = || {
        s.vertices.push(p);
        (s.vertices.len() - 1) as u32
    };
    match key {
        Some(k) => *keys.entry(k).or_insert_with(push),
        None => push(),
    }
}

/// Per member of a round in progress: the previous surface (subdivided) and its clustering.
struct Work {
    /// The previous round's surface, subdivided; its first `num_prev` vertices are the
    /// previous round's vertices, in order.
    prev: CalcSurface,
    /// Per vertex of `prev`: the previous-round vertices of the smallest previous-round
    /// simplex it lies in (itself; an edge's two ends; a triangle's corners), `u32::MAX`
    /// padded.
    home: Vec<[u32; 3]>,
    cluster: Vec<u32>,
    num_clusters: usize,
    /// Per cluster: it is a fixed vertex's (never merged with anything by ACVD).
    locked: Vec<bool>,
    /// Per cluster: the previous-round vertex it stands for exactly (a fixed vertex, or a
    /// cluster reverted by the repair), else `u32::MAX`.
    pinned: Vec<u32>,
    rho: Vec<f64>,
    /// Vertices that are non-manifold in `prev` (exempt from the fan check).
    nonmanifold: Vec<bool>,
}

/// The triangulation of one member from its clusters.
struct Tri {
    tris: Vec<[u32; 3]>,
    /// The `prev` triangle each came from (same orientation).
    src: Vec<u32>,
    /// Cluster positions.
    pos: Vec<[f64; 3]>,
    /// Per cluster: the `prev` vertex it is exactly (single-vertex or pinned cluster), else
    /// `u32::MAX`. Triangles of exact clusters only are pieces of the previous surface.
    rep: Vec<u32>,
    /// Clusters flagged bad.
    bad: Vec<bool>,
    /// Bad-triangle counts by [`FLAG_NAMES`].
    why: [usize; 7],
}

impl Tri {
    fn is_new(&self, t: usize) -> bool {
        self.tris[t].iter().any(|&c| self.rep[c as usize] == u32::MAX)
    }

    fn flag(&mut self, t: usize) {
        for c in self.tris[t] {
            self.bad[c as usize] = true;
        }
    }
}

/// What the repair counts, in [`RoundStats::flags`] order.
pub const FLAG_NAMES: [&str; 7] = [
    "vertex_on_heart",
    "double_triangle",
    "non_manifold_edge",
    "lost_cluster",
    "non_manifold_vertex",
    "flipped",
    "intersection",
];

impl Work {
    fn triangulate(&self, ctx: &SolidCtx, member: usize, project: bool) -> Tri {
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
        let rep: Vec<u32> = (0..nc)
            .map(|c| {
                if self.pinned[c] != u32::MAX {
                    self.pinned[c]
                } else if size[c] == 1 {
                    first[c]
                } else {
                    u32::MAX
                }
            })
            .collect();
        let mut bad = vec![false; nc];
        let mut why = [0usize; 7];
        let tol = 1e-6 * ctx.spacing;
        let pos: Vec<[f64; 3]> = (0..nc)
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
                        if !corner && ctx.heart_bvh.distance(q) > tol {
                            p = q;
                        }
                    }
                }
                if ctx.heart_bvh.distance(p) <= tol {
                    bad[c] = true;
                    why[0] += 1;
                }
                p
            })
            .collect();
        // triangles of three distinct clusters, accumulated by sorted triple with their
        // signed multiplicity (a 2-chain: a wiggly cluster boundary gives pairs that cancel)
        let mut index: HashMap<[u32; 3], usize> = HashMap::new();
        // (sorted triple, net multiplicity, first source of each orientation)
        let mut entries: Vec<([u32; 3], i32, [u32; 2])> = Vec::new();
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

    /// Flags the clusters of bad triangles (topology and geometry of this member).
    fn check(&self, t: &mut Tri) {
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
    fn revert(&mut self, bad: &[bool], rep: &[u32]) -> usize {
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

/// Tangential relaxation of the non-exact cluster vertices of `t` (Jacobi steps: the mean
/// of the neighbours, projected onto the member's input free triangles; a step that would
/// put a vertex on the heart is not taken).
fn relax(t: &mut Tri, ctx: &SolidCtx, member: usize, steps: usize) {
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
    let tol = 1e-6 * ctx.spacing;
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
                    Some((_, _, q)) if ctx.heart_bvh.distance(q) > tol => q,
                    _ => t.pos[c],
                }
            })
            .collect();
        t.pos = next;
    }
}

/// Fidelity of candidate surfaces to the solid's input: (largest distance, mean symmetric
/// distance) in mm and the relative volume change.
fn fidelity(ctx: &SolidCtx, cand: &[CalcSurface]) -> [f64; 3] {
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
fn subdivide(ctx: &SolidCtx, c: &CalcSurface, fixed: &[bool], home: &[[u32; 3]]) -> (CalcSurface, Vec<[u32; 3]>) {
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

/// One remeshing round of a solid: `prev` (its members) → the next surfaces.
fn remesh_round(
    prev: &[CalcSurface],
    ctx: &SolidCtx,
    round: usize,
    p: &RemeshParams,
    stats: &mut RoundStats,
) -> Result<Vec<CalcSurface>, Rejection> {
    let mut work: Vec<Work> = prev
        .iter()
        .enumerate()
        .map(|(m, c0)| {
            let fixed0 = ctx.fixed_vertices(c0);
            let free0 = fixed0.iter().filter(|&&f| !f).count();
            let mut c = c0.clone();
            let mut fixed = fixed0;
            let mut home: Vec<[u32; 3]> =
                (0..c0.surface.num_vertices() as u32).map(|v| [v, u32::MAX, u32::MAX]).collect();
            for _ in 0..p.subdivide {
                let (c2, h2) = subdivide(ctx, &c, &fixed, &home);
                c = c2;
                home = h2;
                fixed = ctx.fixed_vertices(&c);
            }
            let seeds = (p.cluster_fraction * free0 as f64).round() as usize;
            let cl = cluster_vertices(&c.surface, &fixed, seeds, round_seed(p.seed, ctx.index, m, round), p.max_sweeps);
            let nonmanifold = (0..c.surface.num_vertices()).map(|v| cl.fixed[v] && !fixed[v]).collect();
            let mut locked = vec![false; cl.num_clusters];
            let mut pinned = vec![u32::MAX; cl.num_clusters];
            for v in 0..c.surface.num_vertices() {
                if cl.fixed[v] {
                    locked[cl.cluster[v] as usize] = true;
                    pinned[cl.cluster[v] as usize] = v as u32;
                }
            }
            Work {
                rho: dual_areas(&c.surface),
                prev: c,
                home,
                cluster: cl.cluster,
                num_clusters: cl.num_clusters,
                locked,
                pinned,
                nonmanifold,
            }
        })
        .collect();
    let mut tris: Vec<Tri>;
    let mut pass = 0;
    loop {
        tris = work.iter().enumerate().map(|(m, w)| w.triangulate(ctx, m, p.project)).collect();
        for (m, t) in tris.iter_mut().enumerate() {
            relax(t, ctx, m, p.smoothing);
        }
        for (w, t) in work.iter().zip(tris.iter_mut()) {
            w.check(t);
        }
        intersection_flags(&work, &mut tris, ctx);
        for t in &tris {
            for k in 0..7 {
                stats.flags[k] += t.why[k];
            }
        }
        // flags on single-vertex clusters alone mark what the previous round already had
        let any_bad = tris.iter().any(|t| t.bad.iter().zip(&t.rep).any(|(&b, &r)| b && r == u32::MAX));
        if !any_bad {
            break;
        }
        if pass >= p.max_repairs {
            return Err(Rejection::Repair);
        }
        pass += 1;
        stats.passes += 1;
        for (w, t) in work.iter_mut().zip(&tris) {
            w.revert(&t.bad, &t.rep);
        }
    }
    let out: Vec<CalcSurface> = work.iter().zip(&tris).map(|(w, t)| build_member(w, t)).collect();
    for (m, c) in out.iter().enumerate() {
        if euler_and_components(&c.surface) != ctx.topo[m] {
            return Err(Rejection::Topology);
        }
        let v = topology::enclosed_volume(&c.surface);
        if v * ctx.volumes[m] <= 0.0 || v.is_nan() {
            return Err(Rejection::Volume);
        }
    }
    Ok(out)
}

/// Repair statistics of rounds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoundStats {
    /// Repair passes (beyond the first triangulation of each round).
    pub passes: usize,
    /// Bad triangles (or clusters) found, by [`FLAG_NAMES`].
    pub flags: [usize; 7],
}

/// The member surface of a finished round: used clusters in order of their smallest vertex.
fn build_member(w: &Work, t: &Tri) -> CalcSurface {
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

/// Flags clusters of new triangles that meet another triangle of the solid or the heart
/// surface away from the vertices they share (pairs of unchanged triangles are left
/// alone: they were there before).
fn intersection_flags(work: &[Work], tris: &mut [Tri], ctx: &SolidCtx) {
    let mut s = TriSurface::default();
    let mut keys: HashMap<u64, u32> = HashMap::new();
    // owner of each combined triangle: (member, triangle) or heart (member = MAX)
    let mut owner: Vec<(u32, u32)> = Vec::new();
    for (m, (w, t)) in work.iter().zip(tris.iter()).enumerate() {
        let map: Vec<u32> = (0..w.num_clusters)
            .map(|c| {
                let key = if t.rep[c] != u32::MAX {
                    let v = t.rep[c] as usize;
                    merge_key(vertex_node_of(&w.prev, v), bg_node_of(&w.prev, v))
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
            match merge_key(n, NO_NODE).and_then(|k| keys.get(&k).copied()) {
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

// ---------------------------------------------------------------------------------------
// Candidates, choice, stitching
// ---------------------------------------------------------------------------------------

/// The remeshing rounds of one solid.
#[derive(Clone, Debug, Default)]
pub struct SolidRounds {
    /// Component indices: the outer surface, then its cavities.
    pub members: Vec<usize>,
    /// Candidate surfaces, per round (index 0: the input), each with one surface per member.
    pub candidates: Vec<Vec<CalcSurface>>,
    /// Per candidate: (largest, mean) distance to the input (mm), relative volume change.
    pub fidelity: Vec<[f64; 3]>,
    /// Rounds tried.
    pub rounds_tried: usize,
    /// The round that ended the chain and why, if one was rejected.
    pub rejected: Option<(usize, Rejection)>,
    /// Seconds spent.
    pub seconds: f64,
    /// Repair statistics over all rounds.
    pub repairs: RoundStats,
}

/// Runs the remeshing rounds of every solid of `components` (no TetGen): round 0 is the
/// input, then each accepted round (see the [module docs](self)). `heart_surface` is
/// the wall + leaflet boundary surface (`vertex_node` = heart nodes; the candidates must
/// not cross it), `spacing_mm` the y_ca2 voxel size. Solids in [`crate::tetrahedralize`]
/// order, computed in parallel.
pub fn remesh_candidates(
    components: &[CalcSurface],
    spacing_mm: f64,
    heart_surface: &TriSurface,
    params: &RemeshParams,
) -> Result<Vec<SolidRounds>, RemeshError> {
    Ok(chains(components, spacing_mm, heart_surface, params, None)?.into_iter().map(|(c, _)| c).collect())
}

/// A solid's rounds with the TetGen run of each candidate (when asked for).
type Chain = (SolidRounds, Vec<Option<TetRun>>);

/// The rounds of every solid; with `tet`, each candidate is tetrahedralised as soon as it
/// exists and a solid stops after [`RemeshParams::patience`] rounds without a better one.
fn chains(
    components: &[CalcSurface],
    spacing_mm: f64,
    heart_surface: &TriSurface,
    params: &RemeshParams,
    tet: Option<&TetgenParams>,
) -> Result<Vec<Chain>, RemeshError> {
    params.validate()?;
    if !(spacing_mm > 0.0 && spacing_mm.is_finite()) {
        return Err(RemeshError::BadParams(format!("spacing_mm {spacing_mm} must be positive")));
    }
    let heart_bvh = TriangleBvh::new(heart_surface);
    let solid_list = solids(components);
    let evaluate = |cand: &[CalcSurface]| -> Option<TetRun> {
        let tet = tet?;
        let idx: Vec<usize> = (0..cand.len()).collect();
        Some(run_tetgen(&solid_plc(cand, &idx), tet, cand.len() > 1))
    };
    Ok(solid_list
        .par_iter()
        .map(|members| {
            let t = Instant::now();
            let inputs: Vec<CalcSurface> = members.iter().map(|&m| components[m].clone()).collect();
            let ctx = SolidCtx::new(members[0], inputs.clone(), heart_surface, &heart_bvh, spacing_mm);
            let mut out = SolidRounds { members: members.clone(), ..Default::default() };
            let mut runs = vec![evaluate(&inputs)];
            let mut quality = vec![runs[0].as_ref().and_then(run_quality)];
            out.fidelity.push([0.0; 3]);
            out.candidates.push(inputs);
            for round in 1..=params.iterations {
                if tet.is_some() {
                    let best = choose(&quality, params.min_dihedral_guard_deg).unwrap_or(0);
                    if quality.len() > best + params.patience.max(1) {
                        break;
                    }
                }
                let prev = out.candidates.last().unwrap();
                out.rounds_tried += 1;
                match remesh_round(prev, &ctx, round, params, &mut out.repairs) {
                    Ok(next) => {
                        if next.iter().zip(prev).all(|(a, b)| a.surface == b.surface) {
                            out.rounds_tried -= 1;
                            break; // nothing left to cluster
                        }
                        let f = fidelity(&ctx, &next);
                        let rej = if f[0] > params.max_distance_voxels * ctx.spacing
                            || f[1] > params.mean_distance_voxels * ctx.spacing
                        {
                            Some(Rejection::Distance)
                        } else if f[2] > params.max_volume_change {
                            Some(Rejection::Volume)
                        } else {
                            None
                        };
                        if let Some(r) = rej {
                            out.rejected = Some((round, r));
                            break;
                        }
                        let run = evaluate(&next);
                        quality.push(run.as_ref().and_then(run_quality));
                        runs.push(run);
                        out.fidelity.push(f);
                        out.candidates.push(next);
                    }
                    Err(r) => {
                        out.rejected = Some((round, r));
                        break;
                    }
                }
            }
            out.seconds = t.elapsed().as_secs_f64();
            (out, runs)
        })
        .collect())
}

/// Quality of a TetGen run; `None` when it failed or made an inverted tetrahedron.
fn run_quality(run: &TetRun) -> Option<TetQuality> {
    let (out, _) = run.as_ref().ok()?;
    let q = tet_quality(&out.points, &out.tets);
    (q.inverted == 0 && q.count > 0).then_some(q)
}

/// The candidate to keep among `quality` (by round, 0 = the input; `None` = invalid): the
/// highest mean scaled Jacobian among the candidates whose minimum dihedral angle reaches
/// `guard_deg` when any does, else among those whose minimum dihedral is at least the
/// input's; ties go to the larger minimum dihedral, then to the earlier round. The input,
/// when valid, is therefore never beaten by a candidate with a lower |J| unless that one
/// reaches the guard, nor by one with a smaller minimum dihedral below the guard.
fn choose(quality: &[Option<TetQuality>], guard_deg: f64) -> Option<usize> {
    let valid = || quality.iter().enumerate().filter_map(|(r, q)| q.as_ref().map(|q| (r, q)));
    let bar = if valid().any(|(_, q)| q.min_dihedral_deg >= guard_deg) {
        guard_deg
    } else {
        quality.first().copied().flatten().map_or(f64::NEG_INFINITY, |q| q.min_dihedral_deg)
    };
    let mut best: Option<(usize, &TetQuality)> = None;
    for (r, q) in valid().filter(|(_, q)| q.min_dihedral_deg >= bar) {
        let better = match best {
            None => true,
            Some((_, b)) => {
                q.mean_scaled_jacobian > b.mean_scaled_jacobian
                    || (q.mean_scaled_jacobian == b.mean_scaled_jacobian && q.min_dihedral_deg > b.min_dihedral_deg)
            }
        };
        if better {
            best = Some((r, q));
        }
    }
    best.map(|(r, _)| r)
}

/// Pairs of solids whose chosen surfaces intersect (away from shared heart or background
/// nodes), as solid indices.
fn crossing_solids(chosen: &[&[CalcSurface]]) -> Vec<[usize; 2]> {
    let mut s = TriSurface::default();
    let mut keys: HashMap<u64, u32> = HashMap::new();
    let mut owner = Vec::new();
    for (si, members) in chosen.iter().enumerate() {
        for c in members.iter() {
            let map: Vec<u32> = (0..c.surface.num_vertices())
                .map(|v| {
                    let key = merge_key(vertex_node_of(c, v), bg_node_of(c, v));
                    merged_vertex(&mut s, &mut keys, key, c.surface.vertices[v])
                })
                .collect();
            for tri in &c.surface.triangles {
                s.triangles.push(tri.map(|v| map[v as usize]));
                owner.push(si);
            }
        }
    }
    let mut out: Vec<[usize; 2]> = intersect::self_intersections(&s)
        .into_iter()
        .map(|[a, b]| (owner[a as usize], owner[b as usize]))
        .filter(|(a, b)| a != b)
        .map(|(a, b)| [a.min(b), a.max(b)])
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// Remeshes the DMTet components, tetrahedralises every intermediate and keeps the best
/// valid one (the unremeshed input is always a candidate, so remeshing never makes
/// things worse). `spacing_mm` is the y_ca2 voxel size (the scale of every tolerance).
pub fn remesh_and_tetrahedralize(
    components: &[CalcSurface],
    spacing_mm: f64,
    heart: &VolumeMesh,
    roles: &CellRoles,
    tet: &TetgenParams,
    improve: &ImproveParams,
    params: &RemeshParams,
) -> Result<RemeshOutput, RemeshError> {
    let _span = tracing::info_span!("remesh").entered();
    let t0 = Instant::now();
    params.validate()?;
    let mut report = StageReport::new("remesh");
    let t = Instant::now();
    let heart_surface = topology::boundary_surface(heart, |c| roles.roles.get(c).is_some_and(|r| r.is_valve_tissue()));
    report.step("heart_surface", t);
    let t = Instant::now();
    let (chains, mut runs): (Vec<SolidRounds>, Vec<Vec<Option<TetRun>>>) =
        chains(components, spacing_mm, &heart_surface, params, Some(tet))?.into_iter().unzip();
    report.step("rounds_and_tetgen", t);
    let t = Instant::now();
    let mut solid_info: Vec<SolidRemesh> = Vec::with_capacity(chains.len());
    for (c, r) in chains.iter().zip(&runs) {
        let mut info = SolidRemesh {
            members: c.members.clone(),
            rounds_tried: c.rounds_tried,
            rounds_accepted: c.candidates.len() - 1,
            fidelity: c.fidelity.clone(),
            seconds_rounds: c.seconds,
            candidate_triangles: c
                .candidates
                .iter()
                .map(|m| m.iter().map(|s| s.surface.num_triangles()).sum())
                .collect(),
            repairs: c.repairs,
            ..Default::default()
        };
        if let Some(x) = c.rejected {
            info.rejections.push(x);
        }
        info.quality = r.iter().map(|run| run.as_ref().and_then(run_quality)).collect();
        for (k, q) in info.quality.iter().enumerate().skip(1) {
            if q.is_none() {
                info.rejections.push((k, Rejection::Tetgen));
            }
        }
        info.round_chosen = choose(&info.quality, params.min_dihedral_guard_deg).unwrap_or(0);
        solid_info.push(info);
    }
    // solids must not cross each other: remeshed ones go back to their input
    let mut guard = 0;
    loop {
        let chosen: Vec<&[CalcSurface]> =
            chains.iter().zip(&solid_info).map(|(c, i)| c.candidates[i.round_chosen].as_slice()).collect();
        let pairs = crossing_solids(&chosen);
        let mut changed = false;
        for [a, b] in pairs {
            let victim = if solid_info[b].round_chosen > 0 { b } else { a };
            if solid_info[victim].round_chosen > 0 {
                let r = solid_info[victim].round_chosen;
                solid_info[victim].rejections.push((r, Rejection::CrossIntersection));
                solid_info[victim].round_chosen = 0;
                changed = true;
            }
        }
        guard += 1;
        if !changed || guard > chains.len() + 1 {
            break;
        }
    }
    report.step("select", t);
    let t = Instant::now();
    // the chosen surfaces, in component order
    let mut out_components: Vec<CalcSurface> = components.to_vec();
    let mut chosen_runs: Vec<TetRun> = Vec::with_capacity(chains.len());
    for (c, info) in chains.iter().zip(solid_info.iter_mut()) {
        let cand = &c.candidates[info.round_chosen];
        for (k, &m) in c.members.iter().enumerate() {
            out_components[m] = CalcSurface { solid: components[m].solid, ..cand[k].clone() };
        }
        info.vertices = cand.iter().map(|s| s.surface.num_vertices()).sum();
        info.triangles = cand.iter().map(|s| s.surface.num_triangles()).sum();
    }
    for (s, info) in solid_info.iter().enumerate() {
        // every candidate was tetrahedralised (`chains` with TetGen parameters), and each
        // solid's chosen one is taken once
        chosen_runs.push(runs[s][info.round_chosen].take().expect("the chosen candidate's TetGen run"));
    }
    // the stitching is the tetrahedralize stage's (its own report, timed there), not this one's
    let t_stitch = Instant::now();
    let calc = tetrahedralize_with(&out_components, heart, roles, tet, improve, Some(chosen_runs))?;
    let stitch_s = t_stitch.elapsed().as_secs_f64();
    // report
    let n_solids = solid_info.len();
    report.count("solids", n_solids);
    report.count("solids_remeshed", solid_info.iter().filter(|i| i.round_chosen > 0).count());
    report.count("rounds_tried", solid_info.iter().map(|i| i.rounds_tried).sum());
    report.count("rounds_accepted", solid_info.iter().map(|i| i.rounds_accepted).sum());
    report.count("candidates_tetrahedralised", solid_info.iter().map(|i| i.quality.len()).sum());
    let mut reasons: std::collections::BTreeMap<&str, usize> = Default::default();
    for i in &solid_info {
        for (_, r) in &i.rejections {
            *reasons.entry(r.code()).or_default() += 1;
        }
    }
    for (k, n) in reasons {
        report.count(&format!("rejected_{k}"), n);
    }
    for (s, i) in solid_info.iter().enumerate() {
        report.count(&format!("solid_{s}_rounds_tried"), i.rounds_tried);
        report.count(&format!("solid_{s}_round_chosen"), i.round_chosen);
    }
    let before: usize = components.iter().map(|c| c.surface.num_triangles()).sum();
    let after: usize = out_components.iter().map(|c| c.surface.num_triangles()).sum();
    report.count("triangles_before", before);
    report.count("triangles_after", after);
    let fallback: Vec<usize> = solid_info
        .iter()
        .enumerate()
        .filter(|(_, i)| i.rounds_tried > 0 && i.quality.iter().skip(1).all(|q| q.is_none()))
        .map(|(s, _)| s)
        .collect();
    report.count("solids_fallback", fallback.len());
    if !fallback.is_empty() {
        let why: Vec<String> = fallback
            .iter()
            .map(|&s| {
                let r: Vec<String> =
                    solid_info[s].rejections.iter().map(|(round, r)| format!("round {round}: {}", r.code())).collect();
                format!("solid {s} ({})", r.join(", "))
            })
            .collect();
        report.warn(
            "remesh_fallback",
            format!(
                "every remeshing round of {} of {n_solids} solid(s) was rejected; their DMTet surface is used: {}",
                fallback.len(),
                why.join("; ")
            ),
        );
    }
    report.steps.push(crate::report::Step {
        name: "chosen_surfaces".into(),
        seconds: (t.elapsed().as_secs_f64() - stitch_s).max(0.0),
    });
    report.finish(t0);
    report.seconds = (report.seconds - stitch_s).max(0.0);
    Ok(RemeshOutput { components: out_components, calc, report, solids: solid_info })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An icosphere of radius `r` centred at `c`, `level` 1→4 subdivisions.
    pub(super) fn icosphere(level: usize, r: f64, c: [f64; 3]) -> TriSurface {
        calcmesh_mesh::shapes::icosphere(level, r, c)
    }

    fn calc(s: TriSurface) -> CalcSurface {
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
    fn capped_sphere(level: usize, cap_z: f64) -> CalcSurface {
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

    #[test]
    fn acvd_energy_never_increases_and_fixed_vertices_stay_alone() {
        let c = capped_sphere(3, 1.2);
        let s = &c.surface;
        let fixed: Vec<bool> = (0..s.num_vertices()).map(|v| vertex_node_of(&c, v) != NO_NODE).collect();
        let free = fixed.iter().filter(|&&f| !f).count();
        let cl = cluster_vertices(s, &fixed, (0.3 * free as f64).round() as usize, 7, 64);
        assert!(cl.energy.len() >= 2 && cl.swaps > 0, "{:?}", cl.energy);
        for w in cl.energy.windows(2) {
            assert!(w[1] <= w[0] * (1.0 + 1e-12), "energy rose: {:?}", cl.energy);
        }
        assert!(cl.energy.last().unwrap() < &cl.energy[0]);
        let mut size = vec![0usize; cl.num_clusters];
        for &k in &cl.cluster {
            size[k as usize] += 1;
        }
        for v in 0..s.num_vertices() {
            if fixed[v] {
                assert_eq!(size[cl.cluster[v] as usize], 1, "fixed vertex {v} shares its cluster");
            }
        }
        // free clusters: the seeds (no free island here)
        let free_clusters = (0..cl.num_clusters)
            .filter(|&k| !(0..s.num_vertices()).any(|v| fixed[v] && cl.cluster[v] as usize == k))
            .count();
        assert_eq!(free_clusters, cl.seeds);
        assert_eq!(cl.seeds, (0.3 * free as f64).round() as usize);
    }

    #[test]
    fn clusters_stay_connected() {
        let c = calc(icosphere(3, 1.0, [0.0; 3]));
        let s = &c.surface;
        let cl = cluster_vertices(s, &[], 60, 3, 64);
        let em = EdgeMap::new(s);
        // union-find over intra-cluster edges: one root per cluster
        let mut parent: Vec<usize> = (0..s.num_vertices()).collect();
        fn root(p: &mut [usize], mut x: usize) -> usize {
            while p[x] != x {
                p[x] = p[p[x]];
                x = p[x];
            }
            x
        }
        for e in em.edges() {
            let (a, b) = (e[0] as usize, e[1] as usize);
            if cl.cluster[a] == cl.cluster[b] {
                let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
                parent[ra.max(rb)] = ra.min(rb);
            }
        }
        let mut roots: Vec<(u32, usize)> =
            (0..s.num_vertices()).map(|v| (cl.cluster[v], root(&mut parent, v))).collect();
        roots.sort_unstable();
        roots.dedup();
        assert_eq!(roots.len(), cl.num_clusters, "a cluster is disconnected");
    }

    #[test]
    fn subdivision_keeps_the_surface_and_the_contact_triangles() {
        let c = capped_sphere(2, 1.2);
        let ctx = SolidCtx::new(0, vec![c.clone()], &TriSurface::default(), &TriangleBvh::default(), 0.4);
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

    #[test]
    fn a_round_keeps_fixed_vertices_and_gives_a_closed_manifold() {
        let c = capped_sphere(3, 1.2);
        let p = RemeshParams { iterations: 4, ..Default::default() };
        let r = remesh_candidates(std::slice::from_ref(&c), 0.4, &TriSurface::default(), &p).unwrap();
        assert!(r[0].candidates.len() >= 3, "{:?}", r[0].rejected);
        let free0 = (0..c.surface.num_vertices()).filter(|&v| vertex_node_of(&c, v) == NO_NODE).count();
        for (k, cand) in r[0].candidates.iter().enumerate().skip(1) {
            let s = &cand[0];
            let rep = topology::check_surface(&s.surface);
            assert!(rep.is_closed_manifold(), "round {k}: {rep}");
            assert!(intersect::self_intersections(&s.surface).is_empty(), "round {k}");
            assert_eq!(euler_and_components(&s.surface), (2, 1));
            // every tagged input vertex is there, bit for bit, with its tag
            for v in 0..c.surface.num_vertices() {
                let n = vertex_node_of(&c, v);
                if n != NO_NODE {
                    let i =
                        (0..s.surface.num_vertices()).find(|&i| vertex_node_of(s, i) == n).expect("heart vertex lost");
                    assert_eq!(s.surface.vertices[i].map(f64::to_bits), c.surface.vertices[v].map(f64::to_bits));
                }
            }
            assert_eq!(s.contact.iter().filter(|&&x| x).count(), c.contact.iter().filter(|&&x| x).count());
            if k == 1 {
                // 80 % as many clusters as free vertices
                let free1 = (0..s.surface.num_vertices()).filter(|&v| vertex_node_of(s, v) == NO_NODE).count();
                let want = 0.8 * free0 as f64;
                assert!((free1 as f64 - want).abs() <= 0.05 * want + 2.0, "{free1} free vertices, want ≈ {want}");
            }
        }
    }

    #[test]
    fn a_sphere_round_improves_triangle_shapes_and_keeps_close() {
        let s = calc(icosphere(3, 2.0, [0.0; 3]));
        // jitter the vertices tangentially so the input has poor triangles
        let mut g = SplitMix64(11);
        let mut noisy = s.clone();
        for p in noisy.surface.vertices.iter_mut() {
            let d = [0, 1, 2].map(|_| (g.below(1000) as f64 / 1000.0 - 0.5) * 0.12);
            let q = [p[0] + d[0], p[1] + d[1], p[2] + d[2]];
            let l = norm(q);
            *p = q.map(|x| 2.0 * x / l);
        }
        let mean_min_angle = |s: &TriSurface| {
            (0..s.num_triangles())
                .map(|t| {
                    let c = s.corners(t);
                    calcmesh_mesh::quality::triangle_min_angle(c[0], c[1], c[2])
                })
                .sum::<f64>()
                / s.num_triangles() as f64
        };
        let p = RemeshParams { iterations: 1, smoothing: 2, ..Default::default() };
        let r = remesh_candidates(&[noisy.clone()], 0.4, &TriSurface::default(), &p).unwrap();
        let out = &r[0].candidates[1][0].surface;
        assert!(
            mean_min_angle(out) > mean_min_angle(&noisy.surface),
            "{} vs {}",
            mean_min_angle(out),
            mean_min_angle(&noisy.surface)
        );
        let f = r[0].fidelity[1];
        assert!(f[0] < 0.4 * 0.75 && f[1] < 0.04 && f[2] < 0.03, "{f:?}");
    }

    #[test]
    fn the_choice_prefers_quality_among_candidates_that_pass_the_dihedral_guard() {
        let q = |sj: f64, dih: f64| {
            Some(TetQuality { count: 10, mean_scaled_jacobian: sj, min_dihedral_deg: dih, ..Default::default() })
        };
        // round 2 has the best |J| but misses the guard that round 1 reaches
        assert_eq!(choose(&[q(0.5, 3.0), q(0.55, 6.0), q(0.6, 2.0)], 5.0), Some(1));
        // nobody reaches the guard: the input's dihedral is the bar, then |J|
        assert_eq!(choose(&[q(0.5, 3.0), q(0.55, 2.0), q(0.6, 3.5)], 5.0), Some(2));
        assert_eq!(choose(&[q(0.5, 3.0), q(0.45, 4.0), q(0.6, 2.0)], 5.0), Some(0));
        assert_eq!(choose(&[None, None], 5.0), None);
        // an invalid input: any valid candidate
        assert_eq!(choose(&[None, q(0.3, 1.0)], 5.0), Some(1));
        // ties: larger dihedral, then earlier round
        assert_eq!(choose(&[q(0.5, 6.0), None, q(0.5, 7.0)], 5.0), Some(2));
        assert_eq!(choose(&[q(0.5, 6.0), q(0.5, 6.0)], 5.0), Some(0));
    }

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

    #[test]
    fn bad_parameters_are_refused() {
        for p in [
            RemeshParams { cluster_fraction: 0.0, ..Default::default() },
            RemeshParams { cluster_fraction: 1.5, ..Default::default() },
            RemeshParams { max_distance_voxels: -1.0, ..Default::default() },
            RemeshParams { subdivide: 9, ..Default::default() },
        ] {
            assert!(matches!(remesh_candidates(&[], 0.4, &TriSurface::default(), &p), Err(RemeshError::BadParams(_))));
        }
        assert!(remesh_candidates(&[], 0.0, &TriSurface::default(), &RemeshParams::default()).is_err());
    }
}
