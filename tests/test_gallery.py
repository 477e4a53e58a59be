"""The paper's grids: valid (or, for the swan, the known folded TFI), and smoothable."""

import numpy as np
import pytest
from helpers import nodes_by_input_index
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.laplace import laplace_smooth
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import count_inverted, signed_corner_areas

pytestmark = pytest.mark.mpi

SMALL = {"horseshoe": 7, "chevron": 11, "swan": 11, "engine": 10, "random-delaunay": 50,
         "lake-superior": 1}


def _inverted(mesh) -> int:
    X = coordinate_function(mesh)
    return count_inverted(X, mesh_orientation(X))


@pytest.mark.parametrize("name", SMALL)
def test_grid_smooths_without_folds(name):
    mesh = gallery.PAPER_GRIDS[name](SMALL[name])
    folded = _inverted(mesh)
    assert (folded > 0) == (name == "swan")
    result = ufl_smooth.smooth(mesh, method="paper")
    assert result.converged and result.inverted_cells_after == 0
    assert result.nsf_history[-1] < 1.0
    before, after = nodes_by_input_index(mesh), nodes_by_input_index(result.mesh)
    assert np.linalg.norm(after - before, axis=1).max() > 1e-3


@pytest.mark.parametrize("name", ["horseshoe", "swan", "engine", "random-delaunay"])
def test_second_order_grid(name):
    """Order 2 keeps the cells and their corner nodes; only the swan starts folded."""
    p1 = gallery.PAPER_GRIDS[name](SMALL[name])
    p2 = gallery.PAPER_GRIDS[name](SMALL[name], order=2)
    assert p2.topology.index_map(2).size_global == p1.topology.index_map(2).size_global
    assert p2.geometry.cmaps[0].degree == 2
    assert p2.geometry.index_map().size_global > p1.geometry.index_map().size_global
    assert (_inverted(p2) > 0) == (name == "swan")


@pytest.mark.serial
@pytest.mark.parametrize(("n", "negative_area", "with_a_negative_corner"),
                         [(11, 2, 6), (21, 12, 18), (41, 47, 57)])
def test_swan_fold_counts(n, negative_area, with_a_negative_corner):
    """2 / 12 / 47 cells of negative area (docs/method.md); we also flag any negative corner."""
    X = coordinate_function(gallery.swan(n))
    assert np.sum(signed_corner_areas(X) < 0) == negative_area
    assert count_inverted(X, np.ones(len(signed_corner_areas(X)))) == with_a_negative_corner


def test_laplace_folds_the_swan_but_not_the_delaunay_grid():
    """Table 2: Laplace smoothing folds the TFI grids and not the triangle ones."""
    swan = laplace_smooth(gallery.swan(11))
    assert swan.converged and swan.inverted_cells > 0
    delaunay = laplace_smooth(gallery.random_delaunay(50))
    assert delaunay.converged and delaunay.inverted_cells == 0


def test_laplace_equals_fem_with_the_equilateral_target_on_triangles():
    """The equilateral target gives every edge the same weight (cot 60 / 2): the FEM system
    is the graph Laplacian, whose solution is Laplace smoothing's fixed point."""
    mesh = gallery.random_delaunay(50)
    lap = laplace_smooth(mesh, xtol=1e-13)
    fem = ufl_smooth.smooth(mesh, method="paper", target="equilateral", rtol=1e-12)
    gap = np.abs(nodes_by_input_index(lap.mesh) - nodes_by_input_index(fem.mesh)).max()
    assert MPI.COMM_WORLD.allreduce(gap, op=MPI.MAX) < 1e-9


@pytest.mark.serial
@pytest.mark.parametrize("name", ["horseshoe", "lake-superior"])
def test_gmsh_optimisers_keep_the_boundary(name):
    from ufl_smooth.coordinates import boundary_condition
    from ufl_smooth.gmsh_optimize import METHODS, gmsh_optimize

    mesh = gallery.PAPER_GRIDS[name](SMALL[name])
    X = coordinate_function(mesh)
    fixed = boundary_condition(X).dof_indices()[0]
    for method in METHODS:
        Y = coordinate_function(gmsh_optimize(mesh, method).mesh)
        assert np.abs(Y.x.array[fixed] - X.x.array[fixed]).max() == 0.0
        assert np.abs(Y.x.array - X.x.array).max() > 1e-3


@pytest.mark.serial
@pytest.mark.parametrize("name", ["engine", "lake-superior"])
def test_cell_measures_agree_with_gmsh(tmp_path, name):
    """Areas and minimum det J per cell equal gmsh's ``volume`` and ``minDetJac``.

    gmsh bounds det J over the whole cell (Bezier coefficients), we sample nodes and Gauss
    points: the same for straight cells, where det J is linear in each reference variable.
    Its quadrilateral is [-1, 1]^2 where ours is [0, 1]^2, hence the factor 1/4.
    """
    from ufl_smooth.io import gmsh_session, write_new_msh
    from ufl_smooth.quality import jacobian_determinants

    mesh = gallery.PAPER_GRIDS[name](SMALL[name])
    X = coordinate_function(mesh)
    write_new_msh(mesh, tmp_path / "m.msh")
    with gmsh_session() as gmsh:
        gmsh.open(str(tmp_path / "m.msh"))
        element_type = gmsh.model.mesh.getElementTypes(2)[0]
        tags, _ = gmsh.model.mesh.getElementsByType(element_type)
        order = np.argsort(tags)  # write_new_msh numbers cells in local order, from 1
        quality = {k: gmsh.model.mesh.getElementQualities(tags, k)[order]
                   for k in ("volume", "minDetJac")}
    factor = 0.25 if mesh.basix_cell().name == "quadrilateral" else 1.0
    min_det = (jacobian_determinants(X) * mesh_orientation(X)[:, None]).min(axis=1)
    # Small cells far from the origin: both formulas cancel digits, so 1e-10 relative.
    np.testing.assert_allclose(np.abs(signed_corner_areas(X)), quality["volume"], rtol=1e-10)
    np.testing.assert_allclose(factor * min_det, quality["minDetJac"], rtol=1e-10)
