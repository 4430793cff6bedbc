//! The files checked with nibabel and meshio are the files calcmesh writes now.
//!
//! `tests/fixtures/interop/` holds outputs written by calcmesh (`phantom` and `mesh` on a
//! small phantom) and `check_interop.py`, which reads them with nibabel and meshio and
//! writes what those tools saw to `expected.json`. This test reruns the CLI with the same
//! arguments and asserts every committed file is byte-identical to the regenerated one
//! (report.json and config.toml are not committed: the report holds timings), that the
//! large uncommitted duplicates (.vtu, .msh) still have the size and FNV-1a hash meshio
//! was shown, and that calcmesh's own readers agree with nibabel and meshio: shapes,
//! affines, voxel sums, point and cell counts per type, element and node sets. It never
//! runs Python; rerun the script after an intended change to the writers.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use calcmesh_mesh::{CellKind, VolumeMesh};
use serde_json::Value;

mod common;
use common::calcmesh_ok;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/interop")
}

fn expected() -> Value {
    let path = fixtures().join("expected.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

/// Runs `calcmesh phantom` and `calcmesh mesh` with the arguments the script used.
fn regenerate(dir: &Path, exp: &Value) {
    let phantom = dir.join("phantom");
    let mut args = vec!["phantom".to_string(), "-q".into(), "--out".into(), phantom.to_str().unwrap().into()];
    args.extend(exp["phantom_args"].as_array().unwrap().iter().map(|a| a.as_str().unwrap().to_string()));
    calcmesh_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    calcmesh_ok(&[
        "mesh",
        "-q",
        "--seg",
        phantom.join("calcification_truth.nii.gz").to_str().unwrap(),
        "--heart",
        phantom.join("heart.inp").to_str().unwrap(),
        "--out",
        dir.join("mesh").to_str().unwrap(),
    ]);
}

fn fnv1a64(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

fn meshio_type(kind: CellKind) -> &'static str {
    match kind {
        CellKind::Tet4 => "tetra",
        CellKind::Hex8 => "hexahedron",
        CellKind::Wedge6 => "wedge",
        CellKind::Pyramid5 => "pyramid",
        CellKind::Tri3 => "triangle",
        CellKind::Quad4 => "quad",
    }
}

fn as_counts(v: &Value) -> BTreeMap<String, u64> {
    v.as_object().unwrap().iter().map(|(k, n)| (k.clone(), n.as_u64().unwrap())).collect()
}

/// Size of an element set as a solver sees it: an explicit set, or the cells of a part.
fn element_set_size(m: &VolumeMesh, name: &str) -> Option<u64> {
    if let Some(s) = m.element_set(name) {
        return Some(s.members.len() as u64);
    }
    let part = m.part_names.iter().position(|p| p == name)? as u32;
    Some(m.cell_part.iter().filter(|&&p| p == part).count() as u64)
}

#[test]
fn committed_interop_files_are_what_calcmesh_writes_now() {
    let exp = expected();
    let d = tempfile::tempdir().unwrap();
    regenerate(d.path(), &exp);
    let mut compared = 0;
    for folder in ["phantom", "mesh"] {
        for entry in std::fs::read_dir(fixtures().join(folder)).unwrap() {
            let committed = entry.unwrap().path();
            let rel = Path::new(folder).join(committed.file_name().unwrap());
            let fresh = d.path().join(&rel);
            assert!(fresh.exists(), "{} is committed but calcmesh no longer writes it", rel.display());
            assert!(
                std::fs::read(&committed).unwrap() == std::fs::read(&fresh).unwrap(),
                "{} differs from what calcmesh writes now: rerun check_interop.py with nibabel/meshio \
                 after copying the new outputs (see its docstring)",
                rel.display()
            );
            compared += 1;
        }
    }
    assert_eq!(compared, 9, "expected 9 committed outputs");
    for (rel, facts) in exp["regenerated_only"].as_object().unwrap() {
        let bytes = std::fs::read(d.path().join(rel)).unwrap();
        assert_eq!(bytes.len() as u64, facts["bytes"].as_u64().unwrap(), "{rel}: size changed since meshio read it");
        assert_eq!(fnv1a64(&bytes), facts["fnv1a64"].as_str().unwrap(), "{rel}: bytes changed since meshio read it");
    }
    // the remaining checks read from the regenerated folder (identical to the committed files)
    readers_agree_with_nibabel_and_meshio(d.path(), &exp);
}

fn readers_agree_with_nibabel_and_meshio(dir: &Path, exp: &Value) {
    for (rel, facts) in exp["images"].as_object().unwrap() {
        let img = calcmesh_io::image::read_image(&dir.join(rel)).unwrap();
        let v = &img.volume;
        let shape: Vec<usize> =
            facts["shape"].as_array().unwrap().iter().map(|n| n.as_u64().unwrap() as usize).collect();
        assert_eq!(v.dims.to_vec(), shape, "{rel}: shape");
        for (r, row) in facts["affine"].as_array().unwrap().iter().enumerate() {
            for (c, x) in row.as_array().unwrap().iter().enumerate() {
                let ours = v.affine().0[r][c];
                let theirs = x.as_f64().unwrap();
                assert!((ours - theirs).abs() <= 1e-6, "{rel}: affine[{r}][{c}] ours {ours} nibabel {theirs}");
            }
        }
        assert_eq!(img.header.datatype, facts["dtype"].as_str().unwrap(), "{rel}: datatype");
        let sum: f64 = v.data.iter().map(|&x| f64::from(x)).sum();
        let theirs = facts["sum"].as_f64().unwrap();
        assert!((sum - theirs).abs() <= 1e-9 * theirs.abs().max(1.0), "{rel}: voxel sum ours {sum} nibabel {theirs}");
        let nonzero = v.data.iter().filter(|&&x| x != 0.0).count() as u64;
        assert_eq!(nonzero, facts["nonzero"].as_u64().unwrap(), "{rel}: non-zero voxels");
    }
    for (rel, facts) in exp["meshes"].as_object().unwrap() {
        let m = calcmesh_io::mesh_io::read_mesh(&dir.join(rel)).unwrap();
        assert_eq!(m.num_nodes() as u64, facts["points"].as_u64().unwrap(), "{rel}: points");
        let ours: BTreeMap<String, u64> =
            m.kind_counts().into_iter().map(|(k, n)| (meshio_type(k).to_string(), n as u64)).collect();
        assert_eq!(ours, as_counts(&facts["cells_by_type"]), "{rel}: cells per type");
        for (name, n) in as_counts(&facts["element_sets"]) {
            assert_eq!(element_set_size(&m, &name), Some(n), "{rel}: element set {name}");
        }
        for (name, n) in as_counts(&facts["node_sets"]) {
            assert_eq!(m.node_set(&name).map(|s| s.members.len() as u64), Some(n), "{rel}: node set {name}");
        }
    }
    let heart = calcmesh_io::mesh_io::read_mesh(&dir.join("phantom/heart.inp")).unwrap();
    let calcified = calcmesh_io::mesh_io::read_mesh(&dir.join("mesh/calcified.inp")).unwrap();
    assert_eq!(&calcified.nodes[..heart.num_nodes()], &heart.nodes[..], "the heart's nodes come first, unchanged");
    for (rel, facts) in exp["surfaces"].as_object().unwrap() {
        let s = calcmesh_io::surface_io::read_surface(&dir.join(rel)).unwrap();
        assert_eq!(s.num_triangles() as u64, facts["triangles"].as_u64().unwrap(), "{rel}: triangles");
        if rel.ends_with(".ply") {
            // PLY is indexed: meshio's points are the file's vertices
            assert_eq!(s.num_vertices() as u64, facts["points"].as_u64().unwrap(), "{rel}: vertices");
        }
    }
}
