"""Lift the few cells a polish left just below the input's worst, one node at a time.

The polish minimises a sum of w^p, not the contract's figures (the worst shape and the smallest
angle): where the input's worst cell is already near the best the boundary allows, it can end
a hair below it (the engine grid's two corner cells at 44.996 degrees against the input's 45,
every other cell lifted; at p = 64 still 8e-7 below). The contract then undid the whole polish.
Here each free node of those cells moves to where the worst of its own cells' figures, relative
to the input's, is highest: a compass search on the figures themselves, collective (every rank
takes the same steps from the same reduced values, so the result does not depend on the
partition). A node moves only its own cells, so every other cell keeps the polish's gain.

Meshes of degree 1 in 2D, one cell type (a node's cells then hold all it changes: the figures
and, through the corner scaled Jacobians, the cells' validity).
"""

import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.contract import RTOL, MeshQuality
from ufl_smooth.quality import (
    corner_angles,
    inverted_cells,
    planar_corner_angles,
    planar_shapes,
    worst_shapes,
)

# The compass: 8 directions, the first step a tenth of the node's shortest edge, halved after
# a round without gain, down to a millionth of it; it ends where the node's cells are no worse
# than the input's worst, or after MAX_ROUNDS rounds (on a ridge of the min of two figures
# the compass creeps: 1.8 million rounds on the engine grid at 1e5 cells, to no purpose).
DIRECTIONS = np.array([[np.cos(a), np.sin(a)] for a in np.arange(8) * np.pi / 4])
FIRST_STEP, LAST_STEP, MAX_ROUNDS = 0.1, 1e-6, 100
SWEEPS = 5  # over the worse cells' nodes, the set renewed after each
# The lift serves a polish that fell short by a little: where its worst cell or smallest angle
# is further below the input's (relative), the polish from the input and the back-off do better
# (the bunched square with sliding walls, 3 % below: the lift got the worst cell to the
# input's 0.893, the back-off to 0.930). The engine grid at 1e6 cells, 1.1 % below (4 cells,
# 44.52 degrees against 45), is lifted in 1.6 s, where the rest of the chain took 186 s.
MAX_SHORTFALL = 2e-2
# Nor where more cells than this are worse: a spread, not a few cells (every node of a 30 x 30
# grid displaced by 1e-4 of a cell: 840 nodes moved in 22 s, and an angle still short).
MAX_WORSE_CELLS = 100


def worse_cells(X: dolfinx.fem.Function, orientation: np.ndarray,
                before: MeshQuality) -> np.ndarray:
    """Which owned cells are worse than the input's worst beyond the contract's tolerance.

    Worse: a shape below the input's worst shape or an angle below its smallest, or inverted
    (the corners of a curved cell can look fine where det J <= 0 inside it).
    """
    shape = before.worst_shape - RTOL * abs(before.worst_shape)
    angle = before.min_angle_deg * (1 - RTOL)
    worse = (worst_shapes(X, orientation) < shape) | np.any(corner_angles(X) < angle, axis=1)
    worse[inverted_cells(X, orientation)] = True
    return worse


def cell_dofs(V: dolfinx.fem.FunctionSpace) -> np.ndarray:
    """The entries of ``x.array`` of each owned cell's nodes, (cells, nodes, block size)."""
    owned = V.mesh.topology.index_map(V.mesh.topology.dim).size_local
    return V.dofmap.bs * V.dofmap.list[:owned][:, :, None] + np.arange(V.dofmap.bs)


def liftable(X, figures: MeshQuality, before: MeshQuality) -> bool:
    """Whether :func:`lift` applies to X of these ``figures``.

    X must be a Function on a 2D mesh of degree 1, valid, with an NSF no higher than
    ``before``'s and a worst shape and smallest angle short of it by ``MAX_SHORTFALL`` at most.
    """
    if not isinstance(X, dolfinx.fem.Function):
        return False
    mesh = X.function_space.mesh
    near = (figures.worst_shape >= before.worst_shape * (1 - MAX_SHORTFALL)
            and figures.min_angle_deg >= before.min_angle_deg * (1 - MAX_SHORTFALL))
    return bool(mesh.topology.dim == 2 and mesh.geometry.cmaps[0].degree == 1 and near
                and not figures.inverted_cells and figures.nsf <= before.nsf * (1 + RTOL))


class _Node:
    """One node's cells on this rank and the worst of their figures over all ranks."""

    def __init__(self, X, orientation, before: MeshQuality, local: int):
        V = X.function_space
        owned = V.mesh.topology.index_map(2).size_local
        dofmap = V.dofmap.list[:owned]
        self.X, self.comm, self.cell = X, V.mesh.comm, V.mesh.basix_cell()
        self.local = local
        at = dofmap == local  # all False where the node is absent (local = -1)
        self.cells = np.flatnonzero(at.any(axis=1))
        self.orientation = orientation[self.cells]
        self.nodes = X.x.array.reshape(-1, 2)[dofmap[self.cells]]  # (cells, nodes, 2)
        self.at = at[self.cells]
        self.scale = (before.worst_shape, before.min_angle_deg)

    def position(self) -> np.ndarray:
        """Where the node is (the same on every rank, also where it is absent)."""
        z = np.full(2, -np.inf)
        if self.local >= 0:
            z[:] = self.X.x.array.reshape(-1, 2)[self.local]
        self.comm.Allreduce(MPI.IN_PLACE, z, op=MPI.MAX)
        return z

    def shortest_edge(self) -> float:
        """The shortest edge from the node to its cells' other nodes, over all ranks."""
        z = self.position()
        lengths = np.linalg.norm(self.nodes[~self.at] - z, axis=-1)
        return self.comm.allreduce(lengths[lengths > 0].min(initial=np.inf), op=MPI.MIN)

    def worst(self, trials: np.ndarray) -> np.ndarray:
        """The worst figure of the node's cells with it at each of ``trials``, (trials,)."""
        value = np.full(len(trials), np.inf)
        if len(self.cells):
            nodes = np.broadcast_to(self.nodes, (len(trials), *self.nodes.shape)).copy()
            nodes[:, self.at] = trials[:, None, :]
            shape = planar_shapes(nodes, self.cell, self.orientation) / self.scale[0]
            angle = planar_corner_angles(nodes, self.cell).min(axis=-1) / self.scale[1]
            value = np.minimum(shape, angle).min(axis=-1)
        self.comm.Allreduce(MPI.IN_PLACE, value, op=MPI.MIN)
        return value

    def move(self, z: np.ndarray) -> None:
        """Put the node at z on this rank (ghost copies too)."""
        if self.local >= 0:
            self.X.x.array[2 * self.local:2 * self.local + 2] = z


def lift_node(node: _Node) -> bool:
    """Compass search for a position where :meth:`_Node.worst` is at least 1 (collective).

    Returns whether the node moved; it moves only to where its cells' worst is higher.
    """
    z = node.position()
    best = node.worst(z[None])[0]
    step = first = FIRST_STEP * node.shortest_edge()
    moved = False
    for _ in range(MAX_ROUNDS):
        if best >= 1.0 or step <= LAST_STEP * first:
            break
        trials = z + step * DIRECTIONS
        values = node.worst(trials)
        k = int(np.argmax(values))
        if values[k] > best:
            z, best, moved = trials[k], values[k], True
        else:
            step /= 2
    node.move(z)
    return moved


def lift(X: dolfinx.fem.Function, orientation: np.ndarray, before: MeshQuality,
         held: np.ndarray) -> int:
    """Move the free nodes of X's cells worse than ``before``'s worst to lift them (collective).

    ``held``: a flag per local node (ghosts too), the nodes that stay. The nodes of more worse
    cells go first (one node displaced in a uniform grid: it goes back, and its neighbours'
    cells are then no worse: they stay). Sweeps until no cell is worse or ``SWEEPS`` sweeps;
    none where more than ``MAX_WORSE_CELLS`` are worse. Returns how many nodes moved.
    """
    V = X.function_space
    comm, owned = V.mesh.comm, V.dofmap.index_map.size_local
    to_global = V.dofmap.index_map.local_to_global(np.arange(len(held), dtype=np.int32))
    counts = dolfinx.fem.Function(V)
    moved = set()
    for _ in range(SWEEPS):
        worse = worse_cells(X, orientation, before)
        if not 0 < comm.allreduce(int(worse.sum())) <= MAX_WORSE_CELLS:
            break
        counts.x.array[:] = 0.0
        np.add.at(counts.x.array, cell_dofs(V)[worse][..., 0].ravel(), 1.0)
        counts.x.scatter_reverse(dolfinx.la.InsertMode.add)
        count = counts.x.array[::V.dofmap.bs][:owned]
        mine = np.flatnonzero((count > 0) & ~held[:owned])
        nodes = np.concatenate(comm.allgather(
            np.column_stack([-count[mine], to_global[mine]]).reshape(-1, 2)))
        order = nodes[np.lexsort((nodes[:, 1], nodes[:, 0]))][:, 1].astype(np.int64)
        present = np.flatnonzero(np.isin(to_global, order))
        where = dict(zip(to_global[present].tolist(), present.tolist(), strict=True))
        for g in order.tolist():  # the same order on every rank
            if lift_node(_Node(X, orientation, before, where.get(g, -1))):
                moved.add(g)
    X.x.scatter_forward()
    return len(moved)
