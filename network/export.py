"""Export a trained model as one self-contained file: TorchScript (and ONNX where it traces).

The exported module maps ``imu (B, 6, W)`` float32 windows in the network frame (channels
[gyro xyz, acc xyz], DESIGN section 3) to ``(v_mean (B, 3) [m/s], cov (B, 3, 3) [(m/s)^2])``.
Everything a consumer needs rides along as ``lio.json`` inside the file (TorchScript extra
file / ONNX metadata): model name and config, window length and IMU rate, the frame and
channel conventions and the input normalisation (none: the stem's BatchNorm sees raw SI
units). Loading needs only torch — no lio, no training code::

    extra = {"lio.json": ""}
    net = torch.jit.load("ionext.pt", _extra_files=extra)
    meta = json.loads(extra["lio.json"])
    v_mean, cov = net(imu)
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from lio.errors import LioError
from network.heads import covariance

EXPORT_FORMAT = 1


class VelocityNet(nn.Module):
    """A registered model plus its head's covariance: ``imu -> (v_mean, cov)``."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, imu: Tensor) -> tuple[Tensor, Tensor]:
        out = self.model(imu)
        return out["v_mean"], covariance(out)


def load_checkpoint_model(ckpt: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """The model of a training checkpoint (``checkpoints/*.ckpt``) in eval mode, and its config dict."""
    from network.registry import build_model

    ckpt = Path(ckpt)
    if not ckpt.is_file():
        raise LioError("no such checkpoint", path=ckpt)
    try:
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise LioError(f"not a readable checkpoint ({exc.__class__.__name__})", path=ckpt) from None
    cfg = (state.get("hyper_parameters") or {}).get("config")
    if not isinstance(cfg, dict) or "model" not in cfg or "state_dict" not in state:
        raise LioError("not a lio training checkpoint (no model config inside)", path=ckpt)
    model = build_model(cfg["model"]["name"], **cfg["model"].get("options", {}))
    weights = {k[len("model."):]: v for k, v in state["state_dict"].items() if k.startswith("model.")}
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        raise LioError(f"weights do not fit model {cfg['model']['name']!r}: {str(exc).splitlines()[0]}",
                       path=ckpt) from None
    return model.eval(), cfg


def metadata(cfg: dict[str, Any], model: nn.Module) -> dict[str, Any]:
    data = cfg.get("data", {})
    window = int(getattr(getattr(model, "config", None), "window", 200))
    return {
        "export_format": EXPORT_FORMAT,
        "model": cfg["model"],
        "window_samples": window,
        "window_s": float(data.get("window_s", 1.0)),
        "imu_rate_hz": window / float(data.get("window_s", 1.0)),
        "input": "imu (B, 6, W) float32: [gyro xyz rad/s, acc xyz m/s^2 (specific force, gravity kept)], "
                 "each sample rotated to the world by its R_wb, then yaw of the first sample removed",
        "output": "v_mean (B, 3) m/s in the same frame: (p(t0+T) - p(t0)) / T; cov (B, 3, 3) (m/s)^2",
        "normalisation": "none",
        "orientation_source": data.get("orientation_source", "gt"),
    }


def _atomic(path: Path, write) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def export_torchscript(ckpt: str | Path, out: str | Path) -> Path:
    """Script the checkpoint's model (any batch size) with its metadata embedded."""
    model, cfg = load_checkpoint_model(ckpt)
    scripted = torch.jit.script(VelocityNet(model).eval())
    meta = json.dumps(metadata(cfg, model))
    return _atomic(Path(out), lambda tmp: torch.jit.save(scripted, tmp, _extra_files={"lio.json": meta}))


def load_torchscript(path: str | Path) -> tuple[torch.jit.ScriptModule, dict[str, Any]]:
    """Load an exported file: the module and its ``lio.json`` metadata."""
    path = Path(path)
    if not path.is_file():
        raise LioError("no such exported model", path=path)
    extra = {"lio.json": ""}
    try:
        net = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as exc:
        raise LioError(f"not a TorchScript file ({exc.__class__.__name__})", path=path) from None
    if not extra["lio.json"]:
        raise LioError("no lio.json metadata inside; not exported by lio", path=path)
    return net, json.loads(extra["lio.json"])


def export_onnx(ckpt: str | Path, out: str | Path) -> Path:
    """Export to ONNX via tracing the three-branch path (the fused path fixes the batch size).

    Needs the ``onnx`` package; the batch axis is dynamic and the metadata is stored as the
    model's ``lio.json`` metadata property.
    """
    try:
        import onnx
    except ImportError:
        raise LioError("ONNX export needs the 'onnx' package (pip install onnx)") from None
    from network.registry import build_model

    model, cfg = load_checkpoint_model(ckpt)
    opts = dict(cfg["model"].get("options", {}))
    if getattr(getattr(model, "config", None), "fused", False):
        opts["fused"] = False
        ref = build_model(cfg["model"]["name"], **opts)
        ref.load_state_dict(model.state_dict())
        model = ref.eval()
    net = VelocityNet(model).eval()
    window = metadata(cfg, model)["window_samples"]
    example = torch.zeros(2, 6, window)
    meta = json.dumps(metadata(cfg, model))

    def write(tmp: str) -> None:
        torch.onnx.export(net, (example,), tmp, input_names=["imu"], output_names=["v_mean", "cov"],
                          dynamic_axes={"imu": {0: "batch"}, "v_mean": {0: "batch"}, "cov": {0: "batch"}},
                          dynamo=False)
        m = onnx.load(tmp)
        entry = m.metadata_props.add()
        entry.key, entry.value = "lio.json", meta
        onnx.save(m, tmp)

    return _atomic(Path(out), write)
