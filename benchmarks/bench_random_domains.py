"""The robust default on random gmsh domains: does the contract hold on meshes nobody chose?

Run: ``python benchmarks/bench_random_domains.py [--seeds 0 40] [--json FILE]``. Each seed is
a mesh of ``ufl_smooth.random_domains`` (a random outline, holes, triangles, quadrilaterals
or both, order 1 or 2, folded or not). For each it runs ``smooth(mesh)`` and prints the
outcome: ``kept`` (a valid input: valid, no worse and better in some figure), ``untangled``
(a folded input: valid), ``returned`` (the input, with the run's warning), ``failed`` (with
the run's reason) or ``error`` (an exception: a fault), or ``unmeshed`` where gmsh could not
mesh what was drawn; the quality before and after, the stages and the time. Beside it, on
the clean single-type meshes of order 1, gmsh's
Laplace2D and Relocate2D (``ufl_smooth.gmsh_optimize``) with their worst cell, and whether
they folded a cell. A summary line counts the outcomes.
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import tempfile
import time
import warnings

import ufl_smooth
from mpi4py import MPI

from ufl_smooth import random_domains
from ufl_smooth.contract import MeshQuality, QualityMeter, improved
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.gmsh_optimize import gmsh_optimize
from ufl_smooth.io import read_mesh
from ufl_smooth.orientation import mesh_orientation

PEERS = ("Laplace2D", "Relocate2D")


def outcome(result) -> str:
    """kept, untangled, returned or failed (see the module's docstring)."""
    before, after = (MeshQuality(**q) for q in (result.quality_before, result.quality_after))
    if not result.converged:
        return "returned" if after == before else "failed"
    if before.inverted_cells:
        return "untangled"
    return "kept" if improved(after, before) else "returned"


def peers(mesh) -> dict:
    """gmsh's optimisers on a single-type degree-1 mesh: worst cell, inverted cells, time."""
    figures = {}
    for method in PEERS:
        optimised = gmsh_optimize(mesh, method)
        X = coordinate_function(optimised.mesh)
        quality = QualityMeter(X, mesh_orientation(X))()
        figures[method] = {"worst_shape": quality.worst_shape, "nsf": quality.nsf,
                           "inverted_cells": quality.inverted_cells,
                           "time_s": optimised.optimize_time_s}
    return figures


def measure(seed: int, folder: pathlib.Path) -> dict:
    """One seed: the mesh drawn, the robust default's outcome, gmsh's where it applies."""
    try:
        record = random_domains.build(seed, folder)
    except Exception as error:  # gmsh could not mesh what was drawn: no mesh to smooth
        return {"seed": seed, "name": f"random-{seed}", "outcome": "unmeshed",
                "error": f"{type(error).__name__}: {error}".splitlines()[0]}
    row = {"seed": seed, "name": record.name, "cells": record.cells, "nodes": record.nodes,
           "order": record.order, "mixed": record.mixed, "folded": record.folded,
           "drawn": record.meta}
    mesh = read_mesh(record.path).mesh
    start = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = ufl_smooth.smooth(mesh)
    except Exception as error:  # a fault: recorded, and the next seed runs
        row.update(outcome="error", error=f"{type(error).__name__}: {error}".splitlines()[0])
        return row
    row.update(outcome=outcome(result), time_s=time.perf_counter() - start,
               before=result.quality_before, after=result.quality_after,
               stages=[s["stage"] for s in result.stages],
               stage_seconds=[s["time_s"] for s in result.stages],
               warnings=[str(w.message) for w in caught])
    if not record.folded and not record.mixed and record.order == 1 and not record.inverted:
        row["gmsh"] = peers(mesh)
    return row


def main() -> None:
    """Parse the arguments, run, print, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", nargs=2, type=int, default=[0, 40], metavar=("FIRST", "END"))
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    folder = pathlib.Path(comm.bcast(tempfile.mkdtemp() if comm.rank == 0 else None))
    rows = []
    for seed in range(*args.seeds):
        rows.append(row := measure(seed, folder))
        if comm.rank:
            continue
        if row["outcome"] == "unmeshed":
            print(f"{row['name']:20s} not meshed by gmsh: {row['error']}", flush=True)
            continue
        what = (f"{row['name']:20s} {row['cells']:6d} cells "
                f"{'mixed' if row['mixed'] else 'one type'} P{row['order']}")
        if row["outcome"] == "error":
            print(f"{what}  ERROR {row['error']}", flush=True)
            continue
        b, a = row["before"], row["after"]
        line = (f"{what}  {row['outcome']:9s} inverted {b['inverted_cells']} -> "
                f"{a['inverted_cells']}  worst {b['worst_shape']:.4f} -> {a['worst_shape']:.4f}"
                f"  NSF x {a['nsf'] / b['nsf']:.3f}  {row['time_s']:.1f} s")
        for method, figures in row.get("gmsh", {}).items():
            line += (f"  {method} {figures['worst_shape']:.4f}"
                     + (f" ({figures['inverted_cells']} inverted)"
                        if figures["inverted_cells"] else ""))
        print(line + "".join(f"\n    {w}" for w in row["warnings"]), flush=True)
    if comm.rank == 0:
        counts = {k: sum(r["outcome"] == k for r in rows)
                  for k in ("kept", "untangled", "returned", "failed", "error", "unmeshed")}
        print("outcomes: " + ", ".join(f"{k} {v}" for k, v in counts.items()), flush=True)
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
