"""Target metrics from neighbour centres (Section 5, Eqs. 28-31) as an affine map T = M X + b.

The target Jacobian ``T = [t_xi | t_eta]`` is a DG0 2x2 tensor field. For every rule here it
is an affine function of the node positions X, because boundary nodes are fixed: the outward
normals and the default ghost spacing are computed once from the input. ``M`` is assembled
once as a PETSc matrix from vectorised triplets (no Python loop over cells); neighbours across
process boundaries come from ghost cells, so the mesh must be ghosted by shared facets.
"""

import dataclasses

import basix
import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from petsc4py import PETSc

from ufl_smooth.forms.harmonic_map import EQUILATERAL
from ufl_smooth.orientation import facet_neighbours, mesh_orientation
from ufl_smooth.reference import centre_weights, counterclockwise_facets, facet_dofs

TARGETS = ("auto", "neighbour", "paper-eq31", "equilateral", "orthogonal", "current")
BOUNDARY_RULES = ("continuous", "orthogonal", "spacing")

# Coefficients beta[a, k] of t_a = sum_k beta[a, k] P_k, with P_k the centre across facet k
# (or its ghost) and P_nf the cell's own centre O.
_QUAD_NEIGHBOUR = np.array([[0, -0.5, 0.5, 0, 0], [-0.5, 0, 0, 0.5, 0]])  # Eqs. 28-30
_TRIANGLE_DIFFERENCE = np.array([[1.0, -1, 0, 0], [1, 0, -1, 0]])  # c[f0]-c[f1], c[f0]-c[f2]
# Eq. 31 with P1 = c[f0], P3 = c[f2]: P_k is the centre across the facet opposite the
# paper's node k, the paper's nodes 1, 2, 3 being dolfinx's vertices 0, 1, 2.
_TRIANGLE_EQ31 = np.array([[1.0, 0, 0, -1], [0, 0, 1, -1]])


@dataclasses.dataclass
class TargetMap:
    """The affine target T = M X + b and the UFL rule that turns T into a metric G."""

    space: dolfinx.fem.FunctionSpace
    M: PETSc.Mat
    b: PETSc.Vec
    metric_rule: str
    name: str

    def update(self, X: dolfinx.fem.Function, T: dolfinx.fem.Function) -> None:
        """Recompute T from X (owned cells by the matrix, ghost cells by a scatter)."""
        self.M.mult(X.x.petsc_vec, T.x.petsc_vec)
        T.x.petsc_vec.axpy(1.0, self.b)
        T.x.scatter_forward()

    def destroy(self) -> None:
        """Free the PETSc objects."""
        self.M.destroy()
        self.b.destroy()


def resolve_target(name: str, cell: basix.CellType) -> str:
    """The rule ``auto`` stands for: ``neighbour`` on quadrilaterals, ``equilateral`` on triangles.

    On triangles the neighbour rules can fold raw Delaunay meshes of random points, while the
    equilateral target is X-independent, so its problem is linear and always solvable.
    """
    if name == "auto":
        return "neighbour" if cell == basix.CellType.quadrilateral else "equilateral"
    if name == "paper-eq31" and cell != basix.CellType.triangle:
        raise ValueError("target 'paper-eq31' is defined for triangles only")
    return name


def _rule(name: str, cell: basix.CellType) -> tuple[np.ndarray, str]:
    """Neighbour coefficients beta and metric rule for a target name."""
    quad = cell == basix.CellType.quadrilateral
    if name == "neighbour":
        return (_QUAD_NEIGHBOUR if quad else _TRIANGLE_DIFFERENCE), "gram"
    if name == "orthogonal":
        return (_QUAD_NEIGHBOUR if quad else _TRIANGLE_DIFFERENCE), "orthogonal"
    if name == "paper-eq31":
        return _TRIANGLE_EQ31, "sixty"
    raise ValueError(f"unknown target {name!r}; choose from {', '.join(TARGETS)}")


def tensor_space(mesh: dolfinx.mesh.Mesh) -> dolfinx.fem.FunctionSpace:
    """The DG0 2x2 tensor space of target Jacobians."""
    return dolfinx.fem.functionspace(mesh, ("DG", 0, (2, 2)))


def _outward_normals(x_facets: np.ndarray, sign: np.ndarray):
    """Unit outward normals of facets with vertex positions ``x_facets[f, 2, 2]``.

    ``sign`` is +1 where the facet's vertex order runs counter-clockwise round its cell.
    """
    tangent = x_facets[:, 1, :] - x_facets[:, 0, :]
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=-1) * sign[:, None]
    return normal / np.linalg.norm(normal, axis=-1, keepdims=True)


def build_target(
    X: dolfinx.fem.Function,
    name: str,
    boundary: str = "continuous",
    delta: float | None = None,
    orientation: np.ndarray | None = None,
) -> TargetMap:
    """Build T = M X + b for a neighbour-centre rule (DESIGN.md section 2).

    Args:
        X: node positions; the boundary nodes in it are the fixed ones.
        name: ``neighbour``, ``orthogonal``, ``paper-eq31`` or ``equilateral``.
        boundary: ghost centre for boundary facets, ``continuous`` (2 m_f - c_e),
            ``orthogonal`` (m_f + d n_f, d the cell's own distance) or ``spacing``
            (m_f + delta/2 n_f).
        delta: ghost spacing for ``spacing``; default the mean boundary cell width.
        orientation: +-1 orientation of each owned cell; computed when not given.
    """
    V = X.function_space
    mesh = V.mesh
    cell = mesh.basix_cell()
    degree = mesh.geometry.cmaps[0].degree
    Q = tensor_space(mesh)
    num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    tdofs = Q.dofmap.list[:num_owned, 0]
    b = dolfinx.fem.petsc.create_vector(Q)
    b.set(0.0)

    if name == "equilateral":
        # Ideal shape (equilateral triangle, unit square): X-independent, so M = 0.
        ideal = np.array(EQUILATERAL) if cell == basix.CellType.triangle else np.eye(2)
        b.array_w[:] = _by_dof(np.broadcast_to(ideal, (num_owned, 2, 2)), tdofs)
        M = _matrix(Q, V, np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0))
        return TargetMap(Q, M, b, "gram", name)

    if boundary not in BOUNDARY_RULES:
        raise ValueError(f"unknown boundary rule {boundary!r}; choose from {BOUNDARY_RULES}")
    beta, metric_rule = _rule(name, cell)
    if orientation is None:
        orientation = mesh_orientation(X)

    cell_dofs = V.dofmap.list
    own = cell_dofs[:num_owned]
    nd = own.shape[1]
    w_c = centre_weights(cell, degree)
    f_dofs, w_f = facet_dofs(cell, degree)
    nf = f_dofs.shape[0]
    x = X.x.array.reshape(-1, 2)
    eye = np.eye(2)

    neighbour = facet_neighbours(mesh, num_owned)
    inside = neighbour >= 0
    # Boundary facets (cell e_bd, local facet k_bd): their nodes and outward normals.
    e_bd, k_bd = np.nonzero(~inside)
    bd_nodes = own[e_bd[:, None], f_dofs[k_bd]]  # (boundary facets, nfd)
    n = _outward_normals(x[bd_nodes[:, :2]],
                         orientation[e_bd] * counterclockwise_facets(cell)[k_bd])
    if boundary == "spacing" and delta is None:
        centres = np.einsum("j,cjd->cd", w_c, x[own[e_bd]])
        means = np.einsum("j,cjd->cd", w_f, x[bd_nodes])
        distance = np.abs(np.einsum("cd,cd->c", centres - means, n))
        total = mesh.comm.allreduce(np.array([2 * distance.sum(), len(e_bd)]))
        delta = total[0] / max(total[1], 1)

    # Entries (cell, point k, dof, 2x2 coefficient) of P_k = sum coefficient @ X[dof].
    blocks = []
    e_in, k_in = np.nonzero(inside)
    blocks.append((e_in, k_in, cell_dofs[neighbour[e_in, k_in]], np.tile(w_c, (len(e_in), 1)),
                   None))  # None: the identity coefficient
    nn = np.einsum("ci,cj->cij", n, n)
    if boundary == "continuous":  # point reflection of the own centre through the facet
        facet_coeff, own_coeff = np.broadcast_to(2 * eye, nn.shape), np.broadcast_to(-eye, nn.shape)
    elif boundary == "orthogonal":  # m_f - ((c_e - m_f).n) n: on the normal line through m_f
        facet_coeff, own_coeff = eye + nn, -nn
    else:  # spacing: m_f + delta/2 n (the normal part goes into b)
        facet_coeff, own_coeff = np.broadcast_to(eye, nn.shape), np.zeros_like(nn)
    nfd = f_dofs.shape[1]
    blocks.append((e_bd, k_bd, bd_nodes, np.tile(w_f, (len(e_bd), 1)),
                   np.broadcast_to(facet_coeff[:, None], (len(e_bd), nfd, 2, 2))))
    blocks.append((e_bd, k_bd, own[e_bd], np.tile(w_c, (len(e_bd), 1)),
                   np.broadcast_to(own_coeff[:, None], (len(e_bd), nd, 2, 2))))
    cells = np.arange(num_owned)
    blocks.append((cells, np.full(num_owned, nf), own, np.tile(w_c, (num_owned, 1)), None))

    global_dofs = V.dofmap.index_map.local_to_global(np.arange(len(x), dtype=np.int32))
    rows, cols, vals = [], [], []
    for e, k, dofs, weights, coeff in blocks:
        for a in range(2):
            scale = beta[a, k]
            use = scale != 0
            if not np.any(use):
                continue
            weight = scale[use, None] * weights[use]  # (entries, dofs)
            row = tdofs[e[use]][:, None] * 4 + a  # T row of component (i, a) is row + 2 i
            col = global_dofs[dofs[use]] * 2  # X column of component l is col + l
            if coeff is None:  # identity: only i == l
                for i in range(2):
                    rows.append(np.broadcast_to(row + 2 * i, col.shape).ravel())
                    cols.append((col + i).ravel())
                    vals.append(weight.ravel())
                continue
            # value[c, j, i, l] = beta[a, k] * w_j * coeff[c, j, i, l]
            value = weight[:, :, None, None] * coeff[use]
            i, l_ = np.meshgrid([0, 1], [0, 1], indexing="ij")
            nonzero = value != 0.0
            rows.append(np.broadcast_to(row[:, :, None, None] + 2 * i, value.shape)[nonzero])
            cols.append(np.broadcast_to(col[:, :, None, None] + l_, value.shape)[nonzero])
            vals.append(value[nonzero])
    # Explicit zeros coupling each cell's T to its own nodes: then the pattern of the chain-rule
    # product (dF/dT) M contains that of the Picard matrix, and the Jacobian fits in it.
    own_cols = global_dofs[own][:, :, None] * 2 + np.arange(2)
    rows.append(np.repeat(tdofs * 4, 2 * nd))
    cols.append(own_cols.ravel())
    vals.append(np.zeros(2 * nd * num_owned))
    M = _matrix(Q, V, np.concatenate(rows), np.concatenate(cols), np.concatenate(vals))

    if boundary == "spacing":
        shift = 0.5 * delta * n  # (boundary entries, 2)
        b_local = np.zeros((num_owned, 2, 2))
        for a in range(2):
            np.add.at(b_local[:, :, a], e_bd, beta[a, k_bd][:, None] * shift)
        b.array_w[:] = _by_dof(b_local, tdofs)
    return TargetMap(Q, M, b, metric_rule, name)


def _by_dof(values: np.ndarray, tdofs: np.ndarray) -> np.ndarray:
    """Reorder per-cell tensors into the DG0 dof order."""
    out = np.empty_like(values)
    out[tdofs] = values
    return out.ravel()


def _matrix(Q, V, rows, cols, values) -> PETSc.Mat:
    """The PETSc matrix M from triplets (owned local rows of Q, global columns of V).

    PETSc's COO assembly sums repeated (row, column) pairs.
    """
    qmap, vmap = Q.dofmap.index_map, V.dofmap.index_map
    sizes = ((4 * qmap.size_local, 4 * qmap.size_global),
             (2 * vmap.size_local, 2 * vmap.size_global))
    M = PETSc.Mat().createAIJ(sizes, comm=Q.mesh.comm)
    first_row = 4 * qmap.local_range[0]
    M.setPreallocationCOO((rows + first_row).astype(PETSc.IntType), cols.astype(PETSc.IntType))
    M.setValuesCOO(np.asarray(values, dtype=PETSc.ScalarType))
    M.assemble()
    return M


def current_metric(mesh: dolfinx.mesh.Mesh):
    """Metric of the input mesh itself (Eq. 25), pointwise: the identity property holds exactly."""
    J = ufl.Jacobian(mesh)
    return J.T * J
