//! DMTet surface extraction with complete contact matching (paper: DMTet, Eq. 1, 4, 5;
//! the "DMTet (no opt)" row of Table 2).
//!
//! # Pipeline
//! 1. **LinearMapAndInterp** ([`sample_sdf`]): `SDF = 2y − 1`, `y` the calcification
//!    mask on the y_ca2 (3×) grid sampled trilinearly at every background node (world
//!    coordinates; voxels outside the grid count as 0).
//! 2. **ModifyEdgeCases** (Eq. 4, [`modify_edge_cases`]) with the boundary rule below.
//! 3. **Marching tetrahedra** (Eq. 1, [`march_tets`]) over the domain *and* the fake
//!    tetrahedra, with the case table [`calcmesh_mesh::isosurface::TET_CASES`]; one output vertex per crossed edge
//!    (an edge → vertex map keyed by the edge's node pair, so neighbouring tetrahedra share
//!    vertices), triangles oriented with their right-hand normal pointing out of the
//!    calcification (towards `SDF ≤ 0`).
//! 4. **Clean-up**: triangles with a repeated vertex are dropped, pairs of coincident
//!    triangles of opposite orientation cancel, and the result is split into closed
//!    components (see "Components").
//!
//! # The boundary rule (the one reading of Eq. 4 and the fake elements used here)
//! A node is *inside* when `SDF > 0` (the paper's sign convention; `SDF = 0` is outside).
//!
//! * **Heart boundary nodes** carry a state. A heart node `a` is *inside* when the mean of
//!   `y` at probe points just off the heart surface — one per domain tetrahedron `T`
//!   around `a`, at `a + min(½, r/|c_T − a|)·(c_T − a)` with `c_T` the centroid of `T` and
//!   `r` = [`DmtetParams::probe_voxels`] y-grid spacings — exceeds ½. Inside heart nodes
//!   get `SDF = max(2·mean − 1, min_boundary_sdf)`; all other heart nodes get
//!   `SDF = 0` exactly (Eq. 4).
//! * **Offset boundary nodes** get `SDF = 0` (Eq. 4): calcification is cut at the offset
//!   surface.
//! * **The fake node** gets `SDF = −10¹²` (Eq. 4).
//! * **Interior nodes** keep `2y − 1`, pushed away from zero to `±min_abs_sdf`, which
//!   keeps every interpolated vertex at least `min_abs_sdf/(1 + min_abs_sdf)` of its edge
//!   away from both nodes (no coincident vertices away from the boundary, fewer slivers).
//!   Signs are unchanged.
//!
//! Eq. 1 is evaluated exactly at the two edge cases (Eq. 5): on an edge from a node with
//! `SDF = 0` the vertex *is* that node (its key is the node, its coordinates are the
//! node's bits), and on an edge from the fake node the vertex is the other (inside) node.
//! Consequences, each checked by the tests:
//!
//! * **Contact faces are heart faces.** A vertex lies on the heart surface only if it is a
//!   heart node: interpolated vertices lie strictly inside edges with at least one
//!   interior node (TetGen `-Y` puts no Steiner point on the heart), hence strictly inside
//!   the domain. A fake tetrahedron on a heart face with at least one inside node yields
//!   exactly that face, reversed (outward from the calcification, into the tissue).
//! * **Closed.** The output is the limit of the isosurface of a piecewise-linear function
//!   on the closed 3-pseudomanifold domain ∪ fake cone, as the zero-valued nodes approach
//!   0 from below. That isosurface is a 2-cycle; the limit collapses some vertices onto
//!   nodes (a simplicial map), which keeps it a 2-cycle once the degenerate triangles are
//!   dropped: every edge is used equally often in both directions.
//! * **Gaps.** Calcification filling a gap whose tetrahedra have all four nodes on the
//!   heart (thin leaflet–wall gaps, commissures) is captured: its heart nodes are inside,
//!   so the fake tetrahedra on both sides yield the heart faces that close it.
//! * Under the pure Eq. 4 reading (all boundary nodes 0, [`BoundaryRule::AllOutside`]),
//!   fake tetrahedra never change sign and yield nothing; that rule is available for
//!   comparison but loses calcification thinner than the first layer of tetrahedra.
//!
//! # Components, non-manifold configurations
//! Components are edge-connected. Around an edge carried by more than two triangles the
//! triangles are sorted by angle about the edge and paired across calcified sectors, so a
//! component is a closed, oriented, *edge-manifold* surface in the usual cases:
//!
//! * two calcifications that touch at one heart node, or along one heart edge, are two
//!   components; the shared heart node appears once in *each* component's surface
//!   (duplicated per component) and both are stitched to the same heart node later;
//! * if one component touches itself along an edge or at a vertex that is a zero-valued
//!   node, that node is turned inside (its heart star becomes contact) and the surface is
//!   extracted again, up to [`DmtetParams::max_repair_rounds`] times (the report counts the
//!   nodes so changed);
//! * an edge carried by 4 or 6 triangles within one component is kept where the heart
//!   surface itself has such an edge and both its nodes are inside (a calcification
//!   covering the line where a leaflet meets the wall): such a component is closed and
//!   oriented but not edge-manifold — a legal TetGen PLC. The report counts them.
//!
//! Vertices are not moved and no tolerance is involved anywhere: coincident vertices can
//! only arise as the same node (merged by key) thanks to the SDF push, and the only
//! degenerate triangles are those with a repeated vertex.

use crate::background::{BackgroundMesh, BgNode, NodeRole};
use crate::report::StageReport;
use calcmesh_mesh::isosurface::TET_CASES;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::union_find::UnionFind;
use calcmesh_mesh::vec3::{cross, dot, norm, sub};
use calcmesh_mesh::volume::Scalar;
use calcmesh_mesh::{topology, TriSurface, Volume};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::time::Instant;

/// SDF of the fake node (Eq. 4).
pub const FAKE_SDF: f64 = -1e12;

/// How boundary nodes are treated (see the [module docs](self)).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum BoundaryRule {
    /// Heart nodes are inside when the calcification covers them (probe test); the fake
    /// tetrahedra then yield the contact faces. The default.
    Sampled,
    /// Pure Eq. 4: every boundary node has `SDF = 0`.
    AllOutside,
}

/// Parameters of [`dmtet`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DmtetParams {
    /// Boundary rule. Default [`BoundaryRule::Sampled`].
    pub boundary_rule: BoundaryRule,
    /// Probe distance off the heart surface in y-grid spacings. Default 0.75.
    pub probe_voxels: f64,
    /// Interior nodes' `|SDF|` is at least this. Default 0.5: an interpolated vertex
    /// between two interior nodes lies at least a third of its edge from either node,
    /// which keeps the triangles well shaped (`docs/evaluation.md (stage notes)`).
    pub min_abs_sdf: f64,
    /// Inside heart nodes' SDF is at least this. Default 0.5.
    pub min_boundary_sdf: f64,
    /// Rounds of the non-manifold repair. Default 16.
    pub max_repair_rounds: usize,
}

impl DmtetParams {
    /// Checks every field's range (the error names the key).
    pub fn validate(&self) -> Result<(), DmtetError> {
        use crate::params::{above, at_most};
        (|| {
            above("probe_voxels", self.probe_voxels, 0.0, 10.0)?;
            above("min_abs_sdf", self.min_abs_sdf, 0.0, 1.0)?;
            above("min_boundary_sdf", self.min_boundary_sdf, 0.0, 1.0)?;
            at_most("max_repair_rounds", self.max_repair_rounds, 1000)
        })()
        .map_err(DmtetError::BadParams)
    }
}

impl Default for DmtetParams {
    fn default() -> Self {
        DmtetParams {
            boundary_rule: BoundaryRule::Sampled,
            probe_voxels: 0.75,
            min_abs_sdf: 0.5,
            min_boundary_sdf: 0.5,
            max_repair_rounds: 16,
        }
    }
}

/// Errors of [`dmtet`]: each means a broken invariant (a bug or an inconsistent
/// background mesh), never bad segmentation data.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum DmtetError {
    /// An edge of the extracted surface is not used equally often in both directions.
    #[error("the extracted surface is not closed at edge {edge:?} (background nodes/keys); the background mesh is inconsistent")]
    NotClosed {
        /// The edge (output vertex indices).
        edge: [u32; 2],
    },
    /// Two triangles with the same vertices and the same orientation.
    #[error("the extracted surface has a duplicated triangle {triangle:?}")]
    DuplicateTriangle {
        /// Its vertices (output vertex indices).
        triangle: [u32; 3],
    },
    /// Parameters out of range.
    #[error("invalid dmtet parameter: {0}")]
    BadParams(String),
}

/// What an output vertex is: a background node (bit-identical coordinates) or a point
/// interpolated on a background edge. The merge key of the marching (vertices with equal
/// keys are one vertex), indexed by output vertex; its nodes are typed so that an output
/// vertex index cannot stand in for one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum VertexKey {
    /// The node itself.
    Node(BgNode),
    /// On the edge between two nodes (smaller index first).
    Edge(BgNode, BgNode),
}

impl VertexKey {
    /// The key packed in a `u64` (an edge `(a, a)` would be the node `a`: never made).
    fn code(self) -> u64 {
        match self {
            VertexKey::Node(n) => ((n.0 as u64) << 32) | n.0 as u64,
            VertexKey::Edge(a, b) => ((a.0 as u64) << 32) | b.0 as u64,
        }
    }
}

/// Raw marching-tetrahedra output before clean-up.
#[derive(Clone, Debug, Default)]
pub struct Marched {
    /// Vertex positions.
    pub vertices: Vec<[f64; 3]>,
    /// What each vertex is.
    pub keys: Vec<VertexKey>,
    /// Triangles (may include degenerate ones with a repeated vertex).
    pub triangles: Vec<[u32; 3]>,
    /// The tetrahedron each triangle came from.
    pub source_tet: Vec<u32>,
}

/// `2y − 1` at every node (the fake node gets [`FAKE_SDF`]); `y` sampled trilinearly
/// (paper: LinearMapAndInterp).
pub fn sample_sdf<T: Scalar>(bg: &BackgroundMesh, y: &Volume<T>) -> Vec<f64> {
    bg.nodes
        .par_iter()
        .zip(&bg.roles)
        .map(|(&p, &r)| if r == NodeRole::Fake { FAKE_SDF } else { 2.0 * y.sample_trilinear(p) - 1.0 })
        .collect()
}

/// Per node: the mean of `y` at the probe points off the heart surface (see the
/// [module docs](self)); `NaN` for nodes that are not heart boundary nodes.
pub fn boundary_probe<T: Scalar>(bg: &BackgroundMesh, y: &Volume<T>, probe_voxels: f64) -> Vec<f64> {
    let n = bg.num_nodes();
    let sp = y.spacing();
    let r = probe_voxels * sp[0].min(sp[1]).min(sp[2]);
    // incidence heart node → domain tets (CSR)
    let mut cnt = vec![0u32; n + 1];
    for t in bg.domain_tets() {
        for &v in t {
            if bg.roles[v as usize] == NodeRole::HeartBoundary {
                cnt[v as usize + 1] += 1;
            }
        }
    }
    for i in 0..n {
        cnt[i + 1] += cnt[i];
    }
    let mut fill = cnt.clone();
    let mut inc = vec![0u32; cnt[n] as usize];
    for (ti, t) in bg.domain_tets().iter().enumerate() {
        for &v in t {
            if bg.roles[v as usize] == NodeRole::HeartBoundary {
                inc[fill[v as usize] as usize] = ti as u32;
                fill[v as usize] += 1;
            }
        }
    }
    (0..n)
        .into_par_iter()
        .map(|a| {
            if bg.roles[a] != NodeRole::HeartBoundary {
                return f64::NAN;
            }
            let pa = bg.nodes[a];
            let ts = &inc[cnt[a] as usize..cnt[a + 1] as usize];
            if ts.is_empty() {
                return 0.0;
            }
            let mut sum = 0.0;
            for &t in ts {
                let tet = bg.tets[t as usize];
                let mut c = [0.0; 3];
                for &v in &tet {
                    for k in 0..3 {
                        c[k] += 0.25 * bg.nodes[v as usize][k];
                    }
                }
                let d = sub(c, pa);
                let l = norm(d);
                let f = if l > 0.0 { (r / l).min(0.5) } else { 0.0 };
                sum += y.sample_trilinear([pa[0] + f * d[0], pa[1] + f * d[1], pa[2] + f * d[2]]);
            }
            sum / ts.len() as f64
        })
        .collect()
}

/// Eq. 4 with this module's boundary rule: returns the SDF used for marching from the
/// sampled `raw` SDF, the boundary probe means and which boundary nodes are forced inside.
pub fn modify_edge_cases(
    bg: &BackgroundMesh,
    raw: &[f64],
    probe: &[f64],
    forced_inside: &[bool],
    params: &DmtetParams,
) -> Vec<f64> {
    let mut sdf: Vec<f64> = (0..bg.num_nodes())
        .into_par_iter()
        .map(|i| match bg.roles[i] {
            NodeRole::Fake => FAKE_SDF,
            NodeRole::Interior => {
                let s = raw[i];
                if s > 0.0 {
                    s.max(params.min_abs_sdf)
                } else {
                    s.min(-params.min_abs_sdf)
                }
            }
            // next to heart cells left out for crossing faces: strictly outside, so that
            // no surface vertex snaps onto them (background::region)
            NodeRole::HeartBoundary if bg.defect_nodes.binary_search(&(i as u32)).is_ok() => -1.0,
            NodeRole::HeartBoundary | NodeRole::OffsetBoundary => {
                let sampled_inside = params.boundary_rule == BoundaryRule::Sampled
                    && bg.roles[i] == NodeRole::HeartBoundary
                    && probe[i] > 0.5;
                if sampled_inside || forced_inside[i] {
                    let s = if probe[i].is_finite() { 2.0 * probe[i] - 1.0 } else { 0.0 };
                    s.max(params.min_boundary_sdf)
                } else {
                    0.0
                }
            }
        })
        .collect();
    if !bg.defect_nodes.is_empty() {
        keep_off_defect_nodes(bg, &mut sdf, forced_inside);
    }
    sdf
}

/// An inside heart node next to a defect node (`bg.defect_nodes`, at −1) would put a
/// vertex on the heart surface between them, so it goes on the level (0: Eq. 5 ends edges
/// there). One the repair forced inside (it joined a component to itself at the level)
/// goes strictly outside instead, and then its own inside neighbours go on the level too:
/// repeated until nothing changes (each node goes outside at most once).
fn keep_off_defect_nodes(bg: &BackgroundMesh, sdf: &mut [f64], forced_inside: &[bool]) {
    let mut outside = vec![false; bg.num_nodes()];
    for &v in &bg.defect_nodes {
        outside[v as usize] = true;
    }
    loop {
        let mut changed = false;
        for t in bg.domain_tets() {
            if !t.iter().any(|&v| outside[v as usize]) {
                continue;
            }
            for &v in t {
                let v = v as usize;
                if bg.roles[v] != NodeRole::HeartBoundary || outside[v] {
                    continue;
                }
                if forced_inside[v] {
                    sdf[v] = -1.0;
                    outside[v] = true;
                    changed = true;
                } else if sdf[v] > 0.0 {
                    sdf[v] = 0.0;
                }
            }
        }
        if !changed {
            return;
        }
    }
}

/// Marching tetrahedra (Eq. 1 with the exact edge cases of Eq. 5) over `tets` with node
/// positions `nodes` and values `sdf`. Inside: `sdf > 0`. On a crossed edge from an
/// outside node `o` to an inside node `i`, the vertex is node `o` when `sdf[o] == 0`,
/// node `i` when `sdf[o] <= FAKE_SDF`, else
/// `v = (v_o·sdf_i − v_i·sdf_o) / (sdf_i − sdf_o)` (Eq. 1).
///
/// Deterministic: vertices are numbered in order of first use, tetrahedra in index order.
pub fn march_tets(nodes: &[[f64; 3]], tets: &[[u32; 4]], sdf: &[f64]) -> Marched {
    let mut out = Marched::default();
    let mut map: HashMap<u64, u32> = HashMap::new();
    let mut vertex = |o: u32, i: u32, out: &mut Marched| -> u32 {
        let key = if sdf[o as usize] == 0.0 {
            VertexKey::Node(BgNode(o))
        } else if sdf[o as usize] <= FAKE_SDF {
            VertexKey::Node(BgNode(i))
        } else {
            VertexKey::Edge(BgNode(o.min(i)), BgNode(o.max(i)))
        };
        *map.entry(key.code()).or_insert_with(|| {
            let p = match key {
                VertexKey::Node(n) => nodes[n.index()],
                VertexKey::Edge(..) => {
                    let (po, pi) = (nodes[o as usize], nodes[i as usize]);
                    let (so, si) = (sdf[o as usize], sdf[i as usize]);
                    [0, 1, 2].map(|a| (po[a] * si - pi[a] * so) / (si - so))
                }
            };
            out.vertices.push(p);
            out.keys.push(key);
            (out.vertices.len() - 1) as u32
        })
    };
    for (ti, t) in tets.iter().enumerate() {
        let mut mask = 0usize;
        for (k, &v) in t.iter().enumerate() {
            if sdf[v as usize] > 0.0 {
                mask |= 1 << k;
            }
        }
        let case = TET_CASES[mask];
        if case.is_empty() {
            continue;
        }
        let mut poly = [0u32; 4];
        for (k, e) in case.iter().enumerate() {
            poly[k] = vertex(t[e[0] as usize], t[e[1] as usize], &mut out);
        }
        let poly = &poly[..case.len()];
        // drop cyclically repeated vertices (collapsed edges)
        let mut p: Vec<u32> = Vec::with_capacity(4);
        for k in 0..poly.len() {
            if poly[k] != poly[(k + 1) % poly.len()] {
                p.push(poly[k]);
            }
        }
        match p.len() {
            3 => {
                out.triangles.push([p[0], p[1], p[2]]);
                out.source_tet.push(ti as u32);
            }
            4 => {
                let d = |a: u32, b: u32| {
                    let x = sub(out.vertices[a as usize], out.vertices[b as usize]);
                    dot(x, x)
                };
                let (t1, t2) = if d(p[0], p[2]) <= d(p[1], p[3]) {
                    ([p[0], p[1], p[2]], [p[0], p[2], p[3]])
                } else {
                    ([p[0], p[1], p[3]], [p[1], p[2], p[3]])
                };
                for tri in [t1, t2] {
                    if tri[0] != tri[1] && tri[1] != tri[2] && tri[0] != tri[2] {
                        out.triangles.push(tri);
                        out.source_tet.push(ti as u32);
                    }
                }
            }
            _ => {}
        }
    }
    out
}

/// Drops triangles with a repeated vertex and cancels pairs of coincident triangles of
/// opposite orientation. Fails on a coincident pair of the same orientation.
pub fn cancel_coincident(triangles: &[[u32; 3]]) -> Result<Vec<usize>, DmtetError> {
    let mut keyed: Vec<([u32; 3], bool, usize)> = triangles
        .iter()
        .enumerate()
        .filter(|(_, t)| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
        .map(|(i, t)| {
            // canonical rotation: smallest vertex first; parity from the other two
            let m = (0..3).min_by_key(|&k| t[k]).unwrap();
            let r = [t[m], t[(m + 1) % 3], t[(m + 2) % 3]];
            let even = r[1] < r[2];
            let mut k = r;
            k.sort_unstable();
            (k, even, i)
        })
        .collect();
    keyed.sort_unstable();
    let mut keep = Vec::with_capacity(keyed.len());
    let mut i = 0;
    while i < keyed.len() {
        let mut j = i + 1;
        while j < keyed.len() && keyed[j].0 == keyed[i].0 {
            j += 1;
        }
        let even: Vec<usize> = keyed[i..j].iter().filter(|e| e.1).map(|e| e.2).collect();
        let odd: Vec<usize> = keyed[i..j].iter().filter(|e| !e.1).map(|e| e.2).collect();
        let net = even.len() as i64 - odd.len() as i64;
        if net.abs() > 1 {
            return Err(DmtetError::DuplicateTriangle { triangle: triangles[keyed[i].2] });
        }
        if net == 1 {
            keep.push(even[0]);
        } else if net == -1 {
            keep.push(odd[0]);
        }
        i = j;
    }
    keep.sort_unstable();
    Ok(keep)
}

/// Edge-connected components of a closed oriented triangle set, with triangles around
/// edges of more than two triangles paired by angle across inside sectors.
#[derive(Clone, Debug, Default)]
pub struct Components {
    /// Number of components.
    pub count: usize,
    /// Component per triangle.
    pub of_triangle: Vec<u32>,
    /// Edges (vertex pairs) with more than two triangles in one component.
    pub non_manifold_edges: Vec<[u32; 2]>,
    /// Vertices where one component's triangles form more than one fan.
    pub pinched_vertices: Vec<u32>,
}

/// Splits `triangles` (over `vertices`) into components (see [`Components`]). Fails when
/// an edge's directed uses do not balance.
pub fn split_components(vertices: &[[f64; 3]], triangles: &[[u32; 3]]) -> Result<Components, DmtetError> {
    let nt = triangles.len();
    let edges = directed_edges(triangles);
    let pairs = pair_across_edges(vertices, triangles, &edges)?;
    let mut sets = UnionFind::new(nt);
    for p in &pairs {
        sets.union_min(p.1, p.2);
    }
    let (count, of_triangle) = number_components(&mut sets, nt);
    let non_manifold_edges = non_manifold_edges(&pairs, &of_triangle);
    let pinched_vertices = pinched_vertices(triangles, &pairs, &of_triangle);
    debug_assert!(pinched_vertices.iter().all(|&v| (v as usize) < vertices.len()));
    Ok(Components { count, of_triangle, non_manifold_edges, pinched_vertices })
}

/// One use of an edge by a triangle: `(edge as its sorted vertex pair, triangle, used
/// from the smaller vertex to the larger)`.
type EdgeUse = ([u32; 2], u32, bool);

/// Two triangles joined across an edge: `(edge, triangle, triangle)`.
type Pair = ([u32; 2], u32, u32);

/// Every directed edge use of `triangles`, sorted (so the uses of one edge are adjacent).
fn directed_edges(triangles: &[[u32; 3]]) -> Vec<EdgeUse> {
    let mut edges: Vec<EdgeUse> = Vec::with_capacity(triangles.len() * 3);
    for (t, tri) in triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            edges.push(([a.min(b), a.max(b)], t as u32, a < b));
        }
    }
    edges.sort_unstable();
    edges
}

/// The pairs of triangles across each edge: the two of a manifold edge, and around an
/// edge of more than two the pairs across its calcified sectors ([`pair_by_angle`], by
/// order of use where the angles are inconsistent). Fails on an edge used more often in
/// one direction than in the other.
fn pair_across_edges(
    vertices: &[[f64; 3]],
    triangles: &[[u32; 3]],
    edges: &[EdgeUse],
) -> Result<Vec<Pair>, DmtetError> {
    let mut pairs: Vec<Pair> = Vec::with_capacity(triangles.len() * 3 / 2);
    let mut i = 0;
    while i < edges.len() {
        let mut j = i + 1;
        while j < edges.len() && edges[j].0 == edges[i].0 {
            j += 1;
        }
        let g = &edges[i..j];
        let fwd = g.iter().filter(|e| e.2).count();
        if fwd * 2 != g.len() {
            return Err(DmtetError::NotClosed { edge: g[0].0 });
        }
        if g.len() == 2 {
            pairs.push((g[0].0, g[0].1, g[1].1));
        } else if let Some(by_angle) = pair_by_angle(vertices, triangles, g) {
            pairs.extend(by_angle);
        } else {
            // inconsistent angular order (near-degenerate geometry): pair by order
            let f: Vec<u32> = g.iter().filter(|x| x.2).map(|x| x.1).collect();
            let b: Vec<u32> = g.iter().filter(|x| !x.2).map(|x| x.1).collect();
            for (x, y) in f.iter().zip(&b) {
                pairs.push((g[0].0, *x, *y));
            }
        }
        i = j;
    }
    Ok(pairs)
}

/// The uses `g` of one edge carried by more than two triangles, sorted by angle about the
/// edge and paired across the calcified sectors: a triangle using the edge backwards has
/// the inside at increasing angle and pairs with the next triangle counter-clockwise,
/// which must use it forwards. `None` when one does not.
fn pair_by_angle(vertices: &[[f64; 3]], triangles: &[[u32; 3]], g: &[EdgeUse]) -> Option<Vec<Pair>> {
    let [u, v] = g[0].0;
    let (pu, pv) = (vertices[u as usize], vertices[v as usize]);
    let e = sub(pv, pu);
    let el = norm(e);
    let e = e.map(|x| x / el);
    let third = |t: u32| -> [f64; 3] {
        let tri = triangles[t as usize];
        let w = tri.iter().copied().find(|&x| x != u && x != v).unwrap();
        let d = sub(vertices[w as usize], pu);
        let s = dot(d, e);
        [d[0] - s * e[0], d[1] - s * e[1], d[2] - s * e[2]]
    };
    let r = third(g[0].1);
    let rl = norm(r);
    let r = r.map(|x| x / rl);
    let s = cross(e, r);
    let mut ang: Vec<(f64, u32, bool)> = g
        .iter()
        .map(|x| {
            let w = third(x.1);
            (dot(w, s).atan2(dot(w, r)), x.1, x.2)
        })
        .collect();
    ang.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let m = ang.len();
    let start = (0..m).find(|&k| !ang[k].2).unwrap_or(0);
    let mut pairs = Vec::with_capacity(m / 2);
    let mut k = 0;
    while k < m {
        let a = ang[(start + k) % m];
        let b = ang[(start + k + 1) % m];
        if a.2 || !b.2 {
            return None;
        }
        pairs.push((g[0].0, a.1, b.1));
        k += 2;
    }
    Some(pairs)
}

/// Components numbered in order of their first triangle: `(count, component per
/// triangle)`.
fn number_components(sets: &mut UnionFind, nt: usize) -> (usize, Vec<u32>) {
    let mut comp_id = vec![u32::MAX; nt];
    let mut of_triangle = vec![0u32; nt];
    let mut count = 0u32;
    for t in 0..nt {
        let r = sets.find(t as u32) as usize;
        if comp_id[r] == u32::MAX {
            comp_id[r] = count;
            count += 1;
        }
        of_triangle[t] = comp_id[r];
    }
    (count as usize, of_triangle)
}

/// The edges with two pairs in one component, sorted.
fn non_manifold_edges(pairs: &[Pair], of_triangle: &[u32]) -> Vec<[u32; 2]> {
    let mut non_manifold_edges = Vec::new();
    let mut seen: Vec<([u32; 2], u32)> = pairs.iter().map(|p| (p.0, of_triangle[p.1 as usize])).collect();
    seen.sort_unstable();
    for w in seen.windows(2) {
        if w[0] == w[1] && non_manifold_edges.last() != Some(&w[0].0) {
            non_manifold_edges.push(w[0].0);
        }
    }
    non_manifold_edges
}

/// The vertices where one component's triangles form more than one fan (fans: the
/// triangles around a vertex joined by pairs), sorted.
fn pinched_vertices(triangles: &[[u32; 3]], pairs: &[Pair], of_triangle: &[u32]) -> Vec<u32> {
    let mut vt: Vec<(u32, u32)> = Vec::with_capacity(triangles.len() * 3);
    for (t, tri) in triangles.iter().enumerate() {
        for &v in tri {
            vt.push((v, t as u32));
        }
    }
    vt.sort_unstable();
    let mut fans_of = UnionFind::new(vt.len());
    let slot = |v: u32, t: u32, vt: &[(u32, u32)]| vt.binary_search(&(v, t)).unwrap() as u32;
    for p in pairs {
        for &v in &p.0 {
            let (a, b) = (slot(v, p.1, &vt), slot(v, p.2, &vt));
            fans_of.union_min(a, b);
        }
    }
    let mut pinched_vertices = Vec::new();
    let mut i = 0;
    while i < vt.len() {
        let mut j = i + 1;
        while j < vt.len() && vt[j].0 == vt[i].0 {
            j += 1;
        }
        let mut fans: Vec<(u32, u32)> =
            (i..j).map(|s| (of_triangle[vt[s].1 as usize], fans_of.find(s as u32))).collect();
        fans.sort_unstable();
        fans.dedup();
        if fans.windows(2).any(|w| w[0].0 == w[1].0) {
            pinched_vertices.push(vt[i].0);
        }
        i = j;
    }
    pinched_vertices
}

/// All components in one surface (a heart node shared by two components appears once per
/// component); `vertex_node` filled.
pub fn combine(components: &[CalcSurface]) -> TriSurface {
    let mut s = TriSurface { vertex_node: Some(Vec::new()), ..Default::default() };
    for c in components {
        let off = s.vertices.len() as u32;
        s.vertices.extend_from_slice(&c.surface.vertices);
        s.triangles.extend(c.surface.triangles.iter().map(|t| t.map(|v| v + off)));
        if let (Some(dst), Some(src)) = (s.vertex_node.as_mut(), c.surface.vertex_node.as_ref()) {
            dst.extend_from_slice(src);
        }
    }
    s
}

/// One closed calcification surface (a component of the DMTet output).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CalcSurface {
    /// The surface; `vertex_node` holds the heart mesh node index of every vertex that is a
    /// heart node (bit-identical coordinates) and [`NO_NODE`] for new vertices.
    pub surface: TriSurface,
    /// Background node per vertex for vertices sitting on a node (heart, offset, or an
    /// inside heart node through a fake tetrahedron), else [`NO_NODE`].
    pub bg_node: Vec<u32>,
    /// Per triangle: it is a heart-surface triangle (a contact face).
    pub contact: Vec<bool>,
    /// The component whose solid this surface bounds: itself for an outer surface
    /// (positive enclosed volume), the smallest enclosing outer component for a cavity
    /// (negative volume: calcification around a void or around a piece of tissue).
    pub solid: u32,
}

impl CalcSurface {
    /// Number of vertices that are heart nodes.
    pub fn num_heart_vertices(&self) -> usize {
        self.surface.vertex_node.as_ref().map_or(0, |v| v.iter().filter(|&&n| n != NO_NODE).count())
    }
}

/// Output of [`dmtet`].
#[derive(Clone, Debug, Default)]
pub struct DmtetOutput {
    /// One closed surface per component, in a deterministic order.
    pub components: Vec<CalcSurface>,
    /// The SDF the final marching used (Eq. 4 applied), per background node.
    pub sdf: Vec<f64>,
    /// Counts, timings, warnings.
    pub report: StageReport,
}

impl DmtetOutput {
    /// All components in one surface (a heart node shared by two components appears
    /// once per component); `vertex_node` filled.
    pub fn combined(&self) -> TriSurface {
        combine(&self.components)
    }

    /// Total number of triangles.
    pub fn num_triangles(&self) -> usize {
        self.components.iter().map(|c| c.surface.num_triangles()).sum()
    }
}

/// DMTet without optimisation: the calcification surface of `y` (a mask or a
/// probability on the y_ca2 grid, values in [0, 1]) on the background `bg`.
pub fn dmtet<T: Scalar>(bg: &BackgroundMesh, y: &Volume<T>, params: &DmtetParams) -> Result<DmtetOutput, DmtetError> {
    dmtet_keyed(bg, y, params).map(|(out, _)| out)
}

/// Where [`dmtet`]'s output comes from, per component: each vertex's [`VertexKey`] and
/// each triangle's background tetrahedron (`dmtet_opt`, the next stage, moves the edge vertices
/// and re-splits quads).
#[derive(Clone, Debug, Default)]
pub(crate) struct Provenance {
    pub(crate) keys: Vec<Vec<VertexKey>>,
    pub(crate) source_tet: Vec<Vec<u32>>,
}

/// [`dmtet`] with the [`Provenance`] of its output.
pub(crate) fn dmtet_keyed<T: Scalar>(
    bg: &BackgroundMesh,
    y: &Volume<T>,
    params: &DmtetParams,
) -> Result<(DmtetOutput, Provenance), DmtetError> {
    let _span = tracing::info_span!("dmtet").entered();
    let t0 = Instant::now();
    if !(params.min_abs_sdf > 0.0 && params.min_abs_sdf <= 1.0 && params.min_boundary_sdf > 0.0) {
        return Err(DmtetError::BadParams("min_abs_sdf must be in (0, 1], min_boundary_sdf > 0".into()));
    }
    let mut report = StageReport::new("dmtet");
    let t = Instant::now();
    let raw = sample_sdf(bg, y);
    let probe = boundary_probe(bg, y, params.probe_voxels);
    report.step("sample", t);
    let t = Instant::now();
    let ex = extract_with_repair(bg, &raw, &probe, params, &mut report)?;
    report.step("march", t);
    report.count("repair_rounds", ex.rounds);
    report.count("repaired_nodes", ex.forced.iter().filter(|&&f| f).count());
    report.count(
        "inside_heart_nodes",
        (0..bg.num_nodes()).filter(|&i| bg.roles[i] == NodeRole::HeartBoundary && ex.sdf[i] > 0.0).count(),
    );
    report.count("non_manifold_edges_kept", ex.comps.non_manifold_edges.len());
    report.count("pinched_vertices", ex.comps.pinched_vertices.len());
    let heart = HeartTriangles::new(bg);
    let (mut components, provenance) = gather_components(bg, &ex.marched, &ex.keep, &ex.comps, &heart);
    let orphans = assign_solids(&mut components);
    if orphans > 0 {
        report.warn(
            "orphan_cavity",
            format!("{orphans} component(s) enclose a negative volume but lie in no other component"),
        );
    }
    report.count("cavities", components.iter().enumerate().filter(|(i, c)| c.solid as usize != *i).count());
    report.count("components", components.len());
    report.count("triangles", components.iter().map(|c| c.surface.num_triangles()).sum());
    report.count("vertices", components.iter().map(|c| c.surface.num_vertices()).sum());
    report.count("contact_triangles", components.iter().map(|c| c.contact.iter().filter(|&&x| x).count()).sum());
    report.count("heart_vertices", components.iter().map(|c| c.num_heart_vertices()).sum());
    report.finish(t0);
    Ok((DmtetOutput { components, sdf: ex.sdf, report }, provenance))
}

/// The marching's final round (see "Components" in the [module docs](self)).
struct Extraction {
    /// The SDF marched (Eq. 4 applied, repaired nodes inside).
    sdf: Vec<f64>,
    marched: Marched,
    /// The triangles of `marched` kept by [`cancel_coincident`].
    keep: Vec<usize>,
    /// The components of the kept triangles.
    comps: Components,
    /// Nodes the repair turned inside.
    forced: Vec<bool>,
    /// Repair rounds run.
    rounds: usize,
}

/// Marching, clean-up and components, repeated with the zero-valued nodes where a
/// component touches itself turned inside, until there are none or
/// `max_repair_rounds` is reached (a warning in `report`).
fn extract_with_repair(
    bg: &BackgroundMesh,
    raw: &[f64],
    probe: &[f64],
    params: &DmtetParams,
    report: &mut StageReport,
) -> Result<Extraction, DmtetError> {
    let mut forced = vec![false; bg.num_nodes()];
    let mut rounds = 0usize;
    loop {
        let sdf = modify_edge_cases(bg, raw, probe, &forced, params);
        let marched = march_tets(&bg.nodes, &bg.tets, &sdf);
        let keep = cancel_coincident(&marched.triangles)?;
        let tris: Vec<[u32; 3]> = keep.iter().map(|&i| marched.triangles[i]).collect();
        let comps = split_components(&marched.vertices, &tris)?;
        let flip = self_touching_zero_nodes(&marched.keys, &sdf, &comps);
        if flip.is_empty() || rounds >= params.max_repair_rounds {
            if !flip.is_empty() {
                report.warn(
                    "repair_incomplete",
                    format!("{} node(s) still join a calcification to itself after {rounds} repair rounds", flip.len()),
                );
            }
            return Ok(Extraction { sdf, marched, keep, comps, forced, rounds });
        }
        rounds += 1;
        for n in flip {
            forced[n.index()] = true;
        }
    }
}

/// The zero-valued nodes at the ends of the non-manifold edges and at the pinched
/// vertices of `comps` (`keys`: per output vertex), sorted and unique.
fn self_touching_zero_nodes(keys: &[VertexKey], sdf: &[f64], comps: &Components) -> Vec<BgNode> {
    let mut flip = Vec::new();
    let mut zero_node = |v: u32| {
        if let VertexKey::Node(n) = keys[v as usize] {
            if sdf[n.index()] == 0.0 {
                flip.push(n);
            }
        }
    };
    for e in &comps.non_manifold_edges {
        zero_node(e[0]);
        zero_node(e[1]);
    }
    for &v in &comps.pinched_vertices {
        zero_node(v);
    }
    flip.sort_unstable();
    flip.dedup();
    flip
}

/// The heart triangles of a background mesh, by sorted node triple.
struct HeartTriangles {
    sorted: Vec<[u32; 3]>,
}

impl HeartTriangles {
    fn new(bg: &BackgroundMesh) -> HeartTriangles {
        let mut sorted: Vec<[u32; 3]> = bg
            .heart_surface
            .triangles
            .iter()
            .map(|t| {
                let mut k = *t;
                k.sort_unstable();
                k
            })
            .collect();
        sorted.sort_unstable();
        HeartTriangles { sorted }
    }

    /// True when the output triangle `t` (vertices keyed by `keys`) is a heart triangle:
    /// its vertices are heart nodes that make one.
    fn contains(&self, bg: &BackgroundMesh, keys: &[VertexKey], t: [u32; 3]) -> bool {
        let mut k = [0u32; 3];
        for (a, &v) in t.iter().enumerate() {
            match keys[v as usize] {
                VertexKey::Node(n) if bg.roles[n.index()] == NodeRole::HeartBoundary => k[a] = n.0,
                _ => return false,
            }
        }
        k.sort_unstable();
        self.sorted.binary_search(&k).is_ok()
    }
}

/// The kept triangles of `marched` gathered per component, each component's vertices
/// numbered in order of first use, with their background and heart nodes, the contact
/// flags and the [`Provenance`].
fn gather_components(
    bg: &BackgroundMesh,
    marched: &Marched,
    keep: &[usize],
    comps: &Components,
    heart: &HeartTriangles,
) -> (Vec<CalcSurface>, Provenance) {
    let mut components: Vec<CalcSurface> = vec![CalcSurface::default(); comps.count];
    let mut local: Vec<HashMap<u32, u32>> = vec![HashMap::new(); comps.count];
    let mut keys: Vec<Vec<VertexKey>> = vec![Vec::new(); comps.count];
    let mut source_tet: Vec<Vec<u32>> = vec![Vec::new(); comps.count];
    for cs in components.iter_mut() {
        cs.surface.vertex_node = Some(Vec::new());
    }
    for (k, &ti) in keep.iter().enumerate() {
        let c = comps.of_triangle[k] as usize;
        let tri = marched.triangles[ti];
        let cs = &mut components[c];
        let mut lt = [0u32; 3];
        for (a, &v) in tri.iter().enumerate() {
            let next = cs.surface.vertices.len() as u32;
            let id = *local[c].entry(v).or_insert(next);
            if id == next {
                cs.surface.vertices.push(marched.vertices[v as usize]);
                let (bgn, hn) = match marched.keys[v as usize] {
                    VertexKey::Node(n) => (n.0, bg.heart_node[n.index()]),
                    VertexKey::Edge(..) => (NO_NODE, NO_NODE),
                };
                cs.bg_node.push(bgn);
                cs.surface.vertex_node.as_mut().unwrap().push(hn);
                keys[c].push(marched.keys[v as usize]);
            }
            lt[a] = id;
        }
        cs.surface.triangles.push(lt);
        cs.contact.push(heart.contains(bg, &marched.keys, tri));
        source_tet[c].push(marched.source_tet[ti]);
    }
    (components, Provenance { keys, source_tet })
}

/// Sets [`CalcSurface::solid`]: outer components (positive volume) are their own solid;
/// a cavity (negative volume) belongs to the smallest outer component containing it
/// (exact crossing-number test at the centroid of one of its triangles, which cannot lie
/// on another component since components share at most nodes). Returns the number of
/// cavities with no enclosing component (left as their own solid).
pub fn assign_solids(components: &mut [CalcSurface]) -> usize {
    let vols: Vec<f64> = components.iter().map(|c| topology::enclosed_volume(&c.surface)).collect();
    let mut outer: Vec<usize> = (0..components.len()).filter(|&i| vols[i] > 0.0).collect();
    outer.sort_by(|&a, &b| vols[a].total_cmp(&vols[b]).then(a.cmp(&b)));
    let bvhs: Vec<calcmesh_mesh::spatial::TriangleBvh> =
        outer.iter().map(|&i| calcmesh_mesh::spatial::TriangleBvh::new(&components[i].surface)).collect();
    let mut orphans = 0;
    for i in 0..components.len() {
        components[i].solid = i as u32;
        if vols[i] > 0.0 || components[i].surface.num_triangles() == 0 {
            continue;
        }
        let c = components[i].surface.corners(0);
        let p = [0, 1, 2].map(|a| (c[0][a] + c[1][a] + c[2][a]) / 3.0);
        match outer.iter().zip(&bvhs).find(|(_, b)| b.crossing_number(p).is_some_and(|n| n != 0)) {
            Some((&o, _)) => components[i].solid = o as u32,
            None => orphans += 1,
        }
    }
    orphans
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference_tet() -> [[f64; 3]; 4] {
        [[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]]
    }

    #[test]
    fn single_tet_with_one_inside_node_gives_one_outward_triangle() {
        let nodes = reference_tet().to_vec();
        let sdf = [1.0, -1.0, -1.0, -1.0];
        let m = march_tets(&nodes, &[[0, 1, 2, 3]], &sdf);
        assert_eq!(m.triangles.len(), 1);
        let t = m.triangles[0].map(|v| m.vertices[v as usize]);
        let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
        // normal points away from node 0 (outward from the calcification)
        assert!(dot(n, [1.0, 1.0, 1.0]) > 0.0);
        for p in t {
            assert!((p.iter().sum::<f64>() - 0.5).abs() < 1e-12);
        }
    }

    #[test]
    fn zero_and_fake_nodes_give_the_exact_node() {
        let nodes = vec![[0.1, 0.2, 0.3], [1.3, 0.0, 0.0], [0.0, 1.7, 0.0], [0.0, 0.0, 1.9]];
        // node 1 zero (boundary), node 2 fake, node 3 interpolated
        let sdf = [0.7, 0.0, FAKE_SDF, -0.3];
        let m = march_tets(&nodes, &[[0, 1, 2, 3]], &sdf);
        assert_eq!(m.triangles.len(), 1);
        assert!(m.keys.contains(&VertexKey::Node(BgNode(1))));
        assert!(m.keys.contains(&VertexKey::Node(BgNode(0))));
        for (k, p) in m.keys.iter().zip(&m.vertices) {
            if let VertexKey::Node(n) = k {
                assert_eq!(p, &nodes[n.index()], "bit-identical coordinates");
            }
        }
    }

    #[test]
    fn coincident_opposite_triangles_cancel_and_same_orientation_is_an_error() {
        let tris = [[0, 1, 2], [1, 0, 2], [2, 3, 4], [0, 0, 1]];
        assert_eq!(cancel_coincident(&tris).unwrap(), vec![2]);
        assert!(cancel_coincident(&[[0, 1, 2], [1, 2, 0]]).is_err());
    }
}
