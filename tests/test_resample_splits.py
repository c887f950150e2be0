"""Resampling to a uniform grid and split bookkeeping."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lio.data.resample import resample_imu
from lio.data.splits import random_split, read_splits, write_splits
from lio.errors import LioError


def test_resample_non_uniform_linear_signal_exactly():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(1 / 230, 1 / 200, size=3000)) + 5.0
    f = lambda tt: np.stack([tt, 2 * tt, -tt + 9.81 * 0], axis=1)  # noqa: E731
    acc = f(t) + np.array([0, 0, 9.81])
    tu, g, a, info = resample_imu(t, f(t), acc, 200.0)
    np.testing.assert_allclose(np.diff(tu), 1 / 200, atol=1e-9)
    assert tu[0] == t[0] and tu[-1] <= t[-1]
    # a linear signal survives interpolation (the low-pass is skipped below 1.2x the target)
    np.testing.assert_allclose(g, f(tu), atol=1e-9)
    assert 200 < info["original_rate_hz"] < 230 and info["imu_gaps_s"] == []


def test_resample_downsampling_filters_aliases_and_records_gaps():
    t = np.arange(0, 10, 1e-3)
    t = np.concatenate([t[:4000], t[4500:]])  # a 0.5 s gap
    tone = np.sin(2 * np.pi * 2.0 * t)[:, None] * np.ones(3)
    alias = np.sin(2 * np.pi * 390.0 * t)[:, None] * np.ones(3)  # folds to 10 Hz at 200 Hz
    acc = tone + alias + np.array([0, 0, 9.81])
    tu, g, a, info = resample_imu(t, tone + alias, acc, 200.0)
    ok = tu < 3.9
    assert np.max(np.abs(g[ok] - np.sin(2 * np.pi * 2.0 * tu[ok])[:, None])) < 0.05
    assert info["original_rate_hz"] == pytest.approx(1000.0) and len(info["imu_gaps_s"]) == 1


def test_resample_rejects_duplicates_and_nan():
    t = np.arange(100) / 200.0
    t[50] = t[49]
    z = np.zeros((100, 3))
    with pytest.raises(LioError, match="duplicate timestamp"):
        resample_imu(t, z, z + [0, 0, 9.81], 200.0)
    t = np.arange(100) / 200.0
    g = z.copy()
    g[3, 1] = np.nan
    with pytest.raises(LioError, match="gyroscope: non-finite value at sample 3"):
        resample_imu(t, g, z, 200.0)


def test_random_split_is_seeded_8_1_1(tmp_path):
    names = [f"s{i:02d}" for i in range(20)]
    a, b = random_split(names, seed=4), random_split(names, seed=4)
    assert a == b and (len(a["train"]), len(a["val"]), len(a["test"])) == (16, 2, 2)
    assert sorted(a["train"] + a["val"] + a["test"]) == names
    assert random_split(names, seed=5) != a
    small = random_split(["x", "y", "z"], seed=0)
    assert all(len(small[k]) == 1 for k in ("train", "val", "test"))
    write_splits(tmp_path, a, "random 8:1:1, seed 4")
    assert json.loads((tmp_path / "splits.json").read_text())["method"] == "random 8:1:1, seed 4"
    assert read_splits(tmp_path) == a
    (tmp_path / "splits.json").write_text("{broken")
    with pytest.raises(LioError, match="not valid JSON"):
        read_splits(tmp_path)


def test_labels_take_the_nearest_raw_sample():
    from lio.data.resample import resample_labels

    t_raw = np.array([0.0, 0.1, 0.2, 0.35])
    lab = np.array([1, 0, 1, 0], bool)
    q = np.array([-1.0, 0.0, 0.04, 0.05, 0.06, 0.27, 0.28, 1.0])
    # 0.05 is a tie between 0.0 and 0.1: the earlier sample
    np.testing.assert_array_equal(resample_labels(q, t_raw, lab), [1, 1, 1, 1, 0, 1, 0, 0])
