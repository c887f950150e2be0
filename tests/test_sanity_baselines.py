"""The sanity baselines ``motionless`` and ``imu_only`` and the short-horizon RTE (``rte_5s_m``), against
truth computed here."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lio.data.sequence import ImuData, write_sequence
from lio.data.simulator import simulate_sequence
from lio.errors import LioError
from lio.pipeline import run_methods, score_runs


def _quiet(msg: str) -> None:
    pass


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A 20 s simulated walk, with its phone-grade IMU and with an ideal (noise-free) one (same seed: same walk)."""
    d = tmp_path_factory.mktemp("sanity")
    out = {}
    for grade in ("phone", "ideal"):
        seq = simulate_sequence(f"walk_{grade}", 20.0, seed=1, imu_grade=grade)
        out[grade] = (write_sequence(seq, d / f"walk_{grade}.h5"), seq)
    return out


def test_motionless_holds_the_first_pose_and_scores_its_distance_from_the_start(walk):
    """ATE = RMSE of ||p_gt(t) - p_gt(t0)||, RTE 5 s = RMSE of the ground truth's own 5 s displacements,
    ALE = the path length: computed here from the ground truth alone."""
    f, seq = walk["phone"]
    gt = seq.gt
    runs = run_methods(f, seq, ["motionless"], oracle_sigma_m_s=0.1, log=_quiet)
    traj = runs["motionless"].trajectory
    assert runs["motionless"].status.usable
    np.testing.assert_array_equal(traj.t_s, gt.t_s)
    assert np.all(traj.p_w_m == gt.p_w_m[0]) and np.all(traj.q_wb_xyzw == gt.q_wb_xyzw[0])
    m = score_runs(seq, runs)["methods"]["motionless"]
    d = gt.p_w_m - gt.p_w_m[0]
    assert m["ate_m"] == pytest.approx(np.sqrt(np.mean(np.sum(d**2, axis=1))), rel=1e-12)
    k = int(round(5.0 * seq.imu_rate_hz))  # the ground truth is on the 200 Hz IMU grid
    disp = gt.p_w_m[k:] - gt.p_w_m[:-k]
    assert m["rte_5s_m"] == pytest.approx(np.sqrt(np.mean(np.sum(disp**2, axis=1))), rel=1e-9)
    assert m["ale_m"] == pytest.approx(score_runs(seq, runs)["length_m"], rel=1e-12)


def test_imu_only_follows_an_ideal_imu_and_drifts_on_a_phone_grade_one(walk):
    """Pure strapdown from the ground-truth start: on the noise-free IMU the 20 s walk is tracked to under
    5 mm ATE (measured 0.3 - 0.9 mm over seeds 0-5), on the phone-grade IMU of the same walk it drifts by
    metres (measured ATE 2.8 - 9.6 m)."""
    scores = {}
    for grade, (f, seq) in walk.items():
        runs = run_methods(f, seq, ["imu_only"], oracle_sigma_m_s=0.1, log=_quiet)
        r = runs["imu_only"]
        assert r.status.usable and np.all(np.isfinite(r.trajectory.p_w_m))
        np.testing.assert_allclose(r.trajectory.p_w_m[0], seq.gt.p_w_m[0], atol=1e-12)
        np.testing.assert_allclose(np.diff(r.trajectory.t_s), 0.05, atol=1e-9)  # the EKF's clone rate, 20 Hz
        scores[grade] = score_runs(seq, runs)["methods"]["imu_only"]
    assert scores["ideal"]["ate_m"] < 5e-3
    assert scores["phone"]["ate_m"] > 0.5 and scores["phone"]["ate_m"] > 100 * scores["ideal"]["ate_m"]


def test_imu_only_holds_attitude_and_velocity_across_a_gap(walk):
    """100 missing IMU samples (0.5 s) are a gap: its 101 steps are bridged at constant velocity (the
    positions there on a straight line), and the run stays finite and ok."""
    from filter.imu_only import run_imu_only

    _, seq = walk["ideal"]
    keep = np.ones(len(seq.imu.t_s), bool)
    keep[2000:2100] = False
    imu = ImuData(seq.imu.t_s[keep], seq.imu.gyro_rad_s[keep], seq.imu.acc_m_s2[keep])
    r = run_imu_only(dataclasses.replace(seq, imu=imu, device_q_wb_xyzw=None), output_rate_hz=200.0)
    assert r.counters["imu_only_gap_steps"] == 101 and r.status.usable
    assert np.all(np.isfinite(r.p_w_m))
    inside = (r.t_s >= seq.imu.t_s[1999] - 1e-9) & (r.t_s <= seq.imu.t_s[2100] + 1e-9)
    p = r.p_w_m[inside]
    np.testing.assert_allclose(np.diff(p, 2, axis=0), 0.0, atol=1e-9)
    assert np.all(r.v_w_m_s[inside] == r.v_w_m_s[inside][0])


@pytest.mark.parametrize("method", ["motionless", "imu_only"])
def test_a_sequence_without_ground_truth_is_refused_in_one_line(walk, method):
    from lio.pipeline import check_sequence

    _, seq = walk["phone"]
    no_gt = dataclasses.replace(seq, gt=None)
    with pytest.raises(LioError) as e:
        check_sequence(no_gt, "walk.h5", ["ekf", method], oracle=False, init="static")
    text = str(e.value)
    assert "\n" not in text and method in text and "ground truth" in text
    check_sequence(no_gt, "walk.h5", ["ekf"], oracle=False, init="static")  # the EKF alone needs none


def test_registry_attributes_and_orientation_labels():
    from lio.estimators import ESTIMATORS, orientation_of
    from lio.pipeline import GT_METHODS, NETWORK_METHODS
    from lio.settings import load_filter_settings

    assert GT_METHODS == ("network", "network_rts", "network_ekf_att", "motionless", "imu_only")
    assert "motionless" not in NETWORK_METHODS and "imu_only" not in NETWORK_METHODS
    for m in ("motionless", "imu_only"):
        e = ESTIMATORS[m]
        assert e.needs_gt and not e.needs_network and e.settings_section is None and not e.uses_filter_orientation
    device = dataclasses.replace(load_filter_settings(None, oracle=True), network_orientation_source="device")
    assert orientation_of("motionless", device) == "gt" and orientation_of("imu_only", device) == "imu"
    assert orientation_of("network", device) == "device" and orientation_of("ekf", device) == "filter"


def test_rte_5s_of_a_constant_velocity_error_is_its_displacement_over_5_s(make_sequence):
    """An estimate whose velocity is off by dv: the displacement error over any 5 s is |dv| * 5; the 60 s
    RTE of the 30 s sequence is the end-to-end drift scaled to 60 s, |dv| * 30 * 60 / 30."""
    from lio.results import EstimatorResult
    from lio.status import OK
    from lio.trajectory import Trajectory

    seq = make_sequence(duration_s=30.0, rate_hz=100.0)
    gt = seq.gt
    dv = np.array([0.03, -0.04, 0.0])  # |dv| = 0.05 m/s
    est = Trajectory(gt.t_s, gt.p_w_m + dv * (gt.t_s - gt.t_s[0])[:, None], gt.q_wb_xyzw)
    m = score_runs(seq, {"biased": EstimatorResult("biased", est, OK, 0.0)})["methods"]["biased"]
    assert m["rte_5s_m"] == pytest.approx(0.05 * 5.0, rel=1e-9)
    assert m["rte_m"] == pytest.approx(0.05 * 60.0, rel=1e-9)
    from lio.metrics import SHORT_RTE_WINDOW_S

    assert SHORT_RTE_WINDOW_S == 5.0


def test_summary_length_normalises_the_5s_rte_and_the_tables_show_it():
    from lio.evaluation import _table, method_table, summarise

    def row(name, length, rte5):
        m = {"ate_m": 1.0, "rte_m": 2.0, "ale_m": 0.5, "status": "ok"}
        return {"sequence": name, "length_m": length, "methods": {"ekf": {**m, "rte_5s_m": rte5}}}

    rep = summarise("test", [row("a", 100.0, 0.3), row("b", 50.0, 0.6)], ["ekf"], {"ekf": "filter"})
    js = rep.to_json()
    assert js["rte_5s_norm"] == {"ekf": pytest.approx(0.9 / 150.0)} and rep.rte_5s_norm == js["rte_5s_norm"]
    assert set(js["methods"]["ekf"]) == {"ate_norm", "rte_norm", "ale_norm"}  # beside methods, as ate_posyaw_norm
    rows = {"ekf": {**js["methods"]["ekf"], "rte_5s_norm": js["rte_5s_norm"]["ekf"]}}
    md = method_table(rows, {"ekf": "filter"})
    assert md[0] == "| method | orientation | ATE | RTE | RTE 5 s | ALE |" and md[1].count("|") == 7
    assert md[2] == f"| ekf | filter | 1.33 | 2.67 | {100 * 0.9 / 150:.2f} | 0.67 |"  # sums over 150 m
    text = _table(js, js["per_sequence"], ["ekf"])
    assert "| RTE 5 s |" in text and "ekf ATE / RTE / RTE 5 s / ALE" in text and "1.00 / 2.00 / 0.30 / 0.50" in text


def test_lio_filter_and_the_api_take_the_sanity_baselines_by_name(tmp_path, walk):
    from lio.api import estimate
    from lio.cli import main

    f, seq = walk["phone"]
    with pytest.raises(SystemExit) as e:
        main(["filter", str(f), "--oracle", "0.1", "--methods", "motionless,imu_only", "--out", str(tmp_path / "o")])
    assert e.value.code == 0
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())["methods"]
    assert set(metrics) == {"motionless", "imu_only"} and all("rte_5s_m" in v for v in metrics.values())
    assert (tmp_path / "o" / "imu_only.tum").is_file()
    runs = estimate(seq, oracle_sigma_m_s=0.1, methods=("motionless",))
    assert runs["motionless"].trajectory.p_w_m[-1] == pytest.approx(seq.gt.p_w_m[0])


def test_results_tables_show_the_5s_rte_and_tolerate_results_without_it():
    """A published benchmark.json made before the 5 s RTE prints ``-`` in its columns; a new one its values;
    a method whose wall time rounds to 0 (motionless) has no real-time factor (``-``)."""
    from conftest import REPO

    from lio.benchmark import _model_result
    from lio.benchmark_report import benchmark_table, speed_rows

    old = json.loads((REPO / "docs" / "results" / "sim.json").read_text())
    table = benchmark_table(old)
    assert "| RTE x100 | RTE 5 s x100 | ALE x100 |" in table and "| RTE m | RTE 5 s m | ALE m |" in table
    first = next(ln for ln in table.splitlines() if ln.startswith("| ionext |"))
    assert first.count("|") == 14 and first.split(" | ")[7] == "-"
    per = [
        {"sequence": "a", "duration_s": 10.0, "length_m": 10.0, "methods": {m: _row(m) for m in ("ekf", "motionless")}}
    ]
    summary = {
        "methods": {m: {"ate_norm": 0.1, "rte_norm": 0.2, "ale_norm": 0.3} for m in ("ekf", "motionless")},
        "rte_5s_norm": {"ekf": 0.05, "motionless": 0.5},
        "orientation": {"ekf": "filter", "motionless": "gt"},
        "per_sequence": per,
    }
    res = _model_result(summary, ("ekf", "motionless"))
    assert res["ekf"]["rte_5s_x100"] == pytest.approx(5.0) and res["ekf"]["rte_5s_m"] == pytest.approx(0.4)
    assert res["motionless"]["real_time_factor"] is None and res["ekf"]["real_time_factor"] == pytest.approx(5.0)
    new = {**old, "methods": ["ekf", "motionless"], "models": {"m": {**old["models"]["ionext"], "methods": res}}}
    lines = benchmark_table(new).splitlines()
    assert any(ln.startswith("| m |") and "| 5.00 |" in ln and "| 0.400 |" in ln for ln in lines)
    assert speed_rows(new)[-1].endswith("| 5.0 | - |")


def _row(method: str) -> dict:
    wall = 2.0 if method == "ekf" else 0.0
    return {"ate_m": 1.0, "rte_m": 2.0, "rte_5s_m": 0.4, "ale_m": 0.5, "status": "ok", "wall_s": wall}
