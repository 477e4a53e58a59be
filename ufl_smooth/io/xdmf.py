"""XDMF input and output, and VTX (ADIOS2 .bp) output for ParaView."""

import pathlib

import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.io.files import atomic_folder
from ufl_smooth.io.msh import MeshFileError, MshMesh
from ufl_smooth.meshes import with_planar_geometry


def read_xdmf(path: pathlib.Path, comm: MPI.Comm) -> MshMesh:
    """A 2D mesh from an XDMF file, ghosted by shared facets (no gmsh node tags)."""
    if not path.is_file():
        raise MeshFileError(f"{path}: no such file")
    try:
        with dolfinx.io.XDMFFile(comm, str(path), "r") as xdmf:
            mesh = xdmf.read_mesh(ghost_mode=dolfinx.mesh.GhostMode.shared_facet)
    except Exception as error:
        message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise MeshFileError(f"{path}: not a readable XDMF mesh ({message})") from None
    if mesh.geometry.dim == 3 and comm.allreduce(
        np.abs(mesh.geometry.x[:, 2]).max(initial=0.0), op=MPI.MAX
    ) > 0.0:
        raise MeshFileError(f"{path}: nodes are not in the plane z = 0; a 2D mesh is needed")
    if mesh.topology.dim != 2:
        raise MeshFileError(f"{path}: a {mesh.topology.dim}D mesh; ufl-smooth smooths 2D meshes")
    # XDMF stores z = 0 as a third coordinate; the smoother works on 2D geometry.
    return MshMesh(with_planar_geometry(mesh, mesh.geometry.x), None, path)


def write_xdmf_or_vtx(mesh: dolfinx.mesh.Mesh, path: pathlib.Path) -> None:
    """Write ``mesh`` as .xdmf (+ .h5) or as a .bp VTX folder, atomically."""
    targets = [path, path.with_suffix(".h5")] if path.suffix == ".xdmf" else [path]
    with atomic_folder(mesh.comm, targets) as folder:
        if path.suffix == ".xdmf":
            with dolfinx.io.XDMFFile(mesh.comm, str(folder / path.name), "w") as xdmf:
                xdmf.write_mesh(mesh)
        else:
            with dolfinx.io.VTXWriter(mesh.comm, str(folder / path.name), mesh,
                                      engine="BP4") as vtx:
                vtx.write(0.0)
