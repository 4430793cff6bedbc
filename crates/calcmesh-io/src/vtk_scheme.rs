//! The data scheme of calcmesh's VTK files, shared by the XML (`.vtu`) and the legacy
//! (`.vtk`) readers and writers: the cell types, the wedge node order, and the arrays that
//! carry ids, parts, sets and surfaces. The two format modules sit above this one.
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
//! # Data scheme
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
//! [`CellKind::faces`], which numbers faces as Abaqus does (`S1` is face 0, as in
//! an `.inp` file) and not as VTK's `GetFace`; faces name their cell by element id, so a
//! surface survives tools that reorder cells as long as they keep `element_id`.
//!
//! Files written by other tools need none of these arrays: node ids then default to
//! `1..=N` and element ids to `1..=C` (`GlobalNodeId` / `GlobalElementId` are used when
//! present). The part of each cell comes from the first of these cell arrays that is present:
//! `part`, `gmsh:physical` (meshio from Gmsh), `CellEntityIds` (VTK/ParaView, dolfinx),
//! `MaterialIds`, `medit:ref`. The parts are named by the `part:NAME` field arrays when they
//! name every index used, else `PART_<value>` (parts in increasing value order). A file with
//! none of them has one part, `default`.

use crate::ids::IdMap;
use crate::IoError;
use calcmesh_mesh::mesh::FaceSet;
use calcmesh_mesh::{CellKind, NamedSet, VolumeMesh};
use std::collections::BTreeMap;
use std::path::Path;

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

/// Memory a reader holds per point: coordinates and node id (checked against the budget
/// before a point is read).
pub(crate) const BYTES_PER_POINT: u64 = 32;
/// Memory per cell: kind, element id, part, CSR offset (connectivity counted apart).
pub(crate) const BYTES_PER_CELL: u64 = 17;
/// Memory per connectivity entry while it is decoded: the file's integer and the index.
pub(crate) const BYTES_PER_CONNECTIVITY_ENTRY: u64 = 12;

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
    let cells = IdMap::build(&mesh.cell_ids)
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
/// reads the file as the mesh. (The legacy `.vtk` writer adds its own to these.)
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

#[cfg(test)]
mod tests {
    use super::*;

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
