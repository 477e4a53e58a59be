"""The energy stages on mixed meshes: :func:`untangle_mixed` and :func:`improve_mixed`.

The same energies (``forms/shape_energy.py``), the same schedules (Garanzha's eps rule, the
continuation in p, the Hessian shift after a failed line search) and the same validity
checks as :mod:`ufl_smooth.untangle`, whose step rules and per-cell set-up are reused here;
what differs is the assembly: each cell type's energy, residual and exact Hessian are
assembled on its own mesh and summed into one global system over the shared nodes
(:class:`~ufl_smooth.mixed.GlobalSystem`), solved by a PETSc SNES made here (dolfinx's
``NonlinearProblem`` takes one mesh). The Newton systems are solved as in ``untangle.py``:
MUMPS LU up to ``KRYLOV_THRESHOLD`` unknowns, CG + GAMG (rigid motions as near null space,
the step held at zero on the boundary) above.
"""

import time

import dolfinx
import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.forms.shape_energy import (
    oriented_area,
    polish_energy,
    reference_volume,
    untangling_energy,
)
from ufl_smooth.mixed import GlobalSystem, MixedField
from ufl_smooth.options import options_scope
from ufl_smooth.untangle import (
    KRYLOV_OPTIONS,
    KRYLOV_THRESHOLD,
    LINEAR_SOLVERS,
    LU_OPTIONS,
    STAGE_RETRIES,
    THETA,
    EnergyResult,
    _Energy,
    _exponents,
    _InversionCheck,
    _next_eps,
    _next_shift,
)


class _MixedEnergy:
    """The parts' set-up (``untangle._Energy``) and the combined checks of a mixed field."""

    def __init__(self, field: MixedField):
        self.field, self.comm = field, field.comm
        self.parts = [_Energy(X, o) for X, o in zip(field.parts, field.orientations,
                                                    strict=True)]
        self._checks = [_InversionCheck(X, o) for X, o in zip(field.parts, field.orientations,
                                                              strict=True)]
        self.interior = any(p.interior for p in self.parts)

    def count_inverted(self) -> int:
        """Global number of inverted cells of all parts at the parts' positions."""
        return sum(check(X) for check, X in zip(self._checks, self.field.parts, strict=True))

    def min_det(self, scales=None) -> float:
        """Global minimum of D / scale over the parts' checked points."""
        scales = scales or [1.0] * len(self.parts)
        return min(p.min_det(X, s) for p, X, s in zip(self.parts, self.field.parts, scales,
                                                        strict=True))

    def mean_det(self) -> float:
        """The domain's area per ideal cell, over all parts."""
        area = volume = 0.0
        for p, X in zip(self.parts, self.field.parts, strict=True):
            area += dolfinx.fem.assemble_scalar(dolfinx.fem.form(
                oriented_area(X, p.o, p.cellname, p.degree)))
            volume += dolfinx.fem.assemble_scalar(dolfinx.fem.form(
                reference_volume(X, p.cellname, p.degree)))
        return self.comm.allreduce(area, op=MPI.SUM) / self.comm.allreduce(volume, op=MPI.SUM)

    def constants(self, value: float) -> list:
        """One dolfinx Constant per part (forms on different meshes need their own)."""
        return [dolfinx.fem.Constant(p.mesh, float(value)) for p in self.parts]

    def forms(self, energies: list) -> tuple[list, list, list]:
        """Compiled energies, residuals and Hessians of the parts' energies."""
        E, F, H = [], [], []
        for X, e in zip(self.field.parts, energies, strict=True):
            V = X.function_space
            residual = ufl.derivative(e, X, ufl.TestFunction(V))
            E.append(dolfinx.fem.form(e))
            F.append(dolfinx.fem.form(residual))
            H.append(dolfinx.fem.form(ufl.derivative(residual, X, ufl.TrialFunction(V))))
        return E, F, H


class _Point:
    """Validity and energies of the point the parts hold, each computed once per point."""

    def __init__(self, setup: _MixedEnergy, valid: bool | None = None):
        self.setup, self.comm = setup, setup.comm
        self._x = setup.field.x.array.copy()
        self._valid, self._energies = valid, {}

    def at(self, x: PETSc.Vec) -> None:
        """Move to x (the parts get its values; the records are kept if x is the same)."""
        self.setup.field.to_parts(x)
        same = np.array_equal(self._x, x.array_r)
        if not self.comm.allreduce(same, op=MPI.LAND):
            self._x = x.array_r.copy()
            self._valid, self._energies = None, {}

    def new_parameters(self) -> None:
        """Forget the energies (a form's parameter changed)."""
        self._energies = {}

    def valid(self) -> bool:
        """No cell inverted at the current point (collective)."""
        if self._valid is None:
            self._valid = self.setup.count_inverted() == 0
        return self._valid

    def energy(self, forms: list) -> float:
        """The sum of the parts' scalar forms over all ranks (collective)."""
        key = id(forms[0])
        if key not in self._energies:
            local = sum(dolfinx.fem.assemble_scalar(f) for f in forms)
            self._energies[key] = self.comm.allreduce(local, op=MPI.SUM)
        return self._energies[key]


def _linear_solver(field: MixedField, choice: str) -> tuple[str, dict]:
    """(name, PETSc options) of the Newton systems' solver, as ``untangle._linear_solver``."""
    if choice not in LINEAR_SOLVERS:
        raise ValueError(f"unknown linear solver {choice!r}; choose from "
                         f"{', '.join(LINEAR_SOLVERS)}")
    if choice == "lu" or (choice == "auto" and 2 * field.mesh.num_nodes <= KRYLOV_THRESHOLD):
        return "lu-mumps", dict(LU_OPTIONS)
    return "cg-gamg", dict(KRYLOV_OPTIONS)


def _rigid_motions(field: MixedField, A: PETSc.Mat) -> PETSc.NullSpace:
    """The two translations and the rotation of the node positions, orthonormal."""
    x = field.x.array.reshape(-1, 2)
    centre = np.array([field.comm.allreduce(float(x[:, k].sum())) for k in range(2)])
    y = x - centre / max(field.mesh.num_nodes, 1)
    ones, zeros = np.ones(len(x)), np.zeros(len(x))
    vectors = []
    for mode in ([ones, zeros], [zeros, ones], [-y[:, 1], y[:, 0]]):
        v = A.createVecRight()
        v.array[:] = np.stack(mode, axis=1).ravel()
        for u in vectors:  # Gram-Schmidt (collective dots)
            v.axpy(-v.dot(u), u)
        v.normalize()
        vectors.append(v)
    space = PETSc.NullSpace().create(vectors=vectors, comm=field.comm)
    for v in vectors:
        v.destroy()
    return space


def _snes(system: GlobalSystem, point: _Point, energy: list, prefix: str, options: dict,
          shift: list, check: bool) -> PETSc.SNES:
    """A SNES on the global system: objective, (guarded) residual, shifted Hessian."""
    snes = PETSc.SNES().create(system.field.comm)
    snes.setOptionsPrefix(prefix)
    if options.get("pc_type") == "gamg":
        space = _rigid_motions(system.field, system.A)
        system.A.setNearNullSpace(space)
        space.destroy()
    if options.get("ksp_type") != "preonly":  # an inexact step is only nearly zero there
        held = system.field.fixed_local

        def post_solve(ksp, rhs, x):
            x.array[held] = 0.0

        snes.getKSP().setPostSolve(post_solve)

    def objective(snes, x):
        point.at(x)
        return np.inf if check and not point.valid() else point.energy(energy)

    def residual(snes, x, b):
        point.at(x)
        if check and not point.valid():
            snes.setFunctionDomainError()
            return
        system.residual(x, b)

    def jacobian(snes, x, A, P):
        system.jacobian(x, A)
        if shift[0] > 0.0:
            diagonal = A.getDiagonal()
            scale = diagonal.norm(PETSc.NormType.NORM_1) / diagonal.getSize()
            diagonal.destroy()
            A.shift(shift[0] * scale)

    snes.setObjective(objective)
    snes.setFunction(residual, system.b)
    snes.setJacobian(jacobian, system.A)
    with options_scope(prefix, options):
        snes.setFromOptions()
    return snes


def untangle_mixed(field: MixedField, bcs=None, orientation=None, *, max_solves: int = 100,
                   max_it: int = 10, theta: float = THETA, linear_solver: str = "auto",
                   petsc_options_prefix: str = "ufl_smooth_untangle_") -> EnergyResult:
    """:func:`ufl_smooth.untangle.untangle` on a mixed field (its vector updated in place).

    ``bcs`` and ``orientation`` are taken for the signature of ``untangle`` and ignored: the
    field holds its boundary nodes and orientations.
    """
    start = time.perf_counter()
    solver_name, linear = _linear_solver(field, linear_solver)
    setup = _MixedEnergy(field)
    field.to_parts()
    inverted_before = inverted = setup.count_inverted()
    record = EnergyResult(False, 0, 0, inverted_before, inverted, [], 0.0,
                          quadrature="interior" if setup.interior else "checked points",
                          linear_solver=solver_name)
    record.min_det_history.append(setup.min_det())
    if inverted == 0:
        record.converged = True
        record.wall_time_s = time.perf_counter() - start
        return record
    if not setup.mean_det() > 0:
        raise ValueError("the boundary encloses no positive area: nothing to untangle into")
    lams = [p.target_sizes(X) for p, X in zip(setup.parts, field.parts, strict=True)]
    scales = [lam.x.array[: len(o)] for lam, o in zip(lams, field.orientations, strict=True)]
    eps, th = setup.constants(1.0), setup.constants(theta)
    E, F, H = setup.forms([
        untangling_energy(X, p.o, lam, e, t, p.cellname, p.degree, p.interior)
        for X, p, lam, e, t in zip(field.parts, setup.parts, lams, eps, th, strict=True)])
    d = setup.min_det(scales)
    eps_value = _next_eps(1.0, d, 0.0)
    options = linear | {"snes_linesearch_type": "bt", "snes_max_it": max_it,
                        "snes_rtol": 1e-6, "snes_atol": 0.0, "snes_stol": 0.0,
                        "snes_max_funcs": 100 * max_it}
    point, shift = _Point(setup), [0.0]
    system = snes = None
    try:
        system = GlobalSystem(field, F, H)
        snes = _snes(system, point, E, petsc_options_prefix, options, shift, check=False)
        record.min_det_history[-1] = d
        for _ in range(max_solves):
            for e in eps:
                e.value = eps_value
            point.new_parameters()
            point.at(field.vector)
            E_prev = point.energy(E)
            record.eps_history.append(float(eps_value))
            snes.solve(None, field.vector)
            record.solves += 1
            record.iterations += snes.getIterationNumber()
            record.linear_iterations += snes.getLinearSolveIterations()
            record.reasons.append(int(snes.getConvergedReason()))
            point.at(field.vector)
            E_now = point.energy(E)
            record.energy_history.append(E_now)
            d = setup.min_det(scales)
            record.min_det_history.append(d)
            inverted = setup.count_inverted()
            if inverted == 0:
                break
            shift[0] = _next_shift(shift[0], snes.getConvergedReason())
            sigma = max(1.0 - E_now / E_prev, 0.1) if E_prev > 0 else 0.1
            eps_value = _next_eps(eps_value, d, sigma)
    finally:
        _destroy(snes, system)
        field.to_parts()
    record.inverted_cells = inverted
    record.converged = inverted == 0
    record.wall_time_s = time.perf_counter() - start
    return record


class _Tracker:
    """Convergence test of :func:`improve_mixed`'s stages; keeps the best valid iterates.

    As ``untangle._Tracker``, on the global vector.
    """

    def __init__(self, field: MixedField, point: _Point, stage_energy, target_energy,
                 at_target, rtol: float, max_it: int):
        self.field, self.point, self.rtol, self.max_it = field, point, rtol, max_it
        self.stage_energy, self.target_energy, self.at_target = (stage_energy, target_energy,
                                                                 at_target)
        self.best_x, self.stage_x = field.vector.copy(), field.vector.copy()
        point.at(field.vector)
        self.best_value = point.energy(target_energy)
        self.history: list[float] = []

    def start_stage(self) -> None:
        """Reset the stage's records to the current point (p has changed)."""
        self.field.vector.copy(self.stage_x)
        self.point.at(self.field.vector)
        self.point.new_parameters()
        self.stage_value = self.previous = self.point.energy(self.stage_energy)
        self.fnorm0 = None

    def converged(self, snes: PETSc.SNES, it: int, norms) -> int:
        """Relative residual test, round-off stagnation test; records the iterate."""
        _, _, fnorm = norms
        reason = PETSc.SNES.ConvergedReason
        if it == 0:
            self.fnorm0 = fnorm
            return reason.ITERATING
        x = snes.getSolution()
        self.point.at(x)
        if not self.point.valid():
            return reason.ITERATING if it < self.max_it else reason.DIVERGED_MAX_IT
        value = self.point.energy(self.stage_energy)
        target = value if self.at_target() else self.point.energy(self.target_energy)
        self.history.append(target)
        if value < self.stage_value:
            self.stage_value = value
            x.copy(self.stage_x)
        if target < self.best_value:
            self.best_value = target
            x.copy(self.best_x)
        stalled = abs(self.previous - value) <= 1e-14 * abs(value)
        self.previous = value
        if fnorm <= self.rtol * self.fnorm0:
            return reason.CONVERGED_FNORM_RELATIVE
        if stalled:
            return reason.CONVERGED_SNORM_RELATIVE
        return reason.ITERATING if it < self.max_it else reason.DIVERGED_MAX_IT

    def finish_stage(self) -> None:
        """Put the stage's best iterate into the field."""
        self.stage_x.copy(self.field.vector)

    def restore_best(self) -> None:
        """Put the best iterate at the requested p into the field and free the copies."""
        self.best_x.copy(self.field.vector)
        self.field.to_parts()
        self.best_x.destroy()
        self.stage_x.destroy()


def improve_mixed(field: MixedField, bcs=None, orientation=None, *, p: float = 8.0,
                  max_it: int = 30, rtol: float = 1e-8, linear_solver: str = "auto",
                  petsc_options_prefix: str = "ufl_smooth_improve_") -> EnergyResult:
    """:func:`ufl_smooth.untangle.improve` on a mixed field (its vector updated in place).

    ``bcs`` and ``orientation`` are ignored (see :func:`untangle_mixed`).
    """
    start = time.perf_counter()
    solver_name, linear = _linear_solver(field, linear_solver)
    setup = _MixedEnergy(field)
    field.to_parts()
    if inverted := setup.count_inverted():
        raise ValueError(f"improve needs a valid mesh; {inverted} cells are inverted "
                         "(untangle first)")
    record = EnergyResult(False, 0, 0, 0, 0, [], 0.0,
                          quadrature="interior" if setup.interior else "checked points",
                          linear_solver=solver_name)
    stage_p, target_p = setup.constants(1.0), setup.constants(p)
    stage_E, F, H = setup.forms([
        polish_energy(X, s.o, q, s.cellname, s.degree, s.interior)
        for X, s, q in zip(field.parts, setup.parts, stage_p, strict=True)])
    target_E = [dolfinx.fem.form(polish_energy(X, s.o, q, s.cellname, s.degree, s.interior))
                for X, s, q in zip(field.parts, setup.parts, target_p, strict=True)]
    point = _Point(setup, valid=True)
    track = _Tracker(field, point, stage_E, target_E,
                     lambda: stage_p[0].value == target_p[0].value, rtol, max_it)
    record.energy_history.append(track.best_value)
    options = linear | {"snes_linesearch_type": "bt", "snes_max_it": max_it,
                        "snes_max_funcs": 100 * max_it}
    shift = [0.0]
    system = snes = None
    try:
        system = GlobalSystem(field, F, H)
        snes = _snes(system, point, stage_E, petsc_options_prefix, options, shift, check=True)
        snes.setConvergenceTest(track.converged)
        for q in _exponents(p):
            for c in stage_p:
                c.value = q
            for _ in range(1 + STAGE_RETRIES):
                track.start_stage()
                snes.solve(None, field.vector)
                track.finish_stage()
                record.solves += 1
                record.iterations += snes.getIterationNumber()
                record.linear_iterations += snes.getLinearSolveIterations()
                reason = snes.getConvergedReason()
                record.reasons.append(int(reason))
                shift[0] = _next_shift(shift[0], reason)
                if reason != PETSc.SNES.ConvergedReason.DIVERGED_LINE_SEARCH:
                    break
        record.converged = record.reasons[-1] > 0
    finally:
        _destroy(snes, system)
        record.energy_history.extend(track.history)
        track.restore_best()
    record.inverted_cells = setup.count_inverted()
    record.wall_time_s = time.perf_counter() - start
    return record


def _destroy(*objects) -> None:
    """Free the PETSc objects that were made (None: not made)."""
    for item in objects:
        if item is not None:
            item.destroy()


__all__ = ["improve_mixed", "untangle_mixed"]
