"""The Newton steps' Picard solves with the metric G or its fourth root, above the LU limit.

Runs ``smooth(mesh, method="paper")`` on one grid family with the PC's switch to LU disabled
(``preconditioner.DIRECT_MAX_UNKNOWNS = 0``: the regime above 250,000 unknowns) in three
variants, in one process: ``metric`` (K^-1 D K^-1 throughout, ``METRIC_ROOTS = 0``),
``switch`` (the default: the root metric after the first slow Newton solve) and ``root``
(the root metric from the first Newton step, option ``pc_picard_root_metric``). Prints
Newton steps, GMRES iterations per step and seconds, and writes JSON.

    python benchmarks/bench_root_metric.py boundary-layer 1e4 [--out results.json]
"""

import argparse
import json
import time

import mpi4py.MPI  # noqa: F401  (before dolfinx)
from bench_scaling import KrylovLog
from families import build
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import preconditioner

VARIANTS = {"metric": ({}, 0), "switch": ({}, 2), "root": ({"pc_picard_root_metric": True}, 2)}


def run(family: str, cells: float, names: list[str], extra: dict | None = None) -> list[dict]:
    """One smoothing run per variant on the same mesh."""
    preconditioner.DIRECT_MAX_UNKNOWNS = 0
    mesh = build(family, cells)
    rows = []
    for name in names:
        options, roots = VARIANTS[name]
        options = options | (extra or {})
        preconditioner.METRIC_ROOTS = roots
        start = time.perf_counter()
        with KrylovLog() as log:
            result = ufl_smooth.smooth(mesh, method="paper", petsc_options=options)
        rows.append({"family": family, "cells": mesh.topology.index_map(2).size_global,
                     "variant": name, "newton_steps": result.iterations,
                     "converged": bool(result.converged),
                     "gmres": [i for s in log.solves for i in s["iterations"]],
                     "seconds": time.perf_counter() - start,
                     "linear_solve_seconds": result.timings["linear_solve"],
                     "options": options, "ranks": MPI.COMM_WORLD.size})
        if MPI.COMM_WORLD.rank == 0:
            row = rows[-1]
            print(f"{family} {row['cells']} {name}: {row['newton_steps']} steps, "
                  f"converged {row['converged']}, GMRES {row['gmres']} "
                  f"(total {sum(row['gmres'])}), {row['seconds']:.1f} s "
                  f"(linear {row['linear_solve_seconds']:.1f} s)", flush=True)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("family")
    parser.add_argument("cells", type=float)
    parser.add_argument("--variants", default="metric,switch,root")
    parser.add_argument("--options", nargs="*", default=[], help="PETSc key=value pairs")
    parser.add_argument("--out")
    args = parser.parse_args()
    extra = dict(pair.split("=", 1) for pair in args.options)
    rows = run(args.family, args.cells, args.variants.split(","), extra)
    if args.out and MPI.COMM_WORLD.rank == 0:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
