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

Writing them never meets a full disk inside torch: torch's archive writer (C++) cannot report a failed write
as an error one can recover from (on ``ENOSPC`` it raises ``RuntimeError: basic_ios::clear``, and the
half-written archive's destructor then throws again and aborts the process: ``terminate ... c10::Error``,
exit 134). So the archive is written into a FIFO named ``<stem>.pt2`` (torch names the archive's top folder
after its file) that a small child process copies into the output's temporary file with plain writes; a write
error there is reported back (one :class:`lio.outputs.WriteError` naming the user's file), and the child
reads on to the end, so torch's writes always succeed. Where FIFOs are missing the archive is built in memory
(its top folder is then torch's default, ``archive``).
"""

from __future__ import annotations

import errno
import io
import json
import os
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lio.errors import LioError
from lio.outputs import atomic_path, fits_file_name
from network.model_files import VelocityNet, _parse_meta, input_channels, load_checkpoint_model, metadata


def _atomic(path: Path, write) -> Path:
    with atomic_path(path) as tmp:
        write(tmp)
    return path


#: Run by :func:`_write_through_fifo` in a child process (``FIFO FILE``): opens the FIFO, creates FILE, says
#: ``ready``, copies the FIFO into FILE with plain writes to its end (after a write error it reads on and discards,
#: so the writer of the FIFO never fails), then prints the error's number (0: none). Signals are ignored: it ends
#: with its input.
_COPY_FIFO = r"""
import os, signal, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
r = os.open(sys.argv[1], os.O_RDONLY)
err = 0
try:
    w = os.open(sys.argv[2], os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
except OSError as e:
    w, err = -1, e.errno or 5
sys.stdout.write("ready\n")
sys.stdout.flush()
while True:
    block = os.read(r, 1 << 20)
    if not block:
        break
    view = memoryview(block)
    while view and not err:
        try:
            view = view[os.write(w, view):]
        except OSError as e:
            err = e.errno or 5
if w >= 0:
    try:
        os.close(w)
    except OSError as e:
        err = err or e.errno or 5
sys.stdout.write(f"{err}\n")
"""
#: The longest wait for the copy of a finished archive to reach the disk [s].
_COPY_TIMEOUT_S = 300.0


def _write_archive(out: Path, file_name: str, save: Callable[[Any], None]) -> Path:
    """``save(f)`` (``torch.export.save`` / ``torch.jit.save`` of something to ``f``) into ``out`` atomically,
    the archive's top folder named after ``file_name``'s stem (module docstring: through a FIFO of that name;
    in memory where none can be made). An error writing ``out`` is a :class:`lio.outputs.WriteError`."""
    with atomic_path(out) as tmp, _fifo(file_name) as fifo:
        if fifo is None:
            buf = io.BytesIO()
            save(buf)
            tmp.write_bytes(buf.getbuffer())
        else:
            _write_through_fifo(fifo, tmp, save)
    return out


@contextmanager
def _fifo(file_name: str) -> Iterator[Path | None]:
    """A new FIFO ``file_name`` in a private temporary folder (removed after the block); ``None`` where the
    system has no FIFOs or cannot make one (a full temporary folder)."""
    if not hasattr(os, "mkfifo") or not fits_file_name(file_name):
        yield None
        return
    try:
        folder = tempfile.TemporaryDirectory(prefix="lio-export-")
    except OSError:
        yield None
        return
    fifo = Path(folder.name) / file_name
    try:
        os.mkfifo(fifo, 0o600)
    except OSError:
        folder.cleanup()
        yield None
        return
    with folder:
        yield fifo


def _write_through_fifo(fifo: Path, tmp: Path, save: Callable[[Any], None]) -> None:
    """``save(str(fifo))`` with the FIFO ``fifo`` copied into ``tmp`` by a child process (:data:`_COPY_FIFO`);
    :class:`OSError` naming ``tmp`` if that write failed."""
    hold = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # a reader, so that the next open needs none
    ours = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)  # a writer, so that the child sees no end before torch's
    try:
        child = subprocess.Popen(
            [sys.executable, "-I", "-S", "-c", _COPY_FIFO, str(fifo), str(tmp)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            start_new_session=True,  # no Ctrl-C of the terminal's process group: it must read to the end
        )
        assert child.stdout is not None
        ready = child.stdout.readline()
        os.close(hold)
        hold = -1
        if ready.strip() != b"ready":
            raise LioError("could not start the process that writes the exported file", path=tmp)
        save(str(fifo))
    finally:
        if hold >= 0:
            os.close(hold)
        os.close(ours)  # on an error torch's writer may still hold the FIFO: the child reads on until it is gone
    try:
        report, _ = child.communicate(timeout=_COPY_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise LioError(f"writing the exported file took over {_COPY_TIMEOUT_S:g} s", path=tmp) from None
    words = report.split()
    err = int(words[-1]) if words and words[-1].isdigit() else errno.EIO  # EIO: it ended without saying how
    if err or child.returncode:
        err = err or errno.EIO
        raise OSError(err, os.strerror(err), str(tmp))


def onnx_form(model: nn.Module) -> nn.Module:
    """The form of ``model`` that the ONNX export traces: IONext's 2-D form (``set_layout_2d``; the fused
    path would fix the batch size in a trace), on a copy with the same weights; any other model as it is."""
    import copy

    from network.body_frame import BodyFrameNet
    from network.ionext import IONext

    if isinstance(model, BodyFrameNet):  # the rotation stays; its backbone takes the 2-D form
        return BodyFrameNet(onnx_form(model.backbone)).eval()
    if not isinstance(model, IONext):
        return model
    return copy.deepcopy(model).set_layout_2d().eval()


def export_program(ckpt: str | Path, out: str | Path) -> Path:
    """``torch.export`` the checkpoint's model (IONext's fused path: export keeps ``groups = B*C`` symbolic)
    with a dynamic batch axis (1 to 2^20) and its metadata as the extra file ``lio.json``."""
    model, cfg = load_checkpoint_model(ckpt)
    meta = metadata(cfg, model)
    net = VelocityNet(model).eval()
    example = torch.zeros(2, input_channels(meta), meta["window_samples"])
    batch = torch.export.Dim("batch", min=1, max=2**20)
    with torch.no_grad():
        program = torch.export.export(net, (example,), dynamic_shapes=({0: batch},))
    text = json.dumps(meta)
    out = Path(out)
    return _write_archive(
        out, f"{out.stem}.pt2", lambda f: torch.export.save(program, f, extra_files={"lio.json": text})
    )


def export_torchscript(ckpt: str | Path, out: str | Path) -> Path:
    """Script the checkpoint's model (any batch size) with its metadata embedded (TorchScript is deprecated
    in torch: ``lio export`` writes :func:`export_program`; this stays for consumers of older files)."""
    model, cfg = load_checkpoint_model(ckpt)
    scripted = torch.jit.script(VelocityNet(model).eval())
    meta = json.dumps(metadata(cfg, model))
    out = Path(out)
    return _write_archive(out, out.name, lambda f: torch.jit.save(scripted, f, _extra_files={"lio.json": meta}))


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
    try:
        import onnx
        from onnxruntime.quantization import CalibrationDataReader
    except ImportError:
        raise LioError("int8 quantization needs the 'onnx' and 'onnxruntime' packages") from None
    src = onnx.load_from_string(model)
    meta = _parse_meta(next((p.value for p in src.metadata_props if p.key == "lio.json"), ""), Path("model"))
    x = _calibration_input(windows, int(meta["window_samples"]), input_channels(meta))

    class Windows(CalibrationDataReader):
        def __init__(self) -> None:
            self.batches = iter(np.array_split(x, -(-len(x) // 64)))

        def get_next(self) -> dict[str, np.ndarray] | None:
            batch = next(self.batches, None)
            return None if batch is None else {"imu": batch}

    try:
        q, pointwise = _quantized(model, Windows)
    except OSError as exc:  # onnxruntime's tools work on files: a full temporary folder
        raise LioError(
            f"int8 quantization could not write its working files in {tempfile.gettempdir()} ({exc.strerror or exc})"
        ) from None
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


def _quantized(model: bytes, windows: Any) -> tuple[Any, list[str]]:
    """``quantize_onnx``'s work on files in a temporary folder (onnxruntime's tools take paths): the int8
    ``onnx.ModelProto`` and the names of the pointwise convolutions it quantized; ``windows()`` reads batches."""
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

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
            windows(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["Conv"],
            nodes_to_quantize=pointwise,
        )
        return onnx.load(out), pointwise


def _calibration_input(windows: np.ndarray, window_samples: int, channels: int = 6) -> np.ndarray:
    """``windows`` as contiguous float32 (N >= 1, C, W) with finite values, or :class:`LioError`."""
    x = np.ascontiguousarray(windows, dtype=np.float32)
    shape = (channels, window_samples)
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
    try:
        import onnx
    except ImportError:
        raise LioError("ONNX export needs the 'onnx' package (pip install onnx)") from None
    example = torch.zeros(2, input_channels(meta), int(meta["window_samples"]))
    buf = io.BytesIO()  # in memory: no temporary file for a full disk to refuse
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's deprecation notice of the TorchScript-based exporter
        torch.onnx.export(
            VelocityNet(model).eval(),
            (example,),
            buf,  # type: ignore[arg-type]  # the TorchScript-based exporter (dynamo=False) writes to a file object
            input_names=["imu"],
            output_names=["v_mean", "cov"],
            dynamic_axes={"imu": {0: "batch"}, "v_mean": {0: "batch"}, "cov": {0: "batch"}},
            dynamo=False,
        )
    m = onnx.load_from_string(buf.getvalue())
    entry = m.metadata_props.add()
    entry.key, entry.value = "lio.json", json.dumps(meta)
    return m.SerializeToString()
