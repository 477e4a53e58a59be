"""Where the 3D paper's method spends its time: stages, phases, GMRES iterations, variants.

Run: ``python benchmarks/profile3d.py FAMILY CELLS [--variants ...] [--json FILE]``. Each
variant runs ``smooth(method="paper")`` on the same ``families3d`` mesh in a fresh process,
beside the 3D vector Poisson floor measured there:

- ``default``: the automatic linear solver (GMRES + ``PicardSquared`` above 20,000 unknowns);
- ``lu``: MUMPS LU for every Newton step;
- ``robust``: the robust default, stage by stage.

Printed: time, ratio to the floor, per-phase seconds (target update, residual and Jacobian
assembly, chain rule, linear solves, quality), GMRES iterations per Newton step, peak memory;
for the robust default also the energy stages' (untangle, polish) residual and Hessian
assemblies: calls and seconds (``untangle._MeshSystem``, timed from outside).
"""

import argparse
import json
import pathlib
import subprocess
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).parent))

from mpi4py import MPI  # noqa: E402, F401  (before petsc4py)

VARIANTS = ("default", "lu", "robust")


class EnergyAssemblyTimer:
    """Calls and seconds of the energy stages' residual and Hessian assemblies (a context)."""

    NAMES = ("residual", "jacobian")

    def __init__(self):
        self.system = sys.modules["ufl_smooth.untangle"]._MeshSystem
        self.calls = {name: [0, 0.0] for name in self.NAMES}

    def __enter__(self):
        self._saved = {name: getattr(self.system, name) for name in self.NAMES}
        for name, method in self._saved.items():
            setattr(self.system, name, self._timed(name, method))
        return self

    def __exit__(self, *exc):
        for name, method in self._saved.items():
            setattr(self.system, name, method)

    def _timed(self, name, method):
        calls = self.calls[name]

        def timed(*args, **kwargs):
            start = time.perf_counter()
            method(*args, **kwargs)
            calls[0] += 1
            calls[1] += time.perf_counter() - start
        return timed

    def as_dict(self) -> dict:
        """{name: {"calls", "time_s", "per_call_s"}}."""
        return {name: {"calls": n, "time_s": t, "per_call_s": t / n if n else 0.0}
                for name, (n, t) in self.calls.items()}


def one(family: str, cells: float, variant: str) -> dict:
    """Smooth one mesh with ``variant`` and measure it (run in its own process)."""
    import warnings

    from bench_scaling import KrylovLog, build_family, load, maxrss_mb, poisson_floor

    import ufl_smooth

    comm = MPI.COMM_WORLD
    mesh = build_family(family, cells)
    poisson_floor(mesh)
    floor = poisson_floor(mesh)
    floor_memory = maxrss_mb()
    kwargs = {"method": "robust" if variant == "robust" else "paper"}
    if variant == "lu":
        kwargs["linear_solver"] = "lu"
    start_load = load()
    with KrylovLog() as log, EnergyAssemblyTimer() as energy, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = time.perf_counter()
        result = ufl_smooth.smooth(mesh, **kwargs)
        elapsed = time.perf_counter() - start
    phases = {key: comm.allreduce(value, op=MPI.MAX) for key, value in result.timings.items()}
    return {
        "family": family, "variant": variant, "ranks": comm.size,
        "cells": mesh.topology.index_map(mesh.topology.dim).size_global,
        "unknowns": 3 * mesh.geometry.index_map().size_global,
        "converged": bool(result.converged), "newton_steps": result.iterations,
        "linear_solver": result.linear_solver, "time_s": elapsed, "floor_s": floor,
        "ratio_to_floor": elapsed / floor, "phases_s": phases, "krylov": log.solves,
        "stages": [{"stage": s["stage"], "time_s": s["time_s"], "iterations": s["iterations"]}
                   for s in result.stages],
        "energy_assembly": energy.as_dict(),
        "nsf_after": result.quality_after["nsf"],
        "peak_memory_mb": maxrss_mb(), "peak_memory_after_floor_mb": floor_memory,
        "worst_after": result.quality_after["worst_shape"],
        "load_start": start_load, "load_end": load(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("family")
    parser.add_argument("cells", type=float)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        record = one(args.family, args.cells, args.variants[0])
        if MPI.COMM_WORLD.rank == 0:
            print(json.dumps(record))
        return
    rows = []
    for variant in args.variants:
        command = [sys.executable, __file__, args.family, str(args.cells), "--variants",
                   variant, "--one"]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode:
            print(f"{variant}: failed {done.stderr.strip().splitlines()[-1:]}", flush=True)
            continue
        row = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append(row)
        gmres = [s["iterations"] for s in row["krylov"]]
        phases = " ".join(f"{k}={v:.2f}" for k, v in row["phases_s"].items())
        stages = " ".join(f"{s['stage']}={s['time_s']:.1f}s/{s['iterations']}"
                          for s in row["stages"])
        print(f"{row['family']} {row['cells']} {variant:8s} {row['linear_solver']:>20s} "
              f"newton {row['newton_steps']} time {row['time_s']:.2f} floor "
              f"{row['floor_s']:.3f} ratio {row['ratio_to_floor']:.1f} mem "
              f"{row['peak_memory_mb']:.0f} ({row['peak_memory_after_floor_mb']:.0f}) load "
              f"{row['load_start']:.1f}\n    phases {phases}\n    GMRES {gmres}\n"
              f"    stages {stages}", flush=True)
        for name, item in row.get("energy_assembly", {}).items():
            if item["calls"]:
                print(f"    energy {name}: {item['calls']} calls, {item['time_s']:.2f} s, "
                      f"{item['per_call_s']:.3f} s per call", flush=True)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
