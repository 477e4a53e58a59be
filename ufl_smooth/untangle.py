"""The quality layer: untangling and worst-cell polish as cell-energy minimisations.

Both energies are written once in UFL (``forms/shape_energy.py``); the residual and Newton's
matrix are UFL's exact first and second derivatives, solved by PETSc SNES through dolfinx's
``NonlinearProblem`` with MUMPS LU, or above ``KRYLOV_THRESHOLD`` unknowns by inexact Newton
(CG + GAMG, whose set-up and solve grow like N where LU's grow like N^1.4; on a folded
square of 80,000 triangles the untangling fell from 141 LU Newton steps, 91 s, to 10, 2.9 s,
of 200,000 from 133 steps, 255 s, to 38, 25 s: ``benchmarks/bench_robust.py``). Boundary
nodes are held by the Dirichlet conditions.

* :func:`untangle`: Garanzha et al.'s regularised barrier (Foldover-free maps in 50 lines of
  code, 2021) minimised for a decreasing sequence of eps until no cell is inverted, by
  Newton steps whose matrix is the Hessian in F made positive semi-definite point by point
  (:mod:`ufl_smooth.projected_newton`).
* :func:`improve`: from a valid mesh, the sum of w^p (w the Winslow shape measure) minimised
  with every trial step that would fold a cell rejected (a SNES domain error). The energy is
  infinite on folding, so the iterates stay valid; the best one is returned.

The loops (:func:`_untangle`, :func:`_improve`) are written once over an assembly backend:
:class:`_MeshSystem` here, ``mixed_energy._MixedSystem`` for mixed meshes.
"""

import dataclasses
import time
from collections.abc import Callable

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc

from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.forms.shape_energy import (
    IDEAL_SIMPLICES,
    oriented_area,
    polish_density_hessian,
    polish_energy,
    quadrature_rule,
    reference_gradient,
    reference_measure,
    reference_volume,
    shape_jacobian,
    untangling_density_hessian,
    untangling_energy,
)
from ufl_smooth.options import options_scope
from ufl_smooth.orientation import facet_neighbours
from ufl_smooth.projected_newton import ProjectedHessian
from ufl_smooth.quality import (
    _jacobian_tables,
    count_inverted,
    determinants,
    jacobian_determinants,
    worst_shapes,
)

LU_OPTIONS = {
    "snes_type": "newtonls",
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
}
# Above this many unknowns (global, boundary included) the Newton systems are solved by
# KRYLOV_OPTIONS instead of LU (``linear_solver="auto"``). Measured on perturbed squares:
# a tie at 5,000, the polish 1.5 times faster at 10,000 and 20,000; the gmsh corpus (at most
# 8,152 unknowns) stays on LU.
KRYLOV_THRESHOLD = 10_000
# Inexact Newton: CG preconditioned by aggregation AMG (2 x 2 blocks, near null space the
# translations, see :func:`near_null_space`) to a relative 1e-2. A CG stopped early (at its
# iteration limit, or on negative curvature where a folded cell makes the Hessian indefinite)
# still gives a descent direction for the line search.
KRYLOV_OPTIONS = {
    "snes_type": "newtonls",
    "ksp_type": "cg",
    "ksp_rtol": 1e-2,
    "ksp_max_it": 200,
    "pc_type": "gamg",
    "pc_gamg_agg_nsmooths": 0,  # plain aggregation: half the set-up, twice the (few) iterations
    "snes_max_linear_solve_fail": 10**6,  # a stopped CG is not a failure
}
# The polish's Hessians (w^p, p up to 16) span many orders of magnitude: GAMG's default 10
# GMRES steps underestimate the largest eigenvalue of D^-1 A for its Chebyshev smoothers,
# the preconditioner is then indefinite and CG stops after 2 or 3 iterations (on the folded
# recombined channel of 5,201 cells the polish ended at a worst shape of 0.027 instead of
# LU's 0.766). 20 GMRES steps: 0.766 in 7 Newton steps. Lanczos (CG) steps are cheaper, but
# they break down where a Hessian is indefinite (LAPACK's stev fails, PETSc error 77: a
# folded Q2 quadrilateral mesh; DECISIONS.md "Lanczos ... taken back in session 25").
POLISH_KRYLOV_OPTIONS = {"mg_levels_esteig_ksp_max_it": 20}
# Above this many unknowns (2D) the minimisations' GAMG smooths its aggregates' prolongator
# once: its CG takes half the iterations, and from about 2e5 cells that outweighs the dearer
# Galerkin products (``benchmarks/bench_polish_solver.py``, the polish from the paper's result,
# one process each size: dome 1e5 cells 10.6-10.9 s plain against 11.4-11.9 s smoothed, 3e5
# 46.4-48.6 s against 41.1-41.7 s; engine 1e5 8.1-8.6 s against 8.4-8.6 s, 3e5 37.5-39.0 s
# against 33.8-36.7 s; the same worst cells).
SMOOTHED_AGGREGATION_FROM = 400_000
LINEAR_SOLVERS = ("auto", "lu", "krylov")

# Garanzha et al.: weight of the area term against the shape term.
THETA = 1.0 / 128.0
# First Levenberg-Marquardt shift of the Hessian (times its mean |diagonal|).
SHIFT_START = 0.1
# A minimisation from a valid mesh whose worst cell shape is below this starts with the shift
# SHIFT_START: the Hessian of so poor a start is indefinite, its first Newton direction fails
# the line search, and the stage is then retried with SHIFT_START from the same point (the
# L grid just untangled, worst 0.04: one linear solve saved, the same nodes; DECISIONS.md
# "A poor start is shifted from the first step").
SHIFTED_START_BELOW = 0.1
# The least Hessian shift (times its mean |diagonal|) of the Newton steps of ``improve`` and
# ``winslow.minimise_nsf`` after a CG solve that met negative curvature (the exact Hessian of
# w^p is indefinite at the high exponents; CG then stops early and the line search creeps along
# its direction). In one process from the same start (``bench_scaling.py`` families, 1e4 cells):
# the dome's polish 49 -> 33 Newton steps (p = 16: 27 -> 11), the boundary layer 88 -> 77,
# the engine 30 -> 29; 1e-1: 34, 81, 29; 1e-3: 35 on the dome; 1e-4: 39.
INDEFINITE_SHIFT = 1e-2
# An accepted Newton step that the line search cut to less than this fraction raises the shift
# tenfold (from SHIFT_START) for the next: the quadratic model is then poor far short of the
# step, and the backtracking search creeps. On the clean airfoil-layer triangles (591 nodes)
# the polish's p = 1 stage took 30 such steps (lambda 1/1000 to 1/8, the energy down 1-5 %
# each) to its cap and the polish 59-78 steps in all; with the rule 19. ``bench_folded.py
# --corpus --quick``: 837 -> 772 linear solves, no worst cell lower by more than 3e-4
# (DECISIONS.md "A step the line search cuts short raises the Hessian shift").
SHORT_STEP = 0.3
# A Newton step of the minimisations (from a valid mesh) is halved until no det J falls below
# this fraction of its value at the iterate, before the line search (fraction to the boundary,
# as in interior-point methods; DECISIONS.md "A Newton step keeps every det J above a fifth of
# its value"). The engine at 1e6 cells: the polish's first full step at p = 1 crushed cells
# towards the barrier, and the stage took 14 Newton steps; with the rule 4 (the polish 24 ->
# 14). 0.1 takes the same path there, 0.05 and 0.01 do not fire; ``bench_folded.py --corpus
# --quick`` less its two randomly folded rows: 719 linear solves -> 727 (0.1: 735; 723 with
# STALL_SLOPE), the same worst cells (to 1e-4).
KEPT_DET = 0.2
# A stage whose energy stalls (moves by 1e-14 of itself) where the Newton direction y still
# promises more, |F . y| above this fraction of the energy, had its step cut to nothing by the
# line search: a failed line search, not round-off (DECISIONS.md "A stall far from the
# minimiser is a failed line search").
STALL_SLOPE = 1e-10
# Repeats of a stage of improve whose line search failed, each with a tenfold larger shift.
STAGE_RETRIES = 3
# The shift a failed line search brought in is eased tenfold after each accepted Newton step,
# to zero below this (times the mean |diagonal|; where it does not follow CG's curvature test,
# see :func:`_configure`). Kept on, the shifted steps converge linearly: the L grid's p = 1
# stage took 20 steps, the last 8 full ones gaining 27 % down to 10 % each, and 11 eased.
# ``bench_folded.py --corpus --quick``: 1,410 -> 1,200 linear solves (DECISIONS.md "The
# Hessian shift is eased").
EASED_SHIFT_FLOOR = 1e-4
# The continuation's stages before the last (p below the requested exponent) only give the
# next stage its start: they stop at this relative residual, or at ``rtol`` where that is
# looser. ``bench_folded.py --corpus --quick`` (44 meshes): 1,219 -> 1,035 linear solves, every
# worst cell equal to 1e-4 but the random airfoil row; the robust default's polish at 1e5
# cells: dome 19 -> 16 Newton steps, engine 22 -> 17, mixed 14 -> 10 (DECISIONS.md "The
# continuation's early stages stop sooner").
CONTINUATION_RTOL = 3e-2
# From the continuation's third stage on, the stage starts at the point of least energy (at its
# p) among the last stage's end S and S + a (S - S'), S' the end before, for these a (a secant
# predictor along log p); only a valid point is taken. Measured in DECISIONS.md "A secant
# predictor between the continuation's stages"; () switches it off.
SECANT_STEPS = (1.0, 0.5, 0.25)
# The last eps of Garanzha's schedule (in units of the target determinant).
EPS_FLOOR = 1e-9
# The least share sigma of the barrier parameter's decrease per solve, by Newton matrix.
# Garanzha et al. take 1/10 for L-BFGS; with projected Newton steps each solve gets further
# and eps can fall faster (``bench_folded.py --corpus``, 44 meshes: 1,669 Newton steps with
# 0.5, 1,614 with 0.7, the worst cells equal to 1e-4; 0.1 took the 31^2 swan 16 values of eps,
# 0.7 takes 3). With the exact Hessian 0.7 fails (the folded duct of 1,000 hexahedra: 13
# cells still inverted after 100 values of eps), so it keeps 1/10.
SIGMA_FLOOR = {"projected": 0.7, "exact": 0.1}
# The untangler goes on past a valid mesh while its least det J is below this (in units of the
# cell's target determinant), for at most UNTANGLE_MORE_SOLVES more values of eps. The polish's
# barrier does not recover from a barely valid start: Newton on w^p near det J = 0 lifts the
# worst cell by a constant factor a step, and the relative stop is met first (the 21^2 swan
# untangled under CG to 3e-6 was polished to a worst cell of 0.005, against 0.31 from 0.03).
# The corpus's untangled meshes have 3.2e-4 (the folded DFG Q2 quads) to 0.2: at 1e-3 the DFG
# Q2 quads took 4 solves more for the same result (DECISIONS.md "A barely valid untangled
# mesh is untangled further").
UNTANGLED_MIN_DET = 1e-4
UNTANGLE_MORE_SOLVES = 2
# Newton matrices of the untangling: the Hessian in F projected point by point onto the positive
# semi-definite tensors (``ufl_smooth.projected_newton``), or UFL's exact Hessian.
HESSIANS = ("projected", "exact")
# The polish's Newton matrix under CG + GAMG on 2D meshes of order 2, from the stage at this
# exponent on: the Hessian of w^p in F projected point by point onto the positive semi-definite
# tensors (``ufl_smooth.projected_newton``). The exact one is indefinite and CG stops at
# negative curvature (on the dome of 1e4 cells, 22 of the p = 16 stage's 23 Newton steps, each
# then a short step). Fewer Newton steps everywhere (the Q2 dome of 1e4 cells 99 -> 60, the dome
# 44 -> 33, the boundary layer 197 -> 161), but a step costs more (the tensors' evaluation and
# projection): in one process the Q2 dome of 2,500 cells 38.5 -> 36.3 s, the dome of 1e4
# 6.1-9.0 -> 9.1-9.3 s, the boundary layer 16.9-18.8 -> 20.8-23.1 s; in 3D (LAPACK's eigh of
# 9 x 9 tensors) the robust cube of 10,648 hexahedra 19.3 -> 66.6 s and 400 -> 1,169 MB. Not at
# p = 1 (7 -> 30 steps on the dome), nor with LU (``bench_folded.py --corpus``: 1,418 -> 1,504).
PROJECTED_FROM = 2.0
# The polish's ideal cell (``improve``'s ``target``): "aspect", each quadrilateral's own box
# diag(a, b), a and b its mean lengths along the two reference directions in the mesh the
# polish starts from (``_Energy.stretch``), or "ideal", the unit square. The contract judges
# quadrilaterals by the corner scaled Jacobian, which a rectangle of any aspect ratio scores 1;
# against the unit square the polish made stretched cells rounder and skewed them (the
# boundary layer of 1e4 cells: worst 0.99997 -> 0.078, the contract returned the input after
# 87x the floor; against the boxes 24x). Against its own box a cell's corner w is
# 1 / (its scaled Jacobian) while its edges keep their lengths. DECISIONS.md "The polish
# keeps each quadrilateral's aspect ratio".
POLISH_TARGETS = ("aspect", "ideal")
POLISH_TARGET = "aspect"
# The cells the "aspect" target applies to; triangles keep the equilateral ideal (their
# contract measure, the mean ratio, penalises aspect ratio), hexahedra the unit cube (not
# measured there).
ASPECT_CELLS = ("quadrilateral",)
# (r1, r2): a side ratio below r1 is not kept (the target is the square), one above r2 is,
# log-linear between (``_ramp``). Every box kept, (1, 1), lost on unstructured quadrilaterals
# whose near-square cells' ratios are noise (the quick corpus: TFI quads 0.850 -> 0.764, u-TFI
# 0.650 -> 0.536, the ellipse 0.832 -> 0.725); (1.5, 3) none of these; (1.4, 2.5) u-TFI 0.528.
ASPECT_RAMP = (1.5, 3.0)
# The default target of a polish whose boundary nodes slide: there the side ratios along the
# boundary are the input's spacing, which sliding is asked to even out; the box keeps it
# (``test_sliding``'s bunched square: worst cell with sliding 0.930 against the square, 0.911
# against the boxes, below the fixed boundary's 0.918 against the boxes).
SLIDING_TARGET = "ideal"
# A stage's dip in the worst shape that counts for ``watch_worst`` (the order-2 channel's
# stages dip by 0.05 % before they rise by 18 %).
WORST_DIP = 5e-3
# Two stages in a row that leave the worst shape where it was (to this fraction) end
# ``watch_worst``'s continuation too: the worst cell is held by the boundary (the swans'
# corner cells stay at 0.331, 0.326, 0.324 through all five stages, 19-38 Newton steps).
WORST_STILL = 1e-6


@dataclasses.dataclass
class EnergyResult:
    """What :func:`untangle` and :func:`improve` return (X itself is updated in place).

    Attributes:
        converged: untangle: no cell is left inverted; improve: the last SNES solve (the
            stage at the requested p) ended on a convergence test.
        iterations: Newton iterations over all SNES solves.
        solves: SNES solves (untangle: one per eps; improve: the stages of the continuation
            in p and their repeats).
        inverted_cells_before: inverted cells of the input.
        inverted_cells: inverted cells of the result.
        energy_history: untangle: the energy after each solve (each at its own eps);
            improve: the energy of every accepted Newton iterate, the input's first.
        wall_time_s: wall time of the call.
        min_det_history: untangle: min D / lam over all checked points before each solve
            and after the last one.
        eps_history: untangle: the eps of each solve (in units of lam).
        reasons: SNES converged reasons of the solves.
        quadrature: ``"checked points"`` or ``"interior"`` (see
            ``forms.shape_energy.quadrature_rule``).
        linear_solver: ``"lu-mumps"`` or ``"cg-gamg"`` (see ``linear_solver`` of the calls).
        linear_iterations: Krylov iterations over all Newton steps (1 per step with LU).
        linear_solves: Newton directions solved for, one per Hessian assembled: the
            iterations and the directions the line search rejected.
        exponents: improve: per stage of the continuation in p, its exponent, Newton
            iterations (repeats included), the secant step its start took (``secant``, 0 for
            none) and, with ``watch_worst``, the worst shape of its best iterate.
    """

    converged: bool
    iterations: int
    solves: int
    inverted_cells_before: int
    inverted_cells: int
    energy_history: list[float]
    wall_time_s: float
    min_det_history: list[float] = dataclasses.field(default_factory=list)
    eps_history: list[float] = dataclasses.field(default_factory=list)
    reasons: list[int] = dataclasses.field(default_factory=list)
    quadrature: str = "checked points"
    linear_solver: str = ""
    linear_iterations: int = 0
    linear_solves: int = 0
    exponents: list[dict] = dataclasses.field(default_factory=list)


class _Energy:
    """Shared set-up: the DG0 orientation, the cell data and the quadrature choice."""

    def __init__(self, X: dolfinx.fem.Function, orientation: np.ndarray):
        V = X.function_space
        self.mesh = mesh = V.mesh
        self.comm = mesh.comm
        self.cellname = mesh.basix_cell().name
        self.degree = mesh.geometry.cmaps[0].degree
        self.orientation = np.asarray(orientation, dtype=float)
        self.o = dolfinx.fem.Function(dolfinx.fem.functionspace(mesh, ("DG", 0)))
        num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
        self.o.x.array[:num_owned] = self.orientation
        self.o.x.scatter_forward()
        self.interior = _degenerate_integration_mesh(mesh)
        # 1 / |det J| times |det J| is NaN where det J = 0: then even interior points fail.
        weight, dx = reference_measure(
            X, quadrature_rule(self.cellname, self.degree, self.interior), self.cellname)
        if not np.isfinite(_assemble(weight * dx, self.comm)):
            raise ValueError("the integration mesh has a cell of zero area (det J = 0 at all "
                             "its quadrature points); it cannot carry the energies")
        # det(W) for the ideal simplex, 1 for the unit square and cube
        ideal = IDEAL_SIMPLICES.get(self.cellname)
        self.det_w = 1.0 if ideal is None else float(np.linalg.det(ideal))
        self._stretch = None

    def stretch(self, X: dolfinx.fem.Function) -> dolfinx.fem.Function:
        """The polish's ideal box of each cell (DG0 vector s, product 1), fixed at first call.

        s_a is the mean over the energy's quadrature points of |d X / d xi_a|: on a Q1 cell
        (the corners) the mean length of its two edges along xi_a; its ratios are then
        ramped (``ASPECT_RAMP``). Only the ratios count (w is invariant to a factor of W),
        so s is scaled to product 1: D is unchanged. From X at the polish's start, not from
        the integration mesh (the input): a folded or moved input's boxes are noise
        (DECISIONS.md).
        """
        if self._stretch is None:
            points = quadrature_rule(self.cellname, self.degree, self.interior)[
                "quadrature_points"]
            index_map = self.mesh.topology.index_map(self.mesh.topology.dim)
            cells = np.arange(index_map.size_local + index_map.num_ghosts, dtype=np.int32)
            dim = self.mesh.topology.dim
            J = dolfinx.fem.Expression(reference_gradient(X), points).eval(
                self.mesh, cells).reshape(len(cells), len(points), dim, dim)
            log_s = np.log(np.linalg.norm(J, axis=2).mean(axis=1))  # (cells, direction)
            log_s = _ramp(log_s - log_s.mean(axis=1, keepdims=True))
            lengths = np.exp(log_s - log_s.mean(axis=1, keepdims=True))
            self._stretch = dolfinx.fem.Function(
                dolfinx.fem.functionspace(self.mesh, ("DG", 0, (dim,))))
            dofs = self._stretch.function_space.dofmap.list[cells, 0]
            self._stretch.x.array.reshape(-1, dim)[dofs] = lengths
            self._stretch.x.scatter_forward()
        return self._stretch

    def min_det(self, X: dolfinx.fem.Function, scale: np.ndarray | float = 1.0) -> float:
        """Global minimum of D / scale (D = det(F) orientation) over the checked points."""
        det = jacobian_determinants(X) * self.orientation[:, None] / self.det_w
        det = det / np.reshape(scale, (-1, 1))
        return self.comm.allreduce(float(det.min(initial=np.inf)), op=MPI.MIN)

    def target_sizes(self, X: dolfinx.fem.Function) -> dolfinx.fem.Function:
        """Per cell target determinant: the mean |D| of the cell and its facet neighbours.

        A uniform target (the mean D) fought graded meshes: on a folded boundary-layer mesh
        of an airfoil, 30 solves left 37 cells inverted. The local input size keeps the
        grading, and a folded cell takes its size from its neighbours as much as its own.
        """
        num_owned = self.mesh.topology.index_map(self.mesh.topology.dim).size_local
        size = dolfinx.fem.Function(self.o.function_space)
        det = jacobian_determinants(X) * self.orientation[:, None] / self.det_w
        size.x.array[:num_owned] = np.abs(det).mean(axis=1)
        size.x.scatter_forward()
        neighbour = facet_neighbours(self.mesh, num_owned)
        around = np.where(neighbour >= 0, size.x.array[np.maximum(neighbour, 0)], 0.0)
        count = 1 + np.sum(neighbour >= 0, axis=1)
        local = (size.x.array[:num_owned] + around.sum(axis=1)) / count
        floor = 1e-6 * self.mean_det(X)  # a collapsed patch still gets a positive target
        size.x.array[:num_owned] = np.maximum(local, floor)
        size.x.scatter_forward()
        return size

    def mean_det(self, X: dolfinx.fem.Function) -> float:
        """Mean D over the reference cells: the domain's area per (ideal) cell."""
        area = _assemble(oriented_area(X, self.o, self.cellname, self.degree), self.comm)
        volume = _assemble(reference_volume(X, self.cellname, self.degree), self.comm)
        return area / volume


def _ramp(log_s: np.ndarray) -> np.ndarray:
    """The box's log side ratios kept above ``ASPECT_RAMP``'s upper ratio, none below its lower.

    In 2D r = exp(2 |log s_a|) is the side ratio; the target's is 1 up to r1, r above r2,
    and log-linear in between (continuous).
    """
    low, high = (np.log(r) for r in ASPECT_RAMP)
    x = 2.0 * np.abs(log_s)
    if high <= low:
        kept = np.where(x > low, x, 0.0)
    else:
        kept = np.where(x >= high, x, high * np.clip((x - low) / (high - low), 0.0, 1.0))
    return np.sign(log_s) * kept / 2.0


def _assemble(form, comm: MPI.Comm) -> float:
    """A scalar form summed over all ranks."""
    compiled = form if isinstance(form, dolfinx.fem.Form) else dolfinx.fem.form(form)
    return comm.allreduce(dolfinx.fem.assemble_scalar(compiled), op=MPI.SUM)


def _degenerate_integration_mesh(mesh: dolfinx.mesh.Mesh) -> bool:
    """Whether the integration mesh's det J vanishes at a node or checked point (collective).

    There 1 / |det J| is infinite, so the energies must use interior quadrature points only.
    """
    det = np.abs(jacobian_determinants(coordinate_function(mesh)))
    scale = mesh.comm.allreduce(float(det.max(initial=0.0)), op=MPI.MAX)
    return mesh.comm.allreduce(bool(np.any(det <= 1e-12 * scale)), op=MPI.LOR)


def _assign(x: PETSc.Vec, X: dolfinx.fem.Function) -> None:
    """Copy the SNES vector (ghosts updated) into X."""
    x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
    dolfinx.fem.petsc.assign(x, X)


class _InversionCheck:
    """``quality.count_inverted`` made for many calls on one X (collective).

    The owned cells' dof indices and the derivative tables of ``quality`` (at its points, each
    distinct point once: a P1 cell's three are one) are set up once, and det J at all points
    of all cells is one product: the same values, 3 times faster at 2e5 triangles (25 ms
    against 75) and 1.7 times at 1e5 quadrilaterals.
    """

    def __init__(self, X: dolfinx.fem.Function, orientation: np.ndarray):
        V = X.function_space
        mesh = V.mesh
        d = self.dim = mesh.geometry.dim
        num_owned = mesh.topology.index_map(mesh.topology.dim).size_local
        tables = _jacobian_tables(mesh.basix_cell(), mesh.geometry.cmaps[0].degree)
        rows = tables.transpose(1, 0, 2).reshape(tables.shape[1], -1)
        tables = tables[:, np.sort(np.unique(rows, axis=0, return_index=True)[1])]
        points, nodes = tables.shape[1:]
        dofs = V.dofmap.list[:num_owned]
        # x[c, d j + k] @ product[d j + k, (a, p, i)] = sum_j dphi_j/dxi_a(p) x_j,i  (k = i)
        self.index = (d * dofs[:, :, None] + np.arange(d)).reshape(num_owned, d * nodes)
        self.product = np.einsum("apj,ik->jkapi", tables, np.eye(d)).reshape(
            d * nodes, d * d * points)
        self.orientation = np.reshape(orientation, (-1, 1))
        self.comm = mesh.comm

    def jacobians(self, X: dolfinx.fem.Function) -> np.ndarray:
        """J at the checked points of the owned cells, (cells, d, points, d); linear in X."""
        # einsum, not matmul: BLAS threads fighting over shared cores made it 3-8x slower
        return np.einsum("cn,nm->cm", X.x.array[self.index], self.product).reshape(
            len(self.index), self.dim, -1, self.dim)

    def oriented_dets(self, J: np.ndarray) -> np.ndarray:
        """Det J times the cell's orientation, (cells, points)."""
        if self.dim == 2:
            det = J[:, 0, :, 0] * J[:, 1, :, 1] - J[:, 1, :, 0] * J[:, 0, :, 1]
        else:
            det = determinants(J.transpose(0, 2, 3, 1))
        return det * self.orientation

    def __call__(self, X: dolfinx.fem.Function) -> int:
        """Global number of inverted cells of X."""
        det = self.oriented_dets(self.jacobians(X))
        local = int(np.count_nonzero(np.any(det <= 0.0, axis=1)))
        return self.comm.allreduce(local, op=MPI.SUM)




class _Parts:
    """The set-up (:class:`_Energy`) and checks of the node positions of one or more meshes.

    One mesh, or a mixed mesh's parts (one per cell type, ``ufl_smooth.mixed``): the
    energies, minima and counts are the sums and extremes over the parts.
    """

    def __init__(self, positions: list[dolfinx.fem.Function], orientations: list[np.ndarray]):
        self.positions = positions
        self.comm = positions[0].function_space.mesh.comm
        self.orientations = orientations
        self.parts = [_Energy(X, o) for X, o in zip(positions, orientations, strict=True)]
        self._checks = [_InversionCheck(X, o) for X, o in zip(positions, orientations,
                                                              strict=True)]
        self.interior = any(p.interior for p in self.parts)

    def count_inverted(self) -> int:
        """Global number of inverted cells of all parts (``quality.count_inverted``)."""
        return sum(count_inverted(X, o) for X, o in zip(self.positions, self.orientations,
                                                          strict=True))

    def worst_shape(self) -> float:
        """Global minimum of the cells' shapes (``quality.worst_shapes``) over the parts."""
        local = min(float(worst_shapes(X, o).min(initial=np.inf))
                    for X, o in zip(self.positions, self.orientations, strict=True))
        return self.comm.allreduce(local, op=MPI.MIN)

    def any_inverted(self) -> bool:
        """Whether a cell is inverted (the fast check of the trial points; collective)."""
        count = 0  # a loop, not a generator: an error raised in SNES holds no generator frame
        for check, X in zip(self._checks, self.positions, strict=True):
            count += check(X)
        return count > 0

    def step_within(self, system, x: PETSc.Vec, y: PETSc.Vec, keep: float) -> float:
        """The largest a = 2^-k (k <= 20) with every det J of x - a y at least keep det J(x).

        Collective; x valid. The parts hold x after it.
        """
        system.load(y)
        directions = [check.jacobians(X) for check, X in zip(self._checks, self.positions,
                                                              strict=True)]
        system.load(x)
        a = 1.0
        for check, X, B in zip(self._checks, self.positions, directions, strict=True):
            A = check.jacobians(X)
            floor = keep * check.oriented_dets(A)
            while a > 2.0**-20 and np.any(check.oriented_dets(A - a * B) < floor):
                a /= 2.0
        return self.comm.allreduce(a, op=MPI.MIN)

    def min_det(self, scales: list | None = None) -> float:
        """Global minimum of D / scale over the parts' checked points."""
        scales = scales or [1.0] * len(self.parts)
        return min(p.min_det(X, s) for p, X, s in zip(self.parts, self.positions, scales,
                                                        strict=True))

    def mean_det(self) -> float:
        """The domain's area per ideal cell, over all parts."""
        area = volume = 0.0
        for p, X in zip(self.parts, self.positions, strict=True):
            area += dolfinx.fem.assemble_scalar(dolfinx.fem.form(
                oriented_area(X, p.o, p.cellname, p.degree)))
            volume += dolfinx.fem.assemble_scalar(dolfinx.fem.form(
                reference_volume(X, p.cellname, p.degree)))
        return self.comm.allreduce(area, op=MPI.SUM) / self.comm.allreduce(volume, op=MPI.SUM)

    def constants(self, value: float) -> list[dolfinx.fem.Constant]:
        """One dolfinx Constant per part (forms on different meshes need their own)."""
        return [dolfinx.fem.Constant(p.mesh, float(value)) for p in self.parts]

    def derivatives(self, energies: list) -> tuple[list, list]:
        """The UFL residuals and Hessians of the parts' energies."""
        F, H = [], []
        for X, e in zip(self.positions, energies, strict=True):
            V = X.function_space
            F.append(ufl.derivative(e, X, ufl.TestFunction(V)))
            H.append(ufl.derivative(F[-1], X, ufl.TrialFunction(V)))
        return F, H

    def forms(self, energies: list) -> tuple[list, list, list]:
        """Compiled energies, residuals and Hessians of the parts' energies."""
        F, H = self.derivatives(energies)
        return ([dolfinx.fem.form(e) for e in energies], [dolfinx.fem.form(f) for f in F],
                [dolfinx.fem.form(h) for h in H])


class _MeshSystem:
    """The assembly backend on one dolfinx mesh: its ``NonlinearProblem``, ``bcs`` held.

    A backend holds the parts' set-up (``setup``), the vector SNES iterates on the parts'
    positions (``vector``) and makes the SNES on the energy's derivatives (:meth:`start`);
    :func:`_untangle` and :func:`_improve` drive it. The mixed mesh's backend is
    ``mixed_energy._MixedSystem``.
    """

    def __init__(self, X: dolfinx.fem.Function, bcs: list, orientation: np.ndarray):
        self.X, self.bcs, self.comm = X, bcs, X.function_space.mesh.comm
        self.setup = _Parts([X], [orientation])
        self.problem = None

    @property
    def vector(self) -> PETSc.Vec:
        """The positions' vector (updated by :meth:`solve`)."""
        return self.X.x.petsc_vec

    def load(self, x: PETSc.Vec) -> None:
        """Give the parts the positions x (a SNES vector)."""
        _assign(x, self.X)

    def sync(self) -> None:
        """Give the parts :attr:`vector`'s values after a change."""
        self.X.x.scatter_forward()

    def start(self, residuals: list, hessians: list, prefix: str) -> PETSc.SNES:
        """The SNES of dolfinx's NonlinearProblem (its callbacks are replaced)."""
        self.problem = dolfinx.fem.petsc.NonlinearProblem(
            residuals[0], self.X, bcs=self.bcs, J=hessians[0], petsc_options_prefix=prefix)
        self.A, self.P, self.b = self.problem.A, self.problem.P_mat, self.problem.b
        self._residual_args = {"u": self.X, "residual": self.problem.F,
                               "jacobian": self.problem.J, "bcs": self.bcs}
        self._jacobian_args = {"u": self.X, "jacobian": self.problem.J,
                               "preconditioner": self.problem.preconditioner, "bcs": self.bcs}
        self._held = self.held()
        return self.problem.solver

    def near_null_space(self, rotations: bool) -> PETSc.NullSpace:
        """:func:`near_null_space` of the owned nodes."""
        V = self.X.function_space
        d = V.dofmap.index_map_bs
        x = self.X.x.array.reshape(-1, d)[:V.dofmap.index_map.size_local]
        return near_null_space(self.A, x, rotations)

    def held(self) -> np.ndarray:
        """Indices into the owned entries of :attr:`vector` of the held (Dirichlet) dofs."""
        V = self.X.function_space
        owned = V.dofmap.index_map.size_local * V.dofmap.index_map_bs
        held = np.concatenate([bc.dof_indices()[0] for bc in self.bcs]
                              or [np.empty(0, np.int32)])
        return held[held < owned]

    def residual(self, snes: PETSc.SNES, x: PETSc.Vec, b: PETSc.Vec) -> None:
        """The energy's gradient at x, zero at the held dofs (collective).

        dolfinx's ``assemble_residual`` with its lifting left out: it lifts the Dirichlet
        conditions by the Hessian form, b += H (g - x), a cell-matrix assembly on every cell
        with a held node (1.2 s of 1.4 s per residual on 2,744 hexahedra), which is zero when
        the held dofs of x hold their values g, as every iterate here does (the steps are
        zero there). Then set_bc(x0=x, alpha=-1) writes x - g = 0 into the held rows, so
        that they are checked as a by-product: if any is not zero, the lifted residual is
        assembled instead.
        """
        _assign(x, self.X)
        with b.localForm() as local:
            local.set(0.0)
        dolfinx.fem.petsc.assemble_vector(b, self._residual_args["residual"])
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        dolfinx.fem.petsc.set_bc(b, self.bcs, x0=x, alpha=-1.0)
        if self.comm.allreduce(bool(np.any(b.array_r[self._held] != 0.0)), op=MPI.LOR):
            dolfinx.fem.petsc.assemble_residual(snes, x, b, **self._residual_args)
            return
        b.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)

    def jacobian(self, snes: PETSc.SNES, x: PETSc.Vec, A: PETSc.Mat, P: PETSc.Mat) -> None:
        """The dolfinx Jacobian assembly (identity rows and columns at the held dofs)."""
        dolfinx.fem.petsc.assemble_jacobian(snes, x, A, P, **self._jacobian_args)

    def solve(self) -> None:
        """One SNES solve from :attr:`vector`, the result put into it."""
        self.problem.solve()

    def destroy(self) -> None:
        """Free the problem's PETSc objects now (a traceback may hold the problem)."""
        if self.problem is not None:
            problem = self.problem
            for item in (problem.solver, problem.A, problem.P_mat, problem.b, problem.x):
                if item is not None:
                    item.destroy()
        self.problem = None


class _Point:
    """The validity and energies of the point the parts hold, each computed once per point.

    SNES looks at an accepted point up to four times (the line search's objective, the
    residual's validity check, the convergence test, the next line search's objective at its
    start), and each look is a pass over all cells. The point is recognised by comparing the
    owned values with a copy (on every rank, so the decision is collective); call
    :meth:`new_parameters` after a change of a form's parameters.
    """

    def __init__(self, system, valid: bool | None = None):
        self.system, self.comm = system, system.comm
        self._x = system.vector.array_r.copy()
        self._valid = valid  # at the point now, if the caller knows it
        self._energies: dict[int, float] = {}

    def at(self, x: PETSc.Vec) -> None:
        """Move to x (the parts get its values; the records are kept if x is the same)."""
        self.system.load(x)
        same = np.array_equal(self._x, x.array_r)
        if not self.comm.allreduce(same, op=MPI.LAND):
            self._x = x.array_r.copy()
            self._valid, self._energies = None, {}

    def new_parameters(self) -> None:
        """Forget the energies (the forms' parameters changed; the validity stays)."""
        self._energies = {}

    def valid(self) -> bool:
        """No cell inverted (as ``quality.count_inverted`` says; collective)."""
        if self._valid is None:
            self._valid = not self.system.setup.any_inverted()
        return self._valid

    def energy(self, forms: list) -> float:
        """The sum of the parts' scalar forms over all ranks (collective)."""
        key = id(forms[0])  # the caller keeps its forms alive
        if key not in self._energies:
            local = sum(dolfinx.fem.assemble_scalar(f) for f in forms)
            self._energies[key] = self.comm.allreduce(local, op=MPI.SUM)
        return self._energies[key]


def _linear_solver(unknowns: int, choice: str) -> tuple[str, dict]:
    """(name, PETSc options) of the Newton systems' solver: LU, or Krylov above the threshold.

    ``unknowns``: the global number of unknowns (held ones included).
    """
    if choice not in LINEAR_SOLVERS:
        raise ValueError(f"unknown linear solver {choice!r}; choose from "
                         f"{', '.join(LINEAR_SOLVERS)}")
    if choice == "lu" or (choice == "auto" and unknowns <= KRYLOV_THRESHOLD):
        return "lu-mumps", dict(LU_OPTIONS)
    return "cg-gamg", dict(KRYLOV_OPTIONS)


def near_null_space(A: PETSc.Mat, x: np.ndarray, rotations: bool) -> PETSc.NullSpace:
    """GAMG's near null space: the translations of the nodes, and their rotations if asked.

    The shape energies depend on grad X alone and do not change under rotation: without the
    boundary conditions the Hessian maps the translations to zero, and the rotations W X only
    at a stationary point (elsewhere H W X = -W^T grad E). The minimisations from a valid mesh
    (the polish, the NSF stage) take the d translations alone: with the rotations too (3
    modes in 2D, 6 in 3D, as in elasticity) each aggregate carries more coarse unknowns and
    the polish took 10-17 % longer at 1e5 and 3e5 cells in the same Newton steps (at 1e6 on 2
    ranks 4 % shorter, in one run). The untangler keeps them (DECISIONS.md "The translations
    alone as GAMG's near null space").

    Args:
        A: the Hessian; its rows hold the owned node vector interleaved, d entries a node.
        x: the owned node positions, shape (nodes, d) (for the rotations' centre).
        rotations: add the rotations about the mesh's centre.
    """
    owned, d = x.shape
    modes = [np.stack([np.full(owned, float(i == k)) for i in range(d)], axis=1)
             for k in range(d)]
    if rotations:
        comm = A.getComm().tompi4py()
        centre = np.array([comm.allreduce(float(x[:, k].sum()), op=MPI.SUM)
                           for k in range(d)]) / max(A.getSize()[0] // d, 1)
        y = x - centre
        for a, b in ((0, 1),) if d == 2 else ((0, 1), (1, 2), (2, 0)):
            rotation = np.zeros((owned, d))
            rotation[:, a], rotation[:, b] = -y[:, b], y[:, a]
            modes.append(rotation)
    vectors = []
    for mode in modes:
        v = A.createVecRight()
        v.array_w[:] = mode.ravel()
        vectors.append(v)
    for i, v in enumerate(vectors):  # Gram-Schmidt (collective dots)
        for u in vectors[:i]:
            v.axpy(-v.dot(u), u)
        v.normalize()
    space = PETSc.NullSpace().create(vectors=vectors, comm=A.getComm())
    for v in vectors:
        v.destroy()
    return space




def _configure(system, snes: PETSc.SNES, point: _Point, energy: list, prefix: str,
               options: dict, shift: list, check: bool, record: EnergyResult) -> None:
    """Give the backend's SNES the energy's callbacks and read ``options`` under ``prefix``.

    Each Hessian assembled counts one of ``record.linear_solves``.

    The objective is the energy (+inf at a point with a cell inverted if ``check``, where the
    residual is then a SNES domain error); the Jacobian is the Hessian plus ``shift[0]`` times
    its mean |diagonal|. The barrier's Hessian is indefinite where cells are folded or
    distorted, and the Newton step is then no descent direction (the line search fails); the
    diagonal shift (a Levenberg-Marquardt step) bends it towards steepest descent. With
    ``check`` and CG, the shift also follows each CG solve (:func:`_curvature_shift`); else it
    is lowered after each accepted Newton step (``EASED_SHIFT_FLOOR``); either way it is
    raised after a step the line search cut short (``SHORT_STEP``). For AMG the matrix gets
    the translations as near null space, and the rotations too without ``check`` (the
    untangler). A Krylov solve gives a step that is only nearly zero at the held nodes (the
    preconditioner mixes them with the free ones), so it is set to zero there after every
    solve. With ``check`` the step is then scaled by :meth:`_Parts.step_within` (``KEPT_DET``),
    and the shift's rules see the line search's lambda times that factor.
    """
    if options.get("pc_type") == "gamg":
        space = system.near_null_space(rotations=not check)
        system.A.setNearNullSpace(space)
        space.destroy()
    krylov = options.get("ksp_type") != "preonly"
    # the point of the last Jacobian: SNES's iterate or the sliding wrapper's copy of it on the
    # curve; read in the solve that follows (a list, not the SNES: no reference cycle)
    linearised_at: list[PETSc.Vec] = []
    limited = [1.0]  # the factor KEPT_DET scaled the last Newton direction by
    if krylov or check:
        held = system.held() if krylov else None

        def post_solve(ksp: PETSc.KSP, rhs: PETSc.Vec, y: PETSc.Vec) -> None:
            if krylov:
                y.array[held] = 0.0
            if check:
                limited[0] = system.setup.step_within(system, linearised_at[0], y, KEPT_DET)
                if limited[0] < 1.0:
                    y.scale(limited[0])

        snes.getKSP().setPostSolve(post_solve)

    def objective(snes: PETSc.SNES, x: PETSc.Vec) -> float:
        point.at(x)
        return np.inf if check and not point.valid() else point.energy(energy)

    def residual(snes: PETSc.SNES, x: PETSc.Vec, b: PETSc.Vec) -> None:
        if check:
            point.at(x)
            if not point.valid():
                snes.setFunctionDomainError()
                return
        system.residual(snes, x, b)

    by_curvature = check and options.get("ksp_type") == "cg"
    step_length = _StepLength()

    def jacobian(snes: PETSc.SNES, x: PETSc.Vec, A: PETSc.Mat, P: PETSc.Mat) -> None:
        system.jacobian(snes, x, A, P)
        record.linear_solves += 1
        linearised_at[:] = [x]
        stepped = snes.getIterationNumber() > 0  # a Newton step was accepted since the last
        lam, before = step_length(snes, x), shift[0]
        if lam is not None:  # of the Newton step, not of the direction KEPT_DET scaled
            lam *= limited[0]
        if by_curvature and stepped:  # the last CG solve was this one's
            shift[0] = _curvature_shift(shift[0], snes.getKSP().getConvergedReason())
        elif stepped:
            shift[0] = _lowered(shift[0], EASED_SHIFT_FLOOR)
        if lam is not None:  # a step was accepted
            shift[0] = _after_step(before, shift[0], lam)
        if shift[0] > 0.0:
            diagonal = A.getDiagonal()
            scale = diagonal.norm(PETSc.NormType.NORM_1) / diagonal.getSize()
            diagonal.destroy()
            A.shift(shift[0] * scale)

    snes.setObjective(objective)
    snes.setFunction(residual, system.b)
    snes.setJacobian(jacobian, system.A, system.P)
    with options_scope(prefix, options):
        snes.setFromOptions()


def _after_step(before: float, eased: float, lam: float) -> float:
    """The Hessian shift after an accepted Newton step the line search cut to ``lam``.

    ``before``: the shift the step was taken with; ``eased``: the shift the other rules give.
    """
    if lam < SHORT_STEP:
        return max(10.0 * before, SHIFT_START, eased)
    return eased


class _StepLength:
    """The line search's lambda of the last accepted Newton step, measured from the iterates.

    petsc4py does not expose ``SNESLineSearchGetLambda``: lambda is ||x_k - x_(k-1)|| / ||y||,
    y the Newton direction (``SNESGetSolutionUpdate``, which the line search does not scale).
    Called with each Newton iterate (collective); holds a copy of the last one's owned part.
    """

    def __init__(self):
        self.previous: np.ndarray | None = None

    def __call__(self, snes: PETSc.SNES, x: PETSc.Vec) -> float | None:
        """Lambda of the step to x; ``None`` at a solve's first iterate."""
        lam = None
        if snes.getIterationNumber() > 0 and self.previous is not None:
            moved = x.comm.tompi4py().allreduce(float(np.sum((x.array_r - self.previous) ** 2)),
                                                op=MPI.SUM)
            direction = snes.getSolutionUpdate().norm()
            lam = np.sqrt(moved) / direction if direction > 0.0 else 1.0
        self.previous = x.array_r.copy()
        return lam


def _curvature_shift(shift: float, reason: int) -> float:
    """The Hessian shift after a CG solve: ``INDEFINITE_SHIFT`` up after negative curvature.

    Tenfold up (from ``INDEFINITE_SHIFT``) when CG met negative curvature, tenfold down (to 0
    below it) when it did not.
    """
    if reason == PETSc.KSP.ConvergedReason.DIVERGED_INDEFINITE_MAT:
        return max(10.0 * shift, INDEFINITE_SHIFT)
    return _lowered(shift, INDEFINITE_SHIFT)


def _lowered(shift: float, floor: float) -> float:
    """The Hessian shift tenfold down, or 0 if it is at ``floor`` or below it."""
    return shift / 10.0 if shift > floor else 0.0


def _record(record: EnergyResult, snes: PETSc.SNES) -> int:
    """Add a solve's counts to the record; its converged reason."""
    record.solves += 1
    record.iterations += snes.getIterationNumber()
    record.linear_iterations += snes.getLinearSolveIterations()
    reason = snes.getConvergedReason()
    record.reasons.append(int(reason))
    return reason


def _next_shift(shift: float, reason: int) -> float:
    """Raise the Hessian shift tenfold after a failed line search, else lower it tenfold."""
    if reason == PETSc.SNES.ConvergedReason.DIVERGED_LINE_SEARCH:
        return max(10.0 * shift, SHIFT_START)
    return _lowered(shift, SHIFT_START)


def _chi(eps: float, d: float) -> float:
    """Garanzha's regularised determinant (scalar version of ``forms.shape_energy.chi``)."""
    root = np.hypot(eps, d)
    return 0.5 * (d + root) if d > 0 else 0.5 * eps**2 / (root - d)


def _next_eps(eps: float, d: float, sigma: float) -> float:
    """Garanzha et al.'s eps update from the minimum determinant d (units of lam)."""
    mu = (1.0 - sigma) * _chi(eps, d)
    return max(EPS_FLOOR, 2.0 * np.sqrt(mu * (mu - d))) if d < mu else EPS_FLOOR


class _StopWhenValid:
    """Convergence test of :func:`untangle`'s solves that also stops at the first good iterate.

    Good: valid, and ``enough()`` (collective; not barely valid, ``UNTANGLED_MIN_DET``).
    Otherwise PETSc's default: ||F|| <= rtol ||F0|| or ``max_it`` steps.
    """

    def __init__(self, point, rtol: float, max_it: int, enough: Callable[[], bool]):
        self.point, self.rtol, self.max_it, self.enough = point, rtol, max_it, enough

    def __call__(self, snes, it: int, norms) -> int:
        _, _, fnorm = norms
        reason = PETSc.SNES.ConvergedReason
        if not np.isfinite(fnorm):
            return reason.DIVERGED_FNORM_NAN
        if it == 0:
            self.fnorm0 = fnorm
            return reason.ITERATING
        self.point.at(snes.getSolution())
        if self.point.valid() and self.enough():
            return reason.CONVERGED_ITS
        if fnorm <= self.rtol * self.fnorm0:
            return reason.CONVERGED_FNORM_RELATIVE
        return reason.ITERATING if it < self.max_it else reason.DIVERGED_MAX_IT


def _exponents(p: float) -> list[float]:
    """The continuation in p of :func:`improve`: 1, 2, 4, ... up to p (or p alone if p <= 1)."""
    stages = [1.0]
    while stages[-1] < p:
        stages.append(min(2.0 * stages[-1], p))
    return stages if p >= 1.0 else [p]



def untangle(
    X: dolfinx.fem.Function,
    bcs: list,
    orientation: np.ndarray,
    *,
    max_solves: int = 100,
    max_it: int = 10,
    theta: float = THETA,
    linear_solver: str = "auto",
    petsc_options_prefix: str = "ufl_smooth_untangle_",
    until_valid: bool = False,
    hessian: str = "projected",
) -> EnergyResult:
    """Remove inverted cells by minimising Garanzha's regularised barrier (X updated in place).

    The energy is ``forms.shape_energy.untangling_energy`` with a target determinant lam per
    cell (:meth:`_Energy.target_sizes`: the input's local size) and eps in units of lam.
    Each solve is at most ``max_it`` Newton steps (MUMPS LU or CG + GAMG, see
    ``linear_solver``; by default with the projected Newton matrix, see ``hessian``;
    backtracking on the energy; after a failed line search the next solve's Hessian is
    shifted, see :func:`_configure`); between solves eps follows Garanzha et al.'s rule:
    with sigma = max(1 - E/E_prev, ``SIGMA_FLOOR[hessian]``) and
    mu = (1 - sigma) chi(min D, eps), eps = 2 sqrt(mu (mu - min D)) if min D < mu, else
    ``EPS_FLOOR``. The loop ends when ``quality.count_inverted`` finds no inverted cell (at
    the nodes and quadrature points) and the least D / lam is at least ``UNTANGLED_MIN_DET``
    (or ``UNTANGLE_MORE_SOLVES`` solves after the first valid mesh; a solve among those that
    folds a cell again returns that mesh), or after ``max_solves`` solves.

    Args:
        X: node positions (``coordinates.coordinate_function`` of the integration mesh).
        bcs: Dirichlet conditions holding the boundary nodes.
        orientation: +-1 per owned cell (``orientation.mesh_orientation``).
        max_solves: at most this many SNES solves (values of eps).
        max_it: Newton iterations per solve.
        theta: weight of the area term (Garanzha et al.'s 1/128).
        linear_solver: ``auto`` (MUMPS LU up to ``KRYLOV_THRESHOLD`` unknowns, inexact
            Newton with CG + GAMG above), ``lu`` or ``krylov``.
        petsc_options_prefix: options prefix of the SNES.
        until_valid: end at the first Newton iterate with no inverted cell (and D / lam at
            least ``UNTANGLED_MIN_DET``), not at the end of its solve (what the robust default
            needs: a valid start for its next stages, not the barrier's minimiser).
        hessian: Newton's matrix: ``projected`` (the Hessian in F made positive
            semi-definite at every quadrature point, ``ufl_smooth.projected_newton``) or
            ``exact`` (UFL's second derivative, indefinite where cells are folded).

    Returns:
        The record of the run; ``converged`` is True iff no cell is left inverted.
    """
    return _untangle(_MeshSystem(X, bcs, orientation), max_solves=max_solves, max_it=max_it,
                     theta=theta, linear_solver=linear_solver, prefix=petsc_options_prefix,
                     until_valid=until_valid, hessian=hessian)


def _untangle(system, *, max_solves: int, max_it: int, theta: float, linear_solver: str,
              prefix: str, until_valid: bool = False,
              hessian: str = "projected") -> EnergyResult:
    """:func:`untangle` on an assembly backend (:class:`_MeshSystem` or a mixed mesh's)."""
    if hessian not in HESSIANS:
        raise ValueError(f"unknown hessian {hessian!r}; choose from {', '.join(HESSIANS)}")
    start = time.perf_counter()
    solver_name, linear = _linear_solver(system.vector.getSize(), linear_solver)
    setup = system.setup
    inverted_before = inverted = setup.count_inverted()
    record = EnergyResult(False, 0, 0, inverted_before, inverted, [], 0.0,
                          quadrature="interior" if setup.interior else "checked points",
                          linear_solver=solver_name)
    if inverted == 0:
        record.converged = True
        record.min_det_history.append(setup.min_det())
        record.wall_time_s = time.perf_counter() - start
        return record
    if not setup.mean_det() > 0:
        raise ValueError("the boundary encloses no positive area: nothing to untangle into")
    X, o = setup.positions, setup.parts
    lams = [s.target_sizes(x) for s, x in zip(o, X, strict=True)]
    scales = [lam.x.array[: len(s.orientation)] for lam, s in zip(lams, o, strict=True)]
    eps, th = setup.constants(1.0), setup.constants(theta)
    energies = [untangling_energy(x, s.o, lam, e, t, s.cellname, s.degree, s.interior)
                for x, s, lam, e, t in zip(X, o, lams, eps, th, strict=True)]
    energy = [dolfinx.fem.form(E) for E in energies]
    d = setup.min_det(scales)
    # Garanzha's rule from eps = 1 (the target determinant): eps ends near |min D| at folds.
    eps_value = _next_eps(1.0, d, 0.0)
    options = linear | {"snes_linesearch_type": "bt", "snes_max_it": max_it,
                        "snes_rtol": 1e-6, "snes_atol": 0.0, "snes_stol": 0.0,
                        "snes_max_funcs": 100 * max_it}
    point, shift = _Point(system), [0.0]
    residuals, hessians = setup.derivatives(energies)
    projections = []
    if hessian == "projected":
        projections = [ProjectedHessian(x, untangling_density_hessian(
            x, s.o, lam, e, t, s.cellname), shape_jacobian(x, s.o, s.cellname)[0], s.cellname,
            s.degree, s.interior)
            for x, s, lam, e, t in zip(X, o, lams, eps, th, strict=True)]
        hessians = [p.form for p in projections]
    valid, more = None, 0  # the first valid mesh, the solves after it
    try:
        snes = system.start(residuals, hessians, prefix)
        _configure(system, snes, point, energy, prefix, options, shift, check=False,
                   record=record)
        if projections:
            _project_before_assembly(snes, system, projections)
        if until_valid:
            snes.setConvergenceTest(_StopWhenValid(
                point, 1e-6, max_it, lambda: setup.min_det(scales) >= UNTANGLED_MIN_DET))
        record.min_det_history.append(d)
        for _ in range(max_solves):
            for e in eps:
                e.value = eps_value
            point.new_parameters()  # a new eps
            point.at(system.vector)
            E_prev = point.energy(energy)
            record.eps_history.append(float(eps_value))
            system.solve()
            reason = _record(record, snes)
            point.at(system.vector)
            E_now = point.energy(energy)
            record.energy_history.append(E_now)
            d = setup.min_det(scales)
            record.min_det_history.append(d)
            inverted = setup.count_inverted()
            if inverted == 0 and (d >= UNTANGLED_MIN_DET or more == UNTANGLE_MORE_SOLVES):
                break
            if inverted == 0:
                if valid is None:
                    valid = system.vector.copy()
                more += 1
            elif valid is not None:  # a solve past the valid mesh folded a cell again
                valid.copy(system.vector)  # returned (the history keeps the folded end)
                inverted = 0
                break
            shift[0] = _next_shift(shift[0], reason)
            floor = SIGMA_FLOOR[hessian]
            sigma = max(1.0 - E_now / E_prev, floor) if E_prev > 0 else floor
            eps_value = _next_eps(eps_value, d, sigma)
    finally:
        if valid is not None:
            valid.destroy()
        system.destroy()
        system.sync()
    record.inverted_cells = inverted
    record.converged = inverted == 0
    record.wall_time_s = time.perf_counter() - start
    return record


def _project_before_assembly(snes: PETSc.SNES, system, projections: list) -> None:
    """Make the SNES's Jacobian callback evaluate and project the Hessians in F first.

    Not where every projection is in its form (2D): the callback is left as it is.
    """
    projections = [projection for projection in projections if not projection.in_form]
    if not projections:
        return
    A, P, (assemble, args, kargs) = snes.getJacobian()

    def jacobian(snes: PETSc.SNES, x: PETSc.Vec, A: PETSc.Mat, P: PETSc.Mat) -> None:
        system.load(x)
        for projection in projections:
            projection.update()
        assemble(snes, x, A, P, *(args or ()), **(kargs or {}))

    snes.setJacobian(jacobian, A, P)


def improve(
    X: dolfinx.fem.Function,
    bcs: list,
    orientation: np.ndarray,
    *,
    p: float = 8.0,
    max_it: int = 30,
    rtol: float = 1e-8,
    linear_solver: str = "auto",
    petsc_options_prefix: str = "ufl_smooth_improve_",
    sliding=None,
    watch_worst: bool = False,
    target: str | None = None,
) -> EnergyResult:
    """Polish the worst cells of a valid mesh: minimise sum of w^p (X updated in place).

    ``w = |F|^2 / (2 D)`` (``forms.shape_energy.polish_density``) is 1 on the ideal cell and
    infinite on a flat one; a large p weights the worst cells. Newton's method (exact UFL
    Hessian, MUMPS LU or CG + GAMG) with a backtracking line search on the energy; a trial
    point with a cell inverted anywhere it is checked is a SNES domain error (and infinite
    energy), so the line search shortens the step.

    Straight from a poor mesh, Newton on w^8 is dominated by the worst cell and its Hessian
    is indefinite there: steps fold at once and the line search creeps (a perturbed 21 x 21
    grid with worst scaled Jacobian 0.04 stays at 0.04 after 30 steps). So p is reached by
    continuation, 1, 2, 4, ..., p, each stage started from the previous one's best iterate
    (from the third stage on, from the secant through the last two stages' best iterates
    instead, where a point on it is valid and lower in energy: ``SECANT_STEPS``).
    A stage whose line search fails (an indefinite Hessian gives no descent direction) is
    repeated up to ``STAGE_RETRIES`` times from its best iterate with a Levenberg-Marquardt
    shift of the Hessian, tenfold larger each time (see :func:`_configure`); a start whose
    worst cell is below ``SHIFTED_START_BELOW`` has the first shift from its first step. Whatever
    SNES does, X holds on return the valid iterate of least sum of w^p (at the requested p)
    seen in any stage, the input included: never folded, never worse in energy.

    Args:
        X: node positions of a valid mesh (no inverted cell, else ValueError).
        bcs: Dirichlet conditions holding the boundary nodes.
        orientation: +-1 per owned cell (``orientation.mesh_orientation``).
        p: the exponent (p = 1 is the Winslow functional, which can worsen the worst cell).
        max_it: Newton iterations per stage of the continuation.
        rtol: relative tolerance on the residual norm of the last stage (the stages before
            stop at ``CONTINUATION_RTOL`` if that is looser); a stage also ends when a step
            no longer lowers the energy by a relative 1e-14 (round-off).
        linear_solver: ``auto`` (MUMPS LU up to ``KRYLOV_THRESHOLD`` unknowns, inexact
            Newton with CG + GAMG above), ``lu`` or ``krylov``.
        petsc_options_prefix: options prefix of the SNES.
        sliding: a :class:`~ufl_smooth.sliding.SlidingBoundary`: its nodes slide along the
            boundary curve (``bcs`` then holds only its fixed nodes, ``sliding.bcs``).
        watch_worst: end the continuation in p after two stages in a row (from the second on)
            whose best iterates lower the worst cell shape (``quality.worst_shapes``) by more
            than ``WORST_DIP`` of the stage before's: the higher exponents then serve the
            energy's worst cell (w), not the shape measure the robust default judges the polish
            by. One dip is not enough: on gmsh's t11 quads the stages go 0.468, 0.462, 0.473,
            0.501, 0.532. Also after two stages in a row that leave it within
            ``WORST_STILL`` of where it was (a worst cell the boundary holds).
        target: the ideal quadrilateral, ``aspect`` (each cell's own box, so that only skew
            is removed) or ``ideal`` (the unit square); None: ``POLISH_TARGET``, or with
            ``sliding`` ``SLIDING_TARGET``.

    Returns:
        The record of the run: ``solves`` is the number of SNES solves (stages and their
        repeats), ``energy_history`` the
        energy at the requested p of the input and of every accepted Newton iterate.
    """
    return _improve(_MeshSystem(X, bcs, orientation), p=p, max_it=max_it, rtol=rtol,
                    linear_solver=linear_solver, prefix=petsc_options_prefix, sliding=sliding,
                    watch_worst=watch_worst,
                    energy=POLISH if target is None else polish_stage(target))


@dataclasses.dataclass(frozen=True)
class StageEnergy:
    """The energy :func:`_improve` minimises, per part and stage exponent q (a Constant).

    Attributes:
        energy: ``(X, part, q) -> form``: the part's energy (``part`` an :class:`_Energy`).
        density_hessian: ``(X, part, q) -> tensor``: its density's d^2 f / dF^2 (for the
            projected Newton matrix under CG, see ``PROJECTED_FROM``), or None (exact Hessian).
        name: the caller's name, for errors.
        quadrature: the record's ``quadrature`` (None: the polish's rule).
        stretch: ``(X, part) -> DG0 vector or None``: the ideal box of F in both
            (``forms.shape_energy.shape_jacobian``); None: no box.
    """

    energy: Callable
    density_hessian: Callable | None = None
    name: str = "improve"
    quadrature: str | None = None
    stretch: Callable | None = None


def polish_stage(target: str | None = None) -> StageEnergy:
    """The polish's sum of w^p against ``target`` (None: ``POLISH_TARGET`` when it is used)."""
    if target is not None and target not in POLISH_TARGETS:
        raise ValueError(f"unknown polish target {target!r}; choose one of {POLISH_TARGETS}")

    def stretch(x, s):
        aspect = (target or POLISH_TARGET) == "aspect" and s.cellname in ASPECT_CELLS
        return s.stretch(x) if aspect else None

    return StageEnergy(
        energy=lambda x, s, q: polish_energy(x, s.o, q, s.cellname, s.degree, s.interior,
                                             stretch(x, s)),
        density_hessian=lambda x, s, q: polish_density_hessian(x, s.o, q, s.cellname,
                                                               stretch(x, s)),
        stretch=stretch)


POLISH = polish_stage()
POLISH_SLIDING = polish_stage(SLIDING_TARGET)


def _improve(system, *, p: float, max_it: int, rtol: float, linear_solver: str, prefix: str,
             sliding=None, watch_worst: bool = False,
             energy: StageEnergy = POLISH) -> EnergyResult:
    """:func:`improve` on an assembly backend (:class:`_MeshSystem` or a mixed mesh's).

    ``energy``: what is minimised (the polish's sum of w^p, or another, e.g. the NSF of
    ``ufl_smooth.winslow``: one stage if ``p`` is 1), by the same continuation in p.
    """
    start = time.perf_counter()
    if sliding is not None and energy is POLISH:
        energy = POLISH_SLIDING
    solver_name, linear = _linear_solver(system.vector.getSize(), linear_solver)
    setup = system.setup
    if inverted := setup.count_inverted():
        raise ValueError(f"{energy.name} needs a valid mesh; {inverted} cells are inverted "
                         "(untangle first)")
    quadrature = energy.quadrature or ("interior" if setup.interior else "checked points")
    record = EnergyResult(False, 0, 0, 0, 0, [], 0.0, quadrature=quadrature,
                          linear_solver=solver_name)
    stage_p, target_p = setup.constants(1.0), setup.constants(p)
    stage_energies = [energy.energy(x, s, q)
                      for x, s, q in zip(setup.positions, setup.parts, stage_p, strict=True)]
    stage_energy = [dolfinx.fem.form(E) for E in stage_energies]
    target_energy = [dolfinx.fem.form(energy.energy(x, s, q))
                     for x, s, q in zip(setup.positions, setup.parts, target_p, strict=True)]
    # collective: every rank reaches it in the same callback; the input is valid (see above)
    point = _Point(system, valid=True)
    track = _Tracker(system, point, stage_energy, target_energy,
                     lambda: stage_p[0].value == target_p[0].value, rtol, max_it)
    record.energy_history.append(track.best_value)
    # read when GAMG makes its levels, in the solve: set for the solves, not at set-up
    level_options = POLISH_KRYLOV_OPTIONS if linear.get("pc_type") == "gamg" else {}
    options = linear | {"snes_linesearch_type": "bt", "snes_max_it": max_it,
                        "snes_max_funcs": 100 * max_it}
    if (level_options and system.vector.getSize() > SMOOTHED_AGGREGATION_FROM
            and all(s.mesh.topology.dim == 2 for s in setup.parts)):
        options["pc_gamg_agg_nsmooths"] = 1
    worst_before = setup.worst_shape()  # the start's; with watch_worst, the last stage's
    shift = [SHIFT_START if worst_before < SHIFTED_START_BELOW else 0.0]
    constrained = None
    residuals, hessians = setup.derivatives(stage_energies)
    projections = []
    projected = all(s.degree >= 2 and s.mesh.topology.dim == 2 for s in setup.parts)
    if solver_name == "cg-gamg" and energy.density_hessian is not None and projected:
        boxes = [energy.stretch(x, s) if energy.stretch else None
                 for x, s in zip(setup.positions, setup.parts, strict=True)]
        projections = [ProjectedHessian(x, energy.density_hessian(x, s, q),
                                        shape_jacobian(x, s.o, s.cellname, box)[0],
                                        s.cellname, s.degree, s.interior, box)
                       for x, s, q, box in zip(setup.positions, setup.parts, stage_p, boxes,
                                               strict=True)]
        hessians = [projection.form for projection in projections]
    try:
        snes = system.start(residuals, hessians, prefix)
        _configure(system, snes, point, stage_energy, prefix, options, shift, check=True,
                   record=record)
        if projections:
            _project_before_assembly(snes, system, projections)
        snes.setConvergenceTest(track.converged)
        constrained = sliding.attach(snes) if sliding is not None else None
        dips, still = 0, 0
        for stage, q in enumerate(_exponents(p)):
            for c in stage_p:
                c.value = q
            for projection in projections:
                projection.project = q >= PROJECTED_FROM
            iterations = record.iterations
            # a secant leaves a sliding boundary's curve
            secant = track.predict(snes) if stage and constrained is None else 0.0
            _solve_stage(system, snes, track, record, shift, prefix, level_options,
                         constrained)
            record.exponents.append({"p": q, "iterations": record.iterations - iterations,
                                     "secant": secant})
            if watch_worst:  # the stage's best iterate is in the parts now
                worst = record.exponents[-1]["worst"] = setup.worst_shape()
                change = worst - worst_before
                dips = dips + 1 if stage and change < -WORST_DIP * abs(worst_before) else 0
                still = still + 1 if abs(change) <= WORST_STILL * abs(worst_before) else 0
                if dips == 2 or still == 2:
                    break
                worst_before = worst
        record.converged = record.reasons[-1] > 0
    finally:
        if constrained is not None:
            constrained.destroy()
        system.destroy()
        record.energy_history.extend(track.history)
        track.restore_best()
    record.inverted_cells = setup.count_inverted()
    record.wall_time_s = time.perf_counter() - start
    return record


def _solve_stage(system, snes, track, record: EnergyResult, shift: list, prefix: str,
                 level_options: dict, constrained=None) -> None:
    """One stage of a minimisation; the parts hold its best iterate after it.

    SNES runs from the stage's start, and again up to ``STAGE_RETRIES`` times with a tenfold
    larger Hessian shift after a failed line search. The repeats continue the stage: their
    ``rtol`` is relative to the residual at the stage's start, not at the repeat's (a line
    search that fails near the minimiser, at round-off, would otherwise restart the count:
    the unstructured TFI quads' p = 1 stage took 7 steps, then 30 more, shifted, from a
    residual 150 times smaller to 1e-3 of that).
    """
    for attempt in range(1 + STAGE_RETRIES):
        track.start_stage(first=attempt == 0)
        if constrained is not None:
            constrained.rebase()  # the chart at the stage's start
        with options_scope(prefix, level_options):
            system.solve()
        track.finish_stage()
        reason = _record(record, snes)
        shift[0] = _next_shift(shift[0], reason)
        if reason != PETSc.SNES.ConvergedReason.DIVERGED_LINE_SEARCH:
            return


class _Tracker:
    """Convergence test of :func:`improve`'s stages; keeps the best valid iterates.

    Holds no SNES: it is handed to one as a plain callback.
    """

    def __init__(self, system, point: _Point, stage_energy: list, target_energy: list,
                 at_target, rtol: float, max_it: int):
        self.system, self.point, self.rtol, self.max_it = system, point, rtol, max_it
        self.stage_energy, self.target_energy = stage_energy, target_energy
        self.at_target = at_target  # whether the stage's p is the requested p
        self.best_x = system.vector.copy()
        self.stage_x = system.vector.copy()
        point.at(system.vector)
        self.best_value = point.energy(target_energy)
        self.history: list[float] = []
        self.last_end: PETSc.Vec | None = None  # the end of the stage before the last
        self.predicted_fnorm0: float | None = None

    def predict(self, snes: PETSc.SNES) -> float:
        """Before a stage (p set): start it on the secant through the last two stages' ends.

        Returns the step a taken along the secant (0: the start is the last stage's end).
        The stage's tolerance stays relative to the residual at the last stage's end (the
        start without the prediction): a better start is not asked to go further.
        """
        end = self.stage_x
        if self.last_end is None or not SECANT_STEPS:
            self.last_end = end.copy()
            return 0.0
        self.point.at(end)
        self.point.new_parameters()
        best = self.point.energy(self.stage_energy)
        secant, trial, chosen = end.duplicate(), end.duplicate(), 0.0
        secant.waxpy(-1.0, self.last_end, end)  # S - S'
        for a in SECANT_STEPS:
            trial.waxpy(a, secant, end)
            self.point.at(trial)
            if self.point.valid() and (value := self.point.energy(self.stage_energy)) < best:
                best, chosen = value, a
        if chosen:
            snes.computeFunction(end, trial)
            self.predicted_fnorm0 = trial.norm()
        trial.waxpy(chosen, secant, end)
        trial.copy(self.system.vector)  # the stage's start (the trials moved the vector)
        end.copy(self.last_end)
        for vector in (secant, trial):
            vector.destroy()
        return chosen

    def start_stage(self, first: bool = True) -> None:
        """Reset the stage's records to the current point (the previous stage's best).

        ``first``: the first solve of a stage (its repeats keep the residual it started at).
        """
        self.system.vector.copy(self.stage_x)
        self.point.at(self.system.vector)
        self.point.new_parameters()  # p has changed
        self.stage_value = self.previous = self.point.energy(self.stage_energy)
        if first:
            self.fnorm0, self.predicted_fnorm0 = self.predicted_fnorm0, None

    def converged(self, snes: PETSc.SNES, it: int, norms) -> int:
        """Relative residual test, round-off stagnation test; records the iterate."""
        _, _, fnorm = norms
        reason = PETSc.SNES.ConvergedReason
        if it == 0:
            if self.fnorm0 is None:
                self.fnorm0 = fnorm
            return reason.ITERATING
        x = snes.getSolution()
        self.point.at(x)
        if not self.point.valid():  # not an accepted point (a failed line search ends here)
            return reason.ITERATING if it < self.max_it else reason.DIVERGED_MAX_IT
        value = self.point.energy(self.stage_energy)
        target = value if self.at_target() else self.point.energy(self.target_energy)
        self.history.append(target)
        if value < self.stage_value:
            self.stage_value = value
            x.copy(self.stage_x)
        if target < self.best_value:
            self.best_value = target
            x.copy(self.best_x)
        stalled = abs(self.previous - value) <= 1e-14 * abs(value)
        self.previous = value
        rtol = self.rtol if self.at_target() else max(self.rtol, CONTINUATION_RTOL)
        if fnorm <= rtol * self.fnorm0:
            return reason.CONVERGED_FNORM_RELATIVE
        if stalled and abs(snes.getFunction()[0].dot(snes.getSolutionUpdate())) > (
                STALL_SLOPE * abs(value)):
            # not round-off: the Newton step promised a decrease that the line search cut to
            # nothing; the stage is retried shifted (DECISIONS.md "A stall far from ...")
            return reason.DIVERGED_LINE_SEARCH
        if stalled:
            return reason.CONVERGED_SNORM_RELATIVE
        return reason.ITERATING if it < self.max_it else reason.DIVERGED_MAX_IT

    def finish_stage(self) -> None:
        """Put the stage's best iterate into the parts."""
        self.stage_x.copy(self.system.vector)
        self.system.sync()

    def restore_best(self) -> None:
        """Put the best iterate at the requested p into the parts and free the copies."""
        self.best_x.copy(self.system.vector)
        self.system.sync()
        for vector in (self.best_x, self.stage_x, self.last_end):
            if vector is not None:
                vector.destroy()


__all__ = ["EnergyResult", "StageEnergy", "improve", "untangle"]
