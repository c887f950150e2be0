"""Body-frame input windows (``input_frame: body``) and the network that reads them (network.body_frame)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import lio_exit_code

from filter.ekf import build_closed_loop_windows
from filter.strapdown import gyro_step_integrals
from lio.data.sequence import write_sequence
from lio.data.simulator import simulate_sequence
from lio.data.windows import Augmentation, WindowConfig, WindowDataset, WindowSamples, orientations_at
from lio.geometry import Rotation, rot_z, yaw_rad
from network.body_frame import BodyFrameNet, build_velocity_model, cholesky_3x3

K, W = 600, 200


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    seq = simulate_sequence("walk", 10.0, seed=0, imu_grade="ideal")
    return seq, write_sequence(seq, tmp_path_factory.mktemp("body") / "walk.h5")


def _expected(seq, k: int) -> np.ndarray:
    """The formula, independently: raw samples, then ``Rz(psi_k)^T R_wb(t)`` row-major per sample."""
    R = Rotation.from_quat(seq.gt.q_wb_xyzw[k : k + W]).as_matrix()
    R_nb = rot_z(-yaw_rad(R[:1]))[0] @ R
    return np.concatenate(
        [seq.imu.gyro_rad_s[k : k + W].T, seq.imu.acc_m_s2[k : k + W].T, R_nb.reshape(W, 9).T], axis=0
    )


def test_training_inference_and_closed_loop_cut_the_same_body_window(walk, tmp_path):
    seq, f = walk
    cfg = WindowConfig(stride_samples=10, input_frame="body")
    ds = WindowDataset([f], cfg, Augmentation.none(), cache_dir=tmp_path / "cache")
    train = ds[int(np.nonzero(ds.starts == K)[0][0])]["imu"]
    rot = orientations_at(seq, seq.imu.t_s, "gt")
    infer = WindowSamples.of(rot, seq.imu.gyro_rad_s, seq.imu.acc_m_s2, "body").windows(np.array([K]), W)[0]
    assert train.shape == infer.shape == (15, W)
    np.testing.assert_array_equal(train, infer)
    np.testing.assert_allclose(infer, _expected(seq, K), atol=2e-5)  # float32
    dt = 1.0 / seq.imu_rate_hz
    oi = gyro_step_integrals(seq.imu.gyro_rad_s, dt)
    R_i = Rotation.from_quat(seq.gt.q_wb_xyzw[K]).as_matrix()
    fast = build_closed_loop_windows(
        seq.imu.gyro_rad_s,
        seq.imu.acc_m_s2,
        oi,
        dt,
        np.array([K]),
        W,
        R_i,
        np.zeros(3),
        np.zeros(3),
        input_frame="body",
    )[0]
    np.testing.assert_allclose(fast, infer, atol=2e-5)  # gyro integration of the ideal IMU


def test_yaw_augmentation_turns_the_attitude_and_the_target_not_the_samples(walk, tmp_path):
    _, f = walk
    cfg = WindowConfig(stride_samples=10, input_frame="body")
    plain = WindowDataset([f], cfg, Augmentation.none(), cache_dir=tmp_path / "c")
    yaw_only = Augmentation(yaw=True, gyro_bias_rad_s=0.0, acc_bias_m_s2=0.0, gravity_tilt_deg=0.0)
    turned = WindowDataset([f], cfg, yaw_only, cache_dir=tmp_path / "c")
    a, b = plain[5], turned[5]
    np.testing.assert_array_equal(a["imu"][:6], b["imu"][:6])
    R_a, R_b = a["imu"][6:, 0].reshape(3, 3), b["imu"][6:, 0].reshape(3, 3)
    R_yaw = R_b @ R_a.T  # one rotation about z turns every sample's attitude and the target
    assert abs(R_yaw[2, 2] - 1) < 1e-5
    turned_a = np.einsum("ij,jkw->ikw", R_yaw, a["imu"][6:].reshape(3, 3, W))
    np.testing.assert_allclose(b["imu"][6:].reshape(3, 3, W), turned_a, atol=1e-5)
    np.testing.assert_allclose(b["v_mean"], R_yaw @ a["v_mean"], atol=1e-5)


def test_closed_form_cholesky_matches_torch():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(64, 3, 3, generator=g, dtype=torch.float64)
    S = A @ A.transpose(-1, -2) + 1e-3 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(cholesky_3x3(S), torch.linalg.cholesky(S))


def test_body_frame_net_rotates_mean_and_covariance_by_the_middle_attitude():
    torch.manual_seed(0)
    net = build_velocity_model("ionext", {"widths": [8, 16, 32, 64], "depths": [1, 1, 1, 1]}, "body").eval()
    assert isinstance(net, BodyFrameNet)
    x = torch.randn(4, 15, W)
    R = torch.from_numpy(Rotation.from_rotvec(np.random.default_rng(1).normal(size=(4, 3))).as_matrix()).float()
    x[:, 6:15, W // 2] = R.reshape(4, 9)
    with torch.no_grad():
        out, inner = net(x), net.backbone(x)
    torch.testing.assert_close(out["v_mean"], (R @ inner["v_mean"].unsqueeze(-1)).squeeze(-1))
    S = R @ torch.diag_embed(torch.exp(inner["log_var"])) @ R.transpose(-1, -2)
    torch.testing.assert_close(out["chol"] @ out["chol"].transpose(-1, -2), S, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(out["log_var"], torch.log(torch.diagonal(S, dim1=-2, dim2=-1)), rtol=1e-4, atol=1e-5)


def test_a_body_frame_model_trains_and_fuses(tmp_path):
    """``lio train`` with ``data.input_frame: body``: its checkpoint says so, takes 15-channel windows, and the
    network, the closed-loop EKF and the smoother run on it."""
    from lio.inference import load_velocity_net
    from lio.pipeline import run_methods

    def lio(*args) -> int:
        return lio_exit_code([str(a) for a in args])

    assert lio("simulate", tmp_path / "sim", "--sequences", "3", "--duration", "20") == 0
    cfg = tmp_path / "body.yaml"
    cfg.write_text(
        "model: {name: ionext, options: {widths: [8, 16, 32, 64], depths: [1, 1, 1, 1]}}\n"
        "data: {input_frame: body, num_workers: 0, stride_samples: 20}\n"
        "optim: {batch_size: 32, max_epochs: 1}\ntrainer: {accelerator: cpu, devices: 1, threads: 1}\n"
    )
    assert lio("train", cfg, "--data", tmp_path / "sim", "--out", tmp_path / "run") == 0
    net = load_velocity_net(tmp_path / "run" / "checkpoints" / "best.ckpt")
    assert net.input_frame == "body" and "(B, 15, W)" in net.meta["input"]
    f = Path(tmp_path / "sim" / "sim_000.h5")
    from lio.data.sequence import read_sequence

    seq = read_sequence(f)
    runs = run_methods(f, seq, ["network", "ekf", "smoother"], net=net, log=lambda *_: None)
    for m, r in runs.items():
        assert np.all(np.isfinite(r.trajectory.p_w_m)), m
    assert lio("export", tmp_path / "run" / "checkpoints" / "best.ckpt", tmp_path / "m.onnx") == 0
    onnx = load_velocity_net(tmp_path / "m.onnx")  # the export takes the same 15-channel windows
    rot = orientations_at(seq, seq.imu.t_s, "gt")
    x = WindowSamples.of(rot, seq.imu.gyro_rad_s, seq.imu.acc_m_s2, "body").windows(np.arange(0, 1000, 100), W)
    (v, cov), (v_onnx, cov_onnx) = net.predict(x), onnx.predict(x)
    np.testing.assert_allclose(v_onnx, v, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(cov_onnx, cov, rtol=1e-3, atol=1e-8)
