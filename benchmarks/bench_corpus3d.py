"""The contract on the 3D gmsh corpus (``ufl_smooth.corpus3d``): ours (the robust default).

Run: ``python benchmarks/bench_corpus3d.py [--small] [--json FILE]`` (also under mpiexec).
Each case, clean and folded, is smoothed with the default settings; printed and written per
mesh: cells, inverted cells before and after (det J at nodes and quadrature points), worst
shape (mean ratio of tetrahedra, min corner scaled Jacobian of hexahedra) and min dihedral
angle before and after, NSF after / before, the largest boundary node motion, the time,
whether the contract held, and each stage's time. ``--small`` takes the tests' sizes.
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import tempfile
import time
import warnings

import ufl_smooth
import numpy as np
from mpi4py import MPI

from ufl_smooth import corpus3d
from ufl_smooth.coordinates import boundary_dofs, coordinate_function
from ufl_smooth.io import read_msh


STAGE_KEYS = ("stage", "time_s", "iterations", "nsf", "worst_shape", "min_angle_deg",
              "nodes_put_back", "step", "undone", "kept")


def _stage(stage: dict) -> dict:
    """A stage's time, Newton steps and figures after it (JSON-ready)."""
    return {key: (value if isinstance(value, str) else float(value))
            for key, value in stage.items() if key in STAGE_KEYS}


def run(record) -> dict:
    """Smooth one corpus mesh with the default settings; its figures (collective)."""
    mesh = read_msh(record.path).mesh
    X = coordinate_function(mesh)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        result = ufl_smooth.smooth(mesh)
    seconds = MPI.COMM_WORLD.allreduce(time.perf_counter() - start, op=MPI.MAX)
    dofs = boundary_dofs(X)
    moved = np.abs(result.coordinates.x.array[dofs] - X.x.array[dofs]).max(initial=0.0)
    before, after = result.quality_before, result.quality_after
    return {
        "name": record.name, "cells": record.cells, "order": record.order,
        "inverted_before": before["inverted_cells"], "inverted_after": after["inverted_cells"],
        "worst_before": before["worst_shape"], "worst_after": after["worst_shape"],
        "angle_before": before["min_angle_deg"], "angle_after": after["min_angle_deg"],
        "nsf_ratio": after["nsf"] / before["nsf"], "converged": bool(result.converged),
        "shortfalls": list(result.shortfalls), "time_s": seconds,
        "boundary_moved": MPI.COMM_WORLD.allreduce(float(moved), op=MPI.MAX),
        "stages": [_stage(s) for s in result.stages],
    }


def main() -> None:
    """Build the corpus in a temporary folder, smooth every mesh, print and write the rows."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="the tests' sizes")
    parser.add_argument("--json", type=pathlib.Path, default=None, help="write the rows here")
    parser.add_argument("--only", nargs="+", default=None, help="these cases only")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    folder = comm.bcast(tempfile.mkdtemp() if comm.rank == 0 else None)
    records = corpus3d.build_all(folder, comm, small=args.small)
    rows = []
    for record in records:
        if record.name == "shell-p2":  # not mendable with the boundary fixed (tests)
            continue
        if args.only is not None and record.name not in args.only:
            continue
        row = run(record)
        rows.append(row)
        if comm.rank == 0:
            print(f"{row['name']:24s} {row['cells']:6d} inv {row['inverted_before']:3d} -> "
                  f"{row['inverted_after']}  worst {row['worst_before']:+.4f} -> "
                  f"{row['worst_after']:+.4f}  angle {row['angle_before']:6.2f} -> "
                  f"{row['angle_after']:6.2f}  NSF x{row['nsf_ratio']:.4f}  "
                  f"{row['time_s']:6.1f} s  {'ok' if row['converged'] else row['shortfalls']}",
                  flush=True)
            for stage in row["stages"]:
                print("    " + "  ".join(f"{k} {v:.6g}" if isinstance(v, float) else f"{k} {v}"
                                         for k, v in stage.items()), flush=True)
    if comm.rank == 0 and args.json is not None:
        args.json.write_text(json.dumps({"ranks": comm.size, "small": args.small,
                                         "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
