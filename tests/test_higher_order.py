"""Degree-generic path: P2 triangles and Q2 quadrilaterals, and dolfinx's own meshes."""

import dolfinx
import numpy as np
import pytest
from helpers import max_over_ranks, nodes_by_input_index, taylor_orders
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.coordinates import boundary_condition, coordinate_function, mesh_with_coordinates
from ufl_smooth.meshes import create_mesh

pytestmark = pytest.mark.mpi


def _second_order(cell: str, amplitude: float, comm=MPI.COMM_WORLD):
    """A degree-2 mesh of the unit square (nodes from a P2 space on an 8x8 mesh), perturbed."""
    kind = dolfinx.mesh.CellType.triangle if cell == "triangle" else (
        dolfinx.mesh.CellType.quadrilateral)
    base = dolfinx.mesh.create_unit_square(MPI.COMM_SELF, 8, 8, kind)
    V = dolfinx.fem.functionspace(base, ("Lagrange", 2, (2,)))
    x = V.tabulate_dof_coordinates()[:, :2].copy()
    cells = V.dofmap.list.copy()
    if cell == "triangle":  # order every triangle counter-clockwise, as gmsh does
        p = x[cells[:, :3]]
        u, v = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        clockwise = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0] < 0
        cells[clockwise] = cells[clockwise][:, [0, 2, 1, 3, 5, 4]]
    inside = np.all((x > 1e-9) & (x < 1 - 1e-9), axis=1)
    x[inside] += amplitude * np.random.default_rng(1).uniform(-1, 1, (inside.sum(), 2))
    return create_mesh(comm, cells, x, cell, 2)


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral"])
def test_second_order_identity_and_fixed_point(cell):
    mesh = _second_order(cell, 0.0)
    for target in ["current", "neighbour"]:
        result = ufl_smooth.smooth(mesh, method="paper", target=target)
        assert result.converged and result.inverted_cells_before == 0
        moved = np.abs(result.mesh.geometry.x - mesh.geometry.x).max(initial=0.0)
        assert max_over_ranks(moved) <= 1e-10


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral"])
def test_second_order_untangles(cell):
    mesh = _second_order(cell, 0.02)
    result = ufl_smooth.smooth(mesh, method="paper", target="neighbour")
    assert result.inverted_cells_before > 0
    assert result.converged and result.inverted_cells_after == 0


@pytest.mark.serial
def test_dolfinx_unit_square_mixed_vertex_order():
    """create_unit_square's triangles run both ways round: none of them counts as inverted."""
    mesh = dolfinx.mesh.create_unit_square(MPI.COMM_SELF, 6, 6)
    result = ufl_smooth.smooth(mesh, method="paper", target="neighbour")
    assert result.converged and result.inverted_cells_before == 0
    assert np.abs(result.mesh.geometry.x - mesh.geometry.x).max() <= 1e-10


def _perturbed(mesh, amplitude):
    """Interior nodes moved by a smooth, rank-independent field; boundary nodes kept."""
    X = coordinate_function(mesh)
    x = X.x.array.reshape(-1, 2)
    shift = amplitude * np.column_stack([np.sin(41 * x[:, 0] + 13 * x[:, 1]),
                                         np.cos(37 * x[:, 0] - 29 * x[:, 1])]).ravel()
    shift[boundary_condition(X).dof_indices()[0]] = 0.0
    X.x.array[:] += shift
    return mesh_with_coordinates(X)


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral"])
def test_curved_annulus_keeps_every_boundary_node(cell):
    """Mid-edge nodes on the circles stay on them to 1e-12; the folded P2 mesh untangles."""
    mesh = _perturbed(gallery.annulus(6, 2, cell), 0.04)
    before = nodes_by_input_index(mesh)
    result = ufl_smooth.smooth(mesh, method="paper")
    assert result.inverted_cells_before > 0
    assert result.converged and result.inverted_cells_after == 0
    after = nodes_by_input_index(result.mesh)
    radius = np.linalg.norm(before, axis=1)
    on_circle = (np.abs(radius - 1) < 1e-12) | (np.abs(radius - 0.5) < 1e-12)
    assert on_circle.sum() == 240  # 60 edges per circle, corner and mid-edge nodes
    assert np.abs(after[on_circle] - before[on_circle]).max() <= 1e-12
    assert np.abs(after[~on_circle] - before[~on_circle]).max() > 1e-3


@pytest.mark.parametrize(("cell", "target", "ghost"), [
    ("quadrilateral", "neighbour", "continuous"),
    ("quadrilateral", "orthogonal", "spacing"),
    ("triangle", "neighbour", "continuous"),
    ("triangle", "paper-triangle", "normal"),
])
def test_taylor_jacobian_second_order(cell, target, ghost):
    """The exact Jacobian holds for P2 and Q2: the Taylor remainder falls like h^2."""
    mesh = _perturbed(gallery.annulus(3, 2, cell), 0.01)
    assert taylor_orders(mesh, target, ghost).min() >= 1.9


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral"])
def test_second_order_serial_equals_parallel(cell):
    world = ufl_smooth.smooth(_perturbed(gallery.annulus(4, 2, cell), 0.02), method="paper")
    alone = ufl_smooth.smooth(
        _perturbed(gallery.annulus(4, 2, cell, comm=MPI.COMM_SELF), 0.02), method="paper",
        petsc_options_prefix=f"self{MPI.COMM_WORLD.rank}_",
    )
    assert world.converged and alone.converged and world.iterations == alone.iterations
    x_alone = alone.mesh.geometry.x[:, :2][np.argsort(alone.mesh.geometry.input_global_indices)]
    assert np.abs(nodes_by_input_index(world.mesh) - x_alone).max() <= 1e-10
