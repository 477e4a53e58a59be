"""The polish on a region around the poor cells only: its cost follows them, not the mesh.

The polish's energy (sum of w^p, ``forms.shape_energy.polish_energy``) is a sum over cells,
so with the nodes outside a region held it is the region's own energy plus a constant: the
polish of the region as a submesh, with the submesh's whole boundary held, is the global
polish with those nodes held. The region is the cells whose shape (``quality.worst_shapes``)
is below a threshold between the worst cell and 1, and ``RINGS`` rings of their neighbours
(cells sharing a node). Outside it, X keeps its positions exactly.
"""

import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.coordinates import boundary_dofs, coordinate_function, held_dofs
from ufl_smooth.parallel import any_rank, mark_shared
from ufl_smooth.quality import worst_shapes

# A cell is poor if its shape is below worst + POOR_FRACTION (1 - worst), worst the mesh's
# worst shape (see DECISIONS.md, "Local polish", for the measurements behind both numbers).
POOR_FRACTION = 0.25
RINGS = 3
# A region of more than this fraction of the cells is polished globally (no gain to expect).
MOST_OF_THE_MESH = 0.5
# smooth(polish=...): the whole mesh (the default) or the region around the poor cells.
POLISHES = ("global", "local")


def poor_region(X: dolfinx.fem.Function, orientation: np.ndarray, threshold: float,
                rings: int | None = None) -> np.ndarray:
    """Local cells (owned and ghost) with a shape below ``threshold``, and ``rings`` rings.

    A ring is every cell sharing a node with the region; the marks are summed over the ranks
    sharing a node, so every rank holds the same region on its ghost cells as their owners.
    """
    rings = RINGS if rings is None else rings
    V = X.function_space
    mesh, bs = V.mesh, V.dofmap.bs
    owned = mesh.topology.index_map(mesh.topology.dim).size_local
    nodes = V.dofmap.list  # all local cells, owned then ghost
    marks = dolfinx.fem.Function(V)
    region = np.zeros(len(nodes), dtype=bool)
    region[:owned] = worst_shapes(X, orientation) < threshold
    for _ in range(rings):
        marked = mark_shared(marks, bs * nodes[:owned][region[:owned]].ravel())
        region = np.any(marked.reshape(-1, bs)[nodes, 0], axis=1)
    if rings == 0:  # the ghosts' marks come from their owners
        cell_marks = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, ("DG", 0)))
        cell_marks.x.array[:owned] = region[:owned]
        cell_marks.x.scatter_forward()
        region = cell_marks.x.array > 0
    return np.flatnonzero(region).astype(np.int32)


class Region:
    """A set of cells of X's mesh as a submesh, with X's values on its coordinate field.

    ``X_sub`` lives on the submesh's coordinate element; a sub cell's dofs are its parent
    cell's in the same order (the submesh keeps each cell's node order), so ``parent_dofs``
    maps every local entry of ``X_sub.x.array`` to its entry of ``X.x.array``. ``cells``
    are local cells; a ghost cell only where its owner passes it too (dolfinx refuses an
    owner change), as :func:`poor_region` gives them. A rank without region cells takes its
    first cell (alone in the submesh, all its nodes are on the submesh's boundary: held).
    """

    def __init__(self, X: dolfinx.fem.Function, orientation: np.ndarray, cells: np.ndarray):
        V = X.function_space
        mesh, bs = V.mesh, V.dofmap.bs
        tdim = mesh.topology.dim
        self.X = X
        if len(cells) == 0:  # the energies need a cell on every rank: one, all its nodes held
            cells = np.zeros(1, dtype=np.int32)
        self.submesh, cell_map, _, _ = dolfinx.mesh.create_submesh(mesh, tdim, cells)
        self.X_sub = coordinate_function(self.submesh)
        V_sub = self.X_sub.function_space
        parent_cells = cell_map.sub_topology_to_topology(
            np.arange(len(V_sub.dofmap.list), dtype=np.int32), False)
        sub_nodes, nodes = V_sub.dofmap.list, V.dofmap.list[parent_cells]
        self.parent_dofs = np.empty(len(self.X_sub.x.array), dtype=np.int64)
        self.parent_dofs.reshape(-1, bs)[sub_nodes] = (
            bs * nodes[:, :, None] + np.arange(bs)).reshape(*nodes.shape, bs)
        self.X_sub.x.array[:] = X.x.array[self.parent_dofs]
        sub_owned = self.submesh.topology.index_map(tdim).size_local
        self.orientation = np.asarray(orientation)[parent_cells[:sub_owned]]

    def held(self, bcs: list) -> np.ndarray:
        """Local sub dofs held: the submesh's boundary, and every dof ``bcs`` hold in X."""
        held = held_dofs(self.X, bcs)[self.parent_dofs]
        held[boundary_dofs(self.X_sub)] = True
        return held

    def copy_back(self, moved: np.ndarray) -> None:
        """X takes X_sub's values at the sub dofs ``moved`` (local, ghosts up to date)."""
        self.X.x.array[self.parent_dofs[moved]] = self.X_sub.x.array[moved]
        self.X.x.scatter_forward()


def polish_region(polish, X: dolfinx.fem.Function, bcs: list, orientation: np.ndarray,
                  cells: np.ndarray, **options):
    """``polish`` (``untangle.improve``'s signature) of the region ``cells``; X updated.

    The region's boundary is held with ``bcs``'s nodes; the rest of X is not touched. Returns
    the polish's record, with ``region_cells`` (the region's size, over all ranks).
    """
    region = Region(X, orientation, cells)
    held = region.held(bcs)
    V_sub = region.X_sub.function_space
    fixed = dolfinx.fem.Function(V_sub)
    fixed.x.array[:] = region.X_sub.x.array
    held_nodes = held.reshape(-1, V_sub.dofmap.bs).any(axis=1)  # a node's components together
    held = np.repeat(held_nodes, V_sub.dofmap.bs)
    bc = dolfinx.fem.dirichletbc(fixed, np.flatnonzero(held_nodes).astype(np.int32))
    record = polish(region.X_sub, [bc], region.orientation, **options)
    region.X_sub.x.scatter_forward()
    region.copy_back(~held)
    sub_map = region.submesh.topology.index_map(region.submesh.topology.dim)
    record.region_cells = sub_map.size_global
    return record


def polish(improve_stage, X, bcs: list, orientation, *, local: bool = True,
           before_worst: float | None = None, **options):
    """The robust default's polish: of the region around the poor cells, or of the mesh.

    Local (with ``local``) on a single cell type mesh (X a Function, no sliding boundary)
    whose region is at most ``MOST_OF_THE_MESH`` of it; the threshold is tied to X's worst
    cell, and is at least the input's worst ``before_worst`` (a cell below it must move for
    the contract). Otherwise ``improve_stage`` on the whole mesh.
    """
    if (not local or not isinstance(X, dolfinx.fem.Function)
            or options.get("sliding") is not None):
        return improve_stage(X, bcs, orientation, **options)
    mesh = X.function_space.mesh
    num_cells = mesh.topology.index_map(mesh.topology.dim).size_global
    shapes = worst_shapes(X, orientation)
    worst = mesh.comm.allreduce(shapes.min(initial=np.inf), op=MPI.MIN)
    threshold = worst + POOR_FRACTION * (1.0 - worst)
    if before_worst is not None:
        threshold = max(threshold, before_worst)
    cells = poor_region(X, orientation, threshold)
    owned = mesh.topology.index_map(mesh.topology.dim).size_local
    size = mesh.comm.allreduce(int(np.count_nonzero(cells < owned)), op=MPI.SUM)
    no_cells = any_rank(mesh.comm, owned == 0)  # a rank with no cell to stand in (Region)
    if no_cells or size == 0 or size > MOST_OF_THE_MESH * num_cells:  # none: all ideal
        return improve_stage(X, bcs, orientation, **options)
    return polish_region(improve_stage, X, bcs, orientation, cells, **options)


def region_of(record) -> dict:
    """``{"region_cells": n}`` for a record of :func:`polish_region`, else ``{}``."""
    cells = getattr(record, "region_cells", None)
    return {} if cells is None else {"region_cells": cells}
