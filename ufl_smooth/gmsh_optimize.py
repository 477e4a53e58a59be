"""gmsh's own mesh optimisers on our meshes, for comparison (Table 2 of the paper demo).

gmsh optimises only meshes that live on a parametrised surface, and moves a node only if it
is classified on the surface's interior. So the mesh is rebuilt as a plane surface bounded by
one line per boundary edge: the boundary nodes become geometry points and stay fixed, the
interior nodes get their parametric coordinates on the plane. gmsh renumbers nodes when it
optimises, so the result is read back through the cells, which keep their order.

In 3D (:func:`gmsh_optimize_3d`) the mesh is rebuilt as a discrete volume bounded by one
discrete surface: the nodes of boundary faces are classified on the surface (gmsh moves
volume nodes only), the others on the volume, and the boundary faces are the surface's
elements (Netgen meshes from them). gmsh optimises discrete entities when forced to.
"""

import dataclasses
import time

import basix
import dolfinx
import dolfinx.io.gmsh
import numpy as np

from ufl_smooth.coordinates import coordinate_function, mesh_with_coordinates
from ufl_smooth.io import GMSH_CELLS, gather_coordinates, gmsh_session
from ufl_smooth.meshes import create_mesh
from ufl_smooth.reference import corner_cycle, face_cycles

METHODS = ("Laplace2D", "Relocate2D", "UntangleMeshGeometry")
# gmsh's 3D optimisers: "Gmsh" is gmsh's default tetrahedral optimiser (method ""). It and
# Netgen swap, split and collapse tetrahedra; the others only move nodes (HighOrder*: the
# nodes of cells whose Jacobian ratio is below Mesh.HighOrderThresholdMin, order >= 2).
METHODS_3D = ("Gmsh", "Netgen", "Relocate3D", "HighOrder", "HighOrderElastic")
REMESHING_3D = ("Gmsh", "Netgen")


@dataclasses.dataclass
class GmshOptimizeResult:
    """The optimised mesh and gmsh's own time for the optimisation."""

    mesh: dolfinx.mesh.Mesh
    method: str
    optimize_time_s: float
    same_cells: bool = True  # False: gmsh changed the cells (the mesh is a new one)


def _boundary_loops(cells: np.ndarray | list) -> list[list[int]]:
    """Closed chains of the boundary edges (edges used by one cell), from corner cycles.

    ``cells``: one array of corner cycles, or a list of them (one per cell type).
    """
    edges = np.concatenate([np.stack([c, np.roll(c, -1, axis=1)], axis=-1).reshape(-1, 2)
                            for c in (cells if isinstance(cells, list) else [cells])])
    _, inverse, counts = np.unique(
        np.sort(edges, axis=1), axis=0, return_inverse=True, return_counts=True
    )
    following = dict(edges[counts[inverse] == 1].tolist())
    loops, left = [], set(following)
    while left:
        loop = [min(left)]
        while (step := following[loop[-1]]) != loop[0]:
            loop.append(step)
        left -= set(loop)
        loops.append(loop)
    return loops


def _optimize_rank0(x, corners, cells, gmsh_type, method, niter):
    """Node positions after gmsh's ``method`` (input order) and gmsh's time.

    For a mixed mesh ``corners``, ``cells`` and ``gmsh_type`` are lists, one per cell type.
    """
    with gmsh_session() as gmsh:
        geo = gmsh.model.geo
        loops = _boundary_loops(corners)
        fixed = np.unique(np.concatenate(loops))
        point = {v: geo.addPoint(*x[v], 0.0) for v in fixed.tolist()}
        curve_loops = [
            geo.addCurveLoop([geo.addLine(point[a], point[b])
                              for a, b in zip(loop, loop[1:] + loop[:1], strict=True)])
            for loop in loops
        ]
        surface = geo.addPlaneSurface(curve_loops)
        geo.synchronize()
        for _, curve in gmsh.model.getEntities(1):
            gmsh.model.mesh.setTransfiniteCurve(curve, 2)
        gmsh.model.mesh.generate(1)
        node = np.zeros(len(x), dtype=np.int64)
        for v, p in point.items():
            node[v] = gmsh.model.mesh.getNodes(0, p)[0][0]
        free = np.setdiff1d(np.arange(len(x)), fixed)
        node[free] = node.max() + 1 + np.arange(len(free))
        xyz = np.column_stack([x[free], np.zeros(len(free))]).ravel()
        gmsh.model.mesh.addNodes(
            2, surface, node[free], xyz, gmsh.model.getParametrization(2, surface, xyz)
        )
        blocks = list(zip(gmsh_type, cells, strict=True)) if isinstance(cells, list) else [
            (gmsh_type, cells)]  # a mixed mesh: one block per cell type
        for kind, block in blocks:
            gmsh.model.mesh.addElementsByType(surface, kind, [], node[block].ravel())
        start = time.perf_counter()
        gmsh.model.mesh.optimize(method, niter=niter)
        elapsed = time.perf_counter() - start
        tags, coords, _ = gmsh.model.mesh.getNodes()
        found = [gmsh.model.mesh.getElementsByType(kind) for kind, _ in blocks]
    position = np.empty((int(tags.max()) + 1, 2))
    position[tags.astype(np.int64)] = coords.reshape(-1, 3)[:, :2]
    y = np.empty_like(x)
    for (_, block), (element_tags, element_nodes) in zip(blocks, found, strict=True):
        element_nodes = element_nodes.reshape(len(block), -1)[np.argsort(element_tags)]
        y[block.ravel()] = position[element_nodes.astype(np.int64).ravel()]
    return y, elapsed


def gmsh_optimize(mesh: dolfinx.mesh.Mesh, method: str, niter: int = 10) -> GmshOptimizeResult:
    """Run ``gmsh.model.mesh.optimize(method)`` on a degree-1 mesh, boundary nodes fixed."""
    if method not in METHODS:
        raise ValueError(f"unknown gmsh method {method!r}; choose from {', '.join(METHODS)}")
    if mesh.geometry.cmaps[0].degree != 1:
        raise ValueError("the gmsh comparison is implemented for degree-1 meshes")
    x = gather_coordinates(mesh)
    owned = mesh.geometry.dofmaps[0][: mesh.topology.index_map(2).size_local]
    cells = mesh.comm.gather(mesh.geometry.input_global_indices[owned], root=0)
    result = None
    if mesh.comm.rank == 0:
        cells = np.concatenate(cells)
        name = mesh.basix_cell().name
        gmsh_type = {v: k for k, v in GMSH_CELLS.items()}[(name, 1)]
        perm = dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.to_type(name), cells.shape[1])
        corners = cells[:, corner_cycle(mesh.basix_cell())]
        result = _optimize_rank0(x, corners, cells[:, np.argsort(perm)], gmsh_type, method,
                                 niter)
    y, elapsed = mesh.comm.bcast(result, root=0)
    X = coordinate_function(mesh)
    geometry = mesh.geometry
    X.x.array.reshape(-1, 2)[X.function_space.dofmap.list] = y[
        geometry.input_global_indices[geometry.dofmaps[0]]
    ]
    return GmshOptimizeResult(mesh_with_coordinates(X), method, elapsed)


def _boundary_faces(cells: np.ndarray, cell: basix.CellType, degree: int, x: np.ndarray):
    """Boundary faces (corner cycles, outward) and all nodes on boundary faces.

    ``cells``: the cells' nodes in dolfinx order (vertices first); a face is on the boundary
    if one cell has it. Outward is away from the cell's vertex mean.
    """
    cycles = face_cycles(cell)
    faces = cells[:, : len(basix.geometry(cell))][:, cycles]
    flat = faces.reshape(-1, cycles.shape[1])
    _, inverse, counts = np.unique(np.sort(flat, axis=1), axis=0, return_inverse=True,
                                   return_counts=True)
    on_boundary = (counts[inverse] == 1).reshape(faces.shape[:2])
    owner, face = np.nonzero(on_boundary)
    outer = faces[owner, face]
    p = x[outer]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    away = p.mean(axis=1) - x[cells[owner, : len(basix.geometry(cell))]].mean(axis=1)
    inward = np.einsum("fd,fd->f", normal, away) < 0
    outer[inward] = outer[inward][:, ::-1]
    element = basix.create_element(basix.ElementFamily.P, cell, degree,
                                   basix.LagrangeVariant.equispaced)
    nodes = np.unique(np.concatenate([cells[owner[face == k]][:, closure].ravel() for k, closure
                                      in enumerate(element.entity_closure_dofs[2])]))
    return outer, nodes


def _new_cells(gmsh, input_tags: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and cells (dolfinx order) of the volume mesh gmsh's optimiser left.

    gmsh 4.15's Netgen optimiser on a discrete volume adds its tetrahedra beside the input's,
    which it leaves there: ``input_tags`` (the input cells' tags) are then dropped.
    """
    mesh = gmsh.model.mesh
    element_type = mesh.getElementTypes(3)[0]
    element_tags, element_nodes = mesh.getElementsByType(element_type)
    element_nodes = element_nodes.reshape(len(element_tags), -1)
    kept = ~np.isin(element_tags, input_tags) if input_tags is not None else slice(None)
    tags, coords, _ = mesh.getNodes()
    used, cells = np.unique(element_nodes[kept], return_inverse=True)
    x = coords.reshape(-1, 3)[np.argsort(tags)][np.searchsorted(np.sort(tags), used)]
    perm = dolfinx.io.gmsh.cell_perm_array(
        dolfinx.mesh.to_type(GMSH_CELLS[int(element_type)][0]), element_nodes.shape[1])
    return x, cells.reshape(-1, element_nodes.shape[1])[:, perm]


def _optimize_3d_rank0(x, cells, cell: str, degree: int, method: str, niter: int):
    """Run gmsh's 3D ``method`` on nodes ``x`` and cells (dolfinx order), on rank 0.

    Returns (x, None) with the moved nodes in input order if the cells are unchanged, else
    (x, cells) of gmsh's new mesh (dolfinx order); and gmsh's time.
    """
    volume_type = {v: k for k, v in GMSH_CELLS.items()}[(cell, degree)]
    to_gmsh = np.argsort(dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.to_type(cell),
                                                         cells.shape[1]))
    faces, fixed = _boundary_faces(cells, basix.CellType[cell], degree, x)
    free = np.setdiff1d(np.arange(len(x)), fixed)
    with gmsh_session() as gmsh:
        gmsh.model.add("optimize")
        mesh = gmsh.model.mesh
        gmsh.model.addDiscreteEntity(2, 1)
        gmsh.model.addDiscreteEntity(3, 1, [1])
        mesh.addNodes(2, 1, fixed + 1, x[fixed].ravel())
        mesh.addNodes(3, 1, free + 1, x[free].ravel())
        mesh.addElementsByType(1, 2 if faces.shape[1] == 3 else 3, 1 + np.arange(len(faces)),
                               (faces + 1).ravel())
        mesh.addElementsByType(1, volume_type, 1 + len(faces) + np.arange(len(cells)),
                               (cells[:, to_gmsh] + 1).ravel())
        start = time.perf_counter()
        mesh.optimize("" if method == "Gmsh" else method, force=True, niter=niter)
        elapsed = time.perf_counter() - start
        tags, coords, _ = mesh.getNodes()
        element_tags, element_nodes = mesh.getElementsByType(volume_type)
        if len(element_tags) != len(cells) or len(tags) != len(x):
            netgen_leftovers = 1 + len(faces) + np.arange(len(cells)) if method == "Netgen" \
                else None
            return _new_cells(gmsh, netgen_leftovers), elapsed
    position = np.empty((int(tags.max()) + 1, 3))
    position[tags.astype(np.int64)] = coords.reshape(-1, 3)
    element_nodes = element_nodes.reshape(len(cells), -1)[np.argsort(element_tags)]
    y = np.empty_like(x)
    y[cells[:, to_gmsh].ravel()] = position[element_nodes.astype(np.int64).ravel()]
    return (y, None), elapsed


def gmsh_optimize_3d(mesh: dolfinx.mesh.Mesh, method: str,
                     niter: int = 10) -> GmshOptimizeResult:
    """Run gmsh's 3D optimiser ``method`` on tetrahedra or hexahedra, boundary nodes fixed.

    Relocate3D and HighOrder* move nodes only: the result has ``mesh``'s cells and
    distribution. Gmsh and Netgen (tetrahedra of order 1) change the cells: the result is
    a new mesh (``same_cells`` False) made from gmsh's on rank 0.
    """
    if method not in METHODS_3D:
        raise ValueError(f"unknown gmsh 3D method {method!r}; choose from "
                         f"{', '.join(METHODS_3D)}")
    name, degree = mesh.basix_cell().name, mesh.geometry.cmaps[0].degree
    if name not in ("tetrahedron", "hexahedron"):
        raise ValueError(f"gmsh_optimize_3d needs tetrahedra or hexahedra, not {name}")
    if method in REMESHING_3D and (name, degree) != ("tetrahedron", 1):
        raise ValueError(f"gmsh's {method} optimiser works on degree-1 tetrahedra only")
    x = gather_coordinates(mesh)
    owned = mesh.geometry.dofmaps[0][: mesh.topology.index_map(3).size_local]
    cells = mesh.comm.gather(mesh.geometry.input_global_indices[owned], root=0)
    result = None
    if mesh.comm.rank == 0:
        result = _optimize_3d_rank0(x, np.concatenate(cells), name, degree, method, niter)
    (y, new_cells), elapsed = mesh.comm.bcast(result, root=0)
    if new_cells is not None:
        return GmshOptimizeResult(create_mesh(mesh.comm, new_cells, y, name, degree), method,
                                  elapsed, same_cells=False)
    X = coordinate_function(mesh)
    geometry = mesh.geometry
    X.x.array.reshape(-1, 3)[X.function_space.dofmap.list] = y[
        geometry.input_global_indices[geometry.dofmaps[0]]
    ]
    return GmshOptimizeResult(mesh_with_coordinates(X), method, elapsed)
