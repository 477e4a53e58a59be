"""Mesh files in and out: gmsh .msh (:mod:`.msh`), XDMF and VTX (:mod:`.xdmf`), by suffix.

Every writer is collective and atomic (:mod:`.files`): a file appears whole or not at all, and
an error on the rank that writes is raised on every rank.

Tags (:class:`MshMesh`'s ``cell_tags`` and ``facet_tags``, named so in every file):

- .msh in: from the physical groups of the cells' dimension (cells) and of one less (facets),
  as ``model_to_mesh`` makes them (2D and 1D groups of a 2D mesh, 3D and 2D of a 3D one);
  .msh out from .msh in: the input's physical groups themselves (the file is the input's).
- .xdmf in and out: the MeshTags Grids ``cell_tags`` and ``facet_tags`` beside the Grid
  ``mesh``, read by ``XDMFFile.read_meshtags``.
- .bp out: the cell tags as a DG0 field ``cell_tags`` (NaN where untagged); no facet tags.
- .msh out from .xdmf in: a new file with one physical group (tags are not carried).
"""

import os
import pathlib

import dolfinx
from mpi4py import MPI

from ufl_smooth.io.files import atomic_folder, atomic_path, on_rank_zero
from ufl_smooth.io.msh import (
    GMSH_CELLS,
    TAG_NAMES,
    MeshFileError,
    MshMesh,
    gather_coordinates,
    gmsh_session,
    model_arrays,
    read_msh,
    tag_names,
    write_msh,
    write_new_msh,
)
from ufl_smooth.io.xdmf import carried_tags, read_xdmf, write_xdmf_or_vtx

SUFFIXES = (".msh", ".xdmf", ".bp")

__all__ = [
    "GMSH_CELLS", "SUFFIXES", "TAG_NAMES", "MeshFileError", "MshMesh", "atomic_folder",
    "atomic_path", "carried_tags", "gather_coordinates", "gmsh_session", "model_arrays",
    "on_rank_zero", "read_mesh", "read_msh", "tag_names", "write_mesh", "write_msh",
    "write_new_msh",
]


def read_mesh(path: str | os.PathLike, comm: MPI.Comm = MPI.COMM_WORLD) -> MshMesh:
    """Read a .msh or .xdmf mesh (the suffix decides), with its cell and facet tags.

    XDMF meshes have no gmsh node tags (``node_tags`` is None) and no physical group names.
    """
    path = pathlib.Path(path)
    if path.suffix == ".msh":
        return read_msh(path, comm)
    if path.suffix != ".xdmf":
        raise MeshFileError(f"{path}: unknown mesh format (use .msh or .xdmf)")
    return read_xdmf(path, comm)


def write_mesh(source: MshMesh, mesh: dolfinx.mesh.Mesh, path: str | os.PathLike) -> None:
    """Write the smoothed mesh in the format of ``path``'s suffix, atomically.

    .msh keeps the input file's structure (and its physical groups) when the input was .msh;
    .xdmf writes the mesh and ``source``'s cell and facet tags (an .xdmf and an .h5 file); .bp
    writes a VTX folder for ParaView with the cell tags as a field. ``mesh`` has
    ``source.mesh``'s topology (a smoothed mesh has); if not, its tags are left out (a warning).
    """
    path = pathlib.Path(path)
    if path.suffix not in SUFFIXES:
        raise ValueError(f"{path}: unknown output format (use {', '.join(SUFFIXES)})")
    if hasattr(source.mesh, "parts"):  # a mixed triangle/quadrilateral mesh: .msh only
        from ufl_smooth.io.mixed_msh import write_mixed_msh

        write_mixed_msh(source, mesh, path)
    elif path.suffix != ".msh":
        write_xdmf_or_vtx(mesh, path, carried_tags(source, mesh))
    elif source.node_tags is not None or source.path.suffix == ".msh":
        write_msh(source, mesh, path)
    else:
        tags = carried_tags(source, mesh)
        tdim = mesh.topology.dim
        write_new_msh(mesh, path, cell_tags=tags.get(tdim), facet_tags=tags.get(tdim - 1))
