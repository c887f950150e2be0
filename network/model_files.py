"""Read a model file of any kind: a training checkpoint (``checkpoints/*.ckpt``), a ``torch.export`` program
(``.pt2``) or TorchScript file (``.pt``, earlier versions) from ``lio export``, or an ONNX export (an ONNX
Runtime session); the ``lio.json`` metadata riding along, and the checks of a file.

Writing these files: :mod:`network.export`.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import warnings
import zipfile
from collections.abc import Callable, Iterator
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


def _is_torchscript(path: Path) -> bool:
    """A TorchScript archive: a zip file with the serialized ``code/`` of a module."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            return any("/code/" in n or n.startswith("code/") for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


@contextlib.contextmanager
def _quiet_torch() -> Iterator[None]:
    """No warning (``Detected pickle protocol ...``) and no logged traceback (``torch.export.load``'s
    ``Ran into the following error``) from torch while a file is read: lio reports a refusal in one line."""
    loggers = [logging.getLogger(n) for n in ("torch", "torch.export", "torch._export", "torch.serialization")]
    levels = [lg.level for lg in loggers]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for lg in loggers:
                lg.setLevel(logging.CRITICAL + 1)
            yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


@contextlib.contextmanager
def _weights_only_loads() -> Iterator[None]:
    """torch's safe mode for every ``torch.load`` inside (``TORCH_FORCE_WEIGHTS_ONLY_LOAD``): even a call
    that passes ``weights_only=False`` (``torch.export.load`` does, for pickled weights) loads tensors only."""
    saved = {k: os.environ.get(k) for k in ("TORCH_FORCE_WEIGHTS_ONLY_LOAD", "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD")}
    os.environ["TORCH_FORCE_WEIGHTS_ONLY_LOAD"] = "1"
    os.environ.pop("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", None)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


#: Where a ``torch.export`` archive keeps what ``torch.export.load`` would unpickle or run: legacy pickled
#: state (``data/weights/<model>.pt``), compiled code (AOTInductor's shared libraries) and other back ends.
_REFUSED_DIRS = ("data/aotinductor/", "data/executorch/", "data/mtia", "xl_model_weights/")


def _archive_members(path: Path) -> dict[str, zipfile.ZipInfo]:
    """The members of a ``torch.export`` archive relative to its one top folder (what torch reads)."""
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (OSError, zipfile.BadZipFile, ValueError):
        raise LioError("not a model file from 'lio export' (not a zip archive)", path=path) from None
    if not infos or "/" not in infos[0].filename:
        raise LioError("not a model file from 'lio export' (no archive folder)", path=path)
    top = infos[0].filename.split("/", 1)[0] + "/"
    if any(not i.filename.startswith(top) for i in infos):
        raise LioError("not a model file from 'lio export' (members outside the archive folder)", path=path)
    return {i.filename[len(top) :]: i for i in infos}


def _payload_config(path: Path, z: zipfile.ZipFile, info: zipfile.ZipInfo) -> dict[str, Any]:
    if info.file_size > 64 * 2**20:
        raise LioError(f"{info.filename}: implausibly large ({info.file_size} bytes)", path=path)
    try:
        doc = json.loads(z.read(info))
    except (ValueError, zipfile.BadZipFile, OSError):
        doc = None
    config = doc.get("config") if isinstance(doc, dict) else None
    if not isinstance(config, dict) or not all(isinstance(v, dict) for v in config.values()):
        raise LioError(f"{info.filename}: not a torch.export payload config", path=path)
    return config


def _check_payloads(path: Path, z: zipfile.ZipFile, rel: str, info: zipfile.ZipInfo) -> None:
    """A weights / constants config: every payload a raw tensor (``weight_*`` / ``tensor_*``), none pickled."""
    prefix = "weight_" if rel.startswith("data/weights/") else "tensor_"
    for fqn, meta in _payload_config(path, z, info).items():
        if meta.get("use_pickle") is not False:
            raise LioError(f"refused: {rel} asks to unpickle {fqn!r} (use_pickle), which can run code", path=path)
        name = meta.get("path_name")
        if not isinstance(name, str) or not name.startswith(prefix) or "/" in name or ".." in name:
            raise LioError(f"refused: {rel}: {fqn!r} is not a raw tensor payload ({name!r})", path=path)


def _check_sample_inputs(path: Path, z: zipfile.ZipFile, rel: str, info: zipfile.ZipInfo) -> None:
    """Sample inputs are a pickle torch loads with ``weights_only`` and, failing that, without: they must
    load as tensors only."""
    try:
        with _quiet_torch():
            torch.load(io.BytesIO(z.read(info)), map_location="cpu", weights_only=True)
    except Exception:
        raise LioError(f"refused: {rel} holds pickled objects other than tensors", path=path) from None


def check_program_archive(path: Path) -> None:
    """Refuse, before ``torch.export.load`` opens it, a ``.pt2`` archive with anything torch would unpickle
    without ``weights_only`` (a payload with ``use_pickle``, a custom / opaque object, legacy pickled state,
    sample inputs that are not plain tensors) or load as code (AOTInductor): one :class:`LioError`."""
    members = _archive_members(path)
    with zipfile.ZipFile(path) as z:
        for rel, info in members.items():
            if rel.startswith(_REFUSED_DIRS) or (
                rel.startswith(("data/weights/", "data/constants/")) and rel.endswith(".pt")
            ):
                raise LioError(f"refused: {rel} is pickled state or compiled code, not a lio export", path=path)
            if rel.startswith(("data/weights/", "data/constants/")) and rel.endswith(".json"):
                _check_payloads(path, z, rel, info)
            elif rel.startswith("data/sample_inputs/") or rel.endswith(".pt"):
                _check_sample_inputs(path, z, rel, info)
    if "archive_format" not in members or not any(r.startswith("models/") for r in members):
        raise LioError("not a model file from 'lio export' (no torch.export program inside)", path=path)


def load_checkpoint_model(ckpt: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """The model of a training checkpoint (``checkpoints/*.ckpt``) in eval mode, and its config dict.

    Where the checkpoint recorded the data it was trained on (IMU rate, window samples), the config
    carries it as ``cfg["trained_on"]``.
    """
    from network.body_frame import build_velocity_model

    ckpt = Path(ckpt)
    if ckpt.is_dir():
        raise LioError("is a folder, not a checkpoint file (give runs/<run>/checkpoints/best.ckpt)", path=ckpt)
    if not ckpt.is_file():
        raise LioError("no such checkpoint", path=ckpt)
    if ckpt.suffix == ".onnx":
        raise LioError("is an ONNX export, not a training checkpoint (give the .ckpt it was exported from)", path=ckpt)
    try:
        with _quiet_torch():  # a TorchScript file or a refused pickle: reported below in one line
            # weights_only: tensors and plain containers only; a pickled object that would run code on
            # load (or anything but a checkpoint) is refused before it is built
            state = torch.load(ckpt, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        if _is_torchscript(ckpt):
            raise LioError(
                "is an exported TorchScript model, not a training checkpoint (give runs/<run>/checkpoints/*.ckpt)",
                path=ckpt,
            ) from None
        raise LioError(
            f"not a readable checkpoint or not a lio checkpoint ({exc.__class__.__name__})", path=ckpt
        ) from None
    if isinstance(state, torch.jit.ScriptModule):
        raise LioError(
            "is an exported TorchScript model, not a training checkpoint (give runs/<run>/checkpoints/*.ckpt)",
            path=ckpt,
        )
    hp = state.get("hyper_parameters") if isinstance(state, dict) else None
    raw_cfg = hp.get("config") if isinstance(hp, dict) else None
    cfg: dict[str, Any] = raw_cfg if isinstance(raw_cfg, dict) else {}
    mcfg = cfg.get("model")
    if (
        not isinstance(mcfg, dict)
        or not isinstance(mcfg.get("name"), str)
        or not isinstance(mcfg.get("options", {}), dict)
        or not isinstance(state.get("state_dict"), dict)
    ):
        raise LioError("not a lio training checkpoint (no model config inside)", path=ckpt)
    try:
        data = cfg.get("data")
        frame = data.get("input_frame", "network") if isinstance(data, dict) else "network"
        model = build_velocity_model(mcfg["name"], mcfg.get("options", {}), frame)
    except LioError as exc:
        raise LioError(str(exc), path=ckpt) from None
    weights = {k[len("model.") :]: v for k, v in state["state_dict"].items() if k.startswith("model.")}
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0] if lines else exc.__class__.__name__
        detail = detail if len(detail) <= 160 else detail[:157] + "..."
        raise LioError(f"weights do not fit model {mcfg['name']!r}: {detail}", path=ckpt) from None
    trained_on = state.get("lio_data")
    if isinstance(trained_on, dict):
        cfg = {**cfg, "trained_on": dict(trained_on)}
    return model.eval(), cfg


_INPUT_TEXT = {
    "network": "imu (B, 6, W) float32: [gyro xyz rad/s, acc xyz m/s^2 (specific force, gravity kept)], "
    "each sample rotated to the world by its R_wb, then yaw of the first sample removed",
    "body": "imu (B, 15, W) float32: [gyro xyz rad/s, acc xyz m/s^2] in the body frame, then R_nb = "
    "Rz(psi_0)^T R_wb of each sample row-major (psi_0: the yaw of the first sample)",
}


def input_channels(meta: dict[str, Any]) -> int:
    """The input channels of a model with :func:`metadata` ``meta`` (6; 15 for ``input_frame: body``);
    :class:`LioError` for a frame lio does not know."""
    from lio.data.windows import INPUT_CHANNELS

    frame = meta.get("input_frame", "network")
    if frame not in INPUT_CHANNELS:
        raise LioError(f"unknown input frame {frame!r} in the model's metadata", field="input_frame")
    return INPUT_CHANNELS[frame]


def metadata(cfg: dict[str, Any], model: nn.Module) -> dict[str, Any]:
    data = cfg.get("data", {})
    window_s = float(data.get("window_s", 1.0))
    trained_on: dict[str, Any] = cfg.get("trained_on") or {}
    # the data's rate as recorded at training; older checkpoints: the model's nominal window over T
    nominal_window: int = getattr(getattr(model, "config", None), "window", 200)
    window = int(trained_on.get("window_samples") or nominal_window)
    rate = float(trained_on.get("imu_rate_hz") or window / window_s)
    frame = str(data.get("input_frame", "network"))
    return {
        "export_format": EXPORT_FORMAT,
        "model": cfg["model"],
        "window_samples": window,
        "window_s": window_s,
        "imu_rate_hz": rate,
        "input_frame": frame,
        "input": _INPUT_TEXT[frame],
        "output": "v_mean (B, 3) m/s in the same frame: (p(t0+T) - p(t0)) / T; cov (B, 3, 3) (m/s)^2",
        "normalisation": "none",
        "orientation_source": data.get("orientation_source", "gt"),
        "envelope": trained_on.get("envelope"),  # lio.envelope.MotionEnvelope as JSON; None: not recorded
    }


def _parse_meta(text: str, path: Path) -> dict[str, Any]:
    """The ``lio.json`` metadata of an exported file, a JSON object."""
    if not text:
        raise LioError("no lio.json metadata inside; not exported by lio", path=path)
    try:
        meta = json.loads(text)
    except ValueError:
        meta = None
    if not isinstance(meta, dict):
        raise LioError("lio.json metadata inside is not a JSON object", path=path)
    return meta


def _check_model_file(path: Path) -> None:
    if path.is_dir():
        raise LioError("is a folder, not an exported model file", path=path)
    if not path.is_file():
        raise LioError("no such exported model", path=path)


def load_torchscript(path: str | Path) -> tuple[torch.jit.ScriptModule, dict[str, Any]]:
    """Load a TorchScript file from ``lio export`` (earlier versions): the module and its ``lio.json`` metadata."""
    path = Path(path)
    _check_model_file(path)
    if path.suffix == ".onnx":
        raise LioError("is an ONNX export: run it with --runtime onnx", path=path)
    extra = {"lio.json": ""}
    try:
        net = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as exc:
        raise LioError(
            f"not a TorchScript file from 'lio export' (a training checkpoint must end in .ckpt) "
            f"({exc.__class__.__name__})",
            path=path,
        ) from None
    return net, _parse_meta(extra["lio.json"], path)


def load_exported(path: str | Path) -> tuple[Callable[[Tensor], tuple[Tensor, Tensor]], dict[str, Any]]:
    """Load a file from ``lio export`` for torch: a ``torch.export`` program (``.pt2``) or an older TorchScript
    file; the callable module and its ``lio.json`` metadata."""
    path = Path(path)
    _check_model_file(path)
    if path.suffix == ".onnx":
        raise LioError("is an ONNX export: run it with --runtime onnx", path=path)
    if _is_torchscript(path):
        return load_torchscript(path)
    check_program_archive(path)
    extra = {"lio.json": ""}
    try:
        with _quiet_torch(), _weights_only_loads():
            program = torch.export.load(str(path), extra_files=extra)
    except LioError:
        raise
    except Exception as exc:
        raise LioError(
            f"not a model file from 'lio export' (a training checkpoint must end in .ckpt) ({exc.__class__.__name__})",
            path=path,
        ) from None
    meta = _parse_meta(extra["lio.json"], path)
    return program.module(), meta


def onnx_session(model: str | Path | bytes, *, threads: int | None = None, where: str | Path = "model"):
    """An onnxruntime CPU session of an ONNX model (a file or its bytes) and the model's ``lio.json``
    metadata; ``threads`` intra-op threads (default: onnxruntime's)."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise LioError("--runtime onnx needs the 'onnxruntime' package (pip install onnxruntime)") from None
    if not isinstance(model, bytes):
        where = Path(model)
        _check_model_file(where)
        model = where.read_bytes()
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    if threads is not None:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    try:
        session = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise LioError(f"not an ONNX model onnxruntime can run ({exc.__class__.__name__})", path=where) from None
    meta = _parse_meta(session.get_modelmeta().custom_metadata_map.get("lio.json", ""), Path(where))
    names = [i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()]
    if names != (["imu"], ["v_mean", "cov"]):
        raise LioError(f"not an ONNX export of 'lio export' (inputs/outputs {names})", path=where)
    return session, meta
