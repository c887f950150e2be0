"""Running estimators on a sequence: the network alone, the EKF and the smoother (top floor).

This is where ``network`` meets ``filter``: :class:`NetworkSource` wraps a trained model as the
filter's measurement source (``filter.sources.MeasurementSource``), so the two packages never
import each other.

Network-only (the IONext paper's protocol): cut the sequence into 1 s windows every
``stride`` samples with an orientation source (ground truth or the device's own), predict each
window's mean velocity in its local gravity-aligned frame, rotate it back to the world with the
window's first-sample yaw, stamp it at the window centre and integrate (trapezoid) from the
ground-truth position at the first centre.

Network + RTS (``network_rts``, the IMU-free fusion baseline): the same world-frame window
velocities and covariances through a constant-velocity Kalman filter and RTS smoother
(:mod:`filter.velocity_rts`), from the same start position.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from lio.calibration import NetworkCalibration
from lio.data.sequence import Sequence
from lio.data.windows import OrientationSource
from lio.errors import LioError
from lio.estimators import ESTIMATORS, RunContext
from lio.geometry import rot_z
from lio.resources import pretrained_dir
from lio.results import EstimatorResult
from lio.trajectory import Trajectory, integrate_velocity

#: Batches up to this size run on one torch thread (latency-bound closed-loop calls).
SMALL_BATCH = 32
#: ``imu (B, 6, W) float32 -> (v_mean (B, 3), cov (B, 3, 3))`` in the network frame.
VelocityFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class LoadedNet:
    """A trained velocity network ready for inference, with what it was trained on."""

    predict: VelocityFn
    meta: dict[str, Any]
    path: Path
    calibration: NetworkCalibration | None = None  # applied by predict (see calibrated)
    raw_predict: VelocityFn | None = None  # predict without the calibration
    stance: Callable[[np.ndarray], np.ndarray] | None = None  # (B, 6, W) -> P(stance) (B, W); a stance head's

    def calibrated(self, cal: NetworkCalibration) -> LoadedNet:
        """This network with its covariances calibrated by ``cal`` (replacing an earlier calibration)."""
        raw = self.raw_predict or self.predict
        if cal.identity:
            return replace(self, predict=raw, calibration=None, raw_predict=None)

        def predict(imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            v, cov = raw(imu)
            return v, cal.apply(cov)

        return replace(self, predict=predict, calibration=cal, raw_predict=raw)

    @property
    def window_samples(self) -> int:
        return int(self.meta.get("window_samples", 200))

    @property
    def imu_rate_hz(self) -> float:
        return float(self.meta.get("imu_rate_hz", 200.0))


#: Pretrained models that ship with lio (package data, :func:`lio.resources.pretrained_dir`):
#: ``lio/pretrained/<name>/`` holds ``model.ckpt``, ``filter.yaml`` (the filter configuration tuned for it)
#: and ``MODEL_CARD.md``.
MODELS_DIR = pretrained_dir()
PRETRAINED_CHECKPOINT = "model.ckpt"
PRETRAINED_FILTER = "filter.yaml"


def pretrained_names(models_dir: Path = MODELS_DIR) -> list[str]:
    """The names of the pretrained models (folders of ``models_dir`` holding a ``model.ckpt``), sorted."""
    if not models_dir.is_dir():
        return []
    return sorted(d.name for d in models_dir.iterdir() if (d / PRETRAINED_CHECKPOINT).is_file())


def is_model_name(checkpoint: str | Path) -> bool:
    """Whether ``checkpoint`` reads as a pretrained model's name: no folder part, no suffix, no such file (a
    folder of that name, e.g. the data converted into ``./pyshoe``, is no checkpoint and does not hide it)."""
    text = str(checkpoint)
    return "/" not in text and "\\" not in text and not Path(text).suffix and not Path(text).is_file()


def resolve_checkpoint(checkpoint: str | Path) -> Path:
    """A checkpoint path as given, or a pretrained model's name -> ``lio/pretrained/<name>/model.ckpt``."""
    if not is_model_name(checkpoint):
        return Path(checkpoint)
    name = str(checkpoint)
    if name in pretrained_names():
        return MODELS_DIR / name / PRETRAINED_CHECKPOINT
    known = ", ".join(pretrained_names()) or "none"
    raise LioError(
        f"no such checkpoint file and no pretrained model named {name!r} (pretrained: {known})", field="--checkpoint"
    )


def resolve_model(checkpoint: str | Path | None, config: str | Path | None) -> tuple[Path | None, Path | None]:
    """``--checkpoint`` and ``--config`` with a pretrained model's name resolved: its ``model.ckpt`` and,
    where no ``config`` is given, its ``filter.yaml`` (the configuration tuned for it)."""
    if checkpoint is None:
        return None, None if config is None else Path(config)
    path = resolve_checkpoint(checkpoint)
    if config is None and is_model_name(checkpoint) and (path.parent / PRETRAINED_FILTER).is_file():
        return path, path.parent / PRETRAINED_FILTER
    return path, None if config is None else Path(config)


def list_pretrained(models_dir: Path = MODELS_DIR) -> list[dict[str, Any]]:
    """``lio models --pretrained``: per pretrained model its name, network, parameters, IMU rate, window,
    orientation source, file size, whether a tuned ``filter.yaml`` travels with it and its card's title."""
    from network.export import load_checkpoint_model, metadata

    rows = []
    for name in pretrained_names(models_dir):
        ckpt = models_dir / name / PRETRAINED_CHECKPOINT
        model, cfg = load_checkpoint_model(ckpt)
        meta = metadata(cfg, model)
        card = models_dir / name / "MODEL_CARD.md"
        title = card.read_text().splitlines()[0].lstrip("# ").strip() if card.is_file() else ""
        rows.append(
            {
                "name": name,
                "model": meta["model"]["name"],
                "parameters": sum(p.numel() for p in model.parameters()),
                "imu_rate_hz": meta["imu_rate_hz"],
                "window_samples": meta["window_samples"],
                "orientation_source": meta["orientation_source"],
                "size_mb": round(ckpt.stat().st_size / 1e6, 2),
                "filter_config": (models_dir / name / PRETRAINED_FILTER).is_file(),
                "card": title,
            }
        )
    return rows


#: Inference runtimes of :func:`load_velocity_net`.
RUNTIMES = ("torch", "onnx")


def load_velocity_net(
    path: str | Path, *, batch_size: int = 512, threads: int | None = None, runtime: str = "torch"
) -> LoadedNet:
    """Load a training checkpoint (``.ckpt``), a file from ``lio export`` (``.pt2``, an older TorchScript
    ``.pt``) or an ONNX export (``.onnx``, always run by onnxruntime). ``runtime="onnx"`` runs a checkpoint
    on onnxruntime too (exported to ONNX in memory). A pretrained model's name loads its checkpoint
    (:func:`resolve_checkpoint`)."""
    import torch

    from network.export import VelocityNet, load_checkpoint_model, load_exported, metadata

    if runtime not in RUNTIMES:
        raise LioError(f"must be torch or onnx, got {runtime!r}", field="--runtime")
    path = resolve_checkpoint(path)
    if threads is not None:
        torch.set_num_threads(threads)
    if path.suffix == ".onnx" or runtime == "onnx":
        return _load_onnx_net(path, batch_size=batch_size, threads=threads)
    net: Callable[..., Any]
    stance = None
    if path.suffix == ".ckpt":
        model, cfg = load_checkpoint_model(path)
        net, meta = VelocityNet(model).eval(), metadata(cfg, model)
        stance = _stance_probability(model, batch_size)
    else:
        net, meta = load_exported(path)

    def predict(imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        imu = _network_input(imu)
        vs, covs = [], []
        # a few windows are latency-bound: one thread avoids intra-op overhead (and collapses less on a
        # busy machine: measured 8.6 ms vs 58 ms for a tiny IONext at batch 1 under load)
        threads = torch.get_num_threads()
        if imu.shape[0] <= SMALL_BATCH and threads != 1:
            torch.set_num_threads(1)
        try:
            with torch.inference_mode():
                for i in range(0, imu.shape[0], batch_size):
                    v, c = net(torch.from_numpy(imu[i : i + batch_size]))
                    vs.append(v.numpy().astype(np.float64))
                    covs.append(c.numpy().astype(np.float64))
        finally:
            if torch.get_num_threads() != threads:
                torch.set_num_threads(threads)
        return _joined(vs, covs)

    return LoadedNet(predict, meta, path, stance=stance)


def _stance_probability(model: Any, batch_size: int) -> Callable[[np.ndarray], np.ndarray] | None:
    """Windows (B, 6, W) -> the stance head's probability per sample (B, W): ``sigmoid`` of each logit,
    repeated over its block of ``W // T'`` samples (a remainder takes the last block's); None for a model
    without a stance head."""
    import torch

    if getattr(model, "stance", None) is None:
        return None

    def stance(imu: np.ndarray) -> np.ndarray:
        x = _network_input(imu)
        parts = []
        with torch.inference_mode():
            for i in range(0, x.shape[0], batch_size):
                parts.append(torch.sigmoid(model(torch.from_numpy(x[i : i + batch_size]))["stance_logit"]).numpy())
        p = np.concatenate(parts).astype(np.float64)
        W, blocks = x.shape[-1], p.shape[1]
        full = np.repeat(p, W // blocks, axis=1)
        return np.concatenate([full, np.repeat(full[:, -1:], W - full.shape[1], axis=1)], axis=1)

    return stance


def _network_input(imu: np.ndarray) -> np.ndarray:
    imu = np.ascontiguousarray(imu, dtype=np.float32)
    if imu.ndim != 3 or imu.shape[1] != 6:
        raise LioError(f"network input must be (B, 6, W), got {imu.shape}", field="imu")
    return imu


def _joined(vs: list[np.ndarray], covs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    if not vs:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    return np.concatenate(vs).astype(np.float64), np.concatenate(covs).astype(np.float64)


def _load_onnx_net(path: Path, *, batch_size: int, threads: int | None) -> LoadedNet:
    """:func:`load_velocity_net` on onnxruntime: an ``.onnx`` file, or a ``.ckpt`` exported in memory. Batches up
    to :data:`SMALL_BATCH` run on a one-thread session (latency-bound), larger ones on ``threads``."""
    import torch

    from network.export import load_checkpoint_model, metadata, onnx_bytes, onnx_form, onnx_session

    stance = None
    if path.suffix == ".ckpt":
        model, cfg = load_checkpoint_model(path)
        meta = metadata(cfg, model)
        stance = _stance_probability(model, batch_size)  # on torch: exports carry the velocity only
        source: Path | bytes = onnx_bytes(onnx_form(model), meta)
    elif path.suffix == ".onnx":
        source = path
    else:
        raise LioError("--runtime onnx runs a training checkpoint (.ckpt) or an ONNX export (.onnx)", path=path)
    small, meta = onnx_session(source, threads=1, where=path)
    large, _ = onnx_session(source, threads=threads or torch.get_num_threads(), where=path)

    def predict(imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        imu = _network_input(imu)
        session = small if imu.shape[0] <= SMALL_BATCH else large
        vs, covs = [], []
        for i in range(0, imu.shape[0], batch_size):
            v, c = session.run(None, {"imu": imu[i : i + batch_size]})
            vs.append(v)
            covs.append(c)
        return _joined(vs, covs)

    return LoadedNet(predict, meta, path, stance=stance)


def check_imu_rate(net: LoadedNet, imu_rate_hz: float, where: str | Path) -> None:
    """:class:`LioError` unless the network was trained at ``imu_rate_hz`` (of the sequence ``where``)."""
    check_trained_rate(net.imu_rate_hz, net.path, imu_rate_hz, where)


def check_trained_rate(trained_hz: float, net_path: str | Path, imu_rate_hz: float, where: str | Path) -> None:
    """:func:`check_imu_rate` from the rate a network (file ``net_path``) was trained at."""
    if abs(imu_rate_hz - trained_hz) > 1e-6:
        raise LioError(
            f"IMU rate {imu_rate_hz:g} Hz differs from the {trained_hz:g} Hz network {net_path} "
            "was trained on (convert with --rate)",
            path=where,
            field="imu_rate_hz",
        )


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


def check_source_args(checkpoint: object | None, oracle_sigma_m_s: float | None) -> None:
    """Exactly one of a network checkpoint and the oracle, whose sigma is a finite number > 0 m/s."""
    if (checkpoint is None) == (oracle_sigma_m_s is None):
        raise LioError("give exactly one of --checkpoint CKPT or --oracle SIGMA")
    if oracle_sigma_m_s is not None and not (math.isfinite(oracle_sigma_m_s) and oracle_sigma_m_s > 0):
        raise LioError(f"must be a finite number > 0 m/s, got {oracle_sigma_m_s:g}", field="--oracle")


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
    for m in NETWORK_METHODS:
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


class NetworkSource:
    """The filter's measurement source backed by a trained network (closed loop: the filter
    builds each window from its own orientation and hands it over)."""

    needs_imu = True

    def __init__(self, net: LoadedNet) -> None:
        self.net = net
        self.calls = 0
        self.stance = net.stance  # the learned stance detector's windows -> probabilities (filter.zupt)

    def __call__(self, t_i_s, t_j_s, imu_n):
        if imu_n is None:
            raise LioError("the network source needs the IMU windows", field="imu_n")
        self.calls += 1
        return self.net.predict(imu_n)


@dataclass(frozen=True)
class NetworkOnlyResult:
    """The network-only trajectory and the per-window predictions behind it."""

    trajectory: Trajectory
    t_center_s: np.ndarray  # (K,) window centres
    v_w_m_s: np.ndarray  # (K, 3) predicted mean velocity, world frame
    cov_w: np.ndarray  # (K, 3, 3) its covariance, world frame
    v_true_w_m_s: np.ndarray | None  # (K, 3) true window mean velocity where ground truth exists
    counters: dict[str, int] = field(default_factory=dict)  # usable_measurements' counts of the windows
    v_n_m_s: np.ndarray | None = None  # (K, 3) the predictions in each window's network frame
    cov_n: np.ndarray | None = None  # (K, 3, 3) their covariances, network frame
    v_true_n_m_s: np.ndarray | None = None  # (K, 3) the learning targets, network frame

    def errors_n(self) -> tuple[np.ndarray, np.ndarray]:
        """Network-frame errors ``v - v_true`` (K, 3) and covariances (K, 3, 3) of the used windows."""
        if self.v_n_m_s is None or self.cov_n is None or self.v_true_n_m_s is None:
            raise LioError("these network predictions carry no network-frame targets", field="v_true_n_m_s")
        return self.v_n_m_s - self.v_true_n_m_s, self.cov_n


def usable_measurements(v: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """Which velocity measurements ``v`` (K, 3) with covariances ``cov`` (K, 3, 3) an estimator may use:
    finite, with a positive-definite symmetric part (smallest eigenvalue > 1e-12 x the largest, the
    smoother's test). Returns the (K,) mask and the counters ``meas_requested``, ``meas_used``,
    ``meas_nonfinite``, ``meas_bad_cov`` (the smoother's names)."""
    v, cov = np.asarray(v, dtype=np.float64), np.asarray(cov, dtype=np.float64)
    finite = np.all(np.isfinite(v), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    sym = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    eig = np.linalg.eigvalsh(np.where(finite[:, None, None], sym, np.eye(3))) if len(v) else np.zeros((0, 3))
    keep = finite & (eig[:, 0] > 1e-12 * np.maximum(eig[:, -1], 1e-300))
    return keep, {
        "meas_requested": int(len(v)),
        "meas_used": int(keep.sum()),
        "meas_nonfinite": int((~finite).sum()),
        "meas_bad_cov": int((finite & ~keep).sum()),
    }


def network_only(
    seq_file: Path,
    seq: Sequence,
    net: LoadedNet,
    *,
    orientation_source: OrientationSource = "gt",
    stride_samples: int = 10,
    cache_dir: Path | None = None,
) -> NetworkOnlyResult:
    """The paper's protocol: integrate the network's window mean velocities (see module docstring).

    ``seq`` is the sequence read from ``seq_file`` (windows are cut from the file, memory-mapped).
    A window whose prediction is unusable (:func:`usable_measurements`) is skipped and counted; the
    integration bridges it (trapezoid between its neighbours) and the result holds the used windows only.
    """
    import tempfile

    from lio.data.windows import WindowConfig, WindowDataset

    check_net_fits(net, seq, seq_file)
    if seq.gt is None:
        raise LioError(
            "network-only integration starts from the ground-truth position; this sequence has none",
            path=seq_file,
            field="gt",
        )
    window_s = net.window_samples / net.imu_rate_hz
    with tempfile.TemporaryDirectory() as tmp:
        ds = WindowDataset(
            [seq_file],
            WindowConfig(window_s=window_s, stride_samples=stride_samples, orientation_source=orientation_source),
            cache_dir=cache_dir or Path(tmp) / "cache",
        )
        b = ds.__getitems__(np.arange(len(ds)))
    t_c = seq.imu.t_s[b["start"]] + 0.5 * window_s
    return _integrate_predictions(seq, net, b["imu"], b["yaw0"], t_c, b["v_mean"].astype(np.float64))


def network_only_on_attitude(
    seq: Sequence, net: LoadedNet, t_att_s: np.ndarray, q_wb_xyzw: np.ndarray, *, stride_samples: int = 10
) -> NetworkOnlyResult:
    """:func:`network_only` with the windows cut on a given attitude ``q_wb_xyzw`` (M, 4) at ``t_att_s``
    (an estimator's own, e.g. the EKF's at its clones), slerped to the IMU samples; windows outside
    ``t_att_s`` are not used. No ground-truth orientation enters; the start position is the
    ground truth's, as for ``network``. ``v_true_*`` are left out (they need the ground-truth frame)."""
    from lio.data.windows import network_frame_windows, world_frame_imu
    from lio.geometry import interpolate_rotations, yaw_rad

    check_net_fits(net, seq, seq_file=Path(seq.name))
    t = np.asarray(seq.imu.t_s, dtype=float)
    W = int(net.window_samples)
    inside = np.nonzero((t >= t_att_s[0] - 1e-9) & (t <= t_att_s[-1] + 1e-9))[0]
    if inside.size < W + 1:
        raise LioError("the attitude covers less than one network window", path=seq.name, field="attitude")
    k0, k1 = int(inside[0]), int(inside[-1])
    rot = interpolate_rotations(t[k0 : k1 + 1], t_att_s, q_wb_xyzw)
    imu_w = world_frame_imu(rot, seq.imu.gyro_rad_s[k0 : k1 + 1], seq.imu.acc_m_s2[k0 : k1 + 1])
    yaw = yaw_rad(rot.as_matrix())
    starts = np.arange(0, k1 - k0 + 2 - W, int(stride_samples))
    x = network_frame_windows(imu_w, yaw, starts, W)
    t_c = t[k0 + starts] + 0.5 * W / net.imu_rate_hz
    return _integrate_predictions(seq, net, x, yaw[starts], t_c, None)


def _integrate_predictions(
    seq: Sequence, net: LoadedNet, x_n: np.ndarray, yaw0: np.ndarray, t_c: np.ndarray, v_true_n: np.ndarray | None
) -> NetworkOnlyResult:
    """Predict the windows ``x_n`` (B, 6, W), rotate the usable predictions to the world with each
    window's first-sample yaw ``yaw0`` and integrate them (stamped at the centres ``t_c``) from the
    ground-truth position at the first centre."""
    assert seq.gt is not None
    v_n, cov_n = net.predict(x_n)
    keep, counters = usable_measurements(v_n, cov_n)
    if counters["meas_used"] < 2:
        raise LioError(
            f"the network gave {counters['meas_used']} usable window predictions of "
            f"{counters['meas_requested']} (the others are non-finite or have a covariance that is not "
            f"positive definite); network-only integration needs 2",
            path=net.path,
            field="network",
        )
    Rz = rot_z(np.asarray(yaw0)[keep])
    v_n, cov_n, t_c = v_n[keep], cov_n[keep], np.asarray(t_c)[keep]
    v_w = np.einsum("bij,bj->bi", Rz, v_n)
    cov_w = Rz @ cov_n @ np.swapaxes(Rz, 1, 2)
    v_true = v_true_w = None
    if v_true_n is not None:
        v_true = v_true_n[keep]
        v_true_w = np.einsum("bij,bj->bi", Rz, v_true)
    p0 = np.array([np.interp(t_c[0], seq.gt.t_s, seq.gt.p_w_m[:, k]) for k in range(3)])
    traj = integrate_velocity(t_c, v_w, p0)
    return NetworkOnlyResult(traj, t_c, v_w, cov_w, v_true_w, counters, v_n, cov_n, v_true)


# ------------------------------------------------------------------------------------------------
# One sequence through the chosen estimators: lio filter

METHODS = tuple(ESTIMATORS)
#: Methods built on the network-only window predictions: they need a network and ground truth (start position).
NETWORK_METHODS = tuple(m for m, e in ESTIMATORS.items() if e.needs_network)


#: The top-level keys of the ``--config`` YAML.
SETTINGS_KEYS = ("ekf", "smoother", "velocity_rts", "network_orientation_source", "network_calibration")


@dataclass(frozen=True)
class FilterSettings:
    """``lio filter --config``: the estimators' settings (YAML sections ``ekf``, ``smoother``, ``velocity_rts``,
    ``network_calibration``; the key ``network_orientation_source``)."""

    ekf: Any = None  # filter.ekf.EkfConfig
    smoother: Any = None  # filter.smoother.SmootherConfig
    network_orientation_source: OrientationSource = "gt"  # windows of the network-only estimators: "gt" or "device"
    velocity_rts: Any = None  # filter.velocity_rts.VelocityRtsConfig (network_rts)
    network_calibration: NetworkCalibration = field(default_factory=NetworkCalibration)  # every network estimator


def load_filter_settings(path: Path | None, *, oracle: bool) -> FilterSettings:
    """Defaults, or a YAML file with optional ``ekf:``/``smoother:``/``velocity_rts:`` mappings of config fields,
    ``network_calibration:`` (:class:`lio.calibration.NetworkCalibration`, as ``lio calibrate`` writes it) and
    ``network_orientation_source``.

    With the oracle (independent white noise per measurement) the measurement covariance is used
    as reported (``meas_cov_scale = 1``) and the EKF runs open loop (all oracle calls batched; the
    oracle ignores the windows) unless the file says otherwise; with a network the EKF keeps TLIO's
    x10 for overlapping, correlated windows and builds each window from its own state (closed loop).
    """
    from dataclasses import replace as dc_replace

    from filter.ekf import EkfConfig
    from filter.smoother import SmootherConfig
    from filter.velocity_rts import VelocityRtsConfig
    from lio.config import from_dict, load_yaml

    doc = load_yaml(path) if path is not None else {}
    unknown = set(doc) - set(SETTINGS_KEYS)
    if unknown:
        raise LioError(f"unknown key (known: {', '.join(SETTINGS_KEYS)})", path=path, field=sorted(unknown)[0])
    ekf = from_dict(EkfConfig, doc.get("ekf") or {}, where="ekf", path=path)
    smoother = from_dict(SmootherConfig, doc.get("smoother") or {}, where="smoother", path=path)
    velocity_rts = from_dict(VelocityRtsConfig, doc.get("velocity_rts") or {}, where="velocity_rts", path=path)
    calibration = from_dict(
        NetworkCalibration, doc.get("network_calibration") or {}, where="network_calibration", path=path
    )
    if oracle and "meas_cov_scale" not in (doc.get("ekf") or {}):
        ekf = dc_replace(ekf, meas_cov_scale=1.0)
    if oracle and "loop" not in (doc.get("ekf") or {}):
        # the oracle ignores the windows: batching its calls up front gives the same estimate, faster
        ekf = dc_replace(ekf, loop="open")
    src = doc.get("network_orientation_source", "gt")
    if src not in ("gt", "device"):
        raise LioError(f"must be 'gt' or 'device', got {src!r}", path=path, field="network_orientation_source")
    return FilterSettings(ekf, smoother, cast(OrientationSource, src), velocity_rts, calibration)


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
    return runs


def score_runs(seq: Sequence, runs: dict[str, EstimatorResult]) -> dict[str, Any]:
    """``metrics.json``: ATE / RTE / ALE [m], status and wall time per method, the path length and duration;
    for a zero-velocity-aided run on a recording with stance labels its detector's per-sample precision and
    recall against them (``stance_precision``, ``stance_recall``)."""
    from lio.metrics import score_trajectory

    if seq.gt is None:
        raise LioError("metrics need ground truth; this sequence has none", path=seq.name, field="gt")
    out: dict[str, Any] = {"sequence": seq.name}
    methods = {}
    length = duration = None
    for name, run in runs.items():
        m = score_trajectory(run.trajectory.t_s, run.trajectory.p_w_m, seq.gt.t_s, seq.gt.p_w_m)
        length = m["length_m"] if length is None else max(length, m["length_m"])
        duration = m["duration_s"] if duration is None else max(duration, m["duration_s"])
        methods[name] = {
            "ate_m": m["ate_m"],
            "rte_m": m["rte_m"],
            "ale_m": m["ale_m"],
            "status": str(run.status),
            "wall_s": round(run.wall_s, 3),
        }
        c = run.counters
        if "stance_label_samples" in c:  # a stance detector against the recording's labels (filter.zupt)
            hits = c["stance_label_hits"]
            methods[name]["stance_precision"] = round(hits / max(c["stance_samples"], 1), 4)
            methods[name]["stance_recall"] = round(hits / max(c["stance_label_samples"], 1), 4)
    out["length_m"] = length
    out["duration_s"] = duration
    out["methods"] = methods
    return out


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
    checkpoint: str | Path | None = None,
    oracle_sigma_m_s: float | None = None,
    methods: list[str] | None = None,
    init: str = "gt",
    config: str | Path | None = None,
    seed: int = 0,
    rerun: bool = False,
    runtime: str = "torch",
    log=print,
) -> FilterReport:
    """``lio filter``: run ``methods`` (default :func:`default_methods`) on one sequence with a network
    (``checkpoint``) or the oracle and write :func:`write_sequence_outputs` into the new folder ``out``
    (default ``lio_filter_<name>``) atomically; the network runs on ``runtime`` (torch or onnx)."""
    from lio.data.sequence import read_sequence
    from lio.outputs import atomic_output_dir, check_new_output_dir

    check_source_args(checkpoint, oracle_sigma_m_s)
    checkpoint, config = resolve_model(checkpoint, config)
    seq_file = Path(seq_file)
    seq = read_sequence(seq_file)
    if methods is None:
        methods = default_methods(oracle=oracle_sigma_m_s is not None, has_gt=seq.gt is not None)
    out = Path(out) if out is not None else Path(f"lio_filter_{seq.name}")
    check_new_output_dir(out)
    settings = load_filter_settings(None if config is None else Path(config), oracle=oracle_sigma_m_s is not None)
    net = load_velocity_net(checkpoint, runtime=runtime) if checkpoint is not None else None
    log(f"{seq.name}: {seq.duration_s:.1f} s at {seq.imu_rate_hz:g} Hz; methods {', '.join(methods)}")
    runs = run_methods(
        seq_file,
        seq,
        methods,
        net=net,
        oracle_sigma_m_s=oracle_sigma_m_s,
        settings=settings,
        init=init,
        seed=seed,
        log=log,
    )
    with atomic_output_dir(out) as work:
        metrics = write_sequence_outputs(work, seq, runs, rerun=rerun)
    return FilterReport(seq.name, out, runs, metrics)
