//! Calcification tetrahedra and node stitching (paper: `M_ca2 ← TetGen(S_ca2)`,
//! Algorithm 1; DESIGN.md "tetrahedralize").
//!
//! # TetGen
//! Each closed component from [`crate::dmtet`] is tetrahedralised on its own with
//! `-pYq<ratio>/<angle>O<level>/7` (boundary preserved: every surface triangle, in
//! particular every contact triangle, is a tetrahedron face and no Steiner point lands on
//! the surface; radius–edge and dihedral bounds; TetGen's mesh optimisation). When TetGen
//! fails the call is repeated with the looser `-pYq1.6`, then without bounds (`-pY`); a
//! component that still fails is reported and left out (the success flag is then false). Components run
//! in parallel (every TetGen call has its own process).
//!
//! A component with a negative enclosed volume is a cavity (calcification around a void or
//! a piece of tissue, [`CalcSurface::solid`]); it is meshed in one PLC with its enclosing
//! component, and the tetrahedra TetGen puts into the cavity are removed (regions
//! between PLC faces, exact crossing-number test).
//!
//! # After TetGen
//! Each solid's tetrahedra are improved ([`crate::improve`]: flips and smoothing of the
//! interior, peeling of boundary slivers, nudging of the slivers' free corners, sliver
//! flips, smoothing of the surface for the scaled Jacobian). Peeling and the moves change
//! the solid's surface: the new one is in [`CalcMesh::peeled_surfaces`], and
//! [`CalcMesh::final_components`] gives the surfaces the tetrahedra bound (what the
//! metrics measure and what is written out). Where a contact face was peeled, its heart
//! nodes stay shared through the faces and elements they are still on; the report counts
//! the contact faces peeled. A solid with cavities is improved as one surface (all its
//! members), which is then split back into its members by where each triangle came from,
//! a face that peeling added going with the faces it is joined to; were an added face ever
//! joined to two members, the solid is kept as it was before peeling (warning
//! `cavity_solid_unpeeled`).
//!
//! # Stitching
//! * Each component is assigned to the leaflet with the lowest mean symmetric chamfer
//!   distance between its surface and the leaflet's surface (the paper's grouping; used
//!   for `CALC_*` naming and the report).
//! * Contact: a surface vertex that DMTet tagged with a heart node *is* that node (same
//!   coordinates bit for bit), whichever part the node belongs to. DESIGN.md's rule —
//!   nodes within `merge_tolerance` (1e−3 mm) of a node of the assigned leaflet or of the
//!   wall become that node — is applied on top to untagged nodes (it finds nothing on
//!   DMTet output; the report counts what it merges). Merging by tag rather than only to
//!   the assigned leaflet is deliberate: a calcification that bridges two leaflets must
//!   share nodes with both, else the contact with the second leaflet would be a crack.
//! * Components with no merged node float free of the heart; they are dropped and counted.

use crate::dmtet::CalcSurface;
use crate::improve::{ImproveParams, TissueGuard};
use crate::parts::CellRoles;
use crate::report::StageReport;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::{topology, TriSurface, VolumeMesh};
use rayon::prelude::*;
use std::sync::OnceLock;
use std::time::Instant;

mod output;
mod params;
mod solids;
mod stitch;
mod tetgen;

pub use output::{CalcMesh, ComponentInfo};
pub use params::{LegacyImproveKeys, TetError, TetgenParams};
pub(crate) use solids::{solid_plc, solids};
pub(crate) use tetgen::{run_tetgen, TetRun};
pub use tetgen::{TetgenFailure, TryError};

/// What the stages after the background need of the whole heart, each built once when
/// first asked for: the guard of the improvement's moves (the heart's boundary), the
/// leaflets' and the wall's surfaces for the stitching, and the wall + leaflet boundary
/// with its BVH for the remeshing. Their cost grows with the heart mesh, not with the
/// calcification, so `mesh` builds them ([`HeartContext::prebuild`]) beside the background
/// and DMTet, on the helper thread of [`crate::side`]: the background's TetGen run, in a
/// child process, leaves cores idle.
pub(crate) struct HeartContext<'h> {
    pub(crate) heart: &'h VolumeMesh,
    pub(crate) roles: &'h CellRoles,
    guard: TissueGuard<'h>,
    parts: OnceLock<stitch::PartIndex>,
    valve: OnceLock<(TriSurface, TriangleBvh)>,
}

impl<'h> HeartContext<'h> {
    /// Nothing is built yet; `merge_tolerance_mm` is the stitching tolerance
    /// ([`TetgenParams::merge_tolerance_mm`]).
    pub(crate) fn new(heart: &'h VolumeMesh, roles: &'h CellRoles, merge_tolerance_mm: f64) -> Self {
        HeartContext {
            heart,
            roles,
            guard: TissueGuard::new(heart, merge_tolerance_mm),
            parts: OnceLock::new(),
            valve: OnceLock::new(),
        }
    }

    /// Builds everything now, in parallel (the wall + leaflet boundary only `with_valve`:
    /// only the remeshing uses it).
    pub(crate) fn prebuild(&self, with_valve: bool) {
        rayon::join(|| rayon::join(|| self.parts(), || self.guard.prepare()), || with_valve.then(|| self.valve()));
    }

    fn parts(&self) -> &stitch::PartIndex {
        self.parts.get_or_init(|| stitch::part_index(self.heart, self.roles))
    }

    /// The wall + leaflet boundary surface (`vertex_node` = heart nodes) and its BVH.
    pub(crate) fn valve(&self) -> &(TriSurface, TriangleBvh) {
        self.valve.get_or_init(|| {
            let roles = &self.roles.roles;
            let s = topology::boundary_surface(self.heart, |c| roles.get(c).is_some_and(|r| r.is_valve_tissue()));
            let bvh = TriangleBvh::new(&s);
            (s, bvh)
        })
    }
}

/// Tetrahedralises every solid (an outer component with its cavities) and stitches it to
/// the heart (see the [module docs](self)).
pub fn tetrahedralize(
    comps: &[CalcSurface],
    heart: &VolumeMesh,
    roles: &CellRoles,
    params: &TetgenParams,
    improve: &ImproveParams,
) -> Result<CalcMesh, TetError> {
    let heart = HeartContext::new(heart, roles, params.merge_tolerance_mm);
    tetrahedralize_with(comps, &heart, params, improve, None)
}

/// [`tetrahedralize`] with the TetGen outcomes of the solids ([`solids`] order) already
/// computed (by the remeshing, which tetrahedralises every candidate): only the leaflet
/// assignment, the improvement and the stitching run.
pub(crate) fn tetrahedralize_with(
    comps: &[CalcSurface],
    ctx: &HeartContext<'_>,
    params: &TetgenParams,
    improve: &ImproveParams,
    runs: Option<Vec<TetRun>>,
) -> Result<CalcMesh, TetError> {
    let _span = tracing::info_span!("tetrahedralize").entered();
    let t0 = Instant::now();
    params.validate()?;
    improve.validate()?;
    let mut report = StageReport::new("tetrahedralize");
    let t = Instant::now();
    let heart = ctx.heart;
    let parts = ctx.parts();
    report.step("part_index", t);
    let t = Instant::now();
    let solids = solids(comps);
    let surfaces: Vec<TriSurface> = solids.iter().map(|m| solid_plc(comps, m)).collect();
    let runs: Vec<TetRun> = match runs {
        Some(r) if r.len() == solids.len() => r,
        _ => surfaces.par_iter().zip(&solids).map(|(s, m)| run_tetgen(s, params, m.len() > 1)).collect(),
    };
    // the heart's surface, for the guard of the moves: built when a move is first tested
    // (or already, by HeartContext::prebuild)
    let guard = &ctx.guard;
    let results: Vec<SolidResult> = surfaces
        .par_iter()
        .zip(&solids)
        .zip(runs.into_par_iter())
        .map(|((surface, members), run)| solid_result(surface, members, run, comps, parts, guard, improve))
        .collect();
    report.step("tetgen", t);
    let t = Instant::now();
    let mut mesh = CalcMesh::default();
    for (ci, (r, surface)) in results.into_iter().zip(&surfaces).enumerate() {
        // the surface whose vertices come first in the points: for the heart-node tags
        let surface = match r.surface {
            Some(c) => std::borrow::Cow::Owned(c.surface),
            None => std::borrow::Cow::Borrowed(surface),
        };
        mesh.peeled_surfaces.extend(r.finals);
        let Some(out) = r.out else {
            report.warn(
                "tetgen_failed",
                format!(
                    "component {ci} ({} triangles) could not be tetrahedralised and is left out: {}",
                    r.info.surface_triangles,
                    r.info.tetgen_error.as_deref().unwrap_or("")
                ),
            );
            mesh.components.push(r.info);
            continue;
        };
        stitch::append_solid(
            &mut mesh,
            r.info,
            &out.points,
            &out.tets,
            &surface,
            parts,
            heart,
            params.merge_tolerance_mm,
        );
    }
    report.step("stitch", t);
    summarize(&mut report, &mesh, comps.len(), solids.len());
    report.finish(t0);
    mesh.report = report;
    Ok(mesh)
}

/// One solid after TetGen, the improvement and the split into its members.
struct SolidResult {
    info: ComponentInfo,
    /// Its tetrahedra; `None` when TetGen failed.
    out: Option<calcmesh_tetgen::TetOutput>,
    /// Its surface when the improvement changed it (vertices first in `out`'s points).
    surface: Option<CalcSurface>,
    /// The new surfaces of its members, `(component index, surface)`.
    finals: Vec<(usize, CalcSurface)>,
}

/// The leaflet assignment and, when TetGen succeeded, the improvement of one solid
/// (`surface`: its PLC; `members`: its components).
fn solid_result(
    surface: &TriSurface,
    members: &[usize],
    run: TetRun,
    comps: &[CalcSurface],
    parts: &stitch::PartIndex,
    guard: &TissueGuard<'_>,
    improve: &ImproveParams,
) -> SolidResult {
    let mut info =
        ComponentInfo { surface_triangles: surface.num_triangles(), cavities: members.len() - 1, ..Default::default() };
    stitch::assign_leaflet(&mut info, surface, parts);
    match run {
        Ok((mut out, sw)) => {
            info.switches = Some(sw);
            out.neighbors = None;
            let (surface, finals) = solids::improve_solid(&mut out, &mut info, comps, members, guard, improve);
            SolidResult { info, out: Some(out), surface, finals }
        }
        Err(e) => {
            info.tetgen_error = Some(e.to_string());
            info.dropped = true;
            SolidResult { info, out: None, surface: None, finals: Vec::new() }
        }
    }
}

/// The stage's warnings and counts.
fn summarize(report: &mut StageReport, mesh: &CalcMesh, components: usize, solids: usize) {
    let dropped_free = mesh.components.iter().filter(|c| c.dropped && c.tetgen_error.is_none()).count();
    if dropped_free > 0 {
        report.warn(
            "dropped_free_components",
            format!("{dropped_free} component(s) touch no heart node and were dropped"),
        );
    }
    let unsplit = mesh.components.iter().filter(|c| c.unsplit).count();
    if unsplit > 0 {
        report.warn(
            "cavity_solid_unpeeled",
            format!(
                "{unsplit} solid(s) with cavities kept as TetGen made them: peeling would have joined a cavity to \
                 the outer surface"
            ),
        );
    }
    let prox: usize = mesh.components.iter().map(|c| c.proximity_merges).sum();
    if prox > 0 {
        report.warn("proximity_merges", format!("{prox} untagged node(s) merged by the 1e-3 mm rule"));
    }
    report.count("components", components);
    report.count("solids", solids);
    report.count("components_kept", mesh.kept().count());
    report.count("components_dropped_free", dropped_free);
    report.count("components_tetgen_failed", mesh.components.iter().filter(|c| c.tetgen_error.is_some()).count());
    report.count("tets", mesh.tets.len());
    report.count("merged_nodes", mesh.merged_nodes());
    report.count("proximity_merges", prox);
    let kept = || mesh.components.iter().filter(|c| !c.dropped);
    report.count("improve_moves", kept().map(|c| c.improve.moves).sum());
    report.count("improve_flips", kept().map(|c| c.improve.flips23 + c.improve.flips32).sum());
    report.value("improve_seconds", kept().map(|c| c.improve.seconds).sum());
    report.count("peeled_tets", kept().map(|c| c.peel.peeled).sum());
    report.count("peeled_surface_faces", kept().map(|c| c.peel.surface_faces_removed).sum());
    report.count("peeled_contact_faces", kept().map(|c| c.peel.contact_faces_removed).sum());
    report.value("peeled_volume_mm3", kept().map(|c| c.peel.volume_mm3).sum());
    report.count("nudge_moves", kept().map(|c| c.nudge.moves).sum());
    report.value("nudge_max_move_mm", kept().map(|c| c.nudge.max_move_mm).fold(0.0, f64::max));
    report.count("nudge_reverted_solids", kept().filter(|c| c.nudge.reverted).count());
    report.count("sliver_flips", kept().map(|c| c.flips.flips23 + c.flips.edge_removals).sum());
    report.count("smooth_moves", kept().map(|c| c.smooth.moves).sum());
    report.value("smooth_max_move_mm", kept().map(|c| c.smooth.max_move_mm).fold(0.0, f64::max));
    report.count("smooth_reverted_solids", kept().filter(|c| c.smooth.reverted).count());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_peel_and_nudge_parameters_are_named() {
        let roles = CellRoles { roles: Vec::new(), matched: Vec::new(), conflicts: 0 };
        let tet = TetgenParams::default();
        for (p, field) in [
            (ImproveParams { peel_below_deg: 45.0, ..Default::default() }, "peel_below_deg"),
            (ImproveParams { peel_below_deg: f64::NAN, ..Default::default() }, "peel_below_deg"),
            (ImproveParams { peel_max_volume_fraction: 0.9, ..Default::default() }, "peel_max_volume_fraction"),
            (ImproveParams { peel_max_volume_fraction: -0.1, ..Default::default() }, "peel_max_volume_fraction"),
            (ImproveParams { nudge_below_deg: 31.0, ..Default::default() }, "nudge_below_deg"),
            (ImproveParams { nudge_below_deg: f64::NAN, ..Default::default() }, "nudge_below_deg"),
            (ImproveParams { nudge_max_move_fraction: 0.6, ..Default::default() }, "nudge_max_move_fraction"),
            (ImproveParams { flip_below_deg: 31.0, ..Default::default() }, "flip_below_deg"),
            (ImproveParams { flip_below_deg: f64::NAN, ..Default::default() }, "flip_below_deg"),
            (ImproveParams { smooth_sweeps: 51, ..Default::default() }, "smooth_sweeps"),
        ] {
            let e = tetrahedralize(&[], &VolumeMesh::default(), &roles, &tet, &p).unwrap_err();
            assert!(e.to_string().contains(field), "{e}");
        }
        assert!(tetrahedralize(&[], &VolumeMesh::default(), &roles, &tet, &ImproveParams::default()).is_ok());
    }
}
