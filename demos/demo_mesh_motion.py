# # Mesh motion: a rotating obstacle in a channel
#
# A 2.2 x 0.41 channel holds an elliptical obstacle (semi-axes 0.09 and 0.035, centred at
# (0.3, 0.2)); gmsh meshes it with four physical groups (inlet, outlet, walls, obstacle)
# and dolfinx reads it through `dolfinx.io.gmsh.model_to_mesh`. The obstacle then turns
# through 90 degrees in steps. At every step its boundary nodes are rotated by the
# increment with `smooth(..., boundary_displacement=u, in_place=True)`: the outer boundary
# stays where it is, the interior nodes are placed by the smoother, and the dolfinx mesh is
# updated in place, so the facet tags from gmsh stay valid. On the moved mesh we solve a
# potential-flow problem that uses those tags.
#
# What this is and is not: the obstacle's nodes are moved rigidly (each keeps its place on
# the ellipse), the channel walls, inlet and outlet are fixed, and the mesh topology never
# changes. Then the same motion again, with the nodes of the channel's walls, inlet and
# outlet sliding along them (`sliding=(WALLS, INLET, OUTLET)`): the cells round the obstacle
# can then pull the outer boundary nodes with them.
#
# What we measured (serial, 2026-12-13, on a loaded 2-core machine; the coarse run gives the same
# figures under `mpiexec -n 2`). At full size (N = 25: 12850 triangles, 6 steps of 15 degrees)
# the gmsh mesh has worst shape (mean ratio) 0.757 and smallest angle 36.8 degrees. Every step
# folds 81-87 cells next to the obstacle when its nodes are turned; every step untangles them and
# converges, with no inverted cell left. With the walls fixed the worst shape is 0.855 after the
# first step (better than gmsh's), 0.737 at 45 degrees and 0.496 at 90 degrees; the smallest
# angle falls to 18.2 degrees. With the topology fixed and the outer boundary held, the ring of
# cells round the obstacle has to shear through the whole 90 degrees: it shows as a swirl in the
# pictures, and the quality loss grows with the angle. With the walls' nodes sliding, the
# swirl reaches the walls and pulls their nodes along (by up to 0.121, off the walls by 0): the
# worst shape is 0.858, 0.755 and 0.571 at 15, 45 and 90 degrees, the smallest angle 21.6
# degrees at 90. Smoothing took 6-48 s a step (140 s in all) with the walls fixed, 10-28 s (103
# s) sliding. The coarse run (N = 11: 2547 triangles, 3 steps of 30 degrees; gmsh's worst shape
# 0.779) folds 34-39 cells a step and ends at worst shape 0.513 (walls fixed) and 0.587
# (sliding), smallest angle 18.9 and 21.9 degrees. The facet tags stay valid throughout: the
# obstacle's perimeter measured through its tag is the same to 6 digits at every step, the
# outflow through the outlet tag matches the inflow (0.4100), and the maximum speed rises from
# 1.45 (obstacle along the flow) to 4.04 (across it; a P1 value at the ellipse's tips, so it
# depends on the resolution).
#
# Set `UFL_SMOOTH_DEMO_N` for a coarse run (3 steps of 30 degrees) and `UFL_SMOOTH_OUT` for
# the output folder (default `out`).

# +
import os
import pathlib
import time

import numpy as np
from mpi4py import MPI

import ufl_smooth  # before dolfinx

# isort: split
import dolfinx
import dolfinx.fem.petsc
import gmsh
import ufl
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.tri import Triangulation

from ufl_smooth.coordinates import coordinate_function, mesh_with_coordinates
from ufl_smooth.io import gmsh_session, write_new_msh
from ufl_smooth.meshes import with_planar_geometry
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.plot import draw
from ufl_smooth.quality import count_inverted
from ufl_smooth.smooth import displace_boundary

comm = MPI.COMM_WORLD
reduced = "UFL_SMOOTH_DEMO_N" in os.environ
N = int(os.environ.get("UFL_SMOOTH_DEMO_N", "25"))  # cells across the channel, far away
STEPS = 3 if reduced else 6  # the obstacle turns 90 degrees in this many steps
out = pathlib.Path(os.environ.get("UFL_SMOOTH_OUT", "out"))
out.mkdir(parents=True, exist_ok=True)

LENGTH, HEIGHT = 2.2, 0.41
CENTRE, AXES = np.array([0.3, 0.2]), (0.09, 0.035)
FLUID, INLET, OUTLET, WALLS, OBSTACLE = 1, 2, 3, 4, 5


def log(text):
    if comm.rank == 0:
        print(text, flush=True)
# -

# ## The mesh
#
# Triangles of size `h = 0.41 / N` far away, four times finer on the obstacle.

# +
def channel(n: int) -> dolfinx.io.gmsh.MeshData:
    """The channel with the elliptical obstacle, meshed by gmsh on rank 0 and distributed."""
    h = HEIGHT / n
    partitioner = dolfinx.mesh.create_cell_partitioner(dolfinx.mesh.GhostMode.shared_facet, 2)
    with gmsh_session():
        if comm.rank == 0:
            occ = gmsh.model.occ
            box = occ.addRectangle(0, 0, 0, LENGTH, HEIGHT)
            hole = occ.addDisk(*CENTRE, 0, *AXES)
            occ.cut([(2, box)], [(2, hole)])
            occ.synchronize()
            groups = {INLET: [], OUTLET: [], WALLS: [], OBSTACLE: []}
            for _, curve in gmsh.model.getEntities(1):
                x, y, _ = occ.getCenterOfMass(1, curve)
                if np.isclose(x, 0.0):
                    groups[INLET].append(curve)
                elif np.isclose(x, LENGTH):
                    groups[OUTLET].append(curve)
                elif np.isclose(y, 0.0) or np.isclose(y, HEIGHT):
                    groups[WALLS].append(curve)
                else:
                    groups[OBSTACLE].append(curve)
            for tag, curves in groups.items():
                gmsh.model.addPhysicalGroup(1, curves, tag)
            gmsh.model.addPhysicalGroup(2, [s for _, s in gmsh.model.getEntities(2)], FLUID)
            field = gmsh.model.mesh.field
            distance = field.add("Distance")
            field.setNumbers(distance, "CurvesList", groups[OBSTACLE])
            threshold = field.add("Threshold")
            field.setNumber(threshold, "InField", distance)
            field.setNumber(threshold, "SizeMin", h / 4)
            field.setNumber(threshold, "SizeMax", h)
            field.setNumber(threshold, "DistMin", 0.02)
            field.setNumber(threshold, "DistMax", 0.2)
            field.setAsBackgroundMesh(threshold)
            for option in ("MeshSizeExtendFromBoundary", "MeshSizeFromPoints",
                           "MeshSizeFromCurvature"):
                gmsh.option.setNumber(f"Mesh.{option}", 0)
            gmsh.option.setNumber("Mesh.Algorithm", 6)
            gmsh.model.mesh.generate(2)
        return dolfinx.io.gmsh.model_to_mesh(gmsh.model, comm, 0, gdim=2,
                                            partitioner=partitioner)


data = channel(N)
mesh = data.mesh
cells = mesh.topology.index_map(2).size_global
nodes = mesh.geometry.index_map().size_global
log(f"channel mesh: {cells} triangles, {nodes} nodes")
# -

# ## The motion
#
# `rotation(angle)` is the displacement of a rotation about the obstacle's centre, for the
# points within 0.1 of it (the obstacle's nodes; the walls are 0.2 away and more) and zero
# elsewhere. `smooth` applies it to the boundary nodes only, so the interior nodes near the
# obstacle are not rotated with it: the displaced start folds cells, which the robust
# method's first stage (`untangle`) unfolds. To count those folded cells we apply the same
# displacement to a copy of the node positions first.


# +
def rotation(angle_deg: float):
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))

    def u(x):
        d = x[:2] - CENTRE[:, None]
        near = np.linalg.norm(d, axis=0) < 0.1
        rotated = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        return np.where(near, rotated - d, 0.0)

    return u


def displaced(mesh, u):
    """A copy of the mesh with its boundary nodes moved by u, and its folded cells."""
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    displace_boundary(X, u)
    return mesh_with_coordinates(X), count_inverted(X, orientation), orientation
# -

# ## The flow problem
#
# Potential flow: a velocity potential phi with -div grad phi = 0, inflow speed U = 1 through
# the inlet (grad phi . n = -1 there), phi = 0 on the outlet and no flux through the walls
# and the obstacle; the velocity is grad phi. The boundary conditions need the gmsh facet
# tags, which the in-place update keeps valid. We also check, with the tags, the
# obstacle's perimeter (a rigid motion keeps it), the fluid area and the outflow.

# +
V = dolfinx.fem.functionspace(mesh, ("Lagrange", 1))
phi_, v = ufl.TrialFunction(V), ufl.TestFunction(V)
ds = ufl.Measure("ds", domain=mesh, subdomain_data=data.facet_tags)
mesh.topology.create_connectivity(1, 2)
outlet = dolfinx.fem.locate_dofs_topological(V, 1, data.facet_tags.find(OUTLET))
bcs = [dolfinx.fem.dirichletbc(dolfinx.default_scalar_type(0.0), outlet, V)]
problem = dolfinx.fem.petsc.LinearProblem(
    ufl.inner(ufl.grad(phi_), ufl.grad(v)) * ufl.dx, -1.0 * v * ds(INLET), bcs=bcs,
    petsc_options_prefix="demo_motion_",
    petsc_options={"ksp_type": "preonly", "pc_type": "lu"})
n = ufl.FacetNormal(mesh)
one = dolfinx.fem.Constant(mesh, dolfinx.default_scalar_type(1.0))
W = dolfinx.fem.functionspace(mesh, ("DG", 0))
speed = dolfinx.fem.Function(W, name="speed")


def flow():
    """Solve on the current mesh; returns phi and its figures."""
    phi = problem.solve()
    speed.interpolate(dolfinx.fem.Expression(ufl.sqrt(ufl.inner(ufl.grad(phi), ufl.grad(phi))),
                                             W.element.interpolation_points))

    def total(form):
        return comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(form)))

    owned = speed.x.array[: W.dofmap.index_map.size_local]
    return phi, {"perimeter": total(one * ds(OBSTACLE)), "area": total(one * ufl.dx),
                 "outflow": total(ufl.dot(ufl.grad(phi), n) * ds(OUTLET)),
                 "max_speed": comm.allreduce(owned.max(initial=0.0), op=MPI.MAX)}


phi, figures = flow()
log(f"angle  0: perimeter {figures['perimeter']:.6f}, area {figures['area']:.6f}, "
    f"outflow {figures['outflow']:.4f} (inflow {HEIGHT}), max speed {figures['max_speed']:.3f}")
# -

# ## Turning the obstacle
#
# Each step moves the obstacle by the increment and smooths in place. The summary line has:
# the cells the displaced start folds (`untangle` in the stages when there are any), the
# stages of the robust method, the worst cell shape after (mean ratio, 1 for the
# equilateral triangle), the smallest angle, the smoothing time and the flow's maximum
# speed. We keep pictures of a few steps: the zoom shows the obstacle's neighbourhood.

# +
ZOOM = (CENTRE[0] - 0.14, CENTRE[0] + 0.14, CENTRE[1] - 0.14, CENTRE[1] + 0.14)
if comm.rank == 0:
    figure = Figure(figsize=(12, 8.4), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 3).ravel().tolist()
else:
    axes = [None] * 6
axes_iter = iter(axes)


def picture(title, mesh, orientation=None):
    ax = next(axes_iter)
    draw(ax, mesh, title, orientation=orientation, colour=True)  # collective
    if ax is not None:
        ax.set_xlim(*ZOOM[:2])
        ax.set_ylim(*ZOOM[2:])


picture("0 degrees (gmsh)", mesh)
increment = 90.0 / STEPS
middle = (STEPS + 1) // 2
x_gmsh = mesh.geometry.x.copy()  # the gmsh positions, for the run with sliding nodes below


def turn(sliding=False, pictures=True):
    """Turn the obstacle through 90 degrees in STEPS steps, smoothing in place; the rows."""
    rows = []
    for step in range(1, STEPS + 1):
        angle = step * increment
        u = rotation(increment)
        start_mesh, folded, orientation = displaced(mesh, u)
        if pictures and step in (1, STEPS):
            picture(f"{angle:g} degrees: obstacle moved, interior not", start_mesh, orientation)
        start = time.perf_counter()
        result = ufl_smooth.smooth(mesh, boundary_displacement=u, in_place=True,
                                   sliding=sliding, facet_tags=data.facet_tags)
        seconds = time.perf_counter() - start
        assert result.converged, f"step {step}: {result.shortfalls}"
        assert (result.stages[0]["stage"] == "untangle") == (folded > 0)
        phi, figures = flow()
        if step == 1 and pictures:
            log(f"the gmsh mesh: worst shape {result.quality_before['worst_shape']:.3f}, "
                f"min angle {result.quality_before['min_angle_deg']:.1f}")
        after = result.quality_after
        rows.append({"step": step, "angle": angle, "folded": folded, "time_s": seconds,
                     "worst_shape": after["worst_shape"], "min_angle": after["min_angle_deg"],
                     "stages": [s["stage"] for s in result.stages], **figures})
        log(f"step {step}: {angle:4.0f} deg  folded {folded:3d}  "
            f"stages {' / '.join(rows[-1]['stages'])}  worst shape {after['worst_shape']:.3f}  "
            f"min angle {after['min_angle_deg']:.1f}  {seconds:.1f} s  "
            f"| perimeter {figures['perimeter']:.6f}  outflow {figures['outflow']:.4f}  "
            f"max speed {figures['max_speed']:.3f}")
        if pictures and step in (1, middle, STEPS):
            picture(f"{angle:g} degrees: smoothed", mesh)
    return phi, rows


phi, rows = turn()
# -

# The obstacle's boundary nodes are where the rotations put them: on the ellipse turned by
# 90 degrees (its major axis is now vertical).

# +
obstacle_nodes = dolfinx.mesh.entities_to_geometry(
    mesh, 1, data.facet_tags.find(OBSTACLE)).ravel()
d = mesh.geometry.x[obstacle_nodes, :2] - CENTRE
off = np.abs((d[:, 1] / AXES[0]) ** 2 + (d[:, 0] / AXES[1]) ** 2 - 1).max(initial=0.0)
off = comm.allreduce(off, op=MPI.MAX)
log(f"obstacle nodes off the turned ellipse by at most {off:.1e} (relative)")
assert off < 1e-9
# -

# ## Output
#
# The mesh pictures (cells coloured by scaled Jacobian from 0, dark blue, to 1, yellow;
# inverted cells red), the flow at
# the final angle (the potential with its equipotential lines, and the speed per cell), and
# the final mesh as a gmsh file.

# +
mesh_png = out / "mesh_motion.png"
if comm.rank == 0:
    figure.savefig(mesh_png, dpi=100)

num_owned = mesh.topology.index_map(2).size_local
dofs = V.dofmap.list[:num_owned]
pieces = comm.gather((V.tabulate_dof_coordinates()[dofs][:, :, :2], phi.x.array[dofs],
                      speed.x.array[:num_owned]), root=0)
flow_png = out / "mesh_motion_flow.png"
if comm.rank == 0:
    corners, values, speeds = (np.concatenate(p) for p in zip(*pieces, strict=True))
    triangulation = Triangulation(corners[:, :, 0].ravel(), corners[:, :, 1].ravel(),
                                  np.arange(corners.shape[0] * 3).reshape(-1, 3))
    fig = Figure(figsize=(12, 5), layout="constrained")
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1)
    image = top.tripcolor(triangulation, values.ravel(), shading="gouraud", cmap="viridis")
    top.tricontour(triangulation, values.ravel(), levels=30, colors="k", linewidths=0.5)
    fig.colorbar(image, ax=top, label="velocity potential")
    image = bottom.tripcolor(triangulation, facecolors=speeds, cmap="magma")
    fig.colorbar(image, ax=bottom, label="speed |grad phi| (inflow 1)")
    for ax, name in ((top, "potential and equipotentials"), (bottom, "speed")):
        ax.set_aspect("equal")
        ax.set_xlim(0, LENGTH)
        ax.set_ylim(0, HEIGHT)
        ax.set_title(f"{name}, obstacle at 90 degrees")
    fig.savefig(flow_png, dpi=100)

msh = out / "mesh_motion_90.msh"
write_new_msh(mesh, msh)
log(f"wrote {mesh_png}, {flow_png} and {msh}")
log(f"total smoothing time {sum(r['time_s'] for r in rows):.1f} s over {STEPS} steps")
# -

# ## The same with sliding nodes along the walls
#
# The channel's walls, inlet and outlet are straight: their nodes may slide along them
# (`sliding=(WALLS, INLET, OUTLET)`, with the gmsh facet tags), while the obstacle's nodes
# still follow the rotation exactly. The corners of the channel (90 degrees) and the
# junctions of the physical groups stay fixed; the polish stage moves the other outer
# boundary nodes along their wall. We start again from the gmsh mesh and turn the obstacle
# in the same steps.

# +
x_fixed = mesh.geometry.x.copy()
fixed_rows = rows
mesh.geometry.x[:] = x_gmsh
log("same motion, nodes sliding along the walls, inlet and outlet:")
phi, rows = turn(sliding=(WALLS, INLET, OUTLET), pictures=False)
for fixed_row, row in zip(fixed_rows, rows, strict=True):
    log(f"{row['angle']:4.0f} deg: worst shape {fixed_row['worst_shape']:.3f} (walls fixed) -> "
        f"{row['worst_shape']:.3f} (sliding), min angle {fixed_row['min_angle']:.1f} -> "
        f"{row['min_angle']:.1f} degrees")

# The wall nodes moved along the walls and not off them; the corners did not move.
outer = dolfinx.mesh.entities_to_geometry(mesh, 1, np.concatenate(
    [data.facet_tags.find(tag) for tag in (WALLS, INLET, OUTLET)])).ravel()
x_now, x_start = mesh.geometry.x[outer, :2], x_gmsh[outer, :2]
on_wall = np.isclose(x_start, 0.0, atol=1e-12) | np.isclose(x_start, [LENGTH, HEIGHT],
                                                             atol=1e-12)
off_wall = comm.allreduce(np.abs(x_now - x_start)[on_wall].max(initial=0.0), op=MPI.MAX)
slid = comm.allreduce(np.abs(x_now - x_start).max(initial=0.0), op=MPI.MAX)
log(f"outer boundary nodes: moved up to {slid:.3g} along the walls, off them by {off_wall:.1e}")
assert off_wall <= 1e-12 and slid > 0.0
assert rows[-1]["worst_shape"] >= fixed_rows[-1]["worst_shape"]

if comm.rank == 0:
    figure = Figure(figsize=(12, 4.4), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, 2).ravel().tolist()
else:
    axes = [None] * 2
axes_iter = iter(axes)
WIDE = (0.0, 0.7, 0.0, HEIGHT)
for title, x in (("90 degrees, walls fixed", x_fixed),
                 ("90 degrees, nodes sliding along the walls", mesh.geometry.x)):
    ax = next(axes_iter)
    draw(ax, with_planar_geometry(mesh, x), title, colour=True)  # collective
    if ax is not None:
        ax.set_xlim(*WIDE[:2])
        ax.set_ylim(*WIDE[2:])
sliding_png = out / "mesh_motion_sliding.png"
if comm.rank == 0:
    figure.savefig(sliding_png, dpi=100)
log(f"wrote {sliding_png}; smoothing time with sliding {sum(r['time_s'] for r in rows):.1f} s")
# -
