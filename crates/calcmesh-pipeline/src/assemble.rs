//! One calcified heart mesh: the heart mesh untouched plus the calcification.
//!
//! * Every heart node, node id, cell, element id, part, set and surface is copied
//!   unchanged and in the same order (indices `0..#heart` are the heart's).
//! * Calcification nodes that are not heart nodes are appended with ids
//!   `max_node_id + 1, …`; calcification tetrahedra (C3D4, positively oriented) with ids
//!   `max_element_id + 1, …` in the part [`AssembleParams::part`].
//! * Element sets: [`AssembleParams::part`] (all calcification) and `CALC_1 … CALC_n`
//!   (one per kept component, in component order); node set
//!   [`AssembleParams::contact_node_set`] (the heart nodes shared with calcification);
//!   face set [`AssembleParams::contact_surface`]: the calcification-element faces that
//!   are heart-surface faces (an Abaqus element-based `*SURFACE`, faces numbered as in
//!   [`calcmesh_mesh::CellKind::faces`]).
//! * Element set [`AssembleParams::sliver_set`]: the calcification tetrahedra whose
//!   smallest dihedral angle is below [`AssembleParams::sliver_below_deg`], so that they
//!   can be found in Abaqus, CalculiX or ParaView (written only when there is one).

use crate::metrics::HeartIndex;
use crate::tetrahedralize::CalcMesh;
use calcmesh_mesh::mesh::FaceSet;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{CellKind, NamedSet, VolumeMesh};
use serde::{Deserialize, Serialize};

/// Names used by [`assemble`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AssembleParams {
    /// Part and element set of all calcification elements. Default `CALCIFICATION`.
    pub part: String,
    /// Prefix of the per-component element sets. Default `CALC_`.
    pub component_prefix: String,
    /// Node set of contact nodes. Default `CALC_CONTACT_NODES`.
    pub contact_node_set: String,
    /// Element-face surface of the contact faces. Default `CALC_CONTACT`.
    pub contact_surface: String,
    /// Element set of the calcification tetrahedra whose smallest dihedral angle is below
    /// [`AssembleParams::sliver_below_deg`]. Default `CALC_SLIVERS`.
    pub sliver_set: String,
    /// Dihedral angle, degrees, below which a calcification tetrahedron goes into
    /// [`AssembleParams::sliver_set`] and is counted in the report; 0: no set. Default 5
    /// (issue 5's bound on the smallest dihedral angle).
    pub sliver_below_deg: f64,
}

impl Default for AssembleParams {
    fn default() -> Self {
        AssembleParams {
            part: "CALCIFICATION".into(),
            component_prefix: "CALC_".into(),
            contact_node_set: "CALC_CONTACT_NODES".into(),
            contact_surface: "CALC_CONTACT".into(),
            sliver_set: "CALC_SLIVERS".into(),
            sliver_below_deg: 5.0,
        }
    }
}

/// Errors of [`assemble`].
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum AssembleError {
    /// The heart mesh already has a set or part with a name the output needs.
    #[error("the heart mesh already has a set or part called {0:?}; choose other names in the [mesh.assemble] table of the configuration")]
    NameTaken(String),
    /// A calcification tetrahedron is inverted or flat after stitching.
    #[error("calcification tetrahedron {tet} (element id {element_id}) has non-positive volume after stitching")]
    Inverted {
        /// Index in the calcification mesh.
        tet: usize,
        /// Its element id in the output.
        element_id: u64,
    },
}

/// What [`assemble`] added.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct AssembleSummary {
    /// Nodes appended.
    pub new_nodes: usize,
    /// Elements appended.
    pub new_elements: usize,
    /// Heart nodes shared with calcification.
    pub contact_nodes: usize,
    /// Contact faces.
    pub contact_faces: usize,
    /// First new node id (0 when none).
    pub first_node_id: u64,
    /// First new element id (0 when none).
    pub first_element_id: u64,
    /// Elements in [`AssembleParams::sliver_set`].
    pub sliver_elements: usize,
}

/// Appends `calc` to a copy of `heart` (see the [module docs](self)). `index` indexes the
/// heart's wall + leaflet surface (contact faces are faces of that surface).
pub fn assemble(
    heart: &VolumeMesh,
    calc: &CalcMesh,
    index: &HeartIndex<'_>,
    params: &AssembleParams,
) -> Result<(VolumeMesh, AssembleSummary), AssembleError> {
    let mut out = heart.clone();
    if out.offsets.is_empty() {
        out.offsets.push(0);
    }
    let taken = |n: &str| {
        heart.element_sets.iter().any(|s| s.name.eq_ignore_ascii_case(n))
            || heart.node_sets.iter().any(|s| s.name.eq_ignore_ascii_case(n))
            || heart.surfaces.iter().any(|s| s.name.eq_ignore_ascii_case(n))
            || heart.part_names.iter().any(|s| s.eq_ignore_ascii_case(n))
    };
    let n_kept = calc.kept().count();
    let mut names = vec![params.part.clone(), params.contact_node_set.clone(), params.contact_surface.clone()];
    if params.sliver_below_deg > 0.0 {
        names.push(params.sliver_set.clone());
    }
    names.extend((1..=n_kept).map(|i| format!("{}{i}", params.component_prefix)));
    if let Some(n) = names.iter().find(|n| taken(n)) {
        return Err(AssembleError::NameTaken(n.clone()));
    }
    let mut summary = AssembleSummary::default();
    if calc.tets.is_empty() {
        return Ok((out, summary));
    }
    // nodes
    let mut next_id = heart.max_node_id() + 1;
    summary.first_node_id = next_id;
    let map: Vec<u32> = calc
        .nodes
        .iter()
        .zip(&calc.heart_node)
        .map(|(p, &h)| {
            if h != NO_NODE {
                h
            } else {
                let i = out.push_node(next_id, *p);
                next_id += 1;
                i
            }
        })
        .collect();
    summary.new_nodes = out.num_nodes() - heart.num_nodes();
    // elements
    let part = out.part_index(&params.part);
    let first_el = heart.max_cell_id() + 1;
    summary.first_element_id = first_el;
    let mut all = Vec::with_capacity(calc.tets.len());
    let mut per_comp: Vec<Vec<u32>> = vec![Vec::new(); calc.components.len()];
    let mut contact_faces = Vec::new();
    for (ti, t) in calc.tets.iter().enumerate() {
        let next_el = first_el + ti as u64;
        let nodes = t.map(|v| map[v as usize]);
        let p = nodes.map(|v| out.nodes[v as usize]);
        if calcmesh_mesh::tet::orient(p[0], p[1], p[2], p[3]) <= 0.0 {
            return Err(AssembleError::Inverted { tet: ti, element_id: next_el });
        }
        let cell = out.push_cell(CellKind::Tet4, next_el, &nodes, part);
        all.push(cell);
        per_comp[calc.tet_component[ti] as usize].push(cell);
        for (f, lf) in CellKind::Tet4.faces().iter().enumerate() {
            let tri = [nodes[lf[0]], nodes[lf[1]], nodes[lf[2]]];
            let is_heart = [t[lf[0]], t[lf[1]], t[lf[2]]].iter().all(|&v| calc.heart_node[v as usize] != NO_NODE);
            if is_heart && index.is_heart_triangle(tri) {
                contact_faces.push((cell, f as u8));
            }
        }
    }
    summary.new_elements = all.len();
    let slivers: Vec<u32> =
        crate::metrics::sliver_tets(&calc.nodes, &calc.tets, params.sliver_below_deg).iter().map(|&t| all[t]).collect();
    summary.sliver_elements = slivers.len();
    out.element_sets.push(NamedSet { name: params.part.clone(), members: all });
    let mut k = 0;
    for (ci, members) in per_comp.into_iter().enumerate() {
        if calc.components[ci].dropped || members.is_empty() {
            continue;
        }
        k += 1;
        out.element_sets.push(NamedSet { name: format!("{}{k}", params.component_prefix), members });
    }
    let mut contact_nodes: Vec<u32> = calc.heart_node.iter().copied().filter(|&h| h != NO_NODE).collect();
    contact_nodes.sort_unstable();
    contact_nodes.dedup();
    summary.contact_nodes = contact_nodes.len();
    summary.contact_faces = contact_faces.len();
    out.node_sets.push(NamedSet { name: params.contact_node_set.clone(), members: contact_nodes });
    out.surfaces.push(FaceSet { name: params.contact_surface.clone(), faces: contact_faces });
    if !slivers.is_empty() {
        out.element_sets.push(NamedSet { name: params.sliver_set.clone(), members: slivers });
    }
    Ok((out, summary))
}
