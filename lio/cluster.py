"""Independent jobs on several machines: a Dask distributed scheduler in place of the local worker pool.

``--scheduler ADDRESS`` (``lio evaluate``, ``lio tune``, ``lio crossval``, ``lio benchmark``) sends each job that
the local pool would run (one sequence of an evaluation or a tuning trial, one fold's training) to the Dask
scheduler at ``ADDRESS`` (``tcp://host:8786``; start one with ``dask scheduler`` and ``dask worker ADDRESS
--nthreads 1`` on each machine). Every worker needs lio installed and the same paths (data, output folder:
a shared file system); the results are those of the local pool, job for job.

:func:`scheduler` sets the address for the commands run inside it; :class:`DaskPool` is the pool that
``lio.evaluation.WorkerPool`` and ``lio.crossval.train_folds`` hand their jobs to while one is set.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

from lio.errors import LioError

_ADDRESS: list[str] = []  # the scheduler of the innermost `scheduler(...)` block


@contextlib.contextmanager
def scheduler(address: str | None) -> Iterator[None]:
    """Inside the block, jobs go to the Dask scheduler at ``address`` (``None``: the local pool, as outside)."""
    if address is None:
        yield
        return
    if not isinstance(address, str) or "://" not in address and ":" not in address:
        raise LioError(f"a scheduler address is host:port or tcp://host:port, got {address!r}", field="--scheduler")
    _ADDRESS.append(address)
    try:
        yield
    finally:
        _ADDRESS.pop()


def current_scheduler() -> str | None:
    """The address set by the innermost :func:`scheduler` block, or ``None``."""
    return _ADDRESS[-1] if _ADDRESS else None


class DaskPool:
    """``fn(job)`` over jobs as tasks on the scheduler at ``address``, results in completion order; the first
    error is raised and the other tasks are cancelled (the same contract as ``lio.evaluation.WorkerPool``)."""

    def __init__(self, address: str, connect_timeout_s: float = 20.0) -> None:
        self.address = address
        self.connect_timeout_s = float(connect_timeout_s)
        self._client: Any = None

    def __enter__(self) -> DaskPool:
        try:
            from distributed import Client
        except ImportError:
            raise LioError("needs the distributed package (pip install 'lio[dask]')", field="--scheduler") from None
        try:
            self._client = Client(self.address, timeout=self.connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            raise LioError(f"cannot reach the Dask scheduler at {self.address} ({exc})", field="--scheduler") from None
        return self

    def __exit__(self, *exc: object) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()

    def map(self, fn: Callable[[Any], Any], jobs: list[Any]) -> Iterator[Any]:
        from distributed import as_completed

        if self._client is None:
            raise LioError("the Dask pool is used outside its with block", field="--scheduler")
        futures = self._client.map(fn, jobs, pure=False)
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            self._client.cancel(futures)
