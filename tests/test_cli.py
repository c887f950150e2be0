"""The command line as a user meets it: help, one-line errors, exit codes, the demo."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from lio.cli import main


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lio.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("cmd", [[], ["convert"], ["simulate"], ["metrics"], ["demo"]])
def test_help_explains(cmd):
    r = _run(*cmd, "--help")
    assert r.returncode == 0 and "Usage" in r.stdout
    if cmd == ["convert"]:
        for fmt in ("ronin", "ridi", "oxiod", "tlio", "rnin", "imunet", "euroc", "pyshoe"):
            assert fmt in r.stdout


def test_bad_input_gives_one_line_and_exit_2(tmp_path):
    r = _run("convert", "euroc", str(tmp_path / "missing"), str(tmp_path / "out"))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("lio: error: ") and "missing" in r.stderr
    assert "Traceback" not in r.stderr
    r = _run("convert", "nosuchformat", str(tmp_path), str(tmp_path / "out"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    bad = tmp_path / "bad.mat"
    bad.write_bytes(b"MATLAB 5.0 MAT-file truncated")
    r = _run("convert", "pyshoe", str(bad), str(tmp_path / "out2"))
    assert r.returncode == 2 and "bad.mat" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out2").exists()


def test_existing_output_folder_is_refused(tmp_path):
    out = tmp_path / "sim"
    with pytest.raises(SystemExit) as e:
        main(["simulate", str(out), "--sequences", "3", "--duration", "10"])
    assert e.value.code == 0
    with pytest.raises(SystemExit) as e:
        main(["simulate", str(out), "--sequences", "3", "--duration", "10"])
    assert e.value.code == 2


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = _run("demo", "--out", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "metrics.json").read_text())
    oracle = summary["methods"]["oracle"]
    assert 0 < oracle["ate_norm"] < 0.05 and oracle["sequences"] >= 1
    assert all(v["imu_max_abs_diff"] < 1e-9 for v in summary["roundtrip_euroc"].values())
    assert all(s["gt_vs_itself_ate_m"] == 0.0 for s in summary["per_sequence"])
    assert (out / "trajectory.png").stat().st_size > 10_000 and (out / "summary.md").is_file()
    # a second run replaces its own earlier output, but never a folder it did not write
    assert _run("demo", "--out", str(out)).returncode == 0
    other = tmp_path / "other"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    r = _run("demo", "--out", str(other))
    assert r.returncode == 2 and (other / "precious.txt").read_text() == "keep"
