"""Mixed triangle/quadrilateral meshes: one dolfinx mesh per cell type, one set of unknowns.

dolfinx 0.11's mixed-topology meshes cannot carry form coefficients (DECISIONS.md), so a
mixed mesh is held as ordinary meshes, one per cell type (:class:`MixedMesh`), all made from
the same node array: a node's row in it (``geometry.input_global_indices``) is its number in
every part. The unknowns of the energy solvers are these nodes (:class:`GlobalSystem`): each
part's forms are assembled as usual and added into one PETSc vector and matrix through the
part's local-to-global map (``getLocalSubMatrix``); the boundary nodes (edges of one cell of
the whole mesh, not of one part) are held by zeroed rows and columns.
"""

import dataclasses

import dolfinx
import dolfinx.fem.petsc
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.coordinates import coordinate_function, mesh_with_coordinates
from ufl_smooth.meshes import create_mesh

# dolfinx cell name -> corners (the vertices come first in both numberings)
CORNERS = {"triangle": 3, "quadrilateral": 4}


@dataclasses.dataclass
class MixedMesh:
    """A 2D mesh of triangles and quadrilaterals, one dolfinx mesh per cell type.

    Attributes:
        parts: the dolfinx meshes, triangles first; their geometry's input global indices are
            rows of one node array (the nodes' common numbering).
        num_nodes: number of nodes (rows of that array).
        fixed: per node, whether it is on the boundary of the whole mesh (same on all ranks).
        sign: +-1, the orientation of every cell (det J has this sign where it is valid).
    """

    parts: list[dolfinx.mesh.Mesh]
    num_nodes: int
    fixed: np.ndarray
    sign: float

    @property
    def comm(self) -> MPI.Comm:
        """The communicator of the parts."""
        return self.parts[0].comm

    @property
    def degree(self) -> int:
        """The geometric degree of the cells (1 or 2)."""
        return self.parts[0].geometry.cmaps[0].degree

    def cell_names(self) -> list[str]:
        """The parts' cell names."""
        return [part.basix_cell().name for part in self.parts]

    def num_cells(self) -> int:
        """Global number of cells of all parts."""
        return sum(part.topology.index_map(2).size_global for part in self.parts)

    def with_positions(self, positions: list[dolfinx.fem.Function]) -> "MixedMesh":
        """A new mixed mesh with the same topology and these node positions (one per part)."""
        parts = [mesh_with_coordinates(X) for X in positions]
        return MixedMesh(parts, self.num_nodes, self.fixed, self.sign)


@dataclasses.dataclass
class EdgeTags:
    """The 1D physical groups of a mixed mesh's file: edges by their nodes, and their tags.

    ``vertices``: (E, 2) node numbers (the common numbering) of each tagged edge's ends;
    ``values``: its tag. The same on every rank (``facet_tags`` of a mixed mesh's file
    record, which ``sliding`` uses as the ``facet_tags`` of one mesh).
    """

    vertices: np.ndarray
    values: np.ndarray
    dim: int = 1


def boundary_nodes(cells: dict[str, np.ndarray], num_nodes: int) -> np.ndarray:
    """Whether each node lies on an edge of exactly one cell (mid-edge nodes included).

    ``cells`` maps a cell name to its cells as node rows in gmsh's numbering (corners, then
    for degree 2 the mid-edge node of corners (k, k + 1) as node ``corners + k``).
    """
    edges, mids = [], []
    for name, nodes in cells.items():
        corners = CORNERS[name]
        for k in range(corners):
            edges.append(np.sort(nodes[:, [k, (k + 1) % corners]], axis=1))
            mids.append(nodes[:, corners + k] if nodes.shape[1] > corners else
                        np.full(len(nodes), -1))
    edges, mids = np.concatenate(edges), np.concatenate(mids)
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    fixed = np.zeros(num_nodes, dtype=bool)
    fixed[edges[once].ravel()] = True
    fixed[mids[once][mids[once] >= 0]] = True
    return fixed


def orientation_sign(cells: dict[str, np.ndarray], x: np.ndarray) -> float:
    """The common orientation of all cells (gmsh numbering), or ValueError.

    Neighbours, whatever their types, must run their shared edge in opposite directions
    (gmsh's meshes do); the sign is that of the total corner-polygon area.
    """
    directed, area = [], 0.0
    for name, nodes in cells.items():
        corners = CORNERS[name]
        p = x[nodes[:, :corners]]
        q = np.roll(p, -1, axis=1)
        area += 0.5 * float(np.sum(p[..., 0] * q[..., 1] - q[..., 0] * p[..., 1]))
        for k in range(corners):
            directed.append(nodes[:, [k, (k + 1) % corners]])
    directed = np.concatenate(directed)
    # Each directed edge at most once: an edge run the same way by two cells is inconsistent.
    if len(np.unique(directed, axis=0)) < len(directed):
        raise ValueError("the cells' vertex orders run both ways round; mixed meshes need "
                         "consistently ordered cells (as gmsh makes them)")
    if area == 0.0:
        raise ValueError("the mesh has zero total area")
    return float(np.sign(area))


def create_mixed_mesh(comm: MPI.Comm, x: np.ndarray | None, cells: dict | None,
                      degree: int, permutations: dict | None = None) -> MixedMesh:
    """A :class:`MixedMesh` from nodes and cells held on rank 0 (ignored elsewhere).

    Args:
        comm: the communicator.
        x: the nodes, (num_nodes, 2), on rank 0.
        cells: cell name -> cells as rows of node indices in gmsh's numbering, on rank 0.
        degree: the geometric degree.
        permutations: cell name -> the gmsh-to-dolfinx node permutation of that cell
            (``dolfinx.io.gmsh.cell_perm_array``); default: computed.
    """
    import dolfinx.io.gmsh

    error, data = None, None
    if comm.rank == 0:
        try:
            used = np.unique(np.concatenate([c.ravel() for c in cells.values()]))
            if len(used) != len(x):
                raise ValueError(f"{len(x) - len(used)} nodes are in no cell")
            fixed = boundary_nodes(cells, len(x))
            data = (sorted(cells), len(x), fixed, orientation_sign(cells, x))
        except ValueError as exc:
            error = str(exc)
    error = comm.bcast(error, root=0)
    if error:
        raise ValueError(error)
    names, num_nodes, fixed, sign = comm.bcast(data, root=0)
    parts = []
    for name in names:  # "quadrilateral" < "triangle": quads first
        local = None
        if comm.rank == 0:
            nodes = cells[name]
            perm = (permutations or {}).get(name)
            if perm is None:
                perm = dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.to_type(name),
                                                       nodes.shape[1])
            local = nodes[:, perm]
        parts.append(create_mesh(comm, local, x if comm.rank == 0 else None, name, degree))
    return MixedMesh(parts, num_nodes, fixed, sign)


def node_indices(X: dolfinx.fem.Function) -> np.ndarray:
    """The common node number of each (owned and ghost) dof block of X."""
    V = X.function_space
    mesh = V.mesh
    index = np.empty(len(X.x.array) // 2, dtype=np.int64)
    index[V.dofmap.list] = mesh.geometry.input_global_indices[mesh.geometry.dofmaps[0]]
    return index


class MixedField:
    """The node positions of a mixed mesh: one vector of all nodes, and each part's Function.

    ``x.array`` (as for a Function: ``field.x.array``) is this rank's owned slice of the
    global vector ``vector`` (2 entries per node, nodes in the common numbering, split into
    contiguous ranges by rank). :meth:`to_parts` copies it into the parts' Functions
    ``parts`` (owned and ghost dofs) after a change.
    """

    def __init__(self, mesh: MixedMesh):
        comm = mesh.comm
        self.mesh, self.comm = mesh, comm
        self.parts = [coordinate_function(part) for part in mesh.parts]
        self.orientations = [np.full(part.topology.index_map(2).size_local, mesh.sign)
                             for part in mesh.parts]
        n = mesh.num_nodes
        self.ranges = np.array([n * r // comm.size for r in range(comm.size + 1)])
        lo, hi = self.ranges[comm.rank], self.ranges[comm.rank + 1]
        self.owned = (lo, hi)
        indices = [node_indices(X) for X in self.parts]
        touched = np.unique(np.concatenate(indices))
        self.ghosts = touched[(touched < lo) | (touched >= hi)]
        owners = (np.searchsorted(self.ranges, self.ghosts, side="right") - 1).astype(np.int32)
        self.index_map = dolfinx.common.IndexMap(comm, hi - lo, self.ghosts, owners, 1)
        # local node number (owned first, then ghosts) of each part's dof blocks
        self.local = [self._local(i) for i in indices]
        self.vector = PETSc.Vec().createMPI((2 * (hi - lo), 2 * n), bsize=2, comm=comm)
        every = np.concatenate([np.arange(lo, hi), self.ghosts])
        self._all = PETSc.Vec().createSeq(2 * len(every), bsize=2, comm=PETSc.COMM_SELF)
        rows = PETSc.IS().createBlock(2, every.astype(PETSc.IntType), comm=PETSc.COMM_SELF)
        self._scatter = PETSc.Scatter().create(self.vector, rows, self._all, None)
        rows.destroy()
        self.x = _Array(self.vector)
        self.from_parts()
        fixed = np.flatnonzero(mesh.fixed[lo:hi]) + lo
        self.fixed_rows, self.fixed_local = self.held_rows(fixed - lo)

    def held_rows(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global and owned-local scalar rows of these owned nodes (local numbers)."""
        lo = self.owned[0]
        rows = (2 * (np.asarray(nodes, dtype=np.int64)[:, None] + lo) + np.arange(2)).ravel()
        return rows.astype(PETSc.IntType), (rows - 2 * lo).astype(PETSc.IntType)

    def _local(self, index: np.ndarray) -> np.ndarray:
        lo, hi = self.owned
        where = np.searchsorted(self.ghosts, index)
        return np.where((index >= lo) & (index < hi), index - lo,
                        hi - lo + where).astype(np.int32)

    def from_parts(self) -> None:
        """Set the global vector from the parts (equal values wherever a node is seen)."""
        for k, X in enumerate(self.parts):
            self.vector.setValues(self.global_rows(k), X.x.array,
                                  addv=PETSc.InsertMode.INSERT)
        self.vector.assemblyBegin()
        self.vector.assemblyEnd()

    def to_parts(self, vector: PETSc.Vec | None = None) -> None:
        """Copy the global vector (or ``vector``, of the same layout) into the parts."""
        self._scatter.scatter(vector or self.vector, self._all, PETSc.InsertMode.INSERT,
                              PETSc.ScatterMode.FORWARD)
        values = self._all.getArray(readonly=True).reshape(-1, 2)
        for X, local in zip(self.parts, self.local, strict=True):
            X.x.array.reshape(-1, 2)[:] = values[local]

    def local_rows(self, k: int) -> np.ndarray:
        """Local scalar indices (into owned + ghost nodes) of part k's dofs."""
        return (2 * self.local[k][:, None] + np.arange(2)).ravel().astype(PETSc.IntType)

    def global_rows(self, k: int) -> np.ndarray:
        """Global scalar indices of part k's dofs."""
        return (2 * node_indices(self.parts[k])[:, None] + np.arange(2)).ravel().astype(
            PETSc.IntType)

    def destroy(self) -> None:
        """Free the PETSc objects."""
        self._scatter.destroy()
        self._all.destroy()
        self.vector.destroy()


class _Array:
    """``field.x.array``, as for a Function: the owned values of the global vector.

    A property, not a held view: writing through a view PETSc does not know of would leave
    its cached norms stale.
    """

    def __init__(self, vector: PETSc.Vec):
        self._vector = vector

    @property
    def array(self) -> np.ndarray:
        """The owned entries (a view while the expression lasts)."""
        return self._vector.array


class GlobalSystem:
    """Residual and Hessian of one energy, summed over the parts into global PETSc objects.

    ``residuals[k]`` and ``hessians[k]`` are part k's compiled forms (derivatives of its
    energy with respect to its X). The held (boundary) nodes get zero residual and identity
    rows and columns, as dolfinx's Dirichlet conditions give. ``held``: the owned nodes (local
    numbers) to hold instead of the boundary nodes (sliding holds only some of them).
    """

    def __init__(self, field: MixedField, residuals: list, hessians: list,
                 held: np.ndarray | None = None):
        self.field, self.residuals, self.hessians = field, residuals, hessians
        self.rows, self.local_rows = ((field.fixed_rows, field.fixed_local) if held is None
                                      else field.held_rows(held))
        comm = field.comm
        pattern = dolfinx.cpp.la.SparsityPattern(comm, [field.index_map] * 2, [2, 2])
        for X, local in zip(field.parts, field.local, strict=True):
            num_owned = X.function_space.mesh.topology.index_map(2).size_local
            for dofs in X.function_space.dofmap.list[:num_owned]:
                blocks = local[dofs]
                pattern.insert(blocks, blocks)
        pattern.finalize()
        self.A = dolfinx.cpp.la.petsc.create_matrix(comm, pattern, "aij")
        self.A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        self.sets = [PETSc.IS().createBlock(2, local.astype(PETSc.IntType),
                                            comm=PETSc.COMM_SELF) for local in field.local]
        self.b = field.vector.duplicate()

    def residual(self, x: PETSc.Vec, b: PETSc.Vec) -> None:
        """Set b to dE/dX at x (zero at the held nodes)."""
        self.field.to_parts(x)
        b.zeroEntries()
        for k, form in enumerate(self.residuals):
            values = dolfinx.fem.assemble_vector(form).array  # owned cells; ghosts not added
            b.setValues(self.field.global_rows(k), values, addv=PETSc.InsertMode.ADD)
        b.assemblyBegin()
        b.assemblyEnd()
        b.array[self.local_rows] = 0.0

    def jacobian(self, x: PETSc.Vec, A: PETSc.Mat) -> None:
        """Set A to d2E/dX2 at x (identity rows and columns at the held nodes)."""
        self.field.to_parts(x)
        A.zeroEntries()
        for rows, form in zip(self.sets, self.hessians, strict=True):
            sub = A.getLocalSubMatrix(rows, rows)
            dolfinx.fem.petsc.assemble_matrix(sub, form)
            A.restoreLocalSubMatrix(rows, rows, sub)
        A.assemble()
        A.zeroRowsColumns(self.rows, diag=1.0)

    def destroy(self) -> None:
        """Free the PETSc objects."""
        for rows in self.sets:
            rows.destroy()
        self.A.destroy()
        self.b.destroy()
