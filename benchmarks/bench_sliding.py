"""Sliding boundary nodes against a fixed boundary, on meshes with badly placed boundary nodes.

Run: ``python benchmarks/bench_sliding.py [--json FILE]`` (also under mpiexec). For each mesh
(``gallery.bunched_square``: one wall's nodes bunched, triangles and quadrilaterals;
``gallery.bunched_annulus``: both circles' nodes bunched, order 1 and 2) it runs
``smooth(mesh)`` and ``smooth(mesh, sliding=True)`` and prints the worst cell with a node on
the boundary, the worst cell overall, the smallest angle, the time, and for sliding the
largest distance of a boundary node from the input's boundary curve.
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import time

import ufl_smooth
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.sliding import SlidingBoundary, worst_boundary_cell

MESHES = {
    "square-triangles": lambda: gallery.bunched_square(17, "triangle"),
    "square-quadrilaterals": lambda: gallery.bunched_square(17, "quadrilateral"),
    "annulus-P1": lambda: gallery.bunched_annulus(8, 1),
    "annulus-P2": lambda: gallery.bunched_annulus(8, 2),
}


def measure(name: str) -> dict:
    """One mesh, fixed and sliding boundary."""
    mesh = MESHES[name]()
    row = {"mesh": name, "cells": mesh.topology.index_map(2).size_global,
           "ranks": MPI.COMM_WORLD.size, "input_boundary_worst": worst_boundary_cell(mesh)}
    curve = SlidingBoundary(coordinate_function(mesh))
    row["sliding_nodes"], row["fixed_nodes"] = curve.num_sliding, curve.num_fixed
    for label, sliding in (("fixed", False), ("sliding", True)):
        start = time.perf_counter()
        result = ufl_smooth.smooth(mesh, sliding=sliding)
        seconds = MPI.COMM_WORLD.allreduce(time.perf_counter() - start, op=MPI.MAX)
        row[label] = {"converged": result.converged, "time_s": seconds,
                      "boundary_worst": worst_boundary_cell(result.mesh),
                      "worst": result.quality_after["worst_shape"],
                      "min_angle_deg": result.quality_after["min_angle_deg"]}
    row["sliding"]["distance_to_curve"] = curve.distance_to_curve(coordinate_function(
        result.mesh))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=pathlib.Path,
                        default=pathlib.Path("out/bench_sliding.json"))
    args = parser.parse_args()
    ufl_smooth.smooth(gallery.bunched_square(5), sliding=True)  # warm-up: forms compiled
    rows = [measure(name) for name in MESHES]
    if MPI.COMM_WORLD.rank == 0:
        print("| mesh | cells | input boundary worst | fixed: boundary worst / worst / "
              "min angle / s | sliding: boundary worst / worst / min angle / s | "
              "off the curve |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            f, s = r["fixed"], r["sliding"]
            print(f"| {r['mesh']} | {r['cells']} | {r['input_boundary_worst']:.3f} | "
                  f"{f['boundary_worst']:.3f} / {f['worst']:.3f} / {f['min_angle_deg']:.1f} / "
                  f"{f['time_s']:.2f} | {s['boundary_worst']:.3f} / {s['worst']:.3f} / "
                  f"{s['min_angle_deg']:.1f} / {s['time_s']:.2f} | "
                  f"{s['distance_to_curve']:.1e} |")
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
