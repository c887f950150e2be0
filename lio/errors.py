"""The one exception type for bad input.

Everything the user can get wrong (a missing file, a truncated HDF5, a NaN in a
CSV, an unknown key in a config) raises :class:`LioError` with a message that names
the file and the field. The CLI prints it as one line on stderr and exits non-zero;
any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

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
