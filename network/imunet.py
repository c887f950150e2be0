"""IMUNet (Zeinali et al., 2024; ``BehnamZeinali/IMUNet`` ``RONIN_torch/IMUNet.py``) on the shared head.

A depthwise-separable residual network on RoNIN's stem, for a ``(B, 6, 200)`` window::

    stem    Conv1d(6, 64, k=7, s=2, p=3, no bias) -> BN -> ReLU -> MaxPool(k=3, s=2, p=1)   T: 200 -> 50
    stages  widths 64, 64, 128, 256, 512, 1024, strides 1, 1, 2, 2, 2, 2; each stage =
            DSConv(c_in -> c, stride) then DSConv(c -> c), with
            DSConv = DW Conv1d(k=3, stride, no bias) -> BN -> ELU -> PW Conv1d(1x1, no bias) -> BN -> ELU
                     + shortcut -> ELU
            shortcut: identity, except the first block of stages 2..6 (1x1 conv (stride) + BN, also
            where the width does not change, as IMUNet's ``conv_3_1``)                    T: 50 -> 4
    output  Conv1d(1024, 400, k=2) + BN -> flatten (400 * 3 = 1200)
            -> "noise" layer  z = y - W * x_raw + b  (W, b in R^1200, x_raw = the flattened 6 x 200 input)
            -> ELU -> (IMUNet: Linear(1200, 2), the 2-D velocity)

The noise layer pairs the 1200 features with the 1200 raw input values one to one, so the
window is fixed: ``head_channels * T'`` must equal ``in_channels * window`` (400 * 3 = 6 * 200).
The ELU output is the feature; the shared head's two ``Linear(1200, 3)`` replace ``Linear(1200, 2)``
(+1,202 parameters). Initialisation: PyTorch defaults, as IMUNet (``W`` ~ N(0, 1), ``b`` = 0).
"""

from __future__ import annotations

from typing import Annotated

import torch
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, lio_config
from lio.errors import LioError
from network.common import Replaceable, check_stages, check_window, conv_length
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, VelocityHead, check_head_options, parameters_outside_head
from network.resnet_tlio import resnet_stem, stem_length

IMUNET_OUTPUTS = 2
"""IMUNet's output: horizontal velocity (vx, vy)."""


@lio_config
class IMUNetConfig(Replaceable):
    """IMUNet hyper-parameters (defaults = IMUNet) plus the shared head's options."""

    in_channels: PositiveInt = 6
    window: Annotated[int, Field(ge=8)] = 200
    """Input samples T; the noise layer ties it to the head: ``head_channels * T' == in_channels * T``."""
    stem_width: PositiveInt = 64
    widths: tuple[PositiveInt, ...] = (64, 64, 128, 256, 512, 1024)
    strides: tuple[PositiveInt, ...] = (1, 1, 2, 2, 2, 2)
    head_channels: PositiveInt = 400
    head_kernel: PositiveInt = 2
    cov: str = "diag"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        check_stages(self.widths, self.strides, "strides")
        if self.widths[0] != self.stem_width or self.strides[0] != 1:
            raise LioError(
                f"the first stage keeps the stem's width and length (identity shortcuts): need widths[0] == "
                f"stem_width {self.stem_width} and strides[0] == 1, got {self.widths[0]}, {self.strides[0]}",
                field="widths",
            )
        t_out = self.output_length()
        if t_out < 1 or self.head_channels * t_out != self.in_channels * self.window:
            raise LioError(
                f"IMUNet's noise layer needs head_channels * T' == in_channels * window, got "
                f"{self.head_channels} * {t_out} != {self.in_channels} * {self.window}",
                field="window",
            )
        check_head_options(self.cov, self.log_var_min, self.log_var_max)

    def output_length(self) -> int:
        """T' after the stem, the stages and the k = 2 output convolution (3 for T = 200)."""
        t = stem_length(self.window)
        for s in self.strides:
            t = conv_length(t, 3, s, 1)
        return conv_length(t, self.head_kernel)


class DSConv1d(nn.Module):
    """Depthwise-separable residual block: DW-BN-ELU-PW-BN-ELU + shortcut, ELU."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, project: bool = False) -> None:
        super().__init__()
        if not project and (stride != 1 or c_in != c_out):
            raise LioError("an identity shortcut needs stride 1 and equal widths", field="widths")
        self.body = nn.Sequential(
            nn.Conv1d(c_in, c_in, 3, stride=stride, padding=1, groups=c_in, bias=False),
            nn.BatchNorm1d(c_in),
            nn.ELU(),
            nn.Conv1d(c_in, c_out, 1, bias=False),
            nn.BatchNorm1d(c_out),
            nn.ELU(),
        )
        self.shortcut: nn.Module = (
            nn.Sequential(nn.Conv1d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm1d(c_out))
            if project
            else nn.Identity()
        )
        self.act = nn.ELU()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.body(x) + self.shortcut(x))


class IMUNet(nn.Module):
    """IMUNet backbone + noise layer + the shared velocity head."""

    def __init__(self, config: IMUNetConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else IMUNetConfig()
        self.config = cfg
        self.input_block = resnet_stem(cfg.in_channels, cfg.stem_width, inplace=False)
        blocks: list[nn.Module] = []
        c_in = cfg.stem_width
        for i, (c, s) in enumerate(zip(cfg.widths, cfg.strides, strict=True)):
            blocks += [DSConv1d(c_in, c, s, project=i > 0), DSConv1d(c, c)]
            c_in = c
        self.stages = nn.Sequential(*blocks)
        self.output_block = nn.Sequential(
            nn.Conv1d(c_in, cfg.head_channels, cfg.head_kernel), nn.BatchNorm1d(cfg.head_channels)
        )
        n_feat = cfg.head_channels * cfg.output_length()
        self.noise_weight = nn.Parameter(torch.randn(1, n_feat))
        self.noise_bias = nn.Parameter(torch.zeros(1, n_feat))
        self.act = nn.ELU()
        self.head = VelocityHead(n_feat, cfg.cov, cfg.log_var_min, cfg.log_var_max)
        self.feature_dim = n_feat

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        cfg, note = self.config, " (its noise layer fixes the window length)"
        check_window(x, "imunet", cfg.in_channels, window=cfg.window, note=note)

    def features(self, x: Tensor) -> Tensor:
        y = self.output_block(self.stages(self.input_block(x))).flatten(1)
        return self.act(y - self.noise_weight * x.flatten(1) + self.noise_bias)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        return self.head(self.features(x))


def published_parameters(model: IMUNet) -> int:
    """Parameters with IMUNet's single ``Linear(1200, 2)`` output instead of the shared head."""
    return parameters_outside_head(model) + model.feature_dim * IMUNET_OUTPUTS + IMUNET_OUTPUTS
