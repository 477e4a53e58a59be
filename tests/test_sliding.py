"""ufl_smooth.sliding: boundary nodes that slide along the boundary (smooth(..., sliding=True))."""

import pathlib
import types

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from helpers import nodes_by_input_index, remainder_orders
from mpi4py import MPI
from ufl_smooth.forms.shape_energy import polish_energy

import ufl_smooth
from ufl_smooth.coordinates import boundary_condition, coordinate_function
from ufl_smooth.gallery import bunched_annulus, bunched_square
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.sliding import SlidingBoundary, build_chains, worst_boundary_cell
from ufl_smooth.untangle import _Energy

pytestmark = pytest.mark.mpi


def wall_tags(mesh, x_junction):
    """Facet tags: the boundary facets left of x_junction are group 1, the others group 2."""
    mesh.topology.create_connectivity(1, 2)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    midpoints = dolfinx.mesh.compute_midpoints(mesh, 1, facets)
    values = np.where(midpoints[:, 0] < x_junction, 1, 2).astype(np.int32)
    return dolfinx.mesh.meshtags(mesh, 1, facets, values)


def boundary_nodes(mesh) -> np.ndarray:
    """Local geometry nodes on the boundary (mid-edge nodes included)."""
    mesh.topology.create_connectivity(1, 2)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    return np.unique(dolfinx.mesh.entities_to_geometry(mesh, 1, facets))


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral"])
def test_straight_walls(cell):
    """Nodes slide along the walls (to 1e-12), corners and a group junction stay (to 1e-12),
    the worst boundary cell improves over the fixed boundary, and the contract holds."""
    mesh = bunched_square(9, cell)  # 8 edges a side
    x_junction = 0.25  # a bottom-wall node: tags 1 left of it, 2 right of it
    tags = wall_tags(mesh, x_junction)
    fixed = ufl_smooth.smooth(mesh)
    sliding = ufl_smooth.smooth(mesh, sliding=True, facet_tags=tags)
    assert fixed.converged and sliding.converged and not sliding.shortfalls
    assert worst_boundary_cell(sliding.mesh) > worst_boundary_cell(fixed.mesh) + 0.02
    assert sliding.quality_after["worst_shape"] >= fixed.quality_after["worst_shape"]
    x0, x1 = mesh.geometry.x[:, :2], sliding.mesh.geometry.x[:, :2]
    nodes = boundary_nodes(mesh)
    wall = np.isclose(x0[nodes], 0.0, atol=1e-14) | np.isclose(x0[nodes], 1.0, atol=1e-14)
    # each boundary node keeps the coordinate that puts it on its wall
    assert np.all(np.abs(x1[nodes] - x0[nodes])[wall] <= 1e-12)
    moved = np.linalg.norm(x1[nodes] - x0[nodes], axis=1)
    assert MPI.COMM_WORLD.allreduce(float(moved.max(initial=0.0)), op=MPI.MAX) > 0.02
    held = np.all(wall, axis=1) | np.all(np.isclose(x0[nodes], [x_junction, 0.0], atol=1e-14),
                                          axis=1)
    assert MPI.COMM_WORLD.allreduce(int(held.sum())) >= 4  # the four corners and the junction
    assert np.all(moved[held] <= 1e-12)
    assert MPI.COMM_WORLD.allreduce(int(np.any(np.all(np.isclose(
        x0[nodes], [x_junction, 0.0], atol=1e-14), axis=1)))) >= 1


@pytest.mark.parametrize("order", [1, 2])
def test_curved_boundary(order):
    """On the annulus the nodes stay on the input's boundary curve (polyline for order 1, the
    order-2 edge curves for order 2) to 1e-12, and the worst boundary cell improves."""
    mesh = bunched_annulus(order=order)
    fixed = ufl_smooth.smooth(mesh)
    sliding = ufl_smooth.smooth(mesh, sliding=True)
    assert fixed.converged and sliding.converged and not sliding.shortfalls
    assert worst_boundary_cell(sliding.mesh) > worst_boundary_cell(fixed.mesh) + 0.01
    curve = SlidingBoundary(coordinate_function(mesh))  # the input's curve
    assert curve.num_fixed == 0 and curve.num_sliding > 0  # two closed circles: no corners
    X = coordinate_function(sliding.mesh)
    assert curve.distance_to_curve(X) <= 1e-12
    x1 = X.x.array.reshape(-1, 2)[curve.nodes]
    x0 = curve.X.x.array.reshape(-1, 2)[curve.nodes]
    moved = float(np.linalg.norm(x1 - x0, axis=1).max(initial=0.0))
    assert MPI.COMM_WORLD.allreduce(moved, op=MPI.MAX) > 0.05
    radius = np.hypot(x1[:, 0], x1[:, 1])  # and near the circles (the curve is their chord
    assert np.all(np.minimum(abs(radius - 1), abs(radius - 0.5)) < 0.02)  # or P2 curve)


def test_corner_threshold():
    """A turn above CORNER_ANGLE_DEG is a corner, below it is not (chains of a polyline)."""
    # a closed square with a 20-degree kink on its bottom side: four corners, the kink slides
    kink = [1 + np.cos(np.radians(20)), np.sin(np.radians(20))]
    points = np.array([[0, 0], [1, 0], kink, [kink[0], 2], [0, 2]], float)
    ids = np.array([[i, (i + 1) % 5] for i in range(5)])
    x = np.stack([points[ids[:, 0]], points[ids[:, 1]]], axis=1)
    _, where, fixed = build_chains(ids, x, np.zeros(5, int), 1, 30.0)
    assert fixed == {0, 2, 3, 4} and set(where) == {1}
    _, where, fixed = build_chains(ids, x, np.zeros(5, int), 1, 10.0)
    assert fixed == {0, 1, 2, 3, 4} and not where
    _, where, fixed = build_chains(ids, x, np.array([1, 2, 2, 2, 2]), 1, 30.0)
    assert 1 in fixed  # a junction of two groups


def constrained_polish(mesh, p=4.0):
    """The polish's SNES on X constrained by the sliding boundary: (X, wrapper, boundary)."""
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    setup = _Energy(X, orientation)
    E = polish_energy(X, setup.o, dolfinx.fem.Constant(mesh, p), setup.cellname, setup.degree,
                      setup.interior)
    V = X.function_space
    residual = ufl.derivative(E, X, ufl.TestFunction(V))
    boundary = SlidingBoundary(X)
    problem = dolfinx.fem.petsc.NonlinearProblem(
        residual, X, bcs=boundary.bcs, J=ufl.derivative(residual, X, ufl.TrialFunction(V)),
        petsc_options_prefix="test_sliding_", petsc_options={"ksp_type": "preonly",
                                                             "pc_type": "lu"})
    return X, boundary, problem


def slide_off_the_vertices(X, boundary):
    """Move the sliding nodes a third of an edge along the curve (inside the edges) and the
    interior nodes a little, so the base point is not at the input's nodes."""
    x = X.x.array.reshape(-1, 2)
    interior = np.ones(len(x), bool)
    interior[boundary_condition(X).dof_indices()[0] // 2] = False
    x[interior] += 0.002 * np.column_stack([np.sin(7 * x[interior, 0] + 3 * x[interior, 1]),
                                           np.cos(5 * x[interior, 0] - 4 * x[interior, 1])])
    x[boundary.nodes] = boundary.chains.evaluate(boundary.chain, boundary.s + 0.3)[0]
    X.x.scatter_forward()


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral"])
def test_paper_method_slides(cell):
    """method="paper" with sliding: converged, nodes on the walls, corners fixed, and a better
    worst boundary cell than the paper's method with the boundary fixed."""
    mesh = bunched_square(9, cell)
    fixed = ufl_smooth.smooth(mesh, method="paper")
    sliding = ufl_smooth.smooth(mesh, method="paper", sliding=True)
    assert fixed.converged and sliding.converged
    assert worst_boundary_cell(sliding.mesh) > worst_boundary_cell(fixed.mesh) + 0.1
    x0, x1 = mesh.geometry.x[:, :2], sliding.mesh.geometry.x[:, :2]
    nodes = boundary_nodes(mesh)
    wall = np.isclose(x0[nodes], 0.0, atol=1e-14) | np.isclose(x0[nodes], 1.0, atol=1e-14)
    assert np.all(np.abs(x1[nodes] - x0[nodes])[wall] <= 1e-12)
    corners = np.all(wall, axis=1)
    assert np.abs(x1[nodes][corners] - x0[nodes][corners]).max(initial=0.0) <= 1e-12


def test_taylor_constrained_paper_jacobian():
    """The paper's residual (neighbour target, chain rule included) with sliding nodes: the
    constrained Jacobian is exact (orders >= 1.9)."""
    from ufl_smooth.options import LU_OPTIONS
    from ufl_smooth.problem import SmoothingProblem
    from ufl_smooth.target import build_target

    mesh = bunched_annulus(order=2)
    X = coordinate_function(mesh)
    target = build_target(X, "neighbour", "continuous", orientation=mesh_orientation(X))
    boundary = SlidingBoundary(X)
    problem = SmoothingProblem(X, target, boundary.bcs, petsc_options_prefix="test_paper_",
                               petsc_options=LU_OPTIONS)
    try:
        orders = constrained_orders(X, boundary, problem.solver, h0=1e-3)
    finally:
        problem.destroy()
        target.destroy()
    assert np.all(orders >= 1.9), orders


TAYLOR_MESHES = {"square": lambda: bunched_square(6),
                 "annulus-P1": lambda: bunched_annulus(order=1),
                 "annulus-P2": lambda: bunched_annulus(order=2)}


def taylor_orders(mesh) -> np.ndarray:
    """Observed orders of the polish's constrained residual (see constrained_orders)."""
    X, boundary, problem = constrained_polish(mesh)
    return constrained_orders(X, boundary, problem.solver)


def constrained_orders(X, boundary, snes, h0=1e-4) -> np.ndarray:
    """Observed orders of |G(x + h dx) - G(x) - h A dx| over h = h0 / 2^k, k = 0..4, with G
    and A the residual and Jacobian of ``snes`` constrained by ``boundary``."""
    slide_off_the_vertices(X, boundary)
    wrapper = boundary.attach(snes)
    try:
        wrapper.rebase()
        x0 = X.x.petsc_vec.copy()
        dx = x0.duplicate()
        with dx.localForm() as local:
            x = X.x.array.reshape(-1, 2)
            direction = np.column_stack([np.cos(3 * x[:, 0] - 2 * x[:, 1]),
                                         np.sin(4 * x[:, 0] + 5 * x[:, 1])])
            direction[boundary.fixed_nodes] = 0.0
            local.array[:] = direction.ravel()
        return remainder_orders(snes, wrapper.A, x0, dx, h0)
    finally:
        wrapper.destroy()


@pytest.mark.parametrize("case", list(TAYLOR_MESHES))
def test_taylor_constrained_jacobian(case):
    """|G(x + h dx) - G(x) - h A dx| = O(h^2): the constrained residual's exact Jacobian
    (P^T J P plus the curvature term on the order-2 curves)."""
    orders = taylor_orders(TAYLOR_MESHES[case]())
    assert np.all(orders >= 1.9), orders


def test_taylor_test_sees_the_curvature_term(monkeypatch):
    """Without the curvature term the order-2 annulus fails the Taylor test (order -> 1)."""
    rebase = SlidingBoundary._rebase_at

    def without_curvature(self, s, backward=None):
        rebase(self, s, backward)
        self.bend[:] = 0.0

    monkeypatch.setattr(SlidingBoundary, "_rebase_at", without_curvature)
    orders = taylor_orders(TAYLOR_MESHES["annulus-P2"]())
    assert orders[-1] < 1.5, orders


@pytest.mark.parametrize("build", [lambda comm: bunched_square(8, comm=comm),
                                   lambda comm: bunched_annulus(order=2, comm=comm)],
                         ids=["square", "annulus-P2"])
def test_serial_equals_parallel(build):
    """With sliding, all ranks give the nodes of one rank (to 1e-8)."""
    world = ufl_smooth.smooth(build(MPI.COMM_WORLD), sliding=True)
    alone = ufl_smooth.smooth(build(MPI.COMM_SELF), sliding=True,
                              petsc_options_prefix=f"self{MPI.COMM_WORLD.rank}_")
    assert world.converged and alone.converged
    x_world = nodes_by_input_index(world.mesh)
    x_alone = alone.mesh.geometry.x[:, :2][np.argsort(alone.mesh.geometry.input_global_indices)]
    assert np.abs(x_world - x_alone).max() <= 1e-8


def test_bad_arguments():
    mesh = bunched_square(4)
    with pytest.raises(ValueError, match="sliding must be"):
        ufl_smooth.smooth(mesh, sliding="yes")
    cells = dolfinx.mesh.meshtags(mesh, 2, np.zeros(0, np.int32), np.zeros(0, np.int32))
    with pytest.raises(ValueError, match="facet_tags"):
        ufl_smooth.smooth(mesh, sliding=True, facet_tags=cells)


def test_groups_choose_what_slides():
    """sliding=(2,): the nodes of group 1's facets stay, group 2's slide."""
    mesh = bunched_square(9)
    tags = wall_tags(mesh, 0.25)
    result = ufl_smooth.smooth(mesh, sliding=(2,), facet_tags=tags)
    assert result.converged
    x0, x1 = mesh.geometry.x[:, :2], result.mesh.geometry.x[:, :2]
    group1 = np.unique(dolfinx.mesh.entities_to_geometry(mesh, 1, tags.find(1)))
    group2 = np.setdiff1d(boundary_nodes(mesh), group1)
    assert np.abs(x1[group1] - x0[group1]).max(initial=0.0) <= 1e-12
    moved = np.abs(x1[group2] - x0[group2]).max(initial=0.0)
    assert MPI.COMM_WORLD.allreduce(moved, op=MPI.MAX) > 0.02


def test_mesh_data_brings_its_facet_tags():
    """smooth(MeshData, sliding=True) takes the MeshData's facet tags: the junction stays."""
    mesh = bunched_square(9)
    data = types.SimpleNamespace(mesh=mesh, facet_tags=wall_tags(mesh, 0.25))  # as MeshData
    result = ufl_smooth.smooth(data, sliding=True)
    assert result.converged
    x0, x1 = mesh.geometry.x[:, :2], result.mesh.geometry.x[:, :2]
    junction = np.all(np.isclose(x0, [0.25, 0.0], atol=1e-14), axis=1)
    assert MPI.COMM_WORLD.allreduce(int(junction.sum())) >= 1  # (a ghost counts twice)
    assert np.abs(x1[junction] - x0[junction]).max(initial=0.0) == 0.0


def test_command_line_sliding(tmp_path_factory):
    """ufl-smooth --sliding reads the .msh physical groups: their junction stays."""
    from ufl_smooth.cli import main
    from ufl_smooth.io import read_mesh, write_new_msh

    comm = MPI.COMM_WORLD
    folder = pathlib.Path(comm.bcast(str(tmp_path_factory.mktemp("sliding")) if comm.rank == 0
                                     else None))
    mesh = bunched_square(9)
    path = folder / "bunched.msh"
    write_new_msh(mesh, path, facet_tags=wall_tags(mesh, 0.25))
    runs = {}
    for name, flags in [("fixed", []), ("sliding", ["--sliding"]),
                        ("groups", ["--sliding-groups", "2"])]:
        out = folder / f"{name}{comm.size}.msh"
        assert main([str(path), "-o", str(out), "-q", *flags]) == 0
        runs[name] = nodes_by_input_index(read_mesh(out).mesh)
    source = read_mesh(path)
    x0 = nodes_by_input_index(source.mesh)
    on_wall = np.isclose(x0, 0.0, atol=1e-14) | np.isclose(x0, 1.0, atol=1e-14)
    boundary = np.any(on_wall, axis=1)
    junction = np.all(np.isclose(x0, [0.25, 0.0], atol=1e-14), axis=1)
    assert junction.sum() == 1
    for name in ("sliding", "groups"):
        assert np.abs(runs[name] - x0)[on_wall].max() <= 1e-12
        assert np.abs(runs[name] - x0)[junction].max() <= 1e-12
        assert np.abs(runs[name] - x0)[boundary].max() > 0.02
    assert np.abs(runs["fixed"] - x0)[boundary].max() <= 1e-12
    left = boundary & (x0[:, 1] == 0.0) & (x0[:, 0] < 0.25)  # group 1: held with "groups"
    assert np.abs(runs["groups"] - x0)[left].max() <= 1e-12


@pytest.mark.parametrize("linear_solver", ["lu", "krylov"])
def test_polish_slides_with_either_linear_solver(linear_solver):
    """improve(..., sliding=) with LU and with CG + GAMG: valid, on the curve, better at the
    boundary than the polish with the boundary fixed."""
    from ufl_smooth.coordinates import mesh_with_coordinates
    from ufl_smooth.untangle import improve

    mesh = bunched_annulus(order=2)
    worst = {}
    for sliding in (False, True):
        X = coordinate_function(mesh)
        orientation = mesh_orientation(X)
        boundary = SlidingBoundary(X) if sliding else None
        record = improve(X, boundary.bcs if sliding else [boundary_condition(X)], orientation,
                         p=16, rtol=1e-3, linear_solver=linear_solver, sliding=boundary)
        assert record.inverted_cells == 0
        worst[sliding] = worst_boundary_cell(mesh_with_coordinates(X))
    assert boundary.distance_to_curve(X) <= 1e-12
    assert worst[True] > worst[False] + 0.05
