"""The polish's ideal quadrilateral, ``aspect`` against ``ideal``, in one process.

Run: ``python benchmarks/bench_polish_target.py families [--names ...] [--cells 1e4]
[--json FILE]`` or ``python benchmarks/bench_polish_target.py corpus [--json FILE]``.

* ``families``: ``bench_scaling.one_family`` (robust default beside the vector Poisson floor)
  with ``untangle.POLISH_TARGET`` set to each target in turn, the order alternating from one
  family to the next so that neither always runs first (the machine is shared: compare the
  ratios of one run).
* ``corpus``: the quick gmsh corpus of ``bench_quality.py`` (its ``measure``: worst and mean
  shape, minimum angle, NSF / NSF0), ``smooth(mesh)`` with each target, on every mesh with
  quadrilaterals (the target changes nothing on triangles: ``untangle.ASPECT_CELLS``); mixed
  meshes through ``bench_mixed.bench``'s reading, default mode only.
"""

import argparse  # noqa: I001 (ufl_smooth first: it loads the MPI library dolfinx needs)
import json
import pathlib
import sys
import tempfile
import time

import ufl_smooth
from mpi4py import MPI

sys.path.insert(0, str(pathlib.Path(__file__).parent))

UNTANGLE = sys.modules["ufl_smooth.untangle"]
# "ideal", or "aspect:R1:R2": the boxes with the side ratios ramped by (R1, R2)
# (``untangle.ASPECT_RAMP``)
TARGETS = ("ideal", "aspect:1.5:3")


def _with_target(target: str, run):
    """``run()`` with the polish's default target set to ``target`` (see ``TARGETS``)."""
    names = ("POLISH_TARGET", "ASPECT_RAMP")
    saved = [getattr(UNTANGLE, name) for name in names]
    kind, *aspect = target.split(":")
    UNTANGLE.POLISH_TARGET = kind
    if aspect:
        UNTANGLE.ASPECT_RAMP = tuple(map(float, aspect))
    try:
        return run()
    finally:
        for name, value in zip(names, saved, strict=True):
            setattr(UNTANGLE, name, value)


def families(names: list[str], cells: float, targets: list[str]) -> list[dict]:
    """Every family with every target (alternating order), the rows of ``one_family``."""
    from bench_scaling import one_family

    rows = []
    for k, name in enumerate(names):
        for target in targets if k % 2 == 0 else targets[::-1]:
            row = _with_target(target, lambda name=name: one_family(name, cells, "robust"))
            row["target"] = target
            row["returned_input"] = row["quality_after"] == row["quality_before"]
            rows.append(row)
            if MPI.COMM_WORLD.rank == 0:
                print(family_line(row), flush=True)
    return rows


def family_line(row: dict) -> str:
    """One row of ``families``: time, ratio, worst, angle, NSF, stages."""
    after = row["quality_after"]
    stages = ", ".join(f"{s['stage']} {s['time_s']:.1f} s/{s['iterations']}"
                       for s in row["stages"])
    return (f"{row['family']:15s} {row['target']:18s} {row['time_s']:7.1f} s "
            f"{row['ratio_to_floor']:6.1f}x  worst {row['worst_before']:.6f} -> "
            f"{row['worst_after']:.6f}  min angle {after.get('min_angle_deg', float('nan')):.1f}"
            f"  NSF {row['nsf_ratio']:.3f}  input returned {row['returned_input']}  [{stages}]")


def corpus_rows(targets: list[str]) -> list[dict]:
    """The quick corpus's meshes with quadrilaterals, both targets, ``bench_quality.measure``."""
    from ufl_smooth import corpus

    comm = MPI.COMM_WORLD
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(comm.bcast(tmp if comm.rank == 0 else None, root=0))
        records = []
        for name in corpus.CASES:
            records += corpus.build_pair(name, folder, comm, **corpus.SMALL.get(name, {}))
        for name, (base, *_) in corpus.MOTIONS.items():
            records.append(corpus.build(name, folder, comm=comm, **corpus.SMALL.get(base, {})))
        for record in records:
            if not any(t.startswith("quad") for t in record.cell_types):
                continue
            for target in targets:
                start = time.perf_counter()
                found = _with_target(target, lambda record=record: _default_rows(record))
                for row in found:
                    row["target"] = target
                rows += found
                if comm.rank == 0:
                    for row in found:
                        print(corpus_line(row), f"({time.perf_counter() - start:.1f} s)",
                              flush=True)
    return rows


def _default_rows(record) -> list[dict]:
    """The input's and the default's rows of ``bench_quality.bench_mesh`` on one record."""
    import bench_quality

    saved_ours, saved_methods = bench_quality.OURS, bench_quality.METHODS
    bench_quality.OURS = {"ours-default": {}}
    bench_quality.METHODS = ()
    try:
        if record.mixed:
            from bench_mixed import bench

            base = {"mesh": record.name, "cells": record.cells, "order": record.order}
            return [{**base, **row, "method": "ours-default"} for row in bench(record, gmsh=False)
                    if row["method"] == "ours"]
        return [r for r in bench_quality.bench_mesh(record) if r["method"] == "ours-default"]
    finally:
        bench_quality.OURS, bench_quality.METHODS = saved_ours, saved_methods


def corpus_line(row: dict) -> str:
    """One corpus row: worst shape, minimum angle, NSF ratio, time."""
    if row.get("status", "ok") != "ok":
        return f"{row['mesh']:28s} {row['target']:18s} {row['status']}"
    return (f"{row['mesh']:28s} {row['target']:18s} worst {row['worst_shape']:.6f} "
            f"angle {row.get('min_angle_deg', float('nan')):5.1f} "
            f"NSF {row.get('nsf_relative', float('nan')):.3f} time {row['time_s']:.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("mode", choices=["families", "corpus"])
    parser.add_argument("--names", nargs="+", default=["boundary-layer", "engine", "dome",
                                                       "holes"])
    parser.add_argument("--cells", type=float, default=1e4)
    parser.add_argument("--targets", nargs="+", default=list(TARGETS))
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    rows = (families(args.names, args.cells, args.targets) if args.mode == "families"
            else corpus_rows(args.targets))
    if args.json and MPI.COMM_WORLD.rank == 0:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1, default=str))


if __name__ == "__main__":
    ufl_smooth  # noqa: B018 (imported first for its MPI library)
    main()
