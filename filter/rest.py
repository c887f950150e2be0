"""Initial rest and accelerometer levelling, shared by the EKF and the smoother.

:func:`initial_rest_samples` finds how long the device is still at the start of a recording (its
mean gyro then initialises the gyro bias, its mean accelerometer the roll and pitch);
:func:`level_rotation` turns a mean specific force into ``R_wb``, :func:`initial_attitude` adds the
device's yaw (or attitude) where one is given.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from lio import GRAVITY_M_S2
from lio.config import PositiveFloat, lio_config
from lio.geometry import yaw_rad

__all__ = ["RestDetection", "initial_rest_samples", "level_rotation", "initial_attitude"]


@lio_config
class RestDetection:
    """Parameters of :func:`initial_rest_samples` (SI units)."""

    block_s: PositiveFloat = 0.2
    """Block length; the detected rest is a whole number of blocks."""
    max_s: PositiveFloat = 10.0
    """The rest is searched for up to this long."""
    min_s: PositiveFloat = 1.0
    """Shorter rests count as none."""
    gyro_std_max_rad_s: PositiveFloat = 0.02
    acc_std_max_m_s2: PositiveFloat = 0.1
    gyro_mean_max_rad_s: PositiveFloat = 0.1
    """|mean gyro| of the first block (a turn-on bias of a few deg/s is still rest)."""
    acc_norm_tol_m_s2: PositiveFloat = 1.0
    """| |mean acc| - g | of the first block (turn-on bias and scale error of the accelerometer)."""
    n_se: PositiveFloat = 5.0
    """Later blocks' means must stay within this many standard errors of the running rest mean."""
    gravity_m_s2: PositiveFloat = GRAVITY_M_S2


def initial_rest_samples(t: np.ndarray, gyro: np.ndarray, acc: np.ndarray, p: RestDetection = RestDetection()) -> int:
    """Number of leading samples at rest; 0 when the rest is shorter than ``p.min_s``.

    ``t`` (N,) increasing, ``gyro`` / ``acc`` (N, 3). The first ``block_s`` block must look still
    (per-axis std below ``gyro_std_max_rad_s`` / ``acc_std_max_m_s2``, |mean gyro| below
    ``gyro_mean_max_rad_s``, |mean acc| within ``acc_norm_tol_m_s2`` of g) and sets the noise level
    (its largest per-axis std, floored at 1e-4 rad/s and 1e-3 m/s^2). Each later block extends the
    rest while its per-axis means stay within ``n_se`` standard errors (+ 1e-4 rad/s / 2e-3 m/s^2)
    of the running mean of the rest so far and its stds within twice the reference. The last
    accepted block is dropped as a margin against a slow onset of motion. Non-finite samples stop
    the rest.
    """
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    acc = np.asarray(acc, dtype=float)
    if t.shape[0] < 2:
        return 0
    t_end = min(float(t[-1]), float(t[0]) + p.max_s)
    n_blocks = int((t_end - t[0]) / p.block_s + 1e-9)
    if n_blocks < 1:
        return 0
    edges = np.searchsorted(t, t[0] + p.block_s * np.arange(n_blocks + 1) - 1e-6)  # 1e-6: float round-off
    if edges[1] - edges[0] < 5:
        return 0
    g0, a0 = gyro[edges[0] : edges[1]], acc[edges[0] : edges[1]]
    sg, sa = float(g0.std(axis=0).max()), float(a0.std(axis=0).max())
    if not (
        sg < p.gyro_std_max_rad_s
        and sa < p.acc_std_max_m_s2
        and np.linalg.norm(g0.mean(axis=0)) < p.gyro_mean_max_rad_s
        and abs(np.linalg.norm(a0.mean(axis=0)) - p.gravity_m_s2) < p.acc_norm_tol_m_s2
    ):
        return 0  # also when anything is NaN
    sg, sa = max(sg, 1e-4), max(sa, 1e-3)
    g_sum, a_sum, n_sum = g0.sum(axis=0), a0.sum(axis=0), g0.shape[0]
    last = 0
    for b in range(1, n_blocks):
        g, a = gyro[edges[b] : edges[b + 1]], acc[edges[b] : edges[b + 1]]
        n = g.shape[0]
        if n < 5:
            break
        se = math.sqrt(1.0 / n + 1.0 / n_sum)
        still = (
            np.all(np.abs(g.mean(axis=0) - g_sum / n_sum) < p.n_se * sg * se + 1e-4)
            and np.all(np.abs(a.mean(axis=0) - a_sum / n_sum) < p.n_se * sa * se + 2e-3)
            and np.all(g.std(axis=0) < 2 * sg + 1e-4)
            and np.all(a.std(axis=0) < 2 * sa + 1e-3)
        )
        if not still:
            break
        g_sum, a_sum, n_sum, last = g_sum + g.sum(axis=0), a_sum + a.sum(axis=0), n_sum + n, b
    end_block = max(last, 1)  # the last accepted block is dropped; block 0 alone counts as one block
    if end_block * p.block_s < p.min_s - 1e-9:
        return 0
    return int(edges[end_block])


def level_rotation(acc_mean_b: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """``R_wb = Rz(yaw) Ry(pitch) Rx(roll)`` whose body-frame up ``R^T e_z`` is along ``acc_mean_b``.

    At rest the accelerometer measures the specific force ``R^T [0, 0, g]``: roll = atan2(a_y, a_z),
    pitch = atan2(-a_x, hypot(a_y, a_z)); yaw is not observable and is taken as given.
    """
    ax, ay, az = np.asarray(acc_mean_b, dtype=float).reshape(3)
    roll = math.atan2(ay, az)
    pitch = math.atan2(-ax, math.hypot(ay, az))
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def initial_attitude(acc_mean_b: np.ndarray, *, at_rest: bool, R_device_wb: np.ndarray | None = None) -> np.ndarray:
    """``R_wb`` to start from without ground truth (the EKF's and the smoother's static/device init).

    Levelled on ``acc_mean_b`` (:func:`level_rotation`) with the device's yaw when ``R_device_wb``
    is given, else yaw 0; without a rest (``at_rest`` False) the device's whole attitude when given.
    """
    if R_device_wb is not None and not at_rest:
        return np.array(R_device_wb, dtype=float)
    return level_rotation(acc_mean_b, float(yaw_rad(R_device_wb)) if R_device_wb is not None else 0.0)
