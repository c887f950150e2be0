"""The one exception type for bad input.

Everything the user can get wrong (a missing file, a truncated HDF5, a NaN in a
CSV, an unknown key in a config) raises :class:`LioError` with a message that names
the file and the field. The CLI prints it as one line on stderr and exits non-zero;
any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path


class LioError(Exception):
    """Bad input: a message for the user, not a bug."""

    def __init__(self, message: str, *, path: str | Path | None = None, field: str | None = None):
        self.path = None if path is None else str(path)
        self.field = field
        prefix = ""
        if self.path is not None:
            prefix += f"{self.path}: "
        if field is not None:
            prefix += f"{field}: "
        super().__init__(prefix + message)


class LioWarning(UserWarning):
    """Usable but questionable input (e.g. a long IMU gap a converter filled); Python's warning
    machinery shows it as one ``lio: warning: ...`` line on stderr."""


def warn(message: str, *, path: str | Path | None = None, field: str | None = None) -> None:
    """Issue a :class:`LioWarning` prefixed like :class:`LioError` (``path: field: message``)."""
    prefix = ("" if path is None else f"{path}: ") + ("" if field is None else f"{field}: ")
    warnings.warn(LioWarning(prefix + message), stacklevel=2)


_python_showwarning = warnings.showwarning


def _showwarning(message, category, filename, lineno, file=None, line=None) -> None:
    """A :class:`LioWarning` as one ``lio: warning:`` line on stderr, on its own line past any
    progress bar (``tqdm.write``); any other warning as Python shows it."""
    if not issubclass(category, LioWarning):
        return _python_showwarning(message, category, filename, lineno, file, line)
    from tqdm import tqdm

    tqdm.write(f"lio: warning: {message}", file=file or sys.stderr)


warnings.showwarning = _showwarning
