"""TUM-VI (Schubert et al., IROS 2018) in the ASL layout that EuRoC uses: read by the EuRoC converter.

Source layout: ``dataset-<name>/mav0/imu0/data.csv`` (Bosch BMI160, ~200 Hz, EuRoC's columns) and
``mav0/state_groundtruth_estimate0/data.csv`` (8 columns: the IMU's pose from motion capture at
~120 Hz, scalar-first quaternion; no velocity, derived as for EuRoC). Everything else is
:func:`lio.data.converters.euroc.load_asl`: nanosecond time, ``wxyz`` -> ``xyzw``, the gravity
check, velocity by finite differences.

The motion capture starts a few milliseconds after the IMU (recorded in ``gt_starts_after_imu_s``):
the IMU is trimmed to the ground-truth span (the seconds cut at each end in the notes and
``imu_trimmed_s``), so every estimator, the smoother included, starts on covered IMU samples. Its
jitter of a few millimetres inflates a path length measured on the raw samples. Sensor noise: the
BMI160's densities of the TUM-VI calibration in ``imu_noise``. Names: the sequence folder
(``dataset-room1_512``); no official lists (seeded 8:1:1).
"""

from __future__ import annotations

from pathlib import Path

from lio.data.converters.euroc import AslDataset, discover, load_asl
from lio.data.sequence import Sequence

__all__ = ["DESCRIPTION", "TUMVI", "discover", "load", "official_splits"]

DESCRIPTION = "TUM-VI in the ASL layout: <SEQ>/mav0/imu0 + state_groundtruth_estimate0 (mocap, 8 columns)"

TUMVI = AslDataset(
    "tumvi",
    "TUM-VI",
    "BMI160",
    "TUM-VI IMU frame (BMI160), as recorded",
    "TUM-VI motion-capture frame (z up, gravity-aligned)",
    attrs={
        "gt_start_note": "the TUM-VI motion capture starts a few ms after the IMU; "
        "the IMU is trimmed to the ground-truth span (crop further as needed)"
    },
)


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    return load_asl(name, path, imu_rate_hz, TUMVI)


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    """TUM-VI's room sequences come without inertial-odometry lists: None (seeded 8:1:1)."""
    return None
