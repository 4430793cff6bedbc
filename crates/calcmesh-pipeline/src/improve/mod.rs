//! Quality improvement of one solid's TetGen mesh, between TetGen and the stitching
//! (issue 5: mean scaled Jacobian, minimum dihedral angle): one schedule of five passes,
//! one file each.
//!
//! | pass | what moves | what it raises |
//! |---|---|---|
//! | [`interior`] | 2–3 / 3–2 flips and smoothing of TetGen's interior points | mean scaled Jacobian |
//! | [`peel`] | boundary slivers taken off the solid | minimum dihedral angle |
//! | [`nudge`] | free-surface and interior corners of the slivers left | minimum dihedral angle |
//! | [`sliver_flips`] | 2–3 flips and edge removals of the slivers still left | minimum dihedral angle |
//! | [`surface_smooth`] | free-surface vertices along the surface, interior points | mean scaled Jacobian |
//!
//! # Schedule ([`improve_solid`])
//! The interior pass first, then peeling, then rounds of nudging and sliver flips (up to
//! [`NUDGE_FLIP_ROUNDS`]: another round runs only when the last one's flips changed
//! something, since a flip leaves new corners to move), then the surface smoothing. Each
//! pass is turned off by its parameter set to 0 ([`ImproveParams`]).
//!
//! # What never changes
//! Heart nodes and contact faces keep their coordinates bit for bit, and every pass keeps
//! the tetrahedra positive. Peeling changes the solid's surface and the moving passes move
//! its free vertices: the schedule then returns the new surface ([`Improved::surface`]),
//! whose vertices come first in the points. A move of a free-surface vertex towards the
//! heart surface must stop short of it ([`TissueGuard`]), and when the surface a moving
//! pass left intersects itself, every point goes back to where it was before that pass.
//!
//! The passes work on one solid and know nothing of TetGen or of the stitching:
//! [`crate::dmtet`]'s surfaces and `calcmesh-mesh` are all they use.

pub mod common;
mod flips;
pub mod interior;
mod moves;
pub mod nudge;
pub mod peel;
pub mod sliver_flips;
pub mod surface_smooth;

pub use common::J_KEEP;
pub use interior::InteriorStats;
pub use nudge::NudgeStats;
pub use peel::PeelStats;
pub use sliver_flips::SliverFlipStats;
pub use surface_smooth::SmoothStats;

use crate::dmtet::CalcSurface;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{topology, TriSurface, VolumeMesh};
use common::PassStats;
use serde::{Deserialize, Serialize};
use std::sync::OnceLock;

/// Parameters of [`improve_solid`]; the `[mesh.improve]` table of a config file. A pass
/// whose bound or count is 0 is off.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ImproveParams {
    /// Rounds of flips and smoothing of TetGen's interior ([`interior`]). Default 2 (more
    /// rounds gain nothing).
    pub interior_passes: usize,
    /// Boundary slivers whose smallest dihedral angle is below this, degrees, are peeled
    /// off the solid ([`peel`]). Default 5.
    pub peel_below_deg: f64,
    /// The most volume peeling may take from a solid, as a fraction of it. Default 0.05.
    pub peel_max_volume_fraction: f64,
    /// The free-surface and interior corners of tetrahedra whose smallest dihedral angle is
    /// still below this after peeling, degrees, are nudged off them ([`nudge`]). Default
    /// 10: a higher bound costs Dice and |J| for the angle.
    pub nudge_below_deg: f64,
    /// The farthest a nudged or smoothed surface vertex moves in one step, as a fraction
    /// of the mean length of its surface edges. Default 0.1: longer steps let the
    /// vertices drift farther from the segmentation for little gain.
    pub nudge_max_move_fraction: f64,
    /// After nudging, the tetrahedra whose smallest dihedral angle is still below this,
    /// degrees, get 2–3 flips and edge removals that raise it ([`sliver_flips`]). Default
    /// 10.
    pub flip_below_deg: f64,
    /// Sweeps of the smoothing for the scaled Jacobian at the end ([`surface_smooth`]).
    /// Default 4.
    pub smooth_sweeps: usize,
}

impl Default for ImproveParams {
    fn default() -> Self {
        ImproveParams {
            interior_passes: 2,
            peel_below_deg: 5.0,
            peel_max_volume_fraction: 0.05,
            nudge_below_deg: 10.0,
            nudge_max_move_fraction: 0.1,
            flip_below_deg: 10.0,
            smooth_sweeps: 4,
        }
    }
}

impl ImproveParams {
    /// Checks every parameter's range, so a caller can refuse a bad configuration before
    /// any work.
    pub fn validate(&self) -> Result<(), ImproveError> {
        crate::params::at_most("interior_passes", self.interior_passes, 100).map_err(ImproveError::BadParams)?;
        for (name, value, hi, off) in [
            ("peel_below_deg", self.peel_below_deg, 30.0, " (0 turns peeling off)"),
            ("peel_max_volume_fraction", self.peel_max_volume_fraction, 0.5, ""),
            ("nudge_below_deg", self.nudge_below_deg, 30.0, " (0 turns nudging off)"),
            ("nudge_max_move_fraction", self.nudge_max_move_fraction, 0.5, ""),
            ("flip_below_deg", self.flip_below_deg, 30.0, " (0 turns the sliver flips off)"),
            ("smooth_sweeps", self.smooth_sweeps as f64, 50.0, " (0 turns the smoothing off)"),
        ] {
            if !(0.0..=hi).contains(&value) {
                return Err(ImproveError::BadParams(format!("{name} {value} must be in 0–{hi}{off}")));
            }
        }
        Ok(())
    }
}

/// Errors of the improvement's parameters.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ImproveError {
    /// Parameters out of range.
    #[error("invalid improve parameter: {0}")]
    BadParams(String),
}

/// What each pass of [`improve_solid`] did to one solid.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImproveReport {
    /// [`interior`].
    pub interior: InteriorStats,
    /// [`peel`].
    pub peel: PeelStats,
    /// [`nudge`], its rounds together.
    pub nudge: NudgeStats,
    /// [`sliver_flips`], its rounds together.
    pub flips: SliverFlipStats,
    /// [`surface_smooth`].
    pub smooth: SmoothStats,
}

/// A solid's points and tetrahedra.
pub type SolidMesh = (Vec<[f64; 3]>, Vec<[u32; 4]>);

/// One solid after [`improve_solid`] (its points and tetrahedra were changed in place).
#[derive(Clone, Debug, Default)]
pub struct Improved {
    /// What the passes did.
    pub report: ImproveReport,
    /// The solid's surface when peeling or a move changed it (its vertices first in the
    /// points), else `None`: the input surface bounds the tetrahedra.
    pub surface: Option<CalcSurface>,
    /// Per triangle of the input surface: still a boundary face after peeling (empty when
    /// peeling was off).
    pub kept: Vec<bool>,
    /// The points and tetrahedra as they were before peeling, when asked for.
    pub before_peel: Option<SolidMesh>,
}

/// Rounds of nudging and sliver flips at most (another one runs only when the last one's
/// flips changed something).
pub const NUDGE_FLIP_ROUNDS: usize = 4;

/// The heart surface a moved free-surface vertex must not reach: a move must stay within
/// the ball around the vertex that is clear of it, ending at least ten stitching
/// tolerances short of it (a vertex that close would be merged with a heart node), or go
/// away from it without crossing it (a step that only gains distance could jump through
/// the surface into the tissue). Its BVH is built when a move is first tested.
pub struct TissueGuard<'h> {
    heart: &'h VolumeMesh,
    surface: OnceLock<TriangleBvh>,
    merge_tolerance_mm: f64,
}

impl<'h> TissueGuard<'h> {
    /// The guard of `heart`'s surface with the stitching tolerance `merge_tolerance_mm`.
    pub fn new(heart: &'h VolumeMesh, merge_tolerance_mm: f64) -> Self {
        TissueGuard { heart, surface: OnceLock::new(), merge_tolerance_mm }
    }

    /// Builds the surface's BVH now (otherwise the first [`Self::clear`] does).
    pub fn prepare(&self) -> &TriangleBvh {
        self.surface.get_or_init(|| TriangleBvh::new(&topology::boundary_surface(self.heart, |_| true)))
    }

    /// Whether a vertex may move from `from` to `to`.
    fn clear(&self, from: [f64; 3], to: [f64; 3]) -> bool {
        let tissue = self.prepare();
        let d0 = tissue.distance(from);
        let step = calcmesh_mesh::quality::norm(calcmesh_mesh::quality::sub(to, from));
        step < d0 - 10.0 * self.merge_tolerance_mm || tissue.distance(to) >= d0 && !tissue.intersects_segment(from, to)
    }
}

/// Improves one solid's tetrahedra in place (see the [module docs](self)): `whole` is the
/// solid's surface (an outer component with its cavities as one surface), whose vertices
/// come first in `points`. With `keep_before_peel`, the points and tetrahedra as they were
/// before peeling come back too (a caller that may have to undo peeling keeps them).
pub fn improve_solid(
    points: &mut Vec<[f64; 3]>,
    tets: &mut Vec<[u32; 4]>,
    whole: &CalcSurface,
    guard: &TissueGuard<'_>,
    params: &ImproveParams,
    keep_before_peel: bool,
) -> Improved {
    let mut report = ImproveReport {
        interior: interior::improve_interior(
            points,
            tets,
            &whole.surface.triangles,
            whole.surface.num_vertices(),
            params.interior_passes,
        ),
        ..Default::default()
    };
    let before_peel = keep_before_peel.then(|| (points.clone(), tets.clone()));
    let (mut surface, kept) = peel_pass(points, tets, whole, params, &mut report);
    nudge_flip_rounds(points, tets, &mut surface, whole, guard, params, &mut report);
    if params.smooth_sweeps > 0 {
        // never below the sliver bound of nudging and the flips
        let keep_deg = params.nudge_below_deg.max(params.flip_below_deg);
        let tets = &*tets;
        report.smooth = surface_pass(points, &mut surface, whole, guard, |points, s, movable, clear| {
            surface_smooth::smooth(
                points,
                tets,
                &s.triangles,
                movable,
                params.smooth_sweeps,
                params.nudge_max_move_fraction,
                keep_deg,
                clear,
            )
        });
    }
    Improved { report, surface, kept, before_peel }
}

/// [`peel`] on the solid: its new surface when it peeled anything, and which of `whole`'s
/// triangles are left.
fn peel_pass(
    points: &mut Vec<[f64; 3]>,
    tets: &mut Vec<[u32; 4]>,
    whole: &CalcSurface,
    params: &ImproveParams,
    report: &mut ImproveReport,
) -> (Option<CalcSurface>, Vec<bool>) {
    if params.peel_below_deg <= 0.0 {
        return (None, Vec::new());
    }
    let p = peel::peel(points, tets, &whole.surface.triangles, params.peel_below_deg, params.peel_max_volume_fraction);
    report.peel = p.stats;
    report.peel.contact_faces_removed = whole.contact.iter().zip(&p.kept).filter(|(&c, &k)| c && !k).count();
    let surface = (p.stats.peeled > 0).then(|| peel::rebuild(whole, points, tets, &p));
    (surface, p.kept)
}

/// Rounds of [`nudge`] and [`sliver_flips`] on what peeling left: another round only when
/// the last one's flips changed something (a flip leaves new corners to nudge).
fn nudge_flip_rounds(
    points: &mut [[f64; 3]],
    tets: &mut Vec<[u32; 4]>,
    surface: &mut Option<CalcSurface>,
    whole: &CalcSurface,
    guard: &TissueGuard<'_>,
    params: &ImproveParams,
    report: &mut ImproveReport,
) {
    let start: Vec<[f64; 3]> = points.to_vec();
    for round in 0..NUDGE_FLIP_ROUNDS {
        if params.nudge_below_deg > 0.0 {
            let tets = &*tets;
            let st = surface_pass(points, surface, whole, guard, |points, s, movable, clear| {
                nudge::nudge(
                    points,
                    tets,
                    &s.triangles,
                    movable,
                    params.nudge_below_deg,
                    params.nudge_max_move_fraction,
                    clear,
                )
            });
            if round == 0 {
                report.nudge = st;
            } else {
                report.nudge.add_round(&st);
            }
            let nv = surface.as_ref().unwrap_or(whole).surface.num_vertices();
            report.nudge.max_move_mm = (0..nv)
                .map(|v| calcmesh_mesh::quality::norm(calcmesh_mesh::quality::sub(points[v], start[v])))
                .fold(0.0, f64::max);
        }
        if params.flip_below_deg <= 0.0 {
            break;
        }
        let f = sliver_flips::flip_slivers(points, tets, params.flip_below_deg);
        if round == 0 {
            report.flips = f;
        } else {
            report.flips.add_round(&f);
        }
        if f.flips23 + f.edge_removals == 0 || params.nudge_below_deg <= 0.0 {
            break;
        }
    }
}

/// A moving pass (`pass(points, surface, movable, clear)`, returning its statistics) on
/// one solid. It works on the solid's current surface (`current`: what peeling or an
/// earlier pass left, else its `whole` surface), whose vertices come first in the points:
/// the free vertices (no heart node) may move, a move must be clear of the heart surface
/// (`guard`), and when the moved surface intersects itself every point goes back to where
/// it was. The surface, with the moved vertices, becomes `current` when anything moved or
/// it was `current` already. Returns the statistics, marked reverted when the moves were
/// undone.
fn surface_pass<S: PassStats>(
    points: &mut [[f64; 3]],
    current: &mut Option<CalcSurface>,
    whole: &CalcSurface,
    guard: &TissueGuard<'_>,
    pass: impl FnOnce(&mut [[f64; 3]], &TriSurface, &[bool], &dyn Fn([f64; 3], [f64; 3]) -> bool) -> S,
) -> S {
    let had = current.is_some();
    let mut c = current.take().unwrap_or_else(|| whole.clone());
    let vn = c.surface.vertex_node.as_deref().unwrap_or(&[]);
    let movable: Vec<bool> = (0..c.surface.num_vertices()).map(|v| vn.get(v).is_none_or(|&h| h == NO_NODE)).collect();
    let clear = |from: [f64; 3], to: [f64; 3]| guard.clear(from, to);
    let before: Vec<[f64; 3]> = points.to_vec();
    let mut st = pass(points, &c.surface, &movable, &clear);
    let moves = st.moves();
    let nv = c.surface.num_vertices();
    let mut undone = false;
    if moves > 0 {
        c.surface.vertices.copy_from_slice(&points[..nv]);
        if !calcmesh_mesh::intersect::self_intersections(&c.surface).is_empty() {
            points.copy_from_slice(&before);
            c.surface.vertices.copy_from_slice(&before[..nv]);
            undone = true;
            st.revert();
        }
    }
    if (moves > 0 && !undone) || had {
        *current = Some(c);
    }
    st
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_parameters_are_named() {
        for (p, field) in [
            (ImproveParams { interior_passes: 101, ..Default::default() }, "interior_passes"),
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
            let e = p.validate().unwrap_err();
            assert!(e.to_string().contains(field), "{e}");
        }
        assert!(ImproveParams::default().validate().is_ok());
    }
}
