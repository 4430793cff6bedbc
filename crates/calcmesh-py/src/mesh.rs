//! `calcmesh.Mesh`'s native half: a [`VolumeMesh`] whose buffers go to Python as bytes.

use crate::input_error;
use calcmesh_mesh::{CellKind, NamedSet, VolumeMesh};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::path::PathBuf;

/// A volume mesh held in Rust (nodes, ids, cells, sets, surfaces).
#[pyclass(frozen, module = "calcmesh._native")]
pub struct NativeMesh(VolumeMesh);

/// One kind's cells: `(kind, nodes per cell, node indices u32, element ids u64, cell
/// indices u32)`, bytes little-endian.
type Block<'py> = (&'static str, usize, Bound<'py, PyBytes>, Bound<'py, PyBytes>, Bound<'py, PyBytes>);

/// A set: `(name, ids u64, indices u32)`.
type Set<'py> = (String, Bound<'py, PyBytes>, Bound<'py, PyBytes>);

/// meshio's name of a cell kind.
fn meshio_name(k: CellKind) -> &'static str {
    match k {
        CellKind::Tet4 => "tetra",
        CellKind::Hex8 => "hexahedron",
        CellKind::Wedge6 => "wedge",
        CellKind::Pyramid5 => "pyramid",
        CellKind::Tri3 => "triangle",
        CellKind::Quad4 => "quad",
    }
}

fn le_bytes<'py, T: Copy, const N: usize>(py: Python<'py>, v: &[T], f: impl Fn(T) -> [u8; N]) -> Bound<'py, PyBytes> {
    let bytes: Vec<u8> = v.iter().flat_map(|&x| f(x)).collect();
    PyBytes::new(py, &bytes)
}

fn sets<'py>(py: Python<'py>, sets: &[NamedSet], ids: &[u64]) -> Vec<Set<'py>> {
    sets.iter()
        .map(|s| {
            let set_ids: Vec<u64> = s.members.iter().map(|&i| ids[i as usize]).collect();
            (s.name.clone(), le_bytes(py, &set_ids, u64::to_le_bytes), le_bytes(py, &s.members, u32::to_le_bytes))
        })
        .collect()
}

impl NativeMesh {
    /// Wraps a mesh.
    pub fn new(mesh: VolumeMesh) -> NativeMesh {
        NativeMesh(mesh)
    }

    /// The mesh.
    pub fn inner(&self) -> &VolumeMesh {
        &self.0
    }
}

#[pymethods]
impl NativeMesh {
    /// Number of nodes.
    fn num_nodes(&self) -> usize {
        self.0.num_nodes()
    }

    /// Number of cells.
    fn num_cells(&self) -> usize {
        self.0.num_cells()
    }

    /// Node coordinates, float64, N × 3.
    fn points<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        let flat: Vec<f64> = self.0.nodes.iter().flatten().copied().collect();
        le_bytes(py, &flat, f64::to_le_bytes)
    }

    /// Node ids, uint64.
    fn node_ids<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        le_bytes(py, &self.0.node_ids, u64::to_le_bytes)
    }

    /// The cells by kind, kinds in the order they first appear.
    fn cell_blocks<'py>(&self, py: Python<'py>) -> Vec<Block<'py>> {
        let m = &self.0;
        let mut kinds: Vec<CellKind> = Vec::new();
        for &k in &m.kinds {
            if !kinds.contains(&k) {
                kinds.push(k);
            }
        }
        kinds
            .into_iter()
            .map(|k| {
                let cells: Vec<u32> = (0..m.num_cells() as u32).filter(|&c| m.kinds[c as usize] == k).collect();
                let conn: Vec<u32> = cells.iter().flat_map(|&c| m.cell(c as usize).iter().copied()).collect();
                let ids: Vec<u64> = cells.iter().map(|&c| m.cell_ids[c as usize]).collect();
                (
                    meshio_name(k),
                    k.num_nodes(),
                    le_bytes(py, &conn, u32::to_le_bytes),
                    le_bytes(py, &ids, u64::to_le_bytes),
                    le_bytes(py, &cells, u32::to_le_bytes),
                )
            })
            .collect()
    }

    /// Element ids of every cell, uint64, in cell order.
    fn cell_ids<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        le_bytes(py, &self.0.cell_ids, u64::to_le_bytes)
    }

    /// `(part names, part index per cell as uint32 bytes)`.
    fn parts<'py>(&self, py: Python<'py>) -> (Vec<String>, Bound<'py, PyBytes>) {
        (self.0.part_names.clone(), le_bytes(py, &self.0.cell_part, u32::to_le_bytes))
    }

    /// Element sets: `(name, element ids, cell indices)`.
    fn element_sets<'py>(&self, py: Python<'py>) -> Vec<Set<'py>> {
        sets(py, &self.0.element_sets, &self.0.cell_ids)
    }

    /// Node sets: `(name, node ids, node indices)`.
    fn node_sets<'py>(&self, py: Python<'py>) -> Vec<Set<'py>> {
        sets(py, &self.0.node_sets, &self.0.node_ids)
    }

    /// Surfaces: `(name, element ids u64, cell indices u32, faces u8)`; face 0 is Abaqus
    /// `S1`.
    #[allow(clippy::type_complexity)]
    fn surfaces<'py>(
        &self,
        py: Python<'py>,
    ) -> Vec<(String, Bound<'py, PyBytes>, Bound<'py, PyBytes>, Bound<'py, PyBytes>)> {
        self.0
            .surfaces
            .iter()
            .map(|s| {
                let cells: Vec<u32> = s.faces.iter().map(|f| f.0).collect();
                let ids: Vec<u64> = cells.iter().map(|&c| self.0.cell_ids[c as usize]).collect();
                let faces: Vec<u8> = s.faces.iter().map(|f| f.1).collect();
                let cells_b = le_bytes(py, &cells, u32::to_le_bytes);
                (s.name.clone(), le_bytes(py, &ids, u64::to_le_bytes), cells_b, PyBytes::new(py, &faces))
            })
            .collect()
    }

    /// Writes the mesh; the format follows the extension (`.inp`, `.vtu`, `.vtk`, `.msh`).
    fn write(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        py.detach(|| calcmesh_io::mesh_io::write_mesh(&path, &self.0)).map_err(|e| input_error(crate::chain(&e)))
    }
}

/// Reads a volume mesh (`.inp`, `.vtu`, `.vtk`, `.msh`) with the CLI's reader.
#[pyfunction]
pub fn read_mesh(py: Python<'_>, path: PathBuf) -> PyResult<NativeMesh> {
    py.detach(|| calcmesh_io::mesh_io::read_mesh(&path)).map(NativeMesh).map_err(|e| input_error(crate::chain(&e)))
}
