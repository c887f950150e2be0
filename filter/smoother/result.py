"""What a smoother run returns: :class:`SmootherResult` (keyframe states, status, counters, timings), and
what each solve starts from and builds it with (:class:`_Solve`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from lio.errors import LioError
from lio.geometry import Rotation
from lio.status import RunStatus

if TYPE_CHECKING:
    from filter.smoother.config import SmootherConfig
    from filter.smoother.measurements import _Measurements
    from filter.smoother.prepare import _Prepared


@dataclass
class SmootherResult:
    """Keyframe states of one smoother run (world frame, SI units).

    ``p_w_m`` / ``q_wb_xyzw`` / ``v_w_m_s`` / ``b_g`` / ``b_a``: batch: the optimum; fixed-lag: the
    causal estimate of each keyframe right after it was added. ``p_lagged_w_m`` / ``q_lagged_wb_xyzw``
    (fixed-lag only): each keyframe's estimate just before it left the window (smoothed over
    ``lag_s``). ``p_sigma_m`` (K, 3, world axes) and ``yaw_sigma_rad`` (K,) with ``marginals``,
    NaN where not queried (a chunked batch: positions relative to each chunk's first keyframe).
    ``status``: ``OK`` (detail ``marginals_failed: ...`` where the marginals failed), ``MAX_ITERATIONS``,
    ``OPTIMIZER_FAILED``, ``SOURCE_ERROR`` (then the graph holds no network factors) or ``DIVERGED`` (a
    plausibility check of :mod:`filter.health` failed); ``ok`` is its ``usable``. ``final_error`` /
    ``initial_error``: gtsam's ``0.5 * sum(whitened residual^2)`` of the whole graph (batch; chunked:
    summed over the chunks) or of the factors left in the final window, marginal factors included
    (fixed-lag; no initial error).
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
    status: RunStatus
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
        """Whether the estimate is usable (:attr:`lio.status.RunStatus.usable`: status ``OK``)."""
        return self.status.usable

    def trajectory(self, lagged: bool = False):
        """The keyframe poses as a :class:`lio.trajectory.Trajectory` (``lagged``: fixed-lag smoothed)."""
        from lio.trajectory import Trajectory

        if lagged:
            if self.p_lagged_w_m is None:
                raise LioError("only fixed-lag results have lagged estimates", field="lagged")
            return Trajectory(self.t_s, self.p_lagged_w_m, self.q_lagged_wb_xyzw)
        return Trajectory(self.t_s, self.p_w_m, self.q_wb_xyzw)


def _empty_arrays(K: int) -> dict[str, np.ndarray]:
    """NaN per-keyframe arrays ``p``, ``v``, ``q`` (xyzw), ``bg``, ``ba`` of ``K`` keyframes."""
    return {
        "p": np.full((K, 3), np.nan),
        "v": np.full((K, 3), np.nan),
        "q": np.full((K, 4), np.nan),
        "bg": np.full((K, 3), np.nan),
        "ba": np.full((K, 3), np.nan),
    }


@dataclass(frozen=True)
class _Solve:
    """What a solve (batch, chunked or fixed-lag) starts from: the prepared sequence, the settings, the
    usable measurements, the counters and timings so far (a solve adds to copies), whether to show
    progress and the ``init`` method (recorded in the result)."""

    prep: _Prepared
    cfg: SmootherConfig
    meas: _Measurements
    counters: dict[str, int]
    timings: dict[str, float]
    progress: bool
    init: str

    def factor_counts(self, factors: int, variables: int) -> dict[str, int]:
        """The solved graph's counters: IMU factors (one per unbroken keyframe interval), network factors,
        all factors, variables."""
        imu = int(np.sum(self.prep.interval_kind != 2))
        return {
            "imu_factors": imu,
            "net_factors": int(self.meas.z.shape[0]),
            "factors": factors,
            "variables": variables,
        }

    def result(
        self, mode: str, s: dict[str, np.ndarray], fit: dict, p_sig, yaw_sig, warnings=None, lagged=(None, None)
    ) -> SmootherResult:
        """The :class:`SmootherResult` of ``mode`` from the per-keyframe arrays ``s`` (``R`` or ``q``, ``p``,
        ``v``, ``bg``, ``ba``), the solve's ``fit`` (status, counters, errors, iterations, timings), the
        sigmas and (fixed-lag) the lagged positions and attitudes."""
        q = Rotation.from_matrix(s["R"]).as_quat() if "R" in s else s["q"]
        return SmootherResult(
            mode,
            self.init,
            self.prep.t_kf.copy(),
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
            lagged[0],
            lagged[1],
            [] if warnings is None else warnings,
        )
