"""Linear solvers on one Newton system of the smoother: which of them converge, how fast.

Run: ``python benchmarks/bench_linear.py [--n 201] [--json FILE]``. Assembles the exact
Jacobian J = dF/dX + (dF/dT) M and the Picard matrix K = dF/dX at a perturbed n x n-node
Q1 grid and solves J dx = F to rtol 1e-8 with each candidate: MUMPS LU (the default up to
20,000 unknowns), GMRES with GAMG or ILU(1), the paper's FGMRES + ASM/ILU(1), and GMRES
preconditioned by K (LU, GAMG) or by K^-1 K^-1 (PicardSquared, the default above 20,000
unknowns). Prints time, iterations, reason and the true relative residual.
"""

import argparse
import json
import pathlib
import time

from mpi4py import MPI  # noqa: F401  (before petsc4py and dolfinx)
from petsc4py import PETSc

from ufl_smooth import gallery
from ufl_smooth.coordinates import boundary_condition, coordinate_function
from ufl_smooth.options import options_scope
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.problem import SmoothingProblem
from ufl_smooth.target import build_target

KRYLOV = {"ksp_rtol": 1e-8, "ksp_gmres_restart": 100, "ksp_max_it": 500}
CANDIDATES = {  # name: (preconditioner built from J or K, options)
    "lu-mumps": ("J", {"ksp_type": "preonly", "pc_type": "lu",
                       "pc_factor_mat_solver_type": "mumps"}),
    "gmres-gamg": ("J", {"ksp_type": "gmres", "pc_type": "gamg", **KRYLOV}),
    "gmres-ilu1": ("J", {"ksp_type": "gmres", "pc_type": "ilu", "pc_factor_levels": 1,
                         **KRYLOV}),
    "fgmres-asm-ilu1": ("J", {"ksp_type": "fgmres", "pc_type": "asm", "sub_pc_type": "ilu",
                              "sub_pc_factor_levels": 1, **KRYLOV}),
    "gmres-picard-lu": ("K", {"ksp_type": "gmres", "pc_type": "lu",
                              "pc_factor_mat_solver_type": "mumps", **KRYLOV}),
    "gmres-picard-gamg": ("K", {"ksp_type": "gmres", "pc_type": "gamg", **KRYLOV}),
    "gmres-picard-squared": ("K", {"ksp_type": "gmres", "ksp_pc_side": "right", "pc_type": "python",
                                   "pc_python_type": "ufl_smooth.preconditioner.PicardSquared",
                                   **KRYLOV}),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=201)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    mesh = gallery.perturbed_square(args.n, "quadrilateral", amplitude=0.3)
    X = coordinate_function(mesh)
    bc = boundary_condition(X)
    target = build_target(X, "neighbour", "continuous", orientation=mesh_orientation(X))
    problem = SmoothingProblem(X, target, [bc], petsc_options_prefix="bench_linear_")
    F = X.x.petsc_vec.duplicate()
    problem.solver.computeFunction(X.x.petsc_vec, F)
    problem.solver.computeJacobian(X.x.petsc_vec, problem.A)
    J, K = problem.A, problem.K
    rows = []
    print(f"{mesh.topology.index_map(2).size_global} cells, {F.getSize()} unknowns; "
          f"nonzeros per row: J {J.getInfo()['nz_used'] / J.getSize()[0]:.1f}, "
          f"K {K.getInfo()['nz_used'] / K.getSize()[0]:.1f}")
    for name, (which, options) in CANDIDATES.items():
        ksp = PETSc.KSP().create(mesh.comm)
        prefix = f"bench_{name.replace('-', '_')}_"
        ksp.setOptionsPrefix(prefix)
        ksp.setOperators(J, J if which == "J" else K)
        dx, check = F.duplicate(), F.duplicate()
        with options_scope(prefix, options):
            ksp.setFromOptions()
            start = time.perf_counter()
            ksp.solve(F, dx)
            elapsed = time.perf_counter() - start
        J.mult(dx, check)
        check.axpy(-1.0, F)
        row = {"solver": name, "time_s": elapsed, "iterations": ksp.getIterationNumber(),
               "reason": ksp.getConvergedReason(), "relative_residual": check.norm() / F.norm()}
        rows.append(row)
        print(f"{name:18s} {elapsed:8.2f} s {row['iterations']:5d} its  reason "
              f"{row['reason']:3d}  |J dx - F|/|F| {row['relative_residual']:.1e}", flush=True)
        ksp.destroy()
    problem.destroy()
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
