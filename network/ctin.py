"""CTIN (Rao et al., AAAI 2022): contextual Transformer, spatial encoder + temporal decoder.

No code was released; the paper gives the modules but not their widths. What is the paper's and
what is inferred (the widths, heads, FFN size, the split-attention fusion) is marked below.

Input ``(B, 6, T)`` (gyro, acc; T = ``window``, 200), tokens are time steps::

    spatial embedding   Conv1d(6, d, k=3) -> BN -> per-step Linear(d, d)         (paper: 1D CNN, BN, linear)
    spatial encoder     one CoTNet-style bottleneck (paper), identity shortcut, ReLU, Dropout 0.5:
        1x1 conv-BN-ReLU -> local self-attention -> BN-ReLU -> global MHSA -> 1x1 conv-BN
        local attention: keys C1 = ReLU(BN(grouped conv k=3)), values V = BN(1x1 conv),
          weights g = softmax_t(MLP([X; C1])), C2 = T * g * V; C1 and C2 fused by a softmax
          over the two branches of an MLP of mean_t(C1 + C2) (inferred, CoTNet/SK style)
        global MHSA: 1x1 Q/K/V projections, 8 heads, no output projection (inferred)
    temporal embedding  BiLSTM(6, d/2 per direction) + trainable positional embedding  (paper)
    temporal decoder    4 post-norm Transformer decoder layers (paper), d, 8 heads, FFN 512 (inferred),
                        causal self-attention mask, cross-attention to the spatial encoding, dropout 0.05
    per-step feature    Linear(d, d) -> LayerNorm(d)  (paper's "linear network + layer norm" head)

CTIN predicts a 2-D velocity and a diagonal covariance per time step. lio's adapter: the per-step
features are averaged over the window and fed to the shared head (:mod:`network.heads`), so
``v_mean`` is the window mean of a per-step linear velocity read-out (linear, so mean of the
per-step velocities) in 3-D, and the covariance is that of the window mean. d = 64, FFN 512:
about 0.47 M parameters against the paper's 0.557 M (the missing widths are not recoverable).
"""

from __future__ import annotations

from typing import Annotated

import torch
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, Probability, lio_config
from lio.errors import LioError
from network.attention import DecoderLayer, MultiHeadAttention, causal_mask
from network.common import Replaceable, check_window
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, VelocityHead, check_head_options


@lio_config
class CTINConfig(Replaceable):
    in_channels: PositiveInt = 6
    window: Annotated[int, Field(ge=2)] = 200
    """Samples per window; fixes the size of the trainable positional embedding."""
    d_model: PositiveInt = 64
    heads: PositiveInt = 8
    decoder_layers: PositiveInt = 4
    d_ff: PositiveInt = 512
    key_groups: PositiveInt = 4
    encoder_dropout: Probability = 0.5
    decoder_dropout: Probability = 0.05
    cov: str = "diag"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        if self.d_model % 2 or self.d_model % self.heads or self.d_model % self.key_groups:
            raise LioError(
                f"d_model {self.d_model} must be even and divisible by heads and key_groups", field="d_model"
            )
        check_head_options(self.cov, self.log_var_min, self.log_var_max)


def _conv_bn(c_in: int, c_out: int, k: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(c_in, c_out, k, padding=k // 2, groups=groups, bias=False), nn.BatchNorm1d(c_out))


class LocalAttention(nn.Module):
    """CoTNet-style contextual attention over time on ``(B, d, T)`` (see module docstring)."""

    def __init__(self, d: int, groups: int) -> None:
        super().__init__()
        self.key = nn.Sequential(_conv_bn(d, d, 3, groups), nn.ReLU())
        self.value = _conv_bn(d, d)
        self.weight = nn.Sequential(_conv_bn(2 * d, d // 2), nn.ReLU(), nn.Conv1d(d // 2, d, 1))
        self.fuse = nn.Sequential(
            nn.Linear(d, d // 2, bias=False), nn.BatchNorm1d(d // 2), nn.ReLU(), nn.Linear(d // 2, 2 * d)
        )

    def forward(self, x: Tensor) -> Tensor:
        c1 = self.key(x)
        g = torch.softmax(self.weight(torch.cat([x, c1], 1)), dim=-1)
        c2 = g * self.value(x) * x.shape[-1]
        a = torch.softmax(self.fuse((c1 + c2).mean(-1)).reshape(x.shape[0], 2, -1), dim=1)
        return a[:, 0, :, None] * c1 + a[:, 1, :, None] * c2


class SpatialEncoder(nn.Module):
    """One bottleneck: 1x1 -> local attention -> global MHSA -> 1x1, identity shortcut, ReLU, dropout."""

    def __init__(self, d: int, heads: int, groups: int, dropout: float) -> None:
        super().__init__()
        self.reduce = nn.Sequential(_conv_bn(d, d), nn.ReLU())
        self.local = LocalAttention(d, groups)
        self.mid = nn.Sequential(nn.BatchNorm1d(d), nn.ReLU())
        self.mhsa = MultiHeadAttention(d, heads, out_proj=False)
        self.expand = _conv_bn(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        h = self.mid(self.local(self.reduce(x))).transpose(1, 2)
        h = self.mhsa(h, h, h).transpose(1, 2)
        return self.drop(torch.relu(x + self.expand(h)))


class CTIN(nn.Module):
    """Spatial encoder + BiLSTM/Transformer temporal decoder -> window mean -> shared head."""

    def __init__(self, config: CTINConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else CTINConfig()
        self.config = cfg
        d = cfg.d_model
        self.embed_conv = nn.Sequential(nn.Conv1d(cfg.in_channels, d, 3, padding=1), nn.BatchNorm1d(d))
        self.embed_linear = nn.Linear(d, d)
        self.encoder = SpatialEncoder(d, cfg.heads, cfg.key_groups, cfg.encoder_dropout)
        self.lstm = nn.LSTM(cfg.in_channels, d // 2, batch_first=True, bidirectional=True)
        self.pos = nn.Parameter(torch.zeros(cfg.window, d))
        nn.init.normal_(self.pos, std=0.02)
        self.decoder = nn.ModuleList(
            DecoderLayer(d, cfg.heads, cfg.d_ff, cfg.decoder_dropout) for _ in range(cfg.decoder_layers)
        )
        self.step = nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d))
        self.head = VelocityHead(d, cfg.cov, cfg.log_var_min, cfg.log_var_max)
        self.feature_dim = d

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        check_window(x, "ctin", self.config.in_channels, window=self.config.window, field=None)

    def step_features(self, x: Tensor) -> Tensor:
        """``(B, 6, T)`` -> per-step decoder features ``(B, T, d)``."""
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        memory = self.embed_linear(self.embed_conv(x).transpose(1, 2)).transpose(1, 2)
        memory = self.encoder(memory).transpose(1, 2)
        h = self.lstm(x.transpose(1, 2))[0] + self.pos
        mask = causal_mask(x.shape[2], x.device)
        for layer in self.decoder:
            h = layer(h, memory, mask)
        return self.step(h)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        return self.head(self.step_features(x).mean(1))
