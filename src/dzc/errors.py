"""Exceptions of dzc.

Every error a user can cause is a :class:`DzcError` (or a subclass).  Its ``str()`` is one
line that names the file (when there is one) and the cause; the CLI prints exactly that line
and exits non-zero, without a traceback.
"""
from __future__ import annotations

from os import PathLike


class DzcError(Exception):
    """A user-facing error: one line naming the file (if any) and the cause."""

    def __init__(self, message: str, path: str | PathLike | None = None):
        self.message = " ".join(str(message).split())  # always one line
        self.path = None if path is None else str(path)
        super().__init__(self.message if self.path is None else f"{self.path}: {self.message}")


class FrameError(DzcError):
    """A frame violates the frame contract (docs/frames.md)."""


class SessionError(DzcError):
    """The frames of a session do not fit together (sensor, site, pairs)."""


class CatalogError(DzcError):
    """A star catalogue cannot be read, built or queried."""


class EOPError(DzcError):
    """Earth orientation parameters are missing or the epoch is beyond the table."""


class SolveError(DzcError):
    """A frame or a session cannot be solved."""


class ReportError(DzcError):
    """A result file cannot be read or does not have what a report needs."""
