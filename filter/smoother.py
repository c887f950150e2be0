"""Factor-graph smoother: preintegrated IMU factors + learned mean-velocity factors in gtsam.

The graph (docs/architecture.md, section Estimators)::

    keyframes k = 0..K-1 on the IMU rate grid from the initial state's sample k0, every keyframe_dt_s
    states    X(k) Pose3 (R_wb, p_w), V(k) world velocity, B(k) imuBias.ConstantBias([acc, gyro])
    IMU       CombinedImuFactor(X/V/B(k), X/V/B(k+1)) from PreintegratedCombinedMeasurements
    network   one factor per measurement between keyframes i and j = i + T / keyframe_dt:
              h = Rz(psi_i)^T (p_j - p_i) / T,  residual h - z,  noise meas_cov_scale * cov
    priors    on X(0), V(0), B(0) from the initial state
    zero vel. PriorFactorVector(V(k), 0, meas_sigma) at every keyframe whose IMU sample is in stance
              (:mod:`filter.zupt`; docs/architecture.md, section Zero-velocity updates), inside a
              Huber m-estimator by default (``zupt_robust_kernel``): the EKF's chi-square gate on its
              zero-velocity updates has this as its counterpart, for false stance detections

**IMU front end** (docs/architecture.md, section IMU front end): :func:`filter.frontend.prepare_imu`
puts the IMU on its rate grid, interpolates short bad runs and marks gaps (``imu_gaps_s`` included).
A keyframe interval with a step next to a gap sample is bridged by an IMU factor with the noise
densities inflated by ``gap_noise_inflation`` (variance) when the gap lasts at most ``max_gap_s``;
a longer gap breaks the IMU chain there (weak between factors on pose, velocity and bias). Network
requests over gap samples are not made.

**IMU factors.** ``PreintegrationCombinedParams.MakeSharedU(g)`` (world z up, gravity ``[0, 0, -g]``),
continuous-time covariances ``N_g^2 I``, ``N_a^2 I``, bias random walks ``K^2 I``, integration
covariance ``integration_sigma^2 I``. Each interval is preintegrated about its bias in the initial
values (fixed-lag: the current estimate of the previous keyframe), CombinedImuFactor corrects to
first order; the rotation of each step is strapdown's ``phi_k`` about that bias (below), the
specific force the midpoint of the step's two samples.

**Network factor** (docs/architecture.md, section Measurement model). ``psi_i = atan2(R_i[1,0],
R_i[0,0])`` (:func:`lio.geometry.yaw_rad`), ``T = t_j - t_i``. A :class:`gtsam.CustomFactor` with
analytic Jacobians in gtsam's Pose3 convention (retract ``R <- R Exp(dtheta)``, ``p <- p + R dp``,
tangent ``[dtheta, dp]``, both in the body frame; checked numerically in ``tests/test_smoother.py``)::

    dh/d(dp_i)     = -Rz^T R_i / T            dh/d(dp_j) = Rz^T R_j / T
    dh/d(dtheta_i) = (dRz^T/dpsi) (p_j - p_i) / T  (x)  dpsi/d(dtheta_i)
    dpsi/d(dtheta) = [0, a R[0,2] - b R[1,2], b R[1,1] - a R[0,1]] / (a^2 + b^2),  a = R[1,0], b = R[0,0]

At ``a^2 + b^2 < 1e-9`` (body x axis vertical: yaw undefined) the yaw row is zero. Noise
``noiseModel.Gaussian.Covariance(meas_cov_scale * cov)``, optionally inside a Huber or Cauchy
m-estimator (``robust_kernel``, threshold ``robust_k`` in whitened units).

**Priors** (docs/architecture.md, sections Initial state and Error-state coordinates).
:func:`filter.frontend.initial_state` gives the state at ``k0`` and its covariance ``P`` over the
additive errors ``[dtheta_w, dv, dp_w, db_g, db_a]`` (``R = Exp(dtheta_w) R_hat``). gtsam's tangents
are body-frame, ``dtheta_b = R^T dtheta_w``, ``dp_b = R^T dp_w``, and ConstantBias is ``[db_a, db_g]``;
with ``M`` that linear map the prior covariance on ``[X(0), V(0), B(0)]`` is ``M P M^T``: three
prior factors when it is block diagonal, else one joint Gaussian. A detected initial rest of ``D`` s
sets the gyro-bias prior (every init method): the mean gyro over the rest with ``sigma =
rest_gyro_bias_sigma_factor x N_g / sqrt(D)`` (the bias along gravity is nearly unobservable from
yaw-free velocities).

**Attitudes** (IMU factors, initial values and network windows): ``R_{k+1} = R_k Exp(phi_k)``,
strapdown's cubic rule with the coning term (:func:`filter.strapdown.step_rotvecs` on ``ImuStream.omega_int``),
bias-compensated with the initial gyro bias (or, per keyframe interval, a solution's).

**Measurements.** Requests ``(t_i, t_j)`` at keyframe times every ``1 / meas_rate_hz`` s, one batched
source call per ``source_batch``. A source with ``needs_imu`` gets network-frame windows (B, 6, W)
float32 (docs/architecture.md, section Network frame; :func:`lio.data.windows.network_frame_windows`)
over ``W = T * rate`` samples from ``t_i``, rotated with the gyro-integrated attitudes
(``window_orientation="gyro"``) or the device's orientation (``"device"``);
``window_refine_passes`` (batch) rebuilds them from the smoother's own solution and solves again;
``"auto"``: once where the initial values needed the chunked initialisation (no rest calibrated the
gyro bias, so the gyro-integrated attitude the first windows were cut on drifts: EuRoC MAV flights).

**Initial values** (batch). Chunk by chunk (``init_chunk_s``, :func:`_chunked_initial_values`)
unless the single-pass guess is trusted (gyro-bias prior sigma x duration below
``init_max_drift_rad``): a chunk starts from the solved state at its first keyframe; attitudes by
gyro integration with the estimated bias, velocities ``v_w(c) = Rz(psi_i) z`` at the window centres
``c = (t_i + t_j) / 2`` interpolated (clamped) to the keyframes, positions by the trapezoid; then
``init_chunk_iterations`` LM steps anchored by the priors or the previous chunk's joint marginal on
``X, V, B``. The single-pass guess is the same over the whole sequence with the initial bias.
Fixed-lag predicts each new keyframe from the estimate of the previous one (``pim.predict``).

**Optimisers.** Batch: Levenberg-Marquardt driven from Python (:func:`_levenberg_marquardt`; gtsam's
own optimiser copies its Values into every Python CustomFactor call). Fixed-lag:
``IncrementalFixedLagSmoother`` over iSAM2 with QR factorisation. Non-finite measurements or
covariances that are not positive definite are skipped and counted; a failing source or optimiser
gives a ``status`` string, never a crash.

**Long sequences** (batch, past ``batch_chunk_after_s``; :func:`_run_chunked`). One graph costs
more than its length (an LM step's COLAMD + Cholesky solve grows ~K^1.3, and a long guess needs the
chunked initialisation) and holds every factor in memory. Instead: chunks of ``batch_chunk_s``; a
network factor belongs to the chunk of its later keyframe. Each chunk is solved with the Gaussian
marginal of the chunks before on its separator (``X, V, B`` of its first keyframe and the poses the
straddling measurements start at; the common translation left out and the first position pinned,
since a weak absolute position under stiff IMU chains defeats Cholesky). By default
(``batch_chunk_lookahead_s`` > 0) each chunk is solved once, together with the factors of the next
``batch_chunk_lookahead_s`` seconds, which are then dropped (they are the next chunk's own); its
marginal comes from its own factors and prior at that solution. With a lookahead of 0 the pass is
exact instead: forward as above without lookahead, then backward, each chunk solved again with the
marginal of the chunks after too, and the last again with the past's marginal at the final solution.
For a linear-Gaussian graph this is the single graph's optimum; here the summed error matches it to
~1e-4 (``tests/test_smoother.py``); the lookahead pass to ~1e-3, positions to ~0.1 m on 3 minutes.

**Cost** (``tools/bench_smoother.py``, 2 shared CPU cores): batch ~80-150x real time with the
single-pass guess, the chunked initialisation about as much again; past ``batch_chunk_after_s`` about
the 5-minute graph's time per recorded minute with the lookahead (each chunk solved once, 1.2x its
length), about twice it with the exact forward-backward pass, memory bounded by a chunk; fixed-lag
~8-12x real time (~10 ms per keyframe). Marginals (``marginals=True``) factor the information matrix once
(``gtsam.Marginals``) and query every ``marginals_every``-th keyframe; in fixed-lag mode they are
the causal marginals of the newest keyframe (~+60 % run time).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from filter.frontend import (
    ImuConfig,
    ImuStream,
    InitConfig,
    InitialState,
    initial_state,
    mask_runs,
    prepare_imu,
)
from filter.health import HealthConfig, residual_divergence, tilt_divergence
from filter.noise import ImuNoise
from filter.rest import RestDetection, initial_rest_samples
from filter.sources import MeasurementSource
from filter.strapdown import gyro_attitudes, step_rotvecs
from filter.zupt import ZuptConfig, label_counts, stance_mask, zupt_enabled
from lio.calibration import mahalanobis_sq
from lio.config import NonNegativeFloat, NonNegativeInt, PositiveFloat, PositiveInt, lio_config
from lio.data.sequence import Sequence
from lio.data.windows import network_frame_windows, orientations_at, world_frame_imu
from lio.errors import LioError
from lio.geometry import Rotation, rot_z, yaw_rad

__all__ = [
    "SmootherConfig",
    "SmootherInitConfig",
    "SmootherResult",
    "network_error_and_jacobians",
    "network_factor",
    "run_smoother",
]

_YAW_EPS = 1e-9


@lio_config
class SmootherInitConfig(InitConfig):
    """:class:`~filter.frontend.InitConfig` (the same keys) with the smoother's prior defaults. The
    shared defaults (roll/pitch 1 deg, yaw 0.1 deg, 1 mm, b_g 5e-3 rad/s) move the EuRoC oracle ATEs
    by 10-60 % (tighter b_g prior against the ADIS16448's 0.08 rad/s bias)."""

    sigma_roll_pitch_rad: PositiveFloat = 0.01
    sigma_yaw_rad: PositiveFloat = 0.01
    sigma_p_m: PositiveFloat = 0.01
    sigma_b_g_rad_s: PositiveFloat = 0.01
    static_sigma_v_m_s: PositiveFloat = 0.05


@lio_config
class SmootherConfig:
    """Settings of the factor-graph smoother (SI units). Defaults suit a phone-grade pedestrian."""

    keyframe_dt_s: PositiveFloat = 0.1
    """Keyframe spacing on the IMU grid, 0.05-0.2 s; ``window_s`` must be a multiple of it."""
    window_s: PositiveFloat = 1.0
    """Network window T: measurements connect keyframes T apart."""
    meas_rate_hz: PositiveFloat = 10.0
    """Network measurement rate; at most ``1 / keyframe_dt_s`` (one per keyframe)."""
    meas_cov_scale: PositiveFloat = 1.0
    """Factor covariance = scale x source covariance (TLIO uses 10 for its overlapping 20 Hz windows)."""
    imu: ImuConfig = field(default_factory=ImuConfig)
    """The sensor (noise preset, gravity, interpolation of bad samples); shared with the EKF."""
    init: SmootherInitConfig = field(default_factory=SmootherInitConfig)
    """Initial state and its prior: the EKF's section and keys, the smoother's defaults."""
    integration_sigma: PositiveFloat = 1e-4
    """Integration uncertainty of the preintegration (covariance ``sigma^2 I`` = 1e-8)."""
    robust_kernel: Literal["none", "huber", "cauchy"] = "none"
    """M-estimator on the network factor."""
    robust_k: PositiveFloat = 1.345
    """Threshold of the kernel in whitened (sigma) units."""
    zupt_robust_kernel: Literal["none", "huber", "cauchy"] = "huber"
    """M-estimator on the zero-velocity factors. A false stance detection (a foot moving slowly) is a
    many-sigma residual that a Gaussian factor enforces; the EKF gates it. Cauchy is non-convex: on
    PyShoe it can lock a trial into a wrong minimum."""
    zupt_robust_k: PositiveFloat = 2.0
    """Threshold of the zero-velocity kernel in whitened units (sigma ``zupt.meas_sigma_m_s``)."""
    lag_s: PositiveFloat = 5.0
    """Fixed-lag window; must exceed ``window_s`` + 2 keyframes."""
    max_iterations: PositiveInt = 50
    lambda_initial: PositiveFloat = 1e-5
    lambda_min: PositiveFloat = 1e-6
    """Lower bound of the LM damping (gtsam's ``lambdaLowerBound``): a success divides lambda by 10 down to
    this, no further. Below it a long chunk's steps overshoot (each try costs a solve); at 1e-5 the
    weakly constrained directions converge slowly (a 30-min walk: 51 iterations, ATE 7.7 m against 6.7)."""
    relative_error_tol: PositiveFloat = 1e-5
    absolute_error_tol: NonNegativeFloat = 1e-5
    fixed_lag_extra_iterations: NonNegativeInt = 0
    """Extra ISAM2 update() calls (relinearisation steps) per keyframe."""
    isam_relinearize_threshold: PositiveFloat = 0.05
    """iSAM2 relinearises variables whose update exceeds this (rad / m / m/s)."""
    isam_relinearize_skip: PositiveInt = 5
    """... checked every this many updates (0.01 / 1 gave the same ATE to 0.3 %, ~1.5x slower)."""
    marginals: bool = False
    marginals_every: PositiveInt = 10
    """Query the marginal covariance every N-th keyframe (the others are NaN)."""
    rest_gyro_bias_sigma_factor: PositiveFloat = 2.0
    """Gyro-bias prior over a detected initial rest of D s: sigma = factor x N_g / sqrt(D) (white noise of
    density N_g averaged over D s, with margin), for every init method. The front end's static prior
    ``sqrt(N_g^2 / D + (1e-4)^2)`` is not used: with its 1e-4 rad/s floor the ideal-IMU walk drifts to 3 cm."""
    max_gap_s: PositiveFloat = 0.2
    """The longest IMU gap bridged by an inflated IMU factor; a longer one breaks the IMU chain."""
    gap_noise_inflation: PositiveFloat = 100.0
    """Variance factor on the noise densities of an IMU factor that bridges a gap."""
    window_orientation: Literal["gyro", "device"] = "gyro"
    window_refine_passes: Literal["auto"] | NonNegativeInt = "auto"
    """Batch, ``needs_imu`` sources: rebuild the windows from the solution and re-solve this often;
    ``"auto"``: once where the initial values were chunked, else never."""
    source_batch: PositiveInt = 2048
    init_chunk_s: NonNegativeFloat = 3.0
    """Batch initial values are solved chunk by chunk over this many seconds (0: never); see
    :func:`_chunked_initial_values`."""
    init_max_drift_rad: NonNegativeFloat = 0.1
    """... unless the single-pass guess is trusted: its attitude drift, the gyro-bias prior sigma x the
    sequence duration, is below this (a rest-calibrated gyro). 0: always chunked."""
    init_chunk_iterations: PositiveInt = 4
    """LM iterations per initialisation chunk."""
    batch_chunk_after_s: NonNegativeFloat = 600.0
    """Batch: a sequence longer than this is solved in chunks, at a cost and memory linear in its length
    (:func:`_run_chunked`); 0: always one graph."""
    batch_chunk_s: PositiveFloat = 300.0
    """... of this length (the last one up to 1.5x)."""
    batch_chunk_lookahead_s: NonNegativeFloat = 30.0
    """Each chunk is solved once, with the factors of this many seconds after it (then dropped), and
    passes its marginal on; 0: the exact forward-backward pass (each chunk solved twice)."""
    zupt: ZuptConfig = field(default_factory=ZuptConfig)
    """Zero-velocity factors at stance keyframes (:mod:`filter.zupt`; the EKF's section and keys)."""
    health: HealthConfig = field(default_factory=HealthConfig)
    """Plausibility checks of the solution (:mod:`filter.health`; the EKF's section and keys)."""

    def __post_init__(self) -> None:
        if not 0.05 - 1e-9 <= self.keyframe_dt_s <= 0.2 + 1e-9:
            raise LioError(f"must be in [0.05, 0.2] s, got {self.keyframe_dt_s}", field="keyframe_dt_s")
        r = self.window_s / self.keyframe_dt_s
        if abs(r - round(r)) > 1e-6 or round(r) < 1:
            raise LioError(
                f"window_s {self.window_s} is not a multiple of keyframe_dt_s {self.keyframe_dt_s}", field="window_s"
            )
        if self.meas_rate_hz > 1.0 / self.keyframe_dt_s + 1e-9:
            raise LioError(f"must be in (0, 1 / keyframe_dt_s], got {self.meas_rate_hz}", field="meas_rate_hz")
        if not self.lag_s >= self.window_s + 2 * self.keyframe_dt_s - 1e-9:
            raise LioError(
                f"must be >= window_s + 2 keyframes ({self.window_s + 2 * self.keyframe_dt_s:g} s), got {self.lag_s}",
                field="lag_s",
            )
        if not (self.init_chunk_s == 0 or self.init_chunk_s >= self.window_s + self.keyframe_dt_s - 1e-9):
            raise LioError(
                f"must be 0 (off) or >= window_s + one keyframe ({self.window_s + self.keyframe_dt_s:g} s), "
                f"got {self.init_chunk_s}",
                field="init_chunk_s",
            )

        for name in ("batch_chunk_s",):
            if getattr(self, name) < self.window_s + self.keyframe_dt_s - 1e-9:
                raise LioError(
                    f"must be >= window_s + one keyframe ({self.window_s + self.keyframe_dt_s:g} s), "
                    f"got {getattr(self, name)}",
                    field=name,
                )

    @property
    def rest_detection(self) -> RestDetection:
        return self.init.rest_detection(self.imu.gravity_m_s2)

    @property
    def noise(self) -> ImuNoise:
        """The configured densities (scaled) without a sequence; a run uses ``prepare_imu(...).noise``."""
        return self.imu.densities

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
    NaN where not queried (a chunked batch: positions relative to each chunk's first keyframe).
    ``status`` is ``"ok"``, ``"max_iterations"``, ``"optimizer_failed: ..."`` or ``"source_error:
    ..."`` (then the graph holds no network factors). ``final_error`` / ``initial_error``: gtsam's
    ``0.5 * sum(whitened residual^2)`` of the whole graph (batch; chunked: summed over the chunks) or of the
    factors left in the final window, marginal factors included (fixed-lag; no initial error).
    ``counters``: keyframes, factors, variables, net/IMU factors, measurements requested / used /
    non-finite / with a bad covariance / skipped for a gap, the IMU front end's counters, bad IMU
    samples (non-finite or gap-flagged), gaps bridged (``imu_gaps_inflated``) / chain breaks, whether
    an initial rest was found (and its length in ms), QR fallbacks.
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


def network_error_and_jacobians(
    R_i: np.ndarray,
    p_i: np.ndarray,
    R_j: np.ndarray,
    p_j: np.ndarray,
    z: np.ndarray,
    T: float,
    want_jacobians: bool = True,
):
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
        err, J_i, J_j = network_error_and_jacobians(
            Pi.rotation().matrix(),
            Pi.translation(),
            Pj.rotation().matrix(),
            Pj.translation(),
            z,
            T,
            want_jacobians=H is not None,
        )
        if H is not None:
            H[0] = J_i
            H[1] = J_j
        return err

    return gtsam.CustomFactor(noise_model, [key_i, key_j], error_func)


# ----------------------------------------------------------------------------------------------
# IMU, keyframes, initial state
# ----------------------------------------------------------------------------------------------


@dataclass
class _Prepared:
    imu: ImuStream
    kf: np.ndarray  # keyframe grid indices
    interval_kind: np.ndarray  # per keyframe interval: 0 ok, 1 bridged gap (inflated), 2 broken chain
    interval_gap_s: np.ndarray  # per interval: duration of its steps next to gap samples
    st: InitialState
    counters: dict[str, int]
    warnings: list[str]
    stance_kf: np.ndarray  # (K,) bool: keyframe in stance (zero-velocity factor)

    @property
    def t_kf(self) -> np.ndarray:
        return self.imu.t_s[self.kf]

    @property
    def bias_g0_sigma(self) -> float:
        """The largest gyro-bias prior sigma."""
        return float(math.sqrt(np.max(np.diag(self.st.P)[9:12])))


def _rest_gyro_bias(imu: ImuStream, st: InitialState, cfg: SmootherConfig) -> InitialState:
    """The gyro-bias prior over a detected initial rest of ``D`` s (every init method): ``b_g`` = the mean
    gyro over the rest, ``sigma = rest_gyro_bias_sigma_factor x N_g / sqrt(D)`` in ``[1e-5,
    init.sigma_b_g_rad_s]``; records the rest in ``info``."""
    m = int(np.argmax(imu.gap)) if imu.gap.any() else len(imu)  # a rest ends at the first gap
    n = initial_rest_samples(imu.t_s[:m], imu.gyro_rad_s[:m], imu.acc_m_s2[:m], cfg.rest_detection)
    info = {**st.info, "rest_s": n * imu.dt_s, "rest_detected": n > 0}
    if n == 0 or not cfg.init.bias_from_rest:
        return dataclasses.replace(st, info=info)
    sigma = cfg.rest_gyro_bias_sigma_factor * imu.noise.gyro_noise_density_rad_s_sqrthz / math.sqrt(n * imu.dt_s)
    sigma = min(max(sigma, 1e-5), cfg.init.sigma_b_g_rad_s)
    P = st.P.copy()
    P[9:12, :] = 0.0
    P[:, 9:12] = 0.0
    P[9:12, 9:12] = np.eye(3) * sigma**2
    return dataclasses.replace(st, b_g_rad_s=imu.gyro_rad_s[:n].mean(axis=0), P=P, info=info)


def _keyframes(imu: ImuStream, k0: int, cfg: SmootherConfig) -> np.ndarray:
    """Grid indices ``k0 + round(k * keyframe_dt_s * rate)`` up to the last sample."""
    step = cfg.keyframe_dt_s * imu.imu_rate_hz
    n = int(math.floor((len(imu) - 1 - k0) / step + 1e-6)) + 1
    return np.unique(k0 + np.rint(np.arange(n) * step).astype(np.int64))


def _gap_intervals(imu: ImuStream, kf: np.ndarray, cfg: SmootherConfig) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Per keyframe interval: kind (0 ok, 1 bridged, 2 broken) and the duration of its steps next to
    gap samples; and the numbers of bridged and of chain-breaking gaps.

    A gap run of samples ``s .. e-1`` lasts ``(e - s + 1) dt`` (good sample to good sample) and makes
    the steps ``s-1 .. e-1`` invented; interval k holds the steps ``kf[k] .. kf[k+1] - 1``."""
    kind = np.zeros(kf.shape[0] - 1, dtype=int)
    gap_s = np.zeros(kf.shape[0] - 1)
    n_bridged = n_broken = 0
    for s, e in zip(*mask_runs(imu.gap), strict=True):
        first, last = s - 1, e - 1  # invented steps
        if last < kf[0] or first >= kf[-1]:
            continue
        broken = (e - s + 1) * imu.dt_s > cfg.max_gap_s
        n_broken += int(broken)
        n_bridged += int(not broken)
        k_a = max(0, int(np.searchsorted(kf, first, side="right")) - 1)
        k_b = min(kf.shape[0] - 2, int(np.searchsorted(kf, last, side="right")) - 1)
        for k in range(k_a, k_b + 1):
            steps = min(last, kf[k + 1] - 1) - max(first, kf[k]) + 1
            gap_s[k] += steps * imu.dt_s
            kind[k] = max(kind[k], 2 if broken else 1)
    return kind, gap_s, n_bridged, n_broken


def _report(
    imu: ImuStream, st: InitialState, init: str, n_bridged: int, n_broken: int, gap_s: np.ndarray, cfg: SmootherConfig
) -> tuple[dict[str, int], list[str]]:
    """Counters and warnings of the preparation."""
    c = imu.counters
    counters = dict(c)
    counters["imu_bad_samples"] = c["imu_nonfinite"] + c["imu_flagged_gap"]
    counters["imu_gaps_inflated"] = n_bridged
    counters["imu_gaps_broken"] = n_broken
    counters["initial_rest_detected"] = int(bool(st.info.get("rest_detected", False)))
    counters["initial_rest_ms"] = int(round(1000 * st.info.get("rest_s", 0.0))) if st.info.get("rest_detected") else 0
    warnings = []
    if counters["imu_bad_samples"]:
        warnings.append(
            f"{c['imu_nonfinite']} non-finite and {c['imu_flagged_gap']} gap-flagged IMU samples "
            f"({c['imu_interpolated']} grid samples interpolated, {c['imu_gap_samples']} in gaps)"
        )
    if n_bridged or n_broken:
        warnings.append(
            f"IMU gaps: {n_bridged} bridged with inflated noise, {n_broken} broke the IMU chain "
            f"(longest part in one keyframe interval {gap_s.max():.3f} s)"
        )
    if init == "static" and not st.info.get("rest_detected", True):
        warnings.append(f"static init: the first {cfg.init.rest_min_s:g} s do not look like rest; levelling may be off")
    return counters, warnings


def _prepare(seq: Sequence, cfg: SmootherConfig, init: str, source: Any = None) -> _Prepared:
    """The IMU stream, the initial state, the keyframes and the gap policy per keyframe interval."""
    imu = prepare_imu(seq, cfg.imu)
    st = initial_state(seq, imu, init, cfg.init, cfg.imu)
    st = _rest_gyro_bias(imu, st, cfg)
    if imu.t_s[-1] - st.t_s < cfg.window_s + cfg.keyframe_dt_s:
        raise LioError(
            f"sequence of {imu.t_s[-1] - st.t_s:.2f} s is shorter than one network window", path=seq.name, field="imu/t"
        )
    kf = _keyframes(imu, st.k0, cfg)
    kind, gap_s, n_bridged, n_broken = _gap_intervals(imu, kf, cfg)
    counters, warnings = _report(imu, st, init, n_bridged, n_broken, gap_s, cfg)
    stance = np.zeros(kf.shape[0], dtype=bool)
    if zupt_enabled(seq, cfg.zupt):
        W = int(round(cfg.window_s / imu.dt_s))
        full = stance_mask(imu, cfg.zupt, cfg.imu.gravity_m_s2, source, st, W)
        counters.update(label_counts(full, seq.stance_labels))
        stance = full[kf]
    counters["zupt_factors"] = int(np.count_nonzero(stance))
    return _Prepared(imu, kf, kind, gap_s, st, counters, warnings, stance)


def _attitudes(imu: ImuStream, a: int, b: int, R_a: np.ndarray, b_g: np.ndarray) -> np.ndarray:
    """``R_wb`` (b - a + 1, 3, 3) at grid samples ``a .. b`` from ``R_a`` at ``a``: ``R_{k+1} = R_k Exp(phi_k)``
    with strapdown's step rotation vectors (cubic rule + coning), gyro bias (3,) or per step (b - a, 3)."""
    return gyro_attitudes(imu.omega_int[a:b], imu.gyro_rad_s[a : b + 1], imu.dt_s, R_a, b_g)


def _sample_orientations(
    prep: _Prepared, R_kf: np.ndarray | None = None, bg_kf: np.ndarray | None = None
) -> np.ndarray:
    """R_wb (N, 3, 3) at every grid sample by gyro integration from the first keyframe: from the
    initial state with its gyro bias (``R_kf is None``), or restarted at each keyframe's orientation
    with its gyro bias. Samples before the first keyframe hold its orientation."""
    imu, kf = prep.imu, prep.kf
    k0, N = int(kf[0]), len(imu)
    R = np.empty((N, 3, 3))
    if R_kf is None:
        R[k0:] = _attitudes(imu, k0, N - 1, prep.st.R_wb, prep.st.b_g_rad_s)
    else:
        assert bg_kf is not None
        seg = np.clip(np.searchsorted(kf, np.arange(k0, N - 1), side="right") - 1, 0, kf.shape[0] - 1)
        P = _attitudes(imu, k0, N - 1, np.eye(3), bg_kf[seg])
        seg_n = np.clip(np.searchsorted(kf, np.arange(k0, N), side="right") - 1, 0, kf.shape[0] - 1)
        R[k0:] = R_kf[seg_n] @ np.swapaxes(P[kf[seg_n] - k0], 1, 2) @ P
    R[:k0] = R[k0]
    return R


# ----------------------------------------------------------------------------------------------
# Measurements
# ----------------------------------------------------------------------------------------------


@dataclass
class _Measurements:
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
    if cfg.window_orientation == "device":
        return orientations_at(seq, prep.imu.t_s, "device").as_matrix()
    return _sample_orientations(prep)


def _check_source_output(z, cov, n: int) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(z, dtype=float)
    cov = np.asarray(cov, dtype=float)
    if z.shape != (n, 3) or cov.shape != (n, 3, 3):
        raise ValueError(f"source returned z {z.shape}, cov {cov.shape}; expected ({n}, 3), ({n}, 3, 3)")
    return z, cov


def _usable(z: np.ndarray, cov: np.ndarray, counters: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """Mask of finite measurements with a positive-definite covariance, and the symmetrised covariances."""
    finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    counters["meas_nonfinite"] = int(np.sum(~finite))
    cov_sym = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    pd = np.zeros(z.shape[0], dtype=bool)
    if np.any(finite):
        eig = np.linalg.eigvalsh(np.where(finite[:, None, None], cov_sym, np.eye(3)))
        pd = finite & (eig[:, 0] > 1e-12 * np.maximum(eig[:, -1], 1e-300))
    counters["meas_bad_cov"] = int(np.sum(finite & ~pd))
    counters["meas_used"] = int(np.sum(pd))
    return pd, cov_sym


def _query_source(
    source: MeasurementSource | None,
    prep: _Prepared,
    cfg: SmootherConfig,
    i: np.ndarray,
    j: np.ndarray,
    R_samples: np.ndarray | None,
    counters: dict[str, int],
) -> tuple[_Measurements, str]:
    """Ask the source for measurements (batched); returns the usable ones and a status ('' if fine)."""
    t_i, t_j = prep.imu.t_s[prep.kf[i]], prep.imu.t_s[prep.kf[j]]
    W = int(round(cfg.window_s * prep.imu.imu_rate_hz))
    imu_w = yaw = None
    if bool(getattr(source, "needs_imu", False)) and R_samples is not None:
        imu_w = world_frame_imu(R_samples, prep.imu.gyro_rad_s, prep.imu.acc_m_s2)
        yaw = yaw_rad(R_samples)
    zs, covs = [], []
    empty = _Measurements(np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    if source is None:
        counters["meas_used"] = 0
        return empty, ""
    try:
        for s in range(0, i.shape[0], cfg.source_batch):
            sl = slice(s, s + cfg.source_batch)
            imu_n = None if imu_w is None or yaw is None else network_frame_windows(imu_w, yaw, prep.kf[i[sl]], W)
            z, cov = _check_source_output(*source(t_i[sl], t_j[sl], imu_n), t_i[sl].shape[0])
            zs.append(z)
            covs.append(cov)
    except Exception as exc:  # noqa: BLE001 - any source failure becomes a status
        counters["meas_source_failed"] = int(i.shape[0])
        return empty, f"source_error: {exc.__class__.__name__}: {exc}"
    if not zs:
        return empty, ""
    z = np.concatenate(zs)
    keep, cov = _usable(z, np.concatenate(covs) * cfg.meas_cov_scale, counters)
    return _Measurements(i[keep], j[keep], (t_j - t_i)[keep], z[keep], cov[keep]), ""


# ----------------------------------------------------------------------------------------------
# Graph construction
# ----------------------------------------------------------------------------------------------


def _prior_covariance(st: InitialState) -> np.ndarray:
    """``M P M^T`` over gtsam's tangents ``[dtheta_b, dp_b | dv | db_a, db_g]`` (15x15) from the additive
    ``P`` over ``[dtheta_w, dv, dp_w, db_g, db_a]``: ``dtheta_b = R^T dtheta_w``, ``dp_b = R^T dp_w``."""
    M = np.zeros((15, 15))
    M[0:3, 0:3] = st.R_wb.T
    M[3:6, 6:9] = st.R_wb.T
    M[6:9, 3:6] = np.eye(3)
    M[9:12, 12:15] = np.eye(3)
    M[12:15, 9:12] = np.eye(3)
    C = M @ st.P @ M.T
    return 0.5 * (C + C.T)


class _GraphBuilder:
    def __init__(self, prep: _Prepared, cfg: SmootherConfig):
        import gtsam
        from gtsam.symbol_shorthand import B, V, X

        self.gtsam = gtsam
        self.prep = prep
        self.cfg = cfg
        self.X, self.V, self.B = X, V, B
        self.params = self._params(1.0)
        self.params_gap = self._params(cfg.gap_noise_inflation)
        self.bias_hat = gtsam.imuBias.ConstantBias(prep.st.b_a_m_s2, prep.st.b_g_rad_s)
        imu = prep.imu
        self.acc_mid = 0.5 * (imu.acc_m_s2[1:] + imu.acc_m_s2[:-1])

    def _params(self, inflation: float, gyro_extra_rad2_s: float = 0.0):
        """IMU parameters; ``gyro_extra_rad2_s`` is added to the gyro's density squared (saturation)."""
        gtsam = self.gtsam
        n = self.prep.imu.noise
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(self.cfg.imu.gravity_m_s2)
        q_g = n.gyro_noise_density_rad_s_sqrthz**2 * inflation + gyro_extra_rad2_s
        p.setGyroscopeCovariance(np.eye(3) * q_g)
        p.setAccelerometerCovariance(np.eye(3) * n.acc_noise_density_m_s2_sqrthz**2 * inflation)
        p.setIntegrationCovariance(np.eye(3) * self.cfg.integration_sigma**2)
        p.setBiasOmegaCovariance(np.eye(3) * n.gyro_bias_rw_rad_s2_sqrthz**2)
        p.setBiasAccCovariance(np.eye(3) * n.acc_bias_rw_m_s3_sqrthz**2)
        return p

    def pim(self, k: int, bias=None):
        """Preintegrated measurements over keyframe interval k -> k+1 (None if the chain is broken),
        linearised about ``bias`` (a ``ConstantBias``; default the initial estimate ``bias_hat``). Step n
        gets the rate ``phi_n / dt + b_g`` (strapdown's rotation vector about ``b_g``: gtsam integrates
        ``Exp((rate - b_g) dt) = Exp(phi_n)``) and the midpoint specific force. An interval with
        saturated gyro samples spreads their added attitude variance over its length."""
        kind = self.prep.interval_kind[k]
        if kind == 2:
            return None
        a, b = self.prep.kf[k], self.prep.kf[k + 1]
        imu, dt = self.prep.imu, self.prep.imu.dt_s
        params = self.params_gap if kind == 1 else self.params
        extra = 0.0 if imu.gyro_var_extra_rad2 is None else float(imu.gyro_var_extra_rad2[a:b].sum())
        if extra > 0.0:
            params = self._params(self.cfg.gap_noise_inflation if kind == 1 else 1.0, extra / ((b - a) * dt))
        pim = self.gtsam.PreintegratedCombinedMeasurements(params, self.bias_hat if bias is None else bias)
        b_g = np.asarray((self.bias_hat if bias is None else bias).gyroscope())
        phi, _ = step_rotvecs(imu.omega_int[a:b], imu.gyro_rad_s[a : b + 1], dt, b_g, jacobian=False)
        rate = phi / dt + b_g
        for n in range(b - a):
            pim.integrateMeasurement(self.acc_mid[a + n], rate[n], dt)
        return pim

    def imu_factors(self, k: int, pim) -> list:
        """Factors between keyframes k and k+1; a broken chain gets weak links so the graph stays well posed."""
        gtsam = self.gtsam
        X, V, B = self.X, self.V, self.B
        if pim is not None:
            return [gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim)]
        g = float(self.prep.interval_gap_s[k] + self.cfg.keyframe_dt_s)
        n = self.prep.imu.noise
        pose_sig = np.array([0.5 * g] * 3 + [3.0 * g] * 3)  # rad, m: up to ~30 deg/s, 3 m/s
        bias_sig = np.concatenate(
            [
                np.full(3, n.acc_bias_rw_m_s3_sqrthz * math.sqrt(g)),
                np.full(3, n.gyro_bias_rw_rad_s2_sqrthz * math.sqrt(g)),
            ]
        )
        return [
            gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(pose_sig)),
            gtsam.BetweenFactorVector(V(k), V(k + 1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 2.0 + 5.0 * g)),
            gtsam.BetweenFactorConstantBias(
                B(k), B(k + 1), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(bias_sig)
            ),
        ]

    def prior_factors(self) -> list:
        """Priors on X(0), V(0), B(0) from the initial state (see the module docstring)."""
        gtsam = self.gtsam
        st = self.prep.st
        X, V, B = self.X(0), self.V(0), self.B(0)
        pose = gtsam.Pose3(gtsam.Rot3(st.R_wb), st.p_w_m)
        v0 = np.asarray(st.v_w_m_s, dtype=float)
        C = _prior_covariance(st)
        if not (np.any(C[:6, 6:]) or np.any(C[6:9, 9:])):
            cov = gtsam.noiseModel.Gaussian.Covariance
            return [
                gtsam.PriorFactorPose3(X, pose, cov(C[:6, :6])),
                gtsam.PriorFactorVector(V, v0, cov(C[6:9, 6:9])),
                gtsam.PriorFactorConstantBias(B, self.bias_hat, cov(C[9:, 9:])),
            ]
        A = np.linalg.cholesky(np.linalg.inv(C)).T  # |A d|^2 = d^T C^-1 d
        jf = gtsam.JacobianFactor(
            X, A[:, :6], V, A[:, 6:9], B, A[:, 9:], np.zeros(15), gtsam.noiseModel.Unit.Create(15)
        )
        lin = gtsam.Values()
        lin.insert(X, pose)
        lin.insert(V, v0)
        lin.insert(B, self.bias_hat)
        return [gtsam.LinearContainerFactor(jf, lin)]

    def _robust(self, kernel: str, k: float, base):
        """``base`` inside a Huber or Cauchy m-estimator of threshold ``k`` (whitened units), or as is."""
        est = self.gtsam.noiseModel.mEstimator
        if kernel == "none":
            return base
        return self.gtsam.noiseModel.Robust.Create((est.Huber if kernel == "huber" else est.Cauchy).Create(k), base)

    def zupt_factors(self, ks) -> list:
        """Zero-velocity priors ``V(k) = 0`` (sigma ``zupt.meas_sigma_m_s``, kernel ``zupt_robust_kernel``)
        on the stance keyframes among ``ks``."""
        cfg = self.cfg
        noise = self.gtsam.noiseModel.Isotropic.Sigma(3, cfg.zupt.meas_sigma_m_s)
        noise = self._robust(cfg.zupt_robust_kernel, cfg.zupt_robust_k, noise)
        stance = self.prep.stance_kf
        return [self.gtsam.PriorFactorVector(self.V(int(k)), np.zeros(3), noise) for k in ks if stance[k]]

    def net_factor(self, meas: _Measurements, m: int):
        base = self.gtsam.noiseModel.Gaussian.Covariance(meas.cov[m])
        base = self._robust(self.cfg.robust_kernel, self.cfg.robust_k, base)
        return network_factor(self.X(int(meas.i[m])), self.X(int(meas.j[m])), meas.z[m], float(meas.T[m]), base)

    def values(self, ks, R, p, v, bg, ba):
        """gtsam Values of keyframes ``ks`` from per-keyframe arrays."""
        gtsam = self.gtsam
        out = gtsam.Values()
        for k in ks:
            out.insert(self.X(k), gtsam.Pose3(gtsam.Rot3(R[k]), p[k]))
            out.insert(self.V(k), v[k])
            out.insert(self.B(k), gtsam.imuBias.ConstantBias(ba[k], bg[k]))
        return out

    def key_dims(self, ks) -> list[tuple[int, int]]:
        return [(self.X(k), 6) for k in ks] + [(self.V(k), 3) for k in ks] + [(self.B(k), 6) for k in ks]

    def read(self, values, ks, out: dict[str, np.ndarray]) -> None:
        """Keyframes ``ks`` from ``values`` into the arrays ``out`` (keys R or q, p, v, bg, ba)."""
        for k in ks:
            P = values.atPose3(self.X(k))
            R = P.rotation().matrix()
            if "R" in out:
                out["R"][k] = R
            if "q" in out:
                out["q"][k] = Rotation.from_matrix(R).as_quat()
            out["p"][k] = P.translation()
            out["v"][k] = values.atVector(self.V(k))
            b = values.atConstantBias(self.B(k))
            out["bg"][k] = b.gyroscope()
            out["ba"][k] = b.accelerometer()


# ----------------------------------------------------------------------------------------------
# Initial values (batch)
# ----------------------------------------------------------------------------------------------


def _measured_velocities(
    t_kf: np.ndarray, R_kf: np.ndarray, meas: _Measurements, sel: np.ndarray, t_query: np.ndarray
) -> np.ndarray:
    """World velocities ``Rz(psi_i) z`` of the selected measurements, placed at the window centres and
    interpolated (clamped) to ``t_query``."""
    psi = yaw_rad(R_kf[meas.i[sel]])
    v_c = np.einsum("bij,bj->bi", rot_z(psi), meas.z[sel])
    t_c = 0.5 * (t_kf[meas.i[sel]] + t_kf[meas.j[sel]])
    order = np.argsort(t_c, kind="stable")
    t_c, v_c = t_c[order], v_c[order]
    keep = np.concatenate([[True], np.diff(t_c) > 0])
    return np.stack([np.interp(t_query, t_c[keep], v_c[keep, d]) for d in range(3)], axis=1)


def _trapezoid_positions(p0: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``p(t)`` from ``p0`` by the trapezoid in ``v``, (len(t), 3)."""
    return p0 + np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None], axis=0)])


def _initial_states(prep: _Prepared, meas: _Measurements, R_samples: np.ndarray):
    """Single-pass keyframe initial values ``(R, v, p, b_g, b_a)``: gyro-integrated attitudes, measured
    velocities, integrated positions, biases at the prior mean."""
    t_kf, st = prep.t_kf, prep.st
    K = t_kf.shape[0]
    R_kf = R_samples[prep.kf]
    if meas.z.shape[0] > 0:
        v_kf = _measured_velocities(t_kf, R_kf, meas, np.ones(meas.z.shape[0], dtype=bool), t_kf)
    else:
        v_kf = np.tile(st.v_w_m_s, (K, 1))
    return (
        R_kf,
        v_kf,
        _trapezoid_positions(st.p_w_m, t_kf, v_kf),
        np.tile(st.b_g_rad_s, (K, 1)),
        np.tile(st.b_a_m_s2, (K, 1)),
    )


def _guess_segment(prep: _Prepared, meas: _Measurements, s: dict[str, np.ndarray], k0: int, k1: int) -> None:
    """Fill keyframes ``k0 + 1 .. k1`` of ``s`` (R, v, p, bg, ba) in place from the solved state at ``k0``:
    attitudes by gyro integration with ``bg[k0]``, velocities from the measurements, positions by the
    trapezoid, biases held."""
    kf, t_kf = prep.kf, prep.t_kf
    R_s = _attitudes(prep.imu, int(kf[k0]), int(kf[k1]), s["R"][k0], s["bg"][k0])
    s["R"][k0 + 1 : k1 + 1] = R_s[kf[k0 + 1 : k1 + 1] - kf[k0]]
    sel = (meas.i <= k1) & (meas.j >= k0)
    if np.any(sel):
        s["v"][k0 + 1 : k1 + 1] = _measured_velocities(t_kf, s["R"], meas, sel, t_kf[k0 + 1 : k1 + 1])
    else:
        s["v"][k0 + 1 : k1 + 1] = s["v"][k0]
    s["p"][k0 : k1 + 1] = _trapezoid_positions(s["p"][k0], t_kf[k0 : k1 + 1], s["v"][k0 : k1 + 1])
    s["bg"][k0 + 1 : k1 + 1] = s["bg"][k0]
    s["ba"][k0 + 1 : k1 + 1] = s["ba"][k0]


def _chunk_marginal(gb: _GraphBuilder, graph, result, k0: int, k1: int) -> list:
    """The chunk's joint Gaussian marginal on X, V, B(k1) as linear-container factors (QR elimination:
    Cholesky fails on these stiff chains)."""
    gtsam = gb.gtsam
    elim = gtsam.Ordering()
    for k in range(k0, k1):
        for key in (gb.X(k), gb.V(k), gb.B(k)):
            elim.push_back(key)
    _, marginal = graph.linearize(result).eliminatePartialSequential(elim, gtsam.EliminateQR)
    lin = gtsam.Values()
    lin.insert(gb.X(k1), result.atPose3(gb.X(k1)))
    lin.insert(gb.V(k1), result.atVector(gb.V(k1)))
    lin.insert(gb.B(k1), result.atConstantBias(gb.B(k1)))
    return [
        gtsam.LinearContainerFactor(marginal.at(n), lin) for n in range(marginal.size()) if marginal.at(n) is not None
    ]


def _solve_chunk(
    gb: _GraphBuilder,
    meas: _Measurements,
    s: dict[str, np.ndarray],
    k0: int,
    k1: int,
    anchor: list | None,
    sub: SmootherConfig,
):
    """A few LM iterations on chunk ``[k0, k1]`` (:func:`_segment_graph`); the solution goes into ``s``."""
    graph = _segment_graph(gb, meas, s, k0, k1, anchor)
    ks = range(k0, k1 + 1)
    result = _levenberg_marquardt(graph, gb.values(ks, s["R"], s["p"], s["v"], s["bg"], s["ba"]), gb.key_dims(ks), sub)[
        0
    ]
    gb.read(result, ks, s)
    return graph, result


def _chunk_ends(k_start: int, k_end: int, L: int):
    """Consecutive chunks ``(k0, k1)`` of ``L`` keyframe intervals over ``[k_start, k_end]``; a last
    chunk shorter than ``L / 2`` is merged into the one before."""
    k0 = k_start
    while k0 < k_end:
        k1 = min(k_end, k0 + L)
        if k_end - k1 < L // 2:
            k1 = k_end
        yield k0, k1
        k0 = k1


def _start_state(prep: _Prepared) -> dict[str, np.ndarray]:
    """Per-keyframe arrays ``R, v, p, bg, ba`` holding the initial state at keyframe 0 (NaN elsewhere)."""
    K = prep.kf.shape[0]
    st = prep.st
    s = {"R": np.full((K, 3, 3), np.nan), "v": np.full((K, 3), np.nan), "p": np.full((K, 3), np.nan)}
    s.update(bg=np.full((K, 3), np.nan), ba=np.full((K, 3), np.nan))
    s["R"][0], s["v"][0], s["p"][0], s["bg"][0], s["ba"][0] = (st.R_wb, st.v_w_m_s, st.p_w_m, st.b_g_rad_s, st.b_a_m_s2)
    return s


def _chunked_initial_values(
    gb: _GraphBuilder,
    prep: _Prepared,
    cfg: SmootherConfig,
    meas: _Measurements,
    s: dict[str, np.ndarray] | None = None,
    k_start: int = 0,
    k_end: int | None = None,
    anchor: list | None = None,
):
    """Batch initial values solved chunk by chunk, ``(R, v, p, b_g, b_a)`` per keyframe.

    Chunk ``[k0, k1]`` (``init_chunk_s``; no short last chunk) starts from the solved state at ``k0``
    (:func:`_guess_segment`), then :func:`_solve_chunk`; its marginal on ``X, V, B(k1)`` anchors the
    next chunk (a sliding-window filter; measurements straddling a boundary are left out here only).
    Over the whole sequence from the initial state and its priors, or (``s``, a batch chunk) over
    ``[k_start, k_end]`` from ``s`` at ``k_start`` anchored by ``anchor``.
    """
    s = _start_state(prep) if s is None else s
    k_end = prep.kf.shape[0] - 1 if k_end is None else k_end
    L = max(1, int(round(cfg.init_chunk_s / cfg.keyframe_dt_s)))
    sub = dataclasses.replace(cfg, max_iterations=int(cfg.init_chunk_iterations))
    for k0, k1 in _chunk_ends(k_start, k_end, L):
        _guess_segment(prep, meas, s, k0, k1)
        graph, result = _solve_chunk(gb, meas, s, k0, k1, anchor, sub)
        if k1 < k_end:
            anchor = _chunk_marginal(gb, graph, result, k0, k1)
    return s["R"], s["v"], s["p"], s["bg"], s["ba"]


def _init_needs_chunks(cfg: SmootherConfig, bias_g_sigma: float, duration_s: float) -> bool:
    """Chunked initial values unless the single-pass guess is trusted: its attitude drift, the
    gyro-bias sigma x the duration, is below ``init_max_drift_rad``."""
    return cfg.init_chunk_s > 0 and bias_g_sigma * duration_s >= cfg.init_max_drift_rad


def _initial_values(
    gb: _GraphBuilder,
    prep: _Prepared,
    cfg: SmootherConfig,
    meas: _Measurements,
    R_samples: np.ndarray,
    counters: dict[str, int],
    warnings: list[str],
):
    """Batch initial values: chunked unless the single-pass guess is trusted (or the chunks fail)."""
    counters["init_chunked"] = int(_init_needs_chunks(cfg, prep.bias_g0_sigma, float(prep.imu.t_s[-1] - prep.st.t_s)))
    if counters["init_chunked"]:
        try:
            vals = _chunked_initial_values(gb, prep, cfg, meas)
            if not all(np.all(np.isfinite(x)) for x in vals):
                raise RuntimeError("non-finite chunk solution")
            return vals
        except Exception as exc:  # noqa: BLE001 - fall back to the integrated guess
            warnings.append(
                f"chunked initialisation failed ({exc.__class__.__name__}); initial values from gyro integration"
            )
    return _initial_states(prep, meas, R_samples)


def _levenberg_marquardt(graph, values, key_dims, cfg: SmootherConfig, keep_damping: bool = False):
    """Levenberg-Marquardt driven from Python: ``(values, error, iterations, converged, used_qr)``.

    gtsam's own ``LevenbergMarquardtOptimizer`` hands its internal Values to every Python
    CustomFactor callback by copy (O(variables) per call), which made a 10-minute batch take
    ~12 min; linearising a Python-owned ``Values`` here avoids that and scales linearly.
    Damping ``lambda I`` on every variable (gtsam's default), lambda x10 on rejection, /10 on
    success down to ``cfg.lambda_min``; ``keep_damping``: not /10 after an iteration that had to
    raise it (a chunk's weak yaw prior otherwise makes LM alternate between an overshooting and a
    succeeding damping, two solves per iteration); Cholesky elimination with a QR retry when the
    damped system is indeterminate.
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
    lam, used_qr, converged, iterations = max(cfg.lambda_initial, cfg.lambda_min), False, False, 0
    while iterations < cfg.max_iterations and not converged:
        lin = graph.linearize(values)
        accepted = raised = False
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
                    lam, raised = lam * 10.0, True
                    continue
            new_values = values.retract(delta)
            new_err = float(graph.error(new_values))
            if np.isfinite(new_err) and new_err <= err:
                decrease = err - new_err
                values, accepted = new_values, True
                converged = decrease <= cfg.relative_error_tol * err or decrease <= cfg.absolute_error_tol
                err = new_err
                lam = lam if keep_damping and raised else max(lam / 10.0, cfg.lambda_min)
                break
            lam, raised = lam * 10.0, True
        iterations += 1
        if not accepted:  # no damping gives a decrease: at a minimum (to numerical precision)
            converged = True
    return values, err, iterations, converged, used_qr


# ----------------------------------------------------------------------------------------------
# Batch
# ----------------------------------------------------------------------------------------------


def _empty_arrays(K: int) -> dict[str, np.ndarray]:
    return {
        "p": np.full((K, 3), np.nan),
        "v": np.full((K, 3), np.nan),
        "q": np.full((K, 4), np.nan),
        "bg": np.full((K, 3), np.nan),
        "ba": np.full((K, 3), np.nan),
    }


def _first_line(exc: Exception) -> str:
    s = str(exc).strip()
    return s.splitlines()[0] if s else ""


def _segment_graph(
    gb: _GraphBuilder,
    meas: _Measurements,
    s: dict[str, np.ndarray],
    k0: int,
    k1: int,
    anchor: list | None,
    progress: bool = False,
    net: np.ndarray | None = None,
):
    """Factors on keyframes ``k0 .. k1``: the priors (``anchor is None``) or ``anchor``, the IMU factors
    preintegrated about the biases in ``s``, the network factors inside (or those of the mask ``net``),
    the zero-velocity factors (from ``k0 + 1`` with an anchor: ``k0``'s belongs to the chunk before)."""
    gtsam = gb.gtsam
    graph = gtsam.NonlinearFactorGraph()
    for f in gb.prior_factors() if anchor is None else anchor:
        graph.add(f)
    for k in _progress(range(k0, k1), progress, k1 - k0, "imu factors"):
        for f in gb.imu_factors(k, gb.pim(k, gtsam.imuBias.ConstantBias(s["ba"][k], s["bg"][k]))):
            graph.add(f)
    for m in np.nonzero((meas.i >= k0) & (meas.j <= k1) if net is None else net)[0]:
        graph.add(gb.net_factor(meas, int(m)))
    for f in gb.zupt_factors(range(k0 if anchor is None else k0 + 1, k1 + 1)):
        graph.add(f)
    return graph


def _optimize(graph, values, key_dims, cfg: SmootherConfig, counters: dict[str, int], keep_damping: bool = False):
    """LM (:func:`_levenberg_marquardt`) with failures as a status: ``(result, final_error, initial_error,
    iterations, status)``."""
    try:
        initial_error = float(graph.error(values))
    except Exception:  # noqa: BLE001
        initial_error = float("nan")
    try:
        result, final_error, iterations, converged, used_qr = _levenberg_marquardt(
            graph, values, key_dims, cfg, keep_damping
        )
        counters["lm_qr_fallback"] = max(counters.get("lm_qr_fallback", 0), int(used_qr))
        return result, final_error, initial_error, iterations, "ok" if converged else "max_iterations"
    except Exception as exc:  # noqa: BLE001 - IndeterminantLinearSystemException etc.
        counters["lm_qr_fallback"] = 1
        status = f"optimizer_failed: {exc.__class__.__name__}: {_first_line(exc)}"
        return values, initial_error, initial_error, 0, status


def _batch_marginals(gb: _GraphBuilder, graph, result, ks, p_sig: np.ndarray, yaw_sig: np.ndarray) -> str:
    """Position and yaw sigmas of keyframes ``ks`` into ``p_sig`` / ``yaw_sig``; a status suffix on failure."""
    try:
        marg = gb.gtsam.Marginals(graph, result)
        for k in ks:
            R = result.atPose3(gb.X(k)).rotation().matrix()
            p_sig[k], yaw_sig[k] = _sigmas_from_cov(R, marg.marginalCovariance(gb.X(k)))
    except Exception as exc:  # noqa: BLE001
        return f"; marginals_failed: {exc.__class__.__name__}"
    return ""


def _batch_result(prep: _Prepared, init: str, s: dict[str, np.ndarray], fit: dict, p_sig, yaw_sig, warnings):
    """A batch :class:`SmootherResult` from the per-keyframe arrays ``s`` and the solve's ``fit``."""
    q = Rotation.from_matrix(s["R"]).as_quat() if "R" in s else s["q"]
    return SmootherResult(
        "batch",
        init,
        prep.t_kf.copy(),
        s["p"],
        s["v"],
        q,
        s["bg"],
        s["ba"],
        fit["status"],
        fit["counters"],
        fit["final_error"],
        fit["initial_error"],
        fit["iterations"],
        fit["timings"],
        p_sig,
        yaw_sig,
        warnings=warnings,
    )


def _run_batch(
    prep: _Prepared,
    cfg: SmootherConfig,
    meas: _Measurements,
    R_samples: np.ndarray,
    counters: dict[str, int],
    timings: dict[str, float],
    progress: bool,
    init: str,
) -> SmootherResult:
    """One graph over the whole sequence, or chunks (:func:`_run_chunked`) past ``batch_chunk_after_s``."""
    if 0 < cfg.batch_chunk_after_s < float(prep.t_kf[-1] - prep.t_kf[0]):
        return _run_chunked(prep, cfg, meas, counters, timings, progress, init)
    t0 = time.perf_counter()
    gb = _GraphBuilder(prep, cfg)
    K = prep.kf.shape[0]
    warnings: list[str] = []
    timings, counters = dict(timings), dict(counters)
    R_kf, v_kf, p_kf, bg_kf, ba_kf = _initial_values(gb, prep, cfg, meas, R_samples, counters, warnings)
    timings["init_s"] = time.perf_counter() - t0
    s0 = {"R": R_kf, "v": v_kf, "p": p_kf, "bg": bg_kf, "ba": ba_kf}
    graph = _segment_graph(gb, meas, s0, 0, K - 1, None, progress)
    values = gb.values(range(K), R_kf, p_kf, v_kf, bg_kf, ba_kf)
    counters["imu_factors"] = int(np.sum(prep.interval_kind != 2))
    counters["net_factors"] = int(meas.z.shape[0])
    counters["factors"] = int(graph.size())
    counters["variables"] = int(values.size())
    counters["batch_chunks"] = 1
    timings["build_s"] = time.perf_counter() - t0 - timings["init_s"]
    t1 = time.perf_counter()
    result, final_error, initial_error, iterations, status = _optimize(
        graph, values, gb.key_dims(range(K)), cfg, counters
    )
    timings["optimize_s"] = time.perf_counter() - t1
    out = _empty_arrays(K)
    gb.read(result, range(K), out)
    p_sig = yaw_sig = None
    if cfg.marginals and status in ("ok", "max_iterations"):
        t2 = time.perf_counter()
        p_sig, yaw_sig = np.full((K, 3), np.nan), np.full(K, np.nan)
        status += _batch_marginals(gb, graph, result, range(0, K, cfg.marginals_every), p_sig, yaw_sig)
        timings["marginals_s"] = time.perf_counter() - t2
    fit = {"status": status, "counters": counters, "final_error": final_error, "initial_error": initial_error}
    fit.update(iterations=iterations, timings=timings)
    return _batch_result(prep, init, out, fit, p_sig, yaw_sig, warnings)


# ----------------------------------------------------------------------------------------------
# Batch in chunks
# ----------------------------------------------------------------------------------------------


def _key_kind(key: int) -> str:
    """``"x"``, ``"v"`` or ``"b"``: the symbol of a key."""
    import gtsam

    return chr(gtsam.Symbol(key).chr())


def _tangent(lin, values, key: int) -> np.ndarray:
    """The tangent of ``values`` at ``key`` about ``lin`` (gtsam's ``localCoordinates``)."""
    kind = _key_kind(key)
    if kind == "x":
        return lin.atPose3(key).localCoordinates(values.atPose3(key))
    if kind == "v":
        return values.atVector(key) - lin.atVector(key)
    return values.atConstantBias(key).vector() - lin.atConstantBias(key).vector()


@dataclass
class _Gaussian:
    """A Gaussian factor ``|A d - r|^2`` on the tangents ``d`` of ``keys`` (Pose3 ``[rot, pos]``,
    velocities, biases ``[b_a, b_g]``) about the linearisation point ``lin`` (gtsam Values)."""

    keys: list[int]
    A: np.ndarray
    r: np.ndarray
    lin: Any  # gtsam.Values

    @property
    def offsets(self) -> np.ndarray:
        return np.cumsum([0] + [6 if _key_kind(k) != "v" else 3 for k in self.keys])

    def factor(self, gb: _GraphBuilder):
        """As a factor: ``A d - r`` with Jacobian ``A`` at ``d = lin.localCoordinates(values)``, as gtsam's
        ``LinearContainerFactor`` (whose linear factors the Python wrapper builds on at most 3 keys)."""
        A, r, lin, keys, o = self.A, self.r, self.lin, list(self.keys), self.offsets
        blocks = [A[:, o[n] : o[n + 1]] for n in range(len(keys))]

        def error_func(this, values, H):
            if H is not None:
                for n, block in enumerate(blocks):
                    H[n] = block
            return A @ np.concatenate([_tangent(lin, values, key) for key in keys]) - r

        return gb.gtsam.CustomFactor(gb.gtsam.noiseModel.Unit.Create(A.shape[0]), keys, error_func)

    def _project_out(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(I - P) A``, ``(I - P) r`` with ``P`` the projector on ``range(A T)``: the directions ``T``
        (columns in the tangent) marginalised out."""
        U, sv, _ = np.linalg.svd(self.A @ T, full_matrices=False)
        Q = U[:, sv > 1e-9 * np.linalg.norm(self.A, 2)]
        return self.A - Q @ (Q.T @ self.A), self.r - Q @ (Q.T @ self.r)

    def position_free(self) -> _Gaussian:
        """The common translation of the poses marginalised out (``R_k^T t`` in each pose's position rows)."""
        o = self.offsets
        T = np.zeros((self.A.shape[1], 3))
        for n, key in enumerate(self.keys):
            if _key_kind(key) == "x":
                T[o[n] + 3 : o[n] + 6] = self.lin.atPose3(key).rotation().matrix().T
        return _Gaussian(self.keys, *self._project_out(T), self.lin)

    def only(self, keys: list[int]) -> _Gaussian:
        """The marginal on ``keys`` (the others' tangents marginalised out)."""
        o = self.offsets
        drop = [n for n, key in enumerate(self.keys) if key not in keys]
        cols = np.concatenate([np.arange(o[n], o[n + 1]) for n in drop]) if drop else np.zeros(0, dtype=int)
        T = np.zeros((self.A.shape[1], cols.shape[0]))
        T[cols, np.arange(cols.shape[0])] = 1.0
        A, r = self._project_out(T)
        keep = np.setdiff1d(np.arange(self.A.shape[1]), cols)
        return _Gaussian([k for k in self.keys if k in keys], A[:, keep], r, self.lin)

    def tilt_bias_g_sigma(self, key: int, up_b: np.ndarray) -> float:
        """The largest sigma of bias ``key``'s gyro part across the body-frame up ``up_b``: the part that
        tilts a guess (pseudo-inverse of the marginal). Directions it leaves undetermined give inf where
        their tilting gyro part exceeds 0.1: the one of the gyro bias about up (with yaw) mixes a few %
        of tilt into its eigenvector."""
        A = self.only([key]).A
        lam, U = np.linalg.eigh(A.T @ A)
        ok = lam > 1e-12 * max(lam[-1], 1e-300)
        P = np.eye(3) - np.outer(up_b, up_b)
        if np.any(np.linalg.norm(P @ U[3:6, ~ok], axis=0) > 0.1):
            return math.inf
        cov_gg = ((U[:, ok] / lam[ok]) @ U[:, ok].T)[3:6, 3:6]
        return float(math.sqrt(max(np.linalg.eigvalsh(P @ cov_gg @ P)[-1], 0.0)))


def _marginal_on(gb: _GraphBuilder, graph, result, keys: list[int]) -> _Gaussian:
    """The Gaussian marginal of ``graph`` (linearised at ``result``) on ``keys``: multifrontal Cholesky
    in a COLAMD order with the kept keys last (QR where Cholesky fails), then one factor ``|R d - r|^2``
    with ``R^T R = G``, ``R^T r = g`` from the marginal's information ``(G, g)`` (its null space, e.g.
    a future's position and yaw, left out): the same Gaussian without its constant error, so that the
    summed errors of the chunks stay those of their own factors."""
    gtsam = gb.gtsam
    lin_graph = graph.linearize(result)
    last, order = gtsam.KeyVector(), gtsam.Ordering()
    for key in keys:
        last.append(key)
        order.push_back(key)
    full = gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(lin_graph, last)
    elim = gtsam.Ordering()
    for n in range(full.size() - len(keys)):
        elim.push_back(full.at(n))
    try:
        marginal = lin_graph.eliminatePartialMultifrontal(elim)[1]
    except RuntimeError:
        marginal = lin_graph.eliminatePartialMultifrontal(elim, gtsam.EliminateQR)[1]
    G, g = marginal.hessian(order)
    lam, U = np.linalg.eigh(0.5 * (G + G.T))
    keep = lam > 1e-12 * max(lam[-1], 1e-300)
    lin = gtsam.Values()
    for key in keys:
        kind = _key_kind(key)
        if kind == "x":
            lin.insert(key, result.atPose3(key))
        elif kind == "v":
            lin.insert(key, result.atVector(key))
        else:
            lin.insert(key, result.atConstantBias(key))
    A = np.sqrt(lam[keep])[:, None] * U[:, keep].T
    return _Gaussian(list(keys), A, (U[:, keep].T @ g) / np.sqrt(lam[keep]), lin)


def _chunk_initial_values(
    gb, prep, cfg, meas, s, a: int, b: int, anchor: list | None, sigma_bg: float, warnings: list[str]
) -> bool:
    """Initial values of keyframes ``a + 1 .. b`` from the solved state at ``a`` in ``s``: the single-pass
    guess (:func:`_guess_segment`) if trusted (``sigma_bg`` over the chunk: the priors' gyro-bias sigma,
    or the tilting part of the past's, since a yaw drift of the guess also turns the measured velocities
    it integrates), else chunked (:func:`_chunked_initial_values`, anchored by ``anchor``); ``True`` when
    chunked."""
    if _init_needs_chunks(cfg, sigma_bg, float(prep.t_kf[b] - prep.t_kf[a])):
        start = {name: x[a].copy() for name, x in s.items()}
        try:
            _chunked_initial_values(gb, prep, cfg, meas, s, a, b, anchor)
            if all(np.all(np.isfinite(x[a : b + 1])) for x in s.values()):
                return True
            raise RuntimeError("non-finite chunk solution")
        except Exception as exc:  # noqa: BLE001 - fall back to the integrated guess
            warnings.append(
                f"chunked initialisation failed ({exc.__class__.__name__}) at {prep.t_kf[a]:.1f} s; "
                "initial values from gyro integration"
            )
            for name, x in s.items():
                x[a] = start[name]
    _guess_segment(prep, meas, s, a, b)
    return False


class _ChunkFailed(Exception):
    pass


class _Chunks:
    """The chunks ``[a, b]`` of a chunked batch (consecutive, sharing their boundary keyframes), the
    solution ``s`` and the fit of the final solves.

    A network factor belongs to the chunk of its later keyframe ``j``; one that straddles a boundary
    ``a`` brings the pose of its ``i < a`` into the chunk (``sep[c]``). Chunk c's prior from the past
    (``prior[c]``) and the one of chunk c - 1 from the future (``future[c - 1]``) are Gaussians on
    the separator: those poses and ``X, V, B(a)``. The chunks' own factors do not change under a
    translation of all positions, so the translation is left out of the priors from the past (a weak
    absolute position under stiff IMU chains makes Cholesky fail) and the position of ``X(a)`` is
    pinned instead (:meth:`pin`); :meth:`stitch` joins the chunks' positions. With the only absolute
    position at keyframe 0, this is the same optimum."""

    FORWARD_RELATIVE_TOL = 1e-3

    def __init__(self, gb: _GraphBuilder, meas: _Measurements, counters: dict[str, int], progress: bool):
        self.gb, self.cfg, self.meas, self.counters, self.progress = gb, gb.cfg, meas, counters, progress
        K = gb.prep.kf.shape[0]
        L = max(1, int(round(self.cfg.batch_chunk_s / self.cfg.keyframe_dt_s)))
        self.bounds = list(_chunk_ends(0, K - 1, L))
        n = len(self.bounds)
        self.sep = [np.unique(meas.i[(meas.i < a) & (meas.j > a)]) for a, _ in self.bounds]
        self.prior: list[_Gaussian | None] = [None] * n
        self.future: list[_Gaussian | None] = [None] * n
        self.p_start = np.full((n, 3), np.nan)  # each chunk's own solution at its first keyframe
        self.s = _start_state(gb.prep)
        self.status, self.iterations, self.current, self.look_end = "ok", 0, 0, 0
        self.initial_error, self.final_errors = 0.0, np.zeros(n)
        marg = self.cfg.marginals
        self.p_sig = np.full((K, 3), np.nan) if marg else None
        self.yaw_sig = np.full(K, np.nan) if marg else None

    def separator(self, c: int) -> list[int]:
        """The keys of chunk c's separator from the chunk before."""
        gb, a = self.gb, self.bounds[c][0]
        return [gb.X(int(i)) for i in self.sep[c]] + [gb.X(a), gb.V(a), gb.B(a)]

    def own(self, c: int):
        """Chunk c's own factors (each factor of the whole graph is in one chunk)."""
        a, b = self.bounds[c]
        net = self.meas.j <= b if c == 0 else (self.meas.j > a) & (self.meas.j <= b)
        return _segment_graph(self.gb, self.meas, self.s, a, b, None if c == 0 else [], net=net)

    def pin(self, k: int):
        """Holds the position of ``X(k)`` at its value in ``s`` (1 mm), nothing else."""
        gtsam, gb = self.gb.gtsam, self.gb
        A = np.hstack([np.zeros((3, 3)), np.eye(3) / 1e-3])
        lin = gtsam.Values()
        lin.insert(gb.X(k), gtsam.Pose3(gtsam.Rot3(self.s["R"][k]), self.s["p"][k]))
        jf = gtsam.JacobianFactor(gb.X(k), A, np.zeros(3), gtsam.noiseModel.Unit.Create(3))
        return gtsam.LinearContainerFactor(jf, lin)

    def anchor(self, c: int) -> list | None:
        """The prior on ``X, V, B(a)`` alone and the pin (for the chunked initial values)."""
        prior = self.prior[c]
        if prior is None:
            return None
        gb, a = self.gb, self.bounds[c][0]
        return [prior.only([gb.X(a), gb.V(a), gb.B(a)]).factor(gb), self.pin(a)]

    def graph(self, c: int, own, with_future: bool = True):
        """Chunk c's own factors with its priors (and the position pin at ``a`` after the first chunk)."""
        graph = self.gb.gtsam.NonlinearFactorGraph()
        graph.push_back(own)
        prior, future = self.prior[c], self.future[c] if with_future else None
        if prior is not None:
            graph.add(prior.factor(self.gb))
            graph.add(self.pin(self.bounds[c][0]))
        if future is not None:
            graph.add(future.factor(self.gb))
        return graph

    def solve(self, c: int, initial: bool):
        """LM on chunk c (:meth:`graph`); the solution into ``s``. Returns its own factors, the graph
        and the solution. The forward solves that are solved again (all but the last chunk's) stop at a
        relative error decrease of ``FORWARD_RELATIVE_TOL``: they give linearisation points and starts."""
        own = self.own(c)
        graph = self.graph(c, own)
        again = initial and c < len(self.bounds) - 1
        return own, graph, self.optimize(c, graph, own, self.bounds[c][1], initial, loose=again)

    def optimize(self, c: int, graph, own, e: int, initial: bool, loose: bool):
        """LM on ``graph`` over keyframes ``a .. e`` of chunk c and its separator poses, started from
        ``s``; keyframes ``a .. e`` of the solution (after ``a`` but in the first chunk: the separator
        is the chunk before's) into ``s``, its first position and own error recorded; LM keeps a damping
        it had to raise (``keep_damping``). ``loose``: to ``FORWARD_RELATIVE_TOL``, and a
        ``max_iterations`` stop is not the run's status."""
        gb, s, a = self.gb, self.s, self.bounds[c][0]
        ks, sep = range(a, e + 1), [int(i) for i in self.sep[c]]
        values = gb.values(ks, s["R"], s["p"], s["v"], s["bg"], s["ba"])
        for i in sep:
            values.insert(gb.X(i), gb.gtsam.Pose3(gb.gtsam.Rot3(s["R"][i]), s["p"][i]))
        if initial:
            self.initial_error += float(own.error(values))
        key_dims = gb.key_dims(ks) + [(gb.X(i), 6) for i in sep]
        tol = max(self.cfg.relative_error_tol, self.FORWARD_RELATIVE_TOL)
        cfg = dataclasses.replace(self.cfg, relative_error_tol=tol) if loose else self.cfg
        result, _, _, iterations, status = _optimize(graph, values, key_dims, cfg, self.counters, keep_damping=True)
        self.iterations += iterations
        if status not in ("ok", "max_iterations"):
            raise _ChunkFailed(status)
        if status == "max_iterations" and not loose:
            self.status = status
        gb.read(result, ks if c == 0 else range(a + 1, e + 1), s)
        self.p_start[c] = result.atPose3(gb.X(a)).translation()
        self.final_errors[c] = float(own.error(result))
        return result

    def ahead(self, c: int) -> tuple[int, np.ndarray]:
        """The lookahead of chunk c: its last keyframe ``e`` and the mask of the network factors ending
        in ``(b, e]`` (after the chunk's last keyframe ``b``)."""
        b, K = self.bounds[c][1], self.gb.prep.kf.shape[0]
        e = min(K - 1, b + int(round(self.cfg.batch_chunk_lookahead_s / self.cfg.keyframe_dt_s)))
        return e, (self.meas.j > b) & (self.meas.j <= e)

    def solve_ahead(self, c: int, prep: _Prepared, warnings: list[str], sigma_bg: float) -> tuple[bool, int]:
        """Chunk c solved once with the factors of its lookahead (:meth:`ahead`); the solution into ``s``
        (the lookahead's the next chunk's start), its marginal on the next separator from its own
        factors and priors at that solution (``prior[c + 1]``). Returns (chunked initial values, own
        factors)."""
        gb, s, (a, b) = self.gb, self.s, self.bounds[c]
        chunked = False
        if c > 0 and self.look_end > a:  # the chunk before's lookahead is this chunk's start
            if self.look_end < b:
                _guess_segment(prep, self.meas, s, self.look_end, b)
        else:
            chunked = _chunk_initial_values(gb, prep, self.cfg, self.meas, s, a, b, self.anchor(c), sigma_bg, warnings)
        own = self.own(c)
        past = self.graph(c, own, with_future=False)
        graph, e = past, b
        if c + 1 < len(self.bounds):
            e, net = self.ahead(c)
            _guess_segment(prep, self.meas, s, b, e)
            graph = _with_factors(gb, past)
            graph.push_back(_segment_graph(gb, self.meas, s, b, e, [], net=net))
        self.look_end = e
        result = self.optimize(c, graph, own, e, initial=True, loose=False)
        self.marginals(c, graph, result)
        if c + 1 < len(self.bounds):
            self.prior[c + 1] = _marginal_on(gb, past, result, self.separator(c + 1)).position_free()
        return chunked, int(own.size())

    def lookahead(self, prep: _Prepared, warnings: list[str]) -> tuple[int, int]:
        """Every chunk in order, each solved once (:meth:`solve_ahead`); the positions stitched.
        Returns the number of chunks with chunked initial values and of own factors."""
        n = len(self.bounds)
        n_init_chunked = n_factors = 0
        sigma_bg = self.gb.prep.bias_g0_sigma
        for c in _progress(range(n), self.progress, n, "batch chunks"):
            self.current = c
            chunked, size = self.solve_ahead(c, prep, warnings, sigma_bg)
            n_init_chunked, n_factors = n_init_chunked + chunked, n_factors + size
            if c + 1 < n:
                b = self.bounds[c][1]
                prior = self.prior[c + 1]
                sigma_bg = prior.tilt_bias_g_sigma(self.gb.B(b), self.s["R"][b][2]) if prior is not None else sigma_bg
        self.stitch()
        return n_init_chunked, n_factors

    def forward(self, prep: _Prepared, warnings: list[str]) -> tuple[int, int, tuple]:
        """Solve the chunks in order, each passing its marginal on the next separator on. Returns the
        number of chunks with chunked initial values, of own factors, and the last chunk's solve."""
        gb, n = self.gb, len(self.bounds)
        n_init_chunked = n_factors = 0
        sigma_bg = prep.bias_g0_sigma
        for c in _progress(range(n), self.progress, n, "batch chunks, forward"):
            self.current = c
            a, b = self.bounds[c]
            anchor = self.anchor(c)
            n_init_chunked += _chunk_initial_values(
                gb, prep, self.cfg, self.meas, self.s, a, b, anchor, sigma_bg, warnings
            )
            own, graph, result = self.solve(c, initial=True)
            n_factors += int(own.size())
            if c + 1 < n:
                prior = _marginal_on(gb, graph, result, self.separator(c + 1))
                sigma_bg = prior.tilt_bias_g_sigma(gb.B(b), self.s["R"][b][2])
                self.prior[c + 1] = prior.position_free()
        return n_init_chunked, n_factors, (own, graph, result)

    def backward(self, last: tuple) -> None:
        """Re-solve the chunks from the last but one to the first, each with the marginal of the chunks
        after (their own factors, from their final solves), then the last chunk again with a prior from
        the final solve before it; the marginals; the positions stitched."""
        gb, n = self.gb, len(self.bounds)
        after, refreshed = last, None
        for c in _progress(range(n - 2, -1, -1), self.progress, n - 1, "batch chunks, backward"):
            self.current = c
            fut = self.future[c + 1]
            future = _with_factors(gb, after[0], None if fut is None else fut.factor(gb))
            self.future[c] = _marginal_on(gb, future, after[2], self.separator(c + 1))  # no position information
            after = self.solve(c, initial=False)
            self.marginals(c, after[1], after[2])
            if c == n - 2:
                past = self.graph(c, after[0], with_future=False)
                refreshed = _marginal_on(gb, past, after[2], self.separator(c + 1)).position_free()
        if refreshed is not None:
            self.current = n - 1
            self.prior[n - 1] = refreshed
            self.shift_to_start(n - 1)  # the chunk before moved its last keyframe
            last = self.solve(n - 1, initial=False)
        self.marginals(n - 1, last[1], last[2])
        self.stitch()

    def marginals(self, c: int, graph, result) -> None:
        """With ``marginals``: the sigmas of chunk c's queried keyframes from its final graph."""
        if self.p_sig is None or self.yaw_sig is None:
            return
        a, b = self.bounds[c]
        every, K = self.cfg.marginals_every, self.gb.prep.kf.shape[0]
        ks = range(a + (-a) % every, b if b < K - 1 else K, every)
        suffix = _batch_marginals(self.gb, graph, result, ks, self.p_sig, self.yaw_sig)
        self.status += suffix if suffix not in self.status else ""

    def shift_to_start(self, c: int) -> None:
        """Shift chunk c's positions after its first keyframe ``a`` by ``p(a)`` in ``s`` minus its own
        solution's ``p(a)``: its own factors are translation-free, so this is its solution, joined on."""
        a, b = self.bounds[c]
        if np.all(np.isfinite(self.p_start[c])):
            self.s["p"][a + 1 : b + 1] += self.s["p"][a] - self.p_start[c]
            self.p_start[c] = self.s["p"][a]

    def stitch(self) -> None:
        """Join each chunk's positions to the chunk before at its first keyframe (:meth:`shift_to_start`)."""
        for c in range(1, len(self.bounds)):
            self.shift_to_start(c)


def _run_chunked(
    prep: _Prepared,
    cfg: SmootherConfig,
    meas: _Measurements,
    counters: dict[str, int],
    timings: dict[str, float],
    progress: bool,
    init: str,
) -> SmootherResult:
    """Batch over consecutive chunks of ``batch_chunk_s`` (:func:`_chunk_ends`) at a cost and memory
    linear in the length: a forward pass solves each chunk with the marginal of the ones before on its
    separator (a filter over chunks), a backward pass re-solves each with the marginal of the ones
    after on its last separator too (exact for a linear-Gaussian graph; the past's marginals are
    linearised at the forward solutions, but the last chunk's, refreshed); :class:`_Chunks`.
    ``initial_error`` / ``final_error``: the chunks' own factors at the forward initial values / the
    solution, summed; ``iterations``: of every solve; ``factors``: the chunks' own; marginals: of each
    chunk's final graph (positions relative to its first keyframe). A failed solve stops (the rest as
    solved so far or guessed; status ``optimizer_failed: at T s: ...``)."""
    gb = _GraphBuilder(prep, cfg)
    K = prep.kf.shape[0]
    timings, counters = dict(timings), dict(counters)
    warnings: list[str] = []
    ch = _Chunks(gb, meas, counters, progress)
    s, n_init_chunked, n_factors = ch.s, 0, 0
    t0 = time.perf_counter()
    try:
        if cfg.batch_chunk_lookahead_s > 0:
            n_init_chunked, n_factors = ch.lookahead(prep, warnings)
        else:
            n_init_chunked, n_factors, last = ch.forward(prep, warnings)
            ch.backward(last)
    except (_ChunkFailed, RuntimeError, np.linalg.LinAlgError) as exc:
        where = f"optimizer_failed: at {prep.t_kf[ch.bounds[ch.current][0]]:.1f} s: "
        if isinstance(exc, _ChunkFailed):
            ch.status = str(exc).replace("optimizer_failed: ", where, 1)
        else:
            ch.status = f"{where}{exc.__class__.__name__}: {_first_line(exc)}"
        ch.final_errors[:] = np.nan
        ch.stitch()
        if not np.all(np.isfinite(s["p"])):
            first = int(np.argmax(~np.all(np.isfinite(s["p"]), axis=1)))
            _guess_segment(prep, meas, s, max(first - 1, 0), K - 1)
    timings["optimize_s"] = time.perf_counter() - t0
    counters.update(imu_factors=int(np.sum(prep.interval_kind != 2)), net_factors=int(meas.z.shape[0]))
    counters.update(
        factors=n_factors, variables=3 * K, batch_chunks=len(ch.bounds), init_chunked=int(n_init_chunked > 0)
    )
    fit = {"status": ch.status, "counters": counters, "final_error": float(np.sum(ch.final_errors))}
    fit.update(initial_error=ch.initial_error, iterations=ch.iterations, timings=timings)
    return _batch_result(prep, init, s, fit, ch.p_sig, ch.yaw_sig, warnings)


def _with_factors(gb: _GraphBuilder, graph, *factors):
    """``graph`` and the ``factors`` that are not ``None``, as a new graph."""
    out = gb.gtsam.NonlinearFactorGraph()
    out.push_back(graph)
    for f in factors:
        if f is not None:
            out.add(f)
    return out


# ----------------------------------------------------------------------------------------------
# Fixed lag
# ----------------------------------------------------------------------------------------------


class _FixedLag:
    """IncrementalFixedLagSmoother over iSAM2 (QR) fed one keyframe at a time, with its outputs."""

    def __init__(self, gb: _GraphBuilder, meas: _Measurements, cfg: SmootherConfig):
        gtsam = gb.gtsam
        self.gb, self.meas, self.cfg = gb, meas, cfg
        isam = gtsam.ISAM2Params()
        isam.setRelinearizeThreshold(cfg.isam_relinearize_threshold)
        isam.relinearizeSkip = int(cfg.isam_relinearize_skip)
        isam.setFactorization("QR")  # Cholesky hits IndeterminantLinearSystem on these stiff IMU chains
        self.smoother = gtsam.IncrementalFixedLagSmoother(float(cfg.lag_s), isam)
        self.by_j: dict[int, list[int]] = {}
        for m in range(meas.z.shape[0]):
            self.by_j.setdefault(int(meas.j[m]), []).append(m)
        self.t_kf = gb.prep.t_kf
        K = self.t_kf.shape[0]
        self.out = _empty_arrays(K)
        self.lag_p, self.lag_q = np.full((K, 3), np.nan), np.full((K, 4), np.nan)
        self.p_sig = np.full((K, 3), np.nan) if cfg.marginals else None
        self.yaw_sig = np.full(K, np.nan) if cfg.marginals else None
        st = gb.prep.st
        self.pose = gtsam.Pose3(gtsam.Rot3(st.R_wb), st.p_w_m)
        self.vel = np.array(st.v_w_m_s, dtype=float)
        self.bias = gb.bias_hat
        self.n_factors = 0
        self.next_lagged = 0

    def add(self, k: int) -> None:
        """Keyframe k: its IMU factor (about the current bias), its measurements, the pim prediction as
        its initial value; one update; the estimate of k into the outputs."""
        gb, gtsam = self.gb, self.gb.gtsam
        factors = gtsam.NonlinearFactorGraph()
        if k == 0:
            for f in gb.prior_factors():
                factors.add(f)
        else:
            pim = gb.pim(k - 1, self.bias)
            for f in gb.imu_factors(k - 1, pim):
                factors.add(f)
            if pim is not None:
                nav = pim.predict(gtsam.NavState(self.pose, self.vel), self.bias)
                self.pose, self.vel = nav.pose(), np.asarray(nav.velocity())
        for m in self.by_j.get(k, []):
            factors.add(gb.net_factor(self.meas, m))
        for f in gb.zupt_factors([k]):
            factors.add(f)
        values = gtsam.Values()
        values.insert(gb.X(k), self.pose)
        values.insert(gb.V(k), self.vel)
        values.insert(gb.B(k), self.bias)
        t = float(self.t_kf[k])
        self.n_factors += int(factors.size())
        self.smoother.update(factors, values, {gb.X(k): t, gb.V(k): t, gb.B(k): t})
        for _ in range(self.cfg.fixed_lag_extra_iterations):
            self.smoother.update()
        self._store(k)

    def _store(self, k: int) -> None:
        gb, sm = self.gb, self.smoother
        self.pose = sm.calculateEstimatePose3(gb.X(k))
        self.vel = np.asarray(sm.calculateEstimateVector(gb.V(k)))
        self.bias = sm.calculateEstimateConstantBias(gb.B(k))
        R = self.pose.rotation().matrix()
        self.out["p"][k] = self.pose.translation()
        self.out["q"][k] = Rotation.from_matrix(R).as_quat()
        self.out["v"][k] = self.vel
        self.out["bg"][k] = self.bias.gyroscope()
        self.out["ba"][k] = self.bias.accelerometer()
        if self.p_sig is not None and self.yaw_sig is not None and k % self.cfg.marginals_every == 0:
            self.p_sig[k], self.yaw_sig[k] = _sigmas_from_cov(R, sm.marginalCovariance(gb.X(k)))

    def read_lagged(self, upto_time: float | None) -> None:
        """Each keyframe's estimate just before it leaves the window (``None``: all remaining ones)."""
        K = self.t_kf.shape[0]
        while self.next_lagged < K and (upto_time is None or self.t_kf[self.next_lagged] < upto_time + 1e-6):
            try:
                P = self.smoother.calculateEstimatePose3(self.gb.X(self.next_lagged))
                self.lag_p[self.next_lagged] = P.translation()
                self.lag_q[self.next_lagged] = Rotation.from_matrix(P.rotation().matrix()).as_quat()
            except Exception:  # noqa: BLE001 - already marginalised: keep NaN
                pass
            self.next_lagged += 1

    def window_error(self) -> float:
        try:
            return float(self.smoother.getFactors().error(self.smoother.calculateEstimate()))
        except Exception:  # noqa: BLE001
            return float("nan")


def _run_fixed_lag(
    prep: _Prepared,
    cfg: SmootherConfig,
    meas: _Measurements,
    counters: dict[str, int],
    timings: dict[str, float],
    progress: bool,
    init: str,
) -> SmootherResult:
    t0 = time.perf_counter()
    fl = _FixedLag(_GraphBuilder(prep, cfg), meas, cfg)
    K = prep.kf.shape[0]
    status, k_done = "ok", -1
    try:
        for k in _progress(range(K), progress, K, "fixed-lag"):
            fl.add(k)
            if k + 1 < K:
                fl.read_lagged(float(fl.t_kf[k + 1]) - cfg.lag_s)
            k_done = k
        fl.read_lagged(None)
        total_error = fl.window_error()
    except Exception as exc:  # noqa: BLE001 - IndeterminantLinearSystemException etc.
        status = f"optimizer_failed: at keyframe {k_done + 1}: {exc.__class__.__name__}: {_first_line(exc)}"
        total_error = float("nan")
    counters = dict(counters)
    counters["imu_factors"] = int(np.sum(prep.interval_kind != 2))
    counters["net_factors"] = int(meas.z.shape[0])
    counters["factors"] = fl.n_factors
    counters["variables"] = 3 * K
    timings = dict(timings)
    timings["optimize_s"] = time.perf_counter() - t0
    o = fl.out
    return SmootherResult(
        "fixed_lag",
        init,
        fl.t_kf.copy(),
        o["p"],
        o["v"],
        o["q"],
        o["bg"],
        o["ba"],
        status,
        counters,
        total_error,
        float("nan"),
        K * (1 + cfg.fixed_lag_extra_iterations),
        timings,
        fl.p_sig,
        fl.yaw_sig,
        fl.lag_p,
        fl.lag_q,
    )


def _implausible(res: SmootherResult, prep: _Prepared, meas: _Measurements, cfg: SmootherConfig) -> str | None:
    """:mod:`filter.health`'s checks of the solution: tilt at rest-like samples, and the network factors'
    residuals ``Rz(psi_i)^T (p_j - p_i) / T - z`` whitened by their (scaled) covariance."""
    imu = prep.imu
    why = tilt_divergence(
        res.t_s, res.q_wb_xyzw, imu.t_s, imu.gyro_rad_s, imu.acc_m_s2, cfg.health, cfg.imu.gravity_m_s2
    )
    if why or meas.z.shape[0] == 0:
        return why
    R_kf = Rotation.from_quat(res.q_wb_xyzw).as_matrix()
    r = np.stack(
        [
            network_error_and_jacobians(R_kf[i], res.p_w_m[i], R_kf[j], res.p_w_m[j], z, T, want_jacobians=False)[0]
            for i, j, z, T in zip(meas.i, meas.j, meas.z, meas.T, strict=True)
        ]
    )
    return residual_divergence(res.t_s[meas.j], mahalanobis_sq(r, meas.cov), cfg.health)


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


def _refine_passes(cfg: SmootherConfig, res: SmootherResult) -> int:
    """``window_refine_passes``, with ``"auto"`` = 1 where the batch's initial values were chunked."""
    if cfg.window_refine_passes == "auto":
        return int(res.counters.get("init_chunked", 0) > 0)
    return int(cfg.window_refine_passes)


def _progress(iterable, enabled: bool, total: int, desc: str):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False)


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------


def run_smoother(
    seq: Sequence,
    source: MeasurementSource | None,
    config: SmootherConfig = SmootherConfig(),
    mode: str = "batch",
    init: str = "gt",
    progress: bool = False,
) -> SmootherResult:
    """Smooth ``seq`` with the measurements of ``source`` (``None``: IMU, priors and zero-velocity factors
    only); see the module docstring.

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
    prep = _prepare(seq, cfg, init, source)
    counters = dict(prep.counters)
    counters["keyframes"] = int(prep.kf.shape[0])
    i_req, j_req, n_gap = _request_pairs(prep, cfg)
    counters["meas_requested"] = int(i_req.shape[0])
    counters["meas_skipped_gap"] = n_gap
    needs_imu = bool(getattr(source, "needs_imu", False))
    R_samples = _sample_orientations(prep)
    R_windows = _window_orientations(prep, cfg, seq) if needs_imu else None
    meas, src_status = _query_source(source, prep, cfg, i_req, j_req, R_windows, counters)
    timings = {"prepare_s": time.perf_counter() - t_start}
    if mode == "batch":
        res = _run_batch(prep, cfg, meas, R_samples, counters, timings, progress, init)
        for _ in range(_refine_passes(cfg, res) if needs_imu and not src_status else 0):
            if not res.ok:
                break
            R_new = _sample_orientations(prep, Rotation.from_quat(res.q_wb_xyzw).as_matrix(), res.b_g)
            meas, src_status = _query_source(source, prep, cfg, i_req, j_req, R_new, counters)
            if src_status:
                break
            res = _run_batch(prep, cfg, meas, R_new, counters, timings, progress, init)
    else:
        res = _run_fixed_lag(prep, cfg, meas, counters, timings, progress, init)
    if src_status:
        res.status = src_status
    elif res.ok:
        why = _implausible(res, prep, meas, cfg)
        res.status = f"diverged {why}" if why else res.status
    res.warnings = list(prep.warnings) + res.warnings
    res.timings_s["total_s"] = time.perf_counter() - t_start
    return res
