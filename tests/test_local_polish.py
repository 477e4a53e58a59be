"""The local polish: a region's submesh polished with its boundary held, the rest untouched."""

import warnings

import dolfinx
import numpy as np
import pytest
from helpers import max_over_ranks, nodes_by_input_index
from mpi4py import MPI
from ufl_smooth.forms.shape_energy import polish_energy

import ufl_smooth
from ufl_smooth import gallery, local_polish
from ufl_smooth.contract import QualityMeter, shortfalls
from ufl_smooth.coordinates import boundary_condition, coordinate_function, mesh_with_coordinates
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import count_inverted, worst_shapes
from ufl_smooth.untangle import improve

CASES = [("quadrilateral", 1), ("quadrilateral", 2), ("triangle", 1), ("triangle", 2)]
OPTIONS = {"p": 16.0, "rtol": 1e-3, "watch_worst": True}


def perturbed(cell: str, order: int, comm=MPI.COMM_WORLD):
    mesh = gallery.perturbed_square(13, cell, amplitude=0.3, order=order, comm=comm)
    X = coordinate_function(mesh)
    return X, mesh_orientation(X)


def worst(X, orientation) -> float:
    return X.function_space.mesh.comm.allreduce(
        worst_shapes(X, orientation).min(initial=np.inf), op=MPI.MIN)


def poor_cells(X, orientation, rings: int = 1) -> np.ndarray:
    """The cells below the mean of the worst shape and 1, and a ring."""
    return local_polish.poor_region(X, orientation, 0.5 * (1 + worst(X, orientation)), rings)


def energy(X, orientation, p: float = 16.0) -> float:
    """sum of w^p over the whole mesh (the polish's energy, assembled here)."""
    mesh = X.function_space.mesh
    o = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, ("DG", 0)))
    o.x.array[:len(orientation)] = orientation
    o.x.scatter_forward()
    form = dolfinx.fem.form(polish_energy(X, o, dolfinx.fem.Constant(mesh, p),
                                          mesh.basix_cell().name, mesh.geometry.cmaps[0].degree))
    return mesh.comm.allreduce(dolfinx.fem.assemble_scalar(form), op=MPI.SUM)


def interior(X, orientation, cells) -> np.ndarray:
    """Which local entries of X are the region's and not on its boundary (on any rank)."""
    region = local_polish.Region(X, orientation, cells)
    marks = dolfinx.fem.Function(X.function_space)
    marks.x.array[region.parent_dofs[~region.held([boundary_condition(X)])]] = 1.0
    marks.x.scatter_reverse(dolfinx.la.InsertMode.add)
    marks.x.scatter_forward()
    return marks.x.array > 0


@pytest.mark.mpi
@pytest.mark.parametrize(("cell", "order"), CASES)
def test_a_sub_cell_has_its_parent_cells_nodes(cell, order):
    """X_sub filled through parent_dofs is the submesh's own coordinate field, exactly."""
    X, orientation = perturbed(cell, order)
    region = local_polish.Region(X, orientation, poor_cells(X, orientation))
    own = coordinate_function(region.submesh)
    assert max_over_ranks(np.abs(region.X_sub.x.array - own.x.array).max(initial=0.0)) == 0.0
    assert max_over_ranks(np.abs(worst_shapes(region.X_sub, region.orientation)).min(
        initial=1.0)) > 0.0  # the mapped orientation makes every sub cell positive


@pytest.mark.mpi
@pytest.mark.parametrize(("cell", "order"), CASES)
def test_only_the_regions_interior_moves_and_the_energy_falls(cell, order):
    """Nodes outside the region and on its boundary keep their positions exactly; the polish
    lowers the whole mesh's sum of w^p and inverts nothing."""
    X, orientation = perturbed(cell, order)
    cells = poor_cells(X, orientation)
    x0, energy0 = X.x.array.copy(), energy(X, orientation)
    inside = interior(X, orientation, cells)
    record = local_polish.polish_region(improve, X, [boundary_condition(X)], orientation,
                                        cells, **OPTIONS)
    assert record.region_cells > 0
    assert np.array_equal(X.x.array[~inside], x0[~inside])
    moved = np.abs(X.x.array[inside] - x0[inside]).max(initial=0.0)
    assert max_over_ranks(moved) > 1e-3
    assert count_inverted(X, orientation) == 0
    assert energy(X, orientation) < energy0


@pytest.mark.mpi
@pytest.mark.parametrize(("cell", "order"), CASES)
def test_the_whole_mesh_as_region_is_the_global_polish(cell, order):
    """The region of all cells gives the global polish's nodes, to round-off."""
    X, orientation = perturbed(cell, order)
    mesh = X.function_space.mesh
    everything = np.arange(mesh.topology.index_map(2).size_local
                           + mesh.topology.index_map(2).num_ghosts, dtype=np.int32)
    Y = coordinate_function(mesh)
    local = local_polish.polish_region(improve, X, [boundary_condition(X)], orientation,
                                       everything, **OPTIONS)
    whole = improve(Y, [boundary_condition(Y)], orientation, **OPTIONS)
    assert local.iterations == whole.iterations
    assert max_over_ranks(np.abs(X.x.array - Y.x.array).max(initial=0.0)) <= 1e-10


@pytest.mark.mpi
@pytest.mark.parametrize(("cell", "order"), CASES)
def test_serial_equals_parallel(cell, order):
    """The local polish on all ranks gives the nodes of a run on one rank, to 1e-10."""
    results = []
    for comm in (MPI.COMM_WORLD, MPI.COMM_SELF):
        X, orientation = perturbed(cell, order, comm)
        local_polish.polish_region(improve, X, [boundary_condition(X)], orientation,
                                   poor_cells(X, orientation), **OPTIONS,
                                   petsc_options_prefix=f"lp{comm.size}_{MPI.COMM_WORLD.rank}_")
        results.append(mesh_with_coordinates(X))
    world, alone = results
    x_alone = alone.geometry.x[:, :2][np.argsort(alone.geometry.input_global_indices)]
    assert np.abs(nodes_by_input_index(world) - x_alone).max() <= 1e-10


@pytest.mark.mpi
@pytest.mark.parametrize(("cell", "order"), CASES)
def test_the_robust_default_with_the_local_polish_keeps_the_contract(cell, order, monkeypatch):
    """With ``polish="local"``, ``smooth`` is valid and no worse, and polishes a region."""
    monkeypatch.setattr(local_polish, "MOST_OF_THE_MESH", 1.0)
    monkeypatch.setattr(local_polish, "RINGS", 1)
    mesh = (gallery.half_annulus(21, 9, order=order) if cell == "quadrilateral"
            else gallery.random_delaunay(500, order=order))  # not ideal after the paper's
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    before = QualityMeter(X, orientation)()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        result = ufl_smooth.smooth(mesh, polish="local")
    after = QualityMeter(result.coordinates, orientation)()
    assert after.inverted_cells == 0 and not shortfalls(after, before)
    polish = [s for s in result.stages if s["stage"] == "polish from the result"]
    assert polish and 0 < polish[0]["region_cells"] < mesh.topology.index_map(2).size_global


@pytest.mark.mpi
def test_the_global_polish_unless_asked_and_where_the_region_is_most_of_the_mesh(monkeypatch):
    """``local=False``, or a region of most of the mesh, or none (ideal cells): global."""
    X, orientation = perturbed("quadrilateral", 1)
    calls = []

    def fake_polish(X_, bcs, orientation_, **options):
        calls.append(X_)
        return improve(X_, bcs, orientation_, **options)

    bcs = [boundary_condition(X)]
    # the unit square's polish makes every cell of X ideal (the boxes keep side ratios)
    local_polish.polish(fake_polish, X, bcs, orientation, local=False, target="ideal",
                        **OPTIONS)
    monkeypatch.setattr(local_polish, "MOST_OF_THE_MESH", 1.0)
    local_polish.polish(fake_polish, X, bcs, orientation, **OPTIONS)  # X is ideal now
    Y, orientation = perturbed("quadrilateral", 1)
    local_polish.polish(fake_polish, Y, [boundary_condition(Y)], orientation, **OPTIONS)
    monkeypatch.setattr(local_polish, "MOST_OF_THE_MESH", 0.0)
    local_polish.polish(fake_polish, Y, [boundary_condition(Y)], orientation, **OPTIONS)
    assert calls[0] is X and calls[1] is X and calls[2] is not Y and calls[3] is Y


def test_an_unknown_polish_is_refused():
    with pytest.raises(ValueError, match="unknown polish"):
        ufl_smooth.smooth(gallery.uniform_square(3), polish="nowhere")


@pytest.mark.mpi
def test_a_rank_without_region_cells_takes_part():
    """A region of rank 0's poor cells only: no rank hangs, only its interior moves."""
    X, orientation = perturbed("triangle", 2)
    cells = poor_cells(X, orientation)
    owned = X.function_space.mesh.topology.index_map(2).size_local
    cells = cells[cells < owned] if MPI.COMM_WORLD.rank == 0 else cells[:0]  # no ghost cells
    x0, inside = X.x.array.copy(), interior(X, orientation, cells)
    record = local_polish.polish_region(improve, X, [boundary_condition(X)], orientation,
                                        cells, **OPTIONS)
    assert record.region_cells > 0 and count_inverted(X, orientation) == 0
    assert np.array_equal(X.x.array[~inside], x0[~inside])
