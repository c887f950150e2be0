"""lio run: a raw CSV recording without ground truth to a trajectory, a plot and a rerun recording."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import csv_recording, save_tiny_checkpoint

from lio.cli import main
from lio.data.simulator import simulate_sequence
from lio.metrics import path_length_m
from lio.run import NO_REST
from lio.trajectory import read_tum

DURATION_S = 10.0


def _lio(args) -> int:
    try:
        main([str(a) for a in args])
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    """A simulated walk exported to CSV without its ground truth, its column mapping and a tiny checkpoint."""
    d = tmp_path_factory.mktemp("run")
    seq = simulate_sequence("walk", DURATION_S, seed=1)
    csv, mapping = csv_recording(seq, d / "walk.csv")
    ckpt = save_tiny_checkpoint(d / "m.ckpt")
    return {"d": d, "seq": seq, "csv": csv, "map": mapping, "ckpt": ckpt}


def test_run_csv_without_ground_truth(rec, capsys):
    out = rec["d"] / "out"
    assert _lio(["run", rec["csv"], "--model", rec["ckpt"], "--mapping", rec["map"], "--out", out]) == 0
    printed = capsys.readouterr().out
    for name in ("ekf.tum", "smoother.tum", "trajectory.png", "recording.rrd", "summary.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not (out / "metrics.json").exists()  # no ground truth, nothing to score
    assert (out / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["init"] == "static" and summary["metrics"] is None
    assert summary["duration_s"] == pytest.approx(DURATION_S, abs=0.01)
    assert summary["imu_rate_hz"] == 200.0
    for method in ("ekf", "smoother"):
        traj = read_tum(out / f"{method}.tum")
        t0, t1 = rec["seq"].imu.t_s[[0, -1]]
        assert traj.t_s[0] >= t0 - 1e-6 and traj.t_s[-1] <= t1 + 1e-6 and traj.t_s[-1] - traj.t_s[0] > 0.8 * DURATION_S
        assert np.all(np.isfinite(traj.p_w_m))
        m = summary["methods"][method]
        assert m["length_m"] == pytest.approx(path_length_m(traj.t_s, traj.p_w_m), rel=1e-6)
        assert f"{method}" in printed and f"{m['length_m']:.1f} m" in printed
    assert NO_REST not in summary["warnings"]  # the walk starts standing
    assert "10.0 s at 200 Hz" in printed and str(out) in printed


def test_run_warns_without_initial_rest(rec, capsys):
    """The same walk cut 5 s in (mid-stride): the filter still runs and the summary says there was no rest."""
    lines = rec["csv"].read_text().splitlines()
    moving = rec["d"] / "moving.csv"
    moving.write_text("\n".join([lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[0]) >= 5.0]) + "\n")
    out = rec["d"] / "out_moving"
    assert _lio(["run", moving, "--model", rec["ckpt"], "--mapping", rec["map"], "--out", out]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert NO_REST in summary["warnings"]
    assert "warning: no initial rest found" in capsys.readouterr().out


def _one_error_line(capsys, args) -> str:
    capsys.readouterr()
    assert _lio(args) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("lio: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_run_bad_csv_fails_with_one_line_and_leaves_nothing(rec, capsys):
    d = rec["d"]
    bad = d / "bad.csv"  # the accelerometer's z column is missing
    bad.write_text("\n".join(",".join(c for c in ln.split(",")[:6]) for ln in rec["csv"].read_text().splitlines()))
    (d / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)  # a cut ROS 1 bag
    cases = [
        ([bad, "--mapping", rec["map"]], ["bad.csv", "acc_z_m_s2"]),
        ([d / "junk.bag", "--imu-topic", "/imu"], ["junk.bag"]),
        ([d / "junk.bag", "--mapping", rec["map"]], ["--mapping", "rosbag"]),
        ([d / "missing.csv", "--mapping", rec["map"]], ["missing.csv"]),
        ([rec["csv"]], ["time_col"]),  # no mapping
        ([rec["csv"], "--mapping", rec["map"], "--imu-topic", "/imu"], ["--imu-topic"]),
        ([d / "walk.dat", "--mapping", rec["map"]], ["walk.dat"]),
    ]
    for args, names in cases:
        out = d / "o_bad"
        line = _one_error_line(capsys, ["run", *args, "--model", rec["ckpt"], "--out", out])
        for name in names:
            assert name in line, line
        assert not out.exists() and not list(d.glob(".o_bad*")), "an output was left behind"
    (d / "walk.dat").write_text("x")
    line = _one_error_line(capsys, ["run", d / "walk.dat", "--model", rec["ckpt"], "--out", d / "o_bad"])
    assert "--format" in line
    line = _one_error_line(capsys, ["run", rec["csv"], "--model", d / "nope.ckpt", "--mapping", rec["map"]])
    assert "nope.ckpt" in line
    (d / "full").mkdir()
    (d / "full" / "keep").write_text("keep")
    line = _one_error_line(
        capsys, ["run", rec["csv"], "--model", rec["ckpt"], "--mapping", rec["map"], "--out", d / "full"]
    )
    assert "full" in line and (d / "full" / "keep").read_text() == "keep"
