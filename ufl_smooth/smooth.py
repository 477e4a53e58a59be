"""The user-facing entry point: ``smooth(mesh, ...) -> SmoothResult``.

Two methods. ``paper``: the paper's method alone (:mod:`ufl_smooth.harmonic`). ``robust``
(the default) keeps the paper's method as its middle stage and adds what makes it safe on
the meshes users have (:mod:`ufl_smooth.untangle`):

1. untangle, if the start is folded (a folded input, or one whose boundary was moved):
   Garanzha et al.'s regularised barrier, until no cell is inverted;
2. the paper's method from there; its result is kept only if it converged unfolded. As the
   polish's start it stops at ``PAPER_START_RTOL`` (at an unfolded iterate), and it is
   continued to ``rtol`` where its result is what the run returns; it is given up where it
   heads for a folded result (:func:`paper_stop`);
3. polish: minimise the sum of w^p (Eq. 45's density to a power, with a barrier), which
   cannot fold a cell and lifts the worst ones; a polish that lowers the worst cell after
   all is undone, and none runs where nothing is left to lift (:func:`polish_needless`);
4. check the contract (:mod:`ufl_smooth.contract`) against a valid input: if a polish left
   a few cells worse, their free nodes are moved to lift them (:mod:`ufl_smooth.lift`, 2D
   meshes of degree 1); if the result is still worse anywhere, the polish is tried from the
   input itself (and lifted), then the cells made worse get
   the input's nodes back and the rest is polished with them held (:func:`repair`), in 3D
   then the NSF itself is minimised from the input (:mod:`ufl_smooth.winslow`), and
   then X steps back along the line to the input until it is no worse (:func:`back_off`).
"""

import dataclasses
import functools
import time
import warnings
from collections.abc import Callable, Collection

import dolfinx
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth import local_polish
from ufl_smooth.contract import RTOL, MeshQuality, QualityMeter, improved, shortfalls
from ufl_smooth.coordinates import (
    boundary_condition,
    boundary_dofs,
    check_mesh,
    check_partition,
    coordinate_function,
    held_dofs,
    held_nodes,
    mesh_with_coordinates,
    planar_mesh,
)
from ufl_smooth.harmonic import HarmonicRun, solve_harmonic
from ufl_smooth.lift import cell_dofs, lift, liftable, worse_cells
from ufl_smooth.options import SOLVERS
from ufl_smooth.parallel import any_rank, mark_shared, raise_if_any
from ufl_smooth.quality import (
    cell_centres,
    collapsed_cells,
    gather_points,
    held_bounds,
    held_inversions,
    inverted_locations,
)
from ufl_smooth.sliding import SlidingBoundary
from ufl_smooth.target import (
    RENAMED_TARGETS,
    canonical_name,
    mesh_orientation,
    resolve_ghost,
    resolve_target,
)
from ufl_smooth.untangle import improve, untangle
from ufl_smooth.winslow import minimise_nsf

METHODS = ("robust", "paper")
# The polish serves the worst cells, not an exact minimiser: a loose stop (fewer Newton steps
# at the same worst cell on the random Delaunay, horseshoe and annulus grids).
POLISH_RTOL = 1e-3
# The polish's exponent: p = 16 beat p = 8 on every corpus mesh tried (worst cell of the
# two-surface Delaunay mesh 0.758 -> 0.788, t11 0.501 -> 0.532, recombined channel 0.639 ->
# 0.686); p = 32 was worse on quadrilaterals (t11 0.407, U grid 0.533).
POLISH_P = 16.0
# The polish is skipped where the worst cell's shape is 1 to the contract's tolerance: every
# cell is ideal by the polish's measure, and nothing it finds counts as better (the perturbed
# squares after the paper's stage, 1 - 9e-10 at 1e4 cells, and the hexahedral cube: 6-7
# Newton steps, a third to two thirds of the run).
POLISH_IDEAL = RTOL
# The polish is skipped where corners the boundary holds cap the worst cell and the smallest
# angle within this (relative) of where they are: the folded swans' worst cells after the
# paper's stage have a held corner at 19.3, 19.0 and 18.9 degrees (the swan 41's worst corner,
# 161.1 degrees at a boundary node, can gain 5e-4 before that caps it). Their polishes took 8,
# 9 and 13 Newton steps, gained nothing and raised the NSF (907 -> 968 on the swan 21).
POLISH_HELD_GAIN = 5e-3
# The robust default's energy stages stop when their purpose is served, not at the minimiser
# (``benchmarks/bench_folded.py --corpus``, 44 meshes: 2,902 Newton steps in all before,
# 2,298 after, the worst cells equal to 1e-4): the untangling at the first valid iterate,
# with at most 3 Newton steps per barrier parameter (more updates of eps, each cheaper); the
# polish after two stages of its continuation in p that lower the worst cell (the swans: 60,
# 39, 36 steps to a result that was then undone; now 15, 16, 17).
ROBUST_UNTANGLE = functools.partial(untangle, max_it=3, until_valid=True)
# Where a polish follows, the paper's stage is its start, and the polish moves every node: the
# stage stops at this relative residual (or at the user's rtol where that is looser), at an
# iterate ``polish_start`` accepts. It is continued to rtol where its result is what the run
# returns (the polish skipped or undone; DECISIONS.md "The paper's stage as the polish's
# start").
PAPER_START_RTOL = 1e-2
# The robust default keeps the paper stage's result only if it is unfolded, so the stage is
# given up at a folded iterate that is within PAPER_START_RTOL of the solution, or after this
# many Newton steps (the kept stages of ``bench_folded.py --corpus --quick`` took at most 6;
# DECISIONS.md "A paper stage headed for a folded result is given up").
PAPER_FOLDED_AFTER = 10
# It is also given up at the second of two folded iterates in a row, the second within this
# relative residual: no stage whose result was kept had two (the full and quick corpora; the
# DFG quads with a moved hole, kept, fold at 8e-2, 3e-2 and 1e-2 with valid iterates between;
# DECISIONS.md "Two folded iterates in a row give a paper stage up").
PAPER_REFOLDED_RTOL = 1e-1
PAPER_GIVEN_UP = PETSc.SNES.ConvergedReason.DIVERGED_FUNCTION_DOMAIN  # the stage's reason then
ROBUST_POLISH = functools.partial(improve, watch_worst=True)


REPAIR_STAGE, BACK_OFF_STAGE = "put back the cells made worse", "back off towards the input"
LIFT_STAGE = "lift the cells made worse"
NSF_STAGE = "minimise the NSF from the input"
HELD_INVERSIONS = ("inverted at a corner whose edges' nodes are all held: no placement of the "
                   "other nodes untangles them (remesh, or move those boundary nodes)")
WORST_HELD = "worst cell held by the boundary"
NOT_IMPROVED = ("no placement better than the input by more than the contract's tolerance "
                "was found; the input is returned")


class SmoothingError(RuntimeError):
    """A run that did not give a valid, converged mesh (``smooth(..., strict=True)``)."""


class SmoothingWarning(RuntimeWarning):
    """Warned when a run did not give a valid, converged mesh (the default)."""


@dataclasses.dataclass
class SmoothResult:
    """What ``smooth`` returns: the smoothed positions, a new mesh and the solve record.

    ``mesh`` shares the input's topology (so its cell and facet tags stay valid); only the
    node positions differ: ``mesh.geometry.x`` in the input's node order. ``converged`` means
    valid and, for a valid input with a fixed boundary, no worse (``shortfalls`` says where
    it is worse otherwise). The residual, NSF and step histories are those of the paper's
    method's stage, and so is ``reason`` (its SNES reason; ``PAPER_GIVEN_UP`` where the
    robust default gave the stage up, :func:`paper_stop`).
    """

    coordinates: dolfinx.fem.Function
    mesh: dolfinx.mesh.Mesh
    converged: bool
    reason: int
    iterations: int
    linear_solves: int
    residual_history: list[float]
    nsf_history: list[float]
    steps: list[str]
    inverted_cells_before: int
    inverted_cells_after: int
    target: str
    ghost: str
    solver: str
    method: str
    wall_time_s: float
    timings: dict = dataclasses.field(default_factory=dict)
    linear_solver: str = ""
    inverted_at: list = dataclasses.field(default_factory=list)
    quality_before: dict = dataclasses.field(default_factory=dict)
    quality_after: dict = dataclasses.field(default_factory=dict)
    stages: list = dataclasses.field(default_factory=list)
    shortfalls: list = dataclasses.field(default_factory=list)

    def report(self) -> dict:
        """The JSON-ready record of the run."""
        mesh = self.mesh
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("coordinates", "mesh", "inverted_at", "reason", "timings")}
        steps = ["start", *self.steps]
        return fields | {
            "snes_reason": self.reason,
            "cells": mesh.topology.index_map(mesh.topology.dim).size_global,
            "nodes": mesh.geometry.index_map().size_global,
            "cell_type": mesh.basix_cell().name,
            "degree": mesh.geometry.cmaps[0].degree,
            "timings_s": self.timings,
            "inverted_cells_at": self.inverted_at,
            "iterations_table": [
                {"iteration": k, "residual": r, "nsf": q,
                 "step": steps[k] if k < len(steps) else self.solver}
                for k, (r, q) in enumerate(zip(self.residual_history, self.nsf_history,
                                               strict=True))
            ],
        }


def check_arguments(method: str, solver: str, rtol: float, max_it: int) -> None:
    """ValueError for option values the CLI would refuse too."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose from {', '.join(SOLVERS)}")
    if not (np.isfinite(rtol) and rtol > 0):
        raise ValueError(f"rtol must be positive, got {rtol}")
    if int(max_it) != max_it or max_it < 1:
        raise ValueError(f"max_it must be an integer of at least 1, got {max_it}")


def check_sliding(sliding, facet_tags, tdim: int) -> None:
    """ValueError for a sliding request the solvers cannot serve."""
    if isinstance(sliding, str) or not isinstance(sliding, bool | np.bool_ | Collection):
        raise ValueError(f"sliding must be True, False or facet tag values, got {sliding!r}")
    if not isinstance(sliding, Collection) and not sliding:
        return
    if tdim != 2:
        raise ValueError("sliding boundary nodes are available for 2D meshes only")
    if isinstance(sliding, Collection) and facet_tags is None:
        raise ValueError("sliding by facet tag values needs facet_tags (in a file: 1D physical "
                         "groups)")
    if isinstance(sliding, Collection) and not all(
            isinstance(v, int | np.integer) for v in sliding):
        raise ValueError(f"sliding's facet tag values must be integers, got {sliding!r}")
    if facet_tags is not None and getattr(facet_tags, "dim", None) != 1:
        raise ValueError("facet_tags must be a MeshTags of the mesh's facets (dimension 1)")


def check_coordinates(X: dolfinx.fem.Function) -> None:
    """ValueError on every rank for NaN or infinite nodes, or cells of zero area on any rank."""
    comm = X.function_space.mesh.comm
    raise_if_any(comm, None if np.all(np.isfinite(X.x.array))
                 else "node coordinates contain NaN or infinity")
    collapsed = collapsed_cells(X)
    if count := comm.allreduce(len(collapsed)):
        # The first node of one such cell, from whichever rank owns it.
        gdim = X.function_space.mesh.geometry.dim
        first = X.x.array.reshape(-1, gdim)[X.function_space.dofmap.list[collapsed[:1], 0]]
        (point,) = gather_points(comm, first, 1)
        raise ValueError(f"{count} cells of zero {'area' if gdim == 2 else 'volume'} "
                         f"(coincident nodes), one at {_point(point, '.6g')}")


def _point(point, spec: str) -> str:
    """``(x, y)`` or ``(x, y, z)`` formatted with ``spec``."""
    return "(" + ", ".join(format(v, spec) for v in point) + ")"


def displace_boundary(X: dolfinx.fem.Function, displacement) -> None:
    """Move X's boundary nodes (mid-edge nodes included) by ``displacement``.

    ``displacement`` is a callable ``u(x)`` (x of shape (3, N), as for
    ``Function.interpolate``, returning (2, N) or (3, N)) or a vector Function on the mesh.
    """
    u = dolfinx.fem.Function(X.function_space)
    if isinstance(displacement, dolfinx.fem.Function):
        u.interpolate(displacement)
    else:
        gdim = X.function_space.mesh.geometry.dim
        u.interpolate(lambda x: np.asarray(displacement(x), dtype=float)[:gdim])
    dofs = boundary_dofs(X)
    raise_if_any(X.function_space.mesh.comm, None if np.all(np.isfinite(u.x.array[dofs]))
                 else "the boundary displacement is NaN or infinite somewhere")
    X.x.array[dofs] += u.x.array[dofs]


def _stage(name: str, start: float, record, X_quality: MeshQuality, **more) -> dict:
    return {"stage": name, "time_s": time.perf_counter() - start,
            "converged": bool(record.converged), "iterations": record.iterations,
            "linear_solves": record.linear_solves, **X_quality.as_dict(), **more}


def held_inversion_note(X, bcs: list, orientation: np.ndarray) -> str | None:
    """Cells inverted where the held nodes fix det J, and where (collective), or None.

    No untangling can reach them (``quality.held_inversions``). A mixed mesh's field
    (``bcs`` None) holds the whole mesh's boundary; each of its parts is checked.
    """
    if isinstance(X, dolfinx.fem.Function):
        parts, comm = [(X, held_nodes(X, bcs), orientation)], X.function_space.mesh.comm
    else:
        from ufl_smooth.mixed import node_indices

        X.to_parts()
        parts, comm = [(part, X.mesh.fixed[node_indices(part)], o)
                       for part, o in zip(X.parts, X.orientations, strict=True)], X.comm
    found = [(part, held_inversions(part, held, o)) for part, held, o in parts]
    if not (count := comm.allreduce(sum(len(cells) for _, cells in found))):
        return None
    centres = np.concatenate([cell_centres(part, cells[:3]) for part, cells in found])
    places = ", ".join(_point(p, ".4g") for p in gather_points(comm, centres, 3))
    return f"{count} cell{'s' if count > 1 else ''}, at {places}, {HELD_INVERSIONS}"


def _robust(X, bcs, orientation, meter, before: MeshQuality, x_input, contract: bool,
            harmonic: dict | None, prefix: str,
            energies: tuple = (ROBUST_UNTANGLE, ROBUST_POLISH),
            sliding: SlidingBoundary | None = None, polish: str = "global",
            ) -> tuple[HarmonicRun | None, list, MeshQuality]:
    """Stages 1-4 of the robust method (module docstring); X holds the result.

    ``energies`` are the untangle and polish solvers, and optionally the paper's stage's
    (``ufl_smooth.mixed_energy``'s and ``mixed_harmonic``'s for a mixed mesh, whose X is a
    ``MixedField``); ``harmonic=None`` skips the paper's stage.
    With ``sliding``, the polish and the back-off move the boundary nodes along the boundary
    (the untangling and the paper's stage hold them). ``polish="local"``: the polish of a
    region around the poor cells only (:mod:`ufl_smooth.local_polish`). Returns the paper's
    run (``None`` if untangling failed or it was skipped), the stages and X's figures.
    """
    untangle_stage, improve_stage, *paper = energies  # a third: the paper's stage's solver
    paper_stage = paper[0] if paper else solve_harmonic
    polish_bcs = bcs if sliding is None else sliding.bcs
    slid = {} if sliding is None else {"sliding_nodes": sliding.num_sliding}
    polish_options = {} if sliding is None else {"sliding": sliding}
    stages, figures = [], meter()  # ``figures`` always measures the X of the moment
    run = None
    if figures.inverted_cells and (held := held_inversion_note(X, bcs, orientation)):
        stages.append({"stage": "untangle", "time_s": 0.0, "converged": False,
                       "iterations": 0, "skipped": held, **figures.as_dict()})
        return None, stages, figures
    if figures.inverted_cells:
        start = time.perf_counter()
        record = untangle_stage(X, bcs, orientation,
                                petsc_options_prefix=f"{prefix}untangle_")
        figures = meter()
        stages.append(_stage("untangle", start, record, figures, solves=record.solves))
        if record.inverted_cells:
            return None, stages, figures
    if harmonic is not None:
        valid, valid_figures = X.x.array.copy(), figures
        start = time.perf_counter()
        run = paper_stage(X, bcs, orientation, petsc_options_prefix=prefix,
                          stop_rule=paper_stop(meter, harmonic["rtol"]), **harmonic)
        figures = meter()
        stages.append(_stage("paper", start, run, figures, kept=run.converged,
                             given_up=run.reason == PAPER_GIVEN_UP))
        if not run.converged:
            X.x.array[:], figures = valid, valid_figures

    def stopped_early() -> bool:
        """Whether the paper's result is its stage's early stop (above rtol, not at atol)."""
        return run is not None and run.converged and (
            run.reason != PETSc.SNES.ConvergedReason.CONVERGED_FNORM_ABS
            and run.residual_history[-1] > harmonic["rtol"] * run.residual_history[0])

    def finished(figures: MeshQuality) -> MeshQuality:
        """X's figures, the paper's stage first continued to rtol if X is its result."""
        nonlocal run
        if not stopped_early():
            return figures
        start, stopped, loose = time.perf_counter(), run, (X.x.array.copy(), figures)
        run = _continued(run, X, bcs, orientation, paper_stage, prefix, harmonic)
        figures = meter()
        stages.append(_stage("paper continued", start, run, figures, kept=run.converged,
                             iterations=run.iterations - stopped.iterations))
        if not run.converged:  # folded further on: the valid stop stays
            run, figures = stopped, loose[1]
            X.x.array[:] = loose[0]
        return figures
    # Where no stage has moved X, the polish from the result is the polish from the input:
    # it is not undone (that would hand back the input as a success), nor run twice.
    comm = X.comm if hasattr(X, "comm") else X.function_space.mesh.comm

    def at_input() -> bool:
        """Whether X holds the input's positions on every rank (collective)."""
        return not any_rank(comm, not np.array_equal(X.x.array, x_input))

    from_input = contract and at_input()
    sources = ["result", "input"] if contract and not from_input else ["result"]
    # A polish that ends where it began after a discarded paper stage: the input is not a
    # fixed point of the paper's method, nor of Eq. 45 (random domain 161: its polish stops
    # at a held worst cell with its start best at p = 16); the NSF stage below is next.
    discarded, handed_back = run is not None and not run.converged, False
    # Against an input whose cells are all within POLISH_HELD_GAIN of ideal (the boundary
    # layer's annular sectors: worst 0.9997 at 1e3 cells) only a result as near ideal holds
    # the contract. The polish of one further off did not get there (the boundary layer at
    # 1e5 cells: 18 Newton steps, 0.765 -> 0.882), so only the polish from the input runs.
    near_ideal = 1.0 - POLISH_HELD_GAIN
    if len(sources) == 2 and before.worst_shape >= near_ideal > figures.worst_shape:
        sources = ["input"]
    rejected = None  # the last polished placement the contract rejected, and its figures
    for source in sources:
        if source == "input":  # only with the contract: the input is valid and unmoved
            X.x.array[:], figures = x_input, before
        start_figures, start_x = figures, X.x.array.copy()
        start = time.perf_counter()
        if skipped := polish_needless(X, polish_bcs, orientation, figures,
                                      moved=not from_input):
            stages.append({"stage": f"polish from the {source}", "time_s": 0.0,
                           "converged": True, "iterations": 0, "skipped": skipped,
                           **figures.as_dict(), **slid})
            if source == "result":
                figures = finished(figures)
            if not contract or not shortfalls(figures, before):
                return run, stages, figures
            continue
        record = local_polish.polish(improve_stage, X, polish_bcs, orientation,
                                     local=polish == "local",
                                     before_worst=before.worst_shape, p=POLISH_P,
                                     rtol=POLISH_RTOL, petsc_options_prefix=f"{prefix}improve_",
                                     **polish_options)
        figures = meter()
        # The polish lowers the energy, not always the worst cell (the swans: 0.331 -> 0.315);
        # from the input, the back-off below keeps what it can.
        undone = (source != "input" and not from_input
                  and bool(figures.worst_shape < start_figures.worst_shape))
        if undone:
            X.x.array[:], figures = start_x, start_figures
        stages.append(_stage(f"polish from the {source}", start, record, figures, undone=undone,
                             exponents=record.exponents, **slid,
                             **local_polish.region_of(record)))
        if undone:
            figures = finished(figures)
        if source == "input" and rejected is not None and at_input():
            # no iterate beat the input: that is the rejected smoothing ending at the input,
            # not a fixed point; the steps back below start from the rejected placement
            X.x.array[:], figures = rejected
            break
        if handed_back := from_input and discarded and at_input():
            break
        if not contract or not shortfalls(figures, before):
            return run, stages, figures
        if liftable(X, figures, before):
            start, polished = time.perf_counter(), X.x.array.copy()
            held = held_nodes(X, bcs)
            moved = lift(X, orientation, before, held)
            lifted = meter()
            kept = not shortfalls(lifted, before) and improved(lifted, before)
            stages.append({"stage": LIFT_STAGE, "time_s": time.perf_counter() - start,
                           "converged": kept, "iterations": 0, "nodes_moved": moved,
                           **lifted.as_dict()})
            if kept:
                return run, stages, lifted
            X.x.array[:] = polished
        if source != "input":
            rejected = X.x.array.copy(), figures
        if source == "result" and stopped_early():
            # The polish's end depends on its start (the engine at 1e6 cells: 0.7011 from the
            # stop at 1e-2, 0.70709 from the stage at rtol; the input's 0.70711), so before
            # the input, the polish from the paper's stage continued to rtol.
            polished = X.x.array.copy(), figures
            X.x.array[:] = start_x
            figures = finished(start_figures)
            if stopped_early():  # the continuation folded: the first polish's end again
                X.x.array[:], figures = polished
            else:
                sources.insert(1, "continued result")
    if sliding is None and not handed_back:  # one cell type or a mixed field
        start, polished = time.perf_counter(), X.x.array.copy()
        figures, nodes, iterations = repair(X, x_input, orientation, before, meter, bcs,
                                            improve_stage, f"{prefix}repair_")
        kept = not shortfalls(figures, before) and improved(figures, before)
        stages.append({"stage": REPAIR_STAGE, "converged": kept,
                       "time_s": time.perf_counter() - start, "iterations": iterations,
                       "nodes_put_back": nodes, **figures.as_dict()})
        if kept:
            return run, stages, figures
        X.x.array[:] = polished
    if isinstance(X, dolfinx.fem.Function) and (
            handed_back or X.function_space.mesh.topology.dim == 3):
        # In 3D the polish's w is not Eq. 45's density (in 2D its p = 1 stage is): minimise
        # the contract's NSF itself from the input (ufl_smooth.winslow: the extruded plate);
        # in 2D where the polish handed the input back
        start, polished = time.perf_counter(), X.x.array.copy()
        X.x.array[:] = x_input
        record = minimise_nsf(X, bcs, orientation, petsc_options_prefix=f"{prefix}nsf_")
        figures = meter()
        kept = not shortfalls(figures, before) and improved(figures, before)
        stages.append(_stage(NSF_STAGE, start, record, figures, kept=kept))
        if kept:
            return run, stages, figures
        X.x.array[:] = polished
    start = time.perf_counter()
    step = back_off(X, x_input, meter, before, sliding)
    figures = meter()
    stages.append({"stage": BACK_OFF_STAGE, "time_s": time.perf_counter() - start,
                   "converged": step > 0, "iterations": 0, "step": step, **figures.as_dict()})
    return run, stages, figures


def paper_stop(meter: QualityMeter, rtol: float) -> Callable[[int, float], int]:
    """The robust default's early end of its paper stage (``solve_harmonic``'s ``stop_rule``).

    At an iterate whose relative residual is at most ``PAPER_START_RTOL`` (where that is
    looser than ``rtol``), or from the ``PAPER_FOLDED_AFTER``-th on: give up (the reason
    ``PAPER_GIVEN_UP``) if a cell is inverted, as the result would be discarded; stop,
    converged, if :func:`polish_start` accepts it. Give up too at a folded iterate within
    ``PAPER_REFOLDED_RTOL`` that follows a folded one. Collective (``meter`` is).
    """
    start_rtol = PAPER_START_RTOL if PAPER_START_RTOL > rtol else 0.0
    folded = [False]  # at the iterate before

    def rule(iteration: int, relative: float) -> int:
        folded_before, folded[0] = folded[0], meter.inverted_cells() > 0
        if folded[0] and (folded_before and relative <= PAPER_REFOLDED_RTOL
                          or relative <= start_rtol or iteration >= PAPER_FOLDED_AFTER):
            return PAPER_GIVEN_UP
        if relative <= start_rtol and polish_start(meter()):
            return PETSc.SNES.ConvergedReason.CONVERGED_FNORM_RELATIVE
        return 0

    return rule


def polish_start(figures: MeshQuality) -> bool:
    """Whether the paper's stage may stop early at X (figures) as the polish's start.

    Not at a folded iterate (the stage is judged at its rtol), nor within
    ``POLISH_HELD_GAIN`` of ideal: there the paper's own last steps end the work sooner than
    the polish's five stages (the perturbed squares at 1e5 cells stopped at a worst cell of
    0.9995, then took 4 polish steps where the paper's stage needed 2 more).
    """
    return not figures.inverted_cells and figures.worst_shape < 1.0 - POLISH_HELD_GAIN


def _continued(run: HarmonicRun, X, bcs, orientation, paper_stage, prefix: str,
               harmonic: dict) -> HarmonicRun:
    """The paper's stage, stopped at ``PAPER_START_RTOL``, continued from X to the user's rtol.

    One record: the histories go on from ``run``'s (the NSF still relative to the first
    start), the counts and times are summed, and the user's monitor sees the iterations
    numbered on. The caller has checked that ``run`` stopped above the user's rtol.
    """
    first, last = run.residual_history[0], run.residual_history[-1]
    done, scale, monitor = run.iterations, run.nsf_history[-1], harmonic["monitor"]

    def numbered_on(iteration: int, fnorm: float, nsf: float, inverted: int) -> None:
        if iteration:  # iteration 0 is where the monitor last saw the stage
            monitor(done + iteration, fnorm, nsf * scale, inverted)

    more = paper_stage(X, bcs, orientation, petsc_options_prefix=prefix,
                       **(harmonic | {"rtol": harmonic["rtol"] * first / last,
                                      "monitor": numbered_on if monitor else None}))
    timings = {key: run.timings.get(key, 0.0) + more.timings.get(key, 0.0)
               for key in run.timings | more.timings}
    return dataclasses.replace(
        more, iterations=done + more.iterations,
        linear_solves=run.linear_solves + more.linear_solves,
        residual_history=run.residual_history + more.residual_history[1:],
        nsf_history=run.nsf_history + [nsf * scale for nsf in more.nsf_history[1:]],
        steps=run.steps + more.steps, timings=timings)


def polish_needless(X, bcs: list, orientation, figures: MeshQuality,
                    moved: bool = True) -> str | None:
    """Why the polish cannot better X's worst cell and smallest angle, or None (collective).

    The polish is judged by these two (it is undone where it lowers the worst cell), and it
    raises the NSF. Nothing is left for it where every cell is ideal to the contract's
    tolerance, or where corners the boundary holds (``quality.held_bounds``; 2D meshes of one
    cell type) leave neither figure more than ``POLISH_HELD_GAIN`` to gain. That second rule
    needs a stage to have ``moved`` X: from the input itself the polish may still lower the
    NSF, and a skip would hand the input back as a success.
    """
    if figures.worst_shape >= 1.0 - POLISH_IDEAL:
        return "cells ideal"
    if moved and isinstance(X, dolfinx.fem.Function):
        held = held_dofs(X, bcs).reshape(-1, X.function_space.dofmap.bs).all(axis=1)
        shape, angle = held_bounds(X, held, orientation)
        gain = 1.0 + POLISH_HELD_GAIN
        if shape <= figures.worst_shape * gain and angle <= figures.min_angle_deg * gain:
            return WORST_HELD
    return None


def stepped_back(stages: list) -> bool:
    """Whether the contract rejected the polished result (repair or back-off ran).

    An input the stages leave unchanged (a fixed point: a uniform grid) is already smooth;
    only a rejected smoothing that ends at the input is a failure.
    """
    return bool(stages) and stages[-1]["stage"] in (REPAIR_STAGE, BACK_OFF_STAGE)


def put_back_worse_cells(X: dolfinx.fem.Function, x_input: np.ndarray, orientation,
                         before: MeshQuality, max_rounds: int = 100) -> np.ndarray:
    """Put the input's positions back at the nodes of every cell worse than the input's worst.

    A cell whose nodes are all put back is the input's cell again; its neighbours may then be
    worse, and are put back in the next round (the set only grows, so at worst X = input).
    Worse: as :func:`~ufl_smooth.lift.worse_cells` says. After ``max_rounds`` rounds
    (a spread over the whole mesh: about 60 rounds on the engine grid at 10,000 cells, each a pass
    over all cells) all nodes are put back. Returns which local nodes (ghosts too) were put
    back.
    """
    V = X.function_space
    dofs, marks = cell_dofs(V), dolfinx.fem.Function(V)
    for _ in range(max_rounds):
        worse = worse_cells(X, orientation, before)
        if not any_rank(V.mesh.comm, bool(worse.any())):
            break
        back = mark_shared(marks, dofs[worse].ravel())  # a node worse on any rank
        X.x.array[back] = x_input[back]
    else:
        marks.x.array[:], X.x.array[:] = 1.0, x_input
    return marks.x.array.reshape(-1, V.dofmap.bs)[:, 0] > 0


def repair(X, x_input, orientation, before: MeshQuality, meter: QualityMeter, bcs: list,
           polish, prefix: str, rounds: int = 3) -> tuple[MeshQuality, int, int]:
    """Put back the cells made worse, then polish the others with those held; repeat.

    Where a polish lowered a few cells below the input's worst (a 45-degree corner cell at
    44.99 degrees), putting their nodes back keeps the gain elsewhere, and a polish with them
    held smooths the seam that leaves. X is a Function, or a mixed mesh's ``MixedField``
    (``bcs`` then ``None``: the field holds its boundary). Returns X's figures, the nodes put
    back and the polishes' Newton steps.
    """
    mixed = not isinstance(X, dolfinx.fem.Function)
    comm = X.comm if mixed else X.function_space.mesh.comm
    back = np.zeros(len(X.x.array) // (2 if mixed else X.function_space.dofmap.bs), dtype=bool)
    iterations = 0
    for k in range(rounds):
        if mixed:
            from ufl_smooth.mixed_repair import put_back_worse_cells_mixed

            back |= put_back_worse_cells_mixed(X, x_input, before)
        else:
            back |= put_back_worse_cells(X, x_input, orientation, before)
        figures = meter()
        # No cell worse than the input's worst: the shortfall is the whole mesh's NSF, which
        # a polish with nothing held would only repeat (the back-off is next).
        nothing_back = not any_rank(comm, bool(back.any()))
        if (nothing_back or k == rounds - 1 or figures.inverted_cells
                or not shortfalls(figures, before)):
            break
        options = {"p": POLISH_P, "rtol": POLISH_RTOL, "petsc_options_prefix": prefix}
        if mixed:  # the nodes put back held with the boundary
            iterations += polish(X, None, None, held=back, **options).iterations
            continue
        fixed = dolfinx.fem.Function(X.function_space)
        fixed.x.array[:] = X.x.array
        held = dolfinx.fem.dirichletbc(fixed, np.flatnonzero(back).astype(np.int32))
        iterations += polish(X, [*bcs, held], orientation, **options).iterations
    owned = len(back) if mixed else X.function_space.dofmap.index_map.size_local
    return figures, comm.allreduce(int(np.count_nonzero(back[:owned])), op=MPI.SUM), iterations


def back_off(X, x_input: np.ndarray, meter: QualityMeter, before: MeshQuality,
             sliding: SlidingBoundary | None = None) -> float:
    """Put X at input + t (X - input) for the largest t = 2^-k (k < 20) that is no worse.

    The figures of the contract are continuous in t and the input itself is no worse, so a
    small enough step is found unless the input is at a kink of a figure (returned as t = 0,
    X = input). Sliding nodes step along their curve (``SlidingBoundary.blend``).
    """
    result = X.x.array.copy()
    for k in range(1, 20):
        X.x.array[:] = (x_input + 0.5**k * (result - x_input) if sliding is None
                        else sliding.blend(x_input, result, 0.5**k))
        if not shortfalls(meter(), before):
            return 0.5**k
    X.x.array[:] = x_input
    return 0.0


def _is_mixed(mesh) -> bool:
    from ufl_smooth.mixed import MixedMesh

    return isinstance(getattr(mesh, "mesh", mesh), MixedMesh)


def smooth(
    mesh,
    *,
    method: str = "robust",
    target: str | dolfinx.fem.Function | Callable = "auto",
    ghost: str = "continuous",
    solver: str = "auto",
    linear_solver: str = "auto",
    rtol: float = 1e-6,
    max_it: int = 50,
    delta: float | None = None,
    boundary_displacement=None,
    sliding: bool | Collection[int] = False,
    facet_tags=None,
    in_place: bool = False,
    petsc_options: dict | None = None,
    petsc_options_prefix: str = "ufl_smooth_",
    monitor: Callable[[int, float, float, int], None] | None = None,
    strict: bool = False,
    boundary: str | None = None,
    polish: str = "global",
) -> SmoothResult:
    """Smooth and untangle a 2D or 3D mesh: Hansen et al.'s method with a robust quality layer.

    Every rank must call it (it is collective); an error raised on one rank is raised on all.

    Args:
        mesh: a triangle or quadrilateral mesh (any degree) or a gmsh ``MeshData``, gdim 2 or
            gdim 3 with all z equal, or a tetrahedron or hexahedron mesh (degree 1 or 2),
            ghosted by shared facets in parallel; or a mixed triangle/quadrilateral
            ``ufl_smooth.mixed.MixedMesh`` (robust method only, see
            :func:`ufl_smooth.mixed_smooth.smooth_mixed`). It is not modified unless
            ``in_place``.
        method: ``robust`` (untangle, the paper's method, polish, no-worse check) or
            ``paper`` (the paper's method alone).
        target: the paper's target rule: ``auto``, ``neighbour``, ``paper-triangle``,
            ``equilateral``, ``orthogonal``, ``current``, a DG0 2x2 tensor Function, or a
            callable ``f(X) -> Function``.
        ghost: ghost centre rule for boundary cells: ``continuous``, ``normal``, ``spacing``.
        solver: ``auto`` (Picard/Newton switch), ``newton`` or ``picard``.
        linear_solver: ``auto`` (by problem size), ``lu`` (MUMPS) or ``krylov`` (GMRES with
            :class:`~ufl_smooth.preconditioner.PicardSquared` for Newton, CG + GAMG for a
            linear problem); see :func:`~ufl_smooth.options.linear_solver_options`.
        rtol: the paper's method stops when ||F|| / ||F0|| <= rtol. In the robust default,
            where a polish follows, its stage stops sooner (``PAPER_START_RTOL``) and is
            continued to rtol only where its result is returned.
        max_it: iteration limit of the paper's method.
        delta: ghost spacing for ``ghost="spacing"`` (default: mean boundary cell width).
        boundary_displacement: move the boundary nodes by u(x) first (a callable of x with
            shape (3, N) returning (2, N), or a vector Function); they then stay there.
        sliding: boundary nodes slide along the boundary curve, in the polish (``robust``)
            or in the paper's method (``paper``): corners (turn >
            ``sliding.CORNER_ANGLE_DEG``) and nodes where two facet tags meet stay fixed
            (:mod:`ufl_smooth.sliding`). ``True``: all boundary nodes; a collection of facet
            tag values: only those groups' nodes.
        facet_tags: the facet MeshTags whose junctions ``sliding`` keeps fixed (default: a
            ``MeshData``'s ``facet_tags``; a mixed mesh: its file's ``mixed.EdgeTags``).
        in_place: on success, write the result into ``mesh.geometry.x``.
        petsc_options: PETSc options of the paper's method's SNES, its KSP and PC; they
            override ours key by key, and replace the automatic linear solver if they name a
            ``ksp_type`` or ``pc_type`` (:func:`~ufl_smooth.options.smoothing_options`).
        petsc_options_prefix: options prefix of the SNES.
        monitor: called after every iteration of the paper's method, on the ranks that pass
            one, with (iteration, ||F||, NSF, inverted cells).
        strict: raise :class:`SmoothingError` when the run fails; otherwise a
            :class:`SmoothingWarning` is warned and the result says ``converged=False``.
        boundary: the old name of ``ghost`` (deprecated).
        polish: ``global`` (the robust default's polish moves every node) or ``local`` (only
            a region around the poor cells, :mod:`ufl_smooth.local_polish`: faster on large
            grids, but a lower worst cell where the global polish gains by moving the whole
            mesh; one cell type, no sliding boundary, else global).
    """
    start = time.perf_counter()
    if _is_mixed(mesh):  # triangles and quadrilaterals: ufl_smooth.mixed_smooth
        from ufl_smooth.mixed_smooth import smooth_mixed

        return smooth_mixed(mesh, method=method, boundary_displacement=boundary_displacement,
                            sliding=sliding, facet_tags=facet_tags, in_place=in_place,
                            petsc_options_prefix=petsc_options_prefix,
                            strict=strict, target=target, ghost=boundary or ghost,
                            solver=solver, linear_solver=linear_solver, rtol=rtol,
                            max_it=max_it, delta=delta, petsc_options=petsc_options,
                            monitor=monitor)
    if boundary is not None:
        warnings.warn("smooth(boundary=...) is now smooth(ghost=...)", DeprecationWarning,
                      stacklevel=2)
        ghost = boundary
    user_mesh = getattr(mesh, "mesh", mesh)
    facet_tags = facet_tags if facet_tags is not None else getattr(mesh, "facet_tags", None)
    mesh = planar_mesh(mesh)
    check_mesh(mesh)
    check_arguments(method, solver, rtol, max_it)
    if polish not in local_polish.POLISHES:
        raise ValueError(f"unknown polish {polish!r}; choose from "
                         f"{', '.join(local_polish.POLISHES)}")
    check_sliding(sliding, facet_tags, mesh.topology.dim)
    sliding = bool(sliding) if isinstance(sliding, bool | np.bool_) else tuple(sliding)
    ghost = resolve_ghost(ghost)
    if isinstance(target, str):
        target = canonical_name(target, RENAMED_TARGETS, "target")
        resolve_target(target, mesh.basix_cell())  # refuse a bad name before any work
    X = coordinate_function(mesh)
    check_coordinates(X)
    check_partition(mesh)
    orientation = mesh_orientation(X)
    meter = QualityMeter(X, orientation)
    before = meter()
    x_input = X.x.array.copy()
    if boundary_displacement is not None:
        displace_boundary(X, boundary_displacement)
    bcs = [boundary_condition(X)]
    slide = None if sliding is False else SlidingBoundary(
        X, facet_tags, groups=None if sliding is True else set(sliding))
    harmonic = {"target": target, "ghost": ghost, "delta": delta, "solver": solver,
                "linear_solver": linear_solver, "rtol": rtol, "max_it": max_it,
                "petsc_options": petsc_options, "monitor": monitor}
    # The contract compares with the input only where the input is the same domain, valid.
    contract = before.inverted_cells == 0 and boundary_displacement is None
    if method == "paper":  # with sliding, the paper's method slides too
        run = solve_harmonic(X, bcs if slide is None else slide.bcs, orientation,
                             petsc_options_prefix=petsc_options_prefix, sliding=slide,
                             **harmonic)
        stages, after = [], meter()
    else:
        run, stages, after = _robust(X, bcs, orientation, meter, before, x_input, contract,
                                     harmonic, petsc_options_prefix, sliding=slide,
                                     polish=polish)
    result = finish_run(
        SmoothResult, X, x_input, run, stages, before, after, contract=contract, method=method,
        strict=strict, start=start, comm=mesh.comm, target=str(target), ghost=ghost,
        solver=solver, describe=lambda valid: {
            "coordinates": X, "mesh": mesh_with_coordinates(X),
            "inverted_at": [] if valid else inverted_locations(X, orientation)})
    if result.converged and in_place:
        gdim = mesh.geometry.dim
        user_mesh.geometry.x[:, :gdim] = result.mesh.geometry.x[:, :gdim]
    return result


def finish_run(kind, X, x_input, run: HarmonicRun | None, stages: list, before: MeshQuality,
               after: MeshQuality, *, contract: bool, method: str, strict: bool, start: float,
               comm, describe: Callable, **options):
    """The end of a run on one mesh or a mixed one: the verdict, the result, the warning.

    ``kind`` is the result class, ``describe(valid)`` its fields about X (coordinates, mesh,
    inverted cells' locations), ``options`` the paper's options it records. A smoothing that
    the contract rejected and that ends at the input puts X back there, with that shortfall.
    """
    robust = contract and method == "robust"
    missing = shortfalls(after, before) if robust else (
        [f"{after.inverted_cells} inverted cells"] if after.inverted_cells else [])
    if robust and not missing and stepped_back(stages) and not improved(after, before):
        X.x.array[:], after = x_input, before
        missing = [NOT_IMPROVED]
    valid = after.inverted_cells == 0
    converged = valid and not missing and (method == "robust" or run.converged)
    record = {} if run is None else {
        "reason": run.reason, "iterations": run.iterations, "linear_solves": run.linear_solves,
        "residual_history": run.residual_history, "nsf_history": run.nsf_history,
        "steps": run.steps, "target": run.target, "timings": run.timings,
        "linear_solver": run.linear_solver}
    defaults = {"reason": 0, "iterations": 0, "linear_solves": 0, "residual_history": [],
                "nsf_history": [], "steps": [], "timings": {}, "linear_solver": ""}
    result = kind(**(defaults | options | record | describe(valid)), converged=converged,
                  inverted_cells_before=before.inverted_cells,
                  inverted_cells_after=after.inverted_cells, method=method, wall_time_s=0.0,
                  quality_before=before.as_dict(), quality_after=after.as_dict(),
                  stages=stages, shortfalls=missing)
    result.wall_time_s = comm.allreduce(time.perf_counter() - start, op=MPI.MAX)
    if not converged:
        _report_failure(result, strict, stacklevel=4)
    return result


def failure_message(result: SmoothResult) -> str:
    """Why a run failed, in one line."""
    history = result.residual_history
    last = history[-1] / history[0] if history and history[0] else float("nan")
    why = [f"SNES reason {result.reason}"] if result.reason <= 0 and history else []
    if result.inverted_cells_after:
        where = ", ".join(_point(p, ".4g") for p in result.inverted_at[:3])
        why.append(f"{result.inverted_cells_after} inverted cells remain, at {where}")
    why += [s["skipped"] for s in result.stages if s["stage"] == "untangle" and "skipped" in s]
    if result.shortfalls and not result.inverted_cells_after:
        why.append("worse than the input: " + "; ".join(result.shortfalls))
    residual = f", |F|/|F0| = {last:.2e}" if history else ""  # no paper stage: no residual
    return (f"not converged after {result.iterations} iterations ({'; '.join(why)}"
            f"{residual})")


def _report_failure(result: SmoothResult, strict: bool, stacklevel: int = 3) -> None:
    if strict:
        raise SmoothingError(failure_message(result))
    warnings.warn(failure_message(result), SmoothingWarning, stacklevel=stacklevel)
