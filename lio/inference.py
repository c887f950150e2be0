"""Trained velocity networks at inference (top floor): where ``network`` meets ``filter``.

* :class:`LoadedNet`, :func:`load_velocity_net`: a checkpoint or export ready to predict, on torch or
  onnxruntime (:data:`RUNTIMES`), with its stance head where it has one;
* :func:`check_imu_rate`, :func:`check_trained_rate`: the network was trained at the sequence's IMU rate;
* :class:`NetworkSource`: the trained network as the filter's measurement source
  (``filter.sources.MeasurementSource``), so that ``network`` and ``filter`` never import each other.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from lio.calibration import NetworkCalibration
from lio.envelope import MotionEnvelope
from lio.errors import LioError
from lio.zoo import resolve_checkpoint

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

    @property
    def input_frame(self) -> str:
        """The frame of its input windows (``lio.data.windows.INPUT_FRAMES``): ``network`` or ``body``."""
        return str(self.meta.get("input_frame", "network"))

    @property
    def envelope(self) -> MotionEnvelope | None:
        """The training data's motion envelope the checkpoint recorded (None: an older checkpoint)."""
        return MotionEnvelope.from_json(self.meta.get("envelope"))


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

    from network.model_files import VelocityNet, input_channels, load_checkpoint_model, load_exported, metadata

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
        stance = _stance_probability(model, batch_size, input_channels(meta))
    else:
        net, meta = load_exported(path)
    channels = input_channels(meta)

    def predict(imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        imu = _network_input(imu, channels)
        vs, covs = [], []
        # a few windows are latency-bound: one thread avoids intra-op overhead and does not collapse
        # when another process holds the other core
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


def _stance_probability(model: Any, batch_size: int, channels: int = 6) -> Callable[[np.ndarray], np.ndarray] | None:
    """Windows (B, 6, W) -> the stance head's probability per sample (B, W): ``sigmoid`` of each logit,
    repeated over its block of ``W // T'`` samples (a remainder takes the last block's); None for a model
    without a stance head."""
    import torch

    if getattr(model, "stance", None) is None:
        return None

    def stance(imu: np.ndarray) -> np.ndarray:
        x = _network_input(imu, channels)
        parts = []
        with torch.inference_mode():
            for i in range(0, x.shape[0], batch_size):
                parts.append(torch.sigmoid(model(torch.from_numpy(x[i : i + batch_size]))["stance_logit"]).numpy())
        p = np.concatenate(parts).astype(np.float64)
        W, blocks = x.shape[-1], p.shape[1]
        full = np.repeat(p, W // blocks, axis=1)
        return np.concatenate([full, np.repeat(full[:, -1:], W - full.shape[1], axis=1)], axis=1)

    return stance


def _network_input(imu: np.ndarray, channels: int = 6) -> np.ndarray:
    imu = np.ascontiguousarray(imu, dtype=np.float32)
    if imu.ndim != 3 or imu.shape[1] != channels:
        raise LioError(f"network input must be (B, {channels}, W), got {imu.shape}", field="imu")
    return imu


def _joined(vs: list[np.ndarray], covs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    if not vs:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    return np.concatenate(vs).astype(np.float64), np.concatenate(covs).astype(np.float64)


def _load_onnx_net(path: Path, *, batch_size: int, threads: int | None) -> LoadedNet:
    """:func:`load_velocity_net` on onnxruntime: an ``.onnx`` file, or a ``.ckpt`` exported in memory. Batches up
    to :data:`SMALL_BATCH` run on a one-thread session (latency-bound), larger ones on ``threads``."""
    import torch

    from network.export import onnx_bytes, onnx_form
    from network.model_files import input_channels, load_checkpoint_model, metadata, onnx_session

    stance = None
    if path.suffix == ".ckpt":
        model, cfg = load_checkpoint_model(path)
        meta = metadata(cfg, model)
        stance = _stance_probability(
            model, batch_size, input_channels(meta)
        )  # on torch: exports carry the velocity only
        source: Path | bytes = onnx_bytes(onnx_form(model), meta)
    elif path.suffix == ".onnx":
        source = path
    else:
        raise LioError("--runtime onnx runs a training checkpoint (.ckpt) or an ONNX export (.onnx)", path=path)
    small, meta = onnx_session(source, threads=1, where=path)
    large, _ = onnx_session(source, threads=threads or torch.get_num_threads(), where=path)
    channels = input_channels(meta)

    def predict(imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        imu = _network_input(imu, channels)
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


class NetworkSource:
    """The filter's measurement source backed by a trained network (closed loop: the filter
    builds each window from its own orientation and hands it over)."""

    needs_imu = True

    def __init__(self, net: LoadedNet) -> None:
        self.net = net
        self.input_frame = net.input_frame  # the frame of the windows it takes (lio.data.windows.WindowSamples)
        self.calls = 0
        self.stance = net.stance  # the learned stance detector's windows -> probabilities (filter.zupt)

    def __call__(self, t_i_s, t_j_s, imu_n):
        if imu_n is None:
            raise LioError("the network source needs the IMU windows", field="imu_n")
        self.calls += 1
        return self.net.predict(imu_n)
