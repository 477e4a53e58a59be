"""Node positions as a dolfinx Function, and back: the unknown of every smoother here.

The coordinate field X lives on the mesh's own coordinate element, so a cell's dofs are its
geometry nodes. A smoothed mesh keeps the input's topology (and so its cell and facet tags);
only ``geometry.x`` differs.
"""

import basix
import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.meshes import with_planar_geometry
from ufl_smooth.parallel import raise_if_any

CELLS = {2: (basix.CellType.triangle, basix.CellType.quadrilateral),
         3: (basix.CellType.tetrahedron, basix.CellType.hexahedron)}


def check_mesh(mesh: dolfinx.mesh.Mesh) -> None:
    """Raise ValueError unless the mesh is a 2D or 3D mesh with coordinates of its dimension.

    2D: triangles or quadrilaterals; 3D: tetrahedra or hexahedra.
    """
    if mesh.topology.dim not in CELLS or mesh.geometry.dim != mesh.topology.dim:
        raise ValueError(
            f"ufl-smooth needs a 2D or 3D mesh with coordinates of its dimension, got "
            f"topological dimension {mesh.topology.dim} and geometric dimension "
            f"{mesh.geometry.dim}"
        )
    if mesh.basix_cell() not in CELLS[mesh.topology.dim]:
        raise ValueError(f"unsupported cell type {mesh.basix_cell().name}")


def check_partition(mesh: dolfinx.mesh.Mesh, what: str = "cells") -> None:
    """Raise ValueError on every rank if a rank owns no cell of the mesh (collective).

    ``what``: the cells' name in the message (a mixed mesh's part: its cell type's).
    """
    cells = mesh.topology.index_map(mesh.topology.dim)
    raise_if_any(mesh.comm, None if cells.size_local else (
        f"a rank has no {what} of the mesh ({cells.size_global} on {mesh.comm.size} ranks): "
        "run on fewer ranks"))


def coordinate_function(mesh: dolfinx.mesh.Mesh) -> dolfinx.fem.Function:
    """The node positions as a vector field on the coordinate element's space."""
    V = dolfinx.fem.functionspace(mesh, mesh.ufl_domain().ufl_coordinate_element())
    X = dolfinx.fem.Function(V, name="coordinates")
    gdim = mesh.geometry.dim
    X.x.array.reshape(-1, gdim)[V.dofmap.list] = mesh.geometry.x[mesh.geometry.dofmaps[0], :gdim]
    return X


def mesh_with_coordinates(X: dolfinx.fem.Function) -> dolfinx.mesh.Mesh:
    """A new mesh with X's topology and node positions X (node numbering kept)."""
    mesh = X.function_space.mesh
    geometry = mesh.geometry
    x = np.zeros((geometry.x.shape[0], geometry.dim))
    x[geometry.dofmaps[0]] = X.x.array.reshape(-1, geometry.dim)[X.function_space.dofmap.list]
    return with_planar_geometry(mesh, x, geometry.dim)


def boundary_condition(X: dolfinx.fem.Function) -> dolfinx.fem.DirichletBC:
    """All nodes on the domain boundary fixed at their positions in X (Eq. 12)."""
    V = X.function_space
    mesh = V.mesh
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, tdim)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    dofs = dolfinx.fem.locate_dofs_topological(V, tdim - 1, facets)
    fixed = dolfinx.fem.Function(V)
    fixed.x.array[:] = X.x.array
    return dolfinx.fem.dirichletbc(fixed, dofs)


def planar_mesh(mesh) -> dolfinx.mesh.Mesh:
    """The mesh as gdim 2: a ``Mesh`` or a gmsh ``MeshData``, gdim 2 or gdim 3 with one z.

    gmsh's ``model_to_mesh`` gives gdim 3 with z = 0; such a mesh is taken with its x and y
    (same topology, same node numbering). ValueError on every rank otherwise. A 3D mesh is
    returned as it is.
    """
    mesh = getattr(mesh, "mesh", mesh)  # dolfinx.io.gmsh.MeshData
    if not isinstance(mesh, dolfinx.mesh.Mesh):
        raise ValueError(f"expected a dolfinx Mesh or MeshData, got {type(mesh).__name__}")
    if mesh.geometry.dim == 3 and mesh.topology.dim == 2:
        z = mesh.geometry.x[:, 2]
        low = mesh.comm.allreduce(z.min(initial=np.inf), op=MPI.MIN)
        high = mesh.comm.allreduce(z.max(initial=-np.inf), op=MPI.MAX)
        if high > low:
            raise ValueError("the mesh's nodes are not in one plane z = const; ufl-smooth "
                             "smooths planar 2D meshes")
        return with_planar_geometry(mesh, mesh.geometry.x)
    return mesh


def boundary_dofs(X: dolfinx.fem.Function) -> np.ndarray:
    """Local indices into ``X.x.array`` of the boundary nodes' components (owned and ghost)."""
    return boundary_condition(X).dof_indices()[0]


def held_dofs(X: dolfinx.fem.Function, bcs: list) -> np.ndarray:
    """A flag per entry of ``X.x.array`` (owned and ghost): held by one of ``bcs``."""
    held = np.zeros(len(X.x.array), dtype=bool)
    for bc in bcs:
        held[bc.dof_indices()[0]] = True
    return held


def held_nodes(X: dolfinx.fem.Function, bcs: list) -> np.ndarray:
    """A flag per node of X (owned and ghost): one of its components held by ``bcs``."""
    return held_dofs(X, bcs).reshape(-1, X.function_space.dofmap.bs).any(axis=1)
