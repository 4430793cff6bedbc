//! VTK XML unstructured grids (`.vtu`): reader and writer.
//!
//! # What is read
//!
//! `<VTKFile type="UnstructuredGrid">` with one or more `<Piece>`s (pieces are
//! concatenated), `byte_order` little- or big-endian, `header_type` `UInt32` (the default)
//! or `UInt64`, and every `DataArray` encoding that VTK, ParaView and meshio write:
//! `format="ascii"`; `format="binary"` (inline base64, header and data encoded together or
//! separately); `format="appended"` with `<AppendedData encoding="raw">` or `"base64"`; each
//! of the binary forms with or without `compressor="vtkZLibDataCompressor"`. LZ4 and LZMA
//! compressors are refused with a message that says to re-save with zlib or none.
//!
//! Cells: VTK types 10 tetra, 12 hexahedron, 13 wedge, 14 pyramid, 5 triangle, 9 quad. Any
//! other type is an error naming the cell index and the VTK type.
//!
//! Every size the file claims is checked against the read's memory budget
//! ([`crate::limits`]) before anything is allocated for it: the number of XML tags, each
//! piece's `NumberOfPoints` and `NumberOfCells` (32 and 17 bytes each), the connectivity
//! its offsets imply, and the size every zlib header announces, which must also be exactly
//! what the array needs. A zlib block is inflated into the room its header announced and
//! no further.
//!
//! # Wedge node order
//!
//! calcmesh writes a wedge (type 13) in its own node order, Abaqus's and Gmsh's: the first
//! triangle `0,1,2`, by the right-hand rule, points to the second, `3,4,5`. This is the
//! order VTK documents since VTK 9.7 (merge request vtk/vtk!12988 made `vtkWedge`'s faces,
//! volume and triangulation agree with its parametric coordinates, where point 3 lies above
//! point 0). VTK up to 9.6 — so ParaView up to 6.0, e.g. ParaView 5.11 on VTK 9.2 — and
//! meshio 5.3.5 use the mirror order `[0,2,1,3,5,4]`, and neither the XML nor the legacy
//! format says which order a file is in (VTK 9.7 still writes `version="0.1"` / `5.1`).
//! So in those older tools the wedges calcmesh writes show a *negative* volume (ParaView's
//! "Cell Size" −0.5 for a unit wedge; the `vtkCellValidator` of VTK 9.2.6 and 9.6.0
//! flags "faces oriented incorrectly") although they are correct, and meshio gives their nodes in the
//! mirror of the Abaqus order: converting a calcmesh `.vtu` to `.inp` or `.msh` with
//! meshio inverts the wedges (convert with calcmesh). Tetrahedra, hexahedra and pyramids
//! are the same in every VTK. `tests/fixtures/meshes/make_mesh_fixtures_vtk.py --check`
//! measures all this with VTK's `vtkCellSizeFilter`, `vtkMeshQuality` and
//! `vtkCellValidator` (pip VTK 9.2.6, 9.6.0 and 9.7.2) and records what VTK 9.7.2 saw.
//!
//! The readers take both orders, deciding for the whole file by the sign of the wedges'
//! volumes (`wedge_volume`, the sum of the tetrahedra `0123`, `1234`, `2345` in
//! calcmesh's order): when more wedges have a negative than a positive volume as they
//! stand, the file is in the old order and every wedge is permuted `[0,2,1,3,5,4]`. The
//! choice is per file, not per wedge, so that a wedge inverted in a file is read as
//! inverted (and reported by validation) instead of being silently flipped; a file mixing
//! both orders gets a warning naming how many wedges are in the minority order.
//!
//! # Data scheme (shared with the legacy `.vtk` format in [`crate::vtk`])
//!
//! | array | where | type | meaning |
//! |---|---|---|---|
//! | `node_id` | point data | Int64 | the node id of each point |
//! | `nset:NAME` | point data | UInt8 | 1 where the point is in node set `NAME`, one array per set |
//! | `element_id` | cell data | Int64 | the element id of each cell |
//! | `part` | cell data | Int32 | the part index of each cell (index into the part names) |
//! | `elset:NAME` | cell data | UInt8 | 1 where the cell is in element set `NAME`, one array per set |
//! | `part:NAME` | field data | Int32, one value | the index that `part` uses for the part called `NAME` |
//! | `surface:NAME` | field data | Int64, 2 components | surface `NAME`, one `(element id, face)` tuple per face |
//!
//! Every array is a plain numeric array, so ParaView can colour or threshold by any of them
//! and meshio reads them all (meshio cannot read String arrays, hence the names in the
//! array names). Sets are stored as membership flags: a set read back lists its members in
//! increasing index order, once each (the order inside a set and repeated members are not
//! kept). Sets in a mesh that calcmesh reads are always in that form already when they come
//! from `.vtu`, `.vtk` or `.msh`.
//!
//! Face surfaces ([`calcmesh_mesh::mesh::FaceSet`], Abaqus's element-based `*SURFACE`) are
//! kept exactly, order and repeats included: the face index is the local face of
//! [`CellKind::faces`], which numbers faces as Abaqus does (`S1` is face 0; see
//! [`crate::inp`]) and not as VTK's `GetFace`; faces name their cell by element id, so a
//! surface survives tools that reorder cells as long as they keep `element_id`.
//!
//! Files written by other tools need none of these arrays: node ids then default to
//! `1..=N` and element ids to `1..=C` (`GlobalNodeId` / `GlobalElementId` are used when
//! present). The part of each cell comes from the first of these cell arrays that is present:
//! `part`, `gmsh:physical` (meshio from Gmsh), `CellEntityIds` (VTK/ParaView, dolfinx),
//! `MaterialIds`, `medit:ref`. The parts are named by the `part:NAME` field arrays when they
//! name every index used, else `PART_<value>` (parts in increasing value order). A file with
//! none of them has one part, `default`.
//!
//! # What is written
//!
//! One `<Piece>`, `header_type="UInt64"`, `compressor="vtkZLibDataCompressor"`, `Int64`
//! connectivity and offsets, `UInt8` types, `Float64` points, and every array in
//! `<AppendedData encoding="base64">`, as VTK itself writes it: each array cut in blocks of
//! 32 KiB, each block its own zlib stream (level 1), the header (block count, block size,
//! size of the last partial block, compressed size of each block) and the blocks
//! base64-encoded separately. Blocks are compressed in parallel; the bytes do not depend on
//! the number of threads. An array without values (a surface without faces) is written
//! inline as ASCII text holding one space, because meshio 5.3.5 cannot read an empty
//! compressed array.
//!
//! Why not raw appended data, which is faster to write and read: meshio 5.3.5 mis-reads it
//! (`buffer size must be a multiple of element size` and worse on 63 of the 590 small
//! meshes of the fixture script's sweep, among them an 11-node, 3-cell one), while VTK,
//! ParaView and meshio all read base64 zlib. It is also smaller: the demo's calcified mesh
//! takes 0.80 MB instead of 2.11 MB.

use crate::limits::Limits;
use crate::{atomic, IoError};
use calcmesh_mesh::mesh::FaceSet;
use calcmesh_mesh::{CellKind, NamedSet, VolumeMesh};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{self, Read, Write};
use std::path::Path;

// ---------------------------------------------------------------------------------------
// The data scheme shared by the XML and legacy formats.
// ---------------------------------------------------------------------------------------

/// Point-data array with the node id of each point (Int64).
pub const NODE_ID_ARRAY: &str = "node_id";
/// Cell-data array with the element id of each cell (Int64).
pub const ELEMENT_ID_ARRAY: &str = "element_id";
/// Cell-data array with the part index of each cell (Int32).
pub const PART_ARRAY: &str = "part";
/// Prefix of the per-element-set UInt8 cell-data flag arrays.
pub const ELSET_PREFIX: &str = "elset:";
/// Prefix of the per-node-set UInt8 point-data flag arrays.
pub const NSET_PREFIX: &str = "nset:";
/// Prefix of the field-data arrays that name the parts (one Int32 value: the part index).
pub const PART_NAME_PREFIX: &str = "part:";
/// Prefix of the field-data arrays that hold the face surfaces: Int64, 2 components,
/// one `(element id, local face index into CellKind::faces)` tuple per face.
pub const SURFACE_PREFIX: &str = "surface:";
/// Cell-data arrays of other tools read as part labels, in order of preference.
pub const FOREIGN_PART_ARRAYS: [&str; 4] = ["gmsh:physical", "CellEntityIds", "MaterialIds", "medit:ref"];
/// Name of the single part of a file that has no part information.
pub const DEFAULT_PART: &str = "default";

/// VTK cell type numbers of the kinds calcmesh knows.
pub(crate) fn vtk_cell_type(kind: CellKind) -> u8 {
    match kind {
        CellKind::Tri3 => 5,
        CellKind::Quad4 => 9,
        CellKind::Tet4 => 10,
        CellKind::Hex8 => 12,
        CellKind::Wedge6 => 13,
        CellKind::Pyramid5 => 14,
    }
}

/// The calcmesh kind of a VTK cell type, `None` when unsupported.
pub(crate) fn kind_of_vtk_type(t: i64) -> Option<CellKind> {
    Some(match t {
        5 => CellKind::Tri3,
        9 => CellKind::Quad4,
        10 => CellKind::Tet4,
        12 => CellKind::Hex8,
        13 => CellKind::Wedge6,
        14 => CellKind::Pyramid5,
        _ => return None,
    })
}

/// A readable name of a VTK cell type, for messages.
pub(crate) fn vtk_type_name(t: i64) -> &'static str {
    match t {
        1 => "VTK_VERTEX",
        2 => "VTK_POLY_VERTEX",
        3 => "VTK_LINE",
        4 => "VTK_POLY_LINE",
        5 => "VTK_TRIANGLE",
        6 => "VTK_TRIANGLE_STRIP",
        7 => "VTK_POLYGON",
        8 => "VTK_PIXEL",
        9 => "VTK_QUAD",
        10 => "VTK_TETRA",
        11 => "VTK_VOXEL",
        12 => "VTK_HEXAHEDRON",
        13 => "VTK_WEDGE",
        14 => "VTK_PYRAMID",
        21 => "VTK_QUADRATIC_EDGE",
        22 => "VTK_QUADRATIC_TRIANGLE",
        23 => "VTK_QUADRATIC_QUAD",
        24 => "VTK_QUADRATIC_TETRA",
        25 => "VTK_QUADRATIC_HEXAHEDRON",
        26 => "VTK_QUADRATIC_WEDGE",
        27 => "VTK_QUADRATIC_PYRAMID",
        42 => "VTK_POLYHEDRON",
        _ => "an unknown VTK cell type",
    }
}

/// The wedge node order of VTK ≤ 9.6 ↔ calcmesh's (Abaqus/Gmsh, and VTK ≥ 9.7) order;
/// an involution. Used only to read files in the old order (see the module docs).
pub(crate) const WEDGE_PERMUTATION: [usize; 6] = [0, 2, 1, 3, 5, 4];

/// True for the cell-data arrays the readers use.
pub(crate) fn wanted_cell_array(name: &str) -> bool {
    name == ELEMENT_ID_ARRAY
        || name == "GlobalElementId"
        || name == PART_ARRAY
        || FOREIGN_PART_ARRAYS.contains(&name)
        || name.starts_with(ELSET_PREFIX)
}

/// True for the point-data arrays the readers use.
pub(crate) fn wanted_point_array(name: &str) -> bool {
    name == NODE_ID_ARRAY || name == "GlobalNodeId" || name.starts_with(NSET_PREFIX)
}

/// True for the field-data arrays the readers use.
pub(crate) fn wanted_field_array(name: &str) -> bool {
    name.starts_with(PART_NAME_PREFIX) || name.starts_with(SURFACE_PREFIX)
}

/// An unstructured grid as found in a VTK file, before the calcmesh scheme is applied.
/// Connectivity is in VTK node order, already checked against the number of points.
#[derive(Default)]
pub(crate) struct RawGrid {
    pub points: Vec<[f64; 3]>,
    pub types: Vec<u8>,
    /// CSR offsets with a leading 0 (`types.len() + 1` entries).
    pub offsets: Vec<u32>,
    pub connectivity: Vec<u32>,
    /// Wanted single-component point arrays, in file order.
    pub point_arrays: Vec<(String, Vec<i64>)>,
    /// Wanted single-component cell arrays, in file order.
    pub cell_arrays: Vec<(String, Vec<i64>)>,
    /// Wanted field arrays other than surfaces (all their values), in file order.
    pub field_arrays: Vec<(String, Vec<i64>)>,
    /// `surface:NAME` field arrays: `(element id, face)` pairs, flattened, in file order.
    pub surface_arrays: Vec<(String, Vec<i64>)>,
}

/// Checks a VTK connectivity index, naming the cell when it is out of range.
/// `ends` are the cells' end offsets (VTK XML style) or CSR offsets with a leading 0.
pub(crate) fn check_point_index(
    path: &Path,
    line: Option<usize>,
    where_: &str,
    value: i64,
    k: usize,
    num_points: usize,
    csr_offsets: &[u32],
    types: &[u8],
) -> Result<u32, IoError> {
    if value >= 0 && (value as u64) < num_points as u64 {
        return Ok(value as u32);
    }
    // cell c holds positions csr_offsets[c]..csr_offsets[c+1]
    let c = csr_offsets.partition_point(|&o| o as usize <= k).saturating_sub(1);
    let t = types.get(c).copied().unwrap_or(0) as i64;
    Err(IoError::parse(
        path,
        line,
        format!(
            "{where_}: cell {c} ({}, type {t}) refers to point {value}, but the file has {num_points} points \
             (point indices are 0-based and must be below the number of points)",
            vtk_type_name(t)
        ),
    ))
}

/// Applies the calcmesh data scheme to a raw grid and checks the result.
pub(crate) fn build_mesh(path: &Path, g: RawGrid) -> Result<VolumeMesh, IoError> {
    let np = g.points.len();
    let nc = g.types.len();
    if nc == 0 {
        return Err(IoError::parse(
            path,
            None,
            "the file has no cells; calcmesh needs a mesh with at least one element",
        ));
    }
    debug_assert_eq!(g.offsets.len(), nc + 1);
    for (i, p) in g.points.iter().enumerate() {
        if !p.iter().all(|x| x.is_finite()) {
            return Err(IoError::parse(path, None, format!("Points: point {i} has a non-finite coordinate {p:?}")));
        }
    }
    let find = |arrays: &[(String, Vec<i64>)], name: &str| arrays.iter().position(|(n, _)| n == name);

    let old_wedges = wedges_in_old_order(path, &g);
    let mut mesh = VolumeMesh::new();
    mesh.nodes = g.points;
    mesh.node_ids = match find(&g.point_arrays, NODE_ID_ARRAY).or_else(|| find(&g.point_arrays, "GlobalNodeId")) {
        Some(a) => ids_from(path, &g.point_arrays[a], "point")?,
        None => (1..=np as u64).collect(),
    };
    mesh.cell_ids = match find(&g.cell_arrays, ELEMENT_ID_ARRAY).or_else(|| find(&g.cell_arrays, "GlobalElementId")) {
        Some(a) => ids_from(path, &g.cell_arrays[a], "cell")?,
        None => (1..=nc as u64).collect(),
    };

    mesh.kinds.reserve(nc);
    mesh.connectivity.reserve(g.connectivity.len());
    mesh.offsets.reserve(nc);
    for c in 0..nc {
        let t = g.types[c];
        let kind = kind_of_vtk_type(t as i64).ok_or_else(|| {
            IoError::unsupported(
                path,
                format!(
                    "cell {c} has VTK type {t} ({}); calcmesh reads only tetra (10), hexahedron (12), wedge (13), \
                     pyramid (14), triangle (5) and quad (9) cells — remove or convert the others",
                    vtk_type_name(t as i64)
                ),
            )
        })?;
        let cell = &g.connectivity[g.offsets[c] as usize..g.offsets[c + 1] as usize];
        if cell.len() != kind.num_nodes() {
            return Err(IoError::parse(
                path,
                None,
                format!(
                    "cell {c} ({}, type {t}) has {} points; expected {}",
                    vtk_type_name(t as i64),
                    cell.len(),
                    kind.num_nodes()
                ),
            ));
        }
        mesh.kinds.push(kind);
        if kind == CellKind::Wedge6 && old_wedges {
            mesh.connectivity.extend(WEDGE_PERMUTATION.iter().map(|&j| cell[j]));
        } else {
            mesh.connectivity.extend_from_slice(cell);
        }
        mesh.offsets.push(mesh.connectivity.len() as u32);
    }

    let (cell_part, part_names) = parts_from(path, nc, &g.cell_arrays, &g.field_arrays)?;
    mesh.cell_part = cell_part;
    mesh.part_names = part_names;
    for (name, v) in &g.cell_arrays {
        if let Some(set) = name.strip_prefix(ELSET_PREFIX) {
            mesh.element_sets.push(flags_to_set(set, v));
        }
    }
    for (name, v) in &g.point_arrays {
        if let Some(set) = name.strip_prefix(NSET_PREFIX) {
            mesh.node_sets.push(flags_to_set(set, v));
        }
    }
    check_structure(&mesh).map_err(|source| IoError::Invalid { path: path.to_path_buf(), source })?;
    mesh.surfaces = surfaces_from(path, &mesh, &g.surface_arrays)?;
    Ok(mesh)
}

/// Signed volume of a wedge whose nodes are in calcmesh's order (positive when the first
/// triangle, by the right-hand rule, points to the second): the sum of the tetrahedra
/// (0,1,2,3), (1,2,3,4), (2,3,4,5).
pub(crate) fn wedge_volume(p: &[[f64; 3]; 6]) -> f64 {
    use calcmesh_mesh::quality::tet_volume;
    tet_volume(p[0], p[1], p[2], p[3]) + tet_volume(p[1], p[2], p[3], p[4]) + tet_volume(p[2], p[3], p[4], p[5])
}

/// True when the file's wedges are in the node order of VTK ≤ 9.6: more of them have a
/// negative than a positive [`wedge_volume`] as they stand (see the module docs).
fn wedges_in_old_order(path: &Path, g: &RawGrid) -> bool {
    let (mut pos, mut neg) = (0usize, 0usize);
    for c in 0..g.types.len() {
        let cell = &g.connectivity[g.offsets[c] as usize..g.offsets[c + 1] as usize];
        if g.types[c] != 13 || cell.len() != 6 {
            continue;
        }
        let v = wedge_volume(&std::array::from_fn(|k| g.points[cell[k] as usize]));
        if v > 0.0 {
            pos += 1;
        } else if v < 0.0 {
            neg += 1;
        }
    }
    if pos > 0 && neg > 0 {
        tracing::warn!(
            "{}: {} of {} wedges are in the other node order than the rest (VTK ≤ 9.6 and VTK ≥ 9.7 orders \
             mixed); they are read as inverted cells",
            path.display(),
            pos.min(neg),
            pos + neg
        );
    }
    neg > pos
}

/// The face surfaces of `surface:NAME` field arrays: `(element id, face)` pairs resolved
/// to cell indices.
fn surfaces_from(path: &Path, mesh: &VolumeMesh, arrays: &[(String, Vec<i64>)]) -> Result<Vec<FaceSet>, IoError> {
    if arrays.is_empty() {
        return Ok(Vec::new());
    }
    let cells = crate::inp::IdMap::build(&mesh.cell_ids)
        .map_err(|(_, b)| IoError::parse(path, None, format!("element id {} appears twice", mesh.cell_ids[b])))?;
    let mut out = Vec::with_capacity(arrays.len());
    for (array, v) in arrays {
        let mut faces = Vec::with_capacity(v.len() / 2);
        for (k, pair) in v.chunks_exact(2).enumerate() {
            let (id, f) = (pair[0], pair[1]);
            let c = u64::try_from(id).ok().and_then(|id| cells.get(id)).ok_or_else(|| {
                IoError::parse(
                    path,
                    None,
                    format!("field data {array}: face {k} names element {id}, which the file does not have"),
                )
            })?;
            let kind = mesh.kinds[c as usize];
            let nf = kind.faces().len() as i64;
            if !(0..nf).contains(&f) {
                return Err(IoError::parse(
                    path,
                    None,
                    format!(
                        "field data {array}: face {k}: element {id} ({}) has no face {f}; faces are numbered 0..{} \
                         as calcmesh's CellKind::faces (Abaqus S1 = 0)",
                        kind.name(),
                        nf - 1
                    ),
                ));
            }
            faces.push((c, f as u8));
        }
        out.push(FaceSet { name: array[SURFACE_PREFIX.len()..].to_string(), faces });
    }
    Ok(out)
}

/// [`VolumeMesh::validate_structure`], with the same errors in the same order of
/// precedence, but fast on big meshes: ids are checked for uniqueness by one pass when they
/// increase (the usual case) and by sorting otherwise, instead of by hashing.
pub(crate) fn check_structure(m: &VolumeMesh) -> Result<(), calcmesh_mesh::MeshError> {
    use calcmesh_mesh::MeshError;
    let (nn, nc) = (m.num_nodes(), m.num_cells());
    let lens = [
        ("node_ids", nn, m.node_ids.len()),
        ("cell_ids", nc, m.cell_ids.len()),
        ("cell_part", nc, m.cell_part.len()),
        ("offsets", nc + 1, m.offsets.len()),
    ];
    if lens.iter().any(|&(_, e, g)| e != g) || m.offsets.last().map(|&o| o as usize) != Some(m.connectivity.len()) {
        return m.validate_structure(); // reports the mismatch exactly as the model does
    }
    for (i, p) in m.nodes.iter().enumerate() {
        if !p.iter().all(|x| x.is_finite()) {
            return Err(MeshError::NonFiniteNode { node: i, node_id: m.node_ids[i], coords: *p });
        }
    }
    if let Some((id, first, second)) = first_duplicate(&m.node_ids) {
        return Err(MeshError::DuplicateNodeId { id, first, second });
    }
    if let Some((id, first, second)) = first_duplicate(&m.cell_ids) {
        return Err(MeshError::DuplicateElementId { id, first, second });
    }
    for c in 0..nc {
        let (a, b) = (m.offsets[c] as usize, m.offsets[c + 1] as usize);
        let kind = m.kinds[c];
        let bad_cell = b < a || b - a != kind.num_nodes();
        let cell = if bad_cell { &[][..] } else { &m.connectivity[a..b] };
        let out_of_range = cell.iter().any(|&n| n as usize >= nn);
        let repeated = (1..cell.len()).any(|k| cell[..k].contains(&cell[k]));
        if bad_cell || out_of_range || repeated || m.cell_part[c] as usize >= m.part_names.len() {
            return m.validate_structure(); // the exact message for this cell
        }
    }
    let sets_ok = m.element_sets.iter().all(|s| s.members.iter().all(|&x| (x as usize) < nc))
        && m.node_sets.iter().all(|s| s.members.iter().all(|&x| (x as usize) < nn))
        && m.surfaces.iter().all(|s| s.faces.iter().all(|&(x, _)| (x as usize) < nc));
    if !sets_ok {
        return m.validate_structure();
    }
    Ok(())
}

/// The duplicate that a first-to-last scan with a "seen" map finds first:
/// `(id, first index, second index)` with the smallest second index.
fn first_duplicate(ids: &[u64]) -> Option<(u64, usize, usize)> {
    if ids.windows(2).all(|w| w[0] < w[1]) {
        return None;
    }
    let mut order: Vec<u32> = (0..ids.len() as u32).collect();
    order.sort_unstable_by_key(|&i| (ids[i as usize], i));
    // runs of equal ids are contiguous, indices increasing inside a run: the scan meets
    // the second member of some run first, at the smallest such index
    let mut best: Option<(u64, usize, usize)> = None;
    let mut k = 0;
    while k + 1 < order.len() {
        let (a, b) = (order[k] as usize, order[k + 1] as usize);
        if ids[a] == ids[b] && !matches!(best, Some((_, _, s)) if s <= b) {
            best = Some((ids[a], a, b));
        }
        // skip to the next run
        let mut j = k + 1;
        while j < order.len() && ids[order[j] as usize] == ids[a] {
            j += 1;
        }
        k = j;
    }
    best
}

fn ids_from(path: &Path, (name, v): &(String, Vec<i64>), what: &str) -> Result<Vec<u64>, IoError> {
    v.iter()
        .enumerate()
        .map(|(i, &x)| {
            u64::try_from(x).map_err(|_| {
                IoError::parse(path, None, format!("{name}: {what} {i} has the negative id {x}; ids must be ≥ 0"))
            })
        })
        .collect()
}

fn flags_to_set(name: &str, flags: &[i64]) -> NamedSet {
    NamedSet {
        name: name.to_string(),
        members: flags.iter().enumerate().filter(|(_, &f)| f != 0).map(|(i, _)| i as u32).collect(),
    }
}

/// Part label per cell and part names, following the rules in the module docs.
fn parts_from(
    path: &Path,
    nc: usize,
    cell_arrays: &[(String, Vec<i64>)],
    field_arrays: &[(String, Vec<i64>)],
) -> Result<(Vec<u32>, Vec<String>), IoError> {
    let source =
        std::iter::once(PART_ARRAY).chain(FOREIGN_PART_ARRAYS).find_map(|n| cell_arrays.iter().find(|(a, _)| a == n));
    let Some((array, values)) = source else {
        return Ok((vec![0; nc], vec![DEFAULT_PART.to_string()]));
    };
    // names from the field data, only for our own `part` array
    let mut named: BTreeMap<i64, String> = BTreeMap::new();
    if array == PART_ARRAY {
        for (n, v) in field_arrays {
            if let (Some(name), Some(&idx)) = (n.strip_prefix(PART_NAME_PREFIX), v.first()) {
                if named.insert(idx, name.to_string()).is_some() {
                    return Err(IoError::parse(
                        path,
                        None,
                        format!("field data: two part names share the part index {idx}"),
                    ));
                }
            }
        }
    }
    let k = named.len() as i64;
    let dense = named.keys().copied().eq(0..k) && values.iter().all(|&v| (0..k).contains(&v));
    if dense && k > 0 {
        return Ok((values.iter().map(|&v| v as u32).collect(), named.into_values().collect()));
    }
    let mut used: BTreeMap<i64, u32> = values.iter().map(|&v| (v, 0)).collect();
    let mut names = Vec::with_capacity(used.len());
    for (i, (v, slot)) in used.iter_mut().enumerate() {
        *slot = i as u32;
        names.push(named.get(v).cloned().unwrap_or_else(|| format!("PART_{v}")));
    }
    Ok((values.iter().map(|v| used[v]).collect(), names))
}

/// One array of the scheme, ready to write.
pub(crate) enum SchemeData {
    I64(Vec<i64>),
    I32(Vec<i32>),
    U8(Vec<u8>),
}

impl SchemeData {
    pub(crate) fn len(&self) -> usize {
        match self {
            SchemeData::I64(v) => v.len(),
            SchemeData::I32(v) => v.len(),
            SchemeData::U8(v) => v.len(),
        }
    }
}

/// One named array of the scheme: `data` holds `data.len() / ncomp` tuples.
pub(crate) struct SchemeArray {
    pub name: String,
    pub ncomp: usize,
    pub data: SchemeData,
}

impl SchemeArray {
    fn new(name: String, data: SchemeData) -> SchemeArray {
        SchemeArray { name, ncomp: 1, data }
    }
}

/// The arrays of the data scheme for a mesh: point, cell and field arrays.
pub(crate) struct SchemeArrays {
    pub point: Vec<SchemeArray>,
    pub cell: Vec<SchemeArray>,
    /// `part:NAME` then `surface:NAME` arrays.
    pub field: Vec<SchemeArray>,
}

/// Checks a mesh before writing it and builds its scheme arrays.
pub(crate) fn scheme_arrays(path: &Path, mesh: &VolumeMesh) -> Result<SchemeArrays, IoError> {
    check_structure(mesh).map_err(|source| IoError::Invalid { path: path.to_path_buf(), source })?;
    let to_i64 = |ids: &[u64], what: &str| -> Result<Vec<i64>, IoError> {
        ids.iter()
            .map(|&id| {
                i64::try_from(id)
                    .map_err(|_| IoError::unsupported(path, format!("{what} id {id} does not fit VTK's Int64 ids")))
            })
            .collect()
    };
    if mesh.part_names.len() > i32::MAX as usize {
        return Err(IoError::unsupported(path, "more parts than an Int32 part array can number"));
    }
    let cell_ids = to_i64(&mesh.cell_ids, "element")?;
    let mut point = vec![SchemeArray::new(NODE_ID_ARRAY.into(), SchemeData::I64(to_i64(&mesh.node_ids, "node")?))];
    for s in &mesh.node_sets {
        let mut f = vec![0u8; mesh.num_nodes()];
        s.members.iter().for_each(|&m| f[m as usize] = 1);
        point.push(SchemeArray::new(format!("{NSET_PREFIX}{}", s.name), SchemeData::U8(f)));
    }
    let mut field: Vec<SchemeArray> = mesh
        .part_names
        .iter()
        .enumerate()
        .map(|(i, n)| SchemeArray::new(format!("{PART_NAME_PREFIX}{n}"), SchemeData::I32(vec![i as i32])))
        .collect();
    for s in &mesh.surfaces {
        let mut pairs = Vec::with_capacity(2 * s.faces.len());
        for &(c, f) in &s.faces {
            let kind = mesh.kinds[c as usize];
            if f as usize >= kind.faces().len() {
                return Err(IoError::unsupported(
                    path,
                    format!(
                        "surface {}: element {} ({}) has no face {f} (faces 0..{})",
                        s.name,
                        mesh.cell_ids[c as usize],
                        kind.name(),
                        kind.faces().len() - 1
                    ),
                ));
            }
            pairs.extend([cell_ids[c as usize], f as i64]);
        }
        field.push(SchemeArray { name: format!("{SURFACE_PREFIX}{}", s.name), ncomp: 2, data: SchemeData::I64(pairs) });
    }
    let mut cell = vec![
        SchemeArray::new(ELEMENT_ID_ARRAY.into(), SchemeData::I64(cell_ids)),
        SchemeArray::new(PART_ARRAY.into(), SchemeData::I32(mesh.cell_part.iter().map(|&p| p as i32).collect())),
    ];
    for s in &mesh.element_sets {
        let mut f = vec![0u8; mesh.num_cells()];
        s.members.iter().for_each(|&m| f[m as usize] = 1);
        cell.push(SchemeArray::new(format!("{ELSET_PREFIX}{}", s.name), SchemeData::U8(f)));
    }
    Ok(SchemeArrays { point, cell, field })
}

/// What a `.vtu` written from `mesh` does not keep, or keeps in a way some readers take
/// differently, one sentence each, for a converter to warn about; empty when every tool
/// reads the file as the mesh. (The legacy `.vtk` has its own:
/// [`crate::vtk::conversion_losses`].)
pub fn conversion_losses(mesh: &VolumeMesh) -> Vec<String> {
    let mut out = Vec::new();
    let reordered = |sets: &[NamedSet]| -> Vec<String> {
        sets.iter().filter(|s| !s.members.windows(2).all(|w| w[0] < w[1])).map(|s| s.name.clone()).collect()
    };
    for (what, names) in [("element sets", reordered(&mesh.element_sets)), ("node sets", reordered(&mesh.node_sets))] {
        if !names.is_empty() {
            out.push(format!(
                "{what} {}: the order of their members and repeated members are not kept (sets are stored as \
                 membership flags: members come back in increasing order, once each)",
                names.join(", ")
            ));
        }
    }
    let wedges = mesh.kinds.iter().filter(|&&k| k == CellKind::Wedge6).count();
    if wedges > 0 {
        out.push(format!(
            "{wedges} wedges are written in the node order of VTK >= 9.7 (Abaqus's): ParaView <= 6.0 (VTK <= 9.6) \
             shows them with negative volume and meshio 5.3.5 reads them mirrored, so a meshio conversion to .inp \
             or .msh inverts them; calcmesh reads them correctly"
        ));
    }
    out
}

/// Reads a whole file, refusing an empty one./// Reads a whole file, refusing an empty one.
/// Refuses a file with nothing but white space in it.
pub(crate) fn check_nonempty(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    if bytes.iter().all(|b| b.is_ascii_whitespace()) {
        return Err(IoError::parse(path, None, "the file is empty"));
    }
    Ok(())
}

/// 1-based line number of a byte offset.
pub(crate) fn line_of(bytes: &[u8], pos: usize) -> usize {
    1 + bytes[..pos.min(bytes.len())].iter().filter(|&&b| b == b'\n').count()
}

// ---------------------------------------------------------------------------------------
// Typed numeric arrays decoded from a file.
// ---------------------------------------------------------------------------------------

/// VTK scalar types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum DType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl DType {
    pub(crate) fn size(self) -> usize {
        match self {
            DType::I8 | DType::U8 => 1,
            DType::I16 | DType::U16 => 2,
            DType::I32 | DType::U32 | DType::F32 => 4,
            DType::I64 | DType::U64 | DType::F64 => 8,
        }
    }
    pub(crate) fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::F64)
    }
    fn from_xml(s: &str) -> Option<DType> {
        Some(match s {
            "Int8" | "Char" => DType::I8,
            "UInt8" | "UChar" => DType::U8,
            "Int16" => DType::I16,
            "UInt16" => DType::U16,
            "Int32" => DType::I32,
            "UInt32" => DType::U32,
            "Int64" => DType::I64,
            "UInt64" => DType::U64,
            "Float32" => DType::F32,
            "Float64" => DType::F64,
            _ => return None,
        })
    }
}

/// Values of one array: binary bytes in the file's byte order, or parsed text.
pub(crate) enum Values<'a> {
    Bin { ty: DType, big_endian: bool, bytes: Cow<'a, [u8]> },
    F64(Vec<f64>),
    I64(Vec<i64>),
}

macro_rules! each_value {
    ($bytes:expr, $big:expr, $t:ty, $f:expr) => {{
        const N: usize = std::mem::size_of::<$t>();
        let mut f = $f;
        for (k, c) in $bytes.chunks_exact(N).enumerate() {
            let a: [u8; N] = c.try_into().unwrap();
            let v = if $big { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) };
            f(k, v)?;
        }
    }};
}

impl Values<'_> {
    /// Number of scalar values.
    pub(crate) fn len(&self) -> usize {
        match self {
            Values::Bin { ty, bytes, .. } => bytes.len() / ty.size(),
            Values::F64(v) => v.len(),
            Values::I64(v) => v.len(),
        }
    }

    /// All values as f64.
    pub(crate) fn to_f64(&self) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.len());
        let r: Result<(), ()> = (|| {
            match self {
                Values::F64(v) => out.extend_from_slice(v),
                Values::I64(v) => out.extend(v.iter().map(|&x| x as f64)),
                Values::Bin { ty, big_endian, bytes } => {
                    let big = *big_endian;
                    let mut push = |_: usize, x: f64| -> Result<(), ()> {
                        out.push(x);
                        Ok(())
                    };
                    match ty {
                        DType::F64 => each_value!(bytes, big, f64, |k, v: f64| push(k, v)),
                        DType::F32 => each_value!(bytes, big, f32, |k, v: f32| push(k, v as f64)),
                        DType::I8 => each_value!(bytes, big, i8, |k, v: i8| push(k, v as f64)),
                        DType::U8 => each_value!(bytes, big, u8, |k, v: u8| push(k, v as f64)),
                        DType::I16 => each_value!(bytes, big, i16, |k, v: i16| push(k, v as f64)),
                        DType::U16 => each_value!(bytes, big, u16, |k, v: u16| push(k, v as f64)),
                        DType::I32 => each_value!(bytes, big, i32, |k, v: i32| push(k, v as f64)),
                        DType::U32 => each_value!(bytes, big, u32, |k, v: u32| push(k, v as f64)),
                        DType::I64 => each_value!(bytes, big, i64, |k, v: i64| push(k, v as f64)),
                        DType::U64 => each_value!(bytes, big, u64, |k, v: u64| push(k, v as f64)),
                    }
                }
            }
            Ok(())
        })();
        debug_assert!(r.is_ok());
        out
    }

    /// Maps every value, as an integer, through `f`. A float that is not an integer, or an
    /// unsigned value above `i64::MAX`, is an error naming its position.
    pub(crate) fn map_i64<T, E>(
        &self,
        bad: impl Fn(String) -> E,
        mut f: impl FnMut(usize, i64) -> Result<T, E>,
    ) -> Result<Vec<T>, E> {
        let mut out = Vec::with_capacity(self.len());
        let mut put = |k: usize, v: i64| -> Result<(), E> {
            out.push(f(k, v)?);
            Ok(())
        };
        let from_f = |k: usize, x: f64| -> Result<i64, E> {
            if x.fract() == 0.0 && x.abs() < 9.0e18 {
                Ok(x as i64)
            } else {
                Err(bad(format!("value {k} ({x}) is not an integer")))
            }
        };
        let from_u = |k: usize, x: u64| -> Result<i64, E> {
            i64::try_from(x).map_err(|_| bad(format!("value {k} ({x}) is too large")))
        };
        match self {
            Values::I64(v) => {
                for (k, &x) in v.iter().enumerate() {
                    put(k, x)?;
                }
            }
            Values::F64(v) => {
                for (k, &x) in v.iter().enumerate() {
                    put(k, from_f(k, x)?)?;
                }
            }
            Values::Bin { ty, big_endian, bytes } => {
                let big = *big_endian;
                match ty {
                    DType::I8 => each_value!(bytes, big, i8, |k, v: i8| put(k, v as i64)),
                    DType::U8 => each_value!(bytes, big, u8, |k, v: u8| put(k, v as i64)),
                    DType::I16 => each_value!(bytes, big, i16, |k, v: i16| put(k, v as i64)),
                    DType::U16 => each_value!(bytes, big, u16, |k, v: u16| put(k, v as i64)),
                    DType::I32 => each_value!(bytes, big, i32, |k, v: i32| put(k, v as i64)),
                    DType::U32 => each_value!(bytes, big, u32, |k, v: u32| put(k, v as i64)),
                    DType::I64 => each_value!(bytes, big, i64, |k, v: i64| put(k, v)),
                    DType::U64 => each_value!(bytes, big, u64, |k, v: u64| put(k, from_u(k, v)?)),
                    DType::F32 => each_value!(bytes, big, f32, |k, v: f32| put(k, from_f(k, v as f64)?)),
                    DType::F64 => each_value!(bytes, big, f64, |k, v: f64| put(k, from_f(k, v)?)),
                }
            }
        }
        Ok(out)
    }
}

/// Parses whitespace-separated numbers of type `ty`; `what` names the array in messages.
pub(crate) fn parse_ascii_values(text: &[u8], ty: DType, expect: Option<usize>) -> Result<Values<'static>, String> {
    let cap = expect.unwrap_or(0).min(text.len() / 2 + 1);
    let tokens = text.split(|c| c.is_ascii_whitespace()).filter(|t| !t.is_empty());
    if ty.is_float() {
        let mut v = Vec::with_capacity(cap);
        for (k, t) in tokens.enumerate() {
            let s = std::str::from_utf8(t).map_err(|_| format!("value {k} is not a number"))?;
            v.push(s.parse::<f64>().map_err(|_| format!("value {k} ({s:?}) is not a number"))?);
        }
        Ok(Values::F64(v))
    } else {
        let mut v = Vec::with_capacity(cap);
        for (k, t) in tokens.enumerate() {
            let x = match std::str::from_utf8(t).ok().and_then(|s| s.parse::<i64>().ok()) {
                Some(x) => x,
                None => return Err(format!("value {k} ({:?}) is not an integer", String::from_utf8_lossy(t))),
            };
            v.push(x);
        }
        Ok(Values::I64(v))
    }
}

// ---------------------------------------------------------------------------------------
// A small XML reader: elements, attributes, the first text segment of each element.
// ---------------------------------------------------------------------------------------

#[derive(Debug, Default)]
struct Elem {
    name: String,
    attrs: Vec<(String, String)>,
    children: Vec<Elem>,
    /// Byte range of the first text segment inside the element.
    text: (usize, usize),
    /// Byte offset of the start tag.
    pos: usize,
}

impl Elem {
    fn attr(&self, key: &str) -> Option<&str> {
        self.attrs.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }
    fn child(&self, name: &str) -> Option<&Elem> {
        self.children.iter().find(|c| c.name == name)
    }
    fn children_named<'s>(&'s self, name: &'s str) -> impl Iterator<Item = &'s Elem> + 's {
        self.children.iter().filter(move |c| c.name == name)
    }
}

struct Xml {
    root: Elem,
    /// Byte offset just after the `_` that starts the appended data.
    appended: Option<usize>,
}

fn find_bytes(b: &[u8], from: usize, pat: &[u8]) -> Option<usize> {
    if from >= b.len() {
        return None;
    }
    b[from..].windows(pat.len()).position(|w| w == pat).map(|p| p + from)
}

fn decode_entities(s: &[u8]) -> Result<String, String> {
    let s = std::str::from_utf8(s).map_err(|_| "attribute value is not UTF-8".to_string())?;
    if !s.contains('&') {
        return Ok(s.to_string());
    }
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(i) = rest.find('&') {
        out.push_str(&rest[..i]);
        let j = rest[i..].find(';').ok_or_else(|| format!("unterminated entity in {s:?}"))? + i;
        let ent = &rest[i + 1..j];
        let ch = match ent {
            "amp" => '&',
            "lt" => '<',
            "gt" => '>',
            "quot" => '"',
            "apos" => '\'',
            _ => {
                let code = if let Some(h) = ent.strip_prefix("#x").or_else(|| ent.strip_prefix("#X")) {
                    u32::from_str_radix(h, 16).ok()
                } else if let Some(d) = ent.strip_prefix('#') {
                    d.parse().ok()
                } else {
                    None
                };
                code.and_then(char::from_u32).ok_or_else(|| format!("unknown entity &{ent};"))?
            }
        };
        out.push(ch);
        rest = &rest[j + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

fn is_name_char(c: u8) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, b'_' | b'-' | b'.' | b':') || c >= 0x80
}

/// Parses the XML part of a VTK file, stopping at `<AppendedData>`.
fn parse_xml(b: &[u8]) -> Result<Xml, (usize, String)> {
    let n = b.len();
    let mut i = 0;
    let mut stack: Vec<Elem> = Vec::new();
    let mut root: Option<Elem> = None;
    let mut appended = None;
    let close = |stack: &mut Vec<Elem>, root: &mut Option<Elem>| {
        let e = stack.pop().unwrap();
        match stack.last_mut() {
            Some(parent) => parent.children.push(e),
            None => *root = Some(e),
        }
    };
    while root.is_none() {
        let t0 = i;
        i = b[i..].iter().position(|&c| c == b'<').map_or(n, |p| p + i);
        if let Some(top) = stack.last_mut() {
            if top.text.0 == top.text.1 && top.children.is_empty() {
                top.text = (t0, i);
            }
        } else if b[t0..i].iter().any(|c| !c.is_ascii_whitespace()) && t0 > 0 {
            return Err((t0, "text outside of the root element".into()));
        }
        if i >= n {
            break;
        }
        let rest = &b[i..];
        if rest.starts_with(b"<?") {
            i = find_bytes(b, i, b"?>").ok_or((i, "unterminated <? ... ?>".to_string()))? + 2;
        } else if rest.starts_with(b"<!--") {
            i = find_bytes(b, i, b"-->").ok_or((i, "unterminated comment".to_string()))? + 3;
        } else if rest.starts_with(b"<![CDATA[") {
            let end = find_bytes(b, i, b"]]>").ok_or((i, "unterminated CDATA section".to_string()))?;
            if let Some(top) = stack.last_mut() {
                top.text = (i + 9, end);
            }
            i = end + 3;
        } else if rest.starts_with(b"<!") {
            i = find_bytes(b, i, b">").ok_or((i, "unterminated <! ... >".to_string()))? + 1;
        } else if rest.starts_with(b"</") {
            let start = i;
            let mut j = i + 2;
            while j < n && is_name_char(b[j]) {
                j += 1;
            }
            let name = String::from_utf8_lossy(&b[i + 2..j]).into_owned();
            i = find_bytes(b, j, b">").ok_or((start, format!("unterminated </{name}")))? + 1;
            match stack.last() {
                Some(top) if top.name == name => close(&mut stack, &mut root),
                Some(top) => return Err((start, format!("</{name}> closes <{}>", top.name))),
                None => return Err((start, format!("</{name}> without a matching start tag"))),
            }
        } else {
            let start = i;
            let mut j = i + 1;
            while j < n && is_name_char(b[j]) {
                j += 1;
            }
            if j == i + 1 {
                return Err((i, "'<' not followed by a tag name".into()));
            }
            let mut e =
                Elem { name: String::from_utf8_lossy(&b[i + 1..j]).into_owned(), pos: start, ..Elem::default() };
            let self_closing;
            loop {
                while j < n && b[j].is_ascii_whitespace() {
                    j += 1;
                }
                if j >= n {
                    return Err((start, format!("unterminated start tag <{}", e.name)));
                }
                if b[j] == b'>' {
                    self_closing = false;
                    j += 1;
                    break;
                }
                if b[j..].starts_with(b"/>") {
                    self_closing = true;
                    j += 2;
                    break;
                }
                let k0 = j;
                while j < n && is_name_char(b[j]) {
                    j += 1;
                }
                if j == k0 {
                    return Err((j, format!("bad character in start tag <{}", e.name)));
                }
                let key = String::from_utf8_lossy(&b[k0..j]).into_owned();
                while j < n && b[j].is_ascii_whitespace() {
                    j += 1;
                }
                if j >= n || b[j] != b'=' {
                    return Err((k0, format!("attribute {key} of <{}> has no value", e.name)));
                }
                j += 1;
                while j < n && b[j].is_ascii_whitespace() {
                    j += 1;
                }
                let q = *b.get(j).ok_or((k0, format!("attribute {key} of <{}> has no value", e.name)))?;
                if q != b'"' && q != b'\'' {
                    return Err((j, format!("attribute {key} of <{}> is not quoted", e.name)));
                }
                let v0 = j + 1;
                let v1 = b[v0..].iter().position(|&c| c == q).map(|p| p + v0);
                let v1 = v1.ok_or((k0, format!("unterminated value of attribute {key}")))?;
                let value = decode_entities(&b[v0..v1]).map_err(|m| (k0, m))?;
                e.attrs.push((key, value));
                j = v1 + 1;
            }
            i = j;
            let is_appended = e.name == "AppendedData" && !self_closing;
            stack.push(e);
            if is_appended {
                let k = b[i..].iter().position(|c| !c.is_ascii_whitespace()).map(|p| p + i);
                match k {
                    Some(k) if b[k] == b'_' => appended = Some(k + 1),
                    _ => return Err((start, "<AppendedData> does not start with '_'".into())),
                }
                while !stack.is_empty() {
                    close(&mut stack, &mut root);
                }
                break;
            }
            if self_closing {
                close(&mut stack, &mut root);
            }
        }
    }
    if let Some(top) = stack.last() {
        return Err((n, format!("the file ends inside <{}> (truncated?)", top.name)));
    }
    let root = root.ok_or((0, "no XML element found".to_string()))?;
    Ok(Xml { root, appended })
}

// ---------------------------------------------------------------------------------------
// VTU reading
// ---------------------------------------------------------------------------------------

/// Memory a reader holds per point: coordinates and node id (checked against the budget
/// before a point is read; shared with the legacy reader).
pub(crate) const BYTES_PER_POINT: u64 = 32;
/// Memory per cell: kind, element id, part, CSR offset (connectivity counted apart).
pub(crate) const BYTES_PER_CELL: u64 = 17;
/// Memory per connectivity entry while it is decoded: the file's integer and the index.
pub(crate) const BYTES_PER_CONNECTIVITY_ENTRY: u64 = 12;
/// Memory per XML tag of the parsed tree (an element with its name, attributes, links).
const XML_BYTES_PER_TAG: u64 = 256;

/// Reads a `.vtu` file (see the module docs for what is supported and how ids, parts and
/// sets are recovered).
pub fn read_vtu(path: &Path) -> Result<VolumeMesh, IoError> {
    read_vtu_with(path, &Limits::default())
}

/// [`read_vtu`] within a memory budget.
pub fn read_vtu_with(path: &Path, limits: &Limits) -> Result<VolumeMesh, IoError> {
    vtu_from_bytes(path, &crate::limits::read_file(path, limits)?, limits)
}

/// [`read_vtu_with`] of bytes held in memory; `path` names them in errors.
pub fn vtu_from_bytes(path: &Path, bytes: &[u8], limits: &Limits) -> Result<VolumeMesh, IoError> {
    check_nonempty(path, bytes)?;
    let grid = parse_vtu(path, bytes, limits)?;
    build_mesh(path, grid)
}

struct Ctx<'a> {
    path: &'a Path,
    limits: &'a Limits,
    bytes: &'a [u8],
    big_endian: bool,
    header64: bool,
    compressed: bool,
    appended: Option<usize>,
    appended_base64: bool,
    /// End of the appended base64 text (first '<' after its start).
    appended_end: usize,
    /// Every appended offset in the file, sorted (base64 arrays end at the next one).
    offsets: Vec<usize>,
}

struct Array<'a> {
    ncomp: usize,
    values: Values<'a>,
}

impl<'a> Ctx<'a> {
    fn err(&self, e: &Elem, msg: impl std::fmt::Display) -> IoError {
        IoError::parse(self.path, Some(line_of(self.bytes, e.pos)), msg.to_string())
    }

    fn what(e: &Elem) -> String {
        format!("<DataArray Name={:?}>", e.attr("Name").unwrap_or(""))
    }

    fn header_word(&self, b: &[u8], k: usize) -> Option<u64> {
        if self.header64 {
            let a: [u8; 8] = b.get(8 * k..8 * k + 8)?.try_into().ok()?;
            Some(if self.big_endian { u64::from_be_bytes(a) } else { u64::from_le_bytes(a) })
        } else {
            let a: [u8; 4] = b.get(4 * k..4 * k + 4)?.try_into().ok()?;
            Some(if self.big_endian { u32::from_be_bytes(a) } else { u32::from_le_bytes(a) } as u64)
        }
    }

    /// Strips the VTK binary header (and decompresses) from the bytes of one array.
    /// `expect_bytes` is the size the array must have (from the counts of its piece):
    /// a zlib header announcing another size, or more than the budget, is refused before
    /// anything is inflated.
    fn unpack(&self, e: &Elem, b: Cow<'a, [u8]>, expect_bytes: Option<u64>) -> Result<Cow<'a, [u8]>, IoError> {
        let what = Self::what(e);
        let err = |m: String| self.err(e, format!("{what}: {m}"));
        let hs = if self.header64 { 8 } else { 4 };
        let trunc = || err("the data is truncated (shorter than its header says)".to_string());
        if !self.compressed {
            let nbytes = self.header_word(&b, 0).ok_or_else(trunc)?;
            let end = (hs as u64).checked_add(nbytes).filter(|&e| e <= b.len() as u64).ok_or_else(trunc)? as usize;
            return Ok(match b {
                Cow::Borrowed(s) => Cow::Borrowed(&s[hs..end]),
                Cow::Owned(mut v) => {
                    v.truncate(end);
                    v.drain(..hs);
                    Cow::Owned(v)
                }
            });
        }
        let nblocks = self.header_word(&b, 0).ok_or_else(trunc)?;
        let block = self.header_word(&b, 1).ok_or_else(trunc)?;
        let last = self.header_word(&b, 2).ok_or_else(trunc)?;
        let announced = match nblocks {
            0 => 0,
            n => (n - 1).saturating_mul(block).saturating_add(if last != 0 { last } else { block }),
        };
        self.limits.check(self.path, &format!("{what} (as its zlib header announces)"), announced)?;
        if let Some(want) = expect_bytes.filter(|&w| w != announced) {
            return Err(err(format!("its zlib header announces {announced} bytes; the array needs {want}")));
        }
        let head_len = nblocks.checked_add(3).and_then(|w| w.checked_mul(hs as u64)).ok_or_else(trunc)?;
        if head_len > b.len() as u64 {
            return Err(trunc());
        }
        // every block's compressed range and inflated size, checked before inflating
        let nblocks = nblocks as usize;
        let mut pos = head_len as usize;
        let mut jobs = Vec::with_capacity(nblocks);
        for k in 0..nblocks {
            let csize = self.header_word(&b, 3 + k).ok_or_else(trunc)?;
            let end = (pos as u64).checked_add(csize).filter(|&e| e <= b.len() as u64).ok_or_else(trunc)? as usize;
            let want = if k + 1 == nblocks && last != 0 { last } else { block };
            jobs.push((pos..end, want as usize));
            pos = end;
        }
        // zlib inflates at most 1032-fold: a header announcing more is corrupt
        if announced > 1032 * (pos - head_len as usize) as u64 + 64 {
            return Err(err(format!("its zlib header announces {announced} bytes, more than its data can inflate to")));
        }
        let mut out = vec![0u8; announced as usize];
        let mut slices = Vec::with_capacity(nblocks);
        let mut rest: &mut [u8] = &mut out;
        for (k, (range, want)) in jobs.into_iter().enumerate() {
            let (slot, tail) = rest.split_at_mut(want);
            slices.push((k, range, slot));
            rest = tail;
        }
        use rayon::prelude::*;
        slices.into_par_iter().try_for_each(|(k, range, slot)| {
            let mut dec = flate2::read::ZlibDecoder::new(&b[range]);
            let mut got = 0;
            // fill the block's slot, then make sure nothing is left: a longer block is an
            // error, not a bomb
            while got < slot.len() {
                match dec.read(&mut slot[got..]) {
                    Ok(0) => break,
                    Ok(n) => got += n,
                    Err(e) => return Err(err(format!("zlib block {k} does not decompress: {e}"))),
                }
            }
            let extra = dec.read(&mut [0u8; 1]).map_err(|e| err(format!("zlib block {k} does not decompress: {e}")))?;
            if got != slot.len() || extra != 0 {
                let more = if extra != 0 { "more than" } else { "only" };
                return Err(err(format!(
                    "zlib block {k} decompresses to {more} {got} bytes; the header says {}",
                    slot.len()
                )));
            }
            Ok(())
        })?;
        Ok(Cow::Owned(out))
    }

    fn decode(&self, e: &Elem, expect: Option<usize>) -> Result<Array<'a>, IoError> {
        let what = Self::what(e);
        let tyname = e.attr("type").ok_or_else(|| self.err(e, format!("{what} has no type")))?;
        let ty = DType::from_xml(tyname).ok_or_else(|| {
            self.err(e, format!("{what} has type {tyname:?}, which calcmesh does not read as numbers"))
        })?;
        let ncomp = match e.attr("NumberOfComponents") {
            None => 1,
            Some(s) => s
                .trim()
                .parse::<usize>()
                .ok()
                .filter(|&c| c >= 1)
                .ok_or_else(|| self.err(e, format!("{what}: bad NumberOfComponents {s:?}")))?,
        };
        let format = e.attr("format").unwrap_or("ascii");
        let expect_bytes = expect.map(|n| (n as u64).saturating_mul(ncomp as u64).saturating_mul(ty.size() as u64));
        let values = match format {
            "ascii" => parse_ascii_values(&self.bytes[e.text.0..e.text.1], ty, expect)
                .map_err(|m| self.err(e, format!("{what}: {m}")))?,
            "binary" => {
                let raw = decode_base64(&self.bytes[e.text.0..e.text.1])
                    .map_err(|m| self.err(e, format!("{what}: bad base64: {m}")))?;
                let bytes = self.unpack(e, Cow::Owned(raw), expect_bytes)?;
                Values::Bin { ty, big_endian: self.big_endian, bytes }
            }
            "appended" => {
                let start = self
                    .appended
                    .ok_or_else(|| self.err(e, format!("{what} is appended, but there is no <AppendedData>")))?;
                let off = e
                    .attr("offset")
                    .and_then(|s| s.trim().parse::<usize>().ok())
                    .ok_or_else(|| self.err(e, format!("{what} is appended but has no valid offset")))?;
                let at = start.checked_add(off).filter(|&a| a <= self.bytes.len());
                let at = at.ok_or_else(|| self.err(e, format!("{what}: offset {off} is past the end of the file")))?;
                let chunk: Cow<'a, [u8]> = if self.appended_base64 {
                    let next = self.offsets.iter().copied().find(|&o| o > off).map_or(self.appended_end, |o| start + o);
                    let end = next.min(self.appended_end).max(at);
                    Cow::Owned(
                        decode_base64(&self.bytes[at..end])
                            .map_err(|m| self.err(e, format!("{what}: bad base64 appended data: {m}")))?,
                    )
                } else {
                    Cow::Borrowed(&self.bytes[at..])
                };
                let bytes = self.unpack(e, chunk, expect_bytes)?;
                Values::Bin { ty, big_endian: self.big_endian, bytes }
            }
            other => return Err(self.err(e, format!("{what}: unknown format {other:?}"))),
        };
        if let Values::Bin { bytes, .. } = &values {
            if bytes.len() % ty.size() != 0 {
                return Err(self.err(e, format!("{what}: {} bytes is not a whole number of {tyname}", bytes.len())));
            }
        }
        if let Some(n) = expect {
            if values.len() as u128 != n as u128 * ncomp as u128 {
                return Err(self.err(
                    e,
                    format!("{what}: holds {} values; expected {n} tuples × {ncomp} components", values.len()),
                ));
            }
        }
        Ok(Array { ncomp, values })
    }

    /// Decodes a single-component integer array of `n` tuples.
    fn int_array(&self, e: &Elem, n: usize) -> Result<Vec<i64>, IoError> {
        let a = self.decode(e, Some(n))?;
        if a.ncomp != 1 {
            return Err(self.err(e, format!("{}: expected 1 component, found {}", Self::what(e), a.ncomp)));
        }
        a.values.map_i64(|m| self.err(e, format!("{}: {m}", Self::what(e))), |_, v| Ok(v))
    }
}

/// Decodes base64 that may be several padded pieces back to back (VTK encodes the
/// header and the data of an array separately); whitespace is ignored.
pub(crate) fn decode_base64(text: &[u8]) -> Result<Vec<u8>, String> {
    use base64::Engine;
    let engine = base64::engine::GeneralPurpose::new(
        &base64::alphabet::STANDARD,
        base64::engine::GeneralPurposeConfig::new()
            .with_decode_padding_mode(base64::engine::DecodePaddingMode::Indifferent)
            .with_decode_allow_trailing_bits(true),
    );
    let clean: Cow<[u8]> = if text.iter().any(|c| c.is_ascii_whitespace()) {
        Cow::Owned(text.iter().copied().filter(|c| !c.is_ascii_whitespace()).collect())
    } else {
        Cow::Borrowed(text)
    };
    let mut out = Vec::with_capacity(clean.len() / 4 * 3);
    let mut rest: &[u8] = &clean;
    while !rest.is_empty() {
        // a piece ends after its run of '=' padding
        let cut = match rest.iter().position(|&c| c == b'=') {
            Some(p) => p + rest[p..].iter().take_while(|&&c| c == b'=').count(),
            None => rest.len(),
        };
        let (piece, tail) = rest.split_at(cut);
        if piece.len() % 4 == 1 {
            return Err("truncated base64".into());
        }
        engine.decode_vec(piece, &mut out).map_err(|e| e.to_string())?;
        rest = tail;
    }
    Ok(out)
}

fn parse_vtu(path: &Path, b: &[u8], limits: &Limits) -> Result<RawGrid, IoError> {
    // every element of the XML tree costs a few hundred bytes: count them first
    let xml_end = find_bytes(b, 0, b"<AppendedData").unwrap_or(b.len());
    let tags = b[..xml_end].iter().filter(|&&c| c == b'<').count() as u64;
    limits.check_items(path, &format!("the XML tree ({tags} tags)"), tags, XML_BYTES_PER_TAG)?;
    let xml = parse_xml(b).map_err(|(pos, m)| IoError::parse(path, Some(line_of(b, pos)), format!("XML: {m}")))?;
    let root = &xml.root;
    let at = |e: &Elem, m: String| IoError::parse(path, Some(line_of(b, e.pos)), m);
    if root.name != "VTKFile" {
        return Err(at(root, format!("not a VTK XML file: the root element is <{}>, not <VTKFile>", root.name)));
    }
    match root.attr("type") {
        Some("UnstructuredGrid") => {}
        Some(t) => {
            return Err(IoError::unsupported(
                path,
                format!("VTKFile type {t:?}: calcmesh reads only UnstructuredGrid (.vtu) files"),
            ))
        }
        None => return Err(at(root, "<VTKFile> has no type attribute".into())),
    }
    let big_endian = match root.attr("byte_order") {
        None | Some("LittleEndian") => false,
        Some("BigEndian") => true,
        Some(o) => return Err(at(root, format!("unknown byte_order {o:?}"))),
    };
    let header64 = match root.attr("header_type") {
        None | Some("UInt32") => false,
        Some("UInt64") => true,
        Some(h) => return Err(at(root, format!("unknown header_type {h:?} (expected UInt32 or UInt64)"))),
    };
    let compressed = match root.attr("compressor") {
        None | Some("") => false,
        Some("vtkZLibDataCompressor") => true,
        Some(c) => {
            return Err(IoError::unsupported(
                path,
                format!("compressor {c:?}: calcmesh reads zlib-compressed or uncompressed .vtu; re-save the file with zlib or no compression"),
            ))
        }
    };
    let ug = root.child("UnstructuredGrid").ok_or_else(|| at(root, "no <UnstructuredGrid> element".into()))?;
    let mut appended_base64 = false;
    let mut appended_end = b.len();
    if let (Some(start), Some(ad)) = (xml.appended, root.child("AppendedData")) {
        appended_base64 = match ad.attr("encoding") {
            Some("raw") => false,
            Some("base64") => true,
            other => return Err(at(ad, format!("<AppendedData> has unknown encoding {other:?}"))),
        };
        if appended_base64 {
            appended_end = b[start..].iter().position(|&c| c == b'<').map_or(b.len(), |p| p + start);
        }
    }
    let mut offsets = Vec::new();
    collect_offsets(ug, &mut offsets);
    offsets.sort_unstable();
    let ctx = Ctx {
        path,
        limits,
        bytes: b,
        big_endian,
        header64,
        compressed,
        appended: xml.appended,
        appended_base64,
        appended_end,
        offsets,
    };

    let mut g = RawGrid { offsets: vec![0], ..RawGrid::default() };
    for fd in ug.children_named("FieldData") {
        for da in fd.children_named("DataArray") {
            let name = da.attr("Name").unwrap_or("");
            if wanted_field_array(name) {
                let a = ctx.decode(da, None)?;
                let surface = name.starts_with(SURFACE_PREFIX);
                if surface && a.ncomp != 2 {
                    return Err(ctx.err(
                        da,
                        format!("{}: a surface has 2 components (element id, face), found {}", Ctx::what(da), a.ncomp),
                    ));
                }
                let v = a.values.map_i64(|m| ctx.err(da, format!("{}: {m}", Ctx::what(da))), |_, v| Ok(v))?;
                if surface {
                    g.surface_arrays.push((name.to_string(), v));
                } else {
                    g.field_arrays.push((name.to_string(), v));
                }
            }
        }
    }
    let mut names: Option<(Vec<String>, Vec<String>)> = None;
    let mut npieces = 0;
    for (pi, piece) in ug.children_named("Piece").enumerate() {
        npieces += 1;
        let count = |key: &str| -> Result<usize, IoError> {
            let s = piece.attr(key).ok_or_else(|| at(piece, format!("<Piece> {pi} has no {key}")))?;
            s.trim().parse::<usize>().map_err(|_| at(piece, format!("<Piece> {pi}: bad {key} {s:?}")))
        };
        let np = count("NumberOfPoints")?;
        let nc = count("NumberOfCells")?;
        limits.check_items(
            path,
            &format!("the point table of piece {pi} ({np} points)"),
            np as u64,
            BYTES_PER_POINT,
        )?;
        limits.check_items(path, &format!("the cell table of piece {pi} ({nc} cells)"), nc as u64, BYTES_PER_CELL)?;
        let base_point = g.points.len();
        if base_point as u64 + np as u64 >= u32::MAX as u64 {
            return Err(IoError::unsupported(path, "more than 2^32 - 1 points"));
        }
        if np > 0 {
            let pe = piece.child("Points").and_then(|p| p.child("DataArray"));
            let pe = pe.ok_or_else(|| at(piece, format!("<Piece> {pi} has no <Points><DataArray>")))?;
            let a = ctx.decode(pe, Some(np))?;
            if a.ncomp != 3 {
                return Err(ctx.err(pe, format!("{}: points need 3 components, found {}", Ctx::what(pe), a.ncomp)));
            }
            let f = a.values.to_f64();
            g.points.extend(f.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        }
        if nc > 0 {
            let cells = piece.child("Cells").ok_or_else(|| at(piece, format!("<Piece> {pi} has no <Cells>")))?;
            let get = |name: &str| {
                cells
                    .children_named("DataArray")
                    .find(|d| d.attr("Name") == Some(name))
                    .ok_or_else(|| at(cells, format!("<Cells> of piece {pi} has no DataArray {name:?}")))
            };
            let (te, oe, ce) = (get("types")?, get("offsets")?, get("connectivity")?);
            let types = ctx.int_array(te, nc)?;
            let mut cell_types = Vec::with_capacity(nc);
            for (c, &t) in types.iter().enumerate() {
                if kind_of_vtk_type(t).is_none() {
                    return Err(IoError::unsupported(
                        path,
                        format!(
                            "cell {} has VTK type {t} ({}); calcmesh reads only tetra (10), hexahedron (12), wedge (13), \
                             pyramid (14), triangle (5) and quad (9) cells — remove or convert the others",
                            g.types.len() + c,
                            vtk_type_name(t)
                        ),
                    ));
                }
                cell_types.push(t as u8);
            }
            let ends = ctx.int_array(oe, nc)?;
            let mut local = Vec::with_capacity(nc + 1);
            local.push(0u32);
            let mut prev = 0i64;
            for (c, &o) in ends.iter().enumerate() {
                if o < prev || o > u32::MAX as i64 {
                    return Err(ctx.err(
                        oe,
                        format!(
                            "{}: offset of cell {c} ({o}) is smaller than the one before ({prev}) or too large",
                            Ctx::what(oe)
                        ),
                    ));
                }
                prev = o;
                local.push(o as u32);
            }
            let nconn = prev as usize;
            let what = format!("the connectivity of piece {pi} ({nconn} entries)");
            limits.check_items(path, &what, nconn as u64, BYTES_PER_CONNECTIVITY_ENTRY)?;
            let ca = ctx.decode(ce, Some(nconn))?;
            let conn_base = g.connectivity.len() as u64;
            if conn_base + nconn as u64 > u32::MAX as u64 {
                return Err(IoError::unsupported(path, "more than 2^32 - 1 connectivity entries"));
            }
            let line = Some(line_of(b, ce.pos));
            let conn = ca.values.map_i64(
                |m| IoError::parse(path, line, format!("<DataArray Name=\"connectivity\">: {m}")),
                |k, v| {
                    if (v as u64) < np as u64 {
                        return Ok(v as u32 + base_point as u32);
                    }
                    check_point_index(path, line, "<DataArray Name=\"connectivity\">", v, k, np, &local, &cell_types)
                },
            )?;
            g.connectivity.extend_from_slice(&conn);
            g.offsets.extend(local[1..].iter().map(|&o| o + conn_base as u32));
            g.types.extend_from_slice(&cell_types);
        }
        let mut pnames = Vec::new();
        let mut cnames = Vec::new();
        for (section, n, wanted, out, nm) in [
            ("PointData", np, wanted_point_array as fn(&str) -> bool, &mut g.point_arrays, &mut pnames),
            ("CellData", nc, wanted_cell_array as fn(&str) -> bool, &mut g.cell_arrays, &mut cnames),
        ] {
            let mut k = 0;
            for sec in piece.children_named(section) {
                for da in sec.children_named("DataArray") {
                    let name = da.attr("Name").unwrap_or("");
                    if !wanted(name) {
                        continue;
                    }
                    let v = ctx.int_array(da, n)?;
                    nm.push(name.to_string());
                    if pi == 0 {
                        out.push((name.to_string(), v));
                    } else {
                        match out.get_mut(k) {
                            Some((n0, v0)) if n0 == name => v0.extend_from_slice(&v),
                            _ => {
                                return Err(IoError::unsupported(
                                    path,
                                    format!("piece {pi} has other {section} arrays than piece 0; calcmesh merges pieces only when they carry the same arrays"),
                                ))
                            }
                        }
                    }
                    k += 1;
                }
            }
        }
        match &names {
            None => names = Some((pnames, cnames)),
            Some((p0, c0)) => {
                if *p0 != pnames || *c0 != cnames {
                    return Err(IoError::unsupported(
                        path,
                        format!("piece {pi} has other data arrays than piece 0; calcmesh merges pieces only when they carry the same arrays"),
                    ));
                }
            }
        }
    }
    if npieces == 0 {
        return Err(at(ug, "<UnstructuredGrid> has no <Piece>".into()));
    }
    Ok(g)
}

fn collect_offsets(e: &Elem, out: &mut Vec<usize>) {
    if e.name == "DataArray" && e.attr("format") == Some("appended") {
        if let Some(o) = e.attr("offset").and_then(|s| s.trim().parse().ok()) {
            out.push(o);
        }
    }
    e.children.iter().for_each(|c| collect_offsets(c, out));
}

// ---------------------------------------------------------------------------------------
// VTU writing
// ---------------------------------------------------------------------------------------

fn xml_escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&apos;"),
            c if (c as u32) < 0x20 => o.push_str(&format!("&#{};", c as u32)),
            c => o.push(c),
        }
    }
    o
}

/// Streams `n` fixed-size values through a buffer.
pub(crate) fn put_all<const N: usize>(
    w: &mut dyn Write,
    n: usize,
    mut f: impl FnMut(usize) -> [u8; N],
) -> io::Result<()> {
    const CHUNK: usize = 1 << 16;
    let mut buf = Vec::with_capacity(CHUNK + N);
    for i in 0..n {
        buf.extend_from_slice(&f(i));
        if buf.len() >= CHUNK {
            w.write_all(&buf)?;
            buf.clear();
        }
    }
    w.write_all(&buf)
}

/// Uncompressed size of one zlib block (VTK's default).
const BLOCK: usize = 1 << 15;

/// zlib compression level of the written arrays (1 = fastest .. 9 = smallest): 1 writes
/// the demo mesh 2 % larger than 6 and a million hexahedra 7 times faster.
const ZLIB_LEVEL: u32 = 1;

/// One array of the appended section: VTK's compression header (block count, block
/// size, size of the last partial block or 0, compressed size of each block; UInt64) and
/// the compressed blocks. The two are base64-encoded separately, as VTK writes them.
struct Packed {
    header: Vec<u8>,
    blocks: Vec<u8>,
}

impl Packed {
    /// Characters of this array in the appended section.
    fn encoded_len(&self) -> usize {
        self.header.len().div_ceil(3) * 4 + self.blocks.len().div_ceil(3) * 4
    }
}

/// Compresses `raw` block by block, in parallel; the result does not depend on the number
/// of threads (every block is its own zlib stream, as the format prescribes).
fn pack(raw: &[u8]) -> Packed {
    use flate2::{write::ZlibEncoder, Compression};
    use rayon::prelude::*;
    let blocks: Vec<Vec<u8>> = raw
        .par_chunks(BLOCK)
        .map(|c| {
            let mut e = ZlibEncoder::new(Vec::with_capacity(c.len() / 2 + 64), Compression::new(ZLIB_LEVEL));
            e.write_all(c).expect("compressing into memory");
            e.finish().expect("compressing into memory")
        })
        .collect();
    let mut header = Vec::with_capacity(8 * (3 + blocks.len()));
    let words = [blocks.len(), BLOCK, raw.len() % BLOCK].into_iter().chain(blocks.iter().map(Vec::len));
    words.for_each(|w| header.extend_from_slice(&(w as u64).to_le_bytes()));
    Packed { header, blocks: blocks.concat() }
}

/// Writes `bytes` as base64, padded at its end only.
fn put_base64(w: &mut dyn Write, bytes: &[u8]) -> io::Result<()> {
    use base64::Engine;
    let e = base64::engine::general_purpose::STANDARD;
    let mut text = String::new();
    for chunk in bytes.chunks(3 << 14) {
        text.clear();
        e.encode_string(chunk, &mut text);
        w.write_all(text.as_bytes())?;
    }
    Ok(())
}

/// Little-endian bytes of `n` values.
fn le_bytes<const N: usize>(n: usize, f: impl Fn(usize) -> [u8; N]) -> Vec<u8> {
    let mut out = Vec::with_capacity(N * n);
    (0..n).for_each(|i| out.extend_from_slice(&f(i)));
    out
}

fn scheme_bytes(d: &SchemeData) -> Vec<u8> {
    match d {
        SchemeData::I64(v) => le_bytes(v.len(), |i| v[i].to_le_bytes()),
        SchemeData::I32(v) => le_bytes(v.len(), |i| v[i].to_le_bytes()),
        SchemeData::U8(v) => v.clone(),
    }
}

fn scheme_type(d: &SchemeData) -> &'static str {
    match d {
        SchemeData::I64(_) => "Int64",
        SchemeData::I32(_) => "Int32",
        SchemeData::U8(_) => "UInt8",
    }
}

/// Writes a `.vtu` file: one piece, every array zlib-compressed in base64 appended data,
/// UInt64 headers, Int64 connectivity and offsets, with the data scheme of the module
/// docs.
pub fn write_vtu(path: &Path, mesh: &VolumeMesh) -> Result<(), IoError> {
    let arrays = scheme_arrays(path, mesh)?;
    atomic::write_atomic(path, |w| write_vtu_body(w, mesh, &arrays))
}

/// One `<DataArray>` of the file, its values packed (or `None` when it has none).
struct Written<'a> {
    /// FieldData, PointData, CellData, Points or Cells.
    section: &'static str,
    name: &'a str,
    ty: &'static str,
    ncomp: usize,
    tuples: usize,
    packed: Option<Packed>,
}

fn write_vtu_body(w: &mut dyn Write, mesh: &VolumeMesh, a: &SchemeArrays) -> io::Result<()> {
    let np = mesh.num_nodes();
    let nc = mesh.num_cells();
    let some = |raw: Vec<u8>| (!raw.is_empty()).then(|| pack(&raw));
    let mut arrays: Vec<Written> = Vec::new();
    for (section, list) in [("FieldData", &a.field), ("PointData", &a.point), ("CellData", &a.cell)] {
        for s in list {
            let (ty, tuples) = (scheme_type(&s.data), s.data.len() / s.ncomp);
            arrays.push(Written {
                section,
                name: &s.name,
                ty,
                ncomp: s.ncomp,
                tuples,
                packed: some(scheme_bytes(&s.data)),
            });
        }
    }
    let points = le_bytes(3 * np, |i| mesh.nodes[i / 3][i % 3].to_le_bytes());
    arrays.push(Written {
        section: "Points",
        name: "Points",
        ty: "Float64",
        ncomp: 3,
        tuples: np,
        packed: some(points),
    });
    let conn = &mesh.connectivity;
    let cells = [
        ("connectivity", "Int64", conn.len(), le_bytes(conn.len(), |i| (conn[i] as i64).to_le_bytes())),
        ("offsets", "Int64", nc, le_bytes(nc, |c| (mesh.offsets[c + 1] as i64).to_le_bytes())),
        ("types", "UInt8", nc, (0..nc).map(|c| vtk_cell_type(mesh.kinds[c])).collect()),
    ];
    for (name, ty, tuples, raw) in cells {
        arrays.push(Written { section: "Cells", name, ty, ncomp: 1, tuples, packed: some(raw) });
    }

    let mut s = String::new();
    s.push_str("<?xml version=\"1.0\"?>\n");
    s.push_str(&format!(
        "<!-- written by calcmesh {}: point data node_id, nset:NAME; cell data element_id, part, elset:NAME; \
         field data part:NAME = part index, surface:NAME = (element_id, face) pairs; wedges in VTK >= 9.7 order -->\n",
        env!("CARGO_PKG_VERSION")
    ));
    s.push_str(
        "<VTKFile type=\"UnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\" \
         compressor=\"vtkZLibDataCompressor\">\n",
    );
    s.push_str("  <UnstructuredGrid>\n");
    let mut offset = 0usize;
    let mut tag = |s: &mut String, d: &Written, indent: &str| {
        let mut attrs = format!("type=\"{}\" Name=\"{}\"", d.ty, xml_escape(d.name));
        if d.ncomp != 1 {
            attrs.push_str(&format!(" NumberOfComponents=\"{}\"", d.ncomp));
        }
        if d.section == "FieldData" {
            attrs.push_str(&format!(" NumberOfTuples=\"{}\"", d.tuples));
        }
        match &d.packed {
            Some(p) => {
                s.push_str(&format!("{indent}<DataArray {attrs} format=\"appended\" offset=\"{offset}\"/>\n"));
                offset += p.encoded_len();
            }
            // meshio 5.3.5 cannot read an empty compressed array; empty text it reads
            None => s.push_str(&format!("{indent}<DataArray {attrs} format=\"ascii\"> </DataArray>\n")),
        }
    };
    let of = |section: &'static str| arrays.iter().filter(move |d| d.section == section);
    if !a.field.is_empty() {
        s.push_str("    <FieldData>\n");
        of("FieldData").for_each(|d| tag(&mut s, d, "      "));
        s.push_str("    </FieldData>\n");
    }
    s.push_str(&format!("    <Piece NumberOfPoints=\"{np}\" NumberOfCells=\"{nc}\">\n"));
    for section in ["PointData", "CellData", "Points", "Cells"] {
        s.push_str(&format!("      <{section}>\n"));
        of(section).for_each(|d| tag(&mut s, d, "        "));
        if section != "Cells" {
            s.push_str(&format!("      </{section}>\n"));
        }
    }
    s.push_str("      </Cells>\n    </Piece>\n  </UnstructuredGrid>\n  <AppendedData encoding=\"base64\">\n   _");
    w.write_all(s.as_bytes())?;
    for p in arrays.iter().filter_map(|d| d.packed.as_ref()) {
        put_base64(w, &p.header)?;
        put_base64(w, &p.blocks)?;
    }
    w.write_all(b"\n  </AppendedData>\n</VTKFile>\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_pieces_decode_back_to_back() {
        use base64::Engine;
        let e = base64::engine::general_purpose::STANDARD;
        let a = [1u8, 2, 3, 4];
        let b = [9u8, 8, 7, 6, 5];
        let joined = format!("{}{}", e.encode(a), e.encode(b));
        assert_eq!(decode_base64(joined.as_bytes()).unwrap(), [&a[..], &b[..]].concat());
        let together = e.encode([&a[..], &b[..]].concat());
        assert_eq!(decode_base64(together.as_bytes()).unwrap(), [&a[..], &b[..]].concat());
        assert!(decode_base64(b"AAAAA").is_err());
        assert!(decode_base64(b"AA*A").is_err());
    }

    #[test]
    fn xml_reader_reads_attributes_text_and_stops_at_appended_data() {
        let doc = b"<?xml version=\"1.0\"?>\n<!-- c -->\n<A x='1 &amp; 2'><B>text</B><C/>\
            <AppendedData encoding=\"raw\">\n _\x00\x01<</AppendedData></A>";
        let x = parse_xml(doc).unwrap();
        assert_eq!(x.root.name, "A");
        assert_eq!(x.root.attr("x"), Some("1 & 2"));
        let b = x.root.child("B").unwrap();
        assert_eq!(&doc[b.text.0..b.text.1], b"text");
        assert!(x.root.child("C").is_some());
        assert_eq!(&doc[x.appended.unwrap()..x.appended.unwrap() + 2], b"\x00\x01");
        assert!(parse_xml(b"<A><B></A>").is_err());
        assert!(parse_xml(b"<A><B>").is_err());
    }

    #[test]
    fn first_duplicate_matches_a_sequential_scan() {
        assert_eq!(first_duplicate(&[1, 2, 3]), None);
        assert_eq!(first_duplicate(&[5, 9, 7, 9, 5]), Some((9, 1, 3)));
        assert_eq!(first_duplicate(&[4, 4, 4, 1]), Some((4, 0, 1)));
        // against validate_structure on the model
        let mut m = VolumeMesh::new();
        for (i, id) in [8u64, 3, 6, 3, 8, 6].iter().enumerate() {
            m.push_node(*id, [i as f64, 0.0, 0.0]);
        }
        assert_eq!(check_structure(&m), m.validate_structure());
        assert!(check_structure(&m).is_err());
    }

    #[test]
    fn wedge_permutation_is_an_involution() {
        for (i, &j) in WEDGE_PERMUTATION.iter().enumerate() {
            assert_eq!(WEDGE_PERMUTATION[j], i);
        }
    }

    #[test]
    fn foreign_part_arrays_become_parts_by_value() {
        let cells = vec![("gmsh:physical".to_string(), vec![7, 3, 7])];
        let (cp, names) = parts_from(Path::new("x.vtu"), 3, &cells, &[]).unwrap();
        assert_eq!(names, ["PART_3", "PART_7"]);
        assert_eq!(cp, [1, 0, 1]);
        let (cp, names) = parts_from(Path::new("x.vtu"), 2, &[], &[]).unwrap();
        assert_eq!((cp, names), (vec![0, 0], vec![DEFAULT_PART.to_string()]));
    }
}
