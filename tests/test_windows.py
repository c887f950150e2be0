"""Learning windows: gravity-aligned frame, targets, augmentations, cache, batching."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lio.data.sequence import write_sequence
from lio.data.splits import write_splits
from lio.data.windows import Augmentation, WindowConfig, WindowDataset
from lio.errors import LioError


@pytest.fixture
def seq_file(tmp_path, make_sequence):
    seq = make_sequence(duration_s=6.0, a_w=(0.2, -0.1, 0.0), tilt_rad=0.3)
    return write_sequence(seq, tmp_path / "data" / "s.h5"), seq


def _reference_window(seq, k, W):
    """Per-sample reference: rotate each sample with its own R_wb, then remove psi_k."""
    R = Rotation.from_quat(seq.gt.q_wb_xyzw[k : k + W])
    M = R.as_matrix()[0]
    psi = np.arctan2(M[1, 0], M[0, 0])
    Rz_t = Rotation.from_euler("z", -psi)
    gyro = Rz_t.apply(R.apply(seq.imu.gyro_rad_s[k : k + W]))
    acc = Rz_t.apply(R.apply(seq.imu.acc_m_s2[k : k + W]))
    v = Rz_t.apply((seq.gt.p_w_m[k + W] - seq.gt.p_w_m[k]) * 200.0 / W)
    return np.concatenate([gyro, acc], axis=1).T, v


def test_windows_match_per_sample_reference(seq_file, tmp_path):
    path, seq = seq_file
    ds = WindowDataset([path], cache_dir=tmp_path / "cache")
    W = ds.window_samples
    assert W == 200 and len(ds) == len(range(0, len(seq.imu) - W, 10))
    for i in (0, 7, len(ds) - 1):
        item = ds[i]
        k = int(item["start"])
        imu_ref, v_ref = _reference_window(seq, k, W)
        np.testing.assert_allclose(item["imu"], imu_ref, atol=2e-5)
        np.testing.assert_allclose(item["v_mean"], v_ref, atol=1e-5)
    # gravity-aligned: specific force is +g on z whatever the tilt and heading
    batch = ds.__getitems__(np.arange(len(ds)))
    assert batch["imu"].shape == (len(ds), 6, 200)
    np.testing.assert_allclose(batch["imu"][:, 5, :].mean(), 9.81, atol=1e-4)
    # the yaw of the first sample is removed: the first gyro sample's heading is zero
    np.testing.assert_allclose(batch["imu"][:, 2, :], 0.3, atol=1e-5)  # world z-rate


def test_mean_velocity_target_is_displacement_over_T(seq_file, tmp_path):
    path, seq = seq_file
    ds = WindowDataset([path], cache_dir=tmp_path / "cache")
    item = ds[3]
    k = int(item["start"])
    t0, t1 = seq.imu.t_s[k], seq.imu.t_s[k + 200]
    v0, a = np.array([1.0, 0.5, 0.0]), np.array([0.2, -0.1, 0.0])
    v_mean_w = v0 + a * 0.5 * (t0 + t1)  # exact for constant acceleration
    psi = item["yaw0"]
    np.testing.assert_allclose(item["v_mean"], Rotation.from_euler("z", -psi).apply(v_mean_w), atol=1e-5)


def test_yaw_augmentation_rotates_input_and_target_together(seq_file, tmp_path):
    path, _ = seq_file
    plain = WindowDataset([path], cache_dir=tmp_path / "c")
    aug = WindowDataset(
        [path],
        augment=Augmentation(yaw=True, gyro_bias_rad_s=0, acc_bias_m_s2=0, gravity_tilt_deg=0),
        cache_dir=tmp_path / "c",
    )
    a, b = plain.__getitems__(range(20)), aug.__getitems__(range(20))
    for j in range(20):
        # one rotation about z maps (acc, v) of the plain window onto the augmented one
        ang_acc = np.arctan2(b["imu"][j, 4], b["imu"][j, 3]) - np.arctan2(a["imu"][j, 4], a["imu"][j, 3])
        ang_v = np.arctan2(b["v_mean"][j, 1], b["v_mean"][j, 0]) - np.arctan2(a["v_mean"][j, 1], a["v_mean"][j, 0])
        wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
        np.testing.assert_allclose(wrap(ang_acc - ang_v), 0.0, atol=1e-3)
        np.testing.assert_allclose(np.linalg.norm(b["v_mean"][j]), np.linalg.norm(a["v_mean"][j]), rtol=1e-5)
        np.testing.assert_allclose(b["imu"][j, 5], a["imu"][j, 5], atol=1e-4)  # z untouched


def test_bias_and_tilt_augmentations_stay_in_tlio_ranges(seq_file, tmp_path):
    path, _ = seq_file
    plain = WindowDataset([path], cache_dir=tmp_path / "c").__getitems__(range(40))
    bias = WindowDataset([path], augment=Augmentation(yaw=False, gravity_tilt_deg=0), cache_dir=tmp_path / "c")
    b = bias.__getitems__(range(40))
    d = b["imu"] - plain["imu"]
    assert np.allclose(d, d[:, :, :1], atol=1e-5)  # constant per window
    assert np.abs(d[:, :3]).max() <= 0.05 and np.abs(d[:, 3:]).max() <= 0.2
    assert np.abs(d[:, :3]).max() > 0.02 and np.abs(d[:, 3:]).max() > 0.1
    np.testing.assert_array_equal(b["v_mean"], plain["v_mean"])
    tilt = WindowDataset(
        [path], augment=Augmentation(yaw=False, gyro_bias_rad_s=0, acc_bias_m_s2=0), cache_dir=tmp_path / "c"
    ).__getitems__(range(40))
    acc = tilt["imu"][:, 3:, 0]
    ang = np.degrees(np.arccos(acc[:, 2] / np.linalg.norm(acc, axis=1)))
    base = np.degrees(np.arccos(plain["imu"][:, 5, 0] / np.linalg.norm(plain["imu"][:, 3:, 0], axis=1)))
    assert np.all(np.abs(ang - base) <= 5.0 + 1e-3) and np.max(np.abs(ang - base)) > 1.0
    np.testing.assert_array_equal(tilt["v_mean"], plain["v_mean"])


def test_augmentation_is_deterministic_per_seed_epoch_index(seq_file, tmp_path):
    path, _ = seq_file
    ds = WindowDataset([path], augment=Augmentation(), cache_dir=tmp_path / "c", seed=3)
    a = ds.__getitems__([4, 9])
    np.testing.assert_array_equal(ds[9]["imu"], a["imu"][1])  # batch == item
    ds.set_epoch(1)
    assert not np.allclose(ds[9]["imu"], a["imu"][1])
    ds.set_epoch(0)
    again = pickle.loads(pickle.dumps(ds))  # as a DataLoader worker gets it
    np.testing.assert_array_equal(again.__getitems__([4, 9])["imu"], a["imu"])


def test_random_shift_keeps_windows_valid(seq_file, tmp_path):
    path, seq = seq_file
    ds = WindowDataset([path], WindowConfig(random_shift=True), augment=Augmentation.none(), cache_dir=tmp_path / "c")
    b = ds.__getitems__(range(len(ds)))
    assert np.any(b["start"] % 10 != 0)
    assert b["start"].max() + 200 < len(seq.imu)


def test_cache_reused_and_device_source(seq_file, tmp_path):
    path, _ = seq_file
    cache = tmp_path / "c"
    WindowDataset([path], cache_dir=cache)
    n_files = len(list(cache.iterdir()))
    ds = WindowDataset([path], cache_dir=cache)
    assert len(list(cache.iterdir())) == n_files
    dev = WindowDataset([path], WindowConfig(orientation_source="device"), cache_dir=cache)
    np.testing.assert_allclose(dev[2]["imu"], ds[2]["imu"], atol=1e-5)  # fixture device == truth


def test_from_split_and_errors(tmp_path, make_sequence):
    d = tmp_path / "ds"
    for n in ("a", "b", "c"):
        write_sequence(make_sequence(name=n, duration_s=3.0), d / f"{n}.h5")
    write_splits(d, {"train": ["a", "b"], "val": ["c"], "test": ["missing"]}, "hand-made")
    ds = WindowDataset.from_split(d, "train")
    assert ds.names == ["a", "b"] and len(ds) == 2 * len(range(0, 601 - 200, 10))
    with pytest.raises(LioError, match="missing"):
        WindowDataset.from_split(d, "test")
    with pytest.raises(LioError, match="does not exist"):
        WindowDataset.from_split(tmp_path / "nope", "train")
    with pytest.raises(LioError, match="orientation_source"):
        WindowConfig(orientation_source="magic")


def test_torch_dataloader_batches(seq_file, tmp_path):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    path, _ = seq_file
    ds = WindowDataset([path], augment=Augmentation(), cache_dir=tmp_path / "c")
    dl = DataLoader(
        ds,
        batch_size=16,
        shuffle=True,
        generator=torch.Generator().manual_seed(0),
        collate_fn=lambda b: {k: torch.from_numpy(np.asarray(v)) for k, v in b.items()},
    )
    batch = next(iter(dl))
    assert batch["imu"].shape == (16, 6, 200) and batch["imu"].dtype == torch.float32


def test_windows_carry_the_stance_labels(tmp_path, make_sequence):
    seq = make_sequence(duration_s=4.0)
    lab = (np.arange(len(seq.imu)) // 50) % 2 == 0
    with_lab = write_sequence(seq.replace(stance_labels=lab), tmp_path / "d" / "a.h5")
    without = write_sequence(seq.replace(name="b"), tmp_path / "d" / "b.h5")
    ds = WindowDataset([with_lab, without], cache_dir=tmp_path / "cache")
    batch = ds.__getitems__(np.arange(len(ds)))
    W = ds.window_samples
    assert batch["stance"].shape == (len(ds), W) and batch["stance"].dtype == np.float32
    for i in range(len(ds)):
        k = int(batch["start"][i])
        want = lab[k : k + W].astype(np.float32) if batch["seq"][i] == 0 else np.full(W, -1.0, np.float32)
        np.testing.assert_array_equal(batch["stance"][i], want)
