"""A clipped gyro: detection of the clip level and the widened attitude noise of its steps (the
estimators' gain from it is measured on real saturated recordings: tests/test_filter_real_data.py)."""

from __future__ import annotations

import dataclasses

import numpy as np

from filter import frontend
from filter.frontend import ImuConfig, gyro_saturation, prepare_imu
from lio.data.simulator import simulate_sequence_with_truth


def _clipped(seed: int, duration_s: float, frac: float):
    """A simulated walk whose gyro is clipped at ``frac`` of its largest magnitude (all axes)."""
    seq, _ = simulate_sequence_with_truth(f"clip{seed}", duration_s, seed, "phone")
    level = frac * float(np.abs(seq.imu.gyro_rad_s).max())
    imu = dataclasses.replace(seq.imu, gyro_rad_s=np.clip(seq.imu.gyro_rad_s, -level, level))
    return seq, dataclasses.replace(seq, imu=imu), level


def test_auto_detection_finds_the_clipped_axes_only():
    seq, clipped, level = _clipped(6, 60.0, 0.8)
    sat_true = np.any(np.abs(seq.imu.gyro_rad_s) >= level, axis=1)
    sat, levels = gyro_saturation(clipped.imu.gyro_rad_s, "auto")
    found = np.isfinite(levels)
    assert found.any()
    assert np.allclose(levels[found], 0.985 * level)
    # every clipped sample on a detected axis is flagged, nothing far below the level is
    on_found = np.any(np.abs(seq.imu.gyro_rad_s[:, found]) >= level, axis=1)
    assert sat[on_found].all()
    assert not sat[np.abs(seq.imu.gyro_rad_s).max(axis=1) < 0.98 * level].any()
    assert sat_true.sum() >= sat.sum() * 0.9
    none, lv = gyro_saturation(seq.imu.gyro_rad_s, "auto")
    assert not none.any() and np.isinf(lv).all()  # an unclipped walk: smooth peaks are not plateaus
    given, lv = gyro_saturation(clipped.imu.gyro_rad_s, level)
    assert np.allclose(lv, 0.995 * level) and given.sum() >= sat.sum()
    assert not gyro_saturation(clipped.imu.gyro_rad_s, "none")[0].any()


def test_front_end_counts_and_widens_only_saturated_steps(monkeypatch):
    _, clipped, level = _clipped(6, 60.0, 0.8)
    monkeypatch.setattr(frontend, "SATURATION_SIGMA_RAD_S", 4.0)
    cfg = ImuConfig(noise="phone")
    imu = prepare_imu(clipped, cfg)
    assert imu.counters["imu_gyro_saturated"] > 0 and imu.gyro_var_extra_rad2 is not None
    dt = imu.dt_s
    assert np.allclose(np.unique(imu.gyro_var_extra_rad2), [0.0, (4.0 * dt) ** 2])
    assert prepare_imu(clipped, dataclasses.replace(cfg, gyro_range_rad_s="none")).gyro_var_extra_rad2 is None
