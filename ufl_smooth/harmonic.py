"""The paper's method: Eq. 33 with a target from neighbour centres, solved by SNES.

:func:`solve_harmonic` runs it on the coordinate field X from its current values, with the
boundary held by ``bcs``; X holds the last iterate afterwards. It is the ``method="paper"``
of :func:`ufl_smooth.smooth` and the middle stage of its robust default.
"""

import dataclasses
import time
from collections.abc import Callable

import dolfinx
import numpy as np
from petsc4py import PETSc

from ufl_smooth.options import (
    LU_OPTIONS,
    linear_solver_options,
    names_linear_solver,
    smoothing_options,
)
from ufl_smooth.parallel import any_rank
from ufl_smooth.problem import SmoothingProblem
from ufl_smooth.quality import SmoothnessFunctional, count_inverted
from ufl_smooth.strategy import PicardNewtonSwitch
from ufl_smooth.target import TargetMap, build_target, given_target, resolve_target


@dataclasses.dataclass
class HarmonicRun:
    """The record of :func:`solve_harmonic` (the last linear-solver attempt's, times summed)."""

    converged: bool
    reason: int
    iterations: int
    linear_solves: int
    residual_history: list[float]
    nsf_history: list[float]
    steps: list[str]
    target: str
    linear_solver: str
    inverted_cells: int
    timings: dict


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
class _Options:
    name: str
    all: dict
    user: dict


def option_sets(depends_on_x, num_unknowns, *, solver, linear_solver, rtol, atol, max_it,
                user, dim: int = 2) -> list[_Options]:
    """The option sets to try in turn: the chosen linear solver, then LU if ``auto`` chose Krylov.

    Inexact Newton steps globalise worse on strongly folded input, so an unconverged Krylov
    run is started again with LU, whose steps are exact.
    """
    user = dict(user or {})
    name, linear = linear_solver_options(depends_on_x, num_unknowns, rtol, linear_solver, dim)
    if names_linear_solver(user):
        name = "user"
    common = {"solver": solver, "rtol": rtol, "atol": atol, "max_it": max_it, "user": user}
    sets = [_Options(name, smoothing_options(linear, **common), user)]
    if linear_solver == "auto" and name == "gmres-picard-squared":
        sets.append(_Options("lu-mumps", smoothing_options(LU_OPTIONS, **common), user))
    return sets


def stop_early(snes: PETSc.SNES, iteration: int, fnorm: float, first: float,
               stop_rule: Callable[[int, float], int] | None) -> bool:
    """End SNES at this iterate (a monitor's call) with the reason ``stop_rule`` gives, if any.

    ``stop_rule(iteration, ||F|| / ||F0||)`` returns a SNES converged reason, or 0 to go on
    (collective: the norms are global, so must the rule be). SNES's own test has run; its
    verdict stands. Returns whether the rule gave up on the solve (a negative reason).
    """
    if stop_rule is None or not iteration or snes.getConvergedReason() != 0:
        return False
    if reason := stop_rule(iteration, fnorm / first if first else 0.0):
        snes.setConvergedReason(reason)
    return reason < 0


def _attempt(X, target_map, bcs, options: _Options, *, solver, prefix, count_inverted, nsf,
             monitor, report_inverted, sliding=None, stop_rule=None) -> dict:
    """Run SNES from X with these options; X holds the last iterate."""
    quality = [0.0]  # seconds of quality checks inside SNES (monitor and policy)

    def timed_inverted() -> int:
        start = time.perf_counter()
        count = count_inverted()
        quality[0] += time.perf_counter() - start
        return count

    policy = PicardNewtonSwitch(
        timed_inverted, newton_linesearch=None if "snes_linesearch_type" in options.user
        else "best") if solver == "auto" else solver
    initial_nsf = nsf.value()
    residuals, nsf_history, given_up = [], [], [False]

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
        given_up[0] = stop_early(snes, iteration, fnorm, residuals[0], stop_rule)

    problem = SmoothingProblem(X, target_map, bcs, petsc_options_prefix=prefix,
                               petsc_options=options.all, policy=policy,
                               store_jacobian=sliding is not None)
    constrained = None
    try:
        problem.solver.setMonitor(record)
        if sliding is not None:  # boundary nodes slide (ufl_smooth.sliding)
            constrained = sliding.attach(problem.solver)
            constrained.rebase()
        reason = problem.solve()
        timings = dict(problem.timings)
        timings["linear_solve"] -= quality[0]  # the quality checks ran inside SNES
        timings["quality"] = quality[0]
        return {"linear_solver": options.name, "reason": int(reason),
                "iterations": problem.solver.getIterationNumber(),
                "linear_solves": problem.linear_solves, "residual_history": residuals,
                "nsf_history": nsf_history, "timings": timings, "given_up": given_up[0],
                "steps": policy.modes if isinstance(policy, PicardNewtonSwitch) else []}
    finally:
        if constrained is not None:
            constrained.destroy()
        problem.destroy()
        if isinstance(policy, PicardNewtonSwitch):
            policy.destroy()


def solve_harmonic(
    X: dolfinx.fem.Function,
    bcs: list,
    orientation: np.ndarray,
    *,
    target="auto",
    ghost: str = "continuous",
    delta: float | None = None,
    solver: str = "auto",
    linear_solver: str = "auto",
    rtol: float = 1e-6,
    max_it: int = 50,
    petsc_options: dict | None = None,
    petsc_options_prefix: str = "ufl_smooth_",
    monitor: Callable | None = None,
    sliding=None,
    stop_rule: Callable[[int, float], int] | None = None,
) -> HarmonicRun:
    """Solve Eq. 33 from the current X (collective; the arguments are :func:`smooth`'s).

    Converged means SNES converged and no cell is inverted. Every linear-solver attempt
    starts from the X this was called with. With ``sliding`` (a
    :class:`~ufl_smooth.sliding.SlidingBoundary`, ``bcs`` its fixed nodes) the boundary
    nodes slide along the boundary. ``stop_rule``: a rule that may end SNES early
    (:func:`stop_early`; the robust default's, ``smooth.paper_stop``); a solve it gives up
    is not tried again with another linear solver.
    """
    comm = X.function_space.mesh.comm
    target_map, target_name = make_target(X, target, ghost, delta, orientation)
    try:
        def inverted() -> int:
            return count_inverted(X, orientation)

        nsf = SmoothnessFunctional(X)
        depends_on_x = target_map is not None and target_map.depends_on_x
        # Round-off floor: residual entries scale like coordinates, so ||F|| below
        # 1e-12 ||X|| is as solved as it gets (the identity case starts there, ||F0|| ~ 0).
        atol = 1e-12 * X.x.petsc_vec.norm()
        sets = option_sets(depends_on_x, X.x.petsc_vec.getSize(), solver=solver,
                           linear_solver=linear_solver, rtol=rtol, atol=atol, max_it=max_it,
                           user=petsc_options, dim=X.function_space.mesh.topology.dim)
        x0 = X.x.array.copy()
        attempts = []
        for options in sets:
            X.x.array[:] = x0
            attempts.append(_attempt(
                X, target_map, bcs, options, solver=solver, prefix=petsc_options_prefix,
                count_inverted=inverted, nsf=nsf, monitor=monitor,
                report_inverted=any_rank(comm, monitor is not None), sliding=sliding,
                stop_rule=stop_rule))
            inverted_after = inverted()
            if attempts[-1]["reason"] > 0 and inverted_after == 0 or attempts[-1]["given_up"]:
                break
    finally:
        if target_map is not None:
            target_map.destroy()
    last = attempts[-1]
    timings = {}
    for attempt in attempts:
        for key, value in attempt["timings"].items():
            timings[key] = timings.get(key, 0.0) + value
    return HarmonicRun(
        converged=last["reason"] > 0 and inverted_after == 0, reason=last["reason"],
        iterations=last["iterations"], linear_solves=sum(a["linear_solves"] for a in attempts),
        residual_history=last["residual_history"], nsf_history=last["nsf_history"],
        steps=last["steps"], target=target_name, inverted_cells=inverted_after,
        linear_solver=", then ".join(a["linear_solver"] for a in attempts), timings=timings)
