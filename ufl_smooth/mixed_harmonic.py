"""The paper's method on mixed meshes: Eq. 33 on every part, one global system over the nodes.

Each part's residual F_k (Eq. 33 with its target T_k = M_k X + b_k,
:mod:`ufl_smooth.mixed_target`) and Picard matrix K_k = dF_k/dX_k are summed into the global
system of :class:`~ufl_smooth.mixed.GlobalSystem`. Newton's Jacobian adds the chain rule
sum_k (dF_k/dT_k) M_k: dF_k/dT_k is assembled with global rows (the part's nodes in the
common numbering) and T_k's columns, so its product with M_k, whose columns are the global
node vector, couples a cell to the nodes of its neighbours in the other part. The steps are
chosen as on one mesh (:class:`~ufl_smooth.strategy.PicardNewtonSwitch`).
"""

import collections
import time

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from petsc4py import PETSc

from ufl_smooth import forcing
from ufl_smooth.forms.harmonic_map import conductivity, quadrature_degree, residual, target_metric
from ufl_smooth.harmonic import HarmonicRun, option_sets, stop_early
from ufl_smooth.mixed import GlobalSystem, MixedField
from ufl_smooth.mixed_target import build_mixed_targets, update_targets
from ufl_smooth.options import OptionsScope
from ufl_smooth.parallel import any_rank
from ufl_smooth.preconditioner import PicardSquared
from ufl_smooth.quality import SmoothnessFunctional, count_inverted
from ufl_smooth.strategy import PicardNewtonSwitch
from ufl_smooth.target import current_metric

UNION = PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN
SUBSET = PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN


class MixedHarmonicProblem:
    """Eq. 33 on a mixed field: residual, Picard matrix K and exact Jacobian J (global).

    Args:
        field: the node positions; the boundary nodes are its held nodes.
        maps: each part's target map (``None``: the input's own metric, ``current``).
    """

    def __init__(self, field: MixedField, maps: list):
        self.field, self.maps = field, maps
        self.T = [None if t is None else dolfinx.fem.Function(t.space) for t in maps]
        update_targets(field, maps, self.T)
        residuals, picards, chains = [], [], []
        for X, target, T in zip(field.parts, maps, self.T, strict=True):
            mesh = X.function_space.mesh
            G = current_metric(mesh) if T is None else target_metric(T, target.metric_rule)
            degree = quadrature_degree(mesh.basix_cell().name, mesh.geometry.cmaps[0].degree)
            F = residual(X, ufl.TestFunction(X.function_space), conductivity(G), degree)
            residuals.append(dolfinx.fem.form(F))
            picards.append(dolfinx.fem.form(ufl.derivative(F, X)))
            chain = T is not None and target.depends_on_x
            chains.append(dolfinx.fem.form(ufl.derivative(
                F, T, ufl.TrialFunction(T.function_space))) if chain else None)
        self.system = GlobalSystem(field, residuals, picards)
        self.K = self.system.A
        self.chains = chains
        self.B = [None if c is None else self._chain_matrix(k, T.function_space)
                  for k, (c, T) in enumerate(zip(chains, self.T, strict=True))]
        self.columns = [None if c is None else PETSc.IS().createBlock(
            4, np.arange(len(T.x.array) // 4, dtype=PETSc.IntType), comm=PETSc.COMM_SELF)
            for c, T in zip(chains, self.T, strict=True)]
        self.depends_on_x = any(c is not None for c in chains)
        self.C = [None] * len(chains)
        self.J = self.K
        if self.depends_on_x:
            self._assemble_chain()
            self.system.jacobian(field.vector, self.K)
            self.J = self.K.duplicate(copy=True)
            for C in self.C:
                if C is not None:
                    self.J.axpy(1.0, C, UNION)
        self.timings: dict[str, float] = collections.defaultdict(float)
        self.linear_solves = 0

    def _chain_matrix(self, k: int, Q) -> PETSc.Mat:
        """dF_k/dT_k with global node rows and T_k's columns (its pattern: cell by cell)."""
        field = self.field
        qmap = Q.dofmap.index_map
        pattern = dolfinx.cpp.la.SparsityPattern(field.comm, [field.index_map, qmap], [2, 4])
        X = field.parts[k]
        owned = X.function_space.mesh.topology.index_map(2).size_local
        local, qdofs = field.local[k], Q.dofmap.list
        for c, dofs in enumerate(X.function_space.dofmap.list[:owned]):
            pattern.insert(local[dofs], qdofs[c])
        pattern.finalize()
        return dolfinx.cpp.la.petsc.create_matrix(field.comm, pattern, "aij")

    def _assemble_chain(self) -> None:
        """B_k = dF_k/dT_k and C_k = B_k M_k of every part whose target depends on X."""
        for k, (form, B) in enumerate(zip(self.chains, self.B, strict=True)):
            if form is None:
                continue
            B.zeroEntries()
            sub = B.getLocalSubMatrix(self.system.sets[k], self.columns[k])
            dolfinx.fem.petsc.assemble_matrix(sub, form)
            B.restoreLocalSubMatrix(self.system.sets[k], self.columns[k], sub)
            B.assemble()
            if self.C[k] is None:
                self.C[k] = B.matMult(self.maps[k].M)
            else:
                B.matMult(self.maps[k].M, result=self.C[k])

    def load(self, x: PETSc.Vec) -> None:
        """Give the parts the positions x and recompute the targets."""
        start = time.perf_counter()
        self.field.to_parts(x)
        if x is not self.field.vector:
            x.copy(self.field.vector)
        update_targets(self.field, self.maps, self.T)
        self.timings["target_update"] += time.perf_counter() - start

    def residual(self, snes, x: PETSc.Vec, b: PETSc.Vec) -> None:
        """F(x), zero at the held nodes."""
        self.load(x)
        start = time.perf_counter()
        self.system.residual(x, b)
        self.timings["residual_assembly"] += time.perf_counter() - start

    def jacobian(self, x: PETSc.Vec, newton: bool) -> None:
        """K (Picard) or K + sum_k (dF_k/dT_k) M_k (Newton) into :attr:`J` at x."""
        self.load(x)
        self.linear_solves += 1
        start = time.perf_counter()
        self.system.jacobian(x, self.K)
        self.timings["jacobian_assembly"] += time.perf_counter() - start
        if not self.depends_on_x:
            return
        start = time.perf_counter()
        self.J.zeroEntries()
        if newton:
            self._assemble_chain()
            for C in self.C:
                if C is not None:
                    self.J.axpy(1.0, C, SUBSET)
        self.J.axpy(1.0, self.K, SUBSET)
        self.J.assemble()
        self.J.zeroRowsColumns(self.field.fixed_rows, diag=1.0)
        self.timings["chain_rule"] += time.perf_counter() - start

    def destroy(self) -> None:
        """Free the PETSc objects."""
        if self.J is not self.K:
            self.J.destroy()
        for item in [*self.B, *self.C, *self.columns]:
            if item is not None:
                item.destroy()
        self.system.destroy()
        for target in self.maps:
            if target is not None:
                target.destroy()


def _count_inverted(field: MixedField) -> int:
    return sum(count_inverted(X, o) for X, o in zip(field.parts, field.orientations,
                                                        strict=True))


def _attempt(field, problem, options, *, solver, prefix, nsf, monitor, report_inverted,
             stop_rule=None) -> dict:
    """One SNES run from the field's vector (left at the last iterate)."""
    policy = PicardNewtonSwitch(
        lambda: _count_inverted(field), newton_linesearch=None
        if "snes_linesearch_type" in options.user else "best") if solver == "auto" else solver
    step = {"mode": "picard" if policy == "picard" else "newton", "pc": None}
    initial_nsf = nsf()
    residuals, nsf_history, given_up = [], [], [False]
    forcing_state = forcing.new_state()
    snes = PETSc.SNES().create(field.comm)
    b = field.vector.duplicate()

    def function(snes, x, f):
        problem.residual(snes, x, f)

    def jacobian(snes, x, A, P):
        forcing.update_floor(snes, forcing_state)
        if step["pc"] is not None:
            step["pc"].next_solve(snes.getKSP(), first=not problem.linear_solves)
        newton = step["mode"] == "newton"
        if step["pc"] is not None:
            step["pc"].squared = newton and problem.depends_on_x
        problem.jacobian(x, newton)

    def update(snes, iteration):
        x = snes.getSolution()
        problem.load(x)
        step["mode"], restore = policy(snes, x)
        policy.set_linesearch(snes, step["mode"])
        if restore:
            policy.restore(x)
            problem.residual(snes, x, snes.getFunction()[0])

    def record(snes, iteration, fnorm):
        problem.load(snes.getSolution())
        residuals.append(float(fnorm))
        nsf_history.append(nsf() / initial_nsf)
        inverted = _count_inverted(field) if report_inverted else None
        if monitor is not None:
            monitor(iteration, float(fnorm), nsf_history[-1], inverted)
        given_up[0] = stop_early(snes, iteration, fnorm, residuals[0], stop_rule)

    scope = OptionsScope(prefix, options.all)
    x = field.vector.copy()
    try:
        snes.setOptionsPrefix(prefix)
        snes.setFunction(function, b)
        snes.setJacobian(jacobian, problem.J)
        if callable(policy) and problem.depends_on_x:
            snes.setUpdate(update)
            policy.attach(snes)
        snes.setMonitor(record)
        with scope:
            snes.setFromOptions()
        forcing.attach(snes, forcing_state)
        pc = snes.getKSP().getPC()
        if pc.getType() == "python" and isinstance(pc.getPythonContext(), PicardSquared):
            step["pc"] = pc.getPythonContext()
            snes.setJacobian(jacobian, problem.J, problem.K)
        start = time.perf_counter()
        before = sum(problem.timings.values())
        with scope:
            snes.solve(None, x)
        problem.timings["linear_solve"] += (time.perf_counter() - start
                                            - (sum(problem.timings.values()) - before))
        problem.load(x)
        return {"linear_solver": options.name, "reason": int(snes.getConvergedReason()),
                "iterations": snes.getIterationNumber(), "residual_history": residuals,
                "nsf_history": nsf_history, "given_up": given_up[0],
                "steps": policy.modes if isinstance(policy, PicardNewtonSwitch) else []}
    finally:
        for item in (snes, b, x):
            item.destroy()
        if isinstance(policy, PicardNewtonSwitch):
            policy.destroy()


def solve_harmonic_mixed(field: MixedField, bcs=None, orientation=None, *, target="auto",
                         ghost: str = "continuous", delta: float | None = None,
                         solver: str = "auto", linear_solver: str = "auto", rtol: float = 1e-6,
                         max_it: int = 50, petsc_options: dict | None = None,
                         petsc_options_prefix: str = "ufl_smooth_", monitor=None,
                         stop_rule=None) -> HarmonicRun:
    """:func:`ufl_smooth.harmonic.solve_harmonic` on a mixed field (collective).

    ``bcs`` and ``orientation`` are ignored: the field holds its boundary nodes and
    orientations. ``target`` is a name (a user Function has no meaning across the parts).
    """
    if not isinstance(target, str):
        raise ValueError("a user target (Function or callable) is not supported on mixed "
                         "meshes; give a target name")
    problem = MixedHarmonicProblem(field, build_mixed_targets(field, target, ghost, delta))
    smoothness = [SmoothnessFunctional(X) for X in field.parts]
    try:
        def nsf() -> float:
            return sum(s.value() for s in smoothness)

        atol = 1e-12 * field.vector.norm()
        sets = option_sets(problem.depends_on_x, field.vector.getSize(), solver=solver,
                           linear_solver=linear_solver, rtol=rtol, atol=atol, max_it=max_it,
                           user=petsc_options)
        x0 = field.x.array.copy()
        attempts = []
        for options in sets:
            field.x.array[:] = x0
            attempts.append(_attempt(field, problem, options, solver=solver,
                                     prefix=petsc_options_prefix, nsf=nsf, monitor=monitor,
                                     report_inverted=any_rank(field.comm, monitor is not None),
                                     stop_rule=stop_rule))
            inverted = _count_inverted(field)
            if attempts[-1]["reason"] > 0 and inverted == 0 or attempts[-1]["given_up"]:
                break
        timings = dict(problem.timings)
        solves = problem.linear_solves
    finally:
        problem.destroy()
    last = attempts[-1]
    name = target if target != "auto" else "auto (" + ", ".join(
        f"{X.function_space.mesh.basix_cell().name}s {m.name if m else 'current'}"
        for X, m in zip(field.parts, problem.maps, strict=True)) + ")"
    return HarmonicRun(
        converged=last["reason"] > 0 and inverted == 0, reason=last["reason"],
        iterations=last["iterations"], linear_solves=solves,
        residual_history=last["residual_history"], nsf_history=last["nsf_history"],
        steps=last["steps"], target=name, inverted_cells=inverted,
        linear_solver=", then ".join(a["linear_solver"] for a in attempts), timings=timings)
