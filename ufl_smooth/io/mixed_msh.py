"""gmsh .msh files with both triangles and quadrilaterals, in and out.

Read: every 2D cell, one dolfinx mesh per cell type (:class:`~ufl_smooth.mixed.MixedMesh`),
both made from the file's nodes (sorted by gmsh tag; nodes of no cell left out). Written: the
input file itself with its nodes moved (:func:`~ufl_smooth.io.msh.write_positions`), so its
nodes, elements, numbering, physical groups and .msh version are the input's. Cell and facet
tags are not made into dolfinx MeshTags for mixed meshes (the .msh output keeps the groups);
the 1D groups are kept as :class:`~ufl_smooth.mixed.EdgeTags` (``facet_tags``), for sliding.
"""

import dataclasses
import os
import pathlib

import numpy as np
from mpi4py import MPI

from ufl_smooth.io.msh import GMSH_CELLS, MeshFileError, model_groups, write_positions
from ufl_smooth.mixed import EdgeTags, MixedMesh, create_mixed_mesh


@dataclasses.dataclass
class MixedMshMesh:
    """A mixed mesh read from a .msh file (``MshMesh``'s fields that apply).

    Attributes:
        mesh: the mixed mesh.
        node_tags: the gmsh tag of each node of the common numbering (rank 0; else None).
        path: the file read.
        physical_groups: the named physical groups ``{name: (dim, tag)}``.
        facet_tags: the 1D physical groups' edges (every rank), or None without such groups.
    """

    mesh: MixedMesh
    node_tags: np.ndarray | None
    path: pathlib.Path
    physical_groups: dict = dataclasses.field(default_factory=dict)
    cell_tags: None = None
    facet_tags: EdgeTags | None = None


def mixed_model_arrays(gmsh, path: str | os.PathLike = "gmsh model"):
    """(node tags, nodes, {cell name: cells in gmsh numbering}, degree) of the current model."""
    tags, coords, _ = gmsh.model.mesh.getNodes()
    types, _, nodes = gmsh.model.mesh.getElements(dim=2)
    if len(gmsh.model.mesh.getElements(dim=3)[0]) > 0:
        raise MeshFileError(f"{path}: mixed 3D cell types; ufl-smooth smooths 3D meshes of one "
                             "cell type (tetrahedra or hexahedra)")
    coords = coords.reshape(-1, 3)
    if not np.all(np.isfinite(coords)):
        raise MeshFileError(f"{path}: node coordinates contain NaN or infinity")
    if np.ptp(coords[:, 2]) > 0.0:
        raise MeshFileError(f"{path}: nodes are not in a plane z = const; a 2D mesh is needed")
    order = np.argsort(tags)
    tags = tags[order]
    cells, degrees = {}, set()
    for gmsh_type, block in zip(types, nodes, strict=True):
        if int(gmsh_type) not in GMSH_CELLS:
            name = gmsh.model.mesh.getElementProperties(int(gmsh_type))[0]
            raise MeshFileError(f"{path}: unsupported cell type '{name}' (gmsh type "
                                f"{int(gmsh_type)})")
        name, degree = GMSH_CELLS[int(gmsh_type)]
        degrees.add(degree)
        count = gmsh.model.mesh.getElementProperties(int(gmsh_type))[3]
        block = block.reshape(-1, count)
        index = np.searchsorted(tags, block)
        if np.any(index >= len(tags)) or np.any(tags[np.minimum(index, len(tags) - 1)] != block):
            raise MeshFileError(f"{path}: cells refer to missing nodes")
        cells[name] = index
    if len(degrees) > 1:
        raise MeshFileError(f"{path}: cells of degrees {sorted(degrees)} in one mesh are not "
                            "supported")
    used = np.unique(np.concatenate([c.ravel() for c in cells.values()]))
    renumber = np.full(len(tags), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    cells = {name: renumber[c] for name, c in cells.items()}
    return tags[used], coords[order][used, :2], cells, degrees.pop()


def mixed_rank0(gmsh, path: pathlib.Path) -> tuple:
    """The arrays (:func:`mixed_model_arrays`), groups and 1D groups' edges of gmsh's model."""
    data = mixed_model_arrays(gmsh, path)
    _, edges, groups = model_groups(gmsh, data[0])
    return data, groups, edges


def mixed_msh_mesh(path: pathlib.Path, comm: MPI.Comm, rank0: tuple | None) -> MixedMshMesh:
    """The mixed mesh of what rank 0 read (:func:`mixed_rank0`; ``None`` on other ranks).

    :func:`ufl_smooth.io.read_msh` reads every .msh file and calls this for a mixed one.
    """
    data, groups, edges = rank0 if comm.rank == 0 else (None, None, None)
    tags, x, cells, degree = data if comm.rank == 0 else (None, None, None, None)
    degree, groups, edges = comm.bcast((degree, groups, edges), root=0)
    try:
        mesh = create_mixed_mesh(comm, x, cells, degree)
    except ValueError as exc:
        raise MeshFileError(f"{path}: {exc}") from None
    return MixedMshMesh(mesh, tags, path, groups,
                        facet_tags=None if edges is None else EdgeTags(*edges))


def gather_mixed_coordinates(mesh: MixedMesh) -> np.ndarray | None:
    """The node positions on rank 0 in the common numbering (from every part's owned nodes)."""
    pieces = []
    for part in mesh.parts:
        geometry = part.geometry
        owned = geometry.index_map().size_local
        pieces.append((geometry.input_global_indices[:owned], geometry.x[:owned, :2]))
    gathered = mesh.comm.gather(pieces, root=0)
    if mesh.comm.rank != 0:
        return None
    x = np.full((mesh.num_nodes, 2), np.nan)
    for rank in gathered:
        for indices, values in rank:
            x[indices] = values
    return x


def write_mixed_msh(source: MixedMshMesh, mesh: MixedMesh, path: str | os.PathLike) -> None:
    """Write ``mesh`` (``source.mesh``'s topology) as the input file with moved nodes."""
    path = pathlib.Path(path)
    if path.suffix != ".msh":
        raise ValueError(f"{path}: mixed meshes are written as .msh only")
    write_positions(source, gather_mixed_coordinates(mesh), mesh.comm, path)
