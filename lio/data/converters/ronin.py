"""RoNIN: ``<seq>/data.hdf5`` + ``<seq>/info.json`` (Herath, Yan, Furukawa, ICRA 2020).

Read as RoNIN's own loader does (``source/data_glob_speed.py``), then put into lio's conventions:

* time: ``synced/time`` — seconds (phone clock), 200 Hz; everything under ``synced/`` and
  ``pose/`` is row-aligned to it (RoNIN README);
* gyroscope (body frame, rad/s): ``synced/gyro_uncalib - info.imu_init_gyro_bias``; where either
  is missing, Android's calibrated ``synced/gyro`` (recorded in ``gyro_source``);
* accelerometer (body frame, specific force, m/s^2): ``imu_acce_scale * (synced/acce -
  imu_acce_bias)``, each calibration term applied only where ``info.json`` has it;
* ground-truth position: ``pose/tango_pos`` — the **chest-mounted Tango** (another body than
  the phone), gravity-aligned z-up world of the Tango;
* ground-truth orientation: ``pose/tango_ori`` is the chest Tango's, not the phone's, so the
  phone's orientation in the Tango world is RoNIN's alignment
  ``R_wb(t) = tango_ori[0] * start_calibration * game_rv[0]^-1 * game_rv(t)``, i.e. the game
  rotation vector aligned to the Tango world at frame 0 (it keeps game_rv's slow yaw drift).
  All quaternions in the file are **scalar first (wxyz)** and are reordered to xyzw;
  scipy's ``a * b`` is the Hamilton product order used by ``numpy-quaternion``.
* ``device/q_xyzw``: the raw ``synced/game_rv`` (its own arbitrary-yaw world), xyzw;
* data before ``info.start_frame`` (RoNIN's pre-calibration and sync segment) is dropped.

An ``info.json`` of ``"type": "unannotated"`` without a ``pose`` group gives an IMU-only
sequence; a missing ``pose`` group otherwise is an error.

Official splits: RoNIN's ``list_train.txt``, ``list_val.txt``, ``list_test_seen.txt``,
``list_test_unseen.txt`` (the repository's ``lists/``) in the data set root, its ``lists/``
folder or beside the sequence folders; test = seen + unseen. Sequences in no list are
converted but left out of the splits.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal, overload

import numpy as np

from lio.data.converters._phone import (
    check_rate,
    names_for_folders,
    official_from_lists,
    read_list,
    rot_wxyz,
    safe_name,
    unit_quaternions,
    with_gravity_check,
)
from lio.data.converters.common import build_sequence, require_file
from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import Rotation, quat_wxyz_to_xyzw

DESCRIPTION = "RoNIN: <seq>/data.hdf5 + info.json (synced IMU, game_rv, chest-Tango pose; lists/*.txt)"

LISTS = {
    "train": ("list_train.txt",),
    "val": ("list_val.txt",),
    "test": ("list_test_seen.txt", "list_test_unseen.txt", "list_test.txt"),
}


# --------------------------------------------------------------------------- discovery


def discover(src: Path) -> list[tuple[str, Path]]:
    src = Path(src)
    if src.is_file():
        if src.name not in ("data.hdf5", "info.json"):
            raise LioError("expected a RoNIN sequence folder (data.hdf5 + info.json) or the data set root", path=src)
        folders = [src.parent]
    elif (src / "data.hdf5").is_file() or (src / "info.json").is_file():
        folders = [src]
    else:
        folders = sorted({p.parent for p in src.rglob("data.hdf5")} | {p.parent for p in src.rglob("info.json")})
    if not folders:
        raise LioError("no RoNIN sequences (<seq>/data.hdf5 + info.json) found", path=src)
    return names_for_folders(src, folders)


# --------------------------------------------------------------------------- reading


def _read_info(path: Path) -> dict:
    require_file(path)
    try:
        info = json.loads(path.read_text(errors="replace"))
    except json.JSONDecodeError as exc:
        raise LioError(f"not valid JSON ({exc.msg}, line {exc.lineno})", path=path) from None
    except OSError as exc:
        raise LioError(f"cannot read ({exc.strerror})", path=path) from None
    if not isinstance(info, dict):
        raise LioError("expected a JSON object", path=path)
    return info


@overload
def _info_vec(info: dict, key: str, n: int, path: Path, required: Literal[True]) -> np.ndarray: ...
@overload
def _info_vec(info: dict, key: str, n: int, path: Path, required: bool = False) -> np.ndarray | None: ...
def _info_vec(info: dict, key: str, n: int, path: Path, required: bool = False) -> np.ndarray | None:
    if key not in info or info[key] is None:
        if required:
            raise LioError("missing entry", path=path, field=key)
        return None
    try:
        v = np.asarray(info[key], dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise LioError(f"expected {n} numbers, got {str(info[key])[:60]!r}", path=path, field=key) from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise LioError(f"expected {n} finite numbers, got {v.tolist()}", path=path, field=key)
    return v


@overload
def _dataset(f, key: str, path: Path, tail: tuple[int, ...], required: Literal[True] = True) -> np.ndarray: ...
@overload
def _dataset(f, key: str, path: Path, tail: tuple[int, ...], required: bool) -> np.ndarray | None: ...
def _dataset(f, key: str, path: Path, tail: tuple[int, ...], required: bool = True) -> np.ndarray | None:
    """One HDF5 dataset as float64 with shape (N, *tail); LioError naming file and key."""
    try:
        if key not in f:
            if required:
                raise LioError("missing dataset", path=path, field=key)
            return None
        arr = np.asarray(f[key][()])
    except LioError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise LioError(
            f"unreadable (truncated or corrupt file?): {exc.__class__.__name__}", path=path, field=key
        ) from None
    if arr.dtype.kind not in "fiu":
        raise LioError(f"expected numbers, got dtype {arr.dtype}", path=path, field=key)
    arr = arr.astype(np.float64)
    if arr.ndim != 1 + len(tail) or tuple(arr.shape[1:]) != tail:
        want = "(N" + "".join(f", {d}" for d in tail) + ")"
        raise LioError(f"shape {arr.shape}, expected {want}", path=path, field=key)
    if not np.all(np.isfinite(arr)):
        i = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise LioError(f"NaN or Inf at row {i}", path=path, field=key)
    return arr


def _read_h5(h5: Path, need_pose: bool) -> dict[str, np.ndarray]:
    """The datasets of ``data.hdf5`` by short name; the optional ones (gyro, gyro_uncalib, the pose)
    only when present."""
    import h5py

    require_file(h5)
    try:
        f = h5py.File(h5, "r")
    except OSError as exc:
        raise LioError(f"not a readable HDF5 file (truncated or corrupt?): {exc}", path=h5) from None
    try:
        with f:
            out = {
                "time": _dataset(f, "synced/time", h5, ()),
                "acce": _dataset(f, "synced/acce", h5, (3,)),
                "game_rv": _dataset(f, "synced/game_rv", h5, (4,)),
            }
            for key in ("gyro_uncalib", "gyro"):
                arr = _dataset(f, f"synced/{key}", h5, (3,), required=False)
                if arr is not None:
                    out[key] = arr
            try:
                has_pose = "pose" in f
            except (OSError, RuntimeError) as exc:
                raise LioError(f"unreadable (truncated or corrupt file?): {exc}", path=h5, field="pose") from None
            if has_pose or need_pose:
                out["tango_pos"] = _dataset(f, "pose/tango_pos", h5, (3,))
                out["tango_ori"] = _dataset(f, "pose/tango_ori", h5, (4,))
    except LioError:
        raise
    except (OSError, RuntimeError, KeyError) as exc:
        raise LioError(f"corrupt HDF5 file: {exc}", path=h5) from None
    return out


# --------------------------------------------------------------------------- loading


def _check_rows(d: dict[str, np.ndarray], h5: Path) -> None:
    """Every array has one row per ``synced/time`` stamp."""
    n = d["time"].shape[0]
    for key in ("gyro_uncalib", "gyro", "acce", "game_rv", "tango_pos", "tango_ori"):
        arr = d.get(key)
        if arr is not None and arr.shape[0] != n:
            group = "pose" if key.startswith("tango") else "synced"
            raise LioError(f"{arr.shape[0]} rows but synced/time has {n}", path=h5, field=f"{group}/{key}")


def _gyro_rad_s(d: dict[str, np.ndarray], info: dict, info_path: Path, h5: Path) -> tuple[np.ndarray, str]:
    """The gyroscope [rad/s] and its source: uncalibrated minus the initial bias where both exist,
    else Android's calibrated one, else the uncalibrated one as recorded."""
    bias_g = _info_vec(info, "imu_init_gyro_bias", 3, info_path)
    if "gyro_uncalib" in d and bias_g is not None:
        return d["gyro_uncalib"] - bias_g, "synced/gyro_uncalib - info.imu_init_gyro_bias"
    if "gyro" in d:
        return d["gyro"], "synced/gyro (Android-calibrated; uncalibrated gyro or init bias absent)"
    if "gyro_uncalib" in d:
        return d["gyro_uncalib"], "synced/gyro_uncalib (no bias in info.json, none removed)"
    raise LioError("neither synced/gyro_uncalib nor synced/gyro is present", path=h5, field="synced/gyro")


def _acc_m_s2(d: dict[str, np.ndarray], info: dict, info_path: Path) -> tuple[np.ndarray, str]:
    """The accelerometer [m/s^2] ``scale * (acce - bias)`` (each where info.json has it) and its source."""
    acc = d["acce"]
    bias_a = _info_vec(info, "imu_acce_bias", 3, info_path)
    scale_a = _info_vec(info, "imu_acce_scale", 3, info_path)
    acc_src = "synced/acce"
    if bias_a is not None:
        acc = acc - bias_a
        acc_src = f"({acc_src} - info.imu_acce_bias)"
    if scale_a is not None:
        acc = scale_a * acc
        acc_src = f"info.imu_acce_scale * {acc_src}"
    return acc, acc_src


def _start_frame(info: dict, n: int, info_path: Path) -> int:
    """``info.start_frame``: an integer index in ``[0, n - 1)`` (default 0)."""
    sf = info.get("start_frame", 0)
    if isinstance(sf, bool) or not isinstance(sf, (int, float)) or sf != int(sf) or not 0 <= int(sf) < n - 1:
        raise LioError(
            f"must be an integer frame index in [0, {n - 1}), got {sf!r}", path=info_path, field="start_frame"
        )
    return int(sf)


def _tango_gt_q_wb(d: dict[str, np.ndarray], info: dict, r_grv: Rotation, info_path: Path, h5: Path) -> np.ndarray:
    """Ground-truth ``q_wb_xyzw`` (N, 4): the phone's game_rv carried into the Tango world,
    ``R_wb(t) = tango_ori[0] * start_calibration * game_rv[0]^-1 * game_rv(t)`` (RoNIN's init_rotor)."""
    calib = _info_vec(info, "start_calibration", 4, info_path, required=True)
    unit_quaternions(calib[None, :], path=info_path, field="start_calibration")
    q_tango0 = unit_quaternions(quat_wxyz_to_xyzw(d["tango_ori"][:1]), path=h5, field="pose/tango_ori")
    rotor = Rotation.from_quat(q_tango0[0]) * rot_wxyz(calib) * r_grv[0].inv()
    return (rotor * r_grv).as_quat()


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    path = Path(path)
    info_path, h5 = path / "info.json", path / "data.hdf5"
    info = _read_info(info_path)
    unannotated = str(info.get("type", "")).lower() == "unannotated"
    d = _read_h5(h5, need_pose=not unannotated)

    t = d["time"]
    check_rate(t, path=h5, field="synced/time", unit="seconds")
    _check_rows(d, h5)
    gyro, gyro_src = _gyro_rad_s(d, info, info_path, h5)
    acc, acc_src = _acc_m_s2(d, info, info_path)
    sf = _start_frame(info, t.shape[0], info_path)
    attrs: dict = {
        "time_unit_read": "s",
        "quaternion_order_read": "wxyz (synced/game_rv, pose/tango_ori, info.start_calibration)",
        "gyro_source": gyro_src,
        "acc_source": acc_src,
        "start_frame": sf,
    }

    q_grv = unit_quaternions(quat_wxyz_to_xyzw(d["game_rv"]), path=h5, field="synced/game_rv")
    gt_kw: dict = {}
    if "tango_pos" in d:
        q_gt = _tango_gt_q_wb(d, info, Rotation.from_quat(q_grv), info_path, h5)
        gt_kw = dict(gt_t_s=t[sf:], gt_p_w_m=d["tango_pos"][sf:], gt_q_wb_xyzw=q_gt[sf:])
        attrs["gt_position_source"] = "pose/tango_pos: the chest-mounted Tango, not the phone"
        attrs["gt_orientation_source"] = (
            "phone game_rv aligned to the Tango world at frame 0: "
            "tango_ori[0] * start_calibration * game_rv[0]^-1 * game_rv(t)"
        )
    else:
        attrs["gt_position_source"] = "none (unannotated sequence)"
    attrs["device_orientation_source"] = "synced/game_rv as recorded (own arbitrary-yaw world)"
    if "device" in info:
        attrs["ronin_device"] = str(info["device"])

    seq = build_sequence(
        name,
        source=f"ronin:{path}",
        imu_rate_hz=imu_rate_hz,
        t_imu_s=t[sf:],
        gyro_rad_s=gyro[sf:],
        acc_m_s2=acc[sf:],
        device_t_s=t[sf:],
        device_q_wb_xyzw=q_grv[sf:],
        notes="RoNIN: position is the chest Tango; orientation is the phone's game rotation vector aligned to "
        "the Tango world at the first frame (RoNIN's loader).",
        attrs=attrs,
        path=h5,
        **gt_kw,
    )
    return with_gravity_check(seq, path=h5)


# --------------------------------------------------------------------------- splits


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    src = Path(src)
    dirs: list[Path] = []
    for c in [src, src / "lists", src.parent if (src / "data.hdf5").is_file() else None] + [
        f.parent for _, f in discover(src)
    ]:
        if c is not None and c.is_dir() and c not in dirs:
            dirs.append(c)
    found: dict[str, list[str]] = {}
    for split, files in LISTS.items():
        for fname in files:
            p = next((d / fname for d in dirs if (d / fname).is_file()), None)
            if p is not None:
                found.setdefault(split, []).extend(safe_name(s) for s in read_list(p))
    if not found:
        return None
    return official_from_lists(names, found.get("train", []), found.get("val"), found.get("test", []))
