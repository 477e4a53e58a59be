"""Random gmsh domains (``ufl_smooth.random_domains``) that found faults, and the faults' fixes.

Each seed below is a mesh nobody designed: a random star-shaped outline, holes, gmsh's
choice of cells. ``benchmarks/bench_random_domains.py`` runs many seeds.
"""

import pathlib
import warnings

import numpy as np
import pytest
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import corpus, random_domains
from ufl_smooth.cli import main
from ufl_smooth.contract import MeshQuality, improved
from ufl_smooth.coordinates import boundary_condition, coordinate_function, held_nodes
from ufl_smooth.io import read_mesh
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import held_inversions, inverted_cells
from ufl_smooth.smooth import HELD_INVERSIONS


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    name = str(tmp_path_factory.mktemp("random")) if MPI.COMM_WORLD.rank == 0 else None
    return pathlib.Path(MPI.COMM_WORLD.bcast(name))


def _mesh(seed: int, folder):
    return read_mesh(random_domains.build(seed, folder).path).mesh


def _figures(result) -> tuple[MeshQuality, MeshQuality]:
    """The contract's figures of a run's input and result."""
    return MeshQuality(**result.quality_before), MeshQuality(**result.quality_after)


def test_a_seed_gives_one_mesh(folder):
    """The same seed twice: the same file; the record says what was drawn."""
    records = []
    for name in ("a", "b"):
        (folder / name).mkdir()
        records.append(random_domains.build(8, folder / name))
    first, second = records
    assert first.path.read_bytes() == second.path.read_bytes()
    assert first.meta["cells"] == "quadrilaterals" and first.order == 2 and first.folded


@pytest.mark.mpi
def test_folded_q2_quadrilaterals_are_polished_by_cg_and_gamg(folder):
    """Random domain 8: folded Q2 quadrilaterals of 26,178 unknowns, above the threshold of
    CG + GAMG. With 10 Lanczos (CG) steps for GAMG's smoothers' eigenvalue estimates, the
    polish's first Hessian (indefinite at p = 1) broke LAPACK's tridiagonal solver (PETSc
    error 77, a traceback to the user); with 20 GMRES steps the run keeps the contract."""
    result = ufl_smooth.smooth(_mesh(8, folder))
    polish = next(s for s in result.stages if s["stage"].startswith("polish"))
    assert result.converged and result.inverted_cells_before == 4
    assert result.quality_after["inverted_cells"] == 0 and polish["iterations"] > 0
    assert result.quality_after["worst_shape"] > 0.6


@pytest.mark.mpi
def test_a_rejected_smoothing_does_not_end_at_the_input(folder):
    """Random domain 0 (recombined quadrilaterals round a hole; the worst cell, 0.042, sits on
    the boundary): both polishes from the paper's result raise the smallest angle but the
    NSF too, so the contract rejects them, and the polish from the input finds no iterate
    better than the input. That is not a fixed point but a rejected smoothing: the steps
    back start from the rejected polish, and a placement better than the input is found
    (until session 25 the input itself was returned as a success)."""
    mesh = _mesh(0, folder)
    x_input = mesh.geometry.x.copy()
    result = ufl_smooth.smooth(mesh)
    before, after = _figures(result)
    stages = [s["stage"] for s in result.stages]
    assert result.converged and improved(after, before)
    assert after.nsf < before.nsf and after.min_angle_deg > before.min_angle_deg
    assert MPI.COMM_WORLD.allreduce(not np.allclose(result.mesh.geometry.x, x_input),
                                    op=MPI.LOR)
    assert stages.index("polish from the input") < len(stages) - 1


@pytest.mark.mpi
def test_a_corner_the_boundary_holds_inverted_is_reported_at_once(folder):
    """Random domain 25: gmsh's own Q2 quadrilaterals have a curved boundary edge bent back
    over its cell's corner. det J at a vertex depends on the nodes of the cell's two edges
    from it alone (here: a Q2 edge's derivative at t = 0 is -3 v + 4 m - w), and all of them
    are held, so no untangling can succeed (it ran 100 eps solves, 65 s, before). The run
    says so at once."""
    mesh = _mesh(25, folder)
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    held = held_nodes(X, [boundary_condition(X)])
    fixed = held_inversions(X, held, orientation)
    assert MPI.COMM_WORLD.allreduce(len(fixed)) == 1
    assert set(fixed) <= set(inverted_cells(X, orientation))
    x = X.x.array.reshape(-1, 2)
    for c in fixed:  # an independent check: the tangents of corner 0's edges, from the nodes
        # Q2 dofs: vertices 0-3, then the edges (0, 1), (0, 2), (1, 3), (2, 3)
        v, a, b, m_a, m_b = x[X.function_space.dofmap.list[c][[0, 1, 2, 4, 5]]]
        (ta, tb) = -3 * v + 4 * m_a - a, -3 * v + 4 * m_b - b
        assert (ta[0] * tb[1] - ta[1] * tb[0]) * orientation[c] <= 0
        assert held[X.function_space.dofmap.list[c][[0, 1, 2, 4, 5]]].all()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = ufl_smooth.smooth(mesh)
    assert not result.converged and result.iterations == 0
    assert [s["stage"] for s in result.stages] == ["untangle"]
    assert any(HELD_INVERSIONS in str(w.message) for w in caught)
    out = folder / f"out25-{MPI.COMM_WORLD.size}.msh"
    assert main([str(folder / "random-25-folded.msh"), "-o", str(out), "-q"]) == 2
    assert not out.exists()


@pytest.mark.mpi
def test_a_fold_of_interior_nodes_is_not_held(folder):
    """The corpus's folds move interior nodes only: no inverted corner is held there."""
    X = coordinate_function(_mesh(8, folder))
    orientation = mesh_orientation(X)
    held = held_nodes(X, [boundary_condition(X)])
    assert MPI.COMM_WORLD.allreduce(len(inverted_cells(X, orientation))) == 4
    assert MPI.COMM_WORLD.allreduce(len(held_inversions(X, held, orientation))) == 0


@pytest.mark.mpi
def test_cells_put_back_leave_no_curved_cell_inverted(folder):
    """Random domain 81 (clean mixed P2 cells): the polish lowers the smallest angle (44.87 ->
    42.13 degrees), so the repair puts back the nodes of the cells below the input's figures.
    That left 6 curved cells at the seam inverted inside while their corners' shapes and
    angles looked fine, so no polish followed and the input was returned (no placement
    better than it). Inverted cells count as worse (``lift.worse_cells``): more nodes go
    back, the polish with them held follows, and the result is better than the input."""
    result = ufl_smooth.smooth(_mesh(81, folder))
    before, after = _figures(result)
    repair = next(s for s in result.stages if s["stage"] == "put back the cells made worse")
    assert result.converged and improved(after, before) and after.nsf < before.nsf
    assert repair["converged"] and repair["iterations"] > 0 and repair["inverted_cells"] == 0


@pytest.mark.mpi
def test_a_held_worst_cell_does_not_skip_the_polish_of_the_input(folder):
    """Random domain 123 (clean P2 triangles): the paper's stage folds and is not kept, and
    the boundary holds the worst cell and the smallest angle. Skipping the polish there
    (``smooth.WORST_HELD``) handed back the input as a success; where no stage moved the
    input, the polish runs and lowers the NSF, the held figures kept."""
    result = ufl_smooth.smooth(_mesh(123, folder))
    before, after = _figures(result)
    polish = next(s for s in result.stages if s["stage"] == "polish from the result")
    assert "skipped" not in polish and polish["iterations"] > 0
    assert result.converged and improved(after, before) and after.nsf < before.nsf


@pytest.mark.mpi
def test_a_polish_that_ends_at_its_start_is_not_a_fixed_point(folder):
    """Random domain 161 (clean recombined quadrilaterals, two surfaces): the paper's stage
    folds and is not kept; the boundary holds the worst cell, so the polish from the input
    stops after p = 1 and 2, and no iterate is better than its start at p = 16. That start is
    not a fixed point: the NSF minimised from the input is lower, the held figures kept
    (until session 26 the input itself was returned as a success)."""
    mesh = _mesh(161, folder)
    x_input = mesh.geometry.x.copy()
    result = ufl_smooth.smooth(mesh)
    before, after = _figures(result)
    stages = {s["stage"]: s for s in result.stages}
    assert not stages["paper"]["kept"]
    assert stages["polish from the result"]["nsf"] == before.nsf
    assert stages["minimise the NSF from the input"]["kept"]
    assert result.converged and improved(after, before) and after.nsf < before.nsf
    assert after.worst_shape >= before.worst_shape
    assert after.min_angle_deg >= before.min_angle_deg
    assert MPI.COMM_WORLD.allreduce(not np.allclose(result.mesh.geometry.x, x_input),
                                    op=MPI.LOR)


def _bend_a_corner_edge(path: pathlib.Path, out: pathlib.Path) -> None:
    """Write ``path`` to ``out`` with one cell's held corner inverted (gmsh, order 2).

    The cell has two boundary edges from one vertex v; the mid node of one, (v, w), moves to
    1.5 v - 0.5 w, which reverses that edge's tangent at v (-3 v + 4 m - w = 3 (v - w)).
    """
    import gmsh

    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.open(str(path))
        _, _, boundary = gmsh.model.mesh.getElements(1)
        lines = {frozenset(line[:2]): line for line in np.reshape(boundary[0], (-1, 3))}
        types, _, nodes = gmsh.model.mesh.getElements(2)
        for kind, cells in zip(types, nodes, strict=True):
            corners, size = {9: (3, 6), 10: (4, 9)}[kind]
            for cell in np.reshape(cells, (-1, size))[:, :corners]:
                held = [e for i in range(corners)
                        if (e := frozenset((cell[i], cell[(i + 1) % corners]))) in lines]
                pairs = [(a, b) for a in held for b in held if a != b and a & b]
                if pairs:
                    a, b = pairs[0]
                    (v,), line = a & b, lines[a]
                    w = line[1] if line[0] == v else line[0]
                    x_v, x_w = (np.array(gmsh.model.mesh.getNode(int(t))[0]) for t in (v, w))
                    gmsh.model.mesh.setNode(int(line[2]), list(1.5 * x_v - 0.5 * x_w), [])
                    gmsh.write(str(out))
                    return
        raise AssertionError("no cell with two boundary edges")
    finally:
        gmsh.finalize()


@pytest.mark.mpi
def test_a_held_inverted_corner_of_a_mixed_mesh_is_reported_at_once(folder):
    """Random domain 85 (clean mixed P2) with one corner cell's boundary edge bent back over
    its corner: that corner's det J depends on held nodes alone. The untangling of the
    mixed mesh ran 582 steps (51 s) before and failed with 2 cells inverted and no reason;
    the held inversion is now found per part and said at once."""
    comm = MPI.COMM_WORLD
    path = random_domains.build(85, folder).path
    out = folder / f"random-85-bent-{comm.size}.msh"
    corpus._on_rank0(comm, _bend_a_corner_edge, path, out)
    mesh = read_mesh(out).mesh
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = ufl_smooth.smooth(mesh)
    assert not result.converged and result.inverted_cells_before == 1
    assert [s["stage"] for s in result.stages] == ["untangle"]
    assert any("1 cell, at " in str(w.message) and HELD_INVERSIONS in str(w.message)
               for w in caught)
    written = folder / f"out85-{comm.size}.msh"
    assert main([str(out), "-o", str(written), "-q"]) == 2
    assert not written.exists()
