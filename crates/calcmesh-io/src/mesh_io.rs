//! Volume-mesh files by extension: one entry point for every mesh format.
//!
//! | extension | format | read | write |
//! |---|---|---|---|
//! | `.inp` | Abaqus / CalculiX input ([`crate::inp`]) | yes | yes |
//! | `.msh` | Gmsh MSH 4.1, ASCII or binary ([`crate::msh`]) | yes | yes (ASCII) |
//! | `.vtu` | VTK XML unstructured grid ([`crate::vtu`]) | yes | yes |
//! | `.vtk` | VTK legacy unstructured grid ([`crate::vtk`]) | yes | yes (binary) |
//!
//! Extensions are matched case-insensitively. Anything else is an
//! [`IoError::UnknownFormat`] listing the accepted extensions.

use crate::limits::Limits;
use crate::IoError;
use calcmesh_mesh::VolumeMesh;
use std::path::Path;

/// The mesh formats calcmesh reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MeshFormat {
    /// Abaqus / CalculiX `.inp`.
    Inp,
    /// Gmsh `.msh` 4.1.
    Msh,
    /// VTK XML `.vtu`.
    Vtu,
    /// VTK legacy `.vtk`.
    Vtk,
}

/// The accepted extensions, for error messages.
pub const MESH_EXTENSIONS: &str = ".inp, .msh, .vtu, .vtk";

impl MeshFormat {
    /// The format named by `path`'s extension.
    pub fn from_path(path: &Path) -> Result<MeshFormat, IoError> {
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        match ext.as_str() {
            "inp" => Ok(MeshFormat::Inp),
            "msh" => Ok(MeshFormat::Msh),
            "vtu" => Ok(MeshFormat::Vtu),
            "vtk" => Ok(MeshFormat::Vtk),
            _ => Err(IoError::UnknownFormat { path: path.to_path_buf(), expected: MESH_EXTENSIONS }),
        }
    }

    /// The usual extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            MeshFormat::Inp => "inp",
            MeshFormat::Msh => "msh",
            MeshFormat::Vtu => "vtu",
            MeshFormat::Vtk => "vtk",
        }
    }
}

/// Reads a volume mesh, choosing the reader by extension.
pub fn read_mesh(path: &Path) -> Result<VolumeMesh, IoError> {
    read_mesh_with(path, &Limits::default())
}

/// [`read_mesh`] within a memory budget ([`crate::limits`]).
pub fn read_mesh_with(path: &Path, limits: &Limits) -> Result<VolumeMesh, IoError> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Inp => crate::inp::read_inp_with(path, limits).map(|(m, _)| m),
        MeshFormat::Msh => crate::msh::read_msh_with(path, limits),
        MeshFormat::Vtu => crate::vtu::read_vtu_with(path, limits),
        MeshFormat::Vtk => crate::vtk::read_vtk_with(path, limits),
    }
}

/// Decodes a mesh held in memory as if it were the file `path` (the extension picks the
/// format; `*INCLUDE`s are looked up beside it), within `limits`.
pub fn mesh_from_bytes(path: &Path, bytes: &[u8], limits: &Limits) -> Result<VolumeMesh, IoError> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Inp => crate::inp::parse_inp(path, bytes, limits).map(|(m, _)| m),
        MeshFormat::Msh => crate::msh::parse_msh_with(path, bytes, limits),
        MeshFormat::Vtu => crate::vtu::vtu_from_bytes(path, bytes, limits),
        MeshFormat::Vtk => crate::vtk::vtk_from_bytes(path, bytes, limits),
    }
}

/// What writing `mesh` to `path` would not keep, or keep only for some readers, one
/// sentence each for the user (empty when nothing is lost; `.inp` keeps everything
/// calcmesh reads). The per-format lists are each writer's `conversion_losses`.
pub fn dropped_on_write(mesh: &VolumeMesh, path: &Path) -> Vec<String> {
    match MeshFormat::from_path(path) {
        Ok(MeshFormat::Inp) | Err(_) => Vec::new(),
        Ok(MeshFormat::Msh) => crate::msh::conversion_losses(mesh),
        Ok(MeshFormat::Vtu) => crate::vtu::conversion_losses(mesh),
        Ok(MeshFormat::Vtk) => crate::vtk::conversion_losses(mesh),
    }
}

/// Writes a volume mesh, choosing the writer by extension (atomically).
pub fn write_mesh(path: &Path, mesh: &VolumeMesh) -> Result<(), IoError> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Inp => crate::inp::write_inp(path, mesh),
        MeshFormat::Msh => crate::msh::write_msh(path, mesh),
        MeshFormat::Vtu => crate::vtu::write_vtu(path, mesh),
        // binary legacy: smaller and much faster for big meshes; ParaView and meshio read it
        MeshFormat::Vtk => crate::vtk::write_vtk(path, mesh, true),
    }
}

/// [`VolumeMesh::validate_structure`], fast: the common case (a valid mesh) is checked
/// in parallel with dense id tables; only when something is wrong is the data model's
/// own check run, for its exact error. Readers call it on what they built, writers on
/// what they are given (so a bad index is an error, not a panic).
pub(crate) fn check_structure(path: &Path, mesh: &VolumeMesh) -> Result<(), IoError> {
    use rayon::prelude::*;
    let nc = mesh.num_cells();
    let nn = mesh.num_nodes();
    let ok = (|| {
        if mesh.node_ids.len() != nn
            || mesh.cell_ids.len() != nc
            || mesh.cell_part.len() != nc
            || mesh.offsets.len() != nc + 1
            || *mesh.offsets.last()? as usize != mesh.connectivity.len()
        {
            return None;
        }
        let np = mesh.part_names.len() as u32;
        let cells_ok = (0..nc).into_par_iter().all(|c| {
            let (a, b) = (mesh.offsets[c] as usize, mesh.offsets[c + 1] as usize);
            if b < a || b > mesh.connectivity.len() || b - a != mesh.kinds[c].num_nodes() || mesh.cell_part[c] >= np {
                return false;
            }
            let cell = &mesh.connectivity[a..b];
            cell.iter().enumerate().all(|(k, &n)| (n as usize) < nn && !cell[..k].contains(&n))
        });
        let nodes_ok = mesh.nodes.par_iter().all(|p| p.iter().all(|x| x.is_finite()));
        let sets_ok = mesh.element_sets.iter().all(|s| s.members.iter().all(|&m| (m as usize) < nc))
            && mesh.node_sets.iter().all(|s| s.members.iter().all(|&m| (m as usize) < nn))
            && mesh.surfaces.iter().all(|s| s.faces.iter().all(|&(c, _)| (c as usize) < nc));
        let ids_ok =
            crate::inp::IdMap::build(&mesh.node_ids).is_ok() && crate::inp::IdMap::build(&mesh.cell_ids).is_ok();
        (cells_ok && nodes_ok && sets_ok && ids_ok).then_some(())
    })();
    if ok.is_some() {
        return Ok(());
    }
    mesh.validate_structure().map_err(|e| IoError::Invalid { path: path.to_path_buf(), source: e })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_from_extension() {
        assert_eq!(MeshFormat::from_path(Path::new("a/B.INP")).unwrap(), MeshFormat::Inp);
        assert_eq!(MeshFormat::from_path(Path::new("x.msh")).unwrap(), MeshFormat::Msh);
        assert_eq!(MeshFormat::from_path(Path::new("x.vtu")).unwrap(), MeshFormat::Vtu);
        assert_eq!(MeshFormat::from_path(Path::new("x.vtk")).unwrap(), MeshFormat::Vtk);
        let e = MeshFormat::from_path(Path::new("mesh.stl")).unwrap_err();
        assert!(matches!(e, IoError::UnknownFormat { .. }));
        let s = e.to_string();
        assert!(s.contains("mesh.stl") && s.contains(".inp") && s.contains(".vtu"), "{s}");
        assert!(MeshFormat::from_path(Path::new("noext")).is_err());
    }

    #[test]
    fn a_directory_is_refused_by_name() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("dir.inp");
        std::fs::create_dir(&p).unwrap();
        let s = read_mesh(&p).unwrap_err().to_string();
        assert!(s.contains("dir.inp") && s.contains("directory"), "{s}");
    }
}
