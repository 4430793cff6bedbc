"""Meshes out: meshio (and the mesh's own sets) keep every set, node for node."""

import numpy as np
import pytest

import calcmesh

meshio = pytest.importorskip("meshio")


@pytest.fixture(scope="module")
def result():
    return calcmesh.calcify(**calcmesh.phantom(seed=1), progress=False)


def _meshio_set_ids(m, name):
    ids = [m.cell_data["element_id"][b][idx] for b, idx in enumerate(m.cell_sets[name])]
    return np.sort(np.concatenate(ids))


def test_mesh_has_the_calcification_sets_and_contact_surface(result):
    mesh = result.mesh
    assert {"CALCIFICATION", "CALC_1", "AORTA", "LEAFLET1"} <= set(mesh.cell_sets)
    assert "CALC_CONTACT_NODES" in mesh.node_sets and "CALC_CONTACT" in mesh.surfaces
    calc = set(mesh.cell_sets["CALCIFICATION"].tolist())
    assert calc == set(mesh.cells["tetra"].ids.tolist())
    s = mesh.surfaces["CALC_CONTACT"]
    assert set(s.element_ids.tolist()) <= calc and s.faces.min() >= 0 and s.faces.max() <= 3


def test_to_meshio_carries_every_set(result):
    mesh = result.mesh
    m = mesh.to_meshio()
    assert m.points.shape == mesh.points.shape and np.array_equal(m.points, mesh.points)
    assert set(m.cell_sets) == set(mesh.cell_sets)
    for name, ids in mesh.cell_sets.items():
        assert np.array_equal(_meshio_set_ids(m, name), np.sort(ids)), name
        total = sum(int(a.sum()) for a in m.cell_data[f"elset:{name}"])
        assert total == len(ids), name
    for name, ids in mesh.node_sets.items():
        assert np.array_equal(np.sort(m.point_data["node_id"][m.point_sets[name]]), np.sort(ids)), name


def test_a_vtu_written_by_meshio_reads_back_with_sets_intact(result, tmp_path):
    mesh = result.mesh
    p = tmp_path / "m.vtu"
    mesh.to_meshio().write(p)
    back = meshio.read(p)
    for name, ids in mesh.cell_sets.items():
        member = np.concatenate(back.cell_data[f"elset:{name}"]).astype(bool)
        eids = np.concatenate(back.cell_data["element_id"])
        assert np.array_equal(np.sort(eids[member]), np.sort(ids)), name


def _cells_by_id(mesh):
    return {kind: dict(zip(c.ids.tolist(), map(tuple, c.nodes.tolist()))) for kind, c in mesh.cells.items()}


def test_mesh_write_then_read_is_the_same_mesh(result, tmp_path):
    for ext in ("inp", "vtu", "msh"):
        p = tmp_path / f"m.{ext}"
        result.mesh.write(p)
        back = calcmesh.read_mesh(p)
        assert np.array_equal(back.points, result.mesh.points), ext
        assert _cells_by_id(back) == _cells_by_id(result.mesh), ext
        if ext == "msh":
            # Gmsh stores elements by entity (one per combination of physical groups), so an
            # element in more sets than its neighbours (CALC_SLIVERS) can come back elsewhere in
            # its type's order: same elements, ids, nodes and set members, another order
            same = {k: sorted(v.tolist()) for k, v in back.cell_sets.items()}
            assert same == {k: sorted(v.tolist()) for k, v in result.mesh.cell_sets.items()}, ext
        else:
            assert {k: v.tolist() for k, v in back.cell_sets.items()} == {
                k: v.tolist() for k, v in result.mesh.cell_sets.items()
            }, ext


def test_to_pyvista_keeps_cells_points_and_sets(result):
    pytest.importorskip("pyvista")
    mesh = result.mesh
    g = mesh.to_pyvista()
    assert g.n_points == mesh.num_nodes and g.n_cells == mesh.num_cells
    assert np.array_equal(np.asarray(g.points), mesh.points)
    for name, ids in mesh.cell_sets.items():
        member = np.asarray(g.cell_data[f"elset:{name}"]).astype(bool)
        assert np.array_equal(np.sort(np.asarray(g.cell_data["element_id"])[member]), np.sort(ids)), name
    assert np.asarray(g.cell_data["elset:CALCIFICATION"]).sum() == len(mesh.cells["tetra"].ids)
