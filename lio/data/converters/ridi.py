"""RIDI: ``<seq>/processed/data.csv`` (Yan, Shan, Furukawa, ECCV 2018).

What the file holds (RoNIN's ``source/data_ridi.py`` reads the same columns): a header row,
then one row per Tango pose (~200 Hz), the phone's IMU interpolated to those times.

* ``time`` — nanoseconds (device boot clock); converted to float64 seconds;
* ``gyro_x/y/z`` [rad/s], ``acce_x/y/z`` [m/s^2, specific force incl. gravity] — Android
  body frame, kept as they are (already lio's convention: +9.81 along body-up at rest);
* ``linacce_*``, ``grav_*``, ``magnet_*`` — not used;
* ``pos_x/y/z`` [m] — Tango position, gravity-aligned z-up start-of-service world;
* ``ori_w/x/y/z`` — Tango device orientation ``R_wb`` (the same phone), **scalar first**;
* ``rv_w/x/y/z`` — Android game rotation vector, **scalar first**, its own arbitrary yaw.

Columns are looked up by **header name**, never by position (a pandas index column in
front, or a different column order, is fine). Written:

* ``gt`` = (``time``, ``pos``, ``ori`` reordered to xyzw): the Tango pose of the phone;
* ``device/q_xyzw`` = ``ori[0] * rv[0]^-1 * rv(t)`` — the game rotation vector aligned to the
  Tango world at the first row, exactly the orientation RoNIN's RIDI loader feeds its
  networks (Hamilton products; scipy's ``a * b`` is the same composition).

Official splits: ``list_train_publish_v2.txt`` / ``list_test_publish_v2.txt`` (entries
``name,placement``) in the data set root (or beside the sequence folders). RIDI has no
validation list: val is carved from the train list, 10 % with seed 0 (``_phone.carve_val``).
Sequences in neither list are converted but left out of all three splits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lio.data.converters._phone import (
    check_rate,
    names_for_folders,
    official_from_lists,
    read_list,
    safe_name,
    unit_quaternions,
    with_gravity_check,
)
from lio.data.converters.common import build_sequence, read_numeric_csv, require_file
from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import Rotation, quat_wxyz_to_xyzw

DESCRIPTION = "RIDI: <seq>/processed/data.csv (time ns, gyro, acce, Tango pos + ori wxyz, game rv wxyz)"

#: Columns every RIDI-style ``data.csv`` must have (looked up by name).
REQUIRED_COLUMNS = (
    "time",
    "gyro_x", "gyro_y", "gyro_z",
    "acce_x", "acce_y", "acce_z",
    "pos_x", "pos_y", "pos_z",
    "ori_w", "ori_x", "ori_y", "ori_z",
    "rv_w", "rv_x", "rv_y", "rv_z",
)  # fmt: skip

TRAIN_LIST = "list_train_publish_v2.txt"
TEST_LIST = "list_test_publish_v2.txt"
VAL_LIST = "list_val_publish_v2.txt"  # not in the release; honoured if a user adds one


def read_header_csv(path: Path, required: tuple[str, ...] = REQUIRED_COLUMNS) -> dict[str, np.ndarray]:
    """Read a headed numeric CSV into ``{column name: (N,) float64}``.

    The first line must be the header; an unnamed first column (a pandas index) is allowed.
    Missing required columns, duplicate names, ragged/truncated rows, non-numeric cells and
    NaN raise :class:`LioError` naming the file (and the column where it applies).
    """
    require_file(path)
    try:
        with open(path, errors="replace") as fh:
            first = fh.readline()
    except OSError as exc:
        raise LioError(f"cannot read ({exc.strerror})", path=path) from None
    if not first.strip():
        raise LioError("empty file (no header row)", path=path)
    header = [h.strip().strip('"').strip("'") for h in first.strip().split(",")]
    if all(_is_number(h) for h in header):
        raise LioError("first row is numeric: a header row with column names is required", path=path)
    seen: dict[str, int] = {}
    for i, h in enumerate(header):
        if h and h in seen:
            raise LioError(f"column name appears twice (columns {seen[h] + 1} and {i + 1})", path=path, field=h)
        seen[h] = i
    missing = [c for c in required if c not in seen]
    if missing:
        raise LioError(f"missing column(s) {', '.join(missing)} (header has {len(header)} columns)", path=path)
    table = read_numeric_csv(path, min_cols=len(header), exact_cols=len(header), skip_header=True)
    return {h: table[:, i] for h, i in seen.items() if h}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _stack(cols: dict[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray:
    return np.stack([cols[n] for n in names], axis=1)


def load_ridi_csv(
    name: str,
    csv: Path,
    imu_rate_hz: float,
    *,
    source: str,
    gt_rotation=None,
    notes: str = "",
    attrs: dict | None = None,
) -> Sequence:
    """Shared body of the RIDI and IMUNet converters (one ``processed/data.csv``).

    ``gt_rotation(R: Rotation) -> Rotation`` maps the file's ``ori`` to ``R_wb`` in the z-up
    world where needed (IMUNet's ARCore phones); default: ``ori`` is already ``R_wb``.
    """
    cols = read_header_csv(csv)
    t_s = cols["time"] / 1e9
    check_rate(t_s, path=csv, field="time", unit="nanoseconds")
    gyro = _stack(cols, ("gyro_x", "gyro_y", "gyro_z"))
    acc = _stack(cols, ("acce_x", "acce_y", "acce_z"))
    pos = _stack(cols, ("pos_x", "pos_y", "pos_z"))
    q_ori = unit_quaternions(
        quat_wxyz_to_xyzw(_stack(cols, ("ori_w", "ori_x", "ori_y", "ori_z"))), path=csv, field="ori_w/x/y/z"
    )
    q_rv = unit_quaternions(
        quat_wxyz_to_xyzw(_stack(cols, ("rv_w", "rv_x", "rv_y", "rv_z"))), path=csv, field="rv_w/x/y/z"
    )
    r_gt = Rotation.from_quat(q_ori)
    if gt_rotation is not None:
        r_gt = gt_rotation(r_gt)
    r_rv = Rotation.from_quat(q_rv)
    r_dev = r_gt[0] * r_rv[0].inv() * r_rv
    all_attrs = {
        "time_unit_read": "ns",
        "quaternion_order_read": "wxyz (ori_*, rv_* by header name)",
        "gt_orientation_source": "ori_* (VIO pose of the recording phone)",
        "device_orientation_source": "game rotation vector aligned to gt at the first row: ori[0] rv[0]^-1 rv(t)",
    }
    all_attrs.update(attrs or {})
    seq = build_sequence(
        name,
        source=source,
        imu_rate_hz=imu_rate_hz,
        t_imu_s=t_s,
        gyro_rad_s=gyro,
        acc_m_s2=acc,
        gt_t_s=t_s,
        gt_p_w_m=pos,
        gt_q_wb_xyzw=r_gt.as_quat(),
        device_t_s=t_s,
        device_q_wb_xyzw=r_dev.as_quat(),
        notes=notes,
        attrs=all_attrs,
        path=csv,
    )
    return with_gravity_check(seq, path=csv)


def find_sequences(src: Path, *, what: str) -> list[tuple[str, Path]]:
    """``(name, folder)`` of every ``<folder>/processed/data.csv`` under ``src`` (or ``src`` itself,
    its ``processed`` folder or its ``data.csv``). Names are the folder names, made unique."""
    src = Path(src)
    if src.is_file():
        if src.name != "data.csv" or src.parent.name != "processed":
            raise LioError(f"expected a {what} sequence folder or its processed/data.csv", path=src)
        folders = [src.parent.parent]
    elif (src / "processed" / "data.csv").is_file():
        folders = [src]
    elif src.name == "processed" and (src / "data.csv").is_file():
        folders = [src.parent]
    else:
        folders = sorted({p.parent.parent for p in src.rglob("processed/data.csv")})
    if not folders:
        raise LioError(f"no {what} sequences (<seq>/processed/data.csv) found", path=src)
    return names_for_folders(src, folders)


def list_dirs(src: Path, folders: list[Path]) -> list[Path]:
    """Where official list files may lie: ``src``, beside the sequence folders, and above a
    single sequence folder."""
    src = Path(src)
    cands = [src] if src.is_dir() else []
    cands += [f.parent for f in folders]
    out: list[Path] = []
    for c in cands:
        if c not in out:
            out.append(c)
    return out


def find_list(dirs: list[Path], filename: str) -> Path | None:
    for d in dirs:
        p = d / filename
        if p.is_file():
            return p
    return None


def discover(src: Path) -> list[tuple[str, Path]]:
    return find_sequences(Path(src), what="RIDI")


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    csv = Path(path) / "processed" / "data.csv"
    return load_ridi_csv(
        name,
        csv,
        imu_rate_hz,
        source=f"ridi:{path}",
        notes="RIDI: Tango phone; IMU interpolated to Tango pose times by the data set.",
    )


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    folders = [f for _, f in discover(src)]
    dirs = list_dirs(src, folders)
    tr, te, va = find_list(dirs, TRAIN_LIST), find_list(dirs, TEST_LIST), find_list(dirs, VAL_LIST)
    if tr is None and te is None:
        return None
    to_names = lambda p: None if p is None else [safe_name(s) for s in read_list(p)]  # noqa: E731
    return official_from_lists(names, to_names(tr), to_names(va), to_names(te))
