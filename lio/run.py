"""``lio run``: one raw recording, without ground truth, to a trajectory in one command.

The recording is a canonical ``.h5`` or anything a converter reads (``--format``; guessed from the
suffix: ``.csv``/``.txt``/``.zip`` csv, ``.bag``/``.db3``/``.mcap`` rosbag), converted in memory at the
model's IMU rate. The filter starts without ground truth: ``device`` (levelled at the initial rest, the
device's yaw) where the recording carries the device's orientation, else ``static`` (levelled, yaw 0);
without an initial rest the first samples are levelled as they come and the summary warns. The EKF
(the network in the loop) and the smoother run with the model's filter configuration (a pretrained
model's ``filter.yaml``, or ``--config``). The new folder holds ``ekf.tum``, ``smoother.tum``,
``trajectory.png``, ``recording.rrd``, ``summary.json`` (and ``metrics.json`` where the recording has
ground truth), written atomically: on any error nothing is left behind.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lio.data.sequence import Sequence
from lio.errors import LioError, LioWarning
from lio.results import EstimatorResult

#: ``lio run``'s estimators: the EKF with the network in the loop and the smoother on the same measurements.
RUN_METHODS = ("ekf", "smoother")
#: Suffix -> converter format where ``--format`` is not given.
FORMAT_BY_SUFFIX = {".csv": "csv", ".txt": "csv", ".zip": "csv", ".bag": "rosbag", ".db3": "rosbag", ".mcap": "rosbag"}
NO_REST = "no initial rest found: the filter was levelled on the first samples in motion (attitude less certain)"


@dataclass
class RunReport:
    """What ``lio run`` did: the sequence, the estimators' results and the warnings raised on the way."""

    out: Path
    seq: Sequence
    runs: dict[str, EstimatorResult]
    model: str
    runtime: str
    init: str
    warnings: list[str] = field(default_factory=list)
    metrics: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        """``summary.json``: duration [s], per method path length [m], status and wall time, the warnings."""
        from lio.metrics import path_length_m

        methods = {
            name: {
                "status": str(r.status),
                "usable": r.status.usable,
                "length_m": path_length_m(r.trajectory.t_s, r.trajectory.p_w_m) if len(r.trajectory) > 1 else 0.0,
                "poses": len(r.trajectory),
                "wall_s": round(r.wall_s, 3),
            }
            for name, r in self.runs.items()
        }
        return {
            "sequence": self.seq.name,
            "source": self.seq.source,
            "duration_s": round(float(self.seq.duration_s), 3),
            "imu_rate_hz": float(self.seq.imu_rate_hz),
            "model": self.model,
            "runtime": self.runtime,
            "init": self.init,
            "methods": methods,
            "warnings": list(self.warnings),
            "metrics": self.metrics,
            "out": str(self.out),
        }

    def summary_lines(self) -> list[str]:
        """The one-screen summary ``lio run`` prints."""
        doc = self.to_json()
        lines = [
            f"{doc['sequence']}: {doc['duration_s']:.1f} s at {doc['imu_rate_hz']:g} Hz, model {self.model} "
            f"({self.runtime}), init {self.init}",
        ]
        for name, m in doc["methods"].items():
            lines.append(f"  {name:<10} {m['length_m']:9.1f} m path   {m['status']}   ({m['wall_s']:.1f} s)")
        if self.metrics is not None:
            for name, m in self.metrics["methods"].items():
                lines.append(f"  {name:<10} ATE {m['ate_m']:.2f} m against the recording's ground truth")
        lines += [f"  warning: {w}" for w in self.warnings]
        lines.append(f"outputs in {self.out}/: " + ", ".join(sorted(p.name for p in self.out.iterdir())))
        return lines


def recording_format(path: Path, fmt: str | None) -> str:
    """``fmt``, or the format a recording's suffix names: ``h5`` (canonical), ``csv`` or ``rosbag``."""
    if fmt is not None:
        return fmt
    if path.suffix == ".h5":
        return "h5"
    if path.suffix.lower() in FORMAT_BY_SUFFIX:
        return FORMAT_BY_SUFFIX[path.suffix.lower()]
    raise LioError(
        "cannot tell the recording's format from its name; give --format (csv, rosbag, or a data set's format)",
        path=path,
    )


def load_recording(
    path: str | Path, fmt: str | None, imu_rate_hz: float, *, options: dict | None = None, max_gap_s: float = 5.0
) -> Sequence:
    """One recording as a canonical sequence in memory, its IMU at ``imu_rate_hz`` (the model's)."""
    from lio.data.converters import check_gaps, format_options, get_converter
    from lio.data.sequence import read_sequence

    path = Path(path)
    if not path.exists():
        raise LioError("no such file or folder", path=path)
    fmt = recording_format(path, fmt)
    if fmt == "h5":
        if any(v is not None for v in (options or {}).values()):
            raise LioError("conversion options do not apply to a canonical .h5 sequence", path=path)
        return read_sequence(path)
    mod = get_converter(fmt)
    try:
        opts = format_options(mod, fmt, options)
    except LioError as exc:  # the csv mapping is lio convert's --config, lio run's --mapping
        if exc.field == "--config":
            raise LioError(f"does not apply to format {fmt!r}", field="--mapping") from None
        raise
    if not max_gap_s > 0:
        raise LioError(f"must be a number of seconds > 0, got {max_gap_s:g}", field="--max-gap")
    items = mod.discover(path, **opts)
    if len(items) != 1:
        names = ", ".join(name for name, _ in items[:5]) + (", ..." if len(items) > 5 else "")
        raise LioError(
            f"holds {len(items)} recordings ({names}); lio run takes one: lio convert them, then run each .h5",
            path=path,
        )
    name, item = items[0]
    return check_gaps(mod.load(name, item, imu_rate_hz, **opts), max_gap_s)


def resolve_model(model: str | Path, config: str | Path | None) -> tuple[Path, Path | None]:
    """The checkpoint and filter configuration of ``--model``: a pretrained model's name where
    :func:`lio.zoo.resolve_model` resolves (its tuned ``filter.yaml`` the default config), else a path."""
    from lio.zoo import resolve_model as resolve

    ckpt, cfg = resolve(model, config)
    assert ckpt is not None  # a model is given
    return ckpt, cfg


def _rest_found(runs: dict[str, EstimatorResult]) -> bool:
    """Whether the estimators found an initial rest (the EKF's init record, else the smoother's counter)."""
    ekf = runs.get("ekf")
    info = getattr(getattr(ekf, "diagnostics", None), "init", None)
    if isinstance(info, dict) and "rest_detected" in info:
        return bool(info["rest_detected"])
    smoother = runs.get("smoother")
    return smoother is None or bool(smoother.counters.get("initial_rest_detected", 1))


def run_recording(
    recording: str | Path,
    model: str | Path,
    out: str | Path | None = None,
    *,
    fmt: str | None = None,
    options: dict | None = None,
    config: str | Path | None = None,
    runtime: str = "torch",
    max_gap_s: float = 5.0,
    log=print,
) -> RunReport:
    """``lio run`` (module docstring): ``recording`` through the EKF and the smoother with ``model``, outputs
    in the new folder ``out`` (default ``lio_run_<name>``)."""
    from lio.inference import load_velocity_net
    from lio.outputs import atomic_output_dir, atomic_write_json, check_new_output_dir
    from lio.pipeline import run_methods, write_sequence_outputs
    from lio.settings import load_filter_settings

    recording = Path(recording)
    if out is not None:
        check_new_output_dir(out)
    ckpt, config_path = resolve_model(model, config)
    settings = load_filter_settings(config_path, oracle=False)
    net = load_velocity_net(ckpt, runtime=runtime)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", LioWarning)
        seq = load_recording(recording, fmt, net.imu_rate_hz, options=options, max_gap_s=max_gap_s)
    notes = [str(w.message) for w in caught if issubclass(w.category, LioWarning)]
    for w in caught:  # shown now, on stderr, as they would have been
        warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    out = Path(out) if out is not None else Path(f"lio_run_{seq.name}")
    check_new_output_dir(out)
    init = "device" if seq.device_q_wb_xyzw is not None else "static"
    log(f"{seq.name}: {seq.duration_s:.1f} s at {seq.imu_rate_hz:g} Hz; init {init}; {', '.join(RUN_METHODS)}")
    runs = run_methods(recording, seq, list(RUN_METHODS), net=net, settings=settings, init=init, log=log)
    if not _rest_found(runs):
        notes.append(NO_REST)
    notes += [f"{name}: {r.status}" for name, r in runs.items() if not r.status.usable]
    report = RunReport(out, seq, runs, str(model), runtime, init, notes)
    with atomic_output_dir(out) as work:
        report.metrics = write_sequence_outputs(work, seq, runs, rerun=True, app_id="lio run")
        atomic_write_json(work / "summary.json", report.to_json())
    return report
