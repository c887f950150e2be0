"""The learned stance detector: IONext's stance head, its loss and training, and the filters' use of it."""

from __future__ import annotations

import csv
import functools
import json

import numpy as np
import pytest
import torch
import yaml

from filter.ekf import EkfConfig, run_ekf
from filter.frontend import initial_state, prepare_imu
from filter.smoother import SmootherConfig, run_smoother
from filter.sources import OracleSource
from filter.zupt import ZuptConfig, detect_stance, learned_stance_probability
from lio.data.sequence import read_sequence, write_sequence
from lio.data.simulator import simulate_dataset, simulate_sequence_with_truth
from lio.data.windows import world_frame_imu
from lio.errors import LioError
from lio.geometry import Rotation
from lio.status import OK
from network.ionext import IONext, IONextConfig
from network.losses import stance_loss, stance_targets
from network.train import load_train_config, train

TINY_OPTIONS = {"widths": [8, 16, 32, 64], "depths": [1, 1, 1, 1]}
TINY = IONextConfig(widths=(8, 16, 32, 64), depths=(1, 1, 1, 1), stance_head=True)


@functools.lru_cache(maxsize=1)
def _walk():
    """Seed 3: initial rest and two stops (32.6-36.1 s, 59.4-65.2 s)."""
    seq, _ = simulate_sequence_with_truth("walk3", 80.0, 3, "phone")
    return seq


def _still(imu_n: np.ndarray) -> np.ndarray:
    """A stance 'network': P = 1 where the window's own angular rate is below 0.05 rad/s (rotation-invariant)."""
    return (np.linalg.norm(imu_n[:, 0:3], axis=1) < 0.05).astype(float)


@pytest.mark.parametrize("hidden", [0, 32])
def test_stance_logits_agree_in_every_layout_and_only_with_the_head(hidden):
    torch.manual_seed(0)
    m = IONext(TINY.replace(stance_hidden=hidden)).eval()
    x = torch.randn(3, 6, 200)
    with torch.no_grad():
        fast = m(x)["stance_logit"]
        ref = m.set_fused(False)(x)["stance_logit"]
        flat = m.set_layout_2d()(x)["stance_logit"]
    assert fast.shape == (3, 200 // TINY.stem_kernel)
    torch.testing.assert_close(ref, fast, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(flat, fast, atol=1e-5, rtol=1e-5)
    assert "stance_logit" not in IONext(TINY.replace(stance_head=False))(x)


def test_stance_targets_average_each_block_and_skip_unlabelled_ones():
    stance = torch.tensor([[1.0, 1.0, 0.0, 1.0, 0.0, 0.0, -1.0, 1.0, 0.0]])  # 9 samples, 4 blocks of 2
    target, known = stance_targets(stance, 4)
    torch.testing.assert_close(target, torch.tensor([[1.0, 0.5, 0.0, 0.5]]))
    assert known.tolist() == [[True, True, True, False]]
    logit = torch.tensor([[2.0, 0.0, -1.0, 50.0]])
    want = -(np.log(1 / (1 + np.exp(-2.0))) + np.log(0.5) + np.log(1 - 1 / (1 + np.exp(1.0)))) / 3
    assert abs(float(stance_loss(logit, stance)) - want) < 1e-6
    assert stance_loss(logit, torch.full((1, 9), -1.0)) is None


def test_learned_probability_is_stitched_per_sample_from_dead_reckoned_windows():
    """With a rotation-invariant stance function the stitched probability is that function of each
    sample; the windows it sees are cut from the gyro's attitude (gravity on z within a degree)."""
    seq = _walk()
    imu = prepare_imu(seq)
    x0 = initial_state(seq, imu, "gt")
    seen = []

    def fn(imu_n):
        seen.append(imu_n)
        return _still(imu_n)

    prob = learned_stance_probability(imu, x0.k0, x0.R_wb, x0.b_g_rad_s, fn, 200)
    want = (np.linalg.norm(imu.gyro_rad_s, axis=1) < 0.05).astype(float)
    np.testing.assert_array_equal(prob[x0.k0 :], want[x0.k0 :])
    assert not prob[: x0.k0].any()
    windows = np.concatenate(seen)
    assert windows.shape[1:] == (6, 200) and windows.shape[0] >= 2 * len(imu) // 200 - 1
    R_gt = Rotation.from_quat(seq.gt.q_wb_xyzw[: len(imu)]) if len(seq.gt.t_s) == len(imu) else None
    if R_gt is not None:
        f_gt = world_frame_imu(R_gt, imu.gyro_rad_s, imu.acc_m_s2)[:, 5]
        assert abs(float(np.mean(windows[:, 5])) - float(np.mean(f_gt))) < 0.05


def _windows(data):
    """A few network-frame windows of the first sequence of ``data``."""
    from lio.data.windows import WindowDataset

    ds = WindowDataset(sorted(data.glob("*.h5"))[:1], cache_dir=data / "cache")
    return ds.__getitems__(np.arange(0, len(ds), max(1, len(ds) // 8)))["imu"]


class _StanceOracle(OracleSource):
    stance = staticmethod(_still)


def test_filters_apply_zero_velocity_where_the_learned_detector_says():
    seq = _walk()
    imu = prepare_imu(seq)
    zupt = ZuptConfig(mode="on", detector="learned")
    x0 = initial_state(seq, imu, "gt")
    prob = learned_stance_probability(imu, x0.k0, x0.R_wb, x0.b_g_rad_s, _still, 200)
    mask = detect_stance(imu, zupt, stance_prob=prob)
    gt = seq.gt

    def source(cls):
        return cls(gt.t_s, gt.p_w_m, gt.q_wb_xyzw, 0.1, seed=0)

    # labels: the detector's rule, but none before 10 s; the runs count the detector against them
    labels = mask & (imu.t_s > 10.0)
    labelled = seq.replace(stance_labels=labels)
    want = {"stance_samples": int(mask.sum()), "stance_label_samples": int(labels.sum())}
    want["stance_label_hits"] = want["stance_label_samples"]
    r = run_ekf(labelled, source(_StanceOracle), EkfConfig(zupt=zupt, loop="open"), init="gt")
    assert r.status == OK
    k_int = np.searchsorted(imu.t_s, r.t_s[1:] - 1e-9)
    assert r.counters["zupt_updates"] == int(mask[k_int].sum()) > 0
    assert {k: r.counters[k] for k in want} == want and want["stance_label_samples"] < want["stance_samples"]
    s = run_smoother(labelled, source(_StanceOracle), SmootherConfig(zupt=zupt), mode="batch")
    assert s.ok and s.counters["zupt_factors"] > 0
    assert {k: s.counters[k] for k in want} == want
    assert "stance_samples" not in run_ekf(seq, source(_StanceOracle), EkfConfig(zupt=zupt, loop="open")).counters
    from lio.pipeline import score_runs
    from lio.results import EstimatorResult
    from lio.trajectory import Trajectory

    run = EstimatorResult("ekf", Trajectory(r.t_s, r.p_w_m, r.q_wb_xyzw), OK, 0.0, r, r.counters)
    scored = score_runs(labelled, {"ekf": run})["methods"]["ekf"]
    assert scored["stance_precision"] == round(want["stance_label_hits"] / want["stance_samples"], 4) < 1.0
    assert scored["stance_recall"] == 1.0
    with pytest.raises(LioError, match="needs a network with a stance head"):
        run_ekf(seq, source(OracleSource), EkfConfig(zupt=zupt, loop="open"), init="gt")
    with pytest.raises(LioError, match="stance probability per IMU sample"):
        detect_stance(imu, zupt)


def test_training_learns_stance_from_labels(tmp_path):
    """Simulated walks with stops, labelled at rest (ground-truth speed below 0.05 m/s): the stance
    head's training cross-entropy falls by half and the validation accuracy beats the majority class."""
    data = tmp_path / "data"
    simulate_dataset(data, n_sequences=6, duration_s=60.0, seed=3, progress=False)
    rest = {}
    for f in sorted(data.glob("*.h5")):
        seq = read_sequence(f)
        v = np.linalg.norm(np.gradient(seq.gt.p_w_m, seq.gt.t_s, axis=0), axis=1)
        lab = np.interp(seq.imu.t_s, seq.gt.t_s, (v < 0.05).astype(float)) > 0.5
        rest[f.stem] = lab.mean()
        write_sequence(seq.replace(stance_labels=lab), f)
    val_rest = np.mean([rest[n] for n in json.loads((data / "splits.json").read_text())["val"]])
    assert 0.05 < np.mean(list(rest.values())) < 0.5 and 0.0 < val_rest < 0.5
    doc = {
        "model": {"name": "ionext", "options": {**TINY_OPTIONS, "stance_head": True}},
        "data": {"num_workers": 0, "stride_samples": 20, "val_stride_samples": 20},
        "optim": {"batch_size": 64, "lr": 3e-3, "max_epochs": 6, "nll_start_epoch": 10},
        "trainer": {"accelerator": "cpu", "threads": 1},
    }
    (tmp_path / "t.yaml").write_text(yaml.safe_dump(doc))
    train(load_train_config(tmp_path / "t.yaml", data=data), tmp_path / "run", progress=False)
    rows = list(csv.DictReader(open(tmp_path / "run" / "logs" / "version_0" / "metrics.csv")))
    bce = [float(r["train_stance_bce"]) for r in rows if r.get("train_stance_bce")]
    acc = [float(r["val_stance_acc"]) for r in rows if r.get("val_stance_acc")]
    assert len(bce) == 6 and bce[-1] < 0.5 * bce[0], bce
    assert acc[-1] > 1.0 - val_rest + 0.02, (acc, val_rest)  # beats "always moving" on val
    # the checkpoint's stance head on either runtime (the velocity on ONNX Runtime, the stance head on torch)
    from lio.inference import load_velocity_net

    ckpt = tmp_path / "run" / "checkpoints" / "best.ckpt"
    windows = np.asarray(_windows(data), dtype=np.float32)
    p_torch = load_velocity_net(ckpt).stance(windows)
    p_onnx = load_velocity_net(ckpt, runtime="onnx").stance(windows)
    assert p_torch.shape == (windows.shape[0], 200) and np.all((p_torch >= 0) & (p_torch <= 1))
    np.testing.assert_allclose(p_onnx, p_torch, atol=1e-5)
