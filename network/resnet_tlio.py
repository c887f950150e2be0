"""TLIO's ResNet1D backbone (CathIAS/TLIO ``src/network/model_resnet.py``) on the shared head.

Input ``(B, 6, T)`` (T = ``window``, 200 by default), output the
:class:`network.heads.VelocityHead` dict, like IONext, so both train with the same loss.

Backbone, as TLIO::

    stem    Conv1d(6, 64, k=7, s=2, p=3, no bias) -> BN -> ReLU -> MaxPool(k=3, s=2, p=1)
    groups  BasicBlock1D x [2, 2, 2, 2], planes 64-128-256-512, strides 1, 2, 2, 2
            (conv3 -> BN -> ReLU -> conv3 -> BN, + identity or 1x1-conv-BN shortcut, ReLU)
    FcBlock Conv1d(512, 128, 1, no bias) -> BN -> flatten 128 * T' (T' = 7 at T = 200)
            -> Linear 512 -> ReLU -> Dropout 0.5 -> Linear 512 -> ReLU -> Dropout 0.5

TLIO ends in TWO such FcBlocks, each with a final Linear(512, 3): one for the mean, one for
log sigma (5,424,646 parameters). Here ONE FcBlock (without its last layer) feeds the shared
head, whose two Linear(512, 3) layers play the two ``fc3`` s: 4,636,934 parameters with the
diagonal head. Initialisation as TLIO's ``_initialize``: Kaiming-normal (fan_out, ReLU)
convolutions, BN weight 1 / bias 0, Linear N(0, 0.01) weights and zero biases (the head
included, as TLIO's ``fc3``).

The flattening FC block ties the network to one window length: ``window`` must match T.
"""

from __future__ import annotations

from typing import Annotated

import torch
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, lio_config
from network.common import Replaceable, check_stages, check_window, conv_length
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, VelocityHead, check_head_options


@lio_config
class ResNetTLIOConfig(Replaceable):
    """TLIO ResNet1D hyper-parameters (defaults = TLIO) plus the shared head's options."""

    in_channels: PositiveInt = 6
    window: Annotated[int, Field(ge=8)] = 200
    """Input samples T (at least 8 for the stem); fixes the flattened FC input size (128 * T')."""
    depths: tuple[PositiveInt, ...] = (2, 2, 2, 2)
    widths: tuple[PositiveInt, ...] = (64, 128, 256, 512)
    fc_channels: PositiveInt = 128
    fc_dim: PositiveInt = 512
    dropout: Annotated[float, Field(ge=0, lt=1)] = 0.5
    cov: str = "diag"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        check_stages(self.widths, self.depths)
        check_head_options(self.cov, self.log_var_min, self.log_var_max)

    def output_length(self) -> int:
        """T' after the stem, the max-pool and the strided groups (7 for T = 200)."""
        return resnet_length(self.window, len(self.widths))


def resnet_stem(c_in: int, width: int, *, max_pool: bool = True, inplace: bool = True) -> nn.Sequential:
    """TLIO's (RoNIN's) stem: Conv1d(k=7, s=2, p=3, no bias) -> BN -> ReLU [-> MaxPool(k=3, s=2, p=1)]."""
    layers: list[nn.Module] = [
        nn.Conv1d(c_in, width, 7, stride=2, padding=3, bias=False),
        nn.BatchNorm1d(width),
        nn.ReLU(inplace=inplace),
    ]
    if max_pool:
        layers.append(nn.MaxPool1d(3, stride=2, padding=1))
    return nn.Sequential(*layers)


def stem_length(t: int, max_pool: bool = True) -> int:
    """Samples after :func:`resnet_stem` of ``t`` samples."""
    t = conv_length(t, 7, 2, 3)
    return conv_length(t, 3, 2, 1) if max_pool else t


def resnet_length(t: int, n_groups: int, max_pool: bool = True) -> int:
    """Samples after the stem and ``n_groups`` :func:`residual_groups` (all strided 2 but the first)."""
    t = stem_length(t, max_pool)
    for _ in range(1, n_groups):
        t = conv_length(t, 3, 2, 1)
    return t


def _conv3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv1d:
    return nn.Conv1d(c_in, c_out, 3, stride=stride, padding=1, bias=False)


class BasicBlock1D(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3(c_in, c_out, stride)
        self.bn1 = nn.BatchNorm1d(c_out)
        self.conv2 = _conv3(c_out, c_out)
        self.bn2 = nn.BatchNorm1d(c_out)
        self.relu = nn.ReLU(inplace=True)
        if stride != 1 or c_in != c_out:
            self.downsample: nn.Module = nn.Sequential(
                nn.Conv1d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm1d(c_out)
            )
        else:
            self.downsample = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + self.downsample(x))


class FcBlock(nn.Module):
    """TLIO's FcBlock without its last Linear: (B, C, T') -> (B, fc_dim)."""

    def __init__(self, c_in: int, t_in: int, prep_channels: int, fc_dim: int, dropout: float) -> None:
        super().__init__()
        self.prep1 = nn.Conv1d(c_in, prep_channels, 1, bias=False)
        self.bn1 = nn.BatchNorm1d(prep_channels)
        self.fc1 = nn.Linear(prep_channels * t_in, fc_dim)
        self.fc2 = nn.Linear(fc_dim, fc_dim)
        self.relu = nn.ReLU(inplace=True)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        x = self.bn1(self.prep1(x))
        x = self.dropout(self.relu(self.fc1(x.flatten(1))))
        return self.dropout(self.relu(self.fc2(x)))


def residual_groups(widths: tuple[int, ...], depths: tuple[int, ...]) -> nn.Sequential:
    """TLIO's residual groups from ``widths[0]`` input channels: group ``i`` is ``depths[i]``
    :class:`BasicBlock1D` of ``widths[i]`` channels, its first block strided 2 (but in group 0)."""
    groups: list[nn.Module] = []
    c_in = widths[0]
    for i, (c, d) in enumerate(zip(widths, depths, strict=True)):
        blocks = [BasicBlock1D(c_in, c, 1 if i == 0 else 2)] + [BasicBlock1D(c, c) for _ in range(d - 1)]
        groups.append(nn.Sequential(*blocks))
        c_in = c
    return nn.Sequential(*groups)


@torch.no_grad()
def init_resnet_module(m: nn.Module) -> None:
    """TLIO's initialisation of one module: Kaiming (fan-out) convolutions, unit BatchNorm, N(0, 0.01)
    linear weights with zero bias; other modules are left as they are."""
    if isinstance(m, nn.Conv1d):
        nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
    elif isinstance(m, nn.BatchNorm1d):
        nn.init.constant_(m.weight, 1.0)
        nn.init.constant_(m.bias, 0.0)
    elif isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, 0.0, 0.01)
        nn.init.constant_(m.bias, 0.0)


class ResNetTLIO(nn.Module):
    """TLIO ResNet1D + one FcBlock + the shared velocity head."""

    def __init__(self, config: ResNetTLIOConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else ResNetTLIOConfig()
        self.config = cfg
        w = cfg.widths
        self.input_block = resnet_stem(cfg.in_channels, w[0])
        self.residual_groups = residual_groups(w, cfg.depths)
        self.fc = FcBlock(w[-1], cfg.output_length(), cfg.fc_channels, cfg.fc_dim, cfg.dropout)
        self.head = VelocityHead(cfg.fc_dim, cfg.cov, cfg.log_var_min, cfg.log_var_max)
        self.feature_dim = cfg.fc_dim
        self._initialize()

    @torch.no_grad()
    def _initialize(self) -> None:
        for m in self.modules():
            init_resnet_module(m)

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        cfg, note = self.config, " (its FC block fixes the window length)"
        check_window(x, "resnet_tlio", cfg.in_channels, window=cfg.window, note=note)

    def features(self, x: Tensor) -> Tensor:
        return self.fc(self.residual_groups(self.input_block(x)))

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        return self.head(self.features(x))
