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

In 2D the projection is in closed form in UFL (``forms.shape_energy.projected_hessian``), so
the Newton matrix's form evaluates and projects the tensor where it assembles. LAPACK's
batched ``eigh`` of 160,000 4 x 4 matrices took 2.4 s, three times a Newton step of the same
mesh, and a closed form in numpy on the tensors evaluated by a dolfinx ``Expression`` still
took a quarter of an order-2 polish (random domain 34: 41 s of 194). In 3D the tensors are
evaluated by an ``Expression`` at the energy's own quadrature points, projected by ``eigh``
and held in a quadrature-element Function, which the form reads.
"""

import basix.ufl
import dolfinx
import numpy as np

from ufl_smooth.forms.shape_energy import (
    hessian_in_shape_jacobian,
    projected_hessian,
    quadrature_rule,
)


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
        self.mesh = mesh
        shape = hessian.ufl_shape
        self.size = shape[0] * shape[1]  # the tensor as a (size x size) matrix
        rule = quadrature_rule(cellname, degree, interior)
        self.points = rule["quadrature_points"]
        self.in_form = self.size == 4  # 2D: the closed form is in the form itself
        if self.in_form:
            self._on = dolfinx.fem.Constant(mesh, 1.0)
            self.tensor = projected_hessian(hessian, F, self._on)
        else:
            element = basix.ufl.quadrature_element(
                cellname, value_shape=shape, points=self.points,
                weights=rule["quadrature_weights"])
            self.tensor = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, element))
            self.expression = dolfinx.fem.Expression(hessian, self.points)
            index_map = mesh.topology.index_map(mesh.topology.dim)
            self.cells = np.arange(index_map.size_local + index_map.num_ghosts, dtype=np.int32)
        self.form = hessian_in_shape_jacobian(self.tensor, X, cellname, degree, interior,
                                              stretch)
        self.project = True  # False: the tensor as it is (the form is then the exact Hessian)

    @property
    def project(self) -> bool:
        """Whether the form's tensor is projected (else the form is the exact Hessian)."""
        return self._project

    @project.setter
    def project(self, value: bool) -> None:
        self._project = bool(value)
        if self.in_form:
            self._on.value = float(self._project)

    def update(self) -> None:
        """Evaluate d^2 f / dF^2 at the current X and project it (X's ghosts up to date).

        In 2D there is nothing to do: the form evaluates the projection where it assembles.
        """
        if self.in_form:
            return
        m = self.size
        H = self.expression.eval(self.mesh, self.cells).reshape(-1, m, m)
        H = 0.5 * (H + H.transpose(0, 2, 1))
        if self.project:
            eigenvalues, vectors = np.linalg.eigh(H)
            H = np.einsum("nik,nk,njk->nij", vectors, np.maximum(eigenvalues, 0.0), vectors)
        dofs = self.tensor.function_space.dofmap.list
        self.tensor.x.array.reshape(-1, m * m)[dofs] = H.reshape(*dofs.shape, m * m)


