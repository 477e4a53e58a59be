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
    if len(basix.topology(cell)) == 4:
        return _face_dofs(cell, degree)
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


def _face_dofs(cell: basix.CellType, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`facet_dofs` of a 3D cell: each face's closure dofs (vertices first), mean weights.

    The weights are the face means of the basis, integrated exactly over the reference face.
    """
    element = basix.create_element(
        basix.ElementFamily.P, cell, degree, basix.LagrangeVariant.equispaced
    )
    geometry = basix.geometry(cell)
    dofs, weights = [], []
    for k, vertices in enumerate(basix.topology(cell)[2]):
        face = basix.cell.sub_entity_type(cell, 2, k)
        points, w = basix.make_quadrature(face, 2 * degree)
        v = geometry[vertices]  # reference faces are parallelograms: an affine map
        x = v[0] + points[:, :1] * (v[1] - v[0]) + points[:, 1:2] * (v[2] - v[0])
        closure = np.array(element.entity_closure_dofs[2][k], dtype=np.int32)
        assert list(closure[: len(vertices)]) == list(vertices)
        mean = w @ element.tabulate(0, x)[0, :, :, 0] / w.sum()
        dofs.append(closure)
        weights.append(mean[closure])
    return np.array(dofs), np.array(weights)


@functools.cache
def outward_faces(cell: basix.CellType) -> np.ndarray:
    """+1 where a 3D cell's face k has :func:`face_normals`' normal pointing outwards."""
    geometry = basix.geometry(cell)
    faces = basix.topology(cell)[2]
    normals = face_normals(np.array([geometry[f] for f in faces]))
    return np.sign(np.einsum("kd,kd->k", normals, basix.cell.facet_outward_normals(cell)))


def face_normals(points: np.ndarray) -> np.ndarray:
    """Normals (not unit) of faces given by their vertices in reference order, (..., n, 3).

    Triangles: (x1 - x0) x (x2 - x0); quadrilaterals (tensor order): the diagonals'
    (x3 - x0) x (x2 - x1), the mean normal of a warped face. Both give the same side.
    """
    if points.shape[-2] == 3:
        return np.cross(points[..., 1, :] - points[..., 0, :],
                        points[..., 2, :] - points[..., 0, :])
    return np.cross(points[..., 3, :] - points[..., 0, :], points[..., 2, :] - points[..., 1, :])


@functools.cache
def face_cycles(cell: basix.CellType) -> np.ndarray:
    """Each face's vertices (cell-local) in cyclic order, with :func:`face_normals`' side.

    Triangles (v0, v1, v2); quadrilaterals (v0, v1, v3, v2).
    """
    faces = np.array(basix.topology(cell)[2])
    return faces if faces.shape[1] == 3 else faces[:, [0, 1, 3, 2]]


@functools.cache
def corner_edges(cell: basix.CellType) -> np.ndarray:
    """(corners, 4): each vertex of a 3D cell, then its three edge neighbours, right-handed.

    The neighbours are ordered so that det[e1, e2, e3] > 0 on the reference cell.
    """
    geometry = basix.geometry(cell)
    edges = basix.topology(cell)[1]
    corners = []
    for v in range(len(geometry)):
        others = [b if a == v else a for a, b in edges if v in (a, b)]
        if np.linalg.det(geometry[others] - geometry[v]) < 0:
            others[1], others[2] = others[2], others[1]
        corners.append([v, *others])
    return np.array(corners)


@functools.cache
def cell_edges(cell: basix.CellType) -> np.ndarray:
    """The edges of the reference cell as pairs of local vertices."""
    return np.array(basix.topology(cell)[1])


@functools.cache
def vertex_edge_dofs(cell: basix.CellType, degree: int) -> tuple[np.ndarray, ...]:
    """Per vertex, the cell-local dofs on the edges from it (the vertex's own included).

    A Lagrange element restricted to an edge is that edge's interpolant, so these dofs alone
    give the derivatives along the edges at the vertex, and with them det J there.
    """
    element = basix.create_element(
        basix.ElementFamily.P, cell, degree, basix.LagrangeVariant.equispaced
    )
    closure = element.entity_closure_dofs[1]
    return tuple(np.unique(np.concatenate([closure[e] for e, edge in enumerate(cell_edges(cell))
                                           if v in edge]))
                 for v in range(len(basix.geometry(cell))))
