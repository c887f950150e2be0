"""RNIN-VIO's network (Chen et al., ISMAR 2021; ``zju3dv/rnin-vio`` ``model/model_lstm.py``) on the shared head.

RNIN encodes each of ``seq_len`` consecutive IMU windows with a ResNet and runs an LSTM over the
window codes; each LSTM step gives one window's displacement and log-sigma (two FcBlocks). In
lio a model maps ONE ``(B, 6, T)`` window, so the consecutive windows are ``seq_len``
sub-windows of ``sub_window`` samples inside it, starting at ``i (T - sub_window) / (seq_len - 1)``
(rounded), i = 0..seq_len-1 (evenly spaced, first at 0, last ending at T)::

    per sub-window  Conv1d(6, 64, k=7, s=2, p=3, no bias) -> BN -> ReLU        (no max-pool)
                    BasicBlock1D x [2, 2, 2, 2], 64-128-256-512, strides 1, 2, 2, 2
                    Conv1d(512, 128, 1, no bias) -> BN -> flatten 128 * T'       (T' = 7 at 100 or 110)
    over the steps  LSTM(128 T', 256, 1 layer)
    per step        Linear 256 -> ReLU -> Dropout 0.2 -> Linear 256 -> ReLU -> Dropout 0.2
                    (RNIN: -> Linear(256, 3); two such FcBlocks, for the mean and log-sigma)

The per-step FcBlock output is the per-frame feature (one FcBlock trunk instead of two, as
:mod:`network.resnet_tlio` does with TLIO's); :class:`network.sequence_adapter.
SequenceVelocityHead` gives the mean over the steps of the per-step velocities (exactly) and a
covariance from the step-averaged features. RNIN trains at 100 Hz on 1 s windows, step 5 (0.05 s),
so ``seq_len`` 10 spans 1.45 s; ``configs/models/rnin.yaml`` reproduces that span at lio's
200 Hz (sub_window 200, window 290: starts 10 samples = 0.05 s apart). The defaults fit lio's
1 s window: sub_window 110, seq_len 10, starts 10 samples apart. Initialisation as RNIN:
Kaiming-normal convolutions, BN 1 / 0, Linear N(0, 0.01), LSTM orthogonal with forget-gate bias 1.
"""

from __future__ import annotations

from typing import Annotated

import torch
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, lio_config
from lio.errors import LioError
from network.common import Replaceable, check_stages, check_window
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, OUT_DIM, check_head_options, parameters_outside_head
from network.resnet_tlio import init_resnet_module, residual_groups, resnet_length, resnet_stem
from network.sequence_adapter import SequenceVelocityHead


@lio_config
class RNINConfig(Replaceable):
    """RNIN-VIO network hyper-parameters (defaults = RNIN, sub-windows fitted to a 1 s window)."""

    in_channels: PositiveInt = 6
    window: Annotated[int, Field(ge=8)] = 200
    """Input samples T (>= sub_window); the registry counts MACs at this length."""
    sub_window: Annotated[int, Field(ge=8)] = 110
    seq_len: PositiveInt = 10
    depths: tuple[PositiveInt, ...] = (2, 2, 2, 2)
    widths: tuple[PositiveInt, ...] = (64, 128, 256, 512)
    code_channels: PositiveInt = 128
    lstm_size: PositiveInt = 256
    lstm_layers: PositiveInt = 1
    fc_dim: PositiveInt = 256
    dropout: Annotated[float, Field(ge=0, lt=1)] = 0.2
    cov: str = "diag"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        check_stages(self.widths, self.depths)
        if self.sub_window > self.window:
            raise LioError(f"sub_window {self.sub_window} exceeds window {self.window}", field="sub_window")
        check_head_options(self.cov, self.log_var_min, self.log_var_max)

    def code_length(self) -> int:
        """T' of one sub-window after the stem and the strided groups (RNIN: W / 16 + 1)."""
        return resnet_length(self.sub_window, len(self.widths), max_pool=False)


def sub_window_starts(window: int, sub_window: int, seq_len: int) -> list[int]:
    """Evenly spaced starts ``floor(i (T - W) / (S - 1) + 1/2)``: first at 0, last ending at T."""
    if seq_len == 1:
        return [(window - sub_window) // 2]
    span, gaps = window - sub_window, seq_len - 1
    return [(2 * i * span + gaps) // (2 * gaps) for i in range(seq_len)]


class RNIN(nn.Module):
    """RNIN-VIO's ResNet + LSTM over sub-windows + the sequence adapter of the shared head."""

    def __init__(self, config: RNINConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else RNINConfig()
        self.config = cfg
        w = cfg.widths
        self.input_block = resnet_stem(cfg.in_channels, w[0], max_pool=False)
        self.residual_groups = residual_groups(w, cfg.depths)
        c_in = w[-1]
        self.code = nn.Sequential(nn.Conv1d(c_in, cfg.code_channels, 1, bias=False), nn.BatchNorm1d(cfg.code_channels))
        self.lstm = nn.LSTM(cfg.code_channels * cfg.code_length(), cfg.lstm_size, cfg.lstm_layers, batch_first=True)
        self.fc = nn.Sequential(
            nn.Linear(cfg.lstm_size, cfg.fc_dim),
            nn.ReLU(),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.fc_dim, cfg.fc_dim),
            nn.ReLU(),
            nn.Dropout(cfg.dropout),
        )
        self.head = SequenceVelocityHead(cfg.fc_dim, cfg.cov, cfg.log_var_min, cfg.log_var_max)
        self.feature_dim = cfg.fc_dim
        self.sub_window = cfg.sub_window
        self.seq_len = cfg.seq_len
        self._initialize()

    @torch.no_grad()
    def _initialize(self) -> None:
        for m in self.modules():
            init_resnet_module(m)
            if isinstance(m, nn.LSTM):
                for name, p in m.named_parameters():
                    if name.startswith("weight"):
                        nn.init.orthogonal_(p)
                    else:
                        p.zero_()
                        if name.startswith("bias_hh"):
                            n = p.shape[0]
                            p[n // 4 : n // 2] = 1.0  # forget gate

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        check_window(x, "rnin", self.config.in_channels, min_length=self.config.sub_window)

    def features(self, x: Tensor) -> Tensor:
        """Per-step features ``(B, seq_len, fc_dim)`` of ``(B, C, T)`` windows."""
        b, c, t = x.shape
        starts = torch.tensor(sub_window_starts(t, self.sub_window, self.seq_len), device=x.device)
        idx = starts[:, None] + torch.arange(self.sub_window, device=x.device)  # (S, W)
        subs = x[:, :, idx].permute(0, 2, 1, 3).reshape(b * self.seq_len, c, self.sub_window)
        code = self.code(self.residual_groups(self.input_block(subs))).flatten(1)
        out, _ = self.lstm(code.reshape(b, self.seq_len, -1))
        return self.fc(out)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        return self.head(self.features(x))


def published_parameters(model: RNIN) -> int:
    """Parameters of RNIN's own output: two FcBlocks (256-256-3, one for the mean, one for log-sigma)
    instead of one FcBlock trunk and the shared head."""
    trunk = sum(p.numel() for p in model.fc.parameters())
    return parameters_outside_head(model) + trunk + 2 * (model.feature_dim * OUT_DIM + OUT_DIM)
