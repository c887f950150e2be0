"""RNIN-VIO / SenseINS (zju3dv/rnin-vio): ``data_{train,val,test}/<k>/SenseINS.csv``.

One CSV per sequence with a header row; columns are read **by name** (order and extra
columns do not matter). The official loader (``dataloader/dataset.py``) uses:

* ``times`` [s, device clock] (the loader also accepts ``time``);
* ``gyro_x/y/z`` [rad/s], ``acce_x/y/z`` [m/s^2]: body frame, uncalibrated, with gravity;
* ``vio_gyro_bias_*``, ``vio_acce_bias_*``: the BVIO bias estimates;
* ``vio_p_*``, ``vio_q_w/x/y/z``, ``vio_v_*``: BVIO pose and velocity, gravity-aligned z-up world;
* ``gt_p_*``, ``gt_q_w/x/y/z``: VICON (or other) ground truth where present, else filler with a
  constant ``gt_q_w``.

Name variants accepted (after stripping spaces, a leading ``#`` and a unit suffix such as
``times (s)`` or ``gyro_x [rad/s]``, case-insensitive): time ``times``/``time``/``timestamp``/``t``
(the official loader already accepts the first two); gyroscope prefix ``gyro_``/``gyr_``;
accelerometer ``acce_``/``acc_``/``accel_`` (re-exports of this data use the shorter spellings);
bias ``vio_acce_bias_``/``vio_acc_bias_``/``vio_accel_bias_``. Required: time, gyroscope,
accelerometer and at least one complete pose source (``gt_p``+``gt_q`` or ``vio_p``+``vio_q``);
anything else missing is fine. A missing required column -> :class:`LioError` naming the
file and the columns.

What the converter does:

* time unit: seconds in the official files; detected from the median step (s, ms, us or ns
  for a 100 Hz - 1 kHz IMU) and recorded in ``time_unit_read``;
* sampling is non-uniform (200-428 Hz): the IMU is resampled to ``imu_rate_hz`` by
  :func:`~lio.data.converters.common.build_sequence` (anti-alias low-pass + linear
  interpolation); the pose keeps its own timestamps;
* biases: like the official loader, the **last row's** ``vio_*_bias`` estimate is subtracted from
  the raw gyroscope/accelerometer (recorded in ``imu_bias_removed``); without bias columns the
  IMU stays raw;
* ground truth: ``gt_*`` unless ``gt_q_w`` is constant (the official rule) or the ``gt_*``
  columns are missing/invalid -> the BVIO pose (``vio_*``, with ``vio_v`` as ``gt/v``); which one
  is recorded in ``gt_source``. Quaternions are scalar-first in the file -> stored ``xyzw``;
* a self-check: the accelerometer rotated by the chosen orientation must average about
  +9.8 m/s^2 on z;
* names and splits: ``data_train/7`` -> ``train_7`` (folder numbers repeat across splits), and
  the folders give the official split; a single folder with ``SenseINS.csv`` (or a folder of
  such folders) also works, named by folder, with no official split.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lio.data.converters.common import build_sequence, check_not_cut, check_world_gravity, require_file
from lio.data.sequence import Sequence, check_time
from lio.errors import LioError
from lio.geometry import Rotation, normalize_quat_xyzw, quat_wxyz_to_xyzw

DESCRIPTION = "RNIN-VIO SenseINS: data_{train,val,test}/<k>/SenseINS.csv (non-uniform, read by column name)"

CSV_NAME = "SenseINS.csv"
SPLIT_DIRS = {"train": "data_train", "val": "data_val", "test": "data_test"}
#: (unit, factor to seconds, median-step band in that unit) for a 100 Hz - 1 kHz IMU.
TIME_UNITS = (("s", 1.0, (1e-4, 2e-2)), ("ms", 1e-3, (0.1, 20.0)), ("us", 1e-6, (100.0, 2e4)), ("ns", 1e-9, (1e5, 2e7)))

_AXES = ("x", "y", "z")
#: canonical key -> accepted spellings (normalised header names), first match wins.
ALIASES: dict[str, tuple[str, ...]] = {"time": ("times", "time", "timestamp", "timestamps", "t")}
for _ax in _AXES:
    ALIASES[f"gyro_{_ax}"] = (f"gyro_{_ax}", f"gyr_{_ax}")
    ALIASES[f"acce_{_ax}"] = (f"acce_{_ax}", f"acc_{_ax}", f"accel_{_ax}")
    ALIASES[f"vio_gyro_bias_{_ax}"] = (f"vio_gyro_bias_{_ax}", f"vio_gyr_bias_{_ax}")
    ALIASES[f"vio_acce_bias_{_ax}"] = (f"vio_acce_bias_{_ax}", f"vio_acc_bias_{_ax}", f"vio_accel_bias_{_ax}")
    for _src in ("vio", "gt"):
        ALIASES[f"{_src}_p_{_ax}"] = (f"{_src}_p_{_ax}",)
    ALIASES[f"vio_v_{_ax}"] = (f"vio_v_{_ax}",)
for _src in ("vio", "gt"):
    for _c in "wxyz":
        ALIASES[f"{_src}_q_{_c}"] = (f"{_src}_q_{_c}",)


def _group(prefix: str, comps: str = "xyz") -> list[str]:
    return [f"{prefix}_{c}" for c in comps]


GYRO, ACCE = _group("gyro"), _group("acce")
BG, BA = _group("vio_gyro_bias"), _group("vio_acce_bias")
VIO_P, VIO_Q, VIO_V = _group("vio_p"), _group("vio_q", "wxyz"), _group("vio_v")
GT_P, GT_Q = _group("gt_p"), _group("gt_q", "wxyz")


def _norm_header(name: str) -> str:
    s = name.strip().lstrip("#").strip().lower()
    s = re.sub(r"\s*[\(\[].*?[\)\]]\s*$", "", s)  # unit suffix: "times (s)", "gyro_x [rad/s]"
    return s.strip()


def discover(src: Path) -> list[tuple[str, Path]]:
    """The root (``data_train``/``data_val``/``data_test``), one sequence folder or its CSV, or a
    folder of sequence folders."""
    src = Path(src)
    if src.is_file():
        if src.name != CSV_NAME:
            raise LioError(f"expected {CSV_NAME} or a folder", path=src)
        return [(src.parent.name, src.parent)]
    if (src / CSV_NAME).is_file():
        return [(src.name, src)]
    items: list[tuple[str, Path]] = []
    split_roots = [(k, src / d) for k, d in SPLIT_DIRS.items() if (src / d).is_dir()]
    if split_roots:
        for k, d in split_roots:
            subs = [s for s in d.iterdir() if s.is_dir() and (s / CSV_NAME).is_file()]
            subs.sort(key=lambda s: (0, int(s.name), "") if s.name.isdigit() else (1, 0, s.name))
            items += [(f"{k}_{s.name}", s) for s in subs]
    else:
        items = [(d.name, d) for d in sorted(src.iterdir()) if d.is_dir() and (d / CSV_NAME).is_file()]
    if not items:
        raise LioError(f"no {CSV_NAME} found (expected data_train/<k>/{CSV_NAME} or <k>/{CSV_NAME})", path=src)
    return items


def read_senseins(csv: Path) -> dict[str, np.ndarray]:
    """The columns this converter knows, by canonical name, as float64 arrays.

    Rows with a different number of cells than the header (a truncated file), empty or
    non-numeric cells and NaN/Inf in a *used* column raise :class:`LioError` naming file,
    row (the file's line number) and column; columns the converter does not use are not parsed.
    """
    require_file(csv)
    header_line, header_no, ncommas, data_lines = None, 0, 0, []
    try:
        with open(csv, errors="replace") as fh:
            for lineno, ln in enumerate(fh, start=1):  # pass 1: header and row shapes, streamed
                if not ln.strip():
                    continue
                if header_line is None:
                    header_line, header_no, ncommas = ln, lineno, ln.count(",")
                    continue
                if ln.count(",") != ncommas:
                    raise LioError(
                        f"row {lineno} has {ln.count(',') + 1} cells, header has {ncommas + 1} (truncated file?)",
                        path=csv,
                    )
                data_lines.append(lineno)
    except OSError as exc:
        raise LioError(f"unreadable ({exc.__class__.__name__})", path=csv) from None
    if header_line is None:
        raise LioError("empty file", path=csv)
    header = [_norm_header(h) for h in header_line.split(",")]
    if _is_float(header[0]):
        raise LioError("no header row (SenseINS.csv columns are read by name)", path=csv)
    index: dict[str, int] = {}
    for key, names in ALIASES.items():
        for n in names:
            if n in header:
                index[key] = header.index(n)
                break
    missing = [k for k in ["time"] + GYRO + ACCE if k not in index]
    if missing:
        raise LioError(f"missing required column(s) {missing}; header has {header[:12]}...", path=csv)
    has_gt = all(k in index for k in GT_P + GT_Q)
    has_vio = all(k in index for k in VIO_P + VIO_Q)
    if not (has_gt or has_vio):
        want = [k for k in GT_P + GT_Q + VIO_P + VIO_Q if k not in index]
        raise LioError(f"no complete pose: need gt_p_*+gt_q_* or vio_p_*+vio_q_*; missing {want}", path=csv)
    if len(data_lines) < 2:
        raise LioError(f"only {len(data_lines)} data rows", path=csv)
    check_not_cut(csv)
    cols = sorted(set(index.values()))
    try:  # pass 2: the used columns only, in C
        table = np.loadtxt(
            csv, delimiter=",", skiprows=header_no, usecols=cols, dtype=np.float64, ndmin=2, comments=None
        )
    except ValueError:
        _locate_bad_cell(csv, header, cols, header_no)
        raise LioError("unparsable numbers", path=csv) from None
    out: dict[str, np.ndarray] = {}
    pos = {c: j for j, c in enumerate(cols)}
    for key, c in index.items():
        vals = table[:, pos[c]]
        finite = np.isfinite(vals)
        if not np.all(finite):
            bad = int(np.argmin(finite))
            raise LioError(f"NaN or Inf at row {data_lines[bad]}", path=csv, field=header[c])
        out[key] = vals
    return out


def _locate_bad_cell(csv: Path, header: list[str], cols: list[int], header_no: int) -> None:
    """Slow path after a parse failure: raise :class:`LioError` naming the first bad row and column."""
    with open(csv, errors="replace") as fh:
        for lineno, ln in enumerate(fh, start=1):
            if lineno <= header_no or not ln.strip():
                continue
            cells = ln.rstrip("\r\n").split(",")
            for c in cols:
                if not _is_float(cells[c].strip()):
                    raise LioError(f"row {lineno} is not numeric: {cells[c].strip()!r}", path=csv, field=header[c])


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _stack(cols: dict[str, np.ndarray], keys: list[str]) -> np.ndarray:
    return np.stack([cols[k] for k in keys], axis=1)


def _stack_opt(cols: dict[str, np.ndarray], keys: list[str]) -> np.ndarray | None:
    """:func:`_stack`, or None when a column is absent."""
    return _stack(cols, keys) if all(k in cols for k in keys) else None


def _time_unit(t_raw: np.ndarray, csv: Path) -> tuple[str, float]:
    d = np.diff(t_raw)
    med = float(np.median(d)) if d.size else float("nan")
    for unit, factor, (lo, hi) in TIME_UNITS:
        if lo <= med <= hi:
            return unit, factor
    raise LioError(
        f"median time step {med:.6g} fits no time unit (s/ms/us/ns) of a 100 Hz-1 kHz IMU", path=csv, field="times"
    )


def _usable_gt(cols: dict[str, np.ndarray]) -> tuple[bool, str]:
    q = _stack_opt(cols, GT_Q)
    if q is None or _stack_opt(cols, GT_P) is None:
        return False, "gt_* columns absent"
    if np.ptp(cols["gt_q_w"]) == 0.0:
        return False, "gt_q_w is constant (no ground truth recorded)"
    n = np.linalg.norm(q, axis=1)
    if np.any(np.abs(n - 1.0) > 0.1):
        return False, "gt_q is not a unit quaternion in every row"
    return True, ""


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    path = Path(path)
    csv = path / CSV_NAME
    cols = read_senseins(csv)
    unit, factor = _time_unit(cols["time"], csv)
    t = check_time(cols["time"] * factor, "times", str(csv))
    gyro, acc = _stack(cols, GYRO), _stack(cols, ACCE)
    attrs: dict = {
        "dataset": "rnin",
        "time_unit_read": unit,
        "quaternion_order_read": "wxyz (gt_q_w.., vio_q_w..)",
        "imu_frame": "phone body frame, as recorded",
        "world_frame": "gravity-aligned z-up (BVIO / VICON)",
    }
    bg, ba = _stack_opt(cols, BG), _stack_opt(cols, BA)
    removed = []
    if bg is not None:
        gyro = gyro - bg[-1]
        attrs["vio_gyro_bias_last_rad_s"] = np.round(bg[-1], 8).tolist()
        removed.append("gyro - vio_gyro_bias[last row]")
    if ba is not None:
        acc = acc - ba[-1]
        attrs["vio_acce_bias_last_m_s2"] = np.round(ba[-1], 8).tolist()
        removed.append("acce - vio_acce_bias[last row]")
    attrs["imu_bias_removed"] = "; ".join(removed) if removed else "none (no bias columns)"
    use_gt, why = _usable_gt(cols)
    if use_gt:
        p, q_wxyz, v, field = _stack(cols, GT_P), _stack(cols, GT_Q), None, "gt_q"
        attrs["gt_source"] = "gt (gt_p_*, gt_q_*: VICON or other external reference)"
    else:
        if _stack_opt(cols, VIO_P) is None or _stack_opt(cols, VIO_Q) is None:
            raise LioError(f"ground truth unusable ({why}) and no vio_p_*/vio_q_* columns", path=csv)
        p, q_wxyz, v, field = _stack(cols, VIO_P), _stack(cols, VIO_Q), _stack_opt(cols, VIO_V), "vio_q"
        attrs["gt_source"] = f"vio (BVIO pose; {why})"
    try:
        q = normalize_quat_xyzw(quat_wxyz_to_xyzw(q_wxyz), where=field)
    except LioError as exc:
        raise LioError(str(exc), path=csv) from None
    f_w = check_world_gravity(
        np.mean(Rotation.from_quat(q).apply(acc), axis=0),
        path=csv,
        field=field,
        what=f"accelerometer rotated by {field}",
    )
    attrs["mean_world_specific_force_m_s2"] = np.round(f_w, 4).tolist()
    return build_sequence(
        name,
        source=f"rnin:{csv}",
        imu_rate_hz=imu_rate_hz,
        t_imu_s=t,
        gyro_rad_s=gyro,
        acc_m_s2=acc,
        gt_t_s=t,
        gt_p_w_m=p,
        gt_q_wb_xyzw=q,
        gt_v_w_m_s=v,
        notes=f"RNIN-VIO SenseINS sequence; reference = {attrs['gt_source']}.",
        attrs=attrs,
        path=csv,
    )


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    """The ``data_train``/``data_val``/``data_test`` folders, when ``src`` has them."""
    src = Path(src)
    if not src.is_dir() or not any((src / d).is_dir() for d in SPLIT_DIRS.values()):
        return None
    splits = {k: [n for n in names if n.startswith(f"{k}_")] for k in SPLIT_DIRS}
    return splits if any(splits.values()) else None
