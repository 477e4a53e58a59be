"""Shared test utilities."""

import numpy as np
from mpi4py import MPI

from ufl_smooth.coordinates import boundary_condition, coordinate_function
from ufl_smooth.options import LU_OPTIONS
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.problem import SmoothingProblem
from ufl_smooth.target import build_target


def nodes_by_input_index(mesh) -> dict:
    """Owned node positions keyed by input global index, gathered on every rank."""
    geometry = mesh.geometry
    owned = geometry.index_map().size_local
    d = mesh.topology.dim
    pairs = mesh.comm.allgather((geometry.input_global_indices[:owned], geometry.x[:owned, :d]))
    size = sum(len(i) for i, _ in pairs)
    x = np.full((size, d), np.nan)
    for indices, values in pairs:
        x[indices] = values
    return x


def max_over_ranks(value: float) -> float:
    return MPI.COMM_WORLD.allreduce(value, op=MPI.MAX)


def smoothing_problem(mesh, target="neighbour", ghost="continuous", policy=None):
    X = coordinate_function(mesh)
    bc = boundary_condition(X)
    target_map = None if target == "current" else build_target(
        X, target, ghost, orientation=mesh_orientation(X))
    problem = SmoothingProblem(X, target_map, [bc], petsc_options_prefix="test_",
                               petsc_options=LU_OPTIONS, policy=policy)
    return problem, X, bc


def interior_perturbation(X, bc):
    """A smooth, rank-independent direction vanishing on the boundary."""
    d = X.function_space.mesh.geometry.dim
    x = X.x.array.reshape(-1, d)
    columns = [np.sin(7 * x[:, 0] + 3 * x[:, 1]), np.cos(5 * x[:, 0] - 4 * x[:, 1])]
    if d == 3:
        columns.append(np.sin(3 * x[:, 2] + 2 * x[:, 0] - x[:, 1]))
    dX = np.column_stack(columns).ravel()
    dofs = bc.dof_indices()[0]
    dX[dofs] = 0.0
    return dX


def taylor_orders(mesh, target, ghost) -> np.ndarray:
    """Observed orders of |F(X + h dX) - F(X) - h J dX| over h = 1e-2 / 2^k, k = 0..4."""
    problem, X, bc = smoothing_problem(mesh, target, ghost)
    snes = problem.solver
    x0 = X.x.petsc_vec.copy()
    F0 = x0.duplicate()
    snes.computeFunction(x0, F0)
    snes.computeJacobian(x0, problem.A)
    dx = x0.duplicate()
    dx.array_w[:] = interior_perturbation(X, bc)[: len(dx.array_r)]
    Jdx = x0.duplicate()
    problem.A.mult(dx, Jdx)
    remainders = []
    for h in [1e-2 / 2**k for k in range(5)]:
        x = x0.copy()
        x.axpy(h, dx)
        F = x0.duplicate()
        snes.computeFunction(x, F)
        F.axpy(-1.0, F0)
        F.axpy(-h, Jdx)
        remainders.append(F.norm())
    problem.destroy()
    return np.log2(np.array(remainders[:-1]) / np.array(remainders[1:]))
