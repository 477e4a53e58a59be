"""forms/harmonic_map.py: compiles with ffcx and assembles the package's residual."""

import pathlib
import runpy
import subprocess
import sys

import dolfinx
import dolfinx.fem.petsc
import pytest
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.coordinates import coordinate_function
from ufl_smooth.orientation import mesh_orientation
from ufl_smooth.problem import SmoothingProblem
from ufl_smooth.target import build_target

FOLDER = pathlib.Path(__file__).parents[1] / "forms"
FORMS = FOLDER / "harmonic_map.py"


@pytest.mark.serial
@pytest.mark.parametrize("name", ["harmonic_map", "shape_energy"])
def test_ffcx_compiles_the_form_file(tmp_path, name):
    subprocess.run([sys.executable, "-m", "ffcx", str(FOLDER / f"{name}.py"), "-d",
                    str(tmp_path)], check=True, capture_output=True)
    import ffcx.codegeneration

    include = ffcx.codegeneration.get_include_path()
    subprocess.run(["gcc", "-c", "-std=c17", "-I", str(include), "-o", str(tmp_path / "f.o"),
                    str(tmp_path / f"{name}.c")], check=True, capture_output=True)
    assert (tmp_path / "f.o").stat().st_size > 0


@pytest.mark.mpi
def test_form_file_residual_matches_package():
    namespace = runpy.run_path(str(FORMS))
    mesh = gallery.perturbed_square(9, "quadrilateral", amplitude=0.4, seed=2)
    X = coordinate_function(mesh)
    target = build_target(X, "neighbour", orientation=mesh_orientation(X))
    problem = SmoothingProblem(X, target, [], petsc_options_prefix="forms_")
    b = problem.b.duplicate()
    problem.solver.computeFunction(X.x.petsc_vec, b)

    compiled = dolfinx.fem.compile_form(MPI.COMM_WORLD, namespace["F"])
    form = dolfinx.fem.create_form(
        compiled, [X.function_space], mesh, {},
        {namespace["X"]: X, namespace["target_jacobian"]: problem.T}, {},
    )
    b_file = dolfinx.fem.petsc.assemble_vector(form)
    b_file.ghostUpdate(addv=2, mode=1)  # ADD, REVERSE
    b_file.axpy(-1.0, b)
    assert b_file.norm() <= 1e-13 * b.norm()
    assert b.norm() > 0
