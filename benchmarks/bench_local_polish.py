"""The robust default with the global polish against the local one, in one process.

Run: ``python benchmarks/bench_local_polish.py [--corpus [--quick]] [--family NAME ...]
[--family-cells N ...] [--rule FRACTION RINGS ...] [--json FILE]``. For each mesh it runs
``smooth(mesh)`` with ``polish="global"`` and ``polish="local"`` (``ufl_smooth.local_polish``;
with ``--rule``, once per region rule: ``POOR_FRACTION``, ``RINGS``, the region's size not
capped) and prints the
time (and its ratio to one vector Poisson solve on the mesh, for the families), the
polish's Newton steps and region, the worst cell, the minimum angle and the NSF ratio.
Corpus meshes: the single-type corpus of ``bench_folded.py --corpus``.
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import sys
import warnings

import ufl_smooth
from mpi4py import MPI

from ufl_smooth import local_polish

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from bench_folded import corpus_meshes  # noqa: E402
from bench_scaling import poisson_floor  # noqa: E402
from families import build  # noqa: E402

POLISHES = ("global", "local")


def measure(mesh, polish: str) -> dict:
    """One robust run: time, the polish stage's steps, time and region, the figures after."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = ufl_smooth.smooth(mesh, polish=polish)
    stages = [s for s in result.stages if s["stage"].startswith("polish")]
    before, after = result.quality_before, result.quality_after
    return {"converged": bool(result.converged), "time_s": result.wall_time_s,
            "polish_iterations": sum(s["iterations"] for s in stages),
            "polish_s": sum(s["time_s"] for s in stages),
            "region_cells": [s.get("region_cells") for s in stages],
            "undone": [s.get("undone") for s in stages],
            "stages": [s["stage"] for s in result.stages],
            "worst_before": before["worst_shape"], "worst_after": after["worst_shape"],
            "min_angle_after": after["min_angle_deg"],
            "nsf_ratio": after["nsf"] / before["nsf"] if before["nsf"] else None}


def line(name: str, cells: int, polish: str, row: dict, floor: float | None) -> str:
    ratio = f" ({row['time_s'] / floor:.1f}x floor)" if floor else ""
    return (f"{name:28s} {cells:8d} {polish:14s} {row['time_s']:8.2f} s{ratio}, polish "
            f"{row['polish_iterations']:3d} steps {row['polish_s']:7.2f} s region "
            f"{row['region_cells']}, worst {row['worst_before']:.4f} -> {row['worst_after']:.4f}"
            f", min angle {row['min_angle_after']:.2f}, NSF ratio {row['nsf_ratio']:.4f}"
            f"{'' if row['converged'] else ' NOT CONVERGED'}")


def compare(name: str, mesh, floor: float | None = None, rules: list | None = None) -> dict:
    cells = mesh.topology.index_map(mesh.topology.dim).size_global
    row = {"mesh": name, "cells": cells, "floor_s": floor}
    runs = [("global", None)] + [("local", rule) for rule in rules or [None]]
    for polish, rule in runs:
        key = polish if rule is None else f"local {rule[0]:g} {int(rule[1])}"
        if rule is not None:
            local_polish.POOR_FRACTION, local_polish.RINGS = rule[0], int(rule[1])
            local_polish.MOST_OF_THE_MESH = 1.0
        row[key] = measure(mesh, polish)
        if MPI.COMM_WORLD.rank == 0:
            print(line(name, cells, key, row[key], floor), flush=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpus", action="store_true")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--family", nargs="*", default=[])
    parser.add_argument("--family-cells", nargs="*", type=float, default=[1e4])
    parser.add_argument("--rule", nargs=2, type=float, action="append")
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    rows = []
    for family in args.family:
        for cells in args.family_cells:
            mesh = build(family, cells)
            mesh = getattr(mesh, "mesh", mesh)
            rows.append(compare(f"{family} {cells:g}", mesh, poisson_floor(mesh), args.rule))
            write(rows, args.json)
    if args.corpus:
        for name, mesh in corpus_meshes(args.quick):
            if hasattr(mesh, "topology"):  # a mixed mesh keeps the global polish
                rows.append(compare(name, mesh))
                write(rows, args.json)


def write(rows: list, path: pathlib.Path | None) -> None:
    """The rows so far (a long run that is stopped keeps them)."""
    if path and MPI.COMM_WORLD.rank == 0:
        path.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
