"""Time and memory against size, by phase, with a vector Poisson solve as the floor.

Run: ``python benchmarks/bench_scaling.py [--cells ...] [--max-n N] [--json FILE] [--mpi]
[--plot FILE] [--linear-solver auto lu krylov]``. Each (cell type, size, linear solver)
runs in a fresh process (``--one``), so its peak memory (maxrss) is its own; the floor runs
first, and the peak after it (mesh + Poisson) is reported too. A size n is an n x n-node
perturbed unit square: (n - 1)^2 quadrilaterals or twice as many triangles; ``engine`` is
the paper-sized engine grid, with the Laplace and gmsh baselines. Quadrilaterals use the
default ``neighbour`` target (nonlinear: Newton with the exact Jacobian; by default MUMPS
LU up to 20,000 unknowns, GMRES + PicardSquared above); triangles the default
``equilateral`` one (a linear problem: one CG + GAMG solve above 50,000 unknowns). The floor
is one vector Poisson solve (P1/Q1, CG + GAMG, rtol 1e-8) on the same mesh: assembly plus
solve.
"""

import argparse
import itertools
import json
import pathlib
import resource
import subprocess
import sys
import time

SIZES = {"quadrilateral": [33, 101, 201, 317, 448, 708, 1001], "triangle": [23, 71, 224, 501, 708],
         "engine": [40]}  # the engine: n nodes per block side, 22,560 nodes at n = 40


def poisson_floor(mesh) -> float:
    """Seconds for one vector Poisson problem on ``mesh`` (assembly + CG/GAMG solve)."""
    import dolfinx
    import dolfinx.fem.petsc
    import numpy as np
    import ufl

    start = time.perf_counter()
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 1, (2,)))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    mesh.topology.create_connectivity(1, 2)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    zero = dolfinx.fem.Function(V)
    bc = dolfinx.fem.dirichletbc(zero, dolfinx.fem.locate_dofs_topological(V, 1, facets))
    f = dolfinx.fem.Constant(mesh, np.array([1.0, 1.0]))
    problem = dolfinx.fem.petsc.LinearProblem(
        ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx, ufl.inner(f, v) * ufl.dx, bcs=[bc],
        petsc_options_prefix="floor_",
        petsc_options={"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": 1e-8},
    )
    problem.solve()
    from mpi4py import MPI

    return mesh.comm.allreduce(time.perf_counter() - start, op=MPI.MAX)


def one(cell: str, n: int, linear_solver: str = "auto") -> dict:
    """Smooth one perturbed square and measure it (run in its own process)."""
    from mpi4py import MPI

    import ufl_smooth
    from ufl_smooth import gallery

    mesh = gallery.engine(n) if cell == "engine" else gallery.perturbed_square(
        n, cell, amplitude=0.3)
    poisson_floor(mesh)  # the first call may compile the forms
    floor = poisson_floor(mesh)
    floor_memory = MPI.COMM_WORLD.allreduce(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, op=MPI.SUM)
    # The paper's method: the robust default's energy stages use LU (see the README).
    result = ufl_smooth.smooth(mesh, method="paper", linear_solver=linear_solver)
    baselines = engine_baselines(mesh) if cell == "engine" else {}
    memory = MPI.COMM_WORLD.allreduce(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, op=MPI.SUM)
    return {
        "cell": cell, "n": n, "ranks": MPI.COMM_WORLD.size,
        "cells": mesh.topology.index_map(2).size_global,
        "converged": result.converged, "iterations": result.iterations,
        "linear_solver": result.linear_solver, "time_s": result.wall_time_s,
        "phases_s": result.timings, "poisson_floor_s": floor,
        "ratio_to_floor": result.wall_time_s / floor, "peak_memory_mb": memory,
        "peak_memory_after_floor_mb": floor_memory, **baselines,
    }


def engine_baselines(mesh) -> dict:
    """Laplace smoothing (to its fixed point, and to a settled NSF) and gmsh's Laplace2D."""
    from ufl_smooth.gmsh_optimize import gmsh_optimize
    from ufl_smooth.laplace import laplace_smooth

    laplace = laplace_smooth(mesh)
    return {"laplace_fixed_point_s": laplace.wall_time_s,
            "laplace_settled_nsf_s": laplace.settled_time_s,
            "laplace_inverted_cells": laplace.inverted_cells,
            "gmsh_laplace2d_s": gmsh_optimize(mesh, "Laplace2D").optimize_time_s}


def run(cell: str, n: int, ranks: int = 1, linear_solver: str = "auto") -> dict:
    """``one`` in a fresh process (under mpiexec for ranks > 1)."""
    command = [sys.executable, __file__, "--one", cell, str(n), linear_solver]
    if ranks > 1:
        command = [str(pathlib.Path(sys.executable).parent / "mpiexec"), "-n", str(ranks),
                   *command]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--cells", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--max-n", type=int, default=10_000, help="skip larger sizes")
    parser.add_argument("--mpi", action="store_true", help="also 2 ranks on the largest size")
    parser.add_argument("--plot", type=pathlib.Path, help="time against size (PNG)")
    parser.add_argument("--linear-solver", nargs="+", default=["auto"],
                        choices=["auto", "lu", "krylov"], help="one row per choice")
    parser.add_argument("--one", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        from mpi4py import MPI

        record = one(args.one[0], int(args.one[1]), args.one[2])
        if MPI.COMM_WORLD.rank == 0:
            print(json.dumps(record))
        return
    rows = []
    print(f"{'cell':13s} {'ranks':>5s} {'cells':>9s} {'linear solver':>20s} {'its':>4s} "
          f"{'time[s]':>8s} "
          f"{'floor[s]':>8s} {'ratio':>6s} {'mem[MB]':>8s}  phases [s]")
    for cell in args.cells:
        sizes = [n for n in SIZES[cell] if n <= args.max_n]
        mpi = args.mpi and cell != "engine"
        runs = [(n, 1) for n in sizes] + ([(sizes[-1], 2)] if mpi else [])
        for (n, ranks), linear in itertools.product(runs, args.linear_solver):
            row = run(cell, n, ranks, linear)
            rows.append(row)
            phases = " ".join(f"{k}={v:.2f}" for k, v in row["phases_s"].items())
            print(f"{cell:13s} {ranks:5d} {row['cells']:9d} {row['linear_solver']:>20s} "
                  f"{row['iterations']:4d} "
                  f"{row['time_s']:8.2f} {row['poisson_floor_s']:8.2f} "
                  f"{row['ratio_to_floor']:6.1f} {row['peak_memory_mb']:8.0f}  {phases}",
                  flush=True)
            if cell == "engine":
                print(f"{'':13s} Laplace: fixed point {row['laplace_fixed_point_s']:.2f} s "
                      f"({row['laplace_inverted_cells']} inverted), NSF settled after "
                      f"{row['laplace_settled_nsf_s']:.2f} s; gmsh Laplace2D "
                      f"{row['gmsh_laplace2d_s']:.2f} s", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    if args.plot:
        plot(rows, args.plot)


def plot(rows: list[dict], path: pathlib.Path) -> None:
    """Log-log time against cells, smoothing and the Poisson floor, per cell type."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for cell, marker in [("quadrilateral", "s"), ("triangle", "^")]:
        serial = [r for r in rows if r["cell"] == cell and r["ranks"] == 1]
        if not serial:
            continue
        cells = [r["cells"] for r in serial]
        ax.loglog(cells, [r["time_s"] for r in serial], marker=marker, label=f"{cell}: smooth")
        ax.loglog(cells, [r["poisson_floor_s"] for r in serial], marker=marker, ls="--",
                  label=f"{cell}: vector Poisson (CG + GAMG)")
    ax.set_xlabel("cells")
    ax.set_ylabel("wall time [s]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
