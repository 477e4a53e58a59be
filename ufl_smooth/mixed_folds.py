"""A folded mixed input's second start: untangle near the folds only, then smooth as if valid.

The robust default untangles a folded input as a whole and polishes from there. Where the
polish's ideal cells are not the mesh's (the stretched quadrilaterals of a boundary layer,
whose ideal is the square), that polish makes cells worse than the input's unfolded part
ever was: on the cylinder's boundary layer (corpus "boundary-layer-folded") the worst cell
0.705 where the input's cells away from its 5 folds are no worse than 0.802. A valid input
is protected by the contract (the repair puts such cells back); a folded one has nothing to
be compared with. :func:`unfold_by_averaging` gives it that: the interior nodes of the
inverted cells move to the mean of their edge neighbours (Laplace smoothing, Jacobi sweeps,
those nodes only), which unfolds a fold of one pushed vertex and leaves a valid mesh equal to
the input elsewhere; where it does not unfold (or at order 2), :func:`untangle_near_folds`
untangles and polishes the nodes within ``RINGS`` rings of cells round the inverted cells.
The robust method then runs from that mesh with the contract against it.
"""

import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.contract import MeshQuality
from ufl_smooth.mixed import MixedField, node_indices
from ufl_smooth.mixed_repair import cells_touching, grow, nodes_of
from ufl_smooth.quality import inverted_cells, worst_shapes
from ufl_smooth.reference import corner_cycle

# Rings of cells round the inverted cells whose nodes the local untangling moves.
RINGS = 2
# Jacobi sweeps of the averaging at most (one unfolds each fold of the corpus' meshes).
SWEEPS = 10
LOCAL_STAGE, AVERAGE_STAGE = "untangle near the folds", "unfold by averaging"


def inverted_nodes(field: MixedField) -> np.ndarray:
    """Per owned node: whether it is a node of an inverted cell (of any part, on any rank)."""
    field.to_parts()
    cells = []
    for X, orientation in zip(field.parts, field.orientations, strict=True):
        marked = np.zeros(X.function_space.mesh.topology.index_map(2).size_local, dtype=bool)
        marked[inverted_cells(X, orientation)] = True
        cells.append(marked)
    return nodes_of(field, cells)


def folded_nodes(field: MixedField) -> np.ndarray:
    """Per owned node: whether it is an interior node of an inverted cell."""
    lo, hi = field.owned
    return inverted_nodes(field) & ~field.mesh.fixed[lo:hi]


def edge_graph(field: MixedField) -> PETSc.Mat:
    """Adjacency matrix of the cells' edges over the field's nodes (all parts), entries 1."""
    edges = []
    for X in field.parts:
        V = X.function_space
        owned = V.mesh.topology.index_map(2).size_local
        corners = node_indices(X)[V.dofmap.list[:owned][:, corner_cycle(V.mesh.basix_cell())]]
        edges.append(np.stack([corners, np.roll(corners, -1, axis=1)], axis=-1).reshape(-1, 2))
    edges = np.concatenate(edges)
    rows, cols = np.concatenate([edges, edges[:, ::-1]]).T.astype(PETSc.IntType)
    lo, hi = field.owned
    sizes = ((hi - lo, field.mesh.num_nodes),) * 2
    counts = PETSc.Mat().createAIJ(sizes, comm=field.comm)
    counts.setPreallocationCOO(rows, cols)
    counts.setValuesCOO(np.ones(len(rows), dtype=PETSc.ScalarType))
    counts.assemble()
    # An edge of two cells was added twice: keep the pattern with unit entries.
    indptr, indices, values = counts.getValuesCSR()
    graph = PETSc.Mat().createAIJ(sizes, csr=(indptr, indices, np.ones_like(values)),
                                  comm=field.comm)
    counts.destroy()
    return graph


def unfold_by_averaging(field: MixedField, meter, nodes: np.ndarray,
                        sweeps: int = SWEEPS) -> MeshQuality:
    """Jacobi sweeps moving ``nodes`` (per owned node) to the mean of their edge neighbours.

    Stops at the first sweep after which no cell is inverted. Degree 1 (the edge graph joins
    corners). Returns X's figures.
    """
    graph = edge_graph(field)
    (x, ones), (mean, degree) = graph.createVecs(), graph.createVecs()
    try:
        ones.set(1.0)
        graph.mult(ones, degree)
        figures = meter()
        for _ in range(sweeps):
            xy = field.x.array.copy().reshape(-1, 2)
            for k in range(2):
                x.array[:] = xy[:, k]
                graph.mult(x, mean)
                xy[nodes, k] = mean.array[nodes] / degree.array[nodes]
            field.x.array[:] = xy.ravel()
            figures = meter()
            if not figures.inverted_cells:
                break
    finally:
        for item in (graph, x, ones, mean, degree):
            item.destroy()
    return figures


def fold_neighbourhood(field: MixedField, rings: int = RINGS) -> np.ndarray:
    """Per owned node: whether it is within ``rings`` rings of cells of an inverted cell."""
    free = inverted_nodes(field)
    for _ in range(rings):
        free = grow(field, free)
    return free


def worst_away(field: MixedField, free: np.ndarray) -> float:
    """The worst shape of the cells with no node in ``free`` (+inf if there are none)."""
    field.to_parts()
    local = np.inf
    for X, o, near in zip(field.parts, field.orientations, cells_touching(field, free),
                          strict=True):
        local = min(local, float(worst_shapes(X, o)[~near].min(initial=np.inf)))
    return field.comm.allreduce(local, op=MPI.MIN)


def untangle_near_folds(field: MixedField, meter, untangle, polish, free: np.ndarray,
                        prefix: str, p: float, rtol: float) -> tuple[dict, MeshQuality]:
    """Untangle and polish with the nodes outside ``free`` held (X updated in place).

    ``untangle`` and ``polish`` are the robust method's mixed solvers. Returns the stage's
    record and X's figures (inverted cells remain where the free patch cannot be unfolded).
    """
    start = time.perf_counter()
    record = untangle(field, held=~free, petsc_options_prefix=f"{prefix}local_untangle_")
    iterations = record.iterations
    figures = meter()
    if not figures.inverted_cells:
        iterations += polish(field, held=~free, p=p, rtol=rtol,
                             petsc_options_prefix=f"{prefix}local_improve_").iterations
        figures = meter()
    free_nodes = field.comm.allreduce(int(np.count_nonzero(free)), op=MPI.SUM)
    return ({"stage": LOCAL_STAGE, "time_s": time.perf_counter() - start,
             "converged": not figures.inverted_cells, "iterations": iterations,
             "free_nodes": free_nodes, **figures.as_dict()}, figures)
