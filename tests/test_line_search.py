"""The Newton steps' line search: the best of three points (``ufl_smooth.line_search``)."""

import numpy as np
import pytest

import ufl_smooth
from ufl_smooth import gallery, line_search
from ufl_smooth.line_search import parabola_minimiser


def test_parabola_minimiser_of_exact_parabolas():
    def minimiser(q):
        return parabola_minimiser(q(0.0), q(0.5), q(1.0))

    assert minimiser(lambda s: 3.0 * (s - 0.3) ** 2 + 0.2) == pytest.approx(0.3, rel=1e-12)
    assert minimiser(lambda s: (s - 0.9) ** 2) == pytest.approx(0.9, rel=1e-12)
    assert minimiser(lambda s: (s - 1.5) ** 2) is None  # beyond the full step
    assert minimiser(lambda s: (s + 0.5) ** 2) is None  # ||F|| rises along the step
    assert minimiser(lambda s: 1.0 - s**2) is None  # no minimum
    assert minimiser(lambda s: 1.0 - s) is None
    assert minimiser(lambda s: np.nan * s + 1.0) is None


@pytest.mark.mpi
@pytest.mark.parametrize("mesh", ["engine", "swan"])
def test_each_newton_step_lands_on_its_best_sample(monkeypatch, mesh):
    """||F|| after each searched step is the lowest of the points sampled on it.

    The engine's Newton steps start from a valid mesh; the folded swan's first Newton steps
    find no point below ||F|| at lambda = 1/2, 1 or the fit, and back off towards x.
    """
    searched = []  # per step: the samples, or None for a step taken in full
    original = line_search.BestOfThree.__call__

    def spy(self, x, y):
        original(self, x, y)
        searched.append(dict(self.samples) if self.active else None)

    monkeypatch.setattr(line_search.BestOfThree, "__call__", spy)
    grid = gallery.engine(20) if mesh == "engine" else gallery.swan(21)
    result = ufl_smooth.smooth(grid, method="paper")
    assert result.converged
    after = result.residual_history[1:]
    assert len(searched) == len(after) == result.iterations
    steps = [(samples, fnorm) for samples, fnorm in zip(searched, after, strict=True) if samples]
    assert len(steps) >= 4
    for samples, fnorm in steps:
        assert fnorm == pytest.approx(min(samples.values()), rel=1e-10), samples
    chosen = [min(samples, key=samples.get) for samples, _ in steps]
    assert any(lam < 1.0 for lam in chosen), chosen  # the search is used, not only lambda = 1
    if mesh == "swan":
        assert min(chosen) < 0.25, chosen  # backed off below the three points
