//! Writes the `ours_*` fixture files (calcmesh's own VTU / VTK / STL / OBJ / PLY output of a
//! small mixed mesh) that `tests/fixtures/meshes/make_mesh_fixtures_vtk.py --check` reads
//! back with meshio and VTK.
//!
//! ```text
//! cargo run -p calcmesh-io --example write_vtk_fixtures -- crates/calcmesh-io/tests/fixtures/meshes
//! ```

use calcmesh_io::{surface_io, vtk, vtu};
use calcmesh_mesh::{CellKind, NamedSet, TriSurface, VolumeMesh};
use std::path::PathBuf;

/// The mesh of the fixture script (and of `mixed_mesh()` in tests/vtk_surface.rs).
fn mixed_mesh() -> VolumeMesh {
    let pts = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [1.0, 0.0, 1.0],
        [1.0, 1.0, 1.0],
        [0.0, 1.0, 1.0],
        [2.0, 0.0, 0.0],
        [2.0, 0.0, 1.0],
        [0.5, 0.5, 1.5],
        [0.25, 0.25, -1.0],
    ];
    let mut m = VolumeMesh::new();
    for (i, p) in pts.iter().enumerate() {
        m.push_node(10 * i as u64 + 7, *p);
    }
    let heart = m.part_index("HEART");
    let shell = m.part_index("SHELL");
    m.part_index("EMPTY");
    m.push_cell(CellKind::Tet4, 5, &[0, 3, 1, 11], heart);
    m.push_cell(CellKind::Hex8, 1, &[0, 1, 2, 3, 4, 5, 6, 7], heart);
    m.push_cell(CellKind::Wedge6, 9, &[1, 8, 2, 5, 9, 6], heart);
    m.push_cell(CellKind::Pyramid5, 2, &[4, 5, 6, 7, 10], heart);
    m.push_cell(CellKind::Tri3, 30, &[1, 8, 9], shell);
    m.push_cell(CellKind::Quad4, 31, &[0, 1, 5, 4], shell);
    m.element_sets.push(NamedSet { name: "SOLIDS".into(), members: vec![0, 1, 2, 3] });
    m.element_sets.push(NamedSet { name: "shell set".into(), members: vec![4, 5] });
    m.node_sets.push(NamedSet { name: "BASE".into(), members: vec![0, 1, 2, 3, 8] });
    m
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(std::env::args().nth(1).ok_or("usage: write_vtk_fixtures DIR")?);
    let m = mixed_mesh();
    m.validate()?;
    vtu::write_vtu(&dir.join("ours_mixed.vtu"), &m)?;
    vtk::write_vtk(&dir.join("ours_mixed_ascii.vtk"), &m, false)?;
    vtk::write_vtk(&dir.join("ours_mixed_binary.vtk"), &m, true)?;
    let s = TriSurface::new(m.nodes.clone(), vec![[1, 8, 9], [0, 1, 5], [0, 5, 4]]);
    surface_io::write_stl(&dir.join("ours_binary.stl"), &s, true)?;
    surface_io::write_stl(&dir.join("ours_ascii.stl"), &s, false)?;
    surface_io::write_obj(&dir.join("ours.obj"), &s)?;
    surface_io::write_ply(&dir.join("ours.ply"), &s)?;
    println!("wrote ours_* fixtures in {}", dir.display());
    Ok(())
}
