# # A gmsh mesh of triangles and quadrilaterals: smooth it, fold it, untangle it
#
# Most quadrilateral meshes from gmsh are mixed: recombination leaves triangles, and a
# recombined surface next to an unstructured one gives a mesh of both. This demo meshes a
# 2 x 1 plate with a circular and an elliptical hole as two surfaces, quadrilaterals on the
# left (Frontal-Delaunay for quads, recombined) and triangles on the right, with physical
# groups, and writes it as a .msh file. Then, through the same calls as the command line
# (`ufl-smooth plate.msh -o smoothed.msh --plot plate.png`):
#
# 1. the clean mesh is smoothed with the default (robust) method, beside gmsh's own
#    Relocate2D and Laplace2D optimisers run on the same model;
# 2. the elliptical hole is turned by 60 degrees by moving its boundary nodes
#    (`boundary_displacement`), which folds the cells round it, and the folded mesh is
#    untangled and smoothed.
#
# The smoothed meshes are written as .msh files with the input's nodes, elements and
# physical groups; the pictures show the cells coloured by scaled Jacobian, inverted cells
# red, with a close-up of the worst ones.
#
# What we measured (serial, 2026-12-14, on the loaded 2-core machine; h = 0.04, 3,161 cells).
# The clean mesh: worst shape 0.716 -> 0.850 and min angle 37.7 -> 41.1 degrees with the
# default, against 0.744 / 38.3 with gmsh's Relocate2D and no change with Laplace2D; the NSF
# falls to 0.9968 of the input's (Relocate2D's 0.9959 is lower: our polish works on the worst
# cells, not on the NSF). The turn folds 53 cells; the default untangles them and smooths in
# 12.6 s, to worst shape 0.586 and min angle 22.6 degrees: with the outer boundary fixed, the
# cells round the hole shear through the turn (the picture's swirl). The coarse run (N = 11:
# 663 cells): 0.688 -> 0.821 (Relocate2D 0.709, Laplace2D 0.710), 21 cells folded by the
# turn, untangled to 0.569.
# Set `UFL_SMOOTH_DEMO_N` for a coarse run (h = 1 / N) and `UFL_SMOOTH_OUT` for the output
# folder (default `out`).

# +
import os
import pathlib

import numpy as np
from mpi4py import MPI

import ufl_smooth  # before dolfinx

# isort: split
from ufl_smooth.io import gmsh_session, read_mesh, write_mesh
from ufl_smooth.mixed import MixedField
from ufl_smooth.mixed_quality import MixedQualityMeter
from ufl_smooth.mixed_smooth import displace_boundary
from ufl_smooth.plot import before_after

N = int(os.environ.get("UFL_SMOOTH_DEMO_N", "25"))
OUT = pathlib.Path(os.environ.get("UFL_SMOOTH_OUT", "out"))
ELLIPSE = (1.5, 0.5, 0.25, 0.1)  # centre x, y and semi-axes
TURN_DEG = 60.0
comm = MPI.COMM_WORLD
if comm.rank == 0:
    OUT.mkdir(parents=True, exist_ok=True)
# -

# ## The gmsh model
#
# Two rectangles sharing the line x = 1, each with a hole, fragmented so that their meshes
# conform. Only the left surface is recombined. The mesh is finer near the holes (a distance
# field). gmsh's optimisers run on this model too (they need its geometry), each from the
# mesh as generated.

# +
def plate_model(gmsh, h: float) -> None:
    occ = gmsh.model.occ
    cx, cy, a, b = ELLIPSE
    left = occ.cut([(2, occ.addRectangle(0, 0, 0, 1, 1))],
                   [(2, occ.addDisk(0.5, 0.5, 0, 0.2, 0.2))])[0]
    right = occ.cut([(2, occ.addRectangle(1, 0, 0, 1, 1))],
                    [(2, occ.addDisk(cx, cy, 0, a, b))])[0]
    occ.fragment(left, right)
    occ.synchronize()
    surfaces = sorted(gmsh.model.getEntities(2), key=lambda e: occ.getCenterOfMass(*e)[0])
    gmsh.model.addPhysicalGroup(2, [surfaces[0][1]], 1, "quadrilaterals")
    gmsh.model.addPhysicalGroup(2, [surfaces[1][1]], 2, "triangles")
    holes = {"circle": [], "ellipse": [], "walls": []}
    for _, curve in gmsh.model.getEntities(1):
        x, y, _ = occ.getCenterOfMass(1, curve)
        inside = 0.05 < x < 1.95 and 0.05 < y < 0.95 and abs(x - 1) > 1e-9
        holes["walls" if not inside else "circle" if x < 1 else "ellipse"].append(curve)
    for tag, (name, curves) in enumerate(holes.items(), start=10):
        gmsh.model.addPhysicalGroup(1, curves, tag, name)
    field = gmsh.model.mesh.field
    distance = field.add("Distance")
    field.setNumbers(distance, "CurvesList", holes["circle"] + holes["ellipse"])
    threshold = field.add("Threshold")
    field.setNumber(threshold, "InField", distance)
    for key, value in {"SizeMin": h / 2, "SizeMax": h, "DistMin": 0.02, "DistMax": 0.3}.items():
        field.setNumber(threshold, key, value)
    field.setAsBackgroundMesh(threshold)
    for key in ("MeshSizeExtendFromBoundary", "MeshSizeFromPoints", "MeshSizeFromCurvature"):
        gmsh.option.setNumber(f"Mesh.{key}", 0)
    gmsh.model.mesh.setAlgorithm(2, surfaces[0][1], 8)
    gmsh.model.mesh.setRecombine(2, surfaces[0][1])
    gmsh.model.mesh.generate(2)


def mesh_files(h: float) -> dict:
    """plate.msh and gmsh's optimised copies (rank 0 writes); name -> path."""
    paths = {name: OUT / f"plate-{name}.msh" for name in ("gmsh", "Relocate2D", "Laplace2D")}
    if comm.rank == 0:
        with gmsh_session() as gmsh:
            plate_model(gmsh, h)
            gmsh.write(str(paths["gmsh"]))
            for method in ("Relocate2D", "Laplace2D"):
                gmsh.model.mesh.clear()  # each from the mesh as generated (the same again)
                gmsh.model.mesh.generate(2)
                gmsh.model.mesh.optimize(method, niter=10)
                gmsh.write(str(paths[method]))
    comm.barrier()
    return paths


def quality(mesh) -> dict:
    field = MixedField(mesh)
    figures = MixedQualityMeter(field)()
    field.destroy()
    return figures


paths = mesh_files(1.0 / N)
source = read_mesh(paths["gmsh"])
mesh = source.mesh
if comm.rank == 0:
    print(f"{paths['gmsh']}: {mesh.num_cells()} cells ({' + '.join(mesh.cell_names())})")
# -

# ## 1. The clean mesh, beside gmsh's optimisers
#
# The contract of the default method: a valid input comes back valid, with no higher NSF
# and no worse worst cell (mean ratio on triangles, min scaled Jacobian on quadrilaterals).

# +
result = ufl_smooth.smooth(mesh, strict=True)
write_mesh(source, result.mesh, OUT / "plate-smoothed.msh")
before_after(mesh, result.mesh, OUT / "gmsh_mixed_clean.png", colour=True,
             titles=("gmsh", "ufl-smooth (robust)"))
rows = {"gmsh (input)": quality(mesh), "ufl-smooth": quality(result.mesh)}
for method in ("Relocate2D", "Laplace2D"):  # gmsh renumbers: read its result as a new mesh
    rows[f"gmsh {method}"] = quality(read_mesh(paths[method]).mesh)
# -

# ## 2. The ellipse turned by 60 degrees
#
# Only the ellipse's boundary nodes are moved (rigidly); the interior is left where it was,
# so the cells next to the hole fold. The default method untangles them first.

# +
def turn_ellipse(x):
    cx, cy, a, b = ELLIPSE
    dx, dy = x[0] - cx, x[1] - cy
    on = np.abs((dx / a) ** 2 + (dy / b) ** 2 - 1.0) < 1e-6
    t = np.radians(TURN_DEG)
    return np.where(on, [np.cos(t) * dx - np.sin(t) * dy - dx,
                         np.sin(t) * dx + np.cos(t) * dy - dy], 0.0)


turned = ufl_smooth.smooth(mesh, boundary_displacement=turn_ellipse, strict=True)
write_mesh(source, turned.mesh, OUT / "plate-turned-smoothed.msh")
field = MixedField(mesh)  # the folded start, for the picture: the turn alone
displace_boundary(field, turn_ellipse)
folded = mesh.with_positions(field.parts)
field.destroy()
before_after(folded, turned.mesh, OUT / "gmsh_mixed_turned.png", colour=True,
             titles=(f"ellipse turned by {TURN_DEG:g} degrees", "untangled and smoothed"))
rows[f"turned {TURN_DEG:g} deg (folded)"] = quality(folded)
rows[f"turned {TURN_DEG:g} deg: untangled"] = quality(turned.mesh)
# -

# ## The figures

# +
lines = ["| mesh | inverted | worst shape | min angle [deg] | NSF / input's |",
         "|---|---|---|---|---|"]
nsf0 = rows["gmsh (input)"].nsf
for name, q in rows.items():
    valid = q.inverted_cells == 0  # a folded mesh has no shape or NSF to speak of
    lines.append(f"| {name} | {q.inverted_cells} | " + (
        f"{q.worst_shape:.3f} | {q.min_angle_deg:.1f} | {q.nsf / nsf0:.4f} |" if valid
        else "folded | | |"))
lines.append(f"\nthe turn: untangled and smoothed in {turned.wall_time_s:.1f} s "
             f"({', '.join(s['stage'] for s in turned.stages)})")
table = "\n".join(lines)
if comm.rank == 0:
    print(table)
    (OUT / "gmsh_mixed.md").write_text(table + "\n")
assert result.inverted_cells_after == 0 and turned.inverted_cells_after == 0
assert rows["ufl-smooth"].worst_shape >= rows["gmsh (input)"].worst_shape
# -
