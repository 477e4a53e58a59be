"""The ufl-smooth command: output keeps the input's structure; bad input fails cleanly."""

import json
import pathlib
import subprocess
import sys

import gmsh
import numpy as np
import pytest
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.cli import main
from ufl_smooth.io import gmsh_session, read_mesh, write_new_msh

EXE = pathlib.Path(sys.executable).parent / "ufl-smooth"


def _gallery_msh(tmp_path_factory, name: str, mesh) -> pathlib.Path:
    folder = MPI.COMM_WORLD.bcast(str(tmp_path_factory.mktemp("cli")) if MPI.COMM_WORLD.rank == 0
                                  else None)
    path = pathlib.Path(folder) / f"{name}.msh"
    write_new_msh(mesh, path)
    return path


@pytest.fixture(scope="module")
def swan_msh(tmp_path_factory):
    return _gallery_msh(tmp_path_factory, "swan", gallery.swan(21))


@pytest.fixture(scope="module")
def horseshoe_msh(tmp_path_factory):
    return _gallery_msh(tmp_path_factory, "horseshoe", gallery.horseshoe())


def _read(path):
    with gmsh_session():
        gmsh.open(str(path))
        tags, x, _ = gmsh.model.mesh.getNodes()
        types, etags, nodes = gmsh.model.mesh.getElements()
        groups = gmsh.model.getPhysicalGroups()
    return tags, x.reshape(-1, 3), [t.tolist() for t in etags], [n.tolist() for n in nodes], groups


@pytest.mark.mpi
def test_smooth_file_keeps_structure(swan_msh):
    out = swan_msh.with_name(f"out{MPI.COMM_WORLD.size}.msh")
    report = swan_msh.with_name(f"report{MPI.COMM_WORLD.size}.json")
    assert main([str(swan_msh), "-o", str(out), "--report", str(report), "-q"]) == 0
    if MPI.COMM_WORLD.rank == 0:
        before, after = _read(swan_msh), _read(out)
        assert np.array_equal(before[0], after[0])
        assert before[2:] == after[2:]
        moved = np.abs(after[1] - before[1]).max()
        assert moved > 1e-3
        data = json.loads(report.read_text())
        for key in ["converged", "iterations", "residual_history", "nsf_history",
                    "inverted_cells_before", "inverted_cells_after", "cells", "nodes",
                    "cell_type", "degree", "wall_time_s"]:
            assert key in data
        assert data["converged"] and data["inverted_cells_after"] == 0
        assert data["cells"] == 400 and data["nodes"] == 441
        assert data["cell_type"] == "quadrilateral" and data["degree"] == 1


@pytest.mark.mpi
def test_local_polish_option_reaches_smooth(horseshoe_msh):
    """``--polish local``: the report's polish stage covers a region, not the whole grid."""
    out = horseshoe_msh.with_name(f"local{MPI.COMM_WORLD.size}.msh")
    report = horseshoe_msh.with_name(f"local{MPI.COMM_WORLD.size}.json")
    assert main([str(horseshoe_msh), "-o", str(out), "--polish", "local", "--report", str(report),
                 "-q"]) == 0
    if MPI.COMM_WORLD.rank == 0:
        data = json.loads(report.read_text())
        assert data["converged"] and data["inverted_cells_after"] == 0
        polish = [stage for stage in data["stages"] if stage["stage"].startswith("polish")]
        assert polish and 0 < polish[0]["region_cells"] < data["cells"]


@pytest.mark.serial
def test_parallel_command_matches_serial(swan_msh):
    """The command's parallel read, solve and write give the serial file, to round-off.

    With the paper's method: its Newton iterations agree to round-off. The robust method's
    stop at their own tolerances, so its agreement is tested to 1e-8 (tests/test_contract.py).
    """
    serial, parallel = swan_msh.with_name("s.msh"), swan_msh.with_name("p.msh")
    paper = ["--method", "paper", "-q"]
    subprocess.run([str(EXE), str(swan_msh), "-o", str(serial), *paper], check=True)
    mpiexec = pathlib.Path(sys.executable).parent / "mpiexec"
    subprocess.run([str(mpiexec), "-n", "2", str(EXE), str(swan_msh), "-o", str(parallel),
                    *paper], check=True, timeout=300)
    assert np.abs(_read(serial)[1] - _read(parallel)[1]).max() <= 1e-10


@pytest.mark.mpi
def test_unconverged_writes_nothing(swan_msh):
    out = swan_msh.with_name(f"unconverged{MPI.COMM_WORLD.size}.msh")
    assert main([str(swan_msh), "-o", str(out), "--method", "paper", "--max-it", "2",
                 "-q"]) == 2
    assert not out.exists()
    leftovers = [p for p in swan_msh.parent.iterdir() if p.name.startswith(".")]
    assert leftovers == []


@pytest.mark.serial
@pytest.mark.parametrize(("name", "gmsh_type"), [("annulus", 9), ("annulus-quads", 10)])
def test_second_order_round_trip(tmp_path, name, gmsh_type):
    """An order-2 gmsh file in, the same file with moved interior nodes out; the mid-edge
    nodes of the circles stay on them."""
    source, out = tmp_path / "in.msh", tmp_path / "out.msh"
    assert main(["gallery", name, "--n", "4", "--order", "2", "-o", str(source)]) == 0
    assert main([str(source), "-o", str(out), "-q"]) == 0
    before, after = _read(source), _read(out)
    assert np.array_equal(before[0], after[0]) and before[2:] == after[2:]
    with gmsh_session():
        gmsh.open(str(out))
        assert list(gmsh.model.mesh.getElementTypes(2)) == [gmsh_type]
    radius = np.linalg.norm(before[1][:, :2], axis=1)
    on_circle = (np.abs(radius - 1) < 1e-12) | (np.abs(radius - 0.5) < 1e-12)
    assert np.abs(after[1][on_circle] - before[1][on_circle]).max() <= 1e-12
    assert np.abs(after[1][~on_circle] - before[1][~on_circle]).max() > 1e-4


def _run(args, cwd):
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.mark.serial
def test_version_and_python_m(swan_msh):
    import ufl_smooth

    version = _run(["--version"], swan_msh.parent)
    assert version.returncode == 0, version.stderr
    assert version.stdout == f"ufl-smooth {ufl_smooth.__version__}\n"
    module = subprocess.run([sys.executable, "-m", "ufl_smooth", "--version"],
                            capture_output=True, text=True, timeout=300)
    assert (module.returncode, module.stdout) == (0, version.stdout), module.stderr
    # The module form is the same command: same report, same exit status.
    script = _run(["quality", swan_msh.name], swan_msh.parent)
    module = subprocess.run([sys.executable, "-m", "ufl_smooth", "quality", swan_msh.name],
                            capture_output=True, text=True, cwd=swan_msh.parent, timeout=300)
    assert script.returncode == module.returncode == 3, module.stderr
    assert module.stdout == script.stdout and "inverted cells: 18" in module.stdout


@pytest.mark.mpi
def test_help_exits_zero_on_every_rank(capsys):
    assert main(["--help"]) == 0
    assert main(["quality", "--help"]) == 0
    out = capsys.readouterr().out
    if MPI.COMM_WORLD.rank == 0:
        assert "--plot-size" in out and "Exit status" in out and "3 the mesh has inverted" in out
    else:
        assert out == ""


@pytest.mark.serial
@pytest.mark.parametrize(("argv", "message"), [
    (["qualty", "swan.msh"], "unknown command 'qualty' (did you mean 'quality'?)"),
    (["galery", "swan", "-o", "g.msh"], "unknown command 'galery' (did you mean 'gallery'?)"),
    (["smoth", "swan.msh", "-o", "s.msh"], "unknown command 'smoth' (commands: quality, gallery"),
    (["gallery", "swan", "-o", "g.vtk"], "g.vtk: unknown mesh format (use .msh, .xdmf, .bp)"),
    (["gallery", "swan", "-o", "no/such/g.msh"], "no/such: output folder does not exist"),
    (["swan.msh", "-o", "s.msh", "--dpi", "50"], "--plot-size and --dpi set the --plot picture"),
    (["swan.msh", "-o", "s.msh", "--plot", "p.png", "--plot-size", "8by4"], "WIDTHxHEIGHT"),
    (["swan.msh", "-o", "s.msh", "--plot", "p.png", "--dpi", "5"], "--dpi 5: use 10 to 1200"),
    (["swan.msh", "-o", "s.msh", "--plot", "p.pdf"], "--plot writes a PNG picture"),
    (["quality", "swan.msh", "--worst", "-1"], "--worst must be 0 or more"),
])
def test_mistakes_fail_in_one_line(swan_msh, argv, message):
    """Typos and bad picture or gallery options: exit 1, one stderr line, nothing written."""
    before = sorted(swan_msh.parent.iterdir())
    run = _run(argv, swan_msh.parent)
    assert run.returncode == 1, run.stderr
    assert run.stderr.count("\n") == 1 and run.stderr.startswith("ufl-smooth: error: ")
    assert message in run.stderr and "Traceback" not in run.stderr
    assert sorted(swan_msh.parent.iterdir()) == before


@pytest.mark.serial
def test_an_existing_file_named_like_a_command_is_read_as_input(tmp_path, swan_msh):
    (tmp_path / "qualty").write_bytes(swan_msh.read_bytes())
    run = _run(["qualty", "-o", "out.msh", "-q"], tmp_path)
    assert run.returncode == 1 and "unknown mesh format" in run.stderr  # read, not a typo


@pytest.mark.mpi
def test_quality_exit_status_and_left_out_count(swan_msh, capsys):
    """Inverted cells: exit 3 and the count of unlisted ones; a clean mesh: exit 0."""
    assert main(["quality", str(swan_msh), "--worst", "4"]) == 3
    out = capsys.readouterr().out
    clean = swan_msh.with_name(f"clean{MPI.COMM_WORLD.size}.msh")
    assert main(["gallery", "annulus", "--n", "4", "-o", str(clean)]) == 0
    assert main(["quality", str(clean)]) == 0
    clean_out = capsys.readouterr().out
    if MPI.COMM_WORLD.rank == 0:
        assert "inverted cells: 18" in out  # the swan TFI at 21 x 21
        assert out.count("inverted at") == 4 and "  ... and 14 more\n" in out
        assert "inverted cells: 0\n" in clean_out and "more" not in clean_out


@pytest.mark.mpi
@pytest.mark.parametrize("suffix", [".xdmf", ".bp"])
@pytest.mark.parametrize("order", [1, 2])
def test_gallery_writes_xdmf_and_bp(swan_msh, suffix, order):
    out = swan_msh.with_name(f"gallery{MPI.COMM_WORLD.size}-{order}{suffix}")
    assert main(["gallery", "annulus-quads", "--n", "4", "--order", str(order),
                 "-o", str(out)]) == 0
    assert out.exists()
    if suffix == ".xdmf":
        assert out.with_suffix(".h5").is_file()
        mesh = read_mesh(out).mesh
        assert mesh.topology.index_map(2).size_global == 160
        assert mesh.geometry.cmaps[0].degree == order
    else:
        assert out.is_dir() and any(out.iterdir())


@pytest.mark.serial
def test_pyproject_packages_every_subpackage():
    """The wheel's explicit package list (needed for the forms/ mapping) misses none."""
    import tomllib

    root = pathlib.Path(__file__).parents[1]
    config = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {".".join(p.parent.relative_to(root).parts)
             for p in (root / "ufl_smooth").rglob("__init__.py")}
    assert found | {"ufl_smooth.data", "ufl_smooth.forms"} == set(config["packages"])
    assert config["package-dir"]["ufl_smooth.forms"] == "forms"
    assert (root / "ufl_smooth" / "data" / "lake_superior.poly").is_file()
