"""``lio evaluate``: every sequence of a split through the estimators, length-normalised.

Per sequence (in parallel worker processes): run the methods (:func:`lio.pipeline.run_methods`),
write ``<out>/<sequence>/<method>.tum`` and score ATE / RTE / ALE. Over the split:
``summary.json`` (``m_bar = sum_i m_i / sum_j L_j`` per method, plain ratios), ``summary.md`` (the
paper's table layout, x100, plus per-sequence rows) and the CDFs of the per-point ATE and
per-window RTE errors per method (the paper's Fig. 4 a-b) as ``cdf_ate.png`` / ``cdf_rte.png``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lio.errors import LioError
from lio.outputs import atomic_output_dir, atomic_write_json, atomic_write_text, check_new_output_dir
from lio.plots import cdf_plot
from lio.results import NormalisedErrors

_NET_CACHE: dict[str, Any] = {}


def _one_thread_per_worker() -> None:
    """Worker initialiser: one OpenMP / BLAS / torch thread (the worker processes are the parallelism)."""
    import os

    from threadpoolctl import threadpool_limits

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"  # for libraries loaded later (torch reads it at import)
    threadpool_limits(limits=1)


class WorkerPool:
    """``fn(job)`` over jobs, in this process (``workers == 1``) or in ``workers`` spawned processes with
    one thread each, kept for every :meth:`map` until the context ends (``lio evaluate``, ``lio tune``)."""

    def __init__(self, workers: int) -> None:
        self.workers = max(1, int(workers))
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> WorkerPool:
        if self.workers > 1:
            import multiprocessing as mp

            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=mp.get_context("spawn"), initializer=_one_thread_per_worker
            )
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def map(self, fn: Callable[[dict[str, Any]], Any], jobs: list[dict[str, Any]]) -> Iterator[Any]:
        """The results in completion order; the first error is raised (the jobs not started are dropped)."""
        if self._pool is None:
            for job in jobs:
                yield fn(job)
            return
        futures = [self._pool.submit(fn, job) for job in jobs]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()


def _evaluate_one(job: dict[str, Any]) -> dict[str, Any]:
    """Worker: one sequence -> metrics, per-sample errors, TUM files in ``job["out"]``."""
    from lio.data.sequence import read_sequence
    from lio.metrics import error_samples
    from lio.pipeline import load_filter_settings, load_velocity_net, run_methods, score_runs
    from lio.trajectory import write_tum

    if job["threads"]:
        import torch

        torch.set_num_threads(job["threads"])
    seq_file = Path(job["seq_file"])
    seq = read_sequence(seq_file)
    if seq.gt is None:
        raise LioError("has no ground truth to evaluate against", path=seq_file, field="gt")
    net = None
    if job["checkpoint"] is not None:
        net = _NET_CACHE.get(job["checkpoint"])
        if net is None:
            net = _NET_CACHE[job["checkpoint"]] = load_velocity_net(job["checkpoint"])
    settings = load_filter_settings(Path(job["config"]) if job["config"] else None, oracle=net is None)
    runs = run_methods(
        seq_file,
        seq,
        job["methods"],
        net=net,
        oracle_sigma_m_s=job["oracle"],
        settings=settings,
        init=job["init"],
        seed=job["seed"],
        log=lambda m: None,
    )
    seq_out = Path(job["out"]) / seq.name
    seq_out.mkdir(parents=True, exist_ok=True)
    errors = {}
    for name, run in runs.items():
        write_tum(seq_out / f"{name}.tum", run.trajectory)
        errors[name] = error_samples(run.trajectory.t_s, run.trajectory.p_w_m, seq.gt.t_s, seq.gt.p_w_m)
    return {"metrics": score_runs(seq, runs), "errors": errors}


def method_table(methods: dict[str, dict[str, float]], label_suffix: str = "") -> list[str]:
    """Markdown rows ``| method | ATE | RTE | ALE |`` of length-normalised errors x100 (``summary.json``'s
    ``methods``), in the order given."""
    lines = [f"| method | ATE{label_suffix} | RTE{label_suffix} | ALE{label_suffix} |", "|---|---|---|---|"]
    for m, v in methods.items():
        lines.append(f"| {m} | {100 * v['ate_norm']:.2f} | {100 * v['rte_norm']:.2f} | {100 * v['ale_norm']:.2f} |")
    return lines


def _table(summary: dict[str, Any], per_sequence: list[dict[str, Any]], methods: list[str]) -> str:
    lines = [
        f"Length-normalised errors over {summary['sequences']} sequences, {summary['total_length_m']:.1f} m "
        "(m per 100 m: x100)",
        "",
        *method_table({m: summary["methods"][m] for m in methods}),
    ]
    lines += [
        "",
        "Per sequence (metres):",
        "",
        "| sequence | length [m] | " + " | ".join(f"{m} ATE / RTE / ALE" for m in methods) + " |",
        "|---|---|" + "---|" * len(methods),
    ]
    for s in per_sequence:
        cells = [
            f"{s['methods'][m]['ate_m']:.2f} / {s['methods'][m]['rte_m']:.2f} / {s['methods'][m]['ale_m']:.2f}"
            for m in methods
        ]
        lines.append(f"| {s['sequence']} | {s['length_m']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


@dataclass
class EvaluationReport:
    """``lio evaluate``'s result: per method the length-normalised errors, per sequence ``metrics.json``."""

    split: str
    total_length_m: float
    methods: dict[str, NormalisedErrors]
    per_sequence: list[dict[str, Any]]  # each sequence's metrics.json (lio.pipeline.score_runs)

    @property
    def sequences(self) -> int:
        return len(self.per_sequence)

    def to_json(self) -> dict[str, Any]:
        """``summary.json``."""
        return {
            "sequences": self.sequences,
            "split": self.split,
            "total_length_m": self.total_length_m,
            "methods": {m: e.to_json() for m, e in self.methods.items()},
            "per_sequence": self.per_sequence,
        }


def summarise(split: str, per_sequence: list[dict[str, Any]], methods: list[str]) -> EvaluationReport:
    """Length-normalise the per-sequence errors of every method (:func:`lio.metrics.length_normalised`)."""
    from lio.metrics import length_normalised

    scores = {}
    for m in methods:
        rows = [
            {"length_m": s["length_m"], **{k: s["methods"][m][k] for k in ("ate_m", "rte_m", "ale_m")}}
            for s in per_sequence
        ]
        scores[m] = NormalisedErrors.from_dict(length_normalised(rows))
    return EvaluationReport(split, float(sum(s["length_m"] for s in per_sequence)), scores, per_sequence)


def evaluate(
    data_dir: str | Path,
    out: str | Path,
    *,
    split: str = "test",
    methods: list[str],
    checkpoint: str | Path | None = None,
    oracle_sigma_m_s: float | None = None,
    workers: int = 1,
    init: str = "gt",
    config: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
) -> EvaluationReport:
    """Evaluate every sequence of ``split``; writes ``out`` atomically (``summary.json`` is the report's
    ``to_json()``)."""
    from tqdm import tqdm

    from lio.data.splits import split_files

    data_dir, out = Path(data_dir), Path(out)
    files = split_files(data_dir, split)
    check_new_output_dir(out)
    # fail on bad arguments, a bad checkpoint or a sequence that cannot be scored before spawning workers
    from lio.data.sequence import read_header
    from lio.pipeline import check_imu_rate, check_run_args, load_filter_settings, load_velocity_net

    check_run_args(list(methods), oracle=checkpoint is None, init=init)
    load_filter_settings(None if config is None else Path(config), oracle=checkpoint is None)
    net = load_velocity_net(checkpoint) if checkpoint is not None else None
    for f in files:
        head = read_header(f)
        if not head["has_gt"]:
            raise LioError("has no ground truth to evaluate against", path=f, field="gt")
        if net is not None:
            check_imu_rate(net, head["imu_rate_hz"], f)
    workers = max(1, min(int(workers), len(files)))
    with atomic_output_dir(out) as work:
        jobs = [
            {
                "seq_file": str(f),
                "checkpoint": None if checkpoint is None else str(checkpoint),
                "oracle": oracle_sigma_m_s,
                "methods": list(methods),
                "init": init,
                "seed": seed + i,
                "config": None if config is None else str(config),
                "out": str(work / "sequences"),
                "threads": 1 if workers > 1 else 0,
            }
            for i, f in enumerate(files)
        ]
        results: list[dict[str, Any]] = []
        # the context closes the bar on an error too, so that the error message starts its own line
        with (
            tqdm(total=len(jobs), desc=f"evaluate {split}", unit="seq", disable=not progress) as bar,
            WorkerPool(workers) as pool,
        ):
            for result in pool.map(_evaluate_one, jobs):
                results.append(result)
                bar.update()
        results.sort(key=lambda r: r["metrics"]["sequence"])
        report = summarise(split, [r["metrics"] for r in results], list(methods))
        summary = report.to_json()
        atomic_write_json(work / "summary.json", summary)
        atomic_write_text(work / "summary.md", _table(summary, report.per_sequence, list(methods)))
        for what, key in (("ATE", "ate"), ("RTE", "rte")):
            cdf_plot(work / f"cdf_{key}.png", {m: [r["errors"][m][key] for r in results] for m in methods}, what)
    return report
