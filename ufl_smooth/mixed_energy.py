"""The energy stages on mixed meshes: :func:`untangle_mixed` and :func:`improve_mixed`.

The loops, schedules and checks are :mod:`ufl_smooth.untangle`'s (``_untangle`` and
``_improve``); what differs is the assembly backend, :class:`_MixedSystem`: each cell type's
energy, residual and exact Hessian are assembled on its own mesh and summed into one global
system over the shared nodes (:class:`~ufl_smooth.mixed.GlobalSystem`), solved by a PETSc
SNES made here (dolfinx's ``NonlinearProblem`` takes one mesh).
"""

import functools

import dolfinx
import numpy as np
from petsc4py import PETSc

from ufl_smooth.mixed import GlobalSystem, MixedField
from ufl_smooth.untangle import THETA, EnergyResult, _improve, _Parts, _untangle, near_null_space


class _MixedEnergy(_Parts):
    """The parts' set-up and checks of a mixed field (``untangle._Parts``)."""

    def __init__(self, field: MixedField):
        super().__init__(field.parts, field.orientations)


class _MixedSystem:
    """The assembly backend of a mixed field (see ``untangle._MeshSystem``).

    SNES iterates on the global vector of all nodes; its held nodes are the mixed mesh's
    boundary nodes, or ``held`` (owned nodes, local numbers: a sliding boundary's fixed ones).
    """

    def __init__(self, field: MixedField, held: np.ndarray | None = None):
        self.field, self.comm, self._held = field, field.comm, held
        field.to_parts()
        self.setup = _MixedEnergy(field)
        self.system = self.snes = None

    @property
    def vector(self) -> PETSc.Vec:
        """The global vector of the node positions."""
        return self.field.vector

    def load(self, x: PETSc.Vec) -> None:
        """Give the parts the positions x (a vector of the global layout)."""
        self.field.to_parts(x)

    def sync(self) -> None:
        """Give the parts :attr:`vector`'s values after a change."""
        self.field.to_parts()

    def start(self, residuals: list, hessians: list, prefix: str) -> PETSc.SNES:
        """A SNES on the global system of the parts' residuals and Hessians."""
        self.system = GlobalSystem(self.field, [dolfinx.fem.form(f) for f in residuals],
                                   [dolfinx.fem.form(h) for h in hessians], self._held)
        self.A, self.P, self.b = self.system.A, None, self.system.b
        self.snes = PETSc.SNES().create(self.comm)
        self.snes.setOptionsPrefix(prefix)
        return self.snes

    def near_null_space(self, rotations: bool) -> PETSc.NullSpace:
        """``untangle.near_null_space`` of the owned nodes."""
        owned = self.A.getLocalSize()[0] // 2
        return near_null_space(self.A, self.field.x.array.reshape(-1, 2)[:owned], rotations)

    def held(self):
        """Indices into the owned entries of :attr:`vector` of the held nodes."""
        return (self.field.fixed_local if self._held is None
                else self.field.held_rows(self._held)[1])

    def residual(self, snes: PETSc.SNES, x: PETSc.Vec, b: PETSc.Vec) -> None:
        """The summed residual (zero at the held nodes)."""
        self.system.residual(x, b)

    def jacobian(self, snes: PETSc.SNES, x: PETSc.Vec, A: PETSc.Mat, P: PETSc.Mat) -> None:
        """The summed Hessian (identity rows and columns at the held nodes)."""
        self.system.jacobian(x, A)

    def solve(self) -> None:
        """One SNES solve from the global vector, the result put into it."""
        self.snes.solve(None, self.field.vector)

    def destroy(self) -> None:
        """Free the SNES and the global system (if made)."""
        for item in (self.snes, self.system):
            if item is not None:
                item.destroy()
        self.system = self.snes = None


def untangle_mixed(field: MixedField, bcs=None, orientation=None, *, max_solves: int = 100,
                   max_it: int = 10, theta: float = THETA, linear_solver: str = "auto",
                   petsc_options_prefix: str = "ufl_smooth_untangle_",
                   until_valid: bool = False, held: np.ndarray | None = None) -> EnergyResult:
    """:func:`ufl_smooth.untangle.untangle` on a mixed field (its vector updated in place).

    ``bcs`` and ``orientation`` are taken for the signature of ``untangle`` and ignored: the
    field holds its boundary nodes and orientations. ``until_valid`` as in ``untangle``.
    ``held``: per owned node, whether it is held too (besides the boundary).
    """
    return _untangle(_MixedSystem(field, _held(field, None, held)), max_solves=max_solves,
                     max_it=max_it, theta=theta,
                     linear_solver=linear_solver, prefix=petsc_options_prefix,
                     until_valid=until_valid)


def improve_mixed(field: MixedField, bcs=None, orientation=None, *, p: float = 8.0,
                  max_it: int = 30, rtol: float = 1e-8, linear_solver: str = "auto",
                  petsc_options_prefix: str = "ufl_smooth_improve_", sliding=None,
                  watch_worst: bool = False, held: np.ndarray | None = None) -> EnergyResult:
    """:func:`ufl_smooth.untangle.improve` on a mixed field (its vector updated in place).

    ``bcs`` and ``orientation`` are ignored (see :func:`untangle_mixed`); ``watch_worst`` as
    in ``improve``. ``sliding``: a ``SlidingBoundary`` of the field
    (:func:`ufl_smooth.mixed_sliding.mixed_sliding`); only its fixed nodes are held.
    ``held``: per owned node, whether it is held too (the repair's nodes put back).
    """
    return _improve(_MixedSystem(field, _held(field, sliding, held)), p=p, max_it=max_it, rtol=rtol,
                    linear_solver=linear_solver, prefix=petsc_options_prefix, sliding=sliding,
                    watch_worst=watch_worst)


def _held(field: MixedField, sliding, held: np.ndarray | None) -> np.ndarray | None:
    """The owned nodes (local numbers) to hold, ``None`` for the boundary alone.

    The boundary's (or sliding's fixed) nodes, and those marked in ``held``.
    """
    nodes = None if sliding is None else sliding.fixed_nodes
    if held is None:
        return nodes
    lo, hi = field.owned
    fixed = field.mesh.fixed[lo:hi] if nodes is None else np.isin(np.arange(hi - lo), nodes)
    return np.flatnonzero(fixed | held)


def like(preset: functools.partial, solver, **override) -> functools.partial:
    """``solver`` with the arguments of a preset of the single-type solvers (and ``override``).

    ``like(smooth.ROBUST_UNTANGLE, untangle_mixed)``: the robust default's settings are
    defined once, in ``smooth``, for both kinds of mesh.
    """
    return functools.partial(solver, *preset.args, **(preset.keywords | override))


__all__ = ["improve_mixed", "like", "untangle_mixed"]
