"""The driver: :func:`run_ekf` runs :class:`~filter.ekf.state.ErrorStateEkf` over a sequence (IMU front end,
chunked propagation, the measurement schedule, velocity and zero-velocity updates, gating, divergence
checks, logs)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from filter.ekf.config import EkfConfig
from filter.ekf.kernels import _pd3
from filter.ekf.log import _Log
from filter.ekf.measurement import _measurement_cov, _measurement_model
from filter.ekf.monitor import DivergenceMonitor, Gate
from filter.ekf.propagator import _gap_model, _Propagator
from filter.ekf.result import _COUNTER_OF, EkfResult, Outcome
from filter.ekf.schedule import _clone_grid, _ClosedLoopMeasurements, _OpenLoopMeasurements
from filter.ekf.state import ErrorStateEkf
from filter.ekf.zupt_updates import _ZuptUpdates
from filter.frontend import InitialState, initial_state, prepare_imu
from filter.health import false_stance, residual_divergence, tilt_divergence
from filter.sources import MeasurementSource
from filter.zupt import zupt_enabled
from lio.calibration import mahalanobis_sq
from lio.data.sequence import Sequence
from lio.geometry import gravity_w
from lio.status import OK, RunStatus, Status

#: The longest IMU gap [s] bridged by the constant-velocity model; after a longer one the velocity is
#: re-initialised (a pedestrian's velocity is unknown after 10 s without IMU).
MAX_GAP_S = 10.0
#: Velocity sigma [m/s] after that re-initialisation (v = 0): a walking speed.
GAP_RESET_SIGMA_V_M_S = 2.0
#: Skip a velocity update when ``|cos(pitch_i)|`` is below this (``|pitch| > 87 deg``: yaw ill-defined).
MIN_COS_PITCH = 0.05
#: Floor [m/s] on the per-axis sigma of a velocity measurement (after scaling): a network's reported
#: covariance is not trusted below 1 mm/s.
MIN_MEAS_SIGMA_M_S = 1e-3


def run_ekf(
    seq: Sequence,
    source: MeasurementSource | None,
    config: EkfConfig = EkfConfig(),
    init: str | InitialState = "gt",
    progress: bool = False,
    log_full_cov: bool = False,
) -> EkfResult:
    """Run the EKF over ``seq`` with measurements from ``source`` (``None``: propagation only).

    ``init``: ``"gt"``, ``"static"``, ``"device"`` or an :class:`InitialState` (its ``t_s`` is rounded to
    the IMU grid). One row per clone (``update_rate_hz``), the posterior after that clone's updates, and
    one row per update attempt; ``log_full_cov``: also the 15x15 evolving covariance at every clone
    (:attr:`EkfResult.cov15`; diagnostics, 1.8 kB per row). The run is single-threaded: on the filter's
    small matrices multithreaded BLAS only adds overhead.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        res = _Driver(seq, source, config, init, progress, log_full_cov).run()
        if config.zupt.mode == "auto" and res.zupt is not None and source is not None:
            res = _cross_check_stance(res, seq, source, config, init, log_full_cov)
        return res


def _tried_nis(res: EkfResult) -> np.ndarray:
    """The NIS of every velocity update tried (accepted or gated: a gate hides the disagreement it rejects)."""
    o = res.updates.outcome
    return res.updates.nis[(o == Outcome.ACCEPTED) | (o == Outcome.GATED)]


def _cross_check_stance(
    res: EkfResult, seq: Sequence, source: MeasurementSource, config: EkfConfig, init: Any, log_full_cov: bool
) -> EkfResult:
    """Automatic zero-velocity updates kept only when the velocity measurements agree with them: the run
    again without them, returned instead (its status noting why) when it is usable and the run with them
    is not, or :func:`filter.health.false_stance` says so; ``counters["zupt_dropped"]`` 1 or 0."""
    from dataclasses import replace

    off = _Driver(seq, source, replace(config, zupt=replace(config.zupt, mode="off")), init, False, log_full_cov).run()
    why: str | None = None
    if off.ok and not res.ok:
        why = f"zero-velocity updates dropped: with them the run {res.status}"
    elif off.ok:
        why = false_stance(_tried_nis(res), _tried_nis(off), config.health)
    chosen = off if why else res
    chosen.counters["zupt_dropped"] = int(bool(why))
    if why:
        chosen.status = chosen.status.with_note(str(why))
    return chosen


class _Driver:
    """One run of :class:`ErrorStateEkf` over a sequence: propagate, clone, update, log, check."""

    def __init__(
        self,
        seq: Sequence,
        source: MeasurementSource | None,
        cfg: EkfConfig,
        init: str | InitialState,
        progress: bool,
        log_full_cov: bool = False,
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
        bias_sigma = np.asarray(cfg.network_bias_sigma_m_s, float) if cfg.network_bias and source is not None else None
        self.ekf = ErrorStateEkf(
            self.x0,
            g.n_slots,
            T_int,
            gravity_w(cfg.imu.gravity_m_s2),
            cfg.scale_sigma,
            bias_sigma,
            cfg.network_bias_tau_s,
        )
        self.gap_F, self.gap_Q = _gap_model(T_int, imu.noise, self.ekf.ne)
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
        self.log = _Log(self.n_int + 1, n_updates, log_full_cov, self.ekf.ne)
        t_start = float(imu.t_s[self.x0.k0])
        self.gate = Gate(cfg, t_start, t_start + g.W * imu.dt_s)
        self.monitor = DivergenceMonitor(cfg)
        cols = self.ekf.slot_cols
        NS = g.n_slots
        bias_cols = np.broadcast_to(self.ekf.bias_cols, (NS, NS, self.ekf.nb))
        self.pair_cols = np.concatenate(
            [np.repeat(cols[:, None], NS, 1), np.repeat(cols[None], NS, 0), bias_cols], axis=2
        )
        self.cnt = dict.fromkeys(("updates", *_COUNTER_OF.values(), "gap_intervals", "velocity_resets"), 0)
        self.gap_run_s = 0.0
        self.zupt = _ZuptUpdates(seq, imu, g, cfg, source, self.x0) if zupt_enabled(seq, cfg.zupt) else None

    def run(self) -> EkfResult:
        ekf, log, imu, g = self.ekf, self.log, self.imu, self.grid
        ekf.clone(0)
        log.state(float(imu.t_s[self.x0.k0]), ekf)
        status = OK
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
                status = RunStatus(Status.DIVERGED, f"at t={t_j:.2f} s: {why}")
                break
        if bar is not None:
            bar.close()
        res = log.result(status, self._counters(), {**self.x0.info}, self.cfg, time.perf_counter() - self.wall0)
        res.zupt = self.zupt.log() if self.zupt is not None else None
        if status.usable:
            why = self._implausible(res)
            res.status = RunStatus(Status.DIVERGED, why) if why else status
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
        if self.gap_run_s > MAX_GAP_S:
            ekf.reset_velocity(GAP_RESET_SIGMA_V_M_S)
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
        """Update ``u`` between the clones in slots ``si``, ``sj``, unless its window touches a gap, the
        pitch of clone ``i`` leaves the yaw ill-defined, or the source's output is non-finite or its
        covariance not positive definite; ``(outcome, divergence reason)``."""
        ekf, log, cfg = self.ekf, self.log, self.cfg
        if self.window_gap[j]:
            return Outcome.GAP, None
        h, H, cos_pitch = _measurement_model(ekf.clone_R[si], ekf.clone_p[si], ekf.clone_p[sj], self.window_s, True)
        if ekf.nb:  # z = h(x) + b_n + w: the Gauss-Markov error's columns are the identity
            h, H = h + ekf.b_n, np.hstack([H, np.eye(3)])
        log.u_h[u] = h
        if cos_pitch < MIN_COS_PITCH:
            return Outcome.PITCH, None
        z, cov, finite = self.meas(j, ekf)
        log.u_z[u] = z
        if not finite:
            return Outcome.NONFINITE, None
        R = _measurement_cov(cov, cfg.meas_cov_scale, MIN_MEAS_SIGMA_M_S)
        log.u_R[u] = R
        if not _pd3(R):
            return Outcome.BAD_COV, None
        res = ekf.update(z - h, H, self.pair_cols[si, sj], R, self.gate.threshold(log.u_t[u]))
        if res.outcome == Outcome.BAD_COV:
            return res.outcome, None
        log.u_S[u], log.u_nis[u] = res.S, res.nis
        return res.outcome, self.monitor.after_update(res.nis)
