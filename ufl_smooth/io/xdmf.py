"""XDMF input and output, and VTX (ADIOS2 .bp) output for ParaView, with the mesh's tags.

Tags go by the names of :class:`dolfinx.io.gmsh.MeshData` (``TAG_NAMES``):

- .xdmf in: the mesh (Grid ``mesh``) and, if the file has them, the MeshTags Grids
  ``cell_tags`` (cells) and ``facet_tags`` (facets), as ``XDMFFile.write_meshtags`` writes
  them; other Grids are ignored.
- .xdmf out: the mesh (Grid ``mesh``), then the tags as the Grids ``cell_tags`` and
  ``facet_tags``, read back by ``XDMFFile.read_meshtags(mesh, "cell_tags")`` etc.
- .bp out (VTX): the mesh and, with cell tags, a DG0 field ``cell_tags`` (NaN on untagged
  cells). VTX writes functions, not mesh tags: facet tags are not carried.
"""

import pathlib
import warnings
import xml.etree.ElementTree as ElementTree

import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.io.files import atomic_folder
from ufl_smooth.io.msh import MeshFileError, MshMesh, tag_names
from ufl_smooth.meshes import with_planar_geometry
from ufl_smooth.parallel import any_rank


def _grid_names(path: pathlib.Path, comm: MPI.Comm) -> list[str]:
    """The names of the Grids under /Xdmf/Domain (read on rank 0, the same on every rank)."""
    names = None
    if comm.rank == 0:
        try:
            domain = ElementTree.parse(path).getroot().find("Domain")
            names = [g.get("Name") for g in ([] if domain is None else domain.findall("Grid"))]
        except (ElementTree.ParseError, OSError):
            names = []  # XDMFFile reports an unreadable file
    return comm.bcast(names, root=0)


def read_xdmf(path: pathlib.Path, comm: MPI.Comm) -> MshMesh:
    """A 2D or 3D mesh from an XDMF file, ghosted by shared facets, and its tags.

    The Grids ``cell_tags`` and ``facet_tags`` become ``cell_tags`` and ``facet_tags``; the
    mesh has no gmsh node tags.
    """
    if not path.is_file():
        raise MeshFileError(f"{path}: no such file")
    names = _grid_names(path, comm)
    tags = {}
    try:
        with dolfinx.io.XDMFFile(comm, str(path), "r") as xdmf:
            mesh = xdmf.read_mesh(ghost_mode=dolfinx.mesh.GhostMode.shared_facet)
            mesh.topology.create_connectivity(mesh.topology.dim - 1, mesh.topology.dim)
            for dim, name in tag_names(mesh.topology.dim).items():
                if name in names:
                    tags[dim] = xdmf.read_meshtags(mesh, name)
    except Exception as error:
        message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise MeshFileError(f"{path}: not a readable XDMF mesh ({message})") from None
    tdim = mesh.topology.dim
    for dim, name in tag_names(tdim).items():
        if dim in tags and tags[dim].dim != dim:
            raise MeshFileError(f"{path}: the Grid '{name}' tags {tags[dim].dim}D entities, "
                                f"not {'cells' if dim == tdim else 'facets'}")
    if tdim == 3:
        return MshMesh(mesh, None, path, tags.get(3), tags.get(2))
    if mesh.geometry.dim == 3 and comm.allreduce(
        np.abs(mesh.geometry.x[:, 2]).max(initial=0.0), op=MPI.MAX
    ) > 0.0:
        raise MeshFileError(f"{path}: nodes are not in the plane z = 0; a 2D mesh is needed")
    if tdim != 2:
        raise MeshFileError(f"{path}: a {tdim}D mesh; ufl-smooth smooths 2D and 3D meshes")
    # XDMF stores z = 0 as a third coordinate; the smoother works on 2D geometry.
    planar = with_planar_geometry(mesh, mesh.geometry.x)
    tags = {dim: _tags_on(planar, t) for dim, t in tags.items()}
    return MshMesh(planar, None, path, tags.get(2), tags.get(1))


def _tags_on(mesh: dolfinx.mesh.Mesh, tags: dolfinx.mesh.MeshTags) -> dolfinx.mesh.MeshTags:
    """``tags`` (on ``mesh``'s topology) as tags of ``mesh``, named by ``tag_names``."""
    if tags.dim != mesh.topology.dim:
        mesh.topology.create_connectivity(tags.dim, mesh.topology.dim)
    carried = dolfinx.mesh.meshtags(mesh, tags.dim, tags.indices, tags.values)
    carried.name = tag_names(mesh.topology.dim)[tags.dim]
    return carried


def _same_topology(a: dolfinx.mesh.Mesh, b: dolfinx.mesh.Mesh, dims) -> bool:
    """Whether ``a`` and ``b`` have the same cells and entities of ``dims`` on every rank."""
    differ = False
    for dim in dims:
        for mesh in (a, b):
            mesh.topology.create_connectivity(dim, 0)
        ca, cb = a.topology.connectivity(dim, 0), b.topology.connectivity(dim, 0)
        differ = differ or not (np.array_equal(ca.offsets, cb.offsets)
                                and np.array_equal(ca.array, cb.array))
    return not any_rank(a.comm, differ)


def carried_tags(source: MshMesh, mesh: dolfinx.mesh.Mesh) -> dict[int, dolfinx.mesh.MeshTags]:
    """``source``'s tags as tags of ``mesh``, by dimension (collective).

    ``mesh`` must have ``source.mesh``'s topology (a smoothed mesh has); if it has not, a warning
    says the tags are left out.
    """
    tags = {t.dim: t for t in (source.cell_tags, source.facet_tags) if t is not None}
    if not tags:
        return {}
    if not _same_topology(source.mesh, mesh, sorted({mesh.topology.dim, *tags})):
        warnings.warn("the mesh written has not the input's topology: its tags are left out",
                      stacklevel=3)
        return {}
    return {dim: _tags_on(mesh, t) for dim, t in tags.items()}


def _cell_field(mesh: dolfinx.mesh.Mesh, tags: dolfinx.mesh.MeshTags) -> dolfinx.fem.Function:
    """The cell tags as a DG0 function named ``cell_tags`` (NaN on untagged cells)."""
    V = dolfinx.fem.functionspace(mesh, ("DG", 0))
    field = dolfinx.fem.Function(V, name="cell_tags")
    field.x.array[:] = np.nan
    owned = tags.indices < mesh.topology.index_map(mesh.topology.dim).size_local
    field.x.array[V.dofmap.list[tags.indices[owned], 0]] = tags.values[owned]
    field.x.scatter_forward()
    return field


def write_xdmf_or_vtx(mesh: dolfinx.mesh.Mesh, path: pathlib.Path,
                      tags: dict[int, dolfinx.mesh.MeshTags] | None = None) -> None:
    """Write ``mesh`` as .xdmf (+ .h5) or as a .bp VTX folder, atomically, with its tags.

    Args:
        mesh: The mesh.
        path: The file: .xdmf (an .h5 file beside it) or .bp (a folder).
        tags: Tags of ``mesh`` by dimension (:func:`carried_tags`): in .xdmf the Grids
            ``cell_tags`` and ``facet_tags``, in .bp the cell tags as a DG0 field ``cell_tags``.
    """
    tags = tags or {}
    targets = [path, path.with_suffix(".h5")] if path.suffix == ".xdmf" else [path]
    with atomic_folder(mesh.comm, targets) as folder:
        if path.suffix == ".xdmf":
            with dolfinx.io.XDMFFile(mesh.comm, str(folder / path.name), "w") as xdmf:
                xdmf.write_mesh(mesh)
                geometry = f"/Xdmf/Domain/Grid[@Name='{mesh.name}']/Geometry"
                for dim in sorted(tags, reverse=True):
                    tags[dim].name = tag_names(mesh.topology.dim)[dim]
                    xdmf.write_meshtags(tags[dim], mesh.geometry, geometry_xpath=geometry)
        elif mesh.topology.dim in tags:
            with dolfinx.io.VTXWriter(mesh.comm, str(folder / path.name),
                                      _cell_field(mesh, tags[mesh.topology.dim]),
                                      engine="BP4") as vtx:
                vtx.write(0.0)
        else:
            with dolfinx.io.VTXWriter(mesh.comm, str(folder / path.name), mesh,
                                      engine="BP4") as vtx:
                vtx.write(0.0)
