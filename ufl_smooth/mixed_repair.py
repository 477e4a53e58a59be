"""The contract's repair on mixed meshes: the cells made worse get the input's nodes back.

``smooth.repair`` puts back the nodes of the cells a polish made worse than the input's worst
and polishes the others with those held; :func:`put_back_worse_cells_mixed` is its first
half on a :class:`~ufl_smooth.mixed.MixedField` (the cells of every part, the nodes in the
global vector), and ``mixed_energy.improve_mixed(held=...)`` its second.
"""

import dolfinx
import numpy as np

from ufl_smooth.contract import RTOL, MeshQuality
from ufl_smooth.mixed import MixedField
from ufl_smooth.parallel import any_rank
from ufl_smooth.quality import corner_angles, worst_shapes


def worse_nodes(field: MixedField, before: MeshQuality) -> np.ndarray:
    """Per owned node: whether it is a node of a cell (any part, any rank) worse than before.

    Worse as in ``smooth.put_back_worse_cells``: a shape below the input's worst shape or an
    angle below its smallest, beyond the contract's tolerance.
    """
    field.to_parts()
    shape = before.worst_shape - RTOL * abs(before.worst_shape)
    angle = before.min_angle_deg * (1 - RTOL)
    marks = dolfinx.la.vector(field.index_map, 1)
    for X, orientation, local in zip(field.parts, field.orientations, field.local,
                                     strict=True):
        V = X.function_space
        owned = V.mesh.topology.index_map(2).size_local
        worse = (worst_shapes(X, orientation) < shape) | np.any(corner_angles(X) < angle,
                                                                axis=1)
        marks.array[local[V.dofmap.list[:owned][worse]].ravel()] = 1.0
    marks.scatter_reverse(dolfinx.la.InsertMode.add)  # a ghost's mark goes to its owner
    return marks.array[:field.index_map.size_local] > 0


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
