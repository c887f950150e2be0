"""Synthetic pedestrians with exact ground truth: the embedded default data and the filter's test bed.

:func:`simulate_sequence` draws a walk (:mod:`lio.data.sim_motion`: speed-dependent cadence,
bounce, surge, sway, stops, turns, slopes and stairs; a handheld / pocket / bag device with its
own slow attitude drift and step-induced wobble), evaluates the exact angular rate and specific
force of the device from the truth splines, and corrupts them with an IMU error model
(:mod:`lio.data.imu_model`: white noise, Gauss-Markov bias instability, bias random walk,
turn-on bias, scale errors; grades ``phone``, ``consumer``, ``ideal``).

The returned :class:`~lio.data.sequence.Sequence` holds

* ``imu``: measured gyro / accelerometer at ``imu_rate_hz``, timestamps ``k / rate`` from 0;
* ``gt``: the device's (IMU's) true position, ``R_wb`` and velocity **at the IMU timestamps**;
* ``device_q_wb_xyzw``: a realistic on-device orientation estimate, like Android's game rotation
  vector: the truth times a small smooth tilt error (~0.3 deg) and a slowly drifting yaw error
  (constant drift ~N(0, 1 deg/min) plus a smooth wander of ~0.5 deg), world frame, zero at t = 0;
* ``attrs``: seed, placement(s), IMU grade and model, ``imu_noise`` (the model's white-noise densities
  and its bias random walk with the Gauss-Markov bias instability folded in:
  :attr:`~lio.data.imu_model.ImuErrorModel.gyro_bias_rw_equivalent_rad_s2_sqrthz`; not written when a
  density is 0, e.g. for the ``ideal`` grade), the true biases at start and end (and
  their turn-on parts and scale errors), the plan's segments, the person's gait parameters.

Determinism: one integer seed fixes everything. Inside, ``SeedSequence(seed)`` spawns separate
streams for the motion, the IMU errors and the device-orientation error, so the same seed with
another IMU grade or rate gives the same walk. :func:`simulate_dataset` derives sequence ``i``'s
seed from ``SeedSequence(seed, spawn_key=(i,))`` (stored in the file's ``seed`` attribute, so
``simulate_sequence(name, duration, that_seed)`` reproduces one file on its own).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lio import GRAVITY_M_S2
from lio.data.imu_model import (
    IMU_GRADES,
    ImuErrorModel,
    ImuErrors,
    allan_deviation,
    apply_imu_errors,
    get_imu_grade,
    sample_imu_errors,
)
from lio.data.sequence import IMU_NOISE_KEYS, GroundTruth, ImuData, Sequence
from lio.data.sim_motion import PLACEMENTS, MotionTruth, WalkPlan, build_motion, plan_walk
from lio.errors import LioError
from lio.geometry import normalize_quat_xyzw

__all__ = [
    "SIMULATOR_SOURCE",
    "ImuErrorModel",
    "IMU_GRADES",
    "PLACEMENTS",
    "SimTruth",
    "allan_deviation",
    "imu_noise_attr",
    "sequence_seed",
    "simulate_sequence",
    "simulate_sequence_with_truth",
    "simulate_dataset",
]

SIMULATOR_SOURCE = "lio simulator v1"
_G_M_S2 = GRAVITY_M_S2
_DEG = np.pi / 180.0


@dataclass(frozen=True)
class SimTruth:
    """Everything the canonical file cannot hold: for filter consistency tests and diagnostics."""

    plan: WalkPlan
    motion: MotionTruth  # exact truth at any time: motion.evaluate(t)
    errors: ImuErrors  # full true bias series, noise, turn-on biases, scale errors
    gyro_true_rad_s: np.ndarray  # (N, 3) noise-free angular rate
    acc_true_m_s2: np.ndarray  # (N, 3) noise-free specific force
    device_error_rotvec_w: np.ndarray  # (N, 3) world-frame error of device/q_xyzw: R_dev = Exp(e) R_true
    imu_model: ImuErrorModel
    grid: dict[str, np.ndarray]  # internal-grid signals (t, speed, cadence, gait, placement weights)


def sequence_seed(seed: int, index: int) -> int:
    """Seed of sequence ``index`` of a data set simulated with master ``seed`` (63-bit)."""
    state = np.random.SeedSequence(int(seed), spawn_key=(int(index),)).generate_state(1, dtype=np.uint64)[0]
    return int(state >> np.uint64(1))


#: Longest sequence simulated [s] (a day); longer ones are refused before any work.
MAX_DURATION_S = 24 * 3600.0
#: Peak memory of one simulated sequence (measured, with margin): per second of walk (the motion's
#: internal grid) and per IMU sample [bytes].
_BYTES_PER_S, _BYTES_PER_SAMPLE = 3.2e5, 520.0


def _available_memory_bytes() -> float | None:
    """``MemAvailable`` of /proc/meminfo (Linux), else ``None`` (unknown)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def _check_args(duration_s: float, seed: int, imu_rate_hz: float) -> None:
    if not np.isfinite(imu_rate_hz) or imu_rate_hz <= 0:
        raise LioError(f"must be positive, got {imu_rate_hz}", field="imu_rate_hz")
    if not np.isfinite(duration_s) or duration_s * imu_rate_hz < 2:
        raise LioError(f"must be finite and span at least 2 IMU samples, got {duration_s}", field="duration_s")
    if duration_s > MAX_DURATION_S:
        raise LioError(f"at most {MAX_DURATION_S:g} s (24 h) per sequence, got {duration_s:g}", field="duration_s")
    need = _BYTES_PER_S * duration_s + _BYTES_PER_SAMPLE * duration_s * imu_rate_hz
    free = _available_memory_bytes()
    if free is not None and need > free:
        raise LioError(
            f"{duration_s:g} s at {imu_rate_hz:g} Hz needs about {need / 1e9:.1f} GB of memory, "
            f"{free / 1e9:.1f} GB available: simulate shorter sequences",
            field="duration_s",
        )
    if int(seed) < 0:
        raise LioError(f"must be >= 0, got {seed}", field="seed")


def _device_orientation_error(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """World-frame rotation-vector error of a game-rotation-vector-like estimate, zero at t = 0."""
    from lio.data.sim_motion import _smooth_noise

    tilt = _smooth_noise(rng, t, 5.0, np.array([0.3, 0.3]) * _DEG, 2)
    drift_rate = rng.normal(0.0, 1.0 * _DEG / 60.0)
    yaw = drift_rate * t + _smooth_noise(rng, t, 30.0, 0.5 * _DEG, 1)[:, 0]
    e = np.concatenate([tilt, yaw[:, None]], axis=1)
    return e - e[0]


def imu_noise_attr(model: ImuErrorModel, grade_name: str) -> dict | None:
    """The canonical ``imu_noise`` attribute of ``model`` (module docstring), None if a density is 0."""
    densities = (
        model.gyro_noise_density_rad_s_sqrthz,
        model.acc_noise_density_m_s2_sqrthz,
        model.gyro_bias_rw_equivalent_rad_s2_sqrthz,
        model.acc_bias_rw_equivalent_m_s3_sqrthz,
    )
    if min(densities) <= 0.0:
        return None
    source = (
        f"{SIMULATOR_SOURCE}, grade {grade_name}: the exact white-noise densities; bias random walk "
        "sqrt(K^2 + 2 sigma_gm^2 / T_c) (the Gauss-Markov bias instability as a random walk over its "
        "correlation time T_c); turn-on biases and scale errors not included"
    )
    return {**dict(zip(IMU_NOISE_KEYS, map(float, densities), strict=True)), "source": source}


def _vec(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(x).ravel()]


def _time_in_kinds_s(plan: WalkPlan, duration_s: float) -> dict[str, float]:
    """Seconds of ``[0, duration_s]`` the plan spends in each segment kind."""
    return {
        k: float(
            sum(
                min(s.t1_s, duration_s) - max(s.t0_s, 0.0)
                for s in plan.segments
                if s.kind == k and s.t1_s > 0 and s.t0_s < duration_s
            )
        )
        for k in {s.kind for s in plan.segments}
    }


def _true_error_attrs(errors: ImuErrors) -> dict[str, list[float]]:
    """The true biases (start, end, mean), turn-on biases and scale errors as file attributes."""
    return {
        "true_gyro_bias_rad_s_start": _vec(errors.gyro_bias_rad_s[0]),
        "true_gyro_bias_rad_s_end": _vec(errors.gyro_bias_rad_s[-1]),
        "true_acc_bias_m_s2_start": _vec(errors.acc_bias_m_s2[0]),
        "true_acc_bias_m_s2_end": _vec(errors.acc_bias_m_s2[-1]),
        "true_gyro_bias_rad_s_mean": _vec(errors.gyro_bias_rad_s.mean(axis=0)),
        "true_acc_bias_m_s2_mean": _vec(errors.acc_bias_m_s2.mean(axis=0)),
        "true_gyro_turn_on_bias_rad_s": _vec(errors.gyro_turn_on_rad_s),
        "true_acc_turn_on_bias_m_s2": _vec(errors.acc_turn_on_m_s2),
        "true_gyro_scale_error": _vec(errors.gyro_scale),
        "true_acc_scale_error": _vec(errors.acc_scale),
    }


def _sequence_attrs(
    seed: int,
    grade_name: str,
    model: ImuErrorModel,
    plan: WalkPlan,
    errors: ImuErrors,
    duration_s: float,
    path_len_m: float,
) -> dict:
    """The ``attrs`` of a simulated sequence (module docstring)."""
    time_in = _time_in_kinds_s(plan, duration_s)
    changes = [[round(c.t0_s, 3), round(c.duration_s, 3), c.from_placement, c.to_placement] for c in plan.changes]
    attrs = {
        "seed": int(seed),
        "simulator": SIMULATOR_SOURCE,
        "imu_grade": grade_name,
        "imu_error_model": model.as_dict(),
        "gravity_m_s2": _G_M_S2,
        "device_placement": plan.initial_placement,
        "device_placements": plan.placements,
        "device_placement_changes": changes,  # [t0, duration, from, to]
        **_true_error_attrs(errors),
        "initial_rest_s": round(plan.rest_s, 3),
        "person": {k: round(v, 5) for k, v in plan.person.items()},
        "segments": [s.as_list() for s in plan.segments],  # [kind, t0, t1, speed, cadence, grade, curvature]
        "segment_columns": ["kind", "t0_s", "t1_s", "speed_m_s", "cadence_hz", "grade", "curvature_rad_m"],
        "time_standing_s": round(time_in.get("stand", 0.0), 3),
        "time_on_stairs_s": round(time_in.get("stairs", 0.0), 3),
        "n_turns": len(plan.turns),
        "path_length_m": round(path_len_m, 3),
        "device_orientation": "truth x smooth tilt error (~0.3 deg) x drifting yaw error (~1 deg/min), "
        "world frame, zero at t=0 (game-rotation-vector-like)",
    }
    noise = imu_noise_attr(model, grade_name)
    if noise is not None:
        attrs["imu_noise"] = noise
    return attrs


def simulate_sequence_with_truth(
    name: str, duration_s: float, seed: int, imu_grade: str | ImuErrorModel = "phone", imu_rate_hz: float = 200.0
) -> tuple[Sequence, SimTruth]:
    """Like :func:`simulate_sequence`, also returning the full :class:`SimTruth`."""
    _check_args(duration_s, seed, imu_rate_hz)
    model = get_imu_grade(imu_grade)
    grade_name = imu_grade if isinstance(imu_grade, str) else "custom"
    ss_motion, ss_imu, ss_dev = np.random.SeedSequence(int(seed)).spawn(3)
    rng_motion = np.random.default_rng(ss_motion)
    plan = plan_walk(rng_motion, float(duration_s))
    motion, grid = build_motion(plan, rng_motion, g_m_s2=_G_M_S2)

    n = int(round(duration_s * imu_rate_hz)) + 1
    t = np.arange(n) / float(imu_rate_hz)
    st = motion.evaluate(t)
    errors = sample_imu_errors(model, n, imu_rate_hz, np.random.default_rng(ss_imu))
    gyro, acc = apply_imu_errors(st["omega_b"], st["f_b"], errors)

    R_true = Rotation.from_matrix(st["R"])
    q_true = normalize_quat_xyzw(R_true.as_quat())
    dev_err = _device_orientation_error(np.random.default_rng(ss_dev), t)
    q_dev = normalize_quat_xyzw((Rotation.from_rotvec(dev_err) * R_true).as_quat())

    path_len = float(np.sum(np.linalg.norm(np.diff(st["p"], axis=0), axis=1)))
    attrs = _sequence_attrs(seed, grade_name, model, plan, errors, duration_s, path_len)
    notes = (
        f"simulated pedestrian, {duration_s:g} s, {plan.initial_placement}"
        + "".join(f" -> {c.to_placement}" for c in plan.changes)
        + f", {grade_name} IMU at {imu_rate_hz:g} Hz, {path_len:.0f} m walked, seed {int(seed)}"
    )
    seq = Sequence(
        name=name,
        imu=ImuData(t, gyro, acc),
        imu_rate_hz=float(imu_rate_hz),
        gt=GroundTruth(t.copy(), st["p"], q_true, st["v"]),
        device_q_wb_xyzw=q_dev,
        source=SIMULATOR_SOURCE,
        notes=notes,
        attrs=attrs,
    )
    truth = SimTruth(plan, motion, errors, st["omega_b"], st["f_b"], dev_err, model, grid)
    return seq, truth


def simulate_sequence(
    name: str, duration_s: float, seed: int, imu_grade: str | ImuErrorModel = "phone", imu_rate_hz: float = 200.0
) -> Sequence:
    """One simulated pedestrian sequence with exact ground truth (see the module docstring)."""
    return simulate_sequence_with_truth(name, duration_s, seed, imu_grade, imu_rate_hz)[0]


def simulate_dataset(
    out_dir: str | Path,
    n_sequences: int,
    duration_s: float,
    seed: int,
    imu_grade: str | ImuErrorModel = "phone",
    imu_rate_hz: float = 200.0,
    progress: bool = True,
) -> Path:
    """Write ``sim_000.h5 ...`` and a seeded 8:1:1 ``splits.json`` into the new folder ``out_dir``.

    The folder appears only when everything succeeded (:func:`lio.data.converters.write_dataset`);
    an existing non-empty folder is refused with :class:`LioError`.
    """
    from lio.data.converters import write_dataset
    from lio.data.splits import random_split

    if int(n_sequences) < 1:
        raise LioError(f"must be >= 1, got {n_sequences}", field="n_sequences")
    _check_args(duration_s, seed, imu_rate_hz)
    get_imu_grade(imu_grade)
    n = int(n_sequences)
    width = max(3, len(str(n - 1)))

    def sequences():
        for i in range(n):
            yield simulate_sequence(f"sim_{i:0{width}d}", duration_s, sequence_seed(seed, i), imu_grade, imu_rate_hz)

    def splits_fn(names):
        return random_split(names, seed=int(seed)), f"random 8:1:1, seed {int(seed)}"

    return write_dataset(out_dir, sequences(), splits_fn=splits_fn, total=n, progress=progress, desc="simulate")
