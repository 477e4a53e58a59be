"""``smooth`` on mixed triangle/quadrilateral meshes: the robust method without the paper's stage.

The stages are those of ``smooth._robust`` (untangle if folded, the w^p polish, the no-worse
check with the polish from the input and the back-off), run on a
:class:`~ufl_smooth.mixed.MixedField` with :mod:`ufl_smooth.mixed_energy`'s solvers. The
paper's method (its target rules across triangle-quadrilateral neighbours) is not available
on mixed meshes: ``method="paper"`` is refused, and the robust method skips that stage.
"""

import dataclasses
import inspect
import time

from mpi4py import MPI

from ufl_smooth.contract import improved, shortfalls
from ufl_smooth.mixed import MixedField, MixedMesh
from ufl_smooth.mixed_energy import improve_mixed, untangle_mixed
from ufl_smooth.mixed_quality import MixedQualityMeter
from ufl_smooth.untangle import _linear_solver


@dataclasses.dataclass
class MixedSmoothResult:
    """What :func:`smooth_mixed` returns (``SmoothResult``'s fields that apply).

    ``coordinates`` holds one coordinate Function per part, ``mesh`` the smoothed
    :class:`~ufl_smooth.mixed.MixedMesh` (the input's topology and node numbering).
    """

    coordinates: list
    mesh: MixedMesh
    converged: bool
    iterations: int
    inverted_cells_before: int
    inverted_cells_after: int
    method: str
    wall_time_s: float
    inverted_at: list = dataclasses.field(default_factory=list)
    quality_before: dict = dataclasses.field(default_factory=dict)
    quality_after: dict = dataclasses.field(default_factory=dict)
    stages: list = dataclasses.field(default_factory=list)
    shortfalls: list = dataclasses.field(default_factory=list)
    # the paper's stage does not run: its records are empty
    reason: int = 0
    linear_solves: int = 0
    residual_history: list = dataclasses.field(default_factory=list)
    nsf_history: list = dataclasses.field(default_factory=list)
    steps: list = dataclasses.field(default_factory=list)
    target: str = "none (no paper stage on mixed meshes)"
    ghost: str = ""
    solver: str = ""
    linear_solver: str = ""
    timings: dict = dataclasses.field(default_factory=dict)

    def report(self) -> dict:
        """The JSON-ready record of the run."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("coordinates", "mesh", "inverted_at", "timings")}
        mesh = self.mesh
        return fields | {"cells": mesh.num_cells(), "nodes": mesh.num_nodes,
                         "cell_type": "+".join(mesh.cell_names()), "degree": mesh.degree,
                         "inverted_cells_at": self.inverted_at}


def smooth_mixed(mesh, *, method: str = "robust", boundary_displacement=None,
                 in_place: bool = False, petsc_options_prefix: str = "ufl_smooth_",
                 strict: bool = False, paper_options: dict | None = None) -> MixedSmoothResult:
    """Untangle and polish a mixed triangle/quadrilateral mesh, boundary nodes fixed.

    Collective. The contract is ``smooth``'s: a valid input comes out valid and no worse
    (inverted cells, NSF, worst shape, min angle over both cell types), a folded one valid;
    otherwise ``converged=False`` with a ``SmoothingWarning`` (``SmoothingError`` if
    ``strict``).

    Args:
        mesh: a :class:`~ufl_smooth.mixed.MixedMesh` or a file record holding one
            (``ufl_smooth.io.read_mesh`` of a mixed .msh file).
        method: ``robust`` (``paper`` is refused on mixed meshes).
        boundary_displacement: not supported on mixed meshes (ValueError if given).
        in_place: on success, write the result into the parts' ``geometry.x``.
        petsc_options_prefix: options prefix of the stages' SNES.
        strict: raise instead of warning when the run fails.
        paper_options: ``smooth``'s options of the paper's stage, which does not run here:
            ValueError if any differs from its default (it would have no effect).
    """
    from ufl_smooth.smooth import (
        METHODS,
        NOT_IMPROVED,
        _report_failure,
        _robust,
        check_coordinates,
        smooth,
        stepped_back,
    )

    start = time.perf_counter()
    user = getattr(mesh, "mesh", mesh)
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if method == "paper":
        raise ValueError("method='paper' is not available on mixed triangle/quadrilateral "
                         "meshes (no target rule across triangle-quad neighbours); use "
                         "method='robust'")
    if boundary_displacement is not None:
        raise ValueError("boundary_displacement is not supported on mixed meshes yet")
    defaults = inspect.signature(smooth).parameters
    given = [name for name, value in (paper_options or {}).items()
             if not _is_default(value, defaults[name].default)]
    if given:
        raise ValueError(f"{', '.join(given)}: options of the paper's stage, which does not "
                         "run on mixed triangle/quadrilateral meshes")
    field = MixedField(user)
    try:
        for X in field.parts:
            check_coordinates(X)
        meter = MixedQualityMeter(field)
        before = meter()
        x_input = field.x.array.copy()
        contract = before.inverted_cells == 0
        _, stages, after = _robust(field, None, None, meter, before, x_input, contract, None,
                                   petsc_options_prefix,
                                   energies=(untangle_mixed, improve_mixed))
        after = meter()  # and the parts hold the result
        missing = shortfalls(after, before) if contract else (
            [f"{after.inverted_cells} inverted cells"] if after.inverted_cells else [])
        if contract and not missing and stepped_back(stages) and not improved(after, before):
            missing = [NOT_IMPROVED]
        converged = after.inverted_cells == 0 and not missing
        result = MixedSmoothResult(
            coordinates=field.parts, mesh=user.with_positions(field.parts),
            converged=converged, iterations=sum(s["iterations"] for s in stages),
            inverted_cells_before=before.inverted_cells,
            inverted_cells_after=after.inverted_cells, method=method, wall_time_s=0.0,
            inverted_at=meter.inverted_locations() if after.inverted_cells else [],
            quality_before=before.as_dict(), quality_after=after.as_dict(), stages=stages,
            shortfalls=missing, linear_solver=_linear_solver(field.vector.getSize(), "auto")[0])
    finally:
        field.destroy()
    result.wall_time_s = user.comm.allreduce(time.perf_counter() - start, op=MPI.MAX)
    if not converged:
        _report_failure(result, strict)
    elif in_place:
        for part, new in zip(user.parts, result.mesh.parts, strict=True):
            part.geometry.x[:, :2] = new.geometry.x[:, :2]
    return result


def _is_default(value, default) -> bool:
    """Whether an option has its default value (a Function target never has)."""
    return value is default or (isinstance(value, str | int | float) and value == default)
