"""The grid families of ``bench_scaling.py --family``, each built at about a given cell count.

Every builder takes the wanted number of cells and returns a dolfinx mesh on COMM_WORLD:

- ``dome``: the unit square mapped to x = s, y = t (1.5 - 0.5 cos 2 pi s), Q1 (graded: the
  cells are three times taller in the middle than at the sides);
- ``boundary-layer``: a quarter annulus (radii 1 and 2), radial spacing growing
  geometrically from a first cell 1/100 of the mean radial spacing;
- ``engine``: the paper's multi-block engine grid (``gallery.engine``);
- ``holes``: a 2 x 1 plate with two circular holes, unstructured quadrilaterals recombined
  by gmsh (Frontal-Delaunay for quads, blossom full-quad recombination);
- ``perturbed``: the perturbed unit square of ``gallery.perturbed_square`` (amplitude 0.2, valid);
- ``mixed``: the same plate with the holes, recombined quadrilaterals on its left half and
  triangles on its right (gmsh), a mixed mesh (``ufl_smooth.mixed.MixedMesh``; its
  ``floor_mesh`` is the same nodes with every quadrilateral split in two, for the floor);
- ``dome-q2``: the dome with degree-2 (curved) cells.
"""

import math

import numpy as np
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.meshes import create_mesh, structured_quads

FAMILIES = ("dome", "boundary-layer", "engine", "holes", "perturbed", "mixed", "dome-q2")
WALL_RATIO = 100.0  # mean radial spacing / first radial spacing of the boundary layer


def _side(cells: float) -> int:
    """Corners per side of a square grid of about ``cells`` cells."""
    return max(3, round(math.sqrt(cells)) + 1)


def dome_nodes(mx: int, my: int) -> np.ndarray:
    """The dome's nodes on an mx x my grid (x fastest)."""
    s, t = np.meshgrid(np.linspace(0, 1, mx), np.linspace(0, 1, my), indexing="xy")
    return np.stack([s.ravel(), (t * (1.5 - 0.5 * np.cos(2 * np.pi * s))).ravel()], axis=1)


def dome(cells: float, order: int = 1):
    """The graded dome grid, about ``cells`` cells (of degree ``order``)."""
    n = _side(cells)
    m = order * (n - 1) + 1
    return create_mesh(MPI.COMM_WORLD, structured_quads(n, n, order), dome_nodes(m, m),
                       "quadrilateral", order)


def wall_ratio_growth(n: int, ratio: float = WALL_RATIO) -> float:
    """q with h0 (1 + q + ... + q^(n-1)) = 1 for h0 = 1 / (n ratio): the radial growth factor."""
    h0, low, high = 1.0 / (n * ratio), 1.0 + 1e-12, 2.0
    for _ in range(200):  # bisection on the monotone sum
        q = 0.5 * (low + high)
        if h0 * (q**n - 1) / (q - 1) > 1.0:
            high = q
        else:
            low = q
    return 0.5 * (low + high)


def boundary_layer(cells: float):
    """The stretched quarter annulus, about ``cells`` cells, first radial cell 1/100 of mean."""
    n = _side(cells)
    q = wall_ratio_growth(n - 1)
    spacing = q ** np.arange(n - 1)
    r = 1.0 + np.concatenate([[0.0], np.cumsum(spacing / spacing.sum())])
    theta = np.linspace(0.0, np.pi / 2, n)
    R, Th = np.meshgrid(r, theta, indexing="xy")  # x fastest: along the radius
    x = np.stack([(R * np.cos(Th)).ravel(), (R * np.sin(Th)).ravel()], axis=1)
    return create_mesh(MPI.COMM_WORLD, structured_quads(n, n), x, "quadrilateral", 1)


def engine(cells: float):
    """The engine grid, about ``cells`` cells (14.5 (n - 1)^2 cells for n nodes per side)."""
    return gallery.engine(max(5, round(math.sqrt(cells / 14.5)) + 1))


HOLES = [(0.55, 0.5, 0.2), (1.4, 0.45, 0.25)]
HOLES_AREA = 2.0 - sum(math.pi * r * r for _, _, r in HOLES)


def _holes_geometry(gmsh, h: float) -> None:
    occ = gmsh.model.occ
    disks = [(2, occ.addDisk(x, y, 0.0, r, r)) for x, y, r in HOLES]
    occ.cut([(2, occ.addRectangle(0.0, 0.0, 0.0, 2.0, 1.0))], disks)
    occ.synchronize()
    for name, value in {"Algorithm": 8, "RecombineAll": 1, "RecombinationAlgorithm": 3,
                        "MeshSizeMax": h, "MeshSizeMin": h, "MeshSizeFromCurvature": 0}.items():
        gmsh.option.setNumber(f"Mesh.{name}", value)


def holes(cells: float):
    """The plate with two holes in unstructured recombined quadrilaterals, about ``cells``."""
    h = math.sqrt(1.09 * HOLES_AREA / cells)  # gmsh gives about 1.09 area / h^2 quads
    return gallery._gmsh_mesh("holes", lambda gmsh: _holes_geometry(gmsh, h), "quadrilateral",
                              1, MPI.COMM_WORLD)


def perturbed(cells: float):
    """The perturbed unit square (amplitude 0.2 of the spacing: valid), about ``cells`` cells."""
    return gallery.perturbed_square(_side(cells), "quadrilateral", amplitude=0.2)


def _mixed_geometry(gmsh, h: float) -> None:
    occ = gmsh.model.occ
    halves = [occ.cut([(2, occ.addRectangle(x0, 0.0, 0.0, 1.0, 1.0))],
                      [(2, occ.addDisk(x, y, 0.0, r, r))])[0]
              for x0, (x, y, r) in zip((0.0, 1.0), HOLES, strict=True)]
    occ.fragment(*halves)
    occ.synchronize()
    left, right = sorted(gmsh.model.getEntities(2), key=lambda e: occ.getCenterOfMass(*e)[0])
    gmsh.model.mesh.setAlgorithm(2, left[1], 8)
    gmsh.model.mesh.setRecombine(2, left[1])
    gmsh.model.mesh.setAlgorithm(2, right[1], 6)
    for name, value in {"MeshSizeMax": h, "MeshSizeMin": h, "MeshSizeFromCurvature": 0}.items():
        gmsh.option.setNumber(f"Mesh.{name}", value)


def mixed(cells: float):
    """The plate with two holes, quadrilaterals left and triangles right, about ``cells``."""
    import pathlib

    from ufl_smooth.io import gmsh_session
    from ufl_smooth.io.mixed_msh import mixed_model_arrays
    from ufl_smooth.mixed import create_mixed_mesh

    comm = MPI.COMM_WORLD
    # gmsh gives about 1.09 quads and 2.3 triangles per h^2 of area
    areas = [1.0 - math.pi * r * r for _, _, r in HOLES]
    h = math.sqrt((1.09 * areas[0] + 2.3 * areas[1]) / cells)
    x = parts = triangles = None
    if comm.rank == 0:
        with gmsh_session() as gmsh:
            gmsh.model.add("mixed")
            _mixed_geometry(gmsh, h)
            gmsh.model.mesh.generate(2)
            _, x, parts, _ = mixed_model_arrays(gmsh, pathlib.Path("mixed family"))
        quads = parts["quadrilateral"]  # gmsh's order: round the cell
        triangles = np.concatenate([parts["triangle"], quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    mesh = create_mixed_mesh(comm, x, parts, 1)
    mesh.floor_mesh = create_mesh(comm, triangles, x, "triangle", 1)
    return mesh


def build(family: str, cells: float):
    """The mesh of ``family`` with about ``cells`` cells."""
    builders = {"dome": dome, "boundary-layer": boundary_layer, "engine": engine,
                "holes": holes, "perturbed": perturbed, "mixed": mixed,
                "dome-q2": lambda c: dome(c, order=2)}
    if family not in builders:
        raise ValueError(f"unknown family {family!r}; choose from {', '.join(FAMILIES)}")
    return builders[family](cells)


__all__ = ["FAMILIES", "build"]
