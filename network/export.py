"""Export a trained model as one self-contained file: a ``torch.export`` program (``.pt2``) or ONNX.

The exported module maps ``imu (B, 6, W)`` float32 windows in the network frame (channels
[gyro xyz, acc xyz], docs/architecture.md, section Network frame) to ``(v_mean (B, 3) [m/s], cov (B, 3, 3) [(m/s)^2])``.
Everything a consumer needs rides along as ``lio.json`` inside the file (an extra file of the
program / ONNX metadata): model name and config, window length and IMU rate, the frame and
channel conventions and the input normalisation (none: the stem's BatchNorm sees raw SI
units). Loading needs only torch (or only onnxruntime) — no lio, no training code::

    extra = {"lio.json": ""}
    net = torch.export.load("ionext.pt2", extra_files=extra).module()
    meta = json.loads(extra["lio.json"])
    v_mean, cov = net(imu)

Reading these files (and TorchScript files (``.pt``) written by earlier versions): :mod:`network.model_files`.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lio.errors import LioError
from lio.outputs import atomic_path
from network.model_files import VelocityNet, _parse_meta, load_checkpoint_model, metadata


def _atomic(path: Path, write) -> Path:
    with atomic_path(path) as tmp:
        write(tmp)
    return path


def onnx_form(model: nn.Module) -> nn.Module:
    """The form of ``model`` that the ONNX export traces: IONext's 2-D form (``set_layout_2d``; the fused
    path would fix the batch size in a trace), on a copy with the same weights; any other model as it is."""
    import copy

    from network.ionext import IONext

    if not isinstance(model, IONext):
        return model
    return copy.deepcopy(model).set_layout_2d().eval()


def export_program(ckpt: str | Path, out: str | Path) -> Path:
    """``torch.export`` the checkpoint's model (IONext's fused path: export keeps ``groups = B*C`` symbolic)
    with a dynamic batch axis (1 to 2^20) and its metadata as the extra file ``lio.json``."""
    model, cfg = load_checkpoint_model(ckpt)
    meta = metadata(cfg, model)
    net = VelocityNet(model).eval()
    example = torch.zeros(2, 6, meta["window_samples"])
    batch = torch.export.Dim("batch", min=1, max=2**20)
    with torch.no_grad():
        program = torch.export.export(net, (example,), dynamic_shapes=({0: batch},))
    text = json.dumps(meta)
    return _atomic(Path(out), lambda tmp: torch.export.save(program, tmp, extra_files={"lio.json": text}))


def export_torchscript(ckpt: str | Path, out: str | Path) -> Path:
    """Script the checkpoint's model (any batch size) with its metadata embedded (TorchScript is deprecated
    in torch: ``lio export`` writes :func:`export_program`; this stays for consumers of older files)."""
    model, cfg = load_checkpoint_model(ckpt)
    scripted = torch.jit.script(VelocityNet(model).eval())
    meta = json.dumps(metadata(cfg, model))
    return _atomic(Path(out), lambda tmp: torch.jit.save(scripted, tmp, _extra_files={"lio.json": meta}))


def export_onnx(
    ckpt: str | Path,
    out: str | Path,
    *,
    calibration: np.ndarray | Callable[[dict[str, Any]], np.ndarray] | None = None,
) -> Path:
    """Export to ONNX by tracing :func:`onnx_form` (IONext's 2-D form); with ``calibration`` windows
    (N, 6, W) float32, or a function of the model's :func:`metadata` that cuts them (the checkpoint is then
    read once), the int8 graph of :func:`quantize_onnx` calibrated on them.

    Needs the ``onnx`` package; the batch axis is dynamic and the metadata is stored as the
    model's ``lio.json`` metadata property.
    """
    model, cfg = load_checkpoint_model(ckpt)
    meta = metadata(cfg, model)
    windows = calibration(meta) if callable(calibration) else calibration
    data = onnx_bytes(onnx_form(model), meta)
    if windows is not None:
        data = quantize_onnx(data, windows)
    return _atomic(Path(out), lambda tmp: Path(tmp).write_bytes(data))


def quantize_onnx(model: bytes, windows: np.ndarray) -> bytes:
    """Static int8 quantization (``onnxruntime.quantization``, QDQ format) of an ONNX export (its bytes),
    calibrated on ``windows`` (N, 6, W) float32 network-frame windows (min-max of every quantized tensor).

    Quantized: the pointwise (1x1, channel-mixing) convolutions, IONext's W1 / W2 / W3 (91 % of the
    full-size model's weights): int8 weights per output channel, uint8 activations per tensor (int8
    activations ran 2x slower on onnxruntime's x86 kernels). Kept float32, as quantizing them cost the most
    accuracy for little time: the stem (one scale for gyro and accelerometer), the downsampling and
    depthwise convolutions, the normalisations and the head (``v_mean``, ``log_var`` / ``chol``, ``cov``).
    ``lio.json`` gains ``"quantization"``.
    """
    import tempfile

    try:
        import onnx
        from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
        from onnxruntime.quantization.shape_inference import quant_pre_process
    except ImportError:
        raise LioError("int8 quantization needs the 'onnx' and 'onnxruntime' packages") from None
    src = onnx.load_from_string(model)
    meta = _parse_meta(next((p.value for p in src.metadata_props if p.key == "lio.json"), ""), Path("model"))
    x = _calibration_input(windows, int(meta["window_samples"]))

    class Windows(CalibrationDataReader):
        def __init__(self) -> None:
            self.batches = iter(np.array_split(x, -(-len(x) // 64)))

        def get_next(self) -> dict[str, np.ndarray] | None:
            batch = next(self.batches, None)
            return None if batch is None else {"imu": batch}

    with tempfile.TemporaryDirectory() as tmp:
        raw, pre, out = (Path(tmp) / f"{n}.onnx" for n in ("raw", "pre", "int8"))
        raw.write_bytes(model)
        quant_pre_process(raw, pre)  # constant folding and shapes: every conv weight an initializer
        pointwise = _pointwise_convolutions(onnx.load(pre).graph)
        if not pointwise or "" in pointwise:
            raise LioError("the ONNX model has no (named) pointwise convolution to quantize")
        quantize_static(
            pre,
            out,
            Windows(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["Conv"],
            nodes_to_quantize=pointwise,
        )
        q = onnx.load(out)
    meta["quantization"] = {
        "weights": "int8 per output channel",
        "activations": "uint8 per tensor, min-max calibration",
        "layers": "the pointwise (1x1) convolutions; everything else float32",
        "quantized_convolutions": len(pointwise),
        "calibration_windows": int(len(x)),
    }
    del q.metadata_props[:]  # the tools' own entries; lio.json as the float32 export has it, plus the above
    entry = q.metadata_props.add()
    entry.key, entry.value = "lio.json", json.dumps(meta)
    return q.SerializeToString()


def _calibration_input(windows: np.ndarray, window_samples: int) -> np.ndarray:
    """``windows`` as contiguous float32 (N >= 1, 6, W) with finite values, or :class:`LioError`."""
    x = np.ascontiguousarray(windows, dtype=np.float32)
    shape = (6, window_samples)
    if x.ndim != 3 or x.shape[0] < 1 or x.shape[1:] != shape:
        raise LioError(f"calibration windows must be (N >= 1, {shape[0]}, {shape[1]}), got {x.shape}")
    if not np.isfinite(x).all():
        raise LioError("calibration windows hold non-finite values")
    return x


def _pointwise_convolutions(graph: Any) -> list[str]:
    """Names of the ONNX graph's channel-mixing 1x1 convolutions: weight (C_out, C_in > 1, 1[, 1])."""
    dims = {t.name: list(t.dims) for t in graph.initializer}
    return [
        n.name
        for n in graph.node
        if n.op_type == "Conv" and len(w := dims.get(n.input[1], [])) > 2 and w[1] > 1 and set(w[2:]) == {1}
    ]


def onnx_bytes(model: nn.Module, meta: dict[str, Any]) -> bytes:
    """``model`` (in eval mode) as a serialized ONNX model: input ``imu``, outputs ``v_mean`` and ``cov``, a
    dynamic batch axis, ``meta`` as the metadata property ``lio.json``."""
    import tempfile

    try:
        import onnx
    except ImportError:
        raise LioError("ONNX export needs the 'onnx' package (pip install onnx)") from None
    example = torch.zeros(2, 6, int(meta["window_samples"]))
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's deprecation notice of the TorchScript-based exporter
        torch.onnx.export(
            VelocityNet(model).eval(),
            (example,),
            Path(tmp) / "model.onnx",
            input_names=["imu"],
            output_names=["v_mean", "cov"],
            dynamic_axes={"imu": {0: "batch"}, "v_mean": {0: "batch"}, "cov": {0: "batch"}},
            dynamo=False,
        )
        m = onnx.load(Path(tmp) / "model.onnx")
    entry = m.metadata_props.add()
    entry.key, entry.value = "lio.json", json.dumps(meta)
    return m.SerializeToString()
