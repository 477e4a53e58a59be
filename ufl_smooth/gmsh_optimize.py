"""gmsh's own mesh optimisers on our meshes, for comparison (Table 2 of the paper demo).

gmsh optimises only meshes that live on a parametrised surface, and moves a node only if it
is classified on the surface's interior. So the mesh is rebuilt as a plane surface bounded by
one line per boundary edge: the boundary nodes become geometry points and stay fixed, the
interior nodes get their parametric coordinates on the plane. gmsh renumbers nodes when it
optimises, so the result is read back through the cells, which keep their order.
"""

import dataclasses
import time

import dolfinx
import dolfinx.io.gmsh
import numpy as np

from ufl_smooth.coordinates import coordinate_function, mesh_with_coordinates
from ufl_smooth.io import GMSH_CELLS, gather_coordinates, gmsh_session
from ufl_smooth.reference import corner_cycle

METHODS = ("Laplace2D", "Relocate2D", "UntangleMeshGeometry")


@dataclasses.dataclass
class GmshOptimizeResult:
    """The optimised mesh and gmsh's own time for the optimisation."""

    mesh: dolfinx.mesh.Mesh
    method: str
    optimize_time_s: float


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
