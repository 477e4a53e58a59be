"""The API under failure: collective errors, no leaked PETSc options or objects, option rules."""

import gc
import pathlib
import re
import subprocess
import sys
import textwrap
import warnings
import weakref

import numpy as np
import pytest
from helpers import nodes_by_input_index, smoothing_problem
from mpi4py import MPI
from petsc4py import PETSc

import ufl_smooth
from ufl_smooth import gallery
from ufl_smooth.options import (
    LU_OPTIONS,
    NEWTON_KRYLOV_OPTIONS,
    OptionsScope,
    leftover_options,
    smoothing_options,
)

MPIEXEC = pathlib.Path(sys.executable).parent / "mpiexec"

# Each script breaks the input on rank 0 only; every rank must raise the same error.
ONE_RANK_FAILURES = {
    "nan": ("x[0, 0] = np.nan", "mesh", "NaN or infinity"),
    "inf": ("x[0, 1] = np.inf", "mesh", "NaN or infinity"),
    "zero-area": ("x[dofs[0, 1]] = x[dofs[0, 0]]", "mesh", "zero area"),
    "bad-target": ("", "target", "DG0 2x2 tensor Function"),
}

SCRIPT = """
import numpy as np
import ufl_smooth, dolfinx
from mpi4py import MPI
from ufl_smooth import gallery
from ufl_smooth.coordinates import mesh_with_coordinates, coordinate_function
comm = MPI.COMM_WORLD
mesh = gallery.perturbed_square(9)
X = coordinate_function(mesh)
x = X.x.array.reshape(-1, 2)
dofs = X.function_space.dofmap.list
kwargs = {{}}
if comm.rank == 0:
    {breakage}
if {target!r} == "target":
    scalar = dolfinx.fem.functionspace(mesh, ("DG", 0, (2, 2)) if comm.rank else ("DG", 0))
    kwargs["target"] = dolfinx.fem.Function(scalar)
try:
    ufl_smooth.smooth(mesh_with_coordinates(X), **kwargs)
except ValueError as error:
    print(f"rank {{comm.rank}} raised: {{error}}", flush=True)
"""


def run_on_two_ranks(script: str) -> subprocess.CompletedProcess:
    """Run a script under mpiexec -n 2; a hang fails the test after 120 s."""
    return subprocess.run([str(MPIEXEC), "-n", "2", sys.executable, "-c", script],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.serial
@pytest.mark.parametrize("case", ONE_RANK_FAILURES)
def test_failure_on_one_rank_raises_on_every_rank(case):
    breakage, kind, message = ONE_RANK_FAILURES[case]
    run = run_on_two_ranks(SCRIPT.format(breakage=breakage or "pass", target=kind))
    assert run.returncode == 0, run.stderr
    raised = re.findall(r"rank (\d) raised: ", run.stdout)
    assert sorted(raised) == ["0", "1"], run.stdout + run.stderr
    assert run.stdout.count(message) == 2, run.stdout


@pytest.mark.serial
def test_monitor_on_rank_zero_only():
    """``monitor=f if rank == 0 else None`` runs: the monitor decides no collective."""
    script = textwrap.dedent("""
        import pathlib
        import ufl_smooth
        from mpi4py import MPI
        from ufl_smooth import gallery
        calls = []
        monitor = (lambda *args: calls.append(args)) if MPI.COMM_WORLD.rank == 0 else None
        result = ufl_smooth.smooth(gallery.swan(11), monitor=monitor)
        print(f"rank {MPI.COMM_WORLD.rank} converged {result.converged} calls {len(calls)}")
    """)
    run = run_on_two_ranks(script)
    assert run.returncode == 0, run.stderr
    runs = dict(re.findall(r"rank (\d) converged True calls (\d+)", run.stdout))
    assert runs.keys() == {"0", "1"}, run.stdout
    assert int(runs["0"]) > 0 and runs["1"] == "0"


def _fresh_result():
    return ufl_smooth.smooth(gallery.perturbed_square(13), solver="newton", linear_solver="lu")


def _raising_monitor(iteration, *args):
    if iteration == 1:
        raise RuntimeError("monitor failed")


FAILED_RUNS = {
    "bad option": (dict(petsc_options={"snes_linesearch_type": "nonsense"}), Exception),
    "monitor": (dict(monitor=_raising_monitor, linear_solver="krylov"), RuntimeError),
    "linear solver": (dict(petsc_options={"ksp_type": "cg", "pc_type": "none",
                                          "ksp_max_it": 1, "ksp_error_if_not_converged": True},
                           solver="newton"), Exception),
}


@pytest.mark.mpi
@pytest.mark.parametrize("case", FAILED_RUNS)
def test_failed_run_leaves_no_options(case):
    kwargs, error = FAILED_RUNS[case]
    with pytest.raises(error):
        ufl_smooth.smooth(gallery.perturbed_square(13), **kwargs)
    assert leftover_options("ufl_smooth") == []
    reference = _fresh_result()
    again = _fresh_result()
    assert again.iterations == reference.iterations
    assert np.abs(nodes_by_input_index(again.mesh) - nodes_by_input_index(reference.mesh)).max() \
        <= 1e-12


def _resident_mb() -> float:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * 4096 / 2**20


@pytest.mark.serial
def test_thirty_runs_do_not_grow_memory():
    """Objects are freed: memory after 30 more runs stays where it was after 10."""
    mesh = gallery.swan(21)
    rss = []
    for run in range(40):
        ufl_smooth.smooth(mesh, linear_solver="krylov" if run % 2 else "lu")
        gc.collect()
        if run in (9, 39):
            rss.append(_resident_mb())
    assert rss[1] - rss[0] < 8.0, rss


@pytest.mark.mpi
def test_problem_is_collected_and_frees_its_objects():
    """No reference cycle through PETSc: the problem goes when its last reference does."""
    problem, _, _ = smoothing_problem(gallery.perturbed_square(9))
    snes = problem.solver
    alive = weakref.ref(problem)
    del problem
    gc.collect()
    assert alive() is None
    assert snes.handle == 0  # destroyed by the problem's __del__


@pytest.mark.mpi
def test_problem_as_context_manager():
    problem, X, _ = smoothing_problem(gallery.perturbed_square(9))
    with problem:
        assert problem.solve() > 0
        A = problem.A
    assert A.handle == 0


def test_user_options_override_key_by_key_or_replace_the_linear_solver():
    common = {"solver": "newton", "rtol": 1e-6, "atol": 0.0, "max_it": 5}
    krylov = dict(NEWTON_KRYLOV_OPTIONS)
    merged = smoothing_options(krylov, **common, user={"ksp_rtol": 1e-3})
    assert merged["ksp_type"] == "gmres" and merged["ksp_rtol"] == 1e-3
    replaced = smoothing_options(krylov, **common, user={"ksp_type": "cg", "pc_type": "gamg"})
    assert replaced["ksp_type"] == "cg" and "ksp_pc_side" not in replaced
    assert "pc_python_type" not in replaced
    assert smoothing_options(LU_OPTIONS, **common)["pc_factor_mat_solver_type"] == "mumps"


@pytest.mark.mpi
def test_user_linear_solver_is_used():
    result = ufl_smooth.smooth(gallery.perturbed_square(13), rtol=1e-8, petsc_options={
        "ksp_type": "gmres", "pc_type": "jacobi", "ksp_rtol": 1e-10, "ksp_max_it": 2000})
    assert result.converged and result.linear_solver == "user"


@pytest.mark.mpi
def test_user_line_search_is_kept_by_the_switch(monkeypatch):
    """Under ``solver="auto"`` a user's line search is not overwritten step by step."""
    seen = []
    original = PETSc.SNESLineSearch.setType

    def spy(self, kind):
        seen.append(kind)
        return original(self, kind)

    monkeypatch.setattr(PETSc.SNESLineSearch, "setType", spy)
    ufl_smooth.smooth(gallery.swan(11), petsc_options={"snes_linesearch_type": "bt"})
    assert seen == []
    ufl_smooth.smooth(gallery.swan(11))
    assert "basic" in seen  # the Newton steps' search is a pre-check (ufl_smooth.line_search)


@pytest.mark.mpi
def test_user_line_search_iterations_reach_the_newton_steps(monkeypatch):
    """A user's ``snes_linesearch_max_it`` holds in every Newton step: they take the ``l2``
    search with these secant iterations, though setting its type resets them to 1."""
    given = []
    original = PETSc.SNESLineSearch.setTolerances

    def spy(self, **tolerances):
        given.append(tolerances)
        return original(self, **tolerances)

    monkeypatch.setattr(PETSc.SNESLineSearch, "setTolerances", spy)
    result = ufl_smooth.smooth(gallery.engine(10), method="paper",
                               petsc_options={"snes_linesearch_max_it": 2})
    assert result.converged
    assert given == [{"max_its": 2}] * result.linear_solves


def test_options_scope_restores_what_was_there():
    database = PETSc.Options()
    database["scope_test_ksp_type"] = "cg"
    with OptionsScope("scope_test_", {"ksp_type": "gmres", "pc_type": "lu"}):
        assert database.getString("scope_test_ksp_type") == "gmres"
    assert database.getString("scope_test_ksp_type") == "cg"
    assert leftover_options("scope_test_") == ["scope_test_ksp_type"]
    del database["scope_test_ksp_type"]


@pytest.mark.mpi
def test_failure_warns_or_raises():
    with pytest.warns(ufl_smooth.SmoothingWarning, match="not converged"):
        result = ufl_smooth.smooth(gallery.swan(21), method="paper", max_it=2)
    assert not result.converged
    with pytest.raises(ufl_smooth.SmoothingError, match="not converged"):
        ufl_smooth.smooth(gallery.swan(21), method="paper", max_it=2, strict=True)


@pytest.mark.parametrize("kwargs,message", [
    ({"rtol": 0.0}, "rtol must be positive"), ({"rtol": -1}, "rtol must be positive"),
    ({"max_it": 0}, "max_it must be"), ({"solver": "bogus"}, "unknown solver"),
    ({"ghost": "bogus"}, "unknown ghost rule"), ({"target": "bogus"}, "unknown target"),
])
def test_arguments_are_validated(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ufl_smooth.smooth(gallery.uniform_square(3), **kwargs)


@pytest.mark.mpi
def test_old_names_still_work_with_a_warning():
    mesh = gallery.perturbed_square(9, "triangle")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        old = ufl_smooth.smooth(mesh, target="paper-eq31", boundary="orthogonal")
    renamed = [str(w.message) for w in caught if issubclass(w.category, DeprecationWarning)]
    assert len(renamed) == 3, renamed  # boundary=, the ghost "orthogonal", "paper-eq31"
    new = ufl_smooth.smooth(mesh, target="paper-triangle", ghost="normal")
    assert old.converged and (old.target, old.ghost) == (new.target, new.ghost)
    assert np.abs(old.mesh.geometry.x - new.mesh.geometry.x).max(initial=0.0) == 0.0


@pytest.mark.mpi
def test_timings_add_up():
    result = ufl_smooth.smooth(gallery.swan(21))
    phases = result.timings
    assert all(value >= 0.0 for value in phases.values()), phases
    assert sum(phases.values()) <= result.wall_time_s * 1.05
    assert MPI.COMM_WORLD.allreduce(len(phases)) == len(phases) * MPI.COMM_WORLD.size


@pytest.mark.serial
@pytest.mark.parametrize("suffix", [".msh", ".xdmf", ".bp"])
def test_write_failure_on_rank_zero_raises_on_every_rank(suffix):
    script = textwrap.dedent(f"""
        import pathlib
        import ufl_smooth
        from mpi4py import MPI
        from ufl_smooth import gallery
        from ufl_smooth.io import MshMesh, write_mesh
        mesh = gallery.swan(11)
        try:
            source = MshMesh(mesh, None, pathlib.Path("in.xdmf"))
            write_mesh(source, mesh, "/no/such/folder/out{suffix}")
        except OSError as error:
            print(f"rank {{MPI.COMM_WORLD.rank}} raised: {{error}}", flush=True)
    """)
    run = run_on_two_ranks(script)
    assert run.returncode == 0, run.stderr
    assert sorted(re.findall(r"rank (\d) raised: ", run.stdout)) == ["0", "1"], run.stdout
    assert run.stdout.count("output folder does not exist") == 2, run.stdout


@pytest.mark.mpi
def test_chain_rule_pattern_invariant_is_checked(monkeypatch):
    """Without the target map's own-cell zeros, a Q2 Jacobian does not fit: a clear error."""
    from ufl_smooth import target

    empty = ([np.empty(0, np.int64)], [np.empty(0, np.int64)], [np.empty(0)])
    monkeypatch.setattr(target, "own_cell_pattern", lambda *args: empty)
    with pytest.raises(RuntimeError, match="pattern does not cover"):
        smoothing_problem(gallery.perturbed_square(7, "quadrilateral", order=2))
    assert leftover_options("test_") == []
