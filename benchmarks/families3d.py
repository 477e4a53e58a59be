"""The 3D grid families of ``bench_scaling.py --family``, each built at about a given cell count.

Every builder takes the wanted number of cells and returns a dolfinx mesh on COMM_WORLD
(the gallery's 3D builders, sized):

- ``cube-hex``: the perturbed unit cube in hexahedra (``gallery.perturbed_cube``, interior
  nodes moved by up to 0.2 of the spacing: valid);
- ``cube-tet``: the perturbed unit cube in Kuhn tetrahedra (six a cube, amplitude 0.15:
  valid);
- ``duct``: the curved duct, a hexahedral TFI of the swan swept and bent
  (``gallery.curved_duct``): **folded** (inverted cells inside) from 11 nodes a side on;
- ``solid-tet``: gmsh's tetrahedral mesh of a block with a cylindrical hole
  (``gallery.solid_with_hole``);
- ``cube-hex-q2``: ``cube-hex`` with degree-2 (27-node) cells;
- ``solid-tet-p2``: ``solid-tet`` with degree-2 (10-node) cells, gmsh's curved nodes on the
  hole.
"""

import math

from ufl_smooth import gallery

FAMILIES_3D = ("cube-hex", "cube-tet", "duct", "solid-tet", "cube-hex-q2", "solid-tet-p2")
AMPLITUDE = {"hexahedron": 0.2, "tetrahedron": 0.15}  # of the spacing: no fold
SOLID_VOLUME = 2.0 - math.pi * 0.25**2
SOLID_TETS_PER_H3 = 7.5  # gmsh's tetrahedra per volume h^-3 for this solid (measured)


def _side(cells: float, per_cube: int = 1) -> int:
    """Corners per side of an n^3 grid of about ``cells`` cells (``per_cube`` cells a cube)."""
    return max(3, round((cells / per_cube) ** (1 / 3)) + 1)


def cube(cells: float, cell: str, order: int = 1):
    """The perturbed unit cube of about ``cells`` cells."""
    n = _side(cells, 6 if cell == "tetrahedron" else 1)
    return gallery.perturbed_cube(n, cell, AMPLITUDE[cell], order=order)


def duct(cells: float):
    """The curved (folded) duct of about ``cells`` hexahedra."""
    return gallery.curved_duct(_side(cells))


def solid(cells: float, order: int = 1):
    """The block with a hole in gmsh tetrahedra, about ``cells`` cells."""
    return gallery.solid_with_hole((SOLID_TETS_PER_H3 * SOLID_VOLUME / cells) ** (1 / 3), order)


BUILDERS_3D = {
    "cube-hex": lambda c: cube(c, "hexahedron"),
    "cube-tet": lambda c: cube(c, "tetrahedron"),
    "duct": duct,
    "solid-tet": solid,
    "cube-hex-q2": lambda c: cube(c, "hexahedron", order=2),
    "solid-tet-p2": lambda c: solid(c, order=2),
}


def build_3d(family: str, cells: float):
    """The mesh of the 3D ``family`` with about ``cells`` cells."""
    if family not in BUILDERS_3D:
        raise ValueError(f"unknown 3D family {family!r}; choose from {', '.join(FAMILIES_3D)}")
    return BUILDERS_3D[family](cells)


__all__ = ["FAMILIES_3D", "build_3d"]
