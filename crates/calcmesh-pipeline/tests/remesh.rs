//! ConstrainedRemesh on small phantoms (issue 5, point 2): contact faces, their vertices
//! and every heart-node vertex bit-identical; every surface check still passes; a run
//! whose rounds are all rejected falls back to the input and says so; same seed, same
//! bits whatever the thread count; `mesh_stage` with the remeshing still succeeds.

use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{intersect, topology, VolumeMesh};
use calcmesh_phantom::{generate_model, PhantomModel, PhantomParams, Preset};
use calcmesh_pipeline::background::{background, BackgroundMesh, BackgroundParams};
use calcmesh_pipeline::dmtet::{dmtet, CalcSurface, DmtetParams};
use calcmesh_pipeline::improve::ImproveParams;
use calcmesh_pipeline::mesh_stage::{mesh, prepare_segmentation, MeshParams};
use calcmesh_pipeline::metrics::{check_calc_surface, HeartIndex};
use calcmesh_pipeline::parts::{CellRoles, PartMap};
use calcmesh_pipeline::remesh::{remesh_and_tetrahedralize, RemeshOutput, RemeshParams};
use calcmesh_pipeline::tetrahedralize::TetgenParams;

const IMAGE_SPACING: f64 = 1.25;
const FINE: f64 = IMAGE_SPACING / 3.0;

struct Case {
    ph: PhantomModel,
    roles: CellRoles,
    bg: BackgroundMesh,
    comps: Vec<CalcSurface>,
}

fn case(seed: u64, preset: Preset) -> Case {
    let ph = generate_model(&PhantomParams { seed, preset, size: 44, ..Default::default() }).unwrap();
    let roles = PartMap::default().classify(&ph.heart).unwrap();
    let y = prepare_segmentation(&ph.truth_fine, &ph.heart, 16.25, 1).unwrap();
    let bg = background(&ph.heart, &roles, IMAGE_SPACING, FINE, Some(&y), &BackgroundParams::default()).unwrap();
    let comps = dmtet(&bg, &y, &DmtetParams::default()).unwrap().components;
    assert!(!comps.is_empty(), "seed {seed}: no calcification");
    Case { ph, roles, bg, comps }
}

fn run(c: &Case, p: &RemeshParams) -> RemeshOutput {
    remesh_and_tetrahedralize(
        &c.comps,
        FINE,
        &c.ph.heart,
        &c.roles,
        &TetgenParams::default(),
        &ImproveParams::default(),
        p,
    )
    .unwrap()
}

fn on() -> RemeshParams {
    RemeshParams { enabled: true, ..Default::default() }
}

fn sorted(mut k: [u32; 3]) -> [u32; 3] {
    k.sort_unstable();
    k
}

/// Heart-node triples of the contact triangles with their corner coordinates (bits).
fn contact_faces(c: &CalcSurface) -> Vec<([u32; 3], [[u64; 3]; 3])> {
    let vn = c.surface.vertex_node.as_ref().unwrap();
    let mut v: Vec<([u32; 3], [[u64; 3]; 3])> = c
        .surface
        .triangles
        .iter()
        .zip(&c.contact)
        .filter(|(_, &x)| x)
        .map(|(t, _)| {
            let k = sorted(t.map(|i| vn[i as usize]));
            let pos = k.map(|n| {
                let i = vn.iter().position(|&m| m == n).unwrap();
                c.surface.vertices[i].map(f64::to_bits)
            });
            (k, pos)
        })
        .collect();
    v.sort_unstable();
    v
}

fn heart_vertices(c: &CalcSurface) -> Vec<(u32, [u64; 3])> {
    let vn = c.surface.vertex_node.as_ref().unwrap();
    let mut v: Vec<(u32, [u64; 3])> = (0..c.surface.num_vertices())
        .filter(|&i| vn[i] != NO_NODE)
        .map(|i| (vn[i], c.surface.vertices[i].map(f64::to_bits)))
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

fn assert_heart_nodes_exact(heart: &VolumeMesh, c: &CalcSurface) {
    for (n, bits) in heart_vertices(c) {
        assert_eq!(heart.nodes[n as usize].map(f64::to_bits), bits, "heart node {n} moved");
    }
}

#[test]
fn contact_faces_their_vertices_and_heart_nodes_are_bit_identical() {
    for (seed, preset) in [(2, Preset::Moderate), (3, Preset::Severe)] {
        let c = case(seed, preset);
        let out = run(&c, &on());
        assert_eq!(out.components.len(), c.comps.len());
        assert!(out.solids.iter().any(|s| s.rounds_accepted > 0), "seed {seed}: no round accepted");
        for (a, b) in c.comps.iter().zip(&out.components) {
            assert_eq!(contact_faces(a), contact_faces(b), "seed {seed}: contact faces changed");
            assert_eq!(heart_vertices(a), heart_vertices(b), "seed {seed}: heart vertices changed");
            assert_eq!(a.solid, b.solid);
            assert_heart_nodes_exact(&c.ph.heart, b);
            assert_eq!(b.bg_node.len(), b.surface.num_vertices());
            assert_eq!(b.contact.len(), b.surface.num_triangles());
        }
        // the stitched calcification uses exactly the heart nodes of the surfaces
        assert_eq!(out.calc.report.counts["merged_nodes"] as usize, out.calc.merged_nodes());
    }
}

#[test]
fn every_candidate_round_passes_the_surface_checks() {
    let c = case(2, Preset::Moderate);
    let index = HeartIndex::new(&c.ph.heart, &c.bg.heart_surface);
    let hs = topology::boundary_surface(&c.ph.heart, |k| c.roles.roles[k].is_valve_tissue());
    let chains = calcmesh_pipeline::remesh::remesh_candidates(&c.comps, FINE, &hs, &on()).unwrap();
    let mut checked = 0;
    for ch in &chains {
        for (r, cand) in ch.candidates.iter().enumerate() {
            for (k, s) in cand.iter().enumerate() {
                let m = ch.members[k];
                let mut chk = check_calc_surface(&s.surface, &index, 1e-9);
                chk.cavity = c.comps[m].solid as usize != m;
                assert!(chk.ok(), "solid {:?} round {r}: {}", ch.members, chk.problems());
                assert_eq!(chk.bad_non_manifold_edges, 0);
                let rep = topology::check_surface(&s.surface);
                assert!(rep.is_closed_oriented(), "{rep}");
                assert!(intersect::self_intersections(&s.surface).is_empty());
                assert_eq!(
                    chk.contact_triangles,
                    s.contact.iter().filter(|&&x| x).count(),
                    "contact flags are the heart triangles"
                );
                checked += (r > 0) as usize;
            }
        }
    }
    assert!(checked > 0, "no remeshed round to check");
}

#[test]
fn when_every_round_is_rejected_the_input_is_kept_and_the_report_says_so() {
    let c = case(2, Preset::Moderate);
    // no distance to the input allowed: every round is rejected
    let p = RemeshParams { max_distance_voxels: 0.0, ..on() };
    let out = run(&c, &p);
    for (a, b) in c.comps.iter().zip(&out.components) {
        assert_eq!(a.surface, b.surface);
        assert_eq!(a.contact, b.contact);
    }
    assert!(out.solids.iter().all(|s| s.round_chosen == 0 && s.rounds_accepted == 0));
    let w = out.report.warnings.iter().find(|w| w.code == "remesh_fallback").expect("fallback warning");
    assert!(w.message.contains("distance"), "{}", w.message);
    assert_eq!(out.report.counts["solids_remeshed"], 0);
    assert!(out.report.counts["rejected_distance"] > 0);
    assert_eq!(out.report.counts["solids_fallback"] as usize, out.solids.iter().filter(|s| s.rounds_tried > 0).count());
    // the same tetrahedra as without remeshing
    let plain = calcmesh_pipeline::tetrahedralize::tetrahedralize(
        &c.comps,
        &c.ph.heart,
        &c.roles,
        &TetgenParams::default(),
        &ImproveParams::default(),
    )
    .unwrap();
    assert_eq!(plain.tets, out.calc.tets);
    assert_eq!(plain.nodes, out.calc.nodes);
}

#[test]
fn same_seed_same_bits_whatever_the_thread_count() {
    let c = case(2, Preset::Moderate);
    let p = RemeshParams { seed: 42, ..on() };
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| run(&c, &p));
    let four = rayon::ThreadPoolBuilder::new().num_threads(4).build().unwrap().install(|| run(&c, &p));
    // per component: vertex coordinates as bits, triangles
    type SurfaceBits = Vec<(Vec<[u64; 3]>, Vec<[u32; 3]>)>;
    let bits = |o: &RemeshOutput| -> SurfaceBits {
        o.components
            .iter()
            .map(|s| (s.surface.vertices.iter().map(|p| p.map(f64::to_bits)).collect(), s.surface.triangles.clone()))
            .collect()
    };
    assert_eq!(bits(&one), bits(&four));
    assert_eq!(one.calc.tets, four.calc.tets);
    assert_eq!(one.calc.nodes, four.calc.nodes);
    let plain = |o: &RemeshOutput| {
        o.solids
            .iter()
            .map(|s| calcmesh_pipeline::remesh::SolidRemesh { seconds_rounds: 0.0, ..s.clone() })
            .collect::<Vec<_>>()
    };
    assert_eq!(plain(&one), plain(&four));
    // another seed draws other clusters
    let other = run(&c, &RemeshParams { seed: 43, ..on() });
    let remeshed = one.solids.iter().any(|s| s.rounds_accepted > 0);
    if remeshed {
        let cands = |o: &RemeshOutput| o.solids.iter().map(|s| s.candidate_triangles.clone()).collect::<Vec<_>>();
        assert_ne!(cands(&one), cands(&other), "the seed has no effect");
    }
}

#[test]
fn remeshing_never_makes_a_solid_worse() {
    for (seed, preset) in [(2, Preset::Moderate), (4, Preset::Mild)] {
        let c = case(seed, preset);
        let p = on();
        let out = run(&c, &p);
        for s in &out.solids {
            let chosen = s.quality[s.round_chosen].expect("the chosen candidate was tetrahedralised");
            let Some(input) = s.quality[0] else { continue };
            let guard = p.min_dihedral_guard_deg;
            if chosen.min_dihedral_deg < guard || input.min_dihedral_deg >= guard {
                // no guard trade: |J| and the minimum dihedral are both at least the input's
                assert!(chosen.mean_scaled_jacobian >= input.mean_scaled_jacobian, "{s:?}");
                assert!(chosen.min_dihedral_deg >= input.min_dihedral_deg.min(guard), "{s:?}");
            } else {
                // the chosen one reaches the guard the input misses
                assert!(input.min_dihedral_deg < guard && chosen.min_dihedral_deg >= guard);
            }
        }
    }
}

#[test]
fn mesh_stage_with_remeshing_passes_its_checks_on_small_phantoms() {
    for (seed, preset) in [(1, Preset::Mild), (3, Preset::Severe)] {
        let ph = generate_model(&PhantomParams { seed, preset, size: 44, ..Default::default() }).unwrap();
        let off = MeshParams { resample_factor: 1, ..Default::default() };
        let with = MeshParams { remesh: on(), ..off.clone() };
        let a = mesh(&ph.truth_fine, &ph.heart, &off).unwrap();
        let b = mesh(&ph.truth_fine, &ph.heart, &with).unwrap();
        let rb = &b.report;
        assert!(rb.stages.iter().any(|s| s.stage == "remesh"));
        assert!(rb.metrics.surface_checks.iter().all(|c| c.ok()), "{preset:?}: {:?}", rb.metrics.failure);
        if a.report.metrics.success {
            assert!(rb.metrics.success, "{preset:?}: {:?}", rb.metrics.failure);
        }
        assert_eq!(rb.metrics.quality.inverted, 0);
        // the heart is kept exactly
        let nn = ph.heart.num_nodes();
        assert_eq!(&b.mesh.nodes[..nn], &ph.heart.nodes[..]);
        assert_eq!(&b.mesh.connectivity[..ph.heart.connectivity.len()], &ph.heart.connectivity[..]);
        // close to the unremeshed result
        let (da, db) = (a.report.metrics.dice.unwrap(), rb.metrics.dice.unwrap());
        assert!(db > da - 0.03, "{preset:?}: dice {da} → {db}");
        assert!(rb.metrics.cd_mm.unwrap() < a.report.metrics.cd_mm.unwrap() + 0.05 * 3.0 * FINE);
    }
}
