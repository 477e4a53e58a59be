"""gmsh .msh input and output that keep nodes, cells, node numbering and physical groups.

The file is read with the gmsh API on rank 0: every 2D cell, whatever its physical groups, or
every 3D cell if the file has any (tetrahedra of 4 or 10 nodes, hexahedra of 8 or 27 nodes).
The physical groups become dolfinx tags as :func:`dolfinx.io.gmsh.model_to_mesh` makes them:
``cell_tags`` (groups of the cells' dimension: 2D, or 3D in a 3D file) and ``facet_tags``
(groups of one dimension less: 1D, or 2D in a 3D file), distributed to the ranks that own
the entities. A cell in no group of its dimension has no tag; an element in several groups
of its dimension keeps the lowest tag; facet elements that are not facets of the cells
(or of another shape), and groups of lower dimensions, are left out.
Writing reopens the input, moves its nodes and saves it, so everything but the coordinates is
the input's own; the file is written to a temporary name and renamed (never half-written).
"""

import contextlib
import dataclasses
import os
import pathlib

import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.io.files import atomic_path, on_rank_zero
from ufl_smooth.meshes import create_mesh

# gmsh element type -> (dolfinx cell, degree)
GMSH_CELLS = {2: ("triangle", 1), 3: ("quadrilateral", 1), 9: ("triangle", 2),
              10: ("quadrilateral", 2), 4: ("tetrahedron", 1), 11: ("tetrahedron", 2),
              5: ("hexahedron", 1), 12: ("hexahedron", 2)}


# The tags' names in MshMesh and in the files written (dolfinx.io.gmsh.MeshData's names), by
# the dimension of the entities they tag: TAG_NAMES for 2D meshes, tag_names(tdim) for any.
TAG_NAMES = {2: "cell_tags", 1: "facet_tags"}
# Vertices of a facet of each cell
FACET_VERTICES = {"triangle": 2, "quadrilateral": 2, "tetrahedron": 3, "hexahedron": 4}


def tag_names(tdim: int) -> dict[int, str]:
    """``{tdim: "cell_tags", tdim - 1: "facet_tags"}``: the tags' names by entity dimension."""
    return {tdim: "cell_tags", tdim - 1: "facet_tags"}


class MeshFileError(ValueError):
    """A mesh file that cannot be read as a 2D or 3D mesh of one supported cell type."""


class MixedCellsError(MeshFileError):
    """Both triangles and quadrilaterals: read by :mod:`ufl_smooth.io.mixed_msh` instead."""


@dataclasses.dataclass
class MshMesh:
    """A mesh read from a file, the gmsh node tag of each input node (rank 0) and its tags.

    Attributes:
        mesh: The mesh.
        node_tags: The gmsh node tag of each row of the array the mesh was made from, on rank 0
            (``None`` elsewhere and for XDMF input).
        path: The file read.
        cell_tags: The cells' tags (``None``: the file has none), named ``cell_tags``.
        facet_tags: The facets' tags (``None``: the file has none), named ``facet_tags``.
        physical_groups: The named physical groups of a .msh file, ``{name: (dim, tag)}``.
    """

    mesh: dolfinx.mesh.Mesh
    node_tags: np.ndarray | None
    path: pathlib.Path
    cell_tags: dolfinx.mesh.MeshTags | None = None
    facet_tags: dolfinx.mesh.MeshTags | None = None
    physical_groups: dict = dataclasses.field(default_factory=dict)


@contextlib.contextmanager
def gmsh_session():
    """Gmsh initialised quietly for the duration of the block."""
    import gmsh

    gmsh.initialize(interruptible=False)
    gmsh.option.setNumber("General.Terminal", 0)
    try:
        yield gmsh
    finally:
        gmsh.finalize()


def open_msh(gmsh, path: pathlib.Path) -> None:
    """Open ``path`` in the gmsh session; MeshFileError (one line) if gmsh cannot read it."""
    try:
        gmsh.open(str(path))
    except Exception as error:
        raise MeshFileError(f"{path}: not a readable gmsh mesh ({error})") from None


def _read_rank0(path: pathlib.Path) -> tuple:
    """(arrays and physical groups, None), or (None, mixed_rank0's) for triangles and quads.

    The arrays are the nodes, cells (dolfinx order), cell name and degree; a file of both
    triangles and quadrilaterals is read by :func:`~ufl_smooth.io.mixed_msh.mixed_rank0` in
    the same gmsh session (the file is opened once either way).
    """
    with gmsh_session() as gmsh:
        open_msh(gmsh, path)
        try:
            arrays = model_arrays(gmsh, path)
        except MixedCellsError:
            from ufl_smooth.io.mixed_msh import mixed_rank0

            return None, mixed_rank0(gmsh, path)
        cell = arrays[3]
        tdim = 3 if cell in ("tetrahedron", "hexahedron") else 2
        return (arrays, model_groups(gmsh, arrays[0], tdim, FACET_VERTICES[cell])), None


def model_groups(gmsh, node_tags: np.ndarray, tdim: int = 2, facet_vertices: int = 2
                 ) -> tuple[np.ndarray | None, tuple | None, dict]:
    """The physical groups of the current model on the mesh :func:`model_arrays` makes.

    Args:
        gmsh: The gmsh module, with the model current.
        node_tags: The sorted gmsh node tags of the mesh's nodes (:func:`model_arrays`' first).
        tdim: The cells' dimension (2 or 3).
        facet_vertices: The vertices of a facet of the cells (2, or 3 for tetrahedra, 4 for
            hexahedra): facet elements of another shape are left out.

    Returns:
        ``(cells, facets, groups)``: the physical tag of each cell from the groups of dimension
        ``tdim`` (-1: none; gmsh's physical tags are positive), or None without such groups;
        ``(vertices, values)``, the facets of the groups of dimension ``tdim - 1`` as rows of
        the mesh's node array (their vertices) and their tags, or None without such groups;
        the named physical groups ``{name: (dim, tag)}``. An element in several groups of its
        dimension has the lowest tag.
    """
    import dolfinx.io.gmsh

    physical = sorted(gmsh.model.getPhysicalGroups(), key=lambda group: group[1])
    fdim = tdim - 1
    groups, found = {}, {fdim: [], tdim: []}
    for dim, tag in physical:
        name = gmsh.model.getPhysicalName(dim, tag)
        if name:
            groups[name] = dolfinx.io.gmsh.PhysicalGroup(int(dim), int(tag))
        for entity in gmsh.model.getEntitiesForPhysicalGroup(dim, tag) if dim in found else []:
            types, elements, nodes = gmsh.model.mesh.getElements(dim, int(entity))
            for gmsh_type, ids, enodes in zip(types, elements, nodes, strict=True):
                properties = gmsh.model.mesh.getElementProperties(gmsh_type)
                count, vertices = properties[3], properties[5]
                if dim == fdim and vertices != facet_vertices:
                    continue  # not the shape of the cells' facets
                width = vertices if dim == fdim else 1  # cells: their ids alone are used
                found[dim].append((ids, enodes.reshape(-1, count)[:, :width], tag))
    ids, values, nodes = {}, {}, {}
    for dim, pieces in found.items():
        ids[dim], first = np.unique(  # groups in tag order: the first, lowest, tag wins
            np.concatenate([p[0] for p in pieces] or [np.empty(0, dtype=np.uint64)]),
            return_index=True)
        values[dim] = np.concatenate([np.full(len(p[0]), p[2], dtype=np.int32) for p in pieces]
                                     or [np.empty(0, dtype=np.int32)])[first]
        width = facet_vertices if dim == fdim else 1
        nodes[dim] = np.concatenate([p[1] for p in pieces]
                                    or [np.empty((0, width), dtype=np.uint64)])[first]
    cells = None
    if any(d == tdim for d, _ in physical):
        _, (all_ids, *_), _ = gmsh.model.mesh.getElements(dim=tdim)  # model_arrays' order
        order = np.argsort(all_ids)
        where = np.minimum(np.searchsorted(all_ids, ids[tdim], sorter=order), len(order) - 1)
        ours = all_ids[order[where]] == ids[tdim]
        cells = np.full(len(all_ids), -1, dtype=np.int32)
        cells[order[where[ours]]] = values[tdim][ours]
    facets = None
    if any(d == fdim for d, _ in physical):
        rows = np.minimum(np.searchsorted(node_tags, nodes[fdim]), len(node_tags) - 1)
        known = np.all(node_tags[rows] == nodes[fdim], axis=1)  # not an element off the cells
        facets = (rows[known].astype(np.int64), values[fdim][known])
    return cells, facets, groups


def model_arrays(gmsh, path: str | os.PathLike = "gmsh model"):
    """Node tags, nodes, cells (dolfinx order), cell name and degree of the current model.

    The cells are the model's 3D elements if it has any, else its 2D elements.
    """
    import dolfinx.io.gmsh  # noqa: F401

    tags, coords, _ = gmsh.model.mesh.getNodes()
    dim = 3 if len(gmsh.model.mesh.getElements(dim=3)[0]) > 0 else 2
    types, _, nodes = gmsh.model.mesh.getElements(dim=dim)
    if len(types) == 0:
        raise MeshFileError(f"{path}: no 2D or 3D cells (a 1D mesh or an empty file?); "
                            "ufl-smooth smooths 2D and 3D meshes")
    if len(types) > 1:
        raise MixedCellsError(f"{path}: mixed cell types {list(types)} (read_msh reads them as "
                              "a MixedMesh)")
    gmsh_type, nodes = int(types[0]), nodes[0]
    if gmsh_type not in GMSH_CELLS:
        name = gmsh.model.mesh.getElementProperties(gmsh_type)[0]
        raise MeshFileError(f"{path}: unsupported cell type '{name}' (gmsh type {gmsh_type})")
    cell, degree = GMSH_CELLS[gmsh_type]
    nodes_per_cell = gmsh.model.mesh.getElementProperties(gmsh_type)[3]
    coords = coords.reshape(-1, 3)
    if not np.all(np.isfinite(coords)):
        raise MeshFileError(f"{path}: node coordinates contain NaN or infinity")
    if dim == 2 and np.ptp(coords[:, 2]) > 0.0:
        raise MeshFileError(f"{path}: nodes are not in a plane z = const; a 2D mesh is needed")
    order = np.argsort(tags)
    tags = tags[order]
    nodes = nodes.reshape(-1, nodes_per_cell)
    index = np.searchsorted(tags, nodes)
    if np.any(index >= len(tags)) or np.any(tags[np.minimum(index, len(tags) - 1)] != nodes):
        raise MeshFileError(f"{path}: cells refer to missing nodes")
    perm = dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.to_type(cell), nodes_per_cell)
    # Nodes of no cell (a circle's centre, say) are left out: dolfinx would drop them.
    used, index = np.unique(index, return_inverse=True)
    index = index.reshape(-1, nodes_per_cell)
    return tags[used], coords[order][used, :dim], index[:, perm], cell, degree


def read_msh(path: str | os.PathLike, comm: MPI.Comm = MPI.COMM_WORLD) -> MshMesh:
    """Read every 2D cell (or every 3D cell) of a gmsh .msh file into a ghosted dolfinx mesh.

    A file with both triangles and quadrilaterals gives a
    :class:`~ufl_smooth.io.mixed_msh.MixedMshMesh` (its ``mesh`` is a ``MixedMesh``).
    """
    path = pathlib.Path(path)
    data, mixed, error = None, None, None
    if comm.rank == 0:
        try:
            if not path.is_file():
                raise MeshFileError(f"{path}: no such file")
            if path.stat().st_size == 0:
                raise MeshFileError(f"{path}: the file is empty")
            data, mixed = _read_rank0(path)
        except MeshFileError as exc:
            error = str(exc)
        except Exception as exc:  # keep the other ranks from waiting on a crashed reader
            error = f"{path}: cannot read the mesh ({type(exc).__name__}: {exc})"
    error, is_mixed = comm.bcast((error, mixed is not None), root=0)
    if error:
        raise MeshFileError(error)
    if is_mixed:
        from ufl_smooth.io.mixed_msh import mixed_msh_mesh

        return mixed_msh_mesh(path, comm, mixed)
    arrays, (cell_values, facets, groups) = data if comm.rank == 0 else (None, (None,) * 3)
    cell, degree, groups, has_cells, has_facets = comm.bcast(
        None if data is None else (*arrays[3:], groups, cell_values is not None,
                                   facets is not None), root=0
    )
    if comm.rank == 0:
        tags, x, cells = arrays[:3]
    else:
        tags, x, cells = None, np.empty((0, 2)), np.empty((0, 0), dtype=np.int64)
        facets = (np.empty((0, FACET_VERTICES[cell]), dtype=np.int64),
                  np.empty(0, dtype=np.int32))
    mesh = create_mesh(comm, cells, x, cell, degree)
    cell_tags = _scatter_cell_tags(mesh, cell_values) if has_cells else None
    facet_tags = _distribute_facet_tags(mesh, *facets) if has_facets else None
    return MshMesh(mesh, tags, path, cell_tags, facet_tags, groups)


def _scatter_cell_tags(mesh: dolfinx.mesh.Mesh, values: np.ndarray | None) -> dolfinx.mesh.MeshTags:
    """Tags of the local cells (ghosts too) from rank 0's value per input cell (-1: none)."""
    index = mesh.topology.original_cell_index
    pieces = mesh.comm.gather(index, root=0)
    local = mesh.comm.scatter(None if values is None else [values[i] for i in pieces], root=0)
    cells = np.flatnonzero(local != -1).astype(np.int32)
    tdim = mesh.topology.dim
    tags = dolfinx.mesh.meshtags(mesh, tdim, cells, local[cells])
    tags.name = tag_names(tdim)[tdim]
    return tags


def _distribute_facet_tags(mesh: dolfinx.mesh.Mesh, vertices: np.ndarray,
                           values: np.ndarray) -> dolfinx.mesh.MeshTags:
    """Tags of facets given by their vertices (rows of the mesh's input nodes), on their owners."""
    import dolfinx.graph
    import dolfinx.io

    fdim = mesh.topology.dim - 1
    mesh.topology.create_connectivity(fdim, fdim + 1)
    local, local_values = dolfinx.io.distribute_entity_data(mesh, fdim, vertices, values)
    tags = dolfinx.mesh.meshtags_from_entities(
        mesh, fdim, dolfinx.graph.adjacencylist(local), local_values.astype(np.int32, copy=False)
    )
    tags.name = tag_names(fdim + 1)[fdim]
    return tags


def gather_coordinates(mesh: dolfinx.mesh.Mesh, num_nodes: int | None = None) -> np.ndarray | None:
    """The node positions on rank 0, in input order (rows of the array the mesh was made from)."""
    geometry = mesh.geometry
    owned = geometry.index_map().size_local
    local = (geometry.input_global_indices[:owned], geometry.x[:owned, : geometry.dim])
    pieces = mesh.comm.gather(local, root=0)
    if mesh.comm.rank != 0:
        return None
    size = num_nodes or sum(len(i) for i, _ in pieces)
    x = np.full((size, geometry.dim), np.nan)
    for indices, values in pieces:
        x[indices] = values
    return x


def _msh_format(path: pathlib.Path) -> tuple[float, bool]:
    """(version, binary) from a .msh file's $MeshFormat header."""
    with open(path, "rb") as f:
        lines = f.read(256).split(b"\n")
    fields = lines[1].split() if len(lines) > 1 and lines[0].strip() == b"$MeshFormat" else []
    if len(fields) >= 2:
        return float(fields[0]), fields[1] == b"1"
    return 4.1, False


def write_msh(source: MshMesh, mesh: dolfinx.mesh.Mesh, path: str | os.PathLike) -> None:
    """Write ``mesh`` (same topology as ``source.mesh``) as the input file with moved nodes."""
    x = gather_coordinates(mesh, None if source.node_tags is None else len(source.node_tags))
    write_positions(source, x, mesh.comm, path)


def write_positions(source: MshMesh, x: np.ndarray | None, comm: MPI.Comm,
                    path: str | os.PathLike) -> None:
    """Write the input file ``source.path`` with its nodes at ``x`` (rank 0; NaN: unmoved)."""

    def write() -> None:
        version, binary = _msh_format(source.path)
        with atomic_path(pathlib.Path(path)) as tmp, gmsh_session() as gmsh:
            gmsh.open(str(source.path))
            for tag, point in zip(source.node_tags, x, strict=True):
                if not np.isnan(point[0]):
                    gmsh.model.mesh.setNode(int(tag), [*point, 0.0][:3], [])
            gmsh.option.setNumber("Mesh.MshFileVersion", version)
            gmsh.option.setNumber("Mesh.Binary", int(binary))
            gmsh.option.setNumber("Mesh.SaveAll", 1)
            gmsh.write(str(tmp))

    on_rank_zero(comm, write)


def _gathered_entities(mesh: dolfinx.mesh.Mesh, dim: int, tags, default: int | None = None):
    """(input node indices, tag values) of owned entities of ``dim``, gathered on rank 0.

    With ``default``, every owned entity, the untagged ones with that value; without, the
    tagged ones only.
    """
    size = mesh.topology.index_map(dim).size_local
    owned = np.flatnonzero(tags.indices < size) if tags is not None else np.empty(0, int)
    if default is None:
        entities, values = tags.indices[owned], tags.values[owned]
    else:
        entities, values = np.arange(size, dtype=np.int32), np.full(size, default, np.int32)
        if tags is not None:
            values[tags.indices[owned]] = tags.values[owned]
    nodes = dolfinx.mesh.entities_to_geometry(mesh, dim, entities)
    pieces = mesh.comm.gather((mesh.geometry.input_global_indices[nodes], values), root=0)
    if mesh.comm.rank != 0:
        return None, None
    return (np.concatenate([n for n, _ in pieces]).reshape(-1, nodes.shape[1]),
            np.concatenate([v for _, v in pieces]))


def write_new_msh(mesh: dolfinx.mesh.Mesh, path: str | os.PathLike, physical: int = 1,
                  cell_tags=None, facet_tags=None) -> None:
    """Write a dolfinx mesh as a new .msh file.

    Without tags: one discrete surface (volume, in 3D) in the physical group ``physical``.
    With ``cell_tags`` (and ``facet_tags``), one discrete surface or volume (curve or surface)
    per tag value, each its physical group of that value; untagged cells go into the group
    ``physical``.
    """
    import dolfinx.io.gmsh

    x = gather_coordinates(mesh)
    tdim = mesh.topology.dim
    cells, cell_values = _gathered_entities(mesh, tdim, cell_tags, default=physical)
    facets = (None, None)
    if facet_tags is not None:
        mesh.topology.create_connectivity(tdim - 1, tdim)
        facets = _gathered_entities(mesh, tdim - 1, facet_tags)

    def write() -> None:
        cell, degree = mesh.basix_cell().name, mesh.geometry.cmaps[0].degree
        gmsh_type = {v: k for k, v in GMSH_CELLS.items()}[(cell, degree)]
        perm = dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.to_type(cell), cells.shape[1])
        inverse = np.argsort(perm)
        groups = {int(v): cells[cell_values == v] for v in np.unique(cell_values)}
        with atomic_path(pathlib.Path(path)) as tmp, gmsh_session() as gmsh:
            gmsh.model.add("ufl-smooth")
            node_tags = np.arange(1, len(x) + 1)
            next_element = 1
            for value, group in groups.items():
                surface = gmsh.model.addDiscreteEntity(tdim)
                if next_element == 1:  # every node on the first entity; elements anywhere
                    gmsh.model.mesh.addNodes(tdim, surface, node_tags,
                                             np.column_stack([x, 0 * x[:, 0]])[:, :3].ravel())
                elements = np.arange(next_element, next_element + len(group))
                next_element += len(group)
                gmsh.model.mesh.addElementsByType(surface, gmsh_type, elements,
                                                  (group[:, inverse] + 1).ravel())
                gmsh.model.addPhysicalGroup(tdim, [surface], int(value))
            if facets[0] is not None:
                facet_type, facet_order = _gmsh_facet_type(cell, degree, facets[0].shape[1])
                for value in np.unique(facets[1]):
                    entity = gmsh.model.addDiscreteEntity(tdim - 1)
                    group = facets[0][facets[1] == value]
                    elements = np.arange(next_element, next_element + len(group))
                    next_element += len(group)
                    gmsh.model.mesh.addElementsByType(entity, facet_type, elements,
                                                      (group[:, facet_order] + 1).ravel())
                    gmsh.model.addPhysicalGroup(tdim - 1, [entity], int(value))
            gmsh.write(str(tmp))

    on_rank_zero(mesh.comm, write)




def _gmsh_facet_type(cell: str, degree: int, nodes: int) -> tuple[int, np.ndarray]:
    """The gmsh element type of ``cell``'s facets and the order of dolfinx's facet nodes in it.

    Lines of 2 and 3 nodes have the vertices first in both numberings; triangles and
    quadrilaterals (3D cells' facets) are permuted as :func:`dolfinx.io.gmsh.cell_perm_array`.
    """
    import dolfinx.io.gmsh

    if cell in ("triangle", "quadrilateral"):
        return (1 if degree == 1 else 8), np.arange(nodes)
    facet = "triangle" if cell == "tetrahedron" else "quadrilateral"
    gmsh_type = {v: k for k, v in GMSH_CELLS.items()}[(facet, degree)]
    perm = dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.to_type(facet), nodes)
    return gmsh_type, np.argsort(perm)
