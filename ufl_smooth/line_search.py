"""The Newton steps' line search: the best of three points along the step.

PETSc's ``l2`` line search samples ||F||^2 at lambda = 1/2 and 1, fits the parabola through
these and ||F||^2 at lambda = 0, and takes the parabola's minimiser without comparing it with
what it sampled. On the engine at 1e5 cells it once took lambda = 0.26 (||F|| = 0.079) where
lambda = 1/2 had given 0.054 (DECISIONS.md "The best of three points"). This search also
evaluates the minimiser and takes the lowest of the three points; where none is below ||F||
at x, it halves the shortest step tried, down to ``SHORTEST_STEP``.

It runs as the line search's pre-check, which may change the step y: y is scaled to the chosen
lambda, and the ``basic`` line search then takes it in full. That costs one residual more per
step than ``l2`` (four: three samples and the basic search's own).
"""

import math
import weakref

from petsc4py import PETSc

# the shortest step tried where no longer one lowers ||F|| (a rejected step costs a solve)
SHORTEST_STEP = 1 / 64


def parabola_minimiser(f0: float, f_half: float, f1: float) -> float | None:
    """The minimiser in (0, 1) of the parabola through (0, f0), (1/2, f_half), (1, f1).

    ``None`` where the parabola has no minimum strictly inside (0, 1).
    """
    curvature = 2.0 * (f1 - 2.0 * f_half + f0)  # q(s) = f0 + slope s + curvature s^2
    slope = 4.0 * f_half - f1 - 3.0 * f0
    if not curvature > 0.0:  # also NaN
        return None
    minimiser = -slope / (2.0 * curvature)
    return minimiser if 0.0 < minimiser < 1.0 else None


class BestOfThree:
    """The pre-check that scales each Newton step to the best of lambda = 1, 1/2 and the fit.

    Args:
        snes: the SNES whose line search it becomes; it is held by a weak reference (the SNES
            holds this object), and its residual callback evaluates the samples.

    Attributes:
        active: whether the step about to be taken is searched (Picard steps are not).
        samples: {lambda: ||F||} of the last searched step.
    """

    def __init__(self, snes: PETSc.SNES):
        self._snes = weakref.ref(snes)
        self.active = False
        self.samples: dict[float, float] = {}
        self._point: PETSc.Vec | None = None
        self._residual: PETSc.Vec | None = None
        snes.setLineSearchPreCheck(self)

    def __call__(self, x: PETSc.Vec, y: PETSc.Vec) -> None:
        """Scale y (the SNES steps to x - y) to the best sampled lambda."""
        if not self.active:
            return
        snes = self._snes()
        if self._point is None:
            self._point, self._residual = x.duplicate(), x.duplicate()
        self.samples = {lam: self._norm(snes, x, y, lam) for lam in (1.0, 0.5)}
        f0 = snes.getFunction()[0].norm()  # the SNES's function vector holds F(x)
        fit = parabola_minimiser(f0**2, self.samples[0.5] ** 2, self.samples[1.0] ** 2)
        if fit is not None and fit != 0.5:
            self.samples[fit] = self._norm(snes, x, y, fit)
        while min(self.samples.values()) >= f0 and min(self.samples) > SHORTEST_STEP:
            lam = min(self.samples) / 2  # no point lowers ||F||: back off towards x
            self.samples[lam] = self._norm(snes, x, y, lam)
        best = min(self.samples, key=self.samples.get)
        if best != 1.0:
            y.scale(best)

    def _norm(self, snes: PETSc.SNES, x: PETSc.Vec, y: PETSc.Vec, lam: float) -> float:
        """||F(x - lam y)||, infinite where it is not a number."""
        self._point.waxpy(-lam, y, x)
        snes.computeFunction(self._point, self._residual)
        value = self._residual.norm()
        return value if math.isfinite(value) else math.inf

    def destroy(self) -> None:
        """Free the work vectors."""
        for vector in (self._point, self._residual):
            if vector is not None:
                vector.destroy()
        self._point = self._residual = None
