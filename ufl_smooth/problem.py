"""The nonlinear smoothing problem F(X) = 0 driven by PETSc SNES, with the exact Jacobian.

Newton's Jacobian is the chain rule of DESIGN.md section 3,
``dF/dX = (dF/dX at fixed T) + (dF/dT) M``, both partials being UFL derivatives and ``M`` the
constant matrix of the affine target map T = M X + b. Picard (Eqs. 34-35) keeps only the first
term: one "Newton" step at frozen T is exactly the solve K(T) X = f.
"""

import collections
import time
from collections.abc import Callable

import dolfinx
import dolfinx.fem.petsc
import ufl
from petsc4py import PETSc

from ufl_smooth.forms.harmonic_map import conductivity, quadrature_degree, residual, target_metric
from ufl_smooth.preconditioner import PicardSquared
from ufl_smooth.target import TargetMap, current_metric

DEFAULT_PETSC_OPTIONS = {
    "snes_type": "newtonls",
    "snes_linesearch_type": "basic",
    "snes_stol": 0.0,
    "snes_atol": 0.0,
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
}


# Above this many unknowns a linear problem (a target that does not depend on X) is solved by
# CG + GAMG. Its matrix is the SPD stiffness of Eq. 33 at a fixed target, which AMG handles.
KRYLOV_THRESHOLD = 50_000
# Above this many unknowns the exact Newton Jacobian is solved by GMRES + PicardSquared
# instead of LU, whose time grows like N^1.4 and whose factors outgrow memory.
NEWTON_KRYLOV_THRESHOLD = 20_000
LINEAR_SOLVERS = ("auto", "lu", "krylov")

NEWTON_KRYLOV_OPTIONS = {
    "ksp_type": "gmres",
    "ksp_pc_side": "right",  # GMRES then minimises the true residual
    "ksp_gmres_restart": 100,
    "ksp_max_it": 500,
    "pc_type": "python",
    "pc_python_type": "ufl_smooth.preconditioner.PicardSquared",
    "snes_ksp_ew": True,  # inexact Newton: loose solves far from the solution
}


def linear_solver_options(depends_on_x: bool, num_unknowns: int, rtol: float,
                          choice: str = "auto"):
    """(name, PETSc options) of the linear solver for a problem of this kind and size.

    ``choice`` is ``auto``, ``lu`` or ``krylov``. With the exact Newton Jacobian (targets that
    depend on X), ``auto`` takes MUMPS LU up to ``NEWTON_KRYLOV_THRESHOLD`` unknowns and
    GMRES preconditioned by two Picard solves (:class:`PicardSquared`) above it. GAMG, ILU(1)
    and the paper's FGMRES + ASM/ILU(1) applied to J itself all stall
    (``benchmarks/bench_linear.py``). A linear problem takes CG + GAMG (the ``krylov``
    choice) above ``KRYLOV_THRESHOLD`` unknowns and LU below.
    """
    threshold = NEWTON_KRYLOV_THRESHOLD if depends_on_x else KRYLOV_THRESHOLD
    if choice == "lu" or (choice == "auto" and num_unknowns <= threshold):
        return "lu-mumps", {}
    if depends_on_x:
        return "gmres-picard-squared", dict(NEWTON_KRYLOV_OPTIONS)
    return "cg-gamg", {"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": min(1e-8, 1e-2 * rtol)}


class SmoothingProblem:
    """Eq. 33 as a SNES problem on the vector field ``X`` of node positions.

    Args:
        X: node positions (a vector Lagrange field matching the coordinate element).
        target: the affine target map, or ``None`` for the input mesh's own metric.
        bcs: Dirichlet conditions holding the boundary nodes.
        petsc_options_prefix: options prefix of the SNES and its objects (required).
        petsc_options: options set on the SNES (and its KSP/PC) under that prefix.
        jacobian: ``"newton"``, ``"picard"``, or a policy such as
            :class:`~ufl_smooth.strategy.PicardNewtonSwitch`, asked before every step for
            the Jacobian of that step, and for its line search type if the policy has a
            ``linesearch`` dict.
    """

    def __init__(
        self,
        X: dolfinx.fem.Function,
        target: TargetMap | None,
        bcs: list,
        *,
        petsc_options_prefix: str,
        petsc_options: dict | None = None,
        jacobian: str | Callable = "newton",
    ):
        if not petsc_options_prefix:
            raise ValueError("petsc_options_prefix cannot be empty")
        V = X.function_space
        mesh = V.mesh
        self.X, self.target, self.bcs = X, target, bcs
        self.jacobian = jacobian
        self._mode = jacobian if isinstance(jacobian, str) else "newton"
        self.linear_solves = 0
        # Seconds per phase (the linear solve is what SNES spends outside the callbacks).
        self.timings: dict[str, float] = collections.defaultdict(float)

        if target is None:
            self.T = None
            G = current_metric(mesh)
        else:
            self.T = dolfinx.fem.Function(target.space, name="target_jacobian")
            target.update(X, self.T)
            G = target_metric(self.T, target.metric_rule)
        degree = quadrature_degree(mesh.basix_cell().name, mesh.geometry.cmaps[0].degree)
        F = residual(X, ufl.TestFunction(V), conductivity(G), degree)
        self._F = dolfinx.fem.form(F)
        self._J_X = dolfinx.fem.form(ufl.derivative(F, X, ufl.TrialFunction(V)))
        self._b = dolfinx.fem.petsc.create_vector(V)
        self._x = dolfinx.fem.petsc.create_vector(V)
        self._A_X = dolfinx.fem.petsc.create_matrix(self._J_X)

        # The chain-rule term only exists when T depends on X (M has entries).
        self._chain = target is not None and target.M.getInfo()["nz_used"] > 0
        if self._chain:
            dT = ufl.TrialFunction(target.space)
            self._J_T = dolfinx.fem.form(ufl.derivative(F, self.T, dT))
            self._B = dolfinx.fem.petsc.assemble_matrix(self._J_T, bcs=bcs)
            self._B.assemble()
            # M couples every cell to its own nodes (explicit zeros where the rule does not),
            # so C = B M has K's pattern inside its own: J is assembled in C, no union copy.
            self._C = self._B.matMult(target.M)
            self._C.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
            self._A = self._C
        else:
            self._A = self._A_X

        self._snes = PETSc.SNES().create(mesh.comm)
        self._snes.setFunction(self._residual, self._b)
        self._snes.setJacobian(self._jacobian, self._A)
        if callable(jacobian) and self._chain:
            self._snes.setUpdate(self._update)
        self._snes.setOptionsPrefix(petsc_options_prefix)
        self._A.setOptionsPrefix(f"{petsc_options_prefix}A_")
        self._b.setOptionsPrefix(f"{petsc_options_prefix}b_")
        self._x.setOptionsPrefix(f"{petsc_options_prefix}x_")
        # Set under the prefix for setFromOptions, then removed: nothing leaks into later runs.
        options = PETSc.Options(petsc_options_prefix)
        merged = DEFAULT_PETSC_OPTIONS | (petsc_options or {})
        if merged["pc_type"] != "lu" and "pc_factor_mat_solver_type" not in (petsc_options or {}):
            del merged["pc_factor_mat_solver_type"]  # only LU uses the default MUMPS
        for key, value in merged.items():
            options[key] = value
        self._snes.setFromOptions()
        for key in merged:
            del options[key]
        # A PicardSquared PC works on the Picard matrix K: hand it K as the PC's matrix.
        pc = self._snes.getKSP().getPC()
        self._picard_pc = None
        if pc.getType() == "python" and isinstance(pc.getPythonContext(), PicardSquared):
            self._picard_pc = pc.getPythonContext()
            self._snes.setJacobian(self._jacobian, self._A, self._A_X)

    @property
    def solver(self) -> PETSc.SNES:
        """The SNES solver."""
        return self._snes

    def _assign(self, x: PETSc.Vec) -> None:
        """Copy the SNES iterate into X and recompute the target from it."""
        x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
        x.copy(self.X.x.petsc_vec)
        self.X.x.scatter_forward()
        if self.target is not None:
            start = time.perf_counter()
            self.target.update(self.X, self.T)
            self.timings["target_update"] += time.perf_counter() - start

    def _residual(self, snes: PETSc.SNES, x: PETSc.Vec, b: PETSc.Vec) -> None:
        """F(x); boundary rows hold x - g (zero while the boundary is kept)."""
        self._assign(x)
        start = time.perf_counter()
        with b.localForm() as b_local:
            b_local.set(0.0)
        dolfinx.fem.petsc.assemble_vector(b, self._F)
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        dolfinx.fem.petsc.set_bc(b, self.bcs, x0=x, alpha=-1.0)
        self.timings["residual_assembly"] += time.perf_counter() - start

    def _update(self, snes: PETSc.SNES, iteration: int) -> None:
        """Ask the policy for this step's Jacobian; it may first send x back to a checkpoint."""
        x = snes.getSolution()
        self._mode, restore = self.jacobian(snes, x)
        if linesearch := getattr(self.jacobian, "linesearch", None):
            snes.getLineSearch().setType(linesearch[self._mode])
        if restore:
            self.jacobian.restore(x)
            self._residual(snes, x, snes.getFunction()[0])

    def _jacobian(self, snes: PETSc.SNES, x: PETSc.Vec, A: PETSc.Mat, P: PETSc.Mat) -> None:
        """Exact Jacobian dF/dX|_T + (dF/dT) M, or its Picard part alone."""
        self._assign(x)
        self.linear_solves += 1
        if self._picard_pc is not None:
            self._picard_pc.squared = self._chain and self._mode == "newton"
        start = time.perf_counter()
        self._A_X.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(self._A_X, self._J_X, bcs=self.bcs)
        self._A_X.assemble()
        self.timings["jacobian_assembly"] += time.perf_counter() - start
        if not self._chain:
            return
        start = time.perf_counter()
        if self._mode == "newton":
            self._B.zeroEntries()
            dolfinx.fem.petsc.assemble_matrix(self._B, self._J_T, bcs=self.bcs)
            self._B.assemble()
            self._B.matMult(self.target.M, result=A)  # A is C = (dF/dT) M
        else:
            A.zeroEntries()
        A.axpy(1.0, self._A_X, PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
        A.assemble()
        self.timings["chain_rule"] += time.perf_counter() - start

    def solve(self) -> int:
        """Run SNES from the current X; X holds the last iterate. Returns the SNES reason."""
        self.X.x.petsc_vec.copy(self._x)
        before = sum(self.timings.values())
        start = time.perf_counter()
        self._snes.solve(None, self._x)
        elapsed = time.perf_counter() - start
        self.timings["linear_solve"] += elapsed - (sum(self.timings.values()) - before)
        self._assign(self._x)
        return self._snes.getConvergedReason()

    def residual_norm(self) -> float:
        """||F(X)|| at the current X."""
        self.X.x.petsc_vec.copy(self._x)
        self._residual(self._snes, self._x, self._b)
        return self._b.norm()

    def destroy(self) -> None:
        """Free the PETSc objects."""
        objects = [self._snes, self._b, self._x, self._A_X]
        if self._chain:
            objects += [self._B, self._C]
        for obj in objects:
            obj.destroy()
