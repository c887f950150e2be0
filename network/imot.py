"""iMoT (Nguyen et al., AAAI 2025): Inertial Motion Transformer with variate tokens and motion particles.

No code was released; the paper gives the modules (below, "paper") but few widths ("inferred").
Input ``(B, 6, T)`` (gyro, acc), reordered to the paper's ``[acc, gyro]``; each channel's whole
length-T series is one token of width T (variate tokens, iTransformer style).

Encoder, ``encoder_layers`` (paper: 2) of::

    PSD   progressive series decoupling (paper): trend = MA_3(MA_9(x)) (centred, replicate padding,
          inferred), seasonal = x - trend, re-applied to the raw slots in each layer ->
          18 tokens [acc raw, trend, seasonal (3 each), gyro raw, trend, seasonal]
    APE   adaptive positional encoding (paper): E~ = MLP(tokens) * E, E a sinusoidal code over
          the 3 axes tiled over raw/trend/seasonal; one MLP for acc, one for gyro
    MHSA  q = k = tokens + E~, v = tokens (paper); 8 heads (inferred)
    ASC   on every residual (paper): acc and gyro slots concatenated in time (9 tokens of 2T),
          Conv1d(2T, 2T, 3) across tokens, a sigmoid channel gate of the token mean,
          back to 18 tokens and a per-token Linear(T, T) + GELU
    x = LN(x + MHSA + ASC_1(x)); x = LN(x + FFN(x) + ASC_2(x))   (post-norm, FFN 4T, inferred)

Decoder, ``decoder_layers`` (paper: 2): P (paper: 128) learnable motion particles ``v_p`` (velocities)
with content features C (zeros at start, paper); per layer: self-attention of the particles with a
positional code MLP(PE(v_p)) of their velocities, conditional cross-attention to the acc tokens and
to the gyro tokens (query [C; MLP_s(C) * pos], key [tokens; E~], value tokens; paper), an MLP fusion
and an FFN, then a shared MLP refines ``v_p += MLP_delta(C)`` (paper). The dynamic scoring mechanism
(paper) scores each axis over the particles, ``S = softmax_P(MLP(v^T))``, and ``v_m = sum_p S_p v_p``.

lio adapter: particles are 3-D (the paper's are 2-D); the shared head reads the score-weighted
particle content ``sum_p S_p C_p`` for the covariance and adds a learned correction to ``v_m``
(its mean layer starts at zero, so an untrained model outputs ``v_m``). The paper's model has
14.49 M parameters; these inferred widths give about 7.2 M.
"""

from __future__ import annotations

import math
from typing import Annotated

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, Probability, lio_config
from lio.errors import LioError
from network.attention import FeedForward, MultiHeadAttention
from network.common import Replaceable, check_window
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, OUT_DIM, VelocityHead, check_head_options


@lio_config
class IMoTConfig(Replaceable):
    in_channels: PositiveInt = 6
    window: Annotated[int, Field(ge=12)] = 200
    """Samples per window = the token width."""
    heads: PositiveInt = 8
    encoder_layers: PositiveInt = 2
    decoder_layers: PositiveInt = 2
    particles: PositiveInt = 128
    ffn_ratio: PositiveInt = 4
    trend_kernels: tuple[PositiveInt, PositiveInt] = (9, 3)
    dropout: Probability = 0.1
    cov: str = "diag"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        if self.in_channels != 6:
            raise LioError("iMoT needs the 6 channels gyro xyz, acc xyz", field="in_channels")
        if self.window % self.heads:
            raise LioError(f"window {self.window} must be divisible by heads {self.heads}", field="heads")
        if any(k % 2 == 0 for k in self.trend_kernels):
            raise LioError(f"trend kernels must be odd, got {self.trend_kernels}", field="trend_kernels")
        check_head_options(self.cov, self.log_var_min, self.log_var_max)


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


def moving_average(x: Tensor, k: int) -> Tensor:
    """Centred moving average of width ``k`` (odd) along the last dim, replicate padding: same length."""
    b, n, t = x.shape
    padded = F.pad(x.reshape(b * n, 1, t), (k // 2, k // 2), mode="replicate")
    return F.avg_pool1d(padded, k, stride=1).reshape(b, n, t)


def decouple(raw: Tensor, kernels: tuple[int, int]) -> Tensor:
    """PSD: ``(B, 6, T)`` raw [acc, gyro] -> ``(B, 18, T)`` [acc raw/trend/seasonal, gyro raw/trend/seasonal]."""
    trend = moving_average(moving_average(raw, kernels[0]), kernels[1])
    seasonal = raw - trend
    return torch.cat([raw[:, :3], trend[:, :3], seasonal[:, :3], raw[:, 3:], trend[:, 3:], seasonal[:, 3:]], 1)


def sinusoid(positions: Tensor, dim: int) -> Tensor:
    """Transformer sinusoidal code: ``(...)`` positions -> ``(..., dim)``, sin on even, cos on odd features."""
    i = torch.arange(dim, device=positions.device, dtype=positions.dtype)
    angle = positions[..., None] / torch.pow(10000.0, 2 * torch.div(i, 2, rounding_mode="floor") / dim)
    return torch.where(i % 2 == 0, torch.sin(angle), torch.cos(angle))


class ASC(nn.Module):
    """Cross-channel conv between acc and gyro slots with a channel gate, ``(B, 18, T) -> (B, 18, T)``."""

    def __init__(self, t: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(2 * t, 2 * t, 3, padding=1)
        self.gate = nn.Conv1d(2 * t, 2 * t, 1)
        self.proj = nn.Linear(t, t)

    def forward(self, x: Tensor) -> Tensor:
        t = x.shape[-1]
        y = torch.cat([x[:, :9], x[:, 9:]], -1).transpose(1, 2)  # (B, 2T, 9)
        y = self.conv(y) * torch.sigmoid(self.gate(y.mean(-1, keepdim=True)))
        y = y.transpose(1, 2)
        return F.gelu(self.proj(torch.cat([y[..., :t], y[..., t:]], 1)))


class EncoderLayer(nn.Module):
    def __init__(self, cfg: IMoTConfig) -> None:
        super().__init__()
        t = cfg.window
        self.ape_acc, self.ape_gyro = _mlp(t, t, t), _mlp(t, t, t)
        self.attn = MultiHeadAttention(t, cfg.heads, dropout=cfg.dropout)
        self.asc1, self.asc2 = ASC(t), ASC(t)
        self.ffn = FeedForward(t, cfg.ffn_ratio * t, cfg.dropout)
        self.norm1, self.norm2 = nn.LayerNorm(t), nn.LayerNorm(t)
        self.drop = nn.Dropout(cfg.dropout)
        self.kernels = cfg.trend_kernels

    def forward(self, raw: Tensor, code: Tensor) -> tuple[Tensor, Tensor]:
        """Raw [acc, gyro] ``(B, 6, T)`` and the axis code ``(9, T)`` -> tokens and APE, ``(B, 18, T)`` each."""
        x = decouple(raw, self.kernels)
        ape = torch.cat([self.ape_acc(x[:, :9]) * code, self.ape_gyro(x[:, 9:]) * code], 1)
        qk = x + ape
        x = self.norm1(x + self.drop(self.attn(qk, qk, x)) + self.asc1(x))
        x = self.norm2(x + self.drop(self.ffn(x)) + self.asc2(x))
        return x, ape


class DecoderLayer(nn.Module):
    def __init__(self, cfg: IMoTConfig) -> None:
        super().__init__()
        t, h = cfg.window, cfg.heads
        self.self_attn = MultiHeadAttention(t, h, dropout=cfg.dropout)
        self.scale = _mlp(t, t, t)
        self.cross_acc, self.cross_gyro = (
            MultiHeadAttention(2 * t, h, d_k=2 * t, d_v=t, d_qk=2 * t, d_val=t, dropout=cfg.dropout) for _ in range(2)
        )
        self.fuse = _mlp(2 * t, t, t)
        self.ffn = FeedForward(t, cfg.ffn_ratio * t, cfg.dropout, act=nn.ReLU)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(t), nn.LayerNorm(t), nn.LayerNorm(t)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, c: Tensor, pos: Tensor, tokens: Tensor, ape: Tensor) -> Tensor:
        qk = c + pos
        c_sa = self.norm1(c + self.drop(self.self_attn(qk, qk, c)))
        query = torch.cat([c_sa, self.scale(c) * pos], -1)
        acc = self.cross_acc(query, torch.cat([tokens[:, :9], ape[:, :9]], -1), tokens[:, :9])
        gyro = self.cross_gyro(query, torch.cat([tokens[:, 9:], ape[:, 9:]], -1), tokens[:, 9:])
        c = self.norm2(c_sa + self.drop(self.fuse(torch.cat([acc, gyro], -1))))
        return self.norm3(c + self.drop(self.ffn(c)))


class IMoT(nn.Module):
    """Variate-token encoder + motion-particle decoder + dynamic scoring -> shared head (module docstring)."""

    def __init__(self, config: IMoTConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else IMoTConfig()
        self.config = cfg
        t, p = cfg.window, cfg.particles
        self.encoder = nn.ModuleList(EncoderLayer(cfg) for _ in range(cfg.encoder_layers))
        self.decoder = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.decoder_layers))
        self.particles = nn.Parameter(torch.empty(p, OUT_DIM).uniform_(-1.0, 1.0))
        self.pe_dim = 2 * (t // (2 * OUT_DIM))
        self.particle_pos = _mlp(OUT_DIM * self.pe_dim, t, t)  # shared by the layers (paper)
        self.refine = _mlp(t, t, OUT_DIM)  # shared by the layers (paper)
        self.score = _mlp(p, p, p)
        self.register_buffer("axis_code", sinusoid(torch.arange(3.0), t).repeat(3, 1), persistent=False)
        self.head = VelocityHead(t, cfg.cov, cfg.log_var_min, cfg.log_var_max)
        nn.init.zeros_(self.head.mean.weight)
        nn.init.zeros_(self.head.mean.bias)
        self.feature_dim = t
        self.window, self.n_particles = t, p

    def _particle_code(self, v: Tensor) -> Tensor:
        """``(B, P, 3)`` velocities -> ``(B, P, T)``: MLP of a per-axis sinusoidal code of ``2 pi v``."""
        return self.particle_pos(sinusoid(2 * math.pi * v, self.pe_dim).flatten(-2))

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        check_window(x, "imot", 6, window=self.window, note=" (token width)", field=None)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        raw = torch.cat([x[:, 3:], x[:, :3]], 1)  # [acc, gyro]
        tokens, ape = raw, raw
        for layer in self.encoder:
            tokens, ape = layer(raw, self.axis_code)
            raw = torch.cat([tokens[:, 0:3], tokens[:, 9:12]], 1)  # progressive: decouple the raw slots again
        v = self.particles.expand(x.shape[0], -1, -1)
        c = x.new_zeros(x.shape[0], self.n_particles, self.window)
        for layer in self.decoder:
            c = layer(c, self._particle_code(v), tokens, ape)
            v = v + self.refine(c)
        s = torch.softmax(self.score(v.transpose(1, 2)), dim=-1)  # (B, 3, P)
        v_m = (s * v.transpose(1, 2)).sum(-1)
        out = self.head((s.mean(1, keepdim=True) @ c)[:, 0])
        out["v_mean"] = out["v_mean"] + v_m
        return out
