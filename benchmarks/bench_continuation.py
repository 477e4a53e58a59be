"""The polish's continuation: ``untangle.CONTINUATION_RTOL`` values, the secant predictor
(``untangle.SECANT_STEPS``) and the paper's stage stopped as its start
(``smooth.PAPER_START_RTOL``) side by side, in one process.

Run: ``python benchmarks/bench_continuation.py dome engine mixed [--cells 1e5]
[--values 1e-3 3e-2 1e-1] [--secant on off] [--paper-start on off] [--repeat 2]
[--json FILE]``.

For each family (``benchmarks/families.py``) it builds the mesh once and runs the robust
default, ``smooth(mesh)``, with each value and predictor setting in turn (the order kept, the
runs interleaved ``--repeat`` times: the machine is shared, compare within one run). A value at
or below ``smooth.POLISH_RTOL`` (1e-3) is the rule before session 16: every stage to the
polish's own tolerance. Prints and stores each run's time, worst cell, smallest angle, NSF and
every stage's Newton steps (the polish's per exponent).

The corpus's view of the same change is ``bench_folded.py --corpus --quick`` with the value set
(DECISIONS.md "The continuation's early stages stop sooner", "A secant predictor between the
continuation's stages", "The paper's stage as the polish's start").
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import itertools
import json
import pathlib
import sys
import time

import ufl_smooth
from mpi4py import MPI

sys.path.insert(0, str(pathlib.Path(__file__).parent))

UNTANGLE = sys.modules["ufl_smooth.untangle"]
SMOOTH = sys.modules["ufl_smooth.smooth"]


def one_run(mesh, value: float, secant: bool, paper_start: bool) -> dict:
    """``smooth(mesh)`` with the early stages stopped at ``value``, the secant predictor and
    the paper's early stop on or off: its figures and stages."""
    saved = UNTANGLE.CONTINUATION_RTOL, UNTANGLE.SECANT_STEPS, SMOOTH.PAPER_START_RTOL
    UNTANGLE.CONTINUATION_RTOL = value
    UNTANGLE.SECANT_STEPS = saved[1] if secant else ()
    SMOOTH.PAPER_START_RTOL = saved[2] if paper_start else 0.0
    try:
        start = time.perf_counter()
        result = ufl_smooth.smooth(mesh)
        elapsed = time.perf_counter() - start
    finally:
        UNTANGLE.CONTINUATION_RTOL, UNTANGLE.SECANT_STEPS, SMOOTH.PAPER_START_RTOL = saved
    stages = [{"stage": s["stage"], "time_s": s["time_s"], "iterations": s["iterations"],
               "exponents": [{"p": e["p"], "iterations": e["iterations"]}
                             for e in s.get("exponents", [])]} for s in result.stages]
    return {"value": value, "secant": secant, "paper_start": paper_start,
            "converged": result.converged, "time_s": elapsed,
            "newton_steps": sum(s["iterations"] for s in stages), "stages": stages,
            **{key: result.quality_after[key]
               for key in ("worst_shape", "min_angle_deg", "nsf", "inverted_cells")}}


def line(family: str, row: dict) -> str:
    """One printed row."""
    polish = " ".join(f"p{e['p']:g}:{e['iterations']}" for s in row["stages"]
                      for e in s["exponents"])
    paper = [f"{s['iterations']} in {s['time_s']:.2f} s" for s in row["stages"]
             if s["stage"].startswith("paper")]
    return (f"{family:10s} {row['value']:8.0e} {'secant' if row['secant'] else 'plain':6s}"
            f" {'start' if row['paper_start'] else 'full':5s}"
            f" {row['time_s']:7.2f} s  conv {row['converged']!s:5s}"
            f"  Newton {row['newton_steps']:3d} (paper {', '.join(paper) or '-'}; {polish})"
            f"  worst {row['worst_shape']:.5f}"
            f"  angle {row['min_angle_deg']:.3f}  NSF {row['nsf']:.1f}")


def main() -> None:
    """Parse the arguments, run, print, write the JSON."""
    from families import build

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("families", nargs="+")
    parser.add_argument("--cells", type=float, default=1e5)
    parser.add_argument("--values", type=float, nargs="+", default=[1e-3, 3e-2, 1e-1])
    parser.add_argument("--secant", choices=("on", "off"), nargs="+", default=["on"])
    parser.add_argument("--paper-start", choices=("on", "off"), nargs="+", default=["on"])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    rows = []
    for family in args.families:
        ufl_smooth.smooth(build(family, 1e3))  # the forms compiled before the clock starts
        mesh = build(family, args.cells)
        for repeat in range(args.repeat):
            for value in args.values:
                for secant, start in itertools.product(args.secant, args.paper_start):
                    row = {"family": family, "cells": args.cells, "repeat": repeat,
                           "ranks": MPI.COMM_WORLD.size,
                           **one_run(mesh, value, secant == "on", start == "on")}
                    rows.append(row)
                    if MPI.COMM_WORLD.rank == 0:
                        print(line(family, row), flush=True)
    if args.json and MPI.COMM_WORLD.rank == 0:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
