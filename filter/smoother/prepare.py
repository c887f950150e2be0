"""Preparation of a sequence for the smoother: the IMU stream, the initial state (with the gyro-bias
prior of an initial rest), the keyframes, the gap policy per keyframe interval, the stance keyframes,
and the gyro-integrated attitudes."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from filter.frontend import ImuStream, InitialState, initial_state, mask_runs, prepare_imu
from filter.rest import RestDetection, initial_rest_samples
from filter.smoother.config import SmootherConfig
from filter.strapdown import gyro_attitudes
from filter.zupt import label_counts, stance_mask, zupt_enabled
from lio.data.sequence import Sequence
from lio.errors import LioError

#: Gyro-bias prior over a detected initial rest of D s: sigma = this x N_g / sqrt(D) (white noise of
#: density N_g averaged over D s, with a margin of 2); not the front end's ``sqrt(N_g^2 / D + (1e-4)^2)``,
#: whose 1e-4 rad/s floor is loose for a good gyro.
REST_GYRO_BIAS_SIGMA_FACTOR = 2.0


@dataclass
class _Prepared:
    """A sequence prepared for the smoother: the IMU on its grid, ``K`` keyframes and the initial state."""

    imu: ImuStream
    kf: np.ndarray  # keyframe grid indices
    interval_kind: np.ndarray  # per keyframe interval: 0 ok, 1 bridged gap (inflated), 2 broken chain
    interval_gap_s: np.ndarray  # per interval: duration of its steps next to gap samples
    st: InitialState
    counters: dict[str, int]
    warnings: list[str]
    stance_kf: np.ndarray  # (K,) bool: keyframe in stance (zero-velocity factor)

    @property
    def t_kf(self) -> np.ndarray:
        return self.imu.t_s[self.kf]

    @property
    def bias_g0_sigma(self) -> float:
        """The largest gyro-bias prior sigma."""
        return float(math.sqrt(np.max(np.diag(self.st.P)[9:12])))


def _prepare(seq: Sequence, cfg: SmootherConfig, init: str, source: Any = None) -> _Prepared:
    """The IMU stream, the initial state, the keyframes, the gap policy per keyframe interval and the
    stance keyframes (``source`` may feed a learned stance detector)."""
    imu = prepare_imu(seq, cfg.imu)
    st = initial_state(seq, imu, init, cfg.init, cfg.imu)
    st = _rest_gyro_bias(imu, st, cfg)
    if imu.t_s[-1] - st.t_s < cfg.window_s + cfg.keyframe_dt_s:
        raise LioError(
            f"sequence of {imu.t_s[-1] - st.t_s:.2f} s is shorter than one network window", path=seq.name, field="imu/t"
        )
    kf = _keyframes(imu, st.k0, cfg)
    kind, gap_s, n_bridged, n_broken = _gap_intervals(imu, kf, cfg)
    counters, warnings = _report(imu, st, init, n_bridged, n_broken, gap_s, cfg)
    stance = np.zeros(kf.shape[0], dtype=bool)
    if zupt_enabled(seq, cfg.zupt):
        W = int(round(cfg.window_s / imu.dt_s))
        full = stance_mask(imu, cfg.zupt, cfg.imu.gravity_m_s2, source, st, W)
        counters.update(label_counts(full, seq.stance_labels))
        stance = full[kf]
    counters["zupt_factors"] = int(np.count_nonzero(stance))
    return _Prepared(imu, kf, kind, gap_s, st, counters, warnings, stance)


def _rest_gyro_bias(imu: ImuStream, st: InitialState, cfg: SmootherConfig) -> InitialState:
    """The gyro-bias prior over a detected initial rest of ``D`` s (every init method): ``b_g`` = the mean
    gyro over the rest, ``sigma = REST_GYRO_BIAS_SIGMA_FACTOR x N_g / sqrt(D)`` in ``[1e-5,
    init.sigma_b_g_rad_s]``; records the rest in ``info``."""
    m = int(np.argmax(imu.gap)) if imu.gap.any() else len(imu)  # a rest ends at the first gap
    n = initial_rest_samples(imu.t_s[:m], imu.gyro_rad_s[:m], imu.acc_m_s2[:m], cfg.rest_detection)
    info = {**st.info, "rest_s": n * imu.dt_s, "rest_detected": n > 0}
    if n == 0 or not cfg.init.bias_from_rest:
        return dataclasses.replace(st, info=info)
    sigma = REST_GYRO_BIAS_SIGMA_FACTOR * imu.noise.gyro_noise_density_rad_s_sqrthz / math.sqrt(n * imu.dt_s)
    sigma = min(max(sigma, 1e-5), cfg.init.sigma_b_g_rad_s)
    P = st.P.copy()
    P[9:12, :] = 0.0
    P[:, 9:12] = 0.0
    P[9:12, 9:12] = np.eye(3) * sigma**2
    return dataclasses.replace(st, b_g_rad_s=imu.gyro_rad_s[:n].mean(axis=0), P=P, info=info)


def _keyframes(imu: ImuStream, k0: int, cfg: SmootherConfig) -> np.ndarray:
    """Grid indices ``k0 + round(k * keyframe_dt_s * rate)`` up to the last sample."""
    step = cfg.keyframe_dt_s * imu.imu_rate_hz
    n = int(math.floor((len(imu) - 1 - k0) / step + 1e-6)) + 1
    return np.unique(k0 + np.rint(np.arange(n) * step).astype(np.int64))


def _gap_intervals(imu: ImuStream, kf: np.ndarray, cfg: SmootherConfig) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Per keyframe interval: kind (0 ok, 1 bridged, 2 broken) and the duration of its steps next to
    gap samples; and the numbers of bridged and of chain-breaking gaps.

    A gap run of samples ``s .. e-1`` lasts ``(e - s + 1) dt`` (good sample to good sample) and makes
    the steps ``s-1 .. e-1`` invented; interval k holds the steps ``kf[k] .. kf[k+1] - 1``."""
    kind = np.zeros(kf.shape[0] - 1, dtype=int)
    gap_s = np.zeros(kf.shape[0] - 1)
    n_bridged = n_broken = 0
    for s, e in zip(*mask_runs(imu.gap), strict=True):
        first, last = s - 1, e - 1  # invented steps
        if last < kf[0] or first >= kf[-1]:
            continue
        broken = (e - s + 1) * imu.dt_s > cfg.max_gap_s
        n_broken += int(broken)
        n_bridged += int(not broken)
        k_a = max(0, int(np.searchsorted(kf, first, side="right")) - 1)
        k_b = min(kf.shape[0] - 2, int(np.searchsorted(kf, last, side="right")) - 1)
        for k in range(k_a, k_b + 1):
            steps = min(last, kf[k + 1] - 1) - max(first, kf[k]) + 1
            gap_s[k] += steps * imu.dt_s
            kind[k] = max(kind[k], 2 if broken else 1)
    return kind, gap_s, n_bridged, n_broken


def _report(
    imu: ImuStream, st: InitialState, init: str, n_bridged: int, n_broken: int, gap_s: np.ndarray, cfg: SmootherConfig
) -> tuple[dict[str, int], list[str]]:
    """Counters and warnings of the preparation."""
    c = imu.counters
    counters = dict(c)
    counters["imu_bad_samples"] = c["imu_nonfinite"] + c["imu_flagged_gap"]
    counters["imu_gaps_inflated"] = n_bridged
    counters["imu_gaps_broken"] = n_broken
    counters["initial_rest_detected"] = int(bool(st.info.get("rest_detected", False)))
    counters["initial_rest_ms"] = int(round(1000 * st.info.get("rest_s", 0.0))) if st.info.get("rest_detected") else 0
    warnings = []
    if counters["imu_bad_samples"]:
        warnings.append(
            f"{c['imu_nonfinite']} non-finite and {c['imu_flagged_gap']} gap-flagged IMU samples "
            f"({c['imu_interpolated']} grid samples interpolated, {c['imu_gap_samples']} in gaps)"
        )
    if n_bridged or n_broken:
        warnings.append(
            f"IMU gaps: {n_bridged} bridged with inflated noise, {n_broken} broke the IMU chain "
            f"(longest part in one keyframe interval {gap_s.max():.3f} s)"
        )
    if init == "static" and not st.info.get("rest_detected", True):
        warnings.append(f"static init: the first {RestDetection.min_s:g} s do not look like rest; levelling may be off")
    return counters, warnings


def _attitudes(imu: ImuStream, a: int, b: int, R_a: np.ndarray, b_g: np.ndarray) -> np.ndarray:
    """``R_wb`` (b - a + 1, 3, 3) at grid samples ``a .. b`` from ``R_a`` at ``a``: ``R_{k+1} = R_k Exp(phi_k)``
    with strapdown's step rotation vectors (cubic rule + coning), gyro bias (3,) or per step (b - a, 3)."""
    return gyro_attitudes(imu.omega_int[a:b], imu.gyro_rad_s[a : b + 1], imu.dt_s, R_a, b_g)


def _sample_orientations(
    prep: _Prepared, R_kf: np.ndarray | None = None, bg_kf: np.ndarray | None = None
) -> np.ndarray:
    """R_wb (N, 3, 3) at every grid sample by gyro integration from the first keyframe: from the
    initial state with its gyro bias (``R_kf is None``), or restarted at each keyframe's orientation
    with its gyro bias. Samples before the first keyframe hold its orientation."""
    imu, kf = prep.imu, prep.kf
    k0, N = int(kf[0]), len(imu)
    R = np.empty((N, 3, 3))
    if R_kf is None:
        R[k0:] = _attitudes(imu, k0, N - 1, prep.st.R_wb, prep.st.b_g_rad_s)
    else:
        assert bg_kf is not None
        seg = np.clip(np.searchsorted(kf, np.arange(k0, N - 1), side="right") - 1, 0, kf.shape[0] - 1)
        P = _attitudes(imu, k0, N - 1, np.eye(3), bg_kf[seg])
        seg_n = np.clip(np.searchsorted(kf, np.arange(k0, N), side="right") - 1, 0, kf.shape[0] - 1)
        R[k0:] = R_kf[seg_n] @ np.swapaxes(P[kf[seg_n] - k0], 1, 2) @ P
    R[:k0] = R[k0]
    return R
