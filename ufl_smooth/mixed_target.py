"""The paper's target rules on mixed meshes: T = M X + b per part, neighbours from any part.

Each part's target Jacobian is built by :mod:`ufl_smooth.target`'s rules (Eqs. 28-31, the
ghost centres on boundary facets), with the centre across a facet taken from whichever part
and rank holds that cell. The columns of each part's M are the mixed field's global node
vector (:class:`~ufl_smooth.mixed.MixedField`), so a quad's T depends on the nodes of the
triangle beside it and the global Jacobian's chain rule runs across the parts.

The neighbour of another cell type counts as a cell of the own type of the same height
(DECISIONS.md): P = m_f + kappa (c_nb - m_f), m_f the shared facet's mean, with kappa = 3/2
where a quad sees a triangle (a triangle's centroid is at a third of its height above the
facet, a parallelogram's centre at half) and 2/3 where a triangle sees a quad.
"""

import basix
import dolfinx
import dolfinx.fem.petsc
import numpy as np

from ufl_smooth.mixed import MixedField, node_indices
from ufl_smooth.reference import centre_weights, facet_dofs
from ufl_smooth.target import (
    PointTerms,
    TargetMap,
    _by_dof,
    _Context,
    _rule,
    boundary_facets,
    ghost_points,
    ideal_target,
    map_matrix,
    mean_boundary_width,
    own_centres,
    resolve_ghost,
    resolve_target,
    spacing_shift,
    tensor_space,
)

# kappa of P = m_f + kappa (c_nb - m_f) for (own cell, neighbour cell) of different types
CROSS_TYPE = {("quadrilateral", "triangle"): 1.5, ("triangle", "quadrilateral"): 2.0 / 3.0}
WIDTH = 9  # most nodes of a cell (Q2)


def part_target(name: str, cell: basix.CellType) -> str:
    """The rule a target name stands for on one part (``paper-triangle``: quads ``neighbour``)."""
    if name == "paper-triangle" and cell == basix.CellType.quadrilateral:
        return "neighbour"
    return resolve_target(name, cell)


def facet_partners(field: MixedField) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per part, the cell across each facet of its owned cells, found in any part and rank.

    Returns, per part, ``(kind, nodes)``: ``kind[c, f]`` the part of the cell across facet f
    of owned cell c (-1 on the boundary of the whole mesh), ``nodes[c, f]`` its nodes in the
    common numbering (padded with -1 to ``WIDTH``). Facets are matched by their two vertex
    nodes at a rendezvous rank (the lower vertex modulo the number of ranks).
    """
    comm = field.comm
    records = []
    for k, X in enumerate(field.parts):
        mesh = X.function_space.mesh
        owned = mesh.topology.index_map(2).size_local
        common = node_indices(X)[X.function_space.dofmap.list[:owned]]
        f_dofs, _ = facet_dofs(mesh.basix_cell(), mesh.geometry.cmaps[0].degree)
        keys = np.sort(common[:, f_dofs[:, :2]], axis=2).reshape(-1, 2)
        cell, facet = np.divmod(np.arange(len(keys)), len(f_dofs))
        padded = np.full((owned, WIDTH), -1, dtype=np.int64)
        padded[:, : common.shape[1]] = common
        records.append(np.column_stack([keys, np.full(len(keys), k), cell, facet,
                                        padded[cell]]).astype(np.int64))
    records = np.concatenate(records)
    destination = records[:, 0] % comm.size
    received = comm.alltoall([records[destination == r] for r in range(comm.size)])
    source = np.concatenate([np.full(len(r), rank) for rank, r in enumerate(received)])
    every = np.concatenate(received).reshape(-1, records.shape[1])
    order = np.lexsort((every[:, 1], every[:, 0]))
    every, source = every[order], source[order]
    pair = np.flatnonzero(np.all(every[1:, :2] == every[:-1, :2], axis=1))
    first, second = np.concatenate([pair, pair + 1]), np.concatenate([pair + 1, pair])
    # the reply to each facet's owner: (part, cell, facet, neighbour's part, its nodes)
    replies = np.column_stack([every[first, 2:5], every[second, 2], every[second, 5:]])
    back = comm.alltoall([replies[source[first] == r] for r in range(comm.size)])
    answers = np.concatenate(back).reshape(-1, replies.shape[1])
    partners = []
    for k, X in enumerate(field.parts):
        mesh = X.function_space.mesh
        nf = len(facet_dofs(mesh.basix_cell(), 1)[0])
        owned = mesh.topology.index_map(2).size_local
        kind = np.full((owned, nf), -1, dtype=np.int64)
        nodes = np.full((owned, nf, WIDTH), -1, dtype=np.int64)
        mine = answers[answers[:, 0] == k]
        kind[mine[:, 1], mine[:, 2]] = mine[:, 3]
        nodes[mine[:, 1], mine[:, 2]] = mine[:, 4:]
        partners.append((kind, nodes))
    return partners


def _neighbour_terms(ctx: _Context, kind, nodes, k: int, cells: list, base: int):
    """Point terms of the centres across interior facets, and the nodes they use.

    Neighbour nodes are numbered ``base + i`` for the i-th entry of the returned node list
    (the columns' table is the part's own node numbers followed by these).
    """
    own = cells[k]
    degree = ctx.X.function_space.mesh.geometry.cmaps[0].degree
    terms, used, start = [], [], base
    for j, other in enumerate(cells):
        e, f = np.nonzero(kind == j)
        if len(e) == 0:
            continue
        nd = len(centre_weights(other, degree))
        dofs = (start + np.arange(len(e) * nd)).reshape(len(e), nd)
        used.append(nodes[e, f, :nd].ravel())
        start += len(e) * nd
        kappa = 1.0 if j == k else CROSS_TYPE[(own.name, other.name)]
        terms.append(PointTerms(e, f, dofs, kappa * np.tile(centre_weights(other, degree),
                                                           (len(e), 1))))
        if j != k:  # (1 - kappa) m_f
            facet = ctx.own[e[:, None], ctx.f_dofs[f]]
            terms.append(PointTerms(e, f, facet, (1.0 - kappa) * np.tile(ctx.w_f, (len(e), 1))))
    return terms, used


def _part_context(field: MixedField, k: int, kind) -> _Context:
    X = field.parts[k]
    mesh = X.function_space.mesh
    cell, degree = mesh.basix_cell(), mesh.geometry.cmaps[0].degree
    owned = mesh.topology.index_map(2).size_local
    f_dofs, w_f = facet_dofs(cell, degree)
    return _Context(X, X.function_space.dofmap.list[:owned], X.x.array.reshape(-1, 2),
                    centre_weights(cell, degree), f_dofs, w_f, np.where(kind >= 0, 0, -1))


def build_mixed_targets(field: MixedField, name: str, ghost: str = "continuous",
                        delta: float | None = None) -> list[TargetMap | None]:
    """T = M X + b of every part for a target name (``None`` for ``current``; collective).

    The columns of M are the global node vector of ``field`` (2 entries per node).
    """
    ghost = resolve_ghost(ghost)
    field.to_parts()
    names = [part_target(name, X.function_space.mesh.basix_cell()) for X in field.parts]
    if all(n in ("equilateral", "current") for n in names):
        return [None if n == "current" else ideal_target(X)
                for n, X in zip(names, field.parts, strict=True)]
    cells = [X.function_space.mesh.basix_cell() for X in field.parts]
    partners = facet_partners(field)
    contexts = [_part_context(field, k, partners[k][0]) for k in range(len(cells))]
    boundaries = [boundary_facets(ctx, o) for ctx, o in
                  zip(contexts, field.orientations, strict=True)]
    if ghost == "spacing" and delta is None:  # the mean boundary width over all parts
        counts = [field.comm.allreduce(len(b[0])) for b in boundaries]
        widths = [mean_boundary_width(ctx, *b) for ctx, b in
                  zip(contexts, boundaries, strict=True)]
        delta = sum(w * c for w, c in zip(widths, counts, strict=True)) / max(sum(counts), 1)
    lo, hi = field.owned
    columns = (2 * (hi - lo), 2 * field.mesh.num_nodes)
    maps = []
    for k, (X, n) in enumerate(zip(field.parts, names, strict=True)):
        if n in ("equilateral", "current"):
            maps.append(None if n == "current" else ideal_target(X))
            continue
        ctx, (e, f, facet_nodes, normal) = contexts[k], boundaries[k]
        beta, metric_rule = _rule(n, cells[k])
        own = node_indices(X)
        neighbours, used = _neighbour_terms(ctx, *partners[k], k, cells, len(own))
        table = np.concatenate([own, *used])
        terms = [*neighbours, own_centres(ctx),
                 *ghost_points(ctx, ghost, e, f, facet_nodes, normal)]
        Q = tensor_space(X.function_space.mesh)
        tdofs = Q.dofmap.list[: len(ctx.own), 0]
        M = map_matrix(Q, columns, beta, terms, ctx.own, tdofs, table)
        b = dolfinx.fem.petsc.create_vector(Q)
        b.set(0.0)
        if ghost == "spacing":
            b.array_w[:] = _by_dof(spacing_shift(beta, len(ctx.own), e, f, normal, delta), Q)
        maps.append(TargetMap(Q, M, b, metric_rule, n, True))
    return maps


def update_targets(field: MixedField, maps: list, targets: list) -> None:
    """Recompute each part's T from the global node vector."""
    for target, T in zip(maps, targets, strict=True):
        if target is None:
            continue
        if target.depends_on_x:
            target.M.mult(field.vector, T.x.petsc_vec)
            T.x.petsc_vec.axpy(1.0, target.b)
        else:
            target.b.copy(T.x.petsc_vec)
        T.x.scatter_forward()
