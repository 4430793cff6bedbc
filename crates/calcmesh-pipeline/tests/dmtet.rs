//! DMTet contact-matching properties on hand-made hard cases over a structured
//! background (tests/common): every case must give closed, oriented, edge-manifold (or
//! heart-forced), self-intersection-free components whose heart vertices are heart nodes,
//! and whose contact triangles are heart triangles.

mod common;

use calcmesh_mesh::surface::NO_NODE;
use calcmesh_mesh::{voxelize, Volume, VolumeMesh};
use calcmesh_pipeline::background::BackgroundMesh;
use calcmesh_pipeline::dmtet::{dmtet, BoundaryRule, DmtetOutput, DmtetParams};
use calcmesh_pipeline::metrics::{check_calc_surface, dice, HeartIndex};
use common::*;
use rand::{Rng, SeedableRng};

struct Fixture {
    lattice: LatticeHeart,
    heart: VolumeMesh,
    bg: BackgroundMesh,
}

fn fixture() -> Fixture {
    let lattice = LatticeHeart::standard();
    let heart = lattice.mesh();
    let bg = lattice.background(&heart);
    Fixture { lattice, heart, bg }
}

/// Runs DMTet and asserts every required property; returns the output and its Dice
/// against the segmentation.
fn run_and_check(f: &Fixture, seg: &Volume<u8>, params: &DmtetParams, what: &str) -> (DmtetOutput, f64) {
    let out = dmtet(&f.bg, seg, params).unwrap_or_else(|e| panic!("{what}: {e}"));
    let idx = HeartIndex::new(&f.heart, &f.bg.heart_surface);
    for (i, c) in out.components.iter().enumerate() {
        let chk = check_calc_surface(&c.surface, &idx, 1e-9);
        assert!(chk.ok(), "{what}: component {i}: {}", chk.problems());
        // the contact flags agree with the heart triangles
        assert_eq!(c.contact.iter().filter(|&&x| x).count(), chk.contact_triangles, "{what}");
        // heart-tagged vertices are exactly background heart nodes
        let vn = c.surface.vertex_node.as_ref().unwrap();
        for (v, &n) in vn.iter().enumerate() {
            if n != NO_NODE {
                assert_eq!(c.surface.vertices[v], f.heart.nodes[n as usize], "{what}");
                assert_eq!(f.bg.heart_node[c.bg_node[v] as usize], n, "{what}");
            }
        }
    }
    let vox = voxelize::voxelize_surface(&out.combined(), seg.dims, *seg.affine());
    let d = dice(&vox, seg).unwrap_or(1.0);
    (out, d)
}

#[test]
fn empty_segmentation_gives_no_surface() {
    let f = fixture();
    let seg = segmentation(&f.lattice, 4, |_| false);
    let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), "empty");
    assert_eq!(out.num_triangles(), 0);
    assert!(out.components.is_empty());
}

#[test]
fn free_ball_is_one_closed_surface_without_heart_vertices() {
    let f = fixture();
    let seg = segmentation(&f.lattice, 4, ball([8.0, 4.0, 9.0], 1.6));
    let (out, d) = run_and_check(&f, &seg, &DmtetParams::default(), "free ball");
    assert_eq!(out.components.len(), 1);
    assert_eq!(out.components[0].num_heart_vertices(), 0);
    assert!(d > 0.6, "dice {d}");
}

#[test]
fn ball_on_the_wall_makes_contact_on_heart_faces() {
    let f = fixture();
    let seg = segmentation(&f.lattice, 4, ball([6.0, 4.0, 5.5], 1.8));
    let (out, d) = run_and_check(&f, &seg, &DmtetParams::default(), "ball on wall");
    assert_eq!(out.components.len(), 1);
    let c = &out.components[0];
    assert!(c.contact.iter().filter(|&&x| x).count() >= 4, "expected contact faces");
    assert!(d > 0.6, "dice {d}");
}

#[test]
fn calcification_bridging_leaflet_and_wall() {
    let f = fixture();
    let seg = segmentation(&f.lattice, 4, ball([6.0, 6.0, 6.0], 2.0));
    let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), "bridge");
    let c = &out.components[0];
    // contact with both the wall (z = 5 plane) and leaflet 1 (y = 7 plane)
    let vn = c.surface.vertex_node.as_ref().unwrap();
    let on = |pred: &dyn Fn([f64; 3]) -> bool| {
        c.surface
            .triangles
            .iter()
            .zip(&c.contact)
            .any(|(t, &ct)| ct && t.iter().all(|&v| pred(f.heart.nodes[vn[v as usize] as usize])))
    };
    assert!(on(&|p| p[2] == 5.0), "no contact with the wall");
    assert!(on(&|p| p[1] == 7.0), "no contact with the leaflet");
}

#[test]
fn calcification_filling_a_gap_whose_tets_are_all_boundary() {
    let f = fixture();
    // leaflet 2 hangs one cube above the wall over x, y ∈ [8, 12]: fill the gap
    let seg = segmentation(&f.lattice, 4, cuboid([8.6, 8.6, 5.0], [11.4, 11.4, 6.0]));
    let (out, d) = run_and_check(&f, &seg, &DmtetParams::default(), "gap");
    assert_eq!(out.components.len(), 1);
    let c = &out.components[0];
    let v = calcmesh_mesh::topology::enclosed_volume(&c.surface);
    // the filled gap (2.8 × 2.8 × 1) is captured, up to the contact expansion of one ring
    assert!(v > 4.0 && v < 16.0, "volume {v}");
    assert!(d > 0.5, "dice {d}");
    // under pure Eq. 4 the all-boundary gap tets cannot hold calcification
    let pure = DmtetParams { boundary_rule: BoundaryRule::AllOutside, ..Default::default() };
    let (out2, _) = run_and_check(&f, &seg, &pure, "gap, pure Eq. 4");
    let v2: f64 = out2.components.iter().map(|c| calcmesh_mesh::topology::enclosed_volume(&c.surface)).sum();
    assert!(v2 < 0.5 * v, "pure Eq. 4 volume {v2} vs {v}");
}

#[test]
fn calcification_on_both_sides_of_a_line_contact_between_leaflet_and_wall() {
    let f = fixture();
    // leaflet 3 (x ∈ [14, 15]) touches the wall (x < 14, z < 5) along the line x = 14, z = 5
    let seg = segmentation(&f.lattice, 4, |p| {
        cuboid([12.3, 5.5, 5.0], [14.0, 8.5, 6.6])(p) || cuboid([14.0, 5.5, 3.4], [15.7, 8.5, 5.0])(p)
    });
    let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), "line contact");
    assert!(!out.components.is_empty());
}

#[test]
fn two_blobs_touching_at_one_heart_node() {
    let f = fixture();
    let seg = segmentation(&f.lattice, 4, |p| {
        cuboid([9.0, 3.0, 5.0], [10.0, 4.0, 6.0])(p) || cuboid([10.0, 4.0, 5.0], [11.0, 5.0, 6.0])(p)
    });
    let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), "two blobs");
    assert!(!out.components.is_empty());
}

#[test]
fn calcification_at_a_commissure_of_two_leaflets() {
    let f = fixture();
    // leaflet 2 hangs from leaflet 1 along y = 8: the corner above both
    let seg = segmentation(&f.lattice, 4, ball([9.5, 8.2, 7.2], 1.3));
    let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), "commissure");
    assert!(!out.components.is_empty());
}

#[test]
fn calcification_reaching_the_offset_boundary_is_cut_there() {
    let f = fixture();
    let seg = segmentation(&f.lattice, 4, ball([8.0, 0.5, 9.0], 2.0));
    let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), "offset");
    assert_eq!(out.components.len(), 1);
    // some vertices are offset nodes (y = 0), none is a heart node
    let c = &out.components[0];
    assert!(c.surface.vertices.iter().any(|p| p[1] == 0.0));
    assert_eq!(c.num_heart_vertices(), 0);
}

#[test]
fn one_voxel_islands_give_valid_or_no_surfaces() {
    let f = fixture();
    // one voxel away from nodes (lost) and one voxel at a lattice node (a tiny closed surface)
    let seg = segmentation(&f.lattice, 4, |p| {
        cuboid([8.3, 3.3, 9.3], [8.45, 3.45, 9.45])(p) || cuboid([8.9, 2.9, 7.9], [9.1, 3.1, 8.1])(p)
    });
    let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), "islands");
    assert!(out.components.len() <= 2);
}

#[test]
fn random_blobs_keep_every_property() {
    let f = fixture();
    for seed in 0..12u64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let balls: Vec<([f64; 3], f64)> = (0..rng.gen_range(1..6))
            .map(|_| {
                (
                    [rng.gen_range(1.0..15.0), rng.gen_range(1.0..15.0), rng.gen_range(2.0..12.0)],
                    rng.gen_range(0.4..2.5),
                )
            })
            .collect();
        let seg = segmentation(&f.lattice, 4, move |p| balls.iter().any(|(c, r)| dist(p, *c) <= *r));
        run_and_check(&f, &seg, &DmtetParams::default(), &format!("seed {seed}"));
    }
}

#[test]
fn output_is_deterministic() {
    let f = fixture();
    let seg = segmentation(&f.lattice, 4, ball([6.0, 6.0, 6.0], 2.0));
    let a = dmtet(&f.bg, &seg, &DmtetParams::default()).unwrap();
    let b = dmtet(&f.bg, &seg, &DmtetParams::default()).unwrap();
    assert_eq!(a.components, b.components);
}

#[test]
#[ignore = "diagnostic print-out of the hard cases"]
fn print_hard_cases() {
    let f = fixture();
    type Pred = Box<dyn Fn([f64; 3]) -> bool + Sync>;
    let cases: Vec<(&str, Pred)> = vec![
        ("ball on wall", Box::new(ball([6.0, 4.0, 5.5], 1.8))),
        ("bridge", Box::new(ball([6.0, 6.0, 6.0], 2.0))),
        ("gap", Box::new(cuboid([8.6, 8.6, 5.0], [11.4, 11.4, 6.0]))),
        (
            "line contact",
            Box::new(|p| {
                cuboid([12.3, 5.5, 5.0], [14.0, 8.5, 6.6])(p) || cuboid([14.0, 5.5, 3.4], [15.7, 8.5, 5.0])(p)
            }),
        ),
        (
            "two blobs",
            Box::new(|p| cuboid([9.0, 3.0, 5.0], [10.0, 4.0, 6.0])(p) || cuboid([10.0, 4.0, 5.0], [11.0, 5.0, 6.0])(p)),
        ),
        ("commissure", Box::new(ball([9.5, 8.2, 7.2], 1.3))),
        ("offset", Box::new(ball([8.0, 0.5, 9.0], 2.0))),
    ];
    let idx = HeartIndex::new(&f.heart, &f.bg.heart_surface);
    for (name, pred) in cases {
        let seg = segmentation(&f.lattice, 4, pred);
        let (out, d) = run_and_check(&f, &seg, &DmtetParams::default(), name);
        let forced: usize =
            out.components.iter().map(|c| check_calc_surface(&c.surface, &idx, 1e-9).heart_forced_edges).sum();
        println!(
            "{name:14} comps {} tris {} contact {} heart verts {} repaired {} forced edges {forced} dice {d:.3}",
            out.components.len(),
            out.num_triangles(),
            out.report.counts["contact_triangles"],
            out.report.counts["heart_vertices"],
            out.report.counts["repaired_nodes"],
        );
    }
}

#[test]
fn the_checker_catches_a_moved_heart_vertex_and_a_new_vertex_on_the_heart() {
    let f = fixture();
    let seg = segmentation(&f.lattice, 4, ball([6.0, 4.0, 5.5], 1.8));
    let out = dmtet(&f.bg, &seg, &DmtetParams::default()).unwrap();
    let idx = HeartIndex::new(&f.heart, &f.bg.heart_surface);
    let mut s = out.components[0].surface.clone();
    let vn = s.vertex_node.clone().unwrap();
    let v = vn.iter().position(|&n| n != NO_NODE).unwrap();
    s.vertices[v][0] += 1e-12;
    let c = check_calc_surface(&s, &idx, 1e-9);
    assert_eq!(c.moved_heart_vertices, 1);
    assert!(!c.ok());
    // untag it: now a new vertex lies (within tolerance) on the heart surface
    s.vertices[v][0] -= 1e-12;
    s.vertex_node.as_mut().unwrap()[v] = NO_NODE;
    let c = check_calc_surface(&s, &idx, 1e-9);
    assert_eq!(c.untagged_vertices_on_heart, 1);
    assert!(!c.ok());
}

/// Many random blobs at lattice resolution: touching configurations give several
/// components sharing heart nodes; every property holds for all of them.
#[test]
fn random_touching_blobs_keep_every_property() {
    let f = fixture();
    let mut multi = 0usize;
    for seed in 100..140u64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let cubes: Vec<([f64; 3], [f64; 3])> = (0..rng.gen_range(3..10))
            .map(|_| {
                let lo = [rng.gen_range(1..14) as f64, rng.gen_range(1..14) as f64, rng.gen_range(3..12) as f64];
                let s = [rng.gen_range(1..3) as f64, rng.gen_range(1..3) as f64, rng.gen_range(1..3) as f64];
                (lo, [lo[0] + s[0], lo[1] + s[1], lo[2] + s[2]])
            })
            .collect();
        let seg = segmentation(&f.lattice, 2, move |p| cubes.iter().any(|(lo, hi)| cuboid(*lo, *hi)(p)));
        let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), &format!("touching seed {seed}"));
        multi += out.components.len().saturating_sub(1);
    }
    assert!(multi > 0);
}

fn segment_distance(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
    let t = ((ab[0] * ap[0] + ab[1] * ap[1] + ab[2] * ap[2]) / (ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2]))
        .clamp(0.0, 1.0);
    dist(p, [a[0] + t * ab[0], a[1] + t * ab[1], a[2] + t * ab[2]])
}

/// An arch whose two feet are inside at interior nodes (11,4,6) and (10,5,6), which are
/// not lattice neighbours but both neighbours of the wall node (10,4,5): the collapse of
/// Eq. 4 pinches the one component at that heart node. The repair turns the node inside.
#[test]
fn a_calcification_touching_itself_at_a_heart_node_is_repaired() {
    let f = fixture();
    let path = [[11.0, 4.0, 6.0], [11.0, 4.0, 7.0], [10.0, 4.0, 7.0], [10.0, 5.0, 7.0], [10.0, 5.0, 6.0]];
    let seg = segmentation(&f.lattice, 8, move |p| path.windows(2).any(|w| segment_distance(p, w[0], w[1]) <= 0.3));
    let idx = HeartIndex::new(&f.heart, &f.bg.heart_surface);
    let raw = DmtetParams { max_repair_rounds: 0, ..Default::default() };
    let out = dmtet(&f.bg, &seg, &raw).unwrap();
    assert_eq!(out.components.len(), 1);
    let rep = calcmesh_mesh::topology::check_surface(&out.components[0].surface);
    assert!(!rep.vertex_manifold, "expected a pinched vertex without the repair");
    let (out, _) = run_and_check(&f, &seg, &DmtetParams::default(), "arch");
    assert!(out.report.counts["repaired_nodes"] >= 1);
    for c in &out.components {
        let rep = calcmesh_mesh::topology::check_surface(&c.surface);
        assert!(rep.is_closed_manifold(), "{rep}");
        assert!(check_calc_surface(&c.surface, &idx, 1e-9).ok());
    }
}
