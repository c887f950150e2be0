"""Plausibility checks of a finished estimate, shared by the EKF and the smoother.

A filter can run to the end with every internal check passed and still be wrong. Two symptoms are
visible without ground truth:

* **Tilt.** At low dynamics (``|a|`` near ``g``, small ``|w|``) the specific force is gravity:
  ``R_wb a`` points up. A wrong attitude rotates it away from the vertical. :func:`tilt_divergence`
  flags ``tilt_blocks`` consecutive blocks of ``tilt_block_s`` whose median angle over their
  low-dynamics samples exceeds ``max_tilt_deg``. With the true attitude the simulator's walks stay
  below 16 deg, EuRoC, TUM-VI and PyShoe below 8 deg (a horizontal acceleration that keeps ``|a|``
  near ``g`` tilts the reading); blocks without rest-like samples (continuous walking with a
  swinging phone) are not judged.
* **Residuals.** The network's velocity measurements against the estimate, whitened by the
  measurement covariance ``R``: ``chi2_m = r_m^T R_m^-1 r_m`` (3 dof). :func:`residual_divergence`
  flags a run whose rolling median over ``residual_window_s`` exceeds ``max_residual_chi2``: the
  estimate has left what the network says for a sustained stretch, far beyond its stated noise.

Each returns ``None`` or the detail of a ``diverged at t=... s: ...`` status.
"""

from __future__ import annotations

import numpy as np

from lio import GRAVITY_M_S2
from lio.config import PositiveFloat, PositiveInt, Probability, lio_config
from lio.geometry import interpolate_rotations

__all__ = ["HealthConfig", "tilt_divergence", "residual_divergence"]


@lio_config
class HealthConfig:
    """Post-run plausibility checks (YAML section ``health`` of ``ekf`` and ``smoother``)."""

    enabled: bool = True
    tilt_block_s: PositiveFloat = 2.0
    max_tilt_deg: PositiveFloat = 30.0
    tilt_blocks: PositiveInt = 3
    """Consecutive blocks above ``max_tilt_deg`` that make a tilt divergence (blocks without enough
    low-dynamics samples neither count nor break the run)."""
    still_acc_m_s2: PositiveFloat = 0.5
    still_gyro_rad_s: PositiveFloat = 0.5
    still_fraction: Probability = 0.1
    residual_window_s: PositiveFloat = 20.0
    max_residual_chi2: PositiveFloat = 100.0
    """Bound on the rolling median of ``r^T R^-1 r`` (3 dof: 3 expected for a consistent ``R``)."""


def block_tilt_deg(
    t_s: np.ndarray,
    q_wb_xyzw: np.ndarray,
    t_imu_s: np.ndarray,
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    cfg: HealthConfig,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> tuple[np.ndarray, np.ndarray]:
    """Start times (B,) and tilt (B,) in degrees of every ``tilt_block_s`` block inside ``t_s``: the
    median angle between ``R_wb a`` and the vertical over the block's low-dynamics samples
    (``| |a| - g | < still_acc_m_s2`` and ``|w| < still_gyro_rad_s``; NaN with fewer than
    ``still_fraction`` of them). The attitude is slerped to the samples."""
    t_imu_s = np.asarray(t_imu_s, dtype=float)
    inside = np.nonzero((t_imu_s >= t_s[0]) & (t_imu_s <= t_s[-1]))[0]
    if inside.size < 2:
        return np.zeros(0), np.zeros(0)
    rate = (inside.size - 1) / max(t_imu_s[inside[-1]] - t_imu_s[inside[0]], 1e-12)
    n = max(1, int(round(cfg.tilt_block_s * rate)))
    B = inside.size // n
    if B == 0:
        return np.zeros(0), np.zeros(0)
    k = inside[: B * n]
    a = np.asarray(acc_m_s2, dtype=float)[k]
    still = (np.abs(np.linalg.norm(a, axis=1) - gravity_m_s2) < cfg.still_acc_m_s2) & (
        np.linalg.norm(np.asarray(gyro_rad_s, dtype=float)[k], axis=1) < cfg.still_gyro_rad_s
    )
    f_w = interpolate_rotations(t_imu_s[k], t_s, q_wb_xyzw).apply(a)
    ang = np.degrees(np.arccos(np.clip(f_w[:, 2] / np.maximum(np.linalg.norm(f_w, axis=1), 1e-12), -1.0, 1.0)))
    ang = np.where(still, ang, np.nan).reshape(B, n)
    enough = np.count_nonzero(still.reshape(B, n), axis=1) >= cfg.still_fraction * n
    tilt = np.full(B, np.nan)
    if enough.any():
        tilt[enough] = np.nanmedian(ang[enough], axis=1)
    return t_imu_s[k[::n]], tilt


def tilt_divergence(
    t_s: np.ndarray,
    q_wb_xyzw: np.ndarray,
    t_imu_s: np.ndarray,
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    cfg: HealthConfig,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> str | None:
    """The detail of a tilt divergence (module docstring) or ``None``."""
    if not cfg.enabled or len(t_s) < 2:
        return None
    t0, tilt = block_tilt_deg(t_s, q_wb_xyzw, t_imu_s, gyro_rad_s, acc_m_s2, cfg, gravity_m_s2)
    run, blocks = 0, list[int]()
    for b, ang in enumerate(tilt):
        if np.isnan(ang):
            continue
        run = run + 1 if ang > cfg.max_tilt_deg else 0
        blocks = [*blocks, b] if run else []
        if run >= cfg.tilt_blocks:
            worst = tilt[blocks]
            return (
                f"at t={t0[blocks[0]]:.2f} s: attitude: at rest-like samples the specific force is "
                f"{worst.min():.0f}-{worst.max():.0f} deg from the estimated vertical in {run} blocks of "
                f"{cfg.tilt_block_s:g} s (bound {cfg.max_tilt_deg:g} deg)"
            )
    return None


def residual_divergence(t_s: np.ndarray, chi2: np.ndarray, cfg: HealthConfig) -> str | None:
    """The detail of a residual divergence (module docstring) or ``None``: the first window of
    ``residual_window_s`` (measurements by time ``t_s``) whose median ``chi2`` is above the bound."""
    ok = np.isfinite(chi2)
    t, c = np.asarray(t_s, dtype=float)[ok], np.asarray(chi2)[ok]
    if not cfg.enabled or c.size < 5:
        return None
    span = float(t[-1] - t[0])
    w = min(cfg.residual_window_s, span) if span > 0 else 0.0
    starts = np.arange(t[0], max(t[-1] - w, t[0]) + 1e-9, max(w / 4.0, 1e-3))
    for a in starts:
        sel = (t >= a) & (t <= a + w)
        if np.count_nonzero(sel) >= 5:
            med = float(np.median(c[sel]))
            if med > cfg.max_residual_chi2:
                return (
                    f"at t={a:.2f} s: the network's velocities: median whitened residual r^T R^-1 r = "
                    f"{med:.3g} over {w:g} s (bound {cfg.max_residual_chi2:g}, 3 expected)"
                )
    return None
