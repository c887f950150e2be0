"""Model registry, torchvision style: one name -> (builder, default config, description).

    build_model("ionext")                          # the paper's IONext
    build_model("ionext", cov="full", fused=False) # overrides are config fields
    list_models()                                  # [ModelInfo(name, parameters, macs, ...)]

Every registered model maps ``(B, 6, T)`` IMU windows to the shared head's dict
(``network.heads``), so one training / loss / filter interface serves all of them.

Overrides are the fields of the model's frozen config class, validated like any config
(:mod:`lio.config`; lists are accepted for tuple fields). Unknown model names and bad options
raise :class:`lio.errors.LioError` naming the model and the key.

MACs ("per 1 s window") are counted with ``torch.utils.flop_counter.FlopCounterMode`` on a
batch of one window of ``config.window`` samples, eval mode, MACs = FLOPs / 2. It counts
convolutions (grouped / depthwise included) and matrix products (linear, mm, bmm,
baddbmm, and the gate products ``W_ih x_t``, ``W_hh h_t`` of ``nn.LSTM`` at every step);
element-wise work - BN, activations, softmax, pooling, residual adds, the dynamic-kernel
assembly - is not counted, as usual for CNN MAC figures. IONext is counted
on its reference path (``fused=False``: every depthwise branch at its own kernel size), i.e.
the architecture's MACs, not the fast path's (which pads kernels to 17 taps).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import torch
from torch import nn

from lio.config import from_dict
from lio.errors import LioError
from network.ctin import CTIN, CTINConfig
from network.eqnio import EqNIO, EqNIOConfig
from network.imot import IMoT, IMoTConfig
from network.imunet import IMUNet, IMUNetConfig
from network.ionext import IONext, IONextConfig
from network.resnet_tlio import ResNetTLIO, ResNetTLIOConfig
from network.rnin import RNIN, RNINConfig
from network.ronin_lstm import RoninLSTM, RoninLSTMConfig
from network.ronin_resnet import RoninResNetConfig, ronin_resnet
from network.ronin_tcn import RoninTCN, RoninTCNConfig
from network.sbiptvt import SBIPTVT, SBIPTVTConfig


@dataclass(frozen=True)
class ModelInfo:
    name: str
    description: str
    parameters: int
    macs_per_window: int
    """Multiply-accumulates for one window of ``window`` samples (see module docstring)."""
    window: int
    config: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class _Entry:
    name: str
    builder: Callable[[Any], nn.Module]
    default_config: Any
    description: str


_REGISTRY: dict[str, _Entry] = {}


def register_model(
    name: str,
    builder: Callable[[Any], nn.Module],
    default_config: Any,
    description: str = "",
    *,
    overwrite: bool = False,
) -> None:
    """Register ``builder(config) -> nn.Module`` under ``name``; ``default_config`` is a
    (frozen) dataclass instance whose fields are the valid overrides."""
    if not dataclasses.is_dataclass(default_config) or isinstance(default_config, type):
        raise LioError(f"default config of {name!r} must be a dataclass instance", field="default_config")
    if name in _REGISTRY and not overwrite:
        raise LioError(f"model {name!r} is already registered", field="name")
    _REGISTRY[name] = _Entry(name, builder, default_config, description)
    _info.cache_clear()


def _entry(name: str) -> _Entry:
    if name not in _REGISTRY:
        raise LioError(f"unknown model {name!r}; registered: {sorted(_REGISTRY)}", field="model")
    return _REGISTRY[name]


def get_config(name: str, **overrides: Any) -> Any:
    """The default config of ``name`` with ``overrides`` applied, validated by :func:`lio.config.from_dict`
    (lists are accepted for tuple fields)."""
    cfg = _entry(name).default_config
    fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.init}
    try:
        return from_dict(type(cfg), {**fields, **overrides})
    except LioError as exc:
        raise LioError(f"model {name!r}: {exc}") from None


#: The most parameters a model built from a config may have: far above the paper's IONext (10.6 M), far
#: below what a typo in a checkpoint or a training config (``widths: [200000, ...]``) would allocate.
MAX_PARAMETERS = 200_000_000


def _check_size(name: str, config: Any, overrides: dict[str, Any]) -> None:
    """Refuse a config whose model would have over :data:`MAX_PARAMETERS` parameters, counted on the
    ``meta`` device (shapes only, nothing allocated)."""
    try:
        with torch.device("meta"):
            n = count_parameters(_entry(name).builder(config))
    except LioError:
        raise
    except Exception:  # a builder that computes on its tensors: counted when it is built for real
        return
    if n > MAX_PARAMETERS:
        keys = ", ".join(sorted(overrides)) or "the defaults"
        raise LioError(
            f"model {name!r} would have {n:,} parameters, over the limit of {MAX_PARAMETERS:,} (options: {keys})",
            field="model.options",
        )


def check_model_size(name: str, **overrides: Any) -> None:
    """Validate ``overrides`` (:func:`get_config`) and the size of the model they build, without building it."""
    _check_size(name, get_config(name, **overrides), overrides)


def build_model(name: str, **overrides: Any) -> nn.Module:
    """Build the registered model ``name`` (train mode, fresh weights) with config overrides; a config over
    :data:`MAX_PARAMETERS` parameters is refused before anything is allocated."""
    config = get_config(name, **overrides)
    _check_size(name, config, overrides)
    return _entry(name).builder(config)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def _rnn_layer_flops(input_shape, w_ih, w_hh, *args, out_shape=None, **kwargs) -> int:
    """One LSTM layer and direction (``aten.mkldnn_rnn_layer``, what ``nn.LSTM`` runs as on CPU):
    ``2 B T (rows x cols)`` of ``W_ih`` and ``W_hh``; the gates' element-wise work is not counted."""
    frames = math.prod(input_shape[:-1])  # B * T, either layout
    return 2 * frames * (math.prod(w_ih) + math.prod(w_hh))


def _register_rnn_flops() -> None:
    from torch.utils.flop_counter import flop_registry, register_flop_formula

    if torch.ops.aten.mkldnn_rnn_layer not in flop_registry:
        register_flop_formula(torch.ops.aten.mkldnn_rnn_layer)(_rnn_layer_flops)


def count_macs(model: nn.Module, window: int, in_channels: int = 6) -> int:
    """MACs of one forward pass on one ``(1, in_channels, window)`` window (FLOPs / 2)."""
    from torch.utils.flop_counter import FlopCounterMode

    _register_rnn_flops()
    was_training = model.training
    threads = torch.get_num_threads()
    model.eval()
    try:
        torch.set_num_threads(1)  # batch 1: threads only add wake-up latency on a busy machine
        x = torch.zeros(1, in_channels, window)
        with torch.inference_mode(), FlopCounterMode(display=False) as counter:
            model(x)
    finally:
        torch.set_num_threads(threads)
        model.train(was_training)
    return int(counter.get_total_flops() // 2)


@cache
def _info(name: str) -> ModelInfo:
    entry = _entry(name)
    cfg = entry.default_config
    model = entry.builder(cfg)
    if isinstance(model, IONext):
        model.set_fused(False)  # count the architecture, see the module docstring
    window = int(getattr(cfg, "window", 200))
    return ModelInfo(
        name=name,
        description=entry.description,
        parameters=count_parameters(model),
        macs_per_window=count_macs(model, window, int(getattr(cfg, "in_channels", 6))),
        window=window,
        config=dataclasses.asdict(cfg),
    )


def model_info(name: str) -> ModelInfo:
    """Parameters, MACs and default config of one registered model (cached)."""
    return _info(name)


def model_names() -> list[str]:
    return sorted(_REGISTRY)


def list_models() -> list[ModelInfo]:
    """Every registered model with its parameter count and MACs per window (cached; the first
    call builds each model once, ~1 s in all)."""
    return [_info(n) for n in model_names()]


_IONEXT_BASE = IONextConfig()
#: The built-in models: (name, builder, default config, description).
_BUILTIN_MODELS: tuple[tuple[str, Callable[[Any], nn.Module], Any, str], ...] = (
    ("ionext", IONext, _IONEXT_BASE, "IONext (arXiv 2507.17089): ADE blocks = ADM + AGU, [2,2,6,2] x [96..768]"),
    (
        "ionext_no_agu",
        IONext,
        _IONEXT_BASE.replace(agu="ffn"),
        "IONext ablation: AGU replaced by a pointwise Conv1d(C, C, 1) FFN",
    ),
    (
        "ionext_no_adm",
        IONext,
        _IONEXT_BASE.replace(adm="single"),
        "IONext ablation: ADM replaced by one depthwise conv per wing (k = 3, 5), no dynamic weights",
    ),
    (
        "ionext_no_adm_no_agu",
        IONext,
        _IONEXT_BASE.replace(adm="single", agu="ffn"),
        "IONext ablation: both ADM and AGU replaced",
    ),
    (
        "resnet_tlio",
        ResNetTLIO,
        ResNetTLIOConfig(),
        "TLIO ResNet1D (k7 s2 stem, BasicBlocks [2,2,2,2] 64-512, FcBlock) on the shared head",
    ),
    (
        "ronin_resnet",
        ronin_resnet,
        RoninResNetConfig(),
        "RoNIN ResNet1D (= TLIO's backbone + FCOutputModule) on the shared head; published 4.6 M (2-D output)",
    ),
    (
        "ronin_lstm",
        RoninLSTM,
        RoninLSTMConfig(),
        "RoNIN LSTM (3 x 100, Linear 10) per frame, frame-mean adapter; RoNIN's own: 205,832 (2-D output)",
    ),
    (
        "ronin_tcn",
        RoninTCN,
        RoninTCNConfig(),
        "RoNIN TCN (6 causal blocks 32-36, k3, dilation 2^i, RF 253), frame-mean adapter; RoNIN's own: 540,488",
    ),
    (
        "imunet",
        IMUNet,
        IMUNetConfig(),
        "IMUNet (RoNIN stem, depthwise-separable residual stages 64-1024, noise layer); its own: 3,661,618",
    ),
    (
        "rnin",
        RNIN,
        RNINConfig(),
        "RNIN-VIO net (ResNet per sub-window, LSTM 256 over 10 sub-windows), step-mean adapter; its own: 5,358,342",
    ),
    (
        "eqnio",
        EqNIO,
        EqNIOConfig(),
        "EqNIO: SO(2)-equivariant canonical yaw frame + TLIO ResNet, outputs rotated back (published: not stated)",
    ),
    (
        "ctin",
        CTIN,
        CTINConfig(),
        "CTIN: CoT spatial encoder + BiLSTM/Transformer temporal decoder, widths inferred (published 0.557 M)",
    ),
    (
        "imot",
        IMoT,
        IMoTConfig(),
        "iMoT: variate tokens, PSD encoder, motion-particle decoder, widths inferred (published 14.49 M)",
    ),
    (
        "sbiptvt",
        SBIPTVT,
        SBIPTVTConfig(),
        "SBIPTVT stand-in: patch Transformer encoder, architecture inferred, no public spec (published: unknown)",
    ),
)


def _register_builtin() -> None:
    for name, builder, default_config, description in _BUILTIN_MODELS:
        register_model(name, builder, default_config, description)


_register_builtin()

__all__ = [
    "ModelInfo",
    "register_model",
    "build_model",
    "check_model_size",
    "get_config",
    "list_models",
    "model_info",
    "model_names",
    "count_parameters",
    "count_macs",
]
