"""Measurement sources: what the filter and smoother see of a network.

A source maps update requests to 1 s mean-velocity measurements in the local gravity-aligned
frame of the request's start (docs/architecture.md, section Network frame)::

    z ~ Rz(psi_i)^T (p(t_j) - p(t_i)) / (t_j - t_i)

with covariance ``cov`` (3x3). Requests are batched, so an open-loop run can ask for every
measurement at once and a closed-loop run for one at a time::

    z (B, 3), cov (B, 3, 3) = source(t_i_s (B,), t_j_s (B,), imu_n (B, 6, W) float32 | None)

``imu_n`` holds the windows the filter built from its own orientation (network frame,
channels [gyro xyz, acc xyz]); sources with ``needs_imu = False`` ignore it, and callers may
pass ``None`` to them. The network source (IONext in the loop) is ``lio.inference.NetworkSource``,
so that ``filter`` never imports ``network``.

What the estimators do with a source's answer: :func:`check_source_output` (all of them: the types and
shapes; bad output is a :class:`LioError`), :func:`usable_measurements` (the smoother, the network-only
estimators: finite, with a positive-definite covariance) and its finiteness test
:func:`finite_measurements` (the EKF, which tests the covariance after scaling and flooring it).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from scipy.spatial.transform import Slerp

from lio.errors import LioError
from lio.geometry import Rotation, interpolate_positions, rot_z, yaw_rad


class MeasurementSource(Protocol):
    needs_imu: bool  # and, optionally, input_frame: the frame of the windows it takes (window_frame)

    def __call__(
        self, t_i_s: np.ndarray, t_j_s: np.ndarray, imu_n: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]: ...


def window_frame(source: object) -> str:
    """The frame of the windows ``source`` takes (``lio.data.windows.INPUT_FRAMES``): its ``input_frame``,
    ``"network"`` for a source that names none."""
    return str(getattr(source, "input_frame", "network"))


def check_source_output(out, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A source's answer ``(z (n, 3), cov (n, 3, 3))`` to ``n`` requests as float arrays; :class:`LioError`
    on anything else (not a pair, not numeric, other shapes)."""
    try:
        z, cov = out
        z, cov = np.asarray(z, dtype=float), np.asarray(cov, dtype=float)
    except (TypeError, ValueError) as exc:
        raise LioError(
            f"measurement source must return a pair of numeric arrays (z, cov), got {type(out).__name__} ({exc})",
            field="source",
        ) from exc
    if z.shape != (n, 3) or cov.shape != (n, 3, 3):
        raise LioError(
            f"measurement source returned z of shape {z.shape} and cov of shape {cov.shape}, "
            f"expected ({n}, 3) and ({n}, 3, 3)",
            field="source",
        )
    return z, cov


def finite_measurements(z: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(B,) mask of the measurements ``z`` (B, 3) whose every entry, and every entry of ``cov`` (B, 3, 3), is finite."""
    return np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))


def usable_measurements(z: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """Which measurements ``z`` (K, 3) with covariances ``cov`` (K, 3, 3) an estimator may use: finite
    (:func:`finite_measurements`), with a positive-definite symmetric part ``(cov + cov^T) / 2`` (smallest
    eigenvalue > 1e-12 x the largest). Returns the (K,) mask and the counters ``meas_requested``,
    ``meas_used``, ``meas_nonfinite``, ``meas_bad_cov``."""
    z, cov = np.asarray(z, dtype=np.float64), np.asarray(cov, dtype=np.float64)
    finite = finite_measurements(z, cov)
    sym = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    eig = np.linalg.eigvalsh(np.where(finite[:, None, None], sym, np.eye(3))) if len(z) else np.zeros((0, 3))
    keep = finite & (eig[:, 0] > 1e-12 * np.maximum(eig[:, -1], 1e-300))
    return keep, {
        "meas_requested": int(len(z)),
        "meas_used": int(keep.sum()),
        "meas_nonfinite": int((~finite).sum()),
        "meas_bad_cov": int((finite & ~keep).sum()),
    }


class OracleSource:
    """Ground-truth mean velocity plus white noise of ``sigma_m_s`` per axis (no network).

    ``z = Rz(psi_i)^T (p(t_j) - p(t_i)) / (t_j - t_i) + n``, ``n ~ N(0, sigma^2 I)`` independent per
    request, with ``psi_i`` the true yaw at ``t_i``; reported ``cov = sigma^2 I``. A generator
    seeded by ``seed`` makes runs repeatable. Used for tests, tuning and ``lio filter --oracle``.
    """

    needs_imu = False
    END_TOLERANCE_S = 0.1

    def __init__(
        self, t_gt_s: np.ndarray, p_gt_w_m: np.ndarray, q_gt_wb_xyzw: np.ndarray, sigma_m_s: float, seed: int = 0
    ) -> None:
        if not (np.isfinite(sigma_m_s) and sigma_m_s > 0):
            raise LioError(f"oracle sigma must be a finite number > 0 m/s, got {sigma_m_s}", field="--oracle")
        self.t_gt_s = np.asarray(t_gt_s, dtype=float)
        self.p_gt_w_m = np.asarray(p_gt_w_m, dtype=float)
        self.q_gt_wb_xyzw = np.asarray(q_gt_wb_xyzw, dtype=float)
        self.sigma_m_s = float(sigma_m_s)
        self.rng = np.random.default_rng(seed)
        self._slerp = Slerp(self.t_gt_s, Rotation.from_quat(self.q_gt_wb_xyzw))  # built once: calls are many

    def mean_velocity(self, t_i_s: np.ndarray, t_j_s: np.ndarray) -> np.ndarray:
        """Noise-free ``Rz(psi_i)^T (p(t_j) - p(t_i)) / (t_j - t_i)``, (B, 3)."""
        t_i, t_j = np.atleast_1d(t_i_s).astype(float), np.atleast_1d(t_j_s).astype(float)
        # ground truth at a lower rate than the IMU may end a fraction of its period early: allow
        # (and clamp) requests within END_TOLERANCE_S of the span
        lo, hi = self.t_gt_s[0] - self.END_TOLERANCE_S, self.t_gt_s[-1] + self.END_TOLERANCE_S
        if np.any(t_i < lo) or np.any(t_j > hi):
            bad = np.concatenate([t_i[t_i < lo], t_j[t_j > hi]])[0]
            raise LioError(
                f"needs ground truth over every velocity window, but t = {bad:.3f} s is outside the ground-truth "
                f"time span [{self.t_gt_s[0]:.3f}, {self.t_gt_s[-1]:.3f}] s; use --checkpoint on this sequence",
                field="--oracle",
            )
        dp = interpolate_positions(t_j, self.t_gt_s, self.p_gt_w_m) - interpolate_positions(
            t_i, self.t_gt_s, self.p_gt_w_m
        )
        psi = yaw_rad(self._slerp(np.clip(t_i, self.t_gt_s[0], self.t_gt_s[-1])).as_matrix())
        return np.einsum("bji,bj->bi", rot_z(psi), dp) / (t_j - t_i)[:, None]

    def __call__(self, t_i_s, t_j_s, imu_n=None):
        v = self.mean_velocity(t_i_s, t_j_s)
        z = v + self.rng.normal(0.0, self.sigma_m_s, size=v.shape)
        cov = np.broadcast_to(self.sigma_m_s**2 * np.eye(3), (v.shape[0], 3, 3)).copy()
        return z, cov
