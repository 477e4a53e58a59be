"""What the user meets: bad input fails cleanly, outputs in every format, in-place, reports."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from mpi4py import MPI

from ufl_smooth import gallery
from ufl_smooth.cli import main
from ufl_smooth.io import gmsh_session, read_mesh, write_new_msh

EXE = pathlib.Path(sys.executable).parent / "ufl-smooth"


def _discrete(path, x, cells, element_type, dim=2):
    """A .msh file (format 2.2) with the given nodes and cells on one discrete entity."""
    with gmsh_session() as gmsh:
        gmsh.model.add("m")
        entity = gmsh.model.addDiscreteEntity(dim)
        x = np.asarray(x, dtype=float)
        xyz = np.column_stack([x, np.zeros((len(x), 3 - x.shape[1]))])
        gmsh.model.mesh.addNodes(dim, entity, np.arange(1, len(x) + 1), xyz.ravel())
        gmsh.model.mesh.addElementsByType(entity, element_type, [], np.ravel(cells))
        gmsh.option.setNumber("Mesh.MshFileVersion", 2.2)
        gmsh.write(str(path))


def _generated(path, dim, order=1):
    """A gmsh-generated mesh of a unit line, square or cube, of the given order."""
    with gmsh_session() as gmsh:
        gmsh.model.add("m")
        {1: lambda: gmsh.model.occ.addLine(gmsh.model.occ.addPoint(0, 0, 0),
                                           gmsh.model.occ.addPoint(1, 0, 0)),
         2: lambda: gmsh.model.occ.addRectangle(0, 0, 0, 1, 1),
         3: lambda: gmsh.model.occ.addBox(0, 0, 0, 1, 1, 1)}[dim]()
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.3)
        gmsh.model.mesh.generate(dim)
        gmsh.model.mesh.setOrder(order)
        gmsh.write(str(path))


def _one_quadrilateral_beside_triangles(path):
    """A mixed mesh: one square cell beside a triangulated 2 x 1 rectangle."""
    with gmsh_session() as gmsh:
        gmsh.model.add("m")
        square = gmsh.model.occ.addRectangle(0, 0, 0, 1, 1)
        rest = gmsh.model.occ.addRectangle(1, 0, 0, 2, 1)
        gmsh.model.occ.fragment([(2, square)], [(2, rest)])
        gmsh.model.occ.synchronize()
        for _, curve in gmsh.model.getBoundary([(2, square)], oriented=False):
            gmsh.model.mesh.setTransfiniteCurve(curve, 2)
        gmsh.model.mesh.setTransfiniteSurface(square)
        gmsh.model.mesh.setRecombine(2, square)
        gmsh.model.addPhysicalGroup(2, [square, rest], name="domain")
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.3)
        gmsh.model.mesh.generate(2)
        gmsh.write(str(path))


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    name = str(tmp_path_factory.mktemp("reliability")) if MPI.COMM_WORLD.rank == 0 else None
    folder = pathlib.Path(MPI.COMM_WORLD.bcast(name))
    write_new_msh(gallery.swan(11), folder / "swan.msh")
    if MPI.COMM_WORLD.rank == 0:
        square = [[0, 0], [1, 0], [1, 1], [0, 1]]
        _discrete(folder / "nan.msh", [[0, 0], [1, 0], [1, 1], [np.nan, 1]], [1, 2, 3, 4], 3)
        _discrete(folder / "one-cell.msh", square, [1, 2, 3, 4], 3)
        _one_quadrilateral_beside_triangles(folder / "one-quadrilateral.msh")
        _discrete(folder / "inf.msh", [[0, 0], [1, 0], [np.inf, 1], [0, 1]], [1, 2, 3, 4], 3)
        _discrete(folder / "zero-area.msh", [[0, 0], [1, 0], [1, 0], [0, 1]], [1, 2, 3, 4], 3)
        _discrete(folder / "not-planar.msh", [[*p, z] for p, z in zip(square, [0, 0, 1, 0],
                                                                     strict=True)],
                  [1, 2, 3, 4], 3)
        _discrete(folder / "serendipity.msh", square + [[.5, 0], [1, .5], [.5, 1], [0, .5]],
                  [1, 2, 3, 4, 5, 6, 7, 8], 16)
        _generated(folder / "line.msh", 1)
        _generated(folder / "cubic-tetrahedra.msh", 3, order=3)
        _generated(folder / "cubic-triangles.msh", 2, order=3)
        (folder / "text.msh").write_text("this is not a mesh\n")
        (folder / "empty.msh").write_text("")
        (folder / "truncated.msh").write_text((folder / "swan.msh").read_text()[:3000])
        (folder / "bad.xdmf").write_text("<Xdmf><Domain></Domain></Xdmf>\n")
    MPI.COMM_WORLD.barrier()
    return folder


BAD_FILES = {
    "missing": ("missing.msh", "no such file"),
    "not a mesh": ("text.msh", "not a readable gmsh mesh"),
    "empty": ("empty.msh", "empty"),
    "truncated": ("truncated.msh", ""),
    "1D mesh": ("line.msh", "1D mesh"),
    "cubic tetrahedra": ("cubic-tetrahedra.msh", "unsupported cell type"),
    "serendipity quads": ("serendipity.msh", "unsupported cell type"),
    "cubic triangles": ("cubic-triangles.msh", "unsupported cell type"),
    "NaN": ("nan.msh", "NaN"),
    "infinity": ("inf.msh", "infinity"),
    "zero-area cell": ("zero-area.msh", "zero area"),
    "not planar": ("not-planar.msh", "plane"),
    "bad XDMF": ("bad.xdmf", "XDMF"),
}
BAD_OPTIONS = {
    "unknown target": (["--target", "nonsense"], "invalid choice"),
    "unknown solver": (["--solver", "magic"], "invalid choice"),
    "unknown linear solver": (["--linear-solver", "qr"], "invalid choice"),
    "negative rtol": (["--rtol", "-1"], "--rtol"),
    "not a number": (["--max-it", "many"], "invalid int"),
    "missing folder": (["-o", "/no/such/folder/x.msh"], "does not exist"),
    "unknown format": (["-o", "OUT.vtk"], "unknown output format"),
    "overwrite input": (["-o", "swan.msh"], "refusing to overwrite"),
    "in place and -o": (["--in-place", "-o", "other.msh"], "--in-place"),
}


def _one_line_failure(argv, folder, expected_status=1):
    """Run the command; check exit status, one stderr line, no traceback, no new files."""
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    run = subprocess.run([str(EXE), *argv], capture_output=True, text=True, cwd=folder,
                         timeout=300)
    assert run.returncode == expected_status, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ufl-smooth"), run.stderr
    assert "Traceback" not in run.stderr
    after = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    assert after == before  # nothing written, the input untouched
    return lines[0]


@pytest.mark.serial
@pytest.mark.parametrize("case", BAD_FILES)
def test_bad_file(folder, case):
    name, words = BAD_FILES[case]
    message = _one_line_failure([name, "-o", "out.msh"], folder)
    assert words in message, message


@pytest.mark.serial
@pytest.mark.parametrize("case", BAD_OPTIONS)
def test_bad_option(folder, case):
    args, words = BAD_OPTIONS[case]
    argv = ["swan.msh", *args] if "-o" in args else ["swan.msh", "-o", "out.msh", *args]
    message = _one_line_failure(argv, folder)
    assert words in message, message


@pytest.mark.serial
def test_unconverged_says_why_and_writes_nothing(folder):
    message = _one_line_failure(["swan.msh", "-o", "out.msh", "--method", "paper", "--max-it",
                                 "2", "-q"], folder, expected_status=2)
    assert "SNES reason" in message and "|F|/|F0|" in message and "no output" in message


@pytest.mark.mpi
def test_keep_unconverged_names_the_file(folder):
    out = folder / f"kept{MPI.COMM_WORLD.size}.msh"
    assert main([str(folder / "swan.msh"), "-o", str(out),
                 "--method", "paper", "--max-it", "2", "--keep-unconverged", "-q"]) == 2
    assert not out.exists()
    assert out.with_name(f"{out.stem}.unconverged.msh").is_file()


@pytest.mark.mpi
@pytest.mark.parametrize("suffix", [".xdmf", ".bp", ".msh"])
def test_output_formats_round_trip(folder, suffix):
    """Every format is written; .xdmf reads back and is a fixed point of the paper's method."""
    size = MPI.COMM_WORLD.size
    out = folder / f"formats{size}{suffix}"
    assert main([str(folder / "swan.msh"), "-o", str(out), "--method", "paper", "-q"]) == 0
    assert out.exists()
    if suffix == ".xdmf":
        assert out.with_suffix(".h5").is_file()
        again = out.with_name(f"again{size}.xdmf")
        report = out.with_name(f"again{size}.json")
        assert main([str(out), "-o", str(again), "--method", "paper", "--report", str(report),
                     "-q"]) == 0
        if MPI.COMM_WORLD.rank == 0:
            data = json.loads(report.read_text())
            assert data["inverted_cells_before"] == 0 and data["iterations"] <= 1
    MPI.COMM_WORLD.barrier()
    leftovers = [p for p in folder.iterdir() if p.name.startswith(".")]
    assert leftovers == []


@pytest.mark.serial
def test_in_place_replaces_the_input_only_on_success(folder):
    target = folder / "in-place.msh"
    target.write_bytes((folder / "swan.msh").read_bytes())
    original = target.read_bytes()
    assert main([str(target), "--in-place", "--method", "paper", "--max-it", "2", "-q"]) == 2
    assert target.read_bytes() == original
    assert main([str(target), "--in-place", "-q"]) == 0
    assert target.read_bytes() != original
    smoothed = read_mesh(target).mesh
    assert np.isfinite(smoothed.geometry.x).all()


@pytest.mark.serial
def test_report_plot_and_progress(folder):
    out, report, plot = folder / "rp.msh", folder / "rp.json", folder / "rp.png"
    run = subprocess.run([str(EXE), "swan.msh", "-o", out.name, "--report", report.name,
                          "--plot", plot.name], capture_output=True, text=True, cwd=folder)
    assert run.returncode == 0, run.stderr
    progress = [line for line in run.stderr.splitlines() if line.startswith("it ")]
    data = json.loads(report.read_text())
    assert len(progress) == data["iterations"] + 1
    assert [row["iteration"] for row in data["iterations_table"]] == list(
        range(data["iterations"] + 1))
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    quiet = subprocess.run([str(EXE), "swan.msh", "-o", "rq.msh", "-q"], capture_output=True,
                           text=True, cwd=folder)
    assert quiet.returncode == 0 and quiet.stderr == ""


@pytest.mark.serial
def test_quality_command(folder):
    run = subprocess.run([str(EXE), "quality", "swan.msh"], capture_output=True, text=True,
                         cwd=folder)
    assert run.returncode == 3, run.stderr  # a folded mesh (documented in --help)
    assert "inverted cells: 6" in run.stdout  # the swan TFI at 11 x 11 (test_gallery)
    assert run.stdout.count("inverted at") == 5 and "worst cells" in run.stdout


@pytest.mark.mpi
@pytest.mark.parametrize("case", ["missing", "not a mesh", "cubic tetrahedra", "NaN",
                                  "zero-area cell", "bad XDMF"])
def test_bad_file_every_rank(folder, case, capsys):
    """Under mpiexec every rank exits 1 and nothing is written (no rank hangs)."""
    out = folder / f"every-rank{MPI.COMM_WORLD.size}.msh"
    assert main([str(folder / BAD_FILES[case][0]), "-o", str(out)]) == 1
    MPI.COMM_WORLD.barrier()
    assert not out.exists()
    if MPI.COMM_WORLD.rank == 0:
        assert BAD_FILES[case][1] in capsys.readouterr().err


@pytest.mark.mpi
@pytest.mark.parametrize(("name", "cells"), [("one-cell", "cells"),
                                             ("one-quadrilateral", "quadrilaterals")])
def test_a_mesh_of_fewer_cells_than_ranks(folder, capsys, name, cells):
    """One cell (of a mixed mesh's quadrilaterals): serially it is smoothed; on 2 ranks one
    rank owns none, which every rank says at once (it raised on that rank alone, or hung)."""
    comm = MPI.COMM_WORLD
    out = folder / f"{name}-out{comm.size}.msh"
    status = main([str(folder / f"{name}.msh"), "-o", str(out), "-q"])
    comm.barrier()
    if comm.size == 1:
        assert status == 0 and out.exists()
        out.unlink()
        return
    assert status == 1 and not out.exists()
    if comm.rank == 0:
        assert f"a rank has no {cells} of the mesh (1 on 2 ranks)" in capsys.readouterr().err


@pytest.mark.serial
@pytest.mark.parametrize(("version", "binary"), [(2.2, 0), (2.2, 1), (4.1, 0), (4.1, 1)])
def test_msh_versions_and_binary(folder, version, binary):
    """Format 2 and 4, ASCII and binary, in and out: the output keeps the input's format and
    all four give the same nodes."""
    source = folder / f"swan-{version}-{binary}.msh"
    with gmsh_session() as gmsh:
        gmsh.open(str(folder / "swan.msh"))
        gmsh.option.setNumber("Mesh.MshFileVersion", version)
        gmsh.option.setNumber("Mesh.Binary", binary)
        gmsh.write(str(source))
    out = source.with_name(f"{source.stem}-out.msh")
    assert main([str(source), "-o", str(out), "-q"]) == 0
    header = out.read_bytes().split(b"\n")[1].split()
    assert float(header[0]) == version and int(header[1]) == binary
    with gmsh_session() as gmsh:
        gmsh.open(str(out))
        tags, x, _ = gmsh.model.mesh.getNodes()
    reference = folder / "swan-reference-out.msh"
    if not reference.exists():
        assert main([str(folder / "swan.msh"), "-o", str(reference), "-q"]) == 0
    with gmsh_session() as gmsh:
        gmsh.open(str(reference))
        ref_tags, ref_x, _ = gmsh.model.mesh.getNodes()
    assert np.array_equal(np.sort(tags), np.sort(ref_tags))
    moved = x.reshape(-1, 3)[np.argsort(tags)] - ref_x.reshape(-1, 3)[np.argsort(ref_tags)]
    assert np.abs(moved).max() <= 1e-12
