//! `calcmesh convert IN OUT`: any mesh format to any, any surface format to any.
//!
//! A volume mesh written to a surface format (.stl/.obj/.ply) becomes the outer boundary
//! of the union of its solid elements: faces two elements share are interior, also where
//! a hex face meets two tetrahedra (the contact of a calcified mesh), so no triangle is
//! written twice. With `--per-part`, each part gets a file of its own (`OUT_PART.stl`)
//! holding its own closed boundary, contact faces included. A mesh of shell elements only
//! (S3/S4) is written as those shells.

use crate::inspect::{file_kind, FileKind, MESH_AND_SURFACE_EXTENSIONS};
use anyhow::{bail, Result};
use calcmesh_io::limits::Limits;
use calcmesh_io::outputs::InputFiles;
use calcmesh_io::{mesh_io, surface_io};
use calcmesh_mesh::topology::{boundary_surface, shell_surface};
use calcmesh_mesh::{TriSurface, VolumeMesh};
use std::path::{Path, PathBuf};

/// The surface of `m` that `convert` writes: the boundary of the solid elements
/// `select`ed, or, when there are none, the shell elements `select`ed.
fn surface_of(m: &VolumeMesh, select: impl Fn(usize) -> bool) -> TriSurface {
    if (0..m.num_cells()).any(|c| m.kinds[c].is_volume() && select(c)) {
        boundary_surface(m, |c| m.kinds[c].is_volume() && select(c))
    } else {
        shell_surface(m, select)
    }
}

/// `OUT` with `_PART` before its extension (`out.stl` → `out_CALC_1.stl`); characters
/// other than letters, digits, `-` and `_` in the part name become `_`.
fn part_path(output: &Path, part: &str) -> PathBuf {
    let clean: String = part.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect();
    let clean = if clean.is_empty() { "default".to_string() } else { clean };
    let stem = output.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let ext = output.extension().map(|e| e.to_string_lossy().into_owned()).unwrap_or_default();
    output.with_file_name(format!("{stem}_{clean}.{ext}"))
}

/// Converts `input` to `output`, both chosen by extension (see the module docs). The
/// caller has checked that `output` is not `input`; the per-part files are checked here.
pub fn convert(input: &Path, output: &Path, per_part: bool, limits: &Limits) -> Result<()> {
    match (file_kind(input), file_kind(output)) {
        (Some(FileKind::Mesh), Some(FileKind::Mesh)) => {
            if per_part {
                bail!("--per-part is for a surface output (.stl, .obj, .ply)");
            }
            let m = mesh_io::read_mesh_with(input, limits)?;
            for w in mesh_io::dropped_on_write(&m, output) {
                tracing::warn!("{}: {w}", output.display());
            }
            mesh_io::write_mesh(output, &m)?;
            println!(
                "{} -> {}: {} nodes, {} elements, {} element sets, {} node sets, {} surfaces",
                input.display(),
                output.display(),
                m.num_nodes(),
                m.num_cells(),
                m.element_sets.len(),
                m.node_sets.len(),
                m.surfaces.len()
            );
        }
        (Some(FileKind::Mesh), Some(FileKind::Surface)) => {
            let m = mesh_io::read_mesh_with(input, limits)?;
            if per_part {
                let mut inputs = InputFiles::new();
                inputs.add("input", input);
                let parts: Vec<(PathBuf, TriSurface)> = (0..m.part_names.len())
                    .map(|p| (part_path(output, &m.part_names[p]), surface_of(&m, |c| m.cell_part[c] as usize == p)))
                    .filter(|(_, s)| s.num_triangles() > 0)
                    .collect();
                if parts.is_empty() {
                    bail!("{}: no solid or shell elements: nothing to write as a surface", input.display());
                }
                for (p, _) in &parts {
                    inputs.check(p)?;
                }
                for (p, s) in &parts {
                    surface_io::write_surface(p, s)?;
                    println!("{} -> {}: {} triangles", input.display(), p.display(), s.num_triangles());
                }
                return Ok(());
            }
            let s = surface_of(&m, |_| true);
            if s.num_triangles() == 0 {
                bail!("{}: no solid or shell elements: nothing to write as a surface", input.display());
            }
            for w in surface_io::conversion_losses(output, &s) {
                tracing::info!("{}: {w}", output.display());
            }
            surface_io::write_surface(output, &s)?;
            let what = if m.kinds.iter().any(|k| k.is_volume()) { "outer boundary" } else { "shell elements" };
            println!("{} -> {}: {what}, {} triangles", input.display(), output.display(), s.num_triangles());
        }
        (Some(FileKind::Surface), Some(FileKind::Surface)) => {
            if per_part {
                bail!("--per-part is for a volume mesh input");
            }
            let s = surface_io::read_surface_with(input, limits)?;
            for w in surface_io::conversion_losses(output, &s) {
                tracing::info!("{}: {w}", output.display());
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn part_files_are_named_after_the_part() {
        assert_eq!(part_path(Path::new("d/out.stl"), "CALC_1"), Path::new("d/out_CALC_1.stl"));
        assert_eq!(part_path(Path::new("out.ply"), "my part/2"), Path::new("out_my_part_2.ply"));
        assert_eq!(part_path(Path::new("out.obj"), ""), Path::new("out_default.obj"));
    }
}
