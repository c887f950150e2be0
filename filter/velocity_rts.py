"""A velocity-only Kalman filter + RTS smoother on the network's window velocities (no IMU propagation).

The lightweight fusion baseline of the ablation table (``lio filter --methods network_rts``): it
weights the network's per-window mean velocities by their reported covariances and smooths them,
but never propagates the IMU, so it isolates what the EKF / smoother gain from the inertial model.

State, world frame (docs/architecture.md, section Frames and units): ``x = [p (3), v (3)]``.
Process: constant velocity driven by
white acceleration of (two-sided, per-axis) density ``q = accel_noise_m_s2_sqrthz`` [m/s^2/sqrt(Hz)],
``dp = v dt``, ``dv = a dt``, ``E[a(t) a(s)^T] = q^2 I delta(t - s)``. Exact discretisation over
``dt_k = t_k - t_{k-1}`` (3x3 blocks, ``I = I_3``)::

    F_k = [[I, dt I],        Q_k = q^2 [[dt^3/3 I, dt^2/2 I],
           [0,    I]]                   [dt^2/2 I, dt      I]]

Measurement: window ``k`` (mean velocity over ``[t_k - T/2, t_k + T/2]``, rotated to the world with
the window's first-sample yaw by the pipeline) is taken as the velocity at its centre ``t_k``::

    z_k = H x_k + n_k,   H = [0, I],   n_k ~ N(0, R_k),   R_k = meas_cov_scale * cov_w_k

(the mean over a window equals the centre velocity exactly when the velocity is linear in time
over the window, to O(T^2 * jerk) otherwise).

Filter (:class:`filterpy.kalman.KalmanFilter`), for k = 1 .. K-1::

    x_k^- = F_k x_{k-1},          P_k^- = F_k P_{k-1} F_k^T + Q_k
    S_k = H P_k^- H^T + R_k,      K_k = P_k^- H^T S_k^-1
    x_k = x_k^- + K_k (z_k - H x_k^-),   P_k = (I - K_k H) P_k^- (I - K_k H)^T + K_k R_k K_k^T

and the Rauch-Tung-Striebel pass (``KalmanFilter.rts_smoother``), for k = K-2 .. 0::

    C_k = P_k F_{k+1}^T (P_{k+1}^-)^-1
    x_k^s = x_k + C_k (x_{k+1}^s - F_{k+1} x_k),   P_k^s = P_k + C_k (P_{k+1}^s - P_{k+1}^-) C_k^T

Start: ``x_0 = [p0, z_0]``, ``P_0 = diag(init_sigma_p_m^2 I, R_0)`` -- the position from the caller
(the pipeline: ground truth at the first window centre, as network-only integration does) and the
velocity from the first measurement, so window 0 is not used twice.

Defaults. ``accel_noise_m_s2_sqrthz = 0.3`` is chosen for walking: the 1 s window mean velocity of a
pedestrian (the per-step surge and sway are averaged out by the window) wanders like a velocity
random walk of about 0.3 m/s per sqrt(s) between starts, stops and turns. On simulated walks
(``lio.data.simulator``, 3 x 300 s, window noise of 0.05-0.3 m/s per axis correlated over the 1 s
window, ``meas_cov_scale = 10``) q = 0.2-0.3 gave the lowest smoothed-velocity RMSE (at 0.3: 7, 15 and 39 %
below the raw windows' at 0.05, 0.1 and 0.3 m/s), 0.3 within 5 % of the best at each noise level.
The position error there barely moved (ATE within 0.5 % of plain integration): with a constant
covariance the smoother removes fast velocity noise, whose integral is small, and cannot remove the
slow, window-correlated part that makes the drift. What this baseline adds over network-only
integration comes from weighting windows by their time-varying covariances.
``meas_cov_scale = 10`` is the EKF's (TLIO's) factor for windows overlapping by 95 % (1 s windows
every 0.05 s), whose errors are strongly correlated while the filter treats them as independent;
with independent measurements (the tests, an oracle) use 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lio.config import NonNegativeFloat, PositiveFloat, lio_config
from lio.errors import LioError
from lio.status import OK, RunStatus
from lio.trajectory import Trajectory

__all__ = ["VelocityRtsConfig", "VelocityRtsResult", "run_velocity_rts", "transition", "process_noise"]


@lio_config
class VelocityRtsConfig:
    """Settings of the velocity Kalman filter + RTS smoother (YAML section ``velocity_rts:``). SI units."""

    accel_noise_m_s2_sqrthz: PositiveFloat = 0.3
    """q: white-acceleration density per axis [m/s^2/sqrt(Hz)] (walking; see the module docstring)."""
    meas_cov_scale: PositiveFloat = 10.0
    """R = scale x the network's world-frame covariance (10: overlapping windows, as the EKF)."""
    min_meas_sigma_m_s: NonNegativeFloat = 1e-3
    """Floor on the per-axis measurement sigma (after scaling), as the EKF's."""
    init_sigma_p_m: NonNegativeFloat = 1e-3
    """1-sigma of the start position (given, e.g. ground truth)."""


@dataclass(frozen=True)
class VelocityRtsResult:
    """Filtered and RTS-smoothed states at the measurement times (world frame).

    ``x = [p (3), v (3)]``; ``P`` its 6x6 covariance. ``innovation`` / ``S`` / ``nis`` belong to the
    filter's update at each time (row 0, the initialisation, is NaN).
    """

    t_s: np.ndarray  # (K,) measurement times (window centres)
    z_w_m_s: np.ndarray  # (K, 3) measured velocity
    R_w: np.ndarray  # (K, 3, 3) measurement covariance used (scaled, floored)
    x_filt: np.ndarray  # (K, 6) filtered mean
    P_filt: np.ndarray  # (K, 6, 6)
    x_pred: np.ndarray  # (K, 6) predicted mean (row 0 = x_filt[0])
    P_pred: np.ndarray  # (K, 6, 6)
    x_smooth: np.ndarray  # (K, 6) RTS-smoothed mean
    P_smooth: np.ndarray  # (K, 6, 6)
    innovation: np.ndarray  # (K, 3) z - H x^-
    S: np.ndarray  # (K, 3, 3) innovation covariance
    nis: np.ndarray  # (K,) innovation^T S^-1 innovation
    config: VelocityRtsConfig
    status: RunStatus  # bad input raises; a run that ends is ok

    @property
    def p_smooth_w_m(self) -> np.ndarray:
        return self.x_smooth[:, :3]

    @property
    def v_smooth_w_m_s(self) -> np.ndarray:
        return self.x_smooth[:, 3:]

    @property
    def v_filt_w_m_s(self) -> np.ndarray:
        return self.x_filt[:, 3:]

    @property
    def sigma_p_smooth_m(self) -> np.ndarray:
        """(K, 3) 1-sigma of the smoothed position."""
        return np.sqrt(np.clip(np.diagonal(self.P_smooth[:, :3, :3], axis1=1, axis2=2), 0.0, None))

    @property
    def sigma_v_smooth_m_s(self) -> np.ndarray:
        """(K, 3) 1-sigma of the smoothed velocity."""
        return np.sqrt(np.clip(np.diagonal(self.P_smooth[:, 3:, 3:], axis1=1, axis2=2), 0.0, None))

    def trajectory(self, smoothed: bool = True) -> Trajectory:
        """Position-only trajectory (orientation unknown: identity), smoothed or filtered."""
        x = self.x_smooth if smoothed else self.x_filt
        return Trajectory(self.t_s, x[:, :3])


def transition(dt_s: float) -> np.ndarray:
    """F of the constant-velocity model over ``dt_s`` (6x6)."""
    F = np.eye(6)
    F[:3, 3:] = dt_s * np.eye(3)
    return F


def process_noise(dt_s: float, q_m_s2_sqrthz: float) -> np.ndarray:
    """Q of white acceleration of density ``q`` integrated exactly over ``dt_s`` (6x6)."""
    i3 = np.eye(3)
    q2 = q_m_s2_sqrthz**2
    return q2 * np.block([[dt_s**3 / 3.0 * i3, dt_s**2 / 2.0 * i3], [dt_s**2 / 2.0 * i3, dt_s * i3]])


def _check_inputs(t_s, v_w_m_s, cov_w, p0_w_m):
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    v = np.asarray(v_w_m_s, dtype=np.float64)
    c = np.asarray(cov_w, dtype=np.float64)
    p0 = np.asarray(p0_w_m, dtype=np.float64).reshape(-1)
    k = t.shape[0]
    if k < 1:
        raise LioError("no measurements", field="t_s")
    if v.shape != (k, 3):
        raise LioError(f"shape {v.shape}, expected ({k}, 3)", field="v_w_m_s")
    if c.shape != (k, 3, 3):
        raise LioError(f"shape {c.shape}, expected ({k}, 3, 3)", field="cov_w")
    if p0.shape != (3,):
        raise LioError(f"shape {p0.shape}, expected (3,)", field="p0_w_m")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v)) and np.all(np.isfinite(c)) and np.all(np.isfinite(p0))):
        raise LioError("non-finite time, velocity, covariance or start position", field="v_w_m_s")
    if k > 1 and np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0)) + 1
        raise LioError(f"times must strictly increase (row {i}: {t[i - 1]:.6f} -> {t[i]:.6f})", field="t_s")
    return t, v, c, p0


def _measurement_cov(cov_w: np.ndarray, cfg: VelocityRtsConfig) -> np.ndarray:
    """``meas_cov_scale * cov`` symmetrised, with the per-axis sigma floored at ``min_meas_sigma_m_s``.

    A covariance with a negative eigenvalue (a broken network head) is an error, not floored away.
    """
    R = cfg.meas_cov_scale * 0.5 * (cov_w + np.swapaxes(cov_w, 1, 2))

    def check(R, what):
        ev = np.linalg.eigvalsh(R)
        bad = ev[:, 0] < -1e-12 * np.maximum(1.0, ev[:, -1]) if what == "semi-definite" else ev[:, 0] <= 0
        if np.any(bad):
            i = int(np.argmax(bad))
            raise LioError(
                f"measurement covariance {i} is not positive {what} (eigenvalue {ev[i, 0]:.3g})", field="cov_w"
            )

    check(R, "semi-definite")
    floor = cfg.min_meas_sigma_m_s**2
    d = np.diagonal(R, axis1=1, axis2=2)
    R = R + np.einsum("ki,ij->kij", np.clip(floor - d, 0.0, None), np.eye(3))
    check(R, "definite")
    return R


def run_velocity_rts(
    t_s: np.ndarray, v_w_m_s: np.ndarray, cov_w: np.ndarray, p0_w_m: np.ndarray, config: VelocityRtsConfig | None = None
) -> VelocityRtsResult:
    """Filter and RTS-smooth world-frame velocity measurements (see the module docstring).

    ``t_s`` (K,) strictly increasing measurement times, ``v_w_m_s`` (K, 3) measured velocities,
    ``cov_w`` (K, 3, 3) their reported covariances, ``p0_w_m`` (3,) the position at ``t_s[0]``.
    """
    from filterpy.kalman import KalmanFilter

    cfg = config or VelocityRtsConfig()
    t, z, cov, p0 = _check_inputs(t_s, v_w_m_s, cov_w, p0_w_m)
    R = _measurement_cov(cov, cfg)
    k_n = t.shape[0]
    H = np.hstack([np.zeros((3, 3)), np.eye(3)])

    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.H = H
    kf.x = np.concatenate([p0, z[0]])[:, None]
    P0 = np.zeros((6, 6))
    P0[:3, :3] = cfg.init_sigma_p_m**2 * np.eye(3)
    P0[3:, 3:] = R[0]
    kf.P = P0

    x_f = np.empty((k_n, 6))
    P_f = np.empty((k_n, 6, 6))
    x_p = np.empty((k_n, 6))
    P_p = np.empty((k_n, 6, 6))
    innov = np.full((k_n, 3), np.nan)
    S = np.full((k_n, 3, 3), np.nan)
    nis = np.full(k_n, np.nan)
    Fs = np.empty((k_n, 6, 6))
    Qs = np.empty((k_n, 6, 6))
    Fs[0], Qs[0] = np.eye(6), np.zeros((6, 6))  # unused by the smoother (it reads F_{k+1}, Q_{k+1})
    x_f[0] = x_p[0] = kf.x[:, 0]
    P_f[0] = P_p[0] = kf.P
    for k in range(1, k_n):
        dt = t[k] - t[k - 1]
        Fs[k] = transition(dt)
        Qs[k] = process_noise(dt, cfg.accel_noise_m_s2_sqrthz)
        kf.predict(F=Fs[k], Q=Qs[k])
        x_p[k], P_p[k] = kf.x[:, 0], kf.P
        kf.update(z[k][:, None], R=R[k])  # Joseph-form covariance update
        innov[k], S[k] = kf.y[:, 0], kf.S
        nis[k] = float(innov[k] @ np.linalg.solve(S[k], innov[k]))
        x_f[k], P_f[k] = kf.x[:, 0], kf.P
    if k_n > 1:
        x_s, P_s, _, _ = kf.rts_smoother(x_f, P_f, Fs=Fs, Qs=Qs)
    else:
        x_s, P_s = x_f.copy(), P_f.copy()
    P_s = 0.5 * (P_s + np.swapaxes(P_s, 1, 2))
    return VelocityRtsResult(t, z, R, x_f, P_f, x_p, P_p, x_s, P_s, innov, S, nis, cfg, OK)
