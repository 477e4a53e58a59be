"""A scalable preconditioner for the exact Newton Jacobian: two Picard solves, P^-1 = K^-1 D K^-1.

Why it works: at a fixed target the flux of Eq. 33 is the cofactor of grad_xi X, whose
divergence vanishes (Piola), so in the Newton Jacobian J = K + (dF/dT) M the second-order
parts of the two terms cancel and J acts like K D^-1 K, a fourth-order operator (exactly
(1/4) K^2 in 1D). Neither GAMG nor ILU on J itself converges
(``benchmarks/bench_linear.py``), but K, the Picard matrix, is an SPD reference-space
diffusion with the same operator for x and y, which AMG solves well. So the preconditioner
applies K_s^-1 twice, K_s being the x-x block of K, to each coordinate component.
In a Picard step (J = K) it applies K_s^-1 once. Between the two solves a diagonal D
(:meth:`PicardSquared._set_scale`) makes diag(K D^-1 K) match diag(J): where the metric is
graded or stretched D is far from constant (on the 1e4-cell boundary layer without the LU
switch below: 15 to 42 GMRES iterations per Newton step, 8 steps, against 30 per step, capped,
and no convergence in 50 steps with D = I).

Used as a PETSc python PC on the pair (J, K); the inner solver has the options prefix
``<pc prefix>picard_`` (default: one GAMG V-cycle with SOR smoothing, ``INNER_DEFAULTS``; a
factorisation or a stronger V-cycle where :func:`inner_defaults` says).

Where the metric varies strongly (graded and stretched grids) J is far from K D K with a
constant D and GMRES needs many iterations per digit (dome 316^2: 46 to 197 per Newton step,
``benchmarks/bench_scaling.py --family``). After a Newton solve that took more than
``ITERATIONS_PER_DIGIT`` iterations per digit of the residual it had to gain (reported by
:meth:`PicardSquared.next_solve`), the PC switches to the MUMPS LU of J itself, refactored
every ``LU_LAG`` Newton steps and reused in between (GMRES makes up for the stale factors),
as long as J has at most ``DIRECT_MAX_UNKNOWNS`` rows.

Above that the Newton steps' two solves use K_r, the Picard matrix of the metric's fourth
root G^(1/4), instead of K (:func:`root_metric_picard_form`, 2D only). Why: with
A = sqrt(det G) G^-1 the conductivity of Eq. 33, the fourth-order part of J is about linear
in A (the chain-rule term differentiates A once; its second-order part cancels K's), so its
anisotropy is that of A, while K D^-1 K's is A's squared: on a stretched boundary layer
(A_11 / A_22 ~ 1e4 at the wall) K D^-1 K is far too anisotropic. The Picard matrix of
G^(1/2) has conductivity A^(1/2), whose square has A's anisotropy (measured: 177 against
441 GMRES iterations, 8 against 16 Newton steps, on the 3e4-cell boundary layer); G^(1/4),
milder still, is easier for one AMG V-cycle and was better again (98 in 8 steps; with
exact inner solves G^(1/2) beat it in the first steps). D is fitted to K_r as it was to K.
Where the target's conductivity is anisotropic (:func:`anisotropic_metric`: graded and
stretched grids) K_r is used from the first Newton step at any size; the LU switch below
``DIRECT_MAX_UNKNOWNS`` still follows a slow solve.

There, and on meshes of degree 2, one V-cycle is a poor K_s^-1 (:func:`inner_defaults`):
on degree 2 the inner solves are a sparse Cholesky factorisation of the scalar K_s, refactored
at every set-up (its fill is that of a scalar 2D Laplacian, far below J's, whose rows couple
two rings of cells); on strongly anisotropic targets the V-cycle is a stronger one.
"""

import math

import basix
import dolfinx.fem.petsc
import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.chain_rule import row_sums
from ufl_smooth.forms.harmonic_map import conductivity, matrix_sqrt, residual
from ufl_smooth.options import OptionsScope

INNER_DEFAULTS = {
    "ksp_type": "preonly",
    "pc_type": "gamg",
    "mg_levels_ksp_type": "richardson",
    "mg_levels_pc_type": "sor",
    "mg_levels_ksp_max_it": 2,
}

# The inner solves on meshes of degree 2 (:func:`inner_defaults`), where one V-cycle is a poor
# K_s^-1. Measured on the paper's method, one process each (``benchmarks/bench_inner_direct.py``,
# DECISIONS.md "Factored inner solves"): Q2 dome 1e4 cells 22.5 -> 8.6 s (one V-cycle: the LU
# of J after a slow solve; without that LU 86.5 s in 37 Newton steps; the stronger V-cycle
# below 11.0 s against 6.7 s), 1e5 129.8 s in 8 Newton steps.
INNER_DIRECT = {"ksp_type": "preonly", "pc_type": "cholesky", "pc_factor_mat_solver_type": "mumps"}
# Above this many nodes the factors would outgrow memory: a V-cycle again.
INNER_DIRECT_MAX_NODES = 1_100_000  # measured up to 1e6 (Q1) and 4e5 (Q2) nodes
# Where the target is strongly anisotropic the V-cycle has standard, not PETSc's aggressive,
# coarsening on the first level and three SOR sweeps per level: on graded grids the V-cycle's
# quality, not K D^-1 K's distance from J, limits GMRES, and it worsens with the size
# (``benchmarks/bench_root_metric.py``, DECISIONS.md "Newton-Krylov above the LU limit"; the
# LU of J off): dome 3e5 cells 156 -> 44 GMRES iterations, 82 -> 43 s; boundary layer 3e5
# 270 -> 133, 136 -> 109 s; dome 1e6 5 Newton steps, 56 iterations (before: 16 steps, 10 of
# them at the cap). On the perturbed squares it was no faster; the engine (mildly anisotropic)
# loses: 9 -> 13 Newton steps, 21 -> 26 s at 1e5, 77 -> 112 s at 3e5. On these Q1 grids it
# also beat factoring K_s in one quiet process: dome 3e5 30.5 s against 39.7 s, boundary
# layer 3e5 71.3 s against 72.1 s, with less memory and no limit on the size.
ANISOTROPIC_V_CYCLE = {"pc_gamg_aggressive_coarsening": 0, "mg_levels_ksp_max_it": 3}
# Strongly anisotropic: more than ROOT_METRIC_SHARE of the cells with an eigenvalue ratio of A
# above this. At 1e4 cells: the dome 22 % of its cells, the boundary layer 58 %, the engine
# none (7 % above 10), the perturbed squares none.
STRONG_ANISOTROPY = 15.0


# The switch to the lagged LU of J (module docstring), measured on 1e4 and 1e5 cells: the
# perturbed squares and the engine need at most about 8 iterations per digit and stay with
# K^-1 K^-1; the dome and the boundary layer need 20 to 70 and switch.
ITERATIONS_PER_DIGIT = 15
LU_LAG = 3
DIRECT_MAX_UNKNOWNS = 250_000  # measured up to 2e5 (1e5 Q1 cells); LU memory grows fast


# The root metric (module docstring) is G^(1/2^METRIC_ROOTS), measured on the boundary layer
# at 3e4 cells: G^(1/4) 98 GMRES iterations in 8 Newton steps, G^(1/2) 177 in 8, G^(3/4)
# 282 in 10, G itself 441 in 16 (mostly at the cap), G^0 = I 19 steps at the cap.
METRIC_ROOTS = 2

# The root metric from the first Newton step where the target's conductivity A is anisotropic:
# more than ROOT_METRIC_SHARE of the cells with an eigenvalue ratio of A above
# ROOT_METRIC_ANISOTROPY. There K D^-1 K (anisotropy A^2) is far from J (A), and the root
# metric saves more GMRES iterations than its extra assembly per Newton step costs; where A is
# nearly isotropic the two agree and the assembly is wasted. Measured at 3e4 and 1e5 cells
# (``benchmarks/bench_root_metric.py``, DECISIONS.md): the 90th percentile of the ratio is
# 29 (dome), 6,900 (boundary layer), 9.1 (engine) where the root metric from the first step
# was faster than the LU switch, 1.4 (holes) and 1.3 (perturbed) where it was slower.
ROOT_METRIC_ANISOTROPY = 3.5
ROOT_METRIC_SHARE = 0.1


def root_metric_picard_form(X, G, degree: int):
    """K_s of Eq. 33's Picard matrix with the metric G replaced by G^(1/2^METRIC_ROOTS).

    The form is on X's first component's space, whose nodes are numbered as X's: its matrix is
    the x-x block of the Picard matrix, without the other blocks' storage. ``None`` in 3D (no
    closed-form root there) or with ``METRIC_ROOTS`` = 0: the Newton steps then use K itself.
    """
    if G.ufl_shape != (2, 2) or METRIC_ROOTS == 0:
        return None
    for _ in range(METRIC_ROOTS):
        G = matrix_sqrt(G)
    component, _ = X.function_space.sub(0).collapse()
    u, v = ufl.TrialFunction(component), ufl.TestFunction(component)
    return dolfinx.fem.form(residual(u, v, conductivity(G), degree))


def component_bcs(bcs: list, form) -> list:
    """The first component of ``bcs`` (on X's space) on that of ``form`` (its nodes)."""
    space = form.function_spaces[0]
    held = [bc.dof_indices()[0] for bc in bcs]  # X's dofs: node d + component
    d = space.mesh.geometry.dim
    return [dolfinx.fem.dirichletbc(PETSc.ScalarType(0.0), dofs[dofs % d == 0] // d, space)
            for dofs in held]


def anisotropic_metric(G, mesh: dolfinx.mesh.Mesh, ratio: float | None = None) -> bool:
    """Whether the conductivity of G is anisotropic enough for the root metric (all ranks).

    That is: more than ``ROOT_METRIC_SHARE`` of the cells with an eigenvalue ratio above
    ``ratio`` (None: ``ROOT_METRIC_ANISOTROPY``). G is evaluated at each owned cell's midpoint
    (the neighbour targets' G is constant per cell); the eigenvalue ratio of
    A = sqrt(det G) G^-1 is that of G. False in 3D.
    """
    ratio = ROOT_METRIC_ANISOTROPY if ratio is None else ratio
    if G.ufl_shape != (2, 2):
        return False
    midpoint = basix.geometry(mesh.basix_cell()).mean(axis=0, keepdims=True)
    cells = np.arange(mesh.topology.index_map(2).size_local, dtype=np.int32)
    g = dolfinx.fem.Expression(G, midpoint).eval(mesh, cells).reshape(-1, 4)
    trace, det = g[:, 0] + g[:, 3], g[:, 0] * g[:, 3] - g[:, 1] * g[:, 2]
    gap = np.sqrt(np.maximum(trace**2 - 4 * det, 0.0))
    # ratio > r  <=>  (tr + gap) > r (tr - gap), with tr - gap >= 0 the smaller eigenvalue x 2
    anisotropic = trace + gap > ratio * (trace - gap)
    counts = mesh.comm.allreduce(np.array([np.count_nonzero(anisotropic), len(cells)]))
    return counts[0] > ROOT_METRIC_SHARE * counts[1]


def inner_defaults(G, mesh: dolfinx.mesh.Mesh) -> dict:
    """The inner solves' default options for target metric G (all ranks).

    Factored (``INNER_DIRECT``) on 2D meshes of degree 2 up to ``INNER_DIRECT_MAX_NODES``
    nodes; else the stronger V-cycle ``ANISOTROPIC_V_CYCLE`` where G is strongly anisotropic
    (:func:`anisotropic_metric` at ``STRONG_ANISOTROPY``); else ``INNER_DEFAULTS``.
    """
    nodes = mesh.geometry.index_map().size_global
    if (mesh.topology.dim == 2 and mesh.geometry.cmaps[0].degree >= 2
            and nodes <= INNER_DIRECT_MAX_NODES):
        return INNER_DIRECT
    strong = anisotropic_metric(G, mesh, STRONG_ANISOTROPY)  # False in 3D
    return INNER_DEFAULTS | (ANISOTROPIC_V_CYCLE if strong else {})


class PicardSquared:
    """PETSc python PC: ``K_s^-1 D K_s^-1`` per coordinate component (``K_s^-1`` unsquared).

    Its preconditioning matrix must be the Picard matrix K (interleaved x, y (, z) unknowns,
    block size d).
    ``direct`` becomes True when a Newton solve was too slow (:meth:`next_solve`); Newton
    steps then use the lagged LU of J. Where J is too large for that, ``root_metric``
    becomes True instead: Newton steps then build K_s from the root metric
    (:meth:`use_root_metric`); on an anisotropic target it is True from the first step.
    ``inner_defaults``: the inner solver's default options (:func:`inner_defaults`).
    """

    def __init__(self):
        self.squared = True
        self.direct = False
        self.root_metric = False  # K_s from the root metric in Newton steps
        self.inner_defaults = INNER_DEFAULTS
        self._components = None
        self._K_s = None
        self._inner = None
        self._work = None
        self._defaults = None
        self._lu = None
        self._since_factor = 0
        self._max_it = None  # the outer KSP's own limit
        self._digits = 1.0  # digits the last Newton solve had to gain
        self._scale = None
        self._root_form = None  # the Picard form of the root metric (Newton steps)
        self._make_root_form = None
        self._root_bcs = None
        self._K_root = None
        self._root_first_step = False
        self._J_stored = None  # J = K + B M for the LU where J is only applied

    def use_root_metric(self, make_form, bcs: list, first_step: bool = False) -> None:
        """Newton steps' K_s may come from the form ``make_form()`` returns, not from K.

        ``make_form`` (:func:`root_metric_picard_form` of the problem) is called when the
        root metric is first needed; if it returns None, K is used throughout. With
        ``first_step`` (:func:`anisotropic_metric`) the root metric is used from the first
        Newton step unless option ``pc_picard_root_metric`` is false.
        """
        self._make_root_form, self._root_bcs = make_form, bcs
        self._root_first_step = first_step

    def _has_root_metric(self) -> bool:
        return self._root_form is not None or self._make_root_form is not None

    def _newton_picard(self) -> PETSc.Mat | None:
        """K_s of the root metric at the current X (None if there is none)."""
        if self._root_form is None and self._make_root_form is not None:
            self._root_form, self._make_root_form = self._make_root_form(), None
            if self._root_form is not None:
                self._root_bcs = component_bcs(self._root_bcs, self._root_form)
        if self._root_form is None:
            return None
        if self._K_root is None:
            self._K_root = dolfinx.fem.petsc.create_matrix(self._root_form)
        self._K_root.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(self._K_root, self._root_form, bcs=self._root_bcs)
        self._K_root.assemble()
        return self._K_root

    def next_solve(self, ksp: PETSc.KSP, first: bool) -> None:
        """Judge the Newton solve ``ksp`` just did (unless ``first``) and cap the next one.

        Slow with K^-1 K^-1: switch to the LU of J (if J is small enough). Slow with stale
        LU factors: factor afresh at the next Newton step. While K^-1 K^-1 is in use a solve
        may take ``ITERATIONS_PER_DIGIT`` iterations per digit of the last solve plus one:
        an unconverged solve still gives a step, and the next one is direct (a boundary
        layer of 1e5 cells took all 500 iterations of its first solve without the cap).
        """
        if self._max_it is None:
            self._max_it = ksp.getTolerances()[3]
        if not first and self.squared:
            digits = max(1.0, -math.log10(max(ksp.getTolerances()[0], 1e-16)))
            slow = (ksp.getIterationNumber() > ITERATIONS_PER_DIGIT * digits
                    or ksp.getConvergedReason() < 0)
            if self.direct and slow:
                self._since_factor = LU_LAG
            elif slow:
                self.direct = ksp.getOperators()[0].getSize()[0] <= DIRECT_MAX_UNKNOWNS
                self.root_metric = not self.direct and self._has_root_metric()
            self._digits = digits
        cap = self._max_it if self.direct else min(
            self._max_it, int(ITERATIONS_PER_DIGIT * (self._digits + 1)))
        ksp.setTolerances(max_it=cap)

    def _set_up_direct(self, pc: PETSc.PC) -> None:
        """Factor J afresh every ``LU_LAG`` Newton steps; reuse the factors in between."""
        J, _ = pc.getOperators()
        if self._lu is None:
            self._lu = PETSc.KSP().create(J.comm)
            self._lu.setOptionsPrefix(f"{pc.getOptionsPrefix() or ''}direct_")
            self._lu.setType("preonly")
            self._lu.getPC().setType("lu")
            self._lu.getPC().setFactorSolverType("mumps")
            self._lu.setFromOptions()
            self._since_factor = LU_LAG
        refactor = self._since_factor >= LU_LAG
        if refactor:  # an applied J (chain_rule.ChainRuleOperator) is stored for the LU
            if J.getType() == PETSc.Mat.Type.PYTHON:
                J = self._J_stored = J.getPythonContext().stored(self._J_stored)
            self._lu.setOperators(J)
        self._lu.getPC().setReusePreconditioner(not refactor)
        self._lu.setUp()
        self._since_factor = 1 if refactor else self._since_factor + 1

    def setUp(self, pc: PETSc.PC) -> None:  # noqa: N802  (petsc4py's name)
        """Extract K_s from the current K and set the inner solver up on it."""
        _, K = pc.getOperators()
        first = self._inner is None
        if first:
            start, end = K.getOwnershipRange()
            d = K.getBlockSize()  # interleaved x, y (, z): one component in every d rows
            self._components = [
                PETSc.IS().createStride((end - start) // d, start + c, d, comm=K.comm)
                for c in range(d)
            ]
            self._inner = PETSc.KSP().create(K.comm)
            prefix = f"{pc.getOptionsPrefix() or ''}picard_"
            self._inner.setOptionsPrefix(prefix)
            given = PETSc.Options(prefix)
            self._work = K.createVecLeft()
            if PETSc.Options(pc.getOptionsPrefix()).getBool("pc_picard_root_metric",
                                                            self._root_first_step):
                self.root_metric = self._has_root_metric()  # from the first Newton step
            self._defaults = OptionsScope(prefix, {key: value for key, value in
                                                   self.inner_defaults.items()
                                                   if not given.hasName(key)})
        if self.direct and self.squared:
            self._set_up_direct(pc)
            return
        J = pc.getOperators()[0]
        K_s = self._newton_picard() if self.squared and self.root_metric else None
        if K_s is None:
            x = self._components[0]
            K_s = self._K_s = K.createSubMatrix(x, x, submat=self._K_s)
        if self.squared:
            self._set_scale(J, K_s)
        # GAMG reads its level options at every set-up: the defaults are there while it does.
        with self._defaults:
            if first:
                self._inner.setFromOptions()
            self._inner.setOperators(K_s)
            self._inner.setUp()

    def _set_scale(self, J: PETSc.Mat, K_s: PETSc.Mat) -> None:
        """D of P = K D^-1 K, row by row diag(P) ~ diag(J): D_i = sum_j K_ij^2 / |J_ii|.

        (diag(K D^-1 K)_i = sum_j K_ij^2 / D_j, with D_j ~ D_i nearby.) Scaled to geometric
        mean 1, so that GMRES's residuals keep their size; 1 where J_ii = 0. K is K_s in every
        component, as the solves take it: the squares are summed in K_s, whose copy is a
        quarter of K's in 2D.
        """
        indptr, indices, values = K_s.getValuesCSR()  # copies
        del indices
        squares = np.repeat(row_sums(indptr, np.square(values, out=values)), len(self._components))
        del values
        if self._scale is None:
            self._scale = J.createVecLeft()
        diagonal = J.getDiagonal()
        d = np.abs(diagonal.array_r)
        usable = (d > 0) & (squares > 0)
        scale = np.where(usable, squares / np.where(usable, d, 1.0), 1.0)
        comm = J.getComm().tompi4py()
        mean = comm.allreduce(float(np.log(scale).sum()), op=MPI.SUM) / J.getSize()[0]
        self._scale.array_w[:] = scale / np.exp(mean)
        diagonal.destroy()

    def _solve_components(self, b: PETSc.Vec, x: PETSc.Vec) -> None:
        for component in self._components:
            b_c, x_c = b.getSubVector(component), x.getSubVector(component)
            self._inner.solve(b_c, x_c)
            b.restoreSubVector(component, b_c)
            x.restoreSubVector(component, x_c)

    def apply(self, pc: PETSc.PC, b: PETSc.Vec, x: PETSc.Vec) -> None:
        """Set x = K^-1 D K^-1 b (or K^-1 b in a Picard step, J^-1 b after the switch)."""
        if self.direct and self.squared:
            self._lu.solve(b, x)
        elif self.squared:
            self._solve_components(b, self._work)
            self._work.pointwiseMult(self._work, self._scale)
            self._solve_components(self._work, x)
        else:
            self._solve_components(b, x)

    def destroy(self, pc: PETSc.PC) -> None:
        """Free the inner solver and its matrix."""
        for obj in [self._inner, self._lu, self._K_s, self._K_root, self._J_stored, self._work,
                    self._scale,
                    *(self._components or [])]:
            if obj is not None:
                obj.destroy()
