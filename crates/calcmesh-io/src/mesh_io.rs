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
