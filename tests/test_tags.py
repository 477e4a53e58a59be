"""Cell and facet tags from a .msh file's physical groups, carried to XDMF and VTX outputs."""

import functools
import pathlib
import types

import dolfinx
import numpy as np
import pytest
import ufl
from mpi4py import MPI

import ufl_smooth
from ufl_smooth.cli import main
from ufl_smooth.coordinates import boundary_dofs, coordinate_function
from ufl_smooth.io import MshMesh, gmsh_session, read_mesh, write_mesh

CELLS = {"left": 1, "right": 2}
FACETS = {"bottom": 10, "top": 11, "west": 12, "east": 13, "interface": 20}
OUTER = ("bottom", "top", "west", "east")  # fixed by the smoother: their lengths are kept


def _two_squares(path, order=1, tag_right=True, overlap=False, quads=False):
    """[0, 2] x [0, 1] as two squares, meshed by gmsh, with physical groups.

    Returns the number of elements of each physical group, {tag: count}.
    """
    with gmsh_session() as gmsh:
        gmsh.model.add("two squares")
        occ = gmsh.model.occ
        occ.fragment([(2, occ.addRectangle(0, 0, 0, 1, 1))], [(2, occ.addRectangle(1, 0, 0, 1, 1))])
        occ.synchronize()
        surfaces = sorted(gmsh.model.getEntities(2),
                          key=lambda e: gmsh.model.occ.getCenterOfMass(*e)[0])
        gmsh.model.addPhysicalGroup(2, [surfaces[0][1]], CELLS["left"], "left")
        if tag_right:
            gmsh.model.addPhysicalGroup(2, [surfaces[1][1]], CELLS["right"], "right")
        curves = {}
        for _, curve in gmsh.model.getEntities(1):
            cx, cy, _ = gmsh.model.occ.getCenterOfMass(1, curve)
            name = ("bottom" if cy < 1e-9 else "top" if cy > 1 - 1e-9 else "west" if cx < 1e-9
                    else "east" if cx > 2 - 1e-9 else "interface")
            curves.setdefault(name, []).append(curve)
        for name, tag in FACETS.items():
            gmsh.model.addPhysicalGroup(1, curves[name], tag, name)
        if overlap:  # the bottom's elements in a second group of higher tag: the lowest wins
            gmsh.model.addPhysicalGroup(1, curves["bottom"] + curves["top"], 99, "horizontal")
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.2)
        gmsh.option.setNumber("Mesh.RecombineAll", int(quads))
        gmsh.model.mesh.generate(2)
        gmsh.model.mesh.setOrder(order)
        counts = {}
        for dim, tag in gmsh.model.getPhysicalGroups():
            if dim in (1, 2) and tag != 99:
                counts[tag] = sum(len(gmsh.model.mesh.getElements(dim, e)[1][0])
                                  for e in gmsh.model.getEntitiesForPhysicalGroup(dim, tag))
        gmsh.option.setNumber("Mesh.SaveAll", int(not tag_right))  # the untagged cells too
        gmsh.write(str(path))
        return counts


def _mesh_files(tmp_path_factory, name: str, builders: dict):
    """Write ``{key}.msh`` by ``builders[key](path)`` on rank 0 into a folder shared by all
    ranks; the folder and the groups' sizes ``{key: {tag: elements}}``."""
    comm = MPI.COMM_WORLD
    folder = pathlib.Path(comm.bcast(str(tmp_path_factory.mktemp(name)) if comm.rank == 0
                                     else None))
    counts = None
    if comm.rank == 0:
        counts = {key: build(folder / f"{key}.msh") for key, build in builders.items()}
    return types.SimpleNamespace(path=folder, counts=comm.bcast(counts))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The 2D test meshes and their groups' sizes."""
    return _mesh_files(tmp_path_factory, "tags", {
        "squares": _two_squares, "quadratic": functools.partial(_two_squares, order=2),
        "untagged": functools.partial(_two_squares, tag_right=False),
        "overlap": functools.partial(_two_squares, overlap=True),
        "quads": functools.partial(_two_squares, quads=True)})


def _counts(tags: dolfinx.mesh.MeshTags, mesh: dolfinx.mesh.Mesh) -> dict[int, int]:
    """The number of entities of each tag value, over all ranks (owned entities counted)."""
    owned = tags.indices < mesh.topology.index_map(tags.dim).size_local
    values, counts = np.unique(tags.values[owned], return_counts=True)
    totals = {}
    for piece in mesh.comm.allgather(dict(zip(values.tolist(), counts.tolist(), strict=True))):
        for value, count in piece.items():
            totals[value] = totals.get(value, 0) + count
    return totals


def _measure(mesh, tags, tag, interior=False) -> float:
    """The area (cell tags) or length (boundary or ``interior`` facets) of the tag's entities."""
    measure = ufl.dx if tags.dim == mesh.topology.dim else ufl.dS if interior else ufl.ds
    form = dolfinx.fem.form(dolfinx.fem.Constant(mesh, 1.0) * measure(
        domain=mesh, subdomain_data=tags)(tag))
    return mesh.comm.allreduce(dolfinx.fem.assemble_scalar(form), op=MPI.SUM)


def _read_with_dolfinx(path: pathlib.Path):
    """The mesh and its ``cell_tags`` and ``facet_tags``, read by dolfinx's XDMFFile."""
    with dolfinx.io.XDMFFile(MPI.COMM_WORLD, str(path), "r") as xdmf:
        mesh = xdmf.read_mesh()
        mesh.topology.create_connectivity(1, 2)
        return mesh, xdmf.read_meshtags(mesh, "cell_tags"), xdmf.read_meshtags(mesh, "facet_tags")


def _expected(counts, tags):
    return {t: counts[t] for t in tags}


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["squares", "quadratic", "quads"])
def test_msh_physical_groups_become_tags(files, name):
    source = read_mesh(files.path / f"{name}.msh")
    counts = files.counts[name]
    assert source.cell_tags.name == "cell_tags" and source.facet_tags.name == "facet_tags"
    assert _counts(source.cell_tags, source.mesh) == _expected(counts, CELLS.values())
    assert _counts(source.facet_tags, source.mesh) == _expected(counts, FACETS.values())
    assert source.physical_groups == {**{n: (2, t) for n, t in CELLS.items()},
                                      **{n: (1, t) for n, t in FACETS.items()}}
    area = [_measure(source.mesh, source.cell_tags, t) for t in CELLS.values()]
    assert area == pytest.approx([1.0, 1.0], abs=1e-12)
    lengths = [_measure(source.mesh, source.facet_tags, FACETS[n]) for n in OUTER]
    assert lengths == pytest.approx([2.0, 2.0, 1.0, 1.0], abs=1e-12)


@pytest.mark.mpi
def test_cells_in_no_group_have_no_tag(files):
    source = read_mesh(files.path / "untagged.msh")
    counts = files.counts["untagged"]
    assert _counts(source.cell_tags, source.mesh) == {1: counts[1]}
    cells = source.mesh.comm.allreduce(source.mesh.topology.index_map(2).size_local)
    assert cells > counts[1]  # the right square's cells are read, untagged
    assert _measure(source.mesh, source.cell_tags, 1) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.mpi
def test_element_in_two_groups_keeps_the_lowest_tag(files):
    source = read_mesh(files.path / "overlap.msh")
    counts = _counts(source.facet_tags, source.mesh)
    assert counts == _expected(files.counts["overlap"], FACETS.values())
    assert source.physical_groups["horizontal"] == (1, 99)


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["squares", "quadratic", "quads"])
def test_smoothed_xdmf_has_the_tags(files, name):
    source = read_mesh(files.path / f"{name}.msh")
    result = ufl_smooth.smooth(source.mesh)
    moved = np.abs(result.mesh.geometry.x[:, :2] - source.mesh.geometry.x[:, :2]).max(initial=0)
    assert source.mesh.comm.allreduce(moved, op=MPI.MAX) > 1e-6  # the smoother moved nodes
    out = files.path / f"{name}-smoothed.xdmf"
    write_mesh(source, result.mesh, out)
    mesh, cell_tags, facet_tags = _read_with_dolfinx(out)
    counts = files.counts[name]
    assert _counts(cell_tags, mesh) == _expected(counts, CELLS.values())
    assert _counts(facet_tags, mesh) == _expected(counts, FACETS.values())
    before = [_measure(source.mesh, source.facet_tags, FACETS[n]) for n in OUTER]
    after = [_measure(mesh, facet_tags, FACETS[n]) for n in OUTER]
    assert after == pytest.approx(before, abs=1e-12)
    areas = [_measure(mesh, cell_tags, t) for t in CELLS.values()]
    assert sum(areas) == pytest.approx(2.0, abs=1e-12)  # every cell tagged, each once
    # the interface moves with the interior nodes, its facets stay
    assert _measure(source.mesh, source.facet_tags, FACETS["interface"], True) == pytest.approx(1)
    assert _measure(mesh, facet_tags, FACETS["interface"], True) >= 1.0 - 1e-12


@pytest.mark.mpi
def test_cli_msh_to_xdmf_to_xdmf_keeps_the_tags(files):
    first, second = files.path / "cli-first.xdmf", files.path / "cli-second.xdmf"
    assert main([str(files.path / "squares.msh"), "-o", str(first), "-q"]) == 0
    assert main([str(first), "-o", str(second), "-q"]) == 0
    counts = files.counts["squares"]
    for path in (first, second):
        mesh, cell_tags, facet_tags = _read_with_dolfinx(path)
        assert _counts(cell_tags, mesh) == _expected(counts, CELLS.values())
        assert _counts(facet_tags, mesh) == _expected(counts, FACETS.values())
        lengths = [_measure(mesh, facet_tags, FACETS[n]) for n in OUTER]
        assert lengths == pytest.approx([2.0, 2.0, 1.0, 1.0], abs=1e-12)
    again = read_mesh(second)  # ufl_smooth's own reader keeps them too
    assert again.node_tags is None and again.mesh.geometry.dim == 2
    assert _counts(again.cell_tags, again.mesh) == _expected(counts, CELLS.values())
    assert _counts(again.facet_tags, again.mesh) == _expected(counts, FACETS.values())


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["squares", "quadratic"])
def test_bp_has_a_cell_tag_field(files, name):
    out = files.path / f"{name}.bp"
    assert main([str(files.path / f"{name}.msh"), "-o", str(out), "-q"]) == 0
    if MPI.COMM_WORLD.rank == 0:
        assert out.is_dir()
        metadata = b"".join(p.read_bytes() for p in out.iterdir() if p.is_file())
        assert b"cell_tags" in metadata
        assert not list(files.path.glob(".ufl-smooth.*"))  # no temporary folder left


@pytest.mark.mpi
def test_xdmf_without_tags_reads_without_tags(files):
    out = files.path / "plain.xdmf"
    source = read_mesh(files.path / "squares.msh")
    write_mesh(MshMesh(source.mesh, None, out), source.mesh, out)
    plain = read_mesh(out)
    assert plain.cell_tags is None and plain.facet_tags is None
    assert plain.physical_groups == {}


@pytest.mark.mpi
def test_another_topology_is_written_without_tags(files):
    source = read_mesh(files.path / "squares.msh")
    other = dolfinx.mesh.create_unit_square(MPI.COMM_WORLD, 3, 3)
    out = files.path / "other.xdmf"
    with pytest.warns(UserWarning, match="tags are left out"):
        write_mesh(source, other, out)
    with dolfinx.io.XDMFFile(MPI.COMM_WORLD, str(out), "r") as xdmf:
        assert xdmf.read_mesh().topology.index_map(2).size_global == 18
    assert "cell_tags" not in out.read_text()


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["squares", "quadratic"])
def test_xdmf_to_msh_carries_the_tags_as_physical_groups(files, name):
    """An .xdmf input written as .msh (a new file): its tags become physical groups."""
    size = MPI.COMM_WORLD.size
    first = files.path / f"to-msh-{name}{size}.xdmf"
    second = files.path / f"to-msh-{name}{size}.msh"
    assert main([str(files.path / f"{name}.msh"), "-o", str(first), "-q"]) == 0
    assert main([str(first), "-o", str(second), "-q"]) == 0
    again = read_mesh(second)
    counts = files.counts[name]
    assert _counts(again.cell_tags, again.mesh) == _expected(counts, CELLS.values())
    assert _counts(again.facet_tags, again.mesh) == _expected(counts, FACETS.values())
    lengths = [_measure(again.mesh, again.facet_tags, FACETS[n]) for n in OUTER]
    assert lengths == pytest.approx([2.0, 2.0, 1.0, 1.0], abs=1e-12)


# ---------------------------------------------------------------------------------------------
# 3D: volume groups as cell tags, surface groups as facet tags

FACETS_3D = {"bottom": 10, "top": 11, "west": 12, "east": 13, "sides": 14, "interface": 20}
OUTER_3D = ("bottom", "top", "west", "east", "sides")
AREAS_3D = {"bottom": 2.0, "top": 2.0, "west": 1.0, "east": 1.0, "sides": 4.0}


def _two_cubes(path, order=1, hexahedra=False):
    """[0, 2] x [0, 1]^2 as two unit cubes meshed by gmsh (tetrahedra, or hexahedra by
    extruding a recombined square), with volume and surface groups; {tag: elements}."""
    with gmsh_session() as gmsh:
        gmsh.model.add("two cubes")
        occ = gmsh.model.occ
        if hexahedra:
            squares = [(2, occ.addRectangle(x, 0, 0, 1, 1)) for x in (0, 1)]
            occ.fragment(squares[:1], squares[1:])
            occ.extrude(squares, 0, 0, 1, numElements=[3], recombine=True)
            gmsh.option.setNumber("Mesh.RecombineAll", 1)
        else:
            occ.fragment([(3, occ.addBox(0, 0, 0, 1, 1, 1))], [(3, occ.addBox(1, 0, 0, 1, 1, 1))])
        occ.synchronize()
        volumes = sorted(gmsh.model.getEntities(3), key=lambda e: occ.getCenterOfMass(*e)[0])
        for (_, volume), (name, tag) in zip(volumes, CELLS.items(), strict=True):
            gmsh.model.addPhysicalGroup(3, [volume], tag, name)
        surfaces = {}
        for _, surface in gmsh.model.getEntities(2):
            cx, cy, cz = occ.getCenterOfMass(2, surface)
            name = ("bottom" if cz < 1e-9 else "top" if cz > 1 - 1e-9 else "west" if cx < 1e-9
                    else "east" if cx > 2 - 1e-9 else "interface" if abs(cx - 1) < 1e-9
                    else "sides")
            surfaces.setdefault(name, []).append(surface)
        for name, tag in FACETS_3D.items():
            gmsh.model.addPhysicalGroup(2, surfaces[name], tag, name)
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.5)
        gmsh.model.mesh.generate(3)
        gmsh.model.mesh.setOrder(order)
        counts = {tag: sum(len(gmsh.model.mesh.getElements(dim, e)[1][0])
                           for e in gmsh.model.getEntitiesForPhysicalGroup(dim, tag))
                  for dim, tag in gmsh.model.getPhysicalGroups()}
        gmsh.write(str(path))
        return counts


@pytest.fixture(scope="module")
def files3d(tmp_path_factory):
    """The 3D test meshes and their groups' sizes."""
    return _mesh_files(tmp_path_factory, "tags3d", {
        "tets": _two_cubes, "tets-p2": functools.partial(_two_cubes, order=2),
        "hexes": functools.partial(_two_cubes, hexahedra=True),
        "hexes-q2": functools.partial(_two_cubes, order=2, hexahedra=True)})


def _check_3d_tags(mesh, cell_tags, facet_tags, counts):
    """Tag counts as gmsh's groups, unit volumes, the outer faces' areas, the interface's."""
    assert cell_tags.dim == 3 and facet_tags.dim == 2
    assert _counts(cell_tags, mesh) == _expected(counts, CELLS.values())
    assert _counts(facet_tags, mesh) == _expected(counts, FACETS_3D.values())
    volumes = [_measure(mesh, cell_tags, t) for t in CELLS.values()]
    assert sum(volumes) == pytest.approx(2.0, abs=1e-12)
    areas = [_measure(mesh, facet_tags, FACETS_3D[n]) for n in OUTER_3D]
    assert areas == pytest.approx([AREAS_3D[n] for n in OUTER_3D], abs=1e-12)
    return volumes, _measure(mesh, facet_tags, FACETS_3D["interface"], interior=True)


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["tets", "tets-p2", "hexes", "hexes-q2"])
def test_3d_physical_groups_become_tags_and_survive_smoothing(files3d, name):
    """Volume groups are cell tags, surface groups facet tags (read on 1 or 2 ranks); on the
    smoothed mesh (the same topology; order 2: the input) and in its .xdmf they tag the same
    entities."""
    source = read_mesh(files3d.path / f"{name}.msh")
    counts = files3d.counts[name]
    assert source.cell_tags.name == "cell_tags" and source.facet_tags.name == "facet_tags"
    assert source.physical_groups == {**{n: (3, t) for n, t in CELLS.items()},
                                      **{n: (2, t) for n, t in FACETS_3D.items()}}
    volumes, interface = _check_3d_tags(source.mesh, source.cell_tags, source.facet_tags, counts)
    assert volumes == pytest.approx([1.0, 1.0], abs=1e-12) and interface == pytest.approx(1.0)
    smoothed = source.mesh
    if not name.endswith("2"):  # the paper's method, fast (the contract is tested elsewhere)
        result = ufl_smooth.smooth(source.mesh, method="paper")
        assert result.converged and result.inverted_cells_after == 0
        smoothed = result.mesh
        moved = np.abs(smoothed.geometry.x - source.mesh.geometry.x).max(initial=0)
        assert source.mesh.comm.allreduce(moved, op=MPI.MAX) > 1e-3
    out = files3d.path / f"{name}-{MPI.COMM_WORLD.size}-smoothed.xdmf"
    write_mesh(source, smoothed, out)
    mesh, cell_tags, facet_tags = _read_with_dolfinx(out)
    _check_3d_tags(mesh, cell_tags, facet_tags, counts)
    again = read_mesh(out)  # the project's reader takes 3D tags from .xdmf too
    _check_3d_tags(again.mesh, again.cell_tags, again.facet_tags, counts)


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["tets", "tets-p2", "hexes", "hexes-q2"])
def test_3d_xdmf_to_msh_carries_the_tags_as_physical_groups(files3d, name):
    """.msh -> .xdmf -> .msh (a new file, facets as triangles of 3 or 6 nodes, quadrilaterals
    of 4 or 9) keeps them."""
    size = MPI.COMM_WORLD.size
    first = files3d.path / f"to-msh-{name}{size}.xdmf"
    second = files3d.path / f"to-msh-{name}{size}.msh"
    source = read_mesh(files3d.path / f"{name}.msh")
    write_mesh(source, source.mesh, first)
    middle = read_mesh(first)
    write_mesh(middle, middle.mesh, second)
    again = read_mesh(second)
    _check_3d_tags(again.mesh, again.cell_tags, again.facet_tags, files3d.counts[name])


@pytest.mark.mpi
def test_3d_facet_tags_choose_the_boundary_that_moves(files3d):
    """The facets tagged ``top`` move by 0.1 in z (a Function on their dofs, as in a mesh
    motion); the rest of the boundary stays, the interior follows, no cell inverts."""
    source = read_mesh(files3d.path / "tets.msh")
    mesh = source.mesh
    X = coordinate_function(mesh)
    V = X.function_space
    top = dolfinx.fem.locate_dofs_topological(V, 2, source.facet_tags.find(FACETS_3D["top"]))
    u = dolfinx.fem.Function(V)
    u.x.array.reshape(-1, 3)[top, 2] = 0.1
    result = ufl_smooth.smooth(mesh, boundary_displacement=u)
    assert result.converged and result.inverted_cells_after == 0
    shift = (result.coordinates.x.array - X.x.array).reshape(-1, 3)
    kept = np.setdiff1d(boundary_dofs(X) // 3, top)
    assert len(kept) > 0
    error = max(np.abs(shift[top] - [0, 0, 0.1]).max(initial=0),
                np.abs(shift[kept]).max(initial=0))
    assert mesh.comm.allreduce(error, op=MPI.MAX) <= 1e-12
    interior = np.setdiff1d(np.arange(len(shift)), boundary_dofs(X) // 3)
    moved = np.abs(shift[interior]).max(initial=0)
    assert mesh.comm.allreduce(moved, op=MPI.MAX) > 1e-3  # the interior followed
    volume = [_measure(result.mesh, source.cell_tags, t) for t in CELLS.values()]
    assert sum(volume) == pytest.approx(2.2, abs=1e-12)
    assert _measure(result.mesh, source.facet_tags, FACETS_3D["top"]) == pytest.approx(2.0)


@pytest.mark.mpi
def test_3d_sliding_is_refused_in_one_line(files3d):
    source = read_mesh(files3d.path / "tets.msh")
    with pytest.raises(ValueError, match="2D meshes only"):
        ufl_smooth.smooth(source.mesh, sliding=True, facet_tags=source.facet_tags)
