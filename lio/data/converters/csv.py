"""A user's own recording in CSV: ``lio convert csv FILE|DIR OUT_DIR`` with a column mapping or a preset.

The mapping (a YAML given as ``--config``, or the command's options; an option overrides the YAML):

* ``time_col``, ``time_unit`` (``s``, ``ms``, ``us``, ``ns``; integer ns/us/ms are read exactly);
* ``acc_cols`` (three names, x y z), ``acc_unit`` (``m/s2`` or ``g`` = 9.80665 m/s^2), ``acc_sign``
  (``-1`` where the logger writes minus the specific force, as iOS Core Motion does): the accelerometer
  must include gravity (specific force, +9.8 m/s^2 up at rest);
* ``gyro_cols``, ``gyro_unit`` (``rad/s`` or ``deg/s``);
* ``axes``: the body axes in the sensor's, e.g. ``x,-y,-z`` (body x = sensor x, body y = -sensor y,
  ...): a rotation, applied to both streams (a mirroring map is refused: no IMU is left-handed);
* optional ground truth ``gt_p_cols`` [m] and ``gt_q_cols`` (named in x, y, z, w order) of the sensor's
  pose in a z-up world (checked: it must rotate the mean specific force to +z); optional
  ``device_q_cols``: the logger's own orientation estimate, kept as ``device/q_xyzw`` when it (or its
  inverse) is z-up;
* with a folder, the streams may sit in different files: each is looked up by its columns (or named by
  ``acc_file``, ``gyro_file``, ``gt_file``) and keeps that file's time column; ``delimiter`` is sniffed
  from the header (``,``, ``;`` or tab; with ``;`` or tab a decimal comma is read too). In one file, rows
  where a stream's cells are all empty belong to another stream.

Separate accelerometer and gyroscope streams (different, jittery rates) are joined on the denser stream's
timestamps (the other is interpolated linearly within their common span), then resampled to the
uniform rate by :func:`lio.data.resample.resample_imu`. Presets (``--preset``) for common phone loggers
are in :mod:`lio.data.converters.csv_presets`; with a preset only ``axes`` and ``acc_sign`` apply. The reading
itself (mapping, tables, joining, assembly) is :mod:`lio.data.converters.csv_read`.
"""

from __future__ import annotations

import tempfile
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from lio.data.converters._phone import safe_name, unique_names
from lio.data.converters.csv_presets import PRESETS
from lio.data.converters.csv_read import CsvMapping, assemble, mapping_from, read_mapped
from lio.data.sequence import Sequence
from lio.errors import LioError

DESCRIPTION = (
    "a recording in CSV: a column mapping (--config or options) or --preset phyphox|sensorlogger|getsensordata"
)

OPTIONS = (
    "preset",
    "config",
    "time_col",
    "time_unit",
    "acc_cols",
    "acc_unit",
    "acc_sign",
    "gyro_cols",
    "gyro_unit",
    "axes",
    "gt_p_cols",
    "gt_q_cols",
)

#: A ``.zip`` export may expand to at most this many bytes.
MAX_ZIP_BYTES = 16 * 2**30


# --------------------------------------------------------------------------- converter interface


@contextmanager
def unzipped(path: Path) -> Iterator[Path]:
    """A ``.zip`` export extracted into a temporary folder (its one top folder, if that is all it holds)."""
    with tempfile.TemporaryDirectory(prefix="lio-unzip-") as tmp:
        try:
            with zipfile.ZipFile(path) as zf:
                if sum(i.file_size for i in zf.infolist()) > MAX_ZIP_BYTES:
                    raise LioError(f"expands to more than {MAX_ZIP_BYTES / 2**30:.0f} GiB", path=path)
                zf.extractall(tmp)  # member names are made safe (no absolute paths, no "..")
        except (zipfile.BadZipFile, OSError) as exc:
            raise LioError(f"not a readable zip file ({exc})", path=path) from None
        entries = [p for p in Path(tmp).iterdir() if not p.name.startswith(("__MACOSX", "."))]
        yield entries[0] if len(entries) == 1 and entries[0].is_dir() else Path(tmp)


def discover(src: Path, **options: Any) -> list[tuple[str, Path]]:
    """A file, folder or ``.zip`` is one recording under a column mapping (a folder without CSV files: each
    sub-folder or zip in it is one); a preset finds its own recordings."""
    m = mapping_from(options)
    if m.preset is not None:
        return PRESETS[m.preset].discover(Path(src))
    src = Path(src)
    if src.is_dir() and not any(src.glob("*.csv")):  # a folder of recordings: sub-folders and zips
        items = [p for p in sorted(src.iterdir()) if (p.is_dir() and any(p.glob("*.csv"))) or p.suffix == ".zip"]
        if items:
            return unique_names([(safe_name(p.stem if p.is_file() else p.name), p) for p in items])
    return [(safe_name(src.stem if src.is_file() else src.name), src)]


def _load(name: str, path: Path, imu_rate_hz: float, m: CsvMapping, source: str) -> Sequence:
    if m.preset is not None:
        return assemble(name, PRESETS[m.preset].read(path, m), m, imu_rate_hz, source=source)
    return assemble(name, read_mapped(path, m), m, imu_rate_hz, source=source)


def load(name: str, path: Path, imu_rate_hz: float, **options: Any) -> Sequence:
    m = mapping_from(options)
    path = Path(path)
    source = f"csv:{m.preset}:{path}" if m.preset else f"csv:{path}"
    if path.suffix.lower() != ".zip":
        return _load(name, path, imu_rate_hz, m, source)
    with unzipped(path) as folder:
        try:
            return _load(name, folder, imu_rate_hz, m, source)
        except LioError as exc:  # name the zip, not the temporary folder
            raise LioError(str(exc).replace(str(folder), str(path))) from None


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    """A user's recordings have no official lists: None (the driver makes a seeded 8:1:1 split)."""
    return None
