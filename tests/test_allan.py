"""``lio allan`` on simulated static recordings (lio.data.imu_model's error sampler, body at rest):
the fits recover the model, the YAML feeds ``lio filter --config``, bad input is one line + exit 2."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from lio.allan import allan_fit
from lio.data.imu_model import IMU_GRADES, allan_deviation, apply_imu_errors, sample_imu_errors
from lio.data.sequence import ImuData, Sequence, write_sequence
from lio.settings import load_filter_settings

pytest.importorskip("allantools")

RATE = 100.0
#: phone-grade white noise with a visible bias random walk (no Gauss-Markov term, which the three-term
#: fit reads as part of the flat floor)
MODEL = dataclasses.replace(
    IMU_GRADES["phone"],
    gyro_bias_instability_rad_s=0.0,
    acc_bias_instability_m_s2=0.0,
    gyro_bias_random_walk_rad_s2_sqrthz=2e-5,
    acc_bias_random_walk_m_s3_sqrthz=3e-4,
)


def static_imu(model, duration_s: float, seed: int = 0, moving: bool = False):
    n = int(duration_s * RATE)
    err = sample_imu_errors(model, n, RATE, np.random.default_rng(seed))
    f_b = np.tile([0.0, 0.0, 9.81], (n, 1))
    if moving:  # a walk-like vertical bounce
        f_b[:, 2] += 1.5 * np.sin(2 * np.pi * 1.8 * np.arange(n) / RATE) * (np.arange(n) > n // 2)
    gyro, acc = apply_imu_errors(np.zeros((n, 3)), f_b, err)
    return np.arange(n) / RATE, gyro, acc


def write_static(path, model=MODEL, duration_s=2400.0, **kw):
    t, gyro, acc = static_imu(model, duration_s, **kw)
    return write_sequence(Sequence("static", ImuData(t, gyro, acc), RATE, source="test"), path)


def test_fit_recovers_white_noise_and_random_walk():
    """40 min at 100 Hz: white-noise densities within 10 %, random walks within x1.5 (measured:
    N 1.00x, K 0.86-0.87x); allantools' curve equals lio's own overlapping Allan deviation."""
    t, gyro, acc = static_imu(MODEL, 2400.0)
    r = allan_fit(t, gyro, acc, RATE)
    noise = r.noise()
    assert noise["gyro_noise_density_rad_s_sqrthz"] == pytest.approx(MODEL.gyro_noise_density_rad_s_sqrthz, rel=0.1)
    assert noise["acc_noise_density_m_s2_sqrthz"] == pytest.approx(MODEL.acc_noise_density_m_s2_sqrthz, rel=0.1)
    for key, true in (
        ("gyro_bias_rw_rad_s2_sqrthz", MODEL.gyro_bias_random_walk_rad_s2_sqrthz),
        ("acc_bias_rw_m_s3_sqrthz", MODEL.acc_bias_random_walk_m_s3_sqrthz),
    ):
        assert true / 1.5 < noise[key] < 1.5 * true, (key, noise[key], true)
    taus, ours = allan_deviation(gyro[:, 0], RATE, r.taus_s)
    np.testing.assert_allclose(taus, r.taus_s)
    np.testing.assert_allclose(ours, r.adev[:, 0], rtol=1e-6)


def test_bias_instability_of_a_gauss_markov_bias():
    """Phone grade (Gauss-Markov bias instability B = 8 deg/h, 60 ug): the floor / 0.664 within x1.5
    (measured 1.2x: the white noise and random walk lift the minimum)."""
    t, gyro, acc = static_imu(IMU_GRADES["phone"], 2400.0, seed=1)
    b = allan_fit(t, gyro, acc, RATE).bias_instability()
    m = IMU_GRADES["phone"]
    assert m.gyro_bias_instability_rad_s <= b["gyro_bias_instability_rad_s"] < 1.5 * m.gyro_bias_instability_rad_s
    assert m.acc_bias_instability_m_s2 <= b["acc_bias_instability_m_s2"] < 1.5 * m.acc_bias_instability_m_s2


def _lio(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lio.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd)


def test_cli_writes_yaml_for_config_json_and_plot(tmp_path):
    seq = write_static(tmp_path / "static.h5", duration_s=600.0)
    out = tmp_path / "allan"
    res = _lio("allan", seq, "--out", out)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["allan.json", "allan.png", "allan.yaml"]
    settings = load_filter_settings(out / "allan.yaml", oracle=True)
    doc = json.loads((out / "allan.json").read_text())
    for cfg in (settings.ekf, settings.smoother):
        got = cfg.imu.noise
        assert got.gyro_noise_density_rad_s_sqrthz == pytest.approx(
            doc["imu_noise"]["gyro_noise_density_rad_s_sqrthz"], rel=1e-3
        )
        assert got.gyro_noise_density_rad_s_sqrthz == pytest.approx(MODEL.gyro_noise_density_rad_s_sqrthz, rel=0.1)
    assert len(doc["axes"]["acc_z"]["adev"]) == len(doc["taus_s"])
    assert _lio("allan", seq, "--out", tmp_path / "np", "--no-plot").returncode == 0
    assert not (tmp_path / "np" / "allan.png").exists()


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", "no such file"),
        ("short", "too short for the Allan deviation at tau = 10 s"),
        ("moving", "not static: the 1 s means of the accelerometer norm vary"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(tmp_path, case, message):
    path = tmp_path / "s.h5"
    if case == "short":
        write_static(path, duration_s=60.0)
    elif case == "moving":
        write_static(path, duration_s=200.0, moving=True)
    res = _lio("allan", path, "--out", tmp_path / "o")
    assert res.returncode == 2 and message in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()
