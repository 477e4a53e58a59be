"""Shared test utilities."""

import numpy as np
from mpi4py import MPI


def nodes_by_input_index(mesh) -> dict:
    """Owned node positions keyed by input global index, gathered on every rank."""
    geometry = mesh.geometry
    owned = geometry.index_map().size_local
    pairs = mesh.comm.allgather((geometry.input_global_indices[:owned], geometry.x[:owned, :2]))
    size = sum(len(i) for i, _ in pairs)
    x = np.full((size, 2), np.nan)
    for indices, values in pairs:
        x[indices] = values
    return x


def max_over_ranks(value: float) -> float:
    return MPI.COMM_WORLD.allreduce(value, op=MPI.MAX)
