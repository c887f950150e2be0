"""Gaussian NLL training calibrates the predicted variance where the true noise is known."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from network.heads import covariance
from network.losses import nll_loss
from network.registry import build_model


def _batch(gen: torch.Generator, n: int):
    """Windows whose target is a known function of the input plus noise of a known, input-dependent sigma."""
    x = torch.randn(n, 6, 200, generator=gen) * 0.3
    level = torch.rand(n, generator=gen)  # drives the noise level, visible in channel 0
    x[:, 0, :] += level[:, None] * 2.0
    mean = torch.stack([x[:, 3].mean(1) * 4, x[:, 4].mean(1) * 4, torch.zeros(n)], dim=1)
    sigma = 0.05 + 0.25 * level  # m/s, per axis
    y = mean + sigma[:, None] * torch.randn(n, 3, generator=gen)
    return x, y, sigma


@pytest.mark.slow
def test_predicted_variance_tracks_true_error_variance():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    model = build_model("ionext", widths=[16, 32, 64, 128], depths=[1, 1, 1, 1], fused=False)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _step in range(400):
        x, y, _ = _batch(gen, 128)
        loss = nll_loss(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    x, y, sigma = _batch(gen, 4000)
    with torch.no_grad():
        out = model(x)
    var_pred = torch.diagonal(covariance(out), dim1=1, dim2=2)[:, :2].mean(1).numpy()
    err2 = ((out["v_mean"] - y)[:, :2] ** 2).mean(1).numpy()
    s = sigma.numpy()
    for lo, hi in ((0.05, 0.12), (0.12, 0.2), (0.2, 0.3)):
        sel = (s >= lo) & (s < hi)
        ratio = var_pred[sel].mean() / err2[sel].mean()
        assert 0.5 < ratio < 2.0, (lo, hi, ratio)
    # and the variance follows the true noise level, not just its average
    assert np.corrcoef(var_pred, s**2)[0, 1] > 0.7
