"""The Newton steps' Picard solves: the lagged LU of J against the metric's fourth root.

Runs ``smooth(mesh, method="paper")`` on one grid family in several variants, in one process,
beside the Poisson floor measured in the same process (before and after the variants):

- ``auto``: the default: the root metric from the first Newton step where the target's
  conductivity is anisotropic (``preconditioner.anisotropic_metric``), else as ``lu``;
- ``lu``: after the first slow Newton solve the PC switches to the lagged LU of J if J has
  at most ``preconditioner.DIRECT_MAX_UNKNOWNS`` rows, else to the root metric (the default
  before the anisotropy rule);
- ``root-lu``: the root metric from the first Newton step, then LU after a slow solve;
- ``switch``: the root metric after the first slow Newton solve, never LU
  (``DIRECT_MAX_UNKNOWNS = 0``, so J is not stored either);
- ``root``: the root metric from the first Newton step (option ``pc_picard_root_metric``),
  never LU;
- ``metric``: K^-1 D K^-1 throughout, never LU (``METRIC_ROOTS = 0``).

A variant may carry its own PETSc options, ``label=variant:key=value,key=value``, e.g. the
inner V-cycle of session 10 against the one before (DECISIONS.md "Newton-Krylov above the LU
limit"): ``--variants new=root: old=root:picard_pc_gamg_aggressive_coarsening=1,\
picard_mg_levels_ksp_max_it=2``.

Prints Newton steps, GMRES iterations per step, seconds and the ratio to the floor, and
writes JSON.

    python benchmarks/bench_root_metric.py boundary-layer 1e4 [--variants lu,root] [--out f]
"""

import argparse
import json
import os
import time

import mpi4py.MPI  # noqa: F401  (before dolfinx)
from bench_scaling import KrylovLog, poisson_floor
from families import build
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import preconditioner

# name: (PETSc options, METRIC_ROOTS, DIRECT_MAX_UNKNOWNS (None: the module's default))
OFF, ON = {"pc_picard_root_metric": False}, {"pc_picard_root_metric": True}
VARIANTS = {"auto": ({}, 2, None), "lu": (OFF, 2, None), "metric": (OFF, 0, 0),
            "switch": (OFF, 2, 0), "root": (ON, 2, 0), "root-lu": (ON, 2, None)}


def parse_variant(spec: str) -> tuple[str, str, dict]:
    """(label, variant, its own PETSc options) of ``variant`` or ``label=variant:k=v,k=v``."""
    if "=" not in spec.split(":", 1)[0]:
        return spec, spec, {}
    label, rest = spec.split("=", 1)
    name, _, pairs = rest.partition(":")
    return label, name, dict(pair.split("=", 1) for pair in pairs.split(",") if pair)


def run(family: str, cells: float, names: list[str], extra: dict | None = None,
        repeat: int = 1) -> dict:
    """One smoothing run per variant (``repeat`` times, interleaved) on the same mesh."""
    default_direct = preconditioner.DIRECT_MAX_UNKNOWNS
    mesh = build(family, cells)
    poisson_floor(mesh)  # compile
    floors = [poisson_floor(mesh)]
    rows = []
    for _ in range(repeat):
        for label, name, own in map(parse_variant, names):
            options, roots, direct = VARIANTS[name]
            options = options | (extra or {}) | own
            preconditioner.METRIC_ROOTS = roots
            preconditioner.DIRECT_MAX_UNKNOWNS = default_direct if direct is None else direct
            start = time.perf_counter()
            with KrylovLog() as log:
                result = ufl_smooth.smooth(mesh, method="paper", petsc_options=options)
            seconds = MPI.COMM_WORLD.allreduce(time.perf_counter() - start, op=MPI.MAX)
            rows.append({"family": family, "cells": mesh.topology.index_map(2).size_global,
                         "variant": name, "label": label,
                         "newton_steps": result.iterations,
                         "converged": bool(result.converged),
                         "gmres": [i for s in log.solves for i in s["iterations"]],
                         "seconds": seconds, "phases_s": result.timings,
                         "residual_history": result.residual_history,
                         "worst_after": result.quality_after["worst_shape"],
                         "options": options, "ranks": MPI.COMM_WORLD.size,
                         "loadavg": os.getloadavg()})
            if MPI.COMM_WORLD.rank == 0:
                row = rows[-1]
                print(f"{family} {row['cells']} {label}: {row['newton_steps']} steps, "
                      f"converged {row['converged']}, GMRES {row['gmres']} "
                      f"(total {sum(row['gmres'])}), {row['seconds']:.1f} s "
                      f"= {row['seconds'] / floors[0]:.1f}x the floor "
                      f"(linear {row['phases_s']['linear_solve']:.1f} s)", flush=True)
    preconditioner.DIRECT_MAX_UNKNOWNS, preconditioner.METRIC_ROOTS = default_direct, 2
    floors.append(poisson_floor(mesh))
    floor = sum(floors) / len(floors)
    for row in rows:
        row["ratio_to_floor"] = row["seconds"] / floor
    if MPI.COMM_WORLD.rank == 0:
        print(f"{family}: floor {floors[0]:.2f} s before, {floors[1]:.2f} s after", flush=True)
    return {"floor_s": floors, "rows": rows}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("family")
    parser.add_argument("cells", type=float)
    parser.add_argument("--variants", nargs="+", default=["lu,switch,root"],
                        help="comma-separated names, or label=variant:key=value,... items")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--options", nargs="*", default=[], help="PETSc key=value pairs")
    parser.add_argument("--out")
    args = parser.parse_args()
    extra = dict(pair.split("=", 1) for pair in args.options)
    names = [name for item in args.variants
             for name in (item.split(",") if "=" not in item else [item])]
    record = run(args.family, args.cells, names, extra, args.repeat)
    if args.out and MPI.COMM_WORLD.rank == 0:
        with open(args.out, "w") as f:
            json.dump(record, f, indent=1)


if __name__ == "__main__":
    main()
