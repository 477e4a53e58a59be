"""Pictures of meshes: cells coloured by scaled Jacobian, inverted cells red, worst cells close up.

The figures are built with matplotlib's object interface (``Figure`` on an Agg canvas), never
pyplot: importing or calling this module changes no global matplotlib state (a notebook keeps
its backend). The figure follows the domain's aspect ratio; each mesh gets a full view and a
close-up of its worst cells (inverted first, then lowest scaled Jacobian). Higher-order cells
are drawn with their curved edges, sampled from the cell's own Lagrange map.

The cell outlines are gathered on rank 0, which draws; other ranks draw nothing. 3D meshes are
drawn by :mod:`ufl_smooth.plot3d` (the boundary surface and a clipped view).
"""

import dataclasses
import functools
import pathlib

import basix
import dolfinx
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.io import atomic_path, on_rank_zero
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import inverted_cells, scaled_jacobians
from ufl_smooth.reference import corner_cycle

SAMPLES_PER_EDGE = 8  # segments of a curved (order >= 2) edge
ZOOM_CELLS = 3  # the close-up shows up to this many of the worst cells (those near the worst)
ZOOM_REACH = 6.0  # ... within this many worst-cell sizes of the worst cell
ZOOM_COLOUR = "magenta"
DEFAULT_BOX = (12.0, 8.0)  # inches: the default figure fits in this box
TITLE_HEIGHT, COLORBAR_HEIGHT, MARGIN = 0.6, 0.8, 0.3  # inches


@functools.cache
def outline_weights(cell: basix.CellType, degree: int) -> np.ndarray:
    """Weights W, (points, nodes): W @ (cell's nodes) is its outline, counter-clockwise.

    The points run along the reference cell's edges (``corner_cycle`` order); for degree 1 they
    are the corners, for higher degrees ``SAMPLES_PER_EDGE`` points per edge of the cell's
    Lagrange map (basix's equispaced points, dolfinx's geometry order), so curved edges show.
    """
    element = basix.create_element(
        basix.ElementFamily.P, cell, degree, basix.LagrangeVariant.equispaced
    )
    corners = basix.geometry(cell)[corner_cycle(cell)]
    samples = 1 if degree == 1 else SAMPLES_PER_EDGE
    t = np.arange(samples)[:, None] / samples
    points = np.vstack([(1 - t) * a + t * b
                        for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True)])
    weights = element.tabulate(0, points)[0, :, :, 0]
    weights[np.abs(weights) < 1e-14] = 0.0
    return weights


@dataclasses.dataclass
class Cells:
    """All cells of a mesh on rank 0: outlines (cells, points, 2), quality, inverted mask."""

    outlines: np.ndarray
    quality: np.ndarray
    inverted: np.ndarray

    @property
    def centres(self) -> np.ndarray:
        """Centre of each cell's bounding box (repeated outline points do not move it)."""
        return 0.5 * (self.outlines.min(axis=1) + self.outlines.max(axis=1))

    @property
    def sizes(self) -> np.ndarray:
        """Diagonal of each cell's bounding box."""
        return np.linalg.norm(np.ptp(self.outlines, axis=1), axis=1)

    def bounds(self) -> np.ndarray:
        """(xmin, ymin, xmax, ymax) of all outlines."""
        points = self.outlines.reshape(-1, 2)
        return np.concatenate([points.min(axis=0), points.max(axis=0)])

    def worst(self, count: int) -> np.ndarray:
        """Indices of the ``count`` worst cells: inverted ones first, then by scaled Jacobian."""
        return np.lexsort((self.quality, ~self.inverted))[:count]


def gather_cells(mesh: dolfinx.mesh.Mesh, orientation=None) -> Cells | None:
    """The cells of ``mesh`` on rank 0 (None elsewhere); collective.

    ``orientation`` (per owned cell) defaults to the mesh's own, see ``mesh_orientation``.
    """
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X) if orientation is None else orientation
    num_owned = mesh.topology.index_map(2).size_local
    nodes = X.x.array.reshape(-1, 2)[X.function_space.dofmap.list[:num_owned]]
    weights = outline_weights(mesh.basix_cell(), mesh.geometry.cmaps[0].degree)
    outlines = np.einsum("pn,cni->cpi", weights, nodes)
    bad = np.zeros(num_owned, dtype=bool)
    bad[inverted_cells(X, orientation)] = True
    pieces = mesh.comm.gather((outlines, scaled_jacobians(X, orientation), bad), root=0)
    if mesh.comm.rank != 0:
        return None
    return Cells(*(np.concatenate(p) for p in zip(*pieces, strict=True)))


def gather_mixed_cells(mesh, sign: float | None = None) -> Cells | None:
    """The cells of all parts of a mixed mesh (``ufl_smooth.mixed.MixedMesh``) on rank 0.

    ``sign`` is the orientation of valid cells (default: the mesh's own). A triangle's outline
    is padded to a quadrilateral's length by repeating its last point.
    """
    sign = mesh.sign if sign is None else sign
    parts = [gather_cells(part, np.full(part.topology.index_map(2).size_local, sign))
             for part in mesh.parts]
    if mesh.comm.rank != 0:
        return None
    length = max(p.outlines.shape[1] for p in parts)
    outlines = [np.concatenate([p.outlines, np.repeat(p.outlines[:, -1:], length
                                                      - p.outlines.shape[1], axis=1)], axis=1)
                for p in parts]
    return Cells(np.concatenate(outlines), np.concatenate([p.quality for p in parts]),
                 np.concatenate([p.inverted for p in parts]))


def zoom_window(cells: Cells) -> np.ndarray:
    """(xmin, ymin, xmax, ymax), a square round the worst cells and some of their neighbours.

    It holds the worst cell and, when that is inverted, up to ``ZOOM_CELLS - 1`` inverted
    cells nearest to it (within ``ZOOM_REACH`` of its sizes), with a margin of 1.5 cell
    sizes; it is moved inside the domain's bounding box where it fits.
    """
    bounds = cells.bounds()
    extent = bounds[2:] - bounds[:2]
    worst = cells.worst(1)[0]
    near = np.array([worst])
    if cells.inverted[worst]:
        others = np.flatnonzero(cells.inverted)
        distance = np.linalg.norm(cells.centres[others] - cells.centres[worst], axis=1)
        order = np.argsort(distance, kind="stable")[:ZOOM_CELLS]
        # a cluster, not folds far apart (the window would show half the domain)
        near = others[order[distance[order] <= ZOOM_REACH * cells.sizes[worst]]]
    points = cells.outlines[near].reshape(-1, 2)
    low, high = points.min(axis=0), points.max(axis=0)
    half = 0.5 * np.max(high - low) + 1.5 * np.median(cells.sizes[near])
    half = min(half, 0.5 * np.max(extent))
    centre = np.where(2 * half < extent,
                      np.clip(0.5 * (low + high), bounds[:2] + half, bounds[2:] - half),
                      0.5 * (bounds[:2] + bounds[2:]))
    return np.concatenate([centre - half, centre + half])


def _line_width(count: int, zoom: bool) -> float:
    return 0.8 if zoom else float(np.clip(0.3 * np.sqrt(2000 / max(count, 1)), 0.1, 0.6))


def draw_cells(ax, cells: Cells, colour: bool = False, zoom: bool = False) -> PolyCollection:
    """Draw the cells on ``ax``: filled by scaled Jacobian (``colour``) or white; inverted red."""
    width = _line_width(len(cells.quality), zoom)
    collection = PolyCollection(cells.outlines, edgecolors="k", linewidths=width)
    if colour:
        collection.set_array(np.clip(cells.quality, 0.0, 1.0))
        collection.set_cmap("viridis")
        collection.set_clim(0.0, 1.0)
    else:
        collection.set_facecolor("white")
    ax.add_collection(collection)
    if cells.inverted.any():
        ax.add_collection(PolyCollection(cells.outlines[cells.inverted], facecolors="red",
                                         edgecolors="darkred", linewidths=2 * width))
    ax.set_aspect("equal")
    return collection


def _full_view(ax, cells: Cells, title: str, colour: bool, window: np.ndarray):
    collection = draw_cells(ax, cells, colour)
    xmin, ymin, xmax, ymax = cells.bounds()
    pad = 0.01 * max(xmax - xmin, ymax - ymin)
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    if cells.inverted.any():  # rings, so that tiny inverted cells show at full scale
        centres = cells.centres[cells.inverted]
        ax.plot(centres[:, 0], centres[:, 1], "o", markersize=9, markerfacecolor="none",
                markeredgecolor="red", markeredgewidth=1.2)
    ax.add_patch(Rectangle(window[:2], *(window[2:] - window[:2]), fill=False,
                           edgecolor=ZOOM_COLOUR, linewidth=1.2))
    ax.set_axis_off()
    ax.set_title(f"{title}\n{int(cells.inverted.sum())} inverted cells", fontsize=10)
    return collection


def _close_up(ax, cells: Cells, colour: bool, window: np.ndarray) -> None:
    draw_cells(ax, cells, colour, zoom=True)
    ax.set_xlim(window[0], window[2])
    ax.set_ylim(window[1], window[3])
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_edgecolor(ZOOM_COLOUR)
        spine.set_linewidth(1.5)
    worst = cells.worst(1)[0]
    ax.set_title(f"close-up\nworst cell: {cells.quality[worst]:.3f}", fontsize=10)


def layout(aspect: float, box: tuple[float, float], colour: bool) -> tuple[str, tuple]:
    """The arrangement of two meshes' full views and close-ups that fits ``box`` best.

    ``aspect`` is the domain's width / height. Returns the arrangement ('rows': a mesh a row,
    full view then close-up; 'columns': a mesh a column; 'strip': all four in one row), the
    one whose full views come out largest, and the size in inches of the largest figure of
    that shape (with room for titles and the colour bar) that fits in ``box``.
    """
    aspect = float(np.clip(aspect, 1 / 20, 20))
    # (width, height) in panel units, panel rows, area of a full view, of a close-up
    shapes = {"rows": (aspect + 1, 2.0, 2, aspect), "strip": (2 * (aspect + 1), 1.0, 1, aspect),
              "columns": (2.0, 1 / aspect + 1, 2, 1 / aspect)}
    best = None
    for name, (width, height, rows, full) in shapes.items():
        spare = rows * TITLE_HEIGHT + (COLORBAR_HEIGHT if colour else 0.0) + MARGIN
        scale = min((box[0] - MARGIN) / width, (box[1] - spare) / height)
        if scale <= 0:
            continue
        score = scale**2 * (full + 0.25)  # the full view matters most
        size = (scale * width + MARGIN, scale * height + spare)
        if best is None or score > best[0]:
            best = (score, name, size)
    if best is None:
        return "rows", box
    return best[1], best[2]


def before_after(before: dolfinx.mesh.Mesh, after: dolfinx.mesh.Mesh, path, titles=None,
                 orientation=None, colour=False, size=None, dpi=120) -> None:
    """Save the two meshes, each with a close-up of its worst cells, as a PNG (collective).

    3D meshes get their boundary and a view clipped through the worst cell instead
    (:mod:`ufl_smooth.plot3d`). Mixed triangle/quadrilateral meshes
    (``ufl_smooth.mixed.MixedMesh``) are drawn with all their parts (``orientation``: the
    input's sign, default its own).

    ``orientation`` is the input's, per cell (it decides which cells count as inverted in
    both). ``size`` is (width, height) in inches: by default the figure fits in
    ``DEFAULT_BOX`` with the domain's aspect ratio; ``dpi`` is the resolution, so the PNG is
    ``size * dpi`` pixels.
    """
    titles = titles or ("input", "smoothed")
    if hasattr(before, "parts"):  # a mixed mesh
        sign = before.sign if orientation is None else orientation
        meshes = [gather_mixed_cells(before, sign), gather_mixed_cells(after, sign)]
        on_rank_zero(before.comm, lambda: _save(meshes, pathlib.Path(path), titles, colour,
                                                size, dpi))
        return
    if orientation is None:
        orientation = mesh_orientation(coordinate_function(before))
    if before.topology.dim == 3:  # the boundary and a clipped view (ufl_smooth.plot3d)
        from ufl_smooth import plot3d

        solids = [plot3d.gather_solid(before, orientation),
                  plot3d.gather_solid(after, orientation)]
        on_rank_zero(before.comm, lambda: plot3d.save(solids, pathlib.Path(path), titles,
                                                      colour, size, dpi))
        return
    meshes = [gather_cells(before, orientation), gather_cells(after, orientation)]
    # Rank 0 draws and writes; an error there (say, a full disk) is raised on every rank.
    on_rank_zero(before.comm, lambda: _save(meshes, pathlib.Path(path), titles, colour, size,
                                            dpi))


def _save(meshes: list[Cells], path: pathlib.Path, titles, colour: bool, size, dpi) -> None:
    """Draw and write the picture of ``before_after`` (rank 0)."""
    xmin, ymin, xmax, ymax = np.vstack([m.bounds() for m in meshes]).T
    aspect = (xmax.max() - xmin.min()) / max(ymax.max() - ymin.min(), 1e-300)
    arrangement, figsize = layout(aspect, size or DEFAULT_BOX, colour)
    figure = Figure(figsize=size or figsize, dpi=dpi, layout="constrained")
    FigureCanvasAgg(figure)
    if arrangement == "rows":
        axes = figure.subplots(2, 2, width_ratios=[aspect, 1]).tolist()
    elif arrangement == "columns":
        axes = figure.subplots(2, 2, height_ratios=[1 / aspect, 1]).T.tolist()
    else:
        flat = figure.subplots(1, 4, width_ratios=[aspect, 1, aspect, 1])
        axes = [flat[:2].tolist(), flat[2:].tolist()]
    collection = None
    for (full, close), cells, title in zip(axes, meshes, titles, strict=True):
        window = zoom_window(cells)
        collection = _full_view(full, cells, title, colour, window)
        _close_up(close, cells, colour, window)
    if colour:
        figure.colorbar(collection, ax=sum(axes, []), location="bottom", shrink=0.5,
                        aspect=40, label="scaled Jacobian (inverted cells red)")
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=dpi, format="png")


def draw(ax, mesh: dolfinx.mesh.Mesh, title: str, orientation=None, colour=False) -> int:
    """Draw the mesh on ``ax`` (rank 0; collective); returns the number of inverted cells there.

    ``orientation`` (per owned cell) defaults to the mesh's own, see ``mesh_orientation``;
    ``colour`` fills the cells by scaled Jacobian (0 to 1).
    """
    cells = gather_cells(mesh, orientation)
    if cells is None:
        return 0
    draw_cells(ax, cells, colour)
    ax.autoscale_view()
    ax.set_axis_off()
    ax.set_title(f"{title}\n{int(cells.inverted.sum())} inverted cells")
    return int(cells.inverted.sum())
