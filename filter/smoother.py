"""Factor-graph smoother: preintegrated IMU factors + learned mean-velocity factors in gtsam.

The graph (DESIGN section 8)::

    keyframes k = 0..K-1 on the IMU time grid, every ``keyframe_dt_s`` (0.05-0.2 s, default 0.1 s)
    states    X(k) Pose3 (R_wb, p_w), V(k) world velocity, B(k) imuBias.ConstantBias([acc, gyro])
    IMU       CombinedImuFactor(X/V/B(k), X/V/B(k+1)) from PreintegratedCombinedMeasurements
    network   one factor per measurement between keyframes i and j = i + T / keyframe_dt:
              h = Rz(psi_i)^T (p_j - p_i) / T,  residual h - z,  noise meas_cov_scale * cov
    priors    on X(0), V(0), B(0)

**IMU factors.** ``PreintegrationCombinedParams.MakeSharedU(g)`` (world z up, gravity
``[0, 0, -g]``); the :class:`~filter.noise.ImuNoise` densities go in as continuous-time
covariances (``N_g^2 I``, ``N_a^2 I``; bias random walk ``K^2 I``), integration covariance
``integration_sigma^2 I``. Between two IMU samples the *midpoint* of the two samples is held
over the step (second-order for the rate). The bias each interval's preintegration is linearised
about is its bias in the initial values (batch: from the chunked initialisation below; fixed-lag:
the current estimate of the previous keyframe); CombinedImuFactor corrects to first order.

**Network factor.** ``psi_i = atan2(R_i[1,0], R_i[0,0])`` (:func:`lio.geometry.yaw_rad`), ``T`` the
actual ``t_j - t_i``. It is a :class:`gtsam.CustomFactor` with analytic Jacobians in gtsam's
Pose3 convention (retract ``R <- R Exp(dtheta)``, ``p <- p + R dp``, tangent ``[dtheta, dp]``, both
in the body frame; verified numerically in ``tests/test_smoother.py``)::

    dh/d(dp_i)     = -Rz^T R_i / T            dh/d(dp_j) = Rz^T R_j / T
    dh/d(dtheta_i) = (dRz^T/dpsi) (p_j - p_i) / T  (x)  dpsi/d(dtheta_i)
    dpsi/d(dtheta) = [0, a R[0,2] - b R[1,2], b R[1,1] - a R[0,1]] / (a^2 + b^2),  a = R[1,0], b = R[0,0]

At ``a^2 + b^2 < 1e-9`` (body x axis vertical: yaw undefined) the yaw row is set to zero. The
noise is ``noiseModel.Gaussian.Covariance(meas_cov_scale * cov)`` (full 3x3), optionally wrapped in
a Huber or Cauchy m-estimator (``robust_kernel``, threshold ``robust_k`` in whitened units).

**Measurements.** One batched source call per ``source_batch`` requests (once for most
sequences), requests ``(t_i, t_j)`` at keyframe times every ``1 / meas_rate_hz`` s. A source with
``needs_imu`` gets network-frame windows (B, 6, W) float32, channels [gyro, acc]: W = T * rate
samples from ``t_i``, each rotated into the world with an **IMU-only gyro integration seeded by
the initial orientation** (``window_orientation="gyro"``, bias-compensated with the initial gyro
bias estimate) or the sequence's device orientation (``"device"``), then the yaw at ``t_i``
removed (DESIGN section 3). The gyro-only tilt drifts on long sequences; ``window_refine_passes``
(batch mode) rebuilds the windows from the smoother's own orientation and solves again.

**Initial values** (batch). Unless the gyro was calibrated at rest (then the single-pass guess
below is kept: its attitude drift, bias-prior sigma x duration, is under ``init_max_drift_rad``;
counter ``init_chunked``), solved chunk by chunk (``init_chunk_s``, 3 s; see
:func:`_chunked_initial_values`): each chunk starts from the solved state at its first keyframe,
takes its orientation from gyro integration with the *estimated* gyro bias, its velocity from the
measurements (``v_w(c) = Rz(psi_i) z`` placed at the window centre ``c = (t_i + t_j) / 2`` and
interpolated, clamped, to the keyframes) and its positions from trapezoidal integration of those;
a few LM iterations on the chunk's factors, anchored by the priors (first chunk) or the previous
chunk's joint marginal on ``X, V, B``, then fix it. The full batch LM starts from the stitched
result. Pure IMU prediction would drift by metres per minute with phone-grade sensors; the
measurement velocities keep the guess within the network's own drift. ``init_chunk_s = 0`` gives
the former single-pass guess (gyro integration over the whole sequence with the initial bias
estimate, biases at the prior mean): fine after a rest-calibrated start, but on EuRoC (in flight
from the first sample, no rest, ADIS16448 gyro bias ~0.08 rad/s) that orientation was off by
radians within a minute and LM stopped at 50 iterations 12 m off on MH_03_medium. On MH_03 and
V1_01 the chunked start reaches the same optimum (cost to 1e-5) as a start from ground truth.
The fixed-lag mode is causal: it predicts each new keyframe from the current estimate of the
previous one with the preintegrated IMU (``pim.predict``).

**Priors.** ``init="gt"`` (evaluation default): pose at the first keyframe from ground truth
(interpolated), isotropic sigmas ``prior_rot_sigma_rad`` / ``prior_pos_sigma_m``, velocity from
``gt.v`` (or differentiated positions) with ``prior_vel_sigma_m_s``. ``init="static"``: no
ground truth at all: roll/pitch from the mean accelerometer over the initial rest (the device
must be still for at least ``static_init_s``), yaw 0, position 0, velocity 0 (``init="device"``: as
static, but yaw from the device's own orientation at the first keyframe, and without a rest its
whole attitude); tilt sigma
``static_tilt_sigma_rad`` and a loose yaw sigma ``static_yaw_sigma_rad`` (world-frame axes,
rotated into the body tangent: ``R^T diag(s^2) R``). The initial rest is detected from the data
(:func:`filter.rest.initial_rest_samples`, up to ``max_rest_s``). The bias prior is zero-mean (sigmas
``prior_gyro_bias_sigma_rad_s``, ``prior_acc_bias_sigma_m_s2``), except that with
``gyro_bias_from_rest`` the mean gyro over a detected rest of duration D is the gyro bias' prior
mean with sigma ``rest_gyro_bias_sigma_factor * N_g / sqrt(D)``. This matters: the gyro bias
along gravity is nearly unobservable from yaw-free velocity measurements (a heading-rate error
``b`` mimics an acceleration ``b x v`` that the accelerometer bias absorbs), so without it a
phone-grade 60 s walk drifted 4 deg in heading (ATE 1.31 m instead of 0.44 m).

**Robustness.** Non-finite IMU samples are dropped; a step longer than ``imu_gap_factor`` nominal
steps is a gap: up to ``max_imu_gap_s`` it is integrated with the held midpoint and noise
densities inflated by ``gap_noise_inflation`` (variance), longer gaps break the IMU chain (weak
between factors on pose, velocity and bias instead of a CombinedImuFactor); network requests
spanning a gap are not made. Measurements with non-finite ``z`` / ``cov`` or a non-positive-definite
covariance are skipped and counted. A source that raises or returns wrong shapes and an optimiser
exception (``IndeterminantLinearSystemException`` ...) give a ``status`` string, never a crash.

**Optimisers.** Batch: Levenberg-Marquardt driven from Python (:func:`_levenberg_marquardt`):
gtsam's ``LevenbergMarquardtOptimizer`` hands its internal Values to every Python CustomFactor
callback by copy, which made the cost quadratic (a 10-minute walk took 12 min to optimise instead
of 6 s). Fixed-lag: ``IncrementalFixedLagSmoother`` over iSAM2 with QR factorisation (Cholesky hit
``IndeterminantLinearSystem`` on these stiff IMU chains after 10-30 s of data).

**Cost** (``tools/bench_smoother.py``, 2 shared CPU cores): batch ~80-150x real time (10 min: 6000
keyframes, 18000 variables, ~12000 factors, 5 LM iterations in ~7 s) with the single-pass guess;
the chunked initialisation costs about as much again as the final LM or more (EuRoC MH_03_medium,
132 s: 2.7 s of 3.7 s; V1_01_easy, 144 s: 2.7 s of 8.3 s), fixed-lag ~8-12x real time (EuRoC 10-13 s)
(about 10 ms per keyframe update, independent of the sequence length). Marginals
(``marginals=True``) factor the full information matrix once (``gtsam.Marginals``, ~0.1-0.3 s per
minute of data) and query every ``marginals_every``-th keyframe; in fixed-lag mode they are the
causal marginals of the newest keyframe (``marginalCovariance`` per queried step, ~+60 % run time
at every keyframe).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from filter.noise import IMU_NOISE_PRESETS, ImuNoise
from filter.rest import RestDetection, initial_attitude, initial_rest_samples
from filter.sources import MeasurementSource
from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import (
    Rotation,
    interpolate_positions,
    interpolate_rotations,
    rot_z,
    yaw_rad,
)

__all__ = [
    "SmootherConfig",
    "SmootherResult",
    "run_smoother",
    "network_factor",
    "network_error_and_jacobians",
]

_YAW_EPS = 1e-9


@dataclass(frozen=True)
class SmootherConfig:
    """Settings of the factor-graph smoother (SI units). Defaults suit a phone-grade pedestrian."""

    keyframe_dt_s: float = 0.1
    """Keyframe spacing on the IMU grid, 0.05-0.2 s; ``window_s`` must be a multiple of it."""
    window_s: float = 1.0
    """Network window T: measurements connect keyframes T apart."""
    meas_rate_hz: float = 10.0
    """Network measurement rate; at most ``1 / keyframe_dt_s`` (one per keyframe)."""
    meas_cov_scale: float = 1.0
    """Factor covariance = scale x source covariance (TLIO uses 10 for its overlapping 20 Hz windows)."""
    imu_noise: str | ImuNoise = "phone"
    """Key of :data:`filter.noise.IMU_NOISE_PRESETS`, or explicit :class:`~filter.noise.ImuNoise` densities."""
    gravity_m_s2: float = 9.81
    integration_sigma: float = 1e-4
    """Integration uncertainty of the preintegration (covariance ``sigma^2 I`` = 1e-8)."""
    robust_kernel: Literal["none", "huber", "cauchy"] = "none"
    """M-estimator on the network factor."""
    robust_k: float = 1.345
    """Threshold of the kernel in whitened (sigma) units."""
    prior_rot_sigma_rad: float = 0.01
    prior_pos_sigma_m: float = 0.01
    prior_vel_sigma_m_s: float = 0.1
    prior_gyro_bias_sigma_rad_s: float = 0.01
    prior_acc_bias_sigma_m_s2: float = 0.1
    static_init_s: float = RestDetection.min_s
    """Shortest initial rest used for levelling (``init="static"``; without one, the first
    ``static_init_s`` are levelled) and the gyro-bias prior."""
    static_tilt_sigma_rad: float = 0.02
    static_yaw_sigma_rad: float = 0.1
    """Loose yaw prior of the static init. Yaw is unobservable, so the prior only fixes the gauge
    (the batch optimum is the same for any sigma); at 1 rad iSAM2 (fixed-lag) let the heading of the
    whole window wander by +-3 deg on a 60 s walk, at 0.1 rad it tracks the batch solution."""
    static_vel_sigma_m_s: float = 0.05
    gyro_bias_from_rest: bool = True
    """Over a detected initial rest (>= ``static_init_s``), the mean gyro is the gyro-bias prior mean."""
    rest_gyro_bias_sigma_factor: float = 2.0
    """... with sigma = factor x N_g / sqrt(rest duration) (N_g the preset's gyro noise density)."""
    max_rest_s: float = RestDetection.max_s
    """The initial rest is searched for up to this long (other parameters: the
    :class:`filter.rest.RestDetection` defaults)."""
    lag_s: float = 5.0
    """Fixed-lag window; must exceed ``window_s`` + 2 keyframes."""
    max_iterations: int = 50
    lambda_initial: float = 1e-5
    relative_error_tol: float = 1e-5
    absolute_error_tol: float = 1e-5
    fixed_lag_extra_iterations: int = 0
    """Extra ISAM2 update() calls (relinearisation steps) per keyframe."""
    isam_relinearize_threshold: float = 0.05
    """iSAM2 relinearises variables whose update exceeds this (rad / m / m/s)."""
    isam_relinearize_skip: int = 5
    """... checked every this many updates (0.01 / 1 gave the same ATE to 0.3 %, ~1.5x slower)."""
    marginals: bool = False
    marginals_every: int = 10
    """Query the marginal covariance every N-th keyframe (the others are NaN)."""
    imu_gap_factor: float = 2.5
    """A step longer than this many nominal IMU steps is a gap."""
    max_imu_gap_s: float = 0.2
    """Gaps up to this are integrated with inflated noise; longer ones break the IMU chain."""
    gap_noise_inflation: float = 100.0
    window_orientation: Literal["gyro", "device"] = "gyro"
    window_refine_passes: int = 0
    """Batch, ``needs_imu`` sources: rebuild the windows from the solution and re-solve this often."""
    source_batch: int = 2048
    init_chunk_s: float = 3.0
    """Batch initial values are solved chunk by chunk over this many seconds (0: never); see
    :func:`_chunked_initial_values`."""
    init_max_drift_rad: float = 0.1
    """... unless the single-pass guess is trusted: its attitude drift, the gyro-bias prior sigma x the
    sequence duration, is below this (a rest-calibrated gyro). 0: always chunked."""
    init_chunk_iterations: int = 4
    """LM iterations per initialisation chunk (4 and 10 reached the same batch optimum on EuRoC and
    PyShoe; 4 is ~30 % faster overall)."""

    def __post_init__(self) -> None:
        def bad(msg: str, name: str):
            raise LioError(msg, field=name)

        if not 0.05 - 1e-9 <= self.keyframe_dt_s <= 0.2 + 1e-9:
            bad(f"must be in [0.05, 0.2] s, got {self.keyframe_dt_s}", "keyframe_dt_s")
        if not self.window_s > 0:
            bad(f"must be > 0, got {self.window_s}", "window_s")
        r = self.window_s / self.keyframe_dt_s
        if abs(r - round(r)) > 1e-6 or round(r) < 1:
            bad(f"window_s {self.window_s} is not a multiple of keyframe_dt_s {self.keyframe_dt_s}", "window_s")
        if not 0 < self.meas_rate_hz <= 1.0 / self.keyframe_dt_s + 1e-9:
            bad(f"must be in (0, 1 / keyframe_dt_s], got {self.meas_rate_hz}", "meas_rate_hz")
        if isinstance(self.imu_noise, ImuNoise):
            for k, v in dataclasses.asdict(self.imu_noise).items():
                if not (math.isfinite(v) and v > 0):
                    bad(f"{k} must be finite and > 0, got {v}", "imu_noise")
        elif self.imu_noise not in IMU_NOISE_PRESETS:
            bad(f"unknown preset {self.imu_noise!r}; choose one of {', '.join(IMU_NOISE_PRESETS)}", "imu_noise")
        positive = ("meas_cov_scale", "gravity_m_s2", "integration_sigma", "robust_k", "prior_rot_sigma_rad",
                    "prior_pos_sigma_m", "prior_vel_sigma_m_s", "prior_gyro_bias_sigma_rad_s",
                    "prior_acc_bias_sigma_m_s2", "static_init_s", "static_tilt_sigma_rad", "static_yaw_sigma_rad",
                    "static_vel_sigma_m_s", "relative_error_tol", "lambda_initial", "rest_gyro_bias_sigma_factor",
                    "max_rest_s", "isam_relinearize_threshold",
                    "imu_gap_factor", "max_imu_gap_s", "gap_noise_inflation")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(f"must be a finite number > 0, got {v!r}", name)
        if self.robust_kernel not in ("none", "huber", "cauchy"):
            bad(f"must be none, huber or cauchy, got {self.robust_kernel!r}", "robust_kernel")
        if self.window_orientation not in ("gyro", "device"):
            bad(f"must be gyro or device, got {self.window_orientation!r}", "window_orientation")
        if not self.lag_s >= self.window_s + 2 * self.keyframe_dt_s - 1e-9:
            bad(f"must be >= window_s + 2 keyframes ({self.window_s + 2 * self.keyframe_dt_s:g} s), "
                f"got {self.lag_s}", "lag_s")
        for name in ("max_iterations", "marginals_every", "source_batch", "isam_relinearize_skip"):
            if int(getattr(self, name)) < 1:
                bad(f"must be >= 1, got {getattr(self, name)}", name)
        for name in ("fixed_lag_extra_iterations", "window_refine_passes"):
            if int(getattr(self, name)) < 0:
                bad(f"must be >= 0, got {getattr(self, name)}", name)
        if self.absolute_error_tol < 0:
            bad("must be >= 0", "absolute_error_tol")
        min_chunk = self.window_s + self.keyframe_dt_s - 1e-9
        if not (math.isfinite(self.init_chunk_s) and (self.init_chunk_s == 0 or self.init_chunk_s >= min_chunk)):
            bad(f"must be 0 (off) or >= window_s + one keyframe ({self.window_s + self.keyframe_dt_s:g} s), "
                f"got {self.init_chunk_s}", "init_chunk_s")
        if not (math.isfinite(self.init_max_drift_rad) and self.init_max_drift_rad >= 0):
            bad(f"must be >= 0, got {self.init_max_drift_rad}", "init_max_drift_rad")
        if int(self.init_chunk_iterations) < 1:
            bad(f"must be >= 1, got {self.init_chunk_iterations}", "init_chunk_iterations")

    @property
    def rest_detection(self) -> RestDetection:
        return RestDetection(max_s=self.max_rest_s, min_s=self.static_init_s, gravity_m_s2=self.gravity_m_s2)

    @property
    def noise(self) -> ImuNoise:
        return self.imu_noise if isinstance(self.imu_noise, ImuNoise) else IMU_NOISE_PRESETS[self.imu_noise]

    @property
    def window_keyframes(self) -> int:
        return int(round(self.window_s / self.keyframe_dt_s))

    @property
    def meas_stride_keyframes(self) -> int:
        return max(1, int(round(1.0 / (self.meas_rate_hz * self.keyframe_dt_s))))


@dataclass
class SmootherResult:
    """Keyframe states of one smoother run (world frame, SI units).

    ``p_w_m`` / ``q_wb_xyzw`` / ``v_w_m_s`` / ``b_g`` / ``b_a``: batch: the optimum; fixed-lag: the
    causal estimate of each keyframe right after it was added. ``p_lagged_w_m`` / ``q_lagged_wb_xyzw``
    (fixed-lag only): each keyframe's estimate just before it left the window (smoothed over
    ``lag_s``). ``p_sigma_m`` (K, 3, world axes) and ``yaw_sigma_rad`` (K,) with ``marginals``,
    NaN where not queried. ``status`` is ``"ok"``, ``"max_iterations"``, ``"optimizer_failed: ..."``
    or ``"source_error: ..."`` (then the graph holds no network factors). ``final_error`` /
    ``initial_error``: gtsam's ``0.5 * sum(whitened residual^2)`` of the whole graph (batch) or of the
    factors left in the final window, marginal factors included (fixed-lag; no initial error).
    ``counters``: keyframes, factors, variables, net/IMU factors, measurements requested / used /
    non-finite / with a bad covariance / skipped for a gap, IMU samples dropped, gaps inflated /
    chain breaks, whether an initial rest was found (and its length in ms), QR fallbacks.
    """

    mode: str
    init: str
    t_s: np.ndarray
    p_w_m: np.ndarray
    v_w_m_s: np.ndarray
    q_wb_xyzw: np.ndarray
    b_g: np.ndarray
    b_a: np.ndarray
    status: str
    counters: dict[str, int]
    final_error: float
    initial_error: float
    iterations: int
    timings_s: dict[str, float]
    p_sigma_m: np.ndarray | None = None
    yaw_sigma_rad: np.ndarray | None = None
    p_lagged_w_m: np.ndarray | None = None
    q_lagged_wb_xyzw: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status in ("ok", "max_iterations")

    def trajectory(self, lagged: bool = False):
        """The keyframe poses as a :class:`lio.trajectory.Trajectory` (``lagged``: fixed-lag smoothed)."""
        from lio.trajectory import Trajectory

        if lagged:
            if self.p_lagged_w_m is None:
                raise LioError("only fixed-lag results have lagged estimates", field="lagged")
            return Trajectory(self.t_s, self.p_lagged_w_m, self.q_lagged_wb_xyzw)
        return Trajectory(self.t_s, self.p_w_m, self.q_wb_xyzw)


# ----------------------------------------------------------------------------------------------
# The network factor
# ----------------------------------------------------------------------------------------------

def network_error_and_jacobians(R_i: np.ndarray, p_i: np.ndarray, R_j: np.ndarray, p_j: np.ndarray,
                                z: np.ndarray, T: float, want_jacobians: bool = True):
    """Residual ``Rz(psi_i)^T (p_j - p_i) / T - z`` and its 3x6 Jacobians w.r.t. the Pose3 tangents
    ``[dtheta, dp]`` (body frame, gtsam's retract) of pose i and pose j."""
    a, b = R_i[1, 0], R_i[0, 0]
    r2 = a * a + b * b
    psi = math.atan2(a, b)
    c, s = math.cos(psi), math.sin(psi)
    RzT = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    dp = p_j - p_i
    err = RzT @ dp / T - z
    if not want_jacobians:
        return err, None, None
    J_i = np.zeros((3, 6))
    J_j = np.zeros((3, 6))
    if r2 > _YAW_EPS:
        dh_dpsi = np.array([-s * dp[0] + c * dp[1], -c * dp[0] - s * dp[1], 0.0]) / T
        dpsi = np.array([0.0, a * R_i[0, 2] - b * R_i[1, 2], b * R_i[1, 1] - a * R_i[0, 1]]) / r2
        J_i[:, :3] = np.outer(dh_dpsi, dpsi)
    J_i[:, 3:] = -(RzT @ R_i) / T
    J_j[:, 3:] = (RzT @ R_j) / T
    return err, J_i, J_j


def network_factor(key_i: int, key_j: int, z: np.ndarray, T: float, noise_model):
    """A :class:`gtsam.CustomFactor` for one mean-velocity measurement between poses ``key_i``, ``key_j``."""
    import gtsam

    z = np.array(z, dtype=float).reshape(3)
    T = float(T)

    def error_func(this, values, H):
        Pi = values.atPose3(key_i)
        Pj = values.atPose3(key_j)
        err, J_i, J_j = network_error_and_jacobians(Pi.rotation().matrix(), Pi.translation(),
                                                    Pj.rotation().matrix(), Pj.translation(), z, T,
                                                    want_jacobians=H is not None)
        if H is not None:
            H[0] = J_i
            H[1] = J_j
        return err

    return gtsam.CustomFactor(noise_model, [key_i, key_j], error_func)


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------

def _quat_mul(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) scalar-last quaternions."""
    x1, y1, z1, w1 = np.moveaxis(q1, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(q2, -1, 0)
    return np.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
                     w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2], axis=-1)


def _prefix_products(dq: np.ndarray) -> np.ndarray:
    """``P_n = dq_0 dq_1 ... dq_{n-1}`` for n = 0..N (P_0 = identity), (N + 1, 4), by a log-depth scan."""
    x = np.asarray(dq, dtype=float).copy()
    d = 1
    while d < x.shape[0]:
        x[d:] = _quat_mul(x[:-d], x[d:])
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        d *= 2
    return np.concatenate([[[0.0, 0.0, 0.0, 1.0]], x])


def _gyro_increments(t: np.ndarray, gyro: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Quaternions ``Exp((midpoint gyro - bias) dt)`` of each IMU step, (N - 1, 4); bias (3,) or (N - 1, 3)."""
    dt = np.diff(t)[:, None]
    w = 0.5 * (gyro[1:] + gyro[:-1]) - bias
    return Rotation.from_rotvec(w * dt).as_quat()


def _world_to_body_rot_cov(R: np.ndarray, sig_world: np.ndarray) -> np.ndarray:
    """Covariance of the body-frame tangent for world-frame rotation sigmas: ``R^T diag(s^2) R``."""
    return R.T @ np.diag(np.asarray(sig_world, dtype=float) ** 2) @ R


@dataclass
class _Prepared:
    t: np.ndarray  # valid IMU samples
    gyro: np.ndarray
    acc: np.ndarray
    rate: float
    kf: np.ndarray  # keyframe sample indices into t
    interval_kind: np.ndarray  # per keyframe interval: 0 ok, 1 inflated gap, 2 broken chain
    interval_gap_s: np.ndarray
    R0: np.ndarray
    p0: np.ndarray
    v0: np.ndarray
    bias_g0: np.ndarray
    bias_g0_sigma: float
    pose_cov: np.ndarray  # 6x6 body tangent [rot, trans]
    vel_sigma: float
    counters: dict[str, int]
    warnings: list[str]


def _prepare(seq: Sequence, cfg: SmootherConfig, init: str) -> _Prepared:
    t_all = np.asarray(seq.imu.t_s, dtype=float)
    gyro_all = np.asarray(seq.imu.gyro_rad_s, dtype=float)
    acc_all = np.asarray(seq.imu.acc_m_s2, dtype=float)
    rate = float(seq.imu_rate_hz)
    if not (np.isfinite(rate) and rate > 0):
        raise LioError(f"imu_rate_hz must be positive, got {rate}", path=seq.name, field="imu_rate_hz")
    good = np.isfinite(t_all) & np.all(np.isfinite(gyro_all), axis=1) & np.all(np.isfinite(acc_all), axis=1)
    counters: dict[str, int] = {"imu_bad_samples": int(np.sum(~good))}
    warnings: list[str] = []
    t, gyro, acc = t_all[good], gyro_all[good], acc_all[good]
    if t.shape[0] < 2 or np.any(np.diff(t) <= 0):
        raise LioError("needs >= 2 finite IMU samples with strictly increasing time", path=seq.name, field="imu/t")
    if t[-1] - t[0] < cfg.window_s + cfg.keyframe_dt_s:
        raise LioError(f"sequence of {t[-1] - t[0]:.2f} s is shorter than one network window", path=seq.name,
                       field="imu/t")
    # keyframes: first valid sample at or after each target time t0 + k * dt
    n_kf = int(math.floor((t[-1] - t[0]) / cfg.keyframe_dt_s + 1e-6)) + 1
    targets = t[0] + np.arange(n_kf) * cfg.keyframe_dt_s
    kf = np.searchsorted(t, targets - 0.25 / rate, side="left")
    kf = np.unique(np.clip(kf, 0, t.shape[0] - 1))
    # intervals
    nominal = 1.0 / rate
    steps = np.diff(t)
    gap_steps = steps > cfg.imu_gap_factor * nominal
    csum = np.concatenate([[0], np.cumsum(gap_steps)])
    kind = np.zeros(kf.shape[0] - 1, dtype=int)
    gap_s = np.zeros(kf.shape[0] - 1)
    for k in np.nonzero(csum[kf[1:]] - csum[kf[:-1]])[0]:
        a, b = kf[k], kf[k + 1]
        g = float(np.max(steps[a:b]))
        gap_s[k] = g
        kind[k] = 1 if g <= cfg.max_imu_gap_s else 2
    counters["imu_gaps_inflated"] = int(np.sum(kind == 1))
    counters["imu_gaps_broken"] = int(np.sum(kind == 2))
    if counters["imu_bad_samples"]:
        warnings.append(f"dropped {counters['imu_bad_samples']} non-finite IMU samples")
    if counters["imu_gaps_inflated"] or counters["imu_gaps_broken"]:
        warnings.append(f"IMU gaps: {counters['imu_gaps_inflated']} inflated, {counters['imu_gaps_broken']} "
                        f"broke the IMU chain (longest {gap_s.max():.3f} s)")

    # initial rest (for levelling and the gyro bias prior)
    n_rest = initial_rest_samples(t, gyro, acc, cfg.rest_detection)
    rest_dur = n_rest / rate
    at_rest = n_rest > 0
    rest = slice(0, n_rest) if at_rest else t <= t[0] + cfg.static_init_s
    g_rest, a_rest = gyro[rest], acc[rest]
    counters["initial_rest_detected"] = int(at_rest)
    counters["initial_rest_ms"] = int(round(1000 * rest_dur)) if at_rest else 0
    if at_rest and cfg.gyro_bias_from_rest:
        bias_g0 = g_rest.mean(axis=0)
        # the mean of white noise of density N over D seconds has sigma N / sqrt(D)
        bias_g0_sigma = cfg.rest_gyro_bias_sigma_factor * cfg.noise.gyro_noise_density_rad_s_sqrthz / math.sqrt(
            max(rest_dur, 1e-3))
        bias_g0_sigma = float(min(max(bias_g0_sigma, 1e-5), cfg.prior_gyro_bias_sigma_rad_s))
    else:
        bias_g0 = np.zeros(3)
        bias_g0_sigma = cfg.prior_gyro_bias_sigma_rad_s

    t0 = t[kf[0]]
    if init == "gt":
        gt = seq.gt
        if gt is None:
            raise LioError("init='gt' needs ground truth; use init='static'", path=seq.name, field="gt")
        if not gt.t_s[0] - 1e-6 <= t0 <= gt.t_s[-1] + 1e-6:
            raise LioError(f"ground truth does not cover the first keyframe t = {t0:.3f} s", path=seq.name,
                           field="gt/t")
        R0 = interpolate_rotations(np.array([t0]), gt.t_s, gt.q_wb_xyzw).as_matrix()[0]
        p0 = interpolate_positions(np.array([t0]), gt.t_s, gt.p_w_m)[0]
        if gt.v_w_m_s is not None:
            v0 = interpolate_positions(np.array([t0]), gt.t_s, gt.v_w_m_s)[0]
        else:
            h = 0.05
            ta, tb = max(t0 - h, gt.t_s[0]), min(t0 + h, gt.t_s[-1])
            pa, pb = interpolate_positions(np.array([ta, tb]), gt.t_s, gt.p_w_m)
            v0 = (pb - pa) / max(tb - ta, 1e-9)
        pose_cov = np.zeros((6, 6))
        pose_cov[:3, :3] = np.eye(3) * cfg.prior_rot_sigma_rad ** 2
        pose_cov[3:, 3:] = np.eye(3) * cfg.prior_pos_sigma_m ** 2  # isotropic: frame-independent
        vel_sigma = cfg.prior_vel_sigma_m_s
    elif init in ("static", "device"):
        R_dev = None
        if init == "device":
            if seq.device_q_wb_xyzw is None:
                raise LioError("init='device' needs the device's orientation (device/q_xyzw); use init='static'",
                               path=seq.name, field="device/q_xyzw")
            k_dev = int(np.clip(np.searchsorted(seq.imu.t_s, t0), 0, seq.imu.t_s.shape[0] - 1))
            R_dev = Rotation.from_quat(seq.device_q_wb_xyzw[k_dev]).as_matrix()
        if not at_rest and R_dev is None:
            warnings.append(f"static init: the first {cfg.static_init_s:g} s do not look like rest; "
                            "levelling may be off")
        R0 = initial_attitude(a_rest.mean(axis=0), at_rest=at_rest, R_device_wb=R_dev)
        p0 = np.zeros(3)
        v0 = np.zeros(3)
        pose_cov = np.zeros((6, 6))
        pose_cov[:3, :3] = _world_to_body_rot_cov(
            R0, [cfg.static_tilt_sigma_rad, cfg.static_tilt_sigma_rad, cfg.static_yaw_sigma_rad])
        pose_cov[3:, 3:] = np.eye(3) * cfg.prior_pos_sigma_m ** 2
        vel_sigma = cfg.static_vel_sigma_m_s
    else:
        raise LioError(f"must be 'gt', 'static' or 'device', got {init!r}", field="init")
    return _Prepared(t, gyro, acc, rate, kf, kind, gap_s, R0, p0, v0, bias_g0, bias_g0_sigma, pose_cov, vel_sigma,
                     counters, warnings)


def _sample_orientations(prep: _Prepared, R_kf: np.ndarray | None = None,
                         bg_kf: np.ndarray | None = None) -> np.ndarray:
    """R_wb (N, 3, 3) at every valid IMU sample by gyro integration: from ``prep.R0`` with the initial
    bias (``R_kf is None``) or restarted at each keyframe's orientation with its gyro bias."""
    t, gyro = prep.t, prep.gyro
    if R_kf is None:
        P = _prefix_products(_gyro_increments(t, gyro, prep.bias_g0))
        return (Rotation.from_matrix(prep.R0) * Rotation.from_quat(P)).as_matrix()
    kf = prep.kf
    seg = np.clip(np.searchsorted(kf, np.arange(t.shape[0] - 1), side="right") - 1, 0, kf.shape[0] - 1)
    P = Rotation.from_quat(_prefix_products(_gyro_increments(t, gyro, bg_kf[seg])))
    seg_n = np.clip(np.searchsorted(kf, np.arange(t.shape[0]), side="right") - 1, 0, kf.shape[0] - 1)
    start = kf[seg_n]
    R = Rotation.from_matrix(R_kf[seg_n]) * P[start].inv() * P
    return R.as_matrix()


def _build_windows(prep: _Prepared, R_samples: np.ndarray, starts: np.ndarray, W: int) -> np.ndarray:
    """Network-frame windows (B, 6, W) float32 from sample indices ``starts``."""
    idx = starts[:, None] + np.arange(W)[None, :]
    R = R_samples[idx]  # (B, W, 3, 3)
    g_w = np.einsum("bwij,bwj->bwi", R, prep.gyro[idx])
    a_w = np.einsum("bwij,bwj->bwi", R, prep.acc[idx])
    RzT = np.swapaxes(rot_z(yaw_rad(R_samples[starts])), -1, -2)  # (B, 3, 3)
    g_n = np.einsum("bij,bwj->biw", RzT, g_w)
    a_n = np.einsum("bij,bwj->biw", RzT, a_w)
    return np.concatenate([g_n, a_n], axis=1).astype(np.float32)


@dataclass
class _Measurements:
    i: np.ndarray  # keyframe index of the window start
    j: np.ndarray
    T: np.ndarray
    z: np.ndarray  # (M, 3)
    cov: np.ndarray  # (M, 3, 3) already scaled


def _request_pairs(prep: _Prepared, cfg: SmootherConfig) -> tuple[np.ndarray, np.ndarray, int]:
    L = cfg.window_keyframes
    K = prep.kf.shape[0]
    i = np.arange(0, K - L, cfg.meas_stride_keyframes)
    j = i + L
    t = prep.t
    span = t[prep.kf[j]] - t[prep.kf[i]]
    ok = np.abs(span - cfg.window_s) <= 1.5 / prep.rate
    # windows of W samples must lie on a gap-free stretch: sample count matches the time span
    W = int(round(cfg.window_s * prep.rate))
    ok &= (prep.kf[j] - prep.kf[i]) == W
    return i[ok], j[ok], int(np.sum(~ok))


def _query_source(source: MeasurementSource, prep: _Prepared, cfg: SmootherConfig, i: np.ndarray, j: np.ndarray,
                  R_samples: np.ndarray | None, seq: Sequence, counters: dict[str, int]) -> tuple[_Measurements, str]:
    """Ask the source for measurements (batched); returns the usable ones and a status ('' if fine)."""
    t = prep.t
    t_i, t_j = t[prep.kf[i]], t[prep.kf[j]]
    needs_imu = bool(getattr(source, "needs_imu", False))
    W = int(round(cfg.window_s * prep.rate))
    zs, covs = [], []
    empty = _Measurements(np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    try:
        for s in range(0, i.shape[0], cfg.source_batch):
            sl = slice(s, s + cfg.source_batch)
            imu_n = _build_windows(prep, R_samples, prep.kf[i[sl]], W) if needs_imu else None
            z, cov = source(t_i[sl], t_j[sl], imu_n)
            z = np.asarray(z, dtype=float)
            cov = np.asarray(cov, dtype=float)
            n = t_i[sl].shape[0]
            if z.shape != (n, 3) or cov.shape != (n, 3, 3):
                raise ValueError(f"source returned z {z.shape}, cov {cov.shape}; expected ({n}, 3), ({n}, 3, 3)")
            zs.append(z)
            covs.append(cov)
    except Exception as exc:  # noqa: BLE001 - any source failure becomes a status
        counters["meas_source_failed"] = int(i.shape[0])
        return empty, f"source_error: {exc.__class__.__name__}: {exc}"
    if not zs:
        return empty, ""
    z = np.concatenate(zs)
    cov = np.concatenate(covs) * cfg.meas_cov_scale
    finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    counters["meas_nonfinite"] = int(np.sum(~finite))
    cov_sym = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    pd = np.zeros(z.shape[0], dtype=bool)
    if np.any(finite):
        eig = np.linalg.eigvalsh(np.where(finite[:, None, None], cov_sym, np.eye(3)))
        pd = finite & (eig[:, 0] > 1e-12 * np.maximum(eig[:, -1], 1e-300))
    counters["meas_bad_cov"] = int(np.sum(finite & ~pd))
    keep = pd
    counters["meas_used"] = int(np.sum(keep))
    T = (t_j - t_i)[keep]
    return _Measurements(i[keep], j[keep], T, z[keep], cov_sym[keep]), ""


# ----------------------------------------------------------------------------------------------
# Graph construction
# ----------------------------------------------------------------------------------------------

class _GraphBuilder:
    def __init__(self, prep: _Prepared, cfg: SmootherConfig):
        import gtsam

        self.gtsam = gtsam
        self.prep = prep
        self.cfg = cfg
        from gtsam.symbol_shorthand import B, V, X

        self.X, self.V, self.B = X, V, B
        self.params = self._params(1.0)
        self.params_gap = self._params(cfg.gap_noise_inflation)
        self.bias_hat = gtsam.imuBias.ConstantBias(np.zeros(3), prep.bias_g0)
        t = prep.t
        self.dt = np.diff(t)
        self.acc_mid = 0.5 * (prep.acc[1:] + prep.acc[:-1])
        self.gyro_mid = 0.5 * (prep.gyro[1:] + prep.gyro[:-1])

    def _params(self, inflation: float):
        gtsam = self.gtsam
        n = self.cfg.noise
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(self.cfg.gravity_m_s2)
        p.setGyroscopeCovariance(np.eye(3) * n.gyro_noise_density_rad_s_sqrthz ** 2 * inflation)
        p.setAccelerometerCovariance(np.eye(3) * n.acc_noise_density_m_s2_sqrthz ** 2 * inflation)
        p.setIntegrationCovariance(np.eye(3) * self.cfg.integration_sigma ** 2)
        p.setBiasOmegaCovariance(np.eye(3) * n.gyro_bias_rw_rad_s2_sqrthz ** 2)
        p.setBiasAccCovariance(np.eye(3) * n.acc_bias_rw_m_s3_sqrthz ** 2)
        return p

    def pim(self, k: int, bias=None):
        """Preintegrated measurements over keyframe interval k -> k+1 (None if the chain is broken),
        linearised about ``bias`` (a ``ConstantBias``; default the initial estimate ``bias_hat``)."""
        kind = self.prep.interval_kind[k]
        if kind == 2:
            return None
        pim = self.gtsam.PreintegratedCombinedMeasurements(self.params_gap if kind == 1 else self.params,
                                                           self.bias_hat if bias is None else bias)
        a, b = self.prep.kf[k], self.prep.kf[k + 1]
        acc, gyro, dt = self.acc_mid, self.gyro_mid, self.dt
        for n in range(a, b):
            pim.integrateMeasurement(acc[n], gyro[n], dt[n])
        return pim

    def imu_factors(self, k: int, pim) -> list:
        """Factors between keyframes k and k+1."""
        gtsam = self.gtsam
        X, V, B = self.X, self.V, self.B
        if pim is not None:
            return [gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim)]
        # broken chain: weak random-walk-like links, so the graph stays well posed
        g = float(self.prep.interval_gap_s[k] + self.cfg.keyframe_dt_s)
        n = self.cfg.noise
        pose_sig = np.array([0.5 * g] * 3 + [3.0 * g] * 3)  # rad, m: up to ~30 deg/s, 3 m/s
        bias_sig = np.concatenate([np.full(3, n.acc_bias_rw_m_s3_sqrthz * math.sqrt(g)),
                                   np.full(3, n.gyro_bias_rw_rad_s2_sqrthz * math.sqrt(g))])
        return [
            gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(pose_sig)),
            gtsam.BetweenFactorVector(V(k), V(k + 1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 2.0 + 5.0 * g)),
            gtsam.BetweenFactorConstantBias(B(k), B(k + 1), gtsam.imuBias.ConstantBias(),
                                            gtsam.noiseModel.Diagonal.Sigmas(bias_sig)),
        ]

    def prior_factors(self) -> list:
        gtsam = self.gtsam
        prep, cfg = self.prep, self.cfg
        X, V, B = self.X, self.V, self.B
        pose = gtsam.Pose3(gtsam.Rot3(prep.R0), prep.p0)
        bias_sig = np.array([cfg.prior_acc_bias_sigma_m_s2] * 3 + [prep.bias_g0_sigma] * 3)
        return [
            gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Gaussian.Covariance(prep.pose_cov)),
            gtsam.PriorFactorVector(V(0), prep.v0, gtsam.noiseModel.Isotropic.Sigma(3, prep.vel_sigma)),
            gtsam.PriorFactorConstantBias(B(0), self.bias_hat, gtsam.noiseModel.Diagonal.Sigmas(bias_sig)),
        ]

    def net_factor(self, meas: _Measurements, m: int):
        gtsam = self.gtsam
        base = gtsam.noiseModel.Gaussian.Covariance(meas.cov[m])
        if self.cfg.robust_kernel == "huber":
            base = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.robust_k), base)
        elif self.cfg.robust_kernel == "cauchy":
            base = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(self.cfg.robust_k), base)
        return network_factor(self.X(int(meas.i[m])), self.X(int(meas.j[m])), meas.z[m], float(meas.T[m]), base)


def _initial_states(prep: _Prepared, meas: _Measurements, R_samples: np.ndarray):
    """Keyframe initial values: gyro-integrated orientation, measured velocities, integrated positions."""
    t_kf = prep.t[prep.kf]
    R_kf = R_samples[prep.kf]
    if meas.z.shape[0] > 0:
        psi = yaw_rad(R_kf[meas.i])
        v_c = np.einsum("bij,bj->bi", rot_z(psi), meas.z)
        t_c = 0.5 * (t_kf[meas.i] + t_kf[meas.j])
        order = np.argsort(t_c, kind="stable")
        t_c, v_c = t_c[order], v_c[order]
        keep = np.concatenate([[True], np.diff(t_c) > 0])
        v_kf = np.stack([np.interp(t_kf, t_c[keep], v_c[keep, d]) for d in range(3)], axis=1)
    else:
        v_kf = np.tile(prep.v0, (t_kf.shape[0], 1))
    p_kf = prep.p0 + np.concatenate([np.zeros((1, 3)),
                                     np.cumsum(0.5 * (v_kf[1:] + v_kf[:-1]) * np.diff(t_kf)[:, None], axis=0)])
    return R_kf, v_kf, p_kf


def _guess_segment(prep: _Prepared, meas: _Measurements, R: np.ndarray, v: np.ndarray, p: np.ndarray,
                   bg: np.ndarray, ba: np.ndarray, k0: int, k1: int) -> None:
    """Fill keyframes ``k0 + 1 .. k1`` in place from the (solved) state at ``k0``: orientation by gyro
    integration with ``bg[k0]``, velocity from the measurements (rotated with those yaws), positions
    by trapezoidal integration, biases held."""
    kf, t = prep.kf, prep.t
    a, b = kf[k0], kf[k1]
    P = Rotation.from_quat(_prefix_products(_gyro_increments(t[a:b + 1], prep.gyro[a:b + 1], bg[k0])))
    R_s = (Rotation.from_matrix(R[k0]) * P).as_matrix()
    R[k0 + 1:k1 + 1] = R_s[kf[k0 + 1:k1 + 1] - a]
    t_kf = t[kf]
    sel = (meas.i <= k1) & (meas.j >= k0)
    if np.any(sel):
        psi = yaw_rad(R[meas.i[sel]])
        v_c = np.einsum("bij,bj->bi", rot_z(psi), meas.z[sel])
        t_c = 0.5 * (t_kf[meas.i[sel]] + t_kf[meas.j[sel]])
        order = np.argsort(t_c, kind="stable")
        t_c, v_c = t_c[order], v_c[order]
        keep = np.concatenate([[True], np.diff(t_c) > 0])
        tq = t_kf[k0 + 1:k1 + 1]
        v[k0 + 1:k1 + 1] = np.stack([np.interp(tq, t_c[keep], v_c[keep, d]) for d in range(3)], axis=1)
    else:
        v[k0 + 1:k1 + 1] = v[k0]
    vv = v[k0:k1 + 1]
    p[k0 + 1:k1 + 1] = p[k0] + np.cumsum(0.5 * (vv[1:] + vv[:-1]) * np.diff(t_kf[k0:k1 + 1])[:, None], axis=0)
    bg[k0 + 1:k1 + 1] = bg[k0]
    ba[k0 + 1:k1 + 1] = ba[k0]


def _chunked_initial_values(gb: "_GraphBuilder", prep: _Prepared, cfg: SmootherConfig, meas: _Measurements):
    """Batch initial values solved chunk by chunk, ``(R, v, p, b_g, b_a)`` per keyframe.

    Chunk ``[k0, k1]`` (``init_chunk_s``) starts from the solved state at ``k0``: orientation by gyro
    integration with the *estimated* gyro bias, velocity from the measurements, positions integrated
    (:func:`_guess_segment`); then LM (``init_chunk_iterations``) on the chunk's IMU factors, its
    network factors (both ends inside the chunk) and, at ``k0``, the priors (first chunk) or the
    joint Gaussian marginal of ``X, V, B(k0)`` from the previous chunk (a sliding-window filter;
    measurements straddling a chunk boundary are left out of the initialisation only).

    Why: integrating the gyroscope over the whole sequence with the initial bias estimate (what
    ``init_chunk_s = 0`` does) is only good with a rest-calibrated gyro. EuRoC starts in flight
    (no rest: bias prior mean 0) and its ADIS16448 has ~0.08 rad/s of bias: the guess was off by
    radians in attitude after a minute, the initial cost 2.8e9 and LM stopped after 50 iterations
    at a 12 m ATE on MH_03_medium. Solved chunks re-seed the attitude and carry the bias forward.
    """
    import gtsam

    X, V, B = gb.X, gb.V, gb.B
    K = prep.kf.shape[0]
    R = np.zeros((K, 3, 3))
    v = np.zeros((K, 3))
    p = np.zeros((K, 3))
    bg = np.zeros((K, 3))
    ba = np.zeros((K, 3))
    R[0], v[0], p[0], bg[0] = prep.R0, prep.v0, prep.p0, prep.bias_g0
    L = max(1, int(round(cfg.init_chunk_s / cfg.keyframe_dt_s)))
    sub = dataclasses.replace(cfg, max_iterations=int(cfg.init_chunk_iterations))
    anchor = None
    k0 = 0
    while k0 < K - 1:
        k1 = min(K - 1, k0 + L)
        if K - 1 - k1 < L // 2:
            k1 = K - 1  # no short last chunk
        _guess_segment(prep, meas, R, v, p, bg, ba, k0, k1)
        graph = gtsam.NonlinearFactorGraph()
        for f in gb.prior_factors() if anchor is None else anchor:
            graph.add(f)
        b0 = gtsam.imuBias.ConstantBias(ba[k0], bg[k0])
        for k in range(k0, k1):
            for f in gb.imu_factors(k, gb.pim(k, b0)):
                graph.add(f)
        for m in np.nonzero((meas.i >= k0) & (meas.j <= k1))[0]:
            graph.add(gb.net_factor(meas, int(m)))
        values = gtsam.Values()
        for k in range(k0, k1 + 1):
            values.insert(X(k), gtsam.Pose3(gtsam.Rot3(R[k]), p[k]))
            values.insert(V(k), v[k])
            values.insert(B(k), gtsam.imuBias.ConstantBias(ba[k], bg[k]))
        key_dims = ([(X(k), 6) for k in range(k0, k1 + 1)] + [(V(k), 3) for k in range(k0, k1 + 1)]
                    + [(B(k), 6) for k in range(k0, k1 + 1)])
        result = _levenberg_marquardt(graph, values, key_dims, sub)[0]
        for k in range(k0, k1 + 1):
            P = result.atPose3(X(k))
            R[k], p[k] = P.rotation().matrix(), P.translation()
            v[k] = result.atVector(V(k))
            b = result.atConstantBias(B(k))
            bg[k], ba[k] = b.gyroscope(), b.accelerometer()
        if k1 < K - 1:
            # marginal on X, V, B(k1): eliminate the rest (QR: Cholesky fails on these stiff chains)
            elim = gtsam.Ordering()
            for k in range(k0, k1):
                for key in (X(k), V(k), B(k)):
                    elim.push_back(key)
            _, marginal = graph.linearize(result).eliminatePartialSequential(elim, gtsam.EliminateQR)
            lin = gtsam.Values()
            lin.insert(X(k1), result.atPose3(X(k1)))
            lin.insert(V(k1), result.atVector(V(k1)))
            lin.insert(B(k1), result.atConstantBias(B(k1)))
            anchor = [gtsam.LinearContainerFactor(marginal.at(n), lin) for n in range(marginal.size())
                      if marginal.at(n) is not None]
        k0 = k1
    return R, v, p, bg, ba


def _sigmas_from_cov(R: np.ndarray, cov6: np.ndarray) -> tuple[np.ndarray, float]:
    """World-axis position sigmas and yaw sigma from a Pose3 marginal (body tangent [rot, trans])."""
    P = R @ cov6[3:, 3:] @ R.T
    a, b = R[1, 0], R[0, 0]
    r2 = a * a + b * b
    if r2 > _YAW_EPS:
        J = np.array([0.0, a * R[0, 2] - b * R[1, 2], b * R[1, 1] - a * R[0, 1]]) / r2
        yaw_var = float(J @ cov6[:3, :3] @ J)
    else:
        yaw_var = float("nan")
    return np.sqrt(np.maximum(np.diag(P), 0.0)), math.sqrt(max(yaw_var, 0.0))


def _progress(iterable, enabled: bool, total: int, desc: str):
    if not enabled:
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return iterable
    return tqdm(iterable, total=total, desc=desc, leave=False)


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------

def run_smoother(seq: Sequence, source: MeasurementSource, config: SmootherConfig = SmootherConfig(),
                 mode: str = "batch", init: str = "gt", progress: bool = False) -> SmootherResult:
    """Smooth ``seq`` with the measurements of ``source``; see the module docstring.

    ``mode``: ``"batch"`` (Levenberg-Marquardt over the whole sequence) or ``"fixed_lag"``
    (``IncrementalFixedLagSmoother``, causal per-keyframe output). ``init``: ``"gt"`` (first
    ground-truth pose), ``"static"`` (accelerometer levelling at rest, no ground truth) or
    ``"device"`` (as static, yaw from the device's orientation).
    Raises :class:`LioError` for bad input (no ground truth for ``init="gt"``, a sequence shorter
    than one window, an unknown mode); numerical and source failures are reported in ``status``.
    """
    if mode not in ("batch", "fixed_lag"):
        raise LioError(f"must be 'batch' or 'fixed_lag', got {mode!r}", field="mode")
    cfg = config
    t_start = time.perf_counter()
    prep = _prepare(seq, cfg, init)
    counters = dict(prep.counters)
    counters["keyframes"] = int(prep.kf.shape[0])
    i_req, j_req, n_gap = _request_pairs(prep, cfg)
    counters["meas_requested"] = int(i_req.shape[0])
    counters["meas_skipped_gap"] = n_gap

    needs_imu = bool(getattr(source, "needs_imu", False))
    R_samples = _sample_orientations(prep)
    R_windows = R_samples
    if needs_imu and cfg.window_orientation == "device":
        if seq.device_q_wb_xyzw is None:
            raise LioError("window_orientation='device' needs device/q_xyzw", path=seq.name, field="device/q_xyzw")
        good = np.isfinite(seq.imu.t_s) & np.all(np.isfinite(seq.imu.gyro_rad_s), axis=1) & np.all(
            np.isfinite(seq.imu.acc_m_s2), axis=1)
        R_windows = Rotation.from_quat(np.asarray(seq.device_q_wb_xyzw)[good]).as_matrix()
    meas, src_status = _query_source(source, prep, cfg, i_req, j_req, R_windows, seq, counters)
    timings = {"prepare_s": time.perf_counter() - t_start}

    if mode == "batch":
        res = _run_batch(prep, cfg, meas, R_samples, counters, timings, progress, init)
        for _ in range(cfg.window_refine_passes if needs_imu and not src_status else 0):
            if not res.ok:
                break
            R_new = _sample_orientations(prep, Rotation.from_quat(res.q_wb_xyzw).as_matrix(), res.b_g)
            meas, src_status = _query_source(source, prep, cfg, i_req, j_req, R_new, seq, counters)
            if src_status:
                break
            res = _run_batch(prep, cfg, meas, R_new, counters, timings, progress, init)
    else:
        res = _run_fixed_lag(prep, cfg, meas, counters, timings, progress, init)
    if src_status:
        res.status = src_status
    res.warnings = list(prep.warnings) + res.warnings
    res.timings_s["total_s"] = time.perf_counter() - t_start
    return res


def _empty_arrays(K: int) -> dict[str, np.ndarray]:
    return {"p": np.full((K, 3), np.nan), "v": np.full((K, 3), np.nan), "q": np.full((K, 4), np.nan),
            "bg": np.full((K, 3), np.nan), "ba": np.full((K, 3), np.nan)}


def _levenberg_marquardt(graph, values, key_dims, cfg: SmootherConfig):
    """Levenberg-Marquardt driven from Python: ``(values, error, iterations, converged, used_qr)``.

    gtsam's own ``LevenbergMarquardtOptimizer`` hands its internal Values to every Python
    CustomFactor callback by copy (O(variables) per call), which made a 10-minute batch take
    ~12 min; linearising a Python-owned ``Values`` here avoids that and scales linearly.
    Damping ``lambda I`` on every variable (gtsam's default), lambda x10 on rejection, /10 on
    success; Cholesky elimination with a QR retry when the damped system is indeterminate.
    Convergence as gtsam's: relative or absolute error decrease below the tolerances.
    """
    import gtsam

    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    unit = {d: gtsam.noiseModel.Unit.Create(d) for d in {d for _, d in key_dims}}
    eye = {d: np.eye(d) for d in unit}
    zeros = {d: np.zeros(d) for d in unit}
    err = float(graph.error(values))
    if not np.isfinite(err):
        raise RuntimeError(f"initial error is {err}")
    lam, used_qr, converged, iterations = float(cfg.lambda_initial), False, False, 0
    while iterations < cfg.max_iterations and not converged:
        lin = graph.linearize(values)
        accepted = False
        while lam <= 1e10:
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(lin)
            sq = math.sqrt(lam)
            for key, d in key_dims:
                damped.add(gtsam.JacobianFactor(key, sq * eye[d], zeros[d], unit[d]))
            try:
                delta = damped.optimize(ordering)
            except RuntimeError:
                try:
                    delta = damped.optimize(ordering, gtsam.EliminateQR)
                    used_qr = True
                except RuntimeError:
                    lam *= 10.0
                    continue
            new_values = values.retract(delta)
            new_err = float(graph.error(new_values))
            if np.isfinite(new_err) and new_err <= err:
                decrease = err - new_err
                values, accepted = new_values, True
                converged = decrease <= cfg.relative_error_tol * err or decrease <= cfg.absolute_error_tol
                err = new_err
                lam = max(lam / 10.0, 1e-10)
                break
            lam *= 10.0
        iterations += 1
        if not accepted:  # no damping gives a decrease: at a minimum (to numerical precision)
            converged = True
    return values, err, iterations, converged, used_qr


def _run_batch(prep: _Prepared, cfg: SmootherConfig, meas: _Measurements, R_samples: np.ndarray,
               counters: dict[str, int], timings: dict[str, float], progress: bool, init: str) -> SmootherResult:
    import gtsam

    t0 = time.perf_counter()
    gb = _GraphBuilder(prep, cfg)
    X, V, B = gb.X, gb.V, gb.B
    K = prep.kf.shape[0]
    graph = gtsam.NonlinearFactorGraph()
    for f in gb.prior_factors():
        graph.add(f)
    warnings: list[str] = []
    timings = dict(timings)
    counters = dict(counters)
    t_init = time.perf_counter()
    R_kf = None
    drift = prep.bias_g0_sigma * float(prep.t[-1] - prep.t[0])
    counters["init_chunked"] = int(cfg.init_chunk_s > 0 and drift >= cfg.init_max_drift_rad)
    if counters["init_chunked"]:
        try:
            R_kf, v_kf, p_kf, bg_kf, ba_kf = _chunked_initial_values(gb, prep, cfg, meas)
            if not all(np.all(np.isfinite(x)) for x in (R_kf, v_kf, p_kf, bg_kf, ba_kf)):
                raise RuntimeError("non-finite chunk solution")
        except Exception as exc:  # noqa: BLE001 - fall back to the integrated guess
            R_kf = None
            warnings.append(f"chunked initialisation failed ({exc.__class__.__name__}); "
                            "initial values from gyro integration")
    if R_kf is None:
        R_kf, v_kf, p_kf = _initial_states(prep, meas, R_samples)
        bg_kf = np.tile(prep.bias_g0, (K, 1))
        ba_kf = np.zeros((K, 3))
    timings["init_s"] = time.perf_counter() - t_init
    # preintegrate each interval about its initial bias estimate, not the prior mean (EuRoC: 0.08 rad/s
    # from a zero prior); the first-order correction had coped (same optimum on MH_03), this is margin
    for k in _progress(range(K - 1), progress, K - 1, "imu factors"):
        pim = gb.pim(k, gtsam.imuBias.ConstantBias(ba_kf[k], bg_kf[k]))
        for f in gb.imu_factors(k, pim):
            graph.add(f)
    for m in range(meas.z.shape[0]):
        graph.add(gb.net_factor(meas, m))
    values = gtsam.Values()
    for k in range(K):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(R_kf[k]), p_kf[k]))
        values.insert(V(k), v_kf[k])
        values.insert(B(k), gtsam.imuBias.ConstantBias(ba_kf[k], bg_kf[k]))
    counters["imu_factors"] = int(np.sum(prep.interval_kind != 2))
    counters["net_factors"] = int(meas.z.shape[0])
    counters["factors"] = int(graph.size())
    counters["variables"] = int(values.size())
    timings["build_s"] = time.perf_counter() - t0 - timings["init_s"]

    t1 = time.perf_counter()
    key_dims = [(X(k), 6) for k in range(K)] + [(V(k), 3) for k in range(K)] + [(B(k), 6) for k in range(K)]
    try:
        initial_error = float(graph.error(values))
    except Exception:  # noqa: BLE001
        initial_error = float("nan")
    try:
        result, final_error, iterations, converged, used_qr = _levenberg_marquardt(graph, values, key_dims, cfg)
        counters["lm_qr_fallback"] = int(used_qr)
        status = "ok" if converged else "max_iterations"
    except Exception as exc:  # noqa: BLE001 - IndeterminantLinearSystemException etc.
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        status = f"optimizer_failed: {exc.__class__.__name__}: {msg}"
        result, final_error, iterations = values, initial_error, 0
        counters["lm_qr_fallback"] = 1
    timings["optimize_s"] = time.perf_counter() - t1

    out = _empty_arrays(K)
    for k in range(K):
        P = result.atPose3(X(k))
        out["p"][k] = P.translation()
        out["q"][k] = Rotation.from_matrix(P.rotation().matrix()).as_quat()
        out["v"][k] = result.atVector(V(k))
        b = result.atConstantBias(B(k))
        out["bg"][k] = b.gyroscope()
        out["ba"][k] = b.accelerometer()
    p_sig = yaw_sig = None
    if cfg.marginals and status in ("ok", "max_iterations"):
        t2 = time.perf_counter()
        p_sig = np.full((K, 3), np.nan)
        yaw_sig = np.full(K, np.nan)
        try:
            marg = gtsam.Marginals(graph, result)
            for k in list(range(0, K, cfg.marginals_every)):
                R = result.atPose3(X(k)).rotation().matrix()
                p_sig[k], yaw_sig[k] = _sigmas_from_cov(R, marg.marginalCovariance(X(k)))
        except Exception as exc:  # noqa: BLE001
            status = f"{status}; marginals_failed: {exc.__class__.__name__}"
        timings["marginals_s"] = time.perf_counter() - t2
    return SmootherResult("batch", init, prep.t[prep.kf].copy(), out["p"], out["v"], out["q"], out["bg"], out["ba"],
                          status, counters, final_error, initial_error, iterations, timings, p_sig, yaw_sig,
                          warnings=warnings)


def _run_fixed_lag(prep: _Prepared, cfg: SmootherConfig, meas: _Measurements, counters: dict[str, int],
                   timings: dict[str, float], progress: bool, init: str) -> SmootherResult:
    import gtsam

    t0 = time.perf_counter()
    gb = _GraphBuilder(prep, cfg)
    X, V, B = gb.X, gb.V, gb.B
    K = prep.kf.shape[0]
    t_kf = prep.t[prep.kf]
    isam = gtsam.ISAM2Params()
    isam.setRelinearizeThreshold(cfg.isam_relinearize_threshold)
    isam.relinearizeSkip = int(cfg.isam_relinearize_skip)
    isam.setFactorization("QR")  # Cholesky hits IndeterminantLinearSystem on these stiff IMU chains
    smoother = gtsam.IncrementalFixedLagSmoother(float(cfg.lag_s), isam)
    by_j: dict[int, list[int]] = {}
    for m in range(meas.z.shape[0]):
        by_j.setdefault(int(meas.j[m]), []).append(m)

    out = _empty_arrays(K)
    lag_p = np.full((K, 3), np.nan)
    lag_q = np.full((K, 4), np.nan)
    p_sig = np.full((K, 3), np.nan) if cfg.marginals else None
    yaw_sig = np.full(K, np.nan) if cfg.marginals else None
    status = "ok"
    n_factors = 0
    pose = gtsam.Pose3(gtsam.Rot3(prep.R0), prep.p0)
    vel = np.array(prep.v0, dtype=float)
    bias = gb.bias_hat
    next_lagged = 0
    total_error = 0.0

    def read_lagged(upto_time: float, final: bool = False):
        nonlocal next_lagged
        while next_lagged < K and (final or t_kf[next_lagged] < upto_time + 1e-6):
            try:
                P = smoother.calculateEstimatePose3(X(next_lagged))
                lag_p[next_lagged] = P.translation()
                lag_q[next_lagged] = Rotation.from_matrix(P.rotation().matrix()).as_quat()
            except Exception:  # noqa: BLE001 - already marginalised: keep NaN
                pass
            next_lagged += 1
            if final and next_lagged >= K:
                break

    k_done = -1
    try:
        for k in _progress(range(K), progress, K, "fixed-lag"):
            factors = gtsam.NonlinearFactorGraph()
            values = gtsam.Values()
            if k == 0:
                for f in gb.prior_factors():
                    factors.add(f)
            else:
                pim = gb.pim(k - 1, bias)  # linearised about the current bias estimate
                for f in gb.imu_factors(k - 1, pim):
                    factors.add(f)
                if pim is not None:
                    nav = pim.predict(gtsam.NavState(pose, vel), bias)
                    pose, vel = nav.pose(), np.asarray(nav.velocity())
            for m in by_j.get(k, []):
                factors.add(gb.net_factor(meas, m))
            values.insert(X(k), pose)
            values.insert(V(k), vel)
            values.insert(B(k), bias)
            stamps = {X(k): float(t_kf[k]), V(k): float(t_kf[k]), B(k): float(t_kf[k])}
            n_factors += int(factors.size())
            smoother.update(factors, values, stamps)
            for _ in range(cfg.fixed_lag_extra_iterations):
                smoother.update()
            pose = smoother.calculateEstimatePose3(X(k))
            vel = np.asarray(smoother.calculateEstimateVector(V(k)))
            bias = smoother.calculateEstimateConstantBias(B(k))
            out["p"][k] = pose.translation()
            out["q"][k] = Rotation.from_matrix(pose.rotation().matrix()).as_quat()
            out["v"][k] = vel
            out["bg"][k] = bias.gyroscope()
            out["ba"][k] = bias.accelerometer()
            if cfg.marginals and k % cfg.marginals_every == 0:
                p_sig[k], yaw_sig[k] = _sigmas_from_cov(pose.rotation().matrix(), smoother.marginalCovariance(X(k)))
            if k + 1 < K:
                read_lagged(float(t_kf[k + 1]) - cfg.lag_s)
            k_done = k
        read_lagged(0.0, final=True)
        try:
            est = smoother.calculateEstimate()
            total_error = float(smoother.getFactors().error(est))
        except Exception:  # noqa: BLE001
            total_error = float("nan")
    except Exception as exc:  # noqa: BLE001 - IndeterminantLinearSystemException etc.
        msg = str(exc).strip().splitlines()[0] if str(exc) else ""
        status = f"optimizer_failed: at keyframe {k_done + 1}: {exc.__class__.__name__}: {msg}"
        total_error = float("nan")
    counters = dict(counters)
    counters["imu_factors"] = int(np.sum(prep.interval_kind != 2))
    counters["net_factors"] = int(meas.z.shape[0])
    counters["factors"] = n_factors
    counters["variables"] = 3 * K
    timings = dict(timings)
    timings["optimize_s"] = time.perf_counter() - t0
    return SmootherResult("fixed_lag", init, t_kf.copy(), out["p"], out["v"], out["q"], out["bg"], out["ba"], status,
                          counters, total_error, float("nan"), K * (1 + cfg.fixed_lag_extra_iterations), timings,
                          p_sig, yaw_sig, lag_p, lag_q)
