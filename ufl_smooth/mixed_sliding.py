"""Sliding boundary nodes on mixed meshes: :mod:`ufl_smooth.sliding` over a mixed field.

:class:`MixedNodes` is the node layout of a :class:`~ufl_smooth.mixed.MixedField` that
``sliding.SlidingBoundary`` and ``sliding.ConstrainedSNES`` work on (as ``FunctionNodes`` is
one Function's): the unknowns are the global vector of all nodes, a rank's local nodes are its
owned ones (the parts get their ghosts from the vector, ``MixedField.to_parts``), and the
boundary edges are the edges of one cell of the whole mesh, gathered from every part. The
chains, the chart and the constrained Newton matrix are ``sliding``'s own.
"""

import contextlib

import dolfinx
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.mixed import EdgeTags, MixedField, MixedMesh, node_indices
from ufl_smooth.quality import worst_shapes
from ufl_smooth.sliding import UNTAGGED, SlidingBoundary, geometry_to_dof


class MixedNodes:
    """The node layout of a mixed field (``sliding.FunctionNodes``' methods; collective)."""

    def __init__(self, field: MixedField):
        self.X, self.comm = field, field.comm
        self.degree = field.mesh.degree
        lo, hi = field.owned
        self.num_owned, self.num_global, self.offset = hi - lo, field.mesh.num_nodes, lo

    @property
    def vector(self) -> PETSc.Vec:
        """The global vector of the node positions."""
        return self.X.vector

    def boundary_edges(self, edge_tags: EdgeTags | None) -> tuple:
        """All boundary edges on every rank: (input node ids (E, 2 or 3), positions, tags).

        Each part's exterior edges, all gathered; an edge between a triangle and a quad is
        exterior to both parts and is left out. Sorted by their vertices, so the chains do not
        depend on the partition.
        """
        ids, x = [], []
        self.X.to_parts()
        for X in self.X.parts:
            mesh = X.function_space.mesh
            mesh.topology.create_connectivity(1, 2)
            facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
            facets = facets[facets < mesh.topology.index_map(1).size_local]
            nodes = dolfinx.mesh.entities_to_geometry(mesh, 1, facets)
            ids.append(mesh.geometry.input_global_indices[nodes])
            x.append(X.x.array.reshape(-1, 2)[geometry_to_dof(X)[nodes]])
        width = 3 if self.degree == 2 else 2
        ids = np.concatenate(self.comm.allgather(np.concatenate(ids).reshape(-1, width)))
        x = np.concatenate(self.comm.allgather(np.concatenate(x).reshape(-1, width, 2)))
        pairs = np.sort(ids[:, :2], axis=1)
        _, first, counts = np.unique(pairs, axis=0, return_index=True, return_counts=True)
        once = first[counts == 1]  # in order of their sorted vertex pairs
        ids, x, pairs = ids[once], x[once], pairs[once]
        tags = np.full(len(ids), UNTAGGED, dtype=np.int64)
        if edge_tags is not None and len(edge_tags.values):
            tagged = np.sort(edge_tags.vertices, axis=1)
            keys, where = np.unique(tagged, axis=0, return_index=True)  # lowest row wins
            row = _find_rows(keys, pairs)
            found = row >= 0
            tags[found] = np.asarray(edge_tags.values)[where[row[found]]]
        return ids, x, tags

    def input_ids(self) -> np.ndarray:
        """The common node number of each owned node."""
        return np.arange(self.offset, self.offset + self.num_owned)

    def hold(self, nodes: np.ndarray) -> None:
        """No Dirichlet objects: ``mixed_energy`` holds ``SlidingBoundary.fixed_nodes``."""
        return None

    def forward(self, x: PETSc.Vec) -> None:
        """Nothing: the global vector has no ghosts."""

    def read(self, x: PETSc.Vec) -> np.ndarray:
        """A copy of x's owned values."""
        return x.array_r.copy()

    @contextlib.contextmanager
    def edit(self, x: PETSc.Vec):
        """The owned values of x, to change in place."""
        with x.getBuffer() as values:
            yield values

    def accept(self, x: PETSc.Vec) -> None:
        """Put x into the field (and the parts)."""
        x.copy(self.X.vector)
        self.X.to_parts()


def _find_rows(keys: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """The row of ``keys`` (sorted, unique rows) equal to each row of ``pairs``, or -1."""
    if len(keys) == 0:
        return np.full(len(pairs), -1)
    span = int(max(keys.max(), pairs.max(initial=0))) + 1
    flat_keys, flat = keys[:, 0] * span + keys[:, 1], pairs[:, 0] * span + pairs[:, 1]
    row = np.minimum(np.searchsorted(flat_keys, flat), len(flat_keys) - 1)
    return np.where(flat_keys[row] == flat, row, -1)


def worst_boundary_cell(mesh: MixedMesh) -> float:
    """The worst cell shape over the cells with a node on the boundary (``sliding``'s figure).

    The cells of every part with a node (mid-edge nodes too) on the whole mesh's boundary.
    """
    field = MixedField(mesh)
    try:
        worst = np.inf
        for X, orientation in zip(field.parts, field.orientations, strict=True):
            owned = len(orientation)
            nodes = node_indices(X)[X.function_space.dofmap.list[:owned]]
            touch = np.any(mesh.fixed[nodes], axis=1)
            worst = min(worst, float(worst_shapes(X, orientation)[touch].min(initial=np.inf)))
    finally:
        field.destroy()
    return mesh.comm.allreduce(worst, op=MPI.MIN)


def mixed_sliding(field: MixedField, edge_tags: EdgeTags | None, sliding) -> SlidingBoundary:
    """The sliding boundary of a mixed field (``sliding``: True or facet tag values).

    Its Newton matrix drops the negative part of the curvature term (``convex``): with it,
    the order-2 channel's polish failed line searches (the step was no descent direction)
    and its shifted retries took 1 and 2 ranks down different paths (DECISIONS.md).
    """
    boundary = SlidingBoundary(MixedNodes(field), edge_tags,
                               groups=None if sliding is True else set(sliding))
    boundary.convex = True
    return boundary


__all__ = ["MixedNodes", "mixed_sliding", "worst_boundary_cell"]
