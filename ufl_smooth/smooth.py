"""The user-facing entry point: ``smooth(mesh, ...) -> SmoothResult``."""

import dataclasses
import time
import warnings
from collections.abc import Callable

import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.coordinates import (
    boundary_condition,
    check_mesh,
    coordinate_function,
    mesh_with_coordinates,
)
from ufl_smooth.options import (
    LU_OPTIONS,
    SOLVERS,
    linear_solver_options,
    names_linear_solver,
    smoothing_options,
)
from ufl_smooth.parallel import any_rank, raise_if_any
from ufl_smooth.problem import SmoothingProblem
from ufl_smooth.quality import (
    SmoothnessFunctional,
    collapsed_cells,
    count_inverted,
    gather_points,
    inverted_locations,
)
from ufl_smooth.strategy import PicardNewtonSwitch
from ufl_smooth.target import (
    TargetMap,
    build_target,
    given_target,
    mesh_orientation,
    resolve_ghost,
    resolve_target,
)


class SmoothingError(RuntimeError):
    """A run that did not give a valid, converged mesh (``smooth(..., strict=True)``)."""


class SmoothingWarning(RuntimeWarning):
    """Warned when a run did not give a valid, converged mesh (the default)."""


@dataclasses.dataclass
class SmoothResult:
    """What ``smooth`` returns: the smoothed positions, a new mesh and the solve record.

    ``mesh`` shares the input's topology (so its cell and facet tags stay valid); only the
    node positions differ: ``mesh.geometry.x`` in the input's node order.
    """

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
    ghost: str
    solver: str
    wall_time_s: float
    timings: dict = dataclasses.field(default_factory=dict)
    linear_solver: str = ""
    inverted_at: list = dataclasses.field(default_factory=list)

    def report(self) -> dict:
        """The JSON-ready record of the run."""
        mesh = self.mesh
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("coordinates", "mesh", "inverted_at", "reason", "timings")}
        steps = ["start", *self.steps]
        return fields | {
            "snes_reason": self.reason,
            "cells": mesh.topology.index_map(mesh.topology.dim).size_global,
            "nodes": mesh.geometry.index_map().size_global,
            "cell_type": mesh.basix_cell().name,
            "degree": mesh.geometry.cmaps[0].degree,
            "timings_s": self.timings,
            "inverted_cells_at": self.inverted_at,
            "iterations_table": [
                {"iteration": k, "residual": r, "nsf": q,
                 "step": steps[k] if k < len(steps) else self.solver}
                for k, (r, q) in enumerate(zip(self.residual_history, self.nsf_history,
                                               strict=True))
            ],
        }


def check_arguments(solver: str, rtol: float, max_it: int) -> None:
    """ValueError for option values the CLI would refuse too."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose from {', '.join(SOLVERS)}")
    if not (np.isfinite(rtol) and rtol > 0):
        raise ValueError(f"rtol must be positive, got {rtol}")
    if int(max_it) != max_it or max_it < 1:
        raise ValueError(f"max_it must be an integer of at least 1, got {max_it}")


def check_coordinates(X: dolfinx.fem.Function) -> None:
    """ValueError on every rank for NaN or infinite nodes, or cells of zero area on any rank."""
    comm = X.function_space.mesh.comm
    raise_if_any(comm, None if np.all(np.isfinite(X.x.array))
                 else "node coordinates contain NaN or infinity")
    collapsed = collapsed_cells(X)
    if count := comm.allreduce(len(collapsed)):
        # The first node of one such cell, from whichever rank owns it.
        first = X.x.array.reshape(-1, 2)[X.function_space.dofmap.list[collapsed[:1], 0]]
        ((x, y),) = gather_points(comm, first, 1)
        raise ValueError(f"{count} cells of zero area (coincident nodes), one at "
                         f"({x:.6g}, {y:.6g})")


def make_target(X, target, ghost: str, delta, orientation) -> tuple[TargetMap | None, str]:
    """(target map, name) for a target name, a DG0 Function or a callable ``f(X) -> Function``."""
    if isinstance(target, dolfinx.fem.Function):
        return given_target(X, target), "user"
    if callable(target):
        return given_target(X, target(X)), "user"
    name = resolve_target(target, X.function_space.mesh.basix_cell())
    if name == "current":
        return None, name
    return build_target(X, name, ghost, delta, orientation), name


@dataclasses.dataclass
class _Attempt:
    """One SNES run with one linear solver."""

    linear_solver: str
    reason: int
    iterations: int
    linear_solves: int
    residuals: list
    nsf: list
    steps: list
    timings: dict


def _attempt(X, target_map, bcs, options, *, solver, prefix, count_inverted, nsf, monitor,
             report_inverted) -> _Attempt:
    """Run SNES from X with these options; X holds the last iterate."""
    quality = [0.0]  # seconds of quality checks inside SNES (monitor and policy)

    def timed_inverted() -> int:
        start = time.perf_counter()
        count = count_inverted()
        quality[0] += time.perf_counter() - start
        return count

    policy = PicardNewtonSwitch(
        timed_inverted, newton_linesearch=None if "snes_linesearch_type" in options.user
        else "l2") if solver == "auto" else solver
    initial_nsf = nsf.value()
    residuals, nsf_history = [], []

    def record(snes, iteration: int, fnorm: float) -> None:
        # X holds the last residual evaluation; make sure it is this iterate.
        snes.getSolution().copy(X.x.petsc_vec)
        X.x.scatter_forward()
        start = time.perf_counter()
        residuals.append(float(fnorm))
        nsf_history.append(nsf.value() / initial_nsf)
        quality[0] += time.perf_counter() - start
        inverted = timed_inverted() if report_inverted else None
        if monitor is not None:
            monitor(iteration, float(fnorm), nsf_history[-1], inverted)

    problem = SmoothingProblem(X, target_map, bcs, petsc_options_prefix=prefix,
                               petsc_options=options.all, policy=policy)
    try:
        problem.solver.setMonitor(record)
        reason = problem.solve()
        timings = dict(problem.timings)
        timings["linear_solve"] -= quality[0]  # the quality checks ran inside SNES
        timings["quality"] = quality[0]
        return _Attempt(options.name, int(reason), problem.solver.getIterationNumber(),
                        problem.linear_solves, residuals, nsf_history,
                        policy.modes if isinstance(policy, PicardNewtonSwitch) else [], timings)
    finally:
        problem.destroy()
        if isinstance(policy, PicardNewtonSwitch):
            policy.destroy()


@dataclasses.dataclass
class _Options:
    name: str
    all: dict
    user: dict


def _option_sets(depends_on_x, num_unknowns, *, solver, linear_solver, rtol, atol, max_it,
                 user) -> list[_Options]:
    """The option sets to try in turn: the chosen linear solver, then LU if ``auto`` chose Krylov.

    Inexact Newton steps globalise worse on strongly folded input, so an unconverged Krylov
    run is started again with LU, whose steps are exact.
    """
    user = dict(user or {})
    name, linear = linear_solver_options(depends_on_x, num_unknowns, rtol, linear_solver)
    if names_linear_solver(user):
        name = "user"
    common = {"solver": solver, "rtol": rtol, "atol": atol, "max_it": max_it, "user": user}
    sets = [_Options(name, smoothing_options(linear, **common), user)]
    if linear_solver == "auto" and name == "gmres-picard-squared":
        sets.append(_Options("lu-mumps", smoothing_options(LU_OPTIONS, **common), user))
    return sets


def smooth(
    mesh: dolfinx.mesh.Mesh,
    *,
    target: str | dolfinx.fem.Function | Callable = "auto",
    ghost: str = "continuous",
    solver: str = "auto",
    linear_solver: str = "auto",
    rtol: float = 1e-6,
    max_it: int = 50,
    delta: float | None = None,
    petsc_options: dict | None = None,
    petsc_options_prefix: str = "ufl_smooth_",
    monitor: Callable[[int, float, float, int], None] | None = None,
    strict: bool = False,
    boundary: str | None = None,
) -> SmoothResult:
    """Smooth a 2D mesh with the finite-element elliptic method of Hansen et al.

    Every rank must call it (it is collective); an error raised on one rank is raised on all.

    Args:
        mesh: triangle or quadrilateral mesh (any degree), ghosted by shared facets in
            parallel. It is not modified.
        target: ``auto``, ``neighbour``, ``paper-triangle``, ``equilateral``, ``orthogonal``,
            ``current``, a DG0 2x2 tensor Function, or a callable ``f(X) -> Function``.
        ghost: ghost centre rule for boundary cells: ``continuous``, ``normal``, ``spacing``.
        solver: ``auto`` (Picard/Newton switch), ``newton`` or ``picard``.
        linear_solver: ``auto`` (by problem size), ``lu`` (MUMPS) or ``krylov`` (GMRES with
            :class:`~ufl_smooth.preconditioner.PicardSquared` for Newton, CG + GAMG for a
            linear problem); see :func:`~ufl_smooth.options.linear_solver_options`.
        rtol: stop when ||F|| / ||F0|| <= rtol.
        max_it: iteration limit.
        delta: ghost spacing for ``ghost="spacing"`` (default: mean boundary cell width).
        petsc_options: PETSc options of the SNES, its KSP and PC; they override ours key by
            key, and replace the automatic linear solver if they name a ``ksp_type`` or
            ``pc_type`` (:func:`~ufl_smooth.options.smoothing_options`).
        petsc_options_prefix: options prefix of the SNES.
        monitor: called after every iteration, on the ranks that pass one, with (iteration,
            ||F||, NSF, inverted cells).
        strict: raise :class:`SmoothingError` when the run fails; otherwise a
            :class:`SmoothingWarning` is warned and the result says ``converged=False``.
        boundary: the old name of ``ghost`` (deprecated).
    """
    start = time.perf_counter()
    if boundary is not None:
        warnings.warn("smooth(boundary=...) is now smooth(ghost=...)", DeprecationWarning,
                      stacklevel=2)
        ghost = boundary
    check_mesh(mesh)
    check_arguments(solver, rtol, max_it)
    ghost = resolve_ghost(ghost)
    comm = mesh.comm
    X = coordinate_function(mesh)
    check_coordinates(X)
    orientation = mesh_orientation(X)
    bcs = [boundary_condition(X)]
    target_map, target_name = make_target(X, target, ghost, delta, orientation)
    try:
        def inverted() -> int:
            return count_inverted(X, orientation)

        nsf = SmoothnessFunctional(X)
        inverted_before = inverted()
        depends_on_x = target_map is not None and target_map.depends_on_x
        # Round-off floor: residual entries scale like coordinates, so ||F|| below
        # 1e-12 ||X|| is as solved as it gets (the identity case starts there, ||F0|| ~ 0).
        atol = 1e-12 * X.x.petsc_vec.norm()
        option_sets = _option_sets(depends_on_x, X.x.petsc_vec.getSize(), solver=solver,
                                   linear_solver=linear_solver, rtol=rtol, atol=atol,
                                   max_it=max_it, user=petsc_options)
        x0 = X.x.array.copy()
        attempts = []
        for options in option_sets:
            X.x.array[:] = x0
            attempts.append(_attempt(
                X, target_map, bcs, options, solver=solver, prefix=petsc_options_prefix,
                count_inverted=inverted, nsf=nsf, monitor=monitor,
                report_inverted=any_rank(comm, monitor is not None)))
            inverted_after = inverted()
            if attempts[-1].reason > 0 and inverted_after == 0:
                break
    finally:
        if target_map is not None:
            target_map.destroy()
    last = attempts[-1]
    timings = {}
    for attempt in attempts:
        for key, value in attempt.timings.items():
            timings[key] = timings.get(key, 0.0) + value
    converged = last.reason > 0 and inverted_after == 0
    result = SmoothResult(
        coordinates=X, mesh=mesh_with_coordinates(X), converged=converged, reason=last.reason,
        iterations=last.iterations, linear_solves=sum(a.linear_solves for a in attempts),
        residual_history=last.residuals, nsf_history=last.nsf, steps=last.steps,
        inverted_cells_before=inverted_before, inverted_cells_after=inverted_after,
        target=target_name, ghost=ghost, solver=solver, wall_time_s=0.0, timings=timings,
        linear_solver=", then ".join(a.linear_solver for a in attempts),
        inverted_at=inverted_locations(X, orientation) if inverted_after else [],
    )
    result.wall_time_s = comm.allreduce(time.perf_counter() - start, op=MPI.MAX)
    if not converged:
        _report_failure(result, strict)
    return result


def failure_message(result: SmoothResult) -> str:
    """Why a run failed, in one line."""
    last = result.residual_history[-1] / result.residual_history[0] if (
        result.residual_history and result.residual_history[0]) else float("nan")
    if result.reason > 0:
        where = ", ".join(f"({x:.4g}, {y:.4g})" for x, y in result.inverted_at[:3])
        why = f"{result.inverted_cells_after} inverted cells remain, at {where}"
    else:
        why = f"SNES reason {result.reason}"
    return f"not converged after {result.iterations} iterations ({why}, |F|/|F0| = {last:.2e})"


def _report_failure(result: SmoothResult, strict: bool) -> None:
    if strict:
        raise SmoothingError(failure_message(result))
    warnings.warn(failure_message(result), SmoothingWarning, stacklevel=3)
