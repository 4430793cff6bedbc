//! `calcmesh convert IN OUT`: any mesh format to any, any surface format to any.

use crate::inspect::{file_kind, FileKind, MESH_AND_SURFACE_EXTENSIONS};
use anyhow::{bail, Result};
use calcmesh_io::{mesh_io, surface_io};
use calcmesh_mesh::topology::boundary_surface;
use std::path::Path;

/// Converts `input` to `output`, both chosen by extension. A volume mesh written to a
/// surface format (.stl/.obj/.ply) becomes the boundary surface of its solid elements.
pub fn convert(input: &Path, output: &Path) -> Result<()> {
    if input == output {
        bail!("{}: input and output are the same file; calcmesh never overwrites its input", input.display());
    }
    match (file_kind(input), file_kind(output)) {
        (Some(FileKind::Mesh), Some(FileKind::Mesh)) => {
            let m = mesh_io::read_mesh(input)?;
            mesh_io::write_mesh(output, &m)?;
            println!(
                "{} -> {}: {} nodes, {} elements, {} element sets, {} node sets",
                input.display(),
                output.display(),
                m.num_nodes(),
                m.num_cells(),
                m.element_sets.len(),
                m.node_sets.len()
            );
        }
        (Some(FileKind::Mesh), Some(FileKind::Surface)) => {
            let m = mesh_io::read_mesh(input)?;
            let s = boundary_surface(&m, |c| m.kinds[c].is_volume());
            surface_io::write_surface(output, &s)?;
            println!("{} -> {}: boundary surface, {} triangles", input.display(), output.display(), s.num_triangles());
        }
        (Some(FileKind::Surface), Some(FileKind::Surface)) => {
            let s = surface_io::read_surface(input)?;
            surface_io::write_surface(output, &s)?;
            println!("{} -> {}: {} triangles", input.display(), output.display(), s.num_triangles());
        }
        (Some(FileKind::Image), _) | (_, Some(FileKind::Image)) => {
            bail!("convert handles meshes and surfaces; images are read by the pipeline commands directly")
        }
        (Some(FileKind::Surface), Some(FileKind::Mesh)) => {
            bail!("{}: a surface has no elements to write as a volume mesh (tetrahedralize it first)", input.display())
        }
        (None, _) => {
            bail!("{}: unknown file type ({MESH_AND_SURFACE_EXTENSIONS})", input.display())
        }
        (_, None) => {
            bail!("{}: unknown file type ({MESH_AND_SURFACE_EXTENSIONS})", output.display())
        }
    }
    Ok(())
}
