"""Plausibility checks of finished estimates (filter/health.py): tilt against the accelerometer at
rest-like samples, and the network's whitened residuals."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from filter.ekf import EkfConfig, run_ekf
from filter.frontend import ImuConfig, InitConfig
from filter.health import HealthConfig, block_tilt_deg, residual_divergence, tilt_divergence
from lio.data.simulator import simulate_sequence
from lio.status import OK, Status

CFG = HealthConfig()


def _walk():
    """A noise-free 40 s walk with rest-like moments in 19 of its 20 blocks of 2 s."""
    return simulate_sequence("walk", 40.0, seed=0, imu_grade="ideal")


def test_tilt_of_the_true_attitude_is_small_and_a_tilted_one_is_flagged():
    seq = _walk()
    gt, imu = seq.gt, seq.imu
    _, tilt = block_tilt_deg(gt.t_s, gt.q_wb_xyzw, imu.t_s, imu.gyro_rad_s, imu.acc_m_s2)
    assert np.count_nonzero(np.isfinite(tilt)) >= 10 and np.nanmax(tilt) < 10.0
    assert tilt_divergence(gt.t_s, gt.q_wb_xyzw, imu.t_s, imu.gyro_rad_s, imu.acc_m_s2, CFG) is None
    tilted = (Rotation.from_euler("x", 45, degrees=True) * Rotation.from_quat(gt.q_wb_xyzw)).as_quat()
    _, t45 = block_tilt_deg(gt.t_s, tilted, imu.t_s, imu.gyro_rad_s, imu.acc_m_s2)
    assert np.nanmin(t45) > 35.0
    why = tilt_divergence(gt.t_s, tilted, imu.t_s, imu.gyro_rad_s, imu.acc_m_s2, CFG)
    assert why is not None and why.startswith("at t=") and "attitude" in why
    off = dataclasses.replace(CFG, enabled=False)
    assert tilt_divergence(gt.t_s, tilted, imu.t_s, imu.gyro_rad_s, imu.acc_m_s2, off) is None


def test_residual_check_flags_a_sustained_stretch_only():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 120.0, 0.05)
    chi2 = rng.chisquare(3, t.size)
    assert residual_divergence(t, chi2, CFG) is None
    burst = chi2.copy()
    burst[(t > 50) & (t < 53)] = 1e6  # a 3 s outlier burst: the median over 20 s does not move
    assert residual_divergence(t, burst, CFG) is None
    bad = chi2.copy()
    bad[t > 70] = 500.0
    why = residual_divergence(t, bad, CFG)
    assert why is not None and "median whitened residual" in why
    assert 50.0 <= float(why.split("t=")[1].split(" s")[0]) <= 70.0


def test_ekf_with_an_unmodelled_gyro_bias_reports_divergence():
    """Strapdown without updates and a 3 deg/s gyro bias the prior rules out: the attitude tilts away
    and the status says so; the same run without the bias stays "ok"."""
    seq = _walk()
    cfg = EkfConfig(
        imu=ImuConfig(noise="consumer"), init=InitConfig(sigma_b_g_rad_s=1e-6, bias_from_rest=False), max_speed_m_s=1e4
    )
    r = run_ekf(seq, None, cfg)
    assert r.status == OK, r.status
    biased = dataclasses.replace(
        seq, imu=dataclasses.replace(seq.imu, gyro_rad_s=seq.imu.gyro_rad_s + np.radians([3.0, 0.0, 0.0]))
    )
    r = run_ekf(biased, None, cfg)
    st = r.status
    assert st.status is Status.DIVERGED and "attitude" in st.detail, r.status
    assert r.t_s[-1] > seq.imu.t_s[-1] - 1.0  # the whole run is returned, marked


def test_a_corrupt_sample_is_a_bad_sample_not_a_silent_error():
    """One gyro reading of 1e30 rad/s (issue: it passed validation and the smoother said "ok" at 85x
    the error) is flagged like a non-finite sample and interpolated: both estimators give the clean
    run's result."""
    from filter.smoother import SmootherConfig, run_smoother
    from filter.sources import OracleSource
    from lio.metrics import score_trajectory

    seq = simulate_sequence("walk", 30.0, seed=3, imu_grade="consumer")
    gyro = seq.imu.gyro_rad_s.copy()
    gyro[2000, 1] = 1e30
    bad = dataclasses.replace(seq, imu=dataclasses.replace(seq.imu, gyro_rad_s=gyro))

    def src():
        return OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, 0.1, seed=0)

    for run in (
        lambda s: run_ekf(s, src(), EkfConfig(meas_cov_scale=1.0)),
        lambda s: run_smoother(s, src(), SmootherConfig()),
    ):
        clean, r = run(seq), run(bad)
        assert r.counters["imu_implausible"] == 1 and clean.counters["imu_implausible"] == 0
        a_clean = score_trajectory(clean.t_s, clean.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]
        a_bad = score_trajectory(r.t_s, r.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]
        assert r.status.usable and abs(a_bad - a_clean) < 0.05 * a_clean + 0.01
