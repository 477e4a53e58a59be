"""Mesh quality on the corpus of real gmsh meshes: ours (default and paper mode) and gmsh's.

Run: ``python benchmarks/bench_quality.py [--quick] [--json FILE] [--cases NAME ...]``. For
every corpus mesh (clean, folded, boundary motion; see ``ufl_smooth.corpus``) it runs
``smooth(mesh)`` (default), ``smooth(mesh, method="paper", target="neighbour", max_it=100)``
(paper mode)
and gmsh's ``Laplace2D``, ``Relocate2D`` and ``UntangleMeshGeometry`` (boundary fixed), and
reports: converged (ours only), inverted cells, worst and mean shape (minimum corner scaled
Jacobian for quadrilaterals, mean ratio for triangles; negative when inverted), minimum
corner angle, the smoothness functional relative to the input's, time, and how far boundary
nodes moved. Mixed triangle/quadrilateral meshes are measured by ``bench_mixed.py``'s
``bench`` (paper mode there: ``method="paper", target="neighbour"``, 50 iterations).
``--quick`` uses coarser meshes.
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import tempfile
import time

import ufl_smooth
import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth import corpus
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.gmsh_optimize import METHODS, gmsh_optimize
from ufl_smooth.io import read_msh
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import SmoothnessFunctional, corner_angles, count_inverted, worst_shapes

OURS = {
    "ours-default": {},
    "ours-paper": {"method": "paper", "target": "neighbour", "max_it": 100},
}


def _boundary_nodes(mesh: dolfinx.mesh.Mesh) -> np.ndarray:
    """Geometry node indices on exterior facets (mid-edge nodes included)."""
    mesh.topology.create_connectivity(1, 2)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    return np.unique(dolfinx.mesh.entities_to_geometry(mesh, 1, facets))


def _on_input(mesh: dolfinx.mesh.Mesh, output: dolfinx.mesh.Mesh) -> dolfinx.fem.Function:
    """The output's node positions as a coordinate field on the input mesh (same numbering)."""
    X = coordinate_function(mesh)
    X.x.array.reshape(-1, 2)[X.function_space.dofmap.list] = output.geometry.x[
        mesh.geometry.dofmaps[0], :2]
    return X


def measure(mesh, X, orientation, nsf0: float) -> dict:
    """Quality figures of the positions X on the topology of ``mesh``."""
    comm = mesh.comm
    shape, angles = worst_shapes(X, orientation), corner_angles(X)
    cells = comm.allreduce(len(shape))
    return {
        "inverted": count_inverted(X, orientation),
        "worst_shape": comm.allreduce(shape.min(initial=np.inf), op=MPI.MIN),
        "mean_shape": comm.allreduce(shape.sum()) / cells,
        "min_angle_deg": comm.allreduce(angles.min(initial=np.inf), op=MPI.MIN),
        "nsf_relative": SmoothnessFunctional(X).value() / nsf0,
    }


def boundary_moved(mesh, X, boundary: np.ndarray) -> float:
    """Largest boundary node displacement from ``mesh`` to the positions X."""
    moved = mesh_positions(X)[boundary] - mesh.geometry.x[boundary, :2]
    return mesh.comm.allreduce(float(np.abs(moved).max(initial=0.0)), op=MPI.MAX)


def mesh_positions(X: dolfinx.fem.Function) -> np.ndarray:
    """X at each geometry node of its mesh, (nodes, 2)."""
    mesh = X.function_space.mesh
    x = np.empty((mesh.geometry.x.shape[0], 2))
    x[mesh.geometry.dofmaps[0]] = X.x.array.reshape(-1, 2)[X.function_space.dofmap.list]
    return x


def run_method(method: str, mesh, orientation, nsf0, boundary) -> dict:
    """One smoother on one mesh: its figures, or the error it raised."""
    row: dict = {"method": method, "converged": None}
    start = time.perf_counter()
    try:
        if method in OURS:
            result = ufl_smooth.smooth(mesh, **OURS[method])
            X = result.coordinates
            row.update(converged=result.converged, iterations=result.iterations,
                       time_s=result.wall_time_s, inverted_at=result.inverted_at,
                       shortfalls=result.shortfalls, stages=[
                           {k: stage[k] for k in ("stage", "time_s", "iterations")}
                           for stage in result.stages])
        else:
            result = gmsh_optimize(mesh, method)
            X = _on_input(mesh, result.mesh)
            row.update(time_s=time.perf_counter() - start,
                       gmsh_time_s=result.optimize_time_s)
    except Exception as error:  # record and go on: the table must show every failure
        message = str(error).strip().splitlines()[0] if str(error).strip() else ""
        row.update(status=f"error: {type(error).__name__}: {message}"[:120],
                   time_s=time.perf_counter() - start)
        return row
    row.update(status="ok", **measure(mesh, X, orientation, nsf0),
               boundary_moved=boundary_moved(mesh, X, boundary))
    return row


def bench_mesh(record: corpus.CorpusMesh) -> list[dict]:
    """Every method on one corpus mesh, the input's own figures first."""
    base = {"mesh": record.name, "cells": record.cells, "cell_types": "+".join(
        t[:4] for t in record.cell_types), "order": record.order, "folded": record.folded}
    methods = ["input", *OURS, *METHODS]
    if record.mixed:  # ours (default and paper mode) and gmsh's through bench_mixed.py
        from bench_mixed import bench

        names = {"ours": "ours-default", "paper": "ours-paper"}
        return [{**base, **row, "status": row.get("status", "ok"),
                 "method": names.get(row["method"], row["method"])}
                for row in bench(record, paper=True) if row["method"] != "ours + paper"]
    mesh = read_msh(record.path).mesh
    X0 = coordinate_function(mesh)
    orientation = mesh_orientation(X0)
    nsf0 = SmoothnessFunctional(X0).value()
    boundary = _boundary_nodes(mesh)
    rows = [{**base, "method": "input", "status": "ok", "converged": None, "time_s": 0.0,
             "boundary_moved": 0.0, **measure(mesh, X0, orientation, nsf0)}]
    for method in methods[1:]:
        if method in METHODS and record.order > 1:
            rows.append({**base, "method": method, "status": "n/a: degree 2"})
            continue
        rows.append({**base, **run_method(method, mesh, orientation, nsf0, boundary)})
    return rows


def _cell(value, fmt: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return format(value, fmt)


def table(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    head = ("| mesh | cells | type | p | method | status | conv | inv | worst shape | mean shape "
            "| min angle | NSF/NSF0 | time [s] | bnd moved |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        ok = r.get("status") == "ok"
        lines.append("| " + " | ".join([
            r["mesh"], str(r["cells"]), r["cell_types"], str(r["order"]), r["method"],
            r["status"] if not ok else "ok", _cell(r.get("converged"), ""),
            _cell(r.get("inverted"), "d") if ok else "-",
            _cell(r.get("worst_shape"), ".3f") if ok else "-",
            _cell(r.get("mean_shape"), ".3f") if ok else "-",
            _cell(r.get("min_angle_deg"), ".1f") if ok else "-",
            _cell(r.get("nsf_relative"), ".3f") if ok else "-",
            _cell(r.get("time_s"), ".2f") if "time_s" in r else "-",
            _cell(r.get("boundary_moved"), ".1e") if ok else "-",
        ]) + " |")
    return "\n".join(lines)


def summary(rows: list[dict]) -> str:
    """One line per mesh: worst shape (inverted cells) and time of every method, as markdown.

    Inverted results are marked "inv N"; the default's time is also given as a multiple of
    the paper mode's.
    """
    methods = ["input", *OURS, *METHODS]
    lines = ["| mesh | cells | " + " | ".join(methods) + " | default / paper time |",
             "|---|---|" + "---|" * (len(methods) + 1)]
    for mesh in dict.fromkeys(r["mesh"] for r in rows):
        by = {r["method"]: r for r in rows if r["mesh"] == mesh}
        if "all" in by:
            lines.append(f"| {mesh} | {by['all']['cells']} | {by['all']['status']} |"
                         + " |" * len(methods))
            continue

        def entry(method, by=by):
            r = by.get(method, {})
            if r.get("status") != "ok":
                return r.get("status", "-")[:12]
            text = f"{r['worst_shape']:.3f}" + (f", inv {r['inverted']}" if r["inverted"] else "")
            return text + (f" ({r['time_s']:.2f} s)" if method != "input" else "")

        ratio = by["ours-default"]["time_s"] / max(by["ours-paper"]["time_s"], 1e-9) if all(
            by.get(m, {}).get("status") == "ok" for m in OURS) else float("nan")
        lines.append(f"| {mesh} | {by['input']['cells']} | "
                     + " | ".join(entry(m) for m in methods) + f" | {ratio:.1f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--quick", action="store_true", help="coarser meshes")
    parser.add_argument("--cases", nargs="+", help="only these corpus cases (and their folds)")
    parser.add_argument("--summary", type=pathlib.Path,
                        help="also write the one-line-per-mesh table (markdown) here")
    parser.add_argument("--from-json", type=pathlib.Path,
                        help="print the summary of an earlier run's JSON and stop")
    args = parser.parse_args()
    if args.from_json:
        print(summary(json.loads(args.from_json.read_text())))
        return
    comm = MPI.COMM_WORLD
    names = args.cases or list(corpus.CASES)
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(comm.bcast(tmp if comm.rank == 0 else None, root=0))
        records = []
        for name in names:
            size = corpus.SMALL.get(name, {}) if args.quick else {}
            records += corpus.build_pair(name, folder, comm, **size)
        for name, (base, *_) in corpus.MOTIONS.items():
            if base in names:
                size = corpus.SMALL.get(base, {}) if args.quick else {}
                records.append(corpus.build(name, folder, comm=comm, **size))
        rows = []
        for record in records:
            rows += bench_mesh(record)
            if comm.rank == 0:
                print(table([r for r in rows if r["mesh"] == record.name]).split("\n", 2)[-1],
                      flush=True)
        comm.barrier()
    if comm.rank == 0:
        print()
        print(table(rows))
        print()
        print(summary(rows))
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=1, default=str))
        if args.summary:
            args.summary.write_text(summary(rows) + "\n")


if __name__ == "__main__":
    main()
