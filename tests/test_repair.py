"""The contract's repair: put back the cells a polish made worse, keep the gain elsewhere."""

import sys
import warnings

import dolfinx
import numpy as np
import pytest
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.contract import QualityMeter
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.orientation import mesh_orientation

smooth_module = sys.modules["ufl_smooth.smooth"]


@pytest.mark.mpi
def test_put_back_restores_exactly_the_cells_made_worse():
    """One interior node of a uniform grid moved: its four cells are worse, all else is not."""
    mesh = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 8, 8,
                                           dolfinx.mesh.CellType.quadrilateral)
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    x_input = X.x.array.copy()
    before = QualityMeter(X, orientation)()
    xy = X.x.array.reshape(-1, 2)
    moved = np.flatnonzero(np.all(np.isclose(xy, 0.5), axis=1))
    xy[moved] += [0.03, 0.01]
    owned = X.function_space.dofmap.index_map.size_local
    back = smooth_module.put_back_worse_cells(X, x_input, orientation, before)
    assert np.array_equal(X.x.array, x_input)
    # the moved node and its 8 neighbours: the nodes of its 4 cells
    assert MPI.COMM_WORLD.allreduce(int(np.count_nonzero(back[:owned])), op=MPI.SUM) == 9


@pytest.mark.mpi
def test_repair_keeps_the_polish_where_it_did_not_make_cells_worse(monkeypatch):
    """The engine grid: the polish against the unit square takes a 45-degree corner cell to
    44.99 degrees (against the default boxes it does not: see below).

    Backing off along the line to the input then finds only t = 2^-19 (the input, nearly);
    putting back the cells made worse and polishing the rest keeps a lower NSF. (The lift,
    which takes these cells first on a 2D mesh of degree 1, is off: the repair is what the
    other meshes get.)
    """
    monkeypatch.setattr(sys.modules["ufl_smooth.untangle"], "POLISH_TARGET", "ideal")
    monkeypatch.setattr(smooth_module, "liftable", lambda *figures: False)
    mesh = gallery.engine(14)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ufl_smooth.SmoothingWarning)
        result = ufl_smooth.smooth(mesh)
    stages = {s["stage"]: s for s in result.stages}
    repair = stages["put back the cells made worse"]
    assert repair["converged"] and repair["nodes_put_back"] > 0
    before, after = result.quality_before, result.quality_after
    assert after["inverted_cells"] == 0
    assert after["worst_shape"] >= before["worst_shape"] * (1 - 1e-12)
    assert after["min_angle_deg"] >= before["min_angle_deg"] * (1 - 1e-12)
    assert after["nsf"] < 0.998 * before["nsf"]
