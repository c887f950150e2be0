"""The velocity measurement: its model ``h(x)`` and Jacobian, its covariance, and the closed-loop
network windows built from the filter's state (docs/filters_ekf.md, sections Measurement model and
Closed-loop network windows); the checks of a source's output are :mod:`filter.sources`'."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from filter.strapdown import corrected_rotvecs, cumulative_rotations, scale_multipliers
from lio.geometry import rot_z, skew, so3_exp, yaw_rad


def measurement_model(R_i: np.ndarray, p_i: np.ndarray, p_j: np.ndarray, T: float, invariant: bool = False):
    """The mean velocity ``h = Rz(psi_i)^T (p_j - p_i) / T`` [m/s] in the network frame of clone ``i``
    (world positions ``p`` [m], ``R_i = R_wb`` of clone ``i``, ``T`` [s]) and its Jacobian.

    ``invariant=False``: ``H`` (3, 9) w.r.t. the additive errors ``[dtheta_i, dp_i, dp_j]`` (TLIO's);
    ``invariant=True``: ``H`` (3, 12) w.r.t. the filter's ``[dtheta_i, xi_p_i, dtheta_j, xi_p_j]``
    (:func:`invariant_jacobian`). Returns ``(h, H, cos_pitch)`` with ``cos_pitch = |cos theta_i| >= 0``
    (the yaw Jacobian has ``tan theta_i``).
    """
    return _measurement_model(
        np.asarray(R_i, dtype=float),
        np.asarray(p_i, dtype=float),
        np.asarray(p_j, dtype=float),
        float(T),
        bool(invariant),
    )


@njit(cache=True)
def _measurement_model(R_i, p_i, p_j, T, invariant):
    """Kernel of :func:`measurement_model` (scalar arithmetic). ``dh/dpsi = (h_1, -h_0, 0)`` and
    ``dpsi/ddtheta = (cos psi tan theta, sin psi tan theta, 1)``."""
    r00, r10, r20 = R_i[0, 0], R_i[1, 0], R_i[2, 0]
    c_p = math.hypot(r00, r10)
    psi = math.atan2(r10, r00)
    c, s = math.cos(psi), math.sin(psi)
    xi, yi, zi = p_i[0], p_i[1], p_i[2]
    xj, yj, zj = p_j[0], p_j[1], p_j[2]
    dx, dy, dz = xj - xi, yj - yi, zj - zi
    iT = 1.0 / T
    tan_t = -r20 / c_p if c_p > 0 else math.inf
    h0, h1 = (c * dx + s * dy) * iT, (c * dy - s * dx) * iT
    d0, d1 = h1, -h0  # dh / d psi (third row 0)
    q0, q1 = c * tan_t, s * tan_t  # d psi / d dtheta = [q0, q1, 1]
    ct, st_ = c * iT, s * iT
    h = np.array([h0, h1, dz * iT])
    if not invariant:
        H = np.array(
            [
                [d0 * q0, d0 * q1, d0, -ct, -st_, 0.0, ct, st_, 0.0],
                [d1 * q0, d1 * q1, d1, st_, -ct, 0.0, -st_, ct, 0.0],
                [0.0, 0.0, 0.0, 0.0, 0.0, -iT, 0.0, 0.0, iT],
            ]
        )
        return h, H, c_p
    # rows g_r of Rz^T / T: g0 = (ct, st, 0), g1 = (-st, ct, 0), g2 = (0, 0, iT); the additive dp_i
    # columns are -g_r, so the dtheta_i columns gain (g_r x p_i), the dtheta_j columns get -(g_r x p_j).
    H = np.array(
        [
            [
                d0 * q0 + st_ * zi,
                d0 * q1 - ct * zi,
                d0 + ct * yi - st_ * xi,
                -ct,
                -st_,
                0.0,
                -st_ * zj,
                ct * zj,
                -(ct * yj - st_ * xj),
                ct,
                st_,
                0.0,
            ],
            [
                d1 * q0 + ct * zi,
                d1 * q1 + st_ * zi,
                d1 - st_ * yi - ct * xi,
                st_,
                -ct,
                0.0,
                -ct * zj,
                -st_ * zj,
                st_ * yj + ct * xj,
                -st_,
                ct,
                0.0,
            ],
            [-iT * yi, iT * xi, 0.0, 0.0, 0.0, -iT, iT * yj, -iT * xj, 0.0, 0.0, 0.0, iT],
        ]
    )
    return h, H, c_p


def invariant_jacobian(H: np.ndarray, p_i: np.ndarray, p_j: np.ndarray) -> np.ndarray:
    """Map the additive Jacobian ``H`` (3, 9) on ``[dtheta_i, dp_i, dp_j]`` to the filter's invariant
    coordinates: (3, 12) on ``[dtheta_i, xi_p_i, dtheta_j, xi_p_j]``. With ``dp = xi_p - [p_hat]x dtheta``
    the ``dtheta`` columns gain ``-H_p [p_hat]x``; a global yaw rotation ``dtheta_i = dtheta_j = e_z,
    xi = 0`` is in the null space for any estimate."""
    Hi, Hj = H[:, 3:6], H[:, 6:9]
    out = np.empty((3, 12))
    out[:, 0:3] = H[:, 0:3] - Hi @ skew(p_i)
    out[:, 3:6] = Hi
    out[:, 6:9] = -(Hj @ skew(p_j))
    out[:, 9:12] = Hj
    return out


@njit(cache=True)
def _measurement_cov(cov, scale, min_sigma):
    """``R = scale * sym(cov)`` with each variance floored at ``min_sigma^2``."""
    R = (0.5 * scale) * (cov + cov.T)
    for i in range(3):
        R[i, i] = max(R[i, i], min_sigma * min_sigma)
    return R


def build_closed_loop_window(
    gyro: np.ndarray,
    acc: np.ndarray,
    omega_int: np.ndarray,
    dt: float,
    R_i: np.ndarray,
    b_g: np.ndarray,
    b_a: np.ndarray,
    subtract_bias: bool = True,
) -> np.ndarray:
    """Network-frame window (6, W) float32 from the filter state (TLIO section 2.8).

    ``gyro`` [rad/s], ``acc`` [m/s^2] (W, 3): the raw body-frame samples ``t_i .. t_j - dt``;
    ``omega_int`` (W-1, 3) their step integrals; ``R_i = R_wb`` of clone ``i``. Each sample becomes
    ``x_k <- Rz(psi_i)^T R_i Delta R_k (x_k - b)``, ``Delta R_k`` integrated from clone ``i`` with the gyro
    minus ``b_g`` (:func:`build_closed_loop_windows` with one window).
    """
    return build_closed_loop_windows(
        gyro,
        acc,
        omega_int,
        dt,
        np.zeros(1, dtype=np.int64),
        gyro.shape[0],
        np.asarray(R_i)[None],
        b_g,
        b_a,
        subtract_bias,
    )[0]


def build_closed_loop_windows(
    gyro: np.ndarray,
    acc: np.ndarray,
    omega_int: np.ndarray,
    dt: float,
    k_starts: np.ndarray,
    W: int,
    R_i: np.ndarray,
    b_g: np.ndarray,
    b_a: np.ndarray,
    subtract_bias: bool = True,
    scale: np.ndarray | None = None,
    input_frame: str = "network",
) -> np.ndarray:
    """:func:`build_closed_loop_window` for B windows at once, (B, 6, W) float32 (``input_frame="body"``:
    (B, 15, W), the corrected body-frame samples and ``R_nb(k) = Rz(psi_i)^T R_i C_a^T C_k`` row-major, as
    ``lio.data.windows.body_windows`` cuts them).

    Window ``b`` covers samples ``k_starts[b] .. k_starts[b] + W - 1`` of the whole-sequence arrays
    ``gyro``, ``acc`` (N, 3), ``omega_int`` (N-1, 3), and starts from its clone's ``R_i[b]``. The
    rotations are integrated once over the union span: ``C_k`` from the span start, and the
    rotation of sample ``k`` from window start ``a`` is ``C_a^T C_k``, so
    ``x_k <- Rz(psi_i)^T R_i C_a^T (C_k (x_k - b))``.
    With scale-factor states ``scale = (k_g, k_a)`` the rotations integrate ``(1 + k_g) (gyro - b_g)``
    and, with ``subtract_bias``, the samples are ``(1 + k) (x_k - b)``.
    """
    k_starts = np.asarray(k_starts, dtype=np.int64)
    a0, a1 = int(k_starts.min()), int(k_starts.max()) + W
    g, x_a = gyro[a0:a1], acc[a0:a1]
    s_g, s_a = scale_multipliers(scale)
    phi, _ = corrected_rotvecs(omega_int[a0 : a1 - 1], g, dt, b_g, s_g, jacobian=False)
    C = cumulative_rotations(so3_exp(phi))  # (L, 3, 3)
    X = np.stack([g, x_a], axis=2)  # (L, 3, 2)
    if subtract_bias:
        X = (X - np.stack([b_g, b_a], axis=1)) * np.stack([s_g, s_a], axis=1)
    Y = C @ X  # (L, 3, 2)
    off = k_starts - a0
    R_i = np.asarray(R_i, dtype=float).reshape(-1, 3, 3)
    R0 = rot_z(-yaw_rad(R_i)) @ R_i  # (B, 3, 3)
    M = R0 @ np.swapaxes(C[off], 1, 2)  # (B, 3, 3)
    if input_frame == "body":
        Xw = np.lib.stride_tricks.sliding_window_view(X, W, axis=0)[off]  # (B, 3, 2, W)
        Cw = np.lib.stride_tricks.sliding_window_view(C, W, axis=0)[off]  # (B, 3, 3, W)
        R_nb = np.einsum("bij,bjkw->bikw", M, Cw).reshape(-1, 9, W)
        return np.concatenate([Xw.transpose(0, 2, 1, 3).reshape(-1, 6, W), R_nb], axis=1).astype(np.float32)
    Yw = np.lib.stride_tricks.sliding_window_view(Y, W, axis=0)[off]  # (B, 3, 2, W)
    out = np.einsum("bij,bjcw->bciw", M, Yw).reshape(-1, 6, W)  # c: gyro then acc
    return out.astype(np.float32)
