"""``smooth`` on mixed triangle/quadrilateral meshes.

The stages are those of ``smooth._robust`` (untangle if folded, the paper's method, the w^p
polish, the no-worse check with the polish from the input, the repair and the back-off), run
on a :class:`~ufl_smooth.mixed.MixedField` with :mod:`ufl_smooth.mixed_energy`'s solvers and
:mod:`ufl_smooth.mixed_harmonic`'s paper stage (target rules across triangle-quadrilateral
neighbours, :mod:`ufl_smooth.mixed_target`). A folded input whose result is worse than its
cells away from the folds gets a second start (:mod:`ufl_smooth.mixed_folds`).
``method="paper"`` runs the paper's stage alone.
"""

import dataclasses
import time

import basix
import numpy as np

from ufl_smooth.coordinates import check_partition
from ufl_smooth.mixed import EdgeTags, MixedField, MixedMesh
from ufl_smooth.mixed_energy import improve_mixed, like, untangle_mixed
from ufl_smooth.mixed_folds import (
    AVERAGE_STAGE,
    fold_neighbourhood,
    folded_nodes,
    unfold_by_averaging,
    untangle_near_folds,
    worst_away,
)
from ufl_smooth.mixed_harmonic import solve_harmonic_mixed
from ufl_smooth.mixed_quality import MixedQualityMeter
from ufl_smooth.mixed_sliding import mixed_sliding
from ufl_smooth.mixed_target import part_target
from ufl_smooth.parallel import raise_if_any
from ufl_smooth.target import resolve_ghost
from ufl_smooth.untangle import _linear_solver

# Whether the robust method runs the paper's stage on mixed meshes (DECISIONS.md: measured
# with benchmarks/bench_mixed.py --paper-stage).
ROBUST_PAPER_STAGE = False
# ``smooth``'s defaults of the paper's options
PAPER_DEFAULTS = {"target": "auto", "ghost": "continuous", "delta": None, "solver": "auto",
                  "linear_solver": "auto", "rtol": 1e-6, "max_it": 50, "petsc_options": None,
                  "monitor": None}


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
    # the paper's stage's record (empty when it did not run)
    reason: int = 0
    linear_solves: int = 0
    residual_history: list = dataclasses.field(default_factory=list)
    nsf_history: list = dataclasses.field(default_factory=list)
    steps: list = dataclasses.field(default_factory=list)
    target: str = ""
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
                 sliding=False, facet_tags: EdgeTags | None = None, in_place: bool = False,
                 petsc_options_prefix: str = "ufl_smooth_", strict: bool = False,
                 paper_stage: bool | None = None, **harmonic) -> MixedSmoothResult:
    """Smooth and untangle a mixed triangle/quadrilateral mesh (``smooth``'s methods).

    Collective. The contract is ``smooth``'s: a valid input comes out valid and no worse
    (inverted cells, NSF, worst shape, min angle over both cell types), a folded one valid;
    otherwise ``converged=False`` with a ``SmoothingWarning`` (``SmoothingError`` if
    ``strict``).

    Args:
        mesh: a :class:`~ufl_smooth.mixed.MixedMesh` or a file record holding one
            (``ufl_smooth.io.read_mesh`` of a mixed .msh file).
        method: ``robust`` or ``paper``.
        boundary_displacement: move the boundary nodes by u(x) first (a callable of x with
            shape (3, N) returning (2, N)); they then stay there.
        sliding: ``smooth``'s: in the polish and the back-off the boundary nodes slide along
            the boundary curve (``True``), or those of these 1D physical groups (tag values);
            corners and group junctions stay (:mod:`ufl_smooth.mixed_sliding`). Robust only.
        facet_tags: the 1D groups' edges (default: those of the file ``mesh`` was read from).
        in_place: on success, write the result into the parts' ``geometry.x``.
        petsc_options_prefix: options prefix of the stages' SNES.
        strict: raise instead of warning when the run fails.
        paper_stage: whether the robust method runs the paper's stage (default
            ``ROBUST_PAPER_STAGE``).
        **harmonic: ``smooth``'s options of the paper's method (target, ghost, delta,
            solver, linear_solver, rtol, max_it, petsc_options, monitor); the target is a
            name, its rule per cell type (``auto``: quads ``neighbour``, triangles
            ``equilateral``).
    """
    from ufl_smooth.smooth import (
        ROBUST_POLISH,
        ROBUST_UNTANGLE,
        _robust,
        check_arguments,
        check_coordinates,
        check_sliding,
        finish_run,
    )

    start = time.perf_counter()
    user = getattr(mesh, "mesh", mesh)
    facet_tags = facet_tags if facet_tags is not None else getattr(mesh, "facet_tags", None)
    if facet_tags is not None and not isinstance(facet_tags, EdgeTags):
        raise ValueError("facet_tags of a mixed mesh are its file's 1D groups "
                         "(ufl_smooth.mixed.EdgeTags, read with the mesh), not MeshTags")
    check_sliding(sliding, facet_tags, 2)
    sliding = bool(sliding) if isinstance(sliding, bool | np.bool_) else tuple(sliding)
    if sliding is not False and method == "paper":
        raise ValueError("sliding boundary nodes on mixed meshes are for the robust method; "
                         "method='paper' keeps the boundary fixed")
    use = method == "robust" and (ROBUST_PAPER_STAGE if paper_stage is None else paper_stage)
    given = [name for name, value in harmonic.items()
             if name != "monitor" and not _is_default(value, PAPER_DEFAULTS[name])]
    if method == "robust" and not use and given:
        raise ValueError(f"{', '.join(given)}: options of the paper's stage, which the robust "
                         "method skips on mixed meshes (paper_stage=False); use "
                         "method='paper' or paper_stage=True")
    harmonic = PAPER_DEFAULTS | harmonic
    check_arguments(method, harmonic["solver"], harmonic["rtol"], harmonic["max_it"])
    if not isinstance(harmonic["target"], str):
        raise ValueError("a user target (Function or callable) is not supported on mixed "
                         "meshes; give a target name")
    for name in ("quadrilateral", "triangle"):
        part_target(harmonic["target"], basix.CellType[name])  # refuse a bad name now
    harmonic["ghost"] = resolve_ghost(harmonic["ghost"])
    if boundary_displacement is not None and not callable(boundary_displacement):
        raise ValueError("boundary_displacement on a mixed mesh must be a callable u(x)")
    for part in user.parts:
        check_partition(part, f"{part.basix_cell().name}s")
    field = MixedField(user)
    try:
        for X in field.parts:
            check_coordinates(X)
        meter = MixedQualityMeter(field)
        before = meter()
        x_input = field.x.array.copy()
        if boundary_displacement is not None:
            displace_boundary(field, boundary_displacement)
        contract = before.inverted_cells == 0 and boundary_displacement is None
        slide = None if sliding is False else mixed_sliding(field, facet_tags, sliding)
        if method == "paper":
            run = solve_harmonic_mixed(field, petsc_options_prefix=petsc_options_prefix,
                                       **harmonic)
            stages, after = [], meter()
        else:
            energies = (like(ROBUST_UNTANGLE, untangle_mixed),
                        like(ROBUST_POLISH, improve_mixed),
                        solve_harmonic_mixed)
            run, stages, after = _robust(
                field, None, None, meter, before, x_input, contract, harmonic if use else None,
                petsc_options_prefix, energies=energies, sliding=slide)
            held = any("skipped" in s for s in stages if s["stage"] == "untangle")
            if (before.inverted_cells and boundary_displacement is None and slide is None
                    and not held):  # no start reaches an inversion the boundary holds
                stages, after = _from_the_folds(field, meter, x_input, stages, after,
                                                energies[:2], petsc_options_prefix)
        after = meter()  # and the parts hold the result

        def describe(valid: bool) -> dict:
            field.to_parts()
            return {"coordinates": field.parts, "mesh": user.with_positions(field.parts),
                    "inverted_at": [] if valid else meter.inverted_locations()}

        result = finish_run(
            MixedSmoothResult, field, x_input, run, stages, before, after, contract=contract,
            method=method, strict=strict, start=start, comm=user.comm, describe=describe,
            iterations=sum(s["iterations"] for s in stages), ghost=harmonic["ghost"],
            solver=harmonic["solver"], target=harmonic["target"] if run else "",
            linear_solver=_linear_solver(field.vector.getSize(), "auto")[0])
    finally:
        field.destroy()
    if result.converged and in_place:
        for part, new in zip(user.parts, result.mesh.parts, strict=True):
            part.geometry.x[:, :2] = new.geometry.x[:, :2]
    return result


def _from_the_folds(field: MixedField, meter, x_input, stages: list, after, energies,
                    prefix: str) -> tuple[list, object]:
    """A folded input's second start (:mod:`ufl_smooth.mixed_folds`), kept if it is better.

    Tried when the robust result is worse than the input's cells away from the folds (or
    invalid): unfold by averaging (or untangle near the folds), then ``smooth._robust`` from
    there with the contract against that mesh; kept if valid and of a higher worst shape.
    Returns the stages and X's figures.
    """
    from ufl_smooth.contract import RTOL
    from ufl_smooth.smooth import POLISH_P, POLISH_RTOL, _robust

    result = field.x.array.copy()
    field.x.array[:] = x_input
    free = fold_neighbourhood(field)
    if not after.inverted_cells and after.worst_shape >= worst_away(field, free):
        field.x.array[:] = result
        return stages, after
    more, start = [], meter()
    if field.mesh.degree == 1:
        clock = time.perf_counter()
        start = unfold_by_averaging(field, meter, folded_nodes(field))
        more.append({"stage": AVERAGE_STAGE, "time_s": time.perf_counter() - clock,
                     "converged": not start.inverted_cells, "iterations": 0,
                     **start.as_dict()})
    if start.inverted_cells:
        field.x.array[:] = x_input
        local, start = untangle_near_folds(field, meter, *energies, free, prefix, POLISH_P,
                                           POLISH_RTOL)
        more.append(local)
    figures = start
    if not start.inverted_cells:
        _, tail, figures = _robust(field, None, None, meter, start, field.x.array.copy(),
                                   True, None, prefix, energies=energies)
        more += tail
    better = not figures.inverted_cells and (
        after.inverted_cells or figures.worst_shape > after.worst_shape + RTOL * abs(
            after.worst_shape))
    if not better:
        field.x.array[:] = result
    return [*stages, *({**s, "stage": f"second start: {s['stage']}", "kept": better}
                       for s in more)], figures if better else meter()


def displace_boundary(field: MixedField, displacement) -> None:
    """Move the field's boundary nodes (mid-edge nodes included) by ``displacement(x)``."""
    lo, hi = field.owned
    x = field.x.array.reshape(-1, 2).copy()
    fixed = np.flatnonzero(field.mesh.fixed[lo:hi])
    points = np.zeros((3, len(fixed)))
    points[:2] = x[fixed].T
    u = np.asarray(displacement(points), dtype=float)[:2]
    raise_if_any(field.comm, None if np.all(np.isfinite(u))
                 else "the boundary displacement is NaN or infinite somewhere")
    x[fixed] += u.T
    field.x.array[:] = x.ravel()
    field.to_parts()


def _is_default(value, default) -> bool:
    """Whether an option has its default value (a Function target never has)."""
    return value is default or (isinstance(value, str | int | float) and value == default)
