"""Output folders that appear whole or not at all.

Every command that writes a folder (``convert``, ``simulate``, ``filter``, ``evaluate``, ``demo``)
fills a hidden sibling ``.<name>.partial-XXXX`` and renames it to the target only when all
succeeded; on any error or interrupt the partial folder is removed.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from lio.errors import LioError


def check_new_output_dir(out_dir: str | Path) -> None:
    """An output folder must not exist yet (an empty one is accepted)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise LioError("output folder already exists and is not empty; choose a new one", path=out_dir)


@contextmanager
def atomic_output_dir(out_dir: str | Path, *, replace_existing: bool = False) -> Iterator[Path]:
    """Yield a hidden partial folder next to ``out_dir``; rename it to ``out_dir`` on success.

    ``replace_existing``: an existing ``out_dir`` is deleted at the rename (the caller decided it
    may be: the demo replaces its own earlier output); otherwise it must be new or empty.
    """
    out_dir = Path(out_dir)
    if not replace_existing:
        check_new_output_dir(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    try:
        yield work
        if out_dir.exists():
            shutil.rmtree(out_dir) if replace_existing else out_dir.rmdir()
        os.replace(work, out_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
