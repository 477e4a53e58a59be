"""Orientation of the input: which sign of det(grad_xi X) counts as "not inverted", per cell.

A cell's local vertex order may run either way round (dolfinx's own triangle meshes mix both),
so the sign is found topologically: neighbours must traverse their shared facet in opposite
directions. The parity that makes them do so, times the sign of the total signed area (the
boundary's orientation, whatever is folded inside), is each cell's orientation.
"""

import collections

import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.parallel import raise_if_any
from ufl_smooth.reference import counterclockwise_facets, face_cycles, outward_faces


def _global_vertices(mesh: dolfinx.mesh.Mesh) -> np.ndarray:
    """Global vertex indices of every local cell's vertices, (cells, vertices)."""
    topology = mesh.topology
    tdim = topology.dim
    topology.create_connectivity(tdim, 0)
    c2v = topology.connectivity(tdim, 0).array.reshape(num_cells_all(mesh),
                                                      _entities(mesh, 0))
    return topology.index_map(0).local_to_global(c2v.ravel()).reshape(c2v.shape)


def _facet_directions(mesh: dolfinx.mesh.Mesh) -> np.ndarray:
    """+1 where a cell's reference cycle runs facet k from its lower to its higher vertex.

    In 3D, +1 where the face's outward normal sees its vertex cycle, started at the lowest
    global vertex, run towards the lower of that vertex's two cycle neighbours.
    """
    import basix

    vertices = _global_vertices(mesh)
    if mesh.topology.dim == 3:
        cycles = vertices[:, face_cycles(mesh.basix_cell())]  # (cells, faces, m)
        m = cycles.shape[2]
        low = np.argmin(cycles, axis=2)[..., None]
        after = np.take_along_axis(cycles, (low + 1) % m, axis=2)[..., 0]
        before = np.take_along_axis(cycles, (low - 1) % m, axis=2)[..., 0]
        return outward_faces(mesh.basix_cell())[None, :] * np.sign(before - after)
    facets = np.array(basix.topology(mesh.basix_cell())[1])
    a, b = vertices[:, facets[:, 0]], vertices[:, facets[:, 1]]
    return counterclockwise_facets(mesh.basix_cell())[None, :] * np.sign(b - a)


def _entities(mesh: dolfinx.mesh.Mesh, dim: int) -> int:
    """Entities of dimension ``dim`` per cell (a rank may have no cells: no -1 in reshape)."""
    return dolfinx.cpp.mesh.cell_num_entities(mesh.topology.cell_type, dim)


def num_cells_all(mesh: dolfinx.mesh.Mesh) -> int:
    """Owned plus ghost cells on this rank."""
    index_map = mesh.topology.index_map(mesh.topology.dim)
    return index_map.size_local + index_map.num_ghosts


def topological_parity(mesh: dolfinx.mesh.Mesh, neighbour: np.ndarray) -> np.ndarray:
    """Per owned cell, +-1 so that parity * local order is a consistent orientation.

    ``neighbour[e, k]`` is the cell across facet k of owned cell e (-1 on the boundary).
    Meshes whose cells are already consistently ordered (gmsh's, ours) take no search; others
    are searched breadth-first, in serial only.
    """
    num_owned = neighbour.shape[0]
    directions = _facet_directions(mesh)
    tdim = mesh.topology.dim
    c2f = mesh.topology.connectivity(tdim, tdim - 1).array.reshape(num_cells_all(mesh),
                                                                   _entities(mesh, tdim - 1))
    e, k = np.nonzero(neighbour >= 0)
    n = neighbour[e, k]
    k_other = np.argmax(c2f[n] == c2f[e, k][:, None], axis=1)
    # same = +1 where the two cells traverse the facet oppositely (consistent with equal parity)
    same = -directions[e, k] * directions[n, k_other]
    if mesh.comm.allreduce(int(np.any(same < 0)), op=MPI.MAX) == 0:
        return np.ones(num_owned)
    if mesh.comm.size > 1:
        raise ValueError("the cells' vertex orders run both ways round; reorder them "
                         "consistently (as gmsh does) to smooth in parallel")
    parity = np.zeros(num_owned)
    links = collections.defaultdict(list)
    for a, b, s in zip(e.tolist(), n.tolist(), same.tolist(), strict=True):
        links[a].append((b, s))
    for seed in range(num_owned):
        if parity[seed]:
            continue
        parity[seed] = 1.0
        queue = collections.deque([seed])
        while queue:
            cell = queue.popleft()
            for other, s in links[cell]:
                if not parity[other]:
                    parity[other] = parity[cell] * s
                    queue.append(other)
    return parity


def mesh_orientation(X: dolfinx.fem.Function) -> np.ndarray:
    """+-1 per owned cell: the sign det(grad_xi X) has where the cell is not inverted."""
    from ufl_smooth.quality import signed_corner_areas, signed_volumes

    mesh = X.function_space.mesh
    num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    parity = topological_parity(mesh, facet_neighbours(mesh, num_owned))
    volumes = signed_corner_areas(X) if mesh.topology.dim == 2 else signed_volumes(X)
    area = np.dot(parity, volumes)
    total = X.function_space.mesh.comm.allreduce(area, op=MPI.SUM)
    if total == 0.0:
        raise ValueError("the mesh has zero total area")
    return np.sign(total) * parity


def facet_neighbours(mesh: dolfinx.mesh.Mesh, num_cells: int) -> np.ndarray:
    """Cell across each facet of the first ``num_cells`` cells, -1 on the domain boundary."""
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim, tdim - 1)
    mesh.topology.create_connectivity(tdim - 1, tdim)
    c2f = mesh.topology.connectivity(tdim, tdim - 1)
    f2c = mesh.topology.connectivity(tdim - 1, tdim)
    facets = c2f.array.reshape(-1, len(c2f.links(0)))[:num_cells]
    offsets = f2c.offsets
    counts = np.diff(offsets)[facets]
    first = f2c.array[offsets[facets]]
    second = f2c.array[np.minimum(offsets[facets] + 1, len(f2c.array) - 1)]
    cells = np.arange(num_cells)[:, None]
    neighbour = np.where(counts == 2, first + second - cells, -1)

    boundary = np.zeros(mesh.topology.index_map(tdim - 1).size_local
                        + mesh.topology.index_map(tdim - 1).num_ghosts, dtype=bool)
    boundary[dolfinx.mesh.exterior_facet_indices(mesh.topology)] = True
    unghosted = np.any((neighbour < 0) & ~boundary[facets])
    raise_if_any(mesh.comm, "the mesh is not ghosted across process boundaries: create it with "
                 "the partitioner dolfinx.mesh.create_cell_partitioner(GhostMode.shared_facet, 2) "
                 "(ufl_smooth.io readers do this)" if unghosted else None)
    return neighbour
