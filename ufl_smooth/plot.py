"""Pictures of meshes: cell outlines, inverted cells filled red (serial, matplotlib)."""

import dolfinx
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from ufl_smooth.orientation import mesh_orientation  # noqa: E402
from ufl_smooth.quality import inverted_cells  # noqa: E402
from ufl_smooth.reference import corner_cycle  # noqa: E402
from ufl_smooth.smooth import coordinate_function  # noqa: E402


def draw(ax, mesh: dolfinx.mesh.Mesh, title: str, orientation=None) -> int:
    """Draw the mesh's corner polygons on ``ax``; returns the number of inverted cells.

    ``orientation`` (per owned cell) defaults to the mesh's own, see ``mesh_orientation``.
    """
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X) if orientation is None else orientation
    num_owned = mesh.topology.index_map(2).size_local
    polygons = X.x.array.reshape(-1, 2)[X.function_space.dofmap.list[:num_owned]]
    polygons = polygons[:, corner_cycle(mesh.basix_cell())]
    bad = inverted_cells(X, orientation)
    colours = np.full(num_owned, "white", dtype=object)
    colours[bad] = "red"
    ax.add_collection(PolyCollection(polygons, facecolors=colours, edgecolors="k",
                                     linewidths=0.4))
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(f"{title}\n{len(bad)} inverted cells")
    return len(bad)


def before_after(before: dolfinx.mesh.Mesh, after: dolfinx.mesh.Mesh, path, titles=None,
                 orientation=None) -> None:
    """Save the two meshes side by side as a PNG (orientation: the input's, per cell)."""
    titles = titles or ("input", "smoothed")
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    if orientation is None:
        orientation = mesh_orientation(coordinate_function(before))
    for ax, mesh, title in zip(axes, (before, after), titles, strict=True):
        draw(ax, mesh, title, orientation)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
