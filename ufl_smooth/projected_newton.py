"""Projected Newton matrices: a cell energy's Hessian in F made positive semi-definite.

The untangling energy is a sum over quadrature points of a density f(F) of the shape Jacobian
F = grad_xi X W^-1, which is linear in X. Its Hessian is therefore the sum over points of
d^2 f / dF^2 contracted with dF of the trial and test functions
(``forms.shape_energy.hessian_in_shape_jacobian``). Where cells are folded or distorted,
d^2 f / dF^2 is indefinite, the Newton step is no descent direction and the line search
creeps (on the 21 x 21 swan, steps of 0.1 and 0.006 for the first solves, then failures).
Replacing d^2 f / dF^2 at every point by its projection onto the positive semi-definite
tensors (its eigenvalues below zero set to zero) gives a positive semi-definite Newton matrix
(Teran, Sifakis, Irving and Fedkiw, "Robust quasistatic finite elements and flesh
simulation", 2005). The density is rotation invariant, so d^2 f / dF^2 is indefinite at
almost every point of a stressed mesh (99.9 % of them on a folded square of 40,000
quadrilaterals), not only at folded cells: the projection is not the exact Hessian there.

The tensors are evaluated by dolfinx ``Expression``s of the UFL second derivative and of F at
the energy's own quadrature points and the projection is held in a quadrature-element
Function, which the Newton matrix's form reads. In 2D the eigensystem is in closed form (see
:func:`_project_isotropic`): LAPACK's batched ``eigh`` of 160,000 4 x 4 matrices took 2.4 s,
three times a Newton step of the same mesh; in 3D ``eigh`` is used.
"""

import basix.ufl
import dolfinx
import numpy as np

from ufl_smooth.forms.shape_energy import hessian_in_shape_jacobian, quadrature_rule

# d^2 det F / dF^2 in 2D, F flattened row by row (F00, F01, F10, F11); it maps F to cof F.
_DET_HESSIAN = np.array([[0, 0, 0, 1], [0, 0, -1, 0], [0, -1, 0, 0], [1, 0, 0, 0]], float)
# Orthonormal bases of its +1 and -1 eigenspaces (the rows).
_PLUS = np.array([[1, 0, 0, 1], [0, 1, -1, 0]]) / np.sqrt(2.0)
_MINUS = np.array([[1, 0, 0, -1], [0, 1, 1, 0]]) / np.sqrt(2.0)


class ProjectedHessian:
    """The projected d^2 f / dF^2 of one part's energy, and its Newton matrix form.

    Args:
        X: node positions (the unknown the energy depends on).
        hessian: the UFL tensor d^2 f / dF^2 (shape (d, d, d, d)) at X.
        F: the UFL shape Jacobian at X (f depends on F through |F|^2 and det F only).
        cellname, degree, interior: the energy's quadrature rule
            (``forms.shape_energy.quadrature_rule``).
        stretch: the ideal box of F (``forms.shape_energy.shape_jacobian``), or None.
    """

    def __init__(self, X: dolfinx.fem.Function, hessian, F, cellname: str, degree: int,
                 interior: bool, stretch=None):
        mesh = X.function_space.mesh
        rule = quadrature_rule(cellname, degree, interior)
        points = rule["quadrature_points"]
        element = basix.ufl.quadrature_element(
            cellname, value_shape=hessian.ufl_shape, points=points,
            weights=rule["quadrature_weights"])
        self.values = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, element))
        self.expression = dolfinx.fem.Expression(hessian, points)
        self.shape_jacobian = dolfinx.fem.Expression(F, points)
        index_map = mesh.topology.index_map(mesh.topology.dim)
        self.cells = np.arange(index_map.size_local + index_map.num_ghosts, dtype=np.int32)
        self.mesh = mesh
        shape = hessian.ufl_shape
        self.size = shape[0] * shape[1]  # the tensor as a (size x size) matrix
        self.form = hessian_in_shape_jacobian(self.values, X, cellname, degree, interior,
                                              stretch)
        self.project = True  # False: the tensor as it is (the form is then the exact Hessian)

    def update(self) -> None:
        """Evaluate d^2 f / dF^2 at the current X and project it (X's ghosts up to date)."""
        m = self.size
        H = self.expression.eval(self.mesh, self.cells).reshape(-1, m, m)
        H = 0.5 * (H + H.transpose(0, 2, 1))
        if self.project:
            done = np.zeros(len(H), dtype=bool)
            if m == 4:
                F = self.shape_jacobian.eval(self.mesh, self.cells).reshape(-1, m)
                H, done = _project_isotropic(H, F)
            eigenvalues, vectors = np.linalg.eigh(H[~done])
            H[~done] = np.einsum("nik,nk,njk->nij", vectors, np.maximum(eigenvalues, 0.0),
                                 vectors)
        dofs = self.values.function_space.dofmap.list
        self.values.x.array.reshape(-1, m * m)[dofs] = H.reshape(*dofs.shape, m * m)


def _project_isotropic(H: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positive semi-definite projections of 2D Hessians of f(|F|^2, det F), in closed form.

    Such a Hessian is 2 f_1 I + f_2 d^2 det + terms in span{F, cof F}: span{F, cof F} and its
    orthogonal complement are invariant. An orthonormal basis (a, b, c, d) of the two comes
    from the eigenspaces of d^2 det (F + cof F is in the +1 one, F - cof F in the -1 one); in
    it H is a 2 x 2 block on (a, b) and two eigenvalues on c and d. Returns the projections
    and where H had this structure (to 1e-10); the others are returned unchanged, for ``eigh``.
    """
    # einsum, not matmul: BLAS threads on the shared cores made (n, 4) @ (4, 4) 5x slower
    G = np.einsum("ni,ij->nj", F, _DET_HESSIAN)  # cof F
    basis = []
    for space, v in ((_PLUS, F + G), (_MINUS, F - G)):
        alpha = np.einsum("ni,ki->nk", v, space)  # v in the space's basis
        norm = np.linalg.norm(alpha, axis=1, keepdims=True)
        # v = 0: f restricted to this space is a multiple of the identity, any basis will do
        alpha = np.where(norm > 0, alpha / np.where(norm > 0, norm, 1.0), [1.0, 0.0])
        turned = np.stack([-alpha[:, 1], alpha[:, 0]], axis=1)
        basis.append((np.einsum("nk,ki->ni", alpha, space),
                      np.einsum("nk,ki->ni", turned, space)))
    (a, c), (b, d) = basis
    Ha, Hb, Hc, Hd = (np.einsum("nij,nj->ni", H, v) for v in (a, b, c, d))

    def dot(u, v):
        return np.einsum("ni,ni->n", u, v)

    off = np.stack([dot(a, Hc), dot(a, Hd), dot(b, Hc), dot(b, Hd), dot(c, Hd)])
    structured = np.abs(off).max(axis=0) <= 1e-10 * np.abs(H).max(axis=(1, 2))
    haa, hab, hbb = dot(a, Ha), dot(a, Hb), dot(b, Hb)
    mean, radius = 0.5 * (haa + hbb), np.hypot(0.5 * (haa - hbb), hab)
    phi = 0.5 * np.arctan2(2.0 * hab, haa - hbb)  # the larger eigenvalue's eigenvector's angle
    cos, sin = np.cos(phi)[:, None], np.sin(phi)[:, None]
    vectors = np.stack([cos * a + sin * b, cos * b - sin * a, c, d], axis=2)
    values = np.stack([mean + radius, mean - radius, dot(c, Hc), dot(d, Hd)], axis=1)
    projected = np.einsum("nik,nk,njk->nij", vectors, np.maximum(values, 0.0), vectors)
    return np.where(structured[:, None, None], projected, H), structured
