//! VTK XML (.vtu), legacy VTK (.vtk) and STL / OBJ / PLY: round trips, files written by
//! meshio and VTK (tests/fixtures/meshes, made by make_mesh_fixtures_vtk.py), calcmesh's own
//! committed output (checked there with meshio and VTK), and bad input.

use calcmesh_io::{surface_io, vtk, vtu, IoError};
use calcmesh_mesh::mesh::FaceSet;
use calcmesh_mesh::quality::{cross, dot, sub};
use calcmesh_mesh::{CellKind, NamedSet, TriSurface, VolumeMesh};
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/meshes").join(name)
}

#[path = "fixtures/meshes/fixture_meshes.rs"]
mod fixture_meshes;
use fixture_meshes::{mixed_mesh, POINTS};

/// (kind, nodes in Abaqus order, element id) of the fixture mesh.
const CELLS: [(CellKind, &[u32], u64); 6] = [
    (CellKind::Tet4, &[0, 3, 1, 11], 5),
    (CellKind::Hex8, &[0, 1, 2, 3, 4, 5, 6, 7], 1),
    (CellKind::Wedge6, &[1, 8, 2, 5, 9, 6], 9),
    (CellKind::Pyramid5, &[4, 5, 6, 7, 10], 2),
    (CellKind::Tri3, &[1, 8, 9], 30),
    (CellKind::Quad4, &[0, 1, 5, 4], 31),
];

/// Equal meshes, with node coordinates compared bit for bit.
fn assert_same(a: &VolumeMesh, b: &VolumeMesh, what: &str) {
    assert_eq!(a.nodes.len(), b.nodes.len(), "{what}: node count");
    for (i, (p, q)) in a.nodes.iter().zip(&b.nodes).enumerate() {
        assert_eq!(p.map(f64::to_bits), q.map(f64::to_bits), "{what}: node {i}: {p:?} vs {q:?}");
    }
    assert_eq!(a.node_ids, b.node_ids, "{what}: node ids");
    assert_eq!(a.kinds, b.kinds, "{what}: kinds");
    assert_eq!(a.offsets, b.offsets, "{what}: offsets");
    assert_eq!(a.connectivity, b.connectivity, "{what}: connectivity");
    assert_eq!(a.cell_ids, b.cell_ids, "{what}: element ids");
    assert_eq!(a.cell_part, b.cell_part, "{what}: parts");
    assert_eq!(a.part_names, b.part_names, "{what}: part names");
    assert_eq!(a.element_sets, b.element_sets, "{what}: element sets");
    assert_eq!(a.node_sets, b.node_sets, "{what}: node sets");
    assert_eq!(a.surfaces, b.surfaces, "{what}: surfaces");
}

/// The mixed mesh with coordinates that no short decimal or f32 holds exactly.
fn awkward_mesh() -> VolumeMesh {
    let mut m = mixed_mesh();
    for (i, p) in m.nodes.iter_mut().enumerate() {
        p[0] += (i as f64) / 3.0 * 1e-3;
        p[1] -= 1e-300 * i as f64;
        p[2] = p[2] * 0.1 + std::f64::consts::PI * 1e-7;
    }
    m.node_ids = (0..12).map(|i| 1_000_000_000_000 + 3 * i).collect();
    m
}

type Writer = fn(&Path, &VolumeMesh) -> Result<(), IoError>;
type Reader = fn(&Path) -> Result<VolumeMesh, IoError>;

fn formats() -> Vec<(&'static str, Writer, Reader)> {
    vec![
        ("mesh.vtu", vtu::write_vtu as Writer, vtu::read_vtu as Reader),
        ("ascii.vtk", |p, m| vtk::write_vtk(p, m, false), vtk::read_vtk),
        ("binary.vtk", |p, m| vtk::write_vtk(p, m, true), vtk::read_vtk),
    ]
}

#[test]
fn vtu_and_vtk_round_trips_keep_nodes_bit_exact_ids_parts_and_sets() {
    let dir = tempfile::tempdir().unwrap();
    for mesh in [mixed_mesh(), awkward_mesh()] {
        mesh.validate_structure().unwrap();
        for (name, write, read) in formats() {
            let p = dir.path().join(name);
            write(&p, &mesh).unwrap();
            let back = read(&p).unwrap();
            assert_same(&mesh, &back, name);
            // and again: the second generation is the same file
            let p2 = dir.path().join(format!("again-{name}"));
            write(&p2, &back).unwrap();
            assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(&p2).unwrap(), "{name}: deterministic bytes");
        }
    }
}

#[test]
fn set_members_come_back_sorted_and_unique() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = mixed_mesh();
    m.element_sets[0].members = vec![3, 1, 1, 0];
    m.node_sets.push(NamedSet { name: "EMPTY NSET".into(), members: vec![] });
    for (name, write, read) in formats() {
        let p = dir.path().join(name);
        write(&p, &m).unwrap();
        let back = read(&p).unwrap();
        assert_eq!(back.element_sets[0].members, [0, 1, 3], "{name}");
        assert_eq!(back.node_sets[1], NamedSet { name: "EMPTY NSET".into(), members: vec![] }, "{name}");
    }
}

/// What every third-party fixture holds: the mesh without sets, parts from gmsh:physical.
fn expected_foreign(with_ids: bool) -> VolumeMesh {
    let mut m = VolumeMesh::new();
    for (i, p) in POINTS.iter().enumerate() {
        m.push_node(if with_ids { 10 * i as u64 + 7 } else { i as u64 + 1 }, *p);
    }
    // gmsh:physical per cell: 3 1 1 2 7 7 → parts in value order
    for name in ["PART_1", "PART_2", "PART_3", "PART_7"] {
        m.part_index(name);
    }
    let part = [2, 0, 0, 1, 3, 3];
    for (k, (kind, nodes, id)) in CELLS.iter().enumerate() {
        m.push_cell(*kind, if with_ids { *id } else { k as u64 + 1 }, nodes, part[k]);
    }
    m
}

#[test]
fn meshio_and_vtk_written_files_read_as_expected() {
    // the list in tests/fixtures/meshes/vtk_expected.json ("files_with_ids")
    let files = [
        "meshio_ascii.vtu",
        "meshio_binary.vtu",
        "meshio_zlib.vtu",
        "meshio_zlib_u64.vtu",
        "meshio_ascii.vtk",
        "meshio_binary.vtk",
        "meshio_42_ascii.vtk",
        "vtk_appended_raw.vtu",
        "vtk_appended_raw_zlib.vtu",
        "vtk_appended_base64.vtu",
        "vtk_appended_base64_zlib.vtu",
        "vtk_binary_zlib_u32.vtu",
        "vtk_binary_bigendian.vtu",
        "vtk_ascii.vtu",
        "vtk_legacy_binary.vtk",
        "vtk_legacy_ascii.vtk",
        "vtk_legacy_42_binary.vtk",
    ];
    let json = std::fs::read_to_string(fixture("vtk_expected.json")).unwrap();
    let expected = expected_foreign(true);
    for f in files {
        assert!(json.contains(&format!("\"{f}\"")), "{f} is not in vtk_expected.json");
        let m = if f.ends_with(".vtu") { vtu::read_vtu(&fixture(f)) } else { vtk::read_vtk(&fixture(f)) };
        let m = m.unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_same(&expected, &m, f);
        m.validate().unwrap_or_else(|e| panic!("{f}: the wedge (and every cell) must be positive: {e}"));
    }
    let m = vtk::read_vtk(&fixture("meshio_noids_42_binary.vtk")).unwrap();
    assert_same(&expected_foreign(false), &m, "meshio_noids_42_binary.vtk");
}

/// Replaces `calcmesh <version>` by `calcmesh V` so that the comparison survives releases.
fn normalize_version(b: &[u8]) -> Vec<u8> {
    let key = b"calcmesh ";
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(key) {
            out.extend_from_slice(b"calcmesh V");
            i += key.len();
            while i < b.len() && (b[i].is_ascii_digit() || b[i] == b'.') {
                i += 1;
            }
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    out
}

#[test]
fn committed_calcmesh_files_read_back_and_are_what_the_writers_write_now() {
    // these files were checked with meshio and VTK by make_mesh_fixtures_vtk.py --check
    let m = mixed_mesh();
    let dir = tempfile::tempdir().unwrap();
    let eleven = fixture_meshes::eleven_nodes_three_cells();
    let cases = ["ours_mixed.vtu", "ours_mixed_ascii.vtk", "ours_mixed_binary.vtk"].into_iter().zip(formats());
    for (fixture_name, (name, write, read), mesh) in
        cases.map(|(f, w)| (f, w, &m)).chain([("ours_11_nodes_3_cells.vtu", formats().remove(0), &eleven)])
    {
        let back = read(&fixture(fixture_name)).unwrap();
        assert_same(mesh, &back, fixture_name);
        let p = dir.path().join(name);
        write(&p, mesh).unwrap();
        assert_eq!(
            normalize_version(&std::fs::read(&p).unwrap()),
            normalize_version(&std::fs::read(fixture(fixture_name)).unwrap()),
            "{fixture_name}: the writer's output changed; rerun the example write_vtk_fixtures and the --check of the script"
        );
    }
    let s = fixture_surface();
    type SurfaceWriter = fn(&Path, &TriSurface) -> Result<(), IoError>;
    let checks: [(&str, SurfaceWriter); 4] = [
        ("ours_binary.stl", |p, s| surface_io::write_stl(p, s, true)),
        ("ours_ascii.stl", |p, s| surface_io::write_stl(p, s, false)),
        ("ours.obj", surface_io::write_obj),
        ("ours.ply", surface_io::write_ply),
    ];
    for (name, write) in checks {
        let p = dir.path().join(name);
        write(&p, &s).unwrap();
        let skip = if name.ends_with("binary.stl") { 80 } else { 0 }; // the header names the version
        assert_eq!(
            normalize_version(&std::fs::read(&p).unwrap()[skip..]),
            normalize_version(&std::fs::read(fixture(name)).unwrap()[skip..]),
            "{name}"
        );
        let back = surface_io::read_surface(&fixture(name)).unwrap();
        assert_eq!(triangle_corners(&back), triangle_corners(&s), "{name}");
    }
}

/// FNV-1a, 64 bits (the hash the fixture script records).
fn fnv1a64(data: &[u8]) -> String {
    let mut h: u64 = 0xCBF29CE484222325;
    for &b in data {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001B3);
    }
    format!("{h:016x}")
}

fn checked() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixture("ours_vtk_checked.json")).unwrap()).unwrap()
}

#[test]
fn the_sweep_meshio_and_vtk_read_is_what_the_writer_writes_now() {
    // issue 20: meshio 5.3.5 could not read 63 of these 590 meshes when calcmesh wrote
    // raw appended data; make_mesh_fixtures_vtk.py --check read all of them with meshio and
    // VTK and recorded the hash of each file
    let json = checked();
    let files = json["sweep"]["files"].as_object().unwrap();
    let sweep = fixture_meshes::sweep();
    assert_eq!(files.len(), sweep.len());
    assert_eq!(json["sweep"]["meshio_read"].as_u64(), Some(sweep.len() as u64));
    assert_eq!(json["sweep"]["vtk_read"].as_u64(), Some(sweep.len() as u64));
    let dir = scratch();
    for (name, mesh) in &sweep {
        let p = dir.path().join(name);
        vtu::write_vtu(&p, mesh).unwrap();
        let bytes = normalize_version(&std::fs::read(&p).unwrap());
        let want = &files[name.as_str()];
        assert_eq!(
            (bytes.len() as u64, fnv1a64(&bytes)),
            (want["bytes"].as_u64().unwrap(), want["fnv1a64"].as_str().unwrap().to_string()),
            "{name}: not the bytes meshio and VTK were shown; rerun make_mesh_fixtures_vtk.py --check"
        );
        assert_same(mesh, &vtu::read_vtu(&p).unwrap(), name);
    }
}

#[test]
fn what_meshio_and_vtk_saw_agrees_with_calcmesh() {
    let json = checked();
    let vtk_version = json["tools"]["vtk"].as_str().unwrap();
    assert!(vtk_version.starts_with("9.7") || vtk_version.starts_with("9.8"), "recorded with VTK {vtk_version}");
    let m = mixed_mesh();
    for name in ["ours_mixed.vtu", "ours_mixed_ascii.vtk", "ours_mixed_binary.vtk"] {
        // VTK >= 9.7: every solid positive by both of VTK's volume measures, every cell valid
        let v = &json["vtk"][name];
        let sizes: Vec<f64> = v["cell_size"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let volumes = [1.0 / 6.0, 1.0, 0.5, 1.0 / 6.0];
        for (c, want) in volumes.iter().enumerate() {
            assert!((sizes[c] - want).abs() < 1e-12, "{name}: cell {c}: VTK's size {} vs {want}", sizes[c]);
            assert!(v["mesh_quality"][c].as_f64().unwrap() > 0.0, "{name}: cell {c}");
        }
        assert!(v["validity_state"].as_array().unwrap().iter().all(|s| s.as_u64() == Some(0)), "{name}: {v}");
        // meshio (5.3.5) gives the wedge in the mirror of calcmesh's order
        let cells = &json["meshio"][name]["cells"];
        let wedge: Vec<u32> = cells[2][1].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
        let mirrored: Vec<u32> = [0, 2, 1, 3, 5, 4].iter().map(|&k| m.cell(2)[k]).collect();
        assert_eq!((cells[2][0].as_str(), wedge), (Some("wedge"), mirrored), "{name}");
        for c in [0, 1, 3, 4, 5] {
            let got: Vec<u32> = cells[c][1].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
            assert_eq!(got, m.cell(c), "{name}: cell {c}");
        }
    }
    // the wedge in the old order is negative there: the sign test can fail
    assert!(json["vtk"]["wedge_in_the_old_order"]["cell_size"][0].as_f64().unwrap() < 0.0);
    // meshio's surface:NAME field data are calcmesh's surfaces, as (element id, face) pairs
    let fd = &json["meshio"]["ours_mixed.vtu"]["field_data"];
    for s in &m.surfaces {
        let pairs: Vec<[u64; 2]> = s.faces.iter().map(|&(c, f)| [m.cell_ids[c as usize], f as u64]).collect();
        let got: Vec<[u64; 2]> = fd[format!("surface:{}", s.name)]
            .as_array()
            .unwrap_or_else(|| panic!("meshio saw no surface:{}", s.name))
            .iter()
            .map(|p| [p[0].as_u64().unwrap(), p[1].as_u64().unwrap()])
            .collect();
        assert_eq!(got, pairs, "surface {}", s.name);
    }
}

#[test]
fn wedges_are_written_in_calcmeshs_order_and_read_in_either() {
    // VTK >= 9.7 (and calcmesh, Abaqus, Gmsh): the wedge's first triangle, by the
    // right-hand rule, points to its second triangle. VTK <= 9.6 and meshio: away from it.
    let m = mixed_mesh();
    let wedge = 2;
    assert_eq!(m.kinds[wedge], CellKind::Wedge6);
    assert!(calcmesh_mesh::quality::cell_min_scaled_jacobian(&m, wedge) > 0.0, "the fixture wedge is positive");
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("w.vtk");
    vtk::write_vtk(&p, &m, false).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    let conn_text = text.split("CONNECTIVITY vtktypeint64\n").nth(1).unwrap().split("CELL_TYPES").next().unwrap();
    let conn: Vec<usize> = conn_text.split_whitespace().map(|t| t.parse().unwrap()).collect();
    let start = m.offsets[wedge] as usize;
    let w: Vec<[f64; 3]> = conn[start..start + 6].iter().map(|&n| POINTS[n]).collect();
    let normal = cross(sub(w[1], w[0]), sub(w[2], w[0]));
    let centroid = |a: &[[f64; 3]]| [0, 1, 2].map(|k| a.iter().map(|p| p[k]).sum::<f64>() / 3.0);
    let up = sub(centroid(&w[3..6]), centroid(&w[0..3]));
    assert!(dot(normal, up) > 0.0, "file order {:?}: base normal must point to the top", &conn[start..start + 6]);
    assert_eq!(vtk::read_vtk(&p).unwrap().cell(wedge), m.cell(wedge));
    // the same file with the wedge in the old order reads as the same mesh
    let old: Vec<String> = conn
        .iter()
        .enumerate()
        .map(|(k, &n)| {
            let j = k.wrapping_sub(start);
            if j < 6 {
                conn[start + [0, 2, 1, 3, 5, 4][j]].to_string()
            } else {
                n.to_string()
            }
        })
        .collect();
    let old_text = text.replacen(conn_text, &format!("{}\n", old.join(" ")), 1);
    let q = dir.path().join("old.vtk");
    std::fs::write(&q, &old_text).unwrap();
    assert_same(&m, &vtk::read_vtk(&q).unwrap(), "old wedge order");
    // a file whose wedges are mostly in one order reads them in that order: the others
    // come out inverted (and are reported as such), not silently flipped
    let mut three = m.clone();
    let base = three.num_nodes() as u32;
    for k in 0..2u32 {
        for n in [1usize, 8, 2, 5, 9, 6] {
            let p = POINTS[n];
            three.push_node(1000 + three.num_nodes() as u64, [p[0], p[1] + 2.0 * (k + 1) as f64, p[2]]);
        }
        let nodes: Vec<u32> = (0..6).map(|i| base + 6 * k + i).collect();
        three.push_cell(CellKind::Wedge6, 100 + k as u64, &nodes, 0);
    }
    let mut flipped = three.clone();
    let c = flipped.offsets[wedge] as usize;
    flipped.connectivity[c..c + 6].copy_from_slice(&[0, 2, 1, 3, 5, 4].map(|k| three.cell(wedge)[k]));
    let r = dir.path().join("mixed.vtu");
    vtu::write_vtu(&r, &flipped).unwrap();
    let back = vtu::read_vtu(&r).unwrap();
    assert_eq!(back.connectivity, flipped.connectivity, "the majority order (calcmesh's) is kept");
    assert!(back.validate().is_err(), "the odd wedge is inverted");
}

#[test]
fn surfaces_survive_vtu_and_vtk_and_bad_ones_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = mixed_mesh();
    m.surfaces.push(FaceSet { name: "odd <name> & \"quotes\"".into(), faces: vec![(5, 0), (5, 0), (0, 0)] });
    for (name, write, read) in formats() {
        let p = dir.path().join(name);
        write(&p, &m).unwrap();
        assert_eq!(read(&p).unwrap().surfaces, m.surfaces, "{name}: order and repeats kept");
    }
    // a face the cell does not have is refused by the writer, naming the element
    let mut bad = mixed_mesh();
    bad.surfaces[0].faces.push((4, 3));
    let e = err_string(vtu::write_vtu(&dir.path().join("bad.vtu"), &bad));
    assert!(e.contains("element 30") && e.contains("tri3") && e.contains("face 3"), "{e}");
    // and by the readers
    let text = std::fs::read_to_string(fixture("ours_mixed_ascii.vtk")).unwrap();
    let cases = [
        (
            text.replacen("surface:TOP%20FACES 2 5 vtktypeint64\n9 1", "surface:TOP%20FACES 2 5 vtktypeint64\n77 1", 1),
            "element 77",
        ),
        (
            text.replacen("surface:TOP%20FACES 2 5 vtktypeint64\n9 1", "surface:TOP%20FACES 2 5 vtktypeint64\n9 5", 1),
            "no face 5",
        ),
        (text.replacen("surface:TOP%20FACES 2 5", "surface:TOP%20FACES 1 10", 1), "2 components"),
    ];
    for (t, needle) in cases {
        assert_ne!(t, text, "{needle}: the fixture changed");
        let p = dir.path().join("bad.vtk");
        std::fs::write(&p, t).unwrap();
        let e = err_string(vtk::read_vtk(&p));
        assert!(e.contains("bad.vtk") && e.contains(needle), "{e}");
    }
}

fn fixture_surface() -> TriSurface {
    TriSurface::new(POINTS.to_vec(), vec![[1, 8, 9], [0, 1, 5], [0, 5, 4]])
}

/// Triangles as corner coordinates (independent of vertex numbering).
fn triangle_corners(s: &TriSurface) -> Vec<[[u64; 3]; 3]> {
    (0..s.num_triangles()).map(|t| s.corners(t).map(|p| p.map(f64::to_bits))).collect()
}

#[test]
fn meshio_stl_files_read_with_merged_vertices_in_first_appearance_order() {
    // vtk_expected.json "stl": vertices in order of first appearance of triangles 1-8-9, 0-1-5, 0-5-4
    let order = [1usize, 8, 9, 0, 5, 4];
    for f in ["meshio_ascii.stl", "meshio_binary.stl"] {
        let s = surface_io::read_stl(&fixture(f)).unwrap();
        assert_eq!(s.vertices, order.map(|v| POINTS[v]).to_vec(), "{f}");
        assert_eq!(s.triangles, vec![[0, 1, 2], [3, 0, 4], [3, 4, 5]], "{f}");
    }
}

fn awkward_surface() -> TriSurface {
    let mut s = fixture_surface();
    for (i, p) in s.vertices.iter_mut().enumerate() {
        p[0] += i as f64 / 7.0;
        p[2] -= 1e-9 * i as f64;
    }
    s
}

#[test]
fn surface_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let s = awkward_surface();
    // exact formats: ASCII STL, OBJ, PLY (binary doubles)
    for name in ["a.obj", "a.ply"] {
        let p = dir.path().join(name);
        surface_io::write_surface(&p, &s).unwrap();
        let back = surface_io::read_surface(&p).unwrap();
        assert_eq!(
            back.vertices.iter().map(|p| p.map(f64::to_bits)).collect::<Vec<_>>(),
            s.vertices.iter().map(|p| p.map(f64::to_bits)).collect::<Vec<_>>(),
            "{name}"
        );
        assert_eq!(back.triangles, s.triangles, "{name}");
    }
    let p = dir.path().join("a.stl");
    surface_io::write_stl(&p, &s, false).unwrap();
    assert_eq!(triangle_corners(&surface_io::read_stl(&p).unwrap()), triangle_corners(&s), "ascii stl is exact");
    // binary STL rounds to f32
    surface_io::write_surface(&p, &s).unwrap();
    let back = surface_io::read_stl(&p).unwrap();
    let mut rounded = s.clone();
    rounded.vertices.iter_mut().for_each(|v| *v = v.map(|x| x as f32 as f64));
    assert_eq!(triangle_corners(&back), triangle_corners(&rounded), "binary stl is f32");
    assert_eq!(std::fs::metadata(&p).unwrap().len(), 84 + 50 * 3);
    assert!(matches!(surface_io::write_surface(&dir.path().join("x.off"), &s), Err(IoError::UnknownFormat { .. })));
    assert!(matches!(surface_io::read_surface(&dir.path().join("x.off")), Err(IoError::UnknownFormat { .. })));
}

#[test]
fn ply_reader_takes_ascii_and_polygons() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("q.ply");
    std::fs::write(
        &p,
        "ply\nformat ascii 1.0\ncomment x\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
         0 0 0 1\n1 0 0 2\n1 1 0 3\n0 1 0 4\n4 0 1 2 3\n",
    )
    .unwrap();
    let s = surface_io::read_ply(&p).unwrap();
    assert_eq!(s.vertices.len(), 4);
    assert_eq!(s.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

fn err_string(r: Result<impl std::fmt::Debug, IoError>) -> String {
    match r {
        Ok(v) => panic!("expected an error, got {v:?}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_input_gives_errors_that_name_the_file_and_the_fault() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let write = |name: &str, text: &str| {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    // empty files and a directory
    for name in ["e.vtu", "e.vtk", "e.stl"] {
        let p = write(name, "  \n");
        let e = if name.ends_with("vtu") {
            err_string(vtu::read_vtu(&p))
        } else if name.ends_with("vtk") {
            err_string(vtk::read_vtk(&p))
        } else {
            err_string(surface_io::read_stl(&p))
        };
        assert!(e.contains(name) && e.contains("empty"), "{e}");
    }
    assert!(matches!(vtu::read_vtu(d), Err(IoError::Os { .. })));
    assert!(matches!(vtk::read_vtk(&d.join("missing.vtk")), Err(IoError::Os { .. })));

    let vtu_text = std::fs::read_to_string(fixture("meshio_ascii.vtu")).unwrap();
    let vtk_text = std::fs::read_to_string(fixture("vtk_legacy_ascii.vtk")).unwrap();
    let cases: Vec<(&str, String, Vec<&str>)> = vec![
        // connectivity index out of range names the cell
        (
            "conn.vtu",
            vtu_text.replacen(
                "Name=\"connectivity\" format=\"ascii\">\n0\n3",
                "Name=\"connectivity\" format=\"ascii\">\n0\n99",
                1,
            ),
            vec!["cell 0", "point 99", "12 points", "connectivity"],
        ),
        ("conn.vtk", vtk_text.replacen("0 3 1 11 0 1", "0 3 1 11 -4 1", 1), vec!["cell 1", "point -4", "CELLS"]),
        // NaN coordinates name the point
        ("nan.vtk", vtk_text.replacen("1 1 1 0 1 1", "1 1 nan 0 1 1", 1), vec!["point 6", "non-finite"]),
        (
            "nan.vtu",
            vtu_text.replacen("format=\"ascii\">\n0.00000000000e+00", "format=\"ascii\">\nnan", 1),
            vec!["point 0", "non-finite"],
        ),
        // unknown cell types name the cell and the type
        (
            "type.vtk",
            vtk_text.replacen("CELL_TYPES 6\n10\n12\n13", "CELL_TYPES 6\n10\n12\n42", 1),
            vec!["cell 2", "42", "VTK_POLYHEDRON"],
        ),
        (
            "type.vtu",
            vtu_text.replacen("Name=\"types\" format=\"ascii\">\n10", "Name=\"types\" format=\"ascii\">\n3", 1),
            vec!["cell 0", "VTK_LINE"],
        ),
        // bad offsets
        (
            "offsets.vtu",
            vtu_text.replacen(
                "Name=\"offsets\" format=\"ascii\">\n4\n12",
                "Name=\"offsets\" format=\"ascii\">\n4\n2",
                1,
            ),
            vec!["offsets", "cell 1"],
        ),
        ("offsets.vtk", vtk_text.replacen("0 4 12 18", "0 4 40 18", 1), vec!["OFFSETS", "entry 2"]),
        // wrong counts, bad numbers, not VTK
        (
            "count.vtu",
            vtu_text.replacen("NumberOfPoints=\"12\"", "NumberOfPoints=\"13\"", 1),
            vec!["Points", "expected 13"],
        ),
        ("word.vtk", vtk_text.replacen("0.5 0.5 1.5", "0.5 zero 1.5", 1), vec!["POINTS", "zero"]),
        ("notvtk.vtk", "hello\n".to_string(), vec!["not a legacy VTK file"]),
        ("notvtk.vtu", "<html></html>".to_string(), vec!["not a VTK XML file"]),
        ("image.vtu", "<VTKFile type=\"ImageData\"></VTKFile>".to_string(), vec!["ImageData", "UnstructuredGrid"]),
        (
            "lz4.vtu",
            vtu_text.replacen(
                "byte_order=\"LittleEndian\"",
                "byte_order=\"LittleEndian\" compressor=\"vtkLZ4DataCompressor\"",
                1,
            ),
            vec!["vtkLZ4DataCompressor", "zlib"],
        ),
        ("poly.vtk", vtk_text.replacen("DATASET UNSTRUCTURED_GRID", "DATASET POLYDATA", 1), vec!["POLYDATA"]),
        // absurd counts are errors, not overflows or giant allocations
        (
            "huge.vtk",
            vtk_text.replacen("POINT_DATA 12", "POINT_DATA 9000000000000000000", 1),
            vec!["POINT_DATA", "9000000000000000000"],
        ),
        (
            "huge.vtu",
            vtu_text.replacen("NumberOfPoints=\"12\"", "NumberOfPoints=\"9000000000000000000\"", 1),
            vec!["point table", "9000000000000000000 points", "budget"],
        ),
        ("hugecells.vtk", vtk_text.replacen("CELLS 7 30", "CELLS 7 9000000000000000000", 1), vec!["CONNECTIVITY"]),
    ];
    for (name, text, needles) in cases {
        let p = write(name, &text);
        let e = if name.ends_with("vtu") { err_string(vtu::read_vtu(&p)) } else { err_string(vtk::read_vtk(&p)) };
        assert!(e.contains(name), "{name}: the message names the file: {e}");
        for n in needles {
            assert!(e.contains(n), "{name}: {e:?} should mention {n:?}");
        }
    }

    // truncated base64 in a zlib file names the array
    let z = std::fs::read_to_string(fixture("meshio_zlib.vtu")).unwrap();
    let start = z.find("Name=\"connectivity\" format=\"binary\">\n").unwrap() + 37;
    let cut = format!("{}{}", &z[..start + 30], &z[start + 37..]);
    let e = err_string(vtu::read_vtu(&write("b64.vtu", &cut)));
    assert!(e.contains("connectivity"), "{e}");

    // a mesh with zero cells
    let mut m = VolumeMesh::new();
    m.push_node(1, [0.0; 3]);
    vtu::write_vtu(&d.join("zero.vtu"), &m).unwrap();
    let e = err_string(vtu::read_vtu(&d.join("zero.vtu")));
    assert!(e.contains("no cells"), "{e}");

    // STL: a truncated binary file, NaN in ASCII, a face in OBJ naming a missing vertex
    let stl = std::fs::read(fixture("meshio_binary.stl")).unwrap();
    let p = d.join("t.stl");
    std::fs::write(&p, &stl[..stl.len() - 7]).unwrap();
    let e = err_string(surface_io::read_stl(&p));
    assert!(e.contains("truncated") && e.contains("3 triangles"), "{e}");
    let ascii = std::fs::read_to_string(fixture("meshio_ascii.stl")).unwrap();
    let nan = ascii.replacen("vertex", "vertex nan", 1);
    let p = write("nan.stl", &nan);
    let e = err_string(surface_io::read_stl(&p));
    assert!(e.contains("facet 0"), "{e}");
    let e = err_string(surface_io::read_obj(&write("f.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n")));
    assert!(e.contains("line 4") && e.contains("vertex 4"), "{e}");
}

#[test]
fn writers_refuse_invalid_meshes_and_leave_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = mixed_mesh();
    m.connectivity[0] = 99;
    let p = dir.path().join("bad.vtu");
    let e = err_string(vtu::write_vtu(&p, &m));
    assert!(e.contains("element 5"), "{e}");
    assert!(!p.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// Calls the reader of `name`'s format on `path`.
fn read_any(name: &str, path: &Path) -> Result<(), IoError> {
    if name.ends_with(".vtu") {
        vtu::read_vtu(path).map(|_| ())
    } else if name.ends_with(".vtk") {
        vtk::read_vtk(path).map(|_| ())
    } else {
        surface_io::read_surface(path).map(|_| ())
    }
}

/// A scratch folder, in memory where the OS has one (these tests write many small files).
fn scratch() -> tempfile::TempDir {
    let shm = Path::new("/dev/shm");
    if shm.is_dir() {
        if let Ok(d) = tempfile::tempdir_in(shm) {
            return d;
        }
    }
    tempfile::tempdir().unwrap()
}

#[test]
fn truncated_files_give_errors_and_never_panic() {
    let dir = scratch();
    let mut names: Vec<String> = std::fs::read_dir(fixture(""))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| [".vtu", ".vtk", ".stl", ".obj", ".ply"].iter().any(|x| n.ends_with(x)))
        .collect();
    names.sort();
    assert!(names.len() >= 25, "{names:?}");
    for name in &names {
        let bytes = std::fs::read(fixture(name)).unwrap();
        read_any(name, &fixture(name)).unwrap_or_else(|e| panic!("{name}: the whole file must read: {e}"));
        let p = dir.path().join(name);
        let step = (bytes.len() / 29).max(1);
        // every cut before this is missing data the mesh needs: the first half of a file,
        // and for legacy VTK (which has no end marker, and whose data sections are
        // optional) everything before the first POINT_DATA / CELL_DATA
        let essential = if name.ends_with(".vtk") {
            let find = |k: &[u8]| bytes.windows(k.len()).position(|w| w == k).unwrap_or(bytes.len());
            find(b"POINT_DATA").min(find(b"CELL_DATA"))
        } else {
            bytes.len() / 2
        };
        for cut in (0..bytes.len()).step_by(step).chain([bytes.len() - 1]) {
            std::fs::write(&p, &bytes[..cut]).unwrap();
            let r = read_any(name, &p);
            if cut < essential {
                assert!(r.is_err(), "{name} cut at {cut} of {} read without error", bytes.len());
            }
        }
    }
}

#[test]
fn corrupted_bytes_never_panic() {
    // flip bytes all over binary and compressed files: any result, but no panic
    let dir = scratch();
    for name in
        ["vtk_appended_raw_zlib.vtu", "meshio_zlib_u64.vtu", "vtk_legacy_binary.vtk", "ours_mixed.vtu", "ours.ply"]
    {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let p = dir.path().join(name);
        for k in (0..bytes.len()).step_by((bytes.len() / 61).max(1)) {
            let mut b = bytes.clone();
            b[k] ^= 0xA5;
            std::fs::write(&p, &b).unwrap();
            let _ = read_any(name, &p);
        }
    }
}

#[test]
fn conversion_losses_name_what_each_format_does_not_keep() {
    let m = mixed_mesh();
    let l = vtu::conversion_losses(&m);
    assert_eq!(l.len(), 1, "{l:?}");
    assert!(l[0].contains("1 wedges") && l[0].contains("VTK >= 9.7") && l[0].contains("meshio"), "{l:?}");
    let l = vtk::conversion_losses(&m);
    assert!(l.iter().any(|s| s.contains("TOP FACES") && s.contains("meshio")), "{l:?}");
    // a mesh without wedges or surfaces, with sorted sets, goes through exactly
    let plain = fixture_meshes::row_with_sets(&[CellKind::Tet4, CellKind::Hex8]);
    assert!(vtu::conversion_losses(&plain).is_empty());
    let mut unsorted = plain.clone();
    unsorted.element_sets[0].members = vec![1, 0, 0];
    let l = vtu::conversion_losses(&unsorted);
    assert!(l.len() == 1 && l[0].contains("THIRDS") && l[0].contains("order"), "{l:?}");
    // surfaces: STL rounds to f32 and renumbers; OBJ and PLY keep everything
    let s = awkward_surface();
    let l = surface_io::conversion_losses(Path::new("a.stl"), &s);
    assert!(l.iter().any(|x| x.contains("32-bit")), "{l:?}");
    assert!(surface_io::conversion_losses(Path::new("a.obj"), &s).is_empty());
    assert!(surface_io::conversion_losses(Path::new("a.ply"), &s).is_empty());
    assert!(surface_io::conversion_losses(Path::new("a.stl"), &fixture_surface()).iter().any(|x| x.contains("merges")));
}
