"""EuRoC MAV in the ASL layout (ETH ASL; Burri et al., IJRR 2016).

Source layout::

    <SEQ>/mav0/imu0/data.csv                         #timestamp [ns], w_RS_S_xyz [rad/s], a_RS_S_xyz [m/s^2]
    <SEQ>/mav0/state_groundtruth_estimate0/data.csv  either 17 columns (original):
        #timestamp [ns], p_RS_R_xyz [m], q_RS_wxyz, v_RS_R_xyz [m/s], b_w_RS_S_xyz [rad/s], b_a_RS_S_xyz [m/s^2]
      or only 8 columns at any rate (e.g. 20 Hz, derived from camera-frame ground truth):
        #timestamp [ns], p_RS_R_xyz [m], q_RS_wxyz

What the converter does:

* time: integer nanoseconds -> float64 seconds (``ns * 1e-9``, absolute EuRoC clock, so TUM
  files stay comparable with other EuRoC tools); strictly increasing or an error;
* frames: the IMU (S) is the body; the ground truth is the pose of S in the world R, which is
  already z-up and gravity-aligned (checked per sequence: the accelerometer rotated by the
  ground-truth orientation averages about +9.8 m/s^2 on z, else an error);
* quaternion order: the file is scalar-first ``w, x, y, z`` -> stored ``x, y, z, w``;
* the IMU is trimmed to the ground-truth time span (samples before the first / after the last
  pose have no truth; the seconds cut at each end are in the notes and ``imu_trimmed_s``, and more than
  ``WARN_TRIM_S`` = 5 s cut in all is also a warning naming the sequence and the fraction dropped), and the
  ground truth keeps the samples that cover the resampled IMU, so every estimator can start at the
  first IMU sample;
* velocity: taken from the 17-column file; with the 8-column file it is derived from the
  positions by second-order finite differences on the (possibly non-uniform) pose timestamps
  (``numpy.gradient``: central three-point formula inside, one-sided at the ends). At 20 Hz
  the truncation error is ``h^2/6 * |p'''|`` ~ 0.4 mm/s per m/s^3 of jerk and position noise of
  1 mm gives ~1.4 cm/s; recorded in ``gt_velocity_source``;
* the 17-column file's estimator biases are not part of the canonical schema; their means are
  recorded in attributes (``gt_gyro_bias_mean_rad_s``, ``gt_acc_bias_mean_m_s2``);
* V1_01_easy: its original ground-truth orientation is suspected to be off (AirIO uses a
  recalibrated one); the sequence is converted as is and flagged in ``gt_orientation_warning``;
* sensor noise: the ADIS16448's densities from EuRoC's Kalibr ``sensor.yaml`` in ``imu_noise``
  (:mod:`lio.data.sensors`);
* names: the sequence folder (``MH_03_medium``...). No official lists -> seeded 8:1:1 split.

The TUM-VI converter (:mod:`lio.data.converters.tumvi`) reads the same layout with :func:`load_asl`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lio.data.converters.common import (
    build_sequence,
    check_world_gravity,
    read_numeric_csv,
    require_file,
    trim_to_span,
)
from lio.data.sensors import imu_noise_attr
from lio.data.sequence import Sequence, check_time
from lio.errors import LioError, warn
from lio.geometry import interpolate_rotations, normalize_quat_xyzw, quat_wxyz_to_xyzw

DESCRIPTION = "EuRoC MAV / ASL layout: <SEQ>/mav0/imu0 + state_groundtruth_estimate0 (17 or 8 columns)"

IMU_REL = Path("mav0") / "imu0" / "data.csv"
GT_REL = Path("mav0") / "state_groundtruth_estimate0" / "data.csv"
GT_COLS = (8, 17)
#: At least this much IMU data must overlap the ground truth [s].
MIN_OVERLAP_S = 1.0
#: Trimming the IMU to the ground truth's span warns when it drops more than this many seconds in all
#: (EuRoC's own recordings drop 0.9 to 3.5 s, TUM-VI's room sequences under 0.1 s).
WARN_TRIM_S = 5.0
SUSPECT_ORIENTATION = {
    "V1_01_easy": "original ground-truth orientation of V1_01_easy is suspected to be off "
    "(AirIO uses a recalibrated one); treat orientation-based results on it with care"
}


@dataclass(frozen=True)
class AslDataset:
    """What differs between data sets in the ASL layout: names, the sensor, extra facts."""

    key: str  # "euroc"
    title: str  # "EuRoC"
    sensor: str  # a key of lio.data.sensors.SENSOR_NOISE
    imu_frame: str
    world_frame: str
    suspect_orientation: dict[str, str] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)


EUROC = AslDataset(
    "euroc",
    "EuRoC",
    "ADIS16448",
    "EuRoC IMU frame S (ADIS16448), as recorded",
    "EuRoC ground-truth frame R (z up, gravity-aligned)",
    SUSPECT_ORIENTATION,
)


def _seq_root(p: Path) -> Path | None:
    """The sequence folder for ``p`` = a sequence folder or its ``mav0``; None otherwise."""
    if (p / "mav0").is_dir():
        return p
    if p.name == "mav0" and p.is_dir():
        return p.parent
    return None


def discover(src: Path) -> list[tuple[str, Path]]:
    """``src`` is one sequence folder (containing ``mav0/``), its ``mav0`` folder, or a folder of sequences."""
    src = Path(src)
    if src.is_file():
        raise LioError("expected a sequence folder (with mav0/) or a folder of sequences, got a file", path=src)
    root = _seq_root(src)
    if root is not None:
        return [(root.name, root)]
    items = [(d.name, d) for d in sorted(src.iterdir()) if d.is_dir() and (d / "mav0").is_dir()]
    if not items:
        raise LioError("no sequence in the ASL layout (<SEQ>/mav0/) found", path=src)
    return items


def _gravity_check(t_imu, acc, t_gt, q_xyzw, path: Path) -> np.ndarray:
    """Mean of ``R_wb(t) acc(t)`` over the IMU, checked to point up at about g."""
    f_w = np.mean(interpolate_rotations(t_imu, t_gt, q_xyzw).apply(acc), axis=0)
    what = "accelerometer rotated by the ground-truth orientation"
    return check_world_gravity(f_w, path=path, field="q_RS", what=what)


def warn_large_trim(name: str, t_imu: np.ndarray, cut_start_s: float, cut_end_s: float, path: Path) -> None:
    """A :class:`~lio.errors.LioWarning` when the trim to the ground truth's span drops more than
    ``WARN_TRIM_S`` seconds of the recording ``t_imu`` (all its samples): a ground truth that covers a
    sliver of it would otherwise leave the IMU's bulk out silently (only ``notes`` would say so)."""
    dropped = cut_start_s + cut_end_s
    total = float(t_imu[-1] - t_imu[0])
    frac = dropped / total if total > 0 else 0.0
    if dropped > WARN_TRIM_S:
        warn(
            f"the ground truth covers {total - dropped:.1f} s of the {total:.1f} s IMU recording: "
            f"{dropped:.1f} s ({100 * frac:.0f} %) of the IMU dropped ({cut_start_s:.1f} s at the start, "
            f"{cut_end_s:.1f} s at the end)",
            path=f"{name} ({path})",
        )


def derive_velocity(t_s: np.ndarray, p_m: np.ndarray) -> np.ndarray:
    """Velocity from positions: second-order finite differences on non-uniform times."""
    if t_s.shape[0] < 3:
        return np.gradient(p_m, t_s, axis=0, edge_order=1)
    return np.gradient(p_m, t_s, axis=0, edge_order=2)


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    return load_asl(name, path, imu_rate_hz, EUROC)


def load_asl(name: str, path: Path, imu_rate_hz: float, ds: AslDataset) -> Sequence:
    """One sequence in the ASL layout (module docstring) of data set ``ds``."""
    path = Path(path)
    imu_csv = require_file(path / IMU_REL)
    gt_csv = require_file(path / GT_REL)
    imu = read_numeric_csv(imu_csv, min_cols=7, exact_cols=7)
    gt = read_numeric_csv(gt_csv, min_cols=8)
    if gt.shape[1] not in GT_COLS:
        raise LioError(f"{gt.shape[1]} columns, expected 8 (t, p, q) or 17 (t, p, q, v, b_w, b_a)", path=gt_csv)
    t_imu = check_time(imu[:, 0] * 1e-9, "#timestamp [ns]", str(imu_csv))
    t_gt = check_time(gt[:, 0] * 1e-9, "#timestamp [ns]", str(gt_csv))
    try:
        q = normalize_quat_xyzw(quat_wxyz_to_xyzw(gt[:, 4:8]), where="q_RS_wxyz")
    except LioError as exc:
        raise LioError(str(exc), path=gt_csv) from None
    keep, cut_start_s, cut_end_s = trim_to_span(t_imu, t_gt)
    if keep.sum() < 2 or t_imu[keep][-1] - t_imu[keep][0] < MIN_OVERLAP_S:
        raise LioError(
            f"IMU [{t_imu[0]:.3f}, {t_imu[-1]:.3f}] s and ground truth [{t_gt[0]:.3f}, {t_gt[-1]:.3f}] s "
            f"overlap by less than {MIN_OVERLAP_S} s",
            path=gt_csv,
        )
    warn_large_trim(name, t_imu, cut_start_s, cut_end_s, gt_csv)
    t_imu_all0 = t_imu[0]
    t_imu, gyro, acc = t_imu[keep], imu[keep, 1:4], imu[keep, 4:7]
    f_w = _gravity_check(t_imu, acc, t_gt, q, gt_csv)
    p = gt[:, 1:4]
    attrs: dict = {
        "dataset": ds.key,
        "time_unit_read": "ns",
        "quaternion_order_read": "wxyz (q_RS_w, q_RS_x, q_RS_y, q_RS_z)",
        "imu_frame": ds.imu_frame,
        "world_frame": ds.world_frame,
        "gt_columns": int(gt.shape[1]),
        "gt_rate_hz": round(float(1.0 / np.median(np.diff(t_gt))), 3),
        "imu_cropped_to_gt_span": True,
        "imu_trimmed_s": [round(cut_start_s, 6), round(cut_end_s, 6)],
        "gt_starts_after_imu_s": round(float(t_gt[0] - t_imu_all0), 6),
        "mean_world_specific_force_m_s2": np.round(f_w, 4).tolist(),
        "imu_noise": imu_noise_attr(ds.sensor),
        **ds.attrs,
    }
    if gt.shape[1] == 17:
        v = gt[:, 8:11]
        attrs["gt_velocity_source"] = "v_RS_R from the 17-column ground-truth file"
        attrs["gt_gyro_bias_mean_rad_s"] = np.round(gt[:, 11:14].mean(axis=0), 6).tolist()
        attrs["gt_acc_bias_mean_m_s2"] = np.round(gt[:, 14:17].mean(axis=0), 6).tolist()
    else:
        v = derive_velocity(t_gt, p)
        attrs["gt_velocity_source"] = (
            "derived: second-order finite differences of p_RS_R on the ground-truth timestamps (numpy.gradient)"
        )
    gaps = np.diff(t_gt) > 3.0 * np.median(np.diff(t_gt))
    if np.any(gaps):
        attrs["gt_gaps_s"] = [[float(t_gt[i]), float(t_gt[i + 1])] for i in np.nonzero(gaps)[0]]
    warning = ds.suspect_orientation.get(name)
    if warning:
        attrs["gt_orientation_warning"] = warning
    return build_sequence(
        name,
        source=f"{ds.key}:{path}",
        imu_rate_hz=imu_rate_hz,
        t_imu_s=t_imu,
        gyro_rad_s=gyro,
        acc_m_s2=acc,
        gt_t_s=t_gt,
        gt_p_w_m=p,
        gt_q_wb_xyzw=q,
        gt_v_w_m_s=v,
        notes=f"{ds.title} {name}; ground truth {gt.shape[1]} columns; IMU trimmed to the ground-truth span: "
        f"{cut_start_s:.3f} s cut at the start, {cut_end_s:.3f} s at the end." + (" " + warning if warning else ""),
        attrs=attrs,
        path=imu_csv,
    )


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    """EuRoC has no official inertial-odometry lists: None (the driver makes a seeded 8:1:1 split)."""
    return None
