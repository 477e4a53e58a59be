"""Mixed triangle/quadrilateral meshes: ours (the robust default) beside gmsh's optimisers.

Run: ``python benchmarks/bench_mixed.py [--quick] [--json FILE]`` (also under mpiexec: ours
runs on all ranks, gmsh's on rank 0). The meshes are the corpus' mixed cases (the channel
recombined with leftover triangles, a transfinite block beside an unstructured one with a
hole, the cylinder's and the NACA 0012's boundary layers) and the recombined channel at order
2, each clean and folded. gmsh's ``Laplace2D``, ``Relocate2D`` and ``UntangleMeshGeometry``
run with the boundary fixed (``gmsh_optimize``'s set-up; order 1 only). ``--scaling H ...``
instead times the energy stages with LU and with CG + GAMG on the folded channel at finer
sizes. Reported: inverted cells, worst and mean shape (mean ratio of triangles, min corner
scaled Jacobian of quadrilaterals), minimum angle, NSF relative to the input's, time, and how
far boundary nodes moved. ``--paper-stage`` adds the robust method with the paper's stage
and the paper's method alone (neighbour target across triangle-quad neighbours). ``--sliding``
instead runs ours with the boundary fixed and sliding; ``--no-gmsh`` leaves gmsh out.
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

from ufl_smooth import corpus
from ufl_smooth.gmsh_optimize import METHODS, _optimize_rank0
from ufl_smooth.io import gmsh_session, read_mesh
from ufl_smooth.io.mixed_msh import gather_mixed_coordinates
from ufl_smooth.mixed import CORNERS, MixedField
from ufl_smooth.mixed_quality import MixedQualityMeter
from ufl_smooth.quality import worst_shapes

CASES = ["dfg-mixed", "tfi-unstructured-mixed", "boundary-layer", "airfoil-layer"]


def build_p2(folder: pathlib.Path, h: float) -> tuple:
    """The recombined channel (leftover triangles) at order 2, clean and folded (rank 0)."""
    with gmsh_session() as gmsh:
        gmsh.model.add("dfg-mixed-p2")
        meta = corpus.dfg_mixed(gmsh, h=h)
        gmsh.model.mesh.setOrder(2)
        clean = corpus._record(gmsh, "dfg-mixed-p2", folder / "dfg-mixed-p2.msh", False,
                               "order 2", (), meta)
        moved = corpus._fold(gmsh)
        folded = corpus._record(gmsh, "dfg-mixed-p2-folded", folder /
                                "dfg-mixed-p2-folded.msh", True, "order 2, folded", moved, meta)
    return clean, folded


def measure(mesh, nsf0: float | None = None, x: np.ndarray | None = None) -> dict:
    """Quality figures of a mixed mesh, or of its topology with the nodes at x (collective)."""
    field = MixedField(mesh)
    try:
        if x is not None:
            lo, hi = field.owned
            field.x.array[:] = x[lo:hi].ravel()
        figures = MixedQualityMeter(field)()
        shapes = np.concatenate([worst_shapes(X, o) for X, o in
                                 zip(field.parts, field.orientations, strict=True)])
    finally:
        field.destroy()
    comm = mesh.comm
    return {"inverted": figures.inverted_cells, "worst_shape": figures.worst_shape,
            "mean_shape": comm.allreduce(float(shapes.sum())) / comm.allreduce(len(shapes)),
            "min_angle_deg": figures.min_angle_deg,
            "nsf_relative": figures.nsf / (nsf0 or figures.nsf), "nsf": figures.nsf}


def gmsh_rank0(path: pathlib.Path, method: str) -> tuple:
    """gmsh's optimiser (``gmsh_optimize``'s set-up: boundary nodes fixed) on a mixed .msh.

    Returns the positions in the reader's node numbering and gmsh's time.
    """
    from ufl_smooth.io.mixed_msh import mixed_model_arrays

    with gmsh_session() as gmsh:
        gmsh.open(str(path))
        _, x, cells, _ = mixed_model_arrays(gmsh, path)
    kinds = {"triangle": 2, "quadrilateral": 3}
    names = sorted(cells)
    corners = [cells[n][:, :CORNERS[n]] for n in names]
    return _optimize_rank0(x, corners, [cells[n] for n in names], [kinds[n] for n in names],
                           method, 10)


def bench(record, paper: bool = False, gmsh: bool = True) -> list[dict]:
    """The input, ours and gmsh's optimisers on one mesh (``paper``: ours also with the stage).

    ``gmsh=False`` leaves gmsh's optimisers out.

    With ``paper``, "ours + paper" is the robust method with the paper's stage
    (``smooth_mixed(paper_stage=True)``) and "paper" the paper's method alone (neighbour
    target), beside the default.
    """
    comm = MPI.COMM_WORLD
    source = read_mesh(record.path)
    x0 = gather_mixed_coordinates(source.mesh)
    base = {"mesh": record.name, "cells": record.cells, "order": record.order}
    before = measure(source.mesh)
    rows = [{**base, "method": "input", **before}]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        result = ufl_smooth.smooth(source)
    x1 = gather_mixed_coordinates(result.mesh)
    moved = float(np.abs(x1 - x0)[source.mesh.fixed].max()) if comm.rank == 0 else None
    rows.append({**base, "method": "ours", "converged": result.converged,
                 "time_s": result.wall_time_s, "boundary_moved": comm.bcast(moved),
                 "newton": sum(s["iterations"] for s in result.stages),
                 "stages": [{k: s[k] for k in ("stage", "time_s", "iterations")}
                            for s in result.stages], **measure(result.mesh, before["nsf"])})
    if paper:
        from ufl_smooth.mixed_smooth import smooth_mixed

        for name, options in (("ours + paper", {"paper_stage": True}),
                              ("paper", {"method": "paper", "target": "neighbour"})):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
                result = smooth_mixed(read_mesh(record.path), **options)
            rows.append({**base, "method": name, "converged": result.converged,
                         "time_s": result.wall_time_s,
                         "stages": [{k: s.get(k) for k in ("stage", "time_s", "iterations",
                                                            "kept")} for s in result.stages],
                         **measure(result.mesh, before["nsf"])})
    for method in METHODS if gmsh else ():
        if record.order > 1:
            rows.append({**base, "method": method, "status": "n/a: degree 2"})
            continue
        x2, elapsed = comm.bcast(gmsh_rank0(record.path, method) if comm.rank == 0 else None)
        moved = float(np.abs(x2 - x0)[source.mesh.fixed].max()) if comm.rank == 0 else None
        rows.append({**base, "method": method, "time_s": elapsed,
                     "boundary_moved": comm.bcast(moved),
                     **measure(source.mesh, before["nsf"], x2)})
    return rows


def bench_sliding(record) -> list[dict]:
    """Ours with the boundary fixed and sliding: the worst cell with a node on the boundary,
    the worst cell, min angle, Newton steps, time, the distance from the input's curve."""
    from ufl_smooth.mixed_sliding import MixedNodes, worst_boundary_cell
    from ufl_smooth.sliding import SlidingBoundary

    source = read_mesh(record.path)
    base = {"mesh": record.name, "cells": record.cells, "order": record.order,
            "input_boundary_worst": worst_boundary_cell(source.mesh)}
    rows = []
    for label, sliding in (("fixed", False), ("sliding", True)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
            result = ufl_smooth.smooth(source, sliding=sliding)
        before, after = MixedField(source.mesh), MixedField(result.mesh)
        try:
            distance = SlidingBoundary(MixedNodes(before)).distance_to_curve(after)
        finally:
            before.destroy()
            after.destroy()
        rows.append({**base, "method": label, "converged": result.converged,
                     "time_s": result.wall_time_s,
                     "newton": sum(s["iterations"] for s in result.stages),
                     "boundary_worst": worst_boundary_cell(result.mesh),
                     "worst_shape": result.quality_after["worst_shape"],
                     "min_angle_deg": result.quality_after["min_angle_deg"],
                     "distance_to_curve": distance})
    return rows


def summary(rows: list[dict]) -> str:
    """One line per mesh: worst shape (inverted cells) and time of every method."""
    methods = [m for m in ("input", "ours", "ours + paper", "paper", *METHODS)
               if any(r["method"] == m for r in rows)]
    lines = ["| mesh | cells | " + " | ".join(methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for mesh in dict.fromkeys(r["mesh"] for r in rows):
        by = {r["method"]: r for r in rows if r["mesh"] == mesh}

        def entry(method, by=by):
            r = by[method]
            if "worst_shape" not in r:
                return r.get("status", "-")
            text = f"{r['worst_shape']:.3f}" + (f", inv {r['inverted']}" if r["inverted"] else "")
            return text + (f" ({r['time_s']:.2f} s)" if "time_s" in r else "")

        lines.append(f"| {mesh} | {by['input']['cells']} | "
                     + " | ".join(entry(m) for m in methods) + " |")
    return "\n".join(lines)


def scaling(sizes: list[float], folder: pathlib.Path) -> list[dict]:
    """The folded recombined channel at finer sizes: the energy stages with LU and CG + GAMG."""
    from ufl_smooth.mixed_energy import improve_mixed, untangle_mixed
    from ufl_smooth.smooth import POLISH_P, POLISH_RTOL

    rows = []
    for h in sizes:
        _, record = corpus.build_pair("dfg-mixed", folder, h=h)
        for solver in ("lu", "krylov"):
            field = MixedField(read_mesh(record.path).mesh)
            start = time.perf_counter()
            untangled = untangle_mixed(field, linear_solver=solver)
            middle = time.perf_counter()
            polished = improve_mixed(field, p=POLISH_P, rtol=POLISH_RTOL, linear_solver=solver)
            end = time.perf_counter()
            figures = MixedQualityMeter(field)()
            field.destroy()
            rows.append({"mesh": record.name, "h": h, "cells": record.cells,
                         "unknowns": 2 * record.nodes, "linear_solver": untangled.linear_solver,
                         "untangle_s": middle - start, "untangle_newton": untangled.iterations,
                         "polish_s": end - middle, "polish_newton": polished.iterations,
                         "inverted": figures.inverted_cells, "worst_shape": figures.worst_shape})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--quick", action="store_true", help="coarser meshes (the tests' sizes)")
    parser.add_argument("--paper-stage", action="store_true",
                        help="also the robust method with the paper's stage, and paper mode")
    parser.add_argument("--no-gmsh", action="store_true", help="ours only")
    parser.add_argument("--sliding", action="store_true",
                        help="instead: ours with the boundary fixed and sliding")
    parser.add_argument("--scaling", type=float, nargs="+", metavar="H",
                        help="instead: the folded channel at these sizes, LU against CG + GAMG")
    args = parser.parse_args()
    comm = MPI.COMM_WORLD
    if args.scaling:
        with tempfile.TemporaryDirectory() as tmp:
            rows = scaling(args.scaling, pathlib.Path(comm.bcast(tmp if comm.rank == 0 else None)))
        if comm.rank == 0:
            for r in rows:
                print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1))
        return
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(comm.bcast(tmp if comm.rank == 0 else None))
        records = []
        for name in CASES:
            records += corpus.build_pair(name, folder, **(corpus.SMALL[name] if args.quick
                                                          else {}))
        records += corpus._on_rank0(comm, build_p2, folder, 0.08 if args.quick else 0.05)
        if args.sliding:
            rows = [row for record in records for row in bench_sliding(record)]
        else:
            rows = [row for record in records for row in bench(record, args.paper_stage,
                                                                      not args.no_gmsh)]
    if comm.rank == 0 and args.sliding:
        print("| mesh | cells | input boundary worst | fixed: boundary worst / worst / min "
              "angle / Newton / s | sliding: the same | off the curve |")
        print("|---|---|---|---|---|---|")
        for fixed, slid in zip(rows[::2], rows[1::2], strict=True):
            cells = [f"{r['boundary_worst']:.3f} / {r['worst_shape']:.3f} / "
                     f"{r['min_angle_deg']:.1f} / {r['newton']} / {r['time_s']:.2f}"
                     + ("" if r["converged"] else " (failed)") for r in (fixed, slid)]
            print(f"| {fixed['mesh']} | {fixed['cells']} | {fixed['input_boundary_worst']:.3f}"
                  f" | {cells[0]} | {cells[1]} | {slid['distance_to_curve']:.1e} |")
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))
        return
    if comm.rank == 0:
        for r in rows:
            print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()
                   if k != "stages"})
        print()
        print(summary(rows))
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
