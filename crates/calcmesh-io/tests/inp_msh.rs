//! Abaqus .inp and Gmsh .msh: fixtures written by meshio and gmsh (see
//! `fixtures/meshes/make_mesh_fixtures_inp_msh.py`) read as those tools describe them,
//! calcmesh's own committed files read back, and bad input refused by file and line.

use calcmesh_io::inp::{parse_inp, read_inp, read_inp_with_info, write_inp};
use calcmesh_io::mesh_io::{read_mesh, write_mesh};
use calcmesh_io::msh::{self, read_msh, write_msh_with, MshEncoding};
use calcmesh_io::IoError;
use calcmesh_mesh::mesh::{CellKind, FaceSet, NamedSet, VolumeMesh};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/meshes").join(name)
}

fn expected() -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture("inp_msh_expected.json")).unwrap()).unwrap()
}

fn kind_counts(m: &VolumeMesh) -> BTreeMap<String, u64> {
    m.kind_counts().into_iter().map(|(k, n)| (k.name().to_string(), n as u64)).collect()
}

fn json_counts(v: &Value) -> BTreeMap<String, u64> {
    v.as_object().unwrap().iter().map(|(k, n)| (k.clone(), n.as_u64().unwrap())).collect()
}

/// Sorted element ids of an element set.
fn elset_ids(m: &VolumeMesh, name: &str) -> Vec<u64> {
    let s = m.element_set(name).unwrap_or_else(|| panic!("no element set {name}"));
    let mut v: Vec<u64> = s.members.iter().map(|&c| m.cell_ids[c as usize]).collect();
    v.sort();
    v
}

fn nset_ids(m: &VolumeMesh, name: &str) -> Vec<u64> {
    let s = m.node_set(name).unwrap_or_else(|| panic!("no node set {name}"));
    let mut v: Vec<u64> = s.members.iter().map(|&n| m.node_ids[n as usize]).collect();
    v.sort();
    v
}

fn ids(v: &Value) -> Vec<u64> {
    v.as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect()
}

/// Compares a mesh with a JSON description written from meshio or gmsh.
fn check_against(m: &VolumeMesh, e: &Value, what: &str) {
    assert_eq!(m.num_nodes() as u64, e["nodes"].as_u64().unwrap(), "{what}: nodes");
    assert_eq!(kind_counts(m), json_counts(&e["cells"]), "{what}: cells by kind");
    for (name, want) in e["element_sets"].as_object().unwrap() {
        assert_eq!(elset_ids(m, name), ids(want), "{what}: element set {name}");
    }
    for (name, want) in e["node_sets"].as_object().unwrap() {
        assert_eq!(nset_ids(m, name), ids(want), "{what}: node set {name}");
    }
    if let Some(p) = e.get("points") {
        let pts: Vec<[f64; 3]> = p
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                let r = r.as_array().unwrap();
                [r[0].as_f64().unwrap(), r[1].as_f64().unwrap(), r[2].as_f64().unwrap()]
            })
            .collect();
        assert_eq!(m.nodes, pts, "{what}: coordinates");
    }
    // every solid cell that gmsh or meshio wrote is positively oriented in calcmesh's
    // convention: the Gmsh/Abaqus node orders need no permutation
    m.validate().unwrap_or_else(|e| panic!("{what}: {e}"));
}

#[test]
fn meshio_inp_reads_as_meshio_wrote_it() {
    let e = expected();
    let (m, info) = read_inp_with_info(&fixture("meshio_mixed.inp")).unwrap();
    check_against(&m, &e["meshio_mixed"], "meshio_mixed.inp");
    assert_eq!(m.cell_ids, vec![1, 2, 3, 4]);
    assert!(info.element_types.contains(&(CellKind::Hex8, "C3D8RH".to_string())));
    assert_eq!(info.heading[1], "written by meshio v5.3.5");
}

#[test]
fn meshio_msh_reads_as_meshio_wrote_it() {
    let e = expected();
    let m = read_msh(&fixture("meshio_mixed.msh")).unwrap();
    let mut want = e["meshio_mixed"].clone();
    want["node_sets"] = serde_json::json!({}); // meshio's MSH writer drops point sets
    check_against(&m, &want, "meshio_mixed.msh");
}

#[test]
fn gmsh_files_read_as_gmsh_reports_them() {
    let e = expected();
    for (file, key) in [
        ("gmsh_box_ascii.msh", "gmsh_box"),
        ("gmsh_box_binary.msh", "gmsh_box"),
        ("gmsh_extruded.msh", "gmsh_extruded"),
    ] {
        let m = read_mesh(&fixture(file)).unwrap();
        check_against(&m, &e[key], file);
        let ex = &e[key];
        assert_eq!(m.node_ids.iter().min().copied(), ex["min_node"].as_u64(), "{file}");
        assert_eq!(m.node_ids.iter().max().copied(), ex["max_node"].as_u64(), "{file}");
    }
    // ascii and binary hold the same mesh (gmsh's ASCII coordinates have 16 digits, so
    // they may differ from the binary ones in the last bit)
    let a = read_msh(&fixture("gmsh_box_ascii.msh")).unwrap();
    let mut b = read_msh(&fixture("gmsh_box_binary.msh")).unwrap();
    for (p, q) in a.nodes.iter().zip(&mut b.nodes) {
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() < 1e-15);
            q[k] = p[k];
        }
    }
    assert_eq!(a, b);
    // the part of a cell is its entity's first physical group
    assert_eq!(a.part_names[a.cell_part[a.num_cells() - 1] as usize], "BOX");
}

/// The mesh calcmesh's own committed fixtures hold: meshio's mixed mesh with ids
/// 100 + 3i (nodes) and 1000 + 7c (elements), plus a surface.
fn our_fixture_mesh() -> VolumeMesh {
    let mut m = read_inp(&fixture("meshio_mixed.inp")).unwrap();
    for (i, id) in m.node_ids.iter_mut().enumerate() {
        *id = 100 + 3 * i as u64;
    }
    for (c, id) in m.cell_ids.iter_mut().enumerate() {
        *id = 1000 + 7 * c as u64;
    }
    m.surfaces.push(FaceSet { name: "HEX_SKIN".into(), faces: (0..6).map(|f| (0, f)).collect() });
    m
}

/// Writes `ours_mixed.inp`, `ours_mixed.msh` and `ours_mixed_binary.msh`; the fixture
/// script's `check` step then reads them with meshio and gmsh.
#[test]
#[ignore = "regenerates committed fixtures"]
fn write_our_fixtures() {
    let m = our_fixture_mesh();
    write_inp(&fixture("ours_mixed.inp"), &m).unwrap();
    write_msh_with(&fixture("ours_mixed.msh"), &m, MshEncoding::Ascii).unwrap();
    write_msh_with(&fixture("ours_mixed_binary.msh"), &m, MshEncoding::Binary).unwrap();
}

#[test]
fn our_committed_files_read_back_equal() {
    let want = our_fixture_mesh();
    for f in ["ours_mixed.inp", "ours_mixed.msh", "ours_mixed_binary.msh"] {
        let m = read_mesh(&fixture(f)).unwrap();
        assert_eq!(m.node_ids, want.node_ids, "{f}");
        assert_eq!(m.nodes, want.nodes, "{f}");
        assert_eq!(m.cell_ids, want.cell_ids, "{f}");
        assert_eq!(m.kinds, want.kinds, "{f}");
        assert_eq!(m.connectivity, want.connectivity, "{f}");
        for s in &want.element_sets {
            assert_eq!(elset_ids(&m, &s.name), elset_ids(&want, &s.name), "{f}: {}", s.name);
        }
        for s in &want.node_sets {
            assert_eq!(nset_ids(&m, &s.name), nset_ids(&want, &s.name), "{f}: {}", s.name);
        }
        assert_eq!(m.surfaces, want.surfaces, "{f}");
    }
}

// ----- bad input: each error names the file and the line / element -----------------

fn inp_err(text: &str) -> String {
    let e = parse_inp(Path::new("bad.inp"), text.as_bytes(), &Default::default()).unwrap_err();
    let s = e.to_string();
    assert!(s.contains("bad.inp"), "error does not name the file: {s}");
    s
}

const NODES: &str = "*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n3, 0, 1, 0\n4, 0, 0, 1\n";

#[test]
fn inp_element_with_missing_node_names_element_node_and_line() {
    let s = inp_err(&format!("{NODES}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 4\n2, 1, 2, 3, 99\n"));
    assert!(s.contains("line 8") && s.contains("element 2") && s.contains("node 99"), "{s}");
}

#[test]
fn inp_duplicate_ids_name_both_lines() {
    let s = inp_err("*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n1, 0, 1, 0\n");
    assert!(s.contains("line 4") && s.contains("duplicate node id 1") && s.contains("line 2"), "{s}");
    let s = inp_err(&format!("{NODES}*ELEMENT, TYPE=C3D4\n7, 1, 2, 3, 4\n*ELEMENT, TYPE=C3D4\n7, 4, 3, 2, 1\n"));
    assert!(s.contains("line 9") && s.contains("duplicate element id 7") && s.contains("line 7"), "{s}");
}

#[test]
fn inp_unknown_and_quadratic_element_types() {
    let s = inp_err(&format!("{NODES}*ELEMENT, TYPE=B31\n1, 1, 2\n"));
    assert!(s.contains("line 6") && s.contains("unknown element type B31"), "{s}");
    let e = parse_inp(Path::new("bad.inp"), format!("{NODES}*ELEMENT, TYPE=C3D20R\n").as_bytes(), &Default::default())
        .unwrap_err();
    assert!(matches!(e, IoError::Unsupported { .. }));
    assert!(e.to_string().contains("C3D20R") && e.to_string().contains("line 6"), "{e}");
}

#[test]
fn inp_bad_numbers_and_non_finite_coordinates() {
    let s = inp_err("*NODE\n1, 0, 0, 0\n2, 1.0.0, 0, 0\n");
    assert!(s.contains("line 3") && s.contains("node 2") && s.contains("1.0.0"), "{s}");
    let s = inp_err("*NODE\n1, 0, nan, 0\n");
    assert!(s.contains("line 2") && s.contains("node 1") && s.contains("not finite"), "{s}");
    let s = inp_err("*NODE\n1, 0, 0, inf\n");
    assert!(s.contains("line 2") && s.contains("not finite"), "{s}");
    let s = inp_err(&format!("{NODES}*ELEMENT, TYPE=C3D4\n1, 1, 2, x, 4\n"));
    assert!(s.contains("line 7") && s.contains("element 1") && s.contains("'x'"), "{s}");
    let s = inp_err(&format!("{NODES}*ELEMENT, TYPE=C3D8\n1, 1, 2, 3, 4\n"));
    assert!(s.contains("line 7") && s.contains("element 1") && s.contains("expects 8"), "{s}");
}

#[test]
fn inp_empty_file_zero_elements_and_directory() {
    let s = inp_err("");
    assert!(s.contains("empty"), "{s}");
    let s = inp_err("** only a comment\n*HEADING\nnothing\n");
    assert!(s.contains("empty") || s.contains("no *NODE"), "{s}");
    let s = inp_err(NODES);
    assert!(s.contains("4 nodes but no elements"), "{s}");
    let d = tempfile::tempdir().unwrap();
    let s = read_inp(d.path()).unwrap_err().to_string();
    assert!(s.contains(&d.path().display().to_string()) && s.contains("directory"), "{s}");
    let s = read_inp(&d.path().join("missing.inp")).unwrap_err().to_string();
    assert!(s.contains("missing.inp"), "{s}");
}

#[test]
fn inp_set_naming_missing_members() {
    let s = inp_err(&format!("{NODES}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 4\n*ELSET, ELSET=E\n1, 5\n"));
    assert!(s.contains("line 9") && s.contains("set E") && s.contains("element 5"), "{s}");
    let s = inp_err(&format!("{NODES}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 4\n*ELSET, ELSET=E\nNOPE\n"));
    assert!(s.contains("line 9") && s.contains("NOPE"), "{s}");
}

#[test]
fn inp_include_is_read_relative_and_errors_name_the_included_file() {
    let d = tempfile::tempdir().unwrap();
    std::fs::write(d.path().join("nodes.inc"), NODES).unwrap();
    std::fs::write(d.path().join("main.inp"), "*INCLUDE, INPUT=nodes.inc\n*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 4\n")
        .unwrap();
    let m = read_inp(&d.path().join("main.inp")).unwrap();
    assert_eq!(m.num_nodes(), 4);
    std::fs::write(d.path().join("nodes.inc"), "*NODE\n1, 0, 0, 0\n2, 0, zz, 0\n").unwrap();
    let s = read_inp(&d.path().join("main.inp")).unwrap_err().to_string();
    assert!(s.contains("nodes.inc") && s.contains("line 3"), "{s}");
}

#[test]
fn msh_bad_input() {
    let err = |t: &str| read_err_msh(t);
    let s = err("");
    assert!(s.contains("empty"), "{s}");
    let s = err("$Nodes\n");
    assert!(s.contains("$MeshFormat"), "{s}");
    let head = "$MeshFormat\n4.1 0 8\n$EndMeshFormat\n";
    let s = err(&format!(
        "{head}$Nodes\n1 2 1 2\n3 1 0 2\n1\n1\n0 0 0\n1 1 1\n$EndNodes\n$Elements\n0 0 0 0\n$EndElements\n"
    ));
    assert!(s.contains("node tag 1 appears twice"), "{s}");
    let s = err(&format!("{head}$Nodes\n1 1 1 1\n3 1 0 1\n1\n0 nan 0\n$EndNodes\n"));
    assert!(s.contains("line 8") && s.contains("node 1") && s.contains("non-finite"), "{s}");
    let s = err(&format!("{head}$Nodes\n1 1 1 1\n3 1 0 1\n1\n0 x 0\n$EndNodes\n"));
    assert!(s.contains("line 8") && s.contains("'x'"), "{s}");
    let s = err(&format!("{head}$Nodes\n1 1 1 1\n0 1 0 1\n1\n0 0 0\n$EndNodes\n$Elements\n0 0 0 0\n$EndElements\n"));
    assert!(s.contains("no volume or surface elements"), "{s}");
    let s = err(&format!(
        "{head}$Nodes\n1 1 1 1\n0 1 0 1\n1\n0 0 0\n$EndNodes\n$Elements\n1 1 1 1\n3 1 200 1\n1 1\n$EndElements\n"
    ));
    assert!(s.contains("line 12") && s.contains("unknown element type 200"), "{s}");
}

fn read_err_msh(text: &str) -> String {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bad.msh");
    std::fs::write(&p, text).unwrap();
    let s = read_msh(&p).unwrap_err().to_string();
    assert!(s.contains("bad.msh"), "error does not name the file: {s}");
    s
}

#[test]
fn writers_are_atomic_and_refuse_invalid_meshes() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("out.inp");
    std::fs::write(&p, "old").unwrap();
    let mut m = VolumeMesh::new();
    m.push_node(1, [0.0; 3]);
    let part = m.part_index("");
    m.push_cell(CellKind::Tet4, 1, &[0, 1, 2, 3], part); // nodes 1..3 do not exist
    assert!(write_mesh(&p, &m).is_err());
    assert!(write_mesh(&d.path().join("out.msh"), &m).is_err());
    assert_eq!(std::fs::read_to_string(&p).unwrap(), "old");
    assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1, "no temporary file left behind");
    let s = write_mesh(&d.path().join("out.xyz"), &m).unwrap_err().to_string();
    assert!(s.contains("out.xyz") && s.contains(".inp"), "{s}");
}

#[test]
fn set_named_like_a_part_but_smaller_is_not_enlarged() {
    // part P holds cells 0 and 1, but the element set P only cell 0: ELSET=P on the
    // *ELEMENT block would add cell 1 to set P, so the writer must not use it.
    let mut m = read_inp(&fixture("meshio_mixed.inp")).unwrap();
    let p = m.part_index("P");
    m.cell_part[0] = p;
    m.cell_part[1] = p;
    m.element_sets.push(NamedSet { name: "P".into(), members: vec![0] });
    let d = tempfile::tempdir().unwrap();
    for ext in ["inp", "msh"] {
        let f = d.path().join(format!("x.{ext}"));
        write_mesh(&f, &m).unwrap();
        let r = read_mesh(&f).unwrap();
        assert_eq!(elset_ids(&r, "P"), vec![1], "{ext}");
    }
}

#[test]
fn msh_conversion_losses_predict_what_reading_back_gives() {
    let d = tempfile::tempdir().unwrap();
    let base = our_fixture_mesh();
    // the same mesh without sets, its cells interleaved between two parts
    let mut interleaved = base.clone();
    interleaved.element_sets.clear();
    let q = interleaved.part_index("Q");
    interleaved.cell_part[0] = q;
    interleaved.cell_part[2] = q;
    let mut no_surface = base.clone();
    no_surface.surfaces.clear();
    for (what, m) in [("ours", &base), ("interleaved", &interleaved), ("no surface", &no_surface)] {
        let l = msh::conversion_losses(m);
        let f = d.path().join("x.msh");
        write_msh_with(&f, m, MshEncoding::Ascii).unwrap();
        let r = read_msh(&f).unwrap();
        let said = |k: &str| l.iter().any(|s| s.contains(k));
        assert_eq!(said("$CalcmeshSurfaces"), !m.surfaces.is_empty(), "{what}: {l:?}");
        assert_eq!(said("grouped"), r.cell_ids != m.cell_ids, "{what}: {l:?}");
        let extra_sets = r.element_sets.iter().any(|s| m.element_set(&s.name).is_none());
        assert_eq!(said("element sets too"), extra_sets, "{what}: {l:?}");
        assert_eq!(r.surfaces.len(), m.surfaces.len(), "{what}: calcmesh reads the surfaces back");
        assert_eq!(said("grouped"), what == "interleaved", "{what}: the case is the one meant");
        assert_eq!(said("element sets too"), what == "interleaved", "{what}: part Q has no set of its own");
    }
}
