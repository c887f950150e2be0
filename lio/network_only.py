"""The network-only estimators (top floor): the network's window velocities integrated, no IMU propagation.

* :class:`NetworkOnlyResult`: the trajectory and the per-window predictions behind it (predictions an
  estimator may not use, :func:`filter.sources.usable_measurements`, are skipped and counted);
* :func:`network_only`: the IONext paper's protocol: 1 s windows cut with the ground-truth (or device)
  orientation, each prediction rotated to the world with its window's first-sample yaw, stamped at the
  window centre and integrated from the ground-truth position at the first centre;
* :func:`network_only_on_attitude`: the same with the windows cut on an estimator's own attitude;
* :func:`source_only_trajectory`: a measurement source's (the oracle's) 1 s mean velocities, rotated with
  the ground-truth yaw and summed (``cumsum(v dt)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from filter.sources import MeasurementSource, usable_measurements
from lio.data.sequence import Sequence
from lio.data.windows import OrientationSource
from lio.errors import LioError
from lio.geometry import interpolate_rotations, rot_z, yaw_rad
from lio.inference import LoadedNet, check_imu_rate
from lio.status import OK, RunStatus
from lio.trajectory import Trajectory, integrate_velocity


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
    status: RunStatus = OK  # the integration either ends (ok) or raises

    def errors_n(self) -> tuple[np.ndarray, np.ndarray]:
        """Network-frame errors ``v - v_true`` (K, 3) and covariances (K, 3, 3) of the used windows."""
        if self.v_n_m_s is None or self.cov_n is None or self.v_true_n_m_s is None:
            raise LioError("these network predictions carry no network-frame targets", field="v_true_n_m_s")
        return self.v_n_m_s - self.v_true_n_m_s, self.cov_n


def network_only(
    seq_file: Path,
    seq: Sequence,
    net: LoadedNet,
    *,
    orientation_source: OrientationSource = "gt",
    stride_samples: int = 10,
    cache_dir: Path | None = None,
) -> NetworkOnlyResult:
    """The paper's protocol: integrate the network's window mean velocities (module docstring).

    ``seq`` is the sequence read from ``seq_file`` (windows are cut from the file, memory-mapped).
    A window whose prediction is unusable (:func:`usable_measurements`) is skipped and counted; the
    integration bridges it (trapezoid between its neighbours) and the result holds the used windows only.
    """
    import tempfile

    from lio.data.windows import WindowConfig, WindowDataset

    check_imu_rate(net, seq.imu_rate_hz, seq_file)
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
            WindowConfig(
                window_s=window_s,
                stride_samples=stride_samples,
                orientation_source=orientation_source,
                input_frame=net.input_frame,  # type: ignore[arg-type]
            ),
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
    from lio.data.windows import WindowSamples

    check_imu_rate(net, seq.imu_rate_hz, Path(seq.name))
    t = np.asarray(seq.imu.t_s, dtype=float)
    W = int(net.window_samples)
    inside = np.nonzero((t >= t_att_s[0] - 1e-9) & (t <= t_att_s[-1] + 1e-9))[0]
    if inside.size < W + 1:
        raise LioError("the attitude covers less than one network window", path=seq.name, field="attitude")
    k0, k1 = int(inside[0]), int(inside[-1])
    rot = interpolate_rotations(t[k0 : k1 + 1], t_att_s, q_wb_xyzw)
    samples = WindowSamples.of(rot, seq.imu.gyro_rad_s[k0 : k1 + 1], seq.imu.acc_m_s2[k0 : k1 + 1], net.input_frame)
    yaw = samples.yaw
    starts = np.arange(0, k1 - k0 + 2 - W, int(stride_samples))
    x = samples.windows(starts, W)
    t_c = t[k0 + starts] + 0.5 * W / net.imu_rate_hz
    return _integrate_predictions(seq, net, x, yaw[starts], t_c, None)


def source_only_trajectory(seq: Sequence, source: MeasurementSource) -> Trajectory:
    """The positions of a source that needs no IMU windows (the oracle) alone: its mean velocities over
    consecutive 1 s windows from the first IMU sample, rotated to the world with the ground-truth yaw at
    each window's start and held over the window (``p = p_gt(0) + sum_k v_k dt``)."""
    if seq.gt is None:
        raise LioError("source-only integration needs the ground-truth yaw; this sequence has none", field="gt")
    t0 = float(seq.imu.t_s[0])
    t_i = t0 + np.arange(0.0, seq.duration_s - 1.0 + 1e-9, 1.0)
    z, _ = source(t_i, t_i + 1.0, None)
    psi = yaw_rad(interpolate_rotations(t_i, seq.gt.t_s, seq.gt.q_wb_xyzw).as_matrix())
    v_w = np.einsum("bij,bj->bi", rot_z(psi), z)
    return integrate_velocity(t_i + 1.0, v_w, seq.gt.p_w_m[0], t0_s=t0, scheme="hold")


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
    return NetworkOnlyResult(traj, t_c, v_w, cov_w, v_true_w, counters, v_n, cov_n, v_true, status=OK)
