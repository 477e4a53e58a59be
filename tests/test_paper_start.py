"""The robust default's paper stage as the polish's start (``smooth.PAPER_START_RTOL``)."""

import numpy as np
import pytest

from ufl_smooth import gallery


@pytest.mark.mpi
def test_a_kept_polish_starts_from_the_paper_stage_stopped_early():
    """Where the polish runs and is kept, the paper's stage stops at ``PAPER_START_RTOL``:
    fewer Newton steps than the paper's method to its rtol, and no continuation."""
    import ufl_smooth
    from ufl_smooth.smooth import PAPER_START_RTOL

    mesh = gallery.horseshoe(11)
    robust, paper = ufl_smooth.smooth(mesh), ufl_smooth.smooth(mesh, method="paper")
    stages = {s["stage"]: s for s in robust.stages}
    assert robust.converged and not stages["polish from the result"]["undone"]
    assert "paper continued" not in stages
    first, last = robust.residual_history[0], robust.residual_history[-1]
    assert 1e-6 * first < last <= PAPER_START_RTOL * first
    assert paper.residual_history[-1] <= 1e-6 * paper.residual_history[0]
    assert robust.iterations < paper.iterations


@pytest.mark.mpi
def test_the_continued_stage_is_one_record_the_monitor_sees_numbered_on():
    """The swan's polish is skipped, so its paper stage is continued to rtol: the record and
    the user's monitor go on from where the stage stopped (no iteration seen twice), and the
    result is the paper's solution from the same start."""
    import ufl_smooth

    seen = []
    result = ufl_smooth.smooth(gallery.swan(21),
                               monitor=lambda it, fnorm, nsf, inverted: seen.append((it, fnorm)))
    stages = {s["stage"]: s for s in result.stages}
    assert result.converged and stages["polish from the result"]["skipped"]
    assert stages["paper"]["iterations"] + stages["paper continued"]["iterations"] == (
        result.iterations)
    if seen:  # the monitor is called on the ranks that pass one (all of them here)
        assert [it for it, _ in seen] == list(range(result.iterations + 1))
        assert np.allclose([f for _, f in seen], result.residual_history, rtol=1e-12)
    assert len(result.nsf_history) == len(result.residual_history) == result.iterations + 1
    assert result.residual_history[-1] <= 1e-6 * result.residual_history[0]
