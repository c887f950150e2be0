"""lio evaluate: a split in parallel workers, summary.json / summary.md / CDF plots."""

from __future__ import annotations

import json

import pytest

from lio.cli import main
from lio.data.simulator import simulate_dataset
from lio.metrics import length_normalised


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("ev") / "data"
    simulate_dataset(d, n_sequences=6, duration_s=30.0, seed=4, progress=False)
    return d


def test_evaluate_oracle_in_two_workers(tmp_path, data):
    out = tmp_path / "ev"
    with pytest.raises(SystemExit) as e:
        main(
            [
                "evaluate",
                str(data),
                "--oracle",
                "0.1",
                "--methods",
                "smoother",
                "--split",
                "train",
                "--workers",
                "2",
                "--out",
                str(out),
            ]
        )
    assert e.value.code == 0
    s = json.loads((out / "summary.json").read_text())
    train = json.loads((data / "splits.json").read_text())["train"]
    assert s["sequences"] == len(train) and [p["sequence"] for p in s["per_sequence"]] == sorted(train)
    # the summary is the length normalisation of the per-sequence rows (plain ratios)
    rows = [
        {"length_m": p["length_m"], **{k: p["methods"]["smoother"][k] for k in ("ate_m", "rte_m", "ale_m")}}
        for p in s["per_sequence"]
    ]
    assert s["methods"]["smoother"]["ate_norm"] == pytest.approx(length_normalised(rows)["ate_norm"])
    assert s["total_length_m"] == pytest.approx(sum(r["length_m"] for r in rows))
    assert 0 < s["methods"]["smoother"]["ate_norm"] < 0.05
    md = (out / "summary.md").read_text()
    assert "| smoother |" in md and f"{100 * s['methods']['smoother']['ate_norm']:.2f}" in md
    for f in ("cdf_ate.png", "cdf_rte.png"):
        assert (out / f).stat().st_size > 5000
    assert all((out / "sequences" / n / "smoother.tum").is_file() for n in train)


def test_evaluate_bad_input(tmp_path, data):
    for args in (
        ["evaluate", str(tmp_path / "nope"), "--oracle", "0.1"],
        ["evaluate", str(data), "--oracle", "0.1", "--split", "nosuch"],
        ["evaluate", str(data)],
        ["evaluate", str(data), "--checkpoint", str(tmp_path / "missing.ckpt")],
    ):
        with pytest.raises(SystemExit) as e:
            main(args + ["--out", str(tmp_path / "o")])
        assert e.value.code == 2, args
    assert not (tmp_path / "o").exists()


def test_evaluate_returns_the_report_summary_json_is_written_from(tmp_path, data):
    from lio.evaluation import EvaluationReport, evaluate

    out = tmp_path / "ev"
    report = evaluate(data, out, split="val", methods=["ekf"], oracle_sigma_m_s=0.1, progress=False)
    assert isinstance(report, EvaluationReport)
    assert report.to_json() == json.loads((out / "summary.json").read_text())
    assert report.sequences == len(json.loads((data / "splits.json").read_text())["val"])
    assert 0 < report.methods["ekf"].ate_norm < 0.05


def test_failed_runs_are_listed_and_not_averaged():
    """A diverged run (ATE 2.7e9 m) and a non-converged one (max_iterations) are named in ``failed`` and
    left out of the method's averages, which are those of its usable runs; the markdown table says so
    under the rows."""
    from lio.evaluation import method_table, summarise

    def row(name, length, ekf_ate, ekf_status):
        ok = {"ate_m": 1.0, "rte_m": 2.0, "ale_m": 0.5, "status": "ok"}
        ekf = {"ate_m": ekf_ate, "rte_m": ekf_ate, "ale_m": ekf_ate, "status": ekf_status}
        return {"sequence": name, "length_m": length, "methods": {"network": ok, "ekf": ekf}}

    per = [
        row("a", 100.0, 2.0, "ok"),
        row("b", 50.0, 2.7e9, "diverged at t=3.00 s: |v| = 1e+05 m/s"),
        row("c", 100.0, 4.0, "max_iterations"),
    ]
    rep = summarise("test", per, ["network", "ekf"])
    assert rep.methods["ekf"].failed == ("b", "c") and rep.methods["network"].failed == ()
    assert rep.methods["ekf"].ate_norm == pytest.approx(2.0 / 100.0)
    assert rep.methods["network"].ate_norm == pytest.approx(3.0 / 250.0)
    js = rep.to_json()["methods"]
    assert js["ekf"]["failed"] == ["b", "c"] and "failed" not in js["network"]
    md = "\n".join(method_table(js, {"network": "gt", "ekf": "filter"}))
    assert "failed runs, not in the averages: ekf: b, c" in md and "2700000" not in md


def test_evaluate_reports_posyaw_ate_beside_the_unaligned_columns(tmp_path, data):
    """Per sequence ``ate_posyaw_m`` = lio metrics --align posyaw on the written trajectory (never above the
    unaligned ATE: the start shift is one of the yaw + translation fits); per method its length
    normalisation; summary.md has the column. The existing keys stay."""
    from lio.data.sequence import read_sequence
    from lio.data.splits import split_files
    from lio.evaluation import evaluate
    from lio.metrics import MetricOptions, score_trajectory
    from lio.trajectory import read_tum

    out = tmp_path / "ev"
    report = evaluate(data, out, split="val", methods=["ekf"], oracle_sigma_m_s=0.1, progress=False)
    s = json.loads((out / "summary.json").read_text())
    assert set(s["methods"]["ekf"]) == {"ate_norm", "rte_norm", "ale_norm"}  # as before
    files = {read_sequence(f).name: f for f in split_files(data, "val")}
    for p in s["per_sequence"]:
        m = p["methods"]["ekf"]
        seq = read_sequence(files[p["sequence"]])
        traj = read_tum(out / "sequences" / p["sequence"] / "ekf.tum")
        expected = score_trajectory(traj.t_s, traj.p_w_m, seq.gt.t_s, seq.gt.p_w_m, MetricOptions(align="posyaw"))
        assert m["ate_posyaw_m"] == pytest.approx(expected["ate_m"], rel=1e-6)
        assert 0 < m["ate_posyaw_m"] <= m["ate_m"] + 1e-9
    rows = [{"length_m": p["length_m"], "ate_posyaw_m": p["methods"]["ekf"]["ate_posyaw_m"]} for p in s["per_sequence"]]
    assert s["ate_posyaw_norm"]["ekf"] == pytest.approx(length_normalised(rows, ("ate_posyaw_m",))["ate_posyaw_norm"])
    assert report.ate_posyaw_norm == s["ate_posyaw_norm"]
    md = (out / "summary.md").read_text()
    assert "| ATE posyaw |" in md and f"| {100 * s['ate_posyaw_norm']['ekf']:.2f} |" in md
    assert "ekf ATE / RTE / RTE 5 s / ALE / ATE posyaw" in md


def test_evaluate_carries_the_sanity_baselines_and_the_5s_rte(tmp_path, data):
    """``lio evaluate --methods motionless,imu_only,ekf --oracle 0.1``: three rows with their orientation labels
    and the 5 s RTE beside the 60 s one; motionless's ATE is the ground truth's RMS distance from its start,
    and the phone-grade IMU alone drifts far beyond the oracle-aided EKF."""
    import numpy as np

    from lio.data.sequence import read_sequence
    from lio.data.splits import split_files

    out = tmp_path / "ev"
    args = ["evaluate", str(data), "--oracle", "0.1", "--methods", "motionless,imu_only,ekf", "--split", "val"]
    with pytest.raises(SystemExit) as e:
        main([*args, "--out", str(out)])
    assert e.value.code == 0
    s = json.loads((out / "summary.json").read_text())
    assert list(s["methods"]) == ["motionless", "imu_only", "ekf"]
    assert s["orientation"] == {"motionless": "gt", "imu_only": "imu", "ekf": "filter"}
    assert set(s["rte_5s_norm"]) == set(s["methods"]) and all(v > 0 for v in s["rte_5s_norm"].values())
    files = {read_sequence(f).name: f for f in split_files(data, "val")}
    for p in s["per_sequence"]:
        gt = read_sequence(files[p["sequence"]]).gt
        d = gt.p_w_m - gt.p_w_m[0]
        assert p["methods"]["motionless"]["ate_m"] == pytest.approx(np.sqrt(np.mean(np.sum(d**2, axis=1))), rel=1e-9)
        assert p["methods"]["imu_only"]["ate_m"] > p["methods"]["ekf"]["ate_m"]
        assert all((out / "sequences" / p["sequence"] / f"{m}.tum").is_file() for m in s["methods"])
    md = (out / "summary.md").read_text()
    assert "| motionless | gt |" in md and "| imu_only | imu |" in md and "| RTE 5 s |" in md


def test_summary_posyaw_leaves_failed_runs_out_and_tables_without_it_are_unchanged():
    from lio.evaluation import method_table, summarise

    def row(name, length, ate, status, posyaw=True):
        m = {"ate_m": ate, "rte_m": ate, "ale_m": ate, "status": status}
        if posyaw:
            m["ate_posyaw_m"] = ate / 2
        return {"sequence": name, "length_m": length, "methods": {"ekf": m}}

    rep = summarise("test", [row("a", 100.0, 2.0, "ok"), row("b", 50.0, 1e9, "diverged at t=1 s")], ["ekf"])
    assert rep.ate_posyaw_norm["ekf"] == pytest.approx(1.0 / 100.0)
    assert rep.to_json()["ate_posyaw_norm"] == {"ekf": pytest.approx(0.01)}
    old = summarise("test", [row("a", 100.0, 2.0, "ok", posyaw=False)], ["ekf"])
    assert old.ate_posyaw_norm == {} and old.to_json()["ate_posyaw_norm"] == {}
    md = method_table(old.to_json()["methods"], {"ekf": "filter"})
    assert md[0] == "| method | orientation | ATE | RTE | ALE |" and md[2] == "| ekf | filter | 2.00 | 2.00 | 2.00 |"


def test_summary_gives_the_bootstrap_interval_and_each_sequences_fused_over_network_ratio():
    from lio.evaluation import _interval_lines, summarise

    per = [
        {
            "sequence": f"s{i}",
            "length_m": 10.0 * (i + 1),
            "methods": {
                "network": {"ate_m": 0.2 * (i + 1), "rte_m": 0.1, "ale_m": 0.1, "status": "ok"},
                "ekf": {"ate_m": 0.1 * (i + 1), "rte_m": 0.1, "ale_m": 0.1, "status": "ok"},
            },
        }
        for i in range(3)
    ]
    report = summarise("test", per, ["network", "ekf"], {"network": "gt", "ekf": "filter"})
    summary = report.to_json()
    assert summary["ate_norm_ci95"]["ekf"] == pytest.approx([0.01, 0.01])  # the same ratio on every sequence
    lines = "\n".join(_interval_lines(summary, per, ["network", "ekf"]))
    assert "ekf [1.00, 1.00]" in lines and "network [2.00, 2.00]" in lines
    assert "| s0 | 0.50 |" in lines and "| s2 | 0.50 |" in lines
