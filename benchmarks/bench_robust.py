"""The robust default against the paper's method on perturbed squares, stage by stage.

Run: ``python benchmarks/bench_robust.py [--sizes 51 101 201] [--cells quadrilateral triangle]
[--amplitudes 0.2 0.35] [--json FILE] [--no-floor]``. For each n x n-node perturbed unit
square (``gallery.perturbed_square``; amplitude 0.2 of the spacing keeps it valid, 0.35 folds
it) it times ``smooth(mesh, method="paper")`` and ``smooth(mesh)`` (robust), with the robust
run's stages (``result.stages``: time and Newton iterations of untangle, the paper's method
and the polish), the worst shape before and after, and one vector Poisson solve (CG + GAMG,
``bench_scaling.poisson_floor``) on the same mesh as the floor. Every case runs in this one
process, after a warm-up on a small mesh of the same kind (forms compiled once).
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import sys
import time
import warnings

import ufl_smooth
from mpi4py import MPI

from ufl_smooth import gallery

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from bench_scaling import poisson_floor  # noqa: E402

STAGE_NAMES = {"untangle": "untangle", "paper": "paper",
               "polish from the result": "polish", "polish from the input": "polish2",
               "back off towards the input": "backoff"}


def measure(cell: str, n: int, amplitude: float, floor: bool) -> dict:
    """One mesh: the paper's method, the robust default, and the floor."""
    mesh = gallery.perturbed_square(n, cell, amplitude=amplitude)
    row = {"cell": cell, "n": n, "amplitude": amplitude, "ranks": MPI.COMM_WORLD.size,
           "cells": mesh.topology.index_map(2).size_global}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = time.perf_counter()
        paper = ufl_smooth.smooth(mesh, method="paper")
        row["paper_s"] = MPI.COMM_WORLD.allreduce(time.perf_counter() - start, op=MPI.MAX)
        row["paper_its"] = paper.iterations
        row["paper_converged"] = bool(paper.converged)
        row["paper_worst_after"] = paper.quality_after["worst_shape"]
        start = time.perf_counter()
        robust = ufl_smooth.smooth(mesh)
        row["robust_s"] = MPI.COMM_WORLD.allreduce(time.perf_counter() - start, op=MPI.MAX)
    row["robust_converged"] = bool(robust.converged)
    row["worst_before"] = robust.quality_before["worst_shape"]
    row["worst_after"] = robust.quality_after["worst_shape"]
    row["inverted_before"] = robust.inverted_cells_before
    row["inverted_after"] = robust.inverted_cells_after
    row["stages"] = [{"stage": s["stage"], "time_s": s["time_s"], "iterations": s["iterations"]}
                     for s in robust.stages]
    row["floor_s"] = poisson_floor(mesh) if floor else float("nan")
    return row


def stage_text(row: dict) -> str:
    """``name=time(iterations)`` per robust stage."""
    return " ".join(f"{STAGE_NAMES.get(s['stage'], s['stage'])}={s['time_s']:.2f}"
                    f"({s['iterations']})" for s in row["stages"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[51, 101, 201])
    parser.add_argument("--cells", nargs="+", default=["quadrilateral", "triangle"],
                        choices=["quadrilateral", "triangle"])
    parser.add_argument("--amplitudes", type=float, nargs="+", default=[0.2, 0.35])
    parser.add_argument("--no-floor", action="store_true", help="skip the Poisson floor")
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    root = MPI.COMM_WORLD.rank == 0
    for cell in args.cells:  # warm-up: compile every form of both methods
        for amplitude in args.amplitudes:
            measure(cell, 11, amplitude, floor=not args.no_floor)
    header = (f"{'cell':5s} {'n':>4s} {'amp':>5s} {'cells':>7s} {'floor':>6s} {'paper':>6s} "
              f"{'its':>3s} {'robust':>7s} {'ratio':>5s} {'worst before':>12s} "
              f"{'paper':>6s} {'robust':>6s}  stages s(Newton its)")
    if root:
        print(header, flush=True)
    rows = []
    for cell in args.cells:
        for n in args.sizes:
            for amplitude in args.amplitudes:
                row = measure(cell, n, amplitude, floor=not args.no_floor)
                rows.append(row)
                if root:
                    name = "Q1" if cell == "quadrilateral" else "P1"
                    print(f"{name:5s} {n:4d} {amplitude:5.2f} {row['cells']:7d} "
                          f"{row['floor_s']:6.2f} {row['paper_s']:6.2f} {row['paper_its']:3d} "
                          f"{row['robust_s']:7.2f} {row['robust_s'] / row['paper_s']:5.1f} "
                          f"{row['worst_before']:12.4f} {row['paper_worst_after']:6.3f} "
                          f"{row['worst_after']:6.3f}  {stage_text(row)}"
                          f"{'' if row['robust_converged'] else '  NOT CONVERGED'}",
                          flush=True)
    if args.json and root:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
