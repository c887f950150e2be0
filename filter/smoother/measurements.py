"""The network measurements of a smoother run: the requested keyframe pairs, the windows handed to a
source that needs the IMU, and the usable answers (docs/filters_smoother.md, section Measurements)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from filter.smoother.config import SmootherConfig
from filter.smoother.prepare import _Prepared, _sample_orientations
from filter.sources import MeasurementSource, check_source_output, usable_measurements, window_frame
from lio.data.sequence import Sequence
from lio.data.windows import WindowSamples, orientations_at
from lio.status import RunStatus, Status

#: The orientation the windows of a source that needs the IMU are cut on: ``gyro`` (integrated from the
#: initial state, then the solution's: every recording has it) or ``device`` (the recording's own, slerped).
WINDOW_ORIENTATION = "gyro"
#: Measurements per source call (one network batch; bounds the memory of the windows in flight).
SOURCE_BATCH = 2048


@dataclass
class _Measurements:
    """The usable measurements: keyframe pairs ``(i, j)``, durations ``T`` (s), mean velocities ``z``
    (m/s, frame of the yaw at ``i``) and their covariances (scaled by ``meas_cov_scale``)."""

    i: np.ndarray  # keyframe index of the window start
    j: np.ndarray
    T: np.ndarray
    z: np.ndarray  # (M, 3)
    cov: np.ndarray  # (M, 3, 3) already scaled


def _request_pairs(prep: _Prepared, cfg: SmootherConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """Keyframe pairs ``(i, i + window)`` every measurement stride whose span holds no gap sample."""
    L = cfg.window_keyframes
    K = prep.kf.shape[0]
    i = np.arange(0, K - L, cfg.meas_stride_keyframes)
    j = i + L
    a, b = prep.kf[i], prep.kf[j]
    ok = ((b - a) == int(round(cfg.window_s * prep.imu.imu_rate_hz))) & (prep.imu.gap_samples(a, b) == 0)
    return i[ok], j[ok], int(np.sum(~ok))


def _window_orientations(prep: _Prepared, cfg: SmootherConfig, seq: Sequence) -> np.ndarray:
    """R_wb per grid sample for the network windows: gyro-integrated or the device's (slerped)."""
    if WINDOW_ORIENTATION == "device":
        return orientations_at(seq, prep.imu.t_s, "device").as_matrix()
    return _sample_orientations(prep)


def _query_source(
    source: MeasurementSource | None,
    prep: _Prepared,
    cfg: SmootherConfig,
    i: np.ndarray,
    j: np.ndarray,
    R_samples: np.ndarray | None,
    counters: dict[str, int],
) -> tuple[_Measurements, RunStatus | None]:
    """Ask the source for the measurements of the pairs ``(i, j)`` (batches of :data:`SOURCE_BATCH`;
    network-frame windows cut on ``R_samples`` for a source that needs the IMU); returns the usable ones
    (:func:`filter.sources.usable_measurements` of the covariances scaled by ``meas_cov_scale``, which are
    kept symmetrised) and ``None``, or none and a ``SOURCE_ERROR`` status where the source raised or
    answered badly."""
    t_i, t_j = prep.imu.t_s[prep.kf[i]], prep.imu.t_s[prep.kf[j]]
    W = int(round(cfg.window_s * prep.imu.imu_rate_hz))
    samples = None
    if source is not None and source.needs_imu and R_samples is not None:
        samples = WindowSamples.of(R_samples, prep.imu.gyro_rad_s, prep.imu.acc_m_s2, window_frame(source))
    zs, covs = [], []
    empty = _Measurements(np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    if source is None:
        counters["meas_used"] = 0
        return empty, None
    try:
        for s in range(0, i.shape[0], SOURCE_BATCH):
            sl = slice(s, s + SOURCE_BATCH)
            imu_n = None if samples is None else samples.windows(prep.kf[i[sl]], W)
            z, cov = check_source_output(source(t_i[sl], t_j[sl], imu_n), t_i[sl].shape[0])
            zs.append(z)
            covs.append(cov)
    except Exception as exc:  # noqa: BLE001 - any source failure becomes a status
        counters["meas_source_failed"] = int(i.shape[0])
        return empty, RunStatus(Status.SOURCE_ERROR, f"{exc.__class__.__name__}: {exc}")
    if not zs:
        return empty, None
    z, cov = np.concatenate(zs), np.concatenate(covs) * cfg.meas_cov_scale
    keep, c = usable_measurements(z, cov)
    for name in ("meas_nonfinite", "meas_bad_cov", "meas_used"):
        counters[name] = c[name]
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return _Measurements(i[keep], j[keep], (t_j - t_i)[keep], z[keep], cov[keep]), None
