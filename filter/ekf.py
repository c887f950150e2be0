"""TLIO-style error-state EKF with stochastic cloning, fed by a 1 s mean-velocity measurement source.

State and covariance
--------------------
Nominal state ``R_wb, v_w, p_w, b_g, b_a`` plus pose clones ``(R_c, p_c)`` taken every
``1 / update_rate_hz`` (20 Hz: every 10 samples at 200 Hz; clone times lie *on* IMU samples, so no
partial step is needed). Rotation error global / left, ``R = Exp(dtheta) R_hat``, as TLIO. The
velocity and position errors are kept in *right-invariant* coordinates (SE_2(3), Barrau & Bonnabel)::

    xi_v = dv + [v_hat]x dtheta,   xi_p = dp + [p_hat]x dtheta   (clones: xi_pc = dp_c + [p_c]x dtheta_c)

i.e. error state ``[dtheta, xi_v, xi_p, db_g, db_a]`` (15) + ``(dtheta_c, xi_pc)`` per clone. This is a
linear, state-dependent change of coordinates of TLIO's additive ``[dtheta, dv, dp]``; it matters
because global yaw and translation are unobservable from velocity measurements: in additive
coordinates their direction depends on the estimate, so every update (which moves the estimate)
lets the linearised filter "learn" yaw it cannot know. Measured on the simulator with an exactly
matched IMU model and the oracle (20 runs x 60 s): additive errors gave average NEES position 7.7
(3 expected), yaw 2.4 (1), velocity 5.2 (3); the same filter in invariant coordinates is consistent
(120 runs: position 3.26, yaw 0.91; see ``tests/test_ekf.py``). In these coordinates the navigation
block of the transition is state-independent and the measurement Jacobian annihilates the global
yaw direction at any linearisation point (tested). Everything reported (``EkfResult`` covariances,
``InitialState.P``) is in ordinary additive errors; the conversion is exact to first order.

The clones live in a ring of ``N = window_s * update_rate_hz + 1`` (21) slots, so the covariance is
a fixed 141x141 array: adding clone ``j`` to slot ``j mod N`` overwrites clone ``j - N``, which *is*
its marginalisation (dropping a Gaussian's rows and columns changes nothing else). Clone
``i = j - 20`` is used by the update at clone ``j`` and never again: TLIO's "marginalise clones up to
i", without copying.

Propagation: the IMU between consecutive clones is preintegrated (batched over ``chunk_intervals``
intervals at a bias linearisation point; see :mod:`filter.strapdown`), and the covariance takes ONE
step per interval with TLIO's block structure: ``P_ee <- F P_ee F^T + Q``, ``P_ec <- F P_ec``, clone
block unchanged. The chunk is re-preintegrated when the bias estimate has moved more than
``relin_bg_rad_s`` / ``relin_ba_m_s2`` from its linearisation point.

Measurement (DESIGN section 8)
------------------------------
Between clone ``i`` (``T = window_s`` before) and the newest clone ``j``::

    h = Rz(psi_i)^T (p_j - p_i) / T                (a mean VELOCITY; TLIO's displacement / T)
    dh/d dp_i = -Rz^T / T,   dh/d dp_j = +Rz^T / T
    dh/d dtheta_i = Rz^T [p_j - p_i]x e_z (d psi / d dtheta) / T,
    d psi / d dtheta = [cos psi tan theta, sin psi tan theta, 1]   (TLIO's H_psi, global perturbation)

with ``psi, theta`` the ZYX yaw and pitch of ``R_i`` (:func:`measurement_model`; the filter uses the
same Jacobian mapped to its coordinates, ``dp = xi_p - [p_hat]x dtheta``, which adds a
``dtheta_j`` block). ``R = meas_cov_scale * cov`` of the source (TLIO uses 10 because its
95 %-overlapping network measurements are correlated; for the oracle, whose noise is independent
per request, 1 is the consistent value). Updates are skipped when ``|cos theta_i| < min_cos_pitch``
(yaw ill-defined), when the source returns a non-finite value or a covariance that is not positive
definite, or when the window touches an IMU gap; each is counted. Chi-square gating at
``gate_chi2`` (3 dof, 99 %: 11.345) starts ``gate_start_delay_s`` after initialisation; when nothing
has passed for ``gate_recovery_after_s`` gating is off for ``gate_recovery_duration_s`` (TLIO).

The update is the Joseph form ``(I - KH) P (I - KH)^T + K R K^T``, evaluated in O(n^2) in its
expanded form ``P - K U^T - U K^T + K S K^T`` (``U = P H^T``; algebraically identical because ``KH``
has rank 3; checked against filterpy). Error injection: ``X <- Exp(xi) X_hat`` on SE_2(3) to first
order (``R <- Exp(dtheta) R``, ``v <- Exp(dtheta) v + xi_v``, ``p`` likewise, clones likewise). The
reset Jacobian, ``I - ad(xi_hat) / 2``, is taken as identity (first order; its effect is
``O(|xi_hat| sigma)``, well below 1e-3 relative for the corrections seen here).

Network input (closed loop, TLIO section 2.8)
---------------------------------------------
For ``source.needs_imu`` the 200 samples ``t_i .. t_j - dt`` are put in the network frame from the
filter's own state: ``R0 = Rz(psi_i)^T R_i``, ``Delta R_k`` the rotation from clone ``i`` integrated
from the gyro minus the current ``b_g``, ``x_k <- R0 Delta R_k (x_k - b)``. Vectorised: the filter's
own preintegrated interval rotations (kept for the last 20 intervals) are bias-corrected to the
current ``b_g`` and chained (:func:`window_from_intervals`, 85 us); :func:`build_closed_loop_window`
integrates the 200 samples from scratch with the same scheme (the reference; they agree to
``|b_g - b_lin| * 50 ms``). Unlike TLIO, the current bias estimates are also subtracted from the
samples (``window_subtract_bias``): the network then sees bias-corrected IMU, as from a calibrated
device. Batching (``closed_loop_batch``, default 20): a network call costs about the same for 1
and for 10 windows on a CPU, and the window of update ``j`` only needs clone ``i = j - 20``, which
exists 1 s before ``j`` is due; so when update ``j`` is due, the windows of updates ``j .. j + 19``
are built at once (:func:`build_closed_loop_windows`, each from its clone ``i`` as estimated now
and the current biases) and evaluated in one call. Still causal (window ``j`` uses IMU up to
``t_j`` and estimates from before ``t_j``); the only difference to one call per update is that
clone ``i`` and the biases miss the corrections of up to 19 later updates. Open loop (``loop="open"``): windows from a given orientation (ground truth or the
device's), raw samples as in training, and all source calls batched before the filter runs.

Robustness
----------
The IMU is put on its rate grid first. Non-finite samples, samples missing from the time stamps
(``t`` jumps) and samples inside the canonical ``imu_gaps_s`` intervals are *bad*; runs of at most
``max_interp_samples`` bad samples are linearly interpolated (counted), longer runs are *gaps*: an
interval touching a gap is propagated with a constant-velocity, constant-attitude model and inflated
noise (``gap_gyro_noise_rad_s_sqrthz``, ``gap_acc_noise_m_s2_sqrthz``: honest growth of attitude,
velocity and position uncertainty, never integration of invented IMU), updates whose window touches
it are skipped, and after a gap longer than ``max_gap_s`` the velocity is re-initialised to zero with
``gap_reset_sigma_v_m_s``. Divergence (non-finite or non-PSD covariance, ``|v| > max_speed_m_s``, NIS
above ``diverge_nis`` for ``diverge_nis_streak`` updates in a row) stops the filter with
``status = "diverged at t=... s: reason"`` and returns what was estimated so far.

Output
------
One row per clone (``update_rate_hz``, 20 Hz), the posterior after that clone's update, plus one row
per update attempt (see :class:`EkfResult`). Initialisation: ``"gt"`` (first ground-truth pose and
velocity; the evaluation default), ``"static"`` (accelerometer levelling over the detected initial
rest, zero velocity, gyro bias from the rest mean, yaw 0, with the levelling error's correlation
with the accelerometer bias in the prior), ``"device"`` (as static, yaw — and without a rest,
attitude — from the device's orientation), or an explicit :class:`InitialState`. Without a detected
rest (:func:`filter.rest.initial_rest_samples`), ``static`` levels on the first ``static_min_s`` with
``no_rest_sigma_*`` priors.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from filter.noise import IMU_NOISE_PRESETS, ImuNoise
from filter.rest import RestDetection, initial_attitude, initial_rest_samples
from filter.sources import MeasurementSource
from filter.strapdown import (
    Preintegrated,
    additive_to_invariant,
    cumulative_rotations,
    gyro_step_integrals,
    InvariantStep,
    preintegrate,
    small_exps,
    step_rotvecs,
)
from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import (
    Rotation,
    gravity_w,
    interpolate_positions,
    interpolate_rotations,
    normalize_quat_xyzw,
    rot_z,
    skew,
    so3_exp,
    yaw_rad,
)

__all__ = [
    "EkfConfig",
    "InitialState",
    "UpdateLog",
    "EkfResult",
    "UPDATE_OUTCOMES",
    "run_ekf",
    "measurement_model",
    "joseph_update",
    "build_closed_loop_window",
    "window_from_intervals",
    "build_closed_loop_windows",
    "CHI2_3DOF_99",
]

CHI2_3DOF_99 = 11.345
_DEG = math.pi / 180.0

#: Codes of :attr:`UpdateLog.outcome`.
UPDATE_OUTCOMES = ("accepted", "gated", "nonfinite", "gap", "pitch", "bad_cov")
_ACC, _GATED, _NONFINITE, _GAP, _PITCH, _BADCOV = range(6)


@dataclass(frozen=True)
class EkfConfig:
    """Settings of the EKF (loadable from YAML with :func:`lio.config.from_dict`). SI units."""

    # --- IMU model and propagation
    imu_noise: str = "phone"
    """Preset of :data:`filter.noise.IMU_NOISE_PRESETS` (densities, continuous time)."""
    imu_noise_scale: float = 1.0
    """Multiplies the four preset densities."""
    gravity_m_s2: float = 9.81
    chunk_intervals: int = 100
    """Intervals preintegrated per batch (100 = 5 s at 20 Hz)."""
    relin_bg_rad_s: float = 5e-3
    relin_ba_m_s2: float = 0.05
    """Re-preintegrate when the bias estimate moved this far from the linearisation point. The
    nominal state is bias-corrected to first order (error ~ (db T)^2, 6e-8 rad at 5e-3 rad/s); what
    these bound is the bias at which F and Q are evaluated (0.05 m/s^2 shifts F's velocity-attitude
    coupling by 0.5 %)."""
    # --- clones and measurements
    update_rate_hz: float = 20.0
    """Clone (and update) rate; must divide the IMU rate."""
    window_s: float = 1.0
    """T: time between the two clones of a measurement = network window length."""
    meas_cov_scale: float = 10.0
    """R = scale x source covariance. TLIO's 10 for overlapping network windows; 1 for the oracle."""
    min_meas_sigma_m_s: float = 1e-3
    """Floor on the per-axis measurement sigma (after scaling)."""
    min_cos_pitch: float = 0.05
    """Skip the update when |cos(pitch_i)| is below this (|pitch| > 87 deg: yaw ill-defined)."""
    loop: Literal["closed", "open"] = "closed"
    open_loop_orientation: Literal["gt", "device"] = "gt"
    window_subtract_bias: bool = True
    """Closed loop: subtract the current bias estimates from the window samples (TLIO does not)."""
    source_batch: int = 1024
    """Open loop: windows per source call."""
    closed_loop_batch: int = 20
    """Closed loop with a window-needing source: the windows of this many consecutive updates are
    built together when the first is due (each from its own clone ``i`` and the bias estimates of
    that moment) and sent in one source call; 1 = one call per update, each window from the state
    at its own update (TLIO). Capped at ``window_s * update_rate_hz + 1`` (clone ``i`` must exist)."""
    # --- gating
    gating: bool = True
    gate_chi2: float = CHI2_3DOF_99
    gate_start_delay_s: float = 10.0
    gate_recovery_after_s: float = 0.5
    gate_recovery_duration_s: float = 1.0
    # --- initial state (ground-truth init) and priors
    init_b_g_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    init_b_a_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    init_sigma_roll_pitch_rad: float = 1.0 * _DEG
    init_sigma_yaw_rad: float = 0.1 * _DEG
    init_sigma_v_m_s: float = 0.1
    init_sigma_p_m: float = 1e-3
    init_sigma_bg_rad_s: float = 5e-3
    """Prior on the gyro bias (phone turn-on bias after OS calibration: a few 0.1 deg/s)."""
    init_sigma_ba_m_s2: float = 0.1
    """Prior on the accelerometer bias (phone: a few mg to 10 mg)."""
    # --- static / device initialisation
    static_window_s: float = RestDetection.block_s
    static_max_s: float = RestDetection.max_s
    static_min_s: float = RestDetection.min_s
    static_gyro_std_max_rad_s: float = RestDetection.gyro_std_max_rad_s
    static_acc_std_max_m_s2: float = RestDetection.acc_std_max_m_s2
    """Initial-rest detection: ``block_s``, ``max_s``, ``min_s`` and the first block's std thresholds
    of :class:`filter.rest.RestDetection`. Without a rest, ``static`` levels on the first ``static_min_s``."""
    static_sigma_v_m_s: float = 0.01
    static_bias_from_rest: bool = True
    """Initialise b_g with the mean gyro over the rest (earth rate, 7e-5 rad/s, is ignored)."""
    no_rest_sigma_v_m_s: float = 1.0
    no_rest_sigma_tilt_rad: float = 5.0 * _DEG
    # --- robustness
    max_interp_samples: int = 4
    gap_gyro_noise_rad_s_sqrthz: float = 0.3
    gap_acc_noise_m_s2_sqrthz: float = 1.0
    max_gap_s: float = 10.0
    gap_reset_sigma_v_m_s: float = 2.0
    max_speed_m_s: float = 50.0
    diverge_nis: float = 1000.0
    diverge_nis_streak: int = 60
    psd_check_interval_s: float = 5.0
    """Period of the full positive-semi-definiteness check (a Cholesky of the whole covariance)."""
    log_full_cov: bool = False
    """Also keep the 15x15 evolving covariance at every clone (diagnostics; 1.8 kB per row)."""

    def __post_init__(self) -> None:
        if self.imu_noise not in IMU_NOISE_PRESETS:
            raise LioError(f"unknown preset {self.imu_noise!r}; choose one of: {', '.join(IMU_NOISE_PRESETS)}",
                           field="imu_noise")
        if self.closed_loop_batch < 1:
            raise LioError(f"closed_loop_batch must be >= 1, got {self.closed_loop_batch}", field="closed_loop_batch")
        positive = ("imu_noise_scale", "gravity_m_s2", "update_rate_hz", "window_s", "meas_cov_scale",
                    "static_window_s", "static_max_s", "static_min_s", "static_gyro_std_max_rad_s",
                    "static_acc_std_max_m_s2", "max_speed_m_s", "gate_chi2", "diverge_nis", "psd_check_interval_s")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise LioError(f"must be a positive number, got {v!r}", field=name)
        for name in ("chunk_intervals", "source_batch", "diverge_nis_streak"):
            if int(getattr(self, name)) < 1:
                raise LioError(f"must be >= 1, got {getattr(self, name)!r}", field=name)
        if self.loop not in ("closed", "open"):
            raise LioError(f"must be 'closed' or 'open', got {self.loop!r}", field="loop")
        if self.open_loop_orientation not in ("gt", "device"):
            raise LioError(f"must be 'gt' or 'device', got {self.open_loop_orientation!r}",
                           field="open_loop_orientation")
        for name in ("init_b_g_rad_s", "init_b_a_m_s2"):
            if len(getattr(self, name)) != 3:
                raise LioError("needs 3 values", field=name)

    @property
    def rest_detection(self) -> RestDetection:
        return RestDetection(block_s=self.static_window_s, max_s=self.static_max_s, min_s=self.static_min_s,
                             gyro_std_max_rad_s=self.static_gyro_std_max_rad_s,
                             acc_std_max_m_s2=self.static_acc_std_max_m_s2, gravity_m_s2=self.gravity_m_s2)

    @property
    def noise(self) -> ImuNoise:
        n = IMU_NOISE_PRESETS[self.imu_noise]
        s = float(self.imu_noise_scale)
        return ImuNoise(n.gyro_noise_density_rad_s_sqrthz * s, n.acc_noise_density_m_s2_sqrthz * s,
                        n.gyro_bias_rw_rad_s2_sqrthz * s, n.acc_bias_rw_m_s3_sqrthz * s)


@dataclass
class InitialState:
    """Filter state and 15x15 covariance (error order dtheta, dv, dp, db_g, db_a) at ``t_s``."""

    t_s: float
    R_wb: np.ndarray
    v_w_m_s: np.ndarray
    p_w_m: np.ndarray
    b_g_rad_s: np.ndarray
    b_a_m_s2: np.ndarray
    P: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class UpdateLog:
    """One row per update attempt (accepted, gated or skipped; see :data:`UPDATE_OUTCOMES`)."""

    t_s: np.ndarray  # (U,) time of clone j
    t_i_s: np.ndarray  # (U,) time of clone i
    z: np.ndarray  # (U, 3) measured mean velocity, network frame [m/s]
    h: np.ndarray  # (U, 3) predicted
    innovation: np.ndarray  # (U, 3) z - h
    S: np.ndarray  # (U, 3, 3) innovation covariance
    R: np.ndarray  # (U, 3, 3) measurement covariance used (scaled)
    nis: np.ndarray  # (U,) r^T S^-1 r (NaN when skipped before it was computed)
    accepted: np.ndarray  # (U,) bool
    outcome: np.ndarray  # (U,) int8 index into UPDATE_OUTCOMES


@dataclass
class EkfResult:
    """Filter output: per-clone state (20 Hz), per-update log, status and counters."""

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
# Pure building blocks (tested on their own)


def measurement_model(R_i: np.ndarray, p_i: np.ndarray, p_j: np.ndarray, T: float, invariant: bool = False):
    """``h = Rz(psi_i)^T (p_j - p_i) / T`` and its Jacobian.

    ``invariant=False``: ``H`` (3, 9) w.r.t. the additive errors ``[dtheta_i, dp_i, dp_j]`` (TLIO's);
    ``invariant=True``: ``H`` (3, 12) w.r.t. the filter's ``[dtheta_i, xi_p_i, dtheta_j, xi_p_j]``
    (``dp = xi_p - [p_hat]x dtheta``, see :func:`invariant_jacobian`). Returns ``(h, H, cos_pitch)``
    with ``cos_pitch = |cos theta_i| >= 0`` (the yaw Jacobian has ``tan theta_i``). Scalar arithmetic:
    this runs once per update.
    """
    r00, r10, r20 = float(R_i[0, 0]), float(R_i[1, 0]), float(R_i[2, 0])
    c_p = math.hypot(r00, r10)
    psi = math.atan2(r10, r00)
    c, s = math.cos(psi), math.sin(psi)
    xi, yi, zi = float(p_i[0]), float(p_i[1]), float(p_i[2])
    xj, yj, zj = float(p_j[0]), float(p_j[1]), float(p_j[2])
    dx, dy, dz = xj - xi, yj - yi, zj - zi
    iT = 1.0 / T
    tan_t = -r20 / c_p if c_p > 0 else math.inf
    h0, h1 = (c * dx + s * dy) * iT, (c * dy - s * dx) * iT
    d0, d1 = h1, -h0  # dh / d psi (third row 0)
    q0, q1 = c * tan_t, s * tan_t  # d psi / d dtheta = [q0, q1, 1]
    ct, st_ = c * iT, s * iT
    h = np.array([h0, h1, dz * iT])
    if not invariant:
        H = np.array([[d0 * q0, d0 * q1, d0, -ct, -st_, 0.0, ct, st_, 0.0],
                      [d1 * q0, d1 * q1, d1, st_, -ct, 0.0, -st_, ct, 0.0],
                      [0.0, 0.0, 0.0, 0.0, 0.0, -iT, 0.0, 0.0, iT]])
        return h, H, c_p
    # rows g_r of Rz^T / T: g0 = (ct, st, 0), g1 = (-st, ct, 0), g2 = (0, 0, iT); the additive dp_i
    # columns are -g_r, so the dtheta_i columns gain (g_r x p_i), the dtheta_j columns get -(g_r x p_j).
    H = np.array([
        [d0 * q0 + st_ * zi, d0 * q1 - ct * zi, d0 + ct * yi - st_ * xi, -ct, -st_, 0.0,
         -st_ * zj, ct * zj, -(ct * yj - st_ * xj), ct, st_, 0.0],
        [d1 * q0 + ct * zi, d1 * q1 + st_ * zi, d1 - st_ * yi - ct * xi, st_, -ct, 0.0,
         -ct * zj, -st_ * zj, st_ * yj + ct * xj, -st_, ct, 0.0],
        [-iT * yi, iT * xi, 0.0, 0.0, 0.0, -iT, iT * yj, -iT * xj, 0.0, 0.0, 0.0, iT]])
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


def _inv_sym3(S: np.ndarray) -> tuple[np.ndarray, float]:
    """Inverse and determinant of a symmetric 3x3 matrix by cofactors (scalar arithmetic)."""
    (a, b, c), (_, e, f), (_, _, i) = S.tolist()
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
    det = a * A + b * B + c * C
    if not det > 0.0:
        raise np.linalg.LinAlgError("innovation covariance not positive definite")
    E, F, I_ = a * i - c * c, b * c - a * f, a * e - b * b
    return np.array([[A, B, C], [B, E, F], [C, F, I_]]) / det, det


def _innovation(P: np.ndarray, cols: np.ndarray, H: np.ndarray, R: np.ndarray, r: np.ndarray):
    """``U = P H^T``, ``S = H P H^T + R`` (symmetrised), ``S^-1`` and the NIS ``r^T S^-1 r``
    (``P`` symmetric: its rows ``cols`` are gathered, cheaper than columns)."""
    HP = H @ P[cols]
    S = HP[:, cols] @ H.T + R
    S = 0.5 * (S + S.T)
    if S.shape == (3, 3):
        Sinv, _ = _inv_sym3(S)
    else:
        Sinv = np.linalg.inv(S)
    return HP.T, S, Sinv, float(r @ Sinv @ r)


def _joseph_apply(P: np.ndarray, U: np.ndarray, S: np.ndarray, Sinv: np.ndarray, r: np.ndarray,
                  work: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """In place: ``P <- (I - KH) P (I - KH)^T + K R K^T = P - K U^T - U K^T + K S K^T`` (exact algebra,
    as ``KH`` has rank k), ``K = U S^-1``. Returns ``(dx, K)``."""
    n, k = U.shape
    if work is None:
        work = np.empty((2, n, 3 * k))
    K = U @ Sinv
    Lw, Rw = work[0], work[1]
    Lw[:, 0:k] = K
    Lw[:, k:2 * k] = U
    Lw[:, 2 * k:3 * k] = -(K @ S)
    Rw[:, 0:k] = U
    Rw[:, k:2 * k] = K
    Rw[:, 2 * k:3 * k] = K
    P -= Lw @ Rw.T
    return K @ r, K


def joseph_update(P: np.ndarray, cols: np.ndarray, H: np.ndarray, R: np.ndarray, r: np.ndarray):
    """Kalman update for a measurement whose Jacobian is ``H`` (k, len(cols)) on the columns ``cols``
    and residual ``r = z - h(x)``: Joseph form ``(I - KH) P (I - KH)^T + K R K^T``, evaluated in
    O(n^2 k). Returns ``(dx, P_new, K, S, nis)``; ``P`` is not modified."""
    U, S, Sinv, nis = _innovation(P, cols, H, R, r)
    P_new = np.array(P, dtype=float)
    dx, K = _joseph_apply(P_new, U, S, Sinv, r)
    P_new = 0.5 * (P_new + P_new.T)
    return dx, P_new, K, S, nis


def _pd3(R: np.ndarray) -> bool:
    """Sylvester's criterion for a symmetric 3x3 matrix (scalar arithmetic)."""
    (a, b, c), (_, d, e), (_, _, f) = R.tolist()
    m2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    return a > 0.0 and m2 > 0.0 and det > 0.0


def build_closed_loop_window(gyro: np.ndarray, acc: np.ndarray, omega_int: np.ndarray, dt: float,
                             R_i: np.ndarray, b_g: np.ndarray, b_a: np.ndarray,
                             subtract_bias: bool = True) -> np.ndarray:
    """Network-frame window (6, W) float32 from the filter state (TLIO section 2.8, vectorised).

    ``gyro``, ``acc`` (W, 3): the raw samples ``t_i .. t_j - dt``; ``omega_int`` (W-1, 3) their step
    integrals. ``x_k <- Rz(psi_i)^T R_i Delta R_k (x_k - b)``, ``Delta R_k`` from the gyro minus ``b_g``
    (:func:`build_closed_loop_windows` with one window).
    """
    return build_closed_loop_windows(gyro, acc, omega_int, dt, np.zeros(1, dtype=np.int64), gyro.shape[0],
                                     np.asarray(R_i)[None], b_g, b_a, subtract_bias)[0]


def window_from_intervals(gyro: np.ndarray, acc: np.ndarray, R_i: np.ndarray, b_g: np.ndarray, b_a: np.ndarray,
                          dR: np.ndarray, J_R: np.ndarray, dR_samples: np.ndarray, b_lin: np.ndarray,
                          subtract_bias: bool = True) -> np.ndarray:
    """:func:`build_closed_loop_window` from the filter's preintegrated intervals (the fast path).

    ``dR``, ``J_R`` (n, 3, 3): the n intervals' rotation deltas and bias Jacobians, preintegrated at
    ``b_lin`` (n, 3); ``dR_samples`` (n, s, 3, 3): every sample's rotation from its interval start.
    The intervals are bias-corrected to the current ``b_g`` (``dR Exp(J_R (b_g - b_lin))``, as in
    propagation) and chained from ``R_i``; the samples inside an interval are not (error below
    ``|b_g - b_lin| * interval``, 5e-5 rad at 1e-3 rad/s).
    """
    d = so3_exp((J_R @ (b_g - b_lin)[:, :, None])[:, :, 0])
    starts = cumulative_rotations(dR @ d)[:-1]  # (n, 3, 3) rotation of each interval start from R_i
    R0 = rot_z(-yaw_rad(R_i)) @ R_i
    Rk = ((R0 @ starts)[:, None] @ dR_samples).reshape(-1, 3, 3)
    X = np.stack([gyro, acc], axis=2)
    if subtract_bias:
        X = X - np.stack([b_g, b_a], axis=1)
    Y = Rk @ X
    out = np.empty((6, gyro.shape[0]), dtype=np.float32)
    out[0:3] = Y[:, :, 0].T
    out[3:6] = Y[:, :, 1].T
    return out


def build_closed_loop_windows(gyro: np.ndarray, acc: np.ndarray, omega_int: np.ndarray, dt: float,
                              k_starts: np.ndarray, W: int, R_i: np.ndarray, b_g: np.ndarray, b_a: np.ndarray,
                              subtract_bias: bool = True) -> np.ndarray:
    """:func:`build_closed_loop_window` for B windows at once, (B, 6, W) float32.

    Window ``b`` covers samples ``k_starts[b] .. k_starts[b] + W - 1`` of the whole-sequence arrays
    ``gyro``, ``acc`` (N, 3), ``omega_int`` (N-1, 3), and starts from its clone's ``R_i[b]``. The
    rotations are integrated once over the union span: ``C_k`` from the span start, and the
    rotation of sample ``k`` from window start ``a`` is ``C_a^T C_k``, so
    ``x_k <- Rz(psi_i)^T R_i C_a^T (C_k (x_k - b))`` (same numbers as the single-window integrator).
    """
    k_starts = np.asarray(k_starts, dtype=np.int64)
    a0, a1 = int(k_starts.min()), int(k_starts.max()) + W
    g, x_a = gyro[a0:a1], acc[a0:a1]
    phi, _ = step_rotvecs(omega_int[a0:a1 - 1], g, dt, b_g, jacobian=False)
    C = cumulative_rotations(so3_exp(phi))  # (L, 3, 3)
    X = np.stack([g, x_a], axis=2)  # (L, 3, 2)
    if subtract_bias:
        X = X - np.stack([b_g, b_a], axis=1)
    Y = C @ X  # (L, 3, 2)
    off = k_starts - a0
    R_i = np.asarray(R_i, dtype=float).reshape(-1, 3, 3)
    R0 = rot_z(-yaw_rad(R_i)) @ R_i  # (B, 3, 3)
    M = R0 @ np.swapaxes(C[off], 1, 2)  # (B, 3, 3)
    Yw = np.lib.stride_tricks.sliding_window_view(Y, W, axis=0)[off]  # (B, 3, 2, W)
    out = np.einsum("bij,bjcw->bciw", M, Yw).reshape(-1, 6, W)  # c: gyro then acc
    return out.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Input preparation


@dataclass
class _Imu:
    t: np.ndarray  # (N,) grid times
    gyro: np.ndarray
    acc: np.ndarray
    omega_int: np.ndarray  # (N-1, 3)
    gap: np.ndarray  # (N,) bool: sample inside a gap (not usable)
    gap_cum: np.ndarray  # (N+1,) prefix count of gap samples
    grid_index: np.ndarray  # (len(seq.imu.t_s),) grid index of every given sample
    dt: float
    rate: float
    counters: dict[str, int]


def _parse_gaps(attrs: dict) -> list[tuple[float, float]]:
    g = attrs.get("imu_gaps_s") if attrs else None
    if g is None:
        return []
    if isinstance(g, (str, bytes)):
        try:
            g = json.loads(g)
        except ValueError:
            return []
    out = []
    for item in g:
        try:
            a, b = float(item[0]), float(item[1])
        except (TypeError, ValueError, IndexError):
            continue
        out.append((a, b))
    return out


def _prepare_imu(seq: Sequence, cfg: EkfConfig) -> _Imu:
    rate = float(seq.imu_rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise LioError(f"imu_rate_hz must be positive, got {seq.imu_rate_hz}", path=seq.name, field="imu_rate_hz")
    dt = 1.0 / rate
    t = np.asarray(seq.imu.t_s, dtype=float)
    if t.ndim != 1 or t.shape[0] < 2 or not np.all(np.isfinite(t)):
        raise LioError("needs at least 2 finite timestamps", path=seq.name, field="imu/t")
    idx = np.rint((t - t[0]) * rate).astype(np.int64)
    if np.any(np.diff(idx) <= 0):
        i = int(np.argmax(np.diff(idx) <= 0))
        raise LioError(f"timestamps not increasing on the {rate:g} Hz grid at row {i + 1}", path=seq.name,
                       field="imu/t")
    n = int(idx[-1]) + 1
    gyro = np.full((n, 3), np.nan)
    acc = np.full((n, 3), np.nan)
    gyro[idx] = np.asarray(seq.imu.gyro_rad_s, dtype=float)
    acc[idx] = np.asarray(seq.imu.acc_m_s2, dtype=float)
    tg = t[0] + np.arange(n) * dt
    given_bad = ~(np.isfinite(gyro[idx]).all(axis=1) & np.isfinite(acc[idx]).all(axis=1))
    bad = ~(np.isfinite(gyro).all(axis=1) & np.isfinite(acc).all(axis=1))
    n_flagged = 0
    for a, b in _parse_gaps(seq.attrs):
        inside = (tg > a + 1e-9) & (tg < b - 1e-9)
        n_flagged += int(np.count_nonzero(inside & ~bad))
        bad |= inside
    counters = {"imu_samples": n, "imu_nonfinite": int(np.count_nonzero(given_bad)),
                "imu_missing": n - t.shape[0], "imu_flagged_gap": n_flagged, "imu_interpolated": 0,
                "imu_gap_samples": 0, "imu_gaps": 0}
    good = ~bad
    if np.count_nonzero(good) < 2:
        raise LioError("fewer than 2 finite IMU samples", path=seq.name, field="imu")
    gap = np.zeros(n, dtype=bool)
    if bad.any():
        # Runs of bad samples: short interior runs are interpolated, the others are gaps.
        d = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
        starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
        for s0, e0 in zip(starts, ends):
            if e0 - s0 <= cfg.max_interp_samples and s0 > 0 and e0 < n:
                counters["imu_interpolated"] += int(e0 - s0)
            else:
                gap[s0:e0] = True
                counters["imu_gaps"] += 1
        counters["imu_gap_samples"] = int(np.count_nonzero(gap))
        gi = np.nonzero(good)[0]
        bi = np.nonzero(bad)[0]
        for arr in (gyro, acc):
            for c in range(3):
                arr[bi, c] = np.interp(bi, gi, arr[gi, c])
    cubic_ok = None
    if gap.any():
        # a step may use the cubic only if samples k-1 .. k+2 are all outside gaps
        gpad = np.concatenate([[True], gap, [True, True]])
        cubic_ok = ~(gpad[0:n - 1] | gpad[1:n] | gpad[2:n + 1] | gpad[3:n + 2])
    omega_int = gyro_step_integrals(gyro, dt, cubic_ok)
    gap_cum = np.concatenate([[0], np.cumsum(gap)])
    return _Imu(tg, gyro, acc, omega_int, gap, gap_cum, idx, dt, rate, counters)


# ----------------------------------------------------------------------------------------------
# Initialisation


def _p0(cfg: EkfConfig, sig_rp: float, sig_yaw: float, sig_v: float, sig_p: float, sig_bg: float,
        sig_ba: float) -> np.ndarray:
    return np.diag(np.array([sig_rp, sig_rp, sig_yaw, sig_v, sig_v, sig_v, sig_p, sig_p, sig_p,
                             sig_bg, sig_bg, sig_bg, sig_ba, sig_ba, sig_ba], dtype=float) ** 2)


def _init_gt(seq: Sequence, imu: _Imu, cfg: EkfConfig) -> tuple[int, InitialState]:
    if seq.gt is None:
        raise LioError("init 'gt' needs ground truth", path=seq.name, field="gt")
    gt = seq.gt
    k0 = int(np.searchsorted(imu.t, gt.t_s[0] - 1e-9))
    if k0 >= imu.t.shape[0] - 1:
        raise LioError("ground truth starts after the IMU ends", path=seq.name, field="gt/t")
    t0 = imu.t[k0]
    R = interpolate_rotations(np.array([t0]), gt.t_s, gt.q_wb_xyzw).as_matrix()[0]
    p = interpolate_positions(np.array([t0]), gt.t_s, gt.p_w_m)[0]
    if gt.v_w_m_s is not None:
        v = interpolate_positions(np.array([t0]), gt.t_s, gt.v_w_m_s)[0]
        vsrc = "gt/v"
    else:
        vel = np.gradient(gt.p_w_m, gt.t_s, axis=0) if gt.t_s.shape[0] > 1 else np.zeros((1, 3))
        v = interpolate_positions(np.array([t0]), gt.t_s, vel)[0]
        vsrc = "finite differences of gt/p"
    P = _p0(cfg, cfg.init_sigma_roll_pitch_rad, cfg.init_sigma_yaw_rad, cfg.init_sigma_v_m_s, cfg.init_sigma_p_m,
            cfg.init_sigma_bg_rad_s, cfg.init_sigma_ba_m_s2)
    st = InitialState(float(t0), R, v, p, np.array(cfg.init_b_g_rad_s, float), np.array(cfg.init_b_a_m_s2, float), P,
                      {"method": "gt", "velocity_from": vsrc})
    return k0, st


def _init_static(seq: Sequence, imu: _Imu, cfg: EkfConfig, use_device: bool) -> tuple[int, InitialState]:
    g = cfg.gravity_m_s2
    m = int(np.argmax(imu.gap)) if imu.gap.any() else imu.t.shape[0]  # a rest ends at the first gap
    n_rest = initial_rest_samples(imu.t[:m], imu.gyro[:m], imu.acc[:m], cfg.rest_detection)
    if use_device and seq.device_q_wb_xyzw is None:
        raise LioError("init 'device' needs device/q_xyzw", path=seq.name, field="device/q_xyzw")
    R_dev = None
    if use_device:
        R_dev = Rotation.from_quat(np.asarray(seq.device_q_wb_xyzw, float)[0]).as_matrix()
    b_a = np.array(cfg.init_b_a_m_s2, float)
    b_g = np.array(cfg.init_b_g_rad_s, float)
    noise = cfg.noise
    info: dict[str, Any] = {"method": "device" if use_device else "static", "rest_s": n_rest * imu.dt,
                            "rest_detected": n_rest > 0}
    Sba = np.eye(3) * cfg.init_sigma_ba_m_s2 ** 2
    if n_rest > 0:
        a_mean = imu.acc[:n_rest].mean(axis=0)
        R = initial_attitude(a_mean - b_a, at_rest=True, R_device_wb=R_dev)
        T = n_rest * imu.dt
        sig_bg = cfg.init_sigma_bg_rad_s
        if cfg.static_bias_from_rest:
            b_g = imu.gyro[:n_rest].mean(axis=0)
            sig_bg = math.sqrt(noise.gyro_noise_density_rad_s_sqrthz ** 2 / T + (1e-4) ** 2)
        # Levelling error is driven by the accelerometer bias: dtheta = (1/g) e_z x (R db_a).
        ez = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        Mx = ez @ R / g
        P = _p0(cfg, noise.acc_noise_density_m_s2_sqrthz / math.sqrt(T) / g, cfg.init_sigma_yaw_rad,
                cfg.static_sigma_v_m_s, cfg.init_sigma_p_m, sig_bg, cfg.init_sigma_ba_m_s2)
        P[0:3, 0:3] += Mx @ Sba @ Mx.T
        P[0:3, 12:15] = Mx @ Sba
        P[12:15, 0:3] = (Mx @ Sba).T
        rp = Rotation.from_matrix(R).as_euler("ZYX")
        info.update(roll_rad=float(rp[2]), pitch_rad=float(rp[1]))
    else:
        w = max(2, int(round(cfg.static_min_s * imu.rate)))
        R = initial_attitude(imu.acc[:w].mean(axis=0) - b_a, at_rest=False, R_device_wb=R_dev)
        P = _p0(cfg, cfg.no_rest_sigma_tilt_rad, cfg.init_sigma_yaw_rad, cfg.no_rest_sigma_v_m_s, cfg.init_sigma_p_m,
                cfg.init_sigma_bg_rad_s, cfg.init_sigma_ba_m_s2)
    st = InitialState(float(imu.t[0]), R, np.zeros(3), np.zeros(3), b_g, b_a, P, info)
    return 0, st


# ----------------------------------------------------------------------------------------------
# Open-loop windows


def _open_loop_world(seq: Sequence, imu: _Imu, cfg: EkfConfig) -> tuple[np.ndarray, np.ndarray]:
    """World-frame samples ``[R gyro, R acc]`` (N, 6) and yaw (N,) from the open-loop orientation."""
    if cfg.open_loop_orientation == "gt":
        if seq.gt is None:
            raise LioError("open loop with orientation 'gt' needs ground truth", path=seq.name, field="gt")
        rot = interpolate_rotations(imu.t, seq.gt.t_s, seq.gt.q_wb_xyzw)
    else:
        if seq.device_q_wb_xyzw is None:
            raise LioError("open loop with orientation 'device' needs device/q_xyzw", path=seq.name,
                           field="device/q_xyzw")
        rot = interpolate_rotations(imu.t, imu.t[imu.grid_index], np.asarray(seq.device_q_wb_xyzw, float))
    R = rot.as_matrix()
    xw = np.concatenate([np.einsum("nij,nj->ni", R, imu.gyro), np.einsum("nij,nj->ni", R, imu.acc)], axis=1)
    return xw, yaw_rad(R)


def _open_loop_windows(xw: np.ndarray, yaw: np.ndarray, k_starts: np.ndarray, W: int) -> np.ndarray:
    """Network-frame windows (B, 6, W) float32 starting at samples ``k_starts``."""
    win = np.lib.stride_tricks.sliding_window_view(xw, W, axis=0)[k_starts]  # (B, 6, W)
    RzT = rot_z(-yaw[k_starts])
    out = np.empty(win.shape, dtype=np.float32)
    out[:, 0:3] = RzT @ win[:, 0:3]
    out[:, 3:6] = RzT @ win[:, 3:6]
    return out


def _check_source_output(z, cov, B: int) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(z, dtype=float)
    cov = np.asarray(cov, dtype=float)
    if z.shape != (B, 3):
        raise LioError(f"measurement source returned z of shape {z.shape}, expected ({B}, 3)", field="source")
    if cov.shape != (B, 3, 3):
        raise LioError(f"measurement source returned cov of shape {cov.shape}, expected ({B}, 3, 3)", field="source")
    return z, cov


# ----------------------------------------------------------------------------------------------
# BLAS threads: the filter's matrices are small (<= 141x141); multithreaded OpenBLAS on them is
# slower even on an idle machine and collapses on a loaded one (a 141x141 Cholesky: 0.3 ms on one
# thread, 145 ms with two threads on a busy 2-core box). The run is therefore single-threaded.


def run_ekf(seq: Sequence, source: MeasurementSource | None, config: EkfConfig = EkfConfig(),
            init: str | InitialState = "gt", progress: bool = False) -> EkfResult:
    """Run the EKF over ``seq`` with measurements from ``source`` (``None``: propagation only).

    ``init``: ``"gt"``, ``"static"``, ``"device"`` or an :class:`InitialState` (its ``t_s`` is rounded to
    the IMU grid). See the module docstring for everything else.
    """
    from threadpoolctl import threadpool_limits

    # the covariance algebra is on small matrices: multithreaded BLAS only adds overhead
    # (a 141x141 Cholesky took 145 ms instead of 0.3 ms with OpenBLAS threads on a busy machine)
    with threadpool_limits(limits=1, user_api="blas"):
        return _run_ekf(seq, source, config, init, progress)


def _run_ekf(seq: Sequence, source: MeasurementSource | None, config: EkfConfig, init: str | InitialState,
             progress: bool) -> EkfResult:
    wall0 = time.perf_counter()
    cfg = config
    imu = _prepare_imu(seq, cfg)
    counters = dict(imu.counters)
    dt = imu.dt
    s_f = imu.rate / cfg.update_rate_hz
    s = int(round(s_f))
    if s < 1 or abs(s_f - s) > 1e-6:
        raise LioError(f"update rate {cfg.update_rate_hz:g} Hz must divide the IMU rate {imu.rate:g} Hz",
                       field="update_rate_hz")
    W_f = cfg.window_s * imu.rate
    W = int(round(W_f))
    if abs(W_f - W) > 1e-6 or W % s:
        raise LioError(f"window {cfg.window_s:g} s must be a whole number of clone intervals", field="window_s")
    nw = W // s  # clone intervals per measurement (20)
    NS = nw + 1  # clone slots (21)
    n = 15 + 6 * NS

    if isinstance(init, InitialState):
        k0 = int(np.clip(np.rint((init.t_s - imu.t[0]) * imu.rate), 0, imu.t.shape[0] - 2))
        st = init
        init_info = {"method": "given", **init.info}
    elif init == "gt":
        k0, st = _init_gt(seq, imu, cfg)
        init_info = dict(st.info)
    elif init in ("static", "device"):
        k0, st = _init_static(seq, imu, cfg, init == "device")
        init_info = dict(st.info)
    else:
        raise LioError(f"unknown init {init!r}; choose gt, static or device", field="init")
    init_info["t_s"] = float(imu.t[k0])

    n_int = (imu.t.shape[0] - 1 - k0) // s
    if n_int < 1:
        raise LioError("sequence shorter than one clone interval after initialisation", path=seq.name)
    # Interval gap flags and window validity from the gap prefix counts.
    k_int = k0 + s * np.arange(n_int + 1)
    gc = imu.gap_cum
    interval_gap = (gc[k_int[1:] + 1] - gc[k_int[:-1]]) > 0

    noise = cfg.noise
    g_w = gravity_w(cfg.gravity_m_s2)
    T_int = s * dt

    # --- measurements up front for open loop
    use_updates = source is not None and n_int >= nw
    open_Z = open_C = None
    needs_imu = bool(getattr(source, "needs_imu", False)) if source is not None else False
    n_src_calls = 0
    if use_updates and cfg.loop == "open":
        js = np.arange(nw, n_int + 1)
        ki = k_int[js - nw]
        valid = (gc[ki + W + 1] - gc[ki]) == 0
        open_Z = np.full((n_int + 1, 3), np.nan)
        open_C = np.full((n_int + 1, 3, 3), np.nan)
        jv = js[valid]
        world = _open_loop_world(seq, imu, cfg) if needs_imu else None
        for b0 in range(0, jv.shape[0], cfg.source_batch):
            jb = jv[b0:b0 + cfg.source_batch]
            kb = k_int[jb - nw]
            imu_n = _open_loop_windows(world[0], world[1], kb, W) if needs_imu else None
            z, cov = source(imu.t[kb], imu.t[kb + W], imu_n)
            n_src_calls += 1
            z, cov = _check_source_output(z, cov, jb.shape[0])
            open_Z[jb], open_C[jb] = z, cov

    # --- state
    R = np.array(st.R_wb, float)
    v = np.array(st.v_w_m_s, float)
    p = np.array(st.p_w_m, float)
    bg = np.array(st.b_g_rad_s, float)
    ba = np.array(st.b_a_m_s2, float)
    P = np.zeros((n, n))
    T0 = additive_to_invariant(v, p)
    P[:15, :15] = T0 @ np.asarray(st.P, float) @ T0.T  # the prior is given in additive errors
    cl_R = np.zeros((NS, 3, 3))
    cl_p = np.zeros((NS, 3))
    work = np.empty((2, n, 9))  # Joseph buffers (3 blocks of k = 3 columns)
    th = np.empty((NS + 1, 3))
    slot_cols = 15 + 6 * np.arange(NS)[:, None] + np.arange(6)
    pair_cols = np.concatenate([np.repeat(slot_cols[:, None], NS, 1), np.repeat(slot_cols[None], NS, 0)], axis=2)

    clone_sel = np.array([0, 1, 2, 6, 7, 8])  # dtheta, xi_p of the evolving state

    def add_clone(slot: int) -> None:
        # rows, then columns: the block [b:b+6, b:b+6] ends up as P[sel, sel] (sel = dtheta, dp)
        b = 15 + 6 * slot
        P[b:b + 6, :] = P[clone_sel, :]
        P[:, b:b + 6] = P[:, clone_sel]
        cl_R[slot] = R
        cl_p[slot] = p

    add_clone(0)

    # --- logs
    K_log = n_int + 1
    L_t = np.empty(K_log)
    L_R = np.empty((K_log, 3, 3))
    L_p = np.empty((K_log, 3))
    L_v = np.empty((K_log, 3))
    L_bg = np.empty((K_log, 3))
    L_ba = np.empty((K_log, 3))
    L_d = np.empty((K_log, 15))
    L_nav = np.empty((K_log, 9, 9))
    L_full = np.empty((K_log, 15, 15)) if cfg.log_full_cov else None
    U_max = max(n_int + 1 - nw, 0) if use_updates else 0
    U_t = np.empty(U_max)
    U_ti = np.empty(U_max)
    U_z = np.full((U_max, 3), np.nan)
    U_h = np.full((U_max, 3), np.nan)
    U_S = np.full((U_max, 3, 3), np.nan)
    U_R = np.full((U_max, 3, 3), np.nan)
    U_nis = np.full(U_max, np.nan)
    U_out = np.zeros(U_max, dtype=np.int8)
    nu = 0
    Pdiag = np.einsum("ii->i", P)  # a view

    def log(idx: int, t: float) -> None:
        L_t[idx] = t
        L_R[idx] = R
        L_p[idx] = p
        L_v[idx] = v
        L_bg[idx] = bg
        L_ba[idx] = ba
        L_d[idx] = Pdiag[:15]
        L_nav[idx] = P[0:9, 0:9]
        if L_full is not None:
            L_full[idx] = P[:15, :15]

    log(0, imu.t[k0])
    nlog = 1

    # --- constants of the gap model
    F_gap = np.eye(15)
    F_gap[6:9, 3:6] = T_int * np.eye(3)
    Q_gap = np.zeros((15, 15))
    qg2, qa2 = cfg.gap_gyro_noise_rad_s_sqrthz ** 2, cfg.gap_acc_noise_m_s2_sqrthz ** 2
    for d in range(3):
        Q_gap[d, d] = qg2 * T_int
        Q_gap[3 + d, 3 + d] = qa2 * T_int
        Q_gap[3 + d, 6 + d] = Q_gap[6 + d, 3 + d] = qa2 * T_int ** 2 / 2
        Q_gap[6 + d, 6 + d] = qa2 * T_int ** 3 / 3
        Q_gap[9 + d, 9 + d] = noise.gyro_bias_rw_rad_s2_sqrthz ** 2 * T_int
        Q_gap[12 + d, 12 + d] = noise.acc_bias_rw_m_s3_sqrthz ** 2 * T_int

    cnt = {k: 0 for k in ("updates", "accepted", "gated", "skipped_nonfinite", "skipped_gap", "skipped_pitch",
                          "skipped_bad_cov", "gate_recoveries", "relinearisations", "gap_intervals",
                          "velocity_resets", "source_calls")}
    out_keys = ("accepted", "gated", "skipped_nonfinite", "skipped_gap", "skipped_pitch", "skipped_bad_cov")
    status = "ok"
    t_start = float(imu.t[k0])
    gate_from = t_start + cfg.gate_start_delay_s
    t_last_pass = max(gate_from, t_start + W * dt)  # recovery counts from the first possible update
    recovery_until = -math.inf
    nis_streak = 0
    psd_every = max(1, int(round(cfg.psd_check_interval_s * cfg.update_rate_hz)))
    vmax2 = cfg.max_speed_m_s ** 2
    min_var = cfg.min_meas_sigma_m_s ** 2
    relin_g, relin_a = cfg.relin_bg_rad_s, cfg.relin_ba_m_s2
    relin_every = max(1, int(round(cfg.update_rate_hz / 4)))  # check the bias drift 4 times a second
    gating, gate_chi2, div_nis = cfg.gating, cfg.gate_chi2, cfg.diverge_nis
    scale = cfg.meas_cov_scale
    pre: Preintegrated | None = None
    c0 = c1 = 0
    check_relin = False
    gap_run = 0.0
    Tw = W * dt
    inv_step = InvariantStep(T_int, g_w)
    # ring of the last NS intervals' preintegrated rotations, for the closed-loop network windows
    rg_dR = np.broadcast_to(np.eye(3), (NS, 3, 3)).copy()
    rg_JR = np.zeros((NS, 3, 3))
    rg_dRs = np.broadcast_to(np.eye(3), (NS, s, 3, 3)).copy()
    rg_bl = np.zeros((NS, 3))
    ring_order = (np.arange(NS)[:, None] - nw + np.arange(nw)) % NS  # [j % NS] -> slots of intervals i..j-1
    n_batch = min(cfg.closed_loop_batch, NS) if needs_imu else 1  # clone i must exist when the batch is built
    bq_j0, bq_z, bq_c = -1, np.zeros((0, 3)), np.zeros((0, 3, 3))
    keep_ring = use_updates and needs_imu and cfg.loop == "closed" and n_batch == 1
    tgrid = imu.t
    gyro_a, acc_a, oint = imu.gyro, imu.acc, imu.omega_int
    eye_n = np.eye(n)

    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=n_int, desc=f"ekf {seq.name}", unit="int", mininterval=0.5)
        except ImportError:  # pragma: no cover
            bar = None

    def diverged(t: float, why: str) -> str:
        return f"diverged at t={t:.2f} s: {why}"

    for m in range(n_int):
        kk = k0 + m * s
        # ---------------- propagation over one clone interval
        if interval_gap[m]:
            cnt["gap_intervals"] += 1
            gap_run += T_int
            p = p + v * T_int
            Tj = additive_to_invariant(v, p)
            F, Q = F_gap, Tj @ Q_gap @ Tj.T
        else:
            if gap_run > 0.0:
                if gap_run > cfg.max_gap_s:
                    v = np.zeros(3)  # with v_hat = 0, xi_v = dv: its rows can be reset directly
                    P[3:6, :] = 0.0
                    P[:, 3:6] = 0.0
                    P[3:6, 3:6] = np.eye(3) * cfg.gap_reset_sigma_v_m_s ** 2
                    cnt["velocity_resets"] += 1
                gap_run = 0.0
            if m >= c1 or (check_relin and m % relin_every == 0
                           and (np.abs(bg - pre.b_g_lin).max() > relin_g or np.abs(ba - pre.b_a_lin).max() > relin_a)):
                if m < c1:
                    cnt["relinearisations"] += 1
                c0, c1 = m, min(n_int, m + cfg.chunk_intervals)
                ka, kb = k0 + c0 * s, k0 + c1 * s
                pre = preintegrate(gyro_a[ka:kb + 1], acc_a[ka:kb + 1], oint[ka:kb], dt, s, bg, ba, noise)
                u_, _, vt_ = np.linalg.svd(R)  # keep R orthonormal against round-off
                R = u_ @ vt_
            if m % relin_every == 0:
                check_relin = False
            c = m - c0
            R, v, p, F, Q = inv_step.step(pre, c, R, v, p, bg, ba)
            if keep_ring:
                sl = m % NS
                rg_dR[sl] = pre.dR[c]
                rg_JR[sl] = pre.J_R[c]
                rg_dRs[sl] = pre.dR_samples[c, :s]
                rg_bl[sl] = pre.b_g_lin
        P[:15, :15] = F @ P[:15, :15] @ F.T + Q
        P[:15, 15:] = F @ P[:15, 15:]
        P[15:, :15] = P[:15, 15:].T
        j = m + 1
        kj = kk + s
        tj = float(tgrid[kj])
        add_clone(j % NS)

        # ---------------- update between clone i (T ago) and clone j
        if use_updates and j >= nw:
            i = j - nw
            si, sj = i % NS, j % NS
            ki = kj - W
            ti = float(tgrid[ki])
            U_t[nu], U_ti[nu] = tj, ti
            if gc[kj + 1] - gc[ki] > 0:
                outcome = _GAP
            else:
                hx, Hs, cpitch = measurement_model(cl_R[si], cl_p[si], cl_p[sj], Tw, invariant=True)
                U_h[nu] = hx
                if cpitch < cfg.min_cos_pitch:
                    outcome = _PITCH
                else:
                    if open_Z is not None:
                        z, cov = open_Z[j], open_C[j]
                    else:
                        if n_batch > 1:
                            if not bq_j0 <= j < bq_j0 + bq_z.shape[0]:
                                # windows of updates j .. j + n_batch - 1 from their clones i (all exist
                                # now) and the current biases; windows touching a gap are zeroed (never used)
                                jj = np.arange(j, min(j + n_batch, n_int + 1))
                                ka = k_int[jj] - W
                                wins = build_closed_loop_windows(gyro_a, acc_a, oint, dt, ka, W, cl_R[(jj - nw) % NS],
                                                                 bg, ba, cfg.window_subtract_bias)
                                wins[(gc[ka + W + 1] - gc[ka]) > 0] = 0.0
                                zz, cc = source(tgrid[ka], tgrid[ka + W], wins)
                                n_src_calls += 1
                                bq_z, bq_c = _check_source_output(zz, cc, jj.shape[0])
                                bq_j0 = j
                            z, cov = bq_z[j - bq_j0], bq_c[j - bq_j0]
                        else:
                            imu_n = None
                            if needs_imu:
                                o = ring_order[j % NS]
                                imu_n = window_from_intervals(gyro_a[ki:kj], acc_a[ki:kj], cl_R[si], bg, ba,
                                                              rg_dR[o], rg_JR[o], rg_dRs[o], rg_bl[o],
                                                              cfg.window_subtract_bias)[None]
                            zz, cc = source(np.array([ti]), np.array([tj]), imu_n)
                            n_src_calls += 1
                            zz, cc = _check_source_output(zz, cc, 1)
                            z, cov = zz[0], cc[0]
                    U_z[nu] = z
                    if not (math.isfinite(float(z.sum())) and math.isfinite(float(cov.sum()))):
                        outcome = _NONFINITE
                    else:
                        Rm = (0.5 * scale) * (cov + cov.T)
                        dg = np.diagonal(Rm)
                        if dg.min() < min_var:
                            Rm = Rm + np.diag(np.maximum(min_var - dg, 0.0))
                        U_R[nu] = Rm
                        cols = pair_cols[si, sj]
                        r = z - hx
                        nis = math.nan
                        if _pd3(Rm):
                            try:
                                U, S, Sinv, nis = _innovation(P, cols, Hs, Rm, r)
                            except np.linalg.LinAlgError:
                                nis = math.nan
                        if not (nis >= 0.0 and math.isfinite(nis)):
                            outcome = _BADCOV
                        else:
                            U_S[nu], U_nis[nu] = S, nis
                            gate = False
                            if gating and tj >= gate_from:
                                if tj < recovery_until:
                                    gate = False
                                elif tj - t_last_pass > cfg.gate_recovery_after_s:
                                    recovery_until = tj + cfg.gate_recovery_duration_s
                                    cnt["gate_recoveries"] += 1
                                else:
                                    gate = True
                            nis_streak = nis_streak + 1 if nis > div_nis else 0
                            if gate and nis > gate_chi2:
                                outcome = _GATED
                            else:
                                outcome = _ACC
                                t_last_pass = tj
                                dx, _ = _joseph_apply(P, U, S, Sinv, r, work)
                                # error injection (reset Jacobian = identity, first order)
                                # X <- Exp(xi) X_hat on SE_2(3), first order in xi (Jl = I; the
                                # dropped term [dtheta]x xi / 2 is second order): R <- Exp(dth) R,
                                # v <- Exp(dth) v + xi_v, p <- Exp(dth) p + xi_p; clones likewise.
                                th[0] = dx[0:3]
                                dxc = dx[15:].reshape(NS, 6)
                                th[1:] = dxc[:, 0:3]
                                E = small_exps(th)
                                E0 = E[0]
                                R = E0 @ R
                                v = E0 @ v + dx[3:6]
                                p = E0 @ p + dx[6:9]
                                bg = bg + dx[9:12]
                                ba = ba + dx[12:15]
                                E = E[1:]
                                cl_R[:] = E @ cl_R
                                cl_p[:] = (E @ cl_p[:, :, None])[:, :, 0] + dxc[:, 3:6]
                                check_relin = True
            U_out[nu] = outcome
            cnt["updates"] += 1
            cnt[out_keys[outcome]] += 1
            nu += 1
            if nis_streak >= cfg.diverge_nis_streak:
                status = diverged(tj, f"NIS above {div_nis:g} for {nis_streak} updates in a row")

        log(nlog, tj)
        nlog += 1
        # ---------------- divergence checks (cheap every interval, full PSD periodically)
        if status == "ok":
            dgl = L_d[nlog - 1]
            vv = float(v @ v)
            dmin = float(dgl.min())
            if not math.isfinite(vv + float(p.sum()) + dmin + float(dgl.max())):
                status = diverged(tj, "state or covariance not finite")
            elif dmin < 0.0:
                status = diverged(tj, "covariance has a negative variance")
            elif vv > vmax2:
                status = diverged(tj, f"|v| = {math.sqrt(vv):.3g} m/s exceeds {cfg.max_speed_m_s:g} m/s")
            elif j % psd_every == 0:
                P += P.T  # re-symmetrise against round-off, then the PSD check
                P *= 0.5
                if not math.isfinite(float(P.sum())):
                    status = diverged(tj, "covariance not finite")
                else:
                    eps = 1e-9 * float(np.trace(P)) / n + 1e-30
                    try:
                        np.linalg.cholesky(P + eps * eye_n)
                    except np.linalg.LinAlgError:
                        status = diverged(tj, "covariance not positive semi-definite")
        if bar is not None and m % 200 == 0:
            bar.update(min(200, n_int - m))
        if status != "ok":
            break
    if bar is not None:
        bar.close()
    counters.update(cnt)
    counters["source_calls"] = n_src_calls

    K = nlog
    Rl = L_R[:K]
    q = normalize_quat_xyzw(Rotation.from_matrix(Rl).as_quat())
    # back to additive (physical) covariances: dv = xi_v - [v]x dtheta, dp = xi_p - [p]x dtheta
    Tinv = np.zeros((K, 9, 9))
    Tinv[:, range(9), range(9)] = 1.0
    Tinv[:, 3:6, 0:3] = -skew(L_v[:K])
    Tinv[:, 6:9, 0:3] = -skew(L_p[:K])
    Cnav = Tinv @ L_nav[:K] @ np.swapaxes(Tinv, 1, 2)
    Ct = Cnav[:, 0:3, 0:3]
    psi = np.arctan2(Rl[:, 1, 0], Rl[:, 0, 0])
    cp = np.maximum(np.hypot(Rl[:, 0, 0], Rl[:, 1, 0]), 1e-12)
    tan_t = -Rl[:, 2, 0] / cp
    hpsi = np.stack([np.cos(psi) * tan_t, np.sin(psi) * tan_t, np.ones(K)], axis=1)
    var_yaw = np.einsum("ki,kij,kj->k", hpsi, Ct, hpsi)
    full = None
    if L_full is not None:
        T15 = np.broadcast_to(np.eye(15), (K, 15, 15)).copy()
        T15[:, 0:9, 0:9] = Tinv
        full = T15 @ L_full[:K] @ np.swapaxes(T15, 1, 2)
    d = L_d[:K].copy()
    d[:, 0:9] = np.einsum("kii->ki", Cnav)
    upd = UpdateLog(t_s=U_t[:nu].copy(), t_i_s=U_ti[:nu].copy(), z=U_z[:nu].copy(), h=U_h[:nu].copy(),
                    innovation=U_z[:nu] - U_h[:nu], S=U_S[:nu].copy(), R=U_R[:nu].copy(), nis=U_nis[:nu].copy(),
                    accepted=U_out[:nu] == _ACC, outcome=U_out[:nu].copy())
    sq = np.sqrt(np.maximum(d, 0.0))
    return EkfResult(
        t_s=L_t[:K].copy(), p_w_m=L_p[:K].copy(), v_w_m_s=L_v[:K].copy(), q_wb_xyzw=q,
        b_g_rad_s=L_bg[:K].copy(), b_a_m_s2=L_ba[:K].copy(),
        sigma_p_m=sq[:, 6:9], sigma_yaw_rad=np.sqrt(np.maximum(var_yaw, 0.0)), sigma_v_m_s=sq[:, 3:6],
        sigma_theta_rad=sq[:, 0:3], sigma_b_g_rad_s=sq[:, 9:12], sigma_b_a_m_s2=sq[:, 12:15],
        cov_p_m2=Cnav[:, 6:9, 6:9].copy(), cov_theta_rad2=Ct.copy(), cov_v_m2_s2=Cnav[:, 3:6, 3:6].copy(),
        cov15=full, updates=upd, status=status, counters=counters,
        init=init_info, config=cfg, wall_s=time.perf_counter() - wall0,
    )
