"""Zero-velocity updates at the clones in stance (docs/architecture.md, section Zero-velocity updates;
derivation in docs/filters_ekf.md, section Zero-velocity updates)."""

from __future__ import annotations

from typing import Any

import numpy as np

from filter.ekf.config import EkfConfig
from filter.ekf.propagator import _Propagator
from filter.ekf.result import Outcome, ZuptLog
from filter.ekf.schedule import _Grid
from filter.ekf.state import ErrorStateEkf
from filter.frontend import ImuStream, InitialState
from filter.zupt import label_counts, stance_mask
from lio.data.sequence import Sequence
from lio.geometry import skew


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
