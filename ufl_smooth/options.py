"""PETSc options: set under a prefix for as long as they are read, then removed.

Every PETSc object here reads its options through :func:`options_scope`, so nothing is left in
the global options database after a run, whether it succeeded or raised.
"""

from petsc4py import PETSc


class OptionsScope:
    """Options set under ``prefix`` by :meth:`set` and removed again by :meth:`clear`.

    Also a context manager (set on entry, cleared on every way out). A value that was already
    in the database under the same name is put back by ``clear``.
    """

    def __init__(self, prefix: str, options: dict):
        self.prefix = prefix
        self.options = dict(options)
        self._database = PETSc.Options(prefix)
        self._previous: dict[str, str] = {}
        self._active = False

    def set(self) -> None:
        """Put the options into the database."""
        self._previous = {key: self._database.getString(key) for key in self.options
                          if self._database.hasName(key)}
        for key, value in self.options.items():
            self._database[key] = value
        self._active = True

    def clear(self) -> None:
        """Remove what :meth:`set` put in (idempotent)."""
        if not self._active:
            return
        for key in self.options:
            self._database.delValue(key)
        for key, value in self._previous.items():
            self._database[key] = value
        self._active = False

    def __enter__(self):
        self.set()
        return self

    def __exit__(self, *exc):
        self.clear()


options_scope = OptionsScope  # ``with options_scope(prefix, options): ...``


def leftover_options(prefix: str) -> list[str]:
    """Names in the global database that start with ``prefix`` (for tests: should be none)."""
    return sorted(key for key in PETSc.Options().getAll() if key.startswith(prefix))


# --- The solver options of a smoothing run -------------------------------------------------

SOLVERS = ("auto", "newton", "picard")
LINEAR_SOLVERS = ("auto", "lu", "krylov")

# Above this many unknowns a linear problem (a target that does not depend on X) is solved by
# CG + GAMG: its matrix is the SPD stiffness of Eq. 33 at a fixed target, which AMG handles.
KRYLOV_THRESHOLD = 50_000
# Above this many unknowns the exact Newton Jacobian is solved by GMRES + PicardSquared
# instead of LU, whose time grows like N^1.4 and whose factors outgrow memory.
NEWTON_KRYLOV_THRESHOLD = 20_000
# In 3D the LU of J fills in far more (each node couples to the nodes of the cells across the
# faces of its cells): on perturbed hexahedral cubes the paper's method took 0.22 / 0.54 /
# 1.55 / 5.9 s with LU against 0.15 / 0.27 / 0.50 / 1.28 s with GMRES + PicardSquared at
# 1,029 / 2,187 / 3,993 / 10,125 unknowns, and 3.96 s against 1.04 s on the folded duct's
# 3,993 (one run; the same results).
NEWTON_KRYLOV_THRESHOLD_3D = 1_000

SNES_DEFAULTS = {"snes_type": "newtonls", "snes_linesearch_type": "basic", "snes_stol": 0.0}
LU_OPTIONS = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
NEWTON_KRYLOV_OPTIONS = {
    "ksp_type": "gmres",
    "ksp_pc_side": "right",  # GMRES then minimises the true residual
    "ksp_gmres_restart": 100,
    "ksp_max_it": 500,
    "pc_type": "python",
    "pc_python_type": "ufl_smooth.preconditioner.PicardSquared",
    "snes_ksp_ew": True,  # inexact Newton: loose solves far from the solution
    "snes_max_linear_solve_fail": 10**6,  # an unconverged GMRES still gives a usable step
}


def linear_solver_options(depends_on_x: bool, num_unknowns: int, rtol: float,
                          choice: str = "auto", dim: int = 2) -> tuple[str, dict]:
    """(name, PETSc options) of the linear solver for a problem of this kind and size.

    ``choice`` is ``auto``, ``lu`` or ``krylov``. With the exact Newton Jacobian (targets that
    depend on X), ``auto`` takes MUMPS LU up to ``NEWTON_KRYLOV_THRESHOLD`` unknowns
    (``NEWTON_KRYLOV_THRESHOLD_3D`` on a mesh of dimension ``dim`` = 3) and
    GMRES preconditioned by two Picard solves
    (:class:`~ufl_smooth.preconditioner.PicardSquared`) above it: GAMG, ILU(1) and the
    paper's FGMRES + ASM/ILU(1) applied to J itself all stall (``benchmarks/bench_linear.py``).
    A linear problem takes CG + GAMG above ``KRYLOV_THRESHOLD`` unknowns and LU below.
    """
    if choice not in LINEAR_SOLVERS:
        raise ValueError(f"unknown linear solver {choice!r}; choose from "
                         f"{', '.join(LINEAR_SOLVERS)}")
    newton = NEWTON_KRYLOV_THRESHOLD_3D if dim == 3 else NEWTON_KRYLOV_THRESHOLD
    threshold = newton if depends_on_x else KRYLOV_THRESHOLD
    if choice == "lu" or (choice == "auto" and num_unknowns <= threshold):
        return "lu-mumps", dict(LU_OPTIONS)
    if depends_on_x:
        return "gmres-picard-squared", dict(NEWTON_KRYLOV_OPTIONS)
    return "cg-gamg", {"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": min(1e-8, 1e-2 * rtol)}


def names_linear_solver(options: dict | None) -> bool:
    """Whether user options choose the linear solver themselves (a ``ksp_type`` or ``pc_type``)."""
    return bool(options) and ("ksp_type" in options or "pc_type" in options)


def smoothing_options(linear: dict, *, solver: str, rtol: float, atol: float, max_it: int,
                      user: dict | None = None) -> dict:
    """The complete SNES option set of one run.

    ``linear`` are the linear solver's options (:func:`linear_solver_options`). User options
    override ours key by key; if they name a ``ksp_type`` or ``pc_type`` they replace the
    automatic linear solver's options as a whole (a GMRES setting has no meaning for CG).
    """
    options = SNES_DEFAULTS | {"snes_rtol": rtol, "snes_atol": atol, "snes_max_it": max_it}
    if solver == "auto":  # a failed Newton line search is the policy's to reject, not fatal
        options["snes_max_fail"] = max_it
    if not names_linear_solver(user):
        options |= linear
    return options | (user or {})
