"""Shared test utilities."""

import warnings

import numpy as np
from mpi4py import MPI

import ufl_smooth
from ufl_smooth.contract import QualityMeter
from ufl_smooth.coordinates import boundary_condition, boundary_dofs, coordinate_function
from ufl_smooth.io import read_msh
from ufl_smooth.options import LU_OPTIONS
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.problem import SmoothingProblem
from ufl_smooth.target import build_target


def mumps_lu(A=None, comm=None):
    """A KSP that solves with MUMPS LU (on ``A`` if given; the caller destroys it)."""
    from petsc4py import PETSc

    ksp = PETSc.KSP().create(A.comm if A is not None else comm)
    if A is not None:
        ksp.setOperators(A)
    ksp.setType("preonly")
    ksp.getPC().setType("lu")
    ksp.getPC().setFactorSolverType("mumps")
    return ksp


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


def smooth_msh(path):
    """``smooth`` the mesh of a .msh file (warnings quiet) and check that its boundary nodes
    stayed put to 1e-12. Returns the result, the input's quality figures and orientation."""
    mesh = read_msh(path).mesh
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    before = QualityMeter(X, orientation)()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        result = ufl_smooth.smooth(mesh)
    dofs = boundary_dofs(X)
    moved = np.abs(result.coordinates.x.array[dofs] - X.x.array[dofs]).max(initial=0.0)
    assert max_over_ranks(moved) <= 1e-12
    return result, before, orientation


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


def remainder_orders(snes, A, x0, dx, h0: float = 1e-2) -> np.ndarray:
    """Observed orders of |F(x0 + h dx) - F(x0) - h A dx| over h = h0 / 2^k, k = 0..4, with F
    the residual of ``snes`` and A its Jacobian at x0 (2 for an exact Jacobian)."""
    F0, F, Adx = x0.duplicate(), x0.duplicate(), x0.duplicate()
    snes.computeFunction(x0, F0)
    snes.computeJacobian(x0, A)
    A.mult(dx, Adx)
    remainders = []
    for h in h0 / 2.0 ** np.arange(5):
        x = x0.copy()
        x.axpy(h, dx)
        snes.computeFunction(x, F)
        F.axpy(-1.0, F0)
        F.axpy(-h, Adx)
        remainders.append(F.norm())
        x.destroy()
    for vector in (F0, F, Adx):
        vector.destroy()
    return np.log2(np.array(remainders[:-1]) / np.array(remainders[1:]))


def taylor_orders(mesh, target, ghost) -> np.ndarray:
    """Taylor orders of the smoothing residual's Jacobian (see remainder_orders)."""
    problem, X, bc = smoothing_problem(mesh, target, ghost)
    x0 = X.x.petsc_vec.copy()
    dx = x0.duplicate()
    dx.array_w[:] = interior_perturbation(X, bc)[: len(dx.array_r)]
    try:
        return remainder_orders(problem.solver, problem.A, x0, dx)
    finally:
        x0.destroy()
        dx.destroy()
        problem.destroy()
