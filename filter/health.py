"""Plausibility checks of a finished estimate, shared by the EKF and the smoother.

A filter can run to the end with every internal check passed and still be wrong. Two symptoms are
visible without ground truth:

* **Tilt.** At low dynamics (``|a|`` near ``g``, small ``|w|``) the specific force is gravity:
  ``R_wb a`` points up. A wrong attitude rotates it away from the vertical. :func:`tilt_divergence`
  flags :data:`TILT_BLOCKS` consecutive blocks of :data:`TILT_BLOCK_S` whose median angle over their
  low-dynamics samples exceeds :data:`MAX_TILT_DEG`. With the true attitude the simulator's walks stay
  below 16 deg, EuRoC, TUM-VI and PyShoe below 8 deg (a horizontal acceleration that keeps ``|a|``
  near ``g`` tilts the reading); blocks without rest-like samples (continuous walking with a
  swinging phone) are not judged.
* **Residuals.** The network's velocity measurements against the estimate, whitened by the
  measurement covariance ``R``: ``chi2_m = r_m^T R_m^-1 r_m`` (3 dof). :func:`residual_divergence`
  flags a run whose rolling median over :data:`RESIDUAL_WINDOW_S` exceeds :data:`MAX_RESIDUAL_CHI2`: the
  estimate has left what the network says for a sustained stretch, far beyond its stated noise.

Each returns ``None`` or the detail of a ``diverged at t=... s: ...`` status.

* **False stance.** A zero-velocity update on a foot that slides or shuffles forces a velocity the
  network's measurements contradict: with the updates the velocity updates' mean NIS rises.
  :func:`false_stance` compares a run with automatic zero-velocity updates against the same run without
  them and names the drop when the NIS is :data:`STANCE_NIS_RATIO` times higher with them.
"""

from __future__ import annotations

import numpy as np

from lio import GRAVITY_M_S2
from lio.config import lio_config
from lio.geometry import interpolate_rotations

__all__ = ["HealthConfig", "tilt_divergence", "residual_divergence", "false_stance"]


#: Block length [s] of the tilt check: long enough to hold a few rest-like samples of a walk.
TILT_BLOCK_S = 2.0
#: A block whose median tilt exceeds this [deg] counts against the attitude (true attitudes stay below
#: 16 deg on the simulator's walks, 8 deg on EuRoC, TUM-VI and PyShoe).
MAX_TILT_DEG = 30.0
#: Consecutive blocks above :data:`MAX_TILT_DEG` that make a tilt divergence (blocks without enough
#: low-dynamics samples neither count nor break the run): 6 s, not one bad stretch.
TILT_BLOCKS = 3
#: A sample is low-dynamics (its specific force taken for gravity) when ``| |a| - g |`` is below this
#: [m/s^2] ...
STILL_ACC_M_S2 = 0.5
#: ... and ``|w|`` below this [rad/s].
STILL_GYRO_RAD_S = 0.5
#: A block is judged only when at least this fraction of its samples is low-dynamics.
STILL_FRACTION = 0.1
#: The velocity updates' mean NIS with zero-velocity updates over that without them above which the stance
#: detections are taken for false (:func:`false_stance`). PyShoe, the 38 non-test trials with out-of-fold
#: networks: 2.0-4.1 on three slow shuffles of 2018 (EKF ATE 1.91 -> 0.63 m, 0.42 -> 0.23 m, 0.55 -> 0.56 m
#: without the updates), at most 1.42 on every other trial; the oracle at 0.1 m/s on all 42: 1.72 on the
#: slowest shuffle (2.74 -> 0.33 m), about 1.1 on walks.
STANCE_NIS_RATIO = 1.5
#: Each update's NIS is capped here in that mean: one outlier does not decide it.
STANCE_NIS_CAP = 100.0
#: Window [s] of the rolling median of the whitened residuals: a sustained stretch, not an outlier burst.
RESIDUAL_WINDOW_S = 20.0
#: Bound on that rolling median of ``r^T R^-1 r`` (3 dof: 3 expected for a consistent ``R``).
MAX_RESIDUAL_CHI2 = 100.0


@lio_config
class HealthConfig:
    """Post-run plausibility checks (YAML section ``health`` of ``ekf`` and ``smoother``); their bounds
    are the module's constants."""

    enabled: bool = True
    """``false``: no check (a run that finishes is ``ok``)."""


def block_tilt_deg(
    t_s: np.ndarray,
    q_wb_xyzw: np.ndarray,
    t_imu_s: np.ndarray,
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> tuple[np.ndarray, np.ndarray]:
    """Start times (B,) and tilt (B,) in degrees of every :data:`TILT_BLOCK_S` block inside ``t_s``: the
    median angle between ``R_wb a`` and the vertical over the block's low-dynamics samples
    (``| |a| - g | < STILL_ACC_M_S2`` and ``|w| < STILL_GYRO_RAD_S``; NaN with fewer than
    :data:`STILL_FRACTION` of them). The attitude is slerped to the samples."""
    t_imu_s = np.asarray(t_imu_s, dtype=float)
    inside = np.nonzero((t_imu_s >= t_s[0]) & (t_imu_s <= t_s[-1]))[0]
    if inside.size < 2:
        return np.zeros(0), np.zeros(0)
    rate = (inside.size - 1) / max(t_imu_s[inside[-1]] - t_imu_s[inside[0]], 1e-12)
    n = max(1, int(round(TILT_BLOCK_S * rate)))
    B = inside.size // n
    if B == 0:
        return np.zeros(0), np.zeros(0)
    k = inside[: B * n]
    a = np.asarray(acc_m_s2, dtype=float)[k]
    still = (np.abs(np.linalg.norm(a, axis=1) - gravity_m_s2) < STILL_ACC_M_S2) & (
        np.linalg.norm(np.asarray(gyro_rad_s, dtype=float)[k], axis=1) < STILL_GYRO_RAD_S
    )
    f_w = interpolate_rotations(t_imu_s[k], t_s, q_wb_xyzw).apply(a)
    ang = np.degrees(np.arccos(np.clip(f_w[:, 2] / np.maximum(np.linalg.norm(f_w, axis=1), 1e-12), -1.0, 1.0)))
    ang = np.where(still, ang, np.nan).reshape(B, n)
    enough = np.count_nonzero(still.reshape(B, n), axis=1) >= STILL_FRACTION * n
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
    t0, tilt = block_tilt_deg(t_s, q_wb_xyzw, t_imu_s, gyro_rad_s, acc_m_s2, gravity_m_s2)
    run, blocks = 0, list[int]()
    for b, ang in enumerate(tilt):
        if np.isnan(ang):
            continue
        run = run + 1 if ang > MAX_TILT_DEG else 0
        blocks = [*blocks, b] if run else []
        if run >= TILT_BLOCKS:
            worst = tilt[blocks]
            return (
                f"at t={t0[blocks[0]]:.2f} s: attitude: at rest-like samples the specific force is "
                f"{worst.min():.0f}-{worst.max():.0f} deg from the estimated vertical in {run} blocks of "
                f"{TILT_BLOCK_S:g} s (bound {MAX_TILT_DEG:g} deg)"
            )
    return None


def residual_divergence(t_s: np.ndarray, chi2: np.ndarray, cfg: HealthConfig) -> str | None:
    """The detail of a residual divergence (module docstring) or ``None``: the first window of
    :data:`RESIDUAL_WINDOW_S` (measurements by time ``t_s``) whose median ``chi2`` is above the bound."""
    ok = np.isfinite(chi2)
    t, c = np.asarray(t_s, dtype=float)[ok], np.asarray(chi2)[ok]
    if not cfg.enabled or c.size < 5:
        return None
    span = float(t[-1] - t[0])
    w = min(RESIDUAL_WINDOW_S, span) if span > 0 else 0.0
    starts = np.arange(t[0], max(t[-1] - w, t[0]) + 1e-9, max(w / 4.0, 1e-3))
    for a in starts:
        sel = (t >= a) & (t <= a + w)
        if np.count_nonzero(sel) >= 5:
            med = float(np.median(c[sel]))
            if med > MAX_RESIDUAL_CHI2:
                return (
                    f"at t={a:.2f} s: the network's velocities: median whitened residual r^T R^-1 r = "
                    f"{med:.3g} over {w:g} s (bound {MAX_RESIDUAL_CHI2:g}, 3 expected)"
                )
    return None


def false_stance(nis_with: np.ndarray, nis_without: np.ndarray, cfg: HealthConfig) -> str | None:
    """Why the zero-velocity updates are dropped, or ``None`` (module docstring): the mean NIS of the
    velocity updates tried in the run with them (``nis_with``, each capped at :data:`STANCE_NIS_CAP`) above
    :data:`STANCE_NIS_RATIO` times that of the run without (``nis_without``); at least 5 updates in each."""
    a, b = np.asarray(nis_with, dtype=float), np.asarray(nis_without, dtype=float)
    a, b = np.minimum(a[np.isfinite(a)], STANCE_NIS_CAP), np.minimum(b[np.isfinite(b)], STANCE_NIS_CAP)
    if not cfg.enabled or a.size < 5 or b.size < 5:
        return None
    m_with, m_without = float(a.mean()), float(b.mean())
    if not m_with > STANCE_NIS_RATIO * m_without:
        return None
    return (
        f"zero-velocity updates dropped: the velocity updates' mean NIS is {m_with:.3g} with them and "
        f"{m_without:.3g} without ({m_with / m_without:.1f}x, bound {STANCE_NIS_RATIO:g}x): false stance detections"
    )
