"""Inference runtimes: ONNX Runtime and torch.export programs give the torch model's outputs on the same windows."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import randomise_weights

from lio.data.simulator import simulate_sequence
from lio.data.windows import network_frame_windows, world_frame_imu
from lio.errors import LioError
from lio.geometry import Rotation, yaw_rad
from lio.inference import load_velocity_net
from lio.pipeline import run_methods
from lio.settings import load_filter_settings
from network.export import export_onnx, export_program, export_torchscript
from network.model_files import VelocityNet, load_checkpoint_model, load_exported, onnx_session

RTOL = 1e-4


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """The pretrained small IONext (``models/sim``: a random tiny IONext's outputs hardly depend on the
    window, std 1e-7 m/s, and could not show a difference) and 1 s windows of a simulated walk."""
    from lio.zoo import resolve_checkpoint

    d = tmp_path_factory.mktemp("ort")
    ckpt = resolve_checkpoint("sim")
    seq = simulate_sequence("walk", 8.0, seed=2)
    rot = Rotation.from_quat(seq.gt.q_wb_xyzw)  # the simulator's IMU and ground truth share the grid
    imu_w = world_frame_imu(rot, seq.imu.gyro_rad_s, seq.imu.acc_m_s2)
    windows = network_frame_windows(imu_w, yaw_rad(rot.as_matrix()), np.arange(0, len(imu_w) - 200, 37), 200)
    model, _ = load_checkpoint_model(ckpt)
    with torch.no_grad():
        v, cov = VelocityNet(model)(torch.from_numpy(windows))
    assert v.numpy()[:, :2].std(axis=0).min() > 0.05  # horizontal velocities that differ between windows [m/s]
    return {"d": d, "ckpt": ckpt, "seq": seq, "x": windows, "v": v.numpy(), "cov": cov.numpy()}


def _close(v, cov, env, n=None):
    n = len(env["v"]) if n is None else n
    np.testing.assert_allclose(v, env["v"][:n], rtol=RTOL, atol=1e-6)
    np.testing.assert_allclose(cov, env["cov"][:n], rtol=RTOL, atol=1e-8)


def test_onnx_export_on_onnxruntime_equals_torch(env):
    ort = pytest.importorskip("onnxruntime")
    path = export_onnx(env["ckpt"], env["d"] / "net.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])  # onnxruntime alone
    meta = json.loads(session.get_modelmeta().custom_metadata_map["lio.json"])
    assert meta["window_samples"] == 200 and meta["imu_rate_hz"] == 200.0
    assert len(env["x"]) > 20
    v, cov = session.run(None, {"imu": env["x"]})
    _close(v, cov, env)
    v1, cov1 = session.run(None, {"imu": env["x"][:1]})  # the batch axis is dynamic
    _close(v1, cov1, env, 1)


def test_load_velocity_net_on_onnxruntime(env):
    path = env["d"] / "net2.onnx"
    export_onnx(env["ckpt"], path)
    for net in (load_velocity_net(env["ckpt"], runtime="onnx"), load_velocity_net(path)):
        v, cov = net.predict(env["x"])
        _close(v, cov, env)
        v, cov = net.predict(env["x"][:3])  # the small-batch session
        _close(v, cov, env, 3)
        assert net.window_samples == 200 and net.imu_rate_hz == 200.0
    assert load_velocity_net(path).predict(np.zeros((0, 6, 200), np.float32))[0].shape == (0, 3)


def test_full_size_ionext_onnx_equals_torch(tmp_path):
    """The default (full-size, fused) IONext through its ONNX graph (the 2-D form)."""
    from network.export import onnx_bytes, onnx_form
    from network.model_files import metadata
    from network.registry import build_model

    model = build_model("ionext").eval()
    randomise_weights(model)
    cfg = {"model": {"name": "ionext", "options": {}}}
    session, meta = onnx_session(onnx_bytes(onnx_form(model), metadata(cfg, model)), threads=1)
    x = np.random.default_rng(0).normal(0, 1, (2, 6, meta["window_samples"])).astype(np.float32)
    with torch.no_grad():
        v_ref, cov_ref = (t.numpy() for t in VelocityNet(model)(torch.from_numpy(x)))
    v, cov = session.run(None, {"imu": x})
    np.testing.assert_allclose(v, v_ref, rtol=RTOL, atol=1e-5)
    np.testing.assert_allclose(cov, cov_ref, rtol=RTOL, atol=1e-8)


@pytest.mark.slow  # torch.export traces for ~15 s, a fresh interpreter loads it for ~15 s
def test_torch_export_program_equals_torch_and_loads_with_torch_alone(env):
    out = export_program(env["ckpt"], env["d"] / "net.pt2")
    net, meta = load_exported(out)
    assert meta["model"]["name"] == "ionext" and meta["window_samples"] == 200
    with torch.no_grad():
        v, cov = net(torch.from_numpy(env["x"]))
        v1, cov1 = net(torch.from_numpy(env["x"][:1]))
    _close(v.numpy(), cov.numpy(), env)
    _close(v1.numpy(), cov1.numpy(), env, 1)
    v2, cov2 = load_velocity_net(out).predict(env["x"])  # a .pt2 wherever a checkpoint is accepted
    _close(v2, cov2, env)
    np.save(env["d"] / "x.npy", env["x"])
    code = (
        f"import torch, json, numpy as np; e={{'lio.json': ''}}; "
        f"n=torch.export.load(r'{out}', extra_files=e).module(); "
        f"v, c = n(torch.from_numpy(np.load(r'{env['d'] / 'x.npy'}'))); print(json.dumps(v.tolist()))"
    )
    r = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True, cwd=env["d"])
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(np.array(json.loads(r.stdout.splitlines()[-1])), env["v"], rtol=RTOL, atol=1e-6)


def test_old_torchscript_files_still_load(env):
    out = export_torchscript(env["ckpt"], env["d"] / "old.pt")
    v, cov = load_velocity_net(out).predict(env["x"])
    _close(v, cov, env)


def test_ekf_closed_loop_same_on_both_runtimes(env):
    """The EKF with the network in the loop: the same trajectory on torch and on ONNX Runtime (lio filter
    --runtime onnx)."""
    from lio.cli import main
    from lio.data.sequence import write_sequence
    from lio.trajectory import read_tum

    seq_file = write_sequence(env["seq"], env["d"] / "walk.h5")
    net = load_velocity_net(env["ckpt"])
    runs = run_methods(seq_file, env["seq"], ["ekf"], net=net, settings=load_filter_settings(None, oracle=False))
    assert runs["ekf"].status.usable and runs["ekf"].counters["source_calls"] > 5, runs["ekf"].counters
    out = env["d"] / "filter_onnx"
    args = ["filter", seq_file, "--checkpoint", env["ckpt"], "--methods", "ekf", "--runtime", "onnx", "--out", out]
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    assert exc.value.code == 0
    onnx_traj = read_tum(out / "ekf.tum")
    np.testing.assert_allclose(onnx_traj.t_s, runs["ekf"].trajectory.t_s, atol=1e-9)
    np.testing.assert_allclose(onnx_traj.p_w_m, runs["ekf"].trajectory.p_w_m, atol=1e-3)


def test_runtime_errors(env, tmp_path):
    from onnx import TensorProto, helper, save

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    save(helper.make_model(graph), tmp_path / "other.onnx")
    with pytest.raises(LioError, match="other.onnx.*(lio.json|onnxruntime can run)"):
        load_velocity_net(tmp_path / "other.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(LioError, match="junk.onnx: not an ONNX model"):
        load_velocity_net(tmp_path / "junk.onnx")
    with pytest.raises(LioError, match="--runtime"):
        load_velocity_net(env["ckpt"], runtime="tensorrt")
    (tmp_path / "junk.pt2").write_bytes(b"junk")
    with pytest.raises(LioError, match="junk.pt2: --runtime onnx runs"):
        load_velocity_net(tmp_path / "junk.pt2", runtime="onnx")
    with pytest.raises(LioError, match="junk.pt2: not a model file from 'lio export'"):
        load_velocity_net(tmp_path / "junk.pt2")
