//! What the tetrahedralize stage gives: the calcification tetrahedra stitched to the heart
//! ([`CalcMesh`]) and what happened to each solid ([`ComponentInfo`]).

use crate::dmtet::CalcSurface;
use crate::improve::{ImproveReport, InteriorStats, NudgeStats, PeelStats, SliverFlipStats, SmoothStats};
use crate::report::StageReport;
use calcmesh_mesh::surface::NO_NODE;
use serde::{Deserialize, Serialize};

/// What happened to one component.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ComponentInfo {
    /// Leaflet (0–2) with the lowest mean symmetric chamfer distance, `None` without leaflets.
    pub leaflet: Option<u8>,
    /// Mean symmetric chamfer distance to each leaflet, mm.
    pub chamfer_mm: Vec<f64>,
    /// Surface triangles.
    pub surface_triangles: usize,
    /// Cavity surfaces meshed with it (calcification around a void or tissue).
    pub cavities: usize,
    /// Tetrahedra made (0 when TetGen failed or the component was dropped).
    pub tets: usize,
    /// Nodes merged with heart nodes.
    pub merged_nodes: usize,
    /// Of those, merged by DESIGN.md's proximity rule rather than by DMTet's tag.
    pub proximity_merges: usize,
    /// Merged nodes that belong neither to the assigned leaflet nor to the wall.
    pub other_part_contacts: usize,
    /// Switches that worked.
    pub switches: Option<String>,
    /// What [`crate::improve::interior`] did to TetGen's tetrahedra.
    pub improve: InteriorStats,
    /// What [`crate::improve::nudge`] moved.
    pub nudge: NudgeStats,
    /// What [`crate::improve::peel`] took off.
    pub peel: PeelStats,
    /// What [`crate::improve::sliver_flips`] flipped.
    pub flips: SliverFlipStats,
    /// What [`crate::improve::surface_smooth`] moved.
    pub smooth: SmoothStats,
    /// A solid with cavities whose peeled or nudged surface could not be split back into
    /// its members (a face peeling added was joined to two of them): kept as it was before
    /// peeling.
    pub unsplit: bool,
    /// TetGen's error when every try failed (the last try's, as `TetgenFailure` displays it).
    pub tetgen_error: Option<String>,
    /// Left out: no merged node, or TetGen failed.
    pub dropped: bool,
}

impl ComponentInfo {
    /// Records what the improvement passes did.
    pub(super) fn set_improve(&mut self, r: &ImproveReport) {
        self.improve = r.interior;
        self.peel = r.peel;
        self.nudge = r.nudge;
        self.flips = r.flips;
        self.smooth = r.smooth;
    }
}

/// Calcification tetrahedra ready to be appended to the heart mesh.
///
/// Shapes: `nodes`, `heart_node` #N (new nodes only carry their own coordinates; a node
/// with `heart_node[i] != NO_NODE` *is* that heart node and is not added); `tets` #T
/// positive, with `tet_component` #T (index into `components`).
#[derive(Clone, Debug, Default)]
pub struct CalcMesh {
    /// Node coordinates, mm (heart coordinates for merged nodes).
    pub nodes: Vec<[f64; 3]>,
    /// The heart node each node merges with, or [`NO_NODE`].
    pub heart_node: Vec<u32>,
    /// Positively oriented tetrahedra.
    pub tets: Vec<[u32; 4]>,
    /// Component per tetrahedron.
    pub tet_component: Vec<u32>,
    /// One entry per solid (a DMTet outer component with its cavities), dropped ones included.
    pub components: Vec<ComponentInfo>,
    /// Timings, counts, warnings.
    pub report: StageReport,
    /// `(component index, its surface)` for every component whose solid was peeled or
    /// whose free vertices moved ([`crate::improve`]): the boundary of its tetrahedra,
    /// which replaces the input surface ([`CalcMesh::final_components`]).
    pub peeled_surfaces: Vec<(usize, CalcSurface)>,
}

impl CalcMesh {
    /// `comps` (the surfaces that were tetrahedralised) with the peeled ones replaced:
    /// the surfaces the mesh's tetrahedra bound.
    pub fn final_components(&self, comps: &[CalcSurface]) -> Vec<CalcSurface> {
        let mut out = comps.to_vec();
        for (i, c) in &self.peeled_surfaces {
            out[*i] = c.clone();
        }
        out
    }

    /// Kept components (not dropped).
    pub fn kept(&self) -> impl Iterator<Item = (usize, &ComponentInfo)> {
        self.components.iter().enumerate().filter(|(_, c)| !c.dropped)
    }

    /// Number of distinct heart nodes used.
    pub fn merged_nodes(&self) -> usize {
        let mut v: Vec<u32> = self.heart_node.iter().copied().filter(|&n| n != NO_NODE).collect();
        v.sort_unstable();
        v.dedup();
        v.len()
    }

    /// True when some component could not be tetrahedralised.
    pub fn any_tetgen_failure(&self) -> bool {
        self.components.iter().any(|c| c.tetgen_error.is_some())
    }
}
