"""IONext (arXiv 2507.17089): a CNN inertial-odometry backbone of ADE blocks (ADM + AGU).

Input ``(B, 6, T)``: gyroscope xyz then accelerometer xyz [rad/s, m/s^2] in the local
gravity-aligned frame, T = 200 (1 s at 200 Hz). Output: the shared
:class:`network.heads.VelocityHead` dict (``v_mean`` (B, 3) [m/s], ``log_var`` (B, 3),
``chol`` with ``cov="full"``).

Architecture (paper section III)::

    stem     Conv1d(6, 96, k=4, s=4) [+ BN]                        200 -> 50
    stage i  depths [2, 2, 6, 2] ADE blocks at widths [96, 192, 384, 768]
    between  [BN +] Conv1d(C, 2C, k=2, s=2)                        50 -> 25 -> 12 -> 6
    head     [BN ->] mean over time -> VelocityHead(768)
    ADE      X' = X + ADM(BN(X));   X_out = X' + AGU(BN(X'))
    ADM      split C into 2 wings of h = C/2; wing j: 3 depthwise convs with kernels
             (1, k_j, 3 k_j + 2), k = (3, 5) -> (1, 3, 11) and (1, 5, 17), 'same' padding K//2;
             w_j = softmax(W1_j GAP_T(X_j)), W1_j = Conv1d(h, 3h, 1), reshaped (B, 3, h);
             F_j = sum_i w_ji * DW_ji(X_j); out = W2 concat(F_0, F_1), W2 = Conv1d(C, C, 1).
             No activation anywhere.
    AGU      xi = sigmoid(W3 [GAP_T(Z); GMP_T(Z)]), W3 = Conv1d(2C, C, 1); out = xi * DW_k(Z).

With the 3-D diagonal head this is 10,644,582 parameters (paper: 1.1e7; the reference
note's count 10,641,506 is for a 2-D head without covariance; 4.5 C^2 + 35 C per ADE
block) and 35.6 M MACs per 1 s window (the paper reports 7.3e7 FLOPs).

Open choices, each an :class:`IONextConfig` field (defaults = the paper-faithful reading):

- ``softmax_axis="branch"``: each channel's 3 branch weights sum to 1 (TransXNet's IDConv,
  and the only reading under which the weights are a convex combination of scales).
  ``"channel"``: the paper's literal wording, a softmax over all 3h entries of
  ``W1 GAP(X_j)`` of a wing before it is split into the 3 branch chunks (all 3h weights of
  a wing sum to 1, so each is ~1/(3h)).
- ``agu_kernel=3``: the AGU depthwise kernel (the paper gives none; the card assumes 3).
- ``stem_norm`` / ``downsample_norm`` / ``head_norm`` (all True): the BN after the stem,
  before each downsampling conv and before the head's pooling. The paper shows none of
  them; BN (not LN) throughout because the v1 ablation found BN better.
- ``dw_bias=True``: the ADM depthwise convs carry biases (PyTorch's Conv1d default; the
  paper's parameter count of ~1.1e7 cannot tell). Fused, the bias is the softmax-weighted
  sum of the three branch biases.
- ``cov``, ``log_var_min``, ``log_var_max``: the shared head (see ``network.heads``).
- Ablations: ``adm="single"`` replaces each wing's three branches + W1 softmax by ONE
  depthwise conv of kernel k_j (3 and 5) - the "no multi-scale, no dynamic weights"
  control - and keeps W2. ``agu="ffn"`` replaces the AGU by a plain pointwise FFN:
  ``Conv1d(C, C, 1)`` with ``ffn_ratio=0`` (default; fewer parameters than the AGU, as an
  ablation should have) or ``Conv1d(C, rC, 1) -> GELU -> Conv1d(rC, C, 1)`` with
  ``ffn_ratio=r > 0`` (a Transformer MLP).
- Initialisation: PyTorch's defaults for every layer (the paper gives none).

Two implementations share the same parameters (``fused``):

- ``fused=False`` - the reference: the paper's equations in the (B, C, T) layout, one
  depthwise conv per branch (``F.conv1d``), the branch outputs weighted and summed.
- ``fused=True`` (default) - the fast path. The fusion weights are per-(sample, channel,
  branch) scalars, so ``sum_i w_i (k_i * x) = (sum_i w_i k_i) * x`` with the smaller kernels
  zero-padded (centred) to the largest, 17 (TransXNet's IDConv trick): both wings' branches
  become ONE input-dependent depthwise kernel per (sample, channel), applied as one grouped
  conv with ``groups = B*C``. The AGU gate is folded the same way
  (``xi * (k * z + b) = (xi k) * z + xi b``). The whole backbone runs time-major,
  (T, B, C): the grouped convs then read a canonical channels-last (1, B*C, 1, T) view,
  which oneDNN's depthwise kernel runs far faster than the NCHW layout at large batches;
  pointwise convs become plain GEMMs (``F.linear``), the stem (k = s = 4) and the
  downsampling (k = s = 2) convs become reshapes + GEMMs, and BN runs on the (T*B, C) view
  (the same statistics as BatchNorm1d over batch and time). The W1 layers of both wings
  run as one batched matmul. Autograd of the grouped conv goes through a custom
  backward made of two more forward convs of the same fast kind (PyTorch's own weight
  gradient for groups = B*C is ~20x slower than the forward). Where T < 17 (stage 4,
  T = 6) the kernel is cropped to its centre 2T - 1 taps, the only ones that meet a sample.
  Equality with the reference (outputs, gradients, BN statistics) is a test (float64, 1e-10).

A third form, ``set_layout_2d()``, runs every layer on (B, C, 1, T) as a 2-D convolution of height
1 (per branch one depthwise conv over all channels, the wings' kernels padded to the branch's
longest; W1 and W3 as 1x1 convs on globally pooled maps): ONNX Runtime lays 4-D convolutions out
in its blocked NCHWc format and runs their depthwise and pointwise kernels there, which it does not
do for 1-D convolutions. ``lio export .onnx`` traces this form (equal to the reference: a test).

Export: ``torch.jit.script`` compiles both paths and stays batch-agnostic. ``torch.jit.trace``
of the fast path bakes ``groups = B*C`` into the graph, so a trace only runs at the batch
size (and window) it was traced with; trace the reference path (``set_fused(False)``) for
a batch-agnostic graph.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lio.config import NonNegativeFloat, NonNegativeInt, PositiveInt, lio_config
from lio.errors import LioError
from network.common import Replaceable, check_stages
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, StanceHead, VelocityHead, check_head_options

AdmMode = Literal["dynamic", "single"]
AguMode = Literal["gate", "ffn"]
SoftmaxAxis = Literal["branch", "channel"]
ADM_MODES, AGU_MODES, SOFTMAX_AXES = get_args(AdmMode), get_args(AguMode), get_args(SoftmaxAxis)


@lio_config
class IONextConfig(Replaceable):
    """Every IONext hyper-parameter; the defaults are the paper's network (see module doc)."""

    in_channels: PositiveInt = 6
    """Input channels: gyro xyz, acc xyz."""
    window: PositiveInt = 200
    """Samples per window; only used to report MACs (the network pools over any T >= 32)."""
    stem_kernel: PositiveInt = 4
    """Stem Conv1d kernel = stride (non-overlapping patches)."""
    widths: tuple[PositiveInt, ...] = (96, 192, 384, 768)
    depths: tuple[NonNegativeInt, ...] = (2, 2, 6, 2)
    wing_kernels: tuple[PositiveInt, ...] = (3, 5)
    """k per ADM wing (odd); wing j's branches have kernels (1, k_j, 3 k_j + 2)."""
    adm: AdmMode = "dynamic"
    """"dynamic" (the paper) | "single" (one depthwise conv of kernel k_j per wing)."""
    softmax_axis: SoftmaxAxis = "branch"
    """"branch" (per channel over its 3 branches) | "channel" (over all 3h entries of a wing)."""
    agu: AguMode = "gate"
    """"gate" (the paper's AGU) | "ffn" (a pointwise FFN, see ``ffn_ratio``)."""
    agu_kernel: PositiveInt = 3
    """AGU depthwise kernel (odd)."""
    ffn_ratio: NonNegativeFloat = 0.0
    """agu="ffn" only: 0 -> Conv1d(C, C, 1); r > 0 -> Conv1d(C, rC, 1), GELU, Conv1d(rC, C, 1)."""
    stem_norm: bool = True
    downsample_norm: bool = True
    head_norm: bool = True
    dw_bias: bool = True
    """Biases on the ADM depthwise convs."""
    fused: bool = True
    """Fast path (True) or the three-branch reference (False); same parameters, same outputs."""
    cov: str = "diag"
    stance_head: bool = False
    """Also output ``"stance_logit"`` (B, T / stem_kernel): the zero-velocity logit per stem patch, from the
    first stage's feature map (:class:`network.heads.StanceHead`; trained on a recording's ``imu/stance``)."""
    stance_hidden: NonNegativeInt = 32
    """Hidden units of the stance head's per-step MLP (0: one linear layer)."""
    log_var_min: float = LOG_VAR_MIN
    log_var_max: float = LOG_VAR_MAX

    def __post_init__(self) -> None:
        def bad(field: str, msg: str) -> LioError:
            return LioError(msg, field=field)

        check_stages(self.widths, self.depths)
        n_w = len(self.wing_kernels)
        if n_w == 0 or any(k % 2 == 0 for k in self.wing_kernels):
            raise bad("wing_kernels", f"need one or more odd kernel sizes, got {self.wing_kernels}")
        for c in self.widths:
            if c % n_w:
                raise bad("widths", f"width {c} must be a positive multiple of the {n_w} ADM wings")
        if self.agu_kernel % 2 == 0:
            raise bad("agu_kernel", f"must be odd ('same' padding), got {self.agu_kernel}")
        if self.ffn_ratio > 0 and int(round(self.ffn_ratio * min(self.widths))) < 1:
            raise bad("ffn_ratio", f"must be 0 or give at least one hidden channel, got {self.ffn_ratio}")
        check_head_options(self.cov, self.log_var_min, self.log_var_max)


# ---------------------------------------------------------------------------------------------
# helpers for the time-major fast path: x is (T, B, C) contiguous


def _dw_conv_raw(x: Tensor, weight: Tensor, bias: Tensor | None, pad: int) -> Tensor:
    """Depthwise conv over time of a (T, N) time-major tensor, one kernel per column.

    ``weight`` (N, K), ``bias`` (N,) or None; cross-correlation with zero padding ``pad`` on
    both sides (PyTorch's convolution), output (T + 2 pad - K + 1, N). Runs as ONE grouped
    conv2d with groups = N on the canonical channels-last view (1, N, 1, T) of the
    time-major storage (no copy); oneDNN returns it channels-last, so the view back is free.
    """
    t, n = x.shape
    inp = x.reshape(1, 1, t, n).permute(0, 3, 1, 2)
    out = F.conv2d(inp, weight.reshape(n, 1, 1, -1), bias, 1, (0, pad), 1, n)
    return out.permute(0, 2, 3, 1).reshape(-1, n)


class _DynDWConvFn(torch.autograd.Function):
    """:func:`_dw_conv_raw` with 'same' padding and a backward made of two more forward
    convolutions of the same fast kind (PyTorch's own backward of a groups = B*C conv
    computes the weight gradient ~20x slower than the forward):

    - grad_x = g (*) flip(w) with padding P (correlation with the flipped kernel);
    - grad_w[n, s] = sum_t g[t, n] x[t + s - P, n]: a correlation of x (padding P) with g
      as the kernel (length T), output length 2P + 1 = K;
    - grad_b = sum_t g.
    """

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        pad = weight.shape[-1] // 2
        ctx.save_for_backward(x, weight)
        return _dw_conv_raw(x, weight, bias, pad)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        x, weight = ctx.saved_tensors
        pad = weight.shape[-1] // 2
        grad = grad.contiguous()
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = _dw_conv_raw(grad, weight.flip(-1).contiguous(), None, pad)
        if ctx.needs_input_grad[1]:
            gw = _dw_conv_raw(x, grad.t().contiguous(), None, pad).t()
        if ctx.needs_input_grad[2]:
            gb = grad.sum(0)
        return gx, gw, gb


@torch.jit.unused
def _dw_conv_autograd(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    # Autocast is off in backward: run the Function in one dtype (the one autocast would
    # pick for a conv), so the backward's convs see matching dtypes; autograd casts back.
    dtype = x.dtype
    if torch.is_autocast_enabled(x.device.type):
        dtype = torch.get_autocast_dtype(x.device.type)
    return _DynDWConvFn.apply(x.to(dtype), weight.to(dtype), bias.to(dtype))


def _dw_conv_tbc(x: Tensor, weight: Tensor, bias: Tensor, pad: int) -> Tensor:
    """Depthwise 'same' conv over time of a (T, B, C) tensor with a kernel per (sample,
    channel): ``weight`` (B, C, K), ``bias`` (B, C); one grouped conv, groups = B*C."""
    t, b, c = x.shape
    n = b * c
    w2 = weight.reshape(n, -1)
    b2 = bias.reshape(n)
    x2 = x.reshape(t, n)
    if (
        not torch.jit.is_scripting()
        and not torch.jit.is_tracing()
        and torch.is_grad_enabled()
        and (x.requires_grad or weight.requires_grad or bias.requires_grad)
    ):
        y = _dw_conv_autograd(x2, w2.contiguous(), b2.contiguous())
    else:
        y = _dw_conv_raw(x2, w2, b2, pad)
    return y.reshape(t, b, c)


def _norm_2d(norm: nn.Module, x: Tensor) -> Tensor:
    """A ``BatchNorm1d`` (or ``Identity``) on a (B, C, 1, T) tensor: the same statistics over batch and time."""
    if not isinstance(norm, nn.BatchNorm1d):
        return x
    momentum = 0.0 if norm.momentum is None else norm.momentum
    if norm.training and norm.num_batches_tracked is not None:  # as BatchNorm1d.forward
        norm.num_batches_tracked.add_(1)
        momentum = 1.0 / float(norm.num_batches_tracked) if norm.momentum is None else momentum
    stats = norm.running_mean, norm.running_var
    return F.batch_norm(x, *stats, norm.weight, norm.bias, norm.training, momentum, norm.eps)


def _rows(x: Tensor) -> Tensor:
    """(T, B, C) -> (T*B, C): BatchNorm1d of this view has the same per-channel statistics as
    BatchNorm1d of the (B, C, T) layout (over batch and time)."""
    return x.reshape(-1, x.shape[-1])


def _strided_conv_tbc(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """A Conv1d with kernel == stride (no padding; ``weight`` (C_out, C, k)) of a (T, B, C)
    tensor as reshape + GEMM; trailing samples that do not fill a kernel are dropped, as
    Conv1d does."""
    c_out, c, k = weight.shape
    t, b = x.shape[0], x.shape[1]
    t_out = t // k
    patches = x[: t_out * k].reshape(t_out, k, b, c).permute(0, 2, 3, 1).reshape(t_out, b, c * k)
    return F.linear(patches, weight.reshape(c_out, c * k), bias)


# ---------------------------------------------------------------------------------------------


class ADM(nn.Module):
    """Adaptive Dynamic Mixer (see module docstring). ``forward_ref`` takes (B, C, T),
    ``forward_fast`` (T, B, C); both use the same parameters:

    - ``dw_weight``: every depthwise kernel, flat: wing j, branch i, an (h, K_ji) block;
    - ``dw_bias`` (C, n_branches): bias of branch i for global channel j*h + c;
    - ``w1_weight`` (n_wings, n_branches*h, h), ``w1_bias`` (n_wings, n_branches*h): W1 of
      every wing (a Conv1d(h, 3h, 1) on the pooled length-1 signal == a linear layer); output
      row i*h + c is the weight of branch i for channel c (the paper's partition into chunks);
    - ``w2`` Linear(C, C) == W2 = Conv1d(C, C, 1).
    """

    def __init__(self, channels: int, cfg: IONextConfig) -> None:
        super().__init__()
        n_w = len(cfg.wing_kernels)
        h = channels // n_w
        self.channels = channels
        self.h = h
        self.n_wings = n_w
        self.dynamic = cfg.adm == "dynamic"
        self.branch_softmax = cfg.softmax_axis == "branch"
        if self.dynamic:
            kernels = [[1, k, 3 * k + 2] for k in cfg.wing_kernels]
        else:
            kernels = [[k] for k in cfg.wing_kernels]
        self.kernels: list[list[int]] = kernels
        self.n_branches = len(kernels[0])
        self.k_max = max(max(ks) for ks in kernels)
        nb = self.n_branches

        offsets: list[list[int]] = []
        total = 0
        for ks in kernels:
            row = []
            for k in ks:
                row.append(total)
                total += h * k
            offsets.append(row)
        self.offsets = offsets
        self.dw_weight = nn.Parameter(torch.empty(total))
        self.dw_bias = nn.Parameter(torch.empty(channels, nb)) if cfg.dw_bias else None
        # tap_index[g, i, p] -> position in cat(dw_weight, [0]) of tap p of the centred,
        # zero-padded k_max kernel of branch i, global channel g (total == the zero).
        index = torch.full((channels, nb, self.k_max), total, dtype=torch.long)
        for j, ks in enumerate(kernels):
            for i, k in enumerate(ks):
                left = (self.k_max - k) // 2
                base = offsets[j][i] + torch.arange(h)[:, None] * k + torch.arange(k)[None, :]
                index[j * h : (j + 1) * h, i, left : left + k] = base
        self.register_buffer("tap_index", index, persistent=False)
        self.w1_weight: nn.Parameter | None = None
        self.w1_bias: nn.Parameter | None = None
        if self.dynamic:
            self.w1_weight = nn.Parameter(torch.empty(n_w, nb * h, h))
            self.w1_bias = nn.Parameter(torch.empty(n_w, nb * h))
        self.w2 = nn.Linear(channels, channels)
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        # PyTorch's Conv1d default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias.
        for j, ks in enumerate(self.kernels):
            for i, k in enumerate(ks):
                bound = 1.0 / math.sqrt(k)
                o = self.offsets[j][i]
                self.dw_weight[o : o + self.h * k].uniform_(-bound, bound)
                if self.dw_bias is not None:
                    self.dw_bias[j * self.h : (j + 1) * self.h, i].uniform_(-bound, bound)
        if self.w1_weight is not None and self.w1_bias is not None:
            bound = 1.0 / math.sqrt(self.h)
            self.w1_weight.uniform_(-bound, bound)
            self.w1_bias.uniform_(-bound, bound)

    def kernel(self, j: int, i: int) -> Tensor:
        """Depthwise kernel of wing j, branch i as a Conv1d weight (h, 1, K)."""
        k = self.kernels[j][i]
        o = self.offsets[j][i]
        return self.dw_weight[o : o + self.h * k].reshape(self.h, 1, k)

    def kernel_bank(self) -> Tensor:
        """All kernels, zero-padded (centred) to k_max: (C, n_branches, k_max)."""
        flat = F.pad(self.dw_weight, (0, 1)).index_select(0, self.tap_index.reshape(-1))  # type: ignore[operator]
        return flat.reshape(self.channels, self.n_branches, self.k_max)

    def _softmax(self, logits: Tensor) -> Tensor:
        """(..., nb*h) logits -> (..., nb, h) weights."""
        shape = logits.shape[:-1] + (self.n_branches, self.h)
        if self.branch_softmax:
            return logits.reshape(shape).softmax(-2)
        return logits.softmax(-1).reshape(shape)

    def fusion_weights(self, x: Tensor) -> Tensor:
        """The input-dependent fusion weights of a (B, C, T) ADM input, for inspection:
        (B, n_wings, n_branches, h); [b, j, i, c] weighs branch i of channel c of wing j."""
        assert self.w1_weight is not None and self.w1_bias is not None
        b = x.shape[0]
        pooled = x.mean(-1).reshape(b, self.n_wings, self.h).transpose(0, 1)
        logits = torch.baddbmm(self.w1_bias.unsqueeze(1), pooled, self.w1_weight.transpose(1, 2))
        return self._softmax(logits).transpose(0, 1)

    def forward_ref(self, x: Tensor) -> Tensor:
        """Reference, (B, C, T): the paper's equations with one depthwise conv per branch."""
        h = self.h
        wings: list[Tensor] = []
        for j in range(self.n_wings):
            xj = x[:, j * h : (j + 1) * h]
            w = torch.ones(1)
            if self.w1_weight is not None and self.w1_bias is not None:
                logits = F.conv1d(xj.mean(-1, keepdim=True), self.w1_weight[j].unsqueeze(-1), self.w1_bias[j])
                w = self._softmax(logits.squeeze(-1))  # (B, nb, h)
            fj = torch.zeros_like(xj)
            for i in range(self.n_branches):
                k = self.kernels[j][i]
                bias = None
                if self.dw_bias is not None:
                    bias = self.dw_bias[j * h : (j + 1) * h, i]
                y = F.conv1d(xj, self.kernel(j, i), bias, 1, k // 2, 1, h)
                if self.dynamic:
                    y = y * w[:, i, :].unsqueeze(-1)
                fj = fj + y
            wings.append(fj)
        return F.conv1d(torch.cat(wings, 1), self.w2.weight.unsqueeze(-1), self.w2.bias)

    def forward_fast(self, x: Tensor) -> Tensor:
        """Fast path, (T, B, C): one dynamic depthwise kernel per (sample, channel)."""
        t, b, c = x.shape
        bank = self.kernel_bank()  # (C, nb, K)
        k_eff = self.k_max
        if 2 * t - 1 < k_eff:
            # Windows shorter than the kernel (stage 4: T = 6 < 17): only the centre 2T - 1
            # taps ever meet a sample, the rest multiply padding zeros; crop them (exact).
            lo = (k_eff - (2 * t - 1)) // 2
            k_eff = 2 * t - 1
            bank = bank[:, :, lo : lo + k_eff]
        if self.w1_weight is not None and self.w1_bias is not None:
            pooled = x.mean(0).reshape(b, self.n_wings, self.h).transpose(0, 1)  # (n_w, B, h)
            logits = torch.baddbmm(self.w1_bias.unsqueeze(1), pooled, self.w1_weight.transpose(1, 2))
            w = self._softmax(logits)  # (n_w, B, nb, h)
            # (nb, B, C): w[i] is branch i's weight for every (sample, channel). The kernel
            # sum runs as nb broadcast multiply-adds: batched GEMMs of these tiny (B, 3) x (3, K)
            # matrices are slower on CPU, and their backward falls back to per-channel loops.
            w = w.permute(2, 1, 0, 3).reshape(self.n_branches, b, c)
            kernel = w[0].unsqueeze(-1) * bank[:, 0]
            for i in range(1, self.n_branches):
                kernel = torch.addcmul(kernel, w[i].unsqueeze(-1), bank[:, i])  # (B, C, K)
            if self.dw_bias is not None:
                bias = (w * self.dw_bias.t().unsqueeze(1)).sum(0)
            else:
                bias = torch.zeros(b, c, dtype=x.dtype, device=x.device)
        else:
            kernel = bank.reshape(1, c, k_eff).expand(b, c, k_eff)
            if self.dw_bias is not None:
                bias = self.dw_bias.reshape(1, c).expand(b, c)
            else:
                bias = torch.zeros(b, c, dtype=x.dtype, device=x.device)
        y = _dw_conv_tbc(x, kernel, bias, k_eff // 2)
        return F.linear(y, self.w2.weight, self.w2.bias)

    def forward_2d(self, x: Tensor) -> Tensor:
        """2-D form, (B, C, 1, T): per branch i ONE depthwise conv over every channel (each wing's kernel
        zero-padded, centred, to the longest of branch i), weighted by ``w_i`` and summed; then W2."""
        b = x.shape[0]
        bank = self.kernel_bank()  # (C, nb, k_max)
        w: Tensor | None = None
        if self.w1_weight is not None and self.w1_bias is not None:  # W1 of both wings: one grouped 1x1 conv
            w1 = self.w1_weight.reshape(self.n_wings * self.n_branches * self.h, self.h, 1, 1)
            logits = F.conv2d(F.adaptive_avg_pool2d(x, 1), w1, self.w1_bias.reshape(-1), groups=self.n_wings)
            w = self._softmax(logits.reshape(b, self.n_wings, self.n_branches * self.h))  # (B, n_w, nb, h)
            w = w.transpose(1, 2).reshape(b, self.n_branches, self.channels, 1, 1)
        out: Tensor | None = None
        for i in range(self.n_branches):
            k = max(ks[i] for ks in self.kernels)
            lo = (self.k_max - k) // 2
            kernel = bank[:, i, lo : lo + k].reshape(self.channels, 1, 1, k)
            bias = None if self.dw_bias is None else self.dw_bias[:, i]
            y = F.conv2d(x, kernel, bias, 1, (0, k // 2), 1, self.channels)
            y = y if w is None else y * w[:, i]
            out = y if out is None else out + y
        assert out is not None
        return F.conv2d(out, self.w2.weight[:, :, None, None], self.w2.bias)


class AGU(nn.Module):
    """Adaptive Gating Unit: ``sigmoid(W3 [GAP_T(Z); GMP_T(Z)]) * DW_k(Z)``. W3 is stored as
    Linear(2C, C) (== Conv1d(2C, C, 1) on the pooled length-1 signal); input order
    [mean; max]."""

    def __init__(self, channels: int, kernel: int) -> None:
        super().__init__()
        self.channels = channels
        self.kernel = kernel
        self.w3 = nn.Linear(2 * channels, channels)
        self.dw = nn.Conv1d(channels, channels, kernel, padding=kernel // 2, groups=channels)

    def gate(self, pooled_mean: Tensor, pooled_max: Tensor) -> Tensor:
        return torch.sigmoid(self.w3(torch.cat([pooled_mean, pooled_max], 1)))

    def forward_ref(self, z: Tensor) -> Tensor:
        gate = self.gate(z.mean(-1), z.amax(-1))
        return gate.unsqueeze(-1) * self.dw(z)

    def forward_fast(self, z: Tensor) -> Tensor:
        t, b, c = z.shape
        gate = self.gate(z.mean(0), z.amax(0))  # (B, C)
        kernel = gate.unsqueeze(-1) * self.dw.weight.reshape(1, c, self.kernel)
        bias = self.dw.bias
        assert bias is not None
        return _dw_conv_tbc(z, kernel, gate * bias, self.kernel // 2)

    def forward_2d(self, z: Tensor) -> Tensor:
        pooled = torch.cat([F.adaptive_avg_pool2d(z, 1), F.adaptive_max_pool2d(z, 1)], 1)  # (B, 2C, 1, 1)
        gate = torch.sigmoid(F.conv2d(pooled, self.w3.weight[:, :, None, None], self.w3.bias))
        y = F.conv2d(z, self.dw.weight.unsqueeze(2), self.dw.bias, 1, (0, self.kernel // 2), 1, self.channels)
        return gate * y


class FFN(nn.Module):
    """The ablation's replacement for the AGU: Conv1d(C, C, 1) (ratio 0) or
    Conv1d(C, rC, 1) -> GELU -> Conv1d(rC, C, 1); stored as Linear layers."""

    def __init__(self, channels: int, ratio: float) -> None:
        super().__init__()
        self.expand = ratio > 0
        hidden = int(round(ratio * channels)) if self.expand else channels
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels) if self.expand else None

    def _mlp(self, x: Tensor) -> Tensor:  # channels last
        x = self.fc1(x)
        if self.fc2 is not None:
            x = self.fc2(F.gelu(x))
        return x

    def forward_ref(self, z: Tensor) -> Tensor:
        return self._mlp(z.transpose(1, 2)).transpose(1, 2)

    def forward_fast(self, z: Tensor) -> Tensor:
        return self._mlp(z)

    def forward_2d(self, z: Tensor) -> Tensor:
        z = F.conv2d(z, self.fc1.weight[:, :, None, None], self.fc1.bias)
        if self.fc2 is not None:
            z = F.conv2d(F.gelu(z), self.fc2.weight[:, :, None, None], self.fc2.bias)
        return z


class ADEBlock(nn.Module):
    """Pre-norm: ``X' = X + ADM(BN(X))``, ``X_out = X' + AGU(BN(X'))``."""

    def __init__(self, channels: int, cfg: IONextConfig) -> None:
        super().__init__()
        self.norm1 = nn.BatchNorm1d(channels)
        self.adm = ADM(channels, cfg)
        self.norm2 = nn.BatchNorm1d(channels)
        self.agu = AGU(channels, cfg.agu_kernel) if cfg.agu == "gate" else FFN(channels, cfg.ffn_ratio)

    def forward_ref(self, x: Tensor) -> Tensor:
        x = x + self.adm.forward_ref(self.norm1(x))
        return x + self.agu.forward_ref(self.norm2(x))

    def forward_fast(self, x: Tensor) -> Tensor:
        x = x + self.adm.forward_fast(self.norm1(_rows(x)).reshape(x.shape))
        return x + self.agu.forward_fast(self.norm2(_rows(x)).reshape(x.shape))

    def forward_2d(self, x: Tensor) -> Tensor:
        x = x + self.adm.forward_2d(_norm_2d(self.norm1, x))
        return x + self.agu.forward_2d(_norm_2d(self.norm2, x))


class Downsample(nn.Module):
    """[BN +] Conv1d(C_in, C_out, k=2, s=2)."""

    def __init__(self, c_in: int, c_out: int, norm: bool) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(c_in) if norm else nn.Identity()
        self.conv = nn.Conv1d(c_in, c_out, 2, stride=2)

    def forward_ref(self, x: Tensor) -> Tensor:
        return self.conv(self.norm(x))

    def forward_fast(self, x: Tensor) -> Tensor:
        x = self.norm(_rows(x)).reshape(x.shape)
        return _strided_conv_tbc(x, self.conv.weight, self.conv.bias)

    def forward_2d(self, x: Tensor) -> Tensor:
        return F.conv2d(_norm_2d(self.norm, x), self.conv.weight.unsqueeze(2), self.conv.bias, (1, 2))


class Stage(nn.Module):
    """[Downsample from the previous width +] ``depth`` ADE blocks."""

    def __init__(self, c_in: int | None, channels: int, depth: int, cfg: IONextConfig) -> None:
        super().__init__()
        self.downsample = Downsample(c_in, channels, cfg.downsample_norm) if c_in is not None else None
        self.blocks = nn.ModuleList([ADEBlock(channels, cfg) for _ in range(depth)])

    def forward_ref(self, x: Tensor) -> Tensor:
        if self.downsample is not None:
            x = self.downsample.forward_ref(x)
        for blk in self.blocks:
            x = blk.forward_ref(x)  # type: ignore[operator]
        return x

    def forward_fast(self, x: Tensor) -> Tensor:
        if self.downsample is not None:
            x = self.downsample.forward_fast(x)
        for blk in self.blocks:
            x = blk.forward_fast(x)  # type: ignore[operator]
        return x

    def forward_2d(self, x: Tensor) -> Tensor:
        if self.downsample is not None:
            x = self.downsample.forward_2d(x)
        for blk in self.blocks:
            x = blk.forward_2d(x)  # type: ignore[operator]
        return x


class IONext(nn.Module):
    """IONext backbone + the shared velocity head. ``forward((B, 6, T)) -> dict``."""

    def __init__(self, config: IONextConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else IONextConfig()
        self.config = cfg
        self.fused = bool(cfg.fused)
        self.layout_2d = False
        self.stem_kernel = int(cfg.stem_kernel)
        w = cfg.widths
        self.stem = nn.Conv1d(cfg.in_channels, w[0], cfg.stem_kernel, stride=cfg.stem_kernel)
        self.stem_norm = nn.BatchNorm1d(w[0]) if cfg.stem_norm else nn.Identity()
        self.stages = nn.ModuleList(
            [Stage(w[i - 1] if i > 0 else None, w[i], cfg.depths[i], cfg) for i in range(len(w))]
        )
        self.head_norm = nn.BatchNorm1d(w[-1]) if cfg.head_norm else nn.Identity()
        self.head = VelocityHead(w[-1], cfg.cov, cfg.log_var_min, cfg.log_var_max)
        self.stance = StanceHead(w[0], cfg.stance_hidden) if cfg.stance_head else None
        self.feature_dim = w[-1]

    @torch.jit.unused
    def _check_input(self, x: Tensor) -> None:
        cfg = self.config
        if x.dim() != 3 or x.shape[1] != cfg.in_channels:
            raise LioError(f"IONext expects (B, {cfg.in_channels}, T) windows, got {tuple(x.shape)}", field="input")
        min_t = cfg.stem_kernel * 2 ** (len(cfg.widths) - 1)
        if x.shape[-1] < min_t:
            raise LioError(f"IONext needs windows of at least {min_t} samples, got {x.shape[-1]}", field="input")

    def set_fused(self, fused: bool) -> IONext:
        """Switch between the fast path and the reference (same parameters, same outputs);
        ``self.config.fused`` keeps the value the model was built with."""
        self.fused, self.layout_2d = bool(fused), False
        return self

    def set_layout_2d(self) -> IONext:
        """Switch to the 2-D form (same parameters, same outputs), the one the ONNX export traces."""
        self.fused, self.layout_2d = False, True
        return self

    def backbone_ref(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        """The pooled (B, C) features and, with a stance head, its logits (B, T')."""
        x = self.stem_norm(self.stem(x))
        stance = None
        for i, stage in enumerate(self.stages):
            x = stage.forward_ref(x)  # type: ignore[operator]
            if i == 0 and self.stance is not None:
                b, c, t = x.shape
                stance = self.stance(x.transpose(1, 2).reshape(b * t, c)).reshape(b, t)
        return self.head_norm(x).mean(-1), stance

    def backbone_fast(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        # (B, Cin, T0) -> time-major (T, B, C) once, at the stem.
        b, c_in, t0 = x.shape
        k = self.stem_kernel
        t = t0 // k
        patches = x[:, :, : t * k].reshape(b, c_in, t, k).permute(2, 0, 1, 3).reshape(t, b, c_in * k)
        x = F.linear(patches, self.stem.weight.reshape(self.stem.out_channels, c_in * k), self.stem.bias)
        x = self.stem_norm(_rows(x)).reshape(x.shape)
        stance = None
        for i, stage in enumerate(self.stages):
            x = stage.forward_fast(x)  # type: ignore[operator]
            if i == 0 and self.stance is not None:
                stance = self.stance(_rows(x)).reshape(t, b).transpose(0, 1)
        x = self.head_norm(_rows(x)).reshape(x.shape)
        return x.mean(0), stance

    def backbone_2d(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        k = self.stem_kernel
        x = F.conv2d(x.unsqueeze(2), self.stem.weight.unsqueeze(2), self.stem.bias, (1, k))
        x = _norm_2d(self.stem_norm, x)
        stance = None
        for i, stage in enumerate(self.stages):
            x = stage.forward_2d(x)  # type: ignore[operator]
            if i == 0 and self.stance is not None:
                b, c, _, t = x.shape
                stance = self.stance(x.permute(0, 2, 3, 1).reshape(b * t, c)).reshape(b, t)
        return _norm_2d(self.head_norm, x).mean((2, 3)), stance

    def backbone(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        if self.fused:
            return self.backbone_fast(x)
        if not torch.jit.is_scripting() and self.layout_2d:  # traced for ONNX; TorchScript compiles the others
            return self.backbone_2d(x)
        return self.backbone_ref(x)

    def features(self, x: Tensor) -> Tensor:
        """The pooled (B, widths[-1]) feature vector the head sees."""
        return self.backbone(x)[0]

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        if not torch.jit.is_scripting() and not torch.jit.is_tracing():
            self._check_input(x)
        feat, stance = self.backbone(x)
        out = self.head(feat)
        if stance is not None:
            out["stance_logit"] = stance
        return out
