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
from ufl_smooth.io import gmsh_session, write_new_msh

EXE = pathlib.Path(sys.executable).parent / "ufl-smooth"


@pytest.fixture(scope="module")
def swan_msh(tmp_path_factory):
    folder = MPI.COMM_WORLD.bcast(str(tmp_path_factory.mktemp("cli")) if MPI.COMM_WORLD.rank == 0
                                  else None)
    path = pathlib.Path(folder) / "swan.msh"
    write_new_msh(gallery.swan(21), path)
    return path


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


@pytest.mark.serial
def test_parallel_command_matches_serial(swan_msh):
    serial, parallel = swan_msh.with_name("s.msh"), swan_msh.with_name("p.msh")
    subprocess.run([str(EXE), str(swan_msh), "-o", str(serial), "-q"], check=True)
    mpiexec = pathlib.Path(sys.executable).parent / "mpiexec"
    subprocess.run([str(mpiexec), "-n", "2", str(EXE), str(swan_msh), "-o", str(parallel), "-q"],
                   check=True, timeout=300)
    assert np.abs(_read(serial)[1] - _read(parallel)[1]).max() <= 1e-10


@pytest.mark.mpi
def test_unconverged_writes_nothing(swan_msh):
    out = swan_msh.with_name(f"unconverged{MPI.COMM_WORLD.size}.msh")
    assert main([str(swan_msh), "-o", str(out), "--max-it", "2", "-q"]) == 2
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
