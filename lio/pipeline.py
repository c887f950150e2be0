"""Running estimators on a sequence: the network alone, the EKF and the smoother (top floor).

This is where ``network`` meets ``filter``: :class:`NetworkSource` wraps a trained model as the
filter's measurement source (``filter.sources.MeasurementSource``), so the two packages never
import each other.

Network-only (the IONext paper's protocol): cut the sequence into 1 s windows every
``stride`` samples with an orientation source (ground truth or the device's own), predict each
window's mean velocity in its local gravity-aligned frame, rotate it back to the world with the
window's first-sample yaw, stamp it at the window centre and integrate (trapezoid) from the
ground-truth position at the first centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import rot_z
from lio.trajectory import Trajectory, integrate_velocity

#: ``imu (B, 6, W) float32 -> (v_mean (B, 3), cov (B, 3, 3))`` in the network frame.
VelocityFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class LoadedNet:
    """A trained velocity network ready for inference, with what it was trained on."""

    predict: VelocityFn
    meta: dict[str, Any]
    path: Path

    @property
    def window_samples(self) -> int:
        return int(self.meta.get("window_samples", 200))

    @property
    def imu_rate_hz(self) -> float:
        return float(self.meta.get("imu_rate_hz", 200.0))


def load_velocity_net(path: str | Path, *, batch_size: int = 512, threads: int | None = None) -> LoadedNet:
    """Load a training checkpoint (``.ckpt``) or an exported TorchScript file (``.pt``)."""
    import torch

    from network.export import VelocityNet, load_checkpoint_model, load_torchscript, metadata

    path = Path(path)
    if threads is not None:
        torch.set_num_threads(threads)
    if path.suffix == ".ckpt":
        model, cfg = load_checkpoint_model(path)
        net, meta = VelocityNet(model).eval(), metadata(cfg, model)
    else:
        net, meta = load_torchscript(path)

    def predict(imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        imu = np.asarray(imu, dtype=np.float32)
        if imu.ndim != 3 or imu.shape[1] != 6:
            raise LioError(f"network input must be (B, 6, W), got {imu.shape}", field="imu")
        vs, covs = [], []
        with torch.inference_mode():
            for i in range(0, imu.shape[0], batch_size):
                v, c = net(torch.from_numpy(imu[i : i + batch_size]))
                vs.append(v.numpy().astype(np.float64))
                covs.append(c.numpy().astype(np.float64))
        if not vs:
            return np.zeros((0, 3)), np.zeros((0, 3, 3))
        return np.concatenate(vs), np.concatenate(covs)

    return LoadedNet(predict, meta, path)


class NetworkSource:
    """The filter's measurement source backed by a trained network (closed loop: the filter
    builds each window from its own orientation and hands it over)."""

    needs_imu = True

    def __init__(self, net: LoadedNet) -> None:
        self.net = net
        self.calls = 0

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


def network_only(seq_file: Path, seq: Sequence, net: LoadedNet, *, orientation_source: str = "gt",
                 stride_samples: int = 10, cache_dir: Path | None = None) -> NetworkOnlyResult:
    """The paper's protocol: integrate the network's window mean velocities (see module docstring).

    ``seq`` is the sequence read from ``seq_file`` (windows are cut from the file, memory-mapped).
    """
    import tempfile

    from lio.data.windows import WindowConfig, WindowDataset

    if abs(seq.imu_rate_hz - net.imu_rate_hz) > 1e-6:
        raise LioError(f"sequence IMU rate {seq.imu_rate_hz:g} Hz differs from the network's {net.imu_rate_hz:g} Hz "
                       "(convert with --rate)", path=seq.name, field="imu_rate_hz")
    if seq.gt is None:
        raise LioError("network-only integration starts from the ground-truth position; this sequence has none",
                       path=seq.name, field="gt")
    window_s = net.window_samples / net.imu_rate_hz
    with tempfile.TemporaryDirectory() as tmp:
        ds = WindowDataset([seq_file], WindowConfig(window_s=window_s, stride_samples=stride_samples,
                                             orientation_source=orientation_source),
                           cache_dir=cache_dir or Path(tmp) / "cache")
        b = ds.__getitems__(np.arange(len(ds)))
    v_n, cov_n = net.predict(b["imu"])
    Rz = rot_z(b["yaw0"])
    v_w = np.einsum("bij,bj->bi", Rz, v_n)
    cov_w = Rz @ cov_n @ np.swapaxes(Rz, 1, 2)
    v_true = np.einsum("bij,bj->bi", Rz, b["v_mean"].astype(np.float64))
    t_c = seq.imu.t_s[b["start"]] + 0.5 * window_s
    p0 = np.array([np.interp(t_c[0], seq.gt.t_s, seq.gt.p_w_m[:, k]) for k in range(3)])
    traj = integrate_velocity(t_c, v_w, p0)
    return NetworkOnlyResult(traj, t_c, v_w, cov_w, v_true)
