"""Files that appear whole or not at all: written under a temporary name, then renamed."""

import contextlib
import os
import pathlib
import shutil
import tempfile

from mpi4py import MPI

from ufl_smooth.parallel import raise_if_any


@contextlib.contextmanager
def atomic_path(target: pathlib.Path):
    """A temporary path beside ``target`` that replaces it when the block succeeds."""
    target = pathlib.Path(target)
    if not target.parent.is_dir():
        raise FileNotFoundError(f"{target.parent}: output folder does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=target.suffix, dir=target.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a new file gets the usual mode
    try:
        yield pathlib.Path(tmp)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def on_rank_zero(comm: MPI.Comm, work) -> None:
    """Call ``work()`` on rank 0; an error there is raised on every rank (none waits)."""
    message = None
    if comm.rank == 0:
        try:
            work()
        except Exception as error:  # gmsh raises plain Exceptions
            message = str(error) or type(error).__name__
    raise_if_any(comm, message, OSError)


@contextlib.contextmanager
def atomic_folder(comm: MPI.Comm, targets: list[pathlib.Path]):
    """A temporary folder beside the targets, the same on every rank (collective).

    When the block succeeds, the folder's files of the targets' names replace them. Rank 0 does
    the file work; an error there is raised on every rank.
    """
    parent, folder = targets[0].parent, None

    def create() -> None:
        nonlocal folder
        if not parent.is_dir():
            raise FileNotFoundError(f"{parent}: output folder does not exist")
        folder = tempfile.mkdtemp(prefix=".ufl-smooth.", dir=parent)

    def replace() -> None:
        for target in targets:
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(pathlib.Path(folder) / target.name, target)

    on_rank_zero(comm, create)
    folder = comm.bcast(folder, root=0)
    try:
        yield pathlib.Path(folder)
        comm.barrier()  # every rank has written its part
        on_rank_zero(comm, replace)
    finally:
        if comm.rank == 0:
            shutil.rmtree(folder, ignore_errors=True)
