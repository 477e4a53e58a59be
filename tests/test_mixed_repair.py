"""The contract's repair and a folded input's second start on mixed meshes.

The cylinder's boundary layer (corpus "boundary-layer": quads round the hole in triangles) is
the case: the polish squares its stretched quads and squeezes the triangles beside them, so
the clean mesh needs the repair (put back the cells made worse) and the folded one a start
that keeps the layer (:mod:`ufl_smooth.mixed_folds`). gmsh's Laplace2D, with the boundary
fixed, is the bar (``benchmarks/bench_mixed.py``'s set-up).
"""

import pathlib
import sys

import numpy as np
import pytest
from mpi4py import MPI
from test_mixed import _smooth, all_nodes

from ufl_smooth import corpus
from ufl_smooth.contract import MeshQuality, shortfalls
from ufl_smooth.io import read_mesh
from ufl_smooth.mixed import MixedField
from ufl_smooth.mixed_energy import improve_mixed
from ufl_smooth.mixed_folds import folded_nodes, unfold_by_averaging
from ufl_smooth.mixed_quality import MixedQualityMeter
from ufl_smooth.mixed_repair import put_back_worse_cells_mixed
from ufl_smooth.reference import corner_cycle

pytestmark = pytest.mark.mpi

sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "benchmarks"))


@pytest.fixture(scope="module")
def layer(tmp_path_factory):
    """The cylinder's boundary layer at the tests' size: (clean record, folded record)."""
    name = str(tmp_path_factory.mktemp("mixed_repair")) if MPI.COMM_WORLD.rank == 0 else None
    folder = pathlib.Path(MPI.COMM_WORLD.bcast(name))
    return corpus.build_pair("boundary-layer", folder, **corpus.SMALL["boundary-layer"])




def _laplace2d_worst(path) -> float:
    """The worst shape after gmsh's Laplace2D (boundary fixed), measured as ours are."""
    from bench_mixed import gmsh_rank0, measure

    comm = MPI.COMM_WORLD
    x = comm.bcast(gmsh_rank0(path, "Laplace2D")[0] if comm.rank == 0 else None)
    return measure(read_mesh(path).mesh, x=x)["worst_shape"]


def _cells(field: MixedField) -> list[np.ndarray]:
    """Each part's cells as rows of common node numbers (corner cycle), all ranks' cells."""
    from ufl_smooth.mixed import node_indices

    cells = []
    for X in field.parts:
        V = X.function_space
        owned = V.mesh.topology.index_map(2).size_local
        corners = node_indices(X)[V.dofmap.list[:owned][:, corner_cycle(V.mesh.basix_cell())]]
        cells.append(np.concatenate(field.comm.allgather(corners)))
    return cells


def _edges(field: MixedField) -> np.ndarray:
    """The cells' edges as sorted pairs of common node numbers, each once."""
    pairs = [np.stack([c, np.roll(c, -1, axis=1)], -1).reshape(-1, 2) for c in _cells(field)]
    return np.unique(np.sort(np.concatenate(pairs), axis=1), axis=0)


def _gather(field: MixedField, values: np.ndarray) -> np.ndarray:
    """Per-owned-node values of the field's ranks, in the common numbering."""
    return np.concatenate(field.comm.allgather(values))


def test_put_back_restores_exactly_the_cells_made_worse(layer):
    """One interior node moved far: only nodes of its cells go back, and X is the input."""
    field = MixedField(read_mesh(layer[0].path).mesh)
    try:
        before = MixedQualityMeter(field)()
        x_input = field.x.array.copy()
        x = all_nodes(field.mesh)
        edges = _edges(field)
        node = int(np.flatnonzero(~field.mesh.fixed)[field.mesh.num_nodes // 3])
        neighbour = edges[edges[:, 0] == node, 1][0] if np.any(edges[:, 0] == node) else \
            edges[edges[:, 1] == node, 0][0]
        lo, hi = field.owned
        moved = field.x.array.copy().reshape(-1, 2)
        if lo <= node < hi:  # halfway to a neighbour: its cells there are far worse
            moved[node - lo] += 0.5 * (x[neighbour] - x[node])
        field.x.array[:] = moved.ravel()
        assert MixedQualityMeter(field)().worst_shape < before.worst_shape
        back = put_back_worse_cells_mixed(field, x_input, before)
        assert np.array_equal(field.x.array, x_input)
        star = np.unique(np.concatenate([c[np.any(c == node, axis=1)].ravel()
                                         for c in _cells(field)]))
        put_back = np.flatnonzero(_gather(field, back))
        assert node in put_back and np.all(np.isin(put_back, star))
        assert MixedQualityMeter(field)() == before
    finally:
        field.destroy()


def test_polish_holds_the_held_nodes(layer):
    """``improve_mixed(held=...)`` moves no held node and lowers the energy's worst cell."""
    field = MixedField(read_mesh(layer[0].path).mesh)
    try:
        start = field.x.array.copy().reshape(-1, 2)
        lo, hi = field.owned
        held = (np.arange(lo, hi) % 3) == 0
        record = improve_mixed(field, p=16.0, rtol=1e-3, held=held)
        assert record.inverted_cells == 0
        end = field.x.array.reshape(-1, 2)
        assert np.array_equal(end[held], start[held])
        assert np.array_equal(end[field.mesh.fixed[lo:hi]], start[field.mesh.fixed[lo:hi]])
        assert MPI.COMM_WORLD.allreduce(bool(np.any(end[~held] != start[~held])),
                                        op=MPI.LOR)
    finally:
        field.destroy()


def test_unfold_by_averaging_is_one_jacobi_sweep(layer):
    """The folded layer: one sweep of the folded nodes to their neighbours' mean unfolds it,
    equal to a sweep computed here from the gathered edges; no other node moves."""
    field = MixedField(read_mesh(layer[1].path).mesh)
    try:
        meter = MixedQualityMeter(field)
        assert meter().inverted_cells > 0
        x0 = all_nodes(field.mesh)
        nodes = folded_nodes(field)
        figures = unfold_by_averaging(field, meter, nodes, sweeps=1)
        assert figures.inverted_cells == 0
        edges, free = _edges(field), _gather(field, nodes)
        total = np.zeros_like(x0)
        np.add.at(total, edges[:, 0], x0[edges[:, 1]])
        np.add.at(total, edges[:, 1], x0[edges[:, 0]])
        count = np.bincount(edges.ravel(), minlength=len(x0))[:, None]
        expected = np.where(free[:, None], total / count, x0)
        field.to_parts()
        x1 = _gather(field, field.x.array.copy().reshape(-1, 2))
        assert np.abs(x1 - expected).max() <= 1e-14
        assert np.array_equal(x1[~free], x0[~free])
        assert not np.any(free[field.mesh.fixed])
    finally:
        field.destroy()


@pytest.mark.parametrize("target", ["ideal", "aspect"])
@pytest.mark.parametrize("folded", [False, True])
def test_boundary_layer_beats_laplace2d(layer, folded, target, monkeypatch):
    """Valid, no worse than a clean input, and a worst cell above gmsh's Laplace2D's. Against
    the unit square the repair (clean) and the second start (folded) are what get there;
    against the boxes (the default) the clean layer ends by the back-off (0.834, the square
    0.826) and the folded one by its first polish (0.862)."""
    monkeypatch.setattr(sys.modules["ufl_smooth.untangle"], "POLISH_TARGET", target)
    record = layer[int(folded)]
    _, result = _smooth(record.path)
    assert result.converged and result.inverted_cells_after == 0, result.shortfalls
    before, after = (MeshQuality(**q) for q in (result.quality_before, result.quality_after))
    if not folded:
        assert not shortfalls(after, before)
    if target == "ideal" and not folded:
        assert result.stages[-1]["stage"] == "put back the cells made worse"
    elif target == "ideal":
        assert any(s["stage"].startswith("second start") and s["kept"] for s in result.stages)
    assert after.worst_shape > _laplace2d_worst(record.path)


@pytest.mark.parametrize("folded", [False, True])
def test_repair_serial_equals_parallel(layer, folded):
    """All ranks together give the nodes that one rank alone gives (1e-10)."""
    path = layer[int(folded)].path
    _, world = _smooth(path)
    _, alone = _smooth(path, MPI.COMM_SELF, petsc_options_prefix=f"self{MPI.COMM_WORLD.rank}_")
    assert world.converged and alone.converged
    assert [s["stage"] for s in world.stages] == [s["stage"] for s in alone.stages]
    assert np.abs(all_nodes(world.mesh) - all_nodes(alone.mesh)).max() <= 1e-10


def test_untangle_near_folds_moves_only_the_free_nodes(layer):
    """The fallback of the second start: the folded layer untangled and polished with the
    nodes beyond 2 rings of the inverted cells held: valid, and those nodes unmoved."""
    from ufl_smooth.mixed_energy import untangle_mixed
    from ufl_smooth.mixed_folds import fold_neighbourhood, untangle_near_folds

    field = MixedField(read_mesh(layer[1].path).mesh)
    try:
        meter = MixedQualityMeter(field)
        x0 = field.x.array.copy().reshape(-1, 2)
        free = fold_neighbourhood(field)
        assert MPI.COMM_WORLD.allreduce(int(free.sum())) < field.mesh.num_nodes // 2
        record, figures = untangle_near_folds(
            field, meter, lambda f, **k: untangle_mixed(f, max_it=3, until_valid=True, **k),
            improve_mixed, free, "near_", 16.0, 1e-3)
        assert record["converged"] and figures.inverted_cells == 0
        x1 = field.x.array.reshape(-1, 2)
        assert np.array_equal(x1[~free], x0[~free])
        assert MPI.COMM_WORLD.allreduce(bool(np.any(x1[free] != x0[free])), op=MPI.LOR)
    finally:
        field.destroy()
