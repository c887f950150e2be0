"""Settings of the factor-graph smoother (SI units): :class:`SmootherConfig` and the smoother's
defaults of the shared initial-state section, :class:`SmootherInitConfig`."""

from __future__ import annotations

from dataclasses import field
from typing import ClassVar, Literal

from filter.frontend import ImuConfig, ImuInitSections, InitConfig
from filter.health import HealthConfig
from filter.zupt import ZuptConfig
from lio.config import NonNegativeFloat, PositiveFloat, PositiveInt, lio_config
from lio.errors import LioError

#: The smoother's velocity sigma [m/s] at a detected initial rest (``static`` / ``device`` init): looser
#: than the EKF's 0.01, like the smoother's other initial priors (:class:`SmootherInitConfig`).
SMOOTHER_STATIC_SIGMA_V_M_S = 0.05
#: With ``marginals``: the marginal covariance is queried at every this-many-th keyframe (1 s at 10 Hz;
#: each query costs a partial elimination).
MARGINALS_EVERY = 10


@lio_config
class SmootherInitConfig(InitConfig):
    """:class:`~filter.frontend.InitConfig` (the same keys) with the smoother's prior defaults (rad, m,
    rad/s, m/s): the shared yaw, position and gyro-bias priors (0.1 deg, 1 mm, 5e-3 rad/s) are loosened,
    so that the solution can reach a large turn-on gyro bias."""

    sigma_roll_pitch_rad: PositiveFloat = 0.01
    sigma_yaw_rad: PositiveFloat = 0.01
    sigma_p_m: PositiveFloat = 0.01
    sigma_b_g_rad_s: PositiveFloat = 0.01
    static_sigma_v_m_s: ClassVar[float] = SMOOTHER_STATIC_SIGMA_V_M_S


@lio_config
class SmootherConfig(ImuInitSections):
    """Settings of the factor-graph smoother (SI units). Defaults suit a phone-grade pedestrian."""

    keyframe_dt_s: PositiveFloat = 0.1
    """Keyframe spacing on the IMU grid, 0.05-0.2 s; ``window_s`` must be a multiple of it."""
    window_s: PositiveFloat = 1.0
    """Network window T: measurements connect keyframes T apart."""
    meas_rate_hz: PositiveFloat = 10.0
    """Network measurement rate; at most ``1 / keyframe_dt_s`` (one per keyframe)."""
    meas_cov_scale: PositiveFloat = 1.0
    """Factor covariance = scale x source covariance (> 1 discounts the correlation of overlapping windows)."""
    network_bias_sigma_m_s: tuple[NonNegativeFloat, NonNegativeFloat, NonNegativeFloat] = (0.0, 0.0, 0.0)
    """Stationary sigma [m/s] per network-frame axis of a first-order Gauss-Markov error in the source's
    velocities, ``z = h + b + w`` (docs/filters_smoother.md, section Correlated network error): one more
    Vector3 variable ``N(k)`` per keyframe when any is > 0 (the EKF's ``network_bias_sigma_m_s``, fitted
    by ``lio calibrate``). All 0: white measurement errors, no such variables."""
    network_bias_tau_s: PositiveFloat = 10.0
    """Its correlation time [s]: ``N(k+1) = exp(-dt / tau) N(k) + w_b`` over a keyframe interval ``dt``."""
    imu: ImuConfig = field(default_factory=ImuConfig)
    """The sensor (noise preset, gravity, interpolation of bad samples); shared with the EKF."""
    init: SmootherInitConfig = field(default_factory=SmootherInitConfig)
    """Initial state and its prior: the EKF's section and keys, the smoother's defaults."""
    robust_kernel: Literal["none", "huber", "cauchy"] = "none"
    """M-estimator on the network factor (threshold :data:`filter.smoother.graph.ROBUST_K`)."""
    zupt_robust_kernel: Literal["none", "huber", "cauchy"] = "huber"
    """M-estimator on the zero-velocity factors: a false stance detection (a foot moving slowly) is a
    many-sigma residual that a Gaussian factor enforces (the EKF gates it instead). Cauchy is
    non-convex and can lock the solution into a wrong minimum (threshold
    :data:`filter.smoother.graph.ZUPT_ROBUST_K`)."""
    lag_s: PositiveFloat = 5.0
    """Fixed-lag window; must exceed ``window_s`` + 2 keyframes."""
    max_iterations: PositiveInt = 50
    """Levenberg-Marquardt iterations of the batch solve (per chunk of a chunked batch)."""
    marginals: bool = False
    """Also the marginal covariances: position and yaw sigmas of every
    :data:`MARGINALS_EVERY`-th keyframe (the others NaN)."""
    max_gap_s: PositiveFloat = 0.2
    """The longest IMU gap bridged by an inflated IMU factor; a longer one breaks the IMU chain."""
    init_chunk_s: NonNegativeFloat = 3.0
    """Batch initial values are solved chunk by chunk over this many seconds (0: never, a single-pass
    guess); see :func:`filter.smoother.initial._chunked_initial_values`."""
    batch_chunk_after_s: NonNegativeFloat = 600.0
    """Batch: a sequence longer than this is solved in chunks, at a cost and memory linear in its length
    (:func:`filter.smoother.chunked._run_chunked`); 0: always one graph."""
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
    def network_bias(self) -> bool:
        """Whether the source's velocity error is modelled as white noise plus a Gauss-Markov error."""
        return any(s > 0 for s in self.network_bias_sigma_m_s)

    @property
    def window_keyframes(self) -> int:
        return int(round(self.window_s / self.keyframe_dt_s))

    @property
    def meas_stride_keyframes(self) -> int:
        return max(1, int(round(1.0 / (self.meas_rate_hz * self.keyframe_dt_s))))
