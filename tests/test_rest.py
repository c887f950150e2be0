"""Initial-rest detection and accelerometer levelling (filter/rest.py), shared by the EKF and the smoother."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from filter.ekf import EkfConfig
from filter.rest import RestDetection, initial_attitude, initial_rest_samples, level_rotation
from filter.smoother import SmootherConfig
from lio.data.simulator import simulate_sequence_with_truth
from lio.errors import LioError
from lio.geometry import yaw_rad

RATE = 200.0


def _rest(seq, p=RestDetection()):
    return initial_rest_samples(seq.imu.t_s, seq.imu.gyro_rad_s, seq.imu.acc_m_s2, p)


def test_both_estimators_use_the_same_detection_by_default():
    assert EkfConfig().rest_detection == SmootherConfig().rest_detection == RestDetection()


@pytest.mark.parametrize("grade", ["phone", "consumer"])
def test_finds_the_simulated_initial_rest_within_one_block(grade):
    """The detected rest ends at most one block (the dropped margin) before the last whole block of
    the simulated rest, never after it. ``consumer`` has a turn-on gyro bias of ~1 deg/s per axis."""
    b = RestDetection().block_s
    for seed in (0, 1, 5, 7):
        seq, _ = simulate_sequence_with_truth(f"s{seed}", 8.0, seed, grade)
        rest_s = seq.attrs["initial_rest_s"]
        d = _rest(seq) / RATE
        assert b * math.floor(rest_s / b + 1e-9) - b - 1e-9 <= d <= rest_s, (seed, d, rest_s)


def test_nothing_when_the_sequence_starts_moving():
    for seed in (0, 3):
        seq, _ = simulate_sequence_with_truth(f"s{seed}", 10.0, seed, "phone")
        k = int((seq.attrs["initial_rest_s"] + 1.0) * RATE)
        imu = seq.imu
        assert initial_rest_samples(imu.t_s[k:], imu.gyro_rad_s[k:], imu.acc_m_s2[k:]) == 0


def _still_then(rate_rad_s: float, t_motion: float, duration: float = 6.0, seed: int = 0):
    """Phone-like white noise on a still device that starts a slow constant turn at ``t_motion``."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration * RATE)) / RATE
    gyro = rng.normal(0.0, 3e-3, (t.size, 3)) + np.array([0.002, -0.001, 0.003])
    gyro[t >= t_motion, 0] += rate_rad_s
    acc = rng.normal(0.0, 0.02, (t.size, 3)) + [0.3, -0.2, math.sqrt(9.81**2 - 0.13)]
    return t, gyro, acc


def test_a_slow_onset_ends_the_rest_although_every_block_is_quiet():
    """A 0.02 rad/s turn keeps every block's std at the noise level (a per-block std threshold
    passes it); the running-mean test stops at it."""
    t, gyro, acc = _still_then(0.02, 2.5)
    p = RestDetection()
    w = int(p.block_s * RATE)
    blocks = gyro[: t.size // w * w].reshape(-1, w, 3)
    assert blocks.std(axis=1).max() < p.gyro_std_max_rad_s and np.abs(blocks.mean(axis=1)).max() < 0.03
    assert 2.0 * RATE <= initial_rest_samples(t, gyro, acc, p) <= 2.5 * RATE


def test_limits_short_rests_and_bad_samples():
    t, gyro, acc = _still_then(0.5, 99.0, duration=12.0)
    p = RestDetection()
    # all still: searched up to max_s, the last block dropped
    assert initial_rest_samples(t, gyro, acc, p) == int(round((p.max_s - p.block_s) * RATE))
    # a rest shorter than min_s is none
    t2, g2, a2 = _still_then(0.5, 0.9)
    assert initial_rest_samples(t2, g2, a2, p) == 0
    assert initial_rest_samples(t2, g2, a2, RestDetection(min_s=0.4)) > 0
    # a non-finite sample ends the rest
    g3 = gyro.copy()
    g3[int(3.05 * RATE)] = np.nan
    assert int(2.8 * RATE) <= initial_rest_samples(t, g3, acc, p) <= int(3.0 * RATE)
    g3[0] = np.nan
    assert initial_rest_samples(t, g3, acc, p) == 0
    with pytest.raises(LioError, match="block_s"):
        RestDetection(block_s=0.0)


def test_level_rotation_points_body_up_along_the_mean_specific_force():
    a = np.array([1.5, -2.0, 9.0])
    R = level_rotation(a, yaw=0.8)
    np.testing.assert_allclose(R.T @ [0, 0, 1], a / np.linalg.norm(a), atol=1e-12)
    assert yaw_rad(R) == pytest.approx(0.8)
    # and recovers the roll / pitch of a device at rest (yaw 0)
    R_true = Rotation.from_euler("ZYX", [1.2, 0.3, -0.4]).as_matrix()
    R0 = level_rotation(R_true.T @ [0.0, 0.0, 9.81])
    np.testing.assert_allclose(R0[2], R_true[2], atol=1e-12)  # same body-frame gravity direction
    assert abs(yaw_rad(R0)) < 1e-12


def test_initial_attitude_levels_with_the_device_yaw_or_takes_its_attitude():
    a = np.array([0.3, -0.5, 9.7])
    R_dev = Rotation.from_euler("ZYX", [1.2, 0.05, -0.03]).as_matrix()
    R = initial_attitude(a, at_rest=True, R_device_wb=R_dev)
    np.testing.assert_allclose(R.T @ np.array([0.0, 0.0, 1.0]), a / np.linalg.norm(a), atol=1e-12)  # levelled
    assert Rotation.from_matrix(R).as_euler("ZYX")[0] == pytest.approx(1.2, abs=1e-12)  # the device's yaw
    np.testing.assert_allclose(initial_attitude(a, at_rest=False, R_device_wb=R_dev), R_dev)  # no rest: device
    np.testing.assert_allclose(initial_attitude(a, at_rest=False), level_rotation(a))  # no device: yaw 0
