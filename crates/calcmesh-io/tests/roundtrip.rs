//! Format round trips keep node ids, element ids, element sets, node sets and surfaces
//! exactly (issue 2: "inp → vtu → msh → inp keeps node ids, element ids, element sets
//! and node sets exactly").

use calcmesh_io::inp::{read_inp, write_inp};
use calcmesh_io::mesh_io::{read_mesh, write_mesh};
use calcmesh_io::msh::{read_msh, write_msh_with, MshEncoding};
use calcmesh_mesh::mesh::{CellKind, FaceSet, NamedSet, VolumeMesh};
use calcmesh_mesh::shapes;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// A 4×4×3 block: hexahedra, some split into wedges, pyramids + tets in one corner, a
/// layer of quad shells on the bottom; scrambled, sparse ids; overlapping sets; a set
/// name with a space; node sets; surfaces on several kinds.
fn sample() -> VolumeMesh {
    let mut m = VolumeMesh::new();
    let (nx, ny, nz) = (4usize, 4usize, 3usize);
    // the lattice of shapes::hex_grid (node (i, j, k) at (i, j, k)), moved and renumbered
    let lattice = shapes::hex_grid(nx, ny, nz, 1.0);
    let total = lattice.num_nodes();
    for (idx, &[i, j, k]) in lattice.nodes.iter().enumerate() {
        let id = 7 * (total as u64 - idx as u64) + 3; // descending, sparse
        m.push_node(id, [i * 0.1 + 1e-9 * j, j / 3.0, k * std::f64::consts::PI]);
    }
    let wall = m.part_index("WALL");
    let leaf = m.part_index("left leaflet");
    let mut next_id = 50_000u64;
    let mut id = || {
        next_id += 13;
        next_id
    };
    for c in 0..lattice.num_cells() {
        let h: [u32; 8] = lattice.cell(c).try_into().unwrap();
        let (i, j, k) = (c % nx, c / nx % ny, c / (nx * ny));
        let part = if j < 2 { wall } else { leaf };
        if (i + j + k) % 3 == 0 {
            // two wedges
            m.push_cell(CellKind::Wedge6, id(), &[h[0], h[1], h[2], h[4], h[5], h[6]], part);
            m.push_cell(CellKind::Wedge6, id(), &[h[0], h[2], h[3], h[4], h[6], h[7]], part);
        } else if i == nx - 1 && j == ny - 1 && k == nz - 1 {
            // a pyramid on the bottom face and a tet under the top face, sharing an apex
            let c = m.push_node(1, [0.35, 3.5 / 3.0, 2.5 * std::f64::consts::PI]); // id 1: smallest
            m.push_cell(CellKind::Pyramid5, id(), &[h[0], h[1], h[2], h[3], c], part);
            m.push_cell(CellKind::Tet4, id(), &[h[4], h[6], h[5], c], part);
        } else {
            m.push_cell(CellKind::Hex8, id(), &h, part);
        }
    }
    let shells = m.part_index("SHELL");
    for c in 0..nx * ny {
        // the bottom face of cell (i, j, 0), facing up: (i,j,0) (i,j+1,0) (i+1,j+1,0) (i+1,j,0)
        let h = lattice.cell(c);
        let q = [h[0], h[3], h[2], h[1]];
        if (c % nx + c / nx) % 2 == 0 {
            m.push_cell(CellKind::Quad4, id(), &q, shells);
        } else {
            m.push_cell(CellKind::Tri3, id(), &[q[0], q[1], q[2]], shells);
        }
    }
    let nc = m.num_cells() as u32;
    let by_part = |m: &VolumeMesh, p: u32| (0..nc).filter(|&c| m.cell_part[c as usize] == p).collect::<Vec<_>>();
    m.element_sets.push(NamedSet { name: "WALL".into(), members: by_part(&m, wall) });
    m.element_sets.push(NamedSet { name: "left leaflet".into(), members: by_part(&m, leaf) });
    m.element_sets.push(NamedSet { name: "SHELL".into(), members: by_part(&m, shells) });
    m.element_sets.push(NamedSet { name: "EVERY_THIRD".into(), members: (0..nc).step_by(3).collect() });
    m.element_sets.push(NamedSet { name: "Mixed_Dims".into(), members: vec![nc - 1, 0, 5] });
    m.element_sets.push(NamedSet { name: "EMPTY".into(), members: vec![] });
    let nn = m.num_nodes() as u32;
    m.node_sets.push(NamedSet { name: "BOTTOM".into(), members: (0..((nx + 1) * (ny + 1)) as u32).collect() });
    m.node_sets.push(NamedSet { name: "ODD".into(), members: (1..nn).step_by(2).collect() });
    m.node_sets.push(NamedSet { name: "APEX".into(), members: vec![nn - 1] });
    // surfaces: every face of a few cells of each kind
    let mut faces = Vec::new();
    for c in 0..nc {
        let kind = m.kinds[c as usize];
        if c % 5 == 0 || !kind.is_volume() || matches!(kind, CellKind::Pyramid5 | CellKind::Tet4) {
            for f in 0..kind.faces().len() as u8 {
                faces.push((c, f));
            }
        }
    }
    m.surfaces.push(FaceSet { name: "SKIN".into(), faces });
    m.surfaces.push(FaceSet { name: "ONE".into(), faces: vec![(3, 1)] });
    m.validate().expect("the sample is valid");
    m
}

/// Everything that must survive, keyed by ids (order-free where the formats regroup).
#[derive(Debug, PartialEq)]
struct ById {
    nodes: BTreeMap<u64, [u64; 3]>,
    cells: BTreeMap<u64, (CellKind, Vec<u64>)>,
    element_sets: BTreeMap<String, BTreeSet<u64>>,
    node_sets: BTreeMap<String, BTreeSet<u64>>,
    surfaces: BTreeMap<String, BTreeSet<(u64, u8)>>,
}

fn by_id(m: &VolumeMesh) -> ById {
    ById {
        nodes: m.node_ids.iter().zip(&m.nodes).map(|(&id, p)| (id, p.map(f64::to_bits))).collect(),
        cells: (0..m.num_cells())
            .map(|c| (m.cell_ids[c], (m.kinds[c], m.cell(c).iter().map(|&n| m.node_ids[n as usize]).collect())))
            .collect(),
        element_sets: m
            .element_sets
            .iter()
            .map(|s| (s.name.clone(), s.members.iter().map(|&c| m.cell_ids[c as usize]).collect()))
            .collect(),
        node_sets: m
            .node_sets
            .iter()
            .map(|s| (s.name.clone(), s.members.iter().map(|&n| m.node_ids[n as usize]).collect()))
            .collect(),
        surfaces: m
            .surfaces
            .iter()
            .map(|s| (s.name.clone(), s.faces.iter().map(|&(c, f)| (m.cell_ids[c as usize], f)).collect()))
            .collect(),
    }
}

fn parts_by_id(m: &VolumeMesh) -> BTreeMap<u64, String> {
    (0..m.num_cells()).map(|c| (m.cell_ids[c], m.part_names[m.cell_part[c] as usize].clone())).collect()
}

#[test]
fn inp_round_trip_is_exact() {
    let m = sample();
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("a.inp");
    write_inp(&p, &m).unwrap();
    let r = read_inp(&p).unwrap();
    assert_eq!(by_id(&r), by_id(&m));
    assert_eq!(parts_by_id(&r), parts_by_id(&m));
    // node order and node ids are kept exactly; cells are grouped by (type, part)
    assert_eq!(r.node_ids, m.node_ids);
    assert_eq!(r.nodes, m.nodes);
    // writing again gives the same bytes (deterministic)
    let p2 = d.path().join("b.inp");
    write_inp(&p2, &r).unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(&p2).unwrap());
}

#[test]
fn inp_msh_inp_keeps_ids_sets_and_surfaces() {
    let m = sample();
    let d = tempfile::tempdir().unwrap();
    for enc in [MshEncoding::Ascii, MshEncoding::Binary] {
        let a = d.path().join("a.inp");
        let b = d.path().join("b.msh");
        let c = d.path().join("c.inp");
        write_inp(&a, &m).unwrap();
        let m1 = read_inp(&a).unwrap();
        write_msh_with(&b, &m1, enc).unwrap();
        let m2 = read_msh(&b).unwrap();
        assert_eq!(by_id(&m2), by_id(&m), "{enc:?}: msh");
        assert_eq!(parts_by_id(&m2), parts_by_id(&m), "{enc:?}: parts through msh");
        write_inp(&c, &m2).unwrap();
        let m3 = read_inp(&c).unwrap();
        assert_eq!(by_id(&m3), by_id(&m), "{enc:?}: inp → msh → inp");
        assert_eq!(parts_by_id(&m3), parts_by_id(&m), "{enc:?}");
    }
}

#[test]
fn msh_ascii_and_binary_hold_the_same_mesh() {
    let m = sample();
    let d = tempfile::tempdir().unwrap();
    let a = d.path().join("a.msh");
    let b = d.path().join("b.msh");
    write_msh_with(&a, &m, MshEncoding::Ascii).unwrap();
    write_msh_with(&b, &m, MshEncoding::Binary).unwrap();
    assert_eq!(read_msh(&a).unwrap(), read_msh(&b).unwrap());
}

#[test]
fn gmsh_native_file_survives_msh_inp_msh() {
    let f = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/meshes/gmsh_box_ascii.msh");
    let m = read_mesh(&f).unwrap();
    let d = tempfile::tempdir().unwrap();
    let a = d.path().join("box.inp");
    let b = d.path().join("box.msh");
    write_mesh(&a, &m).unwrap();
    let m1 = read_mesh(&a).unwrap();
    write_mesh(&b, &m1).unwrap();
    let m2 = read_mesh(&b).unwrap();
    assert_eq!(by_id(&m1), by_id(&m));
    assert_eq!(by_id(&m2), by_id(&m));
}

#[test]
fn inp_vtu_msh_inp_keeps_ids_sets_and_surfaces() {
    // The chain (issue 2), surfaces included since issue 20.
    let m = sample();
    let d = tempfile::tempdir().unwrap();
    let paths = ["a.inp", "b.vtu", "c.msh", "d.inp"].map(|f| d.path().join(f));
    write_mesh(&paths[0], &m).unwrap();
    let mut cur = read_mesh(&paths[0]).unwrap();
    for p in &paths[1..] {
        write_mesh(p, &cur).unwrap();
        cur = read_mesh(p).unwrap();
    }
    assert_eq!(by_id(&cur), by_id(&m));
    assert_eq!(parts_by_id(&cur), parts_by_id(&m));
    // and .vtk (legacy) in the chain too
    let e = d.path().join("e.vtk");
    write_mesh(&e, &cur).unwrap();
    assert_eq!(by_id(&read_mesh(&e).unwrap()), by_id(&m));
}

#[test]
fn inp_vtu_inp_and_inp_vtk_inp_give_identical_surfaces() {
    // issue 20, item 10: *SURFACE face sets were lost through .vtu and .vtk
    let m = sample();
    let d = tempfile::tempdir().unwrap();
    let a = d.path().join("a.inp");
    write_inp(&a, &m).unwrap();
    let m1 = read_inp(&a).unwrap();
    for (mid, encodings) in [("b.vtu", vec![None]), ("b.vtk", vec![Some(false), Some(true)])] {
        for binary in encodings {
            let b = d.path().join(mid);
            match binary {
                None => calcmesh_io::vtu::write_vtu(&b, &m1).unwrap(),
                Some(bin) => calcmesh_io::vtk::write_vtk(&b, &m1, bin).unwrap(),
            }
            let m2 = read_mesh(&b).unwrap();
            // the same faces in the same order, each on the same element
            assert_eq!(m2.surfaces, m1.surfaces, "{mid} {binary:?}");
            let c = d.path().join("c.inp");
            write_inp(&c, &m2).unwrap();
            let m3 = read_inp(&c).unwrap();
            assert_eq!(by_id(&m3).surfaces, by_id(&m).surfaces, "inp → {mid} → inp ({binary:?})");
            assert_eq!(by_id(&m3), by_id(&m), "inp → {mid} → inp ({binary:?})");
            // and the .inp text of the surfaces is the same
            let surfaces_text = |p: &Path| {
                let t = std::fs::read_to_string(p).unwrap();
                t[t.find("*SURFACE").expect("the deck has *SURFACE blocks")..].to_string()
            };
            assert_eq!(surfaces_text(&c), surfaces_text(&a), "{mid}: *SURFACE blocks");
        }
    }
}
