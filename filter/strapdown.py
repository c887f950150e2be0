"""Strapdown propagation of the nominal state and the error-state transition, by preintegration.

Nominal state: ``R_wb`` (body -> world), ``v_w``, ``p_w``, gyro bias ``b_g``, accelerometer bias
``b_a``; gravity ``g_w = [0, 0, -g]``. The IMU samples are instantaneous rate / specific force on a
uniform grid of step ``dt``.

Discretisation (one step ``k -> k+1``, ``w = gyro - b_g``, ``a = acc - b_a``)
-----------------------------------------------------------------------------
* Rotation: ``R_{k+1} = R_k Exp(phi_k)`` with the rotation vector

      phi_k = int_k^{k+1} w dt + dt^2 / 12 * w_k x w_{k+1}

  The integral is the exact integral of the cubic through the four samples ``k-1 .. k+2``,
  ``dt (-w_{k-1} + 13 w_k + 13 w_{k+1} - w_{k+2}) / 24`` (trapezoid ``dt (w_k + w_{k+1}) / 2`` at the
  ends of the data and next to gaps); the second term is the classic two-sample coning correction.
  Both matter for a swinging device (a phone in a pocket turns at 2-4 rad/s): the trapezoid's
  per-step error ``-dt^3 w'' / 12`` is rectified by the periodic swing (it does not telescope in
  the world frame), hence the cubic, and without the coning term the attitude drifts as well.
  The scheme needs one sample of look-ahead, which an offline filter has.
* Velocity / position: trapezoid in the rotated specific force ``A_k = R_k a_k`` (second order)::

      v_{k+1} = v_k + g dt + dt (A_k + A_{k+1}) / 2
      p_{k+1} = p_k + v_k dt + g dt^2 / 2 + dt^2 (2 A_k + A_{k+1}) / 6

Error state and noise
---------------------
Error state ``[dtheta, dv, dp, db_g, db_a]`` (15), rotation error global / left:
``R = Exp(dtheta) R_hat``; the rest additive. Noise is continuous-time white noise of the
:class:`~filter.noise.ImuNoise` densities, discretised per step as ``sigma^2 dt`` on the integrated
increments (rotation: isotropic ``sigma_g^2 dt I``, the exact ``R_{k+1} Jr(phi_k)`` input matrix has
``G G^T = I + O(|phi|^2)``; velocity ``sigma_a^2 dt I``, position ``dt / 2`` of the same velocity
increment, as TLIO's ``G``) and ``eta^2 dt`` on the biases (random walk).

Preintegration (Forster et al., on-manifold preintegration)
-----------------------------------------------------------
Between two clone times (``s`` samples, 50 ms at 20 Hz) the IMU is preintegrated *once*, batched over
many intervals at a bias linearisation point ``b_bar``: the deltas ``dR, dv, dp`` (in the frame of the
interval start, gravity excluded), the 15x15 error transition ``Phi`` of the relative problem and the
noise covariance ``Sigma`` it accumulates, both expressed with a left rotation error in the start
frame. The bias Jacobians are blocks of ``Phi`` (``dR`` right-Jacobian ``J_R = dR^T Phi[θ, b_g]``,
``J_v = Phi[v, b]``, ``J_p = Phi[p, b]``), so the nominal state at the interval end for the current bias
``b`` is first-order corrected::

    R_j = R_i dR Exp(J_R (b_g - b_bar_g))
    v_j = v_i + g T + R_i (dv + J_vg db_g + J_va db_a)
    p_j = p_i + v_i T + g T^2 / 2 + R_i (dp + J_pg db_g + J_pa db_a)

and the global (additive) error transition and noise over the interval are ``F = T Phi T^T``,
``Q = T Sigma T^T`` with ``T = diag(R_i, R_i, R_i, I, I)`` (:func:`interval_transition`) — one covariance
step per interval instead of ``s``. Because ``Phi`` is the product of the per-step Jacobians of the
*same* discrete map, this equals per-sample propagation up to the bias linearisation (second order
in ``b - b_bar``) and the in-interval effect of the bias random walk (1e-8 relative); see
``tests/test_ekf.py``. With scale-factor corrections ``k`` (``preintegrate(..., scale=k)``) the
calibration states are ``c = (b_g, b_a, k_g, k_a)``, ``Phi`` is 21x21 and the same first-order
correction runs in ``c - c_bar`` (docs/architecture.md, section Scale-factor states). The EKF uses
the same quantities in right-invariant coordinates (:class:`InvariantStep`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from filter.noise import ImuNoise
from lio import GRAVITY_M_S2
from lio.geometry import gravity_w, right_jacobian, skew, so3_exp

__all__ = [
    "gyro_step_integrals",
    "step_rotvecs",
    "corrected_rotvecs",
    "scale_multipliers",
    "cumulative_rotations",
    "propagate_nominal",
    "propagate_per_sample",
    "Preintegrated",
    "preintegrate",
    "interval_transition",
    "small_exp",
    "InvariantStep",
    "additive_to_invariant",
]

_I3 = np.eye(3)


def gyro_step_integrals(gyro: np.ndarray, dt: float, cubic_ok: np.ndarray | None = None) -> np.ndarray:
    """``int w dt`` over each of the ``N-1`` steps of raw samples ``gyro`` (N, 3).

    Cubic (4-point) where samples ``k-1 .. k+2`` exist and ``cubic_ok[k]`` (default all True), else
    trapezoidal. A constant bias passes through exactly: ``int (w - b) = int w - b dt``.
    """
    gyro = np.asarray(gyro, dtype=float)
    out = 0.5 * dt * (gyro[:-1] + gyro[1:])
    if gyro.shape[0] >= 4:
        cub = dt * (-gyro[:-3] + 13.0 * gyro[1:-2] + 13.0 * gyro[2:-1] - gyro[3:]) / 24.0
        if cubic_ok is None:
            out[1:-1] = cub
        else:
            ok = np.asarray(cubic_ok, dtype=bool)[1:-1]
            out[1:-1][ok] = cub[ok]
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (L, 3) arrays (``np.cross`` has a large per-call overhead)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def step_rotvecs(
    omega_int: np.ndarray, gyro: np.ndarray, dt: float, b_g: np.ndarray, jacobian: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """Rotation vectors ``phi_k`` (L, 3) of the L steps and ``D_k = -d phi_k / d b_g`` (L, 3, 3)
    (``None`` unless ``jacobian``).

    ``omega_int`` (L, 3) are :func:`gyro_step_integrals` of the raw samples, ``gyro`` (L+1, 3) the raw
    samples at the step ends, ``b_g`` (3,) or (L, 3) the bias to remove.
    """
    b = np.asarray(b_g, dtype=float)
    w0 = gyro[:-1] - b
    w1 = gyro[1:] - b
    phi = omega_int - b * dt + (dt * dt / 12.0) * _cross(w0, w1)
    D = dt * _I3 - (dt * dt / 12.0) * skew(w1 - w0) if jacobian else None
    return phi, D


def scale_multipliers(scale: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(1 + k_g, 1 + k_a)`` of scale-factor corrections ``scale = (k_g, k_a)`` (6,); ones without."""
    if scale is None:
        return np.ones(3), np.ones(3)
    k = np.asarray(scale, dtype=float)
    return 1.0 + k[0:3], 1.0 + k[3:6]


def corrected_rotvecs(
    omega_int: np.ndarray, gyro: np.ndarray, dt: float, b_g: np.ndarray, s_g: np.ndarray, jacobian: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`step_rotvecs` of the corrected gyro ``w = s_g (gyro - b_g)`` (``s_g = 1 + k_g``); ``D`` is then
    the derivative w.r.t. ``s_g b_g``."""
    return step_rotvecs(omega_int * s_g, gyro * s_g, dt, b_g * s_g, jacobian)


def gyro_attitudes(omega_int: np.ndarray, gyro: np.ndarray, dt: float, R_a: np.ndarray, b_g: np.ndarray) -> np.ndarray:
    """``R_wb`` (L+1, 3, 3) over L steps from ``R_a``: ``R_{k+1} = R_k Exp(phi_k)``, :func:`step_rotvecs`
    (cubic rule + coning) of ``omega_int`` (L, 3) and the raw samples ``gyro`` (L+1, 3), bias (3,) or (L, 3)."""
    phi, _ = step_rotvecs(omega_int, gyro, dt, b_g, jacobian=False)
    return np.asarray(R_a) @ cumulative_rotations(so3_exp(phi))


def cumulative_rotations(dR: np.ndarray) -> np.ndarray:
    """Prefix products ``[I, dR_0, dR_0 dR_1, ...]`` (L+1, 3, 3) of (L, 3, 3) rotations, vectorised.

    Two-level scan: prefix products inside blocks of ``b ~ sqrt(L)`` rotations (``b`` batched
    matmuls over all blocks), then across the block totals (a log-depth Hillis-Steele scan), then
    one batched product; no per-sample Python loop.
    """
    L = dR.shape[0]
    out = np.empty((L + 1, 3, 3))
    out[0] = _I3
    if L == 0:
        return out
    b = max(1, int(math.ceil(math.sqrt(L))))
    nb = -(-L // b)
    pad = nb * b - L
    X = dR if pad == 0 else np.concatenate([dR, np.broadcast_to(_I3, (pad, 3, 3))])
    X = X.reshape(nb, b, 3, 3)
    inner = np.empty((nb, b, 3, 3))
    inner[:, 0] = X[:, 0]
    for q in range(1, b):
        inner[:, q] = inner[:, q - 1] @ X[:, q]
    tot = np.empty((nb + 1, 3, 3))  # exclusive prefix of the block totals
    tot[0] = _I3
    tot[1:] = inner[:, -1]
    s = 1
    while s <= nb:
        tot[s:] = np.matmul(tot[:-s], tot[s:])
        s *= 2
    out[1:] = (tot[:-1, None] @ inner).reshape(nb * b, 3, 3)[:L]
    return out


def small_exp(phi: np.ndarray) -> np.ndarray:
    """``Exp(phi)`` of one small rotation vector (3,): the Rodrigues series
    ``I + (1 - a^2/6) K + (1/2 - a^2/24) K^2`` below 1e-2 rad (error < ``a^5 / 120`` = 1e-12), else
    the exact Rodrigues formula. Used for the tiny bias corrections in the hot loop."""
    phi = np.asarray(phi, dtype=float)
    return _exp(phi, float(phi @ phi) < _SERIES_A2)


def small_exps(phi: np.ndarray) -> np.ndarray:
    """``Exp`` of a batch of rotation vectors (B, 3) -> (B, 3, 3): :func:`small_exp`'s series for all
    when every angle is below 1e-2 rad (the filter's error injection), else the exact formula for all."""
    return _small_exps(np.ascontiguousarray(phi, dtype=float).reshape(-1, 3))


_SERIES_A2 = 1e-4  # (1e-2 rad)^2: below it the series is exact to 1e-12


@njit(cache=True)
def _mm3(A, B):
    """``A B`` of 3x3 matrices (explicit loops: no BLAS call for 27 products)."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@njit(cache=True)
def _mv3(A, x):
    """``A x`` of a 3x3 matrix and a 3-vector."""
    return np.array(
        [
            A[0, 0] * x[0] + A[0, 1] * x[1] + A[0, 2] * x[2],
            A[1, 0] * x[0] + A[1, 1] * x[1] + A[1, 2] * x[2],
            A[2, 0] * x[0] + A[2, 1] * x[1] + A[2, 2] * x[2],
        ]
    )


@njit(cache=True)
def _skew3(v):
    """``[v]x`` of one 3-vector."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@njit(cache=True)
def _exp(phi, series):
    """``Exp(phi) = I + c1 K + c2 K^2``, ``K = [phi]x``, ``a = |phi|``: ``c1 = sin a / a``,
    ``c2 = (1 - cos a) / a^2``, or their series ``1 - a^2/6``, ``1/2 - a^2/24`` when ``series``
    (``K^2 = phi phi^T - a^2 I``)."""
    x, y, z = phi[0], phi[1], phi[2]
    a2 = x * x + y * y + z * z
    if series:
        c1, c2 = 1.0 - a2 / 6.0, 0.5 - a2 / 24.0
    elif a2 > 0.0:
        a = math.sqrt(a2)
        c1, c2 = math.sin(a) / a, (1.0 - math.cos(a)) / a2
    else:
        c1, c2 = 1.0, 0.5
    E = np.empty((3, 3))
    E[0, 0] = 1.0 - c2 * (y * y + z * z)
    E[1, 1] = 1.0 - c2 * (x * x + z * z)
    E[2, 2] = 1.0 - c2 * (x * x + y * y)
    E[0, 1], E[1, 0] = c2 * x * y - c1 * z, c2 * x * y + c1 * z
    E[0, 2], E[2, 0] = c2 * x * z + c1 * y, c2 * x * z - c1 * y
    E[1, 2], E[2, 1] = c2 * y * z - c1 * x, c2 * y * z + c1 * x
    return E


@njit(cache=True)
def _small_exps(phi):
    """Kernel of :func:`small_exps`: the series for all rows when every ``|phi_b|^2 < 1e-4``."""
    B = phi.shape[0]
    a2max = 0.0
    for b in range(B):
        a2max = max(a2max, phi[b, 0] ** 2 + phi[b, 1] ** 2 + phi[b, 2] ** 2)
    out = np.empty((B, 3, 3))
    for b in range(B):
        out[b] = _exp(phi[b], a2max < _SERIES_A2)
    return out


def propagate_nominal(
    R0: np.ndarray,
    v0: np.ndarray,
    p0: np.ndarray,
    gyro: np.ndarray,
    acc: np.ndarray,
    dt: float,
    b_g: np.ndarray | None = None,
    b_a: np.ndarray | None = None,
    g_m_s2: float = GRAVITY_M_S2,
    omega_int: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nominal strapdown over all samples (vectorised): returns ``R`` (N, 3, 3), ``v`` (N, 3), ``p`` (N, 3)
    at the sample times, starting from ``(R0, v0, p0)`` at sample 0. ``omega_int`` defaults to
    :func:`gyro_step_integrals` of ``gyro``. Biases are (3,) or per step (N-1, 3)."""
    gyro = np.asarray(gyro, dtype=float)
    acc = np.asarray(acc, dtype=float)
    if omega_int is None:
        omega_int = gyro_step_integrals(gyro, dt)
    phi, _ = step_rotvecs(omega_int, gyro, dt, np.zeros(3) if b_g is None else b_g)
    R = np.asarray(R0, dtype=float) @ cumulative_rotations(so3_exp(phi))
    b_a = np.zeros(3) if b_a is None else np.asarray(b_a, dtype=float)
    b_a_s = np.concatenate([b_a, b_a[-1:]]) if b_a.ndim == 2 else b_a
    A = np.einsum("nij,nj->ni", R, acc - b_a_s)
    g = gravity_w(g_m_s2)
    dv = 0.5 * dt * (A[:-1] + A[1:]) + g * dt
    v = np.empty_like(A)
    v[0] = v0
    v[1:] = np.asarray(v0, dtype=float) + np.cumsum(dv, axis=0)
    dp = v[:-1] * dt + (dt * dt / 6.0) * (2.0 * A[:-1] + A[1:]) + 0.5 * g * dt * dt
    p = np.empty_like(A)
    p[0] = p0
    p[1:] = np.asarray(p0, dtype=float) + np.cumsum(dp, axis=0)
    return R, v, p


def _nav_blocks(Rk, Rk1, ak, ak1, Jr, D, dt):
    """Per-step error transition of the navigation error ``x = [dtheta, dv, dp]``:
    ``x+ = A_xx x + A_xb [db_g, db_a]``, returns ``A_xx`` (..., 9, 9), ``A_xb`` (..., 9, 6).

    ``Rk -> Rk1`` are the rotations at the step ends (world-from-body, or relative to an interval
    start), ``ak, ak1`` the bias-corrected specific forces, ``Jr = Jr(phi_k)``, ``D = -d phi / d b_g``.
    """
    shape = Rk.shape[:-2]
    Ak = np.einsum("...ij,...j->...i", Rk, ak)
    Ak1 = np.einsum("...ij,...j->...i", Rk1, ak1)
    Axx = np.zeros(shape + (9, 9))
    Axx[..., range(9), range(9)] = 1.0
    Axx[..., 3:6, 0:3] = -skew(0.5 * dt * (Ak + Ak1))
    Axx[..., 6:9, 0:3] = -skew((dt * dt / 6.0) * (2.0 * Ak + Ak1))
    Axx[..., 6:9, 3:6] = dt * _I3
    RJD = Rk1 @ (Jr @ D)
    RaxJD = skew(Ak1) @ RJD  # = R_{k+1} [a_{k+1}]x Jr D
    Axb = np.empty(shape + (9, 6))
    Axb[..., 0:3, 0:3] = -RJD
    Axb[..., 0:3, 3:6] = 0.0
    Axb[..., 3:6, 0:3] = 0.5 * dt * RaxJD
    Axb[..., 3:6, 3:6] = -0.5 * dt * (Rk + Rk1)
    Axb[..., 6:9, 0:3] = (dt * dt / 6.0) * RaxJD
    Axb[..., 6:9, 3:6] = -(dt * dt / 6.0) * (2.0 * Rk + Rk1)
    return Axx, Axb


def _nav_noise(Rk1, Jr, dt, noise: ImuNoise):
    """Per-step discrete noise covariance of ``[dtheta, dv, dp]`` (..., 9, 9): ``sigma_g^2 dt I`` on the
    rotation (the exact input matrix ``R_{k+1} Jr(phi_k)`` has ``G G^T = I + O(|phi_k|^2)``, 1e-4 here),
    ``sigma_a^2 dt`` on velocity and ``dt / 2`` of it on position."""
    shape = Rk1.shape[:-2]
    Q = np.zeros(shape + (9, 9))
    sa2 = noise.acc_noise_density_m_s2_sqrthz**2 * dt
    d = np.arange(3)
    Q[..., d, d] = noise.gyro_noise_density_rad_s_sqrthz**2 * dt
    Q[..., 3 + d, 3 + d] = sa2
    Q[..., 3 + d, 6 + d] = 0.5 * dt * sa2
    Q[..., 6 + d, 3 + d] = 0.5 * dt * sa2
    Q[..., 6 + d, 6 + d] = 0.25 * dt * dt * sa2
    return Q


def _bias_noise_diag(noise: ImuNoise, T: float) -> np.ndarray:
    return np.repeat([noise.gyro_bias_rw_rad_s2_sqrthz**2 * T, noise.acc_bias_rw_m_s3_sqrthz**2 * T], 3)


def _step_transition(Rk, Rk1, ak, ak1, Jr, D, dt, noise: ImuNoise):
    """Full per-step 15x15 ``F`` and ``Q`` (one sample; used by the per-sample reference)."""
    Axx, Axb = _nav_blocks(Rk, Rk1, ak, ak1, Jr, D, dt)
    F = np.eye(15)
    F[0:9, 0:9] = Axx
    F[0:9, 9:15] = Axb
    Q = np.zeros((15, 15))
    Q[0:9, 0:9] = _nav_noise(Rk1, Jr, dt, noise)
    Q[range(9, 15), range(9, 15)] = _bias_noise_diag(noise, dt)
    return F, Q


def propagate_per_sample(
    R0,
    v0,
    p0,
    b_g,
    b_a,
    P0,
    gyro,
    acc,
    dt,
    noise: ImuNoise,
    g_m_s2: float = GRAVITY_M_S2,
    omega_int: np.ndarray | None = None,
    gyro_var_extra_rad2: np.ndarray | None = None,
):
    """Reference propagation of the nominal state and the 15x15 covariance, one ``F P F^T + Q`` step
    per sample (a Python loop; for tests). Returns ``(R, v, p, P)`` at the last sample."""
    gyro = np.asarray(gyro, dtype=float)
    acc = np.asarray(acc, dtype=float)
    if omega_int is None:
        omega_int = gyro_step_integrals(gyro, dt)
    phi, D = step_rotvecs(omega_int, gyro, dt, b_g)
    assert D is not None  # jacobian=True
    dR = so3_exp(phi)
    Jr = right_jacobian(phi)
    g = gravity_w(g_m_s2)
    R, v, p = np.array(R0, float), np.array(v0, float), np.array(p0, float)
    P = np.array(P0, float)
    for k in range(phi.shape[0]):
        a0, a1 = acc[k] - b_a, acc[k + 1] - b_a
        R1 = R @ dR[k]
        F, Q = _step_transition(R, R1, a0, a1, Jr[k], D[k], dt, noise)
        if gyro_var_extra_rad2 is not None:
            Q[0:3, 0:3] += gyro_var_extra_rad2[k] * np.eye(3)
        A0, A1 = R @ a0, R1 @ a1
        p = p + v * dt + (dt * dt / 6.0) * (2.0 * A0 + A1) + 0.5 * g * dt * dt
        v = v + 0.5 * dt * (A0 + A1) + g * dt
        R = R1
        P = F @ P @ F.T + Q
    return R, v, p, P


@dataclass
class Preintegrated:
    """IMU preintegrated over ``M`` consecutive intervals of ``s`` steps at bias ``(b_g_lin, b_a_lin)``.

    Everything is relative to the frame of each interval's start (gravity excluded): ``dR`` (M, 3, 3),
    ``dv`` / ``dp`` (M, 3), ``Phi`` / ``Sigma`` (M, n, n) (see the module docstring; n = 15, or 21 with
    scale factors), ``J_R`` (M, 3, n - 9) the right Jacobian of ``dR`` w.r.t. the calibration states
    ``c = (b_g, b_a[, k_g, k_a])``, ``T_s`` (M,) the interval duration; ``dR_samples`` (M, s+1, 3, 3)
    the rotation of every sample relative to its interval start.
    """

    dR: np.ndarray
    dv: np.ndarray
    dp: np.ndarray
    Phi: np.ndarray
    Sigma: np.ndarray
    J_R: np.ndarray
    J_vp: np.ndarray  # (M, 6, n - 9): rows (dv, dp), cols c
    dvp: np.ndarray  # (M, 2, 3): dv and dp stacked
    T_s: np.ndarray
    b_g_lin: np.ndarray
    b_a_lin: np.ndarray
    dR_samples: np.ndarray
    scale_lin: np.ndarray | None = None  # (6,) (k_g, k_a) with scale factors
    c_lin: np.ndarray = field(init=False)  # the calibration linearisation point (b_g, b_a[, k_g, k_a])

    def __post_init__(self) -> None:
        parts = [self.b_g_lin, self.b_a_lin] + ([] if self.scale_lin is None else [self.scale_lin])
        self.c_lin = np.concatenate(parts)

    def __len__(self) -> int:
        return int(self.dR.shape[0])


def preintegrate(
    gyro: np.ndarray,
    acc: np.ndarray,
    omega_int: np.ndarray,
    dt: float,
    steps: int,
    b_g: np.ndarray,
    b_a: np.ndarray,
    noise: ImuNoise,
    gyro_var_extra_rad2: np.ndarray | None = None,
    scale: np.ndarray | None = None,
) -> Preintegrated:
    """Preintegrate ``M = L / steps`` consecutive intervals, batched.

    ``gyro``, ``acc`` (L+1, 3): raw samples, interval ``m`` spanning samples ``m*steps .. (m+1)*steps``;
    ``omega_int`` (L, 3): :func:`gyro_step_integrals` of the raw gyro for these L steps.
    The only loop is the prefix product of the ``steps`` sub-step rotations (batched over intervals).
    Everything else is in closed form: ``Phi``'s navigation block is
    ``[[I, 0, 0], [-[dv]x, I, 0], [-[dp]x, T I, I]]`` (a left rotation error at the start rotates
    every later increment); its bias columns (the Jacobians) are ``sum_q Phi_q A_q`` over the
    per-step bias inputs ``A_q``, with ``Phi_q`` the transition from sub-step ``q`` to the end, which
    has the same form; the navigation noise ``sum_q Phi_q Q_q Phi_q^T`` reduces to sums of the
    remaining increments because ``Q_q`` is isotropic (see :func:`_nav_noise`). The bias random walk
    is added over the whole interval (its effect on the navigation states inside 50 ms is ~1e-6
    relative). Identical, to rounding, to the product of the per-step transitions.
    ``gyro_var_extra_rad2`` (L,): an attitude variance added to step ``q``'s ``sigma_g^2 dt`` (a
    saturated gyro: :func:`filter.frontend.gyro_saturation_variance`).
    ``scale`` (6,): scale-factor corrections ``k = (k_g, k_a)``, the IMU read as
    ``w = (1 + k_g) (gyro - b_g)``, ``a = (1 + k_a) (acc - b_a)`` (per axis); ``Phi`` is then 21x21, its
    columns 15..20 the Jacobians w.r.t. ``k`` (:func:`_scale_inputs`). The calibration states
    ``c = (b_g, b_a[, k_g, k_a])`` are constant within an interval.
    """
    L = omega_int.shape[0]
    if L % steps or gyro.shape[0] != L + 1 or acc.shape[0] != L + 1:
        raise ValueError("preintegrate: need L+1 samples with L a multiple of steps")
    M = L // steps
    b_g = np.asarray(b_g, dtype=float).copy()
    b_a = np.asarray(b_a, dtype=float).copy()
    k = None if scale is None else np.asarray(scale, dtype=float).copy()
    s_g, s_a = scale_multipliers(k)
    phi, D = corrected_rotvecs(omega_int, gyro, dt, b_g, s_g)
    assert D is not None  # jacobian=True
    Rs = _sub_step_rotations(so3_exp(phi).reshape(M, steps, 3, 3))
    a_u = _interval_samples(acc - b_a, M, steps)  # (M, s+1, 3), before the scale correction
    Af = np.einsum("msij,msj->msi", Rs, a_u * s_a)  # rotated specific force at every sample of every interval
    dv_cum, dp_cum = _velocity_position_deltas(Af, dt)
    dv, dp = dv_cum[:, -1], dp_cum[:, -1]
    # Transition from the end of step q to the interval end (left errors, start frame):
    # [[I, 0, 0], [-[V_q]x, I, 0], [-[P_q]x, tau_q I, I]], V_q, P_q the remaining velocity / position
    # increments due to the specific force, tau_q the remaining time.
    tau = (steps - 1 - np.arange(steps)) * dt  # (s,)
    V = dv[:, None] - dv_cum[:, 1:]  # (M, s, 3)
    Pq = dp[:, None] - dp_cum[:, 1:] - dv_cum[:, 1:] * tau[:, None]
    Jr = right_jacobian(phi).reshape(M, steps, 3, 3)
    RJD = Rs[:, 1:] @ (Jr @ D.reshape(M, steps, 3, 3))  # (M, s, 3, 3)
    Jb = _input_jacobians(Rs, Af, RJD, Rs, V, Pq, tau, dt) * np.concatenate([s_g, s_a])  # d/d b = d/d b' diag(s)
    T = steps * dt
    n = 15 if k is None else 21
    Phi = np.zeros((M, n, n))
    Phi[:, range(n), range(n)] = 1.0
    Phi[:, 3:6, 0:3] = -skew(dv)
    Phi[:, 6:9, 0:3] = -skew(dp)
    Phi[:, 6:9, 3:6] = T * _I3
    Phi[:, 0:9, 9:15] = Jb
    if k is not None:
        D_k, Ra_k = _scale_inputs(omega_int, gyro, dt, b_g, s_g, Rs, a_u, M, steps)
        Phi[:, 0:9, 15:21] = _input_jacobians(Rs, Af, Rs[:, 1:] @ (Jr @ D_k), Ra_k, V, Pq, tau, dt)
    Sigma = np.zeros((M, n, n))
    sg2 = np.full((M, steps), noise.gyro_noise_density_rad_s_sqrthz**2 * dt)
    if gyro_var_extra_rad2 is not None:
        sg2 += np.asarray(gyro_var_extra_rad2, dtype=float).reshape(M, steps)
    Sigma[:, 0:9, 0:9] = _navigation_noise(V, Pq, tau, dt, steps, noise, sg2)
    Sigma[:, range(9, 15), range(9, 15)] = _bias_noise_diag(noise, T)
    dR = Rs[:, -1]
    return Preintegrated(
        dR=dR,
        dv=dv,
        dp=dp,
        Phi=Phi,
        Sigma=Sigma,
        J_R=np.swapaxes(dR, -1, -2) @ Phi[:, 0:3, 9:n],
        J_vp=Phi[:, 3:9, 9:n].copy(),
        dvp=np.stack((dv, dp), axis=1),
        T_s=np.full(M, T),
        b_g_lin=b_g,
        b_a_lin=b_a,
        dR_samples=Rs,
        scale_lin=k,
    )


def _interval_samples(x: np.ndarray, M: int, steps: int) -> np.ndarray:
    """(L+1, 3) samples -> (M, s+1, 3): each interval's samples, the boundary sample in both."""
    return np.concatenate([x[:-1].reshape(M, steps, 3), x[steps::steps, None]], axis=1)


def _scale_inputs(omega_int, gyro, dt, b_g, s_g, Rs, a_u, M: int, steps: int):
    """Per-step inputs of the scale corrections, in the places of the bias inputs of
    :func:`_input_jacobians`: ``D_k = -d phi_k / d k_g`` (M, s, 3, 3) and ``-R_q diag(a_u,q)`` (M, s+1, 3, 3).

    ``phi_k = (1 + k_g) u_k + dt^2/12 w_k x w_k+1`` with ``u_k = int (gyro - b_g)`` and
    ``w = (1 + k_g) (gyro - b_g)``, so ``d phi_k / d k_g = diag(u_k) + dt^2/12 ([w_k]x diag(g_k+1) -
    [w_k+1]x diag(g_k))`` with ``g = gyro - b_g``; ``d a / d k_a = diag(a_u)``, ``a_u = acc - b_a``."""
    g_u = gyro - b_g
    w0, w1 = g_u[:-1] * s_g, g_u[1:] * s_g
    u = omega_int - b_g * dt
    dphi = np.zeros((u.shape[0], 3, 3))
    dphi[:, range(3), range(3)] = u
    dphi += (dt * dt / 12.0) * (skew(w0) * g_u[1:, None, :] - skew(w1) * g_u[:-1, None, :])
    return -dphi.reshape(M, steps, 3, 3), -Rs * a_u[:, :, None, :]


def _sub_step_rotations(dR_step: np.ndarray) -> np.ndarray:
    """``Rs[:, q]`` (M, s+1, 3, 3): the rotation of sub-step ``q`` from its interval start,
    ``Rs[:, q+1] = Rs[:, q] dR_q`` (the one loop of the preintegration, batched over intervals)."""
    M, steps = dR_step.shape[:2]
    Rs = np.empty((M, steps + 1, 3, 3))
    Rs[:, 0] = _I3
    for q in range(steps):
        Rs[:, q + 1] = Rs[:, q] @ dR_step[:, q]
    return Rs


def _velocity_position_deltas(Af: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative ``dv``, ``dp`` (M, s+1, 3) inside each interval from the rotated specific force ``Af``
    (trapezoid in velocity, ``dt^2 (2 A_k + A_k+1) / 6`` in position; gravity excluded)."""
    M = Af.shape[0]
    inc = 0.5 * dt * (Af[:, :-1] + Af[:, 1:])
    dv_cum = np.concatenate([np.zeros((M, 1, 3)), np.cumsum(inc, axis=1)], axis=1)
    dp_inc = dv_cum[:, :-1] * dt + (dt * dt / 6.0) * (2.0 * Af[:, :-1] + Af[:, 1:])
    dp_cum = np.concatenate([np.zeros((M, 1, 3)), np.cumsum(dp_inc, axis=1)], axis=1)
    return dv_cum, dp_cum


def _input_jacobians(Rs, Af, RJD, Ra, V, Pq, tau, dt) -> np.ndarray:
    """``Jb = sum_q Phi_q A_xb,q`` (M, 9, 6): the navigation deltas' Jacobians w.r.t. a gyro and an
    accelerometer input entering as the biases do (``phi_k -= D_k db_g``, ``a_q -= db_a``): with
    ``A_xb``'s per-step rows ``-R Jr D`` (attitude, gyro only), ``dt/2 [A]x R Jr D`` and
    ``-dt (Ra_k + Ra_k+1) / 2`` (velocity; ``Ra = R`` for the biases), their position counterparts, and
    ``Phi_q`` the transition from sub-step ``q`` to the interval end."""
    M = Rs.shape[0]
    RaxJD = skew(Af[:, 1:]) @ RJD
    a_th = -RJD
    Jb = np.zeros((M, 9, 6))
    Jb[:, 0:3, 0:3] = a_th.sum(axis=1)
    Jb[:, 3:6, 0:3] = (0.5 * dt * RaxJD - skew(V) @ a_th).sum(axis=1)
    Rsum = Ra[:, :-1] + Ra[:, 1:]
    Jb[:, 3:6, 3:6] = -0.5 * dt * Rsum.sum(axis=1)
    Jb[:, 6:9, 0:3] = ((dt * dt / 6.0) * RaxJD + tau[:, None, None] * (0.5 * dt * RaxJD) - skew(Pq) @ a_th).sum(axis=1)
    Jb[:, 6:9, 3:6] = -((dt * dt / 6.0) * (2.0 * Ra[:, :-1] + Ra[:, 1:]) + tau[:, None, None] * (0.5 * dt) * Rsum).sum(
        axis=1
    )
    return Jb


def _navigation_noise(V, Pq, tau, dt: float, steps: int, noise: ImuNoise, sg2: np.ndarray) -> np.ndarray:
    """``sum_q Phi_q Q_q Phi_q^T`` (M, 9, 9) in closed form: ``Q_q`` is isotropic (:func:`_nav_noise`;
    attitude variance ``sg2[m, q]`` per step), so with ``[a]x [b]x^T = (a.b) I - b a^T`` it reduces to
    weighted sums over the remaining increments."""
    M = V.shape[0]
    sa2 = noise.acc_noise_density_m_s2_sqrthz**2 * dt
    I3 = _I3
    wV, wP = sg2[:, :, None] * V, sg2[:, :, None] * Pq
    VV = np.einsum("msi,msj->mij", wV, V)
    PP = np.einsum("msi,msj->mij", wP, Pq)
    PV = np.einsum("msi,msj->mij", wP, V)
    vv, pp, vp = np.einsum("msi,msi->m", wV, V), np.einsum("msi,msi->m", wP, Pq), np.einsum("msi,msi->m", wV, Pq)
    Sxx = np.zeros((M, 9, 9))
    Sxx[:, 0:3, 0:3] = sg2.sum(axis=1)[:, None, None] * I3
    Sxx[:, 3:6, 0:3] = -skew(wV.sum(axis=1))
    Sxx[:, 6:9, 0:3] = -skew(wP.sum(axis=1))
    Sxx[:, 0:3, 3:6] = np.swapaxes(Sxx[:, 3:6, 0:3], 1, 2)
    Sxx[:, 0:3, 6:9] = np.swapaxes(Sxx[:, 6:9, 0:3], 1, 2)
    Sxx[:, 3:6, 3:6] = vv[:, None, None] * I3 - VV + (sa2 * steps) * I3
    cvp = sa2 * float(np.sum(0.5 * dt + tau))
    Sxx[:, 3:6, 6:9] = vp[:, None, None] * I3 - PV + cvp * I3
    Sxx[:, 6:9, 3:6] = np.swapaxes(Sxx[:, 3:6, 6:9], 1, 2)
    cpp = sa2 * float(np.sum(0.25 * dt * dt + tau * dt + tau * tau))
    Sxx[:, 6:9, 6:9] = pp[:, None, None] * I3 - PP + cpp * I3
    return Sxx


def interval_transition(pre: Preintegrated, m: int, R_i: np.ndarray):
    """Global error transition ``F`` and noise ``Q`` (n x n) of interval ``m`` started at ``R_i``."""
    T = np.eye(pre.Phi.shape[-1])
    T[0:3, 0:3] = R_i
    T[3:6, 3:6] = R_i
    T[6:9, 6:9] = R_i
    return T @ pre.Phi[m] @ T.T, T @ pre.Sigma[m] @ T.T


class InvariantStep:
    """Buffers for :meth:`transition`, which gives ``F`` and ``Q`` (n x n, n = 15 or 21 with scale factors)
    of one preintegrated interval in the *right-invariant* error coordinates of the EKF.

    The EKF's error state is ``[dtheta, xi_v, xi_p, db_g, db_a]`` with ``R = Exp(dtheta) R_hat`` and
    ``xi_v = dv + [v_hat]x dtheta``, ``xi_p = dp + [p_hat]x dtheta`` (first order of
    ``X X_hat^-1`` on SE_2(3)). In these coordinates the navigation block of the transition does not
    depend on the state::

        F_nav = [[I, 0, 0], [T [g]x, I, 0], [T^2/2 [g]x, T I, I]]

    (a global yaw rotation or translation stays the same error vector whatever the estimate, so the
    linearised filter cannot gain spurious information along these unobservable directions); only
    the calibration columns do: ``F_c = T_j F_add_c`` with ``T_j`` the additive -> invariant map at the
    predicted ``(v_j, p_j)``. ``Q = (T_j T_R) Sigma (T_j T_R)^T``, ``T_R = diag(R_i, R_i, R_i, I, ...)``.
    """

    def __init__(self, T: float, g_w: np.ndarray, n: int = 15):
        F0 = np.eye(n)
        gx = skew(np.asarray(g_w, dtype=float))
        F0[3:6, 0:3] = T * gx
        F0[6:9, 0:3] = (0.5 * T * T) * gx
        F0[6:9, 3:6] = T * _I3
        self.F0 = F0
        self.gT = np.asarray(g_w, dtype=float) * T
        self.gT2 = 0.5 * T * self.gT

    def transition(self, pre: Preintegrated, m: int, R_i: np.ndarray, v_j: np.ndarray, p_j: np.ndarray):
        return _invariant_transition(self.F0, pre.Phi[m], pre.Sigma[m], R_i, v_j, p_j)

    def step(self, pre: Preintegrated, m: int, R, v, p, b_g, b_a, scale=None):
        """Nominal state at the end of interval ``m`` from ``(R, v, p)`` at its start, first-order
        corrected to the calibration ``(b_g, b_a[, scale])`` (module docstring), then :meth:`transition`:
        ``(R_j, v_j, p_j, F, Q)``."""
        c = np.concatenate([b_g, b_a] + ([] if scale is None else [scale]))
        return self.step_c(pre, m, R, v, p, c)

    def step_c(self, pre: Preintegrated, m: int, R, v, p, c: np.ndarray):
        """:meth:`step` with the calibration states stacked, ``c = (b_g, b_a[, k_g, k_a])``."""
        c_lin = pre.c_lin
        if c.shape != c_lin.shape:
            raise ValueError("InvariantStep: calibration states do not match the preintegration's")
        return _invariant_step(
            pre.dR,
            pre.J_R,
            pre.J_vp,
            pre.dvp,
            pre.Phi,
            pre.Sigma,
            pre.T_s,
            c_lin,
            m,
            R,
            v,
            p,
            c,
            self.F0,
            self.gT,
            self.gT2,
        )


@njit(cache=True)
def _invariant_transition(F0, Phi, Sigma, R_i, v_j, p_j):
    """Kernel of :meth:`InvariantStep.transition`: ``F = F0`` with the calibration columns
    ``T_j T_R Phi[:9, 9:]``, ``Q = M Sigma M^T`` with ``M = T_j T_R``::

        T_R = diag(R_i, R_i, R_i, I, ...),  T_j = I + ([v_j]x, [p_j]x in the xi_v, xi_p rows of dtheta)
    """
    n = F0.shape[0]
    Sv, Sp = _skew3(v_j), _skew3(p_j)
    Ab = np.empty((9, n - 9))  # T_R F_add calibration columns: R_i on each 3-row block
    for b in range(3):
        for i in range(3):
            for c in range(n - 9):
                Ab[3 * b + i, c] = (
                    R_i[i, 0] * Phi[3 * b, 9 + c]
                    + R_i[i, 1] * Phi[3 * b + 1, 9 + c]
                    + R_i[i, 2] * Phi[3 * b + 2, 9 + c]
                )
    Ab[3:6] += Sv @ Ab[0:3]
    Ab[6:9] += Sp @ Ab[0:3]
    F = F0.copy()
    F[0:9, 9:n] = Ab
    M = np.eye(n)
    M[0:3, 0:3] = R_i
    M[3:6, 3:6] = R_i
    M[6:9, 6:9] = R_i
    M[3:6, 0:3] = _mm3(Sv, R_i)
    M[6:9, 0:3] = _mm3(Sp, R_i)
    return F, M @ np.ascontiguousarray(Sigma) @ M.T


@njit(cache=True)
def _invariant_step(dR, J_R, J_vp, dvp, Phi, Sigma, T_s, c_lin, m, R, v, p, c, F0, gT, gT2):
    """Kernel of :meth:`InvariantStep.step` on interval ``m`` of the preintegrated arrays, ``dc = c - c_lin``::

    R_j = R dR Exp(J_R dc),  v_j = v + g T + R (dv + J_v dc),  p_j = p + v T + g T^2/2 + R (dp + J_p dc)
    """
    dc = c - c_lin
    phi, corr = np.zeros(3), np.zeros(6)
    for q in range(dc.shape[0]):  # J dc as loops: no BLAS call for a 9 x 12 product
        for i in range(3):
            phi[i] += J_R[m, i, q] * dc[q]
        for i in range(6):
            corr[i] += J_vp[m, i, q] * dc[q]
    Rj = _mm3(R, _mm3(dR[m], _exp(phi, phi @ phi < _SERIES_A2)))
    vj = v + gT + _mv3(R, dvp[m, 0] + corr[0:3])
    pj = p + v * T_s[m] + gT2 + _mv3(R, dvp[m, 1] + corr[3:6])
    F, Q = _invariant_transition(F0, Phi[m], Sigma[m], R, vj, pj)
    return Rj, vj, pj, F, Q


def additive_to_invariant(v: np.ndarray, p: np.ndarray, n: int = 15) -> np.ndarray:
    """n x n map ``T`` from additive errors ``[dtheta, dv, dp, c]`` to ``[dtheta, xi_v, xi_p, c]``."""
    T = np.eye(n)
    T[3:6, 0:3] = skew(v)
    T[6:9, 0:3] = skew(p)
    return T
