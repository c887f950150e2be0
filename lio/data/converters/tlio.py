"""TLIO (CathIAS/TLIO "golden" release): ``<id>/imu0_resampled.npy``.

Source layout (the CathIAS/TLIO release)::

    <root>/train_list.txt  val_list.txt  test_list.txt      official lists (sequence ids)
    <root>/<id>/imu0_resampled.npy                           float64 (N, 17), 200 Hz
    <root>/<id>/imu0_resampled_description.json              optional

Columns of the array: ``ts_us`` (1), ``gyr_compensated_rotated_in_World`` (3),
``acc_compensated_rotated_in_World`` (3), ``qxyzw_World_Device`` (4), ``pos_World_Device`` (3),
``vel_World`` (3).

What the converter does:

* time: microseconds -> float64 seconds (``ts_us * 1e-6``), strictly increasing or an error;
* the IMU in the file is already VIO-compensated (biases/scale) **and rotated into the
  world frame**; the canonical IMU is body-frame, so both vectors are rotated back with
  ``R_WD^T`` (``R_WD`` from the quaternion in the same row). "Body" is TLIO's *Device* frame;
* quaternion order: scalar-last ``xyzw`` as TLIO's loaders read it (``[:, -10:-6]``). If the
  description file names the column ``qwxyz_...`` (some third-party exporters write that),
  the order is taken from there and recorded in ``quaternion_order_read``;
* ground truth = the same rows: ``pos_World_Device`` -> ``gt/p``, quaternion -> ``gt/q_xyzw``,
  ``vel_World`` -> ``gt/v``. It is the headset's MSCKF VIO, not motion capture;
* a self-check: the mean world-frame specific force must point up (+z, about g), else the
  file is not TLIO's z-up gravity-aligned world (or the columns are shifted) -> error;
* splits: the official ``train/val/test_list.txt`` in the root, restricted to the sequences
  present. Sequences present but in no list are left out of ``splits.json`` (the lists are the
  benchmark); with no list files at all the driver falls back to a seeded 8:1:1 split.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lio.data.converters.common import build_sequence, check_world_gravity
from lio.data.sequence import Sequence, check_time
from lio.errors import LioError
from lio.geometry import Rotation, normalize_quat_xyzw

DESCRIPTION = "TLIO golden release: <id>/imu0_resampled.npy (world-frame IMU rotated back to body), lists in root"

NPY_NAME = "imu0_resampled.npy"
DESC_NAME = "imu0_resampled_description.json"
NCOLS = 17
#: Column groups of the array (start, stop, field name used in error messages).
_FIELDS = (
    (0, 1, "ts_us"),
    (1, 4, "gyr_compensated_rotated_in_World"),
    (4, 7, "acc_compensated_rotated_in_World"),
    (7, 11, "qxyzw_World_Device"),
    (11, 14, "pos_World_Device"),
    (14, 17, "vel_World"),
)
LIST_FILES = {"train": "train_list.txt", "val": "val_list.txt", "test": "test_list.txt"}


def discover(src: Path) -> list[tuple[str, Path]]:
    """``src`` is the root (folders with ``imu0_resampled.npy``), one sequence folder, or the .npy itself."""
    src = Path(src)
    if src.is_file():
        if src.suffix != ".npy":
            raise LioError(f"expected {NPY_NAME} or a folder", path=src)
        return [(src.parent.name, src.parent)]
    if (src / NPY_NAME).is_file():
        return [(src.name, src)]
    items = [(d.name, d) for d in sorted(src.iterdir()) if d.is_dir() and (d / NPY_NAME).is_file()]
    if not items:
        raise LioError(f"no <id>/{NPY_NAME} found", path=src)
    return items


def _read_description(path: Path) -> dict | None:
    p = path / DESC_NAME
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise LioError(f"unreadable ({exc.__class__.__name__})", path=p) from None
    except json.JSONDecodeError as exc:
        raise LioError(f"not valid JSON ({exc.msg}, line {exc.lineno})", path=p) from None
    if not isinstance(doc, dict):
        raise LioError("expected a JSON object", path=p)
    return doc


def _quaternion_order(desc: dict | None, path: Path) -> str:
    """``"xyzw"`` unless the description names the quaternion column ``qwxyz...``."""
    if desc is None or "columns_name(width)" not in desc:
        return "xyzw"
    p = path / DESC_NAME
    cols = desc["columns_name(width)"]
    if not isinstance(cols, list) or not all(isinstance(c, str) for c in cols):
        raise LioError("must be a list of strings", path=p, field="columns_name(width)")
    try:
        width = sum(int(c.split("(")[1].split(")")[0]) for c in cols)
    except (IndexError, ValueError):
        raise LioError(
            f"entries must look like 'name(width)', got {cols}", path=p, field="columns_name(width)"
        ) from None
    if width != NCOLS:
        raise LioError(f"columns add up to {width}, expected {NCOLS}", path=p, field="columns_name(width)")
    quat = [c for c in cols if c.lower().startswith("q")]
    if quat and quat[0].lower().startswith("qwxyz"):
        return "wxyz"
    return "xyzw"


def _load_array(npy: Path) -> np.ndarray:
    if not npy.is_file():
        raise LioError("missing file", path=npy)
    try:
        arr = np.load(npy, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise LioError(f"not a readable .npy array (truncated or corrupt?): {exc}", path=npy) from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise LioError(f"expected a numeric array, got {getattr(arr, 'dtype', type(arr))}", path=npy)
    if arr.ndim != 2 or arr.shape[1] != NCOLS:
        raise LioError(f"shape {arr.shape}, expected (N, {NCOLS})", path=npy, field="columns")
    if arr.shape[0] < 2:
        raise LioError(f"only {arr.shape[0]} rows", path=npy)
    arr = arr.astype(np.float64, copy=False)
    for a, b, field in _FIELDS:
        block = arr[:, a:b]
        if not np.all(np.isfinite(block)):
            i = int(np.argwhere(~np.isfinite(block))[0, 0])
            raise LioError(f"NaN or Inf at row {i}", path=npy, field=field)
    return arr


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    path = Path(path)
    npy = path / NPY_NAME
    desc = _read_description(path)
    order = _quaternion_order(desc, path)
    arr = _load_array(npy)
    if desc is not None and "num_rows" in desc:
        try:
            n_desc = int(desc["num_rows"])
        except (TypeError, ValueError):
            raise LioError(f"not an integer: {desc['num_rows']!r}", path=path / DESC_NAME, field="num_rows") from None
        if n_desc != arr.shape[0]:
            raise LioError(
                f"description says {n_desc} rows but the array has {arr.shape[0]} (truncated file?)",
                path=npy,
                field="num_rows",
            )
    t = check_time(arr[:, 0] * 1e-6, "ts_us", str(npy))
    gyro_w, acc_w = arr[:, 1:4], arr[:, 4:7]
    q_raw = arr[:, 7:11]
    if order == "wxyz":
        q_raw = np.concatenate([q_raw[:, 1:4], q_raw[:, :1]], axis=1)
    try:
        q = normalize_quat_xyzw(q_raw, where="qxyzw_World_Device")
    except LioError as exc:
        raise LioError(str(exc), path=npy) from None
    f_w = check_world_gravity(
        np.mean(acc_w, axis=0),
        path=npy,
        field="acc_compensated_rotated_in_World",
        what="world-frame specific force (is the world z-up?)",
    )
    R_wd = Rotation.from_quat(q)
    gyro_b = R_wd.inv().apply(gyro_w)
    acc_b = R_wd.inv().apply(acc_w)
    attrs = {
        "dataset": "tlio",
        "time_unit_read": "us",
        "quaternion_order_read": order + (" (from " + DESC_NAME + ")" if order == "wxyz" else ""),
        "imu_frame": "TLIO Device frame: file's world-frame IMU rotated back with R_WD^T",
        "imu_compensation": "VIO-compensated in the source (biases and scale removed by TLIO's calibration)",
        "gt_source": "TLIO MSCKF VIO of the headset (pos_World_Device, qxyzw_World_Device, vel_World), not mocap",
        "world_frame": "TLIO VIO world: z up, gravity-aligned",
        "mean_world_specific_force_m_s2": np.round(f_w, 4).tolist(),
    }
    if desc is not None:
        for key in ("approximate_frequency_hz", "t_start_us", "t_end_us"):
            if key in desc and isinstance(desc[key], (int, float)):
                attrs[f"tlio_{key}"] = float(desc[key])
    return build_sequence(
        name,
        source=f"tlio:{npy}",
        imu_rate_hz=imu_rate_hz,
        t_imu_s=t,
        gyro_rad_s=gyro_b,
        acc_m_s2=acc_b,
        gt_t_s=t,
        gt_p_w_m=arr[:, 11:14],
        gt_q_wb_xyzw=q,
        gt_v_w_m_s=arr[:, 14:17],
        notes="TLIO sequence; IMU rotated back to the device frame; ground truth is VIO.",
        attrs=attrs,
        path=npy,
    )


def _read_list(path: Path) -> list[str]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise LioError(f"unreadable ({exc.__class__.__name__})", path=path) from None
    out = []
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            out.append(s.rstrip("/").split("/")[-1])
    return out


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    """The root's ``train/val/test_list.txt`` restricted to the converted names; None without lists."""
    src = Path(src)
    root = src if src.is_dir() else src.parent
    if (root / NPY_NAME).is_file():
        root = root.parent  # one sequence's folder (or its .npy): the lists live in the root above it
    found = {k: _read_list(root / f) for k, f in LIST_FILES.items() if (root / f).is_file()}
    if not found:
        return None
    have = set(names)
    splits = {k: sorted(n for n in dict.fromkeys(found.get(k, [])) if n in have) for k in LIST_FILES}
    if not any(splits.values()):
        return None
    return splits
