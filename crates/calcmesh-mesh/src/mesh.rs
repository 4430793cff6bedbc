//! Mixed-cell volumetric meshes that keep the ids and sets of the file they came from.
//!
//! # Node ordering
//!
//! Cells use the Abaqus / Gmsh node order, which for tet4, hex8 and pyramid5 is also
//! VTK's. A cell is *positively oriented* when its first face, read with the right-hand
//! rule, points into the cell (towards node 3 of a tet, the top of a hex or wedge, the
//! apex of a pyramid). VTK documents the same wedge order since 9.7 (older VTK and
//! meshio use its mirror image); the VTK writers write this order and the readers take a
//! file in the mirrored order by the sign of its wedges' volumes (see `calcmesh_io::vtu`).
//!
//! ```text
//!  tet4            hex8                 wedge6             pyramid5
//!     3            7-------6               5                   4
//!    /|\          /|      /|              /|\                 /|\
//!   / | \        4-------5 |             3---4               / | \
//!  0--|--2       | 3-----|-2             | 2 |              3--|--2
//!   \ | /        |/      |/              |/ \|              |  | /
//!     1          0-------1               0---1              0-----1
//! ```
//!
//! [`CellKind::faces`] lists each kind's faces with *outward* normals for a positively
//! oriented cell.

use crate::MeshError;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// The kinds of cell a [`VolumeMesh`] holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum CellKind {
    /// Linear tetrahedron (Abaqus C3D4).
    Tet4,
    /// Linear hexahedron (C3D8, C3D8R, C3D8I).
    Hex8,
    /// Linear wedge / triangular prism (C3D6).
    Wedge6,
    /// Linear pyramid (C3D5).
    Pyramid5,
    /// Linear triangle shell (S3), kept as a surface element.
    Tri3,
    /// Linear quadrilateral shell (S4, S4R), kept as a surface element.
    Quad4,
}

/// Outward faces of each kind for a positively oriented cell (local node indices).
const TET4_FACES: &[&[usize]] = &[&[0, 2, 1], &[0, 1, 3], &[1, 2, 3], &[0, 3, 2]];
const HEX8_FACES: &[&[usize]] =
    &[&[0, 3, 2, 1], &[4, 5, 6, 7], &[0, 1, 5, 4], &[1, 2, 6, 5], &[2, 3, 7, 6], &[3, 0, 4, 7]];
const WEDGE6_FACES: &[&[usize]] = &[&[0, 2, 1], &[3, 4, 5], &[0, 1, 4, 3], &[1, 2, 5, 4], &[2, 0, 3, 5]];
const PYRAMID5_FACES: &[&[usize]] = &[&[0, 3, 2, 1], &[0, 1, 4], &[1, 2, 4], &[2, 3, 4], &[3, 0, 4]];
const TRI3_FACES: &[&[usize]] = &[&[0, 1, 2]];
const QUAD4_FACES: &[&[usize]] = &[&[0, 1, 2, 3]];

impl CellKind {
    /// Number of nodes of a cell of this kind.
    pub const fn num_nodes(self) -> usize {
        match self {
            CellKind::Tet4 => 4,
            CellKind::Hex8 => 8,
            CellKind::Wedge6 => 6,
            CellKind::Pyramid5 => 5,
            CellKind::Tri3 => 3,
            CellKind::Quad4 => 4,
        }
    }

    /// True for solid cells (tet, hex, wedge, pyramid); false for shells.
    pub const fn is_volume(self) -> bool {
        !matches!(self, CellKind::Tri3 | CellKind::Quad4)
    }

    /// Faces with outward normals (local node indices); a shell's single face is itself.
    pub const fn faces(self) -> &'static [&'static [usize]] {
        match self {
            CellKind::Tet4 => TET4_FACES,
            CellKind::Hex8 => HEX8_FACES,
            CellKind::Wedge6 => WEDGE6_FACES,
            CellKind::Pyramid5 => PYRAMID5_FACES,
            CellKind::Tri3 => TRI3_FACES,
            CellKind::Quad4 => QUAD4_FACES,
        }
    }

    /// A short lowercase name (`"hex8"`).
    pub const fn name(self) -> &'static str {
        match self {
            CellKind::Tet4 => "tet4",
            CellKind::Hex8 => "hex8",
            CellKind::Wedge6 => "wedge6",
            CellKind::Pyramid5 => "pyramid5",
            CellKind::Tri3 => "tri3",
            CellKind::Quad4 => "quad4",
        }
    }
}

/// Splits a quad face into two triangles, keeping its orientation.
///
/// The rule, used everywhere a quad becomes triangles: the diagonal runs from the corner
/// with the smallest node index. Two cells sharing the quad see the same four nodes, so
/// they split it the same way.
#[inline]
pub fn split_quad(q: [u32; 4]) -> [[u32; 3]; 2] {
    let m = (0..4).min_by_key(|&i| q[i]).unwrap();
    let (a, b, c, d) = (q[m], q[(m + 1) % 4], q[(m + 2) % 4], q[(m + 3) % 4]);
    [[a, b, c], [a, c, d]]
}

/// A named set of node or cell indices (an Abaqus `*NSET`/`*ELSET`, a Gmsh physical
/// group). Members are indices into the mesh's arrays, in the file's order.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct NamedSet {
    /// The set's name, as in the file.
    pub name: String,
    /// Node or cell indices.
    pub members: Vec<u32>,
}

/// A named list of cell faces (an Abaqus element-based `*SURFACE`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FaceSet {
    /// The surface's name.
    pub name: String,
    /// `(cell index, local face index into CellKind::faces)`.
    pub faces: Vec<(u32, u8)>,
}

/// A mixed-cell volume mesh.
///
/// Shapes: `nodes` #N × 3 (mm) with `node_ids` #N; cells in CSR form —
/// `kinds`, `cell_ids`, `cell_part` #C each, `offsets` #C+1, `connectivity`
/// `offsets[#C]` node indices. Ids are the file's, kept through every operation; new
/// nodes and cells get ids above the maximum.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VolumeMesh {
    /// Node coordinates, mm.
    pub nodes: Vec<[f64; 3]>,
    /// Node id per node (from the file; 1-based by convention).
    pub node_ids: Vec<u64>,
    /// Kind per cell.
    pub kinds: Vec<CellKind>,
    /// CSR offsets into `connectivity`; `offsets[c]..offsets[c+1]` are cell `c`'s nodes.
    pub offsets: Vec<u32>,
    /// Node indices of all cells, concatenated.
    pub connectivity: Vec<u32>,
    /// Element id per cell.
    pub cell_ids: Vec<u64>,
    /// Part label per cell: an index into `part_names`.
    pub cell_part: Vec<u32>,
    /// Part names (for an Abaqus file: the `ELSET=` of each `*ELEMENT` block).
    pub part_names: Vec<String>,
    /// Element sets, members are cell indices.
    pub element_sets: Vec<NamedSet>,
    /// Node sets, members are node indices.
    pub node_sets: Vec<NamedSet>,
    /// Element-face surfaces.
    pub surfaces: Vec<FaceSet>,
    /// The face matching `topology::index_faces` keeps with the mesh: a cache,
    /// not part of the mesh's value (`==` ignores it), checked against the mesh at each use.
    pub(crate) face_index: crate::face_index::FaceIndexCache,
}

impl VolumeMesh {
    /// An empty mesh.
    pub fn new() -> VolumeMesh {
        VolumeMesh { offsets: vec![0], ..Default::default() }
    }

    /// Number of nodes.
    pub fn num_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// Number of cells.
    pub fn num_cells(&self) -> usize {
        self.kinds.len()
    }

    /// Node indices of cell `c`.
    #[inline]
    pub fn cell(&self, c: usize) -> &[u32] {
        &self.connectivity[self.offsets[c] as usize..self.offsets[c + 1] as usize]
    }

    /// Appends a node; returns its index.
    pub fn push_node(&mut self, id: u64, p: [f64; 3]) -> u32 {
        self.nodes.push(p);
        self.node_ids.push(id);
        (self.nodes.len() - 1) as u32
    }

    /// Index of the part called `name`, created if missing.
    pub fn part_index(&mut self, name: &str) -> u32 {
        if let Some(i) = self.part_names.iter().position(|n| n == name) {
            return i as u32;
        }
        self.part_names.push(name.to_string());
        (self.part_names.len() - 1) as u32
    }

    /// Appends a cell; returns its index. Node indices are not checked here
    /// (see [`VolumeMesh::validate`]).
    pub fn push_cell(&mut self, kind: CellKind, id: u64, nodes: &[u32], part: u32) -> u32 {
        if self.offsets.is_empty() {
            self.offsets.push(0);
        }
        self.kinds.push(kind);
        self.cell_ids.push(id);
        self.cell_part.push(part);
        self.connectivity.extend_from_slice(nodes);
        self.offsets.push(self.connectivity.len() as u32);
        (self.kinds.len() - 1) as u32
    }

    /// The element set called `name` (exact match, then case-insensitive).
    pub fn element_set(&self, name: &str) -> Option<&NamedSet> {
        find_set(&self.element_sets, name)
    }

    /// The node set called `name` (exact match, then case-insensitive).
    pub fn node_set(&self, name: &str) -> Option<&NamedSet> {
        find_set(&self.node_sets, name)
    }

    /// Largest node id, 0 when there are none.
    pub fn max_node_id(&self) -> u64 {
        self.node_ids.iter().copied().max().unwrap_or(0)
    }

    /// Largest element id, 0 when there are none.
    pub fn max_cell_id(&self) -> u64 {
        self.cell_ids.iter().copied().max().unwrap_or(0)
    }

    /// Map from node id to node index.
    pub fn node_index_by_id(&self) -> HashMap<u64, u32> {
        self.node_ids.iter().enumerate().map(|(i, &id)| (id, i as u32)).collect()
    }

    /// Axis-aligned bounding box of the nodes, `None` when there are none.
    pub fn bounding_box(&self) -> Option<([f64; 3], [f64; 3])> {
        bounding_box(&self.nodes)
    }

    /// Number of cells of each kind, in `CellKind` order, kinds with no cell left out.
    pub fn kind_counts(&self) -> Vec<(CellKind, usize)> {
        let mut counts: std::collections::BTreeMap<CellKind, usize> = Default::default();
        for &k in &self.kinds {
            *counts.entry(k).or_default() += 1;
        }
        counts.into_iter().collect()
    }

    /// Checks the structural invariants: parallel array lengths, node counts per kind,
    /// node indices in range, no node repeated in a cell, finite coordinates, unique node
    /// and element ids, set members in range, and no inverted solid cell.
    pub fn validate(&self) -> Result<(), MeshError> {
        self.validate_structure()?;
        for c in 0..self.num_cells() {
            if !self.kinds[c].is_volume() {
                continue;
            }
            let sj = crate::quality::cell_min_scaled_jacobian(self, c);
            if sj.is_nan() || sj <= 0.0 {
                return Err(MeshError::InvertedCell { cell: c, element_id: self.cell_ids[c], scaled_jacobian: sj });
            }
        }
        Ok(())
    }

    /// [`VolumeMesh::validate`] without the orientation check (for meshes read from files
    /// that may legitimately hold inverted cells, such as input to repair).
    pub fn validate_structure(&self) -> Result<(), MeshError> {
        let nc = self.num_cells();
        let nn = self.num_nodes();
        let lens = [
            ("node_ids", nn, self.node_ids.len()),
            ("cell_ids", nc, self.cell_ids.len()),
            ("cell_part", nc, self.cell_part.len()),
            ("offsets", nc + 1, self.offsets.len()),
        ];
        for (what, expected, got) in lens {
            if expected != got {
                return Err(MeshError::LengthMismatch { what, expected, got });
            }
        }
        let last = *self.offsets.last().unwrap() as usize;
        if last != self.connectivity.len() {
            return Err(MeshError::LengthMismatch {
                what: "connectivity",
                expected: last,
                got: self.connectivity.len(),
            });
        }
        for (i, p) in self.nodes.iter().enumerate() {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(MeshError::NonFiniteNode { node: i, node_id: self.node_ids[i], coords: *p });
            }
        }
        let mut seen: HashMap<u64, usize> = HashMap::with_capacity(nn);
        for (i, &id) in self.node_ids.iter().enumerate() {
            if let Some(first) = seen.insert(id, i) {
                return Err(MeshError::DuplicateNodeId { id, first, second: i });
            }
        }
        let mut seen: HashMap<u64, usize> = HashMap::with_capacity(nc);
        for (i, &id) in self.cell_ids.iter().enumerate() {
            if let Some(first) = seen.insert(id, i) {
                return Err(MeshError::DuplicateElementId { id, first, second: i });
            }
        }
        for c in 0..nc {
            let kind = self.kinds[c];
            let cell = self.cell(c);
            let element_id = self.cell_ids[c];
            if cell.len() != kind.num_nodes() {
                return Err(MeshError::WrongNodeCount {
                    cell: c,
                    element_id,
                    kind,
                    got: cell.len(),
                    expected: kind.num_nodes(),
                });
            }
            for (a, &n) in cell.iter().enumerate() {
                if n as usize >= nn {
                    return Err(MeshError::NodeOutOfRange { cell: c, element_id, node: n as usize, num_nodes: nn });
                }
                if cell[..a].contains(&n) {
                    return Err(MeshError::RepeatedNode { cell: c, element_id, node: n as usize });
                }
            }
            if self.cell_part[c] as usize >= self.part_names.len() {
                return Err(MeshError::SetOutOfRange {
                    set: "cell_part".into(),
                    index: self.cell_part[c] as usize,
                    len: self.part_names.len(),
                });
            }
        }
        for (sets, len) in [(&self.element_sets, nc), (&self.node_sets, nn)] {
            for s in sets {
                if let Some(&m) = s.members.iter().find(|&&m| m as usize >= len) {
                    return Err(MeshError::SetOutOfRange { set: s.name.clone(), index: m as usize, len });
                }
            }
        }
        for s in &self.surfaces {
            if let Some(&(c, _)) = s.faces.iter().find(|&&(c, _)| c as usize >= nc) {
                return Err(MeshError::SetOutOfRange { set: s.name.clone(), index: c as usize, len: nc });
            }
        }
        Ok(())
    }
}

fn find_set<'a>(sets: &'a [NamedSet], name: &str) -> Option<&'a NamedSet> {
    sets.iter().find(|s| s.name == name).or_else(|| sets.iter().find(|s| s.name.eq_ignore_ascii_case(name)))
}

/// Axis-aligned bounding box of points, `None` when empty.
pub fn bounding_box(points: &[[f64; 3]]) -> Option<([f64; 3], [f64; 3])> {
    let first = *points.first()?;
    Some(points.iter().fold((first, first), |(mut lo, mut hi), p| {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
        (lo, hi)
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quad_split_is_the_same_from_both_sides() {
        let a = split_quad([7, 3, 9, 5]);
        // the neighbour sees the face reversed and rotated
        let b = split_quad([9, 3, 7, 5]);
        let diag = |t: [[u32; 3]; 2]| {
            let mut d = [t[0][0], t[0][2]];
            d.sort();
            d
        };
        assert_eq!(diag(a), diag(b));
        assert_eq!(diag(a), [3, 5]);
    }

    #[test]
    fn validate_names_the_element_with_a_missing_node() {
        let mut m = VolumeMesh::new();
        for (i, p) in [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]].iter().enumerate() {
            m.push_node(i as u64 + 1, *p);
        }
        let part = m.part_index("P");
        m.push_cell(CellKind::Tet4, 42, &[0, 1, 2, 3], part);
        let err = m.validate().unwrap_err();
        assert!(matches!(err, MeshError::NodeOutOfRange { element_id: 42, node: 3, .. }), "{err}");
        assert!(err.to_string().contains("element 42"));
    }
}
