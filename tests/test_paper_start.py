"""The robust default's paper stage: the polish's start, given up where it folds."""

import sys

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


@pytest.mark.mpi
def test_a_stage_headed_for_a_folded_result_is_given_up(tmp_path_factory, monkeypatch):
    """The degenerate L grid's paper stage converges to a folded mesh, which the robust
    default discards (one cell inverted at every iterate). Given up at its second folded
    iterate within ``PAPER_REFOLDED_RTOL``, it saves its last Newton steps and changes
    nothing else: the polish starts
    from the same untangled mesh and ends at the same nodes (to round-off: two runs of the
    same code differ by 4e-16 here, serially and on 2 ranks)."""
    from mpi4py import MPI

    import ufl_smooth
    from ufl_smooth import corpus
    from ufl_smooth.io import read_mesh

    smooth = sys.modules["ufl_smooth.smooth"]
    folder = tmp_path_factory.mktemp("l") if MPI.COMM_WORLD.rank == 0 else None
    path = corpus.build("l-tfi", MPI.COMM_WORLD.bcast(str(folder))).path
    given_up = ufl_smooth.smooth(read_mesh(path).mesh)
    monkeypatch.setattr(smooth, "PAPER_FOLDED_AFTER", 10**6)
    monkeypatch.setattr(smooth, "PAPER_GIVEN_UP", 0)  # a folded iterate goes on
    finished = ufl_smooth.smooth(read_mesh(path).mesh)
    ours, theirs = ({s["stage"]: s for s in r.stages} for r in (given_up, finished))
    assert ours["paper"]["given_up"] and not theirs["paper"]["given_up"]
    assert not ours["paper"]["kept"] and not theirs["paper"]["kept"]
    first, last = given_up.residual_history[0], given_up.residual_history[-1]
    assert smooth.PAPER_START_RTOL * first < last <= smooth.PAPER_REFOLDED_RTOL * first
    assert ours["paper"]["iterations"] < theirs["paper"]["iterations"]
    assert ours["polish from the result"]["iterations"] == (
        theirs["polish from the result"]["iterations"])
    assert given_up.converged and given_up.quality_after["inverted_cells"] == 0
    nodes, again = given_up.coordinates.x.array, finished.coordinates.x.array
    assert np.allclose(nodes, again, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize(("iterates", "given_up_at"), [
    ([(0.2, 1), (0.09, 1)], 2),  # folded twice in a row, the second within 1e-1
    ([(0.2, 1), (0.15, 1), (0.05, 0), (0.02, 1)], None),  # the first pair is above 1e-1
    ([(0.5, 0), (0.08, 1), (0.15, 0), (0.03, 1), (0.08, 0), (0.013, 1), (0.04, 0)], None),
    ([(0.3, 0), (0.05, 1), (0.008, 1)], 3),  # and within PAPER_START_RTOL, folded
])
def test_a_stage_is_given_up_at_two_folded_iterates_in_a_row(iterates, given_up_at):
    """``paper_stop`` gives up at the second of two folded iterates in a row within
    ``PAPER_REFOLDED_RTOL`` (the L grid: one cell inverted at every iterate), and not where
    folded and valid iterates alternate (the DFG quads with a moved hole, whose stage ends
    valid and is kept: the third case is its history, to two digits)."""
    from ufl_smooth.contract import MeshQuality

    class Meter:  # the figures of the iterate of the moment
        def inverted_cells(self):
            return self.inverted

        def __call__(self):
            return MeshQuality(self.inverted, nsf=1.0, worst_shape=0.5, min_angle_deg=30.0)

    smooth, meter = sys.modules["ufl_smooth.smooth"], Meter()
    rule, reasons = smooth.paper_stop(meter, rtol=1e-6), []
    for iteration, (relative, meter.inverted) in enumerate(iterates, start=1):
        reasons.append(rule(iteration, relative))
    gave_up = [i for i, r in enumerate(reasons, start=1) if r == smooth.PAPER_GIVEN_UP]
    assert gave_up[:1] == ([given_up_at] if given_up_at else [])
    assert all(r == 0 for r in reasons[:(given_up_at or len(reasons)) - 1])


@pytest.mark.mpi
def test_a_failed_polish_from_the_early_stop_is_tried_from_the_stage_at_rtol(tmp_path_factory):
    """On gmsh's blossom hole the polish from the paper stage's early stop misses the
    contract (NSF): the stage is continued to rtol and the polish runs from there, before the
    polish from the input; the record is the stage at rtol, and the result holds the contract."""
    from mpi4py import MPI

    import ufl_smooth
    from ufl_smooth import corpus
    from ufl_smooth.io import read_mesh

    folder = tmp_path_factory.mktemp("blossom") if MPI.COMM_WORLD.rank == 0 else None
    path = corpus.build("blossom-hole", MPI.COMM_WORLD.bcast(str(folder))).path
    result = ufl_smooth.smooth(read_mesh(path).mesh)
    names = [s["stage"] for s in result.stages]
    at = names.index("polish from the result")
    assert names[at + 1:at + 4] == ["paper continued", "polish from the continued result",
                                    "polish from the input"]
    assert result.stages[at]["iterations"] and result.stages[at + 2]["iterations"]
    assert result.residual_history[-1] <= 1e-6 * result.residual_history[0]
    assert result.converged and not result.shortfalls
