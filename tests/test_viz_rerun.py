"""The Rerun recording (lio.viz_rerun, lio filter --rerun): written, verified by the rerun CLI, read back."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from lio.cli import main  # noqa: E402
from lio.data.sequence import write_sequence  # noqa: E402
from lio.data.simulator import simulate_sequence  # noqa: E402
from lio.network_only import NetworkOnlyResult  # noqa: E402
from lio.pipeline import run_methods  # noqa: E402
from lio.results import EstimatorResult  # noqa: E402
from lio.status import OK  # noqa: E402
from lio.trajectory import Trajectory  # noqa: E402
from lio.viz_rerun import CHI2_3DOF_95, write_recording  # noqa: E402

RERUN_CLI = Path(sys.executable).parent / "rerun"


def _verify(path: Path) -> int:
    env = dict(os.environ, RERUN_TELEMETRY_ENABLED="false")
    return subprocess.run(
        [str(RERUN_CLI), "rrd", "verify", str(path)], capture_output=True, env=env, timeout=60
    ).returncode


def _read(path: Path) -> tuple[dict[str, int], dict[str, list], dict[str, dict[str, list]]]:
    """Per entity: rows on the ``time`` timeline, the temporal record batches, static components."""
    rows: dict[str, int] = {}
    batches: dict[str, list] = {}
    static: dict[str, dict[str, list]] = {}
    for c in RrdReader(path).stream().to_chunks():
        e = c.entity_path
        b = c.to_record_batch()
        if c.is_static:
            static.setdefault(e, {}).update(
                {n: b.column(n).to_pylist() for n in b.schema.names if not n.startswith("rerun.")}
            )
        else:
            assert c.timeline_names == ["time"], (e, c.timeline_names)
            rows[e] = rows.get(e, 0) + c.num_rows
            batches.setdefault(e, []).append(b)
    return rows, batches, static


def _column(batches: list, name: str) -> np.ndarray:
    return np.concatenate([np.asarray(b.column(name).to_pylist(), dtype=object) for b in batches])


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("rr")
    seq = simulate_sequence("s", 30.0, seed=1)
    seq_file = write_sequence(seq, d / "s.h5")
    runs = run_methods(seq_file, seq, ["ekf", "smoother"], oracle_sigma_m_s=0.1, log=lambda m: None)
    rrd = write_recording(d / "out" / "recording.rrd", seq, runs)
    return seq, seq_file, runs, rrd


def test_recording_verifies_and_holds_every_entity(sim):
    seq, _, runs, rrd = sim
    assert rrd.is_file() and rrd.name == "recording.rrd"
    assert [p.name for p in rrd.parent.iterdir()] == ["recording.rrd"]  # no temp file left behind
    assert _verify(rrd) == 0
    rows, batches, static = _read(rrd)
    n_imu, ekf = seq.imu.t_s.shape[0], runs["ekf"].diagnostics
    # full-rate IMU, bulk logged on the "time" timeline
    assert rows["/imu/gyro"] == n_imu and rows["/imu/acc"] == n_imu
    assert static["/imu/gyro"]["SeriesLines:names"] == [["gyro x [rad/s]", "gyro y [rad/s]", "gyro z [rad/s]"]]
    gyro = np.array(_column(batches["/imu/gyro"], "Scalars:scalars").tolist())
    t = np.concatenate([b.column("time").cast("int64").to_numpy() for b in batches["/imu/gyro"]]) * 1e-9
    np.testing.assert_allclose(gyro, seq.imu.gyro_rad_s)
    np.testing.assert_allclose(t, seq.imu.t_s - seq.imu.t_s[0], atol=1e-8)
    # 3-D: static full paths and moving poses
    for m, n in (
        ("gt", seq.gt.t_s.shape[0]),
        ("ekf", ekf.t_s.shape[0]),
        ("smoother", runs["smoother"].trajectory.t_s.shape[0]),
    ):
        assert "LineStrips3D:strips" in static[f"/world/{m}"]
        assert len(static[f"/world/{m}"]["LineStrips3D:strips"][0][0]) == n
        assert rows[f"/world/{m}/pose"] == n
        assert "Transform3D:translation" in batches[f"/world/{m}/pose"][0].schema.names
    assert "ViewCoordinates:xyz" in static["/world"]
    # EKF diagnostics
    n_up = ekf.updates.t_s.shape[0]
    for e in ("/ekf/sigma/position", "/ekf/sigma/yaw", "/ekf/bias/gyro", "/ekf/bias/acc"):
        assert rows[e] == ekf.t_s.shape[0], e
    for e in ("/ekf/innovation", "/ekf/innovation_sigma", "/ekf/gating/accepted"):
        assert rows[e] == n_up, e
    assert rows["/ekf/nis"] == int(np.isfinite(ekf.updates.nis).sum())
    assert static["/ekf/nis"]["SeriesLines:names"] == [["NIS", "chi2(3) 95 %"]]
    nis = np.array(_column(batches["/ekf/nis"], "Scalars:scalars").tolist())
    np.testing.assert_allclose(nis[:, 1], CHI2_3DOF_95)
    acc = np.array(_column(batches["/ekf/gating/accepted"], "Scalars:scalars").tolist()).ravel()
    assert set(acc) <= {0.0, 1.0} and acc.sum() == ekf.updates.accepted.sum()
    # smoother: biases (no marginals by default)
    assert rows["/smoother/bias/gyro"] == runs["smoother"].diagnostics.t_s.shape[0]
    assert "/smoother/sigma/position" not in rows
    assert "TextDocument:text" in static["/summary"]


def test_truncated_recording_fails_verify(sim, tmp_path):
    rrd = sim[3]
    data = rrd.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: len(data) // 2])
    assert _verify(cut) != 0


def test_gating_log_smoother_sigmas_and_network(sim, tmp_path):
    """Diagnostics the short oracle run does not produce: rejected updates, marginals, the network."""
    seq, _, runs, _ = sim
    ekf = runs["ekf"].diagnostics
    acc = ekf.updates.accepted.copy()
    outcome = ekf.updates.outcome.copy()
    acc[[3, 10, 11]] = False
    outcome[[3, 10, 11]] = 1  # gated
    k_g = np.tile([0.001, -0.002, 0.003], (ekf.t_s.shape[0], 1))  # as with ekf.scale_states
    ekf2 = replace(ekf, updates=replace(ekf.updates, accepted=acc, outcome=outcome), scale_g=k_g, scale_a=-k_g)
    sm = runs["smoother"].diagnostics
    k = sm.t_s.shape[0]
    p_sig = np.full((k, 3), np.nan)
    p_sig[::10] = 0.1
    sm2 = replace(sm, p_sigma_m=p_sig, yaw_sigma_rad=np.where(np.isnan(p_sig[:, 0]), np.nan, 0.01))
    # a network-only result made from the truth (no torch needed)
    t_c = seq.gt.t_s[100:-100:10]
    v_true = np.column_stack([np.interp(t_c, seq.gt.t_s, seq.gt.v_w_m_s[:, i]) for i in range(3)])
    cov = np.tile(np.diag([0.01, 0.04, 0.09]), (t_c.shape[0], 1, 1))
    net = NetworkOnlyResult(Trajectory(t_c, np.cumsum(v_true, axis=0) * 0.05), t_c, v_true + 0.05, cov, v_true)
    new_runs = {
        "network": EstimatorResult("network", net.trajectory, OK, 0.1, net),
        "ekf": replace(runs["ekf"], diagnostics=ekf2),
        "smoother": replace(runs["smoother"], diagnostics=sm2),
    }
    rrd = write_recording(tmp_path / "more.rrd", seq, new_runs, app_id="lio-test")
    assert _verify(rrd) == 0
    rows, batches, static = _read(rrd)
    assert rows["/ekf/gating/log"] == 3
    assert rows["/ekf/scale/gyro"] == rows["/ekf/scale/acc"] == ekf.t_s.shape[0]
    np.testing.assert_allclose(np.array(_column(batches["/ekf/scale/gyro"], "Scalars:scalars").tolist()), 100 * k_g)
    assert "/ekf/scale/gyro" not in _read(sim[3])[0]  # off by default
    text = [s for row in _column(batches["/ekf/gating/log"], "TextLog:text") for s in row]
    assert len(text) == 3 and all("gated" in s for s in text), text
    assert rows["/smoother/sigma/position"] == rows["/smoother/sigma/yaw"] == int(np.isfinite(p_sig[:, 0]).sum())
    for ax, var in zip("xyz", (0.01, 0.04, 0.09), strict=True):
        e = f"/network/velocity/{ax}"
        assert rows[e] == t_c.shape[0]
        assert static[e]["SeriesLines:names"] == [
            [f"v_{ax} mean", f"v_{ax} -1 sigma", f"v_{ax} +1 sigma", f"v_{ax} true"]
        ]
        y = np.array(_column(batches[e], "Scalars:scalars").tolist())
        np.testing.assert_allclose(y[:, 2] - y[:, 0], np.sqrt(var))
        np.testing.assert_allclose(y[:, 3], y[:, 0] - 0.05, atol=1e-12)
    assert rows["/world/network/pose"] == t_c.shape[0]  # position-only trajectory: translation


def test_failed_write_leaves_previous_file_and_no_temp(sim, tmp_path):
    seq, _, runs, _ = sim
    path = tmp_path / "keep.rrd"
    path.write_bytes(b"previous")
    bad = {"ekf": runs["ekf"], "broken": EstimatorResult("broken", None, OK, 0.0)}  # no trajectory: raises
    with pytest.raises(AttributeError):
        write_recording(path, seq, bad)
    assert path.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.rrd"]


def test_lio_filter_rerun_flag(tmp_path):
    seq = simulate_sequence("short", 15.0, seed=4)  # shorter than the fixture's: the CLI runs both estimators
    seq_file = write_sequence(seq, tmp_path / "short.h5")
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["filter", str(seq_file), "--oracle", "0.1", "--rerun", "--out", str(out)])
    assert e.value.code == 0
    assert {"recording.rrd", "ekf.tum", "smoother.tum", "metrics.json", "trajectory.png"} <= {
        p.name for p in out.iterdir()
    }
    assert _verify(out / "recording.rrd") == 0
    rows, _, _ = _read(out / "recording.rrd")
    assert rows["/imu/acc"] == seq.imu.t_s.shape[0] and "/world/smoother/pose" in rows
