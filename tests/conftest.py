import gc

import pytest
from mpi4py import MPI


@pytest.fixture(autouse=True)
def collect_garbage():
    """Free PETSc objects collectively after every test, as dolfinx's own suite does."""
    yield
    gc.collect()
    MPI.COMM_WORLD.barrier()


@pytest.fixture
def comm():
    return MPI.COMM_WORLD
