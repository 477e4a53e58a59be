"""One-off preconditioner variants for J (issue 14; DECISIONS.md, stretched grids).

``Composite``: K^-1 D K^-1 composed multiplicatively with block Jacobi (LU blocks) on the
stored J. ``HalfMetric``: K_h^-1 D K_h^-1 from the Picard matrix of a power of the metric,
G^p with p from the environment variable HALF_POWER (0, 1/8, 1/4, 3/8, 1/2, 3/4, 1), from
the first Newton step (the kept version is ``PicardSquared.root_metric``). The LU switch is
off. Prints Newton steps, GMRES iterations per step and (iterations, reason, digits asked)::

    python benchmarks/pc_variants.py boundary-layer 1e4 base,half,both1600lu
"""
import os
import sys
import time

import mpi4py.MPI  # noqa: F401  (before petsc4py)
import numpy as np
from petsc4py import PETSc

from ufl_smooth.preconditioner import PicardSquared


class Composite(PicardSquared):
    """Multiplicative: x = P1 b; x += L (b - J x) [; x += P1 (b - J x)] with L local on J.

    Options (prefix <pc>composite_): order = after|before|both|sandwich, block = nodes/block.
    """

    def setUp(self, pc):  # noqa: N802
        super().setUp(pc)
        if not self.squared or self.direct:
            return
        J, _ = pc.getOperators()
        prefix = f"{pc.getOptionsPrefix() or ''}local_"
        opts = PETSc.Options(pc.getOptionsPrefix() or "")
        self.order = opts.getString("composite_order", "after")
        block = opts.getInt("composite_block", 400)
        if getattr(self, "_local", None) is None:
            self._local = PETSc.KSP().create(J.comm)
            self._local.setOptionsPrefix(prefix)
            self._local.setType("preonly")
            lopts = PETSc.Options(prefix)
            n = J.getLocalSize()[0]
            for key, value in {"pc_type": "bjacobi", "sub_pc_type": "lu"}.items():
                if not lopts.hasName(key):
                    lopts[key] = value
            lopts["pc_bjacobi_local_blocks"] = max(1, n // block)
            self._local.setFromOptions()
            self._r = J.createVecLeft()
            self._y = J.createVecLeft()
        self._local.setOperators(J)
        self._local.setUp()
        self._J = J

    def _p1(self, b, x):
        self._solve_components(b, self._work)
        self._work.pointwiseMult(self._work, self._scale)
        self._solve_components(self._work, x)

    def _correct(self, b, x, stage):
        self._J.mult(x, self._r)
        self._r.aypx(-1.0, b)
        stage(self._r, self._y)
        x.axpy(1.0, self._y)

    def apply(self, pc, b, x):  # noqa: D102
        if not self.squared or self.direct:
            return super().apply(pc, b, x)
        local = self._local.solve
        if self.order in ("after", "both"):
            self._p1(b, x)
            self._correct(b, x, local)
            if self.order == "both":
                self._correct(b, x, self._p1)
        elif self.order == "before":
            local(b, x)
            self._correct(b, x, self._p1)
        elif self.order == "sandwich":
            local(b, x)
            self._correct(b, x, self._p1)
            self._correct(b, x, local)


def lpc_is_bjacobi(ksp):
    return ksp.getPC().getType() == "bjacobi"


def run(family, cells, variant_names, variants):
    import families
    from bench_scaling import KrylovLog

    import ufl_smooth
    from ufl_smooth import preconditioner

    preconditioner.DIRECT_MAX_UNKNOWNS = 0
    original = preconditioner.PicardSquared.next_solve
    digits = []

    def next_solve(self, ksp, first):
        if not first:
            digits.append((ksp.getIterationNumber(), ksp.getConvergedReason(),
                           round(-np.log10(ksp.getTolerances()[0]), 1)))
        return original(self, ksp, first)

    preconditioner.PicardSquared.next_solve = next_solve
    mesh = families.build(family, cells)
    for name in variant_names:
        t = time.perf_counter()
        with KrylovLog() as log:
            r = ufl_smooth.smooth(mesh, method="paper", petsc_options=variants[name])
        its = [s["iterations"] for s in log.solves]
        print(family, cells, name, round(time.perf_counter() - t, 2), r.iterations, r.converged,
              round(r.timings["linear_solve"], 2), its, flush=True)
        print("   (its, reason, digits)", digits, flush=True)
        digits.clear()


C = {"pc_python_type": "pc_variants.Composite"}
VARIANTS = {
    "base": {},
    "after400lu": C | {"composite_order": "after", "composite_block": 400},
    "both400lu": C | {"composite_order": "both", "composite_block": 400},
    "before400lu": C | {"composite_order": "before", "composite_block": 400},
    "sand400lu": C | {"composite_order": "sandwich", "composite_block": 400},
    "after100lu": C | {"composite_order": "after", "composite_block": 100},
    "after1600lu": C | {"composite_order": "after", "composite_block": 1600},
    "both4000lu": C | {"composite_order": "both", "composite_block": 4000},
    "sand1600lu": C | {"composite_order": "sandwich", "composite_block": 1600},
    "both1600lu": C | {"composite_order": "both", "composite_block": 1600},
    "afterilu": C | {"composite_order": "after", "composite_block": 400,
                     "local_sub_pc_type": "ilu"},
}

# --- P = K_h D^-1 K_h with K_h the Picard matrix of the metric sqrt(G) -------------------

def sqrt_metric(G):
    """The SPD square root of a 2x2 SPD G: (G + sqrt(det G) I) / sqrt(tr G + 2 sqrt(det G))."""
    import ufl

    s = ufl.sqrt(ufl.det(G))
    return (G + s * ufl.Identity(2)) / ufl.sqrt(ufl.tr(G) + 2 * s)


class HalfMetric(PicardSquared):
    """K_h^-1 D K_h^-1 in Newton steps, K_h assembled from ``self.half_form`` (set from outside)."""

    half_form = None
    bcs = None

    def setUp(self, pc):  # noqa: N802
        if not self.squared or self.direct or self.half_form is None:
            return super().setUp(pc)
        import dolfinx.fem.petsc

        J, K = pc.getOperators()
        if getattr(self, "_K_h", None) is None:
            self._K_h = dolfinx.fem.petsc.assemble_matrix(self.half_form, bcs=self.bcs)
        else:
            self._K_h.zeroEntries()
            dolfinx.fem.petsc.assemble_matrix(self._K_h, self.half_form, bcs=self.bcs)
        self._K_h.assemble()
        self._K_h.setBlockSize(K.getBlockSize())
        super().setUp(pc)  # inner solver on K's x-x block, D from K: both replaced below
        self._set_scale(J, self._K_h)
        x = self._components[0]
        with self._defaults:
            self._K_hs = self._K_h.createSubMatrix(x, x, submat=getattr(self, "_K_hs", None))
            self._inner.setOperators(self._K_hs)
            self._inner.setUp()


def install_half_metric():
    """Give every SmoothingProblem's HalfMetric PC the form of K_h."""
    import dolfinx
    import ufl
    from ufl_smooth.forms.harmonic_map import conductivity, quadrature_degree, residual

    from ufl_smooth import problem

    original = problem.SmoothingProblem.__init__

    def init(self, X, target, bcs, **kwargs):
        original(self, X, target, bcs, **kwargs)
        pc = self.solver.getKSP().getPC()
        if pc.getType() != "python" or self.T is None:
            return
        context = pc.getPythonContext()
        if not isinstance(context, HalfMetric):
            return
        mesh = X.function_space.mesh
        T = self.T
        G = T.T * T
        degree = quadrature_degree(mesh.basix_cell().name, mesh.geometry.cmaps[0].degree)
        import os

        power = float(os.environ.get("HALF_POWER", "0.5"))
        root = sqrt_metric(G)
        H = {0.5: root, 0.25: sqrt_metric(root), 0.75: root * sqrt_metric(root),
             1.0: G, 0.0: ufl.Identity(2), 0.125: sqrt_metric(sqrt_metric(root)),
             0.375: sqrt_metric(root) * sqrt_metric(sqrt_metric(root))}[power]
        F = residual(X, ufl.TestFunction(X.function_space), conductivity(H), degree)
        context.half_form = dolfinx.fem.form(ufl.derivative(F, X))
        context.bcs = bcs

    problem.SmoothingProblem.__init__ = init


H = {"pc_python_type": "pc_variants.HalfMetric"}
VARIANTS["half"] = H
VARIANTS["halflu"] = H | {"picard_pc_type": "lu", "picard_pc_factor_mat_solver_type": "mumps"}
VARIANTS["halfthr05"] = H | {"picard_pc_gamg_threshold": 0.05}
VARIANTS["halfthr02"] = H | {"picard_pc_gamg_threshold": 0.02}
VARIANTS["half2v"] = H | {"picard_ksp_type": "richardson", "picard_ksp_max_it": 2,
                         "picard_ksp_norm_type": "none"}
VARIANTS["halfsor4"] = H | {"picard_mg_levels_ksp_max_it": 4}


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import pc_variants  # the module PETSc imports the PC classes from (not __main__)

    pc_variants.install_half_metric()
    pc_variants.run(sys.argv[1], float(sys.argv[2]), sys.argv[3].split(","), VARIANTS)

