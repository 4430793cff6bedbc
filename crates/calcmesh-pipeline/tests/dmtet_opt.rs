//! DMTetOpt properties on the lattice heart (tests/common) and on small phantoms: the
//! full gradient chain (ΔV, ΔSDF → loss) against central finite differences, the loss
//! falls, heart nodes and contact triangles are untouched, every surface stays closed,
//! oriented and free of self-intersection, no background tetrahedron inverts, every node
//! keeps its sign, and the result is bit-identical for a seed whatever the thread count.

mod common;

use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::tet::orient;
use calcmesh_mesh::Volume;
use calcmesh_pipeline::background::NodeRole;
use calcmesh_pipeline::dmtet::{dmtet, DmtetOutput, DmtetParams, FAKE_SDF};
use calcmesh_pipeline::dmtet_opt::{dmtet_opt, OptParams, OptProblem, OptState};
use calcmesh_pipeline::metrics::{check_calc_surface, HeartIndex};
use common::*;

fn opt() -> OptParams {
    OptParams { enabled: true, ..Default::default() }
}

/// Ball on the wall touching leaflet 1 plus a free ball: contact, inside heart nodes, free
/// interior vertices.
fn lattice_case() -> (LatticeHeart, calcmesh_mesh::VolumeMesh, calcmesh_pipeline::background::BackgroundMesh, Volume<u8>)
{
    let lat = LatticeHeart::standard();
    let heart = lat.mesh();
    let bg = lat.background(&heart);
    let seg = segmentation(&lat, 4, |p| ball([6.0, 6.0, 6.0], 2.0)(p) || ball([9.0, 3.5, 9.0], 1.7)(p));
    (lat, heart, bg, seg)
}

/// A tiny deterministic generator for test states.
fn lcg(state: &mut u64) -> f64 {
    *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (*state >> 11) as f64 / (1u64 << 53) as f64
}

#[test]
fn full_chain_gradient_matches_central_finite_differences() {
    let (_, _, bg, seg) = lattice_case();
    // every term on, the fidelity term included
    let o = OptParams { fidelity_weight: 5.0, sdf_penalty: 0.5, ..opt() };
    let pb = OptProblem::new(&bg, &seg, &DmtetParams::default(), &o).unwrap();
    let n = pb.var_nodes().len();
    assert!(n > 20, "{n} variables");
    let mut r = 7u64;
    let mut st = pb.zero_state();
    for v in 0..n {
        if pb.is_movable(v) {
            st.dv[v] = [0, 1, 2].map(|_| 0.3 * (lcg(&mut r) - 0.5));
        }
        st.dsdf[v] = 0.2 * (lcg(&mut r) - 0.5);
    }
    let ev = pb.evaluate(&st);
    let f = |s: &OptState| pb.evaluate(s).total;
    let h = 1e-6;
    let gmax = ev.grad.dv.iter().flat_map(|g| g.iter()).chain(&ev.grad.dsdf).fold(0.0f64, |m, x| m.max(x.abs()));
    assert!(gmax > 0.0);
    let (mut checked_v, mut checked_q) = (0, 0);
    let mut worst: f64 = 0.0;
    for v in (0..n).step_by((n / 40).max(1)) {
        if pb.is_movable(v) {
            for a in 0..3 {
                let mut s = st.clone();
                s.dv[v][a] += h;
                let fp = f(&s);
                s.dv[v][a] -= 2.0 * h;
                let fm = f(&s);
                let fd = (fp - fm) / (2.0 * h);
                worst = worst.max((fd - ev.grad.dv[v][a]).abs() / (1e-3 * gmax + fd.abs().max(ev.grad.dv[v][a].abs())));
                checked_v += 1;
            }
        }
        let mut s = st.clone();
        s.dsdf[v] += h;
        let fp = f(&s);
        s.dsdf[v] -= 2.0 * h;
        let fm = f(&s);
        let fd = (fp - fm) / (2.0 * h);
        worst = worst.max((fd - ev.grad.dsdf[v]).abs() / (1e-3 * gmax + fd.abs().max(ev.grad.dsdf[v].abs())));
        checked_q += 1;
    }
    assert!(checked_v > 20 && checked_q > 10, "{checked_v} ΔV and {checked_q} ΔSDF coordinates checked");
    assert!(worst < 1e-3, "worst relative gradient error {worst}");
}

/// Every property the optimised output must keep, against the unoptimised one.
fn check_against_dmtet(
    heart: &calcmesh_mesh::VolumeMesh,
    bg: &calcmesh_pipeline::background::BackgroundMesh,
    base: &DmtetOutput,
    out: &DmtetOutput,
    what: &str,
) {
    let idx = HeartIndex::new(heart, &bg.heart_surface);
    assert_eq!(out.components.len(), base.components.len(), "{what}");
    for (i, (c, b)) in out.components.iter().zip(&base.components).enumerate() {
        let chk = check_calc_surface(&c.surface, &idx, 1e-9);
        assert!(chk.ok(), "{what}: component {i}: {}", chk.problems());
        assert_eq!(chk.self_intersections, 0);
        assert_eq!(c.surface.num_triangles(), b.surface.num_triangles(), "{what}");
        assert_eq!(c.contact, b.contact, "{what}: contact flags");
        assert_eq!(c.bg_node, b.bg_node, "{what}");
        assert_eq!(c.solid, b.solid, "{what}");
        let vn = c.surface.vertex_node.as_ref().unwrap();
        assert_eq!(Some(vn), b.surface.vertex_node.as_ref());
        for (v, &n) in vn.iter().enumerate() {
            if n != NO_NODE {
                // heart nodes bit-identical
                assert_eq!(c.surface.vertices[v], heart.nodes[n as usize], "{what}");
            }
            if c.bg_node[v] != NO_NODE {
                assert_eq!(c.surface.vertices[v], b.surface.vertices[v], "{what}: a node vertex moved");
            }
        }
        // contact triangles unchanged (same vertices, same order)
        for (t, &ct) in c.contact.iter().enumerate() {
            if ct {
                assert_eq!(c.surface.triangles[t], b.surface.triangles[t], "{what}");
            }
        }
        let vol = calcmesh_mesh::topology::enclosed_volume(&c.surface);
        let vol0 = calcmesh_mesh::topology::enclosed_volume(&b.surface);
        assert_eq!(vol > 0.0, vol0 > 0.0, "{what}: orientation");
    }
    // signs: zero stays zero, fake stays fake, others keep their sign
    for (n, (&s, &s0)) in out.sdf.iter().zip(&base.sdf).enumerate() {
        if s0 == 0.0 || s0 == FAKE_SDF {
            assert_eq!(s.to_bits(), s0.to_bits(), "{what}: node {n}");
        } else {
            assert_eq!(s > 0.0, s0 > 0.0, "{what}: node {n} changed sign ({s0} → {s})");
        }
        if bg.roles[n] == NodeRole::Fake {
            assert_eq!(s, FAKE_SDF);
        }
    }
}

#[test]
fn optimised_lattice_surfaces_keep_every_property_and_the_loss_falls() {
    let (_, heart, bg, seg) = lattice_case();
    let p = DmtetParams::default();
    let base = dmtet(&bg, &seg, &p).unwrap();
    let o = opt();
    let pb = OptProblem::new(&bg, &seg, &p, &o).unwrap();
    let (st, stats) = pb.optimise(pb.initial_state());
    assert_eq!(stats.iterations, o.iterations);
    assert!(stats.end_total < 0.8 * stats.start_total, "loss {} → {}", stats.start_total, stats.end_total);
    let out = pb.surface(&st);
    check_against_dmtet(&heart, &bg, &base, &out, "lattice");
    // something moved
    let moved = out.components[0]
        .surface
        .vertices
        .iter()
        .zip(&base.components[0].surface.vertices)
        .filter(|(a, b)| a != b)
        .count();
    assert!(moved > 10, "{moved} vertices moved");
    // no background tetrahedron inverted; boundary nodes fixed
    let nodes = pb.node_positions(&st);
    for t in bg.domain_tets() {
        let q = t.map(|v| nodes[v as usize]);
        assert!(orient(q[0], q[1], q[2], q[3]) > 0.0, "tet {t:?} inverted");
    }
    for (n, r) in bg.roles.iter().enumerate() {
        if *r != NodeRole::Interior {
            assert_eq!(nodes[n], bg.nodes[n]);
        }
    }
    // the stage function reports the same thing
    let staged = dmtet_opt(&bg, &seg, &p, &o).unwrap();
    assert_eq!(staged.components, out.components);
    assert_eq!(staged.report.stage, "dmtet_opt");
    assert_eq!(staged.report.counts["opt_iterations"], o.iterations as u64);
    assert_eq!(staged.report.counts["triangles"], base.report.counts["triangles"]);
    assert!(staged.report.values["loss_total_end"] < staged.report.values["loss_total_start"]);
}

#[test]
fn aggressive_steps_are_damped_and_never_invert_a_background_tet() {
    let (_, heart, bg, seg) = lattice_case();
    let p = DmtetParams::default();
    let base = dmtet(&bg, &seg, &p).unwrap();
    // a huge learning rate: most steps would fold the background
    let o = OptParams { learning_rate: 2.0, iterations: 40, ..opt() };
    let pb = OptProblem::new(&bg, &seg, &p, &o).unwrap();
    let (st, stats) = pb.optimise(pb.initial_state());
    assert!(stats.rejected_steps > 0, "the check never fired");
    let nodes = pb.node_positions(&st);
    for t in bg.domain_tets() {
        let q = t.map(|v| nodes[v as usize]);
        assert!(orient(q[0], q[1], q[2], q[3]) > 0.0, "tet {t:?} inverted");
    }
    check_against_dmtet(&heart, &bg, &base, &pb.surface(&st), "aggressive");
}

#[test]
fn zero_iterations_and_zero_initialisation_give_dmtet_bit_for_bit() {
    let (_, _, bg, seg) = lattice_case();
    let p = DmtetParams::default();
    let base = dmtet(&bg, &seg, &p).unwrap();
    let o = OptParams { iterations: 0, init_scale: 0.0, resplit_quads: false, ..opt() };
    let out = dmtet_opt(&bg, &seg, &p, &o).unwrap();
    assert_eq!(out.components, base.components);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&out.sdf), bits(&base.sdf));
}

#[test]
fn same_seed_same_bits_for_any_thread_count_and_another_seed_differs() {
    let (_, _, bg, seg) = lattice_case();
    let p = DmtetParams::default();
    let run = |threads: usize, seed: u64| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| dmtet_opt(&bg, &seg, &p, &OptParams { seed, init_scale: 0.05, ..opt() }).unwrap())
    };
    let bits = |o: &DmtetOutput| -> Vec<u64> {
        o.components.iter().flat_map(|c| c.surface.vertices.iter().flat_map(|v| v.map(f64::to_bits))).collect()
    };
    let a = run(1, 3);
    let b = run(3, 3);
    let c = run(2, 3);
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(bits(&a), bits(&c));
    assert_eq!(a.components, b.components);
    let d = run(2, 4);
    assert_ne!(bits(&a), bits(&d));
}

#[test]
fn bad_parameters_are_clear_errors() {
    let (_, _, bg, seg) = lattice_case();
    let p = DmtetParams::default();
    for (o, word) in [
        (OptParams { learning_rate: -1.0, ..opt() }, "learning"),
        (OptParams { lambda: [1.0, f64::NAN, 1.0, 1.0], ..opt() }, "lambda"),
        (OptParams { max_abs_sdf: 0.1, ..opt() }, "max_abs_sdf"),
        (OptParams { min_volume_fraction: 0.0, ..opt() }, "min_volume_fraction"),
        (OptParams { alpha_deg: 200.0, ..opt() }, "alpha"),
    ] {
        let e = dmtet_opt(&bg, &seg, &p, &o).unwrap_err().to_string();
        assert!(e.contains(word), "{e}");
    }
}

/// Small phantoms of every calcified preset: the optimised surfaces keep every property.
#[test]
fn small_phantoms_keep_every_property() {
    use calcmesh_phantom::{generate_model, PhantomParams, Preset};
    use calcmesh_pipeline::background::{background, BackgroundParams};
    use calcmesh_pipeline::mesh_stage::prepare_segmentation;
    use calcmesh_pipeline::parts::PartMap;
    for (preset, seed) in [(Preset::Mild, 1), (Preset::Moderate, 2), (Preset::Severe, 3)] {
        let ph = generate_model(&PhantomParams { seed, preset, size: 48, spacing: 3.2, ..Default::default() }).unwrap();
        let roles = PartMap::default().classify(&ph.heart).unwrap();
        let sp = ph.truth_fine.spacing();
        let fine = sp[0].min(sp[1]).min(sp[2]);
        let bp = BackgroundParams::default();
        let y = prepare_segmentation(&ph.truth_fine, &ph.heart, (bp.offset_voxels + 3.0) * 3.0 * fine, 1).unwrap();
        let bg = background(&ph.heart, &roles, 3.0 * fine, fine, Some(&y), &bp).unwrap();
        let p = DmtetParams::default();
        let base = dmtet(&bg, &y, &p).unwrap();
        let out = dmtet_opt(&bg, &y, &p, &opt()).unwrap();
        check_against_dmtet(&ph.heart, &bg, &base, &out, &format!("{preset:?}"));
    }
}
