"""The energy stages' residual without dolfinx's lifting equals dolfinx's lifted residual.

``untangle._MeshSystem.residual`` assembles the gradient of the energy and writes x - g into
the held rows, leaving out ``apply_lifting`` (b += H (g - x), zero when the held dofs hold their
values). Compared with dolfinx's ``assemble_residual`` on meshes with held boundary nodes, 2D
and 3D, at iterates that hold the boundary values and at some that do not (there the lifting
is not zero and the residual falls back to dolfinx's).
"""

import sys

import dolfinx.fem.petsc
import numpy as np
import pytest
from helpers import interior_perturbation, max_over_ranks
from mpi4py import MPI
from petsc4py import PETSc
from ufl_smooth.forms.shape_energy import polish_energy, untangling_energy

from ufl_smooth import gallery
from ufl_smooth.coordinates import boundary_condition, coordinate_function
from ufl_smooth.orientation import mesh_orientation

untangle = sys.modules["ufl_smooth.untangle"]
pytestmark = pytest.mark.mpi

MESHES = {
    "triangle": lambda: gallery.perturbed_square(7, "triangle"),
    "quadrilateral": lambda: gallery.perturbed_square(7, "quadrilateral"),
    "quadrilateral-q2": lambda: gallery.perturbed_square(5, "quadrilateral", order=2),
    "hexahedron": lambda: gallery.perturbed_cube(4, "hexahedron", 0.2),
    "tetrahedron": lambda: gallery.perturbed_cube(4, "tetrahedron", 0.15),
    "hexahedron-q2": lambda: gallery.perturbed_cube(3, "hexahedron", 0.2, order=2),
}


def _system(mesh, energy: str):
    """A ``_MeshSystem`` with the boundary held and its SNES on the polish or barrier energy."""
    X = coordinate_function(mesh)
    bc = boundary_condition(X)
    system = untangle._MeshSystem(X, [bc], mesh_orientation(X))
    setup = system.setup
    part = setup.parts[0]
    if energy == "polish":
        E = polish_energy(X, part.o, setup.constants(4.0)[0], part.cellname, part.degree,
                          part.interior)
    else:
        lam = part.target_sizes(X)
        E = untangling_energy(X, part.o, lam, setup.constants(1e-2)[0],
                              setup.constants(untangle.THETA)[0], part.cellname,
                              part.degree, part.interior)
    snes = system.start(*setup.derivatives([E]), f"test_residual_{energy}_")
    return system, snes, X, bc


def _local(v) -> np.ndarray:
    """Owned and ghost entries of a ghosted PETSc vector."""
    with v.localForm() as local:
        return local.array_r.copy()


def _both(system, snes, x, monkeypatch):
    """(the system's residual, dolfinx's lifted residual) at x (owned and ghost entries), and
    whether the system's residual called dolfinx's."""
    lifted = dolfinx.fem.petsc.assemble_residual
    calls = []
    monkeypatch.setattr(dolfinx.fem.petsc, "assemble_residual",
                        lambda *args, **kwargs: calls.append(1) or lifted(*args, **kwargs))
    new, old = system.b.duplicate(), system.b.duplicate()
    system.residual(snes, x, new)
    monkeypatch.setattr(dolfinx.fem.petsc, "assemble_residual", lifted)
    lifted(snes, x, old, **system._residual_args)
    values = _local(new), _local(old), bool(calls)
    new.destroy()
    old.destroy()
    return values


@pytest.mark.parametrize("energy", ["polish", "barrier"])
@pytest.mark.parametrize("name", list(MESHES))
def test_residual_equals_lifted_residual(name, energy, monkeypatch):
    """At iterates whose held dofs hold their values the lifting is zero: the same vector."""
    system, snes, X, bc = _system(MESHES[name](), energy)
    try:
        owned = len(X.x.petsc_vec.array_r)
        step = interior_perturbation(X, bc)[:owned]
        x = X.x.petsc_vec.copy()
        scale = max_over_ranks(float(np.abs(X.x.array).max()))
        for t in (0.0, 0.01, -0.02):  # the input and two interior moves
            x.array_w[:] = X.x.petsc_vec.array_r  # X is moved to x by each residual
            x.array_w[:] += t * scale * step
            new, old, fell_back = _both(system, snes, x, monkeypatch)
            assert not fell_back  # the unlifted assembly was taken
            size = max_over_ranks(float(np.abs(old).max()))
            assert size > 0.0
            assert max_over_ranks(float(np.abs(new - old).max())) <= 1e-14 * size
            held = bc.dof_indices()[0]
            assert max_over_ranks(float(np.abs(new[held]).max(initial=0.0))) == 0.0
        x.destroy()
    finally:
        system.destroy()


@pytest.mark.parametrize("name", ["quadrilateral", "hexahedron"])
def test_residual_off_the_held_values_is_lifted(name, monkeypatch):
    """Held dofs away from their values: the lifting is not zero, and is applied."""
    system, snes, X, bc = _system(MESHES[name](), "polish")
    try:
        x = X.x.petsc_vec.copy()
        held = bc.dof_indices()[0]
        held = held[held < len(x.array_r)]
        x.array_w[held] += 1e-3
        new, old, fell_back = _both(system, snes, x, monkeypatch)
        assert fell_back
        # the plain assembled gradient differs from the lifted one ...
        plain = system.b.duplicate()
        with plain.localForm() as local:
            local.set(0.0)
        dolfinx.fem.petsc.assemble_vector(plain, system._residual_args["residual"])
        plain.ghostUpdate(addv=PETSc.InsertMode.ADD,
                          mode=PETSc.ScatterMode.REVERSE)
        free = np.setdiff1d(np.arange(len(x.array_r)), held)
        lift = MPI.COMM_WORLD.allreduce(
            float(np.abs(plain.array_r[free] - old[free]).max(initial=0.0)), op=MPI.MAX)
        assert lift > 1e-8 * max_over_ranks(float(np.abs(old).max()))
        plain.destroy()
        # ... and the system's residual is the lifted one
        assert max_over_ranks(float(np.abs(new - old).max())) == 0.0
        x.destroy()
    finally:
        system.destroy()


@pytest.mark.parametrize("name", ["quadrilateral", "hexahedron"])
def test_polish_unchanged_by_the_residual(name, monkeypatch):
    """The polish ends at the same nodes with the new residual as with dolfinx's lifted one."""
    mesh = MESHES[name]()
    ends = []
    for lifted in (False, True):
        if lifted:
            monkeypatch.setattr(untangle._MeshSystem, "residual",
                                lambda self, snes, x, b: dolfinx.fem.petsc.assemble_residual(
                                    snes, x, b, **self._residual_args))
        X = coordinate_function(mesh)
        record = untangle.improve(X, [boundary_condition(X)], mesh_orientation(X), p=4.0,
                                  linear_solver="lu")
        ends.append((X.x.array.copy(), record.iterations))
    (new, steps_new), (old, steps_old) = ends
    assert steps_new == steps_old > 0
    assert max_over_ranks(float(np.abs(new - old).max())) <= 1e-12
