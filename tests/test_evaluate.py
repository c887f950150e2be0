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
    """A diverged run (ATE 2.7e9 m) is named in ``failed`` and left out of the method's averages, which
    are those of its usable runs; the markdown table says so under the rows."""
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
    assert rep.methods["ekf"].failed == ("b",) and rep.methods["network"].failed == ()
    assert rep.methods["ekf"].ate_norm == pytest.approx((2.0 + 4.0) / 200.0)
    assert rep.methods["network"].ate_norm == pytest.approx(3.0 / 250.0)
    js = rep.to_json()["methods"]
    assert js["ekf"]["failed"] == ["b"] and "failed" not in js["network"]
    md = "\n".join(method_table(js, {"network": "gt", "ekf": "filter"}))
    assert "failed runs, not in the averages: ekf: b" in md and "2700000" not in md
