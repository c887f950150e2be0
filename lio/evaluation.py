"""``lio evaluate``: every sequence of a split through the estimators, length-normalised.

Per sequence (in parallel worker processes): run the methods (:func:`lio.pipeline.run_methods`),
write ``<out>/<sequence>/<method>.tum`` and score ATE / RTE / ALE unaligned (the paper's protocol)
and the ATE after a yaw + translation alignment (``ate_posyaw_m``, :mod:`lio.metrics`, as ov_eval's
``posyaw``), and the short-horizon RTE over 5 s (``rte_5s_m``). Over the split: ``summary.json``
(``m_bar = sum_i m_i / sum_j L_j`` per method, plain ratios; the posyaw ATE's in ``ate_posyaw_norm``
and the 5 s RTE's in ``rte_5s_norm``, beside ``methods``), ``summary.md`` (the paper's table layout,
x100, with ``RTE 5 s`` and ``ATE posyaw`` columns, plus per-sequence rows in metres) and the CDFs
of the per-point ATE and per-window RTE errors per method (the paper's Fig. 4 a-b) as
``cdf_ate.png`` / ``cdf_rte.png``.
Every row names the orientation source of its network windows (``orientation``: ``gt`` / ``device``
for the network-only estimators, ``filter`` for the EKF and the smoother; the sanity baselines, which
cut no windows, their own: ``gt`` for ``motionless``, ``imu`` for ``imu_only``). With a network,
``summary.json`` holds the calibration diagnostics of its window predictions over the split
(``network_calibration``: NLL, 1/2/3-sigma fractions; :mod:`lio.calibration`) and, per EKF run and
pooled, its NIS and NEES (``consistency``).

``lio calibrate`` (:func:`calibrate`) fits the network's calibration on a split.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lio.errors import LioError
from lio.outputs import atomic_output_dir, atomic_write_json, atomic_write_text, check_new_output_dir
from lio.plots import cdf_plot
from lio.results import NormalisedErrors

_NET_CACHE: dict[tuple[str, str], Any] = {}


def worker_net(checkpoint: str | None, threads: int | None = None, runtime: str = "torch") -> Any:
    """The worker process's network for ``checkpoint`` (``None``: the oracle) on ``runtime``, loaded once: a
    worker serves many sequences (``lio evaluate``) and many trials (``lio tune``)."""
    if checkpoint is None:
        return None
    from lio.inference import load_velocity_net

    if (checkpoint, runtime) not in _NET_CACHE:
        _NET_CACHE[checkpoint, runtime] = load_velocity_net(checkpoint, threads=threads, runtime=runtime)
    return _NET_CACHE[checkpoint, runtime]


def run_job_methods(job: dict[str, Any], seq: Any, methods: list[str], net: Any, settings: Any) -> dict[str, Any]:
    """``methods`` on the sequence ``seq`` of a worker's ``job`` (its ``seq_file``, ``oracle``, ``init`` and
    ``seed``) with ``net`` and ``settings``, without progress lines (:func:`lio.pipeline.run_methods`)."""
    from lio.pipeline import run_methods

    return run_methods(
        Path(job["seq_file"]),
        seq,
        methods,
        net=net,
        oracle_sigma_m_s=job["oracle"],
        settings=settings,
        init=job["init"],
        seed=job["seed"],
        log=lambda m: None,
    )


def _worker_init(parent_pid: int) -> None:
    """Worker initialiser: one OpenMP / BLAS / torch thread (the worker processes are the parallelism);
    Ctrl-C is the parent's to handle (it kills the workers); exit when the parent is gone."""
    import os
    import signal
    import threading
    import time

    from threadpoolctl import threadpool_limits

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked by the parent at the spawn

    def watch_parent() -> None:  # a killed parent (SIGKILL) leaves no one to stop this process
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch_parent, name="lio-watch-parent", daemon=True).start()
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"  # for libraries loaded later (torch reads it at import)
    threadpool_limits(limits=1)


@contextmanager
def _sigint_blocked() -> Iterator[None]:
    """SIGINT held back in this thread while it spawns workers (they inherit the mask, so a Ctrl-C during
    their start-up cannot kill them before :func:`_worker_init` ignores it); delivered afterwards."""
    import signal

    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover - not POSIX
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class WorkerPool:
    """``fn(job)`` over jobs, in this process (``workers == 1``) or in ``workers`` spawned processes with
    one thread each, kept for every :meth:`map` until the context ends (``lio evaluate``, ``lio tune``).

    An error or an interrupt (Ctrl-C, or SIGTERM turned into one) in :meth:`map` or in the context kills
    the workers at once (SIGKILL: they hold nothing to clean up) and drops the queued jobs; workers
    ignore Ctrl-C and exit by themselves when the parent process dies. Inside ``lio.cluster.scheduler(ADDRESS)``
    the jobs go to that Dask scheduler instead (:class:`lio.cluster.DaskPool`).
    """

    def __init__(self, workers: int) -> None:
        from lio.cluster import DaskPool, current_scheduler

        self.workers = max(1, int(workers))
        self._pool: ProcessPoolExecutor | None = None
        address = current_scheduler()
        self._dask = None if address is None else DaskPool(address)

    def __enter__(self) -> WorkerPool:
        if self._dask is not None:
            self._dask.__enter__()
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if self._dask is not None:
            self._dask.__exit__(exc_type, *exc)
        self._close(kill=exc_type is not None)

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            import multiprocessing as mp
            import os

            self._pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=mp.get_context("spawn"),
                initializer=_worker_init,
                initargs=(os.getpid(),),
            )
        return self._pool

    def _close(self, *, kill: bool) -> None:
        """Shut the workers down: after their running jobs, or (``kill``) at once."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if kill:  # the executor has no public way to kill its workers (before Python 3.14)
            procs = list((getattr(pool, "_processes", None) or {}).values())
            for proc in procs:
                proc.kill()
            for proc in procs:
                proc.join(timeout=10)
        pool.shutdown(wait=True, cancel_futures=True)

    def map(self, fn: Callable[[dict[str, Any]], Any], jobs: list[dict[str, Any]]) -> Iterator[Any]:
        """The results in completion order; the first error is raised (the other jobs are dropped)."""
        if self._dask is not None:
            yield from self._dask.map(fn, jobs)
            return
        if self.workers == 1:
            for job in jobs:
                yield fn(job)
            return
        from concurrent.futures.process import BrokenProcessPool

        futures = []
        try:
            pool = self._executor()
            with _sigint_blocked():
                futures = [pool.submit(fn, job) for job in jobs]
            for fut in as_completed(futures):
                yield fut.result()
        except BrokenProcessPool:
            self._close(kill=True)
            raise LioError("a worker process died (out of memory? try fewer --workers)") from None
        except BaseException:
            self._close(kill=True)
            raise
        finally:
            for fut in futures:
                fut.cancel()


def _evaluate_one(job: dict[str, Any]) -> dict[str, Any]:
    """Worker: one sequence -> metrics, per-sample errors, TUM files in ``job["out"]``."""
    from lio.data.sequence import read_sequence
    from lio.metrics import MetricOptions, error_samples, score_trajectory
    from lio.pipeline import score_runs
    from lio.settings import load_filter_settings
    from lio.trajectory import write_tum

    if job["threads"]:
        import torch

        torch.set_num_threads(job["threads"])
    seq_file = Path(job["seq_file"])
    seq = read_sequence(seq_file)
    if seq.gt is None:
        raise LioError("has no ground truth to evaluate against", path=seq_file, field="gt")
    net = worker_net(job["checkpoint"], runtime=job.get("runtime", "torch"))
    settings = load_filter_settings(Path(job["config"]) if job["config"] else None, oracle=net is None)
    runs = run_job_methods(job, seq, job["methods"], net, settings)
    seq_out = Path(job["out"]) / seq.name
    seq_out.mkdir(parents=True, exist_ok=True)
    errors = {}
    for name, run in runs.items():
        write_tum(seq_out / f"{name}.tum", run.trajectory)
        errors[name] = error_samples(run.trajectory.t_s, run.trajectory.p_w_m, seq.gt.t_s, seq.gt.p_w_m)
    metrics = score_runs(seq, runs)
    posyaw = MetricOptions(align="posyaw")
    for name, run in runs.items():
        m = score_trajectory(run.trajectory.t_s, run.trajectory.p_w_m, seq.gt.t_s, seq.gt.p_w_m, posyaw)
        metrics["methods"][name]["ate_posyaw_m"] = m["ate_m"]
    consistency = {n: ekf_consistency(r.diagnostics, seq) for n, r in runs.items() if hasattr(r.diagnostics, "updates")}
    if consistency:
        metrics["consistency"] = consistency
    out: dict[str, Any] = {"metrics": metrics, "errors": errors}
    if net is not None:
        out["net_errors"] = _network_errors(seq_file, seq, net, settings, runs)
    return out


def _network_errors(seq_file: Path, seq: Any, net: Any, settings: Any, runs: dict[str, Any]) -> tuple:
    """The network-frame errors and covariances of the network's windows (as the estimators used them)."""
    from lio.network_only import NetworkOnlyResult, network_only

    r = runs["network"].diagnostics if "network" in runs else None
    if not isinstance(r, NetworkOnlyResult):
        src = settings.network_orientation_source
        r = network_only(seq_file, seq, net.calibrated(settings.network_calibration), orientation_source=src)
    return r.errors_n()


def ekf_consistency(r: Any, seq: Any) -> dict[str, Any]:
    """An EKF run's (``filter.ekf.EkfResult``) mean NIS of accepted updates with its 95 % band, and the mean
    NEES of position (3 dof; the estimate shifted to the ground truth at its first time, as the metrics do)
    and of yaw (1 dof) against the ground truth."""
    from lio.calibration import nees_mean, nis_summary
    from lio.geometry import interpolate_positions, interpolate_rotations, yaw_rad

    out = nis_summary(r.updates.nis, r.updates.accepted)
    gt = seq.gt
    inside = (r.t_s >= gt.t_s[0]) & (r.t_s <= gt.t_s[-1])
    t = r.t_s[inside]
    if len(t) == 0:
        return {**out, "nees_pos_mean": None, "nees_yaw_mean": None, "nees_samples": 0}
    p_gt = interpolate_positions(t, gt.t_s, gt.p_w_m)
    e_p = r.p_w_m[inside] - r.p_w_m[inside][0] - (p_gt - p_gt[0])
    yaw_gt = yaw_rad(interpolate_rotations(t, gt.t_s, gt.q_wb_xyzw).as_matrix())
    e_yaw = np.angle(np.exp(1j * (yaw_rad(r.R_wb[inside]) - yaw_gt)))
    var_yaw = r.sigma_yaw_rad[inside] ** 2
    out["nees_pos_mean"] = _finite_or_none(nees_mean(e_p, r.cov_p_m2[inside]))
    out["nees_yaw_mean"] = _finite_or_none(nees_mean(e_yaw[:, None], var_yaw[:, None, None]))
    out["nees_samples"] = int(len(t))
    return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def pooled_consistency(per_sequence: list[dict[str, Any]]) -> dict[str, Any]:
    """Per EKF method over the split: the mean NIS of all accepted updates with the 95 % band for their count,
    and the sample-weighted mean NEES."""
    from lio.calibration import nis_pooled

    out: dict[str, Any] = {}
    for n in dict.fromkeys(n for s in per_sequence for n in s.get("consistency", {})):
        rows = [s["consistency"][n] for s in per_sequence if n in s.get("consistency", {})]
        nis_sum = sum(r["nis_mean"] * r["nis_count"] for r in rows if r["nis_count"])
        out[n] = nis_pooled(nis_sum, sum(r["nis_count"] for r in rows))
        for key in ("nees_pos_mean", "nees_yaw_mean"):
            w = [(r[key], r["nees_samples"]) for r in rows if r.get(key) is not None]
            n_w = sum(k for _, k in w)
            out[n][key] = float(sum(v * k for v, k in w) / n_w) if n_w else None
    return out


def method_table(methods: dict[str, dict[str, Any]], orientation: dict[str, str], label_suffix: str = "") -> list[str]:
    """Markdown rows ``| method | orientation | ATE | RTE | ALE |`` of length-normalised errors x100
    (``summary.json``'s ``methods``), in the order given, with ``RTE 5 s`` after ``RTE`` when every method has
    ``rte_5s_norm`` and ``ATE posyaw`` last when every method has ``ate_posyaw_norm``; ``orientation`` names
    each method's orientation source (:func:`lio.estimators.orientation_of`)."""
    short = bool(methods) and all("rte_5s_norm" in v for v in methods.values())
    posyaw = bool(methods) and all("ate_posyaw_norm" in v for v in methods.values())
    sfx = label_suffix
    head = f"| method | orientation | ATE{sfx} | RTE{sfx} |" + (f" RTE 5 s{sfx} |" if short else "") + f" ALE{sfx} |"
    lines = [head + (f" ATE posyaw{sfx} |" if posyaw else ""), "|---|---|---|---|---|" + "---|" * (short + posyaw)]
    for m, v in methods.items():
        lines.append(
            f"| {m} | {orientation[m]} | {100 * v['ate_norm']:.2f} | {100 * v['rte_norm']:.2f} | "
            + (f"{100 * v['rte_5s_norm']:.2f} | " if short else "")
            + f"{100 * v['ale_norm']:.2f} |"
            + (f" {100 * v['ate_posyaw_norm']:.2f} |" if posyaw else "")
        )
    failed: dict[str, list[str]] = {m: list(v["failed"]) for m, v in methods.items() if v.get("failed")}
    if failed:
        lines += [
            "",
            "failed runs, not in the averages: " + "; ".join(f"{m}: {', '.join(f)}" for m, f in failed.items()),
        ]
    return lines


def calibration_table(diag: dict[str, Any]) -> list[str]:
    """Markdown rows of a :meth:`lio.calibration.CalibrationDiagnostics.to_json`: NLL and the % of errors
    inside 1/2/3 sigma per axis and in 3-D (chi-square(3) quantiles), with the Gaussian's expectation."""
    w = diag["within_1_2_3_sigma"]
    lines = [f"NLL per dimension {diag['nll']:.3f} over {diag['windows']} windows", ""]
    lines += ["| errors inside | 1 sigma | 2 sigma | 3 sigma |", "|---|---|---|---|"]
    for k in ("x", "y", "z", "3d", "expected"):
        lines.append(f"| {k} | " + " | ".join(f"{100 * f:.1f} %" for f in w[k]) + " |")
    return lines


def _consistency_lines(consistency: dict[str, Any]) -> list[str]:
    lines = ["| method | mean NIS (3 dof) | 95 % band | updates | mean NEES position (3) | mean NEES yaw (1) |"]
    lines.append("|---|---|---|---|---|---|")

    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    for m, c in consistency.items():
        band = "-" if c["nis_band95"] is None else f"{c['nis_band95'][0]:.2f} - {c['nis_band95'][1]:.2f}"
        lines.append(
            f"| {m} | {f(c['nis_mean'])} | {band} | {c['nis_count']} | {f(c['nees_pos_mean'])} | "
            f"{f(c['nees_yaw_mean'])} |"
        )
    return lines


def _interval_lines(summary: dict[str, Any], per_sequence: list[dict[str, Any]], methods: list[str]) -> list[str]:
    """The ATE x100 95 % bootstrap intervals over the sequences and, with ``network`` evaluated, every
    sequence's ATE of each other estimate over the network's (the fused / network ratio)."""
    ci = summary.get("ate_norm_ci95") or {}
    lines = []
    if ci:
        cells = ", ".join(f"{m} [{100 * ci[m][0]:.2f}, {100 * ci[m][1]:.2f}]" for m in methods if m in ci)
        lines += ["", f"ATE x100, 95 % bootstrap interval over the {summary['sequences']} sequences: {cells}"]
    from lio.estimators import compared_with_network

    others = compared_with_network(methods)
    if "network" in methods and others and per_sequence:
        lines += ["", "ATE over the network's, per sequence:", ""]
        head = "| sequence | " + " | ".join(f"{m} / network" for m in others) + " |"
        lines += [head, "|---|" + "---:|" * len(others)]
        for s in per_sequence:
            net = s["methods"]["network"]["ate_m"]
            ratios = [s["methods"][m]["ate_m"] / net if net > 0 else float("nan") for m in others]
            lines.append(f"| {s['sequence']} | " + " | ".join(f"{r:.2f}" for r in ratios) + " |")
    return lines


def _table(summary: dict[str, Any], per_sequence: list[dict[str, Any]], methods: list[str]) -> str:
    extra = {k: summary.get(k, {}) for k in ("rte_5s_norm", "ate_posyaw_norm")}
    rows = {m: {**summary["methods"][m], **{k: v[m] for k, v in extra.items() if m in v}} for m in methods}
    lines = [
        f"Length-normalised errors over {summary['sequences']} sequences, {summary['total_length_m']:.1f} m "
        "(m per 100 m: x100)",
        "",
        *method_table(rows, summary["orientation"]),
    ]
    lines += _interval_lines(summary, per_sequence, methods)
    if summary.get("network_calibration"):
        cal = summary["network_calibration"]
        scale = ", ".join(f"{x:.3g}" for x in cal["applied"]["cov_scale"])
        floor = cal["applied"]["sigma_floor_m_s"]
        lines += ["", f"Network calibration on this split (windows with {cal['orientation']} orientation; applied: "]
        lines[-1] += f"cov_scale [{scale}], sigma_floor_m_s {floor:.3g}):"
        lines += ["", *calibration_table(cal)]
    if summary.get("consistency"):
        lines += ["", "Filter consistency (accepted updates; NEES against the ground truth):", ""]
        lines += _consistency_lines(summary["consistency"])
    short = all("rte_5s_m" in s["methods"][m] for s in per_sequence for m in methods)
    keys = ["ate_m", "rte_m"] + ["rte_5s_m"] * short + ["ale_m"]
    what = "ATE / RTE / RTE 5 s / ALE" if short else "ATE / RTE / ALE"
    if all("ate_posyaw_m" in s["methods"][m] for s in per_sequence for m in methods):
        keys.append("ate_posyaw_m")
        what += " / ATE posyaw"
    lines += [
        "",
        "Per sequence (metres):",
        "",
        "| sequence | length [m] | " + " | ".join(f"{m} {what}" for m in methods) + " |",
        "|---|---|" + "---|" * len(methods),
    ]
    for s in per_sequence:
        cells = [" / ".join(f"{s['methods'][m][k]:.2f}" for k in keys) for m in methods]
        lines.append(f"| {s['sequence']} | {s['length_m']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


@dataclass
class EvaluationReport:
    """``lio evaluate``'s result: per method the length-normalised errors, per sequence ``metrics.json``."""

    split: str
    total_length_m: float
    methods: dict[str, NormalisedErrors]
    per_sequence: list[dict[str, Any]]  # each sequence's metrics.json (lio.pipeline.score_runs) + consistency
    orientation: dict[str, str] = field(default_factory=dict)  # method -> gt / device / filter
    network_calibration: dict[str, Any] | None = None  # applied calibration + its diagnostics on the split
    consistency: dict[str, Any] = field(default_factory=dict)  # EKF method -> pooled NIS / NEES
    ate_posyaw_norm: dict[str, float] = field(default_factory=dict)  # method -> length-normalised posyaw ATE
    rte_5s_norm: dict[str, float] = field(default_factory=dict)  # method -> length-normalised 5 s RTE
    ate_norm_ci95: dict[str, list[float]] = field(default_factory=dict)  # method -> 95 % bootstrap interval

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
            "orientation": self.orientation,
            "network_calibration": self.network_calibration,
            "consistency": self.consistency,
            "ate_posyaw_norm": self.ate_posyaw_norm,
            "rte_5s_norm": self.rte_5s_norm,
            "ate_norm_ci95": self.ate_norm_ci95,
            "per_sequence": self.per_sequence,
        }


def summarise(
    split: str, per_sequence: list[dict[str, Any]], methods: list[str], orientation: dict[str, str] | None = None
) -> EvaluationReport:
    """Length-normalise the per-sequence errors of every method (:func:`lio.metrics.length_normalised`),
    ``ate_posyaw_m`` and ``rte_5s_m`` too where every row has them (into ``ate_posyaw_norm`` and
    ``rte_5s_norm``, beside ``methods``), and pool the EKF consistency (:func:`pooled_consistency`)."""
    from lio.metrics import bootstrap_interval, length_normalised
    from lio.status import RunStatus

    scores: dict[str, NormalisedErrors] = {}
    beside: dict[str, dict[str, float]] = {"ate_posyaw_norm": {}, "rte_5s_norm": {}}
    ci95: dict[str, list[float]] = {}
    for m in methods:
        usable = [s for s in per_sequence if RunStatus.from_text(str(s["methods"][m]["status"])).usable]
        failed = tuple(str(s["sequence"]) for s in per_sequence if s not in usable)
        keys: tuple[str, ...] = ("ate_m", "rte_m", "ale_m")
        keys += tuple(k for k in ("ate_posyaw_m", "rte_5s_m") if all(k in s["methods"][m] for s in per_sequence))
        rows = [{"length_m": s["length_m"], **{k: s["methods"][m][k] for k in keys}} for s in usable]
        norm = length_normalised(rows, keys) if rows else dict.fromkeys((k[:-2] + "_norm" for k in keys), math.nan)
        scores[m] = NormalisedErrors.from_dict({**norm, "failed": failed})
        for k, v in beside.items():
            if k in norm:
                v[m] = float(norm[k])
        if rows:
            ci95[m] = list(bootstrap_interval(rows, "ate_m"))
    total = float(sum(s["length_m"] for s in per_sequence))
    return EvaluationReport(
        split,
        total,
        scores,
        per_sequence,
        dict(orientation or {}),
        None,
        pooled_consistency(per_sequence),
        beside["ate_posyaw_norm"],
        beside["rte_5s_norm"],
        ci95,
    )


def _check_sequences(files: list[Path], net: Any) -> None:
    """Every file has ground truth, a name of its own and (with a network ``net``) its IMU rate."""
    from lio.data.sequence import read_header
    from lio.inference import check_imu_rate

    names: dict[str, Path] = {}
    for f in files:
        head = read_header(f)
        if head["name"] in names:
            raise LioError(
                f"two sequences named {head['name']!r} ({names[head['name']].name} and {f.name}): "
                "their outputs would overwrite each other",
                path=f,
                field="name",
            )
        names[head["name"]] = f
        if not head["has_gt"]:
            raise LioError("has no ground truth to evaluate against", path=f, field="gt")
        if net is not None:
            check_imu_rate(net, head["imu_rate_hz"], f)


def _run_jobs(jobs: list[dict[str, Any]], workers: int, desc: str, progress: bool) -> list[dict[str, Any]]:
    """:func:`_evaluate_one` of every job on ``workers`` processes, with a progress bar."""
    from tqdm import tqdm

    results: list[dict[str, Any]] = []
    # the context closes the bar on an error too, so that the error message starts its own line
    with (
        tqdm(total=len(jobs), desc=desc, unit="seq", disable=not progress) as bar,
        WorkerPool(workers) as pool,
    ):
        for result in pool.map(_evaluate_one, jobs):
            results.append(result)
            bar.update()
    return results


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
    runtime: str = "torch",
    folds: str | Path | None = None,
) -> EvaluationReport:
    """Evaluate every sequence of ``split`` with the network ``checkpoint`` (on ``runtime``: torch or onnx) or
    the oracle (:class:`lio.pipeline.SourceSpec`); writes ``out`` atomically (``summary.json`` is the report's
    ``to_json()``). With ``folds`` (``lio crossval``'s; ``checkpoint`` then its first fold's, for the checks)
    every non-test sequence with the network of the fold that held it out."""
    from lio.crossval import scored_files

    data_dir, out = Path(data_dir), Path(out)
    pairs = scored_files(data_dir, split, checkpoint, folds)
    files = [f for f, _ in pairs]
    split = split if folds is None else "out-of-fold"
    check_new_output_dir(out)
    # fail on bad arguments, a bad checkpoint or a sequence that cannot be scored before spawning workers
    from lio.estimators import orientation_of
    from lio.pipeline import SourceSpec, check_run_args
    from lio.settings import load_filter_settings

    source = SourceSpec(checkpoint, oracle_sigma_m_s, runtime)
    check_run_args(list(methods), oracle=source.is_oracle, init=init)
    settings = load_filter_settings(None if config is None else Path(config), oracle=source.is_oracle)
    net = source.load_net()
    _check_sequences(files, net)
    workers = max(1, min(int(workers), len(files)))
    with atomic_output_dir(out) as work:
        jobs = [
            {
                "seq_file": str(f),
                "checkpoint": None if c is None else str(c),
                "oracle": source.oracle_sigma_m_s,
                "methods": list(methods),
                "init": init,
                "seed": seed + i,
                "config": None if config is None else str(config),
                "out": str(work / "sequences"),
                "threads": 1 if workers > 1 else 0,
                "runtime": source.runtime,
            }
            for i, (f, c) in enumerate(pairs)
        ]
        results = _run_jobs(jobs, workers, f"evaluate {split}", progress)
        results.sort(key=lambda r: r["metrics"]["sequence"])
        orientation = {m: orientation_of(m, settings) for m in methods}
        report = summarise(split, [r["metrics"] for r in results], list(methods), orientation)
        if net is not None:
            report.network_calibration = _calibration_summary(results, settings)
        summary = report.to_json()
        atomic_write_json(work / "summary.json", summary)
        atomic_write_text(work / "summary.md", _table(summary, report.per_sequence, list(methods)))
        for what, key in (("ATE", "ate"), ("RTE", "rte")):
            cdf_plot(work / f"cdf_{key}.png", {m: [r["errors"][m][key] for r in results] for m in methods}, what)
    return report


def _calibration_summary(results: list[dict[str, Any]], settings: Any) -> dict[str, Any]:
    """``summary.json``'s ``network_calibration``: the applied calibration and the diagnostics of the
    network's windows (network frame, as the estimators used them) pooled over the split."""
    from lio.calibration import diagnose

    err = np.concatenate([r["net_errors"][0] for r in results])
    cov = np.concatenate([r["net_errors"][1] for r in results])
    cal = settings.network_calibration
    return {
        "orientation": str(settings.network_orientation_source),
        "applied": {"cov_scale": list(cal.cov_scale), "sigma_floor_m_s": cal.sigma_floor_m_s},
        **diagnose(err, cov).to_json(),
    }


# ------------------------------------------------------------------------------------------------
# lio calibrate


def calibrate(
    data_dir: str | Path,
    checkpoint: str | Path | None,
    *,
    split: str = "val",
    out: str | Path | None = None,
    progress: bool = True,
    folds: str | Path | None = None,
) -> Any:
    """``lio calibrate``: fit the network's covariance calibration (:func:`lio.calibration.fit_calibration`)
    and its errors' time correlation (:func:`lio.calibration.fit_error_correlation`) on the windows of
    ``split`` (the paper's protocol: ground-truth orientation, stride 10) and write them to ``out`` as the
    ``network_calibration:`` section and the ``ekf:`` Gauss-Markov error of a ``--config`` YAML; returns the fit.
    With ``folds`` (``lio crossval``'s): on every non-test sequence, each with its fold's network."""
    from dataclasses import replace

    from tqdm import tqdm

    from lio.calibration import fit_calibration, fit_error_correlation
    from lio.crossval import scored_files
    from lio.data.sequence import read_sequence
    from lio.inference import load_velocity_net
    from lio.network_only import network_only

    if (checkpoint is None) == (folds is None):
        raise LioError("give exactly one of --checkpoint CKPT or --folds CROSSVAL", field="--checkpoint")
    pairs = scored_files(data_dir, split, checkpoint, folds)
    nets = {c: load_velocity_net(c) for c in dict.fromkeys(c for _, c in pairs) if c is not None}
    what = split if folds is None else "out-of-fold"
    errs, covs, steps = [], [], []
    for f, c in tqdm(pairs, desc=f"calibrate {what}", unit="seq", disable=not progress):
        seq = read_sequence(f)
        net = nets[c]
        r = network_only(f, seq, net, orientation_source="gt")
        e, c = r.errors_n()
        errs.append(e)
        covs.append(c)
        steps.append(np.diff(r.t_center_s))
    fit = fit_calibration(np.concatenate(errs), np.concatenate(covs))
    dt_s = float(np.median(np.concatenate(steps)))
    fit = replace(fit, correlation=fit_error_correlation(errs, dt_s, net.window_samples / net.imu_rate_hz))
    if out is not None:
        source = f"{checkpoint} on split {split!r}" if folds is None else f"the folds of {folds}"
        write_calibration_yaml(out, fit, f"{source} of {data_dir}")
    return fit


def write_calibration_yaml(path: str | Path, fit: Any, what: str) -> Path:
    """``path``: the ``network_calibration:`` section (mergeable into a ``--config`` file), NLL in a comment."""
    import yaml

    head = (
        f"# lio calibrate: {what}\n"
        f"# NLL per dimension {fit.before.nll:.4f} -> {fit.after.nll:.4f} over {fit.before.windows} windows\n"
    )
    if fit.correlation is not None:
        fraction = [round(x, 3) for x in fit.correlation.bias_fraction]
        head += f"# Gauss-Markov fraction of the error variance per axis {fraction}\n"
    body = yaml.safe_dump(fit.config_sections(), sort_keys=False)
    return atomic_write_text(path, head + body)
