"""Export: the TorchScript file alone reproduces the trained model's outputs."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from conftest import randomise_weights, save_tiny_checkpoint

from lio.errors import LioError
from network.export import export_onnx, export_torchscript
from network.model_files import VelocityNet, load_checkpoint_model, load_torchscript


@pytest.fixture
def ckpt(tmp_path):
    """A checkpoint as Lightning writes it, of a tiny IONext with random (trained-like) weights."""
    return save_tiny_checkpoint(tmp_path / "model.ckpt", randomise_weights)


def test_torchscript_export_matches_and_loads_without_lio(ckpt, tmp_path):
    model, _ = load_checkpoint_model(ckpt)
    x = torch.randn(5, 6, 200)
    with torch.no_grad():
        v_ref, cov_ref = VelocityNet(model)(x)
    out = export_torchscript(ckpt, tmp_path / "net.pt")
    net, meta = load_torchscript(out)
    with torch.no_grad():
        v, cov = net(x)
        v1, _ = net(x[:1])  # any batch size
    torch.testing.assert_close(v, v_ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(cov, cov_ref, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(v1, v_ref[:1], rtol=1e-5, atol=1e-6)
    assert meta["model"]["name"] == "ionext" and meta["window_samples"] == 200 and meta["normalisation"] == "none"
    # a fresh interpreter with only torch reproduces the outputs
    torch.save(x, tmp_path / "x.pt")
    code = (
        f"import torch, json; e={{'lio.json': ''}}; n=torch.jit.load(r'{out}', _extra_files=e); "
        f"v, c = n(torch.load(r'{tmp_path / 'x.pt'}')); print(json.dumps(v.tolist()))"
    )
    r = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    torch.testing.assert_close(torch.tensor(json.loads(r.stdout)), v_ref, rtol=1e-5, atol=1e-6)


def test_onnx_export_where_available(ckpt, tmp_path):
    pytest.importorskip("onnx")
    out = export_onnx(ckpt, tmp_path / "net.onnx")
    import onnx

    m = onnx.load(out)
    assert any(p.key == "lio.json" for p in m.metadata_props)


def test_bad_checkpoints(tmp_path):
    with pytest.raises(LioError, match="no such checkpoint"):
        load_checkpoint_model(tmp_path / "nope.ckpt")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"garbage")
    with pytest.raises(LioError, match="not a readable checkpoint"):
        load_checkpoint_model(junk)
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(LioError, match="not a lio training checkpoint"):
        load_checkpoint_model(other)
