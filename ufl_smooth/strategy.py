"""Globalisation: when to take Picard steps and when Newton steps (docs/method.md section 3)."""

from collections.abc import Callable

from petsc4py import PETSc

from ufl_smooth.line_search import BestOfThree


class PicardNewtonSwitch:
    """Newton where it works, Picard where it does not, with rejected Newton steps undone.

    Before each step the policy looks at the current iterate. A Newton step that did not
    lower ||F|| (or that folded more cells) is rejected: the iterate goes back to where that
    step started, and Picard steps (which untangle, Section 6) follow until ||F|| has fallen
    by ``factor`` below that point; then Newton is tried again. Newton is tried first unless
    the input is folded.

    Newton steps are searched for the lowest ||F|| along the step (``"best"``: the best of
    three points, :mod:`ufl_smooth.line_search`), Picard steps are taken in full: a Picard step
    is the solve K(T) X = f, not a descent direction for ||F||. On the engine grid (40 nodes
    per block side) full Newton steps diverge from a valid mesh; with PETSc's ``l2`` search it
    converges in 8 steps (``benchmarks/bench_strategies.py``), with ``"best"`` in 7.

    Args:
        count_inverted: the number of inverted cells at the current iterate.
        factor: residual reduction Picard must reach before Newton is tried again.
        newton_linesearch: line search of the Newton steps: ``"best"``, or a SNES line search
            type; ``None`` leaves the line search to the SNES options (a user's
            ``snes_linesearch_type``). ``"best"`` needs :meth:`attach`.
    """

    def __init__(
        self, count_inverted: Callable[[], int], factor: float = 0.5,
        newton_linesearch: str | None = "best",
    ):
        self.count_inverted = count_inverted
        self.factor = factor
        self.linesearch = newton_linesearch and {"newton": newton_linesearch, "picard": "basic"}
        self.modes: list[str] = []
        self.rejected = 0
        self._last = None  # (mode, fnorm, inverted) where the previous step started
        self._checkpoint: PETSc.Vec | None = None
        self._retry_below = 0.0
        self._best: BestOfThree | None = None

    def __call__(self, snes: PETSc.SNES, x: PETSc.Vec) -> tuple[str, bool]:
        """Return (Jacobian to use, whether x must first go back to the checkpoint)."""
        fnorm = snes.getFunctionNorm()
        inverted = self.count_inverted()
        restore = False
        if self._last is None:
            mode = "newton" if inverted == 0 else "picard"
            self._retry_below = self.factor * fnorm
        else:
            last_mode, last_fnorm, last_inverted = self._last
            if last_mode == "newton" and (fnorm >= last_fnorm or inverted > last_inverted):
                restore, mode = True, "picard"
                self.rejected += 1
                self.modes[-1] = "rejected"
                fnorm, inverted = last_fnorm, last_inverted
                self._retry_below = self.factor * last_fnorm
            elif last_mode == "picard":
                mode = "newton" if fnorm <= self._retry_below else "picard"
            else:
                mode = "newton"
        if mode == "newton":
            if self._checkpoint is None:
                self._checkpoint = x.duplicate()
            x.copy(self._checkpoint)
        self._last = (mode, fnorm, inverted)
        self.modes.append(mode)
        return mode, restore

    def attach(self, snes: PETSc.SNES) -> None:
        """Install the Newton steps' search on the SNES (once, with the SNES its owner keeps)."""
        if self.linesearch and self.linesearch["newton"] == "best":
            self._best = BestOfThree(snes)

    def set_linesearch(self, snes: PETSc.SNES, mode: str) -> None:
        """Give the SNES the line search of the step just chosen (unless the options do)."""
        if not self.linesearch:
            return
        kind = self.linesearch[mode]
        its = PETSc.Options(snes.getOptionsPrefix()).getInt("snes_linesearch_max_it", 0)
        if kind == "best" and its:  # a user's iterations are those of the secant search
            kind = "l2"
        if kind == "best" and self._best is None:
            raise RuntimeError("attach() the switch to its SNES first")
        if self._best is not None:
            self._best.active = kind == "best"
        linesearch = snes.getLineSearch()
        linesearch.setType("basic" if kind == "best" else kind)  # this resets l2's iterations
        if its:
            linesearch.setTolerances(max_its=its)

    def restore(self, x: PETSc.Vec) -> None:
        """Put the iterate back where the rejected Newton step started."""
        self._checkpoint.copy(x)

    def destroy(self) -> None:
        """Free the checkpoint vector."""
        if self._checkpoint is not None:
            self._checkpoint.destroy()
        if self._best is not None:
            self._best.destroy()
