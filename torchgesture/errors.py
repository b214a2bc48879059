"""The error types torchgesture raises for bad input.

Every reader raises :class:`FormatError` (a ``ValueError``) naming the file, and the line for
text formats, so a user can fix the input without reading a traceback.
"""
from __future__ import annotations

import os

__all__ = ["TorchGestureError", "FormatError"]


class TorchGestureError(Exception):
    """Base class of every error torchgesture raises on purpose."""


class FormatError(TorchGestureError, ValueError):
    """A file (or an in-memory input) is malformed.

    Args:
        path: the offending file (or a short description of the input).
        message: what is wrong, in words a user can act on.
        line: 1-based line number for text formats.

    >>> str(FormatError("take.bvh", "expected 6 channels, got 3", line=12))
    'take.bvh:12: expected 6 channels, got 3'
    """

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None):
        self.path = os.fspath(path)
        self.message = message
        self.line = line
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        # pickle rebuilds an exception from ``args`` (the one formatted string) unless told the
        # constructor's own arguments: without this, an error raised in a worker of a process pool
        # broke the pool instead of reaching the caller
        return type(self), (self.path, self.message, self.line)
