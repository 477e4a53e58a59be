"""Cell energies of the quality layer: Garanzha's untangling barrier and a Winslow polish.

Both are sums over cells of reference-cell integrals of a density of the *shape Jacobian*
``F = grad_xi X W^-1`` (W maps the reference cell onto the ideal one: the identity for the unit
square, ``EQUILATERAL`` for triangles; in the polish a quadrilateral's own box diag(s), see
:func:`shape_jacobian`) and of ``D = det(F) * orientation``, where
``orientation`` is the DG0 field of +-1 that makes D positive on a valid cell. As in
``forms/harmonic_map.py`` the unknown X lives on a fixed integration mesh that cancels out of
every integrand (``grad_xi f = grad(f) J`` and ``d xi = dx / |det J|``).

* :func:`untangling_density`: the regularised barrier of Garanzha, Kaporin, Kudryavtseva,
  Protais, Ray and Sokolov, "Foldover-free maps in 50 lines of code" (ACM TOG 40, 2021),
  Eqs. 2-4: ``((1 - theta) |F|^2 + theta (lam^2 + D^2) / lam) / chi(D, eps)`` written in the
  units of the target value ``lam`` of D, so that it is invariant under scaling of the mesh.
  ``chi(D, eps) = (D + sqrt(eps^2 + D^2)) / 2`` is positive for every D, so folded cells have
  finite energy; as eps -> 0 it tends to max(D, 0) and the energy to a barrier.
* :func:`polish_density`: ``w^p`` with ``w = |F|^2 / (2 D)``, the Winslow (TMOP mu_2) shape
  measure, which is 1 on the ideal cell, larger on any other and infinite on a flat one. A
  large p makes the sum of cell energies approach the worst cell's.

The discrete energy uses :func:`quadrature_rule`, which evaluates the density at the same
points where ``ufl_smooth.quality.jacobian_determinants`` certifies a cell as valid, so that
the barrier acts exactly where validity is checked. The end of the file instantiates the forms
on an abstract Q1 mesh so that ``ffcx forms/shape_energy.py`` compiles them.
"""

import basix.ufl
import ufl

# Same values as in forms/harmonic_map.py (form files import only ufl and basix.ufl): map the
# reference right triangle (tetrahedron) onto the unit equilateral triangle (regular
# tetrahedron).
EQUILATERAL = ((1.0, 0.5), (0.0, 3.0**0.5 / 2.0))
REGULAR_TETRAHEDRON = ((1.0, 0.5, 0.5), (0.0, 3.0**0.5 / 2.0, 3.0**0.5 / 6.0),
                       (0.0, 0.0, (2.0 / 3.0) ** 0.5))
IDEAL_SIMPLICES = {"triangle": EQUILATERAL, "tetrahedron": REGULAR_TETRAHEDRON}

# Share of the weight put on the Lagrange nodes in the degree-2 rule (the rest on Gauss points).
NODE_SHARE = 0.5


def reference_gradient(f):
    """Gradient with respect to the reference coordinates xi (as in forms/harmonic_map.py)."""
    return ufl.grad(f) * ufl.Jacobian(ufl.domain.extract_unique_domain(f))


def quadrature_rule(cellname: str, degree: int, interior: bool = False) -> dict:
    """Integral metadata of the energies: points where the validity check looks, weighted.

    * P1 triangles and tetrahedra: the centroid (F is constant on the cell, so one point is
      exact).
    * Q1 quadrilaterals: the four corners, weight 1/4 each. det(grad_xi X) is affine on a Q1
      cell (its xi*eta terms cancel), so it is positive everywhere iff at the corners; the
      corner densities are the classical corner-Jacobian quad measures (Knupp).
    * Degree 2, and Q1 hexahedra (whose det J is not affine): the Lagrange nodes
      (``NODE_SHARE`` of the weight, uniformly) and the Gauss points of degree
      ``2 (p - 1) + 2`` (simplices) or ``2 p + 2`` (tensor cells), i.e. the points of
      ``ufl_smooth.quality.jacobian_determinants``. The integrands are rational,
      so no rule is exact; this one is a positive rule that sees every checked point.

    ``interior`` drops the nodes, for integration meshes whose det J vanishes at a corner (a
    180-degree corner makes 1 / |det J| infinite there): Gauss points of degree 2 p.
    """
    cell = basix.CellType[cellname]
    # The array namespace (numpy) of basix's arrays: form files import only ufl and basix.ufl.
    xp = basix.geometry(cell).__array_namespace__()
    simplex = cellname in IDEAL_SIMPLICES
    gauss_degree = (2 * (degree - 1) if simplex else 2 * degree) + 2
    if interior:
        points, weights = basix.make_quadrature(cell, max(2 * degree, 1))
    elif degree == 1 and simplex:
        points, weights = basix.make_quadrature(cell, 1)
    elif degree == 1 and cellname == "quadrilateral":
        points = basix.geometry(cell)
        weights = xp.full(len(points), 0.25)
    else:
        nodes = basix.create_element(
            basix.ElementFamily.P, cell, degree, basix.LagrangeVariant.equispaced
        ).points
        gauss, gauss_weights = basix.make_quadrature(cell, gauss_degree)
        volume = gauss_weights.sum()
        points = xp.vstack([nodes, gauss])
        weights = xp.concatenate(
            [xp.full(len(nodes), NODE_SHARE * volume / len(nodes)),
             (1 - NODE_SHARE) * gauss_weights]
        )
    return {"quadrature_rule": "custom", "quadrature_points": points,
            "quadrature_weights": weights}


def shape_jacobian(X, orientation, cellname: str, stretch=None):
    """``(F, D)``: F = grad_xi X W^-1 and its oriented determinant D = det(F) orientation.

    ``stretch``: for quadrilaterals and hexahedra, a per-cell (DG0) vector s of product 1
    that makes the ideal cell the box ``W = diag(s)`` instead of the unit square (cube): a
    rectangle of side ratio s_0 / s_1 is then ideal (F = I up to a factor). The quality
    contract's quad measure (the corner scaled Jacobian) does not see aspect ratio, so the
    polish need not fight it (``ufl_smooth.untangle.POLISH_TARGET``).
    """
    F = reference_gradient(X)
    if cellname in IDEAL_SIMPLICES:
        F = F * ufl.inv(ufl.as_matrix(IDEAL_SIMPLICES[cellname]))
    elif stretch is not None:  # F = grad_xi X diag(s)^-1
        F = F * ufl.diag(ufl.as_vector([1 / stretch[i] for i in range(stretch.ufl_shape[0])]))
    return F, ufl.det(F) * orientation


def reference_measure(X, metadata: dict, cellname: str):
    """``(weight, dx)``: their product integrates over the ideal reference cell."""
    mesh = ufl.domain.extract_unique_domain(X)
    weight = 1 / abs(ufl.JacobianDeterminant(mesh))
    if cellname in IDEAL_SIMPLICES:
        weight = weight * abs(ufl.det(ufl.as_matrix(IDEAL_SIMPLICES[cellname])))
    return weight, ufl.dx(mesh, metadata=metadata)


def chi(D, eps):
    """Garanzha's regularised determinant (D + sqrt(eps^2 + D^2)) / 2, without cancellation.

    For D <= 0 the equal form eps^2 / (2 (sqrt(eps^2 + D^2) - D)) avoids subtracting nearly
    equal numbers; both branches are the same smooth function, so are their derivatives.
    """
    root = ufl.sqrt(eps**2 + D**2)
    return ufl.conditional(ufl.gt(D, 0), (D + root) / 2, eps**2 / (2 * (root - D)))


def untangling_density(F, D, lam, eps, theta):
    """Garanzha's f_eps in units of the target determinant ``lam`` (dimensionless eps).

    ``((1 - theta) |F|^2 / lam + theta (1 + (D / lam)^2)) / chi(D / lam, eps)``: the shape
    term |F|^2 / D (Winslow) and the area term (1 + D^2) / D, both regularised. In 3D the
    shape term is Garanzha et al.'s |F|^2 / D^(2/3): ``|F|^2 / (lam chi)^(2/3)``.
    """
    d = D / lam
    if F.ufl_shape[0] == 3:
        c = chi(d, eps)
        return (1 - theta) * ufl.inner(F, F) / (lam * c) ** (2 / 3) + theta * (1 + d**2) / c
    return ((1 - theta) * ufl.inner(F, F) / lam + theta * (1 + d**2)) / chi(d, eps)


def polish_density(F, D, p):
    """``w^p`` with the shape measure ``w = |F|^2 / (2 D)`` (>= 1, = 1 on the ideal cell).

    In 3D ``w = |F|^2 / (3 D^(2/3))`` (TMOP's mu_302 + 1), likewise >= 1 and 1 when ideal.
    """
    if F.ufl_shape[0] == 3:
        return (ufl.inner(F, F) / (3 * D ** (2 / 3))) ** p
    return (ufl.inner(F, F) / (2 * D)) ** p


def untangling_energy(X, orientation, lam, eps, theta, cellname: str, degree: int,
                      interior: bool = False):
    """Sum over cells of the reference integral of :func:`untangling_density`."""
    F, D = shape_jacobian(X, orientation, cellname)
    weight, dx = reference_measure(X, quadrature_rule(cellname, degree, interior), cellname)
    return untangling_density(F, D, lam, eps, theta) * weight * dx


def untangling_density_hessian(X, orientation, lam, eps, theta, cellname: str):
    """d^2 f / dF^2 of :func:`untangling_density` at X: a tensor of shape (d, d, d, d).

    F = grad_xi X W^-1 is linear in X, so the energy's Hessian is this tensor contracted with
    the shape Jacobians of the trial and test functions (:func:`hessian_in_shape_jacobian`).
    """
    F, _ = shape_jacobian(X, orientation, cellname)
    F = ufl.variable(F)
    f = untangling_density(F, ufl.det(F) * orientation, lam, eps, theta)
    return ufl.diff(ufl.diff(f, F), F)


def polish_density_hessian(X, orientation, p, cellname: str, stretch=None):
    """d^2 (w^p) / dF^2 of :func:`polish_density` at X: a tensor of shape (d, d, d, d)."""
    F, _ = shape_jacobian(X, orientation, cellname, stretch)
    F = ufl.variable(F)
    f = polish_density(F, ufl.det(F) * orientation, p)
    return ufl.diff(ufl.diff(f, F), F)


def hessian_in_shape_jacobian(H, X, cellname: str, degree: int, interior: bool = False,
                              stretch=None):
    """The energy's Newton matrix from a per-point Hessian H in F: sum of H : dF(u) : dF(v).

    With H = :func:`untangling_density_hessian` this is the exact Hessian of
    :func:`untangling_energy`; with H projected onto the positive semi-definite tensors point
    by point it is the projected Newton matrix. ``stretch``: the ideal box of H's F
    (:func:`shape_jacobian`).
    """
    V = X.ufl_function_space()
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    dF_u, _ = shape_jacobian(u, 1.0, cellname, stretch)
    dF_v, _ = shape_jacobian(v, 1.0, cellname, stretch)
    i, j, k, m = ufl.indices(4)
    weight, dx = reference_measure(X, quadrature_rule(cellname, degree, interior), cellname)
    return H[i, j, k, m] * dF_u[k, m] * dF_v[i, j] * weight * dx


# Orthonormal bases of the +1 and -1 eigenspaces of d^2 det F / dF^2 in 2D (it maps G to cof G).
_PLUS = (((2**-0.5, 0.0), (0.0, 2**-0.5)), ((0.0, 2**-0.5), (-(2**-0.5), 0.0)))
_MINUS = (((2**-0.5, 0.0), (0.0, -(2**-0.5))), ((0.0, 2**-0.5), (2**-0.5, 0.0)))


def projected_hessian(H, F, on=1.0):
    """H = d^2 f / dF^2 of a 2D density f(|F|^2, det F), its negative eigenvalues removed.

    Such an H is 2 f_1 I + f_2 d^2 det + terms in span{F, cof F}, so span{a, b} with
    a ~ F + cof F in the +1 eigenspace of d^2 det and b ~ F - cof F in the -1 one, and the
    complements c, d of a and b in those spaces, are invariant: H is a 2 x 2 block B on
    (a, b) and two eigenvalues on c and d. The projection subtracts the negative parts, in
    closed form (Teran et al. 2005). ``on``: 1 projects, 0 gives H itself (a Constant).
    """
    cof = ufl.as_matrix([[F[1, 1], -F[1, 0]], [-F[0, 1], F[0, 0]]])
    size = ufl.sqrt(ufl.inner(F, F))

    def unit(v, fallback):  # v = 0: H is a multiple of the identity there, any unit will do
        norm = ufl.sqrt(ufl.inner(v, v))
        return ufl.conditional(ufl.gt(norm, 1e-14 * size), v / norm, ufl.as_matrix(fallback))

    i, j, k, m = ufl.indices(4)

    def quadratic(u, w):  # u : H : w
        return H[i, j, k, m] * u[i, j] * w[k, m]

    def outer(u, w):
        return ufl.as_tensor(u[i, j] * w[k, m], (i, j, k, m))

    a, b = unit(F + cof, _PLUS[0]), unit(F - cof, _MINUS[0])
    plus, minus = ([ufl.as_matrix(e) for e in space] for space in (_PLUS, _MINUS))
    haa, hab, hbb = quadratic(a, a), quadratic(a, b), quadratic(b, b)
    hcc = sum(quadratic(e, e) for e in plus) - haa  # the trace on a space less a's part
    hdd = sum(quadratic(e, e) for e in minus) - hbb
    mean, radius = (haa + hbb) / 2, ufl.sqrt(((haa - hbb) / 2) ** 2 + hab**2)
    low, high = ufl.min_value(mean - radius, 0.0), ufl.min_value(mean + radius, 0.0)
    # B's negative part: (low + high) / 2 I + g (B - mean I), g the divided difference of
    # min(., 0) (0 where the radius is: there high = low)
    g = (high - low) / (2 * ufl.max_value(radius, 1e-300))
    aa, bb = outer(a, a), outer(b, b)
    negative = (ufl.min_value(hcc, 0.0) * (sum(outer(e, e) for e in plus) - aa)
                + ufl.min_value(hdd, 0.0) * (sum(outer(e, e) for e in minus) - bb)
                + (low + high) / 2 * (aa + bb)
                + g * ((haa - mean) * aa + hab * (outer(a, b) + outer(b, a)) + (hbb - mean) * bb))
    return H - on * negative


def polish_energy(X, orientation, p, cellname: str, degree: int, interior: bool = False,
                  stretch=None):
    """Sum over cells of the reference integral of :func:`polish_density`.

    ``stretch`` (quadrilaterals, hexahedra): each cell's ideal box (:func:`shape_jacobian`);
    its product is 1, so D and the reference measure are those of the unit square (cube).
    """
    F, D = shape_jacobian(X, orientation, cellname, stretch)
    weight, dx = reference_measure(X, quadrature_rule(cellname, degree, interior), cellname)
    return polish_density(F, D, p) * weight * dx


def oriented_area(X, orientation, cellname: str, degree: int):
    """Sum over cells of the reference integral of D (exact Gauss rule: D is polynomial)."""
    _, D = shape_jacobian(X, orientation, cellname)
    dim = 3 if cellname in ("tetrahedron", "hexahedron") else 2
    exact = dim * (degree - 1) if cellname in IDEAL_SIMPLICES else dim * degree - 1
    weight, dx = reference_measure(X, {"quadrature_degree": max(exact, 0)}, cellname)
    return D * weight * dx


def reference_volume(X, cellname: str, degree: int):
    """Sum over cells of the ideal reference cell's area (the normaliser of mean D)."""
    weight, dx = reference_measure(X, {"quadrature_degree": 0}, cellname)
    return weight * dx


# An abstract instance for ffcx: bilinear quadrilaterals.
_cell = "quadrilateral"
_coordinate_element = basix.ufl.element(
    "Lagrange", _cell, 1, shape=(2,), lagrange_variant=basix.LagrangeVariant.equispaced
)
_mesh = ufl.Mesh(_coordinate_element)
_V = ufl.FunctionSpace(_mesh, _coordinate_element)
_S = ufl.FunctionSpace(_mesh, basix.ufl.element("DG", _cell, 0))
_R = ufl.FunctionSpace(_mesh, basix.ufl.real_element(_cell, ()))

X = ufl.Coefficient(_V)
orientation = ufl.Coefficient(_S)
lam, eps, theta, p = (ufl.Constant(_mesh) for _ in range(4))
_w, _dX = ufl.TestFunction(_V), ufl.TrialFunction(_V)

untangling = untangling_energy(X, orientation, lam, eps, theta, _cell, 1)
untangling_residual = ufl.derivative(untangling, X, _w)
untangling_hessian = ufl.derivative(untangling_residual, X, _dX)
polish = polish_energy(X, orientation, p, _cell, 1)
polish_residual = ufl.derivative(polish, X, _w)
polish_hessian = ufl.derivative(polish_residual, X, _dX)
# the projected Newton matrix of the polish (``ufl_smooth.projected_newton``)
polish_projected_hessian = hessian_in_shape_jacobian(
    projected_hessian(polish_density_hessian(X, orientation, p, _cell),
                      shape_jacobian(X, orientation, _cell)[0]), X, _cell, 1)

forms = [untangling, untangling_residual, untangling_hessian,
         polish, polish_residual, polish_hessian, polish_projected_hessian]
