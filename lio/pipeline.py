"""One sequence through the chosen estimators (top floor): ``lio filter``.

* :class:`SourceSpec`: the measurement source asked for, a network checkpoint or the oracle (checked once);
* :func:`check_run_args`, :func:`check_sequence`, :func:`check_net_fits`: the estimator choice, the sequence
  and the network checked before any work;
* :data:`METHODS`, :data:`NETWORK_METHODS`, :data:`GT_METHODS`: the estimators' names, those that need a
  network, those that need ground truth whatever ``--init`` says;
* :func:`run_methods`, :func:`score_runs`: the estimators on one sequence (each network-driven estimate judged
  against the network's motion envelope, :mod:`lio.envelope`), ``metrics.json``;
* :func:`write_sequence_outputs`, :func:`filter_sequence`, :class:`FilterReport`: ``lio filter``'s folder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.estimators import ESTIMATORS, RunContext
from lio.inference import LoadedNet, check_imu_rate, load_velocity_net
from lio.results import EstimatorResult
from lio.settings import FilterSettings, load_filter_settings
from lio.status import RunStatus, Status
from lio.zoo import resolve_model

METHODS = tuple(ESTIMATORS)
#: Methods built on the network-only window predictions: they need a network and ground truth (start position).
NETWORK_METHODS = tuple(m for m, e in ESTIMATORS.items() if e.needs_network)
#: Methods that start from (or hold) the ground truth whatever ``--init`` says: a sequence without it is refused.
GT_METHODS = tuple(m for m, e in ESTIMATORS.items() if e.needs_gt)


def check_net_fits(
    net: LoadedNet,
    seq: Sequence,
    seq_file: str | Path,
    settings: FilterSettings | None = None,
    methods: list[str] | tuple[str, ...] = (),
) -> None:
    """:class:`LioError` unless the network was trained at the sequence's IMU rate and, for the EKF and
    the smoother, on windows as long as their measurement interval ``window_s``."""
    check_imu_rate(net, seq.imu_rate_hz, seq_file)
    window_s = net.window_samples / net.imu_rate_hz
    for m in dict.fromkeys(methods):
        section = getattr(ESTIMATORS.get(m), "settings_section", None)
        cfg = getattr(settings, section, None) if section else None
        if cfg is not None and abs(cfg.window_s - window_s) > 1e-6:
            raise LioError(
                f"the network's windows are {window_s:g} s but {section}.window_s is {cfg.window_s:g} s",
                path=net.path,
                field="window_s",
            )


@dataclass(frozen=True)
class SourceSpec:
    """The measurement source a command asks for: a network ``checkpoint`` (a path or a pretrained model's
    name, run on ``runtime``: torch or onnx) or the oracle of ``oracle_sigma_m_s``. Exactly one of the two,
    the oracle's sigma a finite number > 0 m/s (checked here, once)."""

    checkpoint: str | Path | None = None
    oracle_sigma_m_s: float | None = None
    runtime: str = "torch"

    def __post_init__(self) -> None:
        sigma = self.oracle_sigma_m_s
        if (self.checkpoint is None) == (sigma is None):
            raise LioError("give exactly one of --checkpoint CKPT or --oracle SIGMA")
        if sigma is not None and not (math.isfinite(sigma) and sigma > 0):
            raise LioError(f"must be a finite number > 0 m/s, got {sigma:g}", field="--oracle")

    @property
    def is_oracle(self) -> bool:
        return self.oracle_sigma_m_s is not None

    @property
    def needs_network(self) -> bool:
        return self.checkpoint is not None

    def resolved(self, config: str | Path | None) -> tuple[SourceSpec, Path | None]:
        """This source with a pretrained model's name resolved to its checkpoint, and the filter configuration:
        ``config``, or where none is given the pretrained model's ``filter.yaml`` (:func:`lio.zoo.resolve_model`)."""
        checkpoint, config = resolve_model(self.checkpoint, config)
        return replace(self, checkpoint=checkpoint), config

    def load_net(self) -> LoadedNet | None:
        """The network on :attr:`runtime` (:func:`lio.inference.load_velocity_net`); None for the oracle."""
        return None if self.checkpoint is None else load_velocity_net(self.checkpoint, runtime=self.runtime)


def check_run_args(methods: list[str], *, oracle: bool, init: str) -> None:
    """The estimator choice of ``lio filter`` / ``lio evaluate``, checked before any work."""
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise LioError(f"unknown method {bad[0]!r}; choose from {', '.join(METHODS)}", field="--methods")
    if not methods:
        raise LioError(f"no method given; choose from {', '.join(METHODS)}", field="--methods")
    for m in NETWORK_METHODS:
        if oracle and m in methods:
            raise LioError(f"{m!r} needs a --checkpoint (the oracle is not a network)", field="--methods")
    if init not in ("gt", "static", "device"):
        raise LioError(f"must be gt, static or device, got {init!r}", field="--init")


def check_sequence(
    seq: Sequence, seq_file: str | Path, methods: list[str] | tuple[str, ...], *, oracle: bool, init: str
) -> None:
    """What the chosen estimators need of this sequence (ground truth, device orientation), checked
    before any work."""
    if oracle and seq.gt is None:
        raise LioError(
            "has no ground truth, which the oracle is made from; use --checkpoint", path=seq_file, field="gt"
        )
    if init == "gt" and seq.gt is None:
        raise LioError(
            "has no ground truth; use --init static (or device) to start the filter without it",
            path=seq_file,
            field="gt",
        )
    for m in GT_METHODS:
        if m in methods and seq.gt is None:
            raise LioError(
                f"has no ground truth: {m} starts from the ground-truth position; drop {m} from --methods",
                path=seq_file,
                field="gt",
            )
    if init == "device" and seq.device_q_wb_xyzw is None:
        raise LioError(
            "has no device orientation (device/q_xyzw) for --init device", path=seq_file, field="device/q_xyzw"
        )


def run_methods(
    seq_file: Path,
    seq: Sequence,
    methods: list[str],
    *,
    net: LoadedNet | None = None,
    oracle_sigma_m_s: float | None = None,
    settings: FilterSettings | None = None,
    init: str = "gt",
    seed: int = 0,
    log=print,
) -> dict[str, EstimatorResult]:
    """Run ``methods`` (names in :data:`lio.estimators.ESTIMATORS`) on one sequence with a network
    (``net``) or the oracle (``oracle_sigma_m_s``).

    ``network`` and ``network_rts`` share one set of window predictions (made once); the wall time
    of each includes the predictions'.
    """
    if (net is None) == (oracle_sigma_m_s is None):
        raise LioError("give exactly one of --checkpoint or --oracle", field="source")
    check_run_args(methods, oracle=oracle_sigma_m_s is not None, init=init)
    check_sequence(seq, seq_file, methods, oracle=oracle_sigma_m_s is not None, init=init)
    settings = settings or load_filter_settings(None, oracle=oracle_sigma_m_s is not None)
    if net is not None:
        check_net_fits(net, seq, seq_file, settings, methods)
    ctx = RunContext(Path(seq_file), seq, settings, net=net, oracle_sigma_m_s=oracle_sigma_m_s, init=init, seed=seed)
    runs: dict[str, EstimatorResult] = {}
    for m in methods:
        log(f"  {m} ...")
        try:
            runs[m] = ESTIMATORS[m].run(ctx)
        except LioError as exc:  # name the method that could not run
            text = str(exc).removeprefix(f"{exc.path}: ") if exc.path else str(exc)
            raise LioError(f"{m}: {text}", path=exc.path or seq_file) from None
    return _judged_against_envelope(runs, seq, net)


def _judged_against_envelope(
    runs: dict[str, EstimatorResult], seq: Sequence, net: LoadedNet | None
) -> dict[str, EstimatorResult]:
    """Every usable estimate that used the network, marked ``implausible`` where the recording or the estimate
    leaves the network's motion envelope (:mod:`lio.envelope`; nothing to judge without a recorded one)."""
    env = None if net is None else net.envelope
    if env is None:
        return runs
    from lio.envelope import estimate_outside, recording_outside

    outside = recording_outside(env, seq.imu.gyro_rad_s, seq.imu.acc_m_s2)
    for m, run in runs.items():
        if getattr(ESTIMATORS[m], "sanity_baseline", False) or not run.status.usable:
            continue
        reasons = outside + estimate_outside(env, run.trajectory.t_s, run.trajectory.p_w_m)
        if reasons:
            runs[m] = replace(run, status=RunStatus(Status.IMPLAUSIBLE, "; ".join(reasons)))
    return runs


def sequence_extent(seq: Sequence) -> tuple[float, float]:
    """The sequence's ground-truth path length [m] (on the metrics' length grid) and duration [s]: the one
    normaliser of every method's errors, from the ground truth alone (independent of the methods scored)."""
    from lio.metrics import path_length_m

    if seq.gt is None:
        raise LioError("metrics need ground truth; this sequence has none", path=seq.name, field="gt")
    t, p = seq.gt.t_s, seq.gt.p_w_m
    return path_length_m(t, p), float(t[-1] - t[0])


def score_runs(seq: Sequence, runs: dict[str, EstimatorResult]) -> dict[str, Any]:
    """``metrics.json``: ATE / RTE / ALE [m], the short-horizon RTE over ``lio.metrics.SHORT_RTE_WINDOW_S``
    (``rte_5s_m``), status and wall time per method, the sequence's path length and duration
    (:func:`sequence_extent`); for a zero-velocity-aided run on a recording with stance labels its
    detector's per-sample precision and recall against them (``stance_precision``, ``stance_recall``)."""
    from lio.metrics import score_trajectory

    length_m, duration_s = sequence_extent(seq)
    assert seq.gt is not None  # sequence_extent
    methods = {}
    for name, run in runs.items():
        m = score_trajectory(run.trajectory.t_s, run.trajectory.p_w_m, seq.gt.t_s, seq.gt.p_w_m, short_rte=True)
        methods[name] = {
            "ate_m": m["ate_m"],
            "rte_m": m["rte_m"],
            "rte_5s_m": m["rte_5s_m"],
            "ale_m": m["ale_m"],
            "status": str(run.status),
            "wall_s": round(run.wall_s, 3),
        }
        c = run.counters
        if "stance_label_samples" in c:  # a stance detector against the recording's labels (filter.zupt)
            hits = c["stance_label_hits"]
            methods[name]["stance_precision"] = round(hits / max(c["stance_samples"], 1), 4)
            methods[name]["stance_recall"] = round(hits / max(c["stance_label_samples"], 1), 4)
    return {"sequence": seq.name, "length_m": length_m, "duration_s": duration_s, "methods": methods}


# ------------------------------------------------------------------------------------------------
# lio filter: one sequence in, a folder of outputs out


def default_methods(*, oracle: bool, has_gt: bool) -> list[str]:
    """``lio filter``'s methods when none are given: the network needs a checkpoint and ground truth."""
    return ["ekf", "smoother"] if oracle or not has_gt else ["network", "ekf", "smoother"]


def write_sequence_outputs(
    folder: Path,
    seq: Sequence,
    runs: dict[str, EstimatorResult],
    *,
    tum: bool = True,
    rerun: bool = False,
    app_id: str = "lio",
) -> dict[str, Any] | None:
    """Into ``folder``: ``<method>.tum`` (``tum``), ``trajectory.png``, ``recording.rrd`` (``rerun``) and,
    with ground truth, ``metrics.json``; returns ``metrics.json``'s content (``None`` without ground truth)."""
    from lio.outputs import atomic_write_json
    from lio.plots import plot_trajectories
    from lio.trajectory import write_tum

    if tum:
        for name, run in runs.items():
            write_tum(folder / f"{name}.tum", run.trajectory)
    plot_trajectories(folder / "trajectory.png", seq, {name: run.trajectory for name, run in runs.items()})
    if rerun:
        from lio.viz_rerun import write_recording

        write_recording(folder / "recording.rrd", seq, runs, app_id=app_id)
    if seq.gt is None:
        return None
    metrics = score_runs(seq, runs)
    atomic_write_json(folder / "metrics.json", metrics)
    return metrics


@dataclass
class FilterReport:
    """What ``lio filter`` did: the estimators' results and ``metrics.json`` (``None`` without ground truth)."""

    sequence: str
    out: Path
    runs: dict[str, EstimatorResult]
    metrics: dict[str, Any] | None

    def to_json(self) -> dict[str, Any]:
        return {
            "sequence": self.sequence,
            "out": str(self.out),
            "metrics": self.metrics,
            "estimators": {name: run.to_json() for name, run in self.runs.items()},
        }


def filter_sequence(
    seq_file: str | Path,
    out: str | Path | None = None,
    *,
    source: SourceSpec,
    methods: list[str] | None = None,
    init: str = "gt",
    config: str | Path | None = None,
    seed: int = 0,
    rerun: bool = False,
    log=print,
) -> FilterReport:
    """``lio filter``: run ``methods`` (default :func:`default_methods`) on one sequence with the network or
    the oracle of ``source`` and write :func:`write_sequence_outputs` into the new folder ``out`` (default
    ``lio_filter_<name>``) atomically."""
    from lio.data.sequence import read_sequence
    from lio.outputs import atomic_output_dir, check_new_output_dir

    source, config_path = source.resolved(config)
    seq_file = Path(seq_file)
    seq = read_sequence(seq_file)
    if methods is None:
        methods = default_methods(oracle=source.is_oracle, has_gt=seq.gt is not None)
    out = Path(out) if out is not None else Path(f"lio_filter_{seq.name}")
    check_new_output_dir(out)
    settings = load_filter_settings(config_path, oracle=source.is_oracle)
    net = source.load_net()
    log(f"{seq.name}: {seq.duration_s:.1f} s at {seq.imu_rate_hz:g} Hz; methods {', '.join(methods)}")
    runs = run_methods(
        seq_file,
        seq,
        methods,
        net=net,
        oracle_sigma_m_s=source.oracle_sigma_m_s,
        settings=settings,
        init=init,
        seed=seed,
        log=log,
    )
    with atomic_output_dir(out) as work:
        metrics = write_sequence_outputs(work, seq, runs, rerun=rerun)
    return FilterReport(seq.name, out, runs, metrics)
