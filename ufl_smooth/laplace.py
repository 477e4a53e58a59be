"""Laplace smoothing, the baseline of Table 2: point Jacobi on the analogue of Eq. 47.

Each interior node moves to the mean of its edge neighbours, all nodes at once (Jacobi), up to
the fixed point; the time to "convergence" in Table 2's sense is when the normalised
smoothness functional (NSF) reached its final value to four significant figures. The edge
graph is a PETSc matrix built once, so a sweep is two matrix-vector products, in parallel.
"""

import dataclasses
import time

import dolfinx
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.coordinates import boundary_condition, coordinate_function, mesh_with_coordinates
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import SmoothnessFunctional, count_inverted
from ufl_smooth.reference import corner_cycle


@dataclasses.dataclass
class LaplaceResult:
    """The smoothed mesh and the record of a Laplace run.

    ``nsf_history[k]`` is the NSF after ``iterations_history[k]`` sweeps, at ``times_s[k]``
    seconds; ``settled`` indexes the first entry from which the NSF equals its final value
    to four significant figures (Table 2's "converged NSF").
    """

    mesh: dolfinx.mesh.Mesh
    converged: bool
    iterations: int
    iterations_history: list[int]
    nsf_history: list[float]
    times_s: list[float]
    settled: int
    inverted_cells: int
    wall_time_s: float

    @property
    def settled_time_s(self) -> float:
        """Time until the NSF had reached its final value to four significant figures."""
        return self.times_s[self.settled]

    @property
    def settled_iterations(self) -> int:
        """Sweeps until the NSF had reached its final value to four significant figures."""
        return self.iterations_history[self.settled]


def edge_graph(X: dolfinx.fem.Function) -> PETSc.Mat:
    """Adjacency matrix of the cell edges (corner cycle) over the nodes of X, entries 1."""
    V = X.function_space
    mesh = V.mesh
    num_owned = mesh.topology.index_map(2).size_local
    corners = V.dofmap.list[:num_owned][:, corner_cycle(mesh.basix_cell())]
    edges = np.stack([corners, np.roll(corners, -1, axis=1)], axis=-1).reshape(-1, 2)
    edges = V.dofmap.index_map.local_to_global(edges.ravel().astype(np.int32)).reshape(-1, 2)
    rows, cols = np.concatenate([edges, edges[:, ::-1]]).T
    size = V.dofmap.index_map.size_local
    W = PETSc.Mat().createAIJ(((size, None), (size, None)), comm=mesh.comm)
    W.setPreallocationCOO(rows.astype(PETSc.IntType), cols.astype(PETSc.IntType))
    W.setValuesCOO(np.ones(len(rows), dtype=PETSc.ScalarType))
    W.assemble()
    # An edge of two cells was added twice: keep the pattern with unit entries.
    indptr, indices, values = W.getValuesCSR()
    graph = PETSc.Mat().createAIJ(
        W.getSizes(), csr=(indptr, indices, np.ones_like(values)), comm=mesh.comm
    )
    W.destroy()
    return graph


def _settled(history: list[float], digits: int) -> int:
    """First index from which every value equals the last to ``digits`` significant figures."""
    values = np.asarray(history)
    off = np.abs(values - values[-1]) >= 0.5 * 10.0 ** (1 - digits) * abs(values[-1])
    return int(np.flatnonzero(off)[-1] + 1) if off.any() else 0


def laplace_smooth(
    mesh: dolfinx.mesh.Mesh, *, max_it: int = 200_000, xtol: float = 1e-9,
    check_every: int = 10, digits: int = 4,
) -> LaplaceResult:
    """Point-Jacobi Laplace smoothing of a degree-1 mesh to its fixed point, boundary fixed.

    Sweeps until no node moves more than ``xtol`` times the domain's size in a sweep (the
    fixed point, where folding shows), recording the NSF every ``check_every`` sweeps. A
    per-sweep NSF change test would stop Jacobi far too early: on the horseshoe it stops at
    20 sweeps, unfolded, while the fixed point (500 sweeps) is folded, as the paper found.
    On a folded result the NSF is meaningless; ``inverted_cells`` says so.
    """
    start = time.perf_counter()
    if mesh.geometry.cmaps[0].degree != 1:
        raise ValueError("Laplace smoothing is implemented for degree-1 meshes")
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    size = X.function_space.dofmap.index_map.size_local
    dofs, owned = boundary_condition(X).dof_indices()  # unrolled (bs 2); ghosts after owned
    interior = np.ones(size, dtype=bool)
    interior[dofs[:owned] // 2] = False
    graph = edge_graph(X)
    ones, degree = graph.createVecs()
    ones.set(1.0)
    graph.mult(ones, degree)
    component, neighbour_sum = graph.createVecs()
    nsf = SmoothnessFunctional(X)
    initial = nsf.value()
    comm = mesh.comm
    positions = X.x.array.reshape(-1, 2)
    extent = comm.allreduce(np.ptp(positions[:size], axis=0).max(initial=0.0), op=MPI.MAX)
    scale = degree.array_r[interior]
    its, history, times = [0], [1.0], [time.perf_counter() - start]
    converged, iteration = False, 0
    for iteration in range(1, max_it + 1):
        moved = 0.0
        for c in range(2):
            component.array_w[:] = positions[:size, c]
            graph.mult(component, neighbour_sum)
            new = neighbour_sum.array_r[interior] / scale
            moved = max(moved, np.abs(new - positions[:size, c][interior]).max(initial=0.0))
            positions[:size, c][interior] = new
        converged = comm.allreduce(moved, op=MPI.MAX) <= xtol * extent
        if converged or iteration % check_every == 0 or iteration == max_it:
            X.x.scatter_forward()
            its.append(iteration)
            history.append(nsf.value() / initial)
            times.append(time.perf_counter() - start)
        if converged:
            break
    inverted = count_inverted(X, orientation)
    for obj in (graph, ones, degree, component, neighbour_sum):
        obj.destroy()
    return LaplaceResult(
        mesh=mesh_with_coordinates(X),
        converged=converged,
        iterations=iteration,
        iterations_history=its,
        nsf_history=history,
        times_s=times,
        settled=_settled(history, digits),
        inverted_cells=inverted,
        wall_time_s=comm.allreduce(time.perf_counter() - start, op=MPI.MAX),
    )
