"""What a run returns: the outcome codes of an update, the update logs and :class:`EkfResult`."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from filter.ekf.config import EkfConfig
from lio.geometry import Rotation
from lio.status import RunStatus


class Outcome(IntEnum):
    """What became of one update attempt (:attr:`UpdateLog.outcome`)."""

    ACCEPTED = 0
    GATED = 1
    NONFINITE = 2
    GAP = 3
    PITCH = 4
    BAD_COV = 5


#: Names of :class:`Outcome`, by code.
UPDATE_OUTCOMES = tuple(o.name.lower() for o in Outcome)
_COUNTER_OF = {
    Outcome.ACCEPTED: "accepted",
    Outcome.GATED: "gated",
    Outcome.NONFINITE: "skipped_nonfinite",
    Outcome.GAP: "skipped_gap",
    Outcome.PITCH: "skipped_pitch",
    Outcome.BAD_COV: "skipped_bad_cov",
}


@dataclass
class UpdateLog:
    """One row per update attempt (accepted, gated or skipped; see :class:`Outcome`)."""

    t_s: np.ndarray  # (U,) time of clone j
    t_i_s: np.ndarray  # (U,) time of clone i
    z: np.ndarray  # (U, 3) measured mean velocity, network frame [m/s]
    h: np.ndarray  # (U, 3) predicted
    innovation: np.ndarray  # (U, 3) z - h
    S: np.ndarray  # (U, 3, 3) innovation covariance
    R: np.ndarray  # (U, 3, 3) measurement covariance used (scaled)
    nis: np.ndarray  # (U,) r^T S^-1 r (NaN when skipped before it was computed)
    accepted: np.ndarray  # (U,) bool
    outcome: np.ndarray  # (U,) int8 :class:`Outcome` code


@dataclass
class ZuptLog:
    """One row per zero-velocity update attempt (a clone in stance; docs/architecture.md, section
    Zero-velocity updates)."""

    t_s: np.ndarray  # (Z,) clone time
    v_w_m_s: np.ndarray  # (Z, 3) velocity before the update (the innovation is its negative)
    nis: np.ndarray  # (Z,) NaN when the innovation covariance was not positive definite
    outcome: np.ndarray  # (Z,) int8 :class:`Outcome` code (ACCEPTED, GATED or BAD_COV)

    @property
    def accepted(self) -> np.ndarray:
        return self.outcome == Outcome.ACCEPTED


@dataclass
class EkfResult:
    """Filter output: per-clone state (``update_rate_hz``), per-update log, status and counters.

    ``status``: ``OK``, or ``DIVERGED`` (the run stopped, or a plausibility check of :mod:`filter.health`
    failed; the states estimated until then are returned); ``ok`` is its ``usable``.
    """

    t_s: np.ndarray
    p_w_m: np.ndarray
    v_w_m_s: np.ndarray
    q_wb_xyzw: np.ndarray
    b_g_rad_s: np.ndarray
    b_a_m_s2: np.ndarray
    sigma_p_m: np.ndarray  # (K, 3)
    sigma_yaw_rad: np.ndarray  # (K,)
    sigma_v_m_s: np.ndarray  # (K, 3)
    sigma_theta_rad: np.ndarray  # (K, 3) world-axis rotation-error sigmas
    sigma_b_g_rad_s: np.ndarray
    sigma_b_a_m_s2: np.ndarray
    cov_p_m2: np.ndarray  # (K, 3, 3)
    cov_theta_rad2: np.ndarray  # (K, 3, 3)
    cov_v_m2_s2: np.ndarray  # (K, 3, 3)
    cov15: np.ndarray | None  # (K, 15, 15) with run_ekf(..., log_full_cov=True), else None
    updates: UpdateLog
    status: RunStatus
    counters: dict[str, int]
    init: dict[str, Any]
    config: EkfConfig
    wall_s: float
    zupt: ZuptLog | None = None  # with zero-velocity updates on
    scale_g: np.ndarray | None = None  # (K, 3) gyro scale correction k_g, with config.scale_states
    scale_a: np.ndarray | None = None  # (K, 3) accelerometer scale correction k_a
    sigma_scale_g: np.ndarray | None = None  # (K, 3)
    sigma_scale_a: np.ndarray | None = None  # (K, 3)

    @property
    def ok(self) -> bool:
        """Whether the estimate is usable (:attr:`lio.status.RunStatus.usable`: status ``OK``)."""
        return self.status.usable

    @property
    def R_wb(self) -> np.ndarray:
        return Rotation.from_quat(self.q_wb_xyzw).as_matrix()

    @property
    def realtime_factor(self) -> float:
        span = float(self.t_s[-1] - self.t_s[0]) if self.t_s.size > 1 else 0.0
        return span / self.wall_s if self.wall_s > 0 else float("inf")
