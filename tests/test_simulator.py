"""The pedestrian simulator: exactness of the IMU against the truth, noise levels, realism, I/O."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lio.data.imu_model import (
    GM_ADEV_PEAK_RATIO,
    IMU_GRADES,
    ImuErrorModel,
    allan_deviation,
    apply_imu_errors,
    sample_imu_errors,
)
from lio.data.sequence import read_sequence
from lio.data.simulator import (
    SIMULATOR_SOURCE,
    sequence_seed,
    simulate_dataset,
    simulate_sequence,
    simulate_sequence_with_truth,
)
from lio.data.splits import read_splits
from lio.errors import LioError
from lio.geometry import gravity_w

G = 9.81


# ---------------------------------------------------------------------------------------------
# A strapdown integrator written independently of the simulator.


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    x1, y1, z1, w1 = a
    x2, y2, z2, w2 = b
    return np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )


def _rotmat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def strapdown_rk4(dt, gyro, acc, q0, v0, p0, gyro_mid=None, acc_mid=None):
    """Classic RK4 on q' = q (x) [w, 0] / 2, v' = R f + g, p' = v, one step per IMU sample.

    Midpoint inputs default to 4-point (cubic) interpolation of the samples, which keeps the
    scheme 4th order with nothing but the 200 Hz samples.
    """
    n = gyro.shape[0]

    def cubic_mid(x):
        m = 0.5 * (x[:-1] + x[1:])
        m[1:-1] = (-x[:-3] + 9 * x[1:-2] + 9 * x[2:-1] - x[3:]) / 16.0
        return m

    gm = cubic_mid(gyro) if gyro_mid is None else gyro_mid
    am = cubic_mid(acc) if acc_mid is None else acc_mid
    g_w = gravity_w(G)

    def f(q, v, w, a):
        return 0.5 * _qmul(q, np.array([w[0], w[1], w[2], 0.0])), _rotmat(q) @ a + g_w, v

    q, v, p = np.array(q0, float), np.array(v0, float), np.array(p0, float)
    Q, P = [q], [p]
    for k in range(n - 1):
        k1 = f(q, v, gyro[k], acc[k])
        k2 = f(q + 0.5 * dt * k1[0], v + 0.5 * dt * k1[1], gm[k], am[k])
        k3 = f(q + 0.5 * dt * k2[0], v + 0.5 * dt * k2[1], gm[k], am[k])
        k4 = f(q + dt * k3[0], v + dt * k3[1], gyro[k + 1], acc[k + 1])
        q = q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        q /= np.linalg.norm(q)
        p = p + dt / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        v = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        Q.append(q)
        P.append(p)
    return np.array(Q), np.array(P)


def _errors(seq, Q, P):
    pos = np.linalg.norm(P - seq.gt.p_w_m, axis=1)
    rot = (Rotation.from_quat(Q).inv() * Rotation.from_quat(seq.gt.q_wb_xyzw)).magnitude()
    return pos.max(), np.degrees(rot.max())


def _first_seed_with(placement: str) -> int:
    for seed in range(50):
        seq = simulate_sequence_with_truth("x", 60.0, seed, "ideal")[0]
        if seq.attrs["device_placement"] == placement and not seq.attrs["device_placement_changes"]:
            return seed
    raise AssertionError(placement)


# ---------------------------------------------------------------------------------------------
# Exactness: the noise-free IMU integrates back onto the truth.


@pytest.mark.parametrize("placement", ["pocket", "handheld"])
def test_ideal_imu_integrates_to_truth_over_60s(placement):
    seed = _first_seed_with(placement)
    seq = simulate_sequence("x", 60.0, seed, imu_grade="ideal")
    gt = seq.gt
    assert np.array_equal(gt.t_s, seq.imu.t_s)
    Q, P = strapdown_rk4(
        1.0 / seq.imu_rate_hz, seq.imu.gyro_rad_s, seq.imu.acc_m_s2, gt.q_wb_xyzw[0], gt.v_w_m_s[0], gt.p_w_m[0]
    )
    pos_err, rot_err_deg = _errors(seq, Q, P)
    length = seq.attrs["path_length_m"]
    assert length > 30.0
    # measured: <= 4.4 mm and <= 1.2e-4 deg over 60 s (pocket, the most agitated placement)
    assert pos_err < 0.01, (pos_err, length)
    assert rot_err_deg < 1e-3


def test_exact_midpoints_tighten_the_bound():
    """With the truth's own midpoint values the only error left is RK4's: sub-millimetre level."""
    seed = _first_seed_with("pocket")
    seq, truth = simulate_sequence_with_truth("x", 30.0, seed, imu_grade="ideal")
    t = seq.imu.t_s
    mid = truth.motion.evaluate(0.5 * (t[:-1] + t[1:]))
    gt = seq.gt
    Q, P = strapdown_rk4(
        t[1] - t[0],
        seq.imu.gyro_rad_s,
        seq.imu.acc_m_s2,
        gt.q_wb_xyzw[0],
        gt.v_w_m_s[0],
        gt.p_w_m[0],
        gyro_mid=mid["omega_b"],
        acc_mid=mid["f_b"],
    )
    pos_err, rot_err_deg = _errors(seq, Q, P)
    assert pos_err < 1e-3
    assert rot_err_deg < 1e-5


def test_truth_is_self_consistent():
    """gt/v is the derivative of gt/p; the quaternions are unit and sign-continuous."""
    seq = simulate_sequence("x", 20.0, 3, imu_grade="ideal")
    gt = seq.gt
    dt = 1.0 / seq.imu_rate_hz
    v_fd = (gt.p_w_m[2:] - gt.p_w_m[:-2]) / (2 * dt)
    assert np.max(np.abs(v_fd - gt.v_w_m_s[1:-1])) < 2e-3
    assert np.allclose(np.linalg.norm(gt.q_wb_xyzw, axis=1), 1.0)
    assert np.min(np.sum(gt.q_wb_xyzw[1:] * gt.q_wb_xyzw[:-1], axis=1)) > 0.99
    assert np.allclose(gt.p_w_m[0], 0.0)


# ---------------------------------------------------------------------------------------------
# Noise levels: Allan deviation of a long static record.


def _expected_adev(N, B, K, T, tau):
    x = tau / T
    sigma = B / GM_ADEV_PEAK_RATIO
    return np.sqrt(N**2 / tau + sigma**2 * (2 * x - 3 + 4 * np.exp(-x) - np.exp(-2 * x)) / x**2 + K**2 * tau / 3)


@pytest.mark.parametrize("grade", ["phone", "consumer"])
def test_allan_deviation_matches_model(grade):
    m = IMU_GRADES[grade]
    rate = 100.0
    n = int(2 * 3600 * rate)  # two hours, static
    err = sample_imu_errors(m, n, rate, np.random.default_rng(11))
    f_static = np.tile([0.0, 0.0, G], (n, 1))
    gyro, acc = apply_imu_errors(np.zeros((n, 3)), f_static, err)
    taus = np.array([0.05, 0.1, 0.3, 1.0, 1.8927 * m.gyro_bias_correlation_time_s])
    for x, N, B, K, T in (
        (
            gyro,
            m.gyro_noise_density_rad_s_sqrthz,
            m.gyro_bias_instability_rad_s,
            m.gyro_bias_random_walk_rad_s2_sqrthz,
            m.gyro_bias_correlation_time_s,
        ),
        (
            acc,
            m.acc_noise_density_m_s2_sqrthz,
            m.acc_bias_instability_m_s2,
            m.acc_bias_random_walk_m_s3_sqrthz,
            m.acc_bias_correlation_time_s,
        ),
    ):
        tt, ad = allan_deviation(x, rate, taus)
        assert np.allclose(tt, taus, rtol=1e-3)
        short = ad[:4]  # per axis, white-noise region: N / sqrt(tau)
        assert np.all(np.abs(short / (N / np.sqrt(tt[:4, None])) - 1.0) < 0.15), short
        # at the Gauss-Markov peak the whole model (white + GM + random walk), axis mean
        ratio = ad[4].mean() / _expected_adev(N, B, K, T, tt[4])
        assert 0.75 < ratio < 1.25, ratio
        # the floor of the curve sits near the datasheet bias instability
        _, full = allan_deviation(x, rate)
        floor = full.mean(axis=1).min()
        assert 0.6 * B < floor < 1.3 * B, (floor, B)


def test_turn_on_bias_and_scale_statistics():
    m = IMU_GRADES["phone"]
    rng = np.random.default_rng(5)
    draws = [sample_imu_errors(m, 50, 200.0, rng) for _ in range(400)]
    on = np.array([d.gyro_turn_on_rad_s for d in draws])
    assert abs(on.std() / m.gyro_turn_on_bias_sigma_rad_s - 1) < 0.1
    acc_on = np.array([d.acc_turn_on_m_s2 for d in draws])
    assert abs(acc_on.std() / m.acc_turn_on_bias_sigma_m_s2 - 1) < 0.1
    sc = np.array([d.gyro_scale for d in draws])
    assert abs(sc.std() / m.gyro_scale_error_sigma - 1) < 0.1
    # the total bias at the start is turn-on + stationary Gauss-Markov (random walk starts at 0)
    b0 = np.array([d.gyro_bias_rad_s[0] for d in draws])
    expect = np.hypot(m.gyro_turn_on_bias_sigma_rad_s, m.gyro_bias_gm_sigma_rad_s)
    assert abs(b0.std() / expect - 1) < 0.1
    # within a run the turn-on part is a constant: bias minus turn-on stays at the GM/RW scale
    d = draws[0]
    dev = d.gyro_bias_rad_s - d.gyro_turn_on_rad_s
    assert np.abs(dev).max() < 6 * m.gyro_bias_gm_sigma_rad_s


def test_ideal_grade_has_no_errors():
    m = IMU_GRADES["ideal"]
    e = sample_imu_errors(m, 100, 200.0, np.random.default_rng(0))
    for arr in (e.gyro_bias_rad_s, e.acc_bias_m_s2, e.gyro_noise_rad_s, e.acc_noise_m_s2, e.gyro_scale, e.acc_scale):
        assert not np.any(arr)


def test_error_model_rejects_negative_values():
    with pytest.raises(LioError):
        ImuErrorModel(gyro_noise_density_rad_s_sqrthz=-1.0)
    with pytest.raises(LioError):
        simulate_sequence("x", 10.0, 0, imu_grade="tactical")


# ---------------------------------------------------------------------------------------------
# Rest, determinism, realism.


def test_at_rest_the_imu_reads_gravity_and_the_bias():
    seq, truth = simulate_sequence_with_truth("x", 20.0, 2, imu_grade="phone")
    rest = seq.imu.t_s < truth.plan.rest_s
    assert rest.sum() >= 2.0 * seq.imu_rate_hz
    acc_norm = np.linalg.norm(seq.imu.acc_m_s2[rest], axis=1)
    assert abs(acc_norm.mean() - G) < 0.15
    gyro = seq.imu.gyro_rad_s[rest]
    assert np.linalg.norm(gyro.mean(axis=0)) < 0.02
    # the mean at rest is the true bias (attrs) up to white noise
    b0 = np.array(seq.attrs["true_gyro_bias_rad_s_start"])
    n_sigma = IMU_GRADES["phone"].gyro_noise_density_rad_s_sqrthz * np.sqrt(seq.imu_rate_hz / rest.sum())
    assert np.all(np.abs(gyro.mean(axis=0) - b0) < 5 * n_sigma + 1e-5)
    # noise-free: exactly still
    ideal = simulate_sequence("x", 20.0, 2, imu_grade="ideal")
    assert np.abs(ideal.imu.gyro_rad_s[rest]).max() < 1e-6
    assert np.abs(np.linalg.norm(ideal.imu.acc_m_s2[rest], axis=1) - G).max() < 1e-6
    assert np.abs(ideal.gt.v_w_m_s[rest]).max() < 1e-6


def test_deterministic_per_seed_and_seeds_differ():
    a = simulate_sequence("x", 15.0, 7)
    b = simulate_sequence("x", 15.0, 7)
    c = simulate_sequence("x", 15.0, 8)
    for x, y in (
        (a.imu.gyro_rad_s, b.imu.gyro_rad_s),
        (a.imu.acc_m_s2, b.imu.acc_m_s2),
        (a.gt.p_w_m, b.gt.p_w_m),
        (a.device_q_wb_xyzw, b.device_q_wb_xyzw),
    ):
        assert np.array_equal(x, y)
    assert a.attrs == b.attrs
    assert not np.allclose(a.imu.acc_m_s2, c.imu.acc_m_s2)
    assert not np.allclose(a.gt.p_w_m, c.gt.p_w_m)
    # the walk does not depend on the IMU grade: separate random streams
    d = simulate_sequence("x", 15.0, 7, imu_grade="ideal")
    assert np.array_equal(a.gt.p_w_m, d.gt.p_w_m)
    assert not np.array_equal(a.imu.gyro_rad_s, d.imu.gyro_rad_s)


def _walk_windows(min_len_s=16.0, seeds=range(6), duration_s=200.0):
    """(sequence, truth, segment, mask) for long interior stretches of walking at a steady speed."""
    for seed in seeds:
        seq, truth = simulate_sequence_with_truth("x", duration_s, seed, imu_grade="phone")
        for seg in truth.plan.segments:
            if seg.kind != "walk" or seg.t1_s > duration_s or seg.t1_s - seg.t0_s < min_len_s:
                continue
            t = seq.imu.t_s
            mask = (t > seg.t0_s + 3.5) & (t < seg.t1_s - 3.5)
            yield seq, truth, seg, mask


def _peak_hz(x, rate, lo, hi):
    x = (x - x.mean()) * np.hanning(x.size)
    nfft = 1 << 16
    spec = np.abs(np.fft.rfft(x, nfft))
    fr = np.fft.rfftfreq(nfft, 1.0 / rate)
    band = (fr >= lo) & (fr <= hi)
    return fr[band][np.argmax(spec[band])]


def test_cadence_from_vertical_acceleration():
    found, pocket = [], 0
    for seq, truth, seg, m in _walk_windows():
        assert 0.8 <= seg.speed_m_s <= 1.8
        R = Rotation.from_quat(seq.gt.q_wb_xyzw[m])
        if seq.attrs["device_placement"] == "pocket" or seq.attrs["device_placement_changes"]:
            # in a pocket the thigh swing (stride = half the cadence) and its harmonics dominate
            # the vertical acceleration; the swing shows as the rate about the lateral axis
            psi = truth.motion.evaluate(seq.imu.t_s[m])["heading"]
            w = R.apply(seq.imu.gyro_rad_s[m])
            swing = -np.sin(psi) * w[:, 0] + np.cos(psi) * w[:, 1]
            f_stride = _peak_hz(swing, seq.imu_rate_hz, 0.6, 1.3)
            assert abs(f_stride - seg.cadence_hz / 2) < 0.06, (f_stride, seg)
            pocket += 1
            continue
        a_up = R.apply(seq.imu.acc_m_s2[m])[:, 2] - G  # world vertical acceleration from the IMU
        f_est = _peak_hz(a_up, seq.imu_rate_hz, 1.2, 2.8)
        assert 1.5 <= f_est <= 2.3, f_est
        assert abs(f_est - seg.cadence_hz) < 0.08, (f_est, seg)
        found.append((seg.speed_m_s, f_est))
    assert len(found) >= 5 and pocket >= 1
    v, f = np.array(found).T
    slope = np.polyfit(v, f, 1)[0]
    assert 0.3 < slope < 0.9, slope  # cadence rises with speed (1.6 -> 2.2 steps/s over 0.8 -> 1.8 m/s)
    step_len = v / f
    assert np.all((step_len > 0.45) & (step_len < 0.9))


def test_sway_at_half_cadence_and_bounce_amplitude():
    checked = 0
    for seq, truth, seg, m in _walk_windows():
        if seq.attrs["device_placement"] != "handheld" or seq.attrs["device_placement_changes"]:
            continue
        t = seq.imu.t_s[m]
        if any(tr.t0_s < t[-1] and tr.t0_s + tr.duration_s > t[0] for tr in truth.plan.turns):
            continue  # a turn swings the lever arm sideways
        st = truth.motion.evaluate(seq.imu.t_s[m])
        psi = st["heading"]
        lateral = -np.sin(psi) * st["v"][:, 0] + np.cos(psi) * st["v"][:, 1]
        f_sway = _peak_hz(lateral, seq.imu_rate_hz, 0.6, 1.4)
        assert abs(f_sway - seg.cadence_hz / 2) < 0.08, (f_sway, seg.cadence_hz)
        z = st["p"][:, 2] - np.polyval(np.polyfit(seq.imu.t_s[m], st["p"][:, 2], 3), seq.imu.t_s[m])
        assert 0.005 < np.percentile(np.abs(z), 99) < 0.05  # a few cm of bounce
        checked += 1
    assert checked >= 1


def test_realism_features_over_a_long_walk():
    seq, truth = simulate_sequence_with_truth("x", 600.0, 1)
    plan = truth.plan
    kinds = {s.kind for s in plan.segments}
    assert {"stand", "walk"} <= kinds
    assert seq.attrs["time_standing_s"] > 10.0
    assert any(abs(t.angle_rad) > np.radians(80) for t in plan.turns)
    assert any(abs(t.angle_rad) < np.radians(60) for t in plan.turns)
    speed = np.linalg.norm(seq.gt.v_w_m_s[:, :2], axis=1)
    assert np.percentile(speed, 95) < 2.2 and np.median(speed) > 0.6
    # speed changes smoothly: bounded horizontal acceleration of the (smoothed) speed profile
    assert np.abs(np.diff(truth.grid["speed"]) * 500.0).max() < 1.5
    gyro = np.linalg.norm(seq.imu.gyro_rad_s, axis=1)
    assert 0.5 < np.percentile(gyro, 99) < 10.0
    # several placements over a handful of seeds, with mid-sequence changes somewhere
    placements, changes = set(), 0
    for s in range(12):
        p = simulate_sequence_with_truth("x", 120.0, s, "ideal")[1].plan
        placements |= set(p.placements)
        changes += len(p.changes)
    assert placements == {"handheld", "pocket", "bag"}
    assert changes >= 1


def test_stairs_and_slopes_change_height():
    climbs = []
    for s in range(10):
        seq, truth = simulate_sequence_with_truth("x", 120.0, s, "ideal")
        for seg in truth.plan.segments:
            if seg.kind == "stairs" and seg.t1_s < 118:
                t = seq.imu.t_s
                i0, i1 = np.searchsorted(t, [seg.t0_s + 1.5, seg.t1_s - 1.5])
                dz = seq.gt.p_w_m[i1, 2] - seq.gt.p_w_m[i0, 2]
                expected = seg.grade * seg.speed_m_s * (t[i1] - t[i0])
                climbs.append((dz, expected))
    assert climbs
    for dz, expected in climbs:
        assert abs(dz - expected) < 0.15 + 0.1 * abs(expected)
        assert abs(dz) > 0.3


def test_device_orientation_estimate_drifts_slightly():
    seq, truth = simulate_sequence_with_truth("x", 120.0, 4)
    err = (Rotation.from_quat(seq.device_q_wb_xyzw) * Rotation.from_quat(seq.gt.q_wb_xyzw).inv()).as_rotvec()
    assert np.allclose(err[0], 0.0, atol=1e-9)
    assert np.degrees(np.abs(err[:, :2]).max()) < 1.5
    assert 0.0 < np.degrees(np.abs(err[:, 2]).max()) < 6.0
    assert np.allclose(err, truth.device_error_rotvec_w, atol=1e-9)


@pytest.mark.slow
def test_ten_minutes_simulate_fast():
    t0 = time.perf_counter()
    seq = simulate_sequence("x", 600.0, 0)
    elapsed = time.perf_counter() - t0
    assert len(seq.imu) == 120001
    assert elapsed < 5.0, elapsed


# ---------------------------------------------------------------------------------------------
# Data set writer and CLI.


def test_simulate_dataset_writes_files_and_splits(tmp_path):
    out = simulate_dataset(tmp_path / "sim", n_sequences=3, duration_s=8.0, seed=4, progress=False)
    files = sorted(p.name for p in out.glob("*.h5"))
    assert files == ["sim_000.h5", "sim_001.h5", "sim_002.h5"]
    splits = read_splits(out)
    assert sorted(splits["train"] + splits["val"] + splits["test"]) == ["sim_000", "sim_001", "sim_002"]
    assert all(len(splits[k]) == 1 for k in ("train", "val", "test"))
    assert json.loads((out / "splits.json").read_text())["method"] == "random 8:1:1, seed 4"
    seq = read_sequence(out / "sim_001.h5")
    assert seq.source == SIMULATOR_SOURCE
    assert seq.gt is not None and seq.gt.v_w_m_s is not None and seq.device_q_wb_xyzw is not None
    assert seq.attrs["seed"] == sequence_seed(4, 1)
    assert seq.attrs["imu_grade"] == "phone"
    assert len(seq.attrs["true_acc_bias_m_s2_end"]) == 3
    # one file on its own is reproducible from its stored seed
    again = simulate_sequence("sim_001", 8.0, seq.attrs["seed"])
    assert np.allclose(again.imu.gyro_rad_s, seq.imu.gyro_rad_s)
    # a non-empty folder is refused, nothing is left half-written
    with pytest.raises(LioError):
        simulate_dataset(out, n_sequences=1, duration_s=5.0, seed=0, progress=False)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_cli_simulate(tmp_path, capsys):
    from lio.cli import main

    out = tmp_path / "cli_sim"
    with pytest.raises(SystemExit) as ok:
        main(["simulate", str(out), "--sequences", "3", "--duration", "20"])
    assert ok.value.code in (0, None)
    assert len(list(out.glob("*.h5"))) == 3 and (out / "splits.json").is_file()
    with pytest.raises(SystemExit) as bad:
        main(["simulate", str(out), "--sequences", "3", "--duration", "20"])
    assert bad.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()  # progress bars go to stderr too
    assert err[-1].startswith("lio: error:") and "not empty" in err[-1]
    assert not any("Traceback" in line for line in err)
