"""TLIO-style error-state EKF with stochastic cloning, fed by a 1 s mean-velocity measurement source.

The filter (:class:`ErrorStateEkf`) holds the nominal state ``R_wb, v_w, p_w, b_g, b_a``, a ring of
pose clones and the error covariance; each step is one short method with its equations:
:meth:`~ErrorStateEkf.propagate` (one preintegrated IMU interval), :meth:`~ErrorStateEkf.clone`,
:meth:`~ErrorStateEkf.update` (any measurement ``r = z - h(x)``, Jacobian ``H`` on a few error
columns, Joseph form, chi-square gate) and :meth:`~ErrorStateEkf.inject`. :func:`run_ekf` drives it over
a sequence: the IMU front end (:mod:`filter.frontend`), chunked preintegration (:class:`_Propagator`),
the network measurement schedule (:class:`_OpenLoopMeasurements`, :class:`_ClosedLoopMeasurements`),
gating (:class:`Gate`), divergence monitoring (:class:`DivergenceMonitor`) and the logs (:class:`_Log`).
The per-interval algebra runs in small numba kernels (``@njit(cache=True)``: compiled once per machine
and cached next to the module), each called by the method whose equations it implements.

Error coordinates (docs/architecture.md, section Error-state coordinates)
-----------------------------------------------------------------------
Rotation error global / left, ``R = Exp(dtheta) R_hat`` (TLIO's); velocity and position errors in
*right-invariant* coordinates (SE_2(3), Barrau & Bonnabel)::

    xi_v = dv + [v_hat]x dtheta,   xi_p = dp + [p_hat]x dtheta   (clones: xi_pc = dp_c + [p_c]x dtheta_c)

i.e. ``[dtheta, xi_v, xi_p, db_g, db_a]`` (15; 21 with the optional scale-factor corrections
``dk_g, dk_a``, docs/architecture.md, section Scale-factor states) + ``(dtheta_c, xi_pc)`` per clone. Global yaw and
translation are unobservable from velocity measurements; in additive coordinates their direction
depends on the estimate, so every update lets the linearised filter "learn" yaw it cannot know (on the
simulator with a matched IMU model and the oracle, 20 runs x 60 s: NEES position 7.7 for 3 expected,
yaw 2.4 for 1); in invariant coordinates the navigation block of the transition is state-independent,
the measurement Jacobian annihilates the global yaw direction and the filter is consistent
(``tests/test_ekf.py``). Everything reported (``EkfResult`` covariances, ``InitialState.P``) is in
ordinary additive errors; the conversion is exact to first order.

Clones live in a ring of ``N = window_s * update_rate_hz + 1`` (21) slots, so the covariance is a
fixed 141x141 array: cloning into slot ``j mod N`` overwrites clone ``j - N``, which *is* its
marginalisation. Clone ``i = j - 20`` is used by the update at clone ``j`` and never again.

Measurement (docs/architecture.md, section Measurement model)
------------------------------------------------------------
Between clone ``i`` (``T = window_s`` before) and the newest clone ``j`` (:func:`measurement_model`)::

    h = Rz(psi_i)^T (p_j - p_i) / T                (a mean VELOCITY; TLIO's displacement / T)

``R = meas_cov_scale * cov`` of the source (TLIO uses 10 for its 95 %-overlapping, correlated network
windows; 1 is consistent for the oracle, whose noise is independent per request). An update is skipped
(and counted) when ``|cos theta_i| < min_cos_pitch`` (yaw ill-defined), when the source returns a
non-finite value or a covariance that is not positive definite, or when the window touches an IMU gap.

Network input (closed loop, TLIO section 2.8)
---------------------------------------------
The 200 samples ``t_i .. t_j - dt`` are put in the network frame from the filter's own state:
``x_k <- Rz(psi_i)^T R_i Delta R_k (x_k - b)``, ``Delta R_k`` integrated from clone ``i`` with the gyro
minus the current ``b_g`` (:func:`build_closed_loop_windows`, the tested fast path of
:func:`lio.data.windows.network_frame_windows`). Unlike TLIO, the current bias estimates are also
subtracted (``window_subtract_bias``). Batching (``closed_loop_batch``, default 20): the window of
update ``j`` only needs clone ``i = j - 20``, which exists 1 s before ``j`` is due, so when ``j`` is
due the windows of updates ``j .. j + 19`` are built at once (each from its clone ``i`` as estimated
now and the current biases) and sent in one call: still causal. Open loop (``loop="open"``): windows
from a given orientation (ground truth or the device's), raw samples as in training, all source calls
batched before the filter runs.

Robustness
----------
The front end marks gaps (:mod:`filter.frontend`). An interval touching a gap is bridged with a
constant-velocity, constant-attitude model and inflated noise (:meth:`ErrorStateEkf.propagate_blind`),
updates whose window touches it are skipped, and after a gap longer than ``max_gap_s`` the velocity is
re-initialised to zero with ``gap_reset_sigma_v_m_s``. Divergence (non-finite or non-PSD covariance,
``|v| > max_speed_m_s``, NIS above ``diverge_nis`` for ``diverge_nis_streak`` updates in a row) stops
the filter with ``status = "diverged at t=... s: reason"`` and returns what was estimated so far.

Output: one row per clone (``update_rate_hz``), the posterior after that clone's update, plus one row
per update attempt (:class:`EkfResult`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Literal

import numpy as np
from numba import njit

from filter.frontend import ImuConfig, ImuStream, InitConfig, InitialState, initial_state, prepare_imu
from filter.health import HealthConfig, residual_divergence, tilt_divergence
from filter.noise import ImuNoise
from filter.rest import RestDetection
from filter.sources import MeasurementSource
from filter.strapdown import (
    InvariantStep,
    Preintegrated,
    _mm3,
    _mv3,
    _small_exps,
    additive_to_invariant,
    corrected_rotvecs,
    cumulative_rotations,
    preintegrate,
    scale_multipliers,
)
from filter.zupt import ZuptConfig, label_counts, stance_mask, zupt_enabled
from lio.calibration import mahalanobis_sq
from lio.config import NonNegativeFloat, PositiveFloat, PositiveInt, Probability, lio_config
from lio.data.sequence import Sequence
from lio.data.windows import network_frame_windows, orientations_at, world_frame_imu
from lio.errors import LioError
from lio.geometry import Rotation, gravity_w, normalize_quat_xyzw, rot_z, skew, so3_exp, yaw_rad

__all__ = [
    "EkfConfig",
    "InitialState",
    "ErrorStateEkf",
    "Outcome",
    "UpdateOutcome",
    "Gate",
    "DivergenceMonitor",
    "UpdateLog",
    "ZuptLog",
    "EkfResult",
    "UPDATE_OUTCOMES",
    "run_ekf",
    "measurement_model",
    "invariant_jacobian",
    "build_closed_loop_window",
    "build_closed_loop_windows",
    "CHI2_3DOF_99",
]

CHI2_3DOF_99 = 11.345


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


@lio_config
class EkfConfig:
    """Settings of the EKF (YAML section ``ekf``; sections ``imu`` and ``init`` shared with the smoother)."""

    imu: ImuConfig = field(default_factory=ImuConfig)
    init: InitConfig = field(default_factory=InitConfig)
    # --- propagation
    chunk_intervals: PositiveInt = 100
    """Intervals preintegrated per batch (100 = 5 s at 20 Hz)."""
    relin_bg_rad_s: PositiveFloat = 5e-3
    relin_ba_m_s2: PositiveFloat = 0.05
    """Re-preintegrate when the bias estimate moved this far from the linearisation point (the nominal
    state is bias-corrected to first order; these bound the bias at which F and Q are evaluated)."""
    # --- clones and measurements
    update_rate_hz: PositiveFloat = 20.0
    """Clone (and update) rate; must divide the IMU rate."""
    window_s: PositiveFloat = 1.0
    """T: time between the two clones of a measurement = network window length."""
    meas_cov_scale: PositiveFloat = 10.0
    """R = scale x source covariance. TLIO's 10 for overlapping network windows; 1 for the oracle."""
    min_meas_sigma_m_s: NonNegativeFloat = 1e-3
    """Floor on the per-axis measurement sigma (after scaling)."""
    min_cos_pitch: Probability = 0.05
    """Skip the update when |cos(pitch_i)| is below this (|pitch| > 87 deg: yaw ill-defined)."""
    loop: Literal["closed", "open"] = "closed"
    open_loop_orientation: Literal["gt", "device"] = "gt"
    window_subtract_bias: bool = True
    """Closed loop: subtract the current bias estimates from the window samples (TLIO does not)."""
    source_batch: PositiveInt = 1024
    """Open loop: windows per source call."""
    closed_loop_batch: PositiveInt = 20
    """Closed loop with a window-needing source: the windows of this many consecutive updates are built
    together when the first is due and sent in one call; 1 = one call per update (TLIO). Capped at
    ``window_s * update_rate_hz + 1`` (clone ``i`` must exist)."""
    # --- gating (TLIO's)
    gating: bool = True
    gate_chi2: PositiveFloat = CHI2_3DOF_99
    gate_start_delay_s: NonNegativeFloat = 10.0
    gate_recovery_after_s: NonNegativeFloat = 0.5
    gate_recovery_duration_s: NonNegativeFloat = 1.0
    # --- gaps and divergence
    gap_gyro_noise_rad_s_sqrthz: PositiveFloat = 0.3
    gap_acc_noise_m_s2_sqrthz: PositiveFloat = 1.0
    max_gap_s: NonNegativeFloat = 10.0
    """Longest gap bridged by the constant-velocity model; after a longer one the velocity is reset."""
    gap_reset_sigma_v_m_s: PositiveFloat = 2.0
    max_speed_m_s: PositiveFloat = 50.0
    diverge_nis: PositiveFloat = 1000.0
    diverge_nis_streak: PositiveInt = 60
    psd_check_interval_s: PositiveFloat = 5.0
    """Period of the full positive-semi-definiteness check (a Cholesky of the whole covariance)."""
    log_full_cov: bool = False
    """Also keep the 15x15 evolving covariance at every clone (diagnostics; 1.8 kB per row)."""
    # --- optional calibration states
    scale_states: bool = False
    """Also estimate per-axis gyro and accelerometer scale-factor corrections ``k_g, k_a`` (21 evolving
    states): the IMU is read as ``w = (1 + k_g) (gyro - b_g)``, ``a = (1 + k_a) (acc - b_a)``; the
    corrections are constants with the prior ``N(0, sigma^2)`` below (docs/architecture.md, section
    Scale-factor states)."""
    sigma_gyro_scale: PositiveFloat = 0.01
    sigma_acc_scale: PositiveFloat = 0.01
    relin_scale: PositiveFloat = 5e-3
    """Re-preintegrate when a scale correction moved this far from the linearisation point (the
    first-order correction is off by 5e-7 m/s in velocity over 0.3 s at 5e-3: tests/test_scale_states.py)."""
    zupt: ZuptConfig = field(default_factory=ZuptConfig)
    """Zero-velocity updates at stance clones (:mod:`filter.zupt`; chi-square gated like the velocity
    updates, with their own gate)."""
    health: HealthConfig = field(default_factory=HealthConfig)
    """Plausibility checks of the finished run (:mod:`filter.health`): a failed one makes the status
    ``diverged at t=...: ...``."""

    @property
    def rest_detection(self) -> RestDetection:
        return self.init.rest_detection(self.imu.gravity_m_s2)

    @property
    def noise(self) -> ImuNoise:
        """The configured densities without a sequence; a run uses ``prepare_imu(...).noise``."""
        return self.imu.densities

    @property
    def scale_sigma(self) -> np.ndarray | None:
        """Prior sigmas of ``(k_g, k_a)`` (6,), or ``None`` without scale-factor states."""
        if not self.scale_states:
            return None
        return np.repeat([self.sigma_gyro_scale, self.sigma_acc_scale], 3).astype(float)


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
    """Filter output: per-clone state (``update_rate_hz``), per-update log, status and counters."""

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
    cov15: np.ndarray | None  # (K, 15, 15) with config.log_full_cov, else None
    updates: UpdateLog
    status: str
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
        return self.status == "ok"

    @property
    def R_wb(self) -> np.ndarray:
        return Rotation.from_quat(self.q_wb_xyzw).as_matrix()

    @property
    def realtime_factor(self) -> float:
        span = float(self.t_s[-1] - self.t_s[0]) if self.t_s.size > 1 else 0.0
        return span / self.wall_s if self.wall_s > 0 else float("inf")


# ----------------------------------------------------------------------------------------------
# The measurement model and small linear algebra


def measurement_model(R_i: np.ndarray, p_i: np.ndarray, p_j: np.ndarray, T: float, invariant: bool = False):
    """``h = Rz(psi_i)^T (p_j - p_i) / T`` and its Jacobian.

    ``invariant=False``: ``H`` (3, 9) w.r.t. the additive errors ``[dtheta_i, dp_i, dp_j]`` (TLIO's);
    ``invariant=True``: ``H`` (3, 12) w.r.t. the filter's ``[dtheta_i, xi_p_i, dtheta_j, xi_p_j]``
    (``dp = xi_p - [p_hat]x dtheta``, see :func:`invariant_jacobian`). Returns ``(h, H, cos_pitch)``
    with ``cos_pitch = |cos theta_i| >= 0`` (the yaw Jacobian has ``tan theta_i``).
    """
    return _measurement_model(
        np.asarray(R_i, dtype=float),
        np.asarray(p_i, dtype=float),
        np.asarray(p_j, dtype=float),
        float(T),
        bool(invariant),
    )


@njit(cache=True)
def _measurement_model(R_i, p_i, p_j, T, invariant):
    """Kernel of :func:`measurement_model` (scalar arithmetic)."""
    r00, r10, r20 = R_i[0, 0], R_i[1, 0], R_i[2, 0]
    c_p = math.hypot(r00, r10)
    psi = math.atan2(r10, r00)
    c, s = math.cos(psi), math.sin(psi)
    xi, yi, zi = p_i[0], p_i[1], p_i[2]
    xj, yj, zj = p_j[0], p_j[1], p_j[2]
    dx, dy, dz = xj - xi, yj - yi, zj - zi
    iT = 1.0 / T
    tan_t = -r20 / c_p if c_p > 0 else math.inf
    h0, h1 = (c * dx + s * dy) * iT, (c * dy - s * dx) * iT
    d0, d1 = h1, -h0  # dh / d psi (third row 0)
    q0, q1 = c * tan_t, s * tan_t  # d psi / d dtheta = [q0, q1, 1]
    ct, st_ = c * iT, s * iT
    h = np.array([h0, h1, dz * iT])
    if not invariant:
        H = np.array(
            [
                [d0 * q0, d0 * q1, d0, -ct, -st_, 0.0, ct, st_, 0.0],
                [d1 * q0, d1 * q1, d1, st_, -ct, 0.0, -st_, ct, 0.0],
                [0.0, 0.0, 0.0, 0.0, 0.0, -iT, 0.0, 0.0, iT],
            ]
        )
        return h, H, c_p
    # rows g_r of Rz^T / T: g0 = (ct, st, 0), g1 = (-st, ct, 0), g2 = (0, 0, iT); the additive dp_i
    # columns are -g_r, so the dtheta_i columns gain (g_r x p_i), the dtheta_j columns get -(g_r x p_j).
    H = np.array(
        [
            [
                d0 * q0 + st_ * zi,
                d0 * q1 - ct * zi,
                d0 + ct * yi - st_ * xi,
                -ct,
                -st_,
                0.0,
                -st_ * zj,
                ct * zj,
                -(ct * yj - st_ * xj),
                ct,
                st_,
                0.0,
            ],
            [
                d1 * q0 + ct * zi,
                d1 * q1 + st_ * zi,
                d1 - st_ * yi - ct * xi,
                st_,
                -ct,
                0.0,
                -ct * zj,
                -st_ * zj,
                st_ * yj + ct * xj,
                -st_,
                ct,
                0.0,
            ],
            [-iT * yi, iT * xi, 0.0, 0.0, 0.0, -iT, iT * yj, -iT * xj, 0.0, 0.0, 0.0, iT],
        ]
    )
    return h, H, c_p


def invariant_jacobian(H: np.ndarray, p_i: np.ndarray, p_j: np.ndarray) -> np.ndarray:
    """Map the additive Jacobian ``H`` (3, 9) on ``[dtheta_i, dp_i, dp_j]`` to the filter's invariant
    coordinates: (3, 12) on ``[dtheta_i, xi_p_i, dtheta_j, xi_p_j]`` (``dp = xi_p - [p_hat]x dtheta``).
    A global yaw rotation ``dtheta_i = dtheta_j = e_z, xi = 0`` is in its null space for any estimate."""
    Hi, Hj = H[:, 3:6], H[:, 6:9]
    out = np.empty((3, 12))
    out[:, 0:3] = H[:, 0:3] - Hi @ skew(p_i)
    out[:, 3:6] = Hi
    out[:, 6:9] = -(Hj @ skew(p_j))
    out[:, 9:12] = Hj
    return out


@njit(cache=True)
def _inv_sym3(S):
    """``(ok, S^-1)`` of a symmetric 3x3 matrix by cofactors; ``ok`` false unless ``det S > 0``."""
    a, b, c, e, f, i = S[0, 0], S[0, 1], S[0, 2], S[1, 1], S[1, 2], S[2, 2]
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
    det = a * A + b * B + c * C
    if not det > 0.0:
        return False, np.zeros((3, 3))
    E, F, I_ = a * i - c * c, b * c - a * f, a * e - b * b
    return True, np.array([[A, B, C], [B, E, F], [C, F, I_]]) / det


@njit(cache=True)
def _pd3(R):
    """Sylvester's criterion for a symmetric 3x3 matrix (scalar arithmetic)."""
    a, b, c, d, e, f = R[0, 0], R[0, 1], R[0, 2], R[1, 1], R[1, 2], R[2, 2]
    m2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    return a > 0.0 and m2 > 0.0 and det > 0.0


# ----------------------------------------------------------------------------------------------
# Closed-loop network windows


def build_closed_loop_window(
    gyro: np.ndarray,
    acc: np.ndarray,
    omega_int: np.ndarray,
    dt: float,
    R_i: np.ndarray,
    b_g: np.ndarray,
    b_a: np.ndarray,
    subtract_bias: bool = True,
) -> np.ndarray:
    """Network-frame window (6, W) float32 from the filter state (TLIO section 2.8, vectorised).

    ``gyro``, ``acc`` (W, 3): the raw samples ``t_i .. t_j - dt``; ``omega_int`` (W-1, 3) their step
    integrals. ``x_k <- Rz(psi_i)^T R_i Delta R_k (x_k - b)``, ``Delta R_k`` from the gyro minus ``b_g``
    (:func:`build_closed_loop_windows` with one window).
    """
    return build_closed_loop_windows(
        gyro,
        acc,
        omega_int,
        dt,
        np.zeros(1, dtype=np.int64),
        gyro.shape[0],
        np.asarray(R_i)[None],
        b_g,
        b_a,
        subtract_bias,
    )[0]


def build_closed_loop_windows(
    gyro: np.ndarray,
    acc: np.ndarray,
    omega_int: np.ndarray,
    dt: float,
    k_starts: np.ndarray,
    W: int,
    R_i: np.ndarray,
    b_g: np.ndarray,
    b_a: np.ndarray,
    subtract_bias: bool = True,
    scale: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`build_closed_loop_window` for B windows at once, (B, 6, W) float32.

    Window ``b`` covers samples ``k_starts[b] .. k_starts[b] + W - 1`` of the whole-sequence arrays
    ``gyro``, ``acc`` (N, 3), ``omega_int`` (N-1, 3), and starts from its clone's ``R_i[b]``. The
    rotations are integrated once over the union span: ``C_k`` from the span start, and the
    rotation of sample ``k`` from window start ``a`` is ``C_a^T C_k``, so
    ``x_k <- Rz(psi_i)^T R_i C_a^T (C_k (x_k - b))`` (same numbers as the single-window integrator).
    With scale-factor states ``scale = (k_g, k_a)`` the rotations integrate ``(1 + k_g) (gyro - b_g)``
    and, with ``subtract_bias``, the samples are ``(1 + k) (x_k - b)``.
    """
    k_starts = np.asarray(k_starts, dtype=np.int64)
    a0, a1 = int(k_starts.min()), int(k_starts.max()) + W
    g, x_a = gyro[a0:a1], acc[a0:a1]
    s_g, s_a = scale_multipliers(scale)
    phi, _ = corrected_rotvecs(omega_int[a0 : a1 - 1], g, dt, b_g, s_g, jacobian=False)
    C = cumulative_rotations(so3_exp(phi))  # (L, 3, 3)
    X = np.stack([g, x_a], axis=2)  # (L, 3, 2)
    if subtract_bias:
        X = (X - np.stack([b_g, b_a], axis=1)) * np.stack([s_g, s_a], axis=1)
    Y = C @ X  # (L, 3, 2)
    off = k_starts - a0
    R_i = np.asarray(R_i, dtype=float).reshape(-1, 3, 3)
    R0 = rot_z(-yaw_rad(R_i)) @ R_i  # (B, 3, 3)
    M = R0 @ np.swapaxes(C[off], 1, 2)  # (B, 3, 3)
    Yw = np.lib.stride_tricks.sliding_window_view(Y, W, axis=0)[off]  # (B, 3, 2, W)
    out = np.einsum("bij,bjcw->bciw", M, Yw).reshape(-1, 6, W)  # c: gyro then acc
    return out.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# The filter


@dataclass
class UpdateOutcome:
    """Result of :meth:`ErrorStateEkf.update`: the outcome, the NIS ``r^T S^-1 r``, ``S`` and, when
    accepted, the gain ``K`` and the injected correction ``dx``."""

    outcome: Outcome
    nis: float = math.nan
    S: np.ndarray | None = None
    K: np.ndarray | None = None
    dx: np.ndarray | None = None


class ErrorStateEkf:
    """Error-state EKF over ``R_wb, v_w, p_w``, the calibration states ``c = (b_g, b_a[, k_g, k_a])`` and
    ``n_slots`` pose clones.

    ``ne`` = 15 evolving error states, 21 with the scale-factor corrections (``scale_sigma``: their prior
    sigmas, (6,)). ``P`` is ``(ne + 6 n_slots)`` square in the invariant coordinates of the module
    docstring; slot ``c`` holds ``(dtheta_c, xi_pc)`` at columns ``ne + 6 c .. ne + 6 c + 5``.
    """

    def __init__(
        self, x0: InitialState, n_slots: int, interval_s: float, g_w: np.ndarray, scale_sigma: np.ndarray | None = None
    ) -> None:
        self.R = np.array(x0.R_wb, float)
        self.v = np.array(x0.v_w_m_s, float)
        self.p = np.array(x0.p_w_m, float)
        self.ne = 15 if scale_sigma is None else 21
        self.c = np.zeros(self.ne - 9)
        self.c[0:3], self.c[3:6] = x0.b_g_rad_s, x0.b_a_m_s2
        self.n = self.ne + 6 * n_slots
        self.P = np.zeros((self.n, self.n))
        T0 = additive_to_invariant(self.v, self.p)
        self.P[:15, :15] = T0 @ np.asarray(x0.P, float) @ T0.T  # the prior is given in additive errors
        if scale_sigma is not None:
            self.P[15:21, 15:21] = np.diag(np.asarray(scale_sigma, float) ** 2)
        self.clone_R = np.zeros((n_slots, 3, 3))
        self.clone_p = np.zeros((n_slots, 3))
        self.slot_cols = self.ne + 6 * np.arange(n_slots)[:, None] + np.arange(6)
        self.interval_s = float(interval_s)
        self._step = InvariantStep(interval_s, g_w, self.ne)

    @property
    def b_g(self) -> np.ndarray:
        return self.c[0:3]

    @property
    def b_a(self) -> np.ndarray:
        return self.c[3:6]

    @property
    def scale(self) -> np.ndarray | None:
        """``(k_g, k_a)`` (6,), or ``None`` without scale-factor states."""
        return self.c[6:12] if self.ne == 21 else None

    def propagate(self, pre: Preintegrated, m: int) -> None:
        """Interval ``m`` of ``pre`` (calibration-corrected to first order, :class:`filter.strapdown.InvariantStep`)::

        R_j = R dR Exp(J_R dc),  v_j = v + g T + R (dv + J_v dc),  p_j = p + v T + g T^2/2 + R (dp + J_p dc)
        P_ee <- F P_ee F^T + Q,    P_ec <- F P_ec   (clone block unchanged)
        """
        self.R, self.v, self.p, F, Q = self._step.step_c(pre, m, self.R, self.v, self.p, self.c)
        _propagate_cov(self.P, F, Q)

    def propagate_blind(self, F_add: np.ndarray, Q_add: np.ndarray) -> None:
        """One interval without IMU (a gap): ``p <- p + v T`` (R, v held), additive ``F_add``, ``Q_add``
        mapped to the invariant coordinates at the new state (``F`` has no attitude coupling)."""
        self.p = self.p + self.v * self.interval_s
        Tj = additive_to_invariant(self.v, self.p, self.ne)
        self._propagate_cov(F_add, Tj @ Q_add @ Tj.T)

    def _propagate_cov(self, F: np.ndarray, Q: np.ndarray) -> None:
        _propagate_cov(self.P, F, Q)

    def clone(self, slot: int) -> None:
        """Stochastic cloning of the pose into ``slot``: ``x_c = (R, p)``, ``P_c* = P_x*`` for the
        ``(dtheta, xi_p)`` rows (overwriting the slot marginalises its previous clone)."""
        _clone_cov(self.P, self.ne + 6 * slot)
        self.clone_R[slot] = self.R
        self.clone_p[slot] = self.p

    def reset_velocity(self, sigma_v_m_s: float) -> None:
        """``v <- 0`` with a fresh uncorrelated prior (with ``v_hat = 0``, ``xi_v = dv``)."""
        self.v = np.zeros(3)
        self.P[3:6, :] = 0.0
        self.P[:, 3:6] = 0.0
        self.P[3:6, 3:6] = np.eye(3) * sigma_v_m_s**2

    def innovation(self, H: np.ndarray, cols: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``U = P H^T`` (n, k) and ``S = H P H^T + R`` (symmetrised) for ``H`` on the error columns ``cols``
        (``P`` symmetric: its rows are gathered, cheaper than columns)."""
        return _innovation(
            self.P, np.asarray(H, dtype=float), np.asarray(cols, dtype=np.int64), np.asarray(R, dtype=float)
        )

    def update(
        self, r: np.ndarray, H: np.ndarray, cols: np.ndarray, R: np.ndarray, gate_chi2: float | None = None
    ) -> UpdateOutcome:
        """Measurement update with residual ``r = z - h(x)`` (k,), ``H`` (k, len(cols)), ``R`` (k, k)::

            S = H P H^T + R,  nis = r^T S^-1 r,  gated when nis > gate_chi2
            K = P H^T S^-1,   P <- (I - KH) P (I - KH)^T + K R K^T = P - K U^T - U K^T + K S K^T
            x <- x [+] K r    (:meth:`inject`)

        The Joseph form is evaluated in its expanded O(n^2 k) form (exact algebra, ``KH`` has rank k).
        ``BAD_COV`` when ``S`` is not positive definite.
        """
        code, nis, S, K, dx = _update(
            self.P,
            np.asarray(r, dtype=float),
            np.asarray(H, dtype=float),
            np.asarray(cols, dtype=np.int64),
            np.asarray(R, dtype=float),
            math.inf if gate_chi2 is None else float(gate_chi2),
        )
        if code == Outcome.ACCEPTED:
            self.inject(dx)
            return UpdateOutcome(Outcome.ACCEPTED, nis, S, K, dx)
        if code == Outcome.GATED:
            return UpdateOutcome(Outcome.GATED, nis, S)
        return UpdateOutcome(Outcome.BAD_COV)

    def inject(self, dx: np.ndarray) -> None:
        """``X <- Exp(xi) X_hat`` on SE_2(3) to first order (reset Jacobian = I)::

        R <- Exp(dtheta) R,  v <- Exp(dtheta) v + xi_v,  p <- Exp(dtheta) p + xi_p,  c += dc
        clones: R_c <- Exp(dtheta_c) R_c,  p_c <- Exp(dtheta_c) p_c + xi_pc
        """
        self.R, self.v, self.p, self.c = _inject(
            np.asarray(dx, dtype=float), self.R, self.v, self.p, self.c, self.clone_R, self.clone_p
        )

    def additive_covariance(self) -> np.ndarray:
        """The evolving state's ``ne x ne`` covariance in additive errors ``[dtheta, dv, dp, c]``."""
        Tinv = additive_to_invariant(-self.v, -self.p, self.ne)
        return Tinv @ self.P[: self.ne, : self.ne] @ Tinv.T


# Kernels of the filter's methods (numba; the equations are in the methods' docstrings)

_ACCEPTED, _GATED, _BAD_COV = int(Outcome.ACCEPTED), int(Outcome.GATED), int(Outcome.BAD_COV)


@njit(cache=True)
def _propagate_cov(P, F, Q):
    """``P_ee <- F P_ee F^T + Q``, ``P_ec <- F P_ec``, ``P_ce = P_ec^T`` (``e``: the evolving states)."""
    e = F.shape[0]
    P_ec = F @ np.ascontiguousarray(P[:e, e:])
    P[:e, :e] = F @ np.ascontiguousarray(P[:e, :e]) @ F.T + Q
    P[:e, e:] = P_ec
    P[e:, :e] = P_ec.T


@njit(cache=True)
def _clone_cov(P, b):
    """Rows and columns ``b .. b+5`` <- those of ``(dtheta, xi_p)`` = states ``0..2, 6..8``."""
    for i in range(3):
        P[b + i, :] = P[i, :]
        P[b + 3 + i, :] = P[6 + i, :]
    for i in range(3):
        P[:, b + i] = P[:, i]
        P[:, b + 3 + i] = P[:, 6 + i]


@njit(cache=True)
def _innovation(P, H, cols, R):
    """``HP = H P[cols]`` (rows of the symmetric ``P``), ``U = HP^T``, ``S = sym(HP[:, cols] H^T + R)``."""
    m = H.shape[1]
    P_rows = np.empty((m, P.shape[1]))
    for c in range(m):
        P_rows[c] = P[cols[c]]
    HP = H @ P_rows
    S = HP[:, cols] @ H.T + R
    return HP.T.copy(), 0.5 * (S + S.T)


@njit(cache=True)
def _inverse(S):
    """``(ok, S^-1)``: cofactors for 3x3 (``ok`` iff ``det S > 0``), else LAPACK (``ok`` unless singular)."""
    if S.shape[0] == 3:
        return _inv_sym3(S)
    try:
        return True, np.ascontiguousarray(np.linalg.inv(S))
    except Exception:  # noqa: BLE001 (numba catches no narrower class; np.linalg.inv raises LinAlgError)
        return False, S


@njit(cache=True)
def _update(P, r, H, cols, R, gate_chi2):
    """Kernel of :meth:`ErrorStateEkf.update` up to the injection: ``(outcome, nis, S, K, dx = K r)``;
    ``P`` is updated in place when accepted."""
    U, S = _innovation(P, H, cols, R)
    ok, Sinv = _inverse(S)
    no_gain = np.empty((0, 0))
    if not ok:
        return _BAD_COV, math.nan, S, no_gain, r
    nis = r @ (Sinv @ r)
    if not (nis >= 0.0 and math.isfinite(nis)):
        return _BAD_COV, math.nan, S, no_gain, r
    if nis > gate_chi2:
        return _GATED, nis, S, no_gain, r
    K = U @ Sinv
    _joseph_update(P, K, U, S)
    return _ACCEPTED, nis, S, K, K @ r


@njit(cache=True)
def _joseph_update(P, K, U, S):
    """``P <- P - K U^T - U K^T + K S K^T = P - (A K^T + K A^T)``, ``A = U - K S / 2`` (``S`` symmetric),
    entry by entry (keeps ``P`` exactly symmetric)."""
    A = U - 0.5 * (K @ S)
    At, Kt = A.T.copy(), K.T.copy()
    n, k = K.shape
    for i in range(n):
        P_i = P[i]
        for c in range(k):
            a_ic, k_ic, K_c, A_c = A[i, c], K[i, c], Kt[c], At[c]
            for j in range(n):
                P_i[j] -= a_ic * K_c[j] + k_ic * A_c[j]


@njit(cache=True)
def _inject(dx, R, v, p, cal, clone_R, clone_p):
    """Kernel of :meth:`ErrorStateEkf.inject`: new ``(R, v, p, c)``; the clones in place."""
    n_slots = clone_R.shape[0]
    ne = 9 + cal.shape[0]
    theta = np.empty((n_slots + 1, 3))
    theta[0] = dx[0:3]
    for c in range(n_slots):
        theta[c + 1] = dx[ne + 6 * c : ne + 3 + 6 * c]
    E = _small_exps(theta)
    for c in range(n_slots):
        b = ne + 3 + 6 * c
        Rc, pc = clone_R[c].copy(), clone_p[c].copy()
        for i in range(3):
            for j in range(3):
                clone_R[c, i, j] = E[c + 1, i, 0] * Rc[0, j] + E[c + 1, i, 1] * Rc[1, j] + E[c + 1, i, 2] * Rc[2, j]
            clone_p[c, i] = E[c + 1, i, 0] * pc[0] + E[c + 1, i, 1] * pc[1] + E[c + 1, i, 2] * pc[2] + dx[b + i]
    return _mm3(E[0], R), _mv3(E[0], v) + dx[3:6], _mv3(E[0], p) + dx[6:9], cal + dx[9:ne]


# ----------------------------------------------------------------------------------------------
# The parts around the filter: gating, divergence, propagation chunks, measurements, logs


class Gate:
    """TLIO's chi-square gating: off for ``start_delay_s``; when nothing passed for ``recovery_after_s``
    the gate opens for ``recovery_duration_s`` (so a filter that lost track can recover)."""

    def __init__(self, cfg: EkfConfig, t_start_s: float, t_first_update_s: float) -> None:
        self.enabled, self.chi2 = cfg.gating, cfg.gate_chi2
        self.after_s, self.duration_s = cfg.gate_recovery_after_s, cfg.gate_recovery_duration_s
        self.gate_from = t_start_s + cfg.gate_start_delay_s
        self.t_last_pass = max(self.gate_from, t_first_update_s)  # recovery counts from the first possible update
        self.recovery_until = -math.inf
        self.recoveries = 0

    def threshold(self, t_s: float) -> float | None:
        """The chi-square bound applied at ``t_s``, ``None`` when not gating."""
        if not self.enabled or t_s < self.gate_from or t_s < self.recovery_until:
            return None
        if t_s - self.t_last_pass > self.after_s:
            self.recovery_until = t_s + self.duration_s
            self.recoveries += 1
            return None
        return self.chi2

    def passed(self, t_s: float) -> None:
        self.t_last_pass = t_s


class DivergenceMonitor:
    """Stops the filter when it has diverged: a non-finite state or covariance, a negative variance,
    ``|v| > max_speed_m_s``, a covariance that is not PSD (checked every ``psd_check_interval_s``), or an
    NIS above ``diverge_nis`` for ``diverge_nis_streak`` updates in a row."""

    def __init__(self, cfg: EkfConfig) -> None:
        self.vmax2 = cfg.max_speed_m_s**2
        self.max_speed = cfg.max_speed_m_s
        self.nis_max, self.streak_max = cfg.diverge_nis, cfg.diverge_nis_streak
        self.psd_every = max(1, int(round(cfg.psd_check_interval_s * cfg.update_rate_hz)))
        self.streak = 0

    def after_update(self, nis: float) -> str | None:
        self.streak = self.streak + 1 if nis > self.nis_max else 0
        if self.streak >= self.streak_max:
            return f"NIS above {self.nis_max:g} for {self.streak} updates in a row"
        return None

    def after_interval(self, ekf: ErrorStateEkf, j: int) -> str | None:
        finite, dmin, vv = _health(ekf.P, ekf.v, ekf.p)
        if not finite:
            return "state or covariance not finite"
        if dmin < 0.0:
            return "covariance has a negative variance"
        if vv > self.vmax2:
            return f"|v| = {math.sqrt(vv):.3g} m/s exceeds {self.max_speed:g} m/s"
        if j % self.psd_every == 0:
            return self._psd(ekf.P)
        return None

    @staticmethod
    def _psd(P: np.ndarray) -> str | None:
        P += P.T  # re-symmetrise against round-off, then the PSD check
        P *= 0.5
        if not math.isfinite(float(P.sum())):
            return "covariance not finite"
        n = P.shape[0]
        try:
            np.linalg.cholesky(P + (1e-9 * float(np.trace(P)) / n + 1e-30) * np.eye(n))
        except np.linalg.LinAlgError:
            return "covariance not positive semi-definite"
        return None


@njit(cache=True)
def _health(P, v, p):
    """``(finite, min variance, |v|^2)`` of the evolving state: ``finite`` over ``v, p`` and ``diag P_ee``."""
    dmin, total = math.inf, 0.0
    for i in range(15):
        dmin = min(dmin, P[i, i])
        total += P[i, i]
    vv = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    return math.isfinite(total + vv + p[0] + p[1] + p[2]), dmin, vv


class _Propagator:
    """IMU preintegrated in chunks of ``chunk_intervals`` intervals at a bias linearisation point,
    re-preintegrated when the bias estimate moved more than ``relin_*`` from it (checked 4 times a second
    after an update)."""

    def __init__(self, imu: ImuStream, k0: int, steps: int, n_int: int, cfg: EkfConfig) -> None:
        self.imu, self.k0, self.steps, self.n_int = imu, k0, steps, n_int
        self.chunk, self.noise = cfg.chunk_intervals, imu.noise
        self.relin_g, self.relin_a, self.relin_k = cfg.relin_bg_rad_s, cfg.relin_ba_m_s2, cfg.relin_scale
        self.relin_every = max(1, int(round(cfg.update_rate_hz / 4)))
        self.pre: Preintegrated | None = None
        self.c0 = self.c1 = 0
        self.check_relin = False
        self.relinearisations = 0

    def interval(self, m: int, ekf: ErrorStateEkf) -> tuple[Preintegrated, int]:
        """The preintegrated chunk holding interval ``m`` and ``m``'s index in it."""
        if m >= self.c1 or (self.check_relin and m % self.relin_every == 0 and self._drifted(ekf)):
            if m < self.c1:
                self.relinearisations += 1
            self.c0, self.c1 = m, min(self.n_int, m + self.chunk)
            ka, kb = self.k0 + self.c0 * self.steps, self.k0 + self.c1 * self.steps
            imu = self.imu
            self.pre = preintegrate(
                imu.gyro_rad_s[ka : kb + 1],
                imu.acc_m_s2[ka : kb + 1],
                imu.omega_int[ka:kb],
                imu.dt_s,
                self.steps,
                ekf.b_g,
                ekf.b_a,
                self.noise,
                None if imu.gyro_var_extra_rad2 is None else imu.gyro_var_extra_rad2[ka:kb],
                ekf.scale,
            )
            u_, _, vt_ = np.linalg.svd(ekf.R)  # keep R orthonormal against round-off
            ekf.R = u_ @ vt_
        if m % self.relin_every == 0:
            self.check_relin = False
        assert self.pre is not None  # set on the first interval
        return self.pre, m - self.c0

    def _drifted(self, ekf: ErrorStateEkf) -> bool:
        pre = self.pre
        assert pre is not None
        k = ekf.scale
        return bool(
            np.abs(ekf.b_g - pre.b_g_lin).max() > self.relin_g
            or np.abs(ekf.b_a - pre.b_a_lin).max() > self.relin_a
            or (k is not None and pre.scale_lin is not None and np.abs(k - pre.scale_lin).max() > self.relin_k)
        )


def _gap_model(cfg: EkfConfig, T: float, noise: ImuNoise, ne: int) -> tuple[np.ndarray, np.ndarray]:
    """Additive ``F``, ``Q`` (ne x ne) of one interval without IMU: constant velocity and attitude, white
    attitude and acceleration noise of the ``gap_*`` densities, the biases' random walk (scale held)."""
    F = np.eye(ne)
    F[6:9, 3:6] = T * np.eye(3)
    Q = np.zeros((ne, ne))
    qg2, qa2 = cfg.gap_gyro_noise_rad_s_sqrthz**2, cfg.gap_acc_noise_m_s2_sqrthz**2
    for d in range(3):
        Q[d, d] = qg2 * T
        Q[3 + d, 3 + d] = qa2 * T
        Q[3 + d, 6 + d] = Q[6 + d, 3 + d] = qa2 * T**2 / 2
        Q[6 + d, 6 + d] = qa2 * T**3 / 3
        Q[9 + d, 9 + d] = noise.gyro_bias_rw_rad_s2_sqrthz**2 * T
        Q[12 + d, 12 + d] = noise.acc_bias_rw_m_s3_sqrthz**2 * T
    return F, Q


def _check_source_output(z, cov, B: int) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(z, dtype=float)
    cov = np.asarray(cov, dtype=float)
    if z.shape != (B, 3):
        raise LioError(f"measurement source returned z of shape {z.shape}, expected ({B}, 3)", field="source")
    if cov.shape != (B, 3, 3):
        raise LioError(f"measurement source returned cov of shape {cov.shape}, expected ({B}, 3, 3)", field="source")
    return z, cov


@dataclass
class _Grid:
    """Clone ``j`` of a run sits at IMU sample ``k_int[j]``; a measurement spans ``W`` samples = ``nw``
    clone intervals; the ring has ``nw + 1`` slots."""

    k_int: np.ndarray
    W: int
    nw: int

    @property
    def n_slots(self) -> int:
        return self.nw + 1


class _OpenLoopMeasurements:
    """All measurements requested before the filter runs (windows from a given orientation)."""

    def __init__(self, seq: Sequence, imu: ImuStream, grid: _Grid, source: MeasurementSource, cfg: EkfConfig) -> None:
        n_int = grid.k_int.shape[0] - 1
        js = np.arange(grid.nw, n_int + 1)
        ki = grid.k_int[js - grid.nw]
        jv = js[imu.gap_samples(ki, ki + grid.W) == 0]
        self.z = np.full((n_int + 1, 3), np.nan)
        self.cov = np.full((n_int + 1, 3, 3), np.nan)
        self.calls = 0
        needs_imu = bool(getattr(source, "needs_imu", False))
        if needs_imu and jv.size:
            rot = orientations_at(seq, imu.t_s, cfg.open_loop_orientation)
            imu_w = world_frame_imu(rot, imu.gyro_rad_s, imu.acc_m_s2)
            yaw = yaw_rad(rot.as_matrix())
        for b0 in range(0, jv.shape[0], cfg.source_batch):
            jb = jv[b0 : b0 + cfg.source_batch]
            kb = grid.k_int[jb - grid.nw]
            wins = network_frame_windows(imu_w, yaw, kb, grid.W) if needs_imu else None
            z, cov = _check_source_output(*source(imu.t_s[kb], imu.t_s[kb + grid.W], wins), jb.shape[0])
            self.calls += 1
            self.z[jb], self.cov[jb] = z, cov

    def __call__(self, j: int, ekf: ErrorStateEkf) -> tuple[np.ndarray, np.ndarray]:
        return self.z[j], self.cov[j]


class _ClosedLoopMeasurements:
    """Measurements requested as the filter runs; windows from the filter's own clones and biases,
    ``batch`` consecutive updates per source call (see the module docstring)."""

    def __init__(self, imu: ImuStream, grid: _Grid, source: MeasurementSource, cfg: EkfConfig) -> None:
        self.imu, self.grid, self.source = imu, grid, source
        self.needs_imu = bool(getattr(source, "needs_imu", False))
        self.batch = min(cfg.closed_loop_batch, grid.n_slots) if self.needs_imu else 1
        self.subtract_bias = cfg.window_subtract_bias
        self.j0, self.z, self.cov = -1, np.zeros((0, 3)), np.zeros((0, 3, 3))
        self.calls = 0

    def __call__(self, j: int, ekf: ErrorStateEkf) -> tuple[np.ndarray, np.ndarray]:
        if not self.j0 <= j < self.j0 + self.z.shape[0]:
            self._request(j, ekf)
        return self.z[j - self.j0], self.cov[j - self.j0]

    def _request(self, j: int, ekf: ErrorStateEkf) -> None:
        g, imu = self.grid, self.imu
        jj = np.arange(j, min(j + self.batch, g.k_int.shape[0]))
        ka = g.k_int[jj] - g.W
        wins = None
        if self.needs_imu:  # each window from its clone i (all exist now) and the current biases
            wins = build_closed_loop_windows(
                imu.gyro_rad_s,
                imu.acc_m_s2,
                imu.omega_int,
                imu.dt_s,
                ka,
                g.W,
                ekf.clone_R[(jj - g.nw) % g.n_slots],
                ekf.b_g,
                ekf.b_a,
                self.subtract_bias,
                ekf.scale,
            )
            wins[imu.gap_samples(ka, ka + g.W) > 0] = 0.0  # windows touching a gap are never used
        self.z, self.cov = _check_source_output(*self.source(imu.t_s[ka], imu.t_s[ka + g.W], wins), jj.shape[0])
        self.calls += 1
        self.j0 = j


class _Log:
    """Per-clone states and per-update rows, turned into an :class:`EkfResult` at the end."""

    def __init__(self, n_rows: int, n_updates: int, full_cov: bool, ne: int = 15) -> None:
        self.t, self.R = np.empty(n_rows), np.empty((n_rows, 3, 3))
        self.p, self.v = np.empty((n_rows, 3)), np.empty((n_rows, 3))
        self.c = np.empty((n_rows, ne - 9))
        self.d, self.nav = np.empty((n_rows, ne)), np.empty((n_rows, 9, 9))
        self.full = np.empty((n_rows, 15, 15)) if full_cov else None
        self.rows = 0
        self.u_t, self.u_ti = np.empty(n_updates), np.empty(n_updates)
        self.u_z, self.u_h = np.full((n_updates, 3), np.nan), np.full((n_updates, 3), np.nan)
        self.u_S, self.u_R = np.full((n_updates, 3, 3), np.nan), np.full((n_updates, 3, 3), np.nan)
        self.u_nis = np.full(n_updates, np.nan)
        self.u_out = np.zeros(n_updates, dtype=np.int8)
        self.updates = 0

    def state(self, t_s: float, ekf: ErrorStateEkf) -> None:
        k = self.rows
        self.t[k], self.R[k], self.p[k], self.v[k] = t_s, ekf.R, ekf.p, ekf.v
        self.c[k] = ekf.c
        self.d[k] = np.diagonal(ekf.P)[: ekf.ne]
        self.nav[k] = ekf.P[0:9, 0:9]
        if self.full is not None:
            self.full[k] = ekf.P[:15, :15]
        self.rows += 1

    def new_update(self, t_j_s: float, t_i_s: float) -> int:
        u = self.updates
        self.u_t[u], self.u_ti[u] = t_j_s, t_i_s
        self.updates += 1
        return u

    def update_log(self) -> UpdateLog:
        u = self.updates
        out = self.u_out[:u].copy()
        return UpdateLog(
            t_s=self.u_t[:u].copy(),
            t_i_s=self.u_ti[:u].copy(),
            z=self.u_z[:u].copy(),
            h=self.u_h[:u].copy(),
            innovation=self.u_z[:u] - self.u_h[:u],
            S=self.u_S[:u].copy(),
            R=self.u_R[:u].copy(),
            nis=self.u_nis[:u].copy(),
            accepted=out == Outcome.ACCEPTED,
            outcome=out,
        )

    def covariances(self) -> dict[str, np.ndarray]:
        """Additive (physical) covariances of the logged rows: ``dv = xi_v - [v]x dtheta``,
        ``dp = xi_p - [p]x dtheta``; the yaw variance ``h_psi^T C_theta h_psi`` (TLIO's ``H_psi``)."""
        K = self.rows
        Tinv = np.zeros((K, 9, 9))
        Tinv[:, range(9), range(9)] = 1.0
        Tinv[:, 3:6, 0:3] = -skew(self.v[:K])
        Tinv[:, 6:9, 0:3] = -skew(self.p[:K])
        Cnav = Tinv @ self.nav[:K] @ np.swapaxes(Tinv, 1, 2)
        Ct = Cnav[:, 0:3, 0:3]
        Rl = self.R[:K]
        psi = np.arctan2(Rl[:, 1, 0], Rl[:, 0, 0])
        tan_t = -Rl[:, 2, 0] / np.maximum(np.hypot(Rl[:, 0, 0], Rl[:, 1, 0]), 1e-12)
        hpsi = np.stack([np.cos(psi) * tan_t, np.sin(psi) * tan_t, np.ones(K)], axis=1)
        full = None
        if self.full is not None:
            T15 = np.broadcast_to(np.eye(15), (K, 15, 15)).copy()
            T15[:, 0:9, 0:9] = Tinv
            full = T15 @ self.full[:K] @ np.swapaxes(T15, 1, 2)
        d = self.d[:K].copy()
        d[:, 0:9] = np.einsum("kii->ki", Cnav)
        return {"nav": Cnav, "var_yaw": np.einsum("ki,kij,kj->k", hpsi, Ct, hpsi), "full": full, "diag": d}

    def result(
        self, status: str, counters: dict[str, int], init_info: dict, cfg: EkfConfig, wall_s: float
    ) -> EkfResult:
        K = self.rows
        c = self.covariances()
        sq = np.sqrt(np.maximum(c["diag"], 0.0))
        Cnav = c["nav"]
        cal = self.c[:K]
        scaled = cal.shape[1] == 12
        return EkfResult(
            t_s=self.t[:K].copy(),
            p_w_m=self.p[:K].copy(),
            v_w_m_s=self.v[:K].copy(),
            q_wb_xyzw=normalize_quat_xyzw(Rotation.from_matrix(self.R[:K]).as_quat()),
            b_g_rad_s=cal[:, 0:3].copy(),
            b_a_m_s2=cal[:, 3:6].copy(),
            sigma_p_m=sq[:, 6:9],
            sigma_yaw_rad=np.sqrt(np.maximum(c["var_yaw"], 0.0)),
            sigma_v_m_s=sq[:, 3:6],
            sigma_theta_rad=sq[:, 0:3],
            sigma_b_g_rad_s=sq[:, 9:12],
            sigma_b_a_m_s2=sq[:, 12:15],
            cov_p_m2=Cnav[:, 6:9, 6:9].copy(),
            cov_theta_rad2=Cnav[:, 0:3, 0:3].copy(),
            cov_v_m2_s2=Cnav[:, 3:6, 3:6].copy(),
            cov15=c["full"],
            updates=self.update_log(),
            status=status,
            counters=counters,
            init=init_info,
            config=cfg,
            wall_s=wall_s,
            scale_g=cal[:, 6:9].copy() if scaled else None,
            scale_a=cal[:, 9:12].copy() if scaled else None,
            sigma_scale_g=sq[:, 15:18] if scaled else None,
            sigma_scale_a=sq[:, 18:21] if scaled else None,
        )


# ----------------------------------------------------------------------------------------------
# The driver


def run_ekf(
    seq: Sequence,
    source: MeasurementSource | None,
    config: EkfConfig = EkfConfig(),
    init: str | InitialState = "gt",
    progress: bool = False,
) -> EkfResult:
    """Run the EKF over ``seq`` with measurements from ``source`` (``None``: propagation only).

    ``init``: ``"gt"``, ``"static"``, ``"device"`` or an :class:`InitialState` (its ``t_s`` is rounded to
    the IMU grid). The covariance algebra is on small matrices (<= 141x141): multithreaded BLAS only
    adds overhead there (a 141x141 Cholesky: 0.3 ms on one thread, 145 ms with two on a busy 2-core
    machine), so the run is single-threaded.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _Driver(seq, source, config, init, progress).run()


def _clone_grid(imu: ImuStream, k0: int, cfg: EkfConfig) -> tuple[int, _Grid]:
    """Samples per clone interval and the clone grid from ``k0``; the rates must divide."""
    s_f = imu.imu_rate_hz / cfg.update_rate_hz
    s = int(round(s_f))
    if s < 1 or abs(s_f - s) > 1e-6:
        raise LioError(
            f"update rate {cfg.update_rate_hz:g} Hz must divide the IMU rate {imu.imu_rate_hz:g} Hz",
            field="update_rate_hz",
        )
    W_f = cfg.window_s * imu.imu_rate_hz
    W = int(round(W_f))
    if abs(W_f - W) > 1e-6 or W % s:
        raise LioError(f"window {cfg.window_s:g} s must be a whole number of clone intervals", field="window_s")
    n_int = (len(imu) - 1 - k0) // s
    if n_int < 1:
        raise LioError("sequence shorter than one clone interval after initialisation")
    return s, _Grid(k0 + s * np.arange(n_int + 1), W, W // s)


class _Driver:
    """One run of :class:`ErrorStateEkf` over a sequence: propagate, clone, update, log, check."""

    def __init__(
        self, seq: Sequence, source: MeasurementSource | None, cfg: EkfConfig, init: str | InitialState, progress: bool
    ) -> None:
        self.wall0 = time.perf_counter()
        self.seq, self.cfg, self.progress = seq, cfg, progress
        self.imu = imu = prepare_imu(seq, cfg.imu)
        self.x0 = initial_state(seq, imu, init, cfg.init, cfg.imu)
        self.steps, self.grid = _clone_grid(imu, self.x0.k0, cfg)
        g = self.grid
        self.n_int = g.k_int.shape[0] - 1
        self.interval_gap = imu.gap_samples(g.k_int[:-1], g.k_int[1:]) > 0
        k_j = g.k_int[g.nw :]
        self.window_gap = np.zeros(self.n_int + 1, dtype=bool)  # measurement j's window touches a gap
        self.window_gap[g.nw :] = imu.gap_samples(k_j - g.W, k_j) > 0
        self.window_s = g.W * imu.dt_s
        T_int = self.steps * imu.dt_s
        self.ekf = ErrorStateEkf(self.x0, g.n_slots, T_int, gravity_w(cfg.imu.gravity_m_s2), cfg.scale_sigma)
        self.gap_F, self.gap_Q = _gap_model(cfg, T_int, imu.noise, self.ekf.ne)
        self.prop = _Propagator(imu, self.x0.k0, self.steps, self.n_int, cfg)
        self.use_updates = source is not None and self.n_int >= g.nw
        self.meas: Any = None
        if source is not None and self.use_updates:
            self.meas = (
                _OpenLoopMeasurements(seq, imu, g, source, cfg)
                if cfg.loop == "open"
                else _ClosedLoopMeasurements(imu, g, source, cfg)
            )
        n_updates = max(self.n_int + 1 - g.nw, 0) if self.use_updates else 0
        self.log = _Log(self.n_int + 1, n_updates, cfg.log_full_cov, self.ekf.ne)
        t_start = float(imu.t_s[self.x0.k0])
        self.gate = Gate(cfg, t_start, t_start + g.W * imu.dt_s)
        self.monitor = DivergenceMonitor(cfg)
        cols = self.ekf.slot_cols
        NS = g.n_slots
        self.pair_cols = np.concatenate([np.repeat(cols[:, None], NS, 1), np.repeat(cols[None], NS, 0)], axis=2)
        self.cnt = dict.fromkeys(("updates", *_COUNTER_OF.values(), "gap_intervals", "velocity_resets"), 0)
        self.gap_run_s = 0.0
        self.zupt = _ZuptUpdates(seq, imu, g, cfg, source, self.x0) if zupt_enabled(seq, cfg.zupt) else None

    def run(self) -> EkfResult:
        ekf, log, imu, g = self.ekf, self.log, self.imu, self.grid
        ekf.clone(0)
        log.state(float(imu.t_s[self.x0.k0]), ekf)
        status = "ok"
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=self.n_int, desc=f"ekf {self.seq.name}", unit="int", mininterval=0.5)
        for m in range(self.n_int):
            self._propagate(m)
            j = m + 1
            ekf.clone(j % g.n_slots)
            t_j = float(imu.t_s[g.k_int[j]])
            why = self._update(j, t_j) if self.use_updates and j >= g.nw else None
            if self.zupt is not None and self.zupt.stance[j]:
                self.zupt.update(t_j, ekf, self.prop)
            log.state(t_j, ekf)
            why = why or self.monitor.after_interval(ekf, j)
            if bar is not None and m % 200 == 0:
                bar.update(min(200, self.n_int - m))
            if why:
                status = f"diverged at t={t_j:.2f} s: {why}"
                break
        if bar is not None:
            bar.close()
        res = log.result(status, self._counters(), {**self.x0.info}, self.cfg, time.perf_counter() - self.wall0)
        res.zupt = self.zupt.log() if self.zupt is not None else None
        if status == "ok":
            why = self._implausible(res)
            res.status = f"diverged {why}" if why else status
        return res

    def _implausible(self, res: EkfResult) -> str | None:
        """:mod:`filter.health`'s checks of the finished run (tilt at rest-like samples, the network's
        whitened innovations ``r^T R^-1 r`` of every attempted update)."""
        cfg, imu, u = self.cfg, self.imu, res.updates
        tried = (u.outcome == Outcome.ACCEPTED) | (u.outcome == Outcome.GATED)
        return tilt_divergence(
            res.t_s, res.q_wb_xyzw, imu.t_s, imu.gyro_rad_s, imu.acc_m_s2, cfg.health, cfg.imu.gravity_m_s2
        ) or residual_divergence(u.t_s[tried], mahalanobis_sq(u.innovation[tried], u.R[tried]), cfg.health)

    def _counters(self) -> dict[str, int]:
        out = dict(self.imu.counters)
        out.update(self.cnt)
        out["gate_recoveries"] = self.gate.recoveries
        out["relinearisations"] = self.prop.relinearisations
        out["source_calls"] = self.meas.calls if self.meas is not None else 0
        out.update(self.zupt.counters() if self.zupt is not None else _ZuptUpdates.no_counters())
        return out

    def _propagate(self, m: int) -> None:
        """Interval ``m``: IMU propagation, or the blind model across a gap (velocity reset after a long one)."""
        ekf = self.ekf
        if self.interval_gap[m]:
            self.cnt["gap_intervals"] += 1
            self.gap_run_s += ekf.interval_s
            ekf.propagate_blind(self.gap_F, self.gap_Q)
            return
        if self.gap_run_s > self.cfg.max_gap_s:
            ekf.reset_velocity(self.cfg.gap_reset_sigma_v_m_s)
            self.cnt["velocity_resets"] += 1
        self.gap_run_s = 0.0
        pre, c = self.prop.interval(m, ekf)
        ekf.propagate(pre, c)

    def _update(self, j: int, t_j: float) -> str | None:
        """The 1 s velocity update between clone ``i = j - nw`` and clone ``j``; returns a divergence reason."""
        g, log = self.grid, self.log
        si, sj = (j - g.nw) % g.n_slots, j % g.n_slots
        kj = int(g.k_int[j])
        u = log.new_update(t_j, float(self.imu.t_s[kj - g.W]))
        out, why = self._velocity_update(u, j, si, sj, kj)
        log.u_out[u] = out
        self.cnt["updates"] += 1
        self.cnt[_COUNTER_OF[out]] += 1
        if out == Outcome.ACCEPTED:
            self.gate.passed(t_j)
            self.prop.check_relin = True
        return why

    def _velocity_update(self, u: int, j: int, si: int, sj: int, kj: int) -> tuple[Outcome, str | None]:
        ekf, log, cfg = self.ekf, self.log, self.cfg
        if self.window_gap[j]:
            return Outcome.GAP, None
        h, H, cos_pitch = _measurement_model(ekf.clone_R[si], ekf.clone_p[si], ekf.clone_p[sj], self.window_s, True)
        log.u_h[u] = h
        if cos_pitch < cfg.min_cos_pitch:
            return Outcome.PITCH, None
        z, cov = self.meas(j, ekf)
        log.u_z[u] = z
        if not _finite(z, cov):
            return Outcome.NONFINITE, None
        R = _measurement_cov(cov, cfg.meas_cov_scale, cfg.min_meas_sigma_m_s)
        log.u_R[u] = R
        if not _pd3(R):
            return Outcome.BAD_COV, None
        res = ekf.update(z - h, H, self.pair_cols[si, sj], R, self.gate.threshold(log.u_t[u]))
        if res.outcome == Outcome.BAD_COV:
            return res.outcome, None
        log.u_S[u], log.u_nis[u] = res.S, res.nis
        return res.outcome, self.monitor.after_update(res.nis)


class _ZuptUpdates:
    """Zero-velocity updates at the clones whose IMU sample is in stance (:func:`filter.zupt.stance_mask`)::

    h = v_w,  r = 0 - v_hat,  dv = xi_v - [v_hat]x dtheta  =>  H = [-[v_hat]x, I] on [dtheta, xi_v]
    R = meas_sigma^2 I,  chi-square gated (3 dof, ``gate_chi2``, from the start: unlike the network's
    measurements a ZUPT needs no warm-up, and the first false detections come as the initial rest ends)

    A false detection (a foot or body moving slowly) gives a large NIS and is gated; after
    ``RECOVER_AFTER`` gated ZUPTs in a row (a stance that the filter's velocity cannot explain any more)
    the next one is accepted ungated, so a filter whose velocity drifted can recover.
    """

    _COLS = np.arange(6)
    RECOVER_AFTER = 5

    def __init__(
        self, seq: Sequence, imu: ImuStream, grid: _Grid, cfg: EkfConfig, source: Any, x0: InitialState
    ) -> None:
        stance = stance_mask(imu, cfg.zupt, cfg.imu.gravity_m_s2, source, x0, grid.W)
        self.label_counts = label_counts(stance, seq.stance_labels)
        self.stance = stance[grid.k_int]
        self.R = np.eye(3) * cfg.zupt.meas_sigma_m_s**2
        self.chi2 = cfg.gate_chi2 if cfg.gating else None
        self.gated_run = self.recoveries = 0
        n = int(np.count_nonzero(self.stance))
        self.t, self.v = np.empty(n), np.empty((n, 3))
        self.nis, self.out = np.full(n, np.nan), np.zeros(n, dtype=np.int8)
        self.rows = 0

    def update(self, t_s: float, ekf: ErrorStateEkf, prop: _Propagator) -> None:
        u = self.rows
        self.t[u], self.v[u] = t_s, ekf.v
        H = np.concatenate([-skew(ekf.v), np.eye(3)], axis=1)
        gate = self.chi2
        if gate is not None and self.gated_run >= self.RECOVER_AFTER:
            gate = None
            self.recoveries += 1
        res = ekf.update(-ekf.v, H, self._COLS, self.R, gate)
        self.nis[u], self.out[u] = res.nis, res.outcome
        self.gated_run = self.gated_run + 1 if res.outcome == Outcome.GATED else 0
        if res.outcome == Outcome.ACCEPTED:
            prop.check_relin = True
        self.rows += 1

    def log(self) -> ZuptLog:
        u = self.rows
        return ZuptLog(self.t[:u].copy(), self.v[:u].copy(), self.nis[:u].copy(), self.out[:u].copy())

    def counters(self) -> dict[str, int]:
        out = self.out[: self.rows]
        return {
            "zupt_updates": int(self.rows),
            "zupt_accepted": int(np.count_nonzero(out == Outcome.ACCEPTED)),
            "zupt_gated": int(np.count_nonzero(out == Outcome.GATED)),
            "zupt_gate_recoveries": self.recoveries,
            **self.label_counts,
        }

    @staticmethod
    def no_counters() -> dict[str, int]:
        return dict.fromkeys(("zupt_updates", "zupt_accepted", "zupt_gated", "zupt_gate_recoveries"), 0)


@njit(cache=True)
def _measurement_cov(cov, scale, min_sigma):
    """``R = scale * sym(cov)`` with each variance floored at ``min_sigma^2``."""
    R = (0.5 * scale) * (cov + cov.T)
    for i in range(3):
        R[i, i] = max(R[i, i], min_sigma * min_sigma)
    return R


@njit(cache=True)
def _finite(z, cov):
    return math.isfinite(z.sum() + cov.sum())
