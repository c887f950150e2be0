"""EqNIO (RoyinaJayanth/EqNIO, ICLR 2025): an SO(2)-equivariant canonical yaw frame in front of TLIO's ResNet.

Input ``(B, 6, T)`` in the gravity-aligned network frame (gyro xyz, acc xyz). A rotation ``R(theta)``
about gravity (z) acts on the horizontal parts ``w_xy``, ``a_xy`` and leaves ``w_z``, ``a_z`` alone.

1. Frame network (equivariant): the vectors ``w_xy, a_xy`` and the invariant scalars ``w_z, a_z,
   |w_xy|, |a_xy|, w_xy . a_xy, w_xy x a_xy`` go through ``frame_depth`` layers of vector-neuron
   temporal convolutions (one weight for the x and y parts, no bias: ``conv(R v) = R conv(v)``),
   scalar convolutions fed with the vector norms, a norm gate ``v * sigmoid(f(scalars))`` and a
   vector layer norm (``v / rms_c |v_c|``); a time mean and a bias-free channel mix give one vector
   ``u``, and ``phi = atan2(u_y, u_x)`` the canonical yaw (identity when ``u = 0``), so
   ``phi(R(theta) x) = phi(x) + theta``.
2. The IMU is rotated into that frame, ``x_c = R(phi)^T x``, and fed to the unchanged TLIO
   ResNet1D + shared head (:mod:`network.resnet_tlio`).
3. Outputs are rotated back: ``v = R(phi) v_c``, ``Sigma = R(phi) Sigma_c R(phi)^T``. With
   ``cov="full"`` (EqNIO's ``fullCov`` default) ``chol`` is the Cholesky factor of ``Sigma`` (closed
   form, :func:`rotated_cholesky`); with ``cov="diag"`` only ``log_var = log diag Sigma`` (the
   marginals) is returned.

So ``f(R(theta) x) = R(theta) f(x)`` exactly (up to rounding), for any weights. EqNIO's O(2)
version predicts two vectors and Gram-Schmidt-orthonormalises them to also handle reflections;
SO(2) needs one. The frame-network sizes (hidden 64, depth 2, kernel 16) are EqNIO's; the exact
wiring of its scalar/vector mixing is simplified here.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated

import torch
from pydantic import Field
from torch import Tensor, nn

from lio.config import PositiveInt, lio_config
from lio.errors import LioError
from network.common import Replaceable
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, check_head_options
from network.resnet_tlio import ResNetTLIO, ResNetTLIOConfig


@lio_config
class EqNIOConfig(Replaceable):
    """Frame-network sizes (EqNIO's) plus TLIO's ResNet and the shared head's options."""

    in_channels: PositiveInt = 6
    window: Annotated[int, Field(ge=32)] = 200
    frame_hidden: PositiveInt = 64
    frame_depth: PositiveInt = 2
    frame_kernel: PositiveInt = 16
    depths: tuple[PositiveInt, ...] = (2, 2, 2, 2)
    widths: tuple[PositiveInt, ...] = (64, 128, 256, 512)
    fc_channels: PositiveInt = 128
    fc_dim: PositiveInt = 512
    dropout: Annotated[float, Field(ge=0, lt=1)] = 0.5
    cov: str = "full"
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        if self.in_channels != 6:
            raise LioError("EqNIO needs the 6 channels gyro xyz, acc xyz", field="in_channels")
        check_head_options(self.cov, self.log_var_min, self.log_var_max)

    def backbone(self) -> ResNetTLIOConfig:
        names = {f.name for f in dataclasses.fields(ResNetTLIOConfig)}
        return ResNetTLIOConfig(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})


def _vector_norm(v: Tensor) -> Tensor:
    """``(B, C, 2, T)`` -> ``(B, C, T)`` norms, smoothed at 0 (invariant, differentiable)."""
    return torch.sqrt((v * v).sum(2) + 1e-6)


class _VectorConv(nn.Module):
    """Bias-free temporal conv over vector channels ``(B, C, 2, T)``, one weight for x and y."""

    def __init__(self, c_in: int, c_out: int, kernel: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2, bias=False)

    def forward(self, v: Tensor) -> Tensor:
        b, c, _, t = v.shape
        out = self.conv(v.transpose(1, 2).reshape(b * 2, c, t))
        return out.reshape(b, 2, -1, out.shape[-1]).transpose(1, 2)


class _FrameLayer(nn.Module):
    def __init__(self, c_vec: int, c_sca: int, hidden: int, kernel: int) -> None:
        super().__init__()
        self.vconv = _VectorConv(c_vec, hidden, kernel)
        self.sconv = nn.Conv1d(c_sca, hidden, kernel, padding=kernel // 2)
        self.norm_in = nn.Conv1d(hidden, hidden, 1, bias=False)
        self.bn = nn.BatchNorm1d(hidden)
        self.gate = nn.Conv1d(hidden, hidden, 1)

    def forward(self, v: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
        v = self.vconv(v)
        s = torch.relu(self.bn(self.sconv(s) + self.norm_in(_vector_norm(v))))
        v = v * torch.sigmoid(self.gate(s)).unsqueeze(2)
        rms = torch.sqrt((v * v).sum(2).mean(1, keepdim=True) + 1e-6)  # (B, 1, T): VN layer norm
        return v / rms.unsqueeze(2), s


class FrameNet(nn.Module):
    """``(B, 6, T)`` -> ``(cos phi, sin phi)`` of the canonical yaw, each ``(B,)``; equivariant."""

    def __init__(self, hidden: int = 64, depth: int = 2, kernel: int = 16) -> None:
        super().__init__()
        layers, c_vec, c_sca = [], 2, 6
        for _ in range(depth):
            layers.append(_FrameLayer(c_vec, c_sca, hidden, kernel))
            c_vec = c_sca = hidden
        self.layers = nn.ModuleList(layers)
        self.mix = nn.Linear(hidden, 1, bias=False)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        w, a = x[:, 0:2], x[:, 3:5]
        v = torch.stack([w, a], dim=1)  # (B, 2 vectors, xy, T)
        cross = w[:, 0] * a[:, 1] - w[:, 1] * a[:, 0]
        s = torch.stack([x[:, 2], x[:, 5], _vector_norm(w[:, None])[:, 0], _vector_norm(a[:, None])[:, 0]], 1)
        s = torch.cat([s, (w * a).sum(1, keepdim=True), cross[:, None]], 1)
        for layer in self.layers:
            v, s = layer(v, s)
        u = self.mix(v.mean(-1).transpose(1, 2))[..., 0]  # (B, 2)
        n = torch.sqrt((u * u).sum(-1))
        ok = n > 1e-6  # no horizontal signal (e.g. an all-zero window): identity frame
        n = n.clamp_min(1e-6)
        return torch.where(ok, u[:, 0] / n, torch.ones_like(n)), torch.where(ok, u[:, 1] / n, torch.zeros_like(n))


def rotate_xy(x: Tensor, cos: Tensor, sin: Tensor, offsets: list[int]) -> Tensor:
    """Rotate the xy pairs starting at each channel ``offset`` of ``x`` (dim 1) by ``(cos, sin)`` per sample."""
    view = [-1] + [1] * (x.dim() - 2)
    c, s = cos.reshape(view), sin.reshape(view)
    parts = list(x.unbind(1))
    for o in offsets:
        px, py = parts[o], parts[o + 1]
        parts[o], parts[o + 1] = c * px - s * py, s * px + c * py
    return torch.stack(parts, 1)


def rotated_cholesky(L: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Cholesky factor of ``R L L^T R^T`` for ``R`` the yaw rotation ``(cos, sin)`` and ``L`` ``(B, 3, 3)``
    lower-triangular with a positive diagonal, in closed form: ``M = R L`` has a zero (0, 2) and (1, 2)
    entry, so one Givens rotation ``Q`` of columns 0 and 1 zeroing ``M[0, 1]`` makes ``M Q`` lower-triangular
    with diagonal ``(|M[0, :2]|, l00 l11 / |M[0, :2]|, l22) > 0``, i.e. the Cholesky factor (ONNX-exportable)."""
    l00, l10, l11 = L[:, 0, 0], L[:, 1, 0], L[:, 1, 1]
    c, s = cos, sin
    a0, a1 = c * l00 - s * l10, -s * l11  # M[0, :2]
    b0, b1 = s * l00 + c * l10, c * l11  # M[1, :2]
    r = torch.sqrt(a0 * a0 + a1 * a1)
    qc, qs = a0 / r, a1 / r  # [x0, x1] Q = [x0 qc + x1 qs, -x0 qs + x1 qc]
    l20, l21, l22 = L[:, 2, 0], L[:, 2, 1], L[:, 2, 2]
    zero = torch.zeros_like(r)
    rows = [r, zero, zero, b0 * qc + b1 * qs, -b0 * qs + b1 * qc, zero, l20 * qc + l21 * qs, -l20 * qs + l21 * qc, l22]
    return torch.stack(rows, -1).reshape(-1, 3, 3)


class EqNIO(nn.Module):
    """Equivariant canonical frame -> TLIO ResNet -> outputs rotated back (see module docstring)."""

    def __init__(self, config: EqNIOConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else EqNIOConfig()
        self.config = cfg
        self.frame = FrameNet(cfg.frame_hidden, cfg.frame_depth, cfg.frame_kernel)
        self.backbone = ResNetTLIO(cfg.backbone())
        self.feature_dim = self.backbone.feature_dim

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        cos, sin = self.frame(x)
        out_c = self.backbone(rotate_xy(x, cos, -sin, [0, 3]))  # R(phi)^T x
        v_mean = rotate_xy(out_c["v_mean"], cos, sin, [0])
        if "chol" in out_c:
            chol = rotated_cholesky(out_c["chol"], cos, sin)
            return {"v_mean": v_mean, "log_var": torch.log((chol * chol).sum(-1)), "chol": chol}
        var = torch.exp(out_c["log_var"])  # diag(R diag(var) R^T)
        var_xy = torch.stack([cos**2 * var[:, 0] + sin**2 * var[:, 1], sin**2 * var[:, 0] + cos**2 * var[:, 1]], 1)
        return {"v_mean": v_mean, "log_var": torch.log(torch.cat([var_xy, var[:, 2:]], 1))}
