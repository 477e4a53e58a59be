"""The untangling's projected Newton matrix (ufl_smooth.projected_newton)."""

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from mpi4py import MPI
from petsc4py import PETSc
from test_untangle import orientation_function, setup
from ufl_smooth.forms import shape_energy

from ufl_smooth import gallery
from ufl_smooth.projected_newton import ProjectedHessian
from ufl_smooth.quality import count_inverted
from ufl_smooth.untangle import untangle

MESHES = {
    "Q1": lambda: gallery.perturbed_square(6, "quadrilateral", amplitude=0.3, seed=3),
    "P1": lambda: gallery.perturbed_square(6, "triangle", amplitude=0.3, seed=3),
    "Q2": lambda: gallery.perturbed_square(4, "quadrilateral", amplitude=0.3, seed=3, order=2),
    "P2": lambda: gallery.annulus(3, order=2, cell="triangle"),
    "swan-11": lambda: gallery.swan(11),
    "P1-3D-folded": lambda: gallery.perturbed_cube(4, "tetrahedron", folds=2),
    "Q1-3D": lambda: gallery.perturbed_cube(3, "hexahedron", amplitude=0.3),
}


def parts(mesh):
    """X, the energy's parameters and its UFL density Hessian in F."""
    X, bc, orientation = setup(mesh)
    o = orientation_function(mesh, orientation)
    lam, eps, theta = (dolfinx.fem.Constant(mesh, v) for v in (0.01, 0.3, 1 / 128))
    cellname = mesh.basix_cell().name
    degree = mesh.geometry.cmaps[0].degree
    H = shape_energy.untangling_density_hessian(X, o, lam, eps, theta, cellname)
    F = shape_energy.shape_jacobian(X, o, cellname)[0]
    energy = shape_energy.untangling_energy(X, o, lam, eps, theta, cellname, degree)
    return X, (H, F), energy, cellname, degree


def dense(form) -> np.ndarray:
    """The assembled bilinear form as a dense array (all of it on every rank)."""
    A = dolfinx.fem.petsc.assemble_matrix(dolfinx.fem.form(form))
    A.assemble()
    n = A.getSize()[0]
    index = PETSc.IS().createStride(n, 0, 1, comm=PETSc.COMM_SELF)
    (local,) = A.createSubMatrices(index, index)
    array = local.convert("dense").getDenseArray().copy()
    for obj in (A, index, local):
        obj.destroy()
    return array


@pytest.mark.mpi
@pytest.mark.parametrize("case", list(MESHES))
def test_the_hessian_through_the_shape_jacobian_is_ufls(case):
    """d^2 f / dF^2 contracted with dF(u), dF(v) is UFL's Hessian of the energy (F is linear in
    X), so the projected matrix differs from the exact one only by the projection."""
    X, H, energy, cellname, degree = parts(MESHES[case]())
    V = X.function_space
    exact = ufl.derivative(ufl.derivative(energy, X, ufl.TestFunction(V)), X,
                           ufl.TrialFunction(V))
    through_F = shape_energy.hessian_in_shape_jacobian(H[0], X, cellname, degree)
    A, B = dense(exact), dense(through_F)
    assert np.abs(A - B).max() <= 1e-11 * np.abs(A).max()


def tensors(projection: ProjectedHessian, H) -> tuple[np.ndarray, np.ndarray]:
    """The exact and the projected tensors at every point of every owned cell, (c, q, m, m)."""
    mesh, m = projection.mesh, projection.size
    cells = np.arange(mesh.topology.index_map(mesh.topology.dim).size_local, dtype=np.int32)
    exact = dolfinx.fem.Expression(H, projection.points).eval(mesh, cells)
    if m == 4:  # 2D: the form's own UFL projection
        projected = dolfinx.fem.Expression(projection.tensor, projection.points).eval(mesh,
                                                                                    cells)
    else:
        projection.update()
        dofs = projection.tensor.function_space.dofmap.list[cells]
        projected = projection.tensor.x.array.reshape(-1, m * m)[dofs]
    return tuple(array.reshape(len(cells), -1, m, m) for array in (exact, projected))


@pytest.mark.mpi
@pytest.mark.parametrize("case", list(MESHES))
def test_the_projection_keeps_the_positive_part(case):
    """At every point: the projected tensor is positive semi-definite, equals the exact one where
    that is positive semi-definite, and differs from it by its negative eigenvalues only."""
    X, H, _, cellname, degree = parts(MESHES[case]())
    projection = ProjectedHessian(X, *H, cellname, degree, False)
    exact, projected = tensors(projection, H[0])
    scale = np.abs(exact).max()
    eigenvalues = np.linalg.eigvalsh(0.5 * (exact + exact.transpose(0, 1, 3, 2)))
    assert np.linalg.eigvalsh(projected).min() >= -1e-12 * scale
    positive = eigenvalues.min(axis=2) >= 0
    assert np.abs(projected - exact)[positive].max(initial=0.0) <= 1e-12 * scale
    removed = np.linalg.norm(projected - exact, axis=(2, 3))  # Frobenius: the negative part
    negative = np.linalg.norm(np.minimum(eigenvalues, 0.0), axis=2)
    assert np.abs(removed - negative).max() <= 1e-10 * scale
    # the closed form of 2D (and LAPACK's in 3D) against LAPACK's eigenvectors
    values, vectors = np.linalg.eigh(0.5 * (exact + exact.transpose(0, 1, 3, 2)))
    lapack = np.einsum("cpik,cpk,cpjk->cpij", vectors, np.maximum(values, 0.0), vectors)
    assert np.abs(projected - lapack).max() <= 1e-12 * scale


@pytest.mark.mpi
@pytest.mark.parametrize("p", [1.0, 16.0])
def test_the_closed_form_projects_the_polish_at_ideal_and_stretched_cells(p):
    """The polish's Hessian at ideal cells (F - cof F = 0: the closed form's fallback basis)
    and at stretched ones, against LAPACK's projection; unprojected it is the exact tensor."""
    mesh = gallery.perturbed_square(4, "quadrilateral", amplitude=0.0)
    X, _, orientation = setup(mesh)
    x = X.x.array.reshape(-1, 2)
    x[:, 1] *= np.where(x[:, 0] > 0.5, 1.0, 3.0)  # the cells left of x = 1/2 stretched 3:1
    o = orientation_function(mesh, orientation)
    q = dolfinx.fem.Constant(mesh, p)
    H = shape_energy.polish_density_hessian(X, o, q, "quadrilateral")
    F = shape_energy.shape_jacobian(X, o, "quadrilateral")[0]
    projection = ProjectedHessian(X, H, F, "quadrilateral", 1, False)
    exact, projected = tensors(projection, H)
    values, vectors = np.linalg.eigh(exact)
    lapack = np.einsum("cpik,cpk,cpjk->cpij", vectors, np.maximum(values, 0.0), vectors)
    scale = np.abs(exact).max()
    assert values.min() < -1e-3 * scale  # the stretched cells' tensors are indefinite
    assert np.all(np.isfinite(projected))
    assert np.abs(projected - lapack).max() <= 1e-12 * scale
    projection.project = False
    assert np.abs(tensors(projection, H)[1] - exact).max() <= 1e-14 * scale


@pytest.mark.mpi
def test_the_projected_matrix_is_positive_semi_definite_on_a_folded_mesh():
    """On the folded swan the exact Hessian is indefinite and the projected one is not."""
    X, H, energy, cellname, degree = parts(gallery.swan(11))
    V = X.function_space
    exact = dense(ufl.derivative(ufl.derivative(energy, X, ufl.TestFunction(V)), X,
                                 ufl.TrialFunction(V)))
    projection = ProjectedHessian(X, *H, cellname, degree, False)
    projection.update()
    projected = dense(projection.form)
    scale = np.abs(exact).max()
    assert np.linalg.eigvalsh(exact).min() < -1e-3 * scale
    assert np.linalg.eigvalsh(projected).min() >= -1e-10 * scale


@pytest.mark.mpi
@pytest.mark.parametrize("hessian", ["projected", "exact"])
def test_both_newton_matrices_untangle_the_swan(hessian):
    X, bc, orientation = setup(gallery.swan(21))
    result = untangle(X, [bc], orientation, hessian=hessian)
    assert result.converged and result.inverted_cells == 0 == count_inverted(X, orientation)


def test_an_unknown_hessian_is_refused():
    X, bc, orientation = setup(gallery.swan(5, comm=MPI.COMM_SELF))
    with pytest.raises(ValueError, match="unknown hessian 'newton'"):
        untangle(X, [bc], orientation, hessian="newton")
