"""Adapter for sequence models: per-frame features -> the shared head's window-mean output.

A sequence model (RoNIN LSTM / TCN, RNIN-VIO) computes one feature vector ``f_s`` per frame
``s = 1..S`` (an IMU sample, or a sub-window), ``(B, S, F)``. Its published output is a
per-frame velocity ``v_s = W f_s + b``. lio's filter and smoother take one mean velocity and
covariance per window, so the adapter returns

    v_mean  = W mean_s(f_s) + b = mean_s(v_s)          (exact: the mean layer is affine)
    Sigma   = the shared head's covariance of mean_s(f_s)

i.e. the per-frame features are averaged over the frames before the shared
:class:`network.heads.VelocityHead`: the mean velocity equals the mean of the per-frame
velocities the same head would give frame by frame (:meth:`SequenceVelocityHead.per_frame`),
and the covariance is predicted from the pooled features. Output keys and shapes are those of
the shared head, so the EKF and the smoother take sequence models unchanged.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from lio.errors import LioError
from network.heads import VelocityHead


class SequenceVelocityHead(nn.Module):
    """``(B, S, F)`` per-frame features -> ``{"v_mean", "log_var"[, "chol"]}`` of the frame mean."""

    def __init__(self, in_features: int, *head_args: Any, **head_kwargs: Any) -> None:
        """The arguments are :class:`VelocityHead`'s (``in_features``, ``cov``, ``log_var_min``, ``log_var_max``)."""
        super().__init__()
        self.head = VelocityHead(in_features, *head_args, **head_kwargs)

    @torch.jit.unused
    def _check(self, feat: Tensor) -> None:
        if feat.dim() != 3 or feat.shape[1] < 1:
            raise LioError(f"sequence features must be (B, S >= 1, F), got {tuple(feat.shape)}", field="features")

    def forward(self, feat: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check(feat)
        return self.head(feat.mean(dim=1))

    def per_frame(self, feat: Tensor) -> Tensor:
        """Per-frame velocities ``v_s = W f_s + b``, ``(B, S, 3)`` [m/s]; their frame mean is ``v_mean``."""
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check(feat)
        return self.head.mean(feat)
