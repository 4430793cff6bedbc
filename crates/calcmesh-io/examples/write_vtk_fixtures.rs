//! Writes the `ours_*` fixture files (calcmesh's own VTU / VTK / STL / OBJ / PLY output of a
//! small mixed mesh, and the 11-node, 3-cell VTU) that
//! `tests/fixtures/meshes/make_mesh_fixtures_vtk.py --check` reads back with meshio and
//! VTK; with `--sweep`, writes the sweep of small VTU meshes instead (the script writes
//! them to a temporary folder and records their hashes).
//!
//! ```text
//! cargo run -p calcmesh-io --example write_vtk_fixtures -- crates/calcmesh-io/tests/fixtures/meshes
//! cargo run -p calcmesh-io --example write_vtk_fixtures -- --sweep DIR
//! ```

#[path = "../tests/fixtures/meshes/fixture_meshes.rs"]
mod fixture_meshes;

use calcmesh_io::{surface_io, vtk, vtu};
use calcmesh_mesh::TriSurface;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: write_vtk_fixtures DIR | write_vtk_fixtures --sweep DIR";
    if args.first().map(String::as_str) == Some("--sweep") {
        let dir = PathBuf::from(args.get(1).ok_or(usage)?);
        let sweep = fixture_meshes::sweep();
        for (name, m) in &sweep {
            m.validate()?;
            vtu::write_vtu(&dir.join(name), m)?;
        }
        println!("wrote {} sweep meshes in {}", sweep.len(), dir.display());
        return Ok(());
    }
    let dir = PathBuf::from(args.first().ok_or(usage)?);
    let m = fixture_meshes::mixed_mesh();
    m.validate()?;
    vtu::write_vtu(&dir.join("ours_mixed.vtu"), &m)?;
    vtk::write_vtk(&dir.join("ours_mixed_ascii.vtk"), &m, false)?;
    vtk::write_vtk(&dir.join("ours_mixed_binary.vtk"), &m, true)?;
    vtu::write_vtu(&dir.join("ours_11_nodes_3_cells.vtu"), &fixture_meshes::eleven_nodes_three_cells())?;
    let s = TriSurface::new(m.nodes.clone(), vec![[1, 8, 9], [0, 1, 5], [0, 5, 4]]);
    surface_io::write_stl(&dir.join("ours_binary.stl"), &s, true)?;
    surface_io::write_stl(&dir.join("ours_ascii.stl"), &s, false)?;
    surface_io::write_obj(&dir.join("ours.obj"), &s)?;
    surface_io::write_ply(&dir.join("ours.ply"), &s)?;
    println!("wrote ours_* fixtures in {}", dir.display());
    Ok(())
}
