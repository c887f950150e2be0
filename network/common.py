"""Pieces the architecture modules share: the configs' ``replace`` and stage check, convolution
output lengths, the input-window check."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from torch import Tensor

from lio.errors import LioError

_Config = TypeVar("_Config")


class Replaceable:
    """Base of the model config dataclasses: ``cfg.replace(**changes)`` is ``dataclasses.replace``
    (a new validated config)."""

    def replace(self: _Config, **changes: Any) -> _Config:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]  # subclasses are dataclasses


def check_stages(widths: tuple[int, ...], per_stage: tuple[int, ...], name: str = "depths") -> None:
    """Raise :class:`LioError` unless ``widths`` and the per-stage tuple ``name`` have the same non-zero length."""
    if len(widths) == 0 or len(widths) != len(per_stage):
        raise LioError(f"widths {widths} and {name} {per_stage} need the same non-zero length", field="widths")


def conv_length(t: int, kernel: int, stride: int = 1, padding: int = 0) -> int:
    """Output length of a convolution or pooling over ``t`` samples: ``(t + 2 padding - kernel) // stride + 1``."""
    return (t + 2 * padding - kernel) // stride + 1


def check_window(
    x: Tensor,
    model: str,
    channels: int,
    *,
    window: int | None = None,
    min_length: int = 1,
    note: str = "",
    field: str | None = "input",
) -> None:
    """Raise :class:`LioError` unless ``x`` is ``(B, channels, T)`` with ``T == window`` (when given),
    else ``T >= min_length``; the message names ``model`` and the expected shape, then ``note``."""
    if x.dim() == 3 and x.shape[1] == channels:
        t = x.shape[2]
        if (t == window) if window is not None else (t >= min_length):
            return
    length = str(window) if window is not None else "T" if min_length <= 1 else f"T >= {min_length}"
    raise LioError(f"{model} expects (B, {channels}, {length}) windows{note}, got {tuple(x.shape)}", field=field)
