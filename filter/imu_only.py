"""Pure strapdown integration of the IMU from one initial state: the ``imu_only`` sanity baseline.

What the IMU alone gives: the EKF's start without a single measurement update. The nominal state
``R_wb, v_w, p_w`` is propagated over every sample by :func:`filter.strapdown.propagate_nominal` (the
one strapdown integrator: the gyro's cubic step integrals and coning term, trapezoidal specific
force) from :func:`filter.frontend.initial_state`'s ``gt`` start (the ground-truth pose and velocity at
the first IMU grid sample inside the ground truth). The biases are that start's nominal values, held
constant: the gyro's from an initial rest when one is detected (``init.bias_from_rest``), else the
configured ``init.b_g_rad_s``; ``init.b_a_m_s2`` (both zero by default). No covariance, no updates.

Across an IMU gap (:mod:`filter.frontend`: samples that are not integrated) the attitude and the
velocity are held and the position moves at that velocity (the mean of the EKF's constant-velocity
gap model); the counter ``imu_only_gap_steps`` counts those steps.

The error grows without bound (an attitude error tilts gravity into the horizontal: position error
~ ``g t^2 / 2`` times the tilt), so positions may be huge: that is the baseline's point, and its
status is ok. Were the state to turn non-finite (finite inputs keep it finite; a guard), the
trajectory ends at the last finite sample and the status is ``diverged at t=...: non-finite state``.
The poses are returned every ``output_rate_hz`` (the estimator passes the EKF's clone rate) and at
the last sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from filter.frontend import ImuConfig, ImuStream, InitConfig, InitialState, initial_state, mask_runs, prepare_imu
from filter.strapdown import propagate_nominal
from lio.data.sequence import Sequence
from lio.geometry import Rotation
from lio.status import OK, RunStatus, Status
from lio.trajectory import Trajectory

__all__ = ["ImuOnlyResult", "dead_reckon", "run_imu_only"]


@dataclass
class ImuOnlyResult:
    """The strapdown states at the output times (world frame) and how the run ended."""

    t_s: np.ndarray  # (K,)
    R_wb: np.ndarray  # (K, 3, 3)
    v_w_m_s: np.ndarray  # (K, 3)
    p_w_m: np.ndarray  # (K, 3)
    status: RunStatus
    counters: dict[str, int] = field(default_factory=dict)
    init: dict[str, Any] = field(default_factory=dict)  # the initial state's info (filter.frontend.InitialState)

    def trajectory(self) -> Trajectory:
        return Trajectory(self.t_s, self.p_w_m, Rotation.from_matrix(self.R_wb).as_quat())


def dead_reckon(imu: ImuStream, x0: InitialState, g_m_s2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``R`` (n, 3, 3), ``v``, ``p`` (n, 3) at the grid samples ``x0.k0 ..`` by
    :func:`filter.strapdown.propagate_nominal` over every run of steps outside gaps (a step touching a
    gap sample holds attitude and velocity and moves the position at that velocity), and the number of
    such gap steps."""
    k0, dt = x0.k0, imu.dt_s
    n = len(imu.t_s) - k0
    R, v, p = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3))
    R[0], v[0], p[0] = x0.R_wb, x0.v_w_m_s, x0.p_w_m
    gap = imu.gap[k0:]
    step_gap = gap[:-1] | gap[1:]  # (n - 1,)
    starts, ends = mask_runs(~step_gap)  # runs of integrable steps [a, b): samples a .. b
    k = 0
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        _hold(R, v, p, k, a, dt)
        s = slice(k0 + a, k0 + b + 1)
        R[a : b + 1], v[a : b + 1], p[a : b + 1] = propagate_nominal(
            R[a],
            v[a],
            p[a],
            imu.gyro_rad_s[s],
            imu.acc_m_s2[s],
            dt,
            x0.b_g_rad_s,
            x0.b_a_m_s2,
            g_m_s2,
            imu.omega_int[k0 + a : k0 + b],
        )
        k = b
    _hold(R, v, p, k, n - 1, dt)
    return R, v, p, int(np.count_nonzero(step_gap))


def _hold(R: np.ndarray, v: np.ndarray, p: np.ndarray, a: int, b: int, dt: float) -> None:
    """Samples ``a+1 .. b`` from sample ``a`` at constant attitude and velocity (across a gap)."""
    if b <= a:
        return
    R[a + 1 : b + 1] = R[a]
    v[a + 1 : b + 1] = v[a]
    p[a + 1 : b + 1] = p[a] + v[a] * dt * np.arange(1, b - a + 1)[:, None]


def run_imu_only(
    seq: Sequence, imu_cfg: ImuConfig = ImuConfig(), init_cfg: InitConfig = InitConfig(), output_rate_hz: float = 20.0
) -> ImuOnlyResult:
    """The IMU of ``seq`` integrated alone from the ground-truth start (see the module docstring);
    ``imu_cfg`` / ``init_cfg`` are the EKF's sections ``imu`` and ``init``."""
    imu = prepare_imu(seq, imu_cfg)
    x0 = initial_state(seq, imu, "gt", init_cfg, imu_cfg)
    R, v, p, gap_steps = dead_reckon(imu, x0, imu_cfg.gravity_m_s2)
    t = imu.t_s[x0.k0 :]
    status = OK
    finite = np.isfinite(p).all(axis=1) & np.isfinite(v).all(axis=1) & np.isfinite(R).all(axis=(1, 2))
    if not finite.all():
        bad = int(np.argmin(finite))  # sample 0 (the initial state) is finite
        status = RunStatus(Status.DIVERGED, f"at t={t[bad]:.2f} s: non-finite state; the trajectory ends there")
        t, R, v, p = t[:bad], R[:bad], v[:bad], p[:bad]
    stride = max(1, int(round(imu.imu_rate_hz / output_rate_hz)))
    keep = np.unique(np.append(np.arange(0, len(t), stride), len(t) - 1))
    counters = {**imu.counters, "imu_only_gap_steps": gap_steps}
    return ImuOnlyResult(t[keep], R[keep], v[keep], p[keep], status, counters, dict(x0.info))
