"""The user-facing entry point: ``smooth(mesh, ...) -> SmoothResult``."""

import dataclasses
import time
from collections.abc import Callable

import dolfinx
import dolfinx.fem.petsc
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.coordinates import (
    boundary_condition,
    check_mesh,
    coordinate_function,
    mesh_with_coordinates,
)
from ufl_smooth.problem import LINEAR_SOLVERS, SmoothingProblem, linear_solver_options
from ufl_smooth.quality import (
    SmoothnessFunctional,
    collapsed_cells,
    count_inverted,
    gather_points,
    inverted_locations,
)
from ufl_smooth.strategy import PicardNewtonSwitch
from ufl_smooth.target import (
    BOUNDARY_RULES,
    TARGETS,
    TargetMap,
    build_target,
    mesh_orientation,
    resolve_target,
    tensor_space,
)

SOLVERS = ("auto", "newton", "picard")


@dataclasses.dataclass
class SmoothResult:
    """What ``smooth`` returns: the smoothed positions, a new mesh and the solve record."""

    coordinates: dolfinx.fem.Function
    mesh: dolfinx.mesh.Mesh
    converged: bool
    reason: int
    iterations: int
    linear_solves: int
    residual_history: list[float]
    nsf_history: list[float]
    steps: list[str]
    inverted_cells_before: int
    inverted_cells_after: int
    target: str
    boundary: str
    solver: str
    wall_time_s: float
    timings: dict = dataclasses.field(default_factory=dict)
    linear_solver: str = ""
    inverted_at: list = dataclasses.field(default_factory=list)

    def report(self) -> dict:
        """The JSON-ready record of the run."""
        mesh = self.mesh
        tdim = mesh.topology.dim
        return {
            "converged": self.converged,
            "snes_reason": self.reason,
            "iterations": self.iterations,
            "linear_solves": self.linear_solves,
            "residual_history": self.residual_history,
            "nsf_history": self.nsf_history,
            "steps": self.steps,
            "inverted_cells_before": self.inverted_cells_before,
            "inverted_cells_after": self.inverted_cells_after,
            "cells": mesh.topology.index_map(tdim).size_global,
            "nodes": mesh.geometry.index_map().size_global,
            "cell_type": mesh.basix_cell().name,
            "degree": mesh.geometry.cmaps[0].degree,
            "target": self.target,
            "boundary": self.boundary,
            "solver": self.solver,
            "wall_time_s": self.wall_time_s,
            "timings_s": self.timings,
            "linear_solver": self.linear_solver,
            "inverted_cells_at": self.inverted_at,
            "iterations_table": [
                {"iteration": k, "residual": r, "nsf": q,
                 "step": "start" if k == 0 else (self.steps[k - 1] if k <= len(self.steps)
                                                 else self.solver)}
                for k, (r, q) in enumerate(zip(self.residual_history, self.nsf_history,
                                               strict=True))
            ],
        }


def given_target(X: dolfinx.fem.Function, T: dolfinx.fem.Function) -> TargetMap:
    """A user-supplied DG0 target: constant, so M = 0 and b = T."""
    Q = tensor_space(X.function_space.mesh)
    if T.function_space.dofmap.index_map.size_local != Q.dofmap.index_map.size_local or (
        T.function_space.dofmap.index_map_bs != 4
    ):
        raise ValueError("a user target must be a DG0 2x2 tensor Function on the mesh")
    target = build_target(X, "equilateral")
    target.b.array_w[:] = T.x.petsc_vec.array_r
    target.name = "user"
    return target


def smooth(
    mesh: dolfinx.mesh.Mesh,
    *,
    target: str | dolfinx.fem.Function | Callable = "auto",
    boundary: str = "continuous",
    solver: str = "auto",
    linear_solver: str = "auto",
    rtol: float = 1e-6,
    max_it: int = 50,
    delta: float | None = None,
    petsc_options: dict | None = None,
    petsc_options_prefix: str = "ufl_smooth_",
    monitor: Callable[[int, float, float, int], None] | None = None,
) -> SmoothResult:
    """Smooth a 2D mesh with the finite-element elliptic method of Hansen et al.

    Args:
        mesh: triangle or quadrilateral mesh (any degree), ghosted by shared facets in
            parallel. It is not modified.
        target: ``auto``, ``neighbour``, ``paper-eq31``, ``equilateral``, ``orthogonal``,
            ``current``, a DG0 2x2 tensor Function, or a callable ``f(X) -> Function``.
        boundary: ghost rule for boundary cells: ``continuous``, ``orthogonal``, ``spacing``.
        solver: ``auto`` (Picard/Newton switch), ``newton`` or ``picard``.
        linear_solver: ``auto`` (by problem size), ``lu`` (MUMPS) or ``krylov`` (GMRES with
            :class:`~ufl_smooth.preconditioner.PicardSquared` for Newton, CG + GAMG for a
            linear problem); see :func:`~ufl_smooth.problem.linear_solver_options`.
        rtol: stop when ||F|| / ||F0|| <= rtol.
        max_it: iteration limit.
        delta: ghost spacing for ``boundary="spacing"`` (default: mean boundary cell width).
        petsc_options: PETSc options for the SNES, its KSP and PC (override the defaults).
        petsc_options_prefix: options prefix of the SNES.
        monitor: called after every iteration with (iteration, ||F||, NSF, inverted cells).
    """
    start = time.perf_counter()
    check_mesh(mesh)
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose from {', '.join(SOLVERS)}")
    if linear_solver not in LINEAR_SOLVERS:
        raise ValueError(f"unknown linear solver {linear_solver!r}; choose from "
                         f"{', '.join(LINEAR_SOLVERS)}")
    if boundary not in BOUNDARY_RULES:
        raise ValueError(f"unknown boundary rule {boundary!r}; choose from {BOUNDARY_RULES}")
    X = coordinate_function(mesh)
    if not np.all(np.isfinite(X.x.array)):
        raise ValueError("node coordinates contain NaN or infinity")
    collapsed = collapsed_cells(X)
    if count := mesh.comm.allreduce(len(collapsed)):
        # The first node of one such cell, from whichever rank owns it.
        first_nodes = X.x.array.reshape(-1, 2)[X.function_space.dofmap.list[collapsed[:1], 0]]
        ((x, y),) = gather_points(mesh.comm, first_nodes, 1)
        raise ValueError(
            f"{count} cells of zero area (coincident nodes), one at ({x:.6g}, {y:.6g})"
        )
    orientation = mesh_orientation(X)
    bc = boundary_condition(X)

    if isinstance(target, dolfinx.fem.Function):
        target_map, target_name = given_target(X, target), "user"
    elif callable(target):
        target_map, target_name = given_target(X, target(X)), "user"
    else:
        if target not in TARGETS:
            raise ValueError(f"unknown target {target!r}; choose from {', '.join(TARGETS)}")
        target_name = resolve_target(target, mesh.basix_cell())
        target_map = (
            None
            if target_name == "current"
            else build_target(X, target_name, boundary, delta, orientation)
        )

    quality_time = [0.0]

    def inverted() -> int:
        start = time.perf_counter()
        count = count_inverted(X, orientation)
        quality_time[0] += time.perf_counter() - start
        return count

    policy = PicardNewtonSwitch(inverted) if solver == "auto" else solver
    # Round-off floor: residual entries scale like coordinates, so ||F|| below 1e-12 ||X|| is
    # as solved as it gets (the identity case starts there, with ||F0|| ~ 0).
    atol = 1e-12 * X.x.petsc_vec.norm()
    depends_on_x = target_map is not None and target_map.M.getInfo()["nz_used"] > 0
    linear, options = linear_solver_options(
        depends_on_x, X.x.petsc_vec.getSize(), rtol, linear_solver)
    options |= {"snes_rtol": rtol, "snes_atol": atol, "snes_max_it": max_it}
    if solver == "auto":  # a failed Newton line search is the policy's to reject, not fatal
        options["snes_max_fail"] = max_it
    if linear == "gmres-picard-squared":  # an unconverged GMRES still gives a usable step
        options["snes_max_linear_solve_fail"] = max_it
    if petsc_options:
        linear, options = "user", options | petsc_options
    problem = SmoothingProblem(
        X, target_map, [bc], petsc_options_prefix=petsc_options_prefix,
        petsc_options=options, jacobian=policy,
    )
    nsf = SmoothnessFunctional(X)
    initial_value = nsf.value()
    inverted_before = inverted()
    residuals, nsf_history = [], []

    def record(snes: PETSc.SNES, iteration: int, fnorm: float) -> None:
        # X holds the last residual evaluation; make sure it is this iterate.
        snes.getSolution().copy(X.x.petsc_vec)
        X.x.scatter_forward()
        residuals.append(float(fnorm))
        start = time.perf_counter()
        nsf_history.append(nsf.value() / initial_value)
        quality_time[0] += time.perf_counter() - start
        if monitor is not None:
            monitor(iteration, float(fnorm), nsf_history[-1], inverted())

    problem.solver.setMonitor(record)
    reason = problem.solve()
    timings = dict(problem.timings)
    # Quality checks run inside SNES (monitor, policy): take them out of the solve's share.
    timings["linear_solve"] -= quality_time[0]
    inverted_after = inverted()
    timings["quality"] = quality_time[0]
    converged = reason > 0 and inverted_after == 0
    result = SmoothResult(
        coordinates=X,
        mesh=mesh_with_coordinates(X),
        converged=bool(converged),
        reason=int(reason),
        iterations=problem.solver.getIterationNumber(),
        linear_solves=problem.linear_solves,
        residual_history=residuals,
        nsf_history=nsf_history,
        steps=policy.modes if isinstance(policy, PicardNewtonSwitch) else [],
        inverted_cells_before=inverted_before,
        inverted_cells_after=inverted_after,
        target=target_name,
        boundary=boundary,
        solver=solver,
        wall_time_s=0.0,
        timings=timings,
        linear_solver=linear,
        inverted_at=inverted_locations(X, orientation) if inverted_after else [],
    )
    problem.destroy()
    if isinstance(policy, PicardNewtonSwitch):
        policy.destroy()
    if target_map is not None:
        target_map.destroy()
    result.wall_time_s = mesh.comm.allreduce(time.perf_counter() - start, op=MPI.MAX)
    if not converged and linear_solver == "auto" and linear == "gmres-picard-squared":
        # Inexact Newton steps globalise worse on strongly folded input: start again with
        # LU, whose steps are exact.
        retry = smooth(mesh, target=target, boundary=boundary, solver=solver,
                       linear_solver="lu", rtol=rtol, max_it=max_it, delta=delta,
                       petsc_options_prefix=petsc_options_prefix, monitor=monitor)
        retry.wall_time_s += result.wall_time_s
        retry.linear_solver = f"{linear}, then {retry.linear_solver}"
        return retry
    return result
