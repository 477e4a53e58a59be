"""Pictures of meshes: cells coloured by scaled Jacobian, inverted cells red (matplotlib).

The cell polygons are gathered on rank 0, which draws; other ranks draw nothing.
"""

import pathlib

import dolfinx
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from ufl_smooth.coordinates import coordinate_function  # noqa: E402
from ufl_smooth.io import atomic_path  # noqa: E402
from ufl_smooth.orientation import mesh_orientation  # noqa: E402
from ufl_smooth.quality import inverted_cells, scaled_jacobians  # noqa: E402
from ufl_smooth.reference import corner_cycle  # noqa: E402


def _gathered_cells(mesh: dolfinx.mesh.Mesh, orientation) -> tuple | None:
    """(corner polygons, scaled Jacobians, inverted mask) of all cells, on rank 0."""
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X) if orientation is None else orientation
    num_owned = mesh.topology.index_map(2).size_local
    polygons = X.x.array.reshape(-1, 2)[X.function_space.dofmap.list[:num_owned]]
    polygons = polygons[:, corner_cycle(mesh.basix_cell())]
    bad = np.zeros(num_owned, dtype=bool)
    bad[inverted_cells(X, orientation)] = True
    pieces = mesh.comm.gather((polygons, scaled_jacobians(X, orientation), bad), root=0)
    if mesh.comm.rank != 0:
        return None
    return tuple(np.concatenate(p) for p in zip(*pieces, strict=True))


def draw(ax, mesh: dolfinx.mesh.Mesh, title: str, orientation=None, colour=False) -> int:
    """Draw the mesh on ``ax`` (rank 0); returns the number of inverted cells there.

    ``orientation`` (per owned cell) defaults to the mesh's own, see ``mesh_orientation``;
    ``colour`` fills the cells by scaled Jacobian (0 to 1).
    """
    gathered = _gathered_cells(mesh, orientation)
    if gathered is None:
        return 0
    polygons, quality, bad = gathered
    cells = PolyCollection(polygons, edgecolors="k", linewidths=0.3)
    if colour:
        cells.set_array(np.clip(quality, 0.0, 1.0))
        cells.set_cmap("viridis")
        cells.set_clim(0.0, 1.0)
    else:
        cells.set_facecolor("white")
    ax.add_collection(cells)
    if bad.any():
        ax.add_collection(PolyCollection(polygons[bad], facecolors="red", edgecolors="k",
                                         linewidths=0.3))
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(f"{title}\n{bad.sum()} inverted cells")
    return int(bad.sum())


def before_after(before: dolfinx.mesh.Mesh, after: dolfinx.mesh.Mesh, path, titles=None,
                 orientation=None, colour=False, size=None, dpi=120) -> None:
    """Save the two meshes side by side as a PNG (orientation: the input's, per cell).

    ``size`` is (width, height) in inches, ``dpi`` the resolution.
    """
    titles = titles or ("input", "smoothed")
    if orientation is None:
        orientation = mesh_orientation(coordinate_function(before))
    fig, axes = plt.subplots(1, 2, figsize=size or (10, 5))
    for ax, mesh, title in zip(axes, (before, after), titles, strict=True):
        draw(ax, mesh, title, orientation, colour)
    if colour and before.comm.rank == 0:
        fig.colorbar(axes[1].collections[0], ax=axes, shrink=0.6, label="scaled Jacobian")
    elif not colour:
        fig.tight_layout()
    if before.comm.rank == 0:
        with atomic_path(pathlib.Path(path)) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
