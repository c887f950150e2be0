"""Reading a CSV recording (shared by :mod:`lio.data.converters.csv` and its presets).

* :class:`CsvMapping`, :func:`mapping_from`, :func:`axes_matrix`: where the IMU is in the files, the body axes;
* :class:`Table`, :func:`read_table`, :func:`read_columns`, :class:`Tables`: CSV cells, columns, a folder's files;
* :class:`RawRecording`, :func:`read_mapped`: the streams a mapping points at, SI units, sensor frame;
* :func:`join_streams`, :func:`assemble`: the streams on one timeline, resampled into a :class:`Sequence`.
"""

from __future__ import annotations

import csv as stdcsv
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lio.config import from_dict, lio_config, load_yaml
from lio.data.converters._phone import (
    check_rate,
    device_orientation,
    unit_quaternions,
    with_gravity_check,
)
from lio.data.converters.common import build_sequence, require_file
from lio.data.resample import estimate_rate_hz, find_gaps
from lio.data.sequence import Sequence, check_time
from lio.errors import LioError
from lio.geometry import Rotation

G0_M_S2 = 9.80665
TIME_SCALE = {"s": 1, "ms": 10**3, "us": 10**6, "ns": 10**9}  # ticks per second
ACC_SCALE = {"m/s2": 1.0, "g": G0_M_S2}
GYRO_SCALE = {"rad/s": 1.0, "deg/s": np.pi / 180.0}
#: The two IMU streams must overlap by at least this much [s].
MIN_OVERLAP_S = 1.0
_PRESET_KEYS = ("preset", "axes", "acc_sign", "delimiter")


@lio_config
class CsvMapping:
    """Where the IMU (and optional ground truth) is in a CSV recording (module docstring)."""

    preset: Literal["phyphox", "sensorlogger", "getsensordata"] | None = None
    time_col: str | None = None
    time_unit: Literal["s", "ms", "us", "ns"] = "s"
    acc_cols: tuple[str, str, str] | None = None
    acc_unit: Literal["m/s2", "g"] = "m/s2"
    acc_sign: Literal[1, -1] = 1
    acc_file: str | None = None
    gyro_cols: tuple[str, str, str] | None = None
    gyro_unit: Literal["rad/s", "deg/s"] = "rad/s"
    gyro_file: str | None = None
    axes: str = "x,y,z"
    gt_p_cols: tuple[str, str, str] | None = None
    gt_q_cols: tuple[str, str, str, str] | None = None
    gt_file: str | None = None
    device_q_cols: tuple[str, str, str, str] | None = None
    device_file: str | None = None
    delimiter: Literal[",", ";", "\t"] | None = None

    def __post_init__(self) -> None:
        axes_matrix(self.axes)
        if self.preset is not None:
            for f in dataclasses.fields(self):
                if f.name not in _PRESET_KEYS and getattr(self, f.name) != f.default:
                    raise LioError(f"does not apply with preset {self.preset!r} (it knows its columns)", field=f.name)
            return
        for key in ("time_col", "acc_cols", "gyro_cols"):
            if getattr(self, key) is None:
                raise LioError("missing: give it in the --config YAML, as an option, or choose a --preset", field=key)
        if (self.gt_p_cols is None) != (self.gt_q_cols is None):
            raise LioError("ground truth needs both gt_p_cols and gt_q_cols", field="gt_p_cols")


def axes_matrix(axes: str) -> np.ndarray:
    """``M`` with ``v_body = M @ v_sensor`` from ``"x,-y,-z"``-style text; a proper rotation (det +1)."""
    parts = [p.strip() for p in str(axes).split(",")]
    m = np.zeros((3, 3))
    used: set[str] = set()
    for row, tok in enumerate(parts if len(parts) == 3 else []):
        sign, name = (-1.0, tok[1:]) if tok.startswith("-") else (1.0, tok.lstrip("+"))
        if name not in ("x", "y", "z") or name in used:
            break
        used.add(name)
        m[row, "xyz".index(name)] = sign
    if len(used) != 3:
        raise LioError(
            f"{axes!r}: expected three of x, y, z, each once, with optional signs (e.g. x,-y,-z)", field="axes"
        )
    if np.linalg.det(m) < 0:
        raise LioError(
            f"{axes!r} mirrors the frame (determinant -1): a right-handed IMU's axes map by a rotation "
            "(flip two signs, or swap two axes and flip one)",
            field="axes",
        )
    return m


def mapping_from(options: dict[str, Any]) -> CsvMapping:
    """The mapping from ``--config`` (a YAML of :class:`CsvMapping` keys) overridden by the other options;
    comma-separated text is accepted for the column lists."""
    opts = dict(options)
    config = opts.pop("config", None)
    data: dict[str, Any] = load_yaml(config) if config is not None else {}
    for key, value in opts.items():
        if key.endswith("_cols") and isinstance(value, str):
            value = tuple(c.strip() for c in value.split(","))
        data[key] = value
    return from_dict(CsvMapping, data, path=config)


# --------------------------------------------------------------------------- tables


@dataclass
class Table:
    """A CSV file's cells: column names (``"0"``, ``"1"``... without a header row), rows of text, line numbers."""

    path: Path
    names: list[str]
    rows: list[list[str]]
    lines: list[int]
    decimal_comma: bool = False

    def index(self, name: str, what: str) -> int:
        if name not in self.names:
            shown = ", ".join(repr(n) for n in self.names[:10]) + (", ..." if len(self.names) > 10 else "")
            raise LioError(f"no such column ({what}); the file has: {shown}", path=self.path, field=name)
        return self.names.index(name)


def _is_number(cell: str) -> bool:
    try:
        float(cell.replace(",", "."))
    except ValueError:
        return False
    return True


def _table_start(lines: list[str]) -> int:
    """Index of a table's first line (its header or first row) among non-blank ``lines``: ``#`` lines are
    comments, except the last one before the rows when it has as many cells as the row below it (a header
    such as ``#timestamp [ns],...``)."""
    for k, line in enumerate(lines):
        if not line.lstrip().startswith("#"):
            return k
        below = lines[k + 1] if k + 1 < len(lines) else "#"
        if not below.lstrip().startswith("#"):
            d = sniff_delimiter(below)
            if len(line.split(d)) == len(below.split(d)) > 1:
                return k
    return len(lines)


def sniff_delimiter(line: str) -> str:
    """``;`` if the line has one, else tab if it has one, else ``,`` (with ``;`` or tab a comma is a decimal
    comma, as in phyphox's and spreadsheets' European exports)."""
    return next((d for d in (";", "\t") if d in line), ",")


def _parse_header(first: list[str]) -> list[str] | None:
    """Column names of a first row, or None when it is all numbers (no header)."""
    return None if all(_is_number(c) for c in first if c) else first


def read_names(path: Path, delimiter: str | None = None) -> list[str]:
    """A CSV's column names from its first line only (``"0"``, ``"1"``... without a header); [] if unreadable."""
    head: list[str] = []
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            for s in fh:
                if s.strip():
                    head.append(s)
                    if not s.lstrip().startswith("#") or len(head) > 1000:
                        break
    except OSError:
        return []
    k = _table_start(head)
    line = head[k] if k < len(head) else ""
    row = [c.strip() for c in next(stdcsv.reader([line], delimiter=delimiter or sniff_delimiter(line)), [])]
    return _parse_header(row) or [str(k) for k in range(len(row))]


def read_table(path: Path, delimiter: str | None = None) -> Table:
    """All cells of a CSV (quoted names, BOM, blank and ``#`` comment lines handled): a first line that is
    not all numbers is the header (also ``#timestamp [ns],...``)."""
    require_file(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except OSError as exc:
        raise LioError(f"cannot read ({exc.strerror})", path=path) from None
    numbered = [(i, s) for i, s in enumerate(text.splitlines(), start=1) if s.strip()]
    numbered = numbered[_table_start([s for _, s in numbered[:1000]]) :]
    if not numbered:
        raise LioError("empty file", path=path)
    numbered = numbered[:1] + [(i, s) for i, s in numbered[1:] if not s.lstrip().startswith("#")]
    delim = delimiter or sniff_delimiter(numbered[0][1])
    parsed = list(stdcsv.reader([s for _, s in numbered], delimiter=delim))  # cells stripped per column later
    lines = [i for i, _ in numbered]
    names = _parse_header([c.strip() for c in parsed[0]])
    first = "the first row" if names is None else "the header"
    if names is None:
        names = [str(k) for k in range(len(parsed[0]))]
    else:
        parsed, lines = parsed[1:], lines[1:]
    if not parsed:
        raise LioError("no data rows below the header", path=path)
    _check_field_counts(path, len(names), parsed, lines, first)
    return Table(path, names, parsed, lines, decimal_comma=delim != ",")


def _check_field_counts(path: Path, n: int, rows: list[list[str]], lines: list[int], first: str) -> None:
    """:class:`LioError` naming the first row whose field count differs from the header's ``n``: a short
    row would shift its cells into another stream's columns, an extra field would be dropped unread.
    Empty cells past the last column (a trailing delimiter) carry nothing and are allowed."""
    for row, line in zip(rows, lines, strict=True):
        if len(row) == n or (len(row) > n and not any(c.strip() for c in row[n:])):
            continue
        raise LioError(f"line {line}: {len(row)} fields, but {first} has {n}", path=path)


def _to_seconds(cells: np.ndarray, unit: str) -> np.ndarray:
    """Timestamps in ``unit`` to seconds; integer ticks are converted exactly (no float rounding of ns)."""
    scale = TIME_SCALE[unit]
    try:
        ticks = cells.astype(np.int64)
    except (ValueError, OverflowError):
        return cells.astype(np.float64) / scale
    return (ticks // scale) + (ticks % scale) / scale


def _numbers(table: Table, cells: np.ndarray, rows: np.ndarray, name: str, what: str, unit: str = "") -> np.ndarray:
    """Text cells as float64 (or seconds, given a time ``unit``); :class:`LioError` naming the first bad line."""
    if table.decimal_comma:
        cells = np.char.replace(cells, ",", ".")
    try:
        return _to_seconds(cells, unit) if unit else cells.astype(np.float64)
    except ValueError:
        k = next(k for k, c in enumerate(cells) if not _is_number(c))
        line = table.lines[rows[k]]
        msg = f"line {line}: {cells[k][:20]!r} is not a number, expected {what}"
        raise LioError(msg, path=table.path, field=name) from None


def read_columns(
    table: Table, time_col: str, cols: tuple[str, ...], *, what: str, time_unit: str = "s"
) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s, values (N, len(cols)))`` of one stream; rows whose cells of this stream are all empty are
    another stream's. An empty or non-numeric cell raises :class:`LioError` naming file, line and column."""
    names = (time_col, *cols)
    idx = [table.index(c, f"{what} column") for c in names]
    cells = [np.char.strip(np.array([r[i] if i < len(r) else "" for r in table.rows], dtype=str)) for i in idx]
    present = np.stack([c != "" for c in cells], axis=1)
    rows = np.nonzero(present[:, 1:].any(axis=1))[0]  # this stream's rows
    if rows.size == 0:
        raise LioError(f"no {what} samples", path=table.path, field=cols[0])
    gaps = ~present[rows]
    if gaps.any():
        k, j = np.argwhere(gaps)[0]
        line = table.lines[rows[k]]
        raise LioError(f"line {line}: empty cell, expected a number ({what})", path=table.path, field=names[j])
    t = _numbers(table, cells[0][rows], rows, time_col, f"time in {time_unit}", time_unit)
    out = np.stack([_numbers(table, c[rows], rows, n, what) for c, n in zip(cells[1:], cols, strict=True)], axis=1)
    if not (np.all(np.isfinite(out)) and np.all(np.isfinite(t))):
        raise LioError(f"holds NaN or Inf ({what})", path=table.path, field=cols[0])
    return t, out


class Tables:
    """The CSV files of a recording (one file, or a folder's ``*.csv``), each read once when needed."""

    def __init__(self, src: Path, delimiter: str | None = None):
        self.src = Path(src)
        self.files = [self.src] if self.src.is_file() else sorted(self.src.glob("*.csv"))
        if not self.files:
            raise LioError("no .csv files in the folder", path=self.src)
        self.delimiter = delimiter
        self._cache: dict[Path, Table] = {}

    def names(self, path: Path) -> list[str]:
        return self._cache[path].names if path in self._cache else read_names(path, self.delimiter)

    def table(self, path: Path) -> Table:
        if path not in self._cache:
            self._cache[path] = read_table(path, self.delimiter)
        return self._cache[path]

    def find(self, cols: tuple[str, ...], *, what: str, file: str | None = None) -> Table:
        """The one file holding all of ``cols`` (or the named ``file``)."""
        if file is not None:
            path = self.src / file if self.src.is_dir() else self.src.with_name(file)
            return self.table(require_file(path))
        have = [p for p in self.files if set(cols) <= set(self.names(p))]
        if len(have) == 1:
            return self.table(have[0])
        if len(self.files) == 1:
            table = self.table(self.files[0])
            table.index(next(c for c in cols if c not in table.names), f"{what} column")
        if not have:
            raise LioError(f"no file has all {what} columns {list(cols)}", path=self.src, field=cols[0])
        names = ", ".join(p.name for p in have)
        raise LioError(f"{what} columns {list(cols)} are in several files ({names}): name one", path=self.src)


# --------------------------------------------------------------------------- assembly


@dataclass
class RawRecording:
    """IMU streams in the sensor frame, SI units (s, m/s^2 specific force, rad/s), before joining."""

    t_acc_s: np.ndarray
    acc_m_s2: np.ndarray
    t_gyro_s: np.ndarray
    gyro_rad_s: np.ndarray
    acc_path: Path
    gyro_path: Path
    gt: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # t_s, p_w_m, q_ws_xyzw
    gt_path: Path | None = None
    gt_field: str = "orientation"
    device: tuple[np.ndarray, np.ndarray] | None = None  # t_s, q_ws_xyzw of the logger's own estimate
    device_what: str = "logger orientation"
    attrs: dict[str, Any] = field(default_factory=dict)
    notes: str = ""


def read_mapped(src: Path, m: CsvMapping) -> RawRecording:
    """The streams a column mapping points at (module docstring)."""
    assert m.time_col is not None and m.acc_cols is not None and m.gyro_cols is not None
    tables = Tables(src, m.delimiter)
    ta = tables.find((m.time_col, *m.acc_cols), what="accelerometer", file=m.acc_file)
    t_acc, acc = read_columns(ta, m.time_col, m.acc_cols, what="accelerometer", time_unit=m.time_unit)
    tg = tables.find((m.time_col, *m.gyro_cols), what="gyroscope", file=m.gyro_file)
    t_gyro, gyro = read_columns(tg, m.time_col, m.gyro_cols, what="gyroscope", time_unit=m.time_unit)
    gt = gt_path = None
    gt_field = "orientation"
    if m.gt_p_cols is not None and m.gt_q_cols is not None:
        tt = tables.find((m.time_col, *m.gt_p_cols, *m.gt_q_cols), what="ground-truth", file=m.gt_file)
        cols = (*m.gt_p_cols, *m.gt_q_cols)
        t_gt, pq = read_columns(tt, m.time_col, cols, what="ground-truth", time_unit=m.time_unit)
        q = unit_quaternions(pq[:, 3:7], path=tt.path, field=",".join(m.gt_q_cols))
        gt, gt_path, gt_field = (t_gt, pq[:, :3], q), tt.path, ",".join(m.gt_q_cols)
    device = None
    if m.device_q_cols is not None:
        td = tables.find((m.time_col, *m.device_q_cols), what="device orientation", file=m.device_file)
        device = read_columns(td, m.time_col, m.device_q_cols, what="device orientation", time_unit=m.time_unit)
    attrs = {
        "time_unit_read": m.time_unit,
        "acc_unit_read": m.acc_unit,
        "gyro_unit_read": m.gyro_unit,
        "columns_read": {"time": m.time_col, "acc": list(m.acc_cols), "gyro": list(m.gyro_cols)},
    }
    return RawRecording(
        t_acc,
        acc * ACC_SCALE[m.acc_unit],
        t_gyro,
        gyro * GYRO_SCALE[m.gyro_unit],
        ta.path,
        tg.path,
        gt,
        gt_path,
        gt_field,
        device,
        attrs=attrs,
    )


def join_streams(raw: RawRecording) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """``(t, gyro, acc, attrs)`` on one timeline: shared timestamps as they are, else the denser stream's
    timestamps within the common span with the other stream interpolated linearly onto them."""
    t_a = check_time(raw.t_acc_s, "accelerometer timestamps", str(raw.acc_path))
    t_g = check_time(raw.t_gyro_s, "gyroscope timestamps", str(raw.gyro_path))
    if t_a.shape == t_g.shape and np.array_equal(t_a, t_g):
        return t_a, raw.gyro_rad_s, raw.acc_m_s2, {"imu_streams": "one timeline"}
    rate_a, rate_g = estimate_rate_hz(t_a), estimate_rate_hz(t_g)
    lo, hi = max(t_a[0], t_g[0]), min(t_a[-1], t_g[-1])
    if hi - lo < MIN_OVERLAP_S:
        raise LioError(
            f"accelerometer [{t_a[0]:.3f}, {t_a[-1]:.3f}] s and gyroscope [{t_g[0]:.3f}, {t_g[-1]:.3f}] s "
            f"overlap by less than {MIN_OVERLAP_S} s",
            path=raw.gyro_path,
        )
    acc_leads = rate_a >= rate_g
    t_m, t_o = (t_a, t_g) if acc_leads else (t_g, t_a)
    v_m, v_o = (raw.acc_m_s2, raw.gyro_rad_s) if acc_leads else (raw.gyro_rad_s, raw.acc_m_s2)
    keep = (t_m >= lo) & (t_m <= hi)
    t = t_m[keep]
    other = np.stack([np.interp(t, t_o, v_o[:, k]) for k in range(3)], axis=1)
    acc, gyro = (v_m[keep], other) if acc_leads else (other, v_m[keep])
    other_name = "gyroscope" if acc_leads else "accelerometer"
    attrs = {
        "imu_streams": f"joined on the {'accelerometer' if acc_leads else 'gyroscope'} timestamps, "
        f"{other_name} interpolated linearly",
        "acc_rate_hz": round(rate_a, 3),
        "gyro_rate_hz": round(rate_g, 3),
        f"{'gyro' if acc_leads else 'acc'}_gaps_s": find_gaps(t_o, rate_g if acc_leads else rate_a),
    }
    return t, gyro, acc, attrs


def assemble(name: str, raw: RawRecording, m: CsvMapping, imu_rate_hz: float, *, source: str) -> Sequence:
    """Apply ``acc_sign`` and ``axes``, join the streams, resample; check the ground truth against gravity."""
    rot = axes_matrix(m.axes)
    for t, path, what in ((raw.t_acc_s, raw.acc_path, "accelerometer"), (raw.t_gyro_s, raw.gyro_path, "gyroscope")):
        check_rate(t, path=path, field=f"{what} time", unit=str(raw.attrs.get("time_unit_read", "s")))
    raw = dataclasses.replace(raw, acc_m_s2=m.acc_sign * raw.acc_m_s2 @ rot.T, gyro_rad_s=raw.gyro_rad_s @ rot.T)
    t, gyro, acc, join_attrs = join_streams(raw)
    attrs = {**raw.attrs, **join_attrs, "axes": m.axes, "acc_sign": m.acc_sign}
    r_sb = Rotation.from_matrix(rot.T)  # R_wb = R_ws R_sb
    gt_kw: dict[str, Any] = {}
    if raw.gt is not None:
        t_gt, p, q_ws = raw.gt
        gt_kw = {"gt_t_s": t_gt, "gt_p_w_m": p, "gt_q_wb_xyzw": (Rotation.from_quat(q_ws) * r_sb).as_quat()}
    if raw.device is not None:
        t_dev = check_time(raw.device[0], "device orientation timestamps", str(raw.acc_path))
        dev_t, q_dev, attrs["device_orientation"] = device_orientation(
            t, acc @ rot, t_dev, raw.device[1], what=raw.device_what
        )
        if q_dev is not None:
            gt_kw.update({"device_t_s": dev_t, "device_q_wb_xyzw": (Rotation.from_quat(q_dev) * r_sb).as_quat()})
    seq = build_sequence(
        name,
        source=source,
        imu_rate_hz=imu_rate_hz,
        t_imu_s=t,
        gyro_rad_s=gyro,
        acc_m_s2=acc,
        notes=raw.notes or f"CSV recording {name}",
        attrs=attrs,
        path=raw.acc_path,
        **gt_kw,
    )
    return seq if raw.gt is None else with_gravity_check(seq, path=raw.gt_path or raw.acc_path, field=raw.gt_field)
