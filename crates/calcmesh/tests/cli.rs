//! The `calcmesh` binary: exit codes and messages of `inspect` and `convert` on files
//! written by other tools and on bad input (issue 2).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn calcmesh(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_calcmesh")).args(args).output().expect("run calcmesh")
}

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../calcmesh-io/tests/fixtures").join(rel)
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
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
