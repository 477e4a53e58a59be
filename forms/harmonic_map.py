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


def quadrature_degree(cellname: str, degree: int) -> int:
    """Exact quadrature degree of the (polynomial) reference-space integrand of Eq. 33."""
    return 2 * (degree - 1) if cellname == "triangle" else 2 * degree


def reference_gradient(f):
    """Gradient with respect to the reference coordinates xi."""
    return ufl.grad(f) * ufl.Jacobian(ufl.domain.extract_unique_domain(f))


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
        return ufl.as_matrix([[G[0, 0], 0], [0, G[1, 1]]])
    if rule == "sixty":
        g12 = ufl.sqrt(G[0, 0] * G[1, 1]) / 2
        return ufl.as_matrix([[G[0, 0], g12], [g12, G[1, 1]]])
    raise ValueError(f"unknown metric rule {rule!r}")


def conductivity(G):
    """A = sqrt(det G) G^{-1} (Eq. 33), written as adj(G) / sqrt(det G) for 2x2 G."""
    identity = ufl.Identity(2)
    return (ufl.tr(G) * identity - G) / ufl.sqrt(ufl.det(G))


def residual(X, w, A, degree: int):
    """Eq. 33: sum over cells of the reference integral of (grad_xi X) A : grad_xi w."""
    weight, dx = reference_measure(ufl.domain.extract_unique_domain(X), degree)
    return ufl.inner(reference_gradient(X) * A, reference_gradient(w)) * weight * dx


def smoothness_density(X, equilateral: bool = False):
    """Integrand of Eq. 45, (g^11 + g^22) sqrt(g) / 2 = |grad_xi X|^2 / (2 |det grad_xi X|).

    With ``equilateral`` the reference cell is the equilateral triangle, which makes the value
    independent of the local vertex order (triangles only).
    """
    F = reference_gradient(X)
    if equilateral:
        F = F * ufl.inv(ufl.as_matrix(EQUILATERAL))
    return ufl.inner(F, F) / (2 * abs(ufl.det(F)))


def smoothness_functional(X, degree: int, equilateral: bool = False):
    """Eq. 45 as a UFL functional over the reference cells."""
    weight, dx = reference_measure(ufl.domain.extract_unique_domain(X), degree)
    if equilateral:
        # d xi_equilateral = |det EQUILATERAL| d xi
        weight = weight * abs(ufl.det(ufl.as_matrix(EQUILATERAL)))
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
