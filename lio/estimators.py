"""The estimator registry: name -> estimator, each turning a :class:`RunContext` into an
:class:`~lio.results.EstimatorResult`.

==========================  ===============================================================================
``network``                 the network's window velocities integrated from the ground-truth start
``network_rts``             the same velocities through a constant-velocity KF + RTS smoother (no IMU)
``ekf``                     the error-state EKF: IMU propagation, the network's velocity as updates
``network_ekf_att``         ``network`` with the windows cut on the EKF's own attitude (no ground-truth orientation)
``smoother``                the gtsam smoother, batch
``smoother_fixed_lag``      the gtsam smoother, fixed-lag
``motionless``              sanity baseline: the first ground-truth pose held (no IMU, no network)
``imu_only``                sanity baseline: the IMU alone, strapdown from the ground-truth start (no updates)
==========================  ===============================================================================

``network`` and ``network_rts`` share one set of window predictions per context (made once);
the wall time of each includes the predictions'. ``ekf`` and ``network_ekf_att`` share one EKF run.

Every estimator says what it needs: ``needs_network`` (a checkpoint; the oracle will not do),
``needs_gt`` (ground truth to start from, beyond what ``--init`` asks), ``settings_section`` (the
section whose ``window_s`` must be the network's window length) and ``uses_filter_orientation``
(its network windows are cut on its own attitude); ``sanity_baseline`` marks the two sanity baselines
(no fused / network ratio is shown for them: :func:`compared_with_network`). They use no measurement
source (they run beside the oracle or a network alike) and cut no windows: they name the orientation
they report in ``orientation`` (:func:`orientation_of`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lio.errors import LioError
from lio.results import EstimatorResult
from lio.status import OK
from lio.trajectory import Trajectory

if TYPE_CHECKING:  # pragma: no cover
    from lio.data.sequence import Sequence
    from lio.inference import LoadedNet
    from lio.network_only import NetworkOnlyResult
    from lio.settings import FilterSettings


@dataclass
class RunContext:
    """What the estimators of one sequence share: the sequence, the measurement source (a network ``net`` or
    the oracle's ``oracle_sigma_m_s``, exactly one), the settings."""

    seq_file: Path
    seq: Sequence
    settings: FilterSettings
    net: LoadedNet | None = None
    oracle_sigma_m_s: float | None = None
    init: str = "gt"
    seed: int = 0
    _predictions: list = field(default_factory=list, repr=False)  # [(NetworkOnlyResult, wall_s)] once made
    _ekf: list = field(default_factory=list, repr=False)  # [(EkfResult, wall_s)] once run

    def __post_init__(self) -> None:
        # the one place where network outputs become measurements: every estimator sees the calibrated covariance
        if self.net is not None:
            self.net = self.net.calibrated(self.settings.network_calibration)

    def source(self) -> Any:
        """A fresh measurement source: the network (closed loop) or the ground-truth oracle."""
        from filter.sources import OracleSource
        from lio.inference import NetworkSource

        if self.net is not None:
            return NetworkSource(self.net)
        gt = self.seq.gt
        # lio.pipeline.run_methods: exactly one source; check_sequence: the oracle has ground truth
        assert gt is not None and self.oracle_sigma_m_s is not None
        return OracleSource(gt.t_s, gt.p_w_m, gt.q_wb_xyzw, self.oracle_sigma_m_s, seed=self.seed)

    def predictions(self) -> tuple[NetworkOnlyResult, float]:
        """The network-only window predictions and the seconds they took (made on the first call)."""
        from lio.network_only import network_only

        if self.net is None:
            raise LioError("the network-only estimators need a --checkpoint", field="--methods")
        if not self._predictions:
            t = time.perf_counter()
            r = network_only(
                self.seq_file, self.seq, self.net, orientation_source=self.settings.network_orientation_source
            )
            self._predictions.append((r, time.perf_counter() - t))
        return self._predictions[0]

    def ekf_run(self) -> tuple[Any, float]:
        """The EKF's result on this context (run on the first call) and the seconds it took."""
        from filter.ekf import run_ekf

        if not self._ekf:
            t = time.perf_counter()
            r = run_ekf(self.seq, self.source(), self.settings.ekf, init=self.init)
            self._ekf.append((r, time.perf_counter() - t))
        return self._ekf[0]


@dataclass(frozen=True)
class NetworkEstimator:
    """``network``: the IONext paper's protocol (:func:`lio.network_only.network_only`)."""

    name: str = "network"
    needs_network = True  # window predictions of a network, integrated from the ground-truth start
    needs_gt = True  # its start position
    settings_section = None  # no measurement interval to match the network's windows
    uses_filter_orientation = False  # its windows are cut with network_orientation_source (gt or device)

    def run(self, ctx: RunContext) -> EstimatorResult:
        r, wall_s = ctx.predictions()
        return EstimatorResult(self.name, r.trajectory, r.status, wall_s, r, dict(r.counters))


@dataclass(frozen=True)
class NetworkRtsEstimator:
    """``network_rts``: the network's window velocities through :func:`filter.velocity_rts.run_velocity_rts`."""

    name: str = "network_rts"
    needs_network = True
    needs_gt = True
    settings_section = None
    uses_filter_orientation = False

    def run(self, ctx: RunContext) -> EstimatorResult:
        from filter.velocity_rts import run_velocity_rts

        r_net, wall_s = ctx.predictions()
        t1 = time.perf_counter()
        r = run_velocity_rts(
            r_net.t_center_s, r_net.v_w_m_s, r_net.cov_w, r_net.trajectory.p_w_m[0], ctx.settings.velocity_rts
        )
        return EstimatorResult(
            self.name, r.trajectory(), r.status, wall_s + time.perf_counter() - t1, r, dict(r_net.counters)
        )


@dataclass(frozen=True)
class EkfEstimator:
    """``ekf``: :func:`filter.ekf.run_ekf` with the context's source."""

    name: str = "ekf"
    needs_network = False
    needs_gt = False  # starts as --init says
    settings_section = "ekf"  # its window_s must be the network's window length
    uses_filter_orientation = True  # closed loop: windows from its own attitude

    def run(self, ctx: RunContext) -> EstimatorResult:
        r, wall_s = ctx.ekf_run()
        traj = Trajectory(r.t_s, r.p_w_m, r.q_wb_xyzw)
        return EstimatorResult(self.name, traj, r.status, wall_s, r, dict(r.counters))


@dataclass(frozen=True)
class NetworkOnEkfAttitudeEstimator:
    """``network_ekf_att``: the network-only protocol without ground-truth orientation: windows cut on
    the EKF's attitude (:func:`lio.network_only.network_only_on_attitude`), integrated from the
    ground-truth start. The fair baseline for the fused estimates, which see no ground truth either;
    its status is the EKF's (a diverged attitude makes the windows meaningless)."""

    name: str = "network_ekf_att"
    needs_network = True
    needs_gt = True  # integrated from the ground-truth start
    settings_section = "ekf"  # the EKF's window_s must be the network's window length
    uses_filter_orientation = True

    def run(self, ctx: RunContext) -> EstimatorResult:
        from lio.network_only import network_only_on_attitude

        ekf, ekf_s = ctx.ekf_run()
        assert ctx.net is not None  # needs_network
        t0 = time.perf_counter()
        r = network_only_on_attitude(ctx.seq, ctx.net, ekf.t_s, ekf.q_wb_xyzw)
        wall_s = ekf_s + time.perf_counter() - t0
        return EstimatorResult(self.name, r.trajectory, ekf.status, wall_s, r, dict(r.counters))


@dataclass(frozen=True)
class SmootherEstimator:
    """``smoother`` / ``smoother_fixed_lag``: :func:`filter.smoother.run_smoother` in ``mode``."""

    name: str = "smoother"
    mode: str = "batch"
    needs_network = False
    needs_gt = False
    settings_section = "smoother"
    uses_filter_orientation = True

    def run(self, ctx: RunContext) -> EstimatorResult:
        from filter.smoother import run_smoother

        t0 = time.perf_counter()
        r = run_smoother(ctx.seq, ctx.source(), ctx.settings.smoother, mode=self.mode, init=ctx.init)
        return EstimatorResult(self.name, r.trajectory(), r.status, time.perf_counter() - t0, r, dict(r.counters))


@dataclass(frozen=True)
class MotionlessEstimator:
    """``motionless``: the sanity floor of every table. The first ground-truth pose held on the ground truth's
    timestamps: its ATE is the RMSE of ``||p_gt(t) - p_gt(t_0)||``, its ALE the whole path length. Uses no
    IMU and no measurement source."""

    name: str = "motionless"
    needs_network = False
    needs_gt = True  # the ground truth's first pose and timestamps
    sanity_baseline = True  # a floor every estimate must beat, not an estimate to compare with the network
    settings_section = None
    uses_filter_orientation = False
    orientation = "gt"  # the ground truth's first orientation, held (no network windows)

    def run(self, ctx: RunContext) -> EstimatorResult:
        gt = ctx.seq.gt
        assert gt is not None  # needs_gt: lio.pipeline.check_sequence
        t0 = time.perf_counter()
        n = len(gt.t_s)
        traj = Trajectory(gt.t_s, np.tile(gt.p_w_m[0], (n, 1)), np.tile(gt.q_wb_xyzw[0], (n, 1)))
        return EstimatorResult(self.name, traj, OK, time.perf_counter() - t0)


@dataclass(frozen=True)
class ImuOnlyEstimator:
    """``imu_only``: the IMU alone, :func:`filter.imu_only.run_imu_only` (strapdown from the EKF's ``gt``
    start with its ``ekf.imu`` / ``ekf.init`` sections, no updates, biases held at the start's; poses at the
    EKF's clone rate ``ekf.update_rate_hz``). Always starts from the ground truth, whatever ``--init`` says;
    uses no measurement source."""

    name: str = "imu_only"
    needs_network = False
    needs_gt = True  # the ground-truth pose and velocity at the first IMU sample
    sanity_baseline = True  # a floor every estimate must beat, not an estimate to compare with the network
    settings_section = None
    uses_filter_orientation = False
    orientation = "imu"  # the gyro integrated from the ground-truth start (no network windows)

    def run(self, ctx: RunContext) -> EstimatorResult:
        from filter.imu_only import run_imu_only

        cfg = ctx.settings.ekf
        t0 = time.perf_counter()
        r = run_imu_only(ctx.seq, cfg.imu, cfg.init, cfg.update_rate_hz)
        return EstimatorResult(self.name, r.trajectory(), r.status, time.perf_counter() - t0, r, dict(r.counters))


#: The registry, in the order tables and plots list the methods (the sanity baselines last).
ESTIMATORS: dict[str, Any] = {
    e.name: e
    for e in (
        NetworkEstimator(),
        NetworkRtsEstimator(),
        EkfEstimator(),
        NetworkOnEkfAttitudeEstimator(),
        SmootherEstimator(),
        SmootherEstimator("smoother_fixed_lag", "fixed_lag"),
        MotionlessEstimator(),
        ImuOnlyEstimator(),
    )
}


def compared_with_network(methods: list[str] | tuple[str, ...]) -> list[str]:
    """The ``methods`` whose ATE a table shows over the network's, per sequence: all but ``network`` itself and
    the sanity baselines (``sanity_baseline``)."""
    return [m for m in methods if m != "network" and not getattr(ESTIMATORS.get(m), "sanity_baseline", False)]


def orientation_of(method: str, settings: FilterSettings) -> str:
    """Where ``method``'s network windows take their orientation: ``gt`` or ``device`` (the network-only
    estimators, ``settings.network_orientation_source``) or ``filter`` (its own estimate); an estimator
    without network windows names the orientation it reports itself (its ``orientation``: ``gt`` for
    ``motionless``, ``imu`` for ``imu_only``)."""
    est = ESTIMATORS[method]
    own = getattr(est, "orientation", None)
    if own is not None:
        return str(own)
    if est.uses_filter_orientation:
        return "filter"
    return str(settings.network_orientation_source)
