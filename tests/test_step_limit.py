"""The minimisations' step limit: a Newton step keeps every det J above ``KEPT_DET`` of its
value (``untangle._Parts.step_within``)."""

import numpy as np
import pytest
from helpers import max_over_ranks
from mpi4py import MPI
from test_untangle import setup
from test_untangle_projected import MESHES

from ufl_smooth import gallery, untangle
from ufl_smooth.quality import jacobian_determinants


def oriented_dets(X, x, orientation) -> np.ndarray:
    """det J * orientation at quality's points of the owned cells, at the positions x."""
    X.x.petsc_vec.array[:] = x.array_r
    X.x.scatter_forward()
    return jacobian_determinants(X) * np.reshape(orientation, (-1, 1))


def keeps(X, x, y, a: float, orientation, floor: np.ndarray) -> bool:
    """Whether every det J of x - a y is at least ``floor`` (on every rank)."""
    z = x.copy()
    z.axpy(-a, y)
    held = bool(np.all(oriented_dets(X, z, orientation) >= floor))
    z.destroy()
    return X.function_space.mesh.comm.allreduce(held, op=MPI.LAND)


def step(mesh, size: float):
    """X, the positions x, a smooth direction y of amplitude ``size`` times the mesh's extent
    (a function of the position: the same on any number of ranks) and the orientation."""
    X, _, orientation = setup(mesh)
    x = X.x.petsc_vec.copy()
    d = X.function_space.dofmap.index_map_bs
    points = X.x.petsc_vec.array_r.reshape(-1, d)
    waves = np.sin(7.0 * points + 3.0 * points[:, ::-1] + np.arange(d))
    y = x.duplicate()
    y.array[:] = (size * waves).ravel()
    return X, x, y, orientation


@pytest.mark.mpi
@pytest.mark.parametrize("case", ["Q1", "P2", "Q1-3D"])
def test_a_step_that_would_crush_cells_is_halved_until_each_det_keeps_a_tenth(case):
    """The returned a is the largest of 1, 1/2, 1/4, ... with every det J of x - a y at least
    ``KEPT_DET`` of its value at x (checked with ``quality.jacobian_determinants``), and X
    holds x again after the call."""
    X, x, y, orientation = step(MESHES[case](), 0.3)
    system = untangle._MeshSystem(X, [], orientation)
    a = system.setup.step_within(system, x, y, untangle.KEPT_DET)
    assert max_over_ranks(np.abs(X.x.petsc_vec.array_r - x.array_r).max()) == 0.0
    floor = untangle.KEPT_DET * oriented_dets(X, x, orientation)
    assert a < 1.0
    assert np.log2(a) == round(np.log2(a))
    assert keeps(X, x, y, a, orientation, floor)
    assert not keeps(X, x, y, 2.0 * a, orientation, floor)
    for v in (x, y):
        v.destroy()


@pytest.mark.mpi
def test_a_step_that_keeps_every_det_is_taken_whole():
    X, x, y, orientation = step(MESHES["Q1"](), 1e-3)
    system = untangle._MeshSystem(X, [], orientation)
    assert system.setup.step_within(system, x, y, untangle.KEPT_DET) == 1.0
    for v in (x, y):
        v.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("cell", ["quadrilateral", "triangle"])
def test_the_step_limit_changes_the_path_not_the_minimiser(monkeypatch, cell):
    """On a strongly perturbed square the polish's first steps at p = 1 would crush cells and
    are halved; without the limit the same minimiser of sum w^p is reached."""
    mesh = gallery.perturbed_square(12, cell, amplitude=0.4, seed=3)
    limited, nodes, energies = [], [], []
    step_within = untangle._Parts.step_within

    def spy(self, *args):
        limited.append(step_within(self, *args))
        return limited[-1]

    for rule in (spy, lambda self, *args: 1.0):
        monkeypatch.setattr(untangle._Parts, "step_within", rule)
        X, bc, orientation = setup(mesh)
        record = untangle.improve(X, [bc], orientation, p=8.0, rtol=1e-10)
        assert record.converged and record.inverted_cells == 0
        nodes.append(X.x.array.copy())
        energies.append(record.energy_history[-1])
    assert min(limited) < 1.0
    assert abs(energies[1] - energies[0]) <= 2e-14 * energies[0]
    assert max_over_ranks(np.abs(nodes[1] - nodes[0]).max()) <= 1e-9
