"""The contract's repair on mixed meshes: the cells made worse get the input's nodes back.

``smooth.repair`` puts back the nodes of the cells a polish made worse than the input's worst
and polishes the others with those held; :func:`put_back_worse_cells_mixed` is its first
half on a :class:`~ufl_smooth.mixed.MixedField` (the cells of every part, the nodes in the
global vector), and ``mixed_energy.improve_mixed(held=...)`` its second.
"""

import dolfinx
import numpy as np

from ufl_smooth.contract import MeshQuality
from ufl_smooth.lift import worse_cells
from ufl_smooth.mixed import MixedField
from ufl_smooth.parallel import any_rank


def nodes_of(field: MixedField, cells: list[np.ndarray]) -> np.ndarray:
    """Per owned node: whether it is a node of a marked cell (on any rank).

    ``cells[k]`` marks part k's owned cells.
    """
    marks = dolfinx.la.vector(field.index_map, 1)
    for X, local, marked in zip(field.parts, field.local, cells, strict=True):
        V = X.function_space
        owned = V.mesh.topology.index_map(2).size_local
        marks.array[local[V.dofmap.list[:owned][marked]].ravel()] = 1.0
    marks.scatter_reverse(dolfinx.la.InsertMode.add)  # a ghost's mark goes to its owner
    return marks.array[:field.index_map.size_local] > 0


def cells_touching(field: MixedField, nodes: np.ndarray) -> list[np.ndarray]:
    """Per part, per owned cell: whether one of its nodes is marked.

    ``nodes`` marks owned nodes; a ghost's mark is its owner's.
    """
    marks = dolfinx.la.vector(field.index_map, 1)
    marks.array[:field.index_map.size_local] = nodes
    marks.scatter_forward()  # the owners' marks to the ghosts
    cells = []
    for X, local in zip(field.parts, field.local, strict=True):
        V = X.function_space
        owned = V.mesh.topology.index_map(2).size_local
        cells.append(np.any(marks.array[local[V.dofmap.list[:owned]]] > 0, axis=1))
    return cells


def grow(field: MixedField, nodes: np.ndarray) -> np.ndarray:
    """``nodes`` (per owned node) and the nodes of every cell that has one of them."""
    return nodes | nodes_of(field, cells_touching(field, nodes))


def worse_nodes(field: MixedField, before: MeshQuality) -> np.ndarray:
    """Per owned node: whether it is a node of a cell (any part, any rank) worse than before.

    Worse as ``lift.worse_cells`` says (and ``smooth.put_back_worse_cells`` takes back).
    """
    field.to_parts()
    return nodes_of(field, [worse_cells(X, o, before)
                            for X, o in zip(field.parts, field.orientations, strict=True)])


def put_back_worse_cells_mixed(field: MixedField, x_input: np.ndarray, before: MeshQuality,
                               max_rounds: int = 100) -> np.ndarray:
    """``smooth.put_back_worse_cells`` on a mixed field: returns which owned nodes went back.

    Rounds until no cell is worse than the input's worst (the set of nodes put back only
    grows); after ``max_rounds`` all nodes are put back.
    """
    back = np.zeros(field.index_map.size_local, dtype=bool)
    for _ in range(max_rounds):
        worse = worse_nodes(field, before)
        if not any_rank(field.comm, bool(worse.any())):
            break
        back |= worse
        x = field.x.array.copy().reshape(-1, 2)
        x[back] = x_input.reshape(-1, 2)[back]
        field.x.array[:] = x.ravel()
    else:
        back[:] = True
        field.x.array[:] = x_input
    field.to_parts()
    return back
