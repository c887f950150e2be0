"""The motion envelope a network was trained on, and the runs that leave it (lio.envelope)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import csv_recording, lio_exit_code

from lio import GRAVITY_M_S2
from lio.envelope import CLIMB_WINDOW_S, MotionEnvelope, estimate_outside, motion_envelope, recording_outside
from lio.status import Status


def _line(speed_m_s: float, climb_m_s: float, duration_s: float = 60.0, rate_hz: float = 100.0):
    """A straight line at ``speed_m_s`` climbing at ``climb_m_s``, a constant 2 rad/s gyro, |a| = g."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    p = np.stack([speed_m_s * t, np.zeros_like(t), climb_m_s * t], axis=1)
    gyro = np.tile([0.0, 0.0, 2.0], (t.size, 1))
    acc = np.tile([0.0, 0.0, GRAVITY_M_S2], (t.size, 1))
    return gyro, acc, t, p


def test_envelope_of_an_analytic_motion():
    env = motion_envelope([_line(1.0, 0.1)])
    assert env.gyro_p99_rad_s == pytest.approx(2.0)
    assert env.acc_median_m_s2 == pytest.approx(GRAVITY_M_S2)
    assert env.speed_p99_m_s == pytest.approx(np.hypot(1.0, 0.1), rel=1e-6)  # |p(t + 1) - p(t)|
    assert env.climb_max_m == pytest.approx(0.1 * CLIMB_WINDOW_S, rel=1e-6)
    assert MotionEnvelope.from_json(env.to_json()) == MotionEnvelope(**env.to_json())


@pytest.mark.parametrize(
    "doc", [None, [], {}, {"gyro_p99_rad_s": 1.0}, dict.fromkeys(MotionEnvelope.__dataclass_fields__, "x")]
)
def test_a_malformed_recorded_envelope_is_none(doc):
    assert MotionEnvelope.from_json(doc) is None


def test_recording_outside_names_the_gyro_and_the_accelerometer():
    env = motion_envelope([_line(1.0, 0.0)])
    gyro, acc, _, _ = _line(1.0, 0.0)
    assert recording_outside(env, gyro, acc) == []
    assert recording_outside(env, 0.5 * gyro, acc) == []  # a slower gait is no reason
    (reason,) = recording_outside(env, 10.0 * gyro, acc)
    assert "gyroscope" in reason and "20 rad/s" in reason
    rng = np.random.default_rng(0)
    (reason,) = recording_outside(env, gyro, rng.normal(0.0, 1.0, acc.shape))  # noise, not specific force
    assert "accelerometer" in reason


def test_estimate_outside_names_speed_and_climb():
    env = motion_envelope([_line(1.0, 0.0)])  # speed 1 m/s: limit 2 * 1 + 0.5; climb 0: limit 1 m in 10 s
    _, _, t, p = _line(2.4, 0.0)
    assert estimate_outside(env, t, p) == []
    _, _, t, p = _line(3.0, 0.0)
    (reason,) = estimate_outside(env, t, p)
    assert "speed" in reason and "3 m/s" in reason
    _, _, t, p = _line(1.0, 0.2)  # 2 m in 10 s
    (reason,) = estimate_outside(env, t, p)
    assert "height" in reason


@pytest.fixture(scope="module")
def sim_net_and_walk():
    from lio.data.simulator import simulate_sequence
    from lio.inference import load_velocity_net

    walk = simulate_sequence("walk", 40.0, seed=3)
    train = [simulate_sequence(f"train{i}", 60.0, seed=10 + i) for i in range(3)]
    env = motion_envelope([(s.imu.gyro_rad_s, s.imu.acc_m_s2, s.gt.t_s, s.gt.p_w_m) for s in train])
    net = load_velocity_net("sim", threads=1)
    return dataclasses.replace(net, meta={**net.meta, "envelope": env.to_json()}), walk


def _statuses(net, seq, tmp_path):
    from lio.data.sequence import write_sequence
    from lio.pipeline import run_methods

    f = write_sequence(seq, tmp_path / f"{seq.name}.h5")
    runs = run_methods(f, seq, ["network", "ekf", "motionless"], net=net, log=lambda *_: None)
    return {m: r.status for m, r in runs.items()}


def test_a_walk_inside_the_envelope_stays_ok(sim_net_and_walk, tmp_path):
    net, walk = sim_net_and_walk
    assert all(s.usable for s in _statuses(net, walk, tmp_path).values())


def _gyro_scaled(walk, name: str):
    """The walk with its gyro x5 (x10 would pass the 35 rad/s a sequence file accepts at all)."""
    return dataclasses.replace(walk, name=name, imu=dataclasses.replace(walk.imu, gyro_rad_s=5 * walk.imu.gyro_rad_s))


def test_a_scaled_gyro_is_implausible_not_ok(sim_net_and_walk, tmp_path):
    net, walk = sim_net_and_walk
    bad = _gyro_scaled(walk, "gyro5")
    status = _statuses(net, bad, tmp_path)
    net_status = status["network"]
    assert net_status.status is Status.IMPLAUSIBLE and "gyroscope" in net_status.detail, net_status
    assert str(net_status).startswith("implausible: ") and not net_status.usable
    assert not status["ekf"].usable, status["ekf"]  # its own residual check, or the envelope where that passes
    assert status["motionless"].usable  # a sanity baseline uses no network: nothing to judge


def test_a_network_without_a_recorded_envelope_is_not_judged(sim_net_and_walk, tmp_path):
    net, walk = sim_net_and_walk
    bare = dataclasses.replace(net, meta={k: v for k, v in net.meta.items() if k != "envelope"})
    bad = _gyro_scaled(walk, "gyro5b")
    assert bare.envelope is None
    assert _statuses(bare, bad, tmp_path)["network"].status is not Status.IMPLAUSIBLE


def test_lio_run_calls_a_gyro_x10_recording_implausible(tmp_path, capsys):
    """The shipped ``sim`` model (its envelope recorded) on a gentle walk whose gyro reads x10 (a driver's
    range setting): no estimate is "ok", each names why."""
    from lio.data.simulator import simulate_sequence

    walk = simulate_sequence("gentle", 30.0, seed=7)
    bad = walk.replace(imu=dataclasses.replace(walk.imu, gyro_rad_s=10 * walk.imu.gyro_rad_s))
    csv, mapping = csv_recording(bad, tmp_path / "gyro10.csv")
    args = ("run", csv, "--model", "sim", "--mapping", mapping, "--out", tmp_path / "out")
    assert lio_exit_code([str(a) for a in args]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    for method, m in summary["methods"].items():
        assert not m["usable"] and not m["status"].startswith("ok"), (method, m["status"])
    printed = capsys.readouterr().out
    assert "implausible" in printed or "diverged" in printed


def test_lio_run_calls_pure_noise_implausible(tmp_path):
    """A recording of noise (no gravity in it): both estimates end "implausible", naming the accelerometer."""
    from lio.data.simulator import simulate_sequence

    walk = simulate_sequence("noise", 20.0, seed=8)
    rng = np.random.default_rng(0)
    gyro = rng.normal(0, 0.5, walk.imu.gyro_rad_s.shape)
    imu = dataclasses.replace(walk.imu, gyro_rad_s=gyro, acc_m_s2=rng.normal(0, 2, walk.imu.acc_m_s2.shape))
    csv, mapping = csv_recording(walk.replace(imu=imu), tmp_path / "noise.csv")
    args = ("run", csv, "--model", "sim", "--mapping", mapping, "--out", tmp_path / "out")
    assert lio_exit_code([str(a) for a in args]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    for method, m in summary["methods"].items():
        assert m["status"].startswith("implausible: ") and "accelerometer" in m["status"], (method, m["status"])
        assert any(w.startswith(f"{method}: implausible") for w in summary["warnings"])


@pytest.mark.slow
def test_the_pedestrian_model_on_a_drone_flight_is_implausible(tmp_path):
    """The shipped ``sim`` model (simulated pedestrians) on EuRoC V1_01: its EKF sinks metres below the room's
    floor (23 m ATE), which must not be "ok" (measured: "implausible: its height changes 8.32 m within 10 s")."""
    from conftest import EUROC_DIR, convert_linked

    from lio.data.sequence import read_sequence
    from lio.inference import load_velocity_net
    from lio.pipeline import run_methods
    from lio.settings import load_filter_settings
    from lio.zoo import resolve_model

    out = convert_linked("euroc", [EUROC_DIR / "V1_01_easy"], tmp_path)
    f = next(out.glob("*.h5"))
    seq = read_sequence(f)
    ckpt, config = resolve_model("sim", None)  # the shipped model and its filter.yaml
    net = load_velocity_net(ckpt, threads=1)
    settings = load_filter_settings(config, oracle=False)
    runs = run_methods(f, seq, ["network", "ekf"], net=net, settings=settings, log=lambda *_: None)
    assert runs["ekf"].status.status is Status.IMPLAUSIBLE and "height" in runs["ekf"].status.detail, runs["ekf"].status
