//! One remeshing round of a solid (see the module docs of `remesh`, steps 1–5) and the
//! chain of rounds of every solid, each candidate tetrahedralised as soon as it exists.

use super::acvd::cluster_vertices;
use super::build::{build_member, relax, Tri, Work};
use super::context::{fidelity, SolidCtx};
use super::params::{Rejection, RemeshError, RemeshParams};
use super::repair::{intersection_flags, RoundStats};
use super::select::{choose, run_quality};
use super::subdivide::subdivide;
use super::surface::{dual_areas, euler_and_components};
use crate::dmtet::CalcSurface;
use crate::tetrahedralize::{run_tetgen, solid_plc, solids, TetRun, TetgenParams};
use calcmesh_mesh::rng::SplitMix64;
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::{topology, TriSurface};
use rayon::prelude::*;
use std::time::Instant;

/// Seed of one round of one member of one solid.
fn round_seed(seed: u64, solid: usize, member: usize, round: usize) -> u64 {
    let mut g = SplitMix64(seed ^ 0x5eed_ac5d);
    let a = g.next_u64() ^ (solid as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut g = SplitMix64(a);
    let b = g.next_u64() ^ ((member as u64) << 32 | round as u64);
    SplitMix64(b).next_u64()
}

/// A member of a round before its triangulation: the previous surface `c0` subdivided
/// ([`RemeshParams::subdivide`] times), its vertices clustered (seeds: the cluster
/// fraction of `c0`'s free vertices), fixed vertices locked and pinned.
fn prepare_member(ctx: &SolidCtx, c0: &CalcSurface, m: usize, round: usize, p: &RemeshParams) -> Work {
    let fixed0 = ctx.fixed_vertices(c0);
    let free0 = fixed0.iter().filter(|&&f| !f).count();
    let mut c = c0.clone();
    let mut fixed = fixed0;
    let mut home: Vec<[u32; 3]> = (0..c0.surface.num_vertices() as u32).map(|v| [v, u32::MAX, u32::MAX]).collect();
    for _ in 0..p.subdivide {
        let (c2, h2) = subdivide(ctx, &c, &fixed, &home);
        c = c2;
        home = h2;
        fixed = ctx.fixed_vertices(&c);
    }
    let seeds = (p.cluster_fraction * free0 as f64).round() as usize;
    let cl = cluster_vertices(&c.surface, &fixed, seeds, round_seed(p.seed, ctx.index, m, round), p.max_sweeps);
    let nonmanifold = (0..c.surface.num_vertices()).map(|v| cl.fixed[v] && !fixed[v]).collect();
    let mut locked = vec![false; cl.num_clusters];
    let mut pinned = vec![u32::MAX; cl.num_clusters];
    for v in 0..c.surface.num_vertices() {
        if cl.fixed[v] {
            locked[cl.cluster[v] as usize] = true;
            pinned[cl.cluster[v] as usize] = v as u32;
        }
    }
    Work {
        rho: dual_areas(&c.surface),
        prev: c,
        home,
        cluster: cl.cluster,
        num_clusters: cl.num_clusters,
        locked,
        pinned,
        nonmanifold,
    }
}

/// One remeshing round of a solid: `prev` (its members) → the next surfaces.
fn remesh_round(
    prev: &[CalcSurface],
    ctx: &SolidCtx,
    round: usize,
    p: &RemeshParams,
    stats: &mut RoundStats,
) -> Result<Vec<CalcSurface>, Rejection> {
    let mut work: Vec<Work> = prev.iter().enumerate().map(|(m, c0)| prepare_member(ctx, c0, m, round, p)).collect();
    let mut tris: Vec<Tri>;
    let mut pass = 0;
    loop {
        tris = work.iter().enumerate().map(|(m, w)| w.triangulate(ctx, m, p.project)).collect();
        for (m, t) in tris.iter_mut().enumerate() {
            relax(t, ctx, m, p.smoothing);
        }
        for (w, t) in work.iter().zip(tris.iter_mut()) {
            w.check(t);
        }
        intersection_flags(&work, &mut tris, ctx);
        for t in &tris {
            for k in 0..7 {
                stats.flags[k] += t.why[k];
            }
        }
        // flags on single-vertex clusters alone mark what the previous round already had
        let any_bad = tris.iter().any(|t| t.bad.iter().zip(&t.rep).any(|(&b, &r)| b && r == u32::MAX));
        if !any_bad {
            break;
        }
        if pass >= p.max_repairs {
            return Err(Rejection::Repair);
        }
        pass += 1;
        stats.passes += 1;
        for (w, t) in work.iter_mut().zip(&tris) {
            w.revert(&t.bad, &t.rep);
        }
    }
    let out: Vec<CalcSurface> = work.iter().zip(&tris).map(|(w, t)| build_member(w, t)).collect();
    for (m, c) in out.iter().enumerate() {
        if euler_and_components(&c.surface) != ctx.topo[m] {
            return Err(Rejection::Topology);
        }
        let v = topology::enclosed_volume(&c.surface);
        if v * ctx.volumes[m] <= 0.0 || v.is_nan() {
            return Err(Rejection::Volume);
        }
    }
    Ok(out)
}

/// The remeshing rounds of one solid.
#[derive(Clone, Debug, Default)]
pub struct SolidRounds {
    /// Component indices: the outer surface, then its cavities.
    pub members: Vec<usize>,
    /// Candidate surfaces, per round (index 0: the input), each with one surface per member.
    pub candidates: Vec<Vec<CalcSurface>>,
    /// Per candidate: (largest, mean) distance to the input (mm), relative volume change.
    pub fidelity: Vec<[f64; 3]>,
    /// Rounds tried.
    pub rounds_tried: usize,
    /// The round that ended the chain and why, if one was rejected.
    pub rejected: Option<(usize, Rejection)>,
    /// Seconds spent.
    pub seconds: f64,
    /// Repair statistics over all rounds.
    pub repairs: RoundStats,
}

/// Runs the remeshing rounds of every solid of `components` (no TetGen): round 0 is the
/// input, then each accepted round (see the module docs of `remesh`). `heart_surface` is
/// the wall + leaflet boundary surface (`vertex_node` = heart nodes; the candidates must
/// not cross it), `spacing_mm` the y_ca2 voxel size. Solids in [`crate::tetrahedralize`]
/// order, computed in parallel.
pub fn remesh_candidates(
    components: &[CalcSurface],
    spacing_mm: f64,
    heart_surface: &TriSurface,
    params: &RemeshParams,
) -> Result<Vec<SolidRounds>, RemeshError> {
    let heart_bvh = TriangleBvh::new(heart_surface);
    Ok(chains(components, spacing_mm, (heart_surface, &heart_bvh), params, None)?.into_iter().map(|(c, _)| c).collect())
}

/// A solid's rounds with the TetGen run of each candidate (when asked for).
pub(super) type Chain = (SolidRounds, Vec<Option<TetRun>>);

/// The rounds of every solid; with `tet`, each candidate is tetrahedralised as soon as it
/// exists and a solid stops after [`RemeshParams::patience`] rounds without a better one.
/// `heart` is the wall + leaflet boundary and its BVH.
pub(super) fn chains(
    components: &[CalcSurface],
    spacing_mm: f64,
    (heart_surface, heart_bvh): (&TriSurface, &TriangleBvh),
    params: &RemeshParams,
    tet: Option<&TetgenParams>,
) -> Result<Vec<Chain>, RemeshError> {
    params.validate()?;
    if !(spacing_mm > 0.0 && spacing_mm.is_finite()) {
        return Err(RemeshError::BadParams(format!("spacing_mm {spacing_mm} must be positive")));
    }
    let solid_list = solids(components);
    let evaluate = |cand: &[CalcSurface]| -> Option<TetRun> {
        let tet = tet?;
        let idx: Vec<usize> = (0..cand.len()).collect();
        Some(run_tetgen(&solid_plc(cand, &idx), tet, cand.len() > 1))
    };
    Ok(solid_list
        .par_iter()
        .map(|members| {
            let t = Instant::now();
            let inputs: Vec<CalcSurface> = members.iter().map(|&m| components[m].clone()).collect();
            let ctx = SolidCtx::new(members[0], inputs.clone(), heart_surface, heart_bvh, spacing_mm);
            let mut out = SolidRounds { members: members.clone(), ..Default::default() };
            let mut runs = vec![evaluate(&inputs)];
            let mut quality = vec![runs[0].as_ref().and_then(run_quality)];
            out.fidelity.push([0.0; 3]);
            out.candidates.push(inputs);
            for round in 1..=params.iterations {
                if tet.is_some() {
                    let best = choose(&quality, params.min_dihedral_guard_deg).unwrap_or(0);
                    if quality.len() > best + params.patience.max(1) {
                        break;
                    }
                }
                let prev = out.candidates.last().unwrap();
                out.rounds_tried += 1;
                match remesh_round(prev, &ctx, round, params, &mut out.repairs) {
                    Ok(next) => {
                        if next.iter().zip(prev).all(|(a, b)| a.surface == b.surface) {
                            out.rounds_tried -= 1;
                            break; // nothing left to cluster
                        }
                        let f = fidelity(&ctx, &next);
                        let rej = if f[0] > params.max_distance_voxels * ctx.spacing
                            || f[1] > params.mean_distance_voxels * ctx.spacing
                        {
                            Some(Rejection::Distance)
                        } else if f[2] > params.max_volume_change {
                            Some(Rejection::Volume)
                        } else {
                            None
                        };
                        if let Some(r) = rej {
                            out.rejected = Some((round, r));
                            break;
                        }
                        let run = evaluate(&next);
                        quality.push(run.as_ref().and_then(run_quality));
                        runs.push(run);
                        out.fidelity.push(f);
                        out.candidates.push(next);
                    }
                    Err(r) => {
                        out.rejected = Some((round, r));
                        break;
                    }
                }
            }
            out.seconds = t.elapsed().as_secs_f64();
            (out, runs)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::super::surface::test_surfaces::*;
    use super::super::surface::vertex_node_of;
    use super::*;
    use calcmesh_mesh::intersect;
    use calcmesh_mesh::quality::norm;
    use calcmesh_mesh::surface::NO_NODE;

    #[test]
    fn a_round_keeps_fixed_vertices_and_gives_a_closed_manifold() {
        let c = capped_sphere(3, 1.2);
        let p = RemeshParams { iterations: 4, ..Default::default() };
        let r = remesh_candidates(std::slice::from_ref(&c), 0.4, &TriSurface::default(), &p).unwrap();
        assert!(r[0].candidates.len() >= 3, "{:?}", r[0].rejected);
        let free0 = (0..c.surface.num_vertices()).filter(|&v| vertex_node_of(&c, v) == NO_NODE).count();
        for (k, cand) in r[0].candidates.iter().enumerate().skip(1) {
            let s = &cand[0];
            let rep = topology::check_surface(&s.surface);
            assert!(rep.is_closed_manifold(), "round {k}: {rep}");
            assert!(intersect::self_intersections(&s.surface).is_empty(), "round {k}");
            assert_eq!(euler_and_components(&s.surface), (2, 1));
            // every tagged input vertex is there, bit for bit, with its tag
            for v in 0..c.surface.num_vertices() {
                let n = vertex_node_of(&c, v);
                if n != NO_NODE {
                    let i =
                        (0..s.surface.num_vertices()).find(|&i| vertex_node_of(s, i) == n).expect("heart vertex lost");
                    assert_eq!(s.surface.vertices[i].map(f64::to_bits), c.surface.vertices[v].map(f64::to_bits));
                }
            }
            assert_eq!(s.contact.iter().filter(|&&x| x).count(), c.contact.iter().filter(|&&x| x).count());
            if k == 1 {
                // 80 % as many clusters as free vertices
                let free1 = (0..s.surface.num_vertices()).filter(|&v| vertex_node_of(s, v) == NO_NODE).count();
                let want = 0.8 * free0 as f64;
                assert!((free1 as f64 - want).abs() <= 0.05 * want + 2.0, "{free1} free vertices, want ≈ {want}");
            }
        }
    }

    #[test]
    fn a_sphere_round_improves_triangle_shapes_and_keeps_close() {
        let s = calc(icosphere(3, 2.0, [0.0; 3]));
        // jitter the vertices tangentially so the input has poor triangles
        let mut g = SplitMix64(11);
        let mut noisy = s.clone();
        for p in noisy.surface.vertices.iter_mut() {
            let d = [0, 1, 2].map(|_| (g.below(1000) as f64 / 1000.0 - 0.5) * 0.12);
            let q = [p[0] + d[0], p[1] + d[1], p[2] + d[2]];
            let l = norm(q);
            *p = q.map(|x| 2.0 * x / l);
        }
        let mean_min_angle = |s: &TriSurface| {
            (0..s.num_triangles())
                .map(|t| {
                    let c = s.corners(t);
                    calcmesh_mesh::quality::triangle_min_angle(c[0], c[1], c[2])
                })
                .sum::<f64>()
                / s.num_triangles() as f64
        };
        let p = RemeshParams { iterations: 1, smoothing: 2, ..Default::default() };
        let r = remesh_candidates(&[noisy.clone()], 0.4, &TriSurface::default(), &p).unwrap();
        let out = &r[0].candidates[1][0].surface;
        assert!(
            mean_min_angle(out) > mean_min_angle(&noisy.surface),
            "{} vs {}",
            mean_min_angle(out),
            mean_min_angle(&noisy.surface)
        );
        let f = r[0].fidelity[1];
        assert!(f[0] < 0.4 * 0.75 && f[1] < 0.04 && f[2] < 0.03, "{f:?}");
    }
}
