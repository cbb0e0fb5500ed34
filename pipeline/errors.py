"""Typed errors. Library code raises these; only :mod:`pipeline.cli` maps them to exit codes.

``InputError`` (exit status 2) is bad input that a person can fix: it names the file and, where
there is one, the key, line, scan, joint or marker, and says what is wrong, on one line.
Anything else escaping a stage is an internal error (exit status 1).
"""

from __future__ import annotations

from os import PathLike


class PosableError(Exception):
    """Base class of the errors posable raises on purpose."""


class InputError(PosableError):
    """Bad input: a file, key or value that a person must fix (exit status 2).

    ``where`` is the file (and optionally ``:line`` or a key path), ``what`` the reason.
    ``str(err)`` is the one line the CLI prints: ``"<where>: <what>"``.
    """

    def __init__(self, where: str | PathLike[str], what: str) -> None:
        self.where = str(where)
        self.what = " ".join(str(what).split())  # always one line
        super().__init__(f"{self.where}: {self.what}")

    def __reduce__(self):  # so an InputError crosses process boundaries (executor workers)
        return (type(self), (self.where, self.what))


class BusyError(PosableError):
    """Another posable process holds the lock on the same asset or take (exit status 3)."""
