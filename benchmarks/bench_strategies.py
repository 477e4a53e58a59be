"""Solver strategies compared: iterations, linear solves and outcome on the core test cases.

Run: ``python benchmarks/bench_strategies.py [--json FILE]``. Prints one row per case and
strategy; ``--json`` also writes them.
"""

import argparse
import json
import pathlib

import ufl_smooth
from ufl_smooth import gallery

CASES = {
    "perturbed-square-q1-21": lambda: gallery.perturbed_square(21),
    "half-annulus-41x17": lambda: gallery.half_annulus(41, 17),
    "swan-21": lambda: gallery.swan(21),
    "swan-31": lambda: gallery.swan(31),
    "swan-41": lambda: gallery.swan(41),
    "perturbed-square-p1-21": lambda: gallery.perturbed_square(21, "triangle"),
    "horseshoe-11": lambda: gallery.horseshoe(11),
    "chevron-20": lambda: gallery.chevron(20),
    "engine-24": lambda: gallery.engine(24),
    "engine-40": lambda: gallery.engine(40),
}
STRATEGIES = {
    "auto": {"solver": "auto"},
    "newton": {"solver": "newton"},
    "newton-bt": {"solver": "newton", "petsc_options": {"snes_linesearch_type": "bt"}},
    "newton-l2": {"solver": "newton", "petsc_options": {"snes_linesearch_type": "l2"}},
    "newton-tr": {"solver": "newton", "petsc_options": {"snes_type": "newtontr"}},
    "picard": {"solver": "picard"},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--max-it", type=int, default=100)
    args = parser.parse_args()
    rows = []
    print(f"{'case':26s} {'strategy':10s} {'conv':>5s} {'its':>4s} {'solves':>6s} "
          f"{'rel.res':>9s} {'NSF':>7s} {'inv':>4s} {'time[s]':>7s}")
    for case, build in CASES.items():
        mesh = build()
        for name, kwargs in STRATEGIES.items():
            result = ufl_smooth.smooth(mesh, method="paper", max_it=args.max_it, **kwargs)
            history = result.residual_history
            row = {
                "case": case, "strategy": name, "converged": result.converged,
                "iterations": result.iterations, "linear_solves": result.linear_solves,
                "relative_residual": history[-1] / history[0] if history[0] else 0.0,
                "nsf": result.nsf_history[-1], "inverted_after": result.inverted_cells_after,
                "wall_time_s": result.wall_time_s, "steps": result.steps,
            }
            rows.append(row)
            print(f"{case:26s} {name:10s} {str(row['converged']):>5s} {row['iterations']:4d} "
                  f"{row['linear_solves']:6d} {row['relative_residual']:9.2e} {row['nsf']:7.4f} "
                  f"{row['inverted_after']:4d} {row['wall_time_s']:7.2f}", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
