"""Creating ghosted dolfinx meshes from node and cell arrays held on rank 0."""

import itertools

import basix.ufl
import dolfinx
import numpy as np
import ufl
from mpi4py import MPI


def create_mesh(
    comm: MPI.Comm, cells: np.ndarray, x: np.ndarray, cell: str, degree: int = 1
) -> dolfinx.mesh.Mesh:
    """A mesh ghosted by shared facets (the target metric needs the cells across them).

    ``cells`` and ``x`` (in dolfinx's node order) are read on rank 0 and ignored elsewhere;
    the geometry's input global indices are the rows of ``x``. The coordinates have the
    cell's dimension (2D cells take x and y of ``x``).
    """
    gdim = len(basix.topology(basix.CellType[cell])) - 1
    element = basix.ufl.element(
        "Lagrange", cell, degree, basix.LagrangeVariant.equispaced, shape=(gdim,)
    )
    if comm.rank != 0:
        cells = np.empty((0, len(_reference_points(cell, degree))), dtype=np.int64)
        x = np.empty((0, gdim))
    partitioner = dolfinx.mesh.create_cell_partitioner(dolfinx.mesh.GhostMode.shared_facet, 2)
    return dolfinx.mesh.create_mesh(
        comm, np.asarray(cells, dtype=np.int64), ufl.Mesh(element),
        np.asarray(x[:, :gdim], dtype=np.float64), partitioner,
    )


def with_planar_geometry(mesh: dolfinx.mesh.Mesh, x: np.ndarray,
                         gdim: int = 2) -> dolfinx.mesh.Mesh:
    """A mesh with ``mesh``'s topology and node numbering and node positions ``x[:, :gdim]``.

    ``x`` has a row per geometry node, in ``mesh.geometry.x``'s order.
    """
    geometry = mesh.geometry
    cmap = geometry.cmaps[0]
    element = basix.ufl.element("Lagrange", mesh.basix_cell().name, cmap.degree, cmap.variant,
                                shape=(gdim,))
    planar = dolfinx.mesh.create_geometry(
        geometry.index_map(), geometry.dofmaps[0], cmap, np.ascontiguousarray(x[:, :gdim]),
        geometry.input_global_indices,
    )
    cpp = type(mesh._cpp_object)(mesh.comm, mesh.topology._cpp_object, planar._cpp_object)
    return dolfinx.mesh.Mesh(cpp, ufl.Mesh(element))


def _reference_points(cell: str, degree: int) -> np.ndarray:
    """The equispaced Lagrange nodes of the basix reference cell, in dolfinx's order."""
    element = basix.create_element(
        basix.ElementFamily.P, basix.CellType[cell], degree, basix.LagrangeVariant.equispaced
    )
    return element.points


def structured_quads(nx: int, ny: int, degree: int = 1) -> np.ndarray:
    """Cells of a tensor grid of nx x ny cell corners in dolfinx's order.

    The grid has (degree (nx - 1) + 1) x (degree (ny - 1) + 1) nodes, node i + n j at column
    i, row j, so a degree-p mesh takes its nodes from a TFI on the finer grid.
    """
    n = degree * (nx - 1) + 1
    steps = np.rint(degree * _reference_points("quadrilateral", degree)).astype(np.int64)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="xy")
    corner = (degree * i + n * degree * j).ravel()
    return corner[:, None] + steps[None, :, 0] + n * steps[None, :, 1]


def elevate_triangles(cells: np.ndarray, x: np.ndarray, degree: int) -> tuple:
    """Straight-sided degree-p triangles from linear ones: (cells, nodes).

    A node is identified by the vertices it lies between and its barycentric weights, so the
    nodes on a shared edge are made once.
    """
    if degree == 1:
        return cells, x
    weights = np.rint(degree * _barycentric(_reference_points("triangle", degree))).astype(int)
    # Key of node k of every cell: its (vertex, weight) pairs sorted by vertex.
    vertices = np.repeat(cells[:, None, :], len(weights), axis=1)
    w = np.broadcast_to(weights, vertices.shape)
    vertices = np.where(w > 0, vertices, -1)
    order = np.argsort(vertices, axis=2)
    keys = np.concatenate(
        [np.take_along_axis(vertices, order, 2), np.take_along_axis(w, order, 2)], axis=2
    ).reshape(-1, 6)
    unique, first, index = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    points = np.einsum("npk,nkd->npd", np.broadcast_to(weights, vertices.shape) / degree,
                       x[cells]).reshape(-1, x.shape[1])
    return index.reshape(len(cells), -1), points[first]


def _barycentric(points: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (vertex 0, 1, 2) of reference-triangle points."""
    return np.column_stack([1 - points.sum(axis=1), points[:, 0], points[:, 1]])


def split_quads(quads: np.ndarray, diagonal: str = "right") -> np.ndarray:
    """Triangles from tensor-grid quads, split along the v1-v2 (``right``) diagonal."""
    if diagonal != "right":
        raise ValueError("only the 'right' diagonal is implemented")
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [1, 3, 2]]])


def transfinite(bottom, top, left, right, nx: int, ny: int) -> np.ndarray:
    """Bilinear transfinite interpolation (Coons patch) of four curves on [0, 1].

    Each curve maps an array of parameters to points of shape (n, 2); bottom/top run in s,
    left/right in t. Returns the nx x ny nodes, node i + nx j at (s_i, t_j).
    """
    s = np.linspace(0.0, 1.0, nx)
    t = np.linspace(0.0, 1.0, ny)
    S, T = (a[..., None] for a in np.meshgrid(s, t, indexing="xy"))
    B, Tp = bottom(s)[None, :, :], top(s)[None, :, :]
    L, R = left(t)[:, None, :], right(t)[:, None, :]
    p00, p10, p01, p11 = bottom(0.0), bottom(1.0), top(0.0), top(1.0)
    x = (
        (1 - T) * B + T * Tp + (1 - S) * L + S * R
        - ((1 - S) * (1 - T) * p00 + S * (1 - T) * p10 + (1 - S) * T * p01 + S * T * p11)
    )
    return x.reshape(-1, 2)


def structured_hexes(n: int, degree: int = 1, nz: int | None = None) -> np.ndarray:
    """Cells of a tensor grid of n x n x nz (default n^3) cell corners in dolfinx's order.

    The grid has m = degree (n - 1) + 1 nodes along x and y, node i + m j + m^2 k at
    (i, j, k).
    """
    m = degree * (n - 1) + 1
    steps = np.rint(degree * _reference_points("hexahedron", degree)).astype(np.int64)
    k, j, i = np.meshgrid(np.arange((n if nz is None else nz) - 1), np.arange(n - 1),
                          np.arange(n - 1), indexing="ij")
    corner = degree * (i + m * j + m * m * k).ravel()
    return corner[:, None] + (steps @ np.array([1, m, m * m]))[None, :]


def kuhn_tetrahedra(n: int, degree: int = 1) -> np.ndarray:
    """Tetrahedra of the Kuhn (Freudenthal) split of a tensor grid of n^3 cell corners.

    Each cube is cut into six tetrahedra along its main diagonal, all positively oriented;
    nodes are numbered as in :func:`structured_hexes`.
    """
    m = degree * (n - 1) + 1
    reference = _reference_points("tetrahedron", degree)
    cells = []
    for order in itertools.permutations(range(3)):
        eye = np.eye(3, dtype=np.int64)
        vertices = np.array([[0, 0, 0], eye[order[0]], eye[order[0]] + eye[order[1]], [1, 1, 1]])
        if np.linalg.det(vertices[1:] - vertices[0]) < 0:
            vertices[[1, 2]] = vertices[[2, 1]]
        steps = np.rint(degree * (reference @ (vertices[1:] - vertices[0]))).astype(np.int64)
        cells.append(steps @ np.array([1, m, m * m]))
    k, j, i = np.meshgrid(*(np.arange(n - 1),) * 3, indexing="ij")
    corner = degree * (i + m * j + m * m * k).ravel()
    return (corner[:, None, None] + np.array(cells)[None]).reshape(-1, len(reference))


def elevate_cells(cells: np.ndarray, x: np.ndarray, cell: str, degree: int,
                  fine_cells: np.ndarray, num_fine: int) -> np.ndarray:
    """Degree-p nodes of degree-1 ``cells`` at ``x``, numbered by ``fine_cells``.

    Each node is placed by its cell's degree-1 map (shared nodes get the same place from
    every cell).
    """
    linear = basix.create_element(basix.ElementFamily.P, basix.CellType[cell], 1,
                                  basix.LagrangeVariant.equispaced)
    phi = linear.tabulate(0, _reference_points(cell, degree))[0, :, :, 0]  # (fine, corners)
    fine = np.empty((num_fine, x.shape[1]))
    fine[fine_cells] = np.einsum("fc,ecd->efd", phi, x[cells])
    return fine


def boundary_vertices(cells: np.ndarray, cell: str) -> np.ndarray:
    """Vertices (rows of the node array) on faces of one cell only (3D cells)."""
    faces = basix.topology(basix.CellType[cell])[2]
    keys = [np.sort(cells[:, face], axis=1) for face in faces]
    width = max(len(face) for face in faces)
    keys = np.concatenate([np.pad(k, ((0, 0), (0, width - k.shape[1])), constant_values=-1)
                           for k in keys])
    unique, counts = np.unique(keys, axis=0, return_counts=True)
    vertices = unique[counts == 1].ravel()
    return np.unique(vertices[vertices >= 0])


def fold_vertices(x: np.ndarray, cells: np.ndarray, cell: str, count: int = 4,
                  seed: int = 2024) -> np.ndarray:
    """Push ``count`` interior vertices of a degree-1 3D mesh across a neighbouring cell.

    As the 2D corpus's folds (:mod:`ufl_smooth.corpus`): a vertex none of whose cells touches
    the boundary crosses the plane through its three edge neighbours in one adjacent cell
    (chosen at random) to half its distance from it on the far side, so that cell's corner
    at the vertex turns inside out; the chosen vertices share no cells. Returns the new nodes.
    """
    from ufl_smooth.reference import corner_edges

    corners = corner_edges(basix.CellType[cell])
    vertices = cells[:, : len(corners)]
    x = x.copy()
    boundary = np.zeros(len(x), dtype=bool)
    boundary[boundary_vertices(vertices, cell)] = True
    touching = np.any(boundary[vertices], axis=1)
    rng = np.random.default_rng(seed)
    candidates = np.unique(vertices[~touching])
    rng.shuffle(candidates)
    used = np.zeros(len(cells), dtype=bool)
    folded = 0
    for v in candidates:
        around = np.flatnonzero(np.any(vertices == v, axis=1))
        if folded == count or touching[around].any():
            continue
        near = np.flatnonzero(np.any(np.isin(vertices, vertices[around]), axis=1))
        if used[near].any():
            continue
        used[near] = True
        c = around[rng.integers(len(around))]
        local = int(np.flatnonzero(vertices[c] == v)[0])
        a, b, d = x[vertices[c, corners[local, 1:]]]
        normal = np.cross(b - a, d - a)
        foot = x[v] - np.dot(x[v] - a, normal) / np.dot(normal, normal) * normal
        x[v] = foot + 0.5 * (foot - x[v])
        folded += 1
    return x
