//! The `calcmesh` binary: exit codes and messages of `inspect` and `convert` on files
//! written by other tools and on bad input (issue 2).

use std::path::{Path, PathBuf};

mod common;
use common::{calcmesh, text};

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../calcmesh-io/tests/fixtures").join(rel)
}

#[test]
fn inspect_reads_files_written_by_nibabel_meshio_and_gmsh() {
    for (rel, expect) in [
        ("images/nib_f32_sheared_sform.nii.gz", "5 x 6 x 7 voxels"),
        ("meshes/meshio_mixed.inp", "13 nodes, 4 elements"),
        ("meshes/meshio_zlib.vtu", "nodes"),
        ("meshes/gmsh_box_binary.msh", "closed oriented 2-manifold"),
        ("meshes/meshio_binary.stl", "triangles"),
    ] {
        let p = fixture(rel);
        let o = calcmesh(&["inspect", p.to_str().unwrap()]);
        assert!(o.status.success(), "{rel}: {}", text(&o));
        assert!(text(&o).contains(expect), "{rel}: expected {expect:?} in\n{}", text(&o));
    }
}

#[test]
fn convert_chain_keeps_ids_and_sets() {
    let d = tempfile::tempdir().unwrap();
    let src = fixture("meshes/gmsh_box_ascii.msh");
    let files = ["a.inp", "b.vtu", "c.msh", "d.inp"].map(|f| d.path().join(f));
    let mut prev = src.clone();
    for f in &files {
        let o = calcmesh(&["convert", prev.to_str().unwrap(), f.to_str().unwrap()]);
        assert!(o.status.success(), "{}", text(&o));
        prev = f.clone();
    }
    let a = calcmesh_io::mesh_io::read_mesh(&files[0]).unwrap();
    let b = calcmesh_io::mesh_io::read_mesh(&files[3]).unwrap();
    assert_eq!(a.node_ids, b.node_ids);
    // Cells may be regrouped (Gmsh writes one block per entity), but each element id keeps
    // its kind and its nodes (by node id).
    let cells = |m: &calcmesh_mesh::VolumeMesh| {
        let mut v: Vec<(u64, calcmesh_mesh::CellKind, Vec<u64>)> = (0..m.num_cells())
            .map(|c| (m.cell_ids[c], m.kinds[c], m.cell(c).iter().map(|&n| m.node_ids[n as usize]).collect()))
            .collect();
        v.sort();
        v
    };
    assert_eq!(cells(&a), cells(&b));
    assert_eq!(a.nodes, b.nodes);
    let names = |m: &calcmesh_mesh::VolumeMesh| {
        let mut v: Vec<(String, Vec<u64>)> = m
            .element_sets
            .iter()
            .map(|s| {
                let mut ids: Vec<u64> = s.members.iter().map(|&c| m.cell_ids[c as usize]).collect();
                ids.sort();
                (s.name.clone(), ids)
            })
            .collect();
        v.sort();
        v
    };
    assert_eq!(names(&a), names(&b));
}

#[test]
fn bad_input_exits_non_zero_naming_the_file() {
    let d = tempfile::tempdir().unwrap();
    let empty = d.path().join("empty.inp");
    std::fs::write(&empty, "").unwrap();
    let trunc = d.path().join("trunc.nii.gz");
    let good = std::fs::read(fixture("images/calcmesh_i16.nii.gz")).unwrap();
    std::fs::write(&trunc, &good[..good.len() / 2]).unwrap();
    let missing_node = d.path().join("missing.inp");
    std::fs::write(&missing_node, "*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n3, 0, 1, 0\n*ELEMENT, TYPE=C3D4\n7, 1, 2, 3, 99\n")
        .unwrap();
    let dir = d.path().join("dir.vtu");
    std::fs::create_dir(&dir).unwrap();
    for (p, needle) in [(&empty, "empty.inp"), (&trunc, "trunc.nii.gz"), (&missing_node, "99"), (&dir, "dir.vtu")] {
        let o = calcmesh(&["inspect", p.to_str().unwrap()]);
        assert!(!o.status.success(), "{}: expected failure", p.display());
        let t = text(&o);
        assert!(t.contains(needle), "{}: {t}", p.display());
        assert!(!t.contains("panicked"), "{t}");
    }
}

#[test]
fn convert_never_leaves_a_partial_output() {
    let d = tempfile::tempdir().unwrap();
    let bad = d.path().join("bad.inp");
    std::fs::write(&bad, "*NODE\n1, 0, 0, nan\n*ELEMENT, TYPE=C3D4\n1, 1, 1, 1, 1\n").unwrap();
    let out = d.path().join("out.vtu");
    let o = calcmesh(&["convert", bad.to_str().unwrap(), out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(!out.exists());
    assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1, "only the input remains");
}

fn small_phantom(dir: &Path, preset: &str) -> PathBuf {
    let out = dir.join(format!("phantom-{preset}"));
    let o = calcmesh(&["phantom", "--out", out.to_str().unwrap(), "--preset", preset, "--seed", "3", "--size", "96"]);
    assert!(o.status.success(), "{}", text(&o));
    out
}

#[test]
fn phantom_command_is_deterministic() {
    let d = tempfile::tempdir().unwrap();
    let a = small_phantom(&d.path().join("a"), "mild");
    let b = small_phantom(&d.path().join("b"), "mild");
    for f in ["image.nii.gz", "heart.inp", "heart.vtu", "calcification_truth.nii.gz", "truth_surface.stl"] {
        assert_eq!(std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap(), "{f} differs");
    }
}

#[test]
fn mesh_with_an_empty_segmentation_returns_the_heart_unchanged() {
    let d = tempfile::tempdir().unwrap();
    let p = small_phantom(d.path(), "none");
    let out = d.path().join("out");
    let o = calcmesh(&[
        "mesh",
        "--seg",
        p.join("calcification_truth.nii.gz").to_str().unwrap(),
        "--heart",
        p.join("heart.inp").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let heart = calcmesh_io::mesh_io::read_mesh(&p.join("heart.inp")).unwrap();
    let calcified = calcmesh_io::mesh_io::read_mesh(&out.join("calcified.inp")).unwrap();
    assert_eq!(heart.nodes, calcified.nodes);
    assert_eq!(heart.node_ids, calcified.node_ids);
    assert_eq!(heart.cell_ids, calcified.cell_ids);
    assert_eq!(heart.connectivity, calcified.connectivity);
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["mesh"]["empty_segmentation"], serde_json::Value::Bool(true), "{report}");
}

#[test]
fn mesh_failure_names_the_stage_and_writes_no_mesh() {
    let d = tempfile::tempdir().unwrap();
    let p = small_phantom(d.path(), "mild");
    // the segmentation in another frame: shifted far away from the heart
    let seg = calcmesh_io::image::read_image(&p.join("calcification_truth.nii.gz")).unwrap().volume;
    let mut a = *seg.affine();
    a.0[0][3] += 5000.0;
    let moved = calcmesh_mesh::Volume::from_data(seg.dims, a, seg.data.clone()).unwrap();
    let seg_path = d.path().join("far.nii.gz");
    calcmesh_io::nifti::write_nifti(&seg_path, &moved, calcmesh_io::nifti::NiftiKind::Label).unwrap();
    let out = d.path().join("out");
    let o = calcmesh(&[
        "mesh",
        "--seg",
        seg_path.to_str().unwrap(),
        "--heart",
        p.join("heart.inp").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-postprocess",
    ]);
    assert!(!o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("check_inputs") && text(&o).contains("does not overlap"), "{}", text(&o));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["success"], serde_json::Value::Bool(false));
    assert_eq!(report["failed_stage"], "check_inputs");
    for f in ["calcified.inp", "calcified.vtu", "calcified.msh"] {
        assert!(!out.join(f).exists(), "{f} must not be written on failure");
    }
}

/// Issue 20, item 12: a calcified mesh exported as a surface is the outer boundary of the
/// union (contact faces interior, never written twice); `inspect` agrees; `--per-part`
/// writes each part's own closed surface; a shell mesh is written as its shells, and
/// `inspect` gives no contradictory verdict on it.
#[test]
fn surfaces_of_a_calcified_mesh_have_no_duplicate_contact_and_shells_export() {
    use calcmesh_mesh::topology::check_surface;
    let d = tempfile::tempdir().unwrap();
    let p = small_phantom(d.path(), "default");
    let out = d.path().join("mesh");
    let o = calcmesh(&[
        "mesh",
        "-q",
        "--seg",
        p.join("calcification_truth.nii.gz").to_str().unwrap(),
        "--heart",
        p.join("heart.inp").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let calcified = out.join("calcified.inp");
    let m = calcmesh_io::inp::read_inp(&calcified).unwrap();
    let contact = m.surfaces.iter().find(|s| s.name == "CALC_CONTACT").map_or(0, |s| s.faces.len());
    assert!(contact > 0, "the phantom's calcification touches the tissue");
    let stl = d.path().join("union.stl");
    let o = calcmesh(&["convert", calcified.to_str().unwrap(), stl.to_str().unwrap()]);
    assert!(o.status.success() && text(&o).contains("outer boundary"), "{}", text(&o));
    let s = calcmesh_io::surface_io::read_surface(&stl).unwrap();
    let mut keys: Vec<[u32; 3]> = s
        .triangles
        .iter()
        .map(|t| {
            let mut k = *t;
            k.sort_unstable();
            k
        })
        .collect();
    let n = keys.len();
    keys.sort_unstable();
    keys.dedup();
    assert_eq!(keys.len(), n, "no triangle is written twice");
    // closed and oriented; an edge may carry 4 triangles where calcification touches the
    // tissue along that edge only (two solids meeting in a line), never a doubled face
    let r = check_surface(&s);
    assert!(r.is_closed_oriented(), "{r}");
    // a shared contact face is not a self-intersection: any pair left is two different
    // triangles crossing (before, every contact face was one, 232 on the demo)
    let x = calcmesh_mesh::intersect::self_intersections(&s);
    assert!(x.len() * 20 < contact, "{} crossing pairs for {contact} contact faces", x.len());
    for [a, b] in &x {
        assert_ne!(keys_of(&s, *a as usize), keys_of(&s, *b as usize), "a coincident pair is left");
    }
    let o = calcmesh(&["inspect", calcified.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("outer boundary of the solid elements"), "{}", text(&o));
    // per part: every part's own surface is a closed manifold; the calcification's may be
    // pinched at a heart node that two of its solids both touch (they meet in that node
    // only), never elsewhere
    let pp = d.path().join("part.stl");
    let o = calcmesh(&["convert", "--per-part", calcified.to_str().unwrap(), pp.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let contact_nodes: Vec<[f32; 3]> = m
        .node_sets
        .iter()
        .find(|s| s.name == "CALC_CONTACT_NODES")
        .map(|s| s.members.iter().map(|&n| m.nodes[n as usize].map(|x| x as f32)).collect())
        .unwrap_or_default();
    for part in &m.part_names {
        let f = d.path().join(format!("part_{part}.stl"));
        let ps = calcmesh_io::surface_io::read_surface(&f).unwrap_or_else(|e| panic!("{part}: {e}"));
        let r = check_surface(&ps);
        if part == "CALCIFICATION" {
            assert!(r.is_closed_oriented() && r.edge_manifold, "{part}: {r}");
            for &v in &r.non_manifold_vertices {
                let p = ps.vertices[v as usize].map(|x| x as f32);
                assert!(contact_nodes.contains(&p), "{part}: pinched at {p:?}, not a contact node: {r}");
            }
        } else {
            assert!(r.is_closed_manifold(), "{part}: {r}");
        }
    }
    // a shell mesh
    let shell = d.path().join("shell.inp");
    std::fs::write(
        &shell,
        "*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n3, 1, 1, 0\n4, 0, 1, 0\n5, 2, 0, 0\n6, 2, 1, 0\n\
         *ELEMENT, TYPE=S4, ELSET=SKIN\n1, 1, 2, 3, 4\n2, 2, 5, 6, 3\n",
    )
    .unwrap();
    let o = calcmesh(&["inspect", shell.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(!text(&o).contains("closed: yes"), "an open sheet is not called closed: {}", text(&o));
    let o = calcmesh(&["convert", shell.to_str().unwrap(), d.path().join("shell.stl").to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(calcmesh_io::surface_io::read_surface(&d.path().join("shell.stl")).unwrap().num_triangles(), 4);
}

fn keys_of(s: &calcmesh_mesh::TriSurface, t: usize) -> [u32; 3] {
    let mut k = s.triangles[t];
    k.sort_unstable();
    k
}

#[test]
fn phantom_writes_defect_hearts_and_refuses_bad_lists() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("defects");
    let o = calcmesh(&[
        "phantom",
        "--out",
        out.to_str().unwrap(),
        "--size",
        "64",
        "--spacing",
        "2.5",
        "--heart-elements",
        "12000",
        "--heart-defects",
        "cut:0.5,corner:-0.3,wedges,lps,inverted:3",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("phantom.json")).unwrap()).unwrap();
    let kinds: Vec<&str> =
        info["heart_defects"].as_array().unwrap().iter().map(|r| r["defect"]["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["cut", "corner", "inverted", "wedges", "lps"]);
    assert_eq!(info["params"]["heart_elements"], 12000);
    let inp = std::fs::read_to_string(out.join("heart.inp")).unwrap();
    assert!(inp.contains("C3D6") && inp.contains("C3D8"), "wedges and hexahedra written");
    let o = calcmesh(&["phantom", "--out", d.path().join("bad").to_str().unwrap(), "--heart-defects", "cut:5"]);
    assert!(!o.status.success() && text(&o).contains("0.01..=1.2"), "{}", text(&o));
}
