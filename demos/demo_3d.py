# # Three dimensions: a folded duct and a block with a hole
#
# The same `smooth()` on hexahedra and tetrahedra (docs/method.md section 7): the curved
# duct, whose sections turn from the square into the swan and back (a hexahedral TFI that
# folds inside), and a gmsh tetrahedral block with a cylindrical hole, clean, with a few
# interior vertices pushed across a neighbour, and of order 2 with gmsh's curved nodes. The
# demo tabulates each mesh's quality before and after (`3d.md`), draws the distribution of
# the cell shapes (`3d.png`) and writes the smoothed meshes (`*_smoothed.msh`).

# +
import os
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.io import write_new_msh
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import worst_shapes

out = pathlib.Path(os.environ.get("UFL_SMOOTH_OUT", "out"))
out.mkdir(parents=True, exist_ok=True)
reduced = "UFL_SMOOTH_DEMO_N" in os.environ
h = 0.3 if reduced else 0.15
MESHES = {  # name: builder
    "curved duct (Q1)": lambda: gallery.curved_duct(11, nz=5 if reduced else 11),
    "block with hole (P1)": lambda: gallery.solid_with_hole(h),
    "block with hole, folded (P1)": lambda: gallery.solid_with_hole(0.2 if reduced else h,
                                                                   folds=4),
    "block with hole (P2)": lambda: gallery.solid_with_hole(0.4 if reduced else 0.25, order=2),
}
# -

# Smooth every mesh with the default robust method and keep the figures.


# +
def shapes(mesh):
    """Every cell's shape (tetrahedra: mean ratio; hexahedra: scaled Jacobian), all ranks."""
    X = coordinate_function(mesh)
    values = worst_shapes(X, mesh_orientation(X))
    return np.concatenate(mesh.comm.allgather(values))


rows, histograms = [], {}
for name, build in MESHES.items():
    mesh = build()
    result = ufl_smooth.smooth(mesh)
    before, after = result.quality_before, result.quality_after
    rows.append({"mesh": name, "cells": mesh.topology.index_map(3).size_global,
                 "converged": result.converged, "before": before, "after": after,
                 "time_s": result.wall_time_s})
    histograms[name] = (shapes(mesh), shapes(result.mesh))
    stem = name.split(" (")[0].replace(",", "").replace(" ", "_")
    write_new_msh(result.mesh, out / f"{stem}_{name[-3:-1].lower()}_smoothed.msh")
# -

# The table: inverted cells, worst shape, minimum dihedral angle and NSF, before and after.

# +
lines = ["| mesh | cells | inverted before / after | worst shape before / after | "
         "min dihedral [deg] before / after | NSF after / before | converged | time [s] |",
         "|---" * 8 + "|"]
for r in rows:
    b, a = r["before"], r["after"]
    lines.append(f"| {r['mesh']} | {r['cells']} | {b['inverted_cells']} / {a['inverted_cells']} "
                 f"| {b['worst_shape']:.3f} / {a['worst_shape']:.3f} | "
                 f"{b['min_angle_deg']:.1f} / {a['min_angle_deg']:.1f} | "
                 f"{a['nsf'] / b['nsf']:.4f} | {r['converged']} | {r['time_s']:.1f} |")
table = "\n".join(lines) + "\n"
if MPI.COMM_WORLD.rank == 0:
    (out / "3d.md").write_text(table)
    print(table)
# -

# The cell shapes before (grey) and after (blue); negative values are inverted cells.

# +
if MPI.COMM_WORLD.rank == 0:
    fig, axes = plt.subplots(1, len(histograms), figsize=(4 * len(histograms), 3.2))
    for ax, (name, (before, after)) in zip(axes, histograms.items(), strict=True):
        bins = np.linspace(min(before.min(), 0.0), 1.0, 41)
        ax.hist(before, bins=bins, color="0.7", label="input")
        ax.hist(after, bins=bins, histtype="step", color="C0", linewidth=1.5, label="smoothed")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("mean ratio" if "P" in name[-3:] else "scaled Jacobian")
    axes[0].set_ylabel("cells")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "3d.png", dpi=120)
    plt.close(fig)
    print(f"wrote {out / '3d.md'} and {out / '3d.png'}")
# -
