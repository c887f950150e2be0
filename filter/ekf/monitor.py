"""Around the updates: TLIO's chi-square gate (:class:`Gate`) and the divergence checks that stop a run
(:class:`DivergenceMonitor`; docs/filters_ekf.md, sections Gating and Gaps and divergence)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from filter.ekf.config import EkfConfig
from filter.ekf.state import ErrorStateEkf

#: When no update passed the gate for this long [s], the gate opens (TLIO's recovery: a filter that lost
#: track must be able to take measurements again) ...
GATE_RECOVERY_AFTER_S = 0.5
#: ... for this long [s].
GATE_RECOVERY_DURATION_S = 1.0
#: An NIS above this (3 dof: 3 expected) ...
DIVERGE_NIS = 1000.0
#: ... for this many updates in a row (3 s at 20 Hz) stops the run as diverged: the filter no longer
#: explains its measurements.
DIVERGE_NIS_STREAK = 60
#: Period [s] of the full positive-semi-definiteness check (a Cholesky of the whole covariance; the cheap
#: checks run every interval).
PSD_CHECK_INTERVAL_S = 5.0


class Gate:
    """TLIO's chi-square gating: off for ``gate_start_delay_s``; when nothing passed for
    :data:`GATE_RECOVERY_AFTER_S` the gate opens for :data:`GATE_RECOVERY_DURATION_S` (so a filter that
    lost track can recover)."""

    def __init__(self, cfg: EkfConfig, t_start_s: float, t_first_update_s: float) -> None:
        self.enabled, self.chi2 = cfg.gating, cfg.gate_chi2
        self.after_s, self.duration_s = GATE_RECOVERY_AFTER_S, GATE_RECOVERY_DURATION_S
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
    ``|v| > max_speed_m_s``, a covariance that is not PSD (checked every :data:`PSD_CHECK_INTERVAL_S`), or
    an NIS above :data:`DIVERGE_NIS` for :data:`DIVERGE_NIS_STREAK` updates in a row."""

    def __init__(self, cfg: EkfConfig) -> None:
        self.vmax2 = cfg.max_speed_m_s**2
        self.max_speed = cfg.max_speed_m_s
        self.nis_max, self.streak_max = DIVERGE_NIS, DIVERGE_NIS_STREAK
        self.psd_every = max(1, int(round(PSD_CHECK_INTERVAL_S * cfg.update_rate_hz)))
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
