"""filter.velocity_rts: the IMU-free velocity Kalman filter + RTS smoother (``network_rts``)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.stats import chi2

from filter.velocity_rts import VelocityRtsConfig, VelocityRtsResult, process_noise, run_velocity_rts, transition
from lio.config import from_dict
from lio.errors import LioError

H = np.hstack([np.zeros((3, 3)), np.eye(3)])


def _spd(rng, n, lo=0.05, hi=0.3):
    """``n`` random 3x3 covariances with per-axis sigmas in [lo, hi] and random correlations."""
    A = rng.normal(size=(n, 3, 3))
    Q, _ = np.linalg.qr(A)
    s = rng.uniform(lo, hi, size=(n, 3))
    return np.einsum("kij,kj,klj->kil", Q, s**2, Q)


def _simulate_model(rng, n_runs, t, q, R, p0, v0):
    """Truth drawn from the filter's own model (exact discretisation) and measurements with noise ``R``."""
    k_n = t.shape[0]
    x = np.empty((n_runs, k_n, 6))
    x[:, 0, :3] = p0
    x[:, 0, 3:] = v0
    for k in range(1, k_n):
        dt = t[k] - t[k - 1]
        w = rng.multivariate_normal(np.zeros(6), process_noise(dt, q), size=n_runs)
        x[:, k] = x[:, k - 1] @ transition(dt).T + w
    L = np.linalg.cholesky(R)
    z = x[:, :, 3:] + np.einsum("kij,rkj->rki", L, rng.normal(size=(n_runs, k_n, 3)))
    return x, z


def _nees(err, P):
    return np.einsum("...i,...i->...", err, np.linalg.solve(P, err[..., None])[..., 0])


# ------------------------------------------------------------------------------------------------
# the model's matrices and one step against a hand-written reference


def test_process_noise_is_the_exact_white_acceleration_discretisation():
    """Q of the docstring equals Van Loan's integral int_0^dt e^{As} G q^2 G^T e^{A^T s} ds."""
    dt, q = 0.07, 0.8
    A = np.zeros((6, 6))
    A[:3, 3:] = np.eye(3)
    G = np.vstack([np.zeros((3, 3)), np.eye(3)])
    M = np.block([[-A, q**2 * G @ G.T], [np.zeros((6, 6)), A.T]]) * dt
    E = expm(M)
    F = E[6:, 6:].T
    np.testing.assert_allclose(transition(dt), F, atol=1e-12)
    np.testing.assert_allclose(process_noise(dt, q), F @ E[:6, 6:], atol=1e-12)


def test_one_predict_update_and_smoothing_step_match_a_hand_reference():
    rng = np.random.default_rng(3)
    t = np.array([10.0, 10.13])
    z = np.array([[1.1, -0.4, 0.05], [0.9, -0.2, 0.0]])
    cov = _spd(rng, 2)
    p0 = np.array([2.0, -1.0, 0.5])
    cfg = VelocityRtsConfig(accel_noise_m_s2_sqrthz=0.7, meas_cov_scale=2.5, init_sigma_p_m=0.02)
    r = run_velocity_rts(t, z, cov, p0, cfg)

    R = 2.5 * cov
    x0 = np.concatenate([p0, z[0]])
    P0 = np.zeros((6, 6))
    P0[:3, :3] = 0.02**2 * np.eye(3)
    P0[3:, 3:] = R[0]
    dt = 0.13
    F = np.eye(6)
    F[:3, 3:] = dt * np.eye(3)
    Q = 0.7**2 * np.block([[dt**3 / 3 * np.eye(3), dt**2 / 2 * np.eye(3)], [dt**2 / 2 * np.eye(3), dt * np.eye(3)]])
    x_pred = F @ x0
    P_pred = F @ P0 @ F.T + Q
    S = H @ P_pred @ H.T + R[1]
    K = P_pred @ H.T @ np.linalg.inv(S)
    y = z[1] - H @ x_pred
    x1 = x_pred + K @ y
    P1 = (np.eye(6) - K @ H) @ P_pred
    C = P0 @ F.T @ np.linalg.inv(P_pred)
    x0_s = x0 + C @ (x1 - F @ x0)
    P0_s = P0 + C @ (P1 - P_pred) @ C.T

    np.testing.assert_allclose(r.x_filt[0], x0, atol=1e-12)
    np.testing.assert_allclose(r.P_filt[0], P0, atol=1e-12)
    np.testing.assert_allclose(r.x_pred[1], x_pred, atol=1e-12)
    np.testing.assert_allclose(r.P_pred[1], P_pred, atol=1e-12)
    np.testing.assert_allclose(r.S[1], S, atol=1e-12)
    np.testing.assert_allclose(r.innovation[1], y, atol=1e-12)
    assert r.nis[1] == pytest.approx(y @ np.linalg.solve(S, y), rel=1e-10)
    assert np.isnan(r.nis[0])
    np.testing.assert_allclose(r.x_filt[1], x1, atol=1e-12)
    np.testing.assert_allclose(r.P_filt[1], P1, atol=1e-10)
    np.testing.assert_allclose(r.x_smooth[1], x1, atol=1e-12)  # the last smoothed state is the filtered one
    np.testing.assert_allclose(r.x_smooth[0], x0_s, atol=1e-10)
    np.testing.assert_allclose(r.P_smooth[0], P0_s, atol=1e-10)
    tr = r.trajectory()
    np.testing.assert_array_equal(tr.t_s, t)
    np.testing.assert_allclose(tr.p_w_m, r.x_smooth[:, :3])
    np.testing.assert_allclose(tr.q_wb_xyzw, [[0, 0, 0, 1]] * 2)  # orientation unknown: identity


def test_steady_state_smoothed_variance_matches_the_scalar_riccati_solution():
    """Velocity is a random walk seen in white noise: P^- solves P^2 - Qd P - Qd r = 0 (Qd = q^2 dt),
    P = P^- r / (P^- + r), and the RTS steady state is P / (1 + C) with C = P / P^-."""
    q, sigma, dt, k_n = 0.3, 0.15, 0.05, 400
    t = np.arange(k_n) * dt
    r_ = run_velocity_rts(
        t,
        np.zeros((k_n, 3)),
        np.tile(sigma**2 * np.eye(3), (k_n, 1, 1)),
        np.zeros(3),
        VelocityRtsConfig(accel_noise_m_s2_sqrthz=q, meas_cov_scale=1.0),
    )
    qd, r = q**2 * dt, sigma**2
    p_pred = 0.5 * (qd + np.sqrt(qd**2 + 4 * qd * r))
    p_filt = p_pred * r / (p_pred + r)
    p_smooth = p_filt / (1 + p_filt / p_pred)
    mid = k_n // 2
    np.testing.assert_allclose(np.diagonal(r_.P_pred[mid, 3:, 3:]), p_pred, rtol=1e-6)
    np.testing.assert_allclose(np.diagonal(r_.P_filt[mid, 3:, 3:]), p_filt, rtol=1e-6)
    np.testing.assert_allclose(np.diagonal(r_.P_smooth[mid, 3:, 3:]), p_smooth, rtol=1e-6)


# ------------------------------------------------------------------------------------------------
# analytic cases


def test_constant_velocity_noise_is_averaged_down_by_sqrt_k_and_position_follows():
    """With a (nearly) zero acceleration density the smoother is the least-squares constant velocity:
    its error is sigma / sqrt(K), K = 600 measurements (about 24x below the measurement noise)."""
    sigma, dt, k_n = 0.2, 0.05, 600
    v_true = np.array([1.2, -0.5, 0.1])
    p0 = np.array([3.0, 4.0, 1.0])
    t = 100.0 + np.arange(k_n) * dt
    p_true = p0 + (t - t[0])[:, None] * v_true
    cov = np.tile(sigma**2 * np.eye(3), (k_n, 1, 1))
    cfg = VelocityRtsConfig(accel_noise_m_s2_sqrthz=1e-4, meas_cov_scale=1.0, init_sigma_p_m=0.0)
    expected = sigma / np.sqrt(k_n)
    rng = np.random.default_rng(11)
    err_raw, err_s, err_p, sig_p = [], [], [], []
    for _ in range(20):
        z = v_true + rng.normal(0.0, sigma, size=(k_n, 3))
        r = run_velocity_rts(t, z, cov, p0, cfg)
        err_raw.append(z - v_true)
        err_s.append(r.v_smooth_w_m_s - v_true)
        err_p.append(r.p_smooth_w_m - p_true)
        sig_p.append(r.sigma_p_smooth_m)
        # the reported smoothed sigma is the least-squares one, at every time
        np.testing.assert_allclose(r.sigma_v_smooth_m_s, expected, rtol=0.02)
        # the filter reaches the same only at the end
        np.testing.assert_allclose(np.sqrt(np.diagonal(r.P_filt[-1, 3:, 3:])), expected, rtol=0.02)
        assert np.all(np.sqrt(np.diagonal(r.P_filt[1, 3:, 3:])) > 0.5 * sigma)
    err_raw, err_s, err_p, sig_p = map(np.asarray, (err_raw, err_s, err_p, sig_p))
    rms_raw, rms_s = np.sqrt(np.mean(err_raw**2)), np.sqrt(np.mean(err_s**2))
    assert rms_raw == pytest.approx(sigma, rel=0.05)
    assert 0.75 < rms_s / expected < 1.3, rms_s / expected  # 60 independent errors: +-0.09 (1 sigma)
    assert 0.75 * np.sqrt(k_n) < rms_raw / rms_s < 1.3 * np.sqrt(k_n)
    # position: p0 + (v_hat - v)(t - t0), inside 4 sigma of the smoother's own position sigma; at the end
    # the error is sigma / sqrt(K) x the duration
    assert np.all(np.abs(err_p) <= 4 * sig_p + 1e-9)
    np.testing.assert_allclose(err_p, err_s * (t - t[0])[None, :, None], atol=1e-3)
    rms_end = np.sqrt(np.mean(err_p[:, -1] ** 2))
    assert 0.75 < rms_end / (expected * (t[-1] - t[0])) < 1.3
    np.testing.assert_allclose(err_p[:, 0], 0.0, atol=1e-12)  # starts at the given position


def test_filter_is_consistent_nees_within_chi2_bounds():
    """Truth from the model itself, noise as reported (full, time-varying R; uneven steps): the average
    velocity NEES over N runs is chi2(3 N) / N at every step; 90 % of the steps must lie in its 95 %
    interval (95 % expected; neighbouring steps are correlated)."""
    rng = np.random.default_rng(5)
    n_runs, k_n, q = 100, 150, 0.5
    t = 5.0 + np.cumsum(rng.uniform(0.03, 0.08, size=k_n))
    cov = _spd(rng, k_n)
    p0 = np.array([1.0, 2.0, 0.0])
    cfg = VelocityRtsConfig(accel_noise_m_s2_sqrthz=q, meas_cov_scale=1.0, init_sigma_p_m=0.05)
    x_true, z = _simulate_model(rng, n_runs, t, q, cov, p0, np.array([1.0, 0.3, 0.0]))
    x_true[:, :, :3] += rng.normal(0.0, 0.05, size=(n_runs, 1, 3))  # the start position's error, carried along
    res = [run_velocity_rts(t, z[i], cov, p0, cfg) for i in range(n_runs)]
    x_f = np.stack([r.x_filt for r in res])
    P_f = np.stack([r.P_filt for r in res])
    x_s = np.stack([r.x_smooth for r in res])
    P_s = np.stack([r.P_smooth for r in res])

    def in_bounds(nees, dof):
        anees = nees.mean(axis=0)  # (K,)
        lo, hi = chi2.ppf([0.025, 0.975], dof * n_runs) / n_runs
        return np.mean((anees >= lo) & (anees <= hi)), anees.mean()

    e_f, e_s = x_f - x_true, x_s - x_true
    for name, nees in (
        ("filtered velocity", _nees(e_f[..., 3:], P_f[..., 3:, 3:])),
        ("smoothed velocity", _nees(e_s[..., 3:], P_s[..., 3:, 3:])),
    ):
        frac, mean = in_bounds(nees, 3)
        assert frac >= 0.9, (name, frac)
        assert mean == pytest.approx(3.0, rel=0.05), (name, mean)
    # position is the integral of the velocity error: its NEES is strongly correlated from step to step,
    # so only the time average is checked, loosely (a handful of independent samples)
    for name, nees, dof in (
        ("filtered state", _nees(e_f, P_f), 6),
        ("smoothed position", _nees(e_s[..., :3], P_s[..., :3, :3]), 3),
    ):
        assert 0.8 * dof < nees.mean() < 1.25 * dof, (name, nees.mean())
    # the innovations are white with covariance S: NIS averages to 3
    nis = np.stack([r.nis[1:] for r in res])
    assert nis.mean() == pytest.approx(3.0, rel=0.05)


def test_smoothed_covariance_is_below_the_filtered_one():
    rng = np.random.default_rng(8)
    k_n = 120
    t = np.cumsum(rng.uniform(0.02, 0.1, size=k_n))
    cov = _spd(rng, k_n)
    _, z = _simulate_model(rng, 1, t, 0.3, cov, np.zeros(3), np.array([0.8, 0.0, 0.0]))
    r = run_velocity_rts(t, z[0], cov, np.zeros(3), VelocityRtsConfig())
    gap = np.linalg.eigvalsh(r.P_filt - r.P_smooth)
    assert np.all(gap >= -1e-12), gap.min()
    assert np.all(gap[:-1].max(axis=1) > 1e-9)  # strictly better before the end
    np.testing.assert_allclose(r.P_smooth[-1], r.P_filt[-1])
    np.testing.assert_allclose(r.P_smooth, np.swapaxes(r.P_smooth, 1, 2))
    assert np.all(np.linalg.eigvalsh(r.P_smooth) > 0)
    # R used = 10 x reported (the default scale) at every step
    np.testing.assert_allclose(r.R_w, 10.0 * cov, rtol=1e-12)


# ------------------------------------------------------------------------------------------------
# configuration, inputs, dependency direction


def test_config_from_dict_defaults_and_errors():
    cfg = from_dict(VelocityRtsConfig, {"accel_noise_m_s2_sqrthz": 0.5, "meas_cov_scale": 1})
    assert cfg.accel_noise_m_s2_sqrthz == 0.5 and cfg.meas_cov_scale == 1.0
    assert VelocityRtsConfig().accel_noise_m_s2_sqrthz == 0.3 and VelocityRtsConfig().meas_cov_scale == 10.0
    with pytest.raises(LioError, match="unknown key"):
        from_dict(VelocityRtsConfig, {"q": 1.0}, where="velocity_rts")
    for bad in ({"accel_noise_m_s2_sqrthz": 0.0}, {"meas_cov_scale": -1.0}, {"init_sigma_p_m": float("nan")}):
        with pytest.raises(LioError):
            from_dict(VelocityRtsConfig, bad)
    with pytest.raises(LioError, match="expected a number"):
        from_dict(VelocityRtsConfig, {"meas_cov_scale": "ten"})


def test_bad_inputs_are_refused_and_one_measurement_is_fine():
    t = np.array([0.0, 0.05, 0.1])
    v = np.zeros((3, 3))
    cov = np.tile(0.01 * np.eye(3), (3, 1, 1))
    with pytest.raises(LioError, match="strictly increase"):
        run_velocity_rts(np.array([0.0, 0.1, 0.1]), v, cov, np.zeros(3))
    with pytest.raises(LioError, match="expected"):
        run_velocity_rts(t, v[:, :2], cov, np.zeros(3))
    with pytest.raises(LioError, match="non-finite"):
        run_velocity_rts(t, np.where(np.eye(3) > 0, np.nan, 0.0), cov, np.zeros(3))
    bad = cov.copy()
    bad[1] = np.diag([0.01, -0.04, 0.01])
    with pytest.raises(LioError, match="not positive"):
        run_velocity_rts(t, v, bad, np.zeros(3))
    with pytest.raises(LioError, match="no measurements"):
        run_velocity_rts(t[:0], v[:0], cov[:0], np.zeros(3))
    r = run_velocity_rts(t[:1], np.ones((1, 3)), cov[:1], np.ones(3))
    np.testing.assert_allclose(r.x_smooth, [[1, 1, 1, 1, 1, 1]])
    # the per-axis sigma floor (1 mm/s) keeps a zero reported covariance usable
    r = run_velocity_rts(t, v, np.zeros((3, 3, 3)), np.zeros(3))
    np.testing.assert_allclose(r.R_w, np.tile(1e-6 * np.eye(3), (3, 1, 1)))


def test_filter_package_does_not_import_network_or_the_pipeline():
    code = (
        "import sys, filter.velocity_rts; bad = [m for m in sys.modules if m == 'network' or "
        "m.startswith('network.') or m in ('lio.pipeline', 'lio.inference', 'lio.estimators', 'torch')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------------------------------------
# the pipeline: network_rts next to network, from one set of predictions


@pytest.fixture(scope="module")
def seq_file(tmp_path_factory):
    from lio.data.sequence import write_sequence
    from lio.data.simulator import simulate_sequence

    return write_sequence(simulate_sequence("walk", 30.0, seed=2), tmp_path_factory.mktemp("seq") / "walk.h5")


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    """An untrained tiny IONext checkpoint."""
    from conftest import save_tiny_checkpoint

    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")


def test_run_methods_network_and_network_rts_share_one_prediction(seq_file, tiny_ckpt):
    from dataclasses import replace

    from lio.data.sequence import read_sequence
    from lio.inference import LoadedNet, load_velocity_net
    from lio.pipeline import run_methods, score_runs
    from lio.settings import load_filter_settings
    from lio.viz_rerun import _kind

    seq = read_sequence(seq_file)
    net = load_velocity_net(tiny_ckpt)
    calls = []

    def counting(imu):
        calls.append(imu.shape[0])
        return net.predict(imu)

    counted = LoadedNet(counting, net.meta, net.path)
    settings = load_filter_settings(None, oracle=False)
    for order in (["network", "network_rts"], ["network_rts", "network"]):
        calls.clear()
        runs = run_methods(seq_file, seq, order, net=counted, settings=settings, log=lambda m: None)
        assert list(runs) == order
        assert len(calls) == 1, calls  # one batched prediction serves both
        net_r, rts = runs["network"].diagnostics, runs["network_rts"].diagnostics
        assert isinstance(rts, VelocityRtsResult) and _kind(rts) == "velocity_rts" and _kind(net_r) == "network"
        np.testing.assert_array_equal(rts.t_s, net_r.t_center_s)
        np.testing.assert_array_equal(rts.z_w_m_s, net_r.v_w_m_s)
        np.testing.assert_allclose(rts.R_w, 10.0 * net_r.cov_w, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(runs["network_rts"].trajectory.p_w_m[0], net_r.trajectory.p_w_m[0], atol=1e-2)
        assert runs["network_rts"].wall_s >= runs["network"].wall_s
        metrics = score_runs(seq, runs)
        for m in order:
            v = metrics["methods"][m]
            assert v["status"] == "ok" and all(np.isfinite(v[k]) for k in ("ate_m", "rte_m", "ale_m")), (m, v)
    # the velocity_rts settings reach the filter
    settings2 = replace(settings, velocity_rts=VelocityRtsConfig(accel_noise_m_s2_sqrthz=2.0, meas_cov_scale=1.0))
    runs2 = run_methods(seq_file, seq, ["network_rts"], net=counted, settings=settings2, log=lambda m: None)
    assert runs2["network_rts"].diagnostics.config.accel_noise_m_s2_sqrthz == 2.0
    np.testing.assert_allclose(runs2["network_rts"].diagnostics.R_w, net_r.cov_w, atol=1e-6)


def test_network_rts_through_lio_filter_writes_tum_metrics_and_recording(tmp_path, seq_file, tiny_ckpt):
    from conftest import lio_exit_code

    from lio.trajectory import read_tum

    def lio_filter(methods: str, config, out, *extra: str) -> int:
        argv = ["filter", str(seq_file), "--checkpoint", str(tiny_ckpt), "--methods", methods, "--config", str(config)]
        return lio_exit_code([*argv, *extra, "--out", str(out)])

    cfg = tmp_path / "filter.yaml"
    cfg.write_text("velocity_rts:\n  accel_noise_m_s2_sqrthz: 0.5\n")
    out = tmp_path / "out"
    assert lio_filter("network,network_rts", cfg, out, "--rerun") == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["methods"]) == {"network", "network_rts"}
    for name in ("network", "network_rts"):
        assert all(np.isfinite(m["methods"][name][k]) for k in ("ate_m", "rte_m", "ale_m"))
        assert len(read_tum(out / f"{name}.tum")) > 100
    assert (out / "trajectory.png").is_file()
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for c in RrdReader(out / "recording.rrd").stream().to_chunks():
        if not c.is_static:
            rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    k = len(read_tum(out / "network_rts.tum"))
    assert rows["/world/network_rts/pose"] == rows["/network_rts/velocity/x"] == k
    assert rows["/network_rts/sigma/position"] == k and rows["/network_rts/nis"] == k - 1  # no update at k = 0
    assert rows["/world/network/pose"] == k

    bad = tmp_path / "bad.yaml"
    bad.write_text("velocity_rts:\n  accel_noise: 0.5\n")
    assert lio_filter("network_rts", bad, tmp_path / "o2") == 2


def test_check_run_args_treats_network_rts_like_network(tmp_path, seq_file, tiny_ckpt):
    from lio.data.sequence import read_sequence, write_sequence
    from lio.inference import load_velocity_net
    from lio.pipeline import METHODS, check_run_args, run_methods
    from lio.settings import load_filter_settings

    assert "network_rts" in METHODS
    check_run_args(["network_rts"], oracle=False, init="gt")
    with pytest.raises(LioError, match="needs a --checkpoint"):
        check_run_args(["ekf", "network_rts"], oracle=True, init="gt")
    seq = read_sequence(seq_file)
    no_gt = write_sequence(seq.replace(gt=None), tmp_path / "nogt.h5")
    with pytest.raises(LioError, match="ground-truth position"):
        run_methods(
            no_gt,
            seq.replace(gt=None),
            ["network_rts"],
            net=load_velocity_net(tiny_ckpt),
            settings=load_filter_settings(None, oracle=False),
            init="static",
            log=lambda m: None,
        )
    cfg = tmp_path / "c.yaml"
    cfg.write_text("velocity_rts:\n  meas_cov_scale: 3\n")
    assert load_filter_settings(cfg, oracle=False).velocity_rts.meas_cov_scale == 3.0
    cfg.write_text("velocity_rts:\n  meas_cov_scale: 3\nrts: {}\n")
    with pytest.raises(LioError, match="unknown key"):
        load_filter_settings(cfg, oracle=False)
