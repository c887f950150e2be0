"""Presets of ``lio convert csv`` for phone loggers: where each writes what, in which units and frames.

All three report the phone's sensor frame in Android's convention (x right, y up the screen, z out of
it; specific force: +9.8 m/s^2 on z lying face up; gyro rad/s, right-handed), which lio reads as the
body frame unchanged (``axes`` can rotate it).

* ``phyphox`` (RWTH Aachen; its "Export Data" as CSV, a zip of one ``<set>.csv`` per sensor, or one
  file): ``"Time (s)"`` per file, ``"Acceleration x (m/s^2)"``... from the experiment *Acceleration with
  g* (the raw accelerometer, gravity included), ``"Gyroscope x (rad/s)"``... from *Gyroscope*. The
  experiment *Acceleration (without g)* writes ``"Linear Acceleration x (m/s^2)"``: gravity removed,
  which an inertial filter cannot use, so it is refused with a hint. On iOS phyphox scales Core Motion's
  readings by -9.81 m/s^2 per g, so iOS exports follow Android's signs too (its first iOS versions used
  +9.81: ``acc_sign: -1`` for those). Export options with ``;`` or tab and a decimal comma are read too.
  SRC: the ``.zip``, the unzipped folder, or a single CSV holding both sensors; both must come from one
  experiment (each export's ``Time (s)`` starts at its own experiment's start).
* ``sensorlogger`` (Sensor Logger app by Kelvin Choi; its "Zipped CSV" export, zipped or not): per
  recording a folder (or ``.zip``) with ``Gyroscope.csv`` and ``TotalAcceleration.csv`` (Android: raw
  accelerometer, gravity included) or ``Accelerometer.csv`` + ``Gravity.csv`` (acceleration *without*
  gravity plus the gravity vector; iOS logs only these two), each with columns ``time`` (UNIX ns, the
  clock shared by all sensors), ``seconds_elapsed``, ``z``, ``y``, ``x`` in m/s^2 and rad/s;
  ``Orientation.csv``'s ``qx, qy, qz, qw`` (a z-up, x-north world) becomes ``device/q_xyzw``. iOS values
  follow Android's signs only with the app's "Standardise Units & Frames" setting on; without it iOS
  acceleration and gravity are negated (``acc_sign: -1``). ``Metadata.csv``'s ``platform`` is recorded.
  SRC: a recording folder or zip, or a folder of them.
* ``getsensordata`` (GetSensorData, LOPSI / CAR-CSIC; the logs of the IPIN indoor-positioning
  competitions): one ``.txt`` per recording, ``%`` comment lines, then ``;``-separated lines
  ``ACCE;AppTimestamp(s);SensorTimestamp(s);Acc_X(m/s^2);Acc_Y(m/s^2);Acc_Z(m/s^2);Accuracy`` and
  ``GYRO;...;Gyr_X(rad/s);...`` among other sensors' lines (skipped). The sensor timestamp (Android's
  event clock, shared by both sensors) is used. ``AHRS;...;PitchX;RollY;YawZ;Quat(2);Quat(3);Quat(4);...``
  (Android's rotation vector: the x, y, z of the device's unit quaternion in an east-north-up world)
  becomes ``device/q_xyzw``. SRC: a log file, or a folder of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lio.data.converters._phone import names_for_folders, safe_name, unique_names
from lio.data.converters.common import require_file
from lio.data.converters.csv_read import CsvMapping, RawRecording, Tables, read_columns, read_table
from lio.errors import LioError


@dataclass(frozen=True)
class Preset:
    discover: Callable[[Path], list[tuple[str, Path]]]
    read: Callable[[Path, CsvMapping], RawRecording]


# --------------------------------------------------------------------------- phyphox

PHYPHOX_TIME = "Time (s)"
PHYPHOX_ACC = tuple(f"Acceleration {a} (m/s^2)" for a in "xyz")
PHYPHOX_LINEAR_ACC = tuple(f"Linear Acceleration {a} (m/s^2)" for a in "xyz")
PHYPHOX_GYRO = tuple(f"Gyroscope {a} (rad/s)" for a in "xyz")


def _phyphox_discover(src: Path) -> list[tuple[str, Path]]:
    return [(safe_name(src.stem if src.is_file() else src.name), src)]


def _phyphox_read(src: Path, m: CsvMapping) -> RawRecording:
    tables = Tables(src, m.delimiter)
    try:
        ta = tables.find((PHYPHOX_TIME, *PHYPHOX_ACC), what="phyphox 'Acceleration with g'")
    except LioError:
        for p in tables.files:
            if PHYPHOX_LINEAR_ACC[0] in tables.names(p) and PHYPHOX_ACC[0] not in tables.names(p):
                raise LioError(
                    "acceleration without g (phyphox 'Acceleration (without g)'): inertial odometry needs the "
                    "raw accelerometer; record with phyphox 'Acceleration with g'",
                    path=p,
                    field=PHYPHOX_LINEAR_ACC[0],
                ) from None
        raise
    tg = tables.find((PHYPHOX_TIME, *PHYPHOX_GYRO), what="phyphox 'Gyroscope'")
    t_acc, acc = read_columns(ta, PHYPHOX_TIME, PHYPHOX_ACC, what="accelerometer")
    t_gyro, gyro = read_columns(tg, PHYPHOX_TIME, PHYPHOX_GYRO, what="gyroscope")
    attrs = {"logger": "phyphox", "time_unit_read": "s"}
    return RawRecording(t_acc, acc, t_gyro, gyro, ta.path, tg.path, attrs=attrs, notes=f"phyphox export {src.name}")


# --------------------------------------------------------------------------- Sensor Logger

SL_TIME, SL_XYZ = "time", ("x", "y", "z")


def _sensorlogger_discover(src: Path) -> list[tuple[str, Path]]:
    if src.suffix.lower() == ".zip":
        return [(safe_name(src.stem), src)]
    if src.is_file():
        src = src.parent
    if (src / "Gyroscope.csv").is_file():
        return names_for_folders(src, [src])
    folders = sorted(p.parent for p in src.rglob("Gyroscope.csv"))
    zips = sorted(src.rglob("*.zip"))
    if not folders and not zips:
        raise LioError("no Sensor Logger recording (a folder with Gyroscope.csv, or its .zip) found", path=src)
    return unique_names(names_for_folders(src, folders) + [(safe_name(z.stem), z) for z in zips])


def _sl_stream(folder: Path, name: str, m: CsvMapping) -> tuple[np.ndarray, np.ndarray, Path]:
    table = read_table(require_file(folder / name), m.delimiter)
    t, v = read_columns(table, SL_TIME, SL_XYZ, what=name.removesuffix(".csv"), time_unit="ns")
    return t, v, table.path


def _sensorlogger_read(src: Path, m: CsvMapping) -> RawRecording:
    folder = src.parent if src.is_file() else src
    t_gyro, gyro, gyro_path = _sl_stream(folder, "Gyroscope.csv", m)
    attrs: dict = {"logger": "Sensor Logger", "time_unit_read": "ns"}
    if (folder / "TotalAcceleration.csv").is_file():
        t_acc, acc, acc_path = _sl_stream(folder, "TotalAcceleration.csv", m)
        attrs["acc_source"] = "TotalAcceleration.csv (gravity included)"
    elif (folder / "Accelerometer.csv").is_file() and (folder / "Gravity.csv").is_file():
        t_acc, user, acc_path = _sl_stream(folder, "Accelerometer.csv", m)
        t_grav, grav, _ = _sl_stream(folder, "Gravity.csv", m)
        same = t_grav.shape == t_acc.shape and np.array_equal(t_grav, t_acc)
        grav_on_acc = grav if same else np.stack([np.interp(t_acc, t_grav, grav[:, k]) for k in range(3)], axis=1)
        acc = user + grav_on_acc
        attrs["acc_source"] = "Accelerometer.csv + Gravity.csv (acceleration without gravity plus gravity)"
    else:
        raise LioError(
            "no accelerometer with gravity: need TotalAcceleration.csv, or Accelerometer.csv (which has gravity "
            "removed) together with Gravity.csv",
            path=folder,
        )
    device = None
    if (folder / "Orientation.csv").is_file():
        table = read_table(folder / "Orientation.csv", m.delimiter)
        device = read_columns(table, SL_TIME, ("qx", "qy", "qz", "qw"), what="Orientation", time_unit="ns")
    meta = folder / "Metadata.csv"
    if meta.is_file():
        table = read_table(meta)
        if "platform" in table.names and table.rows:
            attrs["platform"] = table.rows[0][table.names.index("platform")].strip()
    what = "Sensor Logger Orientation.csv"
    notes = f"Sensor Logger {folder.name}"
    return RawRecording(
        t_acc, acc, t_gyro, gyro, acc_path, gyro_path, device=device, device_what=what, attrs=attrs, notes=notes
    )


# --------------------------------------------------------------------------- GetSensorData

GSD_FIELDS = 7  # TAG;AppTimestamp;SensorTimestamp;x;y;z;Accuracy
GSD_AHRS_FIELDS = 10  # AHRS;AppTimestamp;SensorTimestamp;Pitch;Roll;Yaw;Quat(2);Quat(3);Quat(4);Accuracy


def _is_gsd_log(path: Path) -> bool:
    try:
        with open(path, errors="replace") as fh:
            return any(line.startswith(("ACCE;", "GYRO;")) for _, line in zip(range(5000), fh, strict=False))
    except OSError:
        return False


def _getsensordata_discover(src: Path) -> list[tuple[str, Path]]:
    if src.is_file():
        return [(safe_name(src.stem), src)]
    files = [p for p in sorted(src.rglob("*.txt")) if _is_gsd_log(p)]
    if not files:
        raise LioError("no GetSensorData log (.txt with ACCE;/GYRO; lines) found", path=src)
    return unique_names([(safe_name(p.stem), p) for p in files])


def _getsensordata_read(src: Path, m: CsvMapping) -> RawRecording:
    """``ACCE`` and ``GYRO`` lines at their SensorTimestamp [s]; other lines skipped."""
    require_file(src)
    streams: dict[str, tuple[list[float], list[list[float]]]] = {"ACCE": ([], []), "GYRO": ([], []), "AHRS": ([], [])}
    with open(src, errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            tag = line[:5]
            if tag not in ("ACCE;", "GYRO;", "AHRS;"):
                continue
            parts = line.strip().split(";")
            n_fields = GSD_AHRS_FIELDS if tag == "AHRS;" else GSD_FIELDS
            if len(parts) < n_fields - 1:
                raise LioError(f"line {lineno}: {len(parts)} fields, expected {n_fields}", path=src, field=tag[:4])
            try:
                vals = [float(p) for p in (parts[2:3] + parts[6:9] if tag == "AHRS;" else parts[2:6])]
            except ValueError:
                raise LioError(
                    f"line {lineno}: not a number in {line.strip()[:60]!r}", path=src, field=tag[:4]
                ) from None
            streams[tag[:4]][0].append(vals[0])
            streams[tag[:4]][1].append(vals[1:])
    for tag in ("ACCE", "GYRO"):
        if not streams[tag][0]:
            raise LioError(f"no {tag} lines", path=src, field=tag)
    (t_acc, acc), (t_gyro, gyro) = ((np.asarray(a), np.asarray(b)) for a, b in (streams["ACCE"], streams["GYRO"]))
    device = None
    if len(streams["AHRS"][0]) >= 2:  # Android's rotation vector: x, y, z of a unit quaternion, w >= 0
        xyz = np.asarray(streams["AHRS"][1])
        w = np.sqrt(np.clip(1.0 - np.sum(xyz**2, axis=1), 0.0, None))
        device = (np.asarray(streams["AHRS"][0]), np.column_stack([xyz, w]))
    attrs = {"logger": "GetSensorData", "time_unit_read": "s", "time_column_read": "SensorTimestamp"}
    what, notes = "GetSensorData AHRS rotation vector", f"GetSensorData log {src.name}"
    return RawRecording(t_acc, acc, t_gyro, gyro, src, src, device=device, device_what=what, attrs=attrs, notes=notes)


PRESETS: dict[str, Preset] = {
    "phyphox": Preset(_phyphox_discover, _phyphox_read),
    "sensorlogger": Preset(_sensorlogger_discover, _sensorlogger_read),
    "getsensordata": Preset(_getsensordata_discover, _getsensordata_read),
}
