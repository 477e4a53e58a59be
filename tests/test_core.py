"""The core mathematics: identity, fixed points, Jacobian, convergence, serial == parallel."""

import numpy as np
import pytest
from helpers import max_over_ranks, nodes_by_input_index, smoothing_problem, taylor_orders
from mpi4py import MPI
from petsc4py import PETSc

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.coordinates import boundary_condition, coordinate_function

pytestmark = pytest.mark.mpi


@pytest.mark.parametrize("cell", ["quadrilateral", "triangle"])
def test_identity_property(cell):
    """With the input mesh's own metric, the input mesh solves the system (Section 6)."""
    mesh = gallery.perturbed_square(13, cell, amplitude=0.4)
    problem, X, _ = smoothing_problem(mesh, target="current")
    problem.solver.computeFunction(X.x.petsc_vec, problem.b)
    F = problem.b.norm()
    problem.solver.computeJacobian(X.x.petsc_vec, problem.A)
    scale = problem.A.norm() * X.x.petsc_vec.norm()
    assert F <= 1e-12 * scale
    result = ufl_smooth.smooth(mesh, method="paper", target="current")
    assert result.converged
    moved = np.abs(result.mesh.geometry.x - mesh.geometry.x).max(initial=0.0)
    assert max_over_ranks(moved) <= 1e-12


@pytest.mark.parametrize("build", [
    lambda: gallery.uniform_square(9, "quadrilateral"),
    lambda: gallery.uniform_square(9, "triangle"),
    lambda: gallery.equilateral(8, 7),
], ids=["uniform-quads", "right-triangles", "equilateral"])
def test_neighbour_fixed_points(build):
    """Uniform grids are left where they are by the neighbour rule (docs/method.md section 2)."""
    mesh = build()
    result = ufl_smooth.smooth(mesh, method="paper", target="neighbour")
    assert result.converged
    moved = np.abs(result.mesh.geometry.x - mesh.geometry.x).max(initial=0.0)
    assert max_over_ranks(moved) <= 1e-10


@pytest.mark.parametrize("cell,target,ghost", [
    ("quadrilateral", "neighbour", "continuous"),
    ("quadrilateral", "orthogonal", "normal"),
    ("quadrilateral", "neighbour", "spacing"),
    ("triangle", "neighbour", "continuous"),
    ("triangle", "paper-triangle", "normal"),
])
def test_taylor_jacobian(cell, target, ghost):
    """|F(X + h dX) - F(X) - h J dX| falls like h^2: the chain-rule Jacobian is exact."""
    mesh = gallery.perturbed_square(9, cell, amplitude=0.4, seed=3)
    orders = taylor_orders(mesh, target, ghost)
    assert orders.min() >= 1.9, orders


@pytest.mark.parametrize("cell,order", [("quadrilateral", 2), ("triangle", 1)])
def test_target_map_made_in_chunks_is_made_in_one(monkeypatch, cell, order):
    """M summed a few cells at a time (rows across chunks, repeats within) is M made at once."""
    from ufl_smooth import target

    mesh = gallery.perturbed_square(9, cell, amplitude=0.3, seed=4, order=order)
    X = coordinate_function(mesh)
    rule = "neighbour" if cell == "quadrilateral" else "paper-triangle"
    maps = []
    for chunk in (target.MAP_CHUNK, 5):
        monkeypatch.setattr(target, "MAP_CHUNK", chunk)
        maps.append(target.build_target(X, rule, "normal"))
    whole, chunked = maps
    assert chunked.M.getInfo()["nz_used"] == whole.M.getInfo()["nz_used"] > 0
    difference = chunked.M.copy()
    difference.axpy(-1.0, whole.M)
    assert difference.norm() <= 1e-14 * whole.M.norm()
    for target_map in (*maps, difference):
        target_map.destroy()


def test_newton_quadratic_and_picard_linear():
    """Newton converges quadratically near the solution; Picard needs many more steps."""
    mesh = gallery.perturbed_square(21)
    newton = ufl_smooth.smooth(mesh, method="paper", solver="newton", rtol=1e-10)
    picard = ufl_smooth.smooth(mesh, method="paper", solver="picard", rtol=1e-6, max_it=600)
    assert newton.converged and picard.converged
    r = np.array(newton.residual_history) / newton.residual_history[0]
    # Observed order log(r_{k+1}) / log(r_k) on the steps above round-off.
    k = np.flatnonzero((r[1:] > 1e-13) & (r[:-1] < 1e-1))
    assert len(k) >= 1
    orders = np.log(r[k + 1]) / np.log(r[k])
    assert orders.min() >= 1.8, orders
    assert newton.iterations <= 6
    # Picard's rate is linear: ~330 steps to 1e-6 here, against Newton's 5 to 1e-10.
    assert picard.iterations >= 20 * newton.iterations
    # Both go to the same mesh (Picard's slow rate leaves it ~1e-4 short; h = 0.05).
    diff = np.abs(newton.mesh.geometry.x - picard.mesh.geometry.x).max(initial=0.0)
    assert max_over_ranks(diff) < 1e-3


@pytest.mark.parametrize("build", [lambda: gallery.swan(21), lambda: gallery.perturbed_square(21)],
                         ids=["swan-21", "perturbed-square"])
def test_untangles_and_smooths(build):
    """The folded swan TFI and a perturbed grid converge, unfolded, smoother, boundary kept."""
    mesh = build()
    result = ufl_smooth.smooth(mesh, method="paper")
    assert result.converged
    assert result.residual_history[-1] <= 1e-6 * result.residual_history[0]
    assert result.inverted_cells_after == 0
    assert result.nsf_history[-1] < 1.0
    X = coordinate_function(mesh)
    dofs = boundary_condition(X).dof_indices()[0]
    moved = np.abs(result.coordinates.x.array[dofs] - X.x.array[dofs]).max(initial=0.0)
    assert max_over_ranks(moved) <= 1e-12


def test_swan_is_folded():
    mesh = gallery.swan(21)
    result = ufl_smooth.smooth(mesh, method="paper")
    assert result.inverted_cells_before > 0


@pytest.mark.parametrize("build", [lambda comm: gallery.swan(21, comm=comm),
                                   lambda comm: gallery.perturbed_square(15, "triangle",
                                                                         comm=comm)],
                         ids=["swan", "triangles"])
def test_serial_equals_parallel(build):
    """The run on all ranks gives the same nodes as a run on one rank, to 1e-10."""
    world = ufl_smooth.smooth(build(MPI.COMM_WORLD), method="paper", target="neighbour")
    alone = ufl_smooth.smooth(build(MPI.COMM_SELF), method="paper", target="neighbour",
                              petsc_options_prefix=f"self{MPI.COMM_WORLD.rank}_")
    assert world.converged and alone.converged
    assert world.iterations == alone.iterations
    x_world = nodes_by_input_index(world.mesh)
    x_alone = alone.mesh.geometry.x[:, :2][np.argsort(alone.mesh.geometry.input_global_indices)]
    assert np.abs(x_world - x_alone).max() <= 1e-10


def test_negatively_oriented_mesh():
    """A clockwise (negatively oriented) valid grid is smoothed without spurious folds."""
    result = ufl_smooth.smooth(gallery.half_annulus(21, 9), method="paper")
    assert result.converged and result.inverted_cells_before == 0
    assert result.inverted_cells_after == 0


def test_reason_is_reported():
    result = ufl_smooth.smooth(gallery.swan(21), method="paper", max_it=2)
    assert not result.converged and result.reason == PETSc.SNES.ConvergedReason.DIVERGED_MAX_IT


@pytest.mark.parametrize("cell", ["triangle", "tetrahedron"])
def test_user_target_function_and_callable(cell):
    """A DG0 target given by the user acts like the built-in rule with the same values (the
    regular simplex, ``equilateral``), in 2D and 3D."""
    import dolfinx
    from ufl_smooth.forms.harmonic_map import EQUILATERAL, REGULAR_TETRAHEDRON

    from ufl_smooth.target import tensor_space

    if cell == "triangle":
        mesh, ideal = gallery.perturbed_square(11, "triangle", amplitude=0.4), EQUILATERAL
    else:
        mesh, ideal = gallery.perturbed_cube(5, "tetrahedron", 0.15), REGULAR_TETRAHEDRON
    T = dolfinx.fem.Function(tensor_space(mesh))
    T.x.array.reshape(-1, np.size(ideal))[:] = np.array(ideal).ravel()
    reference = ufl_smooth.smooth(mesh, method="paper", target="equilateral")
    for target in (T, lambda X: T):
        result = ufl_smooth.smooth(mesh, method="paper", target=target)
        assert result.converged and result.target == "user"
        diff = np.abs(result.mesh.geometry.x - reference.mesh.geometry.x).max(initial=0.0)
        assert max_over_ranks(diff) <= 1e-12
    assert max_over_ranks(np.abs(reference.mesh.geometry.x - mesh.geometry.x).max()) > 1e-3
