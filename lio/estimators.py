"""The estimator registry: name -> estimator, each turning a :class:`RunContext` into an
:class:`~lio.results.EstimatorResult`.

==========================  ===============================================================================
``network``                 the network's window velocities integrated from the ground-truth start
``network_rts``             the same velocities through a constant-velocity KF + RTS smoother (no IMU)
``ekf``                     the error-state EKF: IMU propagation, the network's velocity as updates
``network_ekf_att``         ``network`` with the windows cut on the EKF's own attitude (no ground-truth orientation)
``smoother``                the gtsam smoother, batch
``smoother_fixed_lag``      the gtsam smoother, fixed-lag
==========================  ===============================================================================

``network`` and ``network_rts`` share one set of window predictions per context (made once);
the wall time of each includes the predictions'. ``ekf`` and ``network_ekf_att`` share one EKF run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lio.errors import LioError
from lio.results import EstimatorResult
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
    settings_section = "smoother"
    uses_filter_orientation = True

    def run(self, ctx: RunContext) -> EstimatorResult:
        from filter.smoother import run_smoother

        t0 = time.perf_counter()
        r = run_smoother(ctx.seq, ctx.source(), ctx.settings.smoother, mode=self.mode, init=ctx.init)
        return EstimatorResult(self.name, r.trajectory(), r.status, time.perf_counter() - t0, r, dict(r.counters))


#: The registry, in the order tables and plots list the methods.
ESTIMATORS: dict[str, Any] = {
    e.name: e
    for e in (
        NetworkEstimator(),
        NetworkRtsEstimator(),
        EkfEstimator(),
        NetworkOnEkfAttitudeEstimator(),
        SmootherEstimator(),
        SmootherEstimator("smoother_fixed_lag", "fixed_lag"),
    )
}


def orientation_of(method: str, settings: FilterSettings) -> str:
    """Where ``method``'s network windows take their orientation: ``gt`` or ``device`` (the network-only
    estimators, ``settings.network_orientation_source``) or ``filter`` (its own estimate)."""
    if ESTIMATORS[method].uses_filter_orientation:
        return "filter"
    return str(settings.network_orientation_source)
