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
//! Each solid's tetrahedra are improved ([`crate::tet_improve`]: flips and smoothing of
//! the interior, the surface fixed), then boundary slivers are peeled off
//! ([`crate::peel`]). Peeling changes the solid's surface: the new one is
//! in [`CalcMesh::peeled_surfaces`], and [`CalcMesh::final_components`] gives the
//! surfaces the tetrahedra bound (what the metrics measure and what is written out).
//! Where a contact face was peeled, its heart nodes stay shared through the faces and
//! elements they are still on; the report counts the contact faces peeled. Last, the free
//! and interior corners of the slivers left are nudged off them ([`crate::nudge`]: free
//! surface vertices by at most a tenth of their edge length per step, never towards the heart
//! surface far enough to reach it, every move undone when the moved surface would
//! intersect itself); heart nodes and contact faces stay bit for bit, and a nudged solid's
//! surface goes to [`CalcMesh::peeled_surfaces`] too. Then the slivers still left get
//! 2–3 flips and edge removals that raise their smallest dihedral angle
//! ([`crate::tet_improve::flip_slivers`]: interior faces and edges only, so the surface and
//! every vertex stay as they are); when a flip was taken, nudging and the flips run again
//! (up to [`NUDGE_FLIP_ROUNDS`] rounds), since a flip leaves new corners to move. A solid
//! with cavities is peeled and nudged as one surface (all its members), which is then
//! split back into its members by where each triangle came from, a face that peeling added
//! going with the faces it is joined to; were an added face ever joined to two members,
//! the solid is kept as it was before peeling (warning `cavity_solid_unpeeled`; it did not
//! happen on the eval-mesh cohort). Before, these solids were neither peeled nor nudged,
//! and they held the cohort's worst tetrahedra (0.96° and 1.71°).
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
use crate::metrics::{sample_count, sample_surface};
use crate::parts::{CellRoles, Role};
use crate::report::StageReport;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{topology, TriSurface, VolumeMesh};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// Parameters of [`tetrahedralize`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TetParams {
    /// TetGen radius–edge ratio bound (`q`). Default 1.1 (measured on phantoms: mean
    /// scaled Jacobian 0.40 with 1.6, 0.55 with 1.1 and the two settings below).
    pub quality_ratio: f64,
    /// TetGen minimum dihedral angle bound, degrees (`q<ratio>/<angle>`); `None`: TetGen's
    /// own. Default 15.
    pub min_dihedral_deg: Option<f64>,
    /// TetGen mesh optimisation level 0–9 (`O<level>/7`: flips, smoothing, vertex
    /// insertion and deletion). Default 2, TetGen's own: on 12 phantoms
    /// (`examples/diag_quality.rs`, `DIAG_O=2/9`) level 9 gave the same mean scaled
    /// Jacobian (0.496 / 0.496 without DMTetOpt, 0.503 / 0.502 with it), and on an
    /// optimised severe phantom one remeshing candidate ran into the 60 s time limit with
    /// it (5× the cohort's time per case).
    pub optimize_level: u8,
    /// Optional upper bound on tetrahedron volume, mm³ (`a`). Default none.
    pub max_volume_mm3: Option<f64>,
    /// DESIGN.md's stitching tolerance, mm. Default 1e−3.
    pub merge_tolerance_mm: f64,
    /// Time limit per TetGen call, seconds. Default 60.
    pub timeout_s: f64,
    /// Rounds of flips and smoothing of TetGen's interior ([`crate::tet_improve`]) on
    /// each solid's mesh (the remeshing's chosen candidate, not every candidate: on every
    /// candidate it cost 1.8 s per case); 0 turns it off. Default 2 (on 6 phantoms, mean
    /// scaled Jacobian per case 0.496 without, 0.543 with 1 round, 0.547 with 2, the same
    /// with 4 or 8).
    pub improve_passes: usize,
    /// Boundary slivers whose smallest dihedral angle is below this, degrees, are peeled
    /// off each solid ([`crate::peel`]); 0 turns it off. Default 5 (on 12
    /// phantoms, `examples/diag_quality.rs` with `DIAG_PEEL`: the per-case minimum
    /// dihedral angle averaged 1.42° without, 3.08° with it; with a 2 % budget, 10 gave the same as 5).
    pub peel_below_deg: f64,
    /// The most volume peeling may take from a solid, as a fraction of it. Default 0.05
    /// (0.02 left four of the 12 phantoms above with a worse minimum: 2.52° on average).
    pub peel_max_volume_fraction: f64,
    /// The free-surface and interior corners of tetrahedra whose smallest dihedral angle is
    /// still below this after peeling, degrees, are nudged off them ([`crate::nudge`]); 0
    /// turns it off. Default 10. On 12 phantoms (`examples/diag_quality.rs` with
    /// `DIAG_NUDGE`), the per-case minimum dihedral angle averaged 3.08° without nudging,
    /// 4.52° with 5 (the cases then stop at about 5°), 5.60° with 7, 6.71° with 10, 7.28°
    /// with 12 and 7.71° with 15, while the mean Dice went 0.927, 0.927, 0.926, 0.925, 0.924,
    /// 0.922 and the mean |J| 0.581, 0.581, 0.581, 0.579, 0.578, 0.577; HD95 and CD within
    /// 0.004 mm.
    pub nudge_below_deg: f64,
    /// The farthest a nudged surface vertex moves in one step ([`crate::nudge::PASSES`]
    /// sweeps at most), as a fraction of the mean length of its surface edges. Default 0.1
    /// (with a 5° bound, before [`crate::nudge::J_KEEP`] and the axis directions: 4.27° on
    /// the phantoms above, 0.15 gave 4.39° with the vertices drifting farther in all; with
    /// them, 4.52° and 4.58°; in a version with
    /// three sweeps and no tangential directions, 0.2 gave 3.85° against 4.13° with 0.1;
    /// nudging before peeling kept films that peeling takes and raised HD95 by 0.04 mm).
    pub nudge_max_move_fraction: f64,
    /// After nudging, the tetrahedra whose smallest dihedral angle is still below this,
    /// degrees, get 2–3 flips and edge removals that raise it
    /// ([`crate::tet_improve::flip_slivers`]); 0 turns it off. Default 10.
    pub flip_below_deg: f64,
    /// Sweeps of the smoothing for the scaled Jacobian at the end ([`crate::nudge::smooth`]:
    /// free-surface vertices slide on the surface by at most `nudge_max_move_fraction` of
    /// their mean surface edge per step, interior points move along the axes); 0 turns it
    /// off. Default 4: on 12 phantoms (`examples/diag_quality.rs` with `DIAG_SMOOTH`) the
    /// mean |J| per case was 0.579 off, 0.597 with 1 sweep, 0.604 with 2, 0.608 with 4 and
    /// 0.610 with 8; Dice 0.925 throughout, HD95 0.621 → 0.624 mm with 4, the per-case
    /// minimum dihedral angle 7.83° → 7.97° and minimum |J| 0.0196 → 0.0257 on average.
    pub smooth_sweeps: usize,
}

impl TetParams {
    /// Checks every parameter's range (what [`tetrahedralize`] checks first), so a caller
    /// can refuse a bad configuration before any work.
    pub fn validate(&self) -> Result<(), TetError> {
        if !(self.quality_ratio >= 1.0 && self.merge_tolerance_mm >= 0.0) {
            return Err(TetError::BadParams("quality_ratio must be ≥ 1 and merge_tolerance_mm ≥ 0".into()));
        }
        if let Some(d) = self.min_dihedral_deg {
            if !(0.0..=30.0).contains(&d) {
                return Err(TetError::BadParams(format!("min_dihedral_deg {d} must be in 0–30")));
            }
        }
        use crate::params::{above, at_most, in_range, MAX_SECONDS};
        (|| {
            in_range("quality_ratio", self.quality_ratio, 1.0, 10.0)?;
            in_range("merge_tolerance_mm", self.merge_tolerance_mm, 0.0, 1.0)?;
            at_most("optimize_level", usize::from(self.optimize_level), 10)?;
            at_most("improve_passes", self.improve_passes, 100)?;
            if let Some(v) = self.max_volume_mm3 {
                above("max_volume_mm3", v, 0.0, 1e9)?;
            }
            above("timeout_s", self.timeout_s, 0.0, MAX_SECONDS)
        })()
        .map_err(TetError::BadParams)?;
        for (name, value, hi, off) in [
            ("peel_below_deg", self.peel_below_deg, 30.0, " (0 turns peeling off)"),
            ("peel_max_volume_fraction", self.peel_max_volume_fraction, 0.5, ""),
            ("nudge_below_deg", self.nudge_below_deg, 30.0, " (0 turns nudging off)"),
            ("nudge_max_move_fraction", self.nudge_max_move_fraction, 0.5, ""),
            ("flip_below_deg", self.flip_below_deg, 30.0, " (0 turns the sliver flips off)"),
            ("smooth_sweeps", self.smooth_sweeps as f64, 50.0, " (0 turns the smoothing off)"),
        ] {
            if !(0.0..=hi).contains(&value) {
                return Err(TetError::BadParams(format!("{name} {value} must be in 0–{hi}{off}")));
            }
        }
        Ok(())
    }
}

impl Default for TetParams {
    fn default() -> Self {
        TetParams {
            quality_ratio: 1.1,
            min_dihedral_deg: Some(15.0),
            optimize_level: 2,
            max_volume_mm3: None,
            merge_tolerance_mm: 1e-3,
            timeout_s: 60.0,
            improve_passes: 2,
            peel_below_deg: 5.0,
            peel_max_volume_fraction: 0.05,
            nudge_below_deg: 10.0,
            nudge_max_move_fraction: 0.1,
            flip_below_deg: 10.0,
            smooth_sweeps: 4,
        }
    }
}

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
    /// What [`crate::tet_improve`] did to TetGen's tetrahedra.
    pub improve: crate::tet_improve::ImproveStats,
    /// What [`crate::nudge`] moved.
    pub nudge: crate::nudge::NudgeStats,
    /// What [`crate::peel`] took off.
    pub peel: crate::peel::PeelStats,
    /// What [`crate::tet_improve::flip_slivers`] flipped.
    pub flips: crate::tet_improve::SliverFlipStats,
    /// What [`crate::nudge::smooth`] moved.
    pub smooth: crate::nudge::SmoothStats,
    /// A solid with cavities whose peeled or nudged surface could not be split back into
    /// its members (a face peeling added was joined to two of them): kept as it was before
    /// peeling.
    pub unsplit: bool,
    /// TetGen's error, when both tries failed.
    pub tetgen_error: Option<String>,
    /// Left out: no merged node, or TetGen failed.
    pub dropped: bool,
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
    /// `(component index, its surface)` for every component whose solid was peeled
    /// ([`crate::peel`]): the boundary of its tetrahedra, which replaces the input surface
    /// ([`CalcMesh::final_components`]).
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

/// Errors of [`tetrahedralize`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TetError {
    /// Parameters out of range.
    #[error("invalid tetrahedralize parameter: {0}")]
    BadParams(String),
}

/// Per-leaflet data for the chamfer assignment and the proximity merge.
struct PartIndex {
    leaflet_surfaces: Vec<(TriangleBvh, Vec<[f64; 3]>)>,
    /// Heart surface nodes per leaflet and of the wall (node indices), and a k-d tree each.
    trees: Vec<(Vec<u32>, Option<ImmutableKdTree<f64, 3>>)>,
}

fn part_index(heart: &VolumeMesh, roles: &CellRoles) -> PartIndex {
    let mut leaflet_surfaces = Vec::new();
    let mut trees = Vec::new();
    for r in [Role::Leaflet(0), Role::Leaflet(1), Role::Leaflet(2), Role::Wall] {
        let s = topology::boundary_surface(heart, |c| roles.roles.get(c) == Some(&r));
        let nodes: Vec<u32> = s.vertex_node.clone().unwrap_or_default();
        let pts: Vec<[f64; 3]> = nodes.iter().map(|&n| heart.nodes[n as usize]).collect();
        let tree = if pts.is_empty() { None } else { ImmutableKdTree::new_from_slice(&pts).ok() };
        trees.push((nodes, tree));
        if r != Role::Wall && s.num_triangles() > 0 {
            let area = topology::area(&s);
            let samples = sample_surface(&s, sample_count(area, 20.0, 500, 20_000));
            leaflet_surfaces.push((TriangleBvh::new(&s), samples));
        } else if r != Role::Wall {
            leaflet_surfaces.push((TriangleBvh::default(), Vec::new()));
        }
    }
    PartIndex { leaflet_surfaces, trees }
}

/// Mean symmetric chamfer distance between `s` (with its BVH and samples) and a leaflet.
fn chamfer(s_bvh: &TriangleBvh, s_samples: &[[f64; 3]], l_bvh: &TriangleBvh, l_samples: &[[f64; 3]]) -> f64 {
    if s_samples.is_empty() || l_samples.is_empty() {
        return f64::INFINITY;
    }
    let a: f64 = s_samples.iter().map(|&p| l_bvh.distance(p)).sum::<f64>() / s_samples.len() as f64;
    let b: f64 = l_samples.iter().map(|&p| s_bvh.distance(p)).sum::<f64>() / l_samples.len() as f64;
    0.5 * (a + b)
}

/// A pass of [`crate::nudge`] (`pass(points, surface, movable, clear)`, returning its
/// statistics) on one solid. It works on the solid's current
/// surface (`current`: what peeling or an earlier pass left, else its `whole` surface),
/// whose vertices come first in the points: the free vertices (no heart node) may move, a
/// move towards the heart surface (`tissue()`, built on first use) must stay short of it,
/// and when the moved surface intersects itself every point goes back to where it was.
/// The surface, with the moved vertices, becomes `current` when anything moved or it was
/// `current` already. Returns the statistics, marked reverted when the moves were undone.
fn surface_pass<'t, S: crate::nudge::PassStats>(
    points: &mut [[f64; 3]],
    current: &mut Option<CalcSurface>,
    whole: &CalcSurface,
    tissue: &(dyn Fn() -> &'t TriangleBvh + Sync),
    params: &TetParams,
    pass: impl FnOnce(&mut [[f64; 3]], &TriSurface, &[bool], &dyn Fn([f64; 3], [f64; 3]) -> bool) -> S,
) -> S {
    let had = current.is_some();
    let mut c = current.take().unwrap_or_else(|| whole.clone());
    let vn = c.surface.vertex_node.as_deref().unwrap_or(&[]);
    let movable: Vec<bool> = (0..c.surface.num_vertices()).map(|v| vn.get(v).is_none_or(|&h| h == NO_NODE)).collect();
    let clear = |from: [f64; 3], to: [f64; 3]| {
        let tissue = tissue();
        let d0 = tissue.distance(from);
        let step = calcmesh_mesh::quality::norm(calcmesh_mesh::quality::sub(to, from));
        tissue.distance(to) >= d0 || step < d0 - 10.0 * params.merge_tolerance_mm
    };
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

/// Rounds of nudging and flips ([`TetParams::flip_below_deg`]): another one runs only
/// when the last one's flips changed something. On `examples/diag_quality.rs -- 12 1`
/// the mean per-case minimum dihedral angle was 7.28° without the flips, 7.80° with two
/// rounds and 7.83° with four.
const NUDGE_FLIP_ROUNDS: usize = 4;

/// The TetGen outcome for one solid: the mesh with the switches that worked, or the error
/// of the last try.
pub(crate) type TetRun = Result<(calcmesh_tetgen::TetOutput, String), String>;

/// TetGen on one solid's PLC (see the [module docs](self)); `cavities`: the PLC holds
/// cavity surfaces, whose tetrahedra are removed.
pub(crate) fn run_tetgen(s: &TriSurface, params: &TetParams, cavities: bool) -> TetRun {
    let plc = calcmesh_tetgen::Plc { points: s.vertices.clone(), triangles: s.triangles.clone(), ..Default::default() };
    let n = if cavities { "n" } else { "" };
    let a = params.max_volume_mm3.map(|a| format!("a{a}")).unwrap_or_default();
    let o = format!("O{}/7", params.optimize_level.min(9));
    let mut first = format!("pY{n}q{}", params.quality_ratio);
    if let Some(d) = params.min_dihedral_deg {
        first.push_str(&format!("/{d}"));
    }
    let tries = [format!("{first}{a}{o}"), format!("pY{n}q{}{a}", params.quality_ratio.max(1.6)), format!("pY{n}")];
    let timeout = Duration::from_secs_f64(params.timeout_s.max(1.0));
    let mut last_err = String::new();
    for sw in tries {
        match calcmesh_tetgen::tetrahedralize(&plc, &calcmesh_tetgen::Options::new(sw.clone()).with_timeout(timeout)) {
            Ok(mut out) => {
                if out.points.len() < s.num_vertices() || out.points[..s.num_vertices()] != s.vertices[..] {
                    last_err = format!("TetGen ({sw}) did not keep the surface vertices");
                    continue;
                }
                if cavities {
                    remove_cavities(&mut out, s);
                    if out.tets.is_empty() {
                        last_err = format!("TetGen ({sw}): no tetrahedron inside the surface");
                        continue;
                    }
                }
                return Ok((out, sw));
            }
            Err(e) => last_err = format!("{sw}: {e}"),
        }
    }
    Err(last_err)
}

/// Keeps the tetrahedra inside `s` (winding number ≠ 0): TetGen removed the outside, but
/// meshes cavities. Regions are separated by the surface's faces (flood fill over the
/// neighbours) and classified by the exact crossing number of one centroid each.
fn remove_cavities(out: &mut calcmesh_tetgen::TetOutput, s: &TriSurface) {
    let Some(nb) = out.neighbors.take() else { return };
    let bvh = TriangleBvh::new(s);
    let mut region = vec![0u32; out.tets.len()];
    let mut keep_region = Vec::new();
    for (r, members) in crate::background::face_regions(&out.tets, &nb, &s.triangles).iter().enumerate() {
        for &t in members {
            region[t] = r as u32;
        }
        let p = out.tets[members[0]].map(|v| out.points[v as usize]);
        let c = [0, 1, 2].map(|a| (p[0][a] + p[1][a] + p[2][a] + p[3][a]) / 4.0);
        keep_region.push(bvh.crossing_number(c).is_some_and(|n| n != 0));
    }
    let keep: Vec<bool> = region.iter().map(|&r| keep_region[r as usize]).collect();
    let mut k = 0;
    out.tets.retain(|_| {
        k += 1;
        keep[k - 1]
    });
}

/// The solids of `comps`: each outer component (its own [`CalcSurface::solid`]) first,
/// then its cavities, in component order.
pub(crate) fn solids(comps: &[CalcSurface]) -> Vec<Vec<usize>> {
    (0..comps.len())
        .filter(|&i| comps[i].solid as usize == i)
        .map(|i| {
            let mut m = vec![i];
            m.extend((0..comps.len()).filter(|&j| j != i && comps[j].solid as usize == i));
            m
        })
        .collect()
}

/// The PLC surface of one solid: the component itself, or (with cavities)
/// [`solid_calc_surface`]'s.
pub(crate) fn solid_plc(comps: &[CalcSurface], members: &[usize]) -> TriSurface {
    if members.len() == 1 {
        comps[members[0]].surface.clone()
    } else {
        solid_calc_surface(comps, members).surface
    }
}

/// The members of a solid with cavities back from its peeled or nudged surface `c`
/// ([`solid_calc_surface`], then [`crate::peel::rebuild`]): each triangle goes to the
/// member it came from (`kept[i]`: the `i`-th input triangle is still there, in order;
/// `members[k]` had `counts[k]` of them), a face peeling added to the member of the faces
/// it is joined to through edges. Each member keeps its own copy of its vertices, in the
/// order of `c`. `None` when an added face joins no member, or two.
fn split_solid(
    c: &CalcSurface,
    members: &[usize],
    counts: &[usize],
    kept: &[bool],
    comps: &[CalcSurface],
) -> Option<Vec<(usize, CalcSurface)>> {
    const NONE: usize = usize::MAX;
    let mut of: Vec<usize> = Vec::with_capacity(c.surface.num_triangles());
    for (k, &n) in counts.iter().enumerate() {
        let start: usize = counts[..k].iter().sum();
        of.extend((start..start + n).filter(|&i| kept.get(i).copied().unwrap_or(true)).map(|_| k));
    }
    of.resize(c.surface.num_triangles(), NONE);
    // added faces: flood over edges from the members' faces, in triangle order
    let mut by_edge: std::collections::HashMap<(u32, u32), Vec<usize>> = std::collections::HashMap::new();
    for (f, t) in c.surface.triangles.iter().enumerate() {
        for j in 0..3 {
            let (a, b) = (t[j], t[(j + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(f);
        }
    }
    loop {
        let mut changed = false;
        for f in 0..of.len() {
            let t = c.surface.triangles[f];
            let mut seen = NONE;
            for j in 0..3 {
                let (a, b) = (t[j], t[(j + 1) % 3]);
                for &g in &by_edge[&(a.min(b), a.max(b))] {
                    if g != f && of[g] != NONE {
                        if seen != NONE && seen != of[g] {
                            return None;
                        }
                        seen = of[g];
                    }
                }
            }
            if of[f] == NONE && seen != NONE {
                of[f] = seen;
                changed = true;
            } else if of[f] != NONE && seen != NONE && seen != of[f] {
                return None;
            }
        }
        if !changed {
            break;
        }
    }
    if of.contains(&NONE) {
        return None;
    }
    let vn = c.surface.vertex_node.as_deref().unwrap_or(&[]);
    Some(
        members
            .iter()
            .enumerate()
            .map(|(k, &m)| {
                let tris: Vec<usize> = (0..of.len()).filter(|&f| of[f] == k).collect();
                let mut local = vec![u32::MAX; c.surface.num_vertices()];
                let mut verts: Vec<u32> = tris.iter().flat_map(|&f| c.surface.triangles[f]).collect();
                verts.sort_unstable();
                verts.dedup();
                for (i, &v) in verts.iter().enumerate() {
                    local[v as usize] = i as u32;
                }
                let surface = TriSurface {
                    vertices: verts.iter().map(|&v| c.surface.vertices[v as usize]).collect(),
                    triangles: tris.iter().map(|&f| c.surface.triangles[f].map(|v| local[v as usize])).collect(),
                    vertex_node: Some(verts.iter().map(|&v| vn.get(v as usize).copied().unwrap_or(NO_NODE)).collect()),
                    face_source: None,
                };
                let bg_node = verts.iter().map(|&v| c.bg_node.get(v as usize).copied().unwrap_or(NO_NODE)).collect();
                let contact = tris.iter().map(|&f| c.contact[f]).collect();
                (m, CalcSurface { surface, bg_node, contact, solid: comps[m].solid })
            })
            .collect(),
    )
}

/// One solid's PLC as one [`CalcSurface`]: an outer component and its cavities, vertices
/// shared through their background node, with the members' contact flags in member order
/// (the PLC TetGen meshes, and what peeling and nudging work on for a solid with
/// cavities; [`split_solid`] gives the members back).
fn solid_calc_surface(comps: &[CalcSurface], members: &[usize]) -> CalcSurface {
    let mut s = TriSurface { vertex_node: Some(Vec::new()), ..Default::default() };
    let mut bg_node = Vec::new();
    let mut by_bg: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
    for &m in members {
        let c = &comps[m];
        let vn = c.surface.vertex_node.clone().unwrap_or_else(|| vec![NO_NODE; c.surface.num_vertices()]);
        let map: Vec<u32> = (0..c.surface.num_vertices())
            .map(|v| {
                let bg = c.bg_node.get(v).copied().unwrap_or(NO_NODE);
                let mut push = |s: &mut TriSurface| {
                    s.vertices.push(c.surface.vertices[v]);
                    s.vertex_node.as_mut().unwrap().push(vn[v]);
                    bg_node.push(bg);
                    (s.vertices.len() - 1) as u32
                };
                if bg == NO_NODE {
                    push(&mut s)
                } else if let Some(&i) = by_bg.get(&bg) {
                    i
                } else {
                    let i = push(&mut s);
                    by_bg.insert(bg, i);
                    i
                }
            })
            .collect();
        s.triangles.extend(c.surface.triangles.iter().map(|t| t.map(|v| map[v as usize])));
    }
    let contact = members.iter().flat_map(|&m| comps[m].contact.iter().copied()).collect();
    CalcSurface { surface: s, bg_node, contact, solid: comps[members[0]].solid }
}

/// Tetrahedralises every solid (an outer component with its cavities) and stitches it to
/// the heart (see the [module docs](self)).
pub fn tetrahedralize(
    comps: &[CalcSurface],
    heart: &VolumeMesh,
    roles: &CellRoles,
    params: &TetParams,
) -> Result<CalcMesh, TetError> {
    tetrahedralize_with(comps, heart, roles, params, None)
}

/// [`tetrahedralize`] with the TetGen outcomes of the solids ([`solids`] order) already
/// computed (by the remeshing, which tetrahedralises every candidate): only the leaflet
/// assignment and the stitching run.
pub(crate) fn tetrahedralize_with(
    comps: &[CalcSurface],
    heart: &VolumeMesh,
    roles: &CellRoles,
    params: &TetParams,
    runs: Option<Vec<TetRun>>,
) -> Result<CalcMesh, TetError> {
    let _span = tracing::info_span!("tetrahedralize").entered();
    let t0 = Instant::now();
    params.validate()?;
    let mut report = StageReport::new("tetrahedralize");
    let t = Instant::now();
    let parts = part_index(heart, roles);
    report.step("part_index", t);
    let t = Instant::now();
    let solids = solids(comps);
    let surfaces: Vec<TriSurface> = solids.iter().map(|m| solid_plc(comps, m)).collect();
    let runs: Vec<TetRun> = match runs {
        Some(r) if r.len() == solids.len() => r,
        _ => surfaces.par_iter().zip(&solids).map(|(s, m)| run_tetgen(s, params, m.len() > 1)).collect(),
    };
    // the heart's surface, for the nudging's guard: built when a move is first tested
    let tissue_cell = std::sync::OnceLock::new();
    let tissue = || tissue_cell.get_or_init(|| TriangleBvh::new(&topology::boundary_surface(heart, |_| true)));
    type SolidResult =
        (ComponentInfo, Option<calcmesh_tetgen::TetOutput>, Option<CalcSurface>, Vec<(usize, CalcSurface)>);
    let results: Vec<SolidResult> = surfaces
        .par_iter()
        .zip(&solids)
        .zip(runs.into_par_iter())
        .map(|((surface, members), run)| {
            let mut info = ComponentInfo {
                surface_triangles: surface.num_triangles(),
                cavities: members.len() - 1,
                ..Default::default()
            };
            // leaflet assignment
            let bvh = TriangleBvh::new(surface);
            let area = topology::area(surface);
            let samples = sample_surface(surface, sample_count(area, 50.0, 200, 20_000));
            info.chamfer_mm = parts.leaflet_surfaces.iter().map(|(lb, ls)| chamfer(&bvh, &samples, lb, ls)).collect();
            info.leaflet = info
                .chamfer_mm
                .iter()
                .enumerate()
                .filter(|(_, d)| d.is_finite())
                .min_by(|a, b| a.1.total_cmp(b.1))
                .map(|(i, _)| i as u8);
            match run {
                Ok((mut out, sw)) => {
                    info.switches = Some(sw);
                    out.neighbors = None;
                    info.improve = crate::tet_improve::improve(
                        &mut out.points,
                        &mut out.tets,
                        &surface.triangles,
                        surface.num_vertices(),
                        params.improve_passes,
                    );
                    // peeling and nudging work on the solid's whole surface: the component
                    // itself, or (with cavities) all its members in one
                    let whole = if members.len() == 1 {
                        std::borrow::Cow::Borrowed(&comps[members[0]])
                    } else {
                        std::borrow::Cow::Owned(solid_calc_surface(comps, members))
                    };
                    let mut peeled_surface: Option<CalcSurface> = None;
                    let mut kept: Vec<bool> = Vec::new();
                    let mut backup = (members.len() > 1).then(|| (out.points.clone(), out.tets.clone()));
                    if params.peel_below_deg > 0.0 {
                        let p = crate::peel::peel(
                            &out.points,
                            &mut out.tets,
                            &surface.triangles,
                            params.peel_below_deg,
                            params.peel_max_volume_fraction,
                        );
                        info.peel = p.stats;
                        info.peel.contact_faces_removed =
                            whole.contact.iter().zip(&p.kept).filter(|(&c, &k)| c && !k).count();
                        if p.stats.peeled > 0 {
                            let c = crate::peel::rebuild(&whole, &mut out.points, &mut out.tets, &p);
                            info.surface_triangles = c.surface.num_triangles();
                            peeled_surface = Some(c);
                        }
                        kept = p.kept;
                    }
                    // nudging, then flips; when the flips changed something, once more (a
                    // flip leaves new corners to nudge)
                    let start: Vec<[f64; 3]> = out.points.clone();
                    for round in 0..NUDGE_FLIP_ROUNDS {
                        if params.nudge_below_deg > 0.0 {
                            // on what peeling left
                            let tets = &out.tets;
                            let st = surface_pass(
                                &mut out.points,
                                &mut peeled_surface,
                                &whole,
                                &tissue,
                                params,
                                |points, s, movable, clear| {
                                    crate::nudge::nudge(
                                        points,
                                        tets,
                                        &s.triangles,
                                        movable,
                                        params.nudge_below_deg,
                                        params.nudge_max_move_fraction,
                                        clear,
                                    )
                                },
                            );
                            if round == 0 {
                                info.nudge = st;
                            } else {
                                info.nudge.moves += st.moves;
                                info.nudge.min_dihedral_after_deg = st.min_dihedral_after_deg;
                                info.nudge.reverted |= st.reverted;
                            }
                            let nv = peeled_surface.as_ref().unwrap_or(&whole).surface.num_vertices();
                            info.nudge.max_move_mm = (0..nv)
                                .map(|v| {
                                    calcmesh_mesh::quality::norm(calcmesh_mesh::quality::sub(out.points[v], start[v]))
                                })
                                .fold(0.0, f64::max);
                        }
                        if params.flip_below_deg <= 0.0 {
                            break;
                        }
                        let f = crate::tet_improve::flip_slivers(&mut out.points, &mut out.tets, params.flip_below_deg);
                        if round == 0 {
                            info.flips = f;
                        } else {
                            info.flips.flips23 += f.flips23;
                            info.flips.edge_removals += f.edge_removals;
                            info.flips.below_after = f.below_after;
                            info.flips.min_dihedral_after_deg = f.min_dihedral_after_deg;
                        }
                        if f.flips23 + f.edge_removals == 0 || params.nudge_below_deg <= 0.0 {
                            break;
                        }
                    }
                    if params.smooth_sweeps > 0 {
                        // never below the sliver bound of nudging and the flips
                        let keep_deg = params.nudge_below_deg.max(params.flip_below_deg);
                        let tets = &out.tets;
                        info.smooth = surface_pass(
                            &mut out.points,
                            &mut peeled_surface,
                            &whole,
                            &tissue,
                            params,
                            |points, s, movable, clear| {
                                crate::nudge::smooth(
                                    points,
                                    tets,
                                    &s.triangles,
                                    movable,
                                    params.smooth_sweeps,
                                    params.nudge_max_move_fraction,
                                    keep_deg,
                                    clear,
                                )
                            },
                        );
                    }
                    // the components' new surfaces
                    let finals = match &peeled_surface {
                        None => Vec::new(),
                        Some(c) if members.len() == 1 => vec![(members[0], c.clone())],
                        Some(c) => {
                            let counts: Vec<usize> =
                                members.iter().map(|&m| comps[m].surface.num_triangles()).collect();
                            match split_solid(c, members, &counts, &kept, comps) {
                                Some(f) => f,
                                None => {
                                    // an added face joins two members: the solid as it was
                                    // before peeling
                                    info.peel = Default::default();
                                    info.nudge = Default::default();
                                    info.flips = Default::default();
                                    info.smooth = Default::default();
                                    info.unsplit = true;
                                    info.surface_triangles = surface.num_triangles();
                                    peeled_surface = None;
                                    if let Some((p, t)) = backup.take() {
                                        (out.points, out.tets) = (p, t);
                                    }
                                    Vec::new()
                                }
                            }
                        }
                    };
                    (info, Some(out), peeled_surface, finals)
                }
                Err(e) => {
                    info.tetgen_error = Some(e);
                    info.dropped = true;
                    (info, None, None, Vec::new())
                }
            }
        })
        .collect();
    report.step("tetgen", t);
    let t = Instant::now();
    let mut mesh = CalcMesh::default();
    for (ci, ((mut info, out, peeled, finals), surface)) in results.into_iter().zip(&surfaces).enumerate() {
        // the surface whose vertices come first in the points: for the heart-node tags
        let surface = match peeled {
            Some(c) => std::borrow::Cow::Owned(c.surface),
            None => std::borrow::Cow::Borrowed(surface),
        };
        mesh.peeled_surfaces.extend(finals);
        let Some(out) = out else {
            report.warn(
                "tetgen_failed",
                format!(
                    "component {ci} ({} triangles) could not be tetrahedralised and is left out: {}",
                    info.surface_triangles,
                    info.tetgen_error.as_deref().unwrap_or("")
                ),
            );
            mesh.components.push(info);
            continue;
        };
        let vn = surface.vertex_node.clone().unwrap_or_else(|| vec![NO_NODE; surface.num_vertices()]);
        let mut hn: Vec<u32> = (0..out.points.len()).map(|i| if i < vn.len() { vn[i] } else { NO_NODE }).collect();
        // DESIGN.md's proximity rule on the untagged nodes
        let own: Vec<usize> = match info.leaflet {
            Some(l) => vec![l as usize, 3],
            None => vec![3],
        };
        let tol2 = params.merge_tolerance_mm * params.merge_tolerance_mm;
        for (i, h) in hn.iter_mut().enumerate() {
            if *h != NO_NODE {
                continue;
            }
            for &pi in &own {
                let (nodes, Some(tree)) = &parts.trees[pi] else { continue };
                let nn = tree.query(&out.points[i]).nearest_one::<SquaredEuclidean<f64>>().execute();
                if nn.distance <= tol2 {
                    *h = nodes[nn.item as usize];
                    info.proximity_merges += 1;
                    break;
                }
            }
        }
        let merged: Vec<u32> = hn.iter().copied().filter(|&h| h != NO_NODE).collect();
        info.merged_nodes = merged.len();
        info.other_part_contacts =
            merged.iter().filter(|&&h| !own.iter().any(|&pi| parts.trees[pi].0.binary_search(&h).is_ok())).count();
        if merged.is_empty() {
            info.dropped = true;
            mesh.components.push(info);
            continue;
        }
        let base = mesh.nodes.len() as u32;
        for (i, p) in out.points.iter().enumerate() {
            let h = hn[i];
            mesh.nodes.push(if h != NO_NODE { heart.nodes[h as usize] } else { *p });
            mesh.heart_node.push(h);
        }
        let comp_id = mesh.components.len() as u32;
        for t in &out.tets {
            mesh.tets.push(t.map(|v| v + base));
            mesh.tet_component.push(comp_id);
        }
        info.tets = out.tets.len();
        mesh.components.push(info);
    }
    report.step("stitch", t);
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
    report.count("components", comps.len());
    report.count("solids", solids.len());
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
    report.finish(t0);
    mesh.report = report;
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tetrahedron's closed surface at `o` scaled by `r` (inward for `r < 0`), its first
    /// face a contact face, background nodes from `bg_base + 1`.
    fn tet_surface(o: [f64; 3], r: f64, solid: u32, bg_base: u32) -> CalcSurface {
        let vertices =
            vec![o, [o[0] + r.abs(), o[1], o[2]], [o[0], o[1] + r.abs(), o[2]], [o[0], o[1], o[2] + r.abs()]];
        let mut triangles = vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]];
        if r < 0.0 {
            triangles.iter_mut().for_each(|t| t.swap(1, 2));
        }
        let surface = TriSurface {
            vertices,
            triangles,
            vertex_node: Some(vec![7, NO_NODE, NO_NODE, NO_NODE]),
            face_source: None,
        };
        CalcSurface {
            surface,
            bg_node: [1, 2, 3, 4].iter().map(|b| b + bg_base).collect(),
            contact: vec![true, false, false, false],
            solid,
        }
    }

    #[test]
    fn a_solid_with_a_cavity_splits_back_into_its_members() {
        let comps = vec![tet_surface([0.0; 3], 10.0, 0, 0), tet_surface([1.0; 3], -1.0, 0, 10)];
        let whole = solid_calc_surface(&comps, &[0, 1]);
        assert_eq!((whole.surface.num_vertices(), whole.surface.num_triangles()), (8, 8));
        assert_eq!(whole.contact, [true, false, false, false, true, false, false, false]);
        let split = split_solid(&whole, &[0, 1], &[4, 4], &[], &comps).expect("two separate members");
        assert_eq!(split, vec![(0, comps[0].clone()), (1, comps[1].clone())]);
        // peeling took the outer's contact face and added one joined to the outer only
        let mut peeled = whole.clone();
        peeled.surface.triangles.remove(0);
        peeled.contact.remove(0);
        let added = whole.surface.triangles[0];
        peeled.surface.triangles.push(added);
        peeled.contact.push(false);
        let kept = [false, true, true, true, true, true, true, true];
        let split = split_solid(&peeled, &[0, 1], &[4, 4], &kept, &comps).expect("the added face joins the outer");
        assert_eq!(split[0].1.surface.num_triangles(), 4);
        assert_eq!(split[0].1.contact, [false, false, false, false]);
        assert_eq!(split[1], (1, comps[1].clone()));
        // added faces joining the outer (edge 0–1) and the cavity (edge 4–5): no split
        let mut bridged = whole.clone();
        bridged.surface.triangles.extend([[0, 1, 4], [1, 4, 5]]);
        bridged.contact.extend([false, false]);
        assert!(split_solid(&bridged, &[0, 1], &[4, 4], &[], &comps).is_none());
    }

    #[test]
    fn bad_peel_and_nudge_parameters_are_named() {
        let roles = CellRoles { roles: Vec::new(), matched: Vec::new(), conflicts: 0 };
        for (p, field) in [
            (TetParams { peel_below_deg: 45.0, ..Default::default() }, "peel_below_deg"),
            (TetParams { peel_below_deg: f64::NAN, ..Default::default() }, "peel_below_deg"),
            (TetParams { peel_max_volume_fraction: 0.9, ..Default::default() }, "peel_max_volume_fraction"),
            (TetParams { peel_max_volume_fraction: -0.1, ..Default::default() }, "peel_max_volume_fraction"),
            (TetParams { nudge_below_deg: 31.0, ..Default::default() }, "nudge_below_deg"),
            (TetParams { nudge_below_deg: f64::NAN, ..Default::default() }, "nudge_below_deg"),
            (TetParams { nudge_max_move_fraction: 0.6, ..Default::default() }, "nudge_max_move_fraction"),
            (TetParams { flip_below_deg: 31.0, ..Default::default() }, "flip_below_deg"),
            (TetParams { flip_below_deg: f64::NAN, ..Default::default() }, "flip_below_deg"),
            (TetParams { smooth_sweeps: 51, ..Default::default() }, "smooth_sweeps"),
        ] {
            let e = tetrahedralize(&[], &VolumeMesh::default(), &roles, &p).unwrap_err();
            assert!(e.to_string().contains(field), "{e}");
        }
        assert!(tetrahedralize(&[], &VolumeMesh::default(), &roles, &TetParams::default()).is_ok());
    }
}
