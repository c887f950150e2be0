"""Output files and folders that appear whole or not at all.

A file is written to a hidden temporary sibling ``.lio-<random>.tmp<suffix>`` and ``os.replace``-d onto its
name when complete (:func:`atomic_path`, :func:`atomic_write`); on any error the temporary file is removed and
an earlier file of that name is left as it was. The temporary name is short and not derived from the user's
(any name the file system takes can be written), and an error while writing it is one :class:`WriteError`
that names the user's file, never the temporary one.

Every command that writes a folder (``convert``, ``simulate``, ``filter``, ``evaluate``, ``demo``)
fills a hidden sibling ``.lio-<key>.partial-<pid>-<random>`` (``<key>``: a digest of the folder's name) and
renames it to the target only when all succeeded; on any error or interrupt (the CLI turns SIGTERM into one)
the partial folder is removed, and errors name the files by the paths they would have had in the target.
The writer holds an exclusive ``flock`` on the partial folder while it works: a partial folder whose
lock is free and whose pid is dead was left by a killed run and is removed by the next run writing
into that parent; one whose lock is held means another run is writing that output now (refused).
An output folder that is a symbolic link is refused before any work (the rename would replace the link).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from lio.errors import LioError

#: The longest file name, in bytes, of the usual file systems (ext4, xfs, btrfs, tmpfs, APFS: NAME_MAX).
NAME_MAX_BYTES = 255
#: A temporary file keeps its target's suffix (writers pick the format by it) when it is at most this long.
_MAX_TMP_SUFFIX = 16


def fits_file_name(name: str) -> bool:
    """Whether ``name`` is short enough for one file or folder name (at most :data:`NAME_MAX_BYTES` bytes)."""
    return len(os.fsencode(name)) <= NAME_MAX_BYTES


def _check_name_length(path: Path) -> None:
    if not fits_file_name(path.name):
        raise LioError(
            f"the name is {len(os.fsencode(path.name))} bytes long; file systems take at most {NAME_MAX_BYTES}",
            path=path,
        )


class WriteError(LioError):
    """An output could not be written (no space left, a file-size limit, a read-only or failing disk):
    ``path`` is the user's file, ``reason`` the system's words."""

    def __init__(self, path: str | Path, reason: str, errno_: int | None = None) -> None:
        self.reason, self.errno = reason, errno_
        super().__init__(f"cannot write: {reason}", path=path)

    def __reduce__(self) -> tuple[Any, ...]:  # a worker process's error reaches the parent whole
        return WriteError, (self.path, self.reason, self.errno)


def write_error(exc: OSError, path: str | Path) -> WriteError:
    """The operating system's refusal ``exc`` to write ``path`` (its temporary) as a :class:`WriteError`."""
    reason = exc.strerror or (os.strerror(exc.errno) if exc.errno else str(exc) or exc.__class__.__name__)
    return WriteError(path, reason, exc.errno)


#: The errors of a write that name no file (``write(2)``, ``close(2)``) and still mean the output failed.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EIO}


def _renamed(exc: LioError, old: Path, new: Path) -> None:
    """Make every mention of ``old`` (a temporary file or partial folder) in ``exc`` one of ``new``."""
    for o in {str(old), str(old.absolute())}:
        exc.args = tuple(a.replace(o, str(new)) if isinstance(a, str) else a for a in exc.args)
        if exc.path is not None:
            exc.path = exc.path.replace(o, str(new))


def _discard(tmp: Path) -> None:
    try:
        tmp.unlink(missing_ok=True)
    except OSError:
        pass


def temporary_sibling(path: Path) -> Path:
    """A new hidden name next to ``path`` for writing it: ``.lio-<8 hex>.tmp<suffix>`` (bounded length)."""
    suffix = path.suffix if len(path.suffix) <= _MAX_TMP_SUFFIX else ""
    return path.with_name(f".lio-{secrets.token_hex(4)}.tmp{suffix}")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix, for writers that pick the format by it);
    rename it onto ``path`` when the block ends normally, remove it otherwise. The parent is created.
    An :class:`OSError` about the temporary file (or naming none, as a failed ``write`` does) becomes a
    :class:`WriteError` naming ``path``; a :class:`LioError` naming the temporary file names ``path``."""
    path = Path(path)
    _check_name_length(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_sibling(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except LioError as exc:
        _discard(tmp)
        _renamed(exc, tmp, path)
        raise
    except OSError as exc:
        _discard(tmp)
        named = {str(f) for f in (exc.filename, exc.filename2) if f is not None}
        if not named or named & {str(tmp), str(tmp.absolute()), str(path)}:
            raise write_error(exc, path) from None
        raise
    except BaseException:
        _discard(tmp)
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


def atomic_write_bytes(path: str | Path, data: bytes | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON (with a final newline) to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


#: ``.lio-<key>.partial-<pid>-<random>``: the partial folder of a run writing a folder whose name has the
#: digest ``<key>`` (:func:`_partial_key`); earlier versions named it ``.<name>.partial-<pid>-<random>``.
_PARTIAL = re.compile(r"^\.lio-(?P<key>[0-9a-f]{8})\.partial-(?P<pid>\d+)-[0-9a-f]+$")
_OLD_PARTIAL = re.compile(r"^\.(?P<name>.+)\.partial-(?P<pid>\d+)-[0-9a-f]+$")


def _partial_key(name: str) -> str:
    """The partial folder's stand-in for the target's name: 8 hex digits of its SHA-256 (bounded length)."""
    return hashlib.sha256(os.fsencode(name)).hexdigest()[:8]


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock(folder: Path) -> tuple[int | None, bool]:
    """Try an exclusive non-blocking ``flock`` on ``folder``: ``(fd holding it or None, whether another
    process holds it)``; ``(None, False)`` where the file system has no locks."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return None, False
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return None, False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        return None, exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES)
    return fd, False


@contextmanager
def exclusive_folder(folder: Path, what: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on the existing ``folder`` for the block: a second process that asks
    for it while it is held gets :class:`LioError` ("another <what> is writing this folder")."""
    fd, held = _lock(folder)
    if held:
        raise LioError(f"another {what} is writing this folder now; wait for it or choose another --out", path=folder)
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)


def _in_use(folder: Path, pid: int) -> bool:
    """Whether the run that made the partial ``folder`` is writing it: it holds the folder's lock (where
    the file system has no locks: its pid lives)."""
    fd, held = _lock(folder)
    if fd is not None:
        os.close(fd)
        return False
    return held or _pid_alive(pid)


def _partials(parent: Path) -> Iterator[tuple[Path, str, int]]:
    """``(folder, key of the target's name, pid)`` of the partial folders in ``parent``."""
    try:
        entries = list(parent.iterdir())
    except OSError:
        return
    for p in entries:
        m = _PARTIAL.match(p.name)
        key = None if m is None else m["key"]
        if m is None and (m := _OLD_PARTIAL.match(p.name)) is not None:
            key = _partial_key(m["name"])
        if m is not None and key is not None and p.is_dir() and not p.is_symlink():
            yield p, key, int(m["pid"])


def remove_stale_partials(parent: str | Path) -> list[Path]:
    """Remove the partial folders in ``parent`` left by killed runs (pid dead, lock free); returns them."""
    removed = []
    for p, _, pid in _partials(Path(parent)):
        if not _pid_alive(pid) and not _in_use(p, pid):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _check_not_busy(out_dir: Path) -> None:
    """:class:`LioError` if another run is writing ``out_dir`` now (it holds its partial folder's lock)."""
    key = _partial_key(out_dir.name)
    for p, k, pid in _partials(out_dir.parent):
        if k == key and _in_use(p, pid):
            raise LioError(
                f"another lio process (pid {pid}) is writing this folder now; choose another one", path=out_dir
            )


def _check_parent(out_dir: Path) -> None:
    """The nearest existing ancestor of ``out_dir`` must be a folder we may write into."""
    for anc in out_dir.absolute().parents:
        if anc.exists() or anc.is_symlink():
            if not anc.is_dir():
                raise LioError(f"cannot create the output folder: {anc} is a file, not a folder", path=out_dir)
            if not os.access(anc, os.W_OK | os.X_OK):
                raise LioError(f"cannot create the output folder: no permission to write into {anc}", path=out_dir)
            return


def _check_not_a_link(out_dir: Path) -> None:
    """An output folder that is a symbolic link (to a folder, or dangling) is refused: the finished output is
    renamed onto the name, which would replace the link instead of filling the folder it points to."""
    if out_dir.is_symlink():
        raise LioError(
            f"is a symbolic link (to {os.readlink(out_dir)}); give the folder's own path or a new name",
            path=out_dir,
        )


def check_new_output_dir(out_dir: str | Path) -> None:
    """An output folder must not exist yet (an empty one is accepted), must not be a symbolic link, must have a
    name the file system takes, must be creatable, and no other run may be writing it."""
    out_dir = Path(out_dir)
    _check_name_length(out_dir)
    _check_not_a_link(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise LioError("output folder already exists and is not empty; choose a new one", path=out_dir)
    _check_parent(out_dir)
    _check_not_busy(out_dir)


def _make_partial(out_dir: Path) -> tuple[Path, int | None]:
    """Create and lock the partial folder of ``out_dir`` (stale ones of killed runs removed first)."""
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(out_dir.parent)
        work = out_dir.with_name(f".lio-{_partial_key(out_dir.name)}.partial-{os.getpid()}-{secrets.token_hex(4)}")
        work.mkdir()  # follows the umask, so the renamed result does too
    except OSError as exc:  # the reason alone: the error names the hidden partial folder
        raise LioError(f"cannot create the output folder ({write_error(exc, out_dir).reason})", path=out_dir) from None
    return work, _lock(work)[0]


def _in_partial(exc: OSError, work: Path, out_dir: Path) -> Path | None:
    """The path in ``out_dir`` of the file under the partial folder ``work`` that ``exc`` is about; ``out_dir``
    for a write error naming no file; ``None`` for an error about another file (an input)."""
    named = [str(f) for f in (exc.filename, exc.filename2) if f is not None]
    if not named:
        return out_dir if exc.errno in _WRITE_ERRNOS else None
    for f in named:
        for base in (str(work), str(work.absolute())):
            if f == base or f.startswith(base + os.sep):
                return Path(str(out_dir) + f[len(base) :])
    return None


def _move_into_place(work: Path, out_dir: Path, replace_existing: bool) -> None:
    """Rename the finished partial folder ``work`` onto ``out_dir``."""
    appeared = "appeared while this run was writing it (another run?); this run's output is discarded"
    if out_dir.exists() or out_dir.is_symlink():
        if replace_existing:
            shutil.rmtree(out_dir)
        elif out_dir.is_dir() and not out_dir.is_symlink() and not any(out_dir.iterdir()):
            out_dir.rmdir()
        else:
            raise LioError(appeared, path=out_dir)
    try:
        os.replace(work, out_dir)
    except OSError as exc:
        if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
            raise LioError(appeared, path=out_dir) from None
        raise LioError(f"could not move the finished output into place ({exc.strerror})", path=out_dir) from None


@contextmanager
def atomic_output_dir(out_dir: str | Path, *, replace_existing: bool = False) -> Iterator[Path]:
    """Yield a hidden, locked partial folder next to ``out_dir``; rename it to ``out_dir`` on success.

    ``replace_existing``: an existing ``out_dir`` is deleted at the rename (the caller decided it
    may be: the demo replaces its own earlier output); otherwise it must be new or empty.
    """
    out_dir = Path(out_dir)
    if not replace_existing:
        check_new_output_dir(out_dir)
    else:
        _check_not_a_link(out_dir)
        _check_parent(out_dir)
        _check_not_busy(out_dir)
    work, fd = _make_partial(out_dir)
    try:
        yield work
        _move_into_place(work, out_dir, replace_existing)
    except BaseException as exc:
        shutil.rmtree(work, ignore_errors=True)
        if isinstance(exc, LioError):
            _renamed(exc, work, out_dir)
        if isinstance(exc, OSError) and (where := _in_partial(exc, work, out_dir)) is not None:
            raise write_error(exc, where) from None
        raise
    finally:
        if fd is not None:
            os.close(fd)


def check_free_space(folder: str | Path, nbytes: float, what: str, *, path: str | Path | None = None) -> None:
    """:class:`LioError` (naming ``path``, default ``folder``) if the file system of ``folder`` has less than
    ``nbytes`` free for ``what``."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if free < nbytes:
        raise LioError(
            f"not enough free space for {what}: about {nbytes / 1e6:.0f} MB needed, {free / 1e6:.0f} MB free",
            path=folder if path is None else path,
        )


def os_error_text(exc: OSError) -> str:
    """``path: reason`` of an operating-system error (no space, no permission, not a folder ...)."""
    reason = exc.strerror or (os.strerror(exc.errno) if exc.errno else str(exc))
    where = ": ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
    return f"{where}: {reason}" if where else reason
