"""The linear solvers of the Newton steps: MUMPS LU, and GMRES with the PicardSquared PC."""

import numpy as np
import pytest
from helpers import max_over_ranks, mumps_lu, nodes_by_input_index, smoothing_problem
from mpi4py import MPI
from petsc4py import PETSc

import ufl_smooth
from ufl_smooth import gallery, options, preconditioner
from ufl_smooth.meshes import create_mesh, structured_quads
from ufl_smooth.options import linear_solver_options

Q2_ANNULUS = {"order": 2, "cell": "quadrilateral"}


def newton_system(mesh):
    """(problem, F, J, K) at the input mesh, neighbour target."""
    smoothing, X, _ = smoothing_problem(mesh)
    F = X.x.petsc_vec.duplicate()
    smoothing.solver.computeFunction(X.x.petsc_vec, F)
    smoothing.solver.computeJacobian(X.x.petsc_vec, smoothing.A)
    return smoothing, F, smoothing.A, smoothing.K


def solve(J, K, F, options: dict) -> tuple[PETSc.Vec, int]:
    """Solve J dx = F with the PicardSquared PC built on K; returns (dx, iterations)."""
    prefix = "test_krylov_"
    database = PETSc.Options(prefix)
    options = {"ksp_type": "gmres", "ksp_pc_side": "right", "ksp_gmres_restart": 200,
               "ksp_rtol": 1e-10, "ksp_max_it": 200, "pc_type": "python",
               "pc_python_type": "ufl_smooth.preconditioner.PicardSquared"} | options
    for key, value in options.items():
        database[key] = value
    ksp = PETSc.KSP().create(F.comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(J, K)
    ksp.setFromOptions()
    dx = F.duplicate()
    ksp.solve(F, dx)
    assert ksp.getConvergedReason() > 0
    iterations = ksp.getIterationNumber()
    ksp.destroy()
    for key in options:
        del database[key]
    return dx, iterations


@pytest.mark.mpi
@pytest.mark.parametrize("build", [lambda: gallery.perturbed_square(13),
                                   lambda: gallery.annulus(3, **Q2_ANNULUS)], ids=["Q1", "Q2"])
def test_picard_matrix_is_one_block_per_component(build):
    """PicardSquared relies on K = K_s (x) I: equal x-x and y-y blocks, no x-y coupling."""
    smoothing, _, _, K = newton_system(build())
    start, end = K.getOwnershipRange()
    xs, ys = (PETSc.IS().createStride((end - start) // 2, start + c, 2, comm=K.comm)
              for c in (0, 1))
    K_xx, K_yy, K_xy = (K.createSubMatrix(a, b) for a, b in [(xs, xs), (ys, ys), (xs, ys)])
    assert K_xx.norm() > 0
    K_yy.axpy(-1.0, K_xx)
    assert K_yy.norm() <= 1e-13 * K_xx.norm()
    assert K_xy.norm() == 0.0
    smoothing.destroy()


@pytest.mark.mpi
def test_picard_squared_solves_the_exact_newton_system():
    """GMRES + PicardSquared gives LU's Newton step, where GMRES + GAMG on J does not."""
    smoothing, F, J, K = newton_system(gallery.perturbed_square(41))
    dx, _ = solve(J, K, F, {})
    lu = mumps_lu(J)
    dx_lu = F.duplicate()
    lu.solve(F, dx_lu)
    dx.axpy(-1.0, dx_lu)
    assert dx.norm() <= 1e-7 * dx_lu.norm()
    lu.destroy()
    smoothing.destroy()


@pytest.mark.mpi
def test_picard_squared_iterations_barely_grow_with_the_mesh():
    """With exact inner solves, halving h adds few GMRES iterations (J ~ K D^-1 K)."""
    counts = []
    for n in (21, 41):
        smoothing, F, J, K = newton_system(gallery.perturbed_square(n))
        counts.append(solve(J, K, F, {"picard_ksp_type": "preonly", "picard_pc_type": "lu",
                                      "picard_pc_factor_mat_solver_type": "mumps"})[1])
        smoothing.destroy()
    assert counts[1] <= 1.5 * counts[0], counts


@pytest.mark.mpi
@pytest.mark.parametrize("build", [lambda: gallery.perturbed_square(41),
                                   lambda: gallery.annulus(4, **Q2_ANNULUS)], ids=["Q1", "Q2"])
def test_krylov_smoothing_matches_lu(build):
    """Both linear solvers reach the same mesh; in parallel this is also serial == 2 ranks."""
    mesh = build()
    results = [ufl_smooth.smooth(mesh, method="paper", linear_solver=choice, rtol=1e-10)
               for choice in ("lu", "krylov")]
    assert [r.linear_solver for r in results] == ["lu-mumps", "gmres-picard-squared"]
    for result in results:
        assert result.converged and result.inverted_cells_after == 0
    lu, krylov = (nodes_by_input_index(r.mesh) for r in results)
    assert max_over_ranks(np.abs(krylov - lu).max()) < 1e-8


def test_linear_solver_by_size():
    """LU for small Newton systems, Krylov above the threshold; CG + GAMG for linear ones."""
    limit = options.NEWTON_KRYLOV_THRESHOLD
    assert linear_solver_options(True, limit, 1e-6)[0] == "lu-mumps"
    assert linear_solver_options(True, limit + 1, 1e-6)[0] == "gmres-picard-squared"
    assert linear_solver_options(True, 10**7, 1e-6, "lu")[0] == "lu-mumps"
    assert linear_solver_options(True, 10, 1e-6, "krylov")[0] == "gmres-picard-squared"
    assert linear_solver_options(False, 10**6, 1e-6)[0] == "cg-gamg"
    with pytest.raises(ValueError, match="unknown linear solver"):
        ufl_smooth.smooth(gallery.uniform_square(3), method="paper", linear_solver="qr")


def test_auto_falls_back_to_lu(monkeypatch):
    """When the Krylov path does not converge, ``auto`` starts again with LU."""
    monkeypatch.setattr(options, "NEWTON_KRYLOV_THRESHOLD", 0)
    monkeypatch.setitem(options.NEWTON_KRYLOV_OPTIONS, "ksp_max_it", 1)
    monkeypatch.setattr(preconditioner, "DIRECT_MAX_UNKNOWNS", 0)  # no switch to LU either
    result = ufl_smooth.smooth(gallery.perturbed_square(21), method="paper", max_it=6)
    assert result.converged
    assert result.linear_solver == "gmres-picard-squared, then lu-mumps"


def dome(n: int):
    """The graded dome x = s, y = t (1.5 - 0.5 cos 2 pi s), n x n corners."""
    s, t = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="xy")
    x = np.stack([s.ravel(), (t * (1.5 - 0.5 * np.cos(2 * np.pi * s))).ravel()], axis=1)
    return create_mesh(MPI.COMM_WORLD, structured_quads(n, n), x, "quadrilateral")


@pytest.mark.mpi
def test_slow_krylov_switches_to_lagged_lu_and_reaches_lus_mesh(monkeypatch):
    """On the graded dome K^-1 K^-1 is slow: the PC switches to the LU of J, same mesh as LU.

    (The root metric, which the anisotropy rule would take here from the first step, is off.)
    """
    factorizations = []
    original = preconditioner.PicardSquared._set_up_direct

    def counted(self, pc):
        original(self, pc)
        factorizations.append(self._since_factor == 1)  # 1: factored at this step

    monkeypatch.setattr(preconditioner.PicardSquared, "_set_up_direct", counted)
    mesh = dome(101)
    results = [ufl_smooth.smooth(mesh, method="paper", linear_solver=choice, rtol=1e-10,
                                 petsc_options={"pc_picard_root_metric": False})
               for choice in ("lu", "krylov")]
    assert all(r.converged for r in results)
    assert factorizations and factorizations[0]  # switched, and factored J first
    # reused in between: fewer factorizations than Newton steps on the LU path
    assert sum(factorizations) < len(factorizations)
    lu, krylov = (nodes_by_input_index(r.mesh) for r in results)
    assert max_over_ranks(np.abs(krylov - lu).max()) < 1e-8


@pytest.mark.mpi
def test_petsc_options_are_removed_after_a_run():
    """Options set for one run (Krylov included) do not leak into the next."""
    ufl_smooth.smooth(gallery.perturbed_square(11), method="paper", linear_solver="krylov")
    assert not [key for key in PETSc.Options().getAll() if key.startswith("ufl_smooth_")]


def _newton_record(monkeypatch, floor: bool):
    """(Newton steps, GMRES iterations per step, |F|/|F0| per step) of a Krylov paper run."""
    from ufl_smooth import forcing, problem

    if not floor:
        monkeypatch.setattr(forcing, "attach", lambda snes, state: None)
    iterations, residuals = [], []
    original = problem.SmoothingProblem.solve

    def solve(self):
        self.solver.getKSP().setMonitor(
            lambda ksp, its, rnorm: iterations.append(its) if its == 0 else
            iterations.__setitem__(-1, its))
        self.solver.setMonitor(lambda snes, its, fnorm: residuals.append(fnorm))
        try:
            return original(self)
        finally:
            self.solver.getKSP().cancelMonitor()
            self.solver.cancelMonitor()

    monkeypatch.setattr(problem.SmoothingProblem, "solve", solve)
    result = ufl_smooth.smooth(gallery.perturbed_square(41), method="paper",
                               linear_solver="krylov", rtol=1e-6)
    monkeypatch.undo()
    return result, iterations, np.array(residuals) / residuals[0]


@pytest.mark.mpi
def test_forcing_floor_stops_over_solving_the_last_newton_step(monkeypatch):
    """Kelley's floor on EW's forcing: the same Newton steps, the stop still met, fewer GMRES
    iterations (the last solve asks only the digits the stop needs)."""
    floored, iterations, relative = _newton_record(monkeypatch, floor=True)
    plain, plain_iterations, plain_relative = _newton_record(monkeypatch, floor=False)
    assert floored.converged and plain.converged
    assert floored.iterations == plain.iterations
    assert relative[-1] <= 1e-6 and relative[-2] > 1e-6
    assert sum(iterations) < sum(plain_iterations)
    assert iterations[-1] < plain_iterations[-1]
    # the steps before the last are EW's own (the floor is below EW's forcing there)
    assert iterations[:-1] == plain_iterations[:-1]
    assert np.allclose(relative[:-1], plain_relative[:-1], rtol=1e-8)


@pytest.mark.mpi
@pytest.mark.parametrize("build", [lambda: gallery.perturbed_square(13),
                                   lambda: gallery.annulus(4, **Q2_ANNULUS)], ids=["Q1", "Q2"])
def test_chain_rule_operator_is_the_stored_jacobian(build):
    """J v, J^T v and diag(J) of the unstored K + B M equal the stored J's."""
    from ufl_smooth.chain_rule import chain_rule_operator

    smoothing, F, J, K = newton_system(build())
    M = smoothing.solver.getJacobian()[2][2]["target"].M  # the callback's data
    operator = chain_rule_operator(K, smoothing._B, M)
    v = F.duplicate()
    v.setArray(np.sin(np.arange(*v.getOwnershipRange())))
    try:
        for method in ("mult", "multTranspose"):
            stored, applied = J.createVecLeft(), J.createVecLeft()
            getattr(J, method)(v, stored)
            getattr(operator, method)(v, applied)
            assert max_over_ranks(np.abs(applied.array - stored.array).max()) < 1e-12 * (
                max_over_ranks(np.abs(stored.array).max()))
        stored, applied = J.getDiagonal(), operator.getDiagonal()
        assert max_over_ranks(np.abs(applied.array - stored.array).max()) < 1e-12 * (
            max_over_ranks(np.abs(stored.array).max()))
        # the PC's stored copy for its LU (new, then refilled in place): J's own entries
        built = operator.getPythonContext().stored()
        for C in (built, operator.getPythonContext().stored(built)):
            difference = C.copy()
            difference.axpy(-1.0, J, PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
            assert difference.norm(PETSc.NormType.INFINITY) <= 1e-14 * J.norm(
                PETSc.NormType.INFINITY)
            difference.destroy()
        built.destroy()
    finally:
        operator.destroy()
        smoothing.destroy()


@pytest.mark.mpi
def test_newton_krylov_without_the_stored_jacobian_reaches_the_same_mesh(monkeypatch):
    """Above the PC's LU limit J is applied, not stored: the same steps and the same mesh."""
    from ufl_smooth import problem

    mesh = gallery.perturbed_square(41)
    stored = ufl_smooth.smooth(mesh, method="paper", linear_solver="krylov", rtol=1e-10)
    made = []
    monkeypatch.setattr(preconditioner, "DIRECT_MAX_UNKNOWNS", 0)
    real = problem.chain_rule_operator
    monkeypatch.setattr(problem, "chain_rule_operator",
                        lambda *args: made.append(1) or real(*args))
    applied = ufl_smooth.smooth(mesh, method="paper", linear_solver="krylov", rtol=1e-10)
    assert made and applied.converged and applied.iterations == stored.iterations
    difference = nodes_by_input_index(applied.mesh) - nodes_by_input_index(stored.mesh)
    assert max_over_ranks(np.abs(difference).max()) < 1e-10


def test_row_sums_of_a_csr_with_empty_rows():
    from ufl_smooth.chain_rule import row_sums

    indptr = np.array([0, 0, 2, 2, 3, 3])
    assert np.array_equal(row_sums(indptr, np.array([1.0, 2.0, 4.0])), [0, 3, 0, 4, 0])
    assert np.array_equal(row_sums(np.array([0, 0]), np.zeros(0)), [0])


@pytest.mark.mpi
@pytest.mark.parametrize("moved", [False, True], ids=["at-set-up", "moved"])
def test_first_jacobian_reuses_b_only_where_it_was_assembled(moved):
    """The first Newton Jacobian keeps the set-up's B = dF/dT only if X has not moved."""
    import dolfinx.fem.petsc
    from helpers import interior_perturbation

    smoothing, X, bc = smoothing_problem(gallery.perturbed_square(9))
    try:
        x = X.x.petsc_vec.copy()
        if moved:
            x.array[:] += 0.01 * interior_perturbation(X, bc)[: len(x.array)]
        smoothing.solver.computeJacobian(x, smoothing.A)
        B = smoothing.solver.getJacobian()[2][2]["B"]
        fresh = dolfinx.fem.petsc.assemble_matrix(smoothing.solver.getJacobian()[2][2]["dF_dT"],
                                                  bcs=[bc])
        fresh.assemble()
        fresh.axpy(-1.0, B)
        assert fresh.norm(PETSc.NormType.INFINITY) == 0.0  # B is the one at x
        fresh.destroy()
        x.destroy()
    finally:
        smoothing.destroy()


@pytest.mark.mpi
def test_sliding_paper_stage_with_krylov_stores_j_and_reaches_lus_mesh():
    """Sliding reduces J by a matrix product, so J is stored there: Krylov's mesh is LU's."""
    mesh = gallery.perturbed_square(21, amplitude=0.2)
    runs = [ufl_smooth.smooth(mesh, method="paper", sliding=True, linear_solver=choice,
                              rtol=1e-10) for choice in ("krylov", "lu")]
    assert all(r.converged for r in runs) and runs[0].linear_solver == "gmres-picard-squared"
    krylov, lu = (nodes_by_input_index(r.mesh) for r in runs)
    assert max_over_ranks(np.abs(krylov - lu).max()) < 1e-8
