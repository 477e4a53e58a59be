# # Reproducing the paper: six grids, Table 1, Table 2 and Figures 4-17
#
# Hansen, Zardecki, Greening and Bos smooth six grids (Section 7): three quadrilateral TFI
# grids from Knupp and Steinberg's "Rogue's gallery" (a rectangular horseshoe, a chevron and
# the folded swan), a multi-block engine cross-section, 100 random points triangulated by
# Delaunay, and a degraded Triangle mesh of Lake Superior. This demo builds them
# (`ufl_smooth.gallery`), smooths them with the default settings, and compares with Laplace
# smoothing run to its fixed point and with gmsh's own optimisers. It writes
#
# - `table1.md`: NSF after each iteration, ours beside the paper's;
# - `table2.md`: time and NSF of Laplace, FEM and gmsh's optimisers;
# - `figNN-MM_<grid>.png`: each grid before and after (Figures 4-15), `fig17_laplace.png`
#   (Laplace on the horseshoe, FEM beside it) and `laplace_<grid>.png` for the other grids
#   where Laplace folds, `fig16_convergence.png` (residual histories);
# - the smoothed meshes as `.msh`.
#
# Our grids are not the paper's (its dimensions are not given), so the numbers differ; the
# tables print ours beside the paper's.

# +
import os
import pathlib

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.gmsh_optimize import METHODS, gmsh_optimize
from ufl_smooth.io import write_new_msh
from ufl_smooth.laplace import laplace_smooth
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.plot import before_after
from ufl_smooth.quality import SmoothnessFunctional, count_inverted, summary

out = pathlib.Path(os.environ.get("UFL_SMOOTH_OUT", "out"))
out.mkdir(parents=True, exist_ok=True)
reduced = "UFL_SMOOTH_DEMO_N" in os.environ  # CI runs every grid at a small size
serial = MPI.COMM_WORLD.size == 1
# -

# The grids, with the paper's figure numbers and its Table 1 and Table 2 rows.

# +
GRIDS = {  # name: (resolution, reduced resolution, figures)
    "horseshoe": (11, 7, (4, 5)),
    "chevron": (20, 11, (6, 7)),
    "swan": (21, 11, (8, 9)),
    "engine": (40, 10, (10, 11)),
    "random-delaunay": (100, 50, (12, 13)),
    "lake-superior": (1, 1, (14, 15)),
}
PAPER_TABLE1 = {
    "horseshoe": [1.0000, 0.9370, 0.8591, 0.8514, 0.8507, 0.8506],
    "chevron": [1.0000, 0.9993, 0.9299, 0.9272, 0.9257, 0.9257],
    "swan": [1.0000, 0.9063, 0.8766, 0.8760, 0.8762, 0.8762],
    "random-delaunay": [1.0000, 0.5738, 0.5738, 0.5738, 0.5738, 0.5738],
    "lake-superior": [1.0000, 0.9117, 0.9116, 0.9116, 0.9116, 0.9116],
    "engine": [1.0000, 0.9928, 0.9946, 0.9950, 0.9950, 0.9950],
}
PAPER_TABLE2 = {  # (Laplace ms, FEM ms, Laplace NSF, FEM NSF); None: Laplace folded
    "horseshoe": (None, 5265, None, 0.8507),
    "chevron": (None, 4297, None, 0.9257),
    "swan": (None, 4687, None, 0.8762),
    "random-delaunay": (15, 156, 0.9512, 0.5738),
    "lake-superior": (31, 469, 0.9949, 0.9117),
    "engine": (2173, 147_100, 1.0270, 0.9950),
}


def build(name):
    full, small, _ = GRIDS[name]
    return gallery.PAPER_GRIDS[name](small if reduced else full)


def nsf_and_inverted(mesh, reference):
    """NSF of ``mesh`` relative to ``reference`` and its inverted cells (the input's sense)."""
    X0, X = coordinate_function(reference), coordinate_function(mesh)
    inverted = count_inverted(X, mesh_orientation(X0))
    return SmoothnessFunctional(X).value() / SmoothnessFunctional(X0).value(), inverted


# -

# Smooth every grid (FEM), then run the baselines on the same input.

# +
rows = {}
for name in GRIDS:
    mesh = build(name)
    fem = ufl_smooth.smooth(mesh, method="paper")
    assert fem.converged and fem.inverted_cells_after == 0, name
    # The paper's own settings: ghosts at distance delta normal to the boundary (quads),
    # Eq. 31's neighbour rule (triangles).
    paper_settings = ({"target": "paper-triangle"} if mesh.basix_cell().name == "triangle"
                      else {"ghost": "spacing"})
    as_paper = ufl_smooth.smooth(mesh, method="paper", max_it=100, **paper_settings)
    laplace = laplace_smooth(mesh)
    optimisers = {}
    for method in METHODS:
        result = gmsh_optimize(mesh, method)
        optimisers[method] = (result.optimize_time_s, *nsf_and_inverted(result.mesh, mesh))
    rows[name] = {"mesh": mesh, "fem": fem, "as_paper": as_paper, "laplace": laplace,
                  "gmsh": optimisers,
                  "quality": summary(coordinate_function(fem.mesh),
                                     mesh_orientation(coordinate_function(mesh)))}
    write_new_msh(fem.mesh, out / f"{name}_smoothed.msh")
    if MPI.COMM_WORLD.rank == 0:
        cells = mesh.topology.index_map(2).size_global
        print(f"{name:16s} {cells:6d} cells: FEM {fem.iterations} its {fem.wall_time_s:.2f} s "
              f"NSF {fem.nsf_history[-1]:.4f}; Laplace {laplace.iterations} sweeps, "
              f"{laplace.inverted_cells} inverted", flush=True)
# -

# ## Table 1: NSF after each iteration
#
# Column k is the NSF after k - 1 iterations, as in the paper (column 1 is the input).
# Our swan starts folded, so its first iterations are Picard steps (marked p; r is a
# rejected Newton step); the triangle grids use the `equilateral` target by default, which
# does not depend on X: one linear solve. A second row per grid uses the paper's settings:
# ghost cells at distance delta normal to the boundary (`ghost="spacing"`) for the quads,
# Eq. 31's rule with g12 = sqrt(g11 g22)/2 (`target="paper-triangle"`) for the triangles.

# +
def _table1_row(label, result, cells=""):
    ours = ([1.0] + result.nsf_history[1:])[:6]
    if not result.converged:
        return f"| | | {label} | not converged ({result.inverted_cells_after} inverted) |"
    steps = "".join(s[0] for s in result.steps)
    return (f"| | {cells} | {label} | " + " | ".join(f"{v:.4f}" for v in ours)
            + " |" * (7 - len(ours)) + f" {result.nsf_history[-1]:.4f} | "
            f"{result.iterations} {steps} |")


def table1():
    lines = ["| grid | cells | source | " + " | ".join(str(k) for k in range(1, 7))
             + " | final | iterations |", "|---" * 11 + "|"]
    for name, row in rows.items():
        fem, paper_like = row["fem"], row["as_paper"]
        cells = row["mesh"].topology.index_map(2).size_global
        setting = "paper-triangle" if fem.target == "equilateral" else "spacing ghosts"
        lines.append(f"| {name} " + _table1_row(f"ours, default ({fem.target})", fem, cells)[2:])
        lines.append(_table1_row(f"ours, paper's settings ({setting})", paper_like))
        lines.append("| | | paper | " + " | ".join(f"{v:.4f}" for v in PAPER_TABLE1[name])
                     + f" | {PAPER_TABLE1[name][-1]:.4f} | |")
    return "\n".join(lines) + "\n"


# -

# ## Table 2: time and NSF, Laplace against FEM, and gmsh's optimisers
#
# Laplace is point Jacobi to its fixed point; its time and NSF are taken where the NSF had
# reached its final value to four significant figures. A folded result has no NSF ("folded").
# Times are wall-clock seconds on this machine, ms in the paper (Pentium, 2.2 GHz).

# +
def table2():
    header = ("| grid | Laplace ms | FEM ms | Laplace NSF | FEM NSF | "
              + " | ".join(f"gmsh {m} ms / NSF" for m in METHODS) + " | paper Laplace / FEM ms |"
              " paper Laplace / FEM NSF |")
    lines = [header, "|---" * (7 + len(METHODS)) + "|"]
    for name, row in rows.items():
        fem, lap = row["fem"], row["laplace"]
        folded = lap.inverted_cells > 0
        lap_ms = "folded" if folded else f"{1e3 * lap.settled_time_s:.0f}"
        lap_nsf = f"folded ({lap.inverted_cells})" if folded else f"{lap.nsf_history[-1]:.4f}"
        gmsh_cells = [f"{1e3 * t:.0f} / " + (f"folded ({inv})" if inv else f"{nsf:.4f}")
                      for t, nsf, inv in row["gmsh"].values()]
        p = PAPER_TABLE2[name]
        lines.append(
            f"| {name} | {lap_ms} | {1e3 * fem.wall_time_s:.0f} | {lap_nsf} | "
            f"{fem.nsf_history[-1]:.4f} | " + " | ".join(gmsh_cells)
            + f" | {p[0] or '–'} / {p[1]} | {p[2] or '–'} / {p[3]} |"
        )
    return "\n".join(lines) + "\n"


if MPI.COMM_WORLD.rank == 0:
    (out / "table1.md").write_text(table1())
    (out / "table2.md").write_text(table2())
    print(table1())
    print(table2())
# -

# ## Figures 4-15 and 17, and Figure 16

# +
if serial:
    for name, row in rows.items():
        first, second = GRIDS[name][2]
        before_after(row["mesh"], row["fem"].mesh, out / f"fig{first:02d}-{second:02d}_{name}.png",
                     titles=(f"{name}: input", f"FEM, NSF {row['fem'].nsf_history[-1]:.4f}"))
    # Figure 17 is Laplace on the horseshoe; the other grids where Laplace folds get theirs.
    for name, row in rows.items():
        lap = row["laplace"]
        if name != "horseshoe" and lap.inverted_cells == 0:
            continue
        path = out / ("fig17_laplace.png" if name == "horseshoe" else f"laplace_{name}.png")
        before_after(row["fem"].mesh, lap.mesh, path,
                     titles=(f"{name}: FEM", f"Laplace ({lap.iterations} sweeps)"),
                     orientation=mesh_orientation(coordinate_function(row["mesh"])))
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for name, row in rows.items():
        history = row["fem"].residual_history
        ax.semilogy([h / history[0] for h in history], marker="o", label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel("||F|| / ||F0||")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig16_convergence.png", dpi=120)
    plt.close(fig)
if MPI.COMM_WORLD.rank == 0:
    print(f"wrote {out / 'table1.md'}, {out / 'table2.md'} and the figures in {out}/")
# -

# ## Quality of the smoothed grids

# +
if MPI.COMM_WORLD.rank == 0:
    for name, row in rows.items():
        q = row["quality"]
        print(f"{name:16s} min angle {q['min_angle_deg']:6.2f} deg, min scaled Jacobian "
              f"{q['min_scaled_jacobian']:.3f}, inverted {q['inverted_cells']}")
# -
