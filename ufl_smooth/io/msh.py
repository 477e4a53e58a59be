"""gmsh .msh input and output that keep nodes, cells, node numbering and physical groups.

The file is read with the gmsh API on rank 0: every 2D cell, whatever its physical groups.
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
              10: ("quadrilateral", 2)}


class MeshFileError(ValueError):
    """A mesh file that cannot be read as a 2D triangle or quadrilateral mesh."""


@dataclasses.dataclass
class MshMesh:
    """A mesh read from a .msh file and the gmsh node tag of each input node (rank 0)."""

    mesh: dolfinx.mesh.Mesh
    node_tags: np.ndarray | None
    path: pathlib.Path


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


def _read_rank0(path: pathlib.Path):
    """Nodes, cells (dolfinx order), cell name and degree from a .msh file."""
    with gmsh_session() as gmsh:
        try:
            gmsh.open(str(path))
        except Exception as error:
            raise MeshFileError(f"{path}: not a readable gmsh mesh ({error})") from None
        return model_arrays(gmsh, path)


def model_arrays(gmsh, path: str | os.PathLike = "gmsh model"):
    """Node tags, nodes, cells (dolfinx order), cell name and degree of the current model."""
    import dolfinx.io.gmsh  # noqa: F401

    tags, coords, _ = gmsh.model.mesh.getNodes()
    types, _, nodes = gmsh.model.mesh.getElements(dim=2)
    if len(types) == 0:
        has3d = len(gmsh.model.mesh.getElements(dim=3)[0]) > 0
        kind = "a 3D mesh" if has3d else "no 2D cells (a 1D mesh or an empty file?)"
        raise MeshFileError(f"{path}: {kind}; ufl-smooth smooths 2D meshes")
    if len(gmsh.model.mesh.getElements(dim=3)[0]) > 0:
        raise MeshFileError(f"{path}: a 3D mesh; ufl-smooth smooths 2D meshes")
    if len(types) > 1:
        raise MeshFileError(f"{path}: mixed cell types {list(types)} are not supported")
    gmsh_type, nodes = int(types[0]), nodes[0]
    if gmsh_type not in GMSH_CELLS:
        name = gmsh.model.mesh.getElementProperties(gmsh_type)[0]
        raise MeshFileError(f"{path}: unsupported cell type '{name}' (gmsh type {gmsh_type})")
    cell, degree = GMSH_CELLS[gmsh_type]
    nodes_per_cell = gmsh.model.mesh.getElementProperties(gmsh_type)[3]
    coords = coords.reshape(-1, 3)
    if not np.all(np.isfinite(coords)):
        raise MeshFileError(f"{path}: node coordinates contain NaN or infinity")
    if np.ptp(coords[:, 2]) > 0.0:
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
    return tags[used], coords[order][used, :2], index[:, perm], cell, degree


def read_msh(path: str | os.PathLike, comm: MPI.Comm = MPI.COMM_WORLD) -> MshMesh:
    """Read every 2D cell of a gmsh .msh file into a ghosted dolfinx mesh."""
    path = pathlib.Path(path)
    data, error = None, None
    if comm.rank == 0:
        try:
            if not path.is_file():
                raise MeshFileError(f"{path}: no such file")
            if path.stat().st_size == 0:
                raise MeshFileError(f"{path}: the file is empty")
            data = _read_rank0(path)
        except MeshFileError as exc:
            error = str(exc)
        except Exception as exc:  # keep the other ranks from waiting on a crashed reader
            error = f"{path}: cannot read the mesh ({type(exc).__name__}: {exc})"
    error = comm.bcast(error, root=0)
    if error:
        raise MeshFileError(error)
    header = comm.bcast(None if data is None else data[3:], root=0)
    cell, degree = header
    if comm.rank == 0:
        tags, x, cells = data[:3]
    else:
        tags, x, cells = None, np.empty((0, 2)), np.empty((0, 0), dtype=np.int64)
    mesh = create_mesh(comm, cells, x, cell, degree)
    return MshMesh(mesh, tags, path)


def gather_coordinates(mesh: dolfinx.mesh.Mesh, num_nodes: int | None = None) -> np.ndarray | None:
    """The node positions on rank 0, in input order (rows of the array the mesh was made from)."""
    geometry = mesh.geometry
    owned = geometry.index_map().size_local
    local = (geometry.input_global_indices[:owned], geometry.x[:owned, :2])
    pieces = mesh.comm.gather(local, root=0)
    if mesh.comm.rank != 0:
        return None
    size = num_nodes or sum(len(i) for i, _ in pieces)
    x = np.full((size, 2), np.nan)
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

    def write() -> None:
        version, binary = _msh_format(source.path)
        with atomic_path(pathlib.Path(path)) as tmp, gmsh_session() as gmsh:
            gmsh.open(str(source.path))
            for tag, (px, py) in zip(source.node_tags, x, strict=True):
                if not np.isnan(px):
                    gmsh.model.mesh.setNode(int(tag), [px, py, 0.0], [])
            gmsh.option.setNumber("Mesh.MshFileVersion", version)
            gmsh.option.setNumber("Mesh.Binary", int(binary))
            gmsh.option.setNumber("Mesh.SaveAll", 1)
            gmsh.write(str(tmp))

    on_rank_zero(mesh.comm, write)


def write_new_msh(mesh: dolfinx.mesh.Mesh, path: str | os.PathLike, physical: int = 1) -> None:
    """Write a dolfinx mesh as a new .msh file (one discrete surface, one physical group)."""
    import dolfinx.io.gmsh

    x = gather_coordinates(mesh)
    topology = mesh.geometry.dofmaps[0][: mesh.topology.index_map(2).size_local]
    cells = mesh.geometry.input_global_indices[topology]
    cells = mesh.comm.gather(cells, root=0)

    def write() -> None:
        nonlocal cells
        cells = np.concatenate(cells)
        cell, degree = mesh.basix_cell().name, mesh.geometry.cmaps[0].degree
        gmsh_type = {v: k for k, v in GMSH_CELLS.items()}[(cell, degree)]
        perm = dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.to_type(cell), cells.shape[1])
        inverse = np.argsort(perm)
        with atomic_path(pathlib.Path(path)) as tmp, gmsh_session() as gmsh:
            gmsh.model.add("ufl-smooth")
            surface = gmsh.model.addDiscreteEntity(2)
            tags = np.arange(1, len(x) + 1)
            gmsh.model.mesh.addNodes(2, surface, tags, np.column_stack([x, 0 * x[:, 0]]).ravel())
            gmsh.model.mesh.addElementsByType(
                surface, gmsh_type, np.arange(1, len(cells) + 1), (cells[:, inverse] + 1).ravel()
            )
            gmsh.model.addPhysicalGroup(2, [surface], physical)
            gmsh.write(str(tmp))

    on_rank_zero(mesh.comm, write)


