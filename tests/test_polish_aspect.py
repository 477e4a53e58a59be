"""The polish against each quadrilateral's own box (``untangle.POLISH_TARGET = "aspect"``)."""

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from helpers import interior_perturbation, max_over_ranks, nodes_by_input_index
from mpi4py import MPI
from test_untangle import (
    boundary_change,
    energy_taylor_remainders,
    orders,
    orientation_function,
    setup,
    worst_sj,
)
from test_untangle_projected import dense
from ufl_smooth.forms import shape_energy

from ufl_smooth import gallery
from ufl_smooth.coordinates import mesh_with_coordinates
from ufl_smooth.meshes import create_mesh, structured_quads
from ufl_smooth.projected_newton import ProjectedHessian
from ufl_smooth.quality import count_inverted
from ufl_smooth.untangle import ASPECT_RAMP, _Energy, _ramp, improve, polish_stage


def graded_grid(nx=7, ny=9, wall=0.01, shear=0.0, degree=1, scale=1.0, height=1.0,
                comm=MPI.COMM_WORLD):
    """A boundary-layer grid of [0, 1] x [0, height]: rows growing geometrically from ``wall``.

    Every cell is a rectangle (a parallelogram of angle atan(1 / shear) with ``shear``), of
    side ratio from 1 / (nx - 1) : wall height (about 17 : 1 here) down to about 1 : 3; with
    ``height`` 0.1 from 167 : 1 to 4 : 1 (all above ``ASPECT_RAMP``: every box kept).
    """
    growth = _growth(ny - 1, wall)
    rows = np.concatenate([[0.0], np.cumsum(wall * growth ** np.arange(ny - 1))])
    rows *= height / rows[-1]
    # degree 2: the mid-nodes halfway, so that every cell is an affine image of the square
    rows = np.interp(np.linspace(0, ny - 1, degree * (ny - 1) + 1), np.arange(ny), rows)
    columns = np.linspace(0.0, 1.0, degree * (nx - 1) + 1)
    X, Y = np.meshgrid(columns, rows, indexing="xy")
    x = scale * np.stack([(X + shear * Y).ravel(), Y.ravel()], axis=1)
    return create_mesh(comm, structured_quads(nx, ny, degree), x, "quadrilateral", degree)


def _growth(n: int, wall: float) -> float:
    """q with wall (1 + q + ... + q^(n-1)) = 1 (bisection)."""
    low, high = 1.0 + 1e-12, 3.0
    for _ in range(200):
        q = 0.5 * (low + high)
        low, high = (low, q) if wall * (q**n - 1) / (q - 1) > 1.0 else (q, high)
    return 0.5 * (low + high)


def box(X, orientation):
    """The polish's ideal box of each owned cell (``_Energy.stretch``), (cells, dim)."""
    mesh = X.function_space.mesh
    stretch = _Energy(X, orientation).stretch(X)
    num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
    dofs = stretch.function_space.dofmap.list[:num_owned, 0]
    return stretch.x.array.reshape(-1, mesh.topology.dim)[dofs]


def aspect_energy(X, o, p, stretch):
    """The polish's sum of w^p against the boxes ``stretch``."""
    mesh = X.function_space.mesh
    return shape_energy.polish_energy(X, o, dolfinx.fem.Constant(mesh, p),
                                      mesh.basix_cell().name, mesh.geometry.cmaps[0].degree,
                                      stretch=stretch)


def assemble(form) -> float:
    return MPI.COMM_WORLD.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(form)),
                                    op=MPI.SUM)


def kept_ratio(r):
    """The target side ratio of a cell of side ratio r: 1 up to r1, r from r2 on, log-linear
    between (``untangle.ASPECT_RAMP``), written out for r >= 1."""
    r1, r2 = ASPECT_RAMP
    if r <= r1:
        return 1.0
    if r >= r2:
        return r
    return r2 ** (np.log(r / r1) / np.log(r2 / r1))


@pytest.mark.mpi
@pytest.mark.parametrize("height", [1.0, 0.1])
def test_the_box_is_the_cells_side_ratio_and_ignores_scale(height):
    """On a grid of rectangles the box is (sqrt(t), 1 / sqrt(t)) with t the kept side ratio
    of a / b: product 1; scaling the mesh changes nothing."""
    boxes = []
    for scale in (1.0, 7.0):
        X, _, orientation = setup(graded_grid(scale=scale, height=height))
        boxes.append(box(X, orientation))
        mesh = X.function_space.mesh
        num_owned = mesh.topology.index_map(2).size_local
        corners = X.x.array.reshape(-1, 2)[X.function_space.dofmap.list[:num_owned]]
        a = np.linalg.norm(corners[:, 1] - corners[:, 0], axis=1)  # along xi_0
        b = np.linalg.norm(corners[:, 2] - corners[:, 0], axis=1)  # along xi_1
        t = [kept_ratio(r) if r >= 1 else 1 / kept_ratio(1 / r) for r in a / b]
        assert np.allclose(boxes[-1][:, 0] / boxes[-1][:, 1], t, rtol=1e-12)
        assert np.allclose(boxes[-1].prod(axis=1), 1.0, rtol=1e-12)
        assert max_over_ranks(float((a / b).max(initial=0.0))) > 10.0  # stretched indeed
    assert np.allclose(boxes[0], boxes[1], rtol=1e-12)


def test_the_kept_ratio_is_continuous_and_monotone():
    """``_ramp`` in 2D: log s = +-log(t) / 2, t continuous and increasing in r."""
    r = np.exp(np.linspace(0.0, np.log(10.0), 2001))
    t = np.exp(2 * _ramp(np.log(r)[:, None] / 2)[:, 0])
    assert np.allclose(t, [kept_ratio(v) for v in r], rtol=1e-12)
    assert np.all(np.diff(t) >= 0) and np.abs(np.diff(np.log(t))).max() < 0.01
    assert np.allclose(_ramp(-np.log(r)[:, None] / 2), -_ramp(np.log(r)[:, None] / 2))


@pytest.mark.mpi
@pytest.mark.parametrize("degree", [1, 2])
def test_w_is_one_over_the_scaled_jacobian_of_a_parallelogram(degree):
    """A parallelogram of angle theta against its own box: F = [[1, cos], [0, sin]] up to a
    factor, w = 1 / sin(theta) at every point, the contract's corner scaled Jacobian's
    inverse whatever the side ratio; the unit square's w also sees the side ratio."""
    shear = 0.4
    X, _, orientation = setup(graded_grid(shear=shear, degree=degree, height=0.1))
    o = orientation_function(X.function_space.mesh, orientation)
    sin = 1.0 / np.hypot(1.0, shear)
    stretch = _Energy(X, orientation).stretch(X)
    cells = X.function_space.mesh.topology.index_map(2).size_global
    for p in (1.0, 4.0):
        assert assemble(aspect_energy(X, o, p, stretch)) == pytest.approx(
            cells * sin**-p, rel=1e-12)
        assert assemble(aspect_energy(X, o, p, None)) > 2 * cells * sin**-p
    assert worst_sj(X, orientation) == pytest.approx(sin, rel=1e-12)


CASES = {
    "Q1": lambda: graded_grid(),
    "Q1-perturbed": lambda: gallery.perturbed_square(6, amplitude=0.3, seed=3),
    "Q2": lambda: gallery.perturbed_square(4, amplitude=0.3, seed=3, order=2),
    "Q1-3D": lambda: gallery.perturbed_cube(3, "hexahedron", amplitude=0.3),
}


def _perturbed_parts(case, p):
    """X (moved off the box's mesh by a smooth perturbation), its bc, o and aspect energy."""
    X, bc, orientation = setup(CASES[case]())
    o = orientation_function(X.function_space.mesh, orientation)
    stretch = _Energy(X, orientation).stretch(X)  # the box of the start, fixed from here on
    scale = max_over_ranks(float(np.abs(X.x.array).max()))
    X.x.array[:] += 0.002 * scale * interior_perturbation(X, bc)
    X.x.scatter_forward()
    return X, bc, o, stretch, aspect_energy(X, o, p, stretch)


@pytest.mark.mpi
@pytest.mark.parametrize("case", list(CASES))
def test_taylor_hessian_and_gradient_against_the_box(case):
    """UFL's residual and Hessian of the aspect energy are its derivatives: h^2 remainders."""
    X, bc, _, _, E = _perturbed_parts(case, 8.0)
    first, second = energy_taylor_remainders(X, bc, E)
    assert np.all(orders(second) >= 1.9), (second, orders(second))
    assert np.all(orders(first) >= 1.9), (first, orders(first))


@pytest.mark.mpi
@pytest.mark.parametrize("case", ["Q1", "Q2", "Q1-3D"])
@pytest.mark.parametrize("p", [1.0, 16.0])
def test_the_projected_path_takes_the_box(case, p):
    """``ProjectedHessian`` with the box: unprojected it is UFL's exact Hessian of the aspect
    energy, projected it is positive semi-definite (the density is still f(|F|^2, det F))."""
    X, _, o, stretch, E = _perturbed_parts(case, p)
    mesh = X.function_space.mesh
    cellname, degree = mesh.basix_cell().name, mesh.geometry.cmaps[0].degree
    q = dolfinx.fem.Constant(mesh, p)
    projection = ProjectedHessian(
        X, shape_energy.polish_density_hessian(X, o, q, cellname, stretch),
        shape_energy.shape_jacobian(X, o, cellname, stretch)[0], cellname, degree, False,
        stretch)
    V = X.function_space
    exact = dense(ufl.derivative(ufl.derivative(E, X, ufl.TestFunction(V)), X,
                                 ufl.TrialFunction(V)))
    projection.project = False
    projection.update()
    assert np.abs(exact - dense(projection.form)).max() <= 1e-10 * np.abs(exact).max()
    projection.project = True
    projection.update()
    assert np.linalg.eigvalsh(dense(projection.form)).min() >= -1e-10 * np.abs(exact).max()


@pytest.mark.mpi
@pytest.mark.parametrize("degree", [1, 2])
def test_a_graded_grid_of_rectangles_is_a_fixed_point(degree):
    """Against its own boxes every cell is ideal (w = 1, the least energy): the polish leaves
    the graded grid where it is. Against the unit square it moves the nodes and skews the
    cells (the worst corner scaled Jacobian falls from 1), which the contract rejects."""
    X, bc, orientation = setup(graded_grid(degree=degree, height=0.1))
    assert np.all(box(X, orientation).max(axis=1) ** 2 >= ASPECT_RAMP[1])  # every box kept
    x0 = X.x.array.copy()
    record = improve(X, [bc], orientation, target="aspect")
    cells = X.function_space.mesh.topology.index_map(2).size_global
    assert record.energy_history[0] == pytest.approx(cells, rel=1e-12)
    assert max_over_ranks(float(np.abs(X.x.array - x0).max())) < 1e-10
    assert worst_sj(X, orientation) == pytest.approx(1.0, abs=1e-12)
    improve(X, [bc], orientation, target="ideal")
    assert max_over_ranks(float(np.abs(X.x.array - x0).max())) > 1e-3
    assert worst_sj(X, orientation) < 1.0 - 1e-3


def skewed_graded_grid(comm=MPI.COMM_WORLD, degree=1):
    """The graded grid with its interior nodes moved along the rows (cells skewed, sides kept
    almost)."""
    mesh = graded_grid(nx=9, ny=11, degree=degree, comm=comm)
    x = mesh.geometry.x
    interior = np.all((x[:, :2] > 1e-12) & (x[:, :2] < 1 - 1e-12), axis=1)
    x[interior, 0] += 0.0125 * np.sin(9 * x[interior, 0] + 40 * x[interior, 1])
    return mesh


@pytest.mark.mpi
@pytest.mark.parametrize("degree", [1, 2])
def test_the_polish_against_the_box_lifts_a_skewed_boundary_layer(degree):
    """From skewed stretched cells the polish against their boxes lifts the worst corner scaled
    Jacobian near 1; against the unit square it ends lower (it also rounds the cells)."""
    worst = {}
    for target in ("aspect", "ideal"):
        X, bc, orientation = setup(skewed_graded_grid(degree=degree))
        before, x0 = worst_sj(X, orientation), X.x.array.copy()
        record = improve(X, [bc], orientation, p=16.0, target=target)
        assert record.inverted_cells == 0 == count_inverted(X, orientation)
        assert boundary_change(X, bc, x0) < 1e-12
        worst[target] = worst_sj(X, orientation)
    assert worst["aspect"] > max(before, worst["ideal"]) + 0.05, (before, worst)
    assert worst["aspect"] > 0.95, worst


@pytest.mark.mpi
def test_serial_and_parallel_agree_against_the_box():
    results = {}
    for name, comm in [("self", MPI.COMM_SELF), ("world", MPI.COMM_WORLD)]:
        X, bc, orientation = setup(skewed_graded_grid(comm))
        record = improve(X, [bc], orientation, target="aspect")
        results[name] = (nodes_by_input_index(mesh_with_coordinates(X)), record.iterations)
    assert results["self"][1] == results["world"][1]
    assert np.abs(results["self"][0] - results["world"][0]).max() < 1e-8


@pytest.mark.mpi
def test_triangles_keep_the_equilateral_target():
    """The box applies to quadrilaterals only: on triangles both targets give the same nodes.

    Bit for bit serially; in parallel to round-off, since two runs with the same target differ
    there too (MUMPS's parallel sums: 2.8e-17 seen between two runs of "ideal").
    """
    nodes = []
    for target in ("aspect", "ideal"):
        X, bc, orientation = setup(gallery.perturbed_square(9, "triangle", amplitude=0.4))
        improve(X, [bc], orientation, target=target)
        nodes.append(nodes_by_input_index(mesh_with_coordinates(X)))  # local order may differ
    round_off = 0.0 if MPI.COMM_WORLD.size == 1 else 1e-14
    assert np.abs(nodes[0] - nodes[1]).max() <= round_off


def test_an_unknown_target_is_refused():
    with pytest.raises(ValueError, match="unknown polish target"):
        polish_stage("round")
