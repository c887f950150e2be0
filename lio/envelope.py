"""What a network was trained on (its motion envelope), and the runs that leave it.

A checkpoint carries the envelope of its training data (:class:`MotionEnvelope`, written at training).
Two ground-truth-free checks use it:

* :func:`recording_outside`: the recording's IMU is not the kind the network saw: the 99th percentile
  of ``|w|`` more than :data:`GYRO_FACTOR` times the training data's (a gyro scaled x10; a slower motion
  is no reason: PyShoe's slow shuffles reach 1/8 of its training data's), or the median ``|a|`` outside
  :data:`ACC_MEDIAN_RANGE` of the training data's (a recording that is not specific force on Earth: noise,
  wrong units).
* :func:`estimate_outside`: the estimate moves as no body of the training data did: its 1 s speed
  (99th percentile) above ``SPEED_FACTOR x`` the training data's plus :data:`SPEED_MARGIN_M_S`, or a height
  change over :data:`CLIMB_WINDOW_S` above ``CLIMB_FACTOR x`` the training data's largest plus
  :data:`CLIMB_MARGIN_M`.

Each returns the reasons (empty when inside). The thresholds are loose on purpose: a run is judged against
what its own network saw, and a recording of the same kind of motion must stay inside.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from lio.errors import LioError

#: The recording's 99th-percentile |w| may be at most this factor above the training data's.
GYRO_FACTOR = 4.0
#: The recording's median |a| over the training data's must lie in this range (PyShoe's running trials reach 2.1x
#: the median of its training split: a foot's impacts; a recording of noise or in g units falls below 0.5).
ACC_MEDIAN_RANGE = (0.5, 3.0)
#: An estimate's 99th-percentile 1 s speed may reach SPEED_FACTOR x the training data's + SPEED_MARGIN_M_S.
SPEED_FACTOR = 2.0
SPEED_MARGIN_M_S = 0.5
#: Window [s] of the height-change check, and its factor and margin [m] over the training data's largest.
CLIMB_WINDOW_S = 10.0
CLIMB_FACTOR = 2.0
CLIMB_MARGIN_M = 1.0


@dataclass(frozen=True)
class MotionEnvelope:
    """The training data's IMU and motion statistics (all from ground truth and the raw IMU)."""

    gyro_p99_rad_s: float  # 99th percentile of |w|
    acc_median_m_s2: float  # median of |a| (specific force: about g for any body on Earth)
    speed_p99_m_s: float  # 99th percentile of the 1 s mean speed (ground truth)
    climb_max_m: float  # largest |z(t + CLIMB_WINDOW_S) - z(t)| (ground truth)

    def to_json(self) -> dict[str, float]:
        return {k: round(float(v), 6) for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, doc: Any) -> MotionEnvelope | None:
        """The envelope a checkpoint recorded, or None (older checkpoints; anything malformed)."""
        if not isinstance(doc, dict):
            return None
        try:
            values = {k: float(doc[k]) for k in cls.__dataclass_fields__}
        except (KeyError, TypeError, ValueError):
            return None
        return cls(**values) if all(np.isfinite(v) and v >= 0 for v in values.values()) else None


def _speeds_and_climbs(t_s: np.ndarray, p_w_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """1 s mean speeds |p(t+1) - p(t)| and |z(t + CLIMB_WINDOW_S) - z(t)| on a 0.1 s grid of ``p(t)``."""
    t_s, p_w_m = np.asarray(t_s, float), np.asarray(p_w_m, float)
    ok = np.all(np.isfinite(p_w_m), axis=1)
    t_s, p_w_m = t_s[ok], p_w_m[ok]
    if t_s.size < 2 or t_s[-1] - t_s[0] < 1.0:
        return np.zeros(0), np.zeros(0)
    grid = np.arange(t_s[0], t_s[-1] + 1e-9, 0.1)
    p = np.stack([np.interp(grid, t_s, p_w_m[:, i]) for i in range(3)], axis=1)
    speed = np.linalg.norm(p[10:] - p[:-10], axis=1)
    n = int(round(CLIMB_WINDOW_S / 0.1))
    climb = np.abs(p[n:, 2] - p[:-n, 2]) if p.shape[0] > n else np.abs(p[-1:, 2] - p[:1, 2])
    return speed, climb


def motion_envelope(
    recordings: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
) -> MotionEnvelope:
    """The envelope of ``(gyro (N, 3) rad/s, acc (N, 3) m/s^2, t_gt (M,) s, p_gt (M, 3) m)`` recordings."""
    if not recordings:
        raise LioError("no recordings to take a motion envelope of", field="envelope")
    w = np.concatenate([np.linalg.norm(g, axis=1) for g, _, _, _ in recordings])
    a = np.concatenate([np.linalg.norm(x, axis=1) for _, x, _, _ in recordings])
    moves = [_speeds_and_climbs(t, p) for _, _, t, p in recordings]
    speed = np.concatenate([s for s, _ in moves])
    climb = np.concatenate([c for _, c in moves])
    return MotionEnvelope(
        gyro_p99_rad_s=float(np.percentile(w, 99)),
        acc_median_m_s2=float(np.median(a)),
        speed_p99_m_s=float(np.percentile(speed, 99)) if speed.size else 0.0,
        climb_max_m=float(climb.max()) if climb.size else 0.0,
    )


def recording_outside(env: MotionEnvelope, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray) -> list[str]:
    """Why a recording's raw IMU is not the kind the network was trained on (empty: it is)."""
    reasons = []
    w99 = float(np.percentile(np.linalg.norm(gyro_rad_s, axis=1), 99))
    if env.gyro_p99_rad_s > 0 and w99 > env.gyro_p99_rad_s * GYRO_FACTOR:
        reasons.append(
            f"the gyroscope's 99th-percentile |w| is {w99:.3g} rad/s, the training data's {env.gyro_p99_rad_s:.3g}"
        )
    a50 = float(np.median(np.linalg.norm(acc_m_s2, axis=1)))
    lo, hi = ACC_MEDIAN_RANGE
    if env.acc_median_m_s2 > 0 and not lo * env.acc_median_m_s2 <= a50 <= hi * env.acc_median_m_s2:
        reasons.append(
            f"the accelerometer's median |a| is {a50:.3g} m/s^2, the training data's {env.acc_median_m_s2:.3g}"
        )
    return reasons


def estimate_outside(env: MotionEnvelope, t_s: np.ndarray, p_w_m: np.ndarray) -> list[str]:
    """Why an estimated trajectory moves as nothing in the training data did (empty: it does not)."""
    speed, climb = _speeds_and_climbs(t_s, p_w_m)
    reasons = []
    limit = SPEED_FACTOR * env.speed_p99_m_s + SPEED_MARGIN_M_S
    if speed.size and (v99 := float(np.percentile(speed, 99))) > limit:
        reasons.append(f"its 1 s speed reaches {v99:.3g} m/s (99th percentile), above {limit:.3g} for this network")
    limit = CLIMB_FACTOR * env.climb_max_m + CLIMB_MARGIN_M
    if climb.size and (dz := float(climb.max())) > limit:
        reasons.append(
            f"its height changes {dz:.3g} m within {CLIMB_WINDOW_S:g} s, above {limit:.3g} m for this network"
        )
    return reasons
