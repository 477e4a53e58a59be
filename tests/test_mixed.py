"""Mixed triangle/quadrilateral meshes: .msh in and out, quality, the robust method, MPI.

The meshes are gmsh's own (``ufl_smooth.corpus``): the DFG channel recombined with leftover
triangles, a transfinite quad block next to an unstructured triangle block with a hole, the
cylinder's boundary layer (quads) in triangles, and the first two at order 2 (built here:
curved on the holes); each clean and with interior nodes pushed across a neighbour.
"""

import pathlib
import subprocess
import sys
import warnings

import dolfinx
import numpy as np
import pytest
from helpers import mumps_lu
from mpi4py import MPI
from petsc4py import PETSc
from ufl_smooth.forms.shape_energy import polish_energy, untangling_energy

import ufl_smooth
from ufl_smooth import corpus
from ufl_smooth.contract import MeshQuality, shortfalls
from ufl_smooth.io import gmsh_session, read_mesh, write_mesh
from ufl_smooth.io.mixed_msh import MixedMshMesh
from ufl_smooth.mixed import GlobalSystem, MixedField, MixedMesh
from ufl_smooth.mixed_energy import _MixedEnergy
from ufl_smooth.mixed_quality import MixedQualityMeter

CASES = ["dfg-mixed", "tfi-unstructured-mixed", "boundary-layer", "dfg-mixed-p2",
         "tfi-mixed-p2"]
PARALLEL = {"dfg-mixed", "dfg-mixed-p2"}
# order 2 (gmsh's curved nodes on the holes), built here: name -> (builder, size)
ORDER_TWO = {"dfg-mixed-p2": (corpus.dfg_mixed, {"h": 0.08}),
             "tfi-mixed-p2": (corpus.tfi_unstructured_mixed, {"n": 9})}


def _build_p2(folder: pathlib.Path, name: str) -> tuple:
    """A mixed corpus case at order 2, clean and folded (rank 0)."""
    builder, size = ORDER_TWO[name]
    with gmsh_session() as gmsh:
        gmsh.model.add(name)
        meta = builder(gmsh, **size)
        gmsh.model.mesh.setOrder(2)
        clean = corpus._record(gmsh, name, folder / f"{name}.msh", False, "order 2", (), meta)
        moved = corpus._fold(gmsh)
        folded = corpus._record(gmsh, f"{name}-folded", folder / f"{name}-folded.msh", True,
                                "order 2, folded", moved, meta)
    return clean, folded


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """Every case clean and folded: name -> (clean record, folded record)."""
    name = str(tmp_path_factory.mktemp("mixed")) if MPI.COMM_WORLD.rank == 0 else None
    folder = pathlib.Path(MPI.COMM_WORLD.bcast(name))
    records = {}
    for case in CASES:
        records[case] = (corpus._on_rank0(MPI.COMM_WORLD, _build_p2, folder, case)
                         if case in ORDER_TWO else
                         corpus.build_pair(case, folder, **corpus.SMALL[case]))
    return records


def _marks(names):
    return [pytest.param(n, marks=pytest.mark.mpi) if n in PARALLEL else n for n in names]


def all_nodes(mesh: MixedMesh) -> np.ndarray:
    """Every node position in the common numbering, on every rank."""
    pieces = []
    for part in mesh.parts:
        geometry = part.geometry
        owned = geometry.index_map().size_local
        pieces.append((geometry.input_global_indices[:owned], geometry.x[:owned, :2]))
    x = np.full((mesh.num_nodes, 2), np.nan)
    for rank in mesh.comm.allgather(pieces):
        for indices, values in rank:
            x[indices] = values
    return x


def _smooth(path, comm=MPI.COMM_WORLD, **kwargs):
    source = read_mesh(path, comm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        result = ufl_smooth.smooth(source, **kwargs)
    x0, x1 = all_nodes(source.mesh), all_nodes(result.mesh)
    fixed = source.mesh.fixed
    assert np.abs(x1[fixed] - x0[fixed]).max() <= 1e-12  # the boundary stays put
    return source, result


def _gmsh_mesh(path) -> dict:
    """Node tags and positions, elements by type and physical groups of a .msh file."""
    with gmsh_session() as gmsh:
        gmsh.open(str(path))
        tags, coords, _ = gmsh.model.mesh.getNodes()
        order = np.argsort(tags)
        types, elements, nodes = gmsh.model.mesh.getElements()
        groups = {(d, t): (gmsh.model.getPhysicalName(d, t),
                           sorted(gmsh.model.getEntitiesForPhysicalGroup(d, t)))
                  for d, t in gmsh.model.getPhysicalGroups()}
        return {"tags": tags[order], "x": coords.reshape(-1, 3)[order],
                "elements": {int(k): (e, n) for k, e, n in zip(types, elements, nodes,
                                                               strict=True)},
                "groups": groups}


def test_reader_makes_one_mesh_per_cell_type(meshes):
    for case, (clean, folded) in meshes.items():
        for record in (clean, folded):
            source = read_mesh(record.path)
            assert isinstance(source, MixedMshMesh)
            mesh = source.mesh
            assert mesh.cell_names() == ["quadrilateral", "triangle"], case
            assert mesh.num_cells() == record.cells and mesh.num_nodes == record.nodes
            assert mesh.degree == record.order
            # the boundary: gmsh's own node tags on edges of one cell (the corpus' count)
            if MPI.COMM_WORLD.rank == 0:
                with gmsh_session() as gmsh:
                    gmsh.open(str(record.path))
                    boundary = corpus.boundary_node_tags(gmsh)
                assert np.array_equal(np.sort(source.node_tags[mesh.fixed]), boundary)


@pytest.mark.parametrize("case", _marks(CASES))
def test_inverted_cells_agree_with_gmsh_count(meshes, case):
    """Our inverted-cell count (dolfinx, per part) equals the corpus' count (gmsh's basis)."""
    for record in meshes[case]:
        field = MixedField(read_mesh(record.path).mesh)
        figures = MixedQualityMeter(field)()
        assert figures.inverted_cells == record.inverted
        field.destroy()


@pytest.mark.mpi
def test_quality_is_the_extreme_over_the_cell_types(meshes):
    field = MixedField(read_mesh(meshes["dfg-mixed"][0].path).mesh)
    meter = MixedQualityMeter(field)
    figures, summary = meter(), meter.summary()
    shapes = [summary["worst_shape_triangle"], summary["worst_shape_quadrilateral"]]
    assert figures.worst_shape == min(shapes)
    assert 0.0 < summary["min_scaled_jacobian"] <= summary["worst_shape_quadrilateral"]
    assert summary["min_angle_deg"] == figures.min_angle_deg < 90 < summary["max_angle_deg"]
    field.destroy()


def _taylor(field: MixedField, energies, h0: float) -> tuple[np.ndarray, np.ndarray]:
    """Convergence orders of the energy's residual and of the residual's Jacobian."""
    setup = _MixedEnergy(field)
    E, F, H = setup.forms(energies(setup))
    system = GlobalSystem(field, F, H)
    x0 = field.vector.copy()
    # the same direction on any number of ranks: drawn for all nodes, sliced
    lo, hi = field.owned
    dx = x0.duplicate()
    dx.array[:] = np.random.default_rng(7).uniform(-1.0, 1.0, 2 * field.mesh.num_nodes)[
        2 * lo:2 * hi] * h0
    dx.array[field.fixed_local] = 0.0

    def energy(x):
        field.to_parts(x)
        return field.comm.allreduce(sum(dolfinx.fem.assemble_scalar(e) for e in E))

    b0, bh, Jdx, xh = x0.duplicate(), x0.duplicate(), x0.duplicate(), x0.duplicate()
    system.residual(x0, b0)
    system.jacobian(x0, system.A)
    system.A.mult(dx, Jdx)
    e0, g = energy(x0), b0.dot(dx)
    first, second = [], []
    for h in 0.5 ** np.arange(1, 8):
        x0.copy(xh)
        xh.axpy(h, dx)
        first.append(abs(energy(xh) - e0 - h * g))
        system.residual(xh, bh)
        bh.axpy(-1.0, b0)
        bh.axpy(-h, Jdx)
        second.append(bh.norm())
    for v in (x0, dx, b0, bh, Jdx, xh):
        v.destroy()
    system.destroy()
    return np.log2(np.array(first[:-1]) / first[1:]), np.log2(np.array(second[:-1]) / second[1:])


@pytest.mark.parametrize("case", _marks(["dfg-mixed", "dfg-mixed-p2"]))
@pytest.mark.parametrize("energy", ["polish", "untangle"])
def test_taylor_global_jacobian(meshes, case, energy):
    """The global residual and Hessian are the energy's exact derivatives (order 2)."""
    field = MixedField(read_mesh(meshes[case][1 if energy == "untangle" else 0].path).mesh)

    def energies(setup):
        if energy == "polish":
            p = setup.constants(4.0)
            return [polish_energy(X, s.o, q, s.cellname, s.degree, s.interior)
                    for X, s, q in zip(field.parts, setup.parts, p, strict=True)]
        lams = [s.target_sizes(X) for s, X in zip(setup.parts, field.parts, strict=True)]
        eps, theta = setup.constants(0.3), setup.constants(1 / 128)
        return [untangling_energy(X, s.o, lam, e, t, s.cellname, s.degree, s.interior)
                for X, s, lam, e, t in zip(field.parts, setup.parts, lams, eps, theta,
                                           strict=True)]

    first, second = _taylor(field, energies, 1e-3)
    field.destroy()
    assert np.all(first[-2:] >= 1.9), first
    assert np.all(second[-2:] >= 1.9), second


@pytest.mark.parametrize("case", _marks(CASES))
def test_clean_mixed_mesh_comes_out_valid_and_no_worse(meshes, case):
    _, result = _smooth(meshes[case][0].path)
    assert result.converged, result.shortfalls
    assert result.inverted_cells_after == 0
    before, after = (MeshQuality(**q) for q in (result.quality_before, result.quality_after))
    assert not shortfalls(after, before)
    assert after.nsf < before.nsf  # smoothed, not handed back unchanged


@pytest.mark.parametrize("case", _marks(CASES))
def test_folded_mixed_mesh_comes_out_valid(meshes, case):
    source, result = _smooth(meshes[case][1].path)
    assert result.inverted_cells_before > 0
    assert result.converged and result.inverted_cells_after == 0
    assert result.stages[0]["stage"] == "untangle"


@pytest.mark.mpi
@pytest.mark.parametrize(("case", "folded"), [("dfg-mixed", True), ("dfg-mixed-p2", False)])
def test_serial_equals_parallel(meshes, case, folded):
    """All ranks together give the nodes that one rank alone gives.

    Not the folded order-2 channel: its untangling takes about 150 Newton steps, which turn
    the round-off of parallel assembly and of MUMPS into different (valid) meshes.
    """
    path = meshes[case][int(folded)].path
    _, world = _smooth(path)
    _, alone = _smooth(path, MPI.COMM_SELF, petsc_options_prefix=f"self{MPI.COMM_WORLD.rank}_")
    assert world.converged and alone.converged
    assert np.abs(all_nodes(world.mesh) - all_nodes(alone.mesh)).max() <= 1e-10


@pytest.mark.mpi
def test_msh_round_trip_keeps_nodes_elements_and_groups(meshes, tmp_path_factory):
    record = meshes["dfg-mixed-p2"][1]
    name = str(tmp_path_factory.mktemp("out")) if MPI.COMM_WORLD.rank == 0 else None
    folder = pathlib.Path(MPI.COMM_WORLD.bcast(name))
    source, result = _smooth(record.path)
    write_mesh(source, source.mesh, folder / "same.msh")
    write_mesh(source, result.mesh, folder / "smoothed.msh")
    if MPI.COMM_WORLD.rank == 0:
        original = _gmsh_mesh(record.path)
        for name in ("same.msh", "smoothed.msh"):
            copy = _gmsh_mesh(folder / name)
            assert np.array_equal(copy["tags"], original["tags"])
            assert copy["groups"] == original["groups"]
            assert copy["elements"].keys() == original["elements"].keys()
            for kind, (elements, nodes) in original["elements"].items():
                assert np.array_equal(copy["elements"][kind][0], elements)
                assert np.array_equal(copy["elements"][kind][1], nodes)
        assert np.array_equal(_gmsh_mesh(folder / "same.msh")["x"], original["x"])
        moved = _gmsh_mesh(folder / "smoothed.msh")["x"][:, :2]
        x = np.full((len(original["tags"]), 2), np.nan)
        used = np.searchsorted(original["tags"], source.node_tags)
        x[used] = all_nodes(result.mesh)
        assert np.abs(moved[used] - x[used]).max() <= 1e-12
    else:
        all_nodes(result.mesh)
    # read back: the same mesh, valid
    again = read_mesh(folder / "smoothed.msh")
    assert np.abs(all_nodes(again.mesh) - all_nodes(result.mesh)).max() <= 1e-12
    field = MixedField(again.mesh)
    assert MixedQualityMeter(field)().inverted_cells == 0
    field.destroy()


@pytest.mark.mpi
def test_options_without_effect_are_refused(meshes):
    source = read_mesh(meshes["dfg-mixed"][0].path)
    with pytest.raises(ValueError, match="target, max_it: options of the paper's stage"):
        ufl_smooth.smooth(source, target="neighbour", max_it=10)
    with pytest.raises(ValueError, match="user target"):
        ufl_smooth.smooth(source, method="paper", target=lambda X: None)
    with pytest.raises(ValueError, match="unknown target"):
        ufl_smooth.smooth(source, method="paper", target="nonsense")
    with pytest.raises(ValueError, match="callable"):
        ufl_smooth.smooth(source, boundary_displacement=np.zeros(2))
    with pytest.raises(ValueError, match="sliding"):
        ufl_smooth.smooth(source, method="paper", sliding=True)


def test_in_place_moves_the_input_mesh(meshes):
    source = read_mesh(meshes["tfi-unstructured-mixed"][1].path)
    result = ufl_smooth.smooth(source, in_place=True)
    assert result.converged
    assert np.abs(all_nodes(source.mesh) - all_nodes(result.mesh)).max() == 0.0


def test_no_petsc_options_left_behind(meshes):
    from ufl_smooth.options import leftover_options

    _smooth(meshes["dfg-mixed"][1].path, petsc_options_prefix="mixedleft_")
    assert leftover_options("mixedleft_") == []
    assert PETSc.Options().getAll() is not None


@pytest.mark.serial
def test_cli_smooths_and_reports_mixed_meshes(meshes, tmp_path):
    clean, folded = meshes["tfi-unstructured-mixed"]
    command = [sys.executable, "-m", "ufl_smooth"]
    out = tmp_path / "out.msh"
    run = subprocess.run([*command, str(folded.path), "-o", str(out), "--report",
                          str(tmp_path / "r.json")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "0 inverted cells" in run.stderr and out.is_file()
    quality = subprocess.run([*command, "quality", str(out)], capture_output=True, text=True)
    assert quality.returncode == 0, quality.stderr
    assert "quadrilateral" in quality.stdout and "inverted cells: 0" in quality.stdout
    folded_quality = subprocess.run([*command, "quality", str(folded.path)],
                                    capture_output=True, text=True)
    assert folded_quality.returncode == 3
    assert f"inverted cells: {folded.inverted}" in folded_quality.stdout
    paper = subprocess.run([*command, str(clean.path), "-o", str(tmp_path / "p.msh"),
                            "--method", "paper", "--target", "neighbour"],
                           capture_output=True, text=True)
    assert paper.returncode == 0, paper.stderr
    assert "done (paper)" in paper.stderr and (tmp_path / "p.msh").is_file()


def _write_model(path: pathlib.Path, blocks: list) -> None:
    """A one-surface .msh file of unit-square nodes with the given (gmsh type, cells)."""
    x = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [2, 0], [0.5, 0], [1, 0.5], [0.5, 1],
                  [0, 0.5], [0.5, 0.5], [1.5, 0], [1.5, 0.5]], dtype=float)
    with gmsh_session() as gmsh:
        gmsh.model.add("bad")
        surface = gmsh.model.addDiscreteEntity(2)
        gmsh.model.mesh.addNodes(2, surface, np.arange(1, len(x) + 1),
                                 np.column_stack([x, 0 * x[:, 0]]).ravel())
        for kind, cells in blocks:
            gmsh.model.mesh.addElementsByType(surface, kind, [], np.ravel(cells))
        gmsh.write(str(path))


@pytest.mark.serial
@pytest.mark.parametrize(("blocks", "message"), [
    # a 9-node quad beside a 3-node triangle
    ([(10, [1, 2, 3, 4, 6, 7, 8, 9, 10]), (2, [2, 5, 3])], "degrees"),
    # the triangle runs the shared edge the same way as the quad
    ([(3, [1, 2, 3, 4]), (2, [2, 3, 5])], "both ways round"),
])
def test_bad_mixed_files_are_refused_in_one_line(tmp_path, blocks, message):
    from ufl_smooth.io import MeshFileError

    path = tmp_path / "bad.msh"
    _write_model(path, blocks)
    with pytest.raises(MeshFileError, match=message) as error:
        read_mesh(path)
    assert "\n" not in str(error.value)
    run = subprocess.run([sys.executable, "-m", "ufl_smooth", "quality", str(path)],
                         capture_output=True, text=True)
    assert run.returncode == 1 and len(run.stderr.strip().splitlines()) == 1


@pytest.mark.mpi
def test_other_formats_are_refused_in_one_line(meshes, tmp_path_factory):
    """write_mesh of a mixed mesh to .xdmf or .bp: a one-line ValueError, nothing written."""
    name = str(tmp_path_factory.mktemp("formats")) if MPI.COMM_WORLD.rank == 0 else None
    folder = pathlib.Path(MPI.COMM_WORLD.bcast(name))
    source = read_mesh(meshes["dfg-mixed"][0].path)
    for suffix in (".xdmf", ".bp"):
        with pytest.raises(ValueError, match="written as .msh only") as error:
            write_mesh(source, source.mesh, folder / f"out{suffix}")
        assert "\n" not in str(error.value)
    MPI.COMM_WORLD.barrier()
    assert not list(folder.iterdir())


@pytest.mark.serial
def test_cli_refuses_other_formats_for_mixed_and_plots_them(meshes, tmp_path):
    path = meshes["dfg-mixed"][0].path
    command = [sys.executable, "-m", "ufl_smooth", str(path), "--quiet"]
    run = subprocess.run([*command, "-o", str(tmp_path / "out.xdmf")], capture_output=True,
                         text=True)
    assert run.returncode == 1 and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert "mixed" in run.stderr
    assert not list(tmp_path.iterdir())
    run = subprocess.run([*command, "-o", str(tmp_path / "out.msh"), "--plot",
                          str(tmp_path / "p.png")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.msh", "p.png"]
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.mpi
def test_newton_on_the_global_system_converges_quadratically(meshes):
    """Full Newton steps on the summed Winslow energy near its minimiser: orders about 2."""
    from ufl_smooth.mixed_energy import improve_mixed

    field = MixedField(read_mesh(meshes["tfi-unstructured-mixed"][0].path).mesh)
    improve_mixed(field, p=1.0, rtol=1e-4)  # the minimiser, from a valid mesh, then moved
    lo, hi = field.owned  # by 2e-3 (cells of 0.08), the same on any number of ranks
    shift = np.random.default_rng(3).uniform(-2e-3, 2e-3, 2 * field.mesh.num_nodes)
    shift[np.repeat(field.mesh.fixed, 2)] = 0.0
    field.x.array[:] += shift[2 * lo:2 * hi]
    setup = _MixedEnergy(field)
    E, F, H = setup.forms([polish_energy(X, s.o, q, s.cellname, s.degree, s.interior)
                           for X, s, q in zip(field.parts, setup.parts, setup.constants(1.0),
                                              strict=True)])
    system = GlobalSystem(field, F, H)
    ksp = mumps_lu(comm=field.comm)
    b, dx = field.vector.duplicate(), field.vector.duplicate()
    norms = []
    try:
        for _ in range(6):
            system.residual(field.vector, b)
            norms.append(b.norm())
            if norms[-1] < 1e-13:
                break
            system.jacobian(field.vector, system.A)
            ksp.setOperators(system.A)
            ksp.solve(b, dx)
            field.vector.axpy(-1.0, dx)
    finally:
        for item in (ksp, b, dx, system):
            item.destroy()
        field.destroy()
    # Until round-off (about 1e-12): r_k+1 = C r_k^2 with C bounded (measured 1e-3 to 7e-3),
    # and the order log(r_k+1 / r_k) / log(r_k / r_k-1) of the last step near 2 (1.86).
    r = np.array([value for value in norms if value > 1e-10])
    assert len(r) >= 4, norms
    constants = r[1:] / r[:-1] ** 2
    assert constants.max() <= 10 * constants.min(), (norms, constants)
    order = np.log(r[-1] / r[-2]) / np.log(r[-2] / r[-3])
    assert order >= 1.8, (norms, order)


@pytest.mark.mpi
def test_krylov_path_untangles_and_polishes_like_lu(meshes):
    """CG + GAMG (used above 10,000 unknowns) on a small folded mesh: valid, as good as LU."""
    from ufl_smooth.mixed_energy import improve_mixed, untangle_mixed

    figures = {}
    for solver in ("lu", "krylov"):
        field = MixedField(read_mesh(meshes["dfg-mixed"][1].path).mesh)
        untangled = untangle_mixed(field, linear_solver=solver)
        improve_mixed(field, p=16.0, rtol=1e-3, linear_solver=solver)
        assert untangled.converged
        figures[solver] = MixedQualityMeter(field)()
        field.destroy()
    assert figures["krylov"].inverted_cells == 0
    assert figures["krylov"].worst_shape >= figures["lu"].worst_shape - 1e-3


def test_krylov_polish_after_a_poor_untangling_reaches_lu(tmp_path_factory):
    """The recombined channel of 5,201 cells, folded: CG + GAMG polishes as well as LU.

    Its untangling leaves a worst shape near 0.03, and with GAMG's default 10-step estimate
    of its smoothers' eigenvalues the polish's preconditioner was indefinite: CG stopped
    after 2-3 iterations in every Newton step, and the polish ended at 0.027 (LU: 0.766).
    ``untangle.POLISH_KRYLOV_OPTIONS`` estimates them by 20 GMRES steps.
    """
    from ufl_smooth.mixed_energy import improve_mixed, untangle_mixed
    from ufl_smooth.smooth import POLISH_P, POLISH_RTOL

    name = str(tmp_path_factory.mktemp("fine")) if MPI.COMM_WORLD.rank == 0 else None
    _, record = corpus.build_pair("dfg-mixed", pathlib.Path(MPI.COMM_WORLD.bcast(name)),
                                  h=0.02)
    figures = {}
    for solver in ("lu", "krylov"):
        field = MixedField(read_mesh(record.path).mesh)
        assert untangle_mixed(field, linear_solver=solver).converged
        polished = improve_mixed(field, p=POLISH_P, rtol=POLISH_RTOL, linear_solver=solver)
        figures[solver] = MixedQualityMeter(field)()
        field.destroy()
    assert polished.linear_solver == "cg-gamg"
    assert figures["krylov"].inverted_cells == 0
    assert figures["krylov"].worst_shape >= figures["lu"].worst_shape - 1e-3
    assert figures["lu"].worst_shape > 0.7


# --- The paper's method across triangle-quad neighbours (ufl_smooth.mixed_target) ----------

def _paper_problem(field, target="neighbour", ghost="continuous"):
    from ufl_smooth.mixed_harmonic import MixedHarmonicProblem
    from ufl_smooth.mixed_target import build_mixed_targets

    return MixedHarmonicProblem(field, build_mixed_targets(field, target, ghost))


def _direction(field, h0: float) -> PETSc.Vec:
    """A random direction, the same on any number of ranks, zero at the boundary."""
    lo, hi = field.owned
    dx = field.vector.duplicate()
    dx.array[:] = np.random.default_rng(7).uniform(-1.0, 1.0, 2 * field.mesh.num_nodes)[
        2 * lo:2 * hi] * h0
    dx.array[field.fixed_local] = 0.0
    return dx


@pytest.mark.parametrize("case", _marks(["dfg-mixed", "dfg-mixed-p2"]))
@pytest.mark.parametrize(("target", "ghost"), [("neighbour", "continuous"),
                                               ("paper-triangle", "normal"),
                                               ("orthogonal", "spacing")])
def test_taylor_paper_jacobian_across_cell_types(meshes, case, target, ghost):
    """K + sum_k (dF_k/dT_k) M_k is the derivative of the global residual (order 2).

    The targets of the quads and triangles beside each other depend on the other part's
    nodes; without the chain rule (Picard) the order is 1.
    """
    field = MixedField(read_mesh(meshes[case][0].path).mesh)
    problem = _paper_problem(field, target, ghost)
    x0, dx = field.vector.copy(), _direction(field, 1e-3)
    b0, bh, Jdx, xh = (x0.duplicate() for _ in range(4))
    orders = {}
    try:
        for newton in (True, False):
            problem.residual(None, x0, b0)
            problem.jacobian(x0, newton)
            problem.J.mult(dx, Jdx)
            errors = []
            for h in 0.5 ** np.arange(0, 6):
                x0.copy(xh)
                xh.axpy(h, dx)
                problem.residual(None, xh, bh)
                bh.axpy(-1.0, b0)
                bh.axpy(-h, Jdx)
                errors.append(bh.norm())
            orders[newton] = np.log2(np.array(errors[:-1]) / errors[1:])
    finally:
        for v in (x0, dx, b0, bh, Jdx, xh):
            v.destroy()
        problem.destroy()
        field.destroy()
    assert np.all(orders[True][-3:] >= 1.9), orders
    assert np.all(orders[False][-3:] < 1.2), orders  # the chain rule matters


def _rule_by_hand(field: MixedField, x: np.ndarray) -> list[np.ndarray]:
    """Each part's T from the rule's text, the neighbours found by brute force (all ranks).

    The cell across an edge is the other cell with both its corners; its centre is the mean
    of its map; one of the other type is moved to m_f + kappa (c - m_f) (kappa 3/2 for a quad
    seeing a triangle, 2/3 the other way); on the boundary the ghost is 2 m_f - c_own.
    """
    import basix

    from ufl_smooth.mixed import node_indices
    from ufl_smooth.reference import centre_weights
    from ufl_smooth.target import _NEIGHBOUR

    degree = field.mesh.degree
    cells, names = [], []
    for X in field.parts:
        owned = X.function_space.mesh.topology.index_map(2).size_local
        cells.append(node_indices(X)[X.function_space.dofmap.list[:owned]])
        names.append(X.function_space.mesh.basix_cell())
    every = [np.concatenate(c) for c in zip(*field.comm.allgather(cells), strict=True)]
    edge_weights = np.array([0.5, 0.5]) if degree == 1 else np.array([1, 1, 4]) / 6
    sides = {}  # sorted corner pair -> [(part, row in every[part])]
    for k, (nodes, cell) in enumerate(zip(every, names, strict=True)):
        for a, b in basix.topology(cell)[1]:
            for row, key in enumerate(np.sort(nodes[:, [a, b]], axis=1)):
                sides.setdefault(tuple(key), []).append((k, row))
    targets = []
    for nodes, cell in zip(cells, names, strict=True):
        quad = cell == basix.CellType.quadrilateral
        corners = 4 if quad else 3
        T = np.empty((len(nodes), 2, 2))
        for c, own in enumerate(nodes):
            centre = centre_weights(cell, degree) @ x[own]
            points = []
            for f, (a, b) in enumerate(basix.topology(cell)[1]):
                facet = [own[a], own[b]] + ([own[corners + f]] if degree == 2 else [])
                m_f = edge_weights @ x[facet]
                other = [(j, r) for j, r in sides[tuple(sorted((own[a], own[b])))]
                         if not np.array_equal(every[j][r], own)]
                if not other:
                    points.append(2 * m_f - centre)
                    continue
                j, r = other[0]
                c_nb = centre_weights(names[j], degree) @ x[every[j][r]]
                if names[j] != cell:  # the other type: rescaled about the edge's mean
                    c_nb = m_f + (1.5 if quad else 2.0 / 3.0) * (c_nb - m_f)
                points.append(c_nb)
            T[c] = (_NEIGHBOUR[cell] @ np.array([*points, centre])).T
        targets.append(T)
    return targets


@pytest.mark.parametrize("case", _marks(["dfg-mixed", "dfg-mixed-p2", "tfi-mixed-p2"]))
def test_targets_across_cell_types_are_the_rule(meshes, case):
    """T_k = M_k X of every cell, the interface cells' included, equals the rule by hand.

    Checked at perturbed interior nodes (the rule must hold off the input too).
    """
    from ufl_smooth.mixed_target import build_mixed_targets, update_targets

    field = MixedField(read_mesh(meshes[case][0].path).mesh)
    dx = _direction(field, 2e-3)
    field.vector.axpy(1.0, dx)
    field.to_parts()
    maps = build_mixed_targets(field, "neighbour")
    T = [dolfinx.fem.Function(m.space) for m in maps]
    update_targets(field, maps, T)
    expected = _rule_by_hand(field, all_nodes(field.mesh.with_positions(field.parts)))
    for k, (t, target) in enumerate(zip(T, maps, strict=True)):
        owned = len(expected[k])
        tdofs = target.space.dofmap.list[:owned, 0]
        ours = t.x.array.reshape(-1, 2, 2)[tdofs]
        assert np.abs(ours - expected[k]).max() <= 1e-13 * np.abs(expected[k]).max(), case
        target.destroy()
    dx.destroy()
    field.destroy()


def _split_into_triangles(path) -> tuple:
    """Nodes and P2 triangles (gmsh order) of a mixed P2 .msh, each Q2 quad cut along (0, 2).

    The Q2 centre node is the mid node of the cut; no node moves (rank 0).
    """
    mesh = _gmsh_mesh(path)
    row = {int(t): i for i, t in enumerate(mesh["tags"])}
    pieces = []
    for kind in (9, 10):  # gmsh's 6-node triangle and 9-node quadrilateral
        cells = np.vectorize(row.get)(mesh["elements"][kind][1].astype(np.int64)).reshape(
            -1, 9 if kind == 10 else 6)
        if kind == 10:  # corners 0-3, mid nodes of (0, 1), (1, 2), (2, 3), (3, 0), centre
            pieces += [cells[:, [0, 1, 2, 4, 5, 8]], cells[:, [0, 2, 3, 8, 6, 7]]]
        else:
            pieces.append(cells)
    return mesh["x"][:, :2], np.concatenate(pieces)


@pytest.mark.mpi
def test_paper_p2_folds_as_on_the_equivalent_triangle_mesh(meshes):
    """The paper's method's P2 folds are the method's, not the interface's (DECISIONS.md).

    On tfi-mixed-p2 every cell it leaves inverted is a triangle among triangles; with the
    quads cut into triangles the mixed path and the single-type path (target.py, harmonic.py)
    give the same nodes and the same inverted cells (measured: 17, as on the mixed mesh).
    """
    import dolfinx.io.gmsh

    from ufl_smooth.meshes import create_mesh
    from ufl_smooth.mixed import create_mixed_mesh
    from ufl_smooth.mixed_target import facet_partners
    from ufl_smooth.quality import inverted_cells

    comm = MPI.COMM_WORLD
    path = meshes["tfi-mixed-p2"][0].path
    source, result = _smooth(path, method="paper", target="neighbour")
    source = source.mesh
    field = MixedField(result.mesh)
    partners = facet_partners(field)
    for k, (X, o) in enumerate(zip(field.parts, field.orientations, strict=True)):
        kind = partners[k][0][inverted_cells(X, o)]
        assert np.all((kind == k) | (kind < 0))  # no inverted cell beside the other type
    field.destroy()

    x, triangles = _split_into_triangles(path) if comm.rank == 0 else (None, None)
    perm = dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.CellType.triangle, 6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        both = [ufl_smooth.smooth(mesh, method="paper", target="neighbour") for mesh in (
            create_mixed_mesh(comm, x, {"triangle": triangles}, 2),
            create_mesh(comm, None if triangles is None else triangles[:, perm], x,
                        "triangle", 2))]
    single = np.full((source.num_nodes, 2), np.nan)
    geometry = both[1].mesh.geometry
    for indices, values in comm.allgather((geometry.input_global_indices, geometry.x[:, :2])):
        single[indices] = values
    assert np.abs(all_nodes(both[0].mesh) - single).max() <= 1e-10
    assert both[0].inverted_cells_after == both[1].inverted_cells_after
    assert both[1].iterations == both[0].iterations


@pytest.mark.mpi
def test_paper_newton_converges_quadratically(meshes):
    """Full Newton steps of the paper's method on a mixed mesh: r_k+1 ~ C r_k^2."""
    from ufl_smooth.mixed_harmonic import solve_harmonic_mixed

    field = MixedField(read_mesh(meshes["tfi-unstructured-mixed"][0].path).mesh)
    assert solve_harmonic_mixed(field, target="neighbour", rtol=1e-10).converged
    field.x.array[:] += _direction(field, 4e-3).array  # near the solution (cells of 0.08)
    run = solve_harmonic_mixed(field, target="neighbour", solver="newton", rtol=1e-14,
                               petsc_options={"snes_linesearch_type": "basic"})
    field.destroy()
    r = np.array([value for value in run.residual_history if value > 1e-11])
    assert run.converged and len(r) >= 4, run.residual_history
    constants = r[1:] / r[:-1] ** 2
    assert constants[1:].max() <= 10 * constants[1:].min(), (r, constants)
    order = np.log(r[-1] / r[-2]) / np.log(r[-2] / r[-3])
    assert order >= 1.8, (r, order)


def squares_beside_triangles(nx: int = 4, nq: int = 3, nt: int = 3, right: bool = False):
    """Unit squares below y = 0 and a block of triangles above: nodes and cells (gmsh order).

    The triangles are isosceles of base and height 1 (apex above the midpoint of the base,
    rows offset by half a cell, slanted sides), or with ``right`` squares cut by a diagonal.
    """
    x, index = [], {}

    def node(p):
        key = (round(p[0], 9), round(p[1], 9))
        if key not in index:
            index[key] = len(x)
            x.append(p)
        return index[key]

    quads = [[node((i, k)), node((i + 1, k)), node((i + 1, k + 1)), node((i, k + 1))]
             for k in range(-nq, 0) for i in range(nx)]
    triangles = []
    for j in range(nt):
        s, t = (0.0, 0.0) if right else (j / 2, (j + 1) / 2)
        for i in range(nx):
            b0, b1 = node((s + i, j)), node((s + i + 1, j))
            t0, t1 = node((t + i, j + 1)), node((t + i + 1, j + 1))
            triangles += ([[b0, b1, t1], [b0, t1, t0]] if right
                          else [[b0, b1, t0], [b1, t1, t0]])
    return np.array(x, dtype=float), {"quadrilateral": np.array(quads),
                                      "triangle": np.array(triangles)}


@pytest.mark.mpi
@pytest.mark.parametrize("right", [False, True])
def test_fixed_point_squares_beside_triangles(right):
    """Squares beside isosceles triangles of their height are the neighbour target's solution.

    Every neighbour centre is then the point reflection of the own centre through the shared
    facet (across the types after the rescaling of ``mixed_target.CROSS_TYPE``), so T = J on
    every cell and Eq. 33 holds at the input. Squares beside right triangles are not a fixed
    point: a right triangle's centroid is a sixth of the edge off the edge's normal.
    """
    from ufl_smooth.mixed import create_mixed_mesh

    comm = MPI.COMM_WORLD
    x, cells = squares_beside_triangles(right=right)
    mesh = create_mixed_mesh(comm, x if comm.rank == 0 else None,
                             cells if comm.rank == 0 else None, 1)
    field = MixedField(mesh)
    problem = _paper_problem(field)
    b = field.vector.duplicate()
    problem.residual(None, field.vector, b)
    residual = b.norm()
    b.destroy()
    problem.destroy()
    field.destroy()
    result = ufl_smooth.smooth(mesh, method="paper", target="neighbour")
    moved = np.abs(all_nodes(result.mesh) - all_nodes(mesh)).max()
    assert result.converged and result.inverted_cells_after == 0
    if right:  # measured: |F| = 0.445, nodes move by up to 0.218 of a cell
        assert residual > 0.1 and moved > 0.1, (residual, moved)
    else:
        assert residual <= 1e-13 and moved <= 1e-12, (residual, moved)


@pytest.mark.mpi
@pytest.mark.parametrize("folded", [False, True])
def test_paper_serial_equals_parallel(meshes, folded):
    path = meshes["dfg-mixed"][int(folded)].path
    _, world = _smooth(path, method="paper", target="neighbour")
    _, alone = _smooth(path, MPI.COMM_SELF, method="paper", target="neighbour",
                       petsc_options_prefix=f"paperself{MPI.COMM_WORLD.rank}_")
    assert world.converged and alone.converged
    assert world.iterations == alone.iterations
    assert np.abs(all_nodes(world.mesh) - all_nodes(alone.mesh)).max() <= 1e-10


@pytest.mark.parametrize("case", _marks([c for c in CASES if c not in ORDER_TWO]))
def test_paper_method_on_mixed_corpus(meshes, case):
    """method='paper' (neighbour target): valid from clean and folded inputs alike (order 1).

    It is not "no worse": the neighbour metric lowers the worst cell of the clean recombined
    channel from 0.636 to 0.092 (the robust method's polish lifts it to 0.767). At order 2 it
    leaves cells inverted, as on single-type P2 meshes (DECISIONS.md; the robust method then
    drops its result).
    """
    for record in meshes[case]:
        _, result = _smooth(record.path, method="paper", target="neighbour")
        assert result.converged and result.inverted_cells_after == 0, result.shortfalls
        assert result.target == "neighbour" and result.residual_history


@pytest.mark.parametrize("case", _marks(CASES))
def test_robust_with_the_paper_stage_keeps_the_contract(meshes, case):
    """The robust method with the paper's stage: clean valid and no worse, folded valid."""
    from ufl_smooth.mixed_smooth import smooth_mixed

    clean, folded = meshes[case]
    for record in (clean, folded):
        source = read_mesh(record.path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
            result = smooth_mixed(source, paper_stage=True)
        assert "paper" in [s["stage"] for s in result.stages]
        assert result.converged and result.inverted_cells_after == 0, result.shortfalls
        if record is clean:
            before, after = (MeshQuality(**q) for q in (result.quality_before,
                                                         result.quality_after))
            assert not shortfalls(after, before)


def _rotate_hole(degrees: float, centre=corpus.DFG["centre"], radius=corpus.DFG["radius"]):
    """u(x): the nodes of the channel's hole rotated about its centre, the others kept."""
    angle = np.radians(degrees)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])

    def u(x):
        r = x[:2] - np.array(centre)[:, None]
        on_hole = np.linalg.norm(r, axis=0) <= radius * (1 + 1e-6)
        return np.where(on_hole, rotation @ r - r, 0.0)

    return u


@pytest.mark.parametrize("case", _marks(["dfg-mixed", "dfg-mixed-p2"]))
@pytest.mark.parametrize("degrees", [40.0, 90.0])
def test_rotated_hole_comes_out_valid(meshes, case, degrees):
    """The hole's boundary rotated (an ALE step): valid, the boundary where it was put."""
    u = _rotate_hole(degrees)
    source = read_mesh(meshes[case][0].path)
    x0 = all_nodes(source.mesh)
    fixed = source.mesh.fixed
    target = x0[fixed] + u(np.vstack([x0[fixed].T, 0 * x0[fixed, 0]])).T
    result = ufl_smooth.smooth(source, boundary_displacement=u)
    assert result.converged and result.inverted_cells_after == 0
    assert result.stages[0]["stage"] == "untangle"  # the rotation folded cells
    x1 = all_nodes(result.mesh)
    assert np.abs(x1[fixed] - target).max() <= 1e-12
    assert np.abs(target - x0[fixed]).max() > 0.03  # the hole did turn (radius 0.05)


@pytest.mark.mpi
def test_paper_krylov_path_agrees_with_lu(meshes):
    """GMRES + PicardSquared on the global K (used above 20,000 unknowns) forced on a small mesh.

    Measured: 5 Newton steps against LU's 4; the nodes agree to 1.4e-8 (the stop is rtol 1e-6).
    """
    from ufl_smooth.mixed_harmonic import solve_harmonic_mixed

    nodes = {}
    for solver in ("lu", "krylov"):
        field = MixedField(read_mesh(meshes["dfg-mixed"][0].path).mesh)
        run = solve_harmonic_mixed(field, target="neighbour", linear_solver=solver)
        assert run.converged and run.inverted_cells == 0
        nodes[solver] = all_nodes(field.mesh.with_positions(field.parts))
        field.destroy()
    assert run.linear_solver == "gmres-picard-squared"
    assert np.abs(nodes["lu"] - nodes["krylov"]).max() <= 1e-6
