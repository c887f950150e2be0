"""Zero-velocity detection (filter/zupt.py) and PyShoe's ARMSE (lio/metrics.py)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from conftest import PYSHOE_DIR, need_real_data

from filter import zupt
from filter.frontend import prepare_imu
from filter.zupt import ZuptConfig, detect_stance, stance_statistic, zupt_enabled
from lio.data.sequence import ImuData, Sequence
from lio.data.simulator import simulate_sequence_with_truth
from lio.errors import LioError
from lio.metrics import armse_2d_yaw_aligned

#: Phone-grade simulator at rest: SHOE statistic 30-160 with the default sigmas; walking >= 2e3.
SIM_THRESHOLD = 1.0e3


@functools.lru_cache(maxsize=2)
def _walk(seed: int = 3, duration_s: float = 120.0):
    """Seed 3: initial rest and two stops (32.6-36.1 s, 59.4-65.2 s) without placement changes."""
    return simulate_sequence_with_truth(f"walk{seed}", duration_s, seed, "phone")


def _seq(gyro: np.ndarray, acc: np.ndarray, **attrs) -> Sequence:
    t = np.arange(gyro.shape[0]) / 200.0
    return Sequence("s", ImuData(t, gyro, acc), 200.0, attrs=attrs)


def test_statistic_is_the_windowed_definition(monkeypatch):
    """SHOE and ARED against a per-window loop of their formulas."""
    rng = np.random.default_rng(0)
    gyro, acc = rng.normal(0, 0.05, (40, 3)), rng.normal([0, 0, 9.81], 0.2, (40, 3))
    assert zupt.WINDOW_SAMPLES == 5
    monkeypatch.setattr(zupt, "SIGMA_ACC_M_S2", 0.02)
    monkeypatch.setattr(zupt, "SIGMA_GYRO_RAD_S", 0.003)
    cfg = ZuptConfig()
    want_shoe, want_ared = [], []
    for k in range(36):
        a, w = acc[k : k + 5], gyro[k : k + 5]
        u = a.mean(axis=0) / np.linalg.norm(a.mean(axis=0))
        ta = sum(np.sum((a_i - 9.81 * u) ** 2) for a_i in a) / 0.02**2
        tw = sum(np.sum(w_i**2) for w_i in w) / 0.003**2
        want_shoe.append((ta + tw) / 5)
        want_ared.append(tw / 5)
    np.testing.assert_allclose(stance_statistic(gyro, acc, cfg), want_shoe, rtol=1e-12)
    ared = ZuptConfig(detector="ared")
    np.testing.assert_allclose(stance_statistic(gyro, acc, ared), want_ared, rtol=1e-12)


def test_stance_covers_every_still_window_and_never_a_gap():
    """Still samples 20-59 of 100 (motion elsewhere), a gap at 40-49: stance exactly 20-39 and 50-59,
    with samples next to the still block in stance when a still window holds them."""
    n = 100
    rng = np.random.default_rng(1)
    gyro = rng.normal(0, 1.0, (n, 3))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + rng.normal(0, 2.0, (n, 3))
    gyro[20:60], acc[20:60] = 0.0, [0.0, 0.0, 9.81]
    gyro[40:50] = np.nan  # non-finite run longer than max_interp_samples: a gap
    imu = prepare_imu(_seq(gyro, acc))
    assert imu.gap[40:50].all()
    stance = detect_stance(imu, ZuptConfig(threshold=1.0))
    want = np.zeros(n, dtype=bool)
    want[20:40] = want[50:60] = True
    np.testing.assert_array_equal(stance, want)
    short = detect_stance(imu, ZuptConfig(threshold=1.0, min_stance_samples=15))
    np.testing.assert_array_equal(short, want & (np.arange(n) < 40))
    # erosion takes 3 samples off both ends of each run (23-36, 53-56), before the run-length rule
    k = np.arange(n)
    eroded = ((k >= 23) & (k < 37)) | ((k >= 53) & (k < 57))
    np.testing.assert_array_equal(detect_stance(imu, ZuptConfig(threshold=1.0, erode_samples=3)), eroded)
    both = detect_stance(imu, ZuptConfig(threshold=1.0, erode_samples=3, min_stance_samples=10))
    np.testing.assert_array_equal(both, eroded & (k < 40))


def test_detector_on_simulated_stops():
    """Phone IMU: stance on >= 98 % of the samples inside the stops (0.5 s margins), none while walking
    faster than 0.3 m/s."""
    seq, _ = _walk()
    imu = prepare_imu(seq)
    stance = detect_stance(imu, ZuptConfig(threshold=SIM_THRESHOLD))
    speed = np.linalg.norm(seq.gt.v_w_m_s, axis=1)
    stops = [s for s in seq.attrs["segments"] if s[0] == "stand"]
    assert len(stops) == 3
    for _, t0, t1, *_ in stops:
        inside = (imu.t_s > max(t0, 0.0) + 0.5) & (imu.t_s < t1 - 0.5)
        assert stance[inside].mean() > 0.98, (t0, t1, stance[inside].mean())
    assert not stance[speed > 0.3].any()


def test_auto_mode_is_on_for_foot_mounted_imus():
    g, a = np.zeros((10, 3)), np.tile([0.0, 0.0, 9.81], (10, 1))
    auto = ZuptConfig()
    assert zupt_enabled(_seq(g, a, imu_mounting="foot"), auto)
    assert zupt_enabled(_seq(g, a).replace(source="pyshoe:/x/2017.mat"), auto)
    assert not zupt_enabled(_seq(g, a, imu_mounting="handheld"), auto)
    assert not zupt_enabled(_seq(g, a), auto)
    assert zupt_enabled(_seq(g, a), ZuptConfig(mode="on"))
    assert not zupt_enabled(_seq(g, a, imu_mounting="foot"), ZuptConfig(mode="off"))


def test_detector_agrees_with_pyshoe_labels(monkeypatch):
    """With PyShoe's detector sigmas (0.00098 m/s^2, 8.73e-5 rad/s, g 9.8029) and each file's tuned
    threshold, the sliding-window detector matches the file's ``zv_shoe_opt`` labels (PyShoe uses
    non-overlapping windows) on >= 95 % of the samples (measured 97.4-98.9 %)."""
    need_real_data(PYSHOE_DIR)
    import scipy.io

    from lio.data.converters.pyshoe import load

    for name in ("2017-11-22-11-49-03", "2017-12-15-17-59-19"):
        path = PYSHOE_DIR / f"{name}.mat"
        m = scipy.io.loadmat(str(path))
        labels = m["zv_shoe_opt"].ravel() > 0.5
        imu = prepare_imu(load(name, path, 200.0))
        monkeypatch.setattr(zupt, "SIGMA_ACC_M_S2", 0.00098)
        monkeypatch.setattr(zupt, "SIGMA_GYRO_RAD_S", 8.7266463e-5)
        cfg = ZuptConfig(threshold=float(np.ravel(m["G_shoe_opt"])[0]))
        stance = detect_stance(imu, cfg, gravity_m_s2=9.8029)
        n = min(stance.shape[0], labels.shape[0])
        assert (stance[:n] == labels[:n]).mean() > 0.95, name


# ---------------------------------------------------------------------------------------------
# ARMSE


def test_armse_hand_computed():
    """gt along x; the estimate (shifted start) goes along y, then turns: aligned at its first point
    >= 0.8 m from the start (sample 1) by -90 deg, errors 0, 0, 1 m -> mean sqrt(1 / 2) / 3."""
    t = np.array([0.0, 1.0, 2.0])
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    est = np.array([[3.0, 4.0, 1.0], [3.0, 5.0, 1.0], [4.0, 6.0, 1.0]])
    assert armse_2d_yaw_aligned(t, est, t, gt) == pytest.approx(np.sqrt(0.5) / 3, rel=1e-12)


def test_armse_ignores_start_and_yaw():
    """A rotated and shifted copy of the ground truth scores 0; a copy shrunk by 10 % about the start
    scores the mean of 0.1 |p| / sqrt(2)."""
    t = np.linspace(0.0, 10.0, 101)
    gt = np.stack([np.cos(t) + t, np.sin(2 * t), 0.1 * t], axis=1)
    c, s = np.cos(1.1), np.sin(1.1)
    est = gt @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [5.0, -2.0, 3.0]
    assert armse_2d_yaw_aligned(t, est, t, gt) == pytest.approx(0.0, abs=1e-12)
    small = 0.9 * (gt - gt[0]) + gt[0]
    want = np.mean(0.1 * np.linalg.norm((gt - gt[0])[:, :2], axis=1) / np.sqrt(2))
    assert armse_2d_yaw_aligned(t, small, t, gt) == pytest.approx(want, rel=1e-9)
    with pytest.raises(LioError):
        armse_2d_yaw_aligned(t, est, t, gt, align_distance_m=0.0)


def test_armse_interpolates_the_estimate_onto_the_ground_truth_times():
    t_gt = np.linspace(0.0, 4.0, 401)
    gt = np.stack([t_gt, np.zeros_like(t_gt), np.zeros_like(t_gt)], axis=1)
    t_est = t_gt[::10]
    est = gt[::10].copy()
    assert armse_2d_yaw_aligned(t_est, est, t_gt, gt) == pytest.approx(0.0, abs=1e-12)


def _glide(duration_s: float = 60.0, speed_m_s: float = 0.5):
    """A foot-mounted IMU that glides at constant speed along x after a 5 s rest (a 2 s smooth start): no
    rotation, specific force = gravity except while speeding up, a phone's white noise. The detector takes
    the glide for stance: every zero-velocity update there is false."""
    from lio.data.sequence import GroundTruth

    rate = 200.0
    t = np.arange(int(duration_s * rate)) / rate
    s = np.clip((t - 5.0) / 2.0, 0.0, 1.0)
    v = speed_m_s * s * s * (3 - 2 * s)  # smoothstep
    a = np.gradient(v, t)
    p = np.cumsum(v) / rate
    rng = np.random.default_rng(0)
    acc = np.stack([a, np.zeros_like(t), np.full_like(t, 9.81)], axis=1) + rng.normal(0, 0.02, (len(t), 3))
    gyro = rng.normal(0, 0.002, (len(t), 3))
    zeros = np.zeros_like(t)
    gt = GroundTruth(
        t,
        np.stack([p, zeros, zeros], axis=1),
        np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1)),
        np.stack([v, zeros, zeros], axis=1),
    )
    return Sequence("glide", ImuData(t, gyro, acc), rate, gt=gt, attrs={"imu_mounting": "foot"})


def test_automatic_zero_velocity_updates_are_dropped_when_the_measurements_contradict_them():
    """The glide: with automatic updates the oracle's velocity updates' NIS rises far above that without
    them, so the run without them is returned, its status saying why; with ``mode: on`` they are kept. A
    walk with true stops keeps them."""
    from dataclasses import replace

    from filter.ekf import EkfConfig, run_ekf
    from filter.frontend import ImuConfig
    from filter.sources import OracleSource
    from lio.metrics import score_trajectory

    seq = _glide()
    gt = seq.gt

    def oracle():
        return OracleSource(gt.t_s, gt.p_w_m, gt.q_wb_xyzw, 0.05, seed=1)

    cfg = EkfConfig(imu=ImuConfig(noise="phone"), meas_cov_scale=1.0, loop="open", zupt=ZuptConfig(threshold=1e3))
    auto = run_ekf(seq, oracle(), cfg)
    forced = run_ekf(seq, oracle(), replace(cfg, zupt=replace(cfg.zupt, mode="on")))
    assert auto.ok and "zero-velocity updates dropped" in str(auto.status) and auto.counters["zupt_dropped"] == 1
    assert auto.zupt is None and forced.zupt is not None and "dropped" not in str(forced.status)
    ate = {k: score_trajectory(r.t_s, r.p_w_m, gt.t_s, gt.p_w_m)["ate_m"] for k, r in (("auto", auto), ("on", forced))}
    assert ate["auto"] < 0.5 * ate["on"], ate
    walk, _ = _walk()
    walk = walk.replace(attrs={**walk.attrs, "imu_mounting": "foot"})
    g = walk.gt
    kept = run_ekf(walk, OracleSource(g.t_s, g.p_w_m, g.q_wb_xyzw, 0.1, seed=0), cfg)
    assert kept.ok and kept.zupt is not None and kept.counters["zupt_dropped"] == 0, kept.status


def test_false_stance_compares_the_mean_nis_with_and_without_the_updates():
    from filter.health import STANCE_NIS_RATIO, HealthConfig, false_stance

    base = np.full(50, 0.1)
    assert "false stance" in false_stance(base * (STANCE_NIS_RATIO + 0.1), base, HealthConfig())
    assert false_stance(base * (STANCE_NIS_RATIO - 0.1), base, HealthConfig()) is None
    assert false_stance(base[:4] * 10, base[:4], HealthConfig()) is None  # too few updates to judge
    assert false_stance(base * 10, base, HealthConfig(enabled=False)) is None
    assert false_stance(np.r_[base * 10, np.nan], base, HealthConfig()) is not None  # non-finite NIS ignored
