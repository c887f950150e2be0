"""The settings budget (tools/count_settings.py --check): at most 40 settings reachable from the YAML
sections the EKF and the smoother read, every one in the Settings tables of docs/filters_ekf.md and
docs/filters_smoother.md."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("count_settings", REPO / "tools" / "count_settings.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_both_estimators_within_budget_and_documented(tool):
    assert tool.check() == []
    for est in ("ekf", "smoother"):
        paths = [p for p, _ in tool.reachable(est)]
        assert len(paths) == len(set(paths)) <= tool.BUDGET
        assert f"{est}.imu.noise_scale" in paths and "network_calibration.cov_scale" in paths
    assert tool.main(["--check"]) == 0


def test_check_reports_an_undocumented_setting_and_an_exceeded_budget(tool, tmp_path, monkeypatch):
    docs = tmp_path / "docs"
    docs.mkdir()
    for page in ("filters_ekf.md", "filters_smoother.md"):
        text = (REPO / "docs" / page).read_text()
        (docs / page).write_text(text.replace("| `ekf.gate_chi2` |", "| gate chi2 |"))
    problems = tool.check(tmp_path)
    assert problems == ["ekf: ekf.gate_chi2 is not in the Settings tables of docs/filters_ekf.md"]
    monkeypatch.setattr(tool, "BUDGET", 10)
    assert any(p.startswith("smoother: ") and "more than 10" in p for p in tool.check())
    assert tool.main(["--check"]) == 1
