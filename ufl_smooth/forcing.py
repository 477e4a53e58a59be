"""Inexact Newton without over-solving: a floor under Eisenstat-Walker's forcing term.

Eisenstat-Walker (``snes_ksp_ew``) asks the Newton solve at step k for a relative residual
eta_k = (||F_k|| / ||F_{k-1}||)^1.618, which in the quadratic phase is far below what the
stop needs: SNES ends once ||F|| <= tau = atol + rtol ||F_0||, so a solve that reduces the
linear residual below tau / ||F_k|| is wasted on the last step. Kelley's safeguard
("Iterative Methods for Linear and Nonlinear Equations", SIAM 1995, Eq. 6.20) raises eta_k
to at least 0.5 tau / ||F_k||. On the perturbed squares of 1e5 cells the last Newton solve
needed 21 GMRES iterations for 3.4 digits where one digit was enough
(``benchmarks/bench_scaling.py --family``, DECISIONS.md).

PETSc's EW sets the KSP's rtol in its pre-solve hook, after the Jacobian callback; the floor
is applied in the KSP's convergence test, which sees that rtol at iteration 0.
"""

import math

from petsc4py import PETSc

# Eisenstat-Walker's own upper limit (PETSc's snes_ksp_ew_rtolmax default)
MAX_FORCING = 0.9


def new_state() -> dict:
    """The floor's state: plain numbers, so the SNES and KSP callbacks hold no object."""
    return {"fnorm0": math.inf, "floor": 0.0, "rnorm0": 0.0}


def update_floor(snes: PETSc.SNES, state: dict) -> None:
    """Set the floor for the Newton solve about to start (call from the Jacobian callback)."""
    rtol, atol, _, _ = snes.getTolerances()
    fnorm = snes.getFunctionNorm()
    if snes.getIterationNumber() == 0:
        state["fnorm0"] = fnorm
    tau = atol + rtol * state["fnorm0"]
    state["floor"] = min(MAX_FORCING, 0.5 * tau / fnorm) if fnorm > 0 else 0.0


def converged(ksp: PETSc.KSP, its: int, rnorm: float, state: dict) -> int:
    """PETSc's default test on the preconditioned-or-true residual, with rtol floored."""
    reason = PETSc.KSP.ConvergedReason
    rtol, atol, dtol, _ = ksp.getTolerances()
    if its == 0:
        state["rnorm0"] = rnorm
        if state["floor"] > rtol:  # seen by the next solve's judge (PicardSquared.next_solve)
            ksp.setTolerances(rtol=state["floor"])
            rtol = state["floor"]
    if not math.isfinite(rnorm):
        return reason.DIVERGED_NANORINF
    if rnorm <= max(rtol * state["rnorm0"], atol):
        return reason.CONVERGED_RTOL if rnorm > atol else reason.CONVERGED_ATOL
    if its > 0 and rnorm >= dtol * state["rnorm0"]:
        return reason.DIVERGED_DTOL
    return reason.ITERATING


def attach(snes: PETSc.SNES, state: dict) -> None:
    """Install the floored test on the SNES's KSP if it uses EW (call after setFromOptions)."""
    if snes.getUseEW():
        snes.getKSP().setConvergenceTest(converged, kargs={"state": state})
