"""Output files and folders that appear whole or not at all.

A file is written to a hidden temporary sibling ``.<name>.<pid>.<random>.tmp<suffix>`` and
``os.replace``-d onto its name when complete (:func:`atomic_path`, :func:`atomic_write`); on any
error the temporary file is removed and an earlier file of that name is left as it was.

Every command that writes a folder (``convert``, ``simulate``, ``filter``, ``evaluate``, ``demo``)
fills a hidden sibling ``.<name>.partial-XXXX`` and renames it to the target only when all
succeeded; on any error or interrupt the partial folder is removed.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from lio.errors import LioError


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix, for writers that pick the format by it);
    rename it onto ``path`` when the block ends normally, remove it otherwise. The parent is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_write(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """``open(path, mode)`` that writes through :func:`atomic_path`: the file appears only when complete."""
    with atomic_path(path) as tmp, open(tmp, mode) as fh:
        yield fh


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_write(path) as fh:
        fh.write(text)
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON (with a final newline) to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def _umask() -> int:
    """The process umask (read by setting it, then restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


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
        work.chmod(0o777 & ~_umask())  # mkdtemp makes it 0700: the result follows the umask like any folder
        os.replace(work, out_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
