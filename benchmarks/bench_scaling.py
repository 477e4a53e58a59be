"""Time and memory against size, by phase, with a vector Poisson solve as the floor.

Run: ``python benchmarks/bench_scaling.py [--cells ...] [--max-n N] [--json FILE] [--mpi]
[--plot FILE] [--linear-solver auto lu krylov]``. Each (cell type, size, linear solver)
runs in a fresh process (``--one``), so its peak memory (maxrss) is its own; the floor runs
first, and the peak after it (mesh + Poisson) is reported too. A size n is an n x n-node
perturbed unit square: (n - 1)^2 quadrilaterals or twice as many triangles; ``engine`` is
the paper-sized engine grid, with the Laplace and gmsh baselines. Quadrilaterals use the
default ``neighbour`` target (nonlinear: Newton with the exact Jacobian; by default MUMPS
LU up to 20,000 unknowns, GMRES + PicardSquared above); triangles the default
``equilateral`` one (a linear problem: one CG + GAMG solve above 50,000 unknowns). The floor
is one vector Poisson solve (P1/Q1, CG + GAMG, rtol 1e-8) on the same mesh: assembly plus
solve.

``--family [NAMES]`` measures the grid families of ``families.py`` instead (dome, boundary
layer, engine, unstructured quads with holes, perturbed square, Q2 dome) at about
``--family-cells`` cells each: ``smooth`` with the robust default and with
``method="paper"``, each in a fresh process beside the floor measured there, with Newton
steps and GMRES iterations per step of the paper's stage, the robust run's stages, peak
memory (maxrss summed over ranks) after the floor and at the end, on ``--ranks``; then
gmsh's Relocate2D and Laplace2D on the same mesh (time and quality, up to
``--gmsh-max-cells``). ``--quick``: 2,500 cells, one rank. The machine's load (``uptime``)
is recorded with every row: compare only ratios measured in one run.

3D families (``families3d.py``: ``--family 3d`` for all, or by name: cube-hex, cube-tet,
duct (folded), solid-tet, cube-hex-q2, solid-tet-p2) run the same way beside the 3D floor
(P1/Q1 with 3 components, CG + GAMG); their gmsh rows are ``gmsh_optimize_3d``'s optimisers
that apply (Gmsh and Netgen on P1 tetrahedra, Relocate3D on all, HighOrder and
HighOrderElastic on order 2), scored by our quality.
"""

import argparse
import itertools
import json
import math
import pathlib
import resource
import subprocess
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).parent))  # families.py

SIZES = {"quadrilateral": [33, 101, 201, 317, 448, 708, 1001], "triangle": [23, 71, 224, 501, 708],
         "engine": [40]}  # the engine: n nodes per block side, 22,560 nodes at n = 40


def poisson_floor(mesh, degree: int = 1) -> float:
    """Seconds for one vector Poisson problem on ``mesh`` (assembly + CG/GAMG solve).

    ``degree`` is the Lagrange degree of the unknowns (1 by default, whatever the mesh's
    degree; ``same_space_floor`` takes the mesh's). Above degree 1 the quadrature is exact on
    affine cells (degree 2 k on quadrilaterals and hexahedra, 2 (k - 1) on simplices), as in
    the smoother's own forms: UFL's estimate for curved cells would make the floor slower than
    it need be (Q2 hexahedra: 5.3 s against 2.6 s to assemble at 2,744 cells). Degree 1
    keeps UFL's estimate, as in the earlier results.
    """
    import dolfinx
    import dolfinx.fem.petsc
    import numpy as np
    import ufl

    start = time.perf_counter()
    d = mesh.topology.dim  # 3D: 3 components
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", degree, (d,)))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    mesh.topology.create_connectivity(d - 1, d)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    zero = dolfinx.fem.Function(V)
    bc = dolfinx.fem.dirichletbc(zero, dolfinx.fem.locate_dofs_topological(V, d - 1, facets))
    f = dolfinx.fem.Constant(mesh, np.ones(d))
    tensor_product = mesh.basix_cell().name in ("quadrilateral", "hexahedron")
    exact = 2 * degree if tensor_product else 2 * (degree - 1)
    dx = ufl.dx if degree == 1 else ufl.dx(metadata={"quadrature_degree": exact})
    problem = dolfinx.fem.petsc.LinearProblem(
        ufl.inner(ufl.grad(u), ufl.grad(v)) * dx, ufl.inner(f, v) * dx, bcs=[bc],
        petsc_options_prefix="floor_",
        petsc_options={"ksp_type": "cg", "pc_type": "gamg", "ksp_rtol": 1e-8},
    )
    problem.solve()
    from mpi4py import MPI

    return mesh.comm.allreduce(time.perf_counter() - start, op=MPI.MAX)


def same_space_floor(mesh) -> dict:
    """For an order-2 mesh, the floor in the space of the smoother's unknowns (Lagrange 2).

    The P1/Q1 floor on an order-2 mesh solves for a quarter (2D) or an eighth (3D) of the
    unknowns; this one has as many as the smoother. Empty for order 1.
    """
    degree = mesh.geometry.cmaps[0].degree
    if degree == 1:
        return {}
    poisson_floor(mesh, degree)  # compile
    return {"poisson_floor_same_space_s": poisson_floor(mesh, degree)}


def one(cell: str, n: int, linear_solver: str = "auto") -> dict:
    """Smooth one perturbed square and measure it (run in its own process)."""
    from mpi4py import MPI

    import ufl_smooth
    from ufl_smooth import gallery

    mesh = gallery.engine(n) if cell == "engine" else gallery.perturbed_square(
        n, cell, amplitude=0.3)
    poisson_floor(mesh)  # the first call may compile the forms
    floor = poisson_floor(mesh)
    floor_memory = MPI.COMM_WORLD.allreduce(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, op=MPI.SUM)
    # The paper's method: the robust default's energy stages use LU (see the README).
    result = ufl_smooth.smooth(mesh, method="paper", linear_solver=linear_solver)
    baselines = engine_baselines(mesh) if cell == "engine" else {}
    memory = MPI.COMM_WORLD.allreduce(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, op=MPI.SUM)
    return {
        "cell": cell, "n": n, "ranks": MPI.COMM_WORLD.size,
        "cells": mesh.topology.index_map(2).size_global,
        "converged": result.converged, "iterations": result.iterations,
        "linear_solver": result.linear_solver, "time_s": result.wall_time_s,
        "phases_s": result.timings, "poisson_floor_s": floor,
        "ratio_to_floor": result.wall_time_s / floor, "peak_memory_mb": memory,
        "peak_memory_after_floor_mb": floor_memory, **baselines,
    }


class KrylovLog:
    """GMRES iterations of every linear solve of the paper's stage, grouped by SNES solve.

    Installed on :class:`~ufl_smooth.problem.SmoothingProblem` for the duration of a
    measurement (a KSP monitor counts the iterations; nothing else changes).
    """

    def __init__(self):
        self.solves: list[dict] = []

    def __enter__(self):
        from ufl_smooth import problem

        self._original = original = problem.SmoothingProblem.solve
        log = self.solves

        def solve(self_problem):
            ksp = self_problem.solver.getKSP()
            counts: list[int] = []

            def monitor(ksp, its, rnorm):
                if its == 0:
                    counts.append(0)
                else:
                    counts[-1] = its

            ksp.setMonitor(monitor)
            try:
                return original(self_problem)
            finally:
                ksp.cancelMonitor()
                log.append({"ksp": ksp.getType(), "pc": ksp.getPC().getType(),
                            "iterations": counts})

        problem.SmoothingProblem.solve = solve
        return self

    def __exit__(self, *exc):
        from ufl_smooth import problem

        problem.SmoothingProblem.solve = self._original


def load() -> float:
    """The 1-minute load average (the machine is shared)."""
    return float(pathlib.Path("/proc/loadavg").read_text().split()[0])


def maxrss_mb() -> float:
    """Peak resident memory of this process so far, summed over ranks [MB]."""
    from mpi4py import MPI

    return MPI.COMM_WORLD.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                                    op=MPI.SUM)


def one_family(family: str, cells: float, method: str, linear_solver: str = "auto") -> dict:
    """Smooth one family mesh with ``method`` beside the floor (run in its own process)."""
    import warnings

    from mpi4py import MPI

    import ufl_smooth

    comm = MPI.COMM_WORLD
    start_load = load()
    start = time.perf_counter()
    mesh = build_family(family, cells)
    build_s = time.perf_counter() - start
    # a mixed mesh's floor: its nodes with every quadrilateral split in two (families.mixed)
    floor_mesh = getattr(mesh, "floor_mesh", mesh)
    poisson_floor(floor_mesh)  # the first call may compile the forms
    floor = poisson_floor(floor_mesh)
    floor_memory = maxrss_mb()
    with KrylovLog() as log, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = ufl_smooth.smooth(mesh, method=method, linear_solver=linear_solver)
    peak_memory = maxrss_mb()
    # the floor again after the run: one run of it moved by 40 % on the shared machine
    # (session 17); the ratio is against the faster of the two
    floors = [floor, poisson_floor(floor_mesh)]
    floor = min(floors)
    same_space = same_space_floor(floor_mesh)  # after: its memory must not mask ours
    if same_space:
        same_space["ratio_to_same_space_floor"] = (
            result.wall_time_s / same_space["poisson_floor_same_space_s"])
    phases = {key: comm.allreduce(value, op=MPI.MAX) for key, value in result.timings.items()}
    mixed = floor_mesh is not mesh
    return {
        "family": family, "cells": mesh.num_cells() if mixed else
        mesh.topology.index_map(mesh.topology.dim).size_global, "ranks": comm.size,
        "degree": floor_mesh.geometry.cmaps[0].degree, "method": method,
        "nodes": floor_mesh.geometry.index_map().size_global,
        "converged": bool(result.converged), "newton_steps": result.iterations,
        "linear_solves": result.linear_solves, "linear_solver": result.linear_solver,
        "krylov": log.solves, "time_s": result.wall_time_s, "build_s": build_s,
        "phases_s": phases, "poisson_floor_s": floor, "poisson_floor_runs_s": floors,
        "ratio_to_floor":
        result.wall_time_s / floor, "peak_memory_mb": peak_memory,
        "peak_memory_after_floor_mb": floor_memory, **same_space,
        "stages": [{"stage": s["stage"], "time_s": s["time_s"], "iterations": s["iterations"],
                    **({"exponents": s["exponents"]} if "exponents" in s else {})}
                   for s in result.stages],
        "worst_before": result.quality_before["worst_shape"],
        "worst_after": result.quality_after["worst_shape"],
        "quality_before": result.quality_before, "quality_after": result.quality_after,
        "nsf_ratio": result.quality_after["nsf"] / result.quality_before["nsf"],
        "load_start": start_load, "load_end": load(),
    }


def one_gmsh(family: str, cells: float) -> dict:
    """gmsh's Relocate2D and Laplace2D on one family mesh: time and quality (serial)."""
    from families import build

    from ufl_smooth.contract import QualityMeter
    from ufl_smooth.coordinates import coordinate_function
    from ufl_smooth.gmsh_optimize import gmsh_optimize
    from ufl_smooth.target import mesh_orientation

    mesh = build(family, cells)
    row = {"family": family, "cells": mesh.topology.index_map(2).size_global, "ranks": 1,
           "method": "gmsh", "load_start": load()}
    X = coordinate_function(mesh)
    before = QualityMeter(X, mesh_orientation(X))()
    for name in ("Relocate2D", "Laplace2D"):
        start = time.perf_counter()
        result = gmsh_optimize(mesh, name)
        total = time.perf_counter() - start
        Y = coordinate_function(result.mesh)
        after = QualityMeter(Y, mesh_orientation(X))()
        row[name] = {"optimize_s": result.optimize_time_s, "total_s": total,
                     "worst_after": after.worst_shape, "inverted_after": after.inverted_cells,
                     "nsf_ratio": after.nsf / before.nsf}
    row["worst_before"] = before.worst_shape
    row["load_end"] = load()
    return row


def build_family(family: str, cells: float):
    """The mesh of a 2D (``families.py``) or 3D (``families3d.py``) family."""
    from families import build
    from families3d import FAMILIES_3D, build_3d

    return build_3d(family, cells) if family in FAMILIES_3D else build(family, cells)


def family_names(names: list[str] | None) -> list[str]:
    """The families asked for: all 2D ones if none is named; ``3d`` stands for all 3D ones."""
    from families import FAMILIES
    from families3d import FAMILIES_3D

    if not names:
        return list(FAMILIES)
    return [f for name in names for f in (FAMILIES_3D if name == "3d" else [name])]


def gmsh_methods_3d(mesh) -> tuple[str, ...]:
    """gmsh's 3D optimisers that apply to ``mesh``: the tetrahedral remeshers on P1
    tetrahedra, the high-order ones on order 2, Relocate3D on all."""
    if mesh.geometry.cmaps[0].degree > 1:
        return ("Relocate3D", "HighOrder", "HighOrderElastic")
    return ("Gmsh", "Netgen", "Relocate3D") if mesh.basix_cell().name == "tetrahedron" else (
        "Relocate3D",)


def one_gmsh_3d(family: str, cells: float) -> dict:
    """gmsh's 3D optimisers on one 3D family mesh: time and our quality (serial)."""
    from ufl_smooth.contract import QualityMeter
    from ufl_smooth.coordinates import coordinate_function
    from ufl_smooth.gmsh_optimize import gmsh_optimize_3d
    from ufl_smooth.orientation import mesh_orientation

    def quality(mesh):
        X = coordinate_function(mesh)
        return QualityMeter(X, mesh_orientation(X))()

    mesh = build_family(family, cells)
    before = quality(mesh)
    row = {"family": family, "cells": mesh.topology.index_map(3).size_global, "ranks": 1,
           "method": "gmsh", "gmsh3d": list(gmsh_methods_3d(mesh)), "load_start": load(),
           "quality_before": before.as_dict(), "worst_before": before.worst_shape}
    for name in row["gmsh3d"]:
        start = time.perf_counter()
        result = gmsh_optimize_3d(mesh, name)
        total = time.perf_counter() - start
        after = quality(result.mesh)
        row[name] = {"optimize_s": result.optimize_time_s, "total_s": total,
                     "same_cells": result.same_cells,
                     "cells_after": result.mesh.topology.index_map(3).size_global,
                     "worst_after": after.worst_shape, "inverted_after": after.inverted_cells,
                     "min_angle_after": after.min_angle_deg,
                     # the NSF sums over cells: a ratio only on the same cells
                     "nsf_ratio": after.nsf / before.nsf if result.same_cells else None}
    row["load_end"] = load()
    return row


def gmsh_3d_lines(row: dict) -> list[str]:
    """One printed line per gmsh 3D optimiser of a gmsh row."""
    lines = []
    for name in row["gmsh3d"]:
        r = row[name]
        nsf = f"NSF x{r['nsf_ratio']:.3f}" if r["nsf_ratio"] is not None else (
            f"new cells: {r['cells_after']}")
        lines.append(f"{'':15s}    {row['cells']:8d}   gmsh {name}: {r['optimize_s']:.2f} s, "
                     f"worst {row['worst_before']:.3f}->{r['worst_after']:.3f}, inverted "
                     f"{row['quality_before']['inverted_cells']}->{r['inverted_after']}, "
                     f"min angle {r['min_angle_after']:.1f}, {nsf}")
    return lines


def gmsh_3d_markdown(row: dict) -> str:
    """A gmsh 3D row as one Markdown table row (the optimisers side by side)."""
    names = row["gmsh3d"]
    times = " / ".join(f"{row[n]['optimize_s']:.2f}" for n in names)
    worst = " / ".join(f"{row[n]['worst_after']:.3f} ({row[n]['inverted_after']} inv.)"
                       for n in names)
    return (f"| {row['family']} | {row['cells']:,} | 1 | gmsh {' / '.join(names)} | | | "
            f"{times} | | | | {row['worst_before']:.3f} "
            f"({row['quality_before']['inverted_cells']} inv.) -> {worst} | "
            f"{row['load_start']:.1f} |")


def engine_baselines(mesh) -> dict:
    """Laplace smoothing (to its fixed point, and to a settled NSF) and gmsh's Laplace2D."""
    from ufl_smooth.gmsh_optimize import gmsh_optimize
    from ufl_smooth.laplace import laplace_smooth

    laplace = laplace_smooth(mesh)
    return {"laplace_fixed_point_s": laplace.wall_time_s,
            "laplace_settled_nsf_s": laplace.settled_time_s,
            "laplace_inverted_cells": laplace.inverted_cells,
            "gmsh_laplace2d_s": gmsh_optimize(mesh, "Laplace2D").optimize_time_s}


def run(cell: str, n: int, ranks: int = 1, linear_solver: str = "auto",
        flag: str = "--one", extra: tuple = ()) -> dict:
    """``one`` (or ``one_family``/``one_gmsh`` by ``flag``) in a fresh process."""
    command = [sys.executable, __file__, flag, cell, str(n), *extra, linear_solver]
    if ranks > 1:
        command = [str(pathlib.Path(sys.executable).parent / "mpiexec"), "-n", str(ranks),
                   *command]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--cells", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--max-n", type=int, default=10_000, help="skip larger sizes")
    parser.add_argument("--mpi", action="store_true", help="also 2 ranks on the largest size")
    parser.add_argument("--plot", type=pathlib.Path, help="time against size (PNG)")
    parser.add_argument("--linear-solver", nargs="+", default=["auto"],
                        choices=["auto", "lu", "krylov"], help="one row per choice")
    parser.add_argument("--family", nargs="*",
                        help="the grid families (all 2D ones if no name; 3d: all 3D ones)")
    parser.add_argument("--family-cells", nargs="+", type=float, default=[1e4, 1e5])
    parser.add_argument("--methods", nargs="*", default=["robust", "paper"])
    parser.add_argument("--ranks", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--gmsh-max-cells", type=float, default=1.2e5)
    parser.add_argument("--quick", action="store_true", help="2,500 cells, one rank")
    parser.add_argument("--markdown", nargs="+", type=pathlib.Path,
                        help="print the family rows of these JSON files as a Markdown table "
                        "(with --plot: their time over the floor against cells)")
    parser.add_argument("--one", nargs=3, help=argparse.SUPPRESS)
    parser.add_argument("--one-family", nargs=4, help=argparse.SUPPRESS)
    parser.add_argument("--one-gmsh", nargs=3, help=argparse.SUPPRESS)
    parser.add_argument("--one-gmsh3d", nargs=3, help=argparse.SUPPRESS)
    parser.add_argument("--no-gmsh", dest="gmsh", action="store_false",
                        help="no gmsh rows")
    args = parser.parse_args()
    if args.one or args.one_family or args.one_gmsh or args.one_gmsh3d:
        from mpi4py import MPI

        if args.one:
            record = one(args.one[0], int(args.one[1]), args.one[2])
        elif args.one_family:
            family, cells, method, linear = args.one_family
            record = one_family(family, float(cells), method, linear)
        elif args.one_gmsh3d:
            record = one_gmsh_3d(args.one_gmsh3d[0], float(args.one_gmsh3d[1]))
        else:
            record = one_gmsh(args.one_gmsh[0], float(args.one_gmsh[1]))
        if MPI.COMM_WORLD.rank == 0:
            print(json.dumps(record))
        return
    if args.markdown:
        rows = [row for path in args.markdown for row in json.loads(path.read_text())]
        print(markdown(rows))
        print(growth_text(rows))
        if args.plot:  # the family plot of the files' rows
            plot_families(rows, args.plot)
        return
    if args.family is not None:
        family_main(args)
        return
    rows = []
    print(f"{'cell':13s} {'ranks':>5s} {'cells':>9s} {'linear solver':>20s} {'its':>4s} "
          f"{'time[s]':>8s} "
          f"{'floor[s]':>8s} {'ratio':>6s} {'mem[MB]':>8s}  phases [s]")
    for cell in args.cells:
        sizes = [n for n in SIZES[cell] if n <= args.max_n]
        mpi = args.mpi and cell != "engine"
        runs = [(n, 1) for n in sizes] + ([(sizes[-1], 2)] if mpi else [])
        for (n, ranks), linear in itertools.product(runs, args.linear_solver):
            row = run(cell, n, ranks, linear)
            rows.append(row)
            phases = " ".join(f"{k}={v:.2f}" for k, v in row["phases_s"].items())
            print(f"{cell:13s} {ranks:5d} {row['cells']:9d} {row['linear_solver']:>20s} "
                  f"{row['iterations']:4d} "
                  f"{row['time_s']:8.2f} {row['poisson_floor_s']:8.2f} "
                  f"{row['ratio_to_floor']:6.1f} {row['peak_memory_mb']:8.0f}  {phases}",
                  flush=True)
            if cell == "engine":
                print(f"{'':13s} Laplace: fixed point {row['laplace_fixed_point_s']:.2f} s "
                      f"({row['laplace_inverted_cells']} inverted), NSF settled after "
                      f"{row['laplace_settled_nsf_s']:.2f} s; gmsh Laplace2D "
                      f"{row['gmsh_laplace2d_s']:.2f} s", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    if args.plot:
        plot(rows, args.plot)


def krylov_text(row: dict) -> str:
    """GMRES iterations per Newton step of the paper's stage (``LU`` for direct solves)."""
    parts = []
    for solve in row["krylov"]:
        if solve["ksp"] == "preonly":
            parts.append(f"LU x{len(solve['iterations'])}")
        else:
            parts.append(",".join(str(i) for i in solve["iterations"]))
    return " then ".join(parts)


FAMILY_HEADER = (f"{'family':15s} {'rk':>2s} {'cells':>8s} {'method':>6s} {'conv':>4s} "
                 f"{'newton':>6s} {'time[s]':>8s} {'floor[s]':>8s} {'ratio':>6s} "
                 f"{'mem[MB]':>8s} {'mem/fl':>6s} {'worst':>13s} {'load':>4s}  GMRES per step")


def family_line(row: dict) -> str:
    """One table row of the family benchmark."""
    if row["method"] == "gmsh" and "gmsh3d" in row:
        return "\n".join(gmsh_3d_lines(row))
    if row["method"] == "gmsh":
        return "\n".join(
            f"{'':15s}    {row['cells']:8d}   gmsh {name}: {r['optimize_s']:.2f} s, worst "
            f"{row['worst_before']:.3f}->{r['worst_after']:.3f}, inverted "
            f"{r['inverted_after']}, NSF x{r['nsf_ratio']:.3f}"
            for name, r in ((n, row[n]) for n in ("Relocate2D", "Laplace2D")))
    memory_ratio = row["peak_memory_mb"] / row["peak_memory_after_floor_mb"]
    return (f"{row['family']:15s} {row['ranks']:2d} {row['cells']:8d} {row['method']:>6s} "
            f"{'yes' if row['converged'] else 'NO':>4s} {row['newton_steps']:6d} "
            f"{row['time_s']:8.2f} {row['poisson_floor_s']:8.3f} {row['ratio_to_floor']:6.1f} "
            f"{row['peak_memory_mb']:8.0f} {memory_ratio:6.2f} "
            f"{row['worst_before']:6.3f}->{row['worst_after']:.3f} {row['load_start']:4.1f}  "
            f"{krylov_text(row)}{same_space_text(row)}")


def same_space_text(row: dict) -> str:
    """The ratio to the order-2 floor (``same_space_floor``), for order-2 rows."""
    if "ratio_to_same_space_floor" not in row:
        return ""
    return (f"; same-space floor {row['poisson_floor_same_space_s']:.2f} s, ratio "
            f"{row['ratio_to_same_space_floor']:.1f}")


def family_main(args) -> None:
    """The family benchmark: every (family, size, ranks, method), each in a fresh process."""
    from families3d import FAMILIES_3D

    names = family_names(args.family)
    sizes, ranks = ([2500], [1]) if args.quick else (args.family_cells, args.ranks)
    rows = []
    print(FAMILY_HEADER, flush=True)
    for family, cells in itertools.product(names, sizes):
        for nranks, method in itertools.product(ranks, args.methods):
            try:
                row = run(family, cells, nranks, args.linear_solver[0], "--one-family",
                          (method,))
            except subprocess.CalledProcessError as error:
                print(f"{family:15s} {nranks:2d} {cells:8.0f} {method:>6s} failed: "
                      f"{error.stderr.strip().splitlines()[-1:]}", flush=True)
                continue
            rows.append(row)
            print(family_line(row), flush=True)
        flag = "--one-gmsh3d" if family in FAMILIES_3D else "--one-gmsh"
        # 2D: order 1; the mixed family's gmsh rows are bench_mixed.py's
        if cells <= args.gmsh_max_cells and family not in ("dome-q2", "mixed") and args.gmsh:
            try:
                row = run(family, cells, 1, "auto", flag)
            except subprocess.CalledProcessError as error:  # gmsh may abort (NaN in HighOrder)
                print(f"{family:15s}  1 {cells:8.0f}   gmsh failed: "
                      f"{error.stderr.strip().splitlines()[-1:]}", flush=True)
            else:
                rows.append(row)
                print(family_line(row), flush=True)
        if args.json:  # after every size: a long run keeps what it measured
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=1))
    print(growth_text(rows))
    if args.plot:
        plot_families(rows, args.plot)


def markdown(rows: list[dict]) -> str:
    """The family rows as a Markdown table (gmsh rows as their own columns)."""
    lines = ["| family | cells | ranks | method | Newton | GMRES per step | time [s] | "
             "floor [s] | ratio | peak MB (after floor) | worst shape | load |",
             "|---" * 12 + "|"]
    for row in rows:
        if row["method"] == "gmsh" and "gmsh3d" in row:
            lines.append(gmsh_3d_markdown(row))
            continue
        if row["method"] == "gmsh":
            relocate, laplace = row["Relocate2D"], row["Laplace2D"]
            lines.append(
                f"| {row['family']} | {row['cells']:,} | 1 | gmsh Relocate2D / Laplace2D | | | "
                f"{relocate['optimize_s']:.2f} / {laplace['optimize_s']:.2f} | | | | "
                f"{row['worst_before']:.3f} -> {relocate['worst_after']:.3f} "
                f"({relocate['inverted_after']} inv.) / {laplace['worst_after']:.3f} | "
                f"{row['load_start']:.1f} |")
            continue
        lines.append(
            f"| {row['family']} | {row['cells']:,} | {row['ranks']} | {row['method']} | "
            f"{row['newton_steps']}{'' if row['converged'] else ' (not converged)'} | "
            f"{krylov_text(row)} | {row['time_s']:.1f} | {row['poisson_floor_s']:.2f} | "
            f"{row['ratio_to_floor']:.1f} | {row['peak_memory_mb']:,.0f} "
            f"({row['peak_memory_after_floor_mb']:,.0f}) | {row['worst_before']:.3f} -> "
            f"{row['worst_after']:.3f} | {row['load_start']:.1f} |")
    return "\n".join(lines)


def growth_text(rows: list[dict]) -> str:
    """Exponents of time and memory against cells, smallest to largest size, per series."""
    lines = []
    series = {(r["family"], r["method"], r["ranks"]) for r in rows if r["method"] != "gmsh"}
    for family, method, ranks in sorted(series):
        chosen = sorted((r for r in rows if (r["family"], r["method"], r["ranks"]) ==
                         (family, method, ranks)), key=lambda r: r["cells"])
        a, b = chosen[0], chosen[-1]
        if b["cells"] == a["cells"]:  # one size (repeats): no growth to give
            continue
        scale = math.log(b["cells"] / a["cells"])
        lines.append(f"{family} {method} {ranks} rank(s): time ~ N^"
                     f"{math.log(b['time_s'] / a['time_s']) / scale:.2f}, memory ~ N^"
                     f"{math.log(b['peak_memory_mb'] / a['peak_memory_mb']) / scale:.2f} "
                     f"({a['cells']} -> {b['cells']} cells; the floor's time ~ N^"
                     f"{math.log(b['poisson_floor_s'] / a['poisson_floor_s']) / scale:.2f})")
    return "\n".join(lines)


def plot_families(rows: list[dict], path: pathlib.Path) -> None:
    """Log-log time over floor against cells, per family (robust solid, paper dotted).

    One rank with filled circles, 2 ranks with open squares. Of several rows of one family,
    method, rank count and size the last one is drawn (later files win); a run that did not
    converge is not drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    families = list(dict.fromkeys(r["family"] for r in rows if r["method"] != "gmsh"))
    colours = plt.get_cmap("tab10")
    markers = {1: {"marker": "o"}, 2: {"marker": "s", "markerfacecolor": "none"}}
    for k, family in enumerate(families):
        for method, style in (("robust", "-"), ("paper", ":")):
            for ranks, marker in markers.items():
                last = {r["cells"]: r for r in rows if r["family"] == family
                        and r["ranks"] == ranks and r["method"] == method and r["converged"]}
                if last:
                    cells = sorted(last)
                    ax.loglog(cells, [last[c]["ratio_to_floor"] for c in cells], ls=style,
                              color=colours(k % 10), **marker,
                              label=f"{family} ({method})" if ranks == 1 else None)
    if any(r["ranks"] == 2 for r in rows):
        ax.plot([], [], "ks", markerfacecolor="none", label="2 ranks")
    ax.axhline(10.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("cells")
    ax.set_ylabel("time / vector Poisson floor")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot(rows: list[dict], path: pathlib.Path) -> None:
    """Log-log time against cells, smoothing and the Poisson floor, per cell type."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for cell, marker in [("quadrilateral", "s"), ("triangle", "^")]:
        serial = [r for r in rows if r["cell"] == cell and r["ranks"] == 1]
        if not serial:
            continue
        cells = [r["cells"] for r in serial]
        ax.loglog(cells, [r["time_s"] for r in serial], marker=marker, label=f"{cell}: smooth")
        ax.loglog(cells, [r["poisson_floor_s"] for r in serial], marker=marker, ls="--",
                  label=f"{cell}: vector Poisson (CG + GAMG)")
    ax.set_xlabel("cells")
    ax.set_ylabel("wall time [s]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
