"""The EKF's optional scale-factor states (``ekf.scale_states``): the IMU read as
``w = (1 + k_g) (gyro - b_g)``, ``a = (1 + k_a) (acc - b_a)``, with ``k = (k_g, k_a)`` estimated.

Checked against independent truth: the transition's columns against central differences of a fresh
per-sample integration of the corrected IMU, the first-order correction against re-integration, the
closed-loop windows against windows of the corrected IMU, and consistency (NEES within chi-square
bounds) on the simulator's full phone grade, whose scale-factor errors the 15-state filter does not
model (``tests/test_ekf.py``: position NEES 4.4-4.9 there)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from filter.ekf import EkfConfig, build_closed_loop_windows, run_ekf
from filter.strapdown import InvariantStep, gyro_step_integrals, interval_transition, preintegrate, propagate_per_sample
from lio.config import from_dict
from lio.geometry import gravity_w, right_jacobian, so3_exp, so3_log
from tests.test_ekf import DT, ORACLE_CFG, PHONE, G, _bounds, _central_jacobian, _interval_data, _nees_runs, _sim

BG, BA = np.array([1e-3, -2e-3, 5e-4]), np.array([0.02, -0.03, 0.01])
K = np.array([4e-3, -6e-3, 2e-3, 3e-3, -2e-3, 5e-3])  # (k_g, k_a)


def _corrected_prop(R, v, p, bg, ba, k, gy, ac, oi):
    """Per-sample reference on the corrected IMU: ``(1 + k) (x - b) = x' - b'`` with ``x' = (1 + k) x``."""
    sg, sa = 1.0 + k[0:3], 1.0 + k[3:6]
    return propagate_per_sample(R, v, p, bg * sg, ba * sa, np.eye(15), gy * sg, ac * sa, DT, PHONE, omega_int=oi * sg)[
        :3
    ]


def _inject(R, v, p, c, x, invariant):
    """``x`` (21,) in additive or right-invariant coordinates (tests/test_ekf.py's conventions)."""
    E = so3_exp(x[0:3])
    if invariant:
        Jl = right_jacobian(-x[0:3])
        return E @ R, E @ v + Jl @ x[3:6], E @ p + Jl @ x[6:9], c + x[9:21]
    return E @ R, v + x[3:6], p + x[6:9], c + x[9:21]


def _err(a, b, invariant):
    th = so3_log(a[0] @ b[0].T)
    if invariant:
        E, Jl = so3_exp(th), right_jacobian(-th)
        dv, dp = np.linalg.solve(Jl, a[1] - E @ b[1]), np.linalg.solve(Jl, a[2] - E @ b[2])
    else:
        dv, dp = a[1] - b[1], a[2] - b[2]
    return np.r_[th, dv, dp, a[3] - b[3]]


@pytest.mark.parametrize("invariant", [False, True])
def test_transition_with_scale_matches_finite_differences(invariant):
    """The 21x21 transition of one interval (bias columns included, at a nonzero scale) against central
    differences of the nonlinear propagation of the corrected IMU."""
    gy, ac, oi, R0, v0, p0 = _interval_data(M=1)
    c0 = np.r_[BG, BA, K]
    pre = preintegrate(gy, ac, oi, DT, 10, BG, BA, PHONE, scale=K)
    assert pre.Phi.shape == (1, 21, 21) and pre.J_R.shape == (1, 3, 12)

    def prop(x):
        R, v, p, c = _inject(R0, v0, p0, c0, x, invariant)
        return (*_corrected_prop(R, v, p, c[0:3], c[3:6], c[6:12], gy, ac, oi), c)

    nominal = prop(np.zeros(21))
    J = _central_jacobian(lambda x: _err(prop(x), nominal, invariant), 21)
    g = gravity_w(G)
    if invariant:
        _, vj, pj, _, _ = InvariantStep(10 * DT, g, 21).step(pre, 0, R0, v0, p0, BG, BA, K)
        F, _ = InvariantStep(10 * DT, g, 21).transition(pre, 0, R0, vj, pj)
    else:
        F, _ = interval_transition(pre, 0, R0)
    assert np.abs(F[:, 15:21]).max() > 1e-3  # the scale columns are not trivially zero
    assert np.abs(F - J).max() < 1e-7


def test_preintegration_without_scale_is_unchanged_by_a_zero_scale():
    """``scale = 0`` gives the 15-state preintegration in the first 15 rows and columns."""
    gy, ac, oi, *_ = _interval_data(M=3)
    p15 = preintegrate(gy, ac, oi, DT, 10, BG, BA, PHONE)
    p21 = preintegrate(gy, ac, oi, DT, 10, BG, BA, PHONE, scale=np.zeros(6))
    np.testing.assert_allclose(p21.Phi[:, :15, :15], p15.Phi, atol=1e-15)
    np.testing.assert_allclose(p21.Sigma[:, :15, :15], p15.Sigma, atol=1e-20)
    np.testing.assert_allclose(p21.dv, p15.dv, atol=1e-15)


def test_scale_first_order_correction():
    """Nominal state with scales 5e-3 (``RELIN_SCALE``) away from the linearisation point over 6 intervals:
    first-order correction against a fresh integration of the corrected IMU (measured: 5e-7 m/s, 9e-8 m)."""
    gy, ac, oi, R0, v0, p0 = _interval_data()
    pre = preintegrate(gy, ac, oi, DT, 10, BG, BA, PHONE, scale=K)
    k2 = K + 5e-3 * np.array([1.0, -1.0, 1.0, -1.0, 1.0, 1.0])
    step = InvariantStep(10 * DT, gravity_w(G), 21)
    R, v, p = R0, v0, p0
    for m in range(len(pre)):
        R, v, p = step.step(pre, m, R, v, p, BG, BA, k2)[:3]
    Rr, vr, pr = _corrected_prop(R0, v0, p0, BG, BA, k2, gy, ac, oi)
    R1, v1, p1 = _corrected_prop(R0, v0, p0, BG, BA, K, gy, ac, oi)
    assert np.abs(so3_log(R @ Rr.T)).max() < 1e-8
    assert np.abs(v - vr).max() < 1e-6 and np.abs(p - pr).max() < 2e-7
    assert np.abs(v1 - vr).max() > 100 * np.abs(v - vr).max()  # the correction removes the change


def test_closed_loop_windows_apply_the_scale():
    """Windows from the raw IMU with ``(b, k)`` equal windows from the corrected IMU with no calibration."""
    seq, _ = _sim(3, 10.0, "phone")
    g, a = seq.imu.gyro_rad_s, seq.imu.acc_m_s2
    oi = gyro_step_integrals(g, DT)
    R_i = so3_exp(np.array([[0.1, -0.2, 1.3], [0.0, 0.3, -2.0]]))
    ks = np.array([200, 700])
    got = build_closed_loop_windows(g, a, oi, DT, ks, 200, R_i, BG, BA, True, K)
    sg, sa = 1.0 + K[0:3], 1.0 + K[3:6]
    gc, ac_ = (g - BG) * sg, (a - BA) * sa
    ref = build_closed_loop_windows(gc, ac_, (oi - BG * DT) * sg, DT, ks, 200, R_i, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_scale_states_config_and_result():
    cfg = from_dict(EkfConfig, {"scale_states": True, "sigma_gyro_scale": 0.02})
    assert cfg.scale_sigma.tolist() == [0.02] * 3 + [0.01] * 3
    assert EkfConfig().scale_sigma is None
    seq, _ = _sim(2, 15.0, "phone")
    from tests.test_ekf import _oracle

    res = run_ekf(seq, _oracle(seq), replace(ORACLE_CFG, scale_states=True), log_full_cov=True)
    assert res.ok and res.scale_g.shape == res.sigma_scale_a.shape == (len(res.t_s), 3)
    assert res.cov15.shape[1:] == (15, 15)
    np.testing.assert_allclose(res.sigma_scale_g[0], 0.01)
    assert np.all(res.sigma_scale_g[-1] <= 0.01 + 1e-12)
    off = run_ekf(seq, _oracle(seq), ORACLE_CFG)
    assert off.scale_g is None and off.sigma_scale_a is None


SCALE_CFG = replace(ORACLE_CFG, scale_states=True, sigma_gyro_scale=0.005, sigma_acc_scale=0.003)


def test_consistency_phone_grade_with_scale_states():
    """20 runs x 60 s of the full phone grade (0.5 % gyro / 0.3 % accel scale-factor errors), oracle
    0.1 m/s, scale states on with priors matched to the simulator's: average NEES of position and yaw
    within the 95 % bounds of the 20-run average, and tilt below its upper bound. Measured (seeds 100-119):
    position 2.79, yaw 0.63, tilt 1.92; the 15-state filter on the same runs 3.21, 0.87, 9.41."""
    n = 20
    anees, conv = _nees_runs(range(100, 100 + n), "phone", SCALE_CFG)
    for key, dof in (("p", 3), ("yaw", 1)):
        lo, hi = _bounds(n, dof)
        assert lo < anees[key] < hi, (key, anees[key], (lo, hi))
    assert anees["tilt"] < _bounds(n, 2)[1], anees
    assert conv["bg"] < 0.3 and conv["ba"] < 0.5, conv  # measured 0.17 / 0.36 (15 states: 0.18 / 0.46)
