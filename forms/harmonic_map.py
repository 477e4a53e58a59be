"""The harmonic-map smoothing form of Hansen et al. (Eq. 15, discretised as Eq. 33).

The unknown is the vector field X of node positions on a fixed *integration mesh*. All
integrals are taken over the reference cell: with J the Jacobian of the integration mesh,
``grad_xi f = grad(f) * J`` and ``d xi = dx / |det J|``, so the integration mesh cancels and
only has to be non-degenerate.

The functions below are the single definition used by the ``ufl_smooth`` package; the end of
the file instantiates them on an abstract Q1 mesh so that ``ffcx forms/harmonic_map.py``
compiles them like any ffcx demo form file.
"""

import basix.ufl
import ufl

# Maps the reference right triangle onto the unit equilateral triangle.
EQUILATERAL = ((1.0, 0.5), (0.0, 3.0**0.5 / 2.0))
# Maps the reference tetrahedron onto the regular tetrahedron of unit edge (columns: edges
# from vertex 0; the first two are EQUILATERAL's in the plane z = 0).
REGULAR_TETRAHEDRON = ((1.0, 0.5, 0.5), (0.0, 3.0**0.5 / 2.0, 3.0**0.5 / 6.0),
                       (0.0, 0.0, (2.0 / 3.0) ** 0.5))
SIMPLICES = ("triangle", "tetrahedron")


def ideal_simplex(cellname: str):
    """The matrix W mapping the reference simplex onto the regular one (None for tensor cells)."""
    return {"triangle": EQUILATERAL, "tetrahedron": REGULAR_TETRAHEDRON}.get(cellname)


def quadrature_degree(cellname: str, degree: int) -> int:
    """Exact quadrature degree of the (polynomial) reference-space integrand of Eq. 33."""
    return 2 * (degree - 1) if cellname in SIMPLICES else 2 * degree


def reference_gradient(f):
    """Gradient with respect to the reference coordinates xi (of a vector or a scalar f)."""
    return ufl.dot(ufl.grad(f), ufl.Jacobian(ufl.domain.extract_unique_domain(f)))


def reference_measure(mesh, degree: int):
    """Return ``(1 / |det J|, dx)``: the pair whose product integrates over the reference cell."""
    weight = 1 / abs(ufl.JacobianDeterminant(mesh))
    return weight, ufl.dx(mesh, metadata={"quadrature_degree": degree})


def target_metric(T, rule: str = "gram"):
    """Covariant target metric G built from the DG0 target Jacobian T = [t_xi | t_eta].

    ``gram``: G = T^T T (Eqs. 28-30). ``orthogonal``: g12 forced to 0 (Section 5).
    ``sixty``: g12 = sqrt(g11 g22) / 2 (Section 7, used with Eq. 31 on triangles).
    """
    G = T.T * T
    if rule == "gram":
        return G
    if rule == "orthogonal":
        return ufl.diag(ufl.diag_vector(G))
    if rule == "sixty":
        g12 = ufl.sqrt(G[0, 0] * G[1, 1]) / 2
        return ufl.as_matrix([[G[0, 0], g12], [g12, G[1, 1]]])
    raise ValueError(f"unknown metric rule {rule!r}")


def adjugate(G):
    """adj(G) = det(G) G^{-1} of a 2x2 or 3x3 matrix, by Cayley-Hamilton (no division)."""
    identity = ufl.Identity(G.ufl_shape[0])
    if G.ufl_shape[0] == 2:
        return ufl.tr(G) * identity - G
    return (ufl.tr(G) ** 2 - ufl.tr(G * G)) / 2 * identity - ufl.tr(G) * G + G * G


def conductivity(G):
    """A = sqrt(det G) G^{-1} (Eq. 33; Laplace-Beltrami in 3D), as adj(G) / sqrt(det G)."""
    return adjugate(G) / ufl.sqrt(ufl.det(G))


def matrix_sqrt(G):
    """The SPD root of a 2 x 2 SPD matrix, (G + sqrt(det G) I) / sqrt(tr G + 2 sqrt(det G))."""
    root_det = ufl.sqrt(ufl.det(G))
    return (G + root_det * ufl.Identity(2)) / ufl.sqrt(ufl.tr(G) + 2 * root_det)


def residual(X, w, A, degree: int):
    """Eq. 33: sum over cells of the reference integral of (grad_xi X) A : grad_xi w."""
    weight, dx = reference_measure(ufl.domain.extract_unique_domain(X), degree)
    return ufl.inner(ufl.dot(reference_gradient(X), A), reference_gradient(w)) * weight * dx


def smoothness_density(X, equilateral: bool = False):
    """Integrand of Eq. 45, tr(g^-1) sqrt(g) / 2 = |cof grad_xi X|^2 / (2 |det grad_xi X|).

    In 2D |cof F| = |F|, so it is |grad_xi X|^2 / (2 |det grad_xi X|). With ``equilateral``
    the reference cell is the regular simplex, which makes the value independent of the local
    vertex order (simplices only).
    """
    F = reference_gradient(X)
    if equilateral:
        F = F * ufl.inv(ufl.as_matrix(ideal_simplex(_cellname(X))))
    C = F if F.ufl_shape[0] == 2 else ufl.cofac(F)
    return ufl.inner(C, C) / (2 * abs(ufl.det(F)))


def _cellname(f) -> str:
    """The cell name of the mesh f lives on."""
    return ufl.domain.extract_unique_domain(f).ufl_cell().cellname


def smoothness_functional(X, degree: int, equilateral: bool = False):
    """Eq. 45 as a UFL functional over the reference cells."""
    weight, dx = reference_measure(ufl.domain.extract_unique_domain(X), degree)
    if equilateral:
        # d xi_equilateral = |det W| d xi
        weight = weight * abs(ufl.det(ufl.as_matrix(ideal_simplex(_cellname(X)))))
    return smoothness_density(X, equilateral) * weight * dx


# An abstract instance for ffcx: bilinear quadrilaterals, neighbour target metric.
_cell = "quadrilateral"
_coordinate_element = basix.ufl.element(
    "Lagrange", _cell, 1, shape=(2,), lagrange_variant=basix.LagrangeVariant.equispaced
)
_mesh = ufl.Mesh(_coordinate_element)
_V = ufl.FunctionSpace(_mesh, _coordinate_element)
_Q = ufl.FunctionSpace(_mesh, basix.ufl.element("DG", _cell, 0, shape=(2, 2)))

X = ufl.Coefficient(_V)
target_jacobian = ufl.Coefficient(_Q)
_w = ufl.TestFunction(_V)
_q = quadrature_degree(_cell, 1)

F = residual(X, _w, conductivity(target_metric(target_jacobian)), _q)
J_X = ufl.derivative(F, X, ufl.TrialFunction(_V))
J_T = ufl.derivative(F, target_jacobian, ufl.TrialFunction(_Q))
smoothness = smoothness_functional(X, _q + 2)

forms = [F, J_X, J_T, smoothness]
