"""The network's mean-velocity factor between two poses, with analytic Jacobians in gtsam's Pose3
convention (docs/filters_smoother.md, section Network factor), and the Gauss-Markov factor of the
network's correlated error (section Correlated network error)."""

from __future__ import annotations

import math

import numpy as np

from lio.geometry import yaw_gradient_body


def network_error_and_jacobians(
    R_i: np.ndarray,
    p_i: np.ndarray,
    R_j: np.ndarray,
    p_j: np.ndarray,
    z: np.ndarray,
    T: float,
    want_jacobians: bool = True,
):
    """Residual ``Rz(psi_i)^T (p_j - p_i) / T - z`` (m/s; ``psi_i`` the yaw of ``R_i``, positions in the
    world frame, ``T`` in s) and its 3x6 Jacobians w.r.t. the Pose3 tangents ``[dtheta, dp]`` (body
    frame, gtsam's retract) of pose i and pose j: ``dh/d(dp_i) = -Rz^T R_i / T``, ``dh/d(dp_j) = Rz^T R_j
    / T``, ``dh/d(dtheta_i) = (dRz^T/dpsi) (p_j - p_i) / T (x) dpsi/d(dtheta_i)``; ``None`` Jacobians
    unless ``want_jacobians``."""
    psi = math.atan2(R_i[1, 0], R_i[0, 0])
    c, s = math.cos(psi), math.sin(psi)
    RzT = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    dp = p_j - p_i
    err = RzT @ dp / T - z
    if not want_jacobians:
        return err, None, None
    J_i = np.zeros((3, 6))
    J_j = np.zeros((3, 6))
    dpsi = yaw_gradient_body(R_i)
    if dpsi is not None:
        dh_dpsi = np.array([-s * dp[0] + c * dp[1], -c * dp[0] - s * dp[1], 0.0]) / T
        J_i[:, :3] = np.outer(dh_dpsi, dpsi)
    J_i[:, 3:] = -(RzT @ R_i) / T
    J_j[:, 3:] = (RzT @ R_j) / T
    return err, J_i, J_j


def network_factor(key_i: int, key_j: int, z: np.ndarray, T: float, noise_model, key_b: int | None = None):
    """A :class:`gtsam.CustomFactor` for one mean-velocity measurement ``z`` (m/s) over ``T`` s between
    poses ``key_i``, ``key_j``, with the analytic Jacobians of :func:`network_error_and_jacobians`; with
    ``key_b`` (a Vector3: the network's Gauss-Markov error ``b``) the error ``... + b - z`` and the
    identity as its Jacobian w.r.t. ``b``."""
    import gtsam

    z = np.array(z, dtype=float).reshape(3)
    T = float(T)
    eye = np.eye(3)

    def error_func(this, values, H):
        Pi = values.atPose3(key_i)
        Pj = values.atPose3(key_j)
        err, J_i, J_j = network_error_and_jacobians(
            Pi.rotation().matrix(),
            Pi.translation(),
            Pj.rotation().matrix(),
            Pj.translation(),
            z,
            T,
            want_jacobians=H is not None,
        )
        if H is not None:
            H[0] = J_i
            H[1] = J_j
        if key_b is not None:
            err = err + values.atVector(key_b)
            if H is not None:
                H[2] = eye
        return err

    keys = [key_i, key_j] if key_b is None else [key_i, key_j, key_b]
    return gtsam.CustomFactor(noise_model, keys, error_func)


def gauss_markov_factor(key_k: int, key_k1: int, phi: np.ndarray, sigma: np.ndarray):
    """The first-order Gauss-Markov factor between the Vector3 variables ``key_k``, ``key_k1``: the error
    ``b(k+1) - phi b(k)`` (``phi`` per axis, (3,)) with the covariance ``diag(sigma^2)``, a linear
    ``JacobianFactor`` (whitened: ``[-phi / sigma, 1 / sigma]``, unit noise) held as a
    ``LinearContainerFactor`` about zero (exact: the error is linear, the tangent of a vector its value)."""
    import gtsam

    W = np.diag(1.0 / np.asarray(sigma, dtype=float))
    jf = gtsam.JacobianFactor(
        key_k, -W * np.asarray(phi, dtype=float)[None, :], key_k1, W, np.zeros(3), gtsam.noiseModel.Unit.Create(3)
    )
    lin = gtsam.Values()
    lin.insert(key_k, np.zeros(3))
    lin.insert(key_k1, np.zeros(3))
    return gtsam.LinearContainerFactor(jf, lin)
