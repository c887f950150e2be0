"""Resampling raw IMU streams onto the uniform grid the canonical format requires."""

from __future__ import annotations

import numpy as np

from lio.data.sequence import check_time
from lio.errors import LioError
from lio.geometry import interpolate_rotations, normalize_quat_xyzw

#: A step longer than this many nominal periods is recorded as a gap.
GAP_FACTOR = 5.0
#: Gaps at least this long [s] that the resampler fills by interpolation are reported (warning, notes) ...
WARN_GAP_S = 1.0
#: ... and ``lio convert`` refuses a recording with a longer one unless ``--max-gap`` allows it [s].
MAX_GAP_S = 5.0


def estimate_rate_hz(t_s: np.ndarray) -> float:
    """Median sampling rate of a timestamp vector."""
    return float(1.0 / np.median(np.diff(t_s)))


def check_rate_hz(imu_rate_hz: float, field: str = "imu_rate_hz") -> float:
    """The target IMU rate as a float; :class:`LioError` unless it is a finite number > 0 [Hz]."""
    try:
        rate = float(imu_rate_hz)
    except (TypeError, ValueError):
        raise LioError(f"must be a number [Hz], got {imu_rate_hz!r}", field=field) from None
    if not (np.isfinite(rate) and rate > 0):
        raise LioError(f"the IMU rate must be a finite number > 0 Hz, got {rate:g}", field=field)
    return rate


def long_gaps(gaps: list[tuple[float, float]], min_s: float = WARN_GAP_S) -> list[tuple[float, float]]:
    """The gaps ``(t_before, t_after)`` of :func:`find_gaps` lasting at least ``min_s`` seconds."""
    return [(a, b) for a, b in gaps if b - a >= min_s]


def find_gaps(t_s: np.ndarray, nominal_rate_hz: float) -> list[tuple[float, float]]:
    """Intervals ``(t_before, t_after)`` where consecutive samples are more than
    ``GAP_FACTOR`` nominal periods apart."""
    d = np.diff(t_s)
    idx = np.nonzero(d > GAP_FACTOR / nominal_rate_hz)[0]
    return [(float(t_s[i]), float(t_s[i + 1])) for i in idx]


def resample_imu(
    t_s: np.ndarray,
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    imu_rate_hz: float,
    *,
    path: str | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Resample body-frame IMU to ``imu_rate_hz`` on ``t0 + k / rate``.

    Raw timestamps must be strictly increasing (duplicates and reversals are an error,
    not something to sort away). When the source rate is well above the target, a
    zero-phase 4th-order Butterworth low-pass at 0.4 x target rate is applied first
    (anti-aliasing); then linear interpolation. Returns ``(t, gyro, acc, info)`` with
    ``info`` = ``{"original_rate_hz", "imu_gaps_s"}`` for the file's attributes.
    """
    check_rate_hz(imu_rate_hz)
    t = check_time(np.asarray(t_s, dtype=float), "imu timestamps", path)
    gyro = np.asarray(gyro_rad_s, dtype=float)
    acc = np.asarray(acc_m_s2, dtype=float)
    for name, arr in (("gyroscope", gyro), ("accelerometer", acc)):
        if arr.shape != (t.shape[0], 3):
            raise LioError(f"shape {arr.shape}, expected ({t.shape[0]}, 3)", path=path, field=name)
        if not np.all(np.isfinite(arr)):
            i = int(np.argwhere(~np.isfinite(arr))[0, 0])
            raise LioError(f"non-finite value at sample {i}", path=path, field=name)
    duration = t[-1] - t[0]
    if duration * imu_rate_hz < 2:
        raise LioError(f"only {duration:.3g} s of IMU data", path=path, field="imu timestamps")
    src_rate = estimate_rate_hz(t)
    if src_rate > 1.2 * imu_rate_hz and t.shape[0] > 30:
        from scipy.signal import butter, sosfiltfilt

        sos = butter(4, 0.4 * imu_rate_hz, fs=src_rate, output="sos")
        gyro = sosfiltfilt(sos, gyro, axis=0)
        acc = sosfiltfilt(sos, acc, axis=0)
    n = int(np.floor(duration * imu_rate_hz + 1e-9)) + 1
    t_grid = t[0] + np.arange(n) / imu_rate_hz
    gyro_u = np.stack([np.interp(t_grid, t, gyro[:, k]) for k in range(3)], axis=1)
    acc_u = np.stack([np.interp(t_grid, t, acc[:, k]) for k in range(3)], axis=1)
    info = {"original_rate_hz": round(src_rate, 3), "imu_gaps_s": find_gaps(t, src_rate)}
    return t_grid, gyro_u, acc_u, info


def resample_orientation(
    t_query_s: np.ndarray, t_s: np.ndarray, q_xyzw: np.ndarray, *, where: str, path: str | None = None
) -> np.ndarray:
    """Slerp (M, 4) orientations onto ``t_query_s``; returns (len(t_query_s), 4) ``q_xyzw``."""
    q = normalize_quat_xyzw(q_xyzw, where=where, path=path)
    return interpolate_rotations(t_query_s, t_s, q).as_quat()


def resample_labels(t_query_s: np.ndarray, t_s: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Boolean labels (M,) on ``t_s`` (M >= 2, increasing) onto ``t_query_s`` by the nearest sample
    (ties to the earlier one)."""
    t_s = np.asarray(t_s, dtype=float)
    t_q = np.asarray(t_query_s, dtype=float)
    j = np.clip(np.searchsorted(t_s, t_q), 1, t_s.shape[0] - 1)
    earlier = np.abs(t_q - t_s[j - 1]) <= np.abs(t_s[j] - t_q)
    return np.asarray(labels, dtype=bool)[np.where(earlier, j - 1, j)]
