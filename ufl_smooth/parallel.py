"""Collective steps: checks that make every rank raise (none hang), marks shared by ranks.

A check that can fail on one rank makes every rank raise; marks set on one rank reach every
rank that shares the entry.
"""

import dolfinx
import numpy as np
from mpi4py import MPI


def raise_if_any(comm: MPI.Comm, message: str | None, error: type[Exception] = ValueError) -> None:
    """Raise ``error`` on every rank if any rank has a ``message`` (the lowest rank's is used).

    Every rank must call this, with ``None`` where its own check passed.
    """
    messages = [m for m in comm.allgather(message) if m is not None]
    if messages:
        raise error(messages[0])


def any_rank(comm: MPI.Comm, flag: bool) -> bool:
    """True on every rank if ``flag`` is true on some rank."""
    return bool(comm.allreduce(bool(flag), op=MPI.LOR))


def mark_shared(marks: dolfinx.fem.Function, entries: np.ndarray) -> np.ndarray:
    """Mark ``entries`` (local indices into ``marks.x.array``) on every rank sharing them.

    Collective. Returns the local entries (ghosts included) marked on any rank, so far.
    """
    marks.x.array[entries] = 1.0
    marks.x.scatter_reverse(dolfinx.la.InsertMode.add)
    marks.x.scatter_forward()
    return marks.x.array > 0
