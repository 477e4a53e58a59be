"""The corpus of real gmsh meshes: every case builds, clean ones are valid, folds really fold."""

import pathlib

import numpy as np
import pytest
from mpi4py import MPI

from ufl_smooth import corpus
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.io import gmsh_session, read_msh
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import cell_centres, corner_angles, count_inverted, scaled_jacobians


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    name = str(tmp_path_factory.mktemp("corpus")) if MPI.COMM_WORLD.rank == 0 else None
    return corpus.build_all(pathlib.Path(MPI.COMM_WORLD.bcast(name)))


def _select(meshes, *, mixed=None, folded=None, motion=None):
    return [m for m in meshes
            if (mixed is None or m.mixed == mixed) and (folded is None or m.folded == folded)
            and (motion is None or ("motion" in m.meta) == motion)]


def _by_name(meshes):
    return {m.name: m for m in meshes}


def _read(path):
    """Node positions by tag, hole node tags and 2D element types of a .msh file (gmsh)."""
    with gmsh_session() as gmsh:
        gmsh.open(str(path))
        x = corpus._positions(gmsh)
        boundary = corpus.boundary_node_tags(gmsh)
        try:
            hole = corpus.hole_node_tags(gmsh)
        except ValueError:
            hole = None
        types = {int(t) for t in gmsh.model.mesh.getElementTypes(2)}
        groups = {gmsh.model.getPhysicalName(d, t): (d, t) for d, t in
                  gmsh.model.getPhysicalGroups()}
        domain_elements = sum(len(tags) for s in
                              gmsh.model.getEntitiesForPhysicalGroup(*groups["domain"])
                              for tags in gmsh.model.mesh.getElements(2, int(s))[1])
        corners = {int(t) for kind, _, nodes, _ in corpus._elements(gmsh)
                   for t in nodes[:, : corpus._ELEMENTS[kind][2]].ravel()}
        curve_nodes = set()
        for d, t in groups.values():
            if d == 1:
                curve_nodes |= set(gmsh.model.mesh.getNodesForPhysicalGroup(d, t)[0].tolist())
    return {"x": x, "boundary": boundary, "hole": hole, "types": types, "groups": groups,
            "domain_elements": domain_elements, "curve_nodes": curve_nodes, "corners": corners}


def _quality(path):
    X = coordinate_function(read_msh(path).mesh)
    return X, mesh_orientation(X)


@pytest.mark.mpi
def test_every_case_builds_on_every_rank(meshes):
    names = [m.name for m in meshes]
    assert len(names) == 2 * len(corpus.CASES) + len(corpus.MOTIONS) == len(set(names))
    assert MPI.COMM_WORLD.allgather(names) == [names] * MPI.COMM_WORLD.size
    assert all(m.path.is_file() for m in meshes)
    assert all(300 <= m.cells <= 3000 for m in meshes)


@pytest.mark.mpi
def test_clean_meshes_read_back_valid(meshes):
    clean = _select(meshes, mixed=False, folded=False)
    assert len(clean) >= 10
    for m in clean:
        X, orientation = _quality(m.path)
        expected = 1 if m.name in corpus.DEGENERATE else 0
        assert count_inverted(X, orientation) == m.inverted == expected, m.name


@pytest.mark.mpi
def test_folded_meshes_read_back_inverted(meshes):
    folded = _select(meshes, mixed=False, folded=True)
    assert len(folded) >= 10 + len(corpus.MOTIONS)
    for m in folded:
        X, orientation = _quality(m.path)
        inverted = count_inverted(X, orientation)
        assert inverted == m.inverted > 0, m.name


def test_gmsh_count_finds_folds_in_mixed_meshes(meshes):
    mixed = _by_name(_select(meshes, mixed=True))
    assert {"dfg-mixed", "tfi-unstructured-mixed", "boundary-layer", "airfoil-layer"} <= set(
        mixed)
    for name, m in mixed.items():
        assert m.inverted == 0 if not m.folded else m.inverted > 0, name


def test_folds_keep_the_boundary(meshes):
    by_name = _by_name(meshes)
    for m in _select(meshes, folded=True, motion=False):
        clean, folded = _read(by_name[m.name.removesuffix("-folded")].path), _read(m.path)
        assert clean["x"].keys() == folded["x"].keys()
        moved = {t for t in clean["x"] if np.any(clean["x"][t] != folded["x"][t])}
        assert moved == set(m.moved), m.name
        np.testing.assert_array_equal(clean["boundary"], folded["boundary"])
        assert not moved & set(clean["boundary"].tolist()), m.name
        # 3-5 vertices are folded; order 2 moves their mid-edge (and quad centre) nodes too.
        assert 3 <= len(moved & clean["corners"]) <= 5, m.name
        assert m.order == 2 or moved <= clean["corners"], m.name


def test_boundary_is_in_physical_groups(meshes):
    for m in meshes:
        data = _read(m.path)
        assert data["groups"]["domain"][0] == 2, m.name
        assert data["domain_elements"] == m.cells, m.name
        assert set(data["boundary"].tolist()) <= data["curve_nodes"], m.name


def test_mixed_cases_have_triangles_and_quads(meshes):
    for m in meshes:
        types = _read(m.path)["types"]
        has_triangles, has_quads = bool(types & {2, 9}), bool(types & {3, 10})
        assert m.mixed == (has_triangles and has_quads), m.name
        assert m.cell_types == tuple(name for name, present in
                                     [("quadrilateral", has_quads), ("triangle", has_triangles)]
                                     if present), m.name


@pytest.mark.mpi
def test_reader_reads_mixed_cases_as_one_mesh_per_cell_type(meshes):
    for m in _select(meshes, mixed=True):
        mesh = read_msh(m.path).mesh  # a ufl_smooth.mixed.MixedMesh (tests/test_mixed.py)
        assert mesh.cell_names() == ["quadrilateral", "triangle"]
        assert mesh.num_cells() == m.cells and mesh.num_nodes == m.nodes


def test_order_two_boundary_nodes_on_the_circle(meshes):
    second = [m for m in meshes if m.order == 2]
    assert {m.name for m in second} == {"plate-hole-p2", "plate-hole-p2-folded",
                                        "dfg-quads-p2", "dfg-quads-p2-folded"}
    for m in second:
        with gmsh_session() as gmsh:
            gmsh.open(str(m.path))
            hole = corpus.hole_node_tags(gmsh)
            x = corpus._positions(gmsh)
            mids = set()
            for kind, _, nodes, _ in corpus._elements(gmsh):
                corners = corpus._ELEMENTS[kind][2]
                mids |= set(nodes[:, corners:2 * corners].ravel().tolist())
        cx, cy, r = m.meta["circle"]
        on_hole_mids = [t for t in hole.tolist() if t in mids]
        assert len(on_hole_mids) >= 16, m.name  # one per boundary edge of the hole
        distance = np.array([np.hypot(*(x[t] - (cx, cy))) for t in hole.tolist()])
        np.testing.assert_allclose(distance, r, atol=1e-9, rtol=0, err_msg=m.name)


def test_boundary_motions_move_only_the_hole(meshes):
    by_name = _by_name(meshes)
    for name, (base, kind, value) in corpus.MOTIONS.items():
        m = by_name[name]
        clean, moved = _read(by_name[base].path), _read(m.path)
        hole = clean["hole"]
        np.testing.assert_array_equal(hole, moved["hole"])
        centre = np.array(m.meta["motion"][1])
        expected = corpus.moved_hole(np.array([clean["x"][t] for t in hole.tolist()]), kind,
                                     value, centre)
        actual = np.array([moved["x"][t] for t in hole.tolist()])
        np.testing.assert_allclose(actual, expected, atol=1e-12, rtol=0, err_msg=name)
        others = [t for t in clean["x"] if t not in set(hole.tolist())]
        np.testing.assert_array_equal([clean["x"][t] for t in others],
                                      [moved["x"][t] for t in others])
        if kind == "rotate":  # the nodes stay on the (rotated) ellipse about the same centre
            a, b = corpus.ELLIPSE["axes"]
            angle = np.radians(value)
            local = (actual - centre) @ np.array([[np.cos(angle), -np.sin(angle)],
                                                  [np.sin(angle), np.cos(angle)]])
            np.testing.assert_allclose((local[:, 0] / a) ** 2 + (local[:, 1] / b) ** 2, 1.0,
                                       atol=1e-9)


@pytest.mark.serial
def test_degenerate_l_has_one_straight_corner(meshes):
    m = _by_name(meshes)["l-tfi"]
    X, orientation = _quality(m.path)
    angles = corner_angles(X)
    straight = np.flatnonzero(np.isclose(angles, 180.0, atol=1e-9).any(axis=1))
    assert len(straight) == 1
    assert scaled_jacobians(X, orientation)[straight[0]] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.serial
def test_u_shape_has_poor_inner_corners(meshes):
    m = _by_name(meshes)["u-tfi"]
    X, orientation = _quality(m.path)
    sj = scaled_jacobians(X, orientation)
    assert 0.25 <= sj.min() <= 0.35
    # The two worst cells touch the inner corners (-1, 0) and (1, 0).
    centres = cell_centres(X, np.argsort(sj)[:2])
    assert sorted(np.sign(centres[:, 0])) == [-1.0, 1.0]
    assert np.all(np.hypot(np.abs(centres[:, 0]) - 1.0, centres[:, 1]) < 0.2)


def test_folds_are_deterministic(tmp_path, meshes):
    (tmp_path / "again").mkdir()
    again = corpus.build("t11-quads", tmp_path / "again", folded=True, comm=MPI.COMM_SELF)
    first = _by_name(meshes)["t11-quads-folded"]
    assert first.moved == again.moved and first.inverted == again.inverted
    x, y = _read(first.path)["x"], _read(again.path)["x"]
    assert x.keys() == y.keys()
    np.testing.assert_array_equal([x[t] for t in x], [y[t] for t in x])


def test_unknown_case_is_refused(tmp_path):
    with pytest.raises(KeyError, match="unknown corpus case"):
        corpus.build("no-such-case", tmp_path, comm=MPI.COMM_SELF)
