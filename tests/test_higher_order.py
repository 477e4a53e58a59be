"""Degree-generic path: P2 triangles and Q2 quadrilaterals, and dolfinx's own meshes."""

import dolfinx
import numpy as np
import pytest
from helpers import max_over_ranks
from mpi4py import MPI

import ufl_smooth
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
        result = ufl_smooth.smooth(mesh, target=target)
        assert result.converged and result.inverted_cells_before == 0
        moved = np.abs(result.mesh.geometry.x - mesh.geometry.x).max(initial=0.0)
        assert max_over_ranks(moved) <= 1e-10


@pytest.mark.parametrize("cell", ["triangle", "quadrilateral"])
def test_second_order_untangles(cell):
    mesh = _second_order(cell, 0.02)
    result = ufl_smooth.smooth(mesh, target="neighbour")
    assert result.inverted_cells_before > 0
    assert result.converged and result.inverted_cells_after == 0


@pytest.mark.serial
def test_dolfinx_unit_square_mixed_vertex_order():
    """create_unit_square's triangles run both ways round: none of them counts as inverted."""
    mesh = dolfinx.mesh.create_unit_square(MPI.COMM_SELF, 6, 6)
    result = ufl_smooth.smooth(mesh, target="neighbour")
    assert result.converged and result.inverted_cells_before == 0
    assert np.abs(result.mesh.geometry.x - mesh.geometry.x).max() <= 1e-10
