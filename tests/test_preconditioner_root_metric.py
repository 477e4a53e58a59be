"""PicardSquared with the Newton steps' Picard solves built from the metric's fourth root."""

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from helpers import max_over_ranks, mumps_lu, nodes_by_input_index, smoothing_problem
from mpi4py import MPI
from petsc4py import PETSc
from ufl_smooth.forms.harmonic_map import (
    conductivity,
    matrix_sqrt,
    quadrature_degree,
    residual,
    target_metric,
)

import ufl_smooth
from ufl_smooth import gallery, preconditioner
from ufl_smooth.meshes import create_mesh, structured_quads
from ufl_smooth.preconditioner import root_metric_picard_form


def stretched_annulus(n: int, ratio: float = 100.0):
    """Quarter annulus (radii 1, 2), n x n corners, first radial cell 1/ratio of the mean."""
    q = 2.0
    for _ in range(200):  # fixed point of q: h0 (q^(n-1) - 1) / (q - 1) = 1, h0 = 1/(ratio (n-1))
        q = (1.0 + (q - 1.0) * ratio * (n - 1)) ** (1.0 / (n - 1))
    spacing = q ** np.arange(n - 1)
    r = 1.0 + np.concatenate([[0.0], np.cumsum(spacing / spacing.sum())])
    R, theta = np.meshgrid(r, np.linspace(0.0, np.pi / 2, n), indexing="xy")
    x = np.stack([(R * np.cos(theta)).ravel(), (R * np.sin(theta)).ravel()], axis=1)
    return create_mesh(MPI.COMM_WORLD, structured_quads(n, n), x, "quadrilateral")


def test_matrix_sqrt_squares_to_the_matrix():
    """The closed-form root of a 2 x 2 SPD matrix, evaluated by dolfinx: S S = G, S = S^T."""
    mesh = dolfinx.mesh.create_unit_square(MPI.COMM_SELF, 1, 1)
    rng = np.random.default_rng(3)
    for _ in range(5):
        A = rng.normal(size=(2, 2))
        G = A @ A.T + 0.1 * np.eye(2)
        S = matrix_sqrt(dolfinx.fem.Constant(mesh, G))
        expression = dolfinx.fem.Expression(S, np.zeros((1, 2)))
        root = expression.eval(mesh, np.array([0], dtype=np.int32)).reshape(2, 2)
        assert np.allclose(root @ root, G, rtol=1e-13, atol=1e-13)
        assert np.allclose(root, root.T, atol=1e-14)
        assert np.all(np.linalg.eigvalsh(root) > 0)


def newton_operators(mesh):
    """(problem, J, K) at the input mesh, neighbour target: the stored Newton Jacobian."""
    smoothing, X, bc = smoothing_problem(mesh)
    F = X.x.petsc_vec.duplicate()
    smoothing.solver.computeFunction(X.x.petsc_vec, F)
    smoothing.solver.computeJacobian(X.x.petsc_vec, smoothing.A)
    F.destroy()
    return smoothing, X, bc


def fourth_root_picard(smoothing, X, bc) -> PETSc.Mat:
    """The Picard matrix of G^(1/4), G = T^T T, the root taken by numpy per cell (DG0)."""
    T = smoothing.T.x.array.reshape(-1, 2, 2)
    values, vectors = np.linalg.eigh(np.einsum("cki,ckj->cij", T, T))
    root = np.einsum("cik,ck,cjk->cij", vectors, values**0.25, vectors)
    R = dolfinx.fem.Function(smoothing.T.function_space)
    R.x.array[:] = root.ravel()
    mesh = X.function_space.mesh
    degree = quadrature_degree(mesh.basix_cell().name, 1)
    F = residual(X, ufl.TestFunction(X.function_space), conductivity(R), degree)
    K = dolfinx.fem.petsc.assemble_matrix(dolfinx.fem.form(ufl.derivative(F, X)), bcs=[bc])
    K.assemble()
    return K


def component_solve(K_s: PETSc.Mat, b: PETSc.Vec, components) -> PETSc.Vec:
    """K_s^-1 applied to each component of b, by MUMPS LU."""
    lu = mumps_lu(K_s)
    x = b.duplicate()
    for component in components:
        b_c, x_c = b.getSubVector(component), x.getSubVector(component)
        lu.solve(b_c, x_c)
        b.restoreSubVector(component, b_c)
        x.restoreSubVector(component, x_c)
    lu.destroy()
    return x


@pytest.mark.mpi
def test_root_metric_pc_is_its_definition():
    """P^-1 b = K_r^-1 D K_r^-1 b (exact inner solves), K_r of G^(1/4), D from K_r and J."""
    smoothing, X, bc = newton_operators(stretched_annulus(9))
    J, K = smoothing.A, smoothing.K
    mesh = X.function_space.mesh
    G = target_metric(smoothing.T, "gram")
    form = root_metric_picard_form(X, G, quadrature_degree(mesh.basix_cell().name, 1))
    prefix = "test_root_metric_"
    database = PETSc.Options(prefix)
    database["picard_pc_type"] = "lu"
    database["picard_pc_factor_mat_solver_type"] = "mumps"
    context = preconditioner.PicardSquared()
    context.use_root_metric(lambda: form, [bc])
    context.root_metric = True
    pc = PETSc.PC().createPython(context, comm=mesh.comm)
    pc.setOptionsPrefix(prefix)
    pc.setOperators(J, K)
    try:
        pc.setUp()
        b = J.createVecLeft()
        b.setRandom(PETSc.Random().create(mesh.comm))
        applied = b.duplicate()
        pc.apply(b, applied)

        K_r = fourth_root_picard(smoothing, X, bc)
        start, end = K_r.getOwnershipRange()
        components = [PETSc.IS().createStride((end - start) // 2, start + c, 2, comm=mesh.comm)
                      for c in range(2)]
        indptr, _, values = K_r.getValuesCSR()
        squares = np.add.reduceat(values**2, indptr[:-1])
        scale = squares / np.abs(J.getDiagonal().array_r)
        log_mean = mesh.comm.allreduce(np.log(scale).sum()) / K_r.getSize()[0]
        K_s = K_r.createSubMatrix(components[0], components[0])
        expected = component_solve(K_s, b, components)
        expected.array[:] *= scale / np.exp(log_mean)
        expected = component_solve(K_s, expected, components)
        expected.axpy(-1.0, applied)
        assert expected.norm() <= 1e-9 * applied.norm()
        # not K's own PC: the root metric changed the application
        context.root_metric = False
        context.setUp(pc)  # (PETSc would not set up again: its operators did not change)
        plain = b.duplicate()
        pc.apply(b, plain)
        plain.axpy(-1.0, applied)
        assert plain.norm() > 1e-3 * applied.norm()
    finally:
        pc.destroy()
        for key in ("picard_pc_type", "picard_pc_factor_mat_solver_type"):
            del database[key]
        smoothing.destroy()


def test_root_metric_is_k_in_3d_and_when_switched_off(monkeypatch):
    """No closed-form root in 3D, and METRIC_ROOTS = 0: no form, the PC keeps K."""
    mesh = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 2, 2,
                                           dolfinx.mesh.CellType.quadrilateral)
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 1, (2,)))
    X = dolfinx.fem.Function(V)
    assert root_metric_picard_form(X, ufl.Identity(3), 2) is None
    monkeypatch.setattr(preconditioner, "METRIC_ROOTS", 0)
    assert root_metric_picard_form(X, ufl.Identity(2), 2) is None


@pytest.mark.mpi
@pytest.mark.parametrize(("forced", "n"), [(True, 41), (False, 101), (None, 41)],
                         ids=["root-from-start", "switch", "anisotropy-rule"])
def test_newton_krylov_with_the_root_metric_reaches_lus_mesh(monkeypatch, forced, n):
    """Boundary layer, LU switch off: Newton converges with the root metric, to LU's mesh.

    (With ``pc_picard_root_metric`` false the PC takes it after its first slow solve, which
    the 1e4-cell grid has: 22 GMRES iterations for one digit; without the option the
    anisotropy rule takes it from the first Newton step.)
    """
    mesh = stretched_annulus(n)
    lu = ufl_smooth.smooth(mesh, method="paper", linear_solver="lu", rtol=1e-10)
    monkeypatch.setattr(preconditioner, "DIRECT_MAX_UNKNOWNS", 0)
    used = []
    original = preconditioner.PicardSquared._newton_picard

    def counted(self):
        used.append(1)
        return original(self)

    monkeypatch.setattr(preconditioner.PicardSquared, "_newton_picard", counted)
    options = {} if forced is None else {"pc_picard_root_metric": forced}
    krylov = ufl_smooth.smooth(mesh, method="paper", linear_solver="krylov", rtol=1e-10,
                               petsc_options=options)
    assert lu.converged and krylov.converged and krylov.inverted_cells_after == 0
    assert used  # the switch, too, took the root metric on this grid
    difference = nodes_by_input_index(krylov.mesh) - nodes_by_input_index(lu.mesh)
    assert max_over_ranks(np.abs(difference).max()) < 1e-8


@pytest.mark.mpi
def test_anisotropic_metric_counts_the_cells_above_the_ratio(monkeypatch):
    """The rule's count against numpy's eigenvalues of G = T^T T, gathered over all ranks."""
    mesh = stretched_annulus(9)
    smoothing, X, bc = smoothing_problem(mesh)
    try:
        owned = mesh.topology.index_map(2).size_local
        T = smoothing.T.x.array.reshape(-1, 2, 2)[:owned]  # owned cells' dofs come first
        eigenvalues = np.linalg.eigvalsh(np.einsum("cki,ckj->cij", T, T))
        ratios = np.concatenate(mesh.comm.allgather(eigenvalues[:, 1] / eigenvalues[:, 0]))
        G = target_metric(smoothing.T, "gram")
        assert preconditioner.anisotropic_metric(G, mesh)  # a stretched boundary layer
        # thresholds halfway (in log) between distinct ratios: no cell is near one
        levels = np.unique(np.round(np.log(ratios), 6))
        assert len(levels) > 4
        for threshold in np.exp(0.5 * (levels[1:] + levels[:-1]))[::2]:
            monkeypatch.setattr(preconditioner, "ROOT_METRIC_ANISOTROPY", threshold)
            share = np.count_nonzero(ratios > threshold) / len(ratios)
            for rule_share, expected in ((share - 0.01, True), (share + 0.01, False)):
                monkeypatch.setattr(preconditioner, "ROOT_METRIC_SHARE", rule_share)
                assert preconditioner.anisotropic_metric(G, mesh) == expected
    finally:
        smoothing.destroy()
    assert not preconditioner.anisotropic_metric(ufl.Identity(3), mesh)  # no root in 3D


@pytest.mark.mpi
def test_the_nearly_uniform_squares_keep_k():
    """The perturbed squares' target is nearly isotropic: no root metric from the first step."""
    smoothing, X, bc = smoothing_problem(gallery.perturbed_square(17, amplitude=0.2))
    try:
        mesh = X.function_space.mesh
        assert not preconditioner.anisotropic_metric(target_metric(smoothing.T, "gram"), mesh)
    finally:
        smoothing.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize(("mesh", "inner"), [
    (lambda: stretched_annulus(21), ("gamg", 3)),  # strongly anisotropic: the stronger V-cycle
    (lambda: gallery.perturbed_square(15, order=2), ("cholesky", None)),  # degree 2: factored
    (lambda: gallery.perturbed_square(21), ("gamg", 2)),  # nearly isotropic, degree 1
], ids=["anisotropic", "degree-2", "isotropic"])
def test_inner_solves_by_the_rule_reach_lus_mesh(monkeypatch, mesh, inner):
    """The inner solver by ``inner_defaults``; Newton-Krylov reaches LU's mesh with it."""
    mesh = mesh()
    inner_solvers = []
    original = preconditioner.PicardSquared.setUp

    def spied(self, pc):
        original(self, pc)
        inner = self._inner.getPC()
        sweeps = (inner.getMGSmoother(inner.getMGLevels() - 1).getTolerances()[3]
                  if inner.getType() == "gamg" else None)
        inner_solvers.append((inner.getType(), sweeps))

    lu = ufl_smooth.smooth(mesh, method="paper", linear_solver="lu", rtol=1e-10)
    monkeypatch.setattr(preconditioner, "DIRECT_MAX_UNKNOWNS", 0)  # no LU of J
    monkeypatch.setattr(preconditioner.PicardSquared, "setUp", spied)
    krylov = ufl_smooth.smooth(mesh, method="paper", linear_solver="krylov", rtol=1e-10)
    assert lu.converged and krylov.converged and krylov.inverted_cells_after == 0
    assert inner_solvers and set(inner_solvers) == {inner}
    difference = nodes_by_input_index(krylov.mesh) - nodes_by_input_index(lu.mesh)
    assert max_over_ranks(np.abs(difference).max()) < 1e-8
    # an isotropic metric: factored on degree 2 only; above the cap on the nodes never
    isotropic = (1.0 + ufl.SpatialCoordinate(mesh)[0] ** 2) * ufl.Identity(2)
    degree_2 = mesh.geometry.cmaps[0].degree == 2
    factored = preconditioner.INNER_DIRECT
    assert (preconditioner.inner_defaults(isotropic, mesh) == factored) == degree_2
    monkeypatch.setattr(preconditioner, "INNER_DIRECT_MAX_NODES", 0)
    assert preconditioner.inner_defaults(isotropic, mesh) == preconditioner.INNER_DEFAULTS


def _gmres_with_inner(smoothing, X, bc, root: bool, given: dict):
    """(GMRES iterations (200 without convergence), J dx = b's error against LU, rows of
    GAMG's first coarse level, SOR sweeps, options left) of PicardSquared with (``root``) or
    without the root metric from the first Newton step and its stronger V-cycle."""
    J, K = smoothing.A, smoothing.K
    mesh = X.function_space.mesh
    G = target_metric(smoothing.T, "gram")
    form = root_metric_picard_form(X, G, quadrature_degree(mesh.basix_cell().name, 1))
    prefix = "test_root_inner_"
    database = PETSc.Options(prefix)
    for key, value in given.items():
        database[key] = value
    context = preconditioner.PicardSquared()
    context.use_root_metric(lambda: form, [bc], first_step=root)
    if root:  # as inner_defaults gives it on a strongly anisotropic target
        context.inner_defaults = preconditioner.INNER_DEFAULTS | preconditioner.ANISOTROPIC_V_CYCLE
    ksp = PETSc.KSP().create(mesh.comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setType("gmres")
    ksp.setPCSide(PETSc.PC.Side.RIGHT)
    ksp.setGMRESRestart(200)
    ksp.setTolerances(rtol=1e-8, max_it=200)
    ksp.getPC().setType("python")
    ksp.getPC().setPythonContext(context)
    ksp.setOperators(J, K)
    random = PETSc.Random().create(mesh.comm)
    b = J.createVecLeft()
    b.setRandom(random)
    dx, dx_lu = b.duplicate(), b.duplicate()
    try:
        ksp.solve(b, dx)
        lu = mumps_lu(J)
        lu.solve(b, dx_lu)
        lu.destroy()
        dx.axpy(-1.0, dx_lu)
        gamg = context._inner.getPC()
        levels = gamg.getMGLevels()
        sweeps = gamg.getMGSmoother(levels - 1).getTolerances()[3]
        first_coarse = gamg.getMGSmoother(levels - 2).getOperators()[0].getSize()[0]
        return (ksp.getIterationNumber(), dx.norm() / dx_lu.norm(), first_coarse, sweeps,
                sorted(key for key in PETSc.Options().getAll() if key.startswith(prefix)
                       and key[len(prefix):] not in given))
    finally:
        for obj in (ksp, random, b, dx, dx_lu):
            obj.destroy()
        for key in given:
            del database[key]


@pytest.mark.mpi
def test_root_metric_inner_v_cycle_is_stronger_and_yields_to_user_options():
    """The stronger V-cycle coarsens without PETSc's aggressive first level and smooths three
    times (ANISOTROPIC_V_CYCLE); the user's ``picard_`` options win; INNER_DEFAULTS has two
    sweeps; no option is left behind. On this stretched annulus the stronger V-cycle reaches
    LU's solution in fewer GMRES iterations (measured: 123, the old one not in 200 serially,
    161 on 2 ranks)."""
    smoothing, X, bc = newton_operators(stretched_annulus(161))
    old = {"picard_pc_gamg_aggressive_coarsening": 1, "picard_mg_levels_ksp_max_it": 2}
    try:
        root = _gmres_with_inner(smoothing, X, bc, True, {})
        root_old = _gmres_with_inner(smoothing, X, bc, True, old)
        plain = _gmres_with_inner(smoothing, X, bc, False, {})
    finally:
        smoothing.destroy()
    assert root[0] < root_old[0] and root[1] <= 1e-6, (root, root_old)
    assert root[4] == root_old[4] == plain[4] == []
    assert (root[3], root_old[3], plain[3]) == (3, 2, 2)
    assert root[2] > 1.5 * root_old[2]  # aggressive coarsening: a far smaller first level
    assert root_old[2] == plain[2]
