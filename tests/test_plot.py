"""--plot pictures: sized by the domain and --dpi, a close-up of the worst cells, curved edges."""

import os
import pathlib
import struct
import subprocess
import sys

import numpy as np
import pytest
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.cli import main
from ufl_smooth.gallery import structured_quads
from ufl_smooth.io import write_new_msh
from ufl_smooth.meshes import create_mesh
from ufl_smooth.plot import SAMPLES_PER_EDGE, before_after, gather_cells, zoom_window

# Three nodes of a 5:1 channel moved past their neighbours: a cluster of inverted cells.
MOVES = ((24, 5, 1.6, 0.0), (26, 4, -1.4, 0.3), (25, 6, 0.2, -1.5))


def channel(nx=51, ny=11, moves=MOVES):
    """A 5 x 1 channel of squares, with interior nodes moved by (dx, dy) grid spacings."""
    X, Y = np.meshgrid(np.linspace(0, 5, nx), np.linspace(0, 1, ny), indexing="xy")
    x = np.stack([X.ravel(), Y.ravel()], axis=1)
    h = 5 / (nx - 1)
    for i, j, dx, dy in moves:
        x[j * nx + i] += (dx * h, dy * h)
    return create_mesh(MPI.COMM_WORLD, structured_quads(nx, ny), x, "quadrilateral")


def png_size(path) -> tuple[int, int]:
    data = pathlib.Path(path).read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    name = str(tmp_path_factory.mktemp("plot")) if MPI.COMM_WORLD.rank == 0 else None
    return pathlib.Path(MPI.COMM_WORLD.bcast(name))


@pytest.mark.mpi
def test_pixel_size_follows_dpi_and_domain(folder):
    mesh = channel()
    size = MPI.COMM_WORLD.size
    paths = [folder / f"channel{size}-{dpi}.png" for dpi in (50, 100)]
    for path, dpi in zip(paths, (50, 100), strict=True):
        before_after(mesh, mesh, path, colour=True, dpi=dpi)
    fixed = folder / f"channel{size}-fixed.png"
    before_after(mesh, mesh, fixed, size=(6, 3), dpi=40)
    MPI.COMM_WORLD.barrier()
    (w50, h50), (w100, h100) = map(png_size, paths)
    assert abs(w100 - 2 * w50) <= 2 and abs(h100 - 2 * h50) <= 2
    assert w50 > 1.5 * h50  # a wide domain makes a wide picture
    square = gallery.perturbed_square(6)
    before_after(square, square, folder / f"square{size}.png", dpi=50)
    MPI.COMM_WORLD.barrier()
    w, h = png_size(folder / f"square{size}.png")
    assert w / h < w50 / h50  # ... and a square one a squarer picture
    assert png_size(fixed) == (240, 120)
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]


@pytest.mark.mpi
def test_close_up_shows_the_inverted_cluster():
    cells, clean = gather_cells(channel()), gather_cells(channel(moves=()))  # collective
    if MPI.COMM_WORLD.rank != 0:
        assert cells is None and clean is None
        return
    assert cells.inverted.sum() >= 3
    xmin, ymin, xmax, ymax = zoom_window(cells)
    assert np.isclose(xmax - xmin, ymax - ymin) and xmax - xmin < 0.8  # domain: 5 x 1
    centres = cells.centres[cells.inverted]
    inside = (centres >= (xmin, ymin)).all(axis=1) & (centres <= (xmax, ymax)).all(axis=1)
    assert inside.sum() >= 3
    xmin, ymin, xmax, ymax = zoom_window(clean)
    assert 0 <= xmin and xmax <= 5 and 0 <= ymin and ymax <= 1  # kept inside the domain


def _areas(outlines):
    x, y = outlines[..., 0], outlines[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["annulus", "annulus-quads"])
def test_order_two_cells_are_drawn_curved(folder, name):
    """The sampled outlines of the P2 annulus enclose nearly its exact area, far closer than
    the corner polygons do, and the picture is drawn."""
    mesh = gallery.BUILDERS[name](n=4, order=2)
    cells = gather_cells(mesh)
    path = folder / f"{name}{MPI.COMM_WORLD.size}-p2.png"
    before_after(mesh, mesh, path, titles=(f"{name}, order 2", "again"), colour=True)
    MPI.COMM_WORLD.barrier()
    assert png_size(path)[0] > 0
    if MPI.COMM_WORLD.rank == 0:
        exact = np.pi * (1 - 0.5**2)
        corners = cells.outlines[:, ::SAMPLES_PER_EDGE]
        curved_error = abs(np.abs(_areas(cells.outlines)).sum() - exact)
        straight_error = abs(np.abs(_areas(corners)).sum() - exact)
        assert curved_error < 0.05 * straight_error


@pytest.mark.serial
def test_no_global_matplotlib_state(tmp_path):
    """Importing and drawing (2D and 3D) keep the caller's backend, and pyplot is never
    imported."""
    script = f"""
import sys
import matplotlib
backend = matplotlib.get_backend()
import ufl_smooth.plot
from ufl_smooth import gallery
mesh = gallery.perturbed_square(5)
ufl_smooth.plot.before_after(mesh, mesh, {str(tmp_path / "p.png")!r}, dpi=30)
cube = gallery.perturbed_cube(3)
ufl_smooth.plot.before_after(cube, cube, {str(tmp_path / "c.png")!r}, dpi=30)
assert matplotlib.get_backend() == backend == "svg", (backend, matplotlib.get_backend())
assert "matplotlib.pyplot" not in sys.modules
print("ok")
"""
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env=os.environ | {"MPLBACKEND": "svg"}, timeout=300)
    assert run.returncode == 0 and run.stdout == "ok\n", run.stderr
    width, height = png_size(tmp_path / "p.png")  # fits the default box (12 x 8 in) at 30 dpi
    assert width <= 360 and height <= 240 and max(width / 360, height / 240) > 0.99


@pytest.mark.mpi
def test_unwritable_picture_fails_on_every_rank(folder):
    mesh = gallery.perturbed_square(5)
    with pytest.raises(OSError, match="output folder does not exist"):
        before_after(mesh, mesh, folder / "no-such-folder" / "p.png")


@pytest.mark.mpi
def test_cli_plot_size_and_dpi(folder):
    size = MPI.COMM_WORLD.size
    source, out, plot = (folder / f"cli{size}{s}" for s in (".msh", "-out.msh", ".png"))
    write_new_msh(gallery.swan(11), source)
    assert main([str(source), "-o", str(out), "-q", "--plot", str(plot),
                 "--plot-size", "6x4.5", "--dpi", "50"]) == 0
    MPI.COMM_WORLD.barrier()
    assert png_size(plot) == (300, 225)


# ---------------------------------------------------------------------------------------------
# 3D: the boundary surface and a view clipped through the worst cell (ufl_smooth.plot3d)


@pytest.mark.mpi
@pytest.mark.parametrize(("cell", "order", "faces_per_square"),
                         [("hexahedron", 1, 1), ("tetrahedron", 1, 2), ("tetrahedron", 2, 2)])
def test_3d_boundary_and_clipped_views(folder, cell, order, faces_per_square):
    """The boundary view has the cube's 6 (n - 1)^2 squares (two triangles each for Kuhn
    tetrahedra), all on the cube's faces; the clipped view cuts through the worst cell, which
    is the inverted one and is drawn red; the picture has the asked size."""
    from ufl_smooth.coordinates import coordinate_function
    from ufl_smooth.orientation import mesh_orientation
    from ufl_smooth.plot3d import gather_solid
    from ufl_smooth.quality import count_inverted

    n = 5
    mesh = gallery.perturbed_cube(n, cell, 0.15, order=order, folds=1 if order == 1 else 0)
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    inverted = count_inverted(X, orientation)
    assert (inverted > 0) == (order == 1)
    solid = gather_solid(mesh, orientation)
    path = folder / f"solid-{cell}{order}-{MPI.COMM_WORLD.size}.png"
    before_after(mesh, mesh, path, colour=True, size=(6, 5), dpi=40)
    MPI.COMM_WORLD.barrier()
    assert png_size(path) == (240, 200)
    if MPI.COMM_WORLD.rank != 0:
        assert solid is None
        return
    assert len(solid.quality) == mesh.topology.index_map(3).size_global
    polygons, owner = solid.boundary()
    assert len(polygons) == 6 * (n - 1) ** 2 * faces_per_square
    on_a_side = np.any(np.all(np.isclose(polygons, 0.0) | np.isclose(polygons, 1.0), axis=1),
                       axis=1)
    assert on_a_side.all()
    cut, cut_owner, x_c = solid.clipped()
    worst = solid.worst()
    assert worst in cut_owner and x_c == pytest.approx(solid.centres[worst, 0])
    assert np.all(solid.centres[cut_owner, 0] <= x_c)
    assert solid.inverted[worst] == (inverted > 0)


@pytest.mark.mpi
def test_cli_plot_of_a_3d_mesh(folder):
    size = MPI.COMM_WORLD.size
    source, out, plot = (folder / f"cli3d{size}{s}" for s in (".msh", "-out.msh", ".png"))
    write_new_msh(gallery.perturbed_cube(5, "tetrahedron", 0.15, folds=2), source)
    assert main([str(source), "-o", str(out), "-q", "--plot", str(plot),
                 "--plot-size", "6x4.5", "--dpi", "50"]) == 0
    MPI.COMM_WORLD.barrier()
    assert png_size(plot) == (300, 225)


def _mixed_strip(fold: bool):
    """[0, 4] x [0, 2] in unit squares: quadrilaterals left of x = 2, triangles right of it;
    with ``fold`` the interior node (2, 1) moved to (3.6, 1), past its neighbour (3, 1)."""
    from ufl_smooth.mixed import create_mixed_mesh

    x = np.array([[i, j] for j in range(3) for i in range(5)], dtype=float)
    if fold:
        x[7] = [3.6, 1.0]
    corners = [(j * 5 + i, j * 5 + i + 1, (j + 1) * 5 + i + 1, (j + 1) * 5 + i)
               for j in range(2) for i in range(4)]
    quads = np.array([c for c in corners if c[0] % 5 < 2])
    triangles = np.array([t for a, b, c, d in corners if a % 5 >= 2
                          for t in ((a, b, c), (a, c, d))])
    return create_mixed_mesh(MPI.COMM_WORLD, x, {"quadrilateral": quads,
                                                 "triangle": triangles}, 1)


@pytest.mark.mpi
@pytest.mark.parametrize("fold", [False, True])
def test_mixed_mesh_cells_and_picture(folder, fold):
    """All parts' cells reach rank 0, the inverted ones marked as quality counts them."""
    from ufl_smooth.mixed import MixedField
    from ufl_smooth.plot import gather_mixed_cells
    from ufl_smooth.quality import count_inverted

    mesh = _mixed_strip(fold)
    field = MixedField(mesh)
    inverted = sum(count_inverted(X, o) for X, o in zip(field.parts, field.orientations,
                                                         strict=True))
    field.destroy()
    cells = gather_mixed_cells(mesh)
    path = folder / f"mixed-{fold}-{MPI.COMM_WORLD.size}.png"
    before_after(mesh, mesh, path, colour=True)
    if MPI.COMM_WORLD.rank == 0:
        assert len(cells.quality) == 4 + 8
        assert int(cells.inverted.sum()) == inverted and (inverted > 0) == fold
        # outlines in cycle order, a triangle's padding adds nothing: the shoelace areas
        x, y = cells.outlines[..., 0], cells.outlines[..., 1]
        areas = 0.5 * (x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1)
        if not fold:
            assert np.allclose(np.sort(np.abs(areas)), [0.5] * 8 + [1.0] * 4)
        assert np.isclose(abs(areas.sum()), 8.0)  # signed: folded or not, the domain's area
        assert png_size(path)[0] > 100
