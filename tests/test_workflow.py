"""The dolfinx user's workflow: MeshData in, tags kept, in-place update, boundary motion."""

import warnings

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from mpi4py import MPI

import ufl_smooth
from ufl_smooth.coordinates import boundary_dofs, coordinate_function
from ufl_smooth.io import gmsh_session

pytestmark = pytest.mark.mpi

CENTRE, RADIUS = np.array([0.5, 0.5]), 0.15
HOLE, WALLS = 2, 3


def _plate(order: int, quads: bool) -> dolfinx.io.gmsh.MeshData:
    """A unit plate with an elliptic hole from gmsh's model_to_mesh (gdim 3, z = 0)."""
    partitioner = dolfinx.mesh.create_cell_partitioner(dolfinx.mesh.GhostMode.shared_facet, 2)
    with gmsh_session() as gmsh:
        if MPI.COMM_WORLD.rank == 0:
            occ = gmsh.model.occ
            plate = occ.addRectangle(0, 0, 0, 1, 1)
            hole = occ.addDisk(*CENTRE, 0, RADIUS, 0.4 * RADIUS)
            occ.cut([(2, plate)], [(2, hole)])
            occ.synchronize()
            curves = [c for _, c in gmsh.model.getEntities(1)]
            on_hole = [c for c in curves if np.linalg.norm(
                gmsh.model.occ.getCenterOfMass(1, c)[:2] - CENTRE) < RADIUS]
            gmsh.model.addPhysicalGroup(1, on_hole, HOLE)
            gmsh.model.addPhysicalGroup(1, [c for c in curves if c not in on_hole], WALLS)
            gmsh.model.addPhysicalGroup(2, [s for _, s in gmsh.model.getEntities(2)], 1)
            gmsh.option.setNumber("Mesh.MeshSizeMax", 0.06)
            gmsh.option.setNumber("Mesh.RecombineAll", int(quads))
            gmsh.option.setNumber("Mesh.Algorithm", 8 if quads else 6)
            gmsh.model.mesh.generate(2)
            gmsh.model.mesh.setOrder(order)
        return dolfinx.io.gmsh.model_to_mesh(gmsh.model, MPI.COMM_WORLD, 0, gdim=3,
                                            partitioner=partitioner)


def _poisson(mesh, facet_tags) -> float:
    """||u||^2 of -div grad u = 1, u = 0 on the hole, u = 1 on the walls (tags needed)."""
    V = dolfinx.fem.functionspace(mesh, ("Lagrange", 1))
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    mesh.topology.create_connectivity(1, 2)
    bcs = [dolfinx.fem.dirichletbc(value, dolfinx.fem.locate_dofs_topological(
        V, 1, facet_tags.find(tag)), V) for tag, value in
        ((HOLE, dolfinx.default_scalar_type(0.0)), (WALLS, dolfinx.default_scalar_type(1.0)))]
    # A fixed quadrature: UFL's estimate differs between gdim 2 and 3 on non-affine quads.
    dx = ufl.dx(metadata={"quadrature_degree": 4})
    problem = dolfinx.fem.petsc.LinearProblem(
        ufl.inner(ufl.grad(u), ufl.grad(v)) * dx, v * dx, bcs=bcs,
        petsc_options_prefix="workflow_poisson_",
        petsc_options={"ksp_type": "preonly", "pc_type": "lu"})
    uh = problem.solve()
    return mesh.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(uh**2 * dx)))


@pytest.mark.parametrize("quads", [False, True], ids=["triangles", "quads"])
def test_meshdata_in_place_and_tags(quads):
    data = _plate(1, quads)
    assert data.mesh.geometry.dim == 3
    x0 = data.mesh.geometry.x.copy()
    result = ufl_smooth.smooth(data, in_place=True)
    assert result.converged
    assert np.abs(data.mesh.geometry.x[:, :2] - result.mesh.geometry.x[:, :2]).max() == 0.0
    assert np.all(data.mesh.geometry.x[:, 2] == x0[:, 2])
    moved = MPI.COMM_WORLD.allreduce(np.abs(data.mesh.geometry.x - x0).max(), op=MPI.MAX)
    assert moved > 1e-4  # it was smoothed
    # the user's facet tags are valid on the updated mesh and on result.mesh alike
    assert np.isclose(_poisson(data.mesh, data.facet_tags),
                      _poisson(result.mesh, data.facet_tags), rtol=1e-10)


def test_in_place_leaves_a_failed_run_untouched():
    data = _plate(1, True)
    x0 = data.mesh.geometry.x.copy()
    with pytest.warns(ufl_smooth.SmoothingWarning):
        result = ufl_smooth.smooth(data, method="paper", max_it=1, in_place=True)
    assert not result.converged
    assert np.array_equal(data.mesh.geometry.x, x0)


def _rotation(angle_deg: float):
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))

    def u(x):
        d = x[:2] - CENTRE[:, None]
        near = np.linalg.norm(d, axis=0) < 1.5 * RADIUS  # the hole's nodes only
        rotated = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        return np.where(near, rotated - d, 0.0)

    return u


def _shift(distance: float):
    def u(x):
        near = np.linalg.norm(x[:2] - CENTRE[:, None], axis=0) < 1.5 * RADIUS
        return np.where(near, np.array([[distance], [0.0]]), 0.0)

    return u


@pytest.mark.parametrize("order,quads", [(1, False), (1, True), (2, False)],
                         ids=["P1", "Q1", "P2"])
@pytest.mark.parametrize("motion", [_rotation(90.0), _shift(2 * 0.4 * RADIUS)],
                         ids=["rotate-90", "shift-two-minor-radii"])
def test_boundary_displacement(order, quads, motion):
    """Large motions in one call: valid, and the boundary nodes exactly at x + u(x)."""
    mesh = _plate(order, quads).mesh
    X0 = coordinate_function(ufl_smooth.coordinates.planar_mesh(mesh))
    x = X0.function_space.tabulate_dof_coordinates().T
    expected = X0.x.array.reshape(-1, 2) + motion(x).T
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        result = ufl_smooth.smooth(mesh, boundary_displacement=motion)
    assert result.converged and result.inverted_cells_after == 0
    dofs = boundary_dofs(X0)
    error = np.abs(result.coordinates.x.array[dofs] - expected.ravel()[dofs]).max(initial=0.0)
    assert MPI.COMM_WORLD.allreduce(error, op=MPI.MAX) <= 1e-12
    assert result.stages[0]["stage"] == "untangle"  # the motion had folded cells
