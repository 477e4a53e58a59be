"""The lift of the cells a polish left below the input's worst: one node at a time."""

import warnings

import numpy as np
import pytest
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.contract import QualityMeter, shortfalls
from ufl_smooth.coordinates import boundary_dofs, coordinate_function
from ufl_smooth.lift import MAX_WORSE_CELLS, lift, worse_cells
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import planar_corner_angles, planar_shapes


def _grid_with_a_node_moved(comm, cell_type):
    """A uniform 8 x 8 grid, its input figures, and the grid with the node at (0.5, 0.5) moved."""
    mesh = gallery.uniform_square(9, cell_type, comm=comm)
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    before = QualityMeter(X, orientation)()
    xy = X.x.array.reshape(-1, 2)
    centre = np.all(np.isclose(xy, 0.5), axis=1)
    xy[centre] += [0.03, 0.01]
    held = np.zeros(len(xy), dtype=bool)
    held[boundary_dofs(X) // 2] = True
    return X, orientation, before, held, centre


@pytest.mark.mpi
@pytest.mark.parametrize("cell_type", ["quadrilateral", "triangle"])
def test_the_lift_puts_a_moved_node_back_and_moves_no_other(cell_type):
    """The uniform grid is where the moved node's cells are best (their worst is the input's),
    so the lift takes the node back to it, to the compass's last step, and moves nothing else.
    On 2 ranks the node's cells are split between them: the same place is found."""
    X, orientation, before, held, centre = _grid_with_a_node_moved(MPI.COMM_WORLD, cell_type)
    x_moved = X.x.array.copy()
    meter = QualityMeter(X, orientation)
    assert shortfalls(meter(), before)
    assert lift(X, orientation, before, held) == 1
    assert not shortfalls(meter(), before)
    xy, was = X.x.array.reshape(-1, 2), x_moved.reshape(-1, 2)
    assert np.array_equal(xy[~centre], was[~centre])
    assert np.allclose(xy[centre], 0.5, atol=1e-6)


@pytest.mark.mpi
def test_the_lift_leaves_a_spread_to_the_rest_of_the_chain():
    """Every interior node of a 30 x 30 grid displaced by 1e-4 of a cell: its cells are worse,
    more than the few the lift is for; it moves nothing (it took 22 s and still fell short)."""
    mesh = gallery.uniform_square(31, "quadrilateral")
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    before = QualityMeter(X, orientation)()
    held = np.zeros(len(X.x.array) // 2, dtype=bool)
    held[boundary_dofs(X) // 2] = True
    xy = X.x.array.reshape(-1, 2)
    xy[~held] += 1e-4 / 30 * np.sin(97 * xy[~held] + 31 * xy[~held, ::-1])  # ghosts alike
    x_displaced = X.x.array.copy()
    worse = MPI.COMM_WORLD.allreduce(int(worse_cells(X, orientation, before).sum()))
    assert worse > MAX_WORSE_CELLS
    assert lift(X, orientation, before, held) == 0
    assert np.array_equal(X.x.array, x_displaced)


def test_the_patch_figures_are_the_quality_modules():
    """The lift's figures of a few cells given their nodes equal quality's of the mesh."""
    from ufl_smooth.quality import corner_angles, worst_shapes

    for cell_type in ("quadrilateral", "triangle"):
        X, orientation, *_ = _grid_with_a_node_moved(MPI.COMM_SELF, cell_type)
        nodes = X.x.array.reshape(-1, 2)[X.function_space.dofmap.list]
        cell = X.function_space.mesh.basix_cell()
        assert np.allclose(planar_shapes(nodes, cell, orientation),
                           worst_shapes(X, orientation), rtol=0, atol=1e-14)
        assert np.allclose(planar_corner_angles(nodes, cell), corner_angles(X),
                           rtol=0, atol=1e-12)


@pytest.mark.mpi
def test_the_engine_keeps_its_polish_through_the_lift():
    """The engine grid: its polish from the paper's result leaves corner cells a hair below
    the input's 45 degrees; the lift moves a few nodes and the whole polish is kept (before
    the lift: the polish from the input ran, and at 1e5 cells it too fell short and the input
    came back)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", ufl_smooth.SmoothingWarning)
        result = ufl_smooth.smooth(gallery.engine(14))
    stages = {s["stage"]: s for s in result.stages}
    polish, lifted = stages["polish from the result"], stages["lift the cells made worse"]
    assert [s["stage"] for s in result.stages][-1] == "lift the cells made worse"
    assert lifted["converged"] and 0 < lifted["nodes_moved"] <= 10
    before, after = result.quality_before, result.quality_after
    assert polish["worst_shape"] < before["worst_shape"] * (1 - 1e-6)
    assert after["inverted_cells"] == 0
    assert after["worst_shape"] >= before["worst_shape"] * (1 - 1e-6)
    assert after["min_angle_deg"] >= before["min_angle_deg"] * (1 - 1e-6)
    # the polish's gain in NSF is kept (to 0.4 % of it: 2 nodes of 2,535 moved, measured)
    gain = before["nsf"] - polish["nsf"]
    assert 0 <= after["nsf"] - polish["nsf"] < 0.01 * gain


def test_a_polish_one_percent_short_is_liftable_three_percent_is_not():
    """``liftable`` takes the engine at 1e6 cells (its polish 1.1 % below the input's 45
    degrees, 4 cells: lifted) and not the bunched square with sliding walls (3 % below, where
    the polish from the input and the back-off do better)."""
    from ufl_smooth.contract import MeshQuality
    from ufl_smooth.lift import liftable

    X = coordinate_function(gallery.uniform_square(5, "quadrilateral", comm=MPI.COMM_SELF))
    before = MeshQuality(0, 100.0, 0.70711, 45.0)
    engine = MeshQuality(0, 92.0, 0.7011, 44.52)
    bunched = MeshQuality(0, 92.0, 0.97 * 0.70711, 0.97 * 45.0)
    assert liftable(X, engine, before)
    assert not liftable(X, bunched, before)
    assert not liftable(X, MeshQuality(1, 92.0, 0.7011, 44.52), before)  # inverted
    assert not liftable(X, MeshQuality(0, 101.0, 0.7011, 44.52), before)  # NSF higher
