"""The sensor's noise model that comes with the data: the canonical ``imu_noise`` attribute, the
simulator's exact values, and ``imu.noise: auto`` in the front end (the sequence's model, else the
``phone`` preset; explicit presets and densities win)."""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest

from filter.ekf import EkfConfig, run_ekf
from filter.frontend import ImuConfig, initial_state, prepare_imu
from filter.noise import IMU_NOISE_PRESETS, ImuNoise
from lio.config import from_dict
from lio.data.imu_model import IMU_GRADES
from lio.data.sensors import VN100_BIAS_RW_FALLBACK
from lio.data.sequence import IMU_NOISE_KEYS, read_sequence, write_sequence
from lio.data.simulator import simulate_sequence
from lio.errors import LioError

NOISE = {
    "gyro_noise_density_rad_s_sqrthz": 3.0e-4,
    "acc_noise_density_m_s2_sqrthz": 4.0e-3,
    "gyro_bias_rw_rad_s2_sqrthz": 5.0e-5,
    "acc_bias_rw_m_s3_sqrthz": 6.0e-4,
    "source": "a test sensor",
}


@pytest.fixture(scope="module")
def sim():
    return simulate_sequence("s", 12.0, 3, "phone")


def _densities(d: dict) -> ImuNoise:
    return ImuNoise(*(d[k] for k in IMU_NOISE_KEYS))


def test_attribute_round_trip_as_a_dict(tmp_path, sim):
    seq = sim.replace(attrs={**sim.attrs, "imu_noise": NOISE})
    back = read_sequence(write_sequence(seq, tmp_path / "a.h5"))
    assert back.attrs["imu_noise"] == NOISE


@pytest.mark.parametrize(
    "bad, field",
    [
        ({**NOISE, "acc_noise_density_m_s2_sqrthz": -1.0}, "imu_noise.acc_noise_density_m_s2_sqrthz"),
        ({**NOISE, "gyro_bias_rw_rad_s2_sqrthz": float("nan")}, "imu_noise.gyro_bias_rw_rad_s2_sqrthz"),
        ({k: v for k, v in NOISE.items() if k != "acc_bias_rw_m_s3_sqrthz"}, "imu_noise.acc_bias_rw_m_s3_sqrthz"),
        ({**NOISE, "gyro_noise_density_rad_s_sqrthz": "3e-4"}, "imu_noise.gyro_noise_density_rad_s_sqrthz"),
        ({**NOISE, "extra": 1.0}, "imu_noise: unknown key"),
        ([1, 2, 3, 4], "imu_noise: expected a mapping"),
    ],
)
def test_malformed_attribute_names_file_and_attribute(tmp_path, sim, bad, field):
    path = write_sequence(sim, tmp_path / "a.h5")
    with h5py.File(path, "a") as f:
        f.attrs["imu_noise"] = json.dumps(bad)
    with pytest.raises(LioError, match=f"a.h5: {field}"):
        read_sequence(path)
    with pytest.raises(LioError, match=field):  # refused on write too
        write_sequence(sim.replace(attrs={**sim.attrs, "imu_noise": bad}), tmp_path / "b.h5")


def test_not_json_attribute(tmp_path, sim):
    path = write_sequence(sim, tmp_path / "a.h5")
    with h5py.File(path, "a") as f:
        f.attrs["imu_noise"] = "{gyro: 1"
    with pytest.raises(LioError, match="a.h5: imu_noise: is not JSON"):
        read_sequence(path)


def test_simulator_writes_its_exact_model(sim):
    """White noise as modelled; bias random walk with the Gauss-Markov bias folded in: the GM process
    ``db = -b/T dt + q dW`` with stationary sigma = B / 0.6174 has ``q = sigma sqrt(2 / T)``."""
    m = IMU_GRADES["phone"]
    noise = sim.attrs["imu_noise"]
    assert noise["gyro_noise_density_rad_s_sqrthz"] == m.gyro_noise_density_rad_s_sqrthz
    assert noise["acc_noise_density_m_s2_sqrthz"] == m.acc_noise_density_m_s2_sqrthz
    for kind, k, b, tau in (
        ("gyro_bias_rw_rad_s2_sqrthz", m.gyro_bias_random_walk_rad_s2_sqrthz, m.gyro_bias_instability_rad_s, 100.0),
        ("acc_bias_rw_m_s3_sqrthz", m.acc_bias_random_walk_m_s3_sqrthz, m.acc_bias_instability_m_s2, 100.0),
    ):
        q = b / 0.6173643 * math.sqrt(2.0 / tau)
        assert noise[kind] == pytest.approx(math.sqrt(k**2 + q**2), rel=1e-9)
    assert "correlation time" in noise["source"]
    assert "imu_noise" not in simulate_sequence("i", 2.0, 3, "ideal").attrs  # zero densities: no model


def test_vn100_fallback_is_the_consumer_preset():
    c = IMU_NOISE_PRESETS["consumer"]
    assert VN100_BIAS_RW_FALLBACK == (c.gyro_bias_rw_rad_s2_sqrthz, c.acc_bias_rw_m_s3_sqrthz)


def test_auto_picks_the_attribute_and_falls_back_to_phone(sim):
    assert ImuConfig().noise == "auto"
    seq = sim.replace(attrs={**sim.attrs, "imu_noise": NOISE})
    imu = prepare_imu(seq)
    assert imu.noise == _densities(NOISE)
    assert "a test sensor" in imu.noise_source and imu.counters["imu_noise_from_sequence"] == 1
    assert initial_state(seq, imu, "gt").info["imu_noise"] == imu.noise_source
    bare = sim.replace(attrs={k: v for k, v in sim.attrs.items() if k != "imu_noise"})
    imu = prepare_imu(bare)
    assert imu.noise == IMU_NOISE_PRESETS["phone"] and imu.counters["imu_noise_from_sequence"] == 0
    assert "phone" in imu.noise_source and "no imu_noise" in imu.noise_source
    scaled = prepare_imu(seq, ImuConfig(noise_scale=2.0)).noise
    assert scaled.acc_bias_rw_m_s3_sqrthz == pytest.approx(2.0 * NOISE["acc_bias_rw_m_s3_sqrthz"])


def test_explicit_preset_or_densities_win(sim):
    seq = sim.replace(attrs={**sim.attrs, "imu_noise": NOISE})
    assert prepare_imu(seq, ImuConfig(noise="consumer")).noise == IMU_NOISE_PRESETS["consumer"]
    mine = ImuNoise(1e-4, 1e-3, 1e-5, 1e-4)
    assert prepare_imu(seq, ImuConfig(noise=mine)).noise == mine
    cfg = from_dict(EkfConfig, {"imu": {"noise": {k: NOISE[k] * 2 for k in IMU_NOISE_KEYS}}})
    assert prepare_imu(seq, cfg.imu).noise == _densities({k: NOISE[k] * 2 for k in IMU_NOISE_KEYS})
    with pytest.raises(LioError, match="noise: unknown preset"):
        ImuConfig(noise="sequence")


def test_ekf_runs_on_the_resolved_noise(sim):
    """``auto`` on a sequence with the attribute gives exactly the run with those densities given
    explicitly, and differs from the fallback preset's run."""
    loud = {**{k: 100 * NOISE[k] for k in IMU_NOISE_KEYS}, "source": "loud"}  # above the bias priors' effect
    seq = sim.replace(attrs={**sim.attrs, "imu_noise": loud})
    auto = run_ekf(seq, None, EkfConfig())
    given = run_ekf(seq, None, EkfConfig(imu=ImuConfig(noise=_densities(loud))))
    phone = run_ekf(seq, None, EkfConfig(imu=ImuConfig(noise="phone")))
    np.testing.assert_array_equal(auto.cov_p_m2, given.cov_p_m2)
    np.testing.assert_array_equal(auto.sigma_yaw_rad, given.sigma_yaw_rad)
    assert auto.sigma_yaw_rad[-1] > 1.5 * phone.sigma_yaw_rad[-1]
