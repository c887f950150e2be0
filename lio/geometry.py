"""SO(3) and frame helpers: the project's one geometry module.

Conventions (docs/architecture.md, section Frames and units): ``R_wb`` maps body vectors to the world frame (z up,
gravity ``[0, 0, -g]``); quaternions are scalar-last ``q_xyzw`` (scipy's order).
Yaw is the ZYX-Euler heading ``psi = atan2(R[1, 0], R[0, 0])``, so ``R = Rz(psi) Ry Rx``.
Rotations are delegated to :class:`scipy.spatial.transform.Rotation`; what lives here
is what scipy does not name: skew matrices, Jacobians, yaw removal, interpolation and the
least-squares alignment of two point sets (Umeyama's Sim(n) / SE(n), and yaw + translation).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from lio import GRAVITY_M_S2
from lio.errors import LioError

__all__ = [
    "Rotation",
    "skew",
    "so3_exp",
    "so3_log",
    "right_jacobian",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
    "normalize_quat_xyzw",
    "yaw_rad",
    "rot_z",
    "remove_yaw",
    "YAW_UNDEFINED_EPS",
    "yaw_gradient_body",
    "yaw_gradient_world",
    "interpolate_rotations",
    "interpolate_positions",
    "gravity_w",
    "umeyama_alignment",
    "posyaw_alignment",
]


def gravity_w(g_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """World gravity vector ``[0, 0, -g]`` in m/s^2."""
    return np.array([0.0, 0.0, -float(g_m_s2)])


_SKEW_GENERATORS = np.zeros((3, 9))
_SKEW_GENERATORS[[2, 1, 2, 0, 1, 0], [1, 2, 3, 5, 6, 7]] = [-1.0, 1.0, 1.0, -1.0, -1.0, 1.0]


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]x`` such that ``skew(a) @ b == cross(a, b)``; works on (..., 3).

    ``[v]x = sum_i v_i G_i`` as one product with the so(3) generators (exact: entries are 0 or
    +-v_i; a single call, which matters in the filter's per-interval loop)."""
    v = np.asarray(v, dtype=float)
    return (v @ _SKEW_GENERATORS).reshape(v.shape[:-1] + (3, 3))


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """``Exp: R^3 -> SO(3)``, rotation vector (..., 3) to matrix (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    return Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(phi.shape[:-1] + (3, 3))


def so3_log(R: np.ndarray) -> np.ndarray:
    """``Log: SO(3) -> R^3``, matrix (..., 3, 3) to rotation vector (..., 3)."""
    R = np.asarray(R, dtype=float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3): ``Exp(phi + d) ~= Exp(phi) Exp(Jr(phi) d)``.

    ``Jr = I - (1 - cos a)/a^2 [phi]x + (a - sin a)/a^3 [phi]x^2`` with ``a = |phi|``
    (series expansion below 1e-6 rad). Works on (..., 3).
    """
    phi = np.asarray(phi, dtype=float)
    a = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew(phi)
    small = a < 1e-6
    a_safe = np.where(small, 1.0, a)
    c1 = np.where(small, 0.5 - a**2 / 24.0, (1.0 - np.cos(a_safe)) / a_safe**2)
    c2 = np.where(small, 1.0 / 6.0 - a**2 / 120.0, (a_safe - np.sin(a_safe)) / a_safe**3)
    return np.eye(3) - c1 * K + c2 * (K @ K)


def quat_wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder scalar-first quaternions (..., 4) to the project's scalar-last order."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder scalar-last quaternions (..., 4) to scalar-first (evo, gtsam, Eigen)."""
    q = np.asarray(q_xyzw, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def normalize_quat_xyzw(
    q_xyzw: np.ndarray, *, where: str = "quaternion", tol: float = 0.1, path: str | None = None
) -> np.ndarray:
    """Normalise (N, 4) quaternions and make their sign continuous (q and -q agree).

    Raises :class:`LioError` if any norm deviates from 1 by more than ``tol`` (a column
    mix-up, not rounding) or is not finite.
    """
    q = np.asarray(q_xyzw, dtype=float).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1)
    if not np.all(np.isfinite(n)):
        raise LioError("quaternion is not finite", path=path, field=where)
    bad = np.abs(n - 1.0) > tol
    if np.any(bad):
        i = int(np.argmax(bad))
        raise LioError(f"quaternion norm {n[i]:.4g} at row {i} is far from 1", path=path, field=where)
    q = q / n[:, None]
    flips = np.sign(np.sum(q[1:] * q[:-1], axis=1))
    flips[flips == 0] = 1.0
    sign = np.concatenate([[1.0], np.cumprod(flips)])
    return q * sign[:, None]


def yaw_rad(R_wb: np.ndarray) -> np.ndarray:
    """ZYX heading ``psi = atan2(R[1,0], R[0,0])`` of (..., 3, 3) rotations."""
    R_wb = np.asarray(R_wb, dtype=float)
    return np.arctan2(R_wb[..., 1, 0], R_wb[..., 0, 0])


YAW_UNDEFINED_EPS = 1e-9
"""Below this ``R[1,0]^2 + R[0,0]^2`` the body x axis is vertical: yaw is undefined (gradient zero)."""


def yaw_gradient_body(R_wb: np.ndarray) -> np.ndarray | None:
    """``d psi / d theta`` for the body-frame perturbation ``R_wb Exp(theta)`` of one rotation, ``psi =
    atan2(R[1,0], R[0,0])``: ``[0, a R[0,2] - b R[1,2], b R[1,1] - a R[0,1]] / (a^2 + b^2)`` with ``a, b =
    R[1,0], R[0,0]``; None where yaw is undefined (:data:`YAW_UNDEFINED_EPS`)."""
    a, b = R_wb[1, 0], R_wb[0, 0]
    r2 = a * a + b * b
    if r2 <= YAW_UNDEFINED_EPS:
        return None
    return np.array([0.0, a * R_wb[0, 2] - b * R_wb[1, 2], b * R_wb[1, 1] - a * R_wb[0, 1]]) / r2


def yaw_gradient_world(R_wb: np.ndarray) -> np.ndarray:
    """``d psi / d theta`` (K, 3) for the world-frame perturbation ``Exp(theta) R_wb`` of (K, 3, 3)
    rotations: ``[cos(psi) tan(pitch), sin(psi) tan(pitch), 1]`` (TLIO's ``H_psi``)."""
    psi = np.arctan2(R_wb[:, 1, 0], R_wb[:, 0, 0])
    tan_t = -R_wb[:, 2, 0] / np.maximum(np.hypot(R_wb[:, 0, 0], R_wb[:, 1, 0]), 1e-12)
    return np.stack([np.cos(psi) * tan_t, np.sin(psi) * tan_t, np.ones(len(R_wb))], axis=1)


def rot_z(yaw: np.ndarray | float) -> np.ndarray:
    """``Rz(psi)`` for (...,) angles in radians, shape (..., 3, 3)."""
    yaw = np.asarray(yaw, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(yaw.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def remove_yaw(R_wb: np.ndarray) -> np.ndarray:
    """``Rz(psi)^T R``: the roll/pitch-only part of (..., 3, 3) rotations."""
    R_wb = np.asarray(R_wb, dtype=float)
    return np.swapaxes(rot_z(yaw_rad(R_wb)), -1, -2) @ R_wb


def interpolate_rotations(t_query_s: np.ndarray, t_s: np.ndarray, q_xyzw: np.ndarray) -> Rotation:
    """Slerp orientations ``q_xyzw`` (M, 4) at times ``t_s`` to ``t_query_s`` (clamped to the ends)."""
    t_s = np.asarray(t_s, dtype=float)
    tq = np.clip(np.asarray(t_query_s, dtype=float), t_s[0], t_s[-1])
    if tq.size == 0:
        return Slerp(t_s, Rotation.from_quat(q_xyzw))(tq)
    # only the keyframes around the queries (Slerp's set-up is linear in the keyframes)
    a = max(int(np.searchsorted(t_s, tq.min())) - 1, 0)
    b = max(int(np.searchsorted(t_s, tq.max(), side="right")) + 1, a + 2)
    return Slerp(t_s[a:b], Rotation.from_quat(np.asarray(q_xyzw)[a:b]))(tq)


def interpolate_positions(t_query_s: np.ndarray, t_s: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Linear interpolation of (M, D) samples at ``t_s`` to ``t_query_s`` (clamped to the ends)."""
    p = np.asarray(p, dtype=float)
    tq = np.asarray(t_query_s, dtype=float)
    return np.stack([np.interp(tq, t_s, p[:, k]) for k in range(p.shape[1])], axis=1)


def _point_pairs(p_src: np.ndarray, p_dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    src, dst = np.asarray(p_src, dtype=float), np.asarray(p_dst, dtype=float)
    if src.ndim != 2 or src.shape != dst.shape or src.shape[0] == 0 or src.shape[1] not in (2, 3):
        raise LioError(f"point sets of shapes {src.shape} and {dst.shape}, expected two equal (N, 2|3)", field="p")
    return src, dst


def umeyama_alignment(
    p_src: np.ndarray, p_dst: np.ndarray, *, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R, t, s)`` minimising ``sum_k ||p_dst_k - (s R p_src_k + t)||^2`` over rotations R (Umeyama 1991).

    ``Sigma = 1/N sum (dst_k - mu_dst)(src_k - mu_src)^T = U D V^T``, ``S = diag(1, .., det(U) det(V))``,
    ``R = U S V^T``, ``s = tr(D S) / sigma_src^2`` (1 without scale), ``t = mu_dst - s R mu_src``.
    Points (N, 2) or (N, 3); a degenerate spread (rank < dims - 1) raises :class:`LioError`.
    """
    src, dst = _point_pairs(p_src, p_dst)
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_src, dst - mu_dst
    U, D, Vt = np.linalg.svd(b.T @ a / src.shape[0])
    if np.count_nonzero(D > np.finfo(float).eps) < src.shape[1] - 1:
        raise LioError("the points do not span a line; the alignment is not unique", field="p")
    S = np.ones(src.shape[1])
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[-1] = -1.0
    R = (U * S) @ Vt
    scale = float(np.sum(D * S) / np.mean(np.einsum("ij,ij->i", a, a))) if with_scale else 1.0
    return R, mu_dst - scale * R @ mu_src, scale


def posyaw_alignment(p_src: np.ndarray, p_dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` with ``R = Rz(psi)`` minimising ``sum_k ||p_dst_k - (R p_src_k + t)||^2`` (4-DoF).

    Closed form (Zhang & Scaramuzza 2018; OpenVINS' ov_eval ``posyaw``): with ``a, b`` the centred
    ``p_src, p_dst``, ``psi = atan2(sum a_x b_y - a_y b_x, sum a_x b_x + a_y b_y)`` and
    ``t = mu_dst - R mu_src``. Points (N, 3), or (N, 2) for the plane (then R is 2 x 2).
    """
    src, dst = _point_pairs(p_src, p_dst)
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_src, dst - mu_dst
    psi = np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    R = rot_z(psi)[: src.shape[1], : src.shape[1]]
    return R, mu_dst - R @ mu_src
