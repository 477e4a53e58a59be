"""Pictures of 3D meshes: the boundary surface and a clipped view, faces coloured by their cell.

Each face drawn is coloured by its cell's shape (the worst-shape figure of the contract: mean
ratio of tetrahedra, minimum corner scaled Jacobian of hexahedra), faces of inverted cells
red. Two views per mesh: the boundary faces (faces of one cell), and the mesh clipped by the
plane x = x_c through the centre of its worst cell (inverted first): the cells with centres
at x <= x_c, drawn by their outer faces, so the worst cell lies on the cut, seen from +x.
Faces are drawn straight between their corners (order-2 cells too).

Built with matplotlib's object interface (``Figure`` on an Agg canvas and mplot3d's
``Poly3DCollection``), never pyplot. The cells are gathered on rank 0, which draws.
"""

import dataclasses
import pathlib

import dolfinx
import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.io import atomic_path
from ufl_smooth.quality import inverted_cells, worst_shapes
from ufl_smooth.reference import face_cycles

DEFAULT_BOX = (12.0, 9.0)  # inches: two meshes, two views each
VIEW = {"elev": 25.0, "azim": -60.0}  # mplot3d's camera: from +x, -y, +z
INVERTED = "red"


@dataclasses.dataclass
class Solid:
    """All cells of a 3D mesh on rank 0: corners (cells, corners, 3), ids, quality, inverted."""

    corners: np.ndarray
    ids: np.ndarray  # global (input) node index of each corner, to match shared faces
    quality: np.ndarray
    inverted: np.ndarray
    cycles: np.ndarray  # each face's corners in cyclic order, (faces, face corners)

    @property
    def centres(self) -> np.ndarray:
        """Mean corner of each cell."""
        return self.corners.mean(axis=1)

    def worst(self) -> int:
        """The worst cell: an inverted one first, then the lowest shape."""
        return int(np.lexsort((self.quality, ~self.inverted))[0])

    def outer_faces(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Faces of ``cells`` that no other cell of ``cells`` shares: (polygons, their cell)."""
        keys = np.sort(self.ids[cells][:, self.cycles], axis=2).reshape(-1, self.cycles.shape[1])
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        once = counts[inverse.ravel()] == 1
        polygons = self.corners[cells][:, self.cycles].reshape(-1, self.cycles.shape[1], 3)
        owner = np.repeat(cells, len(self.cycles))
        return polygons[once], owner[once]

    def boundary(self) -> tuple[np.ndarray, np.ndarray]:
        """The boundary faces (faces of one cell) and their cells."""
        return self.outer_faces(np.arange(len(self.quality)))

    def clipped(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The outer faces of the cells whose centres lie at x <= x_c (the worst cell's)."""
        x_c = self.centres[self.worst(), 0]
        kept = np.flatnonzero(self.centres[:, 0] <= x_c)
        return (*self.outer_faces(kept), float(x_c))


def gather_solid(mesh: dolfinx.mesh.Mesh, orientation) -> Solid | None:
    """The cells of a 3D ``mesh`` on rank 0 (None elsewhere); collective."""
    X = coordinate_function(mesh)
    tdim = mesh.topology.dim
    owned = mesh.topology.index_map(tdim).size_local
    cycles = face_cycles(mesh.basix_cell())
    count = cycles.max() + 1
    nodes = X.function_space.dofmap.list[:owned, :count]
    geometry = mesh.geometry.dofmaps[0][:owned, :count]
    bad = np.zeros(owned, dtype=bool)
    bad[inverted_cells(X, orientation)] = True
    local = (X.x.array.reshape(-1, 3)[nodes], mesh.geometry.input_global_indices[geometry],
             worst_shapes(X, orientation), bad)
    pieces = mesh.comm.gather(local, root=0)
    if mesh.comm.rank != 0:
        return None
    return Solid(*(np.concatenate(p) for p in zip(*pieces, strict=True)), cycles=cycles)


def _draw(ax, polygons: np.ndarray, owner: np.ndarray, solid: Solid, bounds: np.ndarray,
          colour: bool) -> None:
    """The faces on a 3D axes, coloured by their cell's shape (or white), inverted red."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    quality = np.clip(solid.quality[owner], 0.0, 1.0)
    faces = colormaps["viridis"](quality) if colour else np.ones((len(owner), 4))
    faces[solid.inverted[owner]] = (1.0, 0.0, 0.0, 1.0)
    width = float(np.clip(0.3 * np.sqrt(2000 / max(len(owner), 1)), 0.05, 0.5))
    ax.add_collection3d(Poly3DCollection(polygons, facecolors=faces, edgecolors="k",
                                         linewidths=width))
    ax.set_xlim(bounds[0, 0], bounds[1, 0])
    ax.set_ylim(bounds[0, 1], bounds[1, 1])
    ax.set_zlim(bounds[0, 2], bounds[1, 2])
    ax.set_box_aspect(np.ptp(bounds, axis=0))
    ax.view_init(**VIEW)
    ax.set_axis_off()


def save(solids: list[Solid], path: pathlib.Path, titles, colour: bool, size, dpi) -> None:
    """Draw each mesh's boundary and clipped view, a mesh a row, and write the PNG (rank 0)."""
    points = np.concatenate([s.corners.reshape(-1, 3) for s in solids])
    bounds = np.array([points.min(axis=0), points.max(axis=0)])
    figure = Figure(figsize=size or DEFAULT_BOX, dpi=dpi, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(solids), 2, subplot_kw={"projection": "3d"}, squeeze=False)
    for (surface, cut), solid, title in zip(axes, solids, titles, strict=True):
        inverted = int(solid.inverted.sum())
        _draw(surface, *solid.boundary(), solid, bounds, colour)
        surface.set_title(f"{title}: boundary\n{inverted} inverted cells", fontsize=10)
        polygons, owner, x_c = solid.clipped()
        _draw(cut, polygons, owner, solid, bounds, colour)
        worst = solid.worst()
        cut.set_title(f"clipped at x = {x_c:.3g} (worst cell: {solid.quality[worst]:.3f})",
                      fontsize=10)
    if colour:
        mappable = ScalarMappable(Normalize(0.0, 1.0), colormaps["viridis"])
        figure.colorbar(mappable, ax=axes.ravel().tolist(), location="bottom", shrink=0.5,
                        aspect=40, label="cell shape (inverted cells red)")
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=dpi, format="png")
