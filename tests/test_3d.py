"""3D: tetrahedra and hexahedra, orders 1 and 2, with the mathematics and the contract of 2D.

Grids: uniform and perturbed cubes (hexahedra, or Kuhn tetrahedra: six a cube), the curved
duct (a swept, bent swan TFI: folded), a gmsh tetrahedral block with a cylindrical hole, each
clean and with interior vertices pushed across a neighbour (``meshes.fold_vertices``).
"""

import pathlib

import numpy as np
import pytest
from helpers import max_over_ranks, nodes_by_input_index, smoothing_problem, taylor_orders
from mpi4py import MPI
from ufl_smooth.forms.harmonic_map import REGULAR_TETRAHEDRON

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.coordinates import boundary_condition, coordinate_function
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import count_inverted

pytestmark = pytest.mark.mpi
CELLS = ["hexahedron", "tetrahedron"]
# Unfolded perturbations (Kuhn tetrahedra are flatter than cubes).
AMPLITUDE = {"hexahedron": 0.2, "tetrahedron": 0.15}


def _moved(a, b) -> float:
    return max_over_ranks(np.abs(a.geometry.x - b.geometry.x).max(initial=0.0))


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("cell", CELLS)
def test_identity_property(cell, order):
    """With the input's own metric (A = sqrt(g) g^-1 of G = J^T J) the input solves Eq. 33."""
    mesh = gallery.perturbed_cube(5, cell, AMPLITUDE[cell], order=order)
    problem, X, _ = smoothing_problem(mesh, target="current")
    problem.solver.computeFunction(X.x.petsc_vec, problem.b)
    problem.solver.computeJacobian(X.x.petsc_vec, problem.A)
    assert problem.b.norm() <= 1e-12 * problem.A.norm() * X.x.petsc_vec.norm()
    problem.destroy()
    result = ufl_smooth.smooth(mesh, method="paper", target="current")
    assert result.converged and _moved(result.mesh, mesh) <= 1e-12


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize(("cell", "target"), [("hexahedron", "neighbour"),
                                              ("hexahedron", "orthogonal"),
                                              ("tetrahedron", "equilateral")])
def test_fixed_points(cell, target, order):
    """The uniform grid solves Eq. 33 (hexahedra: centres across opposite faces; Kuhn
    tetrahedra: the regular tetrahedron, whose stiffness weighs every edge alike), and a
    perturbed grid is smoothed back onto it."""
    uniform = gallery.uniform_cube(5, cell, order)
    problem, X, _ = smoothing_problem(uniform, target=target)
    problem.solver.computeFunction(X.x.petsc_vec, problem.b)
    problem.solver.computeJacobian(X.x.petsc_vec, problem.A)
    assert problem.b.norm() <= 1e-12 * problem.A.norm() * X.x.petsc_vec.norm()
    problem.destroy()
    result = ufl_smooth.smooth(uniform, method="paper", target=target)
    assert result.converged and _moved(result.mesh, uniform) <= 1e-12
    perturbed = gallery.perturbed_cube(5, cell, 0.2, order=order)
    result = ufl_smooth.smooth(perturbed, method="paper", target=target, rtol=1e-11)
    assert result.converged and _moved(result.mesh, uniform) <= 1e-10


@pytest.mark.parametrize(("cell", "target", "ghost", "order"), [
    ("hexahedron", "neighbour", "continuous", 1),
    ("hexahedron", "neighbour", "continuous", 2),
    ("hexahedron", "orthogonal", "normal", 1),
    ("hexahedron", "neighbour", "spacing", 1),
    ("hexahedron", "neighbour", "spacing", 2),
    ("tetrahedron", "neighbour", "continuous", 1),
    ("tetrahedron", "neighbour", "normal", 2),
    ("tetrahedron", "orthogonal", "spacing", 1),
])
def test_taylor_jacobian(cell, target, ghost, order):
    """|F(X + h dX) - F(X) - h J dX| falls like h^2: the 3D chain-rule Jacobian is exact."""
    mesh = gallery.perturbed_cube(4, cell, AMPLITUDE[cell], seed=3, order=order)
    orders = taylor_orders(mesh, target, ghost)
    assert orders.min() >= 1.9, orders


def test_newton_quadratic():
    """Newton with the exact Jacobian converges quadratically on a perturbed hexahedral grid
    (exact linear solves: the Krylov path's inexact Newton is superlinear by design)."""
    mesh = gallery.perturbed_cube(7, "hexahedron", 0.3)
    result = ufl_smooth.smooth(mesh, method="paper", solver="newton", rtol=1e-10,
                               linear_solver="lu")
    assert result.converged and result.iterations <= 6
    r = np.array(result.residual_history) / result.residual_history[0]
    k = np.flatnonzero((r[1:] > 1e-13) & (r[:-1] < 1e-1))
    assert len(k) >= 1
    assert (np.log(r[k + 1]) / np.log(r[k])).min() >= 1.8


def _boundary_kept(mesh, result) -> float:
    X = coordinate_function(mesh)
    dofs = boundary_condition(X).dof_indices()[0]
    return max_over_ranks(np.abs(result.coordinates.x.array[dofs] - X.x.array[dofs])
                          .max(initial=0.0))


MESHES = {
    "hexahedra-folded": lambda: gallery.perturbed_cube(6, "hexahedron", 0.3, folds=3),
    "tetrahedra-folded": lambda: gallery.perturbed_cube(6, "tetrahedron", 0.15, folds=3),
    "hexahedra-q2-folded": lambda: gallery.perturbed_cube(5, "hexahedron", 0.3, order=2,
                                                         folds=1),
    "curved-duct": lambda: gallery.curved_duct(11, nz=5),
    "solid-with-hole": lambda: gallery.solid_with_hole(0.3),
    "solid-with-hole-folded": lambda: gallery.solid_with_hole(0.2, folds=4),
    "solid-with-hole-p2": lambda: gallery.solid_with_hole(0.4, order=2),
    "hexahedra": lambda: gallery.perturbed_cube(6, "hexahedron", 0.3),
    "tetrahedra-p2": lambda: gallery.perturbed_cube(4, "tetrahedron", 0.15, order=2),
}


@pytest.mark.parametrize("name", MESHES)
def test_contract(name):
    """Folded meshes come out valid (det J > 0 at nodes and quadrature points), clean ones
    valid and no worse; the boundary nodes stay put."""
    mesh = MESHES[name]()
    result = ufl_smooth.smooth(mesh)
    if name.endswith("folded") or name == "curved-duct":
        assert result.inverted_cells_before > 0
    else:
        assert result.inverted_cells_before == 0
        before, after = result.quality_before, result.quality_after
        assert after["nsf"] <= before["nsf"] * (1 + 1e-6)
        assert after["worst_shape"] >= before["worst_shape"] - 1e-6 * abs(before["worst_shape"])
        assert after["min_angle_deg"] >= before["min_angle_deg"] * (1 - 1e-6)
    assert result.converged, result.shortfalls
    X = result.coordinates
    assert count_inverted(X, mesh_orientation(coordinate_function(mesh))) == 0
    assert _boundary_kept(mesh, result) <= 1e-12


@pytest.mark.parametrize("cell", CELLS)
def test_serial_equals_parallel(cell):
    """The run on all ranks gives the nodes of a run on one rank, to 1e-10."""
    def build(comm):
        return gallery.perturbed_cube(6, cell, AMPLITUDE[cell], comm=comm, folds=2)

    target = "neighbour" if cell == "hexahedron" else "equilateral"
    world = ufl_smooth.smooth(build(MPI.COMM_WORLD), method="paper", target=target)
    alone = ufl_smooth.smooth(build(MPI.COMM_SELF), method="paper", target=target,
                              petsc_options_prefix=f"self{MPI.COMM_WORLD.rank}_")
    assert world.converged and alone.converged
    assert world.iterations == alone.iterations
    x_world = nodes_by_input_index(world.mesh)
    x_alone = alone.mesh.geometry.x[np.argsort(alone.mesh.geometry.input_global_indices)]
    assert np.abs(x_world - x_alone).max() <= 1e-10


def test_msh_round_trip_and_cli(tmp_path_factory):
    """A 3D .msh (4- and 10-node tetrahedra, 8-node hexahedra) is read, smoothed by the command
    and written back with the input's nodes, elements and physical groups; only nodes move."""
    import gmsh

    from ufl_smooth.cli import main
    from ufl_smooth.io import gmsh_session, read_mesh, write_new_msh

    comm = MPI.COMM_WORLD
    folder = pathlib.Path(comm.bcast(str(tmp_path_factory.mktemp("msh3d")) if comm.rank == 0
                                     else None))
    size = comm.size
    for name, mesh in [("tet4", gallery.perturbed_cube(5, "tetrahedron", 0.15, folds=2)),
                       ("tet10", gallery.perturbed_cube(4, "tetrahedron", 0.15, order=2)),
                       ("hex8", gallery.curved_duct(7, nz=4))]:
        path, out = folder / f"{name}-{size}.msh", folder / f"{name}-{size}-out.msh"
        write_new_msh(mesh, path)
        read = read_mesh(path).mesh
        assert read.topology.dim == 3 and read.basix_cell() == mesh.basix_cell()
        assert read.topology.index_map(3).size_global == mesh.topology.index_map(3).size_global
        assert main([str(path), "-o", str(out), "-q"]) == 0
        assert main(["quality", str(out)]) == 0
        if comm.rank == 0:
            def load(p):
                with gmsh_session():
                    gmsh.open(str(p))
                    tags, x, _ = gmsh.model.mesh.getNodes()
                    _, etags, enodes = gmsh.model.mesh.getElements()
                    groups = gmsh.model.getPhysicalGroups()
                return tags, x.reshape(-1, 3), [t.tolist() for t in etags], \
                    [n.tolist() for n in enodes], groups

            before, after = load(path), load(out)
            assert np.array_equal(before[0], after[0]) and before[2:] == after[2:]
            assert np.abs(after[1] - before[1]).max() > 1e-3


# Verdict's hexahedron corners in VTK numbering (node, then its edge neighbours, right-handed)
# and VTK's node i as dolfinx's tensor-product node.
_VTK_CORNERS = [(0, 1, 3, 4), (1, 2, 0, 5), (2, 3, 1, 6), (3, 0, 2, 7), (4, 7, 5, 0),
                (5, 4, 6, 1), (6, 5, 7, 2), (7, 6, 4, 3)]
_VTK_TO_DOLFINX = [0, 1, 3, 2, 4, 5, 7, 6]


def _independent_figures(p: np.ndarray, cell: str):
    """(shape, minimum dihedral angle) per cell from corner positions, written apart from
    ufl_smooth.quality: Verdict's corner tables, the edge-length mean ratio, face normals."""
    if cell == "hexahedron":
        corners = [[_VTK_TO_DOLFINX[v] for v in c] for c in _VTK_CORNERS]
    else:  # each vertex with the other three, ordered to be right-handed on the reference
        corners = [(0, 1, 2, 3), (1, 0, 3, 2), (2, 0, 1, 3), (3, 0, 2, 1)]
    jacobians, dihedral = [], []
    for v, a, b, c in corners:
        e = [p[:, a] - p[:, v], p[:, b] - p[:, v], p[:, c] - p[:, v]]
        lengths = np.prod([np.linalg.norm(x, axis=1) for x in e], axis=0)
        jacobians.append(np.einsum("ci,ci->c", np.cross(e[0], e[1]), e[2]) / lengths)
        for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # angle of faces (e_i, e_j), (e_i, e_k)
            n1, n2 = np.cross(e[i], e[j]), np.cross(e[i], e[k])
            cos = np.einsum("ci,ci->c", n1, n2) / (np.linalg.norm(n1, axis=1)
                                                    * np.linalg.norm(n2, axis=1))
            dihedral.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    if cell == "hexahedron":
        shape = np.min(jacobians, axis=0)
    else:  # 12 (3 |V|)^(2/3) / sum of squared edge lengths, signed
        volume = np.einsum("ci,ci->c", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]),
                           p[:, 3] - p[:, 0]) / 6
        edges = sum(np.sum((p[:, i] - p[:, j]) ** 2, axis=1)
                    for i in range(4) for j in range(i + 1, 4))
        shape = 12 * np.sign(volume) * np.abs(3 * volume) ** (2 / 3) / edges
    return shape, np.min(dihedral, axis=0)


@pytest.mark.serial
@pytest.mark.parametrize("cell", CELLS)
def test_quality_against_an_independent_implementation(cell):
    """Scaled Jacobian (hexahedra), mean ratio (tetrahedra) and dihedral angles agree with a
    separate implementation on a perturbed grid with folds; 1 and the known angles on the
    ideal cells."""
    from ufl_smooth.quality import corner_angles, worst_shapes

    mesh = gallery.perturbed_cube(5, cell, 0.45, seed=1, folds=2, comm=MPI.COMM_SELF)
    X = coordinate_function(mesh)
    corners = 8 if cell == "hexahedron" else 4
    p = X.x.array.reshape(-1, 3)[X.function_space.dofmap.list][:, :corners]
    shape, dihedral = _independent_figures(p, cell)
    assert np.any(shape < 0)  # the folds are seen
    assert np.allclose(worst_shapes(X, 1.0), shape, rtol=1e-12, atol=1e-14)
    assert np.allclose(corner_angles(X).min(axis=1), dihedral, rtol=1e-12, atol=1e-9)
    ideal = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1], [1, 0, 1],
                      [0, 1, 1], [1, 1, 1]]) if cell == "hexahedron" else \
        np.array([[0.0, 0.0, 0.0], *np.array(REGULAR_TETRAHEDRON).T])
    from ufl_smooth.meshes import create_mesh

    one = coordinate_function(create_mesh(MPI.COMM_SELF, np.arange(len(ideal))[None], ideal,
                                          cell))
    assert np.allclose(worst_shapes(one, 1.0), 1.0)
    angle = 90.0 if cell == "hexahedron" else np.degrees(np.arccos(1 / 3))
    assert np.allclose(corner_angles(one), angle)


def test_boundary_motion_in_place():
    """A hole moved by ``boundary_displacement`` (0.15 along x, 3/5 of its radius): the interior
    follows without folding, the boundary nodes sit at x + u, and ``in_place`` writes them."""
    mesh = gallery.solid_with_hole(0.2)
    x0 = mesh.geometry.x.copy()

    def u(x):
        on_hole = np.hypot(x[0] - 1, x[1] - 0.5) < 0.26
        return np.stack([0.15 * on_hole, 0 * x[0], 0 * x[0]])

    X = coordinate_function(mesh)
    dofs = boundary_condition(X).dof_indices()[0]
    expected = X.x.array.copy()
    expected[dofs] += u(X.x.array.reshape(-1, 3).T).T.ravel()[dofs]
    result = ufl_smooth.smooth(mesh, boundary_displacement=u, in_place=True)
    assert result.converged and result.inverted_cells_after == 0
    assert max_over_ranks(np.abs(result.coordinates.x.array[dofs] - expected[dofs])
                          .max(initial=0.0)) <= 1e-12
    assert np.array_equal(mesh.geometry.x, result.mesh.geometry.x)
    assert max_over_ranks(np.abs(mesh.geometry.x - x0).max(initial=0.0)) >= 0.15 - 1e-12


@pytest.mark.serial
def test_hexahedron_inverted_inside_with_valid_corners():
    """det J of a trilinear hexahedron is not affine: this one (found by random search) has
    positive corner Jacobians and a negative one at a Gauss point, and counts as inverted."""
    from ufl_smooth.meshes import create_mesh
    from ufl_smooth.quality import jacobian_determinants, scaled_jacobians

    x = np.array([[0.461, 0.131, -0.317], [0.423, -0.229, 0.584], [-0.502, 0.439, -0.269],
                  [1.303, 0.942, -0.253], [0.328, -0.487, 0.503], [1.05, 0.587, 0.679],
                  [0.312, 1.458, 1.48], [1.167, 1.053, 1.388]])
    X = coordinate_function(create_mesh(MPI.COMM_SELF, np.arange(8)[None], x, "hexahedron"))
    det = jacobian_determinants(X)[0]
    assert np.all(det[:8] > 0) and det[8:].min() < 0  # corners first, then Gauss points
    assert scaled_jacobians(X)[0] > 0
    assert count_inverted(X, np.ones(1)) == 1


@pytest.mark.serial
@pytest.mark.parametrize("cell", CELLS)
def test_cells_ordered_both_ways_round(cell):
    """Cells whose local vertex order is mirrored (every other one) are found so by the
    face-cycle parity and not counted as inverted; the smoothed mesh is that of the
    consistently ordered grid."""
    from ufl_smooth.meshes import create_mesh, kuhn_tetrahedra, structured_hexes

    consistent = gallery.perturbed_cube(5, cell, AMPLITUDE[cell], comm=MPI.COMM_SELF)
    x = consistent.geometry.x[np.argsort(consistent.geometry.input_global_indices)]
    cells = structured_hexes(5) if cell == "hexahedron" else kuhn_tetrahedra(5)
    mirrored = cells.copy()
    swap = [[0, 1, 2, 3, 4, 5, 6, 7], [4, 5, 6, 7, 0, 1, 2, 3]] if cell == "hexahedron" \
        else [[1, 2], [2, 1]]
    mirrored[::2, swap[0]] = cells[::2, swap[1]]
    mesh = create_mesh(MPI.COMM_SELF, mirrored, x, cell)
    X = coordinate_function(mesh)
    orientation = mesh_orientation(X)
    assert np.any(orientation < 0) and np.any(orientation > 0)
    assert count_inverted(X, orientation) == 0
    a = ufl_smooth.smooth(mesh, method="paper")
    b = ufl_smooth.smooth(create_mesh(MPI.COMM_SELF, cells, x, cell), method="paper")
    assert a.converged and b.converged
    xa = a.mesh.geometry.x[np.argsort(a.mesh.geometry.input_global_indices)]
    xb = b.mesh.geometry.x[np.argsort(b.mesh.geometry.input_global_indices)]
    assert np.abs(xa - xb).max() <= 1e-10
