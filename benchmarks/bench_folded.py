"""Linear solves of the robust default on the folded swans and the degenerate L-shaped grid.

Run: ``python benchmarks/bench_folded.py [--corpus] [--quick] [--krylov] [--json FILE]``. For
the swans 21^2, 31^2, 41^2 (``gallery.swan``, folded TFI grids) and the corpus L-shaped TFI grid
(``l-tfi``: one cell with a 180-degree corner, det J = 0, so it counts as folded), it runs
``smooth(mesh)`` and prints the linear solves of every stage (the Jacobians or Hessians
assembled: Newton steps and the directions a line search rejected; until session 22 the
accepted steps only): untangle (and its number of barrier parameters eps), the paper's
method, the polish, the repair's polishes (their Newton steps), and their sum, which the
speed issue asks to be at most 15; and the quality reached (worst shape, smallest angle,
NSF against the input's). ``--corpus`` adds every single-type corpus mesh, clean, folded and
with a moved hole (``--quick``: the corpus's small sizes), so that a change in the stages is
seen on the quality too. ``--krylov`` solves the energy stages' Newton systems (untangling,
polish) by CG + GAMG at every size, as they are above ``untangle.KRYLOV_THRESHOLD``: the
corpus is small, and LU would otherwise leave the Krylov path out.

``--paper`` measures the paper's method instead, on the four cases: ``method="paper"`` as it
is (Picard steps untangle, Section 6), against the robust default's untangling (the same
``untangle`` settings) followed by the paper's method from the untangled mesh, with every
linear solve of both counted and the largest node distance between the two results (the
paper's solution is unique where it converges).
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import sys
import tempfile
import warnings

import numpy as np
import ufl_smooth
from mpi4py import MPI

from ufl_smooth import corpus, gallery
from ufl_smooth.coordinates import boundary_condition, coordinate_function
from ufl_smooth.harmonic import solve_harmonic
from ufl_smooth.io import read_mesh
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import SmoothnessFunctional, worst_shapes

LIMIT = 15
ROBUST_UNTANGLE = sys.modules["ufl_smooth.smooth"].ROBUST_UNTANGLE  # the robust default's
SINGLE_TYPE = [name for name in corpus.CASES if "mixed" not in name]


def _folder() -> str:
    return MPI.COMM_WORLD.bcast(tempfile.mkdtemp() if MPI.COMM_WORLD.rank == 0 else None)


def meshes():
    """(name, mesh) of the issue's cases."""
    for n in (21, 31, 41):
        yield f"swan {n}^2", gallery.swan(n)
    case = corpus.build("l-tfi", _folder())
    yield "L-shaped (l-tfi)", read_mesh(case.path).mesh


def corpus_meshes(quick: bool):
    """(name, mesh) of every single-type corpus mesh: clean, folded, moved holes."""
    folder = _folder()
    for name in SINGLE_TYPE:
        size = corpus.SMALL.get(name, {}) if quick else {}
        for record in corpus.build_pair(name, folder, **size):
            yield record.name, read_mesh(record.path).mesh
    for name, (base, _, _) in corpus.MOTIONS.items():
        size = corpus.SMALL.get(base, {}) if quick else {}
        yield name, read_mesh(corpus.build(name, folder, **size).path).mesh


def _percentile_shape(X, q: float) -> float:
    """The q-th percentile of the cells' shapes (beyond the worst: what a polish lifts)."""
    parts = X if isinstance(X, list) else [X]  # a mixed mesh's parts, one per cell type
    mine = [worst_shapes(part, mesh_orientation(part)) for part in parts]
    shapes = np.concatenate(sum(MPI.COMM_WORLD.allgather(mine), []))
    return float(np.percentile(shapes, q))


def measure(name: str, mesh) -> dict:
    """One robust run: linear solves per stage (Jacobians or Hessians assembled: a Newton
    direction the line search rejects costs a solve too; the repair counts its iterations)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = ufl_smooth.smooth(mesh)
    stages = {s["stage"]: s.get("linear_solves", s["iterations"]) for s in result.stages}
    if "paper" in stages:  # its iterations are its accepted steps; the record holds its
        stages["paper"] = result.linear_solves  # continuation's too (smooth._continued)
        stages.pop("paper continued", None)
    barrier = [s.get("solves", 0) for s in result.stages if s["stage"] == "untangle"]
    before, after = result.quality_before, result.quality_after
    return {"mesh": name, "converged": bool(result.converged),
            "cells": result.report()["cells"],
            "untangle_eps_solves": barrier[0] if barrier else 0,
            "inverted_before": result.inverted_cells_before,
            "inverted_after": result.inverted_cells_after,
            "worst_before": before["worst_shape"], "worst_after": after["worst_shape"],
            "min_angle_after": after["min_angle_deg"],
            "shape_p01_after": _percentile_shape(result.coordinates, 1.0),
            "nsf_ratio": after["nsf"] / before["nsf"] if before["nsf"] else None,
            "solves": stages, "total_solves": sum(stages.values()),
            "stage_worst": {s["stage"]: s["worst_shape"] for s in result.stages},
            "skipped": {s["stage"]: s["skipped"] for s in result.stages if "skipped" in s},
            "polish_exponents": {s["stage"]: s["exponents"] for s in result.stages
                                 if "exponents" in s},
            "time_s": result.wall_time_s}


def measure_paper(name: str, mesh) -> dict:
    """The paper's method alone against untangle-then-paper, from the same input."""
    runs = {}
    for route in ("paper", "untangle, paper"):
        X = coordinate_function(mesh)
        orientation, bcs = mesh_orientation(X), [boundary_condition(X)]
        nsf = SmoothnessFunctional(X).value()
        untangled = ROBUST_UNTANGLE(X, bcs, orientation) if route != "paper" else None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run = solve_harmonic(X, bcs, orientation)
        runs[route] = {
            "untangle": untangled.iterations if untangled else 0,
            "paper": run.linear_solves, "steps": "".join(s[0] for s in run.steps),
            "converged": bool(run.converged), "inverted_after": run.inverted_cells,
            "nsf_ratio": SmoothnessFunctional(X).value() / nsf,
            "x": X.x.array.copy()}  # the same mesh, so the same numbering
        runs[route]["total_solves"] = runs[route]["untangle"] + runs[route]["paper"]
    local = float(np.abs(runs["paper"].pop("x") - runs["untangle, paper"].pop("x")).max())
    distance = MPI.COMM_WORLD.allreduce(local, op=MPI.MAX)
    return {"mesh": name, "routes": runs, "max_node_distance": distance}


def main_paper(json_path) -> None:
    """``--paper``: the four cases, both routes."""
    rows = []
    for name, mesh in meshes():
        row = measure_paper(name, mesh)
        rows.append(row)
        if MPI.COMM_WORLD.rank == 0:
            parts = "; ".join(
                f"{route}: {r['untangle']} + {r['paper']} = {r['total_solves']} solves "
                f"({r['steps']}), converged {r['converged']}, NSF x {r['nsf_ratio']:.6f}"
                for route, r in row["routes"].items())
            print(f"{name:20s} {parts}; nodes differ by {row['max_node_distance']:.1e}",
                  flush=True)
    if json_path and MPI.COMM_WORLD.rank == 0:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(rows, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--corpus", action="store_true", help="the single-type corpus too")
    parser.add_argument("--quick", action="store_true", help="the corpus's small sizes")
    parser.add_argument("--paper", action="store_true",
                        help="the paper's method alone against untangle-then-paper")
    parser.add_argument("--krylov", action="store_true",
                        help="the energy stages' Newton systems by CG + GAMG at every size")
    args = parser.parse_args()
    if args.krylov:  # the energies' LU-or-Krylov threshold; the paper's stage keeps its own
        sys.modules["ufl_smooth.untangle"].KRYLOV_THRESHOLD = 0
    if args.paper:
        main_paper(args.json)
        return
    rows = []
    cases = list(meshes())
    for name, mesh in cases + (list(corpus_meshes(args.quick)) if args.corpus else []):
        row = measure(name, mesh)
        rows.append(row)
        if MPI.COMM_WORLD.rank == 0:
            parts = ", ".join(f"{k} {v}" for k, v in row["solves"].items())
            parts += f" (untangle: {row['untangle_eps_solves']} values of eps)"
            mark = "<=" if row["total_solves"] <= LIMIT else ">"
            print(f"{name:30s} {row['converged']!s:5s} inverted {row['inverted_before']:3d} -> "
                  f"{row['inverted_after']}  worst {row['worst_before']:.4f} -> "
                  f"{row['worst_after']:.4f} (1%: {row['shape_p01_after']:.4f}), angle "
                  f"{row['min_angle_after']:.2f}, NSF x "
                  f"{row['nsf_ratio']:.4f}; solves: {parts}; total {row['total_solves']} "
                  f"({mark} {LIMIT})  {row['time_s']:.2f} s", flush=True)
            for stage, exponents in row["polish_exponents"].items():
                print(f"    {stage}: " + ", ".join(
                    f"p {e['p']:g} {e['iterations']} steps"
                    + (f" worst {e['worst']:.4f}" if "worst" in e else "")
                    for e in exponents), flush=True)
    if args.json and MPI.COMM_WORLD.rank == 0:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
