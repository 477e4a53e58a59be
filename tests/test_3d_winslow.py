"""Eq. 45 minimised as a cell energy (``ufl_smooth.winslow``), the 3D robust default's stage.

The uniform hexahedral grid is its fixed point; the Hessian is exact (Taylor test) and Newton
converges quadratically; on perturbed cubes it lowers the contract's NSF, keeps every cell
valid and the boundary fixed, and gives the same mesh on 1 and 2 ranks.
"""

import sys

import numpy as np
import pytest
from helpers import interior_perturbation, max_over_ranks, remainder_orders
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.contract import QualityMeter
from ufl_smooth.coordinates import boundary_condition, boundary_dofs, coordinate_function
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import count_inverted
from ufl_smooth.winslow import minimise_nsf, nsf_energy

untangle = sys.modules["ufl_smooth.untangle"]
pytestmark = pytest.mark.mpi
AMPLITUDE = {"hexahedron": 0.2, "tetrahedron": 0.15}


def _start(cell: str, order: int = 1, comm=MPI.COMM_WORLD, amplitude=None):
    mesh = gallery.perturbed_cube(4, cell, AMPLITUDE[cell] if amplitude is None else amplitude,
                                  order=order, comm=comm)
    X = coordinate_function(mesh)
    return X, mesh_orientation(X)


@pytest.mark.parametrize("order", [1, 2])
def test_uniform_hexahedra_are_a_fixed_point(order):
    X, orientation = _start("hexahedron", order, amplitude=0.0)
    x0 = X.x.array.copy()
    record = minimise_nsf(X, [boundary_condition(X)], orientation)
    assert record.converged
    assert max_over_ranks(float(np.abs(X.x.array - x0).max())) <= 1e-12


@pytest.mark.parametrize(("cell", "order"), [("hexahedron", 1), ("tetrahedron", 1),
                                             ("hexahedron", 2)])
def test_taylor_hessian_of_eq45(cell, order):
    """|F(x + h dx) - F(x) - h H dx| = O(h^2): UFL's second derivative of Eq. 45 is exact."""
    X, orientation = _start(cell, order)
    bc = boundary_condition(X)
    system = untangle._MeshSystem(X, [bc], orientation)
    try:
        snes = system.start(*system.setup.derivatives([nsf_energy(X)]), "test_nsf_taylor_")
        x0 = X.x.petsc_vec.copy()
        dx = x0.duplicate()
        dx.array_w[:] = 0.02 * interior_perturbation(X, bc)[: len(dx.array_r)]
        orders = remainder_orders(snes, system.A, x0, dx)
        x0.destroy()
        dx.destroy()
    finally:
        system.destroy()
    assert np.all(orders >= 1.9), orders


def _newton_norms(X, orientation):
    """Residual norms of each Newton iterate of :func:`minimise_nsf` with LU."""
    norms = []
    monitor = untangle._Tracker.converged

    def record(self, snes, it, fnorms):
        norms.append(fnorms[2])
        return monitor(self, snes, it, fnorms)

    untangle._Tracker.converged = record
    try:
        result = minimise_nsf(X, [boundary_condition(X)], orientation, rtol=1e-13,
                              linear_solver="lu")
    finally:
        untangle._Tracker.converged = monitor
    return result, norms


@pytest.mark.parametrize("cell", ["hexahedron", "tetrahedron"])
def test_lowers_the_nsf_valid_boundary_fixed_quadratic(cell):
    X, orientation = _start(cell)
    x0 = X.x.array.copy()
    meter = QualityMeter(X, orientation)
    before = meter()
    result, norms = _newton_norms(X, orientation)
    after = meter()
    assert result.converged and result.inverted_cells == 0
    assert count_inverted(X, orientation) == 0
    assert after.nsf < before.nsf * (1 - 1e-3)
    assert np.all(np.diff(result.energy_history) <= 1e-14 * before.nsf)  # a descent
    dofs = boundary_dofs(X)
    assert max_over_ranks(float(np.abs(X.x.array[dofs] - x0[dofs]).max(initial=0.0))) <= 1e-12
    # quadratic convergence: the log of the norm doubles in the last steps above round-off
    # (where the energy stalls, the norm stays where it is)
    relative = np.array(norms) / norms[0]
    rising = np.flatnonzero(np.diff(relative) >= 0)
    end = int(rising[0]) if len(rising) else len(relative) - 1  # the last falling norm
    # pairs (k, k + 1) of Newton iterates below the first and above round-off
    steps = [k for k in range(1, end) if relative[k + 1] > 1e-13]
    assert len(steps) >= 2, relative
    for k in steps[-2:]:
        assert np.log(relative[k + 1]) / np.log(relative[k]) >= 1.8, relative


@pytest.mark.parametrize("cell", ["hexahedron", "tetrahedron"])
def test_serial_equals_parallel(cell):
    """The same minimiser on this communicator as on one rank alone (by input node index)."""
    result = []
    for comm in (MPI.COMM_SELF, MPI.COMM_WORLD):
        X, orientation = _start(cell, comm=comm)
        minimise_nsf(X, [boundary_condition(X)], orientation, linear_solver="lu")
        mesh = X.function_space.mesh
        owned = mesh.geometry.index_map().size_local
        # X's dofs are the geometry's nodes (coordinates.coordinate_function)
        x = np.zeros_like(mesh.geometry.x[:, :3])
        x[mesh.geometry.dofmaps[0]] = X.x.array.reshape(-1, 3)[X.function_space.dofmap.list]
        pairs = comm.allgather((mesh.geometry.input_global_indices[:owned], x[:owned]))
        size = sum(len(i) for i, _ in pairs)
        nodes = np.full((size, 3), np.nan)
        for indices, values in pairs:
            nodes[indices] = values
        result.append(nodes)
    assert np.abs(result[0] - result[1]).max() <= 1e-10


def test_needs_a_valid_mesh():
    mesh = gallery.perturbed_cube(5, "hexahedron", folds=1)
    X = coordinate_function(mesh)
    with pytest.raises(ValueError, match="inverted"):
        minimise_nsf(X, [boundary_condition(X)], mesh_orientation(X))
