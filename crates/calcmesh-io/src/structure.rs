//! The fast structure check that the `.inp` and `.msh` readers run on the mesh they built
//! and their writers on the mesh they are given (the VTK formats use the data scheme's
//! own).

use crate::ids::IdMap;
use crate::IoError;
use calcmesh_mesh::VolumeMesh;
use std::path::Path;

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
        let ids_ok = IdMap::build(&mesh.node_ids).is_ok() && IdMap::build(&mesh.cell_ids).is_ok();
        (cells_ok && nodes_ok && sets_ok && ids_ok).then_some(())
    })();
    if ok.is_some() {
        return Ok(());
    }
    mesh.validate_structure().map_err(|e| IoError::Invalid { path: path.to_path_buf(), source: e })?;
    Ok(())
}
