"""Numba kernels of the filter's algebra, each called by the :class:`~filter.ekf.state.ErrorStateEkf`
method whose equations it implements (docs/filters_ekf.md). Compiled once per machine and cached next
to the module (``@njit(cache=True)``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from filter.ekf.result import Outcome
from filter.strapdown import _mm3, _mv3, _small_exps

_ACCEPTED, _GATED, _BAD_COV = int(Outcome.ACCEPTED), int(Outcome.GATED), int(Outcome.BAD_COV)


@njit(cache=True)
def _propagate_cov(P, F, Q):
    """``P_ee <- F P_ee F^T + Q``, ``P_ec <- F P_ec``, ``P_ce = P_ec^T`` (``e``: the evolving states)."""
    e = F.shape[0]
    P_ec = F @ np.ascontiguousarray(P[:e, e:])
    P[:e, :e] = F @ np.ascontiguousarray(P[:e, :e]) @ F.T + Q
    P[:e, e:] = P_ec
    P[e:, :e] = P_ec.T


@njit(cache=True)
def _clone_cov(P, b):
    """Rows and columns ``b .. b+5`` <- those of ``(dtheta, xi_p)`` = states ``0..2, 6..8``."""
    for i in range(3):
        P[b + i, :] = P[i, :]
        P[b + 3 + i, :] = P[6 + i, :]
    for i in range(3):
        P[:, b + i] = P[:, i]
        P[:, b + 3 + i] = P[:, 6 + i]


@njit(cache=True)
def _innovation(P, H, cols, R):
    """``HP = H P[cols]`` (rows of the symmetric ``P``), ``U = HP^T``, ``S = sym(HP[:, cols] H^T + R)``."""
    m = H.shape[1]
    P_rows = np.empty((m, P.shape[1]))
    for c in range(m):
        P_rows[c] = P[cols[c]]
    HP = H @ P_rows
    S = HP[:, cols] @ H.T + R
    return HP.T.copy(), 0.5 * (S + S.T)


@njit(cache=True)
def _inverse(S):
    """``(ok, S^-1)``: cofactors for 3x3 (``ok`` iff ``det S > 0``), else LAPACK (``ok`` unless singular)."""
    if S.shape[0] == 3:
        return _inv_sym3(S)
    try:
        return True, np.ascontiguousarray(np.linalg.inv(S))
    except Exception:  # noqa: BLE001 (numba catches no narrower class; np.linalg.inv raises LinAlgError)
        return False, S


@njit(cache=True)
def _update(P, r, H, cols, R, gate_chi2):
    """Kernel of :meth:`~filter.ekf.state.ErrorStateEkf.update` up to the injection:
    ``(outcome, nis, S, K, dx = K r)``; ``P`` is updated in place when accepted."""
    U, S = _innovation(P, H, cols, R)
    ok, Sinv = _inverse(S)
    no_gain = np.empty((0, 0))
    if not ok:
        return _BAD_COV, math.nan, S, no_gain, r
    nis = r @ (Sinv @ r)
    if not (nis >= 0.0 and math.isfinite(nis)):
        return _BAD_COV, math.nan, S, no_gain, r
    if nis > gate_chi2:
        return _GATED, nis, S, no_gain, r
    K = U @ Sinv
    _joseph_update(P, K, U, S)
    return _ACCEPTED, nis, S, K, K @ r


@njit(cache=True)
def _joseph_update(P, K, U, S):
    """``P <- P - K U^T - U K^T + K S K^T = P - (A K^T + K A^T)``, ``A = U - K S / 2`` (``S`` symmetric),
    entry by entry (keeps ``P`` exactly symmetric)."""
    A = U - 0.5 * (K @ S)
    At, Kt = A.T.copy(), K.T.copy()
    n, k = K.shape
    for i in range(n):
        P_i = P[i]
        for c in range(k):
            a_ic, k_ic, K_c, A_c = A[i, c], K[i, c], Kt[c], At[c]
            for j in range(n):
                P_i[j] -= a_ic * K_c[j] + k_ic * A_c[j]


@njit(cache=True)
def _inject(dx, R, v, p, cal, clone_R, clone_p, ne):
    """Kernel of :meth:`~filter.ekf.state.ErrorStateEkf.inject`: new ``(R, v, p, c)``; the clones (from
    column ``ne``) in place (``Exp(dtheta_c)`` of every slot in one call of the batched exponential)."""
    n_slots = clone_R.shape[0]
    nc = 9 + cal.shape[0]
    theta = np.empty((n_slots + 1, 3))
    theta[0] = dx[0:3]
    for c in range(n_slots):
        theta[c + 1] = dx[ne + 6 * c : ne + 3 + 6 * c]
    E = _small_exps(theta)
    for c in range(n_slots):
        b = ne + 3 + 6 * c
        Rc, pc = clone_R[c].copy(), clone_p[c].copy()
        for i in range(3):
            for j in range(3):
                clone_R[c, i, j] = E[c + 1, i, 0] * Rc[0, j] + E[c + 1, i, 1] * Rc[1, j] + E[c + 1, i, 2] * Rc[2, j]
            clone_p[c, i] = E[c + 1, i, 0] * pc[0] + E[c + 1, i, 1] * pc[1] + E[c + 1, i, 2] * pc[2] + dx[b + i]
    return _mm3(E[0], R), _mv3(E[0], v) + dx[3:6], _mv3(E[0], p) + dx[6:9], cal + dx[9:nc]


@njit(cache=True)
def _inv_sym3(S):
    """``(ok, S^-1)`` of a symmetric 3x3 matrix by cofactors; ``ok`` false unless ``det S > 0``."""
    a, b, c, e, f, i = S[0, 0], S[0, 1], S[0, 2], S[1, 1], S[1, 2], S[2, 2]
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
    det = a * A + b * B + c * C
    if not det > 0.0:
        return False, np.zeros((3, 3))
    E, F, I_ = a * i - c * c, b * c - a * f, a * e - b * b
    return True, np.array([[A, B, C], [B, E, F], [C, F, I_]]) / det


@njit(cache=True)
def _pd3(R):
    """Sylvester's criterion for a symmetric 3x3 matrix (scalar arithmetic)."""
    a, b, c, d, e, f = R[0, 0], R[0, 1], R[0, 2], R[1, 1], R[1, 2], R[2, 2]
    m2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    return a > 0.0 and m2 > 0.0 and det > 0.0
