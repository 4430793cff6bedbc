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
use crate::improve::{
    self, ImproveError, ImproveParams, ImproveReport, InteriorStats, NudgeStats, PeelStats, SliverFlipStats,
    SmoothStats, TissueGuard,
};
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

/// Parameters of [`tetrahedralize`]'s TetGen runs and stitching; the
/// `[mesh.tetrahedralize]` table of a config file (the improvement after TetGen is
/// [`ImproveParams`], `[mesh.improve]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TetgenParams {
    /// TetGen radius–edge ratio bound (`q`). Default 1.1: looser bounds leave markedly
    /// flatter tetrahedra.
    pub quality_ratio: f64,
    /// TetGen minimum dihedral angle bound, degrees (`q<ratio>/<angle>`); `None`: TetGen's
    /// own. Default 15.
    pub min_dihedral_deg: Option<f64>,
    /// TetGen mesh optimisation level 0–9 (`O<level>/7`: flips, smoothing, vertex
    /// insertion and deletion). Default 2, TetGen's own: higher levels gave the same
    /// quality and can run into the time limit.
    pub optimize_level: u8,
    /// Optional upper bound on tetrahedron volume, mm³ (`a`). Default none.
    pub max_volume_mm3: Option<f64>,
    /// DESIGN.md's stitching tolerance, mm. Default 1e−3.
    pub merge_tolerance_mm: f64,
    /// Time limit per TetGen call, seconds. Default 60.
    pub timeout_s: f64,
    /// The improvement keys of a configuration file written before `[mesh.improve]`
    /// existed, until [`TetgenParams::move_legacy_keys`] moves them there; empty otherwise.
    #[serde(flatten)]
    pub legacy: LegacyImproveKeys,
}

/// The keys of [`ImproveParams`] that configuration files written before
/// `[mesh.improve]` existed have under `[mesh.tetrahedralize]`: read there, so those files
/// keep working, and never written ([`TetgenParams::move_legacy_keys`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LegacyImproveKeys {
    /// [`ImproveParams::interior_passes`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub improve_passes: Option<usize>,
    /// [`ImproveParams::peel_below_deg`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peel_below_deg: Option<f64>,
    /// [`ImproveParams::peel_max_volume_fraction`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peel_max_volume_fraction: Option<f64>,
    /// [`ImproveParams::nudge_below_deg`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nudge_below_deg: Option<f64>,
    /// [`ImproveParams::nudge_max_move_fraction`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nudge_max_move_fraction: Option<f64>,
    /// [`ImproveParams::flip_below_deg`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub flip_below_deg: Option<f64>,
    /// [`ImproveParams::smooth_sweeps`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub smooth_sweeps: Option<usize>,
}

impl LegacyImproveKeys {
    /// The keys that are set.
    fn names(&self) -> Vec<&'static str> {
        let set = [
            ("improve_passes", self.improve_passes.is_some()),
            ("peel_below_deg", self.peel_below_deg.is_some()),
            ("peel_max_volume_fraction", self.peel_max_volume_fraction.is_some()),
            ("nudge_below_deg", self.nudge_below_deg.is_some()),
            ("nudge_max_move_fraction", self.nudge_max_move_fraction.is_some()),
            ("flip_below_deg", self.flip_below_deg.is_some()),
            ("smooth_sweeps", self.smooth_sweeps.is_some()),
        ];
        set.into_iter().filter(|(_, s)| *s).map(|(n, _)| n).collect()
    }
}

/// Moves one legacy key's value into its [`ImproveParams`] field; an error when the field
/// was set to another value already (it differs from `default`).
fn move_key<T: PartialEq + Copy + std::fmt::Display>(
    old: (&str, Option<T>),
    new: (&str, &mut T),
    default: T,
) -> Result<(), TetError> {
    let ((old_key, Some(v)), (new_key, field)) = (old, new) else { return Ok(()) };
    if *field != default && *field != v {
        return Err(TetError::BadParams(format!(
            "[mesh.tetrahedralize] {old_key} = {v} and [mesh.improve] {new_key} = {field} disagree: keep the one in \
             [mesh.improve]"
        )));
    }
    *field = v;
    Ok(())
}

impl TetgenParams {
    /// Checks every parameter's range (what [`tetrahedralize`] checks first), so a caller
    /// can refuse a bad configuration before any work. Improvement keys not yet moved to
    /// [`ImproveParams`] ([`TetgenParams::move_legacy_keys`]) are refused.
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
            if let Some(v) = self.max_volume_mm3 {
                above("max_volume_mm3", v, 0.0, 1e9)?;
            }
            above("timeout_s", self.timeout_s, 0.0, MAX_SECONDS)
        })()
        .map_err(TetError::BadParams)?;
        let legacy = self.legacy.names();
        if !legacy.is_empty() {
            return Err(TetError::BadParams(format!(
                "{} belong(s) in [mesh.improve] (TetgenParams::move_legacy_keys moves them there)",
                legacy.join(", ")
            )));
        }
        Ok(())
    }

    /// Moves the improvement keys an old configuration file gave under
    /// `[mesh.tetrahedralize]` into `improve` (`improve_passes` becomes
    /// [`ImproveParams::interior_passes`]), leaving [`TetgenParams::legacy`] empty, so the
    /// configuration reads as if the file had them in `[mesh.improve]`. A key also given
    /// there with another value is an error naming both.
    pub fn move_legacy_keys(&mut self, improve: &mut ImproveParams) -> Result<(), TetError> {
        let l = std::mem::take(&mut self.legacy);
        let d = ImproveParams::default();
        move_key(
            ("improve_passes", l.improve_passes),
            ("interior_passes", &mut improve.interior_passes),
            d.interior_passes,
        )?;
        move_key(
            ("peel_below_deg", l.peel_below_deg),
            ("peel_below_deg", &mut improve.peel_below_deg),
            d.peel_below_deg,
        )?;
        move_key(
            ("peel_max_volume_fraction", l.peel_max_volume_fraction),
            ("peel_max_volume_fraction", &mut improve.peel_max_volume_fraction),
            d.peel_max_volume_fraction,
        )?;
        move_key(
            ("nudge_below_deg", l.nudge_below_deg),
            ("nudge_below_deg", &mut improve.nudge_below_deg),
            d.nudge_below_deg,
        )?;
        move_key(
            ("nudge_max_move_fraction", l.nudge_max_move_fraction),
            ("nudge_max_move_fraction", &mut improve.nudge_max_move_fraction),
            d.nudge_max_move_fraction,
        )?;
        move_key(
            ("flip_below_deg", l.flip_below_deg),
            ("flip_below_deg", &mut improve.flip_below_deg),
            d.flip_below_deg,
        )?;
        move_key(("smooth_sweeps", l.smooth_sweeps), ("smooth_sweeps", &mut improve.smooth_sweeps), d.smooth_sweeps)
    }
}

impl Default for TetgenParams {
    fn default() -> Self {
        TetgenParams {
            quality_ratio: 1.1,
            min_dihedral_deg: Some(15.0),
            optimize_level: 2,
            max_volume_mm3: None,
            merge_tolerance_mm: 1e-3,
            timeout_s: 60.0,
            legacy: LegacyImproveKeys::default(),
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
    /// TetGen's error, when both tries failed.
    pub tetgen_error: Option<String>,
    /// Left out: no merged node, or TetGen failed.
    pub dropped: bool,
}

impl ComponentInfo {
    /// Records what the improvement passes did.
    fn set_improve(&mut self, r: &ImproveReport) {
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
    /// whose free vertices moved ([`crate::improve`]): the boundary of its tetrahedra, which replaces the input surface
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
    /// Improvement parameters out of range.
    #[error(transparent)]
    Improve(#[from] ImproveError),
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

/// The TetGen outcome for one solid: the mesh with the switches that worked, or the error
/// of the last try.
pub(crate) type TetRun = Result<(calcmesh_tetgen::TetOutput, String), String>;

/// TetGen on one solid's PLC (see the [module docs](self)); `cavities`: the PLC holds
/// cavity surfaces, whose tetrahedra are removed.
pub(crate) fn run_tetgen(s: &TriSurface, params: &TetgenParams, cavities: bool) -> TetRun {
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
/// ([`solid_calc_surface`], then [`crate::improve::peel::rebuild`]): each triangle goes to the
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

/// The improvement schedule ([`crate::improve`]) on one solid's TetGen mesh `out`,
/// recorded in `info`: the solid's surface when the schedule changed it, and the new
/// surfaces of its members. A solid with cavities is improved as one surface and split
/// back into its members ([`split_solid`]); when it cannot be, it is kept as it was before
/// peeling.
fn improve_solid(
    out: &mut calcmesh_tetgen::TetOutput,
    info: &mut ComponentInfo,
    comps: &[CalcSurface],
    members: &[usize],
    guard: &TissueGuard<'_>,
    params: &ImproveParams,
) -> (Option<CalcSurface>, Vec<(usize, CalcSurface)>) {
    // the passes work on the solid's whole surface: the component itself, or (with
    // cavities) all its members in one
    let whole = if members.len() == 1 {
        std::borrow::Cow::Borrowed(&comps[members[0]])
    } else {
        std::borrow::Cow::Owned(solid_calc_surface(comps, members))
    };
    let mut imp = improve::improve_solid(&mut out.points, &mut out.tets, &whole, guard, params, members.len() > 1);
    info.set_improve(&imp.report);
    if let Some(c) = &imp.surface {
        info.surface_triangles = c.surface.num_triangles();
    }
    let finals = match &imp.surface {
        None => Vec::new(),
        Some(c) if members.len() == 1 => vec![(members[0], c.clone())],
        Some(c) => {
            let counts: Vec<usize> = members.iter().map(|&m| comps[m].surface.num_triangles()).collect();
            match split_solid(c, members, &counts, &imp.kept, comps) {
                Some(f) => f,
                None => {
                    // an added face joins two members: the solid as it was before peeling
                    info.set_improve(&ImproveReport { interior: imp.report.interior, ..Default::default() });
                    info.unsplit = true;
                    info.surface_triangles = whole.surface.num_triangles();
                    if let Some((p, t)) = imp.before_peel.take() {
                        (out.points, out.tets) = (p, t);
                    }
                    return (None, Vec::new());
                }
            }
        }
    };
    (imp.surface, finals)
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
    tetrahedralize_with(comps, heart, roles, params, improve, None)
}

/// [`tetrahedralize`] with the TetGen outcomes of the solids ([`solids`] order) already
/// computed (by the remeshing, which tetrahedralises every candidate): only the leaflet
/// assignment, the improvement and the stitching run.
pub(crate) fn tetrahedralize_with(
    comps: &[CalcSurface],
    heart: &VolumeMesh,
    roles: &CellRoles,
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
    let parts = part_index(heart, roles);
    report.step("part_index", t);
    let t = Instant::now();
    let solids = solids(comps);
    let surfaces: Vec<TriSurface> = solids.iter().map(|m| solid_plc(comps, m)).collect();
    let runs: Vec<TetRun> = match runs {
        Some(r) if r.len() == solids.len() => r,
        _ => surfaces.par_iter().zip(&solids).map(|(s, m)| run_tetgen(s, params, m.len() > 1)).collect(),
    };
    // the heart's surface, for the guard of the moves: built when a move is first tested
    let guard = TissueGuard::new(heart, params.merge_tolerance_mm);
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
                    let (surface, finals) = improve_solid(&mut out, &mut info, comps, members, &guard, improve);
                    (info, Some(out), surface, finals)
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

    #[test]
    fn legacy_improvement_keys_move_to_the_improve_parameters() {
        let legacy = LegacyImproveKeys {
            improve_passes: Some(3),
            peel_below_deg: Some(4.0),
            peel_max_volume_fraction: Some(0.02),
            nudge_below_deg: Some(8.0),
            nudge_max_move_fraction: Some(0.2),
            flip_below_deg: Some(0.0),
            smooth_sweeps: Some(1),
        };
        let mut tet = TetgenParams { quality_ratio: 1.3, legacy, ..Default::default() };
        let e = tet.validate().unwrap_err().to_string();
        assert!(e.contains("improve_passes") && e.contains("smooth_sweeps") && e.contains("[mesh.improve]"), "{e}");
        let mut improve = ImproveParams::default();
        tet.move_legacy_keys(&mut improve).unwrap();
        assert_eq!(tet, TetgenParams { quality_ratio: 1.3, ..Default::default() });
        assert!(tet.validate().is_ok());
        let want = ImproveParams {
            interior_passes: 3,
            peel_below_deg: 4.0,
            peel_max_volume_fraction: 0.02,
            nudge_below_deg: 8.0,
            nudge_max_move_fraction: 0.2,
            flip_below_deg: 0.0,
            smooth_sweeps: 1,
        };
        assert_eq!(improve, want);
        // the same key in both places: the same value is fine, another one is refused
        let mut tet =
            TetgenParams { legacy: LegacyImproveKeys { smooth_sweeps: Some(2), ..Default::default() }, ..tet };
        let mut improve = ImproveParams { smooth_sweeps: 2, ..Default::default() };
        assert!(tet.clone().move_legacy_keys(&mut improve.clone()).is_ok());
        improve.smooth_sweeps = 3;
        let e = tet.move_legacy_keys(&mut improve).unwrap_err().to_string();
        assert!(e.contains("smooth_sweeps = 2") && e.contains("smooth_sweeps = 3"), "{e}");
    }
}
