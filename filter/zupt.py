"""Zero-velocity updates: a stance detector over short IMU windows and the rule that switches it on.

docs/architecture.md, section Zero-velocity updates. A foot-mounted IMU is still for a few tenths of
a second at every step; an INS that knows when restores its velocity, and with it its position drift,
to the noise of the detector (Foxlin 2005; Skog et al. 2010, the OpenShoe / PyShoe detectors).

Statistics over a window of ``W`` samples ``k .. k + W - 1`` (body frame, specific force ``a``,
angular rate ``w``, ``g`` the gravity magnitude, ``a_bar`` the window's mean specific force)::

    SHOE  T = (1/W) sum_k [ |a_k - g a_bar / |a_bar||^2 / sigma_a^2 + |w_k|^2 / sigma_w^2 ]
    ARED  T = (1/W) sum_k |w_k|^2 / sigma_w^2

A window is still when ``T < threshold`` (gamma); a sample is in stance when any window holding it is
still (OpenShoe's rule), and never when it is a gap sample or a window holding it touches a gap. With
``erode_samples`` each stance run loses that many samples at both ends (the transitions, where a
foot that starts or stops moving is most often taken for still), then with ``min_stance_samples``
shorter runs are dropped. The statistics scale as ``1 / sigma^2``: a
threshold belongs to its :data:`SIGMA_ACC_M_S2` / :data:`SIGMA_GYRO_RAD_S` (PyShoe tuned its thresholds
with ``sigma_a = 0.00098``, ``sigma_w = 8.73e-5``; with this module's ``0.01`` / ``0.1 deg/s`` the same
stance needs a threshold some 100-400x smaller). ``W`` is :data:`WINDOW_SAMPLES`.

The learned detector (``detector: learned``) takes the stance probability of a network with a stance
head, handed over by the measurement source as ``source.stance`` (network-frame windows ``(B, 6, W)``
-> probability per sample ``(B, W)``): windows of ``W`` samples every ``W / 2`` from the first state,
cut in the network frame from the attitude dead-reckoned by the gyro from the initial state (no ground
truth; the network's training tilts its inputs by up to 5 deg), each sample taken from the window
whose centre is nearest; a sample is in stance when its probability is at least
``stance_probability``, with the same gap and run-length rules.

The EKF (:mod:`filter.ekf`) applies ``h = v_w`` at every stance clone, the smoother
(:mod:`filter.smoother`) a prior ``V(k) = 0`` at every stance keyframe; both read the section ``zupt:``
inside ``ekf:`` / ``smoother:`` with the same keys (:class:`ZuptConfig`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field

from filter.frontend import ImuStream
from filter.sources import window_frame
from filter.strapdown import gyro_attitudes
from lio import GRAVITY_M_S2
from lio.config import NonNegativeInt, PositiveFloat, lio_config
from lio.data.sequence import Sequence
from lio.data.windows import WindowSamples
from lio.errors import LioError

__all__ = [
    "ZuptConfig",
    "StanceFn",
    "zupt_enabled",
    "stance_statistic",
    "detect_stance",
    "learned_stance_probability",
    "stance_mask",
    "label_counts",
]

StanceFn = Callable[[np.ndarray], np.ndarray]
"""Network-frame windows (B, 6, W) float32 -> stance probability per sample (B, W)."""

_DEG = math.pi / 180.0

#: W: samples per SHOE / ARED window (PyShoe's 5 at 200 Hz: 25 ms, shorter than a foot's stance).
WINDOW_SAMPLES = 5
#: The statistic's accelerometer normalisation [m/s^2]; ``threshold`` belongs to it (``T ~ 1 / sigma^2``).
SIGMA_ACC_M_S2 = 0.01
#: The statistic's gyro normalisation [rad/s] (0.1 deg/s); ``threshold`` belongs to it.
SIGMA_GYRO_RAD_S = 0.1 * _DEG


@lio_config
class ZuptConfig:
    """Zero-velocity detection and its measurement (YAML section ``zupt`` of ``ekf`` and ``smoother``)."""

    mode: Literal["auto", "on", "off"] = "auto"
    """``auto``: on for foot-mounted IMUs (:func:`zupt_enabled`); the EKF drops them from a run whose velocity
    measurements contradict them (:func:`filter.health.false_stance`)."""
    detector: Literal["shoe", "ared", "learned"] = "shoe"
    """``learned``: the stance head of the network the filter fuses (module docstring)."""
    threshold: PositiveFloat = 5.0e4
    """gamma: a window is still when its statistic is below this (depends on the two sigmas
    :data:`SIGMA_ACC_M_S2`, :data:`SIGMA_GYRO_RAD_S`). 5e4: the best of 1e4-1e5 for the EKF on the PyShoe
    validation trials (imu noise consumer x10)."""
    meas_sigma_m_s: PositiveFloat = 0.01
    """Noise of the zero-velocity measurement, per axis."""
    min_stance_samples: NonNegativeInt = 0
    """Stance runs shorter than this are dropped (0: keep all)."""
    erode_samples: NonNegativeInt = 0
    """Samples taken off both ends of every stance run, before ``min_stance_samples`` (0: none)."""
    stance_probability: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.5
    """``learned``: a sample is in stance when the network's probability is at least this."""


def zupt_enabled(seq: Sequence, cfg: ZuptConfig) -> bool:
    """Whether zero-velocity updates run on ``seq``: ``on`` / ``off``, or ``auto``: a foot-mounted IMU
    (attribute ``imu_mounting == "foot"``, or a PyShoe recording)."""
    if cfg.mode != "auto":
        return cfg.mode == "on"
    attrs = seq.attrs or {}
    return (
        str(attrs.get("imu_mounting", "")).lower() == "foot"
        or str(attrs.get("dataset", "")).lower() == "pyshoe"
        or str(seq.source).lower().startswith("pyshoe")
    )


def stance_statistic(
    gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, cfg: ZuptConfig, gravity_m_s2: float = GRAVITY_M_S2
) -> np.ndarray:
    """The detector statistic ``T`` (N - W + 1,) of every window ``k .. k + W - 1`` (module docstring)."""
    W = int(WINDOW_SAMPLES)
    gw = np.lib.stride_tricks.sliding_window_view(np.asarray(gyro_rad_s, float), W, axis=0)  # (M, 3, W)
    T = np.einsum("miw,miw->m", gw, gw) / (W * SIGMA_GYRO_RAD_S**2)
    if cfg.detector == "ared":
        return T
    aw = np.lib.stride_tricks.sliding_window_view(np.asarray(acc_m_s2, float), W, axis=0)
    a_bar = aw.mean(axis=2)
    u = a_bar / np.maximum(np.linalg.norm(a_bar, axis=1, keepdims=True), 1e-12)
    d = aw - gravity_m_s2 * u[:, :, None]
    return T + np.einsum("miw,miw->m", d, d) / (W * SIGMA_ACC_M_S2**2)


def detect_stance(
    imu: ImuStream, cfg: ZuptConfig, gravity_m_s2: float = GRAVITY_M_S2, stance_prob: np.ndarray | None = None
) -> np.ndarray:
    """(N,) bool: sample in stance (any still window holds it, no window holding it touches a gap); with
    ``detector: learned`` where ``stance_prob`` (N,) reaches ``stance_probability`` and not in a gap."""
    n, W = len(imu), int(WINDOW_SAMPLES)
    if cfg.detector == "learned":
        if stance_prob is None or np.shape(stance_prob) != (n,):
            raise LioError("the learned detector needs a stance probability per IMU sample", field="zupt.detector")
        return _clean_runs((np.asarray(stance_prob) >= cfg.stance_probability) & ~imu.gap, cfg)
    if n < W:
        return np.zeros(n, dtype=bool)
    T = stance_statistic(imu.gyro_rad_s, imu.acc_m_s2, cfg, gravity_m_s2)
    starts = np.arange(T.shape[0])
    still = (T < cfg.threshold) & (imu.gap_samples(starts, starts + W - 1) == 0)
    # sample k is held by the windows starting at k - W + 1 .. k
    padded = np.concatenate([np.zeros(W - 1, dtype=bool), still, np.zeros(W - 1, dtype=bool)])
    stance = np.asarray(np.lib.stride_tricks.sliding_window_view(padded, W).any(axis=1))[:n]
    return _clean_runs(stance & ~imu.gap, cfg)


def _clean_runs(stance: np.ndarray, cfg: ZuptConfig) -> np.ndarray:
    """``erode_samples`` off both ends of each stance run, then runs shorter than ``min_stance_samples`` dropped."""
    e = int(cfg.erode_samples)
    if e > 0:
        inside = np.concatenate([[0], np.cumsum(stance, dtype=np.int64)])
        lo = np.maximum(np.arange(stance.shape[0]) - e, 0)
        hi = np.minimum(np.arange(stance.shape[0]) + e + 1, stance.shape[0])
        stance = (inside[hi] - inside[lo]) == 2 * e + 1  # every sample within e is in stance
    if cfg.min_stance_samples > 1:
        stance = _drop_short_runs(stance, int(cfg.min_stance_samples))
    return stance


def learned_stance_probability(
    imu: ImuStream,
    k0: int,
    R0_wb: np.ndarray,
    b_g_rad_s: np.ndarray,
    stance_fn: StanceFn,
    W: int,
    input_frame: str = "network",
) -> np.ndarray:
    """(N,) stance probability from ``stance_fn`` (module docstring); 0 before ``k0`` and where no window fits."""
    n = len(imu)
    prob = np.zeros(n)
    if n - k0 < W:
        return prob
    R = gyro_attitudes(imu.omega_int[k0 : n - 1], imu.gyro_rad_s[k0:], imu.dt_s, R0_wb, b_g_rad_s)
    samples = WindowSamples.of(R, imu.gyro_rad_s[k0:], imu.acc_m_s2[k0:], input_frame)
    half = max(1, W // 2)
    starts = np.unique(np.append(np.arange(0, n - k0 - W + 1, half), n - k0 - W))
    p = np.asarray(stance_fn(samples.windows(starts, W)), dtype=float)
    if p.shape != (starts.shape[0], W):
        raise LioError(f"stance probabilities of shape {p.shape}, expected {(starts.shape[0], W)}", field="stance")
    k = np.arange(n - k0)
    i = _nearest_centre(k, starts + 0.5 * (W - 1))
    prob[k0:] = p[i, k - starts[i]]
    return prob


def _nearest_centre(k: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Per sample ``k``, the index of the nearest of the increasing ``centres`` (ties to the earlier)."""
    c = np.append(centres, np.inf)
    right = np.clip(np.searchsorted(centres, k), 1, centres.shape[0])
    return np.where(np.abs(k - c[right - 1]) <= np.abs(c[right] - k), right - 1, right)


def stance_mask(imu: ImuStream, cfg: ZuptConfig, gravity_m_s2: float, source: Any, x0: Any, W: int) -> np.ndarray:
    """:func:`detect_stance` for a filter with measurement ``source`` and initial state ``x0``
    (:class:`filter.frontend.InitialState`); the learned detector asks ``source.stance``."""
    if cfg.detector != "learned":
        return detect_stance(imu, cfg, gravity_m_s2)
    fn = getattr(source, "stance", None)
    if fn is None:
        raise LioError(
            "zupt detector 'learned' needs a network with a stance head (an IONext .ckpt trained with "
            "stance_head: true; .onnx / .pt2 exports carry the velocity only); this measurement source has none",
            field="zupt.detector",
        )
    prob = learned_stance_probability(imu, x0.k0, x0.R_wb, x0.b_g_rad_s, fn, W, window_frame(source))
    return detect_stance(imu, cfg, gravity_m_s2, prob)


def label_counts(stance: np.ndarray, labels: np.ndarray | None) -> dict[str, int]:
    """The detector against a recording's zero-velocity labels (``imu/stance``), per IMU sample:
    ``stance_samples`` detected, ``stance_label_samples`` labelled at rest, ``stance_label_hits`` both
    (precision = hits / detected, recall = hits / labelled); empty without labels of the same length."""
    if labels is None or np.shape(labels) != np.shape(stance):
        return {}
    return {
        "stance_samples": int(np.count_nonzero(stance)),
        "stance_label_samples": int(np.count_nonzero(labels)),
        "stance_label_hits": int(np.count_nonzero(stance & labels)),
    }


def _drop_short_runs(mask: np.ndarray, min_len: int) -> np.ndarray:
    """``mask`` with its true runs shorter than ``min_len`` cleared."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, stops = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
    lengths = stops - starts
    keep = np.zeros(mask.shape[0] + 1, dtype=np.int64)
    np.add.at(keep, starts[lengths >= min_len], 1)
    np.add.at(keep, stops[lengths >= min_len], -1)
    return np.cumsum(keep)[:-1] > 0
