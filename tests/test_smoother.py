"""The gtsam factor-graph smoother: Jacobians, conventions, accuracy on simulated walks, robustness."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from filter.frontend import ImuConfig  # noqa: E402
from filter.noise import ImuNoise  # noqa: E402
from filter.smoother import (  # noqa: E402
    SmootherConfig,
    SmootherResult,
    network_error_and_jacobians,
    network_factor,
    run_smoother,
)
from filter.smoother.config import MARGINALS_EVERY  # noqa: E402
from filter.sources import OracleSource  # noqa: E402
from lio.config import from_dict  # noqa: E402
from lio.data.imu_model import IMU_GRADES  # noqa: E402
from lio.data.sequence import ImuData  # noqa: E402
from lio.data.simulator import simulate_sequence_with_truth  # noqa: E402
from lio.errors import LioError  # noqa: E402
from lio.geometry import Rotation, interpolate_positions, interpolate_rotations, rot_z, yaw_rad  # noqa: E402
from lio.metrics import score_trajectory  # noqa: E402
from lio.network_only import source_only_trajectory  # noqa: E402
from lio.status import OK, RunStatus, Status  # noqa: E402

SIGMA = 0.1  # oracle noise, m/s


# ------------------------------------------------------------------ fixtures (shared, module scope)


@pytest.fixture(scope="module")
def walk():
    """60 s phone-grade pedestrian (seed 3), with its truth."""
    return simulate_sequence_with_truth("walk", 60.0, 3, "phone")


def _oracle(seq, sigma=SIGMA, seed=0):
    return OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma, seed=seed)


@pytest.fixture(scope="module")
def batch_result(walk):
    seq, _ = walk
    return run_smoother(seq, _oracle(seq), SmootherConfig(marginals=True), mode="batch")


@pytest.fixture(scope="module")
def fixed_lag_result(walk):
    seq, _ = walk
    return run_smoother(seq, _oracle(seq), SmootherConfig(), mode="fixed_lag")


def _ate(res, seq):
    return score_trajectory(res.t_s, res.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]


def _oracle_only_ate(seq, sigma=SIGMA, seed=0):
    """The network-only protocol: integrate 1 s mean velocities (true yaw) every 1 s."""
    return _ate(source_only_trajectory(seq, _oracle(seq, sigma, seed)), seq)


def _failing(message: str):
    """A stand-in for a gtsam step that raises ``RuntimeError(message)`` whatever it is given."""

    def fail(*args, **kwargs):
        raise RuntimeError(message)

    return fail


# ------------------------------------------------------------------ conventions and Jacobians


def _random_pose(rng):
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    return gtsam.Pose3(gtsam.Rot3(R), rng.normal(size=3) * 3.0)


def test_pose3_retract_convention():
    """gtsam's Pose3 retract: R <- R Exp(dtheta), t <- t + R dt (first order), tangent [rot, trans]."""
    rng = np.random.default_rng(0)
    P = _random_pose(rng)
    R, t = P.rotation().matrix(), P.translation()
    d = rng.normal(size=6) * 1e-4
    Q = P.retract(d)
    np.testing.assert_allclose(Q.rotation().matrix(), R @ Rotation.from_rotvec(d[:3]).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(Q.translation(), t + R @ d[3:], atol=1e-7)  # second-order terms only
    np.testing.assert_allclose(P.localCoordinates(Q), d, atol=1e-10)
    # a pure rotation perturbation leaves the translation alone
    np.testing.assert_allclose(P.retract(np.r_[d[:3], 0, 0, 0]).translation(), t, atol=1e-14)


def _numerical_jacobians(Pi, Pj, z, T, eps=1e-6):
    def err(a, b):
        return network_error_and_jacobians(
            a.rotation().matrix(), a.translation(), b.rotation().matrix(), b.translation(), z, T, want_jacobians=False
        )[0]

    J_i, J_j = np.zeros((3, 6)), np.zeros((3, 6))
    for c in range(6):
        d = np.zeros(6)
        d[c] = eps
        J_i[:, c] = (err(Pi.retract(d), Pj) - err(Pi.retract(-d), Pj)) / (2 * eps)
        J_j[:, c] = (err(Pi, Pj.retract(d)) - err(Pi, Pj.retract(-d))) / (2 * eps)
    return J_i, J_j


def test_network_jacobians_match_numerical_differentiation():
    rng = np.random.default_rng(1)
    for _ in range(20):
        Pi, Pj = _random_pose(rng), _random_pose(rng)
        z, T = rng.normal(size=3), float(rng.uniform(0.5, 1.5))
        err, J_i, J_j = network_error_and_jacobians(
            Pi.rotation().matrix(), Pi.translation(), Pj.rotation().matrix(), Pj.translation(), z, T
        )
        psi = yaw_rad(Pi.rotation().matrix())
        np.testing.assert_allclose(err, rot_z(psi).T @ (Pj.translation() - Pi.translation()) / T - z, atol=1e-12)
        N_i, N_j = _numerical_jacobians(Pi, Pj, z, T)
        np.testing.assert_allclose(J_i, N_i, atol=1e-6)
        np.testing.assert_allclose(J_j, N_j, atol=1e-6)
        assert np.all(J_j[:, :3] == 0)  # h does not depend on R_j


def test_custom_factor_linearizes_with_the_analytic_jacobians():
    """Through gtsam: the CustomFactor's whitened Jacobian equals L^-1 J for a full covariance."""
    rng = np.random.default_rng(2)
    Pi, Pj = _random_pose(rng), _random_pose(rng)
    z, T = rng.normal(size=3), 1.0
    A = rng.normal(size=(3, 3))
    cov = A @ A.T + 0.1 * np.eye(3)
    f = network_factor(1, 2, z, T, gtsam.noiseModel.Gaussian.Covariance(cov))
    v = gtsam.Values()
    v.insert(1, Pi)
    v.insert(2, Pj)
    jf = f.linearize(v)
    Aw, bw = jf.jacobian()
    N_i, N_j = _numerical_jacobians(Pi, Pj, z, T)
    err = network_error_and_jacobians(
        Pi.rotation().matrix(), Pi.translation(), Pj.rotation().matrix(), Pj.translation(), z, T, want_jacobians=False
    )[0]
    W = np.linalg.inv(np.linalg.cholesky(cov))  # whitening: any square root gives the same A^T A
    np.testing.assert_allclose(Aw.T @ Aw, np.hstack([N_i, N_j]).T @ W.T @ W @ np.hstack([N_i, N_j]), atol=1e-5)
    np.testing.assert_allclose(f.error(v), 0.5 * err @ np.linalg.solve(cov, err), rtol=1e-10)
    np.testing.assert_allclose(bw @ bw, err @ np.linalg.solve(cov, err), rtol=1e-8)


def test_yaw_singularity_gives_finite_jacobians():
    R = Rotation.from_euler("y", -np.pi / 2).as_matrix()  # body x axis points straight up
    err, J_i, J_j = network_error_and_jacobians(R, np.zeros(3), np.eye(3), np.ones(3), np.zeros(3), 1.0)
    assert np.all(np.isfinite(err)) and np.all(np.isfinite(J_i)) and np.all(np.isfinite(J_j))


def test_config_validation():
    with pytest.raises(LioError, match="keyframe_dt_s"):
        SmootherConfig(keyframe_dt_s=0.5)
    with pytest.raises(LioError, match="multiple"):
        SmootherConfig(keyframe_dt_s=0.15)
    with pytest.raises(LioError, match="lag_s"):
        SmootherConfig(lag_s=1.0)
    with pytest.raises(LioError, match="imu.noise"):
        from_dict(SmootherConfig, {"imu": {"noise": "nope"}})
    with pytest.raises(LioError, match="init_chunk_s"):
        SmootherConfig(init_chunk_s=0.5)
    assert SmootherConfig(init_chunk_s=0.0).init_chunk_s == 0.0  # 0 = single-pass initial guess
    assert SmootherConfig(keyframe_dt_s=0.05, meas_rate_hz=20).meas_stride_keyframes == 1
    assert SmootherConfig(meas_rate_hz=5).meas_stride_keyframes == 2


def test_yaml_sections_imu_and_init():
    """The shared ``imu`` / ``init`` sections (the EKF's keys); a partial ``init`` keeps the smoother's defaults."""
    cfg = from_dict(
        SmootherConfig, {"imu": {"noise": "consumer"}, "init": {"sigma_p_m": 0.5}, "max_gap_s": 0.3}, where="smoother"
    )
    assert cfg.noise == ImuConfig(noise="consumer").densities and cfg.max_gap_s == 0.3
    assert cfg.init.sigma_p_m == 0.5 and cfg.init.sigma_b_g_rad_s == SmootherConfig().init.sigma_b_g_rad_s
    with pytest.raises(LioError, match="smoother.init.prior_pos_sigma_m"):
        from_dict(SmootherConfig, {"init": {"prior_pos_sigma_m": 0.1}}, where="smoother")


def test_prior_covariance_is_in_gtsams_body_tangent():
    """The additive world-frame errors ``R = Exp(dtheta_w) R_hat``, ``p = p_hat + dp_w`` mapped to gtsam's
    Pose3 tangent (checked with gtsam's own localCoordinates), velocity and ConstantBias ``[acc, gyro]``."""
    from filter.frontend import InitialState
    from filter.smoother.graph import _prior_covariance

    rng = np.random.default_rng(3)
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    p = rng.normal(size=3)
    pose = gtsam.Pose3(gtsam.Rot3(R), p)
    A = rng.normal(size=(15, 15))
    P = A @ A.T
    C = _prior_covariance(InitialState(0.0, R, np.zeros(3), p, np.zeros(3), np.zeros(3), P))
    # M: gtsam tangent [dtheta_b, dp_b, dv, db_a, db_g] per additive error [dtheta_w, dv, dp_w, db_g, db_a]
    M = np.zeros((15, 15))
    for c in range(15):
        e = np.zeros(15)
        e[c] = 1e-6
        q = gtsam.Pose3(gtsam.Rot3(Rotation.from_rotvec(e[:3]).as_matrix() @ R), p + e[6:9])
        M[:, c] = np.concatenate([pose.localCoordinates(q), e[3:6], e[12:15], e[9:12]]) / 1e-6
    np.testing.assert_allclose(C, M @ P @ M.T, rtol=1e-5, atol=1e-5 * np.abs(P).max())


# ------------------------------------------------------------------ accuracy on a simulated walk


def test_batch_is_accurate_and_beats_oracle_only(walk, batch_result):
    seq, _ = walk
    r = batch_result
    assert r.status == OK, r.status
    assert r.counters["net_factors"] == r.counters["meas_requested"] > 500
    assert r.counters["keyframes"] == 601 and r.t_s[1] - r.t_s[0] == pytest.approx(0.1)
    ate = _ate(r, seq)
    ate_oracle = _oracle_only_ate(seq)
    # measured: smoother 0.44 m, oracle-only 1.26 m on this 74 m, 60 s walk
    assert ate < 0.7
    assert ate < 0.6 * ate_oracle
    assert r.final_error < 1e-3 * r.initial_error
    np.testing.assert_allclose(np.linalg.norm(r.q_wb_xyzw, axis=1), 1.0, atol=1e-9)


def test_batch_marginals(batch_result):
    r = batch_result
    q = np.isfinite(r.yaw_sigma_rad)
    assert q.sum() == len(range(0, r.t_s.shape[0], 10))
    assert r.yaw_sigma_rad[0] == pytest.approx(SmootherConfig().init.sigma_yaw_rad, rel=0.05)
    assert np.all(np.diff(r.yaw_sigma_rad[q]) > -1e-6)  # yaw uncertainty only grows
    assert r.p_sigma_m[0].max() < 0.02 and 0.1 < r.p_sigma_m[q][-1].max() < 3.0


def test_fixed_lag_is_close_to_batch(walk, batch_result, fixed_lag_result):
    seq, _ = walk
    r = fixed_lag_result
    assert r.status == OK, r.status
    ate_b, ate_f = _ate(batch_result, seq), _ate(r, seq)
    ate_lag = score_trajectory(r.t_s, r.p_lagged_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]
    assert ate_f < 1.3 * ate_b + 0.05
    assert ate_lag < 1.3 * ate_b + 0.05
    gap = np.sqrt(np.mean(np.sum((r.p_lagged_w_m - batch_result.p_w_m) ** 2, axis=1)))
    assert gap < 0.3  # RMS distance between the lagged and the batch trajectories


def test_ideal_imu_reproduces_truth():
    """Noise-free IMU, a tight IMU noise model (1/10 of the phone preset) and a 1 mm/s oracle."""
    seq, _ = simulate_sequence_with_truth("ideal", 30.0, 4, "ideal")
    cfg = SmootherConfig(imu=ImuConfig(noise=ImuNoise(2e-5, 2.5e-4, 1e-6, 2e-5)))
    r = run_smoother(seq, _oracle(seq, sigma=1e-3), cfg, mode="batch")
    assert r.status == OK
    assert _ate(r, seq) < 0.02  # measured 4 mm over a 33 m walk
    R_gt = interpolate_rotations(r.t_s, seq.gt.t_s, seq.gt.q_wb_xyzw)
    ang = (Rotation.from_quat(r.q_wb_xyzw) * R_gt.inv()).magnitude()
    assert np.degrees(ang.max()) < 0.1  # measured 0.017 deg
    v_gt = interpolate_positions(r.t_s, seq.gt.t_s, seq.gt.v_w_m_s)
    assert np.sqrt(np.mean(np.sum((r.v_w_m_s - v_gt) ** 2, axis=1))) < 0.02
    assert np.abs(r.b_g).max() < 1e-4 and np.abs(r.b_a).max() < 0.01


def test_imu_factor_rotation_matches_the_truth():
    """The IMU factors' preintegrated rotation over each keyframe interval (ideal IMU, zero bias)
    against the simulator's true relative rotation ``R_i^T R_j``: strapdown's cubic rule + coning
    (measured median 1.7e-8 rad, max 1.9e-6 rad per 0.1 s; the midpoint rule: 4.8e-6, 1.3e-5)."""
    from filter.smoother.graph import _GraphBuilder
    from filter.smoother.prepare import _prepare
    from lio.geometry import so3_log

    seq, _ = simulate_sequence_with_truth("ideal", 20.0, 4, "ideal")
    cfg = SmootherConfig()
    prep = _prepare(seq, cfg, "gt")
    gb = _GraphBuilder(prep, cfg)
    R = interpolate_rotations(prep.t_kf, seq.gt.t_s, seq.gt.q_wb_xyzw).as_matrix()
    zero = gtsam.imuBias.ConstantBias()
    err = np.array(
        [
            np.linalg.norm(so3_log(gb.pim(k, zero).deltaRij().matrix().T @ R[k].T @ R[k + 1]))
            for k in range(prep.kf.shape[0] - 1)
        ]
    )
    assert np.median(err) < 1e-7 and err.max() < 1e-5


def test_biases_move_toward_the_true_ones():
    model = dataclasses.replace(
        IMU_GRADES["phone"],
        gyro_scale_error_sigma=0.0,
        acc_scale_error_sigma=0.0,
        gyro_turn_on_bias_sigma_rad_s=0.01,
        acc_turn_on_bias_sigma_m_s2=0.2,
    )
    seq, truth = simulate_sequence_with_truth("bias", 60.0, 5, model)
    cfg = SmootherConfig(
        init=dataclasses.replace(SmootherConfig().init, bias_from_rest=False, sigma_b_g_rad_s=0.05, sigma_b_a_m_s2=0.5)
    )
    r = run_smoother(seq, _oracle(seq), cfg, mode="batch")
    assert r.status == OK
    k = np.searchsorted(seq.imu.t_s, r.t_s)
    bg, ba = truth.errors.gyro_bias_rad_s[k], truth.errors.acc_bias_m_s2[k]
    # start from zero; measured: gyro 0.0126 -> 0.0006 rad/s, acc 0.42 -> 0.006 m/s^2 (60 s)
    assert np.median(np.linalg.norm(r.b_g - bg, axis=1)) < 0.2 * np.linalg.norm(bg[0])
    assert np.median(np.linalg.norm(r.b_a - ba, axis=1)) < 0.2 * np.linalg.norm(ba[0])


def _crop_start(seq, t0_s):
    """Drop the first ``t0_s`` seconds (the initial rest): the sequence starts in motion."""
    i = int(np.searchsorted(seq.imu.t_s, seq.imu.t_s[0] + t0_s))
    gt = seq.gt
    m = int(np.searchsorted(gt.t_s, seq.imu.t_s[i] - 1e-9))
    return seq.replace(
        imu=ImuData(seq.imu.t_s[i:], seq.imu.gyro_rad_s[i:], seq.imu.acc_m_s2[i:]),
        gt=dataclasses.replace(
            gt,
            t_s=gt.t_s[m:],
            p_w_m=gt.p_w_m[m:],
            q_wb_xyzw=gt.q_wb_xyzw[m:],
            v_w_m_s=None if gt.v_w_m_s is None else gt.v_w_m_s[m:],
        ),
    )


def test_start_in_motion_with_a_large_gyro_bias_needs_the_chunked_initialisation():
    """The EuRoC failure in miniature: no initial rest (so the gyro-bias prior is 0 +- 0.01 rad/s)
    and a 0.07 rad/s turn-on bias. The single-pass guess integrates the gyro over the whole
    sequence with a zero bias (attitude radians off by the end) and LM stops at max_iterations;
    solving chunk by chunk re-seeds the attitude with the estimated bias."""
    model = dataclasses.replace(IMU_GRADES["phone"], gyro_turn_on_bias_sigma_rad_s=0.05)
    seq, truth = simulate_sequence_with_truth("bias", 40.0, 6, model)
    seq = _crop_start(seq, 5.0)
    assert np.linalg.norm(truth.errors.gyro_bias_rad_s[0]) > 0.06
    phone = ImuConfig(noise="phone")  # the scenario of the preset (with the simulator's exact noise both pass)
    old = run_smoother(seq, _oracle(seq), SmootherConfig(imu=phone, init_chunk_s=0.0), mode="batch")
    new = run_smoother(seq, _oracle(seq), SmootherConfig(imu=phone), mode="batch")
    assert new.counters["initial_rest_detected"] == 0 and new.counters["init_chunked"] == 1
    assert old.counters["init_chunked"] == 0
    # measured: single pass max_iterations, ATE 3.2 m; chunked ok after 4 iterations, 0.18 m
    assert old.status == RunStatus(Status.MAX_ITERATIONS) and _ate(old, seq) > 1.0
    assert new.status == OK and _ate(new, seq) < 0.35
    assert new.final_error < old.final_error


def test_chunked_initialisation_reaches_the_single_pass_optimum(walk, batch_result, monkeypatch):
    """Where the single-pass guess works (rest-calibrated gyro), forcing chunks changes nothing."""
    import filter.smoother.initial as smoother_initial

    seq, _ = walk
    assert batch_result.counters["init_chunked"] == 0  # 2.4 s rest: drift 0.01 rad < 0.1 rad
    monkeypatch.setattr(smoother_initial, "INIT_MAX_DRIFT_RAD", 0.0)  # always chunked
    r = run_smoother(seq, _oracle(seq), SmootherConfig(), mode="batch")
    assert r.status == OK and r.counters["init_chunked"] == 1
    assert r.final_error == pytest.approx(batch_result.final_error, rel=1e-4)
    assert np.max(np.linalg.norm(r.p_w_m - batch_result.p_w_m, axis=1)) < 0.01


def test_chunked_initialisation_failure_falls_back(walk, monkeypatch):
    import filter.smoother.initial as smoother_mod

    seq, _ = walk
    short = _trim(seq, 12.0)

    monkeypatch.setattr(smoother_mod, "_chunked_initial_values", _failing("Indeterminant linear system"))
    monkeypatch.setattr(smoother_mod, "INIT_MAX_DRIFT_RAD", 0.0)  # always chunked
    r = run_smoother(short, _oracle(seq), SmootherConfig(), mode="batch")
    assert r.status == OK
    assert any("chunked initialisation failed" in w for w in r.warnings)


def test_static_init_gets_roll_pitch_right(walk):
    seq, _ = walk
    r = run_smoother(seq, _oracle(seq), SmootherConfig(), mode="batch", init="static")
    assert r.status == OK and r.counters["initial_rest_detected"] == 1
    R_gt = interpolate_rotations(r.t_s, seq.gt.t_s, seq.gt.q_wb_xyzw).as_matrix()
    R = Rotation.from_quat(r.q_wb_xyzw).as_matrix()
    tilt = np.degrees(np.arccos(np.clip(np.sum(R_gt[:, 2, :] * R[:, 2, :], axis=1), -1, 1)))
    assert tilt.max() < 0.5  # measured 0.14 deg
    assert abs(yaw_rad(R[0])) < 0.05 and np.allclose(r.p_w_m[0], 0.0, atol=0.05)
    # up to the unknown start yaw the trajectory matches
    dpsi = yaw_rad(R_gt[0]) - yaw_rad(R[0])
    p_gt = interpolate_positions(r.t_s, seq.gt.t_s, seq.gt.p_w_m)
    p = r.p_w_m @ rot_z(dpsi).T + p_gt[0]
    assert np.sqrt(np.mean(np.sum((p - p_gt) ** 2, axis=1))) < 0.7


def test_device_init_takes_the_device_yaw(walk):
    """init='device': levelled at rest like 'static', yaw from the device's orientation (which the
    simulator makes ~0.3 deg tilt + ~1 deg/min yaw drift off the truth): the start pose is the
    truth's up to that error, so the trajectory lines up without any yaw alignment."""
    seq, _ = walk
    r = run_smoother(seq.replace(gt=None), _oracle(seq), SmootherConfig(), mode="batch", init="device")
    assert r.status == OK
    k0 = int(np.searchsorted(seq.imu.t_s, r.t_s[0]))
    R_dev0 = Rotation.from_quat(seq.device_q_wb_xyzw[k0]).as_matrix()
    R0 = Rotation.from_quat(r.q_wb_xyzw[0]).as_matrix()
    assert abs(np.angle(np.exp(1j * (yaw_rad(R0) - yaw_rad(R_dev0))))) < 0.01  # the yaw prior held
    p_gt = interpolate_positions(r.t_s, seq.gt.t_s, seq.gt.p_w_m)
    p = r.p_w_m + p_gt[0]  # the device init starts at 0: shift only, no rotation
    ate_device = np.sqrt(np.mean(np.sum((p - p_gt) ** 2, axis=1)))
    assert ate_device < 1.0  # measured 0.43 m (static init, yaw 0, unaligned: 46 m)
    no_dev = seq.replace(device_q_wb_xyzw=None)
    with pytest.raises(LioError, match="device"):
        run_smoother(no_dev, _oracle(seq), SmootherConfig(), init="device")


def test_static_init_without_ground_truth(walk):
    seq, _ = walk
    no_gt = seq.replace(gt=None)
    r = run_smoother(no_gt, _oracle(seq), SmootherConfig(), mode="batch", init="static")
    assert r.status == OK
    with pytest.raises(LioError, match="ground truth"):
        run_smoother(no_gt, _oracle(seq), SmootherConfig(), init="gt")


# ------------------------------------------------------------------ network-frame windows


def test_windows_are_cut_again_on_the_solution_where_the_initial_values_were_chunked(monkeypatch):
    """``WINDOW_REFINE_PASSES = "auto"``: where no rest calibrated the gyro (chunked initial values) the
    first windows were cut on a drifting gyro-integrated attitude, so they are cut again on the
    solution once (EuRoC val MH_03 with the euroc model: failed -> ATE x100 8.49; sim, PyShoe, TUM-VI
    val within 2 %); with a rest, never. An integer is a fixed count."""
    import filter.smoother.driver as smoother_driver
    import filter.smoother.initial as smoother_initial

    seq, _ = simulate_sequence_with_truth("win", 20.0, 3, "phone")
    oracle = _oracle(seq, sigma=0.05)

    def calls(cfg: SmootherConfig) -> tuple[int, SmootherResult]:
        seen = []

        class Recorder:
            needs_imu = True

            def __call__(self, t_i, t_j, imu_n):
                seen.append(1)
                return oracle(t_i, t_j)

        res = run_smoother(seq, Recorder(), cfg, mode="batch")
        return len(seen), res

    n, rested = calls(SmootherConfig())
    assert rested.counters["init_chunked"] == 0 and n == 1
    monkeypatch.setattr(smoother_initial, "INIT_MAX_DRIFT_RAD", 0.0)  # always chunked
    n, chunked = calls(SmootherConfig())
    assert chunked.counters["init_chunked"] == 1 and n == 2 and chunked.status == OK
    monkeypatch.setattr(smoother_driver, "WINDOW_REFINE_PASSES", 0)
    assert calls(SmootherConfig())[0] == 1


def test_windows_for_imu_sources_are_in_the_network_frame(monkeypatch):
    import filter.smoother.driver as smoother_driver

    seq, _ = simulate_sequence_with_truth("win", 20.0, 3, "ideal")
    oracle = _oracle(seq, sigma=0.05)
    seen = []

    class Recorder:
        needs_imu = True

        def __call__(self, t_i, t_j, imu_n):
            seen.append((np.array(t_i), np.array(imu_n)))
            return oracle(t_i, t_j)

    monkeypatch.setattr(smoother_driver, "WINDOW_REFINE_PASSES", 1)
    r = run_smoother(seq, Recorder(), SmootherConfig(), mode="batch")
    assert r.status == OK and len(seen) == 2  # first pass + one refinement
    t_i, imu = seen[0]
    assert imu.dtype == np.float32 and imu.shape == (t_i.shape[0], 6, 200)
    t = seq.imu.t_s
    R = interpolate_rotations(t, seq.gt.t_s, seq.gt.q_wb_xyzw).as_matrix()
    k = np.searchsorted(t, t_i - 1e-9)
    idx = k[:, None] + np.arange(200)
    RzT = np.swapaxes(rot_z(yaw_rad(R[k])), -1, -2)
    ref_g = np.einsum("bij,bwjk,bwk->biw", RzT, R[idx], seq.imu.gyro_rad_s[idx])
    ref_a = np.einsum("bij,bwjk,bwk->biw", RzT, R[idx], seq.imu.acc_m_s2[idx])
    np.testing.assert_allclose(imu[:, :3], ref_g, atol=1e-4)  # gyro-integrated = true orientation (ideal IMU)
    np.testing.assert_allclose(imu[:, 3:], ref_a, atol=2e-3)
    np.testing.assert_allclose(imu[:, 5].mean(), 9.81, atol=0.05)  # gravity kept on network z
    np.testing.assert_allclose(seen[1][1][:, 3:], ref_a, atol=0.1)  # refined from the solution


# ------------------------------------------------------------------ robustness


class _NanSource:
    needs_imu = False

    def __init__(self, inner, every=7):
        self.inner, self.every = inner, every

    def __call__(self, t_i, t_j, imu_n=None):
        z, cov = self.inner(t_i, t_j)
        z[:: self.every] = np.nan
        cov[3] = np.zeros((3, 3))  # not positive definite
        cov[5, 0, 0] = np.inf
        return z, cov


def test_nan_measurements_are_skipped(walk):
    seq, _ = walk
    short = _trim(seq, 25.0)
    r = run_smoother(short, _NanSource(_oracle(seq)), SmootherConfig(), mode="batch")
    assert r.status == OK
    c = r.counters
    n = c["meas_requested"]
    assert c["meas_nonfinite"] == len(range(0, n, 7)) + 1 and c["meas_bad_cov"] == 1
    assert c["meas_used"] == c["net_factors"] == n - c["meas_nonfinite"] - 1
    assert np.all(np.isfinite(r.p_w_m)) and _ate(r, short) < 0.6


class _Broken:
    needs_imu = False

    def __call__(self, t_i, t_j, imu_n=None):
        raise RuntimeError("network exploded")


class _WrongShape:
    needs_imu = True

    def __call__(self, t_i, t_j, imu_n=None):
        return np.zeros((len(t_i), 2)), np.zeros((len(t_i), 3, 3))


@pytest.mark.parametrize("mode", ["batch", "fixed_lag"])
def test_broken_source_gives_a_status_not_a_crash(walk, mode):
    seq, _ = walk
    short = _trim(seq, 12.0)
    for src, word in ((_Broken(), "network exploded"), (_WrongShape(), "expected")):
        r = run_smoother(short, src, SmootherConfig(), mode=mode)
        assert r.status.status is Status.SOURCE_ERROR and word in r.status.detail, r.status
        assert r.counters["net_factors"] == 0
        assert r.p_w_m.shape == (r.t_s.shape[0], 3)


def test_optimizer_failure_is_a_status(walk, monkeypatch):
    import filter.smoother.lm as smoother_mod

    seq, _ = walk
    short = _trim(seq, 12.0)

    failing = _failing("Indeterminant linear system detected while working near variable 7")
    monkeypatch.setattr(smoother_mod, "_levenberg_marquardt", failing)
    r = run_smoother(short, _oracle(seq), SmootherConfig(), mode="batch")
    assert r.status.status is Status.OPTIMIZER_FAILED and "Indeterminant" in r.status.detail
    assert np.all(np.isfinite(r.p_w_m))  # the initial guess is returned

    class BoomSmoother:
        def __init__(self, *args):
            self.n = 0

        def update(self, *args):
            self.n += 1
            if self.n == 30:
                raise RuntimeError("Indeterminant linear system")

        def calculateEstimatePose3(self, key):
            return gtsam.Pose3()

        def calculateEstimateVector(self, key):
            return np.zeros(3)

        def calculateEstimateConstantBias(self, key):
            return gtsam.imuBias.ConstantBias()

    monkeypatch.setattr(gtsam, "IncrementalFixedLagSmoother", BoomSmoother)
    r = run_smoother(short, _oracle(seq), SmootherConfig(), mode="fixed_lag")
    assert r.status.status is Status.OPTIMIZER_FAILED and r.status.detail.startswith("at keyframe 29:")
    assert np.all(np.isfinite(r.p_w_m[:29])) and np.all(np.isnan(r.p_w_m[29:]))


def test_imu_gaps_and_bad_samples(walk):
    seq, _ = walk
    s = _trim(seq, 30.0)
    t = s.imu.t_s
    keep = ~(((t > 15.0) & (t < 15.15)) | ((t > 22.0) & (t < 22.6)))
    g, a = s.imu.gyro_rad_s.copy(), s.imu.acc_m_s2.copy()
    g[1200:1203] = np.nan
    a[1300] = np.inf
    gappy = s.replace(imu=ImuData(t[keep], g[keep], a[keep]))
    # runs of up to 2 bad samples are interpolated: the 3 NaN samples make a 20 ms gap (bridged), the
    # lone inf sample is interpolated; the 150 ms gap is bridged, the 600 ms one breaks the IMU chain
    r = run_smoother(gappy, _oracle(seq), SmootherConfig(imu=ImuConfig(max_interp_samples=2)), mode="batch")
    c = r.counters
    assert r.status == OK, r.status
    assert c["imu_bad_samples"] == 4 and c["imu_gaps_inflated"] == 2 and c["imu_gaps_broken"] == 1
    assert c["meas_skipped_gap"] > 0 and len(r.warnings) == 2
    assert np.all(np.isfinite(r.p_w_m)) and _ate(r, s) < 1.0


def test_flagged_imu_gaps_are_gaps(walk):
    """Samples inside the canonical ``imu_gaps_s`` (a converter resampled across a dropout) are not
    integrated as measured: 0.1 s is bridged, 0.5 s breaks the chain, and no request spans them."""
    seq, _ = walk
    s = _trim(seq, 30.0)
    flagged = s.replace(attrs={**s.attrs, "imu_gaps_s": "[[12.0, 12.1], [20.0, 20.5]]"})
    r = run_smoother(flagged, _oracle(seq), SmootherConfig(), mode="batch")
    c = r.counters
    assert r.status == OK, r.status
    assert c["imu_flagged_gap"] == 19 + 99 and c["imu_gaps_inflated"] == 1 and c["imu_gaps_broken"] == 1
    assert c["meas_skipped_gap"] >= 2 * 10 and _ate(r, s) < 1.0


def test_robust_kernels_run(walk):
    seq, _ = walk
    short = _trim(seq, 20.0)
    ates = {}
    for kern in ("none", "huber", "cauchy"):
        r = run_smoother(short, _oracle(seq), SmootherConfig(robust_kernel=kern), mode="batch")
        assert r.status == OK
        ates[kern] = _ate(r, short)
    assert max(ates.values()) < 2 * min(ates.values()) + 0.1


def test_bad_inputs_raise_lio_error(walk):
    seq, _ = walk
    with pytest.raises(LioError, match="mode"):
        run_smoother(seq, _oracle(seq), mode="online")
    with pytest.raises(LioError, match="init"):
        run_smoother(seq, _oracle(seq), init="magic")
    with pytest.raises(LioError, match="shorter"):
        run_smoother(_trim(seq, 0.8), _oracle(seq))


def _trim(seq, duration_s):
    n = int(round(duration_s * seq.imu_rate_hz)) + 1
    gt = seq.gt
    m = int(np.searchsorted(gt.t_s, seq.imu.t_s[n - 1] + 1e-9))
    return seq.replace(
        imu=ImuData(seq.imu.t_s[:n], seq.imu.gyro_rad_s[:n], seq.imu.acc_m_s2[:n]),
        gt=dataclasses.replace(
            gt,
            t_s=gt.t_s[:m],
            p_w_m=gt.p_w_m[:m],
            q_wb_xyzw=gt.q_wb_xyzw[:m],
            v_w_m_s=None if gt.v_w_m_s is None else gt.v_w_m_s[:m],
        ),
    )


# ------------------------------------------------------------------ chunked batch (long sequences)


def test_chunk_settings_are_checked(batch_result):
    with pytest.raises(LioError, match="batch_chunk_s"):
        SmootherConfig(batch_chunk_s=0.5)
    with pytest.raises(LioError, match="batch_chunk_after_s"):
        from_dict(SmootherConfig, {"batch_chunk_after_s": -1.0}, where="smoother")
    assert SmootherConfig(batch_chunk_after_s=0.0).batch_chunk_after_s == 0.0  # 0 = always one graph
    assert batch_result.counters["batch_chunks"] == 1  # 60 s < batch_chunk_after_s: the single graph


def test_chunked_batch_reaches_the_single_graph_optimum(walk, batch_result):
    """Three 20-s chunks joined by their marginals (forward and backward) hold every factor of the single
    graph once and reach its optimum."""
    seq, _ = walk
    cfg = SmootherConfig(marginals=True, batch_chunk_after_s=30.0, batch_chunk_s=20.0, batch_chunk_lookahead_s=0.0)
    r = run_smoother(seq, _oracle(seq), cfg, mode="batch")
    assert r.status == OK and r.mode == "batch" and r.counters["batch_chunks"] == 3
    assert r.counters["factors"] == batch_result.counters["factors"]
    assert r.final_error == pytest.approx(batch_result.final_error, rel=1e-4)
    assert np.max(np.linalg.norm(r.p_w_m - batch_result.p_w_m, axis=1)) < 0.03
    assert np.max(np.abs(r.v_w_m_s - batch_result.v_w_m_s)) < 0.005
    assert np.max(np.abs(r.b_g - batch_result.b_g)) < 1e-5
    assert _ate(r, seq) == pytest.approx(_ate(batch_result, seq), rel=0.02)
    q = slice(None, None, MARGINALS_EVERY)
    assert np.all(np.isfinite(r.p_sigma_m[q])) and np.all(np.isfinite(r.yaw_sigma_rad[q]))
    np.testing.assert_allclose(r.yaw_sigma_rad[q], batch_result.yaw_sigma_rad[q], rtol=0.01)


def test_chunked_batch_failure_is_a_status(walk, monkeypatch):
    import filter.smoother.lm as smoother_mod

    seq, _ = walk
    real, calls = smoother_mod._levenberg_marquardt, []

    def second_fails(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("Indeterminant linear system")
        return real(*args, **kwargs)

    monkeypatch.setattr(smoother_mod, "_levenberg_marquardt", second_fails)
    cfg = SmootherConfig(batch_chunk_after_s=30.0, batch_chunk_s=20.0)
    r = run_smoother(seq, _oracle(seq), cfg, mode="batch")
    st = r.status
    assert st.status is Status.OPTIMIZER_FAILED and st.detail.startswith("at 2") and "Indeterminant" in st.detail
    assert not r.ok
    assert np.all(np.isfinite(r.p_w_m))  # the first chunk's solution, then the initial guess


@pytest.fixture(scope="module")
def walk_3_min():
    seq, _ = simulate_sequence_with_truth("long", 180.0, 8, "phone")
    return seq, run_smoother(seq, _oracle(seq), SmootherConfig(), mode="batch")


def _rosenbrock_lm(keep_damping: bool):
    """LM on Rosenbrock's function as a least-squares problem ``r = [10 (y - x^2), 1 - x]`` from the classic
    start (-1.2, 1): the solution, the number of LM iterations and of trial steps (error evaluations)."""
    import gtsam

    from filter.smoother.lm import _levenberg_marquardt

    trials = [0]

    def residual(this, values, H):
        x, y = values.atVector(0)
        if H is None:
            trials[0] += 1
        else:
            H[0] = np.array([[-20.0 * x, 10.0], [-1.0, 0.0]])
        return np.array([10.0 * (y - x * x), 1.0 - x])

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2), [0], residual))
    values = gtsam.Values()
    values.insert(0, np.array([-1.2, 1.0]))
    cfg = SmootherConfig(max_iterations=200)
    result, _, iterations, converged, _ = _levenberg_marquardt(
        graph, values, [(0, 2)], cfg, keep_damping, relative_error_tol=1e-12, absolute_error_tol=1e-14
    )
    assert converged
    return result.atVector(0), iterations, trials[0]


def test_lm_keeping_a_raised_damping_reaches_the_optimum_in_fewer_trials():
    """The chunks' LM keeps a damping it had to raise instead of trying a tenth of it again: the same
    minimum (1, 1) of Rosenbrock's valley, fewer error evaluations (measured: 46 against 54)."""
    x_plain, _, trials_plain = _rosenbrock_lm(False)
    x_keep, _, trials_keep = _rosenbrock_lm(True)
    np.testing.assert_allclose(x_plain, [1.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(x_keep, [1.0, 1.0], atol=1e-9)
    assert trials_keep < trials_plain


@pytest.mark.parametrize("lambda_min", [1e-10, 1.0])
def test_lm_damping_stops_at_its_lower_bound(lambda_min):
    """On the linear residual ``r = x - 1`` (Hessian 1) from x = 3 an LM step with damping lambda moves x
    to ``1 + lambda / (1 + lambda) (x - 1)``. Starting at lambda = 1 with the /10 per success stopped at
    ``lambda_min = 1``, each of 3 iterations halves the distance: x = 1 + 2 / 8 exactly; without the bound
    the dampings 1, 0.1, 0.01 give 1 + 2 (1/2)(1/11)(1/101)."""
    import gtsam

    from filter.smoother.lm import _levenberg_marquardt

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [0], _unit_residual))
    values = gtsam.Values()
    values.insert(0, np.array([3.0]))
    cfg = SmootherConfig(max_iterations=3)
    result, _, iterations, _, _ = _levenberg_marquardt(
        graph,
        values,
        [(0, 1)],
        cfg,
        lambda_initial=1.0,
        lambda_min=lambda_min,
        relative_error_tol=1e-12,
        absolute_error_tol=1e-30,
    )
    expected = 1.0 + 2.0 / 8.0 if lambda_min == 1.0 else 1.0 + 2.0 * (1 / 2) * (0.1 / 1.1) * (0.01 / 1.01)
    assert iterations == 3
    assert result.atVector(0)[0] == pytest.approx(expected, rel=1e-12)


def _unit_residual(this, values, H):
    if H is not None:
        H[0] = np.ones((1, 1))
    return values.atVector(0) - 1.0


def test_chunked_batch_on_a_3_minute_walk_is_the_single_graph(walk_3_min):
    """Three 60-s chunks, forward and backward, against the single graph on a 3-minute walk: the same
    optimum, the ATE within 5 %."""
    seq, full = walk_3_min
    cfg = SmootherConfig(batch_chunk_after_s=90.0, batch_chunk_s=60.0, batch_chunk_lookahead_s=0.0)
    r = run_smoother(seq, _oracle(seq), cfg, mode="batch")
    assert full.counters["batch_chunks"] == 1 and r.counters["batch_chunks"] == 3
    assert full.status == OK and r.status == OK
    assert r.final_error == pytest.approx(full.final_error, rel=1e-3)
    assert np.max(np.linalg.norm(r.p_w_m - full.p_w_m, axis=1)) < 0.1
    assert _ate(r, seq) == pytest.approx(_ate(full, seq), rel=0.05)


def test_chunks_solved_once_with_a_lookahead_stay_near_the_single_graph(walk_3_min):
    """The default long-sequence path: each 60-s chunk solved once with the next 30 s of factors. Every
    factor is some chunk's own once; the summed error within 1 % of the single graph's optimum, positions
    within 15 cm, the ATE within 15 % (measured: 0.998, 9 cm, +10 %); a lookahead reaching the end of the
    walk is the exact single graph."""
    seq, full = walk_3_min
    cfg = SmootherConfig(batch_chunk_after_s=90.0, batch_chunk_s=60.0, batch_chunk_lookahead_s=30.0)
    r = run_smoother(seq, _oracle(seq), cfg, mode="batch")
    assert r.status == OK and r.counters["batch_chunks"] == 3
    assert r.counters["factors"] == full.counters["factors"]
    assert r.final_error == pytest.approx(full.final_error, rel=0.01)
    assert np.max(np.linalg.norm(r.p_w_m - full.p_w_m, axis=1)) < 0.15
    assert _ate(r, seq) == pytest.approx(_ate(full, seq), rel=0.15)
    whole = dataclasses.replace(cfg, batch_chunk_s=90.0, batch_chunk_lookahead_s=120.0)
    w = run_smoother(seq, _oracle(seq), whole, mode="batch")
    assert w.counters["batch_chunks"] == 2
    assert np.max(np.linalg.norm(w.p_w_m - full.p_w_m, axis=1)) < 0.02
    longer = run_smoother(seq, _oracle(seq), dataclasses.replace(cfg, batch_chunk_lookahead_s=90.0), mode="batch")
    assert longer.status == OK and longer.counters["batch_chunks"] == 3  # a lookahead past the next chunk
    assert np.max(np.linalg.norm(longer.p_w_m - full.p_w_m, axis=1)) < 0.15


# ------------------------------------------------------------------ slow


@pytest.mark.slow
def test_fixed_lag_static_init_and_long_walk():
    seq, _ = simulate_sequence_with_truth("long", 180.0, 8, "phone")
    b = run_smoother(seq, _oracle(seq), SmootherConfig(), mode="batch")
    f = run_smoother(seq, _oracle(seq), SmootherConfig(), mode="fixed_lag")
    assert b.status == OK and f.status == OK
    ate_b, ate_f, ate_o = _ate(b, seq), _ate(f, seq), _oracle_only_ate(seq)
    assert ate_b < 0.7 * ate_o
    assert ate_f < 1.3 * ate_b + 0.1
    s = run_smoother(seq, _oracle(seq), SmootherConfig(), mode="fixed_lag", init="static")
    assert s.status == OK
    R_gt = interpolate_rotations(s.t_s, seq.gt.t_s, seq.gt.q_wb_xyzw).as_matrix()
    R = Rotation.from_quat(s.q_wb_xyzw).as_matrix()
    tilt = np.degrees(np.arccos(np.clip(np.sum(R_gt[:, 2, :] * R[:, 2, :], axis=1), -1, 1)))
    assert np.sqrt(np.mean(tilt**2)) < 0.5


def test_zero_velocity_factors_at_stance_keyframes(walk, batch_result):
    """One prior V(k) = 0 per keyframe whose sample is in stance (the initial rest and the stop at
    32.6-36.1 s); the velocity inside the stop is then held to a few mm/s."""
    from filter.frontend import prepare_imu
    from filter.zupt import ZuptConfig, detect_stance

    seq, _ = walk
    zupt = ZuptConfig(mode="on", threshold=1.0e3)
    res = run_smoother(seq, _oracle(seq), SmootherConfig(marginals=True, zupt=zupt), mode="batch")
    assert res.ok, res.status
    k = np.rint((res.t_s - seq.imu.t_s[0]) * seq.imu_rate_hz).astype(int)
    n_stance = int(detect_stance(prepare_imu(seq), zupt)[k].sum())
    assert res.counters["zupt_factors"] == n_stance > 40
    assert batch_result.counters["zupt_factors"] == 0
    assert res.counters["factors"] == batch_result.counters["factors"] + n_stance
    stop = (res.t_s > 33.1) & (res.t_s < 35.6)
    assert np.abs(res.v_w_m_s[stop]).max() < 0.01
    lag = run_smoother(seq, _oracle(seq), SmootherConfig(zupt=zupt), mode="fixed_lag")
    assert lag.ok and lag.counters["zupt_factors"] == n_stance


def test_a_false_stance_detection_pulls_less_through_the_robust_zupt_kernel(walk, monkeypatch):
    """Stance injected over 1.5 s of walking (a false detection): Gaussian zero-velocity factors hold
    the velocity there near zero against the oracle; inside a Huber (default) or Cauchy kernel the
    oracle's velocity comes through and the position error drops."""
    import filter.smoother.prepare as sm
    from filter.zupt import ZuptConfig

    seq, _ = walk
    s = _trim(seq, 30.0)
    t = s.imu.t_s
    real = sm.stance_mask
    monkeypatch.setattr(sm, "stance_mask", lambda imu, cfg, g, *a: real(imu, cfg, g, *a) | ((t > 20.0) & (t < 21.5)))
    gt_v = np.gradient(s.gt.p_w_m, s.gt.t_s, axis=0)
    gt_speed = float(np.linalg.norm(gt_v[(s.gt.t_s > 20.2) & (s.gt.t_s < 21.3)], axis=1).mean())
    assert gt_speed > 0.5
    speeds, ates = {}, {}
    for kern in ("none", "huber", "cauchy"):
        cfg = SmootherConfig(zupt=ZuptConfig(mode="on", threshold=1.0e3), zupt_robust_kernel=kern)
        r = run_smoother(s, _oracle(seq), cfg, mode="batch")
        assert r.ok, r.status
        inside = (r.t_s > 20.2) & (r.t_s < 21.3)
        speeds[kern], ates[kern] = float(np.linalg.norm(r.v_w_m_s[inside], axis=1).mean()), _ate(r, s)
    assert speeds["none"] < 0.3 * gt_speed
    assert min(speeds["huber"], speeds["cauchy"]) > 0.7 * gt_speed
    assert max(ates["huber"], ates["cauchy"]) < ates["none"]


def test_the_tilt_bias_sigma_ignores_the_undetermined_gyro_bias_about_up():
    """A bias marginal that leaves the gyro bias about the body's up undetermined (it goes with yaw)
    still bounds the tilting part; one that leaves a tilting direction undetermined is inf. On a
    30-minute walk the first kind made the chunked batch re-initialise a chunk (e0 2.7e9, 16 LM steps)."""
    from filter.smoother.marginals import _Gaussian

    key = gtsam.symbol("b", 0)
    lin = gtsam.Values()
    lin.insert(key, gtsam.imuBias.ConstantBias())
    up_b = np.array([0.0, 0.6, 0.8])

    def marginal(null: np.ndarray) -> _Gaussian:
        null = null / np.linalg.norm(null)
        U = np.linalg.svd(np.eye(6) - np.outer(null, null))[0][:, :5]  # the 5 determined directions
        return _Gaussian([key], (U * 1e4).T, np.zeros(5), lin)  # sigma 1e-4 along each

    along_up = np.concatenate([[0.3, -0.2, 0.1], up_b])  # mixes accelerometer bias in, as measured
    assert marginal(along_up).tilt_bias_g_sigma(key, up_b) == pytest.approx(1e-4, rel=1e-6)
    tilting = np.concatenate([np.zeros(3), [1.0, 0.0, 0.0]])
    assert marginal(tilting).tilt_bias_g_sigma(key, up_b) == np.inf
