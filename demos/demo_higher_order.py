# # Second-order elements: swan, chevron and a curved annulus
#
# The paper uses nine-node quadrilaterals and six-node triangles as well as linear elements
# (Section 4). With ufl-smooth the unknown is the coordinate field itself, so a degree-2
# mesh moves its mid-edge and centre nodes too, while every boundary node stays where it is,
# the mid-edge nodes on the annulus's circles included. This demo smooths each grid at two
# resolutions and both orders and tabulates the NSF (Eq. 45, by quadrature on the curved
# cells) and the iterations; it writes `higher_order.md`, `higher_order.png` and the
# smoothed order-2 meshes.

# +
import os
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.io import write_new_msh
from ufl_smooth.plot import before_after

out = pathlib.Path(os.environ.get("UFL_SMOOTH_OUT", "out"))
out.mkdir(parents=True, exist_ok=True)
reduced = "UFL_SMOOTH_DEMO_N" in os.environ
GRIDS = {  # name: (builder(n, order), coarse and fine resolutions)
    "swan": (gallery.swan, (11, 21)),
    "chevron": (gallery.chevron, (11, 20)),
    "annulus (quads)": (lambda n, order: gallery.annulus(n, order, "quadrilateral"), (4, 8)),
    "annulus (triangles)": (lambda n, order: gallery.annulus(n, order, "triangle"), (4, 8)),
}
# -

# Smooth every grid at both resolutions and orders.

# +
rows = []
for name, (build, sizes) in GRIDS.items():
    for n in sizes[:1] if reduced else sizes:
        for order in (1, 2):
            mesh = build(n, order)
            result = ufl_smooth.smooth(mesh)
            # Not asserted: the coarse Q2 chevron converges to a mesh with 2 folded cells at
            # its concave corner, and the table should show it.
            rows.append({"grid": name, "n": n, "order": order, "converged": result.converged,
                         "inverted_after": result.inverted_cells_after,
                         "cells": mesh.topology.index_map(2).size_global,
                         "nodes": mesh.geometry.index_map().size_global,
                         "inverted_before": result.inverted_cells_before,
                         "iterations": result.iterations, "nsf": result.nsf_history[-1],
                         "time_s": result.wall_time_s, "history": result.residual_history})
            if order == 2 and result.converged:
                stem = name.split()[0] + ("_tri" if "triangles" in name else "")
                write_new_msh(result.mesh, out / f"{stem}_p2_{n}_smoothed.msh")
                if MPI.COMM_WORLD.size == 1 and n == sizes[0]:
                    before_after(mesh, result.mesh, out / f"{stem}_p2.png",
                                 titles=(f"{name}, order 2", "smoothed"))
# -

# The table: NSF and iterations against element order and refinement.

# +
lines = ["| grid | n | order | cells | nodes | inverted before / after | converged | iterations "
         "| NSF | time [s] |", "|---" * 10 + "|"]
lines += [f"| {r['grid']} | {r['n']} | {r['order']} | {r['cells']} | {r['nodes']} | "
          f"{r['inverted_before']} / {r['inverted_after']} | {r['converged']} | "
          f"{r['iterations']} | {r['nsf']:.4f} | {r['time_s']:.2f} |" for r in rows]
table = "\n".join(lines) + "\n"
if MPI.COMM_WORLD.rank == 0:
    (out / "higher_order.md").write_text(table)
    print(table)
# -

# Residual histories, order 1 dashed and order 2 solid.

# +
if MPI.COMM_WORLD.rank == 0:
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for r in rows:
        h = r["history"]
        ax.semilogy([v / h[0] for v in h], "-" if r["order"] == 2 else "--",
                    label=f"{r['grid']} n={r['n']} P{r['order']}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("||F|| / ||F0||")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "higher_order.png", dpi=120)
    plt.close(fig)
    print(f"wrote {out / 'higher_order.md'} and {out / 'higher_order.png'}")
# -
