"""A network on body-frame windows whose output is in the network frame (AirIO's input for drones).

The windows of ``input_frame: body`` (``lio.data.windows.body_windows``) hold 15 channels: the raw
samples ``x_b`` [gyro xyz, acc xyz] and the attitude ``R_nb(t)`` row-major. Any registered backbone reads
them (``in_channels = 15``) and predicts the mean velocity ``u`` and its covariance ``Sigma_u`` in the body
axes of the window's middle sample; :class:`BodyFrameNet` rotates both with that sample's ``R = R_nb``,
read from the input, not learned::

    v_n = R u,    Sigma_n = R Sigma_u R^T,    L = chol(Sigma_n) (closed form, 3 x 3)

so that losses, calibration and the filters see the same network-frame output (``v_mean``, ``log_var``,
``chol``) as from a 6-channel network.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from lio.data.windows import INPUT_CHANNELS, INPUT_FRAMES
from lio.errors import LioError
from network.heads import covariance
from network.registry import build_model

#: Floor of a Cholesky pivot's square [(m/s)^2]: far below the head's smallest variance (1e-6).
PIVOT_FLOOR = 1e-12


def cholesky_3x3(S: Tensor) -> Tensor:
    """Lower-triangular ``L`` (B, 3, 3) with ``L L^T = S`` for symmetric positive definite ``S`` (B, 3, 3),
    by the closed-form recurrences (exportable; pivots floored at :data:`PIVOT_FLOOR`)."""
    l00 = torch.sqrt(torch.clamp(S[:, 0, 0], min=PIVOT_FLOOR))
    l10 = S[:, 1, 0] / l00
    l20 = S[:, 2, 0] / l00
    l11 = torch.sqrt(torch.clamp(S[:, 1, 1] - l10 * l10, min=PIVOT_FLOOR))
    l21 = (S[:, 2, 1] - l20 * l10) / l11
    l22 = torch.sqrt(torch.clamp(S[:, 2, 2] - l20 * l20 - l21 * l21, min=PIVOT_FLOOR))
    zero = torch.zeros_like(l00)
    return torch.stack([l00, zero, zero, l10, l11, zero, l20, l21, l22], dim=-1).reshape(-1, 3, 3)


class BodyFrameNet(nn.Module):
    """``backbone`` on (B, 15, W) body-frame windows, its output rotated into the network frame (module doc)."""

    def __init__(self, backbone: nn.Module) -> None:
        super().__init__()
        self.backbone = backbone
        self.config = getattr(backbone, "config", None)
        self.stance = getattr(backbone, "stance", None)  # a stance head reads the same windows

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        out = self.backbone(x)
        R = x[:, 6:15, x.shape[-1] // 2].reshape(-1, 3, 3)
        v = (R @ out["v_mean"].unsqueeze(-1)).squeeze(-1)
        S = R @ covariance(out) @ R.transpose(-1, -2)
        S = 0.5 * (S + S.transpose(-1, -2))
        rotated = {"v_mean": v, "log_var": torch.log(torch.diagonal(S, dim1=-2, dim2=-1)), "chol": cholesky_3x3(S)}
        return {**{k: t for k, t in out.items() if k not in ("v_mean", "log_var", "chol")}, **rotated}


def build_velocity_model(name: str, options: dict[str, Any], input_frame: str = "network") -> nn.Module:
    """The registered model ``name`` with ``options`` for windows of ``input_frame``: as registered for
    ``"network"``, a :class:`BodyFrameNet` around it (``in_channels = 15``) for ``"body"``."""
    if input_frame not in INPUT_FRAMES:
        raise LioError(f"must be one of {INPUT_FRAMES}, got {input_frame!r}", field="data.input_frame")
    if input_frame == "network":
        return build_model(name, **options)
    return BodyFrameNet(build_model(name, **{**options, "in_channels": INPUT_CHANNELS["body"]}))
