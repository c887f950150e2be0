"""IMUNet data set: ``<Indoor|Outdoor>_Subject_k_<dev>_n/processed/data.csv`` (Zeinali et al., 2024).

The files have RIDI's columns and are read by RIDI's reader (:func:`ridi.load_ridi_csv`, one
place): ``time`` ns, body-frame ``gyro`` / ``acce``, ``pos`` (z-up), ``ori`` and ``rv`` scalar
first. The device is the second-to-last token of the folder name (some folders are spelled
``Subjetc``; names are kept as they are):

* ``Tango`` phones (RIDI's method): ``ori`` is the Tango VIO orientation ``R_wb`` — used as is;
* ``S10`` / ``S21`` / ``Xiaomi`` (ARCore): the data set already mapped the ARCore position
  y-up -> z-up, ``(x, y, z) -> (x, -z, y)``, but left ``ori`` as the ARCore *camera* pose in the
  y-up world. We use ``R_wb = Rx(+90 deg) * ori * Rz(+90 deg)``: the same y-up -> z-up world
  rotation the position got, and the constant camera -> Android-sensor rotation. This is the
  convention the third-party IPB IMUNet card established from gravity and hand-eye checks
  (not an official calibration); the gravity check below confirms it per sequence.
* another device name: whichever of the two conventions passes the gravity check.

Every sequence is gravity-checked (``gravity_check_deg``): the mean of ``R_wb @ acc`` must
point within 30 deg of +z, else :class:`LioError` — this catches a wrong convention.
``device/q_xyzw`` is the game rotation vector aligned to that ``R_wb`` at the first row.

Official splits: ``list_train.txt`` / ``list_test.txt`` shipped with the data (the GitHub lists
use stale names); no val list, so val = seeded 10 % of train (seed 0). Sequences in neither
list are converted but left out of all three splits.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lio.data.converters import ridi
from lio.data.converters._phone import official_from_lists, read_list, safe_name
from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import Rotation

DESCRIPTION = "IMUNet: <Indoor|Outdoor>_Subject_k_<dev>_n/processed/data.csv (RIDI columns; Tango or ARCore poses)"

TRAIN_LIST = "list_train.txt"
TEST_LIST = "list_test.txt"
VAL_LIST = "list_val.txt"

TANGO_DEVICES = {"tango"}
ARCORE_DEVICES = {"s10", "s21", "xiaomi"}

_RX90 = Rotation.from_euler("x", 90, degrees=True)
_RZ90 = Rotation.from_euler("z", 90, degrees=True)


def arcore_to_body(r_ori: Rotation) -> Rotation:
    """ARCore camera pose in the y-up world -> Android body pose in the z-up world."""
    return _RX90 * r_ori * _RZ90


def device_of(folder_name: str) -> str:
    parts = folder_name.split("_")
    return parts[-2].lower() if len(parts) >= 2 else ""


def discover(src: Path) -> list[tuple[str, Path]]:
    return ridi.find_sequences(Path(src), what="IMUNet")


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    path = Path(path)
    csv = path / "processed" / "data.csv"
    dev = device_of(path.name)
    common: dict[str, Any] = dict(source=f"imunet:{path}")
    tango: dict[str, Any] = dict(
        gt_rotation=None,
        notes="IMUNet: Tango phone, Tango VIO pose (RIDI method).",
        attrs={"imunet_device": dev or "unknown", "gt_convention": "tango: ori is R_wb"},
    )
    arcore: dict[str, Any] = dict(
        gt_rotation=arcore_to_body,
        notes="IMUNet: ARCore phone; gt orientation = Rx(90) * ori * Rz(90) (y-up camera pose -> "
        "z-up Android body), position as published (already z-up).",
        attrs={"imunet_device": dev or "unknown", "gt_convention": "arcore: R_wb = Rx(+90deg) * ori * Rz(+90deg)"},
    )
    if dev in TANGO_DEVICES:
        return ridi.load_ridi_csv(name, csv, imu_rate_hz, **common, **tango)
    if dev in ARCORE_DEVICES:
        return ridi.load_ridi_csv(name, csv, imu_rate_hz, **common, **arcore)
    for conv in (tango, arcore):
        try:
            return ridi.load_ridi_csv(name, csv, imu_rate_hz, **common, **conv)
        except LioError as exc:
            if exc.field != "orientation":
                raise
    raise LioError(
        f"unknown device {dev!r} and neither the Tango nor the ARCore pose convention passes the gravity check",
        path=csv,
        field="orientation",
    )


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    folders = [f for _, f in discover(src)]
    dirs = ridi.list_dirs(src, folders)
    tr, te, va = (ridi.find_list(dirs, n) for n in (TRAIN_LIST, TEST_LIST, VAL_LIST))
    if tr is None and te is None:
        return None
    to_names = lambda p: None if p is None else [safe_name(s) for s in read_list(p)]  # noqa: E731
    return official_from_lists(names, to_names(tr), to_names(va), to_names(te))
