"""Mesh files in and out: gmsh .msh (:mod:`.msh`), XDMF and VTX (:mod:`.xdmf`), by suffix.

Every writer is collective and atomic (:mod:`.files`): a file appears whole or not at all, and
an error on the rank that writes is raised on every rank.
"""

import os
import pathlib

import dolfinx
from mpi4py import MPI

from ufl_smooth.io.files import atomic_folder, atomic_path, on_rank_zero
from ufl_smooth.io.msh import (
    GMSH_CELLS,
    MeshFileError,
    MshMesh,
    gather_coordinates,
    gmsh_session,
    model_arrays,
    read_msh,
    write_msh,
    write_new_msh,
)
from ufl_smooth.io.xdmf import read_xdmf, write_xdmf_or_vtx

SUFFIXES = (".msh", ".xdmf", ".bp")

__all__ = [
    "GMSH_CELLS", "SUFFIXES", "MeshFileError", "MshMesh", "atomic_folder", "atomic_path",
    "gather_coordinates", "gmsh_session", "model_arrays", "on_rank_zero", "read_mesh",
    "read_msh", "write_mesh", "write_msh", "write_new_msh",
]


def read_mesh(path: str | os.PathLike, comm: MPI.Comm = MPI.COMM_WORLD) -> MshMesh:
    """Read a .msh or .xdmf mesh (the suffix decides); XDMF meshes have no gmsh node tags."""
    path = pathlib.Path(path)
    if path.suffix == ".msh":
        return read_msh(path, comm)
    if path.suffix != ".xdmf":
        raise MeshFileError(f"{path}: unknown mesh format (use .msh or .xdmf)")
    return read_xdmf(path, comm)


def write_mesh(source: MshMesh, mesh: dolfinx.mesh.Mesh, path: str | os.PathLike) -> None:
    """Write the smoothed mesh in the format of ``path``'s suffix, atomically.

    .msh keeps the input file's structure when the input was .msh; .xdmf writes the mesh
    (an .xdmf and an .h5 file); .bp writes a VTX folder for ParaView.
    """
    path = pathlib.Path(path)
    if path.suffix not in SUFFIXES:
        raise ValueError(f"{path}: unknown output format (use {', '.join(SUFFIXES)})")
    if path.suffix != ".msh":
        write_xdmf_or_vtx(mesh, path)
    elif source.node_tags is not None or source.path.suffix == ".msh":
        write_msh(source, mesh, path)
    else:
        write_new_msh(mesh, path)
