"""Collective checks: a check that can fail on one rank makes every rank raise, none hang."""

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
