"""What ``smooth`` promises for a valid input: a valid output that is no worse.

"No worse" is measured by the figures users know, each reduced over all ranks: no inverted
cell (at nodes and quadrature points), a smoothness functional (Eq. 45) not higher, a worst
cell shape (mean ratio of triangles, min scaled Jacobian of quadrilaterals) not lower, a
minimum angle not lower. For triangles the smoothness functional is the ordering-free one
(equilateral reference), since Eq. 45 itself depends on each triangle's local vertex order.
"""

import dataclasses

import dolfinx
import numpy as np
from mpi4py import MPI

from ufl_smooth.quality import SmoothnessFunctional, corner_angles, count_inverted, worst_shapes

# "Worse" means worse by more than a millionth (relative; angles in degrees relative to 1):
# an optimiser that ends where it started, up to its convergence tolerance, is no worse.
RTOL = 1e-6


@dataclasses.dataclass(frozen=True)
class MeshQuality:
    """Global quality figures of one node placement."""

    inverted_cells: int
    nsf: float  # the smoothness functional's value (not normalised)
    worst_shape: float
    min_angle_deg: float

    def as_dict(self) -> dict:
        """The figures as a JSON-ready dict."""
        return dataclasses.asdict(self)


class QualityMeter:
    """Measures :class:`MeshQuality` of the current values of X (collective)."""

    def __init__(self, X: dolfinx.fem.Function, orientation: np.ndarray):
        self.X, self.orientation = X, orientation
        self._smoothness = SmoothnessFunctional(X, equilateral=True)

    def inverted_cells(self) -> int:
        """The number of inverted cells of X now (one figure of :meth:`__call__`)."""
        return count_inverted(self.X, self.orientation)

    def __call__(self) -> MeshQuality:
        """The figures of X now."""
        X, comm = self.X, self.X.function_space.mesh.comm
        shapes, angles = worst_shapes(X, self.orientation), corner_angles(X)
        return MeshQuality(
            inverted_cells=count_inverted(X, self.orientation),
            nsf=self._smoothness.value(),
            worst_shape=comm.allreduce(shapes.min(initial=np.inf), op=MPI.MIN),
            min_angle_deg=comm.allreduce(angles.min(initial=np.inf), op=MPI.MIN),
        )


def shortfalls(after: MeshQuality, before: MeshQuality) -> list[str]:
    """How ``after`` is worse than a valid ``before``, in words (empty: no worse)."""
    reasons = []
    if after.inverted_cells:
        reasons.append(f"{after.inverted_cells} inverted cells")
    if after.nsf > before.nsf * (1 + RTOL):
        reasons.append(f"NSF {after.nsf / before.nsf:.4f} > 1")
    if after.worst_shape < before.worst_shape - RTOL * abs(before.worst_shape):
        reasons.append(f"worst shape {after.worst_shape:.4f} < {before.worst_shape:.4f}")
    if after.min_angle_deg < before.min_angle_deg * (1 - RTOL):
        reasons.append(f"min angle {after.min_angle_deg:.2f} < {before.min_angle_deg:.2f} deg")
    return reasons


def improved(after: MeshQuality, before: MeshQuality) -> bool:
    """Whether ``after`` is better than ``before`` in some figure, beyond the tolerance.

    Better by less than :data:`RTOL` everywhere is the input returned, under another name
    (a back-off to t = 2^-19 of the way, say).
    """
    return bool(after.nsf < before.nsf * (1 - RTOL)
                or after.worst_shape > before.worst_shape + RTOL * abs(before.worst_shape)
                or after.min_angle_deg > before.min_angle_deg * (1 + RTOL))
