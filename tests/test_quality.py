"""Quality measures against independent implementations."""

import numpy as np
import pytest
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.coordinates import boundary_condition, coordinate_function
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import (
    SmoothnessFunctional,
    corner_angles,
    count_inverted,
    held_bounds,
    jacobian_determinants,
    mean_ratios,
    scaled_jacobians,
    worst_shapes,
)

pytestmark = pytest.mark.mpi


def _triangles(X):
    V = X.function_space
    n = V.mesh.topology.index_map(2).size_local
    return X.x.array.reshape(-1, 2)[V.dofmap.list[:n]]


def test_smoothness_functional_p1_closed_form():
    """Eq. 45 on P1 triangles: per cell |J|^2 / (2 |det J|) times the reference area 1/2."""
    X = coordinate_function(gallery.perturbed_square(11, "triangle", amplitude=0.4))
    p = _triangles(X)
    J = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=-1)
    det = np.linalg.det(J)
    expected = MPI.COMM_WORLD.allreduce(np.sum((J**2).sum(axis=(1, 2)) / (2 * abs(det)) / 2))
    assert np.isclose(SmoothnessFunctional(X).value(), expected, rtol=1e-12)
    # The equilateral reference: (a^2 + b^2 + c^2) / (4 sqrt(3) area) per cell, times its area.
    edges = [p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]]
    sides = sum((e**2).sum(axis=1) for e in edges)
    area = abs(det) / 2
    quality = sides / (4 * np.sqrt(3) * area)  # 1 for an equilateral triangle
    expected_eq = MPI.COMM_WORLD.allreduce(np.sum(quality * np.sqrt(3) / 4))
    assert np.isclose(SmoothnessFunctional(X, equilateral=True).value(), expected_eq, rtol=1e-12)


def test_inverted_cells_of_the_swan():
    """Counted by det J at the corners, its minimum on a Q1 cell; the shoelace area misses some."""
    X = coordinate_function(gallery.swan(21))
    orientation = mesh_orientation(X)
    assert np.all(orientation == 1.0)
    det = jacobian_determinants(X)
    # Bilinear corner determinants, computed independently from the corner triangles.
    V = X.function_space
    n = V.mesh.topology.index_map(2).size_local
    p = X.x.array.reshape(-1, 2)[V.dofmap.list[:n]]
    corner = []
    for a, b, c in [(0, 1, 2), (1, 3, 0), (3, 2, 1), (2, 0, 3)]:
        u, v = p[:, b] - p[:, a], p[:, c] - p[:, a]
        corner.append(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
    folded_corner = np.any(np.array(corner) <= 0, axis=0)
    assert np.array_equal(folded_corner, np.any(det[:, :4] <= 0, axis=1))
    total = count_inverted(X, orientation)
    assert total >= MPI.COMM_WORLD.allreduce(int(folded_corner.sum())) > 0


def _least(values: np.ndarray) -> float:
    return MPI.COMM_WORLD.allreduce(values.min(initial=np.inf), op=MPI.MIN)


@pytest.mark.parametrize("mesh", [lambda: gallery.swan(11),
                                  lambda: gallery.perturbed_square(8, "triangle", seed=2)],
                         ids=["swan", "triangles"])
def test_held_bounds_stay_wherever_the_free_nodes_go(mesh):
    """The bounds of ``held_bounds`` depend on the held nodes only, and no placement of the
    other nodes gives a worst shape or smallest angle above them."""
    X = coordinate_function(mesh())
    orientation = mesh_orientation(X)
    held = np.zeros(len(X.x.array), dtype=bool)
    held[boundary_condition(X).dof_indices()[0]] = True
    free = ~np.repeat(held.reshape(-1, 2).all(axis=1), 2)
    bounds = held_bounds(X, ~free[::2], orientation)
    assert 0 < bounds[0] <= 1 and 0 < bounds[1] < 180
    x0, rng = X.x.array.copy(), np.random.default_rng(MPI.COMM_WORLD.rank)
    for scale in (1e-3, 1e-2, 1e-1):
        X.x.array[free] = x0[free] + scale * rng.uniform(-1, 1, free.sum())
        X.x.scatter_forward()  # the owners' moves, the same on every rank
        assert held_bounds(X, ~free[::2], orientation) == bounds
        assert _least(worst_shapes(X, orientation)) <= bounds[0]
        assert _least(corner_angles(X)) <= bounds[1]


def test_uniform_grids_score_one():
    for cell in ["quadrilateral", "triangle"]:
        X = coordinate_function(gallery.uniform_square(5, cell))
        expected = 1.0 if cell == "quadrilateral" else np.sin(np.pi / 4) * 2 / np.sqrt(3)
        assert np.allclose(scaled_jacobians(X), expected)
    X = coordinate_function(gallery.equilateral(5, 5))
    assert np.allclose(scaled_jacobians(X), 1.0)


@pytest.mark.serial
def test_mean_ratio_against_gmsh(tmp_path):
    """Our mean ratio of P1 triangles is gmsh's minSICN (the signed inverse condition number)."""
    from ufl_smooth.io import gmsh_session, read_msh

    with gmsh_session() as gmsh:
        gmsh.model.occ.addDisk(0, 0, 0, 1.0, 0.6)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.2)
        gmsh.model.mesh.generate(2)
        _, elements, _ = gmsh.model.mesh.getElements(2)
        expected = np.sort(gmsh.model.mesh.getElementQualities(elements[0], "minSICN"))
        gmsh.write(str(tmp_path / "disk.msh"))
    X = coordinate_function(read_msh(tmp_path / "disk.msh").mesh)
    ours = np.sort(mean_ratios(X, mesh_orientation(X)))
    assert len(ours) == len(expected) > 50
    assert np.abs(ours - expected).max() < 1e-9
