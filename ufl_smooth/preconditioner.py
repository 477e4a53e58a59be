"""A scalable preconditioner for the exact Newton Jacobian: two Picard solves, P^-1 = K^-1 K^-1.

Why it works: at a fixed target the flux of Eq. 33 is the cofactor of grad_xi X, whose
divergence vanishes (Piola), so in the Newton Jacobian J = K + (dF/dT) M the second-order
parts of the two terms cancel and J acts like K D^-1 K, a fourth-order operator (exactly
(1/4) K^2 in 1D). Neither GAMG nor ILU on J itself converges
(``benchmarks/bench_linear.py``), but K, the Picard matrix, is an SPD reference-space
diffusion with the same operator for x and y, which AMG solves well. So the preconditioner
applies K_s^-1 twice, K_s being the x-x block of K, to each coordinate component.
In a Picard step (J = K) it applies K_s^-1 once.

Used as a PETSc python PC on the pair (J, K); the inner solver has the options prefix
``<pc prefix>picard_`` (default: one GAMG V-cycle with SOR smoothing).
"""

from petsc4py import PETSc

from ufl_smooth.options import OptionsScope

INNER_DEFAULTS = {
    "ksp_type": "preonly",
    "pc_type": "gamg",
    "mg_levels_ksp_type": "richardson",
    "mg_levels_pc_type": "sor",
    "mg_levels_ksp_max_it": 2,
}


class PicardSquared:
    """PETSc python PC: ``K_s^-1 K_s^-1`` per coordinate component (``K_s^-1`` unsquared).

    Its preconditioning matrix must be the Picard matrix K (interleaved x, y unknowns).
    """

    def __init__(self):
        self.squared = True
        self._components = None
        self._K_s = None
        self._inner = None
        self._work = None
        self._defaults = None

    def setUp(self, pc: PETSc.PC) -> None:  # noqa: N802  (petsc4py's name)
        """Extract K_s from the current K and set the inner solver up on it."""
        _, K = pc.getOperators()
        first = self._inner is None
        if first:
            start, end = K.getOwnershipRange()
            self._components = [
                PETSc.IS().createStride((end - start) // 2, start + c, 2, comm=K.comm)
                for c in (0, 1)
            ]
            self._inner = PETSc.KSP().create(K.comm)
            prefix = f"{pc.getOptionsPrefix() or ''}picard_"
            self._inner.setOptionsPrefix(prefix)
            given = PETSc.Options(prefix)
            self._defaults = OptionsScope(prefix, {key: value for key, value in
                                                   INNER_DEFAULTS.items()
                                                   if not given.hasName(key)})
            self._work = K.createVecLeft()
        # GAMG reads its level options at every set-up: the defaults are there while it does.
        with self._defaults:
            if first:
                self._inner.setFromOptions()
            x = self._components[0]
            self._K_s = K.createSubMatrix(x, x, submat=self._K_s)
            self._inner.setOperators(self._K_s)
            self._inner.setUp()

    def _solve_components(self, b: PETSc.Vec, x: PETSc.Vec) -> None:
        for component in self._components:
            b_c, x_c = b.getSubVector(component), x.getSubVector(component)
            self._inner.solve(b_c, x_c)
            b.restoreSubVector(component, b_c)
            x.restoreSubVector(component, x_c)

    def apply(self, pc: PETSc.PC, b: PETSc.Vec, x: PETSc.Vec) -> None:
        """Set x = K^-1 K^-1 b (or K^-1 b in a Picard step)."""
        if self.squared:
            self._solve_components(b, self._work)
            self._solve_components(self._work, x)
        else:
            self._solve_components(b, x)

    def destroy(self, pc: PETSc.PC) -> None:
        """Free the inner solver and its matrix."""
        for obj in [self._inner, self._K_s, self._work, *(self._components or [])]:
            if obj is not None:
                obj.destroy()
