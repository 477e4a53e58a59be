"""Mesh quality (docs/method.md section 4): smoothness functional, inverted cells, shapes."""

import functools

import basix
import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.forms.harmonic_map import (
    REGULAR_TETRAHEDRON,
    SIMPLICES,
    quadrature_degree,
    smoothness_functional,
)
from ufl_smooth.reference import cell_edges, corner_cycle, corner_edges, vertex_edge_dofs


def _owned_cell_nodes(X: dolfinx.fem.Function) -> np.ndarray:
    """Positions of each owned cell's nodes, shape (cells, nodes, gdim)."""
    V = X.function_space
    gdim = V.mesh.geometry.dim
    num_owned = V.mesh.topology.index_map(V.mesh.topology.dim).size_local
    return X.x.array.reshape(-1, gdim)[V.dofmap.list[:num_owned]]


def determinants(J: np.ndarray) -> np.ndarray:
    """Det of a stack of 2x2 or 3x3 matrices J[..., i, j] (explicit: no BLAS threads)."""
    if J.shape[-1] == 2:
        return J[..., 0, 0] * J[..., 1, 1] - J[..., 1, 0] * J[..., 0, 1]
    return np.einsum("...i,...i->...", J[..., 0, :], np.cross(J[..., 1, :], J[..., 2, :]))


def signed_corner_areas(X: dolfinx.fem.Function) -> np.ndarray:
    """Shoelace area of each owned cell's corner polygon, positive when counter-clockwise."""
    cycle = corner_cycle(X.function_space.mesh.basix_cell())
    p = _owned_cell_nodes(X)[:, cycle]
    q = np.roll(p, -1, axis=1)
    return 0.5 * np.sum(p[..., 0] * q[..., 1] - q[..., 0] * p[..., 1], axis=1)


@functools.cache
def _jacobian_tables(cell: basix.CellType, degree: int) -> np.ndarray:
    """Reference derivatives of the basis at the nodes and quadrature points, (2, pts, dofs).

    For degree 1 the nodes alone: det J is constant on a P1 cell and affine on a Q1 cell (its
    xi*eta terms cancel), so its minimum is at a corner. Not so on a Q1 hexahedron (det J is
    quadratic in each variable): its Gauss points are checked too.
    """
    element = basix.create_element(
        basix.ElementFamily.P, cell, degree, basix.LagrangeVariant.equispaced
    )
    points = element.points
    if degree > 1 or cell == basix.CellType.hexahedron:
        gauss, _ = basix.make_quadrature(cell, quadrature_degree(cell.name, degree) + 2)
        points = np.vstack([points, gauss])
    return element.tabulate(1, points)[1:, :, :, 0]


def jacobian_determinants(X: dolfinx.fem.Function) -> np.ndarray:
    """det(grad_xi X) of each owned cell at its nodes and quadrature points, (cells, pts)."""
    mesh = X.function_space.mesh
    tables = _jacobian_tables(mesh.basix_cell(), mesh.geometry.cmaps[0].degree)
    nodes = _owned_cell_nodes(X)  # (cells, dofs, d)
    d = nodes.shape[2]
    # J[c, a, p, i] = sum_j dphi_j/dxi_a(p) x[c, j, i]: one batched product (a tensordot
    # was 6x slower here, its BLAS threads fighting over the cores)
    J = (tables.reshape(-1, tables.shape[2]) @ nodes).reshape(len(nodes), d, -1, d)
    if d == 2:
        return J[:, 0, :, 0] * J[:, 1, :, 1] - J[:, 1, :, 0] * J[:, 0, :, 1]
    return determinants(J.transpose(0, 2, 3, 1))  # (cells, points, i, a)


def signed_volumes(X: dolfinx.fem.Function) -> np.ndarray:
    """Mean det(grad_xi X) of each owned cell over its checked points (the sign of its volume)."""
    return jacobian_determinants(X).mean(axis=1)


def inverted_cells(X: dolfinx.fem.Function, orientation: np.ndarray) -> np.ndarray:
    """Local indices of owned cells where det(grad_xi X) * orientation <= 0 somewhere."""
    det = jacobian_determinants(X) * np.reshape(orientation, (-1, 1))
    return np.flatnonzero(np.any(det <= 0.0, axis=1))


def held_inversions(X: dolfinx.fem.Function, held: np.ndarray,
                    orientation: np.ndarray) -> np.ndarray:
    """Local indices of owned cells inverted at a vertex whose edges' nodes are all held.

    det J at a vertex depends on the nodes of the cell's edges from it alone
    (``reference.vertex_edge_dofs``), so no placement of the other nodes changes its sign
    there: a curved boundary edge of order 2 that bends back over its cell's corner, say.
    ``held``: a flag per local node (ghosts included).
    """
    mesh = X.function_space.mesh
    edges = vertex_edge_dofs(mesh.basix_cell(), mesh.geometry.cmaps[0].degree)
    num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    nodes = held[X.function_space.dofmap.list[:num_owned]]
    fixed = np.stack([nodes[:, dofs].all(axis=1) for dofs in edges], axis=1)
    # the element's nodes come first among the checked points, its vertices first of those
    det = jacobian_determinants(X)[:, :len(edges)] * np.reshape(orientation, (-1, 1))
    return np.flatnonzero(np.any(fixed & (det <= 0.0), axis=1))


def count_inverted(X: dolfinx.fem.Function, orientation: np.ndarray) -> int:
    """Global number of inverted cells."""
    return X.function_space.mesh.comm.allreduce(len(inverted_cells(X, orientation)))


class SmoothnessFunctional:
    """Eq. 45 compiled once; ``value(X)`` assembles it over all ranks."""

    def __init__(self, X: dolfinx.fem.Function, equilateral: bool = False):
        mesh = X.function_space.mesh
        if equilateral and mesh.basix_cell().name not in SIMPLICES:
            equilateral = False  # the reference square and cube are already ordering-free
        degree = quadrature_degree(mesh.basix_cell().name, mesh.geometry.cmaps[0].degree) + 2
        self._form = dolfinx.fem.form(smoothness_functional(X, degree, equilateral))
        self._comm = mesh.comm

    def value(self) -> float:
        """The functional at the current values of X."""
        local = dolfinx.fem.assemble_scalar(self._form)
        return self._comm.allreduce(local, op=MPI.SUM)


def collapsed_cells(X: dolfinx.fem.Function) -> np.ndarray:
    """Local indices of owned cells with two corners joined by an edge at the same point."""
    edges = cell_edges(X.function_space.mesh.basix_cell())
    p = _owned_cell_nodes(X)
    edges = np.linalg.norm(p[:, edges[:, 1]] - p[:, edges[:, 0]], axis=-1)
    scale = np.abs(X.x.array).max(initial=1.0)
    return np.flatnonzero(np.any(edges <= 1e-13 * scale, axis=1))


def corner_angles(X: dolfinx.fem.Function) -> np.ndarray:
    """Interior angle (degrees) at each corner of each owned cell, (cells, corners).

    In 3D the dihedral angles (:func:`dihedral_angles`).
    """
    if X.function_space.mesh.topology.dim == 3:
        return dihedral_angles(X)
    return planar_corner_angles(_owned_cell_nodes(X), X.function_space.mesh.basix_cell())


def planar_corner_angles(nodes: np.ndarray, cell: basix.CellType) -> np.ndarray:
    """:func:`corner_angles` of 2D cells given their nodes, (..., cells, nodes, 2)."""
    p = nodes[..., corner_cycle(cell), :]
    to_next = np.roll(p, -1, axis=-2) - p
    to_prev = np.roll(p, 1, axis=-2) - p
    cos = np.einsum("...i,...i->...", to_next, to_prev) / (
        np.linalg.norm(to_next, axis=-1) * np.linalg.norm(to_prev, axis=-1)
    )
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def scaled_jacobians(X: dolfinx.fem.Function, orientation: np.ndarray | float = 1.0) -> np.ndarray:
    """Minimum corner scaled Jacobian of each owned cell (VTK's definition).

    For a corner with edges a (to the next corner) and b (to the previous one), the value is
    cross(a, b) / (|a| |b|); triangles are scaled by 2/sqrt(3) so that the equilateral
    triangle scores 1. Negative values mark inverted corners.
    """
    if X.function_space.mesh.topology.dim == 3:
        return scaled_jacobians_3d(X, orientation)
    return corner_scaled_jacobians(X, orientation).min(axis=1)


def corner_scaled_jacobians(X: dolfinx.fem.Function,
                            orientation: np.ndarray | float = 1.0) -> np.ndarray:
    """:func:`scaled_jacobians` of a 2D mesh at each corner, (cells, corners) in cycle order."""
    cell = X.function_space.mesh.basix_cell()
    return planar_scaled_jacobians(_owned_cell_nodes(X), cell, orientation)


def planar_scaled_jacobians(nodes: np.ndarray, cell: basix.CellType,
                            orientation: np.ndarray | float = 1.0) -> np.ndarray:
    """:func:`corner_scaled_jacobians` of 2D cells given their nodes, (..., cells, nodes, 2)."""
    p = nodes[..., corner_cycle(cell), :]
    a = np.roll(p, -1, axis=-2) - p
    b = np.roll(p, 1, axis=-2) - p
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    lengths = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    value = np.reshape(orientation, (-1, 1)) * cross / lengths
    if cell == basix.CellType.triangle:
        value = value * 2 / np.sqrt(3)
    return value


def mean_ratios(X: dolfinx.fem.Function, orientation: np.ndarray | float = 1.0) -> np.ndarray:
    """Mean ratio 4 sqrt(3) A / (a^2 + b^2 + c^2) of each owned triangle's corner triangle.

    1 for the equilateral triangle, 0 for a degenerate one, negative when inverted (A is the
    signed area times the orientation). Tetrahedra: :func:`mean_ratios_3d`.
    """
    if X.function_space.mesh.topology.dim == 3:
        return mean_ratios_3d(X, orientation)
    return planar_mean_ratios(_owned_cell_nodes(X), orientation)


def planar_mean_ratios(nodes: np.ndarray, orientation: np.ndarray | float = 1.0) -> np.ndarray:
    """:func:`mean_ratios` of triangles given their nodes, (..., cells, nodes, 2)."""
    p = nodes[..., :3, :]
    edges = p[..., [1, 2, 0], :] - p
    area = 0.5 * (edges[..., 0, 0] * edges[..., 1, 1] - edges[..., 0, 1] * edges[..., 1, 0])
    return (4 * np.sqrt(3) * np.reshape(orientation, -1) * area
            / np.sum(edges**2, axis=(-2, -1)))


def planar_shapes(nodes: np.ndarray, cell: basix.CellType,
                  orientation: np.ndarray | float = 1.0) -> np.ndarray:
    """:func:`worst_shapes` of 2D cells given their nodes, (..., cells, nodes, 2)."""
    if cell.name in SIMPLICES:
        return planar_mean_ratios(nodes, orientation)
    return planar_scaled_jacobians(nodes, cell, orientation).min(axis=-1)


def worst_shapes(X: dolfinx.fem.Function, orientation: np.ndarray) -> np.ndarray:
    """Each owned cell's shape: mean ratio for simplices, min scaled Jacobian for quads, hexes."""
    if X.function_space.mesh.basix_cell().name in SIMPLICES:
        return mean_ratios(X, orientation)
    return scaled_jacobians(X, orientation)


def held_bounds(X: dolfinx.fem.Function, held: np.ndarray,
                orientation: np.ndarray) -> tuple[float, float]:
    """Bounds on the worst shape and smallest angle of a 2D mesh whose ``held`` nodes stay.

    A corner whose node and both neighbours in the cell are held keeps its angle and scaled
    Jacobian wherever the other nodes go; a quadrilateral's shape (:func:`worst_shapes`) is
    at most the scaled Jacobian of such a corner, a triangle's is held when its corners are.
    Collective. ``held``: a flag per local node (ghosts included). Returns (worst shape,
    smallest angle in degrees): inf where nothing is held, and for 3D meshes (not evaluated).
    """
    mesh = X.function_space.mesh
    shape, angle = np.inf, np.inf
    if mesh.topology.dim == 2:
        num_owned = mesh.topology.index_map(2).size_local
        nodes = held[X.function_space.dofmap.list[:num_owned][:, corner_cycle(mesh.basix_cell())]]
        corners = nodes & np.roll(nodes, 1, axis=1) & np.roll(nodes, -1, axis=1)
        if mesh.basix_cell().name in SIMPLICES:
            shapes = mean_ratios(X, orientation)[corners.all(axis=1)]
        else:
            shapes = corner_scaled_jacobians(X, orientation)[corners]
        shape = shapes.min(initial=np.inf)
        angle = corner_angles(X)[corners].min(initial=np.inf)
    return (mesh.comm.allreduce(shape, op=MPI.MIN), mesh.comm.allreduce(angle, op=MPI.MIN))


def summary(X: dolfinx.fem.Function, orientation: np.ndarray) -> dict:
    """Global quality figures: inverted cells, minimum angle, minimum scaled Jacobian."""
    comm = X.function_space.mesh.comm
    angles = corner_angles(X)
    sj = scaled_jacobians(X, orientation)
    return {
        "inverted_cells": count_inverted(X, orientation),
        "min_angle_deg": comm.allreduce(angles.min() if angles.size else np.inf, op=MPI.MIN),
        "max_angle_deg": comm.allreduce(angles.max() if angles.size else -np.inf, op=MPI.MAX),
        "min_scaled_jacobian": comm.allreduce(sj.min() if sj.size else np.inf, op=MPI.MIN),
    }


def cell_centres(X: dolfinx.fem.Function, cells: np.ndarray) -> np.ndarray:
    """Mean corner position of the given owned cells, (len(cells), gdim)."""
    cell = X.function_space.mesh.basix_cell()
    corners = corner_cycle(cell) if len(basix.topology(cell)) == 3 else np.arange(
        len(basix.geometry(cell)))
    return _owned_cell_nodes(X)[cells][:, corners].mean(axis=1)


def worst_cells(X: dolfinx.fem.Function, orientation: np.ndarray, count: int = 5) -> list:
    """(scaled Jacobian, x, y[, z]) of the ``count`` worst cells over all ranks, worst first."""
    sj = scaled_jacobians(X, orientation)
    local = np.argsort(sj)[:count]
    centres = cell_centres(X, local)
    mine = [(float(sj[c]), *map(float, x)) for c, x in zip(local, centres, strict=True)]
    everyone = X.function_space.mesh.comm.allgather(mine)
    return sorted(sum(everyone, []))[:count]


def gather_points(comm: MPI.Comm, points: np.ndarray, count: int) -> list:
    """Up to ``count`` points (x, y[, z]) from all ranks, lower ranks first, on every rank."""
    everyone = comm.allgather([tuple(map(float, p)) for p in points[:count]])
    return sum(everyone, [])[:count]


def inverted_locations(X: dolfinx.fem.Function, orientation: np.ndarray, count: int = 5) -> list:
    """Centres (x, y[, z]) of up to ``count`` inverted cells, gathered from all ranks."""
    centres = cell_centres(X, inverted_cells(X, orientation)[:count])
    return gather_points(X.function_space.mesh.comm, centres, count)


def _corner_frames(X: dolfinx.fem.Function) -> np.ndarray:
    """The three edge vectors at every corner of every owned 3D cell, (cells, corners, 3, 3).

    Frames are right-handed on the reference cell (:func:`reference.corner_edges`), so a
    valid cell of positive orientation has positive corner determinants.
    """
    corners = corner_edges(X.function_space.mesh.basix_cell())
    p = _owned_cell_nodes(X)
    return p[:, corners[:, 1:]] - p[:, corners[:, :1]]


def scaled_jacobians_3d(X: dolfinx.fem.Function,
                        orientation: np.ndarray | float = 1.0) -> np.ndarray:
    """Minimum corner scaled Jacobian det[e1, e2, e3] / (|e1| |e2| |e3|) of each 3D cell.

    Tetrahedra are scaled by sqrt(2), so that the regular tetrahedron scores 1 (Verdict).
    """
    e = _corner_frames(X)
    value = determinants(e) / np.prod(np.linalg.norm(e, axis=-1), axis=-1)
    value = value * np.reshape(orientation, (-1, 1))
    if X.function_space.mesh.basix_cell() == basix.CellType.tetrahedron:
        value = value * np.sqrt(2.0)
    return value.min(axis=1)


def mean_ratios_3d(X: dolfinx.fem.Function, orientation: np.ndarray | float = 1.0) -> np.ndarray:
    """Mean ratio 3 det(S)^(2/3) / |S|^2 of each tetrahedron's corner tetrahedron.

    S = [x1 - x0, x2 - x0, x3 - x0] W^-1 with W the regular tetrahedron: 1 when regular,
    0 when flat, negative (sign of det S times the orientation) when inverted.
    """
    p = _owned_cell_nodes(X)[:, :4]
    S = (p[:, 1:] - p[:, :1]).transpose(0, 2, 1) @ np.linalg.inv(np.array(REGULAR_TETRAHEDRON))
    det = determinants(S) * np.reshape(orientation, -1)
    return 3 * np.sign(det) * np.abs(det) ** (2 / 3) / np.sum(S**2, axis=(1, 2))


def dihedral_angles(X: dolfinx.fem.Function) -> np.ndarray:
    """Dihedral angles (degrees) at every corner and edge of each owned 3D cell.

    At a corner with edges e1, e2, e3, the angle along e_i between the faces (e_i, e_j) and
    (e_i, e_k) is the angle between e_j and e_k projected off e_i (cells, 3 corners).
    """
    e = _corner_frames(X)
    angles = []
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        axis = e[..., i, :] / np.linalg.norm(e[..., i, :], axis=-1, keepdims=True)
        a = e[..., j, :] - np.einsum("...d,...d->...", e[..., j, :], axis)[..., None] * axis
        b = e[..., k, :] - np.einsum("...d,...d->...", e[..., k, :], axis)[..., None] * axis
        cos = np.einsum("...d,...d->...", a, b) / (
            np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.concatenate(angles, axis=1)
