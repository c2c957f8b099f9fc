"""The exception types of `jaxps.io`: `DataError` and its output-side case `OutputRefusedError`."""

from __future__ import annotations

import os

__all__ = ["DataError", "OutputRefusedError"]


class DataError(ValueError):
    """A data file is missing, unreadable or inconsistent with the others.

    The message is **one line**: ``"<file>: <what is wrong>; <how to fix it>"``, so a command
    line tool can print it as is and exit non-zero. The offending file is kept in ``path``
    (``None`` when no single file is to blame).

    **Arguments:**

    - ``path``: the file or directory concerned (``str`` / ``os.PathLike`` / ``None``).
    - ``problem``: what is wrong, e.g. ``"has 95 rows but filenames.txt lists 96 images"``.
    - ``fix``: how to fix it (optional), e.g. ``"give one light per image"``.
    """

    def __init__(self, path: str | os.PathLike | None, problem: str, fix: str = ""):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        self.fix = fix
        msg = problem if self.path is None else f"{self.path}: {problem}"
        if fix:
            msg = f"{msg}; {fix}"
        # One line, whatever the pieces contained (a path may hold a newline, rarely).
        super().__init__(" ".join(msg.splitlines()))

    def __reduce__(self):  # keep pickling (multiprocessing) working with the custom __init__
        return (type(self), (self.path, self.problem, self.fix))


class OutputRefusedError(DataError):
    """An output path exists (or is the input) and may not be written or replaced.

    A `DataError` (same one-line message), told apart so that the command line exits with
    code 4 ("the output exists and was not replaced") rather than 3, also when the output
    appears only while a run is writing (two runs on one ``--out``).
    """
