"""The preconditioner's inner solves: a Cholesky factorisation of K_s against one V-cycle.

Runs ``smooth(mesh, method="paper")`` on one grid family (``families.py``) in each variant, in
one process, beside the vector Poisson floor measured there before and after the variants:

- ``auto``: the default (``preconditioner.inner_defaults``: K_s factored on 2D meshes of
  degree 2, the stronger V-cycle on strongly anisotropic targets, one V-cycle elsewhere);
- ``v-cycle``: no factorisation (``INNER_DIRECT_MAX_NODES = 0``);
- ``factored``: K_s factored everywhere (on any target and degree, at any size);
- ``*-no-lu``: the same without the lagged LU of J (``DIRECT_MAX_UNKNOWNS = 0``), the regime
  above 250,000 unknowns.

Prints Newton steps, GMRES iterations per step, seconds, the ratio to the floor and peak
memory, and writes JSON (with the machine's load):

    python benchmarks/bench_inner_direct.py dome-q2 1e4 [--variants auto,v-cycle] [--out f]
"""

import argparse
import json
import os
import resource
import time

import mpi4py.MPI  # noqa: F401  (before dolfinx)
from bench_scaling import KrylovLog, poisson_floor
from families import build
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import preconditioner, problem

# name: INNER_DIRECT_MAX_NODES (None: the module's)
VARIANTS = {"auto": None, "v-cycle": 0, "factored": 10**12}
DEFAULTS = (preconditioner.INNER_DIRECT_MAX_NODES, preconditioner.DIRECT_MAX_UNKNOWNS,
            problem.inner_defaults)


def configure(name: str) -> None:
    """Set the module constants (and the problem's rule) for variant ``name``."""
    inner_max, direct_max, rule = DEFAULTS
    base = name.removesuffix("-no-lu")
    nodes = VARIANTS[base]
    preconditioner.INNER_DIRECT_MAX_NODES = inner_max if nodes is None else nodes
    preconditioner.DIRECT_MAX_UNKNOWNS = 0 if name.endswith("-no-lu") else direct_max
    # "factored": on any target, not only a strongly anisotropic one or degree 2
    problem.inner_defaults = ((lambda G, mesh: preconditioner.INNER_DIRECT)
                                   if base == "factored" else rule)


def run(family: str, cells: float, names: list[str]) -> dict:
    """One paper's-method run per variant on the same mesh, beside the floor."""
    mesh = build(family, cells)
    poisson_floor(mesh)  # compile
    floors, rows = [poisson_floor(mesh)], []
    for name in names:
        configure(name)
        start = time.perf_counter()
        with KrylovLog() as log:
            result = ufl_smooth.smooth(mesh, method="paper")
        seconds = MPI.COMM_WORLD.allreduce(time.perf_counter() - start, op=MPI.MAX)
        peak = MPI.COMM_WORLD.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                                        op=MPI.SUM) / 1024
        rows.append({"family": family, "cells": mesh.topology.index_map(2).size_global,
                     "degree": mesh.geometry.cmaps[0].degree, "variant": name,
                     "newton_steps": result.iterations, "converged": bool(result.converged),
                     "gmres": [i for s in log.solves for i in s["iterations"]],
                     "seconds": seconds, "phases_s": dict(result.timings),
                     "worst_after": float(result.quality_after["worst_shape"]),
                     "nsf_after": float(result.quality_after["nsf"]),
                     "peak_memory_mb_so_far": peak, "load": os.getloadavg()[0],
                     "ranks": MPI.COMM_WORLD.size})
        if MPI.COMM_WORLD.rank == 0:
            row = rows[-1]
            print(f"{family} {row['cells']} {name}: {row['newton_steps']} steps, converged "
                  f"{row['converged']}, GMRES {row['gmres']}, {seconds:.1f} s = "
                  f"{seconds / floors[0]:.1f}x the floor, worst {row['worst_after']:.6f}, "
                  f"peak {peak:.0f} MB so far, load {row['load']:.1f}", flush=True)
    configure("auto")
    floors.append(poisson_floor(mesh))
    for row in rows:
        row["ratio_to_floor"] = row["seconds"] / (sum(floors) / len(floors))
    if MPI.COMM_WORLD.rank == 0:
        print(f"{family}: floor {floors[0]:.2f} s before, {floors[1]:.2f} s after", flush=True)
    return {"floor_s": floors, "rows": rows}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("family")
    parser.add_argument("cells", type=float)
    parser.add_argument("--variants", default="auto,v-cycle")
    parser.add_argument("--out")
    args = parser.parse_args()
    record = run(args.family, args.cells, args.variants.split(","))
    if args.out and MPI.COMM_WORLD.rank == 0:
        with open(args.out, "w") as f:
            json.dump(record, f, indent=1)


if __name__ == "__main__":
    main()
