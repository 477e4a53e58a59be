"""Sliding boundary nodes on mixed triangle/quadrilateral meshes (smooth(..., sliding=True)).

The meshes are gmsh's (``ufl_smooth.corpus``): the DFG channel recombined with leftover
triangles, at order 1 and 2 (curved on the hole), clean and folded. Its groups: ``hole``
(10), ``inlet`` (11), ``outlet`` (12), ``walls`` (13); the four corners are where they meet.
"""

import pathlib
import subprocess
import sys
import warnings

import dolfinx
import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc
from test_mixed import _build_p2, all_nodes
from ufl_smooth.forms.shape_energy import polish_energy

import ufl_smooth
from ufl_smooth import corpus
from ufl_smooth.io import read_mesh
from ufl_smooth.mixed import GlobalSystem, MixedField
from ufl_smooth.mixed_energy import _MixedEnergy
from ufl_smooth.mixed_sliding import MixedNodes, mixed_sliding
from ufl_smooth.sliding import SlidingBoundary

pytestmark = pytest.mark.mpi

LENGTH, HEIGHT = corpus.DFG["length"], corpus.DFG["height"]
CENTRE, RADIUS = np.array(corpus.DFG["centre"]), corpus.DFG["radius"]
HOLE, INLET, OUTLET, WALLS = 10, 11, 12, 13


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """name -> (clean record, folded record): the channel at order 1 and 2."""
    name = str(tmp_path_factory.mktemp("mixed_sliding")) if MPI.COMM_WORLD.rank == 0 else None
    folder = pathlib.Path(MPI.COMM_WORLD.bcast(name))
    return {"dfg-mixed": corpus.build_pair("dfg-mixed", folder, **corpus.SMALL["dfg-mixed"]),
            "dfg-mixed-p2": corpus._on_rank0(MPI.COMM_WORLD, _build_p2, folder, "dfg-mixed-p2")}


def _smooth(path, comm=MPI.COMM_WORLD, **kwargs):
    source = read_mesh(path, comm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        return source, ufl_smooth.smooth(source, **kwargs)


def _sides(x: np.ndarray) -> dict:
    """Which nodes lie on the channel's straight sides, each side's coordinate that holds."""
    return {"inlet": (np.abs(x[:, 0]) <= 1e-12, 0),
            "outlet": (np.abs(x[:, 0] - LENGTH) <= 1e-12, 0),
            "bottom": (np.abs(x[:, 1]) <= 1e-12, 1),
            "top": (np.abs(x[:, 1] - HEIGHT) <= 1e-12, 1)}


def _corners(x: np.ndarray) -> np.ndarray:
    sides = _sides(x)
    return ((sides["inlet"][0] | sides["outlet"][0]) & (sides["bottom"][0] | sides["top"][0]))


def _hole(x: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.norm(x - CENTRE, axis=1) - RADIUS) <= 1e-6


def _curve_distance(source, result) -> float:
    """How far the result's sliding nodes are from the input's boundary curve."""
    before, after = MixedField(source.mesh), MixedField(result.mesh)
    try:
        return SlidingBoundary(MixedNodes(before)).distance_to_curve(after)
    finally:
        before.destroy()
        after.destroy()


@pytest.mark.parametrize(("case", "folded"), [("dfg-mixed", False), ("dfg-mixed", True),
                                              ("dfg-mixed-p2", False)])
def test_nodes_slide_along_the_boundary(meshes, case, folded):
    """Straight sides keep their coordinate (1e-10), hole nodes stay on the input's curve
    (polyline or order-2 edges, 1e-12) and near the circle, corners stay (1e-12), the
    output is valid and (for a clean input) no worse; nodes did slide.

    Not the folded order-2 channel: there the polish lowers the untangled mesh's worst cell,
    with the boundary fixed or sliding, and is undone (nothing slides).
    """
    source, result = _smooth(meshes[case][int(folded)].path, sliding=True)
    assert result.converged, result.shortfalls
    assert result.inverted_cells_after == 0 and not result.shortfalls
    assert any(s.get("sliding_nodes", 0) > 0 for s in result.stages)
    x0, x1 = all_nodes(source.mesh), all_nodes(result.mesh)
    boundary = source.mesh.fixed
    for on, axis in _sides(x0).values():
        assert np.abs(x1[on, axis] - x0[on, axis]).max() <= 1e-10
    corners = _corners(x0)
    assert corners.sum() == 4
    assert np.abs(x1[corners] - x0[corners]).max() <= 1e-12
    hole = _hole(x0) & boundary
    assert hole.sum() > 10
    assert _curve_distance(source, result) <= 1e-12
    # a node between two P1 vertices is on the chord; the chord's sagitta is below h^2 / 8 r
    radius = np.linalg.norm(x1[hole] - CENTRE, axis=1)
    assert np.abs(radius - RADIUS).max() <= 0.02 * RADIUS
    assert np.abs(x1[boundary] - x0[boundary]).max() > 1e-3  # they slid


def test_groups_choose_what_slides(meshes):
    """sliding=(walls,): the walls' nodes slide, the inlet's, outlet's and hole's stay."""
    source, result = _smooth(meshes["dfg-mixed"][0].path, sliding=(WALLS,))
    assert result.converged, result.shortfalls
    x0, x1 = all_nodes(source.mesh), all_nodes(result.mesh)
    sides = _sides(x0)
    walls = (sides["bottom"][0] | sides["top"][0]) & ~_corners(x0)
    held = sides["inlet"][0] | sides["outlet"][0] | (_hole(x0) & source.mesh.fixed)
    assert np.abs(x1[held] - x0[held]).max() <= 1e-12
    assert np.abs(x1[walls, 1] - x0[walls, 1]).max() <= 1e-10
    assert np.abs(x1[walls, 0] - x0[walls, 0]).max() > 1e-3


def test_groups_of_the_file_are_the_edge_tags(meshes):
    """The reader keeps the 1D groups: every boundary edge is tagged, by where it lies."""
    source = read_mesh(meshes["dfg-mixed"][0].path)
    tags = source.facet_tags
    x = all_nodes(source.mesh)
    assert set(np.unique(tags.values)) == {HOLE, INLET, OUTLET, WALLS}
    assert np.all(source.mesh.fixed[tags.vertices])
    ends = x[tags.vertices]
    assert np.all(_hole(ends.reshape(-1, 2)).reshape(-1, 2)[tags.values == HOLE])
    assert np.allclose(ends[tags.values == INLET][..., 0], 0.0)
    assert np.allclose(ends[tags.values == OUTLET][..., 0], LENGTH)


@pytest.mark.parametrize("case", ["dfg-mixed", "dfg-mixed-p2"])
def test_serial_equals_parallel(meshes, case):
    """With sliding, all ranks give the nodes of one rank alone (to 1e-10), order 1 and 2.

    At order 2 this needs the Newton matrix's curvature term clipped at zero (``convex``):
    with the exact term the polish's steps were ascent directions, its line searches failed
    and the shifted retries took the two runs down different paths (nodes 1.5e-3 apart).
    """
    path = meshes[case][0].path
    _, world = _smooth(path, sliding=True)
    _, alone = _smooth(path, MPI.COMM_SELF, sliding=True,
                       petsc_options_prefix=f"self{MPI.COMM_WORLD.rank}_")
    assert world.converged and alone.converged
    assert not world.shortfalls and not alone.shortfalls
    assert np.abs(all_nodes(world.mesh) - all_nodes(alone.mesh)).max() <= 1e-10


def test_sliding_polish_steps_are_descent_directions(meshes):
    """The order-2 channel's sliding polish: every stage ends on a convergence test (no
    failed line search, SNES reason > 0), and the nodes stay on the input's curve."""
    import ufl_smooth.untangle as untangle

    reasons, record = [], untangle._record

    def spy(result, snes):
        reasons.append(int(record(result, snes)))
        return reasons[-1]

    untangle._record = spy
    try:
        source, result = _smooth(meshes["dfg-mixed-p2"][0].path, sliding=True)
    finally:
        untangle._record = record
    assert result.converged and reasons and all(r > 0 for r in reasons), reasons
    before, after = MixedField(source.mesh), MixedField(result.mesh)
    try:
        assert SlidingBoundary(MixedNodes(before)).distance_to_curve(after) <= 1e-12
    finally:
        before.destroy()
        after.destroy()


def _constrained_orders(field: MixedField, h0: float = 1e-4) -> np.ndarray:
    """Observed orders of |G(x + h dx) - G(x) - h A dx|, G and A the polish's residual and
    exact Jacobian on the global system constrained by the sliding boundary
    (``test_sliding``'s test on one mesh)."""
    from helpers import remainder_orders

    def orders(snes, wrapper, boundary, x0, dx):
        boundary.convex = False  # the exact curvature term
        return remainder_orders(snes, wrapper.A, x0, dx, h0)

    return _constrained(field, orders)


def _constrained(field: MixedField, check):
    """``check(snes, wrapper, boundary, x0, dx)`` on the p = 4 polish constrained by the
    sliding boundary, at a perturbed point with the sliding nodes off the curve's vertices,
    dx random (zero at the fixed nodes)."""
    boundary = mixed_sliding(field, None, True)
    lo, hi = field.owned
    x = field.x.array.reshape(-1, 2).copy()
    interior = ~field.mesh.fixed[lo:hi]
    x[interior] += 0.002 * np.column_stack([np.sin(7 * x[interior, 0] + 3 * x[interior, 1]),
                                           np.cos(5 * x[interior, 0] - 4 * x[interior, 1])])
    # off the input's vertices, where the order-1 polyline has a kink
    x[boundary.nodes] = boundary.chains.evaluate(boundary.chain, boundary.s + 0.3)[0]
    field.x.array[:] = x.ravel()
    field.to_parts()
    setup = _MixedEnergy(field)
    p = setup.constants(4.0)
    E, F, H = setup.forms([polish_energy(X, s.o, q, s.cellname, s.degree, s.interior)
                           for X, s, q in zip(field.parts, setup.parts, p, strict=True)])
    system = GlobalSystem(field, F, H, held=boundary.fixed_nodes)
    snes = PETSc.SNES().create(field.comm)
    snes.setFunction(lambda snes, x, b: system.residual(x, b), system.b)
    snes.setJacobian(lambda snes, x, A, P: system.jacobian(x, A), system.A)
    wrapper = boundary.attach(snes)
    x0, dx = field.vector.copy(), field.vector.duplicate()
    try:
        wrapper.rebase()
        rows = np.random.default_rng(3).uniform(-1.0, 1.0, (field.mesh.num_nodes, 2))[lo:hi]
        rows[boundary.fixed_nodes] = 0.0
        dx.array[:] = rows.ravel()
        return check(snes, wrapper, boundary, x0, dx)
    finally:
        for item in (wrapper, x0, dx, system, snes):
            item.destroy()


@pytest.mark.parametrize("case", ["dfg-mixed", "dfg-mixed-p2"])
def test_taylor_constrained_global_jacobian(meshes, case):
    """The constrained Newton matrix on the mixed global system is exact (orders >= 1.9):
    P^T J P plus the curvature term on the order-2 hole."""
    field = MixedField(read_mesh(meshes[case][0].path).mesh)
    try:
        orders = _constrained_orders(field)
    finally:
        field.destroy()
    assert np.all(orders >= 1.9), orders


def test_convex_newton_matrix_adds_the_negative_curvature_back(meshes):
    """``convex`` (the mixed default) changes only the sliding nodes' tangential blocks of
    the order-2 Newton matrix, each by max(-kappa, 0) t t^T with kappa the exact curvature
    coefficient: the exact matrix plus a positive semi-definite term (here not zero)."""
    def difference(snes, wrapper, boundary, x0, dx):
        boundary.convex = True
        snes.computeJacobian(x0, wrapper.A)
        convex = wrapper.A.copy()
        boundary.convex = False
        snes.computeJacobian(x0, wrapper.A)
        convex.axpy(-1.0, wrapper.A)
        lo = 2 * boundary.layout.offset
        indptr, indices, values = convex.getValuesCSR()
        convex.destroy()
        dense = np.zeros((len(indptr) - 1, 2))  # each owned row's entries in its own block
        for row in range(len(indptr) - 1):
            for k in range(indptr[row], indptr[row + 1]):
                column = indices[k] - lo
                if values[k] != 0.0:
                    assert column // 2 == row // 2, "an entry outside the node's block"
                    dense[row, column % 2] = values[k]
        owned = boundary.nodes[boundary.owned]
        t = boundary.tangent[boundary.owned]
        blocks = dense.reshape(-1, 2, 2)
        other = np.ones(len(blocks), dtype=bool)
        other[owned] = False
        assert np.all(blocks[other] == 0.0)
        # each sliding block is m t t^T with m >= 0
        m = np.einsum("ni,nij,nj->n", t, blocks[owned], t)
        assert np.abs(blocks[owned] - m[:, None, None] * t[:, :, None] * t[:, None, :]).max(
            initial=0.0) <= 1e-12 * max(1.0, np.abs(m).max(initial=0.0))
        assert np.all(m >= 0.0)
        return MPI.COMM_WORLD.allreduce(float(m.max(initial=0.0)), op=MPI.MAX)

    field = MixedField(read_mesh(meshes["dfg-mixed-p2"][0].path).mesh)
    try:
        assert _constrained(field, difference) > 0.0
    finally:
        field.destroy()


def test_chains_are_those_of_the_mesh_split_into_triangles(meshes):
    """The mixed boundary (parts' exterior edges minus the interface) is the boundary the
    single-type path finds on the same P2 channel with its quads cut into triangles: the
    same edges (nodes and positions), fixed nodes and chains."""
    import dolfinx.io.gmsh
    from test_mixed import _split_into_triangles

    from ufl_smooth.coordinates import coordinate_function
    from ufl_smooth.meshes import create_mesh
    from ufl_smooth.sliding import CORNER_ANGLE_DEG, FunctionNodes, build_chains

    comm = MPI.COMM_WORLD
    path = meshes["dfg-mixed-p2"][0].path
    x, triangles = _split_into_triangles(path) if comm.rank == 0 else (None, None)
    perm = dolfinx.io.gmsh.cell_perm_array(dolfinx.mesh.CellType.triangle, 6)
    split = create_mesh(comm, None if triangles is None else triangles[:, perm], x,
                        "triangle", 2)
    field = MixedField(read_mesh(path).mesh)
    try:
        found = [MixedNodes(field).boundary_edges(None),
                 FunctionNodes(coordinate_function(split)).boundary_edges(None)]
    finally:
        field.destroy()
    edges, positions = [], []
    for ids, xs, _ in found:
        order = np.lexsort(np.sort(ids[:, :2], axis=1).T[::-1])
        edges.append((np.sort(ids[order][:, :2], axis=1), ids[order][:, 2]))
        at = np.full((field.mesh.num_nodes, 2), np.nan)
        at[ids.ravel()] = xs.reshape(-1, 2)  # each boundary node's position
        positions.append(at)
    (pairs, mids), (pairs1, mids1) = edges
    assert len(pairs) > 20 and np.array_equal(pairs, pairs1) and np.array_equal(mids, mids1)
    assert np.array_equal(positions[0], positions[1], equal_nan=True)
    assert np.all(found[0][2] == found[0][2][0])  # no tags given: all untagged
    chains = [build_chains(*f, 2, CORNER_ANGLE_DEG) for f in found]
    (c0, where0, fixed0), (c1, where1, fixed1) = chains
    assert fixed0 == fixed1 and len(fixed0) == 4  # the channel's corners
    assert set(where0) == set(where1)
    assert sorted(c0.count) == sorted(c1.count) and sorted(c0.closed) == sorted(c1.closed)


def test_bad_arguments(meshes):
    source = read_mesh(meshes["dfg-mixed"][0].path)
    with pytest.raises(ValueError, match="robust method"):
        ufl_smooth.smooth(source, method="paper", sliding=True)
    with pytest.raises(ValueError, match="sliding must be"):
        ufl_smooth.smooth(source, sliding="yes")
    empty = np.zeros(0, np.int32)
    part_tags = dolfinx.mesh.meshtags(source.mesh.parts[0], 1, empty, empty)
    with pytest.raises(ValueError, match="EdgeTags"):
        ufl_smooth.smooth(source, sliding=True, facet_tags=part_tags)


@pytest.mark.serial
def test_command_line_sliding(meshes, tmp_path):
    """ufl-smooth --sliding and --sliding-groups on a mixed .msh: exit 0, sides kept."""
    path = meshes["dfg-mixed"][0].path
    x0 = all_nodes(read_mesh(path).mesh)
    sides = _sides(x0)
    for flags in (["--sliding"], ["--sliding-groups", str(WALLS)]):
        out = tmp_path / "out.msh"
        run = subprocess.run([sys.executable, "-m", "ufl_smooth", str(path), "-o", str(out),
                              "-q", *flags], capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        x1 = all_nodes(read_mesh(out).mesh)
        for on, axis in sides.values():
            assert np.abs(x1[on, axis] - x0[on, axis]).max() <= 1e-10
        walls = (sides["bottom"][0] | sides["top"][0]) & ~_corners(x0)
        assert np.abs(x1[walls, 0] - x0[walls, 0]).max() > 1e-3
