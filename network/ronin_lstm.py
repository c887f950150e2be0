"""RoNIN LSTM (``Sachini/ronin`` ``model_temporal.py``, ``LSTMSeqNetwork``) on the shared head.

RoNIN's network, per IMU sample ``t`` of a ``(B, 6, T)`` window (as ``(B, T, 6)``)::

    LSTM(6, 100, 3 layers, batch_first, zero initial state) -> Linear(100, 10) -> Linear(10, 2)

a per-frame 2-D velocity (no activation between the two linear layers). Here the
``Linear(100, 10)`` output is the per-frame feature and :class:`network.sequence_adapter.
SequenceVelocityHead` replaces ``Linear(10, 2)``: the window-mean velocity (the mean of the
per-frame velocities, exactly) and a covariance from the frame-averaged features. PyTorch's
default initialisation, as RoNIN. Any window length works (the recurrence does not fix T);
``window`` only sets the length the registry counts MACs at.

Parameters: RoNIN 205,832 (2 outputs); here 205,876 with the diagonal head (the head's two
``Linear(10, 3)`` instead of one ``Linear(10, 2)``).
"""

from __future__ import annotations

from typing import Annotated

import torch
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, lio_config
from network.common import Replaceable, check_window
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, check_head_options
from network.sequence_adapter import SequenceVelocityHead


@lio_config
class RoninLSTMConfig(Replaceable):
    """RoNIN LSTM hyper-parameters (defaults = RoNIN) plus the shared head's options."""

    in_channels: PositiveInt = 6
    window: PositiveInt = 200
    """Window length the registry counts MACs at; the model accepts any T."""
    hidden_size: PositiveInt = 100
    num_layers: PositiveInt = 3
    proj_dim: PositiveInt = 10
    """RoNIN's ``Linear(lstm_size, 5 * 2)``: the per-frame feature size."""
    dropout: Annotated[float, Field(ge=0, lt=1)] = 0.0
    """Between LSTM layers (``nn.LSTM(dropout=...)``); RoNIN's class default is 0."""
    cov: str = "diag"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        check_head_options(self.cov, self.log_var_min, self.log_var_max)


class RoninLSTM(nn.Module):
    """RoNIN's 3-layer LSTM + per-frame projection + the sequence adapter of the shared head."""

    def __init__(self, config: RoninLSTMConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else RoninLSTMConfig()
        self.config = cfg
        self.lstm = nn.LSTM(cfg.in_channels, cfg.hidden_size, cfg.num_layers, batch_first=True, dropout=cfg.dropout)
        self.proj = nn.Linear(cfg.hidden_size, cfg.proj_dim)
        self.head = SequenceVelocityHead(cfg.proj_dim, cfg.cov, cfg.log_var_min, cfg.log_var_max)
        self.feature_dim = cfg.proj_dim

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        check_window(x, "ronin_lstm", self.config.in_channels)

    def features(self, x: Tensor) -> Tensor:
        """Per-frame features ``(B, T, proj_dim)`` of ``(B, C, T)`` windows."""
        out, _ = self.lstm(x.transpose(1, 2))
        return self.proj(out)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        return self.head(self.features(x))
