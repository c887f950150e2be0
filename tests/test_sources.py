"""The oracle measurement source against an analytic trajectory; the checks of any source's output."""

from __future__ import annotations

import numpy as np
import pytest

from filter.sources import OracleSource, check_source_output, finite_measurements, usable_measurements
from lio.errors import LioError


def test_oracle_is_mean_velocity_in_local_frame(make_sequence):
    seq = make_sequence(duration_s=5.0, v0_w=(1.0, 0.0, 0.0), a_w=(0.0, 0.2, 0.0), yaw0_rad=0.5)
    src = OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma_m_s=1e-9)
    t_i = np.array([0.5, 2.0])
    z, cov = src(t_i, t_i + 1.0)
    psi = 0.5 + 0.3 * t_i  # fixture yaw rate 0.3 rad/s
    v_w = np.stack([np.ones(2), 0.2 * (t_i + 0.5), np.zeros(2)], axis=1)
    expect = np.stack(
        [
            np.cos(psi) * v_w[:, 0] + np.sin(psi) * v_w[:, 1],
            -np.sin(psi) * v_w[:, 0] + np.cos(psi) * v_w[:, 1],
            np.zeros(2),
        ],
        axis=1,
    )
    np.testing.assert_allclose(z, expect, atol=1e-6)
    assert cov.shape == (2, 3, 3)


def test_oracle_noise_level_and_errors(make_sequence):
    seq = make_sequence(duration_s=5.0)
    src = OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma_m_s=0.2, seed=1)
    t_i = np.full(4000, 1.0)
    z, cov = src(t_i, t_i + 1.0)
    err = z - src.mean_velocity(t_i, t_i + 1.0)
    np.testing.assert_allclose(err.std(axis=0), 0.2, rtol=0.05)
    np.testing.assert_allclose(cov[0], 0.04 * np.eye(3))
    with pytest.raises(LioError, match="outside the ground-truth"):
        src(np.array([4.5]), np.array([5.5]))
    with pytest.raises(LioError, match="sigma"):
        OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma_m_s=0.0)


def test_source_output_is_checked_once_for_every_estimator():
    z, cov = check_source_output(([[1, 2, 3]], [np.eye(3)]), 1)
    assert z.dtype == cov.dtype == np.float64 and z.shape == (1, 3) and cov.shape == (1, 3, 3)
    with pytest.raises(LioError, match=r"source: measurement source returned z of shape \(2, 2\)"):
        check_source_output((np.zeros((2, 2)), np.zeros((2, 3, 3))), 2)
    with pytest.raises(LioError, match="cov of shape \\(3, 3\\), expected"):
        check_source_output((np.zeros((1, 3)), np.eye(3)), 1)
    for bad in (np.zeros((1, 3)), None, (np.zeros((1, 3)), "cov")):
        with pytest.raises(LioError, match="pair of numeric arrays"):
            check_source_output(bad, 1)


def test_usable_measurements_are_finite_with_a_positive_definite_covariance():
    z = np.array([[1.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [1e308, 1e308, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    cov = np.stack([np.eye(3), np.eye(3), np.eye(3), np.zeros((3, 3)), np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1.0]])])
    # every entry finite, even where their sum overflows
    assert finite_measurements(z, cov).tolist() == [True, False, True, True, True]
    keep, c = usable_measurements(z, cov)
    # the symmetric part of the last covariance, [[1, 1], [1, 1]] in its first block, is singular
    assert keep.tolist() == [True, False, True, False, False]
    assert c == {"meas_requested": 5, "meas_used": 2, "meas_nonfinite": 1, "meas_bad_cov": 2}
