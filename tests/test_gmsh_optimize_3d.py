"""gmsh's 3D optimisers (``gmsh_optimize_3d``) on small 3D meshes, scored by our quality.

Node-moving methods keep the cells and every boundary node (to 0: gmsh does not touch nodes
classified on the discrete surface); the remeshing ones (Gmsh, Netgen) return a new mesh of
the same volume. Serially and under mpiexec -n 2 (the mesh is gathered to rank 0).
"""

import dolfinx
import numpy as np
import pytest
import ufl
from helpers import max_over_ranks, nodes_by_input_index
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.contract import QualityMeter
from ufl_smooth.coordinates import boundary_condition, coordinate_function
from ufl_smooth.gmsh_optimize import gmsh_optimize_3d
from ufl_smooth.orientation import mesh_orientation

pytestmark = pytest.mark.mpi


def _quality(mesh):
    X = coordinate_function(mesh)
    return QualityMeter(X, mesh_orientation(X))()


def _volume(mesh) -> float:
    one = dolfinx.fem.form(dolfinx.fem.Constant(mesh, 1.0) * ufl.dx(domain=mesh))
    return mesh.comm.allreduce(dolfinx.fem.assemble_scalar(one), op=MPI.SUM)


@pytest.mark.parametrize(("cell", "amplitude"), [("hexahedron", 0.2), ("tetrahedron", 0.15)])
def test_relocate3d_keeps_the_boundary_and_improves(cell, amplitude):
    """Relocate3D moves interior nodes only, keeps the cells, and scores no worse with us."""
    mesh = gallery.perturbed_cube(5, cell, amplitude)
    result = gmsh_optimize_3d(mesh, "Relocate3D")
    assert result.same_cells and result.optimize_time_s >= 0.0
    X, Y = coordinate_function(mesh), coordinate_function(result.mesh)
    fixed = boundary_condition(X).dof_indices()[0]
    assert max_over_ranks(np.abs(Y.x.array[fixed] - X.x.array[fixed]).max(initial=0.0)) == 0.0
    moved = nodes_by_input_index(result.mesh) - nodes_by_input_index(mesh)
    assert np.abs(moved).max() > 1e-3
    before, after = _quality(mesh), _quality(result.mesh)
    assert after.inverted_cells == 0
    assert after.worst_shape > before.worst_shape and after.nsf < before.nsf


@pytest.mark.parametrize("method", ["Gmsh", "Netgen"])
def test_remeshing_optimisers_fill_the_same_volume(method):
    """Gmsh's and Netgen's tetrahedral optimisers: a valid mesh of the cube, no worse."""
    mesh = gallery.perturbed_cube(5, "tetrahedron", 0.15)
    result = gmsh_optimize_3d(mesh, method)
    assert abs(_volume(result.mesh) - 1.0) < 1e-12
    before, after = _quality(mesh), _quality(result.mesh)
    assert after.inverted_cells == 0 and after.worst_shape >= before.worst_shape


def test_netgen_untangles_a_folded_cube():
    """Netgen removes the folded cells (it swaps and splits: the cells change)."""
    mesh = gallery.perturbed_cube(5, "tetrahedron", 0.15, folds=1)
    assert _quality(mesh).inverted_cells > 0
    result = gmsh_optimize_3d(mesh, "Netgen")
    assert not result.same_cells and abs(_volume(result.mesh) - 1.0) < 1e-12
    assert _quality(result.mesh).inverted_cells == 0


@pytest.mark.parametrize("method", ["HighOrder", "HighOrderElastic"])
def test_high_order_optimisers_on_curved_tetrahedra(method):
    """gmsh's high-order optimisers on P2 tetrahedra with curved nodes: valid, cells kept."""
    mesh = gallery.solid_with_hole(0.25, order=2)  # gmsh 4.15 aborts (NaN) at h = 0.5
    result = gmsh_optimize_3d(mesh, method)
    assert result.same_cells
    assert _quality(result.mesh).inverted_cells == 0
    assert max_over_ranks(abs(_volume(result.mesh) - _volume(mesh))) < 1e-8


@pytest.mark.serial
def test_bad_input():
    with pytest.raises(ValueError, match="unknown gmsh 3D method"):
        gmsh_optimize_3d(gallery.perturbed_cube(3), "Relocate2D")
    with pytest.raises(ValueError, match="degree-1 tetrahedra only"):
        gmsh_optimize_3d(gallery.perturbed_cube(3), "Netgen")
    with pytest.raises(ValueError, match="tetrahedra or hexahedra"):
        gmsh_optimize_3d(gallery.perturbed_square(5), "Relocate3D")
