"""The contract's NSF minimised: Eq. 45 itself as a cell energy (the 3D robust default's stage).

In 2D the polish's first exponent is Eq. 45: w = |F|^2 / (2 D) is its density. In 3D it is not:
the polish's w = |F|^2 / (3 D^(2/3)) is scale-free, while Eq. 45's density is
|cof F|^2 / (2 |det F|) (tr(g^-1) sqrt(g) / 2, Winslow's functional of the inverse map), and
no stage of the robust default lowers the NSF the contract judges by. On gmsh's extruded plate
with two holes (1,664 hexahedra, ``corpus3d``) every exponent of the polish raises it, from
the input's 221.338 to 221.346 (p = 1) and 222.906 (p = 16), while the worst cell, a boundary
cell, cannot move: the input came back as a failure. Eq. 45 minimised from the input ends at
220.901 in 4 Newton steps with the worst cell and angle unchanged.

:func:`minimise_nsf` is :func:`ufl_smooth.untangle.improve`'s loop (``untangle._improve``, one
stage: exact UFL Hessian, MUMPS LU or CG + GAMG, a line search on the energy that rejects any
trial point with an inverted cell, the best valid iterate kept) on the compiled form of the
contract's NSF (``quality.SmoothnessFunctional``'s form).
"""

import dolfinx
import numpy as np

from ufl_smooth.forms.harmonic_map import SIMPLICES, quadrature_degree, smoothness_functional
from ufl_smooth.untangle import EnergyResult, StageEnergy, _improve, _MeshSystem


def nsf_energy(X: dolfinx.fem.Function):
    """Eq. 45 on X as the contract measures it (``quality.SmoothnessFunctional``'s form)."""
    mesh = X.function_space.mesh
    cellname = mesh.basix_cell().name
    degree = quadrature_degree(cellname, mesh.geometry.cmaps[0].degree) + 2
    return smoothness_functional(X, degree, cellname in SIMPLICES)


def minimise_nsf(X: dolfinx.fem.Function, bcs: list, orientation: np.ndarray, *,
                 max_it: int = 30, rtol: float = 1e-8, linear_solver: str = "auto",
                 petsc_options_prefix: str = "ufl_smooth_nsf_") -> EnergyResult:
    """Minimise Eq. 45 over the free nodes of a valid mesh (X updated in place; collective).

    Newton's method on the exact Hessian with a backtracking line search on the NSF; a trial
    point with an inverted cell (``quality.count_inverted``) has infinite energy, so the
    iterates stay valid. A solve whose line search fails is repeated from its best iterate
    with a shifted Hessian (as a stage of ``improve``). X holds on return the valid iterate of
    least NSF, the input included.

    Args:
        X: node positions of a valid mesh (no inverted cell, else ValueError).
        bcs: Dirichlet conditions holding the boundary nodes.
        orientation: +-1 per owned cell (``orientation.mesh_orientation``).
        max_it: Newton iterations per solve.
        rtol: relative tolerance on the residual norm; a solve also ends when a step no
            longer lowers the NSF by a relative 1e-14 (round-off).
        linear_solver: ``auto`` (MUMPS LU up to ``untangle.KRYLOV_THRESHOLD`` unknowns,
            CG + GAMG above), ``lu`` or ``krylov``.
        petsc_options_prefix: options prefix of the SNES.

    Returns:
        The record of the run (``energy_history``: the NSF of the input and of every
        accepted Newton iterate).
    """
    energy = StageEnergy(energy=lambda x, part, q: nsf_energy(x), name="minimise_nsf",
                         quadrature="Eq. 45's")
    return _improve(_MeshSystem(X, bcs, orientation), p=1.0, max_it=max_it, rtol=rtol,
                    linear_solver=linear_solver, prefix=petsc_options_prefix, energy=energy)


__all__ = ["minimise_nsf", "nsf_energy"]
