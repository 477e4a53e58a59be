"""The polish's CG + GAMG options side by side, from the same start, in one process.

Run: ``python benchmarks/bench_polish_solver.py dome --cells 3e5 [--variants
plain:pc_gamg_agg_nsmooths=0 sa:pc_gamg_agg_nsmooths=1] [--repeat 2] [--json FILE]``.

For each family (``benchmarks/families.py``) it runs the paper's method once (a family whose
paper result folds, the plate with two holes, is skipped), then the robust
default's polish (``smooth.ROBUST_POLISH`` with ``POLISH_P`` and ``POLISH_RTOL``) from that
result with ``untangle.KRYLOV_OPTIONS`` as it is (``base``) and with each variant's options
added (``label:key=value,key=value``; level options, ``mg_levels_*``, go where GAMG reads
them, ``untangle.POLISH_KRYLOV_OPTIONS``), the runs interleaved ``--repeat`` times. Prints and
stores each polish's time, Newton steps per exponent, PC applications (``CG``: one per CG
iteration and one per solve), worst cell and NSF.

``base`` is the default, which smooths the aggregates' prolongator above
``untangle.SMOOTHED_AGGREGATION_FROM`` unknowns; ``polish_solver_{1e5,3e5}.json`` were made
before that rule, when ``base`` was plain aggregation at every size (the ``sa`` rows: smoothed).
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import sys
import time

import ufl_smooth
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.coordinates import boundary_condition
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import SmoothnessFunctional, worst_shapes

sys.path.insert(0, str(pathlib.Path(__file__).parent))

UNTANGLE = sys.modules["ufl_smooth.untangle"]
SMOOTH = sys.modules["ufl_smooth.smooth"]


def parse_variant(spec: str) -> tuple[str, dict]:
    """(label, options) of ``label:key=value,key=value``."""
    label, _, pairs = spec.partition(":")
    return label, dict(pair.split("=", 1) for pair in pairs.split(",") if pair)


class PCApplications:
    """The preconditioner's applications while installed (one per CG iteration and one per
    solve) and the seconds of its set-ups, of its applications and of the Hessians' assembly:
    PETSc's log, in a log stage of its own."""

    def __enter__(self):
        self._stage = PETSc.Log.Stage(f"polish-{time.perf_counter_ns()}")
        self._stage.push()
        return self

    def __exit__(self, *exc):
        self._stage.pop()
        info = {name: PETSc.Log.Event(name).getPerfInfo(self._stage)
                for name in ("PCApply", "PCSetUp", "SNESJacobianEval")}
        self.applies = info["PCApply"]["count"]
        self.seconds = {name: event["time"] for name, event in info.items()}


def polish(X, start, options: dict) -> dict:
    """The robust polish of X from ``start`` with ``options`` added: its figures."""
    levels = {k: v for k, v in options.items() if k.startswith("mg_levels_")}
    saved = dict(UNTANGLE.KRYLOV_OPTIONS), dict(UNTANGLE.POLISH_KRYLOV_OPTIONS)
    threshold = UNTANGLE.SMOOTHED_AGGREGATION_FROM
    try:
        UNTANGLE.KRYLOV_OPTIONS.update({k: v for k, v in options.items() if k not in levels})
        UNTANGLE.POLISH_KRYLOV_OPTIONS.update(levels)
        if "pc_gamg_agg_nsmooths" in options:  # the variant's, not the size rule's
            UNTANGLE.SMOOTHED_AGGREGATION_FROM = float("inf")
        X.x.array[:] = start
        orientation = mesh_orientation(X)
        with PCApplications() as count:
            clock = time.perf_counter()
            record = SMOOTH.ROBUST_POLISH(X, [boundary_condition(X)], orientation,
                                          p=SMOOTH.POLISH_P, rtol=SMOOTH.POLISH_RTOL)
            elapsed = time.perf_counter() - clock
    finally:
        UNTANGLE.SMOOTHED_AGGREGATION_FROM = threshold
        for target, values in zip((UNTANGLE.KRYLOV_OPTIONS, UNTANGLE.POLISH_KRYLOV_OPTIONS),
                                  saved, strict=True):
            target.clear()
            target.update(values)
    shapes = worst_shapes(X, orientation)
    worst = X.function_space.mesh.comm.allreduce(float(shapes.min(initial=2.0)), op=MPI.MIN)
    return {"time_s": elapsed, "newton_steps": record.iterations,
            "exponents": record.exponents, "pc_applies": count.applies,
            "pc_apply_s": count.seconds["PCApply"], "pc_setup_s": count.seconds["PCSetUp"],
            "hessian_s": count.seconds["SNESJacobianEval"],
            "worst_shape": worst, "nsf": SmoothnessFunctional(X).value()}


def main() -> None:
    """Parse the arguments, run, print, write the JSON."""
    from families import build

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("families", nargs="+")
    parser.add_argument("--cells", type=float, default=1e5)
    parser.add_argument("--variants", nargs="*",
                        default=["plain:pc_gamg_agg_nsmooths=0", "sa:pc_gamg_agg_nsmooths=1"])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    variants = dict([("base", {}), *map(parse_variant, args.variants)])
    PETSc.Log.begin()
    rows = []
    for family in args.families:
        ufl_smooth.smooth(build(family, 1e3))  # the forms compiled before the clock starts
        paper = ufl_smooth.smooth(build(family, args.cells), method="paper")
        if paper.inverted_cells_after:  # the polish needs a valid start
            if MPI.COMM_WORLD.rank == 0:
                print(f"{family:10s} skipped: the paper's result has "
                      f"{paper.inverted_cells_after} inverted cells", flush=True)
            continue
        X, start = paper.coordinates, paper.coordinates.x.array.copy()
        for repeat in range(args.repeat):
            for label, options in variants.items():
                row = {"family": family, "cells": args.cells, "variant": label,
                       "options": options, "repeat": repeat, "ranks": MPI.COMM_WORLD.size,
                       **polish(X, start, options)}
                rows.append(row)
                if MPI.COMM_WORLD.rank == 0:
                    steps = " ".join(f"p{e['p']:g}:{e['iterations']}" for e in row["exponents"])
                    print(f"{family:10s} {label:8s} {row['time_s']:7.2f} s  Newton "
                          f"{row['newton_steps']:3d} ({steps})  CG {row['pc_applies']:4d} "
                          f"({row['pc_apply_s']:.1f} s, set-up {row['pc_setup_s']:.1f} s, "
                          f"Hessian {row['hessian_s']:.1f} s)  "
                          f"worst {row['worst_shape']:.5f}  NSF {row['nsf']:.1f}", flush=True)
    if args.json and MPI.COMM_WORLD.rank == 0:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
