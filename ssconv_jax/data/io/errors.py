"""The exception raised for malformed dataset files."""

from __future__ import annotations

import os


class DatasetFormatError(ValueError):
    """A dataset file is missing, unreadable or does not follow its format.

    The message always names the offending file (``path``) so that a user can find it.
    """

    def __init__(self, path: str | os.PathLike | None, message: str):
        self.path = None if path is None else os.fspath(path)
        where = f"{self.path}: " if self.path is not None else ""
        super().__init__(f"{where}{message}")
