"""Reference-cell data in dolfinx's numbering: centre and facet-mean weights, facet orientation."""

import functools

import basix
import numpy as np


@functools.cache
def centre_weights(cell: basix.CellType, degree: int) -> np.ndarray:
    """Weights w such that the reference mean of X over the cell is sum_i w_i X_i."""
    element = basix.create_element(
        basix.ElementFamily.P, cell, degree, basix.LagrangeVariant.equispaced
    )
    points, weights = basix.make_quadrature(cell, 2 * degree)
    values = element.tabulate(0, points)[0, :, :, 0]
    integrals = weights @ values
    return integrals / integrals.sum()


@functools.cache
def facet_dofs(cell: basix.CellType, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell-local dofs of each facet and the weights of the facet mean over them.

    Returns ``(dofs, weights)``: ``dofs[k]`` are the dofs on facet k (its two vertices
    first, in the reference facet's vertex order), ``weights`` the matching mean weights.
    """
    element = basix.create_element(
        basix.ElementFamily.P, cell, degree, basix.LagrangeVariant.equispaced
    )
    topology = basix.topology(cell)
    closure = element.entity_closure_dofs[1]
    dofs = np.array([closure[k] for k in range(len(topology[1]))], dtype=np.int32)
    for k, vertices in enumerate(topology[1]):
        assert list(dofs[k, :2]) == list(vertices)
    weights = centre_weights(basix.CellType.interval, degree)
    # The interval's dofs are its two vertices, then interior points in order.
    return dofs, weights


@functools.cache
def counterclockwise_facets(cell: basix.CellType) -> np.ndarray:
    """+1 where facet k's vertex order runs counter-clockwise around the reference cell."""
    if cell == basix.CellType.triangle:
        # Facet k is opposite vertex k: (1, 2), (0, 2), (0, 1); the cycle is 0 -> 1 -> 2.
        return np.array([1.0, -1.0, 1.0])
    if cell == basix.CellType.quadrilateral:
        # Facets (0, 1), (0, 2), (1, 3), (2, 3); the cycle is 0 -> 1 -> 3 -> 2.
        return np.array([1.0, -1.0, 1.0, -1.0])
    raise ValueError(f"unsupported cell {cell}")


@functools.cache
def corner_cycle(cell: basix.CellType) -> np.ndarray:
    """Reference vertices in counter-clockwise order."""
    if cell == basix.CellType.triangle:
        return np.array([0, 1, 2])
    if cell == basix.CellType.quadrilateral:
        return np.array([0, 1, 3, 2])
    raise ValueError(f"unsupported cell {cell}")
