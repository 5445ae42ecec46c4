"""Errors raised at the input boundary.

Each carries the offending path and a one-line message; the CLI prints them without a
traceback and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad user input: a missing path, an unreadable file, inconsistent data."""

    def __init__(self, path: str | Path | None, message: str) -> None:
        self.path = None if path is None else Path(path)
        self.message = message
        super().__init__(self.one_line())

    def __reduce__(self):
        """Picklable with its own arguments (a multiprocessing or Ray worker sends it back)."""
        return type(self), (self.path, self.message)

    def one_line(self) -> str:
        text = self.message.replace("\n", " ")
        return f"{self.path}: {text}" if self.path is not None else text


class ScanError(InputError):
    """One scan cannot be used (unreadable, truncated, empty, all NaN, bad time field).

    A few of these inside a long sequence are skipped and counted, not fatal.
    """
