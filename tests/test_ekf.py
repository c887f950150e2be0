"""Strapdown propagation and the error-state EKF (filter/strapdown.py, filter/ekf/).

Consistency tests use the oracle source (ground-truth mean velocity + independent white noise) with
``meas_cov_scale = 1`` in open loop (the oracle ignores the IMU windows, so open and closed loop see the
same measurements; the closed-loop oracle is only slower, by its per-call interpolation).
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from filter.ekf import (
    CHI2_3DOF_99,
    EkfConfig,
    ErrorStateEkf,
    InitialState,
    Outcome,
    build_closed_loop_window,
    build_closed_loop_windows,
    invariant_jacobian,
    measurement_model,
    run_ekf,
)
from filter.ekf import schedule as ekf_schedule
from filter.frontend import ImuConfig, InitConfig, prepare_imu
from filter.noise import IMU_NOISE_PRESETS
from filter.rest import initial_rest_samples
from filter.sources import OracleSource
from filter.strapdown import (
    InvariantStep,
    gyro_step_integrals,
    interval_transition,
    preintegrate,
    propagate_nominal,
    propagate_per_sample,
    small_exp,
    small_exps,
)
from filter.zupt import ZuptConfig, detect_stance
from lio.config import from_dict
from lio.data.imu_model import IMU_GRADES
from lio.data.sequence import GroundTruth, ImuData
from lio.data.simulator import simulate_sequence_with_truth
from lio.errors import LioError
from lio.geometry import gravity_w, right_jacobian, rot_z, so3_exp, so3_log, yaw_rad
from lio.metrics import score_trajectory
from lio.status import Status

G = 9.81
DT = 1.0 / 200.0
PHONE = IMU_NOISE_PRESETS["phone"]
#: The simulator's phone grade without its scale-factor errors (which the 15-state filter does not model).
PHONE_NO_SCALE = replace(IMU_GRADES["phone"], gyro_scale_error_sigma=0.0, acc_scale_error_sigma=0.0)
#: Filter priors matching the simulator's phone turn-on biases (3.5e-3 rad/s, 0.049 m/s^2).
ORACLE_CFG = EkfConfig(
    imu=ImuConfig(noise="phone"),
    meas_cov_scale=1.0,
    loop="open",
    init=InitConfig(sigma_b_g_rad_s=3.5e-3, sigma_b_a_m_s2=0.049),
)


def _sim_uncached(seed: int, duration: float, grade: str):
    model = {"phone_no_scale": PHONE_NO_SCALE}.get(grade, grade)
    return simulate_sequence_with_truth(f"sim{seed}", duration, seed, model)


_sim = functools.lru_cache(maxsize=12)(_sim_uncached)


def _oracle(seq, sigma=0.1, seed=0):
    return OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma, seed=seed)


class _GridOracle(OracleSource):
    """OracleSource for requests on the IMU grid of a simulated sequence (ground truth on the same
    grid): identical values and noise draws, without rebuilding the slerp of the whole ground truth
    on every call (the closed loop calls it once per update)."""

    def __init__(self, seq, sigma=0.1, seed=0):
        super().__init__(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma, seed=seed)
        self._yaw = yaw_rad(Rotation.from_quat(seq.gt.q_wb_xyzw).as_matrix())
        self._rate = seq.imu_rate_hz

    def mean_velocity(self, t_i_s, t_j_s):
        t_i, t_j = np.atleast_1d(t_i_s).astype(float), np.atleast_1d(t_j_s).astype(float)
        ki, kj = np.rint(t_i * self._rate).astype(int), np.rint(t_j * self._rate).astype(int)
        dp = self.p_gt_w_m[kj] - self.p_gt_w_m[ki]
        return np.einsum("bji,bj->bi", rot_z(self._yaw[ki]), dp) / (t_j - t_i)[:, None]


def _truth_at(seq, t):
    k = np.rint((t - seq.imu.t_s[0]) * seq.imu_rate_hz).astype(int)
    return (Rotation.from_quat(seq.gt.q_wb_xyzw[k]).as_matrix(), seq.gt.v_w_m_s[k], seq.gt.p_w_m[k], k)


def _p0(cfg: EkfConfig) -> np.ndarray:
    s = np.r_[
        [cfg.init.sigma_roll_pitch_rad] * 2,
        cfg.init.sigma_yaw_rad,
        [cfg.init.sigma_v_m_s] * 3,
        [cfg.init.sigma_p_m] * 3,
        [cfg.init.sigma_b_g_rad_s] * 3,
        [cfg.init.sigma_b_a_m_s2] * 3,
    ]
    return np.diag(s**2)


def _perturbed_init(seq, cfg, rng) -> InitialState:
    """Truth plus an error drawn from the prior: what a consistency test must start from."""
    P0 = _p0(cfg)
    e = rng.multivariate_normal(np.zeros(15), P0)
    R0 = so3_exp(e[:3]) @ Rotation.from_quat(seq.gt.q_wb_xyzw[0]).as_matrix()
    return InitialState(0.0, R0, seq.gt.v_w_m_s[0] + e[3:6], seq.gt.p_w_m[0] + e[6:9], np.zeros(3), np.zeros(3), P0)


# ---------------------------------------------------------------------------------------------
# Strapdown: analytic cases


def test_small_rotation_series_equal_scipy():
    rng = np.random.default_rng(0)
    phi = rng.normal(size=(22, 3)) * 3e-3  # every angle below 1e-2 rad: the series
    np.testing.assert_allclose(small_exps(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-13)
    np.testing.assert_allclose(small_exp(phi[0]), Rotation.from_rotvec(phi[0]).as_matrix(), atol=1e-13)
    big = np.vstack([phi, [0.5, -1.0, 2.0]])  # one large angle: the exact map for all
    np.testing.assert_allclose(small_exps(big), Rotation.from_rotvec(big).as_matrix(), atol=1e-13)


def test_constant_rotation_is_exact():
    n = 2001  # 10 s
    w = np.array([0.3, -0.7, 1.1])
    R0 = so3_exp(np.array([0.2, 0.1, -0.4]))
    t = np.arange(n) * DT
    R_true = R0 @ so3_exp(w * t[:, None])
    acc = np.einsum("nji,j->ni", R_true, [0.0, 0.0, G])  # at rest: f = R^T (0, 0, g)
    R, v, p = propagate_nominal(R0, np.zeros(3), np.zeros(3), np.tile(w, (n, 1)), acc, DT)
    assert np.abs(so3_log(np.einsum("nji,njk->nik", R_true, R))).max() < 1e-10
    assert np.abs(v).max() < 1e-9 and np.abs(p).max() < 1e-9


def test_free_fall_while_tumbling():
    n = 1001  # 5 s
    v0, p0 = np.array([1.0, -2.0, 3.0]), np.array([0.5, 0.0, 10.0])
    gyro = np.tile([0.5, 2.0, -1.0], (n, 1))
    R, v, p = propagate_nominal(np.eye(3), v0, p0, gyro, np.zeros((n, 3)), DT)
    t = np.arange(n)[:, None] * DT
    g = gravity_w(G)
    np.testing.assert_allclose(v, v0 + g * t, atol=1e-10)
    np.testing.assert_allclose(p, p0 + v0 * t + 0.5 * g * t**2, atol=1e-9)


def test_circular_trajectory():
    """Walking a circle of radius 5 m at 1.5 m/s (yaw rate 0.3 rad/s), body x along the path:
    the IMU is constant (w = (0, 0, W), f = (0, W^2 r, g)). Measured after 60 s: position 1.8e-5 m,
    velocity 5.6e-7 m/s (the trapezoid in the rotating specific force, O(dt^2)), yaw 1e-14 rad."""
    r, W, n = 5.0, 0.3, 12001
    t = np.arange(n) * DT
    gyro = np.tile([0.0, 0.0, W], (n, 1))
    acc = np.tile([0.0, W * W * r, G], (n, 1))
    R0 = rot_z(np.pi / 2)
    R, v, p = propagate_nominal(R0, np.array([0.0, r * W, 0.0]), np.array([r, 0.0, 0.0]), gyro, acc, DT)
    p_true = r * np.stack([np.cos(W * t), np.sin(W * t), np.zeros(n)], axis=1)
    v_true = r * W * np.stack([-np.sin(W * t), np.cos(W * t), np.zeros(n)], axis=1)
    assert np.abs(p - p_true).max() < 5e-5
    assert np.abs(v - v_true).max() < 2e-6
    np.testing.assert_allclose(yaw_rad(R), np.angle(np.exp(1j * (np.pi / 2 + W * t))), atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])  # seed 0: pocket (the most agitated placement), 1: handheld
def test_noise_free_imu_follows_truth_without_updates(seed):
    """Ideal simulator IMU, true initial state, no updates, 60 s: measured max position error 1.5 mm
    (pocket) / 1.5 mm (handheld), attitude < 5e-5 deg; bound 5 mm and 1e-3 deg."""
    seq, _ = _sim(seed, 60.0, "ideal")
    assert seq.attrs["device_placement"] == ("pocket" if seed == 0 else "handheld")
    res = run_ekf(seq, None, EkfConfig())
    assert res.ok and res.t_s[-1] == pytest.approx(60.0)
    Rt, _, pt, _ = _truth_at(seq, res.t_s)
    assert np.linalg.norm(res.p_w_m - pt, axis=1).max() < 5e-3
    rot_err = Rotation.from_matrix(Rt @ np.swapaxes(res.R_wb, 1, 2)).magnitude()
    assert np.degrees(rot_err.max()) < 1e-3


# ---------------------------------------------------------------------------------------------
# Covariance and transition


def _predict(R, v, p, bg, ba, pre, m, g_w):
    """The filter's nominal propagation of one interval (InvariantStep.step, the real path)."""
    return InvariantStep(float(pre.T_s[m]), g_w).step(pre, m, R, v, p, bg, ba)[:3]


def _interval_data(seed=0, k0=800, M=6):
    seq, _ = _sim(seed, 10.0, "phone")
    gy, ac = seq.imu.gyro_rad_s, seq.imu.acc_m_s2
    oi = gyro_step_integrals(gy, DT)
    sl = slice(k0, k0 + 10 * M + 1)
    R0 = Rotation.from_quat(seq.gt.q_wb_xyzw[k0]).as_matrix()
    return gy[sl], ac[sl], oi[k0 : k0 + 10 * M], R0, seq.gt.v_w_m_s[k0], seq.gt.p_w_m[k0] + [3.0, -2.0, 0.5]


def test_interval_covariance_equals_per_sample_propagation():
    """One F P F^T + Q per 10-sample interval == ten per-sample steps (additive errors). The only
    difference is the bias random walk's effect inside an interval (added at interval level)."""
    gy, ac, oi, R0, v0, p0 = _interval_data()
    bg, ba = np.array([1e-3, -2e-3, 5e-4]), np.array([0.02, -0.03, 0.01])
    rng = np.random.default_rng(0)
    A = rng.normal(size=(15, 15))
    P0 = A @ A.T * 1e-4 + np.diag([1e-4] * 3 + [1e-2] * 3 + [1e-3] * 3 + [1e-6] * 3 + [1e-3] * 3)
    pre = preintegrate(gy, ac, oi, DT, 10, bg, ba, PHONE)
    g = gravity_w(G)
    R, v, p, P = R0, v0, p0, P0
    for m in range(len(pre)):
        F, Q = interval_transition(pre, m, R)
        R, v, p = _predict(R, v, p, bg, ba, pre, m, g)
        P = F @ P @ F.T + Q
    Rr, vr, pr, Pr = propagate_per_sample(R0, v0, p0, bg, ba, P0, gy, ac, DT, PHONE, omega_int=oi)
    assert np.abs(so3_log(R.T @ Rr)).max() < 1e-12 and np.abs(p - pr).max() < 1e-12
    assert np.abs(P - Pr).max() / np.abs(Pr).max() < 1e-7
    assert np.abs(P - Pr).max() < 1e-6 * np.sqrt(np.outer(np.diag(Pr), np.diag(Pr))).max()


def test_saturation_variance_equals_per_sample_propagation():
    """Per-step added attitude variance (saturated samples) in the closed form == per-sample steps."""
    gy, ac, oi, R0, v0, p0 = _interval_data(seed=1)
    bg, ba = np.array([1e-3, -2e-3, 5e-4]), np.array([0.02, -0.03, 0.01])
    extra = np.zeros(oi.shape[0])
    extra[[3, 4, 5, 17, 33, 34, 59]] = (5.0 * DT) ** 2
    P0 = np.diag([1e-4] * 3 + [1e-2] * 3 + [1e-3] * 3 + [1e-6] * 3 + [1e-3] * 3)
    pre = preintegrate(gy, ac, oi, DT, 10, bg, ba, PHONE, extra)
    R, P = R0, P0
    for m in range(len(pre)):
        F, Q = interval_transition(pre, m, R)
        R = R @ pre.dR[m]
        P = F @ P @ F.T + Q
    Pr = propagate_per_sample(R0, v0, p0, bg, ba, P0, gy, ac, DT, PHONE, omega_int=oi, gyro_var_extra_rad2=extra)[3]
    P_plain = propagate_per_sample(R0, v0, p0, bg, ba, P0, gy, ac, DT, PHONE, omega_int=oi)[3]
    assert np.abs(P - Pr).max() < 1e-6 * np.abs(Pr).max()
    assert np.trace(Pr[0:3, 0:3]) > 2.0 * np.trace(P_plain[0:3, 0:3])  # the extra variance is not negligible


def test_filter_covariance_equals_per_sample_propagation():
    """The filter as run (invariant coordinates, block structure, clones) against per-sample
    propagation of the additive covariance: equal to within the in-interval bias-noise coupling."""
    seq, _ = _sim(0, 10.0, "phone")
    cfg = EkfConfig(imu=ImuConfig(noise="phone"), init=InitConfig(bias_from_rest=False))
    res = run_ekf(seq, None, cfg, log_full_cov=True)
    P0 = _p0(cfg)
    n = 40 * 10  # 2 s
    R0 = Rotation.from_quat(seq.gt.q_wb_xyzw[0]).as_matrix()
    _, _, _, Pr = propagate_per_sample(
        R0,
        seq.gt.v_w_m_s[0],
        seq.gt.p_w_m[0],
        np.zeros(3),
        np.zeros(3),
        P0,
        seq.imu.gyro_rad_s[: n + 1],
        seq.imu.acc_m_s2[: n + 1],
        DT,
        cfg.noise,
        omega_int=gyro_step_integrals(seq.imu.gyro_rad_s, DT)[:n],
    )
    P = res.cov15[40]
    scale = np.sqrt(np.outer(np.diag(Pr), np.diag(Pr)))
    assert np.abs(P - Pr).max() / scale.max() < 1e-6
    assert np.all(np.abs(P - Pr) <= 1e-6 * scale + 1e-15)


def _inject_additive(R, v, p, bg, ba, x):
    return so3_exp(x[0:3]) @ R, v + x[3:6], p + x[6:9], bg + x[9:12], ba + x[12:15]


def _inject_invariant(R, v, p, bg, ba, x):
    E, Jl = so3_exp(x[0:3]), right_jacobian(-x[0:3])
    return E @ R, E @ v + Jl @ x[3:6], E @ p + Jl @ x[6:9], bg + x[9:12], ba + x[12:15]


def _err_additive(a, b):
    return np.r_[so3_log(a[0] @ b[0].T), a[1] - b[1], a[2] - b[2], a[3] - b[3], a[4] - b[4]]


def _err_invariant(a, b):
    th = so3_log(a[0] @ b[0].T)
    E, Jl = so3_exp(th), right_jacobian(-th)
    return np.r_[
        th, np.linalg.solve(Jl, a[1] - E @ b[1]), np.linalg.solve(Jl, a[2] - E @ b[2]), a[3] - b[3], a[4] - b[4]
    ]


def _central_jacobian(f, n: int, eps: float = 1e-6) -> np.ndarray:
    """Columns ``(f(eps e_c) - f(-eps e_c)) / (2 eps)``, ``c < n``, of a function of an error vector."""
    cols = []
    for c in range(n):
        x = np.zeros(n)
        x[c] = eps
        plus = f(x)
        x[c] = -eps
        cols.append((plus - f(x)) / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("coords", ["additive", "invariant"])
def test_transition_matches_finite_differences(coords):
    """F of one interval against central differences of the full nonlinear propagation (fresh
    per-sample integration at the perturbed state and bias), in both error conventions."""
    gy, ac, oi, R0, v0, p0 = _interval_data(M=1)
    bg, ba = np.array([1e-3, -2e-3, 5e-4]), np.array([0.02, -0.03, 0.01])
    pre = preintegrate(gy, ac, oi, DT, 10, bg, ba, PHONE)
    inject, err = (_inject_additive, _err_additive) if coords == "additive" else (_inject_invariant, _err_invariant)

    def prop(x):
        R, v, p, bgx, bax = inject(R0, v0, p0, bg, ba, x)
        Rr, vr, pr, _ = propagate_per_sample(R, v, p, bgx, bax, np.eye(15), gy, ac, DT, PHONE, omega_int=oi)
        return Rr, vr, pr, bgx, bax

    nominal = prop(np.zeros(15))
    J = _central_jacobian(lambda x: err(prop(x), nominal), 15)
    g = gravity_w(G)
    if coords == "additive":
        T = np.eye(15)
        T[0:3, 0:3] = T[3:6, 3:6] = T[6:9, 6:9] = R0
        F = T @ pre.Phi[0] @ T.T
    else:
        _, vj, pj = _predict(R0, v0, p0, bg, ba, pre, 0, g)
        F, _ = InvariantStep(10 * DT, g).transition(pre, 0, R0, vj, pj)
    assert np.abs(F - J).max() < 1e-7


def test_bias_first_order_correction():
    """Nominal state with a bias 2e-3 rad/s, 0.03 m/s^2 away from the linearisation point over 6
    intervals: first-order correction vs fresh integration, errors ~1e-10 rad, ~5e-7 m/s."""
    gy, ac, oi, R0, v0, p0 = _interval_data()
    bg, ba = np.array([1e-3, -2e-3, 5e-4]), np.array([0.02, -0.03, 0.01])
    pre = preintegrate(gy, ac, oi, DT, 10, bg, ba, PHONE)
    bg2, ba2 = bg + [2e-3, 1e-3, -1e-3], ba + 0.03
    R, v, p = R0, v0, p0
    for m in range(len(pre)):
        R, v, p = _predict(R, v, p, bg2, ba2, pre, m, gravity_w(G))
    Rr, vr, pr, _ = propagate_per_sample(R0, v0, p0, bg2, ba2, np.eye(15), gy, ac, DT, PHONE, omega_int=oi)
    assert np.abs(so3_log(R @ Rr.T)).max() < 1e-8
    assert np.abs(v - vr).max() < 5e-6 and np.abs(p - pr).max() < 5e-7


def test_covariance_stays_symmetric_psd_with_updates():
    seq, _ = _sim(2, 30.0, "phone")
    res = run_ekf(seq, _oracle(seq), ORACLE_CFG, log_full_cov=True)
    assert res.ok
    C = res.cov15
    assert np.abs(C - np.swapaxes(C, 1, 2)).max() < 1e-12
    ev = np.linalg.eigvalsh(C)
    assert ev.min() > -1e-12 * ev.max()


# ---------------------------------------------------------------------------------------------
# Measurement model


@pytest.mark.parametrize("pitch_deg", [0.0, 35.0, 75.0, -82.0])
def test_measurement_jacobian_matches_finite_differences(pitch_deg):
    """Full nonlinear h under the filter's error injection, additive (TLIO's H incl. H_psi) and
    invariant, at pitches up to 82 deg (tan = 7)."""
    R_i = Rotation.from_euler("ZYX", [2.3, np.radians(pitch_deg), -0.7]).as_matrix()
    p_i, p_j, T = np.array([3.0, -4.0, 1.0]), np.array([4.1, -3.2, 0.9]), 1.0

    def h_of(R, pi, pj):
        return measurement_model(R, pi, pj, T)[0]

    for invariant in (False, True):
        _, H, cp = measurement_model(R_i, p_i, p_j, T, invariant=invariant)
        assert cp == pytest.approx(np.cos(np.radians(pitch_deg)))
        ncol = H.shape[1]
        J = np.zeros((3, ncol))
        eps = 1e-7
        for c in range(ncol):
            out = []
            for sgn in (1.0, -1.0):
                x = np.zeros(12)
                x[c] = sgn * eps
                if invariant:  # [dth_i, xi_p_i, dth_j, xi_p_j]: p = Exp(dth) p_hat + xi (first order)
                    R = so3_exp(x[0:3]) @ R_i
                    pi = so3_exp(x[0:3]) @ p_i + x[3:6]
                    pj = so3_exp(x[6:9]) @ p_j + x[9:12]
                else:  # [dth_i, dp_i, dp_j]
                    R, pi, pj = so3_exp(x[0:3]) @ R_i, p_i + x[3:6], p_j + x[6:9]
                out.append(h_of(R, pi, pj))
            J[:, c] = (out[0] - out[1]) / (2 * eps)
        assert np.abs(H - J).max() < 1e-6 * max(1.0, np.abs(H).max())
        if invariant:  # a global yaw rotation is unobservable, whatever the estimate
            u = np.r_[0, 0, 1, 0, 0, 0, 0, 0, 1, 0, 0, 0]
            assert np.abs(H @ u).max() < 1e-12


def test_invariant_jacobian_helper():
    rng = np.random.default_rng(1)
    for _ in range(3):
        R_i = so3_exp(rng.normal(size=3))
        p_i, p_j = rng.normal(size=3) * 10, rng.normal(size=3) * 10
        _, H9, _ = measurement_model(R_i, p_i, p_j, 1.0)
        _, H12, _ = measurement_model(R_i, p_i, p_j, 1.0, invariant=True)
        np.testing.assert_allclose(invariant_jacobian(H9, p_i, p_j), H12, atol=1e-12)


def test_joseph_update_matches_filterpy():
    """filterpy's KalmanFilter.update (Joseph form) as an independent reference for one update of
    ErrorStateEkf.update: same P, H, R and residual give the same K, dx and P+ (z and Hx kept (k, 1),
    filterpy's shapes)."""
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(3)
    n, k = 27, 3
    A = rng.normal(size=(n, n))
    P = A @ A.T / n + 0.1 * np.eye(n)
    cols = np.array([15, 16, 17, 18, 19, 20, 24, 25, 26])
    Hs = rng.normal(size=(k, cols.size))
    R = np.diag([0.01, 0.02, 0.015])
    r = rng.normal(size=k) * 0.3
    x0 = InitialState(0.0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.eye(15))
    ekf = ErrorStateEkf(x0, n_slots=2, interval_s=0.05, g_w=gravity_w(G))
    ekf.P = P.copy()
    res = ekf.update(r, Hs, cols, R)
    assert res.outcome == Outcome.ACCEPTED
    dx, P_new, K, S, nis = res.dx, ekf.P, res.K, res.S, res.nis
    H = np.zeros((k, n))
    H[:, cols] = Hs
    kf = KalmanFilter(dim_x=n, dim_z=k)
    kf.x = np.zeros((n, 1))
    kf.P = P.copy()
    kf.H = H
    kf.R = R
    kf.update(r.reshape(k, 1))  # residual z - Hx with x = 0
    np.testing.assert_allclose(K, kf.K, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(dx, kf.x[:, 0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P_new, kf.P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(S, kf.S, rtol=1e-12)
    assert nis == pytest.approx((kf.y.T @ kf.SI @ kf.y).item())


def test_update_gates_and_injects():
    """A residual beyond the chi-square bound is gated (state and P untouched); an accepted one moves
    the nominal state by exactly K r, through inject (clones included)."""
    x0 = InitialState(0.0, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.eye(15) * 0.01)
    ekf = ErrorStateEkf(x0, n_slots=2, interval_s=0.05, g_w=gravity_w(G))
    ekf.clone(0)
    cols = np.array([3, 4, 5])  # a direct velocity measurement (a zero-velocity update)
    P_before = ekf.P.copy()
    out = ekf.update(np.array([5.0, 0.0, 0.0]), np.eye(3), cols, np.eye(3) * 1e-4, gate_chi2=CHI2_3DOF_99)
    assert out.outcome == Outcome.GATED and out.nis > CHI2_3DOF_99 and out.dx is None
    np.testing.assert_array_equal(ekf.P, P_before)
    np.testing.assert_array_equal(ekf.v, np.zeros(3))
    out = ekf.update(np.array([0.1, -0.2, 0.05]), np.eye(3), cols, np.eye(3) * 0.01, gate_chi2=CHI2_3DOF_99)
    assert out.outcome == Outcome.ACCEPTED
    np.testing.assert_allclose(ekf.v, out.dx[3:6])
    np.testing.assert_allclose(ekf.v, [0.05, -0.1, 0.025])  # equal prior and measurement variances
    np.testing.assert_allclose(ekf.P[3:6, 3:6], np.eye(3) * 0.005)


# ---------------------------------------------------------------------------------------------
# Consistency with the oracle


def _nees_runs(seeds, grade, cfg, duration=60.0, sigma=0.1, make_source=None):
    """Average NEES (position, yaw, tilt) over the runs and t >= 10 s, and the biases' convergence; each run's
    source ``make_source(seq, seed)``, by default the oracle of ``sigma``."""
    out = {"p": [], "yaw": [], "tilt": [], "bg0": [], "bg1": [], "ba0": [], "ba1": []}
    for seed in seeds:
        seq, truth = _sim_uncached(seed, duration, grade)
        rng = np.random.default_rng(1000 + seed)
        source = _oracle(seq, sigma, seed) if make_source is None else make_source(seq, seed)
        res = run_ekf(seq, source, cfg, init=_perturbed_init(seq, cfg, rng))
        assert res.ok, res.status
        Rt, _, pt, k = _truth_at(seq, res.t_s)
        ep = res.p_w_m - pt
        out["p"].append(np.einsum("ki,kij,kj->k", ep, np.linalg.inv(res.cov_p_m2), ep))
        dpsi = np.angle(np.exp(1j * (yaw_rad(res.R_wb) - yaw_rad(Rt))))
        out["yaw"].append(dpsi**2 / res.sigma_yaw_rad**2)
        eth = Rotation.from_matrix(Rt @ np.swapaxes(res.R_wb, 1, 2)).as_rotvec()[:, :2]
        out["tilt"].append(np.einsum("ki,kij,kj->k", eth, np.linalg.inv(res.cov_theta_rad2[:, :2, :2]), eth))
        bg, ba = truth.errors.gyro_bias_rad_s[k], truth.errors.acc_bias_m_s2[k]
        out["bg0"].append(np.linalg.norm(bg[0]))
        out["bg1"].append(np.linalg.norm(res.b_g_rad_s[-1] - bg[-1]))
        out["ba0"].append(np.linalg.norm(ba[0]))
        out["ba1"].append(np.linalg.norm(res.b_a_m_s2[-1] - ba[-1]))
    t = res.t_s
    anees = {key: np.mean(out[key], axis=0)[t >= 10.0].mean() for key in ("p", "yaw", "tilt")}
    conv = {key: float(np.mean(out[key + "1"]) / np.mean(out[key + "0"])) for key in ("bg", "ba")}
    return anees, conv


def _bounds(n_runs, dof):
    """Two-sided 95 % interval of the N-run average NEES at one time: N * NEES_avg ~ chi2(N dof).
    Averaging also over [10, 60] s only shrinks the spread, so these bounds are conservative."""
    lo, hi = chi2.ppf([0.025, 0.975], n_runs * dof) / n_runs
    return lo, hi


def test_consistency_phone_imu_without_scale_errors():
    """20 runs x 60 s, phone-grade simulator IMU (white noise, Gauss-Markov bias instability, bias
    random walk, turn-on biases) minus its scale-factor errors; filter preset 'phone', priors matched
    to the turn-on biases, initial state drawn from the prior, oracle 0.1 m/s, meas_cov_scale 1.
    Average NEES over runs and over t in [10, 60] s, against the 95 % bounds of the 20-run average.
    Measured (seeds 100-119): position 2.82 (3 dof), yaw 0.56 (1), tilt 1.68 (2); the slow test has
    120 runs. Biases: final error / initial error 0.15 (gyro), 0.075 (accel)."""
    n = 20
    anees, conv = _nees_runs(range(100, 100 + n), "phone_no_scale", ORACLE_CFG)
    for key, dof in (("p", 3), ("yaw", 1), ("tilt", 2)):
        lo, hi = _bounds(n, dof)
        assert lo < anees[key] < hi, (key, anees[key], (lo, hi))
    assert conv["bg"] < 0.3 and conv["ba"] < 0.2, conv


@pytest.mark.slow
def test_consistency_many_runs_and_phone_grade():
    """(a) 120 runs without scale-factor errors: measured position 3.26 (bounds 2.57-3.46), yaw 0.91
    (0.76-1.26), tilt 1.64 (2 expected: slightly pessimistic, the preset's white-noise densities are
    1.6-1.7x the simulated ones); gyro / accel bias errors shrink to 0.15 / 0.085 of the initial.
    The per-run NEES has heavier tails than chi-square (runs with a 3-sigma turn-on gyro bias keep a
    large unobservable yaw error for tens of seconds), so small subsets can fall outside; seeds 0-11
    give 4.6 for position.
    (b) 30 runs with the full phone grade, including its 0.5 % gyro / 0.3 % accel scale-factor errors,
    which the 15-state filter does not model. Measured: position 4.9, yaw 1.7, tilt ~13 (60 runs:
    4.4 / 1.7 / 13), accel bias error only halved: overconfident, mostly in tilt (a 0.3 % scale error
    is a ~0.03 m/s^2 orientation-dependent bias). Bound: within a factor 2 of nominal for position
    and yaw; (a) shows the same filter is consistent when the model holds."""
    n = 120
    anees, conv = _nees_runs(range(n), "phone_no_scale", ORACLE_CFG)
    for key, dof in (("p", 3), ("yaw", 1)):
        lo, hi = _bounds(n, dof)
        assert lo < anees[key] < hi, (key, anees[key], (lo, hi))
    assert anees["tilt"] < _bounds(n, 2)[1]
    assert conv["bg"] < 0.25 and conv["ba"] < 0.15, conv
    n = 30
    anees, conv = _nees_runs(range(n), "phone", ORACLE_CFG)
    assert 0.5 * 3 < anees["p"] < 2.0 * 3, anees
    assert 0.5 < anees["yaw"] < 2.0, anees
    assert conv["bg"] < 0.3 and conv["ba"] < 0.8, conv


# ---------------------------------------------------------------------------------------------
# Initialisation without ground truth


def test_rest_detection_and_static_levelling():
    """Every simulated sequence starts with 2-4 s of rest: detected, and the accelerometer levelling
    gives roll/pitch within 1 deg of the truth (phone grade: the error is the accel bias / g)."""
    for seed in (0, 4, 7):
        seq, truth = _sim(seed, 20.0, "phone")
        cfg = EkfConfig()
        n = initial_rest_samples(seq.imu.t_s, seq.imu.gyro_rad_s, seq.imu.acc_m_s2, cfg.rest_detection)
        assert 1.0 * 200 <= n <= seq.attrs["initial_rest_s"] * 200
        res = run_ekf(seq, _oracle(seq), replace(ORACLE_CFG, loop="open"), init="static")
        assert res.ok and res.init["rest_detected"]
        R_true = Rotation.from_quat(seq.gt.q_wb_xyzw[0]).as_matrix()
        R0 = res.R_wb[0]
        tilt = np.degrees(np.arccos(np.clip((R0.T @ [0, 0, 1]) @ (R_true.T @ [0, 0, 1]), -1, 1)))
        assert tilt < 1.0
        e_true = Rotation.from_matrix(R_true).as_euler("ZYX")
        e0 = Rotation.from_matrix(R0).as_euler("ZYX")
        assert np.degrees(np.abs(e0[1:] - e_true[1:])).max() < 1.0
        assert yaw_rad(R0) == pytest.approx(0.0, abs=1e-12)  # yaw is arbitrary: 0
        # gyro bias from the rest mean
        assert np.linalg.norm(res.b_g_rad_s[0] - truth.errors.gyro_bias_rad_s[0]) < 5e-4
        # the trajectory, aligned by the initial yaw (the oracle is yaw-frame invariant), follows the truth
        psi0 = yaw_rad(R_true)
        p_al = (rot_z(psi0) @ res.p_w_m.T).T + seq.gt.p_w_m[0]
        _, _, pt, _ = _truth_at(seq, res.t_s)
        assert np.linalg.norm(p_al - pt, axis=1).max() < 0.5


def test_device_init_takes_yaw_from_device_orientation():
    seq, _ = _sim(3, 15.0, "phone")
    res = run_ekf(seq, None, EkfConfig(), init="device")
    assert res.ok and res.init["method"] == "device"
    R_dev = Rotation.from_quat(seq.device_q_wb_xyzw[0]).as_matrix()
    assert yaw_rad(res.R_wb[0]) == pytest.approx(yaw_rad(R_dev), abs=1e-9)


def test_gt_init_velocity_from_finite_differences():
    seq, _ = _sim(3, 15.0, "phone")
    k = int(seq.attrs["initial_rest_s"] * 200) + 1000  # start while walking
    sub = _slice_seq(seq, k, len(seq.imu.t_s))
    no_v = sub.replace(gt=GroundTruth(sub.gt.t_s, sub.gt.p_w_m, sub.gt.q_wb_xyzw, None))
    res = run_ekf(no_v, None, EkfConfig(), progress=True)
    assert res.init["velocity_from"] == "finite differences of gt/p"
    np.testing.assert_allclose(res.v_w_m_s[0], sub.gt.v_w_m_s[0], atol=0.02)
    assert res.t_s[0] == pytest.approx(sub.imu.t_s[0])


def test_static_init_without_rest_falls_back():
    seq, _ = _sim(3, 20.0, "phone")
    k = int(seq.attrs["initial_rest_s"] * 200) + 200  # start while walking
    sub = _slice_seq(seq, k, len(seq.imu.t_s))
    res = run_ekf(sub, None, EkfConfig(), init="static")
    assert res.ok and not res.init["rest_detected"]
    assert res.sigma_v_m_s[0] == pytest.approx([1.0] * 3)


def _slice_seq(seq, a, b):
    gt = seq.gt
    return seq.replace(
        imu=ImuData(seq.imu.t_s[a:b], seq.imu.gyro_rad_s[a:b], seq.imu.acc_m_s2[a:b]),
        gt=GroundTruth(gt.t_s[a:b], gt.p_w_m[a:b], gt.q_wb_xyzw[a:b], gt.v_w_m_s[a:b]),
        device_q_wb_xyzw=seq.device_q_wb_xyzw[a:b],
    )


# ---------------------------------------------------------------------------------------------
# Network input (closed loop) and open loop


class _WindowRecorder:
    """A source that needs IMU windows: records them and answers like the oracle."""

    needs_imu = True

    def __init__(self, oracle):
        self.oracle = oracle
        self.windows = []
        self.t_i = []

    def __call__(self, t_i, t_j, imu_n):
        assert imu_n is not None and imu_n.dtype == np.float32 and imu_n.shape == (len(t_i), 6, 200)
        self.windows.append(imu_n)
        self.t_i.append(np.asarray(t_i))
        return self.oracle(t_i, t_j)


def _gt_window(seq, k, W=200):
    R = Rotation.from_quat(seq.gt.q_wb_xyzw[k : k + W]).as_matrix()
    RzT = rot_z(-yaw_rad(R[0]))
    return np.concatenate(
        [
            np.einsum("ij,wjk,wk->iw", RzT, R, seq.imu.gyro_rad_s[k : k + W]),
            np.einsum("ij,wjk,wk->iw", RzT, R, seq.imu.acc_m_s2[k : k + W]),
        ]
    )


def test_closed_loop_window_from_true_state_equals_ground_truth_window():
    seq, _ = _sim(0, 10.0, "ideal")
    oi = gyro_step_integrals(seq.imu.gyro_rad_s, DT)
    k = 600
    R_i = Rotation.from_quat(seq.gt.q_wb_xyzw[k]).as_matrix()
    w = build_closed_loop_window(
        seq.imu.gyro_rad_s[k : k + 200],
        seq.imu.acc_m_s2[k : k + 200],
        oi[k : k + 199],
        DT,
        R_i,
        np.zeros(3),
        np.zeros(3),
    )
    np.testing.assert_allclose(w, _gt_window(seq, k), atol=2e-5)  # float32 and integration error
    assert w[5].mean() == pytest.approx(G, abs=0.5)  # gravity kept


def test_training_window_equals_inference_windows_of_the_same_span():
    """The one network-frame builder: the training loader's window (no augmentation), the EKF's
    open-loop window (ground-truth orientation) and the closed-loop fast path from the true state all
    equal an independent einsum of the formula over the same 200 samples."""
    from lio.data.sequence import write_sequence
    from lio.data.windows import (
        Augmentation,
        WindowConfig,
        WindowDataset,
        network_frame_windows,
        orientations_at,
        world_frame_imu,
    )

    seq, _ = _sim(0, 10.0, "ideal")
    k = 600
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        f = write_sequence(seq, Path(tmp) / "s.h5")
        ds = WindowDataset([f], WindowConfig(stride_samples=10), Augmentation.none(), cache_dir=Path(tmp) / "c")
        train = ds[int(np.nonzero(ds.starts == k)[0][0])]["imu"]
    rot = orientations_at(seq, seq.imu.t_s, "gt")
    infer = network_frame_windows(
        world_frame_imu(rot, seq.imu.gyro_rad_s, seq.imu.acc_m_s2), yaw_rad(rot.as_matrix()), np.array([k]), 200
    )[0]
    np.testing.assert_array_equal(train, infer)
    np.testing.assert_allclose(infer, _gt_window(seq, k), atol=2e-5)  # float32
    oi = gyro_step_integrals(seq.imu.gyro_rad_s, DT)
    R_i = Rotation.from_quat(seq.gt.q_wb_xyzw[k]).as_matrix()
    fast = build_closed_loop_windows(
        seq.imu.gyro_rad_s, seq.imu.acc_m_s2, oi, DT, np.array([k]), 200, R_i, np.zeros(3), np.zeros(3)
    )[0]
    np.testing.assert_allclose(fast, infer, atol=2e-5)  # gyro integration error of the ideal IMU


def test_closed_loop_windows_use_filter_state_and_subtract_bias(monkeypatch):
    seq, _ = _sim(1, 12.0, "phone")
    rec = _WindowRecorder(_GridOracle(seq))
    res = run_ekf(seq, rec, replace(ORACLE_CFG, loop="closed", closed_loop_batch=1))
    assert res.ok and len(rec.windows) == res.counters["source_calls"] == res.counters["updates"]
    # the last window, built from the filter's clone i and biases, is close to the ground-truth one
    k = int(round(rec.t_i[-1][0] * 200))
    gtw = _gt_window(seq, k)
    assert np.abs(rec.windows[-1][0, 3:6] - gtw[3:6]).max() < 0.25  # accel: bias ~0.05 + attitude error
    assert np.abs(rec.windows[-1][0, 0:3] - gtw[0:3]).max() < 0.03  # gyro: bias ~3e-3 + attitude error
    # TLIO's variant (samples not bias-corrected) differs by exactly the rotated bias estimates
    rec2 = _WindowRecorder(_GridOracle(seq))
    monkeypatch.setattr(ekf_schedule, "WINDOW_SUBTRACT_BIAS", False)
    res2 = run_ekf(seq, rec2, replace(ORACLE_CFG, loop="closed", closed_loop_batch=1))
    np.testing.assert_allclose(res2.p_w_m, res.p_w_m)  # the oracle ignores the windows
    d = (rec2.windows[-1][0] - rec.windows[-1][0]).astype(float)
    b_g, b_a = res.b_g_rad_s[-2], res.b_a_m_s2[-2]  # the estimates when the last window was built
    np.testing.assert_allclose(np.linalg.norm(d[0:3], axis=0), np.linalg.norm(b_g), rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(d[3:6], axis=0), np.linalg.norm(b_a), rtol=1e-3, atol=1e-5)


def test_batched_window_builder_equals_the_single_window_integrator():
    """Each window of a batch (offsets into one union span) equals the same window built alone; the
    integrator itself is checked against ground truth by
    test_closed_loop_window_from_true_state_equals_ground_truth_window."""
    seq, _ = _sim(0, 10.0, "phone")
    g, a = seq.imu.gyro_rad_s, seq.imu.acc_m_s2
    oi = gyro_step_integrals(g, DT)
    k_starts = np.array([600, 610, 620, 790])
    R_i = so3_exp(np.array([[0.3, -0.2, 1.0], [0.1, 0.0, -2.0], [-0.2, 0.1, 0.5], [0.0, 0.3, 3.0]]))
    b_g, b_a = np.array([1e-3, -2e-3, 5e-4]), np.array([0.02, 0.01, -0.03])
    wins = build_closed_loop_windows(g, a, oi, DT, k_starts, 200, R_i, b_g, b_a)
    assert wins.shape == (4, 6, 200) and wins.dtype == np.float32
    for b, k in enumerate(k_starts):
        ref = build_closed_loop_window(g[k : k + 200], a[k : k + 200], oi[k : k + 199], DT, R_i[b], b_g, b_a)
        np.testing.assert_allclose(wins[b], ref, atol=2e-5)


def test_closed_loop_batching_matches_one_call_per_update():
    """20 windows per call (each from its clone i, biases as of the first update of the batch) vs one
    call per update: same requests, windows equal up to the corrections a batch does not see."""
    seq, _ = _sim(1, 12.0, "phone")
    one, batch = _WindowRecorder(_GridOracle(seq)), _WindowRecorder(_GridOracle(seq))
    r1 = run_ekf(seq, one, replace(ORACLE_CFG, loop="closed", closed_loop_batch=1))
    r20 = run_ekf(seq, batch, replace(ORACLE_CFG, loop="closed"))
    n_upd = r20.counters["updates"]
    assert r1.ok and r20.ok and n_upd == r1.counters["updates"]
    assert r20.counters["source_calls"] == math.ceil(n_upd / 20)
    np.testing.assert_allclose(r20.p_w_m, r1.p_w_m, atol=1e-9)  # the oracle ignores the windows: same draws
    w1, w20 = np.concatenate(one.windows), np.concatenate(batch.windows)
    np.testing.assert_allclose(np.concatenate(batch.t_i), np.concatenate(one.t_i))
    assert w20.shape == w1.shape
    d = np.abs(w20 - w1).max(axis=2)  # (updates, 6)
    # tilt corrections within 1 s, g x ~0.5 deg while the filter converges (measured 0.145 m/s^2) ...
    assert d[:, 3:6].max() < 0.25 and d[:, 0:3].max() < 0.01
    # ... and small once it has (windows starting after 8 s: measured <= 0.017 m/s^2)
    late = np.concatenate(batch.t_i) > 8.0
    assert late.sum() >= 60 and d[late, 3:6].max() < 0.035
    # capped at the 21 clones that exist: a larger request gives the same calls
    r99 = run_ekf(seq, _WindowRecorder(_GridOracle(seq)), replace(ORACLE_CFG, loop="closed", closed_loop_batch=99))
    assert r99.counters["source_calls"] == math.ceil(n_upd / 21)
    with pytest.raises(LioError, match="closed_loop_batch"):
        EkfConfig(closed_loop_batch=0)


def test_open_loop_batches_all_source_calls(monkeypatch):
    seq, _ = _sim(1, 12.0, "phone")
    rec = _WindowRecorder(_oracle(seq))
    monkeypatch.setattr(ekf_schedule, "SOURCE_BATCH", 100)
    cfg = replace(ORACLE_CFG, loop="open")
    res = run_ekf(seq, rec, cfg)
    assert res.ok
    n_upd = res.counters["updates"]
    assert res.counters["source_calls"] == math.ceil(n_upd / 100)
    wins = np.concatenate(rec.windows)
    k0 = int(round(rec.t_i[0][0] * 200))
    np.testing.assert_allclose(wins[0], _gt_window(seq, k0), atol=1e-4)  # from ground-truth orientation
    rec_d = _WindowRecorder(_oracle(seq))
    assert run_ekf(seq, rec_d, replace(cfg, open_loop_orientation="device")).ok
    # the device orientation (game-rotation-vector-like) differs from the truth by ~0.3 deg tilt + yaw drift
    d = np.concatenate(rec_d.windows)[0] - wins[0]
    assert 1e-4 < np.abs(d[3:6]).max() < 0.2


def test_closed_and_open_loop_agree_for_the_oracle():
    seq, _ = _sim(5, 20.0, "phone")
    a = run_ekf(seq, _GridOracle(seq, seed=4), replace(ORACLE_CFG, loop="closed"))
    b = run_ekf(seq, _oracle(seq, seed=4), replace(ORACLE_CFG, loop="open"))
    np.testing.assert_allclose(a.p_w_m, b.p_w_m, atol=1e-9)  # same requests, same noise draws


# ---------------------------------------------------------------------------------------------
# Robustness


class _Corrupt:
    """Wraps a source: NaN output for requests whose t_i lies in ``nan_at``."""

    needs_imu = False

    def __init__(self, inner, nan_at=(), const=None):
        self.inner, self.nan_at, self.const = inner, nan_at, const

    def __call__(self, t_i, t_j, imu_n=None):
        z, cov = self.inner(t_i, t_j)
        for a, b in self.nan_at:
            bad = (t_i >= a) & (t_i < b)
            z[bad] = np.nan
        if self.const is not None:
            z[:] = self.const
        return z, cov


def test_nan_in_imu_and_source_is_skipped_and_counted():
    seq, _ = _sim(6, 30.0, "phone")
    gyro, acc = seq.imu.gyro_rad_s.copy(), seq.imu.acc_m_s2.copy()
    gyro[1000] = np.nan  # one sample: interpolated
    acc[2000:2003] = np.inf  # a short run: interpolated
    gyro[3000:3030] = np.nan  # 150 ms: a gap (constant-velocity model, inflated noise)
    bad = seq.replace(imu=ImuData(seq.imu.t_s, gyro, acc))
    src = _Corrupt(_oracle(seq), nan_at=[(12.0, 12.5)])
    res = run_ekf(bad, src, ORACLE_CFG)
    assert res.ok, res.status
    c = res.counters
    assert c["imu_nonfinite"] == 1 + 3 + 30 and c["imu_interpolated"] == 4 and c["imu_gaps"] == 1
    assert c["skipped_nonfinite"] == 10 and c["skipped_gap"] == 23  # clone j at samples 3000..3220
    assert np.all(np.isnan(res.updates.nis[res.updates.outcome == 2]))
    i0, i1 = np.searchsorted(res.t_s, [14.99, 15.21])
    assert res.sigma_yaw_rad[i1] > res.sigma_yaw_rad[i0] + np.radians(2)  # heading lost in the gap
    _, _, pt, _ = _truth_at(seq, res.t_s)
    assert np.linalg.norm(res.p_w_m[-1] - pt[-1]) < 3 * np.linalg.norm(res.sigma_p_m[-1])


def test_two_second_gap_in_imu_time():
    """2 s of samples missing: the intervals across are propagated at constant velocity with inflated
    noise, updates whose window touches the gap are skipped, and the filter recovers afterwards."""
    seq, _ = _sim(4, 40.0, "phone")
    keep = np.ones(len(seq.imu.t_s), dtype=bool)
    keep[4000:4400] = False  # 20.0 .. 22.0 s
    gap = seq.replace(imu=ImuData(seq.imu.t_s[keep], seq.imu.gyro_rad_s[keep], seq.imu.acc_m_s2[keep]))
    res = run_ekf(gap, _oracle(seq), ORACLE_CFG)
    assert res.ok, res.status
    c = res.counters
    assert c["imu_missing"] == 400 and c["imu_gaps"] == 1 and c["gap_intervals"] == 41
    assert 40 <= c["skipped_gap"] <= 62
    i_before, i_after = np.searchsorted(res.t_s, [19.9, 22.1])
    assert res.sigma_p_m[i_after].max() > 3 * res.sigma_p_m[i_before].max()  # honest uncertainty growth
    assert res.sigma_yaw_rad[i_after] > res.sigma_yaw_rad[i_before] + np.radians(10)
    _, vt, pt, _ = _truth_at(seq, res.t_s)
    # speed recovered from the updates (the world-frame heading after the gap is off by the yaw error
    # accumulated in it, which no velocity measurement can observe)
    assert abs(np.linalg.norm(res.v_w_m_s[-1]) - np.linalg.norm(vt[-1])) < 0.2
    # the canonical attribute form: gap interval listed in attrs, samples inside interpolated
    flagged = seq.replace(attrs={**seq.attrs, "imu_gaps_s": "[[20.0, 22.0]]"})
    res2 = run_ekf(flagged, _oracle(seq), ORACLE_CFG)
    assert res2.ok and res2.counters["imu_flagged_gap"] == 399 and res2.counters["gap_intervals"] == 40


def test_long_gap_resets_velocity():
    seq, _ = _sim(4, 45.0, "phone")
    keep = np.ones(len(seq.imu.t_s), dtype=bool)
    keep[4000:6600] = False  # 13 s
    gap = seq.replace(imu=ImuData(seq.imu.t_s[keep], seq.imu.gyro_rad_s[keep], seq.imu.acc_m_s2[keep]))
    res = run_ekf(gap, _oracle(seq), ORACLE_CFG)
    assert res.ok and res.counters["velocity_resets"] == 1


def test_broken_source_triggers_gating_or_divergence_not_an_exception():
    seq, _ = _sim(2, 40.0, "phone")
    # huge wrong velocities from the start: accepted during the start delay -> |v| absurd -> diverged
    res = run_ekf(seq, _Corrupt(_oracle(seq), const=[300.0, 0.0, 0.0]), ORACLE_CFG)
    assert res.status.status is Status.DIVERGED and res.status.detail.startswith("at t=")
    assert "exceeds" in res.status.detail
    assert res.t_s[-1] < 40.0 and res.t_s.shape[0] == res.p_w_m.shape[0]
    # gating from the first update: wrong measurements are rejected; the recovery window lets some in,
    # and the NIS streak or |v| check ends the run with a status, not an exception
    cfg = replace(ORACLE_CFG, gate_start_delay_s=0.0)
    res = run_ekf(seq, _Corrupt(_oracle(seq), const=[8.0, 5.0, 0.0]), cfg)
    assert res.counters["gated"] > 0 and res.counters["gate_recoveries"] > 0
    assert res.ok or res.status.status is Status.DIVERGED
    # random garbage of moderate size: everything gated or diverged, never a crash
    rng = np.random.default_rng(0)

    class Noisy:
        needs_imu = False

        def __call__(self, t_i, t_j, imu_n=None):
            return rng.normal(0, 20, (len(t_i), 3)), np.broadcast_to(1e-4 * np.eye(3), (len(t_i), 3, 3)).copy()

    res = run_ekf(seq, Noisy(), cfg)
    assert res.counters["gated"] > 0
    assert res.ok or res.status.status is Status.DIVERGED
    outcomes = res.updates.outcome
    assert np.all(res.updates.accepted == (outcomes == 0))
    assert np.all(res.updates.nis[res.updates.outcome == 1] > CHI2_3DOF_99)


def test_source_with_wrong_shapes_is_a_clear_error():
    seq, _ = _sim(2, 5.0, "phone")

    class Bad:
        needs_imu = False

        def __call__(self, t_i, t_j, imu_n=None):
            return np.zeros(3), np.zeros((3, 3))

    with pytest.raises(LioError, match="source returned z of shape"):
        run_ekf(seq, Bad(), EkfConfig())


# ---------------------------------------------------------------------------------------------
# Configuration and result


def test_config_from_dict_and_validation():
    cfg = from_dict(
        EkfConfig,
        {"imu": {"noise": "consumer"}, "meas_cov_scale": 1, "loop": "open", "init": {"b_g_rad_s": [0.0, 0.001, 0.0]}},
    )
    assert cfg.meas_cov_scale == 1.0 and cfg.init.b_g_rad_s == (0.0, 0.001, 0.0)
    assert cfg.noise == IMU_NOISE_PRESETS["consumer"]
    with pytest.raises(LioError, match="noise: unknown preset"):
        EkfConfig(imu=ImuConfig(noise="nope"))
    with pytest.raises(LioError, match="loop"):
        from_dict(EkfConfig, {"loop": "sideways"})
    with pytest.raises(LioError, match="update_rate_hz"):
        run_ekf(_sim(2, 5.0, "phone")[0], None, EkfConfig(update_rate_hz=30.0))


def test_result_arrays_and_update_log():
    seq, _ = _sim(6, 20.0, "phone")
    res = run_ekf(seq, _oracle(seq), ORACLE_CFG)
    K = res.t_s.shape[0]
    assert K == 401 and np.allclose(np.diff(res.t_s), 0.05)
    for a in (res.p_w_m, res.v_w_m_s, res.b_g_rad_s, res.b_a_m_s2, res.sigma_p_m):
        assert a.shape == (K, 3)
    assert res.q_wb_xyzw.shape == (K, 4) and res.sigma_yaw_rad.shape == (K,)
    u = res.updates
    U = u.t_s.shape[0]
    assert U == K - 20 and res.counters["updates"] == U
    assert u.S.shape == (U, 3, 3) and u.z.shape == (U, 3) and u.accepted.dtype == bool
    np.testing.assert_allclose(u.t_s - u.t_i_s, 1.0)
    np.testing.assert_allclose(u.innovation, u.z - u.h)
    acc = u.accepted
    assert acc.mean() > 0.95
    assert 2.0 < np.mean(u.nis[acc]) < 4.0  # NIS of 3-dof measurements
    assert res.realtime_factor > 1.0 and res.wall_s > 0


# ---------------------------------------------------------------------------------------------
# Zero-velocity updates (filter/zupt.py; docs/architecture.md, section Zero-velocity updates)

#: The simulator's phone at rest gives a SHOE statistic of 30-160 (default sigmas); walking >= 2e3.
SIM_ZUPT = ZuptConfig(mode="on", threshold=1.0e3)


def test_zupt_holds_the_velocity_at_stops_and_is_logged():
    """Seed 3, 120 s, two stops: the largest velocity error inside the stops (0.5 s margins) is 0.10 /
    0.036 / 0.020 m/s with the oracle alone and 3-5 mm/s with ZUPTs; one log row per stance clone."""
    seq, _ = _sim_uncached(3, 120.0, "phone_no_scale")
    src = _oracle(seq)
    on = run_ekf(seq, src, replace(ORACLE_CFG, zupt=SIM_ZUPT))
    off = run_ekf(seq, _oracle(seq), replace(ORACLE_CFG, zupt=replace(SIM_ZUPT, mode="off")))
    assert on.ok and off.ok and off.zupt is None and off.counters["zupt_updates"] == 0
    k = np.rint(on.t_s * seq.imu_rate_hz).astype(int)
    for _, t0, t1, *_ in (s for s in seq.attrs["segments"] if s[0] == "stand"):
        sel = (on.t_s > max(t0, 0.0) + 0.5) & (on.t_s < t1 - 0.5)
        assert np.abs(on.v_w_m_s[sel] - seq.gt.v_w_m_s[k[sel]]).max() < 0.01
    c, z = on.counters, on.zupt
    assert z is not None and c["zupt_updates"] == z.t_s.shape[0] > 200
    assert c["zupt_accepted"] == int(z.accepted.sum()) and c["zupt_accepted"] + c["zupt_gated"] == c["zupt_updates"]
    stance = detect_stance(prepare_imu(seq), SIM_ZUPT)
    assert np.all(stance[np.rint(z.t_s * seq.imu_rate_hz).astype(int)])


def test_zupt_keeps_the_filter_consistent():
    """The 20-run NEES test above with ZUPTs at the initial rest and the stops: measured position 2.93,
    yaw 0.51, tilt 1.53 (without: 2.82 / 0.56 / 1.68). Without gating from the start, the slow
    motion as the initial rest ends is taken for stance and position NEES reaches 24."""
    n = 20
    anees, conv = _nees_runs(range(100, 100 + n), "phone_no_scale", replace(ORACLE_CFG, zupt=SIM_ZUPT))
    for key, dof in (("p", 3), ("yaw", 1), ("tilt", 2)):
        lo, hi = _bounds(n, dof)
        assert lo < anees[key] < hi, (key, anees[key], (lo, hi))
    assert conv["bg"] < 0.3 and conv["ba"] < 0.2, conv


def test_zupt_does_not_cost_accuracy_on_walks_with_stops():
    """Seeds 0-9, 120 s, oracle 0.1 m/s: ATE with / without ZUPTs, measured median 0.80 / 0.82 m, mean
    0.91 / 0.84 m (7 of 10 better; seed 3 2.58 vs 1.38 m: the heading, which no ZUPT observes, drifts
    differently). Bounds: median not worse, mean within 15 %."""
    ate = {"on": [], "off": []}
    for seed in range(10):
        seq, _ = _sim(seed, 120.0, "phone_no_scale")
        for mode in ate:
            r = run_ekf(seq, _oracle(seq), replace(ORACLE_CFG, zupt=replace(SIM_ZUPT, mode=mode)))
            ate[mode].append(score_trajectory(r.t_s, r.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"])
    assert np.median(ate["on"]) <= np.median(ate["off"]), ate
    assert np.mean(ate["on"]) < 1.15 * np.mean(ate["off"]), ate


def test_gt_init_takes_the_gyro_bias_from_an_initial_rest():
    """``init: gt`` on a walk that starts at rest: the gyro bias is the rest's mean gyro (a 3 deg/s
    turn-on bias the prior alone would not admit), with the rest's sigma; ``bias_from_rest: false``
    keeps the configured prior."""
    from dataclasses import replace

    from filter.frontend import initial_state, prepare_imu

    seq, _ = _sim(0, 20.0, "ideal")
    bias = np.radians([0.5, -1.0, 3.0])
    biased = replace(seq, imu=replace(seq.imu, gyro_rad_s=seq.imu.gyro_rad_s + bias))
    cfg = EkfConfig(imu=ImuConfig(noise="phone"))
    imu = prepare_imu(biased, cfg.imu)
    st = initial_state(biased, imu, "gt", cfg.init, cfg.imu)
    assert st.info["rest_detected"] and st.info["rest_s"] > 0.5
    np.testing.assert_allclose(st.b_g_rad_s, bias, atol=2e-3)
    assert np.sqrt(st.P[9, 9]) < cfg.init.sigma_b_g_rad_s
    off = initial_state(biased, imu, "gt", replace(cfg.init, bias_from_rest=False), cfg.imu)
    np.testing.assert_array_equal(off.b_g_rad_s, np.zeros(3))
    assert np.sqrt(off.P[9, 9]) == pytest.approx(cfg.init.sigma_b_g_rad_s)
