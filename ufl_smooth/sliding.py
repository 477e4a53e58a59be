"""Sliding boundary nodes: boundary nodes that move along the input's boundary curve.

The boundary is cut into chains at its fixed nodes: corners (where the boundary turns by more
than ``CORNER_ANGLE_DEG``), junctions of two facet tags (physical groups) and nodes on more or
fewer than two boundary edges. A chain without a fixed node is a closed loop. Each chain is
the input's own boundary curve: its edges are straight (order 1) or the order-2 Lagrange
curves through the edges' mid nodes, one parameter unit per edge, so every boundary node
(mid-edge nodes included) has a curve parameter s and sits at c(s).

The constraint works on a SNES whose unknown is the vector X of node positions (the same
layout as without it), wrapping its callbacks (:meth:`SlidingBoundary.attach`):

* every trial point x is first mapped onto the curve: a sliding node goes to
  c(s_b + alpha_b t_b . (x - x_b)), with x_b, s_b the node's base (the last accepted iterate),
  t_b the unit tangent there and alpha_b = 1 / |c'(s_b)|: the tangential coordinate u = t_b .
  (x - x_b) is a chart of the curve, and the residual, the objective and the validity checks
  see the mapped point, which is on the curve;
* the residual of a sliding node is G = t_b g + n_b (n_b . (x - x_b)) with g = dX/du . F the
  reduced residual (P^T F), and the Jacobian is exact in this chart,
  A = Q J Q + sum over sliding nodes of (n_b n_b^T + alpha_b^2 (c''(s_b) . F) t_b t_b^T)
  with Q the block-diagonal projector (t t^T at sliding nodes, I elsewhere): P^T J P plus the
  curvature term (zero on straight edges);
* after every accepted step the iterate is mapped onto the curve in place and becomes the
  new base (the convergence test sees the point on the curve and its residual).

So nodes stay on the input's boundary curve up to round-off (to 1e-12 on straight and curved
chains alike), corners and junctions do not move, and Newton's matrix is the exact
derivative of the constrained residual (Taylor-tested in tests/test_sliding.py). The order-1
polyline has a kink at every input vertex: there c' jumps, and the Jacobian is the one-sided
derivative of the edge the node is on (the chart is exact within an edge).

The chains are built from all boundary edges gathered on every rank, so every rank has the
same chains and a node's arithmetic is the same in serial and in parallel.

The nodes are those of a layout: :class:`FunctionNodes` for the vector Function X of one mesh
(SNES's vector is X's ghosted vector), or ``mixed_sliding.MixedNodes`` for the global vector
of a mixed mesh's nodes; the chains, the chart and the constrained SNES are the same.
"""

import contextlib
import dataclasses

import dolfinx
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.quality import worst_shapes

# A boundary vertex where the curve's direction turns by more than this is a corner and stays
# fixed. 30 degrees keeps the corners of squares, L- and U-shapes, hexagons (60 degrees) and
# polygons of up to 12 sides, and lets nodes slide round a circle meshed with 12 or more edges.
CORNER_ANGLE_DEG = 30.0
# A facet without a tag counts as a group of its own (so tagged/untagged meetings are fixed).
UNTAGGED = -(2**31)


@dataclasses.dataclass
class Chains:
    """The boundary chains (the same on every rank): edges in walk order, one per row.

    ``a``, ``b``, ``m``: start, end and mid node of each edge (m = the mid node for order 2);
    chain k's edges are rows ``start[k]:start[k] + count[k]``; ``closed[k]``: a loop.
    """

    a: np.ndarray
    b: np.ndarray
    m: np.ndarray
    start: np.ndarray
    count: np.ndarray
    closed: np.ndarray
    degree: int

    def evaluate(self, chain: np.ndarray, s: np.ndarray, backward: np.ndarray | None = None):
        """c(s), c'(s), c''(s) on the given chains (arrays of shape (n, 2)).

        At a vertex (integer s) the edge that starts there is used, or where ``backward`` the
        edge that ends there; beyond the ends of an open chain its end edges are extended.
        """
        n = self.count[chain]
        floor = np.floor(s)
        if backward is not None:
            floor = np.where(backward & (s == floor), floor - 1, floor)
        closed = self.closed[chain]
        k = np.where(closed, np.mod(floor, n), np.clip(floor, 0, n - 1)).astype(np.int64)
        xi = (s - np.where(closed, floor, k))[:, None]
        e = self.start[chain] + k
        a, b, m = self.a[e], self.b[e], self.m[e]
        if self.degree == 1:
            return a + xi * (b - a), b - a, np.zeros_like(a)
        c = a * (1 - xi) * (1 - 2 * xi) + b * xi * (2 * xi - 1) + m * 4 * xi * (1 - xi)
        d1 = a * (4 * xi - 3) + b * (4 * xi - 1) + m * (4 - 8 * xi)
        return c, d1, np.broadcast_to(4 * a + 4 * b - 8 * m, a.shape)

    def project(self, chain: np.ndarray, points: np.ndarray) -> np.ndarray:
        """The parameter s of the nearest point of each node's chain (used to re-locate)."""
        s = np.zeros(len(points))
        for k in np.unique(chain):
            pick = np.flatnonzero(chain == k)
            edges = np.arange(self.start[k], self.start[k] + self.count[k])
            p = points[pick][:, None, :]
            a, b = self.a[edges][None], self.b[edges][None]
            d = b - a
            xi = np.clip(np.sum((p - a) * d, axis=2) / np.sum(d * d, axis=2), 0.0, 1.0)
            if self.degree == 2:  # Newton on |c(xi) - p|^2 from the chord's foot point
                m = self.m[edges][None]
                for _ in range(8):
                    x = xi[..., None]
                    c = a * (1 - x) * (1 - 2 * x) + b * x * (2 * x - 1) + m * 4 * x * (1 - x)
                    d1 = a * (4 * x - 3) + b * (4 * x - 1) + m * (4 - 8 * x)
                    d2 = 4 * a + 4 * b - 8 * m
                    g = np.sum((c - p) * d1, axis=2)
                    h = np.sum(d1 * d1 + (c - p) * d2, axis=2)
                    xi = np.clip(xi - g / np.where(h > 0, h, 1.0), 0.0, 1.0)
            ks = np.broadcast_to(np.arange(len(edges)), xi.shape)
            c, _, _ = self.evaluate(np.full(xi.size, k), (ks + xi).ravel())
            dist = np.linalg.norm(c.reshape(*xi.shape, 2) - p, axis=2)
            best = np.argmin(dist, axis=1)
            s[pick] = best + xi[np.arange(len(pick)), best]
        return s


def _gather_boundary(X: dolfinx.fem.Function, facet_tags) -> tuple:
    """All boundary edges on every rank: (input node ids (E, 2 or 3), positions, tag values)."""
    V = X.function_space
    mesh = V.mesh
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, tdim)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    facets = facets[facets < mesh.topology.index_map(tdim - 1).size_local]
    geometry_nodes = dolfinx.mesh.entities_to_geometry(mesh, tdim - 1, facets)
    to_dof = geometry_to_dof(X)
    ids = mesh.geometry.input_global_indices[geometry_nodes]
    x = X.x.array.reshape(-1, 2)[to_dof[geometry_nodes]]
    tag = np.full(mesh.topology.index_map(tdim - 1).size_local
                  + mesh.topology.index_map(tdim - 1).num_ghosts, UNTAGGED, dtype=np.int64)
    if facet_tags is not None:
        tag[facet_tags.indices] = facet_tags.values
    comm = mesh.comm
    return (np.concatenate(comm.allgather(ids)), np.concatenate(comm.allgather(x)),
            np.concatenate(comm.allgather(tag[facets])))


class FunctionNodes:
    """The node layout of a vector Function X: the local nodes are X's (owned, then ghosts).

    What :class:`SlidingBoundary` and :class:`ConstrainedSNES` need of the unknowns: the
    boundary edges, each local node's input id, the vector SNES iterates on and its local
    values, and Dirichlet conditions for the fixed nodes (``mixed_sliding.MixedNodes`` is the
    mixed mesh's).
    """

    def __init__(self, X: dolfinx.fem.Function):
        V = X.function_space
        index_map = V.dofmap.index_map
        self.X, self.comm = X, V.mesh.comm
        self.degree = V.mesh.geometry.cmaps[0].degree
        self.num_owned, self.num_global = index_map.size_local, index_map.size_global
        self.offset = index_map.local_range[0]

    @property
    def vector(self) -> PETSc.Vec:
        """The vector SNES iterates on (X's)."""
        return self.X.x.petsc_vec

    def boundary_edges(self, facet_tags) -> tuple:
        """All boundary edges on every rank (:func:`_gather_boundary`)."""
        return _gather_boundary(self.X, facet_tags)

    def input_ids(self) -> np.ndarray:
        """The input id of each local node (the geometry's input global index)."""
        mesh = self.X.function_space.mesh
        ids = np.empty(len(self.X.x.array) // 2, dtype=np.int64)
        ids[geometry_to_dof(self.X)] = mesh.geometry.input_global_indices
        return ids

    def hold(self, nodes: np.ndarray) -> list:
        """Dirichlet conditions holding these local nodes where X is now."""
        g = dolfinx.fem.Function(self.X.function_space)
        g.x.array[:] = self.X.x.array
        return [dolfinx.fem.dirichletbc(g, nodes)]

    def forward(self, x: PETSc.Vec) -> None:
        """Give the ghost entries of x their owners' values."""
        x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)

    def read(self, x: PETSc.Vec) -> np.ndarray:
        """A copy of x's local values (owned and ghosts, as they are)."""
        with x.localForm() as local:
            return local.array_r.copy()

    @contextlib.contextmanager
    def edit(self, x: PETSc.Vec):
        """The local values of x, to change in place."""
        with x.localForm() as local:
            yield local.array

    def accept(self, x: PETSc.Vec) -> None:
        """Put x into X (ghosts too)."""
        self.forward(x)
        x.copy(self.X.x.petsc_vec)
        self.X.x.scatter_forward()


def geometry_to_dof(X: dolfinx.fem.Function) -> np.ndarray:
    """For each local geometry node, its node (block) index in X's space."""
    mesh = X.function_space.mesh
    to_dof = np.empty(mesh.geometry.x.shape[0], dtype=np.int64)
    to_dof[mesh.geometry.dofmaps[0]] = X.function_space.dofmap.list
    return to_dof


def _leaving(v, w, m, degree: int) -> np.ndarray:
    """Tangent of the edge (v, w) (mid node m) at v, pointing into the edge."""
    return w - v if degree == 1 else 4 * m - 3 * v - w


def build_chains(ids, x, tags, degree: int, corner_angle: float,
                 groups=None) -> tuple[Chains, dict, set]:
    """Chains from the gathered edges; (chains, {input id: (chain, s)}, fixed input ids).

    With ``groups`` (tag values), only the edges of those groups slide; the nodes of the
    others (mid nodes included) are fixed.
    """
    pairs = np.sort(ids[:, :2], axis=1)
    _, first = np.unique(pairs, axis=0, return_index=True)
    first = np.sort(first)
    ids, x, tags = ids[first], x[first], tags[first]
    mid = (x[:, 2] if degree == 2 else 0.5 * (x[:, 0] + x[:, 1]))
    incident: dict[int, list[int]] = {}
    for e, (v, w) in enumerate(ids[:, :2]):
        incident.setdefault(int(v), []).append(e)
        incident.setdefault(int(w), []).append(e)
    position = {}
    for e in range(len(ids)):
        position[int(ids[e, 0])], position[int(ids[e, 1])] = x[e, 0], x[e, 1]

    def leaving(v: int, e: int) -> np.ndarray:
        w = int(ids[e, 1] if ids[e, 0] == v else ids[e, 0])
        return _leaving(position[v], position[w], mid[e], degree)

    held = (np.zeros(len(ids), dtype=bool) if groups is None
            else ~np.isin(tags, np.fromiter(groups, dtype=np.int64)))
    fixed = {int(i) for i in np.unique(ids[held])}
    cos_limit = np.cos(np.radians(corner_angle))
    for v, edges in incident.items():
        if len(edges) != 2 or tags[edges[0]] != tags[edges[1]]:
            fixed.add(v)
            continue
        d1, d2 = leaving(v, edges[0]), -leaving(v, edges[1])  # both along the walk
        if d1 @ d2 < cos_limit * np.linalg.norm(d1) * np.linalg.norm(d2):
            fixed.add(v)

    seen = held.copy()
    rows_a, rows_b, rows_m, start, count, closed = [], [], [], [], [], []
    where: dict[int, tuple[int, float]] = {}

    def walk(v: int, e: int, loop: bool) -> None:
        chain = len(start)
        start.append(len(rows_a))
        k = 0
        while True:
            seen[e] = True
            w = int(ids[e, 1] if ids[e, 0] == v else ids[e, 0])
            rows_a.append(position[v])
            rows_b.append(position[w])
            rows_m.append(mid[e])
            if degree == 2:
                where[int(ids[e, 2])] = (chain, k + 0.5)
            if v not in fixed:
                where[v] = (chain, float(k))
            k += 1
            nxt = [f for f in incident[w] if not seen[f]]
            if w in fixed or not nxt:
                break
            v, e = w, nxt[0]
        count.append(k)
        closed.append(loop)

    for v in sorted(fixed):
        for e in sorted(incident[v]):
            if not seen[e]:
                walk(v, e, False)
    for v in sorted(incident):  # loops without a fixed node
        for e in sorted(incident[v]):
            if not seen[e]:
                walk(v, e, True)
    empty = np.zeros((0, 2))
    chains = Chains(np.array(rows_a or empty), np.array(rows_b or empty),
                    np.array(rows_m or empty), np.array(start, dtype=np.int64),
                    np.array(count, dtype=np.int64), np.array(closed, dtype=bool), degree)
    return chains, where, fixed


def worst_boundary_cell(mesh: dolfinx.mesh.Mesh) -> float:
    """The worst cell shape over the cells with a node on the boundary (global).

    ``quality.worst_shapes`` on those cells: the figure that sliding improves.
    """
    X = coordinate_function(mesh)
    mesh.topology.create_connectivity(1, 2)
    mesh.topology.create_connectivity(0, 2)
    facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
    vertices = dolfinx.mesh.compute_incident_entities(mesh.topology, facets, 1, 0)
    cells = dolfinx.mesh.compute_incident_entities(mesh.topology, vertices, 0, 2)
    cells = cells[cells < mesh.topology.index_map(2).size_local]
    shapes = worst_shapes(X, mesh_orientation(X))
    return mesh.comm.allreduce(float(shapes[cells].min(initial=np.inf)), op=MPI.MIN)


class SlidingBoundary:
    """Boundary nodes that slide along the input's boundary curve (module docstring).

    Built from X (the node positions that define the curve; collective): a vector Function,
    or a node layout (:class:`FunctionNodes`, ``mixed_sliding.MixedNodes``). With ``groups``
    (facet tag values of ``facet_tags``) only those groups' nodes slide. ``bcs`` holds the
    fixed boundary nodes (corners, junctions, other groups) for the solvers, ``fixed_nodes``
    their local node indices; :meth:`attach` constrains a SNES on X; :meth:`distance_to_curve`
    measures how far the sliding nodes are from it. ``convex``: the Newton matrix keeps only
    the curvature term's positive part (see :meth:`ConstrainedSNES.jacobian`).
    """

    convex = False

    def __init__(self, X, facet_tags=None, corner_angle: float = CORNER_ANGLE_DEG,
                 groups=None):
        layout = X if hasattr(X, "boundary_edges") else FunctionNodes(X)
        self.layout, self.X, self.comm = layout, layout.X, layout.comm
        degree = layout.degree
        if degree > 2:
            raise ValueError(f"sliding supports geometry of order 1 and 2, got {degree}")
        ids, x, tags = layout.boundary_edges(facet_tags)
        self.chains, where, fixed = build_chains(ids, x, tags, degree, corner_angle, groups)
        # local nodes (owned and ghost) that slide, with their chain and parameter
        nodes, chain, s, held = [], [], [], []
        for node, i in enumerate(layout.input_ids()):
            if int(i) in where:
                nodes.append(node)
                chain.append(where[int(i)][0])
                s.append(where[int(i)][1])
            elif int(i) in fixed:
                held.append(node)
        self.nodes = np.array(nodes, dtype=np.int64)
        order = np.argsort(self.nodes)
        self.nodes = self.nodes[order]
        self.chain = np.array(chain, dtype=np.int64)[order]
        self.s = np.array(s, dtype=float)[order]
        owned_nodes = layout.num_owned
        self.owned = self.nodes < owned_nodes
        held = np.unique(np.array(held, dtype=np.int32))
        self.fixed_nodes = held
        self.num_sliding = self.comm.allreduce(int(np.sum(self.owned)), op=MPI.SUM)
        self.num_fixed = self.comm.allreduce(int(np.sum(held < owned_nodes)), op=MPI.SUM)
        self.bcs = layout.hold(held)
        self._rebase_at(self.s)

    # --- the chart ------------------------------------------------------------------------
    def _rebase_at(self, s: np.ndarray, backward: np.ndarray | None = None) -> None:
        """Make the points c(s) of the sliding nodes the base of the chart.

        ``backward``: at a vertex, the chart follows the edge that ends there.
        """
        self.s = np.asarray(s, dtype=float).copy()
        self.backward = (np.zeros(len(self.s), dtype=bool) if backward is None
                         else np.asarray(backward, dtype=bool))
        c, d1, d2 = self.chains.evaluate(self.chain, self.s, self.backward)
        speed = np.linalg.norm(d1, axis=1)
        self.x_base = c
        self.tangent = d1 / speed[:, None]
        self.normal = np.stack([-self.tangent[:, 1], self.tangent[:, 0]], axis=1)
        self.alpha = 1.0 / speed
        self.bend = d2 * (self.alpha**2)[:, None]  # d^2 X / du^2 at the base

    def rebase(self, X=None) -> None:
        """Re-locate the base at X's sliding nodes (projected onto their chains)."""
        X = self.X if X is None else X
        points = X.x.array.reshape(-1, 2)[self.nodes]
        self._rebase_at(self.chains.project(self.chain, points))

    def coordinate(self, nodal: np.ndarray) -> np.ndarray:
        """The chart coordinate u = t_b . (x - x_b) of the sliding nodes in a nodal array."""
        return np.sum(self.tangent * (nodal[self.nodes] - self.x_base), axis=1)

    def map_onto_curve(self, array: np.ndarray) -> np.ndarray:
        """``array`` (X's local layout) with its sliding nodes moved onto the curve; their s."""
        nodal = array.reshape(-1, 2)
        s = self.s + self.alpha * self.coordinate(nodal)
        out = array.copy()
        out.reshape(-1, 2)[self.nodes] = self.chains.evaluate(self.chain, s, self.backward)[0]
        return out, s

    def blend(self, x0: np.ndarray, x1: np.ndarray, t: float) -> np.ndarray:
        """x0 + t (x1 - x0), with the sliding nodes at c(s0 + t (s1 - s0)) on the curve."""
        out = x0 + t * (x1 - x0)
        s0 = self.chains.project(self.chain, x0.reshape(-1, 2)[self.nodes])
        s1 = self.chains.project(self.chain, x1.reshape(-1, 2)[self.nodes])
        out.reshape(-1, 2)[self.nodes] = self.chains.evaluate(self.chain, s0 + t * (s1 - s0))[0]
        return out

    def distance_to_curve(self, X=None) -> float:
        """Largest distance of a sliding node of X from the input's boundary curve (global)."""
        X = self.X if X is None else X
        points = X.x.array.reshape(-1, 2)[self.nodes]
        s = self.chains.project(self.chain, points)
        c = self.chains.evaluate(self.chain, s)[0]
        local = float(np.max(np.linalg.norm(c - points, axis=1), initial=0.0))
        return self.comm.allreduce(local, op=MPI.MAX)

    # --- the SNES -------------------------------------------------------------------------
    def attach(self, snes: PETSc.SNES) -> "ConstrainedSNES":
        """Constrain ``snes`` (unknown: X's vector) to the sliding boundary; see the module."""
        return ConstrainedSNES(self, snes)


class ConstrainedSNES:
    """The callbacks of a SNES on X wrapped for :class:`SlidingBoundary` (module docstring).

    Call :meth:`destroy` when done (frees the reduced matrix and work vectors).
    """

    def __init__(self, boundary: SlidingBoundary, snes: PETSc.SNES):
        self.boundary, self.snes = boundary, snes
        layout = self.layout = boundary.layout
        self.F, (self._function, fargs, fkargs) = snes.getFunction()
        self._fargs = (fargs, fkargs)
        self.J, self.P, (self._jacobian, jargs, jkargs) = snes.getJacobian()
        self._jargs = (jargs, jkargs)
        objective = snes.getObjective()
        self._objective = objective if objective and objective[0] is not None else None
        test = snes.getConvergenceTest()
        self._test = test if test and test[0] is not None else None
        self.work = layout.vector.duplicate()
        self.full = layout.vector.duplicate()
        self._last = None  # (point, full residual at the sliding nodes) of the last evaluation
        self.Q = self._projector()
        self.D = self._block_diagonal()  # the normal and curvature blocks
        # PtAP's pattern is fixed at its first product: J must hold its values' pattern then
        layout.vector.copy(self.work)
        self._jacobian(snes, self.work, self.J, self.P, *jargs, **jkargs)
        self.A = self.J.PtAP(self.Q)
        if (space := self.J.getNearNullSpace()) is not None and space.handle:
            self.A.setNearNullSpace(space)
        self.A.setOptionsPrefix(self.J.getOptionsPrefix())
        # a preconditioning matrix of its own (the paper's stage's Picard matrix) is reduced too
        self.Pr = self.A if self.P is None or self.P.handle == self.J.handle else (
            self.P.PtAP(self.Q))
        snes.setFunction(self.function, self.F)
        snes.setJacobian(self.jacobian, self.A, self.Pr)
        if self._objective is not None:
            snes.setObjective(self.objective)
        snes.setConvergenceTest(self.converged)
        self._update = snes.getUpdate()
        if self._update is not None and self._update[0] is not None:
            snes.setUpdate(self.update)

    def _block_diagonal(self) -> PETSc.Mat:
        """A matrix of X's layout with a full 2 x 2 block per node (set by :meth:`_set`)."""
        layout = self.layout
        n = layout.num_owned
        M = PETSc.Mat().createAIJ(((2 * n, 2 * layout.num_global),) * 2, bsize=2,
                                  nnz=2, comm=layout.comm)
        offset = layout.offset
        columns = 2 * (offset + np.arange(n))[:, None, None] + np.zeros((1, 2, 1), int)
        self._csr = (np.arange(0, 4 * n + 1, 2, dtype=PETSc.IntType),
                     (columns + np.arange(2)).reshape(-1).astype(PETSc.IntType))
        return M

    def _set(self, M: PETSc.Mat, blocks: np.ndarray) -> None:
        """M's owned node blocks (n, 2, 2); explicit zeros are kept (the pattern is fixed)."""
        M.setValuesCSR(*self._csr, blocks.reshape(-1))
        M.assemble()

    def _projector(self) -> PETSc.Mat:
        """Q: block-diagonal, t t^T at the sliding nodes and I elsewhere (owned rows)."""
        Q = self._block_diagonal()
        self._fill_projector(Q)
        return Q

    def _fill_projector(self, Q: PETSc.Mat) -> None:
        """The sliding nodes' blocks t t^T at the current base."""
        b = self.boundary
        blocks = np.tile(np.eye(2), (self.layout.num_owned, 1, 1))
        t = b.tangent[b.owned]
        blocks[b.nodes[b.owned]] = t[:, :, None] * t[:, None, :]
        self._set(Q, blocks)

    def rebase(self) -> None:
        """Re-locate the chart's base at X (call before each solve that starts from X)."""
        self.boundary.rebase()
        self._fill_projector(self.Q)

    # point -> point on the curve
    def _onto_curve(self, x: PETSc.Vec) -> tuple[PETSc.Vec, np.ndarray]:
        self.layout.forward(x)
        mapped, s = self.boundary.map_onto_curve(self.layout.read(x))
        with self.layout.edit(self.work) as local:
            local[:] = mapped
        return self.work, s

    def function(self, snes, x, b) -> None:
        """G(x): the residual at the mapped point, reduced at the sliding nodes."""
        mapped, _ = self._onto_curve(x)
        args, kargs = self._fargs
        self._function(snes, mapped, b, *args, **kargs)
        # the ghosts too: ranks then take the same decisions on a node (see jacobian)
        self.layout.forward(b)
        bd = self.boundary
        here = self.layout.read(x)
        with self.layout.edit(b) as local:
            nodal = local.reshape(-1, 2)
            full = nodal[bd.nodes].copy()
            xn = here.reshape(-1, 2)[bd.nodes]
            # g = dX/du . F = alpha c'(s) . F, with c'(s) at the mapped point
            s = bd.s + bd.alpha * np.sum(bd.tangent * (xn - bd.x_base), axis=1)
            d1 = bd.chains.evaluate(bd.chain, s, bd.backward)[1]
            g = bd.alpha * np.sum(d1 * full, axis=1)
            normal = np.sum(bd.normal * (xn - bd.x_base), axis=1)
            nodal[bd.nodes] = g[:, None] * bd.tangent + normal[:, None] * bd.normal
        self._last = (here, full)

    def objective(self, snes, x) -> float:
        """The objective at the mapped point."""
        mapped, _ = self._onto_curve(x)
        func, args, kargs = self._objective
        return func(snes, mapped, *args, **kargs)

    def jacobian(self, snes, x, A, P) -> None:
        """A = Q J Q + n n^T + alpha^2 (c'' . F) t t^T at the sliding nodes (x is the base).

        With ``convex`` the curvature coefficient is max(alpha^2 c'' . F, 0).
        """
        here = self.layout.read(x)
        if self._last is None or not np.array_equal(self._last[0], here):
            self.function(snes, x, self.full)  # the curvature term needs F at x
        full = self._last[1]
        bd = self.boundary
        # At a vertex c' jumps: the chart follows the edge on the side that -F (the descent
        # direction of an energy) points to, and SNES gets the residual in that chart.
        forward = bd.chains.evaluate(bd.chain, bd.s)[1]
        backward = (bd.s == np.floor(bd.s)) & (np.sum(forward * full, axis=1) > 0)
        if bd.comm.allreduce(not np.array_equal(backward, bd.backward), op=MPI.LOR):
            bd._rebase_at(bd.s, backward)
            self._fill_projector(self.Q)
            self.function(snes, x, self.F)
            full = self._last[1]
        mapped, _ = self._onto_curve(x)
        args, kargs = self._jargs
        self._jacobian(snes, mapped, self.J, self.P, *args, **kargs)
        self.J.PtAP(self.Q, result=self.A)
        own = bd.owned
        t, n = bd.tangent[own], bd.normal[own]
        kappa = np.sum(bd.bend[own] * full[own], axis=1)
        if bd.convex:  # a positive semi-definite term: the step stays a descent direction
            kappa = np.maximum(kappa, 0.0)
        blocks = np.zeros((self.layout.num_owned, 2, 2))
        blocks[bd.nodes[own]] = (n[:, :, None] * n[:, None, :]
                                 + kappa[:, None, None] * t[:, :, None] * t[:, None, :])
        self._set(self.D, blocks)
        self.A.axpy(1.0, self.D, PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
        if self.Pr.handle != self.A.handle:
            self.P.PtAP(self.Q, result=self.Pr)
            self.Pr.axpy(1.0, self.D, PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)

    def update(self, snes, it) -> None:
        """The wrapped update; if it moved the iterate (a restored checkpoint), re-base there."""
        x = snes.getSolution()
        before = x.array_r.copy()
        func, args, kargs = self._update
        func(snes, it, *args, **kargs)
        if self.boundary.comm.allreduce(not np.array_equal(before, x.array_r), op=MPI.LOR):
            self.layout.accept(x)
            self.rebase()
            self.function(snes, x, self.F)

    def converged(self, snes, it, norms):
        """Move the accepted iterate onto the curve, re-base there, then the wrapped test."""
        xnorm, ynorm, fnorm = norms
        x = snes.getSolution()
        if it > 0:
            mapped, s = self._onto_curve(x)
            mapped.copy(x)
            self.layout.forward(x)
            self.boundary._rebase_at(s)
            self._fill_projector(self.Q)
            self.function(snes, x, self.F)
            fnorm = self.F.norm()
        if self._test is None:
            return self._default_test(snes, it, fnorm)
        func, args, kargs = self._test
        return func(snes, it, (xnorm, ynorm, fnorm), *args, **kargs)

    def _default_test(self, snes, it: int, fnorm: float) -> int:
        """SNES's own absolute, relative and iteration-limit tests (for a SNES without one)."""
        reason = PETSc.SNES.ConvergedReason
        rtol, atol, _, max_it = snes.getTolerances()
        if it == 0:
            self._fnorm0 = fnorm
        if fnorm <= atol:
            return reason.CONVERGED_FNORM_ABS
        if it > 0 and fnorm <= rtol * self._fnorm0:
            return reason.CONVERGED_FNORM_RELATIVE
        return reason.DIVERGED_MAX_IT if it >= max_it else reason.ITERATING

    def destroy(self) -> None:
        """Free the matrices and vectors of the wrapper."""
        own = [] if self.Pr.handle == self.A.handle else [self.Pr]
        for obj in (self.A, *own, self.Q, self.D, self.work, self.full):
            obj.destroy()
