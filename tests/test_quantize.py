"""int8 ONNX export (``network.export.quantize_onnx``, ``lio export --quantize int8``): close to the float32
model on windows it was not calibrated on, its metadata kept, loadable wherever an .onnx is, bad input refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lio.cli import main
from lio.data.simulator import simulate_dataset, simulate_sequence
from lio.data.windows import network_frame_windows, world_frame_arrays
from lio.errors import LioError
from lio.inference import load_velocity_net
from lio.zoo import resolve_checkpoint
from network.export import export_onnx, quantize_onnx
from network.model_files import VelocityNet, load_checkpoint_model, metadata, onnx_session

pytest.importorskip("onnxruntime.quantization")

# The pretrained small IONext (models/sim: widths 24-192, trained), int8 against float32 torch on a simulated walk
# it was not calibrated on: measured ||v_int8 - v|| / ||v|| = 0.013, max |dv| = 0.038 m/s, max |d log var| = 0.19
# (on the sim test split, 3486 windows, after `lio export` calibrated on 1024 train windows: 0.019, 0.093 m/s, 0.30);
# the bounds leave 2.5-3x of room.
# (The tiny IONext of conftest.save_tiny_checkpoint, randomised by conftest.randomise_weights, gives nearly the same
# v_mean for every window, std 3e-7 m/s, so it could not show a quantization error.)
REL_V, ABS_V_M_S, LOG_VAR = 0.04, 0.12, 0.5


def _walk(seed: int, duration_s: float, window: int) -> np.ndarray:
    arrays = world_frame_arrays(simulate_sequence("walk", duration_s, seed))
    starts = np.arange(0, arrays["imu_w"].shape[0] - window, 20)
    return network_frame_windows(arrays["imu_w"], arrays["yaw"], starts, window)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    d = tmp_path_factory.mktemp("int8")
    ckpt = resolve_checkpoint("sim")
    model, cfg = load_checkpoint_model(ckpt)
    x_cal, x = _walk(1, 30.0, 200), _walk(2, 20.0, 200)
    with torch.no_grad():
        v, cov = (t.numpy() for t in VelocityNet(model)(torch.from_numpy(x)))
    out, fp32 = export_onnx(ckpt, d / "int8.onnx", calibration=x_cal), export_onnx(ckpt, d / "fp32.onnx")
    data = simulate_dataset(d / "sim", 3, 12.0, seed=0, progress=False)
    meta = metadata(cfg, model)
    return {"d": d, "meta": meta, "x_cal": x_cal, "x": x, "v": v, "cov": cov, "out": out, "fp32": fp32, "data": data}


def test_int8_export_close_to_float32_torch(env):
    import onnx

    session, meta = onnx_session(env["out"], threads=1)
    v, cov = session.run(None, {"imu": env["x"]})
    dv = v - env["v"]
    assert np.linalg.norm(dv) / np.linalg.norm(env["v"]) < REL_V
    assert np.abs(dv).max() < ABS_V_M_S
    assert np.isfinite(cov).all() and np.all(np.linalg.eigvalsh(cov) > 0)
    d_log_var = np.log(np.diagonal(cov, axis1=1, axis2=2)) - np.log(np.diagonal(env["cov"], axis1=1, axis2=2))
    assert np.abs(d_log_var).max() < LOG_VAR
    graph = onnx.load(env["out"]).graph
    weights = [t for t in graph.initializer if t.data_type == onnx.TensorProto.INT8 and len(t.dims) == 4]
    n = meta["quantization"]["quantized_convolutions"]
    assert len(weights) == n == 15  # W1, W2, W3 of 5 blocks
    assert sum(node.op_type == "QuantizeLinear" for node in graph.node) == 2 * n  # each one's input and output
    assert env["out"].stat().st_size < 0.5 * env["fp32"].stat().st_size


def test_int8_metadata_and_loading(env):
    _, meta = onnx_session(env["out"])
    quant = meta.pop("quantization")
    assert meta == json.loads(json.dumps(env["meta"]))  # the float32 export's lio.json, plus "quantization"
    assert quant["calibration_windows"] == len(env["x_cal"]) and quant["weights"].startswith("int8")
    net = load_velocity_net(env["out"])  # an int8 .onnx loads like any .onnx (onnxruntime, both sessions)
    session, _ = onnx_session(env["out"], threads=1)
    for x in (env["x"][:3], env["x"]):
        v, cov = net.predict(x)
        v_ref, cov_ref = session.run(None, {"imu": x})
        np.testing.assert_allclose(v, v_ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(cov, cov_ref, rtol=1e-5, atol=1e-9)


def test_quantize_refuses_bad_windows(env):
    fp32 = env["fp32"].read_bytes()
    for bad in (np.zeros((0, 6, 200)), np.zeros((4, 6, 100)), np.zeros((6, 200))):
        with pytest.raises(LioError, match="calibration windows must be"):
            quantize_onnx(fp32, bad)
    nan = env["x_cal"][:4].copy()
    nan[1, 2, 3] = np.nan
    with pytest.raises(LioError, match="non-finite"):
        quantize_onnx(fp32, nan)


def _exit(args: list) -> int:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code


def test_cli_int8_export(env, capsys):
    out = env["d"] / "cli_int8.onnx"
    args = ["export", "sim", out, "--quantize", "int8", "--calibration-data", env["data"], "--calibration-windows", 50]
    assert _exit(args) == 0
    assert "int8, calibrated on 50 windows" in capsys.readouterr().out
    _, meta = onnx_session(out)
    assert meta["quantization"]["calibration_windows"] == 50 and meta["window_samples"] == 200


def test_cli_int8_bad_input(env, capsys):
    d, data = env["d"], env["data"]
    no_split = d / "no_split"
    no_split.mkdir()
    empty = d / "empty_val"
    empty.mkdir()
    (empty / "splits.json").write_text(json.dumps({"train": [], "val": [], "test": []}))
    out = d / "bad.onnx"
    q = ["--quantize", "int8"]
    cases = [
        (["export", "sim", out, *q], "--calibration-data"),  # no calibration data
        (["export", "sim", out, *q, "--calibration-data", d / "missing"], "missing"),
        (["export", "sim", out, *q, "--calibration-data", no_split], "splits.json"),
        (["export", "sim", out, *q, "--calibration-data", empty, "--split", "val"], "is empty"),
        (["export", "sim", out, *q, "--calibration-data", data, "--split", "dev"], "unknown split"),
        (["export", "sim", d / "bad.pt2", *q, "--calibration-data", data], ".onnx"),  # int8 needs an .onnx
        (["export", "sim", out, "--calibration-data", data], "--quantize"),  # calibration data without --quantize
    ]
    for args, why in cases:
        capsys.readouterr()
        assert _exit(args) == 2, args
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.startswith("lio: error:")]
        assert len(lines) == 1 and why in lines[0] and "Traceback" not in err, err
        assert not list(d.glob("bad*")) and not list(d.glob(".bad*")), f"{args}: an output was left behind"
