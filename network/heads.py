"""The one output head every architecture ends in: mean velocity and its covariance.

Input: a feature vector ``(B, F)``. Output: a ``dict`` of tensors (TorchScript- and
trace-friendly, ONNX flattens it in key order):

- ``"v_mean"``  ``(B, 3)``: mean velocity over the window in the network frame [m/s];
- ``"log_var"`` ``(B, 3)``: log of the marginal variances ``log Sigma_ii`` [log (m/s)^2];
- ``"chol"``    ``(B, 3, 3)``: only with ``cov="full"``: lower-triangular Cholesky factor
  ``L`` of ``Sigma = L L^T`` with a positive diagonal. ``log_var`` is then
  ``log diag(L L^T)``, so consumers that only want marginals read the same key for both.

Covariance parametrisations (``cov``):

- ``"diag"`` (default, TLIO): one linear layer gives ``log sigma^2`` per axis, clamped to
  ``[log_var_min, log_var_max]``.
- ``"full"``: one linear layer gives 3 log-diagonal entries of ``L`` (``log L_ii``, clamped
  to ``[log_var_min / 2, log_var_max / 2]``, then ``exp``) and 3 free off-diagonal entries
  (clamped to ``+-exp(log_var_max / 2)``), row-major lower triangle ``(L10, L20, L21)``.
  ``exp`` of a clamped log rather than softplus: the diag head and the full head then
  share bounds and meaning (``L_ii = sigma_i`` when the off-diagonals are zero).

Clamp defaults: ``log_var_min = 2 ln(1e-3)`` (= -13.82) is TLIO's floor ``log sigma >=
log 1e-3``, i.e. sigma >= 1 mm/s; ``log_var_max = 2 ln(10)`` (= 4.61), sigma <= 10 m/s,
far above any pedestrian velocity error, keeps the measurement covariance the filter
receives finite. The clamp is hard (``torch.clamp``, zero gradient outside the range), as
TLIO's ``torch.maximum``.

Mean and covariance come from two separate ``nn.Linear`` layers (``mean``, ``cov``) so a
training schedule can freeze / detach one of them.

:class:`StanceHead` (optional, IONext's ``stance_head``): per time step of a feature map, the logit of
the sensor being at rest (zero velocity): ``"stance_logit"`` ``(B, T')``, one per block of
``W / T'`` input samples; ``sigmoid`` gives the stance probability. A BatchNorm over the channels, then
a per-step MLP ``Linear(C, H), GELU, Linear(H, 1)`` (``H = 0``: one ``Linear(C, 1)``), on channel-last
rows ``(N, C)`` so every layout of the backbone shares it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lio.errors import LioError

COV_TYPES = ("diag", "full")
LOG_VAR_MIN = 2.0 * math.log(1e-3)
"""Default lower clamp of ``log sigma^2``: TLIO's ``log sigma >= log(1e-3)``."""
LOG_VAR_MAX = 2.0 * math.log(10.0)
"""Default upper clamp of ``log sigma^2``: sigma <= 10 m/s."""
OUT_DIM = 3


def check_head_options(cov: str, log_var_min: float, log_var_max: float) -> None:
    """Raise :class:`LioError` for an unknown covariance type or an empty clamp range."""
    if cov not in COV_TYPES:
        raise LioError(f"unknown covariance type {cov!r}; expected one of {list(COV_TYPES)}", field="cov")
    if not (math.isfinite(log_var_min) and math.isfinite(log_var_max)) or not log_var_min < log_var_max:
        raise LioError(
            f"need finite log_var_min < log_var_max, got {log_var_min} and {log_var_max}", field="log_var_min"
        )


class VelocityHead(nn.Module):
    """Feature vector ``(B, F)`` -> ``{"v_mean", "log_var"[, "chol"]}`` (see module docstring)."""

    def __init__(
        self,
        in_features: int,
        cov: str = "diag",
        log_var_min: float = LOG_VAR_MIN,
        log_var_max: float = LOG_VAR_MAX,
    ) -> None:
        super().__init__()
        check_head_options(cov, log_var_min, log_var_max)
        if in_features < 1:
            raise LioError(f"head input size must be positive, got {in_features}", field="in_features")
        self.in_features = int(in_features)
        self.cov_type = cov
        self.full = cov == "full"
        self.log_var_min = float(log_var_min)
        self.log_var_max = float(log_var_max)
        self.off_diag_max = math.exp(0.5 * float(log_var_max))
        self.mean = nn.Linear(in_features, OUT_DIM)
        self.cov = nn.Linear(in_features, 6 if self.full else OUT_DIM)

    def forward(self, feat: Tensor) -> dict[str, Tensor]:
        v_mean = self.mean(feat)
        raw = self.cov(feat)
        if self.full:
            log_d = torch.clamp(raw[:, 0:3], 0.5 * self.log_var_min, 0.5 * self.log_var_max)
            d = torch.exp(log_d)
            off = torch.clamp(raw[:, 3:6], -self.off_diag_max, self.off_diag_max)
            zero = torch.zeros_like(d[:, 0])
            chol = torch.stack(
                [d[:, 0], zero, zero, off[:, 0], d[:, 1], zero, off[:, 1], off[:, 2], d[:, 2]], dim=-1
            ).reshape(-1, 3, 3)
            log_var = torch.log((chol * chol).sum(-1))
            return {"v_mean": v_mean, "log_var": log_var, "chol": chol}
        log_var = torch.clamp(raw, self.log_var_min, self.log_var_max)
        return {"v_mean": v_mean, "log_var": log_var}

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, cov={self.cov_type!r}, "
            f"log_var=[{self.log_var_min:.3f}, {self.log_var_max:.3f}]"
        )


class StanceHead(nn.Module):
    """Channel-last feature rows ``(N, C)`` -> stance logits ``(N,)`` (see module docstring)."""

    def __init__(self, channels: int, hidden: int = 32) -> None:
        super().__init__()
        if channels < 1 or hidden < 0:
            raise LioError(f"stance head sizes must be positive, got {channels} and {hidden}", field="channels")
        self.norm = nn.BatchNorm1d(channels)
        self.logit: nn.Module = (
            nn.Sequential(nn.Linear(channels, hidden), nn.GELU(), nn.Linear(hidden, 1))
            if hidden
            else nn.Linear(channels, 1)
        )

    def forward(self, rows: Tensor) -> Tensor:
        return self.logit(self.norm(rows)).squeeze(-1)


def parameters_outside_head(model: nn.Module) -> int:
    """Parameters of ``model`` outside its shared head (the submodule ``head``)."""
    n = sum(p.numel() for p in model.parameters())
    return n - sum(p.numel() for p in model.get_submodule("head").parameters())


def covariance(out: dict[str, Tensor]) -> Tensor:
    """The ``(B, 3, 3)`` covariance [(m/s)^2] of a head output: ``L L^T`` with ``"chol"``, else
    ``diag(exp(log_var))``."""
    if "chol" in out:
        chol = out["chol"]
        return chol @ chol.transpose(-1, -2)
    if "log_var" not in out:
        raise LioError("head output has neither 'chol' nor 'log_var'", field="out")
    var = torch.exp(out["log_var"])
    eye = torch.eye(3, dtype=var.dtype, device=var.device)
    return var.unsqueeze(-1) * eye  # diag(var), written so that ONNX can export it
