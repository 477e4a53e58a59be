"""ufl_smooth.untangle: the untangling barrier and the w^p polish (forms/shape_energy.py)."""


import basix
import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from helpers import interior_perturbation, max_over_ranks, nodes_by_input_index
from mpi4py import MPI
from petsc4py import PETSc
from ufl_smooth.forms import shape_energy

from ufl_smooth import gallery
from ufl_smooth.coordinates import boundary_condition, coordinate_function, mesh_with_coordinates
from ufl_smooth.meshes import create_mesh, structured_quads
from ufl_smooth.options import leftover_options
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import count_inverted, scaled_jacobians
from ufl_smooth.reference import corner_cycle
from ufl_smooth.untangle import _exponents, improve, untangle


def folded_delaunay(n=60, moves=4, seed=1, comm=MPI.COMM_WORLD):
    """Delaunay triangles of the unit square with ``moves`` interior nodes pushed 1.4 times the
    way to a neighbour (past it), which folds the triangles round them."""
    import triangle

    cells = x = None
    if comm.rank == 0:
        rng = np.random.default_rng(seed)
        corners = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
        points = np.vstack([corners, rng.uniform(0.05, 0.95, (n, 2))])
        tri = triangle.triangulate({"vertices": points}, "")
        x, cells = tri["vertices"].copy(), tri["triangles"]
        interior = np.flatnonzero(np.all((x > 1e-12) & (x < 1 - 1e-12), axis=1))
        for v in rng.choice(interior, moves, replace=False):
            around = cells[np.any(cells == v, axis=1)]
            u = rng.choice(np.setdiff1d(around, [v]))
            x[v] = x[v] + 1.4 * (x[u] - x[v])
    return create_mesh(comm, cells, x, "triangle")


def setup(mesh):
    X = coordinate_function(mesh)
    bc = boundary_condition(X)
    return X, bc, mesh_orientation(X)


def worst_sj(X, orientation):
    """Global minimum corner scaled Jacobian."""
    sj = scaled_jacobians(X, orientation)
    return MPI.COMM_WORLD.allreduce(float(sj.min(initial=np.inf)), op=MPI.MIN)


def worst_free_corner_sj(X, orientation, bc):
    """Minimum corner scaled Jacobian over corners whose angle the boundary does not fix.

    A corner with itself and both neighbours on the boundary keeps its angle whatever the
    interior nodes do (the chevron's domain corners are 45 and 135 degrees: 0.7071).
    """
    V = X.function_space
    num_owned = V.mesh.topology.index_map(2).size_local
    dofs = V.dofmap.list[:num_owned][:, corner_cycle(V.mesh.basix_cell())]
    fixed = np.zeros(len(X.x.array) // 2, dtype=bool)
    fixed[bc.dof_indices()[0] // 2] = True
    p = X.x.array.reshape(-1, 2)[dofs]
    a, b = np.roll(p, -1, axis=1) - p, np.roll(p, 1, axis=1) - p
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    sj = np.reshape(orientation, (-1, 1)) * cross / (
        np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    f = fixed[dofs]
    free = ~(f & np.roll(f, -1, axis=1) & np.roll(f, 1, axis=1))
    return MPI.COMM_WORLD.allreduce(float(sj[free].min(initial=np.inf)), op=MPI.MIN)


def max_shape_measure(X, orientation) -> float:
    """Global maximum of w = |F|^2 / (2 D) over the energies' quadrature points."""
    V = X.function_space
    mesh = V.mesh
    cell, degree = mesh.basix_cell(), mesh.geometry.cmaps[0].degree
    points = shape_energy.quadrature_rule(cell.name, degree)["quadrature_points"]
    element = basix.create_element(basix.ElementFamily.P, cell, degree,
                                   basix.LagrangeVariant.equispaced)
    tables = element.tabulate(1, points)[1:, :, :, 0]
    num_owned = mesh.topology.index_map(2).size_local
    x = X.x.array.reshape(-1, 2)[V.dofmap.list[:num_owned]]
    F = np.einsum("cdi,apd->cpia", x, tables)
    if cell == basix.CellType.triangle:
        F = F @ np.linalg.inv(np.array(shape_energy.EQUILATERAL))
    D = (F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]) * np.reshape(
        orientation, (-1, 1))
    w = (F**2).sum(axis=(-1, -2)) / (2 * D)
    return max_over_ranks(float(w.max(initial=0.0)))


def boundary_change(X, bc, x0) -> float:
    dofs = bc.dof_indices()[0]
    return max_over_ranks(float(np.abs(X.x.array[dofs] - x0[dofs]).max(initial=0.0)))


def orientation_function(mesh, orientation):
    o = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, ("DG", 0)))
    o.x.array[: len(orientation)] = orientation
    o.x.scatter_forward()
    return o


def energy_form(kind, X, o):
    """The energy of ``kind`` at fixed parameters, on X's mesh."""
    mesh = X.function_space.mesh
    cellname, degree = mesh.basix_cell().name, mesh.geometry.cmaps[0].degree
    if kind == "untangle":
        lam, eps, theta = (dolfinx.fem.Constant(mesh, v) for v in (0.01, 0.3, 1 / 128))
        return shape_energy.untangling_energy(X, o, lam, eps, theta, cellname, degree)
    p = dolfinx.fem.Constant(mesh, 8.0)
    return shape_energy.polish_energy(X, o, p, cellname, degree)


def taylor_remainders(mesh, kind):
    """|R(X + h dX) - R(X) - h H dX| and |E(X + h dX) - E(X) - h R.dX| for h = 1e-3 / 2^k."""
    X, bc, orientation = setup(mesh)
    return energy_taylor_remainders(X, bc, energy_form(kind, X, orientation_function(
        mesh, orientation)))


def energy_taylor_remainders(X, bc, E):
    """:func:`taylor_remainders` of the energy form E of X, along an interior direction."""
    mesh, V = X.function_space.mesh, X.function_space
    R = ufl.derivative(E, X, ufl.TestFunction(V))
    H = ufl.derivative(R, X, ufl.TrialFunction(V))
    E_form, R_form, H_form = dolfinx.fem.form(E), dolfinx.fem.form(R), dolfinx.fem.form(H)

    def energy():
        return mesh.comm.allreduce(dolfinx.fem.assemble_scalar(E_form), op=MPI.SUM)

    def residual():
        b = dolfinx.fem.petsc.assemble_vector(R_form)
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        return b

    x0 = X.x.array.copy()
    scale = max_over_ranks(float(np.abs(x0).max()))  # the same on every rank
    dX = interior_perturbation(X, bc) * 0.05 * scale
    R0, E0 = residual(), energy()
    A = dolfinx.fem.petsc.assemble_matrix(H_form)
    A.assemble()
    d = R0.duplicate()
    d.array_w[:] = dX[: len(d.array_r)]
    Hd = R0.duplicate()
    A.mult(d, Hd)
    slope = R0.dot(d)
    first, second = [], []
    for h in [1e-3 / 2**k for k in range(5)]:
        X.x.array[:] = x0 + h * dX
        Rh = residual()
        Rh.axpy(-1.0, R0)
        Rh.axpy(-h, Hd)
        second.append(Rh.norm())
        first.append(abs(energy() - E0 - h * slope))
        Rh.destroy()
    X.x.array[:] = x0
    for obj in (R0, A, d, Hd):
        obj.destroy()
    return np.array(first), np.array(second)


def orders(remainders):
    return np.log2(remainders[:-1] / remainders[1:])


TAYLOR_MESHES = {
    "Q1": lambda: gallery.perturbed_square(6, "quadrilateral", amplitude=0.3, seed=3),
    "P1": lambda: gallery.perturbed_square(6, "triangle", amplitude=0.3, seed=3),
    "Q2": lambda: gallery.perturbed_square(4, "quadrilateral", amplitude=0.3, seed=3, order=2),
    "P2": lambda: gallery.annulus(3, order=2, cell="triangle"),
}


@pytest.mark.mpi
@pytest.mark.parametrize("kind", ["untangle", "improve"])
@pytest.mark.parametrize("case", list(TAYLOR_MESHES))
def test_taylor_hessian_and_gradient(kind, case):
    """The UFL Hessian is the residual's derivative, the residual the energy's (h^2 remainders)."""
    first, second = taylor_remainders(TAYLOR_MESHES[case](), kind)
    assert np.all(orders(second) >= 1.9), (second, orders(second))
    assert np.all(orders(first) >= 1.9), (first, orders(first))


@pytest.mark.mpi
def test_taylor_untangling_energy_on_a_folded_mesh():
    """The barrier is smooth through D = 0: Taylor orders on the folded swan."""
    first, second = taylor_remainders(gallery.swan(11), "untangle")
    assert np.all(orders(second) >= 1.9), orders(second)
    assert np.all(orders(first) >= 1.9), orders(first)


@pytest.mark.mpi
@pytest.mark.parametrize("mesh_factory", [
    lambda: gallery.uniform_square(6),
    lambda: gallery.equilateral(7, 7),
], ids=["unit-squares", "equilateral"])
def test_ideal_grid_is_a_fixed_point_of_improve(mesh_factory):
    X, bc, orientation = setup(mesh_factory())
    x0 = X.x.array.copy()
    result = improve(X, [bc], orientation)
    assert max_over_ranks(float(np.abs(X.x.array - x0).max())) < 1e-10
    assert result.inverted_cells == 0
    # every cell is ideal: w = 1, so the energy is the total reference area, and stays so
    assert result.energy_history[0] == pytest.approx(min(result.energy_history), rel=1e-12)


@pytest.mark.mpi
@pytest.mark.parametrize("n", [21, 31])
def test_untangle_swan(n):
    X, bc, orientation = setup(gallery.swan(n))
    assert count_inverted(X, orientation) > 0
    x0 = X.x.array.copy()
    result = untangle(X, [bc], orientation)
    assert result.converged
    assert result.inverted_cells == 0 == count_inverted(X, orientation)
    assert result.inverted_cells_before > 0
    assert worst_sj(X, orientation) > 0
    assert boundary_change(X, bc, x0) < 1e-12
    assert leftover_options("ufl_smooth_untangle_") == []


@pytest.mark.mpi
def test_untangle_folded_triangles():
    X, bc, orientation = setup(folded_delaunay())
    before = count_inverted(X, orientation)
    assert before > 0
    x0 = X.x.array.copy()
    result = untangle(X, [bc], orientation)
    assert result.inverted_cells_before == before
    assert result.inverted_cells == 0 == count_inverted(X, orientation)
    assert boundary_change(X, bc, x0) < 1e-12


@pytest.mark.mpi
def test_untangle_a_cell_with_a_flat_corner():
    """A 180-degree corner makes 1 / |det J| of the integration mesh infinite at that node: the
    energies then integrate at interior Gauss points only, and the cell is still repaired."""
    x = gallery.unit_square_nodes(5)
    x[np.all(np.isclose(x, [0.5, 0.5]), axis=1)] = [0.375, 0.375]
    mesh = create_mesh(MPI.COMM_WORLD, structured_quads(5, 5), x, "quadrilateral")
    X, bc, orientation = setup(mesh)
    assert count_inverted(X, orientation) == 1  # det = 0 at the flat corner
    assert worst_sj(X, orientation) == pytest.approx(0.0, abs=1e-14)
    result = untangle(X, [bc], orientation)
    assert result.quadrature == "interior"
    assert result.inverted_cells == 0 == count_inverted(X, orientation)
    assert worst_sj(X, orientation) > 0.5
    # the boundary is the unit square's: the polish's minimiser against the unit square is the
    # uniform grid (the barrier's is not quite: its targets are the input's local cell sizes;
    # nor is the default box target's, whose boxes are the untangled cells' side ratios)
    assert improve(X, [bc], orientation, target="ideal").inverted_cells == 0
    assert worst_sj(X, orientation) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.mpi
def test_a_zero_area_triangle_is_refused():
    """A triangle flat in the integration mesh has 1 / |det J| infinite at every point."""
    x = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.0]], dtype=float)
    cells = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    X, bc, orientation = setup(create_mesh(MPI.COMM_WORLD, cells, x, "triangle"))
    assert count_inverted(X, orientation) == 1
    with pytest.raises(ValueError, match="zero area"):
        untangle(X, [bc], orientation)
    assert leftover_options("ufl_smooth_untangle_") == []


@pytest.mark.mpi
def test_untangle_leaves_a_valid_mesh_alone():
    X, bc, orientation = setup(gallery.chevron(8))
    x0 = X.x.array.copy()
    result = untangle(X, [bc], orientation)
    assert result.converged and result.solves == 0
    assert np.array_equal(X.x.array, x0)


@pytest.mark.mpi
@pytest.mark.parametrize("mesh_factory, free_corners", [
    (lambda: gallery.chevron(20), True),
    (lambda: gallery.perturbed_square(21, amplitude=0.4), False),
    (lambda: gallery.perturbed_square(21, "triangle", amplitude=0.4), False),
], ids=["chevron", "perturbed-quads", "perturbed-triangles"])
def test_improve_raises_the_worst_cell(mesh_factory, free_corners):
    X, bc, orientation = setup(mesh_factory())
    assert count_inverted(X, orientation) == 0

    def worst():
        if free_corners:
            return worst_free_corner_sj(X, orientation, bc)
        return worst_sj(X, orientation)

    before, x0 = worst(), X.x.array.copy()
    result = improve(X, [bc], orientation)
    assert result.inverted_cells == 0 == count_inverted(X, orientation)
    assert worst() > before + 1e-3
    assert min(result.energy_history) < result.energy_history[0]
    assert boundary_change(X, bc, x0) < 1e-12
    assert leftover_options("ufl_smooth_improve_") == []


@pytest.mark.mpi
def test_untangle_then_improve_order_two_swan():
    X, bc, orientation = setup(gallery.swan(11, order=2))
    assert count_inverted(X, orientation) > 0
    x0 = X.x.array.copy()
    assert untangle(X, [bc], orientation).inverted_cells == 0
    # The worst pointwise w after untangling depends on the path of the eps schedule (5.63
    # serially, 5.50 on two ranks), and 5.50 is a bound set by a domain corner whose nodes are
    # all fixed: improve can lower the energy, not that bound.
    after_untangle = max_shape_measure(X, orientation)
    result = improve(X, [bc], orientation)
    assert result.inverted_cells == 0 == count_inverted(X, orientation)
    assert min(result.energy_history) < result.energy_history[0]
    assert max_shape_measure(X, orientation) <= after_untangle + 1e-12
    assert boundary_change(X, bc, x0) < 1e-12


@pytest.mark.mpi
@pytest.mark.parametrize("mesh_factory, expected_w", [
    (lambda: gallery.annulus(6, order=2), None),
    (lambda: gallery.perturbed_square(9, amplitude=0.4, order=2), 1.0),
    (lambda: gallery.perturbed_square(9, "triangle", amplitude=0.4, order=2), 2 / np.sqrt(3)),
], ids=["annulus-P2", "perturbed-Q2", "perturbed-P2"])
def test_improve_order_two(mesh_factory, expected_w):
    """Degree-2 cells: the worst pointwise w falls (measured 1.39 -> 1.16 on the annulus, whose
    boundary nodes lie on the circles); on the square the uniform grid is reached (w = 1 for
    squares, 2 / sqrt(3) for right isosceles triangles against the equilateral ideal). Against
    the unit square (``target="ideal"``): the default box target keeps the perturbed cells'
    side ratios above 1.5, so its minimiser is not the uniform grid (``test_polish_aspect``)."""
    X, bc, orientation = setup(mesh_factory())
    x0, before = X.x.array.copy(), max_shape_measure(X, orientation)
    result = improve(X, [bc], orientation, target="ideal")
    assert result.inverted_cells == 0 == count_inverted(X, orientation)
    after = max_shape_measure(X, orientation)
    assert after < before - 0.1
    if expected_w is not None:
        assert after == pytest.approx(expected_w, rel=1e-6)
    assert boundary_change(X, bc, x0) < 1e-12


@pytest.mark.mpi
def test_improve_refuses_a_folded_mesh():
    X, bc, orientation = setup(gallery.swan(11))
    with pytest.raises(ValueError, match="inverted"):
        improve(X, [bc], orientation)
    assert leftover_options("ufl_smooth_improve_") == []


@pytest.mark.mpi
def test_no_options_left_after_an_exception_in_a_callback(monkeypatch):
    """An error raised inside SNES (here by the validity check) leaves no option behind."""
    import ufl_smooth.untangle as module

    X, bc, orientation = setup(gallery.perturbed_square(7, amplitude=0.4))
    calls = {"n": 0}
    original = module._InversionCheck.__call__  # the check of the trial points

    def failing(*args):
        calls["n"] += 1
        if calls["n"] > 2:  # inside the solve (the entry check is quality.count_inverted)
            raise RuntimeError("boom")
        return original(*args)

    monkeypatch.setattr(module._InversionCheck, "__call__", failing)
    with pytest.raises(Exception, match="boom|error"):
        improve(X, [bc], orientation, petsc_options_prefix="test_untangle_failing_")
    assert calls["n"] == 3
    assert leftover_options("test_untangle_failing_") == []
    assert leftover_options("ufl_smooth_improve_") == []


def test_continuation_exponents():
    assert _exponents(8.0) == [1.0, 2.0, 4.0, 8.0]
    assert _exponents(6.0) == [1.0, 2.0, 4.0, 6.0]
    assert _exponents(1.0) == [1.0]
    assert _exponents(0.5) == [0.5]


@pytest.mark.mpi
@pytest.mark.parametrize("mesh_factory", [
    lambda comm: gallery.swan(13, comm=comm),
    lambda comm: folded_delaunay(comm=comm),
], ids=["swan-13", "folded-triangles"])
def test_serial_and_parallel_agree(mesh_factory):
    """The same node positions on MPI.COMM_SELF and on all ranks (both untangle and improve)."""
    results = {}
    for name, comm in [("self", MPI.COMM_SELF), ("world", MPI.COMM_WORLD)]:
        X, bc, orientation = setup(mesh_factory(comm))
        untangled = untangle(X, [bc], orientation)
        assert untangled.inverted_cells == 0
        polished = improve(X, [bc], orientation)
        assert polished.inverted_cells == 0
        results[name] = (nodes_by_input_index(mesh_with_coordinates(X)),
                         untangled.solves, polished.iterations)
    assert results["self"][1:] == results["world"][1:]
    assert np.abs(results["self"][0] - results["world"][0]).max() < 1e-8


def polished_by(choice, mesh_factory, folded):
    """(nodes by input index, least energy, record of improve) of untangle + improve."""
    X, bc, orientation = setup(mesh_factory())
    x0 = X.x.array.copy()
    if folded:
        untangled = untangle(X, [bc], orientation, linear_solver=choice)
        assert untangled.converged and untangled.solves > 0
        assert untangled.inverted_cells == 0 == count_inverted(X, orientation)
        assert boundary_change(X, bc, x0) < 1e-12
    # after untangling by another path the start differs (by 1e-4), so would the default box
    # target's boxes, hence its energy: the unit square's energy is the same for both
    polished = improve(X, [bc], orientation, linear_solver=choice,
                       target="ideal" if folded else None)
    assert polished.inverted_cells == 0 == count_inverted(X, orientation)
    assert boundary_change(X, bc, x0) < 1e-12
    if folded:
        assert untangled.linear_solver == polished.linear_solver
    return (nodes_by_input_index(mesh_with_coordinates(X)), min(polished.energy_history),
            polished)


@pytest.mark.mpi
def test_a_barely_valid_untangled_mesh_is_untangled_further(monkeypatch):
    """The untangler goes on past a valid iterate whose least det J (in units of the target)
    is below ``UNTANGLED_MIN_DET``, for at most ``UNTANGLE_MORE_SOLVES`` more solves, and
    returns a valid mesh with a larger least det J. On the 31^2 swan (least det J 0.08 when
    untangled) the threshold is raised above that to see it."""
    import ufl_smooth.untangle as module

    def untangled():
        X, bc, orientation = setup(gallery.swan(31))
        record = untangle(X, [bc], orientation, max_it=3, until_valid=True)  # the robust one
        assert record.converged and count_inverted(X, orientation) == 0
        return record

    first = untangled()
    monkeypatch.setattr(module, "UNTANGLED_MIN_DET", 2.0 * first.min_det_history[-1])
    further = untangled()
    # more Newton steps (the solve that found a valid mesh goes on), at most 2 solves more
    assert first.iterations < further.iterations
    assert first.solves <= further.solves <= first.solves + module.UNTANGLE_MORE_SOLVES
    assert further.min_det_history[-1] > first.min_det_history[-1] > 0.0


@pytest.mark.mpi
def test_a_solve_that_folds_the_untangled_mesh_again_gives_back_the_valid_one(monkeypatch):
    """If a solve past the first valid (barely valid) mesh folds a cell again, the untangler
    returns that valid mesh, node for node, as untangled. Here every valid mesh counts as
    barely valid, and the solve after the first valid one is made to fold a cell (an interior
    node moved far outside the domain)."""
    import ufl_smooth.untangle as module

    monkeypatch.setattr(module, "UNTANGLED_MIN_DET", np.inf)
    X, bc, orientation = setup(gallery.swan(21))
    free = np.setdiff1d(np.arange(X.x.array.size), bc.dof_indices()[0])
    ends = []  # after each solve: the nodes, whether valid

    class Folding(module._MeshSystem):
        def solve(self):
            super().solve()
            if ends and ends[-1][1]:  # the solve after a valid mesh
                X.x.array[free[:2]] += 10.0
                X.x.scatter_forward()
            ends.append((X.x.array.copy(), count_inverted(X, orientation) == 0))

    record = module._untangle(Folding(X, [bc], orientation), max_solves=20, max_it=3,
                              theta=module.THETA, linear_solver="auto",
                              prefix="test_fold_again_", until_valid=True)
    valid = [i for i, (_, ok) in enumerate(ends) if ok]
    assert valid and not ends[-1][1] and len(ends) == valid[0] + 2  # folded, then stopped
    assert record.converged and record.inverted_cells == 0
    assert record.solves == len(ends)
    assert count_inverted(X, orientation) == 0
    assert np.array_equal(X.x.array, ends[valid[0]][0])


def test_the_untangler_stops_at_a_good_iterate_only():
    """``_StopWhenValid`` stops at a valid iterate only if it is ``enough``."""
    from ufl_smooth.untangle import _StopWhenValid

    class Point:
        def __init__(self, valid):
            self.is_valid = valid

        def at(self, x):
            pass

        def valid(self):
            return self.is_valid

    class Snes:
        def getSolution(self):
            return None

    reason = PETSc.SNES.ConvergedReason
    for valid, enough, expected in [(True, True, reason.CONVERGED_ITS),
                                    (True, False, reason.ITERATING),
                                    (False, True, reason.ITERATING)]:
        test = _StopWhenValid(Point(valid), 1e-6, 10, lambda enough=enough: enough)
        assert test(Snes(), 0, (0.0, 0.0, 1.0)) == reason.ITERATING
        assert test(Snes(), 1, (0.0, 0.0, 0.5)) == expected


@pytest.mark.mpi
@pytest.mark.parametrize("mesh_factory, folded, tolerance", [
    (lambda: gallery.perturbed_square(21, amplitude=0.4), False, 1e-6),
    (lambda: gallery.perturbed_square(21, "triangle", amplitude=0.4), False, 1e-6),
    (lambda: gallery.perturbed_square(9, amplitude=0.4, order=2), False, 1e-6),
    (lambda: gallery.swan(21), True, 1e-4),
    (lambda: folded_delaunay(), True, 1e-4),
], ids=["Q1", "P1", "Q2", "swan-21", "folded-triangles"])
def test_krylov_gives_the_result_of_lu(monkeypatch, mesh_factory, folded, tolerance):
    """Above ``KRYLOV_THRESHOLD`` unknowns (here 0) the Newton systems are solved by CG + GAMG:
    the polish reaches the same minimiser as with LU (after untangling by another path when
    the mesh is folded: measured 2e-7 to 5e-6 apart), the boundary held, no option left."""
    import ufl_smooth.untangle as module

    lu = polished_by("auto", mesh_factory, folded)  # small: LU
    assert lu[2].linear_solver == "lu-mumps"
    monkeypatch.setattr(module, "KRYLOV_THRESHOLD", 0)
    krylov = polished_by("auto", mesh_factory, folded)
    assert krylov[2].linear_solver == "cg-gamg"
    assert krylov[2].linear_iterations > 0
    assert np.abs(lu[0] - krylov[0]).max() < tolerance
    assert krylov[1] == pytest.approx(lu[1], rel=1e-8)
    assert polished_by("lu", mesh_factory, folded)[2].linear_solver == "lu-mumps"
    assert leftover_options("ufl_smooth_untangle_") == []
    assert leftover_options("ufl_smooth_improve_") == []


@pytest.mark.mpi
@pytest.mark.parametrize("mesh_factory", [
    lambda: gallery.swan(13),
    lambda: gallery.perturbed_square(9, "triangle", amplitude=0.45),
    lambda: gallery.swan(7, order=2),
    lambda: gallery.perturbed_square(5, amplitude=0.45, order=2),
], ids=["Q1-swan", "P1", "Q2-swan", "Q2"])
def test_the_fast_inversion_check_counts_like_quality(mesh_factory):
    """``_InversionCheck`` (the trial points' check) agrees with ``quality.count_inverted``."""
    import ufl_smooth.untangle as module

    X, bc, orientation = setup(mesh_factory())
    check = module._InversionCheck(X, orientation)
    rng = np.random.default_rng(7)
    x0 = X.x.array.copy()
    counts = []
    for scale in [0.0, 0.02, 0.05, 0.1]:  # ghosts may disagree: both read the same array
        X.x.array[:] = x0 + scale * rng.uniform(-1, 1, x0.shape)
        counts.append(count_inverted(X, orientation))
        assert check(X) == counts[-1]
    assert len(set(counts)) > 1


def test_an_unknown_linear_solver_is_refused():
    X, bc, orientation = setup(gallery.perturbed_square(5))
    with pytest.raises(ValueError, match="linear solver"):
        improve(X, [bc], orientation, linear_solver="cholesky")
    with pytest.raises(ValueError, match="linear solver"):
        untangle(X, [bc], orientation, linear_solver="cholesky")
