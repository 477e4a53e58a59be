"""Projected Newton matrices: a cell energy's Hessian in F made positive semi-definite.

The untangling energy is a sum over quadrature points of a density f(F) of the shape Jacobian
F = grad_xi X W^-1, which is linear in X. Its Hessian is therefore the sum over points of
d^2 f / dF^2 contracted with dF of the trial and test functions
(``forms.shape_energy.hessian_in_shape_jacobian``). Where cells are folded or distorted,
d^2 f / dF^2 is indefinite, the Newton step is no descent direction and the line search
creeps (on the 21 x 21 swan, steps of 0.1 and 0.006 for the first solves, then failures).
Replacing d^2 f / dF^2 at every point by its projection onto the positive semi-definite
tensors (its eigenvalues below zero set to zero) gives a positive semi-definite Newton matrix
that is the exact Hessian wherever the exact one is already positive there (Teran, Sifakis,
Irving and Fedkiw, "Robust quasistatic finite elements and flesh simulation", 2005).

The tensor is evaluated by a dolfinx ``Expression`` of the UFL second derivative at the
energy's own quadrature points and held in a quadrature-element Function, which the Newton
matrix's form reads.
"""

import basix.ufl
import dolfinx
import numpy as np

from ufl_smooth.forms.shape_energy import hessian_in_shape_jacobian, quadrature_rule


class ProjectedHessian:
    """The projected d^2 f / dF^2 of one part's energy, and its Newton matrix form.

    Args:
        X: node positions (the unknown the energy depends on).
        hessian: the UFL tensor d^2 f / dF^2 (shape (d, d, d, d)) at X.
        cellname, degree, interior: the energy's quadrature rule
            (``forms.shape_energy.quadrature_rule``).
    """

    def __init__(self, X: dolfinx.fem.Function, hessian, cellname: str, degree: int,
                 interior: bool):
        mesh = X.function_space.mesh
        rule = quadrature_rule(cellname, degree, interior)
        points = rule["quadrature_points"]
        element = basix.ufl.quadrature_element(
            cellname, value_shape=hessian.ufl_shape, points=points,
            weights=rule["quadrature_weights"])
        self.values = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, element))
        self.expression = dolfinx.fem.Expression(hessian, points)
        index_map = mesh.topology.index_map(mesh.topology.dim)
        self.cells = np.arange(index_map.size_local + index_map.num_ghosts, dtype=np.int32)
        self.mesh = mesh
        shape = hessian.ufl_shape
        self.size = shape[0] * shape[1]  # the tensor as a (size x size) matrix
        self.form = hessian_in_shape_jacobian(self.values, X, cellname, degree, interior)

    def update(self) -> None:
        """Evaluate d^2 f / dF^2 at the current X and project it (X's ghosts up to date)."""
        m = self.size
        H = self.expression.eval(self.mesh, self.cells).reshape(len(self.cells), -1, m, m)
        H = 0.5 * (H + H.transpose(0, 1, 3, 2))
        eigenvalues, vectors = np.linalg.eigh(H)
        projected = np.einsum("cpik,cpk,cpjk->cpij", vectors, np.maximum(eigenvalues, 0.0),
                              vectors)
        dofs = self.values.function_space.dofmap.list
        self.values.x.array.reshape(-1, m * m)[dofs] = projected.reshape(*dofs.shape, m * m)
