"""Property-based tests: whatever the mesh or the options, a valid mesh or a clear refusal.

The smoother must never crash, hang or hand back a folded mesh as converged.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.meshes import create_mesh
from ufl_smooth.options import SOLVERS
from ufl_smooth.target import GHOST_RULES, TARGETS

pytestmark = pytest.mark.serial
SETTINGS = settings(max_examples=12, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def _check(result):
    """A converged result is unfolded (and no worse than a valid input); others say why."""
    valid = result.inverted_cells_after == 0
    if result.method == "paper":
        assert result.converged == (result.reason > 0 and valid)
    else:
        assert result.converged == (valid and not result.shortfalls)
        if result.inverted_cells_before == 0:
            assert result.converged, result.shortfalls  # the contract for a valid input
    if result.converged:
        assert np.isfinite(result.mesh.geometry.x).all()


@SETTINGS
@given(amplitude=st.floats(0.0, 0.49), seed=st.integers(0, 10_000),
       cell=st.sampled_from(["quadrilateral", "triangle"]), n=st.integers(4, 14))
def test_random_perturbations(amplitude, seed, cell, n):
    mesh = gallery.perturbed_square(n, cell, amplitude=amplitude, seed=seed,
                                    comm=MPI.COMM_SELF)
    result = ufl_smooth.smooth(mesh, max_it=40)
    _check(result)
    if amplitude < 0.25:  # small perturbations do not fold: these must converge
        assert result.converged


def _random_domain(seed: int, quads: bool, size: float):
    """A random star-shaped polygon meshed by gmsh (triangles, or recombined quads)."""
    from ufl_smooth.io import gmsh_session, model_arrays

    rng = np.random.default_rng(seed)
    corners = rng.integers(3, 9)
    angles = np.sort(rng.uniform(0, 2 * np.pi, corners))
    radii = rng.uniform(0.4, 1.0, corners)
    with gmsh_session() as gmsh:
        gmsh.model.add("random")
        geo = gmsh.model.geo
        points = [geo.addPoint(r * np.cos(a), r * np.sin(a), 0.0, size)
                  for r, a in zip(radii, angles, strict=True)]
        lines = [geo.addLine(points[k], points[(k + 1) % corners]) for k in range(corners)]
        surface = geo.addPlaneSurface([geo.addCurveLoop(lines)])
        geo.synchronize()
        if quads:
            gmsh.model.mesh.setRecombine(2, surface)
        gmsh.model.mesh.generate(2)
        _, x, cells, cell, degree = model_arrays(gmsh)
    return create_mesh(MPI.COMM_SELF, cells, x, cell, degree)


@SETTINGS
@given(seed=st.integers(0, 10_000), quads=st.booleans(), size=st.floats(0.08, 0.3))
def test_random_gmsh_domains(seed, quads, size):
    try:
        mesh = _random_domain(seed, quads, size)
    except ValueError:  # gmsh produced a mix of cells (recombination left triangles)
        return
    result = ufl_smooth.smooth(mesh, max_it=40)
    _check(result)


@SETTINGS
@given(target=st.sampled_from([t for t in TARGETS if t != "current"]),
       ghost=st.sampled_from(GHOST_RULES), solver=st.sampled_from(SOLVERS),
       rtol=st.floats(1e-10, 1e-2), mesh_name=st.sampled_from(["swan", "triangles"]),
       method=st.sampled_from(["paper", "robust"]))
def test_random_options(target, ghost, solver, rtol, mesh_name, method):
    mesh = (gallery.swan(11, comm=MPI.COMM_SELF) if mesh_name == "swan"
            else gallery.perturbed_square(9, "triangle", amplitude=0.3, comm=MPI.COMM_SELF))
    try:
        result = ufl_smooth.smooth(mesh, method=method, target=target, ghost=ghost,
                                   solver=solver, rtol=rtol, max_it=30)
    except ValueError as error:  # a refusal must be one clear line (paper-triangle on quads)
        assert str(error) and "\n" not in str(error)
        return
    _check(result)
