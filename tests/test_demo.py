"""``lio demo`` end to end (simulate -> train a tiny IONext -> filter -> evaluate), as a user runs it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lio.cli import main
from lio.demo import FUSED, METHODS


def _run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lio.cli", *args], capture_output=True, text=True, timeout=timeout)


def _check_outputs(out):
    demo = json.loads((out / "demo.json").read_text())
    summary = json.loads((out / "evaluate" / "summary.json").read_text())
    assert set(summary["methods"]) == set(METHODS)
    assert demo["test"] == summary["methods"]  # the demo reports exactly what lio evaluate measured
    for m, v in summary["methods"].items():
        if v.get("failed") and len(v["failed"]) == summary["sequences"]:  # every run refused: no average to take
            assert np.isnan(v["ate_norm"]) and m not in ("network", "motionless"), (m, v)
            continue
        assert all(np.isfinite(v[k]) and v[k] > 0 for k in ("ate_norm", "rte_norm", "ale_norm")), m
    # every test sequence scored, with its TUM file per method
    for s in summary["per_sequence"]:
        for m in summary["methods"]:
            assert (out / "evaluate" / "sequences" / s["sequence"] / f"{m}.tum").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["methods"]) == set(METHODS)
    for png in ("trajectory.png", "evaluate/cdf_ate.png", "evaluate/cdf_rte.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    assert (out / "recording.rrd").stat().st_size > 100_000
    rerun_cli = Path(sys.executable).parent / "rerun"
    if rerun_cli.exists():  # the viewer's own check, headless
        env = dict(os.environ, RERUN_TELEMETRY_ENABLED="false")
        assert (
            subprocess.run(
                [str(rerun_cli), "rrd", "verify", str(out / "recording.rrd")], capture_output=True, env=env, timeout=120
            ).returncode
            == 0
        )
    assert "| network |" in (out / "summary.md").read_text()
    return demo, summary


def test_tiny_demo_end_to_end(tmp_path):
    """Simulate 5 short walks, train 2 epochs, run every estimator; then use its checkpoint with lio filter."""
    out = tmp_path / "demo"
    r = _run("demo", "--out", str(out), "--sequences", "5", "--duration", "20", "--epochs", "2", "--workers", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    demo, summary = _check_outputs(out)
    assert demo["model"]["epochs"] == 2 and demo["sequences"]["test"] == summary["sequences"] >= 1
    assert "rerun" in r.stdout and str(out / "recording.rrd") in r.stdout
    # the trained checkpoint is a normal lio checkpoint: lio filter takes it
    seq = out / "data" / f"{summary['per_sequence'][0]['sequence']}.h5"
    with pytest.raises(SystemExit) as e:
        main(
            [
                "filter",
                str(seq),
                "--checkpoint",
                str(out / demo["model"]["checkpoint"]),
                "--methods",
                "network,ekf",
                "--out",
                str(tmp_path / "f"),
            ]
        )
    assert e.value.code == 0
    again = json.loads((tmp_path / "f" / "metrics.json").read_text())
    # the network-only estimate is deterministic: the same numbers as in the demo's evaluation
    first = next(s for s in summary["per_sequence"] if s["sequence"] == seq.stem)
    assert again["methods"]["network"]["ate_m"] == pytest.approx(first["methods"]["network"]["ate_m"], rel=1e-6)
    # a second run replaces its own earlier output, but never a folder it did not write
    other = tmp_path / "other"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    r = _run("demo", "--out", str(other), "--sequences", "5", "--duration", "20", "--epochs", "1")
    assert r.returncode == 2 and (other / "precious.txt").read_text() == "keep"
    assert r.stderr.strip().startswith("lio: error:") and "Traceback" not in r.stderr


@pytest.mark.slow
def test_default_demo_fused_beats_network(tmp_path):
    """The embedded default as `make demo` runs it: the fused estimate beats the network alone on ATE."""
    out = tmp_path / "demo"
    r = _run("demo", "--out", str(out), timeout=1500)
    assert r.returncode == 0, r.stderr[-3000:]
    demo, summary = _check_outputs(out)
    assert not any(v.get("failed") for v in summary["methods"].values()), summary["methods"]  # none implausible
    assert demo["fused_beats_network_ate"]
    best = min(summary["methods"][m]["ate_norm"] for m in FUSED)
    assert best < summary["methods"]["network"]["ate_norm"]
