"""ATE / RTE / ALE and length normalisation (lio.metrics), cross-checked with evo, and `lio metrics`."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

from lio.errors import LioError
from lio.metrics import (
    MetricOptions,
    ale_m,
    ate_m,
    length_normalised,
    path_length_m,
    rte_m,
    score_trajectory,
)

RATE_HZ = 20.0


def _line(duration_s: float, speed: float, rate_hz: float = RATE_HZ):
    """Straight line along x at constant speed, starting at (1, 2, 0)."""
    t = 5.0 + np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz
    p = np.zeros((t.size, 3))
    p[:, 0] = speed * (t - t[0])
    return t, p + [1.0, 2.0, 0.0]


def _random_walks(n: int = 3000, seed: int = 0):
    """GT and estimate random walks from the same start, on a uniform RATE_HZ grid."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE_HZ
    gt = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    est = gt + np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    est -= est[0] - gt[0]
    return t, est, gt


# ---------------------------------------------------------------- analytic cases


@pytest.mark.parametrize("duration_s", [30.0, 200.0])  # shorter and longer than D = 60 s
def test_line_with_speed_error_has_closed_form_ate_and_rte(duration_s):
    """est runs at (1 + s) x the true speed: e(tau) = v s tau, zero at the start."""
    v, s = 1.5, 0.04
    t, gt = _line(duration_s, v)
    est = gt.copy()
    est[:, 0] = gt[0, 0] + (1 + s) * (gt[:, 0] - gt[0, 0])
    tau = t - t[0]
    n = t.size
    dt = 1.0 / RATE_HZ
    # mean(tau_k^2) for tau_k = k dt, k = 0..n-1
    ate_expected = v * s * dt * np.sqrt((n - 1) * (2 * n - 1) / 6.0)
    assert ate_m(est, gt, MetricOptions()) == pytest.approx(ate_expected, rel=1e-12)
    assert ate_expected == pytest.approx(v * s * np.sqrt(np.mean(tau**2)), rel=1e-12)
    # A linear error drifts v s D over any D-window; the short-sequence rule gives the same.
    assert rte_m(t, est, gt, MetricOptions()) == pytest.approx(v * s * 60.0, rel=1e-9)
    r = score_trajectory(t, est, t, gt)
    assert r["ate_m"] == pytest.approx(ate_expected, rel=1e-12)
    assert r["rte_m"] == pytest.approx(v * s * 60.0, rel=1e-9)
    assert r["length_m"] == pytest.approx(v * duration_s, rel=1e-12)
    assert r["ale_m"] == pytest.approx(s * v * duration_s, rel=1e-9)
    assert r["duration_s"] == pytest.approx(duration_s, rel=1e-12)


def test_short_sequence_rte_is_end_to_end_drift_scaled_to_the_window():
    t, gt = _line(20.0, 1.0)
    est = gt.copy()
    est[:, 1] += np.sin(np.pi * (t - t[0]) / 40.0)  # error 0 at start, 1 m at the end, not linear
    assert rte_m(t, est, gt, MetricOptions()) == pytest.approx(1.0 * 60.0 / 20.0, rel=1e-12)
    assert rte_m(t, est, gt, MetricOptions(rte_window_s=10.0)) < 1.0  # long enough for a 10 s window


def test_rte_interpolates_window_ends_between_samples():
    """Non-uniform GT times: t_k + D falls between samples; a linear error still gives exactly s D."""
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.01, 0.2, 2000))
    gt = np.cumsum(rng.normal(size=(t.size, 3)), axis=0)
    est = gt + 0.01 * (t - t[0])[:, None] * np.array([1.0, 2.0, 2.0])  # |rate| = 0.03 m/s
    assert rte_m(t, est, gt, MetricOptions(rte_window_s=7.3)) == pytest.approx(0.03 * 7.3, rel=1e-9)


def test_constant_offset_is_removed_by_the_start_shift():
    t, gt = _line(100.0, 1.0)
    r = score_trajectory(t, gt + [10.0, -3.0, 2.0], t, gt)
    assert r["ate_m"] == pytest.approx(0.0, abs=1e-12)
    assert r["rte_m"] == pytest.approx(0.0, abs=1e-12)
    assert r["ale_m"] == pytest.approx(0.0, abs=1e-9)


def test_two_d_ignores_height_and_ronin_divides_by_sqrt_dims():
    t, est, gt = _random_walks()
    est_z = est.copy()
    est_z[:, 2] += 5.0 * np.sin(t)
    for f in (lambda o: ate_m(est_z, gt, o), lambda o: rte_m(t, est_z, gt, o)):
        assert f(MetricOptions(dims=2)) != pytest.approx(f(MetricOptions(dims=3)))
        assert f(MetricOptions(dims=2, ronin=True)) == pytest.approx(f(MetricOptions(dims=2)) / np.sqrt(2), rel=1e-12)
        euclid_3d = f(MetricOptions(dims=3))
        assert f(MetricOptions(dims=3, ronin=True)) == pytest.approx(euclid_3d / np.sqrt(3), rel=1e-12)
    # horizontal metrics do not see the height error at all
    assert ate_m(est_z, gt, MetricOptions(dims=2)) == pytest.approx(ate_m(est, gt, MetricOptions(dims=2)), rel=1e-12)
    horizontal = MetricOptions(dims=2)
    assert rte_m(t, est_z, gt, horizontal) == pytest.approx(rte_m(t, est, gt, horizontal), rel=1e-12)
    # RoNIN's formula verbatim: sqrt(mean((est - gt) ** 2)) over the N x 2 components
    assert ate_m(est, gt, MetricOptions(dims=2, ronin=True)) == pytest.approx(
        np.sqrt(np.mean((est[:, :2] - gt[:, :2]) ** 2)), rel=1e-12
    )
    # ALE is a length difference: RoNIN mode leaves it alone
    assert ale_m(t, est, gt, MetricOptions(ronin=True)) == ale_m(t, est, gt, MetricOptions())


def test_circle_length_is_two_pi_r_within_grid_error():
    r, period = 5.0, 100.0
    t = np.arange(0, 100 * int(period) + 1) / 100.0  # 100 Hz, one full turn
    w = 2 * np.pi / period
    p = np.stack([r * np.cos(w * t), r * np.sin(w * t), np.zeros_like(t)], axis=1)
    L = path_length_m(t, p, 1.0)
    n = int(period)  # 1 s grid: n chords of angle 2 pi / n
    assert L == pytest.approx(2 * n * r * np.sin(np.pi / n), rel=1e-12)
    assert abs(L - 2 * np.pi * r) < 2 * np.pi * r * (np.pi / n) ** 2 / 6 * 1.01
    assert path_length_m(t, p, 0.01) == pytest.approx(2 * np.pi * r, rel=1e-6)


def test_length_grid_includes_the_end_point_and_respects_dims():
    t, p = _line(10.5, 2.0)
    p[:, 2] = 0.3 * (t - t[0])  # climbing
    assert path_length_m(t, p, 1.0, dims=2) == pytest.approx(21.0, rel=1e-12)
    assert path_length_m(t, p, 1.0) == pytest.approx(10.5 * np.hypot(2.0, 0.3), rel=1e-12)
    assert path_length_m(t, p, 100.0, dims=2) == pytest.approx(21.0, rel=1e-12)  # grid longer than the span


def test_grid_keeps_gait_bobbing_out_of_the_length():
    """Walking 1.2 m/s with a 2 Hz, 5 cm bounce: the 1 s grid sees the walk, raw samples the bounce too."""
    t = np.arange(0, 60 * 200 + 1) / 200.0
    p = np.stack([1.2 * t, 0 * t, 0.05 * np.sin(2 * np.pi * 2.0 * t)], axis=1)
    assert path_length_m(t, p, 1.0) == pytest.approx(72.0, rel=1e-9)
    assert path_length_m(t, p, 1.0 / 200.0) > 72.0 * 1.05


def test_ale_of_a_scaled_trajectory_is_scale_minus_one_times_length():
    t, _, gt = _random_walks()
    s = 1.3
    est = gt[0] + s * (gt - gt[0])
    opts = MetricOptions(length_grid_s=2.0)
    L = path_length_m(t, gt, 2.0)
    assert ale_m(t, est, gt, opts) == pytest.approx((s - 1) * L, rel=1e-12)
    assert score_trajectory(t, est, t, gt, opts)["ale_m"] == pytest.approx((s - 1) * L, rel=1e-12)


def test_length_normalisation_on_hand_made_numbers():
    per = [
        {"ate_m": 1.0, "rte_m": 2.0, "ale_m": 0.5, "length_m": 100.0},
        {"ate_m": 3.0, "rte_m": 1.0, "ale_m": 1.5, "length_m": 300.0},
    ]
    out = length_normalised(per)
    assert out == pytest.approx(
        {
            "ate_norm": 4.0 / 400.0,
            "rte_norm": 3.0 / 400.0,
            "ale_norm": 2.0 / 400.0,
            "total_length_m": 400.0,
            "sequences": 2,
        }
    )
    # the length-weighted mean of the per-sequence ratios
    assert out["ate_norm"] == pytest.approx((100 * (1.0 / 100) + 300 * (3.0 / 300)) / 400)
    assert length_normalised(per, keys=("ate_m",)) == pytest.approx(
        {"ate_norm": 0.01, "total_length_m": 400.0, "sequences": 2}
    )
    with pytest.raises(LioError, match="rte_m"):
        length_normalised([{"ate_m": 1.0, "ale_m": 1.0, "length_m": 1.0}])
    with pytest.raises(LioError):
        length_normalised([])
    with pytest.raises(LioError, match="total path length"):
        length_normalised([{"ate_m": 1.0, "rte_m": 1.0, "ale_m": 1.0, "length_m": 0.0}])


# ---------------------------------------------------------------- association and guards


def test_estimate_at_another_rate_is_interpolated_onto_gt_times():
    t_gt, gt = _line(100.0, 1.0, rate_hz=100.0)
    t_est, est = _line(100.0, 1.0, rate_hz=10.0)
    r = score_trajectory(t_est, est + [0.0, 0.0, 0.5], t_gt, gt)
    assert r["ate_m"] == pytest.approx(0.0, abs=1e-9)
    assert r["rte_m"] == pytest.approx(0.0, abs=1e-9)
    assert r["length_m"] == pytest.approx(100.0, rel=1e-12)


def test_gt_outside_the_estimate_is_dropped_and_short_overlap_rejected():
    t, gt = _line(100.0, 1.0)
    keep = (t >= t[0] + 30.0) & (t <= t[0] + 90.0)  # 60 % of the GT span
    r = score_trajectory(t[keep], gt[keep], t, gt)
    assert r["duration_s"] == pytest.approx(60.0, rel=1e-12)
    assert r["length_m"] == pytest.approx(60.0, rel=1e-12)
    assert r["ate_m"] == pytest.approx(0.0, abs=1e-12)
    few = (t >= t[0] + 30.0) & (t <= t[0] + 70.0)  # 40 %
    with pytest.raises(LioError, match="covers"):
        score_trajectory(t[few], gt[few], t, gt)
    with pytest.raises(LioError, match="overlaps only 0"):
        score_trajectory(t + 1000.0, gt, t, gt)


def test_tum_rounded_start_time_keeps_the_first_gt_sample():
    t, gt = _line(100.0, 1.0)
    t_gt = t + 1e-10  # GT carries more digits than the %.9f an estimate was written with
    r = score_trajectory(t, gt, t_gt, gt)
    assert r["duration_s"] == pytest.approx(100.0, rel=1e-12)


def test_bad_options_and_inputs_raise_lio_error():
    for kw in ({"rte_window_s": 0.0}, {"length_grid_s": -1.0}, {"dims": 1}, {"rte_window_s": float("nan")}):
        with pytest.raises(LioError):
            MetricOptions(**kw)
    t, gt = _line(10.0, 1.0)
    with pytest.raises(LioError, match="p_est"):
        ate_m(gt[:-1], gt, MetricOptions())
    bad = gt.copy()
    bad[3, 1] = np.nan
    with pytest.raises(LioError, match="non-finite"):
        score_trajectory(t, bad, t, gt)
    with pytest.raises(LioError, match="t_est"):
        score_trajectory(t[::-1], gt, t, gt)


def test_one_hour_at_200_hz_is_scored_on_every_sample():
    """A long estimate on the ground truth's own time stamps: ATE is the RMSE over all samples (its
    speed is measured in tools/, not asserted here)."""
    n = 3600 * 200
    rng = np.random.default_rng(1)
    t = np.arange(n) / 200.0
    gt = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    est = gt + np.cumsum(rng.normal(scale=1e-3, size=(n, 3)), axis=0)
    est += gt[0] - est[0]
    m = score_trajectory(t, est, t, gt)
    assert m["ate_m"] == pytest.approx(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1))), rel=1e-9)
    assert m["duration_s"] == pytest.approx(t[-1])


# ---------------------------------------------------------------- evo cross-check


def _evo(t, p):
    from evo.core.trajectory import PoseTrajectory3D

    q = np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1))  # identity, scalar-first for evo
    return PoseTrajectory3D(positions_xyz=p.copy(), orientations_quat_wxyz=q, timestamps=t.copy())


@pytest.mark.parametrize("seed", [0, 1])
def test_ate_and_rte_agree_with_evo_ape_and_rpe(seed):
    from evo.core.metrics import PoseRelation, Unit
    from evo.main_ape import ape
    from evo.main_rpe import rpe

    t, est, gt = _random_walks(seed=seed)
    ref_e, est_e = _evo(t, gt), _evo(t, est)
    D = 60.0
    ape_rmse = ape(copy.deepcopy(ref_e), copy.deepcopy(est_e), PoseRelation.translation_part, align=False).stats["rmse"]
    rpe_rmse = rpe(
        copy.deepcopy(ref_e),
        copy.deepcopy(est_e),
        PoseRelation.translation_part,
        delta=int(D * RATE_HZ),
        delta_unit=Unit.frames,
        all_pairs=True,
    ).stats["rmse"]
    assert ate_m(est, gt, MetricOptions()) == pytest.approx(ape_rmse, rel=0, abs=1e-9)
    assert rte_m(t, est, gt, MetricOptions(rte_window_s=D)) == pytest.approx(rpe_rmse, rel=0, abs=1e-9)
    # score_trajectory's start shift = evo's origin alignment when rotations are identity
    shifted = est + [3.0, -1.0, 0.5]
    ape_origin = ape(copy.deepcopy(ref_e), _evo(t, shifted), PoseRelation.translation_part, align_origin=True).stats[
        "rmse"
    ]
    r = score_trajectory(t, shifted, t, gt, MetricOptions(rte_window_s=D))
    assert r["ate_m"] == pytest.approx(ape_origin, rel=0, abs=1e-9)
    assert r["rte_m"] == pytest.approx(rpe_rmse, rel=0, abs=1e-9)


def test_two_d_agrees_with_evo_projected_to_the_xy_plane():
    from evo.core.metrics import PoseRelation
    from evo.core.trajectory import Plane
    from evo.main_ape import ape

    t, est, gt = _random_walks(seed=2)
    rmse = ape(_evo(t, gt), _evo(t, est), PoseRelation.translation_part, project_to_plane=Plane.XY).stats["rmse"]
    assert ate_m(est, gt, MetricOptions(dims=2)) == pytest.approx(rmse, rel=0, abs=1e-9)


# ---------------------------------------------------------------- `lio metrics` end to end


def _reference(tmp_path, duration_s: float = 90.0):
    from lio.data.sequence import GroundTruth, ImuData, Sequence, write_sequence

    n_imu = int(duration_s * 200) + 1
    t_imu = np.arange(n_imu) / 200.0
    acc = np.tile([0.0, 0.0, 9.81], (n_imu, 1))
    t_gt = np.arange(int(duration_s * 100) + 1) / 100.0
    w = 2 * np.pi / 60.0
    p_gt = np.stack([4.0 * np.sin(w * t_gt), 4.0 * (1 - np.cos(w * t_gt)), 0.1 * t_gt], axis=1)
    q_gt = np.tile([0.0, 0.0, 0.0, 1.0], (t_gt.size, 1))
    seq = Sequence(
        name="circle",
        imu=ImuData(t_imu, np.zeros((n_imu, 3)), acc),
        imu_rate_hz=200.0,
        gt=GroundTruth(t_gt, p_gt, q_gt),
    )
    return write_sequence(seq, tmp_path / "REF.h5"), t_gt, p_gt


def _run_cli(argv, capsys):
    from lio.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def test_lio_metrics_end_to_end(tmp_path, capsys):
    from lio.trajectory import Trajectory, write_tum

    ref, t_gt, p_gt = _reference(tmp_path)
    # estimate at 20 Hz, 2 % too long a stride in x/y, starting 1 m off (removed by the start shift)
    t_est = np.arange(0, 90 * 20 + 1) / 20.0
    p_est = np.stack([np.interp(t_est, t_gt, p_gt[:, k]) for k in range(3)], axis=1)
    p_est[:, :2] = p_est[0, :2] + 1.02 * (p_est[:, :2] - p_est[0, :2])
    est = write_tum(tmp_path / "est.tum", Trajectory(t_est, p_est + [1.0, 0.0, 0.0]))

    code, out, err = _run_cli(["metrics", str(est), str(ref)], capsys)
    assert code == 0, err
    result = json.loads(out)
    assert set(result) == {"ate_m", "rte_m", "ale_m", "length_m", "duration_s"}
    expected = score_trajectory(t_est, p_est, t_gt, p_gt)
    assert result == pytest.approx(expected, rel=1e-7, abs=1e-8)
    assert result["duration_s"] == pytest.approx(90.0)
    assert result["ate_m"] > 0.01 and result["ale_m"] > 0.01

    code, out, _ = _run_cli(
        ["metrics", str(est), str(ref), "--2d", "--ronin", "--rte-window", "30", "--length-grid", "0.5"], capsys
    )
    assert code == 0
    opts = MetricOptions(rte_window_s=30.0, length_grid_s=0.5, dims=2, ronin=True)
    assert json.loads(out) == pytest.approx(score_trajectory(t_est, p_est, t_gt, p_gt, opts), rel=1e-7, abs=1e-8)

    code, out, _ = _run_cli(["metrics", str(est), str(ref), "--armse"], capsys)
    assert code == 0
    result = json.loads(out)
    from lio.metrics import armse_2d_yaw_aligned

    assert set(result) == {"ate_m", "rte_m", "ale_m", "length_m", "duration_s", "armse_m"}
    assert result["armse_m"] == pytest.approx(armse_2d_yaw_aligned(t_est, p_est, t_gt, p_gt), rel=1e-7)
    assert result["armse_m"] > 0.001


def test_ground_truth_against_itself_scores_zero_via_python_m(tmp_path):
    from lio.trajectory import Trajectory, write_tum

    ref, t_gt, p_gt = _reference(tmp_path, duration_s=40.0)
    est = write_tum(tmp_path / "gt.tum", Trajectory(t_gt, p_gt))
    proc = subprocess.run(
        [sys.executable, "-m", "lio.cli", "metrics", str(est), str(ref)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    for k in ("ate_m", "rte_m", "ale_m"):
        assert result[k] == pytest.approx(0.0, abs=1e-8)
    assert result["length_m"] == pytest.approx(path_length_m(t_gt, p_gt, 1.0), rel=1e-9)
    assert result["duration_s"] == pytest.approx(40.0)


def test_lio_metrics_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    ref, _, _ = _reference(tmp_path, duration_s=10.0)
    missing = tmp_path / "missing.tum"
    code, out, err = _run_cli(["metrics", str(missing), str(ref)], capsys)
    assert code == 2
    assert err.count("\n") == 1 and str(missing) in err and "Traceback" not in err
    bad = tmp_path / "bad.tum"
    bad.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n")
    code, _, err = _run_cli(["metrics", str(bad), str(ref)], capsys)
    assert code == 2 and str(bad) in err and "line 2" in err


def test_error_samples_are_the_samples_behind_ate_and_rte():
    from lio.metrics import MetricOptions, error_samples, score_trajectory

    rng = np.random.default_rng(7)
    t = np.arange(0, 150, 0.05)
    gt = np.cumsum(rng.normal(0, 0.05, (t.size, 3)), axis=0)
    est = gt + np.cumsum(rng.normal(0, 0.01, (t.size, 3)), axis=0)
    m = score_trajectory(t, est, t, gt)
    e = error_samples(t, est, t, gt)
    assert e["ate"].shape == t.shape
    np.testing.assert_allclose(np.sqrt(np.mean(e["ate"] ** 2)), m["ate_m"], rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.mean(e["rte"] ** 2)), m["rte_m"], rtol=1e-12)
    short = error_samples(t[:200], est[:200], t[:200], gt[:200], MetricOptions())
    assert short["rte"].shape == (1,)


# ---------------------------------------------------------------- alignment (none / posyaw / se3 / sim3)


def _rotated_walks(seed: int = 3):
    """An estimate that is the ground truth scaled by 1.03, rotated (yaw 0.4, pitch 0.03, roll -0.02 rad),
    shifted and noisy: every alignment has something to remove."""
    from scipy.spatial.transform import Rotation

    t, est, gt = _random_walks(n=2000, seed=seed)
    R = Rotation.from_euler("ZYX", [0.4, 0.03, -0.02]).as_matrix()
    return t, 1.03 * est @ R.T + [5.0, -2.0, 1.0], gt


@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_se3_and_sim3_ate_agree_with_evo_aligned_ape(align):
    from evo.core.metrics import PoseRelation
    from evo.main_ape import ape

    t, est, gt = _rotated_walks()
    scale = align == "sim3"
    rmse = ape(_evo(t, gt), _evo(t, est), PoseRelation.translation_part, align=True, correct_scale=scale).stats["rmse"]
    r = score_trajectory(t, est, t, gt, MetricOptions(align=align))
    assert r["ate_m"] == pytest.approx(rmse, rel=0, abs=1e-9)
    assert r["ate_m"] < 0.5 * score_trajectory(t, est, t, gt)["ate_m"]


def test_umeyama_matches_evo_in_the_plane_and_in_3d():
    from evo.core.geometry import umeyama_alignment as evo_umeyama

    from lio.geometry import umeyama_alignment

    _, est, gt = _rotated_walks(seed=5)
    for dims in (2, 3):
        for with_scale in (False, True):
            R, tr, s = umeyama_alignment(est[:, :dims], gt[:, :dims], with_scale=with_scale)
            R_e, t_e, s_e = evo_umeyama(est[:, :dims].T, gt[:, :dims].T, with_scale)
            np.testing.assert_allclose(R, R_e, atol=1e-12)
            np.testing.assert_allclose(tr, t_e, atol=1e-9)
            assert s == pytest.approx(s_e, rel=1e-12)


def test_posyaw_recovers_a_known_yaw_and_shift_exactly_and_leaves_pitch():
    from scipy.spatial.transform import Rotation

    from lio.geometry import posyaw_alignment, rot_z

    t, _, gt = _random_walks(n=2000, seed=4)
    psi, shift = 2.5, np.array([10.0, -4.0, 0.7])  # beyond pi/2: the full atan2 range
    est = gt @ rot_z(psi).T + shift
    R, tr = posyaw_alignment(est, gt)
    np.testing.assert_allclose(R, rot_z(-psi), atol=1e-12)
    np.testing.assert_allclose(tr, -rot_z(-psi) @ shift, atol=1e-9)
    yawed = score_trajectory(t, est, t, gt, MetricOptions(align="posyaw"))
    assert yawed["ate_m"] == pytest.approx(0.0, abs=1e-9) and yawed["rte_m"] == pytest.approx(0.0, abs=1e-9)
    assert score_trajectory(t, est, t, gt)["ate_m"] > 1.0  # unaligned: the yaw error stays
    # a pitch error is observable for inertial odometry: posyaw keeps it, se3 removes it
    pitched = gt @ Rotation.from_euler("y", 0.05).as_matrix().T + shift
    ate_posyaw = score_trajectory(t, pitched, t, gt, MetricOptions(align="posyaw"))["ate_m"]
    ate_se3 = score_trajectory(t, pitched, t, gt, MetricOptions(align="se3"))["ate_m"]
    assert ate_posyaw > 0.02 and ate_se3 == pytest.approx(0.0, abs=1e-9)
    # in the plane (dims=2) posyaw is the 2-D rigid fit
    two_d = score_trajectory(t, est, t, gt, MetricOptions(align="posyaw", dims=2))
    assert two_d["ate_m"] == pytest.approx(0.0, abs=1e-9)


def test_ale_is_invariant_to_rigid_alignment_and_rte_to_translation_only():
    """ALE: a rotated, shifted path has the same length; sim3 scales it. RTE compares world-frame
    displacements: the rotation changes it (a pure translation does not: the start shift removes it)."""
    from lio.geometry import umeyama_alignment

    t, est, gt = _rotated_walks(seed=6)
    r = {a: score_trajectory(t, est, t, gt, MetricOptions(align=a)) for a in ("none", "posyaw", "se3", "sim3")}
    for a in ("posyaw", "se3"):
        assert r[a]["ale_m"] == pytest.approx(r["none"]["ale_m"], rel=1e-9)
    _, _, s = umeyama_alignment(est, gt, with_scale=True)
    l_est = path_length_m(t, est)
    assert r["sim3"]["ale_m"] == pytest.approx(abs(s * l_est - path_length_m(t, gt)), rel=1e-9)
    assert r["se3"]["rte_m"] < 0.5 * r["none"]["rte_m"]  # the rotation changes RTE
    for a in r:
        assert r[a]["length_m"] == r["none"]["length_m"] and r[a]["duration_s"] == r["none"]["duration_s"]
    shifted = score_trajectory(t, est + [100.0, 50.0, -3.0], t, gt, MetricOptions(align="se3"))
    assert shifted == pytest.approx(r["se3"], rel=1e-9)


def test_error_samples_follow_the_alignment():
    from lio.metrics import error_samples

    t, est, gt = _rotated_walks(seed=7)
    for a in ("posyaw", "sim3"):
        m = score_trajectory(t, est, t, gt, MetricOptions(align=a))
        e = error_samples(t, est, t, gt, MetricOptions(align=a))
        np.testing.assert_allclose(np.sqrt(np.mean(e["ate"] ** 2)), m["ate_m"], rtol=1e-12)
        np.testing.assert_allclose(np.sqrt(np.mean(e["rte"] ** 2)), m["rte_m"], rtol=1e-12)


def test_bad_alignment_raises_lio_error():
    from lio.metrics import align_estimate

    with pytest.raises(LioError):
        MetricOptions(align="umeyama")
    with pytest.raises(LioError, match="unknown alignment"):
        align_estimate(np.zeros((3, 3)), np.zeros((3, 3)), "umeyama")
    t = np.arange(10.0)
    still = np.zeros((10, 3))
    with pytest.raises(LioError, match="do not span a line"):
        score_trajectory(t, still, t, np.outer(t, [1.0, 0.0, 0.0]), MetricOptions(align="sim3"))


def test_lio_metrics_align_option(tmp_path, capsys):
    from lio.cli.choices import Align
    from lio.metrics import ALIGNMENTS
    from lio.trajectory import Trajectory, write_tum

    assert tuple(a.value for a in Align) == ALIGNMENTS
    ref, t_gt, p_gt = _reference(tmp_path)
    t_est = np.arange(0, 90 * 20 + 1) / 20.0
    p_est = np.stack([np.interp(t_est, t_gt, p_gt[:, k]) for k in range(3)], axis=1)
    from lio.geometry import rot_z

    p_est = 1.02 * p_est @ rot_z(0.3).T
    est = write_tum(tmp_path / "est.tum", Trajectory(t_est, p_est))
    ates = {}
    for a in ALIGNMENTS:
        code, out, err = _run_cli(["metrics", str(est), str(ref), "--align", a], capsys)
        assert code == 0, err
        expected = score_trajectory(t_est, p_est, t_gt, p_gt, MetricOptions(align=a))
        assert json.loads(out) == pytest.approx(expected, rel=1e-7, abs=1e-8)
        ates[a] = expected["ate_m"]
    assert ates["none"] > ates["posyaw"] > ates["sim3"] and ates["se3"] <= ates["posyaw"] + 1e-12
    code, _, err = _run_cli(["metrics", str(est), str(ref), "--align", "umeyama"], capsys)
    assert code == 2 and "--align" in err


def test_bootstrap_interval_of_the_length_normalised_error():
    """Equal ratios on every sequence: the interval collapses onto them; otherwise it holds the point estimate
    and agrees with scipy's percentile bootstrap of the same ratio of sums (another random stream)."""
    from scipy.stats import bootstrap

    from lio.metrics import bootstrap_interval, length_normalised

    same = [{"length_m": L, "ate_m": 0.02 * L} for L in (10.0, 30.0, 55.0)]
    lo, hi = bootstrap_interval(same)
    assert lo == pytest.approx(0.02) and hi == pytest.approx(0.02)
    rng = np.random.default_rng(3)
    rows = [
        {"length_m": L, "ate_m": a} for L, a in zip(rng.uniform(10, 60, 30), rng.uniform(0.1, 3.0, 30), strict=True)
    ]
    lo, hi = bootstrap_interval(rows)
    point = length_normalised(rows, ("ate_m",))["ate_norm"]
    assert lo < point < hi
    m, L = np.array([r["ate_m"] for r in rows]), np.array([r["length_m"] for r in rows])
    ref = bootstrap(
        (m, L),
        lambda a, b, axis=-1: a.sum(axis) / b.sum(axis),
        paired=True,
        vectorized=True,
        method="percentile",
        n_resamples=4000,
        random_state=1,
    ).confidence_interval
    assert lo == pytest.approx(ref.low, rel=0.05) and hi == pytest.approx(ref.high, rel=0.05)
    assert bootstrap_interval(rows, level=0.5)[1] - bootstrap_interval(rows, level=0.5)[0] < hi - lo
    with pytest.raises(LioError):
        bootstrap_interval([])
