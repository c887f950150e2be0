"""RoNIN TCN (``Sachini/ronin`` ``model_temporal.py`` ``TCNSeqNetwork`` + ``tcn.py``) on the shared head.

A causal temporal convolution network over the samples of a ``(B, 6, T)`` window::

    TemporalBlock x 6, channels 32-64-128-256-72-36, k = 3, dilation 2^i (i = 0..5):
        [weight-normed causal Conv1d(k, dilation d, left padding (k-1) d) -> PReLU -> Dropout 0.2] x 2
        + residual (identity, or Conv1d 1x1 when the width changes) -> PReLU
    Dropout 0.2 -> (RoNIN: Conv1d(36, 2, 1), a per-frame 2-D velocity)

Receptive field ``1 + 2 (k-1)(2^6 - 1) = 253`` samples. The ``(B, 36, T)`` output of the
dropout is the per-frame feature; :class:`network.sequence_adapter.SequenceVelocityHead` replaces
RoNIN's 1x1 output convolution (a per-frame linear layer): the window-mean velocity (the mean of
the per-frame velocities, exactly) and a covariance from the frame-averaged features. The mean
runs over all T frames; with T < 253 every frame sees the zero padding before the window start,
as in RoNIN's training windows. Initialisation as RoNIN's: weight-normed convolutions from
PyTorch's default (see :class:`CausalConv1d`), 1x1 residual convolutions N(0, 0.01), the velocity
layer N(0, 0.01) with N(0, 0.001) bias. Activations: PReLU (RoNIN's "TCN with PReLU
activations"). Any window length works; ``window`` only sets the length the registry counts MACs at.
"""

from __future__ import annotations

from typing import Annotated

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, lio_config
from lio.errors import LioError
from network.common import Replaceable, check_window
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, check_head_options
from network.sequence_adapter import SequenceVelocityHead


@lio_config
class RoninTCNConfig(Replaceable):
    """RoNIN TCN hyper-parameters (defaults = RoNIN's ``temporal_model_defaults``) plus the head's options."""

    in_channels: PositiveInt = 6
    window: PositiveInt = 200
    """Window length the registry counts MACs at; the model accepts any T."""
    channels: tuple[PositiveInt, ...] = (32, 64, 128, 256, 72, 36)
    kernel_size: Annotated[int, Field(ge=2)] = 3
    dropout: Annotated[float, Field(ge=0, lt=1)] = 0.2
    cov: str = "diag"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        if len(self.channels) == 0:
            raise LioError("channels must name at least one temporal block", field="channels")
        check_head_options(self.cov, self.log_var_min, self.log_var_max)

    def receptive_field(self) -> int:
        """``1 + 2 (k - 1)(2^L - 1)`` samples (253 for the defaults)."""
        return 1 + 2 * (self.kernel_size - 1) * (2 ** len(self.channels) - 1)


class CausalConv1d(nn.Module):
    """Weight-normed dilated convolution padded on the left only: output t sees inputs <= t.

    Weight norm (Salimans & Kingma 2016), as ``torch.nn.utils.weight_norm``: ``w = g v / ||v||``,
    the norm per output channel, ``v`` and the bias with ``nn.Conv1d``'s default initialisation and
    ``g = ||v||``. (RoNIN's ``normal_(0, 0.01)`` on the weight-normed ``conv.weight`` is overwritten
    from ``g`` and ``v`` at the next forward, so this is the initialisation RoNIN trains from.)
    Written out because the parametrization API does not run under ``inference_mode`` with the
    registry's FLOP counter."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, dilation: int) -> None:
        super().__init__()
        self.left_pad = (kernel_size - 1) * dilation
        self.dilation = dilation
        conv = nn.Conv1d(c_in, c_out, kernel_size, dilation=dilation)
        assert conv.bias is not None
        self.weight_v = nn.Parameter(conv.weight.detach().clone())
        self.weight_g = nn.Parameter(self._norm(self.weight_v.detach()))
        self.bias = nn.Parameter(conv.bias.detach().clone())

    @staticmethod
    def _norm(v: Tensor) -> Tensor:
        """``||v||`` per output channel, ``(C_out, 1, 1)``."""
        return (v * v).sum(dim=(1, 2), keepdim=True).sqrt()

    def forward(self, x: Tensor) -> Tensor:
        w = self.weight_g * self.weight_v / self._norm(self.weight_v)
        return F.conv1d(F.pad(x, (self.left_pad, 0)), w, self.bias, dilation=self.dilation)


class TemporalBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, kernel_size: int, dilation: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(
            CausalConv1d(c_in, c_out, kernel_size, dilation),
            nn.PReLU(),
            nn.Dropout(dropout),
            CausalConv1d(c_out, c_out, kernel_size, dilation),
            nn.PReLU(),
            nn.Dropout(dropout),
        )
        self.downsample: nn.Module = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        if isinstance(self.downsample, nn.Conv1d):
            nn.init.normal_(self.downsample.weight, 0.0, 0.01)
        self.act = nn.PReLU()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.net(x) + self.downsample(x))


class RoninTCN(nn.Module):
    """RoNIN's TCN + the sequence adapter of the shared head."""

    def __init__(self, config: RoninTCNConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else RoninTCNConfig()
        self.config = cfg
        blocks: list[nn.Module] = []
        c_in = cfg.in_channels
        for i, c in enumerate(cfg.channels):
            blocks.append(TemporalBlock(c_in, c, cfg.kernel_size, 2**i, cfg.dropout))
            c_in = c
        self.tcn = nn.Sequential(*blocks)
        self.dropout = nn.Dropout(cfg.dropout)
        self.head = SequenceVelocityHead(c_in, cfg.cov, cfg.log_var_min, cfg.log_var_max)
        self.feature_dim = c_in
        with torch.no_grad():
            nn.init.normal_(self.head.head.mean.weight, 0.0, 0.01)
            nn.init.normal_(self.head.head.mean.bias, 0.0, 0.001)

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        check_window(x, "ronin_tcn", self.config.in_channels)

    def features(self, x: Tensor) -> Tensor:
        """Per-frame features ``(B, T, channels[-1])`` of ``(B, C, T)`` windows."""
        return self.dropout(self.tcn(x)).transpose(1, 2)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        return self.head(self.features(x))
