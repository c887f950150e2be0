"""The oracle measurement source against an analytic trajectory."""

from __future__ import annotations

import numpy as np
import pytest

from filter.sources import OracleSource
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
