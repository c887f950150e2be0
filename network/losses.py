"""Losses on the shared head's output (``network.heads``) against the mean-velocity target.

All losses are means over the batch AND the 3 axes (per-dimension values), so the MSE,
the diagonal NLL and the full NLL have comparable magnitudes, and a full covariance with
zero off-diagonals gives exactly the diagonal NLL.

- :func:`mse_loss`: ``mean((v - v_gt)^2)``.
- :func:`gaussian_nll_diag`: ``mean_{b, axis} 0.5 (r^2 / sigma^2 + log sigma^2)`` with
  ``log sigma^2 = log_var`` - TLIO's ``r^2 / (2 e^{2 log sigma}) + log sigma``.
- :func:`gaussian_nll_full`: ``mean_b 0.5 (r^T Sigma^-1 r + log det Sigma) / 3`` with
  ``Sigma = L L^T``: ``r^T Sigma^-1 r = |L^-1 r|^2`` by one triangular solve, and
  ``log det Sigma = 2 sum log L_ii``.

The NLLs omit the constant ``0.5 log(2 pi)`` per dimension: each equals
``-log N(v_gt; v, Sigma) / 3 - 0.5 log(2 pi)`` averaged over the batch.

:func:`loss_for_epoch` is TLIO's schedule: MSE on the mean before ``switch_epoch`` (10),
the NLL from then on. With the pure MSE warm-up the covariance layer gets no gradient at
all (its ``.grad`` stays ``None``; optimisers skip such parameters), so the mean is first
fitted without being down-weighted by a still-random variance. ``warmup="detached_nll"``
is the alternative some TLIO versions describe: the NLL with ``log_var`` detached, i.e. a
mean loss weighted by the current (frozen) 1/sigma^2.

:func:`stance_loss` (a model with a stance head): the binary cross-entropy of ``"stance_logit"``
``(B, T')`` against the per-sample zero-velocity labels ``(B, W)`` averaged over each logit's block of
``W // T'`` samples (a soft target), over the blocks whose samples all carry a label (``>= 0``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from lio.errors import LioError

WARMUPS = ("mse", "detached_nll")


def _check(pred: Tensor, target: Tensor) -> None:
    if pred.shape != target.shape or pred.dim() != 2:
        raise LioError(
            f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} must both be (B, D)", field="target"
        )


def mse_loss(out: dict[str, Tensor], target: Tensor) -> Tensor:
    """Mean squared error of ``out["v_mean"]`` against ``target`` (B, 3), mean over batch and axes."""
    v = out["v_mean"]
    _check(v, target)
    return (v - target).pow(2).mean()


def gaussian_nll_diag(v_mean: Tensor, log_var: Tensor, target: Tensor) -> Tensor:
    """``mean 0.5 (r^2 exp(-log_var) + log_var)`` over batch and axes."""
    _check(v_mean, target)
    _check(log_var, target)
    r2 = (v_mean - target).pow(2)
    return 0.5 * (r2 * torch.exp(-log_var) + log_var).mean()


def gaussian_nll_full(v_mean: Tensor, chol: Tensor, target: Tensor) -> Tensor:
    """``mean_b 0.5 (r^T Sigma^-1 r + log det Sigma) / D`` for ``Sigma = chol chol^T``
    (``chol`` lower triangular with a positive diagonal, (B, D, D))."""
    _check(v_mean, target)
    b, d = v_mean.shape
    if chol.shape != (b, d, d):
        raise LioError(f"Cholesky factor must be {(b, d, d)}, got {tuple(chol.shape)}", field="chol")
    r = (target - v_mean).unsqueeze(-1)
    z = torch.linalg.solve_triangular(chol, r, upper=False)  # L z = r -> |z|^2 = r^T Sigma^-1 r
    maha = z.squeeze(-1).pow(2).sum(-1)
    log_det = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return (0.5 * (maha + log_det) / d).mean()


def nll_loss(out: dict[str, Tensor], target: Tensor) -> Tensor:
    """The Gaussian NLL matching the head: full if ``out`` has ``"chol"``, else diagonal."""
    if "chol" in out:
        return gaussian_nll_full(out["v_mean"], out["chol"], target)
    return gaussian_nll_diag(out["v_mean"], out["log_var"], target)


def loss_for_epoch(
    out: dict[str, Tensor],
    target: Tensor,
    epoch: int,
    switch_epoch: int | None = 10,
    warmup: str = "mse",
) -> Tensor:
    """TLIO's schedule: the warm-up loss for ``epoch < switch_epoch`` (0-based epochs), the
    NLL from ``switch_epoch`` on. ``switch_epoch`` None or <= 0: NLL from the start.

    ``warmup="mse"`` (TLIO's ``get_loss``): MSE on the mean; the covariance is not trained.
    ``warmup="detached_nll"``: the NLL with the covariance detached (only the mean learns).
    """
    if warmup not in WARMUPS:
        raise LioError(f"unknown warm-up {warmup!r}; expected one of {list(WARMUPS)}", field="warmup")
    if switch_epoch is None or epoch >= switch_epoch:
        return nll_loss(out, target)
    if warmup == "mse":
        return mse_loss(out, target)
    return nll_loss({k: (v if k == "v_mean" else v.detach()) for k, v in out.items()}, target)


def stance_targets(stance: Tensor, blocks: int) -> tuple[Tensor, Tensor]:
    """Per-sample labels ``(B, W)`` (1 rest, 0 moving, -1 unknown) -> the soft target of each of ``blocks``
    blocks of ``W // blocks`` samples ``(B, blocks)`` and whether all of a block's samples are labelled."""
    b, w = stance.shape
    k = w // blocks
    if k < 1:
        raise LioError(f"{blocks} stance logits for {w} labels", field="stance_logit")
    lab = stance[:, : blocks * k].reshape(b, blocks, k)
    return lab.clamp(min=0.0).mean(-1), (lab >= 0).all(-1)


def stance_loss(logit: Tensor, stance: Tensor) -> Tensor | None:
    """Mean BCE over the labelled blocks (module docstring); None when no block is labelled."""
    target, known = stance_targets(stance, logit.shape[-1])
    if not bool(known.any()):
        return None
    return torch.nn.functional.binary_cross_entropy_with_logits(logit[known], target[known])
