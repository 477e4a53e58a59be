"""Target metrics from neighbour centres (Section 5, Eqs. 28-31) as an affine map T = M X + b.

The target Jacobian ``T = [t_xi | t_eta (| t_zeta)]`` is a DG0 d x d tensor field. Each column is a
combination ``t_a = sum_k beta[a, k] P_k`` of points P_k: the centre of the cell across facet k
(or a ghost centre where facet k is on the boundary) and, as the last point, the cell's own
centre. Every point is a linear combination of node positions, and the boundary nodes are
fixed (the outward normals and the default ghost spacing are computed once from the input),
so T is affine in X: ``T = M X + b`` with M a constant sparse matrix, assembled once from
vectorised triplets. Neighbours across process boundaries are ghost cells, so the mesh must be
ghosted by shared facets. See docs/method.md for the rules in dolfinx's numbering.
"""

import dataclasses
import warnings

import basix
import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from petsc4py import PETSc

from ufl_smooth.forms.harmonic_map import ideal_simplex
from ufl_smooth.orientation import facet_neighbours, mesh_orientation
from ufl_smooth.parallel import raise_if_any
from ufl_smooth.reference import (
    centre_weights,
    counterclockwise_facets,
    face_normals,
    facet_dofs,
    outward_faces,
)

TARGETS = ("auto", "neighbour", "paper-triangle", "equilateral", "orthogonal", "current")
GHOST_RULES = ("continuous", "normal", "spacing")
# Old names kept for one release.
RENAMED_TARGETS = {"paper-eq31": "paper-triangle"}
RENAMED_GHOSTS = {"orthogonal": "normal"}
# M's triplets are made and summed this many cells at a time, and M is made from CSR arrays.
# All at once, with PETSc's COO assembly (which keeps its maps in the matrix), the build took
# 1.9 GB at 1e6 cells on one rank (DECISIONS.md "Peak memory").
MAP_CHUNK = 1 << 16

# beta[a, k] of t_a = sum_k beta[a, k] P_k; P_k is the centre across facet k, the last the own.
_QUAD_NEIGHBOUR = np.array([[0, -0.5, 0.5, 0, 0], [-0.5, 0, 0, 0.5, 0]])  # Eqs. 28-30
_TRIANGLE_DIFFERENCE = np.array([[1.0, -1, 0, 0], [1, 0, -1, 0]])  # c[f0]-c[f1], c[f0]-c[f2]
# Eq. 31's vectors OP1 and OP3 with P1 = c[f0], P3 = c[f2]: P_k is the centre across the facet
# opposite the paper's node k, the paper's nodes 1, 2, 3 being dolfinx's vertices 0, 1, 2.
_TRIANGLE_EQ31 = np.array([[1.0, 0, 0, -1], [0, 0, 1, -1]])
# Hexahedra (3D Eqs. 28-30): faces 0: zeta = 0, 1: eta = 0, 2: xi = 0, 3: xi = 1, 4: eta = 1,
# 5: zeta = 1; t_xi = (c[f3] - c[f2]) / 2, t_eta = (c[f4] - c[f1]) / 2, t_zeta = (c[f5] - c[f0]) / 2
_HEX_NEIGHBOUR = np.array([[0, 0, -0.5, 0.5, 0, 0, 0], [0, -0.5, 0, 0, 0.5, 0, 0],
                           [-0.5, 0, 0, 0, 0, 0.5, 0]])
# Tetrahedra, as triangles: c[f0] - c[f1], c[f0] - c[f2], c[f0] - c[f3]
_TETRAHEDRON_DIFFERENCE = np.array([[1.0, -1, 0, 0, 0], [1, 0, -1, 0, 0], [1, 0, 0, -1, 0]])
_NEIGHBOUR = {basix.CellType.quadrilateral: _QUAD_NEIGHBOUR,
              basix.CellType.triangle: _TRIANGLE_DIFFERENCE,
              basix.CellType.hexahedron: _HEX_NEIGHBOUR,
              basix.CellType.tetrahedron: _TETRAHEDRON_DIFFERENCE}


@dataclasses.dataclass
class TargetMap:
    """The affine target T = M X + b and the UFL rule that turns T into a metric G."""

    space: dolfinx.fem.FunctionSpace
    M: PETSc.Mat
    b: PETSc.Vec
    metric_rule: str
    name: str
    depends_on_x: bool

    def update(self, X: dolfinx.fem.Function, T: dolfinx.fem.Function) -> None:
        """Recompute T from X (owned cells by the matrix, ghost cells by a scatter)."""
        self.M.mult(X.x.petsc_vec, T.x.petsc_vec)
        T.x.petsc_vec.axpy(1.0, self.b)
        T.x.scatter_forward()

    def destroy(self) -> None:
        """Free the PETSc objects."""
        self.M.destroy()
        self.b.destroy()


def canonical_name(name, renamed: dict, kind: str):
    """The current name of a renamed option value, with a deprecation warning."""
    if isinstance(name, str) and name in renamed:
        warnings.warn(f"{kind} {name!r} is now called {renamed[name]!r}", DeprecationWarning,
                      stacklevel=3)
        return renamed[name]
    return name


def resolve_target(name: str, cell: basix.CellType) -> str:
    """The rule ``auto`` stands for: ``neighbour`` on quads and hexes, ``equilateral`` else.

    ``equilateral`` is the regular simplex (triangle, tetrahedron).

    On triangles the neighbour rules can fold raw Delaunay meshes of random points, while the
    equilateral target is X-independent, so its problem is linear and always solvable.
    """
    name = canonical_name(name, RENAMED_TARGETS, "target")
    if name not in TARGETS:
        raise ValueError(f"unknown target {name!r}; choose from {', '.join(TARGETS)}")
    if name == "auto":
        simplex = cell in (basix.CellType.triangle, basix.CellType.tetrahedron)
        return "equilateral" if simplex else "neighbour"
    if name == "paper-triangle" and cell != basix.CellType.triangle:
        raise ValueError("target 'paper-triangle' is defined for triangles only")
    return name


def resolve_ghost(name: str) -> str:
    """The ghost rule's current name; ValueError for an unknown one."""
    name = canonical_name(name, RENAMED_GHOSTS, "ghost rule")
    if name not in GHOST_RULES:
        raise ValueError(f"unknown ghost rule {name!r}; choose from {', '.join(GHOST_RULES)}")
    return name


def _rule(name: str, cell: basix.CellType) -> tuple[np.ndarray, str]:
    """Neighbour coefficients beta and metric rule (forms/harmonic_map.py) of a target."""
    if name == "neighbour":
        return _NEIGHBOUR[cell], "gram"
    if name == "orthogonal":
        return _NEIGHBOUR[cell], "orthogonal"
    if name == "paper-triangle":
        return _TRIANGLE_EQ31, "sixty"
    raise ValueError(f"unknown target {name!r}; choose from {', '.join(TARGETS)}")


def tensor_space(mesh: dolfinx.mesh.Mesh) -> dolfinx.fem.FunctionSpace:
    """The DG0 d x d tensor space of target Jacobians."""
    d = mesh.geometry.dim
    return dolfinx.fem.functionspace(mesh, ("DG", 0, (d, d)))


@dataclasses.dataclass
class PointTerms:
    """Points P_k of some cells, each ``sum_j coefficient_j @ X[dofs_j]``.

    ``cells`` and ``points`` (k) have one entry per term row; ``dofs`` and ``weights`` are
    (rows, m); ``coefficients`` is (rows, m, d, d), or ``None`` for the identity.
    """

    cells: np.ndarray
    points: np.ndarray
    dofs: np.ndarray
    weights: np.ndarray
    coefficients: np.ndarray | None = None

    def rows(self, keep: np.ndarray) -> "PointTerms":
        """The terms of the rows ``keep`` selects."""
        coefficients = None if self.coefficients is None else self.coefficients[keep]
        return PointTerms(self.cells[keep], self.points[keep], self.dofs[keep],
                          self.weights[keep], coefficients)


@dataclasses.dataclass
class _Context:
    """What every piece of the target map needs to know about the mesh."""

    X: dolfinx.fem.Function
    own: np.ndarray  # dofs of the owned cells, (cells, nd)
    x: np.ndarray  # node positions, (nodes, d)
    w_c: np.ndarray  # centre weights
    f_dofs: np.ndarray  # cell-local dofs of each facet, (nf, nfd)
    w_f: np.ndarray  # facet-mean weights, (nfd,) in 2D, (nf, nfd) in 3D
    neighbour: np.ndarray  # cell across each facet, -1 on the boundary


def facet_weights(ctx: _Context, k: np.ndarray) -> np.ndarray:
    """The facet-mean weights of local facets k, (len(k), nfd)."""
    return np.tile(ctx.w_f, (len(k), 1)) if ctx.w_f.ndim == 1 else ctx.w_f[k]


def interior_points(ctx: _Context) -> PointTerms:
    """P_k = centre of the cell across facet k, where there is one."""
    e, k = np.nonzero(ctx.neighbour >= 0)
    dofs = ctx.X.function_space.dofmap.list[ctx.neighbour[e, k]]
    return PointTerms(e, k, dofs, np.tile(ctx.w_c, (len(e), 1)))


def own_centres(ctx: _Context) -> PointTerms:
    """The last point of every cell: its own centre O."""
    cells = np.arange(len(ctx.own))
    return PointTerms(cells, np.full(len(cells), ctx.f_dofs.shape[0]), ctx.own,
                      np.tile(ctx.w_c, (len(cells), 1)))


def boundary_facets(ctx: _Context, orientation: np.ndarray):
    """(cells, local facets, facet dofs, unit outward normals) of the boundary facets.

    The normal's sign comes from the reference facet's orientation and the cell's orientation,
    so an inverted boundary cell does not flip it.
    """
    cell = ctx.X.function_space.mesh.basix_cell()
    e, k = np.nonzero(ctx.neighbour < 0)
    nodes = ctx.own[e[:, None], ctx.f_dofs[k]]
    if ctx.x.shape[1] == 3:  # the face's vertices come first in its dofs
        corners = ctx.x[nodes[:, : 4 if cell == basix.CellType.hexahedron else 3]]
        normal = face_normals(corners) * (orientation[e] * outward_faces(cell)[k])[:, None]
        return e, k, nodes, normal / np.linalg.norm(normal, axis=-1, keepdims=True)
    tangent = ctx.x[nodes[:, 1]] - ctx.x[nodes[:, 0]]
    sign = orientation[e] * counterclockwise_facets(cell)[k]
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=-1) * sign[:, None]
    return e, k, nodes, normal / np.linalg.norm(normal, axis=-1, keepdims=True)


def ghost_points(ctx: _Context, rule: str, e, k, nodes, n) -> list[PointTerms]:
    """Ghost centres of boundary facets (Section 5's three behaviours), as facet and own terms.

    ``continuous``: 2 m_f - c_e, the own centre reflected through the facet mean m_f.
    ``normal``: m_f - ((c_e - m_f).n) n, on the facet normal at the cell's own distance.
    ``spacing``: m_f + delta/2 n; the constant part is :func:`spacing_shift`'s, in b.
    """
    d = n.shape[1]
    eye = np.eye(d)
    nn = np.einsum("ci,cj->cij", n, n)
    if rule == "continuous":
        facet, own = np.broadcast_to(2 * eye, nn.shape), np.broadcast_to(-eye, nn.shape)
    elif rule == "normal":
        facet, own = eye + nn, -nn
    else:
        facet, own = np.broadcast_to(eye, nn.shape), np.zeros_like(nn)
    nfd, nd = nodes.shape[1], ctx.own.shape[1]
    return [
        PointTerms(e, k, nodes, facet_weights(ctx, k),
                   np.broadcast_to(facet[:, None], (len(e), nfd, d, d))),
        PointTerms(e, k, ctx.own[e], np.tile(ctx.w_c, (len(e), 1)),
                   np.broadcast_to(own[:, None], (len(e), nd, d, d))),
    ]


def mean_boundary_width(ctx: _Context, e, k, nodes, n) -> float:
    """The spacing rule's default delta: twice the mean centre-to-facet distance (all ranks)."""
    centres = np.einsum("j,cjd->cd", ctx.w_c, ctx.x[ctx.own[e]])
    means = (np.einsum("j,cjd->cd", ctx.w_f, ctx.x[nodes]) if ctx.w_f.ndim == 1
             else np.einsum("cj,cjd->cd", ctx.w_f[k], ctx.x[nodes]))
    distance = np.abs(np.einsum("cd,cd->c", centres - means, n))
    total = ctx.X.function_space.mesh.comm.allreduce(np.array([2 * distance.sum(), len(e)]))
    return total[0] / max(total[1], 1)


def spacing_shift(beta: np.ndarray, num_cells: int, e, k, n, delta: float) -> np.ndarray:
    """The constant part b of T under the spacing rule: beta[a, k] delta/2 n, per cell (c, d, d)."""
    d = n.shape[1]
    b = np.zeros((num_cells, d, d))
    for a in range(d):
        np.add.at(b[:, :, a], e, beta[a, k][:, None] * 0.5 * delta * n)
    return b


def triplets(terms: PointTerms, beta: np.ndarray, tdofs: np.ndarray, global_dofs: np.ndarray):
    """(rows, cols, values) of M for ``terms``: T[(i, a)] += beta[a, k] w_j coeff[i, l] X_l[j].

    The T row of component (i, a) of a cell is d^2 tdof + d i + a; the X column of component
    l of a node is d global dof + l (both interleaved, as dolfinx blocks them).
    """
    d = beta.shape[0]
    rows, cols, vals = [], [], []
    for a in range(d):
        scale = beta[a, terms.points]
        use = scale != 0
        if not np.any(use):
            continue
        weight = scale[use, None] * terms.weights[use]  # (rows, m)
        row = tdofs[terms.cells[use]][:, None] * d * d + a
        col = global_dofs[terms.dofs[use]] * d
        if terms.coefficients is None:  # identity: only i == l
            for i in range(d):
                rows.append(np.broadcast_to(row + d * i, col.shape).ravel())
                cols.append((col + i).ravel())
                vals.append(weight.ravel())
            continue
        value = weight[:, :, None, None] * terms.coefficients[use]
        i, l_ = np.meshgrid(np.arange(d), np.arange(d), indexing="ij")
        nonzero = value != 0.0
        rows.append(np.broadcast_to(row[:, :, None, None] + d * i, value.shape)[nonzero])
        cols.append(np.broadcast_to(col[:, :, None, None] + l_, value.shape)[nonzero])
        vals.append(value[nonzero])
    return rows, cols, vals


def own_cell_pattern(own: np.ndarray, tdofs: np.ndarray, global_dofs: np.ndarray, d: int = 2):
    """Explicit zeros coupling each cell's T to its own nodes.

    Relied on by :func:`ufl_smooth.chain_rule.chain_rule_matrix`: with them the pattern of
    (dF/dT) M contains the Picard matrix's, and the Jacobian is assembled in it.
    """
    nd = own.shape[1]
    cols = global_dofs[own][:, :, None] * d + np.arange(d)
    return [np.repeat(tdofs * d * d, d * nd)], [cols.ravel()], [np.zeros(d * nd * len(own))]


def ideal_target(X: dolfinx.fem.Function) -> TargetMap:
    """The ideal shape (regular simplex, unit square or cube): X-independent, so M = 0."""
    mesh = X.function_space.mesh
    Q = tensor_space(mesh)
    d = mesh.geometry.dim
    num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    simplex = ideal_simplex(mesh.basix_cell().name)
    ideal = np.eye(d) if simplex is None else np.array(simplex)
    b = dolfinx.fem.petsc.create_vector(Q)
    b.array_w[:] = _by_dof(np.broadcast_to(ideal, (num_owned, d, d)), Q)
    vmap = X.function_space.dofmap.index_map
    M = csr_matrix(Q, (d * vmap.size_local, d * vmap.size_global),
                   np.zeros(d * d * num_owned + 1, PETSc.IntType), np.empty(0, PETSc.IntType),
                   np.empty(0))
    return TargetMap(Q, M, b, "gram", "equilateral", False)


def build_target(
    X: dolfinx.fem.Function,
    name: str,
    ghost: str = "continuous",
    delta: float | None = None,
    orientation: np.ndarray | None = None,
) -> TargetMap:
    """Build T = M X + b for a target rule.

    Args:
        X: node positions; the boundary nodes in it are the fixed ones.
        name: ``neighbour``, ``orthogonal``, ``paper-triangle`` or ``equilateral``.
        ghost: ghost centre rule for boundary facets (:data:`GHOST_RULES`).
        delta: ghost spacing for ``spacing``; default the mean boundary cell width.
        orientation: +-1 orientation of each owned cell; computed when not given.
    """
    if name == "equilateral":
        return ideal_target(X)
    V = X.function_space
    mesh = V.mesh
    cell, degree = mesh.basix_cell(), mesh.geometry.cmaps[0].degree
    beta, metric_rule = _rule(name, cell)
    ghost = resolve_ghost(ghost)
    orientation = mesh_orientation(X) if orientation is None else orientation
    num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    f_dofs, w_f = facet_dofs(cell, degree)
    d = mesh.geometry.dim
    ctx = _Context(X, V.dofmap.list[:num_owned], X.x.array.reshape(-1, d),
                   centre_weights(cell, degree), f_dofs, w_f, facet_neighbours(mesh, num_owned))

    e, k, nodes, n = boundary_facets(ctx, orientation)
    terms = [interior_points(ctx), own_centres(ctx), *ghost_points(ctx, ghost, e, k, nodes, n)]
    Q = tensor_space(mesh)
    tdofs = Q.dofmap.list[:num_owned, 0]
    global_dofs = V.dofmap.index_map.local_to_global(np.arange(len(ctx.x), dtype=np.int32))
    vmap = V.dofmap.index_map
    M = map_matrix(Q, (d * vmap.size_local, d * vmap.size_global), beta, terms, ctx.own,
                   tdofs, global_dofs)

    b = dolfinx.fem.petsc.create_vector(Q)
    b.set(0.0)
    if ghost == "spacing":
        delta = mean_boundary_width(ctx, e, k, nodes, n) if delta is None else delta
        b.array_w[:] = _by_dof(spacing_shift(beta, num_owned, e, k, n, delta), Q)
    return TargetMap(Q, M, b, metric_rule, name, True)


def given_target(X: dolfinx.fem.Function, T: dolfinx.fem.Function) -> TargetMap:
    """A user-supplied DG0 target: constant, so M = 0 and b = T (checked on every rank)."""
    Q = tensor_space(X.function_space.mesh)
    d = X.function_space.mesh.geometry.dim
    wrong = (not isinstance(T, dolfinx.fem.Function)
             or T.function_space.dofmap.index_map.size_local != Q.dofmap.index_map.size_local
             or T.function_space.dofmap.index_map_bs != d * d)
    raise_if_any(X.function_space.mesh.comm,
                 f"a user target must be a DG0 {d}x{d} tensor Function on the mesh" if wrong
                 else None)
    target = ideal_target(X)
    target.b.array_w[:] = T.x.petsc_vec.array_r
    target.name = "user"
    return target


def _by_dof(values: np.ndarray, Q: dolfinx.fem.FunctionSpace) -> np.ndarray:
    """Per owned cell tensors (cells, d, d) in the DG0 dof order, flattened."""
    out = np.empty_like(values)
    out[Q.dofmap.list[: len(values), 0]] = values
    return out.ravel()


def map_matrix(Q, columns: tuple, beta: np.ndarray, terms: list, own: np.ndarray,
               tdofs: np.ndarray, global_dofs: np.ndarray) -> PETSc.Mat:
    """M from the terms' triplets and :func:`own_cell_pattern`, ``MAP_CHUNK`` cells at a time.

    ``columns``: M's (local, global) column sizes; ``tdofs`` the owned cells' DG0 dofs (a
    permutation of their indices) and ``global_dofs`` the node dofs' global numbers, as in
    :func:`triplets`. Each chunk's repeated (row, column) pairs are summed and its rows sorted,
    so M is made from CSR arrays.
    """
    d = beta.shape[0]
    cells_in_order = np.argsort(tdofs)  # M's rows run in T's dof order
    term_rows = [tdofs[term.cells] for term in terms]  # each term's T row, once
    counts, indices, values = [np.zeros(1, PETSc.IntType)], [], []
    for first in range(0, len(tdofs), MAP_CHUNK):
        last = min(first + MAP_CHUNK, len(tdofs))
        chunk = cells_in_order[first:last]
        pieces = [own_cell_pattern(own[chunk], tdofs[chunk], global_dofs, d)]
        for term, row in zip(terms, term_rows, strict=True):
            keep = (row >= first) & (row < last)
            pieces.append(triplets(term.rows(keep), beta, tdofs, global_dofs))
        rows, cols, vals = (np.concatenate([a for p in pieces for a in p[n]]) for n in range(3))
        key = (rows - d * d * first).astype(np.int64) * columns[1] + cols
        order = np.argsort(key)
        key = key[order]
        new = np.ones(len(key), dtype=bool)
        new[1:] = key[1:] != key[:-1]
        starts = np.flatnonzero(new)
        counts.append(np.bincount(key[starts] // columns[1], minlength=d * d * (last - first)))
        indices.append((key[starts] % columns[1]).astype(PETSc.IntType))
        values.append(np.add.reduceat(vals[order], starts) if len(starts) else np.empty(0))
    indptr = np.cumsum(np.concatenate(counts)).astype(PETSc.IntType)
    return csr_matrix(Q, columns, indptr, np.concatenate(indices), np.concatenate(values))


def csr_matrix(Q, columns: tuple, indptr, indices, values) -> PETSc.Mat:
    """The PETSc matrix M of CSR arrays: owned rows of Q (local), global columns.

    ``columns``: the (local, global) column sizes (V's node vector, or a mixed mesh's).
    """
    qmap = Q.dofmap.index_map
    d = Q.mesh.geometry.dim
    sizes = ((d * d * qmap.size_local, d * d * qmap.size_global), columns)
    M = PETSc.Mat().createAIJ(sizes, csr=(indptr, indices, values.astype(PETSc.ScalarType)),
                              comm=Q.mesh.comm)
    M.assemble()
    return M


def current_metric(mesh: dolfinx.mesh.Mesh):
    """Metric of the input mesh itself (Eq. 25), pointwise: the identity property holds exactly."""
    J = ufl.Jacobian(mesh)
    return J.T * J
