"""The smoothing problem F(X) = 0 (Eq. 33) as a dolfinx NonlinearProblem with the exact Jacobian.

dolfinx's ``NonlinearProblem`` owns the SNES, the residual vector ``b``, the iterate ``x`` and
the Picard matrix ``K = dF/dX at fixed T``. What it cannot do alone is the target: T = M X + b
is recomputed from every iterate, and Newton's Jacobian is the chain rule
``dF/dX = K + (dF/dT) M`` (Section 6), both partials being UFL derivatives. So the residual and
Jacobian callbacks are replaced by ones that update T first and add the chain-rule term. As in
dolfinx they are plain functions with their data passed as ``kargs``: the SNES holds no
reference to the problem, and the problem's ``__del__`` frees what it made.

Picard (Eqs. 34-35) keeps only K: one "Newton" step at frozen T is exactly the solve
K(T) X = f.
"""

import collections
import time

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth import forcing
from ufl_smooth.chain_rule import chain_rule_matrix, chain_rule_operator
from ufl_smooth.forms.harmonic_map import conductivity, quadrature_degree, residual, target_metric
from ufl_smooth.options import OptionsScope
from ufl_smooth.preconditioner import (
    PicardSquared,
    anisotropic_metric,
    inner_defaults,
    root_metric_picard_form,
)
from ufl_smooth.target import TargetMap, current_metric


class SmoothingProblem(dolfinx.fem.petsc.NonlinearProblem):
    """Eq. 33 on the vector field ``X`` of node positions, solved by PETSc SNES.

    Args:
        X: node positions (a vector Lagrange field matching the coordinate element).
        target: the affine target map, or ``None`` for the input mesh's own metric.
        bcs: Dirichlet conditions holding the boundary nodes.
        petsc_options_prefix: options prefix of the SNES and its objects (required).
        petsc_options: the complete options of the SNES, its KSP and PC (see
            :func:`ufl_smooth.options.smoothing_options`); they are in the options database
            only while they are read (set-up and :meth:`solve`).
        policy: ``"newton"`` (or ``None``) for Newton steps throughout, ``"picard"`` for
            Picard steps, or a step policy such as
            :class:`~ufl_smooth.strategy.PicardNewtonSwitch`, asked before every step which
            Jacobian to use.
        store_jacobian: store J even where it is only multiplied (sliding boundaries
            reduce it by a matrix product, :mod:`ufl_smooth.sliding`).

    Attributes:
        A: the Jacobian operator (K + (dF/dT) M, or K when T does not depend on X).
        K: the Picard matrix dF/dX at fixed T.
        b, x: residual and iterate vectors; T: the DG0 target Jacobian (``None`` for
            ``current``); timings: seconds per phase; linear_solves: Jacobians assembled.
    """

    def __init__(
        self,
        X: dolfinx.fem.Function,
        target: TargetMap | None,
        bcs: list,
        *,
        petsc_options_prefix: str,
        petsc_options: dict | None = None,
        policy=None,
        store_jacobian: bool = False,
    ):
        mesh = X.function_space.mesh
        if target is None:
            T, G = None, current_metric(mesh)
        else:
            T = dolfinx.fem.Function(target.space, name="target_jacobian")
            target.update(X, T)
            G = target_metric(T, target.metric_rule)
        degree = quadrature_degree(mesh.basix_cell().name, mesh.geometry.cmaps[0].degree)
        F = residual(X, ufl.TestFunction(X.function_space), conductivity(G), degree)
        super().__init__(F, X, bcs=bcs, J=ufl.derivative(F, X),
                         petsc_options_prefix=petsc_options_prefix)
        self.K, self.T, self._B = self._A, T, None
        self.timings: dict[str, float] = collections.defaultdict(float)
        self._counts = {"linear_solves": 0}

        chain = target is not None and target.depends_on_x
        if chain:
            dF_dT = dolfinx.fem.form(ufl.derivative(F, T, ufl.TrialFunction(target.space)))
            self._B = dolfinx.fem.petsc.assemble_matrix(dF_dT, bcs=bcs)
            self._B.assemble()
            if not store_jacobian and multiplied_only(petsc_options or {}, self.K):
                self._A = chain_rule_operator(self.K, self._B, target.M)
            else:  # K's pattern for chain_rule_matrix's check (J applied: K is assembled per step)
                dolfinx.fem.petsc.assemble_matrix(self.K, self.J, bcs=bcs)
                self.K.assemble()
                self._A = chain_rule_matrix(self._B, target.M, self.K)
        # B as assembled here, at X: the first Newton Jacobian at the same X reuses it
        step = {"mode": policy if policy in ("newton", "picard") else "newton", "pc": None,
                "B_at": X.x.array.copy() if chain else None}
        context = {"X": X, "T": T, "target": target, "bcs": bcs, "timings": self.timings}
        self.solver.setFunction(assemble_residual, self.b, kargs=context | {"F": self.F})
        jacobian = context | {"K_form": self.J, "dF_dT": dF_dT if chain else None, "B": self._B,
                              "K": self.K, "step": step, "counts": self._counts,
                              "forcing_state": forcing.new_state()}
        self.solver.setJacobian(assemble_jacobian, self.A, kargs=jacobian)
        if callable(policy) and chain:
            self.solver.setUpdate(choose_step, kargs={"policy": policy, "step": step,
                                                      "residual": context | {"F": self.F}})
            policy.attach(self.solver)
        self._A.setOptionsPrefix(f"{petsc_options_prefix}A_")
        self._options = OptionsScope(petsc_options_prefix, petsc_options or {})
        with self._options:
            self.solver.setFromOptions()
        forcing.attach(self.solver, jacobian["forcing_state"])
        # A PicardSquared PC works on the Picard matrix K: hand it K as the PC's matrix.
        pc = self.solver.getKSP().getPC()
        if pc.getType() == "python" and isinstance(pc.getPythonContext(), PicardSquared):
            step["pc"] = pc.getPythonContext()
            if chain:  # its Newton steps' Picard solves use a root of the metric
                step["pc"].use_root_metric(lambda: root_metric_picard_form(X, G, degree), bcs,
                                           first_step=anisotropic_metric(G, mesh))
                step["pc"].inner_defaults = inner_defaults(G, mesh)
            self.solver.setJacobian(assemble_jacobian, self.A, self.K, kargs=jacobian)

    @property
    def linear_solves(self) -> int:
        """Number of Jacobians assembled (one linear solve each)."""
        return self._counts["linear_solves"]

    def solve(self) -> int:
        """Run SNES from the current X; X holds the last iterate. Returns the SNES reason."""
        self.u.x.petsc_vec.copy(self.x)
        before = sum(self.timings.values())
        start = time.perf_counter()
        with self._options:  # inner solvers (PicardSquared's) read theirs at set-up
            self.solver.solve(None, self.x)
        elapsed = time.perf_counter() - start
        self.timings["linear_solve"] += elapsed - (sum(self.timings.values()) - before)
        self.x.copy(self.u.x.petsc_vec)
        self.u.x.scatter_forward()
        return self.solver.getConvergedReason()

    def destroy(self) -> None:
        """Free the PETSc objects (also done when the problem is collected)."""
        for obj in (self.K, self._B):
            if obj is not None:
                obj.destroy()
        super().__del__()

    def __del__(self):
        self.destroy()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.destroy()


def multiplied_only(petsc_options: dict, K: PETSc.Mat) -> bool:
    """Whether J is only multiplied, so it need not be stored (:mod:`ufl_smooth.chain_rule`).

    So it is with GMRES and PicardSquared, which builds a stored J itself when it factors one
    (:meth:`~ufl_smooth.preconditioner.PicardSquared.next_solve`).
    """
    python_pc = str(petsc_options.get("pc_python_type", ""))
    return petsc_options.get("pc_type") == "python" and python_pc.endswith(".PicardSquared")


def _assign(x: PETSc.Vec, X: dolfinx.fem.Function, T, target, timings) -> None:
    """Copy the SNES iterate into X and recompute the target from it."""
    x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
    x.copy(X.x.petsc_vec)
    X.x.scatter_forward()
    if target is not None:
        start = time.perf_counter()
        target.update(X, T)
        timings["target_update"] += time.perf_counter() - start


def assemble_residual(snes, x, b, X, T, target, bcs, timings, F) -> None:
    """F(x); boundary rows hold x - g (zero while the boundary is kept)."""
    _assign(x, X, T, target, timings)
    start = time.perf_counter()
    with b.localForm() as b_local:
        b_local.set(0.0)
    dolfinx.fem.petsc.assemble_vector(b, F)
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    dolfinx.fem.petsc.set_bc(b, bcs, x0=x, alpha=-1.0)
    timings["residual_assembly"] += time.perf_counter() - start


def assemble_jacobian(snes, x, A, P, X, T, target, bcs, timings, K_form, dF_dT, B, K, step,
                      counts, forcing_state) -> None:
    """Exact Jacobian K + (dF/dT) M into A, or K alone in a Picard step."""
    _assign(x, X, T, target, timings)
    forcing.update_floor(snes, forcing_state)
    if step["pc"] is not None:  # how the last solve went; a limit for the next one
        step["pc"].next_solve(snes.getKSP(), first=not counts["linear_solves"])
    counts["linear_solves"] += 1
    newton = dF_dT is not None and step["mode"] == "newton"
    if step["pc"] is not None:
        step["pc"].squared = newton
    start = time.perf_counter()
    K.zeroEntries()
    dolfinx.fem.petsc.assemble_matrix(K, K_form, bcs=bcs)
    K.assemble()
    timings["jacobian_assembly"] += time.perf_counter() - start
    if dF_dT is None:
        return
    start = time.perf_counter()
    if newton and not _assembled_at(step, X):
        B.zeroEntries()
        dolfinx.fem.petsc.assemble_matrix(B, dF_dT, bcs=bcs)
        B.assemble()
    if A.getType() == PETSc.Mat.Type.PYTHON:  # J = K + B M applied, not stored
        A.getPythonContext().newton = newton
    else:
        if newton:
            B.matMult(target.M, result=A)  # A is C = (dF/dT) M
        else:
            A.zeroEntries()
        A.axpy(1.0, K, PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
        A.assemble()
    timings["chain_rule"] += time.perf_counter() - start


def _assembled_at(step: dict, X: dolfinx.fem.Function) -> bool:
    """Whether B was assembled at this X (only the first Newton Jacobian asks; all ranks)."""
    at, step["B_at"] = step["B_at"], None
    if at is None:  # (None on every rank alike)
        return False
    return X.function_space.mesh.comm.allreduce(np.array_equal(at, X.x.array), op=MPI.LAND)


def choose_step(snes, iteration, policy, step, residual) -> None:
    """Ask the policy for this step's Jacobian; it may first send x back to a checkpoint."""
    x = snes.getSolution()
    step["mode"], restore = policy(snes, x)
    policy.set_linesearch(snes, step["mode"])
    if restore:
        policy.restore(x)
        assemble_residual(snes, x, snes.getFunction()[0], **residual)
