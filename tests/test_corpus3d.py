"""The 3D gmsh corpus (``ufl_smooth.corpus3d``) and the contract on it.

Extruded and recombined hexahedra of a plate with holes, tetrahedra of a boolean solid with a
size field, order-2 tetrahedra with gmsh's curved nodes (gmsh's own mesh invalid), each clean
and folded: folded (or gmsh-invalid) inputs come out valid, clean ones valid and no worse
(NSF, worst shape, min dihedral angle), the boundary nodes fixed to 1e-12.
"""

import pathlib

import numpy as np
import pytest
from helpers import smooth_msh
from mpi4py import MPI

from ufl_smooth import corpus3d
from ufl_smooth.contract import shortfalls
from ufl_smooth.coordinates import boundary_dofs, coordinate_function
from ufl_smooth.io import gmsh_session, read_msh
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import count_inverted, inverted_cells, jacobian_determinants
from ufl_smooth.smooth import NSF_STAGE

SMOOTHED = ["extruded-holes", "boolean-solid", "sphere-hole-p2"]
PARALLEL = {"boolean-solid", "sphere-hole-p2"}  # also under mpiexec -n 2


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    """Every case at the small sizes, clean and folded, built once (rank 0 writes)."""
    name = str(tmp_path_factory.mktemp("corpus3d")) if MPI.COMM_WORLD.rank == 0 else None
    built = corpus3d.build_all(pathlib.Path(MPI.COMM_WORLD.bcast(name)), small=True)
    return {r.name: r for r in built}


def _measure(path, comm=MPI.COMM_WORLD):
    mesh = read_msh(path, comm).mesh
    X = coordinate_function(mesh)
    return mesh, X, mesh_orientation(X)


@pytest.mark.mpi
def test_every_case_builds_as_described(records):
    expected = {*corpus3d.CASES, *(f"{n}-folded" for n in corpus3d.CASES
                                   if n not in corpus3d.UNFOLDABLE)}
    assert set(records) == expected
    kinds = {n: (r.cell_types, r.order) for n, r in records.items()}
    assert kinds["extruded-holes"] == (("hexahedron",), 1)
    assert kinds["boolean-solid"] == (("tetrahedron",), 1)
    assert kinds["sphere-hole-p2"] == kinds["shell-p2"] == (("tetrahedron",), 2)
    for name, record in records.items():
        mesh, X, orientation = _measure(record.path)
        assert mesh.topology.index_map(3).size_global == record.cells, name
        assert count_inverted(X, orientation) == record.inverted, name
        clean_invalid = name in corpus3d.INVALID_FROM_GMSH
        assert (record.inverted > 0) == (record.folded or clean_invalid), name


@pytest.mark.serial
def test_folds_move_interior_nodes_only(records):
    """3-5 vertices folded (order 2: with the mid-edge nodes of their edges); the boundary,
    curved nodes included, untouched."""
    for name, record in records.items():
        if not record.folded:
            continue
        clean = records[name.removesuffix("-folded")]
        with gmsh_session() as gmsh:
            gmsh.open(str(clean.path))
            boundary = set(corpus3d.boundary_node_tags(gmsh).tolist())
            tags, x, _ = gmsh.model.mesh.getNodes()
        with gmsh_session() as gmsh:
            gmsh.open(str(record.path))
            tags_f, x_f, _ = gmsh.model.mesh.getNodes()
        assert np.array_equal(tags, tags_f), name
        moved = set(tags[np.any(x.reshape(-1, 3) != x_f.reshape(-1, 3), axis=1)].tolist())
        assert moved == set(record.moved) and not moved & boundary, name
        assert 3 <= len(moved) if record.order == 1 else len(moved) > 4, name
        assert record.order == 2 or len(moved) <= 5, name


@pytest.mark.mpi
def test_physical_groups_cover_the_boundary(records):
    """A volume group ``domain`` holds every cell; the surface groups hold every boundary node."""
    if MPI.COMM_WORLD.rank != 0:
        return
    for name, record in records.items():
        with gmsh_session() as gmsh:
            gmsh.open(str(record.path))
            groups = {gmsh.model.getPhysicalName(d, t): (d, t)
                      for d, t in gmsh.model.getPhysicalGroups()}
            assert groups["domain"] == (3, 1), name
            on_surfaces = set()
            for d, t in groups.values():
                if d == 2:
                    on_surfaces |= set(gmsh.model.mesh.getNodesForPhysicalGroup(d, t)[0].tolist())
            assert set(corpus3d.boundary_node_tags(gmsh).tolist()) <= on_surfaces, name


def _smooth(record):
    result, before, orientation = smooth_msh(record.path)
    # valid at nodes and quadrature points, counted by the input's orientation
    assert count_inverted(result.coordinates, orientation) == 0
    return result, before


def _params(folded: bool):
    names = [n for n in SMOOTHED if not (folded and n in corpus3d.UNFOLDABLE)]
    return [pytest.param(n, marks=pytest.mark.mpi) if n in PARALLEL else n for n in names]


@pytest.mark.parametrize("name", _params(False))
def test_clean_mesh_comes_out_valid_and_no_worse(records, name):
    result, before = _smooth(records[name])
    assert result.converged, result.shortfalls
    assert result.inverted_cells_after == 0
    if name in corpus3d.INVALID_FROM_GMSH:  # gmsh's own curved cells are invalid: made valid
        assert before.inverted_cells > 0
        return
    assert before.inverted_cells == 0
    assert not shortfalls(type(before)(**result.quality_after), before)


@pytest.mark.parametrize("name", _params(True))
def test_folded_mesh_comes_out_valid(records, name):
    result, before = _smooth(records[f"{name}-folded"])
    assert before.inverted_cells > 0
    assert result.converged and result.inverted_cells_after == 0, result.shortfalls


@pytest.mark.serial
def test_shell_cells_gmsh_inverts_cannot_be_mended_with_the_boundary_fixed(records):
    """shell-p2: each of gmsh's invalid cells has det J <= 0 at a point whose det J depends on
    fixed (boundary) nodes only: moving every free node leaves it there, so no smoother that
    keeps the boundary can make this input valid (the contract's failure case)."""
    mesh, X, orientation = _measure(records["shell-p2"].path, MPI.COMM_SELF)
    bad = inverted_cells(X, orientation)
    assert len(bad) == records["shell-p2"].inverted > 0
    det = jacobian_determinants(X)[bad] * orientation[bad, None]
    free = np.setdiff1d(np.arange(len(X.x.array)), boundary_dofs(X))
    rng = np.random.default_rng(0)
    for _ in range(3):
        X.x.array[free] += rng.uniform(-0.05, 0.05, len(free))
        again = jacobian_determinants(X)[bad] * orientation[bad, None]
        stuck = np.isclose(again, det, rtol=1e-12, atol=0) & (det <= 0)
        assert np.all(np.any(stuck, axis=1))


@pytest.mark.mpi
def test_gallery_writes_the_3d_corpus_with_its_groups(tmp_path_factory):
    """``ufl-smooth gallery boolean-solid-folded -o FILE.msh``: gmsh's own file, folded, read
    with its volume and surface groups as tags (.xdmf output: tests/test_tags.py)."""
    from ufl_smooth.cli import main
    from ufl_smooth.io import read_mesh

    comm = MPI.COMM_WORLD
    folder = pathlib.Path(comm.bcast(str(tmp_path_factory.mktemp("gallery3d"))
                                     if comm.rank == 0 else None))
    out = folder / "solid.msh"
    assert main(["gallery", "boolean-solid-folded", "-o", str(out)]) == 0
    comm.barrier()
    source = read_mesh(out)
    assert source.mesh.topology.dim == 3 and source.cell_tags.dim == 3
    values = comm.allgather(set(source.facet_tags.values.tolist()))
    assert set().union(*values) == {10, 11, 12}  # bore, cavity, outer
    X = coordinate_function(source.mesh)
    assert count_inverted(X, mesh_orientation(X)) > 0
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]  # no temporary left
    assert main(["gallery", "boolean-solid", "--n", "4", "-o", str(folder / "x.msh")]) == 1
    assert not (folder / "x.msh").exists()
    assert main(["gallery", "boolean-solid", "-o", str(folder / "solid.xdmf")]) == 0
    again = read_mesh(folder / "solid.xdmf")
    assert again.cell_tags.dim == 3 and again.facet_tags.dim == 2
    total = comm.allreduce(np.sum(again.facet_tags.indices
                                  < again.mesh.topology.index_map(2).size_local))
    assert total == comm.allreduce(np.sum(source.facet_tags.indices
                                          < source.mesh.topology.index_map(2).size_local))


@pytest.mark.serial
def test_extruded_plate_default_size_holds_the_contract(tmp_path):
    """The extruded plate at the builder's size (1,664 hexahedra): every exponent of the polish
    raises its NSF (221.34 -> 222.91; the worst cell is a boundary cell and cannot move), and
    the stage that minimises Eq. 45 itself (``ufl_smooth.winslow``) lowers it: a success, not
    the input returned."""
    record = corpus3d.build("extruded-holes", tmp_path, comm=MPI.COMM_SELF)
    assert record.cells == 1664
    result, before = _smooth(record)
    assert result.converged, result.shortfalls
    after = type(before)(**result.quality_after)
    assert not shortfalls(after, before)
    assert after.nsf < before.nsf * (1 - 1e-3)
    assert [s["stage"] for s in result.stages][-1] == NSF_STAGE
