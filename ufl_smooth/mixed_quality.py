"""Quality of mixed meshes: each part measured by :mod:`ufl_smooth.quality`, then combined.

Inverted cells (det J at nodes and quadrature points) and the smoothness functional are
summed over the parts; the worst shape (mean ratio of triangles, min corner scaled Jacobian of
quadrilaterals) and the angles are the extremes over the parts.
"""

import numpy as np
from mpi4py import MPI

from ufl_smooth.contract import MeshQuality
from ufl_smooth.mixed import MixedField
from ufl_smooth.quality import (
    SmoothnessFunctional,
    corner_angles,
    count_inverted,
    inverted_locations,
    scaled_jacobians,
    worst_cells,
    worst_shapes,
)


def _extreme(comm: MPI.Comm, values: list[np.ndarray], op) -> float:
    local = [v.min(initial=np.inf) if op is MPI.MIN else v.max(initial=-np.inf)
             for v in values]
    pick = min if op is MPI.MIN else max
    return comm.allreduce(float(pick(local)), op=op)


class MixedQualityMeter:
    """:class:`~ufl_smooth.contract.QualityMeter` for a mixed field (collective).

    Measures the global vector's values (they are copied into the parts first).
    """

    def __init__(self, field: MixedField, equilateral: bool = True):
        self.field = field
        self._smoothness = [SmoothnessFunctional(X, equilateral=equilateral)
                            for X in field.parts]

    def pairs(self):
        """(X, orientation) of each part."""
        return zip(self.field.parts, self.field.orientations, strict=True)

    def inverted_cells(self) -> int:
        """The number of inverted cells of the field now (one figure of :meth:`__call__`)."""
        self.field.to_parts()
        return sum(count_inverted(X, o) for X, o in self.pairs())

    def __call__(self) -> MeshQuality:
        """The figures of the field now."""
        inverted = self.inverted_cells()  # the parts get the field's values here
        comm = self.field.comm
        return MeshQuality(
            inverted_cells=inverted,
            nsf=sum(s.value() for s in self._smoothness),
            worst_shape=_extreme(comm, [worst_shapes(X, o) for X, o in self.pairs()], MPI.MIN),
            min_angle_deg=_extreme(comm, [corner_angles(X) for X, _ in self.pairs()], MPI.MIN),
        )

    def summary(self) -> dict:
        """``quality.summary``'s figures, and the worst shape per cell type."""
        self.field.to_parts()
        comm = self.field.comm
        angles = [corner_angles(X) for X, _ in self.pairs()]
        figures = {
            "inverted_cells": sum(count_inverted(X, o) for X, o in self.pairs()),
            "min_angle_deg": _extreme(comm, angles, MPI.MIN),
            "max_angle_deg": _extreme(comm, angles, MPI.MAX),
            "min_scaled_jacobian": _extreme(
                comm, [scaled_jacobians(X, o) for X, o in self.pairs()], MPI.MIN),
        }
        for X, o in self.pairs():
            name = X.function_space.mesh.basix_cell().name
            figures[f"worst_shape_{name}"] = _extreme(comm, [worst_shapes(X, o)], MPI.MIN)
        return figures

    def inverted_locations(self, count: int = 5) -> list:
        """Centres of up to ``count`` inverted cells over all parts and ranks."""
        self.field.to_parts()
        found = [xy for X, o in self.pairs() for xy in inverted_locations(X, o, count)]
        return found[:count]

    def worst_cells(self, count: int = 5) -> list:
        """(scaled Jacobian, x, y) of the ``count`` worst cells over all parts, worst first."""
        self.field.to_parts()
        return sorted(sum((worst_cells(X, o, count) for X, o in self.pairs()), []))[:count]


def print_quality(path, mesh, worst: int = 5) -> int:
    """``ufl-smooth quality`` for a mixed mesh: print the figures (rank 0); the exit status."""
    field = MixedField(mesh)
    try:
        meter = MixedQualityMeter(field, equilateral=False)
        plain = meter().nsf
        equilateral = MixedQualityMeter(field)().nsf
        figures = meter.summary()
        cells = meter.worst_cells(worst)
        inverted = meter.inverted_locations(worst)
    finally:
        field.destroy()
    if mesh.comm.rank == 0:
        counts = ", ".join(f"{part.topology.index_map(2).size_global} {name}"
                           for part, name in zip(mesh.parts, mesh.cell_names(), strict=True))
        print(f"{path}: {mesh.num_cells()} cells ({counts}), degree {mesh.degree}")
        print(f"smoothness functional (Eq. 45): {plain:.6g} (equilateral reference: "
              f"{equilateral:.6g})")
        left_out = figures["inverted_cells"] - len(inverted)
        print(f"inverted cells: {figures['inverted_cells']}"
              + "".join(f"\n  inverted at ({x:.6g}, {y:.6g})" for x, y in inverted)
              + (f"\n  ... and {left_out} more" if left_out > 0 else ""))
        print(f"angles: min {figures['min_angle_deg']:.2f} deg, "
              f"max {figures['max_angle_deg']:.2f} deg")
        print(f"worst shape: triangles (mean ratio) {figures['worst_shape_triangle']:.4f}, "
              f"quadrilaterals (min scaled Jacobian) "
              f"{figures['worst_shape_quadrilateral']:.4f}")
        print(f"scaled Jacobian: min {figures['min_scaled_jacobian']:.4f}; worst cells:")
        for value, x, y in cells:
            print(f"  {value:8.4f} at ({x:.6g}, {y:.6g})")
    return 3 if figures["inverted_cells"] > 0 else 0
