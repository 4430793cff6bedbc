//! ConstrainedRemesh (paper Algorithm 5, "Constrained surface remeshing details";
//! DESIGN.md "remesh"): ACVD clustering of the free (non-contact) part of each
//! calcification surface, contact faces and every heart node untouched; every
//! intermediate is tetrahedralised and the best valid one is kept.
//!
//! # One round (SeparateContactSurf → ConstrainedClustering → Merge)
//! Per component surface `S`:
//!
//! 1. **Fixed vertices.** A vertex is *fixed* — a cluster of its own, never moved, its
//!    coordinates, heart node and background node carried over bit for bit — when it is a
//!    heart node (`vertex_node != NO_NODE`), a vertex of a contact triangle
//!    ([`CalcSurface::contact`]), a vertex another surface of the same solid shares
//!    (through its background node, see [`CalcSurface::solid`]), or a non-manifold
//!    vertex. Every other vertex is *free*. Contact triangles have three fixed vertices,
//!    so they map onto themselves: the contact part is never touched.
//! 2. **ACVD** (Valette, Chassery & Prost 2008; [`cluster_vertices`]): each vertex `v`
//!    carries its dual area `ρ_v` (a third of its triangles' areas); a clustering `C`
//!    has the discrete Voronoi energy `E = Σ_c Σ_{v∈c} ρ_v |x_v − γ_c|²`, `γ_c` the
//!    area-weighted centroid of cluster `c`. `round(f·n_free)` seeds (`f` =
//!    [`RemeshParams::cluster_fraction`], the paper's 80 %) are drawn from the free
//!    vertices by a seeded shuffle, the other free vertices join a neighbouring cluster by
//!    breadth-first growth, and greedy boundary swaps follow: along every edge between two
//!    clusters, the vertex that lowers `E` most moves to the other cluster (exact
//!    incremental change, Hartigan's formula), provided its old cluster stays non-empty
//!    and connected (its neighbours in the old cluster form one arc of its one-ring, which
//!    implies global connectivity) and the new cluster is not a fixed vertex's. Sweeps
//!    repeat until no swap lowers `E` (every accepted swap lowers it, so this ends).
//! 3. **Triangulation** from cluster adjacency: each triangle whose three vertices lie in
//!    three distinct clusters gives the triangle of those clusters, oriented like it,
//!    counted with its sign (a simplicial map of a closed surface: the signed counts form
//!    a closed, oriented 2-chain; a wiggly cluster boundary gives pairs that cancel, a
//!    count of ±1 is a triangle, ±2 or more is a non-manifold spot).
//! 4. **Placement.** A single-vertex cluster keeps its vertex. A larger cluster's vertex
//!    is its area-weighted centroid projected onto the *input* (round 0) surface's free
//!    triangles by the BVH closest point. The centroid alone lies on the chord, inside a
//!    convex patch, so rounds would shrink the calcification; projecting keeps every vertex
//!    on the DMTet surface (fidelity is then only the chord error) and off the contact
//!    faces. A projection that lands on a corner or on the heart surface falls back to
//!    the centroid.
//! 5. **Repair.** A new triangle is bad when it lies on an edge with more than two
//!    triangles (except edges between fixed vertices, which the input already had), at a
//!    non-manifold vertex, is duplicated or cancels another, is degenerate or flipped
//!    against the triangle it came from, intersects another triangle of its solid or the
//!    heart surface (exact predicates, `calcmesh_mesh::intersect`), or a cluster lost all
//!    its triangles. The clusters of bad triangles are reverted: each previous-round
//!    vertex in one becomes a cluster of its own pinned at its position, each subdivision
//!    point joins the cluster of a vertex of the previous-round simplex it lies in (a
//!    Sperner labelling, so the previous triangles come back exactly there); the
//!    remaining multiple triangles of a reverted region (a triple counted twice, signed
//!    counts |n| ≥ 2) are flagged like the rest. Then 3–5 repeat, up to
//!    [`RemeshParams::max_repairs`] times. The round is then checked as a whole: same Euler
//!    characteristic and component count as the input, same enclosed-volume sign, and
//!    fidelity to the input within [`RemeshParams::max_distance_voxels`],
//!    [`RemeshParams::mean_distance_voxels`] and [`RemeshParams::max_volume_change`]. A
//!    rejected round ends the chain (the next ones would simplify further).
//!
//! Rounds repeat up to [`RemeshParams::iterations`] (n_remesh = 15) times, each on the
//! previous round's result (fixed vertices stay fixed, so the share of vertices clustered
//! falls from round to round, as the paper notes).
//!
//! # Keeping the best
//! Every candidate of a solid (round 0 = the unremeshed input, then each accepted round)
//! is tetrahedralised as soon as it exists, with the same TetGen switches as the final
//! mesh ([`crate::tetrahedralize`]); solids run in parallel (each TetGen call is its own
//! process). A candidate is valid when TetGen succeeded with no inverted tetrahedron (the
//! surface checks hold by construction and are asserted in the tests). Among valid
//! candidates the one with the highest mean scaled Jacobian wins among those whose minimum
//! dihedral angle reaches [`RemeshParams::min_dihedral_guard_deg`] when any does, else
//! among those whose minimum dihedral is at least the input's; ties go to the larger
//! minimum dihedral, then to the earlier round. A solid
//! stops after [`RemeshParams::patience`] rounds without a better candidate. Round 0 is
//! always a candidate, so remeshing never makes a solid worse by that measure. Solids are
//! remeshed independently; if two chosen solids intersect each other, the later-indexed
//! remeshed one goes back to its input until none do. When every round of a solid was
//! rejected the input is used and the report says so (warning `remesh_fallback` and the
//! counts). The chosen TetGen outputs are stitched without running TetGen again.
//!
//! # Subdivision before clustering
//! With 80 % as many clusters as vertices most clusters would be single vertices and a
//! round would only collapse a fifth of the edges. ACVD needs several vertices per cluster
//! for its Voronoi regions to mean anything, so (like pyacvd's `subdivide`) the free part
//! is subdivided once ([`RemeshParams::subdivide`]) before the clustering, and the cluster
//! count stays 80 % of the *unsubdivided* free vertices: about five subdivision vertices
//! per cluster. Repairs revert a cluster exactly (see step 5), so subdivision points never
//! accumulate.
//!
//! # Determinism
//! The seed of each round is derived from [`RemeshParams::seed`], the solid's first
//! component index, the member and the round; every loop runs in index order and parallel
//! maps collect in order, so the output does not depend on the thread count.
//!
//! # Files
//! `acvd.rs`: the clustering ([`cluster_vertices`]); `subdivide.rs`: the subdivision
//! before it; `build.rs`: the triangulation from the clusters and the placement of their
//! vertices; `repair.rs`: the bad-triangle flags and the reverts; `rounds.rs`: one round
//! and the chain of rounds of a solid; `select.rs`: the choice among the candidates;
//! `surface.rs` and `context.rs`: what they share. This file runs the stage.

mod acvd;
mod build;
mod context;
mod params;
mod repair;
mod rounds;
mod select;
mod subdivide;
mod surface;

pub use acvd::{cluster_vertices, Clustering};
pub use build::FLAG_NAMES;
pub use params::{Rejection, RemeshError, RemeshParams};
pub use repair::RoundStats;
pub use rounds::{remesh_candidates, SolidRounds};

use crate::dmtet::CalcSurface;
use crate::improve::ImproveParams;
use crate::metrics::TetQuality;
use crate::parts::CellRoles;
use crate::report::StageReport;
use crate::tetrahedralize::{tetrahedralize_with, CalcMesh, HeartContext, TetRun, TetgenParams};
use calcmesh_mesh::VolumeMesh;
use rounds::chains;
use select::{choose, crossing_solids, run_quality};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// What happened to one solid (an outer component with its cavities).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SolidRemesh {
    /// Component indices: the outer surface, then its cavities.
    pub members: Vec<usize>,
    /// Remeshing rounds tried (accepted or not).
    pub rounds_tried: usize,
    /// Rounds accepted (candidates besides the input).
    pub rounds_accepted: usize,
    /// The candidate kept: 0 = the input.
    pub round_chosen: usize,
    /// Why rounds or candidates were not kept.
    pub rejections: Vec<(usize, Rejection)>,
    /// Vertices and triangles of the chosen surfaces.
    pub vertices: usize,
    /// Triangles of the chosen surfaces.
    pub triangles: usize,
    /// Quality of each candidate's tetrahedra (`None`: TetGen failed), by round.
    pub quality: Vec<Option<TetQuality>>,
    /// Per candidate: (largest, mean) distance to the input (mm) and relative volume change.
    pub fidelity: Vec<[f64; 3]>,
    /// Seconds spent on the rounds (clustering, repair, checks).
    pub seconds_rounds: f64,
    /// Triangles of each candidate.
    pub candidate_triangles: Vec<usize>,
    /// Repair statistics over the rounds.
    pub repairs: RoundStats,
}

/// Output of [`remesh_and_tetrahedralize`].
#[derive(Clone, Debug, Default)]
pub struct RemeshOutput {
    /// The chosen surfaces (same order and `solid` structure as the input components).
    /// Solids that [`crate::improve`] changed are bounded by
    /// [`CalcMesh::final_components`] instead.
    pub components: Vec<CalcSurface>,
    /// Their tetrahedralisation, stitched to the heart.
    pub calc: CalcMesh,
    /// Rounds tried, rounds chosen, why candidates were rejected, timings.
    pub report: StageReport,
    /// Per solid ([`crate::tetrahedralize`]'s order): rounds, choice, rejections.
    pub solids: Vec<SolidRemesh>,
}

/// Remeshes the DMTet components, tetrahedralises every intermediate and keeps the best
/// valid one (the unremeshed input is always a candidate, so remeshing never makes
/// things worse). `spacing_mm` is the y_ca2 voxel size (the scale of every tolerance).
pub fn remesh_and_tetrahedralize(
    components: &[CalcSurface],
    spacing_mm: f64,
    heart: &VolumeMesh,
    roles: &CellRoles,
    tet: &TetgenParams,
    improve: &ImproveParams,
    params: &RemeshParams,
) -> Result<RemeshOutput, RemeshError> {
    let heart = HeartContext::new(heart, roles, tet.merge_tolerance_mm);
    remesh_and_tetrahedralize_in(components, spacing_mm, &heart, tet, improve, params)
}

/// [`remesh_and_tetrahedralize`] with the heart's surfaces in `heart` (built there when
/// first used, or before).
pub(crate) fn remesh_and_tetrahedralize_in(
    components: &[CalcSurface],
    spacing_mm: f64,
    heart: &HeartContext<'_>,
    tet: &TetgenParams,
    improve: &ImproveParams,
    params: &RemeshParams,
) -> Result<RemeshOutput, RemeshError> {
    let _span = tracing::info_span!("remesh").entered();
    let t0 = Instant::now();
    params.validate()?;
    let mut report = StageReport::new("remesh");
    let t = Instant::now();
    let (heart_surface, heart_bvh) = heart.valve();
    report.step("heart_surface", t);
    let t = Instant::now();
    let (chains, mut runs): (Vec<SolidRounds>, Vec<Vec<Option<TetRun>>>) =
        chains(components, spacing_mm, (heart_surface, heart_bvh), params, Some(tet))?.into_iter().unzip();
    report.step("rounds_and_tetgen", t);
    let t = Instant::now();
    let mut solid_info = solid_reports(&chains, &runs, params);
    uncross(&chains, &mut solid_info);
    report.step("select", t);
    let t = Instant::now();
    let (out_components, chosen_runs) = chosen_surfaces(components, &chains, &mut solid_info, &mut runs);
    // the stitching is the tetrahedralize stage's (its own report, timed there), not this one's
    let t_stitch = Instant::now();
    let calc = tetrahedralize_with(&out_components, heart, tet, improve, Some(chosen_runs))?;
    let stitch_s = t_stitch.elapsed().as_secs_f64();
    report_counts(&mut report, &solid_info, components, &out_components);
    report.steps.push(crate::report::Step {
        name: "chosen_surfaces".into(),
        seconds: (t.elapsed().as_secs_f64() - stitch_s).max(0.0),
    });
    report.finish(t0);
    report.seconds = (report.seconds - stitch_s).max(0.0);
    Ok(RemeshOutput { components: out_components, calc, report, solids: solid_info })
}

/// Each solid's report from its chain of rounds and the quality of each candidate's
/// TetGen run, with the candidate [`choose`] keeps.
fn solid_reports(chains: &[SolidRounds], runs: &[Vec<Option<TetRun>>], params: &RemeshParams) -> Vec<SolidRemesh> {
    let mut solid_info: Vec<SolidRemesh> = Vec::with_capacity(chains.len());
    for (c, r) in chains.iter().zip(runs) {
        let mut info = SolidRemesh {
            members: c.members.clone(),
            rounds_tried: c.rounds_tried,
            rounds_accepted: c.candidates.len() - 1,
            fidelity: c.fidelity.clone(),
            seconds_rounds: c.seconds,
            candidate_triangles: c
                .candidates
                .iter()
                .map(|m| m.iter().map(|s| s.surface.num_triangles()).sum())
                .collect(),
            repairs: c.repairs,
            ..Default::default()
        };
        if let Some(x) = c.rejected {
            info.rejections.push(x);
        }
        info.quality = r.iter().map(|run| run.as_ref().and_then(run_quality)).collect();
        for (k, q) in info.quality.iter().enumerate().skip(1) {
            if q.is_none() {
                info.rejections.push((k, Rejection::Tetgen));
            }
        }
        info.round_chosen = choose(&info.quality, params.min_dihedral_guard_deg).unwrap_or(0);
        solid_info.push(info);
    }
    solid_info
}

/// Solids must not cross each other: while two chosen surfaces intersect, the remeshed one
/// (the later-indexed when both are) goes back to its input.
fn uncross(chains: &[SolidRounds], solid_info: &mut [SolidRemesh]) {
    let mut guard = 0;
    loop {
        let chosen: Vec<&[CalcSurface]> =
            chains.iter().zip(solid_info.iter()).map(|(c, i)| c.candidates[i.round_chosen].as_slice()).collect();
        let pairs = crossing_solids(&chosen);
        let mut changed = false;
        for [a, b] in pairs {
            let victim = if solid_info[b].round_chosen > 0 { b } else { a };
            if solid_info[victim].round_chosen > 0 {
                let r = solid_info[victim].round_chosen;
                solid_info[victim].rejections.push((r, Rejection::CrossIntersection));
                solid_info[victim].round_chosen = 0;
                changed = true;
            }
        }
        guard += 1;
        if !changed || guard > chains.len() + 1 {
            break;
        }
    }
}

/// The chosen surfaces, in component order (each solid's report gets their size), and the
/// chosen candidates' TetGen runs, in solid order.
fn chosen_surfaces(
    components: &[CalcSurface],
    chains: &[SolidRounds],
    solid_info: &mut [SolidRemesh],
    runs: &mut [Vec<Option<TetRun>>],
) -> (Vec<CalcSurface>, Vec<TetRun>) {
    let mut out_components: Vec<CalcSurface> = components.to_vec();
    let mut chosen_runs: Vec<TetRun> = Vec::with_capacity(chains.len());
    for (c, info) in chains.iter().zip(solid_info.iter_mut()) {
        let cand = &c.candidates[info.round_chosen];
        for (k, &m) in c.members.iter().enumerate() {
            out_components[m] = CalcSurface { solid: components[m].solid, ..cand[k].clone() };
        }
        info.vertices = cand.iter().map(|s| s.surface.num_vertices()).sum();
        info.triangles = cand.iter().map(|s| s.surface.num_triangles()).sum();
    }
    for (s, info) in solid_info.iter().enumerate() {
        // every candidate was tetrahedralised (`chains` with TetGen parameters), and each
        // solid's chosen one is taken once
        chosen_runs.push(runs[s][info.round_chosen].take().expect("the chosen candidate's TetGen run"));
    }
    (out_components, chosen_runs)
}

/// The stage's counts and the `remesh_fallback` warning.
fn report_counts(
    report: &mut StageReport,
    solid_info: &[SolidRemesh],
    components: &[CalcSurface],
    out_components: &[CalcSurface],
) {
    let n_solids = solid_info.len();
    report.count("solids", n_solids);
    report.count("solids_remeshed", solid_info.iter().filter(|i| i.round_chosen > 0).count());
    report.count("rounds_tried", solid_info.iter().map(|i| i.rounds_tried).sum());
    report.count("rounds_accepted", solid_info.iter().map(|i| i.rounds_accepted).sum());
    report.count("candidates_tetrahedralised", solid_info.iter().map(|i| i.quality.len()).sum());
    let mut reasons: std::collections::BTreeMap<&str, usize> = Default::default();
    for i in solid_info {
        for (_, r) in &i.rejections {
            *reasons.entry(r.code()).or_default() += 1;
        }
    }
    for (k, n) in reasons {
        report.count(&format!("rejected_{k}"), n);
    }
    for (s, i) in solid_info.iter().enumerate() {
        report.count(&format!("solid_{s}_rounds_tried"), i.rounds_tried);
        report.count(&format!("solid_{s}_round_chosen"), i.round_chosen);
    }
    let before: usize = components.iter().map(|c| c.surface.num_triangles()).sum();
    let after: usize = out_components.iter().map(|c| c.surface.num_triangles()).sum();
    report.count("triangles_before", before);
    report.count("triangles_after", after);
    let fallback: Vec<usize> = solid_info
        .iter()
        .enumerate()
        .filter(|(_, i)| i.rounds_tried > 0 && i.quality.iter().skip(1).all(|q| q.is_none()))
        .map(|(s, _)| s)
        .collect();
    report.count("solids_fallback", fallback.len());
    if !fallback.is_empty() {
        let why: Vec<String> = fallback
            .iter()
            .map(|&s| {
                let r: Vec<String> =
                    solid_info[s].rejections.iter().map(|(round, r)| format!("round {round}: {}", r.code())).collect();
                format!("solid {s} ({})", r.join(", "))
            })
            .collect();
        report.warn(
            "remesh_fallback",
            format!(
                "every remeshing round of {} of {n_solids} solid(s) was rejected; their DMTet surface is used: {}",
                fallback.len(),
                why.join("; ")
            ),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use calcmesh_mesh::TriSurface;

    #[test]
    fn bad_parameters_are_refused() {
        for p in [
            RemeshParams { cluster_fraction: 0.0, ..Default::default() },
            RemeshParams { cluster_fraction: 1.5, ..Default::default() },
            RemeshParams { max_distance_voxels: -1.0, ..Default::default() },
            RemeshParams { subdivide: 9, ..Default::default() },
        ] {
            assert!(matches!(remesh_candidates(&[], 0.4, &TriSurface::default(), &p), Err(RemeshError::BadParams(_))));
        }
        assert!(remesh_candidates(&[], 0.0, &TriSurface::default(), &RemeshParams::default()).is_err());
    }
}
