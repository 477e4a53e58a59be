"""PETSc options: set under a prefix for as long as they are read, then removed.

Every PETSc object here reads its options through :func:`options_scope`, so nothing is left in
the global options database after a run, whether it succeeded or raised.
"""

import contextlib

from petsc4py import PETSc


class OptionsScope:
    """Options set under ``prefix`` by :meth:`set` and removed again by :meth:`clear`.

    A value that was already in the database under the same name is put back by ``clear``.
    """

    def __init__(self, prefix: str, options: dict):
        self.prefix = prefix
        self.options = dict(options)
        self._database = PETSc.Options(prefix)
        self._previous: dict[str, str] = {}
        self._active = False

    def set(self) -> None:
        """Put the options into the database."""
        self._previous = {key: self._database.getString(key) for key in self.options
                          if self._database.hasName(key)}
        for key, value in self.options.items():
            self._database[key] = value
        self._active = True

    def clear(self) -> None:
        """Remove what :meth:`set` put in (idempotent)."""
        if not self._active:
            return
        for key in self.options:
            self._database.delValue(key)
        for key, value in self._previous.items():
            self._database[key] = value
        self._active = False


@contextlib.contextmanager
def options_scope(prefix: str, options: dict):
    """The options set under ``prefix`` inside the block, removed on every way out."""
    scope = OptionsScope(prefix, options)
    scope.set()
    try:
        yield scope
    finally:
        scope.clear()


def leftover_options(prefix: str) -> list[str]:
    """Names in the global database that start with ``prefix`` (for tests: should be none)."""
    return sorted(key for key in PETSc.Options().getAll() if key.startswith(prefix))
