"""SBIPTVT: a Transformer-encoder velocity regressor. ITS ARCHITECTURE IS INFERRED, NOT PUBLISHED.

The IONext paper lists SBIPTVT among its baselines; no paper text, code or specification of it was
found. This module is lio's stand-in for "a Transformer encoder regressing the window's velocity from
IMU samples", which is all that is known. Every choice below is ours:

    patch embedding   Conv1d(6, d, k=p, s=p): non-overlapping patches of p = 10 samples -> T/p tokens
    [CLS] token + learned positional embedding
    encoder           ``layers`` pre-norm Transformer encoder layers (d = 128, 8 heads, FFN 4d, GELU,
                      dropout 0.1)
    read-out          LayerNorm of the [CLS] token -> shared head (:mod:`network.heads`)

Results of this model must not be reported as SBIPTVT's published numbers.
"""

from __future__ import annotations

from typing import Annotated

import torch
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, Probability, lio_config
from lio.errors import LioError
from network.attention import EncoderLayer
from network.common import Replaceable, check_window
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, VelocityHead, check_head_options


@lio_config
class SBIPTVTConfig(Replaceable):
    in_channels: PositiveInt = 6
    window: Annotated[int, Field(ge=1)] = 200
    patch: PositiveInt = 10
    d_model: PositiveInt = 128
    heads: PositiveInt = 8
    layers: PositiveInt = 4
    ffn_ratio: PositiveInt = 4
    dropout: Probability = 0.1
    cov: str = "diag"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        if self.window % self.patch:
            raise LioError(f"window {self.window} must be a multiple of patch {self.patch}", field="patch")
        if self.d_model % self.heads:
            raise LioError(f"d_model {self.d_model} must be divisible by heads {self.heads}", field="heads")
        check_head_options(self.cov, self.log_var_min, self.log_var_max)


class SBIPTVT(nn.Module):
    """Patch embedding -> [CLS] + Transformer encoder -> shared head (inferred; module docstring)."""

    def __init__(self, config: SBIPTVTConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else SBIPTVTConfig()
        self.config = cfg
        d = cfg.d_model
        self.embed = nn.Conv1d(cfg.in_channels, d, cfg.patch, stride=cfg.patch)
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.pos = nn.Parameter(torch.zeros(1, cfg.window // cfg.patch + 1, d))
        nn.init.normal_(self.pos, std=0.02)
        self.layers = nn.ModuleList(
            EncoderLayer(d, cfg.heads, cfg.ffn_ratio * d, cfg.dropout) for _ in range(cfg.layers)
        )
        self.norm = nn.LayerNorm(d)
        self.head = VelocityHead(d, cfg.cov, cfg.log_var_min, cfg.log_var_max)
        self.feature_dim = d

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        check_window(x, "sbiptvt", self.config.in_channels, window=self.config.window, field=None)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        h = self.embed(x).transpose(1, 2)
        h = torch.cat([self.cls.expand(x.shape[0], -1, -1), h], 1) + self.pos
        for layer in self.layers:
            h = layer(h)
        return self.head(self.norm(h[:, 0]))
