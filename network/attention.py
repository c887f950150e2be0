"""Multi-head attention written with explicit matrix products, for the Transformer baselines.

``softmax(Q K^T / sqrt(d_head) + mask) V`` per head, tokens ``(B, N, d)``. Written with ``@``
(``bmm``) instead of ``F.scaled_dot_product_attention`` or ``nn.MultiheadAttention``, whose CPU
kernels the registry's MAC counter (``torch.utils.flop_counter``) does not see: here the two
attention products ``Q K^T`` and ``A V`` are counted like any matrix product.

Query, key and value inputs may have different widths (``d_q``, ``d_k``, ``d_v``), and the
query/key width per head may differ from the value width per head (Conditional-DETR-style cross
attention, as in iMoT's decoder).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lio.errors import LioError


class MultiHeadAttention(nn.Module):
    """``heads`` scaled dot-product heads; ``d_qk`` / ``d_val`` are the total projected widths."""

    def __init__(
        self,
        d_q: int,
        heads: int,
        *,
        d_k: int | None = None,
        d_v: int | None = None,
        d_qk: int | None = None,
        d_val: int | None = None,
        out_proj: bool = True,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        d_k, d_v = d_k or d_q, d_v or d_q
        d_qk, d_val = d_qk or d_q, d_val or d_v
        if d_qk % heads or d_val % heads:
            raise LioError(f"attention widths {d_qk}, {d_val} are not divisible by {heads} heads", field="heads")
        self.heads = heads
        self.q = nn.Linear(d_q, d_qk)
        self.k = nn.Linear(d_k, d_qk)
        self.v = nn.Linear(d_v, d_val)
        self.out: nn.Module = nn.Linear(d_val, d_val) if out_proj else nn.Identity()
        self.drop = nn.Dropout(dropout)
        self.scale = 1.0 / math.sqrt(d_qk // heads)

    def _split(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        return x.reshape(b, n, self.heads, d // self.heads).transpose(1, 2)  # (B, h, N, d_h)

    def forward(self, query: Tensor, key: Tensor, value: Tensor, mask: Tensor | None = None) -> Tensor:
        """``(B, Nq, d_q), (B, Nk, d_k), (B, Nk, d_v)`` -> ``(B, Nq, d_val)``; ``mask`` is added to the
        logits (``-inf`` hides a key)."""
        q, k, v = self._split(self.q(query)), self._split(self.k(key)), self._split(self.v(value))
        logits = (q * self.scale) @ k.transpose(-1, -2)
        if mask is not None:
            logits = logits + mask
        out = self.drop(torch.softmax(logits, dim=-1)) @ v
        b, h, n, d = out.shape
        return self.out(out.transpose(1, 2).reshape(b, n, h * d))


def causal_mask(n: int, device: torch.device | None = None) -> Tensor:
    """``(n, n)`` additive mask: 0 on and below the diagonal, ``-inf`` above (token i sees j <= i)."""
    return torch.triu(torch.full((n, n), float("-inf"), device=device), diagonal=1)


class FeedForward(nn.Sequential):
    """``Linear(d, d_ff) -> act -> Dropout -> Linear(d_ff, d)``."""

    def __init__(self, d: int, d_ff: int, dropout: float = 0.0, act: type[nn.Module] = nn.GELU) -> None:
        super().__init__(nn.Linear(d, d_ff), act(), nn.Dropout(dropout), nn.Linear(d_ff, d))


class EncoderLayer(nn.Module):
    """Transformer encoder layer, ``x + MHSA(LN x)`` then ``x + FFN(LN x)`` (pre-norm) or
    ``LN(x + MHSA x)`` then ``LN(x + FFN x)`` (post-norm)."""

    def __init__(self, d: int, heads: int, d_ff: int, dropout: float = 0.0, pre_norm: bool = True) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(d, heads, dropout=dropout)
        self.ffn = FeedForward(d, d_ff, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)
        self.pre_norm = pre_norm

    def forward(self, x: Tensor) -> Tensor:
        if self.pre_norm:
            h = self.norm1(x)
            x = x + self.drop(self.attn(h, h, h))
            return x + self.drop(self.ffn(self.norm2(x)))
        x = self.norm1(x + self.drop(self.attn(x, x, x)))
        return self.norm2(x + self.drop(self.ffn(x)))


class DecoderLayer(nn.Module):
    """Vanilla (post-norm) Transformer decoder layer: masked self-attention, cross-attention to
    ``memory``, FFN, each ``LN(x + Dropout(sublayer))``."""

    def __init__(self, d: int, heads: int, d_ff: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.self_attn = MultiHeadAttention(d, heads, dropout=dropout)
        self.cross_attn = MultiHeadAttention(d, heads, dropout=dropout)
        self.ffn = FeedForward(d, d_ff, dropout, act=nn.ReLU)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, memory: Tensor, mask: Tensor | None = None) -> Tensor:
        x = self.norm1(x + self.drop(self.self_attn(x, x, x, mask)))
        x = self.norm2(x + self.drop(self.cross_attn(x, memory, memory)))
        return self.norm3(x + self.drop(self.ffn(x)))
