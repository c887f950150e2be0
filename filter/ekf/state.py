"""The filter itself: :class:`ErrorStateEkf`, one short method per step with its equations
(docs/architecture.md, section Error-state coordinates; derivations in docs/filters_ekf.md).

Error state ``[dtheta, xi_v, xi_p, db_g, db_a(, dk_g, dk_a)(, db_n)]`` plus ``(dtheta_c, xi_pc)`` per clone:
``R = Exp(dtheta) R_hat`` (global rotation error, world axes) and the right-invariant (SE_2(3)) velocity
and position errors ``xi_v = dv + [v_hat]x dtheta``, ``xi_p = dp + [p_hat]x dtheta``. States in the world
frame ``w`` (z up), biases in the body frame ``b``, the source's Gauss-Markov velocity error ``b_n`` in the
network frame; SI units (rad, m, s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from filter.ekf.kernels import _clone_cov, _inject, _innovation, _propagate_cov, _update
from filter.ekf.result import Outcome
from filter.frontend import InitialState
from filter.strapdown import InvariantStep, Preintegrated, additive_to_invariant


@dataclass
class UpdateOutcome:
    """Result of :meth:`ErrorStateEkf.update`: the outcome, the NIS ``r^T S^-1 r``, ``S`` and, when
    accepted, the gain ``K`` and the injected correction ``dx``."""

    outcome: Outcome
    nis: float = math.nan
    S: np.ndarray | None = None
    K: np.ndarray | None = None
    dx: np.ndarray | None = None


class ErrorStateEkf:
    """Error-state EKF over ``R_wb, v_w, p_w``, the calibration states ``c = (b_g, b_a[, k_g, k_a])`` and
    ``n_slots`` pose clones.

    ``ne`` = 15 evolving error states, 21 with the scale-factor corrections (``scale_sigma``: their prior
    sigmas, (6,)); then ``nb`` = 3 states of the source's Gauss-Markov velocity error ``b_n`` (network
    frame, columns ``ne .. ne + 2``) when ``bias_sigma`` (its stationary sigmas, (3,)) is given, else 0.
    ``P`` is ``(nx + 6 n_slots)`` square, ``nx = ne + nb``, in the invariant coordinates of the module
    docstring; slot ``c`` holds ``(dtheta_c, xi_pc)`` at columns ``nx + 6 c .. nx + 6 c + 5``. The slots
    are a ring: cloning into a slot overwrites, and so marginalises, its previous clone.
    """

    def __init__(
        self,
        x0: InitialState,
        n_slots: int,
        interval_s: float,
        g_w: np.ndarray,
        scale_sigma: np.ndarray | None = None,
        bias_sigma: np.ndarray | None = None,
        bias_tau_s: float = 10.0,
    ) -> None:
        self.R = np.array(x0.R_wb, float)
        self.v = np.array(x0.v_w_m_s, float)
        self.p = np.array(x0.p_w_m, float)
        self.ne = 15 if scale_sigma is None else 21
        self.c = np.zeros(self.ne - 9)
        self.c[0:3], self.c[3:6] = x0.b_g_rad_s, x0.b_a_m_s2
        self.nb = 0 if bias_sigma is None else 3
        self.nx = self.ne + self.nb
        self.b_n = np.zeros(self.nb)
        self.n = self.nx + 6 * n_slots
        self.P = np.zeros((self.n, self.n))
        T0 = additive_to_invariant(self.v, self.p)
        self.P[:15, :15] = T0 @ np.asarray(x0.P, float) @ T0.T  # the prior is given in additive errors
        if scale_sigma is not None:
            self.P[15:21, 15:21] = np.diag(np.asarray(scale_sigma, float) ** 2)
        self._bias_decay = self._bias_q = np.zeros(0)
        if bias_sigma is not None:
            var = np.asarray(bias_sigma, float) ** 2
            self.P[self.ne : self.nx, self.ne : self.nx] = np.diag(var)
            a = math.exp(-float(interval_s) / float(bias_tau_s))
            self._bias_decay, self._bias_q = np.full(3, a), var * (1.0 - a * a)
        self.clone_R = np.zeros((n_slots, 3, 3))
        self.clone_p = np.zeros((n_slots, 3))
        self.slot_cols = self.nx + 6 * np.arange(n_slots)[:, None] + np.arange(6)
        self.bias_cols = np.arange(self.ne, self.nx)
        self.interval_s = float(interval_s)
        self._step = InvariantStep(interval_s, g_w, self.ne)

    @property
    def b_g(self) -> np.ndarray:
        return self.c[0:3]

    @property
    def b_a(self) -> np.ndarray:
        return self.c[3:6]

    @property
    def scale(self) -> np.ndarray | None:
        """``(k_g, k_a)`` (6,), or ``None`` without scale-factor states."""
        return self.c[6:12] if self.ne == 21 else None

    def propagate(self, pre: Preintegrated, m: int) -> None:
        """Interval ``m`` of ``pre`` (calibration-corrected to first order, :class:`filter.strapdown.InvariantStep`)::

        R_j = R dR Exp(J_R dc),  v_j = v + g T + R (dv + J_v dc),  p_j = p + v T + g T^2/2 + R (dp + J_p dc)
        P_ee <- F P_ee F^T + Q,    P_ec <- F P_ec   (clone block unchanged)
        """
        self.R, self.v, self.p, F, Q = self._step.step_c(pre, m, self.R, self.v, self.p, self.c)
        _propagate_cov(self.P, F, Q)
        self._propagate_bias()

    def propagate_blind(self, F_add: np.ndarray, Q_add: np.ndarray) -> None:
        """One interval without IMU (a gap): ``p <- p + v T`` (R, v held). ``F_add`` (additive, from
        :func:`~filter.ekf.propagator._gap_model`) holds unchanged in the invariant coordinates, having no
        attitude coupling (``xi_p <- xi_p + T xi_v``); ``Q_add`` is mapped to them at the new state."""
        self.p = self.p + self.v * self.interval_s
        Tj = additive_to_invariant(self.v, self.p, self.ne)
        self._propagate_cov(F_add, Tj @ Q_add @ Tj.T)

    def _propagate_cov(self, F: np.ndarray, Q: np.ndarray) -> None:
        _propagate_cov(self.P, F, Q)
        self._propagate_bias()

    def _propagate_bias(self) -> None:
        """The Gauss-Markov error over one interval: ``b_n <- a b_n``, ``a = exp(-T / tau)``; its rows and
        columns of ``P`` times ``a``, its block ``+ sigma^2 (1 - a^2) I`` (stationary variance ``sigma^2``)."""
        if not self.nb:
            return
        b, a = self.bias_cols, self._bias_decay
        self.b_n = a * self.b_n
        self.P[b, :] *= a[:, None]
        self.P[:, b] *= a[None, :]
        self.P[b, b] += self._bias_q

    def clone(self, slot: int) -> None:
        """Stochastic cloning of the pose into ``slot``: ``x_c = (R, p)``, ``P_c* = P_x*`` for the
        ``(dtheta, xi_p)`` rows (overwriting the slot marginalises its previous clone)."""
        _clone_cov(self.P, self.nx + 6 * slot)
        self.clone_R[slot] = self.R
        self.clone_p[slot] = self.p

    def reset_velocity(self, sigma_v_m_s: float) -> None:
        """``v <- 0`` with a fresh uncorrelated prior (with ``v_hat = 0``, ``xi_v = dv``)."""
        self.v = np.zeros(3)
        self.P[3:6, :] = 0.0
        self.P[:, 3:6] = 0.0
        self.P[3:6, 3:6] = np.eye(3) * sigma_v_m_s**2

    def innovation(self, H: np.ndarray, cols: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``U = P H^T`` (n, k) and ``S = H P H^T + R`` (symmetrised) for ``H`` on the error columns ``cols``
        (``P`` symmetric: its rows are gathered, cheaper than columns)."""
        return _innovation(
            self.P, np.asarray(H, dtype=float), np.asarray(cols, dtype=np.int64), np.asarray(R, dtype=float)
        )

    def update(
        self, r: np.ndarray, H: np.ndarray, cols: np.ndarray, R: np.ndarray, gate_chi2: float | None = None
    ) -> UpdateOutcome:
        """Measurement update with residual ``r = z - h(x)`` (k,), ``H`` (k, len(cols)), ``R`` (k, k)::

            S = H P H^T + R,  nis = r^T S^-1 r,  gated when nis > gate_chi2
            K = P H^T S^-1,   P <- (I - KH) P (I - KH)^T + K R K^T = P - K U^T - U K^T + K S K^T
            x <- x [+] K r    (:meth:`inject`)

        The Joseph form is evaluated in its expanded O(n^2 k) form (exact algebra, ``KH`` has rank k).
        ``BAD_COV`` when ``S`` is not positive definite.
        """
        code, nis, S, K, dx = _update(
            self.P,
            np.asarray(r, dtype=float),
            np.asarray(H, dtype=float),
            np.asarray(cols, dtype=np.int64),
            np.asarray(R, dtype=float),
            math.inf if gate_chi2 is None else float(gate_chi2),
        )
        if code == Outcome.ACCEPTED:
            self.inject(dx)
            return UpdateOutcome(Outcome.ACCEPTED, nis, S, K, dx)
        if code == Outcome.GATED:
            return UpdateOutcome(Outcome.GATED, nis, S)
        return UpdateOutcome(Outcome.BAD_COV)

    def inject(self, dx: np.ndarray) -> None:
        """``X <- Exp(xi) X_hat`` on SE_2(3) to first order (reset Jacobian = I)::

        R <- Exp(dtheta) R,  v <- Exp(dtheta) v + xi_v,  p <- Exp(dtheta) p + xi_p,  c += dc,  b_n += db_n
        clones: R_c <- Exp(dtheta_c) R_c,  p_c <- Exp(dtheta_c) p_c + xi_pc
        """
        dx = np.asarray(dx, dtype=float)
        self.R, self.v, self.p, self.c = _inject(
            dx, self.R, self.v, self.p, self.c, self.clone_R, self.clone_p, self.nx
        )
        if self.nb:
            self.b_n = self.b_n + dx[self.ne : self.nx]

    def additive_covariance(self) -> np.ndarray:
        """The evolving state's ``ne x ne`` covariance in additive errors ``[dtheta, dv, dp, c]``."""
        Tinv = additive_to_invariant(-self.v, -self.p, self.ne)
        return Tinv @ self.P[: self.ne, : self.ne] @ Tinv.T
