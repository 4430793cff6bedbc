//! Surface topology: boundary extraction, edge adjacency, components, orientation,
//! closed / manifold checks, enclosed volume and normals.
//!
//! # Closed, oriented, manifold — the definitions used here
//!
//! Every triangle `[a, b, c]` uses its edges in the directions `a→b`, `b→c`, `c→a`.
//! For an undirected edge `{u, v}` let `n₊` be its uses as `u→v` and `n₋` as `v→u`.
//!
//! * the edge is *closed* when its number of triangles `n₊ + n₋` is even; the surface is
//!   **closed** when every edge is;
//! * the edge is *consistently oriented* when `|n₊ − n₋| ≤ (n₊ + n₋) mod 2`, i.e. the
//!   uses balance exactly on a closed edge and differ by one on an open one; the surface
//!   is **oriented** when every edge is. A closed and oriented surface therefore has
//!   `n₊ = n₋` on every edge;
//! * **edge-manifold**: every edge has exactly two triangles;
//! * **vertex-manifold**: the triangles around each vertex form one fan, connected
//!   through the edges at that vertex (a "bow tie" vertex where two cones touch is not).
//!
//! Heart template meshes where a leaflet meets the wall along a line of shared nodes
//! give edges with 4 or 6 triangles (DESIGN.md, "background"): such a surface is closed
//! and oriented but not edge-manifold, and is accepted as a PLC by
//! [`SurfaceReport::is_closed_oriented`]. [`SurfaceReport::is_closed_manifold`] is the
//! stricter check (closed, oriented, edge- and vertex-manifold) that generated surfaces
//! must pass.
//!
//! # Cost
//!
//! [`boundary_surface`], [`EdgeMap::new`], [`check_surface`], [`connected_components`]
//! and [`orient_consistently`] are O(n) in the number of faces plus a sort of the few
//! entries that share a vertex (buckets keyed by the smallest vertex index, no hash map).
//! Measured on the shared 2-core machine (process CPU time, wall time was ~4× that
//! under load): the 120k-triangle boundary of a 100³ hex block (1M cells, 6M faces)
//! 0.36 s; `check_surface` of a 327k-triangle sphere 0.11 s. The command that prints
//! them: `cargo test -p calcmesh-mesh --test topology -- --ignored --nocapture bench_`.

use crate::face_index::{FaceIndex, FaceIndexCache};
use crate::mesh::split_quad;
use crate::quality::{cross, dot, norm, sub};
use crate::union_find::UnionFind;
use crate::{MeshError, TriSurface, VolumeMesh};
use rayon::prelude::*;
use std::fmt;

/// How many offending ids a [`SurfaceReport`] lists per kind of problem.
pub const REPORT_LIMIT: usize = 20;

/// Marker in [`EdgeMap::triangle_edges`] for a triangle that is not in the map (a vertex
/// index out of range or repeated).
pub const NO_EDGE: u32 = u32::MAX;

// ---------------------------------------------------------------------------------------
// Boundary of a volume mesh
// ---------------------------------------------------------------------------------------

/// The boundary surface of the selected solid cells of `mesh`.
///
/// A face (from [`crate::CellKind::faces`], outward) of a selected solid cell is on the
/// boundary when no other selected solid cell has a face with the same node set, and,
/// for a quad, where no triangle face of another cell covers it (one half or both, split
/// along either diagonal): a hex face against tetrahedra, or against a collapsed
/// neighbour written as two triangles, is interior where it is covered, and a half-covered
/// quad keeps its other half ([`boundary_surface_counted`] says how many such quads there
/// were). Shell
/// cells (tri3/quad4) are never selected. Triangles keep the face's outward orientation;
/// quads become two triangles by [`split_quad`] applied to the face's node indices as
/// oriented outward — the one rule used everywhere. Output:
///
/// * triangles ordered by cell, then by local face (a quad's two triangles adjacent);
/// * vertices = the nodes used, compacted in ascending node index;
/// * `vertex_node` (the node index of each vertex) and `face_source`
///   (`(cell, local face)` of each triangle) filled.
///
/// The mesh should pass [`VolumeMesh::validate_structure`]; a cell with the wrong node
/// count or a node index out of range is skipped rather than panicking, and a
/// triangle with a repeated node (a collapsed cell) is dropped.
///
/// Cost: O(F) in the number F of faces of the selected cells, parallel over nodes
/// (faces are bucketed by their smallest node and matched within the bucket); on a mesh
/// [`index_faces`] has matched, a fingerprint of the mesh (checking the index is still
/// its own) and a pass over the cells and the selected faces.
///
/// ```
/// use calcmesh_mesh::{CellKind, VolumeMesh, topology};
/// let mut m = VolumeMesh::new();
/// for (i, p) in [[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]].iter().enumerate() {
///     m.push_node(i as u64 + 1, *p);
/// }
/// let part = m.part_index("P");
/// m.push_cell(CellKind::Tet4, 1, &[0, 1, 2, 3], part);
/// let s = topology::boundary_surface(&m, |_| true);
/// assert_eq!(s.num_triangles(), 4);
/// assert!((topology::enclosed_volume(&s) - 1.0 / 6.0).abs() < 1e-12);
/// ```
pub fn boundary_surface(mesh: &VolumeMesh, select: impl Fn(usize) -> bool) -> TriSurface {
    boundary_surface_counted(mesh, select).0
}

/// [`boundary_surface`], and how many quad faces triangle faces of other cells covered:
/// `(wholly, by half)`.
pub fn boundary_surface_counted(mesh: &VolumeMesh, select: impl Fn(usize) -> bool) -> (TriSurface, (usize, usize)) {
    let (faces, mut on_boundary, halves, covered_quads) = unmatched_uncovered_faces(mesh, select);
    let wholly = covered_quads.iter().filter(|(_, t)| t.iter().all(Option::is_some)).count();
    let covered = (wholly, covered_quads.len() - wholly);
    let weld = cancel_coincident_faces(&faces, &mut on_boundary, &halves);
    let (mut triangles, mut face_source) = boundary_triangles(&faces, &on_boundary, &halves);
    if !weld.is_empty() {
        let mut keep = Vec::with_capacity(triangles.len());
        for t in &mut triangles {
            *t = t.map(|v| weld.get(&v).copied().unwrap_or(v));
            keep.push(t[0] != t[1] && t[1] != t[2] && t[0] != t[2]);
        }
        let mut k = keep.iter();
        triangles.retain(|_| *k.next().unwrap());
        let mut k = keep.iter();
        face_source.retain(|_| *k.next().unwrap());
    }
    (surface_of_node_triangles(mesh, triangles, face_source), covered)
}

/// The faces of the selected solid cells that [`boundary_surface`] leaves out as contact
/// between parts (two faces with nodes of their own lying on each other, opposite ways
/// round), as `(cell, local face)` in face order.
pub fn contact_faces(mesh: &VolumeMesh, select: impl Fn(usize) -> bool) -> Vec<(u32, u8)> {
    face_defects(mesh, select).contact
}

/// The faces of a selection that are neither interior nor boundary in the plain sense.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct FaceDefects {
    /// [`contact_faces`].
    pub contact: Vec<(u32, u8)>,
    /// The quad faces of the selected solid cells that triangle faces of other cells
    /// cover, wholly or by half (a hexahedron next to a neighbour collapsed into wedges or
    /// split into tetrahedra): per quad, `(cell, local face)` and the `(cell, local face)`
    /// of each covering triangle, in face order.
    pub covered: Vec<CoveredQuadFace>,
}

/// [`FaceDefects`] of one selection, from one matching of its faces.
pub fn face_defects(mesh: &VolumeMesh, select: impl Fn(usize) -> bool) -> FaceDefects {
    let (faces, mut on_boundary, halves, covered) = unmatched_uncovered_faces(mesh, select);
    let at = |f: u32| (faces.cell[f as usize], faces.local[f as usize]);
    let covered = covered.iter().map(|(q, tris)| (at(*q), tris.iter().flatten().map(|&t| at(t)).collect())).collect();
    let before = on_boundary.clone();
    cancel_coincident_faces(&faces, &mut on_boundary, &halves);
    let contact =
        (0..faces.len()).filter(|&f| before[f] && !on_boundary[f]).map(|f| (faces.cell[f], faces.local[f])).collect();
    FaceDefects { contact, covered }
}

/// A quad face `(cell, local face)` and the triangle faces covering it.
pub type CoveredQuadFace = ((u32, u8), Vec<(u32, u8)>);

/// A quad face triangles cover, and the (one or two) covering triangle faces.
type CoveredQuad = (u32, [Option<u32>; 2]);

/// The faces of the selected solid cells, which of them no other face matches and no
/// triangles cover (the boundary before coincident faces cancel), the half-covered quads,
/// and the covered quads.
fn unmatched_uncovered_faces(
    mesh: &VolumeMesh,
    select: impl Fn(usize) -> bool,
) -> (CellFaces<'_>, Vec<bool>, QuadHalves, Vec<CoveredQuad>) {
    let (faces, mut on_boundary) = match mesh.face_index.get(mesh) {
        Some(index) => index.select(mesh, select),
        None => {
            let faces = CellFaces::of_selected_cells(mesh, select);
            let next = match_faces(&faces);
            let on_boundary = next.iter().enumerate().map(|(f, &g)| g as usize == f).collect();
            (faces, on_boundary)
        }
    };
    let (halves, covered) = cancel_covered_quads(&mut on_boundary, &|f| faces.nodes(f));
    (faces, on_boundary, halves, covered)
}

/// Boundary faces of different nodes that lie on each other, with opposite orientation,
/// are contact between two parts of the tissue (cusps touching along a commissure, parts
/// meshed apart with nodes of their own), not boundary: both leave `on_boundary` (quads as
/// quads, so the two sides may split along different diagonals). Returns, for the nodes
/// of those faces, the node each is welded to: the smallest node at its exact position,
/// so the surface closes around the contact patch. Nothing changes (an empty map) where
/// no two boundary nodes share a position.
fn cancel_coincident_faces(
    faces: &CellFaces,
    on_boundary: &mut [bool],
    halves: &QuadHalves,
) -> std::collections::HashMap<u32, u32> {
    use std::collections::HashMap;
    let mesh = faces.mesh;
    let whole: Vec<usize> = (0..faces.len()).filter(|&f| on_boundary[f] && !halves.contains_key(&(f as u32))).collect();
    // the smallest boundary node at each exact position (-0.0 and 0.0 alike)
    let pos_key = |n: u32| mesh.nodes[n as usize].map(|x| (x + 0.0).to_bits());
    if !shares_a_position(faces, &whole, pos_key) {
        return HashMap::new();
    }
    let mut first: HashMap<[u64; 3], u32> = HashMap::new();
    let mut twin = false;
    for &f in &whole {
        let (k, n) = faces.nodes(f);
        for &v in &k[..n] {
            let e = first.entry(pos_key(v)).or_insert(v);
            if *e != v {
                twin = true;
                *e = (*e).min(v);
            }
        }
    }
    let mut weld = HashMap::new();
    if !twin {
        return weld;
    }
    let welded = |f: usize| {
        let (k, n) = faces.nodes(f);
        let mut w = [u32::MAX; 4];
        for i in 0..n {
            w[i] = first[&pos_key(k[i])];
        }
        (w, n)
    };
    // a face's welded nodes rotated to start at the smallest; the face lying on it the
    // other way round has the same first node and the rest reversed
    let canon = |w: [u32; 4], n: usize| {
        let r = (0..n).min_by_key(|&i| w[i]).unwrap();
        let mut c = [u32::MAX; 4];
        for i in 0..n {
            c[i] = w[(r + i) % n];
        }
        c
    };
    let reversed = |c: [u32; 4], n: usize| {
        let mut r = c;
        r[1..n].reverse();
        r
    };
    let mut by_key: HashMap<[u32; 4], Vec<usize>> = HashMap::new();
    for &f in &whole {
        let (w, n) = welded(f);
        let mut sorted = w[..n].to_vec();
        sorted.sort_unstable();
        sorted.dedup();
        if sorted.len() == n {
            by_key.entry(canon(w, n)).or_default().push(f);
        }
    }
    let mut gone = vec![false; faces.len()];
    for &f in &whole {
        if gone[f] {
            continue;
        }
        let (w, n) = welded(f);
        let Some(partners) = by_key.get(&reversed(canon(w, n), n)) else { continue };
        // two distinct cells: a cell's own faces never lie on each other
        if let Some(&g) = partners.iter().find(|&&g| !gone[g] && faces.cell[g] != faces.cell[f]) {
            gone[f] = true;
            gone[g] = true;
        }
    }
    // each node of a cancelled face goes to the smallest node of a cancelled face at its
    // position: parts that touch only at a point elsewhere are not joined
    let mut target: HashMap<[u64; 3], u32> = HashMap::new();
    for f in (0..faces.len()).filter(|&f| gone[f]) {
        let (k, n) = faces.nodes(f);
        for &v in &k[..n] {
            let e = target.entry(pos_key(v)).or_insert(v);
            *e = (*e).min(v);
        }
    }
    for f in (0..faces.len()).filter(|&f| gone[f]) {
        let (k, n) = faces.nodes(f);
        for &v in &k[..n] {
            weld.insert(v, target[&pos_key(v)]);
        }
    }
    for (b, g) in on_boundary.iter_mut().zip(&gone) {
        if *g {
            *b = false;
        }
    }
    weld
}
/// Whether two different nodes of the faces `whole` have the same `pos_key` (sorting the
/// distinct nodes' keys: the common answer, no, without hashing every face corner).
fn shares_a_position(faces: &CellFaces, whole: &[usize], pos_key: impl Fn(u32) -> [u64; 3] + Sync) -> bool {
    let mut seen = vec![false; faces.mesh.num_nodes()];
    let mut nodes: Vec<u32> = Vec::new();
    for &f in whole {
        let (k, n) = faces.nodes(f);
        for &v in &k[..n] {
            if !std::mem::replace(&mut seen[v as usize], true) {
                nodes.push(v);
            }
        }
    }
    let mut keys: Vec<[u64; 3]> = nodes.par_iter().map(|&v| pos_key(v)).collect();
    keys.par_sort_unstable();
    keys.windows(2).any(|w| w[0] == w[1])
}

/// The faces of the selected, structurally sound solid cells of a mesh, in (cell, local
/// face) order.
struct CellFaces<'a> {
    mesh: &'a VolumeMesh,
    cell: Vec<u32>,
    local: Vec<u8>,
    /// The cells that are mirror images of a valid element (every corner negative: a node
    /// order of the wrong handedness): their faces are reversed, so that such a cell on the
    /// boundary faces outwards too. A folded cell (corners of both signs) is left alone.
    mirrored: Vec<u32>,
}

impl<'a> CellFaces<'a> {
    /// Every face of the volume cells with `select(c)` whose node count and node indices are
    /// sound (others are skipped, not a panic).
    fn of_selected_cells(mesh: &'a VolumeMesh, select: impl Fn(usize) -> bool) -> CellFaces<'a> {
        let nn = mesh.num_nodes();
        let nc = mesh.num_cells().min(mesh.offsets.len().saturating_sub(1));
        let mut cell: Vec<u32> = Vec::new();
        let mut local: Vec<u8> = Vec::new();
        let mut cells: Vec<u32> = Vec::new();
        for c in 0..nc {
            let kind = mesh.kinds[c];
            if !kind.is_volume() || !select(c) {
                continue;
            }
            let (s, e) = (mesh.offsets[c] as usize, mesh.offsets[c + 1] as usize);
            if e < s || e > mesh.connectivity.len() || e - s != kind.num_nodes() {
                continue;
            }
            if mesh.connectivity[s..e].iter().any(|&n| n as usize >= nn) {
                continue;
            }
            cells.push(c as u32);
            for l in 0..kind.faces().len() {
                cell.push(c as u32);
                local.push(l as u8);
            }
        }
        // ascending, as `cells` is
        let mirrored: Vec<u32> = cells
            .par_iter()
            .with_min_len(1 << 12)
            .filter(|&&c| crate::quality::cell_is_mirror_image(mesh, c as usize))
            .copied()
            .collect();
        assert!(cell.len() < u32::MAX as usize, "more than 2^32 faces");
        CellFaces { mesh, cell, local, mirrored }
    }

    fn len(&self) -> usize {
        self.cell.len()
    }

    /// The node indices of face `f` in the cell's outward order (unused slots `u32::MAX`),
    /// and how many there are (3 or 4).
    fn nodes(&self, f: usize) -> ([u32; 4], usize) {
        let c = self.cell[f] as usize;
        let cell = self.mesh.cell(c);
        let lf = self.mesh.kinds[c].faces()[self.local[f] as usize];
        let mut k = [u32::MAX; 4];
        for (i, &l) in lf.iter().enumerate() {
            k[i] = cell[l];
        }
        if self.mirrored.binary_search(&(c as u32)).is_ok() {
            k[..lf.len()].reverse();
        }
        (k, lf.len())
    }

    /// The sorted node indices of face `f`: equal for the two sides of an interior face.
    fn key(&self, f: usize) -> [u32; 4] {
        let (mut k, n) = self.nodes(f);
        k[..n].sort_unstable();
        k
    }
}

/// The faces bucketed by their smallest node (counting sort, stable in face order): the
/// faces of node `v` are `bucket[start[v]..start[v + 1]]`.
fn bucket_by_smallest_node(faces: &CellFaces) -> (Vec<u32>, Vec<u32>) {
    let nn = faces.mesh.num_nodes();
    let nf = faces.len();
    let mins: Vec<u32> = (0..nf)
        .into_par_iter()
        .with_min_len(1 << 14)
        .map(|f| {
            let (k, n) = faces.nodes(f);
            *k[..n].iter().min().unwrap()
        })
        .collect();
    let mut start = vec![0u32; nn + 1];
    for &m in &mins {
        start[m as usize + 1] += 1;
    }
    for i in 0..nn {
        start[i + 1] += start[i];
    }
    let mut bucket = vec![0u32; nf];
    let mut fill = start.clone();
    for (f, &m) in mins.iter().enumerate() {
        bucket[fill[m as usize] as usize] = f as u32;
        fill[m as usize] += 1;
    }
    (start, bucket)
}

/// Per face, the next face with the same node set, round a ring in face order (the face
/// itself when no other has its node set: a boundary face), matched within the buckets
/// of [`bucket_by_smallest_node`].
fn match_faces(faces: &CellFaces) -> Vec<u32> {
    const CHUNK: usize = 1 << 13;
    let (start, bucket) = bucket_by_smallest_node(faces);
    let nn = faces.mesh.num_nodes();
    // per chunk of nodes, (face, next) of the faces that share their node set
    let links: Vec<Vec<(u32, u32)>> = (0..nn.div_ceil(CHUNK))
        .into_par_iter()
        .map(|ci| {
            let mut out = Vec::new();
            let mut local: Vec<([u32; 4], u32)> = Vec::new();
            for v in ci * CHUNK..nn.min((ci + 1) * CHUNK) {
                let b = &bucket[start[v] as usize..start[v + 1] as usize];
                if b.len() < 2 {
                    continue;
                }
                local.clear();
                local.extend(b.iter().map(|&f| (faces.key(f as usize), f)));
                local.sort_unstable();
                let mut i = 0;
                while i < local.len() {
                    let mut j = i + 1;
                    while j < local.len() && local[j].0 == local[i].0 {
                        j += 1;
                    }
                    for t in i..j {
                        out.push((local[t].1, local[if t + 1 < j { t + 1 } else { i }].1));
                    }
                    i = j;
                }
            }
            out
        })
        .collect();
    let mut next: Vec<u32> = (0..faces.len() as u32).collect();
    for l in &links {
        for &(f, g) in l {
            next[f as usize] = g;
        }
    }
    next
}

/// Matches the faces of every cell of `mesh` once and keeps the matching with the mesh,
/// so that each later [`boundary_surface`] or [`face_defects`] of a selection of its
/// cells costs a pass over the selected faces instead of a matching of its own. For a
/// mesh whose boundaries are taken many times: the pipeline takes a dozen of the heart's
/// (tissue, wall, each leaflet, each part in each voxelisation).
///
/// The results are the same with and without the index. It is tied to the mesh's nodes
/// and cells by a 64-bit fingerprint, checked at each use (about a millisecond for a
/// 100k-element mesh): a mesh changed afterwards is matched afresh, as without the
/// index, never with a stale one. A clone shares the index.
pub fn index_faces(mesh: &VolumeMesh) {
    let fingerprint = fingerprint(mesh);
    if mesh.face_index.lock().as_ref().is_none_or(|kept| kept.fingerprint != fingerprint) {
        let faces = CellFaces::of_selected_cells(mesh, |_| true);
        let next = match_faces(&faces);
        let mut first = vec![0u32; mesh.num_cells() + 1];
        for &c in &faces.cell {
            first[c as usize + 1] += 1;
        }
        for c in 0..mesh.num_cells() {
            first[c + 1] += first[c];
        }
        let index =
            FaceIndex { fingerprint, first, cell: faces.cell, local: faces.local, mirrored: faces.mirrored, next };
        *mesh.face_index.lock() = Some(std::sync::Arc::new(index));
    }
}

impl FaceIndexCache {
    /// The index kept, if it was made from `mesh` as it is now; a stale one is dropped (a
    /// changed mesh, or a changed clone of an indexed one), so that later calls neither
    /// fingerprint the mesh nor hold the memory for it.
    fn get(&self, mesh: &VolumeMesh) -> Option<std::sync::Arc<FaceIndex>> {
        let kept = self.lock().clone()?;
        if kept.fingerprint == fingerprint(mesh) {
            return Some(kept);
        }
        let mut slot = self.lock();
        if slot.as_ref().is_some_and(|k| std::sync::Arc::ptr_eq(k, &kept)) {
            *slot = None;
        }
        None
    }
}

impl FaceIndex {
    /// The faces of the cells with `select(c)`, as [`CellFaces::of_selected_cells`] gives
    /// them, and which of them no other selected face matches.
    fn select<'a>(&self, mesh: &'a VolumeMesh, select: impl Fn(usize) -> bool) -> (CellFaces<'a>, Vec<bool>) {
        let nc = self.first.len() - 1;
        let mut chosen = vec![false; nc];
        let (mut cell, mut local, mut global) = (Vec::new(), Vec::new(), Vec::new());
        for (c, chosen) in chosen.iter_mut().enumerate() {
            let (a, b) = (self.first[c], self.first[c + 1]);
            if a == b || !select(c) {
                continue;
            }
            *chosen = true;
            for f in a..b {
                cell.push(c as u32);
                local.push(self.local[f as usize]);
                global.push(f);
            }
        }
        let on_boundary = global
            .par_iter()
            .with_min_len(1 << 14)
            .map(|&g| {
                let mut h = self.next[g as usize];
                while h != g {
                    if chosen[self.cell[h as usize] as usize] {
                        return false;
                    }
                    h = self.next[h as usize];
                }
                true
            })
            .collect();
        (CellFaces { mesh, cell, local, mirrored: self.mirrored.clone() }, on_boundary)
    }
}

/// A 64-bit fingerprint of a mesh's nodes and cells: splitmix64 chained over every
/// coordinate's bits, kind, offset and node index, in four interleaved lanes per chunk
/// (independent chains, so the multiplies overlap) and chunks in parallel.
fn fingerprint(mesh: &VolumeMesh) -> u64 {
    use crate::rng::mix64 as mix;
    fn chain<T: Copy + Sync>(items: &[T], word: impl Fn(T) -> u64 + Sync) -> u64 {
        let lanes = |c: &[T]| {
            let mut h = [1u64, 2, 3, 4];
            let mut quads = c.chunks_exact(4);
            for q in &mut quads {
                for l in 0..4 {
                    h[l] = mix(h[l] ^ word(q[l]));
                }
            }
            for (l, &x) in quads.remainder().iter().enumerate() {
                h[l] = mix(h[l] ^ word(x));
            }
            h.iter().fold(0, |a, &b| mix(a ^ b))
        };
        let parts: Vec<u64> = items.par_chunks(1 << 16).map(lanes).collect();
        parts.iter().fold(mix(items.len() as u64), |h, &p| mix(h ^ p))
    }
    let parts = [
        chain(mesh.nodes.as_flattened(), f64::to_bits),
        chain(&mesh.kinds, |k| k as u64),
        chain(&mesh.offsets, u64::from),
        chain(&mesh.connectivity, u64::from),
    ];
    parts.iter().fold(0, |h, &p| mix(h ^ p))
}

/// The triangles of the boundary faces in (cell, face) order, by node index, with the
/// `(cell, local face)` of each: a quad split by [`split_quad`], or keeping the half that
/// `halves` says is uncovered; triangles with a repeated node dropped.
fn boundary_triangles(faces: &CellFaces, on_boundary: &[bool], halves: &QuadHalves) -> (Vec<[u32; 3]>, Vec<(u32, u8)>) {
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut face_source: Vec<(u32, u8)> = Vec::new();
    for f in (0..faces.len()).filter(|&f| on_boundary[f]) {
        let (k, n) = faces.nodes(f);
        let src = (faces.cell[f], faces.local[f]);
        let (tris, keep): ([[u32; 3]; 2], [bool; 2]) = match n {
            3 => ([[k[0], k[1], k[2]], [0; 3]], [true, false]),
            _ => match halves.get(&(f as u32)) {
                Some(&(diag, keep)) => (quad_split(k, diag), keep),
                None => (split_quad(k), [true, true]),
            },
        };
        for (t, _) in tris.iter().zip(keep).filter(|(_, k)| *k) {
            if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
                triangles.push(*t);
                face_source.push(src);
            }
        }
    }
    (triangles, face_source)
}

/// The surface of `triangles` given by node index: the nodes used become the vertices,
/// compacted in ascending node index (`vertex_node` filled).
fn surface_of_node_triangles(
    mesh: &VolumeMesh,
    mut triangles: Vec<[u32; 3]>,
    face_source: Vec<(u32, u8)>,
) -> TriSurface {
    let nn = mesh.num_nodes();
    let mut new_index = vec![u32::MAX; nn];
    for t in &triangles {
        for &v in t {
            new_index[v as usize] = 0;
        }
    }
    let mut vertex_node = Vec::new();
    for (n, slot) in new_index.iter_mut().enumerate() {
        if *slot == 0 {
            *slot = vertex_node.len() as u32;
            vertex_node.push(n as u32);
        }
    }
    for t in &mut triangles {
        *t = t.map(|v| new_index[v as usize]);
    }
    let vertices = vertex_node.iter().map(|&n| mesh.nodes[n as usize]).collect();
    TriSurface { vertices, triangles, vertex_node: Some(vertex_node), face_source: Some(face_source) }
}

/// The shell cells (tri3, quad4) of `mesh` for which `select` holds, as one triangle
/// surface: quads split by [`split_quad`], vertices compacted in ascending node index,
/// `vertex_node` and `face_source` (`(cell, 0)`) filled. Cells with a bad node index or a
/// repeated node are skipped.
pub fn shell_surface(mesh: &VolumeMesh, select: impl Fn(usize) -> bool) -> TriSurface {
    let nn = mesh.num_nodes();
    let mut triangles = Vec::new();
    let mut face_source = Vec::new();
    for c in 0..mesh.num_cells().min(mesh.offsets.len().saturating_sub(1)) {
        let kind = mesh.kinds[c];
        if kind.is_volume() || !select(c) {
            continue;
        }
        let cell = mesh.cell(c);
        if cell.len() != kind.num_nodes() || cell.iter().any(|&n| n as usize >= nn) {
            continue;
        }
        let tris = if cell.len() == 3 {
            vec![[cell[0], cell[1], cell[2]]]
        } else {
            split_quad([cell[0], cell[1], cell[2], cell[3]]).to_vec()
        };
        for t in tris {
            if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
                triangles.push(t);
                face_source.push((c as u32, 0u8));
            }
        }
    }
    surface_of_node_triangles(mesh, triangles, face_source)
}

/// The two triangles of quad `k` split along the diagonal of [`split_quad`] (`diag` 0)
/// or along the other one (`diag` 1), in the quad's orientation.
fn quad_split(k: [u32; 4], diag: u8) -> [[u32; 3]; 2] {
    let first = split_quad(k);
    if diag == 0 {
        return first;
    }
    let m = (0..4).min_by_key(|&i| k[i]).unwrap();
    if m % 2 == 0 {
        [[k[1], k[2], k[3]], [k[1], k[3], k[0]]]
    } else {
        [[k[0], k[1], k[2]], [k[0], k[2], k[3]]]
    }
}

/// How the quads that triangle faces cover are triangulated: quad face → `(diagonal,
/// which of its two triangles stay on the boundary)`.
type QuadHalves = std::collections::HashMap<u32, (u8, [bool; 2])>;

/// Among the boundary faces (`on_boundary`), a quad one or both of whose triangles —
/// along the diagonal of [`split_quad`], else along the other — are triangle boundary
/// faces of other cells is partly or wholly interior: those triangle faces leave the
/// boundary, and so does the quad when both halves are covered; a half-covered quad keeps
/// its other half (returned in the map, with the diagonal used). Faces are visited in
/// order and each triangle face pairs once, so the result is deterministic. Returns the
/// map and each covered quad with its covering triangle faces.
fn cancel_covered_quads(
    on_boundary: &mut [bool],
    face_nodes: &impl Fn(usize) -> ([u32; 4], usize),
) -> (QuadHalves, Vec<CoveredQuad>) {
    let key = |t: [u32; 3]| {
        let mut k = t;
        k.sort_unstable();
        k
    };
    let mut tris: std::collections::HashMap<[u32; 3], Vec<u32>> = std::collections::HashMap::new();
    let mut quads = Vec::new();
    for f in 0..on_boundary.len() {
        if !on_boundary[f] {
            continue;
        }
        let (k, n) = face_nodes(f);
        if n == 3 {
            tris.entry(key([k[0], k[1], k[2]])).or_default().push(f as u32);
        } else {
            quads.push(f);
        }
    }
    let mut halves = QuadHalves::new();
    let mut covered = Vec::new();
    if tris.is_empty() {
        return (halves, covered);
    }
    for q in quads {
        let (k, _) = face_nodes(q);
        for diag in [0u8, 1] {
            let split = quad_split(k, diag);
            let pick = |t: [u32; 3], on: &[bool], not: Option<u32>| {
                tris.get(&key(t)).and_then(|fs| fs.iter().copied().find(|&f| on[f as usize] && Some(f) != not))
            };
            let a = pick(split[0], on_boundary, None);
            let b = pick(split[1], on_boundary, a);
            if a.is_none() && b.is_none() {
                continue;
            }
            for f in [a, b].into_iter().flatten() {
                on_boundary[f as usize] = false;
            }
            if a.is_some() && b.is_some() {
                on_boundary[q] = false;
            } else {
                halves.insert(q as u32, (diag, [a.is_none(), b.is_none()]));
            }
            covered.push((q as u32, [a, b]));
            break;
        }
    }
    (halves, covered)
}

// ---------------------------------------------------------------------------------------
// Edge map
// ---------------------------------------------------------------------------------------

/// Edge → incident triangles of a triangle surface.
///
/// Edges are undirected `[lo, hi]` vertex pairs (`lo < hi`), numbered in lexicographic
/// order; each edge lists its triangles in ascending index with, for each, whether the
/// triangle uses it as `lo→hi` ("forward"). Triangles with a vertex index out of range
/// or a repeated vertex are left out (their [`EdgeMap::triangle_edges`] are
/// [`NO_EDGE`]). Deterministic; built in O(F) by bucketing half-edges on their smaller
/// vertex.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct EdgeMap {
    edges: Vec<[u32; 2]>,
    offsets: Vec<u32>,
    incident: Vec<u32>,
    forward: Vec<bool>,
    tri_edges: Vec<[u32; 3]>,
}

#[inline]
fn valid_triangle(t: &[u32; 3], nv: usize) -> bool {
    t.iter().all(|&v| (v as usize) < nv) && t[0] != t[1] && t[1] != t[2] && t[0] != t[2]
}

impl EdgeMap {
    /// The edge map of a surface.
    pub fn new(s: &TriSurface) -> EdgeMap {
        EdgeMap::from_triangles(s.num_vertices(), &s.triangles)
    }

    /// The edge map of `triangles` over `num_vertices` vertices.
    pub fn from_triangles(num_vertices: usize, triangles: &[[u32; 3]]) -> EdgeMap {
        let nv = num_vertices;
        let mut start = vec![0u32; nv + 1];
        for t in triangles.iter().filter(|t| valid_triangle(t, nv)) {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                start[a.min(b) as usize + 1] += 1;
            }
        }
        for i in 0..nv {
            start[i + 1] += start[i];
        }
        let nh = start[nv] as usize;
        // half-edge entry: (other vertex, triangle, local edge k, forward)
        let mut entries: Vec<(u32, u32, u8, bool)> = vec![(0, 0, 0, false); nh];
        let mut fill = start.clone();
        for (ti, t) in triangles.iter().enumerate() {
            if !valid_triangle(t, nv) {
                continue;
            }
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                let lo = a.min(b) as usize;
                entries[fill[lo] as usize] = (a.max(b), ti as u32, k as u8, a < b);
                fill[lo] += 1;
            }
        }
        drop(fill);
        let mut tri_edges = vec![[NO_EDGE; 3]; triangles.len()];
        let mut edges = Vec::with_capacity(nh / 2 + 1);
        let mut offsets = Vec::with_capacity(nh / 2 + 2);
        let mut incident = Vec::with_capacity(nh);
        let mut forward = Vec::with_capacity(nh);
        offsets.push(0u32);
        for v in 0..nv {
            let b = &mut entries[start[v] as usize..start[v + 1] as usize];
            b.sort_unstable();
            let mut i = 0;
            while i < b.len() {
                let hi = b[i].0;
                let e = edges.len() as u32;
                edges.push([v as u32, hi]);
                while i < b.len() && b[i].0 == hi {
                    let (_, t, k, fwd) = b[i];
                    incident.push(t);
                    forward.push(fwd);
                    tri_edges[t as usize][k as usize] = e;
                    i += 1;
                }
                offsets.push(incident.len() as u32);
            }
        }
        EdgeMap { edges, offsets, incident, forward, tri_edges }
    }

    /// Number of edges.
    pub fn num_edges(&self) -> usize {
        self.edges.len()
    }

    /// Number of triangles the map was built over (including left-out ones).
    pub fn num_triangles(&self) -> usize {
        self.tri_edges.len()
    }

    /// All edges, `[lo, hi]`, in lexicographic order.
    pub fn edges(&self) -> &[[u32; 2]] {
        &self.edges
    }

    /// Edge `e` as `[lo, hi]`.
    pub fn edge(&self, e: usize) -> [u32; 2] {
        self.edges[e]
    }

    /// Triangles incident to edge `e`, ascending.
    pub fn triangles(&self, e: usize) -> &[u32] {
        &self.incident[self.offsets[e] as usize..self.offsets[e + 1] as usize]
    }

    /// Parallel to [`EdgeMap::triangles`]: whether each triangle uses edge `e` as `lo→hi`.
    pub fn forward(&self, e: usize) -> &[bool] {
        &self.forward[self.offsets[e] as usize..self.offsets[e + 1] as usize]
    }

    /// Number of triangles on edge `e`.
    pub fn count(&self, e: usize) -> usize {
        (self.offsets[e + 1] - self.offsets[e]) as usize
    }

    /// `(uses lo→hi, uses hi→lo)` of edge `e`.
    pub fn directed_counts(&self, e: usize) -> (usize, usize) {
        let f = self.forward(e).iter().filter(|&&x| x).count();
        (f, self.count(e) - f)
    }

    /// The edge id of `{a, b}` (either order), if some triangle has it. O(log E).
    pub fn find(&self, a: u32, b: u32) -> Option<usize> {
        self.edges.binary_search(&[a.min(b), a.max(b)]).ok()
    }

    /// Edge ids of triangle `t`'s edges `v0v1`, `v1v2`, `v2v0` ([`NO_EDGE`] for a
    /// triangle that was left out).
    pub fn triangle_edges(&self, t: usize) -> [u32; 3] {
        self.tri_edges[t]
    }

    /// Components of triangles connected through shared edges (any number of triangles
    /// per edge): `(count, component per triangle)`, numbered in order of their first
    /// triangle. A left-out triangle is a component of its own.
    pub fn connected_components(&self) -> (usize, Vec<u32>) {
        let n = self.num_triangles();
        let mut label = vec![u32::MAX; n];
        let mut count = 0u32;
        let mut stack = Vec::new();
        for seed in 0..n {
            if label[seed] != u32::MAX {
                continue;
            }
            label[seed] = count;
            stack.push(seed as u32);
            while let Some(t) = stack.pop() {
                for &e in &self.tri_edges[t as usize] {
                    if e == NO_EDGE {
                        continue;
                    }
                    for &u in self.triangles(e as usize) {
                        if label[u as usize] == u32::MAX {
                            label[u as usize] = count;
                            stack.push(u);
                        }
                    }
                }
            }
            count += 1;
        }
        (count as usize, label)
    }
}

// ---------------------------------------------------------------------------------------
// Surface checks
// ---------------------------------------------------------------------------------------

/// An offending edge in a [`SurfaceReport`]: its vertices and the triangles that carry it.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EdgeIssue {
    /// The edge's vertex indices, smaller first.
    pub vertices: [u32; 2],
    /// Triangles on the edge, ascending.
    pub triangles: Vec<u32>,
}

/// Topological checks of a triangle surface (see the [module docs](self) for the
/// definitions). Lists hold the first [`REPORT_LIMIT`] offenders in index order; the
/// `num_*` fields count all of them.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SurfaceReport {
    /// Number of vertices (including unused ones).
    pub num_vertices: usize,
    /// Number of triangles.
    pub num_triangles: usize,
    /// Number of distinct edges.
    pub num_edges: usize,
    /// Components connected through shared edges.
    pub num_components: usize,
    /// Vertices used by no triangle.
    pub unused_vertices: usize,
    /// Total surface area (mm²).
    pub area: f64,
    /// Signed enclosed volume (mm³), see [`enclosed_volume`].
    pub enclosed_volume: f64,
    /// `(triangles per edge, number of such edges)`, ascending.
    pub edge_counts: Vec<(usize, usize)>,
    /// Every edge has an even number of triangles.
    pub closed: bool,
    /// Every edge's directed uses balance (up to one on an odd edge).
    pub oriented: bool,
    /// Every edge has exactly two triangles.
    pub edge_manifold: bool,
    /// The triangles around every vertex form one fan.
    pub vertex_manifold: bool,
    /// Triangles with a vertex index out of range or a repeated vertex (not in any check).
    pub num_invalid_triangles: usize,
    /// The first of them.
    pub invalid_triangles: Vec<u32>,
    /// Edges with an odd number of triangles (open edges: 1 triangle, or 3, ...).
    pub num_open_edges: usize,
    /// The first of them.
    pub open_edges: Vec<EdgeIssue>,
    /// Edges with more than two triangles.
    pub num_non_manifold_edges: usize,
    /// The first of them.
    pub non_manifold_edges: Vec<EdgeIssue>,
    /// Edges whose directed uses do not balance.
    pub num_misoriented_edges: usize,
    /// The first of them.
    pub misoriented_edges: Vec<EdgeIssue>,
    /// Vertices whose triangles form more than one fan.
    pub num_non_manifold_vertices: usize,
    /// The first of them.
    pub non_manifold_vertices: Vec<u32>,
}

impl SurfaceReport {
    /// Acceptable as a PLC boundary for TetGen: non-empty, every triangle valid, closed
    /// and consistently oriented. May be non-manifold (leaflets meeting the wall along a
    /// line of shared nodes). Self-intersection is a separate check
    /// ([`crate::intersect::self_intersections`]).
    pub fn is_closed_oriented(&self) -> bool {
        self.num_triangles > 0 && self.num_invalid_triangles == 0 && self.closed && self.oriented
    }

    /// A closed, consistently oriented 2-manifold: [`SurfaceReport::is_closed_oriented`]
    /// and edge- and vertex-manifold (what generated surfaces must be).
    pub fn is_closed_manifold(&self) -> bool {
        self.is_closed_oriented() && self.edge_manifold && self.vertex_manifold
    }
}

fn yes_no(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

fn fmt_edges(f: &mut fmt::Formatter<'_>, what: &str, total: usize, list: &[EdgeIssue]) -> fmt::Result {
    if total == 0 {
        return Ok(());
    }
    write!(f, "\n  {what} ({} of {total} shown, as vertex-vertex (triangles), 0-based):", list.len())?;
    for e in list {
        write!(f, " {}-{} (triangles {:?})", e.vertices[0], e.vertices[1], e.triangles)?;
    }
    Ok(())
}

impl fmt::Display for SurfaceReport {
    /// A few lines for `calcmesh inspect`: sizes, edge histogram, the four checks and the
    /// first offenders (vertex and triangle indices, 0-based).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} triangles, {} vertices ({} unused), {} edges, {} component(s); area {:.6} mm², enclosed volume {:.6} mm³",
            self.num_triangles,
            self.num_vertices,
            self.unused_vertices,
            self.num_edges,
            self.num_components,
            self.area,
            self.enclosed_volume
        )?;
        write!(f, "\nedges by number of triangles:")?;
        if self.edge_counts.is_empty() {
            write!(f, " none")?;
        }
        for (k, n) in &self.edge_counts {
            write!(f, " {k}: {n};")?;
        }
        if self.num_triangles == 0 {
            // no verdict on nothing: "closed: yes" of an empty surface reads as a contradiction
            return write!(f, "\nempty: no triangles");
        }
        write!(
            f,
            "\nclosed: {}, oriented: {}, edge-manifold: {}, vertex-manifold: {} => {}",
            yes_no(self.closed),
            yes_no(self.oriented),
            yes_no(self.edge_manifold),
            yes_no(self.vertex_manifold),
            if self.is_closed_manifold() {
                "closed oriented 2-manifold"
            } else if self.is_closed_oriented() {
                "closed and oriented, not manifold (acceptable as a PLC)"
            } else {
                "NOT closed and oriented"
            }
        )?;
        if self.num_invalid_triangles > 0 {
            write!(
                f,
                "\n  invalid triangles, index out of range or repeated ({} of {} shown): {:?}",
                self.invalid_triangles.len(),
                self.num_invalid_triangles,
                self.invalid_triangles
            )?;
        }
        fmt_edges(f, "open edges", self.num_open_edges, &self.open_edges)?;
        fmt_edges(f, "inconsistently oriented edges", self.num_misoriented_edges, &self.misoriented_edges)?;
        fmt_edges(f, "edges with more than 2 triangles", self.num_non_manifold_edges, &self.non_manifold_edges)?;
        if self.num_non_manifold_vertices > 0 {
            write!(
                f,
                "\n  non-manifold vertices ({} of {} shown): {:?}",
                self.non_manifold_vertices.len(),
                self.num_non_manifold_vertices,
                self.non_manifold_vertices
            )?;
        }
        Ok(())
    }
}

/// Checks a surface: edge histogram, closed, oriented, edge- and vertex-manifold, with
/// the first offenders of each kind (see the [module docs](self)). Never panics, whatever
/// the indices. O(F).
pub fn check_surface(s: &TriSurface) -> SurfaceReport {
    let nv = s.num_vertices();
    let em = EdgeMap::new(s);
    let mut invalid = Vec::new();
    let mut num_invalid = 0;
    for (t, tri) in s.triangles.iter().enumerate() {
        if !valid_triangle(tri, nv) {
            num_invalid += 1;
            if invalid.len() < REPORT_LIMIT {
                invalid.push(t as u32);
            }
        }
    }
    let issue = |e: usize| EdgeIssue { vertices: em.edge(e), triangles: em.triangles(e).to_vec() };
    let mut hist: std::collections::BTreeMap<usize, usize> = Default::default();
    let (mut open, mut n_open) = (Vec::new(), 0);
    let (mut nonman, mut n_nonman) = (Vec::new(), 0);
    let (mut misor, mut n_misor) = (Vec::new(), 0);
    for e in 0..em.num_edges() {
        let n = em.count(e);
        *hist.entry(n).or_default() += 1;
        let (p, m) = em.directed_counts(e);
        if n % 2 == 1 {
            n_open += 1;
            if open.len() < REPORT_LIMIT {
                open.push(issue(e));
            }
        }
        if n > 2 {
            n_nonman += 1;
            if nonman.len() < REPORT_LIMIT {
                nonman.push(issue(e));
            }
        }
        if p.abs_diff(m) > n % 2 {
            n_misor += 1;
            if misor.len() < REPORT_LIMIT {
                misor.push(issue(e));
            }
        }
    }
    let edge_manifold = hist.keys().all(|&k| k == 2);
    let (bad_vertices, unused) = vertex_fans(s);
    let num_components = em.connected_components().0;
    SurfaceReport {
        num_vertices: nv,
        num_triangles: s.num_triangles(),
        num_edges: em.num_edges(),
        num_components,
        unused_vertices: unused,
        area: area(s),
        enclosed_volume: enclosed_volume(s),
        edge_counts: hist.into_iter().collect(),
        closed: n_open == 0,
        oriented: n_misor == 0,
        edge_manifold,
        vertex_manifold: bad_vertices.is_empty(),
        num_invalid_triangles: num_invalid,
        invalid_triangles: invalid,
        num_open_edges: n_open,
        open_edges: open,
        num_non_manifold_edges: n_nonman,
        non_manifold_edges: nonman,
        num_misoriented_edges: n_misor,
        misoriented_edges: misor,
        num_non_manifold_vertices: bad_vertices.len(),
        non_manifold_vertices: bad_vertices.into_iter().take(REPORT_LIMIT).collect(),
    }
}

/// Vertex → triangles (CSR) over the valid triangles.
fn vertex_triangles(s: &TriSurface) -> (Vec<u32>, Vec<u32>) {
    let nv = s.num_vertices();
    let mut start = vec![0u32; nv + 1];
    for t in s.triangles.iter().filter(|t| valid_triangle(t, nv)) {
        for &v in t {
            start[v as usize + 1] += 1;
        }
    }
    for i in 0..nv {
        start[i + 1] += start[i];
    }
    let mut list = vec![0u32; start[nv] as usize];
    let mut fill = start.clone();
    for (ti, t) in s.triangles.iter().enumerate() {
        if valid_triangle(t, nv) {
            for &v in t {
                list[fill[v as usize] as usize] = ti as u32;
                fill[v as usize] += 1;
            }
        }
    }
    (start, list)
}

/// `(vertices whose triangles form more than one fan, ascending; number of unused vertices)`.
fn vertex_fans(s: &TriSurface) -> (Vec<u32>, usize) {
    let nv = s.num_vertices();
    let (start, list) = vertex_triangles(s);
    let unused = (0..nv).filter(|&v| start[v] == start[v + 1]).count();
    // the fan at v is connected iff its link graph (one edge w1-w2 per triangle
    // (v, w1, w2)) is connected; a small union-find over the link vertices
    type Buffers = (Vec<u32>, Vec<(u32, u32)>, UnionFind);
    let non_manifold = |(verts, links, parent): &mut Buffers, v: usize| -> bool {
        let tris = &list[start[v] as usize..start[v + 1] as usize];
        if tris.len() <= 1 {
            return false;
        }
        verts.clear();
        links.clear();
        for &t in tris {
            let tri = s.triangles[t as usize];
            let k = tri.iter().position(|&x| x as usize == v).unwrap();
            let (w1, w2) = (tri[(k + 1) % 3], tri[(k + 2) % 3]);
            verts.push(w1);
            verts.push(w2);
            links.push((w1, w2));
        }
        verts.sort_unstable();
        verts.dedup();
        parent.reset(verts.len());
        let mut comps = verts.len();
        for &(w1, w2) in links.iter() {
            let i1 = verts.binary_search(&w1).unwrap() as u32;
            let i2 = verts.binary_search(&w2).unwrap() as u32;
            let (a, b) = (parent.find(i1), parent.find(i2));
            if a != b {
                parent.link(a, b);
                comps -= 1;
            }
        }
        comps > 1
    };
    let flags: Vec<bool> = (0..nv)
        .into_par_iter()
        .with_min_len(1 << 12)
        .map_init(|| (Vec::new(), Vec::new(), UnionFind::new(0)), non_manifold)
        .collect();
    let bad: Vec<u32> = (0..nv as u32).filter(|&v| flags[v as usize]).collect();
    (bad, unused)
}

// ---------------------------------------------------------------------------------------
// Components and orientation
// ---------------------------------------------------------------------------------------

/// Components of triangles connected through shared edges: `(count, component per
/// triangle)`, numbered in order of their first triangle. Triangles meeting only at a
/// vertex are in different components; see [`vertex_components`] for that. O(F).
pub fn connected_components(s: &TriSurface) -> (usize, Vec<u32>) {
    EdgeMap::new(s).connected_components()
}

/// Components of triangles connected through shared vertices: `(count, component per
/// triangle)`, numbered in order of their first triangle. A triangle with an
/// out-of-range index is a component of its own. O(F α(V)).
pub fn vertex_components(s: &TriSurface) -> (usize, Vec<u32>) {
    let nv = s.num_vertices();
    let mut parent = UnionFind::new(nv);
    let in_range = |t: &[u32; 3]| t.iter().all(|&v| (v as usize) < nv);
    for t in s.triangles.iter().filter(|t| in_range(t)) {
        for k in 1..3 {
            parent.union_min(t[0], t[k]);
        }
    }
    let mut comp_of_root = vec![u32::MAX; nv];
    let mut count = 0u32;
    let labels = s
        .triangles
        .iter()
        .map(|t| {
            if !in_range(t) {
                count += 1;
                return count - 1;
            }
            let r = parent.find(t[0]) as usize;
            if comp_of_root[r] == u32::MAX {
                comp_of_root[r] = count;
                count += 1;
            }
            comp_of_root[r]
        })
        .collect();
    (count as usize, labels)
}

/// Orients an edge-manifold surface consistently and makes each closed component face
/// outward; returns the number of triangles flipped (vertex order `[a, b, c]` →
/// `[a, c, b]`; provenance stays valid).
///
/// Within each edge-connected component the first triangle's orientation is propagated
/// breadth-first across the two-triangle edges; then a closed component (no open edge)
/// with negative [`enclosed_volume`] is flipped entirely. Open components keep the
/// orientation of their first triangle. Deterministic. O(F).
///
/// Errors: [`MeshError::BadTriangle`] / [`MeshError::NonFiniteNode`] from
/// [`TriSurface::validate`], [`MeshError::NonManifoldEdge`] for an edge with more than
/// two triangles (the surface is left unchanged), [`MeshError::NonOrientable`] for a
/// Möbius-like component (unchanged too).
pub fn orient_consistently(s: &mut TriSurface) -> Result<usize, MeshError> {
    s.validate()?;
    let em = EdgeMap::new(s);
    if let Some(e) = (0..em.num_edges()).find(|&e| em.count(e) > 2) {
        return Err(MeshError::NonManifoldEdge { edge: em.edge(e), triangles: em.triangles(e).to_vec() });
    }
    let n = s.num_triangles();
    let mut flip = vec![false; n];
    let mut label = vec![u32::MAX; n];
    let mut queue = std::collections::VecDeque::new();
    let mut seeds = Vec::new();
    for seed in 0..n {
        if label[seed] != u32::MAX {
            continue;
        }
        let comp = seeds.len() as u32;
        seeds.push(seed);
        label[seed] = comp;
        queue.push_back(seed);
        while let Some(t) = queue.pop_front() {
            for &e in &em.triangle_edges(t) {
                let e = e as usize;
                let tris = em.triangles(e);
                if tris.len() != 2 {
                    continue;
                }
                let fwd = em.forward(e);
                let (i, j) = if tris[0] as usize == t { (0, 1) } else { (1, 0) };
                let u = tris[j] as usize;
                let dir_t = fwd[i] ^ flip[t];
                if label[u] == u32::MAX {
                    // u must use the edge in the opposite direction
                    flip[u] = fwd[j] == dir_t;
                    label[u] = comp;
                    queue.push_back(u);
                } else if fwd[j] ^ flip[u] == dir_t {
                    return Err(MeshError::NonOrientable { edge: em.edge(e), triangles: [tris[0], tris[1]] });
                }
            }
        }
    }
    // closed components face outward
    let nc = seeds.len();
    let mut closed = vec![true; nc];
    let mut volume = vec![0.0f64; nc];
    let mut origin = vec![None::<[f64; 3]>; nc];
    for t in 0..n {
        let c = label[t] as usize;
        if em.triangle_edges(t).iter().any(|&e| em.count(e as usize) != 2) {
            closed[c] = false;
        }
        let [a, mut b, mut cc] = s.corners(t);
        if flip[t] {
            std::mem::swap(&mut b, &mut cc);
        }
        let o = *origin[c].get_or_insert(a);
        volume[c] += dot(sub(a, o), cross(sub(b, o), sub(cc, o)));
    }
    let mut flipped = 0;
    for t in 0..n {
        let c = label[t] as usize;
        if closed[c] && volume[c] < 0.0 {
            flip[t] = !flip[t];
        }
        if flip[t] {
            s.triangles[t].swap(1, 2);
            flipped += 1;
        }
    }
    Ok(flipped)
}

// ---------------------------------------------------------------------------------------
// Measures
// ---------------------------------------------------------------------------------------

/// Centre of the bounding box of the vertices (origin when empty).
fn reference_point(s: &TriSurface) -> [f64; 3] {
    match s.bounding_box() {
        Some((lo, hi)) => [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])],
        None => [0.0; 3],
    }
}

/// Signed volume enclosed by the surface (mm³) by the divergence theorem: positive for
/// a closed surface with outward normals. Computed relative to the centre of the
/// vertices' bounding box (for precision); for an open surface the value is that of the
/// cone from this centre. Invalid triangles are skipped.
pub fn enclosed_volume(s: &TriSurface) -> f64 {
    let o = reference_point(s);
    let nv = s.num_vertices();
    s.triangles
        .iter()
        .filter(|t| valid_triangle(t, nv))
        .map(|t| {
            let [a, b, c] = t.map(|v| sub(s.vertices[v as usize], o));
            dot(a, cross(b, c))
        })
        .sum::<f64>()
        / 6.0
}

/// Total area (mm²) of the valid triangles.
pub fn area(s: &TriSurface) -> f64 {
    let nv = s.num_vertices();
    s.triangles
        .iter()
        .filter(|t| valid_triangle(t, nv))
        .map(|t| {
            let [a, b, c] = t.map(|v| s.vertices[v as usize]);
            0.5 * norm(cross(sub(b, a), sub(c, a)))
        })
        .sum()
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let l = norm(v);
    if l > 0.0 && l.is_finite() {
        v.map(|x| x / l)
    } else {
        [0.0; 3]
    }
}

/// Unit normal of each triangle by the right-hand rule (zero for a degenerate or invalid
/// triangle).
pub fn face_normals(s: &TriSurface) -> Vec<[f64; 3]> {
    let nv = s.num_vertices();
    s.triangles
        .iter()
        .map(|t| {
            if !valid_triangle(t, nv) {
                return [0.0; 3];
            }
            let [a, b, c] = t.map(|v| s.vertices[v as usize]);
            unit(cross(sub(b, a), sub(c, a)))
        })
        .collect()
}

/// Area-weighted unit normal of each vertex (zero for an unused vertex or where the
/// weighted sum vanishes).
pub fn vertex_normals(s: &TriSurface) -> Vec<[f64; 3]> {
    let nv = s.num_vertices();
    let mut acc = vec![[0.0f64; 3]; nv];
    for t in s.triangles.iter().filter(|t| valid_triangle(t, nv)) {
        let [a, b, c] = t.map(|v| s.vertices[v as usize]);
        let n = cross(sub(b, a), sub(c, a)); // 2 × area × unit normal
        for &v in t {
            for k in 0..3 {
                acc[v as usize][k] += n[k];
            }
        }
    }
    acc.into_iter().map(unit).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra() -> TriSurface {
        TriSurface::new(
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]],
        )
    }

    #[test]
    fn tetra_is_a_closed_manifold_with_positive_volume() {
        let s = tetra();
        let r = check_surface(&s);
        assert!(r.is_closed_manifold(), "{r}");
        assert_eq!(r.num_edges, 6);
        assert_eq!(r.edge_counts, vec![(2, 6)]);
        assert!((enclosed_volume(&s) - 1.0 / 6.0).abs() < 1e-15);
    }

    #[test]
    fn edge_map_lists_sorted_edges_and_directions() {
        let em = EdgeMap::new(&tetra());
        assert_eq!(em.edges(), &[[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]);
        let e = em.find(2, 1).unwrap();
        assert_eq!(em.edge(e), [1, 2]);
        assert_eq!(em.triangles(e), &[0, 2]);
        // triangle 0 = [0,2,1] uses 2->1 (backward); triangle 2 = [1,2,3] uses 1->2
        assert_eq!(em.forward(e), &[false, true]);
        assert_eq!(em.directed_counts(e), (1, 1));
        assert_eq!(em.triangle_edges(2), [e as u32, em.find(2, 3).unwrap() as u32, em.find(3, 1).unwrap() as u32]);
        assert_eq!(em.find(0, 0), None);
    }

    #[test]
    fn invalid_triangles_are_reported_not_panicked_on() {
        let mut s = tetra();
        s.triangles.push([0, 0, 1]);
        s.triangles.push([0, 1, 99]);
        let r = check_surface(&s);
        assert_eq!(r.invalid_triangles, vec![4, 5]);
        assert!(r.closed && r.oriented);
        assert!(!r.is_closed_oriented());
        assert!(r.to_string().contains("invalid triangles"));
        let (n, _) = vertex_components(&s);
        assert_eq!(n, 2);
    }

    #[test]
    fn bow_tie_vertex_is_not_vertex_manifold() {
        // two tetrahedra sharing only vertex 0
        let mut s = tetra();
        let off = s.vertices.len() as u32;
        s.vertices.extend([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]);
        let map = |v: u32| if v == 0 { 0 } else { v - 1 + off };
        let second: Vec<[u32; 3]> = tetra().triangles.iter().map(|t| [map(t[0]), map(t[2]), map(t[1])]).collect();
        s.triangles.extend(second);
        let r = check_surface(&s);
        assert!(r.closed && r.oriented && r.edge_manifold);
        assert!(!r.vertex_manifold);
        assert_eq!(r.non_manifold_vertices, vec![0]);
        assert_eq!(r.num_components, 2);
        assert_eq!(vertex_components(&s).0, 1);
    }

    #[test]
    fn orient_refuses_a_non_manifold_edge() {
        let mut s = TriSurface::new(
            vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]],
            vec![[0, 1, 2], [1, 0, 3], [0, 1, 4]],
        );
        let before = s.clone();
        let err = orient_consistently(&mut s).unwrap_err();
        assert_eq!(err, MeshError::NonManifoldEdge { edge: [0, 1], triangles: vec![0, 1, 2] });
        assert_eq!(s, before);
    }

    #[test]
    fn orient_refuses_a_moebius_strip() {
        // a strip of 6 quads, 12 triangles, glued with a half twist
        let n = 6;
        let mut v = Vec::new();
        for i in 0..n {
            let a = std::f64::consts::PI * 2.0 * i as f64 / n as f64;
            let h = a / 2.0;
            let (r, w) = (3.0, 1.0);
            for s in [-1.0, 1.0] {
                let rr = r + s * w * h.cos();
                v.push([rr * a.cos(), rr * a.sin(), s * w * h.sin()]);
            }
        }
        let mut t = Vec::new();
        for i in 0..n as u32 {
            let (a, b) = (2 * i, 2 * i + 1);
            let (c, d) = if i + 1 == n as u32 { (1, 0) } else { (2 * i + 2, 2 * i + 3) };
            t.push([a, c, b]);
            t.push([b, c, d]);
        }
        let mut s = TriSurface::new(v, t);
        assert!(matches!(orient_consistently(&mut s), Err(MeshError::NonOrientable { .. })));
    }

    #[test]
    fn normals_of_the_tetra() {
        let s = tetra();
        let n = face_normals(&s);
        assert_eq!(n[0], [0.0, 0.0, -1.0]);
        let vn = vertex_normals(&s);
        let d = 1.0 / 3f64.sqrt();
        for k in 0..3 {
            assert!((vn[0][k] + d).abs() < 1e-12);
        }
        assert!((area(&s) - (1.5 + 3f64.sqrt() / 2.0)).abs() < 1e-12);
    }
}
