"""Linear solves of the robust default on the folded swans and the degenerate L-shaped grid.

Run: ``python benchmarks/bench_folded.py [--json FILE]``. For the swans 21^2, 31^2, 41^2
(``gallery.swan``, folded TFI grids) and the corpus L-shaped TFI grid (``l-tfi``: one cell
with a 180-degree corner, det J = 0, so it counts as folded), it runs ``smooth(mesh)``
and prints the linear solves (Newton steps) of every stage: untangle (and its number of
barrier parameters eps), the paper's method, the polish, and their sum, which the speed
issue asks to be at most 15.
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import tempfile
import warnings

import ufl_smooth
from mpi4py import MPI

from ufl_smooth import corpus, gallery
from ufl_smooth.io import read_mesh

LIMIT = 15


def meshes():
    """(name, mesh) of the cases."""
    for n in (21, 31, 41):
        yield f"swan {n}^2", gallery.swan(n)
    folder = MPI.COMM_WORLD.bcast(tempfile.mkdtemp() if MPI.COMM_WORLD.rank == 0 else None)
    case = corpus.build("l-tfi", folder)
    yield "L-shaped (l-tfi)", read_mesh(case.path).mesh


def measure(name: str, mesh) -> dict:
    """One robust run: solves per stage (the paper's stage counts its Jacobians)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = ufl_smooth.smooth(mesh)
    stages = {s["stage"]: s["iterations"] for s in result.stages}
    stages["paper"] = result.linear_solves  # its iterations are its accepted steps
    barrier = [s.get("solves", 0) for s in result.stages if s["stage"] == "untangle"]
    return {"mesh": name, "converged": bool(result.converged),
            "untangle_eps_solves": barrier[0] if barrier else 0,
            "inverted_before": result.inverted_cells_before,
            "inverted_after": result.inverted_cells_after,
            "worst_after": result.quality_after["worst_shape"], "solves": stages,
            "total_solves": sum(stages.values()), "time_s": result.wall_time_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    rows = []
    for name, mesh in meshes():
        row = measure(name, mesh)
        rows.append(row)
        if MPI.COMM_WORLD.rank == 0:
            parts = ", ".join(f"{k} {v}" for k, v in row["solves"].items())
            parts += f" (untangle: {row['untangle_eps_solves']} values of eps)"
            print(f"{name:18s} converged {row['converged']!s:5s} inverted "
                  f"{row['inverted_before']:3d} -> {row['inverted_after']}  solves: {parts}; "
                  f"total {row['total_solves']} ({'<=' if row['total_solves'] <= LIMIT else '>'}"
                  f" {LIMIT})  {row['time_s']:.2f} s", flush=True)
    if args.json and MPI.COMM_WORLD.rank == 0:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
