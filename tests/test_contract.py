"""The contract on real gmsh meshes: clean in, valid and no worse out; folded in, valid out.

The corpus (``ufl_smooth.corpus``) was not designed for the code: frontal and Delaunay
triangles, recombined and Blossom quads, transfinite next to unstructured blocks, size fields,
boundary layers, holes, several surfaces, order 2 with gmsh's curved nodes, each clean and with
interior nodes pushed across a neighbour, and holes moved by large rotations and shifts.
"""

import pathlib
import warnings

import numpy as np
import pytest
from helpers import nodes_by_input_index, smooth_msh
from mpi4py import MPI

import ufl_smooth
from ufl_smooth import corpus
from ufl_smooth.contract import shortfalls
from ufl_smooth.io import read_msh

SINGLE_TYPE = [name for name, build in corpus.CASES.items()
               if name not in ("dfg-mixed", "tfi-unstructured-mixed", "boundary-layer",
                               "airfoil-layer")]
# Run under mpiexec -n 2 too: one of each kind, to keep the parallel suite short.
PARALLEL = {"plate-two-holes", "dfg-quads", "plate-hole-p2", "l-tfi",
            "ellipse-quads-rotate90", "dfg-triangles-shift"}


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    name = str(tmp_path_factory.mktemp("contract")) if MPI.COMM_WORLD.rank == 0 else None
    folder = pathlib.Path(MPI.COMM_WORLD.bcast(name))
    return {"folder": folder}


def _record(cases, name: str, folded: bool):
    """The corpus mesh (built on first use, at the small sizes), shared by the tests."""
    key = (name, folded)
    if key not in cases:
        base = corpus.MOTIONS[name][0] if name in corpus.MOTIONS else name
        size = corpus.SMALL.get(base, {})
        if name in corpus.MOTIONS:
            cases[key] = corpus.build(name, cases["folder"], **size)
        else:
            cases[(name, False)], cases[(name, True)] = corpus.build_pair(
                name, cases["folder"], **size)
    return cases[key]


def _marks(names):
    return [pytest.param(n, marks=pytest.mark.mpi) if n in PARALLEL else n for n in names]


# Folded inputs: the folded variants, the clean cases that are degenerate already, the motions.
FOLDED = ([(n, True) for n in SINGLE_TYPE] + [(n, False) for n in corpus.DEGENERATE]
          + [(n, False) for n in corpus.MOTIONS])


@pytest.mark.parametrize("name", _marks(n for n in SINGLE_TYPE if n not in corpus.DEGENERATE))
def test_clean_mesh_comes_out_valid_and_no_worse(cases, name):
    result, before, _ = smooth_msh(_record(cases, name, False).path)
    assert result.converged, result.shortfalls
    assert result.inverted_cells_after == 0
    after = result.quality_after
    assert not shortfalls(type(before)(**after), before)
    assert after != before.as_dict()  # smoothed, not handed back unchanged


@pytest.mark.parametrize(("name", "folded"), [
    pytest.param(n, f, marks=pytest.mark.mpi) if n in PARALLEL else (n, f) for n, f in FOLDED])
def test_folded_mesh_comes_out_valid(cases, name, folded):
    record = _record(cases, name, folded)
    result, before, _ = smooth_msh(record.path)
    assert before.inverted_cells > 0
    assert result.converged and result.inverted_cells_after == 0


@pytest.mark.mpi
def test_robust_method_serial_equals_parallel(cases):
    """The whole default pipeline gives the same nodes on all ranks as on one."""
    path = _record(cases, "u-tfi", True).path
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ufl_smooth.SmoothingWarning)
        world = ufl_smooth.smooth(read_msh(path).mesh)
        alone = ufl_smooth.smooth(read_msh(path, MPI.COMM_SELF).mesh,
                                  petsc_options_prefix=f"self{MPI.COMM_WORLD.rank}_")
    assert world.converged and alone.converged
    x_alone = alone.mesh.geometry.x[:, :2][np.argsort(alone.mesh.geometry.input_global_indices)]
    assert np.abs(nodes_by_input_index(world.mesh) - x_alone).max() <= 1e-8
