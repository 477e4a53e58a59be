"""The polish: its Newton matrix under CG (exact, projected, shifted) and when it is skipped."""

import dolfinx
import numpy as np
import pytest
import ufl
from test_untangle import orientation_function, setup
from test_untangle_projected import MESHES, dense
from ufl_smooth.forms import shape_energy
from ufl_smooth.forms.shape_energy import polish_density_hessian

from ufl_smooth import gallery
from ufl_smooth.projected_newton import ProjectedHessian


def polish_parts(mesh, p: float):
    """X, the ProjectedHessian of the polish at exponent p and UFL's Hessian of its energy."""
    X, _, orientation = setup(mesh)
    o = orientation_function(mesh, orientation)
    q = dolfinx.fem.Constant(mesh, p)
    cellname, degree = mesh.basix_cell().name, mesh.geometry.cmaps[0].degree
    projection = ProjectedHessian(X, polish_density_hessian(X, o, q, cellname),
                                  shape_energy.shape_jacobian(X, o, cellname)[0], cellname,
                                  degree, False)
    energy = shape_energy.polish_energy(X, o, q, cellname, degree)
    V = X.function_space
    exact = ufl.derivative(ufl.derivative(energy, X, ufl.TestFunction(V)), X,
                           ufl.TrialFunction(V))
    return projection, exact


@pytest.mark.mpi
@pytest.mark.parametrize("case", [c for c in MESHES if c != "P1-3D-folded"])
@pytest.mark.parametrize("p", [1.0, 16.0])
def test_unprojected_it_is_ufls_hessian_of_the_polish(case, p):
    """With ``project`` off the matrix is the exact Hessian of sum w^p (F is linear in X)."""
    projection, exact = polish_parts(MESHES[case](), p)
    projection.project = False
    projection.update()
    A, B = dense(exact), dense(projection.form)
    assert np.abs(A - B).max() <= 1e-10 * np.abs(A).max()


@pytest.mark.mpi
def test_projected_it_is_positive_semi_definite_where_the_exact_one_is_not():
    """At p = 16 on a distorted valid mesh the exact Hessian is indefinite (CG stops there);
    the projected one is positive semi-definite and equals it where it was."""
    mesh = gallery.perturbed_square(6, "quadrilateral", amplitude=0.3, seed=3)
    projection, exact = polish_parts(mesh, 16.0)
    projection.update()
    A, B = dense(exact), dense(projection.form)
    scale = np.abs(A).max()
    assert np.linalg.eigvalsh(A).min() < -1e-6 * scale
    assert np.linalg.eigvalsh(B).min() >= -1e-10 * scale


@pytest.mark.mpi
@pytest.mark.parametrize("case", ["Q1", "P2", "Q1-3D"])
@pytest.mark.parametrize("rotations", [False, True])
def test_the_near_null_space_is_in_the_null_space_of_the_polishs_hessian(case, rotations):
    """GAMG's near null space (``untangle.near_null_space``): orthonormal modes, the d
    translations first (the rotations after them if asked). The Hessian of sum w^p without
    boundary conditions maps the translations to zero. It does not map the rotations to zero
    away from a stationary point: differentiating grad E(X) . W X = 0 gives H W X = -W^T grad
    E."""
    from petsc4py import PETSc

    from ufl_smooth.untangle import near_null_space

    mesh = MESHES[case]()
    _, exact = polish_parts(mesh, 4.0)
    X = setup(mesh)[0]  # the node positions the Hessian is taken at
    A = dolfinx.fem.petsc.assemble_matrix(dolfinx.fem.form(exact))
    A.assemble()
    d = mesh.geometry.dim
    owned = X.function_space.dofmap.index_map.size_local
    space = near_null_space(A, X.x.array.reshape(-1, d)[:owned], rotations)
    modes = space.getVecs()
    assert len(modes) == (d * (d + 1) // 2 if rotations else d)
    image = A.createVecLeft()
    scale = A.norm(PETSc.NormType.NORM_INFINITY)
    gram = np.array([[u.dot(v) for v in modes] for u in modes])
    assert np.allclose(gram, np.eye(len(modes)), rtol=0.0, atol=1e-14)
    for k, v in enumerate(modes[:d]):
        nodal = v.array_r.reshape(-1, d)
        assert np.all(nodal[:, k] > 0.0) and np.all(np.delete(nodal, k, axis=1) == 0.0)
        A.mult(v, image)
        assert image.norm() <= 1e-12 * scale * v.norm()
    for obj in (image, space, A):
        obj.destroy()


def test_negative_curvature_raises_the_shift_and_convergence_lowers_it():
    """The Hessian shift after a CG solve (``untangle._curvature_shift``)."""
    from petsc4py import PETSc

    from ufl_smooth.untangle import INDEFINITE_SHIFT, _curvature_shift

    reason = PETSc.KSP.ConvergedReason
    assert _curvature_shift(0.0, reason.DIVERGED_INDEFINITE_MAT) == INDEFINITE_SHIFT
    assert _curvature_shift(INDEFINITE_SHIFT, reason.DIVERGED_INDEFINITE_MAT) == pytest.approx(
        10 * INDEFINITE_SHIFT)
    assert _curvature_shift(10 * INDEFINITE_SHIFT, reason.CONVERGED_RTOL) == pytest.approx(
        INDEFINITE_SHIFT)
    assert _curvature_shift(INDEFINITE_SHIFT, reason.CONVERGED_RTOL) == 0.0


def test_an_accepted_step_eases_the_shift():
    """After each accepted Newton step the shift goes tenfold down, then to 0
    (``untangle._lowered`` to ``EASED_SHIFT_FLOOR``)."""
    from ufl_smooth.untangle import EASED_SHIFT_FLOOR, SHIFT_START, _lowered

    shifts = [SHIFT_START]
    while shifts[-1] > 0.0:
        shifts.append(_lowered(shifts[-1], EASED_SHIFT_FLOOR))
    assert np.allclose(shifts[1:-1], SHIFT_START / 10.0 ** np.arange(1, len(shifts) - 1))
    assert shifts[-2] <= EASED_SHIFT_FLOOR < 10 * shifts[-2]


def test_a_step_cut_short_raises_the_shift():
    """After a step the line search cut below ``SHORT_STEP`` the shift goes tenfold up (from
    ``SHIFT_START``); after a longer one it is what the other rules give."""
    from ufl_smooth.untangle import SHIFT_START, SHORT_STEP, _after_step

    short = SHORT_STEP / 2
    assert _after_step(0.0, 0.0, short) == SHIFT_START
    assert _after_step(SHIFT_START, SHIFT_START / 10, short) == pytest.approx(10 * SHIFT_START)
    assert _after_step(SHIFT_START, SHIFT_START / 10, SHORT_STEP) == SHIFT_START / 10
    assert _after_step(SHIFT_START, 0.0, 1.0) == 0.0


@pytest.mark.mpi
@pytest.mark.parametrize("damping", [1.0, 0.25, 0.01])
def test_the_step_length_is_the_line_searchs_lambda(damping):
    """A damped Newton iteration on x^3 = 2 (one unknown per entry, spread over the ranks):
    ``untangle._StepLength`` measures each step's lambda, which is the damping."""
    from mpi4py import MPI
    from petsc4py import PETSc

    from ufl_smooth.options import options_scope
    from ufl_smooth.untangle import _StepLength

    comm = MPI.COMM_WORLD
    x = PETSc.Vec().createMPI((5, None), comm=comm)
    x.array[:] = 1.0 + 0.1 * np.arange(5) + comm.rank
    F, A = x.duplicate(), PETSc.Mat().createAIJ(((5, None), (5, None)), nnz=1, comm=comm)
    A.setUp()
    start, _ = A.getOwnershipRange()
    step_length, lambdas = _StepLength(), []

    def residual(snes, x, f):
        f.array[:] = x.array_r ** 3 - 2.0

    def jacobian(snes, x, J, P):
        lambdas.append(step_length(snes, x))
        for i, value in enumerate(x.array_r):
            J.setValue(start + i, start + i, 3.0 * value**2)
        J.assemble()

    snes = PETSc.SNES().create(comm)
    snes.setOptionsPrefix("step_length_test_")
    snes.setFunction(residual, F)
    snes.setJacobian(jacobian, A)
    with options_scope("step_length_test_", {"snes_type": "newtonls", "ksp_type": "preonly",
                                              "pc_type": "jacobi", "snes_max_it": 4,
                                              "snes_linesearch_type": "basic",
                                              "snes_linesearch_damping": damping}):
        snes.setFromOptions()
    snes.solve(None, x)
    for obj in (snes, A, F, x):
        obj.destroy()
    assert lambdas[0] is None and len(lambdas) == 4
    assert np.allclose(lambdas[1:], damping, rtol=1e-12, atol=0.0)


@pytest.mark.mpi
def test_a_polish_the_line_search_creeps_in_is_shifted(tmp_path_factory, monkeypatch):
    """gmsh's airfoil boundary layer in triangles (the polish from the paper stage's result,
    which folds): at p = 1 the exact Newton steps are far too long, and without the rule that
    raises the shift after a short step (nor the det limit, ``KEPT_DET``) the backtracking
    search accepts 1/1000 to 1/4 of each (the median 1/32 to 1/16) and the stage creeps. How
    long it creeps follows the rounding: 25 to 36 steps at p = 1 over 8 builds of the mesh
    (gmsh numbers it differently from run to run), 30 to 51 on 2 ranks. With the rule most
    steps are full ones and the stage takes 7 steps in every one of those runs. The input's
    worst cell, 0.06, would have the stage start shifted (``SHIFTED_START_BELOW``), which ends
    the creep too: that rule is off here, as this test is of the short-step rule."""
    from mpi4py import MPI

    import ufl_smooth
    from ufl_smooth import corpus, untangle
    from ufl_smooth.io import read_mesh

    folder = MPI.COMM_WORLD.bcast(str(tmp_path_factory.mktemp("airfoil"))
                                  if MPI.COMM_WORLD.rank == 0 else None)
    name = "airfoil-layer-triangles"
    path = corpus.build(name, folder, **corpus.SMALL[name]).path
    accepted = []  # the line search's lambda of each accepted Newton step after the first
    after_step, short = untangle._after_step, untangle.SHORT_STEP

    def recorded(before, eased, lam):
        accepted.append(lam)
        return after_step(before, eased, lam)

    def first_solve():
        """Newton steps and the median accepted lambda of the polish's p = 1 solve."""
        accepted.clear()
        result = ufl_smooth.smooth(read_mesh(path).mesh)
        assert result.converged and result.quality_after["inverted_cells"] == 0
        assert result.quality_after["worst_shape"] > result.quality_before["worst_shape"]
        polish = next(s for s in result.stages if s["stage"].startswith("polish"))
        steps = polish["exponents"][0]["iterations"]  # the paper stage records no lambda
        return steps, np.median(accepted[:steps - 1])

    monkeypatch.setattr(untangle, "_after_step", recorded)
    monkeypatch.setattr(untangle, "SHIFTED_START_BELOW", 0.0)
    shifted_steps, shifted_lambda = first_solve()
    monkeypatch.setattr(untangle, "SHORT_STEP", 0.0)
    monkeypatch.setattr(untangle._Parts, "step_within", lambda self, *args: 1.0)
    creeping_steps, creeping_lambda = first_solve()
    assert creeping_lambda < short < shifted_lambda
    assert 3 * shifted_steps <= creeping_steps
    assert shifted_steps < 15  # half improve's max_it


def _untangled_l_grid(tmp_path_factory):
    """The L grid just untangled (its worst cell 0.04), its orientation and conditions."""
    from mpi4py import MPI

    from ufl_smooth import corpus
    from ufl_smooth.coordinates import boundary_condition, coordinate_function
    from ufl_smooth.io import read_mesh
    from ufl_smooth.orientation import mesh_orientation
    from ufl_smooth.untangle import untangle

    folder = MPI.COMM_WORLD.bcast(str(tmp_path_factory.mktemp("lgrid"))
                                  if MPI.COMM_WORLD.rank == 0 else None)
    X = coordinate_function(read_mesh(corpus.build("l-tfi", folder).path).mesh)
    orientation, bcs = mesh_orientation(X), [boundary_condition(X)]
    untangle(X, bcs, orientation, max_it=3, until_valid=True)
    return X, bcs, orientation


@pytest.mark.mpi
def test_newton_converges_quadratically_after_a_shifted_start(tmp_path_factory):
    """The L grid just untangled: its worst cell is below ``SHIFTED_START_BELOW``, so the p = 1
    stage starts with the Hessian shift; eased after the accepted steps, the last steps are
    Newton's again: the gap to the minimum energy falls quadratically, not by a fixed factor."""
    from ufl_smooth.untangle import improve

    X, bcs, orientation = _untangled_l_grid(tmp_path_factory)
    record = improve(X, bcs, orientation, p=1.0, rtol=1e-10, linear_solver="lu")
    assert record.converged
    energies = np.array(record.energy_history)
    gaps = (energies[:-1] - energies[-1]) / energies[-1]
    gaps = gaps[gaps > 1e-14]  # beyond round-off
    rates = gaps[1:] / gaps[:-1]
    assert rates[-1] < 1e-3 and rates[-2] < 1e-2  # a fixed-factor rate would be ~0.85
    assert np.all(np.diff(rates[-3:]) < 0)


@pytest.mark.mpi
def test_a_poor_start_is_shifted_from_the_first_step(tmp_path_factory, monkeypatch):
    """Unshifted, the untangled L grid's first Newton direction at p = 1 (an indefinite
    Hessian) fails the line search, and the stage is retried with ``SHIFT_START`` from the
    same point. Started with that shift, the stage takes the same steps to the same nodes
    without the rejected direction: one linear solve fewer. The record's linear solves count
    the rejected direction too: as many as MUMPS's solves (one KSP iteration each)."""
    from petsc4py import PETSc

    from ufl_smooth import untangle
    from ufl_smooth.untangle import improve

    X, bcs, orientation = _untangled_l_grid(tmp_path_factory)
    start = X.x.array.copy()
    shifted = improve(X, bcs, orientation, p=1.0, rtol=1e-10, linear_solver="lu")
    x_shifted, X.x.array[:] = X.x.array.copy(), start
    monkeypatch.setattr(untangle, "SHIFTED_START_BELOW", 0.0)
    unshifted = improve(X, bcs, orientation, p=1.0, rtol=1e-10, linear_solver="lu")
    failed = PETSc.SNES.ConvergedReason.DIVERGED_LINE_SEARCH
    assert unshifted.reasons[0] == failed and failed not in shifted.reasons
    assert shifted.converged and unshifted.converged
    assert shifted.iterations == unshifted.iterations
    assert shifted.linear_solves == shifted.linear_iterations == shifted.iterations
    assert unshifted.linear_solves == unshifted.linear_iterations == unshifted.iterations + 1
    assert np.allclose(x_shifted, X.x.array, rtol=0.0, atol=1e-12)


@pytest.mark.mpi
def test_the_polish_is_skipped_where_every_cell_is_ideal():
    """On a perturbed square the paper's stage ends at the uniform grid (to its tolerance): no
    cell is left for the polish to lift, so it does not run, and the result holds the contract.
    Near ideal, the stage does not stop early as the polish's start (``smooth.polish_start``):
    it runs to its rtol."""
    import ufl_smooth

    result = ufl_smooth.smooth(gallery.perturbed_square(11, amplitude=0.3, seed=3))
    stages = {s["stage"]: s for s in result.stages}
    polish = stages["polish from the result"]
    assert result.converged and polish["skipped"] and polish["iterations"] == 0
    assert list(stages) == ["paper", "polish from the result"]
    assert stages["paper"]["worst_shape"] >= 1.0 - 1e-6
    assert result.residual_history[-1] <= 1e-6 * result.residual_history[0]
    assert result.quality_after["worst_shape"] >= 1.0 - 1e-6


@pytest.mark.mpi
def test_the_polish_runs_where_a_cell_is_not_ideal():
    import ufl_smooth

    result = ufl_smooth.smooth(gallery.annulus(6, cell="triangle"))
    polish = {s["stage"]: s for s in result.stages}["polish from the result"]
    assert "skipped" not in polish and polish["iterations"] > 0


@pytest.mark.mpi
def test_the_polish_is_skipped_where_the_boundary_holds_the_worst_cell():
    """After the paper's stage the swan's worst cell and smallest angle are at a corner whose
    node and both neighbours are on the boundary: the polish cannot lift them, so it does not
    run, and the result is the paper's stage's (continued to its rtol)."""
    import ufl_smooth
    from ufl_smooth.smooth import WORST_HELD

    result = ufl_smooth.smooth(gallery.swan(21))
    stages = {s["stage"]: s for s in result.stages}
    paper, polish = stages["paper continued"], stages["polish from the result"]
    assert result.converged and polish["iterations"] == 0
    assert polish["skipped"] == WORST_HELD
    assert result.quality_after == {k: paper[k] for k in result.quality_after}


@pytest.mark.mpi
def test_the_continuation_ends_where_the_worst_cell_stays_put():
    """Polished all the same, the swan's held worst cell ends the continuation in p after
    two still stages (of 1, 2, 4, 8, 16)."""
    import ufl_smooth
    from ufl_smooth.coordinates import boundary_condition
    from ufl_smooth.orientation import mesh_orientation
    from ufl_smooth.untangle import WORST_STILL, improve

    result = ufl_smooth.smooth(gallery.swan(21))
    X = result.coordinates
    before = result.quality_after["worst_shape"]
    record = improve(X, [boundary_condition(X)], mesh_orientation(X), p=16.0, rtol=1e-3,
                     watch_worst=True)
    worst = [stage["worst"] for stage in record.exponents]
    assert len(worst) == 2 and record.iterations > 0
    assert all(abs(w - before) <= WORST_STILL * before for w in worst)


def _graded_quarter_annulus(n: int = 20, growth: float = 1.25):
    """A quarter annulus of radii 1 and 2, its radial cells growing by ``growth`` outwards."""
    from mpi4py import MPI

    from ufl_smooth.meshes import create_mesh, structured_quads

    spacing = growth ** np.arange(n - 1)
    r = 1.0 + np.concatenate([[0.0], np.cumsum(spacing / spacing.sum())])
    R, theta = np.meshgrid(r, np.linspace(0.0, np.pi / 2, n), indexing="xy")
    x = np.stack([(R * np.cos(theta)).ravel(), (R * np.sin(theta)).ravel()], axis=1)
    return create_mesh(MPI.COMM_WORLD, structured_quads(n, n), x, "quadrilateral", 1)


@pytest.mark.mpi
def test_a_near_ideal_input_is_not_polished_from_the_result():
    """The graded annular sectors are all near ideal, the paper's stage is not (it evens out
    the radial spacing): no polish of its result runs, and the input is returned."""
    import ufl_smooth
    from ufl_smooth.smooth import POLISH_HELD_GAIN

    result = ufl_smooth.smooth(_graded_quarter_annulus())
    stages = {s["stage"]: s for s in result.stages}
    assert result.quality_before["worst_shape"] >= 1.0 - POLISH_HELD_GAIN
    assert stages["paper"]["worst_shape"] < 1.0 - POLISH_HELD_GAIN
    assert list(stages) == ["paper", "polish from the input"]
    assert result.converged and result.quality_after == result.quality_before


CONTINUATION_MESHES = pytest.mark.parametrize(
    "mesh", [lambda: gallery.perturbed_square(9, amplitude=0.25, seed=5),
             lambda: gallery.annulus(6, cell="triangle")],
    ids=["perturbed-quads", "annulus-triangles"])


def polished_with(mesh, monkeypatch, name: str, values) -> tuple[list, list]:
    """``improve(p=8, rtol=1e-10)`` of ``mesh`` with ``untangle.<name>`` at each value in turn:
    the records and the nodes."""
    from ufl_smooth import untangle

    nodes, records = [], []
    for value in values:
        monkeypatch.setattr(untangle, name, value)
        X, bc, orientation = setup(mesh)
        records.append(untangle.improve(X, [bc], orientation, p=8.0, rtol=1e-10))
        nodes.append(X.x.array.copy())
    return records, nodes


@pytest.mark.mpi
@CONTINUATION_MESHES
def test_early_stages_stopped_sooner_reach_the_same_minimiser(mesh, monkeypatch):
    """The continuation's stages before the last only give the next its start: stopped at
    ``CONTINUATION_RTOL`` instead of the last stage's rtol, they lead to the same minimiser of
    sum w^p in fewer Newton steps."""
    from helpers import max_over_ranks

    from ufl_smooth import untangle

    monkeypatch.setattr(untangle, "SECANT_STEPS", ())  # one change of the path at a time
    (tight, loose), nodes = polished_with(mesh(), monkeypatch, "CONTINUATION_RTOL",
                                          (0.0, untangle.CONTINUATION_RTOL))
    assert tight.converged and loose.converged
    assert loose.iterations < tight.iterations
    assert max_over_ranks(np.abs(nodes[1] - nodes[0]).max()) <= 1e-10  # the domains' size ~1


@pytest.mark.mpi
@CONTINUATION_MESHES
def test_secant_predictor_changes_the_start_not_the_minimiser(mesh, monkeypatch):
    """From the third stage on a stage may start on the secant through the last two stages'
    ends (``SECANT_STEPS``): the same minimiser of sum w^p as from the last end, and the
    predicted starts are taken."""
    from helpers import max_over_ranks

    from ufl_smooth import untangle

    (plain, predicted), nodes = polished_with(mesh(), monkeypatch, "SECANT_STEPS",
                                              ((), untangle.SECANT_STEPS))
    assert plain.converged and predicted.converged
    assert [e["secant"] for e in plain.exponents] == [0.0] * 4
    secants = [e["secant"] for e in predicted.exponents]
    assert secants[:2] == [0.0, 0.0] and any(a > 0 for a in secants[2:])
    assert predicted.inverted_cells == 0
    energies = plain.energy_history[-1], predicted.energy_history[-1]
    assert abs(energies[1] - energies[0]) <= 2e-14 * energies[0]
    # Both end at the energy's round-off (a step lowering it by 1e-14 of itself): that allows
    # sqrt(2e-14 E / lambda_min) of the minimiser, 3.6e-7 on the annulus (E = 442, the least
    # eigenvalue of the Hessian 66); measured 2.7e-10 there and 2.9e-13 on the quads.
    assert max_over_ranks(np.abs(nodes[1] - nodes[0]).max()) <= 1e-9


@pytest.mark.mpi
def test_smoothed_aggregation_changes_the_path_not_the_minimiser(monkeypatch):
    """Above ``SMOOTHED_AGGREGATION_FROM`` unknowns the polish's GAMG smooths its prolongator
    (``pc_gamg_agg_nsmooths`` 1): the same minimiser of sum w^p as with plain aggregation."""
    from helpers import max_over_ranks

    from ufl_smooth import untangle

    configure, used = untangle._configure, []

    def spy(system, snes, point, energy, prefix, options, *args, **kwargs):
        used.append(options.get("pc_gamg_agg_nsmooths"))
        return configure(system, snes, point, energy, prefix, options, *args, **kwargs)

    monkeypatch.setattr(untangle, "_configure", spy)
    mesh = gallery.perturbed_square(24, amplitude=0.25, seed=7)
    nodes = []
    for limit in (10**9, 0):
        monkeypatch.setattr(untangle, "SMOOTHED_AGGREGATION_FROM", limit)
        X, bc, orientation = setup(mesh)
        record = untangle.improve(X, [bc], orientation, p=8.0, rtol=1e-10,
                                  linear_solver="krylov")
        assert record.converged
        nodes.append(X.x.array.copy())
    assert used == [0, 1]
    # both stop at 1e-10 of the residual; the nodes then agree to that times the Hessian's
    # condition (about 24^2): measured 1.7e-9 serially, 2.5e-9 on 2 ranks
    assert max_over_ranks(np.abs(nodes[1] - nodes[0]).max()) <= 1e-10 * 24**2


@pytest.mark.mpi
def test_a_stall_far_from_the_minimiser_is_a_failed_line_search(tmp_path_factory, monkeypatch):
    """gmsh's DFG channel in order-2 quads: after a step KEPT_DET cut to 1/16 the line search
    of the polish's p = 1 stage takes next to nothing (the energy moves by 1e-16 of itself at
    0.79 of the stage's first residual, where the Newton direction promised a decrease: |F .
    y| above ``STALL_SLOPE`` of the energy). That is no round-off stall: the stage is retried
    with a larger shift instead of ending there, and no stage here ends as converged by a
    stall above ``CONTINUATION_RTOL`` of its first residual."""
    from mpi4py import MPI
    from petsc4py import PETSc

    import ufl_smooth
    from ufl_smooth import corpus, untangle
    from ufl_smooth.io import read_mesh

    folder = MPI.COMM_WORLD.bcast(str(tmp_path_factory.mktemp("dfg"))
                                  if MPI.COMM_WORLD.rank == 0 else None)
    name = "dfg-quads-p2"
    path = corpus.build(name, folder, **corpus.SMALL.get(name, {})).path
    ends = []  # (||F|| / ||F0||, whether the energy stalled, the reason returned)
    converged = untangle._Tracker.converged

    def spy(self, snes, it, norms):
        previous = self.previous
        reason = converged(self, snes, it, norms)
        if it and reason != PETSc.SNES.ConvergedReason.ITERATING:
            stalled = abs(previous - self.previous) <= 1e-14 * abs(self.previous)
            ends.append((norms[2] / self.fnorm0, stalled, reason))
        return reason

    monkeypatch.setattr(untangle._Tracker, "converged", spy)
    result = ufl_smooth.smooth(read_mesh(path).mesh)
    assert result.converged and result.quality_after["inverted_cells"] == 0
    assert result.quality_after["worst_shape"] > result.quality_before["worst_shape"]
    failed = PETSc.SNES.ConvergedReason.DIVERGED_LINE_SEARCH
    assert any(stalled and reason == failed and relative > untangle.CONTINUATION_RTOL
               for relative, stalled, reason in ends)
    for relative, stalled, reason in ends:
        if reason == PETSc.SNES.ConvergedReason.CONVERGED_SNORM_RELATIVE:
            assert stalled and relative <= untangle.CONTINUATION_RTOL
